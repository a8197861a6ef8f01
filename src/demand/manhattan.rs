//! The Manhattan day: 19,979 real NYC taxi requests of Sunday 2014-12-21 on the OSM road
//! network of Manhattan (4,197 nodes), NREL HIVE's reference scenario (`data/manhattan/`).
//!
//! The grid is 5 x 5 over the network's bounding box (about 7 x 20 km, so cells of ~1.4 x 4 km
//! along the island): the same shape as the paper's Chicago grid, so one policy file applies to
//! both cities unchanged.

use super::import::{self, ImportReport};
use super::source::FileSource;
use std::path::Path;
use std::sync::Arc;

/// Grid shape of the Manhattan scenario.
pub const GRID: (usize, usize) = (5, 5);
/// The fleet the HIVE reference case runs.
pub const DEFAULT_VEHICLES: usize = 1_300;

/// Loads the bundled day from `data_dir/manhattan/`. Returns the source and the two import
/// reports (network, requests).
///
/// # Errors
/// Missing or unreadable files (the error names the path).
pub fn load(data_dir: &Path) -> Result<(FileSource, ImportReport, ImportReport), import::Error> {
    let dir = data_dir.join("manhattan");
    let (network, net_report) = import::osmnx_network(&dir.join("manhattan_network.json"))?;
    let grid = import::grid_over(&network, GRID.0, GRID.1);
    let (trips, trip_report) =
        import::hive_requests(&dir.join("nyc_20k.csv"), &network, &grid, 500.0)?;
    let source = FileSource {
        name: "manhattan".into(),
        network: Arc::new(network),
        grid,
        trips,
        training_trips: 1_500,
        training_pool: None,
    };
    Ok((source, net_report, trip_report))
}
