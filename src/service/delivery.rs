//! At-least-once delivery of advice to the operator's dispatcher.
//!
//! Advice enters a bounded outbox (a new one beyond capacity drops the oldest, reason
//! `outbox_full`). One worker posts the front item as JSON with an `Idempotency-Key` header (the
//! advice id, one per interval, so the dispatcher can discard duplicates of a retried post), a
//! timeout per attempt, and retries 5xx, 408, 429, timeouts and connection errors with
//! exponential backoff. It gives up when the advice goes stale: when a newer advice exists or
//! its interval is over (reason `stale`). Other 4xx answers are final (reason `rejected`).
//! Every advice ends `delivered` or `dropped` with its reason, counted in the metrics and
//! appended to the audit log. On shutdown the attempt in flight finishes or times out (it is
//! never started again), and it and everything still queued are recorded as dropped (reason
//! `shutdown`) without another attempt: the exit waits for one attempt's timeout at most.

use super::metrics::Metrics;
use super::state::Advice;
use serde::Serialize;
use std::collections::VecDeque;
use std::io::Write;
use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::sync::Notify;

/// The JSONL audit log: one line per event of an advice's life.
pub struct Audit {
    file: Option<Mutex<std::fs::File>>,
    /// The latest advice and their fates, newest last (the map page's timeline).
    recent: Mutex<VecDeque<RecentAdvice>>,
}

/// One advice as the audit log last told of it.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct RecentAdvice {
    pub advice_id: String,
    pub interval: i64,
    pub requests: usize,
    /// `issued`, `delivered` or `dropped`.
    pub outcome: String,
    /// Why it was dropped.
    pub reason: Option<String>,
    /// The dispatcher accepted it after the attempt had been given up on.
    pub delivered_late: bool,
}

/// Advice kept for [`Audit::recent`].
pub const RECENT_ADVICE: usize = 48;

#[derive(Serialize)]
struct AuditLine<'a> {
    at: f64,
    event: &'a str,
    advice_id: &'a str,
    interval: i64,
    requests: usize,
    #[serde(skip_serializing_if = "Option::is_none")]
    reason: Option<&'a str>,
    #[serde(skip_serializing_if = "Option::is_none")]
    attempts: Option<u32>,
    #[serde(skip_serializing_if = "Option::is_none")]
    detail: Option<&'a str>,
}

impl Audit {
    /// Appends to `path` (created when missing); `None` keeps no log.
    ///
    /// An advice is recorded `issued` before its delivery starts, so after a crash (SIGKILL,
    /// power loss) the log names every advice whose outcome was never written: each gets a
    /// `dropped` line with reason `crash` now, before anything else is appended. Returns the
    /// log and how many were closed so.
    ///
    /// # Errors
    /// The file cannot be read or opened for appending.
    pub fn open(path: Option<&Path>) -> std::io::Result<(Self, usize)> {
        let Some(p) = path else {
            return Ok((
                Self {
                    file: None,
                    recent: Mutex::default(),
                },
                0,
            ));
        };
        let open = open_outcomes(p)?;
        let audit = Self {
            recent: Mutex::default(),
            file: Some(Mutex::new(
                std::fs::OpenOptions::new()
                    .create(true)
                    .append(true)
                    .open(p)?,
            )),
        };
        for (id, interval, requests) in &open {
            audit.write(&AuditLine {
                at: unix_now(),
                event: "dropped",
                advice_id: id,
                interval: *interval,
                requests: *requests,
                reason: Some("crash"),
                attempts: None,
                detail: Some("the service stopped before this advice's outcome was recorded"),
            });
            tracing::warn!(advice = %id, "advice without an outcome after a crash: recorded dropped (crash)");
        }
        Ok((audit, open.len()))
    }

    pub fn record(
        &self,
        event: &str,
        advice: &Advice,
        reason: Option<&str>,
        attempts: Option<u32>,
        detail: Option<&str>,
    ) {
        self.write(&AuditLine {
            at: unix_now(),
            event,
            advice_id: &advice.advice_id,
            interval: advice.interval,
            requests: advice.requests.len(),
            reason,
            attempts,
            detail,
        });
    }

    /// The latest [`RECENT_ADVICE`] advice with their fates, oldest first.
    pub fn recent(&self) -> Vec<RecentAdvice> {
        let recent = self.recent.lock().unwrap_or_else(|p| p.into_inner());
        recent.iter().cloned().collect()
    }

    fn remember(&self, line: &AuditLine<'_>) {
        let mut recent = self.recent.lock().unwrap_or_else(|p| p.into_inner());
        let known = recent
            .iter_mut()
            .rev()
            .find(|r| r.advice_id == line.advice_id);
        let entry = match known {
            Some(e) => e,
            None => {
                if recent.len() == RECENT_ADVICE {
                    recent.pop_front();
                }
                recent.push_back(RecentAdvice {
                    advice_id: line.advice_id.to_string(),
                    interval: line.interval,
                    requests: line.requests,
                    outcome: "issued".into(),
                    reason: None,
                    delivered_late: false,
                });
                recent.back_mut().expect("just pushed")
            }
        };
        match line.event {
            "delivered_late" => entry.delivered_late = true,
            "issued" => {}
            event => {
                entry.outcome = event.to_string();
                entry.reason = line.reason.map(str::to_string);
            }
        }
    }

    fn write(&self, line: &AuditLine<'_>) {
        self.remember(line);
        let Some(file) = &self.file else { return };
        let mut text = serde_json::to_string(line).expect("plain data");
        text.push('\n');
        let mut f = file.lock().unwrap_or_else(|p| p.into_inner());
        if let Err(e) = f.write_all(text.as_bytes()).and_then(|_| f.flush()) {
            tracing::error!(error = %e, "writing the audit log");
        }
    }
}

/// The advice of an existing audit log that were `issued` and never `delivered` or `dropped`,
/// in order: `(id, interval, requests)`. Lines that do not parse (a torn last line) are skipped.
fn open_outcomes(path: &Path) -> std::io::Result<Vec<(String, i64, usize)>> {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(e),
    };
    let mut open: Vec<(String, i64, usize)> = Vec::new();
    for line in text.lines() {
        let Ok(v) = serde_json::from_str::<serde_json::Value>(line) else {
            continue;
        };
        let Some(id) = v["advice_id"].as_str() else {
            continue;
        };
        match v["event"].as_str() {
            Some("issued") => open.push((
                id.to_string(),
                v["interval"].as_i64().unwrap_or(0),
                v["requests"].as_u64().unwrap_or(0) as usize,
            )),
            Some("delivered") | Some("dropped") => open.retain(|o| o.0 != id),
            _ => {}
        }
    }
    Ok(open)
}

pub fn unix_now() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs_f64())
        .unwrap_or(0.0)
}

/// Delivery settings.
#[derive(Clone, Debug)]
pub struct DeliveryConfig {
    pub url: String,
    pub timeout: Duration,
    pub retry_initial: Duration,
    pub retry_max: Duration,
    /// How long a timed-out attempt's request stays open to see a late acceptance.
    pub late_grace: Duration,
    /// Whether `expires_at` is wall-clock time (the wall clock) or snapshot time (replays:
    /// only a newer advice makes one stale).
    pub wall_clock_expiry: bool,
}

/// The bounded outbox shared by the enqueuing side and the worker.
pub struct Outbox {
    queue: Mutex<VecDeque<Advice>>,
    notify: Notify,
    /// The newest interval enqueued: anything older is stale.
    newest: Mutex<i64>,
    capacity: usize,
}

impl Outbox {
    pub fn new(capacity: usize) -> Self {
        Self {
            queue: Mutex::new(VecDeque::new()),
            notify: Notify::new(),
            newest: Mutex::new(i64::MIN),
            capacity,
        }
    }

    /// Queues `advice`; returns the advice it pushed out, if the outbox was full.
    pub fn push(&self, advice: Advice, metrics: &Metrics) -> Option<Advice> {
        {
            let mut newest = self.newest.lock().unwrap_or_else(|p| p.into_inner());
            *newest = (*newest).max(advice.interval);
        }
        let mut q = self.queue.lock().unwrap_or_else(|p| p.into_inner());
        q.push_back(advice);
        let out = (q.len() > self.capacity).then(|| q.pop_front()).flatten();
        metrics.outbox_depth.set(q.len() as i64);
        drop(q);
        self.notify.notify_one();
        out
    }

    fn pop(&self, metrics: &Metrics) -> Option<Advice> {
        let mut q = self.queue.lock().unwrap_or_else(|p| p.into_inner());
        let a = q.pop_front();
        metrics.outbox_depth.set(q.len() as i64);
        a
    }

    fn newest(&self) -> i64 {
        *self.newest.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Empties the outbox (shutdown).
    pub fn drain(&self, metrics: &Metrics) -> Vec<Advice> {
        let mut q = self.queue.lock().unwrap_or_else(|p| p.into_inner());
        let all: Vec<Advice> = q.drain(..).collect();
        metrics.outbox_depth.set(0);
        all
    }
}

enum Attempt {
    Delivered,
    Retry(&'static str, String),
    Rejected(String),
}

/// One POST of `advice`. The worker waits `cfg.timeout` for the answer; past it the attempt
/// counts as timed out, but the request stays open for `cfg.late_grace` more, so a dispatcher
/// that accepts it late is seen: that is recorded (`delivered_late` in the audit log and
/// `fleetrl_advice_delivered_late_total`) beside the advice's fate. The idempotency key lets
/// the dispatcher discard the copies a retry then sends.
async fn attempt(
    client: &reqwest::Client,
    cfg: &DeliveryConfig,
    advice: &Advice,
    attempt_no: u32,
    metrics: &Arc<Metrics>,
    audit: &Arc<Audit>,
) -> Attempt {
    let start = Instant::now();
    let send = client
        .post(&cfg.url)
        .header("Idempotency-Key", &advice.advice_id)
        .timeout(cfg.timeout + cfg.late_grace)
        .json(advice)
        .send();
    let mut call = tokio::spawn(send);
    let sent = match tokio::time::timeout(cfg.timeout, &mut call).await {
        Ok(joined) => joined.unwrap_or_else(|e| panic!("the delivery request panicked: {e}")),
        Err(_) => {
            let (metrics2, audit2, late) = (Arc::clone(metrics), Arc::clone(audit), advice.clone());
            tokio::spawn(async move {
                if let Ok(Ok(resp)) = call.await
                    && resp.status().is_success()
                {
                    metrics2.delivered_late.inc();
                    audit2.record(
                        "delivered_late",
                        &late,
                        None,
                        Some(attempt_no),
                        Some("the dispatcher accepted this attempt after its timeout"),
                    );
                    tracing::warn!(advice = %late.advice_id, attempt_no, "the dispatcher accepted an attempt after its timeout");
                }
            });
            metrics
                .delivery_seconds
                .observe(start.elapsed().as_secs_f64());
            metrics
                .delivery_attempts
                .with_label_values(&["timeout"])
                .inc();
            return Attempt::Retry(
                "timeout",
                format!("no answer within {:.1} s", cfg.timeout.as_secs_f64()),
            );
        }
    };
    metrics
        .delivery_seconds
        .observe(start.elapsed().as_secs_f64());
    let outcome = match sent {
        Ok(resp) => {
            let status = resp.status();
            if status.is_success() {
                Attempt::Delivered
            } else if status.is_server_error() || status.as_u16() == 408 || status.as_u16() == 429 {
                Attempt::Retry("http_error", format!("dispatcher answered {status}"))
            } else {
                Attempt::Rejected(format!("dispatcher answered {status}"))
            }
        }
        Err(e) if e.is_timeout() => Attempt::Retry("timeout", format!("timed out: {e}")),
        Err(e) => Attempt::Retry("connect_error", format!("{e}")),
    };
    let label = match &outcome {
        Attempt::Delivered => "ok",
        Attempt::Retry(kind, _) => kind,
        Attempt::Rejected(_) => "http_error",
    };
    metrics.delivery_attempts.with_label_values(&[label]).inc();
    outcome
}

/// The delivery worker: runs until `shutdown` is notified, then records what is left.
///
/// Once shutdown is signalled no attempt starts: the one in flight finishes or times out, and
/// it (unless it was delivered) and every queued advice are dropped with reason `shutdown`.
/// The check is explicit at each decision point rather than left to `select!`, which picks at
/// random among ready branches (a stored wake-up from a queued advice could win over the
/// shutdown and start another attempt).
pub async fn run(
    cfg: DeliveryConfig,
    outbox: Arc<Outbox>,
    metrics: Arc<Metrics>,
    audit: Arc<Audit>,
    shutdown: tokio::sync::watch::Receiver<bool>,
) {
    let client = reqwest::Client::builder()
        .connect_timeout(cfg.timeout)
        .build()
        .expect("an HTTP client with default TLS");
    let stopping = {
        let rx = shutdown.clone();
        move || *rx.borrow()
    };
    let mut stop_rx = shutdown;
    let mut stop = Box::pin(async move {
        let _ = stop_rx.wait_for(|s| *s).await;
    });
    'outer: loop {
        if stopping() {
            break;
        }
        let advice = match outbox.pop(&metrics) {
            Some(a) => a,
            None => {
                tokio::select! {
                    biased;
                    _ = &mut stop => break,
                    _ = outbox.notify.notified() => continue,
                }
            }
        };
        let mut delay = cfg.retry_initial;
        let mut attempts = 0u32;
        loop {
            if stopping() {
                drop_advice(&advice, "shutdown", attempts, None, &metrics, &audit);
                break 'outer;
            }
            if outbox.newest() > advice.interval
                || (cfg.wall_clock_expiry && unix_now() >= advice.expires_at)
            {
                drop_advice(&advice, "stale", attempts, None, &metrics, &audit);
                continue 'outer;
            }
            attempts += 1;
            if attempts > 1 {
                metrics.delivery_retries.inc();
            }
            match attempt(&client, &cfg, &advice, attempts, &metrics, &audit).await {
                Attempt::Delivered => {
                    metrics.delivered.inc();
                    audit.record("delivered", &advice, None, Some(attempts), None);
                    continue 'outer;
                }
                Attempt::Rejected(detail) => {
                    drop_advice(
                        &advice,
                        "rejected",
                        attempts,
                        Some(&detail),
                        &metrics,
                        &audit,
                    );
                    continue 'outer;
                }
                Attempt::Retry(_, detail) => {
                    if stopping() {
                        drop_advice(
                            &advice,
                            "shutdown",
                            attempts,
                            Some(&detail),
                            &metrics,
                            &audit,
                        );
                        break 'outer;
                    }
                    tracing::warn!(advice = %advice.advice_id, attempts, %detail, "delivery failed; retrying");
                    tokio::select! {
                        biased;
                        _ = &mut stop => {
                            drop_advice(&advice, "shutdown", attempts, Some(&detail), &metrics, &audit);
                            break 'outer;
                        }
                        _ = tokio::time::sleep(delay) => {}
                        _ = outbox.notify.notified() => {}
                    }
                    delay = (delay * 2).min(cfg.retry_max);
                }
            }
        }
    }
    for advice in outbox.drain(&metrics) {
        drop_advice(&advice, "shutdown", 0, None, &metrics, &audit);
    }
}

pub fn drop_advice(
    advice: &Advice,
    reason: &str,
    attempts: u32,
    detail: Option<&str>,
    metrics: &Metrics,
    audit: &Audit,
) {
    metrics.dropped.with_label_values(&[reason]).inc();
    audit.record("dropped", advice, Some(reason), Some(attempts), detail);
    tracing::info!(advice = %advice.advice_id, reason, attempts, "advice dropped");
}
