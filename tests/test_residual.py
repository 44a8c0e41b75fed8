"""Residual RL wrapper: the base controller every control period, the residual held."""

from __future__ import annotations

import numpy as np
import pytest

from baselines.mrac import MRACPolicy
from baselines.policy import ZeroPolicy
from baselines.rl.env_options import EnvOptions
from baselines.rl.residual import ResidualOptions, ResidualParallelEnv
from baselines.rl.sb3_adapter import make_vec_env
from platoon_env import PlatoonParallelEnv
from platoon_env.recording import record_episode


def test_zero_base_with_full_authority_is_the_env_with_action_repeat():
    """u = 0 + u_max * a: the wrapper must reproduce the env's own action repeat exactly."""
    k = 4
    inner = PlatoonParallelEnv(scenario="random", horizon=0.4, action_repeat=1)
    wrapped = ResidualParallelEnv(inner, ZeroPolicy(), decision_period=k, residual_u_max=50.0)
    ref = PlatoonParallelEnv(scenario="random", horizon=0.4, action_repeat=k)
    assert wrapped.max_cycles == ref.max_cycles == 10
    obs_w, _ = wrapped.reset(seed=3)
    obs_r, _ = ref.reset(seed=3)
    rng = np.random.default_rng(0)
    steps = 0
    while ref.agents:
        assert wrapped.agents == ref.agents
        for agent in ref.agents:
            np.testing.assert_array_equal(obs_w[agent], obs_r[agent])
        actions = {a: rng.uniform(-1.5, 1.5, size=1).astype(np.float32) for a in ref.agents}
        obs_w, rew_w, term_w, trunc_w, info_w = wrapped.step(actions)
        obs_r, rew_r, term_r, trunc_r, info_r = ref.step(actions)
        for agent in obs_r:
            assert rew_w[agent] == pytest.approx(rew_r[agent], rel=1e-12, abs=1e-15)
            np.testing.assert_array_equal(obs_w[agent], obs_r[agent])
            assert info_w[agent]["applied_input"] == info_r[agent]["applied_input"]
            assert info_w[agent]["base_action"] == 0.0
        assert term_w == term_r and trunc_w == trunc_r
        steps += 1
    assert steps == 10 and not wrapped.agents


def test_zero_residual_on_mrac_is_the_mrac():
    """a = 0: the closed loop is exactly the MRAC's, acting every control period."""
    inner = PlatoonParallelEnv(scenario="paper-comm-loss", horizon=0.6, action_repeat=1)
    wrapped = ResidualParallelEnv(inner, MRACPolicy(), decision_period=5, residual_u_max=10.0)
    wrapped.reset(seed=2)
    states = [inner.vehicle_states().copy()]
    total = 0.0
    while wrapped.agents:
        agents = wrapped.agents
        _, rewards, *_ = wrapped.step({a: np.zeros(1, np.float32) for a in agents})
        states.append(inner.vehicle_states().copy())
        total += sum(rewards.values())
    reference = record_episode(
        PlatoonParallelEnv(scenario="paper-comm-loss", horizon=0.6), MRACPolicy(), seed=2
    )
    np.testing.assert_array_equal(np.array(states), reference.states[0, ::5])
    assert total == pytest.approx(reference.rewards.sum(), rel=1e-12)


def test_residual_is_added_and_clipped():
    inner = PlatoonParallelEnv(scenario="paper", horizon=0.5, action_repeat=1)
    wrapped = ResidualParallelEnv(inner, MRACPolicy(), decision_period=2, residual_u_max=20.0)
    wrapped.reset(seed=0)
    for _ in range(3):
        agents = wrapped.agents
        a = np.linspace(-1, 1, len(agents))
        _, _, _, _, infos = wrapped.step({ag: a[i : i + 1] for i, ag in enumerate(agents)})
        for i, agent in enumerate(agents):
            expected = np.clip(infos[agent]["base_action"] + 20.0 / 50.0 * a[i], -1, 1) * 50.0
            assert infos[agent]["applied_input"] == pytest.approx(expected, rel=1e-9, abs=1e-9)


def test_wrapper_needs_action_repeat_one_and_finite_residuals():
    with pytest.raises(ValueError, match="action_repeat=1"):
        ResidualParallelEnv(PlatoonParallelEnv(action_repeat=5), ZeroPolicy(), 5)
    with pytest.raises(ValueError, match="decision_period"):
        ResidualParallelEnv(PlatoonParallelEnv(), ZeroPolicy(), 0)
    with pytest.raises(ValueError, match="u_max"):
        ResidualOptions(u_max=-1.0)
    wrapped = ResidualParallelEnv(PlatoonParallelEnv(horizon=0.1), ZeroPolicy(), 2)
    wrapped.reset(seed=0)
    with pytest.raises(ValueError, match="finite"):
        wrapped.step({a: np.array([np.nan]) for a in wrapped.agents})


def test_residual_vec_env_runs_mrac_inside():
    options = EnvOptions(scenario="paper", action_repeat=5, horizon=0.5)
    venv = make_vec_env(options, 2, residual=ResidualOptions(u_max=5.0))
    venv.seed(0)
    venv.reset()
    total = np.zeros(venv.num_envs)
    for _ in range(10):
        _, rewards, dones, infos = venv.step(np.zeros((venv.num_envs, 1), np.float32))
        total += rewards
        assert "base_action" in infos[0]
    assert dones.all()
    for b in range(2):  # platoon b: env seed b, MRAC seeded with b (its initial NN weights)
        env = PlatoonParallelEnv(scenario="paper", horizon=0.5)
        mrac = record_episode(env, MRACPolicy(), seed=b)
        np.testing.assert_allclose(total[6 * b : 6 * b + 6], mrac.rewards[0].sum(axis=0), rtol=1e-5)


@pytest.mark.parametrize("horizon", [0.12, 0.13])
def test_batched_residual_matches_parallel_residual_across_resets(horizon):
    """Platoon b of the batched env is, bitwise, the single-platoon env seeded with 9 + b,
    episode by episode (base reseeded per episode, see base_seed), also when an episode ends
    inside a decision (horizon 0.13 s: 13 periods, decisions of 3): that platoon waits for the
    decision boundary, as alone."""
    from baselines.rl.residual import ResidualVectorEnv
    from platoon_env.vector_env import PlatoonVectorEnv

    k = 3
    inner = PlatoonVectorEnv(2, scenario="random", horizon=horizon, autoreset_mode="Disabled")
    batched = ResidualVectorEnv(inner, MRACPolicy(), k, 8.0)
    singles = [
        ResidualParallelEnv(
            PlatoonParallelEnv(scenario="random", horizon=horizon), MRACPolicy(), k, 8.0
        )
        for _ in range(2)
    ]
    obs, _ = batched.reset(seed=9)
    ref = [env.reset(seed=9 + b)[0] for b, env in enumerate(singles)]
    rng = np.random.default_rng(0)
    for _ in range(9):  # two auto-resets
        for b in range(2):
            np.testing.assert_array_equal(obs[b], np.stack(list(ref[b].values())))
        actions = rng.uniform(-1, 1, size=(2, 6, 1))
        obs, rewards, term, trunc, infos = batched.step(actions)
        for b, env in enumerate(singles):
            agents = env.agents
            ref[b], r, te, tr, _ = env.step({a: actions[b, i] for i, a in enumerate(agents)})
            np.testing.assert_array_equal(rewards[b], list(r.values()))
            assert trunc[b] == tr[agents[0]] and term[b] == te[agents[0]]
            if not env.agents:
                np.testing.assert_array_equal(
                    infos["final_obs"][b], np.stack(list(ref[b].values()))
                )
                ref[b], _ = env.reset()


def test_residual_mixture_steps_through_a_reset_of_one_part_only():
    """A residual mixture whose parts end at different times (a regression: the part that did
    not reset lent its step infos, with ``base_action``, to the reset infos of the other)."""
    options = EnvOptions(scenario="paper", action_repeat=5, horizon=0.5)
    venv = make_vec_env(
        options, 2, residual=ResidualOptions(u_max=5.0), mixture=[{"horizon": 1.0}, {}]
    )
    venv.seed(0)
    venv.reset()
    for step in range(20):
        _, _, dones, infos = venv.step(np.zeros((venv.num_envs, 1), np.float32))
        long, short = dones[:6], dones[6:]
        assert long.all() == (step == 19) and short.all() == (step in (9, 19))
        assert not (short.any() and not short.all())
        assert all("base_action" in info for info in infos)
        if short.all():
            assert all("terminal_observation" in info for info in infos[6:])
