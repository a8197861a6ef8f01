//! The road network: a directed graph of nodes in the local planar frame, edges with a travel
//! time per hour of day, and shortest travel-time routes.
//!
//! A route is a next hop per node and target (and routing profile): the offset, among the
//! node's out-edges, of the first edge on a shortest travel-time path to the target (the
//! lowest offset among equally short ones). Where the hops come from depends on the network's
//! routing memory ([`DEFAULT_ROUTING_MEMORY`], [`RoadNetwork::with_routing_memory`]): kept
//! next-hop **columns** when every target's fits, else a **search** per drive that settles the
//! same hops.
//!
//! # Layout
//! - `graph`: node and edge ids, hourly edge times, the in-edges the routing reads, errors.
//! - `builder`: [`NetworkBuilder`] (validation, CSR, routing profiles).
//! - `columns`: per-target next-hop columns (one Dijkstra each), their per-profile cache, and
//!   [`RoadNetwork::precompute_columns`], which computes a day's in parallel.
//! - `keys`: the priority queues' keys (exact, 16 bytes; rounded, 8).
//! - `landmarks`: the landmarks' times in fixed point and the ALT lower bound they give.
//! - `search`: the A* search with landmark bounds (ALT), with its AVX2 twin.
//! - `drive`: driving, walking and locating along a route, hour by hour.
//! - this file: [`RoadNetwork`], its accessors and the choice between columns and searches.

mod builder;
mod columns;
mod drive;
mod graph;
mod keys;
mod landmarks;
mod search;
#[cfg(test)]
mod testing;

pub use builder::NetworkBuilder;
pub use columns::{COLUMN_TRIPS_PER_NODE, DEFAULT_ROUTING_MEMORY};
pub use drive::{Drive, Location, hour_of};
pub use graph::{EdgeId, EdgeTime, Error, MAX_NODES, NodeId};
pub use landmarks::LANDMARKS;

use crate::geom::{BBox, Point, Projection};
use columns::{RoutingProfile, Store};
use graph::InEdges;
use landmarks::Landmarks;
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};

/// Searches run, over a network and its clones' own (a clone starts from 0).
#[derive(Debug, Default)]
struct Counter(AtomicUsize);

impl Clone for Counter {
    fn clone(&self) -> Self {
        Counter::default()
    }
}

const NO_HOP: u8 = u8::MAX;

/// A validated road network with its routing profiles. Immutable once built; share it with
/// `Arc`.
#[derive(Clone, Debug)]
pub struct RoadNetwork {
    pos: Vec<Point>,
    out_start: Vec<u32>,
    edge_from: Vec<u32>,
    edge_to: Vec<u32>,
    edge_len_m: Vec<f32>,
    /// Per time profile (a distinct hourly vector of edge times), each edge's time.
    profile_times: Vec<Vec<f32>>,
    /// Per hour, its time profile.
    hour_profile: [u8; 24],
    /// Per time profile, its routing profile.
    profile_routing: Vec<u8>,
    routing_profiles: Vec<RoutingProfile>,
    inc: InEdges,
    projection: Option<Projection>,
    bbox: BBox,
    searches: Counter,
    settled: Counter,
}

impl RoadNetwork {
    pub fn node_count(&self) -> usize {
        self.pos.len()
    }

    pub fn edge_count(&self) -> usize {
        self.edge_to.len()
    }

    #[inline]
    pub fn point(&self, n: NodeId) -> Point {
        self.pos[n.idx()]
    }

    pub fn points(&self) -> &[Point] {
        &self.pos
    }

    /// Bounding box of the nodes.
    pub fn bbox(&self) -> BBox {
        self.bbox
    }

    pub fn projection(&self) -> Option<Projection> {
        self.projection
    }

    /// The out-edges of `n`.
    pub fn out_edges(&self, n: NodeId) -> impl Iterator<Item = EdgeId> + use<> {
        (self.out_start[n.idx()]..self.out_start[n.idx() + 1]).map(EdgeId)
    }

    #[inline]
    pub fn edge_endpoints(&self, e: EdgeId) -> (NodeId, NodeId) {
        (
            NodeId(self.edge_from[e.idx()]),
            NodeId(self.edge_to[e.idx()]),
        )
    }

    #[inline]
    pub fn edge_length_m(&self, e: EdgeId) -> f32 {
        self.edge_len_m[e.idx()]
    }

    /// Travel time of `e` when entered at `hour`.
    #[inline]
    pub fn edge_time_s(&self, e: EdgeId, hour: usize) -> f32 {
        self.profile_times[self.hour_profile[hour] as usize][e.idx()]
    }

    /// The network's speed when entered at `hour`: every edge's length over every edge's time
    /// (a distance-weighted harmonic mean, what a drive over all of it averages), m/s.
    pub fn mean_speed_mps(&self, hour: usize) -> f64 {
        self.speed_over(self.total_length_m(), hour)
    }

    /// [`mean_speed_mps`](Self::mean_speed_mps) at each hour of the day.
    pub fn hourly_mean_speeds_mps(&self) -> [f64; 24] {
        let metres = self.total_length_m();
        std::array::from_fn(|h| self.speed_over(metres, h))
    }

    fn total_length_m(&self) -> f64 {
        self.edge_len_m.iter().map(|&m| m as f64).sum()
    }

    fn speed_over(&self, metres: f64, hour: usize) -> f64 {
        let times = &self.profile_times[self.hour_profile[hour] as usize];
        let seconds: f64 = times.iter().map(|&s| s as f64).sum();
        if seconds > 0.0 { metres / seconds } else { 0.0 }
    }

    /// Number of distinct routing profiles (memory: `n` bytes per target driven to, each).
    pub fn routing_profile_count(&self) -> usize {
        self.routing_profiles.len()
    }

    /// Whether every next-hop column (`n x n` bytes per routing profile) fits in `bytes`.
    pub fn columns_fit(&self, bytes: usize) -> bool {
        let n = self.node_count();
        bytes / self.routing_profiles.len().max(1) / n >= n
    }

    /// The same network holding at most `bytes` of next-hop columns (default
    /// [`DEFAULT_ROUTING_MEMORY`]), with none computed yet. When its columns (`n x n` bytes
    /// per routing profile) do not fit, it keeps none: each drive searches its own route
    /// (A* with [`LANDMARKS`] landmarks, chosen and timed now), the same routes in
    /// `O(n x landmarks)` memory.
    pub fn with_routing_memory(self, bytes: usize) -> Self {
        let columns = self.columns_fit(bytes);
        self.with_columns(columns)
    }

    /// [`with_routing_memory`](Self::with_routing_memory) for a run that will drive about
    /// `trips` trips on this network: it keeps columns only when they fit and the run has at
    /// least [`COLUMN_TRIPS_PER_NODE`] trips a node. A column is a Dijkstra over the whole
    /// network, repaid only by the drives to its target; a short run searches each drive.
    pub fn with_routing_for(self, bytes: usize, trips: usize) -> Self {
        let columns = self.columns_fit(bytes) && trips >= self.columns_pay_from();
        self.with_columns(columns)
    }

    /// Trips from which a run keeps columns ([`with_routing_for`](Self::with_routing_for)).
    pub fn columns_pay_from(&self) -> usize {
        COLUMN_TRIPS_PER_NODE.saturating_mul(self.node_count())
    }

    /// The same network with every column kept (`true`) or each drive searched.
    pub fn with_columns(mut self, columns: bool) -> Self {
        let n = self.node_count();
        for r in 0..self.routing_profiles.len() {
            self.routing_profiles[r].store = if columns {
                Store::columns(n)
            } else {
                let times = &self.profile_times[self.routing_profiles[r].time_profile];
                Store::Search(Arc::new(Landmarks::new(
                    &self.out_start,
                    &self.edge_to,
                    &self.inc,
                    times,
                    &self.inc.times_in(times),
                )))
            };
        }
        self.searches = Counter::default();
        self.settled = Counter::default();
        self
    }

    /// Whether the network keeps a next-hop column per target (they fit its routing memory);
    /// when not, it searches each drive's route, and a caller with many drives at once should
    /// run them in parallel.
    pub fn keeps_every_column(&self) -> bool {
        self.routing_profiles
            .iter()
            .all(|r| matches!(r.store, Store::Columns(_)))
    }

    /// Targets whose next-hop columns are held now, over all routing profiles.
    pub fn columns_computed(&self) -> usize {
        self.routing_profiles
            .iter()
            .map(|r| r.store.resident())
            .sum()
    }

    /// Searches run so far by a network that does not keep columns (one per drive and routing
    /// profile it crosses into).
    pub fn searches(&self) -> usize {
        self.searches.0.load(Ordering::Relaxed)
    }

    /// Nodes settled by those searches, in all.
    pub fn nodes_settled(&self) -> usize {
        self.settled.0.load(Ordering::Relaxed)
    }

    /// Bytes of the landmarks a searching network holds (0 for one that keeps columns).
    pub fn landmark_bytes(&self) -> usize {
        self.routing_profiles
            .iter()
            .map(|r| match &r.store {
                Store::Search(l) => l.bytes(),
                Store::Columns(_) => 0,
            })
            .sum()
    }

    /// The routing profile of `hour`.
    #[inline]
    fn routing_profile_of(&self, hour: usize) -> usize {
        self.profile_routing[self.hour_profile[hour] as usize] as usize
    }
}

#[cfg(test)]
mod tests {
    use super::testing::random_lattice;
    use super::*;

    #[test]
    fn a_run_keeps_columns_only_when_they_fit_and_it_drives_enough_to_repay_them() {
        let net = random_lattice(6, 3);
        let (n, r) = (net.node_count(), net.routing_profile_count());
        let fit = n * n * r;
        assert!(net.columns_fit(fit) && !net.columns_fit(fit - 1));
        assert_eq!(net.columns_pay_from(), COLUMN_TRIPS_PER_NODE * n);
        let many = COLUMN_TRIPS_PER_NODE * n;
        assert!(net.clone().with_routing_for(fit, many).keeps_every_column());
        assert!(
            !net.clone()
                .with_routing_for(fit, many - 1)
                .keeps_every_column()
        );
        assert!(
            !net.clone()
                .with_routing_for(fit - 1, usize::MAX)
                .keeps_every_column()
        );
        assert!(!net.clone().with_columns(false).keeps_every_column());
        assert!(net.clone().with_routing_memory(fit).keeps_every_column());
    }
}
