"""training/placement_prior.py: a percell policy's count head kept, its placement the prior's."""

import json
import shutil
import subprocess
import sys

import numpy as np
import onnx
import onnxruntime as ort
import pytest

from placement_prior import derive

TRAINING = __import__("pathlib").Path(__file__).resolve().parent.parent
MODELS = TRAINING.parent / "models"


def actions(path, obs):
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    return session.run(["action"], {"obs": obs})[0]


def test_the_count_stays_and_every_preference_is_zero(tmp_path):
    # manhattan.onnx: a percell policy whose preferences are learned (layout v2, 51 floats).
    src = tmp_path / "manhattan.onnx"
    shutil.copy(MODELS / "manhattan.onnx", src)
    shutil.copy(MODELS / "manhattan.parity.json", src.with_suffix(".parity.json"))
    dst = tmp_path / "derived.onnx"
    derive(src, dst)

    obs = np.random.default_rng(0).uniform(0, 3, size=(64, 51)).astype(np.float32)
    before, after = actions(src, obs), actions(dst, obs)
    assert np.abs(before[:, :25]).max() > 1e-3, "the source places by learned preferences"
    assert not after[:, :25].any(), "every preference is exactly 0"
    np.testing.assert_array_equal(after[:, 25], before[:, 25])

    props = {p.key: p.value for p in onnx.load(str(dst)).metadata_props}
    assert props["fleetrl.placement"] == "prior"
    assert props["fleetrl.derived_from"].startswith("manhattan.onnx@")
    assert props["fleetrl.layout"] == "fleetrl-grid-v2"
    # Its parity fixture: the source's observations, ONNX Runtime's and PyTorch's actions.
    fixture = json.loads(dst.with_suffix(".parity.json").read_text())
    assert fixture["model"] == "derived.onnx"
    case = fixture["cases"][0]
    np.testing.assert_allclose(case["onnxruntime"], case["torch"], atol=1e-5)
    assert not any(case["torch"][:25])


def test_the_shipped_policy_is_derived_so(tmp_path):
    props = {p.key: p.value for p in onnx.load(str(MODELS / "policy.onnx")).metadata_props}
    assert props["fleetrl.placement"] == "prior"
    obs = np.array(
        [c["obs"] for c in json.loads((MODELS / "policy.parity.json").read_text())["cases"]],
        dtype=np.float32,
    )
    assert not actions(MODELS / "policy.onnx", obs)[:, :25].any()


def test_a_file_without_a_preference_head_is_refused(tmp_path):
    out = subprocess.run(
        [sys.executable, str(TRAINING / "placement_prior.py"), str(tmp_path / "nothing.onnx")],
        capture_output=True,
        text=True,
    )
    assert out.returncode != 0
    assert "placement_prior.py SRC.onnx DST.onnx" in out.stderr
    paper = tmp_path / "paper.onnx"
    model = onnx.load(str(MODELS / "policy.onnx"))
    props = {p.key: p.value for p in model.metadata_props}
    props["fleetrl.actor"] = "paper"
    onnx.helper.set_model_props(model, props)
    onnx.save(model, str(paper))
    with pytest.raises(SystemExit, match="not percell"):
        derive(paper, tmp_path / "out.onnx")
