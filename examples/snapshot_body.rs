//! Writes a synthetic snapshot body to stdout, the load `scripts/bench-service` posts:
//! `cargo run --release --example snapshot_body -- VEHICLES json|protobuf`. VEHICLES vehicles
//! over the Chicago Loop (every third occupied) and a tenth as many waiting requests.

use fleetrl::service::proto;
use fleetrl::service::state::{Snapshot, Vehicle, VehicleStatus, WaitingRequest};
use prost::Message;
use std::io::Write;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let (Some(n), Some(format)) = (
        args.get(1).and_then(|a| a.parse::<usize>().ok()),
        args.get(2),
    ) else {
        eprintln!("usage: snapshot_body VEHICLES json|protobuf");
        std::process::exit(2);
    };
    let t = 1_765_612_800.0;
    let at = |i: usize, a: usize, b: usize| {
        (
            41.861 + 0.068 * ((i * a) % 1000) as f64 / 1000.0,
            -87.689 + 0.088 * ((i * b) % 1000) as f64 / 1000.0,
        )
    };
    let snap = Snapshot {
        time: t,
        vehicles: (0..n)
            .map(|i| {
                let (lat, lon) = at(i, 7919, 104_729);
                Vehicle {
                    id: format!("veh-{i:06}").into(),
                    lat,
                    lon,
                    status: if i % 3 == 0 {
                        VehicleStatus::Occupied
                    } else {
                        VehicleStatus::Free
                    },
                    capacity: 4,
                    free_at: None,
                    free_at_time: None,
                }
            })
            .collect(),
        requests: (0..n / 10)
            .map(|i| {
                let (lat, lon) = at(i, 31, 17);
                WaitingRequest {
                    id: format!("req-{i:06}").into(),
                    lat,
                    lon,
                    passengers: 1,
                    requested_at: t - 60.0,
                    destination: None,
                }
            })
            .collect(),
    };
    let bytes = match format.as_str() {
        "json" => serde_json::to_vec(&snap).expect("serializable"),
        "protobuf" => proto::from_snapshot(&snap).encode_to_vec(),
        other => {
            eprintln!("unknown format {other:?}: json or protobuf");
            std::process::exit(2);
        }
    };
    std::io::stdout().write_all(&bytes).expect("stdout");
}
