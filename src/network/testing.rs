//! Networks and checks the network's unit tests share.

use super::{EdgeTime, NetworkBuilder, NodeId, RoadNetwork};
use crate::geom::Point;
use petgraph::graph::{DiGraph, NodeIndex};

/// `net` as a petgraph graph, each edge weighted by its id.
pub(super) fn petgraph_of(net: &RoadNetwork) -> DiGraph<(), u32> {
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

/// A strongly connected `side x side` lattice (both directions) with a few diagonals, each
/// edge's time drawn per hour: ties and detours of every kind.
pub(super) fn random_lattice(side: usize, seed: u64) -> RoadNetwork {
    use rand::RngExt;
    lattice_with(side, seed, |rng| rng.random_range(1..6) as f32 * 10.0)
}

/// [`random_lattice`]'s shape with each edge's hourly time drawn by `time`.
pub(super) fn lattice_with(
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

/// The network that searches each drive: routing memory one byte short of its columns.
pub(super) fn searching(net: &RoadNetwork) -> RoadNetwork {
    let n = net.node_count();
    net.clone()
        .with_routing_memory(n * n * net.routing_profile_count() - 1)
}

/// Three nodes 1 m apart with `edges` (from, to, seconds), in that order.
pub(super) fn three_nodes(edges: &[(u32, u32, f32)]) -> RoadNetwork {
    let mut b = NetworkBuilder::new();
    for i in 0..3 {
        b.add_node(Point::new(i as f64, 0.0));
    }
    for &(from, to, t) in edges {
        b.add_edge(NodeId(from), NodeId(to), 1.0, EdgeTime::Constant(t));
    }
    b.build().unwrap()
}
