//! Rebalancers: every rebalance interval, observation `(V_t, R_t, t)` in, rebalancing requests out.
//!
//! - [`NoRebalance`] (NR): nothing.
//! - [`RandomRebalance`] (RR): `U{0..=N_rebal}` requests in uniformly random cells.
//! - [`SarStar`] (SAR*): the realized requests of the next interval at their exact origins. It
//!   reads the scenario's future, so it is built from the scenario explicitly.
//! - [`TSar`] (t-SAR): SAR*'s per-cell matrices recorded on one scenario (the training day),
//!   replayed on another, rescaled by the ratio of trip counts.
//! - [`PlusOne`] (+1): a rebalancing request where each recent request appeared, capped by the
//!   free vehicles.
//! - [`MinCostFlow`] (`mcf`, `mcf-oracle`): idle vehicles moved from surplus to deficit cells
//!   of a demand forecast at minimum travel time (a transportation LP).

pub mod mcf;

pub use mcf::MinCostFlow;

use crate::demand::{Scenario, Trip};
use crate::grid::{CellId, CountGrid, Grid};
use crate::metrics::Objective;
use crate::network::{NodeId, RoadNetwork};
use crate::rng::SimRng;
use rand::RngExt;
use serde::{Deserialize, Serialize};

/// What a rebalancer sees at a rebalance step.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Observation {
    /// Step, minutes from midnight.
    pub minute: u32,
    /// `t` normalised to 0..1 over the day.
    pub time_of_day: f32,
    /// `V_t`: free vehicles per cell now.
    pub free_vehicles: CountGrid,
    /// `R_t`: distinct requests waiting at some step of the previous interval, per origin cell.
    pub waiting_requests: CountGrid,
    pub fleet_size: u32,
    /// Passenger-minutes waiting for assignment accrued since the previous rebalance step.
    pub interval_wait_cost: f64,
    /// Passenger-minutes waiting for pick-up accrued since the previous rebalance step: the
    /// requests picked up or failed in it from the later of their request time and the
    /// interval's start, and those still open up to now. The intervals sum to the day's total.
    #[serde(default)]
    pub interval_pickup_cost: f64,
    /// Empty vehicle-km (to pick-ups, rebalancing) of legs ended since the previous rebalance
    /// step: the second term of the multi-objective cost `wait + lambda x empty km`.
    pub interval_empty_km: f64,
    /// Expected requests per cell in the interval that starts now, from days other than this
    /// one (a [`Forecast`]; the service's recorded days); `None`: no forecast (layout v3 then
    /// reads `R_t` in its place). The simulator never fills it: it would be the future.
    #[serde(default)]
    pub forecast: Option<Vec<f32>>,
    /// Minutes a vehicle takes to drive one cell ([`cell_minutes`]) at this hour's speeds: how
    /// far apart the cells are in time, which the counts per cell do not say (layout v5 reads
    /// it). 0 where unknown.
    #[serde(default)]
    pub cell_minutes: f32,
    /// The dispatcher offers riders the vehicles on their way to a rebalancing request, as
    /// HIVE's and SUMO's do ([`crate::sim::Config::divert_rebalancing`]): a move then keeps the
    /// vehicle in service, and the policy's decoder may ask for more requests than there are
    /// free vehicles ([`crate::policy::request_ceiling`]).
    #[serde(default)]
    pub diverting: bool,
    /// The share of the interval's expected requests that leave cells their drop-offs do not
    /// refill, beyond the forecast's noise ([`one_way_share`]), from the same recorded days as
    /// `forecast`; `None` without a forecast that knows where its trips end. Above
    /// [`crate::policy::ONE_WAY_GATE`] the policy's decoder may ask for the expected requests
    /// where they are more than the free vehicles ([`crate::policy::standing_requests`]).
    #[serde(default)]
    pub one_way: Option<f32>,
}

/// Minutes to drive a cell's side ([`Grid::cell_side_m`]) at `speed_mps`; 0 at no speed.
pub fn cell_minutes(grid: &Grid, speed_mps: f64) -> f32 {
    side_minutes(grid.cell_side_m(), speed_mps)
}

/// Minutes to drive `side_m` metres at `speed_mps`; 0 at no speed.
pub fn side_minutes(side_m: f64, speed_mps: f64) -> f32 {
    if speed_mps > 0.0 {
        (side_m / speed_mps / 60.0) as f32
    } else {
        0.0
    }
}

/// [`cell_minutes`] for each hour of the day on `network`'s hourly speeds.
pub fn cell_minutes_by_hour(grid: &Grid, network: &RoadNetwork) -> [f32; 24] {
    network
        .hourly_mean_speeds_mps()
        .map(|speed| cell_minutes(grid, speed))
}

impl Observation {
    /// The interval's wait cost under `objective` (the RL cost).
    pub fn interval_cost(&self, objective: Objective) -> f64 {
        match objective {
            Objective::Pickup => self.interval_pickup_cost,
            Objective::Assignment => self.interval_wait_cost,
        }
    }
}

/// A rebalancing decision.
#[derive(Clone, Debug, PartialEq)]
pub enum RebalanceAction {
    None,
    /// `R^rebal_t`: per-cell counts, disaggregated by `G^-1` and snapped to network nodes.
    Cells(CountGrid),
    /// Exact request locations (SAR*'s perfect forecast).
    Nodes(Vec<NodeId>),
}

pub trait Rebalancer: Send {
    fn name(&self) -> &str;

    /// The rebalancing requests for this step. `rng` is the run's RNG: use it for any random
    /// choice so runs stay reproducible.
    fn decide(&mut self, obs: &Observation, rng: &mut SimRng) -> RebalanceAction;

    /// Why some of its decisions this run were not its own (a learned policy whose inference
    /// failed and asked for nothing instead), or `None`: a run with one is not the
    /// rebalancer's, and evaluation refuses it.
    fn failure(&self) -> Option<String> {
        None
    }
}

/// NR: the dispatcher alone.
#[derive(Clone, Copy, Debug, Default)]
pub struct NoRebalance;

impl Rebalancer for NoRebalance {
    fn name(&self) -> &str {
        "nr"
    }

    fn decide(&mut self, _: &Observation, _: &mut SimRng) -> RebalanceAction {
        RebalanceAction::None
    }
}

/// RR: a uniform number of requests in `0..=N_rebal`, each in a uniformly random cell.
#[derive(Clone, Copy, Debug)]
pub struct RandomRebalance {
    /// `N_rebal`; `None` means the fleet size.
    pub max_requests: Option<u32>,
}

impl Rebalancer for RandomRebalance {
    fn name(&self) -> &str {
        "rr"
    }

    fn decide(&mut self, obs: &Observation, rng: &mut SimRng) -> RebalanceAction {
        let n_max = self.max_requests.unwrap_or(obs.fleet_size);
        let n = rng.random_range(0..=n_max);
        let mut counts = CountGrid::zeros(obs.free_vehicles.nx(), obs.free_vehicles.ny());
        let cells = counts.as_slice().len() as u32;
        for _ in 0..n {
            counts.add(CellId(rng.random_range(0..cells)), 1);
        }
        RebalanceAction::Cells(counts)
    }
}

/// +1 (Ruch et al., AMoDeus), at the rebalance interval: one rebalancing request in the cell of
/// every request seen waiting in the previous interval (`R_t`), scaled down (largest remainder)
/// when that asks for more vehicles than are free.
#[derive(Clone, Copy, Debug, Default)]
pub struct PlusOne;

impl Rebalancer for PlusOne {
    fn name(&self) -> &str {
        "plus-one"
    }

    fn decide(&mut self, obs: &Observation, _: &mut SimRng) -> RebalanceAction {
        let want = obs.waiting_requests.total();
        let free = obs.free_vehicles.total();
        if want == 0 || free == 0 {
            return RebalanceAction::None;
        }
        if want <= free {
            RebalanceAction::Cells(obs.waiting_requests.clone())
        } else {
            RebalanceAction::Cells(obs.waiting_requests.scaled(free as f64 / want as f64))
        }
    }
}

/// SAR*: one rebalancing request at the origin of every trip requested in the next interval.
#[derive(Clone, Debug)]
pub struct SarStar {
    trips: Vec<Trip>,
    interval_s: f64,
}

impl SarStar {
    /// Gives SAR* the scenario's future: its whole trip table.
    pub fn new(scenario: &Scenario, rebalance_interval_min: u32) -> Self {
        Self {
            trips: scenario.trips().to_vec(),
            interval_s: rebalance_interval_min as f64 * 60.0,
        }
    }

    fn next_interval(&self, minute: u32) -> &[Trip] {
        let from = minute as f64 * 60.0;
        let lo = self.trips.partition_point(|t| t.time_s < from);
        let hi = self
            .trips
            .partition_point(|t| t.time_s < from + self.interval_s);
        &self.trips[lo..hi]
    }
}

impl Rebalancer for SarStar {
    fn name(&self) -> &str {
        "sar-star"
    }

    fn decide(&mut self, obs: &Observation, _: &mut SimRng) -> RebalanceAction {
        RebalanceAction::Nodes(
            self.next_interval(obs.minute)
                .iter()
                .map(|t| t.origin)
                .collect(),
        )
    }
}

/// A forecast of every interval's requests per cell: SAR*'s matrices recorded on another day
/// (the training day), scaled by `target trips / training trips`. t-SAR asks for it; the
/// learned policy (layout v3) sees it.
#[derive(Clone, Debug)]
pub struct Forecast {
    /// One matrix per rebalance step of the day, in order.
    matrices: Vec<CountGrid>,
    /// The same trips' destinations, per step of their request time: where the vehicles that
    /// serve each interval's requests free up ([`Forecast::one_way_of`]).
    destinations: Vec<CountGrid>,
    interval_min: u32,
    scale: f64,
}

impl Forecast {
    /// Records SAR*'s per-cell matrix of every interval of `training` (what SAR* would ask for
    /// there: the origins of the next interval's trips, aggregated by `G`).
    pub fn record(training: &Scenario, rebalance_interval_min: u32) -> Self {
        let matrices = sar_star_matrices(
            &training.grid,
            &training.network,
            training.trips(),
            rebalance_interval_min,
        );
        let destinations = destination_matrices(
            &training.grid,
            &training.network,
            training.trips(),
            rebalance_interval_min,
        );
        Self {
            matrices,
            destinations,
            interval_min: rebalance_interval_min.max(1),
            scale: 1.0,
        }
    }

    /// t-SAR's forecast for `day`: SAR*'s matrices recorded on `training`, rescaled to
    /// `day`'s trip count (what t-SAR asks for, and the `F_t` the learned policy sees).
    pub fn from_day(training: &Scenario, day: &Scenario, rebalance_interval_min: u32) -> Self {
        Self::record(training, rebalance_interval_min)
            .rescaled_for(training.trips().len(), day.trips().len())
    }

    /// The same recording, rescaled for a scenario with `target_trips` trips.
    pub fn rescaled_for(mut self, training_trips: usize, target_trips: usize) -> Self {
        self.scale = target_trips as f64 / training_trips.max(1) as f64;
        self
    }

    pub fn matrices(&self) -> &[CountGrid] {
        &self.matrices
    }

    /// The recorded matrix of the interval that starts at `minute`, unscaled.
    fn matrix_at(&self, minute: u32) -> Option<&CountGrid> {
        self.matrices.get((minute / self.interval_min) as usize)
    }

    /// Expected requests per cell in the interval that starts at `minute`, pooled over the
    /// recorded intervals around it ([`pool_weight`]: a triangle over [`FORECAST_POOL_MIN`]
    /// either side, scaled), and the evidence behind it (the recorded requests it rests on, as
    /// many as one interval would need to be as certain: [`pooled_evidence`]); `None` past the
    /// recorded day.
    pub fn pooled_at(&self, minute: u32) -> Option<(Vec<f32>, f64)> {
        let (mean, evidence) = self.pooled(&self.matrices, minute)?;
        Some((self.scaled(&mean), evidence))
    }

    /// A pooled mean of the recording ([`Forecast::pooled`]) at the scored day's scale.
    fn scaled(&self, mean: &[f64]) -> Vec<f32> {
        mean.iter().map(|&p| (p * self.scale) as f32).collect()
    }

    /// The interval's one-way share ([`one_way_share`]) on `origins`, the recorded origins
    /// pooled into the interval at `minute` (unscaled), and the destinations pooled the same
    /// way; `None` past the recorded day or without destinations.
    fn one_way_of(&self, origins: &[f64], minute: u32) -> Option<f64> {
        let (destinations, _) = self.pooled(&self.destinations, minute)?;
        let weights: Vec<f64> = self.pool_window(minute)?.map(|(_, w)| w).collect();
        Some(one_way_share(
            origins,
            &destinations,
            pooled_variance(&weights, 1.0),
        ))
    }

    /// The recorded intervals pooled into the one at `minute`: each its index and weight.
    fn pool_window(&self, minute: u32) -> Option<impl Iterator<Item = (usize, f64)>> {
        let t = (minute / self.interval_min) as usize;
        self.matrices.get(t)?;
        let reach = (FORECAST_POOL_MIN / self.interval_min) as usize;
        let first = t.saturating_sub(reach);
        let last = (t + reach).min(self.matrices.len() - 1);
        let interval_min = self.interval_min;
        Some((first..=last).map(move |i| (i, pool_weight(i.abs_diff(t) as u32 * interval_min))))
    }

    /// `grids` (one per interval) pooled into the interval at `minute`, unscaled, and the
    /// evidence of the pool ([`pooled_mean`]).
    fn pooled(&self, grids: &[CountGrid], minute: u32) -> Option<(Vec<f64>, f64)> {
        let window = self.pool_window(minute)?;
        let cells = grids.first()?.as_slice().len();
        Some(pooled_mean(
            window.filter_map(|(i, w)| Some((w, grids.get(i)?.as_slice()))),
            cells,
        ))
    }

    /// `obs` with this forecast's entry for its minute ([`Forecast::pooled_at`]), unless it
    /// has one already, shrunk toward `R_t` by the recorded requests behind it and the free
    /// vehicles that can meet it ([`shrink_forecast`]), and its one-way share
    /// (`Observation::one_way`).
    pub fn fill(&self, mut obs: Observation) -> Observation {
        if obs.forecast.is_none()
            && let Some((origins, evidence)) = self.pooled(&self.matrices, obs.minute)
        {
            let mut f = self.scaled(&origins);
            shrink_forecast(
                &mut f,
                obs.waiting_requests.as_slice(),
                evidence,
                obs.free_vehicles.total(),
            );
            obs.forecast = Some(f);
            obs.one_way = self.one_way_of(&origins, obs.minute).map(|x| x as f32);
        }
        obs
    }
}

/// The policy's forecast where there is no recording (or past its end): the last decisions'
/// requests per cell (`R_t` of each), pooled as a recorded forecast is ([`pool_weight`], up to
/// [`FORECAST_POOL_MIN`] back, `R_t` itself at weight 1), scaled to `R_t`'s total, and shrunk
/// toward `R_t` the same way ([`shrink_forecast`]). A persistence forecast from the day so far:
/// on thin demand one interval's requests are mostly noise in their cells, as a thin
/// recording's are, so the pool gives where requests come from; but a pool that reaches back
/// lags demand that rises or falls (by about 30 min at this triangle), so `R_t` gives how many.
/// Scaled so, the policy without a recording waited 0.9946 ± 0.0013 and 0.9897 ± 0.0018 of the
/// unscaled pool's wait on 800 days of each randomized family (seeds 1,800-2,599, every 30
/// min; `models/README.md`, "Without a recording"). A recorded forecast pools both ways and
/// does not lag: scaled to its own interval's total, it was level (0.9982 ± 0.0016 and 1.0005
/// ± 0.0017), so it keeps the pool's total.
#[derive(Clone, Debug, Default)]
pub struct RecentRequests {
    /// `(minute, R_t)` of the decisions within the pool, oldest first.
    seen: Vec<(i64, Vec<u32>)>,
}

impl RecentRequests {
    /// What [`fill`](Self::fill) would return, recording nothing (an on-demand advice, whose
    /// `R_t` is one snapshot's requests, not an interval's).
    pub fn peek(&self, obs: Observation, minute: i64) -> Observation {
        self.clone().fill(obs, minute)
    }

    /// Records `obs`'s `R_t` at `minute` (on a clock that runs forward: a minute already
    /// recorded is replaced, and one before the latest starts the record over) and returns
    /// `obs` with the pooled forecast, unless it carries a forecast already.
    pub fn fill(&mut self, mut obs: Observation, minute: i64) -> Observation {
        let recent = obs.waiting_requests.as_slice();
        if self.seen.last().is_some_and(|&(m, _)| m > minute) {
            self.seen.clear();
        }
        if self.seen.last().is_some_and(|&(m, _)| m == minute) {
            self.seen.pop();
        }
        self.seen.push((minute, recent.to_vec()));
        let age = |m: i64| u32::try_from(minute - m).unwrap_or(u32::MAX);
        self.seen
            .retain(|&(m, ref r)| pool_weight(age(m)) > 0.0 && r.len() == recent.len());
        if obs.forecast.is_some() {
            return obs;
        }
        let (mean, evidence) = pooled_mean(
            self.seen
                .iter()
                .map(|(m, r)| (pool_weight(age(*m)), r.as_slice())),
            recent.len(),
        );
        // R_t is in the pool at weight 1, so an empty pool has an empty R_t.
        let pooled: f64 = mean.iter().sum();
        let level: f64 = recent.iter().map(|&n| f64::from(n)).sum();
        let scale = if pooled > 0.0 { level / pooled } else { 0.0 };
        let mut f: Vec<f32> = mean.iter().map(|&p| (p * scale) as f32).collect();
        shrink_forecast(&mut f, recent, evidence, obs.free_vehicles.total());
        obs.forecast = Some(f);
        obs
    }

    /// `obs` with `recorded`'s forecast of its minute ([`Forecast::fill`]) or, where there is
    /// no recording or it has none for the minute, the day's last requests
    /// ([`fill`](Self::fill)), whose record keeps every decision's `R_t` either way: what the
    /// policy reads in eval and training.
    pub fn fill_after(&mut self, recorded: Option<&Forecast>, obs: Observation) -> Observation {
        let minute = i64::from(obs.minute);
        let obs = match recorded {
            Some(f) => f.fill(obs),
            None => obs,
        };
        self.fill(obs, minute)
    }
}

/// The weighted mean per cell of `grids` (each its weight and its requests per cell, `cells`
/// of them) and the evidence behind it ([`pooled_evidence`]). At least one weight is above 0.
fn pooled_mean<'a>(grids: impl Iterator<Item = (f64, &'a [u32])>, cells: usize) -> (Vec<f64>, f64) {
    let mut sum = vec![0.0f64; cells];
    let mut windows = Vec::new();
    for (w, grid) in grids {
        for (s, &n) in sum.iter_mut().zip(grid) {
            *s += w * n as f64;
        }
        windows.push((w, grid.iter().map(|&n| n as f64).sum()));
    }
    let weights: f64 = windows.iter().map(|&(w, _)| w).sum();
    let mean = sum.into_iter().map(|s| s / weights).collect();
    (mean, pooled_evidence(&windows))
}

/// Minutes either side of an interval over which the policy's forecast pools the recorded
/// intervals around it ([`pool_weight`]). A forecast recorded from a few trips an interval is
/// mostly noise in its cells; the neighbouring intervals' requests come from nearly the same
/// places. Of 60, 90, 120, 150 and 210 minutes, with the shipped policy every 30 min on 400
/// days of each randomized family (seeds 1,000-1,399; no transfer row, no test seed), 120
/// waited least: 0.980 and 0.981 of the unpooled forecast's wait (`models/README.md`,
/// "The forecast pooled over 2 hours").
pub const FORECAST_POOL_MIN: u32 = 120;

/// Weight of a recorded interval `offset_min` minutes from the forecast one: `1 -
/// offset / FORECAST_POOL_MIN`, 0 from [`FORECAST_POOL_MIN`] on (1, 0.75, 0.5, 0.25 at 30
/// min intervals; 1 and 0.5 at 60).
pub fn pool_weight(offset_min: u32) -> f64 {
    (1.0 - offset_min as f64 / FORECAST_POOL_MIN as f64).max(0.0)
}

/// The evidence of a pooled forecast from its windows' `(weight, recorded requests)`: the
/// requests of one window as certain as the weighted mean, `sum(w m) x sum(w) / sum(w^2)`
/// (a weighted mean of counts has the variance of one count of that many). One window of
/// weight 1 is its own requests.
pub fn pooled_evidence(windows: &[(f64, f64)]) -> f64 {
    let (w, w2, wm) = windows
        .iter()
        .fold((0.0, 0.0, 0.0), |(w, w2, wm), &(x, m)| {
            (w + x, w2 + x * x, wm + x * m)
        });
    if w2 > 0.0 { wm * w / w2 } else { 0.0 }
}

/// The variance of a pooled mean of counts per unit of it: a mean over `days` days of the
/// windows weighted `weights`, each window's count Poisson, has `sum(w^2) / (sum(w)^2 x days)`
/// times its mean as its variance (1 for one window of one day).
pub fn pooled_variance(weights: &[f64], days: f64) -> f64 {
    let (w, w2) = weights
        .iter()
        .fold((0.0, 0.0), |(w, w2), &x| (w + x, w2 + x * x));
    if w > 0.0 && days > 0.0 {
        w2 / (w * w * days)
    } else {
        1.0
    }
}

/// Standard deviations of its noise by which a cell's expected departures must exceed its
/// expected drop-offs to count in [`one_way_share`]. Of 0, 1 and 2 (each with the gates of
/// [`crate::policy::ONE_WAY_GATE`]), 1 waited least on the validation days every 60 min
/// (`models/README.md`, "The dense one-way city").
pub const ONE_WAY_NOISE_Z: f64 = 1.0;

/// The share of an interval's expected requests that leave cells their drop-offs do not
/// refill: per cell, the expected departures (`origins`, requests by origin cell) above the
/// drop-offs of the same requests (`destinations`, by destination cell) by more than
/// [`ONE_WAY_NOISE_Z`] standard deviations of their difference, summed, over all the
/// departures. `variance` is each estimate's variance per unit of it ([`pooled_variance`]),
/// so that a few recorded trips, whose cells differ by chance, count for little. 0 where
/// demand comes back to where it leaves, toward 1 where every trip drains its cell (a hotspot
/// whose riders all leave it); 0 with no departures.
pub fn one_way_share(origins: &[f64], destinations: &[f64], variance: f64) -> f64 {
    let total: f64 = origins.iter().map(|&o| o.max(0.0)).sum();
    if total <= 0.0 {
        return 0.0;
    }
    let beyond: f64 = origins
        .iter()
        .zip(destinations)
        .map(|(&o, &d)| {
            let (o, d) = (o.max(0.0), d.max(0.0));
            (o - d - ONE_WAY_NOISE_Z * ((o + d) * variance).sqrt()).max(0.0)
        })
        .sum();
    beyond / total
}

/// Pseudo-requests per cell that `R_t` (the last interval's requests, a persistence
/// forecast) counts for in [`shrink_forecast`]: a Laplace prior, one per cell.
pub const FORECAST_PRIOR_PER_CELL: f64 = 1.0;

/// Shrinks a forecast of the next interval's requests per cell toward `recent` (`R_t`):
/// `w F + (1 - w) R_t` with `w = m / (m + cells x` [`FORECAST_PRIOR_PER_CELL`]`) x min(1,
/// free / sum F)`.
///
/// - **The evidence behind it**: `m` is the requests actually recorded in the window it was
///   made from (before any rescaling; summed over the days it averages). A forecast rescaled
///   from a few recorded trips is mostly noise in its cells (t-SAR's 1,500-trip recording
///   holds ~8 trips for a night half-hour of the Manhattan day, each counting for 13); one
///   that rests on weeks of an operator's demand is kept almost as it is.
/// - **The supply that can meet it**: `free` is the free vehicles now. Where they are fewer
///   than the requests expected, the forecast counts for the share of them they can cover:
///   riders are already waiting (the backlog `R_t` shows), and the few free vehicles are
///   better spent near them than on where another day's demand would appear. With as many
///   free vehicles as expected requests, or more, it counts in full.
///
/// The learned policy sees the shrunk forecast everywhere (training, `fleetrl eval`, the
/// service); t-SAR replays its recording unshrunk, as the paper's baseline does.
pub fn shrink_forecast(forecast: &mut [f32], recent: &[u32], evidence: f64, free: u64) {
    if forecast.len() != recent.len() || forecast.is_empty() {
        return;
    }
    let prior = FORECAST_PRIOR_PER_CELL * forecast.len() as f64;
    let trust = if evidence > 0.0 {
        evidence / (evidence + prior)
    } else {
        0.0
    };
    let expected: f64 = forecast.iter().map(|&f| f64::from(f).max(0.0)).sum();
    let cover = if expected > 0.0 {
        (free as f64 / expected).min(1.0)
    } else {
        1.0
    };
    let w = trust * cover;
    for (f, &r) in forecast.iter_mut().zip(recent) {
        *f = (w * f64::from(*f) + (1.0 - w) * f64::from(r)) as f32;
    }
}

/// t-SAR: SAR*'s matrices from a training scenario (a [`Forecast`]), replayed.
#[derive(Clone, Debug)]
pub struct TSar {
    forecast: Forecast,
}

impl TSar {
    /// Records SAR*'s per-cell matrix of every interval of `training` ([`Forecast::record`]).
    pub fn record(training: &Scenario, rebalance_interval_min: u32) -> Self {
        Self {
            forecast: Forecast::record(training, rebalance_interval_min),
        }
    }

    /// The same recording, rescaled for a scenario with `target_trips` trips.
    pub fn rescaled_for(mut self, training_trips: usize, target_trips: usize) -> Self {
        self.forecast = self.forecast.rescaled_for(training_trips, target_trips);
        self
    }

    pub fn matrices(&self) -> &[CountGrid] {
        self.forecast.matrices()
    }
}

impl Rebalancer for TSar {
    fn name(&self) -> &str {
        "t-sar"
    }

    fn decide(&mut self, obs: &Observation, _: &mut SimRng) -> RebalanceAction {
        match self.forecast.matrix_at(obs.minute) {
            Some(m) => RebalanceAction::Cells(m.scaled(self.forecast.scale)),
            None => RebalanceAction::None,
        }
    }
}

/// `G` of the origins of the trips in each rebalance interval of the day.
pub fn sar_star_matrices(
    grid: &Grid,
    network: &RoadNetwork,
    trips: &[Trip],
    rebalance_interval_min: u32,
) -> Vec<CountGrid> {
    interval_matrices(grid, network, trips, rebalance_interval_min, |t| t.origin)
}

/// Per interval of the day, the destinations of the trips requested in it per cell: where the
/// vehicles serving [`sar_star_matrices`]' requests free up.
pub fn destination_matrices(
    grid: &Grid,
    network: &RoadNetwork,
    trips: &[Trip],
    rebalance_interval_min: u32,
) -> Vec<CountGrid> {
    interval_matrices(grid, network, trips, rebalance_interval_min, |t| {
        t.destination
    })
}

/// `G` of one end (`end`) of the trips, per rebalance interval of their request time.
fn interval_matrices(
    grid: &Grid,
    network: &RoadNetwork,
    trips: &[Trip],
    rebalance_interval_min: u32,
    end: impl Fn(&Trip) -> NodeId,
) -> Vec<CountGrid> {
    let steps = (1440 / rebalance_interval_min.max(1)) as usize;
    let mut out = vec![grid.zeros(); steps];
    let interval_s = rebalance_interval_min.max(1) as f64 * 60.0;
    for t in trips {
        let k = (t.time_s / interval_s) as usize;
        if k < steps {
            out[k].add(grid.cell_of_clamped(network.point(end(t))), 1);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    /// A forecast of `intervals` (one `[a, b]` grid each) every `interval_min` minutes.
    fn recorded(intervals: &[[u32; 2]], interval_min: u32, scale: f64) -> Forecast {
        Forecast {
            matrices: intervals
                .iter()
                .map(|c| CountGrid::from_vec(2, 1, c.to_vec()).unwrap())
                .collect(),
            destinations: Vec::new(),
            interval_min,
            scale,
        }
    }

    #[test]
    fn the_forecast_pools_the_intervals_around_it_by_a_triangle() {
        let f = recorded(&[[8, 0], [0, 4], [4, 4], [0, 0], [0, 8], [40, 40]], 30, 1.0);
        // Interval 2 (minute 60): intervals 0..=5 at 0.5, 0.75, 1, 0.75, 0.5, 0.25.
        let (per_cell, evidence) = f.pooled_at(75).unwrap();
        let w = [0.5, 0.75, 1.0, 0.75, 0.5, 0.25];
        let sum: f64 = w.iter().sum();
        let a = (0.5 * 8.0 + 4.0 + 0.25 * 40.0) / sum;
        let b = (0.75 * 4.0 + 4.0 + 0.5 * 8.0 + 0.25 * 40.0) / sum;
        assert!((per_cell[0] as f64 - a).abs() < 1e-5, "{per_cell:?}");
        assert!((per_cell[1] as f64 - b).abs() < 1e-5, "{per_cell:?}");
        let wm = 0.5 * 8.0 + 0.75 * 4.0 + 8.0 + 0.5 * 8.0 + 0.25 * 80.0;
        let w2: f64 = w.iter().map(|x| x * x).sum();
        assert!((evidence - wm * sum / w2).abs() < 1e-9, "{evidence}");
        // At the day's first interval only it and those after it count; the scale applies.
        let (first, _) = recorded(&[[8, 0], [0, 4], [4, 4], [0, 0], [0, 8]], 30, 2.0)
            .pooled_at(0)
            .unwrap();
        let sum = 1.0 + 0.75 + 0.5 + 0.25;
        assert!((first[0] as f64 - 2.0 * (8.0 + 0.5 * 4.0) / sum).abs() < 1e-5);
        assert!((first[1] as f64 - 2.0 * (0.75 * 4.0 + 0.5 * 4.0) / sum).abs() < 1e-5);
        // Every 60 min the neighbours weigh a half; past the day there is none.
        let hourly = recorded(&[[8, 0], [0, 4], [4, 4]], 60, 1.0);
        let (mid, _) = hourly.pooled_at(60).unwrap();
        assert!(
            (mid[0] - 3.0).abs() < 1e-6 && (mid[1] - 3.0).abs() < 1e-6,
            "{mid:?}"
        );
        assert!(hourly.pooled_at(180).is_none());
    }

    #[test]
    fn a_pooled_forecast_rests_on_as_many_requests_as_it_pools() {
        assert_eq!(pooled_evidence(&[(1.0, 12.0)]), 12.0);
        // Three equal windows of 10: a mean as certain as 30 requests in one.
        assert!((pooled_evidence(&[(1.0, 10.0), (1.0, 10.0), (1.0, 10.0)]) - 30.0).abs() < 1e-9);
        // A window of weight 0 adds nothing.
        assert_eq!(pooled_evidence(&[(1.0, 12.0), (0.0, 50.0)]), 12.0);
        assert_eq!(pooled_evidence(&[]), 0.0);
    }

    fn obs(waiting: Vec<u32>, free: Vec<u32>) -> Observation {
        Observation {
            minute: 60,
            time_of_day: 60.0 / 1440.0,
            free_vehicles: CountGrid::from_vec(2, 2, free).unwrap(),
            waiting_requests: CountGrid::from_vec(2, 2, waiting).unwrap(),
            fleet_size: 10,
            interval_wait_cost: 0.0,
            interval_pickup_cost: 0.0,
            interval_empty_km: 0.0,
            forecast: None,
            cell_minutes: 0.0,
            diverting: false,
            one_way: None,
        }
    }

    #[test]
    fn the_one_way_share_counts_departures_their_drop_offs_do_not_refill_beyond_their_noise() {
        // Demand that comes back to where it leaves: none.
        assert_eq!(one_way_share(&[10.0, 10.0], &[10.0, 10.0], 1.0), 0.0);
        // 100 trips from the first cell to the second, one window: (100 - sqrt(100)) / 100.
        let share = one_way_share(&[100.0, 0.0], &[0.0, 100.0], 1.0);
        assert!((share - 0.9).abs() < 1e-12, "{share}");
        // Four such trips are half noise, one is all noise; none, nothing.
        assert_eq!(one_way_share(&[4.0, 0.0], &[0.0, 4.0], 1.0), 0.5);
        assert_eq!(one_way_share(&[1.0, 0.0], &[0.0, 1.0], 1.0), 0.0);
        assert_eq!(one_way_share(&[0.0, 0.0], &[0.0, 0.0], 1.0), 0.0);
        // Half the trips leave a cell they do not come back to, half stay: 0.5 of them, less
        // the first cell's noise.
        let share = one_way_share(&[50.0, 50.0], &[0.0, 100.0], 1.0);
        assert!(
            (share - (50.0 - 50f64.sqrt()) / 100.0).abs() < 1e-12,
            "{share}"
        );
        // A pooled mean is less noisy than one window: weights 0.5, 1, 0.5 over two days.
        assert_eq!(pooled_variance(&[1.0], 1.0), 1.0);
        assert_eq!(pooled_variance(&[0.5, 1.0, 0.5], 2.0), 1.5 / 8.0);
    }

    #[test]
    fn a_forecast_that_knows_where_its_trips_end_gives_the_policy_its_one_way_share() {
        // Every hour 8 trips from the first cell to the second.
        let grid = |a, b| CountGrid::from_vec(2, 1, vec![a, b]).unwrap();
        let f = Forecast {
            matrices: vec![grid(8, 0); 24],
            destinations: vec![grid(0, 8); 24],
            interval_min: 60,
            scale: 2.0,
        };
        let obs = |minute| Observation {
            minute,
            free_vehicles: grid(3, 3),
            waiting_requests: grid(2, 2),
            ..obs(vec![0; 4], vec![0; 4])
        };
        // At 01:00 the pool is 00:00-02:00 at 0.5, 1, 0.5: a variance of 1.5 / 4 a trip, so
        // (8 - sqrt(8 x 0.375)) / 8 of the departures; the rescaling does not change it.
        let filled = f.fill(obs(60));
        let want = 1.0 - 3f64.sqrt() / 8.0;
        let got = filled.one_way.unwrap() as f64;
        assert!((got - want).abs() < 1e-6, "{got} {want}");
        assert!(filled.forecast.is_some());
        // Trips that come back: none; past the recorded day, or without destinations: unknown.
        let back = Forecast {
            destinations: vec![grid(8, 0); 24],
            ..f.clone()
        };
        assert_eq!(back.fill(obs(60)).one_way, Some(0.0));
        assert_eq!(f.fill(obs(1440)).one_way, None);
        let unknown = Forecast {
            destinations: Vec::new(),
            ..f
        };
        assert_eq!(unknown.fill(obs(60)).one_way, None);
    }

    #[test]
    fn without_a_recording_the_forecast_is_the_last_requests_pooled_at_r_t_level_and_shrunk() {
        let mut recent = RecentRequests::default();
        let free = vec![100, 0, 0, 0];
        // The first decision has only its own R_t: the forecast is R_t.
        let f = recent.fill(obs(vec![8, 0, 0, 0], free.clone()), 0).forecast;
        assert_eq!(f, Some(vec![8.0, 0.0, 0.0, 0.0]));
        // 30 min on: R_t at 1 and the last at 0.75, pooled, scaled to R_t's 4 requests, then
        // shrunk toward R_t by the pool's evidence (8 x 0.75 + 4 = 10 requests, 1.75 x 10 /
        // 1.5625 as one window).
        let f = recent
            .fill(obs(vec![0, 4, 0, 0], free.clone()), 30)
            .forecast
            .unwrap();
        let pooled = [4.0 * 6.0 / 10.0, 4.0 * 4.0 / 10.0, 0.0, 0.0];
        let evidence: f64 = 10.0 * 1.75 / 1.5625;
        let w = evidence / (evidence + 4.0);
        let want = [w * pooled[0], w * pooled[1] + (1.0 - w) * 4.0, 0.0, 0.0];
        for (got, want) in f.iter().zip(want) {
            assert!((*got as f64 - want).abs() < 1e-5, "{f:?} against {want}");
        }
        // The same minute again replaces its R_t rather than counting it twice.
        let again = recent
            .fill(obs(vec![0, 4, 0, 0], free.clone()), 30)
            .forecast;
        assert_eq!(again, Some(f.clone()));
        // 2 h after the first decision, it has left the pool: the 8 count no more.
        let late = recent
            .fill(obs(vec![0, 0, 0, 2], free.clone()), 120)
            .forecast
            .unwrap();
        assert_eq!(late[0], 0.0);
        assert!(late[1] > 0.0, "{late:?}");
        // However busy the pool was, an interval without requests forecasts none.
        let quiet = recent
            .fill(obs(vec![0, 0, 0, 0], free.clone()), 150)
            .forecast;
        assert_eq!(quiet, Some(vec![0.0; 4]));
        // A clock that goes back (a shadow day restarted) starts over.
        let restart = recent.fill(obs(vec![0, 0, 2, 0], free.clone()), 0).forecast;
        assert_eq!(restart, Some(vec![0.0, 0.0, 2.0, 0.0]));
        // A recorded forecast is kept as it is, and the decision's R_t is still recorded.
        let mut with = obs(vec![0, 0, 0, 6], free.clone());
        with.forecast = Some(vec![1.0; 4]);
        assert_eq!(recent.fill(with, 30).forecast, Some(vec![1.0; 4]));
        let next = recent
            .fill(obs(vec![1, 0, 0, 0], free), 60)
            .forecast
            .unwrap();
        assert!(next[2] > 0.0 && next[3] > 0.0, "{next:?}");
    }

    #[test]
    fn a_forecast_is_shrunk_toward_recent_demand_by_the_requests_behind_it() {
        // 4 cells: the prior counts 4 pseudo-requests. 4 recorded requests: half and half
        // (8 free vehicles cover the 8 expected requests).
        let mut f = vec![8.0, 0.0, 0.0, 0.0];
        shrink_forecast(&mut f, &[0, 2, 0, 2], 4.0, 8);
        assert_eq!(f, vec![4.0, 1.0, 0.0, 1.0]);
        // 396 recorded: 99 % the forecast.
        let mut f = vec![8.0, 0.0, 0.0, 0.0];
        shrink_forecast(&mut f, &[0, 2, 0, 2], 396.0, 100);
        assert!((f[0] - 7.92).abs() < 1e-5 && (f[1] - 0.02).abs() < 1e-5);
        // Nothing behind it: R_t. The wrong length: left alone.
        let mut f = vec![8.0, 0.0, 0.0, 0.0];
        shrink_forecast(&mut f, &[0, 2, 0, 2], 0.0, 8);
        assert_eq!(f, vec![0.0, 2.0, 0.0, 2.0]);
        let mut f = vec![8.0, 0.0];
        shrink_forecast(&mut f, &[0, 2, 0, 2], 4.0, 8);
        assert_eq!(f, vec![8.0, 0.0]);
    }

    #[test]
    fn a_forecast_counts_for_the_share_of_it_the_free_vehicles_cover() {
        // 8 expected requests, 4 recorded (trust 1/2). 2 free vehicles cover a quarter of
        // them: the forecast weighs 1/8, R_t 7/8.
        let mut f = vec![8.0, 0.0, 0.0, 0.0];
        shrink_forecast(&mut f, &[0, 2, 0, 2], 4.0, 2);
        assert_eq!(f, vec![1.0, 1.75, 0.0, 1.75]);
        // None free: R_t alone. More free than expected: the same as exactly as many.
        let mut f = vec![8.0, 0.0, 0.0, 0.0];
        shrink_forecast(&mut f, &[0, 2, 0, 2], 4.0, 0);
        assert_eq!(f, vec![0.0, 2.0, 0.0, 2.0]);
        let mut f = vec![8.0, 0.0, 0.0, 0.0];
        shrink_forecast(&mut f, &[0, 2, 0, 2], 4.0, 1_000);
        assert_eq!(f, vec![4.0, 1.0, 0.0, 1.0]);
        // An empty forecast: nothing to cover, R_t by its trust.
        let mut f = vec![0.0; 4];
        shrink_forecast(&mut f, &[0, 2, 0, 2], 4.0, 0);
        assert_eq!(f, vec![0.0, 1.0, 0.0, 1.0]);
    }

    #[test]
    fn plus_one_asks_for_a_vehicle_per_request_capped_by_the_free_ones() {
        let mut rng = SimRng::seed_from_u64(0);
        let a = PlusOne.decide(&obs(vec![3, 0, 1, 0], vec![2, 2, 2, 2]), &mut rng);
        assert_eq!(
            a,
            RebalanceAction::Cells(CountGrid::from_vec(2, 2, vec![3, 0, 1, 0]).unwrap())
        );
        // 8 wanted, 4 free: halved.
        let a = PlusOne.decide(&obs(vec![6, 0, 2, 0], vec![1, 1, 1, 1]), &mut rng);
        assert_eq!(
            a,
            RebalanceAction::Cells(CountGrid::from_vec(2, 2, vec![3, 0, 1, 0]).unwrap())
        );
        assert_eq!(
            PlusOne.decide(&obs(vec![1, 0, 0, 0], vec![0; 4]), &mut rng),
            RebalanceAction::None
        );
        assert_eq!(
            PlusOne.decide(&obs(vec![0; 4], vec![1; 4]), &mut rng),
            RebalanceAction::None
        );
    }
}
