//! Demand recorded from live snapshots, so a shadow run can replay the operator's own day.
//!
//! Every distinct waiting request an ingested snapshot carries is kept once, at its first
//! sighting: origin, destination (when the snapshot gives one), passengers, request time. The
//! store is bounded (`record_capacity`): beyond it the oldest request goes, and is counted. A
//! replay takes one local day of it, snaps origins and destinations to the shadow network's
//! nearest nodes (as the request importers do) and turns it into the simulator's trips. A request that cannot become a trip is skipped and counted with
//! its reason: `no_destination` (the snapshot gave none), `outside_area` (an end outside the
//! network's grid) or `too_many_passengers` (more than a simulated vehicle seats). A day that
//! lost requests to the capacity, or is not over yet, says so in its summary.
//!
//! With `record_log`, what is recorded is also appended to a JSONL file, one line per new
//! request (`{"request": {...}}`) and per new largest fleet of a day (`{"fleet": {...}}`), and a
//! restart reads it back (the newest `record_capacity` requests), so a restart loses nothing. A
//! line that does not parse is skipped and counted, never fatal.

use super::state::{Area, Position, Snapshot};
use crate::demand::{DAY_S, Trip};
use crate::geom::{LatLon, Projection};
use crate::grid::{Grid, Snapper};
use crate::network::RoadNetwork;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashSet, VecDeque};
use std::io::{BufRead, Write};
use std::path::Path;
use std::sync::Arc;

/// One line of the record log.
#[derive(Debug, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
enum LogLine {
    Request {
        id: String,
        requested_at: f64,
        origin: Position,
        destination: Option<Position>,
        passengers: u8,
    },
    Fleet {
        day: i64,
        vehicles: usize,
    },
}

/// What reading a record log found.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct LogReport {
    pub lines: usize,
    /// Lines that did not parse (skipped), and the first few of their line numbers.
    pub skipped: usize,
    pub skipped_lines: Vec<usize>,
    /// The unterminated last line the log had (a crash or a full disk mid-write): ended with a
    /// newline when the log was opened for appending, and skipped.
    pub torn: Option<super::jsonl::Torn>,
}

/// One request as first seen.
#[derive(Clone, Debug, PartialEq)]
pub struct Recorded {
    pub id: Arc<str>,
    /// Unix seconds.
    pub requested_at: f64,
    pub origin: Position,
    pub destination: Option<Position>,
    pub passengers: u8,
}

/// What a replay made of one recorded day.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct RecordedDay {
    /// Local date, `YYYY-MM-DD`.
    pub day: String,
    /// Requests recorded on that day.
    pub requests: usize,
    /// Of them, replayed as trips.
    pub replayed: usize,
    /// The others, by reason.
    pub skipped: BTreeMap<&'static str, usize>,
    /// The largest fleet a snapshot of that day reported.
    pub fleet: usize,
    /// Requests of that day dropped before the replay to stay within `record_capacity`: the
    /// replay lacks them.
    pub evicted: usize,
    /// The latest snapshot was taken before the day ended: the replay has only its start.
    pub in_progress: bool,
}

/// What the recorder knows of one local day besides its requests.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
struct DayStats {
    fleet: usize,
    evicted: usize,
    /// Its requests kept.
    requests: usize,
}

/// The recorded requests, oldest first.
#[derive(Debug)]
pub struct Recorder {
    capacity: usize,
    utc_offset_s: f64,
    ids: HashSet<Arc<str>>,
    requests: VecDeque<Recorded>,
    evicted: u64,
    days: BTreeMap<i64, DayStats>,
    latest_snapshot: Option<f64>,
    log: Option<super::jsonl::JsonlFile>,
    /// Lines the log did not take yet (a full disk), written before the next ones.
    unwritten: String,
}

/// Bytes of record lines kept in memory while the record log cannot be written; beyond it the
/// oldest wait no more (the requests stay recorded in memory, only the log misses them).
pub const MAX_UNWRITTEN_BYTES: usize = 16 << 20;

impl Recorder {
    /// Keeps at most `capacity` requests (0 records nothing); days are local at `utc_offset_min`.
    pub fn new(capacity: usize, utc_offset_min: i32) -> Self {
        Self {
            capacity,
            utc_offset_s: utc_offset_min as f64 * 60.0,
            ids: HashSet::new(),
            requests: VecDeque::new(),
            evicted: 0,
            days: BTreeMap::new(),
            latest_snapshot: None,
            log: None,
            unwritten: String::new(),
        }
    }

    /// [`Recorder::new`], then reads `path` back if it exists and appends to it from then on.
    ///
    /// # Errors
    /// The file cannot be read or opened for appending.
    pub fn with_log(
        capacity: usize,
        utc_offset_min: i32,
        path: &Path,
    ) -> std::io::Result<(Self, LogReport)> {
        let mut rec = Self::new(capacity, utc_offset_min);
        let mut report = if path.exists() {
            rec.read_log(path)?
        } else {
            LogReport::default()
        };
        let (file, torn) = super::jsonl::JsonlFile::open(path)?;
        report.torn = torn;
        rec.log = Some(file);
        Ok((rec, report))
    }

    /// Everything a record log holds, read only (nothing is appended): what `fleetrl record
    /// export` reads, whatever the service's capacity was.
    ///
    /// # Errors
    /// The file cannot be read.
    pub fn from_log(utc_offset_min: i32, path: &Path) -> std::io::Result<(Self, LogReport)> {
        let mut rec = Self::new(usize::MAX, utc_offset_min);
        let report = rec.read_log(path)?;
        Ok((rec, report))
    }

    /// Adds the lines of the log at `path`; bad lines are skipped and counted.
    fn read_log(&mut self, path: &Path) -> std::io::Result<LogReport> {
        let mut report = LogReport::default();
        let reader = std::io::BufReader::new(std::fs::File::open(path)?);
        for (i, line) in reader.lines().enumerate() {
            let line = line?;
            if line.trim().is_empty() {
                continue;
            }
            report.lines += 1;
            match serde_json::from_str::<LogLine>(&line) {
                Ok(LogLine::Request {
                    id,
                    requested_at,
                    origin,
                    destination,
                    passengers,
                }) if requested_at.is_finite() => {
                    self.insert(Recorded {
                        id: Arc::from(id.as_str()),
                        requested_at,
                        origin,
                        destination,
                        passengers,
                    });
                    // A log has no snapshot times; its latest request is the latest sign of life.
                    self.latest_snapshot = Some(
                        self.latest_snapshot
                            .map_or(requested_at, |t| t.max(requested_at)),
                    );
                }
                Ok(LogLine::Fleet { day, vehicles }) => {
                    let d = self.days.entry(day).or_default();
                    d.fleet = d.fleet.max(vehicles);
                }
                _ => {
                    report.skipped += 1;
                    if report.skipped_lines.len() < 5 {
                        report.skipped_lines.push(i + 1);
                    }
                }
            }
        }
        Ok(report)
    }

    /// The latest [`FORECAST_DAYS`] local days before `today` that have recorded requests,
    /// newest first: the week the forecast, `auto` and `rl-lookahead` read.
    pub fn week_before(&self, today: i64) -> Vec<i64> {
        let mut days = self.days();
        days.retain(|&d| d < today);
        days.into_iter().rev().take(FORECAST_DAYS).collect()
    }

    /// The local days that have recorded requests, oldest first.
    pub fn days(&self) -> Vec<i64> {
        (self.days.iter())
            .filter(|(_, s)| s.requests > 0)
            .map(|(&d, _)| d)
            .collect()
    }

    /// Local day `day`'s requests kept and those dropped to stay within the capacity: what a
    /// copy of the day ([`Recorder::day`]) holds changes only with them.
    pub fn day_size(&self, day: i64) -> (usize, usize) {
        self.days
            .get(&day)
            .map_or((0, 0), |s| (s.requests, s.evicted))
    }

    /// Keeps `r` unless its id is known; returns whether it was new and how many old requests
    /// made room for it.
    fn insert(&mut self, r: Recorded) -> (bool, usize) {
        if self.capacity == 0 || self.ids.contains(&r.id) {
            return (false, 0);
        }
        let mut evicted = 0;
        if self.requests.len() == self.capacity
            && let Some(old) = self.requests.pop_front()
        {
            self.ids.remove(&old.id);
            let old_day = self.day_of(old.requested_at);
            let stats = self.days.entry(old_day).or_default();
            stats.evicted += 1;
            stats.requests -= 1;
            evicted = 1;
        }
        self.ids.insert(Arc::clone(&r.id));
        self.days
            .entry(self.day_of(r.requested_at))
            .or_default()
            .requests += 1;
        self.requests.push_back(r);
        self.evicted += evicted as u64;
        if evicted > 0
            && let Some(first) = self.requests.front().map(|r| self.day_of(r.requested_at))
        {
            // Forget what is known of days older than the oldest request kept that keep no
            // request (one recorded late can be older than it).
            self.days.retain(|&d, s| d >= first || s.requests > 0);
        }
        (true, evicted)
    }

    /// Records the requests of a validated snapshot not seen before (and appends them to the
    /// log); returns how many, and how many old ones made room for them.
    ///
    /// # Errors
    /// Writing the log; what was recorded in memory stays.
    pub fn observe(&mut self, s: &Snapshot) -> std::io::Result<(usize, usize)> {
        if self.capacity == 0 {
            return Ok((0, 0));
        }
        self.latest_snapshot = Some(self.latest_snapshot.map_or(s.time, |t| t.max(s.time)));
        let day = self.day_of(s.time);
        let stats = self.days.entry(day).or_default();
        let mut lines = Vec::new();
        if s.vehicles.len() > stats.fleet {
            stats.fleet = s.vehicles.len();
            lines.push(LogLine::Fleet {
                day,
                vehicles: s.vehicles.len(),
            });
        }
        let (mut added, mut evicted) = (0, 0);
        for r in &s.requests {
            if self.ids.contains(r.id.as_str()) {
                continue;
            }
            let origin = Position {
                lat: r.lat,
                lon: r.lon,
            };
            let (new, out) = self.insert(Recorded {
                id: Arc::from(r.id.as_str()),
                requested_at: r.requested_at,
                origin,
                destination: r.destination,
                passengers: r.passengers,
            });
            added += usize::from(new);
            evicted += out;
            if new && self.log.is_some() {
                lines.push(LogLine::Request {
                    id: r.id.to_string(),
                    requested_at: r.requested_at,
                    origin,
                    destination: r.destination,
                    passengers: r.passengers,
                });
            }
        }
        if let Some(log) = &mut self.log
            && !(lines.is_empty() && self.unwritten.is_empty())
        {
            for line in &lines {
                self.unwritten
                    .push_str(&serde_json::to_string(line).expect("plain data"));
                self.unwritten.push('\n');
            }
            // Whole lines or nothing: a failed append leaves no fragment, and the lines wait.
            log.append(self.unwritten.as_bytes(), false)
                .inspect_err(|_| {
                    if self.unwritten.len() > MAX_UNWRITTEN_BYTES {
                        let cut = self.unwritten.len() - MAX_UNWRITTEN_BYTES;
                        let at = self.unwritten[cut..]
                            .find('\n')
                            .map_or(self.unwritten.len(), |i| cut + i + 1);
                        self.unwritten.drain(..at);
                    }
                })?;
            self.unwritten.clear();
        }
        Ok((added, evicted))
    }

    pub fn len(&self) -> usize {
        self.requests.len()
    }

    pub fn is_empty(&self) -> bool {
        self.requests.is_empty()
    }

    /// Requests dropped to stay within the capacity, ever.
    pub fn evicted(&self) -> u64 {
        self.evicted
    }

    /// The local day (days since 1970-01-01) of Unix time `t`.
    pub fn day_of(&self, t: f64) -> i64 {
        ((t + self.utc_offset_s) / DAY_S).floor() as i64
    }

    /// The local day of the latest recorded request.
    pub fn latest_day(&self) -> Option<i64> {
        self.days().last().copied()
    }

    /// Unix time of the local midnight that starts `day`.
    pub fn day_start(&self, day: i64) -> f64 {
        day as f64 * DAY_S - self.utc_offset_s
    }

    /// A copy of local day `day`'s requests, in the order they were first seen.
    pub fn day(&self, day: i64) -> Day {
        let stats = self.days.get(&day).copied().unwrap_or_default();
        let end = self.day_start(day + 1);
        Day {
            day,
            start: self.day_start(day),
            fleet: stats.fleet,
            evicted: stats.evicted,
            in_progress: self.latest_snapshot.is_none_or(|t| t < end),
            requests: self
                .requests
                .iter()
                .filter(|r| self.day_of(r.requested_at) == day)
                .cloned()
                .collect(),
        }
    }
}

/// Days a forecast averages at most: the latest week.
pub const FORECAST_DAYS: usize = 7;
/// Requests the recorded days must have had before `start`'s time of day (on average) for the
/// forecast to be rescaled by today's demand so far; with fewer it is used as recorded.
pub const FORECAST_RESCALE_MIN: f64 = 50.0;

/// The forecast of an interval's requests per cell from recorded days (layout v3's channel).
#[derive(Clone, Debug, PartialEq)]
pub struct RecordedForecast {
    /// Expected requests per cell in the interval.
    pub per_cell: Vec<f32>,
    /// The recorded days it averages.
    pub days: usize,
    /// Requests recorded in the window over those days (its evidence: what
    /// [`crate::rebalance::shrink_forecast`] weighs it by).
    pub evidence: f64,
    /// Today's requests so far over the days' mean at the same time of day (clamped to
    /// `[0.25, 4]`; 1 before there is enough to compare).
    pub scale: f64,
    /// The one-way share of the window's requests ([`crate::rebalance::one_way_share`]) on
    /// those whose destination lies in the area; `None` when fewer than half of them carry one
    /// (the operator does not share where riders go).
    pub one_way: Option<f64>,
}

impl Recorder {
    /// The requests per cell of `area` expected in `[start, start + interval_s)` (Unix
    /// seconds): the mean over the latest [`FORECAST_DAYS`] earlier local days that have
    /// requests of the same time-of-day window's counts (`pooled`: with the windows around it
    /// that the day holds, as the policy's forecast is in eval: [`crate::rebalance::pool_weight`];
    /// otherwise the window alone, as t-SAR and MCF read it), rescaled by how busy today is so
    /// far against them. `None` when no earlier day is recorded (the policy then reads `R_t`).
    pub fn forecast(
        &self,
        area: &Area,
        start: f64,
        interval_s: f64,
        pooled: bool,
    ) -> Option<RecordedForecast> {
        let today = self.day_of(start);
        let since_midnight = start - self.day_start(today);
        let days = self.week_before(today);
        if days.is_empty() {
            return None;
        }
        let cells = area.grid.cell_count();
        // The windows `j` intervals from this one that lie within the day, each its weight
        // and its requests: per cell, and in all.
        let interval_min = (interval_s / 60.0).round().max(1.0) as u32;
        let reach = if pooled {
            (crate::rebalance::FORECAST_POOL_MIN / interval_min) as i64
        } else {
            0
        };
        let weight = |j: i64| crate::rebalance::pool_weight(j.unsigned_abs() as u32 * interval_min);
        let mut sums = vec![0.0f64; cells];
        // The requests whose destination lies in the area, by either end.
        let (mut from, mut to) = (vec![0.0f64; cells], vec![0.0f64; cells]);
        let mut ended = 0.0f64;
        let mut windows = vec![0.0f64; 2 * reach as usize + 1];
        let (mut before_then, mut today_so_far) = (0.0f64, 0.0f64);
        for r in &self.requests {
            let day = self.day_of(r.requested_at);
            let t = r.requested_at - self.day_start(day);
            if day == today {
                today_so_far += f64::from(t < since_midnight);
                continue;
            }
            if !days.contains(&day) {
                continue;
            }
            if t < since_midnight {
                before_then += 1.0;
            }
            let j = ((t - since_midnight) / interval_s).floor() as i64;
            if j.abs() <= reach
                && let Some(c) = area.cell_of(r.origin.lat, r.origin.lon)
            {
                windows[(j + reach) as usize] += 1.0;
                sums[c.idx()] += weight(j);
                if let Some(d) = r.destination.and_then(|d| area.cell_of(d.lat, d.lon)) {
                    ended += 1.0;
                    from[c.idx()] += weight(j);
                    to[d.idx()] += weight(j);
                }
            }
        }
        let within: Vec<(f64, f64)> = (-reach..=reach)
            .filter(|&j| {
                let from = since_midnight + j as f64 * interval_s;
                (0.0..DAY_S).contains(&from)
            })
            .map(|j| (weight(j), windows[(j + reach) as usize]))
            .collect();
        let weights: f64 = within.iter().map(|&(w, _)| w).sum();
        let n = days.len() as f64;
        let typical_so_far = before_then / n;
        let scale = if typical_so_far >= FORECAST_RESCALE_MIN {
            (today_so_far / typical_so_far).clamp(0.25, 4.0)
        } else {
            1.0
        };
        let recorded: f64 = windows.iter().sum();
        let one_way = (recorded > 0.0 && ended >= recorded / 2.0).then(|| {
            let mean = |xs: &[f64]| xs.iter().map(|&x| x / weights / n).collect::<Vec<_>>();
            let w: Vec<f64> = within.iter().map(|&(w, _)| w).collect();
            crate::rebalance::one_way_share(
                &mean(&from),
                &mean(&to),
                crate::rebalance::pooled_variance(&w, n),
            )
        });
        Some(RecordedForecast {
            per_cell: sums
                .iter()
                .map(|&x| (x / weights / n * scale) as f32)
                .collect(),
            days: days.len(),
            evidence: crate::rebalance::pooled_evidence(&within),
            scale,
            one_way,
        })
    }
}

/// One local day of recorded requests.
#[derive(Clone, Debug)]
pub struct Day {
    /// Days since 1970-01-01.
    pub day: i64,
    /// Unix time of its local midnight.
    pub start: f64,
    /// The largest fleet a snapshot of the day reported.
    pub fleet: usize,
    /// Its requests dropped to stay within the capacity.
    pub evicted: usize,
    /// No snapshot after the day's end has been seen.
    pub in_progress: bool,
    pub requests: Vec<Recorded>,
}

impl Day {
    /// What the day is before any replay: every request, none replayed yet.
    pub fn summary(&self) -> RecordedDay {
        RecordedDay {
            day: date_of(self.day),
            requests: self.requests.len(),
            replayed: 0,
            skipped: BTreeMap::new(),
            fleet: self.fleet,
            evicted: self.evicted,
            in_progress: self.in_progress,
        }
    }

    /// The day's trips on `network` (WGS84 through `proj`) for vehicles of `seats`, in the
    /// order the requests were first seen, and what became of each request.
    pub fn trips(
        &self,
        network: &RoadNetwork,
        grid: &Grid,
        proj: Projection,
        seats: u8,
    ) -> (Vec<Trip>, RecordedDay) {
        self.trips_on(&Snapper::new(*grid, network), grid, proj, seats)
    }

    /// [`trips`](Self::trips), snapped by `snapper` (of `grid` on the network).
    fn trips_on(
        &self,
        snapper: &Snapper,
        grid: &Grid,
        proj: Projection,
        seats: u8,
    ) -> (Vec<Trip>, RecordedDay) {
        let mut trips = Vec::new();
        let mut summary = RecordedDay {
            requests: 0,
            ..self.summary()
        };
        let point = |p: Position| {
            let xy = proj.project(LatLon {
                lat: p.lat,
                lon: p.lon,
            });
            grid.cell_of(xy).map(|_| xy)
        };
        for r in &self.requests {
            summary.requests += 1;
            if r.passengers > seats {
                *summary.skipped.entry("too_many_passengers").or_default() += 1;
                continue;
            }
            let Some(dest) = r.destination else {
                *summary.skipped.entry("no_destination").or_default() += 1;
                continue;
            };
            let (Some(o), Some(d)) = (point(r.origin), point(dest)) else {
                *summary.skipped.entry("outside_area").or_default() += 1;
                continue;
            };
            trips.push(Trip {
                time_s: (r.requested_at - self.start).clamp(0.0, DAY_S - 1e-3),
                origin: snapper.nearest(o),
                destination: snapper.nearest(d),
                passengers: r.passengers,
            });
            summary.replayed += 1;
        }
        (trips, summary)
    }
}

/// `days`' trips pooled, on `network` (WGS84) in `grid` for vehicles of `seats`: what `auto`'s
/// replays and `rl-lookahead`'s copies draw from.
///
/// # Errors
/// A network without WGS84 coordinates.
pub fn pooled_trips(
    days: &[Day],
    network: &RoadNetwork,
    grid: &Grid,
    seats: u8,
) -> Result<Vec<Trip>, String> {
    let proj = network
        .projection()
        .ok_or("the road network has no WGS84 coordinates")?;
    let snapper = Snapper::new(*grid, network);
    Ok((days.iter())
        .flat_map(|d| d.trips_on(&snapper, grid, proj, seats).0)
        .collect())
}

impl Day {
    /// Writes the day as a HIVE-style request CSV (`request_id,o_lat,o_lon,d_lat,d_lon,
    /// departure_time,passengers`, local time), the file `fleetrl eval --scenario files` and
    /// `scripts/train --scenario files` read: how an operator trains on its own recorded
    /// demand. Requests without a destination cannot be trips and are left out (counted in
    /// the summary's `skipped`); the area is checked by the importer, against the network.
    ///
    /// # Errors
    /// Writing to `out`.
    pub fn write_hive_csv(&self, out: &mut impl Write) -> std::io::Result<RecordedDay> {
        let mut summary = self.summary();
        let mut w = csv::Writer::from_writer(out);
        w.write_record([
            "request_id",
            "o_lat",
            "o_lon",
            "d_lat",
            "d_lon",
            "departure_time",
            "passengers",
        ])?;
        let date = date_of(self.day);
        for r in &self.requests {
            let Some(d) = r.destination else {
                *summary.skipped.entry("no_destination").or_default() += 1;
                continue;
            };
            // Whole milliseconds into the day, so the seconds never print as 60.000.
            let ms = ((r.requested_at - self.start) * 1000.0)
                .round()
                .clamp(0.0, DAY_S * 1000.0 - 1.0) as u64;
            let (h, m, sec, milli) = (ms / 3_600_000, ms / 60_000 % 60, ms / 1000 % 60, ms % 1000);
            w.write_record([
                r.id.to_string(),
                format!("{:.7}", r.origin.lat),
                format!("{:.7}", r.origin.lon),
                format!("{:.7}", d.lat),
                format!("{:.7}", d.lon),
                format!("{date} {h:02}:{m:02}:{sec:02}.{milli:03}"),
                r.passengers.to_string(),
            ])?;
            summary.replayed += 1;
        }
        w.flush()?;
        Ok(summary)
    }
}

/// `YYYY-MM-DD` of a day counted from 1970-01-01 (proleptic Gregorian; H. Hinnant's
/// `civil_from_days`).
pub fn date_of(day: i64) -> String {
    let z = day + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!("{y:04}-{m:02}-{d:02}")
}

/// The day (from 1970-01-01) of a `YYYY-MM-DD` date; `None` unless it is a real date.
pub fn parse_date(s: &str) -> Option<i64> {
    let mut parts = s.split('-');
    let (y, m, d) = (parts.next()?, parts.next()?, parts.next()?);
    if parts.next().is_some() || y.len() != 4 || m.len() != 2 || d.len() != 2 {
        return None;
    }
    let (y, m, d): (i64, i64, i64) = (y.parse().ok()?, m.parse().ok()?, d.parse().ok()?);
    if !(1..=12).contains(&m) || !(1..=31).contains(&d) {
        return None;
    }
    // H. Hinnant's `days_from_civil`, then a round trip to refuse 2026-02-30 and the like.
    let y2 = if m <= 2 { y - 1 } else { y };
    let era = y2.div_euclid(400);
    let yoe = y2.rem_euclid(400);
    let doy = (153 * (if m > 2 { m - 3 } else { m + 9 }) + 2) / 5 + d - 1;
    let doe = yoe * 365 + yoe / 4 - yoe / 100 + doy;
    let day = era * 146_097 + doe - 719_468;
    (date_of(day) == s).then_some(day)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::service::state::{Vehicle, VehicleStatus, WaitingRequest};

    fn request(id: &str, t: f64, dest: Option<(f64, f64)>) -> WaitingRequest {
        WaitingRequest {
            id: id.into(),
            lat: 41.88,
            lon: -87.63,
            passengers: 2,
            requested_at: t,
            destination: dest.map(|(lat, lon)| Position { lat, lon }),
        }
    }

    fn snapshot(time: f64, vehicles: usize, requests: Vec<WaitingRequest>) -> Snapshot {
        let vehicle = |i: usize| Vehicle {
            id: format!("v{i}").into(),
            lat: 41.88,
            lon: -87.63,
            status: VehicleStatus::Free,
            capacity: 4,
            free_at: None,
            free_at_time: None,
        };
        Snapshot {
            time,
            vehicles: (0..vehicles).map(vehicle).collect(),
            requests,
        }
    }

    #[test]
    fn a_day_as_csv_quotes_the_operators_ids_and_keeps_times_valid() {
        let at = |t: f64, dest: bool| Recorded {
            id: Arc::from(if dest { "a,\"b\"" } else { "no-dest" }),
            requested_at: DAY_S + t,
            origin: Position {
                lat: 40.75,
                lon: -73.99,
            },
            destination: dest.then_some(Position {
                lat: 40.76,
                lon: -73.98,
            }),
            passengers: 2,
        };
        let day = Day {
            day: 1,
            start: DAY_S,
            fleet: 3,
            evicted: 0,
            in_progress: false,
            requests: vec![at(59.9996, true), at(10.0, false), at(86_399.999_9, true)],
        };
        let mut out = Vec::new();
        let summary = day.write_hive_csv(&mut out).unwrap();
        assert_eq!(summary.replayed, 2);
        assert_eq!(summary.skipped.get("no_destination"), Some(&1));
        let mut rdr = csv::Reader::from_reader(out.as_slice());
        let rows: Vec<csv::StringRecord> = rdr.records().map(|r| r.unwrap()).collect();
        assert_eq!(rows.len(), 2);
        assert_eq!(&rows[0][0], "a,\"b\"");
        // 59.9996 s rounds to the next minute, never to "60.000" seconds; the day's last
        // instant stays on the day.
        assert_eq!(&rows[0][5], "1970-01-02 00:01:00.000");
        assert_eq!(&rows[1][5], "1970-01-02 23:59:59.999");
        assert_eq!((&rows[0][1], &rows[0][6]), ("40.7500000", "2"));
    }

    #[test]
    fn the_forecast_averages_the_windows_around_it_on_earlier_days_rescaled_by_today() {
        let area = Area::new(
            crate::geom::LatLonBox::new(41.86, -87.69, 41.93, -87.60).unwrap(),
            5,
            5,
        );
        let mut rec = Recorder::new(10_000, 0);
        let at = |id: String, t: f64, lat: f64, lon: f64| WaitingRequest {
            lat,
            lon,
            ..request(&id, t, None)
        };
        let (east, west) = ((41.89, -87.61), (41.89, -87.68));
        let (c_east, c_west) = (
            area.cell_of(east.0, east.1).unwrap().idx(),
            area.cell_of(west.0, west.1).unwrap().idx(),
        );
        // Nothing recorded before today: no forecast.
        let day = DAY_S;
        let eight = 8.0 * 3600.0;
        assert_eq!(rec.forecast(&area, 10.0 * day + eight, 1800.0, true), None);
        // Days 8 and 9: 100 requests before 08:00 each; in 08:00-08:30 day 8 has 6 in the
        // east cell, day 9 has 2 there and 4 in the west one (and 08:30 is outside).
        let mut reqs = Vec::new();
        for d in [8.0, 9.0] {
            for i in 0..100 {
                reqs.push(at(
                    format!("early-{d}-{i}"),
                    d * day + i as f64 * 60.0,
                    41.9,
                    -87.65,
                ));
            }
        }
        // (name, count, time, place)
        for (name, n, t, (lat, lon)) in [
            ("e8", 6, 8.0 * day + eight, east),
            ("e9", 2, 9.0 * day + eight + 60.0, east),
            ("w9", 4, 9.0 * day + eight + 120.0, west),
        ] {
            for i in 0..n {
                reqs.push(at(format!("{name}-{i}"), t + 10.0 * i as f64, lat, lon));
            }
        }
        reqs.push(at(
            "late".into(),
            9.0 * day + eight + 1800.0,
            west.0,
            west.1,
        ));
        // Today (day 10): 50 requests before 08:00, half the usual.
        for i in 0..50 {
            reqs.push(at(
                format!("today-{i}"),
                10.0 * day + i as f64 * 60.0,
                41.9,
                -87.65,
            ));
        }
        rec.observe(&snapshot(10.0 * day + eight, 1, reqs)).unwrap();
        // The window alone (t-SAR's and MCF's): east (6 + 2) / 2 x 0.5 = 2, west 4 / 2 x 0.5 = 1,
        // on the 12 requests recorded in it over the two days.
        let alone = rec
            .forecast(&area, 10.0 * day + eight, 1800.0, false)
            .unwrap();
        assert_eq!((alone.days, alone.scale), (2, 0.5));
        assert_eq!((alone.per_cell[c_east], alone.per_cell[c_west]), (2.0, 1.0));
        assert_eq!(alone.per_cell.iter().sum::<f32>(), 3.0);
        assert_eq!(alone.evidence, 12.0);
        let f = rec
            .forecast(&area, 10.0 * day + eight, 1800.0, true)
            .unwrap();
        assert_eq!((f.days, f.scale), (2, 0.5));
        // No request says where it goes: the one-way share is unknown.
        assert_eq!(f.one_way, None);
        // Pooled with the windows around it: 06:00-10:00's, weighing 0.25, 0.5, 0.75, 1, 0.75,
        // 0.5, 0.25 (4 in all), every one empty but 08:00's and 08:30's ("late", 0.75). East:
        // 8 / 4 / 2 days x 0.5 = 0.5; west: (4 + 0.75) / 4 / 2 x 0.5; the rest 0.
        let close = |a: f64, b: f64| (a - b).abs() < 1e-6;
        assert!(close(f.per_cell[c_east] as f64, 0.5), "{:?}", f.per_cell);
        assert!(
            close(f.per_cell[c_west] as f64, 4.75 / 16.0),
            "{:?}",
            f.per_cell
        );
        assert!(close(
            f.per_cell.iter().sum::<f32>() as f64,
            0.5 + 4.75 / 16.0
        ));
        // Its evidence: the 12 requests of the window and the 1 of 08:30 at 0.75, as one window
        // as certain: 12.75 x 4 / (1 + 2 x (0.75^2 + 0.5^2 + 0.25^2)).
        assert!(close(f.evidence, 12.75 * 4.0 / 2.75), "{}", f.evidence);
        // Early in the day (00:30), too little to compare yet: unscaled. The windows from
        // 00:00 on count (before midnight is another day's): 00:00, 00:30 and 01:00 hold 30
        // early requests a day, 01:30 10, at 0.75, 1, 0.75, 0.5 of 3.25.
        let f = rec
            .forecast(&area, 10.0 * day + 1800.0, 1800.0, true)
            .unwrap();
        assert_eq!(f.scale, 1.0);
        let pooled = (0.75 * 30.0 + 30.0 + 0.75 * 30.0 + 0.5 * 10.0) / 3.25;
        assert!(
            close(f.per_cell.iter().sum::<f32>() as f64, pooled),
            "{:?}",
            f.per_cell
        );
    }

    #[test]
    fn the_forecast_knows_how_one_way_its_trips_run_where_they_say_where_they_go() {
        let area = Area::new(
            crate::geom::LatLonBox::new(41.86, -87.69, 41.93, -87.60).unwrap(),
            5,
            5,
        );
        let (east, west) = ((41.89, -87.61), (41.89, -87.68));
        let eight = 8.0 * 3600.0;
        // Day 9, 08:00-08:30: 20 riders from the east cell, `back` of them to it, the rest to
        // the west one (none: no destination); day 10 asks for 08:00's forecast.
        let forecast = |back: usize, with_destination: usize| {
            let mut rec = Recorder::new(10_000, 0);
            let reqs = (0..20)
                .map(|i| {
                    let to = if i < back { east } else { west };
                    WaitingRequest {
                        lat: east.0,
                        lon: east.1,
                        ..request(
                            &format!("r{i}"),
                            9.0 * DAY_S + eight + 60.0 * i as f64,
                            (i < with_destination).then_some(to),
                        )
                    }
                })
                .collect();
            rec.observe(&snapshot(10.0 * DAY_S + eight, 1, reqs))
                .unwrap();
            rec.forecast(&area, 10.0 * DAY_S + eight, 1800.0, true)
                .unwrap()
                .one_way
        };
        // All one way: the pool (06:00-10:00 around 08:00 at 0, 0.25, ... 1, ... 0.25, 0: 4 in all)
        // has 20 / 4 = 5 departures from the east cell a day, with a variance of 2.75 / 16 a
        // trip; none come back: (5 - sqrt(5 x 2.75 / 16)) / 5 of them.
        let want = 1.0 - (2.75f64 / 16.0 / 5.0).sqrt();
        let got = forecast(0, 20).unwrap();
        assert!((got - want).abs() < 1e-9, "{got} {want}");
        // All come back: none; half: less than half.
        assert_eq!(forecast(20, 20), Some(0.0));
        let half = forecast(10, 20).unwrap();
        assert!(half > 0.0 && half < 0.5, "{half}");
        // Fewer than half of them say where they go: unknown; half of them: known, on them.
        assert_eq!(forecast(0, 9), None);
        assert!((forecast(0, 10).unwrap() - (1.0 - (2.75f64 / 16.0 / 2.5).sqrt())).abs() < 1e-9);
    }

    #[test]
    fn dates_round_trip_and_bad_ones_are_refused() {
        assert_eq!(date_of(0), "1970-01-01");
        assert_eq!(date_of(20_454), "2026-01-01");
        assert_eq!(date_of(-1), "1969-12-31");
        assert_eq!(date_of(11_016), "2000-02-29");
        for day in [-700_000, -1, 0, 59, 60, 11_016, 20_454, 2_932_896] {
            assert_eq!(parse_date(&date_of(day)), Some(day));
        }
        for bad in [
            "2026-02-30",
            "2026-13-01",
            "2026-1-01",
            "26-01-01",
            "2026-01-01x",
            "",
        ] {
            assert_eq!(parse_date(bad), None, "{bad}");
        }
    }

    #[test]
    fn each_request_is_recorded_once_at_first_sight_and_the_oldest_make_room() {
        let mut rec = Recorder::new(3, 0);
        let t0 = 1_767_225_600.0; // 2026-01-01T00:00Z
        let a = request("a", t0 + 10.0, Some((41.9, -87.62)));
        let (added, evicted) = rec
            .observe(&snapshot(t0 + 60.0, 5, vec![a.clone()]))
            .unwrap();
        assert_eq!((added, evicted), (1, 0));
        // Seen again, with another position: still the first sighting.
        let mut a2 = a.clone();
        a2.lat = 41.0;
        let b = request("b", t0 + 70.0, None);
        assert_eq!(
            rec.observe(&snapshot(t0 + 120.0, 7, vec![a2, b])).unwrap(),
            (1, 0)
        );
        assert_eq!(rec.requests[0].origin.lat, 41.88);
        let c = request("c", t0 + 130.0, None);
        let d = request("d", t0 + 140.0, None);
        assert_eq!(
            rec.observe(&snapshot(t0 + 180.0, 6, vec![c, d])).unwrap(),
            (2, 1)
        );
        assert_eq!(rec.len(), 3);
        assert_eq!(rec.evicted(), 1);
        let ids: Vec<&str> = rec.requests.iter().map(|r| &*r.id).collect();
        assert_eq!(ids, ["b", "c", "d"]);
        // "a" left the store, so it is new again.
        assert_eq!(
            rec.observe(&snapshot(t0 + 240.0, 6, vec![a])).unwrap(),
            (1, 1)
        );
        assert_eq!(rec.days[&20_454].fleet, 7);
        assert_eq!(rec.days[&20_454].evicted, 2);
        assert_eq!(rec.day(20_454).evicted, 2);
        assert!(rec.day(20_454).in_progress);
        assert!(!rec.day(20_453).in_progress);

        let mut off = Recorder::new(0, 0);
        assert_eq!(
            off.observe(&snapshot(t0, 1, vec![request("x", t0, None)]))
                .unwrap(),
            (0, 0)
        );
        assert!(off.is_empty());
    }

    #[test]
    fn each_days_size_is_its_requests_kept_and_dropped_through_evictions_and_late_requests() {
        let mut rec = Recorder::new(5, 0);
        let t0 = 1_767_225_600.0; // 2026-01-01T00:00Z, day 20,454
        let day = |d: f64, i: usize| request(&format!("{d}-{i}"), t0 + d * DAY_S + i as f64, None);
        // What a scan of the kept requests says, day by day.
        let scanned = |rec: &Recorder| {
            let mut by_day = BTreeMap::<i64, usize>::new();
            for r in &rec.requests {
                *by_day.entry(rec.day_of(r.requested_at)).or_default() += 1;
            }
            by_day
        };
        let check = |rec: &Recorder| {
            let by_day = scanned(rec);
            assert_eq!(rec.days(), by_day.keys().copied().collect::<Vec<_>>());
            assert_eq!(rec.latest_day(), by_day.keys().last().copied());
            for (&d, &n) in &by_day {
                assert_eq!(rec.day_size(d).0, n);
                assert_eq!(rec.day(d).requests.len(), n);
                assert_eq!(rec.day_size(d).1, rec.day(d).evicted);
            }
        };
        let snap = |t: f64, rs| snapshot(t, 1, rs);
        rec.observe(&snap(
            t0 + DAY_S,
            vec![day(0.0, 0), day(0.0, 1), day(0.0, 2)],
        ))
        .unwrap();
        rec.observe(&snap(t0 + 2.0 * DAY_S, vec![day(1.0, 0), day(1.0, 1)]))
            .unwrap();
        check(&rec);
        assert_eq!(rec.day_size(20_454), (3, 0));
        assert_eq!(rec.week_before(20_456), [20_455, 20_454]);
        // Two of day 2 drop two of day 0.
        rec.observe(&snap(t0 + 3.0 * DAY_S, vec![day(2.0, 0), day(2.0, 1)]))
            .unwrap();
        check(&rec);
        assert_eq!(rec.day_size(20_454), (1, 2));
        // A late request of day 0 drops its last one and is kept: day 0 is still a day.
        rec.observe(&snap(t0 + 3.0 * DAY_S, vec![day(0.0, 9)]))
            .unwrap();
        check(&rec);
        assert_eq!(rec.day_size(20_454), (1, 3));
        assert_eq!(rec.days(), [20_454, 20_455, 20_456]);
        // Day 1's two go next: the late request outlives its day, which is forgotten.
        rec.observe(&snap(t0 + 3.0 * DAY_S, vec![day(2.0, 2)]))
            .unwrap();
        check(&rec);
        assert_eq!(rec.days(), [20_454, 20_455, 20_456]);
        rec.observe(&snap(t0 + 3.0 * DAY_S, vec![day(2.0, 3), day(2.0, 4)]))
            .unwrap();
        check(&rec);
        assert_eq!(rec.days(), [20_454, 20_456]);
        assert_eq!(rec.day_size(20_455), (0, 0));
        assert_eq!(rec.day_size(20_454), (1, 3));
        assert_eq!(rec.week_before(20_457), [20_456, 20_454]);
    }

    #[test]
    fn the_log_brings_a_restart_back_to_what_was_recorded_and_skips_bad_lines() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("record.jsonl");
        let t0 = 1_767_225_600.0;
        let (mut rec, report) = Recorder::with_log(10, 0, &path).unwrap();
        assert_eq!(report, LogReport::default());
        let a = request("a", t0 + 10.0, Some((41.9, -87.62)));
        let b = request("b", t0 + 20.0, None);
        rec.observe(&snapshot(t0 + 60.0, 5, vec![a.clone()]))
            .unwrap();
        rec.observe(&snapshot(t0 + 120.0, 9, vec![a, b])).unwrap();
        let before = rec.day(20_454);
        drop(rec);
        {
            let mut f = std::fs::OpenOptions::new()
                .append(true)
                .open(&path)
                .unwrap();
            f.write_all(b"{\"request\": {\"id\": \"broken\"\n").unwrap();
        }
        let (rec, report) = Recorder::with_log(10, 0, &path).unwrap();
        // 2 requests, 2 new largest fleets (5, then 9), 1 broken line (the 5th).
        assert_eq!(
            (report.lines, report.skipped, report.skipped_lines),
            (5, 1, vec![5])
        );
        let after = rec.day(20_454);
        assert_eq!(after.requests, before.requests);
        assert_eq!(after.fleet, 9);
        // Capacity still holds on reading: only the newest requests come back.
        let (small, _) = Recorder::with_log(1, 0, &path).unwrap();
        assert_eq!(small.len(), 1);
        assert_eq!(&*small.requests[0].id, "b");
    }

    #[test]
    fn days_are_local() {
        // UTC-6: 2026-01-02T03:00Z is still 2026-01-01 locally.
        let rec = Recorder::new(10, -360);
        let t = 1_767_225_600.0 + DAY_S + 3.0 * 3600.0;
        assert_eq!(date_of(rec.day_of(t)), "2026-01-01");
        assert_eq!(rec.day_start(rec.day_of(t)), 1_767_225_600.0 + 6.0 * 3600.0);
    }
}
