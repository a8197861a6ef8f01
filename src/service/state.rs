//! What the service keeps between snapshots, as training defined it: `V_t` (free vehicles per
//! cell in the latest snapshot) and `R_t` (distinct requests seen waiting per cell over the
//! current rebalance interval), plus the advice computation. Plain synchronous code: the HTTP
//! layer holds a lock around it only for the duration of one call.

use super::error::{ApiError, ErrorKind};
use crate::demand::DAY_S;
use crate::geom::{BBox, LatLon, LatLonBox, Point, Projection};
use crate::grid::{CellId, CountGrid, Grid, Snapper};
use crate::network::RoadNetwork;
use crate::policy::OnnxPolicy;
use crate::rebalance::Observation;
use crate::rng::SimRng;
use compact_str::CompactString;
use rand::{RngExt, SeedableRng};
use serde::{Deserialize, Serialize};
/// Hash sets of ids: foldhash (seeded per process), faster than the standard library's SipHash
/// on short keys; a 10,000-vehicle snapshot hashes 11,000 ids to validate.
type HashSet<T> = std::collections::HashSet<T, foldhash::fast::RandomState>;
use hashbrown::HashTable;
use std::hash::BuildHasher;

/// How far outside the box (degrees, ~1 cm) a point still counts as inside.
pub const EDGE_TOLERANCE_DEG: f64 = 1e-7;

/// The service area: the grid over a WGS84 box (an equirectangular plane around its centre,
/// the same projection the scenarios use, so cells are equal slices of latitude and longitude).
#[derive(Clone, Debug)]
pub struct Area {
    pub grid: Grid,
    pub projection: Projection,
    pub bbox: LatLonBox,
    /// The operator's road network (`network` in the config): advice points snap to its nodes.
    pub network: Option<std::sync::Arc<AreaNetwork>>,
    /// How fast vehicles drive per hour of the day, m/s: the network's hourly mean speeds, or
    /// `speed_kmh` without one. What a cell takes to drive (the observation's `cell_minutes`).
    pub speed_mps: [f64; 24],
    /// A cell's side, metres, for `cell_minutes`: the grid's; a shadow run sets the scenario
    /// grid's, so the policy sees the number the simulator shows it, to the bit.
    pub cell_side_m: f64,
}

/// An operator's road network in the area's plane: its nodes' positions for `G^-1`'s snapping.
pub struct AreaNetwork {
    snapper: Snapper,
    latlon: Vec<LatLon>,
    /// The links as undirected node pairs `(a, b)`, `a < b`, each once: what the map draws.
    links: Vec<[u32; 2]>,
    /// The network's mean speed at each hour of the day, m/s.
    speed_mps: [f64; 24],
    /// The network itself, for the replays of `rebalancer = "auto"`.
    road: std::sync::Arc<RoadNetwork>,
}

impl std::fmt::Debug for AreaNetwork {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "AreaNetwork({} nodes)", self.latlon.len())
    }
}

impl AreaNetwork {
    /// The nodes of `network` (WGS84 through its projection), in `area`'s plane.
    ///
    /// # Errors
    /// A network in metres without a projection, or one with no node inside the area.
    pub fn new(network: std::sync::Arc<RoadNetwork>, area: &Area) -> Result<Self, String> {
        let proj = network
            .projection()
            .ok_or("the network has no WGS84 coordinates (it was made in metres)")?;
        let latlon: Vec<LatLon> = network
            .points()
            .iter()
            .map(|&p| proj.unproject(p))
            .collect();
        let points: Vec<Point> = latlon
            .iter()
            .map(|&ll| area.projection.project(ll))
            .collect();
        let inside = points
            .iter()
            .filter(|&&p| area.grid.cell_of(p).is_some())
            .count();
        if inside == 0 {
            return Err(format!(
                "none of its {} nodes is inside the service area {}",
                points.len(),
                area.bbox
            ));
        }
        let mut links: Vec<[u32; 2]> = (0..network.edge_count())
            .map(|e| {
                let (a, b) = network.edge_endpoints(crate::network::EdgeId(e as u32));
                [a.0.min(b.0), a.0.max(b.0)]
            })
            .filter(|[a, b]| a != b)
            .collect();
        links.sort_unstable();
        links.dedup();
        Ok(Self {
            snapper: Snapper::from_points(area.grid, points),
            latlon,
            links,
            speed_mps: network.hourly_mean_speeds_mps(),
            road: network,
        })
    }

    /// The road network.
    pub fn road(&self) -> &std::sync::Arc<RoadNetwork> {
        &self.road
    }

    pub fn node_count(&self) -> usize {
        self.latlon.len()
    }

    /// The nodes' positions.
    pub fn latlon(&self) -> &[LatLon] {
        &self.latlon
    }

    /// The links (street segments) as undirected node pairs, each once, sorted.
    pub fn links(&self) -> &[[u32; 2]] {
        &self.links
    }

    /// Nodes inside cell `c`.
    pub fn nodes_in(&self, c: CellId) -> usize {
        self.snapper.nodes_in(c).len()
    }

    /// The node for a point drawn in cell `c`: the nearest inside the cell, the nearest
    /// anywhere when the cell has none (a river, a park).
    pub fn snap(&self, c: CellId, p: Point) -> LatLon {
        self.latlon[self.snapper.snap(c, p).idx()]
    }
}

impl Area {
    pub fn new(bbox: LatLonBox, nx: usize, ny: usize) -> Self {
        let projection = Projection::new(bbox.center());
        let lo = projection.project(bbox.min());
        let hi = projection.project(bbox.max());
        let grid = Grid::new(nx, ny, BBox::new(lo, hi)).expect("a validated, non-empty box");
        Self {
            cell_side_m: grid.cell_side_m(),
            grid,
            projection,
            bbox,
            network: None,
            speed_mps: [super::config::DEFAULT_SPEED_KMH / 3.6; 24],
        }
    }

    /// The same area with advice snapped to `network`'s nodes, driven at its speeds.
    pub fn with_network(mut self, network: AreaNetwork) -> Self {
        self.speed_mps = network.speed_mps;
        self.network = Some(std::sync::Arc::new(network));
        self
    }

    /// The same area driven at `kmh` at every hour.
    pub fn with_speed_kmh(mut self, kmh: f64) -> Self {
        self.speed_mps = [kmh / 3.6; 24];
        self
    }

    /// Minutes to drive one cell at local minute-of-day `minute`'s hour
    /// ([`crate::rebalance::cell_minutes`]).
    pub fn cell_minutes(&self, minute: u32) -> f32 {
        let hour = (minute / 60 % 24) as usize;
        crate::rebalance::side_minutes(self.cell_side_m, self.speed_mps[hour])
    }

    /// The grid's cells as a GeoJSON `FeatureCollection` of WGS84 polygons (each cell's corners
    /// unprojected, counter-clockwise from the south-west), with properties `cell` (the index
    /// the observation and advice use), `ix` and `iy`.
    pub fn cells_geojson(&self) -> serde_json::Value {
        let features: Vec<serde_json::Value> = (0..self.grid.cell_count())
            .map(|c| {
                let id = CellId(c as u32);
                let b = self.grid.cell_bounds(id);
                let ring: Vec<[f64; 2]> = [
                    (b.min.x, b.min.y),
                    (b.max.x, b.min.y),
                    (b.max.x, b.max.y),
                    (b.min.x, b.max.y),
                    (b.min.x, b.min.y),
                ]
                .iter()
                .map(|&(x, y)| {
                    let ll = self.projection.unproject(crate::geom::Point::new(x, y));
                    [ll.lon, ll.lat]
                })
                .collect();
                let (ix, iy) = self.grid.coords(id);
                serde_json::json!({
                    "type": "Feature",
                    "properties": {"cell": c, "ix": ix, "iy": iy},
                    "geometry": {"type": "Polygon", "coordinates": [ring]},
                })
            })
            .collect();
        serde_json::json!({"type": "FeatureCollection", "features": features})
    }

    /// The cell of a position, `None` outside the area.
    pub fn cell_of(&self, lat: f64, lon: f64) -> Option<CellId> {
        self.grid
            .cell_of(self.projection.project(LatLon { lat, lon }))
    }

    pub fn to_latlon(&self, p: Point) -> LatLon {
        self.projection.unproject(p)
    }

    pub fn to_plane(&self, lat: f64, lon: f64) -> Point {
        self.projection.project(LatLon { lat, lon })
    }

    /// The origins of a snapshot's waiting requests per cell (at most [`ORIGINS_PER_CELL`]
    /// each): where on-demand advice puts its points without a road network.
    pub fn origins_of(&self, s: &Snapshot) -> Vec<Vec<Point>> {
        let mut out = vec![Vec::new(); self.grid.cell_count()];
        for r in &s.requests {
            let p = self.to_plane(r.lat, r.lon);
            if let Some(c) = self.grid.cell_of(p)
                && out[c.idx()].len() < ORIGINS_PER_CELL
            {
                out[c.idx()].push(p);
            }
        }
        out
    }
}

/// A vehicle's status in a snapshot: the simulator's own (`free`, `to_pickup`, `occupied`,
/// `rebalancing`); only `free` vehicles count in `V_t`.
pub use crate::sim::VehicleStatus;

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Vehicle {
    pub id: CompactString,
    pub lat: f64,
    pub lon: f64,
    pub status: VehicleStatus,
    pub capacity: u8,
    /// Where a busy vehicle becomes free (its last drop-off, or where it repositions to), when
    /// the operator shares it: `rebalancer = "rl-lookahead"` runs the day on from the fleet as
    /// it is, and needs it of every busy vehicle. A free vehicle's is ignored.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub free_at: Option<Position>,
    /// When it becomes free there, Unix seconds (the operator's estimate); without it, the road
    /// network's drive from where it is.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub free_at_time: Option<f64>,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct WaitingRequest {
    pub id: CompactString,
    pub lat: f64,
    pub lon: f64,
    pub passengers: u8,
    /// Unix seconds.
    pub requested_at: f64,
    /// Where the rider goes, when the operator shares it: recorded demand needs it to be
    /// replayed (`POST /v1/shadow/runs` with `demand: recorded`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub destination: Option<Position>,
}

/// One fleet snapshot: every vehicle and every request waiting for assignment, at `time`.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Snapshot {
    /// Unix seconds.
    pub time: f64,
    pub vehicles: Vec<Vehicle>,
    #[serde(default)]
    pub requests: Vec<WaitingRequest>,
}

/// Takes a waiting request stamped later than its snapshot (the operator's clocks disagree by
/// a little) as requested at the snapshot's time, so one skewed clock cannot lose a whole
/// snapshot; returns how many were (`fleetrl_requests_from_the_future_total`).
pub fn clamp_future_requests(s: &mut Snapshot) -> usize {
    let mut n = 0;
    for r in &mut s.requests {
        // A non-finite stamp is left for validation to refuse.
        if r.requested_at.is_finite() && r.requested_at > s.time {
            r.requested_at = s.time;
            n += 1;
        }
    }
    n
}

/// Why a snapshot was refused; `kind` is stable, `message` for people.
#[derive(Clone, Debug, PartialEq)]
pub struct Refusal {
    pub kind: ErrorKind,
    pub message: String,
}

fn refuse(kind: ErrorKind, message: String) -> Refusal {
    Refusal { kind, message }
}

/// A refusal is answered with its kind's status.
impl From<Refusal> for ApiError {
    fn from(r: Refusal) -> Self {
        ApiError::new(r.kind, r.message)
    }
}

/// Longest vehicle or request id, bytes.
pub const MAX_ID_CHARS: usize = 128;

/// Latest snapshot time accepted: 9999-12-31T23:59:59Z.
pub const MAX_TIME: f64 = 253_402_300_799.0;

/// Limits a snapshot must respect.
#[derive(Clone, Copy, Debug)]
pub struct Limits {
    pub max_vehicles: usize,
    pub max_requests: usize,
}

/// Checks everything about a snapshot that does not depend on the service's state.
///
/// # Errors
/// `snapshot_too_large`, `invalid_time`, `invalid_coordinates`, `invalid_field`,
/// `duplicate_id`.
pub fn validate(s: &Snapshot, limits: Limits) -> Result<(), Refusal> {
    if s.vehicles.len() > limits.max_vehicles || s.requests.len() > limits.max_requests {
        return Err(refuse(
            ErrorKind::SnapshotTooLarge,
            format!(
                "{} vehicles and {} requests; the limits are {} and {}",
                s.vehicles.len(),
                s.requests.len(),
                limits.max_vehicles,
                limits.max_requests
            ),
        ));
    }
    if !(s.time.is_finite() && (0.0..=MAX_TIME).contains(&s.time)) {
        return Err(refuse(
            ErrorKind::InvalidTime,
            format!(
                "time must be Unix seconds (before the year 10000; milliseconds instead of seconds?), got {}",
                s.time
            ),
        ));
    }
    let coords = |what: &str, id: &str, lat: f64, lon: f64| {
        if lat.is_finite() && lon.is_finite() && lat.abs() <= 90.0 && lon.abs() <= 180.0 {
            Ok(())
        } else {
            Err(refuse(
                ErrorKind::InvalidCoordinates,
                format!("{what} {id:?}: ({lat}, {lon}) is not a WGS84 position"),
            ))
        }
    };
    // Ids: 1 to MAX_ID_CHARS characters (as the spec's maxLength counts), each once per
    // snapshot. The byte test first: 4 bytes per character at most.
    // The ids seen so far are kept as indices (4 bytes a slot, not a 16-byte `&str`): the
    // table of a 10,000-vehicle snapshot stays small enough for the cache, where inserting
    // into a set of `&str` was a fifth of ingesting it (`perf`).
    fn unique<'a>(
        what: &str,
        i: usize,
        id: &str,
        id_of: impl Fn(usize) -> &'a str,
        seen: &mut HashTable<u32>,
        hasher: &foldhash::fast::RandomState,
    ) -> Result<(), Refusal> {
        let too_long = id.len() > MAX_ID_CHARS && id.chars().count() > MAX_ID_CHARS;
        if id.is_empty() || too_long {
            return Err(refuse(
                ErrorKind::InvalidField,
                format!(
                    "a {what} id must be 1 to {MAX_ID_CHARS} characters, got {}",
                    id.chars().count()
                ),
            ));
        }
        let hash = |id: &str| hasher.hash_one(id);
        match seen.entry(
            hash(id),
            |&j| id_of(j as usize) == id,
            |&j| hash(id_of(j as usize)),
        ) {
            hashbrown::hash_table::Entry::Occupied(_) => Err(refuse(
                ErrorKind::DuplicateId,
                format!("{what} id {id:?} appears more than once"),
            )),
            hashbrown::hash_table::Entry::Vacant(slot) => {
                slot.insert(i as u32);
                Ok(())
            }
        }
    }
    // Randomly seeded, as std's sets are, so ids cannot be chosen to collide.
    let hasher = foldhash::fast::RandomState::default();
    let mut ids = HashTable::with_capacity(s.vehicles.len());
    for (i, v) in s.vehicles.iter().enumerate() {
        unique(
            "vehicle",
            i,
            &v.id,
            |j| &s.vehicles[j].id,
            &mut ids,
            &hasher,
        )?;
        coords("vehicle", &v.id, v.lat, v.lon)?;
        if v.capacity == 0 {
            return Err(refuse(
                ErrorKind::InvalidField,
                format!("vehicle {:?}: capacity must be at least 1", v.id),
            ));
        }
        if let Some(p) = v.free_at {
            coords("free_at of vehicle", &v.id, p.lat, p.lon)?;
        }
        if let Some(t) = v.free_at_time
            && !(t.is_finite() && (0.0..=MAX_TIME).contains(&t))
        {
            return Err(refuse(
                ErrorKind::InvalidTime,
                format!("vehicle {:?}: free_at_time {t} must be Unix seconds", v.id),
            ));
        }
    }
    let mut ids = HashTable::with_capacity(s.requests.len());
    for (i, r) in s.requests.iter().enumerate() {
        unique(
            "request",
            i,
            &r.id,
            |j| &s.requests[j].id,
            &mut ids,
            &hasher,
        )?;
        coords("request", &r.id, r.lat, r.lon)?;
        if let Some(d) = r.destination {
            coords("request destination of", &r.id, d.lat, d.lon)?;
        }
        if r.passengers == 0 {
            return Err(refuse(
                ErrorKind::InvalidField,
                format!("request {:?}: passengers must be at least 1", r.id),
            ));
        }
        if !(r.requested_at.is_finite() && r.requested_at >= 0.0) {
            return Err(refuse(
                ErrorKind::InvalidTime,
                format!(
                    "request {:?}: requested_at {} must be Unix seconds",
                    r.id, r.requested_at
                ),
            ));
        }
    }
    Ok(())
}

/// `V_t` of a snapshot, and how many of its vehicles are outside the area.
fn free_vehicles(s: &Snapshot, area: &Area) -> (CountGrid, usize) {
    let mut free = area.grid.zeros();
    let mut outside = 0;
    for v in &s.vehicles {
        match area.cell_of(v.lat, v.lon) {
            Some(c) if v.status == VehicleStatus::Free => free.add(c, 1),
            Some(_) => {}
            None => outside += 1,
        }
    }
    (free, outside)
}

/// What ingesting one snapshot did.
#[derive(Clone, Debug, Serialize)]
pub struct Ingested {
    /// Index of the rebalance interval the snapshot falls in (Unix time / interval).
    pub interval: i64,
    pub free_vehicles: u64,
    /// Distinct requests seen waiting so far in this interval (`R_t` in the making).
    pub interval_requests: u64,
    /// Vehicles and requests outside the service area (not counted).
    pub outside_area: usize,
}

/// `V_t` and `R_t` as training defined them (see `fleetrl::sim`).
#[derive(Clone, Debug)]
pub struct Aggregates {
    /// Whether a snapshot's own time closes intervals (the snapshot clock); with the wall clock
    /// only [`Aggregates::observe_at`] does.
    by_snapshot_time: bool,
    interval_s: f64,
    utc_offset_s: f64,
    interval: Option<i64>,
    time: Option<f64>,
    free: CountGrid,
    fleet: u32,
    seen: HashSet<CompactString>,
    requests: CountGrid,
    /// Origins of the requests first seen this interval, per cell (at most
    /// [`ORIGINS_PER_CELL`] each), and those of the last closed interval: where `G^-1` puts
    /// advice without a road network.
    origins: Vec<Vec<Point>>,
    last_origins: Vec<Vec<Point>>,
    /// Whether the first snapshot decides for its own interval (a service that starts, or
    /// restarts, mid-day), from what it has: its free vehicles and its waiting requests.
    decide_first: bool,
    /// The latest snapshot's vehicles and waiting requests where they are: what the map draws.
    positions: Positions,
}

/// Where the latest snapshot's vehicles and waiting requests are, compactly (`f32` degrees,
/// under a metre): 9 bytes a vehicle, about 90 KB for 10,000.
#[derive(Clone, Debug, Default)]
pub struct Positions {
    /// `(lat, lon, free)` per vehicle, in the snapshot's order.
    pub vehicles: Vec<(f32, f32, bool)>,
    /// `(lat, lon)` per waiting request.
    pub requests: Vec<(f32, f32)>,
}

/// Request origins kept per cell and interval for placing advice.
pub const ORIGINS_PER_CELL: usize = 256;

impl Aggregates {
    pub fn new(area: &Area, interval_s: u64, utc_offset_min: i32) -> Self {
        Self {
            by_snapshot_time: true,
            interval_s: interval_s as f64,
            utc_offset_s: utc_offset_min as f64 * 60.0,
            interval: None,
            time: None,
            free: area.grid.zeros(),
            fleet: 0,
            seen: HashSet::default(),
            requests: area.grid.zeros(),
            origins: vec![Vec::new(); area.grid.cell_count()],
            last_origins: vec![Vec::new(); area.grid.cell_count()],
            decide_first: false,
            positions: Positions::default(),
        }
    }

    /// The first snapshot decides for its own interval, from its free vehicles and its waiting
    /// requests (a service that starts, or restarts, mid-day has no interval to close). Shadow
    /// days start afresh without it: their first decision is the simulator's.
    pub fn deciding_first(mut self) -> Self {
        self.decide_first = true;
        self
    }

    /// `V_t` of the latest snapshot and `R_t` so far this interval, per cell.
    pub fn current(&self) -> (&CountGrid, &CountGrid) {
        (&self.free, &self.requests)
    }

    /// Where the latest snapshot's vehicles and waiting requests are.
    pub fn positions(&self) -> &Positions {
        &self.positions
    }

    /// Origins of the requests of the last closed interval, per cell.
    pub fn last_origins(&self) -> &[Vec<Point>] {
        &self.last_origins
    }

    /// Intervals close only when the wall clock says so ([`Aggregates::observe_at`]): a
    /// snapshot stamped just past a boundary that arrives before the tick adds to the interval
    /// that is ending, and one stamped just before it that arrives after adds to the new one.
    pub fn wall_clock(mut self) -> Self {
        self.by_snapshot_time = false;
        self
    }

    /// Time of the latest snapshot.
    pub fn time(&self) -> Option<f64> {
        self.time
    }

    /// Adds a validated snapshot. When it is the first of a new interval, first returns the
    /// observation that closes the previous one: `V_t` of this snapshot, `R_t` of the interval
    /// that ended, `t` the boundary (the decision the snapshot clock takes). With
    /// [`Aggregates::deciding_first`], the very first snapshot returns one too: `V_t` and its
    /// waiting requests as `R_t`, `t` its interval's start.
    ///
    /// # Errors
    /// `stale_snapshot` for a snapshot older than the latest one.
    pub fn ingest(
        &mut self,
        s: &Snapshot,
        area: &Area,
    ) -> Result<(Ingested, Option<Observation>), Refusal> {
        if let Some(t) = self.time
            && s.time < t
        {
            return Err(refuse(
                ErrorKind::StaleSnapshot,
                format!("time {} is older than the latest snapshot's ({t})", s.time),
            ));
        }
        let interval = interval_index(s.time, self.interval_s);
        let (free, mut outside) = free_vehicles(s, area);
        self.free = free;
        self.fleet = s.vehicles.len() as u32;
        self.time = Some(s.time);
        self.positions.vehicles.clear();
        self.positions.vehicles.extend(
            s.vehicles
                .iter()
                .map(|v| (v.lat as f32, v.lon as f32, v.status == VehicleStatus::Free)),
        );
        self.positions.requests.clear();
        self.positions
            .requests
            .extend(s.requests.iter().map(|r| (r.lat as f32, r.lon as f32)));
        let mut closed = None;
        let first = self.by_snapshot_time && self.decide_first && self.interval.is_none();
        if self.by_snapshot_time {
            if self.interval.is_some_and(|k| interval > k) {
                closed = Some(self.observe_at(interval, area));
            }
            self.interval = Some(interval);
        }
        for r in &s.requests {
            match area.cell_of(r.lat, r.lon) {
                Some(c) => {
                    if !self.seen.contains(r.id.as_str()) {
                        self.seen.insert(r.id.clone());
                        self.requests.add(c, 1);
                        let cell = &mut self.origins[c.idx()];
                        if cell.len() < ORIGINS_PER_CELL {
                            cell.push(area.to_plane(r.lat, r.lon));
                        }
                    }
                }
                None => outside += 1,
            }
        }
        if first {
            self.last_origins = self.origins.clone();
            closed = Some(observation(
                interval as f64 * self.interval_s + self.utc_offset_s,
                self.free.clone(),
                self.requests.clone(),
                self.fleet,
                area,
            ));
        }
        Ok((
            Ingested {
                interval,
                free_vehicles: self.free.total(),
                interval_requests: self.requests.total(),
                outside_area: outside,
            },
            closed,
        ))
    }

    /// The observation at the start of interval `interval` from the latest snapshot, and a
    /// fresh `R_t` for the interval that starts (the wall clock's decision).
    pub fn observe_at(&mut self, interval: i64, area: &Area) -> Observation {
        let empty = CountGrid::zeros(self.requests.nx(), self.requests.ny());
        let requests = std::mem::replace(&mut self.requests, empty);
        self.seen.clear();
        let fresh = vec![Vec::new(); self.origins.len()];
        self.last_origins = std::mem::replace(&mut self.origins, fresh);
        self.interval = Some(interval);
        observation(
            interval as f64 * self.interval_s + self.utc_offset_s,
            self.free.clone(),
            requests,
            self.fleet,
            area,
        )
    }
}

/// The observation of one snapshot on its own (on-demand advice): `V_t` and its waiting
/// requests as `R_t`, the time of day of its `time`.
pub fn observe_snapshot(s: &Snapshot, area: &Area, utc_offset_min: i32) -> (Observation, usize) {
    let (free, mut outside) = free_vehicles(s, area);
    let mut requests = area.grid.zeros();
    for r in &s.requests {
        match area.cell_of(r.lat, r.lon) {
            Some(c) => requests.add(c, 1),
            None => outside += 1,
        }
    }
    let local = s.time + utc_offset_min as f64 * 60.0;
    let fleet = s.vehicles.len() as u32;
    (observation(local, free, requests, fleet, area), outside)
}

/// The policy's observation at local Unix time `local_s` (its time of day is what counts), with
/// the minutes to drive one of `area`'s cells at that hour.
fn observation(
    local_s: f64,
    free: CountGrid,
    requests: CountGrid,
    fleet: u32,
    area: &Area,
) -> Observation {
    let of_day = local_s.rem_euclid(DAY_S);
    let minute = (of_day / 60.0) as u32;
    Observation {
        minute,
        time_of_day: (of_day / DAY_S) as f32,
        free_vehicles: free,
        waiting_requests: requests,
        fleet_size: fleet,
        interval_wait_cost: 0.0,
        interval_pickup_cost: 0.0,
        interval_empty_km: 0.0,
        forecast: None,
        cell_minutes: area.cell_minutes(minute),
        diverting: false,
        one_way: None,
    }
}

/// The rebalance interval a Unix time falls in: `floor(time / interval_s)`.
pub fn interval_index(time: f64, interval_s: f64) -> i64 {
    (time / interval_s).floor() as i64
}

/// A position.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Position {
    pub lat: f64,
    pub lon: f64,
}

/// One rebalancing request for the operator's dispatcher: no passengers, origin = destination.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RebalancingRequest {
    pub id: String,
    pub origin: Position,
    pub destination: Position,
    pub passengers: u8,
}

/// The advice of one interval.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Advice {
    /// Also the delivery's `Idempotency-Key`.
    pub advice_id: String,
    pub interval: i64,
    /// Unix seconds; the advice is stale from `expires_at` on.
    pub interval_start: f64,
    pub expires_at: f64,
    pub free_vehicles: u64,
    /// Per-cell counts, row-major from the south-west cell.
    pub counts: Vec<u32>,
    pub requests: Vec<RebalancingRequest>,
    /// The [`ModelInfo::model_id`](crate::policy::onnx::ModelInfo::model_id) of the model that
    /// gave it (`policy.onnx@3f9a0c1d2e4b`), or the rebalancer's name when a heuristic did.
    pub model: String,
    /// What decided it: `rl`, `plus-one`, `t-sar`, `mcf` or `none`
    /// ([`crate::service::config::Rebalancer`]).
    pub rebalancer: String,
    /// Whether its requests may outnumber the free vehicles and stand through the interval,
    /// for the vehicles that free up to take ([`crate::policy::standing_requests`]: under
    /// `divert_rebalancing`, or for the policy where the recorded days' trips run one way);
    /// false: at most the free vehicles, each served the minute it is issued.
    pub standing: bool,
}

/// How advice is made from a decision.
#[derive(Clone, Copy, Debug)]
pub struct AdviceRules {
    /// Cap on requests, as a fraction of free vehicles.
    pub max_fraction: f64,
    /// Seed of G^-1's positions (mixed with the interval index).
    pub seed: u64,
    pub interval_s: u64,
}

/// Runs the policy on `obs`, caps the total at `max_fraction` of the free vehicles (where its
/// requests may stand, of the expected requests where they are more: [`advice_from`]), and
/// disaggregates (G^-1, seeded by `seed` and the interval) into rebalancing requests. Each
/// point is drawn uniformly in its cell and then, with a road network, snapped to its nearest
/// node in the cell (as the simulator does); without one it is the origin of a random recent
/// request of the cell (`origins`, per cell: where riders were), uniform where there was none.
///
/// # Errors
/// The policy's inference error.
pub fn advise(
    policy: &OnnxPolicy,
    obs: &Observation,
    area: &Area,
    rules: AdviceRules,
    advice_id: String,
    interval: i64,
    origins: &[Vec<Point>],
) -> Result<Advice, crate::policy::onnx::Error> {
    let counts = policy.decide(obs)?;
    let decided = Decided {
        counts,
        expected: policy.layout().expected_requests(obs),
        standing: crate::policy::standing_requests(obs),
        model: policy.info().model_id.clone(),
        rebalancer: "rl",
    };
    Ok(advice_from(
        decided, obs, area, rules, advice_id, interval, origins,
    ))
}

/// A decision's per-cell counts and what made them.
pub struct Decided {
    pub counts: CountGrid,
    /// The requests it expects in the interval (its forecast's total; `R_t`'s where it reads
    /// none): where its requests may stand (`standing`), `max_fraction` caps a fraction of
    /// these where they are more than the free vehicles ([`crate::policy::request_ceiling`]).
    pub expected: f64,
    /// Its requests may outnumber the free vehicles, up to `expected`: the operator's
    /// dispatcher diverts rebalancing vehicles, or the policy's forecast is one-way
    /// ([`crate::policy::standing_requests`]).
    pub standing: bool,
    /// The model id, or the rebalancer's name.
    pub model: String,
    pub rebalancer: &'static str,
}

/// The advice of a decision: its counts capped at `max_fraction` of the free vehicles (where
/// its requests may stand, of the decision's expected requests where they are more: what the
/// policy's decoder may ask for, [`crate::policy::request_ceiling`]) and
/// disaggregated (G^-1, seeded by `seed` and the interval) into rebalancing requests, as
/// [`advise`] describes.
pub fn advice_from(
    decided: Decided,
    obs: &Observation,
    area: &Area,
    rules: AdviceRules,
    advice_id: String,
    interval: i64,
    origins: &[Vec<Point>],
) -> Advice {
    let AdviceRules {
        max_fraction,
        seed,
        interval_s,
    } = rules;
    let mut counts = decided.counts;
    let free = obs.free_vehicles.total();
    let base = crate::policy::request_ceiling(free, decided.expected, decided.standing);
    let cap = (max_fraction * base as f64).floor() as u64;
    if counts.total() > cap {
        counts = counts.scaled(cap as f64 / counts.total() as f64);
    }
    let mut rng =
        SimRng::seed_from_u64(seed ^ (interval as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15));
    let points = area
        .grid
        .disaggregate(&counts, &mut rng)
        .expect("counts come from this grid");
    let requests = points
        .into_iter()
        .enumerate()
        .map(|(i, (c, p))| {
            let ll = match (&area.network, origins.get(c.idx())) {
                (Some(net), _) => net.snap(c, p),
                (None, Some(seen)) if !seen.is_empty() => {
                    area.to_latlon(seen[rng.random_range(0..seen.len())])
                }
                _ => area.to_latlon(p),
            };
            let pos = Position {
                lat: ll.lat,
                lon: ll.lon,
            };
            RebalancingRequest {
                id: format!("{advice_id}-{i}"),
                origin: pos,
                destination: pos,
                passengers: 0,
            }
        })
        .collect();
    let start = interval as f64 * interval_s as f64;
    Advice {
        advice_id,
        interval,
        interval_start: start,
        expires_at: start + interval_s as f64,
        free_vehicles: free,
        counts: counts.as_slice().to_vec(),
        requests,
        model: decided.model,
        rebalancer: decided.rebalancer.to_string(),
        standing: decided.standing,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn snapshot(time: f64, requests: &[(&str, f64, f64)]) -> Snapshot {
        Snapshot {
            time,
            vehicles: vec![Vehicle {
                id: "v".into(),
                lat: 41.88,
                lon: -87.63,
                status: VehicleStatus::Free,
                capacity: 4,
                free_at: None,
                free_at_time: None,
            }],
            requests: requests
                .iter()
                .map(|&(id, lat, lon)| WaitingRequest {
                    id: id.into(),
                    lat,
                    lon,
                    passengers: 1,
                    requested_at: time,
                    destination: None,
                })
                .collect(),
        }
    }

    #[test]
    fn a_cell_takes_its_side_at_the_areas_speed_to_drive() {
        let area = Area::new(LatLonBox::new(41.86, -87.69, 41.93, -87.60).unwrap(), 5, 5);
        let side = area.grid.cell_side_m();
        assert!((1_000.0..2_000.0).contains(&side), "{side} m");
        let at = |a: &Area| a.cell_minutes(8 * 60) as f64;
        let want = side / (crate::service::config::DEFAULT_SPEED_KMH / 3.6) / 60.0;
        assert!((at(&area) - want).abs() < 1e-4);
        let slow = area.clone().with_speed_kmh(12.5);
        assert!((at(&slow) - 2.0 * want).abs() < 1e-4);
    }

    #[test]
    fn the_snapshot_clock_closes_intervals_and_the_wall_clock_leaves_it_to_the_tick() {
        let area = Area::new(LatLonBox::new(41.86, -87.69, 41.93, -87.60).unwrap(), 5, 5);
        let t0 = 1_765_612_800.0; // an hour boundary
        let (a, b) = (("a", 41.87, -87.68), ("b", 41.92, -87.61));
        // Snapshot clock: the first snapshot past the boundary closes the interval with `a`,
        // and `b` starts the next one.
        let mut agg = Aggregates::new(&area, 3600, 0);
        agg.ingest(&snapshot(t0 + 10.0, &[a]), &area).unwrap();
        let (_, closed) = agg.ingest(&snapshot(t0 + 3601.0, &[b]), &area).unwrap();
        let closed = closed.expect("the boundary was crossed");
        assert_eq!(closed.waiting_requests.total(), 1);
        assert_eq!(agg.observe_at(2, &area).waiting_requests.total(), 1);
        // Wall clock: a snapshot stamped past the boundary before the tick closes nothing; the
        // tick sees both requests.
        let mut agg = Aggregates::new(&area, 3600, 0).wall_clock();
        agg.ingest(&snapshot(t0 + 10.0, &[a]), &area).unwrap();
        let (_, closed) = agg.ingest(&snapshot(t0 + 3601.0, &[b]), &area).unwrap();
        assert!(closed.is_none());
        let obs = agg.observe_at(interval_index(t0, 3600.0) + 1, &area);
        assert_eq!(obs.waiting_requests.total(), 2);
        assert_eq!(obs.free_vehicles.total(), 1);
        assert_eq!(
            agg.observe_at(0, &area).waiting_requests.total(),
            0,
            "a fresh R_t"
        );
    }

    #[test]
    fn ids_and_times_have_bounds() {
        let limits = Limits {
            max_vehicles: 10,
            max_requests: 10,
        };
        let long = "x".repeat(MAX_ID_CHARS + 1);
        let s = snapshot(1.0e9, &[(long.as_str(), 41.9, -87.6)]);
        assert_eq!(
            validate(&s, limits).unwrap_err().kind,
            ErrorKind::InvalidField
        );
        let ok = "x".repeat(MAX_ID_CHARS);
        assert!(validate(&snapshot(1.0e9, &[(ok.as_str(), 41.9, -87.6)]), limits).is_ok());
        // Characters, not bytes: 128 x "é" (256 bytes) is a valid id, 129 are not.
        let accents = "\u{e9}".repeat(MAX_ID_CHARS);
        assert!(validate(&snapshot(1.0e9, &[(accents.as_str(), 41.9, -87.6)]), limits).is_ok());
        let more = "\u{e9}".repeat(MAX_ID_CHARS + 1);
        let s = snapshot(1.0e9, &[(more.as_str(), 41.9, -87.6)]);
        assert_eq!(
            validate(&s, limits).unwrap_err().kind,
            ErrorKind::InvalidField
        );
        let far = snapshot(1.0e12 * 1000.0, &[]);
        assert_eq!(
            validate(&far, limits).unwrap_err().kind,
            ErrorKind::InvalidTime
        );
    }

    fn limits() -> Limits {
        Limits {
            max_vehicles: 50_000,
            max_requests: 50_000,
        }
    }

    fn vehicle(id: String) -> Vehicle {
        Vehicle {
            id: id.into(),
            lat: 41.88,
            lon: -87.63,
            status: VehicleStatus::Free,
            capacity: 4,
            free_at: None,
            free_at_time: None,
        }
    }

    fn request(id: String) -> WaitingRequest {
        WaitingRequest {
            id: id.into(),
            lat: 41.88,
            lon: -87.63,
            passengers: 1,
            requested_at: 1.0,
            destination: None,
        }
    }

    #[test]
    fn every_id_once_per_kind_and_the_first_repeat_is_named() {
        let mut s = Snapshot {
            time: 10.0,
            vehicles: (0..20_000).map(|i| vehicle(format!("v{i}"))).collect(),
            requests: (0..5_000).map(|i| request(format!("v{i}"))).collect(),
        };
        // A vehicle and a request may share an id; 20,000 distinct ids pass.
        validate(&s, limits()).unwrap();
        // The repeat of vehicle 12,345 at the end is named, not the first one.
        s.vehicles.push(vehicle("v12345".into()));
        s.vehicles.push(vehicle("v7".into()));
        let e = validate(&s, limits()).unwrap_err();
        assert_eq!(e.kind, ErrorKind::DuplicateId);
        assert!(e.message.contains("vehicle id \"v12345\""), "{}", e.message);
        s.vehicles.truncate(20_000);
        s.requests.insert(2_000, request("v4999".into()));
        let e = validate(&s, limits()).unwrap_err();
        assert!(e.message.contains("request id \"v4999\""), "{}", e.message);
    }
}
