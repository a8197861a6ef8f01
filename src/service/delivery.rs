//! At-least-once delivery of advice to the operator's dispatcher.
//!
//! Advice enters a bounded outbox (a new one beyond capacity drops the oldest, reason
//! `outbox_full`). One worker posts the front item as JSON with an `Idempotency-Key` header (the
//! advice id, one per interval, so the dispatcher can discard duplicates of a retried post), a
//! timeout per attempt, and retries 5xx, 408, 429, timeouts, connection errors and torn
//! responses with exponential backoff. It gives up when the advice goes stale: when a newer
//! advice exists or its interval is over (reason `stale`). Other 4xx answers are final (reason
//! `rejected`), and so is a 3xx: redirects are never followed, since a redirected POST reaches
//! another service (or, turned into a GET, no one).
//!
//! Every advice ends `delivered`, `delivered_late` (the dispatcher accepted an attempt after its
//! timeout, seen within `late_grace`), `dropped` with its reason, or, when nothing posts it,
//! `not_posted` (`dispatcher = "none"`) or `served` (shadow mode's simulator applies it). Each
//! is counted in the metrics and appended to the audit log, whose `issued` record is on disk
//! before delivery starts ([`Audit::issue`]). On shutdown the attempt in flight finishes or
//! times out (it is never started again), and it and everything still queued are recorded as
//! dropped (reason `shutdown`) without another attempt: the exit waits for one attempt's
//! timeout, and for the late window of an attempt that timed out, at most.

use super::jsonl::{JsonlFile, Torn};
use super::metrics::Metrics;
use super::state::Advice;
use serde::Serialize;
use std::collections::VecDeque;
use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::sync::Notify;

/// The JSONL audit log: one line per event of an advice's life.
///
/// Writes that fail (a full disk) are counted (`fleetrl_audit_log_write_errors_total`), make
/// the service unready (`/readyz` 503 `audit_log_unwritable`) and are logged once per outage.
/// While the log cannot be written no advice is issued ([`Audit::issue`] fails), and outcome
/// lines wait in memory (up to [`MAX_PENDING_LINES`]); every later write, snapshot and
/// readiness probe tries them again. When the log takes them, an `audit_gap` line first says
/// how long it was unwritable and what it missed.
pub struct Audit {
    log: Option<Mutex<AuditLog>>,
    /// Whether the latest write reached the log.
    writable: AtomicBool,
    metrics: Arc<Metrics>,
    /// The latest advice and their fates, newest last (the map page's timeline).
    recent: Mutex<VecDeque<RecentAdvice>>,
}

struct AuditLog {
    file: JsonlFile,
    /// Outcome lines not written yet, oldest first.
    pending: VecDeque<String>,
    /// Since when the log has been unwritable, and what it missed.
    outage: Option<Outage>,
    /// The interval of the last `issued` record (in the log, or issued since).
    last_issued_interval: Option<i64>,
}

#[derive(Clone, Copy, Debug)]
struct Outage {
    since: f64,
    not_issued: u64,
    lines_lost: u64,
}

/// Outcome lines kept in memory while the audit log cannot be written; beyond it the oldest
/// are lost (and counted in the `audit_gap` line).
pub const MAX_PENDING_LINES: usize = 10_000;

/// One advice as the audit log last told of it.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct RecentAdvice {
    pub advice_id: String,
    pub interval: i64,
    pub requests: usize,
    /// `issued`, `delivered`, `delivered_late`, `dropped`, `not_posted` or `served`.
    pub outcome: String,
    /// Why it was dropped.
    pub reason: Option<String>,
    /// The dispatcher accepted it after an attempt had timed out (the outcome is then
    /// `delivered_late`).
    pub delivered_late: bool,
}

/// Advice kept for [`Audit::recent`].
pub const RECENT_ADVICE: usize = 48;

/// The audit events that close an advice (its fate).
pub const OUTCOMES: [&str; 5] = [
    "delivered",
    "delivered_late",
    "dropped",
    "not_posted",
    "served",
];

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
    /// What decided the advice (on `issued`).
    #[serde(skip_serializing_if = "Option::is_none")]
    rebalancer: Option<&'a str>,
}

/// What [`Audit::open`] found in an existing log.
#[derive(Debug, Default)]
pub struct AuditOpened {
    /// Advice `issued` without an outcome, now recorded `dropped` (reason `crash`).
    pub crashed: usize,
    /// The log's unterminated last line (repaired), if it had one.
    pub torn: Option<Torn>,
}

impl Audit {
    /// Appends to `path` (created when missing); `None` keeps no log.
    ///
    /// A last line without its newline (a crash or a full disk mid-write) is ended first, so the
    /// next record stands on its own line; when it is a torn `issued` record whose advice id
    /// can be read, that advice counts as open. An advice is recorded `issued` before its
    /// delivery starts, so after a crash (SIGKILL, power loss) the log names every advice whose
    /// outcome was never written: each gets a `dropped` line with reason `crash` now, before
    /// anything else is appended.
    ///
    /// # Errors
    /// The file cannot be read, opened for appending, or repaired.
    pub fn open(
        path: Option<&Path>,
        metrics: Arc<Metrics>,
    ) -> std::io::Result<(Self, AuditOpened)> {
        let Some(p) = path else {
            return Ok((
                Self {
                    log: None,
                    writable: AtomicBool::new(true),
                    metrics,
                    recent: Mutex::default(),
                },
                AuditOpened::default(),
            ));
        };
        let text = match std::fs::read(p) {
            Ok(t) => String::from_utf8_lossy(&t).into_owned(),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => String::new(),
            Err(e) => return Err(e),
        };
        let (file, torn) = JsonlFile::open(p)?;
        let scan = scan_outcomes(&text);
        let audit = Self {
            log: Some(Mutex::new(AuditLog {
                file,
                pending: VecDeque::new(),
                outage: None,
                last_issued_interval: scan.last_issued_interval,
            })),
            writable: AtomicBool::new(true),
            metrics,
            recent: Mutex::default(),
        };
        if let Some(t) = &torn {
            match torn_issued(&t.fragment) {
                Some(id) => tracing::warn!(
                    path = %p.display(),
                    bytes = t.fragment.len(),
                    advice = %id,
                    "the audit log ended in a torn `issued` record: the line is ended, and advice \
                     {id} is closed as dropped (crash)"
                ),
                None => tracing::warn!(
                    path = %p.display(),
                    bytes = t.fragment.len(),
                    "the audit log ended in a torn line (a crash or a full disk mid-write): the \
                     line is ended and skipped"
                ),
            }
        }
        for (id, interval, requests) in &scan.open {
            audit.write(&AuditLine {
                at: unix_now(),
                event: "dropped",
                advice_id: id,
                interval: *interval,
                requests: *requests,
                reason: Some("crash"),
                attempts: None,
                detail: Some("the service stopped before this advice's outcome was recorded"),
                rebalancer: None,
            });
            tracing::warn!(advice = %id, "advice without an outcome after a crash: recorded dropped (crash)");
        }
        Ok((
            audit,
            AuditOpened {
                crashed: scan.open.len(),
                torn,
            },
        ))
    }

    /// Records `advice` as `issued`, on disk (`fdatasync`) before this returns, after any
    /// outcome lines still waiting. Nothing may deliver an advice this refuses.
    ///
    /// # Errors
    /// The log cannot be written (the failure is counted, and readiness turns 503).
    pub fn issue(&self, advice: &Advice) -> std::io::Result<()> {
        let line = AuditLine {
            rebalancer: Some(&advice.rebalancer),
            ..AuditLine::of("issued", advice, None, None, None)
        };
        if let Some(log) = &self.log {
            let mut log = log.lock().unwrap_or_else(|p| p.into_inner());
            let written = log
                .flush_pending()
                .and_then(|()| log.file.append(line_of(&line).as_bytes(), true));
            if let Err(e) = self.settle(&mut log, written) {
                if let Some(o) = &mut log.outage {
                    o.not_issued += 1;
                }
                return Err(e);
            }
            log.last_issued_interval = Some(advice.interval);
        }
        self.remember(&line);
        Ok(())
    }

    /// Whether the latest advice issued, by this process or, per the log, before a restart, is
    /// of `interval`: a restart mid-interval. An earlier interval is advised: the operator's
    /// clock went back (a replay started over, or one far-future snapshot was advised before
    /// the restart), and only advising it again keeps the service from staying silent.
    pub fn issued_since(&self, interval: i64) -> bool {
        self.log.as_ref().is_some_and(|log| {
            let log = log.lock().unwrap_or_else(|p| p.into_inner());
            log.last_issued_interval == Some(interval)
        })
    }

    /// Appends an event of `advice`'s life (an outcome, or `delivered_late`). When the log
    /// cannot take it, it waits in memory for the next write that succeeds.
    pub fn record(
        &self,
        event: &str,
        advice: &Advice,
        reason: Option<&str>,
        attempts: Option<u32>,
        detail: Option<&str>,
    ) {
        self.write(&AuditLine::of(event, advice, reason, attempts, detail));
    }

    /// Whether the audit log takes writes: `true` when the latest write did, or when the lines
    /// that waited are written now (each call tries them again).
    pub fn writable(&self) -> bool {
        if self.writable.load(Ordering::SeqCst) {
            return true;
        }
        let Some(log) = &self.log else { return true };
        let mut log = log.lock().unwrap_or_else(|p| p.into_inner());
        let written = log.flush_pending();
        self.settle(&mut log, written).is_ok()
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
            "issued" => {}
            event => {
                entry.delivered_late |= event == "delivered_late";
                entry.outcome = event.to_string();
                entry.reason = line.reason.map(str::to_string);
            }
        }
    }

    fn write(&self, line: &AuditLine<'_>) {
        self.remember(line);
        let Some(log) = &self.log else { return };
        let mut log = log.lock().unwrap_or_else(|p| p.into_inner());
        if log.pending.len() == MAX_PENDING_LINES {
            log.pending.pop_front();
            if let Some(o) = &mut log.outage {
                o.lines_lost += 1;
            }
        }
        log.pending.push_back(line_of(line));
        let written = log.flush_pending();
        // A failure is counted and said; the line waits in `pending`.
        let _ = self.settle(&mut log, written);
    }

    /// Counts and says what a write's `result` means for the log's health, and returns it.
    fn settle(&self, log: &mut AuditLog, result: std::io::Result<()>) -> std::io::Result<()> {
        match &result {
            Ok(()) => {
                self.metrics.audit_log_writable.set(1);
                if !self.writable.swap(true, Ordering::SeqCst) {
                    tracing::info!(
                        "the audit log takes writes again; the waiting outcomes are written"
                    );
                }
            }
            Err(e) => self.failed(log, e),
        }
        result
    }

    fn failed(&self, log: &mut AuditLog, e: &std::io::Error) {
        self.metrics.audit_log_write_errors.inc();
        self.metrics.audit_log_writable.set(0);
        if log.outage.is_none() {
            log.outage = Some(Outage {
                since: unix_now(),
                not_issued: 0,
                lines_lost: 0,
            });
        }
        if self.writable.swap(false, Ordering::SeqCst) {
            tracing::error!(
                error = %e,
                "the audit log cannot be written: no advice is issued, /readyz answers 503, and \
                 outcomes wait in memory until it can (said once per outage)"
            );
        }
    }
}

impl AuditLog {
    /// Writes the waiting lines, after an `audit_gap` line when the log was unwritable.
    fn flush_pending(&mut self) -> std::io::Result<()> {
        if self.pending.is_empty() && self.outage.is_none() {
            return Ok(());
        }
        let mut text = String::new();
        if let Some(o) = self.outage {
            let now = unix_now();
            text.push_str(
                &serde_json::json!({
                    "at": now,
                    "event": "audit_gap",
                    "since": o.since,
                    "seconds": now - o.since,
                    "not_issued": o.not_issued,
                    "lines_lost": o.lines_lost,
                    "detail": "the audit log could not be written from `since` until now; no advice was issued meanwhile",
                })
                .to_string(),
            );
            text.push('\n');
        }
        for l in &self.pending {
            text.push_str(l);
        }
        self.file.append(text.as_bytes(), false)?;
        self.pending.clear();
        self.outage = None;
        Ok(())
    }
}

impl<'a> AuditLine<'a> {
    /// An event of `advice`'s life, now.
    fn of(
        event: &'a str,
        advice: &'a Advice,
        reason: Option<&'a str>,
        attempts: Option<u32>,
        detail: Option<&'a str>,
    ) -> Self {
        Self {
            at: unix_now(),
            event,
            advice_id: &advice.advice_id,
            interval: advice.interval,
            requests: advice.requests.len(),
            reason,
            attempts,
            detail,
            rebalancer: None,
        }
    }
}

fn line_of(line: &AuditLine<'_>) -> String {
    let mut text = serde_json::to_string(line).expect("plain data");
    text.push('\n');
    text
}

/// The advice id of a torn `issued` record, when the fragment has it whole.
fn torn_issued(fragment: &str) -> Option<String> {
    if !fragment.contains("\"event\":\"issued\"") {
        return None;
    }
    let rest = fragment.split_once("\"advice_id\":\"")?.1;
    let (id, _) = rest.split_once('"')?;
    (!id.is_empty()).then(|| id.to_string())
}

/// A leading integer field of a torn line (`"interval":12,`), when it is whole.
fn torn_number(fragment: &str, key: &str) -> Option<i64> {
    let rest = fragment.split_once(&format!("\"{key}\":"))?.1;
    let end = rest.find([',', '}'])?;
    rest[..end].trim().parse().ok()
}

struct Scan {
    /// `(id, interval, requests)` of the advice issued and never closed, in order.
    open: Vec<(String, i64, usize)>,
    last_issued_interval: Option<i64>,
}

/// The advice of an existing audit log that were `issued` and never given an outcome, in
/// order. A line that does not parse is skipped, except a torn `issued` record whose advice id
/// is whole: that advice is open.
fn scan_outcomes(text: &str) -> Scan {
    let mut open: Vec<(String, i64, usize)> = Vec::new();
    let mut last_issued_interval = None;
    for line in text.lines() {
        let Ok(v) = serde_json::from_str::<serde_json::Value>(line) else {
            if let Some(id) = torn_issued(line) {
                let interval = torn_number(line, "interval").unwrap_or(0);
                open.push((
                    id,
                    interval,
                    torn_number(line, "requests").unwrap_or(0) as usize,
                ));
            }
            continue;
        };
        let Some(id) = v["advice_id"].as_str() else {
            continue;
        };
        match v["event"].as_str() {
            Some("issued") => {
                let interval = v["interval"].as_i64().unwrap_or(0);
                last_issued_interval = Some(interval);
                open.push((
                    id.to_string(),
                    interval,
                    v["requests"].as_u64().unwrap_or(0) as usize,
                ))
            }
            Some(e) if OUTCOMES.contains(&e) => open.retain(|o| o.0 != id),
            _ => {}
        }
    }
    Scan {
        open,
        last_issued_interval,
    }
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

/// The late windows of one advice's timed-out attempts: how many are still open, and whether
/// one of them was accepted.
#[derive(Default)]
struct Late {
    open: AtomicUsize,
    accepted: AtomicBool,
    closed: Notify,
}

impl Late {
    /// Waits until every late window is closed; returns whether one was accepted.
    async fn settled(&self) -> bool {
        loop {
            let closed = self.closed.notified();
            if self.open.load(Ordering::SeqCst) == 0 {
                return self.accepted.load(Ordering::SeqCst);
            }
            closed.await;
        }
    }
}

/// One POST of `advice`. The worker waits `cfg.timeout` for the answer; past it the attempt
/// counts as timed out, but the request stays open for `cfg.late_grace` more, so a dispatcher
/// that accepts it late is seen (`late`): the advice's fate is then `delivered_late`. The
/// idempotency key lets the dispatcher discard the copies a retry sends.
async fn attempt(
    client: &reqwest::Client,
    cfg: &DeliveryConfig,
    advice: &Advice,
    metrics: &Arc<Metrics>,
    late: &Arc<Late>,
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
            late.open.fetch_add(1, Ordering::SeqCst);
            let (late, id) = (Arc::clone(late), advice.advice_id.clone());
            tokio::spawn(async move {
                if let Ok(Ok(resp)) = call.await
                    && resp.status().is_success()
                {
                    late.accepted.store(true, Ordering::SeqCst);
                    tracing::warn!(advice = %id, "the dispatcher accepted an attempt after its timeout");
                }
                late.open.fetch_sub(1, Ordering::SeqCst);
                late.closed.notify_waiters();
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
            } else if status.is_redirection() {
                let to = resp
                    .headers()
                    .get(reqwest::header::LOCATION)
                    .and_then(|v| v.to_str().ok())
                    .unwrap_or("nowhere");
                Attempt::Rejected(format!(
                    "dispatcher answered {status}, a redirect to {to}: redirects are not followed"
                ))
            } else if status.is_server_error() || status.as_u16() == 408 || status.as_u16() == 429 {
                Attempt::Retry("http_error", format!("dispatcher answered {status}"))
            } else {
                Attempt::Rejected(format!("dispatcher answered {status}"))
            }
        }
        Err(e) if e.is_timeout() => Attempt::Retry("timeout", format!("timed out: {e}")),
        Err(e) if e.is_connect() => Attempt::Retry("connect_error", error_chain(&e)),
        // Connected, but the answer broke off (closed mid-headers or mid-body).
        Err(e) => Attempt::Retry("torn_response", error_chain(&e)),
    };
    let label = match &outcome {
        Attempt::Delivered => "ok",
        Attempt::Retry(kind, _) => kind,
        Attempt::Rejected(_) => "http_error",
    };
    metrics.delivery_attempts.with_label_values(&[label]).inc();
    outcome
}

fn error_chain(e: &(dyn std::error::Error + 'static)) -> String {
    let mut text = e.to_string();
    let mut cur = e.source();
    while let Some(s) = cur {
        text.push_str(": ");
        text.push_str(&s.to_string());
        cur = s.source();
    }
    text
}

/// The delivery worker: runs until `shutdown` is notified, then records what is left.
///
/// Once shutdown is signalled no attempt starts: the one in flight finishes or times out, and
/// it (unless it was delivered) and every queued advice are dropped with reason `shutdown`.
/// An advice given up on while an attempt's late window is open gets its fate when the window
/// closes: `delivered_late` if the dispatcher accepted it, else `dropped`. The check is explicit
/// at each decision point rather than left to `select!`, which picks at random among ready
/// branches (a stored wake-up from a queued advice could win over the shutdown and start
/// another attempt).
pub async fn run(
    cfg: DeliveryConfig,
    outbox: Arc<Outbox>,
    metrics: Arc<Metrics>,
    audit: Arc<Audit>,
    shutdown: tokio::sync::watch::Receiver<bool>,
) {
    let client = reqwest::Client::builder()
        .connect_timeout(cfg.timeout)
        .redirect(reqwest::redirect::Policy::none())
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
    let mut settling: Vec<tokio::task::JoinHandle<()>> = Vec::new();
    // At shutdown, the late windows still open get one attempt's timeout to close.
    let (cutoff, cutoff_rx) = tokio::sync::watch::channel(false);
    'outer: loop {
        settling.retain(|t| !t.is_finished());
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
        let late = Arc::new(Late::default());
        let give_up = |reason: &'static str, attempts: u32, detail: Option<String>| {
            let (late, advice) = (Arc::clone(&late), advice.clone());
            let (metrics, audit) = (Arc::clone(&metrics), Arc::clone(&audit));
            let mut cut = cutoff_rx.clone();
            tokio::spawn(async move {
                let accepted = tokio::select! {
                    accepted = late.settled() => accepted,
                    _ = cut.wait_for(|c| *c) => late.accepted.load(Ordering::SeqCst),
                };
                if accepted {
                    record_late(&advice, attempts, &metrics, &audit);
                } else {
                    drop_advice(
                        &advice,
                        reason,
                        attempts,
                        detail.as_deref(),
                        &metrics,
                        &audit,
                    );
                }
            })
        };
        let mut delay = cfg.retry_initial;
        let mut attempts = 0u32;
        loop {
            if late.accepted.load(Ordering::SeqCst) {
                record_late(&advice, attempts, &metrics, &audit);
                continue 'outer;
            }
            if stopping() {
                settling.push(give_up("shutdown", attempts, None));
                break 'outer;
            }
            if outbox.newest() > advice.interval
                || (cfg.wall_clock_expiry && unix_now() >= advice.expires_at)
            {
                settling.push(give_up("stale", attempts, None));
                continue 'outer;
            }
            attempts += 1;
            if attempts > 1 {
                metrics.delivery_retries.inc();
            }
            match attempt(&client, &cfg, &advice, &metrics, &late).await {
                Attempt::Delivered => {
                    metrics.delivered.inc();
                    audit.record("delivered", &advice, None, Some(attempts), None);
                    continue 'outer;
                }
                Attempt::Rejected(detail) => {
                    settling.push(give_up("rejected", attempts, Some(detail)));
                    continue 'outer;
                }
                Attempt::Retry(_, detail) => {
                    if stopping() {
                        settling.push(give_up("shutdown", attempts, Some(detail)));
                        break 'outer;
                    }
                    tracing::warn!(advice = %advice.advice_id, attempts, %detail, "delivery failed; retrying");
                    // The backoff is waited out. It ends early only when the advice goes stale
                    // (a newer one is queued, or with the wall clock its interval ends) or an
                    // earlier attempt was accepted late: the loop's top then gives up or
                    // records the fate. (A wake-up from the outbox can be one stored by the
                    // push of this very advice.)
                    let now = tokio::time::Instant::now();
                    let mut until = now + delay;
                    if cfg.wall_clock_expiry {
                        let left = (advice.expires_at - unix_now()).max(0.0);
                        until = until.min(now + Duration::from_secs_f64(left));
                    }
                    loop {
                        // Made before the check, so an acceptance after it still wakes the wait.
                        let closed = late.closed.notified();
                        if late.accepted.load(Ordering::SeqCst) {
                            break;
                        }
                        tokio::select! {
                            biased;
                            _ = &mut stop => {
                                settling.push(give_up("shutdown", attempts, Some(detail)));
                                break 'outer;
                            }
                            _ = tokio::time::sleep_until(until) => break,
                            _ = outbox.notify.notified() => {
                                if outbox.newest() > advice.interval {
                                    break;
                                }
                            }
                            _ = closed => {}
                        }
                    }
                    delay = (delay * 2).min(cfg.retry_max);
                }
            }
        }
    }
    for advice in outbox.drain(&metrics) {
        drop_advice(&advice, "shutdown", 0, None, &metrics, &audit);
    }
    let all = async {
        while let Some(t) = settling.last_mut() {
            let _ = t.await;
            settling.pop();
        }
    };
    if tokio::time::timeout(cfg.timeout, all).await.is_err() {
        let _ = cutoff.send(true);
        for t in settling {
            let _ = t.await;
        }
    }
}

/// The fate `delivered_late`: the dispatcher accepted an attempt after its timeout.
fn record_late(advice: &Advice, attempts: u32, metrics: &Metrics, audit: &Audit) {
    metrics.delivered_late.inc();
    audit.record(
        "delivered_late",
        advice,
        None,
        Some(attempts),
        Some("the dispatcher accepted an attempt after its timeout"),
    );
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
