//! Multi-seed evaluation of rebalancers: the paper's Table I.
//!
//! For every seed the [`ScenarioSource`] gives a day of demand (the seed picks the day's sample)
//! and every rebalancer runs on that same day with the same seed, so initial fleet positions are
//! common to all of them (common random numbers: differences come from the rebalancers).
//! Seeds x rebalancers run in parallel on rayon's pool.

mod auto;
pub mod lookahead;

use crate::demand::Scenario;
pub use crate::demand::source::{
    FileSource, Routing, ScenarioSource, SyntheticSource, WorldsSource,
};
use crate::dispatch::DispatcherKind;
use crate::grid::CountGrid;
use crate::metrics::{Objective, RunReport, Spread};
use crate::policy::{LearnedRebalancer, OnnxPolicy, PriorRebalancer};
use crate::rebalance::{
    Forecast, MinCostFlow, NoRebalance, Observation, PlusOne, RandomRebalance, RebalanceAction,
    Rebalancer, SarStar, TSar,
};
use crate::rng::SimRng;
use crate::sim::{self, Config, Simulator};
pub use auto::{
    AUTO_CANDIDATES, AUTO_JITTER_S, AUTO_MAX_REPLAYS, AUTO_MIN_REPLAYS, AUTO_MIN_TRIPS,
    AUTO_REPLAY_TRIPS, AUTO_TODAY_CANDIDATES, AUTO_TODAY_EVERY_MIN, AUTO_TODAY_MAX_REPLAYS, AUTO_Z,
    AutoToday, Choice, TodayChoice, TodayLog, choose, choose_among, pick, qualified,
};
use rayon::prelude::*;
use serde::Serialize;
use std::fmt::Write as _;
use std::str::FromStr;
use std::sync::Arc;

/// The rebalancers `fleetrl eval` knows by name (serialized as [`RebalancerKind::name`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RebalancerKind {
    Nr,
    Rr,
    SarStar,
    TSar,
    PlusOne,
    Mcf,
    McfOracle,
    /// The learned policy ([`crate::policy::OnnxPolicy`]); needs [`EvalSpec::policy`].
    Rl,
    /// The learned policy or a baseline, whichever served the history best ([`choose`]).
    Auto,
    /// The learned policy's decoder at `a = 0` ([`crate::policy::PriorRebalancer`]).
    RlPrior,
    /// The learned policy without a forecast (it reads `R_t` in its place): what the service
    /// serves before it has recorded a day.
    RlNoForecast,
    /// The learned policy without a forecast, or a baseline that needs none, whichever served
    /// the day so far best ([`AutoToday`]): `auto` where there are no other days.
    AutoToday,
    /// The decoder at `a = 0` without a forecast (`R_t` in its place): `rl-prior` where there
    /// are no other days.
    RlPriorNoForecast,
    /// The learned policy, each decision checked against no requests by running the day on
    /// under the forecast ([`lookahead`]).
    RlLookahead,
}

impl RebalancerKind {
    /// Every rebalancer `--rebalancers` accepts.
    pub const KNOWN: [RebalancerKind; 14] = [
        Self::Nr,
        Self::Rr,
        Self::SarStar,
        Self::TSar,
        Self::PlusOne,
        Self::Mcf,
        Self::McfOracle,
        Self::Rl,
        Self::Auto,
        Self::RlPrior,
        Self::RlNoForecast,
        Self::AutoToday,
        Self::RlPriorNoForecast,
        Self::RlLookahead,
    ];

    /// The baselines: every rebalancer but the learned ones.
    pub const ALL: &'static [RebalancerKind] = Self::KNOWN.split_at(7).0;

    /// The rebalancers `fleetrl eval` runs by default: the baselines, the learned policy and
    /// `auto`.
    pub const DEFAULT: &'static [RebalancerKind] = Self::KNOWN.split_at(9).0;

    /// Whether it runs the learned policy (and needs [`EvalSpec::policy`]).
    pub fn needs_policy(self) -> bool {
        matches!(
            self,
            Self::Rl | Self::RlNoForecast | Self::Auto | Self::AutoToday | Self::RlLookahead
        )
    }

    /// Whether it needs a forecast from other days (a file scenario's `--history`).
    pub fn needs_history(self) -> bool {
        matches!(
            self,
            Self::TSar | Self::Mcf | Self::Auto | Self::RlLookahead
        )
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::Nr => "nr",
            Self::Rr => "rr",
            Self::SarStar => "sar-star",
            Self::TSar => "t-sar",
            Self::PlusOne => "plus-one",
            Self::Mcf => "mcf",
            Self::McfOracle => "mcf-oracle",
            Self::Rl => "rl",
            Self::Auto => "auto",
            Self::RlPrior => "rl-prior",
            Self::RlNoForecast => "rl-no-forecast",
            Self::AutoToday => "auto-today",
            Self::RlPriorNoForecast => "rl-prior-no-forecast",
            Self::RlLookahead => "rl-lookahead",
        }
    }

    /// The label in the paper's tables.
    pub fn label(self) -> &'static str {
        match self {
            Self::Nr => "NR",
            Self::Rr => "RR",
            Self::SarStar => "SAR*",
            Self::TSar => "t-SAR",
            Self::PlusOne => "+1",
            Self::Mcf => "MCF",
            Self::McfOracle => "MCF*",
            Self::Rl => "RL",
            Self::Auto => "auto",
            Self::RlPrior => "RL-prior",
            Self::RlNoForecast => "RL-noF",
            Self::AutoToday => "auto-today",
            Self::RlPriorNoForecast => "RL-prior-noF",
            Self::RlLookahead => "RL-look",
        }
    }
}

impl Serialize for RebalancerKind {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(self.name())
    }
}

impl FromStr for RebalancerKind {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Self::KNOWN
            .into_iter()
            .find(|k| k.name() == s)
            .ok_or_else(|| {
                let known: Vec<_> = Self::KNOWN.iter().map(|k| k.name()).collect();
                format!("unknown rebalancer {s:?}; known: {}", known.join(", "))
            })
    }
}

/// What to evaluate.
#[derive(Clone, Debug)]
pub struct EvalSpec {
    pub trips: usize,
    pub rebalancers: Vec<RebalancerKind>,
    pub seeds: u32,
    pub first_seed: u64,
    /// Vehicles, intervals, etc.; `seed` is overwritten per run.
    pub sim: Config,
    /// RR's `N_rebal`; `None` = the fleet size.
    pub rr_max_requests: Option<u32>,
    /// Which wait is the objective: the headline column, `vs NR`, and `wait + lambda x km`.
    pub objective: Objective,
    /// Weight of empty vehicle-km in the objective, passenger-minutes per km (0: the wait alone).
    pub lambda: f64,
    /// The learned policy `rl` runs.
    pub policy: Option<Arc<OnnxPolicy>>,
    /// The dispatcher serving every run (unless the source draws its own).
    pub dispatcher: DispatcherKind,
}

/// Results of one rebalancer over all seeds.
#[derive(Clone, Debug, Serialize)]
pub struct RebalancerResult {
    pub name: &'static str,
    pub label: &'static str,
    /// Mean over seeds of the per-run mean wait for assignment (the paper's metric), minutes.
    pub mean_wait_min: f64,
    pub mean_wait: Spread,
    /// Mean over seeds of the per-run mean wait of the objective, minutes (the headline).
    pub objective_wait_min: f64,
    /// Change of `objective_wait_min` against NR, percent (when NR was evaluated).
    pub change_vs_nr_pct: Option<f64>,
    /// The p95 of the objective's wait.
    pub p95_wait_min: Spread,
    /// Passenger-minutes waiting for assignment (the paper's objective), per run.
    pub wait_cost_passenger_min: Spread,
    /// Passenger-minutes from request to pick-up (the rider's), per run.
    pub pickup_cost_passenger_min: Spread,
    /// Empty vehicle-km (to pick-ups and rebalancing), per run.
    pub empty_km: Spread,
    /// Objective's passenger-minutes `+ lambda * empty_km`, per run.
    pub objective: Spread,
    /// Mean wait until pick-up (failed requests: until they failed), per run.
    pub pickup_wait_min: Spread,
    pub failed_rate: Spread,
    pub empty_km_share: Spread,
    pub km_occupied: Spread,
    pub km_to_pickup: Spread,
    pub km_rebalancing: Spread,
    pub rebalancing_issued: Spread,
    pub rebalancing_served: Spread,
    /// Rebalancing requests whose vehicle a rider took on the way (`--divert-rebalancing`).
    pub rebalancing_diverted: Spread,
    pub per_seed: Vec<SeedResult>,
}

#[derive(Clone, Debug, Serialize)]
pub struct SeedResult {
    pub seed: u64,
    /// What `auto` chose for this seed's day, and why.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub auto: Option<Choice>,
    /// What `auto-today` chose at each of its choices over the day, and why.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub auto_today: Vec<TodayChoice>,
    /// What `rl-lookahead`'s checks did over the day.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub lookahead: Option<lookahead::LookaheadLog>,
    #[serde(flatten)]
    pub report: RunReport,
}

/// A paired difference over days (seeds): the mean of the per-day differences `a - b`, its
/// standard error, and the days `a` was lower. What tells a rebalancer level with another from
/// one better than it where the days differ more than the rebalancers do.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Paired {
    pub mean: f64,
    /// The sample standard deviation over `sqrt(days)`; 0 for one day.
    pub se: f64,
    pub lower: usize,
    pub days: usize,
}

impl Paired {
    /// Of per-day differences `a - b`.
    ///
    /// # Panics
    /// Without a difference.
    pub fn of(diffs: &[f64]) -> Self {
        assert!(!diffs.is_empty(), "a paired difference needs a day");
        let k = diffs.len();
        let mean = diffs.iter().sum::<f64>() / k as f64;
        let var = diffs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (k - 1).max(1) as f64;
        Self {
            mean,
            se: (var / k as f64).sqrt(),
            lower: diffs.iter().filter(|&&x| x < 0.0).count(),
            days: k,
        }
    }

    /// `a`'s objective wait against `b`'s over the seeds both ran; `None` when they share none.
    pub fn of_runs(
        a: &RebalancerResult,
        b: &RebalancerResult,
        objective: Objective,
    ) -> Option<Self> {
        let diffs: Vec<f64> = a
            .per_seed
            .iter()
            .filter_map(|x| {
                let y = b.per_seed.iter().find(|y| y.seed == x.seed)?;
                Some(x.report.mean_wait(objective) - y.report.mean_wait(objective))
            })
            .collect();
        (!diffs.is_empty()).then(|| Self::of(&diffs))
    }
}

/// A whole evaluation.
#[derive(Clone, Debug, Serialize)]
pub struct EvalReport {
    pub scenario: String,
    /// Trips a day ran (all of a recorded day's when fewer than asked for).
    pub trips: usize,
    pub vehicles: usize,
    pub seeds: Vec<u64>,
    pub objective: Objective,
    pub lambda: f64,
    /// Whether the dispatcher may send a vehicle on its way to a rebalancing request to a
    /// waiting rider (`--divert-rebalancing`).
    pub divert_rebalancing: bool,
    /// Trips of the forecast's history a day had (t-SAR's, MCF's and the policy's forecast,
    /// `auto`'s replays), the mean over the seeds: t-SAR's sample, the paper's 1% (1,500 trips
    /// by default, of which a worlds day keeps those in its window), a file scenario's
    /// `--history` days pooled, or `--history-days` days of a worlds day's size.
    pub history_trips: usize,
    pub wall_s: f64,
    pub rebalancers: Vec<RebalancerResult>,
    /// The first seed's requests with more riders than a vehicle seats (they fail), and the
    /// day's requests: what the CLI warns of.
    #[serde(skip)]
    pub unseatable: (usize, usize),
}

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("no rebalancers to evaluate")]
    NoRebalancers,
    #[error("at least one seed is needed")]
    NoSeeds,
    #[error("the rl rebalancer needs a policy model (--model FILE.onnx)")]
    NoPolicy,
    /// The simulation's error is the source, so a chain prints it once: `seed 3, nr:
    /// invalid configuration: ...`.
    #[error("seed {seed}, {rebalancer}")]
    Sim {
        seed: u64,
        rebalancer: &'static str,
        source: sim::Error,
    },
    #[error("seed {seed}: no request at or before --horizon-min {horizon_min} ({}): {first}", clock(*horizon_min))]
    NoRequests {
        seed: u64,
        horizon_min: u32,
        /// When the day's first request is, or that it has none.
        first: String,
    },
    #[error("seed {seed}, {rebalancer}: the run is not its own: {message}")]
    Failed {
        seed: u64,
        rebalancer: &'static str,
        message: String,
    },
}

/// `minute` of the day as `HH:MM` (`24:00` and beyond for the minutes past midnight).
fn clock(minute: u32) -> String {
    format!("{:02}:{:02}", minute / 60, minute % 60)
}

/// [`Error::Failed`] when `reb` reports a [`Rebalancer::failure`] after its run.
fn check_run(reb: &dyn Rebalancer, seed: u64, rebalancer: &'static str) -> Result<(), Error> {
    match reb.failure() {
        None => Ok(()),
        Some(message) => Err(Error::Failed {
            seed,
            rebalancer,
            message,
        }),
    }
}

fn build(
    kind: RebalancerKind,
    day: &Scenario,
    training: &Scenario,
    spec: &EvalSpec,
) -> Box<dyn Rebalancer> {
    let interval = spec.sim.rebalance_interval_min;
    match kind {
        RebalancerKind::Nr => Box::new(NoRebalance),
        RebalancerKind::Rr => Box::new(RandomRebalance {
            max_requests: spec.rr_max_requests,
        }),
        RebalancerKind::SarStar => Box::new(SarStar::new(day, interval)),
        RebalancerKind::PlusOne => Box::new(PlusOne),
        RebalancerKind::Mcf => Box::new(MinCostFlow::forecast_from(training, day, interval)),
        RebalancerKind::McfOracle => Box::new(MinCostFlow::oracle(day, interval)),
        RebalancerKind::RlPrior => Box::new(PriorRebalancer {
            forecast: Some(Forecast::from_day(training, day, interval)),
            ..Default::default()
        }),
        RebalancerKind::RlPriorNoForecast => Box::new(PriorRebalancer::default()),
        RebalancerKind::Rl => Box::new(learned_with_forecast(day, training, spec)),
        RebalancerKind::RlNoForecast => Box::new(LearnedRebalancer::new(Arc::clone(
            spec.policy.as_ref().expect("checked by evaluate"),
        ))),
        RebalancerKind::TSar => Box::new(
            TSar::record(training, interval)
                .rescaled_for(training.trips().len(), day.trips().len()),
        ),
        RebalancerKind::Auto => unreachable!("auto runs its choice, resolved by `choose` first"),
        RebalancerKind::RlLookahead => unreachable!("rl-lookahead runs by `lookahead::run`"),
        RebalancerKind::AutoToday => {
            unreachable!("auto-today chooses as the day goes, resolved to an `AutoToday`")
        }
    }
}

/// `rl`: the spec's policy shown the forecast from `training` for `day` (also what
/// `rl-lookahead` runs and checks).
fn learned_with_forecast(
    day: &Scenario,
    training: &Scenario,
    spec: &EvalSpec,
) -> LearnedRebalancer {
    LearnedRebalancer::new(Arc::clone(
        spec.policy.as_ref().expect("checked by evaluate"),
    ))
    .with_forecast(Forecast::from_day(
        training,
        day,
        spec.sim.rebalance_interval_min,
    ))
}

/// A rebalancer for one run, and where it says what it chose.
struct Resolved {
    rebalancer: Box<dyn Rebalancer>,
    /// `auto`'s choice, made before the day.
    auto: Option<Choice>,
    /// `auto-today`'s choices, made as the day goes.
    today: Option<TodayLog>,
}

/// The rebalancer `kind` runs on `day` under `seed`: `auto` resolved to its choice,
/// `auto-today` to an [`AutoToday`].
fn resolve(
    kind: RebalancerKind,
    source: &dyn ScenarioSource,
    spec: &EvalSpec,
    (day, training): (&Scenario, &Scenario),
    seed: u64,
) -> Result<Resolved, Error> {
    let vehicles = source.fleet(seed).unwrap_or(spec.sim.vehicles);
    let dispatcher = source.dispatcher(seed).unwrap_or(spec.dispatcher);
    if kind == RebalancerKind::AutoToday {
        let log = TodayLog::default();
        let rebalancer = AutoToday::new(day, vehicles, dispatcher, spec, seed, Arc::clone(&log));
        return Ok(Resolved {
            rebalancer: Box::new(rebalancer),
            auto: None,
            today: Some(log),
        });
    }
    if kind != RebalancerKind::Auto {
        return Ok(Resolved {
            rebalancer: build(kind, day, training, spec),
            auto: None,
            today: None,
        });
    }
    let choice = choose(
        training,
        day.trips().len(),
        vehicles,
        dispatcher,
        spec,
        seed,
    )?;
    Ok(Resolved {
        rebalancer: build(choice.picked, day, training, spec),
        auto: Some(choice),
        today: None,
    })
}

/// The run of `day` under `seed`: the spec's settings with the fleet and dispatcher the source
/// draws for the seed, if it draws them (the training worlds).
fn simulator(
    source: &dyn ScenarioSource,
    spec: &EvalSpec,
    day: &Scenario,
    seed: u64,
) -> Result<Simulator, sim::Error> {
    let cfg = Config {
        seed,
        vehicles: source.fleet(seed).unwrap_or(spec.sim.vehicles),
        ..spec.sim.clone()
    };
    let dispatcher = source.dispatcher(seed).unwrap_or(spec.dispatcher);
    Simulator::with_dispatcher(day, cfg, dispatcher.build())
}

/// One rebalancing decision of a day, per cell: what the rebalancer saw (`V_t`, `R_t`) and the
/// rebalancing requests it asked for (the paper's spatial figures; `fleetrl eval --heatmap`).
#[derive(Clone, Debug)]
pub struct Frame {
    /// Minutes from midnight.
    pub minute: u32,
    pub free_vehicles: CountGrid,
    pub waiting_requests: CountGrid,
    pub rebalancing: CountGrid,
}

/// A rebalancer that records every decision of the one it wraps.
struct Recording<'a> {
    inner: Box<dyn Rebalancer>,
    day: &'a Scenario,
    frames: Vec<Frame>,
}

impl Rebalancer for Recording<'_> {
    fn name(&self) -> &str {
        self.inner.name()
    }

    fn failure(&self) -> Option<String> {
        self.inner.failure()
    }

    fn decide(&mut self, obs: &Observation, rng: &mut SimRng) -> RebalanceAction {
        let action = self.inner.decide(obs, rng);
        let (nx, ny) = (obs.free_vehicles.nx(), obs.free_vehicles.ny());
        let rebalancing = match &action {
            RebalanceAction::None => CountGrid::zeros(nx, ny),
            RebalanceAction::Cells(c) => c.clone(),
            RebalanceAction::Nodes(nodes) => {
                let mut c = CountGrid::zeros(nx, ny);
                for &n in nodes {
                    c.add(self.day.grid.cell_of_clamped(self.day.network.point(n)), 1);
                }
                c
            }
        };
        self.frames.push(Frame {
            minute: obs.minute,
            free_vehicles: obs.free_vehicles.clone(),
            waiting_requests: obs.waiting_requests.clone(),
            rebalancing,
        });
        action
    }
}

/// Every decision of `kind` over the day of `seed`, as [`Frame`]s.
///
/// # Errors
/// [`Error::NoPolicy`] for `rl` without a policy, or the simulation's error.
pub fn record_day(
    source: &dyn ScenarioSource,
    spec: &EvalSpec,
    kind: RebalancerKind,
    seed: u64,
) -> Result<Vec<Frame>, Error> {
    if kind.needs_policy() && spec.policy.is_none() {
        return Err(Error::NoPolicy);
    }
    let (day, training) = (source.day(spec.trips, seed), source.training_day(seed));
    let mut rec = Recording {
        inner: resolve(kind, source, spec, (&day, &training), seed)?.rebalancer,
        day: &day,
        frames: Vec::new(),
    };
    simulator(source, spec, &day, seed)
        .and_then(|mut sim| sim.run(&mut rec))
        .map_err(|source| Error::Sim {
            seed,
            rebalancer: kind.name(),
            source,
        })?;
    check_run(&rec, seed, kind.name())?;
    Ok(rec.frames)
}

/// Runs every rebalancer on every seed. `progress` is called once per finished run.
///
/// # Errors
/// [`Error::NoRebalancers`], [`Error::NoSeeds`], [`Error::NoRequests`] where a day has no
/// request within the horizon, or the first simulation error.
pub fn evaluate(
    source: &dyn ScenarioSource,
    spec: &EvalSpec,
    progress: &(dyn Fn() + Sync),
) -> Result<EvalReport, Error> {
    if spec.rebalancers.is_empty() {
        return Err(Error::NoRebalancers);
    }
    if spec.seeds == 0 {
        return Err(Error::NoSeeds);
    }
    if spec.rebalancers.iter().any(|k| k.needs_policy()) && spec.policy.is_none() {
        return Err(Error::NoPolicy);
    }
    let start = std::time::Instant::now();
    let seeds: Vec<u64> = (0..spec.seeds as u64)
        .map(|i| spec.first_seed + i)
        .collect();
    let days: Vec<(Scenario, Scenario)> = seeds
        .par_iter()
        .map(|&s| (source.day(spec.trips, s), source.training_day(s)))
        .collect();
    for (&seed, (day, _)) in seeds.iter().zip(&days) {
        let ran = day
            .trips()
            .iter()
            .any(|t| sim::within_horizon(t.time_s, spec.sim.horizon_min));
        if !ran {
            return Err(Error::NoRequests {
                seed,
                horizon_min: spec.sim.horizon_min,
                first: day
                    .trips()
                    .iter()
                    .map(|t| sim::activation_minute(t.time_s))
                    .min()
                    .map_or_else(
                        || "the day has none".to_string(),
                        |m| format!("its first is at {}", clock(m)),
                    ),
            });
        }
    }
    let jobs: Vec<(usize, usize)> = (0..seeds.len())
        .flat_map(|s| (0..spec.rebalancers.len()).map(move |k| (s, k)))
        .collect();
    let runs: Vec<Result<SeedResult, Error>> = jobs
        .par_iter()
        .map(|&(s, k)| {
            let kind = spec.rebalancers[k];
            let (day, training) = &days[s];
            if kind == RebalancerKind::RlLookahead {
                let out = lookahead::run_day(source, spec, (day, training), seeds[s]);
                progress();
                return out;
            }
            let out = resolve(kind, source, spec, (day, training), seeds[s]).and_then(|mut r| {
                simulator(source, spec, day, seeds[s])
                    .and_then(|mut sim| sim.run(r.rebalancer.as_mut()))
                    .map(|report| SeedResult {
                        seed: seeds[s],
                        auto: r.auto,
                        lookahead: None,
                        auto_today: r.today.map_or_else(Vec::new, |log| {
                            std::mem::take(&mut *log.lock().unwrap_or_else(|p| p.into_inner()))
                        }),
                        report,
                    })
                    .map_err(|source| Error::Sim {
                        seed: seeds[s],
                        rebalancer: kind.name(),
                        source,
                    })
                    .and_then(|run| {
                        check_run(r.rebalancer.as_ref(), seeds[s], kind.name()).map(|()| run)
                    })
            });
            progress();
            out
        })
        .collect();
    let mut per_kind: Vec<Vec<SeedResult>> = vec![Vec::new(); spec.rebalancers.len()];
    for (&(_, k), run) in jobs.iter().zip(runs) {
        per_kind[k].push(run?);
    }
    let mut rebalancers: Vec<RebalancerResult> = spec
        .rebalancers
        .iter()
        .zip(per_kind)
        .map(|(&kind, per_seed)| summarize(kind, per_seed, spec.objective, spec.lambda))
        .collect();
    if let Some(nr) = rebalancers
        .iter()
        .find(|r| r.name == "nr")
        .map(|r| r.objective_wait_min)
    {
        for r in &mut rebalancers {
            r.change_vs_nr_pct = (nr > 0.0).then(|| 100.0 * (r.objective_wait_min - nr) / nr);
        }
    }
    Ok(EvalReport {
        scenario: source.name().to_string(),
        // What each day ran: the trips asked for, or all of a recorded day's when it has
        // fewer (the Manhattan file's 19,979 requests keep 18,843 inside the network's area).
        // Where each seed draws its own world (`worlds`), the means over the seeds.
        trips: if days.is_empty() {
            spec.trips
        } else {
            let ran = |d: &Scenario| {
                d.trips()
                    .iter()
                    .filter(|t| sim::within_horizon(t.time_s, spec.sim.horizon_min))
                    .count()
            };
            days.iter().map(|(d, _)| ran(d)).sum::<usize>() / days.len()
        },
        vehicles: if seeds.is_empty() {
            spec.sim.vehicles
        } else {
            seeds
                .iter()
                .map(|&s| source.fleet(s).unwrap_or(spec.sim.vehicles))
                .sum::<usize>()
                / seeds.len()
        },
        seeds,
        objective: spec.objective,
        lambda: spec.lambda,
        divert_rebalancing: spec.sim.divert_rebalancing,
        history_trips: if days.is_empty() {
            0
        } else {
            days.iter().map(|(_, h)| h.trips().len()).sum::<usize>() / days.len()
        },
        wall_s: start.elapsed().as_secs_f64(),
        rebalancers,
        unseatable: days.first().map_or((0, 0), |(d, _)| {
            let seats = spec.sim.capacity;
            let over = d.trips().iter().filter(|t| t.passengers > seats).count();
            (over, d.trips().len())
        }),
    })
}

fn summarize(
    kind: RebalancerKind,
    per_seed: Vec<SeedResult>,
    objective: Objective,
    lambda: f64,
) -> RebalancerResult {
    let s = |f: &dyn Fn(&RunReport) -> f64| Spread::of(per_seed.iter().map(|r| f(&r.report)));
    let mean_wait = s(&|r| r.mean_wait_min);
    RebalancerResult {
        name: kind.name(),
        label: kind.label(),
        mean_wait_min: mean_wait.mean,
        mean_wait,
        objective_wait_min: s(&|r| r.mean_wait(objective)).mean,
        change_vs_nr_pct: None,
        p95_wait_min: s(&|r| match objective {
            Objective::Pickup => r.pickup_wait_min.p95,
            Objective::Assignment => r.wait_min.p95,
        }),
        wait_cost_passenger_min: s(&|r| r.wait_cost_passenger_min),
        pickup_cost_passenger_min: s(&|r| r.pickup_cost_passenger_min),
        empty_km: s(&RunReport::empty_km),
        objective: s(&|r| r.objective(objective, lambda)),
        pickup_wait_min: s(&|r| r.pickup_wait_min.mean),
        failed_rate: s(&|r| r.failed_rate),
        empty_km_share: s(&|r| r.empty_km_share),
        km_occupied: s(&|r| r.km_occupied),
        km_to_pickup: s(&|r| r.km_to_pickup),
        km_rebalancing: s(&|r| r.km_rebalancing),
        rebalancing_issued: s(&|r| r.rebalancing_issued as f64),
        rebalancing_served: s(&|r| r.rebalancing_served as f64),
        rebalancing_diverted: s(&|r| r.rebalancing_diverted as f64),
        per_seed,
    }
}

/// Thousands separators, as in the paper's tables.
pub fn thousands(n: usize) -> String {
    let s = n.to_string();
    let mut out = String::new();
    for (i, c) in s.chars().enumerate() {
        if i > 0 && (s.len() - i).is_multiple_of(3) {
            out.push(',');
        }
        out.push(c);
    }
    out
}

impl RebalancerResult {
    /// What `auto` ran, over the seeds: `auto ran rl on 8 of 10 days, mcf on 2 (chosen on the
    /// history's halves)`, and where the halves hold fewer than nine tenths of the scored day's
    /// trips on every day, their size on the first and what would replay days of the scored
    /// size; `None` for the other rebalancers.
    pub fn auto_summary(&self) -> Option<String> {
        if self.name == RebalancerKind::AutoToday.name() {
            return Some(self.auto_today_summary());
        }
        if self.name == RebalancerKind::RlLookahead.name() {
            return Some(lookahead::summary(&self.per_seed));
        }
        let picks: Vec<RebalancerKind> = self
            .per_seed
            .iter()
            .filter_map(|s| s.auto.as_ref().map(|c| c.picked))
            .collect();
        if picks.is_empty() {
            return None;
        }
        let counts: Vec<String> = AUTO_CANDIDATES
            .iter()
            .map(|&k| (k.name(), picks.iter().filter(|&&p| p == k).count()))
            .filter(|&(_, n)| n > 0)
            .enumerate()
            .map(|(i, (name, n))| {
                if i == 0 {
                    format!("{name} on {n} of {} days", picks.len())
                } else {
                    format!("{name} on {n}")
                }
            })
            .collect();
        // Halves thinner than the scored day on every day (by more than a tenth: days drawn
        // alike differ by a few trips): say so, with the first day's sizes.
        let thin = self
            .per_seed
            .iter()
            .filter_map(|s| s.auto.as_ref().map(|c| (c, s.report.requests)))
            .collect::<Vec<_>>();
        let hint = match thin.first() {
            Some((c, trips))
                if c.half_trips > 0 && thin.iter().all(|(c, t)| c.half_trips * 10 < t * 9) =>
            {
                format!(
                    "; they were thinner days than the scored ones, {} trips on {} vehicles \
                     against {} on the first: a history of two such days or more replays \
                     days of their size",
                    thousands(c.half_trips),
                    thousands(c.half_vehicles),
                    thousands(*trips)
                )
            }
            _ => String::new(),
        };
        Some(format!(
            "{} ran {} (chosen on the history's halves{hint})",
            self.label,
            counts.join(", ")
        ))
    }
}

impl RebalancerResult {
    /// What `auto-today` ran: `auto-today kept rl-no-forecast all day on 8 of 10 days, changed
    /// on 2 (first to nr on 2); it chooses every 3 h on the day's requests so far`.
    fn auto_today_summary(&self) -> String {
        let kept = AUTO_TODAY_CANDIDATES[0];
        let first_changes: Vec<RebalancerKind> = self
            .per_seed
            .iter()
            .filter_map(|s| {
                s.auto_today
                    .iter()
                    .map(|c| c.choice.picked)
                    .find(|&k| k != kept)
            })
            .collect();
        let n = self.per_seed.len();
        let changed = if first_changes.is_empty() {
            String::new()
        } else {
            let to: Vec<String> = AUTO_TODAY_CANDIDATES[1..]
                .iter()
                .map(|&k| (k, first_changes.iter().filter(|&&p| p == k).count()))
                .filter(|&(_, c)| c > 0)
                .map(|(k, c)| format!("to {} on {c}", k.name()))
                .collect();
            format!(
                ", changed on {} (first {})",
                first_changes.len(),
                to.join(", ")
            )
        };
        let unchosen = self
            .per_seed
            .iter()
            .filter(|s| s.auto_today.is_empty())
            .count();
        let unchosen = if unchosen == 0 {
            String::new()
        } else {
            format!(" ({unchosen} with no choice: too few requests)")
        };
        format!(
            "{} kept {} all day on {} of {n} days{unchosen}{changed}; it chooses every {} h on \
             the day's requests so far",
            self.label,
            kept.name(),
            n - first_changes.len(),
            AUTO_TODAY_EVERY_MIN as f64 / 60.0
        )
    }
}

impl EvalReport {
    /// The per-rebalancer table printed by `fleetrl eval`: the objective's wait first (with its
    /// change against NR), the other wait beside it; under it the policy paired with every
    /// other rebalancer over the seeds ([`Paired`]), then `auto`'s choices.
    pub fn table(&self) -> String {
        let mut out = String::new();
        let _ = writeln!(
            out,
            "{}: {} trips / {} vehicles{}{}, {} seeds ({}..={}), objective {} ({}), {:.1} s",
            self.scenario,
            thousands(self.trips),
            thousands(self.vehicles),
            if self.scenario.starts_with("worlds") {
                " (means: each seed its own world)"
            } else {
                ""
            },
            if self.divert_rebalancing {
                ", rebalancing vehicles diverted to riders"
            } else {
                ""
            },
            self.seeds.len(),
            self.seeds.first().copied().unwrap_or(0),
            self.seeds.last().copied().unwrap_or(0),
            self.objective,
            self.objective.describe(),
            self.wall_s
        );
        let (first, second) = match self.objective {
            Objective::Pickup => ("pick-up", "assign."),
            Objective::Assignment => ("assign.", "pick-up"),
        };
        let _ = writeln!(
            out,
            "{:<10} {:>9} {:>8} {:>7} {:>8} {:>9} {:>8} {:>9} {:>15}",
            "rebalancer", first, "vs NR", "sd", "p95", second, "failed", "empty km", "rebal served"
        );
        for r in &self.rebalancers {
            let change = r
                .change_vs_nr_pct
                .map(|c| format!("{c:+.0}%"))
                .unwrap_or_else(|| "-".into());
            let (sd, other) = match self.objective {
                Objective::Pickup => (r.pickup_wait_min.sd, r.mean_wait_min),
                Objective::Assignment => (r.mean_wait.sd, r.pickup_wait_min.mean),
            };
            let _ = writeln!(
                out,
                "{:<10} {:>9.2} {:>8} {:>7.2} {:>8.1} {:>9.2} {:>7.1}% {:>8.1}% {:>15}",
                r.label,
                r.objective_wait_min,
                if r.name == "nr" { "-".into() } else { change },
                sd,
                r.p95_wait_min.mean,
                other,
                100.0 * r.failed_rate.mean,
                100.0 * r.empty_km_share.mean,
                format!(
                    "{:.0}/{:.0}",
                    r.rebalancing_served.mean, r.rebalancing_issued.mean
                ),
            );
        }
        if let Some(line) = self.paired_line() {
            let _ = writeln!(out, "{line}");
        }
        for r in &self.rebalancers {
            if let Some(line) = r.auto_summary() {
                let _ = writeln!(out, "{line}");
            }
        }
        if self.divert_rebalancing {
            let diverted: Vec<String> = (self.rebalancers.iter())
                .filter(|r| r.rebalancing_issued.mean > 0.0)
                .map(|r| format!("{} {:.0}", r.label, r.rebalancing_diverted.mean))
                .collect();
            let _ = writeln!(
                out,
                "rebalancing requests whose vehicle a rider took on the way (mean a seed): {}",
                if diverted.is_empty() {
                    "none issued".to_string()
                } else {
                    diverted.join(", ")
                }
            );
        }
        out
    }

    /// The learned policy (`rl`, else `rl-no-forecast`) against every other rebalancer, paired
    /// over the seeds: `None` with fewer than two seeds or without the policy.
    fn paired_line(&self) -> Option<String> {
        if self.seeds.len() < 2 {
            return None;
        }
        let policy = ["rl", "rl-no-forecast"]
            .iter()
            .find_map(|n| self.rebalancers.iter().find(|r| r.name == *n))?;
        let others: Vec<String> = (self.rebalancers.iter())
            .filter(|r| r.name != policy.name)
            .filter_map(|r| {
                let p = Paired::of_runs(policy, r, self.objective)?;
                Some(format!(
                    "{} {:+.3} ± {:.3} ({})",
                    r.label, p.mean, p.se, p.lower
                ))
            })
            .collect();
        if others.is_empty() {
            return None;
        }
        Some(format!(
            "{} against each, paired over the {} seeds ({} in min: the mean of {} - other \
             ± its standard error, and the seeds {} waited less): {}",
            policy.label,
            self.seeds.len(),
            self.objective.describe(),
            policy.label,
            policy.label,
            others.join(", ")
        ))
    }

    /// Both terms of the multi-objective cost per rebalancer (means over seeds).
    pub fn objective_table(&self) -> String {
        let mut out = format!(
            "objective = {} (passenger-min) + {} x empty km\n{:<10} {:>14} {:>12} {:>14}\n",
            self.objective.describe(),
            self.lambda,
            "rebalancer",
            "wait p-min",
            "empty km",
            "objective"
        );
        for r in &self.rebalancers {
            let wait = match self.objective {
                Objective::Pickup => r.pickup_cost_passenger_min.mean,
                Objective::Assignment => r.wait_cost_passenger_min.mean,
            };
            let _ = writeln!(
                out,
                "{:<10} {:>14.0} {:>12.0} {:>14.0}",
                r.label, wait, r.empty_km.mean, r.objective.mean
            );
        }
        out
    }

    /// One row in the layout of the paper's Table I: the objective's mean wait (change vs NR)
    /// ± sd over seeds.
    pub fn table_one_row(&self) -> String {
        let mut header = String::from("| scenario (trips/vehicles) |");
        let mut row = format!(
            "| {} / {} |",
            thousands(self.trips),
            thousands(self.vehicles)
        );
        for r in &self.rebalancers {
            let _ = write!(header, " {} |", r.label);
            let change = match (r.name, r.change_vs_nr_pct) {
                ("nr", _) | (_, None) => String::new(),
                (_, Some(c)) => format!(" ({c:+.0}%)"),
            };
            let sd = match self.objective {
                Objective::Pickup => r.pickup_wait_min.sd,
                Objective::Assignment => r.mean_wait.sd,
            };
            let _ = write!(row, " {:.2}{} ± {:.2} |", r.objective_wait_min, change, sd);
        }
        let sep: String = header
            .split('|')
            .filter(|s| !s.is_empty())
            .map(|_| "|---")
            .collect::<String>()
            + "|";
        format!("{header}\n{sep}\n{row}\n")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::demand::synthetic::NetworkParams;

    #[test]
    fn a_paired_difference_is_the_mean_of_the_days_with_its_standard_error() {
        // Differences -0.5, 0, 0.5, -1: mean -0.25, sample sd 0.6455, standard error 0.3227.
        let p = Paired::of(&[-0.5, 0.0, 0.5, -1.0]);
        assert!((p.mean + 0.25).abs() < 1e-12);
        assert!((p.se - 0.322_749).abs() < 1e-6, "{p:?}");
        assert_eq!((p.lower, p.days), (2, 4));
        // One day has no spread to measure.
        assert_eq!(
            Paired::of(&[0.3]),
            Paired {
                mean: 0.3,
                se: 0.0,
                lower: 0,
                days: 1
            }
        );
    }

    #[test]
    fn a_rebalancer_is_written_as_its_name() {
        for k in RebalancerKind::KNOWN {
            assert_eq!(serde_json::to_value(k).unwrap(), k.name());
        }
    }

    #[test]
    fn auto_replaces_the_policy_only_by_a_baseline_better_beyond_the_noise() {
        let policy = vec![10.0, 12.0, 9.0, 11.0];
        // Lower on average but not on every replay: within the noise.
        let noisy = vec![8.0, 13.0, 7.0, 11.5];
        // Lower on every replay by about the same.
        let better = vec![9.5, 11.4, 8.6, 10.5];
        let best = vec![9.0, 11.0, 8.0, 10.0];
        let worse = vec![11.0, 13.0, 10.0, 12.0];
        let one = |per: &[Vec<f64>], z| pick(&[per], z);
        let p = || policy.clone();
        assert_eq!(one(&[p(), noisy.clone(), worse], 2.0), 0);
        assert_eq!(one(&[p(), noisy.clone(), better.clone()], 2.0), 2);
        // Of two better beyond the noise, the lower.
        assert_eq!(one(&[p(), better.clone(), best.clone()], 2.0), 2);
        assert_eq!(one(&[p(), best.clone(), better], 2.0), 1);
        // With no margin asked, the lower mean wins; a tie keeps the policy.
        assert_eq!(one(&[p(), noisy.clone()], 0.0), 1);
        assert_eq!(one(&[p(), p()], 0.0), 0);
        // Better one way of replaying and not the other: the policy stays.
        let (a, b) = ([p(), best], [p(), noisy]);
        assert_eq!(pick(&[&a, &b], 2.0), 0);
        assert_eq!(pick(&[&a, &a], 2.0), 1);
    }

    #[test]
    fn a_recorded_day_has_every_decision_and_what_was_asked() {
        let source = SyntheticSource::new(NetworkParams::default(), 5, 5, 300);
        let spec = EvalSpec {
            trips: 3000,
            rebalancers: vec![RebalancerKind::PlusOne],
            seeds: 1,
            first_seed: 0,
            sim: Config {
                vehicles: 100,
                ..Config::default()
            },
            rr_max_requests: None,
            objective: Objective::Pickup,
            lambda: 0.0,
            policy: None,
            dispatcher: crate::dispatch::DispatcherKind::default(),
        };
        let frames = record_day(&source, &spec, RebalancerKind::Nr, 3).unwrap();
        assert_eq!(frames.len(), 24);
        assert!(frames.iter().all(|f| f.rebalancing.total() == 0));
        assert_eq!(frames[10].minute, 600);
        let plus = record_day(&source, &spec, RebalancerKind::PlusOne, 3).unwrap();
        // +1 asks for one vehicle per recent request, in its cell, while the free ones last.
        for f in &plus {
            let (want, free) = (f.waiting_requests.total(), f.free_vehicles.total());
            if want <= free {
                assert_eq!(f.rebalancing, f.waiting_requests, "minute {}", f.minute);
            } else {
                assert!(
                    f.rebalancing.total() <= free.max(1) + 25,
                    "minute {}",
                    f.minute
                );
            }
        }
        assert!(plus.iter().any(|f| f.rebalancing.total() > 0));
        assert!(matches!(
            record_day(&source, &spec, RebalancerKind::Rl, 3),
            Err(Error::NoPolicy)
        ));
        // The heatmap picks the decision nearest each hour.
        let at = crate::plot::frames_at(&plus, &[0, 12, 23]);
        assert_eq!(
            at.iter().map(|f| f.minute).collect::<Vec<_>>(),
            [0, 720, 1380]
        );
    }
}
