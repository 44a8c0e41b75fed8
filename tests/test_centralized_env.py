"""The single-agent (centralized) Gymnasium view of the platoon."""

from __future__ import annotations

import pickle
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env

import platoon_env
from platoon_env.centralized_env import ENV_ID, PlatoonCentralizedEnv


def _checked_without_warnings(fn, *args, **kwargs):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        fn(*args, **kwargs)
    messages = [f"{w.category.__name__}: {w.message}" for w in caught]
    assert messages == []


@pytest.mark.parametrize("scenario", ["paper", "paper-dag", "random", "random-size"])
def test_gymnasium_check_env_passes_without_warnings(scenario):
    env = gym.make(ENV_ID, scenario=scenario, horizon=1.0)
    _checked_without_warnings(gym_check_env, env.unwrapped)

    def passive_rollout():  # gym.make's PassiveEnvChecker checks every reset/step
        wrapped = gym.make(ENV_ID, scenario=scenario, horizon=0.1)
        wrapped.reset(seed=0)
        done = False
        while not done:
            *_, terminated, truncated, _ = wrapped.step(wrapped.action_space.sample())
            done = terminated or truncated

    _checked_without_warnings(passive_rollout)


@pytest.mark.parametrize("scenario", ["paper", "random"])
def test_sb3_check_env_passes_without_warnings(scenario):
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    env = PlatoonCentralizedEnv(scenario=scenario, horizon=1.0, action_repeat=5)
    _checked_without_warnings(sb3_check_env, env, warn=True)


def test_registered_with_gymnasium_make():
    assert ENV_ID in gym.registry
    env = gym.make(ENV_ID, scenario="paper", action_repeat=10)
    assert isinstance(env.unwrapped, PlatoonCentralizedEnv)
    assert env.unwrapped.config.action_repeat == 10
    assert platoon_env.PlatoonCentralizedEnv is PlatoonCentralizedEnv


def test_matches_the_parallel_env_step_for_step():
    """Observation = concatenated agent observations, reward = their sum, same episode end."""
    kwargs = {"scenario": "paper", "horizon": 0.5, "action_repeat": 5}
    central = PlatoonCentralizedEnv(**kwargs)
    par = platoon_env.PlatoonParallelEnv(**kwargs)
    obs_c, info_c = central.reset(seed=7)
    obs_p, info_p = par.reset(seed=7)
    agents = list(par.agents)
    np.testing.assert_array_equal(obs_c, np.concatenate([obs_p[a] for a in agents]))
    rng = np.random.default_rng(0)
    steps = 0
    while par.agents:
        action = rng.uniform(-1, 1, size=len(agents)).astype(np.float32)
        obs_c, rew_c, term_c, trunc_c, info_c = central.step(action)
        obs_p, rew_p, term_p, trunc_p, info_p = par.step(
            {a: action[i : i + 1] for i, a in enumerate(agents)}
        )
        steps += 1
        np.testing.assert_array_equal(obs_c, np.concatenate([obs_p[a] for a in agents]))
        assert rew_c == pytest.approx(sum(rew_p.values()), rel=1e-12, abs=0.0)
        assert (term_c, trunc_c) == (term_p[agents[0]], trunc_p[agents[0]])
        np.testing.assert_array_equal(
            info_c["tracking_error"], np.stack([info_p[a]["tracking_error"] for a in agents])
        )
        np.testing.assert_allclose(info_c["agent_rewards"], [rew_p[a] for a in agents])
    assert steps == par.max_cycles == 10
    assert trunc_c and not term_c


def test_random_size_pads_missing_followers():
    env = PlatoonCentralizedEnv(scenario="random-size", horizon=0.2)
    sizes = set()
    for seed in range(12):
        obs, info = env.reset(seed=seed)
        n = len(env.parallel_env.agents)
        sizes.add(n)
        assert obs.shape == (8 * env.obs_dim,)
        assert not obs[n * env.obs_dim :].any()
        assert info["tracking_error"].shape == (n, 2)
        obs, *_ = env.step(np.zeros(8, dtype=np.float32))
        assert not obs[n * env.obs_dim :].any()
    assert len(sizes) > 1


def test_bad_actions_are_value_errors():
    env = PlatoonCentralizedEnv(scenario="paper", horizon=0.2)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(5, dtype=np.float32))
    with pytest.raises(ValueError, match="not finite"):
        env.step(np.full(6, np.nan, dtype=np.float32))


def test_seeded_and_pickleable():
    env = PlatoonCentralizedEnv(scenario="random", horizon=0.2)
    first, _ = env.reset(seed=3)
    copy = pickle.loads(pickle.dumps(env))
    action = np.linspace(-1, 1, 6, dtype=np.float32)
    a = env.step(action)
    b = copy.step(action)
    np.testing.assert_array_equal(a[0], b[0])
    assert a[1] == b[1]
    again, _ = env.reset(seed=3)
    np.testing.assert_array_equal(first, again)
    other, _ = env.reset(seed=4)
    assert not np.array_equal(first, other)
