//! `Simulator::resume`: a run started from what a snapshot says (each vehicle where it is, the
//! busy ones with where and when they free up, the riders waiting), what the service's
//! `rl-lookahead` runs the day on from.

use crate::fork::{FixedNodes, at_decision};
use crate::small_synthetic;
use fleetrl::demand::Trip;
use fleetrl::dispatch::GreedyNearest;
use fleetrl::network::NodeId;
use fleetrl::rebalance::{RebalanceAction, Rebalancer};
use fleetrl::rng::SimRng;
use fleetrl::sim::{Busy, Config, Error, LiveState, LiveVehicle, Simulator};
use rand::SeedableRng;
use std::sync::Arc;

#[test]
fn a_run_resumed_from_its_own_snapshot_runs_on_as_the_run_does() {
    let (sim, reb, trips) = at_decision(600);
    let live = sim.live_state();
    let busy = live.vehicles.iter().filter(|v| v.busy.is_some()).count();
    assert!(busy > 5 && !live.waiting.is_empty(), "a busy decision");
    // Both on the day's own future, under the same decisions: every later decision sees the
    // same free vehicles and the same waiting riders in each cell.
    let mut a = sim.fork(&trips, 5).unwrap();
    let mut b = sim.resumed().unwrap().fork(&trips, 5).unwrap();
    let first = RebalanceAction::Nodes(vec![NodeId(3), NodeId(5)]);
    a.apply(first.clone()).unwrap();
    b.apply(first).unwrap();
    let mut reb = FixedNodes { nodes: reb.nodes };
    let mut decisions = 0;
    loop {
        let (oa, ob) = (a.advance().unwrap(), b.advance().unwrap());
        let (Some(oa), Some(ob)) = (oa, ob) else {
            assert!(a.is_finished() && b.is_finished());
            break;
        };
        assert_eq!(oa.minute, ob.minute);
        assert_eq!(oa.free_vehicles, ob.free_vehicles, "minute {}", oa.minute);
        assert_eq!(
            oa.waiting_requests, ob.waiting_requests,
            "minute {}",
            oa.minute
        );
        let act = reb.decide(&oa, &mut SimRng::seed_from_u64(0));
        a.apply(act.clone()).unwrap();
        b.apply(act).unwrap();
        decisions += 1;
    }
    assert!(decisions > 20, "{decisions}");
    // The riders who arrive after the decision are served alike.
    assert_eq!(
        a.report().rebalancing_served,
        b.report().rebalancing_served + sim.report().rebalancing_served
    );
}

/// A resumed run at minute 600 of the small city: vehicle 0 free at node 0, vehicle 1 free at
/// node 5 in 10 minutes, vehicle 2 free at node 10 when its drive from node 1 ends.
fn three_vehicles(waiting: Vec<Trip>) -> (Simulator, f64) {
    let day = small_synthetic(4, 100, 1);
    let live = LiveState {
        minute: 600,
        vehicles: vec![
            LiveVehicle {
                node: NodeId(0),
                busy: None,
            },
            LiveVehicle {
                node: NodeId(2),
                busy: Some(Busy {
                    free_at: NodeId(5),
                    free_s: Some(36_600.0),
                }),
            },
            LiveVehicle {
                node: NodeId(1),
                busy: Some(Busy {
                    free_at: NodeId(10),
                    free_s: None,
                }),
            },
        ],
        waiting,
    };
    let drive_s = day.network.drive(NodeId(1), NodeId(10), 36_000.0).end_s;
    let cfg = Config {
        rebalance_interval_min: 30,
        ..Config::default()
    };
    let net = Arc::clone(&day.network);
    let sim = Simulator::resume(net, day.grid, cfg, Box::new(GreedyNearest), &live).unwrap();
    (sim, drive_s)
}

#[test]
fn a_resumed_run_frees_each_busy_vehicle_where_and_when_its_snapshot_says() {
    let (mut sim, drive_s) = three_vehicles(Vec::new());
    assert_eq!(sim.minute(), 600);
    assert_eq!(sim.vehicle_count(), 3);
    sim.apply(RebalanceAction::None).unwrap();
    let obs = sim.advance().unwrap().unwrap();
    assert_eq!(obs.minute, 630);
    assert_eq!(obs.free_vehicles.total(), 3, "all three free by 10:30");
    let grid = *sim.grid();
    let net = Arc::clone(sim.network());
    let cell = |n: u32| grid.cell_of_clamped(net.point(NodeId(n)));
    for n in [0, 5, 10] {
        assert!(
            obs.free_vehicles.get(cell(n)) >= 1,
            "a vehicle free at node {n}"
        );
    }
    // Vehicle 1 frees up at its own time, vehicle 2 when the network's drive ends.
    assert!(drive_s > 36_000.0 && drive_s < 37_800.0, "{drive_s}");
    let (mut sim, _) = three_vehicles(Vec::new());
    sim.apply(RebalanceAction::None).unwrap();
    let mut frees = Vec::new();
    let count = |s: &Simulator| {
        let live = s.live_state();
        live.vehicles.iter().filter(|v| v.busy.is_none()).count()
    };
    sim.advance_observed(&mut |s| frees.push((s.minute(), count(s))))
        .unwrap();
    assert_eq!(frees.len(), 30, "10:01 to 10:30");
    let second = (drive_s / 60.0).ceil() as u32;
    for (m, n) in frees {
        let want = 1 + usize::from(m >= 610) + usize::from(m >= second);
        assert_eq!(n, want, "minute {m}");
    }
}

#[test]
fn a_resumed_rider_waits_on_from_when_they_asked() {
    let rider = |minutes_ago: f64| Trip {
        time_s: 36_000.0 - 60.0 * minutes_ago,
        origin: NodeId(15),
        destination: NodeId(3),
        passengers: 1,
    };
    let (mut sim, _) = three_vehicles(vec![rider(29.5), rider(3.0)]);
    let before = sim.pickup_cost_so_far();
    assert!((before - (29.5 + 3.0)).abs() < 1e-9, "{before}");
    sim.apply(RebalanceAction::None).unwrap();
    while sim.advance().unwrap().is_some() {
        sim.apply(RebalanceAction::None).unwrap();
    }
    let r = sim.report();
    // A snapshot comes after its minute's dispatch: the rider in their 30th minute fails at its
    // end; the other is served at the next, as are the two on board.
    assert_eq!(r.requests, 4);
    assert_eq!(r.failed, 1, "{r:?}");
    assert_eq!(r.served, 3, "{r:?}");
}

#[test]
fn a_snapshot_the_run_cannot_take_is_refused() {
    let day = small_synthetic(4, 100, 1);
    let resume = |live: &LiveState| {
        Simulator::resume(
            Arc::clone(&day.network),
            day.grid,
            Config::default(),
            Box::new(GreedyNearest),
            live,
        )
        .err()
    };
    let free = |n: u32| LiveVehicle {
        node: NodeId(n),
        busy: None,
    };
    let live = |minute: u32, vehicles: Vec<LiveVehicle>, waiting: Vec<Trip>| LiveState {
        minute,
        vehicles,
        waiting,
    };
    let at_horizon = resume(&live(1440, vec![free(0)], Vec::new()));
    assert!(matches!(at_horizon, Some(Error::Config(m)) if m.contains("horizon")));
    let later = Trip {
        time_s: 601.0 * 60.0,
        origin: NodeId(0),
        destination: NodeId(1),
        passengers: 1,
    };
    let from_the_future = resume(&live(600, vec![free(0)], vec![later]));
    assert!(matches!(from_the_future, Some(Error::Config(m)) if m.contains("waits in a snapshot")));
    let nodes = day.network.node_count() as u32;
    let bad = LiveVehicle {
        node: NodeId(0),
        busy: Some(Busy {
            free_at: NodeId(nodes),
            free_s: None,
        }),
    };
    assert_eq!(
        resume(&live(600, vec![bad], Vec::new())),
        Some(Error::UnknownNode {
            node: nodes,
            nodes: nodes as usize
        })
    );
    assert!(matches!(
        resume(&live(600, Vec::new(), Vec::new())),
        Some(Error::Config(_))
    ));
}
