"""Search layout v6's flow share by evolution strategies, the count held as trained.

PPO leaves the flow share unused (training/README.md, "Searching the flow share directly"):
either its gradient is too weak (a small difference of large, noisy returns, on the few days it
might pay) or no training day rewards it. This script tells the two apart. The flow share gets
a gate of its own: a hidden unit of the count head that never fires on the initial actor's
validation days (a dead ReLU; of those, the one the count weighs least, and that weight is set
to 0, so the count is as trained wherever the unit did not fire) becomes
``flow = relu(u . x + c)`` over the head's inputs ``x`` (the pooled features, the grids' means,
the time, the cell minutes and the fleet per cell). ``u`` and ``c`` are searched with
antithetic Gaussian steps and centred ranks (Salimans et al., 2017) on whole days every
candidate shares; each day's wait is divided by the candidates' mean on that day, so a
saturated day's 30 minutes and an ample one's 1 weigh alike. The gate starts shut (``c < 0``:
v5's decoder). Candidates are chosen on the validation days (seeds 100, 101, ... of each
size), never on the transfer table.

    training/flow_es.py --init-from models/policy.onnx --out runs/flow-es

writes ``<out>/policy.onnx`` (the best on the validation days so far) and ``<out>/es.csv``.
"""

from __future__ import annotations

import argparse
import csv
import json
import multiprocessing as mp
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

TRAINING_DIR = Path(__file__).resolve().parent
sys.path.insert(0, str(TRAINING_DIR))

import fleetrl_sim  # noqa: E402

import train  # noqa: E402
from fleetrl_env import TRAIN_SEED_BASE  # noqa: E402

# The count head's last layer: row 0 the count, row 1 the flow share.
COUNT_ROW, FLOW_ROW = 0, 1
# The gate's bias before the search: closed, so the search starts from v5's decoder.
CLOSED = -0.05


@dataclass(frozen=True)
class Size:
    scenario: str
    trips: int
    vehicles: int


def parse_sizes(text: str) -> list[Size]:
    """``worlds`` or ``SCENARIO:TRIPSxVEHICLES``, comma-separated."""
    sizes = []
    for part in filter(None, (p.strip() for p in text.split(","))):
        if part == "worlds":
            sizes.append(Size("worlds", 0, 0))
            continue
        scenario, _, size = part.rpartition(":")
        trips, _, vehicles = size.partition("x")
        if not scenario or not trips.isdigit() or not vehicles.isdigit():
            raise SystemExit(f"--sizes: {part!r} is not worlds or SCENARIO:TRIPSxVEHICLES")
        sizes.append(Size(scenario, int(trips), int(vehicles)))
    if not sizes:
        raise SystemExit("--sizes: no size")
    return sizes


def make_sim(size: Size, interval: int):
    worlds = size.scenario == "worlds"
    return fleetrl_sim.Sim(
        size.scenario,
        trips=None if worlds else size.trips,
        vehicles=None if worlds else size.vehicles,
        skip_quiet=True,
        rebalance_interval_min=interval,
        objective="pickup",
    )


# Each worker process keeps its simulators and the actor between tasks.
_WORKER: dict = {}


def _init_worker(
    weights: dict, grid: tuple[int, int], sizes: list[Size], interval: int, unit: int
) -> None:
    torch.set_num_threads(1)
    actor = train.PerCellNet(*grid, placement="prior")
    actor.load_state_dict({k: torch.as_tensor(np.array(v)) for k, v in weights.items()})
    actor.eval()
    _WORKER.update(
        actor=actor, unit=unit, sims={s: make_sim(s, interval) for s in dict.fromkeys(sizes)}
    )


def gated(weights: dict, unit: int, theta: np.ndarray) -> dict:
    """``weights`` with hidden unit ``unit`` as the flow share's gate ``relu(u . x + c)``,
    ``theta = [u, c]``: the count does not read it, the flow share reads it alone."""
    out = {k: np.array(v, copy=True) for k, v in weights.items()}
    out["count.0.weight"][unit] = theta[:-1]
    out["count.0.bias"][unit] = theta[-1]
    out["count.2.weight"][COUNT_ROW, unit] = 0.0
    out["count.2.weight"][FLOW_ROW] = 0.0
    out["count.2.weight"][FLOW_ROW, unit] = 1.0
    out["count.2.bias"][FLOW_ROW] = 0.0
    return out


def _set_flow(theta: np.ndarray) -> None:
    actor, unit = _WORKER["actor"], _WORKER["unit"]
    with torch.no_grad():
        actor.count[0].weight[unit] = torch.as_tensor(theta[:-1], dtype=torch.float32)
        actor.count[0].bias[unit] = float(theta[-1])
        actor.count[-1].weight[COUNT_ROW, unit] = 0.0
        actor.count[-1].weight[FLOW_ROW] = 0.0
        actor.count[-1].weight[FLOW_ROW, unit] = 1.0
        actor.count[-1].bias[FLOW_ROW] = 0.0


def _run(task: tuple[np.ndarray, Size, int]) -> float:
    """The mean wait until pick-up of one day with the gate ``theta``."""
    theta, size, seed = task
    _set_flow(theta)
    return _play(size, seed)


def _play(size: Size, seed: int) -> float:
    actor, sim = _WORKER["actor"], _WORKER["sims"][size]
    obs = sim.reset(seed)
    done = False
    cells = sim.action_len - fleetrl_sim.LAYOUT_HEADS
    while not done:
        with torch.no_grad():
            action = actor(torch.as_tensor(np.asarray(obs, dtype=np.float32))[None])[0].numpy()
        action[:cells] = 0.0  # placement prior, as trained
        obs, _, done, _ = sim.step(action.tolist())
    return float(json.loads(sim.report_json())["pickup_wait_min"]["mean"])


def centred_ranks(x: np.ndarray) -> np.ndarray:
    ranks = np.empty(len(x))
    ranks[np.argsort(x)] = np.arange(len(x))
    return ranks / (len(x) - 1) - 0.5


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--init-from", required=True, help="the policy whose count is kept")
    p.add_argument("--out", required=True, help="directory for policy.onnx and es.csv")
    p.add_argument(
        "--sizes",
        default="worlds,worlds,worlds,worlds,chicago-loop:15000x1000,chicago-loop:1500x100,"
        "chicago-loop:15000x400",
        help="training sizes (a day draws one; repeat one to weigh it more) and validation sizes"
        " (default: %(default)s)",
    )
    p.add_argument("--generations", type=int, default=30, help="(default: %(default)s)")
    p.add_argument("--pairs", type=int, default=12, help="antithetic pairs a generation")
    p.add_argument("--days", type=int, default=40, help="training days a generation")
    p.add_argument("--sigma", type=float, default=0.5, help="step size of the search")
    p.add_argument("--lr", type=float, default=0.5, help="learning rate on the ranks")
    p.add_argument("--eval-every", type=int, default=2, help="validate every N generations")
    p.add_argument("--eval-days", type=int, default=20, help="validation days a size")
    p.add_argument("--rebalance-interval-min", type=int, default=30)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    sizes = parse_sizes(args.sizes)
    reference = make_sim(sizes[0], args.rebalance_interval_min)
    grid = reference.grid_shape
    weights = train.onnx_actor_weights(Path(args.init_from), "percell", grid)
    unit, scale = probe(weights, grid, sizes, args.rebalance_interval_min)
    theta = np.concatenate([np.zeros(scale.size - 1), [CLOSED]])
    print(f"the gate: hidden unit {unit} of the count head (dead on the initial actor)")
    rng = np.random.default_rng(args.seed)
    validation = [(s, 100 + d) for s in dict.fromkeys(sizes) for d in range(args.eval_days)]
    pool = mp.get_context("spawn").Pool(
        args.workers,
        initializer=_init_worker,
        initargs=(weights, grid, sizes, args.rebalance_interval_min, unit),
    )

    def validate(th: np.ndarray) -> list[float]:
        return pool.map(_run, [(th, s, d) for s, d in validation])

    base = np.asarray(validate(theta))
    print(f"validation: the gate closed, {len(validation)} days, mean {base.mean():.3f}")
    best_score, best_theta = 1.0, theta.copy()
    log = (out / "es.csv").open("w", newline="")
    writer = csv.writer(log)
    writer.writerow(["generation", "elapsed_s", "train_fitness", "val_score", "gate_bias"])
    start = time.time()
    for g in range(1, args.generations + 1):
        eps = rng.standard_normal((args.pairs, theta.size)) * scale
        cands = np.concatenate([theta + args.sigma * eps, theta - args.sigma * eps])
        days = [
            (sizes[int(rng.integers(len(sizes)))], int(rng.integers(TRAIN_SEED_BASE, 2**31)))
            for _ in range(args.days)
        ]
        waits = np.asarray(pool.map(_run, [(c, s, d) for c in cands for s, d in days])).reshape(
            len(cands), len(days)
        )
        fitness = (waits / np.maximum(waits.mean(axis=0, keepdims=True), 1e-9)).mean(axis=1)
        ranks = centred_ranks(fitness)  # lower wait, lower rank
        step = (ranks[: args.pairs] - ranks[args.pairs :]) @ eps
        theta = theta - args.lr * step / args.pairs
        val = ""
        if g % args.eval_every == 0 or g == args.generations:
            v = np.asarray(validate(theta))
            score = float(np.mean(v / np.maximum(base, 1e-9)))
            val = f"{score:.4f}"
            if score < best_score:
                best_score, best_theta = score, theta.copy()
        writer.writerow(
            [g, f"{time.time() - start:.0f}", f"{fitness.min():.4f}", val, f"{theta[-1]:.3f}"]
        )
        log.flush()
        print(
            f"gen {g:3d}  {time.time() - start:5.0f} s  best candidate {fitness.min():.3f}"
            f"  gate bias {theta[-1]:+.3f}"
            + (f"  validation {val} (best {best_score:.4f})" if val else ""),
            flush=True,
        )
    pool.close()
    export(gated(weights, unit, best_theta), grid, sizes, args, best_score, out / "policy.onnx")
    print(f"best validation score {best_score:.4f} (1 = the gate closed): {out / 'policy.onnx'}")


def probe(weights: dict, grid: tuple[int, int], sizes: list[Size], interval: int):
    """The initial actor on validation day 100 of each size: the first hidden unit of the count
    head that never fires (the gate), and the search's step per coordinate of ``[u, c]``,
    ``1 / (rms of the input x sqrt(coordinates))``, so a unit step moves the gate by about 1
    whatever each input's range."""
    _init_worker(weights, grid, sizes, interval, unit=0)
    _WORKER["actor"].load_state_dict({k: torch.as_tensor(np.array(v)) for k, v in weights.items()})
    inputs, hidden = [], []
    count = _WORKER["actor"].count
    hooks = [
        count[0].register_forward_pre_hook(lambda _m, i: inputs.append(i[0].numpy().copy())),
        count[1].register_forward_hook(lambda _m, _i, o: hidden.append(o.numpy().copy())),
    ]
    for size in dict.fromkeys(sizes):
        _play(size, 100)
    for h in hooks:
        h.remove()
    active = (np.concatenate(hidden) > 0).any(axis=0)
    dead = np.flatnonzero(~active)
    if dead.size == 0:
        raise SystemExit("the count head has no unit that never fires: nothing to gate with")
    # Of those, the one the count reads least.
    dead = dead[np.argsort(np.abs(weights["count.2.weight"][COUNT_ROW, dead]), kind="stable")]
    rms = np.sqrt(np.mean(np.concatenate(inputs) ** 2, axis=0))
    per = np.concatenate([1.0 / np.maximum(rms, 1e-3), [1.0]])
    return int(dead[0]), per / np.sqrt(len(per))


def export(weights, grid, sizes, args, score, path: Path) -> None:
    """The actor ``weights`` as a policy file, with train.py's metadata and parity fixture."""
    from fleetrl_env import FleetEnv

    actor = train.PerCellNet(*grid, placement="prior")
    actor.load_state_dict({k: torch.as_tensor(v) for k, v in weights.items()})
    first = sizes[0]
    env = FleetEnv(
        {
            "scenario": first.scenario,
            "trips": first.trips or 1_500,
            "vehicles": first.vehicles or 100,
            "rebalance_interval_min": args.rebalance_interval_min,
            "placement": "prior",
        }
    )
    targs = train.Args(
        scales=args.sizes,
        placement="prior",
        rebalance_interval_min=args.rebalance_interval_min,
        init_from=args.init_from,
        seed=args.seed,
    )
    extra = {
        "flow_es": (
            f"the count and the features of {Path(args.init_from).name}, the flow head by"
            f" training/flow_es.py ({args.generations} generations of {2 * args.pairs} x"
            f" {args.days} days; validation score {score:.4f} of the initial head's)"
        ),
    }
    train.export_onnx(actor, env, targs, path, extra)


if __name__ == "__main__":
    main()
