//! fleetrl: rebalance an on-demand fleet with a learned policy, around the operator's own
//! dispatcher (Skordilis et al., NREL, "A Modular and Transferable RL Framework for the Fleet
//! Rebalancing Problem").
//!
//! # Layout
//! - [`geom`]: points in metres, bounding boxes, the WGS84 to local-plane projection.
//! - [`network`]: the directed road network, hourly edge times, shortest routes (next-hop
//!   columns where they fit, landmark A* beyond).
//! - [`grid`]: the Nx x Ny grid: `g`, `G` (aggregate), `G^-1` (disaggregate), snapping to nodes.
//! - [`demand`]: trips and scenarios (network + grid + a day of trips); the synthetic city,
//!   importers (OSMnx JSON, HIVE CSV, Chicago trips), zone networks from GeoJSON, the Chicago
//!   Loop and the bundled Manhattan day.
//! - [`dispatch`]: the dispatcher trait, the free-vehicle spatial index, greedy nearest.
//! - [`rng`]: the one RNG type every seeded choice draws from.
//! - [`sim`]: the simulator loop (Algorithm 1), fleet and request state, events.
//! - [`rebalance`]: the rebalancer trait and NR, RR, SAR*, t-SAR, +1, min-cost flow.
//! - [`scenario`]: the bundled scenarios by name.
//! - [`policy`]: the learned policy: observation and action encoding, the ONNX model (ort).
//! - [`service`]: `fleetrl serve`: snapshots in, advice out to the dispatcher, metrics.
//! - [`metrics`]: KPIs of a run and their spread over seeds.
//! - [`eval`]: multi-seed evaluation of rebalancers, the Table I report and JSON.
//! - [`plot`]: PNG charts (per-request wait CDFs, the wait / empty-km trade-off).
//!
//! The simulator is plain synchronous code: the CLI, the service and the Python bindings all
//! drive the same [`sim::Simulator`].

/// A `u32` index into one of the simulator's plain arrays (nodes, edges, cells, vehicles,
/// requests): a newtype so that one kind of index cannot be passed for another, with `idx()`
/// for indexing.
macro_rules! index_id {
    ($(#[$meta:meta])* $name:ident) => {
        $(#[$meta])*
        #[derive(
            Clone,
            Copy,
            Debug,
            PartialEq,
            Eq,
            PartialOrd,
            Ord,
            Hash,
            serde::Serialize,
            serde::Deserialize,
        )]
        pub struct $name(pub u32);

        impl $name {
            /// The index into the arrays this id numbers.
            #[inline]
            pub const fn idx(self) -> usize {
                self.0 as usize
            }
        }
    };
}

pub mod demand;
pub mod dispatch;
pub mod eval;
pub mod geom;
pub mod grid;
pub mod metrics;
pub mod network;
pub mod plot;
pub mod policy;
pub mod rebalance;
pub mod rng;
pub mod scenario;
pub mod service;
pub mod sim;

/// An error and its sources, `outer: inner: ...`: one line for logs, HTTP messages and Python
/// exceptions, which have no other way to show the chain.
pub fn error_chain(e: &dyn std::error::Error) -> String {
    let mut s = e.to_string();
    let mut cur = e.source();
    while let Some(c) = cur {
        s.push_str(": ");
        s.push_str(&c.to_string());
        cur = c.source();
    }
    s
}
