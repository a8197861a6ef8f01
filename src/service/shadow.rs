//! Shadow runs: the bundled simulator plays the operator. Each simulated minute it reports a
//! snapshot (every vehicle, every waiting request, in WGS84) that goes through the same
//! validation and aggregation as `POST /v1/snapshots`; at each rebalance interval the service's
//! advice (the same [`state::advise`] the live loop uses) comes back to the simulator, whose
//! dispatcher serves it. A second run of the same day without rebalancing is the
//! counterfactual.
//!
//! Timing, so the service sees exactly what training saw: a snapshot half a second before each
//! minute's dispatch (every request is seen waiting at least once, and at a rebalance minute it
//! still belongs to the interval that ends), then, at a rebalance minute, one right after the
//! dispatch: the first of the new interval, which closes the old one and is advised. The
//! simulator takes the advice's per-cell counts and places the requests with its own `G^-1`,
//! as `fleetrl eval` does, so a shadow run and `fleetrl eval --rebalancers rl` give the same KPIs
//! for the same seed. Every interval also compares the service's observation (free vehicles,
//! requests, time, fleet and the minutes to drive a cell) with the simulator's own
//! (`observation_mismatches`, 0 when the two paths agree).
//!
//! The policy gets no recorded forecast in a shadow run (its forecast grid reads the day's
//! last requests, pooled, as the live service does before it has recorded a day:
//! [`crate::rebalance::RecentRequests`]): the KPIs are `fleetrl eval`'s `rl-no-forecast`, a
//! lower bound on what the service gives with history.

use super::config::DispatchModel;
use super::error::ErrorKind;
use super::state::{self, AdviceRules, Aggregates, Area, Limits, Snapshot};
use crate::demand::{DAY_S, Scenario};
use crate::dispatch::{DispatcherKind, VehicleId};
use crate::eval::ScenarioSource;
use crate::geom::Projection;
use crate::grid::CountGrid;
use crate::metrics::{Objective, RunReport};
use crate::policy::OnnxPolicy;
use crate::rebalance::Observation;
use crate::rebalance::{NoRebalance, RebalanceAction};
use crate::sim::{self, Config, Simulator};
use serde::{Deserialize, Serialize};

/// Midnight UTC of the simulated day (2026-01-01): snapshots carry Unix times from here.
pub const DAY_START: f64 = 1_767_225_600.0;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("the scenario's network has no WGS84 projection (the synthetic city is in metres)")]
    NoProjection,
    #[error("the simulator: {0}")]
    Sim(#[from] sim::Error),
    #[error("a simulated snapshot was refused ({kind}): {message}")]
    Refused { kind: ErrorKind, message: String },
    #[error("policy: {0}")]
    Policy(#[from] crate::policy::onnx::Error),
}

/// Whose demand a shadow run replays.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Demand {
    /// The bundled scenario's, `trips` sampled from its day.
    #[default]
    Scenario,
    /// One local day of the requests the service recorded from live snapshots
    /// ([`super::recorded`]), on the scenario's network.
    Recorded,
}

/// What to replay.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct ShadowSpec {
    /// The bundled scenario: its day, or with recorded demand its network.
    pub scenario: String,
    #[serde(default)]
    pub demand: Demand,
    pub trips: usize,
    pub vehicles: usize,
    pub seed: u64,
    /// Recorded demand: the local day, `YYYY-MM-DD`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub day: Option<String>,
    /// The wait the KPIs lead with (the service's `objective`).
    #[serde(default)]
    pub objective: Objective,
}

/// The KPIs a shadow run reports for each side. `wait_min` and `p95_wait_min` are the
/// objective's (the service's `objective`); both means are always there.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Kpis {
    pub requests: usize,
    pub served: usize,
    pub objective: Objective,
    /// Mean wait of the objective, minutes.
    pub wait_min: f64,
    /// Mean wait for assignment (the paper's), minutes.
    pub mean_wait_min: f64,
    /// Mean wait until pick-up (the rider's; failed requests until they failed), minutes.
    pub pickup_wait_min: f64,
    pub p95_wait_min: f64,
    pub failed_rate: f64,
    pub empty_km_share: f64,
    pub rebalancing_issued: u64,
}

impl Kpis {
    pub fn of(r: &RunReport, objective: Objective) -> Self {
        Self {
            requests: r.requests,
            served: r.served,
            objective,
            wait_min: r.mean_wait(objective),
            mean_wait_min: r.mean_wait_min,
            pickup_wait_min: r.pickup_wait_min.mean,
            p95_wait_min: match objective {
                Objective::Pickup => r.pickup_wait_min.p95,
                Objective::Assignment => r.wait_min.p95,
            },
            failed_rate: r.failed_rate,
            empty_km_share: r.empty_km_share,
            rebalancing_issued: r.rebalancing_issued,
        }
    }
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct ShadowReport {
    pub policy: Kpis,
    pub counterfactual: Kpis,
    pub snapshots: u64,
    pub advice: u64,
    /// Intervals where the service's `(V_t, R_t, t)`, fleet or cell minutes differed from the
    /// simulator's own.
    pub observation_mismatches: u64,
    pub wall_s: f64,
}

/// The simulator's state at Unix `time`, for a day that starts at Unix `time_base`.
pub(super) fn snapshot_of(
    sim: &Simulator,
    proj: &Projection,
    time_base: f64,
    time: f64,
) -> Snapshot {
    let net = sim.network();
    let vehicles = (0..sim.vehicle_count())
        .map(|v| {
            let id = VehicleId(v as u32);
            let ll = proj.unproject(sim.vehicle_location(id).point);
            // Where and when a busy vehicle becomes free, as an operator's estimate would say.
            let busy = sim.busy_until(id);
            state::Vehicle {
                id: compact_str::format_compact!("v{v}"),
                lat: ll.lat,
                lon: ll.lon,
                status: sim.vehicle_status(id),
                capacity: sim.config().capacity,
                free_at: busy.map(|b| {
                    let p = proj.unproject(net.point(b.free_at));
                    state::Position {
                        lat: p.lat,
                        lon: p.lon,
                    }
                }),
                free_at_time: busy.and_then(|b| b.free_s).map(|s| time_base + s),
            }
        })
        .collect();
    // Request ids name the day too: the simulator counts requests from 0 every day, and an
    // operator's ids are unique across days (the recorded demand relies on it).
    let day = (time_base / DAY_S).round() as i64;
    let requests = sim
        .waiting_requests()
        .map(|w| {
            let ll = proj.unproject(net.point(w.origin));
            let dest = proj.unproject(net.point(w.destination));
            state::WaitingRequest {
                id: compact_str::format_compact!("r{day}-{}", w.id.0),
                lat: ll.lat,
                lon: ll.lon,
                passengers: w.passengers,
                requested_at: (time_base + w.time_s).min(time),
                destination: Some(state::Position {
                    lat: dest.lat,
                    lon: dest.lon,
                }),
            }
        })
        .collect();
    Snapshot {
        time,
        vehicles,
        requests,
    }
}

/// What the service side answers to one snapshot.
#[derive(Clone, Debug, Default)]
pub struct Served {
    /// The observation the service built, when the snapshot closed an interval.
    pub observation: Option<Observation>,
    /// The advice's per-cell counts, when it advised (not when paused).
    pub counts: Option<Vec<u32>>,
}

/// One simulated day through a service side.
pub struct DayOutcome {
    pub report: RunReport,
    pub snapshots: u64,
    pub advice: u64,
    /// Intervals where the service's `(V_t, R_t, t)`, fleet or cell minutes differed from the
    /// simulator's own.
    pub mismatches: u64,
}

/// Runs `day` with `service` consuming its snapshots (Unix times from `time_base`) and its
/// advice going back to the simulator. `pace` is called every simulated minute; returning
/// `false` stops the day (`None`).
///
/// # Errors
/// A scenario without WGS84 coordinates, a simulator error, or the service's error.
pub fn simulate_day(
    day: &Scenario,
    cfg: Config,
    dispatcher: DispatcherKind,
    time_base: f64,
    service: &mut dyn FnMut(&Snapshot) -> Result<Served, Error>,
    pace: &mut dyn FnMut() -> bool,
    mismatch: &mut dyn FnMut(u32),
) -> Result<Option<DayOutcome>, Error> {
    let proj = day.network.projection().ok_or(Error::NoProjection)?;
    let mut sim = Simulator::with_dispatcher(day, cfg, dispatcher.build())?;
    let (mut snapshots, mut advice, mut mismatches) = (0u64, 0u64, 0u64);
    let mut failed: Option<Error> = None;
    let mut stopped = false;
    loop {
        let step = sim.advance_observed(&mut |sim: &Simulator| {
            if failed.is_some() || stopped {
                return;
            }
            if !pace() {
                stopped = true;
                return;
            }
            let time = time_base + sim.minute() as f64 * 60.0 - 0.5;
            if let Err(e) = service(&snapshot_of(sim, &proj, time_base, time)) {
                failed = Some(e);
            }
            snapshots += 1;
        })?;
        if let Some(e) = failed.take() {
            return Err(e);
        }
        if stopped {
            return Ok(None);
        }
        let Some(sim_obs) = step else { break };
        let time = time_base + sim.minute() as f64 * 60.0;
        let served = service(&snapshot_of(&sim, &proj, time_base, time))?;
        snapshots += 1;
        if let Some(obs) = &served.observation
            && (obs.free_vehicles != sim_obs.free_vehicles
                || obs.waiting_requests != sim_obs.waiting_requests
                || obs.cell_minutes != sim_obs.cell_minutes
                || obs.time_of_day != sim_obs.time_of_day
                || obs.fleet_size != sim_obs.fleet_size)
        {
            mismatches += 1;
            mismatch(sim.minute());
        }
        let action = match served.counts {
            Some(counts) => {
                advice += 1;
                let grid =
                    CountGrid::from_vec(day.grid.nx(), day.grid.ny(), counts).map_err(|e| {
                        Error::Refused {
                            kind: ErrorKind::InvalidField,
                            message: format!("advice counts do not fit the grid: {e}"),
                        }
                    })?;
                RebalanceAction::Cells(grid)
            }
            None => RebalanceAction::None,
        };
        sim.apply(action)?;
    }
    Ok(Some(DayOutcome {
        report: sim.report(),
        snapshots,
        advice,
        mismatches,
    }))
}

/// The service area of a scenario's grid, in WGS84.
///
/// # Errors
/// [`Error::NoProjection`] for a network in metres only.
pub fn area_of(day: &Scenario) -> Result<Area, Error> {
    let proj = day.network.projection().ok_or(Error::NoProjection)?;
    let b = day.grid.bbox();
    let (lo, hi) = (proj.unproject(b.min), proj.unproject(b.max));
    let bbox = crate::geom::LatLonBox::new(lo.lat, lo.lon, hi.lat, hi.lon)
        .expect("a grid's box has a positive extent, unprojected into degrees");
    let mut area = Area::new(bbox, day.grid.nx(), day.grid.ny());
    area.speed_mps = day.network.hourly_mean_speeds_mps();
    area.cell_side_m = day.grid.cell_side_m();
    Ok(area)
}

/// Replays `spec` through the service's snapshot and advice path (validation, aggregates,
/// [`state::advise`]) with `policy`, and without rebalancing (the counterfactual).
///
/// # Errors
/// A scenario without WGS84 coordinates, a simulator error, or a policy failure.
pub fn replay(
    source: &dyn ScenarioSource,
    spec: &ShadowSpec,
    policy: &OnnxPolicy,
    rules: AdviceRules,
    model: DispatchModel,
) -> Result<ShadowReport, Error> {
    replay_day(
        &source.day(spec.trips, spec.seed),
        spec,
        policy,
        rules,
        model,
    )
}

/// [`replay`] of a given day (`spec` gives its fleet and seed).
///
/// # Errors
/// As [`replay`].
pub fn replay_day(
    day: &Scenario,
    spec: &ShadowSpec,
    policy: &OnnxPolicy,
    rules: AdviceRules,
    model: DispatchModel,
) -> Result<ShadowReport, Error> {
    let area = area_of(day)?;
    let limits = Limits {
        max_vehicles: usize::MAX,
        max_requests: usize::MAX,
    };
    let mut agg = Aggregates::new(&area, rules.interval_s, 0);
    // The policy's forecast from the day so far, as the live service reads it before a day
    // is recorded.
    let mut recent = crate::rebalance::RecentRequests::default();
    let interval_min = (rules.interval_s / 60).max(1) as i64;
    let mut service = |s: &Snapshot| -> Result<Served, Error> {
        let refused = |e: state::Refusal| Error::Refused {
            kind: e.kind,
            message: e.message,
        };
        state::validate(s, limits).map_err(refused)?;
        let (ingested, closed) = agg.ingest(s, &area).map_err(refused)?;
        let Some(obs) = closed else {
            return Ok(Served::default());
        };
        let id = format!("shadow-{}", ingested.interval);
        let mut filled = recent.fill(obs.clone(), ingested.interval * interval_min);
        filled.diverting = model.divert_rebalancing;
        let a = state::advise(
            policy,
            &filled,
            &area,
            rules,
            id,
            ingested.interval,
            agg.last_origins(),
        )?;
        Ok(Served {
            observation: Some(obs),
            counts: Some(a.counts),
        })
    };
    let report = shadow_day(
        day,
        spec,
        model,
        rules.interval_s,
        DAY_START,
        &mut service,
        &mut || true,
        &mut |minute| {
            tracing::warn!(
                minute,
                "replay: the service's (V_t, R_t, t) differs from the simulator's"
            )
        },
    )?;
    Ok(report.expect("a day that is never stopped finishes"))
}

/// One shadow day of `spec` ([`simulate_day`] with `service`), then the same day without
/// rebalancing, and the report of both, each served as `model` says. `None` when `pace`
/// stopped it.
///
/// # Errors
/// As [`simulate_day`].
#[allow(clippy::too_many_arguments)]
pub fn shadow_day(
    day: &Scenario,
    spec: &ShadowSpec,
    model: DispatchModel,
    interval_s: u64,
    time_base: f64,
    service: &mut dyn FnMut(&Snapshot) -> Result<Served, Error>,
    pace: &mut dyn FnMut() -> bool,
    mismatch: &mut dyn FnMut(u32),
) -> Result<Option<ShadowReport>, Error> {
    let start = std::time::Instant::now();
    let cfg = Config {
        vehicles: spec.vehicles,
        seed: spec.seed,
        rebalance_interval_min: (interval_s / 60) as u32,
        divert_rebalancing: model.divert_rebalancing,
        ..Config::default()
    };
    let Some(out) = simulate_day(
        day,
        cfg.clone(),
        model.dispatcher,
        time_base,
        service,
        pace,
        mismatch,
    )?
    else {
        return Ok(None);
    };
    let counterfactual =
        Simulator::with_dispatcher(day, cfg, model.dispatcher.build())?.run(&mut NoRebalance)?;
    Ok(Some(ShadowReport {
        policy: Kpis::of(&out.report, spec.objective),
        counterfactual: Kpis::of(&counterfactual, spec.objective),
        snapshots: out.snapshots,
        advice: out.advice,
        observation_mismatches: out.mismatches,
        wall_s: start.elapsed().as_secs_f64(),
    }))
}
