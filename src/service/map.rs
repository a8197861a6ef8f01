//! The map page (`GET /ui`), the state it polls (`GET /v1/map`) and the road network it draws
//! (`GET /v1/map/network`, sent once). Both answer with an `ETag`, and 304 without a body to an
//! ask whose `If-None-Match` names it: a page polling between snapshots gets nothing again.
//!
//! The page draws the city on `<canvas>`: the network's links as the base map (or, without a
//! network, the area's box and cells), the latest snapshot's free and occupied vehicles and
//! waiting requests as points, the cells as a light overlay (`V_t`, `R_t` and the forecast on
//! hover), and the advice as arrows between cells, width by vehicles, colour by fate. A slider
//! goes back over the latest advice ([`History`]: 96, a shadow day's from its start); the live shadow days' wait with and without
//! the policy is a small line chart.
//!
//! The moves are an estimate: each rebalancing request is given the nearest free vehicle of
//! the snapshot the advice was decided on (greedy, in the advice's order; what a
//! nearest-vehicle dispatcher does), and its empty km is the straight-line distance. The
//! operator's dispatcher may choose other vehicles; the arrows show where the advice asks
//! vehicles to be and from where they most likely come.
//!
//! Read-only and without a token: aggregates and positions, nothing a token protects. The page
//! is one file with no external script, style or font, and a `Content-Security-Policy` that
//! lets it load nothing from elsewhere but the tiles of `map_tile_url`, when configured.

use super::App;
use super::delivery::RecentAdvice;
use super::error::{ApiError, ErrorKind};
use super::state::{Advice, Area};
use crate::rebalance::Observation;
use axum::extract::{RawQuery, State};
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use rstar::RTree;
use rstar::primitives::GeomWithData;
use serde::Serialize;
use std::collections::{BTreeMap, VecDeque};
use std::sync::Arc;

/// The page itself.
pub const PAGE: &str = include_str!("map.html");

/// Background points sent at most without a network (a sample of the recent origins).
pub const MAX_POINTS: usize = 2_000;

/// Advice the map keeps for its slider: two days of half-hour intervals, a day of quarters.
pub const MAP_HISTORY: usize = 96;

/// Vehicle moves kept per advice for drawing (the first ones; the per-cell moves count all):
/// at most 32 KB an advice, 3 MB for the whole history.
pub const MAX_SEGMENTS: usize = 1_000;

/// Positions are sent to 1e-5 degrees (about a metre).
const DEGREES: f64 = 1e5;

#[derive(Debug, Serialize)]
pub struct MapState {
    /// What the area is called: the shadow scenario's name (`manhattan`), else the network
    /// file's stem, else empty.
    pub place: String,
    /// Shadow mode: the bundled simulator plays the operator.
    pub shadow: bool,
    /// Unix time of the latest snapshot (`null` before the first).
    pub time: Option<f64>,
    pub interval_s: u64,
    pub paused: bool,
    /// Per cell, row-major from the south-west: free vehicles of the latest snapshot.
    pub free_vehicles: Vec<u32>,
    /// Per cell: distinct requests seen waiting so far in the current interval.
    pub requests: Vec<u32>,
    /// Per cell: the recorded days' forecast of the current interval's requests (`null`
    /// without a recorded day, or with `forecast = false`).
    pub forecast: Option<Vec<f32>>,
    /// The latest snapshot's vehicles.
    pub vehicles: VehiclePoints,
    /// The latest snapshot's waiting requests, flat `[lat, lon, lat, lon, ...]`.
    pub waiting: Vec<f64>,
    /// The latest interval's advice.
    pub advice: Option<MapAdvice>,
    /// The kept advice ([`History`]) with an interval after `since` (all without it), oldest
    /// first.
    pub history: Vec<MapAdvice>,
    /// The first interval the history keeps (`null` when empty): a page drops what it holds
    /// from before it (a new shadow day starts afresh).
    pub history_from: Option<i64>,
    /// The latest advice with their fates, oldest first.
    pub timeline: Vec<RecentAdvice>,
    /// Finished live shadow days, oldest first.
    pub shadow_days: Vec<ShadowDay>,
    /// The road network's size (`null` without one); its geometry is `GET /v1/map/network`.
    pub network: Option<NetworkSize>,
    /// A raster tile URL template with `{z}`, `{x}`, `{y}` (`map_tile_url`), `null` if none.
    pub tile_url: Option<String>,
    /// `[lat, lon]` of the last interval's request origins without a network (sampled); empty
    /// with one (its nodes and links are `GET /v1/map/network`).
    pub points: Vec<[f64; 2]>,
    /// What `points` are: `origins` or `none`, or `network` (then at `GET /v1/map/network`).
    pub points_are: &'static str,
}

/// Vehicles as flat `[lat, lon, lat, lon, ...]` arrays, by status.
#[derive(Debug, Default, Serialize)]
pub struct VehiclePoints {
    pub free: Vec<f64>,
    pub occupied: Vec<f64>,
}

#[derive(Clone, Copy, Debug, Serialize)]
pub struct NetworkSize {
    pub nodes: usize,
    pub links: usize,
}

/// One advice as the map draws it.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct MapAdvice {
    pub advice_id: String,
    pub interval: i64,
    pub interval_start: f64,
    /// Per cell: rebalancing requests (where the advice wants vehicles).
    pub counts: Vec<u32>,
    /// Rebalancing requests in it.
    pub requests: usize,
    /// Per cell: the `V_t` and `R_t` it was decided on (empty when not known).
    pub free_vehicles: Vec<u32>,
    pub waiting_requests: Vec<u32>,
    /// Estimated moves between cells ([`moves`]); `from == to` for vehicles already in the
    /// cell the advice wants them in.
    pub moves: Vec<Move>,
    /// Each estimated move, vehicle to request, flat `[from_lat, from_lon, to_lat, to_lon,
    /// ...]` (the first [`MAX_SEGMENTS`]).
    pub segments: Vec<f64>,
    /// Requests given a vehicle by the estimate (fewer than `requests` when there were fewer
    /// free vehicles).
    pub moved: usize,
    /// The moves' straight-line km, empty (no passenger on board).
    pub empty_km: f64,
}

/// Vehicles estimated to drive empty from cell `from` to cell `to`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Move {
    pub from: u32,
    pub to: u32,
    pub vehicles: u32,
    /// Their straight-line km together.
    pub km: f64,
}

#[derive(Debug, Serialize)]
pub struct ShadowDay {
    pub id: String,
    /// Mean wait of the service's objective with the policy, and without rebalancing, minutes.
    pub policy_wait_min: f64,
    pub counterfactual_wait_min: f64,
}

/// The road network's geometry: node positions and links, sent once per page.
#[derive(Debug, Default, Serialize)]
pub struct MapNetwork {
    /// Flat `[lat, lon, lat, lon, ...]` per node.
    pub nodes: Vec<f64>,
    /// Flat `[a, b, a, b, ...]`: each link once, undirected, as node indices.
    pub links: Vec<u32>,
}

/// The latest advice as the map shows it, at most [`MAP_HISTORY`], oldest first. A new shadow
/// day starts it afresh, as it does the aggregates.
#[derive(Clone, Debug, Default)]
pub struct History {
    frames: VecDeque<MapAdvice>,
}

impl History {
    pub fn push(&mut self, frame: MapAdvice) {
        if self.frames.len() == MAP_HISTORY {
            self.frames.pop_front();
        }
        self.frames.push_back(frame);
    }

    /// The advice with an interval after `since` (all without it), oldest first.
    pub fn since(&self, since: Option<i64>) -> Vec<MapAdvice> {
        self.frames
            .iter()
            .filter(|f| since.is_none_or(|s| f.interval > s))
            .cloned()
            .collect()
    }

    pub fn first_interval(&self) -> Option<i64> {
        self.frames.front().map(|f| f.interval)
    }

    pub fn latest(&self) -> Option<&MapAdvice> {
        self.frames.back()
    }

    /// The frame of the advice `advice_id`, the newest first.
    pub fn frame_of(&self, advice_id: &str) -> Option<&MapAdvice> {
        self.frames.iter().rev().find(|f| f.advice_id == advice_id)
    }
}

/// Every `k`-th item so that at most `max` remain.
fn sample<T: Copy>(items: impl ExactSizeIterator<Item = T>, max: usize) -> Vec<T> {
    let step = items.len().div_ceil(max.max(1)).max(1);
    items.step_by(step).collect()
}

fn round(x: f64) -> f64 {
    (x * DEGREES).round() / DEGREES
}

/// The moves an advice asks for, estimated: each of `targets` (the rebalancing requests'
/// positions, in order) gets the nearest free vehicle not yet taken among `vehicles` (`(lat,
/// lon, free)`, those inside the area), by straight-line distance in the area's plane.
/// O((V + R) log V) for V vehicles and R targets.
pub fn moves(
    area: &Area,
    vehicles: &[(f32, f32, bool)],
    targets: &[super::state::Position],
) -> Estimate {
    let mut cell = Vec::new();
    let items: Vec<GeomWithData<[f64; 2], u32>> = vehicles
        .iter()
        .enumerate()
        .filter(|(_, v)| v.2)
        .filter_map(|(i, &(lat, lon, _))| {
            let p = area.to_plane(lat as f64, lon as f64);
            let c = area.grid.cell_of(p)?;
            cell.push((c.0, i));
            Some(GeomWithData::new([p.x, p.y], cell.len() as u32 - 1))
        })
        .collect();
    let mut tree = RTree::bulk_load(items);
    let mut pairs: BTreeMap<(u32, u32), (u32, f64)> = BTreeMap::new();
    let mut out = Estimate::default();
    for t in targets {
        let p = area.to_plane(t.lat, t.lon);
        let Some(to) = area.grid.cell_of(p) else {
            continue;
        };
        let Some(&nearest) = tree.nearest_neighbor([p.x, p.y]) else {
            break;
        };
        tree.remove(&nearest);
        let [x, y] = *nearest.geom();
        let d = (x - p.x).hypot(y - p.y) / 1000.0;
        let (from, i) = cell[nearest.data as usize];
        let e = pairs.entry((from, to.0)).or_default();
        e.0 += 1;
        e.1 += d;
        out.moved += 1;
        out.km += d;
        if out.segments.len() >= 4 * MAX_SEGMENTS {
            continue;
        }
        let (lat, lon, _) = vehicles[i];
        out.segments.extend([
            round(lat as f64),
            round(lon as f64),
            round(t.lat),
            round(t.lon),
        ]);
    }
    out.moves = pairs
        .into_iter()
        .map(|((from, to), (vehicles, km))| Move {
            from,
            to,
            vehicles,
            km,
        })
        .collect();
    out
}

/// What [`moves`] estimates.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Estimate {
    /// Per pair of cells, sorted by cell.
    pub moves: Vec<Move>,
    /// Each vehicle's move, flat `[from_lat, from_lon, to_lat, to_lon, ...]`, the first
    /// [`MAX_SEGMENTS`].
    pub segments: Vec<f64>,
    /// Targets given a vehicle.
    pub moved: usize,
    /// Straight-line km of all moves.
    pub km: f64,
}

impl App {
    /// Keeps an issued advice for the map, with its estimated moves from the latest
    /// snapshot's free vehicles (the snapshot it was decided on).
    pub(super) fn note_on_map(&self, obs: &Observation, advice: &Advice) {
        let vehicles = self
            .aggregates
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .positions()
            .vehicles
            .clone();
        let targets: Vec<_> = advice.requests.iter().map(|r| r.destination).collect();
        let estimate = moves(&self.area, &vehicles, &targets);
        let frame = MapAdvice {
            advice_id: advice.advice_id.clone(),
            interval: advice.interval,
            interval_start: advice.interval_start,
            counts: advice.counts.clone(),
            requests: advice.requests.len(),
            free_vehicles: obs.free_vehicles.as_slice().to_vec(),
            waiting_requests: obs.waiting_requests.as_slice().to_vec(),
            moves: estimate.moves,
            segments: estimate.segments,
            moved: estimate.moved,
            empty_km: estimate.km,
        };
        self.map_history
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .push(frame);
    }

    /// What the area is called on the page: the shadow scenario, else the network's file.
    fn place(&self) -> String {
        if let super::config::Target::Sim(name) = self.cfg.target() {
            return name.to_string();
        }
        self.cfg
            .network
            .as_ref()
            .and_then(|p| p.file_stem())
            .map(|s| s.to_string_lossy().trim_end_matches("_network").to_string())
            .unwrap_or_default()
    }

    /// What the map page shows now; `since`: only the history after that interval.
    pub fn map_state(&self, since: Option<i64>) -> MapState {
        let (time, free, requests, origins, vehicles, waiting) = {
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
            let pos = agg.positions();
            let mut vehicles = VehiclePoints::default();
            for &(lat, lon, free) in &pos.vehicles {
                let list = if free {
                    &mut vehicles.free
                } else {
                    &mut vehicles.occupied
                };
                list.extend([round(lat as f64), round(lon as f64)]);
            }
            let waiting = pos
                .requests
                .iter()
                .flat_map(|&(lat, lon)| [round(lat as f64), round(lon as f64)])
                .collect();
            (
                agg.time(),
                free.as_slice().to_vec(),
                requests.as_slice().to_vec(),
                origins,
                vehicles,
                waiting,
            )
        };
        // The latest advice before the history: its frame is kept before it becomes the latest
        // (`note_on_map`), so a poll between the two never shows it without its moves.
        let latest = self
            .latest
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .clone();
        let (history, history_from, frame) = {
            let h = self.map_history.lock().unwrap_or_else(|p| p.into_inner());
            let frame = latest
                .as_ref()
                .and_then(|a| h.frame_of(&a.advice_id).cloned());
            (h.since(since), h.first_interval(), frame)
        };
        let (points, points_are) = match &self.area.network {
            Some(_) => (Vec::new(), "network"),
            None if !origins.is_empty() => (sample(origins.into_iter(), MAX_POINTS), "origins"),
            None => (Vec::new(), "none"),
        };
        // The latest advice as the history has it; one from before the day's start without
        // its moves.
        let advice = latest.as_ref().map(|a| match frame {
            Some(f) => f,
            None => MapAdvice {
                advice_id: a.advice_id.clone(),
                interval: a.interval,
                interval_start: a.interval_start,
                counts: a.counts.clone(),
                requests: a.requests.len(),
                free_vehicles: Vec::new(),
                waiting_requests: Vec::new(),
                moves: Vec::new(),
                segments: Vec::new(),
                moved: 0,
                empty_km: 0.0,
            },
        });
        let interval_s = self.cfg.interval_s();
        let forecast = time
            .map(|t| super::state::interval_index(t, interval_s as f64))
            .and_then(|i| self.forecast(i, true))
            .map(|f| f.per_cell);
        MapState {
            place: self.place(),
            shadow: matches!(self.cfg.target(), super::config::Target::Sim(_)),
            time,
            interval_s,
            paused: self.paused.load(std::sync::atomic::Ordering::SeqCst),
            free_vehicles: free,
            requests,
            forecast,
            vehicles,
            waiting,
            advice,
            history,
            history_from,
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
            network: self.area.network.as_ref().map(|n| NetworkSize {
                nodes: n.node_count(),
                links: n.links().len(),
            }),
            tile_url: self.cfg.map_tile_url.clone(),
            points,
            points_are,
        }
    }

    /// The road network's geometry (empty without one).
    pub fn map_network(&self) -> MapNetwork {
        let Some(net) = &self.area.network else {
            return MapNetwork::default();
        };
        MapNetwork {
            nodes: net
                .latlon()
                .iter()
                .flat_map(|ll| [round(ll.lat), round(ll.lon)])
                .collect(),
            links: net.links().iter().flatten().copied().collect(),
        }
    }
}

/// What the page may load: itself and the service's JSON, inline script and style, and the
/// tiles' origin when `map_tile_url` is set.
fn content_security_policy(tile_url: Option<&str>) -> String {
    let tiles = tile_url
        .and_then(|u| {
            let rest = u.split_once("://")?.1;
            let host = rest.split('/').next()?;
            Some(format!(" {}://{host}", u.split_once("://")?.0))
        })
        .unwrap_or_default();
    format!(
        "default-src 'self'; script-src 'unsafe-inline'; style-src 'unsafe-inline'; \
         img-src 'self' data:{tiles}; connect-src 'self'; font-src 'none'; object-src 'none'; \
         base-uri 'none'; form-action 'none'"
    )
}

/// `GET /ui`: the page.
pub async fn get_page(State(app): State<Arc<App>>) -> Response {
    let csp = content_security_policy(app.cfg.map_tile_url.as_deref());
    let mut resp = (
        [
            (header::CONTENT_TYPE, "text/html; charset=utf-8"),
            (header::CACHE_CONTROL, "no-cache"),
        ],
        PAGE,
    )
        .into_response();
    if let Ok(v) = HeaderValue::from_str(&csp) {
        resp.headers_mut()
            .insert(header::CONTENT_SECURITY_POLICY, v);
    }
    resp
}

/// `GET /v1/map[?since=<interval>]`, with an `ETag`: a poll that finds nothing new (no
/// snapshot since, with `If-None-Match`) is answered 304 without a body.
///
/// # Errors
/// 422 `invalid_field` for a `since` that is not an integer, or another query parameter.
pub async fn get_state(
    State(app): State<Arc<App>>,
    RawQuery(query): RawQuery,
    headers: HeaderMap,
) -> Result<Response, ApiError> {
    let mut since = None;
    for pair in query.as_deref().unwrap_or("").split('&') {
        match pair.split_once('=') {
            None if pair.is_empty() => {}
            Some(("since", v)) => {
                since = Some(v.parse::<i64>().map_err(|_| {
                    ApiError::new(
                        ErrorKind::InvalidField,
                        format!("since must be an interval index (an integer), got {v:?}"),
                    )
                })?);
            }
            _ => {
                return Err(ApiError::new(
                    ErrorKind::InvalidField,
                    format!("unknown query parameter {pair:?}: /v1/map takes since=<interval>"),
                ));
            }
        }
    }
    let body = serde_json::to_vec(&app.map_state(since)).expect("the state serializes");
    Ok(json_with_etag(body, &headers))
}

/// `GET /v1/map/network`: the geometry, with an `ETag` so a page's later asks
/// (`If-None-Match`) get 304 without it.
pub async fn get_network(State(app): State<Arc<App>>, headers: HeaderMap) -> Response {
    let body = serde_json::to_vec(&app.map_network()).expect("numbers serialize");
    json_with_etag(body, &headers)
}

/// A JSON body with its `ETag` (the first 64 bits of its SHA-256), or 304 without it when
/// `If-None-Match` names that tag. `Cache-Control: no-cache`: a browser asks again each time,
/// with the tag.
fn json_with_etag(body: Vec<u8>, headers: &HeaderMap) -> Response {
    use sha2::Digest;
    let digest = sha2::Sha256::digest(&body);
    let hex: String = digest[..8].iter().map(|b| format!("{b:02x}")).collect();
    let etag = format!("\"{hex}\"");
    let cached = headers
        .get(header::IF_NONE_MATCH)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.split(',').any(|t| t.trim() == etag));
    let etag = HeaderValue::from_str(&etag).expect("hex is a valid header");
    let cache = HeaderValue::from_static("no-cache");
    if cached {
        return (
            StatusCode::NOT_MODIFIED,
            [(header::ETAG, etag), (header::CACHE_CONTROL, cache)],
        )
            .into_response();
    }
    (
        [
            (
                header::CONTENT_TYPE,
                HeaderValue::from_static("application/json"),
            ),
            (header::ETAG, etag),
            (header::CACHE_CONTROL, cache),
        ],
        body,
    )
        .into_response()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::service::state::Position;

    #[test]
    fn each_target_gets_the_nearest_free_vehicle_once() {
        // A 2 x 1 grid over a small box: cell 0 west, cell 1 east.
        let area = Area::new(
            crate::geom::LatLonBox::new(40.0, -74.0, 40.01, -73.98).unwrap(),
            2,
            1,
        );
        let vehicles = [
            (40.005, -73.999, true),  // west, free
            (40.005, -73.998, true),  // west, free
            (40.005, -73.981, false), // east, occupied: never moved
            (41.0, -73.99, true),     // outside the area: never moved
        ];
        let east = Position {
            lat: 40.005,
            lon: -73.982,
        };
        let west = Position {
            lat: 40.005,
            lon: -73.9985,
        };
        let e = super::moves(&area, &vehicles, &[east, east, east, west]);
        let (moves, moved, km) = (e.moves, e.moved, e.km);
        // Two free vehicles for four targets: the first two (both east) take them.
        assert_eq!(moved, 2);
        assert_eq!(
            moves
                .iter()
                .map(|m| (m.from, m.to, m.vehicles))
                .collect::<Vec<_>>(),
            vec![(0, 1, 2)]
        );
        // About 1.4 km and 1.35 km east at 40 N.
        assert!((2.5..3.0).contains(&km), "{km}");
        assert!((moves[0].km - km).abs() < 1e-9);
        // Each move from its vehicle to its target: the nearer vehicle first.
        assert_eq!(
            e.segments,
            vec![
                40.005, -73.998, 40.005, -73.982, 40.005, -73.999, 40.005, -73.982
            ]
        );
        // With enough vehicles the west target takes the one beside it: a move within cell 0.
        let e = super::moves(&area, &vehicles, &[west]);
        let (moves, moved) = (e.moves, e.moved);
        assert_eq!(moved, 1);
        assert_eq!((moves[0].from, moves[0].to), (0, 0));
        assert!(moves[0].km < 0.1, "{}", moves[0].km);
    }

    #[test]
    fn a_frame_draws_the_first_thousand_moves_and_counts_them_all() {
        let area = Area::new(
            crate::geom::LatLonBox::new(40.0, -74.0, 40.1, -73.9).unwrap(),
            5,
            5,
        );
        let n = MAX_SEGMENTS + 200;
        let vehicles: Vec<(f32, f32, bool)> = (0..n)
            .map(|i| (40.01 + 0.00005 * i as f32, -73.99, true))
            .collect();
        let targets: Vec<Position> = (0..n)
            .map(|i| Position {
                lat: 40.08 - 0.00005 * i as f64,
                lon: -73.91,
            })
            .collect();
        let e = super::moves(&area, &vehicles, &targets);
        assert_eq!(e.moved, n);
        assert_eq!(e.segments.len(), 4 * MAX_SEGMENTS);
        let moved: u32 = e.moves.iter().map(|m| m.vehicles).sum();
        assert_eq!(moved as usize, n);
    }

    #[test]
    fn the_history_keeps_the_latest_and_answers_since() {
        let frame = |interval| MapAdvice {
            advice_id: format!("a{interval}"),
            interval,
            interval_start: 0.0,
            counts: vec![],
            requests: 0,
            free_vehicles: vec![],
            waiting_requests: vec![],
            moves: vec![],
            segments: vec![],
            moved: 0,
            empty_km: 0.0,
        };
        let mut h = History::default();
        for i in 0..(MAP_HISTORY as i64 + 3) {
            h.push(frame(i));
        }
        assert_eq!(h.first_interval(), Some(3));
        assert_eq!(h.since(None).len(), MAP_HISTORY);
        let later: Vec<i64> = h.since(Some(96)).iter().map(|f| f.interval).collect();
        assert_eq!(later, vec![97, 98]);
        assert_eq!(h.latest().map(|f| f.interval), Some(98));
        // An advice's frame by its id, the latest or not; none once it has left the history.
        assert_eq!(h.frame_of("a97").map(|f| f.interval), Some(97));
        assert_eq!(h.frame_of("a98").map(|f| f.interval), Some(98));
        assert!(h.frame_of("a2").is_none());
    }

    #[test]
    fn an_ask_naming_the_bodys_etag_gets_304_without_it() {
        let body = br#"{"nodes":[],"links":[]}"#.to_vec();
        let first = json_with_etag(body.clone(), &HeaderMap::new());
        assert_eq!(first.status(), StatusCode::OK);
        let etag = first.headers()[header::ETAG].clone();
        let mut ask = HeaderMap::new();
        ask.insert(header::IF_NONE_MATCH, etag.clone());
        let again = json_with_etag(body, &ask);
        assert_eq!(again.status(), StatusCode::NOT_MODIFIED);
        assert_eq!(again.headers()[header::ETAG], etag);
        // Another body, another tag: answered in full.
        let changed = json_with_etag(b"{}".to_vec(), &ask);
        assert_eq!(changed.status(), StatusCode::OK);
    }

    #[test]
    fn a_tile_url_is_an_http_template_with_z_x_and_y() {
        use crate::service::config::Config;
        let with = |u: &str| Config {
            map_tile_url: Some(u.into()),
            ..Config::default()
        };
        assert!(
            with("https://tiles.example.org/{z}/{x}/{y}.png")
                .validate()
                .is_ok()
        );
        for bad in [
            "https://tiles.example.org/{z}/{x}.png",
            "file:///{z}/{x}/{y}.png",
        ] {
            let err = with(bad).validate().unwrap_err().to_string();
            assert!(err.contains("map_tile_url"), "{bad}: {err}");
        }
    }

    #[test]
    fn the_page_may_load_the_tiles_origin_only_when_configured() {
        let none = content_security_policy(None);
        assert!(none.contains("img-src 'self' data:;"), "{none}");
        let tiles = content_security_policy(Some("https://tiles.example.org/{z}/{x}/{y}.png"));
        assert!(
            tiles.contains("img-src 'self' data: https://tiles.example.org;"),
            "{tiles}"
        );
    }
}
