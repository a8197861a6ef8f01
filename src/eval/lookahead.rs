//! `rl-lookahead`: the learned policy, each of its decisions checked where the fleet is busy
//! by running the day on from now, twice: with the policy's requests and with none. Each copy
//! starts from the run as an operator's snapshot says it ([`Simulator::resumed`]: each vehicle
//! where it is, each busy one free where and when its trip ends, the riders waiting), as the
//! service's `rl-lookahead` starts from the latest snapshot, and runs a draw of the forecast's
//! trips of the next [`LookaheadSpec::horizon_min`] in place of the day's (the future it must
//! not see; [`Simulator::fork`]); the policy decides after, in both. The requests
//! are kept unless none waits riders less, beyond the noise of the forecast's draws. Where
//! rebalancing tips a short fleet into long pick-ups, the copies see it coming; where the fleet
//! is free enough, the policy's decisions stand unchecked (the model card's "`rl-lookahead`:
//! looking ahead where the fleet is busy").

use super::{
    Error, EvalSpec, RebalancerKind, ScenarioSource, SeedResult, check_run, learned_with_forecast,
    simulator, thousands,
};
use crate::demand::{Scenario, Trip};
use crate::metrics::RunReport;
use crate::policy::onnx::LearnedRebalancer;
use crate::rebalance::{RebalanceAction, Rebalancer};
use crate::rng::SimRng;
use crate::sim::{self, Simulator};
use rand::{RngExt, SeedableRng};
use serde::Serialize;

/// How far and how often a decision looks ahead.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LookaheadSpec {
    /// Minutes each copy runs past the decision.
    pub horizon_min: u32,
    /// Forecast draws per decision, each run with and without the requests.
    pub replicates: u32,
    /// Standard errors (over the draws) by which no requests must wait riders less to be
    /// chosen: the forecast is other days, and a decision it cannot tell apart stays the
    /// policy's.
    pub z: f64,
    /// Decisions are checked only where at least this share of the fleet is not free.
    pub busy: f64,
}

impl Default for LookaheadSpec {
    /// 2 h, 8 draws, 1 standard error, a fleet 60 % busy (chosen on validation days: the
    /// model card's "`rl-lookahead`"). A lower bar checks ample fleets too, whose moves pay over
    /// more than the horizon and whose checks then cost.
    fn default() -> Self {
        Self {
            horizon_min: 120,
            replicates: 8,
            z: 1.0,
            busy: 0.6,
        }
    }
}

impl LookaheadSpec {
    /// Whether a decision on `obs` is checked: at least [`busy`](Self::busy) of the fleet is
    /// not free.
    pub fn is_busy(&self, obs: &crate::rebalance::Observation) -> bool {
        let fleet = f64::from(obs.fleet_size.max(1));
        1.0 - obs.free_vehicles.total() as f64 / fleet >= self.busy
    }
}

/// What the lookahead did over a run.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct LookaheadLog {
    /// Decisions in which the policy asked for requests.
    pub decisions: u32,
    /// Of those, the ones checked: the fleet was busy enough.
    pub checked: u32,
    /// Of those, the ones where no requests was chosen.
    pub held: u32,
}

/// One draw of the next trips: `round(scale x n)` trips drawn with replacement from the `n`
/// trips of `history` in `(from_s, to_s]` (a bootstrap: the draws differ as other samples of
/// those days would), each moved in time by up to [`super::auto::AUTO_JITTER_S`] either way
/// (kept in the window), as `auto`'s replays fill a day.
fn forecast_draw(
    history: &Scenario,
    from_s: f64,
    to_s: f64,
    scale: f64,
    rng: &mut SimRng,
) -> Vec<Trip> {
    let pool: Vec<Trip> = history
        .trips()
        .iter()
        .filter(|t| t.time_s > from_s && t.time_s <= to_s)
        .copied()
        .collect();
    if pool.is_empty() {
        return pool;
    }
    let n = (scale * pool.len() as f64).round() as usize;
    let mut out: Vec<Trip> = (0..n)
        .map(|_| {
            let t = pool[rng.random_range(0..pool.len())];
            super::auto::jittered(t, from_s + 60.0, to_s, rng)
        })
        .collect();
    out.sort_by(|a, b| a.time_s.total_cmp(&b.time_s));
    out
}

/// The pick-up wait of a copy of `sim` under `action` now and `policy` after, up to
/// `until_min`, beyond the day's so far.
fn rollout(
    sim: &Simulator,
    future: &[Trip],
    seed: u64,
    action: RebalanceAction,
    policy: &LearnedRebalancer,
    until_min: u32,
) -> Result<f64, sim::Error> {
    let mut fork = sim.fork(future, seed)?;
    let base = sim.pickup_cost_so_far();
    let mut policy = policy.clone();
    fork.apply(action)?;
    while let Some(obs) = fork.advance()? {
        if obs.minute >= until_min {
            break;
        }
        let a = policy.decide(&obs, fork.rng_mut());
        fork.apply(a)?;
    }
    Ok(fork.pickup_cost_so_far() - base)
}

/// Whether `action` asks for any request.
pub fn asks_for_any(action: &RebalanceAction) -> bool {
    match action {
        RebalanceAction::None => false,
        RebalanceAction::Cells(c) => c.total() > 0,
        RebalanceAction::Nodes(n) => !n.is_empty(),
    }
}

/// Whether no requests waits riders less than `action` over the next `spec.horizon_min` by
/// more than `spec.z` standard errors, over `spec.replicates` draws of the forecast (`history`'s
/// trips, `scale` times as many), each run both ways with the same trips and the same random
/// choices, on copies of `sim` ([`Simulator::fork`]) with `policy` deciding after.
///
/// # Errors
/// The simulation's: `sim` must have its decision pending.
pub fn none_is_better(
    sim: &Simulator,
    action: &RebalanceAction,
    policy: &LearnedRebalancer,
    (history, scale): (&Scenario, f64),
    spec: LookaheadSpec,
    seed: u64,
) -> Result<bool, sim::Error> {
    let t0 = sim.minute();
    let until = t0 + spec.horizon_min;
    let mut saved = Vec::with_capacity(spec.replicates as usize);
    for rep in 0..spec.replicates {
        let s = seed
            .wrapping_mul(1_000_003)
            .wrapping_add(u64::from(t0) * 101 + u64::from(rep));
        let mut rng = SimRng::seed_from_u64(s);
        let (from_s, to_s) = (f64::from(t0) * 60.0, f64::from(until) * 60.0);
        let future = forecast_draw(history, from_s, to_s, scale, &mut rng);
        let with = rollout(sim, &future, s, action.clone(), policy, until)?;
        let without = rollout(sim, &future, s, RebalanceAction::None, policy, until)?;
        saved.push(with - without);
    }
    let n = saved.len() as f64;
    let mean = saved.iter().sum::<f64>() / n;
    let var = saved.iter().map(|d| (d - mean).powi(2)).sum::<f64>() / (n - 1.0).max(1.0);
    Ok(mean > 0.0 && mean > spec.z * (var / n).sqrt())
}

/// Runs the day of `sim` with `policy`, each decision with requests, where the fleet is busy,
/// checked against none on the forecast `history` (rescaled to `day_trips`).
///
/// # Errors
/// The simulation's.
pub fn run(
    sim: &mut Simulator,
    policy: &mut LearnedRebalancer,
    history: &Scenario,
    day_trips: usize,
    spec: LookaheadSpec,
    seed: u64,
) -> Result<(RunReport, LookaheadLog), sim::Error> {
    let scale = day_trips as f64 / history.trips().len().max(1) as f64;
    let mut log = LookaheadLog::default();
    while let Some(obs) = sim.advance()? {
        let mut action = policy.decide(&obs, sim.rng_mut());
        if asks_for_any(&action) {
            log.decisions += 1;
            if spec.is_busy(&obs) && spec.replicates > 0 {
                log.checked += 1;
                // From the run as a snapshot says it, as the service looks ahead.
                let live = sim.resumed()?;
                if none_is_better(&live, &action, policy, (history, scale), spec, seed)? {
                    log.held += 1;
                    action = RebalanceAction::None;
                }
            }
        }
        sim.apply(action)?;
    }
    Ok((sim.report(), log))
}

/// `rl-lookahead`'s run of `day` under `seed`.
pub(super) fn run_day(
    source: &dyn ScenarioSource,
    spec: &EvalSpec,
    (day, training): (&Scenario, &Scenario),
    seed: u64,
) -> Result<SeedResult, Error> {
    let kind = RebalancerKind::RlLookahead;
    let mut policy = learned_with_forecast(day, training, spec);
    let (report, log) = simulator(source, spec, day, seed)
        .and_then(|mut sim| {
            run(
                &mut sim,
                &mut policy,
                training,
                day.trips().len(),
                LookaheadSpec::default(),
                seed,
            )
        })
        .map_err(|source| Error::Sim {
            seed,
            rebalancer: kind.name(),
            source,
        })?;
    check_run(&policy, seed, kind.name())?;
    Ok(SeedResult {
        seed,
        auto: None,
        auto_today: Vec::new(),
        lookahead: Some(log),
        report,
    })
}

/// What `rl-lookahead` did over the seeds: `rl-lookahead checked 20 of its 470 decisions with
/// requests (a fleet at least 60 % busy) and held 11: ...`.
pub(super) fn summary(per_seed: &[SeedResult]) -> String {
    let spec = LookaheadSpec::default();
    let (mut checked, mut held, mut decisions) = (0u64, 0u64, 0u64);
    for s in per_seed {
        if let Some(log) = s.lookahead {
            checked += u64::from(log.checked);
            held += u64::from(log.held);
            decisions += u64::from(log.decisions);
        }
    }
    format!(
        "rl-lookahead checked {} of its {} decisions with requests (a fleet at least {:.0} % \
         busy) and held {}: no requests waited riders less over the next {} min, by more than \
         {} x its standard error over {} draws of the forecast",
        thousands(checked as usize),
        thousands(decisions as usize),
        100.0 * spec.busy,
        thousands(held as usize),
        spec.horizon_min,
        spec.z,
        spec.replicates
    )
}
