//! The road network: a directed graph of nodes in the local planar frame, edges with a travel
//! time per hour of day, and shortest travel-time routes.
//!
//! Layout is CSR (petgraph `Csr` style): the out-edges of node `u` are the edge ids
//! `out_start[u]..out_start[u + 1]`. A route is a next hop per node and target (and distinct
//! hourly time profile): the offset, among the node's out-edges, of the first edge on a
//! shortest travel-time path to the target (the lowest offset among equally short ones). A
//! vehicle chooses its next edge at every node with the hops of the hour it reaches that node,
//! and traverses the edge in the time of the hour it enters it.
//!
//! Where the hops come from depends on the network's routing memory
//! ([`DEFAULT_ROUTING_MEMORY`], [`RoadNetwork::with_routing_memory`]):
//! - **Columns**, when every target's fits (one byte per node and target, per routing
//!   profile): a column is one Dijkstra on the reversed graph (array heap, next hops kept
//!   while relaxing), computed the first time a target is driven to and kept;
//!   [`RoadNetwork::prefetch`] computes a day's targets in parallel before it starts. The hot
//!   loop only reads arrays.
//! - **Searches**, when they do not: each drive searches from its target back to its start,
//!   A* over the reversed graph with landmark bounds (ALT), and stops once the start is
//!   settled. Every node of the route is settled before the start, with the hop its column
//!   would hold (the bound is shrunk so that a node whose hop ties another's is settled after
//!   it), so the routes are the same; memory is the landmarks' (`48 x 2 x 4` bytes per node,
//!   six cache lines a node, read whole: the bound takes every landmark, eight at a time, in
//!   exact integer arithmetic on fixed-point times; AVX2 where the CPU has it). The search
//!   asks for a node's lines and in-edges as soon as it reaches the node, and for the lines
//!   of the next node's in-neighbours as soon as its queue says which node is next.
//!
//! Profiles whose times are a uniform scaling of another's (a city-wide hourly speed factor,
//! the common case) share its routes.

use crate::geom::{BBox, Point, Projection};
use petgraph::algo::kosaraju_scc;
use petgraph::graph::{DiGraph, NodeIndex};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, OnceLock};

/// Index of a node in a [`RoadNetwork`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
pub struct NodeId(pub u32);

/// Index of an edge in a [`RoadNetwork`] (CSR order: grouped by source node).
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
pub struct EdgeId(pub u32);

impl NodeId {
    #[inline]
    pub fn idx(self) -> usize {
        self.0 as usize
    }
}

impl EdgeId {
    #[inline]
    pub fn idx(self) -> usize {
        self.0 as usize
    }
}

/// Travel time of an edge, in seconds.
#[derive(Clone, Debug, PartialEq)]
pub enum EdgeTime {
    /// The same at every hour of the day.
    Constant(f32),
    /// One value per hour of day, 0..24 from midnight.
    Hourly([f32; 24]),
}

impl EdgeTime {
    fn at(&self, hour: usize) -> f32 {
        match self {
            EdgeTime::Constant(t) => *t,
            EdgeTime::Hourly(ts) => ts[hour],
        }
    }
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum Error {
    #[error("the network has no nodes")]
    Empty,
    #[error("node {node} has a non-finite position ({x}, {y})")]
    BadNode { node: usize, x: f64, y: f64 },
    #[error(
        "edge {edge} ({from} -> {to}) refers to a node that does not exist (the network has {nodes} nodes)"
    )]
    UnknownNode {
        edge: usize,
        from: usize,
        to: usize,
        nodes: usize,
    },
    #[error("edge {edge} is a self-loop at node {node}")]
    SelfLoop { edge: usize, node: usize },
    #[error("edge {edge} has length {length} m; lengths must be finite and >= 0")]
    BadLength { edge: usize, length: f32 },
    #[error("edge {edge} has travel time {time} s at hour {hour}; times must be finite and > 0")]
    BadTime { edge: usize, hour: usize, time: f32 },
    #[error("node {node} has {degree} outgoing edges; at most 254 are supported")]
    DegreeTooHigh { node: usize, degree: usize },
    #[error("the network has {nodes} nodes; at most {MAX_NODES} are supported")]
    TooManyNodes { nodes: usize },
    #[error(
        "the network is not strongly connected: {components} components, the largest holds {largest} of {nodes} nodes (keep only it with NetworkBuilder::keep_largest_strongly_connected)"
    )]
    NotStronglyConnected {
        components: usize,
        largest: usize,
        nodes: usize,
    },
}

/// Collects nodes and edges, then validates them in [`build`](Self::build).
#[derive(Clone, Debug, Default)]
pub struct NetworkBuilder {
    points: Vec<Point>,
    edges: Vec<(u32, u32, f32, EdgeTime)>,
    projection: Option<Projection>,
}

impl NetworkBuilder {
    pub fn new() -> Self {
        Self::default()
    }

    /// Records the projection the points were made with, so positions can be turned back into
    /// latitude and longitude.
    pub fn projection(mut self, projection: Projection) -> Self {
        self.projection = Some(projection);
        self
    }

    pub fn add_node(&mut self, p: Point) -> NodeId {
        self.points.push(p);
        NodeId(self.points.len() as u32 - 1)
    }

    /// Adds a directed edge of `length_m` metres.
    pub fn add_edge(&mut self, from: NodeId, to: NodeId, length_m: f32, time: EdgeTime) {
        self.edges.push((from.0, to.0, length_m, time));
    }

    pub fn node_count(&self) -> usize {
        self.points.len()
    }

    pub fn point(&self, n: NodeId) -> Point {
        self.points[n.idx()]
    }

    /// Drops every node outside the largest strongly connected component (and their edges),
    /// renumbering the rest in their original order. Imported road networks often hold one-way
    /// stubs that a vehicle could enter and never leave. Returns the old id of each kept node.
    pub fn keep_largest_strongly_connected(&mut self) -> Vec<NodeId> {
        let g = self.petgraph_topology();
        let comps = kosaraju_scc(&g);
        let Some(largest) = comps.iter().max_by_key(|c| c.len()) else {
            return Vec::new();
        };
        let mut keep = vec![false; self.points.len()];
        for n in largest {
            keep[n.index()] = true;
        }
        let mut new_id = vec![u32::MAX; self.points.len()];
        let mut kept = Vec::new();
        let mut points = Vec::new();
        for (i, p) in self.points.iter().enumerate() {
            if keep[i] {
                new_id[i] = points.len() as u32;
                points.push(*p);
                kept.push(NodeId(i as u32));
            }
        }
        let edges = std::mem::take(&mut self.edges)
            .into_iter()
            .filter(|(a, b, _, _)| keep[*a as usize] && keep[*b as usize])
            .map(|(a, b, l, t)| (new_id[a as usize], new_id[b as usize], l, t))
            .collect();
        self.points = points;
        self.edges = edges;
        kept
    }

    fn petgraph_topology(&self) -> DiGraph<(), ()> {
        let mut g = DiGraph::with_capacity(self.points.len(), self.edges.len());
        for _ in &self.points {
            g.add_node(());
        }
        let n = self.points.len() as u32;
        for (a, b, _, _) in &self.edges {
            if *a < n && *b < n {
                g.add_edge(NodeIndex::new(*a as usize), NodeIndex::new(*b as usize), ());
            }
        }
        g
    }

    /// Validates the network and precomputes the routing tables.
    ///
    /// # Errors
    /// Any [`Error`]: no nodes, non-finite positions, edges to unknown nodes, self-loops,
    /// non-positive or non-finite times, a node of degree > 254, or a graph that is not
    /// strongly connected (some trip could never end).
    pub fn build(self) -> Result<RoadNetwork, Error> {
        let n = self.points.len();
        if n == 0 {
            return Err(Error::Empty);
        }
        if n > MAX_NODES {
            return Err(Error::TooManyNodes { nodes: n });
        }
        for (i, p) in self.points.iter().enumerate() {
            if !p.is_finite() {
                return Err(Error::BadNode {
                    node: i,
                    x: p.x,
                    y: p.y,
                });
            }
        }
        for (i, (a, b, len, time)) in self.edges.iter().enumerate() {
            let (a, b) = (*a as usize, *b as usize);
            if a >= n || b >= n {
                return Err(Error::UnknownNode {
                    edge: i,
                    from: a,
                    to: b,
                    nodes: n,
                });
            }
            if a == b {
                return Err(Error::SelfLoop { edge: i, node: a });
            }
            if !len.is_finite() || *len < 0.0 {
                return Err(Error::BadLength {
                    edge: i,
                    length: *len,
                });
            }
            for hour in 0..24 {
                let t = time.at(hour);
                if !t.is_finite() || t <= 0.0 {
                    return Err(Error::BadTime {
                        edge: i,
                        hour,
                        time: t,
                    });
                }
            }
        }
        let comps = kosaraju_scc(&self.petgraph_topology());
        if comps.len() > 1 {
            return Err(Error::NotStronglyConnected {
                components: comps.len(),
                largest: comps.iter().map(|c| c.len()).max().unwrap_or(0),
                nodes: n,
            });
        }

        // CSR: stable sort by source keeps the builder's order among a node's out-edges.
        let mut edges = self.edges;
        edges.sort_by_key(|e| e.0);
        let mut out_start = vec![0u32; n + 1];
        for (a, _, _, _) in &edges {
            out_start[*a as usize + 1] += 1;
        }
        for i in 0..n {
            let degree = out_start[i + 1] as usize;
            if degree > 254 {
                return Err(Error::DegreeTooHigh { node: i, degree });
            }
            out_start[i + 1] += out_start[i];
        }
        let edge_from: Vec<u32> = edges.iter().map(|e| e.0).collect();
        let edge_to: Vec<u32> = edges.iter().map(|e| e.1).collect();
        let edge_len_m: Vec<f32> = edges.iter().map(|e| e.2).collect();

        // Distinct hourly time vectors become profiles.
        let mut profile_times: Vec<Vec<f32>> = Vec::new();
        let mut hour_profile = [0u8; 24];
        for (hour, slot) in hour_profile.iter_mut().enumerate() {
            let times: Vec<f32> = edges.iter().map(|e| e.3.at(hour)).collect();
            let p = match profile_times.iter().position(|t| *t == times) {
                Some(p) => p,
                None => {
                    profile_times.push(times);
                    profile_times.len() - 1
                }
            };
            *slot = p as u8;
        }

        let inc = InEdges::new(n, &edge_from, &edge_to, &out_start);

        let mut routes: Vec<Routes> = Vec::new();
        let mut profile_route = Vec::with_capacity(profile_times.len());
        for (p, times) in profile_times.iter().enumerate() {
            let shared = routes
                .iter()
                .position(|r| is_uniform_scaling(&profile_times[r.profile], times));
            let r = match shared {
                Some(r) => r,
                None => {
                    routes.push(Routes {
                        profile: p,
                        arcs: inc.arcs(times),
                        store: Store::columns(n),
                    });
                    routes.len() - 1
                }
            };
            profile_route.push(r as u8);
        }
        let bbox = BBox::around(self.points.iter().copied()).expect("n > 0");
        Ok(RoadNetwork {
            pos: self.points,
            out_start,
            edge_from,
            edge_to,
            edge_len_m,
            profile_times,
            hour_profile,
            profile_route,
            routes,
            inc,
            projection: self.projection,
            bbox,
            searches: Counter::default(),
            settled: Counter::default(),
        }
        .with_routing_memory(DEFAULT_ROUTING_MEMORY))
    }
}

/// True when `b` is `a` times one positive factor (within float noise): same shortest paths.
fn is_uniform_scaling(a: &[f32], b: &[f32]) -> bool {
    let Some((&a0, &b0)) = a.first().zip(b.first()) else {
        return true;
    };
    let k = b0 as f64 / a0 as f64;
    a.iter()
        .zip(b)
        .all(|(&x, &y)| ((x as f64) * k - y as f64).abs() <= 1e-6 * y as f64)
}

/// The in-edges of every node, as CSR (for Dijkstra towards a target).
#[derive(Clone, Debug)]
struct InEdges {
    start: Vec<u32>,
    from: Vec<u32>,
    edge: Vec<u32>,
    /// The edge's offset among its tail's out-edges (the next hop it is).
    offset: Vec<u8>,
}

impl InEdges {
    fn new(n: usize, edge_from: &[u32], edge_to: &[u32], out_start: &[u32]) -> Self {
        let mut start = vec![0u32; n + 1];
        for &v in edge_to {
            start[v as usize + 1] += 1;
        }
        for i in 0..n {
            start[i + 1] += start[i];
        }
        let mut fill = start.clone();
        let m = edge_to.len();
        let (mut from, mut edge, mut offset) = (vec![0u32; m], vec![0u32; m], vec![0u8; m]);
        for (k, (&u, &v)) in edge_from.iter().zip(edge_to).enumerate() {
            let slot = fill[v as usize] as usize;
            from[slot] = u;
            edge[slot] = k as u32;
            offset[slot] = (k as u32 - out_start[u as usize]) as u8;
            fill[v as usize] += 1;
        }
        Self {
            start,
            from,
            edge,
            offset,
        }
    }

    /// `times` (per edge id) in in-edge order, so Dijkstra reads them in sequence.
    fn times_in(&self, times: &[f32]) -> Box<[f32]> {
        self.edge.iter().map(|&e| times[e as usize]).collect()
    }

    /// The in-edges as Dijkstra towards a target reads them, with `times` (per edge id).
    fn arcs(&self, times: &[f32]) -> Box<[InArc]> {
        (self.from.iter().zip(&self.offset).zip(&self.edge))
            .map(|((&from, &offset), &e)| InArc {
                tail_hop: from << 8 | offset as u32,
                time: times[e as usize],
            })
            .collect()
    }
}

/// Nodes a network may have: an in-arc packs its tail in 24 bits.
pub const MAX_NODES: usize = (1 << 24) - 1;

/// An in-edge of a node for a search towards a target: its tail and the hop the edge is
/// there (its offset among the tail's out-edges), packed, and its time: 8 bytes, a node's
/// in-edges in one cache line.
#[derive(Clone, Copy, Debug)]
struct InArc {
    tail_hop: u32,
    time: f32,
}

impl InArc {
    #[inline]
    fn tail(self) -> usize {
        (self.tail_hop >> 8) as usize
    }

    #[inline]
    fn hop(self) -> u8 {
        self.tail_hop as u8
    }
}

/// The next hop of every node towards `target` under `times` (the out-edge's offset among the
/// node's out-edges; [`NO_HOP`] at the target and where it is unreachable): Dijkstra on the
/// reversed graph over plain arrays, a binary heap with lazy deletion, the hop kept while
/// relaxing. A node's hop is the out-edge minimising its time plus its head's time to the
/// target, the lowest offset among equal ones: every candidate is relaxed from its settled head
/// (sums added from the target outwards, as petgraph's `dijkstra` adds them), a smaller sum
/// replaces the hop, an equal one with a lower offset too, unless its head is no nearer the
/// target than the node (an edge so short that f64 rounding absorbs it): a hop always leads
/// to a node settled earlier, so no route can loop.
fn column(
    target: usize,
    inc: &InEdges,
    arcs: &[InArc],
    dist: &mut Vec<f64>,
    heap: &mut Heap,
) -> Box<[u8]> {
    let n = inc.start.len() - 1;
    dist.clear();
    dist.resize(n, f64::INFINITY);
    heap.clear();
    let mut hop = vec![NO_HOP; n].into_boxed_slice();
    dist[target] = 0.0;
    heap.push(pack(0.0, target as u32));
    while let Some(k) = heap.pop() {
        let (d, v) = unpack(k);
        if d > dist[v] {
            continue;
        }
        let (lo, hi) = (inc.start[v] as usize, inc.start[v + 1] as usize);
        for &a in &arcs[lo..hi] {
            let (u, offset) = (a.tail(), a.hop());
            let nd = d + a.time as f64;
            if nd < dist[u] {
                dist[u] = nd;
                hop[u] = offset;
                heap.push(pack(nd, u as u32));
            } else if nd == dist[u] && d < nd && offset < hop[u] {
                hop[u] = offset;
            }
        }
    }
    hop[target] = NO_HOP;
    hop
}

/// Dijkstra's queue: a min-heap of (time, node) packed in one integer. A non-negative `f64`'s
/// bits order as the numbers do, so one `u128` comparison replaces a float comparison and a
/// tie-break (a third less time than `f64::total_cmp` on Manhattan; a radix heap on the same
/// keys was slower, the bits of nearby times differ too high up).
type Heap = std::collections::BinaryHeap<std::cmp::Reverse<u128>>;

#[inline]
fn pack(d: f64, node: u32) -> std::cmp::Reverse<u128> {
    std::cmp::Reverse(((d.to_bits() as u128) << 32) | node as u128)
}

#[inline]
fn unpack(k: std::cmp::Reverse<u128>) -> (f64, usize) {
    (
        f64::from_bits((k.0 >> 32) as u64),
        (k.0 & 0xffff_ffff) as usize,
    )
}

/// The next hops of one routing profile (the hours whose times are `profile`'s, up to a
/// factor).
#[derive(Clone, Debug)]
struct Routes {
    /// The profile whose times the routes are computed with.
    profile: usize,
    /// The in-edges with its times ([`InEdges::arcs`]).
    arcs: Box<[InArc]>,
    store: Store,
}

/// Routing memory a network may hold in next-hop columns unless told otherwise
/// ([`RoadNetwork::with_routing_memory`]): 64 MiB, every column of a network of up to 8,192
/// nodes (one routing profile); over that, each drive searches its own route. On the synthetic
/// lattice's 150,000-trip day searching is 1.27x faster at 8,100 nodes (1.60 s against 2.03 s
/// with columns; session 12), 2.3x faster at 16,384 (session 10), and 1.3x slower at 4,096
/// (0.96-0.99 s against 0.73-0.74 s). Whether a run that fits them keeps them is
/// [`COLUMN_TRIPS_PER_NODE`]'s rule.
pub const DEFAULT_ROUTING_MEMORY: usize = 64 << 20;

/// Trips a node from which a run keeps columns that fit ([`RoadNetwork::with_routing_for`]):
/// the two are level at ~27 on the synthetic lattice's 150,000-trip day (session 12, the
/// search's bound in fixed point and AVX2): at 26 (5,776 nodes) searched 1.17-1.27 s, columns
/// 1.27-1.30 s; at 31 (4,900 nodes) columns are 1.1x faster (0.94-0.95 s against 1.04-1.12 s),
/// at 37 (4,096 nodes) 1.3x; at 18.5 (8,100 nodes) searching is 1.27x faster, and at 4.5 (the
/// Manhattan day, 18,843 trips on 4,197 nodes) faster still. (Session 10's search was level
/// with columns at ~18.)
pub const COLUMN_TRIPS_PER_NODE: usize = 28;

/// Landmarks of a network that searches each drive ([`Store::Search`]), `2 x 4` bytes each per
/// node (25 MB at 65,536 nodes), every one bounding every search. On the 256 x 256 lattice's
/// day a search settles 597 nodes with the 48, and the whole day ran 9.65-9.69 s against
/// 10.14-10.17 s with 32 (717 settled) and 10.0-10.8 s with 64 (529 settled, 32 MB; session
/// 12, with the bound in fixed point and AVX2). Before those, in session 11, 48 settled 11 %
/// fewer nodes than 32 and ran 7-30 % slower: a bound cost about what its lines cost to fetch.
pub const LANDMARKS: usize = 48;

/// Where a routing profile's next hops come from.
#[derive(Clone, Debug)]
enum Store {
    /// Every column kept once computed: all of them fit the routing memory (`n x n` bytes per
    /// routing profile: 8,192 nodes at the default, one profile).
    Columns(Box<[OnceLock<Box<[u8]>>]>),
    /// No columns: each drive searches from its target back to where it starts, A* over the
    /// reversed graph with landmark bounds ([`Landmarks`]), and stops once the start is
    /// settled. The nodes of the route are settled first, each with the hop its column would
    /// hold, so the route is the same; memory is the landmarks' and one search's scratch.
    Search(Arc<Landmarks>),
}

impl Store {
    fn columns(n: usize) -> Self {
        Store::Columns((0..n).map(|_| OnceLock::new()).collect())
    }

    fn resident(&self) -> usize {
        match self {
            Store::Columns(c) => c.iter().filter(|c| c.get().is_some()).count(),
            Store::Search(_) => 0,
        }
    }
}

/// Shortest times from and to a few landmarks, the lower bounds of A* (ALT, Goldberg and
/// Harrelson 2005): by the triangle inequality the time from a start `s` to a node `u` is at
/// least `d(L, u) - d(L, s)` and `d(s, L) - d(u, L)` for every landmark `L`. The times are
/// held as whole quanta (fixed point), so a bound is integer arithmetic, exact but for each
/// time's rounding down to a quantum.
#[derive(Debug)]
struct Landmarks {
    /// Per node `u`, [`GROUPS`] cache lines, one per group of [`LANES`] landmarks: the
    /// times from each of the group's landmarks to `u` and from `u` to each, in whole
    /// [`quantum`](Self::quantum)s rounded down (`lines[u][g]`). A search reads a
    /// node's lines once, when it discovers it, and bounds with every landmark, eight at a
    /// time.
    lines: Box<[[Line; GROUPS]]>,
    /// Seconds in a quantum of `lines`: a power of two, so that the longest time is at most
    /// `2^30` quanta (differences fit an `i32`).
    quantum: f64,
    /// The bound's factor, just below 1 (see [`Landmarks::new`]), or 0 where the network's
    /// times leave no margin: the search is then plain Dijkstra.
    shrink: f64,
    /// Whether the search's keys are [`Near`]: wherever there is a margin, which covers their
    /// rounding (without one, plain Dijkstra, the keys are exact).
    near: bool,
}

/// A node's times from and to one group of [`LANES`] landmarks: one cache line.
#[derive(Clone, Copy, Debug, Default)]
#[repr(C, align(64))]
struct Line {
    from: [i32; LANES],
    to: [i32; LANES],
}

/// Landmarks a bound takes at a time (a row is a whole number of these).
const LANES: usize = 8;

/// Lines of a node's landmark times: a whole number, known when compiled, so a bound and its
/// prefetches are straight-line code.
const GROUPS: usize = LANDMARKS / LANES;

const _: () = assert!(LANDMARKS.is_multiple_of(LANES));

impl Landmarks {
    /// [`LANDMARKS`] landmarks (or every node, if fewer) chosen farthest first (each the node
    /// of the largest round-trip time to the nearest one chosen, the first the farthest from
    /// node 0; ties to the lowest id), with their times under `times` (per edge id) and
    /// `times_in` (the same, in in-edge order).
    fn new(
        out_start: &[u32],
        edge_to: &[u32],
        inc: &InEdges,
        times: &[f32],
        times_in: &[f32],
    ) -> Self {
        let n = out_start.len() - 1;
        let k = LANDMARKS.min(n);
        let both = |l: usize| {
            rayon::join(
                || distances(l, out_start, edge_to, times),
                || distances(l, &inc.start, &inc.from, times_in),
            )
        };
        let (from0, to0) = both(0);
        let mut nearest: Vec<f64> = from0.iter().zip(&to0).map(|(a, b)| a + b).collect();
        // No time between two nodes is longer than through node 0: the quantum from that.
        let longest_0 = |d: &[f64]| d.iter().copied().fold(0.0, f64::max);
        let reach = longest_0(&from0) + longest_0(&to0);
        let max_quanta = (1u64 << 30) as f64;
        let mut quantum = if reach > 0.0 {
            (reach / max_quanta).log2().ceil().exp2()
        } else {
            1.0
        };
        while reach / quantum > max_quanta {
            quantum *= 2.0;
        }
        // Times are never negative: truncation is the floor.
        let quanta = |d: f64| (d / quantum) as i32;
        let mut lines = vec![[Line::default(); GROUPS]; n].into_boxed_slice();
        let mut longest: f64 = 0.0;
        for i in 0..k {
            let l = (0..n)
                .into_par_iter()
                .max_by(|&a, &b| nearest[a].total_cmp(&nearest[b]).then(b.cmp(&a)))
                .expect("n > 0");
            let (from, to) = both(l);
            let (g, j) = (i / LANES, i % LANES);
            let longest_i = lines
                .par_iter_mut()
                .zip(&mut nearest)
                .zip(from.par_iter().zip(&to))
                .map(|((line, nearest), (&from, &to))| {
                    line[g].from[j] = quanta(from);
                    line[g].to[j] = quanta(to);
                    *nearest = nearest.min(from + to);
                    from.max(to)
                })
                .reduce(|| 0.0, f64::max);
            longest = longest.max(longest_i);
        }
        // Exactness: a node whose hop ties another's (the same time to the target through
        // either) must be settled after it, so across every edge the bound must fall by less
        // than the edge's time, by more than the queue keys' rounding. Across an edge of time
        // `c` a true bound falls by at most `c` (the triangle inequality). A stored time is
        // rounded down by less than a quantum, so each term of a bound (a difference of two)
        // is less than a quantum off, and so is the bound, computed in exact integers; across
        // the edge it falls by less than `c + 2 quanta`, shrunk by less than `(1 - margin) x`
        // that. A [`Near`] key rounds a time of up to twice the longest down by less than
        // `2^-27` of the longest. So `margin x` the shortest edge must exceed two quanta and
        // that rounding: it is twice that (and `2^-20` more, far above f64's rounding of the
        // sums). Session 10's bound, in f32, needed ten f32 steps of the longest time: a
        // margin 55 times as wide on the 256 x 256 lattice, whose search settled 19 % more
        // nodes (session 12).
        let min_time = times.iter().copied().fold(f32::INFINITY, f32::min) as f64;
        let key_rounding = longest / (1u64 << 27) as f64;
        let margin = 2.0 * (2.0 * quantum + key_rounding) / min_time + 1.0 / (1u64 << 20) as f64;
        let shrink = if margin < 0.5 { 1.0 - margin } else { 0.0 };
        Self {
            lines,
            quantum,
            shrink,
            near: shrink > 0.0,
        }
    }

    /// Bytes held.
    fn bytes(&self) -> usize {
        std::mem::size_of_val(&*self.lines)
    }
}

/// A lower bound on the time from a start to a node, in quanta, from their landmark lines
/// (`node`'s and `start`'s): the best of every landmark's, a line of [`LANES`] at a time (SIMD:
/// lane `j` of four arrays at once).
#[inline(always)]
#[allow(clippy::needless_range_loop)]
fn bound(node: &[Line; GROUPS], start: &[Line; GROUPS]) -> u32 {
    let mut best = [0i32; LANES];
    for (a, b) in node.iter().zip(start) {
        for j in 0..LANES {
            let x = (a.from[j] - b.from[j]).max(b.to[j] - a.to[j]);
            best[j] = best[j].max(x);
        }
    }
    best.into_iter().fold(0, i32::max) as u32
}

/// Asks for the cache line of `x` (a hint: no effect on results; none off x86-64).
#[inline(always)]
fn prefetch<T>(x: &T) {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::{_MM_HINT_T0, _mm_prefetch};
        // SAFETY: a prefetch never faults, and `x` is a valid reference anyway.
        unsafe { _mm_prefetch::<_MM_HINT_T0>((x as *const T).cast::<i8>()) };
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = x;
}

/// Shortest times from `source` to every node over the CSR `start`/`adj` with weights `w` in
/// the same order (the out-edges for times from it, the in-edges for times to it).
///
/// The queue's keys are 8 bytes ([`Near`]: a time rounded down by under `2^-28` of itself),
/// so a node may come out a hair before one nearer; it is scanned with its time as it then is,
/// and again whenever that time improves, so every time ends as the least over paths, as in
/// an exact-order Dijkstra (loading the 256 x 256 day took 0.1-0.15 s less than with 16-byte
/// exact keys; session 12).
fn distances(source: usize, start: &[u32], adj: &[u32], w: &[f32]) -> Vec<f64> {
    let n = start.len() - 1;
    let mut dist = vec![f64::INFINITY; n];
    let mut heap = std::collections::BinaryHeap::new();
    dist[source] = 0.0;
    heap.push(Near::new(0.0, source as u32));
    while let Some(key) = heap.pop() {
        let v = key.node();
        let d = dist[v];
        // A stale key: its time was improved (and queued again) since.
        if key.time() > d {
            continue;
        }
        let (lo, hi) = (start[v] as usize, start[v + 1] as usize);
        for (&u, &t) in adj[lo..hi].iter().zip(&w[lo..hi]) {
            let nd = d + t as f64;
            if nd < dist[u as usize] {
                dist[u as usize] = nd;
                heap.push(Near::new(nd, u));
            }
        }
    }
    dist
}

/// One search's arrays, reused by the next on the same thread: what a node holds is current
/// when its stamp is the search's `round`, so starting one costs nothing.
#[derive(Debug, Default)]
struct Search {
    round: u16,
    /// Per node, together: four to a cache line.
    nodes: Vec<SearchNode>,
    /// The queue of a search with landmark bounds: 8-byte keys ([`Near`]), in a 4-ary heap
    /// (3-4 % off the 256 x 256 day against std's binary heap; level with the 16-byte keys
    /// of session 10).
    near: dary_heap::QuaternaryHeap<Near>,
    /// The queue of a search without a margin (plain Dijkstra): exact keys.
    exact: dary_heap::QuaternaryHeap<std::cmp::Reverse<u128>>,
}

/// What one search looks for: the route from `start` to `target` under routing profile
/// `route`, bounded by `landmarks`, in the scratch round `round`.
#[derive(Clone, Copy)]
struct Query<'a> {
    landmarks: &'a Landmarks,
    route: usize,
    target: usize,
    start: usize,
    round: u16,
}

/// A search's queue key: a node and its time (`f64`, non-negative), ordered by time, then
/// node.
trait Key: Ord + Copy {
    fn new(time: f64, node: u32) -> Self;
    fn time(self) -> f64;
    fn node(self) -> usize;
}

impl Key for std::cmp::Reverse<u128> {
    #[inline]
    fn new(time: f64, node: u32) -> Self {
        pack(time, node)
    }

    #[inline]
    fn time(self) -> f64 {
        unpack(self).0
    }

    #[inline]
    fn node(self) -> usize {
        unpack(self).1
    }
}

/// A key in 8 bytes: the time's `f64` bits with the low 24 (of the mantissa's 52) replaced by
/// the node ([`MAX_NODES`]), so the time is rounded down by less than `2^-28` of itself.
/// Cheaper to move and compare than [`pack`]'s 16 bytes; exact enough wherever the landmark
/// bound's margin holds ([`Landmarks::new`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
struct Near(std::cmp::Reverse<u64>);

impl Near {
    /// The key's bits that hold the node: every node id fits them ([`MAX_NODES`]).
    const NODE: u64 = MAX_NODES as u64;
}

impl Key for Near {
    #[inline]
    fn new(time: f64, node: u32) -> Self {
        Near(std::cmp::Reverse(
            (time.to_bits() & !Self::NODE) | node as u64,
        ))
    }

    #[inline]
    fn time(self) -> f64 {
        f64::from_bits(self.0.0 & !Self::NODE)
    }

    #[inline]
    fn node(self) -> usize {
        (self.0.0 & Self::NODE) as usize
    }
}

/// A node in a [`Search`]: current when `round` is the search's. 16 bytes: four to a cache
/// line.
#[derive(Clone, Copy, Debug, Default)]
struct SearchNode {
    /// Time to the target so far.
    g: f64,
    /// The head of the hop's edge: the route's next node (so a walk along the route reads
    /// no edge to find it).
    next: u32,
    round: u16,
    closed: bool,
    hop: u8,
}

impl Search {
    fn begin(&mut self, n: usize) {
        if self.nodes.len() < n || self.round == u16::MAX {
            let len = n.max(self.nodes.len());
            self.round = 0;
            self.nodes.clear();
            self.nodes.resize(len, SearchNode::default());
        }
        self.round += 1;
        self.near.clear();
        self.exact.clear();
    }

    /// The hop of `node`, settled in the last search.
    #[inline]
    fn hop(&self, node: usize) -> u8 {
        self.step(node).0
    }

    /// The hop of `node`, settled in the last search, and the node it leads to.
    #[inline]
    fn step(&self, node: usize) -> (u8, usize) {
        let x = &self.nodes[node];
        debug_assert!(
            x.round == self.round && x.closed,
            "a node of the route is settled"
        );
        (x.hop, x.next as usize)
    }
}

thread_local! {
    /// Dijkstra's scratch arrays, one set per thread.
    static SCRATCH: std::cell::RefCell<(Vec<f64>, Heap)> =
        const { std::cell::RefCell::new((Vec::new(), Heap::new())) };
    /// A searching network's scratch, one per thread.
    static SEARCH: std::cell::RefCell<Search> = std::cell::RefCell::new(Search::default());
}

/// Searches run, over a network and its clones' own (a clone starts from 0).
#[derive(Debug, Default)]
struct Counter(AtomicUsize);

impl Clone for Counter {
    fn clone(&self) -> Self {
        Counter::default()
    }
}

const NO_HOP: u8 = u8::MAX;

/// Hour of day (0..24) of a time in seconds from midnight; times past 24 h wrap around.
#[inline]
pub fn hour_of(time_s: f64) -> usize {
    ((time_s / 3600.0).floor() as i64).rem_euclid(24) as usize
}

/// The result of driving a shortest path.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Drive {
    /// Arrival time, seconds from midnight.
    pub end_s: f64,
    /// Distance driven, metres.
    pub length_m: f64,
    /// Number of edges traversed.
    pub edges: u32,
}

/// Where a vehicle driving a shortest path is at a given time.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Location {
    /// The edge it is on, or `None` when it stands at `node` (start, end, or exactly on a node).
    pub edge: Option<EdgeId>,
    /// The last node reached.
    pub node: NodeId,
    /// Fraction of `edge` covered, in 0..1 (0 when on a node).
    pub frac: f64,
    /// Interpolated position.
    pub point: Point,
    /// Metres driven since the start of the drive.
    pub driven_m: f64,
}

/// A validated road network with its routing tables. Immutable once built; share it with `Arc`.
#[derive(Clone, Debug)]
pub struct RoadNetwork {
    pos: Vec<Point>,
    out_start: Vec<u32>,
    edge_from: Vec<u32>,
    edge_to: Vec<u32>,
    edge_len_m: Vec<f32>,
    profile_times: Vec<Vec<f32>>,
    hour_profile: [u8; 24],
    profile_route: Vec<u8>,
    routes: Vec<Routes>,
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

    /// Number of distinct routing profiles (memory: `n` bytes per target driven to, each).
    pub fn routing_tables(&self) -> usize {
        self.routes.len()
    }

    /// Whether every next-hop column (`n x n` bytes per routing profile) fits in `bytes`.
    pub fn columns_fit(&self, bytes: usize) -> bool {
        let n = self.node_count();
        bytes / self.routes.len().max(1) / n >= n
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
        for r in 0..self.routes.len() {
            self.routes[r].store = if columns {
                Store::columns(n)
            } else {
                let times = &self.profile_times[self.routes[r].profile];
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
        self.routes
            .iter()
            .all(|r| matches!(r.store, Store::Columns(_)))
    }

    /// Targets whose next-hop columns are held now, over all routing profiles.
    pub fn columns_computed(&self) -> usize {
        self.routes.iter().map(|r| r.store.resident()).sum()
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
        self.routes
            .iter()
            .map(|r| match &r.store {
                Store::Search(l) => l.bytes(),
                Store::Columns(_) => 0,
            })
            .sum()
    }

    /// The next-hop column of `target` for routing profile `route`, computed now if it is not
    /// held.
    fn column<'a>(
        &self,
        columns: &'a [OnceLock<Box<[u8]>>],
        route: usize,
        target: usize,
    ) -> &'a [u8] {
        columns[target].get_or_init(|| self.compute_column(route, target))
    }

    /// One Dijkstra: the column of `target` for routing profile `route`.
    fn compute_column(&self, route: usize, target: usize) -> Box<[u8]> {
        let arcs = &self.routes[route].arcs;
        SCRATCH.with_borrow_mut(|(dist, heap)| column(target, &self.inc, arcs, dist, heap))
    }

    /// Searches the reversed graph from `target` under routing profile `route` until `start`
    /// is settled, leaving every node of the route from `start` settled in `s` with its hop.
    fn search(
        &self,
        landmarks: &Landmarks,
        route: usize,
        target: usize,
        start: usize,
        s: &mut Search,
    ) {
        self.searches.0.fetch_add(1, Ordering::Relaxed);
        s.begin(self.node_count());
        let query = Query {
            landmarks,
            route,
            target,
            start,
            round: s.round,
        };
        let settled = if landmarks.near {
            self.search_on(query, &mut s.nodes, &mut s.near)
        } else {
            self.search_on(query, &mut s.nodes, &mut s.exact)
        };
        self.settled.0.fetch_add(settled, Ordering::Relaxed);
    }

    /// [`search_with`](Self::search_with), compiled for AVX2 where the CPU has it: a bound
    /// then takes one instruction per line and operation (x86-64's baseline, SSE2, has no
    /// 32-bit integer max: three to four instructions for each, on half the lanes).
    fn search_on<K: Key>(
        &self,
        query: Query,
        nodes: &mut [SearchNode],
        heap: &mut dary_heap::QuaternaryHeap<K>,
    ) -> usize {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2, all that `search_avx2` requires.
            return unsafe { self.search_avx2(query, nodes, heap) };
        }
        self.search_with(query, nodes, heap)
    }

    /// [`search_with`](Self::search_with) compiled with AVX2.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn search_avx2<K: Key>(
        &self,
        query: Query,
        nodes: &mut [SearchNode],
        heap: &mut dary_heap::QuaternaryHeap<K>,
    ) -> usize {
        self.search_with(query, nodes, heap)
    }

    /// [`search`](Self::search) with queue keys `K`; returns the nodes settled.
    ///
    /// Memory, not arithmetic, bounds it on a large network, so it asks for what it will read
    /// before it reads it: a node's landmark lines and in-edges when the node is first reached,
    /// and the landmark lines of the next node's in-neighbours as soon as the queue says which
    /// node is next (one settle ahead). On the 256 x 256 lattice, with 8-byte keys ([`Near`]),
    /// that took a quarter off a search (session 11; the README has the measurements).
    #[inline(always)]
    fn search_with<K: Key>(
        &self,
        query: Query,
        nodes: &mut [SearchNode],
        heap: &mut dary_heap::QuaternaryHeap<K>,
    ) -> usize {
        let Query {
            landmarks,
            route,
            target,
            start,
            round,
        } = query;
        // Seconds in a quantum of a bound, shrunk.
        let scale = landmarks.quantum * landmarks.shrink;
        let lines = &landmarks.lines;
        let lines_of = |u: usize| &lines[u];
        let at_start = lines_of(start);
        let bound = |u: usize| bound(lines_of(u), at_start);
        let time = |g: f64, h: u32| g + h as f64 * scale;
        let arcs = &self.routes[route].arcs;
        let inc = &self.inc;
        let in_arcs = |v: usize| &arcs[inc.start[v] as usize..inc.start[v + 1] as usize];
        nodes[target] = SearchNode {
            round,
            closed: false,
            hop: NO_HOP,
            next: target as u32,
            g: 0.0,
        };
        heap.push(K::new(time(0.0, bound(target)), target as u32));
        let mut settled = 0;
        let mut stop = f64::INFINITY;
        while let Some(key) = heap.pop() {
            let (f, v) = (key.time(), key.node());
            if f > stop {
                break;
            }
            if nodes[v].closed {
                continue;
            }
            nodes[v].closed = true;
            settled += 1;
            if v == start {
                // A node keyed as the start may still relax it with an equal time (an edge
                // so short that f64 rounding absorbs it: plain Dijkstra, no margin), as the
                // column's Dijkstra would: settle those too.
                stop = f;
                continue;
            }
            let gv = nodes[v].g;
            // Nodes reached first now: bounded once all of this node's in-edges are read, so
            // their lines' fetches overlap.
            let mut fresh = [0u32; 8];
            let mut n_fresh = 0;
            for &a in in_arcs(v) {
                let (u, offset) = (a.tail(), a.hop());
                let x = &mut nodes[u];
                let nd = gv + a.time as f64;
                if x.round != round {
                    *x = SearchNode {
                        round,
                        closed: false,
                        hop: offset,
                        next: v as u32,
                        g: nd,
                    };
                    lines_of(u).iter().for_each(prefetch);
                    prefetch(&arcs[inc.start[u] as usize]);
                    if n_fresh < fresh.len() {
                        fresh[n_fresh] = u as u32;
                        n_fresh += 1;
                    } else {
                        heap.push(K::new(time(nd, bound(u)), u as u32));
                    }
                } else if nd < x.g {
                    x.g = nd;
                    x.hop = offset;
                    x.next = v as u32;
                    // (One reached first now is queued below with its time as it then is.
                    // Its bound is computed again: this is a tenth of the pushes.)
                    if !fresh[..n_fresh].contains(&(u as u32)) {
                        heap.push(K::new(time(nd, bound(u)), u as u32));
                    }
                } else if nd == x.g && gv < nd && offset < x.hop {
                    x.hop = offset;
                    x.next = v as u32;
                }
            }
            for &u in &fresh[..n_fresh] {
                let u = u as usize;
                heap.push(K::new(time(nodes[u].g, bound(u)), u as u32));
            }
            // The next node settled (unless its key is stale) reaches its in-neighbours:
            // fetch their lines now.
            if let Some(&next) = heap.peek() {
                for a in in_arcs(next.node()) {
                    lines_of(a.tail()).iter().for_each(prefetch);
                }
            }
        }
        settled
    }

    /// The routing profile of `hour`.
    #[inline]
    fn route_of(&self, hour: usize) -> usize {
        self.profile_route[self.hour_profile[hour] as usize] as usize
    }

    /// Computes the columns of `targets` not held yet, for every routing profile, in
    /// parallel: what a day will drive to (its trips' ends) before it starts, so the
    /// simulation itself rarely stops to route. Nothing for a network that searches each
    /// drive.
    pub fn prefetch(&self, targets: impl IntoIterator<Item = NodeId>) {
        let mut wanted: Vec<u32> = targets.into_iter().map(|t| t.0).collect();
        wanted.sort_unstable();
        wanted.dedup();
        let jobs: Vec<(usize, usize)> = (0..self.routes.len())
            .flat_map(|r| {
                let wanted = &wanted;
                let store = &self.routes[r].store;
                wanted
                    .iter()
                    .map(|&t| t as usize)
                    .filter(move |&t| match store {
                        Store::Columns(c) => c[t].get().is_none(),
                        Store::Search(_) => false,
                    })
                    .map(move |t| (r, t))
            })
            .collect();
        let compute = |(r, t): (usize, usize)| {
            if let Store::Columns(c) = &self.routes[r].store {
                self.column(c, r, t);
            }
        };
        if jobs.len() < 2 {
            jobs.into_iter().for_each(compute);
        } else {
            jobs.into_par_iter().for_each(compute);
        }
    }

    /// First edge of a shortest path from `node` to `target` under the times of `hour`;
    /// `None` when `node == target`.
    pub fn next_edge(&self, node: NodeId, target: NodeId, hour: usize) -> Option<EdgeId> {
        if node == target {
            return None;
        }
        let r = self.route_of(hour);
        let hop = match &self.routes[r].store {
            Store::Columns(c) => self.column(c, r, target.idx())[node.idx()],
            Store::Search(l) => SEARCH.with_borrow_mut(|s| {
                self.search(l, r, target.idx(), node.idx(), s);
                s.hop(node.idx())
            }),
        };
        Some(EdgeId(self.out_start[node.idx()] + hop as u32))
    }

    /// Drives the shortest path from `from` to `to` leaving at `start_s`: at each node the route
    /// of that hour, each edge at the time of the hour it is entered. O(edges on the path) with
    /// columns (the hour's column is looked up again only when the drive crosses an hour
    /// boundary); a searching network adds one search per routing profile the drive is in.
    pub fn drive(&self, from: NodeId, to: NodeId, start_s: f64) -> Drive {
        if self.keeps_every_column() {
            return self.drive_kept(from, to, start_s);
        }
        let mut drive = Drive {
            end_s: start_s,
            length_m: 0.0,
            edges: 0,
        };
        self.walk(from, to, start_s, |e, _, dt| {
            drive.end_s += dt;
            drive.length_m += self.edge_len_m[e.idx()] as f64;
            drive.edges += 1;
            true
        });
        drive
    }

    /// [`drive`](Self::drive) over kept columns: the hot loop reads two plain arrays.
    fn drive_kept(&self, from: NodeId, to: NodeId, start_s: f64) -> Drive {
        let mut node = from.idx();
        let mut t = start_s;
        let mut length_m = 0.0;
        let mut edges = 0;
        let mut hour_end = f64::NEG_INFINITY;
        let mut column: &[u8] = &[];
        let mut times: &[f32] = &[];
        let mut route = usize::MAX;
        loop {
            if t >= hour_end {
                let hour = hour_of(t);
                hour_end = ((t / 3600.0).floor() + 1.0) * 3600.0;
                let profile = self.hour_profile[hour] as usize;
                let r = self.profile_route[profile] as usize;
                if r != route {
                    let Store::Columns(c) = &self.routes[r].store else {
                        unreachable!("every profile has the same store");
                    };
                    column = self.column(c, r, to.idx());
                    route = r;
                }
                times = &self.profile_times[profile];
            }
            let hop = column[node];
            if hop == NO_HOP {
                break;
            }
            let e = (self.out_start[node] + hop as u32) as usize;
            t += times[e] as f64;
            length_m += self.edge_len_m[e] as f64;
            node = self.edge_to[e] as usize;
            edges += 1;
        }
        Drive {
            end_s: t,
            length_m,
            edges,
        }
    }

    /// Walks the route [`drive`](Self::drive) takes, calling `visit(edge, entered_s, time_s)`
    /// for each edge in order until it returns `false`.
    fn walk(
        &self,
        from: NodeId,
        to: NodeId,
        start_s: f64,
        mut visit: impl FnMut(EdgeId, f64, f64) -> bool,
    ) {
        let (mut node, mut t) = (from.idx(), start_s);
        // The hour as `drive_kept` reads it: again once `t` reaches the end of the last.
        let (mut hour, mut hour_end, mut route) = (0, f64::NEG_INFINITY, usize::MAX);
        SEARCH.with_borrow_mut(|s| {
            while node != to.idx() {
                if t >= hour_end {
                    hour = hour_of(t);
                    hour_end = ((t / 3600.0).floor() + 1.0) * 3600.0;
                }
                let r = self.route_of(hour);
                // The next node from the search's own state where it searched: the walk then
                // waits on no edge's head (a cache miss a step on a large network).
                let (e, next) = match &self.routes[r].store {
                    Store::Columns(c) => {
                        let hop = self.column(c, r, to.idx())[node];
                        let e = self.out_start[node] + hop as u32;
                        (e, self.edge_to[e as usize] as usize)
                    }
                    Store::Search(l) => {
                        if r != route {
                            self.search(l, r, to.idx(), node, s);
                            route = r;
                        }
                        let (hop, next) = s.step(node);
                        (self.out_start[node] + hop as u32, next)
                    }
                };
                let e = EdgeId(e);
                let dt = self.edge_time_s(e, hour) as f64;
                if !visit(e, t, dt) {
                    return;
                }
                t += dt;
                node = next;
            }
        });
    }

    /// Where a vehicle that left `from` for `to` at `start_s` is at `at_s` (the same walk as
    /// [`drive`](Self::drive), stopped part-way). O(edges on the path).
    pub fn locate(&self, from: NodeId, to: NodeId, start_s: f64, at_s: f64) -> Location {
        let mut here = Location {
            edge: None,
            node: from,
            frac: 0.0,
            point: self.pos[from.idx()],
            driven_m: 0.0,
        };
        self.walk(from, to, start_s, |e, entered_s, dt| {
            if at_s <= entered_s {
                return false;
            }
            let len = self.edge_len_m[e.idx()] as f64;
            if at_s < entered_s + dt {
                let frac = (at_s - entered_s) / dt;
                let (a, b) = (here.point, self.pos[self.edge_to[e.idx()] as usize]);
                here.edge = Some(e);
                here.frac = frac;
                here.point = a.lerp(b, frac);
                here.driven_m += len * frac;
                return false;
            }
            here.node = NodeId(self.edge_to[e.idx()]);
            here.point = self.pos[here.node.idx()];
            here.driven_m += len;
            true
        });
        here
    }

    /// The edges of the route [`drive`](Self::drive) takes. O(edges on the path).
    pub fn path(&self, from: NodeId, to: NodeId, start_s: f64) -> Vec<EdgeId> {
        let mut out = Vec::new();
        self.walk(from, to, start_s, |e, _, _| {
            out.push(e);
            true
        });
        out
    }

    /// Shortest-path travel time from `from` to `to` leaving at `start_s`.
    pub fn travel_time_s(&self, from: NodeId, to: NodeId, start_s: f64) -> f64 {
        self.drive(from, to, start_s).end_s - start_s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The next-hop tables as petgraph's Dijkstra gave them before the array version: the
    /// reference the built tables must equal, hop for hop.
    fn reference_tables(net: &RoadNetwork) -> Vec<Vec<u8>> {
        use petgraph::algo::dijkstra;
        use petgraph::visit::{EdgeRef, Reversed};
        let n = net.node_count();
        let graph = petgraph_of(net);
        let mut out = vec![Vec::new(); net.routes.len()];
        for (p, &r) in net.profile_route.iter().enumerate() {
            if !out[r as usize].is_empty() {
                continue;
            }
            let times = &net.profile_times[net.routes[r as usize].profile];
            assert!(is_uniform_scaling(times, &net.profile_times[p]));
            let mut table = Vec::with_capacity(n * n);
            for target in 0..n {
                let found = dijkstra(Reversed(&graph), NodeIndex::new(target), None, |e| {
                    times[*e.weight() as usize] as f64
                });
                let mut dist = vec![f64::INFINITY; n];
                for (node, d) in found {
                    dist[node.index()] = d;
                }
                // Each node's out-edge minimising its time plus its head's time to the target,
                // the first (lowest offset) of equal ones.
                table.extend((0..n).map(|u| {
                    if u == target {
                        return NO_HOP;
                    }
                    let (lo, hi) = (net.out_start[u] as usize, net.out_start[u + 1] as usize);
                    let mut best = (f64::INFINITY, NO_HOP);
                    for k in lo..hi {
                        let c = times[k] as f64 + dist[net.edge_to[k] as usize];
                        if c < best.0 {
                            best = (c, (k - lo) as u8);
                        }
                    }
                    best.1
                }));
            }
            out[r as usize] = table;
        }
        out
    }

    /// A strongly connected `side x side` lattice (both directions) with a few diagonals, each
    /// edge's time drawn per hour: ties and detours of every kind.
    /// `net` as a petgraph graph, each edge weighted by its id.
    fn petgraph_of(net: &RoadNetwork) -> DiGraph<(), u32> {
        let mut graph = DiGraph::with_capacity(net.node_count(), net.edge_count());
        for _ in 0..net.node_count() {
            graph.add_node(());
        }
        for e in 0..net.edge_count() {
            graph.add_edge(
                NodeIndex::new(net.edge_from[e] as usize),
                NodeIndex::new(net.edge_to[e] as usize),
                e as u32,
            );
        }
        graph
    }

    fn random_lattice(side: usize, seed: u64) -> RoadNetwork {
        use rand::RngExt;
        lattice_with(side, seed, |rng| rng.random_range(1..6) as f32 * 10.0)
    }

    /// [`random_lattice`]'s shape with each edge's hourly time drawn by `time`.
    fn lattice_with(
        side: usize,
        seed: u64,
        mut time: impl FnMut(&mut rand::rngs::Xoshiro256PlusPlus) -> f32,
    ) -> RoadNetwork {
        use rand::{RngExt, SeedableRng};
        let mut rng = rand::rngs::Xoshiro256PlusPlus::seed_from_u64(seed);
        let mut b = NetworkBuilder::new();
        let ids: Vec<NodeId> = (0..side * side)
            .map(|i| {
                b.add_node(Point::new(
                    (i % side) as f64 * 100.0,
                    (i / side) as f64 * 100.0,
                ))
            })
            .collect();
        let mut hourly = |rng: &mut rand::rngs::Xoshiro256PlusPlus| {
            let base: [f32; 24] = std::array::from_fn(|_| time(rng));
            EdgeTime::Hourly(base)
        };
        for y in 0..side {
            for x in 0..side {
                let i = y * side + x;
                let mut link = |j: usize, rng: &mut rand::rngs::Xoshiro256PlusPlus| {
                    b.add_edge(ids[i], ids[j], 100.0, hourly(rng));
                    b.add_edge(ids[j], ids[i], 100.0, hourly(rng));
                };
                if x + 1 < side {
                    link(i + 1, &mut rng);
                }
                if y + 1 < side {
                    link(i + side, &mut rng);
                }
                if x + 1 < side && y + 1 < side && rng.random_bool(0.3) {
                    link(i + side + 1, &mut rng);
                }
            }
        }
        b.build().unwrap()
    }

    /// Every column of every routing profile, as one table per profile (target-major).
    fn tables(net: &RoadNetwork) -> Vec<Vec<u8>> {
        (0..net.routes.len())
            .map(|r| {
                (0..net.node_count())
                    .flat_map(|t| column_of(net, r, t))
                    .collect()
            })
            .collect()
    }

    /// The column of `target` for routing profile `r`, computed if need be.
    fn column_of(net: &RoadNetwork, r: usize, target: usize) -> Vec<u8> {
        let Store::Columns(c) = &net.routes[r].store else {
            panic!("a network that keeps columns");
        };
        net.column(c, r, target).to_vec()
    }

    #[test]
    fn routing_tables_equal_petgraphs_dijkstra_hop_for_hop() {
        for seed in 0..4 {
            let net = random_lattice(9, seed);
            assert!(net.routing_tables() > 1);
            assert_eq!(tables(&net), reference_tables(&net), "lattice seed {seed}");
        }
        // The bundled Manhattan network (it ships in the repository).
        let data = crate::scenario::default_data_dir();
        let path = data.join("manhattan/manhattan_network.json");
        let (net, _) = crate::demand::import::osmnx_network(&path).unwrap();
        assert_eq!(
            tables(&net),
            reference_tables(&net),
            "the Manhattan network"
        );
    }

    #[test]
    fn columns_are_computed_when_first_driven_to_or_prefetched_and_agree() {
        let net = random_lattice(7, 9);
        assert_eq!(net.columns_computed(), 0, "building routes nothing");
        let lazy = net.clone();
        let d = lazy.drive(NodeId(0), NodeId(48), 8.0 * 3600.0 - 30.0);
        assert!(lazy.columns_computed() >= 1);
        // Prefetched in parallel, the same columns; every profile of the target is computed.
        net.prefetch([NodeId(48), NodeId(3), NodeId(48)]);
        assert_eq!(net.columns_computed(), 2 * net.routing_tables());
        assert_eq!(net.drive(NodeId(0), NodeId(48), 8.0 * 3600.0 - 30.0), d);
        for r in 0..net.routing_tables() {
            assert_eq!(column_of(&net, r, 48), column_of(&lazy, r, 48));
        }
        assert_eq!(net.columns_computed(), 2 * net.routing_tables());
    }

    /// `searching` drives, paths, locates and takes the first edges as `kept` does, from and
    /// to random nodes at random times.
    fn assert_same_routes(kept: &RoadNetwork, searching: &RoadNetwork, pairs: usize, seed: u64) {
        use rand::{RngExt, SeedableRng};
        assert!(kept.keeps_every_column() && !searching.keeps_every_column());
        let n = kept.node_count() as u32;
        let mut rng = rand::rngs::Xoshiro256PlusPlus::seed_from_u64(seed);
        for _ in 0..pairs {
            let (from, to) = (
                NodeId(rng.random_range(0..n)),
                NodeId(rng.random_range(0..n)),
            );
            // Half just before an hour's end (the route may change mid-drive), past 24 h too.
            let start_s = if rng.random_bool(0.5) {
                (rng.random_range(1..27) as f64 * 3600.0 - rng.random_range(0.0..200.0)).max(0.0)
            } else {
                rng.random_range(0.0..100_000.0)
            };
            let drive = kept.drive(from, to, start_s);
            assert_eq!(
                searching.drive(from, to, start_s),
                drive,
                "{from:?} -> {to:?}"
            );
            assert_eq!(
                searching.path(from, to, start_s),
                kept.path(from, to, start_s)
            );
            let at_s = start_s + rng.random_range(0.0..=drive.end_s - start_s);
            assert_eq!(
                searching.locate(from, to, start_s, at_s),
                kept.locate(from, to, start_s, at_s)
            );
            let hour = rng.random_range(0..24);
            assert_eq!(
                searching.next_edge(from, to, hour),
                kept.next_edge(from, to, hour)
            );
        }
        assert!(searching.searches() > 0);
        assert_eq!(
            searching.columns_computed(),
            0,
            "a searching network keeps no columns"
        );
    }

    /// The network that searches each drive: routing memory one byte short of its columns.
    fn searching(net: &RoadNetwork) -> RoadNetwork {
        let n = net.node_count();
        net.clone()
            .with_routing_memory(n * n * net.routing_tables() - 1)
    }

    #[test]
    fn a_run_keeps_columns_only_when_they_fit_and_it_drives_enough_to_repay_them() {
        let net = random_lattice(6, 3);
        let (n, r) = (net.node_count(), net.routing_tables());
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

    #[test]
    fn a_network_over_its_routing_memory_searches_the_same_routes() {
        use rand::RngExt;
        // Whole tens of seconds (ties everywhere), several routing profiles.
        for seed in 0..3 {
            let kept = random_lattice(9 + seed as usize, seed);
            assert!(kept.routing_tables() > 1);
            let n = kept.node_count();
            assert!(
                kept.clone()
                    .with_routing_memory(n * n * kept.routing_tables())
                    .keeps_every_column()
            );
            let searched = searching(&kept);
            for r in &searched.routes {
                let Store::Search(l) = &r.store else {
                    panic!("searching");
                };
                assert!(l.shrink > 0.999, "a margin the times allow: {}", l.shrink);
                assert!(l.near, "8-byte keys where the margin covers them");
            }
            assert_same_routes(&kept, &searched, 600, seed);
        }
        // Float times: nearly no ties, some hops of a hair's difference.
        let kept = lattice_with(11, 7, |rng| rng.random_range(3.0f32..40.0));
        assert_same_routes(&kept, &searching(&kept), 600, 7);
        // Times from 0.01 s to 1,000 s, in whole hundredths (ties).
        let kept = lattice_with(12, 200, |rng| {
            (10f32.powf(rng.random_range(0.0..5.0))).round().max(1.0) * 0.01
        });
        assert_same_routes(&kept, &searching(&kept), 600, 10);
        // A few edges of a millisecond beside edges of 500-1,500 s: a margin near its limit.
        let kept = lattice_with(12, 201, |rng| {
            if rng.random_bool(0.02) {
                0.001
            } else {
                rng.random_range(500..1500) as f32
            }
        });
        let tight = searching(&kept);
        let Store::Search(l) = &tight.routes[0].store else {
            panic!("searching");
        };
        assert!(l.shrink > 0.0 && l.shrink < 0.9, "{}", l.shrink);
        assert_same_routes(&kept, &tight, 600, 12);
        // Edges of a microsecond beside edges of an hour: no margin, so plain Dijkstra.
        let kept = lattice_with(8, 8, |rng| {
            if rng.random_bool(0.5) {
                1e-6
            } else {
                rng.random_range(1..4) as f32 * 1200.0
            }
        });
        let dijkstra = searching(&kept);
        let Store::Search(l) = &dijkstra.routes[0].store else {
            panic!("searching");
        };
        assert_eq!(l.shrink, 0.0);
        assert!(!l.near, "exact keys without a margin");
        assert_same_routes(&kept, &dijkstra, 400, 8);
        // Every time subnormal in f32 (session 10's f32 bound was only non-strictly
        // consistent there): quanta of the times' own scale, a margin, 8-byte keys.
        let kept = lattice_with(9, 11, |rng| rng.random_range(1..6) as f32 * 1e-40);
        let subnormal = searching(&kept);
        let Store::Search(l) = &subnormal.routes[0].store else {
            panic!("searching");
        };
        assert!(l.shrink > 0.99 && l.near, "{} {}", l.shrink, l.near);
        assert!(l.quantum < 1e-45, "{}", l.quantum);
        assert_same_routes(&kept, &subnormal, 400, 11);
        // The bundled Manhattan network.
        let data = crate::scenario::default_data_dir();
        let path = data.join("manhattan/manhattan_network.json");
        let (kept, _) = crate::demand::import::osmnx_network(&path).unwrap();
        assert_same_routes(&kept, &searching(&kept), 300, 9);
        // A clone counts its own searches.
        let fresh = dijkstra.clone();
        assert_eq!(fresh.searches(), 0);
        assert!(!fresh.keeps_every_column());
    }

    /// The landmarks' Dijkstra (8-byte keys, a node scanned again when its time improves)
    /// gives petgraph's exact-order times, bit for bit, both ways.
    #[test]
    fn landmark_times_are_exact_dijkstra_times() {
        use petgraph::algo::dijkstra;
        use petgraph::visit::{EdgeRef, Reversed};
        use rand::RngExt;
        let data = crate::scenario::default_data_dir();
        let (manhattan, _) =
            crate::demand::import::osmnx_network(&data.join("manhattan/manhattan_network.json"))
                .unwrap();
        let floats = lattice_with(14, 3, |rng| rng.random_range(0.001f32..40.0));
        for net in [manhattan, floats, random_lattice(10, 2)] {
            let n = net.node_count();
            let times = &net.profile_times[0];
            let graph = petgraph_of(&net);
            let times_in = net.inc.times_in(times);
            let bits = |d: Vec<f64>| d.into_iter().map(f64::to_bits).collect::<Vec<_>>();
            let exact = |found: Vec<(NodeIndex, f64)>| {
                let mut d = vec![f64::INFINITY; n];
                for (u, x) in found {
                    d[u.index()] = x;
                }
                bits(d)
            };
            for source in [0, n / 3, n - 1] {
                let s = NodeIndex::new(source);
                let from = distances(source, &net.out_start, &net.edge_to, times);
                let found = dijkstra(&graph, s, None, |e| times[*e.weight() as usize] as f64);
                assert_eq!(bits(from), exact(found.into_iter().collect()));
                let to = distances(source, &net.inc.start, &net.inc.from, &times_in);
                let found = dijkstra(Reversed(&graph), s, None, |e| {
                    times[*e.weight() as usize] as f64
                });
                assert_eq!(bits(to), exact(found.into_iter().collect()));
            }
        }
    }

    /// The search compiled for AVX2 and the baseline one settle the same nodes with the same
    /// times and hops (the drives of every other test take the AVX2 one on this machine).
    #[test]
    #[cfg(target_arch = "x86_64")]
    fn the_avx2_search_settles_what_the_baseline_search_does() {
        use rand::{RngExt, SeedableRng};
        if !std::arch::is_x86_feature_detected!("avx2") {
            // Every search is the baseline one here, and the other tests check its routes.
            eprintln!("no AVX2 on this CPU: only the baseline search runs");
            return;
        }
        let data = crate::scenario::default_data_dir();
        let (manhattan, _) =
            crate::demand::import::osmnx_network(&data.join("manhattan/manhattan_network.json"))
                .unwrap();
        let mut rng = rand::rngs::Xoshiro256PlusPlus::seed_from_u64(5);
        for net in [random_lattice(12, 4), manhattan] {
            let net = searching(&net);
            let n = net.node_count();
            let Store::Search(l) = &net.routes[0].store else {
                panic!("searching");
            };
            let (mut a, mut b) = (Search::default(), Search::default());
            for _ in 0..200 {
                let (target, start) = (rng.random_range(0..n), rng.random_range(0..n));
                a.begin(n);
                b.begin(n);
                let query = |round| Query {
                    landmarks: l,
                    route: 0,
                    target,
                    start,
                    round,
                };
                let baseline = net.search_with(query(a.round), &mut a.nodes, &mut a.near);
                // SAFETY: the CPU has AVX2 (checked above).
                let avx2 = unsafe { net.search_avx2(query(b.round), &mut b.nodes, &mut b.near) };
                assert_eq!(baseline, avx2);
                assert!(baseline > 0);
                let state = |s: &Search| -> Vec<(u64, u8, u32, bool)> {
                    s.nodes[..n]
                        .iter()
                        .filter(|x| x.round == s.round)
                        .map(|x| (x.g.to_bits(), x.hop, x.next, x.closed))
                        .collect()
                };
                assert_eq!(state(&a), state(&b), "{target} <- {start}");
            }
        }
    }

    #[test]
    fn a_threads_search_scratch_serves_networks_of_any_size_and_wraps_its_rounds() {
        let (big, small) = (random_lattice(14, 1), random_lattice(5, 2));
        let (big_s, small_s) = (searching(&big), searching(&small));
        let same = |kept: &RoadNetwork, searched: &RoadNetwork, i: u32| {
            let n = kept.node_count() as u32;
            let (from, to, t) = (NodeId(i % n), NodeId(i * 7 % n), i as f64 * 431.0);
            assert_eq!(searched.path(from, to, t), kept.path(from, to, t));
        };
        for i in 0..200 {
            same(&big, &big_s, i);
            same(&small, &small_s, i);
        }
        SEARCH.with_borrow_mut(|s| s.round = u16::MAX - 3);
        for i in 0..50 {
            same(&small, &small_s, i);
        }
    }

    /// Three nodes 1 m apart with `edges` (from, to, seconds), in that order.
    fn three_nodes(edges: &[(u32, u32, f32)]) -> RoadNetwork {
        let mut b = NetworkBuilder::new();
        for i in 0..3 {
            b.add_node(Point::new(i as f64, 0.0));
        }
        for &(from, to, t) in edges {
            b.add_edge(NodeId(from), NodeId(to), 1.0, EdgeTime::Constant(t));
        }
        b.build().unwrap()
    }

    #[test]
    fn a_tie_that_rounding_absorbs_at_the_start_takes_the_columns_hop() {
        // 0 -> 1 takes 1e-30 s, so 0 -> 1 -> 2 and 0 -> 2 are both 1 s in f64 and node 1 is
        // keyed as node 0. Node 1 is no nearer the target than node 0, so the lower offset
        // (via 1) does not take the tie: 0 -> 2 directly, in the column and in the search.
        let kept = three_nodes(&[
            (0, 1, 1e-30),
            (0, 2, 1.0),
            (1, 2, 1.0),
            (1, 0, 1.0),
            (2, 0, 1.0),
        ]);
        let searched = searching(&kept);
        assert_eq!(kept.path(NodeId(0), NodeId(2), 0.0), vec![EdgeId(1)]);
        assert_eq!(
            searched.path(NodeId(0), NodeId(2), 0.0),
            kept.path(NodeId(0), NodeId(2), 0.0)
        );
    }

    #[test]
    fn ties_that_rounding_absorbs_both_ways_cannot_make_a_route_loop() {
        // 0 <-> 1 take 1e-30 s each way, so in f64 both are 1 s from node 2: were an equal sum
        // with a lower offset to take the hop whatever its head, 0 would hop to 1 and 1 to 0,
        // and a drive from either would never arrive (found in review, session 10).
        let kept = three_nodes(&[
            (0, 1, 1e-30),
            (0, 2, 1.0),
            (1, 0, 1e-30),
            (1, 2, 1.0),
            (2, 0, 1.0),
        ]);
        let searched = searching(&kept);
        for from in [NodeId(0), NodeId(1)] {
            let path = kept.path(from, NodeId(2), 0.0);
            assert_eq!(path.len(), 1, "{from:?}: {path:?}");
            assert_eq!(kept.drive(from, NodeId(2), 0.0).end_s, 1.0);
            assert_eq!(searched.path(from, NodeId(2), 0.0), path);
        }
    }

    /// 0 -> 1 -> 2 and back, 100 m apart, 60 s and 120 s per edge.
    pub(crate) fn line() -> RoadNetwork {
        let mut b = NetworkBuilder::new();
        let n: Vec<NodeId> = (0..3)
            .map(|i| b.add_node(Point::new(100.0 * i as f64, 0.0)))
            .collect();
        b.add_edge(n[0], n[1], 100.0, EdgeTime::Constant(60.0));
        b.add_edge(n[1], n[2], 100.0, EdgeTime::Constant(120.0));
        b.add_edge(n[1], n[0], 100.0, EdgeTime::Constant(60.0));
        b.add_edge(n[2], n[1], 100.0, EdgeTime::Constant(120.0));
        b.build().unwrap()
    }

    #[test]
    fn drive_on_a_line_adds_edge_times() {
        let net = line();
        let d = net.drive(NodeId(0), NodeId(2), 0.0);
        assert_eq!(d.end_s, 180.0);
        assert_eq!(d.length_m, 200.0);
        assert_eq!(d.edges, 2);
        assert_eq!(net.travel_time_s(NodeId(2), NodeId(2), 5.0), 0.0);
    }

    #[test]
    fn locate_interpolates_along_the_edge() {
        let net = line();
        let l = net.locate(NodeId(0), NodeId(2), 0.0, 120.0); // 60 s into the 120 s edge 1->2
        assert_eq!(l.node, NodeId(1));
        assert!((l.frac - 0.5).abs() < 1e-12);
        assert!((l.point.x - 150.0).abs() < 1e-9);
        assert!((l.driven_m - 150.0).abs() < 1e-9);
        let end = net.locate(NodeId(0), NodeId(2), 0.0, 1000.0);
        assert_eq!((end.node, end.edge), (NodeId(2), None));
    }

    #[test]
    fn route_takes_the_faster_detour_and_hourly_times_apply_on_entry() {
        // 0 -> 2 direct is slow at hour 8 only; 0 -> 1 -> 2 stays 100 s.
        let mut b = NetworkBuilder::new();
        for i in 0..3 {
            b.add_node(Point::new(i as f64, 0.0));
        }
        let mut slow = [50.0f32; 24];
        slow[8] = 500.0;
        b.add_edge(NodeId(0), NodeId(2), 10.0, EdgeTime::Hourly(slow));
        b.add_edge(NodeId(0), NodeId(1), 10.0, EdgeTime::Constant(50.0));
        b.add_edge(NodeId(1), NodeId(2), 10.0, EdgeTime::Constant(50.0));
        b.add_edge(NodeId(2), NodeId(0), 10.0, EdgeTime::Constant(50.0));
        b.add_edge(NodeId(1), NodeId(0), 10.0, EdgeTime::Constant(50.0));
        let net = b.build().unwrap();
        assert_eq!(net.travel_time_s(NodeId(0), NodeId(2), 0.0), 50.0);
        assert_eq!(net.travel_time_s(NodeId(0), NodeId(2), 8.0 * 3600.0), 100.0);
        // Entered one second before 08:00, the direct edge keeps its 07:00 time.
        assert_eq!(
            net.travel_time_s(NodeId(0), NodeId(2), 8.0 * 3600.0 - 1.0),
            50.0
        );
        assert_eq!(net.routing_tables(), 2);
    }

    #[test]
    fn uniformly_scaled_hours_share_one_routing_table() {
        let mut b = NetworkBuilder::new();
        b.add_node(Point::new(0.0, 0.0));
        b.add_node(Point::new(1.0, 0.0));
        let f: [f32; 24] = std::array::from_fn(|h| 10.0 * (1.0 + h as f32 / 10.0));
        b.add_edge(NodeId(0), NodeId(1), 1.0, EdgeTime::Hourly(f));
        let g: [f32; 24] = std::array::from_fn(|h| 20.0 * (1.0 + h as f32 / 10.0));
        b.add_edge(NodeId(1), NodeId(0), 1.0, EdgeTime::Hourly(g));
        let net = b.build().unwrap();
        assert_eq!(net.routing_tables(), 1);
        assert_eq!(net.travel_time_s(NodeId(0), NodeId(1), 3600.0 * 10.0), 20.0);
    }

    #[test]
    fn bad_networks_are_refused_with_the_reason() {
        assert_eq!(NetworkBuilder::new().build().unwrap_err(), Error::Empty);
        let mut b = NetworkBuilder::new();
        b.add_node(Point::new(0.0, 0.0));
        b.add_node(Point::new(1.0, 0.0));
        b.add_edge(NodeId(0), NodeId(1), 1.0, EdgeTime::Constant(0.0));
        assert!(matches!(b.build(), Err(Error::BadTime { edge: 0, .. })));
        let mut b = NetworkBuilder::new();
        b.add_node(Point::new(0.0, 0.0));
        b.add_node(Point::new(1.0, 0.0));
        b.add_edge(NodeId(0), NodeId(1), 1.0, EdgeTime::Constant(1.0));
        assert!(matches!(
            b.clone().build(),
            Err(Error::NotStronglyConnected { components: 2, .. })
        ));
        b.add_edge(NodeId(0), NodeId(7), 1.0, EdgeTime::Constant(1.0));
        assert!(matches!(b.build(), Err(Error::UnknownNode { to: 7, .. })));
        let mut b = NetworkBuilder::new();
        b.add_node(Point::new(f64::NAN, 0.0));
        assert!(matches!(b.build(), Err(Error::BadNode { node: 0, .. })));
        // An in-arc packs its tail in 24 bits: one node more is refused before anything else.
        let mut b = NetworkBuilder::new();
        for _ in 0..=MAX_NODES {
            b.add_node(Point::new(0.0, 0.0));
        }
        let e = b.build().unwrap_err();
        assert_eq!(
            e,
            Error::TooManyNodes {
                nodes: MAX_NODES + 1
            }
        );
        assert!(e.to_string().contains("at most 16777215"), "{e}");
    }

    #[test]
    fn keep_largest_component_drops_dead_ends() {
        let mut b = NetworkBuilder::new();
        for i in 0..4 {
            b.add_node(Point::new(i as f64, 0.0));
        }
        b.add_edge(NodeId(0), NodeId(1), 1.0, EdgeTime::Constant(1.0));
        b.add_edge(NodeId(1), NodeId(0), 1.0, EdgeTime::Constant(1.0));
        b.add_edge(NodeId(2), NodeId(3), 1.0, EdgeTime::Constant(1.0));
        b.add_edge(NodeId(3), NodeId(2), 1.0, EdgeTime::Constant(1.0));
        b.add_edge(NodeId(2), NodeId(1), 1.0, EdgeTime::Constant(1.0));
        b.add_edge(NodeId(3), NodeId(1), 1.0, EdgeTime::Constant(1.0));
        b.add_node(Point::new(9.0, 9.0));
        b.add_edge(NodeId(4), NodeId(2), 1.0, EdgeTime::Constant(1.0));
        b.add_edge(NodeId(4), NodeId(3), 1.0, EdgeTime::Constant(1.0));
        b.add_edge(NodeId(0), NodeId(2), 1.0, EdgeTime::Constant(1.0));
        let kept = b.keep_largest_strongly_connected();
        assert_eq!(kept, vec![NodeId(0), NodeId(1), NodeId(2), NodeId(3)]);
        let net = b.build().unwrap();
        assert_eq!(net.node_count(), 4);
        assert_eq!(net.edge_count(), 7);
    }
}
