//! Diverting rebalancing vehicles ([`super::Config::divert_rebalancing`]): a dispatch step
//! that offers the waiting customers the vehicles on their way to rebalancing requests too,
//! each where it can first turn off its route, as NREL HIVE's and SUMO's dispatchers dispatch
//! repositioning vehicles.

use super::{Error, Event, RequestKind, RequestStatus, Simulator, VehicleStatus};
use crate::dispatch::{RequestId, VehicleId};
use crate::network::NodeId;

impl Simulator {
    /// The customers' pass of a dispatch step that diverts rebalancing vehicles
    /// ([`super::Config::divert_rebalancing`]): the waiting customers, in arrival order, offered
    /// the free vehicles and every rebalancing one, each at the nearer end of the edge it is on
    /// (on to the edge's end, or back to its start where a road leads back), where it turns
    /// off its route if a customer takes it. The rebalancing requests are offered the free
    /// vehicles after it.
    pub(super) fn dispatch_diverting(&mut self, t: u32) -> Result<(), Error> {
        let kind = &self.req.kind;
        let customers: Vec<u32> = (self.waiting.iter())
            .copied()
            .filter(|&r| kind[r as usize] == RequestKind::Customer)
            .collect();
        if customers.is_empty() {
            return Ok(());
        }
        let now_s = t as f64 * 60.0;
        self.divertible.clear();
        for v in 0..self.cfg.vehicles {
            if self.fleet.status[v] == VehicleStatus::Rebalancing {
                let f = &self.fleet;
                let (from, to, start_s) = (f.node[v], f.leg_target[v], f.leg_start_s[v]);
                // It turns off at the nearer end of the edge it is on (back to its start up to
                // halfway, where a road leads back), and the dispatcher sees it there.
                let here = self.net.locate(from, to, start_s, now_s);
                let back = match here.edge {
                    Some(e) if here.frac <= 0.5 => self.net.turn_back(e, here.frac, now_s),
                    _ => None,
                };
                let (node, at_s, driven_m) = match back {
                    Some((tail, at_s, back_m)) => (tail, at_s, here.driven_m + back_m),
                    None => here.ahead,
                };
                self.free.insert(VehicleId(v as u32), node.0);
                self.divertible.push((v as u32, node, at_s, driven_m));
            }
        }
        if self.divertible.is_empty() {
            return Ok(());
        }
        let res = self.dispatch(t, &customers);
        for i in 0..self.divertible.len() {
            let v = VehicleId(self.divertible[i].0);
            if self.free.is_free(v) {
                self.free.take(v);
            }
        }
        self.divertible.clear();
        self.prune_waiting();
        res
    }

    /// Where the rebalancing vehicle `v` offered to customers this step turns off its route:
    /// (node, when, metres driven by then).
    pub(super) fn divert_point(&self, v: usize) -> Option<(NodeId, f64, f64)> {
        let i = (self.divertible)
            .binary_search_by_key(&(v as u32), |d| d.0)
            .ok()?;
        let (_, node, at_s, driven_m) = self.divertible[i];
        Some((node, at_s, driven_m))
    }

    /// Ends the rebalancing request of vehicle `v`, which a customer takes at `node`.
    pub(super) fn divert(&mut self, v: usize, (node, at_s, driven_m): (NodeId, f64, f64)) {
        let r = self.fleet.request[v] as usize;
        self.counters.m_rebalancing += driven_m;
        self.counters.rebalancing_diverted += 1;
        self.req.status[r] = RequestStatus::Diverted;
        self.fleet.node[v] = node;
        self.record(Event::RebalanceDiverted {
            time_s: at_s,
            request: RequestId(r as u32),
            vehicle: VehicleId(v as u32),
        });
    }
}
