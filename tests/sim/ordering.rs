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
    // Common random numbers: every rebalancer saw the same days.
    let requests: Vec<usize> = report.rebalancers[0]
        .per_seed
        .iter()
        .map(|s| s.report.requests)
        .collect();
    assert!(requests.iter().all(|&n| n == 1500));
}
