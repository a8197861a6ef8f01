//! The learned policy through real ONNX Runtime (`ort`, the library from `scripts/setup-ort`,
//! found through ORT_DYLIB_PATH, which `scripts/test` sets): parity with the Python side,
//! refusal of bad model files, and the `rl` rebalancer in an evaluation.

use fleetrl::eval::{self, EvalSpec, RebalancerKind, SyntheticSource};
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
        std::env::var_os(policy::onnx::DYLIB_ENV).is_some(),
        "set ORT_DYLIB_PATH to libonnxruntime.so (scripts/test does: scripts/setup-ort)"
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
    assert_eq!(info.layout, policy::LAYOUT_VERSION);
    assert!(info.bbox_latlon.is_some());
}

#[test]
fn a_model_is_checked_against_the_grid_it_serves() {
    let policy = load(&fixture("tiny_5x5.onnx")).unwrap();
    policy.check_grid(5, 5).unwrap();
    let chicago = [41.86, -87.69, 41.93, -87.60];
    assert!(policy.trained_on_latlon(chicago));
    let err = policy.check_grid(4, 5).unwrap_err().to_string();
    assert!(err.contains("5x5 grid, this grid is 4x5"), "{err}");
    // Another box of the same shape is not an error (transfer), but it is not the training box.
    let manhattan = [40.70, -74.02, 40.88, -73.91];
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
        ("wrong_layout.onnx", "\"fleetrl-grid-v0\"; this build reads"),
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
    let garbage = std::env::temp_dir().join(format!("fleetrl-garbage-{}.onnx", std::process::id()));
    std::fs::write(&garbage, b"not a model").unwrap();
    let err = load(&garbage).unwrap_err();
    assert!(matches!(err, Error::Model { .. }), "{err}");
    std::fs::remove_file(garbage).unwrap();
}

#[test]
fn the_rl_rebalancer_runs_in_an_evaluation_and_is_deterministic() {
    let policy = Arc::new(load(&fixture("tiny_5x5.onnx")).unwrap());
    let source = SyntheticSource::new(
        fleetrl::demand::synthetic::NetworkParams {
            side: 8,
            extent_m: 6000.0,
            seed: 0,
        },
        5,
        5,
        500,
    );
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
