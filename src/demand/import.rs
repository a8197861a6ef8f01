//! Importers for operators' files: OSMnx node-link JSON road networks and HIVE-style request
//! CSVs (`request_id,o_lat,o_lon,d_lat,d_lon,departure_time,passengers`).
//!
//! Bad rows are never silently dropped and never crash the import: each is counted under its
//! reason, and the first few are kept with their line and column, in an [`ImportReport`] the CLI
//! prints. A file with no usable row is an error.

use super::{DAY_S, Trip};
use crate::geom::{BBox, LatLon, Projection};
use crate::grid::{Grid, Snapper};
use crate::network::{EdgeTime, NetworkBuilder, NodeId, RoadNetwork};
use serde::Serialize;
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("reading {path}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    #[error("{path} is not valid JSON")]
    Json {
        path: String,
        source: serde_json::Error,
    },
    #[error("{path}: {message}")]
    Format { path: String, message: String },
    #[error("{path}: no usable rows ({report})")]
    NoUsableRows { path: String, report: String },
    #[error("the network in {path} is unusable")]
    Network {
        path: String,
        source: crate::network::Error,
    },
}

/// One rejected row, for the user to find and fix.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct BadRow {
    /// 1-based line in the file (the header is line 1), or the item index in a JSON array.
    pub line: usize,
    pub column: String,
    pub reason: String,
}

/// What an import read, kept and rejected.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct ImportReport {
    pub rows: usize,
    pub accepted: usize,
    /// Rejected rows by reason.
    pub rejected: BTreeMap<String, usize>,
    /// The first [`MAX_EXAMPLES`] rejected rows.
    pub examples: Vec<BadRow>,
    /// Accepted rows whose time was earlier than the row before (kept; trips are sorted).
    pub out_of_order: usize,
    /// Network nodes dropped outside the largest strongly connected component.
    pub dropped_nodes: usize,
}

/// How many rejected rows an [`ImportReport`] keeps verbatim.
pub const MAX_EXAMPLES: usize = 10;

impl ImportReport {
    pub(crate) fn reject(&mut self, line: usize, column: &str, reason: impl Into<String>) {
        let reason = reason.into();
        *self.rejected.entry(reason.clone()).or_default() += 1;
        if self.examples.len() < MAX_EXAMPLES {
            self.examples.push(BadRow {
                line,
                column: column.to_string(),
                reason,
            });
        }
    }

    /// The first bad rows, a line each (`  {at} N, column: reason`): `at` names where a row is
    /// (a CSV's `line`, a JSON array's `entry`, a GeoJSON `feature`).
    pub fn bad_rows<'a>(&'a self, at: &'a str) -> impl Iterator<Item = String> + 'a {
        self.examples
            .iter()
            .map(move |bad| format!("  {at} {}, {}: {}", bad.line, bad.column, bad.reason))
    }

    pub fn rejected_total(&self) -> usize {
        self.rejected.values().sum()
    }
}

impl std::fmt::Display for ImportReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} rows, {} accepted, {} rejected",
            self.rows,
            self.accepted,
            self.rejected_total()
        )?;
        for (reason, n) in &self.rejected {
            write!(f, "; {n} x {reason}")?;
        }
        if self.out_of_order > 0 {
            write!(
                f,
                "; {} out of time order (kept, sorted)",
                self.out_of_order
            )?;
        }
        if self.dropped_nodes > 0 {
            write!(
                f,
                "; {} nodes outside the largest strongly connected component dropped",
                self.dropped_nodes
            )?;
        }
        Ok(())
    }
}

fn read(path: &Path) -> Result<String, Error> {
    std::fs::read_to_string(path).map_err(|source| Error::Io {
        path: path.display().to_string(),
        source,
    })
}

/// Reads an OSMnx node-link JSON graph (`nodes`: `id`, `x` lon, `y` lat; `links` or `edges`:
/// `source`, `target`, `length` m, `travel_time` s). Keeps the largest strongly connected
/// component and projects around the nodes' centre.
///
/// # Errors
/// Unreadable or invalid JSON, no `nodes`/`links` arrays, no usable node or link, or a network
/// the builder refuses.
pub fn osmnx_network(path: &Path) -> Result<(RoadNetwork, ImportReport), Error> {
    let p = path.display().to_string();
    let v: serde_json::Value =
        serde_json::from_str(&read(path)?).map_err(|source| Error::Json {
            path: p.clone(),
            source,
        })?;
    let format = |message: &str| Error::Format {
        path: p.clone(),
        message: message.to_string(),
    };
    let nodes = v["nodes"]
        .as_array()
        .ok_or_else(|| format("no \"nodes\" array (expected OSMnx node-link JSON)"))?;
    let links = v["links"]
        .as_array()
        .or_else(|| v["edges"].as_array())
        .ok_or_else(|| format("no \"links\" or \"edges\" array (expected OSMnx node-link JSON)"))?;

    let mut report = ImportReport::default();
    let mut lonlat: Vec<(usize, i64, LatLon)> = Vec::with_capacity(nodes.len());
    for (i, n) in nodes.iter().enumerate() {
        report.rows += 1;
        let id = n["id"].as_i64();
        let (x, y) = (n["x"].as_f64(), n["y"].as_f64());
        match (id, x, y) {
            (None, _, _) => report.reject(i, "id", "node without an integer id"),
            (_, None, _) | (_, _, None) => report.reject(i, "x/y", "node without numeric x/y"),
            (Some(id), Some(lon), Some(lat)) => {
                if !valid_lat_lon(lat, lon) {
                    report.reject(i, "x/y", "node position is not a valid, non-zero lat/lon");
                } else {
                    lonlat.push((i, id, LatLon { lat, lon }));
                }
            }
        }
    }
    if lonlat.is_empty() {
        return Err(Error::NoUsableRows {
            path: p,
            report: report.to_string(),
        });
    }
    let centre = centre_of(lonlat.iter().map(|(_, _, ll)| *ll));
    let proj = Projection::new(centre);
    let mut b = NetworkBuilder::new().projection(proj);
    let mut index: HashMap<i64, NodeId> = HashMap::with_capacity(lonlat.len());
    for (i, id, ll) in &lonlat {
        if index.contains_key(id) {
            report.reject(*i, "id", "duplicate node id");
            continue;
        }
        index.insert(*id, b.add_node(proj.project(*ll)));
    }
    let mut links_ok = 0;
    for (i, l) in links.iter().enumerate() {
        report.rows += 1;
        let (Some(s), Some(t)) = (l["source"].as_i64(), l["target"].as_i64()) else {
            report.reject(i, "source/target", "link without integer source/target");
            continue;
        };
        let (Some(&a), Some(&c)) = (index.get(&s), index.get(&t)) else {
            report.reject(i, "source/target", "link to an unknown or rejected node");
            continue;
        };
        if a == c {
            report.reject(i, "source/target", "self-loop link");
            continue;
        }
        let length = l["length"].as_f64().unwrap_or(f64::NAN);
        if !length.is_finite() || length < 0.0 {
            report.reject(i, "length", "length missing, NaN or negative");
            continue;
        }
        let time = l["travel_time"].as_f64().unwrap_or(f64::NAN);
        if !time.is_finite() || time <= 0.0 {
            report.reject(i, "travel_time", "travel_time missing, NaN or not positive");
            continue;
        }
        b.add_edge(a, c, length as f32, EdgeTime::Constant(time as f32));
        links_ok += 1;
    }
    if links_ok == 0 {
        return Err(Error::NoUsableRows {
            path: p,
            report: report.to_string(),
        });
    }
    let before = b.node_count();
    b.keep_largest_strongly_connected();
    report.dropped_nodes = before - b.node_count();
    report.accepted = report.rows - report.rejected_total();
    let net = b
        .build()
        .map_err(|source| Error::Network { path: p, source })?;
    Ok((net, report))
}

/// The rows read with their report, or [`Error::NoUsableRows`] when none survived.
pub(crate) fn usable<T>(
    path: String,
    rows: Vec<T>,
    report: ImportReport,
) -> Result<(Vec<T>, ImportReport), Error> {
    if rows.is_empty() {
        return Err(Error::NoUsableRows {
            path,
            report: report.to_string(),
        });
    }
    Ok((rows, report))
}

/// The network's lat/lon projection, needed to place a file's coordinates on it.
fn projection_of(network: &RoadNetwork, path: &str) -> Result<Projection, Error> {
    network.projection().ok_or_else(|| Error::Format {
        path: path.to_string(),
        message: "the network has no geographic projection; import it from lat/lon data".into(),
    })
}

fn valid_lat_lon(lat: f64, lon: f64) -> bool {
    lat.is_finite()
        && lon.is_finite()
        && (-90.0..=90.0).contains(&lat)
        && (-180.0..=180.0).contains(&lon)
        && !(lat == 0.0 && lon == 0.0)
}

fn centre_of(points: impl Iterator<Item = LatLon>) -> LatLon {
    let (mut lat0, mut lat1, mut lon0, mut lon1) = (90.0f64, -90.0f64, 180.0f64, -180.0f64);
    for p in points {
        lat0 = lat0.min(p.lat);
        lat1 = lat1.max(p.lat);
        lon0 = lon0.min(p.lon);
        lon1 = lon1.max(p.lon);
    }
    LatLon {
        lat: (lat0 + lat1) / 2.0,
        lon: (lon0 + lon1) / 2.0,
    }
}

type CsvReader = csv::Reader<std::io::Cursor<Vec<u8>>>;

/// Opens a CSV file (header row, ragged rows allowed, fields trimmed) and reads its header.
fn open_csv(path: &Path) -> Result<(CsvReader, csv::StringRecord), Error> {
    let p = path.display().to_string();
    let bytes = std::fs::read(path).map_err(|source| Error::Io {
        path: p.clone(),
        source,
    })?;
    let mut rdr = csv::ReaderBuilder::new()
        .flexible(true)
        .trim(csv::Trim::All)
        .from_reader(std::io::Cursor::new(bytes));
    let headers = rdr
        .headers()
        .map_err(|e| Error::Format {
            path: p,
            message: format!("cannot read the header: {e}"),
        })?
        .clone();
    Ok((rdr, headers))
}

/// Seconds from midnight of a `YYYY-MM-DD HH:MM:SS` (or `...THH:MM:SS`) timestamp, with its date.
fn parse_timestamp(s: &str) -> Option<(&str, f64)> {
    let s = s.trim();
    let (date, time) = s.split_once([' ', 'T'])?;
    if date.len() != 10 || date.as_bytes()[4] != b'-' || date.as_bytes()[7] != b'-' {
        return None;
    }
    let mut parts = time.split(':');
    let h: u32 = parts.next()?.parse().ok()?;
    let m: u32 = parts.next()?.parse().ok()?;
    let sec: f64 = parts.next().unwrap_or("0").parse().ok()?;
    if parts.next().is_some() || h > 23 || m > 59 || !(0.0..60.0).contains(&sec) {
        return None;
    }
    Some((date, h as f64 * 3600.0 + m as f64 * 60.0 + sec))
}

/// Reads a HIVE-style request CSV and snaps each origin and destination to the nearest node of
/// `network`. Rows are rejected (and counted) for: a missing or non-numeric field, NaN or
/// infinite values, 0,0 or impossible coordinates, a point outside the network's area (`bbox`
/// grown by `margin_m`), a bad timestamp or one on another day than the first valid row, and
/// zero passengers. Origin and destination on the same node are kept (a short trip).
///
/// # Errors
/// An unreadable file, a header without the required columns, or no usable row.
pub fn hive_requests(
    path: &Path,
    network: &RoadNetwork,
    grid: &Grid,
    margin_m: f64,
) -> Result<(Vec<Trip>, ImportReport), Error> {
    let p = path.display().to_string();
    let proj = projection_of(network, &p)?;
    let (mut rdr, headers) = open_csv(path)?;
    let col = |name: &str| {
        headers.iter().position(|h| h == name).ok_or_else(|| Error::Format {
            path: p.clone(),
            message: format!(
                "no column {name:?}; expected request_id,o_lat,o_lon,d_lat,d_lon,departure_time,passengers"
            ),
        })
    };
    let cols = [
        col("o_lat")?,
        col("o_lon")?,
        col("d_lat")?,
        col("d_lon")?,
        col("departure_time")?,
    ];
    let passengers_col = headers.iter().position(|h| h == "passengers");
    let names = ["o_lat", "o_lon", "d_lat", "d_lon"];
    let area = network.bbox().expanded(margin_m);
    let snapper = Snapper::new(*grid, network);
    let mut report = ImportReport::default();
    let mut day: Option<String> = None;
    let mut last_time = f64::NEG_INFINITY;
    let mut trips = Vec::new();
    for (i, rec) in rdr.records().enumerate() {
        let line = i + 2;
        report.rows += 1;
        let rec = match rec {
            Ok(r) => r,
            Err(e) => {
                report.reject(line, "*", format!("unreadable CSV row ({e})"));
                continue;
            }
        };
        let mut vals = [0.0f64; 4];
        let mut bad = None;
        for (k, &c) in cols[..4].iter().enumerate() {
            match rec.get(c).map(str::parse::<f64>) {
                Some(Ok(x)) if x.is_finite() => vals[k] = x,
                Some(Ok(_)) => bad = Some((names[k], "NaN or infinite coordinate")),
                Some(Err(_)) if rec.get(c).is_some_and(str::is_empty) => {
                    bad = Some((names[k], "missing coordinate"))
                }
                Some(Err(_)) => bad = Some((names[k], "coordinate is not a number")),
                None => bad = Some((names[k], "missing coordinate")),
            }
            if bad.is_some() {
                break;
            }
        }
        if let Some((c, why)) = bad {
            report.reject(line, c, why);
            continue;
        }
        let [olat, olon, dlat, dlon] = vals;
        if !valid_lat_lon(olat, olon) {
            report.reject(line, "o_lat/o_lon", "origin is 0,0 or not a valid lat/lon");
            continue;
        }
        if !valid_lat_lon(dlat, dlon) {
            report.reject(
                line,
                "d_lat/d_lon",
                "destination is 0,0 or not a valid lat/lon",
            );
            continue;
        }
        let o = proj.project(LatLon {
            lat: olat,
            lon: olon,
        });
        let d = proj.project(LatLon {
            lat: dlat,
            lon: dlon,
        });
        if !area.contains(o) {
            report.reject(line, "o_lat/o_lon", "origin outside the network's area");
            continue;
        }
        if !area.contains(d) {
            report.reject(
                line,
                "d_lat/d_lon",
                "destination outside the network's area",
            );
            continue;
        }
        let Some((date, time_s)) = rec.get(cols[4]).and_then(parse_timestamp) else {
            report.reject(
                line,
                "departure_time",
                "timestamp is not YYYY-MM-DD HH:MM:SS",
            );
            continue;
        };
        match &day {
            None => day = Some(date.to_string()),
            Some(d0) if d0 != date => {
                report.reject(line, "departure_time", format!("on another day than {d0}"));
                continue;
            }
            Some(_) => {}
        }
        let passengers = match passengers_col.map(|c| rec.get(c).unwrap_or("")) {
            None | Some("") => 1,
            Some(s) => match s.parse::<u8>() {
                Ok(n) if n >= 1 => n,
                Ok(_) => {
                    report.reject(line, "passengers", "zero passengers");
                    continue;
                }
                Err(_) => {
                    report.reject(line, "passengers", "passengers is not a small whole number");
                    continue;
                }
            },
        };
        if time_s < last_time {
            report.out_of_order += 1;
        }
        last_time = time_s;
        trips.push(Trip {
            time_s: time_s.min(DAY_S - 1e-3),
            origin: snapper.nearest(o),
            destination: snapper.nearest(d),
            passengers,
        });
        report.accepted += 1;
    }
    usable(p, trips, report)
}

/// The grid over a network's bounding box.
///
/// # Panics
/// Never for a built network with two or more distinct node positions.
pub fn grid_over(network: &RoadNetwork, nx: usize, ny: usize) -> Grid {
    let b: BBox = network.bbox().expanded(1.0);
    Grid::new(nx, ny, b).expect("a network spans a positive area")
}

/// The named columns of every row of a CSV file, as strings (rows lacking one are skipped).
/// For small reference tables (tract centroids, adjacency, hourly profiles).
///
/// # Errors
/// An unreadable file or a missing column.
pub fn csv_rows(path: &Path, columns: &[&str]) -> Result<Vec<Vec<String>>, Error> {
    let p = path.display().to_string();
    let (mut rdr, headers) = open_csv(path)?;
    let idx: Vec<usize> = columns
        .iter()
        .map(|c| {
            headers
                .iter()
                .position(|h| h == *c)
                .ok_or_else(|| Error::Format {
                    path: p.clone(),
                    message: format!("no column {c:?}"),
                })
        })
        .collect::<Result<_, _>>()?;
    Ok(rdr
        .records()
        .filter_map(Result::ok)
        .filter_map(|r| idx.iter().map(|&i| r.get(i).map(str::to_string)).collect())
        .collect())
}

/// A real trip between two network nodes: when it started (seconds from midnight) and how long
/// it took, where the file says.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ObservedTrip {
    pub time_s: f64,
    pub origin: NodeId,
    pub destination: NodeId,
    pub seconds: Option<f64>,
}

/// Seconds from midnight of a Chicago data portal start time: epoch seconds holding the local
/// clock (the taxi extracts), or `MM/DD/YYYY hh:mm:ss AM` (the portal's CSV export).
fn chicago_time(s: &str) -> Option<f64> {
    let s = s.trim();
    if let Ok(epoch) = s.parse::<f64>() {
        return epoch.is_finite().then(|| epoch.rem_euclid(super::DAY_S));
    }
    let (_, rest) = s.split_once(' ')?;
    let (clock, ampm) = rest.trim().split_once(' ').unwrap_or((rest, ""));
    let mut p = clock.split(':');
    let h: u32 = p.next()?.parse().ok()?;
    let m: u32 = p.next()?.parse().ok()?;
    let sec: u32 = p.next().unwrap_or("0").parse().ok()?;
    let h = match ampm.to_ascii_uppercase().as_str() {
        "AM" if h == 12 => 0,
        "PM" if h < 12 => h + 12,
        _ => h,
    };
    (h < 24 && m < 60 && sec < 60).then(|| (h * 3600 + m * 60 + sec) as f64)
}

/// Reads Chicago TNP or taxi trips (the City's column names) onto a tract-centroid network:
/// a place is the `pickup_census_tract` / `dropoff_census_tract` when given, else the centroid
/// coordinates (`pickup_centroid_latitude` or `pickup_latitude`, and so on), which must lie
/// within 50 m of a node. Applies the paper's pre-processing: rows without a pick-up or
/// drop-off place or a start time are rejected, and so are rows with identical pick-up and
/// drop-off place and time (same tract, 0 seconds). Trips with an end outside the network are
/// counted under that reason (for a city-wide file, most of them).
///
/// # Errors
/// An unreadable file, no start-time column, or no usable row.
pub fn chicago_trips(
    path: &Path,
    network: &RoadNetwork,
    tract_node: &HashMap<u64, NodeId>,
) -> Result<(Vec<ObservedTrip>, ImportReport), Error> {
    let p = path.display().to_string();
    let proj = projection_of(network, &p)?;
    let (mut rdr, headers) = open_csv(path)?;
    let find = |names: &[&str]| {
        names
            .iter()
            .find_map(|n| headers.iter().position(|h| h == *n))
    };
    let start = find(&["trip_start_timestamp"]).ok_or_else(|| Error::Format {
        path: p.clone(),
        message: "no column \"trip_start_timestamp\" (expected the City of Chicago's trip columns)"
            .into(),
    })?;
    let seconds_col = find(&["trip_seconds"]);
    let ends = [
        (
            "pick-up",
            find(&["pickup_census_tract"]),
            find(&["pickup_centroid_latitude", "pickup_latitude"]),
            find(&["pickup_centroid_longitude", "pickup_longitude"]),
        ),
        (
            "drop-off",
            find(&["dropoff_census_tract"]),
            find(&["dropoff_centroid_latitude", "dropoff_latitude"]),
            find(&["dropoff_centroid_longitude", "dropoff_longitude"]),
        ),
    ];
    let bbox = network.bbox().expanded(50.0);
    let mut report = ImportReport::default();
    let mut trips = Vec::new();
    for (i, rec) in rdr.records().enumerate() {
        let line = i + 2;
        report.rows += 1;
        let Ok(rec) = rec else {
            report.reject(line, "*", "unreadable CSV row");
            continue;
        };
        let field = |c: Option<usize>| c.and_then(|c| rec.get(c)).filter(|s| !s.is_empty());
        let Some(time_s) = field(Some(start)).and_then(chicago_time) else {
            report.reject(
                line,
                "trip_start_timestamp",
                "missing or unreadable start time",
            );
            continue;
        };
        let mut nodes = [NodeId(0); 2];
        let mut bad: Option<(&str, String)> = None;
        for (k, (what, tract_c, lat_c, lon_c)) in ends.iter().enumerate() {
            if let Some(tract) = field(*tract_c).and_then(|s| s.parse::<u64>().ok()) {
                match tract_node.get(&tract) {
                    Some(&n) => nodes[k] = n,
                    None => {
                        bad = Some(("census_tract", format!("{what} tract outside the network")))
                    }
                }
            } else {
                let lat = field(*lat_c).and_then(|s| s.parse::<f64>().ok());
                let lon = field(*lon_c).and_then(|s| s.parse::<f64>().ok());
                match (lat, lon) {
                    (Some(lat), Some(lon)) if valid_lat_lon(lat, lon) => {
                        let q = proj.project(LatLon { lat, lon });
                        let near = network
                            .points()
                            .iter()
                            .enumerate()
                            .map(|(n, pt)| (pt.distance2(q), n))
                            .min_by(|a, b| a.0.total_cmp(&b.0));
                        match near {
                            Some((d2, n)) if d2 <= 50.0 * 50.0 => nodes[k] = NodeId(n as u32),
                            _ if !bbox.contains(q) => {
                                bad = Some((
                                    "latitude/longitude",
                                    format!("{what} outside the network"),
                                ))
                            }
                            _ => {
                                bad = Some((
                                    "latitude/longitude",
                                    format!("{what} is not at a tract centroid"),
                                ))
                            }
                        }
                    }
                    (Some(_), Some(_)) => {
                        bad = Some((
                            "latitude/longitude",
                            format!("{what} is 0,0 or not a valid lat/lon"),
                        ))
                    }
                    _ => bad = Some(("latitude/longitude", format!("missing {what} place"))),
                }
            }
            if bad.is_some() {
                break;
            }
        }
        if let Some((column, why)) = bad {
            report.reject(line, column, why);
            continue;
        }
        let seconds = field(seconds_col)
            .and_then(|s| s.replace(',', "").parse::<f64>().ok())
            .filter(|s| s.is_finite() && *s >= 0.0);
        if nodes[0] == nodes[1] && seconds.unwrap_or(0.0) == 0.0 {
            report.reject(line, "*", "identical pick-up and drop-off place and time");
            continue;
        }
        trips.push(ObservedTrip {
            time_s,
            origin: nodes[0],
            destination: nodes[1],
            seconds: seconds.filter(|&s| s > 0.0),
        });
        report.accepted += 1;
    }
    usable(p, trips, report)
}
