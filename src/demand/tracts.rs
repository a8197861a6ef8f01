//! Chicago's census tracts as a whole (`data/chicago/`): every tract centroid, the links between
//! tracts that touch and the city's TNP speeds by hour. The chicago-loop scenario
//! ([`super::chicago`]) cuts its box from them, and the `worlds-tracts` family
//! ([`super::worlds`]) its cities.

use super::import;
use crate::geom::LatLon;
use std::path::Path;

/// Road distance over straight-line distance between adjacent tract centroids.
pub const DETOUR: f64 = 1.3;
/// Shared boundary, degrees, below which two tracts only touch at a corner (~10 m).
pub const MIN_SHARED_DEG: f64 = 1e-4;

/// One tract: its 2010 GEOID and centroid.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Tract {
    pub geoid: u64,
    pub ll: LatLon,
}

/// Every tract centroid of the city.
pub(crate) fn read_all_tracts(dir: &Path) -> Result<Vec<Tract>, import::Error> {
    let path = dir.join("tract_centroids.csv");
    let rows = import::csv_rows(&path, &["geoid10", "centroid_lat", "centroid_lon"])?;
    Ok(rows
        .into_iter()
        .filter_map(|r| {
            let geoid = r[0].parse().ok()?;
            let (lat, lon) = (r[1].parse().ok()?, r[2].parse().ok()?);
            Some(Tract {
                geoid,
                ll: LatLon { lat, lon },
            })
        })
        .collect())
}

/// Pairs of tracts that share more than a corner ([`MIN_SHARED_DEG`]), as listed (one way).
pub(crate) fn read_adjacency(dir: &Path) -> Result<Vec<(u64, u64)>, import::Error> {
    Ok(import::csv_rows(
        &dir.join("tract_adjacency.csv"),
        &["geoid_a", "geoid_b", "shared_len_deg"],
    )?
    .into_iter()
    .filter_map(|r| {
        let (a, c): (u64, u64) = (r[0].parse().ok()?, r[1].parse().ok()?);
        let shared: f64 = r[2].parse().ok()?;
        (shared > MIN_SHARED_DEG).then_some((a, c))
    })
    .collect())
}

/// The whole city's tracts, the links between those that touch and the TNP speeds by hour:
/// what the `worlds-tracts` family ([`crate::demand::worlds`]) cuts its cities from.
pub struct Atlas {
    /// Every tract.
    pub tracts: Vec<Tract>,
    /// Tracts sharing a boundary, one way each.
    pub adjacency: Vec<(u64, u64)>,
    /// TNP average trip speed by hour, metres per second.
    pub speed: [f64; 24],
}

/// Reads the [`Atlas`] from `data_dir/chicago/`.
///
/// # Errors
/// Missing or malformed files under `data_dir/chicago/`.
pub fn atlas(data_dir: &Path) -> Result<Atlas, import::Error> {
    let dir = data_dir.join("chicago");
    let (_, speed) = read_speeds(&dir)?;
    Ok(Atlas {
        tracts: read_all_tracts(&dir)?,
        adjacency: read_adjacency(&dir)?,
        speed,
    })
}

/// TNP average trip speed by hour, metres per second.
pub(crate) fn read_speeds(dir: &Path) -> Result<([f64; 24], [f64; 24]), import::Error> {
    let path = dir.join("tnp_hourly_2019_02.csv");
    let rows = import::csv_rows(&path, &["hour", "trip_count", "miles_per_hour"])?;
    let mut counts = [0.0; 24];
    let mut speed = [0.0; 24];
    for r in rows {
        if let (Ok(h), Ok(c), Ok(mph)) = (r[0].parse::<usize>(), r[1].parse(), r[2].parse::<f64>())
            && h < 24
        {
            counts[h] = c;
            speed[h] = mph * 0.44704;
        }
    }
    if speed.iter().any(|s| s.is_nan() || *s <= 0.0) || counts.iter().all(|&c| c == 0.0) {
        return Err(import::Error::Format {
            path: path.display().to_string(),
            message: "needs a trip_count and a positive miles_per_hour for each hour 0..23".into(),
        });
    }
    Ok((counts, speed))
}
