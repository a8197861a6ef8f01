//! Driving a route: a vehicle chooses its next edge at every node with the hops of the hour it
//! reaches that node, and traverses the edge in the time of the hour it enters it.

use super::columns::Store;
use super::search::SEARCH;
use super::{EdgeId, NO_HOP, NodeId, RoadNetwork};
use crate::geom::Point;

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
    /// The first node it reaches at or after the time (`node` when it stands there, `edge`'s
    /// head when it is on one), when it reaches it, and the metres driven by then: where it can
    /// turn off its route going on (`to` at the drive's end once the time is past it).
    pub ahead: (NodeId, f64, f64),
}

impl RoadNetwork {
    /// First edge of a shortest path from `node` to `target` under the times of `hour`;
    /// `None` when `node == target`.
    pub fn next_edge(&self, node: NodeId, target: NodeId, hour: usize) -> Option<EdgeId> {
        if node == target {
            return None;
        }
        let r = self.routing_profile_of(hour);
        let hop = match &self.routing_profiles[r].store {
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
        let mut routing = usize::MAX;
        loop {
            if t >= hour_end {
                let hour = hour_of(t);
                hour_end = ((t / 3600.0).floor() + 1.0) * 3600.0;
                let time_profile = self.hour_profile[hour] as usize;
                let r = self.profile_routing[time_profile] as usize;
                if r != routing {
                    let Store::Columns(c) = &self.routing_profiles[r].store else {
                        unreachable!("every profile has the same store");
                    };
                    column = self.column(c, r, to.idx());
                    routing = r;
                }
                times = &self.profile_times[time_profile];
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
        let (mut hour, mut hour_end, mut routing) = (0, f64::NEG_INFINITY, usize::MAX);
        SEARCH.with_borrow_mut(|s| {
            while node != to.idx() {
                if t >= hour_end {
                    hour = hour_of(t);
                    hour_end = ((t / 3600.0).floor() + 1.0) * 3600.0;
                }
                let r = self.routing_profile_of(hour);
                // The next node from the search's own state where it searched: the walk then
                // waits on no edge's head (a cache miss a step on a large network).
                let (e, next) = match &self.routing_profiles[r].store {
                    Store::Columns(c) => {
                        let hop = self.column(c, r, to.idx())[node];
                        let e = self.out_start[node] + hop as u32;
                        (e, self.edge_to[e as usize] as usize)
                    }
                    Store::Search(l) => {
                        if r != routing {
                            self.search(l, r, to.idx(), node, s);
                            routing = r;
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
            ahead: (from, start_s, 0.0),
        };
        self.walk(from, to, start_s, |e, entered_s, dt| {
            if at_s <= entered_s {
                return false;
            }
            let len = self.edge_len_m[e.idx()] as f64;
            let head = NodeId(self.edge_to[e.idx()]);
            here.ahead = (head, entered_s + dt, here.driven_m + len);
            if at_s < entered_s + dt {
                let frac = (at_s - entered_s) / dt;
                let (a, b) = (here.point, self.pos[head.idx()]);
                here.edge = Some(e);
                here.frac = frac;
                here.point = a.lerp(b, frac);
                here.driven_m += len * frac;
                return false;
            }
            here.node = head;
            here.point = self.pos[head.idx()];
            here.driven_m += len;
            true
        });
        here
    }

    /// A vehicle `frac` of the way along `e` at `at_s` turns back to `e`'s tail, by the edge
    /// the other way (the shortest, where there are several): the tail, when it gets there and
    /// the metres back. `None` where no edge leads back (a one-way street).
    pub fn turn_back(&self, e: EdgeId, frac: f64, at_s: f64) -> Option<(NodeId, f64, f64)> {
        let (tail, head) = self.edge_endpoints(e);
        let hour = hour_of(at_s);
        let back = self
            .out_edges(head)
            .filter(|&b| self.edge_endpoints(b).1 == tail)
            .min_by(|&a, &b| {
                self.edge_time_s(a, hour)
                    .total_cmp(&self.edge_time_s(b, hour))
            })?;
        let time_s = frac * self.edge_time_s(back, hour) as f64;
        Some((tail, at_s + time_s, frac * self.edge_length_m(back) as f64))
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
    use crate::network::{EdgeTime, NetworkBuilder};

    /// 0 -> 1 -> 2 and back, 100 m apart, 60 s and 120 s per edge.
    fn line() -> RoadNetwork {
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
    fn a_vehicle_turns_off_at_the_next_node_it_reaches() {
        let net = line();
        let (n0, n1, n2) = (NodeId(0), NodeId(1), NodeId(2));
        let ahead = |at_s: f64| net.locate(n0, n2, 0.0, at_s).ahead;
        // On the first edge (0 -> 1, 60 s): it reaches 1 at 60 s, 100 m driven.
        assert_eq!(ahead(30.0), (n1, 60.0, 100.0));
        // Exactly at node 1: it turns there.
        assert_eq!(ahead(60.0), (n1, 60.0, 100.0));
        // On the second edge (1 -> 2, 120 s).
        assert_eq!(ahead(61.0), (n2, 180.0, 200.0));
        // At the start, and past the end.
        assert_eq!(ahead(0.0), (n0, 0.0, 0.0));
        assert_eq!(ahead(500.0), (n2, 180.0, 200.0));
        // A quarter of the way along 1 -> 2 it turns back by 2 -> 1 (120 s, 100 m).
        let e12 = net
            .out_edges(n1)
            .find(|&e| net.edge_endpoints(e).1 == n2)
            .unwrap();
        assert_eq!(net.turn_back(e12, 0.25, 90.0), Some((n1, 120.0, 25.0)));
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
        assert_eq!(net.routing_profile_count(), 2);
    }
}
