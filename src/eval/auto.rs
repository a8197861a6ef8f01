//! `auto` and `auto-today`: the learned policy, unless replays of the history (other days, or
//! the day's own requests so far) show a baseline serving riders better beyond their noise.

use super::{Error, EvalSpec, Paired, RebalancerKind, build};
use crate::demand::Scenario;
use crate::dispatch::DispatcherKind;
use crate::rebalance::{Observation, RebalanceAction, Rebalancer};
use crate::rng::SimRng;
use crate::sim::{Config, Simulator};
use rayon::prelude::*;
use serde::Serialize;
use std::sync::Arc;

/// The rebalancers `auto` chooses among, ties to the earlier: the learned policy, the
/// heuristics the product is compared with, and no rebalancing at all.
pub const AUTO_CANDIDATES: [RebalancerKind; 5] = [
    RebalancerKind::Rl,
    RebalancerKind::PlusOne,
    RebalancerKind::TSar,
    RebalancerKind::Mcf,
    RebalancerKind::Nr,
];
/// `auto` splits its history this many trips over a half-day replay's size times (at least
/// [`AUTO_MIN_REPLAYS`] and at most [`AUTO_MAX_REPLAYS`] random splits, each replaying both
/// halves, each way): small days, whose outcomes vary most, get the most splits.
pub const AUTO_REPLAY_TRIPS: usize = 200_000;
pub const AUTO_MIN_REPLAYS: usize = 2;
pub const AUTO_MAX_REPLAYS: usize = 40;
/// With fewer trips in a half of the history `auto` has nothing to go on and runs `rl`.
pub const AUTO_MIN_TRIPS: usize = 20;
/// A trip drawn again to fill a replay moves by up to this many seconds either way.
pub const AUTO_JITTER_S: f64 = 900.0;
/// Standard errors by which a baseline must beat the policy on the history to replace it.
pub const AUTO_Z: f64 = 3.0;

/// `t` moved in time by up to [`AUTO_JITTER_S`] either way, kept in `[lo, hi]`: a trip drawn
/// again to fill a day (`auto`'s replays, `rl-lookahead`'s draws of the forecast).
pub(super) fn jittered(
    mut t: crate::demand::Trip,
    lo: f64,
    hi: f64,
    rng: &mut SimRng,
) -> crate::demand::Trip {
    use rand::RngExt;
    t.time_s = (t.time_s + rng.random_range(-AUTO_JITTER_S..AUTO_JITTER_S)).clamp(lo, hi);
    t
}

/// The rebalancers `auto-today` chooses among, ties to the earlier: those that need no other
/// day, the policy first.
pub const AUTO_TODAY_CANDIDATES: [RebalancerKind; 3] = [
    RebalancerKind::RlNoForecast,
    RebalancerKind::PlusOne,
    RebalancerKind::Nr,
];
/// `auto-today` chooses this many minutes after the day's first request, and again every as
/// many minutes after, each time on all of the day's requests so far.
pub const AUTO_TODAY_EVERY_MIN: u32 = 180;
/// Random splits an `auto-today` choice replays at most: it chooses several times a day, so
/// each choice gets fewer than `auto`'s once-a-day [`AUTO_MAX_REPLAYS`].
pub const AUTO_TODAY_MAX_REPLAYS: usize = 10;

/// One of `auto-today`'s choices: at `minute` (from midnight), on the day's requests before it.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct TodayChoice {
    pub minute: u32,
    /// The day's requests it replayed.
    pub trips: usize,
    #[serde(flatten)]
    pub choice: Choice,
}

/// `auto` where there are no other days: the policy without a forecast, until the day's own
/// requests show +1 or no rebalancing serving them better. Every [`AUTO_TODAY_EVERY_MIN`]
/// minutes from the day's first request it runs [`choose_among`]'s rule on the requests made
/// so far (no later one: what an operator knows then) and the fleet of the day, and serves the
/// choice until the next; a time with no new request since the last choice keeps it. The
/// choices go to `log`.
pub struct AutoToday {
    /// The day; a choice reads its requests (by request time) before its minute.
    day: Scenario,
    vehicles: usize,
    dispatcher: DispatcherKind,
    spec: EvalSpec,
    seed: u64,
    next_min: u32,
    /// Requests the latest choice replayed.
    seen: usize,
    kind: RebalancerKind,
    current: Box<dyn Rebalancer>,
    /// The failure of a rebalancer it served earlier in the day.
    failed: Option<String>,
    log: TodayLog,
}

/// Where an [`AutoToday`] writes its choices.
pub type TodayLog = Arc<std::sync::Mutex<Vec<TodayChoice>>>;

impl AutoToday {
    /// For `day`, served by `vehicles` and `dispatcher`, with `spec`'s policy and settings;
    /// the choices go to `log`.
    pub fn new(
        day: &Scenario,
        vehicles: usize,
        dispatcher: DispatcherKind,
        spec: &EvalSpec,
        seed: u64,
        log: TodayLog,
    ) -> Self {
        let first_min = day.trips().first().map_or(0.0, |t| t.time_s / 60.0);
        let kind = AUTO_TODAY_CANDIDATES[0];
        Self {
            day: day.clone(),
            next_min: first_min.ceil() as u32 + AUTO_TODAY_EVERY_MIN,
            seen: 0,
            current: build(kind, day, day, spec),
            failed: None,
            kind,
            vehicles,
            dispatcher,
            spec: spec.clone(),
            seed,
            log,
        }
    }

    fn choose_now(&mut self, minute: u32) {
        let cut = minute as f64 * 60.0;
        let trips = self.day.trips();
        let seen = trips.partition_point(|t| t.time_s < cut);
        // Too few requests to replay yet, or none since the last choice (the day's window is
        // over): nothing new to go on.
        if seen < 2 * AUTO_MIN_TRIPS || seen == self.seen {
            return;
        }
        self.seen = seen;
        let Ok(history) = Scenario::new(
            self.day.name.clone(),
            Arc::clone(&self.day.network),
            self.day.grid,
            trips[..seen].to_vec(),
        ) else {
            return;
        };
        let seed = self.seed ^ ((minute as u64) << 32);
        let choice = match choose_among(
            &AUTO_TODAY_CANDIDATES,
            AUTO_TODAY_MAX_REPLAYS,
            &history,
            seen,
            self.vehicles,
            self.dispatcher,
            &self.spec,
            seed,
        ) {
            Ok(c) => c,
            Err(e) => {
                eprintln!(
                    "auto-today: the choice at minute {minute} failed, {} goes on: {}",
                    self.kind.name(),
                    crate::error_chain(&e)
                );
                return;
            }
        };
        if choice.picked != self.kind {
            self.failed = self.failed.take().or_else(|| self.current.failure());
            self.kind = choice.picked;
            self.current = build(choice.picked, &history, &history, &self.spec);
        }
        self.log
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .push(TodayChoice {
                minute,
                trips: seen,
                choice,
            });
    }
}

impl Rebalancer for AutoToday {
    fn name(&self) -> &str {
        "auto-today"
    }

    fn failure(&self) -> Option<String> {
        self.failed.clone().or_else(|| self.current.failure())
    }

    fn decide(&mut self, obs: &Observation, rng: &mut SimRng) -> RebalanceAction {
        if obs.minute >= self.next_min {
            self.choose_now(obs.minute);
            // The next span of the day's grid from its first request (as the service counts
            // them), whatever the rebalance interval.
            while self.next_min <= obs.minute {
                self.next_min += AUTO_TODAY_EVERY_MIN;
            }
        }
        self.current.decide(obs, rng)
    }
}

/// What `auto` chose for one day, and why.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Choice {
    pub picked: RebalancerKind,
    /// Per candidate, in the candidates' order ([`AUTO_CANDIDATES`] for `auto`): the objective
    /// per trip on the halves of the history, each at most the scored day's size with the fleet
    /// scaled to it (empty when the history was too small).
    pub scores: Vec<(&'static str, f64)>,
    /// The same on the halves filled up to the scored day's size, with its fleet (the same
    /// days as `scores` when a half has the scored day's trips).
    pub filled_scores: Vec<(&'static str, f64)>,
    /// Random splits of the history replayed (both ways the same splits).
    pub replays: usize,
    /// Trips and vehicles of a day of the halves way: the smaller of the scored day's trips and
    /// half the history's, with the fleet scaled to them (0 when the history was too small).
    /// Below the scored day's, the halves are thinner days than it.
    pub half_trips: usize,
    pub half_vehicles: usize,
}

/// `auto`'s choice for a day of `trips` trips served by `vehicles` (and `dispatcher`): the
/// policy, unless a candidate of [`AUTO_CANDIDATES`] has a lower objective per trip on
/// `history` (the forecast's other days, never the scored day) beyond the replays' noise,
/// however the history is made into days like the scored one.
///
/// Each replay splits the history at random (from `seed` and the replay) into two halves and
/// runs each with the other half as its forecast's history, two ways:
/// - *halves*: the half as it is, cut to the scored day's trips, and the fleet scaled to its
///   trips: the scored day's trips per vehicle, over fewer vehicles a cell when the history is
///   small;
/// - *filled*: the half filled up to the scored day's trips with its own trips drawn again,
///   each moved by up to [`AUTO_JITTER_S`], and the scored day's fleet: its vehicles a cell,
///   over demand that repeats itself.
///
/// Every candidate runs on the same splits and seeds. A baseline replaces the policy only when
/// it is better beyond the noise both ways; of those, the one lowest against the policy on
/// average ([`pick`]). A history with fewer than [`AUTO_MIN_TRIPS`] trips a half
/// gives the policy.
///
/// # Errors
/// The simulation's error.
pub fn choose(
    history: &Scenario,
    trips: usize,
    vehicles: usize,
    dispatcher: DispatcherKind,
    spec: &EvalSpec,
    seed: u64,
) -> Result<Choice, Error> {
    choose_among(
        &AUTO_CANDIDATES,
        AUTO_MAX_REPLAYS,
        history,
        trips,
        vehicles,
        dispatcher,
        spec,
        seed,
    )
}

/// [`choose`] among `candidates`, the first of them the one kept unless another is better
/// beyond the noise, on at most `max_replays` splits.
///
/// # Errors
/// The simulation's error.
#[allow(clippy::too_many_arguments)]
pub fn choose_among(
    candidates: &[RebalancerKind],
    max_replays: usize,
    history: &Scenario,
    trips: usize,
    vehicles: usize,
    dispatcher: DispatcherKind,
    spec: &EvalSpec,
    seed: u64,
) -> Result<Choice, Error> {
    let n = history.trips().len();
    if n < 2 * AUTO_MIN_TRIPS || trips == 0 {
        return Ok(Choice {
            picked: candidates[0],
            scores: Vec::new(),
            filled_scores: Vec::new(),
            replays: 0,
            half_trips: 0,
            half_vehicles: 0,
        });
    }
    // A day of the halves way: the half cut to the scored day's trips.
    let half_trips = trips.min(n / 2);
    // Both ways run the same splits; the halves' days are the smaller, so they set how many.
    let replays = AUTO_REPLAY_TRIPS
        .div_ceil(half_trips)
        .clamp(AUTO_MIN_REPLAYS, max_replays.max(AUTO_MIN_REPLAYS));
    let run = |m| {
        replay_scores(
            candidates, history, trips, vehicles, dispatcher, spec, seed, replays, m,
        )
    };
    let halves = run(half_trips)?;
    // A half as big as the scored day is cut, not filled: the two ways are the same days.
    let filled = if half_trips == trips {
        halves.clone()
    } else {
        run(trips)?
    };
    let best = pick(&[&halves, &filled], AUTO_Z);
    let named = |per: &[Vec<f64>]| {
        candidates
            .iter()
            .zip(per)
            .map(|(k, xs)| (k.name(), mean(xs)))
            .collect()
    };
    Ok(Choice {
        picked: candidates[best],
        scores: named(&halves),
        filled_scores: named(&filled),
        replays,
        half_trips,
        half_vehicles: replay_fleet(vehicles, half_trips, trips),
    })
}

/// Every candidate's objective per trip on each of `replays` splits of `history` (see
/// [`choose`]), the mean of the split's two halves: `per[c][k]`. Each replayed day has `m`
/// trips: the half cut to them (the halves way, `m` at most half the history) or filled up to
/// them (the filled way, `m` the scored day's `trips`). The halves of a split are
/// complements, so the split, not the half, is the unit the noise is measured in.
#[allow(clippy::too_many_arguments)]
fn replay_scores(
    candidates: &[RebalancerKind],
    history: &Scenario,
    trips: usize,
    vehicles: usize,
    dispatcher: DispatcherKind,
    spec: &EvalSpec,
    seed: u64,
    replays: usize,
    m: usize,
) -> Result<Vec<Vec<f64>>, Error> {
    use rand::seq::SliceRandom;
    use rand::{RngExt, SeedableRng};
    let n = history.trips().len();
    let day_of = |trips: Vec<crate::demand::Trip>| {
        Scenario::new(
            history.name.clone(),
            Arc::clone(&history.network),
            history.grid,
            trips,
        )
        .expect("trips of a valid day make a valid day")
    };
    let (lo, hi) = history
        .trips()
        .iter()
        .fold((f64::MAX, f64::MIN), |(a, b), t| {
            (a.min(t.time_s), b.max(t.time_s))
        });
    // Per replay, per half: the day replayed and the other half, its forecast's history.
    let splits: Vec<[(Scenario, Scenario); 2]> = (0..replays as u64)
        .map(|r| {
            let mut all = history.trips().to_vec();
            let mut rng = SimRng::seed_from_u64(seed ^ 0xA070_5E1E_C7ED ^ (r << 40));
            all.shuffle(&mut rng);
            let second = all.split_off(n / 2);
            let mut draw = |from: &[crate::demand::Trip]| {
                let mut out: Vec<_> = from[..m.min(from.len())].to_vec();
                while out.len() < m {
                    out.push(jittered(
                        from[rng.random_range(0..from.len())],
                        lo,
                        hi,
                        &mut rng,
                    ));
                }
                day_of(out)
            };
            let (a, b) = (draw(&all), draw(&second));
            [(a, day_of(second)), (b, day_of(all))]
        })
        .collect();
    let fleet = replay_fleet(vehicles, m, trips);
    let runs: Vec<(usize, usize, usize)> = (0..candidates.len())
        .flat_map(|c| (0..replays).flat_map(move |r| (0..2).map(move |h| (c, r, h))))
        .collect();
    let scores: Vec<Result<f64, Error>> = runs
        .par_iter()
        .map(|&(c, r, h)| {
            let kind = candidates[c];
            let (day, other) = (&splits[r][h].0, &splits[r][h].1);
            let cfg = Config {
                seed: seed.wrapping_mul(1_000).wrapping_add((2 * r + h) as u64),
                vehicles: fleet,
                ..spec.sim.clone()
            };
            let mut reb = build(kind, day, other, spec);
            let report = Simulator::with_dispatcher(day, cfg, dispatcher.build())
                .and_then(|mut sim| sim.run(reb.as_mut()))
                .map_err(|source| Error::Sim {
                    seed,
                    rebalancer: kind.name(),
                    source,
                })?;
            super::check_run(reb.as_ref(), seed, kind.name())?;
            Ok(report.objective(spec.objective, spec.lambda) / m as f64)
        })
        .collect();
    let mut per: Vec<Vec<f64>> = vec![vec![0.0; replays]; candidates.len()];
    for (&(c, r, _), score) in runs.iter().zip(scores) {
        per[c][r] += score? / 2.0;
    }
    Ok(per)
}

/// The fleet of a replay of `m` trips for a scored day of `trips` served by `vehicles`: the
/// scored day's trips per vehicle, at least one.
fn replay_fleet(vehicles: usize, m: usize, trips: usize) -> usize {
    ((vehicles as f64 * m as f64 / trips as f64).round() as usize).max(1)
}

fn mean(xs: &[f64]) -> f64 {
    xs.iter().sum::<f64>() / xs.len() as f64
}

/// Which candidates beat the policy beyond the noise over paired scores (`per[c][k]`:
/// candidate `c` on replay `k`, lower is better; candidate 0 is the policy, never qualified):
/// the paired difference's mean plus `z` standard errors is below zero.
pub fn qualified(per: &[Vec<f64>], z: f64) -> Vec<bool> {
    let policy = &per[0];
    let mut out = vec![false; per.len()];
    if policy.is_empty() {
        return out;
    }
    for c in 1..per.len() {
        let d: Vec<f64> = per[c].iter().zip(policy).map(|(x, y)| x - y).collect();
        let p = Paired::of(&d);
        out[c] = p.mean + z * p.se < 0.0;
    }
    out
}

/// `auto`'s rule over the ways of replaying the history (`ways[w][c][k]`, see [`qualified`]):
/// of the candidates qualified over the policy in every way, the lowest against the policy
/// (its mean over the policy's, summed over the ways); the policy (0) when none is.
pub fn pick(ways: &[&[Vec<f64>]], z: f64) -> usize {
    let ok: Vec<Vec<bool>> = ways.iter().map(|per| qualified(per, z)).collect();
    let against = |c: usize| {
        ways.iter()
            .map(|per| mean(&per[c]) / mean(&per[0]))
            .sum::<f64>()
    };
    (1..ways[0].len())
        .filter(|&c| ok.iter().all(|o| o[c]))
        .map(|c| (c, against(c)))
        .min_by(|x, y| x.1.total_cmp(&y.1))
        .map_or(0, |(c, _)| c)
}
