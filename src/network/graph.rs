//! The graph's parts: node and edge ids, an edge's travel time per hour of day, the in-edges
//! of every node (CSR, for searches towards a target) and the errors of an invalid network.
//! [`super::builder`] assembles them into a [`RoadNetwork`](super::RoadNetwork).

index_id!(
    /// Index of a node in a [`RoadNetwork`](super::RoadNetwork).
    NodeId
);
index_id!(
    /// Index of an edge in a [`RoadNetwork`](super::RoadNetwork) (CSR order: grouped by source
    /// node).
    EdgeId
);

/// Travel time of an edge, in seconds.
#[derive(Clone, Debug, PartialEq)]
pub enum EdgeTime {
    /// The same at every hour of the day.
    Constant(f32),
    /// One value per hour of day, 0..24 from midnight.
    Hourly([f32; 24]),
}

impl EdgeTime {
    pub(super) fn at(&self, hour: usize) -> f32 {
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

/// True when `b` is `a` times one positive factor (within float noise): same shortest paths.
pub(super) fn is_uniform_scaling(a: &[f32], b: &[f32]) -> bool {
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
pub(super) struct InEdges {
    pub(super) start: Vec<u32>,
    pub(super) from: Vec<u32>,
    edge: Vec<u32>,
    /// The edge's offset among its tail's out-edges (the next hop it is).
    offset: Vec<u8>,
}

impl InEdges {
    pub(super) fn new(n: usize, edge_from: &[u32], edge_to: &[u32], out_start: &[u32]) -> Self {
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
    pub(super) fn times_in(&self, times: &[f32]) -> Box<[f32]> {
        self.edge.iter().map(|&e| times[e as usize]).collect()
    }

    /// The in-edges as Dijkstra towards a target reads them, with `times` (per edge id).
    pub(super) fn arcs(&self, times: &[f32]) -> Box<[InArc]> {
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
pub(super) struct InArc {
    tail_hop: u32,
    pub(super) time: f32,
}

impl InArc {
    #[inline]
    pub(super) fn tail(self) -> usize {
        (self.tail_hop >> 8) as usize
    }

    #[inline]
    pub(super) fn hop(self) -> u8 {
        self.tail_hop as u8
    }
}
