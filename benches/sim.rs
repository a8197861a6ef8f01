//! Hot paths: a full simulated day at three scales on a ~100-node and a ~4,000-node network
//! (NR, SAR*, and SAR* under a dispatcher that diverts rebalancing vehicles), the free-vehicle
//! index, G and G^-1, a min-cost-flow decision, and building a network's routes.
//!
//! `cargo bench --bench sim` (one core is enough: each iteration is single-threaded).

use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use fleetrl::demand::synthetic::{self, DemandParams, NetworkParams};
use fleetrl::dispatch::{FreeVehicles, VehicleId};
use fleetrl::geom::Point;
use fleetrl::grid::CountGrid;
use fleetrl::rebalance::{MinCostFlow, NoRebalance, Observation, Rebalancer, SarStar};
use fleetrl::sim::{Config, Simulator};
use rand::{RngExt, SeedableRng};
use std::hint::black_box;
use std::time::Duration;

fn day(c: &mut Criterion) {
    let mut g = c.benchmark_group("day");
    g.sample_size(10).measurement_time(Duration::from_secs(8));
    for side in [10usize, 64] {
        let net = NetworkParams {
            side,
            ..Default::default()
        };
        let (network, grid) = synthetic::city(net, 5, 5);
        for (trips, vehicles) in [(1_500, 100), (15_000, 1_000), (150_000, 10_000)] {
            let scenario = synthetic::scenario(
                network.clone(),
                grid,
                net.extent_m,
                DemandParams {
                    trips,
                    ..Default::default()
                },
            );
            // SAR* under a dispatcher that diverts rebalancing vehicles: each dispatch step
            // also locates every rebalancing vehicle.
            for reb in ["nr", "sar-star", "sar-star-divert"] {
                let id = BenchmarkId::new(
                    format!("{}nodes/{reb}", side * side),
                    format!("{trips}x{vehicles}"),
                );
                g.bench_function(id, |b| {
                    b.iter(|| {
                        let cfg = Config {
                            vehicles,
                            divert_rebalancing: reb == "sar-star-divert",
                            ..Config::default()
                        };
                        let mut sim = Simulator::new(&scenario, cfg).unwrap();
                        let mut r: Box<dyn Rebalancer> = match reb {
                            "nr" => Box::new(NoRebalance),
                            _ => Box::new(SarStar::new(&scenario, 60)),
                        };
                        black_box(sim.run(r.as_mut()).unwrap())
                    })
                });
            }
        }
    }
    g.finish();
}

fn free_index(c: &mut Criterion) {
    // 10,000 free vehicles over 4,096 sites: nearest + take + insert back, the dispatch step.
    let sites: Vec<Point> = (0..4096)
        .map(|i| Point::new((i % 64) as f64 * 125.0, (i / 64) as f64 * 125.0))
        .collect();
    let mut rng = rand::rngs::Xoshiro256PlusPlus::seed_from_u64(1);
    let mut free = FreeVehicles::new(sites, vec![4; 10_000]);
    for v in 0..10_000 {
        free.insert(VehicleId(v), rng.random_range(0..4096));
    }
    let queries: Vec<Point> = (0..1024)
        .map(|_| Point::new(rng.random_range(0.0..8000.0), rng.random_range(0.0..8000.0)))
        .collect();
    let mut i = 0;
    c.bench_function("free_index/nearest_take_insert_10k_vehicles", |b| {
        b.iter(|| {
            let q = queries[i % queries.len()];
            i += 1;
            let v = free.nearest(q, 1).unwrap();
            let site = free.site_of(v).unwrap();
            free.take(v);
            free.insert(v, site);
            black_box(v)
        })
    });
}

fn grid_ops(c: &mut Criterion) {
    let net = NetworkParams::default();
    let (_, grid) = synthetic::city(net, 5, 5);
    let mut rng = rand::rngs::Xoshiro256PlusPlus::seed_from_u64(2);
    let points: Vec<Point> = (0..10_000)
        .map(|_| Point::new(rng.random_range(0.0..8000.0), rng.random_range(0.0..8000.0)))
        .collect();
    c.bench_function("grid/aggregate_10k_points", |b| {
        b.iter(|| black_box(grid.aggregate(points.iter().copied())))
    });
    let (counts, _) = grid.aggregate(points.iter().copied());
    c.bench_function("grid/disaggregate_10k_points", |b| {
        b.iter(|| black_box(grid.disaggregate(&counts, &mut rng).unwrap()))
    });
}

fn mcf_plan(c: &mut Criterion) {
    // One rebalance decision of the min-cost-flow rebalancer on the 5x5 grid at 15k/1k scale:
    // surplus/deficit in every cell, the transportation LP solved.
    let net = NetworkParams::default();
    let (network, grid) = synthetic::city(net, 5, 5);
    let day = synthetic::scenario(
        network,
        grid,
        net.extent_m,
        DemandParams {
            trips: 15_000,
            ..Default::default()
        },
    );
    let mcf = MinCostFlow::oracle(&day, 60);
    let free: Vec<u32> = (0..25).map(|i| (i * 7 % 13) as u32 * 8).collect();
    let target: Vec<u32> = (0..25).map(|i| (i * 5 % 11) as u32 * 9).collect();
    let obs = Observation {
        minute: 17 * 60,
        time_of_day: 17.0 / 24.0,
        free_vehicles: CountGrid::from_vec(5, 5, free).unwrap(),
        waiting_requests: CountGrid::zeros(5, 5),
        fleet_size: 1_000,
        interval_wait_cost: 0.0,
        interval_pickup_cost: 0.0,
        interval_empty_km: 0.0,
        forecast: None,
        cell_minutes: 0.0,
        diverting: false,
        one_way: None,
    };
    let target = CountGrid::from_vec(5, 5, target).unwrap();
    c.bench_function("rebalance/mcf_plan_5x5", |b| {
        b.iter(|| black_box(mcf.plan(&obs, &target).unwrap()))
    });
}

/// The network built and routed to every node (all its next-hop columns, in parallel).
fn network_build(c: &mut Criterion) {
    let mut g = c.benchmark_group("network_build");
    g.sample_size(10);
    for side in [10usize, 64] {
        g.bench_function(format!("{}nodes", side * side), |b| {
            b.iter(|| {
                let net = synthetic::network(NetworkParams {
                    side,
                    ..Default::default()
                });
                net.precompute_columns((0..net.node_count() as u32).map(fleetrl::network::NodeId));
                black_box(net.columns_computed())
            })
        });
    }
    g.finish();
}

/// Driving shortest paths on the 64 x 64 lattice: along a held column (two slices read a
/// hop), and searched (A* with landmarks from the target until the start is settled, a
/// network whose columns do not fit its routing memory); and searched on the 256 x 256
/// lattice.
fn drive(c: &mut Criterion) {
    let mut g = c.benchmark_group("drive");
    let kept = synthetic::network(NetworkParams {
        side: 64,
        ..Default::default()
    });
    let n = kept.node_count();
    let searching = kept.clone().with_routing_memory(64 * n);
    let pairs: Vec<(u32, u32)> = (0..64u32)
        .map(|i| (i * 61 % n as u32, i * 4093 % n as u32))
        .collect();
    kept.precompute_columns(pairs.iter().map(|&(_, t)| fleetrl::network::NodeId(t)));
    for (name, net) in [("kept", &kept), ("searched", &searching)] {
        g.bench_function(format!("64_paths_{name}"), |b| {
            b.iter(|| {
                let mut s = 0.0;
                for &(f, t) in &pairs {
                    let d = net.drive(
                        fleetrl::network::NodeId(f),
                        fleetrl::network::NodeId(t),
                        8.0 * 3600.0,
                    );
                    s += d.end_s;
                }
                black_box(s)
            })
        });
    }
    // The 65,536-node lattice (30 km across, the city-scale target's), each drive searched: 64
    // trips of the synthetic day (its demand's ends), whose landmarks and search state no
    // longer fit a core's caches.
    let big = synthetic::network(NetworkParams {
        side: 256,
        extent_m: 30_000.0,
        ..Default::default()
    });
    let trips = synthetic::demand(
        &big,
        30_000.0,
        DemandParams {
            trips: 64,
            ..Default::default()
        },
    );
    let big = big.with_routing_memory(0);
    g.bench_function("64_trips_65536_nodes_searched", |b| {
        b.iter(|| {
            let mut s = 0.0;
            for t in &trips {
                s += big.drive(t.origin, t.destination, t.time_s).end_s;
            }
            black_box(s)
        })
    });
    g.finish();
}

// No plots: criterion's charts need system fonts this machine does not have.
criterion_group! {
    name = benches;
    config = Criterion::default().without_plots();
    targets = day, free_index, grid_ops, mcf_plan, network_build, drive
}
criterion_main!(benches);
