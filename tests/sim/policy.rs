//! The learned policy through real ONNX Runtime (`ort`, the library from `scripts/setup-ort`,
//! found through ORT_DYLIB_PATH, else the copy `scripts/setup-ort` keeps in ~/.cache/fleetrl): parity with the Python side,
//! refusal of bad model files, and the `rl` rebalancer in an evaluation.

use fleetrl::eval::{self, EvalSpec, RebalancerKind, SyntheticSource, WorldsSource};
use fleetrl::policy::{self, OnnxPolicy, onnx::Error};
use fleetrl::sim::Config;
use std::path::{Path, PathBuf};
use std::sync::Arc;

fn repo(p: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(p)
}

fn fixture(name: &str) -> PathBuf {
    repo("tests/fixtures/onnx").join(name)
}

fn load(path: &Path) -> Result<OnnxPolicy, Error> {
    assert!(
        policy::runtime::locate(None).is_some(),
        "no ONNX Runtime: {}",
        policy::runtime::how_to_get()
    );
    OnnxPolicy::load(path, None)
}

#[test]
fn the_shipped_policies_act_as_python_said_they_would() {
    for name in ["policy", "manhattan"] {
        shipped_policy_matches_its_fixture(name);
    }
}

fn shipped_policy_matches_its_fixture(name: &str) {
    let policy = load(&repo(&format!("models/{name}.onnx"))).unwrap();
    let fixture: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(repo(&format!("models/{name}.parity.json"))).unwrap(),
    )
    .unwrap();
    let cases = fixture["cases"].as_array().unwrap();
    assert!(cases.len() >= 20, "real and random observations");
    let floats = |v: &serde_json::Value| -> Vec<f32> {
        v.as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap() as f32)
            .collect()
    };
    let mut worst = 0f32;
    for case in cases {
        let got = policy.act(&floats(&case["obs"])).unwrap();
        for key in ["onnxruntime", "torch"] {
            if case.get(key).is_none() {
                continue;
            }
            let want = floats(&case[key]);
            assert_eq!(got.len(), want.len());
            for (g, w) in got.iter().zip(&want) {
                worst = worst.max((g - w).abs());
            }
        }
    }
    assert!(worst < 1e-4, "largest difference from Python: {worst}");
    let info = policy.info();
    assert_eq!((info.nx, info.ny), (5, 5));
    // The shipped policy is of the current layout (what training writes) and manhattan.onnx
    // v2, served in its own layout.
    let want = if name == "policy" {
        policy::Layout::CURRENT
    } else {
        policy::Layout::V2
    };
    assert_eq!(info.layout, want.name());
    assert_eq!(policy.layout(), want);
    assert!(info.bbox_latlon.is_some());
}

#[test]
fn a_v2_model_is_served_in_its_layout_and_a_v3_one_reads_the_forecast() {
    use fleetrl::grid::CountGrid;
    use fleetrl::rebalance::Observation;
    let v2 = load(&fixture("tiny_5x5_v2.onnx")).unwrap();
    let v3 = load(&fixture("tiny_5x5.onnx")).unwrap();
    assert_eq!(v2.layout(), policy::Layout::V2);
    assert_eq!(v3.layout(), policy::Layout::V3);
    let free: Vec<u32> = (0..25).map(|i| (i * 7 % 5) as u32).collect();
    let recent: Vec<u32> = (0..25).map(|i| (i * 3 % 4) as u32).collect();
    let obs = Observation {
        minute: 480,
        time_of_day: 480.0 / 1440.0,
        free_vehicles: CountGrid::from_vec(5, 5, free).unwrap(),
        waiting_requests: CountGrid::from_vec(5, 5, recent).unwrap(),
        fleet_size: 60,
        interval_wait_cost: 0.0,
        interval_pickup_cost: 0.0,
        interval_empty_km: 0.0,
        forecast: None,
        cell_minutes: 0.0,
        diverting: false,
        one_way: None,
    };
    let with = Observation {
        forecast: Some((0..25).map(|i| if i == 12 { 30.0 } else { 0.0 }).collect()),
        ..obs.clone()
    };
    // v2 reads 51 floats and ignores the forecast.
    assert_eq!(v2.act(&policy::Layout::V2.encode(&obs)).unwrap().len(), 26);
    assert_eq!(v2.decide(&obs).unwrap(), v2.decide(&with).unwrap());
    // v3 reads 76: the forecast changes the network's input, its output, and the decoder's
    // count (30 expected requests, not R_t's).
    let (a, b) = (
        v3.act(&policy::Layout::V3.encode(&obs)).unwrap(),
        v3.act(&policy::Layout::V3.encode(&with)).unwrap(),
    );
    assert_ne!(a, b);
    assert_ne!(v3.decide(&obs).unwrap(), v3.decide(&with).unwrap());
    // A 76-float observation is not a v2 model's input.
    assert!(v2.act(&policy::Layout::V3.encode(&obs)).is_err());
}

#[test]
fn a_v6_model_reads_v5s_observation_and_decides_with_its_flow_share() {
    use fleetrl::grid::CountGrid;
    use fleetrl::rebalance::Observation;
    let v6 = load(&fixture("tiny_5x5_v6.onnx")).unwrap();
    assert_eq!(v6.layout(), policy::Layout::V6);
    let obs = Observation {
        minute: 480,
        time_of_day: 480.0 / 1440.0,
        free_vehicles: CountGrid::from_vec(5, 5, (0..25).map(|i| i % 3).collect()).unwrap(),
        waiting_requests: CountGrid::from_vec(5, 5, (0..25).map(|i| (i * 3 % 4) as u32).collect())
            .unwrap(),
        fleet_size: 60,
        interval_wait_cost: 0.0,
        interval_pickup_cost: 0.0,
        interval_empty_km: 0.0,
        forecast: None,
        cell_minutes: 3.0,
        diverting: false,
        one_way: None,
    };
    // 78 floats in (v5's), 27 out: a preference per cell, the count and the flow share.
    let input = policy::Layout::V6.encode(&obs);
    assert_eq!(input.len(), 78);
    let action = v6.act(&input).unwrap();
    assert_eq!(action.len(), 27);
    assert_eq!(
        v6.decide(&obs).unwrap(),
        policy::Layout::V6.decode(&action, &obs)
    );
    // A v3-sized observation is not its input.
    assert!(v6.act(&policy::Layout::V3.encode(&obs)).is_err());
}

#[test]
fn a_model_is_checked_against_the_grid_it_serves() {
    let policy = load(&fixture("tiny_5x5.onnx")).unwrap();
    policy.check_grid(5, 5).unwrap();
    let chicago = fleetrl::geom::LatLonBox::new(41.86, -87.69, 41.93, -87.60).unwrap();
    assert!(policy.trained_on_latlon(chicago));
    let err = policy.check_grid(4, 5).unwrap_err().to_string();
    assert!(err.contains("5x5 grid, this grid is 4x5"), "{err}");
    // Another box of the same shape is not an error (transfer), but it is not the training box.
    let manhattan = fleetrl::geom::LatLonBox::new(40.70, -74.02, 40.88, -73.91).unwrap();
    policy.check_grid(5, 5).unwrap();
    assert!(!policy.trained_on_latlon(manhattan));
    let err = load(&fixture("grid_4x4.onnx"))
        .unwrap()
        .check_grid(5, 5)
        .unwrap_err();
    assert!(matches!(err, Error::Incompatible { .. }), "{err}");
}

#[test]
fn bad_model_files_are_refused_with_the_reason() {
    let cases = [
        ("no_metadata.onnx", "metadata fleetrl.layout: missing"),
        (
            "wrong_layout.onnx",
            "\"fleetrl-grid-v0\"; this build reads \"fleetrl-grid-v2\" and \"fleetrl-grid-v3\"",
        ),
        (
            "layout_mismatch.onnx",
            "does not take the 76 floats of layout fleetrl-grid-v3 on a 5x5 grid",
        ),
        (
            "short_action.onnx",
            "its action has 10 entries; a 5x5 grid needs 26",
        ),
    ];
    for (file, want) in cases {
        let err = load(&fixture(file)).unwrap_err().to_string();
        assert!(err.contains(want), "{file}: {err}");
    }
    let err = load(&fixture("missing.onnx")).unwrap_err().to_string();
    assert!(err.contains("no such file"), "{err}");
    let tmp = crate::TestDir::new("fleetrl-garbage");
    let garbage = tmp.join("garbage.onnx");
    std::fs::write(&garbage, b"not a model").unwrap();
    let err = load(&garbage).unwrap_err();
    assert!(matches!(err, Error::Model { .. }), "{err}");
}

/// The synthetic city on an 8 x 8 lattice, 5 x 5 cells; t-SAR's days have `training_trips`.
fn small_city(training_trips: usize) -> SyntheticSource {
    let net = fleetrl::demand::synthetic::NetworkParams {
        side: 8,
        extent_m: 6000.0,
        seed: 0,
    };
    SyntheticSource::new(net, 5, 5, training_trips)
}

#[test]
fn the_rl_rebalancer_runs_in_an_evaluation_and_is_deterministic() {
    let policy = Arc::new(load(&fixture("tiny_5x5.onnx")).unwrap());
    let source = small_city(500);
    let spec = EvalSpec {
        trips: 800,
        rebalancers: vec![RebalancerKind::Nr, RebalancerKind::Rl],
        seeds: 3,
        first_seed: 0,
        sim: Config {
            vehicles: 40,
            ..Config::default()
        },
        rr_max_requests: None,
        objective: fleetrl::metrics::Objective::Pickup,
        lambda: 0.0,
        policy: Some(policy),
        dispatcher: fleetrl::dispatch::DispatcherKind::default(),
    };
    let a = eval::evaluate(&source, &spec, &|| {}).unwrap();
    let b = eval::evaluate(&source, &spec, &|| {}).unwrap();
    let rl = &a.rebalancers[1];
    assert_eq!(rl.name, "rl");
    // Random weights still ask for some fraction of the free vehicles at every step.
    assert!(rl.rebalancing_issued.mean > 0.0);
    assert_eq!(rl.mean_wait_min, b.rebalancers[1].mean_wait_min);
    assert_eq!(
        rl.rebalancing_issued.mean,
        b.rebalancers[1].rebalancing_issued.mean
    );
    let no_policy = EvalSpec {
        policy: None,
        ..spec
    };
    let err = eval::evaluate(&source, &no_policy, &|| {}).unwrap_err();
    assert!(err.to_string().contains("--model"), "{err}");
}

#[test]
fn a_training_day_shows_t_sars_forecast_unless_it_goes_without() {
    use fleetrl::eval::ScenarioSource;
    use fleetrl::policy::{Episode, EpisodeSpec, Layout};
    use fleetrl::rebalance::{Forecast, PlusOne, RebalanceAction, Rebalancer};
    let source = small_city(400);
    let spec = |share: f64| EpisodeSpec {
        trips: 1_200,
        sim: Config {
            vehicles: 30,
            rebalance_interval_min: 60,
            ..Config::default()
        },
        objective: fleetrl::metrics::Objective::Pickup,
        lambda: 0.0,
        no_forecast_share: share,
        skip_quiet: false,
    };
    let seed = 7;
    let forecast = Forecast::record(&source.training_day(seed), 60).rescaled_for(400, 1_200);
    let mut ep = Episode::start(&source, &spec(0.0), seed).unwrap();
    assert!(ep.has_forecast());
    assert_eq!(ep.obs_len(), Layout::V5.obs_len(25));
    assert_eq!(Layout::V5.obs_len(25), Layout::V3.obs_len(25) + 2);
    let mut rng = rand::SeedableRng::seed_from_u64(0);
    for _ in 0..6 {
        let obs = ep.observation().clone();
        // The minutes to drive a cell: its side at the network's mean speed of the hour, the
        // last number of the vector.
        let day = source.training_day(seed);
        let hour = (obs.minute / 60 % 24) as usize;
        let want_minutes = day.grid.cell_side_m() / day.network.mean_speed_mps(hour) / 60.0;
        assert!((obs.cell_minutes as f64 - want_minutes).abs() < 1e-4);
        assert!(
            (0.5..20.0).contains(&want_minutes),
            "{want_minutes} min a cell"
        );
        assert_eq!(ep.obs()[76], obs.cell_minutes / policy::CELL_MINUTES_SCALE);
        assert_eq!(ep.obs()[77], policy::fleet_density(30, 25));
        // t-SAR's matrices around the interval, pooled, shrunk toward R_t by the trips they
        // rest on and the free vehicles.
        let (pooled, evidence) = forecast.pooled_at(obs.minute).unwrap();
        let mut want = pooled.clone();
        fleetrl::rebalance::shrink_forecast(
            &mut want,
            obs.waiting_requests.as_slice(),
            evidence,
            obs.free_vehicles.total(),
        );
        assert_eq!(obs.forecast.as_deref(), Some(want.as_slice()));
        if evidence > 0.0 && obs.waiting_requests.total() > 0 {
            assert_ne!(want, pooled, "shrunk");
        }
        // The third grid is the forecast per vehicle (x cells / fleet), clipped.
        let scale = 25.0 / 30.0;
        for (c, f) in want.iter().enumerate() {
            assert_eq!(ep.obs()[50 + c], (f * scale).clamp(0.0, policy::OBS_CLIP));
        }
        let action = PlusOne.decide(&obs, &mut rng);
        assert!(!ep.step_with(action).unwrap().done);
    }
    // Without a forecast, the third grid repeats R_t at the first step; later it is the day's
    // last requests pooled and shrunk (`RecentRequests`), as eval and the service read them.
    let mut ep = Episode::start(&source, &spec(1.0), seed).unwrap();
    assert!(!ep.has_forecast());
    assert_eq!(ep.obs()[25..50], ep.obs()[50..75]);
    let mut mirror = fleetrl::rebalance::RecentRequests::default();
    let mut pooled_steps = 0;
    for _ in 0..10 {
        let obs = ep.observation().clone();
        let mut bare = obs.clone();
        bare.forecast = None;
        let want = mirror.fill(bare, i64::from(obs.minute)).forecast.unwrap();
        assert_eq!(obs.forecast.as_deref(), Some(want.as_slice()));
        let recent: Vec<f32> = obs
            .waiting_requests
            .as_slice()
            .iter()
            .map(|&n| n as f32)
            .collect();
        pooled_steps += usize::from(want != recent);
        let action = PlusOne.decide(&obs, &mut rng);
        if ep.step_with(action).unwrap().done {
            break;
        }
    }
    assert!(pooled_steps > 0, "the pool differs from R_t on some step");
    let ep = Episode::start(&source, &spec(1.0), seed).unwrap();
    // The days without one are a function of the seed: about the share of them.
    let half = spec(0.5);
    let without = (0..400).filter(|&s| half.without_forecast(s)).count();
    assert!((160..240).contains(&without), "{without} of 400");
    assert_eq!(
        (0..400)
            .map(|s| half.without_forecast(s))
            .collect::<Vec<_>>(),
        (0..400)
            .map(|s| spec(0.5).without_forecast(s))
            .collect::<Vec<_>>()
    );
    assert!(matches!(
        PlusOne.decide(ep.observation(), &mut rng),
        RebalanceAction::Cells(_) | RebalanceAction::None
    ));
}

#[test]
fn skipping_quiet_steps_changes_nothing_but_the_steps_the_policy_sees() {
    use fleetrl::demand::worlds::DayParams;
    use fleetrl::policy::{Episode, EpisodeSpec};
    let source = WorldsSource::new();
    // A partial day that starts late: hours of nothing before its first request.
    let seed = (0..)
        .find(|&s| {
            let p = DayParams::of(s);
            p.start_h >= 6 && p.hours <= 12 && p.daily_trips < 2_000
        })
        .unwrap();
    let spec = |skip_quiet: bool| EpisodeSpec {
        trips: 0,
        sim: Config {
            vehicles: 1,
            rebalance_interval_min: 30,
            ..Config::default()
        },
        objective: fleetrl::metrics::Objective::Pickup,
        lambda: 0.0,
        no_forecast_share: 0.0,
        skip_quiet,
    };
    let run = |skip: bool| {
        let mut ep = Episode::start(&source, &spec(skip), seed).unwrap();
        assert_eq!(
            ep.fleet(),
            DayParams::of(seed).vehicles,
            "the world's fleet"
        );
        let (mut steps, mut reward) = (0, 0.0);
        let action = vec![0.3f32; ep.action_len()];
        while !ep.is_done() {
            reward += ep.step(&action).unwrap().reward;
            steps += 1;
        }
        (steps, reward, ep.report())
    };
    let (all_steps, all_reward, all) = run(false);
    let (steps, reward, skipped) = run(true);
    assert_eq!(all_steps, 48);
    assert!(steps < all_steps - 8, "{steps} of {all_steps}");
    assert_eq!(skipped.trace_hash, all.trace_hash);
    // The costs before the first decision are dropped, the rest kept.
    assert!(
        reward >= all_reward - 1e-9 && reward < 0.0,
        "{reward} {all_reward}"
    );
}

/// The untrained policy (random weights) and `rebalancers` on 3 days of the small city, 800
/// trips and 40 vehicles, every 30 min: where `auto`'s choices are the test's, not a trained
/// file's.
fn untrained_on_small_city(rebalancers: Vec<RebalancerKind>) -> (SyntheticSource, EvalSpec) {
    let policy = Arc::new(load(&fixture("tiny_5x5.onnx")).unwrap());
    let spec = EvalSpec {
        trips: 800,
        rebalancers,
        seeds: 3,
        first_seed: 0,
        sim: Config {
            vehicles: 40,
            rebalance_interval_min: 30,
            ..Config::default()
        },
        rr_max_requests: None,
        objective: fleetrl::metrics::Objective::Pickup,
        lambda: 0.0,
        policy: Some(policy),
        dispatcher: fleetrl::dispatch::DispatcherKind::default(),
    };
    (small_city(800), spec)
}

#[test]
fn auto_runs_what_the_history_chose_and_the_same_again() {
    use RebalancerKind::{Auto, Mcf, Nr, PlusOne, Rl, TSar};
    let (source, mut spec) = untrained_on_small_city(vec![Auto, Rl, PlusOne, TSar, Mcf, Nr]);
    // 60 vehicles: enough free ones that the untrained policy's random share of them moves
    // too many (at 40 it is level with the baselines on these days' histories).
    spec.sim.vehicles = 60;
    let a = eval::evaluate(&source, &spec, &|| {}).unwrap();
    let auto = &a.rebalancers[0];
    assert_eq!(auto.name, "auto");
    for (i, day) in auto.per_seed.iter().enumerate() {
        let choice = day.auto.as_ref().expect("auto says what it ran");
        let names: Vec<&str> = choice.scores.iter().map(|s| s.0).collect();
        assert_eq!(names, ["rl", "plus-one", "t-sar", "mcf", "nr"]);
        assert_eq!(choice.filled_scores.len(), 5);
        // 800 trips a half-day replay: the most replays.
        assert_eq!(choice.replays, eval::AUTO_MAX_REPLAYS);
        // An 800-trip history halves into 400-trip days, the fleet scaled to them.
        assert_eq!((choice.half_trips, choice.half_vehicles), (400, 30));
        // Its day is the chosen rebalancer's, run for run.
        let picked = a
            .rebalancers
            .iter()
            .find(|r| r.name == choice.picked.name())
            .unwrap();
        assert_eq!(day.report, picked.per_seed[i].report, "seed {}", day.seed);
    }
    // The untrained policy asks for a random share of the free vehicles everywhere: on this
    // city a baseline beats it on the history of some day.
    assert!(
        auto.per_seed
            .iter()
            .any(|d| d.auto.as_ref().unwrap().picked != Rl),
        "{:?}",
        auto.per_seed.iter().map(|d| &d.auto).collect::<Vec<_>>()
    );
    // Its line says the halves were thinner than the scored days, and is silent once they are
    // not.
    let line = auto.auto_summary().unwrap();
    assert!(
        line.contains("thinner days than the scored ones, 400 trips on 30 vehicles against 800"),
        "{line}"
    );
    let mut full = auto.clone();
    for day in &mut full.per_seed {
        day.auto.as_mut().unwrap().half_trips = day.report.requests;
    }
    let line = full.auto_summary().unwrap();
    assert!(line.ends_with("(chosen on the history's halves)"), "{line}");
    // Halves a few trips short of the day (two days drawn alike) are days of its size too.
    for day in &mut full.per_seed {
        day.auto.as_mut().unwrap().half_trips = day.report.requests * 95 / 100;
    }
    let line = full.auto_summary().unwrap();
    assert!(line.ends_with("(chosen on the history's halves)"), "{line}");
    let b = eval::evaluate(&source, &spec, &|| {}).unwrap();
    let choices = |r: &eval::EvalReport| {
        r.rebalancers[0]
            .per_seed
            .iter()
            .map(|d| d.auto.clone())
            .collect::<Vec<_>>()
    };
    assert_eq!(choices(&a), choices(&b));
}

#[test]
fn auto_today_chooses_on_the_days_requests_so_far_and_runs_its_choice() {
    use RebalancerKind::{AutoToday, Nr, PlusOne, RlNoForecast};
    use fleetrl::eval::ScenarioSource as _;
    let (source, mut spec) = untrained_on_small_city(vec![AutoToday, RlNoForecast, PlusOne, Nr]);
    // 60 vehicles, as `auto`'s test: at 40 the untrained policy, reading the day's last
    // requests at their level, is level with +1 and NR on these days so far.
    spec.sim.vehicles = 60;
    let a = eval::evaluate(&source, &spec, &|| {}).unwrap();
    let today = &a.rebalancers[0];
    assert_eq!(today.name, "auto-today");
    let mut switched = None;
    for (i, day) in today.per_seed.iter().enumerate() {
        let trips = source.day(spec.trips, day.seed);
        let first_min = (trips.trips()[0].time_s / 60.0).ceil() as u32;
        assert!(
            !day.auto_today.is_empty(),
            "a day of 800 requests is chosen on"
        );
        let mut last = 0;
        for c in &day.auto_today {
            // At the first decision of a 3 h span from the day's first request (a span may be
            // skipped, never two chosen), on the requests made before then.
            let span = (c.minute - first_min) / eval::AUTO_TODAY_EVERY_MIN;
            let start = first_min + span * eval::AUTO_TODAY_EVERY_MIN;
            assert!(span > last, "{c:?}");
            assert_eq!(c.minute, start.div_ceil(30) * 30, "{c:?}");
            last = span;
            let before = trips
                .trips()
                .iter()
                .filter(|t| t.time_s < c.minute as f64 * 60.0)
                .count();
            assert_eq!(c.trips, before);
            let names: Vec<&str> = c.choice.scores.iter().map(|s| s.0).collect();
            assert_eq!(names, ["rl-no-forecast", "plus-one", "nr"]);
            assert!(c.choice.replays <= eval::AUTO_TODAY_MAX_REPLAYS);
        }
        // A day that never leaves the policy is the policy's, run for run.
        if day
            .auto_today
            .iter()
            .all(|c| c.choice.picked == RlNoForecast)
        {
            assert_eq!(day.report, a.rebalancers[1].per_seed[i].report);
        } else if switched.is_none() {
            switched = Some(day.seed);
        }
    }
    // The untrained policy asks for a random share of the free vehicles: on this city a
    // baseline serves some day's first hours better.
    let seed = switched.expect("a day where auto-today changed");
    let line = today.auto_summary().unwrap();
    assert!(
        line.starts_with("auto-today kept rl-no-forecast all day on")
            && line.contains("changed on"),
        "{line}"
    );
    let frames = |kind| eval::record_day(&source, &spec, kind, seed).unwrap();
    let (ran, policy) = (frames(AutoToday), frames(RlNoForecast));
    let choices = &today
        .per_seed
        .iter()
        .find(|d| d.seed == seed)
        .unwrap()
        .auto_today;
    let first = choices
        .iter()
        .find(|c| c.choice.picked != RlNoForecast)
        .unwrap();
    // Until its first change it decides as the policy does; from then until its next choice,
    // as what it chose.
    for (f, p) in ran
        .iter()
        .zip(&policy)
        .take_while(|(f, _)| f.minute < first.minute)
    {
        assert_eq!(f.rebalancing, p.rebalancing, "minute {}", f.minute);
    }
    let until = choices
        .iter()
        .find(|c| c.minute > first.minute)
        .map_or(u32::MAX, |c| c.minute);
    let after: Vec<_> = ran
        .iter()
        .filter(|f| f.minute >= first.minute && f.minute < until)
        .collect();
    assert!(!after.is_empty());
    for f in after {
        match first.choice.picked {
            Nr => assert_eq!(f.rebalancing.total(), 0, "minute {}", f.minute),
            // +1: a request in the cell of every recent one, up to the free vehicles.
            PlusOne => {
                let (want, free) = (f.waiting_requests.total(), f.free_vehicles.total());
                let asked = f.rebalancing.total();
                if want <= free {
                    assert_eq!(asked, want, "minute {}", f.minute);
                } else {
                    assert!(asked <= free, "minute {}", f.minute);
                }
            }
            k => panic!("{k:?} is not a candidate"),
        }
    }
    let b = eval::evaluate(&source, &spec, &|| {}).unwrap();
    let log = |r: &eval::EvalReport| {
        r.rebalancers[0]
            .per_seed
            .iter()
            .map(|d| d.auto_today.clone())
            .collect::<Vec<_>>()
    };
    assert_eq!(log(&a), log(&b));
}

#[test]
fn rl_lookahead_checks_the_policy_where_the_fleet_is_busy_and_is_the_policy_elsewhere() {
    use RebalancerKind::{Rl, RlLookahead};
    let policy = Arc::new(load(&repo("models/policy.onnx")).unwrap());
    let spec = |vehicles: usize, first_seed: u64, seeds: u32| EvalSpec {
        trips: 800,
        rebalancers: vec![Rl, RlLookahead],
        seeds,
        first_seed,
        sim: Config {
            vehicles,
            rebalance_interval_min: 30,
            ..Config::default()
        },
        rr_max_requests: None,
        objective: fleetrl::metrics::Objective::Pickup,
        lambda: 0.0,
        policy: Some(Arc::clone(&policy)),
        dispatcher: fleetrl::dispatch::DispatcherKind::default(),
    };
    // A validation day whose fleet (160 vehicles, 4,926 trips) is busy all afternoon: several
    // of the policy's decisions are checked, and some held.
    let worlds = WorldsSource::new();
    let busy = eval::evaluate(&worlds, &spec(0, 1684, 1), &|| {}).unwrap();
    let (rl, look) = (&busy.rebalancers[0], &busy.rebalancers[1]);
    assert_eq!(look.name, "rl-lookahead");
    let log = look.per_seed[0]
        .lookahead
        .expect("rl-lookahead says what it checked");
    assert!(
        log.held <= log.checked && log.checked < log.decisions,
        "{log:?}"
    );
    assert!(log.held > 0, "{log:?}");
    assert!(look.rebalancing_issued.mean < rl.rebalancing_issued.mean);
    assert!(rl.per_seed[0].lookahead.is_none());
    let again = eval::evaluate(&worlds, &spec(0, 1684, 1), &|| {}).unwrap();
    assert_eq!(
        look.per_seed[0].report,
        again.rebalancers[1].per_seed[0].report
    );
    // An ample fleet is never 60 % busy: nothing is checked, and the day is the policy's.
    let ample = eval::evaluate(&small_city(800), &spec(150, 0, 2), &|| {}).unwrap();
    for (rl, look) in ample.rebalancers[0]
        .per_seed
        .iter()
        .zip(&ample.rebalancers[1].per_seed)
    {
        assert_eq!(look.lookahead.unwrap().checked, 0);
        assert_eq!(rl.report, look.report, "seed {}", rl.seed);
    }
}
