//! The learned policy's interface: how an [`Observation`] becomes the network's input vector and
//! how its output vector becomes rebalancing requests. Training (through the Python bindings),
//! `fleetrl eval --rebalancers rl` and the service all call these two functions, so the policy
//! sees and acts the same everywhere. `training/README.md` gives the reasons for each choice.
//!
//! # Observation (layouts v3 and v4: `3 * cells + 1` floats; v5 and v6: `3 * cells + 3`)
//! Cells are row-major from the south-west corner (`iy * nx + ix`), as [`crate::grid::Grid`]
//! numbers them.
//! - `[0, cells)`: `V_t`, free vehicles per cell, as `V_c * cells / fleet`: 1.0 in every cell
//!   when the whole fleet is free and spread evenly.
//! - `[cells, 2 cells)`: `R_t`, requests per cell over the previous interval, as
//!   `R_c * cells / fleet`: requests per vehicle, so 1.5k trips on 100 vehicles and 150k on
//!   10k look alike.
//! - `[2 cells, 3 cells)`: `F_t`, the forecast of the next interval's requests per cell, scaled
//!   like `R_t`: what t-SAR would ask for (its recording of another day, rescaled) in eval and
//!   training, the recorded days' mean in the service, either shrunk toward `R_t` by the
//!   requests it rests on and the free vehicles that can cover it
//!   ([`crate::rebalance::shrink_forecast`]); where there is none, the day's last requests
//!   pooled at `R_t`'s total (a persistence forecast: [`crate::rebalance::RecentRequests`]).
//! - `[3 cells]`: time of day, `minute / 1440` in `[0, 1)`.
//! - `[3 cells + 1]` (layout v5): the minutes a vehicle takes to drive one cell at this hour's
//!   speeds (the observation's `cell_minutes`: a cell's side over the network's mean speed),
//!   over [`CELL_MINUTES_SCALE`].
//! - `[3 cells + 2]` (layout v5): the fleet per cell, `log2(1 + fleet / cells) / 8`
//!   ([`fleet_density`]): 0.29 for 100 vehicles on 25 cells, 0.67 for 1,000, 0.05 for 8.
//!
//! The grids count per vehicle, so 15 vehicles over 25 cells read like 1,000 do; what differs
//! is how far a move goes (from cell to cell, or within one) and how long it takes: the two
//! numbers v5 adds.
//!
//! The grids and v5's two numbers are clipped to [`OBS_CLIP`].
//!
//! # Action (layout v6): `cells + 2` floats, each clipped to `[-1, 1]`
//! - `[cells]`: how many rebalancing requests, relative to the expected demand: `round(F x
//!   COUNT_RANGE^a)` where `F` is `F_t`'s total, so `a = 0` asks for one vehicle per expected
//!   request, `-1/2` for half of that, `1` for four times it; never more than the free
//!   vehicles, or, where requests may stand through the interval (under a dispatcher that
//!   diverts rebalancing vehicles to riders, `Observation::diverting`, or where the
//!   forecast's trips run one way, `Observation::one_way`: [`standing_requests`]), the
//!   expected requests where they are more ([`request_ceiling`]). Below `a = -1/2` layout v4 goes down a straight line to no
//!   request at `a = -1` ([`count_factor`]: a short fleet can be held where it stands); v3
//!   goes on to a quarter.
//! - `[0, cells)`: cell preferences relative to the demand. The share of cell `c` is
//!   proportional to `prior_c * exp(ACTION_TEMPERATURE * a_c)`, where the prior is
//!   [`FORECAST_WEIGHT`] of `F_t`'s share and the rest `R_t`'s, mixed with [`PRIOR_UNIFORM`] of
//!   a uniform share (uniform when both are empty).
//! - `[cells + 1]`: the flow share, `φ = max(0, a)` ([`flow_share`]). The count's requests,
//!   apportioned over the cells by their shares, are what the dispatcher's nearest free
//!   vehicles serve: a cell's own vehicles take its requests (a move within the cell that
//!   spreads them over its streets) and the rest come from wherever is nearest. The same
//!   shares of the count, uncapped, are also a target of idle vehicles per cell, which the
//!   min-cost flow reaches from where the free vehicles are ([`flow_to_target`], MCF's LP):
//!   a cell at its target asks for nothing, and a short fleet moves only its surplus, to the
//!   nearest cells that lack. The requests are `(1 - φ)` of the first plus `φ` of the second,
//!   by largest remainder. A rebalancing vehicle is out of service until it arrives, so where
//!   the fleet is short every move within a cell costs a rider; where it is ample the spread
//!   pays. At `a <= 0` the decoder is v5's.
//!
//! # Layout v7: the prior weighs recent demand by its evidence
//! v6's observation and action; the prior's share of `R_t` is `(1 - FORECAST_WEIGHT) x n / (n +
//! PRIOR_EVIDENCE)` where `n` is the interval's recent requests, and the forecast has the rest
//! ([`evidence_prior_shares`]). A handful of requests says little about where the next ones
//! come from, so a sparse interval follows the forecast (recorded on other days), and a busy one
//! the recent demand as v3 to v6 do. Without a forecast the two are the same.
//!
//! At `a = 0` the policy is a blend of +1 (a request in the cell of every recent request) and
//! t-SAR (the forecast's requests): [`PriorRebalancer`], `rl-prior` in `fleetrl eval`; without
//! a forecast it is +1 up to the 1 % uniform share. Training learns how far to deviate in count
//! and in place (a residual policy: far fewer samples than learning the spatial pattern from
//! nothing). The counts are split over the cells by their shares with largest remainder
//! ([`CountGrid::apportion`]). Everything is relative to the fleet and to the demand, so one
//! policy file serves 100 vehicles or 10,000, a 15- or a 60-minute interval.
//!
//! # Older layouts
//! [`Layout::V6`] is v7 with the fixed share of `R_t` in the prior ([`forecast_prior_shares`]);
//! a v6 model is served in its own layout.
//! [`Layout::V5`] is v6 without the flow share (`cells + 1` actions); a v5 model is served in
//! its own layout.
//! [`Layout::V4`] is v5 without the cell minutes and the fleet per cell; a v4 model is served
//! in its own layout.
//! [`Layout::V3`] is v4 but for the count below `a = -1/2`; a v3 model is served in its own
//! layout. [`Layout::V2`] (`models/manhattan.onnx`) has no forecast: `2 * cells + 1` floats,
//! the count and prior from `R_t` alone. A v2 model is served in its own layout.
//! Layout v1 asks for a fraction `(a + 1) / 2` of the free vehicles; a v1
//! model is refused with a message naming the layouts this build reads.

pub mod episode;
pub mod onnx;
pub mod runtime;

pub use episode::{Episode, EpisodeSpec, Step};
pub use onnx::{LearnedRebalancer, OnnxPolicy};

use crate::grid::CountGrid;
use crate::rebalance::Observation;

/// The observation and action layouts a model can be built for. The model's metadata names
/// its layout (`fleetrl.layout`); eval and the service run either.
/// The layouts, in version order (each reads its predecessors' inputs and more).
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Layout {
    /// `V_t`, `R_t`, time; the prior follows `R_t` alone.
    V2,
    /// `V_t`, `R_t`, the forecast `F_t`, time; the prior follows `R_t` and `F_t`.
    V3,
    /// V3's observation; the count reaches zero ([`count_factor`]), so a policy can hold the
    /// fleet where it is when every vehicle is needed where it stands.
    V4,
    /// V4, the minutes to drive a cell and the fleet per cell (how far and how long a move
    /// goes).
    V5,
    /// V5 and one more action, the flow share: how much of the count goes as min-cost flow
    /// from the cells above their target to those below it ([`flow_share`]), so a short fleet
    /// moves only its surplus, as MCF does.
    V6,
    /// V6 with the prior's share of recent demand weighed by how many requests it rests on
    /// ([`evidence_prior_shares`]): a sparse interval follows the forecast.
    V7,
}

impl Layout {
    /// The layout new models are trained for.
    pub const CURRENT: Layout = Layout::V7;
    /// Every layout this build runs, oldest first.
    pub const ALL: [Layout; 6] = [
        Layout::V2,
        Layout::V3,
        Layout::V4,
        Layout::V5,
        Layout::V6,
        Layout::V7,
    ];

    /// The name in the model's metadata.
    pub const fn name(self) -> &'static str {
        match self {
            Layout::V2 => "fleetrl-grid-v2",
            Layout::V3 => "fleetrl-grid-v3",
            Layout::V4 => "fleetrl-grid-v4",
            Layout::V5 => "fleetrl-grid-v5",
            Layout::V6 => "fleetrl-grid-v6",
            Layout::V7 => "fleetrl-grid-v7",
        }
    }

    pub fn parse(s: &str) -> Option<Layout> {
        Self::ALL.into_iter().find(|l| l.name() == s)
    }

    /// Whether this layout is `v` or a later one (`>=` in a `const fn`).
    const fn at_least(self, v: Layout) -> bool {
        self as u8 >= v as u8
    }

    /// Grids in the observation (two in v2, three from v3 on).
    pub const fn grids(self) -> usize {
        if self.at_least(Layout::V3) { 3 } else { 2 }
    }

    /// Numbers after the grids: the time of day, and from v5 on the cell minutes and the fleet
    /// per cell.
    pub const fn scalars(self) -> usize {
        if self.at_least(Layout::V5) { 3 } else { 1 }
    }

    /// Whether the observation carries the forecast `F_t` (v3 on).
    pub const fn has_forecast(self) -> bool {
        self.at_least(Layout::V3)
    }

    /// Length of the observation vector of a grid of `cells` cells.
    pub const fn obs_len(self, cells: usize) -> usize {
        self.grids() * cells + self.scalars()
    }

    /// Length of the action vector of a grid of `cells` cells: a preference per cell and
    /// [`Self::heads`] more.
    pub const fn action_len(self, cells: usize) -> usize {
        cells + self.heads()
    }

    /// Actions after the preferences: the count, and from v6 on the flow share.
    pub const fn heads(self) -> usize {
        if self.at_least(Layout::V6) { 2 } else { 1 }
    }

    /// The observation vector (see the module docs).
    pub fn encode(self, obs: &Observation) -> Vec<f32> {
        let cells = obs.free_vehicles.as_slice().len();
        let scale = cells as f32 / obs.fleet_size.max(1) as f32;
        let clip = |n: f32| (n * scale).clamp(0.0, OBS_CLIP);
        let mut out = Vec::with_capacity(self.obs_len(cells));
        for grid in [&obs.free_vehicles, &obs.waiting_requests] {
            out.extend(grid.as_slice().iter().map(|&n| clip(n as f32)));
        }
        if self.has_forecast() {
            out.extend(forecast_or_recent(obs).into_iter().map(clip));
        }
        out.push(obs.time_of_day);
        if self.at_least(Layout::V5) {
            out.push((obs.cell_minutes / CELL_MINUTES_SCALE).clamp(0.0, OBS_CLIP));
            out.push(fleet_density(obs.fleet_size, cells));
        }
        out
    }

    /// The requests the count is relative to, those expected in the interval: `F_t`'s total
    /// (`R_t`'s where there is no forecast); v2, which reads no forecast, `R_t`'s. Where
    /// requests may stand the count may reach them ([`request_ceiling`]).
    pub fn expected_requests(self, obs: &Observation) -> f64 {
        if self.has_forecast() {
            forecast_or_recent(obs)
                .iter()
                .map(|&x| x.max(0.0) as f64)
                .sum()
        } else {
            obs.waiting_requests.total() as f64
        }
    }

    /// The rebalancing requests per cell for a policy output `action` (see the module docs).
    /// Non-finite entries count as 0 (a neutral preference; for the count one request per
    /// expected request, the prior's) so a broken output cannot flood the dispatcher; callers
    /// that want to refuse them check first.
    ///
    /// # Panics
    /// When `action` does not have [`Self::action_len`] entries.
    pub fn decode(self, action: &[f32], obs: &Observation) -> CountGrid {
        let (nx, ny) = (obs.free_vehicles.nx(), obs.free_vehicles.ny());
        let cells = nx * ny;
        assert_eq!(
            action.len(),
            self.action_len(cells),
            "one preference per cell plus the layout's heads"
        );
        let clip = |a: f32| {
            if a.is_finite() {
                a.clamp(-1.0, 1.0)
            } else {
                0.0
            }
        };
        let free = obs.free_vehicles.total();
        let factor = if self.at_least(Layout::V4) {
            count_factor(clip(action[cells]))
        } else {
            (COUNT_RANGE.ln() * clip(action[cells]) as f64).exp()
        };
        let basis = self.expected_requests(obs);
        let wanted = (basis * factor).round() as u64;
        let n = wanted.min(request_ceiling(free, basis, standing_requests(obs)));
        let prior = match self {
            Layout::V2 => prior_shares(obs.waiting_requests.as_slice()),
            Layout::V3 | Layout::V4 | Layout::V5 | Layout::V6 => forecast_prior_shares(obs),
            Layout::V7 => evidence_prior_shares(obs),
        };
        let weights: Vec<f64> = action[..cells]
            .iter()
            .zip(&prior)
            .map(|(&a, &p)| p * ((ACTION_TEMPERATURE * clip(a)) as f64).exp())
            .collect();
        let counts = CountGrid::apportion(nx, ny, &weights, n);
        let flow = if self.at_least(Layout::V6) {
            flow_share(clip(action[cells + 1]))
        } else {
            0.0
        };
        if flow == 0.0 {
            return counts;
        }
        // The same target of idle vehicles, uncapped: a short fleet moves its surplus to the
        // nearest cells below it.
        let target = CountGrid::apportion(nx, ny, &weights, wanted);
        let moved = flow_to_target(&obs.free_vehicles, &target);
        let blend: Vec<f64> = counts
            .as_slice()
            .iter()
            .zip(moved.as_slice())
            .map(|(&a, &b)| (1.0 - flow) * a as f64 + flow * b as f64)
            .collect();
        let total = blend.iter().sum::<f64>().round() as u64;
        CountGrid::apportion(nx, ny, &blend, total)
    }
}

/// The most rebalancing requests a decision asks for: the free vehicles, or, where requests
/// may stand through the interval (`standing`, [`standing_requests`]), the `expected`
/// requests of the interval where they are more: a request no free vehicle takes now waits for
/// the next that frees up.
pub fn request_ceiling(free: u64, expected: f64, standing: bool) -> u64 {
    if standing {
        free.max(expected.max(0.0).round() as u64)
    } else {
        free
    }
}

/// Share of the interval's expected requests leaving cells their drop-offs do not refill
/// ([`Observation::one_way`]) above which the decoder's requests may stand through the
/// interval, as t-SAR's do. Chosen on the validation days (300 of each randomized family, seeds
/// 1,400-1,699) among gates at 0.2 to 0.5 and ramps: 0.4 waited 0.996 of the wait without it
/// every 60 min (a ramp from 0.3 to 0.55 as much; the gate is simpler) and was level every 30,
/// and so on 400 other days of each (seeds 3,000-3,399; `models/README.md`, "The dense one-way
/// city").
pub const ONE_WAY_GATE: f32 = 0.4;

/// Whether a decision's requests may outnumber the free vehicles, up to the expected requests
/// ([`request_ceiling`]):
/// - under a dispatcher that diverts rebalancing vehicles to riders (`Observation::diverting`):
///   a moving vehicle stays in service there, so a standing request costs no rider. Of the free
///   vehicles, the expected requests (t-SAR's count), 1.5 and 2 times them and no ceiling, on
///   training days, the expected requests were within noise of the lowest wait (1.5 times them)
///   and at or below the best baseline on the most days (`models/README.md`, "Under a
///   dispatcher that diverts rebalancing vehicles");
/// - where the forecast's flow is one-way beyond [`ONE_WAY_GATE`] (`Observation::one_way`):
///   the vehicles that free up through the interval do so where riders are fewest, and the
///   standing requests send them back to where riders appear, as t-SAR's do. Elsewhere a
///   vehicle sent away as it frees up is the one the next rider near it waits for, and the
///   requests stay within the free vehicles (the paper's rule).
pub fn standing_requests(obs: &Observation) -> bool {
    obs.diverting || obs.one_way.is_some_and(|s| s > ONE_WAY_GATE)
}

/// Layout v6's flow share for its last action `a` in `[-1, 1]`: `max(0, a)`, so `a <= 0` is
/// v5's decoder (the untrained actor's) and `a = 1` is the min-cost flow to the target alone.
pub fn flow_share(a: f32) -> f64 {
    a.clamp(0.0, 1.0) as f64
}

/// Layout v6's flow: the free vehicles above `target` in their cell go to the cells below it
/// at the least total distance between cell centres, in cells (the transportation LP of
/// [`crate::rebalance::mcf::flow_to_target`]); the vehicles each cell receives. A cell at its
/// target asks for nothing; when the fleet is short, only the surplus moves, to the nearest
/// cells that lack. A solver failure moves nothing.
pub fn flow_to_target(free: &CountGrid, target: &CountGrid) -> CountGrid {
    let (nx, ny) = (free.nx(), free.ny());
    let cost =
        crate::rebalance::mcf::centre_distances(nx * ny, |c| ((c % nx) as f64, (c / nx) as f64));
    crate::rebalance::mcf::flow_to_target(free, target, &cost)
        .unwrap_or_else(|_| CountGrid::zeros(nx, ny))
}

/// Version of the layout new models are trained for (see [`Layout`]).
pub const LAYOUT_VERSION: &str = Layout::CURRENT.name();
/// Grids in the observation are clipped to `[0, OBS_CLIP]`.
pub const OBS_CLIP: f32 = 10.0;
/// Layout v5 reads the minutes to drive a cell over this: 0.2 for 1.5 km cells at 45 km/h,
/// 0.6 at 15 km/h.
pub const CELL_MINUTES_SCALE: f32 = 10.0;

/// Layout v5's fleet per cell: `log2(1 + fleet / cells) / 8`, clipped to [`OBS_CLIP`]; a log
/// because 8 vehicles or 10,000 over 25 cells both occur.
pub fn fleet_density(fleet: u32, cells: usize) -> f32 {
    ((1.0 + fleet as f64 / cells.max(1) as f64).log2() / 8.0).clamp(0.0, OBS_CLIP as f64) as f32
}
/// Softmax temperature of the cell preferences: a preference of 1 against -1 weighs
/// `e^(2 x 3) = 403` times more.
pub const ACTION_TEMPERATURE: f32 = 3.0;

/// Weight of the uniform share in the action prior (the rest is `R_t`'s share): a floor that
/// keeps every cell reachable. Small, because a cell without recent demand is often one
/// without streets (a river, a park, the grid's corner beyond the city): at 0.1 the prior lost
/// 6 % of the rider's wait on Manhattan at 500 vehicles (1.67 min against 1.57 at 0).
pub const PRIOR_UNIFORM: f64 = 0.01;
/// The count's range around the expected requests' total (`F_t`'s; `R_t`'s where there is no
/// forecast): `a = -1` asks for a quarter of it, `a = 1` for four times it (capped by the free
/// vehicles).
pub const COUNT_RANGE: f64 = 4.0;
/// Layout v4's count factor for a count action `a` in `[-1, 1]`: `COUNT_RANGE^a` (v3's) from
/// `a = -1/2` up, so v3's file acts the same there; below it a straight line from half the
/// expected demand (at `-1/2`) down to nothing (at `-1`).
pub fn count_factor(a: f32) -> f64 {
    let a = a.clamp(-1.0, 1.0) as f64;
    if a >= -0.5 {
        (COUNT_RANGE.ln() * a).exp()
    } else {
        COUNT_RANGE.powf(-0.5) * (a + 1.0) / 0.5
    }
}

/// Layout v3: the forecast's weight in the prior's demand share (the rest is `R_t`'s). Of 0,
/// 0.3, 0.5, 0.7 and 1 (the decoder at `a = 0`, 5 seeds, every 30 min), 0.3 gave the lowest
/// rider's wait on chicago-loop 1,500 / 100 and 15,000 / 1,000, its Tuesday, and Manhattan at
/// 1,300 and 500 vehicles; 1 (the forecast alone) was worst on four of the five.
pub const FORECAST_WEIGHT: f64 = 0.3;

/// Layout v7: the recent requests at which `R_t`'s share of the prior is half of
/// `1 - FORECAST_WEIGHT`. Of 0 (v6's prior), 30, 100 and 300, with the shipped policy every 30
/// min, 30 gave the lowest wait on the validation days: the `worlds` and `worlds-tracts` seeds
/// 100..179 (-1.1 % and -2.5 % against 0, mean of the per-day ratios) and chicago-loop's three
/// training sizes at seeds 100..119 (-1.6 % at 1,500 / 100, +0.4 % and +0.2 % at 15,000 /
/// 1,000 and 400).
pub const PRIOR_EVIDENCE: f64 = 30.0;

/// Length of the observation vector of an `nx x ny` grid, current layout.
pub fn obs_len(cells: usize) -> usize {
    Layout::CURRENT.obs_len(cells)
}

/// Length of the action vector of an `nx x ny` grid, current layout.
pub fn action_len(cells: usize) -> usize {
    Layout::CURRENT.action_len(cells)
}

/// The observation vector in the current layout.
pub fn encode(obs: &Observation) -> Vec<f32> {
    Layout::CURRENT.encode(obs)
}

/// [`Layout::decode`] in the current layout.
///
/// # Panics
/// When `action` does not have [`action_len`] entries.
pub fn decode(action: &[f32], obs: &Observation) -> CountGrid {
    Layout::CURRENT.decode(action, obs)
}

/// The forecast of the next interval's requests per cell, or `R_t` when there is none (a
/// persistence forecast: the next interval like the last).
pub fn forecast_or_recent(obs: &Observation) -> Vec<f32> {
    match &obs.forecast {
        Some(f) if f.len() == obs.waiting_requests.as_slice().len() => f.clone(),
        _ => obs
            .waiting_requests
            .as_slice()
            .iter()
            .map(|&n| n as f32)
            .collect(),
    }
}

/// The decoder's prior over cells: the share of `R_t` mixed with [`PRIOR_UNIFORM`] of a
/// uniform share (uniform when `R_t` is empty).
pub fn prior_shares(requests: &[u32]) -> Vec<f64> {
    let weights: Vec<f64> = requests.iter().map(|&r| r as f64).collect();
    mix_uniform(&weights)
}

/// Layout v3's prior: `1 - FORECAST_WEIGHT` of `R_t`'s share and `FORECAST_WEIGHT` of the
/// forecast's ([`forecast_or_recent`]), mixed with [`PRIOR_UNIFORM`] of a uniform share.
pub fn forecast_prior_shares(obs: &Observation) -> Vec<f64> {
    blended_prior_shares(obs, FORECAST_WEIGHT)
}

/// Layout v7's prior: the share of `R_t` is `(1 - FORECAST_WEIGHT) x n / (n +
/// PRIOR_EVIDENCE)`, `n` the interval's recent requests, and the forecast has the rest; mixed
/// with [`PRIOR_UNIFORM`] of a uniform share. With hundreds of recent requests it is v3's
/// prior; with a handful it follows the forecast.
pub fn evidence_prior_shares(obs: &Observation) -> Vec<f64> {
    let n = obs.waiting_requests.total() as f64;
    let recent = (1.0 - FORECAST_WEIGHT) * n / (n + PRIOR_EVIDENCE);
    blended_prior_shares(obs, 1.0 - recent)
}

/// `1 - forecast_weight` of `R_t`'s share and `forecast_weight` of the forecast's, mixed with
/// [`PRIOR_UNIFORM`] of a uniform share.
fn blended_prior_shares(obs: &Observation, forecast_weight: f64) -> Vec<f64> {
    let recent = obs.waiting_requests.as_slice();
    let forecast = forecast_or_recent(obs);
    let share = |v: Vec<f64>| {
        let total: f64 = v.iter().sum();
        v.into_iter()
            .map(move |x| if total > 0.0 { x / total } else { 0.0 })
    };
    let r = share(recent.iter().map(|&n| n as f64).collect());
    let f = share(forecast.iter().map(|&x| (x as f64).max(0.0)).collect());
    let weights: Vec<f64> = r
        .zip(f)
        .map(|(r, f)| (1.0 - forecast_weight) * r + forecast_weight * f)
        .collect();
    mix_uniform(&weights)
}

/// Shares proportional to `weights`, mixed with [`PRIOR_UNIFORM`] of a uniform share (uniform
/// when every weight is 0).
fn mix_uniform(weights: &[f64]) -> Vec<f64> {
    let cells = weights.len();
    let total: f64 = weights.iter().sum();
    weights
        .iter()
        .map(|&w| {
            if total > 0.0 {
                (1.0 - PRIOR_UNIFORM) * w / total + PRIOR_UNIFORM / cells as f64
            } else {
                1.0 / cells as f64
            }
        })
        .collect()
}

/// The decoder at `a = 0`: what the learned policy starts from before training (`rl-prior` in
/// `fleetrl eval`, the ablation that shows what training adds), in the current layout, with
/// the forecast the policy would see.
#[derive(Clone, Debug, Default)]
pub struct PriorRebalancer {
    pub forecast: Option<crate::rebalance::Forecast>,
    /// The day's last requests, the forecast where there is no recording.
    pub recent: crate::rebalance::RecentRequests,
}

impl crate::rebalance::Rebalancer for PriorRebalancer {
    fn name(&self) -> &str {
        "rl-prior"
    }

    fn decide(
        &mut self,
        obs: &Observation,
        _: &mut crate::rng::SimRng,
    ) -> crate::rebalance::RebalanceAction {
        let obs = self.recent.fill_after(self.forecast.as_ref(), obs.clone());
        let zeros = vec![0.0; action_len(obs.free_vehicles.as_slice().len())];
        crate::rebalance::RebalanceAction::Cells(decode(&zeros, &obs))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rebalance::{RebalanceAction, Rebalancer};

    fn obs(free: Vec<u32>, waiting: Vec<u32>, fleet: u32) -> Observation {
        Observation {
            minute: 360,
            time_of_day: 0.25,
            free_vehicles: CountGrid::from_vec(2, 2, free).unwrap(),
            waiting_requests: CountGrid::from_vec(2, 2, waiting).unwrap(),
            fleet_size: fleet,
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
    fn v4_counts_as_v3_from_minus_half_and_reaches_nothing() {
        let mut o = obs(vec![50, 50, 50, 50], vec![10, 10, 10, 10], 200);
        o.forecast = Some(vec![20.0, 20.0, 20.0, 20.0]);
        let count = |layout: Layout, a: f32| layout.decode(&[0.0, 0.0, 0.0, 0.0, a], &o).total();
        for a in [-0.5, -0.25, 0.0, 0.5, 1.0] {
            assert_eq!(count(Layout::V4, a), count(Layout::V3, a), "a = {a}");
        }
        // 80 expected requests: v3 never asks for fewer than a quarter of them.
        assert_eq!(count(Layout::V3, -1.0), 20);
        assert_eq!(count(Layout::V4, -1.0), 0);
        assert_eq!(count(Layout::V4, -0.75), 20);
        assert_eq!(count(Layout::V4, -0.5), 40);
        assert!((count_factor(-0.5) - 0.5).abs() < 1e-12);
        assert_eq!(count_factor(-1.0), 0.0);
        assert_eq!(count_factor(-3.0), 0.0);
    }

    #[test]
    fn encoding_is_per_vehicle_so_scaled_fleets_look_alike() {
        let small = encode(&obs(vec![10, 0, 5, 5], vec![4, 0, 0, 100], 40));
        let grids = [1.0, 0.0, 0.5, 0.5, 0.4, 0.0, 0.0, 10.0];
        assert_eq!(small[..8], grids);
        assert_eq!(small[12], 0.25);
        assert_eq!(
            Layout::V2.encode(&obs(vec![10, 0, 5, 5], vec![4, 0, 0, 100], 40))[..8],
            grids
        );
        let big = encode(&obs(vec![1000, 0, 500, 500], vec![400, 0, 0, 10_000], 4000));
        // The same but the fleet per cell (v5's last number), which says how far moves go.
        let n = small.len() - 1;
        assert_eq!(small[..n], big[..n]);
        assert!(big[n] > small[n]);
    }

    #[test]
    fn decoding_asks_for_recent_demand_times_the_count_factor_by_softmax_share() {
        // v5's decoder (v6 at a flow share of 0 and below, tested below).
        // 20 free, 4 recent requests (3 in the first cell, 1 in the last).
        let o = obs(vec![10, 0, 5, 5], vec![3, 0, 0, 1], 40);
        // a = 0: one request per recent request, in their cells (99 %) plus 1 % uniform:
        // 0.75 x 0.99 + 0.0025 = 0.745 of 4 to the first cell, 0.25 to the last:
        // 2.98, 0.01, 0.01, 1.0 -> largest remainder 3, 0, 0, 1.
        assert_eq!(Layout::V5.decode(&[0.0; 5], &o).as_slice(), &[3, 0, 0, 1]);
        assert_eq!(
            PriorRebalancer::default().decide(&o, &mut rng()),
            RebalanceAction::Cells(Layout::V5.decode(&[0.0; 5], &o))
        );
        // Count factor COUNT_RANGE^a: a = 1 asks for 16, a = -1 for 1 (4 / 4) in v3 and for
        // nothing in v4, a = 0.5 for 8.
        assert_eq!(
            Layout::V5.decode(&[0.0, 0.0, 0.0, 0.0, 1.0], &o).total(),
            16
        );
        assert_eq!(
            Layout::V3.decode(&[0.0, 0.0, 0.0, 0.0, -1.0], &o).total(),
            1
        );
        assert_eq!(
            Layout::V5.decode(&[0.0, 0.0, 0.0, 0.0, -1.0], &o).total(),
            0
        );
        assert_eq!(Layout::V5.decode(&[0.0, 0.0, 0.0, 0.0, 0.5], &o).total(), 8);
        // Never more than the free vehicles: 40 recent requests, a = 1 asks for 160, 20 free.
        let busy = obs(vec![10, 0, 5, 5], vec![30, 0, 0, 10], 40);
        assert_eq!(
            Layout::V5.decode(&[0.0, 0.0, 0.0, 0.0, 1.0], &busy).total(),
            20
        );
        // Under a dispatcher that diverts rebalancing vehicles, up to the 40 expected requests
        // (a moving vehicle stays in service).
        let diverting = Observation {
            diverting: true,
            ..busy.clone()
        };
        for layout in [Layout::V5, Layout::V7] {
            let n = layout.action_len(4);
            let mut a = vec![0.0; n];
            a[4] = 1.0;
            assert_eq!(layout.decode(&a, &diverting).total(), 40);
            a[4] = 0.25;
            assert_eq!(layout.decode(&a, &diverting).total(), 40);
            a[4] = -0.5;
            assert_eq!(layout.decode(&a, &diverting).total(), 20);
        }
        assert_eq!(request_ceiling(20, 40.0, false), 20);
        assert_eq!(request_ceiling(20, 12.0, true), 20);
        assert_eq!(request_ceiling(20, 25.4, true), 25);
        // Where the forecast's trips run one way beyond the gate, the requests may stand too:
        // up to the 40 expected; at the gate or below, or unknown, the free vehicles.
        for (one_way, want) in [(Some(0.6), 40), (Some(ONE_WAY_GATE), 20), (None, 20)] {
            let o = Observation {
                one_way,
                ..busy.clone()
            };
            assert_eq!(standing_requests(&o), want == 40, "{one_way:?}");
            let mut a = vec![0.0; Layout::V7.action_len(4)];
            a[4] = 1.0;
            assert_eq!(Layout::V7.decode(&a, &o).total(), want, "{one_way:?}");
        }
        // Preferences move the share: an empty cell at 1, the rest at -1 (e^6 = 403 : 1) lifts
        // its 0.25 % prior to half of the 16.
        let c = Layout::V5.decode(&[-1.0, -1.0, 1.0, -1.0, 1.0], &o);
        assert_eq!(c.as_slice(), &[6, 0, 8, 2]);
        // No recent demand: nothing to follow, nothing asked.
        assert_eq!(
            Layout::V5
                .decode(&[1.0; 5], &obs(vec![10, 0, 5, 5], vec![0; 4], 40))
                .total(),
            0
        );
        // Out-of-range and non-finite outputs are clipped or neutral.
        let c = Layout::V5.decode(&[5.0, f32::NAN, -7.0, 0.0, 9.0], &o);
        assert_eq!(c.total(), 16);
        assert_eq!(
            Layout::V5
                .decode(&[0.0, 0.0, 0.0, 0.0, f32::NAN], &o)
                .total(),
            4
        );
    }

    #[test]
    fn layout_v3_adds_the_forecast_and_without_one_acts_as_v2() {
        let mut o = obs(vec![10, 0, 5, 5], vec![3, 0, 0, 1], 40);
        // No forecast: v3's third grid is R_t again, and the decoder is v2's.
        let v2 = Layout::V2.encode(&o);
        let v3 = Layout::V3.encode(&o);
        assert_eq!(v3.len(), Layout::V3.obs_len(4));
        assert_eq!(v3[..8], v2[..8]);
        assert_eq!(v3[8..12], v2[4..8]);
        assert_eq!(v3[12], v2[8]);
        for a in [
            [0.0; 5],
            [0.5, -1.0, 1.0, 0.0, 0.7],
            [-0.3, 0.2, 0.0, 1.0, -0.5],
        ] {
            assert_eq!(Layout::V3.decode(&a, &o), Layout::V2.decode(&a, &o));
        }
        // A forecast of 8 requests, all in the second cell: the channel shows it per vehicle,
        // the count follows its total (8 at a = 0), and the prior gives the second cell
        // 0.3 x 0.99 + 0.0025 = 0.2995 of the share: 2.40 of 8; the first 0.7 x 0.75 x 0.99 +
        // 0.0025 = 0.522: 4.18; the last 0.176: 1.41 -> 4, 2, 0, 2 by largest remainder.
        o.forecast = Some(vec![0.0, 8.0, 0.0, 0.0]);
        let v3 = Layout::V3.encode(&o);
        assert_eq!(v3[8..12], [0.0, 0.8, 0.0, 0.0]);
        let c = Layout::V3.decode(&[0.0; 5], &o);
        assert_eq!(c.as_slice(), &[4, 2, 0, 2]);
        // `rl-prior` is the current layout's (v7's) decoder at a = 0: 4 recent requests give
        // R_t 0.7 x 4 / 34 = 0.082 of the prior, so the forecast's cell gets 7 of the 8.
        assert_eq!(
            PriorRebalancer::default().decide(&o, &mut rng()),
            RebalanceAction::Cells(CountGrid::from_vec(2, 2, vec![1, 7, 0, 0]).unwrap())
        );
        // v2 ignores it.
        assert_eq!(Layout::V2.encode(&o), v2);
        assert_eq!(Layout::V2.decode(&[0.0; 5], &o).as_slice(), &[3, 0, 0, 1]);
        // A forecast of the wrong length is no forecast.
        o.forecast = Some(vec![1.0; 3]);
        assert_eq!(Layout::V3.encode(&o)[8..12], v2[4..8]);
        assert_eq!(Layout::parse("fleetrl-grid-v3"), Some(Layout::V3));
        assert_eq!(Layout::parse("fleetrl-grid-v1"), None);
        assert_eq!(LAYOUT_VERSION, "fleetrl-grid-v7");
    }

    #[test]
    fn layout_v5_adds_the_minutes_to_drive_a_cell_and_decodes_as_v4() {
        let mut o = obs(vec![1, 2, 0, 5], vec![3, 0, 0, 1], 10);
        o.forecast = Some(vec![0.0, 8.0, 0.0, 0.0]);
        o.cell_minutes = 4.0;
        let (v4, v5) = (Layout::V4.encode(&o), Layout::V5.encode(&o));
        assert_eq!(v5.len(), Layout::V5.obs_len(4));
        assert_eq!(v5[..v4.len()], v4[..]);
        assert_eq!(v5[v4.len()], 0.4);
        // 10 vehicles over 4 cells: log2(3.5) / 8.
        assert!((v5[v4.len() + 1] - 3.5f32.log2() / 8.0).abs() < 1e-6);
        assert_eq!(fleet_density(0, 25), 0.0);
        assert!((fleet_density(1_000, 25) - 41f32.log2() / 8.0).abs() < 1e-6);
        // Clipped like the grids.
        o.cell_minutes = 1e6;
        assert_eq!(Layout::V5.encode(&o)[v4.len()], OBS_CLIP);
        for a in [
            [0.0; 5],
            [0.5, -1.0, 1.0, 0.0, -0.7],
            [-0.3, 0.2, 0.0, 1.0, -1.0],
        ] {
            assert_eq!(Layout::V5.decode(&a, &o), Layout::V4.decode(&a, &o));
        }
        assert_eq!(Layout::parse("fleetrl-grid-v5"), Some(Layout::V5));
    }

    #[test]
    fn layout_v6_moves_a_share_of_the_count_as_min_cost_flow() {
        // Free 1, 2, 0, 5; recent requests 3, 0, 0, 1 and no forecast: at a = 0 the count is 4,
        // 3 in cell 0 and 1 in cell 3 (v5's decoder).
        let o = obs(vec![1, 2, 0, 5], vec![3, 0, 0, 1], 10);
        assert_eq!(Layout::V6.obs_len(4), Layout::V5.obs_len(4));
        assert_eq!(Layout::V6.encode(&o), Layout::V5.encode(&o));
        assert_eq!((Layout::V5.action_len(4), Layout::V6.action_len(4)), (5, 6));
        let v5 = Layout::V5.decode(&[0.0; 5], &o);
        assert_eq!(v5.as_slice(), &[3, 0, 0, 1]);
        let with_flow = |o: &Observation, flow: f32| {
            let mut a = vec![0.0; Layout::V6.action_len(o.free_vehicles.as_slice().len())];
            *a.last_mut().unwrap() = flow;
            Layout::V6.decode(&a, o)
        };
        // A flow share at or below 0 is v5's decoder, whatever the rest of the action.
        for flow in [0.0, -0.4, -1.0, f32::NAN] {
            assert_eq!(with_flow(&o, flow), v5, "flow {flow}");
        }
        for a in [[0.5, -1.0, 1.0, 0.0, -0.7], [-0.3, 0.2, 0.0, 1.0, -1.0]] {
            let mut b = a.to_vec();
            b.push(-0.2);
            assert_eq!(Layout::V6.decode(&b, &o), Layout::V5.decode(&a, &o));
        }
        // At 1 the target 3, 0, 0, 1 is reached from where the vehicles are: cell 0 has one of
        // its 3 and gets 2 from the surplus; cell 3's five already cover its one.
        assert_eq!(with_flow(&o, 1.0).as_slice(), &[2, 0, 0, 0]);
        // A short fleet on a line of 3 cells: 2 free vehicles in cell 2, 4 recent requests in
        // each of cells 0 and 1. v5's decoder splits its 2 requests over both cells; the flow
        // sends the surplus to the nearest cell that lacks.
        let line = Observation {
            free_vehicles: CountGrid::from_vec(3, 1, vec![0, 0, 2]).unwrap(),
            waiting_requests: CountGrid::from_vec(3, 1, vec![4, 4, 0]).unwrap(),
            ..o.clone()
        };
        assert_eq!(with_flow(&line, 0.0).as_slice(), &[1, 1, 0]);
        assert_eq!(with_flow(&line, 1.0).as_slice(), &[0, 2, 0]);
        assert_eq!(with_flow(&line, 0.9).as_slice(), &[0, 2, 0]);
        assert_eq!(
            (flow_share(-1.0), flow_share(0.25), flow_share(3.0)),
            (0.0, 0.25, 1.0)
        );
        assert_eq!(Layout::parse("fleetrl-grid-v6"), Some(Layout::V6));
    }

    #[test]
    fn layout_v7_follows_the_forecast_when_recent_demand_is_sparse() {
        // The forecast puts everything in cell 1; the recent requests are in cell 0.
        let mut o = obs(vec![5, 5, 5, 5], vec![3, 0, 0, 0], 20);
        o.forecast = Some(vec![0.0, 3.0, 0.0, 0.0]);
        assert_eq!(Layout::V7.encode(&o), Layout::V6.encode(&o));
        assert_eq!(Layout::V7.action_len(4), Layout::V6.action_len(4));
        let share = |o: &Observation| evidence_prior_shares(o)[0];
        // 3 requests: R_t's share 0.7 x 3 / 33 = 0.064 (v6: 0.7), the forecast's the rest.
        let recent = 0.7 * 3.0 / 33.0;
        assert!((share(&o) - (0.99 * recent + 0.0025)).abs() < 1e-12);
        assert!((forecast_prior_shares(&o)[0] - (0.99 * 0.7 + 0.0025)).abs() < 1e-12);
        let zeros = [0.0; 6];
        assert_eq!(Layout::V7.decode(&zeros, &o).as_slice(), &[0, 3, 0, 0]);
        assert_eq!(Layout::V6.decode(&zeros, &o).as_slice(), &[2, 1, 0, 0]);
        // 3,000 requests: close to v6's prior.
        o.waiting_requests = CountGrid::from_vec(2, 2, vec![3_000, 0, 0, 0]).unwrap();
        o.forecast = Some(vec![0.0, 3_000.0, 0.0, 0.0]);
        assert!((share(&o) - forecast_prior_shares(&o)[0]).abs() < 0.01);
        // Without a forecast both priors follow R_t alone.
        o.forecast = None;
        assert_eq!(evidence_prior_shares(&o), forecast_prior_shares(&o));
        // No recent request: the forecast alone, as v6 (its R_t share is empty).
        let mut quiet = obs(vec![5, 5, 5, 5], vec![0; 4], 20);
        quiet.forecast = Some(vec![0.0, 3.0, 1.0, 0.0]);
        let (a, b) = (evidence_prior_shares(&quiet), forecast_prior_shares(&quiet));
        for (x, y) in a.iter().zip(&b) {
            assert!((x - y).abs() < 1e-12);
        }
        assert_eq!(Layout::parse("fleetrl-grid-v7"), Some(Layout::V7));
    }

    fn rng() -> crate::rng::SimRng {
        rand::SeedableRng::seed_from_u64(0)
    }
}
