"""Writes the small ONNX files the Rust tests refuse or accept (tests/fixtures/onnx/):

- ``tiny_5x5.onnx``: a valid policy for a 5x5 grid (random weights) with full metadata, in
  layout v3 (V_t, R_t, the forecast, the time).
- ``tiny_5x5_v2.onnx``: the same in layout v2 (no forecast grid): still served.
- ``tiny_5x5_v6.onnx``: the same in layout v6 (v5's two more scalars, the flow share's one more
  action).
- ``layout_mismatch.onnx``: metadata naming layout v3 on a v2-sized input.
- ``grid_4x4.onnx``: valid, but for a 4x4 grid.
- ``no_metadata.onnx``: the 5x5 network without any fleetrl.* property.
- ``wrong_layout.onnx``: metadata naming another observation/action layout.
- ``short_action.onnx``: 5x5 metadata, but an action of 10 entries.
- ``nan_5x5_v6.onnx``: a valid layout-v6 file whose actions are NaN on any observation but all
  zeros (the square root of minus its sum): it loads (its probe is zeros), and a real day's
  decisions fail.

    scripts/py python training/make_onnx_fixtures.py tests/fixtures/onnx
"""

from __future__ import annotations

import sys
from pathlib import Path

import onnx
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

import fleetrl_sim  # noqa: E402

from train import PaperNet, torch_export  # noqa: E402


class NaNActor(torch.nn.Module):
    """`width` actions, all NaN unless the observation is all zeros: sqrt(-sum(obs))."""

    def __init__(self, width: int):
        super().__init__()
        self.width = width

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        root = torch.sqrt(-obs.sum(dim=1, keepdim=True))
        return obs[:, : self.width] * 0.0 + root


def export(net: torch.nn.Module, obs_len: int, path: Path, props: dict[str, str]) -> None:
    torch_export(net, obs_len, path)
    model = onnx.load(str(path))
    if props:
        onnx.helper.set_model_props(model, props)
    onnx.checker.check_model(model, full_check=True)
    onnx.save(model, str(path))


def props(grid: str, **over: str) -> dict[str, str]:
    p = {
        "fleetrl.layout": "fleetrl-grid-v3",
        "fleetrl.grid": grid,
        "fleetrl.bbox_m": "-3724.662,-3891.828,3724.662,3891.828",
        "fleetrl.bbox_latlon": "41.860000,-87.690000,41.930000,-87.600000",
        "fleetrl.obs_clip": str(fleetrl_sim.OBS_CLIP),
        "fleetrl.action_temperature": str(fleetrl_sim.ACTION_TEMPERATURE),
        "fleetrl.scenario": "fixture",
        "fleetrl.trips": "0",
        "fleetrl.vehicles": "0",
        "fleetrl.seed": "0",
        "fleetrl.code_version": "fixture",
        "fleetrl.count_range": str(fleetrl_sim.COUNT_RANGE),
        "fleetrl.objective": "pickup",
        "fleetrl.rebalance_interval_min": "60",
    }
    p.update(over)
    return p


def main() -> None:
    out = Path(sys.argv[1])
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(0)
    g = 3  # layout v3's grids, one scalar (the time)
    five = PaperNet(5, 5, 26, grids=g, scalars=1)
    export(five, g * 25 + 1, out / "tiny_5x5.onnx", props("5x5"))
    v2 = PaperNet(5, 5, 26, grids=2, scalars=1)
    export(v2, 51, out / "tiny_5x5_v2.onnx", props("5x5", **{"fleetrl.layout": "fleetrl-grid-v2"}))
    export(v2, 51, out / "layout_mismatch.onnx", props("5x5"))
    export(PaperNet(4, 4, 17, grids=g, scalars=1), g * 16 + 1, out / "grid_4x4.onnx", props("4x4"))
    export(five, g * 25 + 1, out / "no_metadata.onnx", {})
    export(
        five,
        g * 25 + 1,
        out / "wrong_layout.onnx",
        props("5x5", **{"fleetrl.layout": "fleetrl-grid-v0"}),
    )
    export(
        PaperNet(5, 5, 10, grids=g, scalars=1), g * 25 + 1, out / "short_action.onnx", props("5x5")
    )
    # Last, so the fixtures above keep their weights.
    v6 = PaperNet(5, 5, 27, grids=g, scalars=3)
    v6_props = props("5x5", **{"fleetrl.layout": "fleetrl-grid-v6"})
    export(v6, g * 25 + 3, out / "tiny_5x5_v6.onnx", v6_props)
    export(NaNActor(27), g * 25 + 3, out / "nan_5x5_v6.onnx", v6_props)
    print(f"wrote fixtures to {out}")


if __name__ == "__main__":
    main()
