//! Randomized training worlds: a family of generated cities, days and fleets, so that a policy
//! trained across it meets a real city as one more sample of the family (domain randomization).
//!
//! Each day seed draws a world:
//! - **the city**, one of [`CITIES`] (the seed picks it, so a city comes back with new days): a
//!   jittered lattice of 6 to 16 nodes a side whose 5 x 5 grid has cells of 0.5 to 2.5 km
//!   (log-uniform), streets at 45 to 90 % of the city-wide hourly speeds;
//! - **the demand**: 400 to 8,000 trips a day (log-uniform), the downtown core's share 0 to 40 %
//!   and its spread 6 to 30 % of the area, the moving hotspot's share 10 to 80 % and spread 6 to
//!   30 %, destinations gathering 0 to 12 h ahead of the hotspot, the hourly profile Chicago's
//!   shifted by -3 to +3 h and flattened by 0 to 60 %;
//! - **the window**: half the days whole, the others a part of 4 to 20 h starting at any hour
//!   (trips outside it dropped; the fleet waits where it was placed until the first request);
//! - **the fleet**: 0.015 to 0.15 vehicles per trip of the day's daily rate (log-uniform),
//!   from saturated (riders wait for assignment all day) to ample;
//! - **the dispatcher**: half the days the greedy nearest-vehicle dispatcher in arrival order,
//!   half a batched assignment every minute ([`crate::dispatch::BatchedNearest`]), so the
//!   advice stays good whoever serves it.
//!
//! t-SAR's forecast of a world's day is recorded on another day of the same city, window and
//! demand shape (1,500 trips), as for the other scenarios.
//!
//! The `worlds-tracts` family ([`Worlds::tracts`]) draws the same days on real street grain
//! instead of lattices: each of its [`TRACT_CITIES`] cities is a square box of 4 to 12 km
//! (cells of 0.8 to 2.4 km) cut anywhere from Chicago's census-tract network ([`TractCity`]:
//! the tracts whose centroid lies in it, linked where they touch, the lake and the city's edge
//! left empty as they are), at 50 to 100 % of the TNP hourly speeds. No box overlaps
//! [`HELD_OUT_LAT`] x [`HELD_OUT_LON`], the chicago-north box of the transfer table
//! (`scripts/transfer_data.py`), so that row stays unseen.

use super::import;
use super::synthetic::{self, DemandParams, HOURLY_PROFILE, NetworkParams};
use super::tracts::{self, Atlas, Tract};
use super::{Scenario, Trip};
use crate::dispatch::DispatcherKind;
use crate::geom::{BBox, LatLon, Point, Projection};
use crate::grid::Grid;
use crate::network::{EdgeTime, NetworkBuilder, RoadNetwork};
use rand::rngs::Xoshiro256PlusPlus;
use rand::{RngExt, SeedableRng};
use std::collections::HashMap;
use std::sync::{Arc, Mutex};

/// Distinct cities of the family.
pub const CITIES: u64 = 64;
/// Distinct cities of the `worlds-tracts` family.
pub const TRACT_CITIES: u64 = 48;
/// The transfer table's chicago-north box, degrees: no tract city overlaps it.
pub const HELD_OUT_LAT: (f64, f64) = (41.93, 42.02);
pub const HELD_OUT_LON: (f64, f64) = (-87.72, -87.63);
/// Fewest tracts a tract city keeps (boxes with fewer are drawn again).
pub const MIN_TRACTS: usize = 25;
/// A tract city's side, metres (five cells of 0.8 to 2.4 km), drawn log-uniform; boxes with
/// too few tracts are drawn again, which favours the larger sides (median about 7.9 km).
const TRACT_SIDE_M: (f64, f64) = (4_000.0, 12_000.0);
/// Boxes drawn for one city before the atlas is judged too thin for the family.
const MAX_TRACT_DRAWS: usize = 10_000;
/// Metres per degree of latitude.
const M_PER_DEG: f64 = 111_195.0;
/// The grid every world is seen through (the policy's).
pub const GRID: (usize, usize) = (5, 5);
/// Trips of the day t-SAR records its forecast on.
const TRAINING_TRIPS: usize = 1_500;
/// The forecast's day is another day of the same world: this far in seed.
const FORECAST_DAY_OFFSET: u64 = 1_000_003;

/// One city of the family.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CityParams {
    pub network: NetworkParams,
    pub speed_share: f32,
}

/// One day of a world: its city, demand, window and fleet.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DayParams {
    pub city: u64,
    /// Trips over a whole day at this day's rate (the window keeps its share of them).
    pub daily_trips: usize,
    pub demand: DemandParams,
    /// Hours the profile is shifted by (positive: later).
    pub profile_shift_h: i32,
    /// Share of the profile replaced by a flat one.
    pub profile_flat: f64,
    /// First hour of the window and its length in hours (0, 24: the whole day).
    pub start_h: u32,
    pub hours: u32,
    pub vehicles: usize,
    /// The dispatcher serving the day: greedy in arrival order, or batched (half the days).
    pub dispatcher: DispatcherKind,
}

fn log_uniform(rng: &mut Xoshiro256PlusPlus, lo: f64, hi: f64) -> f64 {
    (lo.ln() + rng.random::<f64>() * (hi.ln() - lo.ln())).exp()
}

fn uniform(rng: &mut Xoshiro256PlusPlus, lo: f64, hi: f64) -> f64 {
    lo + rng.random::<f64>() * (hi - lo)
}

impl CityParams {
    /// City `id` of the family.
    pub fn of(id: u64) -> Self {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(id ^ 0x6369_7479_0000_0000);
        let side = rng.random_range(6..=16usize);
        let cell_m = log_uniform(&mut rng, 500.0, 2_500.0);
        Self {
            network: NetworkParams {
                side,
                extent_m: cell_m * GRID.0 as f64,
                seed: id,
            },
            speed_share: uniform(&mut rng, 0.45, 0.9) as f32,
        }
    }
}

/// One city of the `worlds-tracts` family: a square box of Chicago's tracts.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TractCity {
    pub centre: LatLon,
    pub side_m: f64,
    /// Share of the TNP hourly speeds its links are driven at.
    pub speed_share: f64,
}

impl TractCity {
    /// The box's `(min_lat, max_lat)` and `(min_lon, max_lon)`.
    pub fn bounds(&self) -> ((f64, f64), (f64, f64)) {
        let dlat = self.side_m / 2.0 / M_PER_DEG;
        let dlon = self.side_m / 2.0 / (M_PER_DEG * self.centre.lat.to_radians().cos());
        (
            (self.centre.lat - dlat, self.centre.lat + dlat),
            (self.centre.lon - dlon, self.centre.lon + dlon),
        )
    }

    fn overlaps_held_out(&self) -> bool {
        let ((lat0, lat1), (lon0, lon1)) = self.bounds();
        lat0 < HELD_OUT_LAT.1
            && HELD_OUT_LAT.0 < lat1
            && lon0 < HELD_OUT_LON.1
            && HELD_OUT_LON.0 < lon1
    }

    /// City `id` and its network: boxes are drawn over the atlas's extent until one avoids the
    /// held-out box and keeps [`MIN_TRACTS`] tracts in its largest strongly connected part;
    /// `None` when `MAX_TRACT_DRAWS` (10,000) boxes do not (an atlas too small for the family).
    pub fn of(id: u64, atlas: &Atlas) -> Option<(Self, RoadNetwork)> {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(id ^ 0x7472_6163_7400_0000);
        let lat = atlas.tracts.iter().map(|t| t.ll.lat);
        let lon = atlas.tracts.iter().map(|t| t.ll.lon);
        let (lat0, lat1) = (
            lat.clone().fold(f64::MAX, f64::min),
            lat.fold(f64::MIN, f64::max),
        );
        let (lon0, lon1) = (
            lon.clone().fold(f64::MAX, f64::min),
            lon.fold(f64::MIN, f64::max),
        );
        for _ in 0..MAX_TRACT_DRAWS {
            let city = Self {
                centre: LatLon {
                    lat: uniform(&mut rng, lat0, lat1),
                    lon: uniform(&mut rng, lon0, lon1),
                },
                side_m: log_uniform(&mut rng, TRACT_SIDE_M.0, TRACT_SIDE_M.1),
                speed_share: uniform(&mut rng, 0.5, 1.0),
            };
            if city.overlaps_held_out() {
                continue;
            }
            if let Some(net) = city.network(atlas) {
                return Some((city, net));
            }
        }
        None
    }

    /// The box's tracts as nodes (metres from its south-west corner), links both ways between
    /// those that touch (straight line x [`tracts::DETOUR`], at this city's share of the TNP
    /// speeds); `None` when fewer than [`MIN_TRACTS`] stay connected.
    fn network(&self, atlas: &Atlas) -> Option<RoadNetwork> {
        let ((lat0, lat1), (lon0, lon1)) = self.bounds();
        let proj = Projection::new(self.centre);
        let half = self.side_m / 2.0;
        let mut b = NetworkBuilder::new();
        let mut index = HashMap::new();
        for &Tract { geoid, ll } in &atlas.tracts {
            if (lat0..lat1).contains(&ll.lat) && (lon0..lon1).contains(&ll.lon) {
                let p = proj.project(ll);
                let p = Point::new(
                    (p.x + half).clamp(0.0, self.side_m),
                    (p.y + half).clamp(0.0, self.side_m),
                );
                index.insert(geoid, b.add_node(p));
            }
        }
        if index.len() < MIN_TRACTS {
            return None;
        }
        for &(a, c) in &atlas.adjacency {
            let (Some(&na), Some(&nc)) = (index.get(&a), index.get(&c)) else {
                continue;
            };
            let len = b.point(na).distance(b.point(nc)) * tracts::DETOUR;
            let times: [f32; 24] =
                std::array::from_fn(|h| (len / (atlas.speed[h] * self.speed_share)) as f32);
            for (from, to) in [(na, nc), (nc, na)] {
                b.add_edge(from, to, len as f32, EdgeTime::Hourly(times));
            }
        }
        if b.keep_largest_strongly_connected().len() < MIN_TRACTS {
            return None;
        }
        b.build().ok()
    }
}

impl DayParams {
    /// The world of day `seed`.
    pub fn of(seed: u64) -> Self {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed ^ 0x776f_726c_6400_0000);
        let city = seed % CITIES;
        let daily_trips = log_uniform(&mut rng, 400.0, 8_000.0).round() as usize;
        let core_share = uniform(&mut rng, 0.0, 0.4);
        let hotspot_share = uniform(&mut rng, 0.1, 0.8).min(0.95 - core_share);
        let demand = DemandParams {
            trips: daily_trips,
            core_share,
            hotspot_share,
            core_sigma: uniform(&mut rng, 0.06, 0.3),
            hotspot_sigma: uniform(&mut rng, 0.06, 0.3),
            dest_offset_h: uniform(&mut rng, 0.0, 12.0),
            seed,
        };
        let profile_shift_h = rng.random_range(-3..=3);
        let profile_flat = uniform(&mut rng, 0.0, 0.6);
        let (start_h, hours) = if rng.random::<f64>() < 0.5 {
            (0, 24)
        } else {
            let hours = rng.random_range(4..=20u32);
            (rng.random_range(0..=24 - hours), hours)
        };
        let per_trip = log_uniform(&mut rng, 0.015, 0.15);
        let vehicles = ((daily_trips as f64 * per_trip).round() as usize).max(3);
        let dispatcher = if rng.random::<f64>() < 0.5 {
            DispatcherKind::Greedy
        } else {
            DispatcherKind::Batched
        };
        Self {
            city,
            daily_trips,
            demand,
            profile_shift_h,
            profile_flat,
            start_h,
            hours,
            vehicles,
            dispatcher,
        }
    }

    /// The relative trip volume by hour: Chicago's shifted and flattened.
    pub fn profile(&self) -> [f64; 24] {
        let mean = HOURLY_PROFILE.iter().sum::<f64>() / 24.0;
        std::array::from_fn(|h| {
            let from = (h as i32 - self.profile_shift_h).rem_euclid(24) as usize;
            (1.0 - self.profile_flat) * HOURLY_PROFILE[from] + self.profile_flat * mean
        })
    }

    fn keeps(&self, t: &Trip) -> bool {
        let h = t.time_s / 3600.0;
        h >= self.start_h as f64 && h < (self.start_h + self.hours) as f64
    }
}

/// Where a family's cities come from.
enum Family {
    /// Jittered lattices ([`CityParams`]).
    Lattice,
    /// Boxes of Chicago's tract network ([`TractCity`]).
    Tracts(Arc<Atlas>),
}

/// A built city: its network and the side of its square box, metres.
type City = (Arc<RoadNetwork>, f64);

/// The family: cities built once each and shared by their days.
pub struct Worlds {
    family: Family,
    cities: Mutex<HashMap<u64, City>>,
    first: Arc<RoadNetwork>,
}

impl Default for Worlds {
    fn default() -> Self {
        Self::new()
    }
}

impl Worlds {
    /// The lattice family (`worlds`).
    pub fn new() -> Self {
        let first = Self::build_city(&Family::Lattice, 0);
        Self::of(Family::Lattice, first)
    }

    /// The tract family (`worlds-tracts`): the same days in boxes of `atlas`.
    ///
    /// # Errors
    /// [`import::Error::Format`] when `atlas` has no box of [`MIN_TRACTS`] connected tracts
    /// outside the held-out one.
    pub fn tracts(atlas: Atlas) -> Result<Self, import::Error> {
        let Some((city, net)) = TractCity::of(0, &atlas) else {
            return Err(import::Error::Format {
                path: "chicago/tract_centroids.csv".into(),
                message: format!(
                    "no square box of 4-12 km outside the held-out chicago-north box holds \
                     {MIN_TRACTS} connected tracts ({} tracts in all)",
                    atlas.tracts.len()
                ),
            });
        };
        let first = (Arc::new(net.with_columns(true)), city.side_m);
        Ok(Self::of(Family::Tracts(Arc::new(atlas)), first))
    }

    /// The family with city 0, `first`, built.
    fn of(family: Family, first: City) -> Self {
        let network = Arc::clone(&first.0);
        let cities = Mutex::new(HashMap::from([(0, first)]));
        Self {
            family,
            cities,
            first: network,
        }
    }

    /// The family's name: the scenario's.
    pub fn name(&self) -> &'static str {
        match self.family {
            Family::Lattice => "worlds",
            Family::Tracts(_) => "worlds-tracts",
        }
    }

    /// Distinct cities of the family.
    pub fn cities(&self) -> u64 {
        match self.family {
            Family::Lattice => CITIES,
            Family::Tracts(_) => TRACT_CITIES,
        }
    }

    fn build_city(family: &Family, id: u64) -> City {
        match family {
            Family::Lattice => {
                let c = CityParams::of(id);
                let net = synthetic::network_at_speed(c.network, c.speed_share);
                (Arc::new(net.with_columns(true)), c.network.extent_m)
            }
            Family::Tracts(atlas) => {
                // About a third of the draws qualify on the bundled atlas, and `tracts` checked
                // that this one gives city 0 a box.
                let (c, net) = TractCity::of(id, atlas)
                    .expect("an atlas that gives city 0 a box gives every city one");
                (Arc::new(net.with_columns(true)), c.side_m)
            }
        }
    }

    /// The road network of city `id` and its box's side (next-hop columns kept: the cities
    /// are small).
    pub fn city(&self, id: u64) -> (Arc<RoadNetwork>, f64) {
        let mut cities = self.cities.lock().expect("no panic holds the lock");
        let (net, side) = cities
            .entry(id)
            .or_insert_with(|| Self::build_city(&self.family, id));
        (Arc::clone(net), *side)
    }

    /// The road network of city `id`.
    pub fn network(&self, id: u64) -> Arc<RoadNetwork> {
        self.city(id).0
    }

    /// City 0's network, for callers that want one network.
    pub fn first_network(&self) -> &RoadNetwork {
        &self.first
    }

    /// The city of day `seed`.
    pub fn city_of(&self, seed: u64) -> u64 {
        seed % self.cities()
    }

    fn build(&self, p: &DayParams, trips: usize, seed: u64, name: &str) -> Scenario {
        let (network, extent) = self.city(p.city);
        let grid = Grid::new(
            GRID.0,
            GRID.1,
            BBox::new(Point::new(0.0, 0.0), Point::new(extent, extent)),
        )
        .expect("positive extent");
        let demand = DemandParams {
            trips,
            seed,
            ..p.demand
        };
        let mut kept: Vec<Trip> = synthetic::demand_by_hour(&network, extent, demand, &p.profile())
            .into_iter()
            .filter(|t| p.keeps(t))
            .collect();
        if kept.is_empty() {
            // A tiny window of a small day: one trip keeps the day valid.
            let t0 = (p.start_h as f64 + 0.5) * 3600.0;
            kept.push(Trip {
                time_s: t0,
                origin: crate::network::NodeId(0),
                destination: crate::network::NodeId(network.node_count() as u32 - 1),
                passengers: 1,
            });
        }
        Scenario::new(name, network, grid, kept).expect("generated trips are valid")
    }

    /// The world of day `seed` in this family ([`DayParams::of`], its city one of the
    /// family's).
    pub fn params(&self, seed: u64) -> DayParams {
        DayParams {
            city: self.city_of(seed),
            ..DayParams::of(seed)
        }
    }

    /// Day `seed`: its world's trips in its window.
    pub fn day(&self, seed: u64) -> Scenario {
        let p = self.params(seed);
        self.build(
            &p,
            p.daily_trips,
            seed,
            &format!("{}-city{}-day{seed}", self.name(), p.city),
        )
    }

    /// The day t-SAR records its forecast for day `seed` on: the same city, demand shape and
    /// window, another day, `TRAINING_TRIPS` (1,500) trips.
    pub fn forecast_day(&self, seed: u64) -> Scenario {
        let p = self.params(seed);
        self.build(
            &p,
            TRAINING_TRIPS,
            seed.wrapping_add(FORECAST_DAY_OFFSET),
            &format!("{}-city{}-forecast{seed}", self.name(), p.city),
        )
    }

    /// The history an operator would have for day `seed`: `days` other days of the same
    /// world, each of the day's size, pooled into one (`days` x its trips; t-SAR's forecast
    /// rescales it to the day). `auto` replays halves of it: with two days or more, each half
    /// is a day of the scored day's size.
    pub fn history_day(&self, seed: u64, days: usize) -> Scenario {
        let p = self.params(seed);
        self.build(
            &p,
            days * p.daily_trips,
            seed.wrapping_add(FORECAST_DAY_OFFSET),
            &format!("{}-city{}-history{seed}x{days}", self.name(), p.city),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_seed_is_one_world_and_the_family_is_wide() {
        let a = DayParams::of(7);
        assert_eq!(a, DayParams::of(7));
        let days: Vec<DayParams> = (0..400).map(DayParams::of).collect();
        let cells: Vec<f64> = (0..CITIES)
            .map(|c| CityParams::of(c).network.extent_m / GRID.0 as f64)
            .collect();
        assert!(cells.iter().any(|&m| m < 800.0) && cells.iter().any(|&m| m > 2_000.0));
        let per_trip: Vec<f64> = days
            .iter()
            .map(|d| d.vehicles as f64 / d.daily_trips as f64)
            .collect();
        assert!(per_trip.iter().any(|&r| r < 0.02) && per_trip.iter().any(|&r| r > 0.1));
        let partial = days.iter().filter(|d| d.hours < 24).count();
        assert!((150..250).contains(&partial), "{partial}");
        assert!(
            days.iter()
                .all(|d| d.start_h + d.hours <= 24 && d.hours >= 4)
        );
        let batched = days
            .iter()
            .filter(|d| d.dispatcher == DispatcherKind::Batched)
            .count();
        assert!((150..250).contains(&batched), "{batched}");
    }

    #[test]
    fn tract_cities_are_real_boxes_that_never_touch_the_held_out_one() {
        let atlas = tracts::atlas(&crate::scenario::default_data_dir()).unwrap();
        let (lat, lon) = (
            (HELD_OUT_LAT.0 + HELD_OUT_LAT.1) / 2.0,
            (HELD_OUT_LON.0 + HELD_OUT_LON.1) / 2.0,
        );
        let mut sides = Vec::new();
        for id in 0..TRACT_CITIES {
            let (city, net) = TractCity::of(id, &atlas).unwrap();
            assert_eq!(
                TractCity::of(id, &atlas).unwrap().0,
                city,
                "a city id is one box"
            );
            let ((lat0, lat1), (lon0, lon1)) = city.bounds();
            assert!(
                lat1 <= HELD_OUT_LAT.0
                    || lat0 >= HELD_OUT_LAT.1
                    || lon1 <= HELD_OUT_LON.0
                    || lon0 >= HELD_OUT_LON.1,
                "city {id} overlaps the held-out box: {city:?}"
            );
            assert!(!((lat0..lat1).contains(&lat) && (lon0..lon1).contains(&lon)));
            assert!(
                net.node_count() >= MIN_TRACTS,
                "city {id}: {}",
                net.node_count()
            );
            assert!(
                net.points()
                    .iter()
                    .all(|p| (0.0..=city.side_m).contains(&p.x)
                        && (0.0..=city.side_m).contains(&p.y))
            );
            sides.push(city.side_m);
        }
        assert!(sides.iter().any(|&s| s < 6_000.0) && sides.iter().any(|&s| s > 9_000.0));
    }

    #[test]
    fn an_atlas_too_small_for_the_family_is_an_error() {
        let full = tracts::atlas(&crate::scenario::default_data_dir()).unwrap();
        let thin = Atlas {
            tracts: full.tracts[..10].to_vec(),
            adjacency: full.adjacency.clone(),
            speed: full.speed,
        };
        let err = Worlds::tracts(thin).err().expect("10 tracts make no city");
        assert!(err.to_string().contains("10 tracts in all"), "{err}");
    }

    #[test]
    fn a_tract_day_is_a_worlds_day_on_its_box() {
        let atlas = tracts::atlas(&crate::scenario::default_data_dir()).unwrap();
        let tracts = Worlds::tracts(atlas).unwrap();
        assert_eq!(tracts.name(), "worlds-tracts");
        let seed = 1_234;
        let p = tracts.params(seed);
        assert_eq!(p.city, seed % TRACT_CITIES);
        assert_eq!(
            DayParams { city: 0, ..p },
            DayParams {
                city: 0,
                ..DayParams::of(seed)
            },
            "the same demand, window, fleet and dispatcher as the lattice family's day"
        );
        let day = tracts.day(seed);
        assert_eq!(day.trips(), tracts.day(seed).trips());
        assert!(day.name.starts_with("worlds-tracts-city"));
        let extent = day.grid.bbox().max.x;
        assert!((TRACT_SIDE_M.0..=TRACT_SIDE_M.1).contains(&extent));
        let f = tracts.forecast_day(seed);
        assert!(Arc::ptr_eq(&day.network, &f.network));
        assert_ne!(day.trips(), f.trips());
    }

    #[test]
    fn a_day_keeps_its_window_and_its_forecast_and_history_are_other_days() {
        let worlds = Worlds::new();
        let seed = (0..).find(|&s| DayParams::of(s).hours < 12).unwrap();
        let p = DayParams::of(seed);
        let (h0, h1) = (p.start_h as f64, (p.start_h + p.hours) as f64);
        let in_window = |d: &Scenario| {
            d.trips()
                .iter()
                .all(|t| (h0..h1).contains(&(t.time_s / 3600.0)))
        };
        let day = worlds.day(seed);
        assert_eq!(day.trips(), worlds.day(seed).trips());
        assert!(in_window(&day));
        let f = worlds.forecast_day(seed);
        assert!(Arc::ptr_eq(&day.network, &f.network));
        assert_ne!(day.trips(), f.trips());

        // The history: three days of the day's size (each draws its trips, then keeps those
        // in the window), on its network, in its window.
        let history = worlds.history_day(seed, 3);
        assert!(Arc::ptr_eq(&day.network, &history.network));
        let ratio = history.trips().len() as f64 / day.trips().len() as f64;
        assert!((2.7..3.3).contains(&ratio), "{ratio}");
        assert!(in_window(&history));
        // Other days than the scored one: none of the scored day's trips among them.
        let key = |t: &Trip| (t.time_s.to_bits(), t.origin, t.destination);
        let scored: std::collections::HashSet<_> = day.trips().iter().map(key).collect();
        let shared = history
            .trips()
            .iter()
            .filter(|t| scored.contains(&key(t)))
            .count();
        assert!(shared * 100 < history.trips().len(), "{shared} shared");
        assert_eq!(history.trips(), worlds.history_day(seed, 3).trips());
    }
}
