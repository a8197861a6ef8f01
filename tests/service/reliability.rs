//! The reliability cases of the outside test (docs/reliability.md): redirects, a full disk,
//! torn logs, advice nothing posts, a flood of idle connections, torn responses, late
//! acceptances, 413s a client can read, and the first interval after a restart. Each runs the
//! real server against a real dispatcher on loopback.

use super::dispatcher::{Dispatcher, Mode};
use super::{Scratch, T0, config, eventually, snapshot, spawn_app};
use serde_json::Value;
use std::time::Duration;

/// The interval index of `t` at the tests' hour.
fn interval(t: f64) -> i64 {
    (t / 3600.0).floor() as i64
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_redirect_is_a_rejection_and_is_never_followed() {
    let dir = Scratch::new();
    let target = Dispatcher::start("127.0.0.1:0".parse().unwrap()).await;
    let dispatcher = Dispatcher::start("127.0.0.1:0".parse().unwrap()).await;
    let app = spawn_app(config(&dir, "redirect.jsonl"), Some(dispatcher)).await;
    let (c, d) = (app.client.clone(), app.dispatcher().clone());
    d.set(Mode::Redirect(target.addr));
    let (_, v) = c.post("/v1/snapshots", &snapshot(T0, 40, 5)).await;
    let id = v["advice_id"].as_str().unwrap().to_string();
    eventually("the rejection", async || {
        c.metric("fleetrl_advice_dropped_total{reason=\"rejected\"}")
            .await
            == 1.0
    })
    .await;
    // Dropped is the advice's fate: with the outbox empty, no retry is left to make.
    assert_eq!(c.metric("fleetrl_outbox_depth").await, 0.0);
    assert_eq!(
        c.metric("fleetrl_delivery_attempts_total{outcome=\"http_error\"}")
            .await,
        1.0
    );
    assert_eq!(d.seen(), 1, "one attempt, no retry");
    assert_eq!(target.seen(), 0, "the redirect was not followed");
    app.stop().await;
    let fate: Vec<Value> = dir
        .jsonl("redirect.jsonl")
        .into_iter()
        .filter(|l| l["advice_id"] == id.as_str() && l["event"] != "issued")
        .collect();
    assert_eq!(fate.len(), 1, "{fate:?}");
    assert_eq!(fate[0]["reason"], "rejected");
    let detail = fate[0]["detail"].as_str().unwrap();
    assert!(
        detail.contains("301") && detail.contains(&target.addr.to_string()),
        "{detail}"
    );
}

/// A 64 KiB tmpfs of its own at `dir` (root only); `false` where it cannot be mounted.
fn small_tmpfs(dir: &std::path::Path) -> bool {
    let _ = std::process::Command::new("umount").arg(dir).output();
    std::fs::create_dir_all(dir).unwrap();
    std::process::Command::new("mount")
        .args(["-t", "tmpfs", "-o", "size=64k", "tmpfs"])
        .arg(dir)
        .output()
        .is_ok_and(|o| o.status.success())
}

/// Fills `dir`'s file system: one file until a write fails, then the room left in the last
/// page of each of `logs` with empty lines (which every reader skips), one byte at a time.
fn fill(dir: &std::path::Path, logs: &[&str]) -> std::path::PathBuf {
    use std::io::Write;
    let filler = dir.join("filler");
    let mut f = std::fs::File::create(&filler).unwrap();
    let block = [b'x'; 512];
    while f.write_all(&block).and_then(|()| f.sync_data()).is_ok() {}
    for log in logs {
        let mut f = std::fs::OpenOptions::new()
            .append(true)
            .open(dir.join(log))
            .unwrap();
        while f.write(b"\n").is_ok_and(|n| n == 1) {}
    }
    filler
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_full_disk_stops_advice_until_the_audit_log_takes_writes_again() {
    let scratch = Scratch::new();
    let dir = scratch.path("full-disk");
    if !small_tmpfs(&dir) {
        eprintln!("skipped: mounting a tmpfs needs root (the unit tests of jsonl still run)");
        return;
    }
    let mut cfg = config(&scratch, "unused.jsonl");
    cfg.audit_log = Some(dir.join("audit.jsonl"));
    cfg.record_log = Some(dir.join("record.jsonl"));
    let dispatcher = Dispatcher::start("127.0.0.1:0".parse().unwrap()).await;
    let app = spawn_app(cfg, Some(dispatcher)).await;
    let (c, d) = (app.client.clone(), app.dispatcher().clone());
    // Interval 0 is advised and delivered while there is room.
    let (_, v) = c.post("/v1/snapshots", &snapshot(T0, 40, 5)).await;
    let first = v["advice_id"].as_str().unwrap().to_string();
    eventually("the first delivery", async || {
        d.delivered_keys() == vec![first.clone()]
    })
    .await;
    // The disk fills: the next intervals issue nothing, and the service says so.
    let filler = fill(&dir, &["audit.jsonl", "record.jsonl"]);
    for k in 1..4 {
        let (st, v) = c
            .post("/v1/snapshots", &snapshot(T0 + 3600.0 * k as f64, 40, 5))
            .await;
        assert_eq!(st, 202, "the snapshot itself is still taken: {v}");
        assert!(v["advice_id"].is_null(), "{v}");
    }
    let (st, body) = c.get("/readyz").await;
    assert_eq!(st, 503, "{body}");
    assert!(body.contains("audit_log_unwritable"), "{body}");
    assert!(c.metric("fleetrl_audit_log_write_errors_total").await >= 3.0);
    assert_eq!(c.metric("fleetrl_audit_log_writable").await, 0.0);
    assert_eq!(
        c.metric("fleetrl_advice_dropped_total{reason=\"audit_unwritable\"}")
            .await,
        3.0
    );
    // Those three were dropped before the outbox (the metric above): nothing is queued.
    assert_eq!(c.metric("fleetrl_outbox_depth").await, 0.0);
    assert_eq!(
        d.delivered_keys(),
        vec![first.clone()],
        "nothing posted unrecorded"
    );
    // Every line on the full disk is whole.
    for log in ["audit.jsonl", "record.jsonl"] {
        let text = std::fs::read_to_string(dir.join(log)).unwrap();
        assert!(text.is_empty() || text.ends_with('\n'), "{log}: {text:?}");
        for l in text.lines().filter(|l| !l.is_empty()) {
            serde_json::from_str::<Value>(l).unwrap_or_else(|e| panic!("{log}: {e}: {l}"));
        }
    }
    // Room again: readiness recovers, the gap is written, and the next interval is advised.
    std::fs::remove_file(&filler).unwrap();
    let (st, _) = c.get("/readyz").await;
    assert_eq!(st, 200);
    let (_, v) = c
        .post("/v1/snapshots", &snapshot(T0 + 3600.0 * 4.0, 40, 5))
        .await;
    let fifth = v["advice_id"].as_str().unwrap().to_string();
    eventually("the delivery after the gap", async || {
        d.delivered_keys().contains(&fifth)
    })
    .await;
    app.stop().await;
    let text = std::fs::read_to_string(dir.join("audit.jsonl")).unwrap();
    let lines: Vec<Value> = text
        .lines()
        .filter(|l| !l.is_empty())
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let gap = lines
        .iter()
        .find(|l| l["event"] == "audit_gap")
        .expect("a gap line");
    assert_eq!(gap["not_issued"], 3, "{gap}");
    let issued: Vec<&str> = lines
        .iter()
        .filter(|l| l["event"] == "issued")
        .map(|l| l["advice_id"].as_str().unwrap())
        .collect();
    assert_eq!(issued, [first.as_str(), fifth.as_str()]);
    let _ = std::process::Command::new("umount").arg(&dir).output();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn torn_log_tails_are_ended_counted_and_their_issued_advice_closed() {
    let dir = Scratch::new();
    let audit = dir.path("torn-audit.jsonl");
    let record = dir.path("torn-record.jsonl");
    std::fs::write(
        &audit,
        concat!(
            "{\"at\":1.0,\"event\":\"issued\",\"advice_id\":\"fleetrl-interval-5\",\"interval\":5,\"requests\":3}\n",
            "{\"at\":2.0,\"event\":\"issued\",\"advice_id\":\"fleetrl-interval-6\",\"interv"
        ),
    )
    .unwrap();
    std::fs::write(
        &record,
        concat!(
            "{\"fleet\":{\"day\":20435,\"vehicles\":40}}\n",
            "{\"request\":{\"id\":\"r-torn\",\"requ"
        ),
    )
    .unwrap();
    let mut cfg = config(&dir, "unused-torn.jsonl");
    cfg.audit_log = Some(audit.clone());
    cfg.record_log = Some(record.clone());
    let app = spawn_app(cfg, None).await;
    let c = app.client.clone();
    assert_eq!(
        c.metric("fleetrl_advice_dropped_total{reason=\"crash\"}")
            .await,
        2.0,
        "the whole issued record and the torn one"
    );
    assert_eq!(
        c.metric("fleetrl_log_torn_tails_total{log=\"audit\"}")
            .await,
        1.0
    );
    assert_eq!(
        c.metric("fleetrl_log_torn_tails_total{log=\"record\"}")
            .await,
        1.0
    );
    let (st, _) = c.post("/v1/snapshots", &snapshot(T0, 40, 5)).await;
    assert_eq!(st, 202);
    app.stop().await;
    // The fragment stands alone on its line; every line after it parses.
    for (path, fragment) in [(&audit, "\"interv"), (&record, "\"requ")] {
        let text = std::fs::read_to_string(path).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert!(lines[1].ends_with(fragment), "{text}");
        for l in &lines[2..] {
            serde_json::from_str::<Value>(l).unwrap_or_else(|e| panic!("{e}: {l}"));
        }
        assert!(lines.len() > 2, "{text}");
    }
    let text = std::fs::read_to_string(&audit).unwrap();
    let crashed: Vec<Value> = text
        .lines()
        .filter_map(|l| serde_json::from_str::<Value>(l).ok())
        .filter(|l| l["reason"] == "crash")
        .collect();
    let ids: Vec<&str> = crashed
        .iter()
        .map(|l| l["advice_id"].as_str().unwrap())
        .collect();
    assert_eq!(ids, ["fleetrl-interval-5", "fleetrl-interval-6"]);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn advice_nothing_posts_ends_not_posted_and_a_restart_raises_no_alarm() {
    let dir = Scratch::new();
    let cfg = config(&dir, "none.jsonl");
    let app = spawn_app(cfg.clone(), None).await;
    let c = app.client.clone();
    for k in 0..3 {
        c.post("/v1/snapshots", &snapshot(T0 + 3600.0 * k as f64, 40, 5))
            .await;
    }
    assert_eq!(
        c.metric("fleetrl_advice_not_posted_total{outcome=\"not_posted\"}")
            .await,
        3.0
    );
    app.stop().await;
    let events: Vec<String> = dir
        .jsonl("none.jsonl")
        .iter()
        .map(|l| l["event"].as_str().unwrap().to_string())
        .collect();
    assert_eq!(
        events,
        [
            "issued",
            "not_posted",
            "issued",
            "not_posted",
            "issued",
            "not_posted"
        ]
    );
    let app = spawn_app(cfg, None).await;
    let c = app.client.clone();
    assert_eq!(
        c.metric("fleetrl_advice_dropped_total{reason=\"crash\"}")
            .await,
        0.0
    );
    app.stop().await;
    assert_eq!(
        dir.jsonl("none.jsonl").len(),
        6,
        "nothing closed as a crash"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn probes_answer_within_a_second_while_2000_idle_connections_are_held() {
    let dir = Scratch::new();
    let app = spawn_app(config(&dir, "flood.jsonl"), None).await;
    let mut idle = Vec::new();
    for _ in 0..2000 {
        idle.push(
            tokio::net::TcpStream::connect(app.service.addr)
                .await
                .unwrap(),
        );
    }
    // Fresh connections, as a kubelet's probes come.
    for k in 0..20 {
        for path in ["/healthz", "/readyz"] {
            let http = reqwest::Client::builder()
                .pool_max_idle_per_host(0)
                .build()
                .unwrap();
            let probe = http
                .get(format!("http://{}{path}", app.service.addr))
                .send();
            let resp = tokio::time::timeout(Duration::from_secs(1), probe)
                .await
                .unwrap_or_else(|_| panic!("probe {k} {path} took over 1 s"))
                .unwrap_or_else(|e| panic!("probe {k} {path}: {e}"));
            assert_eq!(resp.status(), 200, "probe {k} {path}");
        }
    }
    let c = app.client.clone();
    assert!(c.metric("fleetrl_http_connections").await <= 1024.0);
    drop(idle);
    app.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_response_torn_mid_headers_is_labelled_as_such() {
    let dir = Scratch::new();
    let dispatcher = Dispatcher::start("127.0.0.1:0".parse().unwrap()).await;
    let app = spawn_app(config(&dir, "torn-response.jsonl"), Some(dispatcher)).await;
    let (c, d) = (app.client.clone(), app.dispatcher().clone());
    d.set(Mode::TornHeaders);
    c.post("/v1/snapshots", &snapshot(T0, 40, 5)).await;
    eventually("a torn attempt", async || {
        c.metric_or_zero("fleetrl_delivery_attempts_total{outcome=\"torn_response\"}")
            .await
            >= 1.0
    })
    .await;
    d.set(Mode::Ok);
    eventually("the retry delivered", async || {
        d.delivered_keys().len() == 1
    })
    .await;
    assert_eq!(
        c.metric_or_zero("fleetrl_delivery_attempts_total{outcome=\"connect_error\"}")
            .await,
        0.0,
        "it connected: the answer broke off"
    );
    app.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_client_that_writes_a_too_large_body_first_reads_the_413() {
    let dir = Scratch::new();
    use tokio::io::AsyncWriteExt;
    let app = spawn_app(config(&dir, "413.jsonl"), None).await;
    // 8 MiB against the tests' 256 KiB limit: far more than the kernel's socket buffers hold.
    let body = vec![b' '; 8 << 20];
    let mut t = tokio::net::TcpStream::connect(app.service.addr)
        .await
        .unwrap();
    let head = format!(
        "POST /v1/snapshots HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {}\r\n\
         Content-Type: application/json\r\nContent-Length: {}\r\n\r\n",
        super::TOKEN,
        body.len()
    );
    t.write_all(head.as_bytes()).await.unwrap();
    t.write_all(&body).await.expect("the whole body is read");
    let answer = read_response(&mut t).await;
    let answer = String::from_utf8_lossy(&answer);
    assert!(answer.starts_with("HTTP/1.1 413"), "{answer}");
    assert!(answer.contains("body_too_large"), "{answer}");
    app.stop().await;
}

/// One HTTP/1.1 response, its head and its `Content-Length` body (5 s at most).
async fn read_response(t: &mut tokio::net::TcpStream) -> Vec<u8> {
    use tokio::io::AsyncReadExt;
    let mut answer = Vec::new();
    let mut buf = [0u8; 4096];
    loop {
        if let Some(end) = answer.windows(4).position(|w| w == b"\r\n\r\n") {
            let head = String::from_utf8_lossy(&answer[..end]).to_ascii_lowercase();
            let len: usize = head
                .lines()
                .find_map(|l| l.strip_prefix("content-length:"))
                .and_then(|v| v.trim().parse().ok())
                .unwrap_or(0);
            if answer.len() >= end + 4 + len {
                return answer;
            }
        }
        match tokio::time::timeout(Duration::from_secs(5), t.read(&mut buf)).await {
            Ok(Ok(0)) | Err(_) => return answer,
            Ok(Ok(n)) => answer.extend_from_slice(&buf[..n]),
            Ok(Err(e)) => panic!("reading the answer: {e}"),
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_first_interval_after_a_restart_is_advised_once() {
    let dir = Scratch::new();
    let cfg = config(&dir, "restart.jsonl");
    let dispatcher = Dispatcher::start("127.0.0.1:0".parse().unwrap()).await;
    let app = spawn_app(cfg.clone(), Some(dispatcher)).await;
    let (c, d) = (app.client.clone(), app.dispatcher().clone());
    let (_, v) = c.post("/v1/snapshots", &snapshot(T0, 40, 5)).await;
    assert_eq!(v["advice_id"], format!("fleetrl-interval-{}", interval(T0)));
    eventually("the first", async || d.delivered_keys().len() == 1).await;
    app.stop().await;
    // Restarted before the next interval: its first snapshot is the first after the restart.
    let app = spawn_app(cfg.clone(), Some(d.clone())).await;
    let c = app.client.clone();
    let (_, v) = c.post("/v1/snapshots", &snapshot(T0 + 3600.0, 40, 5)).await;
    let second = format!("fleetrl-interval-{}", interval(T0 + 3600.0));
    assert_eq!(v["advice_id"], second.as_str(), "{v}");
    eventually("the second", async || d.delivered_keys().contains(&second)).await;
    app.stop().await;
    // Restarted mid-interval: that interval's advice is out already.
    let app = spawn_app(cfg, Some(d.clone())).await;
    let c = app.client.clone();
    let (st, v) = c.post("/v1/snapshots", &snapshot(T0 + 4000.0, 40, 5)).await;
    assert_eq!(st, 202, "{v}");
    assert!(v["advice_id"].is_null(), "{v}");
    app.stop().await;
    assert_eq!(d.delivered_keys().len(), 2);
    let issued = dir
        .jsonl("restart.jsonl")
        .iter()
        .filter(|l| l["event"] == "issued")
        .count();
    assert_eq!(issued, 2);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_far_future_snapshot_does_not_silence_the_service_past_a_restart() {
    let dir = Scratch::new();
    let cfg = config(&dir, "future.jsonl");
    let dispatcher = Dispatcher::start("127.0.0.1:0".parse().unwrap()).await;
    let app = spawn_app(cfg.clone(), Some(dispatcher)).await;
    let (c, d) = (app.client.clone(), app.dispatcher().clone());
    let (st, v) = c.post("/v1/snapshots", &snapshot(T0, 40, 5)).await;
    assert_eq!(st, 202, "{v}");
    // A snapshot ten years ahead (the snapshot clock takes the operator's word for the time).
    let future = T0 + 10.0 * 365.0 * 86_400.0;
    let (st, v) = c.post("/v1/snapshots", &snapshot(future, 40, 5)).await;
    assert_eq!(st, 202, "{v}");
    assert_eq!(
        v["advice_id"],
        format!("fleetrl-interval-{}", interval(future))
    );
    // In this process every real snapshot after it is stale: the operator's time went back.
    let (st, v) = c.post("/v1/snapshots", &snapshot(T0 + 3600.0, 40, 5)).await;
    assert_eq!(
        (st, v["error"]["code"].as_str()),
        (409, Some("stale_snapshot")),
        "{v}"
    );
    app.stop().await;
    // After a restart the real clock's next interval is advised, though the log's last advice
    // is of a later one.
    let app = spawn_app(cfg, Some(d.clone())).await;
    let c = app.client.clone();
    let (st, v) = c.post("/v1/snapshots", &snapshot(T0 + 3600.0, 40, 5)).await;
    assert_eq!(st, 202, "{v}");
    let next = format!("fleetrl-interval-{}", interval(T0 + 3600.0));
    assert_eq!(v["advice_id"], next.as_str(), "{v}");
    eventually("the next", async || d.delivered_keys().contains(&next)).await;
    app.stop().await;
}

/// An interval whose decision fails (the model's inference) is decided again by its next
/// snapshot: here once a working model is loaded, its advice goes out, once.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_interval_whose_inference_failed_is_decided_by_its_next_snapshot() {
    let dir = Scratch::new();
    let fixtures = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/onnx");
    let mut cfg = config(&dir, "inference.jsonl");
    // It loads (its probe of zeros is fine) and fails on every real observation.
    cfg.model = fixtures.join("nan_5x5_v6.onnx");
    cfg.models_dir = Some(fixtures);
    let dispatcher = Dispatcher::start("127.0.0.1:0".parse().unwrap()).await;
    let app = spawn_app(cfg, Some(dispatcher)).await;
    let (c, d) = (app.client.clone(), app.dispatcher().clone());
    let (st, v) = c.post("/v1/snapshots", &snapshot(T0, 40, 5)).await;
    assert_eq!(
        (st, v["error"]["code"].as_str()),
        (500, Some("inference_failed")),
        "{v}"
    );
    // Still failing: the same interval's next snapshot tries again, and fails again.
    let (st, v) = c.post("/v1/snapshots", &snapshot(T0 + 60.0, 40, 5)).await;
    assert_eq!(
        (st, v["error"]["code"].as_str()),
        (500, Some("inference_failed")),
        "{v}"
    );
    let (st, v) = c
        .post(
            "/v1/model/reload",
            &serde_json::json!({"file": "tiny_5x5_v6.onnx"}),
        )
        .await;
    assert_eq!(st, 200, "{v}");
    let (st, v) = c.post("/v1/snapshots", &snapshot(T0 + 120.0, 40, 5)).await;
    assert_eq!(st, 202, "{v}");
    let key = format!("fleetrl-interval-{}", interval(T0));
    assert_eq!(v["advice_id"], key.as_str(), "{v}");
    eventually("its delivery", async || {
        d.delivered_keys() == vec![key.clone()]
    })
    .await;
    // Decided now: the interval's later snapshots are not advised again.
    let (st, v) = c.post("/v1/snapshots", &snapshot(T0 + 180.0, 40, 5)).await;
    assert_eq!(st, 202, "{v}");
    assert!(v["advice_id"].is_null(), "{v}");
    app.stop().await;
}
