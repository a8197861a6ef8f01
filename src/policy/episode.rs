//! One training episode: a day of a scenario stepped one rebalance interval at a time, the
//! policy's vectors in and out. The Gymnasium env (`training/`) is a thin wrapper of this.

use super::{action_len, decode, encode, forecast_or_recent, obs_len};
use crate::demand::source::ScenarioSource;
use crate::metrics::{Objective, RunReport};
use crate::rebalance::{Forecast, Observation, RebalanceAction};
use crate::sim::{self, Config, Simulator};

/// What every episode of an env shares.
#[derive(Clone, Debug)]
pub struct EpisodeSpec {
    /// Trips sampled for each day.
    pub trips: usize,
    /// Simulator settings; `seed` is replaced by each episode's.
    pub sim: Config,
    /// Which wait is the cost.
    pub objective: Objective,
    /// Weight of empty km in the cost (`wait + lambda x empty km`).
    pub lambda: f64,
    /// Share of the days whose observations carry no forecast (the policy then reads `R_t`
    /// in its place, as the service does before it has recorded a day); the others carry
    /// t-SAR's forecast from the source's training day. Which days is a function of the seed.
    pub no_forecast_share: f64,
    /// Run through the steps where any policy output decodes to no request (no forecast and
    /// no recent requests: the night of a city, the hours before a partial day): their costs
    /// go to the next step the policy takes. Training sets it, so its samples are decisions.
    pub skip_quiet: bool,
}

impl EpisodeSpec {
    /// Whether the day of `seed` goes without a forecast (`no_forecast_share` of the seeds).
    pub fn without_forecast(&self, seed: u64) -> bool {
        let u = (seed
            .wrapping_add(0x9E37_79B9_7F4A_7C15)
            .wrapping_mul(0xBF58_476D_1CE4_E5B9)
            >> 11) as f64
            / (1u64 << 53) as f64;
        u < self.no_forecast_share
    }
}

/// The outcome of one step.
#[derive(Clone, Debug, PartialEq)]
pub struct Step {
    /// The next observation; on the last step, the last one seen again.
    pub obs: Vec<f32>,
    /// `-(wait passenger-min + lambda x empty km) / fleet size` over the interval (on the last
    /// step, including the drain after the horizon), the wait being the spec's objective's.
    pub reward: f64,
    /// Passenger-minutes of the objective's wait in the interval.
    pub wait_cost: f64,
    pub empty_km: f64,
    /// Rebalancing requests this step's action created.
    pub issued: usize,
    pub done: bool,
}

pub struct Episode {
    sim: Simulator,
    forecast: Option<Forecast>,
    /// The day's last requests, the forecast where there is no recording.
    recent: crate::rebalance::RecentRequests,
    last: Observation,
    obs: Vec<f32>,
    objective: Objective,
    lambda: f64,
    done: bool,
    skip_quiet: bool,
    trips: usize,
}

impl Episode {
    /// Samples the day of `seed` and runs to its first rebalance step.
    ///
    /// # Errors
    /// A configuration the simulator refuses.
    pub fn start(
        source: &dyn ScenarioSource,
        spec: &EpisodeSpec,
        seed: u64,
    ) -> Result<Self, sim::Error> {
        let day = source.day(spec.trips, seed);
        let cfg = Config {
            seed,
            vehicles: source.fleet(seed).unwrap_or(spec.sim.vehicles),
            ..spec.sim.clone()
        };
        let dispatcher = source.dispatcher(seed).unwrap_or_default();
        let mut sim = Simulator::with_dispatcher(&day, cfg, dispatcher.build())?;
        let forecast = (!spec.without_forecast(seed)).then(|| {
            crate::rebalance::Forecast::from_day(
                &source.training_day(seed),
                &day,
                spec.sim.rebalance_interval_min,
            )
        });
        let first = sim
            .advance()?
            .expect("a day with a horizon has a first rebalance step");
        let mut recent = crate::rebalance::RecentRequests::default();
        let last = recent.fill_after(forecast.as_ref(), first);
        let obs = encode(&last);
        let mut episode = Self {
            sim,
            forecast,
            recent,
            last,
            obs,
            objective: spec.objective,
            lambda: spec.lambda,
            done: false,
            skip_quiet: spec.skip_quiet,
            trips: day.trips().len(),
        };
        if episode.skip_quiet {
            // The costs before the first decision are nobody's: no action could change them.
            episode.skip_quiet_steps(None)?;
        }
        Ok(episode)
    }

    /// Whether every policy output decodes to no request now.
    fn quiet(&self) -> bool {
        forecast_or_recent(&self.last).iter().all(|&x| x <= 0.0)
    }

    /// Steps through quiet steps ([`EpisodeSpec::skip_quiet`]), adding their costs to `into`.
    fn skip_quiet_steps(&mut self, mut into: Option<&mut Step>) -> Result<(), sim::Error> {
        while !self.done && self.quiet() {
            let s = self.step_with(RebalanceAction::None)?;
            if let Some(acc) = into.as_deref_mut() {
                acc.reward += s.reward;
                acc.wait_cost += s.wait_cost;
                acc.empty_km += s.empty_km;
                acc.obs = s.obs;
                acc.done = s.done;
            }
        }
        Ok(())
    }

    pub fn obs(&self) -> &[f32] {
        &self.obs
    }

    /// Whether this day's observations carry a forecast.
    pub fn has_forecast(&self) -> bool {
        self.forecast.is_some()
    }

    /// The raw observation behind [`obs`](Self::obs).
    pub fn observation(&self) -> &Observation {
        &self.last
    }

    /// Vehicles of this day's fleet.
    pub fn fleet(&self) -> usize {
        self.sim.config().vehicles
    }

    /// Trip requests of this day.
    pub fn trips(&self) -> usize {
        self.trips
    }

    pub fn is_done(&self) -> bool {
        self.done
    }

    pub fn obs_len(&self) -> usize {
        obs_len(self.sim.grid().cell_count())
    }

    pub fn action_len(&self) -> usize {
        action_len(self.sim.grid().cell_count())
    }

    /// Applies a policy output (decoded by [`decode`]) and runs to the next rebalance step.
    ///
    /// # Errors
    /// [`sim::Error::NoActionPending`] after the episode is done.
    ///
    /// # Panics
    /// When `action` is not [`action_len`](Self::action_len) long.
    pub fn step(&mut self, action: &[f32]) -> Result<Step, sim::Error> {
        let mut step = self.step_with(RebalanceAction::Cells(decode(action, &self.last)))?;
        if self.skip_quiet {
            self.skip_quiet_steps(Some(&mut step))?;
        }
        Ok(step)
    }

    /// Like [`step`](Self::step) with a rebalancing decision of any kind (baselines).
    ///
    /// # Errors
    /// As [`step`](Self::step).
    pub fn step_with(&mut self, action: RebalanceAction) -> Result<Step, sim::Error> {
        let issued = self.sim.apply(action)?;
        let (wait_cost, empty_km) = match self.sim.advance()? {
            Some(next) => {
                let costs = (next.interval_cost(self.objective), next.interval_empty_km);
                let next = self.recent.fill_after(self.forecast.as_ref(), next);
                self.obs = encode(&next);
                self.last = next;
                costs
            }
            None => {
                self.done = true;
                let r = self.sim.report();
                let empty_km = r.empty_km() - self.sim.empty_km_observed();
                (
                    self.sim.interval_wait_cost(self.objective),
                    empty_km.max(0.0),
                )
            }
        };
        let fleet = self.sim.config().vehicles.max(1) as f64;
        Ok(Step {
            obs: self.obs.clone(),
            reward: -(wait_cost + self.lambda * empty_km) / fleet,
            wait_cost,
            empty_km,
            issued,
            done: self.done,
        })
    }

    /// The day's KPIs (complete once [`is_done`](Self::is_done)).
    pub fn report(&self) -> RunReport {
        self.sim.report()
    }
}
