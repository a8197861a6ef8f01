//! PNG charts of evaluation results (wait CDFs, the wait / empty-km trade-off) (plotters, bitmap backend, a bundled DejaVu Sans font so it
//! renders the same on any machine).

use crate::eval::EvalReport;
use crate::metrics::Objective;
use plotters::prelude::*;
use std::path::Path;
use std::sync::Once;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("drawing {path}: {message}")]
    Draw { path: String, message: String },
}

static FONT: Once = Once::new();

fn register_font() {
    FONT.call_once(|| {
        plotters::style::register_font(
            "sans-serif",
            FontStyle::Normal,
            include_bytes!("../assets/DejaVuSans.ttf"),
        )
        .map_err(|_| ())
        .expect("bundled font parses");
    });
}

/// `scenario: trips / vehicles, seeds`, the heading of every chart.
fn title(report: &EvalReport) -> String {
    format!(
        "{}: {} trips / {} vehicles, {} seeds",
        report.scenario,
        crate::eval::thousands(report.trips),
        crate::eval::thousands(report.vehicles),
        report.seeds.len()
    )
}

fn draw_error(path: &Path, e: &dyn std::fmt::Display) -> Error {
    Error::Draw {
        path: path.display().to_string(),
        message: e.to_string(),
    }
}

const COLORS: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(255, 127, 14),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(23, 190, 207),
];

/// Empirical CDF as at most `max_points` steps.
fn cdf(values: &mut [f32], max_points: usize) -> Vec<(f64, f64)> {
    values.sort_by(f32::total_cmp);
    let n = values.len();
    if n == 0 {
        return Vec::new();
    }
    let stride = n.div_ceil(max_points).max(1);
    let mut out = vec![(values[0] as f64, 0.0)];
    let mut i = 0;
    while i < n {
        // Jump to the last index of a run of equal values so steps are exact.
        let mut j = (i + stride).min(n) - 1;
        while j + 1 < n && values[j + 1] == values[j] {
            j += 1;
        }
        out.push((values[j] as f64, (j + 1) as f64 / n as f64));
        i = j + 1;
    }
    out
}

/// Draws the per-request wait CDFs of every rebalancer (pooled over seeds): the objective's wait
/// on the left (by default the wait until pick-up), the other on the right.
///
/// # Errors
/// [`Error::Draw`] when the file cannot be written.
pub fn wait_cdfs(report: &EvalReport, path: &Path) -> Result<(), Error> {
    register_font();
    let err = |e: &dyn std::fmt::Display| draw_error(path, e);
    let root = BitMapBackend::new(path, (1400, 560)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let title = title(report);
    let root = root
        .titled(&title, ("sans-serif", 24))
        .map_err(|e| err(&e))?;
    let panels = root.split_evenly((1, 2));
    type Field = fn(&crate::metrics::RunReport) -> &Vec<f32>;
    let mut kinds: [(&str, Field); 2] = [
        ("wait until pick-up (min)", |r| &r.pickup_waits_min),
        ("wait for assignment (min)", |r| &r.waits_min),
    ];
    if report.objective == Objective::Assignment {
        kinds.swap(0, 1);
    }
    for (panel, (xlabel, field)) in panels.iter().zip(kinds) {
        let curves: Vec<(String, Vec<(f64, f64)>)> = report
            .rebalancers
            .iter()
            .map(|r| {
                let mut all: Vec<f32> = r
                    .per_seed
                    .iter()
                    .flat_map(|s| field(&s.report).iter().copied())
                    .collect();
                (r.label.to_string(), cdf(&mut all, 600))
            })
            .collect();
        let xmax = curves
            .iter()
            .flat_map(|(_, c)| c.iter().map(|p| p.0))
            .fold(1.0f64, f64::max);
        let mut chart = ChartBuilder::on(panel)
            .margin(16)
            .x_label_area_size(44)
            .y_label_area_size(56)
            .build_cartesian_2d(0.0..xmax * 1.02, 0.0..1.0)
            .map_err(|e| err(&e))?;
        chart
            .configure_mesh()
            .x_desc(xlabel)
            .y_desc("share of requests")
            .label_style(("sans-serif", 15))
            .draw()
            .map_err(|e| err(&e))?;
        for (i, (label, points)) in curves.into_iter().enumerate() {
            let color = COLORS[i % COLORS.len()];
            // Step function: horizontal then vertical between consecutive points.
            let mut steps = Vec::with_capacity(points.len() * 2);
            for w in points.windows(2) {
                steps.push((w[1].0, w[0].1));
                steps.push(w[1]);
            }
            if let Some(first) = points.first() {
                steps.insert(0, *first);
            }
            chart
                .draw_series(LineSeries::new(steps, color.stroke_width(2)))
                .map_err(|e| err(&e))?
                .label(label)
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(3))
                });
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::LowerRight)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .label_font(("sans-serif", 16))
            .draw()
            .map_err(|e| err(&e))?;
    }
    root.present().map_err(|e| err(&e))?;
    Ok(())
}

/// The objective's mean wait against empty-km share, one point per rebalancer (means over
/// seeds, bars of one standard deviation of the wait): the trade-off operators weigh.
///
/// # Errors
/// [`Error::Draw`] when the file cannot be written.
pub fn tradeoff(report: &EvalReport, path: &Path) -> Result<(), Error> {
    register_font();
    let err = |e: &dyn std::fmt::Display| draw_error(path, e);
    let points: Vec<(&str, f64, f64, f64)> = report
        .rebalancers
        .iter()
        .map(|r| {
            let sd = match report.objective {
                Objective::Pickup => r.pickup_wait_min.sd,
                Objective::Assignment => r.mean_wait.sd,
            };
            (
                r.label,
                100.0 * r.empty_km_share.mean,
                r.objective_wait_min,
                sd,
            )
        })
        .collect();
    let (x0, x1) = points
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| {
            (a.min(p.1), b.max(p.1))
        });
    let ymax = points.iter().map(|p| p.2 + p.3).fold(0.1f64, f64::max);
    let pad = ((x1 - x0) * 0.15).max(1.0);
    let root = BitMapBackend::new(path, (900, 640)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let title = title(report);
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 22))
        .margin(20)
        .x_label_area_size(44)
        .y_label_area_size(56)
        .build_cartesian_2d((x0 - pad)..(x1 + pad), 0.0..ymax * 1.15)
        .map_err(|e| err(&e))?;
    chart
        .configure_mesh()
        .x_desc("empty vehicle-km share (%)")
        .y_desc(format!("mean {} (min)", report.objective.describe()))
        .label_style(("sans-serif", 15))
        .draw()
        .map_err(|e| err(&e))?;
    for (i, &(label, x, y, sd)) in points.iter().enumerate() {
        let color = COLORS[i % COLORS.len()];
        chart
            .draw_series(std::iter::once(PathElement::new(
                vec![(x, (y - sd).max(0.0)), (x, y + sd)],
                color.stroke_width(2),
            )))
            .map_err(|e| err(&e))?;
        chart
            .draw_series(std::iter::once(Circle::new((x, y), 7, color.filled())))
            .map_err(|e| err(&e))?;
        chart
            .draw_series(std::iter::once(Text::new(
                label.to_string(),
                (x + pad * 0.08, y + ymax * 0.03),
                ("sans-serif", 18).into_font(),
            )))
            .map_err(|e| err(&e))?;
    }
    root.present().map_err(|e| err(&e))?;
    Ok(())
}

/// One column of the heatmap: which grid of a frame it shows.
type Layer = fn(&crate::eval::Frame) -> &crate::grid::CountGrid;

/// The frame (decision) nearest each of `hours` (hours of the day).
pub fn frames_at(frames: &[crate::eval::Frame], hours: &[u32]) -> Vec<crate::eval::Frame> {
    hours
        .iter()
        .filter_map(|&h| {
            frames
                .iter()
                .min_by_key(|f| (f.minute as i64 - 60 * h as i64).abs())
                .cloned()
        })
        .collect()
}

/// A white-to-`to` colour for `x / max`.
fn shade(x: u32, max: u32, to: RGBColor) -> RGBColor {
    let f = if max == 0 { 0.0 } else { x as f64 / max as f64 };
    let mix = |c: u8| (255.0 - f * (255.0 - c as f64)).round() as u8;
    RGBColor(mix(to.0), mix(to.1), mix(to.2))
}

/// The paper's spatial figures as small multiples: one row per frame (a decision at an hour of
/// the day), columns `V_t` (free vehicles), `R_t` (requests of the interval before) and the
/// rebalancing requests asked for, per cell of the grid (north up), each cell's count written
/// in it; one colour scale per column over the rows.
///
/// # Errors
/// [`Error::Draw`] when the file cannot be written.
pub fn heatmap(frames: &[crate::eval::Frame], title: &str, path: &Path) -> Result<(), Error> {
    register_font();
    let err = |e: &dyn std::fmt::Display| draw_error(path, e);
    let Some(first) = frames.first() else {
        return Err(draw_error(path, &"no decision to draw"));
    };
    let (nx, ny) = (first.free_vehicles.nx(), first.free_vehicles.ny());
    let columns: [(&str, RGBColor, Layer); 3] = [
        ("free vehicles V_t", RGBColor(31, 119, 180), |f| {
            &f.free_vehicles
        }),
        ("requests R_t", RGBColor(214, 39, 40), |f| {
            &f.waiting_requests
        }),
        ("rebalancing requests", RGBColor(44, 160, 44), |f| {
            &f.rebalancing
        }),
    ];
    let cell = 44i32;
    let (label_w, head_h, gap) = (70i32, 70i32, 24i32);
    let panel_w = cell * nx as i32;
    let panel_h = cell * ny as i32;
    let width = label_w + 3 * (panel_w + gap);
    let height = head_h + frames.len() as i32 * (panel_h + gap);
    let root = BitMapBackend::new(path, (width as u32, height as u32)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let font = |size: i32| ("sans-serif", size).into_font();
    root.draw(&Text::new(title.to_string(), (10, 8), font(20)))
        .map_err(|e| err(&e))?;
    for (c, (name, color, get)) in columns.iter().enumerate() {
        let max = frames
            .iter()
            .map(|f| get(f).as_slice().iter().copied().max().unwrap_or(0))
            .max()
            .unwrap_or(0);
        let x0 = label_w + c as i32 * (panel_w + gap);
        root.draw(&Text::new(
            format!("{name} (max {max})"),
            (x0, 40),
            font(14),
        ))
        .map_err(|e| err(&e))?;
        for (r, f) in frames.iter().enumerate() {
            let y0 = head_h + r as i32 * (panel_h + gap);
            if c == 0 {
                let label = format!("{:02}:{:02}", f.minute / 60, f.minute % 60);
                root.draw(&Text::new(label, (8, y0 + panel_h / 2 - 8), font(16)))
                    .map_err(|e| err(&e))?;
            }
            let grid = get(f);
            for iy in 0..ny {
                for ix in 0..nx {
                    let v = grid.as_slice()[iy * nx + ix];
                    // Row 0 is the south: drawn at the bottom.
                    let (px, py) = (x0 + ix as i32 * cell, y0 + (ny - 1 - iy) as i32 * cell);
                    let rect = [(px, py), (px + cell - 1, py + cell - 1)];
                    root.draw(&Rectangle::new(rect, shade(v, max, *color).filled()))
                        .map_err(|e| err(&e))?;
                    root.draw(&Rectangle::new(rect, RGBColor(200, 200, 200)))
                        .map_err(|e| err(&e))?;
                    let ink = if max > 0 && v * 2 > max { WHITE } else { BLACK };
                    root.draw(&Text::new(
                        v.to_string(),
                        (px + 6, py + cell / 2 - 7),
                        font(13).color(&ink),
                    ))
                    .map_err(|e| err(&e))?;
                }
            }
        }
    }
    root.present().map_err(|e| err(&e))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cdf_steps_reach_one_and_keep_ties_exact() {
        let mut v = vec![3.0, 1.0, 1.0, 2.0];
        let c = cdf(&mut v, 100);
        assert_eq!(c, vec![(1.0, 0.0), (1.0, 0.5), (2.0, 0.75), (3.0, 1.0)]);
        let mut big: Vec<f32> = (0..10_000).map(|i| i as f32).collect();
        let c = cdf(&mut big, 100);
        assert!(c.len() <= 102);
        assert_eq!(c.last().unwrap().1, 1.0);
    }
}
