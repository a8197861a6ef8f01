//! A shadow run (the simulator as the operator, through the service's snapshot and advice path)
//! reproduces `fleetrl eval`'s KPIs for the same seed, for the policy and the counterfactual.
//! A shadow run has no recorded days, so its policy has no forecast: eval's `rl-no-forecast`.

use super::{Scratch, config, spawn_app};
use fleetrl::eval::{self, EvalSpec, RebalancerKind};
use fleetrl::policy::OnnxPolicy;
use fleetrl::policy::onnx::LearnedRebalancer;
use fleetrl::rebalance::NoRebalance;
use fleetrl::scenario;
use fleetrl::service::config::DispatchModel;
use fleetrl::service::shadow::{self, Demand, Kpis, ShadowSpec};
use fleetrl::service::state::AdviceRules;
use fleetrl::sim::{Config, Simulator};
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
        demand: Demand::Scenario,
        trips: 15_000,
        vehicles: 250,
        seed: 3,
        day: None,
        objective: fleetrl::metrics::Objective::Pickup,
    };
    let rules = AdviceRules {
        max_fraction: 1.0,
        seed: 0,
        interval_s: 3600,
    };
    let paper = DispatchModel::default();
    let shadow = shadow::replay(loaded.source.as_ref(), &spec, &policy, rules, paper).unwrap();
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

    // An operator whose dispatcher diverts rebalancing vehicles (`divert_rebalancing`): the
    // shadow day is eval's `--divert-rebalancing` day, and the policy's differs from the
    // paper's rule (no rebalancing's does not).
    let diverting = DispatchModel {
        divert_rebalancing: true,
        ..DispatchModel::default()
    };
    let shadow = shadow::replay(loaded.source.as_ref(), &spec, &policy, rules, diverting).unwrap();
    assert_eq!(shadow.observation_mismatches, 0);
    let (nr_d, rl_d) = eval_day_served(15_000, 250, 3, true);
    assert_eq!(shadow.counterfactual, nr_d);
    assert_eq!(shadow.policy, rl_d);
    assert_eq!(nr_d, nr);
    assert_ne!(rl_d, rl);
}

/// eval's NR and RL KPIs (without a forecast, as a shadow run has none) for one chicago-loop day.
fn eval_day(trips: usize, vehicles: usize, seed: u64) -> (Kpis, Kpis) {
    eval_day_served(trips, vehicles, seed, false)
}

/// [`eval_day`] with rebalancing vehicles diverted to riders or not.
fn eval_day_served(trips: usize, vehicles: usize, seed: u64, divert: bool) -> (Kpis, Kpis) {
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
            rebalancers: vec![RebalancerKind::Nr, RebalancerKind::RlNoForecast],
            seeds: 1,
            first_seed: seed,
            sim: Config {
                vehicles,
                divert_rebalancing: divert,
                ..Config::default()
            },
            rr_max_requests: None,
            objective: fleetrl::metrics::Objective::Pickup,
            lambda: 0.0,
            policy: Some(policy),
            dispatcher: fleetrl::dispatch::DispatcherKind::default(),
        },
        &|| {},
    )
    .unwrap();
    (
        Kpis::of(
            &eval.rebalancers[0].per_seed[0].report,
            fleetrl::metrics::Objective::Pickup,
        ),
        Kpis::of(
            &eval.rebalancers[1].per_seed[0].report,
            fleetrl::metrics::Objective::Pickup,
        ),
    )
}

fn kpis(v: &serde_json::Value) -> Kpis {
    serde_json::from_value(v.clone()).unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shadow_mode_serves_the_simulator_and_reproduces_eval() {
    let dir = Scratch::new();
    // The simulator as the operator of the running service, as fast as it goes.
    let mut cfg = config(&dir, "live.jsonl");
    cfg.dispatcher = "sim:chicago-loop".into();
    cfg.shadow_speed = 0.0;
    cfg.shadow_trips = Some(15_000);
    cfg.shadow_vehicles = Some(250);
    cfg.seed = 5;
    let app = spawn_app(cfg, None).await;
    let c = app.client.clone();
    let day = c.first_live_day(400).await;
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
    // The simulator's demand is not the operator's: nothing of it is recorded (it grew the
    // recorder to record_capacity, and replays of "recorded" demand would replay simulations).
    assert_eq!(c.metric("fleetrl_recorded_requests_total").await, 0.0);
    app.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shadow_mode_restarted_on_the_same_audit_log_advises_its_days_again() {
    let dir = Scratch::new();
    let mut cfg = config(&dir, "live-restart.jsonl");
    cfg.dispatcher = "sim:chicago-loop".into();
    cfg.shadow_speed = 0.0;
    cfg.shadow_trips = Some(1_500);
    cfg.shadow_vehicles = Some(100);
    cfg.seed = 2;
    let app = spawn_app(cfg.clone(), None).await;
    let first = app.client.first_live_day(400).await;
    assert_eq!(first["status"], "done", "{first}");
    assert_eq!(first["report"]["advice"], 24);
    app.stop().await;
    assert!(
        std::fs::read_to_string(dir.path("live-restart.jsonl"))
            .unwrap()
            .contains("\"issued\""),
        "the first run's advice is in the audit log"
    );

    // The simulator starts its days afresh, so the log's intervals are not these days': the
    // restarted run advises its first day as the first run did, and the day comes out the same.
    let app = spawn_app(cfg, None).await;
    let again = app.client.first_live_day(400).await;
    assert_eq!(again["status"], "done", "{again}");
    assert_eq!(again["report"]["advice"], 24);
    assert_eq!(again["report"]["policy"], first["report"]["policy"]);
    assert_ne!(
        again["report"]["policy"]["pickup_wait_min"],
        again["report"]["counterfactual"]["pickup_wait_min"]
    );
    app.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shadow_mode_on_another_city_takes_its_area_and_refuses_one_that_misses_it() {
    let dir = Scratch::new();
    // sim:manhattan with nothing else set: the scenario's area, not the model's Chicago box.
    let mut cfg = config(&dir, "live-nyc.jsonl");
    cfg.dispatcher = "sim:manhattan".into();
    cfg.shadow_speed = 0.0;
    cfg.shadow_trips = Some(19_979);
    cfg.shadow_vehicles = Some(500);
    let app = spawn_app(cfg.clone(), None).await;
    let c = app.client.clone();
    let (_, area) = c.get("/v1/area").await;
    let area: serde_json::Value = serde_json::from_str(&area).unwrap();
    assert_eq!(area["transfer"], true, "{area}");
    assert!(
        (40.6..40.9).contains(&area["bbox"][0].as_f64().unwrap()),
        "{area}"
    );
    let day = c.first_live_day(600).await;
    assert_eq!(day["status"], "done", "{day}");
    assert_eq!(day["report"]["observation_mismatches"], 0, "{day}");
    assert_eq!(
        c.metric("fleetrl_shadow_observation_mismatches_total")
            .await,
        0.0
    );
    assert!(
        day["report"]["policy"]["rebalancing_issued"]
            .as_u64()
            .unwrap()
            > 0,
        "{day}"
    );
    app.stop().await;

    // The Manhattan fine-tune (models/manhattan.onnx) serves the same city as its own: no
    // transfer, its 30-minute interval, and a day with advice and 0 mismatches.
    let mut own = cfg.clone();
    own.model = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("models/manhattan.onnx");
    own.rebalance_interval = None;
    let app = spawn_app(own, None).await;
    let c = app.client.clone();
    let (_, area) = c.get("/v1/area").await;
    let area: serde_json::Value = serde_json::from_str(&area).unwrap();
    assert_eq!(area["transfer"], false, "{area}");
    let (_, model) = c.get("/v1/model").await;
    let model: serde_json::Value = serde_json::from_str(&model).unwrap();
    assert_eq!(model["rebalance_interval_s"], 1800, "{model}");
    let day = c.first_live_day(600).await;
    assert_eq!(day["status"], "done", "{day}");
    assert_eq!(day["report"]["observation_mismatches"], 0, "{day}");
    assert!(
        day["report"]["policy"]["rebalancing_issued"]
            .as_u64()
            .unwrap()
            > 0,
        "{day}"
    );
    app.stop().await;

    // A configured area that misses the scenario's network is refused at start, by name.
    cfg.bbox = Some(fleetrl::geom::LatLonBox::new(41.86, -87.69, 41.93, -87.60).unwrap());
    let err = match fleetrl::service::start(cfg, false).await {
        Ok(_) => panic!("a Chicago box for sim:manhattan must be refused"),
        Err(e) => fleetrl::error_chain(&e),
    };
    assert!(
        err.contains("does not cover") && err.contains("FLEETRL_BBOX"),
        "{err}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_replay_job_reports_policy_and_counterfactual() {
    let dir = Scratch::new();
    let app = spawn_app(config(&dir, "jobs.jsonl"), None).await;
    let c = app.client.clone();
    let req =
        serde_json::json!({"scenario": "chicago-loop", "trips": 1500, "vehicles": 25, "seed": 2});
    let (st, v) = c.post("/v1/shadow/runs", &req).await;
    assert_eq!(st, 202, "{v}");
    let id = v["id"].as_str().unwrap().to_string();
    assert_eq!(v["status"], "running");
    let run = c.finished_run(&id).await;
    assert_eq!(run["status"], "done", "{run}");
    let (nr, rl) = eval_day(1500, 25, 2);
    assert_eq!(kpis(&run["report"]["policy"]), rl);
    assert_eq!(kpis(&run["report"]["counterfactual"]), nr);
    // The gauges are the live shadow days' (none here): a replay on request leaves them.
    assert_eq!(
        c.metric_or_zero("fleetrl_shadow_kpi{kpi=\"mean_wait_min\",run=\"policy\"}")
            .await,
        0.0
    );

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
    let json = |body: String| -> serde_json::Value {
        serde_json::from_str(&body).unwrap_or(serde_json::Value::String(body))
    };
    let (st, v) = c.get("/v1/shadow/runs/run-99").await;
    let v = json(v);
    assert_eq!(
        (st, v["error"]["code"].as_str()),
        (404, Some("no_such_run"))
    );
    // An id that is not UTF-8 once decoded names no run either, in the same JSON error.
    let (st, v) = c.get("/v1/shadow/runs/%FF").await;
    let v = json(v);
    assert_eq!(
        (st, v["error"]["code"].as_str()),
        (404, Some("no_such_run")),
        "{v}"
    );
    // An empty body replays the model's own scenario at its training size.
    let (st, v) = c.post("/v1/shadow/runs", &serde_json::json!({})).await;
    assert_eq!(st, 202, "{v}");
    assert_eq!(v["spec"]["scenario"], "chicago-loop");
    let run = c.finished_run(v["id"].as_str().unwrap()).await;
    assert_eq!(run["status"], "done", "{run}");
    app.stop().await;
}

/// The operator's day, as its snapshots told it (with destinations), replayed from what the
/// service recorded: the same trips as the scenario's day, so the same KPIs as `fleetrl eval`.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn recorded_demand_replays_the_operators_day() {
    let dir = Scratch::new();
    let mut cfg = config(&dir, "recorded.jsonl");
    cfg.max_body_bytes = 4 << 20;
    cfg.max_vehicles = 1_000;
    cfg.max_requests = 5_000;
    let app = spawn_app(cfg, None).await;
    let c = app.client.clone();
    let (st, v) = c
        .post(
            "/v1/shadow/runs",
            &serde_json::json!({"demand": "recorded"}),
        )
        .await;
    assert_eq!(
        (st, v["error"]["code"].as_str()),
        (422, Some("no_recorded_demand")),
        "{v}"
    );

    // The operator: chicago-loop's day for seed 7, without rebalancing, one snapshot per
    // simulated minute (and one after each rebalance minute's dispatch) over HTTP.
    let url = format!("http://{}/v1/snapshots", app.service.addr);
    let handle = tokio::runtime::Handle::current();
    let posted = tokio::task::spawn_blocking(move || {
        let loaded = scenario::load(
            "chicago-loop",
            &scenario::default_data_dir(),
            scenario::Options::default(),
        )
        .unwrap();
        let day = loaded.source.day(15_000, 7);
        // What the operator's snapshots can show: a request of the day's last minute would
        // join the queue at minute 1440, when the day is over.
        let shown: Vec<_> = day
            .trips()
            .iter()
            .filter(|t| fleetrl::sim::activation_minute(t.time_s) < 1440)
            .copied()
            .collect();
        let shown = fleetrl::demand::Scenario::new(
            "shown",
            std::sync::Arc::clone(&day.network),
            day.grid,
            shown,
        )
        .unwrap();
        let http = reqwest::Client::new();
        let mut posted = 0u64;
        let mut operator = |snap: &fleetrl::service::state::Snapshot| {
            let resp = handle.block_on(http.post(&url).bearer_auth(super::TOKEN).json(snap).send());
            let status = resp.unwrap().status().as_u16();
            assert_eq!(status, 202, "snapshot at {} refused", snap.time);
            posted += 1;
            Ok(shadow::Served::default())
        };
        let sim = Config {
            vehicles: 250,
            seed: 7,
            ..Config::default()
        };
        shadow::simulate_day(
            &day,
            sim,
            fleetrl::dispatch::DispatcherKind::default(),
            shadow::DAY_START,
            &mut operator,
            &mut || true,
            &mut |_| {},
        )
        .unwrap()
        .unwrap();
        (posted, shown)
    })
    .await
    .unwrap();
    let (posted, shown) = posted;
    assert_eq!(posted, 1440 + 24);
    let seen = shown.trips().len();
    assert!(seen > 14_950, "{seen} requests shown");
    assert_eq!(
        c.metric("fleetrl_recorded_requests_total").await,
        seen as f64,
        "every request shown is recorded once"
    );

    let req = serde_json::json!({"demand": "recorded", "day": "2026-01-01", "seed": 7});
    let (st, v) = c.post("/v1/shadow/runs", &req).await;
    assert_eq!(st, 202, "{v}");
    assert_eq!(v["spec"]["scenario"], "chicago-loop", "the model's network");
    assert_eq!(v["spec"]["trips"], seen);
    assert_eq!(
        v["spec"]["vehicles"], 250,
        "the fleet the snapshots reported"
    );
    let run = c.finished_run(v["id"].as_str().unwrap()).await;
    assert_eq!(run["status"], "done", "{run}");
    assert_eq!(run["recorded"]["requests"], seen);
    assert_eq!(run["recorded"]["replayed"], seen);
    assert_eq!(run["recorded"]["skipped"], serde_json::json!({}));
    // The same trips, the same fleet, the same seed: the same KPIs, with and without advice.
    let model = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/policy.onnx");
    let policy = Arc::new(OnnxPolicy::load(&model, None).unwrap());
    let sim = Config {
        vehicles: 250,
        seed: 7,
        ..Config::default()
    };
    let nr = Simulator::new(&shown, sim.clone())
        .unwrap()
        .run(&mut NoRebalance)
        .unwrap();
    let rl = Simulator::new(&shown, sim)
        .unwrap()
        .run(&mut LearnedRebalancer::new(policy))
        .unwrap();
    // Everything the dispatcher decides is the same; the rider's wait agrees to 1e-5 relative
    // (the recorded request times come back through Unix seconds and the recorder's day).
    for (side, want) in [("counterfactual", &nr), ("policy", &rl)] {
        let got = kpis(&run["report"][side]);
        let want = Kpis::of(want, fleetrl::metrics::Objective::Pickup);
        assert_eq!(
            (
                got.requests,
                got.served,
                got.mean_wait_min,
                got.rebalancing_issued
            ),
            (
                want.requests,
                want.served,
                want.mean_wait_min,
                want.rebalancing_issued
            ),
            "{side}"
        );
        assert_eq!(got.empty_km_share, want.empty_km_share, "{side}");
        assert!(
            (got.pickup_wait_min - want.pickup_wait_min).abs() < 1e-5 * want.pickup_wait_min,
            "{side}: {got:?} against {want:?}"
        );
    }
    assert!(rl.rebalancing_issued > 0);
    app.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn recorded_demand_counts_what_it_cannot_replay_and_refuses_bad_runs() {
    let dir = Scratch::new();
    let app = spawn_app(config(&dir, "recorded-bad.jsonl"), None).await;
    let c = app.client.clone();
    let t = super::T0;
    let vehicle = serde_json::json!({"id": "v1", "lat": 41.88, "lon": -87.63, "status": "free", "capacity": 4});
    let a = serde_json::json!({"id": "a", "lat": 41.88, "lon": -87.63, "passengers": 1,
        "requested_at": t - 20.0, "destination": {"lat": 41.90, "lon": -87.65}});
    let b = serde_json::json!({"id": "b", "lat": 41.88, "lon": -87.64, "passengers": 2,
        "requested_at": t - 10.0});
    let far = serde_json::json!({"id": "c", "lat": 41.88, "lon": -87.62, "passengers": 1,
        "requested_at": t - 5.0, "destination": {"lat": 40.0, "lon": -88.5}});
    let six = serde_json::json!({"id": "e", "lat": 41.88, "lon": -87.62, "passengers": 6,
        "requested_at": t - 5.0, "destination": {"lat": 41.90, "lon": -87.65}});
    let bad = serde_json::json!({"id": "d", "lat": 41.88, "lon": -87.62, "passengers": 1,
        "requested_at": t - 5.0, "destination": {"lat": 95.0, "lon": -87.6}});
    let snap = |time: f64, requests: Vec<&serde_json::Value>| serde_json::json!({"time": time, "vehicles": [vehicle], "requests": requests});
    let (st, v) = c.post("/v1/snapshots", &snap(t, vec![&a, &bad])).await;
    assert_eq!(
        (st, v["error"]["code"].as_str()),
        (422, Some("invalid_coordinates")),
        "{v}"
    );
    assert!(
        v["error"]["message"]
            .as_str()
            .unwrap()
            .contains("destination"),
        "{v}"
    );
    let (st, _) = c.post("/v1/snapshots", &snap(t, vec![&a, &b])).await;
    assert_eq!(st, 202);
    let (st, _) = c
        .post("/v1/snapshots", &snap(t + 60.0, vec![&a, &far, &six]))
        .await;
    assert_eq!(st, 202);
    assert_eq!(c.metric("fleetrl_recorded_requests_total").await, 4.0);

    for (body, code) in [
        (
            serde_json::json!({"demand": "recorded", "trips": 10}),
            "invalid_field",
        ),
        (
            serde_json::json!({"demand": "recorded", "day": "2025-02-30"}),
            "invalid_field",
        ),
        (
            serde_json::json!({"demand": "recorded", "day": "2025-12-14"}),
            "no_recorded_demand",
        ),
        (
            serde_json::json!({"demand": "recorded", "scenario": "atlantis"}),
            "unknown_scenario",
        ),
        (serde_json::json!({"demand": "elsewhere"}), "invalid_field"),
        (
            serde_json::json!({"scenario": "chicago-loop", "day": "2025-12-13"}),
            "invalid_field",
        ),
        (serde_json::json!({"trips": 0}), "invalid_field"),
    ] {
        let (st, v) = c.post("/v1/shadow/runs", &body).await;
        assert_eq!(
            (st, v["error"]["code"].as_str()),
            (422, Some(code)),
            "{body}: {v}"
        );
    }

    // T0 is 2025-12-13T08:00Z; the latest recorded day is the default.
    let (st, v) = c
        .post(
            "/v1/shadow/runs",
            &serde_json::json!({"demand": "recorded", "vehicles": 3}),
        )
        .await;
    assert_eq!(st, 202, "{v}");
    assert_eq!(v["spec"]["day"], "2025-12-13");
    let run = c.finished_run(v["id"].as_str().unwrap()).await;
    assert_eq!(run["status"], "done", "{run}");
    assert_eq!(
        run["recorded"],
        serde_json::json!({"day": "2025-12-13", "requests": 4, "replayed": 1,
            "skipped": {"no_destination": 1, "outside_area": 1, "too_many_passengers": 1},
            "fleet": 1, "evicted": 0, "in_progress": true})
    );
    assert_eq!(run["report"]["counterfactual"]["requests"], 1);
    assert_eq!(run["report"]["counterfactual"]["served"], 1);
    app.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn recorded_demand_survives_a_restart_through_the_record_log() {
    let dir = Scratch::new();
    let log = dir.path("record.jsonl");
    let mut cfg = config(&dir, "restart.jsonl");
    cfg.record_log = Some(log.clone());
    let t = super::T0;
    let app = spawn_app(cfg.clone(), None).await;
    let c = app.client.clone();
    for k in 0..3 {
        let time = t + 60.0 * k as f64;
        let requests: Vec<serde_json::Value> = (0..4)
            .map(|i| {
                serde_json::json!({"id": format!("q{k}-{i}"), "lat": 41.87 + 0.01 * i as f64,
                    "lon": -87.65, "passengers": 1, "requested_at": time - 5.0,
                    "destination": {"lat": 41.91, "lon": -87.62}})
            })
            .collect();
        let vehicles: Vec<serde_json::Value> = (0..5 + k)
            .map(|i| {
                serde_json::json!({"id": format!("v{i}"), "lat": 41.88, "lon": -87.63,
                "status": "free", "capacity": 4})
            })
            .collect();
        let body = serde_json::json!({"time": time, "vehicles": vehicles, "requests": requests});
        assert_eq!(c.post("/v1/snapshots", &body).await.0, 202);
    }
    let req = serde_json::json!({"demand": "recorded"});
    let (_, v) = c.post("/v1/shadow/runs", &req).await;
    let before = c.finished_run(v["id"].as_str().unwrap()).await;
    assert_eq!(before["status"], "done", "{before}");
    app.stop().await;

    let app = spawn_app(cfg, None).await;
    let c = app.client.clone();
    assert_eq!(
        c.metric("fleetrl_record_log_skipped_lines_total").await,
        0.0
    );
    let (_, v) = c.post("/v1/shadow/runs", &req).await;
    let after = c.finished_run(v["id"].as_str().unwrap()).await;
    assert_eq!(after["status"], "done", "{after}");
    assert_eq!(after["recorded"]["requests"], 12);
    assert_eq!(after["recorded"]["fleet"], 7);
    assert_eq!(after["recorded"], before["recorded"]);
    assert_eq!(
        after["report"]["counterfactual"],
        before["report"]["counterfactual"]
    );
    app.stop().await;
}
