//! `rebalancer = "auto"`: the policy, unless replays of the operator's latest recorded week on
//! its road network (`network`) show a baseline serving riders better: `fleetrl eval`'s `auto`
//! ([`crate::eval::choose`]) on the demand the service recorded.
//!
//! The choice is made once per recorded day, on a blocking thread, the first time an interval
//! is decided after that day is over. The latest week's recorded requests that have a
//! destination and lie in the area, pooled at their time of day, are the history, on the
//! network's own grid of the policy's cells, for a day of their mean size served by the fleet
//! of the interval that starts the choice. `picked` is eval's name for it (`nr` is the
//! service's `none`).
//!
//! Before the first recorded day is over, the choice is `fleetrl eval`'s `auto-today`
//! ([`choose_today`]): every [`eval::AUTO_TODAY_EVERY_MIN`] minutes from the day's first
//! recorded request, the policy or +1 or none, on the day's requests so far. Without a network
//! the policy serves.

use super::config;
use super::recorded::{Day, date_of};
use crate::demand::Scenario;
use crate::eval::{self, EvalSpec};
use crate::metrics::Objective;
use crate::network::RoadNetwork;
use crate::policy::OnnxPolicy;
use serde::Serialize;
use std::sync::{Arc, Mutex};

/// What `auto` chose, and on what.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Chosen {
    /// The latest recorded day it replayed (local date).
    pub day: String,
    /// The recorded days it replayed, pooled: the latest week's.
    pub days: usize,
    /// Chosen on the requests of `day` so far (no recorded day is over yet), among the
    /// candidates that need no other day (`fleetrl eval`'s `auto-today`).
    pub so_far: bool,
    /// Trips of a day: the pooled days' mean (with `so_far`, the day's so far).
    pub trips: usize,
    pub vehicles: usize,
    #[serde(flatten)]
    pub choice: eval::Choice,
}

impl Chosen {
    /// The service's rebalancer for the choice.
    pub fn rebalancer(&self) -> config::Rebalancer {
        use eval::RebalancerKind as K;
        match self.choice.picked {
            K::PlusOne => config::Rebalancer::PlusOne,
            K::TSar => config::Rebalancer::TSar,
            K::Mcf => config::Rebalancer::Mcf,
            K::Nr => config::Rebalancer::None,
            // The policy, with or without a forecast (auto-today's candidate: before a
            // recorded day there is none), and the kinds that are not candidates.
            _ => config::Rebalancer::Rl,
        }
    }
}

/// What a choice is made on: a recorded day once it is over, or a time of a day still under
/// way (`slot`: the number of [`eval::AUTO_TODAY_EVERY_MIN`] spans since its first request).
/// Later keys supersede earlier ones: a day's choices so far, then its choice once over.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub struct Key {
    pub day: i64,
    pub slot: u32,
}

impl Key {
    /// The choice on recorded day `day`, over.
    pub fn day(day: i64) -> Self {
        Self {
            day,
            slot: u32::MAX,
        }
    }

    /// The choice on `day`'s requests so far, in span `slot` (at least 1) of the day.
    pub fn so_far(day: i64, slot: u32) -> Self {
        Self { day, slot }
    }
}

#[derive(Debug, Default)]
struct State {
    /// Bumped by [`Auto::reset`]: a choice started before it is dropped when it ends.
    epoch: u64,
    /// What the latest choice was started on.
    key: Option<Key>,
    running: bool,
    chosen: Option<Chosen>,
    /// Why the latest choice failed, if it did.
    error: Option<String>,
}

/// The `auto` rebalancer's state, shared with the thread that chooses.
#[derive(Clone, Debug, Default)]
pub struct Auto(Arc<Mutex<State>>);

/// What `GET /v1/model` shows of `auto`.
#[derive(Clone, Debug, Serialize)]
pub struct AutoView {
    /// What serves now: the choice's rebalancer, `rl` before one.
    pub serving: &'static str,
    pub chosen: Option<Chosen>,
    pub running: bool,
    pub error: Option<String>,
}

impl State {
    /// The rebalancer that serves: the latest choice's, the policy before one.
    fn serving(&self) -> config::Rebalancer {
        self.chosen
            .as_ref()
            .map_or(config::Rebalancer::Rl, Chosen::rebalancer)
    }
}

impl Auto {
    fn state(&self) -> std::sync::MutexGuard<'_, State> {
        self.0.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// The rebalancer that serves now: the latest choice's, the policy before one.
    pub fn current(&self) -> config::Rebalancer {
        self.state().serving()
    }

    pub fn view(&self) -> AutoView {
        let s = self.state();
        AutoView {
            serving: s.serving().name(),
            chosen: s.chosen.clone(),
            running: s.running,
            error: s.error.clone(),
        }
    }

    /// Whether a choice on `key` is still to start.
    pub fn wants(&self, key: Key) -> bool {
        let s = self.state();
        !s.running && s.key.is_none_or(|k| k < key)
    }

    /// Forgets the choice (a new model): the policy serves until the next one.
    pub fn reset(&self) {
        let mut s = self.state();
        *s = State {
            epoch: s.epoch + 1,
            ..State::default()
        };
    }

    /// Starts choosing on `key` on a blocking thread (tokio's when in a runtime) unless a
    /// choice is running or `key` (or a later one) is chosen on already; `done` gets the
    /// result, and a failure (a panic included) keeps the choice before it.
    pub fn start(
        &self,
        key: Key,
        choose: impl FnOnce() -> Result<Chosen, String> + Send + 'static,
        done: impl FnOnce(&Result<Chosen, String>) + Send + 'static,
    ) {
        let epoch = {
            let mut s = self.state();
            if s.running || s.key.is_some_and(|k| k >= key) {
                return;
            }
            s.running = true;
            s.key = Some(key);
            s.epoch
        };
        let me = self.clone();
        let job = move || {
            let out = std::panic::catch_unwind(std::panic::AssertUnwindSafe(choose))
                .unwrap_or_else(|_| Err("the choice panicked".into()));
            done(&out);
            let mut s = me.state();
            if s.epoch != epoch {
                return;
            }
            s.running = false;
            match out {
                Ok(c) => {
                    s.chosen = Some(c);
                    s.error = None;
                }
                Err(e) => s.error = Some(e),
            }
        };
        match tokio::runtime::Handle::try_current() {
            Ok(rt) => drop(rt.spawn_blocking(job)),
            Err(_) => job(),
        }
    }
}

/// Threads a choice runs its replays on.
pub const AUTO_THREADS: usize = 1;

/// What a choice needs from the service.
pub struct Inputs {
    pub network: Arc<RoadNetwork>,
    pub policy: Arc<OnnxPolicy>,
    pub nx: usize,
    pub ny: usize,
    pub interval_min: u32,
    pub objective: Objective,
    pub seed: u64,
    /// The fleet of the interval that starts the choice.
    pub fleet: usize,
    /// The operator's dispatcher, as the replays model it.
    pub model: super::config::DispatchModel,
}

/// `eval::choose` on recorded `days` (newest first), pooled: their requests on the network's
/// grid at their time of day, for a day of their mean size served by the fleet of now.
///
/// # Errors
/// Days with no trip to replay, no fleet, a network without WGS84 coordinates, or the
/// simulation's error, as a message.
pub fn choose(days: &[Day], inputs: &Inputs) -> Result<Chosen, String> {
    replay(days, false, inputs)
}

/// `fleetrl eval`'s `auto-today` on `day`, a day still under way: its requests so far (those
/// with a destination in the area), served by the fleet of now, among
/// [`eval::AUTO_TODAY_CANDIDATES`] (the policy without a forecast, +1, none: no recorded day
/// is over to forecast from).
///
/// # Errors
/// As [`choose`], and fewer than twice [`eval::AUTO_MIN_TRIPS`] requests so far.
pub fn choose_today(day: &Day, inputs: &Inputs) -> Result<Chosen, String> {
    replay(std::slice::from_ref(day), true, inputs)
}

/// The choice on `days` pooled: [`choose`]'s, or with `so_far` [`choose_today`]'s.
fn replay(days: &[Day], so_far: bool, inputs: &Inputs) -> Result<Chosen, String> {
    let net = &inputs.network;
    let grid = crate::demand::import::grid_over(net, inputs.nx, inputs.ny);
    let vehicles = inputs.fleet;
    let sim = crate::sim::Config {
        vehicles,
        rebalance_interval_min: inputs.interval_min,
        seed: inputs.seed,
        divert_rebalancing: inputs.model.divert_rebalancing,
        ..crate::sim::Config::default()
    };
    let pooled = super::recorded::pooled_trips(days, net, &grid, sim.capacity)?;
    let date = days.first().map_or_else(String::new, |d| date_of(d.day));
    let trips = pooled.len() / days.len().max(1);
    if so_far && (trips < 2 * eval::AUTO_MIN_TRIPS || vehicles == 0) {
        return Err(format!(
            "{date}: {trips} trips so far and a fleet of {vehicles} to replay (at least {} trips)",
            2 * eval::AUTO_MIN_TRIPS
        ));
    }
    if trips == 0 || vehicles == 0 {
        return Err(format!(
            "{date}: {} trips over {} days and a fleet of {vehicles} to replay",
            pooled.len(),
            days.len()
        ));
    }
    let history =
        Scenario::new(date.clone(), Arc::clone(net), grid, pooled).map_err(|e| e.to_string())?;
    let spec = EvalSpec {
        trips,
        rebalancers: Vec::new(),
        seeds: 1,
        first_seed: inputs.seed,
        sim,
        rr_max_requests: None,
        objective: inputs.objective,
        lambda: 0.0,
        policy: Some(Arc::clone(&inputs.policy)),
        dispatcher: inputs.model.dispatcher,
    };
    let (candidates, max_replays): (&[eval::RebalancerKind], usize) = if so_far {
        (&eval::AUTO_TODAY_CANDIDATES, eval::AUTO_TODAY_MAX_REPLAYS)
    } else {
        (&eval::AUTO_CANDIDATES, eval::AUTO_MAX_REPLAYS)
    };
    // One core: the service goes on answering while it chooses.
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(AUTO_THREADS)
        .build()
        .map_err(|e| e.to_string())?;
    let choice = pool
        .install(|| {
            eval::choose_among(
                candidates,
                max_replays,
                &history,
                trips,
                vehicles,
                inputs.model.dispatcher,
                &spec,
                inputs.seed,
            )
        })
        .map_err(|e| crate::error_chain(&e))?;
    Ok(Chosen {
        day: date,
        days: days.len(),
        so_far,
        trips,
        vehicles,
        choice,
    })
}

impl super::App {
    /// Starts `auto`'s choice on the latest week of recorded days before `interval`'s, for a
    /// fleet of `fleet` (the interval's observation), when there is a road network and a
    /// fleet, the latest of those days is over (a snapshot after it was seen) and not chosen on
    /// yet, and no choice is running. Before any recorded day is over, the choice is on
    /// today's requests so far, every [`crate::eval::AUTO_TODAY_EVERY_MIN`] minutes from its
    /// first ([`choose_today`]).
    pub(super) fn refresh_auto(&self, interval: i64, fleet: usize) {
        // No fleet in sight yet (a start before the first vehicles): the next interval tries.
        let (Some(net), true) = (&self.area.network, fleet > 0) else {
            return;
        };
        let now = interval as f64 * self.cfg.interval_s() as f64;
        // The latest week of recorded days before today, newest first, as the forecast reads;
        // or today so far, when no day before it is recorded.
        enum On {
            Days(Vec<Day>),
            Today(Day),
        }
        let (key, on) = {
            let rec = self.recorder.lock().unwrap_or_else(|p| p.into_inner());
            let today = rec.day_of(now);
            let days = rec.week_before(today);
            match days.first() {
                Some(&d) => {
                    let key = Key::day(d);
                    if !self.auto.wants(key) {
                        return;
                    }
                    let days: Vec<Day> = days.into_iter().map(|d| rec.day(d)).collect();
                    if days[0].in_progress {
                        return;
                    }
                    (key, On::Days(days))
                }
                None => {
                    let day = rec.day(today);
                    // Too few requests yet to replay: the policy goes on, and a later
                    // interval tries.
                    if day.requests.len() < 2 * crate::eval::AUTO_MIN_TRIPS {
                        return;
                    }
                    let Some(first) = day.requests.iter().map(|r| r.requested_at).reduce(f64::min)
                    else {
                        return;
                    };
                    let span = crate::eval::AUTO_TODAY_EVERY_MIN as f64 * 60.0;
                    let slot = ((now - first) / span).floor();
                    if slot < 1.0 {
                        return;
                    }
                    let key = Key::so_far(today, slot as u32);
                    if !self.auto.wants(key) {
                        return;
                    }
                    (key, On::Today(day))
                }
            }
        };
        let inputs = Inputs {
            network: Arc::clone(net.road()),
            policy: self.model().0,
            nx: self.area.grid.nx(),
            ny: self.area.grid.ny(),
            interval_min: (self.cfg.interval_s() / 60).max(1) as u32,
            objective: self.cfg.objective,
            seed: self.cfg.seed,
            fleet,
            model: self.cfg.dispatch_model(),
        };
        let metrics = Arc::clone(&self.metrics);
        self.auto.start(
            key,
            move || match &on {
                On::Days(days) => choose(days, &inputs),
                On::Today(day) => choose_today(day, &inputs),
            },
            move |out| match out {
                Ok(c) => {
                    metrics.auto_choice.reset();
                    metrics
                        .auto_choice
                        .with_label_values(&[c.rebalancer().name()])
                        .set(1);
                    tracing::info!(
                        day = %c.day,
                        so_far = c.so_far,
                        trips = c.trips,
                        vehicles = c.vehicles,
                        picked = c.choice.picked.name(),
                        replays = c.choice.replays,
                        "auto: chosen on {}",
                        if c.so_far { "the day so far" } else { "the recorded days" }
                    );
                }
                Err(e) => tracing::warn!(error = %e, "auto: no choice"),
            },
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use eval::RebalancerKind as K;

    fn chosen(picked: K) -> Chosen {
        Chosen {
            day: "2026-01-01".into(),
            days: 1,
            so_far: false,
            trips: 1,
            vehicles: 1,
            choice: eval::Choice {
                picked,
                scores: Vec::new(),
                filled_scores: Vec::new(),
                replays: 2,
                half_trips: 1,
                half_vehicles: 1,
            },
        }
    }

    #[test]
    fn each_candidate_of_eval_is_served_as_the_services_own_rebalancer() {
        let names: Vec<&str> = eval::AUTO_CANDIDATES
            .iter()
            .map(|&k| chosen(k).rebalancer().name())
            .collect();
        assert_eq!(names, ["rl", "plus-one", "t-sar", "mcf", "none"]);
        let today: Vec<&str> = eval::AUTO_TODAY_CANDIDATES
            .iter()
            .map(|&k| chosen(k).rebalancer().name())
            .collect();
        assert_eq!(today, ["rl", "plus-one", "none"]);
    }

    #[test]
    fn a_day_is_chosen_on_once_and_a_failure_keeps_the_choice_before() {
        let day = Key::day;
        let auto = Auto::default();
        assert!(auto.wants(day(3)));
        // Outside a runtime the choice runs at once.
        auto.start(day(3), || Ok(chosen(K::Mcf)), |_| {});
        assert_eq!(auto.current(), config::Rebalancer::Mcf);
        assert!(!auto.wants(day(3)) && !auto.wants(day(2)) && auto.wants(day(4)));
        auto.start(day(3), || Ok(chosen(K::Nr)), |_| {});
        assert_eq!(
            auto.current(),
            config::Rebalancer::Mcf,
            "day 3 is chosen on"
        );
        auto.start(day(4), || Err("no trips".into()), |_| {});
        let v = auto.view();
        assert_eq!((v.serving, v.error.as_deref()), ("mcf", Some("no trips")));
        // A choice that panics is a failure, and the next day is chosen on again.
        auto.start(day(5), || panic!("a bug"), |_| {});
        let v = auto.view();
        assert_eq!(v.error.as_deref(), Some("the choice panicked"));
        assert!(!v.running && auto.wants(day(6)));
        // A new model forgets the choice: the policy serves, and day 5 is chosen on again.
        auto.reset();
        assert_eq!(auto.current(), config::Rebalancer::Rl);
        assert!(auto.wants(day(5)));
    }

    #[test]
    fn a_days_choices_so_far_come_in_order_and_its_choice_once_over_supersedes_them() {
        let auto = Auto::default();
        let so_far = Key::so_far;
        assert!(auto.wants(so_far(7, 1)));
        auto.start(so_far(7, 1), || Ok(chosen(K::PlusOne)), |_| {});
        assert_eq!(auto.current(), config::Rebalancer::PlusOne);
        assert!(!auto.wants(so_far(7, 1)) && auto.wants(so_far(7, 2)));
        auto.start(so_far(7, 2), || Ok(chosen(K::Nr)), |_| {});
        assert_eq!(auto.current(), config::Rebalancer::None);
        // Day 7 over: its own choice comes after every one made while it went on.
        assert!(auto.wants(Key::day(7)) && !auto.wants(so_far(6, 9)));
        auto.start(Key::day(7), || Ok(chosen(K::Rl)), |_| {});
        assert_eq!(auto.current(), config::Rebalancer::Rl);
        assert!(!auto.wants(so_far(7, 3)) && auto.wants(Key::day(8)));
    }
}
