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

fn fleetrl() -> Command {
    Command::new(env!("CARGO_BIN_EXE_fleetrl"))
}

#[test]
fn eval_prints_the_table_and_writes_json_and_a_png() {
    let dir = std::env::temp_dir().join(format!("fleetrl-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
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
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn bad_arguments_are_refused_with_a_clear_message() {
    let out = fleetrl()
        .args(["eval", "--rebalancers", "nr,magic"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("unknown rebalancer \"magic\""), "{err}");

    let out = fleetrl()
        .args(["eval", "--scenario", "atlantis"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("unknown scenario"));

    let out = fleetrl().args(["eval", "--lambda=-1"]).output().unwrap();
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("--lambda must be a non-negative number")
    );

    let out = fleetrl().args(["eval", "--grid", "5by5"]).output().unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("NXxNY"));

    let out = fleetrl()
        .args(["eval", "--objective", "fastest"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("known: pickup, assignment"), "{err}");
}

#[test]
fn the_papers_objective_leads_with_the_wait_for_assignment() {
    let dir = std::env::temp_dir().join(format!("fleetrl-cli-asg-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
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
    std::fs::remove_dir_all(&dir).ok();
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

    let out = fleetrl()
        .args(["eval", "--scenario", "files", "--trips", "no-such-file.csv"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("neither a number nor an existing file"));
}

#[test]
fn eval_runs_the_learned_policy_and_says_what_is_missing() {
    let model = concat!(env!("CARGO_MANIFEST_DIR"), "/models/policy.onnx");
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
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.lines().any(|l| l.starts_with("RL ")), "{stdout}");
    assert!(stderr.contains("trained on chicago-loop"), "{stderr}");
    assert!(stderr.contains("transfer"), "{stderr}");

    // The rl rebalancer's own errors: no ONNX Runtime configured, no model file.
    let rl_error = |model: &str, ort: Option<&str>| {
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
        if let Some(v) = ort {
            cmd.env("ORT_DYLIB_PATH", v);
        }
        let out = cmd.output().unwrap();
        assert!(!out.status.success());
        String::from_utf8_lossy(&out.stderr).to_string()
    };
    let err = rl_error(model, Some(""));
    assert!(
        err.contains("set ORT_DYLIB_PATH") && err.contains("scripts/setup-ort"),
        "{err}"
    );
    let err = rl_error("/nonexistent/policy.onnx", None);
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
