//! The learned policy's interface: how an [`Observation`] becomes the network's input vector and
//! how its output vector becomes rebalancing requests. Training (through the Python bindings),
//! `fleetrl eval --rebalancers rl` and the service all call these two functions, so the policy
//! sees and acts the same everywhere. `training/README.md` gives the reasons for each choice.
//!
//! # Observation: `2 * cells + 1` floats
//! Cells are row-major from the south-west corner (`iy * nx + ix`), as [`crate::grid::Grid`]
//! numbers them.
//! - `[0, cells)`: `V_t`, free vehicles per cell, as `V_c * cells / fleet`: 1.0 in every cell
//!   when the whole fleet is free and spread evenly.
//! - `[cells, 2 cells)`: `R_t`, requests per cell over the previous interval, as
//!   `R_c * cells / fleet`: requests per vehicle, so 1.5k trips on 100 vehicles and 150k on
//!   10k look alike.
//! - `[2 cells]`: time of day, `minute / 1440` in `[0, 1)`.
//!
//! Both grids are clipped to [`OBS_CLIP`].
//!
//! # Action: `cells + 1` floats, each clipped to `[-1, 1]` (layout v2)
//! - `[cells]`: how many rebalancing requests, relative to the recent demand: `round(R x
//!   COUNT_RANGE^a)` where `R` is `R_t`'s total, so `a = 0` asks for one vehicle per recent
//!   request (the +1 heuristic's count), `-1` for a quarter of that, `1` for four times it;
//!   never more than the free vehicles.
//! - `[0, cells)`: cell preferences relative to recent demand. The share of cell `c` is
//!   proportional to `prior_c * exp(ACTION_TEMPERATURE * a_c)`, where the prior is the cell's share
//!   of `R_t` mixed with [`PRIOR_UNIFORM`] of a uniform share (uniform when `R_t` is empty).
//!
//! At `a = 0` the policy is +1 (a request in the cell of every recent request) up to the 1 %
//! uniform share: [`PriorRebalancer`], `rl-prior` in `fleetrl eval`. Training learns how far to
//! deviate in count and in place (a residual policy: far fewer samples than learning the
//! spatial pattern from nothing). The counts are split over the cells by their shares with
//! largest remainder ([`CountGrid::apportion`]). Everything is relative to the fleet and to the
//! recent demand, so one policy file serves 100 vehicles or 10,000, a 15- or a 60-minute
//! interval.
//!
//! Layout v1 (until 2026-12) asked for a fraction `(a + 1) / 2` of the free vehicles instead;
//! a v1 model is refused with a message naming both layouts.

pub mod episode;
pub mod onnx;

pub use episode::{Episode, EpisodeSpec, Step};
pub use onnx::{LearnedRebalancer, OnnxPolicy};

use crate::grid::CountGrid;
use crate::rebalance::Observation;

/// Version of the observation and action layout above. The model's metadata names it; the
/// service and `eval` refuse a model built for another.
pub const LAYOUT_VERSION: &str = "fleetrl-grid-v2";
/// Grids in the observation are clipped to `[0, OBS_CLIP]`.
pub const OBS_CLIP: f32 = 10.0;
/// Softmax temperature of the cell preferences: a preference of 1 against -1 weighs
/// `e^(2 x 3) = 403` times more.
pub const ACTION_TEMPERATURE: f32 = 3.0;

/// Weight of the uniform share in the action prior (the rest is `R_t`'s share): a floor that
/// keeps every cell reachable. Small, because a cell without recent demand is often one
/// without streets (a river, a park, the grid's corner beyond the city): at 0.1 the prior lost
/// 6 % of the rider's wait on Manhattan at 500 vehicles (1.67 min against 1.57 at 0).
pub const PRIOR_UNIFORM: f64 = 0.01;
/// The count's range around `R_t`'s total: `a = -1` asks for a quarter of it, `a = 1` for four
/// times it (capped by the free vehicles).
pub const COUNT_RANGE: f64 = 4.0;

/// Length of the observation vector of an `nx x ny` grid.
pub fn obs_len(cells: usize) -> usize {
    2 * cells + 1
}

/// Length of the action vector of an `nx x ny` grid.
pub fn action_len(cells: usize) -> usize {
    cells + 1
}

/// The observation vector (see the module docs).
pub fn encode(obs: &Observation) -> Vec<f32> {
    let cells = obs.free_vehicles.as_slice().len();
    let scale = cells as f32 / obs.fleet_size.max(1) as f32;
    let mut out = Vec::with_capacity(obs_len(cells));
    for grid in [&obs.free_vehicles, &obs.waiting_requests] {
        out.extend(
            grid.as_slice()
                .iter()
                .map(|&n| (n as f32 * scale).clamp(0.0, OBS_CLIP)),
        );
    }
    out.push(obs.time_of_day);
    out
}

/// The rebalancing requests per cell for a policy output `action` (see the module docs).
/// Non-finite entries count as 0 (a neutral preference, half the free vehicles) so a broken
/// output cannot flood the dispatcher; callers that want to refuse them check first.
///
/// # Panics
/// When `action` does not have `cells + 1` entries.
pub fn decode(action: &[f32], obs: &Observation) -> CountGrid {
    let (nx, ny) = (obs.free_vehicles.nx(), obs.free_vehicles.ny());
    let cells = nx * ny;
    assert_eq!(
        action.len(),
        action_len(cells),
        "one preference per cell plus a count"
    );
    let clip = |a: f32| {
        if a.is_finite() {
            a.clamp(-1.0, 1.0)
        } else {
            0.0
        }
    };
    let free = obs.free_vehicles.total();
    let recent = obs.waiting_requests.total();
    let factor = (COUNT_RANGE.ln() * clip(action[cells]) as f64).exp();
    let n = ((recent as f64 * factor).round() as u64).min(free);
    let prior = prior_shares(obs.waiting_requests.as_slice());
    let weights: Vec<f64> = action[..cells]
        .iter()
        .zip(&prior)
        .map(|(&a, &p)| p * ((ACTION_TEMPERATURE * clip(a)) as f64).exp())
        .collect();
    CountGrid::apportion(nx, ny, &weights, n)
}

/// The decoder's prior over cells: the share of `R_t` mixed with [`PRIOR_UNIFORM`] of a
/// uniform share (uniform when `R_t` is empty).
pub fn prior_shares(requests: &[u32]) -> Vec<f64> {
    let cells = requests.len();
    let total = requests.iter().map(|&r| r as f64).sum::<f64>();
    requests
        .iter()
        .map(|&r| {
            let w = r as f64;
            if total > 0.0 {
                (1.0 - PRIOR_UNIFORM) * w / total + PRIOR_UNIFORM / cells as f64
            } else {
                1.0 / cells as f64
            }
        })
        .collect()
}

/// The decoder at `a = 0`: what the learned policy starts from before training (`rl-prior` in
/// `fleetrl eval`, the ablation that shows what training adds).
#[derive(Clone, Copy, Debug, Default)]
pub struct PriorRebalancer;

impl crate::rebalance::Rebalancer for PriorRebalancer {
    fn name(&self) -> &str {
        "rl-prior"
    }

    fn decide(
        &mut self,
        obs: &Observation,
        _: &mut crate::sim::SimRng,
    ) -> crate::rebalance::RebalanceAction {
        let zeros = vec![0.0; action_len(obs.free_vehicles.as_slice().len())];
        crate::rebalance::RebalanceAction::Cells(decode(&zeros, obs))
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
        }
    }

    #[test]
    fn encoding_is_per_vehicle_so_scaled_fleets_look_alike() {
        let small = encode(&obs(vec![10, 0, 5, 5], vec![4, 0, 0, 100], 40));
        assert_eq!(small, vec![1.0, 0.0, 0.5, 0.5, 0.4, 0.0, 0.0, 10.0, 0.25]);
        let big = encode(&obs(vec![1000, 0, 500, 500], vec![400, 0, 0, 10_000], 4000));
        assert_eq!(small, big);
    }

    #[test]
    fn decoding_asks_for_recent_demand_times_the_count_factor_by_softmax_share() {
        // 20 free, 4 recent requests (3 in the first cell, 1 in the last).
        let o = obs(vec![10, 0, 5, 5], vec![3, 0, 0, 1], 40);
        // a = 0: one request per recent request, in their cells (99 %) plus 1 % uniform:
        // 0.75 x 0.99 + 0.0025 = 0.745 of 4 to the first cell, 0.25 to the last:
        // 2.98, 0.01, 0.01, 1.0 -> largest remainder 3, 0, 0, 1.
        assert_eq!(decode(&[0.0; 5], &o).as_slice(), &[3, 0, 0, 1]);
        assert_eq!(
            PriorRebalancer.decide(&o, &mut rng()),
            RebalanceAction::Cells(decode(&[0.0; 5], &o))
        );
        // Count factor COUNT_RANGE^a: a = 1 asks for 16, a = -1 for 1 (4 / 4), a = 0.5 for 8.
        assert_eq!(decode(&[0.0, 0.0, 0.0, 0.0, 1.0], &o).total(), 16);
        assert_eq!(decode(&[0.0, 0.0, 0.0, 0.0, -1.0], &o).total(), 1);
        assert_eq!(decode(&[0.0, 0.0, 0.0, 0.0, 0.5], &o).total(), 8);
        // Never more than the free vehicles: 40 recent requests, a = 1 asks for 160, 20 free.
        let busy = obs(vec![10, 0, 5, 5], vec![30, 0, 0, 10], 40);
        assert_eq!(decode(&[0.0, 0.0, 0.0, 0.0, 1.0], &busy).total(), 20);
        // Preferences move the share: an empty cell at 1, the rest at -1 (e^6 = 403 : 1) lifts
        // its 0.25 % prior to half of the 16.
        let c = decode(&[-1.0, -1.0, 1.0, -1.0, 1.0], &o);
        assert_eq!(c.as_slice(), &[6, 0, 8, 2]);
        // No recent demand: nothing to follow, nothing asked.
        assert_eq!(
            decode(&[1.0; 5], &obs(vec![10, 0, 5, 5], vec![0; 4], 40)).total(),
            0
        );
        // Out-of-range and non-finite outputs are clipped or neutral.
        let c = decode(&[5.0, f32::NAN, -7.0, 0.0, 9.0], &o);
        assert_eq!(c.total(), 16);
        assert_eq!(decode(&[0.0, 0.0, 0.0, 0.0, f32::NAN], &o).total(), 4);
    }

    fn rng() -> crate::sim::SimRng {
        rand::SeedableRng::seed_from_u64(0)
    }
}
