"""training/flow_es.py: the flow share's gate searched on whole days, the count kept."""

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

import flow_es
from flow_es import Size, centred_ranks, es_step, gated, load_actor, parse_sizes, source_weights

TRAINING = Path(__file__).resolve().parent.parent
MODELS = TRAINING.parent / "models"
CELLS = 25


def test_sizes_and_ranks():
    assert parse_sizes("worlds, chicago-loop:1500x100, worlds-tracts") == [
        Size("worlds", 0, 0),
        Size("chicago-loop", 1500, 100),
        Size("worlds-tracts", 0, 0),
    ]
    with pytest.raises(SystemExit, match="1500-100"):
        parse_sizes("chicago-loop:1500-100")
    np.testing.assert_allclose(centred_ranks(np.array([3.0, 1.0, 2.0])), [0.5, -0.5, 0.0])
    # Ties share their mean rank.
    np.testing.assert_allclose(centred_ranks(np.array([1.0, 1.0, 2.0])), [-0.25, -0.25, 0.5])


def test_a_step_goes_toward_the_lower_wait_and_ties_move_nothing():
    theta, eps = np.zeros(2), np.array([[1.0, 0.0], [0.0, 1.0]])
    # Candidates: theta + eps[0], theta + eps[1], theta - eps[0], theta - eps[1]. The first is
    # the best and the second the worst: the step goes along +eps[0] and -eps[1].
    step = es_step(theta, eps, np.array([0.8, 1.2, 1.0, 1.0]), lr=1.0)
    assert step[0] > 0 and step[1] < 0
    np.testing.assert_array_equal(es_step(theta, eps, np.ones(4), lr=1.0), theta)


def gate_outputs(head: str, seed: int):
    """A random gate on unit 22 of the shipped file's count head, wired for ``head``: its
    actions, the same file's with the gate shut, and the gate's value, on 64 random
    observations."""
    weights = source_weights(MODELS / "policy.onnx", (5, 5))
    unit = 22
    rng = np.random.default_rng(seed)
    theta = rng.normal(0, 0.5, size=weights["count.0.weight"].shape[1] + 1)
    actor = load_actor(gated(weights, unit, theta, head), (5, 5))
    shut = load_actor(gated(weights, unit, np.r_[np.zeros(theta.size - 1), -1.0], head), (5, 5))
    inputs = []
    actor.count[0].register_forward_pre_hook(lambda _m, i: inputs.append(i[0].numpy().copy()))
    obs = torch.as_tensor(rng.uniform(0, 2, size=(64, 3 * CELLS + 3)).astype(np.float32))
    with torch.no_grad():
        got, want = actor(obs).numpy(), shut(obs).numpy()
    gate = np.maximum(inputs[0] @ theta[:-1] + theta[-1], 0.0)
    assert (gate > 0).any() and (gate == 0).any(), "a gate that opens on some observations"
    return got, want, gate


def test_the_gate_reads_the_heads_inputs_and_the_count_does_not_read_it():
    got, want, gate = gate_outputs("flow", 0)
    np.testing.assert_allclose(got[:, CELLS + 1], gate, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(got[:, CELLS], want[:, CELLS], atol=1e-6)
    assert not got[:, :CELLS].any(), "the preferences are 0: the prior places"


def test_the_count_gate_lowers_the_count_where_it_fires_and_keeps_the_flow_shut():
    got, want, gate = gate_outputs("count", 1)
    np.testing.assert_allclose(got[:, CELLS], want[:, CELLS] - gate, rtol=1e-4, atol=1e-5)
    assert (got[:, CELLS + 1] <= 0).all(), "the flow share stays shut"


def flow_es_run(*extra):
    done = subprocess.run(
        [
            sys.executable,
            str(TRAINING / "flow_es.py"),
            "--init-from",
            str(MODELS / "policy.onnx"),
            "--scales",
            "chicago-loop:300x20",
            "--eval-days",
            "1",
            "--workers",
            "1",
            *extra,
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    return done.stdout


def actions(path, obs):
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    return session.run(["action"], {"obs": obs})[0]


def test_searches_the_gate_and_exports_what_it_played(tmp_path):
    out = tmp_path / "es"
    stdout = flow_es_run(
        "--out", str(out), "--generations", "2", "--pairs", "1", "--days", "1", "--eval-every", "1"
    )
    assert "gen   2" in stdout
    rows = list(csv.DictReader((out / "es.csv").open()))
    assert [r["generation"] for r in rows] == ["1", "2"]

    policy = out / "policy.onnx"
    props = {p.key: p.value for p in onnx.load(str(policy)).metadata_props}
    source = {p.key: p.value for p in onnx.load(str(MODELS / "policy.onnx")).metadata_props}
    assert props["fleetrl.layout"] == "fleetrl-grid-v7"
    assert props["fleetrl.placement"] == "prior"
    assert props["fleetrl.bbox_latlon"] == source["fleetrl.bbox_latlon"], "the service area"
    assert "searched by training/flow_es.py" in props["fleetrl.flow_es"]
    # The count is the source's but for the gate unit's weight in it (the unit the count weighs
    # least of those that never fire on the validation days); every preference is 0.
    fixture = json.loads(policy.with_suffix(".parity.json").read_text())
    obs = np.array([c["obs"] for c in fixture["cases"]], dtype=np.float32)
    source = MODELS / "policy.onnx"
    width = (
        ort.InferenceSession(str(source)).get_inputs()[0].shape[1]
    )  # an older layout's is shorter
    got, want = actions(policy, obs), actions(source, obs[:, :width])
    assert got.shape[1] == CELLS + 2
    assert not got[:, :CELLS].any()
    np.testing.assert_allclose(got[:, CELLS], want[:, CELLS], atol=1e-2)
    scores = [float(r["val_score"]) for r in rows]
    if min(scores) >= 1.0:  # no candidate beat the shut gate: the file is the shut gate
        assert not np.maximum(got[:, CELLS + 1], 0).any()


def test_a_fixed_gate_and_the_survey(tmp_path):
    out = tmp_path / "fixed"
    flow_es_run("--out", str(out), "--fixed-gate", "1")
    policy = out / "policy.onnx"
    props = {p.key: p.value for p in onnx.load(str(policy)).metadata_props}
    assert "the flow share (head flow, inputs all) fixed at 1.0" in props["fleetrl.flow_es"]
    fixture = json.loads(policy.with_suffix(".parity.json").read_text())
    obs = np.array([c["obs"] for c in fixture["cases"]], dtype=np.float32)
    np.testing.assert_allclose(actions(policy, obs)[:, CELLS + 1], 1.0, atol=1e-6)

    stdout = flow_es_run("--out", str(tmp_path / "survey"), "--survey", "2")
    assert "| vehicles | days | flow / none |" in stdout
    assert "| 15-24 | 2 |" in stdout, stdout  # the 20-vehicle size's two days
    assert "all 2 days" in stdout


def test_a_density_gate_opens_below_its_fleet_per_cell_and_shuts_above(tmp_path):
    out = tmp_path / "density"
    flow_es_run("--out", str(out), "--density-gate", "0.25,1")
    policy = out / "policy.onnx"
    props = {p.key: p.value for p in onnx.load(str(policy)).metadata_props}
    assert "open at 0.25 and shut at 1.0 vehicles a cell" in props["fleetrl.flow_es"]
    fixture = json.loads(policy.with_suffix(".parity.json").read_text())
    obs = np.array([c["obs"] for c in fixture["cases"]], dtype=np.float32)[:4].repeat(4, axis=0)
    # The last input is the fleet per cell (fleetrl's fleet_density): 8, 15, 25 and 100 vehicles
    # over 25 cells.
    per_cell = np.tile([8 / 25, 15 / 25, 1.0, 4.0], 4)
    obs[:, -1] = [flow_es.fleet_density(f) for f in per_cell]
    flow = np.clip(actions(policy, obs)[:, CELLS + 1], 0.0, 1.0)
    lo, hi = flow_es.fleet_density(0.25), flow_es.fleet_density(1.0)
    want = np.clip((hi - obs[:, -1]) / (hi - lo), 0.0, 1.0)
    np.testing.assert_allclose(flow, want, atol=1e-5)
    assert (flow[per_cell >= 1.0] == 0).all() and (flow[per_cell < 1.0] > 0.4).all()


def test_refuses_bad_options(monkeypatch, capsys):
    for bad in (
        ["--pairs", "0"],
        ["--fixed-gate", "2"],
        ["--head", "placement"],
        ["--density-gate", "1,0.5"],
        ["--density-gate", "0.5"],
        ["--density-gate", "0.25,1", "--fixed-gate", "1"],
        ["--density-gate", "0.25,1", "--head", "count"],
    ):
        monkeypatch.setattr(sys, "argv", ["flow_es.py", "--init-from", "x", "--out", "y", *bad])
        with pytest.raises(SystemExit):
            flow_es.parse_args()
        assert bad[0] in capsys.readouterr().err
