//! `rebalancer = "rl-lookahead"`: the policy's advice, checked where the fleet is busy by
//! running the day on from the latest snapshot, twice: with the advice's requests and with
//! none (`fleetrl eval`'s `rl-lookahead`, [`crate::eval::lookahead`]). The run starts from the
//! fleet as the snapshot says it ([`crate::sim::Simulator::resume`]): each free vehicle where it
//! is, each busy one driving to its `free_at` and free there at its `free_at_time` (else after
//! the network's drive), the waiting riders waiting on; its riders from then on are draws of
//! the latest recorded week, as `auto`'s replays. The advice goes out unless no requests waits
//! riders less, beyond the noise of the draws; then it goes out empty.
//!
//! A decision is checked only where it asks for requests, at least
//! [`LookaheadSpec::busy`] of the fleet is busy, the service has a road network (`network`) and
//! a recorded day before today, and every busy vehicle of the snapshot has its `free_at`:
//! without where busy vehicles free up, the copies cannot tell a tipping day (the model card's
//! "`rl-lookahead`"). Otherwise the policy's advice goes out as `rl`'s.

use super::recorded::Day;
use super::state::{Advice, Snapshot};
use crate::demand::{Scenario, Trip};
use crate::eval::lookahead::{LookaheadSpec, none_is_better};
use crate::geom::Projection;
use crate::grid::Snapper;
use crate::policy::onnx::LearnedRebalancer;
use crate::rebalance::{Forecast, Observation, RebalanceAction};
use crate::sim::{Busy, LiveState, LiveVehicle, Simulator, VehicleStatus};
use serde::Serialize;
use std::sync::Arc;

/// What became of one decision under `rl-lookahead`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Outcome {
    /// Checked: its requests go out.
    Kept,
    /// Checked: no requests waited riders less; the advice goes out empty.
    Held,
    /// Not checked: it asks for no request.
    NothingAsked,
    /// Not checked: less than [`LookaheadSpec::busy`] of the fleet is busy.
    FleetFree,
    /// Not checked: no road network (`network`).
    NoNetwork,
    /// Not checked: no recorded day before today with trips to draw from.
    NoHistory,
    /// Not checked: a busy vehicle of the snapshot has no `free_at`.
    NoFreeAt,
    /// Not checked: the check failed (the log says why).
    Failed,
}

impl Outcome {
    pub const ALL: [Outcome; 8] = [
        Self::Kept,
        Self::Held,
        Self::NothingAsked,
        Self::FleetFree,
        Self::NoNetwork,
        Self::NoHistory,
        Self::NoFreeAt,
        Self::Failed,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Self::Kept => "kept",
            Self::Held => "held",
            Self::NothingAsked => "nothing_asked",
            Self::FleetFree => "fleet_free",
            Self::NoNetwork => "no_network",
            Self::NoHistory => "no_history",
            Self::NoFreeAt => "no_free_at",
            Self::Failed => "failed",
        }
    }
}

/// What `GET /v1/model` shows of `rl-lookahead`: its latest decision's outcome.
#[derive(Clone, Copy, Debug, Serialize)]
pub struct LookaheadView {
    pub interval: i64,
    pub outcome: Outcome,
}

/// The snapshot as the simulator's state at its minute of the local day that starts at Unix
/// `day_start`, on `snapper`'s network (WGS84 through `proj`): each vehicle at its nearest node,
/// each busy one free at its `free_at` (at `free_at_time`, where given), each waiting rider with
/// its destination (its origin where the snapshot has none). `None` where a busy vehicle has
/// no `free_at`.
pub fn live_state(
    s: &Snapshot,
    day_start: f64,
    snapper: &Snapper,
    proj: Projection,
) -> Option<LiveState> {
    let node = |lat: f64, lon: f64| snapper.nearest(proj.project(crate::geom::LatLon { lat, lon }));
    let vehicles = (s.vehicles.iter())
        .map(|v| {
            let busy = if v.status == VehicleStatus::Free {
                None
            } else {
                let at = v.free_at?;
                Some(Busy {
                    free_at: node(at.lat, at.lon),
                    free_s: v.free_at_time.map(|t| t - day_start),
                })
            };
            Some(LiveVehicle {
                node: node(v.lat, v.lon),
                busy,
            })
        })
        .collect::<Option<Vec<_>>>()?;
    let now_s = s.time - day_start;
    let waiting = (s.requests.iter())
        .map(|r| {
            let origin = node(r.lat, r.lon);
            Trip {
                // A request of yesterday still waiting counts from midnight.
                time_s: (r.requested_at - day_start).clamp(0.0, now_s),
                origin,
                destination: r.destination.map_or(origin, |d| node(d.lat, d.lon)),
                passengers: r.passengers,
            }
        })
        .collect();
    Some(LiveState {
        minute: (now_s / 60.0).floor() as u32,
        vehicles,
        waiting,
    })
}

impl super::App {
    /// `rl-lookahead`'s check of `advice` (decided on `obs`, the observation of `snap`, for
    /// `interval`): held (its requests taken out) where no requests waits riders less. An
    /// interval's decision (not `on_demand`) is what `GET /v1/model` shows.
    pub(super) fn look_ahead(
        &self,
        advice: &mut Advice,
        (obs, snap): (&Observation, &Snapshot),
        interval: i64,
        on_demand: bool,
    ) {
        // A check takes milliseconds to a few hundred (the README's benchmarks): on a worker of
        // a multi-threaded runtime, the runtime moves its other tasks off this one meanwhile.
        let check = || self.check(advice, obs, snap, interval);
        let checked = match tokio::runtime::Handle::try_current() {
            Ok(h) if h.runtime_flavor() == tokio::runtime::RuntimeFlavor::MultiThread => {
                tokio::task::block_in_place(check)
            }
            _ => check(),
        };
        let outcome = checked.unwrap_or_else(|e| {
            tracing::warn!(interval, error = %e, "rl-lookahead: the check failed: the policy's advice goes out");
            Outcome::Failed
        });
        if outcome == Outcome::Held {
            advice.requests.clear();
            advice.counts.iter_mut().for_each(|c| *c = 0);
        }
        tracing::info!(
            interval,
            on_demand,
            outcome = outcome.name(),
            "rl-lookahead: {}",
            outcome.name()
        );
        self.metrics
            .lookahead
            .with_label_values(&[outcome.name()])
            .inc();
        if !on_demand {
            *self.lookahead.lock().unwrap_or_else(|p| p.into_inner()) =
                Some(LookaheadView { interval, outcome });
        }
    }

    fn check(
        &self,
        advice: &Advice,
        obs: &Observation,
        snap: &Snapshot,
        interval: i64,
    ) -> Result<Outcome, String> {
        let spec = LookaheadSpec::default();
        if advice.requests.is_empty() {
            return Ok(Outcome::NothingAsked);
        }
        if !spec.is_busy(obs) {
            return Ok(Outcome::FleetFree);
        }
        let Some(net) = &self.area.network else {
            return Ok(Outcome::NoNetwork);
        };
        let road = Arc::clone(net.road());
        let proj = road
            .projection()
            .ok_or("the road network has no WGS84 coordinates")?;
        let (days, day_start) = {
            let rec = self.recorder.lock().unwrap_or_else(|p| p.into_inner());
            let today = rec.day_of(snap.time);
            let days: Vec<Day> = (rec.week_before(today).into_iter())
                .map(|d| rec.day(d))
                .collect();
            (days, rec.day_start(today))
        };
        let grid =
            crate::demand::import::grid_over(&road, self.area.grid.nx(), self.area.grid.ny());
        let cfg = crate::sim::Config {
            rebalance_interval_min: (self.cfg.interval_s() / 60).max(1) as u32,
            seed: self.cfg.seed,
            divert_rebalancing: self.cfg.dispatch_model().divert_rebalancing,
            ..crate::sim::Config::default()
        };
        let pooled: Vec<Trip> = (days.iter())
            .flat_map(|d| d.trips(&road, &grid, proj, cfg.capacity).0)
            .collect();
        if pooled.is_empty() {
            return Ok(Outcome::NoHistory);
        }
        let trips = (pooled.len() / days.len()).max(1);
        let history = Scenario::new("recorded", Arc::clone(&road), grid, pooled)
            .map_err(|e| e.to_string())?;
        let snapper = Snapper::new(grid, &road);
        let Some(live) = live_state(snap, day_start, &snapper, proj) else {
            return Ok(Outcome::NoFreeAt);
        };
        if live.vehicles.is_empty() {
            return Ok(Outcome::FleetFree);
        }
        let action = RebalanceAction::Nodes(
            (advice.requests.iter())
                .map(|r| {
                    snapper.nearest(proj.project(crate::geom::LatLon {
                        lat: r.destination.lat,
                        lon: r.destination.lon,
                    }))
                })
                .collect(),
        );
        let (model, _) = self.model();
        let policy = LearnedRebalancer::new(model).with_forecast(
            Forecast::record(&history, cfg.rebalance_interval_min)
                .rescaled_for(history.trips().len(), trips),
        );
        let dispatcher = self.cfg.dispatch_model().dispatcher.build();
        let sim =
            Simulator::resume(road, grid, cfg, dispatcher, &live).map_err(|e| e.to_string())?;
        let scale = trips as f64 / history.trips().len() as f64;
        let seed = self.cfg.seed ^ (interval as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15);
        let held = none_is_better(&sim, &action, &policy, (&history, scale), spec, seed)
            .map_err(|e| e.to_string())?;
        Ok(if held { Outcome::Held } else { Outcome::Kept })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rebalance::RebalanceAction;
    use crate::sim::Config;

    #[test]
    fn a_snapshot_of_a_run_resumes_as_the_run_says_itself() {
        let data = crate::scenario::default_data_dir();
        let loaded = crate::scenario::load("chicago-loop", &data, Default::default()).unwrap();
        let day = loaded.source.day(3_000, 0);
        let cfg = Config {
            vehicles: 40,
            rebalance_interval_min: 30,
            ..Config::default()
        };
        let mut sim = Simulator::new(&day, cfg).unwrap();
        while sim.advance().unwrap().unwrap().minute < 600 {
            sim.apply(RebalanceAction::None).unwrap();
        }
        // Shadow mode's snapshot of the run at 10:00 of a day that starts at Unix 0.
        let proj = day.network.projection().unwrap();
        let snap = super::super::shadow::snapshot_of(&sim, &proj, 0.0, 36_000.0);
        let snapper = Snapper::new(day.grid, &day.network);
        let got = live_state(&snap, 0.0, &snapper, proj).unwrap();
        let want = sim.live_state();
        assert_eq!(got.minute, 600);
        let busy = want.vehicles.iter().filter(|v| v.busy.is_some()).count();
        assert!(busy > 10, "{busy} busy");
        for (g, w) in got.vehicles.iter().zip(&want.vehicles) {
            match (g.busy, w.busy) {
                (None, None) => assert_eq!(g.node, w.node),
                (Some(a), Some(b)) => {
                    assert_eq!(a.free_at, b.free_at);
                    let (a, b) = (a.free_s.unwrap(), b.free_s.unwrap());
                    assert!((a - b).abs() < 1e-6, "{a} {b}");
                }
                (a, b) => panic!("{a:?} against {b:?}"),
            }
        }
        assert!(!want.waiting.is_empty());
        assert_eq!(got.waiting, want.waiting);
        // A busy vehicle that does not say where it becomes free: no state to resume.
        let mut blind = snap.clone();
        blind.vehicles.iter_mut().for_each(|v| v.free_at = None);
        assert!(live_state(&blind, 0.0, &snapper, proj).is_none());
    }
}
