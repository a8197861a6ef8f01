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
