//! The service end to end: the real server (`fleetrl::service::start`, port 0, through
//! [`harness::spawn_app`]), the real ONNX policy through ONNX Runtime (ORT_DYLIB_PATH, else
//! scripts/setup-ort's copy), and a real HTTP dispatcher on loopback ([`dispatcher`]) that
//! records what it gets and fails on demand.

mod dispatcher;
mod fuzz;
mod harness;
mod proto;
mod rebalancers;
mod reliability;
mod shadow;
mod spec;
mod ui;

use dispatcher::{Dispatcher, Mode};
use fleetrl::service::Running;
use fleetrl::service::config::Clock;
pub use harness::{Scratch, TOKEN, TestApp, config, eventually, spawn_app};
use serde_json::{Value, json};
use std::path::Path;
use std::time::Duration;

/// A Unix time on an hour boundary.
const T0: f64 = 1_765_612_800.0;

#[derive(Clone)]
pub struct Client {
    http: reqwest::Client,
    base: String,
}

impl Client {
    pub fn new(s: &Running) -> Self {
        Self {
            http: reqwest::Client::new(),
            base: format!("http://{}", s.addr),
        }
    }

    pub async fn post(&self, path: &str, body: &Value) -> (u16, Value) {
        self.post_raw(path, serde_json::to_vec(body).unwrap(), Some(TOKEN))
            .await
    }

    async fn post_raw(&self, path: &str, body: Vec<u8>, token: Option<&str>) -> (u16, Value) {
        let mut req = self
            .http
            .post(format!("{}{path}", self.base))
            .header("content-type", "application/json")
            .body(body);
        if let Some(t) = token {
            req = req.bearer_auth(t);
        }
        let resp = req.send().await.unwrap();
        let status = resp.status().as_u16();
        (status, resp.json().await.unwrap_or(Value::Null))
    }

    pub async fn get(&self, path: &str) -> (u16, String) {
        let resp = self
            .http
            .get(format!("{}{path}", self.base))
            .send()
            .await
            .unwrap();
        (resp.status().as_u16(), resp.text().await.unwrap())
    }

    /// `GET /v1/shadow/runs/live-0` until the live shadow's first day is there (`polls` x 50 ms
    /// at most); `Null` if it never came.
    pub async fn first_live_day(&self, polls: usize) -> Value {
        for _ in 0..polls {
            let (st, body) = self.get("/v1/shadow/runs/live-0").await;
            if st == 200 {
                return serde_json::from_str(&body).unwrap();
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        Value::Null
    }

    /// `GET /v1/shadow/runs/{id}` until the run is no longer `running` (20 s at most).
    pub async fn finished_run(&self, id: &str) -> Value {
        let mut run = Value::Null;
        for _ in 0..800 {
            let (_, body) = self.get(&format!("/v1/shadow/runs/{id}")).await;
            run = serde_json::from_str(&body).unwrap();
            if run["status"] != "running" {
                break;
            }
            tokio::time::sleep(Duration::from_millis(25)).await;
        }
        run
    }

    /// A metric's value, 0 while the series does not exist yet (a label never counted).
    pub async fn metric_or_zero(&self, name_and_labels: &str) -> f64 {
        let (_, text) = self.get("/metrics").await;
        text.lines()
            .find(|l| l.starts_with(name_and_labels) && l[name_and_labels.len()..].starts_with(' '))
            .and_then(|l| l.rsplit(' ').next())
            .and_then(|v| v.parse().ok())
            .unwrap_or(0.0)
    }

    pub async fn metric(&self, name_and_labels: &str) -> f64 {
        let (_, text) = self.get("/metrics").await;
        text.lines()
            .find(|l| l.starts_with(name_and_labels) && l[name_and_labels.len()..].starts_with(' '))
            .and_then(|l| l.rsplit(' ').next())
            .and_then(|v| v.parse().ok())
            .unwrap_or_else(|| panic!("{name_and_labels} not in /metrics"))
    }
}

/// `n` vehicles (every third occupied) and `m` waiting requests spread over the Loop.
fn snapshot(time: f64, n: usize, m: usize) -> Value {
    let pos = |i: usize, k: usize| {
        (
            41.865 + 0.06 * ((i * 37 + k) % 100) as f64 / 100.0,
            -87.685 + 0.08 * ((i * 61 + 3 * k) % 100) as f64 / 100.0,
        )
    };
    let vehicles: Vec<Value> = (0..n)
        .map(|i| {
            let (lat, lon) = pos(i, 1);
            json!({"id": format!("v{i}"), "lat": lat, "lon": lon,
                   "status": if i % 3 == 0 { "occupied" } else { "free" }, "capacity": 4})
        })
        .collect();
    let requests: Vec<Value> = (0..m)
        .map(|i| {
            let (lat, lon) = pos(i, 7);
            json!({"id": format!("r{}-{i}", time as u64), "lat": lat, "lon": lon,
                   "passengers": 1, "requested_at": time - 30.0})
        })
        .collect();
    json!({"time": time, "vehicles": vehicles, "requests": requests})
}

/// Rebalancing requests an advice asks for (the sum of its per-cell counts).
fn advice_total(v: &Value) -> u64 {
    v["counts"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_u64().unwrap())
        .sum()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_input_gets_the_right_4xx_and_the_service_keeps_serving() {
    let dir = Scratch::new();
    let app = spawn_app(config(&dir, "bad.jsonl"), None).await;
    let c = app.client.clone();
    let good = serde_json::to_vec(&snapshot(T0, 20, 5)).unwrap();
    let code = |v: &Value| v["error"]["code"].as_str().unwrap_or("").to_string();

    let (st, v) = c.post_raw("/v1/snapshots", good.clone(), None).await;
    assert_eq!((st, code(&v).as_str()), (401, "unauthorized"));
    let (st, v) = c
        .post_raw("/v1/snapshots", good.clone(), Some("wrong"))
        .await;
    assert_eq!((st, code(&v).as_str()), (401, "unauthorized"));
    assert!(
        v["error"]["message"]
            .as_str()
            .unwrap()
            .contains("not valid")
    );

    // The scheme is case-insensitive: `bearer` works as `Bearer` does.
    let resp = c
        .http
        .post(format!("{}/v1/snapshots", c.base))
        .header("authorization", format!("bearer {TOKEN}"))
        .header("content-type", "application/json")
        .body(serde_json::to_vec(&snapshot(T0 - 3600.0, 20, 5)).unwrap())
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status().as_u16(), 202);

    let cases: Vec<(&str, Vec<u8>, u16, &str, &str)> = vec![
        ("malformed JSON", b"{\"time\": 1, ".to_vec(), 400, "malformed_json", "EOF"),
        ("NaN", b"{\"time\": NaN, \"vehicles\": []}".to_vec(), 400, "malformed_json", "line 1"),
        // Well-formed JSON out of f64's range is a value problem, as other out-of-range values.
        ("inf", b"{\"time\": 1e999, \"vehicles\": []}".to_vec(), 422, "invalid_field", "out of range"),
        // serde would read an array as a struct's fields in order; bodies are objects only.
        ("an array", br#"[1765612800, []]"#.to_vec(), 422, "invalid_field", "JSON object"),
        ("wrong type", br#"{"time": "noon", "vehicles": []}"#.to_vec(), 422, "invalid_field", "expected f64"),
        ("missing field", br#"{"vehicles": []}"#.to_vec(), 422, "invalid_field", "missing field `time`"),
        (
            "unknown status",
            br#"{"time": 1, "vehicles": [{"id": "a", "lat": 41.9, "lon": -87.6, "status": "parked", "capacity": 4}]}"#.to_vec(),
            422, "invalid_field", "parked",
        ),
        (
            "duplicate ids",
            br#"{"time": 1, "vehicles": [{"id": "a", "lat": 41.9, "lon": -87.6, "status": "free", "capacity": 4}, {"id": "a", "lat": 41.9, "lon": -87.6, "status": "free", "capacity": 4}]}"#.to_vec(),
            422, "duplicate_id", "\"a\"",
        ),
        (
            "off the map",
            br#"{"time": 1, "vehicles": [{"id": "a", "lat": 95.0, "lon": -87.6, "status": "free", "capacity": 4}]}"#.to_vec(),
            422, "invalid_coordinates", "95",
        ),
        (
            "request before 1970",
            br#"{"time": 10, "vehicles": [], "requests": [{"id": "r", "lat": 41.9, "lon": -87.6, "passengers": 1, "requested_at": -1}]}"#.to_vec(),
            422, "invalid_time", "must be Unix seconds",
        ),
        ("huge body", vec![b' '; 300 << 10], 413, "body_too_large", "bytes"),
        (
            "too many vehicles",
            serde_json::to_vec(&snapshot(T0, 501, 0)).unwrap(),
            413, "snapshot_too_large", "501 vehicles",
        ),
    ];
    for (what, body, status, want_code, in_message) in cases {
        let (st, v) = c.post_raw("/v1/snapshots", body, Some(TOKEN)).await;
        assert_eq!((st, code(&v).as_str()), (status, want_code), "{what}: {v}");
        let msg = v["error"]["message"].as_str().unwrap();
        assert!(msg.contains(in_message), "{what}: {msg}");
    }

    let resp = c
        .http
        .post(format!("{}/v1/snapshots", c.base))
        .bearer_auth(TOKEN)
        .header("content-type", "text/csv")
        .body("a,b")
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status().as_u16(), 415);
    let (st, body) = c.get("/v1/nowhere").await;
    assert_eq!(st, 404);
    assert!(body.contains("not_found"));
    let (st, body) = c.get("/v1/snapshots").await;
    assert_eq!(st, 405);
    assert!(body.contains("method_not_allowed"));

    // Still serving: a good snapshot, then an older one is refused.
    let (st, v) = c.post_raw("/v1/snapshots", good, Some(TOKEN)).await;
    assert_eq!(st, 202, "{v}");
    assert_eq!(v["free_vehicles"], 13);
    assert_eq!(v["interval_requests"], 5);
    let (st, v) = c.post("/v1/snapshots", &snapshot(T0 - 60.0, 20, 0)).await;
    assert_eq!((st, code(&v).as_str()), (409, "stale_snapshot"));
    assert_eq!(c.get("/healthz").await.0, 200);
    assert!(
        c.metric("fleetrl_snapshots_total{result=\"rejected\"}")
            .await
            >= 13.0
    );
    assert_eq!(
        c.metric("fleetrl_snapshots_total{result=\"accepted\"}")
            .await,
        2.0
    );
    app.stop().await;
}

/// A request stamped after its snapshot (the operator's clocks disagree) is not a reason to lose
/// the snapshot: it counts as waiting from the snapshot's time, and the skew is counted.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_request_from_the_future_is_taken_at_the_snapshots_time() {
    let dir = Scratch::new();
    let app = spawn_app(config(&dir, "future.jsonl"), None).await;
    let c = app.client.clone();
    let mut snap = snapshot(T0 + 10.0, 20, 3);
    snap["requests"][0]["requested_at"] = json!(T0 + 12.5);
    snap["requests"][2]["requested_at"] = json!(T0 + 3600.0);
    let (st, v) = c.post("/v1/snapshots", &snap).await;
    assert_eq!(st, 202, "{v}");
    assert_eq!(v["interval_requests"], 3, "{v}");
    assert_eq!(
        c.metric("fleetrl_requests_from_the_future_total").await,
        2.0
    );
    // On-demand advice takes it the same way, and counts it again.
    let (st, v) = c.post("/v1/advice", &snap).await;
    assert_eq!(st, 200, "{v}");
    assert_eq!(
        c.metric("fleetrl_requests_from_the_future_total").await,
        4.0
    );
    // A refused snapshot (its time went back) counts none of its requests.
    let mut stale = snapshot(T0, 20, 3);
    stale["requests"][0]["requested_at"] = json!(T0 + 60.0);
    let (st, v) = c.post("/v1/snapshots", &stale).await;
    assert_eq!(
        (st, v["error"]["code"].as_str()),
        (409, Some("stale_snapshot")),
        "{v}"
    );
    assert_eq!(
        c.metric("fleetrl_requests_from_the_future_total").await,
        4.0
    );
    app.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_recorded_day_is_the_next_days_forecast() {
    let dir = Scratch::new();
    const DAY: f64 = 86_400.0;
    let app = spawn_app(config(&dir, "forecast.jsonl"), None).await;
    let fresh = spawn_app(config(&dir, "forecast-fresh.jsonl"), None).await;
    // The same history as `app`, with the forecast switched off (`forecast = false`).
    let mut cfg_off = config(&dir, "forecast-off.jsonl");
    cfg_off.forecast = false;
    let off = spawn_app(cfg_off, None).await;
    let (c, c0, c_off) = (app.client.clone(), fresh.client.clone(), off.client.clone());
    // Day 1: a quiet hour from 08:00, a busy one from 09:00 (40 requests at 09:09:30, 5 at
    // 09:59:30: 45 recorded in the window, enough, pooled with the hours beside it, for the
    // forecast to count for more than the last interval's requests).
    let day = |c: &Client, start: f64| {
        let c = c.clone();
        async move {
            for (t, m) in [(start, 5), (start + 4200.0, 40), (start + 7200.0, 5)] {
                let (st, v) = c.post("/v1/snapshots", &snapshot(t, 60, m)).await;
                assert_eq!(st, 202, "{v}");
            }
        }
    };
    day(&c, T0).await;
    day(&c_off, T0).await;
    // The first day's advice had no earlier day to forecast from.
    assert_eq!(c.metric("fleetrl_forecast_history").await, 0.0);
    // Day 2 at 09:00: the policy sees day 1's 09:00-10:00, 45 requests, where the last
    // interval had 5; an on-demand advice with 4 waiting asks for more than the same advice
    // from a service with no recorded day.
    let (st, _) = c.post("/v1/snapshots", &snapshot(T0 + DAY, 60, 5)).await;
    assert_eq!(st, 202);
    let at = snapshot(T0 + DAY + 3600.0, 60, 4);
    let (st, v) = c.post("/v1/snapshots", &at).await;
    assert_eq!(st, 202, "{v}");
    assert!(v["advice_id"].is_string(), "{v}");
    assert_eq!(c.metric("fleetrl_forecast_history").await, 1.0);
    let total = advice_total;
    let ask = snapshot(T0 + DAY + 3660.0, 60, 4);
    let (st, with) = c.post("/v1/advice", &ask).await;
    assert_eq!(st, 200, "{with}");
    // The service without history sees the same day 2 (the policy's forecast from the day so
    // far is the same).
    c0.post("/v1/snapshots", &snapshot(T0 + DAY, 60, 5)).await;
    c0.post("/v1/snapshots", &at).await;
    let (st, without) = c0.post("/v1/advice", &ask).await;
    assert_eq!(st, 200, "{without}");
    assert_eq!(c0.metric("fleetrl_forecast_history").await, 0.0);
    assert!(
        total(&with) > total(&without),
        "with the forecast {with}, without {without}"
    );
    // Switched off, the recorded day is not shown: the advice of a service without history.
    c_off
        .post("/v1/snapshots", &snapshot(T0 + DAY, 60, 5))
        .await;
    c_off.post("/v1/snapshots", &at).await;
    let (st, blind) = c_off.post("/v1/advice", &ask).await;
    assert_eq!(st, 200, "{blind}");
    assert_eq!(blind["counts"], without["counts"]);
    assert_eq!(c_off.metric("fleetrl_forecast_history").await, 0.0);
    app.stop().await;
    fresh.stop().await;
    off.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn before_a_day_is_recorded_the_policy_reads_the_days_last_requests_pooled() {
    let dir = Scratch::new();
    let busy = spawn_app(config(&dir, "recent-busy.jsonl"), None).await;
    let quiet = spawn_app(config(&dir, "recent-quiet.jsonl"), None).await;
    let (b, q) = (busy.client.clone(), quiet.client.clone());
    // An hour of 40 requests two intervals back (only `busy` saw it), then an hour of 4 for
    // both: the last interval is the same, the day so far is not.
    let (st, _) = b.post("/v1/snapshots", &snapshot(T0, 60, 40)).await;
    assert_eq!(st, 202);
    for c in [&b, &q] {
        let (st, v) = c.post("/v1/snapshots", &snapshot(T0 + 3600.0, 60, 4)).await;
        assert_eq!(st, 202, "{v}");
        let (st, v) = c.post("/v1/snapshots", &snapshot(T0 + 7200.0, 60, 4)).await;
        assert_eq!(st, 202, "{v}");
    }
    let ask = snapshot(T0 + 7260.0, 60, 4);
    let (st, after_busy) = b.post("/v1/advice", &ask).await;
    assert_eq!(st, 200, "{after_busy}");
    let (st, after_quiet) = q.post("/v1/advice", &ask).await;
    assert_eq!(st, 200, "{after_quiet}");
    // No recorded day in either: the busy hour, an hour back at half weight, spreads the
    // forecast (at the last interval's level) over its cells, so the advice sends vehicles to
    // cells where only the busy hour had requests.
    assert_eq!(b.metric("fleetrl_forecast_history").await, 0.0);
    let counts = |v: &Value| -> Vec<u64> {
        let c = v["counts"].as_array().unwrap();
        c.iter().map(|x| x.as_u64().unwrap()).collect()
    };
    let (busy_cells, quiet_cells) = (counts(&after_busy), counts(&after_quiet));
    assert!(
        busy_cells
            .iter()
            .zip(&quiet_cells)
            .any(|(&b, &q)| b > 0 && q == 0),
        "after the busy hour {after_busy}, after quiet ones {after_quiet}"
    );
    busy.stop().await;
    quiet.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn each_interval_is_advised_and_delivered_once_per_key() {
    let dir = Scratch::new();
    let dispatcher = Dispatcher::start("127.0.0.1:0".parse().unwrap()).await;
    let app = spawn_app(config(&dir, "once.jsonl"), Some(dispatcher)).await;
    let (c, d) = (app.client.clone(), app.dispatcher().clone());
    // The service's first snapshot decides for its own interval k, from what it has.
    let (st, v) = c.post("/v1/snapshots", &snapshot(T0, 60, 10)).await;
    assert_eq!(st, 202, "{v}");
    let first = format!("fleetrl-interval-{}", (T0 / 3600.0) as i64);
    assert_eq!(v["advice_id"], first.as_str());
    eventually("the first delivery", async || {
        d.delivered_keys() == vec![first.clone()]
    })
    .await;
    // Interval k: snapshots build R_t; the first snapshot of k+1 closes it and is advised.
    for (i, t) in [T0 + 600.0, T0 + 1200.0].into_iter().enumerate() {
        let (st, v) = c.post("/v1/snapshots", &snapshot(t, 60, 11 + i)).await;
        assert_eq!(st, 202, "{v}");
        assert!(v["advice_id"].is_null());
    }
    let (st, v) = c.post("/v1/snapshots", &snapshot(T0 + 3600.0, 60, 4)).await;
    assert_eq!(st, 202);
    let key = v["advice_id"].as_str().unwrap().to_string();
    assert_eq!(
        key,
        format!("fleetrl-interval-{}", (T0 / 3600.0) as i64 + 1)
    );
    eventually("delivery", async || {
        d.delivered_keys() == vec![first.clone(), key.clone()]
    })
    .await;

    let got = d.record.lock().unwrap().accepted[&key][0].clone();
    let (_, latest) = c.get("/v1/advice/latest").await;
    assert_eq!(got, serde_json::from_str::<Value>(&latest).unwrap());
    let requests = got["requests"].as_array().unwrap();
    let free = got["free_vehicles"].as_u64().unwrap();
    assert_eq!(free, 40);
    assert!(requests.len() as u64 <= free);
    let counts: u64 = got["counts"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_u64().unwrap())
        .sum();
    assert_eq!(counts, requests.len() as u64);
    for r in requests {
        assert_eq!(r["passengers"], 0);
        assert_eq!(r["origin"], r["destination"]);
        let (lat, lon) = (
            r["origin"]["lat"].as_f64().unwrap(),
            r["origin"]["lon"].as_f64().unwrap(),
        );
        assert!(
            (41.85..41.94).contains(&lat) && (-87.70..-87.59).contains(&lon),
            "{r}"
        );
    }
    // More snapshots in the same interval issue nothing new. A snapshot's advice is queued
    // before its answer: with none issued (the loop's count stays 2) and the outbox empty,
    // nothing is left to post.
    let (_, v) = c.post("/v1/snapshots", &snapshot(T0 + 3700.0, 60, 4)).await;
    assert!(v["advice_id"].is_null());
    assert_eq!(c.metric("fleetrl_advice_total{source=\"loop\"}").await, 2.0);
    assert_eq!(c.metric("fleetrl_outbox_depth").await, 0.0);
    assert_eq!(d.seen(), 2);
    assert_eq!(c.metric("fleetrl_advice_delivered_total").await, 2.0);

    // On-demand advice answers and posts nothing.
    let (st, v) = c.post("/v1/advice", &snapshot(T0 + 3800.0, 60, 30)).await;
    assert_eq!(st, 200, "{v}");
    assert_eq!(v["free_vehicles"], 40);
    assert_eq!(v["paused"], false);
    assert_eq!(c.metric("fleetrl_advice_total{source=\"loop\"}").await, 2.0);
    assert_eq!(c.metric("fleetrl_outbox_depth").await, 0.0);
    assert_eq!(d.seen(), 2);
    app.stop().await;
    let events: Vec<String> = dir
        .jsonl("once.jsonl")
        .iter()
        .map(|l| l["event"].as_str().unwrap().to_string())
        .collect();
    assert_eq!(events, ["issued", "delivered", "issued", "delivered"]);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn faults_clear_and_every_advice_is_delivered_once_or_dropped_with_a_reason() {
    let dir = Scratch::new();
    // The dispatcher is down at first: its port is reserved, then closed.
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap();
    let mut cfg = config(&dir, "faults.jsonl");
    cfg.dispatcher = format!("http://{port}/rebalancing");
    let app = spawn_app(cfg, None).await;
    let c = app.client.clone();
    let k = (T0 / 3600.0) as i64;
    // The service's first snapshot decides for its own interval.
    let (_, v) = c.post("/v1/snapshots", &snapshot(T0, 60, 10)).await;
    let first = v["advice_id"].as_str().unwrap().to_string();
    eventually("retries against a closed port", async || {
        c.metric("fleetrl_delivery_attempts_total{outcome=\"connect_error\"}")
            .await
            >= 2.0
    })
    .await;

    // Up, but answering 500, then resetting connections, then slow: still retrying.
    let d = Dispatcher::start(port).await;
    for (mode, outcome) in [
        (Mode::Fail500, "http_error"),
        (Mode::Reset, "torn_response"),
        (Mode::Slow(Duration::from_millis(900)), "timeout"),
    ] {
        d.set(mode);
        let before = c
            .metric(&format!(
                "fleetrl_delivery_attempts_total{{outcome=\"{outcome}\"}}"
            ))
            .await;
        eventually(&format!("{mode:?} to be retried"), async || {
            c.metric(&format!(
                "fleetrl_delivery_attempts_total{{outcome=\"{outcome}\"}}"
            ))
            .await
                > before
        })
        .await;
    }
    // The fault clears: the advice arrives; slow answers may have reached the dispatcher too,
    // always under the same key (the dispatcher's dedup key).
    d.set(Mode::Ok);
    eventually("delivery after the faults", async || {
        d.delivered_keys() == vec![first.clone()]
    })
    .await;
    assert!(c.metric("fleetrl_delivery_retries_total").await >= 4.0);

    // A failing dispatcher and a new interval: the old advice goes stale and is dropped.
    d.set(Mode::Fail500);
    let (_, v) = c
        .post("/v1/snapshots", &snapshot(T0 + 3600.0, 60, 10))
        .await;
    let second = v["advice_id"].as_str().unwrap().to_string();
    eventually("second advice attempted", async || {
        !d.arrivals(&second).is_empty()
    })
    .await;
    let (_, v) = c
        .post("/v1/snapshots", &snapshot(T0 + 2.0 * 3600.0, 60, 10))
        .await;
    let third = v["advice_id"].as_str().unwrap().to_string();
    eventually("the stale drop", async || {
        c.metric("fleetrl_advice_dropped_total{reason=\"stale\"}")
            .await
            == 1.0
    })
    .await;
    d.set(Mode::Ok);
    eventually("the third delivered", async || {
        d.delivered_keys().contains(&third)
    })
    .await;
    assert_eq!(d.delivered_keys(), vec![first.clone(), third.clone()]);
    assert_eq!(third, format!("fleetrl-interval-{}", k + 2));
    app.stop().await;

    // None vanished: each issued advice ends delivered or dropped, with its reason.
    let lines = dir.jsonl("faults.jsonl");
    for id in [&first, &second, &third] {
        let fate: Vec<&Value> = lines
            .iter()
            .filter(|l| {
                l["advice_id"] == **id && l["event"] != "issued" && l["event"] != "delivered_late"
            })
            .collect();
        assert_eq!(fate.len(), 1, "{id}: {fate:?}");
        if *id == second {
            assert_eq!(
                (fate[0]["event"].as_str(), fate[0]["reason"].as_str()),
                (Some("dropped"), Some("stale"))
            );
        } else {
            assert_eq!(fate[0]["event"], "delivered");
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_kill_switch_stops_advice_and_shutdown_records_what_was_left() {
    let dir = Scratch::new();
    let dispatcher = Dispatcher::start("127.0.0.1:0".parse().unwrap()).await;
    let app = spawn_app(config(&dir, "pause.jsonl"), Some(dispatcher)).await;
    let (c, d) = (app.client.clone(), app.dispatcher().clone());
    d.set(Mode::Fail500);
    let (st, v) = c.post_raw("/v1/pause", vec![], Some(TOKEN)).await;
    assert_eq!((st, v["paused"].as_bool()), (200, Some(true)));
    assert_eq!(c.metric("fleetrl_paused").await, 1.0);
    for t in [T0, T0 + 3600.0] {
        let (_, v) = c.post("/v1/snapshots", &snapshot(t, 40, 5)).await;
        assert!(v["advice_id"].is_null(), "paused: {v}");
    }
    assert_eq!(c.get("/v1/advice/latest").await.0, 404);
    let (st, _) = c.post_raw("/v1/resume", vec![], None).await;
    assert_eq!(st, 401);
    c.post_raw("/v1/resume", vec![], Some(TOKEN)).await;
    let (_, v) = c.post("/v1/snapshots", &snapshot(T0 + 7200.0, 40, 5)).await;
    let id = v["advice_id"].as_str().unwrap().to_string();
    eventually("an attempt", async || d.seen() >= 1).await;
    // Shutdown while the dispatcher fails: the advice is recorded as dropped (shutdown).
    app.stop().await;
    let fate: Vec<Value> = dir
        .jsonl("pause.jsonl")
        .into_iter()
        .filter(|l| l["advice_id"] == id.as_str() && l["event"] == "dropped")
        .collect();
    assert_eq!(fate.len(), 1);
    assert_eq!(fate[0]["reason"], "shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_behind_a_stalled_dispatcher_drops_the_queue_without_an_attempt() {
    let dir = Scratch::new();
    // Issue 16: the attempt in flight times out, the queued advice are dropped `shutdown`
    // without being tried. Repeated: a stored wake-up used to race the shutdown and start the
    // next attempt in about one run of two.
    for run in 0..6 {
        let audit = format!("stall-{run}.jsonl");
        let dispatcher = Dispatcher::start("127.0.0.1:0".parse().unwrap()).await;
        let app = spawn_app(config(&dir, &audit), Some(dispatcher)).await;
        let (c, d) = (app.client.clone(), app.dispatcher().clone());
        d.set(Mode::Slow(Duration::from_secs(30)));
        // The first snapshot decides for its interval; each later one closes the last and is
        // advised.
        let mut ids = Vec::new();
        for k in 0..3 {
            let (_, v) = c
                .post("/v1/snapshots", &snapshot(T0 + k as f64 * 3600.0, 40, 5))
                .await;
            ids.push(v["advice_id"].as_str().unwrap().to_string());
            if k == 0 {
                eventually("the first attempt", async || d.seen() >= 1).await;
            }
        }
        app.stop().await;
        assert_eq!(
            d.seen(),
            1,
            "run {run}: only the attempt in flight was made"
        );
        let lines = dir.jsonl(&audit);
        for (i, id) in ids.iter().enumerate() {
            let fate: Vec<&Value> = lines
                .iter()
                .filter(|l| {
                    l["advice_id"] == id.as_str()
                        && l["event"] != "issued"
                        && l["event"] != "delivered_late"
                })
                .collect();
            assert_eq!(fate.len(), 1, "run {run}, {id}: {fate:?}");
            assert_eq!(
                (fate[0]["event"].as_str(), fate[0]["reason"].as_str()),
                (Some("dropped"), Some("shutdown")),
                "run {run}, {id}"
            );
            assert_eq!(
                fate[0]["attempts"],
                if i == 0 { 1 } else { 0 },
                "run {run}, {id}"
            );
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_operators_area_is_served_with_a_model_of_another_box() {
    let dir = Scratch::new();
    // The shipped policy was trained on the Chicago Loop; an operator in Manhattan sets its box.
    let mut cfg = config(&dir, "area.jsonl");
    let manhattan = [40.70, -74.02, 40.88, -73.91];
    cfg.bbox = Some(fleetrl::geom::LatLonBox::try_from(manhattan).unwrap());
    let app = spawn_app(cfg, None).await;
    let c = app.client.clone();
    let (st, body) = c.get("/v1/area").await;
    assert_eq!(st, 200, "{body}");
    let area: Value = serde_json::from_str(&body).unwrap();
    assert_eq!(area["bbox"], json!(manhattan));
    assert_eq!(
        (area["nx"].as_u64(), area["ny"].as_u64()),
        (Some(5), Some(5))
    );
    assert_eq!(area["transfer"], true);
    let (_, model) = c.get("/v1/model").await;
    let model: Value = serde_json::from_str(&model).unwrap();
    assert_eq!(
        area["model_bbox"], model["bbox_latlon"],
        "GET /v1/model keeps the training box"
    );
    let cells = area["cells"]["features"].as_array().unwrap();
    assert_eq!(cells.len(), 25);
    // Cell 0 is the south-west one; its ring starts at the area's south-west corner.
    assert_eq!(cells[0]["properties"], json!({"cell": 0, "ix": 0, "iy": 0}));
    let sw = &cells[0]["geometry"]["coordinates"][0][0];
    assert!(
        (sw[0].as_f64().unwrap() - manhattan[1]).abs() < 1e-9,
        "{sw}"
    );
    assert!(
        (sw[1].as_f64().unwrap() - manhattan[0]).abs() < 1e-9,
        "{sw}"
    );
    let ne = &cells[24]["geometry"]["coordinates"][0][2];
    assert!(
        (ne[0].as_f64().unwrap() - manhattan[3]).abs() < 1e-9,
        "{ne}"
    );
    assert!(
        (ne[1].as_f64().unwrap() - manhattan[2]).abs() < 1e-9,
        "{ne}"
    );
    // Manhattan vehicles and riders are aggregated and advised, not counted outside the area.
    let manhattan_snapshot = |time: f64| {
        let vehicles: Vec<Value> = (0..30)
            .map(|i| {
                json!({"id": format!("v{i}"), "lat": 40.72 + 0.005 * i as f64,
                            "lon": -73.99 + 0.001 * i as f64, "status": "free", "capacity": 4})
            })
            .collect();
        let requests: Vec<Value> = (0..6)
            .map(|i| {
                json!({"id": format!("r{time}-{i}"), "lat": 40.75 + 0.01 * i as f64,
                            "lon": -73.98, "passengers": 1, "requested_at": time})
            })
            .collect();
        json!({"time": time, "vehicles": vehicles, "requests": requests})
    };
    c.post("/v1/snapshots", &manhattan_snapshot(T0)).await;
    let (st, v) = c
        .post("/v1/snapshots", &manhattan_snapshot(T0 + 3600.0))
        .await;
    assert_eq!(st, 202, "{v}");
    let (st, advice) = c.get("/v1/advice/latest").await;
    assert_eq!(st, 200, "{advice}");
    let advice: Value = serde_json::from_str(&advice).unwrap();
    let requests = advice["requests"].as_array().unwrap();
    assert!(!requests.is_empty(), "{advice}");
    assert_eq!(c.metric("fleetrl_points_outside_area_total").await, 0.0);
    // Without a road network, advice goes where the riders of the interval were.
    let riders: Vec<(f64, f64)> = manhattan_snapshot(T0)["requests"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| (r["lat"].as_f64().unwrap(), r["lon"].as_f64().unwrap()))
        .collect();
    for r in requests {
        let p = (
            r["origin"]["lat"].as_f64().unwrap(),
            r["origin"]["lon"].as_f64().unwrap(),
        );
        assert!(
            riders
                .iter()
                .any(|q| (q.0 - p.0).abs() < 1e-9 && (q.1 - p.1).abs() < 1e-9),
            "{p:?} is not a recent rider's origin"
        );
    }
    app.stop().await;

    // With the operator's road network, every advice point is one of its nodes.
    let net = Path::new(env!("CARGO_MANIFEST_DIR")).join("data/manhattan/manhattan_network.json");
    let mut cfg = config(&dir, "area-net.jsonl");
    cfg.bbox = Some(fleetrl::geom::LatLonBox::try_from(manhattan).unwrap());
    cfg.network = Some(net.clone());
    let app = spawn_app(cfg, None).await;
    let c = app.client.clone();
    let (_, area) = c.get("/v1/area").await;
    let area: Value = serde_json::from_str(&area).unwrap();
    assert!(area["network"]["nodes"].as_u64().unwrap() > 4_000, "{area}");
    let graph: Value = serde_json::from_slice(&std::fs::read(&net).unwrap()).unwrap();
    let key = |lat: f64, lon: f64| ((lat * 1e6).round() as i64, (lon * 1e6).round() as i64);
    let nodes: std::collections::HashSet<(i64, i64)> = graph["nodes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|n| key(n["y"].as_f64().unwrap(), n["x"].as_f64().unwrap()))
        .collect();
    c.post("/v1/snapshots", &manhattan_snapshot(T0)).await;
    c.post("/v1/snapshots", &manhattan_snapshot(T0 + 3600.0))
        .await;
    let (_, advice) = c.get("/v1/advice/latest").await;
    let advice: Value = serde_json::from_str(&advice).unwrap();
    let requests = advice["requests"].as_array().unwrap();
    assert!(!requests.is_empty(), "{advice}");
    for r in requests {
        let (lat, lon) = (
            r["origin"]["lat"].as_f64().unwrap(),
            r["origin"]["lon"].as_f64().unwrap(),
        );
        assert!(
            nodes.contains(&key(lat, lon)),
            "({lat}, {lon}) is not a node of the network"
        );
    }
    app.stop().await;

    // A network that misses the area is refused at start, naming the key.
    let mut cfg = config(&dir, "area-miss.jsonl");
    cfg.network = Some(net);
    let err = match fleetrl::service::start(cfg, false).await {
        Ok(_) => panic!("Manhattan's network does not cover the Chicago box"),
        Err(e) => fleetrl::error_chain(&e),
    };
    assert!(
        err.contains("FLEETRL_NETWORK") && err.contains("none of its"),
        "{err}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn readiness_answers_503_on_the_same_port_while_draining() {
    let dir = Scratch::new();
    let mut cfg = config(&dir, "drain.jsonl");
    cfg.drain = Duration::from_millis(1500);
    let app = spawn_app(cfg, None).await;
    let c = app.client.clone();
    assert_eq!(c.get("/readyz").await.0, 200);
    let stopping = tokio::spawn(app.stop());
    // During the drain the same port still answers: not ready, yet alive and serving.
    eventually("/readyz to answer 503", async || {
        c.get("/readyz").await.0 == 503
    })
    .await;
    assert_eq!(c.get("/healthz").await.0, 200);
    let (st, _) = c.post("/v1/snapshots", &snapshot(T0, 10, 2)).await;
    assert_eq!(st, 202, "writes are still served while draining");
    stopping.await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn half_open_connections_are_closed_and_bounded_while_others_are_served() {
    let dir = Scratch::new();
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut cfg = config(&dir, "slow.jsonl");
    cfg.header_timeout = Duration::from_secs(1);
    cfg.max_connections = 400;
    let app = spawn_app(cfg, None).await;
    let c = app.client.clone();
    // 300 clients that start a request and never finish its header.
    let mut slow = Vec::new();
    for _ in 0..300 {
        let mut t = tokio::net::TcpStream::connect(app.service.addr)
            .await
            .unwrap();
        t.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Slow: ")
            .await
            .unwrap();
        slow.push(t);
    }
    // Normal requests keep being served meanwhile.
    for k in 0..20 {
        assert_eq!(c.get("/healthz").await.0, 200, "request {k}");
        let (st, _) = c
            .post("/v1/snapshots", &snapshot(T0 + k as f64, 10, 2))
            .await;
        assert_eq!(st, 202);
    }
    // Within the timeout (and a margin) the server has closed every one of them.
    let deadline = std::time::Instant::now() + Duration::from_secs(5);
    for (i, t) in slow.iter_mut().enumerate() {
        let left = deadline.saturating_duration_since(std::time::Instant::now());
        let mut buf = [0u8; 512];
        let closed = tokio::time::timeout(left, async {
            loop {
                match t.read(&mut buf).await {
                    Ok(0) | Err(_) => return,
                    Ok(_) => continue, // a 408 before the close
                }
            }
        })
        .await;
        assert!(closed.is_ok(), "half-open connection {i} still open");
    }
    assert_eq!(
        c.metric("fleetrl_http_connections_refused_total").await,
        0.0
    );
    app.stop().await;

    // Beyond max_connections, each new connection closes the one idle the longest.
    let mut cfg = config(&dir, "limit.jsonl");
    cfg.max_connections = 10;
    let app = spawn_app(cfg, None).await;
    let metrics = std::sync::Arc::clone(&app.service.app.metrics);
    let mut idle = Vec::new();
    for i in 0..15 {
        idle.push(
            tokio::net::TcpStream::connect(app.service.addr)
                .await
                .unwrap(),
        );
        // In order: each is accepted before the next connects (read in process: a request
        // for /metrics would be a connection itself). The first ten open a slot each, every
        // later one evicts one.
        eventually(&format!("connection {i} accepted"), async || {
            if i < 10 {
                metrics.connections.get() == i as i64 + 1
            } else {
                metrics.connections_evicted.get() == i as u64 - 9
            }
        })
        .await;
    }
    // Read all of them at once: the evicted ones see the close, the others nothing.
    let reads: Vec<_> = idle
        .into_iter()
        .map(|mut t| {
            tokio::spawn(async move {
                let mut buf = [0u8; 1];
                let read = tokio::time::timeout(Duration::from_secs(2), t.read(&mut buf)).await;
                (matches!(read, Ok(Ok(0)) | Ok(Err(_))), t)
            })
        })
        .collect();
    let mut closed = Vec::new();
    let mut idle = Vec::new();
    for (i, r) in reads.into_iter().enumerate() {
        let (gone, t) = r.await.unwrap();
        if gone {
            closed.push(i);
        }
        idle.push(t);
    }
    assert_eq!(
        closed,
        [0, 1, 2, 3, 4],
        "the five idle the longest are closed"
    );
    let c = app.client.clone();
    // The metrics request is a 16th connection: it evicts the next idlest.
    assert_eq!(
        c.metric("fleetrl_http_connections_evicted_total").await,
        6.0
    );
    // Served at once while the ten are still held: the probe evicts the idlest again.
    assert_eq!(c.get("/healthz").await.0, 200);
    assert_eq!(
        c.metric("fleetrl_http_connections_refused_total").await,
        0.0
    );
    drop(idle);
    app.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_retry_waits_out_its_backoff_when_advice_was_queued_during_an_attempt() {
    let dir = Scratch::new();
    let mut cfg = config(&dir, "backoff.jsonl");
    cfg.delivery_timeout = Duration::from_secs(5);
    cfg.retry_initial = Duration::from_secs(1);
    cfg.retry_max = Duration::from_secs(1);
    let dispatcher = Dispatcher::start("127.0.0.1:0".parse().unwrap()).await;
    let app = spawn_app(cfg, Some(dispatcher)).await;
    let (c, d) = (app.client.clone(), app.dispatcher().clone());
    // The first advice's attempt is in flight (answered in 3 s) when the second is queued, so
    // the worker is not waiting for the outbox then.
    d.set(Mode::Slow(Duration::from_secs(3)));
    let (_, v) = c.post("/v1/snapshots", &snapshot(T0, 40, 5)).await;
    let first = v["advice_id"].as_str().unwrap().to_string();
    eventually("the first attempt", async || d.seen() == 1).await;
    d.set(Mode::Fail500);
    let (_, v) = c.post("/v1/snapshots", &snapshot(T0 + 3600.0, 40, 5)).await;
    let second = v["advice_id"].as_str().unwrap().to_string();
    eventually("the first delivered", async || {
        d.delivered_keys().contains(&first)
    })
    .await;
    // The second's first attempt meets the 500; its retry waits the backoff.
    eventually("the second's retry", async || {
        d.arrivals(&second).len() >= 2
    })
    .await;
    let at = d.arrivals(&second);
    assert!(
        at[1] - at[0] >= Duration::from_secs(1),
        "retried after {:?}, within the 1 s backoff",
        at[1] - at[0]
    );
    d.set(Mode::Ok);
    eventually("the second delivered", async || {
        d.delivered_keys().contains(&second)
    })
    .await;
    app.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_late_acceptance_is_the_advices_fate() {
    let dir = Scratch::new();
    // The dispatcher takes the whole body and answers 200 after the attempt's timeout.
    let mut cfg = config(&dir, "late.jsonl");
    cfg.delivery_timeout = Duration::from_millis(300);
    cfg.retry_initial = Duration::from_secs(5);
    cfg.retry_max = Duration::from_secs(5);
    let dispatcher = Dispatcher::start("127.0.0.1:0".parse().unwrap()).await;
    let app = spawn_app(cfg, Some(dispatcher)).await;
    let (c, d) = (app.client.clone(), app.dispatcher().clone());
    d.set(Mode::Slow(Duration::from_millis(900)));
    let (_, v) = c.post("/v1/snapshots", &snapshot(T0, 40, 5)).await;
    let first = v["advice_id"].as_str().unwrap().to_string();
    // Seen while the worker waits to retry: no retry goes out, the fate is delivered_late.
    eventually("the late acceptance", async || {
        c.metric("fleetrl_advice_delivered_late_total").await == 1.0
    })
    .await;
    assert_eq!(
        d.delivered_keys(),
        vec![first.clone()],
        "the dispatcher did accept it"
    );
    assert_eq!(d.seen(), 1, "no retry after the late acceptance");
    let (_, map) = c.get("/v1/map").await;
    let map: Value = serde_json::from_str(&map).unwrap();
    let seen = map["timeline"]
        .as_array()
        .unwrap()
        .iter()
        .find(|a| a["advice_id"] == first.as_str())
        .cloned()
        .unwrap();
    assert_eq!(seen["outcome"], "delivered_late", "{seen}");
    // A late acceptance after the advice was given up on (a newer one made it stale) is its
    // fate too.
    d.set(Mode::Slow(Duration::from_millis(900)));
    let (_, v) = c.post("/v1/snapshots", &snapshot(T0 + 3600.0, 40, 5)).await;
    let second = v["advice_id"].as_str().unwrap().to_string();
    eventually("the second attempt", async || d.seen() >= 2).await;
    // Its attempt times out (the first's did too) before the third is queued.
    eventually("the second attempt's timeout", async || {
        c.metric("fleetrl_delivery_attempts_total{outcome=\"timeout\"}")
            .await
            >= 2.0
    })
    .await;
    d.set(Mode::Ok);
    let (_, v) = c.post("/v1/snapshots", &snapshot(T0 + 7200.0, 40, 5)).await;
    let third = v["advice_id"].as_str().unwrap().to_string();
    eventually("the third delivered", async || {
        d.delivered_keys().contains(&third)
    })
    .await;
    eventually("the second's late acceptance", async || {
        c.metric("fleetrl_advice_delivered_late_total").await == 2.0
    })
    .await;
    assert_eq!(
        c.metric_or_zero("fleetrl_advice_dropped_total{reason=\"stale\"}")
            .await,
        0.0
    );
    app.stop().await;
    let lines = dir.jsonl("late.jsonl");
    for id in [&first, &second] {
        let events: Vec<(&str, Option<&str>)> = lines
            .iter()
            .filter(|l| l["advice_id"] == id.as_str() && l["event"] != "issued")
            .map(|l| (l["event"].as_str().unwrap(), l["reason"].as_str()))
            .collect();
        assert_eq!(events, vec![("delivered_late", None)], "{id}: {lines:?}");
    }
}

/// The real `fleetrl serve` as a child process, its address read from its stderr.
fn spawn_serve(dispatcher: &str, audit: &Path) -> (std::process::Child, String) {
    use std::io::BufRead;
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_fleetrl"))
        .arg("serve")
        .env("FLEETRL_LISTEN", "127.0.0.1:0")
        .env("FLEETRL_TOKEN", TOKEN)
        .env("FLEETRL_DISPATCHER", dispatcher)
        .env("FLEETRL_CLOCK", "snapshot")
        .env("FLEETRL_AUDIT_LOG", audit)
        .env(
            "FLEETRL_MODEL",
            Path::new(env!("CARGO_MANIFEST_DIR")).join("models/policy.onnx"),
        )
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let stderr = child.stderr.take().unwrap();
    let mut lines = std::io::BufReader::new(stderr).lines();
    let addr = loop {
        let line = lines
            .next()
            .expect("the service printed its address")
            .unwrap();
        if let Some(a) = line.split("serving on http://").nth(1) {
            break a.trim().to_string();
        }
    };
    // Keep draining its log so it never blocks on a full pipe.
    std::thread::spawn(move || lines.for_each(drop));
    (child, addr)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn after_a_crash_every_advice_issued_before_it_gets_an_outcome() {
    let dir = Scratch::new();
    let d = Dispatcher::start("127.0.0.1:0".parse().unwrap()).await;
    d.set(Mode::Slow(Duration::from_secs(60)));
    let audit = dir.path("crash.jsonl");
    let (mut child, addr) = spawn_serve(&d.url(), &audit);
    let c = Client {
        http: reqwest::Client::new(),
        base: format!("http://{addr}"),
    };
    let (_, v) = c.post("/v1/snapshots", &snapshot(T0, 40, 5)).await;
    let first = v["advice_id"].as_str().unwrap().to_string();
    // The first is in flight before the second is queued (else it would go stale first).
    eventually("the delivery in flight", async || d.seen() >= 1).await;
    let (_, v) = c.post("/v1/snapshots", &snapshot(T0 + 3600.0, 40, 5)).await;
    let second = v["advice_id"].as_str().unwrap().to_string();
    // SIGKILL mid-delivery: no chance to record anything.
    child.kill().unwrap();
    child.wait().unwrap();
    let before = dir.jsonl("crash.jsonl");
    assert!(before.iter().all(|l| l["event"] == "issued"), "{before:?}");
    // The restart closes both advice in the log before it serves.
    let (mut child, addr) = spawn_serve(&d.url(), &audit);
    let lines = dir.jsonl("crash.jsonl");
    for id in [&first, &second] {
        let fate: Vec<&Value> = lines
            .iter()
            .filter(|l| l["advice_id"] == id.as_str() && l["event"] != "issued")
            .collect();
        assert_eq!(fate.len(), 1, "{id}: {lines:?}");
        assert_eq!(
            (fate[0]["event"].as_str(), fate[0]["reason"].as_str()),
            (Some("dropped"), Some("crash")),
            "{id}"
        );
    }
    let c = Client {
        http: reqwest::Client::new(),
        base: format!("http://{addr}"),
    };
    assert_eq!(
        c.metric("fleetrl_advice_dropped_total{reason=\"crash\"}")
            .await,
        2.0
    );
    child.kill().unwrap();
    child.wait().unwrap();
    // A third start finds nothing left open.
    let (mut child, _) = spawn_serve(&d.url(), &audit);
    child.kill().unwrap();
    child.wait().unwrap();
    assert_eq!(dir.jsonl("crash.jsonl").len(), lines.len());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_bad_model_is_refused_and_the_old_one_keeps_serving() {
    let dir = Scratch::new();
    let mut cfg = config(&dir, "model.jsonl");
    cfg.rebalance_interval = None;
    cfg.models_dir = Some(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/onnx"));
    let app = spawn_app(cfg, None).await;
    let c = app.client.clone();
    let (_, before) = c.get("/v1/model").await;
    let before: Value = serde_json::from_str(&before).unwrap();
    assert_eq!(before["nx"], 5);
    assert_eq!(before["scenario"], "chicago-loop");
    // No interval configured: the model's own (the shipped one runs every 30 min).
    assert_eq!(before["rebalance_interval_min"], 30);
    assert_eq!(before["rebalance_interval_s"], 1800);
    assert_eq!(before["objective"], "pickup");
    // By name, from the models folder only; missing and refused files get the same answer.
    let mut answers = Vec::new();
    for file in ["grid_4x4.onnx", "wrong_layout.onnx", "missing.onnx"] {
        let (st, v) = c.post("/v1/model/reload", &json!({"file": file})).await;
        assert_eq!(
            (st, v["error"]["code"].as_str()),
            (422, Some("model_rejected")),
            "{file}: {v}"
        );
        answers.push(
            v["error"]["message"]
                .as_str()
                .unwrap()
                .replace(file, "NAME"),
        );
    }
    assert!(answers.iter().all(|a| *a == answers[0]), "{answers:?}");
    // Nothing outside the folder is reachable, whatever the name.
    for file in ["../../Cargo.toml", "/etc/passwd", ".hidden.onnx", ""] {
        let (st, v) = c.post("/v1/model/reload", &json!({"file": file})).await;
        assert_eq!(
            (st, v["error"]["code"].as_str()),
            (422, Some("invalid_field")),
            "{file}: {v}"
        );
    }
    let (st, v) = c
        .post("/v1/model/reload", &json!({"path": "/etc/passwd"}))
        .await;
    assert_eq!(
        (st, v["error"]["code"].as_str()),
        (422, Some("invalid_field")),
        "{v}"
    );
    // Uploads are written to files of their own, none left behind (counted before and after).
    let uploads = || {
        std::fs::read_dir(std::env::temp_dir())
            .unwrap()
            .filter_map(|e| e.ok())
            .filter(|e| {
                e.file_name()
                    .to_string_lossy()
                    .starts_with("fleetrl-upload-")
            })
            .map(|e| e.path())
            .collect::<std::collections::BTreeSet<_>>()
    };
    let before_uploads = uploads();
    // An upload is the caller's own file: its refusal says why.
    let fixtures = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/onnx");
    for (file, want) in [
        ("grid_4x4.onnx", "4x4 grid"),
        ("wrong_layout.onnx", "fleetrl.layout"),
    ] {
        let resp = c
            .http
            .post(format!("{}/v1/model/reload", c.base))
            .bearer_auth(TOKEN)
            .header("content-type", "application/octet-stream")
            .body(std::fs::read(fixtures.join(file)).unwrap())
            .send()
            .await
            .unwrap();
        assert_eq!(resp.status().as_u16(), 422, "{file}");
        let v: Value = resp.json().await.unwrap();
        assert!(
            v["error"]["message"].as_str().unwrap().contains(want),
            "{file}: {v}"
        );
    }
    let (_, after) = c.get("/v1/model").await;
    assert_eq!(before, serde_json::from_str::<Value>(&after).unwrap());
    // A body of only whitespace is not JSON (found by schemathesis): refused, nothing loaded.
    let (st, v) = c
        .post_raw("/v1/model/reload", b"\r".to_vec(), Some(TOKEN))
        .await;
    assert_eq!(
        (st, v["error"]["code"].as_str()),
        (400, Some("malformed_json")),
        "{v}"
    );
    // Reloading the configured file (no body) works and is counted.
    let (st, v) = c.post_raw("/v1/model/reload", vec![], Some(TOKEN)).await;
    assert_eq!(st, 200, "{v}");
    assert_eq!(
        c.metric("fleetrl_model_reloads_total{result=\"refused\"}")
            .await,
        5.0
    );
    // A good file by name, and a good upload, are served.
    let (st, v) = c
        .post("/v1/model/reload", &json!({"file": "tiny_5x5.onnx"}))
        .await;
    assert_eq!((st, v["scenario"].as_str()), (200, Some("fixture")), "{v}");
    let shipped = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/policy.onnx");
    let resp = c
        .http
        .post(format!("{}/v1/model/reload", c.base))
        .bearer_auth(TOKEN)
        // Media types are case-insensitive.
        .header("content-type", "Application/Octet-Stream")
        .body(std::fs::read(shipped).unwrap())
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status().as_u16(), 200);
    let v: Value = resp.json().await.unwrap();
    assert_eq!(v["scenario"], before["scenario"]);
    // No upload is left on disk, loaded or refused.
    assert_eq!(uploads(), before_uploads);
    assert_eq!(
        c.metric("fleetrl_model_reloads_total{result=\"ok\"}").await,
        3.0
    );
    app.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_wall_clock_advises_each_interval_from_the_latest_snapshot() {
    let dir = Scratch::new();
    let mut cfg = config(&dir, "wall.jsonl");
    cfg.clock = Clock::Wall;
    cfg.rebalance_interval = Some(Duration::from_secs(1));
    let app = spawn_app(cfg, None).await;
    let c = app.client.clone();
    // The configured interval overrides the model's 30 minutes (with a warning in the log).
    let (_, model) = c.get("/v1/model").await;
    let model: Value = serde_json::from_str(&model).unwrap();
    assert_eq!(
        (
            &model["rebalance_interval_s"],
            &model["rebalance_interval_min"]
        ),
        (&json!(1), &json!(30))
    );
    // No snapshot yet: the ticks pass without advice.
    let service = std::sync::Arc::clone(&app.service.app);
    eventually("a wall-clock tick", async || service.ticks() >= 1).await;
    assert_eq!(c.get("/v1/advice/latest").await.0, 404);
    // Fresh snapshots (now): the next boundary advises from them.
    let now = || {
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .unwrap()
            .as_secs_f64()
    };
    let mut latest = Value::Null;
    for _ in 0..40 {
        let (st, v) = c.post("/v1/snapshots", &snapshot(now(), 30, 3)).await;
        assert_eq!(st, 202, "{v}");
        assert!(
            v["advice_id"].is_null(),
            "the wall clock decides, not the snapshot"
        );
        let (st, body) = c.get("/v1/advice/latest").await;
        if st == 200 {
            latest = serde_json::from_str(&body).unwrap();
            break;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    assert_eq!(latest["free_vehicles"], 20, "{latest}");
    let interval = latest["interval"].as_i64().unwrap();
    assert_eq!(latest["advice_id"], format!("fleetrl-interval-{interval}"));
    assert!((interval as f64 - now()).abs() < 5.0);
    // Snapshots from the future (milliseconds sent as seconds; a clock an hour fast) are
    // refused, on-demand advice as well, and the service goes on taking real ones.
    for (time, says) in [(now() * 1000.0, "milliseconds"), (now() + 3600.0, "ahead")] {
        for path in ["/v1/snapshots", "/v1/advice"] {
            let (st, v) = c.post(path, &snapshot(time, 30, 3)).await;
            assert_eq!(
                (st, v["error"]["code"].as_str()),
                (422, Some("invalid_time")),
                "{path}: {v}"
            );
            assert!(
                v["error"]["message"].as_str().unwrap().contains(says),
                "{path}: {v}"
            );
        }
    }
    let (st, v) = c.post("/v1/snapshots", &snapshot(now(), 30, 3)).await;
    assert_eq!(st, 202, "{v}");
    app.stop().await;
}
