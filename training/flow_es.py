"""Search layout v6's flow share by evolution strategies, the count held as trained.

PPO leaves the flow share unused (training/README.md, "Searching the flow share directly"):
either its gradient is too weak (a small difference of large, noisy returns, on the few days it
might pay) or no training day rewards it. This script tells the two apart. The flow share gets
a gate of its own: a hidden unit of the count head that never fires on the initial actor's
validation days (a dead ReLU; of those, the one the count weighs least, and that weight is set
to 0, so the count is as trained wherever the unit does not fire) becomes
``flow = relu(u . x + c)`` over the head's inputs ``x`` (the pooled features, the grids' means,
the time, the cell minutes and the fleet per cell). ``u`` and ``c`` are searched with
antithetic Gaussian steps and centred ranks (Salimans et al., 2017) on whole days every
candidate shares; each day's wait is divided by the candidates' mean on that day, so a
saturated day's 30 minutes and an ample one's 1 weigh alike. The gate starts shut (``c < 0``:
v5's decoder). Candidates are chosen on the validation days (seeds 100, 101, ... of each
size), never on the transfer table.

    scripts/py python training/flow_es.py --init-from models/policy.onnx --out runs/flow-es

writes ``<out>/policy.onnx`` (the best on the validation days) and ``<out>/es.csv``.
``--survey N`` measures instead: N training days of each size with the flow share at 0 and 1.
``--fixed-gate F`` writes the file with the flow share fixed at F, for `fleetrl eval`.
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

import train  # noqa: E402
from fleetrl_env import TRAIN_SEED_BASE, WORLDS, FleetEnv  # noqa: E402

# The count head's last layer: row 0 the count, row 1 the flow share.
COUNT_ROW, FLOW_ROW = 0, 1
# The gate's bias before the search: shut, so the search starts from v5's decoder.
SHUT = -0.05
# Added to every wait before a ratio, so a day where nobody waits scores 1, not 0 or infinity.
WAIT_FLOOR_MIN = 0.01


@dataclass(frozen=True)
class Size:
    scenario: str
    trips: int
    vehicles: int


def parse_sizes(text: str) -> list[Size]:
    """``--scales`` as train.py reads it: ``worlds`` or ``[SCENARIO:]TRIPSxVEHICLES``,
    comma-separated."""
    if not text.strip():
        raise SystemExit("--scales: no size")
    return [Size(*size) for size in train.parse_scales(train.Args(scales=text))]


def make_sims(sizes: list[Size], interval: int) -> dict:
    """A simulator of each size, every day with t-SAR's forecast (as `fleetrl eval` runs), built
    as the training env builds them (one grid shape for all, or a clear error)."""
    unique = list(dict.fromkeys(sizes))
    try:
        env = FleetEnv(
            {
                "scales": [(s.scenario, s.trips, s.vehicles) for s in unique],
                "rebalance_interval_min": interval,
                "objective": "pickup",
            }
        )
    except ValueError as e:
        raise SystemExit(f"--scales: {e}") from None
    return dict(zip(unique, env.sims, strict=True))


def source_weights(path: Path, grid: tuple[int, int]) -> dict:
    """The policy file's actor in the current layout, its preferences at 0: the search plays the
    decoder's prior placement, and the exported file is what was played."""
    weights = train.onnx_actor_weights(path, "percell", grid)
    weights["preference.weight"] = np.zeros_like(weights["preference.weight"])
    weights["preference.bias"] = np.zeros_like(weights["preference.bias"])
    return weights


def gated(weights: dict, unit: int, theta: np.ndarray, head: str = "flow") -> dict:
    """``weights`` with hidden unit ``unit`` as a gate ``relu(u . x + c)``, ``theta = [u,
    c]``. ``head = flow``: the count does not read it, the flow share reads it alone. ``head =
    count``: the count action is the trained one minus the gate (fewer requests where it
    fires), the flow share stays shut."""
    out = {k: np.array(v, copy=True) for k, v in weights.items()}
    out["count.0.weight"][unit] = theta[:-1]
    out["count.0.bias"][unit] = theta[-1]
    out["count.2.weight"][FLOW_ROW] = 0.0
    if head == "count":
        out["count.2.weight"][COUNT_ROW, unit] = -1.0
        out["count.2.bias"][FLOW_ROW] = -1.0
        return out
    out["count.2.weight"][COUNT_ROW, unit] = 0.0
    out["count.2.weight"][FLOW_ROW, unit] = 1.0
    out["count.2.bias"][FLOW_ROW] = 0.0
    return out


def fleet_density(fleet_per_cell: float) -> float:
    """The observation's fleet per cell input (`fleetrl::policy::fleet_density`)."""
    return float(np.log2(1.0 + fleet_per_cell) / 8.0)


def density_gate(size: int, full: float, shut: float) -> np.ndarray:
    """``theta = [u, c]`` of a gate over the head's inputs (the fleet per cell the last) that
    reads that input alone: 1 or more (the decoder clips the flow share at 1) at ``full``
    vehicles a cell or fewer, 0 at ``shut`` or more, a straight line between in the input."""
    lo, hi = fleet_density(full), fleet_density(shut)
    k = 1.0 / (hi - lo)
    theta = np.zeros(size)
    theta[-2] = -k
    theta[-1] = k * hi
    return theta


def load_actor(weights: dict, grid: tuple[int, int]) -> train.PerCellNet:
    actor = train.PerCellNet(*grid, placement="prior")
    actor.load_state_dict({k: torch.as_tensor(np.array(v)) for k, v in weights.items()})
    return actor.eval()


# Each worker process keeps the source's weights, its simulators and an actor between tasks.
_WORKER: dict = {}


def _init_worker(
    weights: dict,
    grid: tuple[int, int],
    sizes: list[Size],
    interval: int,
    unit: int,
    head: str = "flow",
) -> None:
    torch.set_num_threads(1)
    _WORKER.update(
        weights=weights,
        grid=grid,
        unit=unit,
        head=head,
        actor=load_actor(weights, grid),
        sims=make_sims(sizes, interval),
    )


def _run(task: tuple[np.ndarray, Size, int]) -> float:
    """The mean wait until pick-up of one day with the gate ``theta``."""
    theta, size, seed = task
    w = gated(_WORKER["weights"], _WORKER["unit"], theta, _WORKER["head"])
    _WORKER["actor"].load_state_dict({k: torch.as_tensor(v) for k, v in w.items()})
    return _play(size, seed)


def _play(size: Size, seed: int) -> float:
    actor, sim = _WORKER["actor"], _WORKER["sims"][size]
    obs = sim.reset(seed)
    done = False
    while not done:
        with torch.no_grad():
            action = actor(torch.as_tensor(np.asarray(obs, dtype=np.float32))[None])[0].numpy()
        obs, _, done, _ = sim.step(action.tolist())
    return float(json.loads(sim.report_json())["pickup_wait_min"]["mean"])


def centred_ranks(x: np.ndarray) -> np.ndarray:
    """Ranks in ``[-0.5, 0.5]``, lowest first; equal values share their mean rank, so a
    generation whose candidates all tie moves nothing."""
    values, inverse = np.unique(x, return_inverse=True)
    order = np.argsort(x, kind="stable")
    ranks = np.empty(len(x))
    ranks[order] = np.arange(len(x))
    mean_rank = np.bincount(inverse, weights=ranks) / np.bincount(inverse)
    return mean_rank[inverse] / max(len(x) - 1, 1) - 0.5


def es_step(theta: np.ndarray, eps: np.ndarray, fitness: np.ndarray, lr: float) -> np.ndarray:
    """One step of antithetic ES toward lower ``fitness``: the candidates are ``theta + eps[i]``
    (the first half of ``fitness``) and ``theta - eps[i]`` (the second)."""
    pairs = len(eps)
    ranks = centred_ranks(fitness)
    return theta - lr * (ranks[:pairs] - ranks[pairs:]) @ eps / pairs


def ratio(waits: np.ndarray, reference: np.ndarray) -> np.ndarray:
    return (waits + WAIT_FLOOR_MIN) / (reference + WAIT_FLOOR_MIN)


def parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--init-from", required=True, help="the policy whose count is kept")
    p.add_argument("--out", required=True, help="directory for policy.onnx and es.csv")
    p.add_argument(
        "--scales",
        default="worlds,worlds,worlds,worlds,chicago-loop:15000x1000,chicago-loop:1500x100,"
        "chicago-loop:15000x400",
        help="training sizes (a day draws one; repeat one to weigh it more), each also"
        " validated; the first that is not worlds gives the file its service area"
        " (default: %(default)s)",
    )
    p.add_argument(
        "--head",
        choices=("flow", "count"),
        default="flow",
        help="what the gate drives: flow (the flow share) or count (subtracted from the count"
        " action: fewer requests where it fires) (default: %(default)s)",
    )
    p.add_argument(
        "--inputs",
        choices=("all", "summary"),
        default="all",
        help="what the gate reads: all the head's inputs, or the summary alone (the grids'"
        " means, the time, the cell minutes and the fleet per cell; not the pooled features)"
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
    p.add_argument(
        "--survey",
        type=int,
        default=0,
        help="instead of searching: N training days of each size with the gate shut and open"
        " (the flow share 0 and 1; with --head count, the count as trained and cut by 1), the"
        " open gate's wait against the shut one's by fleet size",
    )
    p.add_argument(
        "--fixed-gate",
        type=float,
        default=None,
        help="instead of searching: write the file with the gate fixed at this value (u = 0,"
        " c = the value; 0 to 1: the flow share, or with --head count the cut of the count"
        " action), e.g. for `fleetrl eval`",
    )
    p.add_argument(
        "--density-gate",
        default=None,
        metavar="FULL,SHUT",
        help="instead of searching: write the file with the gate a ramp over the fleet per cell"
        " (vehicles over cells): fully open at FULL or fewer, shut at SHUT or more, straight"
        " between in the input's log scale (fleetrl's fleet_density), e.g. 0.25,0.5",
    )
    args = p.parse_args()
    if args.density_gate is not None:
        if args.fixed_gate is not None or args.head != "flow":
            p.error("--density-gate: the flow share's gate alone (not with --fixed-gate or --head)")
        try:
            full, shut = (float(x) for x in args.density_gate.split(","))
        except ValueError:
            p.error("--density-gate: FULL,SHUT, two fleets per cell")
        if not 0.0 <= full < shut:
            p.error("--density-gate: FULL must be at least 0 and below SHUT")
        args.density_gate = (full, shut)
    for name in ("generations", "pairs", "days", "eval_every", "eval_days", "workers"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')}: at least 1")
    if args.fixed_gate is not None and not 0.0 <= args.fixed_gate <= 1.0:
        p.error("--fixed-gate: a gate from 0 to 1")
    return args


def main() -> None:
    args = parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    sizes = parse_sizes(args.scales)
    grid = next(iter(make_sims(sizes, args.rebalance_interval_min).values())).grid_shape
    weights = source_weights(Path(args.init_from), grid)
    validation = [(s, 100 + d) for s in dict.fromkeys(sizes) for d in range(args.eval_days)]
    unit, scale = probe(weights, grid, validation, args.rebalance_interval_min)
    if args.inputs == "summary":
        # The pooled features (mean and max of each hidden channel) stay out of the gate.
        scale[: 2 * weights["preference.weight"].shape[1]] = 0.0
    print(f"the gate: hidden unit {unit} of the count head (never fires on the validation days)")
    if args.density_gate is not None:
        theta = density_gate(scale.size, *args.density_gate)
        w = gated(weights, unit, theta, args.head)
        export(w, grid, sizes, args, "density", out / "policy.onnx")
        full, shut = args.density_gate
        print(
            f"{args.head} gate open below {full} and shut above {shut} vehicles a cell:"
            f" {out / 'policy.onnx'}"
        )
        return
    if args.fixed_gate is not None:
        theta = np.concatenate([np.zeros(scale.size - 1), [args.fixed_gate or SHUT]])
        w = gated(weights, unit, theta, args.head)
        export(w, grid, sizes, args, "fixed", out / "policy.onnx")
        print(f"{args.head} gate fixed at {args.fixed_gate}: {out / 'policy.onnx'}")
        return
    with mp.get_context("spawn").Pool(
        args.workers,
        initializer=_init_worker,
        initargs=(weights, grid, sizes, args.rebalance_interval_min, unit, args.head),
    ) as pool:
        if args.survey:
            survey(pool, sizes, args.survey, scale.size, args.head)
            return
        best = search(pool, args, sizes, validation, scale, out)
    w = gated(weights, unit, best[1], args.head)
    export(w, grid, sizes, args, f"{best[0]:.4f}", out / "policy.onnx")
    print(f"best validation score {best[0]:.4f} (1 = the gate shut): {out / 'policy.onnx'}")


def search(pool, args, sizes, validation, scale, out: Path) -> tuple[float, np.ndarray]:
    """The ES loop; returns the best validation score (against the shut gate's) and its
    ``[u, c]``."""
    theta = np.concatenate([np.zeros(scale.size - 1), [SHUT]])
    rng = np.random.default_rng(args.seed)

    def validate(th: np.ndarray) -> np.ndarray:
        return np.asarray(pool.map(_run, [(th, s, d) for s, d in validation]))

    base = validate(theta)
    print(f"validation: the gate shut, {len(validation)} days, mean {base.mean():.3f}")
    best_score, best_theta = 1.0, theta.copy()
    start = time.time()
    with (out / "es.csv").open("w", newline="") as log:
        writer = csv.writer(log)
        writer.writerow(["generation", "elapsed_s", "train_fitness", "val_score", "gate_bias"])
        for g in range(1, args.generations + 1):
            eps = args.sigma * rng.standard_normal((args.pairs, theta.size)) * scale
            cands = np.concatenate([theta + eps, theta - eps])
            days = [
                (sizes[int(rng.integers(len(sizes)))], int(rng.integers(TRAIN_SEED_BASE, 2**31)))
                for _ in range(args.days)
            ]
            waits = np.asarray(pool.map(_run, [(c, s, d) for c in cands for s, d in days]))
            waits = waits.reshape(len(cands), len(days))
            fitness = ratio(waits, waits.mean(axis=0, keepdims=True)).mean(axis=1)
            theta = es_step(theta, eps, fitness, args.lr / args.sigma)
            val = ""
            if g % args.eval_every == 0 or g == args.generations:
                score = float(ratio(validate(theta), base).mean())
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
    return best_score, best_theta


# The survey's fleet-size bands (vehicles, from each lower bound to the next).
BANDS = [0, 15, 25, 40, 60, 100, 200]


def survey(pool, sizes: list[Size], days: int, coordinates: int, head: str = "flow") -> None:
    """``days`` training days of each size with the gate shut and at 1 (the flow share at 0 and
    1, or the count as trained and cut by 1); prints the open gate's wait against the shut
    one's by fleet size (model card, "Transfer")."""
    shut = np.concatenate([np.zeros(coordinates - 1), [SHUT]])
    opened = np.concatenate([np.zeros(coordinates - 1), [1.0]])
    tasks = [(s, TRAIN_SEED_BASE + d) for s in dict.fromkeys(sizes) for d in range(days)]
    waits = pool.map(_run, [(th, s, d) for th in (shut, opened) for s, d in tasks])
    none, flow = np.asarray(waits[: len(tasks)]), np.asarray(waits[len(tasks) :])
    fleets = np.asarray(pool.map(_fleet, tasks))
    r = ratio(flow, none)
    label = "flow / none" if head == "flow" else "count cut by 1 / as trained"
    print(f"| vehicles | days | {label} | days helped by > 1 % |\n|---|---|---|---|")
    for lo, hi in zip(BANDS, BANDS[1:] + [None], strict=True):
        band = (fleets >= lo) & (fleets < hi if hi else True)
        if band.any():
            name = f"{lo}-{hi - 1}" if hi else f"{lo} and more"
            print(f"| {name} | {band.sum()} | {r[band].mean():.3f} | {(r[band] < 0.99).sum()} |")
    print(f"all {len(tasks)} days: {r.mean():.3f}, helped on {(r < 0.99).sum()}")


def _fleet(task: tuple[Size, int]) -> int:
    size, seed = task
    sim = _WORKER["sims"][size]
    sim.reset(seed)
    return int(sim.vehicles)


def probe(weights: dict, grid: tuple[int, int], validation: list, interval: int):
    """The source's actor on the validation days: the hidden unit of the count head that never
    fires there and that the count weighs least (the gate), and the search's step per
    coordinate of ``[u, c]``, ``1 / (rms of the input x sqrt(coordinates))``, so a unit step
    moves the gate by about 1 whatever each input's range; an input that is 0 on every
    validation day is not searched."""
    _init_worker(weights, grid, [s for s, _ in validation], interval, unit=0)
    inputs, hidden = [], []
    count = _WORKER["actor"].count
    hooks = [
        count[0].register_forward_pre_hook(lambda _m, i: inputs.append(i[0].numpy().copy())),
        count[1].register_forward_hook(lambda _m, _i, o: hidden.append(o.numpy().copy())),
    ]
    for size, seed in validation:
        _play(size, seed)
    for h in hooks:
        h.remove()
    dead = np.flatnonzero(~(np.concatenate(hidden) > 0).any(axis=0))
    if dead.size == 0:
        raise SystemExit("the count head has no unit that never fires: nothing to gate with")
    unit = dead[np.argmin(np.abs(weights["count.2.weight"][COUNT_ROW, dead]))]
    rms = np.sqrt(np.mean(np.concatenate(inputs) ** 2, axis=0))
    per = np.concatenate([np.where(rms > 1e-3, 1.0 / np.maximum(rms, 1e-3), 0.0), [1.0]])
    return int(unit), per / np.sqrt(len(per))


def export(weights, grid, sizes, args, score: str, path: Path) -> None:
    """The actor ``weights`` as a policy file, with train.py's metadata and parity fixture; its
    service area is the first size's that is not worlds."""
    area = next((s for s in sizes if s.scenario not in WORLDS), None)
    if area is None:
        raise SystemExit("--scales: one size must not be worlds (it gives the file its area)")
    env = FleetEnv(
        {
            "scenario": area.scenario,
            "trips": area.trips,
            "vehicles": area.vehicles,
            "rebalance_interval_min": args.rebalance_interval_min,
            "placement": "prior",
        }
    )
    targs = train.Args(
        scenario=area.scenario,
        scales=args.scales,
        placement="prior",
        rebalance_interval_min=args.rebalance_interval_min,
        init_from=args.init_from,
        no_forecast_share=0.0,
        seed=args.seed,
    )
    how = (
        f"fixed at {args.fixed_gate}"
        if score == "fixed"
        else f"a ramp over the fleet per cell, open at {args.density_gate[0]} and shut at"
        f" {args.density_gate[1]} vehicles a cell"
        if score == "density"
        else f"searched by training/flow_es.py ({args.generations} generations of"
        f" {2 * args.pairs} x {args.days} days; validation score {score} of the shut gate's)"
    )
    what = "the flow share" if args.head == "flow" else "a gate subtracted from the count"
    what += f" (head {args.head}, inputs {args.inputs})"
    extra = {"flow_es": f"the count of {Path(args.init_from).name}, {what} {how}"}
    train.export_onnx(load_actor(weights, grid), env, targs, path, extra)


if __name__ == "__main__":
    main()
