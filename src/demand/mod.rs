//! Demand: trips and the scenarios that bundle them with a network and a grid.
//!
//! A [`Scenario`] is everything one simulated day needs: the road network, the aggregation grid
//! and the day's trip requests (origin and destination nodes, request time, passengers). Every
//! source of demand (the synthetic generator here; the Chicago and Manhattan data and operators'
//! files) produces one, so the simulator, the rebalancers and the evaluation never care where
//! the trips came from.

pub mod chicago;
pub mod import;
pub mod manhattan;
pub mod source;
pub mod synthetic;
pub mod tracts;
pub mod worlds;
pub mod zones;

use crate::grid::Grid;
use crate::network::{NodeId, RoadNetwork};
use serde::{Deserialize, Serialize};
use std::sync::Arc;

/// One trip request.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Trip {
    /// Request time, seconds from midnight.
    pub time_s: f64,
    pub origin: NodeId,
    pub destination: NodeId,
    /// Passengers, 1 or more.
    pub passengers: u8,
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum Error {
    #[error("trip {trip} refers to node {node}, the network has {nodes} nodes")]
    UnknownNode {
        trip: usize,
        node: u32,
        nodes: usize,
    },
    #[error(
        "trip {trip} has request time {time_s} s; times must be finite and within 0..{horizon_s} s"
    )]
    BadTime {
        trip: usize,
        time_s: f64,
        horizon_s: f64,
    },
    #[error("trip {trip} has {passengers} passengers; it must have at least 1")]
    NoPassengers { trip: usize, passengers: u8 },
    #[error("the scenario has no trips")]
    NoTrips,
}

/// A day of demand on a network, with the grid the rebalancers see.
#[derive(Clone, Debug)]
pub struct Scenario {
    pub name: String,
    pub network: Arc<RoadNetwork>,
    pub grid: Grid,
    /// Sorted by request time.
    trips: Vec<Trip>,
}

/// Length of the day, seconds.
pub const DAY_S: f64 = 86_400.0;

impl Scenario {
    /// Validates the trips and sorts them by request time (stable, so equal times keep their
    /// input order).
    ///
    /// # Errors
    /// A trip naming a node the network lacks, a time outside the day, or zero passengers; or no
    /// trips at all.
    pub fn new(
        name: impl Into<String>,
        network: Arc<RoadNetwork>,
        grid: Grid,
        mut trips: Vec<Trip>,
    ) -> Result<Self, Error> {
        if trips.is_empty() {
            return Err(Error::NoTrips);
        }
        let nodes = network.node_count();
        for (i, t) in trips.iter().enumerate() {
            for n in [t.origin, t.destination] {
                if n.idx() >= nodes {
                    return Err(Error::UnknownNode {
                        trip: i,
                        node: n.0,
                        nodes,
                    });
                }
            }
            if !t.time_s.is_finite() || t.time_s < 0.0 || t.time_s >= DAY_S {
                return Err(Error::BadTime {
                    trip: i,
                    time_s: t.time_s,
                    horizon_s: DAY_S,
                });
            }
            if t.passengers == 0 {
                return Err(Error::NoPassengers {
                    trip: i,
                    passengers: 0,
                });
            }
        }
        trips.sort_by(|a, b| a.time_s.total_cmp(&b.time_s));
        Ok(Self {
            name: name.into(),
            network,
            grid,
            trips,
        })
    }

    pub fn trips(&self) -> &[Trip] {
        &self.trips
    }

    /// The trips requested in `[from_s, to_s)`. O(log trips).
    pub fn trips_between(&self, from_s: f64, to_s: f64) -> &[Trip] {
        let lo = self.trips.partition_point(|t| t.time_s < from_s);
        let hi = self.trips.partition_point(|t| t.time_s < to_s);
        &self.trips[lo..hi.max(lo)]
    }
}
