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
//! # Action: `cells + 1` floats, each clipped to `[-1, 1]`
//! - `[0, cells)`: cell preferences relative to recent demand. The share of cell `c` is
//!   proportional to `prior_c * exp(ACTION_TEMPERATURE * a_c)`, where the prior is the cell's share
//!   of `R_t` mixed with [`PRIOR_UNIFORM`] of a uniform share (uniform when `R_t` is empty). At
//!   `a = 0` the policy sends vehicles where requests just appeared (like +1); training learns
//!   when and where to deviate (a residual policy: far fewer samples than learning the spatial
//!   pattern from scratch).
//! - `[cells]`: the fraction of free vehicles to ask for, `(a + 1) / 2`.
//!
//! The interval issues `round(fraction * free vehicles)` rebalancing requests, split over the
//! cells by their shares with largest remainder ([`CountGrid::apportion`]). The count scales
//! with the free fleet, so one policy file serves 100 vehicles or 10,000.

pub mod episode;
pub mod onnx;

pub use episode::{Episode, EpisodeSpec, Step};
pub use onnx::{LearnedRebalancer, OnnxPolicy};

use crate::grid::CountGrid;
use crate::rebalance::Observation;

/// Version of the observation and action layout above. The model's metadata names it; the
/// service and `eval` refuse a model built for another.
pub const LAYOUT_VERSION: &str = "fleetrl-grid-v1";
/// Grids in the observation are clipped to `[0, OBS_CLIP]`.
pub const OBS_CLIP: f32 = 10.0;
/// Softmax temperature of the cell preferences: a preference of 1 against -1 weighs
/// `e^(2 x 3) = 403` times more.
pub const ACTION_TEMPERATURE: f32 = 3.0;

/// Weight of the uniform share in the action prior (the rest is `R_t`'s share).
pub const PRIOR_UNIFORM: f64 = 0.1;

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
        "one preference per cell plus a fraction"
    );
    let clip = |a: f32| {
        if a.is_finite() {
            a.clamp(-1.0, 1.0)
        } else {
            0.0
        }
    };
    let fraction = (clip(action[cells]) + 1.0) / 2.0;
    let n = (fraction as f64 * obs.free_vehicles.total() as f64).round() as u64;
    let requests = obs.waiting_requests.as_slice();
    let total = obs.waiting_requests.total() as f64;
    let weights: Vec<f64> = action[..cells]
        .iter()
        .zip(requests)
        .map(|(&a, &r)| {
            let prior = if total > 0.0 {
                (1.0 - PRIOR_UNIFORM) * r as f64 / total + PRIOR_UNIFORM / cells as f64
            } else {
                1.0 / cells as f64
            };
            // exp(T * a) <= e^3: no overflow, and the apportionment normalises.
            prior * ((ACTION_TEMPERATURE * clip(a)) as f64).exp()
        })
        .collect();
    CountGrid::apportion(nx, ny, &weights, n)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn obs(free: Vec<u32>, waiting: Vec<u32>, fleet: u32) -> Observation {
        Observation {
            minute: 360,
            time_of_day: 0.25,
            free_vehicles: CountGrid::from_vec(2, 2, free).unwrap(),
            waiting_requests: CountGrid::from_vec(2, 2, waiting).unwrap(),
            fleet_size: fleet,
            interval_wait_cost: 0.0,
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
    fn decoding_sends_the_asked_fraction_of_free_vehicles_by_softmax_share() {
        let o = obs(vec![10, 0, 5, 5], vec![0; 4], 40);
        // Fraction (0 + 1) / 2 of 20 free = 10; equal preferences: 10 split evenly.
        assert_eq!(
            decode(&[0.0, 0.0, 0.0, 0.0, 0.0], &o).as_slice(),
            &[3, 3, 2, 2]
        );
        // All free, one cell strongly preferred: 403 : 1 : 1 : 1 of 20.
        let c = decode(&[1.0, -1.0, -1.0, -1.0, 1.0], &o);
        assert_eq!(c.as_slice(), &[20, 0, 0, 0]);
        // With recent requests, a = 0 follows them (90%) plus a uniform 10%: 0.75 x 0.9 +
        // 0.025 = 0.7 of 20 to the first cell, 0.25 x 0.9 + 0.025 = 0.25 to the last.
        let o = obs(vec![10, 0, 5, 5], vec![3, 0, 0, 1], 40);
        // 14, 0.5, 0.5, 5: the tie for the last one goes to the lower cell.
        assert_eq!(
            decode(&[0.0, 0.0, 0.0, 0.0, 1.0], &o).as_slice(),
            &[14, 1, 0, 5]
        );
        // Out-of-range and non-finite outputs are clipped or neutral, never more than free.
        let c = decode(&[5.0, f32::NAN, -7.0, 0.0, 9.0], &o);
        assert_eq!(c.total(), 20);
        assert_eq!(decode(&[0.0, 0.0, 0.0, 0.0, -1.0], &o).total(), 0);
    }
}
