//! The `fleetrl` binary end to end: the eval command's table, JSON and PNG, and its errors.

use std::process::Command;

/// Runs `cmd`, asserts it succeeded (showing its stderr when not), returns its stdout.
fn stdout_of(cmd: &mut Command) -> String {
    let out = cmd.output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

/// Runs `fleetrl` with `args`, asserts it failed, returns its stderr.
fn refusal(args: &[&str]) -> String {
    let out = fleetrl().args(args).output().unwrap();
    assert!(!out.status.success(), "{args:?} ran");
    String::from_utf8_lossy(&out.stderr).into_owned()
}

fn fleetrl() -> Command {
    Command::new(env!("CARGO_BIN_EXE_fleetrl"))
}

#[test]
fn eval_prints_the_table_and_writes_json_and_a_png() {
    let dir = crate::TestDir::new("fleetrl-cli");
    let (json, png, trade) = (
        dir.join("out.json"),
        dir.join("cdf.png"),
        dir.join("trade.png"),
    );
    let stdout = stdout_of(
        fleetrl()
            .args(["eval", "--scenario", "synthetic", "--trips", "300"])
            .args(["--vehicles", "20", "--seeds", "3"])
            .args(["--rebalancers", "nr,rr,sar-star,t-sar"])
            .arg("--json")
            .arg(&json)
            .arg("--plot")
            .arg(&png)
            .args(["--lambda", "2"])
            .arg("--tradeoff-plot")
            .arg(&trade),
    );
    for label in [
        "NR",
        "RR",
        "SAR*",
        "t-SAR",
        "| scenario (trips/vehicles) |",
        "| 300 / 20 |",
    ] {
        assert!(stdout.contains(label), "missing {label:?} in\n{stdout}");
    }
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    let rebs = v["rebalancers"].as_array().unwrap();
    let names: Vec<&str> = rebs.iter().map(|r| r["name"].as_str().unwrap()).collect();
    assert_eq!(names, ["nr", "rr", "sar-star", "t-sar"]);
    for r in rebs {
        assert!(r["mean_wait_min"].as_f64().unwrap() >= 0.0);
        assert_eq!(r["per_seed"].as_array().unwrap().len(), 3);
        assert!(r["per_seed"][0]["empty_km_share"].as_f64().unwrap() > 0.0);
    }
    assert!(rebs[0]["change_vs_nr_pct"].as_f64().unwrap().abs() < 1e-12);
    // The default objective is the rider's wait: the headline is the wait until pick-up, and
    // both waits are there.
    assert_eq!(v["objective"], "pickup");
    for r in rebs {
        let pickup = r["pickup_wait_min"]["mean"].as_f64().unwrap();
        assert_eq!(r["objective_wait_min"].as_f64().unwrap(), pickup);
        assert!(pickup >= r["mean_wait_min"].as_f64().unwrap());
    }
    // The objective adds 2 x empty km to the passenger-minutes waiting for pick-up, run by run.
    for r in rebs {
        let runs = r["per_seed"].as_array().unwrap();
        let expect: f64 = runs
            .iter()
            .map(|run| {
                let f = |k: &str| run[k].as_f64().unwrap();
                f("pickup_cost_passenger_min") + 2.0 * (f("km_to_pickup") + f("km_rebalancing"))
            })
            .sum::<f64>()
            / runs.len() as f64;
        let got = r["objective"]["mean"].as_f64().unwrap();
        assert!(
            (got - expect).abs() < 1e-6 * expect.max(1.0),
            "{got} vs {expect}"
        );
    }
    assert!(
        stdout.contains("objective = wait until pick-up (passenger-min) + 2 x empty km"),
        "{stdout}"
    );
    let trade = std::fs::read(&trade).unwrap();
    assert_eq!(&trade[..8], b"\x89PNG\r\n\x1a\n");
    let png = std::fs::read(&png).unwrap();
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
    assert!(png.len() > 10_000, "a drawn chart, not an empty image");
}

#[test]
fn bad_arguments_are_refused_with_a_clear_message() {
    let err = refusal(&["eval", "--rebalancers", "nr,magic"]);
    assert!(err.contains("unknown rebalancer \"magic\""), "{err}");

    let err = refusal(&["eval", "--scenario", "atlantis"]);
    assert!(err.contains("unknown scenario"), "{err}");

    let err = refusal(&["eval", "--lambda=-1"]);
    assert!(
        err.contains("--lambda must be a non-negative number"),
        "{err}"
    );

    let err = refusal(&["eval", "--grid", "5by5"]);
    assert!(err.contains("NXxNY"), "{err}");

    let err = refusal(&["eval", "--objective", "fastest"]);
    assert!(err.contains("known: pickup, assignment"), "{err}");

    let err = refusal(&["eval", "--dispatcher", "auction"]);
    assert!(err.contains("known: greedy, batched"), "{err}");

    let err = refusal(&["eval", "--scenario", "worlds", "--vehicles", "50"]);
    assert!(
        err.contains("worlds draws each day's trips and fleet"),
        "{err}"
    );

    let one_nr_day = ["eval", "--seeds", "1", "--rebalancers", "nr"];
    // A setting the simulator refuses is said once, with the run it stopped.
    let err = refusal(&[&one_nr_day[..], &["--capacity", "0"]].concat());
    assert!(
        err.contains("error: seed 0, nr: invalid configuration: capacity must be >= 1"),
        "{err}"
    );
    assert_eq!(err.matches("capacity must be").count(), 1, "{err}");

    // A horizon before the day's first request is refused, not scored as a wait of 0.
    let err = refusal(&[&one_nr_day[..], &["--horizon-min", "0"]].concat());
    assert!(
        err.contains("seed 0: no request at or before --horizon-min 0 (00:00): its first is at"),
        "{err}"
    );
}

#[test]
fn the_batched_dispatcher_and_the_training_worlds_run_from_the_cli() {
    let run = |args: &[&str]| {
        let dir = crate::TestDir::new(&format!("fleetrl-cli-dispatch-{}", args.join("-")));
        let json = dir.join("out.json");
        stdout_of(
            fleetrl()
                .args(["eval", "--seeds", "2", "--rebalancers", "nr,plus-one"])
                .args(args)
                .arg("--json")
                .arg(&json),
        );
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
        v["rebalancers"][1]["pickup_wait_min"]["mean"]
            .as_f64()
            .unwrap()
    };
    let small = [
        "--scenario",
        "synthetic",
        "--trips",
        "600",
        "--vehicles",
        "30",
    ];
    let greedy = run(&small);
    let batched = run(&[&small[..], &["--dispatcher", "batched"]].concat());
    assert!(greedy > 0.0 && batched > 0.0);
    assert_ne!(
        greedy, batched,
        "another dispatcher serves the same day otherwise"
    );
    assert!(run(&["--scenario", "worlds"]) > 0.0);
    assert!(run(&["--scenario", "worlds-tracts"]) > 0.0);
}

#[test]
fn history_days_give_a_worlds_day_a_forecast_from_other_days_of_its_size() {
    let dir = crate::TestDir::new("fleetrl-cli-history-days");
    let run = |extra: &[&str]| {
        let json = dir.join(format!("out{}.json", extra.join("-")));
        let out = fleetrl()
            .args([
                "eval",
                "--scenario",
                "worlds",
                "--seeds",
                "2",
                "--first-seed",
                "5",
            ])
            .args(["--rebalancers", "nr,t-sar"])
            .args(extra)
            .arg("--json")
            .arg(&json)
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
        assert!(out.status.success(), "{stderr}");
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
        let wait = |k: usize| {
            v["rebalancers"][k]["pickup_wait_min"]["mean"]
                .as_f64()
                .unwrap()
        };
        let days = (
            v["trips"].as_u64().unwrap(),
            v["history_trips"].as_u64().unwrap(),
        );
        (wait(0), wait(1), days, stderr)
    };
    let (nr, tsar, (trips, history), stderr) = run(&[]);
    assert!(
        stderr.contains("one other day of each seed's world, 1,500 trips"),
        "{stderr}"
    );
    // 1,500 drawn, those in the day's window kept.
    assert!((1..=1_500).contains(&history), "{history}");
    let (nr2, tsar2, (trips2, history2), stderr2) = run(&["--history-days", "2"]);
    assert!(
        stderr2.contains("2 other days of each seed's world"),
        "{stderr2}"
    );
    assert_eq!(
        (nr, trips),
        (nr2, trips2),
        "the scored days are the same days"
    );
    // Two days of the day's size (each keeps the trips its window holds).
    let ratio = history2 as f64 / trips as f64;
    assert!((1.8..2.2).contains(&ratio), "{history2} against {trips}");
    assert_ne!(tsar, tsar2, "t-SAR's forecast comes from the other history");

    for (args, want) in [
        (
            &["--scenario", "synthetic", "--history-days", "2"][..],
            "--history-days is for worlds",
        ),
        (
            &["--scenario", "worlds", "--history-days", "0"][..],
            "at least 1",
        ),
    ] {
        let err = refusal(&[&["eval"][..], args].concat());
        assert!(err.contains(want), "{args:?}: {err}");
    }
}

#[test]
fn a_network_over_its_routing_memory_or_a_short_run_searches_the_same_day() {
    // 6,400 nodes: 39 MiB of columns, over a 1 MiB routing memory: each drive searches. The
    // run drives 2,000 trips x 2 seeds x 3 rebalancers = 12,000 trips, fewer than 28 a node:
    // `auto` searches too, whatever the memory; `columns` keeps them.
    let dir = crate::TestDir::new("fleetrl-cli-routing");
    let run = |memory_mb: &str, routing: &str| {
        let json = dir.join(format!("eval-{memory_mb}-{routing}.json"));
        let out = fleetrl()
            .args(["eval", "--lattice-side", "80", "--extent-m", "12000"])
            .args(["--trips", "2000", "--vehicles", "60", "--seeds", "2"])
            .args(["--rebalancers", "nr,rr,sar-star"])
            .args(["--routing-memory-mb", memory_mb, "--routing", routing])
            .arg("--json")
            .arg(&json)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let mut v: serde_json::Value =
            serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
        v.as_object_mut().unwrap().remove("wall_s");
        (v, String::from_utf8_lossy(&out.stderr).into_owned())
    };
    let (kept, kept_err) = run("512", "columns");
    let (bounded, bounded_err) = run("1", "auto");
    let (short, short_err) = run("512", "auto");
    let (searched, searched_err) = run("512", "search");
    assert!(!kept_err.contains("routing:"), "{kept_err}");
    assert!(
        bounded_err.contains(
            "the network's 6,400 nodes' columns did not fit --routing-memory-mb 1: each drive searched its own route"
        ),
        "{bounded_err}"
    );
    assert!(
        short_err.contains(
            "routing: the run's 12,000 trips are fewer than 28 a node, 179,200 (--routing columns keeps them): each drive searched its own route"
        ),
        "{short_err}"
    );
    assert!(
        searched_err.contains("routing: --routing search: each drive searched"),
        "{searched_err}"
    );
    assert!(
        kept["rebalancers"][0]["per_seed"]
            .as_array()
            .is_some_and(|r| r.len() == 2)
    );
    assert_eq!(kept, bounded);
    assert_eq!(kept, short);
    assert_eq!(kept, searched);

    let err = refusal(&["eval", "--routing", "fastest"]);
    assert!(err.contains("known: auto, columns, search"), "{err}");
    let err = refusal(&["eval", "--routing-memory-mb", "0"]);
    assert!(
        err.contains("--routing-memory-mb must be at least 1"),
        "{err}"
    );
    let err = refusal(&["eval", "--routing-memory-mb", &u64::MAX.to_string()]);
    assert!(
        err.contains("a number of MiB this machine can address"),
        "{err}"
    );
}

#[test]
fn the_papers_objective_leads_with_the_wait_for_assignment() {
    let dir = crate::TestDir::new("fleetrl-cli-asg");
    let json = dir.join("eval.json");
    let stdout = stdout_of(
        fleetrl()
            .args(["eval", "--trips", "300", "--vehicles", "10", "--seeds", "2"])
            .args(["--rebalancers", "nr,sar-star", "--objective", "assignment"])
            .arg("--json")
            .arg(&json),
    );
    assert!(
        stdout.contains("objective assignment (wait for assignment)"),
        "{stdout}"
    );
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    assert_eq!(v["objective"], "assignment");
    for r in v["rebalancers"].as_array().unwrap() {
        let f = |k: &str| r[k].as_f64().unwrap();
        assert_eq!(f("objective_wait_min"), f("mean_wait_min"));
        assert_eq!(r["objective"]["mean"], r["wait_cost_passenger_min"]["mean"]);
        assert!(r["pickup_wait_min"]["mean"].as_f64().unwrap() >= f("mean_wait_min"));
    }
}

/// `fleetrl eval --scenario files` on the Midtown fixtures (network and requests), then `extra`.
fn eval_on_midtown(extra: &[&str]) -> std::process::Output {
    let fixtures = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures");
    fleetrl()
        .args(["eval", "--scenario", "files", "--network"])
        .arg(fixtures.join("osmnx_midtown.json"))
        .arg("--trips")
        .arg(fixtures.join("hive_midtown.csv"))
        .args(extra)
        .output()
        .unwrap()
}

#[test]
fn eval_runs_on_an_operators_own_files_and_reports_bad_rows() {
    let fixtures = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures");
    let out = fleetrl()
        .args([
            "eval",
            "--scenario",
            "files",
            "--vehicles",
            "5",
            "--seeds",
            "2",
        ])
        .arg("--network")
        .arg(fixtures.join("osmnx_midtown.json"))
        .arg("--trips")
        .arg(fixtures.join("hive_midtown.csv"))
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(
        stderr.contains("50 rows, 41 accepted, 9 rejected"),
        "{stderr}"
    );
    assert!(
        stderr.contains("line 42, o_lat: missing coordinate"),
        "{stderr}"
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        stdout.contains("hive_midtown: 41 trips / 5 vehicles"),
        "{stdout}"
    );
    // No other day: nothing forecasts from the scored day itself.
    assert!(stderr.contains("no --history"), "{stderr}");
    let rows: Vec<&str> = stdout
        .lines()
        .filter_map(|l| l.split_whitespace().next())
        .collect();
    assert!(
        !rows.contains(&"t-SAR") && !rows.contains(&"MCF") && !rows.contains(&"auto"),
        "{stdout}"
    );
    assert!(rows.contains(&"MCF*") && rows.contains(&"+1"), "{stdout}");
    // auto chooses on the day's requests so far instead, and says what it ran.
    assert!(
        stderr.contains("auto chooses on the day's requests so far (auto-today)"),
        "{stderr}"
    );
    assert!(
        rows.contains(&"auto-today") && rows.contains(&"RL-noF"),
        "{stdout}"
    );
    assert!(
        stdout.contains("auto-today kept rl-no-forecast all day on 2 of 2 days; it chooses"),
        "{stdout}"
    );
    // With another day as history, t-SAR and MCF run on it.
    let with_history = fleetrl()
        .args([
            "eval",
            "--scenario",
            "files",
            "--vehicles",
            "5",
            "--seeds",
            "1",
        ])
        .args(["--rebalancers", "nr,t-sar,mcf"])
        .arg("--network")
        .arg(fixtures.join("osmnx_midtown.json"))
        .arg("--trips")
        .arg(fixtures.join("hive_midtown.csv"))
        .arg("--history")
        .arg(fixtures.join("hive_midtown.csv"))
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&with_history.stderr);
    assert!(with_history.status.success(), "{stderr}");
    assert!(
        stderr.contains("history ") && !stderr.contains("no --history"),
        "{stderr}"
    );
    // The history's bad rows are shown as the scored day's are.
    assert_eq!(
        stderr.matches("line 42, o_lat: missing coordinate").count(),
        2,
        "{stderr}"
    );
    let stdout = String::from_utf8_lossy(&with_history.stdout);
    assert!(stdout.lines().any(|l| l.starts_with("t-SAR ")), "{stdout}");
    // Asked for by name without one: refused, saying what to give.
    for asked in ["nr,t-sar", "mcf"] {
        let refused = eval_on_midtown(&["--rebalancers", asked]);
        assert!(!refused.status.success());
        let stderr = String::from_utf8_lossy(&refused.stderr);
        assert!(stderr.contains("--history"), "{asked}: {stderr}");
    }
    // The decoder's prior reads a forecast too: without other days it runs without one, the
    // same run as asking for rl-prior-no-forecast by name.
    let prior = |rebalancers: &str| {
        let out = eval_on_midtown(&[
            "--vehicles",
            "5",
            "--seeds",
            "1",
            "--rebalancers",
            rebalancers,
        ]);
        let stderr = String::from_utf8_lossy(&out.stderr).to_string();
        assert!(out.status.success(), "{rebalancers}: {stderr}");
        let row = String::from_utf8_lossy(&out.stdout)
            .lines()
            .find(|l| l.starts_with("RL-prior"))
            .map(str::to_string);
        (stderr, row)
    };
    let (stderr, mapped) = prior("nr,rl-prior");
    assert!(
        stderr.contains("rl-prior runs without a forecast (rl-prior-no-forecast)"),
        "{stderr}"
    );
    let mapped = mapped.expect("a row for the prior");
    assert!(mapped.starts_with("RL-prior-noF "), "{mapped}");
    assert_eq!(Some(mapped), prior("nr,rl-prior-no-forecast").1);
    let drawn = eval_on_midtown(&[
        "--rebalancers",
        "nr",
        "--heatmap",
        "unused.png",
        "--heatmap-rebalancer",
        "rl-prior",
    ]);
    assert!(!drawn.status.success());
    assert!(
        String::from_utf8_lossy(&drawn.stderr).contains("rl-prior-no-forecast"),
        "{}",
        String::from_utf8_lossy(&drawn.stderr)
    );

    let err = refusal(&["eval", "--scenario", "files", "--trips", "no-such-file.csv"]);
    assert!(
        err.contains("neither a number nor an existing file"),
        "{err}"
    );

    // A file none of whose rows is usable: refused, its cause said once.
    let dir = crate::TestDir::new("cli-bad-rows");
    let bad = dir.join("outside.csv");
    std::fs::write(
        &bad,
        "request_id,o_lat,o_lon,d_lat,d_lon,departure_time,passengers\nx,1,2,3,4,5,1\n",
    )
    .unwrap();
    let out = fleetrl()
        .args(["eval", "--scenario", "files", "--rebalancers", "nr"])
        .arg("--network")
        .arg(fixtures.join("osmnx_midtown.json"))
        .arg("--trips")
        .arg(&bad)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(stderr.matches("no usable rows").count(), 1, "{stderr}");
    assert!(
        stderr.contains("origin outside the network's area"),
        "{stderr}"
    );
}

#[test]
fn eval_runs_the_learned_policy_and_says_what_is_missing() {
    let model = concat!(env!("CARGO_MANIFEST_DIR"), "/models/policy.onnx");
    let dir = crate::TestDir::new("fleetrl-cli-rl");
    let json = dir.join("rl.json");
    let out = fleetrl()
        .args([
            "eval",
            "--scenario",
            "synthetic",
            "--trips",
            "400",
            "--vehicles",
            "20",
        ])
        .args(["--rebalancers", "nr,rl", "--seeds", "2", "--model", model])
        .arg("--json")
        .arg(&json)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.lines().any(|l| l.starts_with("RL ")), "{stdout}");
    // The policy against each rebalancer, paired over the seeds: RL's wait minus NR's, day by
    // day, as the JSON has them.
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    let days = |i: usize| -> Vec<f64> {
        (v["rebalancers"][i]["per_seed"].as_array().unwrap().iter())
            .map(|d| d["pickup_wait_min"]["mean"].as_f64().unwrap())
            .collect()
    };
    let (nr, rl) = (days(0), days(1));
    let d: Vec<f64> = rl.iter().zip(&nr).map(|(a, b)| a - b).collect();
    let mean = (d[0] + d[1]) / 2.0;
    // The sample variance over one degree of freedom, over two days.
    let se = (((d[0] - mean).powi(2) + (d[1] - mean).powi(2)) / 2.0).sqrt();
    let lower = d.iter().filter(|&&x| x < 0.0).count();
    let line = stdout
        .lines()
        .find(|l| l.starts_with("RL against each, paired over the 2 seeds"))
        .unwrap_or_else(|| panic!("no paired line in\n{stdout}"));
    assert!(
        line.ends_with(&format!("NR {mean:+.3} ± {se:.3} ({lower})")),
        "{line}"
    );
    assert!(stderr.contains("trained on chicago-loop"), "{stderr}");
    assert!(stderr.contains("transfer"), "{stderr}");

    // The Manhattan fine-tune on its own city: no transfer notice, the model's interval.
    let manhattan = concat!(env!("CARGO_MANIFEST_DIR"), "/models/manhattan.onnx");
    let out = fleetrl()
        .args([
            "eval",
            "--scenario",
            "manhattan",
            "--trips",
            "3000",
            "--vehicles",
            "300",
        ])
        .args(["--rebalancers", "rl", "--seeds", "1", "--model", manhattan])
        .args(["--rebalance-interval-min", "30"])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains("trained on manhattan"), "{stderr}");
    assert!(
        !stderr.contains("transfer") && !stderr.contains("meant to run"),
        "{stderr}"
    );

    // The rl rebalancer's own errors: no ONNX Runtime found (none configured, none in an empty
    // HOME's cache, and no python3 on PATH to fetch one), no model file.
    let bare_home = crate::TestDir::new("fleetrl-cli-home");
    let no_runtime = |cmd: &mut Command| {
        cmd.env("ORT_DYLIB_PATH", "")
            .env("HOME", &bare_home)
            .env("PATH", &bare_home);
    };
    let rl_error = |model: &str, bare: bool| {
        let mut cmd = fleetrl();
        cmd.args([
            "eval",
            "--trips",
            "100",
            "--rebalancers",
            "rl",
            "--seeds",
            "1",
        ])
        .args(["--model", model]);
        if bare {
            no_runtime(&mut cmd);
        }
        let out = cmd.output().unwrap();
        assert!(!out.status.success());
        String::from_utf8_lossy(&out.stderr).to_string()
    };
    let err = rl_error(model, true);
    assert!(
        err.contains("ORT_DYLIB_PATH")
            && err.contains("scripts/setup-ort")
            && err.contains("python3"),
        "{err}"
    );
    // The default list without a runtime: one line says how to get it, the rest still runs.
    let mut cmd = fleetrl();
    cmd.args(["eval", "--trips", "100", "--vehicles", "10", "--seeds", "1"]);
    no_runtime(&mut cmd);
    let out = cmd.output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    let left_out: Vec<&str> = stderr
        .lines()
        .filter(|l| l.contains("rl and auto left out"))
        .collect();
    assert!(
        left_out.len() == 1 && left_out[0].contains("scripts/setup-ort"),
        "{stderr}"
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.lines().any(|l| l.starts_with("NR ")), "{stdout}");
    assert!(stdout.lines().any(|l| l.starts_with("MCF* ")), "{stdout}");
    assert!(!stdout.lines().any(|l| l.starts_with("RL ")), "{stdout}");
    // The library where scripts/setup-ort keeps it is found without ORT_DYLIB_PATH: the
    // default list shows rl.
    if let Some(lib) = fleetrl::policy::runtime::locate(None) {
        let v = fleetrl::policy::runtime::pinned_version();
        let dir = bare_home.join(format!(".cache/fleetrl/onnxruntime-{v}"));
        std::fs::create_dir_all(&dir).unwrap();
        let cached = dir.join(format!("libonnxruntime.so.{v}"));
        let _ = std::fs::remove_file(&cached);
        std::os::unix::fs::symlink(&lib, &cached).unwrap();
        let out = fleetrl()
            .args(["eval", "--trips", "100", "--vehicles", "10", "--seeds", "1"])
            .arg("--model")
            .arg(model)
            .env_remove("ORT_DYLIB_PATH")
            .env("HOME", &bare_home)
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success(), "{stderr}");
        assert!(!stderr.contains("left out: ONNX Runtime"), "{stderr}");
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert!(stdout.lines().any(|l| l.starts_with("RL ")), "{stdout}");
    }
    let err = rl_error("/nonexistent/policy.onnx", false);
    assert!(
        err.contains("/nonexistent/policy.onnx") && err.contains("no such file"),
        "{err}"
    );
}

#[test]
fn serve_checks_its_dispatcher_flag_before_anything_else() {
    for (flag, expected) in [
        (
            "ftp://dispatch.example",
            "dispatcher must be an http:// or https:// URL",
        ),
        ("sim:synthetic", "shadow mode needs a scenario on a map"),
        ("sim:atlantis", "shadow mode needs a scenario on a map"),
    ] {
        let out = fleetrl()
            .args(["serve", "--dispatcher", flag])
            .env_remove("FLEETRL_DISPATCHER")
            .env("FLEETRL_MODEL", "/nonexistent/policy.onnx")
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success());
        assert!(
            err.contains("--dispatcher") && err.contains(expected),
            "{flag}: {err}"
        );
    }
}

/// The operator's recorded demand, as the service records it (the real `Recorder` and its log),
/// becomes a request CSV with `fleetrl record export` that evaluates exactly like the day it
/// was recorded from: the path to training on an operator's own demand.
#[test]
fn a_recorded_day_exports_to_a_csv_that_evaluates_like_the_source_day() {
    use fleetrl::service::recorded::Recorder;
    use fleetrl::service::state::{Position, Snapshot, Vehicle, VehicleStatus, WaitingRequest};

    let fixtures = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures");
    let dir = crate::TestDir::new("fleetrl-record");
    let (log, exported, source) = (
        dir.join("record.jsonl"),
        dir.join("day.csv"),
        dir.join("source.csv"),
    );
    let _ = std::fs::remove_file(&log);
    // New York in December: local = UTC - 5 h. 2014-12-21 00:00 local in Unix seconds.
    let offset_min = -300;
    let midnight = 16_425.0 * 86_400.0 + 300.0 * 60.0;
    // The fixture's well-formed rows (both ends, a time on 2014-12-21, passengers), as the
    // snapshots of a live day would carry them, plus a request without a destination.
    let mut rdr = csv::ReaderBuilder::new()
        .flexible(true)
        .from_path(fixtures.join("hive_midtown.csv"))
        .unwrap();
    let mut rows = Vec::new();
    for rec in rdr.records() {
        let rec = rec.unwrap();
        // Finite numbers only: the service refuses a snapshot with NaN before recording it.
        let num = |i: usize| {
            rec.get(i)
                .and_then(|s| s.parse::<f64>().ok())
                .filter(|x| x.is_finite())
        };
        let time = rec.get(5).and_then(|s| s.strip_prefix("2014-12-21 "));
        let (Some(ol), Some(on), Some(dl), Some(dn), Some(time), Some(p)) =
            (num(1), num(2), num(3), num(4), time, num(6))
        else {
            continue;
        };
        let hms: Vec<f64> = time.split(':').map(|x| x.parse().unwrap()).collect();
        let t = hms[0] * 3600.0 + hms[1] * 60.0 + hms[2];
        rows.push((rec.get(0).unwrap().to_string(), ol, on, dl, dn, t, p as u8));
    }
    rows.sort_by(|a, b| a.5.total_cmp(&b.5));
    let mut csv_text =
        String::from("request_id,o_lat,o_lon,d_lat,d_lon,departure_time,passengers\n");
    for (id, ol, on, dl, dn, t, p) in &rows {
        let (h, m, s) = (*t as u32 / 3600, *t as u32 % 3600 / 60, *t as u32 % 60);
        csv_text.push_str(&format!(
            "{id},{ol},{on},{dl},{dn},2014-12-21 {h:02}:{m:02}:{s:02},{p}\n"
        ));
    }
    std::fs::write(&source, csv_text).unwrap();
    {
        let (mut rec, _) = Recorder::with_log(100_000, offset_min, &log).unwrap();
        let vehicles: Vec<Vehicle> = (0..5)
            .map(|i| Vehicle {
                id: format!("v{i}").into(),
                lat: 40.755,
                lon: -73.99,
                status: VehicleStatus::Free,
                capacity: 4,
                free_at: None,
                free_at_time: None,
            })
            .collect();
        for (id, ol, on, dl, dn, t, p) in &rows {
            let request = |id: String, destination| WaitingRequest {
                id: id.into(),
                lat: *ol,
                lon: *on,
                passengers: *p,
                requested_at: midnight + t,
                destination,
            };
            let snapshot = Snapshot {
                time: midnight + t + 20.0,
                vehicles: vehicles.clone(),
                requests: vec![
                    request(id.clone(), Some(Position { lat: *dl, lon: *dn })),
                    request(format!("{id}, no destination"), None),
                ],
            };
            // Seen twice (two snapshots), recorded once.
            rec.observe(&snapshot).unwrap();
            rec.observe(&Snapshot {
                time: snapshot.time + 60.0,
                ..snapshot
            })
            .unwrap();
        }
        // The next morning's first request: 2014-12-21 is over.
        let next = WaitingRequest {
            id: "next-day".into(),
            lat: 40.755,
            lon: -73.99,
            passengers: 1,
            requested_at: midnight + 86_400.0 + 3_600.0,
            destination: Some(Position {
                lat: 40.75,
                lon: -73.985,
            }),
        };
        rec.observe(&Snapshot {
            time: next.requested_at + 10.0,
            vehicles: vehicles[..2].to_vec(),
            requests: vec![next],
        })
        .unwrap();
    }
    let n = rows.len();
    let record = |sub: &str| {
        let mut cmd = fleetrl();
        cmd.args(["record", sub, "--utc-offset-min", "-300", "--record-log"])
            .arg(&log);
        cmd
    };
    let days = stdout_of(&mut record("days"));
    let lines: Vec<&str> = days.lines().collect();
    assert_eq!(lines.len(), 2, "{days}");
    assert!(lines[0].starts_with("2014-12-21"), "{days}");
    let words = |line: &str| {
        line.split_whitespace()
            .map(String::from)
            .collect::<Vec<_>>()
    };
    let (all, with) = ((2 * n).to_string(), n.to_string());
    assert_eq!(
        words(lines[0]),
        [
            "2014-12-21",
            &all,
            "requests",
            &with,
            "with",
            "a",
            "destination",
            "fleet",
            "5"
        ]
    );
    assert!(
        lines[1].starts_with("2014-12-22") && lines[1].contains("not over yet"),
        "{days}"
    );

    // Without --day: the latest day that is over.
    let out = stdout_of(record("export").arg("--out").arg(&exported));
    assert!(out.contains(&format!("{n} trips")), "{out}");
    let text = std::fs::read_to_string(&exported).unwrap();
    assert_eq!(text.lines().count(), n + 1);
    assert!(
        text.lines()
            .nth(1)
            .unwrap()
            .ends_with(",2014-12-21 00:15:00.000,1"),
        "{text}"
    );

    let eval = |trips: &std::path::Path, json: &std::path::Path| {
        stdout_of(
            fleetrl()
                .args([
                    "eval",
                    "--scenario",
                    "files",
                    "--vehicles",
                    "5",
                    "--seeds",
                    "2",
                ])
                .args(["--rebalancers", "nr,rr"])
                .arg("--network")
                .arg(fixtures.join("osmnx_midtown.json"))
                .arg("--trips")
                .arg(trips)
                .arg("--json")
                .arg(json),
        );
        let v: serde_json::Value = serde_json::from_slice(&std::fs::read(json).unwrap()).unwrap();
        v["rebalancers"].clone()
    };
    let from_source = eval(&source, &dir.join("source.json"));
    let from_record = eval(&exported, &dir.join("record.json"));
    let served = from_source[0]["per_seed"][0]["requests"].as_u64().unwrap();
    assert!(served >= 30 && served <= n as u64, "{from_source}");
    assert_eq!(from_record, from_source);

    // A day with nothing recorded, and a date that is not one, are refused by name.
    let out = record("export")
        .args(["--day", "2014-12-25", "--out"])
        .arg(dir.join("none.csv"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("no requests recorded on 2014-12-25"));
    assert!(!dir.join("none.csv").exists());
    let out = record("export")
        .args(["--day", "21/12/2014", "--out"])
        .arg(dir.join("none.csv"))
        .output()
        .unwrap();
    assert!(String::from_utf8_lossy(&out.stderr).contains("expected a date, YYYY-MM-DD"));
    let out = fleetrl().args(["record", "days"]).output().unwrap();
    assert!(String::from_utf8_lossy(&out.stderr).contains("no record log: pass --record-log FILE"));
    // The service's own config file (a public address, its token in a secret elsewhere) serves
    // `record` as it is: only its record log and clock count here.
    let toml = dir.join("fleetrl.toml");
    std::fs::write(
        &toml,
        format!(
            "listen = \"0.0.0.0:8080\"\nutc_offset_min = -300\nrecord_log = {:?}\n",
            log.display().to_string()
        ),
    )
    .unwrap();
    let listed = stdout_of(
        fleetrl()
            .args(["record", "days", "--config"])
            .arg(&toml)
            .env_remove("FLEETRL_TOKEN"),
    );
    assert_eq!(listed, days);
}

/// `--heatmap`: the paper's spatial figures, one row per chosen hour; bad hours are refused.
#[test]
fn eval_draws_the_spatial_heatmap_for_one_rebalancer() {
    let dir = crate::TestDir::new("fleetrl-heatmap");
    let png = dir.join("heat.png");
    let size = |hours: &str| {
        let _ = std::fs::remove_file(&png);
        stdout_of(
            fleetrl()
                .args(["eval", "--scenario", "synthetic", "--trips", "2000"])
                .args([
                    "--vehicles",
                    "100",
                    "--seeds",
                    "1",
                    "--rebalancers",
                    "nr,plus-one",
                ])
                .arg("--heatmap")
                .arg(&png)
                .args(["--heatmap-hours", hours]),
        );
        let bytes = std::fs::read(&png).unwrap();
        assert_eq!(&bytes[1..4], b"PNG");
        let be = |i: usize| u32::from_be_bytes(bytes[i..i + 4].try_into().unwrap());
        (be(16), be(20))
    };
    let (w3, h3) = size("6,12,18");
    let (w1, h1) = size("12");
    assert_eq!(w3, w1, "three columns whatever the rows");
    assert!(h3 > 2 * h1, "one row per hour: {h3} against {h1}");
    let out = fleetrl()
        .args([
            "eval",
            "--scenario",
            "synthetic",
            "--trips",
            "300",
            "--seeds",
            "1",
        ])
        .arg("--heatmap")
        .arg(&png)
        .args(["--heatmap-hours", "25"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("0 to 23"));
}

#[test]
fn a_recorded_day_with_fewer_trips_than_asked_reports_what_it_ran() {
    // The Manhattan file holds 19,979 requests; 18,843 end inside the network's area.
    let dir = crate::TestDir::new("fleetrl-cli-fewer");
    let json = dir.join("eval.json");
    let stdout = stdout_of(
        fleetrl()
            .args(["eval", "--scenario", "manhattan", "--trips", "50000"])
            .args(["--vehicles", "300", "--seeds", "1", "--rebalancers", "nr"])
            .arg("--json")
            .arg(&json),
    );
    assert!(stdout.contains("| 18,843 / 300 |"), "{stdout}");
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    assert_eq!(v["trips"], 18_843);
    assert_eq!(v["rebalancers"][0]["per_seed"][0]["requests"], 18_843);
}

#[test]
fn eval_says_which_requests_no_vehicle_can_seat_and_refuses_an_empty_forecast_day() {
    let run = |extra: &[&str]| {
        let out = fleetrl()
            .args(["eval", "--trips", "300", "--vehicles", "20", "--seeds", "1"])
            .args(["--rebalancers", "nr"])
            .args(extra)
            .output()
            .unwrap();
        (
            out.status.success(),
            String::from_utf8_lossy(&out.stderr).to_string(),
        )
    };
    // The synthetic city's parties are 1 to 4 riders; one seat leaves the larger ones waiting.
    let (ok, stderr) = run(&["--capacity", "1"]);
    assert!(ok, "{stderr}");
    let note = stderr
        .lines()
        .find(|l| l.contains("carry more passengers than --capacity 1"))
        .unwrap_or_else(|| panic!("{stderr}"));
    let n: usize = note
        .trim_start_matches("note: ")
        .split_whitespace()
        .next()
        .and_then(|w| w.parse().ok())
        .unwrap_or_else(|| panic!("{note}"));
    assert!(n > 0 && n < 300, "{note}");
    let (ok, stderr) = run(&[]);
    assert!(ok && !stderr.contains("more passengers than"), "{stderr}");

    let (ok, stderr) = run(&["--tsar-training-trips", "0"]);
    assert!(!ok);
    assert!(
        stderr.contains("--tsar-training-trips must be at least 1"),
        "{stderr}"
    );
}

/// A model that loads but whose inference fails asks for nothing at each decision; a run of it
/// would be NR's under the policy's name, so eval refuses it and says why.
#[test]
fn eval_refuses_a_run_whose_policy_inference_failed() {
    let model = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/onnx/nan_5x5_v6.onnx"
    );
    for rebalancers in ["nr,rl", "auto-today"] {
        let out = fleetrl()
            .args(["eval", "--scenario", "chicago-loop", "--trips", "300"])
            .args([
                "--vehicles",
                "20",
                "--seeds",
                "1",
                "--rebalancers",
                rebalancers,
            ])
            .args(["--model", model])
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{rebalancers}: {stderr}");
        assert!(
            stderr.contains("the run is not its own")
                && stderr.contains("of its decisions failed")
                && stderr.contains("the model returned NaN"),
            "{rebalancers}: {stderr}"
        );
    }
}

/// Run from any directory, a plain eval finds the shipped policy as it finds the bundled data.
#[test]
fn eval_finds_the_shipped_policy_from_another_directory() {
    let stdout = stdout_of(
        fleetrl()
            .current_dir(std::env::temp_dir())
            .args(["eval", "--trips", "300", "--vehicles", "20", "--seeds", "1"])
            .args(["--rebalancers", "nr,rl"]),
    );
    assert!(stdout.lines().any(|l| l.starts_with("RL ")), "{stdout}");
}
