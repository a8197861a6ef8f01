//! What a run's requests and vehicles are doing, and the events a run records (its trace and
//! the determinism hash).

use crate::dispatch::{RequestId, VehicleId};
use crate::network::NodeId;
use serde::{Deserialize, Serialize};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum VehicleStatus {
    /// Available to the dispatcher.
    Free,
    /// Driving to a pick-up.
    ToPickup,
    /// Carrying passengers.
    Occupied,
    /// Driving to a rebalancing request's location.
    Rebalancing,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RequestStatus {
    /// Not yet requested (request time in the future).
    Pending,
    Waiting,
    Assigned,
    Occupying,
    Delivered,
    Failed,
    /// A rebalancing request nobody served before the next rebalance step.
    Expired,
    /// A rebalancing request whose vehicle a customer took on the way
    /// ([`crate::sim::Config::divert_rebalancing`]).
    Diverted,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RequestKind {
    Customer,
    Rebalancing,
}

/// A customer request waiting for assignment ([`crate::sim::Simulator::waiting_requests`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct WaitingRequest {
    pub id: RequestId,
    pub origin: NodeId,
    pub destination: NodeId,
    /// Request time, seconds from midnight.
    pub time_s: f64,
    pub passengers: u8,
}

/// What happened, for traces and the determinism hash.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub enum Event {
    Requested {
        minute: u32,
        request: RequestId,
    },
    Assigned {
        minute: u32,
        request: RequestId,
        vehicle: VehicleId,
    },
    PickedUp {
        time_s: f64,
        request: RequestId,
        vehicle: VehicleId,
    },
    Delivered {
        time_s: f64,
        request: RequestId,
        vehicle: VehicleId,
    },
    Failed {
        minute: u32,
        request: RequestId,
    },
    RebalanceCreated {
        minute: u32,
        request: RequestId,
        node: NodeId,
    },
    RebalanceArrived {
        time_s: f64,
        request: RequestId,
        vehicle: VehicleId,
    },
    RebalanceExpired {
        minute: u32,
        request: RequestId,
    },
    /// A customer took the vehicle of a rebalancing request on its way; `time_s` is when it
    /// turns off its route.
    RebalanceDiverted {
        time_s: f64,
        request: RequestId,
        vehicle: VehicleId,
    },
}

impl Event {
    pub(super) fn words(&self) -> [u64; 4] {
        match *self {
            Event::Requested { minute, request } => [1, minute as u64, request.0 as u64, 0],
            Event::Assigned {
                minute,
                request,
                vehicle,
            } => [2, minute as u64, request.0 as u64, vehicle.0 as u64],
            Event::PickedUp {
                time_s,
                request,
                vehicle,
            } => [3, time_s.to_bits(), request.0 as u64, vehicle.0 as u64],
            Event::Delivered {
                time_s,
                request,
                vehicle,
            } => [4, time_s.to_bits(), request.0 as u64, vehicle.0 as u64],
            Event::Failed { minute, request } => [5, minute as u64, request.0 as u64, 0],
            Event::RebalanceCreated {
                minute,
                request,
                node,
            } => [6, minute as u64, request.0 as u64, node.0 as u64],
            Event::RebalanceArrived {
                time_s,
                request,
                vehicle,
            } => [7, time_s.to_bits(), request.0 as u64, vehicle.0 as u64],
            Event::RebalanceExpired { minute, request } => [8, minute as u64, request.0 as u64, 0],
            Event::RebalanceDiverted {
                time_s,
                request,
                vehicle,
            } => [9, time_s.to_bits(), request.0 as u64, vehicle.0 as u64],
        }
    }
}
