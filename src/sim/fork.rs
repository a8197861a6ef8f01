//! A copy of a run at a decision, on the requests so far and a future of the caller's: what
//! a rebalancer that looks ahead runs on (`rl-lookahead`, [`crate::eval::lookahead`]).

use super::{
    Config, Error, NONE, RequestKind, Requests, SimRng, Simulator, activation_minute,
    within_horizon,
};
use crate::demand::Trip;
use rand::SeedableRng;
use std::sync::Arc;

impl Simulator {
    /// A copy of this run at its pending decision, whose customers from now on are `future`
    /// instead of the day's (a forecast of them: the future it must not see), and whose random
    /// choices come from `seed`. The requests that have arrived, the fleet, its legs and the
    /// dispatcher are this run's. Used to look ahead: apply a candidate action to the copy and
    /// run it on. Trips of `future` at or before the current minute are left out; the rest
    /// arrive in time order, whatever their order in `future`.
    ///
    /// # Errors
    /// [`Error::NoActionPending`] unless an observation awaits its action.
    pub fn fork(&self, future: &[Trip], seed: u64) -> Result<Simulator, Error> {
        if !self.awaiting_action {
            return Err(Error::NoActionPending);
        }
        let arrived = self.next_trip;
        let mut req = Requests::default();
        for r in 0..arrived {
            req.push_copy(&self.req, r);
        }
        let mut coming: Vec<&Trip> = (future.iter())
            .filter(|t| {
                activation_minute(t.time_s) > self.minute
                    && within_horizon(t.time_s, self.cfg.horizon_min)
            })
            .collect();
        // Arrivals are taken in time order (a stable sort: equal times keep their order).
        coming.sort_by(|a, b| a.time_s.total_cmp(&b.time_s));
        for t in coming {
            req.push(
                RequestKind::Customer,
                t.time_s,
                t.origin,
                t.destination,
                t.passengers,
            );
        }
        let trips = req.kind.len();
        // Rebalancing requests follow the customers: their indices move by the difference.
        for r in self.trips..self.req.kind.len() {
            req.push_copy(&self.req, r);
        }
        let moved = |r: u32| -> u32 {
            if r == NONE || (r as usize) < self.trips {
                r
            } else {
                (r as usize - self.trips + trips) as u32
            }
        };
        let mut fleet = self.fleet.clone();
        for r in &mut fleet.request {
            *r = moved(*r);
        }
        Ok(Simulator {
            cfg: Config {
                record_trace: false,
                ..self.cfg.clone()
            },
            net: Arc::clone(&self.net),
            drive_ahead: self.drive_ahead,
            ahead: self.ahead.clone(),
            dropoff: self.dropoff.clone(),
            grid: self.grid,
            snapper: self.snapper.clone(),
            node_cell: self.node_cell.clone(),
            cell_minutes: self.cell_minutes,
            rng: SimRng::seed_from_u64(seed),
            dispatcher: self.dispatcher.boxed_clone(),
            minute: self.minute,
            awaiting_action: true,
            finished: false,
            fleet,
            free: self.free.clone(),
            n_free: self.n_free,
            legs: self.legs.clone(),
            req,
            trips,
            next_trip: arrived,
            waiting: self.waiting.iter().map(|&r| moved(r)).collect(),
            interval_requests: self.interval_requests.clone(),
            interval_cost: self.interval_cost,
            interval_pickup_closed: self.interval_pickup_closed,
            interval_start_s: self.interval_start_s,
            empty_m_at_last_observation: self.empty_m_at_last_observation,
            counters: self.counters.clone(),
            trace: None,
            trace_hash: self.trace_hash,
            pending: Vec::new(),
            assignments: Vec::new(),
            divertible: Vec::new(),
        })
    }

    /// Passenger-minutes from request to pick-up of the day so far: the requests picked up or
    /// failed, and those still open (waiting, or a vehicle on its way) up to now. O(waiting +
    /// fleet).
    pub fn pickup_cost_so_far(&self) -> f64 {
        // Request times are never negative: from 0, each open request counts from its own.
        self.counters.pickup_cost + self.open_pickup_cost(0.0, f64::from(self.minute) * 60.0)
    }
}

impl Requests {
    /// Appends request `r` of `from` as it stands (its status, vehicle and waits).
    fn push_copy(&mut self, from: &Requests, r: usize) {
        let at = self.push(
            from.kind[r],
            from.time_s[r],
            from.origin[r],
            from.destination[r],
            from.passengers[r],
        ) as usize;
        self.status[at] = from.status[r];
        self.vehicle[at] = from.vehicle[r];
        self.wait_min[at] = from.wait_min[r];
        self.pickup_s[at] = from.pickup_s[r];
    }
}
