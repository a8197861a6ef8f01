//! Runs whose outcome can be worked out by hand on the 3-node line of `line_scenario`.

use crate::{line_scenario, trip};
use fleetrl::dispatch::RequestId;
use fleetrl::metrics::Objective;
use fleetrl::network::NodeId;
use fleetrl::rebalance::{NoRebalance, Observation, RebalanceAction, Rebalancer};
use fleetrl::rng::SimRng;
use fleetrl::sim::{Config, Event, RequestStatus, Simulator};

/// One vehicle, events recorded; `run` places it.
fn one_vehicle() -> Config {
    Config {
        vehicles: 1,
        record_trace: true,
        ..Config::default()
    }
}

fn run(
    trips: Vec<fleetrl::demand::Trip>,
    cfg: Config,
    at: &[u32],
    reb: &mut dyn Rebalancer,
) -> (fleetrl::metrics::RunReport, Vec<Event>) {
    let scenario = line_scenario(trips);
    let mut sim = Simulator::new(&scenario, cfg).unwrap();
    sim.place_fleet(&at.iter().map(|&n| NodeId(n)).collect::<Vec<_>>())
        .unwrap();
    let report = sim.run(reb).unwrap();
    (report, sim.trace().to_vec())
}

#[test]
fn far_end_request_waits_exactly_the_travel_time() {
    // Vehicle at node 0, request at node 2 (the far end) at t = 0 to node 0.
    let (r, trace) = run(vec![trip(0.0, 2, 0)], one_vehicle(), &[0], &mut NoRebalance);
    assert_eq!(r.served, 1);
    assert_eq!(r.mean_wait_min, 0.0, "assigned in the step it was made");
    // Pick-up after 60 + 120 s.
    assert_eq!(r.pickup_wait_min.mean, 3.0);
    assert!((r.km_to_pickup - 0.2).abs() < 1e-9 && (r.km_occupied - 0.2).abs() < 1e-9);
    assert!(trace.contains(&Event::Delivered {
        time_s: 360.0,
        request: RequestId(0),
        vehicle: fleetrl::dispatch::VehicleId(0),
    }));
}

#[test]
fn a_busy_fleet_makes_the_next_request_wait_for_assignment() {
    // r0 at 0 s: 1 -> 2. Vehicle 0 -> 1 (60 s), 1 -> 2 (120 s): free at node 2 at 180 s.
    // r1 at 30 s joins the queue at minute 1 and is assigned at minute 3: 2 minutes of wait.
    // From node 2 to node 0 takes 180 s: picked up at 360 s, 5.5 min after the request.
    let (r, _) = run(
        vec![trip(0.0, 1, 2), trip(30.0, 0, 1)],
        one_vehicle(),
        &[0],
        &mut NoRebalance,
    );
    assert_eq!(r.served, 2);
    assert_eq!(r.waits_min, vec![0.0, 2.0]);
    assert_eq!(r.mean_wait_min, 1.0);
    assert_eq!(r.pickup_waits_min, vec![1.0, 5.5]);
    assert_eq!(r.wait_cost_passenger_min, 2.0);
}

#[test]
fn a_request_nobody_can_serve_in_time_fails_at_max_wait() {
    // The only vehicle is busy 0 -> 2 -> 0 for 6 minutes; max wait 2 min.
    let cfg = Config {
        max_wait_min: 2,
        ..one_vehicle()
    };
    let (r, trace) = run(
        vec![trip(0.0, 2, 0), trip(60.0, 1, 0)],
        cfg,
        &[0],
        &mut NoRebalance,
    );
    assert_eq!((r.served, r.failed), (1, 1));
    assert_eq!(r.waits_min, vec![0.0, 2.0]);
    assert_eq!(r.failed_rate, 0.5);
    // The rider's wait counts the failed request until it failed, at the end of minute 2.
    assert_eq!(r.pickup_waits_min, vec![3.0, 2.0]);
    assert_eq!(r.pickup_cost_passenger_min, 5.0);
    assert_eq!(r.mean_wait(Objective::Pickup), 2.5);
    assert_eq!(r.mean_wait(Objective::Assignment), 1.0);
    assert!(trace.contains(&Event::Failed {
        minute: 2,
        request: RequestId(1)
    }));
}

/// Asks for one rebalancing request at node 2 at the first step, nothing after.
struct OnceToNode2;
impl Rebalancer for OnceToNode2 {
    fn name(&self) -> &str {
        "once"
    }
    fn decide(&mut self, obs: &Observation, _: &mut SimRng) -> RebalanceAction {
        if obs.minute == 0 {
            RebalanceAction::Nodes(vec![NodeId(2)])
        } else {
            RebalanceAction::None
        }
    }
}

#[test]
fn rebalancing_moves_a_free_vehicle_that_is_free_again_on_arrival() {
    // Rebalanced to node 2 (180 s), the vehicle then serves a request there at once.
    let (r, trace) = run(
        vec![trip(600.0, 2, 1)],
        one_vehicle(),
        &[0],
        &mut OnceToNode2,
    );
    assert_eq!((r.rebalancing_issued, r.rebalancing_served), (1, 1));
    assert!((r.km_rebalancing - 0.2).abs() < 1e-9);
    assert_eq!(r.pickup_waits_min, vec![0.0]);
    assert!(trace.contains(&Event::RebalanceArrived {
        time_s: 180.0,
        request: RequestId(1),
        vehicle: fleetrl::dispatch::VehicleId(0),
    }));
    // Without rebalancing the same request waits for the 180 s drive.
    let (nr, _) = run(
        vec![trip(600.0, 2, 1)],
        one_vehicle(),
        &[0],
        &mut NoRebalance,
    );
    assert_eq!(nr.pickup_waits_min, vec![3.0]);
}

#[test]
fn a_diverting_dispatcher_sends_a_rebalancing_vehicle_to_a_rider_on_its_way() {
    use fleetrl::dispatch::VehicleId;
    // Rebalanced from node 0 to node 2 at minute 0 (0 -> 1 by 60 s, 1 -> 2 by 180 s), while a
    // rider asks at node 1 at 30 s (dispatched at minute 1) to go to node 0.
    let trips = || vec![trip(30.0, 1, 0)];
    let cfg = |divert| Config {
        divert_rebalancing: divert,
        ..one_vehicle()
    };
    // The paper's: the vehicle arrives at node 2 at 180 s, is free, and drives back to node 1
    // (120 s): picked up at 300 s, 4.5 min after the request.
    let (paper, trace) = run(trips(), cfg(false), &[0], &mut OnceToNode2);
    assert_eq!(paper.pickup_waits_min, vec![4.5]);
    assert_eq!(
        (paper.rebalancing_served, paper.rebalancing_diverted),
        (1, 0)
    );
    assert!(trace.contains(&Event::RebalanceArrived {
        time_s: 180.0,
        request: RequestId(1),
        vehicle: VehicleId(0),
    }));
    // Diverting: at minute 1 the vehicle stands at node 1, where it turns off to the rider, 0.5
    // min after the request; the rebalancing request ends there, 100 m driven.
    let (diverted, trace) = run(trips(), cfg(true), &[0], &mut OnceToNode2);
    assert_eq!(diverted.pickup_waits_min, vec![0.5]);
    assert_eq!(
        (diverted.rebalancing_served, diverted.rebalancing_diverted),
        (0, 1)
    );
    assert!((diverted.km_rebalancing - 0.1).abs() < 1e-9);
    assert!(trace.contains(&Event::RebalanceDiverted {
        time_s: 60.0,
        request: RequestId(1),
        vehicle: VehicleId(0),
    }));
    // The leg it left does not end: it never arrives at node 2.
    assert!(
        !trace
            .iter()
            .any(|e| matches!(e, Event::RebalanceArrived { .. })),
        "{trace:?}"
    );
    // Halfway along 1 -> 2 at minute 2 it turns back to node 1 (60 s) for a rider there at 90
    // s: picked up at 180 s, 1.5 min after the request, 200 m of rebalancing driven (the
    // paper's rule: at node 2 at 180 s, back at node 1 at 300 s, 3.5 min).
    let (back, trace) = run(vec![trip(90.0, 1, 0)], cfg(true), &[0], &mut OnceToNode2);
    assert_eq!(back.pickup_waits_min, vec![1.5]);
    assert!(trace.contains(&Event::RebalanceDiverted {
        time_s: 180.0,
        request: RequestId(1),
        vehicle: VehicleId(0),
    }));
    assert!((back.km_rebalancing - 0.2).abs() < 1e-9);
    let (paper, _) = run(vec![trip(90.0, 1, 0)], cfg(false), &[0], &mut OnceToNode2);
    assert_eq!(paper.pickup_waits_min, vec![3.5]);
    // One queue in arrival order cannot offer the customers first.
    let scenario = line_scenario(trips());
    let both = Config {
        customers_first: false,
        ..cfg(true)
    };
    assert!(matches!(
        Simulator::new(&scenario, both),
        Err(fleetrl::sim::Error::Config(_))
    ));
}

#[test]
fn unserved_rebalancing_requests_expire_at_the_next_rebalance_step() {
    // The vehicle is busy for the first 6 minutes; the rebalancing interval is 3 minutes, so
    // the request made at minute 0 is still unserved at minute 3 and expires there.
    let cfg = Config {
        rebalance_interval_min: 3,
        ..one_vehicle()
    };
    let (r, trace) = run(vec![trip(0.0, 2, 0)], cfg, &[0], &mut OnceToNode2);
    assert_eq!(
        (
            r.rebalancing_issued,
            r.rebalancing_served,
            r.rebalancing_expired
        ),
        (1, 0, 1)
    );
    assert!(trace.contains(&Event::RebalanceExpired {
        minute: 3,
        request: RequestId(1)
    }));
    assert_eq!(r.served, 1);
}

#[test]
fn customers_come_before_leftover_rebalancing_requests_unless_told_otherwise() {
    // Vehicle busy 0..6 min with r0; rebalancing request made at minute 0 (interval 60);
    // r1 arrives at minute 2 at node 0. When the vehicle frees at minute 6 it serves r1 first
    // by default, the rebalancing request first in plain arrival order.
    let trips = vec![trip(0.0, 2, 0), trip(120.0, 0, 1)];
    let (first, _) = run(trips.clone(), one_vehicle(), &[0], &mut OnceToNode2);
    assert_eq!(first.waits_min, vec![0.0, 4.0]);
    let cfg = Config {
        customers_first: false,
        ..one_vehicle()
    };
    let (arrival, _) = run(trips, cfg, &[0], &mut OnceToNode2);
    // 0 -> 2 rebalancing takes 3 min (free at 9), then 2 -> 0 pick-up: assigned at minute 9.
    assert_eq!(arrival.waits_min, vec![0.0, 7.0]);
}

#[test]
fn every_request_ends_delivered_failed_or_expired() {
    let scenario = line_scenario(vec![trip(0.0, 2, 0), trip(86_390.0, 0, 2)]);
    let mut sim = Simulator::new(&scenario, one_vehicle()).unwrap();
    sim.run(&mut OnceToNode2).unwrap();
    for r in 0..sim.request_count() {
        let s = sim.request_status(RequestId(r as u32));
        assert!(
            matches!(
                s,
                RequestStatus::Delivered | RequestStatus::Failed | RequestStatus::Expired
            ),
            "{r}: {s:?}"
        );
    }
    // The trip requested ten seconds before midnight is served in the drain after the horizon.
    assert_eq!(sim.report().served, 2);
}

#[test]
fn a_shorter_horizon_leaves_the_later_requests_out() {
    // Requests at 0:00, 9:59:30 (joins at the 10:00 horizon) and 10:00:30 (after it).
    let trips = vec![trip(0.0, 2, 0), trip(35_970.0, 0, 2), trip(36_030.0, 2, 0)];
    let cfg = Config {
        horizon_min: 600,
        ..one_vehicle()
    };
    let mut sim = Simulator::new(&line_scenario(trips), cfg).unwrap();
    let r = sim.run(&mut OnceToNode2).unwrap();
    assert_eq!((r.requests, r.served, r.failed), (2, 2, 0));
    assert_eq!(sim.request_count(), 2 + r.rebalancing_issued as usize);
}

#[test]
fn min_cost_flow_moves_the_spare_vehicle_to_where_demand_will_be() {
    // One free vehicle at node 0 (cell 0); the next hour's only trip starts at node 2 (cell 2).
    // Target: cell 2 needs 1, cell 0 needs 0: the flow moves one vehicle 0 -> 2.
    let scenario = line_scenario(vec![trip(600.0, 2, 1)]);
    let mut mcf = fleetrl::rebalance::MinCostFlow::oracle(&scenario, 60);
    let mut sim = Simulator::new(&scenario, one_vehicle()).unwrap();
    sim.place_fleet(&[NodeId(0)]).unwrap();
    let r = sim.run(&mut mcf).unwrap();
    assert_eq!((r.rebalancing_issued, r.rebalancing_served), (1, 1));
    assert!((r.km_rebalancing - 0.2).abs() < 1e-9);
    assert_eq!(r.pickup_waits_min, vec![0.0]);
}

#[test]
fn observations_carry_both_cost_terms_of_their_interval() {
    // r0 at 0 s, 2 -> 0: pick-up leg 0 -> 2 (0.2 km empty) ends at 180 s, inside the first
    // 3-minute interval; r1 at 200 s waits for the vehicle (busy until 360 s) for 3 minutes.
    let cfg = Config {
        rebalance_interval_min: 3,
        ..one_vehicle()
    };
    let scenario = line_scenario(vec![trip(0.0, 2, 0), trip(200.0, 1, 0)]);
    let mut sim = Simulator::new(&scenario, cfg).unwrap();
    sim.place_fleet(&[NodeId(0)]).unwrap();
    let mut seen = Vec::new();
    let mut pickup = Vec::new();
    while let Some(obs) = sim.advance().unwrap() {
        seen.push((obs.minute, obs.interval_wait_cost, obs.interval_empty_km));
        pickup.push(obs.interval_cost(Objective::Pickup));
        assert_eq!(
            obs.interval_cost(Objective::Assignment),
            obs.interval_wait_cost
        );
        sim.apply(RebalanceAction::None).unwrap();
    }
    assert_eq!(seen[0], (0, 0.0, 0.0));
    assert_eq!(seen[1].0, 3);
    assert!((seen[1].2 - 0.2).abs() < 1e-9, "{seen:?}");
    // r1 joins at minute 4, is assigned at 6 (wait 2 minutes: ends of minutes 4 and 5).
    assert_eq!(seen[2], (6, 2.0, 0.0));
    let total_wait: f64 =
        seen.iter().map(|s| s.1).sum::<f64>() + sim.interval_wait_cost(Objective::Assignment);
    assert_eq!(total_wait, sim.report().wait_cost_passenger_min);
    // The rider's wait by interval: r0 is picked up at 180 s (3 min, all in the first
    // interval); r1, requested at 200 s, is open until 360 s in the second (160 s) and picked
    // up at 420 s in the third (60 s).
    let close = |a: f64, b: f64| (a - b).abs() < 1e-9;
    assert!(close(pickup[0], 0.0) && close(pickup[1], 3.0), "{pickup:?}");
    assert!(
        close(pickup[2], 160.0 / 60.0) && close(pickup[3], 1.0),
        "{pickup:?}"
    );
    let total: f64 = pickup.iter().sum::<f64>() + sim.interval_wait_cost(Objective::Pickup);
    let report = sim.report();
    assert!(close(total, report.pickup_cost_passenger_min));
    assert!(close(report.pickup_cost_passenger_min, 3.0 + 220.0 / 60.0));
}
