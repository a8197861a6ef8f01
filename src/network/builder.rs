//! The builder: collects nodes and directed edges with a travel time per hour of day,
//! validates them, and lays them out as CSR (petgraph `Csr` style): the out-edges of node `u`
//! are the edge ids `out_start[u]..out_start[u + 1]`.
//!
//! Each distinct hourly vector of edge times is a time profile; profiles whose times are a
//! uniform scaling of another's (a city-wide hourly speed factor, the common case) share its
//! routes, one routing profile for them all.

use super::columns::{DEFAULT_ROUTING_MEMORY, RoutingProfile, Store};
use super::graph::{EdgeTime, Error, InEdges, MAX_NODES, NodeId, is_uniform_scaling};
use super::{Counter, RoadNetwork};
use crate::geom::{BBox, Point, Projection};
use petgraph::algo::kosaraju_scc;
use petgraph::graph::{DiGraph, NodeIndex};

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

    /// Validates the network and groups its hours into routing profiles, with the default
    /// routing memory ([`DEFAULT_ROUTING_MEMORY`]: landmarks are chosen and timed now where
    /// the columns do not fit it; columns are computed when first needed).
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

        // Distinct hourly time vectors become time profiles.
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

        let mut routing_profiles: Vec<RoutingProfile> = Vec::new();
        let mut profile_routing = Vec::with_capacity(profile_times.len());
        for (p, times) in profile_times.iter().enumerate() {
            let shared = routing_profiles
                .iter()
                .position(|r| is_uniform_scaling(&profile_times[r.time_profile], times));
            let r = match shared {
                Some(r) => r,
                None => {
                    routing_profiles.push(RoutingProfile {
                        time_profile: p,
                        arcs: inc.arcs(times),
                        store: Store::columns(n),
                    });
                    routing_profiles.len() - 1
                }
            };
            profile_routing.push(r as u8);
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
            profile_routing,
            routing_profiles,
            inc,
            projection: self.projection,
            bbox,
            searches: Counter::default(),
            settled: Counter::default(),
        }
        .with_routing_memory(DEFAULT_ROUTING_MEMORY))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn uniformly_scaled_hours_share_one_routing_profile() {
        let mut b = NetworkBuilder::new();
        b.add_node(Point::new(0.0, 0.0));
        b.add_node(Point::new(1.0, 0.0));
        let f: [f32; 24] = std::array::from_fn(|h| 10.0 * (1.0 + h as f32 / 10.0));
        b.add_edge(NodeId(0), NodeId(1), 1.0, EdgeTime::Hourly(f));
        let g: [f32; 24] = std::array::from_fn(|h| 20.0 * (1.0 + h as f32 / 10.0));
        b.add_edge(NodeId(1), NodeId(0), 1.0, EdgeTime::Hourly(g));
        let net = b.build().unwrap();
        assert_eq!(net.routing_profile_count(), 1);
        assert_eq!(net.travel_time_s(NodeId(0), NodeId(1), 3600.0 * 10.0), 20.0);
        // The mean speed: both edges' metres over both edges' seconds, at each hour.
        let hourly = net.hourly_mean_speeds_mps();
        for h in [0, 10, 23] {
            let want = 2.0 / (30.0 * (1.0 + h as f64 / 10.0));
            assert!((net.mean_speed_mps(h) - want).abs() < 1e-9, "hour {h}");
            assert_eq!(hourly[h], net.mean_speed_mps(h));
        }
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
