"""Writes the Python side of the Rust/Python parity check for an exported policy.

    scripts/py python training/parity_fixture.py models/policy.onnx models/policy.parity.json

The fixture holds observations (real ones, from no-rebalancing days of the model's scenario, and
random ones), the action ONNX Runtime gives for each in Python, and, when the exporter passes the
PyTorch actor, PyTorch's. The Rust test ``tests/sim/policy.rs`` runs the same file through ``ort``
and requires the same actions.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from fleetrl_env import FleetEnv  # noqa: E402


def observations(env: FleetEnv, days: int = 1, random: int = 8, seed: int = 0) -> np.ndarray:
    """Every observation of ``days`` no-rebalancing days (seeds 100, ...) plus ``random`` ones."""
    rows = []
    for d in range(days):
        obs, _ = env.reset(options={"day_seed": 100 + d})
        rows.append(obs)
        done = False
        while not done:
            obs, _, done, _ = env.sim.step_baseline("nr")
            if not done:
                rows.append(np.asarray(obs, dtype=np.float32))
    rng = np.random.default_rng(seed)
    x = rng.uniform(0, 3, size=(random, env.sim.obs_len)).astype(np.float32)
    x[:, -1] = rng.uniform(0, 1, size=random)
    return np.concatenate([np.stack(rows), x]).astype(np.float32)


def write(
    model: Path, out: Path, obs: np.ndarray, torch_actions: np.ndarray | None = None
) -> np.ndarray:
    """Writes the fixture; returns ONNX Runtime's actions."""
    import onnxruntime as ort

    session = ort.InferenceSession(str(model), providers=["CPUExecutionProvider"])
    actions = session.run(["action"], {"obs": obs})[0]
    cases = []
    for i, o in enumerate(obs):
        case = {"obs": o.tolist(), "onnxruntime": actions[i].tolist()}
        if torch_actions is not None:
            case["torch"] = torch_actions[i].tolist()
        cases.append(case)
    out.write_text(json.dumps({"model": model.name, "cases": cases}) + "\n")
    return actions


def main() -> None:
    import onnx

    model, out = Path(sys.argv[1]), Path(sys.argv[2])
    props = {p.key: p.value for p in onnx.load(str(model)).metadata_props}
    env = FleetEnv(
        {
            "scenario": props["fleetrl.scenario"],
            "trips": int(props["fleetrl.trips"]),
            "vehicles": int(props["fleetrl.vehicles"]),
        }
    )
    write(model, out, observations(env))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
