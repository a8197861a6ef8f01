//! `fleetrl serve`: the live service around the operator's own dispatcher.
//!
//! Snapshots come in over HTTP (`POST /v1/snapshots`); [`state::Aggregates`] keeps `V_t` and
//! `R_t` exactly as training defined them. At every rebalance interval (by the snapshots' time
//! or the wall clock, [`config::Clock`]) the ONNX policy decides, `G^-1` turns its per-cell
//! counts into rebalancing requests (0 passengers, origin = destination), and
//! [`delivery`] posts them to the dispatcher at least once. Guard rails: a cap on requests per
//! interval, the service area, a kill switch. Prometheus metrics at `/metrics`.
//!
//! Concurrency: one tokio runtime; shared state behind short `std::sync::Mutex` sections that
//! never span an `.await`; the model behind an `RwLock<Arc<_>>` so a reload swaps it atomically
//! while requests in flight finish on the old one. Shutdown (SIGINT/SIGTERM): `/readyz` turns
//! 503, the listener stops accepting, requests in flight finish, the delivery worker finishes
//! its attempt in flight and records the rest of the outbox as dropped (`shutdown`).

pub mod api;
pub mod auto;
pub mod body;
pub mod config;
pub mod delivery;
pub mod error;
pub mod jsonl;
mod listener;
pub mod lookahead;
pub mod map;
pub mod metrics;
pub mod proto;
pub mod recorded;
pub mod shadow;
pub mod shadow_runs;
pub mod state;

use crate::policy::OnnxPolicy;
use crate::rebalance::Observation;
use config::{Clock, Config};
use delivery::{Audit, DeliveryConfig, Outbox};
use error::{ApiError, ErrorKind};
use metrics::Metrics;
use state::{Advice, Aggregates, Area, Limits, Snapshot};
use std::path::{Path, PathBuf};

/// Where a snapshot comes from: the operator (over HTTP) or the shadow simulator.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Source {
    Operator,
    Simulator,
}
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, RwLock};
use std::time::Duration;
use tokio::sync::watch;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error(transparent)]
    Config(#[from] config::Error),
    #[error("loading the model {path}")]
    Model {
        path: String,
        source: crate::policy::onnx::Error,
    },
    #[error("opening the audit log {path}")]
    Audit {
        path: String,
        source: std::io::Error,
    },
    #[error("opening the record log {path}")]
    RecordLog {
        path: String,
        source: std::io::Error,
    },
    #[error("listening on {addr}")]
    Bind {
        addr: String,
        source: std::io::Error,
    },
    #[error("serving HTTP")]
    Serve(#[source] std::io::Error),
    #[error("the road network {path} (network, FLEETRL_NETWORK): {message}")]
    Network { path: String, message: String },
    #[error("shadow mode (dispatcher = \"sim:{scenario}\"): {message}")]
    Shadow { scenario: String, message: String },
}

/// The rebalance interval in effect, seconds: the configured one, else the model's
/// (`fleetrl.rebalance_interval_min`), else the paper's hour. A configured interval that differs
/// from the model's is served, with a warning: the model was evaluated at its own.
pub fn resolve_interval(
    configured: Option<Duration>,
    model: &crate::policy::onnx::ModelInfo,
) -> Duration {
    let trained = model
        .rebalance_interval_min
        .map(|m| Duration::from_secs(m as u64 * 60));
    match (configured, trained) {
        (Some(c), Some(t)) if c != t => {
            tracing::warn!(
                configured_s = c.as_secs(),
                model_s = t.as_secs(),
                model = %model.path,
                "rebalance_interval_s overrides the interval the model is meant to run at"
            );
            c
        }
        (Some(c), _) => c,
        (None, Some(t)) => t,
        (None, None) => Duration::from_secs(3600),
    }
}

/// How far ahead of this machine's clock a snapshot's time may be, with the wall clock.
pub const MAX_CLOCK_SKEW_S: f64 = 300.0;

struct Loaded {
    policy: Arc<OnnxPolicy>,
    loaded_at: f64,
}

/// An interval and the recorded days' forecast of it (`None`: no day recorded).
type CachedForecast = (i64, Option<recorded::RecordedForecast>);

/// Everything the handlers share.
pub struct App {
    pub cfg: Config,
    pub area: Area,
    pub metrics: Arc<Metrics>,
    pub audit: Arc<Audit>,
    pub outbox: Option<Arc<Outbox>>,
    model: RwLock<Loaded>,
    aggregates: Mutex<Aggregates>,
    /// The interval whose decision failed (inference), with its observation: the next snapshot
    /// of the same interval decides it again, so a failure loses no interval.
    failed_decision: Mutex<Option<(i64, Observation)>>,
    /// The latest advice as the map page shows it.
    map_history: Mutex<map::History>,
    latest: Mutex<Option<Advice>>,
    paused: AtomicBool,
    draining: AtomicBool,
    on_demand: AtomicU64,
    /// Wall-clock decisions taken ([`App::tick`]), advice or not.
    ticks: AtomicU64,
    shadow: shadow_runs::Registry,
    recorder: Mutex<recorded::Recorder>,
    /// The recorded days' forecast of the latest interval asked for, the window alone (`[0]`)
    /// and pooled (`[1]`): one scan of the record per interval and kind, however many
    /// on-demand advice and map frames ask.
    forecast: Mutex<[Option<CachedForecast>; 2]>,
    /// The last decisions' `R_t`: the policy's forecast where no day is recorded
    /// ([`crate::rebalance::RecentRequests`]).
    recent: Mutex<crate::rebalance::RecentRequests>,
    /// `rebalancer = "auto"`'s choice.
    pub auto: auto::Auto,
    /// With `rebalancer = "rl-lookahead"`, the latest snapshot (what its check starts from),
    /// and its latest decision's outcome.
    live: Mutex<Option<Arc<Snapshot>>>,
    pub lookahead: Mutex<Option<lookahead::LookaheadView>>,
    /// `rl-lookahead`'s recorded week, and what its days held when it was built.
    lookahead_week: Mutex<Option<lookahead::CachedWeek>>,
}

impl App {
    /// Loads and checks the model, sets up the area, metrics, audit log, recorded demand and
    /// outbox, in that order.
    ///
    /// # Errors
    /// A model that does not load or does not fit the configured area; an audit log or record
    /// log that cannot be opened; a road network or shadow scenario that does not fit.
    pub fn new(mut cfg: Config) -> Result<Self, Error> {
        let policy = load_policy(&cfg)?;
        cfg.rebalance_interval = Some(resolve_interval(cfg.rebalance_interval, policy.info()));
        let shadow = shadow_runs::Registry::default();
        let area = service_area(&cfg, &policy, &shadow)?;
        warn_if_open(&cfg);
        let metrics = Arc::new(Metrics::new());
        let audit = open_audit(&cfg, &metrics)?;
        let recorder = open_recorder(&cfg, &metrics)?;
        log_forecast(&cfg, &policy, &recorder);
        let outbox = matches!(cfg.target(), config::Target::Http(_))
            .then(|| Arc::new(Outbox::new(cfg.outbox_capacity)));
        let aggregates = aggregates(&cfg, &area);
        let app = Self {
            area,
            metrics,
            audit: Arc::new(audit),
            outbox,
            model: RwLock::new(Loaded {
                policy: Arc::new(policy),
                loaded_at: delivery::unix_now(),
            }),
            aggregates: Mutex::new(aggregates),
            failed_decision: Mutex::new(None),
            map_history: Mutex::new(map::History::default()),
            latest: Mutex::new(None),
            paused: AtomicBool::new(false),
            draining: AtomicBool::new(false),
            on_demand: AtomicU64::new(0),
            ticks: AtomicU64::new(0),
            shadow,
            recorder: Mutex::new(recorder),
            forecast: Mutex::new([None, None]),
            recent: Mutex::new(Default::default()),
            auto: auto::Auto::default(),
            live: Mutex::new(None),
            lookahead: Mutex::new(None),
            lookahead_week: Mutex::new(None),
            cfg,
        };
        app.publish_model_info();
        app.publish_rebalancer();
        Ok(app)
    }

    /// The rebalancer in the metrics (`fleetrl_rebalancer_info`) and, when it is a heuristic,
    /// in the log.
    fn publish_rebalancer(&self) {
        self.metrics
            .rebalancer_info
            .with_label_values(&[self.cfg.rebalancer.name()])
            .set(1);
        if self.cfg.rebalancer == config::Rebalancer::Auto {
            self.metrics
                .auto_choice
                .with_label_values(&[self.auto.current().name()])
                .set(1);
            if self.area.network.is_none() {
                tracing::warn!(
                    "rebalancer = auto replays recorded days on the road network, and none is \
                     configured (network, FLEETRL_NETWORK): the policy serves"
                );
            } else {
                tracing::info!(
                    "rebalancer = auto: the policy until the day's requests so far (every 3 h \
                     of the first day), then the recorded days, show a baseline better"
                );
            }
        } else if self.cfg.rebalancer == config::Rebalancer::RlLookahead {
            // Every outcome from 0, so a dashboard sees the ones that have not happened yet.
            for o in lookahead::Outcome::ALL {
                self.metrics.lookahead.with_label_values(&[o.name()]);
            }
            if self.area.network.is_none() {
                tracing::warn!(
                    "rebalancer = rl-lookahead runs the day on on the road network, and none is \
                     configured (network, FLEETRL_NETWORK): the policy serves unchecked"
                );
            } else {
                tracing::info!(
                    "rebalancer = rl-lookahead: the policy, each decision checked where the fleet \
                     is busy on the recorded days (snapshots must give each busy vehicle's free_at)"
                );
            }
        } else if self.cfg.rebalancer != config::Rebalancer::Rl {
            tracing::info!(
                rebalancer = self.cfg.rebalancer.name(),
                "the advice comes from a heuristic, not the policy (rebalancer, FLEETRL_REBALANCER)"
            );
        }
    }

    fn publish_model_info(&self) {
        let (policy, _) = self.model();
        let i = policy.info();
        self.metrics.model_info.reset();
        self.metrics
            .model_info
            .with_label_values(&[
                i.path.as_str(),
                &i.model_id,
                &i.scenario,
                &i.code_version,
                &i.layout,
            ])
            .set(1.0);
    }

    /// The clock intervals follow ([`Config::effective_clock`]).
    pub fn clock(&self) -> Clock {
        self.cfg.effective_clock()
    }

    fn rules(&self) -> state::AdviceRules {
        state::AdviceRules {
            max_fraction: self.cfg.max_fraction,
            seed: self.cfg.seed,
            interval_s: self.cfg.interval_s(),
        }
    }

    /// Counts `n` requests stamped later than an accepted snapshot (and taken at its time,
    /// [`state::clamp_future_requests`]).
    pub fn count_future_requests(&self, n: usize) {
        if n > 0 {
            self.metrics.future_requests.inc_by(n as u64);
        }
    }

    /// One snapshot through validation and the aggregates (what `POST /v1/snapshots` does);
    /// with the snapshot clock, the first snapshot of an interval is advised. Returns what was
    /// ingested, the observation that closed an interval, and the advice issued for it.
    /// `Source::Operator` snapshots are also recorded (the operator's demand, for recorded
    /// replays and training); the shadow simulator's are not: its demand is not the operator's.
    /// `future_requests` of its requests were stamped later than it (clamped by the caller):
    /// counted once it is taken.
    ///
    /// # Errors
    /// The snapshot's refusal, or an inference failure.
    pub fn ingest(
        &self,
        snap: &Snapshot,
        source: Source,
        future_requests: usize,
    ) -> Result<(state::Ingested, Option<Observation>, Option<Advice>), ApiError> {
        let start = std::time::Instant::now();
        let result = state::validate(snap, self.limits())
            .and_then(|()| self.check_clock(snap.time))
            .and_then(|()| {
                let mut agg = self.aggregates.lock().unwrap_or_else(|p| p.into_inner());
                agg.ingest(snap, &self.area)
            });
        let (ingested, closed) = match result {
            Ok(x) => {
                if self.cfg.rebalancer == config::Rebalancer::RlLookahead {
                    *self.live.lock().unwrap_or_else(|p| p.into_inner()) =
                        Some(Arc::new(snap.clone()));
                }
                x
            }
            Err(e) => {
                self.metrics
                    .snapshots
                    .with_label_values(&["rejected"])
                    .inc();
                return Err(e.into());
            }
        };
        self.metrics
            .snapshots
            .with_label_values(&["accepted"])
            .inc();
        self.count_future_requests(future_requests);
        self.metrics
            .snapshot_vehicles
            .observe(snap.vehicles.len() as f64);
        self.metrics
            .snapshot_requests
            .observe(snap.requests.len() as f64);
        self.metrics
            .outside_area
            .inc_by(ingested.outside_area as u64);
        let recorded = match source {
            Source::Operator => self
                .recorder
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .observe(snap),
            Source::Simulator => Ok((0, 0)),
        };
        match recorded {
            Ok((added, evicted)) => {
                self.metrics.recorded.inc_by(added as u64);
                self.metrics.recorded_evicted.inc_by(evicted as u64);
            }
            // The snapshot itself is fine: it is kept in memory and served; only the log lags.
            Err(e) => {
                self.metrics.record_log_errors.inc();
                tracing::error!(error = %e, "writing the record log failed");
            }
        }
        self.metrics
            .ingest_seconds
            .observe(start.elapsed().as_secs_f64());
        // Lines the audit log could not take yet are tried again with every snapshot.
        self.audit.writable();
        let mut advice = None;
        // The interval's decision: the observation this snapshot closed, else a decision of
        // this same interval that failed before.
        let retry = {
            let mut failed = self
                .failed_decision
                .lock()
                .unwrap_or_else(|p| p.into_inner());
            match failed.take() {
                Some((i, obs)) if closed.is_none() && i == ingested.interval => Some(obs),
                _ => None,
            }
        };
        if let Some(obs) = closed.as_ref().or(retry.as_ref())
            && self.clock() == Clock::Snapshot
        {
            // After a restart mid-interval, the operator's interval's advice may be out
            // already. The shadow simulator starts its days afresh: its intervals are new.
            if source == Source::Operator && self.audit.issued_since(ingested.interval) {
                tracing::info!(
                    interval = ingested.interval,
                    "this interval's advice was issued before the restart (audit log): not again"
                );
            } else {
                match self.issue(obs, ingested.interval) {
                    Ok(a) => advice = a,
                    Err(e) => {
                        tracing::error!(
                            interval = ingested.interval,
                            error = %e.message,
                            "deciding the interval failed: the next snapshot of the interval \
                             decides it again"
                        );
                        *self
                            .failed_decision
                            .lock()
                            .unwrap_or_else(|p| p.into_inner()) =
                            Some((ingested.interval, obs.clone()));
                        return Err(e);
                    }
                }
            }
        }
        Ok((ingested, closed, advice))
    }

    /// With the wall clock, a snapshot from the future (beyond [`MAX_CLOCK_SKEW_S`]) is refused:
    /// accepted, it would make every later real snapshot stale.
    fn check_clock(&self, time: f64) -> Result<(), state::Refusal> {
        let now = delivery::unix_now();
        if self.clock() == Clock::Wall && time > now + MAX_CLOCK_SKEW_S {
            return Err(state::Refusal {
                kind: ErrorKind::InvalidTime,
                message: format!(
                    "time {time} is {:.0} s ahead of this machine's clock ({now:.0}); more than {MAX_CLOCK_SKEW_S} s is refused (is the operator's clock right?)",
                    time - now
                ),
            });
        }
        Ok(())
    }

    /// Starts the aggregates afresh (a new simulated day in shadow mode).
    fn reset_aggregates(&self) {
        let fresh = Aggregates::new(&self.area, self.cfg.interval_s(), self.cfg.utc_offset_min);
        *self.aggregates.lock().unwrap_or_else(|p| p.into_inner()) = fresh;
        *self.map_history.lock().unwrap_or_else(|p| p.into_inner()) = map::History::default();
    }

    fn limits(&self) -> Limits {
        Limits {
            max_vehicles: self.cfg.max_vehicles,
            max_requests: self.cfg.max_requests,
        }
    }

    /// The model now serving and when it was loaded.
    pub fn model(&self) -> (Arc<OnnxPolicy>, f64) {
        let m = self.model.read().unwrap_or_else(|p| p.into_inner());
        (Arc::clone(&m.policy), m.loaded_at)
    }

    /// The folder `POST /v1/model/reload` loads files from by name: `models_dir`, else the
    /// configured model's folder.
    pub fn models_dir(&self) -> PathBuf {
        self.cfg.models_dir.clone().unwrap_or_else(|| {
            self.cfg
                .model
                .parent()
                .map(Path::to_path_buf)
                .unwrap_or_default()
        })
    }

    /// `name` in the models folder, when it is a plain, visible file name whose real path
    /// (symlinks followed) stays in the folder; `None` otherwise (the file may not exist: the
    /// caller's load then fails like any other refusal).
    fn models_file(&self, name: &str) -> Option<PathBuf> {
        let plain = !name.is_empty()
            && !name.starts_with('.')
            && !name.contains(['/', '\\'])
            && Path::new(name).file_name() == Some(std::ffi::OsStr::new(name));
        if !plain {
            return None;
        }
        let dir = self.models_dir();
        let path = dir.join(name);
        match (path.canonicalize(), dir.canonicalize()) {
            (Ok(real), Ok(dir)) if !real.starts_with(&dir) => None,
            _ => Some(path),
        }
    }

    /// Loads `path`, checks it against the area, and swaps it in; on any error the current
    /// model keeps serving.
    fn load_model(&self, path: &Path) -> Result<(), crate::policy::onnx::Error> {
        let policy = OnnxPolicy::load(path, self.cfg.onnxruntime.as_deref())?;
        fits(&policy, &self.area)?;
        if let Some(m) = policy.info().rebalance_interval_min
            && m as u64 * 60 != self.cfg.interval_s()
        {
            tracing::warn!(
                model_s = m as u64 * 60,
                in_effect_s = self.cfg.interval_s(),
                "the reloaded model is meant to run at another interval; the interval in effect \
                 stays until a restart"
            );
        }
        {
            let mut m = self.model.write().unwrap_or_else(|p| p.into_inner());
            *m = Loaded {
                policy: Arc::new(policy),
                loaded_at: delivery::unix_now(),
            };
        }
        self.publish_model_info();
        // The choice was made with the model before: the next interval makes it again.
        self.auto.reset();
        tracing::info!(path = %path.display(), "model reloaded");
        Ok(())
    }

    /// The forecast of interval `interval`'s requests per cell from the recorded days
    /// ([`recorded::Recorder::forecast`]; `pooled` for the policy and the map, the window
    /// alone for t-SAR and MCF), computed once per interval.
    fn forecast(&self, interval: i64, pooled: bool) -> Option<recorded::RecordedForecast> {
        if !self.cfg.forecast {
            return None;
        }
        let mut cache = self.forecast.lock().unwrap_or_else(|p| p.into_inner());
        let slot = &mut cache[usize::from(pooled)];
        if let Some((i, f)) = slot
            && *i == interval
        {
            return f.clone();
        }
        let interval_s = self.cfg.interval_s() as f64;
        let f = self
            .recorder
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .forecast(&self.area, interval as f64 * interval_s, interval_s, pooled);
        self.metrics
            .forecast_days
            .set(f.as_ref().map_or(0, |f| f.days as i64));
        *slot = Some((interval, f.clone()));
        f
    }

    /// `on_demand`: an advice asked for (`POST /v1/advice`), not the interval's decision.
    fn compute(
        &self,
        obs: &Observation,
        origins: &[Vec<crate::geom::Point>],
        advice_id: String,
        interval: i64,
        on_demand: bool,
    ) -> Result<Advice, ApiError> {
        let start = std::time::Instant::now();
        // The operator's dispatcher says whether a move keeps its vehicle in service.
        let obs = &Observation {
            diverting: self.cfg.divert_rebalancing,
            ..obs.clone()
        };
        let decided = self.decide(obs, interval, on_demand)?;
        let advice = state::advice_from(
            decided,
            obs,
            &self.area,
            self.rules(),
            advice_id,
            interval,
            origins,
        );
        self.metrics
            .inference_seconds
            .observe(start.elapsed().as_secs_f64());
        Ok(advice)
    }

    /// The configured rebalancer's per-cell counts for `obs` at `interval`
    /// ([`config::Rebalancer`]).
    fn decide(
        &self,
        obs: &Observation,
        interval: i64,
        on_demand: bool,
    ) -> Result<state::Decided, ApiError> {
        use crate::rebalance::{RebalanceAction, Rebalancer as _};
        let kind = match self.cfg.rebalancer {
            config::Rebalancer::Auto => self.auto.current(),
            k => k,
        };
        let heuristic = |counts: crate::grid::CountGrid, expected: f64| state::Decided {
            counts,
            expected,
            standing: obs.diverting,
            model: kind.name().to_string(),
            rebalancer: kind.name(),
        };
        let none = || heuristic(self.area.grid.zeros(), 0.0);
        // Every interval's decision keeps its R_t, whichever rebalancer runs, for the policy's
        // forecast from the day so far; an on-demand advice reads it and keeps nothing.
        let minute = interval * (self.cfg.interval_s() / 60).max(1) as i64;
        let from_today = {
            let mut recent = self.recent.lock().unwrap_or_else(|p| p.into_inner());
            if on_demand {
                recent.peek(obs.clone(), minute)
            } else {
                recent.fill(obs.clone(), minute)
            }
        };
        match kind {
            config::Rebalancer::Rl | config::Rebalancer::Auto | config::Rebalancer::RlLookahead => {
                let (policy, _) = self.model();
                let mut obs = obs.clone();
                if obs.forecast.is_none() {
                    // The recorded days' forecast, or else the day's last requests pooled.
                    obs.forecast = match self.forecast(interval, true) {
                        Some(f) => {
                            obs.one_way = f.one_way.map(|x| x as f32);
                            let mut per_cell = f.per_cell;
                            crate::rebalance::shrink_forecast(
                                &mut per_cell,
                                obs.waiting_requests.as_slice(),
                                f.evidence,
                                obs.free_vehicles.total(),
                            );
                            Some(per_cell)
                        }
                        None => from_today.forecast,
                    };
                }
                let counts = policy
                    .decide(&obs)
                    .map_err(|e| ApiError::new(ErrorKind::InferenceFailed, e.to_string()))?;
                Ok(state::Decided {
                    counts,
                    expected: policy.layout().expected_requests(&obs),
                    standing: crate::policy::standing_requests(&obs),
                    model: policy.info().model_id.clone(),
                    rebalancer: kind.name(),
                })
            }
            config::Rebalancer::None => Ok(none()),
            config::Rebalancer::PlusOne => {
                let mut rng =
                    <crate::rng::SimRng as rand::SeedableRng>::seed_from_u64(self.cfg.seed);
                Ok(match crate::rebalance::PlusOne.decide(obs, &mut rng) {
                    RebalanceAction::Cells(c) => heuristic(c, obs.waiting_requests.total() as f64),
                    _ => none(),
                })
            }
            config::Rebalancer::TSar | config::Rebalancer::Mcf => {
                // The recorded days' forecast of the interval, in whole requests per cell.
                let Some(f) = self.forecast(interval, false) else {
                    tracing::debug!(
                        interval,
                        rebalancer = kind.name(),
                        "no recorded day yet: no advice"
                    );
                    return Ok(none());
                };
                let exact: Vec<f64> = f.per_cell.iter().map(|&x| x as f64).collect();
                let total = exact.iter().sum::<f64>().round() as u64;
                let (nx, ny) = (self.area.grid.nx(), self.area.grid.ny());
                let target = crate::grid::CountGrid::apportion(nx, ny, &exact, total);
                let expected = total as f64;
                if kind == config::Rebalancer::TSar {
                    return Ok(heuristic(target, expected));
                }
                Ok(heuristic(self.min_cost_flow(obs, &target), expected))
            }
        }
    }

    /// Free vehicles above `target` in their cell move to the cells below it, at the least
    /// total straight-line distance between cell centres (`rebalance::mcf::transport`): the
    /// counts of the receiving cells. A solver failure moves nothing.
    fn min_cost_flow(
        &self,
        obs: &Observation,
        target: &crate::grid::CountGrid,
    ) -> crate::grid::CountGrid {
        let grid = &self.area.grid;
        let cost = crate::rebalance::mcf::centre_distances(grid.cell_count(), |c| {
            let p = grid.cell_center(crate::grid::CellId(c as u32));
            (p.x, p.y)
        });
        match crate::rebalance::mcf::flow_to_target(&obs.free_vehicles, target, &cost) {
            Ok(counts) => counts,
            Err(e) => {
                tracing::warn!(error = %e, "min-cost flow failed: no advice this interval");
                grid.zeros()
            }
        }
    }

    /// The interval's decision: advice computed, recorded and queued for delivery, unless the
    /// kill switch is on (then nothing is issued and `None` comes back).
    fn issue(&self, obs: &Observation, interval: i64) -> Result<Option<Advice>, ApiError> {
        if self.paused.load(Ordering::SeqCst) {
            tracing::info!(interval, "paused: no advice for this interval");
            return Ok(None);
        }
        let origins = self
            .aggregates
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .last_origins()
            .to_vec();
        // Only the interval's own decision starts a choice (on-demand advice names its own
        // time and fleet).
        if self.cfg.rebalancer == config::Rebalancer::Auto {
            self.refresh_auto(interval, obs.fleet_size as usize);
        }
        let mut advice = self.compute(
            obs,
            &origins,
            format!("fleetrl-interval-{interval}"),
            interval,
            false,
        )?;
        if self.cfg.rebalancer == config::Rebalancer::RlLookahead {
            let live = self.live.lock().unwrap_or_else(|p| p.into_inner()).clone();
            match live {
                Some(snap) => self.look_ahead(&mut advice, (obs, &snap), interval, false),
                None => tracing::warn!(interval, "rl-lookahead: no snapshot to look ahead from"),
            }
        }
        self.metrics.advice.with_label_values(&["loop"]).inc();
        self.metrics
            .rebalancing_requests
            .observe(advice.requests.len() as f64);
        self.metrics
            .rebalancing_requests_last
            .set(advice.requests.len() as i64);
        // No advice leaves without its `issued` record on disk.
        if self.audit.issue(&advice).is_err() {
            self.metrics
                .dropped
                .with_label_values(&["audit_unwritable"])
                .inc();
            tracing::debug!(
                interval,
                "the audit log cannot be written: no advice for this interval"
            );
            return Ok(None);
        }
        // The map's frame first: the map shows the latest advice with its moves.
        self.note_on_map(obs, &advice);
        *self.latest.lock().unwrap_or_else(|p| p.into_inner()) = Some(advice.clone());
        match (&self.outbox, self.cfg.target()) {
            (Some(outbox), _) => {
                if let Some(old) = outbox.push(advice.clone(), &self.metrics) {
                    delivery::drop_advice(&old, "outbox_full", 0, None, &self.metrics, &self.audit);
                }
            }
            (None, config::Target::Sim(_)) => {
                self.metrics.not_posted.with_label_values(&["served"]).inc();
                self.audit.record(
                    "served",
                    &advice,
                    None,
                    None,
                    Some("shadow mode: the bundled simulator's dispatcher serves it"),
                );
            }
            (None, _) => {
                self.metrics
                    .not_posted
                    .with_label_values(&["not_posted"])
                    .inc();
                self.audit.record(
                    "not_posted",
                    &advice,
                    None,
                    None,
                    Some("dispatcher = \"none\": GET /v1/advice/latest serves it"),
                );
            }
        }
        tracing::info!(
            advice = %advice.advice_id,
            requests = advice.requests.len(),
            free = advice.free_vehicles,
            "advice issued"
        );
        Ok(Some(advice))
    }

    /// The wall clock's decision at the start of `interval`, from the latest snapshot (none
    /// yet, or one older than an interval: no decision).
    fn tick(&self, interval: i64) {
        self.decide_at_tick(interval);
        self.ticks.fetch_add(1, Ordering::SeqCst);
    }

    /// The wall-clock ticks done so far: each is a decision taken, with or without advice.
    pub fn ticks(&self) -> u64 {
        self.ticks.load(Ordering::SeqCst)
    }

    fn decide_at_tick(&self, interval: i64) {
        let obs = {
            let mut agg = self.aggregates.lock().unwrap_or_else(|p| p.into_inner());
            let fresh = agg
                .time()
                .is_some_and(|t| delivery::unix_now() - t <= self.cfg.interval_s() as f64);
            if !fresh {
                tracing::warn!(interval, "no fresh snapshot: no advice for this interval");
                return;
            }
            agg.observe_at(interval, &self.area)
        };
        if let Err(e) = self.issue(&obs, interval) {
            tracing::error!(interval, message = %e.message, "advice failed");
        }
    }
}

/// The `Error::Model` of the configured model.
fn model_error(cfg: &Config, source: crate::policy::onnx::Error) -> Error {
    Error::Model {
        path: cfg.model.display().to_string(),
        source,
    }
}

/// The configured ONNX policy (`model`), through ONNX Runtime.
fn load_policy(cfg: &Config) -> Result<OnnxPolicy, Error> {
    OnnxPolicy::load(&cfg.model, cfg.onnxruntime.as_deref()).map_err(|e| model_error(cfg, e))
}

/// In shadow mode, the scenario's area (its box, and its network's speeds): shadow mode plays
/// a bundled scenario, so its area is the default, and a configured one must cover the
/// scenario's network (else every observation would be wrong).
fn shadow_area(cfg: &Config, shadow: &shadow_runs::Registry) -> Result<Option<Area>, Error> {
    let config::Target::Sim(name) = cfg.target() else {
        return Ok(None);
    };
    let shadow_err = |message: String| Error::Shadow {
        scenario: name.to_string(),
        message,
    };
    let source = shadow.source(name).map_err(shadow_err)?;
    let area = shadow::area_of(&source.day(1, 0)).map_err(|e| shadow_err(e.to_string()))?;
    let sim = area.bbox;
    if let Some(b) = cfg.bbox
        && !b.covers(&sim, 1e-9)
    {
        return Err(shadow_err(format!(
            "bbox {b} does not cover the scenario's area {sim}: unset bbox \
             (FLEETRL_BBOX) to use the scenario's, or widen it"
        )));
    }
    Ok(Some(area))
}

/// The service area: the configured box, else the shadow scenario's, else the model's
/// training box; on the operator's road network when one is configured (driven at its speeds,
/// else the shadow scenario's, else `speed_kmh`); checked against the policy's grid.
fn service_area(
    cfg: &Config,
    policy: &OnnxPolicy,
    shadow: &shadow_runs::Registry,
) -> Result<Area, Error> {
    let info = policy.info();
    let shadow_area = shadow_area(cfg, shadow)?;
    let shadow_bbox = shadow_area.as_ref().map(|a| a.bbox);
    let bbox = match (cfg.bbox, shadow_bbox, info.bbox_latlon) {
        (Some(b), _, _) => b,
        (None, Some(b), _) => b,
        (None, None, Some(b)) => b,
        (None, None, None) => {
            return Err(model_error(
                cfg,
                crate::policy::onnx::Error::Incompatible {
                    path: info.path.clone(),
                    message: "the model has no WGS84 box to serve by default; set the service \
                              area: bbox = [min_lat, min_lon, max_lat, max_lon] in the config \
                              or FLEETRL_BBOX"
                        .into(),
                },
            ));
        }
    };
    let mut area = Area::new(bbox, info.nx, info.ny).with_speed_kmh(cfg.speed_kmh);
    // Shadow mode drives at the scenario's speeds and cells (what `fleetrl eval` shows the
    // policy) when the service's grid is the scenario's.
    if let Some(sim) = &shadow_area {
        area.speed_mps = sim.speed_mps;
        if (sim.grid.nx(), sim.grid.ny()) == (info.nx, info.ny) && area.bbox == sim.bbox {
            area.cell_side_m = sim.cell_side_m;
        }
    }
    if let Some(path) = &cfg.network {
        area = on_road_network(area, path)?;
    }
    fits(policy, &area).map_err(|e| model_error(cfg, e))?;
    Ok(area)
}

/// `area` with the operator's road network at `path` (OSMnx node-link JSON): advice snaps to
/// its nodes.
fn on_road_network(area: Area, path: &Path) -> Result<Area, Error> {
    let net_err = |message: String| Error::Network {
        path: path.display().to_string(),
        message,
    };
    let (network, report) =
        crate::demand::import::osmnx_network(path).map_err(|e| net_err(crate::error_chain(&e)))?;
    let on_area = state::AreaNetwork::new(Arc::new(network), &area).map_err(net_err)?;
    let empty = (0..area.grid.cell_count())
        .filter(|&c| on_area.nodes_in(crate::grid::CellId(c as u32)) == 0)
        .count();
    tracing::info!(
        path = %path.display(),
        nodes = on_area.node_count(),
        cells_without_nodes = empty,
        import = %report,
        "advice snaps to the operator's road network"
    );
    Ok(area.with_network(on_area))
}

/// The loud warning of a service without a token (its config allows that on loopback only).
fn warn_if_open(cfg: &Config) {
    if cfg.token.is_none() && cfg.auth == config::Auth::Bearer {
        tracing::warn!(
            listen = %cfg.listen,
            "NO TOKEN: every write endpoint is open to anyone who can reach this loopback \
             address; set token (FLEETRL_TOKEN) before exposing the service"
        );
    }
}

/// The audit log (`audit_log`), its advice left open by a crash counted as dropped.
fn open_audit(cfg: &Config, metrics: &Arc<Metrics>) -> Result<Audit, Error> {
    let (audit, opened) =
        Audit::open(cfg.audit_log.as_deref(), Arc::clone(metrics)).map_err(|source| {
            Error::Audit {
                path: cfg
                    .audit_log
                    .as_deref()
                    .map(|p| p.display().to_string())
                    .unwrap_or_default(),
                source,
            }
        })?;
    metrics
        .dropped
        .with_label_values(&["crash"])
        .inc_by(opened.crashed as u64);
    if opened.torn.is_some() {
        metrics.log_torn_tails.with_label_values(&["audit"]).inc();
    }
    Ok(audit)
}

/// The recorded demand: in memory only, or read back from the record log (`record_log`),
/// its torn tail and unreadable lines counted.
fn open_recorder(cfg: &Config, metrics: &Metrics) -> Result<recorded::Recorder, Error> {
    let Some(path) = &cfg.record_log else {
        return Ok(recorded::Recorder::new(
            cfg.record_capacity,
            cfg.utc_offset_min,
        ));
    };
    let (rec, report) = recorded::Recorder::with_log(cfg.record_capacity, cfg.utc_offset_min, path)
        .map_err(|source| Error::RecordLog {
            path: path.display().to_string(),
            source,
        })?;
    if let Some(t) = &report.torn {
        metrics.log_torn_tails.with_label_values(&["record"]).inc();
        tracing::warn!(
            path = %path.display(),
            bytes = t.fragment.len(),
            "the record log ended in a torn line (a crash or a full disk mid-write): \
             the line is ended and skipped"
        );
    }
    if report.skipped > 0 {
        tracing::warn!(
            path = %path.display(),
            skipped = report.skipped,
            lines = ?report.skipped_lines,
            "record log: lines that do not parse were skipped"
        );
    }
    metrics.record_log_skipped.inc_by(report.skipped as u64);
    tracing::info!(requests = rec.len(), path = %path.display(), "recorded demand read back");
    Ok(rec)
}

/// Says in the log where a forecasting policy's forecast comes from.
fn log_forecast(cfg: &Config, policy: &OnnxPolicy, recorder: &recorded::Recorder) {
    if policy.layout().has_forecast() && !cfg.forecast {
        tracing::info!(
            "forecast = false: the policy reads the last interval's requests in its forecast's place"
        );
    } else if policy.layout().has_forecast() {
        tracing::info!(
            recorded_days = recorder.days().len(),
            "the policy's forecast of each interval comes from the recorded days before it \
             (the latest 7); until a day is recorded it reads the last interval's requests"
        );
    }
}

/// Fresh aggregates for `area`, deciding at the first snapshot; with the wall clock, on its
/// ticks.
fn aggregates(cfg: &Config, area: &Area) -> Aggregates {
    let agg = Aggregates::new(area, cfg.interval_s(), cfg.utc_offset_min).deciding_first();
    if cfg.effective_clock() == Clock::Wall {
        agg.wall_clock()
    } else {
        agg
    }
}

/// Whether `policy` can serve `area`: the same grid shape. A model trained on another box is
/// served all the same (transfer, the paper's point), with a notice in the log.
fn fits(policy: &OnnxPolicy, area: &Area) -> Result<(), crate::policy::onnx::Error> {
    policy.check_grid(area.grid.nx(), area.grid.ny())?;
    if !trained_here(policy, area) {
        let i = policy.info();
        tracing::info!(
            model = %i.path,
            trained_on = %i.scenario,
            model_bbox = ?i.bbox_latlon,
            area_bbox = ?area.bbox,
            "serving a model trained on another area (transfer): the policy is applied unchanged"
        );
    }
    Ok(())
}

/// Whether the model's training box is the service area (to 1e-4 degrees, ~10 m).
pub fn trained_here(policy: &OnnxPolicy, area: &Area) -> bool {
    policy.trained_on_latlon(area.bbox)
}

/// A running service: its address, and a handle to stop it.
pub struct Running {
    pub addr: std::net::SocketAddr,
    pub app: Arc<App>,
    shutdown: watch::Sender<bool>,
    task: tokio::task::JoinHandle<Result<(), Error>>,
}

impl Running {
    /// Serves until a signal (when started with `signals`) or [`stop`](Self::stop).
    ///
    /// # Errors
    /// The server's I/O error.
    pub async fn wait(self) -> Result<(), Error> {
        self.task.await.expect("the server task does not panic")
    }

    /// Graceful shutdown; waits until requests and the delivery in flight are done.
    ///
    /// # Errors
    /// The server's I/O error, if it failed.
    pub async fn stop(self) -> Result<(), Error> {
        let _ = self.shutdown.send(true);
        self.task.await.expect("the server task does not panic")
    }
}

/// Binds `cfg.listen` (port 0 picks one) and serves until [`Running::stop`] or, with
/// `signals`, SIGINT/SIGTERM.
///
/// # Errors
/// The model, audit log or listener errors of [`App::new`] and binding.
pub async fn start(cfg: Config, signals: bool) -> Result<Running, Error> {
    let app = Arc::new(App::new(cfg)?);
    let listener = tokio::net::TcpListener::bind(app.cfg.listen)
        .await
        .map_err(|source| Error::Bind {
            addr: app.cfg.listen.to_string(),
            source,
        })?;
    let addr = listener.local_addr().map_err(Error::Serve)?;
    let (shutdown, mut stop) = watch::channel(false);
    let (worker_stop, worker_stopped) = watch::channel(false);
    let worker = spawn_delivery(&app, worker_stopped);
    let ticker = spawn_ticker(&app);
    let live = match app.cfg.target() {
        config::Target::Sim(name) => {
            Some(shadow_runs::start_live(Arc::clone(&app), name.to_string()))
        }
        _ => None,
    };
    let router = api::router(Arc::clone(&app));
    let app2 = Arc::clone(&app);
    let metrics = Arc::clone(&app.metrics);
    let limits = listener::ConnLimits {
        header_timeout: app.cfg.header_timeout,
        max_connections: app.cfg.max_connections,
        drain_timeout: app.cfg.request_timeout + Duration::from_secs(1),
    };
    let task = tokio::spawn(async move {
        let wait = async move {
            if signals {
                tokio::select! {
                    _ = stop.wait_for(|s| *s) => {}
                    _ = shutdown_signal() => {}
                }
            } else {
                let _ = stop.wait_for(|s| *s).await;
            }
            // Readiness answers 503 on the same port for `drain` while everything else is
            // still served, so a load balancer stops sending before the listener closes.
            app2.draining.store(true, Ordering::SeqCst);
            let drain = app2.cfg.drain;
            tracing::info!(
                drain_s = drain.as_secs_f64(),
                "shutting down: /readyz answers 503"
            );
            tokio::time::sleep(drain).await;
            tracing::info!("shutting down: finishing requests in flight");
        };
        let served = listener::serve(listener, router, limits, &metrics, wait).await;
        if let Some(t) = ticker {
            t.abort();
        }
        if let Some(live) = live {
            live.stop();
        }
        let _ = worker_stop.send(true);
        if let Some(w) = worker {
            let _ = w.await;
        }
        served
    });
    tracing::info!(%addr, "fleetrl serving");
    Ok(Running {
        addr,
        app,
        shutdown,
        task,
    })
}

/// With an outbox (an HTTP dispatcher), the delivery worker, until `stopped`.
fn spawn_delivery(
    app: &Arc<App>,
    stopped: watch::Receiver<bool>,
) -> Option<tokio::task::JoinHandle<()>> {
    let outbox = app.outbox.as_ref()?;
    let cfg = DeliveryConfig {
        url: app.cfg.dispatcher.clone(),
        timeout: app.cfg.delivery_timeout,
        retry_initial: app.cfg.retry_initial,
        retry_max: app.cfg.retry_max,
        late_grace: app.cfg.late_grace,
        wall_clock_expiry: app.clock() == Clock::Wall,
    };
    Some(tokio::spawn(delivery::run(
        cfg,
        Arc::clone(outbox),
        Arc::clone(&app.metrics),
        Arc::clone(&app.audit),
        stopped,
    )))
}

/// With the wall clock, the task that decides at each interval boundary ([`App::tick`]);
/// it runs until aborted.
fn spawn_ticker(app: &Arc<App>) -> Option<tokio::task::JoinHandle<()>> {
    (app.clock() == Clock::Wall).then(|| {
        let app = Arc::clone(app);
        tokio::spawn(async move {
            loop {
                let now = delivery::unix_now();
                let every = app.cfg.interval_s() as f64;
                let next = ((now / every).floor() + 1.0) * every;
                tokio::time::sleep(Duration::from_secs_f64((next - now).max(0.0))).await;
                app.tick((next / every).round() as i64);
            }
        })
    })
}

async fn shutdown_signal() {
    let ctrl_c = tokio::signal::ctrl_c();
    #[cfg(unix)]
    {
        let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
            .expect("installing the SIGTERM handler");
        tokio::select! {
            _ = ctrl_c => {}
            _ = term.recv() => {}
        }
    }
    #[cfg(not(unix))]
    let _ = ctrl_c.await;
}
