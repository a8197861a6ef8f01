//! `Simulator::fork`: a copy of a run at a decision, on the day's requests so far and a future
//! of the caller's (what `rl-lookahead` runs ahead on).

use crate::small_synthetic;
use fleetrl::demand::Trip;
use fleetrl::network::NodeId;
use fleetrl::rebalance::{Observation, RebalanceAction, Rebalancer};
use fleetrl::rng::SimRng;
use fleetrl::sim::{Config, Simulator};
use rand::SeedableRng;

/// One rebalancing request a decision, at a node that moves with the minute: no random choice,
/// so a copy that draws other random numbers runs the same.
pub struct FixedNodes {
    pub nodes: u32,
}

impl Rebalancer for FixedNodes {
    fn name(&self) -> &str {
        "fixed-nodes"
    }

    fn decide(&mut self, obs: &Observation, _: &mut SimRng) -> RebalanceAction {
        RebalanceAction::Nodes(vec![NodeId((obs.minute / 30 * 7) % self.nodes)])
    }
}

/// A busy small day, run up to the decision at `minute` (requests already answered before it).
pub fn at_decision(minute: u32) -> (Simulator, FixedNodes, Vec<Trip>) {
    let day = small_synthetic(6, 1_500, 4);
    let cfg = Config {
        vehicles: 25,
        rebalance_interval_min: 30,
        ..Config::default()
    };
    let mut sim = Simulator::new(&day, cfg).unwrap();
    let mut reb = FixedNodes {
        nodes: day.network.node_count() as u32,
    };
    loop {
        let obs = sim
            .advance()
            .unwrap()
            .expect("the day goes past the minute");
        if obs.minute == minute {
            return (sim, reb, day.trips().to_vec());
        }
        let a = reb.decide(&obs, &mut SimRng::seed_from_u64(0));
        sim.apply(a).unwrap();
    }
}

pub fn run_on(sim: &mut Simulator, reb: &mut FixedNodes, first: RebalanceAction) {
    sim.apply(first).unwrap();
    while let Some(obs) = sim.advance().unwrap() {
        let a = reb.decide(&obs, &mut SimRng::seed_from_u64(0));
        sim.apply(a).unwrap();
    }
}

#[test]
fn a_fork_on_the_days_own_future_runs_the_same_day() {
    let (mut sim, mut reb, trips) = at_decision(600);
    let mut fork = sim.fork(&trips, 99).unwrap();
    let before = sim.pickup_cost_so_far();
    assert_eq!(fork.pickup_cost_so_far(), before);
    let first = RebalanceAction::Nodes(vec![NodeId(3), NodeId(5)]);
    run_on(
        &mut sim,
        &mut FixedNodes { nodes: reb.nodes },
        first.clone(),
    );
    run_on(&mut fork, &mut reb, first);
    let (a, b) = (sim.report(), fork.report());
    assert_eq!(a.requests, b.requests);
    assert_eq!(a.served, b.served);
    assert_eq!(a.pickup_cost_passenger_min, b.pickup_cost_passenger_min);
    assert_eq!(a.rebalancing_issued, b.rebalancing_issued);
    assert_eq!(a.rebalancing_served, b.rebalancing_served);
    assert_eq!(
        a.trace_hash, b.trace_hash,
        "the same events, in the same order"
    );
    assert!(a.pickup_cost_passenger_min > before);
}

#[test]
fn a_fork_runs_the_future_it_is_given_and_leaves_the_run_as_it_was() {
    let (sim, reb, trips) = at_decision(600);
    let arrived = trips.iter().filter(|t| t.time_s <= 600.0 * 60.0).count();
    let later: Vec<Trip> = trips
        .iter()
        .filter(|t| t.time_s > 601.0 * 60.0)
        .copied()
        .collect();
    // No future: only the requests that have arrived are served.
    let mut none = sim.fork(&[], 1).unwrap();
    run_on(
        &mut none,
        &mut FixedNodes { nodes: reb.nodes },
        RebalanceAction::None,
    );
    let quiet = none.report();
    assert!(
        quiet.requests >= arrived && quiet.requests < arrived + 60,
        "{}",
        quiet.requests
    );
    // Twice the future: every request still ends, and the rebalancing requests issued before
    // the fork (their indices moved past the new customers) are served or expire.
    // Given out of time order: the copy takes them in time order.
    let doubled: Vec<Trip> = later.iter().chain(&later).copied().collect();
    let run_from = |future: &[Trip]| {
        let mut copy = sim.fork(future, 1).unwrap();
        run_on(
            &mut copy,
            &mut FixedNodes { nodes: reb.nodes },
            RebalanceAction::None,
        );
        copy.report()
    };
    let crowded = run_from(&doubled);
    let mut sorted = doubled.clone();
    sorted.sort_by(|a, b| a.time_s.total_cmp(&b.time_s));
    assert_eq!(run_from(&sorted), crowded);
    assert_eq!(crowded.requests, quiet.requests + doubled.len());
    assert_eq!(crowded.served + crowded.failed, crowded.requests);
    assert!(crowded.pickup_cost_passenger_min > quiet.pickup_cost_passenger_min);
    assert_eq!(
        crowded.rebalancing_served + crowded.rebalancing_expired,
        crowded.rebalancing_issued,
    );
    // The run itself is untouched: it still awaits its decision at 600.
    assert_eq!(sim.minute(), 600);
    assert!(sim.fork(&[], 2).is_ok());
}

#[test]
fn only_a_run_awaiting_its_decision_forks() {
    let day = small_synthetic(4, 100, 1);
    let sim = Simulator::new(&day, Config::default()).unwrap();
    assert!(sim.fork(&[], 0).is_err());
}
