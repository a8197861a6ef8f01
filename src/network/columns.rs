//! Next-hop columns: one byte per node and target, per routing profile, for a network whose
//! columns all fit its routing memory. A column is one Dijkstra on the reversed graph (array
//! heap, next hops kept while relaxing), computed the first time a target is driven to and
//! kept; [`RoadNetwork::precompute_columns`] computes a day's targets in parallel before it
//! starts. The hot loop only reads arrays.

use super::graph::{InArc, InEdges};
use super::keys::{pack, unpack};
use super::landmarks::Landmarks;
use super::{NO_HOP, NodeId, RoadNetwork};
use rayon::prelude::*;
use std::sync::{Arc, OnceLock};

/// The next hop of every node towards `target` under `times` (the out-edge's offset among the
/// node's out-edges; [`NO_HOP`] at the target and where it is unreachable): Dijkstra on the
/// reversed graph over plain arrays, a binary heap with lazy deletion, the hop kept while
/// relaxing. A node's hop is the out-edge minimising its time plus its head's time to the
/// target, the lowest offset among equal ones: every candidate is relaxed from its settled head
/// (sums added from the target outwards, as petgraph's `dijkstra` adds them), a smaller sum
/// replaces the hop, an equal one with a lower offset too, unless its head is no nearer the
/// target than the node (an edge so short that f64 rounding absorbs it): a hop always leads
/// to a node settled earlier, so no route can loop.
pub(super) fn column(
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
pub(super) type Heap = std::collections::BinaryHeap<std::cmp::Reverse<u128>>;

/// One routing profile: the hours whose times are `time_profile`'s, up to a factor, and
/// where their next hops come from.
#[derive(Clone, Debug)]
pub(super) struct RoutingProfile {
    /// The time profile whose times the routes are computed with.
    pub(super) time_profile: usize,
    /// The in-edges with its times ([`InEdges::arcs`]).
    pub(super) arcs: Box<[InArc]>,
    pub(super) store: Store,
}

/// Routing memory a network may hold in next-hop columns unless told otherwise
/// ([`RoadNetwork::with_routing_memory`]): 64 MiB, every column of a network of up to 8,192
/// nodes (one routing profile); over that, each drive searches its own route. On the synthetic
/// lattice's 150,000-trip day searching is 1.27x faster at 8,100 nodes (1.60 s against 2.03 s
/// with columns), and 1.3x slower at 4,096 (0.96-0.99 s against 0.73-0.74 s); at 16,384 a
/// search with its bound in f32 was 2.3x faster. Whether a run that fits them keeps them is
/// [`COLUMN_TRIPS_PER_NODE`]'s rule.
pub const DEFAULT_ROUTING_MEMORY: usize = 64 << 20;

/// Trips a node from which a run keeps columns that fit ([`RoadNetwork::with_routing_for`]):
/// the two are level at ~27 on the synthetic lattice's 150,000-trip day (the search's bound
/// in fixed point and AVX2): at 26 (5,776 nodes) searched 1.17-1.27 s, columns 1.27-1.30 s;
/// at 31 (4,900 nodes) columns are 1.1x faster (0.94-0.95 s against 1.04-1.12 s),
/// at 37 (4,096 nodes) 1.3x; at 18.5 (8,100 nodes) searching is 1.27x faster, and at 4.5 (the
/// Manhattan day, 18,843 trips on 4,197 nodes) faster still. (A search with its bound in f32
/// was level with columns at ~18.)
pub const COLUMN_TRIPS_PER_NODE: usize = 28;

/// Where a routing profile's next hops come from.
#[derive(Clone, Debug)]
pub(super) enum Store {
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
    pub(super) fn columns(n: usize) -> Self {
        Store::Columns((0..n).map(|_| OnceLock::new()).collect())
    }

    /// Columns held now (0 for a store that searches).
    pub(super) fn resident(&self) -> usize {
        match self {
            Store::Columns(c) => c.iter().filter(|c| c.get().is_some()).count(),
            Store::Search(_) => 0,
        }
    }
}

thread_local! {
    /// Dijkstra's scratch arrays, one set per thread.
    static SCRATCH: std::cell::RefCell<(Vec<f64>, Heap)> =
        const { std::cell::RefCell::new((Vec::new(), Heap::new())) };
}

impl RoadNetwork {
    /// The next-hop column of `target` for routing profile `profile`, computed now if it is
    /// not held.
    pub(super) fn column<'a>(
        &self,
        columns: &'a [OnceLock<Box<[u8]>>],
        profile: usize,
        target: usize,
    ) -> &'a [u8] {
        columns[target].get_or_init(|| self.compute_column(profile, target))
    }

    /// One Dijkstra: the column of `target` for routing profile `profile`.
    fn compute_column(&self, profile: usize, target: usize) -> Box<[u8]> {
        let arcs = &self.routing_profiles[profile].arcs;
        SCRATCH.with_borrow_mut(|(dist, heap)| column(target, &self.inc, arcs, dist, heap))
    }

    /// Computes the columns of `targets` not held yet, for every routing profile, in
    /// parallel: what a day will drive to (its trips' ends) before it starts, so the
    /// simulation itself rarely stops to route. Nothing for a network that searches each
    /// drive.
    pub fn precompute_columns(&self, targets: impl IntoIterator<Item = NodeId>) {
        let mut wanted: Vec<u32> = targets.into_iter().map(|t| t.0).collect();
        wanted.sort_unstable();
        wanted.dedup();
        let jobs: Vec<(usize, usize)> = (0..self.routing_profiles.len())
            .flat_map(|r| {
                let wanted = &wanted;
                let store = &self.routing_profiles[r].store;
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
            if let Store::Columns(c) = &self.routing_profiles[r].store {
                self.column(c, r, t);
            }
        };
        if jobs.len() < 2 {
            jobs.into_iter().for_each(compute);
        } else {
            jobs.into_par_iter().for_each(compute);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::testing::{petgraph_of, random_lattice, searching, three_nodes};
    use super::*;
    use crate::network::graph::is_uniform_scaling;
    use petgraph::graph::NodeIndex;

    /// Every column of every routing profile as petgraph's Dijkstra gives it, one table per
    /// profile (target-major): the reference the network's columns must equal, hop for hop.
    fn reference_columns(net: &RoadNetwork) -> Vec<Vec<u8>> {
        use petgraph::algo::dijkstra;
        use petgraph::visit::{EdgeRef, Reversed};
        let n = net.node_count();
        let graph = petgraph_of(net);
        let mut out = vec![Vec::new(); net.routing_profiles.len()];
        for (p, &r) in net.profile_routing.iter().enumerate() {
            if !out[r as usize].is_empty() {
                continue;
            }
            let times = &net.profile_times[net.routing_profiles[r as usize].time_profile];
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

    /// Every column of every routing profile, as one table per profile (target-major).
    fn all_columns(net: &RoadNetwork) -> Vec<Vec<u8>> {
        (0..net.routing_profiles.len())
            .map(|r| {
                (0..net.node_count())
                    .flat_map(|t| column_of(net, r, t))
                    .collect()
            })
            .collect()
    }

    /// The column of `target` for routing profile `r`, computed if need be.
    fn column_of(net: &RoadNetwork, r: usize, target: usize) -> Vec<u8> {
        let Store::Columns(c) = &net.routing_profiles[r].store else {
            panic!("a network that keeps columns");
        };
        net.column(c, r, target).to_vec()
    }

    #[test]
    fn columns_equal_petgraphs_dijkstra_hop_for_hop() {
        for seed in 0..4 {
            let net = random_lattice(9, seed);
            assert!(net.routing_profile_count() > 1);
            assert_eq!(
                all_columns(&net),
                reference_columns(&net),
                "lattice seed {seed}"
            );
        }
        // The bundled Manhattan network (it ships in the repository).
        let data = crate::scenario::default_data_dir();
        let path = data.join("manhattan/manhattan_network.json");
        let (net, _) = crate::demand::import::osmnx_network(&path).unwrap();
        assert_eq!(
            all_columns(&net),
            reference_columns(&net),
            "the Manhattan network"
        );
    }

    #[test]
    fn columns_are_computed_when_first_driven_to_or_precomputed_and_agree() {
        let net = random_lattice(7, 9);
        assert_eq!(net.columns_computed(), 0, "building routes nothing");
        let lazy = net.clone();
        let d = lazy.drive(NodeId(0), NodeId(48), 8.0 * 3600.0 - 30.0);
        assert!(lazy.columns_computed() >= 1);
        // Precomputed in parallel, the same columns; every profile of the target is computed.
        net.precompute_columns([NodeId(48), NodeId(3), NodeId(48)]);
        assert_eq!(net.columns_computed(), 2 * net.routing_profile_count());
        assert_eq!(net.drive(NodeId(0), NodeId(48), 8.0 * 3600.0 - 30.0), d);
        for r in 0..net.routing_profile_count() {
            assert_eq!(column_of(&net, r, 48), column_of(&lazy, r, 48));
        }
        assert_eq!(net.columns_computed(), 2 * net.routing_profile_count());
    }

    #[test]
    fn ties_that_rounding_absorbs_both_ways_cannot_make_a_route_loop() {
        // 0 <-> 1 take 1e-30 s each way, so in f64 both are 1 s from node 2: were an equal sum
        // with a lower offset to take the hop whatever its head, 0 would hop to 1 and 1 to 0,
        // and a drive from either would never arrive.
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
}
