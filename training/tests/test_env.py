"""The Gymnasium env over the real Rust simulator."""

import json

import fleetrl_sim
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from fleetrl_env import FleetEnv

SMALL = {"scenario": "chicago-loop", "trips": 1_500, "vehicles": 25}


def test_passes_the_gymnasium_env_checker():
    check_env(FleetEnv(SMALL), skip_render_check=True)


def run(env, seed, action):
    obs, info = env.reset(options={"day_seed": seed})
    steps, ret, wait = 0, 0.0, 0.0
    done = False
    while not done:
        obs, reward, done, truncated, info = env.step(action)
        assert not truncated
        assert env.observation_space.contains(obs)
        steps, ret, wait = steps + 1, ret + reward, wait + info["wait_cost"]
    return steps, ret, wait


def test_a_day_is_24_decisions_and_the_reward_is_the_riders_wait_per_vehicle():
    env = FleetEnv(SMALL)
    action = np.zeros(env.action_space.shape, dtype=np.float32)
    steps, ret, wait = run(env, 7, action)
    assert steps == 24
    assert wait > 0
    assert ret == pytest.approx(-wait / SMALL["vehicles"])
    report = json.loads(env.sim.report_json())
    # The default objective: passenger-minutes until pick-up, the intervals summing to the day.
    assert report["pickup_cost_passenger_min"] == pytest.approx(wait)
    assert report["pickup_cost_passenger_min"] > report["wait_cost_passenger_min"]
    assert report["requests"] == SMALL["trips"]


def test_the_papers_objective_and_a_shorter_interval():
    env = FleetEnv({**SMALL, "objective": "assignment", "rebalance_interval_min": 30})
    action = np.zeros(env.action_space.shape, dtype=np.float32)
    steps, ret, wait = run(env, 7, action)
    assert steps == 48
    report = json.loads(env.sim.report_json())
    assert report["wait_cost_passenger_min"] == pytest.approx(wait)
    assert ret == pytest.approx(-wait / SMALL["vehicles"])
    with pytest.raises(ValueError, match="known: pickup, assignment"):
        FleetEnv({**SMALL, "objective": "fastest"})


def test_cost_lambda_weighs_the_empty_km_in_the_reward():
    env = FleetEnv({**SMALL, "cost_lambda": 0.5})
    env.reset(options={"day_seed": 7})
    action = np.full(env.action_space.shape, 0.3, dtype=np.float32)
    ret, wait, empty_km, done = 0.0, 0.0, 0.0, False
    while not done:
        _, reward, done, _, info = env.step(action)
        ret, wait, empty_km = ret + reward, wait + info["wait_cost"], empty_km + info["empty_km"]
    assert empty_km > 0
    assert ret == pytest.approx(-(wait + 0.5 * empty_km) / SMALL["vehicles"])
    with pytest.raises(ValueError, match="cost_lambda must be a non-negative number"):
        fleetrl_sim.Sim("chicago-loop", cost_lambda=-1.0)


def test_the_same_seed_gives_the_same_day_and_another_seed_another():
    env = FleetEnv(SMALL)
    action = np.full(env.action_space.shape, 0.3, dtype=np.float32)
    assert run(env, 3, action) == run(env, 3, action)
    assert run(env, 3, action) != run(env, 4, action)
    # reset(seed=...) seeds the day sequence reproducibly, above the evaluation seeds.
    a = [FleetEnv(SMALL).reset(seed=11)[1]["day_seed"] for _ in range(2)]
    assert a[0] == a[1] >= 1_000


def test_observations_are_scale_free():
    small = FleetEnv({"scenario": "synthetic", "trips": 1_500, "vehicles": 100})
    big = FleetEnv({"scenario": "synthetic", "trips": 15_000, "vehicles": 1_000})
    o_small, _ = small.reset(options={"day_seed": 1})
    o_big, _ = big.reset(options={"day_seed": 1})
    cells = 25
    # The whole fleet is free at midnight: the free-vehicle grid sums to `cells` at any size.
    assert o_small[:cells].sum() == pytest.approx(cells, rel=1e-5)
    assert o_big[:cells].sum() == pytest.approx(cells, rel=1e-5)
    # Midnight, on the same city: the same time and the same minutes to drive a cell; the
    # fleet per cell is what tells the sizes apart.
    assert o_small[3 * cells] == o_big[3 * cells] == 0.0
    assert o_small[3 * cells + 1] == o_big[3 * cells + 1] > 0.0
    assert o_small[-1] == pytest.approx(np.log2(1 + 100 / 25) / 8)
    assert o_big[-1] == pytest.approx(np.log2(1 + 1_000 / 25) / 8)


def test_bad_arguments_are_clear_errors():
    with pytest.raises(ValueError, match="unknown scenario"):
        fleetrl_sim.Sim("atlantis")
    env = FleetEnv(SMALL)
    with pytest.raises(RuntimeError, match="reset"):
        env.sim.step([0.0] * env.sim.action_len)
    env.reset(options={"day_seed": 1})
    with pytest.raises(ValueError, match="needs 27"):
        env.sim.step([0.0] * 3)


def test_with_scales_each_day_draws_one_of_the_sizes():
    env = FleetEnv({**SMALL, "scales": [(1_500, 25), (3_000, 50)]})
    action = np.zeros(env.action_space.shape, dtype=np.float32)
    sizes = set()
    env.reset(seed=3)
    for day in range(8):
        steps, ret, wait = run(env, 10 + day, action)
        report = json.loads(env.sim.report_json())
        fleet = {1_500: 25, 3_000: 50}[report["requests"]]
        assert ret == pytest.approx(-wait / fleet), "the reward is per vehicle of the day's fleet"
        sizes.add(report["requests"])
    assert sizes == {1_500, 3_000}


def test_reward_scales_weigh_each_size_and_nr_norm_levels_their_no_rebalancing_days():
    scales = [(1_500, 25), (3_000, 50)]
    env = FleetEnv({**SMALL, "scales": scales, "reward_scales": [2.0, 0.5]})
    action = np.zeros(env.action_space.shape, dtype=np.float32)
    env.reset(seed=3)
    seen = set()
    for day in range(8):
        _, ret, wait = run(env, 10 + day, action)
        trips = json.loads(env.sim.report_json())["requests"]
        fleet, factor = {1_500: (25, 2.0), 3_000: (50, 0.5)}[trips]
        assert ret == pytest.approx(-wait / fleet * factor)
        seen.add(trips)
    assert seen == {1_500, 3_000}
    for bad in ([1.0], [1.0, 0.0], [1.0, float("nan")]):
        with pytest.raises(ValueError, match="reward_scales needs one positive factor per size"):
            FleetEnv({**SMALL, "scales": scales, "reward_scales": bad})

    # train.py's --reward-norm nr: a day without rebalancing returns the same at every size.
    from train import TRAIN_SEED_BASE, nr_day_return, reward_scales

    probes = [
        FleetEnv({**SMALL, "trips": t, "vehicles": v}) for t, v in [(1_500, 25), (1_500, 100)]
    ]
    factors = reward_scales(probes, "nr")
    assert reward_scales(probes, "none") is None
    assert factors[0] < factors[1], "the short fleet's costs are the larger"
    returns = [
        f * np.mean([nr_day_return(p, TRAIN_SEED_BASE + d) for d in range(3)])
        for f, p in zip(factors, probes, strict=True)
    ]
    assert returns[0] == pytest.approx(returns[1])


def test_the_forecast_grid_is_t_sars_or_r_t_on_days_without_one():
    cells = 25
    assert fleetrl_sim.LAYOUT_GRIDS == 3
    env = FleetEnv({**SMALL, "no_forecast_share": 0.0})
    assert env.observation_space.shape == (3 * cells + 3,)
    obs, _ = env.reset(options={"day_seed": 5})
    assert env.sim.has_forecast
    action = np.zeros(env.action_space.shape, dtype=np.float32)
    for _ in range(8):
        obs, *_ = env.step(action)
    # By 08:00 the forecast (another day, rescaled) is not the last interval's requests.
    assert obs[2 * cells : 3 * cells].sum() > 0
    assert not np.array_equal(obs[cells : 2 * cells], obs[2 * cells : 3 * cells])
    blind = FleetEnv({**SMALL, "no_forecast_share": 1.0})
    obs, _ = blind.reset(options={"day_seed": 5})
    assert not blind.sim.has_forecast
    for _ in range(8):
        obs, *_ = blind.step(action)
    np.testing.assert_array_equal(obs[cells : 2 * cells], obs[2 * cells : 3 * cells])
    with pytest.raises(ValueError, match="no_forecast_share"):
        fleetrl_sim.Sim("chicago-loop", no_forecast_share=1.5)


@pytest.mark.parametrize("family", ["worlds", "worlds-tracts"])
def test_a_worlds_day_draws_its_own_fleet_and_its_return_is_against_no_rebalancing(family):
    from fleetrl_env import WORLDS_NR_RETURN

    env = FleetEnv({"scales": [(family, 0, 0)], "rebalance_interval_min": 30})
    assert env.sim.scenario == family
    fleets, returns = set(), []
    for seed in range(1_000, 1_006):
        # No rebalancing, stepped by the policy's path (a = -1 asks for nothing in layout v4):
        # the day's return is -WORLDS_NR_RETURN, or less in size where riders hardly wait.
        steps, ret, _ = run(env, seed, np.full(env.action_space.shape, -1.0, dtype=np.float32))
        fleets.add((env.sim.trips, env.sim.vehicles))
        assert 0 < steps <= 48
        returns.append(ret)
    assert len(fleets) == 6
    assert all(-WORLDS_NR_RETURN * (1 + 1e-6) <= r < 0 for r in returns), returns
    assert sum(r == pytest.approx(-WORLDS_NR_RETURN, rel=1e-6) for r in returns) >= 3, returns


def test_the_vectorized_env_steps_the_days_of_gymnasiums_sync_vector_env_to_the_bit():
    """FleetVecEnv (one call into Rust a step) against gymnasium's SyncVectorEnv of FleetEnv:
    the same seeds give the same days, observations, rewards and ends, through the days'
    autoresets, with a mix of sizes, the forecast dropped on some days and a reward scale."""
    import gymnasium as gym

    from fleetrl_env import FleetVecEnv

    cfg = {
        **SMALL,
        "scales": [(1_500, 25), (600, 10)],
        "reward_scales": [1.0, 2.5],
        "no_forecast_share": 0.5,
        "rebalance_interval_min": 120,
    }
    n = 3
    ours = FleetVecEnv({**cfg, "num_envs": n})
    theirs = gym.vector.SyncVectorEnv([lambda: FleetEnv(cfg)] * n)
    assert ours.observation_space == theirs.observation_space
    assert ours.action_space == theirs.action_space
    obs_a, _ = ours.reset(seed=11)
    obs_b, _ = theirs.reset(seed=11)
    np.testing.assert_array_equal(obs_a, obs_b)
    rng = np.random.default_rng(0)
    ends = 0
    for _ in range(40):  # at most 12 steps a day (quiet ones are skipped), with their resets
        actions = rng.uniform(-1, 1, ours.action_space.shape).astype(np.float32)
        a = ours.step(actions)
        b = theirs.step(actions)
        for x, y in zip(a[:4], b[:4], strict=True):
            np.testing.assert_array_equal(x, y)
        assert ours.observation_space.contains(a[0])
        ends += int(a[2].sum())
    assert ends >= 3 * n
    with pytest.raises(ValueError, match="num_envs must be at least 1"):
        FleetVecEnv({**cfg, "num_envs": 0})


def test_step_many_refuses_actions_of_the_wrong_size():
    sims = [fleetrl_sim.Sim("chicago-loop", trips=300, vehicles=5) for _ in range(2)]
    for s in sims:
        s.reset(1)
    action = np.zeros((2, sims[0].action_len), dtype=np.float32)
    obs, rewards, dones = fleetrl_sim.step_many(sims, action.tobytes())
    assert np.frombuffer(obs, dtype=np.float32).shape == (2 * sims[0].obs_len,)
    assert len(rewards) == 2 and dones == [False, False]
    with pytest.raises(ValueError, match="actions have"):
        fleetrl_sim.step_many(sims, action[:1].tobytes())


def test_with_placement_prior_only_the_count_acts():
    """``placement = prior`` (train.py --placement prior): the preferences are 0 whatever the
    policy sampled, one day or a vector of them, so the decoder's prior places the requests;
    the count still acts."""
    from fleetrl_env import FleetVecEnv

    cfg = {**SMALL, "rebalance_interval_min": 120, "placement": "prior"}
    env = FleetEnv(cfg)
    rng = np.random.default_rng(3)
    noisy = rng.uniform(-1, 1, env.action_space.shape).astype(np.float32)
    heads = fleetrl_sim.LAYOUT_HEADS  # the count, then the flow share
    noisy[-heads:] = [0.4, 0.3]
    flat = np.zeros_like(noisy)
    flat[-heads:] = noisy[-heads:]
    same = run(env, 7, noisy), run(env, 7, flat)
    assert same[0] == same[1]
    # Without it those preferences move the requests, and in both modes the count matters.
    assert run(FleetEnv({**cfg, "placement": "learned"}), 7, noisy) != same[0]
    fewer = flat.copy()
    fewer[-heads] = -1.0
    assert run(env, 7, fewer) != same[0]
    vec = FleetVecEnv({**cfg, "num_envs": 2})
    vec.reset(seed=5)
    actions = np.stack([noisy, flat])
    before = actions.copy()
    obs, rewards, *_ = vec.step(actions)
    np.testing.assert_array_equal(actions, before)  # the caller's array is left as it was
    assert rewards.shape == (2,)
    with pytest.raises(ValueError, match="placement is learned or prior"):
        FleetEnv({**SMALL, "placement": "nowhere"})
