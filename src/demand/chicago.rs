//! The Chicago Loop scenario (`chicago-loop`): the paper's ~5 x 5 mile box near downtown on a
//! network of census-tract centroids, with a day of demand built from real distributions.
//!
//! The paper's exact trip table (Chicago TNP trips of Friday 2019-09-13) is not available
//! offline, so the day is *synthetic demand from real distributions* (`data/chicago/`):
//! - **Network**: the 2010 census tracts whose centroid lies in the box lat 41.86..41.93,
//!   lon -87.69..-87.60 (95 tracts; the box the data README recommends, 7.8 x 7.5 km, which is
//!   the paper's ~5 x 5 miles); tracts sharing a boundary longer than ~10 m are linked both
//!   ways (corner-only touches, < 1 m of shared boundary, are not); the largest strongly
//!   connected component is kept.
//! - **Travel times**: edge time at hour h = straight-line length x [`DETOUR`] / TNP average
//!   speed of hour h x a factor `k` fitted so the network's shortest-path times match the real
//!   taxi trips between tracts of the box (median ratio over half of them); the other half is
//!   held out and [`Calibration`] reports how well it is reproduced.
//! - **Demand**: `trips` requests (default 150,493, the paper's training day); hour of day
//!   drawn from the TNP trips-by-hour profile (reshaped for the Saturday and Tuesday variants),
//!   the time uniform within the hour (the paper spreads its 15-minute timestamps uniformly, so
//!   the two are the same); the origin-destination tract pair drawn from the real taxi trips of
//!   the box that started within an hour of it (so where trips go shifts over the day as it did).
//!   Sampling 1% or 10% of that day (`--trips 1500`) samples it uniformly, as the paper did.

use super::Trip;
use super::import::{self, ImportReport};
use super::source::FileSource;
use super::tracts::DETOUR;
use super::tracts::{Tract, read_adjacency, read_all_tracts, read_speeds};
use crate::geom::{BBox, LatLon, Point, Projection};
use crate::grid::Grid;
use crate::network::{EdgeTime, NetworkBuilder, NodeId, RoadNetwork};
use rand::distr::weighted::WeightedIndex;
use rand::{RngExt, SeedableRng};
use serde::Serialize;
use std::collections::HashMap;
use std::path::Path;
use std::sync::Arc;

/// The box, degrees.
pub const LAT: (f64, f64) = (41.86, 41.93);
pub const LON: (f64, f64) = (-87.69, -87.60);
/// Trips of the paper's training day in its box.
pub const PAPER_DAY_TRIPS: usize = 150_493;
/// Real trips an edge must carry to get its own travel-time factor.
pub const MIN_TRIPS_PER_EDGE: usize = 20;
/// Rounds of per-edge factor updates.
const CALIBRATION_ROUNDS: usize = 8;

/// Which day the demand imitates.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub enum Day {
    /// The paper's training day type.
    Friday,
    /// Late nights, a late and flat morning, no commute peaks.
    Saturday,
    /// A weekday with sharper commute peaks and a quiet late evening.
    Tuesday,
}

impl Day {
    pub fn name(self) -> &'static str {
        match self {
            Day::Friday => "chicago-loop",
            Day::Saturday => "chicago-loop-saturday",
            Day::Tuesday => "chicago-loop-tuesday",
        }
    }

    /// Multipliers of the TNP hourly profile for this day.
    pub fn reshape(self) -> [f64; 24] {
        match self {
            Day::Friday => [1.0; 24],
            Day::Saturday => [
                2.2, 2.4, 2.6, 2.2, 1.2, 0.6, 0.4, 0.35, 0.4, 0.6, 0.9, 1.1, 1.2, 1.2, 1.1, 1.0,
                1.0, 0.9, 0.9, 1.0, 1.1, 1.3, 1.5, 1.8,
            ],
            Day::Tuesday => [
                0.5, 0.4, 0.4, 0.5, 0.8, 1.0, 1.2, 1.35, 1.4, 1.2, 1.0, 1.0, 1.0, 1.0, 1.0, 1.1,
                1.2, 1.35, 1.3, 1.0, 0.8, 0.7, 0.6, 0.55,
            ],
        }
    }
}

/// How well the calibrated network reproduces held-out real trip times.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Calibration {
    /// Fitted factor on `length x DETOUR / TNP speed`.
    pub k: f64,
    pub fit_trips: usize,
    pub held_out_trips: usize,
    /// Edges driven by at least [`MIN_TRIPS_PER_EDGE`] fitted trips, which got their own factor.
    pub edges_calibrated: usize,
    pub edges: usize,
    /// Held-out error with the city-wide factor alone, minutes.
    pub global_only_median_abs_error_min: f64,
    /// Median |network time - observed| over the held-out trips, minutes.
    pub median_abs_error_min: f64,
    /// Median |network time - observed| / observed over the held-out trips.
    pub median_rel_error: f64,
}

/// Everything the Chicago Loop loads.
pub struct ChicagoLoop {
    pub source: FileSource,
    pub calibration: Calibration,
    pub taxi_report: ImportReport,
    pub dropped_tracts: usize,
    /// Network node of each tract (2010 GEOID).
    pub tract_node: HashMap<u64, NodeId>,
}

fn read_tracts(dir: &Path) -> Result<Vec<Tract>, import::Error> {
    Ok(read_all_tracts(dir)?
        .into_iter()
        .filter(|t| (LAT.0..=LAT.1).contains(&t.ll.lat) && (LON.0..=LON.1).contains(&t.ll.lon))
        .collect())
}

fn build_network(
    tracts: &[Tract],
    adjacency: &[(u64, u64)],
    speed: &[f64; 24],
    k: f64,
    edge_factor: &HashMap<(u64, u64), f64>,
    proj: Projection,
) -> Result<(RoadNetwork, Vec<u64>, usize), import::Error> {
    let mut b = NetworkBuilder::new().projection(proj);
    let mut index = HashMap::new();
    for t in tracts {
        index.insert(t.geoid, b.add_node(proj.project(t.ll)));
    }
    for &(a, c) in adjacency {
        let (Some(&na), Some(&nc)) = (index.get(&a), index.get(&c)) else {
            continue;
        };
        let len = b.point(na).distance(b.point(nc)) * DETOUR;
        for (from, to, ga, gc) in [(na, nc, a, c), (nc, na, c, a)] {
            let f = edge_factor.get(&(ga, gc)).copied().unwrap_or(1.0);
            let times: [f32; 24] = std::array::from_fn(|h| (len / speed[h] * k * f) as f32);
            b.add_edge(from, to, len as f32, EdgeTime::Hourly(times));
        }
    }
    let kept = b.keep_largest_strongly_connected();
    let geoids: Vec<u64> = kept.iter().map(|n| tracts[n.idx()].geoid).collect();
    let dropped = tracts.len() - kept.len();
    let net = b.build().map_err(|source| import::Error::Network {
        path: "data/chicago/tract_adjacency.csv".into(),
        source,
    })?;
    Ok((net, geoids, dropped))
}

/// Loads the network, calibrates it and builds the day.
///
/// # Errors
/// Missing or malformed files under `data_dir/chicago/`.
pub fn load(
    data_dir: &Path,
    day: Day,
    trips: usize,
    seed: u64,
) -> Result<ChicagoLoop, import::Error> {
    let dir = data_dir.join("chicago");
    let tracts = read_tracts(&dir)?;
    let in_box: HashMap<u64, usize> = tracts
        .iter()
        .enumerate()
        .map(|(i, t)| (t.geoid, i))
        .collect();
    let adjacency: Vec<(u64, u64)> = read_adjacency(&dir)?
        .into_iter()
        .filter(|(a, c)| in_box.contains_key(a) && in_box.contains_key(c))
        .collect();
    let (counts, speed) = read_speeds(&dir)?;
    let proj = Projection::new(LatLon {
        lat: (LAT.0 + LAT.1) / 2.0,
        lon: (LON.0 + LON.1) / 2.0,
    });
    let unit = HashMap::new();
    let (net1, geoids, dropped_tracts) =
        build_network(&tracts, &adjacency, &speed, 1.0, &unit, proj)?;
    let node_of: HashMap<u64, NodeId> = geoids
        .iter()
        .enumerate()
        .map(|(i, &g)| (g, NodeId(i as u32)))
        .collect();

    let (observed, taxi_report) =
        import::chicago_trips(&dir.join("taxi_trips_sample.csv"), &net1, &node_of)?;
    // Calibrate on the even rows, hold out the odd ones.
    let (mut fit, mut held) = (Vec::new(), Vec::new());
    for (i, t) in observed.iter().enumerate() {
        if let Some(secs) = t.seconds
            && t.origin != t.destination
        {
            if i % 2 == 0 {
                fit.push((*t, secs))
            } else {
                held.push((*t, secs))
            }
        }
    }
    // 1. One city-wide factor: the fallback wherever pairs are sparse.
    let k = median(
        fit.iter()
            .map(|(t, o)| o / net1.travel_time_s(t.origin, t.destination, t.time_s))
            .collect(),
    )
    .unwrap_or(1.0);
    // 2. Per-edge factors where enough real trips drive an edge: damped multiplicative updates
    //    of the mean log error of the trips through it, bounded to 0.5..2.
    let paths: Vec<Vec<crate::network::EdgeId>> = fit
        .iter()
        .map(|(t, _)| net1.path(t.origin, t.destination, t.time_s))
        .collect();
    let mut factor = vec![1.0f64; net1.edge_count()];
    let mut calibrated = vec![false; net1.edge_count()];
    for _ in 0..CALIBRATION_ROUNDS {
        let mut sum = vec![0.0f64; net1.edge_count()];
        let mut n = vec![0usize; net1.edge_count()];
        for ((t, observed_s), path) in fit.iter().zip(&paths) {
            let hour = crate::network::hour_of(t.time_s);
            let model: f64 = path
                .iter()
                .map(|&e| net1.edge_time_s(e, hour) as f64 * k * factor[e.idx()])
                .sum();
            let r = (observed_s / model).ln();
            for &e in path {
                sum[e.idx()] += r;
                n[e.idx()] += 1;
            }
        }
        for (e, f) in factor.iter_mut().enumerate() {
            if n[e] >= MIN_TRIPS_PER_EDGE {
                *f = (*f * (0.5 * sum[e] / n[e] as f64).exp()).clamp(0.5, 2.0);
                calibrated[e] = true;
            }
        }
    }
    let edge_factor: HashMap<(u64, u64), f64> = factor
        .iter()
        .enumerate()
        .map(|(e, &f)| {
            let (a, c) = net1.edge_endpoints(crate::network::EdgeId(e as u32));
            ((geoids[a.idx()], geoids[c.idx()]), f)
        })
        .collect();
    let (network, _, _) = build_network(&tracts, &adjacency, &speed, k, &edge_factor, proj)?;
    let errors = |net: &RoadNetwork, scale: f64| {
        let abs: Vec<f64> = held
            .iter()
            .map(|(t, o)| (scale * net.travel_time_s(t.origin, t.destination, t.time_s) - o).abs())
            .collect();
        let rel = held.iter().zip(&abs).map(|((_, o), a)| a / o).collect();
        (
            median(abs.iter().map(|a| a / 60.0).collect()).unwrap_or(f64::NAN),
            median(rel).unwrap_or(f64::NAN),
        )
    };
    let (global_abs, _) = errors(&net1, k);
    let (abs, rel) = errors(&network, 1.0);
    let calibration = Calibration {
        k,
        fit_trips: fit.len(),
        held_out_trips: held.len(),
        edges_calibrated: calibrated.iter().filter(|&&c| c).count(),
        edges: calibrated.len(),
        global_only_median_abs_error_min: global_abs,
        median_abs_error_min: abs,
        median_rel_error: rel,
    };

    // Origin-destination pairs by start hour.
    let mut by_hour: Vec<Vec<(NodeId, NodeId)>> = vec![Vec::new(); 24];
    for t in &observed {
        by_hour[((t.time_s / 3600.0) as usize).min(23)].push((t.origin, t.destination));
    }
    let mut pools: Vec<Vec<(NodeId, NodeId)>> = Vec::with_capacity(24);
    for h in 0..24 {
        // Trips that started within an hour of h; wider when that is too thin.
        let mut pool = Vec::new();
        let mut w = 1;
        while pool.len() < 50 && w <= 12 {
            pool.clear();
            for d in 0..=2 * w {
                pool.extend_from_slice(&by_hour[(h + 24 + d - w) % 24]);
            }
            w += 1;
        }
        pools.push(pool);
    }
    let day_trips = sample_day(&pools, &counts, day.reshape(), trips, seed, day);
    // t-SAR and MCF forecast a Saturday or a Tuesday from the Friday, as the paper did.
    let training_pool = (day != Day::Friday).then(|| {
        sample_day(
            &pools,
            &counts,
            Day::Friday.reshape(),
            trips,
            seed,
            Day::Friday,
        )
    });
    let grid = grid_of(proj);
    Ok(ChicagoLoop {
        source: FileSource {
            name: day.name().into(),
            network: Arc::new(network),
            grid,
            trips: day_trips,
            training_trips: 1_500,
            training_pool,
        },
        calibration,
        taxi_report,
        dropped_tracts,
        tract_node: node_of,
    })
}

/// `trips` requests: hours from the TNP profile times `reshape`, OD pairs from `pools[hour]`.
fn sample_day(
    pools: &[Vec<(NodeId, NodeId)>],
    counts: &[f64; 24],
    reshape: [f64; 24],
    trips: usize,
    seed: u64,
    day: Day,
) -> Vec<Trip> {
    let hours = WeightedIndex::new((0..24).map(|h| counts[h] * reshape[h])).expect("positive");
    let mut rng = crate::rng::SimRng::seed_from_u64(seed ^ 0x6368_6963_6167_6f00 ^ day as u64);
    let mut day_trips = Vec::with_capacity(trips);
    for _ in 0..trips {
        let h = rng.sample(&hours);
        let pool = &pools[h];
        let (origin, destination) = pool[rng.random_range(0..pool.len())];
        day_trips.push(Trip {
            time_s: (h as f64 + rng.random::<f64>()) * 3600.0,
            origin,
            destination,
            passengers: 1,
        });
    }
    day_trips
}

/// The 5 x 5 grid over the box (cells of ~1.6 x 1.5 km, about a mile).
pub fn grid_of(proj: Projection) -> Grid {
    let a = proj.project(LatLon {
        lat: LAT.0,
        lon: LON.0,
    });
    let b = proj.project(LatLon {
        lat: LAT.1,
        lon: LON.1,
    });
    Grid::new(5, 5, BBox::new(Point::new(a.x, a.y), Point::new(b.x, b.y)))
        .expect("the box has an area")
}

fn median(mut v: Vec<f64>) -> Option<f64> {
    v.retain(|x| x.is_finite());
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    Some(v[v.len() / 2])
}
