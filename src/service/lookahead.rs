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
use crate::grid::{Grid, Snapper};
use crate::network::RoadNetwork;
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
        let road = net.road();
        let proj = road
            .projection()
            .ok_or("the road network has no WGS84 coordinates")?;
        let cfg = crate::sim::Config {
            rebalance_interval_min: (self.cfg.interval_s() / 60).max(1) as u32,
            seed: self.cfg.seed,
            divert_rebalancing: self.cfg.dispatch_model().divert_rebalancing,
            ..crate::sim::Config::default()
        };
        let (week, day_start) =
            self.recorded_week(road, cfg.rebalance_interval_min, cfg.capacity, snap.time)?;
        let Some(week) = week else {
            return Ok(Outcome::NoHistory);
        };
        let Some(live) = live_state(snap, day_start, &week.snapper, proj) else {
            return Ok(Outcome::NoFreeAt);
        };
        if live.vehicles.is_empty() {
            return Ok(Outcome::FleetFree);
        }
        let action = RebalanceAction::Nodes(
            (advice.requests.iter())
                .map(|r| {
                    week.snapper.nearest(proj.project(crate::geom::LatLon {
                        lat: r.destination.lat,
                        lon: r.destination.lon,
                    }))
                })
                .collect(),
        );
        let (model, _) = self.model();
        let policy = LearnedRebalancer::new(model).with_forecast(week.forecast.clone());
        let dispatcher = self.cfg.dispatch_model().dispatcher.build();
        let sim = Simulator::resume(Arc::clone(road), week.grid, cfg, dispatcher, &live)
            .map_err(|e| e.to_string())?;
        let scale = week.trips_per_day as f64 / week.history.trips().len() as f64;
        let seed = self.cfg.seed ^ (interval as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15);
        let held = none_is_better(&sim, &action, &policy, (&week.history, scale), spec, seed)
            .map_err(|e| e.to_string())?;
        Ok(if held { Outcome::Held } else { Outcome::Kept })
    }

    /// The recorded week before the local day of Unix `time` as [`RecordedWeek`], and the Unix
    /// time that day starts: built when the week's days change (a day ends, a late request of
    /// one is recorded), read from the cache at every other check. Requests the record's
    /// capacity drops stay in the cached week until then. `None` where no earlier day has a
    /// trip.
    fn recorded_week(
        &self,
        road: &Arc<RoadNetwork>,
        interval_min: u32,
        seats: u8,
        time: f64,
    ) -> Result<(Option<Arc<RecordedWeek>>, f64), String> {
        let (key, days, day_start) = {
            let rec = self.recorder.lock().unwrap_or_else(|p| p.into_inner());
            let today = rec.day_of(time);
            let week = rec.week_before(today);
            let key = week_key(&rec, &week);
            let cached = self
                .lookahead_week
                .lock()
                .unwrap_or_else(|p| p.into_inner());
            if let Some((k, w)) = &*cached
                && *k == key
            {
                return Ok((w.clone(), rec.day_start(today)));
            }
            drop(cached);
            let days: Vec<Day> = week.into_iter().map(|d| rec.day(d)).collect();
            (key, days, rec.day_start(today))
        };
        let grid = crate::demand::import::grid_over(road, self.area.grid.nx(), self.area.grid.ny());
        let week = RecordedWeek::new(&days, road, grid, interval_min, seats)?.map(Arc::new);
        *self
            .lookahead_week
            .lock()
            .unwrap_or_else(|p| p.into_inner()) = Some((key, week.clone()));
        Ok((week, day_start))
    }
}

/// The cached [`RecordedWeek`] (`None`: the week had no trip) and its key: each of the week's
/// days with the requests ever recorded of it when it was built, kept or dropped since
/// ([`super::recorded::Recorder::day_size`]).
pub type CachedWeek = (Vec<(i64, usize)>, Option<Arc<RecordedWeek>>);

/// [`CachedWeek`]'s key of the recorded days `week`: each by the requests ever recorded of it.
/// A late one builds the week anew, those the capacity drops do not (at a full record, that
/// is every new request).
pub fn week_key(rec: &super::recorded::Recorder, week: &[i64]) -> Vec<(i64, usize)> {
    (week.iter())
        .map(|&d| {
            let (kept, dropped) = rec.day_size(d);
            (d, kept + dropped)
        })
        .collect()
}

/// What `rl-lookahead`'s copies draw from: the recorded week's trips on the road network, the
/// policy's forecast from them, and the network's cells to snap a snapshot to.
pub struct RecordedWeek {
    /// The week's trips, pooled.
    pub history: Scenario,
    /// Of them, a day's (the pooled trips over the days).
    pub trips_per_day: usize,
    pub grid: Grid,
    pub snapper: Snapper,
    /// The forecast the policy reads in the copies: the week's mean day.
    pub forecast: Forecast,
}

impl RecordedWeek {
    /// `days`' trips on `road` (WGS84) in `grid`, a vehicle seating `seats`, every
    /// `interval_min`. `None` where the days have no trip.
    ///
    /// # Errors
    /// A network without WGS84 coordinates, or trips the simulator's scenario refuses.
    pub fn new(
        days: &[Day],
        road: &Arc<RoadNetwork>,
        grid: Grid,
        interval_min: u32,
        seats: u8,
    ) -> Result<Option<Self>, String> {
        let pooled = super::recorded::pooled_trips(days, road, &grid, seats)?;
        if pooled.is_empty() {
            return Ok(None);
        }
        let trips_per_day = (pooled.len() / days.len()).max(1);
        let history =
            Scenario::new("recorded", Arc::clone(road), grid, pooled).map_err(|e| e.to_string())?;
        let forecast = Forecast::record(&history, interval_min)
            .rescaled_for(history.trips().len(), trips_per_day);
        Ok(Some(Self {
            trips_per_day,
            grid,
            snapper: Snapper::new(grid, road),
            forecast,
            history,
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rebalance::RebalanceAction;
    use crate::sim::Config;

    #[test]
    fn the_cached_week_is_built_anew_when_a_day_ends_or_a_late_request_comes_not_when_one_drops() {
        use super::super::recorded::Recorder;
        use super::super::state::WaitingRequest;
        let t0 = 1_767_225_600.0; // 2026-01-01T00:00Z, day 20,454
        let snap = |t: f64, ids: &[(&str, f64)]| Snapshot {
            time: t,
            vehicles: Vec::new(),
            requests: (ids.iter())
                .map(|&(id, at)| WaitingRequest {
                    id: id.into(),
                    lat: 41.88,
                    lon: -87.63,
                    passengers: 1,
                    requested_at: at,
                    destination: None,
                })
                .collect(),
        };
        let mut rec = Recorder::new(4, 0);
        let day = |d: i64| t0 + (d - 20_454) as f64 * 86_400.0;
        rec.observe(&snap(
            day(20_455),
            &[("a", day(20_454)), ("b", day(20_454) + 1.0)],
        ))
        .unwrap();
        rec.observe(&snap(day(20_456), &[("c", day(20_455))]))
            .unwrap();
        let key = |rec: &Recorder, today| week_key(rec, &rec.week_before(today));
        assert_eq!(key(&rec, 20_456), [(20_455, 1), (20_454, 2)]);
        // A late request of a day of the week changes it.
        rec.observe(&snap(day(20_456), &[("f", day(20_455) + 5.0)]))
            .unwrap();
        let built = key(&rec, 20_456);
        assert_eq!(built, [(20_455, 2), (20_454, 2)]);
        // Today's requests leave it as it is, and so does the request they drop from the week.
        rec.observe(&snap(day(20_456) + 60.0, &[("d", day(20_456))]))
            .unwrap();
        assert_eq!(rec.day_size(20_454), (1, 1));
        assert_eq!(key(&rec, 20_456), built);
        // The next day changes it: today joins the week.
        assert_eq!(key(&rec, 20_457), [(20_456, 1), (20_455, 2), (20_454, 2)]);
    }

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
