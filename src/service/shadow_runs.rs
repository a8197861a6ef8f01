//! Shadow runs over HTTP (`POST /v1/shadow/runs`, `GET /v1/shadow/runs/{id}`) and the live
//! shadow mode (`dispatcher = "sim:<scenario>"`), both on [`super::shadow`].
//!
//! A replay job runs one day through the service's snapshot and advice functions, and the same
//! day without rebalancing; one job at a time, on a blocking thread. The day is a bundled
//! scenario's, or one local day of the demand the service recorded from live snapshots
//! ([`super::recorded`]) on a bundled scenario's network.
//! The live mode makes the simulator the operator of this very service: its snapshots go
//! through [`App::ingest`], the same call `POST /v1/snapshots` makes, and the advice the
//! service issues goes back to the simulator's dispatcher; day after day (seeds `seed`,
//! `seed + 1`, ...), at `shadow_speed` simulated minutes per wall-clock minute. Each finished
//! day is recorded as run `live-<day>` with its counterfactual, and sets the shadow KPI gauges.

use super::body::json_body;
use super::error::{ApiError, ErrorKind};
use super::recorded::{self, RecordedDay};
use super::shadow::{self, DAY_START, Demand, Error, Served, ShadowReport, ShadowSpec};
use super::{App, state};
use crate::demand::{DAY_S, Scenario};
use crate::eval::ScenarioSource;
use crate::scenario;
use axum::body::Body;
use axum::extract::{Path, State};
use axum::http::{HeaderMap, StatusCode};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap, VecDeque};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

#[derive(Clone, Debug, Serialize)]
pub struct Run {
    pub id: String,
    /// `running`, `done` or `failed`.
    pub status: &'static str,
    pub spec: ShadowSpec,
    pub started_at: f64,
    pub finished_at: Option<f64>,
    pub report: Option<ShadowReport>,
    pub error: Option<String>,
    /// Recorded demand: what the replay made of the day's requests.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub recorded: Option<RecordedDay>,
}

/// Runs kept for `GET /v1/shadow/runs/{id}`; beyond it the oldest is forgotten.
const KEPT_RUNS: usize = 256;

#[derive(Default)]
pub struct Registry {
    runs: Mutex<(BTreeMap<String, Run>, VecDeque<String>)>,
    next: AtomicU64,
    busy: AtomicBool,
    sources: Mutex<HashMap<String, Arc<dyn ScenarioSource>>>,
}

impl Registry {
    /// The latest finished live shadow days (`live-N`), oldest first, at most `n`: id, the
    /// policy's and the counterfactual's wait of the objective (minutes).
    pub fn live_days(&self, n: usize) -> Vec<(String, f64, f64)> {
        let guard = self.runs.lock().unwrap_or_else(|p| p.into_inner());
        let (runs, order) = &*guard;
        let mut days: Vec<(String, f64, f64)> = order
            .iter()
            .rev()
            .filter(|id| id.starts_with("live-"))
            .filter_map(|id| {
                let r = runs.get(id)?.report.as_ref()?;
                Some((id.clone(), r.policy.wait_min, r.counterfactual.wait_min))
            })
            .take(n)
            .collect();
        days.reverse();
        days
    }

    fn put(&self, run: Run) {
        let mut guard = self.runs.lock().unwrap_or_else(|p| p.into_inner());
        let (runs, order) = &mut *guard;
        if runs.insert(run.id.clone(), run.clone()).is_none() {
            order.push_back(run.id);
            while order.len() > KEPT_RUNS {
                if let Some(old) = order.pop_front() {
                    runs.remove(&old);
                }
            }
        }
    }

    /// The bundled scenario `name`, loaded once and kept.
    ///
    /// # Errors
    /// The scenario's loading error, as one line.
    pub fn source(&self, name: &str) -> Result<Arc<dyn ScenarioSource>, String> {
        if let Some(s) = self
            .sources
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .get(name)
        {
            return Ok(Arc::clone(s));
        }
        let loaded = scenario::load(
            name,
            &scenario::default_data_dir(),
            scenario::Options::default(),
        )
        .map_err(|e| crate::error_chain(&e))?;
        let source: Arc<dyn ScenarioSource> = Arc::from(loaded.source);
        self.sources
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .insert(name.to_string(), Arc::clone(&source));
        Ok(source)
    }
}

fn publish(app: &App, report: &ShadowReport) {
    for (run, k) in [
        ("policy", &report.policy),
        ("counterfactual", &report.counterfactual),
    ] {
        for (kpi, v) in [
            ("wait_min", k.wait_min),
            ("mean_wait_min", k.mean_wait_min),
            ("pickup_wait_min", k.pickup_wait_min),
            ("p95_wait_min", k.p95_wait_min),
            ("failed_rate", k.failed_rate),
            ("empty_km_share", k.empty_km_share),
        ] {
            app.metrics.shadow_kpi.with_label_values(&[run, kpi]).set(v);
        }
    }
}

/// Trips and vehicles of a shadow day: given, else the model's training size, else 15,000 /
/// 250.
fn size(app: &App, trips: Option<usize>, vehicles: Option<usize>) -> (usize, usize) {
    let (policy, _) = app.model();
    let info = policy.info();
    (
        trips.or(info.trips.parse().ok()).unwrap_or(15_000),
        vehicles.or(info.vehicles.parse().ok()).unwrap_or(250),
    )
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunRequest {
    scenario: Option<String>,
    #[serde(default)]
    demand: Demand,
    day: Option<String>,
    trips: Option<usize>,
    vehicles: Option<usize>,
    seed: Option<u64>,
}

pub async fn post_run(
    State(app): State<Arc<App>>,
    headers: HeaderMap,
    body: Body,
) -> Result<(StatusCode, axum::Json<Run>), ApiError> {
    let req: RunRequest = json_body(app.cfg.max_body_bytes, &headers, body).await?;
    let (policy, _) = app.model();
    let name = match (&req.scenario, req.demand) {
        (Some(s), _) => s.clone(),
        // Recorded demand replays on the network the model was trained on.
        (None, Demand::Recorded) => policy.info().scenario.clone(),
        // No scenario: the one shadow mode plays, else the model's own.
        (None, Demand::Scenario) => match app.cfg.target() {
            super::config::Target::Sim(name) => name.to_string(),
            _ => policy.info().scenario.clone(),
        },
    };
    if !scenario::ON_A_MAP.contains(&name.as_str()) {
        return Err(ApiError::new(
            ErrorKind::UnknownScenario,
            format!(
                "no scenario {name:?} on a map; available: {}",
                scenario::ON_A_MAP.join(", ")
            ),
        ));
    }
    match req.demand {
        Demand::Scenario if req.day.is_some() => {
            return Err(ApiError::new(
                ErrorKind::InvalidField,
                "day is for recorded demand only",
            ));
        }
        Demand::Recorded if req.trips.is_some() => {
            return Err(ApiError::new(
                ErrorKind::InvalidField,
                "trips is not for recorded demand: the day's recorded requests are replayed",
            ));
        }
        _ => {}
    }
    // From here on this request holds the one shadow slot; dropping `busy` frees it.
    let busy = Busy::take(&app)?;
    let recorded = match req.demand {
        Demand::Scenario => None,
        Demand::Recorded => Some(recorded_day(&app, &req)?),
    };
    let (trips, vehicles) = match &recorded {
        None => size(&app, req.trips, req.vehicles),
        Some(day) => {
            let fleet = (day.fleet > 0).then_some(day.fleet.min(MAX_VEHICLES));
            (
                day.requests.len(),
                size(&app, None, req.vehicles.or(fleet)).1,
            )
        }
    };
    if !(1..=1_000_000).contains(&trips) || !(1..=MAX_VEHICLES).contains(&vehicles) {
        return Err(ApiError::new(
            ErrorKind::InvalidField,
            format!("trips must be within 1..=1000000 and vehicles within 1..={MAX_VEHICLES}"),
        ));
    }
    let id = format!("run-{}", app.shadow.next.fetch_add(1, Ordering::SeqCst));
    let run = Run {
        id: id.clone(),
        status: "running",
        spec: ShadowSpec {
            scenario: name,
            demand: req.demand,
            trips,
            vehicles,
            seed: req.seed.unwrap_or(0),
            day: recorded.as_ref().map(|d| recorded::date_of(d.day)),
            objective: app.cfg.objective,
        },
        started_at: super::delivery::unix_now(),
        finished_at: None,
        report: None,
        error: None,
        recorded: None,
    };
    app.shadow.put(run.clone());
    let app2 = Arc::clone(&app);
    let mut done = run.clone();
    tokio::task::spawn_blocking(move || {
        let _busy = busy;
        done.recorded = recorded.as_ref().map(recorded::Day::summary);
        let work = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            app2.shadow
                .source(&done.spec.scenario)
                .and_then(|src| match &recorded {
                    None => shadow::replay(
                        src.as_ref(),
                        &done.spec,
                        &policy,
                        app2.rules(),
                        app2.cfg.dispatch_model(),
                    )
                    .map_err(|e| e.to_string()),
                    Some(day) => {
                        let (report, summary) =
                            replay_recorded(src.as_ref(), day, &done.spec, &policy, &app2);
                        done.recorded = Some(summary);
                        report
                    }
                })
        }));
        let result =
            work.unwrap_or_else(|_| Err("the shadow run panicked (a bug; see the log)".into()));
        done.finished_at = Some(super::delivery::unix_now());
        match result {
            // The gauges are the live shadow days'; a replay on request is its run's alone.
            Ok(report) => {
                done.status = "done";
                done.report = Some(report);
            }
            Err(e) => {
                tracing::error!(run = %done.id, error = %e, "shadow run failed");
                done.status = "failed";
                done.error = Some(e);
            }
        }
        app2.shadow.put(done);
    });
    Ok((StatusCode::ACCEPTED, axum::Json(run)))
}

/// Largest fleet of a shadow run.
const MAX_VEHICLES: usize = 100_000;

/// The one shadow slot, held from a run's request to its end (also when it fails or panics).
struct Busy(Arc<App>);

impl Busy {
    fn take(app: &Arc<App>) -> Result<Self, ApiError> {
        if app.shadow.busy.swap(true, Ordering::SeqCst) {
            return Err(ApiError::new(
                ErrorKind::ShadowBusy,
                "a shadow run is in progress; one runs at a time",
            ));
        }
        Ok(Self(Arc::clone(app)))
    }
}

impl Drop for Busy {
    fn drop(&mut self) {
        self.0.shadow.busy.store(false, Ordering::SeqCst);
    }
}

/// The recorded day a request names (default: the latest one recorded).
fn recorded_day(app: &App, req: &RunRequest) -> Result<recorded::Day, ApiError> {
    let rec = app.recorder.lock().unwrap_or_else(|p| p.into_inner());
    let day = match &req.day {
        Some(d) => recorded::parse_date(d).ok_or_else(|| {
            ApiError::new(
                ErrorKind::InvalidField,
                format!("day {d:?} is not a YYYY-MM-DD date"),
            )
        })?,
        None => rec.latest_day().ok_or_else(|| {
            ApiError::new(
                ErrorKind::NoRecordedDemand,
                "no requests recorded yet: POST /v1/snapshots with waiting requests first",
            )
        })?,
    };
    let day = rec.day(day);
    if day.requests.is_empty() {
        return Err(ApiError::new(
            ErrorKind::NoRecordedDemand,
            format!(
                "no requests recorded on {} ({} recorded in all)",
                recorded::date_of(day.day),
                rec.len()
            ),
        ));
    }
    Ok(day)
}

/// One recorded day as trips on `source`'s network, replayed.
fn replay_recorded(
    source: &dyn ScenarioSource,
    day: &recorded::Day,
    spec: &ShadowSpec,
    policy: &crate::policy::OnnxPolicy,
    app: &App,
) -> (Result<ShadowReport, String>, RecordedDay) {
    let base = source.day(1, spec.seed);
    let Some(proj) = base.network.projection() else {
        let message = format!("{}: {}", spec.scenario, Error::NoProjection);
        return (Err(message), day.summary());
    };
    let seats = crate::sim::Config::default().capacity;
    let (trips, summary) = day.trips(&base.network, &base.grid, proj, seats);
    if trips.is_empty() {
        let message = format!(
            "none of the {} requests recorded on {} can be replayed (skipped: {:?})",
            summary.requests, summary.day, summary.skipped
        );
        return (Err(message), summary);
    }
    let name = format!("recorded {} on {}", summary.day, spec.scenario);
    let result = Scenario::new(name, Arc::clone(&base.network), base.grid, trips)
        .map_err(|e| format!("the recorded day is not a valid scenario: {e}"))
        .and_then(|scenario| {
            let (rules, model) = (app.rules(), app.cfg.dispatch_model());
            shadow::replay_day(&scenario, spec, policy, rules, model).map_err(|e| e.to_string())
        });
    (result, summary)
}

pub async fn get_run(
    State(app): State<Arc<App>>,
    id: Result<Path<String>, axum::extract::rejection::PathRejection>,
) -> Result<axum::Json<Run>, ApiError> {
    // An id that does not decode (e.g. `%FF`) names no run: the JSON error, not axum's text.
    let Path(id) = id.map_err(|e| {
        ApiError::new(
            ErrorKind::NoSuchRun,
            format!("no shadow run with that id: {e}"),
        )
    })?;
    let runs = app.shadow.runs.lock().unwrap_or_else(|p| p.into_inner());
    runs.0
        .get(&id)
        .cloned()
        .map(axum::Json)
        .ok_or_else(|| ApiError::new(ErrorKind::NoSuchRun, format!("no shadow run {id:?}")))
}

/// The live shadow mode's thread.
pub struct Live {
    stop: Arc<AtomicBool>,
    thread: std::thread::JoinHandle<()>,
}

impl Live {
    /// Stops at the next simulated minute and waits for the thread.
    pub fn stop(self) {
        self.stop.store(true, Ordering::SeqCst);
        let _ = self.thread.join();
    }
}

pub fn start_live(app: Arc<App>, scenario_name: String) -> Live {
    let stop = Arc::new(AtomicBool::new(false));
    let stop2 = Arc::clone(&stop);
    let thread = std::thread::spawn(move || {
        if let Err(e) = live(&app, &scenario_name, &stop2) {
            tracing::error!(error = %e, "the shadow simulator stopped");
        }
    });
    Live { stop, thread }
}

fn live(app: &App, name: &str, stop: &AtomicBool) -> Result<(), String> {
    let source = app.shadow.source(name)?;
    let (trips, vehicles) = size(app, app.cfg.shadow_trips, app.cfg.shadow_vehicles);
    let minute =
        (app.cfg.shadow_speed > 0.0).then(|| Duration::from_secs_f64(60.0 / app.cfg.shadow_speed));
    tracing::info!(
        scenario = name,
        trips,
        vehicles,
        speed = app.cfg.shadow_speed,
        "shadow mode: the simulator plays the operator"
    );
    for d in 0u64.. {
        let spec = ShadowSpec {
            scenario: name.to_string(),
            demand: Demand::Scenario,
            trips,
            vehicles,
            seed: app.cfg.seed + d,
            day: None,
            objective: app.cfg.objective,
        };
        let started = super::delivery::unix_now();
        let day = source.day(trips, spec.seed);
        // The simulated clock is local time: the service's time of day must match it.
        let base = DAY_START + d as f64 * DAY_S - app.cfg.utc_offset_min as f64 * 60.0;
        app.reset_aggregates();
        let mut service = |s: &state::Snapshot| -> Result<Served, Error> {
            let (_, observation, advice) =
                app.ingest(s, super::Source::Simulator, 0)
                    .map_err(|e| Error::Refused {
                        kind: e.kind,
                        message: e.message,
                    })?;
            Ok(Served {
                observation,
                counts: advice.map(|a| a.counts),
            })
        };
        let mut pace = || {
            if let Some(m) = minute {
                // Sleep in slices so a stop is seen quickly.
                let mut left = m;
                while !left.is_zero() && !stop.load(Ordering::SeqCst) {
                    let slice = left.min(Duration::from_millis(100));
                    std::thread::sleep(slice);
                    left -= slice;
                }
            }
            !stop.load(Ordering::SeqCst)
        };
        let interval_s = app.cfg.interval_s();
        let mut mismatch = |minute: u32| {
            app.metrics.shadow_mismatches.inc();
            tracing::warn!(
                day = d,
                minute,
                "shadow: the service's (V_t, R_t, t) differs from the simulator's; is the \
                 service area (bbox) the scenario's?"
            );
        };
        let Some(report) = shadow::shadow_day(
            &day,
            &spec,
            app.cfg.dispatch_model(),
            interval_s,
            base,
            &mut service,
            &mut pace,
            &mut mismatch,
        )
        .map_err(|e| e.to_string())?
        else {
            return Ok(());
        };
        publish(app, &report);
        tracing::info!(
            day = d,
            objective = %report.policy.objective,
            policy_wait = report.policy.wait_min,
            nr_wait = report.counterfactual.wait_min,
            "shadow day done"
        );
        app.shadow.put(Run {
            id: format!("live-{d}"),
            status: "done",
            spec,
            started_at: started,
            finished_at: Some(super::delivery::unix_now()),
            report: Some(report),
            error: None,
            recorded: None,
        });
    }
    Ok(())
}
