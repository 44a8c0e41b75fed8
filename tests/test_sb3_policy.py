"""SB3Policy: a trained SB3 model at the control period reproduces its training env exactly."""

from __future__ import annotations

import numpy as np
import pytest
from stable_baselines3 import PPO

from baselines.rl.cards import AgentCard
from baselines.rl.checkpoint import load_agent_policy, policy_kwargs_to_json, save_agent
from baselines.rl.env_options import EnvOptions
from baselines.rl.sb3_adapter import make_vec_env
from baselines.rl.sb3_policy import SB3Policy
from platoon_env import PlatoonParallelEnv
from platoon_env.recording import record_episode


def _model_and_policy(options: EnvOptions, residual=None):
    venv = make_vec_env(options, 1, residual=residual)
    model = PPO("MlpPolicy", venv, seed=0, n_steps=8, batch_size=8, device="cpu")
    dim = venv.observation_space.shape[0]
    rng = np.random.default_rng(0)
    mean = rng.normal(size=dim).astype(np.float32)
    var = rng.uniform(0.5, 2.0, size=dim)
    kwargs = {**model.policy_kwargs, "activation_fn": model.policy.activation_fn}
    card = AgentCard(
        algo="ppo",
        env=options.to_dict(),
        policy_kwargs=policy_kwargs_to_json(kwargs),
        residual=None if residual is None else {"base": residual.base, "u_max": residual.u_max},
        clip_obs=5.0,
    )
    return venv, model, SB3Policy(model.policy, card, mean, var), (mean, var)


def test_holds_its_action_over_the_decision_period_as_in_training():
    """The env at action_repeat=K driven by the model == SB3Policy at action_repeat=1."""
    k = 4
    options = EnvOptions(scenario="random", action_repeat=k, horizon=0.8)
    _, model, policy, (mean, var) = _model_and_policy(options)
    train_env = PlatoonParallelEnv(**options.env_kwargs())
    obs, _ = train_env.reset(seed=5)
    states = [train_env.vehicle_states().copy()]
    returns = 0.0
    while train_env.agents:
        agents = train_env.agents
        o = np.stack([obs[a] for a in agents])
        normed = np.clip((o - mean) / np.sqrt(var + 1e-8), -5.0, 5.0)
        actions, _ = model.predict(normed, deterministic=True)
        obs, rewards, *_ = train_env.step(dict(zip(agents, actions)))
        states.append(train_env.vehicle_states().copy())
        returns += sum(rewards.values())
    eval_env = PlatoonParallelEnv(**{**options.env_kwargs(), "action_repeat": 1})
    trajectory = record_episode(eval_env, policy, seed=5)
    np.testing.assert_allclose(trajectory.states[0, ::k], np.array(states), rtol=1e-5, atol=1e-6)
    assert trajectory.rewards.sum() == pytest.approx(returns, rel=1e-5)


def test_batched_act_decides_for_every_platoon_and_resets_per_platoon():
    options = EnvOptions(scenario="paper", action_repeat=3, horizon=0.3)
    _, _, policy, _ = _model_and_policy(options)
    env = PlatoonParallelEnv(**{**options.env_kwargs(), "action_repeat": 1})
    env.reset(seed=0)
    known = env.known_parameters.batched()
    batched = type(known)(
        np.repeat(known.b1, 2, axis=0),
        np.repeat(known.leader_a1, 2),
        np.repeat(known.leader_a2, 2),
        np.repeat(known.leader_b1, 2),
        known.control_period,
        known.u_max,
        known.layout,
    )
    policy.reset_platoons(batched)
    rng = np.random.default_rng(1)
    obs = rng.normal(size=(2, 6, 14)).astype(np.float32)
    first = policy.act(obs)
    assert first.shape == (2, 6, 1) and np.abs(first).max() <= 1.0
    held = policy.act(rng.normal(size=(2, 6, 14)).astype(np.float32))
    np.testing.assert_array_equal(first, held)  # held for 3 periods
    policy.reset_platoons(batched, index=np.array([1]))
    new_obs = rng.normal(size=(2, 6, 14)).astype(np.float32)
    mixed = policy.act(new_obs)
    np.testing.assert_array_equal(mixed[0], first[0])  # platoon 0 still holding
    np.testing.assert_array_equal(mixed[1], policy.decide(new_obs[1]).astype(np.float32))


def test_mismatched_env_is_a_value_error():
    options = EnvOptions(scenario="paper", action_repeat=2, horizon=0.2)
    _, _, policy, _ = _model_and_policy(options)
    with pytest.raises(ValueError, match="observation layouts differ"):
        policy.reset(PlatoonParallelEnv(scenario="random"))
    with pytest.raises(ValueError, match="u_max"):
        policy.reset(PlatoonParallelEnv(scenario="paper", u_max=20.0))
    with pytest.raises(ValueError, match="reset"):
        SB3Policy(policy.policy, policy.card).act(np.zeros((1, 6, 14), np.float32))


def test_saved_agent_is_the_same_policy_bitwise(tmp_path):
    """save_agent / load_agent_policy: the rebuilt policy acts exactly as the trained one."""
    options = EnvOptions(scenario="random", action_repeat=3, horizon=0.3)
    _, model, policy, (mean, var) = _model_and_policy(options)
    card = save_agent(tmp_path, model.policy, policy.card, mean, var)
    loaded = load_agent_policy(tmp_path)
    assert loaded.card == card and loaded.card.files
    np.testing.assert_array_equal(loaded.obs_mean, mean)
    again = SB3Policy(loaded.policy, loaded.card, loaded.obs_mean, loaded.obs_var)
    obs = np.random.default_rng(2).normal(size=(5, 6, 19)).astype(np.float32)
    np.testing.assert_array_equal(
        again.decide(obs.reshape(-1, 19)), policy.decide(obs.reshape(-1, 19))
    )
    for key, value in model.policy.state_dict().items():
        assert loaded.policy.state_dict()[key].equal(value), key
