//! Where a run's days come from: a [`ScenarioSource`] gives the day of each seed (the
//! synthetic city, the randomized training worlds, an operator's files), how its network
//! routes, and, for the training worlds, the fleet and dispatcher each day draws. Evaluation,
//! training episodes and the service's shadow mode all take their days from one.

use super::synthetic::{self, DemandParams, NetworkParams};
use super::worlds::{DayParams, Worlds};
use super::{Scenario, Trip};
use crate::dispatch::DispatcherKind;
use crate::grid::Grid;
use crate::network::RoadNetwork;
use crate::rng::SimRng;
use rand::SeedableRng;
use std::sync::Arc;

/// Where the days of demand come from.
pub trait ScenarioSource: Send + Sync {
    /// Short name for reports (`synthetic`, `chicago-loop`, ...).
    fn name(&self) -> &str;
    /// The day evaluated under `seed`, with `trips` trips.
    fn day(&self, trips: usize, seed: u64) -> Scenario;
    /// The day t-SAR records its forecast on (another day than `day(_, seed)`).
    fn training_day(&self, seed: u64) -> Scenario;
    /// Sets how the network routes ([`Routing`]) within `bytes` of next-hop columns, for a
    /// run of about `trips` trips; call it before the first day.
    fn set_routing(&mut self, routing: Routing, bytes: usize, trips: usize);
    /// The road network every day runs on.
    fn network(&self) -> &RoadNetwork;
    /// The fleet of day `seed` when the source draws it (the training worlds); `None`: the
    /// caller's.
    fn fleet(&self, _seed: u64) -> Option<usize> {
        None
    }
    /// The dispatcher of day `seed` when the source draws it (the training worlds); `None`:
    /// the caller's.
    fn dispatcher(&self, _seed: u64) -> Option<DispatcherKind> {
        None
    }
}

/// How an evaluation's network routes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Routing {
    /// Next-hop columns where they fit and the run is long enough to repay them
    /// ([`RoadNetwork::with_routing_for`]), else each drive searched.
    Auto,
    /// Next-hop columns where they fit ([`RoadNetwork::with_routing_memory`]).
    Columns,
    /// Each drive searched.
    Search,
}

impl Routing {
    pub const ALL: [Routing; 3] = [Routing::Auto, Routing::Columns, Routing::Search];

    /// The name `--routing` takes.
    pub const fn name(self) -> &'static str {
        match self {
            Routing::Auto => "auto",
            Routing::Columns => "columns",
            Routing::Search => "search",
        }
    }
}

impl std::str::FromStr for Routing {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Self::ALL
            .into_iter()
            .find(|r| r.name() == s)
            .ok_or_else(|| {
                let known = Self::ALL.map(Routing::name).join(", ");
                format!("unknown routing {s:?}; known: {known}")
            })
    }
}

fn with_routing(
    net: &Arc<RoadNetwork>,
    routing: Routing,
    bytes: usize,
    trips: usize,
) -> Arc<RoadNetwork> {
    let net = (**net).clone();
    Arc::new(match routing {
        Routing::Auto => net.with_routing_for(bytes, trips),
        Routing::Columns => net.with_routing_memory(bytes),
        Routing::Search => net.with_columns(false),
    })
}

/// The synthetic city: one network, a new day of demand per seed.
pub struct SyntheticSource {
    pub network: Arc<RoadNetwork>,
    pub grid: Grid,
    pub extent_m: f64,
    pub demand: DemandParams,
    /// Trips of t-SAR's training day (the paper's 1% sample: 1,500).
    pub training_trips: usize,
}

impl SyntheticSource {
    pub fn new(net: NetworkParams, nx: usize, ny: usize, training_trips: usize) -> Self {
        let (network, grid) = synthetic::city(net, nx, ny);
        Self {
            network,
            grid,
            extent_m: net.extent_m,
            demand: DemandParams::default(),
            training_trips,
        }
    }
}

/// Seeds of t-SAR's training days are offset so they never coincide with an evaluated day.
const TRAINING_DAY_OFFSET: u64 = 1_000_003;

impl ScenarioSource for SyntheticSource {
    fn name(&self) -> &str {
        "synthetic"
    }

    fn day(&self, trips: usize, seed: u64) -> Scenario {
        let p = DemandParams {
            trips,
            seed,
            ..self.demand
        };
        synthetic::scenario(Arc::clone(&self.network), self.grid, self.extent_m, p)
    }

    fn training_day(&self, seed: u64) -> Scenario {
        self.day(self.training_trips, seed + TRAINING_DAY_OFFSET)
    }

    fn set_routing(&mut self, routing: Routing, bytes: usize, trips: usize) {
        self.network = with_routing(&self.network, routing, bytes, trips);
    }

    fn network(&self) -> &RoadNetwork {
        &self.network
    }
}

/// The randomized training worlds ([`crate::demand::worlds`]): every seed its own city, demand,
/// window and fleet. `day(_, seed)` ignores the trip count asked for (the world draws its own)
/// and [`ScenarioSource::fleet`] gives the day's fleet.
pub struct WorldsSource {
    worlds: Worlds,
    /// Days of each seed's world the forecast's history holds, each of the day's size
    /// ([`Worlds::history_day`]); `None`: t-SAR's 1,500-trip day ([`Worlds::forecast_day`]).
    history_days: Option<usize>,
}

impl WorldsSource {
    /// The lattice family, `worlds`.
    pub fn new() -> Self {
        Self {
            worlds: Worlds::new(),
            history_days: None,
        }
    }

    /// The same family with a history of `days` other days of each seed's world, each of the
    /// day's size, as an operator's recorded days (`None`: the 1,500-trip forecast day).
    pub fn with_history_days(self, days: Option<usize>) -> Self {
        Self {
            history_days: days,
            ..self
        }
    }

    /// The tract family, `worlds-tracts`, cut from `atlas`.
    ///
    /// # Errors
    /// An atlas with no box of [`crate::demand::worlds::MIN_TRACTS`] connected tracts.
    pub fn tracts(
        atlas: crate::demand::tracts::Atlas,
    ) -> Result<Self, crate::demand::import::Error> {
        Ok(Self {
            worlds: Worlds::tracts(atlas)?,
            history_days: None,
        })
    }
}

impl Default for WorldsSource {
    fn default() -> Self {
        Self::new()
    }
}

impl ScenarioSource for WorldsSource {
    fn name(&self) -> &str {
        self.worlds.name()
    }

    fn day(&self, _trips: usize, seed: u64) -> Scenario {
        self.worlds.day(seed)
    }

    fn training_day(&self, seed: u64) -> Scenario {
        match self.history_days {
            Some(days) => self.worlds.history_day(seed, days),
            None => self.worlds.forecast_day(seed),
        }
    }

    fn fleet(&self, seed: u64) -> Option<usize> {
        Some(DayParams::of(seed).vehicles)
    }

    fn dispatcher(&self, seed: u64) -> Option<DispatcherKind> {
        Some(DayParams::of(seed).dispatcher)
    }

    /// The cities are small and keep every column.
    fn set_routing(&mut self, _routing: Routing, _bytes: usize, _trips: usize) {}

    fn network(&self) -> &RoadNetwork {
        // Each day carries its own city's network; callers that want one get city 0's.
        self.worlds.first_network()
    }
}

/// A fixed day read from files (an operator's trips on its network, or the bundled Manhattan
/// day). `day(n, seed)` samples `n` of its trips uniformly without replacement (all of them when
/// `n` is at least the total), as the paper sampled 1% of its day.
pub struct FileSource {
    pub name: String,
    pub network: Arc<RoadNetwork>,
    pub grid: Grid,
    pub trips: Vec<Trip>,
    /// Trips of t-SAR's training sample.
    pub training_trips: usize,
    /// The day t-SAR's (and MCF's) forecast is sampled from; `None`: this same day. The
    /// Chicago Saturday and Tuesday take the Friday, as the paper trained on its Friday.
    pub training_pool: Option<Vec<Trip>>,
}

impl FileSource {
    fn sample(&self, n: usize, seed: u64) -> Scenario {
        self.sample_from(&self.trips, n, seed)
    }

    fn sample_from(&self, pool: &[Trip], n: usize, seed: u64) -> Scenario {
        let trips = if n >= pool.len() {
            pool.to_vec()
        } else {
            let mut rng = SimRng::seed_from_u64(seed ^ 0x7361_6d70_6c65_0000);
            let mut idx = rand::seq::index::sample(&mut rng, pool.len(), n).into_vec();
            idx.sort_unstable();
            idx.into_iter().map(|i| pool[i]).collect()
        };
        Scenario::new(
            self.name.clone(),
            Arc::clone(&self.network),
            self.grid,
            trips,
        )
        .expect("imported trips are valid")
    }
}

impl ScenarioSource for FileSource {
    fn name(&self) -> &str {
        &self.name
    }

    fn day(&self, trips: usize, seed: u64) -> Scenario {
        self.sample(trips, seed)
    }

    fn training_day(&self, seed: u64) -> Scenario {
        let pool = self.training_pool.as_deref().unwrap_or(&self.trips);
        self.sample_from(pool, self.training_trips, seed + TRAINING_DAY_OFFSET)
    }

    fn set_routing(&mut self, routing: Routing, bytes: usize, trips: usize) {
        self.network = with_routing(&self.network, routing, bytes, trips);
    }

    fn network(&self) -> &RoadNetwork {
        &self.network
    }
}
