"""Train the paper's PPO rebalancer on the fleetrl simulator with RLlib, export it to ONNX.

Read top to bottom: arguments; the model (the paper's CNN actor and critic as an RLlib
RLModule); evaluation against the no-rebalancing baseline; ONNX export with the metadata the
Rust side checks; then the run's steps, which ``main()`` at the end calls in order: its name and
directory, seeding and Ray, the environment, the algorithm, resume or start, the training loop
(validation, the best policy, checkpoints, metrics CSV), the export and learning curve. The
design of observation, action and reward: training/README.md.

    scripts/train --export models/policy.onnx  # a run on the defaults below, exported
    scripts/train --iterations 1 --smoke       # seconds; what the tests run

A run lives in ``<out_dir>/<run_name>/`` (run name = scenario, size and seed): ``checkpoint/``
(resumed when present), ``metrics.csv``, ``learning_curve.png``, ``policy.onnx`` (the best
policy on the validation days so far) and ``run.json``.
"""

from __future__ import annotations

import argparse
import ast
import copy
import csv
import dataclasses
import inspect
import itertools
import json
import os
import secrets
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

TRAINING_DIR = Path(__file__).resolve().parent
sys.path.insert(0, str(TRAINING_DIR))

import fleetrl_sim  # noqa: E402

import parity_fixture  # noqa: E402
from fleetrl_env import TRAIN_SEED_BASE, WORLDS, FleetEnv, FleetVecEnv  # noqa: E402


@dataclass
class Args:
    scenario: str = "chicago-loop"
    """Scenario to train on (one of fleetrl_sim.SCENARIOS; files: --network and --trips-file)."""
    network: str = ""
    """With --scenario files: the operator's road network, OSMnx node-link JSON."""
    trips_file: str = ""
    """With --scenario files: the operator's requests, a HIVE-style CSV (a day)."""
    trips: int = 15_000
    """Trips per training day (without --scales)."""
    vehicles: int = 1_000
    """Fleet size (without --scales)."""
    scales: str = "15000x1000,1500x100,15000x400"
    """Train on several sizes and cities, [SCENARIO:]TRIPSxVEHICLES,... (each day draws one;
    validates each; the scenario defaults to --scenario), or `worlds` (a randomized world per
    day: its own city, demand, window and fleet; repeat it to weigh it more), or
    `worlds-tracts` (the same days in boxes of Chicago's tract network); empty: just --trips x
    --vehicles."""
    actor: str = "percell"
    """The actor: percell (convolutional to a preference per cell, a pooled head for the count;
    transfers across maps) or paper (the paper's CNN with a fully connected head)."""
    placement: str = "learned"
    """Where the percell actor's requests go: learned (its preference per cell) or prior (the
    preferences held at 0, so the decoder's prior places them and training learns the count
    alone: the part that transfers, the model card's "Transfer")."""
    objective: str = "pickup"
    """The wait in the reward: pickup (request to pick-up, the rider's) or assignment (paper's)."""
    rebalance_interval_min: int = 60
    """Minutes between rebalancing decisions (written to the model; the service uses it)."""
    cost_lambda: float = 0.0
    """Weight of empty km in the cost (wait + cost_lambda x empty km); 0: the wait alone."""
    seed: int = 0
    """Seed of RLlib, torch, and every env's day sequence."""
    iterations: int = 5_000
    """PPO iterations (each samples train_batch_size env steps)."""
    time_limit_min: float = 80.0
    """Stop after this many minutes of training (0: no limit); the best policy is kept."""
    env_runners: int = 2
    """Parallel env-runner processes (0 samples in the driver)."""
    envs_per_env_runner: int = 32
    """Days each env runner steps together (RLlib's per-step work is shared by more days)."""
    vector_env: str = "rust"
    """How a runner's envs step: rust (fleetrl_env.FleetVecEnv, all of them in one call into
    the simulator) or gymnasium (gymnasium's SyncVectorEnv, one env at a time from Python; the
    same days and rewards, slower)."""
    train_batch_size: int = 4_000
    """Env steps per iteration (the paper's horizon of 4000)."""
    minibatch_size: int = 1_000
    """SGD minibatch (the paper's is 128; with 10 epochs, the shipped policy's run, that is 313 SGD
    steps an iteration where this is 16: about 4x slower an iteration, and at equal wall time
    level or behind; training/README.md, "Speed")."""
    learner_threads: int = 2
    """Torch threads of the learner (in the driver; the env runners keep one each)."""
    num_epochs: int = 4
    """SGD passes over each batch (the paper: 30; the shipped policy's run: 10)."""
    lr: float = 3e-4
    """Adam learning rate."""
    gamma: float = 0.99
    """Discount (the paper's)."""
    gae_lambda: float = 1.0
    """GAE lambda (the paper's; RLlib's lambda_)."""
    clip_param: float = 0.3
    """PPO clip (the paper's)."""
    entropy_coeff: float = 0.0
    """Entropy bonus."""
    reward_norm: str = "none"
    """How the sizes' rewards weigh: none (per vehicle as they are: a saturated size's costs
    dwarf the others') or nr (each size's divided by no rebalancing's day cost per vehicle
    there, on 3 training days, times the sizes' mean: a day without rebalancing returns the
    same at every size)."""
    no_forecast_share: float = 0.2
    """Share of training days without a forecast (the policy then sees R_t in its place, as the
    service does before it has recorded a day); the others carry t-SAR's forecast."""
    log_std_init: float = -1.0
    """Initial log-std of the Gaussian (std 0.37: a local search around the +1-like prior)."""
    eval_every: int = 5
    """Evaluate (and checkpoint) every this many iterations."""
    eval_days: int = 10
    """Validation days (seeds 100, 101, ...; the test seeds 0..99 are never trained on)."""
    out_dir: str = "runs"
    """Where runs are written."""
    export: str = ""
    """Also copy the best policy to this path at the end (e.g. models/policy.onnx)."""
    init_from: str = ""
    """Start the actor from this ONNX policy, e.g. models/policy.onnx (fine-tuning; the critic
    and the log-std start fresh; same actor and grid shape; a file of an older layout, v2
    to v6, gets zero weights for what it did not read, so it starts acting as it did, but for
    what its layout's decoder changed)."""
    fresh: bool = False
    """Start over even when the run has a checkpoint."""
    address: str = ""
    """Ray cluster address (the head's GCS, head:6379, or ray://head:10001); empty: a local Ray."""
    env_runner_resource: str = ""
    """A custom Ray resource each env runner needs (one unit), to place them on the nodes that
    have it (ray start --resources '{"NAME": N}'); empty: anywhere."""
    smoke: bool = False
    """Tiny settings for tests: small batch, one epoch, two validation days."""


# Flags that are not the field's name with dashes.
FLAGS = {"gae_lambda": "--lambda"}


def flag_of(name: str) -> str:
    """The command-line flag of the ``Args`` field ``name``."""
    return FLAGS.get(name, "--" + name.replace("_", "-"))


def parse_args() -> Args:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    docs = field_docs(Args)
    for f in dataclasses.fields(Args):
        name = flag_of(f.name)
        help_text = docs.get(f.name, "").replace("%", "%%")  # argparse %-formats help
        if f.type == "bool":
            parser.add_argument(name, dest=f.name, action="store_true", help=help_text)
        else:
            kind = {"int": int, "float": float, "str": str}[f.type]
            parser.add_argument(
                name,
                dest=f.name,
                type=kind,
                default=f.default,
                help=f"{help_text} (default: {f.default})",
            )
    args = Args(**vars(parser.parse_args()))
    for problem in out_of_range(args):
        parser.error(problem)
    if args.vector_env not in VECTORIZE_MODES:
        parser.error(
            f"--vector-env: {args.vector_env!r} is not one of {', '.join(VECTORIZE_MODES)}"
        )
    if args.smoke:
        args = dataclasses.replace(
            args,
            trips=min(args.trips, 1_500),
            vehicles=min(args.vehicles, 25),
            # The default mix is too big for a smoke run; an explicit --scales is kept.
            scales="" if args.scales == Args.scales else args.scales,
            # On a cluster the runners are the point; locally the driver samples alone.
            env_runners=args.env_runners if args.address else 0,
            envs_per_env_runner=1,
            train_batch_size=48,
            minibatch_size=24,
            num_epochs=1,
            eval_every=1,
            eval_days=2,
        )
    return args


# The numbers a run needs in range, each with the flag that sets it and what it must be.
RANGES = {
    "trips": (1, None),
    "vehicles": (1, None),
    "rebalance_interval_min": (1, None),
    "cost_lambda": (0, None),
    # 0 holds the weights (a run that only exports what it was started from).
    "lr": (0, None),
    "iterations": (1, None),
    "time_limit_min": (0, None),
    "env_runners": (0, None),
    "envs_per_env_runner": (1, None),
    "train_batch_size": (1, None),
    "minibatch_size": (1, None),
    "learner_threads": (1, None),
    "num_epochs": (1, None),
    "gamma": (0, 1),
    "gae_lambda": (0, 1),
    "entropy_coeff": (0, None),
    "no_forecast_share": (0, 1),
    "eval_every": (1, None),
    "eval_days": (1, None),
}
# Numbers that must be above their floor, not at it.
ABOVE = {"clip_param"}


def out_of_range(args: Args) -> list[str]:
    """What is wrong with the numbers of ``args``, one line each (empty: nothing)."""
    problems = []
    for name, (low, high) in RANGES.items():
        value = getattr(args, name)
        if value < low or (high is not None and value > high):
            bound = f"at least {low}" if high is None else f"between {low} and {high}"
            problems.append(f"{flag_of(name)} {value}: must be {bound}")
    for name in sorted(ABOVE):
        if getattr(args, name) <= 0:
            problems.append(f"{flag_of(name)} {getattr(args, name)}: must be above 0")
    if args.minibatch_size > args.train_batch_size:
        problems.append(
            f"--minibatch-size {args.minibatch_size}: must be at most --train-batch-size "
            f"({args.train_batch_size})"
        )
    return problems


def check_placement(args: Args) -> None:
    """``--placement`` is learned or prior, and prior needs the percell actor's two heads."""
    if args.placement not in ("learned", "prior"):
        raise SystemExit(f"--placement {args.placement!r}: learned or prior")
    if args.placement == "prior" and args.actor != "percell":
        raise SystemExit("--placement prior needs --actor percell (a count head apart)")


def check_files(args: Args) -> None:
    """``--scenario files`` needs both files, and they must exist."""
    uses_files = args.scenario == "files" or "files:" in args.scales
    if not uses_files:
        return
    for flag, path in (("--network", args.network), ("--trips-file", args.trips_file)):
        if not path:
            raise SystemExit(f"--scenario files needs {flag} FILE")
        if not Path(path).is_file():
            raise SystemExit(f"{flag} {path!r}: no such file")


def parse_scales(args: Args) -> list[tuple[str, int, int]]:
    """``--scales`` as (scenario, trips, vehicles); without it, just the one of ``--scenario``,
    ``--trips`` and ``--vehicles``."""
    if not args.scales:
        return [(args.scenario, args.trips, args.vehicles)]
    sizes = []
    for part in args.scales.split(","):
        if part.strip() in WORLDS:
            sizes.append((part.strip(), 0, 0))  # each day draws its own trips and fleet
            continue
        scenario, _, size = part.strip().rpartition(":")
        try:
            t, v = (int(x) for x in size.lower().split("x"))
        except ValueError:
            raise SystemExit(
                f"--scales: {part!r} is not [SCENARIO:]TRIPSxVEHICLES (e.g. 15000x250)"
            ) from None
        if t < 1 or v < 1:
            raise SystemExit(f"--scales: {part!r} needs at least one trip and one vehicle")
        if scenario and scenario not in fleetrl_sim.SCENARIOS:
            raise SystemExit(f"--scales: unknown scenario {scenario!r} in {part!r}")
        sizes.append((scenario or args.scenario, t, v))
    return sizes


def field_docs(cls: type) -> dict[str, str]:
    """The docstring under each field of a dataclass (the help of its option), whole, its lines
    joined into one paragraph; read from the class's source."""
    body = ast.parse(inspect.getsource(cls)).body[0].body
    return {
        field.target.id: " ".join(doc.value.value.split())
        for field, doc in itertools.pairwise(body)
        if isinstance(field, ast.AnnAssign)
        and isinstance(field.target, ast.Name)
        and isinstance(doc, ast.Expr)
        and isinstance(doc.value, ast.Constant)
        and isinstance(doc.value.value, str)
    }


# ---------------------------------------------------------------------------------------------
# The model: the paper's actor and critic.
#
# Each of the two grids (free vehicles V_t, requests R_t) goes through its own
# conv(2 filters, 2x2, stride 1, same) -> ReLU -> maxpool 2x2 -> conv(4, 2x2, same) -> ReLU ->
# maxpool 2x2; the two are flattened and concatenated with the time of day; FC 128 -> output.
# Pooling rounds up (ceil_mode) so a 5x5 grid keeps 2x2 cells after two pools instead of 1x1.
# Actor and critic have separate weights. The actor gives the Gaussian's mean; its log-std is a
# learned vector independent of the state. Deterministic action = the mean.
# ---------------------------------------------------------------------------------------------


class GridEncoder(nn.Module):
    def __init__(self, nx: int, ny: int):
        super().__init__()
        self.nx, self.ny = nx, ny
        same = nn.ZeroPad2d((0, 1, 0, 1))  # "same" for a 2x2 kernel at stride 1
        self.net = nn.Sequential(
            same,
            nn.Conv2d(1, 2, 2),
            nn.ReLU(),
            nn.MaxPool2d(2, ceil_mode=True),
            nn.ZeroPad2d((0, 1, 0, 1)),
            nn.Conv2d(2, 4, 2),
            nn.ReLU(),
            nn.MaxPool2d(2, ceil_mode=True),
            nn.Flatten(),
        )
        with torch.no_grad():
            self.out_features = self.net(torch.zeros(1, 1, ny, nx)).shape[1]

    def forward(self, grid):
        return self.net(grid.reshape(-1, 1, self.ny, self.nx))


class PaperNet(nn.Module):
    """One grid encoder per grid of the layout (V_t, R_t and from v3 the forecast) + the
    scalars (the time; in v5 also the cell minutes and the fleet per cell) -> FC 128 -> ``out``
    outputs."""

    def __init__(
        self,
        nx: int,
        ny: int,
        out: int,
        hidden: int = 128,
        grids: int | None = None,
        scalars: int | None = None,
    ):
        super().__init__()
        self.cells = nx * ny
        self.grids = grids or fleetrl_sim.LAYOUT_GRIDS
        self.scalars = scalars or fleetrl_sim.LAYOUT_SCALARS
        self.free_vehicles = GridEncoder(nx, ny)
        self.waiting_requests = GridEncoder(nx, ny)
        if self.grids == 3:
            self.forecast = GridEncoder(nx, ny)
        features = self.grids * self.free_vehicles.out_features + self.scalars
        self.head = nn.Sequential(nn.Linear(features, hidden), nn.ReLU(), nn.Linear(hidden, out))

    def forward(self, obs):
        c = self.cells
        parts = [self.free_vehicles(obs[:, :c]), self.waiting_requests(obs[:, c : 2 * c])]
        if self.grids == 3:
            parts.append(self.forecast(obs[:, 2 * c : 3 * c]))
        g = self.grids * c
        return self.head(torch.cat([*parts, obs[:, g:]], dim=1))


class PerCellNet(nn.Module):
    """The per-cell actor: the same weights decide every cell from its neighbourhood.

    Input channels per cell: free vehicles, recent requests, (from layout v3) the forecast, and
    the scalars broadcast: the time of day and (from layout v5) the minutes to drive a cell and
    the fleet per cell.
    Two 3x3 convolutions (zero padding: outside the grid nobody waits and nothing is free) give
    16 features per cell; a 1x1 convolution turns them into the cell's preference. The heads
    after the preferences (the count; in layout v6 also the flow share) come from the features
    pooled over the grid (mean and max), the grids' totals and the scalars, through FC 32.
    Nothing is tied to where a cell is, so a policy learnt on one map acts by the same rules on
    another; the last layers start at zero, so the untrained actor is the decoder's prior
    (a = 0).
    """

    def __init__(
        self,
        nx: int,
        ny: int,
        hidden: int = 16,
        grids: int | None = None,
        scalars: int | None = None,
        placement: str = "learned",
        heads: int | None = None,
    ):
        super().__init__()
        self.nx, self.ny, self.cells = nx, ny, nx * ny
        self.grids = grids or fleetrl_sim.LAYOUT_GRIDS
        self.scalars = scalars or fleetrl_sim.LAYOUT_SCALARS
        self.features = nn.Sequential(
            nn.Conv2d(self.grids + self.scalars, hidden, 3, padding=1),
            nn.ReLU(),
            nn.Conv2d(hidden, hidden, 3, padding=1),
            nn.ReLU(),
        )
        self.preference = nn.Conv2d(hidden, 1, 1)
        self.count = nn.Sequential(
            nn.Linear(2 * hidden + self.grids + self.scalars, 32),
            nn.ReLU(),
            nn.Linear(32, heads or fleetrl_sim.LAYOUT_HEADS),
        )
        for last in (self.preference, self.count[-1]):
            nn.init.zeros_(last.bias)
            nn.init.normal_(last.weight, std=0.01)
        if placement == "prior":
            self.hold_prior_placement()

    def hold_prior_placement(self) -> None:
        """``placement = prior``: the preference head at zero and out of training, so every
        preference is exactly 0 and the weights export as such."""
        for p in self.preference.parameters():
            with torch.no_grad():
                p.zero_()
            p.requires_grad_(False)

    def forward(self, obs):
        c, b, g, k = self.cells, obs.shape[0], self.grids, self.scalars
        grids = obs[:, : g * c].reshape(b, g, self.ny, self.nx)
        t = obs[:, g * c :].reshape(b, k, 1, 1).expand(b, k, self.ny, self.nx)
        f = self.features(torch.cat([grids, t], dim=1))
        pref = self.preference(f).reshape(b, c)
        pooled = torch.cat(
            [
                f.mean(dim=(2, 3)),
                f.amax(dim=(2, 3)),
                grids.mean(dim=(2, 3)),
                obs[:, g * c :],
            ],
            dim=1,
        )
        return torch.cat([pref, self.count(pooled)], dim=1)


def make_rl_module_class():
    """The RLlib RLModule, built lazily so importing this file does not import Ray."""
    from ray.rllib.core.columns import Columns
    from ray.rllib.core.rl_module.apis import ValueFunctionAPI
    from ray.rllib.core.rl_module.torch import TorchRLModule

    class PaperCNN(TorchRLModule, ValueFunctionAPI):
        def setup(self):
            nx, ny = self.model_config["grid"]
            act = self.action_space.shape[0]
            kind = self.model_config.get("actor", "paper")
            placement = self.model_config.get("placement", "learned")
            self.actor = (
                PerCellNet(nx, ny, placement=placement)
                if kind == "percell"
                else PaperNet(nx, ny, act)
            )
            self.critic = PaperNet(nx, ny, 1)
            self.log_std = nn.Parameter(torch.full((act,), self.model_config.get("log_std", -0.5)))
            if kind != "percell":  # PerCellNet starts its last layers at zero itself
                nn.init.zeros_(self.actor.head[-1].bias)
                nn.init.normal_(self.actor.head[-1].weight, std=0.01)

        def actor_mean(self, obs):
            return self.actor(obs)

        def _forward(self, batch, **kwargs):
            mean = self.actor(batch[Columns.OBS])
            log_std = self.log_std.expand_as(mean)
            return {Columns.ACTION_DIST_INPUTS: torch.cat([mean, log_std], dim=-1)}

        def compute_values(self, batch, embeddings=None):
            return self.critic(batch[Columns.OBS]).squeeze(-1)

    return PaperCNN


# ---------------------------------------------------------------------------------------------
# Evaluation: the deterministic policy on the validation days, against no rebalancing.
# ---------------------------------------------------------------------------------------------


def run_day(env: FleetEnv, day_seed: int, act) -> float:
    """Mean wait (minutes) of the env's objective over one day, with ``act(obs) -> action`` or a
    baseline name."""
    obs, _ = env.reset(options={"day_seed": day_seed})
    done = False
    while not done:
        if isinstance(act, str):
            _, _, done, _ = env.sim.step_baseline(act)
        else:
            obs, _, done, _, _ = env.step(act(obs))
    report = json.loads(env.sim.report_json())
    if env.config["objective"] == "pickup":
        return report["pickup_wait_min"]["mean"]
    return report["mean_wait_min"]


def nr_day_return(env: FleetEnv, day_seed: int) -> float:
    """The env's return over one day without rebalancing."""
    env.reset(options={"day_seed": day_seed})
    total, done = 0.0, False
    while not done:
        _, reward, done, _ = env.sim.step_baseline("nr")
        total += reward
    return total


def reward_scales(probes: list[FleetEnv], norm: str) -> list[float] | None:
    """``--reward-norm``'s factor per size (None: none), from NR on training days 1000..1002."""
    if norm == "none" or len(probes) < 2:
        return None
    if norm != "nr":
        raise SystemExit(f"--reward-norm: {norm!r} is not none or nr")
    costs = [
        -float(np.mean([nr_day_return(p, TRAIN_SEED_BASE + d) for d in range(3)])) for p in probes
    ]
    if min(costs) <= 0:
        return None  # nobody waits without rebalancing: nothing to weigh
    return [float(np.mean(costs)) / c for c in costs]


def evaluate(env: FleetEnv, actor: nn.Module, days: int) -> float:
    def act(obs):
        with torch.no_grad():
            return actor(torch.as_tensor(obs)[None])[0].numpy()

    return float(np.mean([run_day(env, 100 + d, act) for d in range(days)]))


# ---------------------------------------------------------------------------------------------
# ONNX export with the metadata the service and `fleetrl eval` check.
# ---------------------------------------------------------------------------------------------


class ExportedActor(nn.Module):
    def __init__(self, actor: nn.Module):
        super().__init__()
        self.actor = actor

    def forward(self, obs):
        return self.actor(obs)


def torch_export(net: nn.Module, obs_len: int, path: Path) -> None:
    """One ONNX file, input ``obs`` [batch, obs_len], output ``action``, weights inside."""
    torch.onnx.export(
        net.eval(),
        (torch.zeros(1, obs_len),),
        str(path),
        input_names=["obs"],
        output_names=["action"],
        dynamic_axes={"obs": {0: "batch"}, "action": {0: "batch"}},
        dynamo=False,
    )


def init_from_label(path: str) -> str:
    """What a fine-tuned model started from: the file's name and the run it came from."""
    if not path:
        return ""
    import onnx

    meta = {p.key: p.value for p in onnx.load(path).metadata_props}
    origin = ", ".join(
        f"{k} {meta[f'fleetrl.{k}']}"
        for k in ("layout", "scales", "iteration", "code_version")
        if meta.get(f"fleetrl.{k}")
    )
    return f"{Path(path).name} ({origin})" if origin else Path(path).name


def code_version() -> tuple[str, bool]:
    """The commit of the training code (short hash), and whether the work tree differs from it."""
    git = ["git", "-C", str(TRAINING_DIR)]
    try:
        commit = subprocess.run(
            [*git, "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True
        ).stdout.strip()
        status = subprocess.run(
            [*git, "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout
        return commit, bool(status.strip())
    except (OSError, subprocess.CalledProcessError):
        return "unknown", False


def export_onnx(actor: nn.Module, env: FleetEnv, args: Args, path: Path, extra: dict) -> None:
    import onnx

    actor = copy.deepcopy(actor).cpu().eval()
    sim = env.sim
    obs_len = sim.obs_len
    tmp = path.with_suffix(".tmp.onnx")
    torch_export(ExportedActor(actor), obs_len, tmp)
    model = onnx.load(str(tmp))
    nx, ny = sim.grid_shape
    meta = {
        "fleetrl.layout": fleetrl_sim.LAYOUT_VERSION,
        "fleetrl.grid": f"{nx}x{ny}",
        "fleetrl.bbox_m": ",".join(f"{x:.3f}" for x in sim.bbox),
        "fleetrl.bbox_latlon": ",".join(f"{x:.6f}" for x in sim.bbox_latlon)
        if sim.bbox_latlon
        else "",
        "fleetrl.obs": (
            "V*cells/fleet, R*cells/fleet, F*cells/fleet (forecast of the next interval's"
            f" requests, R when none) clipped to [0,{fleetrl_sim.OBS_CLIP}]; minute/1440;"
            " the minutes to drive a cell / 10; log2(1 + fleet/cells) / 8"
        ),
        "fleetrl.obs_clip": str(fleetrl_sim.OBS_CLIP),
        "fleetrl.action": (
            "a in [-1,1]^(cells+2); share_c ~ prior_c(R_t, F_t) * exp(T*a_c), R_t's share of"
            " the prior (1 - forecast_weight) * n / (n + prior_evidence) for n recent requests;"
            " count = min(free, round(sum F_t * count_factor(a_count))), count_factor"
            " COUNT_RANGE^a from a = -1/2, a line to 0 at a = -1;"
            " requests = (1 - phi) * that + phi * min-cost flow of free_c to the same shares"
            " uncapped, phi = max(0, a_flow)"
        ),
        "fleetrl.forecast_weight": str(fleetrl_sim.FORECAST_WEIGHT),
        "fleetrl.prior_evidence": str(fleetrl_sim.PRIOR_EVIDENCE),
        "fleetrl.no_forecast_share": str(args.no_forecast_share),
        "fleetrl.reward_norm": args.reward_norm,
        "fleetrl.action_temperature": str(fleetrl_sim.ACTION_TEMPERATURE),
        "fleetrl.count_range": str(fleetrl_sim.COUNT_RANGE),
        "fleetrl.objective": args.objective,
        "fleetrl.actor": args.actor,
        "fleetrl.placement": args.placement,
        "fleetrl.rebalance_interval_min": str(args.rebalance_interval_min),
        "fleetrl.scenario": sim.scenario,
        "fleetrl.trips": str(sim.trips),
        "fleetrl.vehicles": str(sim.vehicles),
        "fleetrl.scales": args.scales,
        "fleetrl.cost_lambda": str(args.cost_lambda),
        "fleetrl.seed": str(args.seed),
        "fleetrl.init_from": init_from_label(args.init_from),
        "fleetrl.code_version": code_version()[0],
        "fleetrl.code_uncommitted": str(code_version()[1]).lower(),
        **{f"fleetrl.{k}": str(v) for k, v in extra.items()},
    }
    onnx.helper.set_model_props(model, meta)
    onnx.checker.check_model(model, full_check=True)
    onnx.save(model, str(path))
    tmp.unlink()
    # Parity: ONNX Runtime and PyTorch give the same action on a real day's observations and 64
    # random ones; the same cases are the fixture the Rust side checks (tests/sim/policy.rs).
    obs = parity_fixture.observations(env, random=64, seed=args.seed)
    with torch.no_grad():
        want = actor(torch.as_tensor(obs)).numpy()
    got = parity_fixture.write(path, path.with_suffix(".parity.json"), obs, want)
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5)


def onnx_actor_weights(path: Path, actor: str, grid: tuple[int, int]) -> dict[str, np.ndarray]:
    """The actor's weights in an exported policy (``--init-from``), by parameter name.

    The export keeps torch's parameter names as the ONNX initializers' names (``actor.`` +
    the parameter), so a policy file is also a checkpoint of its actor. Refuses a file of
    another layout, actor or grid shape with a message that names the difference.
    """
    import onnx
    from onnx import numpy_helper

    if not path.is_file():
        raise SystemExit(f"--init-from {str(path)!r}: no such file")
    try:
        model = onnx.load(str(path))
    except Exception as e:  # onnx raises DecodeError and others for a file that is not a model
        raise SystemExit(f"--init-from {str(path)!r}: not an ONNX model ({e})") from None
    meta = {p.key: p.value for p in model.metadata_props}
    # A file of an older layout is migrated step by step to this run's, acting as it did.
    layout = meta.get("fleetrl.layout")
    order = LAYOUTS[: LAYOUTS.index(fleetrl_sim.LAYOUT_VERSION) + 1]
    migratable = order if actor == "percell" else order[1:]  # v2 -> v3: percell only
    want = {
        "fleetrl.actor": actor,
        "fleetrl.grid": f"{grid[0]}x{grid[1]}",
    }
    for key, value in want.items():
        if meta.get(key) != value:
            raise SystemExit(
                f"--init-from {str(path)!r}: its {key} is {meta.get(key)!r}, this run's is"
                f" {value!r} (--actor and the scenario's grid must match to fine-tune)"
            )
    if layout not in migratable:
        raise SystemExit(
            f"--init-from {str(path)!r}: its fleetrl.layout is {layout!r}, this run's is"
            f" {fleetrl_sim.LAYOUT_VERSION!r}; a file of {', '.join(migratable)} is migrated"
        )
    weights = {
        init.name.removeprefix("actor."): numpy_helper.to_array(init)
        for init in model.graph.initializer
        if init.name.startswith("actor.")
    }
    for newer in order[order.index(layout) + 1 :]:
        weights = MIGRATIONS[newer](weights, actor)
    return weights


V2_LAYOUT = "fleetrl-grid-v2"
V3_LAYOUT = "fleetrl-grid-v3"
V4_LAYOUT = "fleetrl-grid-v4"
V5_LAYOUT = "fleetrl-grid-v5"
V6_LAYOUT = "fleetrl-grid-v6"
V7_LAYOUT = "fleetrl-grid-v7"
LAYOUTS = [V2_LAYOUT, V3_LAYOUT, V4_LAYOUT, V5_LAYOUT, V6_LAYOUT, V7_LAYOUT]


V5_NEW_SCALARS = 2  # the cell minutes and the fleet per cell, after the time


def migrate_to_v5(weights: dict[str, np.ndarray], actor: str) -> dict[str, np.ndarray]:
    """A v4 actor's weights for layout v5, acting exactly as before: v5 appends the cell
    minutes and the fleet per cell after the time, so the first convolution (percell) gets two
    last input channels, and the count head (percell) or the head (paper) two last input
    columns, all with zero weights."""
    out = dict(weights)

    def widened(w):
        return np.concatenate([w, np.zeros_like(w[:, :V5_NEW_SCALARS])], axis=1)

    if actor == "percell":
        out["features.0.weight"] = widened(weights["features.0.weight"])  # [h, grids+1, k, k]
        out["count.0.weight"] = widened(weights["count.0.weight"])  # [32, 2h + grids + 1]
    else:
        out["head.0.weight"] = widened(weights["head.0.weight"])  # [h, grids x features + 1]
    return out


def migrate_to_v6(weights: dict[str, np.ndarray], actor: str) -> dict[str, np.ndarray]:
    """A v5 actor's weights for layout v6, acting exactly as before: v6 appends the flow share after
    the count, so the last layer (the count head's, percell; the head's, paper) gets a last
    output with zero weights and bias: a flow share of 0, v5's decoder."""
    out = dict(weights)
    last = "count.2" if actor == "percell" else "head.2"
    w, b = weights[f"{last}.weight"], weights[f"{last}.bias"]  # [outputs, inputs], [outputs]
    out[f"{last}.weight"] = np.concatenate([w, np.zeros_like(w[:1])], axis=0)
    out[f"{last}.bias"] = np.concatenate([b, np.zeros_like(b[:1])])
    return out


# Each layout from the one before: v3 adds the forecast grid (a percell v2 actor gets zero
# weights for it), v4 reads v3's vectors (its count reaches zero below a = -1/2, where v3's
# stopped at a quarter: the weights serve as they are), v5 adds the cell minutes and the fleet
# per cell, v6 the flow share, v7 reads v6's vectors (its prior weighs recent demand by how
# many requests it rests on: the weights serve as they are).
MIGRATIONS = {
    V3_LAYOUT: lambda w, actor: migrate_percell_v2(w),
    V4_LAYOUT: lambda w, actor: dict(w),
    V5_LAYOUT: migrate_to_v5,
    V6_LAYOUT: migrate_to_v6,
    V7_LAYOUT: lambda w, actor: dict(w),
}


def migrate_percell_v2(weights: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """A v2 percell actor's weights for layout v3, acting exactly as before.

    v3 adds the forecast grid after R_t: the first convolution gets an input channel (between
    R_t and the time) with zero weights, and the count head a zero column for the forecast's
    mean (between R_t's mean and the time). The v3 decoder's prior and count differ from v2's
    where a forecast exists, so only the network is the same; training adapts it.
    """
    out = dict(weights)
    conv = weights["features.0.weight"]  # [hidden, 3, k, k]: V, R, time
    out["features.0.weight"] = np.concatenate(
        [conv[:, :2], np.zeros_like(conv[:, :1]), conv[:, 2:]], axis=1
    )
    fc = weights["count.0.weight"]  # [32, 2*hidden + 3]: pooled, mean V, mean R, time
    out["count.0.weight"] = np.concatenate(
        [fc[:, :-1], np.zeros_like(fc[:, :1]), fc[:, -1:]], axis=1
    )
    return out


def load_actor(algo, weights: dict[str, np.ndarray]) -> None:
    """Put ``weights`` into the learner's actor and push them to every env runner."""
    from ray.rllib.core import DEFAULT_MODULE_ID

    state = algo.learner_group.get_weights()
    module = state[DEFAULT_MODULE_ID]
    have = {k.removeprefix("actor.") for k in module if k.startswith("actor.")}
    if have != set(weights):
        raise SystemExit(
            f"--init-from: the file's actor has parameters {sorted(weights)},"
            f" this run's {sorted(have)}"
        )
    for name, value in weights.items():
        old = module[f"actor.{name}"]
        if tuple(np.shape(old)) != value.shape:
            raise SystemExit(
                f"--init-from: parameter {name} is {value.shape} in the file,"
                f" {tuple(np.shape(old))} in this run"
            )
        module[f"actor.{name}"] = torch.as_tensor(value) if torch.is_tensor(old) else value
    algo.learner_group.set_weights(state)
    algo.env_runner_group.sync_weights(
        from_worker_or_learner_group=algo.learner_group, inference_only=True, timeout_seconds=60
    )


# ---------------------------------------------------------------------------------------------
# The run: its name and directory, Ray, the env config, the algorithm, resume or start, the
# training loop (validation, the best policy, the checkpoint), the export. main() at the end
# calls these steps in order.
# ---------------------------------------------------------------------------------------------


@dataclass
class RunState:
    """What a run carries across iterations and restarts; ``run.json`` (written with each
    checkpoint, read back on resume) holds these fields in this order."""

    iteration: int = 0
    """PPO iterations done."""
    best_wait: float | None = None
    """The best policy's mean validation wait (minutes) at the first size."""
    nr_wait: float | None = None
    """No rebalancing's mean validation wait (minutes) at the first size."""
    train_s: float = 0.0
    """Seconds of training so far (over restarts; --time-limit-min counts these)."""
    nr_waits: list[float] | None = None
    """No rebalancing's mean validation wait (minutes) at each size of --scales, once each."""
    best_score: float | None = None
    """The best policy's score: its mean wait relative to NR's, averaged over the sizes."""
    best_waits: list[float] | None = None
    """The best policy's mean validation wait (minutes) at each size."""
    best_iteration: int | None = None
    """The iteration of the best policy (the one in policy.onnx)."""


# The columns of metrics.csv, in order (one row per iteration; val_wait_min empty where the
# iteration was not validated).
METRICS_FIELDS = [
    "iteration",
    "env_steps",
    "train_s",
    "episode_return_mean",
    "val_wait_min",
    "val_nr_wait_min",
    "sample_s",
    "learn_s",
    "val_s",
]


def run_name_of(args: Args, sizes: list[tuple[str, int, int]]) -> str:
    """Scenario, sizes and seed, then the settings that differ from the defaults'."""
    parts = [f"{t}x{v}" if sc == args.scenario else f"{sc}-{t}x{v}" for sc, t, v in sizes]
    name = f"{args.scenario}-{'+'.join(parts)}-seed{args.seed}"
    if args.rebalance_interval_min != 60:
        name += f"-every{args.rebalance_interval_min}"
    if args.reward_norm != "none":
        name += f"-norm-{args.reward_norm}"
    if args.placement != "learned":
        name += f"-placement-{args.placement}"
    if args.init_from:
        name += f"-from-{Path(args.init_from).stem}"
    return name


def fleetrl_cache() -> Path:
    """``~/.cache/fleetrl``: the one place in the home folder a run writes to."""
    return Path.home() / ".cache" / "fleetrl"


def use_cached_ray_token() -> None:
    """A local Ray runs with token authentication and makes its token on first start, by default
    in ``~/.ray``. Unless the caller names one (``RAY_AUTH_TOKEN_PATH``, ``RAY_AUTH_TOKEN``), the
    token lives in fleetrl's own cache instead, ``~/.cache/fleetrl/ray/auth_token``, made once."""
    if "RAY_AUTH_TOKEN_PATH" in os.environ or "RAY_AUTH_TOKEN" in os.environ:
        return
    token = fleetrl_cache() / "ray" / "auth_token"
    if not token.exists():
        token.parent.mkdir(parents=True, exist_ok=True)
        token.write_text(secrets.token_hex(32))
        token.chmod(0o600)
    os.environ["RAY_AUTH_TOKEN_PATH"] = str(token)


def keep_ray_results_in_cache() -> None:
    """RLlib's algorithm makes an (empty) log folder per run under ``~/ray_results`` (Ray's
    ``DEFAULT_STORAGE_PATH``, read when the algorithm is built); the run's own files are in
    ``--out-dir``. The folders go to fleetrl's cache instead, so a run leaves nothing in the
    home folder but ``~/.cache/fleetrl``."""
    from ray.tune.trainable import trainable

    if hasattr(trainable, "DEFAULT_STORAGE_PATH"):
        trainable.DEFAULT_STORAGE_PATH = str(fleetrl_cache() / "ray_results")


def start_ray(args: Args) -> None:
    """A local Ray, or the cluster at ``--address``; every worker finds ``training/``."""
    import ray

    keep_ray_results_in_cache()

    # Workers import fleetrl_env from training/ (and fleetrl_sim from the venv).
    pythonpath = os.pathsep.join(filter(None, [str(TRAINING_DIR), os.environ.get("PYTHONPATH")]))
    # One torch thread per process: runners and learner share two cores; more threads only fight.
    runtime_env = {"env_vars": {"PYTHONPATH": pythonpath, "OMP_NUM_THREADS": "1"}}
    if args.address:
        ray.init(address=args.address, runtime_env=runtime_env)
    else:
        use_cached_ray_token()
        ray.init(
            num_cpus=max(2, args.env_runners + 1),
            include_dashboard=False,
            log_to_driver=False,
            runtime_env=runtime_env,
        )


def build_env_config(
    args: Args, sizes: list[tuple[str, int, int]]
) -> tuple[dict, dict[tuple[str, int, int], FleetEnv]]:
    """The training envs' config, and one validation env per size (a size repeated in
    ``--scales`` to weigh it more is validated once), with the forecast on every day as in
    `fleetrl eval`; the first is also the export's reference. With ``--reward-norm nr`` the
    config carries each size's factor."""
    env_config = {
        "scenario": args.scenario,
        "trips": args.trips,
        "vehicles": args.vehicles,
        "cost_lambda": args.cost_lambda,
        "objective": args.objective,
        "rebalance_interval_min": args.rebalance_interval_min,
        "network": str(Path(args.network).resolve()) if args.network else None,
        "trips_file": str(Path(args.trips_file).resolve()) if args.trips_file else None,
        "no_forecast_share": args.no_forecast_share,
        "placement": args.placement,
    }
    probes = {
        (sc, t, v): FleetEnv(
            {**env_config, "scenario": sc, "trips": t, "vehicles": v, "no_forecast_share": 0.0}
        )
        for sc, t, v in dict.fromkeys(sizes)
    }
    # What importing an operator's files reported (rows rejected by reason), once.
    for (sc, _, _), probe in probes.items():
        if sc == "files":
            for note in probe.sim.notes:
                print(note, flush=True)
            break
    if len(sizes) > 1:
        env_config["scales"] = sizes
    scales = reward_scales(list(probes.values()), args.reward_norm)
    if scales is not None:
        scales = [scales[list(probes).index(size)] for size in sizes]
        env_config["reward_scales"] = scales
        print(f"reward scales ({args.reward_norm}): {[round(x, 4) for x in scales]}", flush=True)
    return env_config, probes


# --vector-env: gymnasium's vectorization mode for each choice.
VECTORIZE_MODES = {"rust": "vector_entry_point", "gymnasium": "sync"}


def make_env(config: dict) -> FleetEnv | FleetVecEnv:
    """RLlib's env factory: the vectorized env when RLlib asks for ``num_envs`` of them
    (``--vector-env rust``), else one day."""
    return FleetVecEnv(config) if "num_envs" in config else FleetEnv(config)


def build_algo(args: Args, env_config: dict, grid: tuple[int, int]):
    """RLlib's PPO with the paper's hyperparameters (see Args) and our RLModule."""
    import ray
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.rllib.core.rl_module.rl_module import RLModuleSpec
    from ray.tune.registry import register_env

    register_env("fleetrl", make_env)
    config = (
        PPOConfig()
        # The decoder clips every action entry to [-1, 1] itself (src/policy), the action
        # space's bounds: RLlib's unsquash-and-clip of each env's action would be the identity.
        .environment("fleetrl", env_config=env_config, normalize_actions=False, clip_actions=False)
        .env_runners(
            num_env_runners=args.env_runners,
            num_envs_per_env_runner=args.envs_per_env_runner,
            gym_env_vectorize_mode=VECTORIZE_MODES[args.vector_env],
            rollout_fragment_length="auto",
            custom_resources_per_env_runner=(
                {args.env_runner_resource: 1} if args.env_runner_resource else {}
            ),
        )
        .training(
            lr=args.lr,
            gamma=args.gamma,
            lambda_=args.gae_lambda,
            clip_param=args.clip_param,
            vf_clip_param=1e6,  # returns are tens of units: do not clip the value loss
            entropy_coeff=args.entropy_coeff,
            train_batch_size_per_learner=args.train_batch_size,
            minibatch_size=args.minibatch_size,
            num_epochs=args.num_epochs,
        )
        .rl_module(
            rl_module_spec=RLModuleSpec(
                module_class=make_rl_module_class(),
                model_config={
                    "grid": list(grid),
                    "log_std": args.log_std_init,
                    "actor": args.actor,
                    "placement": args.placement,
                },
            )
        )
        .debugging(seed=args.seed)
    )
    algo = config.build_algo()
    if args.env_runners > 0:
        nodes = algo.env_runner_group.foreach_env_runner(
            lambda _: ray.get_runtime_context().get_node_id(), local_env_runner=False
        )
        print(f"env runners on nodes: {sorted(set(nodes))}", flush=True)
    return algo


def resume_or_init(
    algo,
    args: Args,
    run_dir: Path,
    probes: dict[tuple[str, int, int], FleetEnv],
    init_weights: dict[str, np.ndarray] | None,
) -> RunState:
    """The run's checkpoint and state when it has them (unless ``--fresh``), else a new run
    (its actor from ``--init-from``); then no rebalancing's validation waits, once per run."""
    checkpoint = run_dir / "checkpoint"
    state_path = run_dir / "run.json"
    if checkpoint.exists() and state_path.exists() and not args.fresh:
        algo.restore_from_path(str(checkpoint.resolve()))
        saved = json.loads(state_path.read_text())
        names = {f.name for f in dataclasses.fields(RunState)}
        state = RunState(**{k: v for k, v in saved.items() if k in names})
        print(f"resumed at iteration {state.iteration}", flush=True)
    else:
        state = RunState()
        if args.fresh:
            (run_dir / "metrics.csv").unlink(missing_ok=True)
        if init_weights is not None:
            load_actor(algo, init_weights)
            print(f"actor initialised from {args.init_from}", flush=True)

    if state.nr_waits is None:
        state.nr_waits = [
            float(np.mean([run_day(p, 100 + d, "nr") for d in range(args.eval_days)]))
            for p in probes.values()
        ]
        state.nr_wait = state.nr_waits[0]
    if state.best_score is None and state.best_wait is not None:
        state.best_score = state.best_wait / state.nr_wait  # a run from before scales
    print(f"validation days: NR mean wait {state.nr_waits} min at {list(probes)}", flush=True)
    return state


def train(
    algo,
    args: Args,
    run_dir: Path,
    probes: dict[tuple[str, int, int], FleetEnv],
    state: RunState,
) -> None:
    """PPO iterations up to ``--iterations`` or ``--time-limit-min``, validating every
    ``--eval-every`` and at the last; one row of metrics.csv and one line of output each."""
    from ray.rllib.utils.metrics import (
        ENV_RUNNER_RESULTS,
        ENV_RUNNER_SAMPLING_TIMER,
        EPISODE_RETURN_MEAN,
        LEARNER_UPDATE_TIMER,
        NUM_ENV_STEPS_SAMPLED_LIFETIME,
        TIMERS,
    )

    metrics_path = run_dir / "metrics.csv"
    if not metrics_path.exists():
        with metrics_path.open("w", newline="") as f:
            csv.DictWriter(f, METRICS_FIELDS).writeheader()

    # RLlib's timers are exponential averages (coefficient 0.01) by default, which keep about
    # the first iteration's time; a window of one gives each iteration its own.
    for timer in (ENV_RUNNER_SAMPLING_TIMER, LEARNER_UPDATE_TIMER):
        algo.metrics.log_time((TIMERS, timer), reduce="mean", window=1)
    start = time.time() - state.train_s
    while state.iteration < args.iterations:
        result = algo.train()
        # Where the iteration's time went: sampling the env runners, the learner's SGD.
        timers = result.get(TIMERS, {})
        sample_s = float(timers.get(ENV_RUNNER_SAMPLING_TIMER, float("nan")))
        learn_s = float(timers.get(LEARNER_UPDATE_TIMER, float("nan")))
        val_start = time.time()
        state.iteration += 1
        state.train_s = time.time() - start
        it = state.iteration
        ret = result.get(ENV_RUNNER_RESULTS, {}).get(EPISODE_RETURN_MEAN, float("nan"))
        steps = int(
            result.get(NUM_ENV_STEPS_SAMPLED_LIFETIME)
            or result.get(ENV_RUNNER_RESULTS, {}).get(NUM_ENV_STEPS_SAMPLED_LIFETIME, 0)
        )
        out_of_time = args.time_limit_min > 0 and state.train_s > 60 * args.time_limit_min
        last = it == args.iterations or out_of_time
        waits = None
        if it % args.eval_every == 0 or last:
            waits, score = validate(algo, args, run_dir, probes, state, steps)
        val_s = time.time() - val_start
        with metrics_path.open("a", newline="") as f:
            csv.DictWriter(f, METRICS_FIELDS).writerow(
                {
                    "iteration": it,
                    "env_steps": steps,
                    "train_s": f"{state.train_s:.1f}",
                    "episode_return_mean": f"{ret:.4f}",
                    "val_wait_min": f"{waits[0]:.4f}" if waits else "",
                    "val_nr_wait_min": f"{state.nr_wait:.4f}",
                    "sample_s": f"{sample_s:.2f}",
                    "learn_s": f"{learn_s:.2f}",
                    "val_s": f"{val_s:.2f}",
                }
            )
        print(
            f"iter {it:4d}  steps {steps:8d}  {state.train_s:7.0f} s"
            f" (sample {sample_s:.1f} s, learn {learn_s:.1f} s)  return {ret:8.3f}"
            + (
                f"  val wait {' '.join(f'{w:.2f}' for w in waits)}"
                f" (NR {' '.join(f'{n:.2f}' for n in state.nr_waits)};"
                f" score {score:.3f}, best {state.best_score:.3f})"
                if waits
                else ""
            ),
            flush=True,
        )
        if out_of_time:
            print(f"time limit of {args.time_limit_min} min reached", flush=True)
            break


def validate(
    algo,
    args: Args,
    run_dir: Path,
    probes: dict[tuple[str, int, int], FleetEnv],
    state: RunState,
    steps: int,
) -> tuple[list[float], float]:
    """The deterministic policy on the validation days at each size; a better score than the
    best so far (mean wait relative to NR, averaged over the sizes) exports it as policy.onnx.
    Then the checkpoint and run.json. Returns the waits and the score."""
    actor = algo.get_module().actor
    waits = [evaluate(p, actor, args.eval_days) for p in probes.values()]
    score = float(np.mean([w / max(n, 1e-9) for w, n in zip(waits, state.nr_waits, strict=True)]))
    if state.best_score is None or score < state.best_score:
        state.best_score = score
        state.best_wait = waits[0]
        state.best_waits = waits
        state.best_iteration = state.iteration
        extra = {
            "iteration": state.iteration,
            "env_steps": steps,
            "val_wait_min": f"{waits[0]:.3f}",
            "val_nr_wait_min": f"{state.nr_wait:.3f}",
        }
        reference = next(iter(probes.values()))
        export_onnx(actor, reference, args, run_dir / "policy.onnx", extra)
    algo.save_to_path(str((run_dir / "checkpoint").resolve()))
    (run_dir / "run.json").write_text(json.dumps(dataclasses.asdict(state), indent=2))
    return waits, score


def export_best(args: Args, run_dir: Path, run_name: str, state: RunState) -> None:
    """The learning curve; with ``--export``, the best policy and its parity fixture copied
    there."""
    plot_learning_curve(run_dir / "metrics.csv", run_dir / "learning_curve.png", run_name)
    if args.export:
        Path(args.export).parent.mkdir(parents=True, exist_ok=True)
        Path(args.export).write_bytes((run_dir / "policy.onnx").read_bytes())
        parity = Path(args.export).with_suffix(".parity.json")
        parity.write_bytes((run_dir / "policy.parity.json").read_bytes())
        print(f"exported the best policy (iteration {state.best_iteration}) to {args.export}")


def plot_learning_curve(metrics_path: Path, png: Path, title: str) -> None:
    # matplotlib's font cache goes to fleetrl's cache, not ~/.config.
    os.environ.setdefault("MPLCONFIGDIR", str(fleetrl_cache() / "matplotlib"))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = list(csv.DictReader(metrics_path.open()))
    steps = [int(r["env_steps"]) for r in rows]
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
    a.plot(steps, [float(r["episode_return_mean"]) for r in rows])
    a.set_xlabel("env steps (rebalance intervals)")
    a.set_ylabel("mean episode return")
    a.set_title("training return")
    val = [(int(r["env_steps"]), float(r["val_wait_min"])) for r in rows if r["val_wait_min"]]
    if val:
        b.plot(*zip(*val, strict=True), marker=".", label="policy (deterministic)")
        b.axhline(float(rows[-1]["val_nr_wait_min"]), color="grey", linestyle="--", label="NR")
    b.set_xlabel("env steps")
    b.set_ylabel("mean wait, validation days (min)")
    b.set_title("validation")
    b.legend()
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(png, dpi=100)
    plt.close(fig)


def main() -> None:
    args = parse_args()
    check_files(args)
    check_placement(args)
    sizes = parse_scales(args)
    run_name = run_name_of(args, sizes)
    run_dir = Path(args.out_dir) / run_name
    run_dir.mkdir(parents=True, exist_ok=True)
    print(f"run {run_name} -> {run_dir}", flush=True)

    torch.manual_seed(args.seed)
    np.random.seed(args.seed)
    # The driver's learner runs while the env runners wait (PPO here is synchronous).
    torch.set_num_threads(args.learner_threads)
    import ray  # here, not at the top: --help and a wrong argument do not wait for Ray

    start_ray(args)

    env_config, probes = build_env_config(args, sizes)
    grid = next(iter(probes.values())).sim.grid_shape
    # --init-from's file is read (and refused) before the algorithm starts.
    init_weights = (
        onnx_actor_weights(Path(args.init_from), args.actor, grid) if args.init_from else None
    )
    if init_weights is not None and args.placement == "prior":
        # The file's count head; its preferences held at 0 like the run's.
        for name in ("preference.weight", "preference.bias"):
            init_weights[name] = np.zeros_like(init_weights[name])
    algo = build_algo(args, env_config, grid)
    state = resume_or_init(algo, args, run_dir, probes, init_weights)
    train(algo, args, run_dir, probes, state)
    export_best(args, run_dir, run_name, state)
    algo.stop()
    ray.shutdown()


if __name__ == "__main__":
    main()
