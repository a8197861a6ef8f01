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
