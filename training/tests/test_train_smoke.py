"""The real training script, with tiny settings, end to end: train, checkpoint, resume, export."""

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort

TRAINING = Path(__file__).resolve().parents[1]
RUN = "chicago-loop-1500x25-seed0"


def train(out: Path, *extra: str, home: Path | None = None) -> subprocess.CompletedProcess:
    cmd = [sys.executable, str(TRAINING / "train.py"), "--smoke", "--out-dir", str(out), *extra]
    env = {**os.environ, "HOME": str(home)} if home else None
    if env:
        env.pop("RAY_AUTH_TOKEN_PATH", None)
    return subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env)


def test_help_shows_each_options_whole_text():
    done = subprocess.run(
        [sys.executable, str(TRAINING / "train.py"), "--help"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    text = " ".join(done.stdout.split())
    # The last lines of fields whose docstrings run over several lines.
    assert "empty: just --trips x --vehicles. (default: 15000x1000,1500x100,15000x400)" in text
    assert "but for what its layout's decoder changed). (default: )" in text
    assert "--lambda GAE_LAMBDA GAE lambda" in text


def test_numbers_out_of_range_are_refused_before_ray_starts(tmp_path):
    for bad, said in (
        (["--iterations", "0"], "--iterations 0: must be at least 1"),
        (["--lambda", "1.5"], "--lambda 1.5: must be between 0 and 1"),
        (["--lr=-1e-4"], "--lr -0.0001: must be at least 0"),
        (["--clip-param", "0"], "--clip-param 0.0: must be above 0"),
        (["--eval-days", "0"], "--eval-days 0: must be at least 1"),
        (
            ["--minibatch-size", "5000"],
            "--minibatch-size 5000: must be at most --train-batch-size (4000)",
        ),
    ):
        done = subprocess.run(
            [sys.executable, str(TRAINING / "train.py"), "--out-dir", str(tmp_path), *bad],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert done.returncode == 2, (bad, done.stderr[-2000:])
        assert said in done.stderr, (bad, done.stderr[-2000:])
    assert not any(tmp_path.iterdir()), "a refused run writes nothing"


def test_one_iteration_trains_exports_and_resumes(tmp_path):
    export = tmp_path / "models" / "policy.onnx"
    home = tmp_path / "home"
    home.mkdir()
    done = train(tmp_path, "--iterations", "1", "--export", str(export), home=home)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    # The local Ray's token is kept in fleetrl's cache; nothing is written to ~/.ray.
    assert (home / ".cache" / "fleetrl" / "ray" / "auth_token").stat().st_mode & 0o077 == 0
    assert not (home / ".ray").exists()
    # Nor anything else outside fleetrl's cache (Ray's log folders, matplotlib's font cache).
    assert sorted(p.name for p in home.iterdir()) == [".cache"]
    # (ONNX Runtime, whichever program loads it, keeps a device id of its own under
    # ~/.cache/Microsoft; $XDG_CACHE_HOME moves it.)
    assert sorted(p.name for p in (home / ".cache").iterdir() if p.name != "Microsoft") == [
        "fleetrl"
    ]
    run = tmp_path / RUN
    for name in ["checkpoint", "metrics.csv", "learning_curve.png", "policy.onnx", "run.json"]:
        assert (run / name).exists(), name
    rows = list(csv.DictReader((run / "metrics.csv").open()))
    assert [r["iteration"] for r in rows] == ["1"]
    assert float(rows[0]["val_wait_min"]) > 0

    # The exported file is one valid ONNX model with the metadata the Rust side checks.
    model = onnx.load(str(export))
    onnx.checker.check_model(model, full_check=True)
    assert not any(t.data_location == onnx.TensorProto.EXTERNAL for t in model.graph.initializer)
    props = {p.key: p.value for p in model.metadata_props}
    assert props["fleetrl.layout"] == "fleetrl-grid-v7"
    assert props["fleetrl.placement"] == "learned"
    assert props["fleetrl.objective"] == "pickup"
    assert props["fleetrl.rebalance_interval_min"] == "60"
    assert props["fleetrl.grid"] == "5x5"
    assert props["fleetrl.scenario"] == "chicago-loop"
    assert props["fleetrl.trips"] == "1500" and props["fleetrl.vehicles"] == "25"
    assert len(props["fleetrl.bbox_latlon"].split(",")) == 4
    assert props["fleetrl.code_version"]

    # ONNX Runtime here agrees with the PyTorch actions the training process wrote.
    fixture = json.loads(export.with_suffix(".parity.json").read_text())
    obs = np.array([c["obs"] for c in fixture["cases"]], dtype=np.float32)
    want = np.array([c["torch"] for c in fixture["cases"]], dtype=np.float32)
    session = ort.InferenceSession(str(export), providers=["CPUExecutionProvider"])
    got = session.run(["action"], {"obs": obs})[0]
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5)

    # A second run resumes from the checkpoint instead of starting over.
    again = train(tmp_path, "--iterations", "2")
    assert again.returncode == 0, again.stdout[-3000:] + again.stderr[-3000:]
    assert "resumed at iteration 1" in again.stdout
    rows = list(csv.DictReader((run / "metrics.csv").open()))
    assert [r["iteration"] for r in rows] == ["1", "2"]
    # Each iteration's own sampling and learning time, in the resumed run as well.
    assert all(float(r["sample_s"]) > 0 and float(r["learn_s"]) > 0 for r in rows), rows


def test_trains_on_an_operators_own_files(tmp_path):
    """Also through gymnasium's SyncVectorEnv (--vector-env gymnasium), the other way a
    runner's days step."""
    fixtures = TRAINING.parent / "tests" / "fixtures"
    done = train(
        tmp_path,
        "--iterations",
        "1",
        "--vector-env",
        "gymnasium",
        "--scenario",
        "files",
        "--network",
        str(fixtures / "osmnx_midtown.json"),
        "--trips-file",
        str(fixtures / "hive_midtown.csv"),
        "--vehicles",
        "5",
    )
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    model = onnx.load(str(tmp_path / "files-1500x5-seed0" / "policy.onnx"))
    props = {p.key: p.value for p in model.metadata_props}
    assert props["fleetrl.scenario"] == "files"
    # What importing them rejected is said once, as `fleetrl eval` says it.
    assert done.stdout.count("50 rows, 41 accepted, 9 rejected") == 1, done.stdout[-3000:]
    assert "line 42, o_lat: missing coordinate" in done.stdout
    # Without the files it says what is missing, before anything starts.
    missing = train(tmp_path, "--iterations", "1", "--scenario", "files")
    assert missing.returncode != 0
    assert "--scenario files needs --network FILE" in missing.stderr
    unknown = train(tmp_path, "--vector-env", "jax")
    assert unknown.returncode == 2
    assert "--vector-env: 'jax' is not one of rust, gymnasium" in unknown.stderr


def test_fine_tunes_from_a_shipped_policy(tmp_path):
    shipped = TRAINING.parent / "models" / "policy.onnx"
    # At learning rate 0 the fine-tuned actor is the shipped one, weight for weight: the file's
    # weights reached the learner (and the export), not a fresh initialisation. The shipped
    # file is of the current layout (the v2 file below goes through every migration).
    assert {p.key: p.value for p in onnx.load(str(shipped)).metadata_props}[
        "fleetrl.layout"
    ] == "fleetrl-grid-v7"
    done = train(tmp_path, "--iterations", "1", "--init-from", str(shipped), "--lr", "0")
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert f"actor initialised from {shipped}" in done.stdout
    tuned_path = tmp_path / f"{RUN}-from-policy" / "policy.onnx"
    tuned = onnx.load(str(tuned_path))

    def weights(model):
        return {t.name: onnx.numpy_helper.to_array(t) for t in model.graph.initializer}

    source = weights(onnx.load(str(shipped)))
    got = weights(tuned)
    assert sorted(got) == sorted(source)
    for name, value in source.items():
        np.testing.assert_array_equal(got[name], value, err_msg=name)
    props = {p.key: p.value for p in tuned.metadata_props}
    assert props["fleetrl.init_from"].startswith("policy.onnx (layout fleetrl-grid-v7, ")
    # So it acts as the shipped file.
    rng = np.random.default_rng(1)
    obs = rng.uniform(0, 3, size=(32, 78)).astype(np.float32)
    obs[:, 75] = rng.uniform(0, 1, size=32)
    sessions = [
        ort.InferenceSession(str(p), providers=["CPUExecutionProvider"])
        for p in (shipped, tuned_path)
    ]
    np.testing.assert_allclose(
        sessions[1].run(["action"], {"obs": obs})[0],
        sessions[0].run(["action"], {"obs": obs})[0],
        rtol=1e-5,
        atol=1e-6,
    )

    # A layout-v2 file (manhattan.onnx) is migrated: the v5 actor at learning rate 0 gives the
    # v2 file's actions whatever the forecast grid and the cell minutes hold.
    v2 = TRAINING.parent / "models" / "manhattan.onnx"
    assert {p.key: p.value for p in onnx.load(str(v2)).metadata_props}[
        "fleetrl.layout"
    ] == "fleetrl-grid-v2"
    done = train(tmp_path, "--iterations", "1", "--init-from", str(v2), "--lr", "0", "--fresh")
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    migrated = tmp_path / f"{RUN}-from-manhattan" / "policy.onnx"
    rng = np.random.default_rng(0)
    obs2 = rng.uniform(0, 3, size=(32, 51)).astype(np.float32)
    obs2[:, 50] = rng.uniform(0, 1, size=32)
    forecast = rng.uniform(0, 3, size=(32, 25)).astype(np.float32)
    minutes = rng.uniform(0, 2, size=(32, 2)).astype(np.float32)
    obs3 = np.concatenate([obs2[:, :50], forecast, obs2[:, 50:], minutes], axis=1)
    run = {
        p: ort.InferenceSession(str(p), providers=["CPUExecutionProvider"]) for p in (v2, migrated)
    }
    want = run[v2].run(["action"], {"obs": obs2})[0]
    got = run[migrated].run(["action"], {"obs": obs3})[0]
    np.testing.assert_allclose(got[:, :-1], want, rtol=1e-5, atol=1e-6)
    assert not got[:, -1].any()

    # Another actor, or a file that is not a model, is refused before training starts.
    paper = train(tmp_path, "--iterations", "1", "--init-from", str(shipped), "--actor", "paper")
    assert paper.returncode != 0
    assert "its fleetrl.actor is 'percell', this run's is 'paper'" in paper.stderr
    junk = tmp_path / "junk.onnx"
    junk.write_text("not a model")
    bad = train(tmp_path, "--iterations", "1", "--init-from", str(junk), "--fresh")
    assert bad.returncode != 0
    assert "not an ONNX model" in bad.stderr


def test_placement_prior_trains_the_count_alone(tmp_path):
    shipped = TRAINING.parent / "models" / "policy.onnx"
    done = train(tmp_path, "--iterations", "1", "--init-from", str(shipped), "--placement", "prior")
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    model = onnx.load(str(tmp_path / f"{RUN}-placement-prior-from-policy" / "policy.onnx"))
    got = {t.name: onnx.numpy_helper.to_array(t) for t in model.graph.initializer}
    source = {
        t.name: onnx.numpy_helper.to_array(t) for t in onnx.load(str(shipped)).graph.initializer
    }
    # The preference head stays at 0; the count and flow head (and the features under it)
    # learn.
    assert not got["actor.preference.weight"].any() and not got["actor.preference.bias"].any()
    assert got["actor.count.2.weight"].shape == source["actor.count.2.weight"].shape
    assert not np.array_equal(got["actor.count.2.weight"], source["actor.count.2.weight"])
    assert {p.key: p.value for p in model.metadata_props}["fleetrl.placement"] == "prior"
    for extra, message in (
        (("--placement", "prior", "--actor", "paper"), "--placement prior needs --actor percell"),
        (("--placement", "nowhere"), "--placement 'nowhere': learned or prior"),
    ):
        bad = train(tmp_path, "--iterations", "1", *extra)
        assert bad.returncode != 0
        assert message in bad.stderr
