//! `rebalancer = "auto"`: the policy, unless replays of the operator's latest recorded week on
//! its road network (`network`) show a baseline serving riders better: `fleetrl eval`'s `auto`
//! ([`crate::eval::choose`]) on the demand the service recorded.
//!
//! The choice is made once per recorded day, on a blocking thread, the first time an interval
//! is decided after that day is over; until then, and without a network or a recorded day, the
//! policy serves. The latest week's recorded requests that have a destination and lie in the
//! area, pooled at their time of day, are the history, on the network's own grid of the
//! policy's cells, for a day of their mean size served by the fleet of the interval that
//! starts the choice. `picked` is eval's name for it (`nr` is the service's `none`).

use super::config;
use super::recorded::{Day, date_of};
use crate::demand::Scenario;
use crate::dispatch::DispatcherKind;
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
    /// Trips of a day: the pooled days' mean.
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
            // The policy, and the kinds that are not candidates (eval::AUTO_CANDIDATES).
            _ => config::Rebalancer::Rl,
        }
    }
}

#[derive(Debug, Default)]
struct State {
    /// Bumped by [`Auto::reset`]: a choice started before it is dropped when it ends.
    epoch: u64,
    /// The day the latest choice was started on.
    day: Option<i64>,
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

    /// Whether a choice on `day` is still to start.
    pub fn wants(&self, day: i64) -> bool {
        let s = self.state();
        !s.running && s.day.is_none_or(|d| d < day)
    }

    /// Forgets the choice (a new model): the policy serves until the next one.
    pub fn reset(&self) {
        let mut s = self.state();
        *s = State {
            epoch: s.epoch + 1,
            ..State::default()
        };
    }

    /// Starts choosing on `day` on a blocking thread (tokio's when in a runtime) unless a
    /// choice is running or `day` is chosen on already; `done` gets the result, and a failure
    /// (a panic included) keeps the choice before it.
    pub fn start(
        &self,
        day: i64,
        choose: impl FnOnce() -> Result<Chosen, String> + Send + 'static,
        done: impl FnOnce(&Result<Chosen, String>) + Send + 'static,
    ) {
        let epoch = {
            let mut s = self.state();
            if s.running || s.day.is_some_and(|d| d >= day) {
                return;
            }
            s.running = true;
            s.day = Some(day);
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
}

/// `eval::choose` on recorded `days` (newest first), pooled: their requests on the network's
/// grid at their time of day, for a day of their mean size served by the fleet of now.
///
/// # Errors
/// Days with no trip to replay, no fleet, a network without WGS84 coordinates, or the
/// simulation's error, as a message.
pub fn choose(days: &[Day], inputs: &Inputs) -> Result<Chosen, String> {
    let net = &inputs.network;
    let proj = net
        .projection()
        .ok_or("the road network has no WGS84 coordinates")?;
    let grid = crate::demand::import::grid_over(net, inputs.nx, inputs.ny);
    let vehicles = inputs.fleet;
    let sim = crate::sim::Config {
        vehicles,
        rebalance_interval_min: inputs.interval_min,
        seed: inputs.seed,
        ..crate::sim::Config::default()
    };
    let pooled: Vec<crate::demand::Trip> = days
        .iter()
        .flat_map(|d| d.trips(net, &grid, proj, sim.capacity).0)
        .collect();
    let date = days.first().map_or_else(String::new, |d| date_of(d.day));
    let trips = pooled.len() / days.len().max(1);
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
        dispatcher: DispatcherKind::default(),
    };
    // One core: the service goes on answering while it chooses.
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(AUTO_THREADS)
        .build()
        .map_err(|e| e.to_string())?;
    let choice = pool
        .install(|| {
            eval::choose(
                &history,
                trips,
                vehicles,
                DispatcherKind::default(),
                &spec,
                inputs.seed,
            )
        })
        .map_err(|e| crate::error_chain(&e))?;
    Ok(Chosen {
        day: date,
        days: days.len(),
        trips,
        vehicles,
        choice,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use eval::RebalancerKind as K;

    fn chosen(picked: K) -> Chosen {
        Chosen {
            day: "2026-01-01".into(),
            days: 1,
            trips: 1,
            vehicles: 1,
            choice: eval::Choice {
                picked,
                scores: Vec::new(),
                filled_scores: Vec::new(),
                replays: 2,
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
    }

    #[test]
    fn a_day_is_chosen_on_once_and_a_failure_keeps_the_choice_before() {
        let auto = Auto::default();
        assert!(auto.wants(3));
        // Outside a runtime the choice runs at once.
        auto.start(3, || Ok(chosen(K::Mcf)), |_| {});
        assert_eq!(auto.current(), config::Rebalancer::Mcf);
        assert!(!auto.wants(3) && !auto.wants(2) && auto.wants(4));
        auto.start(3, || Ok(chosen(K::Nr)), |_| {});
        assert_eq!(
            auto.current(),
            config::Rebalancer::Mcf,
            "day 3 is chosen on"
        );
        auto.start(4, || Err("no trips".into()), |_| {});
        let v = auto.view();
        assert_eq!((v.serving, v.error.as_deref()), ("mcf", Some("no trips")));
        // A choice that panics is a failure, and the next day is chosen on again.
        auto.start(5, || panic!("a bug"), |_| {});
        let v = auto.view();
        assert_eq!(v.error.as_deref(), Some("the choice panicked"));
        assert!(!v.running && auto.wants(6));
        // A new model forgets the choice: the policy serves, and day 5 is chosen on again.
        auto.reset();
        assert_eq!(auto.current(), config::Rebalancer::Rl);
        assert!(auto.wants(5));
    }
}
