//! Landmark bounds for the route search: shortest times from and to a few landmarks, held in
//! fixed point, `48 x 2 x 4` bytes per node: six cache lines a node, read whole. A bound takes
//! every landmark, eight at a time, in exact integer arithmetic (AVX2 where the CPU has it,
//! see the search).

use super::graph::InEdges;
use super::keys::{Key, Near};
use rayon::prelude::*;

/// Landmarks of a network that searches each drive
/// (`columns::Store::Search`), `2 x 4` bytes each per node (25 MB at
/// 65,536 nodes), every one bounding every search. On the 256 x 256 lattice's day, with the
/// bound in fixed point and AVX2, a search settles 597 nodes with the 48, and the whole day
/// runs 9.65-9.69 s against 10.14-10.17 s with 32 (717 settled) and 10.0-10.8 s with 64 (529
/// settled, 32 MB). With the bound in f32, 48 settled 11 % fewer nodes than 32 and ran 7-30 %
/// slower: a bound cost about what its lines cost to fetch.
pub const LANDMARKS: usize = 48;

/// Shortest times from and to a few landmarks, the lower bounds of A* (ALT, Goldberg and
/// Harrelson 2005): by the triangle inequality the time from a start `s` to a node `u` is at
/// least `d(L, u) - d(L, s)` and `d(s, L) - d(u, L)` for every landmark `L`. The times are
/// held as whole quanta (fixed point), so a bound is integer arithmetic, exact but for each
/// time's rounding down to a quantum.
#[derive(Debug)]
pub(super) struct Landmarks {
    /// Per node `u`, [`GROUPS`] cache lines, one per group of [`LANES`] landmarks: the
    /// times from each of the group's landmarks to `u` and from `u` to each, in whole
    /// [`quantum`](Self::quantum)s rounded down (`lines[u][g]`). A search reads a
    /// node's lines once, when it discovers it, and bounds with every landmark, eight at a
    /// time.
    pub(super) lines: Box<[[Line; GROUPS]]>,
    /// Seconds in a quantum of `lines`: a power of two, so that the longest time is at most
    /// `2^30` quanta (differences fit an `i32`).
    pub(super) quantum: f64,
    /// The bound's factor, just below 1 (see [`Landmarks::new`]), or 0 where the network's
    /// times leave no margin: the search is then plain Dijkstra.
    pub(super) shrink: f64,
    /// Whether the search's keys are [`Near`]: wherever there is a margin, which covers their
    /// rounding (without one, plain Dijkstra, the keys are exact).
    pub(super) near: bool,
}

/// A node's times from and to one group of [`LANES`] landmarks: one cache line.
#[derive(Clone, Copy, Debug, Default)]
#[repr(C, align(64))]
pub(super) struct Line {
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
    pub(super) fn new(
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
        // sums). A bound in f32 needs ten f32 steps of the longest time: a margin 55 times as
        // wide on the 256 x 256 lattice, where its search settled 19 % more nodes.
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
    pub(super) fn bytes(&self) -> usize {
        std::mem::size_of_val(&*self.lines)
    }
}

/// A lower bound on the time from a start to a node, in quanta, from their landmark lines
/// (`node`'s and `start`'s): the best of every landmark's, a line of [`LANES`] at a time (SIMD:
/// lane `j` of four arrays at once).
#[inline(always)]
#[allow(clippy::needless_range_loop)]
pub(super) fn bound(node: &[Line; GROUPS], start: &[Line; GROUPS]) -> u32 {
    let mut best = [0i32; LANES];
    for (a, b) in node.iter().zip(start) {
        for j in 0..LANES {
            let x = (a.from[j] - b.from[j]).max(b.to[j] - a.to[j]);
            best[j] = best[j].max(x);
        }
    }
    best.into_iter().fold(0, i32::max) as u32
}

/// Shortest times from `source` to every node over the CSR `start`/`adj` with weights `w` in
/// the same order (the out-edges for times from it, the in-edges for times to it).
///
/// The queue's keys are 8 bytes ([`Near`]: a time rounded down by under `2^-28` of itself),
/// so a node may come out a hair before one nearer; it is scanned with its time as it then is,
/// and again whenever that time improves, so every time ends as the least over paths, as in
/// an exact-order Dijkstra (loading the 256 x 256 day takes 0.1-0.15 s less than with 16-byte
/// exact keys).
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

#[cfg(test)]
mod tests {
    use super::super::testing::{lattice_with, petgraph_of, random_lattice};
    use super::*;
    use petgraph::graph::NodeIndex;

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
}
