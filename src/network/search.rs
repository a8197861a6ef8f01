//! The route search of a network that keeps no columns: each drive searches from its target
//! back to its start, A* over the reversed graph with landmark bounds (ALT), and stops once
//! the start is settled. Every node of the route is settled before the start, with the hop
//! its column would hold (the bound is shrunk so that a node whose hop ties another's is
//! settled after it), so the routes are the same; memory is the landmarks'. The search asks
//! for a node's landmark lines and in-edges as soon as it reaches the node, and for the lines
//! of the next node's in-neighbours as soon as its queue says which node is next.

use super::keys::{Key, Near};
use super::landmarks::{Landmarks, bound};
use super::{NO_HOP, RoadNetwork};
use std::sync::atomic::Ordering;

/// Asks for the cache line of `x` (a hint: no effect on results; none off x86-64).
#[inline(always)]
fn prefetch_line<T>(x: &T) {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::{_MM_HINT_T0, _mm_prefetch};
        // SAFETY: a prefetch never faults, and `x` is a valid reference anyway.
        unsafe { _mm_prefetch::<_MM_HINT_T0>((x as *const T).cast::<i8>()) };
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = x;
}

/// One search's arrays, reused by the next on the same thread: what a node holds is current
/// when its stamp is the search's `round`, so starting one costs nothing.
#[derive(Debug, Default)]
pub(super) struct Search {
    round: u16,
    /// Per node, together: four to a cache line.
    nodes: Vec<SearchNode>,
    /// The queue of a search with landmark bounds: 8-byte keys ([`Near`]), in a 4-ary heap
    /// (3-4 % off the 256 x 256 day against std's binary heap; with 16-byte keys the two are
    /// level).
    near: dary_heap::QuaternaryHeap<Near>,
    /// The queue of a search without a margin (plain Dijkstra): exact keys.
    exact: dary_heap::QuaternaryHeap<std::cmp::Reverse<u128>>,
}

/// What one search looks for: the route from `start` to `target` under routing profile
/// `profile`, bounded by `landmarks`, in the scratch round `round`.
#[derive(Clone, Copy)]
struct Query<'a> {
    landmarks: &'a Landmarks,
    profile: usize,
    target: usize,
    start: usize,
    round: u16,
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
    pub(super) fn hop(&self, node: usize) -> u8 {
        self.step(node).0
    }

    /// The hop of `node`, settled in the last search, and the node it leads to.
    #[inline]
    pub(super) fn step(&self, node: usize) -> (u8, usize) {
        let x = &self.nodes[node];
        debug_assert!(
            x.round == self.round && x.closed,
            "a node of the route is settled"
        );
        (x.hop, x.next as usize)
    }
}

thread_local! {
    /// A searching network's scratch, one per thread.
    pub(super) static SEARCH: std::cell::RefCell<Search> =
        std::cell::RefCell::new(Search::default());
}

impl RoadNetwork {
    /// Searches the reversed graph from `target` under routing profile `profile` until
    /// `start` is settled, leaving every node of the route from `start` settled in `s` with
    /// its hop.
    pub(super) fn search(
        &self,
        landmarks: &Landmarks,
        profile: usize,
        target: usize,
        start: usize,
        s: &mut Search,
    ) {
        self.searches.0.fetch_add(1, Ordering::Relaxed);
        s.begin(self.node_count());
        let query = Query {
            landmarks,
            profile,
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
    /// that takes a quarter off a search (the README has the measurements).
    #[inline(always)]
    fn search_with<K: Key>(
        &self,
        query: Query,
        nodes: &mut [SearchNode],
        heap: &mut dary_heap::QuaternaryHeap<K>,
    ) -> usize {
        let Query {
            landmarks,
            profile,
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
        let arcs = &self.routing_profiles[profile].arcs;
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
                    lines_of(u).iter().for_each(prefetch_line);
                    prefetch_line(&arcs[inc.start[u] as usize]);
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
                    lines_of(a.tail()).iter().for_each(prefetch_line);
                }
            }
        }
        settled
    }
}

#[cfg(test)]
mod tests {
    use super::super::testing::{lattice_with, random_lattice, searching, three_nodes};
    use super::*;
    use crate::network::columns::Store;
    use crate::network::{EdgeId, NodeId};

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

    #[test]
    fn a_network_over_its_routing_memory_searches_the_same_routes() {
        use rand::RngExt;
        // Whole tens of seconds (ties everywhere), several routing profiles.
        for seed in 0..3 {
            let kept = random_lattice(9 + seed as usize, seed);
            assert!(kept.routing_profile_count() > 1);
            let n = kept.node_count();
            assert!(
                kept.clone()
                    .with_routing_memory(n * n * kept.routing_profile_count())
                    .keeps_every_column()
            );
            let searched = searching(&kept);
            for r in &searched.routing_profiles {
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
        let Store::Search(l) = &tight.routing_profiles[0].store else {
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
        let Store::Search(l) = &dijkstra.routing_profiles[0].store else {
            panic!("searching");
        };
        assert_eq!(l.shrink, 0.0);
        assert!(!l.near, "exact keys without a margin");
        assert_same_routes(&kept, &dijkstra, 400, 8);
        // Every time subnormal in f32 (a bound in f32 is only non-strictly consistent there):
        // quanta of the times' own scale, a margin, 8-byte keys.
        let kept = lattice_with(9, 11, |rng| rng.random_range(1..6) as f32 * 1e-40);
        let subnormal = searching(&kept);
        let Store::Search(l) = &subnormal.routing_profiles[0].store else {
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
            let Store::Search(l) = &net.routing_profiles[0].store else {
                panic!("searching");
            };
            let (mut a, mut b) = (Search::default(), Search::default());
            for _ in 0..200 {
                let (target, start) = (rng.random_range(0..n), rng.random_range(0..n));
                a.begin(n);
                b.begin(n);
                let query = |round| Query {
                    landmarks: l,
                    profile: 0,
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
}
