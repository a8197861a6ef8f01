//! The road network: a directed graph of nodes in the local planar frame, edges with a travel
//! time per hour of day, and shortest travel-time routes.
//!
//! Layout is CSR (petgraph `Csr` style): the out-edges of node `u` are the edge ids
//! `out_start[u]..out_start[u + 1]`. Routing is a next-hop column per target and distinct
//! hourly time profile: `column[node]` is the offset, among `node`'s out-edges, of the first
//! edge on a shortest travel-time path to the target (the lowest offset among equally short
//! ones). A vehicle chooses its next edge at every node with the column of the hour it reaches
//! that node, and traverses the edge in the time of the hour it enters it. A column is one
//! Dijkstra on the reversed graph (array heap, next hops kept while relaxing), computed the
//! first time a target is driven to and kept; [`RoadNetwork::prefetch`] computes a day's
//! targets in parallel before it starts. The hot loop only reads arrays.
//!
//! Memory: one byte per (target driven to, node) pair per routing profile: at most 16 MB for
//! 4,000 nodes. Profiles whose times are a uniform scaling of another's (a city-wide hourly
//! speed factor, the common case) share its columns. A network whose columns would not all fit
//! its routing memory ([`DEFAULT_ROUTING_MEMORY`], [`RoadNetwork::with_routing_memory`]) keeps
//! the most recently used ones, packed at as few bits a hop as its largest out-degree needs,
//! and computes a dropped one again when it is next needed: the same routes in bounded memory,
//! for more Dijkstras ([`RoadNetwork::columns_routed`]).

use crate::geom::{BBox, Point, Projection};
use petgraph::algo::kosaraju_scc;
use petgraph::graph::{DiGraph, NodeIndex};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, OnceLock};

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
                        times_in: inc.times_in(times),
                        columns: Columns::new(n, usize::MAX, 0),
                    });
                    routes.len() - 1
                }
            };
            profile_route.push(r as u8);
        }
        set_routing_memory(&mut routes, &out_start, DEFAULT_ROUTING_MEMORY);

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
        })
    }
}

/// Gives every profile's columns an equal share of `bytes` (all of them kept when they fit).
fn set_routing_memory(routes: &mut [Routes], out_start: &[u32], bytes: usize) {
    let n = out_start.len() - 1;
    let max_degree = out_start
        .windows(2)
        .map(|w| (w[1] - w[0]) as usize)
        .max()
        .unwrap_or(0);
    let share = bytes / routes.len().max(1);
    for r in routes {
        r.columns = Columns::new(n, share, max_degree);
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
}

/// The next hop of every node towards `target` under `times` (the out-edge's offset among the
/// node's out-edges; [`NO_HOP`] at the target and where it is unreachable): Dijkstra on the
/// reversed graph over plain arrays, a binary heap with lazy deletion, the hop kept while
/// relaxing. A node's hop is the out-edge minimising its time plus its head's time to the
/// target, the lowest offset among equal ones: every candidate is relaxed from its settled head
/// (sums added from the target outwards, as petgraph's `dijkstra` adds them), a smaller sum
/// replaces the hop, an equal one with a lower offset too.
fn column(
    target: usize,
    inc: &InEdges,
    times_in: &[f32],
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
        for ((&u, &t), &offset) in inc.from[lo..hi]
            .iter()
            .zip(&times_in[lo..hi])
            .zip(&inc.offset[lo..hi])
        {
            let u = u as usize;
            let nd = d + t as f64;
            if nd < dist[u] {
                dist[u] = nd;
                hop[u] = offset;
                heap.push(pack(nd, u as u32));
            } else if nd == dist[u] && offset < hop[u] {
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

/// The next-hop columns of one routing profile (the hours whose times are `profile`'s, up to
/// a factor), each computed the first time it is needed.
#[derive(Clone, Debug)]
struct Routes {
    /// The profile whose times the columns are computed with.
    profile: usize,
    /// Its times in in-edge order ([`InEdges::times_in`]).
    times_in: Box<[f32]>,
    columns: Columns,
}

/// Routing memory a network may hold in next-hop columns unless told otherwise
/// ([`RoadNetwork::with_routing_memory`]): 512 MiB, every byte column of a network of up to
/// ~23,000 nodes (one routing profile); over that, packed columns.
pub const DEFAULT_ROUTING_MEMORY: usize = 512 << 20;

/// Where a routing profile's columns live.
#[derive(Debug)]
enum Columns {
    /// Every column kept once computed: all of them fit the routing memory (`n x n` bytes per
    /// routing profile: ~23,000 nodes at the default, one profile).
    Kept(Box<[OnceLock<Box<[u8]>>]>),
    /// At most `cap` columns kept, the least recently used dropped first (a network whose
    /// n x n bytes exceed the routing memory), packed ([`Packed`]). A dropped column is
    /// computed again when next needed, so routes are the same either way; only time is lost.
    Bounded(Bounded),
}

impl Columns {
    /// A store for `n` targets in `bytes`, the nodes of at most `max_degree` out-edges.
    fn new(n: usize, bytes: usize, max_degree: usize) -> Self {
        if bytes / n >= n {
            return Columns::Kept((0..n).map(|_| OnceLock::new()).collect());
        }
        let shift = Packed::shift_for(max_degree);
        let cap = (bytes / Packed::bytes(n, shift)).clamp(1, n);
        Columns::Bounded(Bounded::new(n, cap, shift))
    }

    fn resident(&self) -> usize {
        match self {
            Columns::Kept(c) => c.iter().filter(|c| c.get().is_some()).count(),
            Columns::Bounded(b) => b.resident.load(Ordering::Relaxed),
        }
    }

    fn is_resident(&self, target: usize) -> bool {
        match self {
            Columns::Kept(c) => c[target].get().is_some(),
            Columns::Bounded(b) => b.slot(target).is_some(),
        }
    }
}

impl Clone for Columns {
    /// A kept store's clone holds the columns computed so far; a bounded one's starts empty.
    fn clone(&self) -> Self {
        match self {
            Columns::Kept(c) => Columns::Kept(c.clone()),
            Columns::Bounded(b) => Columns::Bounded(Bounded::new(b.slots.len(), b.cap, b.shift)),
        }
    }
}

/// A column borrowed from a [`Columns::Kept`] store or shared out of a bounded one.
enum Column<'a> {
    Kept(&'a [u8]),
    Packed(Packed),
}

/// Where a column's hops are read from in [`RoadNetwork::drive`]'s walk.
trait Hops {
    /// The hop of `node` ([`NO_HOP`] at the target).
    fn hop(&self, node: usize) -> u8;
}

impl Hops for &[u8] {
    #[inline]
    fn hop(&self, node: usize) -> u8 {
        self[node]
    }
}

impl Hops for Column<'_> {
    #[inline]
    fn hop(&self, node: usize) -> u8 {
        match self {
            Column::Kept(c) => c[node],
            Column::Packed(c) => c.hop(node),
        }
    }
}

impl Column<'_> {
    /// Every hop, one byte each.
    #[cfg(test)]
    fn to_vec(&self, n: usize) -> Vec<u8> {
        (0..n).map(|v| self.hop(v)).collect()
    }
}

/// A column of a bounded store: `bits` (1, 2, 4 or 8: enough for the network's largest
/// out-degree) per hop, the target's own [`NO_HOP`] implied, so a lattice's column takes a
/// quarter of the bytes and a store holds four times as many.
#[derive(Clone, Debug)]
struct Packed {
    data: Arc<[u8]>,
    /// log2 of the bits per hop.
    shift: u32,
    target: usize,
}

impl Packed {
    /// log2 of the bits per hop for nodes of at most `max_degree` out-edges.
    fn shift_for(max_degree: usize) -> u32 {
        match max_degree {
            0..=2 => 0,
            3..=4 => 1,
            5..=16 => 2,
            _ => 3,
        }
    }

    /// Bytes of a packed column of `n` hops.
    fn bytes(n: usize, shift: u32) -> usize {
        (n << shift).div_ceil(8)
    }

    fn pack(hops: &[u8], shift: u32) -> Arc<[u8]> {
        let bits = 1u32 << shift;
        let mask = ((1u16 << bits) - 1) as u8;
        hops.chunks(8 >> shift)
            .map(|c| {
                c.iter().enumerate().fold(0u8, |byte, (i, &h)| {
                    byte | ((h & mask) << (i as u32 * bits))
                })
            })
            .collect()
    }
}

impl Hops for Packed {
    #[inline]
    fn hop(&self, node: usize) -> u8 {
        if node == self.target {
            return NO_HOP;
        }
        let bits = 1u32 << self.shift;
        let per = 8 >> self.shift;
        let byte = self.data[node / per];
        (byte >> ((node % per) as u32 * bits)) & ((1u16 << bits) - 1) as u8
    }
}

/// A target's column in a [`Bounded`] store, when held.
type Slot = Mutex<Option<Arc<[u8]>>>;

/// A least-recently-used cache of columns, one slot per target.
#[derive(Debug)]
struct Bounded {
    slots: Box<[Slot]>,
    /// `clock` at the slot's last use.
    used: Box<[AtomicU64]>,
    clock: AtomicU64,
    resident: AtomicUsize,
    /// Columns computed so far, recomputed ones included.
    computed: AtomicUsize,
    cap: usize,
    /// log2 of the bits per hop ([`Packed`]).
    shift: u32,
    /// Held by the one thread evicting at a time.
    evicting: Mutex<()>,
}

impl Bounded {
    fn new(n: usize, cap: usize, shift: u32) -> Self {
        Self {
            shift,
            slots: (0..n).map(|_| Mutex::new(None)).collect(),
            used: (0..n).map(|_| AtomicU64::new(0)).collect(),
            clock: AtomicU64::new(0),
            resident: AtomicUsize::new(0),
            computed: AtomicUsize::new(0),
            cap,
            evicting: Mutex::new(()),
        }
    }

    fn slot(&self, target: usize) -> Option<Arc<[u8]>> {
        self.slots[target]
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .clone()
    }

    /// The column of `target`, computed with `compute` (one hop byte per node) and packed
    /// when it is not held.
    fn get(&self, target: usize, compute: impl FnOnce() -> Box<[u8]>) -> Packed {
        let packed = |data| Packed {
            data,
            shift: self.shift,
            target,
        };
        let stamp = self.clock.fetch_add(1, Ordering::Relaxed) + 1;
        self.used[target].store(stamp, Ordering::Relaxed);
        if let Some(c) = self.slot(target) {
            return packed(c);
        }
        let c = Packed::pack(&compute(), self.shift);
        self.computed.fetch_add(1, Ordering::Relaxed);
        let resident = {
            // Counted under the slot's lock, as `evict` uncounts what it takes.
            let mut slot = self.slots[target].lock().unwrap_or_else(|e| e.into_inner());
            if let Some(kept) = slot.as_ref() {
                return packed(Arc::clone(kept));
            }
            *slot = Some(Arc::clone(&c));
            self.resident.fetch_add(1, Ordering::Relaxed) + 1
        };
        if resident > self.cap {
            self.evict();
        }
        packed(c)
    }

    /// Drops the least recently used columns down to 7/8 of `cap` (so evictions come in
    /// batches: one scan of the slots per `cap / 8` columns computed). One thread at a time;
    /// the next finds the count already down and returns.
    fn evict(&self) {
        let _one = self.evicting.lock().unwrap_or_else(|e| e.into_inner());
        let keep = self.cap - (self.cap / 8).max(1);
        let mut kept: Vec<(u64, u32)> = (0..self.slots.len())
            .filter(|&t| self.slot(t).is_some())
            .map(|t| (self.used[t].load(Ordering::Relaxed), t as u32))
            .collect();
        if kept.len() <= keep {
            return;
        }
        let drop = kept.len() - keep;
        kept.select_nth_unstable(drop - 1);
        for &(_, t) in &kept[..drop] {
            let taken = self.slots[t as usize]
                .lock()
                .unwrap_or_else(|e| e.into_inner())
                .take();
            if taken.is_some() {
                self.resident.fetch_sub(1, Ordering::Relaxed);
            }
        }
    }
}

thread_local! {
    /// Dijkstra's scratch arrays, one set per thread.
    static SCRATCH: std::cell::RefCell<(Vec<f64>, Heap)> =
        const { std::cell::RefCell::new((Vec::new(), Heap::new())) };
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

    /// The same network holding at most `bytes` of next-hop columns (default
    /// [`DEFAULT_ROUTING_MEMORY`]), with none computed yet. Below `n x n` bytes per routing
    /// profile the least recently used columns are dropped and computed again when next
    /// needed: the same routes in less memory, at the cost of time.
    pub fn with_routing_memory(mut self, bytes: usize) -> Self {
        set_routing_memory(&mut self.routes, &self.out_start, bytes);
        self
    }

    /// Whether every column, once computed, is kept (the network's columns fit its routing
    /// memory). When not, prefetch what is about to be driven to, not a whole day.
    pub fn keeps_every_column(&self) -> bool {
        self.routes
            .iter()
            .all(|r| matches!(r.columns, Columns::Kept(_)))
    }

    /// Targets whose next-hop columns are held now, over all routing profiles.
    pub fn columns_computed(&self) -> usize {
        self.routes.iter().map(|r| r.columns.resident()).sum()
    }

    /// Columns computed so far over all routing profiles, those dropped and computed again
    /// counted each time (with every column kept, [`columns_computed`](Self::columns_computed)).
    pub fn columns_routed(&self) -> usize {
        self.routes
            .iter()
            .map(|r| match &r.columns {
                Columns::Kept(_) => r.columns.resident(),
                Columns::Bounded(b) => b.computed.load(Ordering::Relaxed),
            })
            .sum()
    }

    /// The next-hop column of `target` for routing profile `route`, computed now if it is not
    /// held.
    fn column(&self, route: usize, target: usize) -> Column<'_> {
        let compute = || self.compute_column(route, target);
        match &self.routes[route].columns {
            Columns::Kept(c) => Column::Kept(c[target].get_or_init(compute)),
            Columns::Bounded(b) => Column::Packed(b.get(target, compute)),
        }
    }

    /// One Dijkstra: the column of `target` for routing profile `route`.
    fn compute_column(&self, route: usize, target: usize) -> Box<[u8]> {
        let times_in = &self.routes[route].times_in;
        SCRATCH.with_borrow_mut(|(dist, heap)| column(target, &self.inc, times_in, dist, heap))
    }

    /// The routing profile of `hour`.
    #[inline]
    fn route_of(&self, hour: usize) -> usize {
        self.profile_route[self.hour_profile[hour] as usize] as usize
    }

    /// Computes the columns of `targets` not held yet, for every routing profile, in
    /// parallel: what a day will drive to (its trips' ends) before it starts, so the
    /// simulation itself rarely stops to route; with bounded routing memory, what the next
    /// minutes drive to (it also marks the held ones as just used).
    pub fn prefetch(&self, targets: impl IntoIterator<Item = NodeId>) {
        let mut wanted: Vec<u32> = targets.into_iter().map(|t| t.0).collect();
        wanted.sort_unstable();
        wanted.dedup();
        let jobs: Vec<(usize, usize)> = (0..self.routes.len())
            .flat_map(|r| {
                let wanted = &wanted;
                let columns = &self.routes[r].columns;
                wanted
                    .iter()
                    .map(|&t| t as usize)
                    .filter(move |&t| {
                        matches!(columns, Columns::Bounded(_)) || !columns.is_resident(t)
                    })
                    .map(move |t| (r, t))
            })
            .collect();
        if jobs.len() < 2 {
            for (r, t) in jobs {
                self.column(r, t);
            }
            return;
        }
        jobs.into_par_iter().for_each(|(r, t)| {
            self.column(r, t);
        });
    }

    /// First edge of a shortest path from `node` to `target` under the times of `hour`;
    /// `None` when `node == target`.
    #[inline]
    pub fn next_edge(&self, node: NodeId, target: NodeId, hour: usize) -> Option<EdgeId> {
        let hop = self
            .column(self.route_of(hour), target.idx())
            .hop(node.idx());
        (hop != NO_HOP).then(|| EdgeId(self.out_start[node.idx()] + hop as u32))
    }

    /// Drives the shortest path from `from` to `to` leaving at `start_s`: at each node the route
    /// of that hour, each edge at the time of the hour it is entered. O(edges on the path); the
    /// hour's tables are looked up again only when the drive crosses an hour boundary.
    pub fn drive(&self, from: NodeId, to: NodeId, start_s: f64) -> Drive {
        // One walk per store, so the hot loop indexes a plain slice.
        let first = self.routes.first().map(|r| &r.columns);
        if let Some(Columns::Bounded(_)) = first {
            self.drive_with(from, start_s, |r| match &self.routes[r].columns {
                Columns::Bounded(b) => b.get(to.idx(), || self.compute_column(r, to.idx())),
                Columns::Kept(_) => unreachable!("every profile has the same store"),
            })
        } else {
            self.drive_with(from, start_s, |r| match &self.routes[r].columns {
                Columns::Kept(c) => &**c[to.idx()].get_or_init(|| self.compute_column(r, to.idx())),
                Columns::Bounded(_) => unreachable!("every profile has the same store"),
            })
        }
    }

    /// [`drive`](Self::drive) with the target's column of a routing profile from `column_of`.
    #[inline]
    fn drive_with<C: Hops>(
        &self,
        from: NodeId,
        start_s: f64,
        mut column_of: impl FnMut(usize) -> C,
    ) -> Drive {
        let mut node = from.idx();
        let mut t = start_s;
        let mut length_m = 0.0;
        let mut edges = 0;
        let mut hour_end = f64::NEG_INFINITY;
        let mut column: Option<C> = None;
        let mut times: &[f32] = &[];
        let mut route = usize::MAX;
        loop {
            if t >= hour_end {
                let hour = hour_of(t);
                hour_end = ((t / 3600.0).floor() + 1.0) * 3600.0;
                let profile = self.hour_profile[hour] as usize;
                let r = self.profile_route[profile] as usize;
                if r != route {
                    column = Some(column_of(r));
                    route = r;
                }
                times = &self.profile_times[profile];
            }
            let hop = column
                .as_ref()
                .expect("set in the first iteration")
                .hop(node);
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

    /// Where a vehicle that left `from` for `to` at `start_s` is at `at_s` (the same walk as
    /// [`drive`](Self::drive), stopped part-way). O(edges on the path).
    pub fn locate(&self, from: NodeId, to: NodeId, start_s: f64, at_s: f64) -> Location {
        let mut node = from;
        let mut t = start_s;
        let mut driven_m = 0.0;
        while at_s > t {
            let hour = hour_of(t);
            let Some(e) = self.next_edge(node, to, hour) else {
                break;
            };
            let dt = self.edge_time_s(e, hour) as f64;
            let len = self.edge_len_m[e.idx()] as f64;
            if at_s < t + dt {
                let frac = (at_s - t) / dt;
                let (a, b) = (
                    self.pos[node.idx()],
                    self.pos[self.edge_to[e.idx()] as usize],
                );
                return Location {
                    edge: Some(e),
                    node,
                    frac,
                    point: a.lerp(b, frac),
                    driven_m: driven_m + len * frac,
                };
            }
            t += dt;
            driven_m += len;
            node = NodeId(self.edge_to[e.idx()]);
        }
        Location {
            edge: None,
            node,
            frac: 0.0,
            point: self.pos[node.idx()],
            driven_m,
        }
    }

    /// The edges of the route [`drive`](Self::drive) takes. O(edges on the path).
    pub fn path(&self, from: NodeId, to: NodeId, start_s: f64) -> Vec<EdgeId> {
        let mut out = Vec::new();
        let (mut node, mut t) = (from, start_s);
        while let Some(e) = self.next_edge(node, to, hour_of(t)) {
            t += self.edge_time_s(e, hour_of(t)) as f64;
            node = NodeId(self.edge_to[e.idx()]);
            out.push(e);
        }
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
        let mut graph: DiGraph<(), u32> = DiGraph::with_capacity(n, net.edge_count());
        for _ in 0..n {
            graph.add_node(());
        }
        for e in 0..net.edge_count() {
            graph.add_edge(
                NodeIndex::new(net.edge_from[e] as usize),
                NodeIndex::new(net.edge_to[e] as usize),
                e as u32,
            );
        }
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
    fn random_lattice(side: usize, seed: u64) -> RoadNetwork {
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
        let time = |rng: &mut rand::rngs::Xoshiro256PlusPlus| {
            // Whole seconds from a small range: many equal-time paths.
            let base: [f32; 24] = std::array::from_fn(|_| rng.random_range(1..6) as f32 * 10.0);
            EdgeTime::Hourly(base)
        };
        for y in 0..side {
            for x in 0..side {
                let i = y * side + x;
                let mut link = |j: usize, rng: &mut rand::rngs::Xoshiro256PlusPlus| {
                    b.add_edge(ids[i], ids[j], 100.0, time(rng));
                    b.add_edge(ids[j], ids[i], 100.0, time(rng));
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
                    .flat_map(|t| net.column(r, t).to_vec(net.node_count()))
                    .collect()
            })
            .collect()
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
            assert_eq!(net.column(r, 48).to_vec(49), lazy.column(r, 48).to_vec(49));
        }
        assert_eq!(net.columns_computed(), 2 * net.routing_tables());
    }

    #[test]
    fn bounded_routing_memory_drives_the_same_routes_in_a_few_columns() {
        use rand::{RngExt, SeedableRng};
        let kept = random_lattice(9, 4);
        let (n, profiles) = (kept.node_count(), kept.routing_tables());
        assert!(kept.keeps_every_column());
        assert!(
            kept.clone()
                .with_routing_memory(n * n * profiles)
                .keeps_every_column()
        );
        // Room for 5 byte columns per profile of the 81 targets: 9 of 4 bits (the lattice's
        // diagonals give nodes up to 8 out-edges).
        let bounded = kept.clone().with_routing_memory(5 * n * profiles);
        assert!(!bounded.keeps_every_column());
        let Columns::Bounded(b) = &bounded.routes[0].columns else {
            panic!("bounded");
        };
        assert_eq!((b.cap, b.shift), (9, 2), "405 bytes, 41 a column");
        let mut rng = rand::rngs::Xoshiro256PlusPlus::seed_from_u64(1);
        for _ in 0..400 {
            let (from, to) = (
                NodeId(rng.random_range(0..n as u32)),
                NodeId(rng.random_range(0..n as u32)),
            );
            let start_s = rng.random_range(0.0..86_400.0);
            assert_eq!(
                bounded.drive(from, to, start_s),
                kept.drive(from, to, start_s)
            );
            assert_eq!(
                bounded.path(from, to, start_s),
                kept.path(from, to, start_s)
            );
            assert_eq!(
                bounded.locate(from, to, start_s, start_s + 200.0),
                kept.locate(from, to, start_s, start_s + 200.0)
            );
            assert!(bounded.columns_computed() <= 9 * profiles);
        }
        // The least recently used go first: a target just driven to is still held.
        bounded.prefetch([NodeId(7)]);
        for t in [1, 2, 3] {
            bounded.drive(NodeId(0), NodeId(t), 0.0);
        }
        for r in 0..profiles {
            let Columns::Bounded(b) = &bounded.routes[r].columns else {
                panic!("bounded");
            };
            assert!(b.slot(7).is_some());
            if r == bounded.route_of(0) {
                assert!(b.slot(3).is_some());
            }
        }
        // A clone starts empty, with the same bound.
        let fresh = bounded.clone();
        assert_eq!(fresh.columns_computed(), 0);
        assert!(!fresh.keeps_every_column());
    }

    #[test]
    fn packed_columns_read_back_every_hop() {
        use rand::{RngExt, SeedableRng};
        let mut rng = rand::rngs::Xoshiro256PlusPlus::seed_from_u64(2);
        for (max_degree, shift) in [
            (1, 0),
            (2, 0),
            (3, 1),
            (4, 1),
            (5, 2),
            (16, 2),
            (17, 3),
            (254, 3),
        ] {
            assert_eq!(Packed::shift_for(max_degree), shift);
            for n in [1usize, 7, 8, 9, 100] {
                let target = n / 2;
                let mut hops: Vec<u8> = (0..n)
                    .map(|_| rng.random_range(0..max_degree as u8))
                    .collect();
                hops[target] = NO_HOP;
                let p = Packed {
                    data: Packed::pack(&hops, shift),
                    shift,
                    target,
                };
                assert_eq!(p.data.len(), Packed::bytes(n, shift));
                assert_eq!((0..n).map(|v| p.hop(v)).collect::<Vec<_>>(), hops);
            }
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
