//! KPIs of a run and their spread over seeds.
//!
//! *Wait* is the paper's: minutes a request waited for assignment (failed requests count the
//! minutes they waited), averaged over all requests. *Pick-up wait* is what the rider feels:
//! from request time to the vehicle's arrival, a failed request counting the minutes it waited
//! until it failed, averaged over all requests. Distances are vehicle-km by purpose; the empty
//! share is (to pick-up + rebalancing) / all.
//!
//! [`Objective`] picks which wait is the cost (the reward in training, eval's headline column,
//! `wait + lambda x empty km`).

use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

/// Which wait the product minimises.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Objective {
    /// The rider's wait: request to pick-up (failed requests: until they failed).
    #[default]
    Pickup,
    /// The paper's: minutes waiting for assignment.
    Assignment,
}

impl Objective {
    pub const ALL: [Objective; 2] = [Objective::Pickup, Objective::Assignment];

    pub fn name(self) -> &'static str {
        match self {
            Objective::Pickup => "pickup",
            Objective::Assignment => "assignment",
        }
    }

    /// What the wait is, for table headers and chart axes.
    pub fn describe(self) -> &'static str {
        match self {
            Objective::Pickup => "wait until pick-up",
            Objective::Assignment => "wait for assignment",
        }
    }
}

impl fmt::Display for Objective {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Objective {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Self::ALL
            .into_iter()
            .find(|o| o.name() == s)
            .ok_or_else(|| format!("unknown objective {s:?}; known: pickup, assignment"))
    }
}

/// Percentiles of a sample (nearest rank).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Distribution {
    pub mean: f64,
    pub p50: f64,
    pub p90: f64,
    pub p95: f64,
    pub max: f64,
}

impl Distribution {
    /// O(n log n). All zeros for an empty sample.
    pub fn of(values: &[f32]) -> Self {
        if values.is_empty() {
            return Self::default();
        }
        let mut v = values.to_vec();
        v.sort_by(f32::total_cmp);
        let rank = |q: f64| {
            let i = ((q * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1;
            v[i] as f64
        };
        Self {
            mean: v.iter().map(|&x| x as f64).sum::<f64>() / v.len() as f64,
            p50: rank(0.5),
            p90: rank(0.9),
            p95: rank(0.95),
            max: v[v.len() - 1] as f64,
        }
    }
}

/// Everything measured in one run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunReport {
    pub requests: usize,
    pub served: usize,
    pub failed: usize,
    pub failed_rate: f64,
    /// The paper's metric: mean minutes waiting for assignment, over all requests.
    pub mean_wait_min: f64,
    pub wait_min: Distribution,
    /// Request to pick-up (failed requests: until they failed), over all closed requests.
    pub pickup_wait_min: Distribution,
    /// The paper's objective: passenger-minutes waiting for assignment.
    pub wait_cost_passenger_min: f64,
    /// The rider's: passenger-minutes from request to pick-up (failed: until they failed).
    pub pickup_cost_passenger_min: f64,
    pub km_occupied: f64,
    pub km_to_pickup: f64,
    pub km_rebalancing: f64,
    pub empty_km_share: f64,
    pub rebalancing_issued: u64,
    pub rebalancing_served: u64,
    pub rebalancing_expired: u64,
    /// Rebalancing requests whose vehicle a customer took on the way
    /// ([`crate::sim::Config::divert_rebalancing`]).
    #[serde(default)]
    pub rebalancing_diverted: u64,
    pub trace_hash: u64,
    /// Per-request assignment waits, minutes (for CDFs).
    #[serde(skip)]
    pub waits_min: Vec<f32>,
    /// Per-request pick-up waits (failed: until they failed), minutes.
    #[serde(skip)]
    pub pickup_waits_min: Vec<f32>,
}

impl RunReport {
    /// Empty vehicle-km: to pick-ups and rebalancing.
    pub fn empty_km(&self) -> f64 {
        self.km_to_pickup + self.km_rebalancing
    }

    /// Passenger-minutes of the chosen wait.
    pub fn wait_cost(&self, objective: Objective) -> f64 {
        match objective {
            Objective::Pickup => self.pickup_cost_passenger_min,
            Objective::Assignment => self.wait_cost_passenger_min,
        }
    }

    /// Mean minutes of the chosen wait per request.
    pub fn mean_wait(&self, objective: Objective) -> f64 {
        match objective {
            Objective::Pickup => self.pickup_wait_min.mean,
            Objective::Assignment => self.mean_wait_min,
        }
    }

    /// The multi-objective cost: passenger-minutes of the chosen wait plus `lambda` per empty
    /// vehicle-km (`lambda` = 0: the wait alone).
    pub fn objective(&self, objective: Objective, lambda: f64) -> f64 {
        self.wait_cost(objective) + lambda * self.empty_km()
    }

    #[allow(clippy::too_many_arguments)]
    pub(crate) fn new(
        requests: usize,
        served: usize,
        failed: usize,
        waits_min: Vec<f32>,
        pickup_waits_min: Vec<f32>,
        [wait_cost, pickup_cost]: [f64; 2],
        [km_occupied, km_to_pickup, km_rebalancing]: [f64; 3],
        [issued, served_rebal, expired, diverted]: [u64; 4],
        trace_hash: u64,
    ) -> Self {
        let wait = Distribution::of(&waits_min);
        let total_km = km_occupied + km_to_pickup + km_rebalancing;
        // Requests not yet requested count as zero wait so partial reports stay comparable.
        let mean_wait_min =
            waits_min.iter().map(|&w| w as f64).sum::<f64>() / requests.max(1) as f64;
        Self {
            requests,
            served,
            failed,
            failed_rate: failed as f64 / requests.max(1) as f64,
            mean_wait_min,
            wait_min: wait,
            pickup_wait_min: Distribution::of(&pickup_waits_min),
            wait_cost_passenger_min: wait_cost,
            pickup_cost_passenger_min: pickup_cost,
            km_occupied,
            km_to_pickup,
            km_rebalancing,
            empty_km_share: if total_km > 0.0 {
                (km_to_pickup + km_rebalancing) / total_km
            } else {
                0.0
            },
            rebalancing_issued: issued,
            rebalancing_served: served_rebal,
            rebalancing_expired: expired,
            rebalancing_diverted: diverted,
            trace_hash,
            waits_min,
            pickup_waits_min,
        }
    }
}

/// Mean and sample standard deviation.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Spread {
    pub mean: f64,
    pub sd: f64,
    pub min: f64,
    pub max: f64,
}

impl Spread {
    pub fn of(xs: impl IntoIterator<Item = f64>) -> Self {
        let xs: Vec<f64> = xs.into_iter().collect();
        if xs.is_empty() {
            return Self::default();
        }
        let n = xs.len() as f64;
        let mean = xs.iter().sum::<f64>() / n;
        let var = if xs.len() > 1 {
            xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0)
        } else {
            0.0
        };
        Self {
            mean,
            sd: var.sqrt(),
            min: xs.iter().copied().fold(f64::INFINITY, f64::min),
            max: xs.iter().copied().fold(f64::NEG_INFINITY, f64::max),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn distribution_nearest_rank() {
        let d = Distribution::of(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 10.0]);
        assert_eq!((d.p50, d.p90, d.p95, d.max), (5.0, 9.0, 10.0, 10.0));
        assert!((d.mean - 5.5).abs() < 1e-12);
        assert_eq!(Distribution::of(&[]), Distribution::default());
    }

    #[test]
    fn spread_is_mean_and_sample_sd() {
        let s = Spread::of([2.0, 4.0, 4.0, 4.0, 5.0, 5.0, 7.0, 9.0]);
        assert!((s.mean - 5.0).abs() < 1e-12);
        assert!((s.sd - 2.138089935).abs() < 1e-6);
        assert_eq!((s.min, s.max), (2.0, 9.0));
    }
}
