//! The Chicago Loop scenario: tract network, calibration against real trips, demand shape,
//! the City-format trip importer on a fixture, and the baseline ordering where waits exist.

use fleetrl::demand::chicago::{self, Day};
use fleetrl::demand::import;
use fleetrl::eval::{self, EvalSpec, RebalancerKind, ScenarioSource};
use fleetrl::sim::Config;
use std::path::Path;

fn data() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("data")
}

#[test]
fn tract_network_is_the_box_and_reproduces_held_out_trip_times() {
    let c = chicago::load(&data(), Day::Friday, 20_000, 0).unwrap();
    let net = &c.source.network;
    assert_eq!(net.node_count(), 95);
    assert_eq!(c.dropped_tracts, 0);
    // 215 tract pairs share more than a corner; each is a link both ways.
    assert_eq!(net.edge_count(), 430);
    let cal = &c.calibration;
    assert!(cal.fit_trips > 2000 && cal.held_out_trips > 2000, "{cal:?}");
    assert!((1.0..2.5).contains(&cal.k), "{cal:?}");
    assert!(cal.median_abs_error_min < 4.0, "{cal:?}");
    assert!(cal.median_rel_error < 0.5, "{cal:?}");
    // Links carrying enough real trips get their own factor, and that beats k alone on the
    // held-out half.
    assert!(
        cal.edges_calibrated > 20 && cal.edges_calibrated < cal.edges,
        "{cal:?}"
    );
    assert!(
        cal.median_abs_error_min < cal.global_only_median_abs_error_min,
        "{cal:?}"
    );
    // The grid covers the box in ~1-mile cells.
    let b = c.source.grid.bbox();
    assert!((7000.0..8500.0).contains(&b.width()) && (7000.0..8500.0).contains(&b.height()));
}

#[test]
fn the_day_follows_the_tnp_profile_and_days_differ() {
    let fri = chicago::load(&data(), Day::Friday, 30_000, 0).unwrap();
    let sat = chicago::load(&data(), Day::Saturday, 30_000, 0).unwrap();
    let hour_share = |trips: &[fleetrl::demand::Trip], h: usize| {
        trips
            .iter()
            .filter(|t| (t.time_s / 3600.0) as usize == h)
            .count() as f64
            / trips.len() as f64
    };
    let (f, s) = (&fri.source.trips, &sat.source.trips);
    assert_eq!(f.len(), 30_000);
    assert!(hour_share(f, 18) > 5.0 * hour_share(f, 3));
    assert!(
        hour_share(s, 2) > 1.8 * hour_share(f, 2),
        "Saturday nights are busier"
    );
    assert!(
        hour_share(s, 8) < 0.6 * hour_share(f, 8),
        "Saturday mornings are quieter"
    );
    // Sampling 1% of the day gives 1,500 of its trips, a different sample per seed.
    let a = fri.source.day(1_500, 1);
    let b = fri.source.day(1_500, 2);
    assert_eq!(a.trips().len(), 1_500);
    assert_ne!(a.trips(), b.trips());
    assert!(a.trips().iter().all(|t| f.contains(t)));
    // t-SAR forecasts the Saturday from the Friday (the very same Friday day), not from itself.
    assert!(fri.source.training_pool.is_none());
    assert_eq!(sat.source.training_pool.as_ref(), Some(&fri.source.trips));
    let train = sat.source.training_day(3);
    assert_eq!(train.trips().len(), 1_500);
    assert!(train.trips().iter().all(|t| f.contains(t)));
}

#[test]
fn chicago_trip_importer_applies_the_papers_preprocessing() {
    let c = chicago::load(&data(), Day::Friday, 1_000, 0).unwrap();
    let fixture =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/chicago_taxi_loop.csv");
    let (trips, report) =
        import::chicago_trips(&fixture, &c.source.network, &c.tract_node).unwrap();
    assert_eq!(
        (report.rows, report.accepted, trips.len()),
        (38, 31, 31),
        "{report}"
    );
    let r = &report.rejected;
    assert_eq!(r["missing or unreadable start time"], 1);
    assert_eq!(r["missing pick-up place"], 1);
    assert_eq!(r["pick-up is 0,0 or not a valid lat/lon"], 2, "NaN and 0,0");
    assert_eq!(r["pick-up outside the network"], 1);
    assert_eq!(r["drop-off tract outside the network"], 1);
    assert_eq!(r["identical pick-up and drop-off place and time"], 1);
    // The portal's text timestamps read as local clock time: 07:15 PM.
    assert!(
        trips
            .iter()
            .any(|t| t.time_s == 19.0 * 3600.0 + 15.0 * 60.0)
    );
    assert!(trips.iter().all(|t| t.seconds.is_some()));
}

#[test]
fn where_the_fleet_is_short_the_papers_ordering_holds() {
    // At 15,000 trips the calibrated Loop needs ~300 vehicles before anyone waits at all
    // (at the paper's 15:1 nobody does); there SAR* < NR < RR over 10 seeds.
    let c = chicago::load(&data(), Day::Friday, chicago::PAPER_DAY_TRIPS, 0).unwrap();
    let spec = EvalSpec {
        trips: 15_000,
        rebalancers: vec![
            RebalancerKind::Nr,
            RebalancerKind::Rr,
            RebalancerKind::SarStar,
        ],
        seeds: 10,
        first_seed: 0,
        sim: Config {
            vehicles: 300,
            ..Config::default()
        },
        rr_max_requests: None,
        objective: fleetrl::metrics::Objective::Pickup,
        lambda: 0.0,
        policy: None,
        dispatcher: fleetrl::dispatch::DispatcherKind::default(),
    };
    let report = eval::evaluate(&c.source, &spec, &|| {}).unwrap();
    let w: Vec<f64> = report.rebalancers.iter().map(|r| r.mean_wait_min).collect();
    println!("{}", report.table());
    assert!(
        w[2] < w[0] && w[0] < w[1],
        "SAR* {} < NR {} < RR {}",
        w[2],
        w[0],
        w[1]
    );
}

#[test]
fn tnp_exports_read_with_their_own_columns() {
    // The City's TNP trips export: text timestamps, *_centroid_* coordinates, tracts given.
    let c = chicago::load(&data(), Day::Friday, 1_000, 0).unwrap();
    let fixture = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/chicago_tnp_loop.csv");
    let (trips, report) =
        import::chicago_trips(&fixture, &c.source.network, &c.tract_node).unwrap();
    assert_eq!((report.rows, report.accepted), (7, 6), "{report}");
    assert_eq!(report.rejected["missing pick-up place"], 1);
    assert_eq!(trips[0].time_s, 15.0 * 3600.0 + 15.0 * 60.0);
    assert_eq!(trips[1].time_s, 23.0 * 3600.0 + 45.0 * 60.0);
    // The row with a pick-up tract and no coordinates starts at that tract's node.
    assert_eq!(trips[5].origin, c.tract_node[&17031081700]);
}
