//! One running service per test (zero-to-production's `spawn_app`): [`spawn_app`] starts the
//! real server on port 0 with a [`config`] whose files live in the test's own [`Scratch`]
//! folder, and hands back its client and, where the test has one, the loopback dispatcher it
//! posts to. [`eventually`] waits until a condition holds, with a deadline.

use super::Client;
use super::dispatcher::Dispatcher;
use fleetrl::service::config::{Clock, Config};
use fleetrl::service::{self, Running};
use serde_json::Value;
use std::path::PathBuf;
use std::time::Duration;

pub const TOKEN: &str = "test-token-7f3a";

/// A test's folder under `CARGO_TARGET_TMPDIR`, removed with everything in it when dropped.
pub struct Scratch(tempfile::TempDir);

impl Default for Scratch {
    fn default() -> Self {
        let dir = tempfile::Builder::new()
            .prefix("service-")
            .tempdir_in(env!("CARGO_TARGET_TMPDIR"))
            .expect("a folder under CARGO_TARGET_TMPDIR");
        Self(dir)
    }
}

impl Scratch {
    pub fn new() -> Self {
        Self::default()
    }

    /// `name` in the folder.
    pub fn path(&self, name: &str) -> PathBuf {
        self.0.path().join(name)
    }

    /// The JSON lines of the file `name` (none while it does not exist).
    pub fn jsonl(&self, name: &str) -> Vec<Value> {
        std::fs::read_to_string(self.path(name))
            .unwrap_or_default()
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect()
    }
}

/// The tests' service: loopback on port 0, the shipped policy, the snapshot clock, a token,
/// fast delivery retries, no dispatcher (`none`; [`spawn_app`] sets one), and the audit log
/// `audit` in `dir`.
pub fn config(dir: &Scratch, audit: &str) -> Config {
    assert!(
        fleetrl::policy::runtime::locate(None).is_some(),
        "no ONNX Runtime: {}",
        fleetrl::policy::runtime::how_to_get()
    );
    Config {
        listen: "127.0.0.1:0".parse().unwrap(),
        token: Some(TOKEN.into()),
        model: PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("models/policy.onnx"),
        clock: Clock::Snapshot,
        dispatcher: "none".into(),
        delivery_timeout: Duration::from_millis(500),
        retry_initial: Duration::from_millis(50),
        retry_max: Duration::from_millis(200),
        audit_log: Some(dir.path(audit)),
        max_body_bytes: 256 << 10,
        max_vehicles: 500,
        max_requests: 500,
        drain: Duration::ZERO,
        // The hour the tests' times and `fleetrl eval`'s default use (the shipped model is
        // served every 30 min; the tests that check that set None).
        rebalance_interval: Some(Duration::from_secs(3600)),
        ..Config::default()
    }
}

/// A service the test talks to over real HTTP on loopback.
pub struct TestApp {
    pub service: Running,
    pub client: Client,
    /// The loopback dispatcher the service posts its advice to, with its record of every post
    /// received (`Dispatcher::record`); `None` when the test has none.
    pub dispatcher: Option<Dispatcher>,
}

impl TestApp {
    /// The loopback dispatcher.
    ///
    /// # Panics
    /// When the app was spawned without one.
    pub fn dispatcher(&self) -> &Dispatcher {
        self.dispatcher.as_ref().expect("spawned with a dispatcher")
    }

    /// Graceful shutdown, waiting for the requests and the delivery in flight.
    pub async fn stop(self) {
        self.service.stop().await.unwrap();
    }
}

/// Starts the service of `cfg`, posting to `dispatcher` when there is one (it sets
/// `cfg.dispatcher` to its URL).
pub async fn spawn_app(mut cfg: Config, dispatcher: Option<Dispatcher>) -> TestApp {
    if let Some(d) = &dispatcher {
        cfg.dispatcher = d.url();
    }
    let service = service::start(cfg, false).await.unwrap();
    let client = Client::new(&service);
    TestApp {
        service,
        client,
        dispatcher,
    }
}

/// Polls `f` every 25 ms until it holds; panics naming `what` after 10 s.
pub async fn eventually(what: &str, mut f: impl AsyncFnMut() -> bool) {
    let deadline = std::time::Instant::now() + Duration::from_secs(10);
    while std::time::Instant::now() < deadline {
        if f().await {
            return;
        }
        tokio::time::sleep(Duration::from_millis(25)).await;
    }
    panic!("timed out waiting for: {what}");
}
