//! The map page (`GET /ui`) and the state it polls (`GET /v1/map`): the service area's cells
//! with `V_t`, `R_t` so far and the latest advice per cell, over the road network's nodes (or
//! the recent request origins), the latest advice with their fates, and the live shadow days.
//! Read-only and without a token: it shows the aggregates, not the snapshots or anything a
//! token protects. The page is one file, no external script, style, tile or font (it works
//! offline and behind a firewall).

use super::App;
use super::delivery::RecentAdvice;
use serde::Serialize;

/// The page itself.
pub const PAGE: &str = include_str!("map.html");

/// Background points sent at most (a sample of the network's nodes or the recent origins).
pub const MAX_POINTS: usize = 2_000;

#[derive(Debug, Serialize)]
pub struct MapState {
    /// Unix time of the latest snapshot (`null` before the first).
    pub time: Option<f64>,
    pub interval_s: u64,
    pub paused: bool,
    /// Per cell, row-major from the south-west: free vehicles of the latest snapshot.
    pub free_vehicles: Vec<u32>,
    /// Per cell: distinct requests seen waiting so far in the current interval.
    pub requests: Vec<u32>,
    /// The latest interval's advice.
    pub advice: Option<MapAdvice>,
    /// The latest advice with their fates, oldest first.
    pub timeline: Vec<RecentAdvice>,
    /// Finished live shadow days, oldest first.
    pub shadow_days: Vec<ShadowDay>,
    /// `[lat, lon]` of the road network's nodes (`network` set) or of the last interval's
    /// request origins: where vehicles can drive, or where riders were.
    pub points: Vec<[f64; 2]>,
    /// What `points` are: `network`, `origins` or `none`.
    pub points_are: &'static str,
}

#[derive(Debug, Serialize)]
pub struct MapAdvice {
    pub advice_id: String,
    pub interval_start: f64,
    /// Per cell.
    pub counts: Vec<u32>,
    pub requests: usize,
}

#[derive(Debug, Serialize)]
pub struct ShadowDay {
    pub id: String,
    /// Mean wait of the service's objective with the policy, and without rebalancing, minutes.
    pub policy_wait_min: f64,
    pub counterfactual_wait_min: f64,
}

/// Every `k`-th item so that at most `max` remain.
fn sample<T: Copy>(items: impl ExactSizeIterator<Item = T>, max: usize) -> Vec<T> {
    let step = items.len().div_ceil(max.max(1)).max(1);
    items.step_by(step).collect()
}

impl App {
    /// What the map page shows now.
    pub fn map_state(&self) -> MapState {
        let (time, free, requests, origins) = {
            let agg = self.aggregates.lock().unwrap_or_else(|p| p.into_inner());
            let (free, requests) = agg.current();
            let origins: Vec<[f64; 2]> = agg
                .last_origins()
                .iter()
                .flatten()
                .map(|&p| {
                    let ll = self.area.to_latlon(p);
                    [ll.lat, ll.lon]
                })
                .collect();
            (
                agg.time(),
                free.as_slice().to_vec(),
                requests.as_slice().to_vec(),
                origins,
            )
        };
        let (points, points_are) = match &self.area.network {
            Some(net) => (
                sample(net.latlon().iter().map(|ll| [ll.lat, ll.lon]), MAX_POINTS),
                "network",
            ),
            None if !origins.is_empty() => (sample(origins.into_iter(), MAX_POINTS), "origins"),
            None => (Vec::new(), "none"),
        };
        let advice = self
            .latest
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .as_ref()
            .map(|a| MapAdvice {
                advice_id: a.advice_id.clone(),
                interval_start: a.interval_start,
                counts: a.counts.clone(),
                requests: a.requests.len(),
            });
        MapState {
            time,
            interval_s: self.cfg.interval_s(),
            paused: self.paused.load(std::sync::atomic::Ordering::SeqCst),
            free_vehicles: free,
            requests,
            advice,
            timeline: self.audit.recent(),
            shadow_days: self
                .shadow
                .live_days(30)
                .into_iter()
                .map(|(id, p, c)| ShadowDay {
                    id,
                    policy_wait_min: p,
                    counterfactual_wait_min: c,
                })
                .collect(),
            points,
            points_are,
        }
    }
}
