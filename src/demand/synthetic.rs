//! A synthetic city that needs no files: a jittered lattice road network and a day of demand
//! with a real diurnal volume profile and hotspots that move over the day.
//!
//! The network is `side x side` nodes over an `extent_m` square (default 10 x 10 over 8 km, the
//! paper's ~5 x 5 mile box), each node linked both ways to its 4 lattice neighbours. Edge length
//! is the straight-line distance times a 1.2 detour factor. Speeds follow the hour of day:
//! Chicago's ride-hail average speed by hour ([`HOURLY_MPH`], 12 mph in the evening peak, 25+ at
//! night) times [`DOWNTOWN_SPEED_SHARE`] for a dense downtown, times a per-direction factor in
//! 0.8..1.2 (one routing profile, times that vary by hour).
//!
//! Demand: trip hours follow Chicago's ride-hail trips by hour ([`HOURLY_PROFILE`]); each origin
//! is drawn with probability `hotspot_share` from a Gaussian hotspot that circles the centre
//! once a day, with `core_share` from a static downtown core, otherwise uniformly over nodes;
//! destinations the same around where the hotspot will be `dest_offset_h` hours later (default
//! 12: the opposite side). So vehicles drain towards where trips end, away from where the next
//! ones start: the imbalance rebalancing exists for. The defaults put 1,500 trips / 100 vehicles
//! near saturation at the peaks, the paper's regime.

use super::{DAY_S, Scenario, Trip};
use crate::geom::{BBox, Point};
use crate::grid::Grid;
use crate::network::{EdgeTime, NetworkBuilder, NodeId, RoadNetwork};
use rand::distr::weighted::WeightedIndex;
use rand::rngs::Xoshiro256PlusPlus;
use rand::{RngExt, SeedableRng};
use rayon::prelude::*;
use std::sync::Arc;

/// Relative trip volume by hour of day: Chicago TNP (ride-hail) trips by hour, February 2019
/// (`data/chicago/tnp_hourly_2019_02.csv`, City of Chicago).
pub const HOURLY_PROFILE: [f64; 24] = [
    5273.0, 2962.0, 2006.0, 1631.0, 2517.0, 4903.0, 9270.0, 16283.0, 20138.0, 17026.0, 12347.0,
    11957.0, 13112.0, 13088.0, 13047.0, 15271.0, 17050.0, 20094.0, 23357.0, 22569.0, 19798.0,
    19087.0, 17294.0, 13045.0,
];

/// Average ride-hail trip speed by hour, miles per hour (same source): 12 mph in the evening
/// peak, 25+ at night.
pub const HOURLY_MPH: [f32; 24] = [
    22.27, 23.48, 22.10, 25.24, 27.66, 26.65, 19.34, 14.05, 12.23, 14.63, 17.35, 17.70, 17.37,
    17.31, 16.48, 14.81, 13.65, 11.95, 13.11, 16.03, 18.10, 19.16, 20.39, 21.23,
];

/// City-wide speeds are for whole trips (highways included); streets inside a dense downtown
/// box run at this share of them.
pub const DOWNTOWN_SPEED_SHARE: f32 = 0.55;

/// Parameters of the synthetic network.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct NetworkParams {
    /// Nodes per side of the lattice.
    pub side: usize,
    /// Side of the square area, metres.
    pub extent_m: f64,
    /// Seed of the jitter and edge speeds.
    pub seed: u64,
}

impl Default for NetworkParams {
    fn default() -> Self {
        Self {
            side: 10,
            extent_m: 8_000.0,
            seed: 0,
        }
    }
}

const DEST_OFFSET_H: f64 = 12.0;

/// Parameters of a synthetic day of demand.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DemandParams {
    pub trips: usize,
    /// Share of origins and destinations drawn from the static downtown core (centre).
    pub core_share: f64,
    /// Share drawn from the moving hotspots (origins around it, destinations around where it
    /// will be `dest_offset_h` later).
    pub hotspot_share: f64,
    /// Core standard deviation as a fraction of the extent.
    pub core_sigma: f64,
    /// Hotspot standard deviation as a fraction of the extent.
    pub hotspot_sigma: f64,
    /// Destinations gather where the origin hotspot will be this many hours later (12: the
    /// opposite side of the centre).
    pub dest_offset_h: f64,
    /// Seed of this day's trips: another seed is another day of the same city.
    pub seed: u64,
}

impl Default for DemandParams {
    fn default() -> Self {
        Self {
            trips: 1_500,
            core_share: 0.1,
            hotspot_share: 0.65,
            core_sigma: 0.15,
            hotspot_sigma: 0.12,
            dest_offset_h: DEST_OFFSET_H,
            seed: 0,
        }
    }
}

/// Builds the lattice network. O(side^2) nodes; next-hop columns O(n^2) bytes where kept.
pub fn network(p: NetworkParams) -> RoadNetwork {
    network_at_speed(p, DOWNTOWN_SPEED_SHARE)
}

/// [`network`] with streets at `speed_share` of the city-wide hourly speeds.
pub fn network_at_speed(p: NetworkParams, speed_share: f32) -> RoadNetwork {
    assert!(p.side >= 2, "a synthetic network needs at least 2x2 nodes");
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(p.seed ^ 0x6e65_7477_6f72_6b00);
    let spacing = p.extent_m / (p.side - 1) as f64;
    let mut b = NetworkBuilder::new();
    for iy in 0..p.side {
        for ix in 0..p.side {
            let jx = (rng.random::<f64>() - 0.5) * 0.4 * spacing;
            let jy = (rng.random::<f64>() - 0.5) * 0.4 * spacing;
            let x = (ix as f64 * spacing + jx).clamp(0.0, p.extent_m);
            let y = (iy as f64 * spacing + jy).clamp(0.0, p.extent_m);
            b.add_node(Point::new(x, y));
        }
    }
    let id = |ix: usize, iy: usize| NodeId((iy * p.side + ix) as u32);
    let link = |b: &mut NetworkBuilder, a: NodeId, c: NodeId, rng: &mut Xoshiro256PlusPlus| {
        let (pa, pc) = (b.point(a), b.point(c));
        let length = (pa.distance(pc) * 1.2) as f32;
        for (from, to) in [(a, c), (c, a)] {
            let edge_factor = 0.8 + 0.4 * rng.random::<f32>();
            let times: [f32; 24] = std::array::from_fn(|h| {
                let speed_ms = HOURLY_MPH[h] * 0.44704 * speed_share * edge_factor;
                length / speed_ms
            });
            b.add_edge(from, to, length, EdgeTime::Hourly(times));
        }
    };
    for iy in 0..p.side {
        for ix in 0..p.side {
            if ix + 1 < p.side {
                link(&mut b, id(ix, iy), id(ix + 1, iy), &mut rng);
            }
            if iy + 1 < p.side {
                link(&mut b, id(ix, iy), id(ix, iy + 1), &mut rng);
            }
        }
    }
    b.build().expect("a lattice is strongly connected")
}

/// The hotspot centre of origins at `time_s` (one turn around the centre a day).
pub fn hotspot(extent_m: f64, time_s: f64) -> Point {
    let theta = std::f64::consts::TAU * time_s / DAY_S;
    let c = extent_m / 2.0;
    let r = 0.3 * extent_m;
    Point::new(c + r * theta.cos(), c + r * theta.sin())
}

/// Per-node sampling weights: `core_share` around the centre, `hotspot_share` around `spot`,
/// the rest uniform.
fn node_weights(
    net: &RoadNetwork,
    extent_m: f64,
    core: &[f64],
    spot: Point,
    p: &DemandParams,
) -> WeightedIndex<f64> {
    let hot = kernel(net, spot, p.hotspot_sigma * extent_m);
    let uniform = (1.0 - p.core_share - p.hotspot_share).max(0.0) / net.node_count() as f64;
    WeightedIndex::new(
        core.iter()
            .zip(&hot)
            .map(|(c, h)| p.core_share * c + p.hotspot_share * h + uniform + 1e-12),
    )
    .expect("weights are positive")
}

/// A Gaussian kernel over the nodes around `centre` (standard deviation `sigma_m`), summing
/// to 1.
fn kernel(net: &RoadNetwork, centre: Point, sigma_m: f64) -> Vec<f64> {
    let k: Vec<f64> = net
        .points()
        .iter()
        .map(|q| (-q.distance2(centre) / (2.0 * sigma_m * sigma_m)).exp())
        .collect();
    let sum: f64 = k.iter().sum::<f64>().max(f64::MIN_POSITIVE);
    k.into_iter().map(|x| x / sum).collect()
}

/// A day of trips on `net` (any network whose nodes lie in `0..extent_m` squared).
pub fn demand(net: &RoadNetwork, extent_m: f64, p: DemandParams) -> Vec<Trip> {
    demand_by_hour(net, extent_m, p, &HOURLY_PROFILE)
}

/// [`demand`] with trip hours drawn from `profile` (relative volume by hour, positive).
pub fn demand_by_hour(
    net: &RoadNetwork,
    extent_m: f64,
    p: DemandParams,
    profile: &[f64; 24],
) -> Vec<Trip> {
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(p.seed ^ 0x6465_6d61_6e64_0000);
    let hours = WeightedIndex::new(profile).expect("positive profile");
    // Hotspots move continuously; sampling weights are refreshed every 15 minutes.
    let slots = 96;
    let slot_s = DAY_S / slots as f64;
    // The core's kernel once, the hotspots' in parallel (each the same sums in the same order
    // wherever it runs).
    let core = kernel(
        net,
        Point::new(extent_m / 2.0, extent_m / 2.0),
        p.core_sigma * extent_m,
    );
    let origin_w: Vec<_> = (0..slots)
        .into_par_iter()
        .map(|s| {
            let c = hotspot(extent_m, (s as f64 + 0.5) * slot_s);
            node_weights(net, extent_m, &core, c, &p)
        })
        .collect();
    let dest_w: Vec<_> = (0..slots)
        .into_par_iter()
        .map(|s| {
            let ahead = hotspot(
                extent_m,
                (s as f64 + 0.5) * slot_s + p.dest_offset_h * 3600.0,
            );
            node_weights(net, extent_m, &core, ahead, &p)
        })
        .collect();
    let passengers = WeightedIndex::new([70.0, 20.0, 7.0, 3.0]).expect("positive");
    let mut trips = Vec::with_capacity(p.trips);
    for _ in 0..p.trips {
        let hour = rng.sample(&hours);
        let time_s = (hour as f64 + rng.random::<f64>()) * 3600.0;
        let slot = ((time_s / slot_s) as usize).min(slots - 1);
        let origin = NodeId(rng.sample(&origin_w[slot]) as u32);
        let mut destination = NodeId(rng.sample(&dest_w[slot]) as u32);
        for _ in 0..8 {
            if destination != origin {
                break;
            }
            destination = NodeId(rng.sample(&dest_w[slot]) as u32);
        }
        trips.push(Trip {
            time_s,
            origin,
            destination,
            passengers: rng.sample(&passengers) as u8 + 1,
        });
    }
    trips
}

/// The synthetic network with its grid (nx x ny over the whole area).
pub fn city(net: NetworkParams, nx: usize, ny: usize) -> (Arc<RoadNetwork>, Grid) {
    let network = Arc::new(network(net));
    let bbox = BBox::new(Point::new(0.0, 0.0), Point::new(net.extent_m, net.extent_m));
    let grid = Grid::new(nx, ny, bbox).expect("positive extent");
    (network, grid)
}

/// A complete synthetic scenario.
pub fn scenario(network: Arc<RoadNetwork>, grid: Grid, extent_m: f64, p: DemandParams) -> Scenario {
    let trips = demand(&network, extent_m, p);
    Scenario::new(
        format!("synthetic-{}-day{}", p.trips, p.seed),
        network,
        grid,
        trips,
    )
    .expect("generated trips are valid")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn network_is_a_connected_lattice_with_hourly_times() {
        let net = network(NetworkParams::default());
        assert_eq!(net.node_count(), 100);
        assert_eq!(net.edge_count(), 2 * 2 * 9 * 10);
        assert_eq!(net.routing_profile_count(), 1);
        let e = net.out_edges(NodeId(0)).next().unwrap();
        let ratio = net.edge_time_s(e, 8) / net.edge_time_s(e, 3);
        assert!(
            (ratio - HOURLY_MPH[3] / HOURLY_MPH[8]).abs() < 1e-3,
            "{ratio}"
        );
        // Corner to corner is ~19 km of lattice at ~6 m/s at night: about 50 minutes.
        let t = net.travel_time_s(NodeId(0), NodeId(99), 3.0 * 3600.0);
        assert!((1800.0..5400.0).contains(&t), "{t}");
    }

    #[test]
    fn demand_follows_the_profile_and_is_seeded() {
        let net = network(NetworkParams::default());
        let p = DemandParams {
            trips: 20_000,
            ..Default::default()
        };
        let a = demand(&net, 8000.0, p);
        assert_eq!(a, demand(&net, 8000.0, p));
        assert_ne!(a, demand(&net, 8000.0, DemandParams { seed: 1, ..p }));
        let mut by_hour = [0usize; 24];
        for t in &a {
            by_hour[(t.time_s / 3600.0) as usize] += 1;
            assert_ne!(t.origin, t.destination);
            assert!((1..=4).contains(&t.passengers));
        }
        assert!(by_hour[17] > 5 * by_hour[4], "{by_hour:?}");
        // Origins at 06:00 cluster around the hotspot (east of centre at midnight + 90 degrees).
        let c = hotspot(8000.0, 6.0 * 3600.0);
        let near = a
            .iter()
            .filter(|t| (6.0 * 3600.0..7.0 * 3600.0).contains(&t.time_s))
            .map(|t| net.point(t.origin).distance(c) < 2000.0)
            .collect::<Vec<_>>();
        let share = near.iter().filter(|&&x| x).count() as f64 / near.len() as f64;
        assert!(share > 0.5, "{share}");
    }
}
