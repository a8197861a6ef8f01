//! `rebalancer = ...`: the service serves a heuristic in the policy's place (an A/B arm, a
//! fallback), reported in `GET /v1/model`, the metrics, the advice and the audit log.

use super::{Scratch, T0, advice_total as total, config, snapshot, spawn_app};
use fleetrl::service::config::Rebalancer;
use serde_json::Value;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_rebalancer_is_served_and_reported() {
    let dir = Scratch::new();
    const DAY: f64 = 86_400.0;
    for kind in [
        Rebalancer::PlusOne,
        Rebalancer::TSar,
        Rebalancer::Mcf,
        Rebalancer::None,
    ] {
        let name = kind.name();
        let audit = format!("rebalancer-{name}.jsonl");
        let mut cfg = config(&dir, &audit);
        cfg.rebalancer = kind;
        let app = spawn_app(cfg, None).await;
        let c = app.client.clone();
        let (_, model) = c.get("/v1/model").await;
        let model: Value = serde_json::from_str(&model).unwrap();
        assert_eq!(model["rebalancer"], name);
        assert_eq!(
            c.metric(&format!("fleetrl_rebalancer_info{{rebalancer=\"{name}\"}}"))
                .await,
            1.0
        );
        // On demand, before any recorded day: +1 asks for one vehicle per waiting request (30
        // of 40 free), the forecast-based ones and none for nothing.
        let (st, v) = c.post("/v1/advice", &snapshot(T0, 60, 30)).await;
        assert_eq!(st, 200, "{name}: {v}");
        assert_eq!(v["rebalancer"], name, "{v}");
        let want = if kind == Rebalancer::PlusOne { 30 } else { 0 };
        assert_eq!(total(&v), want, "{name}: {v}");
        assert_eq!(v["requests"].as_array().unwrap().len() as u64, want);

        // Day 1 is recorded (45 requests in 09:00-10:00); day 2's 09:00 advice has a forecast.
        for (t, m) in [(T0, 5), (T0 + 4200.0, 40), (T0 + 7200.0, 5)] {
            let (st, v) = c.post("/v1/snapshots", &snapshot(t, 60, m)).await;
            assert_eq!(st, 202, "{v}");
        }
        c.post("/v1/snapshots", &snapshot(T0 + DAY, 60, 5)).await;
        let (_, v) = c
            .post("/v1/snapshots", &snapshot(T0 + DAY + 3600.0, 60, 4))
            .await;
        assert!(v["advice_id"].is_string(), "{name}: {v}");
        let (_, latest) = c.get("/v1/advice/latest").await;
        let latest: Value = serde_json::from_str(&latest).unwrap();
        assert_eq!(latest["rebalancer"], name);
        assert_eq!(latest["model"], name);
        let free = latest["free_vehicles"].as_u64().unwrap();
        match kind {
            Rebalancer::PlusOne => assert!(total(&latest) > 0, "{latest}"),
            Rebalancer::TSar | Rebalancer::Mcf => {
                assert!(
                    (1..=free).contains(&total(&latest)),
                    "{name} with a recorded day: {latest}"
                )
            }
            _ => assert_eq!(total(&latest), 0, "{latest}"),
        }
        app.stop().await;
        let issued: Vec<Value> = dir
            .jsonl(&audit)
            .into_iter()
            .filter(|l| l["event"] == "issued")
            .collect();
        assert!(issued.len() >= 3, "{issued:?}");
        assert!(issued.iter().all(|l| l["rebalancer"] == name), "{issued:?}");
    }
}

#[test]
fn the_rebalancer_comes_from_the_environment_and_a_bad_one_is_refused() {
    let env = |v: &'static str| move |k: &str| (k == "FLEETRL_REBALANCER").then(|| v.to_string());
    let cfg = fleetrl::service::config::Config::load(None, env("mcf")).unwrap();
    assert_eq!(cfg.rebalancer, Rebalancer::Mcf);
    let err = fleetrl::service::config::Config::load(None, env("magic"))
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("FLEETRL_REBALANCER") && err.contains("plus-one, t-sar, mcf, none"),
        "{err}"
    );
}

/// A snapshot in Manhattan at `time`: 30 vehicles (every third occupied) and the requests of
/// the 10 minutes before it, with destinations, at points spread over Midtown and Downtown.
fn manhattan(time: f64) -> Value {
    let at = |k: u64| {
        let h = k.wrapping_mul(0x9E37_79B9_7F4A_7C15) >> 11;
        (
            40.71 + 0.08 * (h % 1000) as f64 / 1000.0,
            -74.00 + 0.04 * (h / 1000 % 1000) as f64 / 1000.0,
        )
    };
    let vehicles: Vec<Value> = (0..30u64)
        .map(|i| {
            let (lat, lon) = at(i + 7);
            serde_json::json!({"id": format!("v{i}"), "lat": lat, "lon": lon,
                "status": if i % 3 == 0 { "occupied" } else { "free" }, "capacity": 4})
        })
        .collect();
    let requests: Vec<Value> = (0..12u64)
        .map(|i| {
            let k = time as u64 / 60 + i;
            let ((lat, lon), (dlat, dlon)) = (at(k), at(k + 500));
            serde_json::json!({"id": format!("r{time}-{i}"), "lat": lat, "lon": lon,
                "passengers": 1, "requested_at": time - 50.0 * i as f64,
                "destination": {"lat": dlat, "lon": dlon}})
        })
        .collect();
    serde_json::json!({"time": time, "vehicles": vehicles, "requests": requests})
}

/// The service on Manhattan: its box, and its road network (what `auto`'s replays and
/// `rl-lookahead`'s copies run on).
fn on_manhattan(cfg: &mut fleetrl::service::config::Config) {
    cfg.bbox = Some(fleetrl::geom::LatLonBox::try_from([40.70, -74.02, 40.88, -73.91]).unwrap());
    cfg.network = Some(
        std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("data/manhattan/manhattan_network.json"),
    );
}

/// The candidates of an `auto` choice in `GET /v1/model`, in its scores' order.
fn candidates(chosen: &Value) -> Vec<&str> {
    chosen["scores"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s[0].as_str().unwrap())
        .collect()
}

/// The service's rebalancer for eval's name of a choice.
fn served_as(picked: &str) -> &str {
    match picked {
        "nr" => "none",
        "rl-no-forecast" => "rl",
        p => p,
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn auto_chooses_on_the_recorded_day_and_serves_its_choice() {
    const DAY: f64 = 86_400.0;
    let dir = Scratch::new();
    let mut cfg = config(&dir, "auto.jsonl");
    cfg.rebalancer = Rebalancer::Auto;
    // Random weights: the choice is the test's, not the shipped file's.
    cfg.model =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/onnx/tiny_5x5.onnx");
    on_manhattan(&mut cfg);
    let app = spawn_app(cfg, None).await;
    let c = app.client.clone();
    let model = |body: String| serde_json::from_str::<Value>(&body).unwrap();
    let (_, m) = c.get("/v1/model").await;
    let m = model(m);
    assert_eq!(m["rebalancer"], "auto");
    // Before a recorded day: the policy serves.
    assert_eq!(m["auto"]["serving"], "rl", "{m}");
    assert!(m["auto"]["chosen"].is_null(), "{m}");
    // `GET /v1/model` until the choice on `date` (so far, or once over) is there and no
    // other runs (or one failed).
    let chosen_on = |date: &'static str, so_far: bool| {
        let c = c.clone();
        async move {
            let mut m = Value::Null;
            for _ in 0..1200 {
                let (_, body) = c.get("/v1/model").await;
                m = serde_json::from_str::<Value>(&body).unwrap();
                let chosen = &m["auto"]["chosen"];
                if (chosen["day"] == date
                    && chosen["so_far"] == so_far
                    && m["auto"]["running"] == false)
                    || !m["auto"]["error"].is_null()
                {
                    break;
                }
                tokio::time::sleep(std::time::Duration::from_millis(50)).await;
            }
            m
        }
    };
    // Day 1, 08:00-12:00: a snapshot every 10 minutes, 12 new requests each. No day is
    // recorded yet: 3 h after its first request, the choice is on its requests so far, among
    // what needs no other day.
    for k in 0..24 {
        let (st, v) = c
            .post("/v1/snapshots", &manhattan(T0 + 600.0 * k as f64))
            .await;
        assert_eq!(st, 202, "{v}");
        if k == 17 {
            // 10:50: no choice was started at 09:00 or 10:00 (none is running or failed).
            let (_, m) = c.get("/v1/model").await;
            let m = model(m);
            assert!(m["auto"]["chosen"].is_null(), "before 3 h: {m}");
            assert_eq!(m["auto"]["running"], false, "{m}");
            assert!(m["auto"]["error"].is_null(), "{m}");
        }
    }
    let m = chosen_on("2025-12-13", true).await;
    assert!(m["auto"]["error"].is_null(), "{m}");
    let chosen = &m["auto"]["chosen"];
    assert_eq!(
        candidates(chosen),
        ["rl-no-forecast", "plus-one", "nr"],
        "{m}"
    );
    // 11:00's interval chose on the requests of 07:50 to 11:00 with a destination in the area.
    let trips = chosen["trips"].as_u64().unwrap();
    assert!((12 * 18..=12 * 19).contains(&trips), "{m}");
    let serving = served_as(chosen["picked"].as_str().unwrap());
    assert_eq!(m["auto"]["serving"], serving, "{m}");
    // Day 2's first interval is decided by the choice so far and starts the choice on day 1,
    // over.
    let (_, v) = c.post("/v1/snapshots", &manhattan(T0 + DAY)).await;
    assert!(v["advice_id"].is_string(), "{v}");
    let m = chosen_on("2025-12-13", false).await;
    assert_eq!(m["auto"]["chosen"]["days"], 1, "{m}");
    // Day 2 is recorded as day 1 was; day 3's first interval chooses on both, pooled.
    for k in 1..24 {
        c.post("/v1/snapshots", &manhattan(T0 + DAY + 600.0 * k as f64))
            .await;
    }
    let (_, v) = c.post("/v1/snapshots", &manhattan(T0 + 2.0 * DAY)).await;
    assert!(v["advice_id"].is_string(), "{v}");
    let m = chosen_on("2025-12-14", false).await;
    assert_eq!(m["auto"]["chosen"]["days"], 2, "{m}");
    let chosen = &m["auto"]["chosen"];
    assert!(m["auto"]["error"].is_null(), "{m}");
    assert_eq!(chosen["vehicles"], 30, "{m}");
    // Every recorded request has a destination inside the area: 288 a day.
    assert_eq!(chosen["trips"], 24 * 12, "{m}");
    assert_eq!(
        candidates(chosen),
        ["rl", "plus-one", "t-sar", "mcf", "nr"],
        "{m}"
    );
    assert_eq!(chosen["filled_scores"].as_array().unwrap().len(), 5, "{m}");
    assert!(chosen["replays"].as_u64().unwrap() >= 2, "{m}");
    let serving = m["auto"]["serving"].as_str().unwrap().to_string();
    assert_eq!(
        serving,
        served_as(chosen["picked"].as_str().unwrap()),
        "{m}"
    );
    assert_eq!(
        c.metric(&format!("fleetrl_auto_choice{{rebalancer=\"{serving}\"}}"))
            .await,
        1.0
    );
    // The next interval's advice comes from the choice.
    let (_, v) = c
        .post("/v1/snapshots", &manhattan(T0 + 2.0 * DAY + 3600.0))
        .await;
    assert!(v["advice_id"].is_string(), "{v}");
    let (_, latest) = c.get("/v1/advice/latest").await;
    let latest: Value = serde_json::from_str(&latest).unwrap();
    assert_eq!(latest["rebalancer"], serving.as_str(), "{latest}");
    app.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn auto_replays_the_day_with_the_operators_dispatcher() {
    let dir = Scratch::new();
    let serve = |divert: bool| {
        let log = if divert {
            "divert.jsonl"
        } else {
            "paper.jsonl"
        };
        let mut cfg = config(&dir, log);
        cfg.rebalancer = Rebalancer::Auto;
        cfg.divert_rebalancing = divert;
        cfg.model = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("tests/fixtures/onnx/tiny_5x5.onnx");
        on_manhattan(&mut cfg);
        spawn_app(cfg, None)
    };
    let (paper, divert) = (serve(false).await, serve(true).await);
    // The same morning to both; 3 h after its first request each chooses on it so far.
    let mut chosen = Vec::new();
    for app in [&paper, &divert] {
        let c = app.client.clone();
        for k in 0..19 {
            let (st, v) = c
                .post("/v1/snapshots", &manhattan(T0 + 600.0 * k as f64))
                .await;
            assert_eq!(st, 202, "{v}");
        }
        let mut m = Value::Null;
        for _ in 0..1200 {
            let (_, body) = c.get("/v1/model").await;
            m = serde_json::from_str::<Value>(&body).unwrap();
            if (!m["auto"]["chosen"].is_null() && m["auto"]["running"] == false)
                || !m["auto"]["error"].is_null()
            {
                break;
            }
            tokio::time::sleep(std::time::Duration::from_millis(50)).await;
        }
        assert!(m["auto"]["error"].is_null(), "{m}");
        chosen.push(m["auto"]["chosen"].clone());
    }
    // The same requests and fleet, replayed under each dispatcher: NR's replays are the same
    // (it sends nothing to divert), the rebalancers' are not.
    let scores = |c: &Value| -> Vec<(String, f64)> {
        let s = c["scores"].as_array().unwrap();
        s.iter()
            .map(|x| (x[0].as_str().unwrap().to_string(), x[1].as_f64().unwrap()))
            .collect()
    };
    let (a, b) = (scores(&chosen[0]), scores(&chosen[1]));
    assert_eq!(chosen[0]["trips"], chosen[1]["trips"]);
    assert_eq!(a.last(), b.last(), "nr: {a:?} {b:?}");
    assert_ne!(a[..a.len() - 1], b[..b.len() - 1], "{a:?} {b:?}");
    paper.stop().await;
    divert.stop().await;
}

/// Under a dispatcher that diverts rebalancing vehicles (`divert_rebalancing`), a move keeps
/// its vehicle in service: the policy may ask for up to the expected requests where they are
/// more than the free vehicles, and `max_fraction` caps a fraction of those.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_diverting_dispatcher_is_asked_for_up_to_the_expected_requests() {
    let dir = Scratch::new();
    let serve = |divert: bool, max_fraction: f64| {
        let mut cfg = config(&dir, &format!("ceiling-{divert}-{max_fraction}.jsonl"));
        cfg.divert_rebalancing = divert;
        cfg.max_fraction = max_fraction;
        spawn_app(cfg, None)
    };
    let (paper, divert, half) = (
        serve(false, 1.0).await,
        serve(true, 1.0).await,
        serve(true, 0.5).await,
    );
    // 6 vehicles, 4 of them free, and 40 riders waiting: the policy's count, at least half the
    // expected requests, is more than the free vehicles.
    let ask = snapshot(T0, 6, 40);
    let mut totals = Vec::new();
    for (app, standing) in [(&paper, false), (&divert, true), (&half, true)] {
        let (st, v) = app.client.post("/v1/advice", &ask).await;
        assert_eq!(st, 200, "{v}");
        assert_eq!(v["free_vehicles"], 4, "{v}");
        assert_eq!(v["requests"].as_array().unwrap().len() as u64, total(&v));
        assert_eq!(v["standing"], standing, "{v}");
        totals.push(total(&v));
    }
    assert_eq!(totals[0], 4, "the paper's rule: the free vehicles");
    assert!((20..=40).contains(&totals[1]), "{totals:?}");
    assert!(totals[2] <= 20 && totals[2] > 4, "{totals:?}");
    for app in [paper, divert, half] {
        app.stop().await;
    }
}

/// Where the recorded day's riders all leave one corner of the area for the other, the
/// vehicles that free up through the interval do so where the next riders are not: the policy
/// may ask for up to the expected requests, which stand until a vehicle frees up. Where the
/// same riders come back to where they leave, it asks for at most the free vehicles (the
/// paper's rule).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_one_way_recorded_day_lets_the_policys_requests_stand() {
    const DAY: f64 = 86_400.0;
    let dir = Scratch::new();
    let (south_west, north_east) = ((41.870, -87.680), (41.920, -87.610));
    let mut totals = Vec::new();
    for one_way in [false, true] {
        let app = spawn_app(config(&dir, &format!("one-way-{one_way}.jsonl")), None).await;
        // Day 1: 40 riders from the south-west corner in the hour's first 40 minutes.
        let to = if one_way { north_east } else { south_west };
        let mut day1 = snapshot(T0 + 2400.0, 6, 0);
        day1["requests"] = (0..40)
            .map(|i| {
                serde_json::json!({"id": format!("d1-{i}"), "lat": south_west.0,
                    "lon": south_west.1, "passengers": 1,
                    "requested_at": T0 + 60.0 * i as f64,
                    "destination": {"lat": to.0, "lon": to.1}})
            })
            .collect();
        let (st, v) = app.client.post("/v1/snapshots", &day1).await;
        assert_eq!(st, 202, "{v}");
        // Day 2, the same hour: 6 vehicles, 4 of them free, and 40 riders waiting.
        let (st, v) = app
            .client
            .post("/v1/advice", &snapshot(T0 + DAY, 6, 40))
            .await;
        assert_eq!(st, 200, "{v}");
        assert_eq!(v["free_vehicles"], 4, "{v}");
        assert_eq!(v["requests"].as_array().unwrap().len() as u64, total(&v));
        // The advice says whether its requests may stand.
        assert_eq!(v["standing"], one_way, "{v}");
        totals.push(total(&v));
        app.stop().await;
    }
    assert_eq!(totals[0], 4, "trips that come back: the free vehicles");
    assert!((5..=40).contains(&totals[1]), "{totals:?}");
}

/// [`manhattan`]'s snapshot with two vehicles in three busy (`free_at` where they free up,
/// when `free_at`), or with every vehicle free.
fn busy_manhattan(time: f64, busy: bool, free_at: bool) -> Value {
    let mut s = manhattan(time);
    for (i, v) in s["vehicles"].as_array_mut().unwrap().iter_mut().enumerate() {
        let status = match (busy, i % 3) {
            (false, _) | (true, 0) => "free",
            (true, 1) => "occupied",
            (true, _) => "to_pickup",
        };
        v["status"] = status.into();
        if status != "free" && free_at {
            let (lat, lon) = (v["lat"].as_f64().unwrap(), v["lon"].as_f64().unwrap());
            v["free_at"] = serde_json::json!({"lat": lat + 0.01, "lon": lon - 0.005});
            if i % 2 == 0 {
                v["free_at_time"] = (time + 300.0 + 20.0 * i as f64).into();
            }
        }
    }
    s
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn rl_lookahead_checks_a_busy_fleets_advice_on_the_recorded_days() {
    const DAY: f64 = 86_400.0;
    let dir = Scratch::new();
    let mut cfg = config(&dir, "lookahead.jsonl");
    cfg.rebalancer = Rebalancer::RlLookahead;
    on_manhattan(&mut cfg);
    let app = spawn_app(cfg, None).await;
    let c = app.client.clone();
    let (_, m) = c.get("/v1/model").await;
    let m: Value = serde_json::from_str(&m).unwrap();
    assert_eq!(m["rebalancer"], "rl-lookahead");
    assert!(m["lookahead"].is_null(), "no decision yet: {m}");
    let outcome = async |c: &super::Client| {
        let (_, m) = c.get("/v1/model").await;
        let m: Value = serde_json::from_str(&m).unwrap();
        m["lookahead"]["outcome"].as_str().unwrap().to_string()
    };
    let latest = async |c: &super::Client| {
        let (_, v) = c.get("/v1/advice/latest").await;
        serde_json::from_str::<Value>(&v).unwrap()
    };
    // Day 1, 07:00 to 11:00, a busy fleet: no recorded day to draw riders from yet.
    for k in 0..24 {
        let (st, v) = c
            .post(
                "/v1/snapshots",
                &busy_manhattan(T0 + 600.0 * k as f64, true, true),
            )
            .await;
        assert_eq!(st, 202, "{v}");
    }
    let no_history = c
        .metric("fleetrl_lookahead_decisions_total{outcome=\"no_history\"}")
        .await;
    assert!(no_history >= 1.0, "{no_history}");
    // Day 2: each decision of a busy fleet is checked on day 1's riders; every other one has
    // no rider waiting.
    let mut outcomes = Vec::new();
    for k in 0..4 {
        let mut snap = busy_manhattan(T0 + DAY + 3600.0 * k as f64, true, true);
        if k % 2 == 1 {
            snap["requests"] = serde_json::json!([]);
        }
        let (_, v) = c.post("/v1/snapshots", &snap).await;
        assert!(v["advice_id"].is_string(), "{v}");
        let advice = latest(&c).await;
        assert_eq!(advice["rebalancer"], "rl-lookahead", "{advice}");
        let asked = advice["requests"].as_array().unwrap().len();
        let o = outcome(&c).await;
        match o.as_str() {
            "held" => assert_eq!((asked, total(&advice)), (0, 0), "{advice}"),
            "kept" => assert!(asked > 0, "{advice}"),
            o => panic!("{o}: {advice}"),
        }
        outcomes.push(o);
    }
    // At 08:00 a third of the fleet is free beside 12 waiting riders: the policy's moves would
    // take the free vehicles from them, and the copies see it.
    assert_eq!(outcomes[0], "held", "{outcomes:?}");
    let count = async |o: &str| {
        c.metric(&format!(
            "fleetrl_lookahead_decisions_total{{outcome=\"{o}\"}}"
        ))
        .await as usize
    };
    let held = outcomes.iter().filter(|o| *o == "held").count();
    assert_eq!((count("held").await, count("kept").await), (held, 4 - held));
    // On-demand advice is checked as well, and leaves the interval's outcome as it was.
    let (st, v) = c
        .post(
            "/v1/advice",
            &busy_manhattan(T0 + DAY + 3.0 * 3600.0 + 60.0, true, true),
        )
        .await;
    assert_eq!(st, 200, "{v}");
    assert_eq!(count("held").await + count("kept").await, 5);
    assert_eq!(outcome(&c).await, outcomes[3]);
    // A busy vehicle without its free_at: the policy's advice, unchecked.
    c.post(
        "/v1/snapshots",
        &busy_manhattan(T0 + DAY + 4.0 * 3600.0, true, false),
    )
    .await;
    let advice = latest(&c).await;
    let o = outcome(&c).await;
    if advice["requests"].as_array().unwrap().is_empty() {
        assert_eq!(o, "nothing_asked", "{advice}");
    } else {
        assert_eq!(o, "no_free_at", "{advice}");
    }
    // A free fleet: unchecked.
    c.post(
        "/v1/snapshots",
        &busy_manhattan(T0 + DAY + 5.0 * 3600.0, false, false),
    )
    .await;
    let o = outcome(&c).await;
    assert!(o == "fleet_free" || o == "nothing_asked", "{o}");
    app.stop().await;
    // The audit log has every advice as it went out.
    let issued = dir
        .jsonl("lookahead.jsonl")
        .into_iter()
        .filter(|l| l["event"] == "issued")
        .count();
    assert!(issued >= 10, "{issued}");
}
