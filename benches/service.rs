//! Hot paths of the policy and the service: one ONNX decision (encode, inference, decode), layout
//! v7's decoder with and without its min-cost flow, and
//! a 10,000-vehicle snapshot through parse + validate + aggregate, and through on-demand advice,
//! that advice written as JSON, and a snapshot's waiting requests through the demand recorder;
//! the same snapshot as protobuf (proto/fleetrl.proto) decoded, and through parse + validate +
//! aggregate, and the advice written as protobuf; and one choice of `auto` (`eval::choose`:
//! every candidate on 40 splits of a 1,500-trip history, both ways), once a day in the service;
//! `auto-today` over a day, `rl` and `rl-lookahead` over a busy day, and one check of
//! `rl-lookahead` at a busy decision, as the eval and the service run it; and the recorded
//! week that check draws from, built and found the same.
//!
//! `ORT_DYLIB_PATH="$(scripts/setup-ort)" cargo bench --bench service`

use criterion::{Criterion, criterion_group, criterion_main};
use fleetrl::policy::OnnxPolicy;
use fleetrl::service::proto::{self, pb};
use fleetrl::service::state::{self, AdviceRules, Aggregates, Area, Limits, Snapshot};
use prost::Message;
use std::hint::black_box;
use std::path::Path;

/// The binary's allocator (src/main.rs), so the figures are the service's.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn snapshot_json(time: f64, vehicles: usize, requests: usize) -> String {
    let mut s = format!("{{\"time\": {time}, \"vehicles\": [");
    for i in 0..vehicles {
        let lat = 41.861 + 0.068 * ((i * 7919) % 1000) as f64 / 1000.0;
        let lon = -87.689 + 0.088 * ((i * 104_729) % 1000) as f64 / 1000.0;
        let status = if i % 3 == 0 { "occupied" } else { "free" };
        s.push_str(&format!(
            "{}{{\"id\": \"veh-{i:06}\", \"lat\": {lat:.6}, \"lon\": {lon:.6}, \"status\": \"{status}\", \"capacity\": 4}}",
            if i > 0 { ", " } else { "" }
        ));
    }
    s.push_str("], \"requests\": [");
    for i in 0..requests {
        let lat = 41.861 + 0.068 * ((i * 31) % 1000) as f64 / 1000.0;
        let lon = -87.689 + 0.088 * ((i * 17) % 1000) as f64 / 1000.0;
        s.push_str(&format!(
            "{}{{\"id\": \"req-{i:06}\", \"lat\": {lat:.6}, \"lon\": {lon:.6}, \"passengers\": 1, \"requested_at\": {}}}",
            if i > 0 { ", " } else { "" },
            time - 60.0
        ));
    }
    s.push_str("]}");
    s
}

fn service(c: &mut Criterion) {
    let model = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/policy.onnx");
    let policy = OnnxPolicy::load(&model, None).expect("set ORT_DYLIB_PATH (scripts/setup-ort)");
    let bbox = policy.info().bbox_latlon.expect("a WGS84 box");
    let area = Area::new(bbox, 5, 5);
    let limits = Limits {
        max_vehicles: 50_000,
        max_requests: 50_000,
    };
    let json = snapshot_json(1_765_612_800.0, 10_000, 1_000);
    let snap: Snapshot = serde_json::from_str(&json).unwrap();
    let (obs, _) = state::observe_snapshot(&snap, &area, 0);
    let encoded = policy.layout().encode(&obs);

    let mut g = c.benchmark_group("policy");
    g.bench_function("onnx_inference", |b| {
        b.iter(|| policy.act(black_box(&encoded)).unwrap())
    });
    g.bench_function("decide (encode, infer, decode)", |b| {
        b.iter(|| policy.decide(black_box(&obs)).unwrap())
    });
    // The current layout's decoder (v7) at a flow share of 0 and of 1 (the min-cost flow's LP).
    let cells = obs.free_vehicles.as_slice().len();
    for (name, flow) in [
        ("decode_v7 (flow share 0)", 0.0),
        ("decode_v7 (flow share 1, the LP)", 1.0),
    ] {
        let mut action = vec![0.0f32; fleetrl::policy::Layout::V7.action_len(cells)];
        action[cells + 1] = flow;
        g.bench_function(name, |b| {
            b.iter(|| fleetrl::policy::Layout::V7.decode(black_box(&action), black_box(&obs)))
        });
    }
    g.finish();

    let mut g = c.benchmark_group("snapshot_10k_vehicles");
    g.sample_size(30);
    g.bench_function("parse", |b| {
        b.iter(|| serde_json::from_str::<Snapshot>(black_box(&json)).unwrap())
    });
    g.bench_function("parse_validate_aggregate", |b| {
        let mut agg = Aggregates::new(&area, 3600, 0);
        b.iter(|| {
            let s: Snapshot = serde_json::from_str(black_box(&json)).unwrap();
            state::validate(&s, limits).unwrap();
            agg.ingest(&s, &area).unwrap()
        })
    });
    g.bench_function("on_demand_advice", |b| {
        let rules = AdviceRules {
            max_fraction: 1.0,
            seed: 0,
            interval_s: 3600,
        };
        b.iter(|| {
            let s: Snapshot = serde_json::from_str(black_box(&json)).unwrap();
            state::validate(&s, limits).unwrap();
            let (obs, _) = state::observe_snapshot(&s, &area, 0);
            state::advise(&policy, &obs, &area, rules, "bench".into(), 0, &[])
                .unwrap()
                .requests
                .len()
        })
    });
    let bytes = proto::from_snapshot(&snap).encode_to_vec();
    g.bench_function("protobuf_parse", |b| {
        b.iter(|| proto::decode_snapshot(black_box(bytes.as_slice())).unwrap())
    });
    g.bench_function("protobuf_parse (prost messages, then converted)", |b| {
        b.iter(|| {
            proto::snapshot(pb::Snapshot::decode(black_box(bytes.as_slice())).unwrap()).unwrap()
        })
    });
    g.bench_function("protobuf_parse_validate_aggregate", |b| {
        let mut agg = Aggregates::new(&area, 3600, 0);
        b.iter(|| {
            let s = proto::decode_snapshot(black_box(bytes.as_slice())).unwrap();
            state::validate(&s, limits).unwrap();
            agg.ingest(&s, &area).unwrap()
        })
    });
    g.bench_function(
        "protobuf_on_demand_advice (decode, validate, observe, advise, encode)",
        |b| {
            let rules = AdviceRules {
                max_fraction: 1.0,
                seed: 0,
                interval_s: 3600,
            };
            b.iter(|| {
                let s = proto::decode_snapshot(black_box(bytes.as_slice())).unwrap();
                state::validate(&s, limits).unwrap();
                let (obs, _) = state::observe_snapshot(&s, &area, 0);
                let origins = area.origins_of(&s);
                let a = state::advise(&policy, &obs, &area, rules, "bench".into(), 0, &origins)
                    .unwrap();
                proto::advice(&a).encode_to_vec().len()
            })
        },
    );
    g.bench_function("record_requests (1,000 waiting, all seen before)", |b| {
        let mut rec = fleetrl::service::recorded::Recorder::new(500_000, 0);
        rec.observe(&snap).unwrap();
        b.iter(|| rec.observe(black_box(&snap)).unwrap())
    });
    let rules = AdviceRules {
        max_fraction: 1.0,
        seed: 0,
        interval_s: 3600,
    };
    let advice = state::advise(&policy, &obs, &area, rules, "bench".into(), 0, &[]).unwrap();
    g.bench_function("advice_to_json", |b| {
        b.iter(|| serde_json::to_vec(black_box(&advice)).unwrap().len())
    });
    g.bench_function("advice_to_protobuf", |b| {
        b.iter(|| proto::advice(black_box(&advice)).encode_to_vec().len())
    });
    g.finish();
}

// No plots: criterion's charts need system fonts this machine does not have.
/// `auto`'s choice for a day of 1,500 trips and 100 vehicles on the synthetic city (10 x 10
/// nodes, 5 x 5 cells) from a 1,500-trip history: 5 candidates x 40 splits x 2 halves, as 750
/// trips with 50 vehicles and filled to 1,500 with 100, at 30 min.
fn auto_choose(c: &mut Criterion) {
    use fleetrl::eval::{self, EvalSpec, ScenarioSource, SyntheticSource};
    let model = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/policy.onnx");
    let policy = std::sync::Arc::new(
        OnnxPolicy::load(&model, None).expect("set ORT_DYLIB_PATH (scripts/setup-ort)"),
    );
    let source = SyntheticSource::new(
        fleetrl::demand::synthetic::NetworkParams::default(),
        5,
        5,
        1_500,
    );
    let history = source.training_day(0);
    let spec = EvalSpec {
        trips: 1_500,
        rebalancers: Vec::new(),
        seeds: 1,
        first_seed: 0,
        sim: fleetrl::sim::Config {
            vehicles: 100,
            rebalance_interval_min: 30,
            ..Default::default()
        },
        rr_max_requests: None,
        objective: fleetrl::metrics::Objective::Pickup,
        lambda: 0.0,
        policy: Some(policy),
        dispatcher: fleetrl::dispatch::DispatcherKind::default(),
    };
    let mut g = c.benchmark_group("eval");
    g.sample_size(10);
    g.bench_function("auto_choose_1500_trips", |b| {
        b.iter(|| {
            black_box(
                eval::choose(&history, 1_500, 100, spec.dispatcher, &spec, 0)
                    .unwrap()
                    .replays,
            )
        })
    });
    // `auto-today` over a whole day: the day itself, its choices every 3 h on its requests so
    // far (3 candidates x at most 10 splits x 2 halves, two ways) and the runs between them.
    let day = source.day(1_500, 0);
    let today = EvalSpec {
        rebalancers: vec![eval::RebalancerKind::AutoToday],
        ..spec.clone()
    };
    g.bench_function("auto_today_day_1500_trips", |b| {
        b.iter(|| {
            let log = eval::TodayLog::default();
            let mut reb = eval::AutoToday::new(&day, 100, today.dispatcher, &today, 0, log.clone());
            let mut sim = fleetrl::sim::Simulator::new(
                &day,
                fleetrl::sim::Config {
                    seed: 0,
                    ..today.sim.clone()
                },
            )
            .unwrap();
            black_box(sim.run(&mut reb).unwrap().rebalancing_issued);
            black_box(log.lock().unwrap().len())
        })
    });
    // `rl-lookahead` and `rl` over the same busy day (`worlds` seed 1,684: 4,926 trips, 160
    // vehicles, 00:00-18:00): the day, and for the lookahead its checked decisions, each 8
    // draws run 2 h on both ways from a copy of the run.
    let worlds = eval::WorldsSource::new();
    for kind in [eval::RebalancerKind::Rl, eval::RebalancerKind::RlLookahead] {
        let one = EvalSpec {
            rebalancers: vec![kind],
            first_seed: 1_684,
            ..spec.clone()
        };
        g.bench_function(format!("{}_busy_day_4926_trips", kind.name()), |b| {
            b.iter(|| {
                let report = eval::evaluate(&worlds, &one, &|| {}).unwrap();
                black_box(report.rebalancers[0].rebalancing_issued.mean)
            })
        });
    }
    // One check of `rl-lookahead` (the eval's and the service's, per busy decision), on the
    // synthetic city's 1,500-trip day with a short fleet (40 vehicles), on chicago-loop's
    // 15,000-trip day with 250 vehicles (60 trips a vehicle: the transfer row it checks most),
    // and on its 150,000-trip day with 2,500 (the same ratio, at scale).
    let policy = spec.policy.clone().unwrap();
    one_check(
        &mut g,
        "synthetic_1500_trips_40_vehicles",
        (&day, &history),
        40,
        &policy,
    );
    let data = fleetrl::scenario::default_data_dir();
    let chicago = fleetrl::scenario::load("chicago-loop", &data, Default::default()).unwrap();
    let (day, history) = (
        chicago.source.day(15_000, 0),
        chicago.source.training_day(0),
    );
    one_check(
        &mut g,
        "chicago_loop_15000_trips_250_vehicles",
        (&day, &history),
        250,
        &policy,
    );
    let day = chicago.source.day(150_000, 0);
    one_check(
        &mut g,
        "chicago_loop_150000_trips_2500_vehicles",
        (&day, &history),
        2_500,
        &policy,
    );
    g.finish();
}

/// `rl-lookahead`'s check at the first decision of `day` (the policy deciding, every 30 min)
/// with requests and a fleet 60 % busy: the run resumed from its snapshot and 8 draws of the
/// forecast (`history`) run 2 h on both ways.
fn one_check(
    g: &mut criterion::BenchmarkGroup<'_, criterion::measurement::WallTime>,
    name: &str,
    (day, history): (&fleetrl::demand::Scenario, &fleetrl::demand::Scenario),
    vehicles: usize,
    policy: &std::sync::Arc<OnnxPolicy>,
) {
    use fleetrl::eval::lookahead::{LookaheadSpec, asks_for_any, none_is_better};
    let cfg = fleetrl::sim::Config {
        vehicles,
        rebalance_interval_min: 30,
        ..Default::default()
    };
    let learned = || {
        fleetrl::policy::onnx::LearnedRebalancer::new(std::sync::Arc::clone(policy))
            .with_forecast(fleetrl::rebalance::Forecast::from_day(history, day, 30))
    };
    let mut sim = fleetrl::sim::Simulator::new(day, cfg).unwrap();
    let mut reb = learned();
    let spec = LookaheadSpec::default();
    let action = loop {
        let obs = sim.advance().unwrap().expect("a busy decision in the day");
        let a = fleetrl::rebalance::Rebalancer::decide(&mut reb, &obs, sim.rng_mut());
        if spec.is_busy(&obs) && asks_for_any(&a) {
            break a;
        }
        sim.apply(a).unwrap();
    };
    let scale = day.trips().len() as f64 / history.trips().len() as f64;
    let reb = learned();
    g.bench_function(format!("rl_lookahead_one_check_{name}"), |b| {
        b.iter(|| {
            let live = sim.resumed().unwrap();
            black_box(none_is_better(&live, &action, &reb, (history, scale), spec, 0).unwrap())
        })
    });
}

/// `rl-lookahead`'s recorded week in the service: the Manhattan day's 19,979 requests, each day
/// of a week its own draw moved by up to 30 min and 100 m, 7 x 71,400 requests (the default
/// `record_capacity` of 500,000 full), built into the copies' trips and forecast
/// (`RecordedWeek::new`, once a day), and what every other check reads to know it is the same
/// week (`Recorder::week_before` and each day's `day_size`).
fn recorded_week(c: &mut Criterion) {
    use fleetrl::service::lookahead::RecordedWeek;
    use fleetrl::service::recorded::Recorder;
    use fleetrl::service::state::{Position, Snapshot, WaitingRequest};
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("data/manhattan");
    let (road, _) =
        fleetrl::demand::import::osmnx_network(&root.join("manhattan_network.json")).unwrap();
    let road = std::sync::Arc::new(road);
    let rows = fleetrl::demand::import::csv_rows(
        &root.join("nyc_20k.csv"),
        &["o_lat", "o_lon", "d_lat", "d_lon", "departure_time"],
    )
    .unwrap();
    let day0 = 1_765_584_000.0; // 2025-12-13 00:00 UTC
    let mut rng = <fleetrl::rng::SimRng as rand::SeedableRng>::seed_from_u64(7);
    let mut rec = Recorder::new(500_000, 0);
    let per_day = 71_400;
    for day in 0..7 {
        let mut requests: Vec<WaitingRequest> = (0..per_day)
            .map(|i| {
                use rand::RngExt;
                let r = &rows[rng.random_range(0..rows.len())];
                let f = |k: usize| r[k].parse::<f64>().unwrap();
                let hms: Vec<f64> = r[4][11..].split(':').map(|x| x.parse().unwrap()).collect();
                let t =
                    hms[0] * 3600.0 + hms[1] * 60.0 + hms[2] + rng.random_range(-1800.0..1800.0);
                let jitter = |rng: &mut fleetrl::rng::SimRng| rng.random_range(-0.0009..0.0009);
                WaitingRequest {
                    id: format!("d{day}-{i}").into(),
                    lat: f(0) + jitter(&mut rng),
                    lon: f(1) + jitter(&mut rng),
                    passengers: 1,
                    requested_at: day0 + day as f64 * 86_400.0 + t.clamp(0.0, 86_399.0),
                    destination: Some(Position {
                        lat: f(2) + jitter(&mut rng),
                        lon: f(3) + jitter(&mut rng),
                    }),
                }
            })
            .collect();
        requests.sort_by(|a, b| a.requested_at.total_cmp(&b.requested_at));
        for chunk in requests.chunks(1_000) {
            let snap = Snapshot {
                time: chunk.last().unwrap().requested_at,
                vehicles: Vec::new(),
                requests: chunk.to_vec(),
            };
            rec.observe(&snap).unwrap();
        }
    }
    let today = rec.day_of(day0 + 7.0 * 86_400.0);
    let week = rec.week_before(today);
    assert_eq!(week.len(), 7);
    let days: Vec<_> = week.iter().map(|&d| rec.day(d)).collect();
    let grid = fleetrl::demand::import::grid_over(&road, 5, 5);
    let mut g = c.benchmark_group("rl_lookahead_recorded_week");
    g.sample_size(10);
    g.bench_function("build_7_days_of_71400_requests", |b| {
        b.iter(|| {
            let w = RecordedWeek::new(black_box(&days), &road, grid, 30, 4).unwrap();
            w.map(|w| w.trips_per_day)
        })
    });
    g.bench_function("copy_7_days_of_71400_requests", |b| {
        b.iter(|| {
            week.iter()
                .map(|&d| rec.day(d).requests.len())
                .sum::<usize>()
        })
    });
    g.bench_function("same_week", |b| {
        b.iter(|| {
            let week = rec.week_before(black_box(today));
            week.iter().map(|&d| rec.day_size(d).0).sum::<usize>()
        })
    });
    g.finish();
}

criterion_group! {
    name = benches;
    config = Criterion::default().without_plots();
    targets = service, auto_choose, recorded_week
}
criterion_main!(benches);
