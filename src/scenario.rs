//! The bundled scenarios by name, for the CLI, the Python bindings and the service alike.
//!
//! - `synthetic`: the generated lattice city (100 nodes, 8 km, 5x5 grid); needs no files.
//! - `worlds`: the randomized training worlds ([`crate::demand::worlds`]): each seed its own
//!   city, demand, window and fleet; `--trips` and `--vehicles` are the world's.
//! - `worlds-tracts`: the same days in boxes cut from Chicago's tract network (real street
//!   grain, the lake and the city's edge as they are; never the transfer table's north box).
//! - `chicago-loop`, `chicago-loop-saturday`, `chicago-loop-tuesday`: the paper's box on
//!   Chicago's tract network ([`crate::demand::chicago`]).
//! - `manhattan`: the real 2014-12-21 day ([`crate::demand::manhattan`]).

use crate::demand::import::{self, ImportReport};
use crate::demand::synthetic::NetworkParams;
use crate::demand::{chicago, manhattan};
use crate::eval::{FileSource, ScenarioSource, SyntheticSource, WorldsSource};
use std::path::{Path, PathBuf};

/// Names [`load`] knows.
pub const NAMES: [&str; 7] = [
    "synthetic",
    "worlds",
    "worlds-tracts",
    "chicago-loop",
    "chicago-loop-saturday",
    "chicago-loop-tuesday",
    "manhattan",
];

/// The scenarios in WGS84 (all but the synthetic city, which is in metres): what the service's
/// shadow mode and replay jobs can run.
pub const ON_A_MAP: [&str; 4] = [
    "chicago-loop",
    "chicago-loop-saturday",
    "chicago-loop-tuesday",
    "manhattan",
];

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("unknown scenario {name:?}; available: {}", NAMES.join(", "))]
    Unknown { name: String },
    #[error("loading the {name} scenario from {data_dir} (see --data-dir or FLEETRL_DATA)")]
    Data {
        name: String,
        data_dir: String,
        source: import::Error,
    },
    #[error("an operator's files")]
    Files(#[source] import::Error),
}

/// A loaded scenario and what the user should know about how it was built.
pub struct Loaded {
    pub source: Box<dyn ScenarioSource>,
    /// Trips per day when the user gives none.
    pub default_trips: usize,
    /// Fleet size when the user gives none.
    pub default_vehicles: usize,
    /// One line each: network, calibration, import reports.
    pub notes: Vec<String>,
}

/// Options of the named scenarios.
#[derive(Clone, Copy, Debug)]
pub struct Options {
    /// Trips of the whole Chicago day that a run samples from.
    pub chicago_day_trips: usize,
    /// Trips of t-SAR's (and MCF's) training sample.
    pub training_trips: usize,
    /// `worlds` and `worlds-tracts`: the forecast's history is this many other days of each
    /// seed's world, each of the day's size; `None`: one day of 1,500 trips.
    pub history_days: Option<usize>,
}

impl Default for Options {
    fn default() -> Self {
        Self {
            chicago_day_trips: chicago::PAPER_DAY_TRIPS,
            training_trips: 1_500,
            history_days: None,
        }
    }
}

/// What a randomized family's forecast comes from.
fn history_note(days: Option<usize>) -> String {
    match days {
        None => "the forecast's history (t-SAR, MCF, the policy's forecast, auto's replays): one \
                 other day of each seed's world, 1,500 trips"
            .into(),
        Some(d) => format!(
            "the forecast's history (t-SAR, MCF, the policy's forecast, auto's replays): {d} \
             other day{} of each seed's world, each of the day's size",
            if d == 1 { "" } else { "s" }
        ),
    }
}

/// The bundled data: `$FLEETRL_DATA`, else the repository's `data/`.
pub fn default_data_dir() -> PathBuf {
    std::env::var_os("FLEETRL_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("data"))
}

/// Loads the scenario `name` (one of [`NAMES`]).
///
/// # Errors
/// An unknown name, or bundled files missing or unreadable under `data_dir`.
pub fn load(name: &str, data_dir: &Path, opts: Options) -> Result<Loaded, Error> {
    let data_err = |source| Error::Data {
        name: name.to_string(),
        data_dir: data_dir.display().to_string(),
        source,
    };
    match name {
        "synthetic" => {
            let net = NetworkParams {
                side: 10,
                extent_m: 8000.0,
                seed: 0,
            };
            let source = SyntheticSource::new(net, 5, 5, opts.training_trips);
            Ok(Loaded {
                source: Box::new(source),
                default_trips: 1_500,
                default_vehicles: 100,
                notes: vec!["synthetic city: 100 nodes over 8 km, 5x5 grid".into()],
            })
        }
        "worlds" => Ok(Loaded {
            source: Box::new(WorldsSource::new().with_history_days(opts.history_days)),
            default_trips: 1_500,
            default_vehicles: 100,
            notes: vec![
                format!(
                    "training worlds: {} cities of 6-16 nodes a side, cells of 0.5-2.5 km, \
                     400-8,000 trips a day in a window of 4-24 h, 0.015-0.15 vehicles a trip; \
                     each seed draws its own trips and fleet",
                    crate::demand::worlds::CITIES
                ),
                history_note(opts.history_days),
            ],
        }),
        "worlds-tracts" => {
            let atlas = crate::demand::tracts::atlas(data_dir).map_err(data_err)?;
            let tracts = atlas.tracts.len();
            let source = WorldsSource::tracts(atlas)
                .map_err(data_err)?
                .with_history_days(opts.history_days);
            Ok(Loaded {
                source: Box::new(source),
                default_trips: 1_500,
                default_vehicles: 100,
                notes: vec![
                    format!(
                        "training worlds on tracts: {} boxes of 4-12 km cut from Chicago's \
                         {tracts} tracts (none overlapping the chicago-north box), the worlds' \
                         days and fleets; each seed draws its own trips and fleet",
                        crate::demand::worlds::TRACT_CITIES
                    ),
                    history_note(opts.history_days),
                ],
            })
        }
        "chicago-loop" | "chicago-loop-saturday" | "chicago-loop-tuesday" => {
            let day = match name {
                "chicago-loop" => chicago::Day::Friday,
                "chicago-loop-saturday" => chicago::Day::Saturday,
                _ => chicago::Day::Tuesday,
            };
            let c = chicago::load(data_dir, day, opts.chicago_day_trips, 0).map_err(data_err)?;
            let cal = &c.calibration;
            let notes = vec![
                format!("taxi trips: {}", c.taxi_report),
                format!(
                    "network: {} tracts ({} dropped, not strongly connected), {} links; travel times: city-wide factor k = {:.2} and own factors for {} of {} links, fitted on {} real trips; held-out {} trips: median abs error {:.1} min ({:.1} with k alone), median rel error {:.0}%",
                    c.source.network.node_count(),
                    c.dropped_tracts,
                    c.source.network.edge_count(),
                    cal.k,
                    cal.edges_calibrated,
                    cal.edges,
                    cal.fit_trips,
                    cal.held_out_trips,
                    cal.median_abs_error_min,
                    cal.global_only_median_abs_error_min,
                    100.0 * cal.median_rel_error
                ),
            ];
            let mut source = c.source;
            source.training_trips = opts.training_trips;
            Ok(Loaded {
                source: Box::new(source),
                default_trips: 1_500,
                default_vehicles: 100,
                notes,
            })
        }
        "manhattan" => {
            let (mut source, net_report, trip_report): (FileSource, ImportReport, ImportReport) =
                manhattan::load(data_dir).map_err(data_err)?;
            source.training_trips = opts.training_trips;
            Ok(Loaded {
                default_trips: source.trips.len(),
                default_vehicles: manhattan::DEFAULT_VEHICLES,
                source: Box::new(source),
                notes: vec![
                    format!("network: {net_report}"),
                    format!("requests: {trip_report}"),
                ],
            })
        }
        other => Err(Error::Unknown {
            name: other.to_string(),
        }),
    }
}

/// An operator's own day: its road network (OSMnx node-link JSON) and requests (a HIVE-style
/// CSV), on an `nx x ny` grid over the network's box; t-SAR's forecast is a sample of
/// `training_trips` of the same day. The notes are the two import reports and the first bad
/// rows. What `fleetrl eval --scenario files` and training on an operator's demand use.
///
/// # Errors
/// A file that does not import (unreadable, no usable row).
pub fn files(
    network: &Path,
    trips: &Path,
    history: &[std::path::PathBuf],
    nx: usize,
    ny: usize,
    training_trips: usize,
) -> Result<Loaded, Error> {
    // Each report, then its first bad rows.
    fn noted(notes: &mut Vec<String>, what: String, report: &import::ImportReport, at: &str) {
        notes.push(format!("{what}: {report}"));
        notes.extend(report.bad_rows(at));
    }
    let (net, net_report) = import::osmnx_network(network).map_err(Error::Files)?;
    let mut notes = Vec::new();
    noted(
        &mut notes,
        format!("network {}", network.display()),
        &net_report,
        "entry",
    );
    let grid = import::grid_over(&net, nx, ny);
    let (day, trip_report) =
        import::hive_requests(trips, &net, &grid, 500.0).map_err(Error::Files)?;
    noted(
        &mut notes,
        format!("requests {}", trips.display()),
        &trip_report,
        "line",
    );
    let default_trips = day.len();
    // Other days, the forecast's history: their requests pooled (the forecast, rescaled by
    // trips, is their mean day).
    let mut pool = Vec::new();
    for h in history {
        let (days, report) = import::hive_requests(h, &net, &grid, 500.0).map_err(Error::Files)?;
        noted(
            &mut notes,
            format!("history {}", h.display()),
            &report,
            "line",
        );
        pool.extend(days);
    }
    let training_pool = (!history.is_empty()).then(|| {
        pool.sort_by(|a, b| a.time_s.total_cmp(&b.time_s));
        pool
    });
    let training_trips = match &training_pool {
        Some(p) => p.len(),
        None => training_trips.min(day.len()),
    };
    let source = crate::eval::FileSource {
        name: trips
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| "files".into()),
        network: std::sync::Arc::new(net),
        grid,
        training_trips,
        training_pool,
        trips: day,
    };
    Ok(Loaded {
        source: Box::new(source),
        default_trips,
        default_vehicles: 100,
        notes,
    })
}
