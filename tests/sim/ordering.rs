//! The paper's ordering of the baselines on the synthetic city: SAR* < NR < RR in mean wait.

use fleetrl::demand::synthetic::NetworkParams;
use fleetrl::eval::{self, EvalSpec, RebalancerKind, SyntheticSource};
use fleetrl::sim::Config;

#[test]
fn sar_star_beats_no_rebalancing_which_beats_random_over_ten_seeds() {
    let source = SyntheticSource::new(NetworkParams::default(), 5, 5, 1500);
    let spec = EvalSpec {
        trips: 1500,
        rebalancers: RebalancerKind::ALL.to_vec(),
        seeds: 10,
        first_seed: 0,
        sim: Config::default(),
        rr_max_requests: None,
        objective: fleetrl::metrics::Objective::Assignment,
        lambda: 0.0,
        policy: None,
        dispatcher: fleetrl::dispatch::DispatcherKind::default(),
    };
    let report = eval::evaluate(&source, &spec, &|| {}).unwrap();
    let wait = |name: &str| {
        report
            .rebalancers
            .iter()
            .find(|r| r.name == name)
            .unwrap()
            .mean_wait_min
    };
    let (nr, rr, sar) = (wait("nr"), wait("rr"), wait("sar-star"));
    println!("{}", report.table());
    assert!(sar < nr, "SAR* {sar} should beat NR {nr}");
    assert!(nr < rr, "NR {nr} should beat RR {rr}");
    assert!(
        nr > 0.1,
        "the default scenario should be busy enough to wait at all: {nr}"
    );
    assert_eq!(report.rebalancers[0].per_seed.len(), 10);
    // Common random numbers: every rebalancer saw the same days. Every request is served, so
    // a seed's km with riders aboard are its trips' own (the synthetic city has one routing
    // profile: a trip's path does not depend on when it is driven): equal across rebalancers
    // only when they ran the same day, and different from seed to seed.
    let per = |r: &eval::RebalancerResult| -> Vec<(u64, usize, i64)> {
        r.per_seed
            .iter()
            .map(|s| {
                assert_eq!(s.report.failed, 0, "{} seed {}", r.name, s.seed);
                (
                    s.seed,
                    s.report.requests,
                    (s.report.km_occupied * 1000.0).round() as i64,
                )
            })
            .collect()
    };
    let days = per(&report.rebalancers[0]);
    assert!(days.iter().all(|&(_, n, _)| n == 1500));
    let seeds: std::collections::BTreeSet<i64> = days.iter().map(|d| d.2).collect();
    assert_eq!(seeds.len(), 10, "each seed is its own day: {days:?}");
    for r in &report.rebalancers {
        assert_eq!(per(r), days, "{} ran other days", r.name);
    }
}

#[test]
fn a_diverting_dispatcher_changes_the_rebalancers_days_and_not_no_rebalancings() {
    let source = SyntheticSource::new(NetworkParams::default(), 5, 5, 1500);
    let run = |divert: bool| {
        let spec = EvalSpec {
            trips: 1500,
            rebalancers: vec![RebalancerKind::Nr, RebalancerKind::SarStar],
            seeds: 3,
            first_seed: 0,
            sim: Config {
                divert_rebalancing: divert,
                ..Config::default()
            },
            rr_max_requests: None,
            objective: fleetrl::metrics::Objective::Pickup,
            lambda: 0.0,
            policy: None,
            dispatcher: fleetrl::dispatch::DispatcherKind::default(),
        };
        eval::evaluate(&source, &spec, &|| {}).unwrap()
    };
    let (paper, divert) = (run(false), run(true));
    let hashes = |r: &eval::RebalancerResult| -> Vec<u64> {
        r.per_seed.iter().map(|s| s.report.trace_hash).collect()
    };
    // NR sends nothing to divert: the same days, event for event.
    assert_eq!(
        hashes(&paper.rebalancers[0]),
        hashes(&divert.rebalancers[0])
    );
    // SAR*'s vehicles are taken by riders on the way, and its days differ.
    let (p, d) = (&paper.rebalancers[1], &divert.rebalancers[1]);
    assert_eq!(p.rebalancing_diverted.mean, 0.0);
    assert!(d.rebalancing_diverted.mean > 0.0);
    assert_ne!(hashes(p), hashes(d));
    // Every rebalancing request ends one way: served, diverted, or expired.
    for s in &d.per_seed {
        let r = &s.report;
        assert_eq!(
            r.rebalancing_issued,
            r.rebalancing_served + r.rebalancing_diverted + r.rebalancing_expired,
            "seed {}",
            s.seed
        );
    }
    // The eval says which dispatcher served.
    let table = divert.table();
    assert!(
        table.contains("rebalancing vehicles diverted to riders"),
        "{table}"
    );
    assert!(table.contains("a rider took on the way"), "{table}");
    assert!(!paper.table().contains("diverted"));
}
