"""Sets the rebalance interval a policy file is served at (its ``fleetrl.rebalance_interval_min``),
keeping the one it was trained at in ``fleetrl.trained_interval_min``:

    scripts/py python training/set_interval.py models/policy.onnx 30

The action is relative to the interval's own demand, so a policy trained at one interval runs at
another; evaluate it there first (``fleetrl eval --rebalance-interval-min M``, or
``scripts/eval-policy``, which runs 60, 30 and 15). ``fleetrl serve`` uses the file's interval
unless its config sets ``rebalance_interval_s``.
"""

from __future__ import annotations

import sys

import onnx


def main() -> None:
    if (
        len(sys.argv) != 3
        or not sys.argv[2].isdigit()
        or int(sys.argv[2]) == 0
        or 1440 % int(sys.argv[2])
    ):
        raise SystemExit("usage: set_interval.py MODEL.onnx MINUTES (a divisor of 1440)")
    path, minutes = sys.argv[1], sys.argv[2]
    model = onnx.load(path)
    props = {p.key: p.value for p in model.metadata_props}
    if "fleetrl.layout" not in props:
        raise SystemExit(f"{path}: not a policy exported by training/train.py")
    props.setdefault(
        "fleetrl.trained_interval_min", props.get("fleetrl.rebalance_interval_min", "60")
    )
    props["fleetrl.rebalance_interval_min"] = minutes
    onnx.helper.set_model_props(model, props)
    onnx.checker.check_model(model, full_check=True)
    onnx.save(model, path)
    print(
        f"{path}: served every {minutes} min (trained at {props['fleetrl.trained_interval_min']})"
    )


if __name__ == "__main__":
    main()
