//! The simulator: the paper's Algorithm 1 on a road network.
//!
//! Time advances in 1-minute steps (`t = 0, 1, .., horizon`). Each step:
//! 1. vehicles whose current leg ended by `60 t` seconds arrive (pick up, deliver, or end a
//!    rebalancing trip and become free);
//! 2. trip requests whose request time falls in the step become *waiting*;
//! 3. every `dispatch_interval` the dispatcher assigns free vehicles to waiting requests in
//!    arrival order (with [`Config::divert_rebalancing`], customers also vehicles on their way
//!    to rebalancing requests);
//! 4. every `rebalance_interval` unserved rebalancing requests expire, the rebalancer observes
//!    `(V_t, R_t, t)` and answers with rebalancing requests (0 passengers, origin = destination),
//!    which the same dispatcher serves;
//! 5. requests still waiting accumulate one minute of wait; at `max_wait` they fail.
//!
//! Vehicles drive shortest travel-time paths edge by edge (see [`crate::network`]), in
//! continuous time inside the minute steps. A leg's arrival is computed when it starts, so the
//! loop handles one event per leg, not per edge; a vehicle's position at any time is recovered by
//! replaying the leg ([`Simulator::vehicle_location`]).
//!
//! After the horizon no new requests or rebalancing arrive, and the simulation drains until
//! every request is delivered or failed.
//!
//! State is plain arrays indexed by [`VehicleId`] and [`RequestId`]; all randomness (initial
//! positions, `G^-1`, random rebalancers) comes from one seeded RNG.

use crate::demand::Scenario;
use crate::dispatch::{
    Assignment, Dispatcher, FreeVehicles, GreedyNearest, PendingRequest, RequestId, VehicleId,
};
use crate::grid::{CellId, CountGrid, Grid, Snapper};
use crate::metrics::{Objective, RunReport};
use crate::network::{Drive, Location, NodeId, RoadNetwork};
use crate::rebalance::{Observation, RebalanceAction, Rebalancer};
use rand::seq::SliceRandom;
use rand::{RngExt, SeedableRng};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::cmp::Reverse;
use std::collections::BinaryHeap;
use std::sync::Arc;

use crate::rng::SimRng;

mod divert;
mod event;
mod fork;
mod live;
pub use event::{Event, RequestKind, RequestStatus, VehicleStatus, WaitingRequest};
pub use live::{Busy, LiveState, LiveVehicle};

/// Parameters of a run; the defaults are the paper's.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Config {
    pub vehicles: usize,
    /// Seats per vehicle (`n_cap`).
    pub capacity: u8,
    /// Minutes simulated from midnight (`N_s`); requests after it are left out of the run.
    pub horizon_min: u32,
    /// Minutes between dispatches (`Δt_d`).
    pub dispatch_interval_min: u32,
    /// Minutes between rebalancing decisions (`Δt_r`), a multiple of the dispatch interval.
    pub rebalance_interval_min: u32,
    /// A request still waiting for assignment after this many minutes fails (`t_wait` max).
    pub max_wait_min: u32,
    pub seed: u64,
    /// Offer waiting customers to the dispatcher before waiting rebalancing requests (each
    /// group in arrival order). With `false`, one queue in arrival order: a rebalancing request
    /// left over from the last rebalance step is served before a customer who came after it.
    pub customers_first: bool,
    /// Let the dispatcher send a vehicle on its way to a rebalancing request to a customer
    /// instead, as HIVE's and SUMO's dispatchers do (a repositioning vehicle is theirs to
    /// dispatch): each dispatch step offers the waiting customers the free vehicles and the
    /// rebalancing ones (each at the nearer end of the edge it is on: on to its end, or back to
    /// its start where a road leads back), then offers the rebalancing requests the free
    /// vehicles. A rebalancing vehicle a customer takes turns off its route there, and the
    /// rebalancing request it was serving ends `Diverted`. With `false` (the paper's) a
    /// rebalancing vehicle is out of service until it arrives. Needs `customers_first`.
    #[serde(default)]
    pub divert_rebalancing: bool,
    /// Keep every event in memory (tests, debugging); the trace hash is kept either way.
    pub record_trace: bool,
}

impl Default for Config {
    fn default() -> Self {
        Self {
            vehicles: 100,
            capacity: 4,
            horizon_min: 1440,
            dispatch_interval_min: 1,
            rebalance_interval_min: 60,
            max_wait_min: 30,
            seed: 0,
            customers_first: true,
            divert_rebalancing: false,
            record_trace: false,
        }
    }
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum Error {
    #[error("invalid configuration: {0}")]
    Config(String),
    #[error("a rebalancing action is pending: call apply() before advance()")]
    ActionPending,
    #[error("no rebalancing action is pending: call advance() first")]
    NoActionPending,
    #[error("rebalancing action names node {node}, the network has {nodes} nodes")]
    UnknownNode { node: u32, nodes: usize },
    #[error(transparent)]
    Grid(#[from] crate::grid::Error),
    #[error("dispatcher {dispatcher} broke its contract: {what}")]
    Dispatcher {
        dispatcher: &'static str,
        what: String,
    },
}

const NONE: u32 = u32::MAX;

/// Vehicle state, one array per field (see STYLE.md: rapier-style SoA).
#[derive(Clone, Debug, Default)]
struct Fleet {
    /// Node the vehicle stands at, or the node its current leg started from.
    node: Vec<NodeId>,
    status: Vec<VehicleStatus>,
    request: Vec<u32>,
    leg_target: Vec<NodeId>,
    leg_start_s: Vec<f64>,
    leg_end_s: Vec<f64>,
    leg_m: Vec<f64>,
    /// Legs started: a leg end in the heap from an earlier leg (one a diversion cut short) is
    /// stale.
    leg_gen: Vec<u32>,
}

/// Request state; customers are `0..trips`, rebalancing requests are appended after them.
#[derive(Clone, Debug, Default)]
struct Requests {
    kind: Vec<RequestKind>,
    time_s: Vec<f64>,
    origin: Vec<NodeId>,
    destination: Vec<NodeId>,
    passengers: Vec<u8>,
    status: Vec<RequestStatus>,
    vehicle: Vec<u32>,
    wait_min: Vec<u32>,
    pickup_s: Vec<f64>,
}

impl Requests {
    fn push(&mut self, kind: RequestKind, time_s: f64, o: NodeId, d: NodeId, pass: u8) -> u32 {
        self.kind.push(kind);
        self.time_s.push(time_s);
        self.origin.push(o);
        self.destination.push(d);
        self.passengers.push(pass);
        self.status.push(RequestStatus::Pending);
        self.vehicle.push(NONE);
        self.wait_min.push(0);
        self.pickup_s.push(f64::NAN);
        self.kind.len() as u32 - 1
    }
}

/// Totals the report is built from.
#[derive(Clone, Debug, Default)]
struct Counters {
    m_occupied: f64,
    m_to_pickup: f64,
    m_rebalancing: f64,
    rebalancing_issued: u64,
    rebalancing_served: u64,
    rebalancing_expired: u64,
    rebalancing_diverted: u64,
    /// Passenger-minutes waiting for assignment (the paper's objective).
    wait_cost: f64,
    /// Passenger-minutes from request to pick-up (or failure) of the closed requests.
    pickup_cost: f64,
}

/// One simulated day. Drive it with [`run`](Self::run), or step by rebalance interval with
/// [`advance`](Self::advance) / [`apply`](Self::apply) (what the RL environment does).
pub struct Simulator {
    cfg: Config,
    net: Arc<RoadNetwork>,
    /// The network searches each drive's route (it keeps no columns): a dispatch's pick-ups
    /// are driven together, in parallel, just before their legs start, each with the drop-off
    /// that follows it (from the pick-up, when the pick-up drive ends).
    drive_ahead: bool,
    /// Those pick-up drives: (vehicle, target, start time bits, drive), by vehicle.
    ahead: Vec<(u32, NodeId, u64, Drive)>,
    /// Per vehicle, the drop-off driven with its pick-up: (from, target, start time bits,
    /// drive), taken when the pick-up ends.
    dropoff: Vec<Option<(NodeId, NodeId, u64, Drive)>>,
    grid: Grid,
    snapper: Snapper,
    node_cell: Vec<CellId>,
    /// Minutes to drive a cell at each hour's speeds (the observation's `cell_minutes`).
    cell_minutes: [f32; 24],
    rng: SimRng,
    dispatcher: Box<dyn Dispatcher>,

    minute: u32,
    awaiting_action: bool,
    finished: bool,

    fleet: Fleet,
    free: FreeVehicles,
    n_free: usize,
    /// Leg ends: (end time bits, vehicle, its leg count then). f64 bits of non-negative times
    /// order like the times.
    legs: BinaryHeap<Reverse<(u64, u32, u32)>>,

    req: Requests,
    trips: usize,
    next_trip: usize,
    /// Waiting requests in arrival order.
    waiting: Vec<u32>,
    /// R_t being accumulated: distinct customer requests waiting at some step of the interval.
    interval_requests: CountGrid,
    /// Assignment wait (passenger-min) accrued since the last observation.
    interval_cost: f64,
    /// Pick-up wait (passenger-min) of requests closed since the last observation, from the
    /// later of their request time and `interval_start_s`.
    interval_pickup_closed: f64,
    /// When the current interval began (the last observation), seconds.
    interval_start_s: f64,
    /// Empty metres driven up to the last observation (legs count when they end).
    empty_m_at_last_observation: f64,

    counters: Counters,
    trace: Option<Vec<Event>>,
    trace_hash: u64,

    // Scratch buffers, cleared before each use.
    pending: Vec<PendingRequest>,
    assignments: Vec<Assignment>,
    /// Rebalancing vehicles offered to customers this dispatch step, by vehicle: (vehicle,
    /// where it turns off, when, metres driven by then).
    divertible: Vec<(u32, NodeId, f64, f64)>,
}

impl Simulator {
    /// A run of `scenario` with the paper's greedy dispatcher.
    ///
    /// # Errors
    /// [`Error::Config`] for zero vehicles or capacity, zero intervals, or a rebalance interval
    /// that is not a multiple of the dispatch interval.
    pub fn new(scenario: &Scenario, cfg: Config) -> Result<Self, Error> {
        Self::with_dispatcher(scenario, cfg, Box::new(GreedyNearest))
    }

    /// A run with any dispatcher.
    ///
    /// # Errors
    /// As [`new`](Self::new).
    pub fn with_dispatcher(
        scenario: &Scenario,
        cfg: Config,
        dispatcher: Box<dyn Dispatcher>,
    ) -> Result<Self, Error> {
        Self::build(
            Arc::clone(&scenario.network),
            scenario.grid,
            scenario.trips(),
            cfg,
            dispatcher,
        )
    }

    /// A run of `trips` on `net` and `grid`, its configuration checked.
    fn build(
        net: Arc<RoadNetwork>,
        grid: Grid,
        trips: &[crate::demand::Trip],
        cfg: Config,
        dispatcher: Box<dyn Dispatcher>,
    ) -> Result<Self, Error> {
        if cfg.vehicles == 0 || cfg.vehicles > u32::MAX as usize / 2 {
            return Err(Error::Config(format!(
                "vehicles must be >= 1, got {}",
                cfg.vehicles
            )));
        }
        if cfg.capacity == 0 {
            return Err(Error::Config("capacity must be >= 1".into()));
        }
        if cfg.dispatch_interval_min == 0 || cfg.rebalance_interval_min == 0 {
            return Err(Error::Config(
                "dispatch and rebalance intervals must be >= 1 minute".into(),
            ));
        }
        if !cfg
            .rebalance_interval_min
            .is_multiple_of(cfg.dispatch_interval_min)
        {
            return Err(Error::Config(format!(
                "rebalance interval ({} min) must be a multiple of the dispatch interval ({} min)",
                cfg.rebalance_interval_min, cfg.dispatch_interval_min
            )));
        }
        if cfg.max_wait_min == 0 {
            return Err(Error::Config("max_wait must be >= 1 minute".into()));
        }
        if cfg.divert_rebalancing && !cfg.customers_first {
            return Err(Error::Config(
                "diverting rebalancing vehicles offers the customers first: it cannot keep one \
                 queue in arrival order"
                    .into(),
            ));
        }
        // Every trip drives to its origin (the pick-up) and its destination: their routes in
        // parallel now, the rest (rebalancing points) when first driven to. A network that
        // searches each drive drives a dispatch's pick-ups, each with the drop-off after it
        // ([`Self::dispatch`]), in parallel just before them instead.
        let drive_ahead = !net.keeps_every_column();
        if !drive_ahead {
            net.precompute_columns(trips.iter().flat_map(|t| [t.origin, t.destination]));
        }
        let snapper = Snapper::new(grid, &net);
        let cell_minutes = crate::rebalance::cell_minutes_by_hour(&grid, &net);
        let node_cell = net
            .points()
            .iter()
            .map(|&p| grid.cell_of_clamped(p))
            .collect();
        let mut rng = SimRng::seed_from_u64(cfg.seed);

        let n = cfg.vehicles;
        let mut fleet = Fleet {
            node: Vec::with_capacity(n),
            status: vec![VehicleStatus::Free; n],
            request: vec![NONE; n],
            leg_target: Vec::with_capacity(n),
            leg_start_s: vec![0.0; n],
            leg_end_s: vec![0.0; n],
            leg_m: vec![0.0; n],
            leg_gen: vec![0; n],
        };
        let mut free = FreeVehicles::new(net.points().to_vec(), vec![cfg.capacity; n]);
        for v in 0..n {
            let node = NodeId(rng.random_range(0..net.node_count() as u32));
            fleet.node.push(node);
            fleet.leg_target.push(node);
            free.insert(VehicleId(v as u32), node.0);
        }

        let mut req = Requests::default();
        for t in trips
            .iter()
            .filter(|t| within_horizon(t.time_s, cfg.horizon_min))
        {
            req.push(
                RequestKind::Customer,
                t.time_s,
                t.origin,
                t.destination,
                t.passengers,
            );
        }
        let trips = req.kind.len();
        let vehicles = cfg.vehicles;
        Ok(Self {
            trace: cfg.record_trace.then(Vec::new),
            interval_requests: grid.zeros(),
            cfg,
            net,
            drive_ahead,
            ahead: Vec::new(),
            dropoff: vec![None; vehicles],
            cell_minutes,
            grid,
            snapper,
            node_cell,
            rng,
            dispatcher,
            minute: 0,
            awaiting_action: false,
            finished: false,
            fleet,
            free,
            n_free: n,
            legs: BinaryHeap::new(),
            req,
            trips,
            next_trip: 0,
            waiting: Vec::new(),
            interval_cost: 0.0,
            interval_pickup_closed: 0.0,
            interval_start_s: 0.0,
            empty_m_at_last_observation: 0.0,
            counters: Counters::default(),
            trace_hash: 0xcbf2_9ce4_8422_2325,
            pending: Vec::new(),
            assignments: Vec::new(),
            divertible: Vec::new(),
        })
    }

    /// Puts the fleet at the given nodes instead of the seeded random ones (known-answer tests,
    /// or starting from an operator's snapshot). Only before the first [`advance`](Self::advance).
    ///
    /// # Errors
    /// [`Error::Config`] once the run has started or for the wrong number of nodes;
    /// [`Error::UnknownNode`] for a node the network lacks.
    pub fn place_fleet(&mut self, nodes: &[NodeId]) -> Result<(), Error> {
        if self.minute != 0 || self.awaiting_action || self.finished {
            return Err(Error::Config(
                "the fleet can only be placed before the run starts".into(),
            ));
        }
        if nodes.len() != self.cfg.vehicles {
            return Err(Error::Config(format!(
                "{} positions for {} vehicles",
                nodes.len(),
                self.cfg.vehicles
            )));
        }
        if let Some(bad) = nodes.iter().find(|n| n.idx() >= self.net.node_count()) {
            return Err(Error::UnknownNode {
                node: bad.0,
                nodes: self.net.node_count(),
            });
        }
        for (v, &node) in nodes.iter().enumerate() {
            self.free.take(VehicleId(v as u32));
            self.free.insert(VehicleId(v as u32), node.0);
            self.fleet.node[v] = node;
            self.fleet.leg_target[v] = node;
        }
        Ok(())
    }

    /// The random choices of the run (the rebalancer's, in [`run`](Self::run)).
    pub fn rng_mut(&mut self) -> &mut SimRng {
        &mut self.rng
    }

    pub fn config(&self) -> &Config {
        &self.cfg
    }

    pub fn grid(&self) -> &Grid {
        &self.grid
    }

    pub fn network(&self) -> &Arc<RoadNetwork> {
        &self.net
    }

    /// The current step (minutes from midnight).
    pub fn minute(&self) -> u32 {
        self.minute
    }

    pub fn is_finished(&self) -> bool {
        self.finished
    }

    /// Runs the whole day with `rebalancer` and reports the KPIs.
    ///
    /// # Errors
    /// A rebalancer action naming unknown nodes or of the wrong shape, or a dispatcher that
    /// breaks its contract.
    pub fn run(&mut self, rebalancer: &mut dyn Rebalancer) -> Result<RunReport, Error> {
        while let Some(obs) = self.advance()? {
            let action = rebalancer.decide(&obs, &mut self.rng);
            self.apply(action)?;
        }
        Ok(self.report())
    }

    /// Runs until the next rebalance step and returns its observation, or `None` when the day
    /// (and the drain after it) is over. Call [`apply`](Self::apply) before advancing again.
    ///
    /// # Errors
    /// [`Error::ActionPending`] when the last observation has not been answered.
    pub fn advance(&mut self) -> Result<Option<Observation>, Error> {
        self.advance_observed(&mut |_| {})
    }

    /// [`advance`](Self::advance), calling `on_arrivals` every minute after that minute's
    /// requests arrived and before the dispatcher runs: the moment every request is seen
    /// waiting at least once (the service's shadow mode builds its snapshots there).
    ///
    /// # Errors
    /// As [`advance`](Self::advance).
    pub fn advance_observed(
        &mut self,
        on_arrivals: &mut dyn FnMut(&Simulator),
    ) -> Result<Option<Observation>, Error> {
        if self.awaiting_action {
            return Err(Error::ActionPending);
        }
        while self.minute < self.cfg.horizon_min {
            let t = self.minute;
            self.begin_minute(t);
            on_arrivals(self);
            if t.is_multiple_of(self.cfg.dispatch_interval_min) {
                self.dispatch_waiting(t)?;
            }
            if t.is_multiple_of(self.cfg.rebalance_interval_min) {
                self.expire_rebalancing(t);
                self.awaiting_action = true;
                return Ok(Some(self.observe(t)));
            }
            self.end_minute(t);
            self.minute += 1;
        }
        if !self.finished {
            self.expire_rebalancing(self.minute);
            self.drain()?;
            self.finished = true;
        }
        Ok(None)
    }

    /// Applies the answer to the pending observation: creates the rebalancing requests and
    /// dispatches them, then finishes the step. Returns how many requests were created.
    ///
    /// # Errors
    /// [`Error::NoActionPending`] without a pending observation; [`Error::UnknownNode`] or
    /// [`Error::Grid`] for an action that does not fit the network or grid.
    pub fn apply(&mut self, action: RebalanceAction) -> Result<usize, Error> {
        if !self.awaiting_action {
            return Err(Error::NoActionPending);
        }
        let t = self.minute;
        let nodes: Vec<NodeId> = match action {
            RebalanceAction::None => Vec::new(),
            RebalanceAction::Nodes(nodes) => {
                if let Some(bad) = nodes.iter().find(|n| n.idx() >= self.net.node_count()) {
                    return Err(Error::UnknownNode {
                        node: bad.0,
                        nodes: self.net.node_count(),
                    });
                }
                nodes
            }
            RebalanceAction::Cells(counts) => {
                let mut points = self.grid.disaggregate(&counts, &mut self.rng)?;
                // G^-1 emits cells in order; shuffle so the greedy dispatcher favours none.
                points.shuffle(&mut self.rng);
                points
                    .into_iter()
                    .map(|(c, p)| self.snapper.snap(c, p))
                    .collect()
            }
        };
        let first = self.req.kind.len();
        for &node in &nodes {
            let r = self
                .req
                .push(RequestKind::Rebalancing, t as f64 * 60.0, node, node, 0);
            self.req.status[r as usize] = RequestStatus::Waiting;
            self.waiting.push(r);
            self.record(Event::RebalanceCreated {
                minute: t,
                request: RequestId(r),
                node,
            });
        }
        self.counters.rebalancing_issued += nodes.len() as u64;
        let fresh: Vec<u32> = (first as u32..self.req.kind.len() as u32).collect();
        self.dispatch(t, &fresh)?;
        self.prune_waiting();
        self.awaiting_action = false;
        self.end_minute(t);
        self.minute += 1;
        Ok(nodes.len())
    }

    fn begin_minute(&mut self, t: u32) {
        self.process_legs(t as f64 * 60.0);
        while self.next_trip < self.trips && activation_minute(self.req.time_s[self.next_trip]) <= t
        {
            let r = self.next_trip;
            self.req.status[r] = RequestStatus::Waiting;
            self.waiting.push(r as u32);
            self.interval_requests
                .add(self.node_cell[self.req.origin[r].idx()], 1);
            self.record(Event::Requested {
                minute: t,
                request: RequestId(r as u32),
            });
            self.next_trip += 1;
        }
    }

    /// Drops requests that are no longer waiting from the queue, keeping arrival order.
    fn prune_waiting(&mut self) {
        let status = &self.req.status;
        self.waiting
            .retain(|&r| status[r as usize] == RequestStatus::Waiting);
    }

    fn end_minute(&mut self, t: u32) {
        let mut any_failed = false;
        for i in 0..self.waiting.len() {
            let r = self.waiting[i] as usize;
            if self.req.kind[r] != RequestKind::Customer {
                continue;
            }
            self.req.wait_min[r] += 1;
            self.interval_cost += self.req.passengers[r] as f64;
            self.counters.wait_cost += self.req.passengers[r] as f64;
            if self.req.wait_min[r] >= self.cfg.max_wait_min {
                self.req.status[r] = RequestStatus::Failed;
                any_failed = true;
                // It waited until the end of this step.
                let fail_s = failure_s(self.req.time_s[r], self.req.wait_min[r]);
                self.close_pickup_wait(r, fail_s);
            }
        }
        if any_failed {
            let status = &self.req.status;
            let mut failed = Vec::new();
            self.waiting.retain(|&r| {
                let keep = status[r as usize] == RequestStatus::Waiting;
                if !keep {
                    failed.push(r);
                }
                keep
            });
            for r in failed {
                self.record(Event::Failed {
                    minute: t,
                    request: RequestId(r),
                });
            }
        }
    }

    fn expire_rebalancing(&mut self, t: u32) {
        let mut expired = Vec::new();
        for &r in &self.waiting {
            if self.req.kind[r as usize] == RequestKind::Rebalancing {
                self.req.status[r as usize] = RequestStatus::Expired;
                expired.push(r);
            }
        }
        if expired.is_empty() {
            return;
        }
        self.prune_waiting();
        self.counters.rebalancing_expired += expired.len() as u64;
        for r in expired {
            self.record(Event::RebalanceExpired {
                minute: t,
                request: RequestId(r),
            });
        }
    }

    /// `(V_t, R_t, t)`; starts the next interval's R with the requests still waiting.
    fn observe(&mut self, t: u32) -> Observation {
        let mut free_vehicles = self.grid.zeros();
        for v in 0..self.cfg.vehicles {
            if self.fleet.status[v] == VehicleStatus::Free {
                free_vehicles.add(self.node_cell[self.fleet.node[v].idx()], 1);
            }
        }
        let waiting_requests = std::mem::replace(&mut self.interval_requests, self.grid.zeros());
        for &r in &self.waiting {
            if self.req.kind[r as usize] == RequestKind::Customer {
                self.interval_requests
                    .add(self.node_cell[self.req.origin[r as usize].idx()], 1);
            }
        }
        let interval_wait_cost = std::mem::take(&mut self.interval_cost);
        let interval_pickup_cost = self.take_interval_pickup_cost(t as f64 * 60.0);
        let empty_m = self.counters.m_to_pickup + self.counters.m_rebalancing;
        let interval_empty_km =
            (empty_m - std::mem::replace(&mut self.empty_m_at_last_observation, empty_m)) / 1000.0;
        Observation {
            minute: t,
            time_of_day: (t % 1440) as f32 / 1440.0,
            free_vehicles,
            waiting_requests,
            fleet_size: self.cfg.vehicles as u32,
            interval_wait_cost,
            interval_pickup_cost,
            interval_empty_km,
            forecast: None,
            cell_minutes: self.cell_minutes[((t / 60) % 24) as usize],
            diverting: self.cfg.divert_rebalancing,
            one_way: None,
        }
    }

    /// Adds a request's pick-up wait (request to `close_s`: its pick-up or its failure) to the
    /// day's total, and the part of it after the last observation to the interval's.
    fn close_pickup_wait(&mut self, r: usize, close_s: f64) {
        let pass = self.req.passengers[r] as f64;
        let from = self.req.time_s[r];
        self.counters.pickup_cost += pass * (close_s - from) / 60.0;
        self.interval_pickup_closed += pass * (close_s - from.max(self.interval_start_s)) / 60.0;
    }

    /// The pick-up wait accrued in `[interval_start_s, now_s]`: the requests closed in it, plus
    /// the requests still open (waiting, or a vehicle on its way) up to `now_s`. Starts the next
    /// interval at `now_s`. O(waiting + fleet).
    fn take_interval_pickup_cost(&mut self, now_s: f64) -> f64 {
        let cost = std::mem::take(&mut self.interval_pickup_closed)
            + self.open_pickup_cost(self.interval_start_s, now_s);
        self.interval_start_s = now_s;
        cost
    }

    /// The pick-up wait in `[from_s, now_s]` of the customers still open at `now_s`: waiting,
    /// or a vehicle on its way to them. O(waiting + fleet).
    fn open_pickup_cost(&self, from_s: f64, now_s: f64) -> f64 {
        let open = |r: usize| {
            self.req.passengers[r] as f64 * (now_s - self.req.time_s[r].max(from_s)) / 60.0
        };
        let mut cost = 0.0;
        for &r in &self.waiting {
            if self.req.kind[r as usize] == RequestKind::Customer {
                cost += open(r as usize);
            }
        }
        for v in 0..self.cfg.vehicles {
            if self.fleet.status[v] == VehicleStatus::ToPickup
                && self.req.kind[self.fleet.request[v] as usize] == RequestKind::Customer
            {
                cost += open(self.fleet.request[v] as usize);
            }
        }
        cost
    }

    /// Empty km (to pick-ups, rebalancing) counted into observations so far.
    pub fn empty_km_observed(&self) -> f64 {
        self.empty_m_at_last_observation / 1000.0
    }

    /// The wait cost (passenger-minutes) accrued since the last observation under
    /// `objective`. Once the run is finished, that is the drain's share of the day's total
    /// (every request is closed by then).
    pub fn interval_wait_cost(&self, objective: Objective) -> f64 {
        match objective {
            Objective::Assignment => self.interval_cost,
            Objective::Pickup => self.interval_pickup_closed,
        }
    }

    fn dispatch_waiting(&mut self, t: u32) -> Result<(), Error> {
        if self.cfg.divert_rebalancing {
            self.dispatch_diverting(t)?;
        }
        if self.waiting.is_empty() || self.n_free == 0 {
            return Ok(());
        }
        let mut ids = std::mem::take(&mut self.waiting);
        if self.cfg.customers_first {
            // Stable: arrival order within each kind.
            let kind = &self.req.kind;
            ids.sort_by_key(|&r| kind[r as usize] != RequestKind::Customer);
        }
        let res = self.dispatch(t, &ids);
        // `dispatch` only marks statuses; the queue keeps arrival order minus the served.
        self.waiting = ids;
        self.prune_waiting();
        res
    }

    /// Offers `ids` (waiting, in order) to the dispatcher and starts the assigned legs. Leaves
    /// the waiting queue to the caller.
    fn dispatch(&mut self, t: u32, ids: &[u32]) -> Result<(), Error> {
        if ids.is_empty() || self.free.is_empty() {
            return Ok(());
        }
        self.pending.clear();
        for &r in ids {
            let r = r as usize;
            self.pending.push(PendingRequest {
                id: RequestId(r as u32),
                origin: self.net.point(self.req.origin[r]),
                passengers: self.req.passengers[r],
            });
        }
        let offered = self.free.len();
        self.assignments.clear();
        self.dispatcher
            .dispatch(&self.pending, &mut self.free, &mut self.assignments);
        let assignments = std::mem::take(&mut self.assignments);
        let now_s = t as f64 * 60.0;
        if self.drive_ahead {
            // Checked below; a broken assignment is refused there, not driven.
            let (req, fleet) = (&self.req, &self.fleet);
            let legs = assignments.iter().filter_map(|a| {
                let (r, v) = (a.request.idx(), a.vehicle.idx());
                (r < req.origin.len() && v < fleet.node.len()).then(|| {
                    let dropoff =
                        (req.kind[r] == RequestKind::Customer).then(|| req.destination[r]);
                    let (from, start_s) = match self.divert_point(v) {
                        Some((node, at_s, _)) => (node, at_s),
                        None => (fleet.node[v], now_s),
                    };
                    (v as u32, from, req.origin[r], start_s, dropoff)
                })
            });
            self.drive_ahead_of(legs.collect());
        }
        for a in &assignments {
            let (r, v) = (a.request.idx(), a.vehicle.idx());
            let broken = |what: String| Error::Dispatcher {
                dispatcher: self.dispatcher.name(),
                what,
            };
            if r >= self.req.kind.len() || self.req.status[r] != RequestStatus::Waiting {
                return Err(broken(format!(
                    "assigned request {r}, which is not waiting"
                )));
            }
            // A rebalancing vehicle is offered to customers only, in a diverting step.
            let diverted = (v < self.cfg.vehicles
                && self.fleet.status[v] == VehicleStatus::Rebalancing
                && self.req.kind[r] == RequestKind::Customer)
                .then(|| self.divert_point(v))
                .flatten();
            if v >= self.cfg.vehicles
                || (self.fleet.status[v] != VehicleStatus::Free && diverted.is_none())
                || self.free.is_free(a.vehicle)
            {
                return Err(broken(format!(
                    "assigned vehicle {v}, which is not free or was not taken from the index"
                )));
            }
            let start_s = match diverted {
                Some(point) => {
                    self.divert(v, point);
                    point.1
                }
                None => {
                    self.n_free -= 1;
                    now_s
                }
            };
            self.req.status[r] = RequestStatus::Assigned;
            self.req.vehicle[r] = v as u32;
            self.fleet.request[v] = r as u32;
            self.fleet.status[v] = match self.req.kind[r] {
                RequestKind::Customer => VehicleStatus::ToPickup,
                RequestKind::Rebalancing => VehicleStatus::Rebalancing,
            };
            self.record(Event::Assigned {
                minute: t,
                request: a.request,
                vehicle: a.vehicle,
            });
            self.start_leg(v, self.req.origin[r], start_s);
        }
        if self.free.len() + assignments.len() != offered {
            return Err(Error::Dispatcher {
                dispatcher: self.dispatcher.name(),
                what: format!(
                    "took {} vehicles out of the index but assigned {}",
                    offered as i64 - self.free.len() as i64,
                    assignments.len()
                ),
            });
        }
        self.assignments = assignments;
        // Zero-length legs (vehicle already there) complete now.
        self.process_legs(now_s);
        Ok(())
    }

    /// Drives `legs` (vehicle, from, to, start, then to) in parallel into [`Self::ahead`], and
    /// each one's next leg, where it has one, into [`Self::dropoff`] (from `to`, when the
    /// first ends).
    fn drive_ahead_of(&mut self, legs: Vec<(u32, NodeId, NodeId, f64, Option<NodeId>)>) {
        let net = &self.net;
        let drive = |&(v, from, to, start_s, then): &(u32, NodeId, NodeId, f64, Option<NodeId>)| {
            let first = net.drive(from, to, start_s);
            let next = then.map(|then| {
                let end_s = first.end_s;
                (to, then, end_s.to_bits(), net.drive(to, then, end_s))
            });
            ((v, to, start_s.to_bits(), first), next)
        };
        let driven: Vec<_> = if legs.len() < 2 {
            legs.iter().map(drive).collect()
        } else {
            legs.par_iter().map(drive).collect()
        };
        self.ahead.clear();
        for (first, next) in driven {
            self.ahead.push(first);
            if let Some(next) = next {
                self.dropoff[first.0 as usize] = Some(next);
            }
        }
        self.ahead.sort_unstable_by_key(|a| a.0);
    }

    fn start_leg(&mut self, v: usize, target: NodeId, start_s: f64) {
        let ahead = self
            .ahead
            .binary_search_by_key(&(v as u32), |a| a.0)
            .ok()
            .map(|i| self.ahead[i])
            .filter(|&(_, to, start, _)| to == target && start == start_s.to_bits());
        let from = self.fleet.node[v];
        let leg = (from, target, start_s.to_bits());
        let dropoff = match self.dropoff[v] {
            Some((f, t, s, drive)) if (f, t, s) == leg => {
                self.dropoff[v] = None;
                Some(drive)
            }
            _ => None,
        };
        let drive = match (ahead, dropoff) {
            (Some((_, _, _, drive)), _) | (None, Some(drive)) => drive,
            (None, None) => self.net.drive(from, target, start_s),
        };
        self.fleet.leg_target[v] = target;
        self.fleet.leg_start_s[v] = start_s;
        self.fleet.leg_end_s[v] = drive.end_s;
        self.fleet.leg_m[v] = drive.length_m;
        self.fleet.leg_gen[v] = self.fleet.leg_gen[v].wrapping_add(1);
        let leg = self.fleet.leg_gen[v];
        self.legs
            .push(Reverse((drive.end_s.to_bits(), v as u32, leg)));
    }

    /// Handles every leg that ends at or before `now_s`, in time order (ties by vehicle id).
    fn process_legs(&mut self, now_s: f64) {
        while let Some(&Reverse((bits, v, leg))) = self.legs.peek() {
            let end_s = f64::from_bits(bits);
            if end_s > now_s {
                break;
            }
            self.legs.pop();
            // The end of a leg a diversion cut short.
            if leg != self.fleet.leg_gen[v as usize] {
                continue;
            }
            self.end_leg(v as usize, end_s);
        }
        self.ahead.clear();
    }

    fn end_leg(&mut self, v: usize, end_s: f64) {
        let f = &mut self.fleet;
        f.node[v] = f.leg_target[v];
        let r = f.request[v] as usize;
        let vehicle = VehicleId(v as u32);
        let request = RequestId(r as u32);
        match f.status[v] {
            VehicleStatus::ToPickup => {
                self.counters.m_to_pickup += f.leg_m[v];
                f.status[v] = VehicleStatus::Occupied;
                self.req.status[r] = RequestStatus::Occupying;
                self.req.pickup_s[r] = end_s;
                self.close_pickup_wait(r, end_s);
                self.record(Event::PickedUp {
                    time_s: end_s,
                    request,
                    vehicle,
                });
                self.start_leg(v, self.req.destination[r], end_s);
            }
            VehicleStatus::Occupied => {
                self.counters.m_occupied += f.leg_m[v];
                self.req.status[r] = RequestStatus::Delivered;
                self.record(Event::Delivered {
                    time_s: end_s,
                    request,
                    vehicle,
                });
                self.release(v);
            }
            VehicleStatus::Rebalancing => {
                self.counters.m_rebalancing += f.leg_m[v];
                self.counters.rebalancing_served += 1;
                self.req.status[r] = RequestStatus::Delivered;
                self.record(Event::RebalanceArrived {
                    time_s: end_s,
                    request,
                    vehicle,
                });
                self.release(v);
            }
            VehicleStatus::Free => unreachable!("a free vehicle has no leg"),
        }
    }

    fn release(&mut self, v: usize) {
        self.fleet.status[v] = VehicleStatus::Free;
        self.fleet.request[v] = NONE;
        self.free.insert(VehicleId(v as u32), self.fleet.node[v].0);
        self.n_free += 1;
    }

    /// After the horizon: dispatch and move on until no customer request is open.
    fn drain(&mut self) -> Result<(), Error> {
        while self.open_customers() || !self.legs.is_empty() {
            let t = self.minute;
            // Trips requested in the last seconds of the day join the queue at the horizon.
            self.begin_minute(t);
            if t.is_multiple_of(self.cfg.dispatch_interval_min) {
                self.dispatch_waiting(t)?;
            }
            self.end_minute(t);
            self.minute += 1;
        }
        Ok(())
    }

    fn open_customers(&self) -> bool {
        self.next_trip < self.trips
            || self
                .waiting
                .iter()
                .any(|&r| self.req.kind[r as usize] == RequestKind::Customer)
    }

    fn record(&mut self, e: Event) {
        for w in e.words() {
            self.trace_hash = (self.trace_hash ^ w).wrapping_mul(0x0000_0100_0000_01b3);
        }
        if let Some(trace) = &mut self.trace {
            trace.push(e);
        }
    }

    /// Hash of every event so far: equal for equal runs.
    pub fn trace_hash(&self) -> u64 {
        self.trace_hash
    }

    /// The recorded events (empty unless `record_trace`).
    pub fn trace(&self) -> &[Event] {
        self.trace.as_deref().unwrap_or(&[])
    }

    pub fn vehicle_count(&self) -> usize {
        self.cfg.vehicles
    }

    pub fn vehicle_status(&self, v: VehicleId) -> VehicleStatus {
        self.fleet.status[v.idx()]
    }

    /// Where vehicle `v` is now (at the start of the current step): a node, or a point on the
    /// edge it is driving. O(edges of its leg).
    pub fn vehicle_location(&self, v: VehicleId) -> Location {
        let now_s = self.minute as f64 * 60.0;
        let v = v.idx();
        let (from, to) = (self.fleet.node[v], self.fleet.leg_target[v]);
        if self.fleet.status[v] == VehicleStatus::Free || self.fleet.leg_end_s[v] <= now_s {
            return self.net.locate(to, to, now_s, now_s);
        }
        self.net.locate(from, to, self.fleet.leg_start_s[v], now_s)
    }

    /// Customer requests waiting for assignment now, in the order they joined the queue.
    pub fn waiting_requests(&self) -> impl Iterator<Item = WaitingRequest> + '_ {
        self.waiting
            .iter()
            .map(|&r| r as usize)
            .filter(|&r| {
                self.req.kind[r] == RequestKind::Customer
                    && self.req.status[r] == RequestStatus::Waiting
            })
            .map(|r| WaitingRequest {
                id: RequestId(r as u32),
                origin: self.req.origin[r],
                destination: self.req.destination[r],
                time_s: self.req.time_s[r],
                passengers: self.req.passengers[r],
            })
    }

    pub fn request_count(&self) -> usize {
        self.req.kind.len()
    }

    pub fn request_status(&self, r: RequestId) -> RequestStatus {
        self.req.status[r.idx()]
    }

    pub fn request_kind(&self, r: RequestId) -> RequestKind {
        self.req.kind[r.idx()]
    }

    /// The KPIs so far (complete once the run is finished).
    pub fn report(&self) -> RunReport {
        let mut waits = Vec::with_capacity(self.trips);
        let mut pickup_waits = Vec::with_capacity(self.trips);
        let (mut served, mut failed) = (0, 0);
        for r in 0..self.trips {
            match self.req.status[r] {
                RequestStatus::Delivered => served += 1,
                RequestStatus::Failed => failed += 1,
                _ => {}
            }
            if self.req.status[r] != RequestStatus::Pending {
                waits.push(self.req.wait_min[r] as f32);
            }
            let close_s = match self.req.status[r] {
                RequestStatus::Failed => failure_s(self.req.time_s[r], self.req.wait_min[r]),
                _ => self.req.pickup_s[r],
            };
            if close_s.is_finite() {
                pickup_waits.push(((close_s - self.req.time_s[r]) / 60.0) as f32);
            }
        }
        let c = &self.counters;
        RunReport::new(
            self.trips,
            served,
            failed,
            waits,
            pickup_waits,
            [c.wait_cost, c.pickup_cost],
            [c.m_occupied, c.m_to_pickup, c.m_rebalancing].map(|m| m / 1000.0),
            [
                c.rebalancing_issued,
                c.rebalancing_served,
                c.rebalancing_expired,
                c.rebalancing_diverted,
            ],
            self.trace_hash,
        )
    }
}

/// When a request made at `time_s` that waited `wait_min` minutes for assignment failed: at the
/// end of its last waiting step.
#[inline]
fn failure_s(time_s: f64, wait_min: u32) -> f64 {
    (activation_minute(time_s) + wait_min) as f64 * 60.0
}

/// Whether a request made at `time_s` is the run's: requests after the horizon are not (one in
/// its last minute joins at it).
pub fn within_horizon(time_s: f64, horizon_min: u32) -> bool {
    activation_minute(time_s) <= horizon_min
}

/// The step at which a request made at `time_s` joins the queue: the first minute boundary at or
/// after it.
#[inline]
pub fn activation_minute(time_s: f64) -> u32 {
    (time_s / 60.0).ceil() as u32
}
