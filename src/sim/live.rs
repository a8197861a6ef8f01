//! A run resumed from what an operator's snapshot says: each vehicle where it is, the busy ones
//! with where and when they become free, and the riders waiting for assignment. What the
//! service's `rl-lookahead` runs its copies of the day on ([`crate::eval::lookahead`]), and
//! what a run says of itself as such a snapshot would ([`Simulator::live_state`]).

use super::{
    Config, Error, NONE, RequestKind, RequestStatus, Simulator, VehicleStatus, within_horizon,
};
use crate::demand::Trip;
use crate::dispatch::{Dispatcher, VehicleId};
use crate::grid::Grid;
use crate::network::{NodeId, RoadNetwork};
use std::cmp::Reverse;
use std::sync::Arc;

/// A busy vehicle's end of service: where it becomes free (its last drop-off, or its
/// rebalancing target) and when.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Busy {
    pub free_at: NodeId,
    /// Seconds from midnight (the operator's estimate); `None`: the network's drive from the
    /// vehicle's node to `free_at`, starting now.
    pub free_s: Option<f64>,
}

/// One vehicle of a snapshot, on the network.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LiveVehicle {
    /// Where it stands (free), or where its drive to [`Busy::free_at`] starts (busy).
    pub node: NodeId,
    /// `None`: free.
    pub busy: Option<Busy>,
}

/// A fleet and its riders at a rebalancing decision, as a snapshot says them.
#[derive(Clone, Debug, PartialEq)]
pub struct LiveState {
    /// Minutes from midnight: the decision's.
    pub minute: u32,
    pub vehicles: Vec<LiveVehicle>,
    /// Riders waiting for assignment, at their request times (at or before `minute`).
    pub waiting: Vec<Trip>,
}

impl Simulator {
    /// A run at `live.minute` with its decision pending, from `live`: the free vehicles stand
    /// where they are; each busy one drives from its node to where it becomes free, arriving
    /// when it says (its riders' trips are not the run's: its driving counts as occupied); the
    /// waiting riders wait on from their request times. No customer comes after them: a run to
    /// [`fork`](Self::fork) on a forecast. `cfg.vehicles` is the snapshot's.
    ///
    /// # Errors
    /// [`Error::Config`] for a configuration [`new`](Self::new) refuses, a minute at or past
    /// the horizon or a rider requested after it; [`Error::UnknownNode`] for a node the
    /// network lacks.
    pub fn resume(
        net: Arc<RoadNetwork>,
        grid: Grid,
        cfg: Config,
        dispatcher: Box<dyn Dispatcher>,
        live: &LiveState,
    ) -> Result<Simulator, Error> {
        let now_s = f64::from(live.minute) * 60.0;
        if live.minute >= cfg.horizon_min {
            return Err(Error::Config(format!(
                "a run resumed at minute {} of a {}-minute horizon",
                live.minute, cfg.horizon_min
            )));
        }
        let out_of_time = |t: &&Trip| !t.time_s.is_finite() || t.time_s < 0.0 || t.time_s > now_s;
        if let Some(r) = live.waiting.iter().find(out_of_time) {
            return Err(Error::Config(format!(
                "a rider requested at {:.0} s waits in a snapshot of {now_s:.0} s",
                r.time_s
            )));
        }
        let nodes = net.node_count();
        let mut named = (live.vehicles.iter())
            .flat_map(|v| [Some(v.node), v.busy.map(|b| b.free_at)])
            .flatten()
            .chain(live.waiting.iter().flat_map(|t| [t.origin, t.destination]));
        if let Some(bad) = named.find(|n| n.idx() >= nodes) {
            return Err(Error::UnknownNode { node: bad.0, nodes });
        }
        // Customers first (their indices are `0..trips`): one per busy vehicle, already on
        // board, then the waiting riders in request order.
        let mut waiting = live.waiting.clone();
        waiting.sort_by(|a, b| a.time_s.total_cmp(&b.time_s));
        let busy: Vec<(usize, Busy)> = (live.vehicles.iter().enumerate())
            .filter_map(|(v, lv)| lv.busy.map(|b| (v, b)))
            .collect();
        let mut trips: Vec<Trip> = (busy.iter())
            .map(|&(v, b)| Trip {
                time_s: now_s,
                origin: live.vehicles[v].node,
                destination: b.free_at,
                passengers: 1,
            })
            .collect();
        trips.extend(waiting.iter().copied());
        let cfg = Config {
            vehicles: live.vehicles.len(),
            record_trace: false,
            ..cfg
        };
        let max_wait = cfg.max_wait_min;
        let mut sim = Self::build(net, grid, &trips, cfg, dispatcher)?;
        // Every trip is within the horizon (the minute is before it): all are requests.
        debug_assert!(
            trips
                .iter()
                .all(|t| within_horizon(t.time_s, sim.cfg.horizon_min))
        );
        let starts: Vec<NodeId> = live.vehicles.iter().map(|v| v.node).collect();
        sim.place_fleet(&starts)?;
        sim.minute = live.minute;
        for (r, &(v, b)) in busy.iter().enumerate() {
            sim.free.take(VehicleId(v as u32));
            sim.n_free -= 1;
            let drive = sim.net.drive(starts[v], b.free_at, now_s);
            let end_s = b.free_s.unwrap_or(drive.end_s).max(now_s);
            let f = &mut sim.fleet;
            f.status[v] = VehicleStatus::Occupied;
            f.request[v] = r as u32;
            f.leg_target[v] = b.free_at;
            f.leg_start_s[v] = now_s;
            f.leg_end_s[v] = end_s;
            f.leg_m[v] = drive.length_m;
            f.leg_gen[v] = f.leg_gen[v].wrapping_add(1);
            sim.legs
                .push(Reverse((end_s.to_bits(), v as u32, f.leg_gen[v])));
            sim.req.status[r] = RequestStatus::Occupying;
            sim.req.vehicle[r] = v as u32;
            sim.req.pickup_s[r] = now_s;
        }
        for r in busy.len()..sim.trips {
            sim.req.status[r] = RequestStatus::Waiting;
            // Whole minutes waited; one at the limit would have failed before the snapshot.
            let waited = ((now_s - sim.req.time_s[r]) / 60.0).floor() as u32;
            sim.req.wait_min[r] = waited.min(max_wait - 1);
            sim.waiting.push(r as u32);
            sim.interval_requests
                .add(sim.node_cell[sim.req.origin[r].idx()], 1);
        }
        sim.next_trip = sim.trips;
        sim.interval_start_s = now_s;
        sim.awaiting_action = true;
        Ok(sim)
    }

    /// Where and when busy vehicle `v` becomes free, as a perfect estimate would say: at its
    /// last drop-off (a vehicle on its way to a rider: that rider's destination, after the
    /// pick-up) or its rebalancing target. `None` for a free vehicle.
    pub fn busy_until(&self, v: VehicleId) -> Option<Busy> {
        let now_s = f64::from(self.minute) * 60.0;
        let (f, v) = (&self.fleet, v.idx());
        if f.status[v] == VehicleStatus::Free {
            return None;
        }
        let r = f.request[v];
        let to_rider = f.status[v] == VehicleStatus::ToPickup
            && r != NONE
            && self.req.kind[r as usize] == RequestKind::Customer;
        Some(if to_rider {
            let (o, d) = (
                self.req.origin[r as usize],
                self.req.destination[r as usize],
            );
            Busy {
                free_at: d,
                free_s: Some(self.net.drive(o, d, f.leg_end_s[v].max(now_s)).end_s),
            }
        } else {
            Busy {
                free_at: f.leg_target[v],
                free_s: Some(f.leg_end_s[v].max(now_s)),
            }
        })
    }

    /// This run at its current minute as a snapshot would say it, with a perfect estimate of
    /// when each busy vehicle becomes free ([`busy_until`](Self::busy_until)): the free
    /// vehicles where they stand, each busy one from the node it reaches next, and the
    /// customers waiting for assignment.
    pub fn live_state(&self) -> LiveState {
        let vehicles = (0..self.cfg.vehicles)
            .map(|v| {
                let id = VehicleId(v as u32);
                match self.busy_until(id) {
                    None => LiveVehicle {
                        node: self.fleet.node[v],
                        busy: None,
                    },
                    Some(busy) => LiveVehicle {
                        node: self.vehicle_location(id).ahead.0,
                        busy: Some(busy),
                    },
                }
            })
            .collect();
        let waiting = self
            .waiting_requests()
            .map(|w| Trip {
                time_s: w.time_s,
                origin: w.origin,
                destination: w.destination,
                passengers: w.passengers,
            })
            .collect();
        LiveState {
            minute: self.minute,
            vehicles,
            waiting,
        }
    }

    /// This run resumed from its [`live_state`](Self::live_state), as the service resumes an
    /// operator's snapshot: the copy `rl-lookahead` looks ahead from.
    ///
    /// # Errors
    /// [`Error::NoActionPending`] unless an observation awaits its action.
    pub fn resumed(&self) -> Result<Simulator, Error> {
        if !self.awaiting_action {
            return Err(Error::NoActionPending);
        }
        Self::resume(
            Arc::clone(&self.net),
            self.grid,
            self.cfg.clone(),
            self.dispatcher.boxed_clone(),
            &self.live_state(),
        )
    }
}
