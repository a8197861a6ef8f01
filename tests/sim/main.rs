//! Simulator tests against the real library: known answers on tiny networks, properties over
//! random scenarios, the paper's ordering of baselines, and the CLI end to end.

mod architecture;
mod chicago;
mod cli;
mod fork;
mod import;
mod known_answers;
mod ordering;
mod policy;
mod properties;
mod resume;
mod zones;

use fleetrl::demand::synthetic::{self, DemandParams, NetworkParams};
use fleetrl::demand::{Scenario, Trip};
use fleetrl::geom::{BBox, Point};
use fleetrl::grid::Grid;
use fleetrl::network::{EdgeTime, NetworkBuilder, NodeId};
use std::sync::Arc;

/// A folder for one test under Cargo's `target/tmp` (a `tempfile::TempDir`, as the service
/// tests' `Scratch`), removed when the test ends, passed or panicked, so test runs leave
/// nothing in `$TMPDIR`.
pub struct TestDir(tempfile::TempDir);

impl TestDir {
    pub fn new(name: &str) -> Self {
        let dir = tempfile::Builder::new()
            .prefix(&format!("{name}-"))
            .tempdir_in(env!("CARGO_TARGET_TMPDIR"))
            .expect("a folder under CARGO_TARGET_TMPDIR");
        Self(dir)
    }
}

impl std::ops::Deref for TestDir {
    type Target = std::path::Path;

    fn deref(&self) -> &std::path::Path {
        self.0.path()
    }
}

impl AsRef<std::path::Path> for TestDir {
    fn as_ref(&self) -> &std::path::Path {
        self.0.path()
    }
}

impl AsRef<std::ffi::OsStr> for TestDir {
    fn as_ref(&self) -> &std::ffi::OsStr {
        self.0.path().as_os_str()
    }
}

/// 0 - 1 - 2 on a line, 100 m apart; 60 s between 0 and 1, 120 s between 1 and 2, both ways.
pub fn line_scenario(trips: Vec<Trip>) -> Scenario {
    let mut b = NetworkBuilder::new();
    let n: Vec<NodeId> = (0..3)
        .map(|i| b.add_node(Point::new(100.0 * i as f64, 0.0)))
        .collect();
    for (a, c, t) in [(0, 1, 60.0), (1, 2, 120.0)] {
        b.add_edge(n[a], n[c], 100.0, EdgeTime::Constant(t));
        b.add_edge(n[c], n[a], 100.0, EdgeTime::Constant(t));
    }
    let net = Arc::new(b.build().unwrap());
    let grid = Grid::new(
        3,
        1,
        BBox::new(Point::new(-50.0, -50.0), Point::new(250.0, 50.0)),
    )
    .unwrap();
    Scenario::new("line", net, grid, trips).unwrap()
}

pub fn trip(time_s: f64, origin: u32, destination: u32) -> Trip {
    Trip {
        time_s,
        origin: NodeId(origin),
        destination: NodeId(destination),
        passengers: 1,
    }
}

/// A small synthetic day.
pub fn small_synthetic(side: usize, trips: usize, seed: u64) -> Scenario {
    let net = NetworkParams {
        side,
        extent_m: 4000.0,
        seed,
    };
    let (network, grid) = synthetic::city(net, 5, 5);
    synthetic::scenario(
        network,
        grid,
        net.extent_m,
        DemandParams {
            trips,
            seed,
            ..Default::default()
        },
    )
}
