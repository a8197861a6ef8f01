"""The fleetrl simulator as a Gymnasium env: one step is one rebalance interval (24 per day).

Observation, action and reward are computed in Rust (``fleetrl::policy``), so this file, the
service and ``fleetrl eval --rebalancers rl`` agree by construction; see training/README.md.

- observation (layout v7): ``3 * cells + 3`` floats: free vehicles per cell, requests per
  cell over the previous interval and the forecast of the next interval's requests per cell
  (t-SAR's, from another day; ``R_t`` again on the ``no_forecast_share`` of days without one),
  each as ``count * cells / fleet`` clipped to ``[0, OBS_CLIP]``, then the time of day in
  ``[0, 1)``, the minutes to drive a cell and the fleet per cell.
- action: ``cells + 2`` floats in ``[-1, 1]``: per-cell preferences (softmax share around a
  prior of the recent requests' shares, weighed ``(1 - FORECAST_WEIGHT) n / (n +
  PRIOR_EVIDENCE)`` for the interval's ``n`` requests, and the forecast's, temperature
  ``ACTION_TEMPERATURE``), the count of rebalancing requests, the
  forecast's total times ``COUNT_RANGE ** a`` from ``a = -1/2`` up and a straight line down to
  none at ``a = -1`` (at most the free vehicles), and the flow share ``max(0, a)``: how much
  of it goes as min-cost flow from the cells above their target to those below it.
- reward: ``-(wait passenger-min + cost_lambda x empty km) / fleet`` over the interval, the wait
  being the ``objective``'s: ``pickup`` (request to pick-up, the default) or ``assignment`` (the
  paper's).

Each reset draws the day's seed (demand sample and initial fleet) from the env's generator, at
or above ``TRAIN_SEED_BASE`` so training days never coincide with the evaluation seeds 0..99.
With ``scales`` (a list of ``(trips, vehicles)`` or ``(scenario, trips, vehicles)``), each reset
first draws which size (and city) the day has, so one policy learns from several fleet sizes and
maps; they must share the grid shape. ``reward_scales`` (one factor per size) multiplies each
size's reward, so sizes whose costs differ by orders of magnitude weigh alike (train.py's
``--reward-norm nr``).

A ``("worlds", 0, 0)`` entry draws a randomized world per day (``fleetrl::demand::worlds``: its
own city, demand, window and fleet); ``("worlds-tracts", 0, 0)`` the same days in boxes of
Chicago's tract network. Its worlds differ in cost by two orders of magnitude (a
saturated world's riders wait an hour, an ample one's a minute), so each day's reward is
divided by what no rebalancing costs on that day (run first, ~10 ms) and multiplied by
``WORLDS_NR_RETURN``: a day's return is ``-WORLDS_NR_RETURN x`` its cost against NR's, the
validation score's measure (with a floor of ``WORLDS_FLOOR_WAIT_MIN`` per rider for days where
nobody waits).
Steps where no policy output can ask for anything (no forecast and no recent requests) are run
through in Rust (``skip_quiet``); their costs go to the next step.

``FleetVecEnv`` is ``num_envs`` of these days behind gymnasium's ``VectorEnv``: one call into
Rust (``fleetrl_sim.step_many``) steps them all, with arrays in and out, where gymnasium's
``SyncVectorEnv`` steps each day from Python and merges its info dicts. Its days, observations
and rewards are ``SyncVectorEnv``'s over the same seeds, to the bit (tested); it keeps no infos.
RLlib builds it from ``config["num_envs"]`` (train.py's ``make_env``,
``gym_env_vectorize_mode="vector_entry_point"``).
"""

from __future__ import annotations

import fleetrl_sim
import gymnasium as gym
import numpy as np

TRAIN_SEED_BASE = 1_000
# The families whose every day draws its own city, demand, window and fleet.
WORLDS = ("worlds", "worlds-tracts")
WORLDS_NR_RETURN = 40.0  # about chicago-loop's NR return per day at 15 trips a vehicle
WORLDS_FLOOR_WAIT_MIN = 0.3

DEFAULT_CONFIG = {
    "scenario": "chicago-loop",
    "trips": 15_000,
    "vehicles": 250,
    "cost_lambda": 0.0,
    "objective": "pickup",
    "rebalance_interval_min": 60,
    "scales": None,
    "network": None,
    "trips_file": None,
    "no_forecast_share": 0.0,
    "reward_scales": None,
    "placement": "learned",
}


class FleetEnv(gym.Env):
    """``config`` keys: scenario, trips, vehicles, cost_lambda, objective,
    rebalance_interval_min, scales, no_forecast_share, reward_scales, placement (learned, or
    prior: the preferences held at 0), and for scenario ``files`` an operator's ``network``
    (OSMnx node-link JSON) and ``trips_file`` (HIVE-style request CSV) (see DEFAULT_CONFIG)."""

    metadata = {"render_modes": []}

    def __init__(self, config: dict | None = None):
        cfg = {**DEFAULT_CONFIG, **dict(config or {})}
        self.config = cfg
        sizes = cfg["scales"] or [(cfg["trips"], cfg["vehicles"])]
        entries = [tuple(e) if len(e) == 3 else (cfg["scenario"], *e) for e in sizes]
        self.sims = [
            fleetrl_sim.Sim(
                scenario,
                trips=int(t) if scenario not in WORLDS else None,
                vehicles=int(v) if scenario not in WORLDS else None,
                skip_quiet=True,
                cost_lambda=float(cfg["cost_lambda"]),
                rebalance_interval_min=int(cfg["rebalance_interval_min"]),
                objective=cfg["objective"],
                no_forecast_share=float(cfg["no_forecast_share"]),
                **(
                    {"network": cfg["network"], "trips_file": cfg["trips_file"]}
                    if scenario == "files"
                    else {}
                ),
            )
            for scenario, t, v in entries
        ]
        self.sim = self.sims[0]
        if cfg["placement"] not in ("learned", "prior"):
            raise ValueError(f"placement is learned or prior, got {cfg['placement']!r}")
        self.reward_scales = [float(x) for x in (cfg["reward_scales"] or [1.0] * len(self.sims))]
        if len(self.reward_scales) != len(self.sims) or not all(
            np.isfinite(x) and x > 0 for x in self.reward_scales
        ):
            raise ValueError(
                f"reward_scales needs one positive factor per size ({len(self.sims)}), "
                f"got {cfg['reward_scales']}"
            )
        self.reward_scale = self.reward_scales[0]
        self.day_scale = 1.0
        shapes = {s.grid_shape for s in self.sims}
        if len(shapes) > 1:
            raise ValueError(f"the scales' scenarios have different grids: {sorted(shapes)}")
        cells = self.sim.grid_shape[0] * self.sim.grid_shape[1]
        high = np.full(self.sim.obs_len, fleetrl_sim.OBS_CLIP, dtype=np.float32)
        high[fleetrl_sim.LAYOUT_GRIDS * cells] = 1.0
        self.observation_space = gym.spaces.Box(0.0, high, dtype=np.float32)
        self.action_space = gym.spaces.Box(
            -1.0, 1.0, shape=(self.sim.action_len,), dtype=np.float32
        )
        self.day_seed = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if len(self.sims) > 1:
            k = int(self.np_random.integers(len(self.sims)))
            self.sim, self.reward_scale = self.sims[k], self.reward_scales[k]
        self.day_seed = int(self.np_random.integers(TRAIN_SEED_BASE, 2**31))
        if options and "day_seed" in options:
            self.day_seed = int(options["day_seed"])
        self.day_scale = 1.0
        if self.sim.scenario in WORLDS:
            self.sim.reset(self.day_seed)
            nr, done = 0.0, False
            while not done:
                _, reward, done, _ = self.sim.step_baseline("nr")
                nr += reward
            floor = WORLDS_FLOOR_WAIT_MIN * self.sim.trips / max(1, self.sim.vehicles)
            self.day_scale = WORLDS_NR_RETURN / max(-nr, floor)
        obs = np.asarray(self.sim.reset(self.day_seed), dtype=np.float32)
        return obs, {"day_seed": self.day_seed}

    def step(self, action):
        action = self.acted(np.asarray(action, dtype=np.float32).reshape(1, -1))[0]
        obs, reward, done, info = self.sim.step(action.tolist())
        return np.asarray(obs, dtype=np.float32), self.scaled(reward), done, False, info

    def acted(self, actions: np.ndarray) -> np.ndarray:
        """The actions the simulator gets (one row per day): with ``placement = prior`` the
        preferences are 0, so the decoder's prior places the requests and only the count acts
        (the sampled noise on the preferences too)."""
        if self.config["placement"] == "learned":
            return actions
        actions = actions.copy()
        actions[:, : self.sim.action_len - fleetrl_sim.LAYOUT_HEADS] = 0.0
        return actions

    def scaled(self, reward: float) -> float:
        """The simulator's reward of this day, times its size's and its world's scales."""
        return float(reward) * self.reward_scale * self.day_scale


class FleetVecEnv(gym.vector.VectorEnv):
    """``config["num_envs"]`` FleetEnv days stepped together (see the module's text), with
    gymnasium's next-step autoreset, the mode RLlib's env runner reads: the step after a day's
    last one resets that day (its action unused; reward 0) and returns its first observation."""

    metadata = {"render_modes": [], "autoreset_mode": gym.vector.AutoresetMode.NEXT_STEP}

    def __init__(self, config: dict | None = None):
        cfg = dict(config or {})
        self.num_envs = int(cfg.pop("num_envs", 1))
        if self.num_envs < 1:
            raise ValueError(f"num_envs must be at least 1, got {self.num_envs}")
        self.envs = [FleetEnv(cfg) for _ in range(self.num_envs)]
        self.single_observation_space = self.envs[0].observation_space
        self.single_action_space = self.envs[0].action_space
        self.observation_space = gym.vector.utils.batch_space(
            self.single_observation_space, self.num_envs
        )
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, self.num_envs)
        self.obs = np.zeros(self.observation_space.shape, dtype=np.float32)
        self.needs_reset = np.zeros(self.num_envs, dtype=bool)

    def reset(self, *, seed: int | list[int] | None = None, options: dict | None = None):
        if seed is None or isinstance(seed, int):
            seeds = [None if seed is None else seed + i for i in range(self.num_envs)]
        else:
            seeds = list(seed)
        for i, (env, s) in enumerate(zip(self.envs, seeds, strict=True)):
            self.obs[i], _ = env.reset(seed=s, options=options)
        self.needs_reset[:] = False
        return self.obs.copy(), {}

    def step(self, actions):
        actions = np.ascontiguousarray(actions, dtype=np.float32).reshape(self.num_envs, -1)
        rewards = np.zeros(self.num_envs, dtype=np.float64)
        terminated = np.zeros(self.num_envs, dtype=bool)
        stepping = np.flatnonzero(~self.needs_reset)
        for i in np.flatnonzero(self.needs_reset):
            self.obs[i], _ = self.envs[i].reset()
        if len(stepping):
            envs = [self.envs[i] for i in stepping]
            obs, raw, done = fleetrl_sim.step_many(
                [e.sim for e in envs], self.envs[0].acted(actions[stepping]).tobytes()
            )
            self.obs[stepping] = np.frombuffer(obs, dtype=np.float32).reshape(len(envs), -1)
            rewards[stepping] = [e.scaled(r) for e, r in zip(envs, raw, strict=True)]
            terminated[stepping] = done
        self.needs_reset = terminated.copy()
        truncated = np.zeros(self.num_envs, dtype=bool)
        return self.obs.copy(), rewards, terminated, truncated, {}
