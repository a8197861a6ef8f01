"""training/set_interval.py: the interval a policy is served at, and nothing else, rewritten."""

import shutil
import subprocess
import sys

import onnx

TRAINING = __import__("pathlib").Path(__file__).resolve().parent.parent
MODELS = TRAINING.parent / "models"


def props(path):
    return {p.key: p.value for p in onnx.load(str(path)).metadata_props}


def run(*args):
    return subprocess.run(
        [sys.executable, str(TRAINING / "set_interval.py"), *map(str, args)],
        capture_output=True,
        text=True,
    )


def test_a_divisor_of_the_day_is_written_and_anything_else_refused(tmp_path):
    path = tmp_path / "policy.onnx"
    shutil.copy(MODELS / "policy.onnx", path)
    before = props(path)
    done = run(path, 60)
    assert done.returncode == 0, done.stderr
    after = props(path)
    # The interval it is served at changes; the one it was trained at is kept beside it.
    assert after == {
        **before,
        "fleetrl.rebalance_interval_min": "60",
        "fleetrl.trained_interval_min": before["fleetrl.rebalance_interval_min"],
    }
    # 0 and 7 minutes are no interval the service can keep; the file is left as it was.
    for bad in (0, 7, "x"):
        refused = run(path, bad)
        assert refused.returncode != 0
        assert "a divisor of 1440" in refused.stderr
    assert props(path) == after
