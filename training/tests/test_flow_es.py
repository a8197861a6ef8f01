"""training/flow_es.py: the flow share's gate searched on whole days, the count kept."""

import csv
import json
import subprocess
import sys

import numpy as np
import onnx
import onnxruntime as ort
import pytest

from flow_es import Size, centred_ranks, parse_sizes

TRAINING = __import__("pathlib").Path(__file__).resolve().parent.parent
MODELS = TRAINING.parent / "models"


def test_sizes_and_ranks():
    assert parse_sizes("worlds, chicago-loop:1500x100") == [
        Size("worlds", 0, 0),
        Size("chicago-loop", 1500, 100),
    ]
    with pytest.raises(SystemExit, match="1500-100"):
        parse_sizes("chicago-loop:1500-100")
    np.testing.assert_allclose(centred_ranks(np.array([3.0, 1.0, 2.0])), [0.5, -0.5, 0.0])


def test_searches_the_flow_head_alone_and_exports_a_v6_policy(tmp_path):
    out = tmp_path / "es"
    done = subprocess.run(
        [
            sys.executable,
            str(TRAINING / "flow_es.py"),
            "--init-from",
            str(MODELS / "policy.onnx"),
            "--out",
            str(out),
            "--sizes",
            "chicago-loop:300x20",
            "--generations",
            "2",
            "--pairs",
            "1",
            "--days",
            "1",
            "--eval-every",
            "1",
            "--eval-days",
            "1",
            "--workers",
            "1",
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    assert "gen   2" in done.stdout
    rows = list(csv.DictReader((out / "es.csv").open()))
    assert [r["generation"] for r in rows] == ["1", "2"]
    assert all(float(r["val_score"]) > 0 for r in rows)

    policy = out / "policy.onnx"
    props = {p.key: p.value for p in onnx.load(str(policy)).metadata_props}
    assert props["fleetrl.layout"] == "fleetrl-grid-v6"
    assert props["fleetrl.placement"] == "prior"
    assert "flow_es.py" in props["fleetrl.flow_es"]
    # The count is the source's (v3, migrated: the two v5 scalars read nothing) up to the gate
    # unit's weight in it, 0.0006, which is dropped; every preference is 0.
    fixture = json.loads(policy.with_suffix(".parity.json").read_text())
    obs = np.array([c["obs"] for c in fixture["cases"]], dtype=np.float32)
    new = ort.InferenceSession(str(policy), providers=["CPUExecutionProvider"])
    src = ort.InferenceSession(str(MODELS / "policy.onnx"), providers=["CPUExecutionProvider"])
    got = new.run(["action"], {"obs": obs})[0]
    want = src.run(["action"], {"obs": obs[:, :-2]})[0]
    assert not got[:, :25].any()
    np.testing.assert_allclose(got[:, 25], want[:, 25], atol=1e-2)
    assert got.shape[1] == 27
