"""Where a training iteration's time goes: a few iterations of each setting, one after the other,
printed as training/README.md's "Speed" table (scripts/speed-table).

Each row is a fresh `train.py` run in a temporary folder (validation off, 2 validation days for
its one check at the end); its first two iterations (Ray's start, torch's first passes) are left
out. Run it on an otherwise idle machine: the rows are only comparable with each other.
"""

from __future__ import annotations

import argparse
import csv
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

TRAINING_DIR = Path(__file__).resolve().parent

# (label, train.py options): the shipped policy's settings first, then one change at a time,
# to the defaults.
SHIPPED_RUN = ["--minibatch-size=128", "--num-epochs=10"]
ROWS = [
    (
        "the shipped policy's run: gymnasium's SyncVectorEnv x 16, minibatch 128, 10 epochs",
        ["--vector-env=gymnasium", "--envs-per-env-runner=16", *SHIPPED_RUN],
    ),
    ("+ the Rust vectorized env (x 16)", ["--envs-per-env-runner=16", *SHIPPED_RUN]),
    ("+ 32 days a runner", SHIPPED_RUN),
    ("+ minibatch 1,000, 4 epochs (16 SGD steps an iteration, not 313): the defaults", []),
]


def summarize(metrics: Path, skip: int = 2) -> dict[str, float]:
    """Medians over the iterations after the first ``skip``: sampling, learning, the whole
    iteration, and env steps per second over those iterations."""
    rows = list(csv.DictReader(metrics.open()))[skip:]
    if len(rows) < 2:
        raise SystemExit(f"{metrics}: needs at least {skip + 2} iterations")
    per_iteration = [
        float(b["train_s"]) - float(a["train_s"]) - float(a["val_s"])
        for a, b in zip(rows, rows[1:], strict=False)
    ]
    span = float(rows[-1]["train_s"]) - float(rows[0]["train_s"])
    return {
        "sample_s": statistics.median(float(r["sample_s"]) for r in rows),
        "learn_s": statistics.median(float(r["learn_s"]) for r in rows),
        "iteration_s": statistics.median(per_iteration),
        "steps_per_s": (int(rows[-1]["env_steps"]) - int(rows[0]["env_steps"])) / span,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--iterations", type=int, default=8, help="per row (default: 8)")
    parser.add_argument(
        "--rows", default="", help="comma-separated row numbers from 1 (default: all)"
    )
    parser.add_argument("extra", nargs="*", help="more train.py options for every row, after --")
    args = parser.parse_args()
    if args.iterations < 4:
        parser.error("--iterations: at least 4 (the first two are left out)")
    picked = [int(x) for x in args.rows.split(",")] if args.rows else range(1, len(ROWS) + 1)
    results = []
    with tempfile.TemporaryDirectory(prefix="fleetrl-speed-") as tmp:
        for k in picked:
            label, options = ROWS[k - 1]
            out = Path(tmp) / f"row{k}"
            command = [
                sys.executable,
                str(TRAINING_DIR / "train.py"),
                f"--iterations={args.iterations}",
                f"--eval-every={args.iterations + 1}",
                "--eval-days=2",
                "--fresh",
                f"--out-dir={out}",
                *options,
                *args.extra,
            ]
            print(f"row {k}: {label} ...", file=sys.stderr, flush=True)
            log = out.with_suffix(".log")
            out.mkdir(parents=True)
            with log.open("w") as f:
                done = subprocess.run(command, stdout=f, stderr=subprocess.STDOUT)
            if done.returncode != 0:
                sys.stderr.write(log.read_text()[-4000:])
                raise SystemExit(f"row {k} failed ({done.returncode}): {' '.join(command)}")
            (metrics,) = out.glob("*/metrics.csv")
            results.append((label, options, summarize(metrics)))
    base = results[0][2]["steps_per_s"]
    print("| settings | sampling | learning | iteration | env steps/s | options |")
    print("|---|---|---|---|---|---|")
    for label, options, r in results:
        print(
            f"| {label} | {r['sample_s']:.2f} s | {r['learn_s']:.2f} s | {r['iteration_s']:.2f} s"
            f" | {r['steps_per_s']:,.0f} ({r['steps_per_s'] / base:.1f}x) |"
            f" {' '.join(f'`{o}`' for o in options) or 'the defaults'} |"
        )


if __name__ == "__main__":
    main()
