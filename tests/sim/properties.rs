//! Invariants over random small scenarios (proptest).

use crate::small_synthetic;
use fleetrl::dispatch::{BruteForceNearest, GreedyNearest, RequestId, VehicleId};
use fleetrl::metrics::Objective;
use fleetrl::rebalance::{NoRebalance, RandomRebalance, Rebalancer, SarStar};
use fleetrl::sim::{Config, Event, RequestKind, RequestStatus, Simulator};
use proptest::prelude::*;
use rand::SeedableRng;
use std::collections::HashMap;

fn rebalancer(
    kind: u8,
    scenario: &fleetrl::demand::Scenario,
    interval: u32,
) -> Box<dyn Rebalancer> {
    match kind % 3 {
        0 => Box::new(NoRebalance),
        1 => Box::new(RandomRebalance { max_requests: None }),
        _ => Box::new(SarStar::new(scenario, interval)),
    }
}

fn config(vehicles: usize, seed: u64, interval: u32) -> Config {
    Config {
        vehicles,
        seed,
        rebalance_interval_min: interval,
        record_trace: true,
        ..Config::default()
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(24))]

    #[test]
    fn every_request_ends_and_no_vehicle_is_assigned_twice(
        side in 3usize..7, trips in 20usize..400, vehicles in 1usize..40,
        seed in 0u64..1000, kind in 0u8..3, interval in prop::sample::select(vec![5u32, 15, 60]),
        divert in any::<bool>(),
    ) {
        let scenario = small_synthetic(side, trips, seed);
        let cfg = Config { divert_rebalancing: divert, ..config(vehicles, seed, interval) };
        let mut sim = Simulator::new(&scenario, cfg).unwrap();
        let mut reb = rebalancer(kind, &scenario, interval);
        let report = sim.run(reb.as_mut()).unwrap();
        prop_assert_eq!(report.served + report.failed, trips);
        for r in 0..sim.request_count() {
            let id = RequestId(r as u32);
            let status = sim.request_status(id);
            match sim.request_kind(id) {
                RequestKind::Customer => prop_assert!(
                    matches!(status, RequestStatus::Delivered | RequestStatus::Failed), "{r}: {status:?}"),
                RequestKind::Rebalancing => prop_assert!(
                    matches!(status, RequestStatus::Delivered | RequestStatus::Expired)
                        || (divert && status == RequestStatus::Diverted), "{r}: {status:?}"),
            }
        }
        // Walk the trace: a vehicle is busy from Assigned to Delivered / RebalanceArrived, or
        // to RebalanceDiverted, just before a customer's Assigned takes it.
        let mut busy: HashMap<VehicleId, RequestId> = HashMap::new();
        for e in sim.trace() {
            match *e {
                Event::Assigned { vehicle, request, .. } => {
                    prop_assert!(!busy.contains_key(&vehicle), "vehicle {vehicle:?} assigned twice");
                    busy.insert(vehicle, request);
                }
                Event::Delivered { vehicle, request, .. } | Event::RebalanceArrived { vehicle, request, .. }
                | Event::RebalanceDiverted { vehicle, request, .. } => {
                    prop_assert_eq!(busy.remove(&vehicle), Some(request));
                }
                _ => {}
            }
        }
        prop_assert!(busy.is_empty());
    }

    #[test]
    fn vehicles_are_always_on_the_network(
        side in 3usize..6, trips in 50usize..300, vehicles in 1usize..20, seed in 0u64..1000, kind in 0u8..3,
        divert in any::<bool>(),
    ) {
        // Rebalance every 5 minutes so positions are checked often, mid-edge included.
        let interval = 5;
        let scenario = small_synthetic(side, trips, seed);
        let net = scenario.network.clone();
        let cfg = Config { divert_rebalancing: divert, ..config(vehicles, seed, interval) };
        let mut sim = Simulator::new(&scenario, cfg).unwrap();
        let mut reb = rebalancer(kind, &scenario, interval);
        let mut rng = <fleetrl::rng::SimRng as rand::SeedableRng>::seed_from_u64(seed);
        let mut mid_edge = 0;
        while let Some(obs) = sim.advance().unwrap() {
            for v in 0..sim.vehicle_count() {
                let loc = sim.vehicle_location(VehicleId(v as u32));
                match loc.edge {
                    Some(e) => {
                        let (a, b) = net.edge_endpoints(e);
                        prop_assert_eq!(a, loc.node);
                        prop_assert!((0.0..1.0).contains(&loc.frac), "{}", loc.frac);
                        let expect = net.point(a).lerp(net.point(b), loc.frac);
                        prop_assert!(expect.distance(loc.point) < 1e-6);
                        mid_edge += 1;
                    }
                    None => prop_assert_eq!(loc.point, net.point(loc.node)),
                }
            }
            let action = reb.decide(&obs, &mut rng);
            sim.apply(action).unwrap();
        }
        // Vehicles do drive: with this much demand some are caught between nodes.
        prop_assert!(mid_edge > 0 || trips < 60);
    }

    #[test]
    fn interval_costs_sum_to_the_day_under_both_objectives(
        side in 3usize..6, trips in 20usize..300, vehicles in 1usize..30, seed in 0u64..1000,
        kind in 0u8..3, interval in prop::sample::select(vec![5u32, 15, 60]),
    ) {
        let scenario = small_synthetic(side, trips, seed);
        let mut sim = Simulator::new(&scenario, config(vehicles, seed, interval)).unwrap();
        let mut reb = rebalancer(kind, &scenario, interval);
        let mut rng = fleetrl::rng::SimRng::seed_from_u64(seed);
        let (mut pickup, mut assignment) = (0.0, 0.0);
        while let Some(obs) = sim.advance().unwrap() {
            prop_assert!(obs.interval_pickup_cost >= -1e-9);
            // Nobody waits for pick-up less than for assignment.
            prop_assert!(obs.interval_pickup_cost + 1e-9 >= obs.interval_wait_cost);
            pickup += obs.interval_pickup_cost;
            assignment += obs.interval_wait_cost;
            let action = reb.decide(&obs, &mut rng);
            sim.apply(action).unwrap();
        }
        pickup += sim.interval_wait_cost(Objective::Pickup);
        assignment += sim.interval_wait_cost(Objective::Assignment);
        let report = sim.report();
        prop_assert!((pickup - report.pickup_cost_passenger_min).abs() < 1e-6 * (1.0 + pickup));
        prop_assert_eq!(assignment, report.wait_cost_passenger_min);
        prop_assert_eq!(report.pickup_waits_min.len(), trips);
    }

    #[test]
    fn the_same_seed_gives_the_same_run(
        side in 3usize..6, trips in 20usize..300, vehicles in 1usize..30, seed in 0u64..1000, kind in 0u8..3,
    ) {
        let scenario = small_synthetic(side, trips, seed);
        let run = |seed: u64| {
            let mut sim = Simulator::new(&scenario, config(vehicles, seed, 60)).unwrap();
            let mut reb = rebalancer(kind, &scenario, 60);
            sim.run(reb.as_mut()).unwrap();
            (sim.trace_hash(), sim.trace().to_vec())
        };
        let (h1, t1) = run(seed);
        let (h2, t2) = run(seed);
        prop_assert_eq!(h1, h2);
        prop_assert_eq!(t1, t2);
        let (h3, _) = run(seed + 1);
        // Another seed that starts the fleet elsewhere gives a different run (the trace is long
        // enough for a collision to be out of the question). On the smallest cases two seeds can
        // draw the same start (one vehicle on 9 nodes), and then the same run is right.
        let starts = |seed: u64| {
            let sim = Simulator::new(&scenario, config(vehicles, seed, 60)).unwrap();
            (0..sim.vehicle_count())
                .map(|v| sim.vehicle_location(fleetrl::dispatch::VehicleId(v as u32)).node)
                .collect::<Vec<_>>()
        };
        if starts(seed) != starts(seed + 1) {
            prop_assert_ne!(h1, h3);
        }
    }

    #[test]
    fn indexed_dispatch_gives_the_brute_force_run(
        side in 3usize..6, trips in 20usize..300, vehicles in 1usize..40, seed in 0u64..1000, kind in 0u8..3,
    ) {
        let scenario = small_synthetic(side, trips, seed);
        let fast = {
            let mut sim = Simulator::with_dispatcher(&scenario, config(vehicles, seed, 60), Box::new(GreedyNearest)).unwrap();
            sim.run(rebalancer(kind, &scenario, 60).as_mut()).unwrap()
        };
        let slow = {
            let mut sim = Simulator::with_dispatcher(&scenario, config(vehicles, seed, 60), Box::new(BruteForceNearest)).unwrap();
            sim.run(rebalancer(kind, &scenario, 60).as_mut()).unwrap()
        };
        prop_assert_eq!(fast.trace_hash, slow.trace_hash);
        prop_assert_eq!(fast, slow);
    }

    #[test]
    fn a_searching_network_gives_the_same_run(
        side in 4usize..8, trips in 50usize..400, vehicles in 1usize..40, seed in 0u64..1000,
        kind in 0u8..3, short in 1usize..6,
    ) {
        // A network whose columns do not fit its routing memory searches each drive's route
        // (a dispatch's and a minute's drives in parallel, just before them), and must drive
        // exactly the same day.
        let scenario = small_synthetic(side, trips, seed);
        let mut searching = scenario.clone();
        let n = scenario.network.node_count();
        let net = (*scenario.network).clone().with_routing_memory(n * n - short);
        prop_assert!(!net.keeps_every_column());
        searching.network = std::sync::Arc::new(net);
        let run = |scenario: &fleetrl::demand::Scenario| {
            let mut sim = Simulator::new(scenario, config(vehicles, seed, 15)).unwrap();
            sim.run(rebalancer(kind, scenario, 15).as_mut()).unwrap()
        };
        let (kept, searched) = (run(&scenario), run(&searching));
        prop_assert_eq!(searching.network.columns_computed(), 0);
        prop_assert!(searching.network.searches() > 0);
        prop_assert_eq!(kept.trace_hash, searched.trace_hash);
        prop_assert_eq!(kept, searched);
    }
}
