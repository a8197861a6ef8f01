//! Zone networks from polygons: the paper's routing network, whose nodes are the centroids of
//! census tracts (or any zones) and whose links join zones that share a boundary.
//!
//! [`read_zones`] reads a GeoJSON FeatureCollection of Polygon / MultiPolygon zones, keeps those
//! whose centroid lies in a lat/lon box, and [`adjacency`] finds the pairs that share boundary:
//! zones cut from one topology (TIGER tracts are) have identical vertices along a common
//! boundary, so shared boundary is the set of ring segments both zones contain (endpoints
//! matched at 1e-7 degrees, ~1 cm). Corner-only touches share no segment and are not linked.
//! [`write_osmnx`] writes the network as OSMnx node-link JSON, which
//! [`super::import::osmnx_network`] (and `fleetrl eval --scenario files`) loads.

use super::import::{Error, ImportReport};
use crate::geom::{LatLon, LatLonBox, Projection};
use geo::{Area, Centroid};
use geo::{Coord, Geometry, MultiPolygon};
use std::collections::HashMap;
use std::path::Path;

/// One zone: its id (a GeoJSON property), polygon centroid and area.
#[derive(Clone, Debug, PartialEq)]
pub struct Zone {
    pub id: String,
    pub centroid: LatLon,
    /// Planar area in square degrees (as the City's tables give it).
    pub area_deg2: f64,
    shape: MultiPolygon<f64>,
}

/// Reads the zones of a GeoJSON FeatureCollection, `id_property` naming each. Features without
/// a polygon geometry or the property are rejected and counted; with `within`, zones whose
/// centroid lies outside it are left out (counted as "centroid outside the box").
///
/// # Errors
/// Unreadable or invalid GeoJSON, not a FeatureCollection, or no usable zone.
pub fn read_zones(
    path: &Path,
    id_property: &str,
    within: Option<LatLonBox>,
) -> Result<(Vec<Zone>, ImportReport), Error> {
    let p = path.display().to_string();
    let text = std::fs::read_to_string(path).map_err(|source| Error::Io {
        path: p.clone(),
        source,
    })?;
    let gj: geojson::GeoJson = text.parse().map_err(|e: geojson::Error| Error::Format {
        path: p.clone(),
        message: format!("not valid GeoJSON: {e}"),
    })?;
    let geojson::GeoJson::FeatureCollection(fc) = gj else {
        return Err(Error::Format {
            path: p,
            message: "expected a GeoJSON FeatureCollection of zones".into(),
        });
    };
    let mut report = ImportReport::default();
    let mut zones = Vec::new();
    let mut seen = std::collections::HashSet::new();
    for (i, f) in fc.features.iter().enumerate() {
        report.rows += 1;
        let id = f.property(id_property).and_then(|v| {
            v.as_str()
                .map(str::to_string)
                .or_else(|| v.as_i64().map(|n| n.to_string()))
        });
        let Some(id) = id else {
            report.reject(
                i,
                id_property,
                format!("feature without a {id_property:?} property"),
            );
            continue;
        };
        let shape = match f.geometry.as_ref().map(Geometry::<f64>::try_from) {
            Some(Ok(Geometry::Polygon(poly))) => MultiPolygon::new(vec![poly]),
            Some(Ok(Geometry::MultiPolygon(mp))) => mp,
            _ => {
                report.reject(i, "geometry", "feature without a Polygon or MultiPolygon");
                continue;
            }
        };
        let Some(c) = shape.centroid() else {
            report.reject(i, "geometry", "empty polygon");
            continue;
        };
        let centroid = LatLon {
            lat: c.y(),
            lon: c.x(),
        };
        if within.is_some_and(|b| !b.contains(centroid)) {
            report.reject(i, "geometry", "centroid outside the box");
            continue;
        }
        if !seen.insert(id.clone()) {
            report.reject(i, id_property, format!("duplicate {id_property:?}"));
            continue;
        }
        zones.push(Zone {
            id,
            centroid,
            area_deg2: shape.unsigned_area(),
            shape,
        });
        report.accepted += 1;
    }
    super::import::usable(p, zones, report)
}

/// A ring segment by its endpoints at 1e-7 degrees, smaller endpoint first.
type Segment = ((i64, i64), (i64, i64));

/// Pairs `(a, b)`, `a < b`, of zones sharing at least `min_shared_m` metres of boundary, with the
/// shared length in metres. O(total ring vertices).
pub fn adjacency(zones: &[Zone], min_shared_m: f64) -> Vec<(usize, usize, f64)> {
    let Some(first) = zones.first() else {
        return Vec::new();
    };
    let proj = Projection::new(first.centroid);
    let key = |c: Coord<f64>| ((c.x * 1e7).round() as i64, (c.y * 1e7).round() as i64);
    // Each segment's first zone, and whether a second zone has claimed it already.
    let mut owners: HashMap<Segment, (usize, bool)> = HashMap::new();
    let mut shared: HashMap<(usize, usize), f64> = HashMap::new();
    for (z, zone) in zones.iter().enumerate() {
        for poly in &zone.shape {
            for ring in std::iter::once(poly.exterior()).chain(poly.interiors()) {
                for w in ring.0.windows(2) {
                    let (a, b) = (key(w[0]), key(w[1]));
                    if a == b {
                        continue;
                    }
                    let k = if a < b { (a, b) } else { (b, a) };
                    let pa = proj.project(LatLon {
                        lat: w[0].y,
                        lon: w[0].x,
                    });
                    let pb = proj.project(LatLon {
                        lat: w[1].y,
                        lon: w[1].x,
                    });
                    let len = pa.distance(pb);
                    let e = owners.entry(k).or_insert((z, false));
                    if e.0 != z && !e.1 {
                        e.1 = true;
                        let pair = (e.0.min(z), e.0.max(z));
                        *shared.entry(pair).or_default() += len;
                    }
                }
            }
        }
    }
    let mut out: Vec<(usize, usize, f64)> = shared
        .into_iter()
        .filter(|&(_, m)| m >= min_shared_m)
        .map(|((a, b), m)| (a, b, m))
        .collect();
    out.sort_by_key(|l| (l.0, l.1));
    out
}

/// Writes the zone network as OSMnx node-link JSON: a node per zone at its centroid (`id`: the
/// zone ids when all are distinct integers, else every zone's index; the zone id as `name`), a link each way
/// per adjacent pair with `length` = centroid distance x `detour` and `travel_time` = length /
/// `speed_kmh`.
///
/// # Errors
/// The file cannot be written.
pub fn write_osmnx(
    path: &Path,
    zones: &[Zone],
    links: &[(usize, usize, f64)],
    detour: f64,
    speed_kmh: f64,
) -> Result<(), Error> {
    let proj = Projection::new(
        zones
            .first()
            .map_or(LatLon { lat: 0.0, lon: 0.0 }, |z| z.centroid),
    );
    // The zones' own ids where every one is an integer and no two are the same number ("1" and
    // "01" are), else their indices for all: a mix could give two nodes one id. `name` keeps
    // the zone's id either way.
    let own: Option<Vec<i64>> = zones.iter().map(|z| z.id.parse().ok()).collect();
    let distinct =
        |ids: &Vec<i64>| ids.iter().collect::<std::collections::HashSet<_>>().len() == ids.len();
    let ids: Vec<i64> = own
        .filter(distinct)
        .unwrap_or_else(|| (0..zones.len() as i64).collect());
    let nodes: Vec<serde_json::Value> = zones
        .iter()
        .zip(&ids)
        .map(|(z, id)| serde_json::json!({"id": id, "x": z.centroid.lon, "y": z.centroid.lat, "name": z.id}))
        .collect();
    let mut out_links = Vec::with_capacity(links.len() * 2);
    for &(a, b, shared_m) in links {
        let d = proj
            .project(zones[a].centroid)
            .distance(proj.project(zones[b].centroid))
            * detour;
        let t = d / (speed_kmh / 3.6);
        for (s, e) in [(a, b), (b, a)] {
            out_links.push(serde_json::json!({
                "source": ids[s], "target": ids[e], "key": 0,
                "length": d, "travel_time": t, "shared_boundary_m": shared_m,
            }));
        }
    }
    let doc = serde_json::json!({
        "directed": true, "multigraph": true,
        "graph": {"created_with": "fleetrl network build"},
        "nodes": nodes, "links": out_links,
    });
    std::fs::write(
        path,
        serde_json::to_string(&doc).expect("JSON values serialize"),
    )
    .map_err(|source| Error::Io {
        path: path.display().to_string(),
        source,
    })
}
