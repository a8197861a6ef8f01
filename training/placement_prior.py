"""Keeps a trained percell policy's count and gives its placement back to the decoder's prior.

    scripts/py python training/placement_prior.py SRC.onnx DST.onnx

The percell actor has two heads: the count (how many rebalancing requests, against the expected
demand) and a preference per cell (where, against the prior of recent and forecast requests).
On the transfer table the learned preferences are what fails to carry over: with them zeroed
the shipped policy is closer to the best baseline on every held-out row and no worse at home
(the model card, "Transfer"). This writes SRC with the preference head's weights and bias at
zero, so every cell's preference is exactly 0 (the decoder's prior places the requests) and the
count head acts as trained. The metadata says so (``fleetrl.placement = prior``,
``fleetrl.derived_from``), and DST's parity fixture (``DST.parity.json``) is written from SRC's
observations: ONNX Runtime's actions and PyTorch's, from the same weights loaded into the
percell actor.
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

import numpy as np
import onnx
import torch
from onnx import numpy_helper

sys.path.insert(0, str(Path(__file__).resolve().parent))

import parity_fixture  # noqa: E402
from train import PerCellNet  # noqa: E402

PREFERENCE = ("actor.preference.weight", "actor.preference.bias")


def derive(src: Path, dst: Path) -> None:
    model = onnx.load(str(src))
    meta = {p.key: p.value for p in model.metadata_props}
    if meta.get("fleetrl.actor") != "percell":
        raise SystemExit(f"{src}: fleetrl.actor is {meta.get('fleetrl.actor')!r}, not percell")
    found = set()
    for init in model.graph.initializer:
        if init.name in PREFERENCE:
            zero = np.zeros_like(numpy_helper.to_array(init))
            init.CopyFrom(numpy_helper.from_array(zero, init.name))
            found.add(init.name)
    if found != set(PREFERENCE):
        raise SystemExit(f"{src}: no preference head ({sorted(PREFERENCE)})")
    digest = hashlib.sha256(src.read_bytes()).hexdigest()[:12]
    meta["fleetrl.placement"] = "prior"
    meta["fleetrl.derived_from"] = (
        f"{src.name}@{digest}: its count head, its preference head zeroed"
        " (training/placement_prior.py)"
    )
    onnx.helper.set_model_props(model, meta)
    onnx.checker.check_model(model, full_check=True)
    dst.write_bytes(model.SerializeToString())

    # Parity: SRC's fixture observations (the observations of its own layout), through ONNX
    # Runtime and through the percell actor in PyTorch with DST's weights.
    fixture = json.loads(src.with_suffix(".parity.json").read_text())
    obs = np.array([c["obs"] for c in fixture["cases"]], dtype=np.float32)
    nx, ny = (int(n) for n in meta["fleetrl.grid"].split("x"))
    cells = nx * ny
    grids = 2 if meta["fleetrl.layout"] == "fleetrl-grid-v2" else 3
    heads = next(i for i in model.graph.initializer if i.name == "actor.count.2.bias").dims[0]
    actor = PerCellNet(nx, ny, grids=grids, scalars=obs.shape[1] - grids * cells, heads=heads)
    weights = {
        i.name.removeprefix("actor."): torch.as_tensor(numpy_helper.to_array(i).copy())
        for i in model.graph.initializer
        if i.name.startswith("actor.")
    }
    actor.load_state_dict(weights)
    with torch.no_grad():
        want = actor(torch.as_tensor(obs)).numpy()
    assert not want[:, :cells].any(), "every preference is 0"
    got = parity_fixture.write(dst, dst.with_suffix(".parity.json"), obs, want)
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5)
    print(f"wrote {dst} ({len(obs)} parity cases)")


if __name__ == "__main__":
    if len(sys.argv) != 3:
        raise SystemExit(__doc__)
    derive(Path(sys.argv[1]), Path(sys.argv[2]))
