//! A shadow run (the simulator as the operator, through the service's snapshot and advice path)
//! reproduces `fleetrl eval`'s KPIs for the same seed, for the policy and the counterfactual.

use fleetrl::eval::{self, EvalSpec, RebalancerKind};
use fleetrl::policy::OnnxPolicy;
use fleetrl::scenario;
use fleetrl::service::shadow::{self, Kpis, ShadowSpec};
use fleetrl::service::state::AdviceRules;
use fleetrl::sim::Config;
use std::path::Path;
use std::sync::Arc;

#[test]
fn a_shadow_run_on_chicago_reproduces_eval_for_the_same_seed() {
    let model = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/policy.onnx");
    let policy = Arc::new(OnnxPolicy::load(&model, None).expect("ORT_DYLIB_PATH"));
    let loaded = scenario::load(
        "chicago-loop",
        &scenario::default_data_dir(),
        scenario::Options::default(),
    )
    .unwrap();
    let spec = ShadowSpec {
        scenario: "chicago-loop".into(),
        trips: 15_000,
        vehicles: 250,
        seed: 3,
    };
    let rules = AdviceRules {
        max_fraction: 1.0,
        seed: 0,
        interval_s: 3600,
    };
    let shadow = shadow::replay(loaded.source.as_ref(), &spec, &policy, rules).unwrap();
    assert_eq!(
        shadow.observation_mismatches, 0,
        "the service saw what the simulator saw"
    );
    assert_eq!(shadow.advice, 24);
    assert_eq!(shadow.snapshots, 1440 + 24);

    let (nr, rl) = eval_day(15_000, 250, 3);
    assert_eq!(shadow.counterfactual, nr);
    assert_eq!(shadow.policy, rl);
    assert!(rl.rebalancing_issued > 0);
    assert_ne!(
        shadow.policy.mean_wait_min,
        shadow.counterfactual.mean_wait_min
    );
}

/// eval's NR and RL KPIs for one chicago-loop day.
fn eval_day(trips: usize, vehicles: usize, seed: u64) -> (Kpis, Kpis) {
    let model = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/policy.onnx");
    let policy = Arc::new(OnnxPolicy::load(&model, None).unwrap());
    let loaded = scenario::load(
        "chicago-loop",
        &scenario::default_data_dir(),
        scenario::Options::default(),
    )
    .unwrap();
    let eval = eval::evaluate(
        loaded.source.as_ref(),
        &EvalSpec {
            trips,
            rebalancers: vec![RebalancerKind::Nr, RebalancerKind::Rl],
            seeds: 1,
            first_seed: seed,
            sim: Config {
                vehicles,
                ..Config::default()
            },
            rr_max_requests: None,
            lambda: 0.0,
            policy: Some(policy),
        },
        &|| {},
    )
    .unwrap();
    (
        Kpis::of(&eval.rebalancers[0].per_seed[0].report),
        Kpis::of(&eval.rebalancers[1].per_seed[0].report),
    )
}

fn kpis(v: &serde_json::Value) -> Kpis {
    serde_json::from_value(v.clone()).unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shadow_mode_serves_the_simulator_and_reproduces_eval() {
    // The simulator as the operator of the running service, as fast as it goes.
    let mut cfg = super::config(None, "live.jsonl");
    cfg.dispatcher = "sim:chicago-loop".into();
    cfg.shadow_speed = 0.0;
    cfg.shadow_trips = Some(15_000);
    cfg.shadow_vehicles = Some(250);
    cfg.seed = 5;
    let s = fleetrl::service::start(cfg, false).await.unwrap();
    let c = super::Client::new(&s);
    let mut day = serde_json::Value::Null;
    for _ in 0..400 {
        let (st, body) = c.get("/v1/shadow/runs/live-0").await;
        if st == 200 {
            day = serde_json::from_str(&body).unwrap();
            break;
        }
        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    }
    assert_eq!(day["status"], "done", "{day}");
    assert_eq!(day["report"]["observation_mismatches"], 0);
    assert_eq!(day["report"]["advice"], 24);
    let (nr, rl) = eval_day(15_000, 250, 5);
    assert_eq!(kpis(&day["report"]["policy"]), rl);
    assert_eq!(kpis(&day["report"]["counterfactual"]), nr);
    // Through the service: advice issued by the loop, snapshots counted, KPIs exported.
    assert!(c.metric("fleetrl_advice_total{source=\"loop\"}").await >= 24.0);
    assert!(
        c.metric("fleetrl_snapshots_total{result=\"accepted\"}")
            .await
            >= 1464.0
    );
    let wait = c
        .metric("fleetrl_shadow_kpi{kpi=\"mean_wait_min\",run=\"policy\"}")
        .await;
    assert!(wait > 0.0);
    s.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_replay_job_reports_policy_and_counterfactual() {
    let s = fleetrl::service::start(super::config(None, "jobs.jsonl"), false)
        .await
        .unwrap();
    let c = super::Client::new(&s);
    let req =
        serde_json::json!({"scenario": "chicago-loop", "trips": 1500, "vehicles": 25, "seed": 2});
    let (st, v) = c.post("/v1/shadow/runs", &req).await;
    assert_eq!(st, 202, "{v}");
    let id = v["id"].as_str().unwrap().to_string();
    assert_eq!(v["status"], "running");
    let mut run = serde_json::Value::Null;
    for _ in 0..400 {
        let (_, body) = c.get(&format!("/v1/shadow/runs/{id}")).await;
        run = serde_json::from_str(&body).unwrap();
        if run["status"] != "running" {
            break;
        }
        tokio::time::sleep(std::time::Duration::from_millis(25)).await;
    }
    assert_eq!(run["status"], "done", "{run}");
    let (nr, rl) = eval_day(1500, 25, 2);
    assert_eq!(kpis(&run["report"]["policy"]), rl);
    assert_eq!(kpis(&run["report"]["counterfactual"]), nr);

    let (st, v) = c
        .post(
            "/v1/shadow/runs",
            &serde_json::json!({"scenario": "atlantis"}),
        )
        .await;
    assert_eq!(
        (st, v["error"]["code"].as_str()),
        (422, Some("unknown_scenario"))
    );
    let (st, v) = c
        .post(
            "/v1/shadow/runs",
            &serde_json::json!({"scenario": "chicago-loop", "vehicles": 0}),
        )
        .await;
    assert_eq!(
        (st, v["error"]["code"].as_str()),
        (422, Some("invalid_field"))
    );
    let (st, _) = c.get("/v1/shadow/runs/run-99").await;
    assert_eq!(st, 404);
    s.stop().await.unwrap();
}
