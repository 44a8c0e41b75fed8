"""The SB3 VecEnv adapter: one slot per (platoon, follower), SB3's VecEnv conventions."""

from __future__ import annotations

import numpy as np
import pytest
from stable_baselines3.common.vec_env import DummyVecEnv, VecCheckNan, VecMonitor, VecNormalize

from baselines.rl.env_options import EnvOptions
from baselines.rl.sb3_adapter import PlatoonVecEnv, make_vec_env
from platoon_env import PlatoonVectorEnv
from platoon_env.centralized_env import PlatoonCentralizedEnv
from platoon_env.scenarios import PAPER_TABLE, ScenarioConfig, VehicleTable

SHORT = EnvOptions(scenario="paper", action_repeat=5, horizon=0.3)  # 6 steps per episode


def _actions(rng: np.random.Generator, venv: PlatoonVecEnv) -> np.ndarray:
    return rng.uniform(-1, 1, size=(venv.num_envs, 1)).astype(np.float32)


def _rollout(venv: PlatoonVecEnv, seed: int, steps: int, action_seed: int = 0):
    rng = np.random.default_rng(action_seed)
    venv.seed(seed)
    out = [venv.reset()]
    for _ in range(steps):
        obs, rew, done, infos = venv.step(_actions(rng, venv))
        out.append((obs, rew, done, [i.get("terminal_observation") for i in infos]))
    return out


def _same(a, b) -> bool:
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if a is None or b is None:
        return a is b
    return np.array_equal(np.asarray(a), np.asarray(b))


def test_shapes_dtypes_and_spaces():
    venv = make_vec_env(SHORT, 3)
    assert venv.num_envs == 3 * 6
    assert venv.observation_space.shape == (14,)
    assert venv.action_space.shape == (1,)
    venv.seed(0)
    obs = venv.reset()
    assert obs.shape == (18, 14) and obs.dtype == np.float32
    assert len(venv.reset_infos) == 18
    assert venv.reset_infos[0]["tracking_error"].shape == (2,)
    obs, rew, done, infos = venv.step(np.zeros((18, 1), np.float32))
    assert obs.shape == (18, 14) and obs.dtype == np.float32
    assert rew.shape == (18,) and rew.dtype == np.float32
    assert done.shape == (18,) and done.dtype == bool
    assert isinstance(infos, list) and len(infos) == 18
    for info in infos:
        assert info["tracking_error"].shape == (2,)
        assert np.isfinite(float(info["applied_input"]))
    assert all(venv.observation_space.contains(o) for o in obs)


def test_agent_ordering_matches_independent_parallel_envs():
    """Slot k is follower k % N + 1 of platoon k // N; platoon b of run seed r is
    ParallelEnv(training_seeds(r, B)[b]) = ParallelEnv(r * 2**20 + b)."""
    options = EnvOptions(scenario="random", action_repeat=3, horizon=0.12)  # 4 steps
    venv = make_vec_env(options, 3)
    assert venv.slot_agents[:7] == [(0, f"follower_{i}") for i in range(1, 7)] + [(1, "follower_1")]
    refs = [options.parallel_env() for _ in range(3)]
    seed = 40
    venv.seed(seed)
    obs = venv.reset()
    ref_obs = [env.reset(seed=seed * 2**20 + b)[0] for b, env in enumerate(refs)]
    rng = np.random.default_rng(1)
    for step in range(10):  # crosses two auto-resets
        for k, (b, agent) in enumerate(venv.slot_agents):
            np.testing.assert_array_equal(obs[k], ref_obs[b][agent], err_msg=f"step {step} {k}")
        actions = _actions(rng, venv)
        obs, rew, done, infos = venv.step(actions)
        for b, env in enumerate(refs):
            agents = env.agents
            ref_obs[b], ref_rew, term, trunc, ref_infos = env.step(
                {a: actions[b * 6 + i] for i, a in enumerate(agents)}
            )
            for i, a in enumerate(agents):
                k = b * 6 + i
                assert rew[k] == np.float32(ref_rew[a])
                np.testing.assert_array_equal(
                    infos[k]["tracking_error"], ref_infos[a]["tracking_error"]
                )
                assert done[k] == (term[a] or trunc[a])
                if done[k]:
                    np.testing.assert_array_equal(infos[k]["terminal_observation"], ref_obs[b][a])
            if not env.agents:
                ref_obs[b], _ = env.reset()


def test_auto_reset_on_truncation():
    venv = make_vec_env(SHORT, 2)
    venv.seed(3)
    first = venv.reset()
    for step in range(6):
        obs, _, done, infos = venv.step(np.zeros((12, 1), np.float32))
        assert done.all() == (step == 5) and done.any() == (step == 5)
    assert all(info["TimeLimit.truncated"] for info in infos)
    terminal = np.stack([info["terminal_observation"] for info in infos])
    assert not np.array_equal(terminal, obs)
    # 'paper' is a fixed scenario: the new episode starts where the first did.
    np.testing.assert_array_equal(obs, first)
    obs, _, done, infos = venv.step(np.zeros((12, 1), np.float32))
    assert not done.any() and "terminal_observation" not in infos[0]


def test_auto_reset_on_divergence_is_a_termination():
    options = EnvOptions(scenario="paper", action_repeat=5, horizon=40.0)
    venv = make_vec_env(options, 2, divergence_bound=3.0)
    venv.seed(0)
    venv.reset()
    for _ in range(400):
        obs, _, done, infos = venv.step(np.ones((12, 1), np.float32))
        if done.any():
            break
    assert done.any()
    n = venv.n_followers
    for b in range(2):
        block = done[b * n : (b + 1) * n]
        assert block.all() or not block.any()  # a platoon ends all its followers at once
    k = int(np.flatnonzero(done)[0])
    assert infos[k]["TimeLimit.truncated"] is False
    assert np.abs(infos[k]["terminal_observation"][:2]).max() > 0.0
    assert np.isfinite(obs).all()
    assert venv.observation_space.contains(infos[k]["terminal_observation"])


def test_seeding_same_seed_same_rollout():
    options = EnvOptions(scenario="random", action_repeat=4, horizon=0.2)  # 5 steps
    venv = make_vec_env(options, 2)
    a = _rollout(venv, seed=7, steps=12)
    b = _rollout(venv, seed=7, steps=12)
    c = _rollout(make_vec_env(options, 2), seed=7, steps=12)
    d = _rollout(venv, seed=8, steps=12)
    assert _same(a, b) and _same(a, c)
    assert not np.array_equal(a[0], d[0])


def test_seed_returns_platoon_seeds_per_slot():
    venv = make_vec_env(SHORT, 3)
    seeds = venv.seed(100)
    first = 100 * 2**20  # run 100's block of platoon seeds
    assert seeds == [first] * 6 + [first + 1] * 6 + [first + 2] * 6
    venv.reset()
    assert venv._seeds == [None] * 18  # used once, as SB3's VecEnvs do


def _one_follower_scenario() -> ScenarioConfig:
    rows = slice(0, 2)
    table = VehicleTable(
        a1=PAPER_TABLE.a1[rows],
        a2=PAPER_TABLE.a2[rows],
        b1=PAPER_TABLE.b1[rows],
        x0=PAPER_TABLE.x0[rows],
    )
    return ScenarioConfig(name="one", vehicles=table, coefficients=((0.5, 0.3),))


def test_matches_sb3_dummy_vec_env_semantics():
    """With one follower per platoon a slot is a platoon: the adapter must then behave exactly
    like SB3's own DummyVecEnv over the single-agent view (obs, rewards, dones, resets,
    terminal_observation, TimeLimit.truncated, seeding)."""
    scenario = _one_follower_scenario()
    kwargs = {"scenario": scenario, "action_repeat": 5, "horizon": 0.25, "divergence_bound": 5.0}
    ours = PlatoonVecEnv(PlatoonVectorEnv(3, **kwargs))
    theirs = DummyVecEnv([lambda: PlatoonCentralizedEnv(**kwargs) for _ in range(3)])
    ours.seed(5)
    theirs.seed(5)
    np.testing.assert_array_equal(ours.reset(), theirs.reset())
    rng = np.random.default_rng(0)
    n_done = 0
    for _ in range(40):
        actions = rng.uniform(-1, 1, size=(3, 1)).astype(np.float32) * 3  # out of range: clipped
        o1, r1, d1, i1 = ours.step(actions)
        o2, r2, d2, i2 = theirs.step(actions)
        np.testing.assert_array_equal(o1, o2)
        np.testing.assert_allclose(r1, r2, rtol=1e-6)
        np.testing.assert_array_equal(d1, d2)
        for a, b in zip(i1, i2):
            assert ("terminal_observation" in a) == ("terminal_observation" in b)
            if "terminal_observation" in b:
                np.testing.assert_array_equal(a["terminal_observation"], b["terminal_observation"])
                assert a["TimeLimit.truncated"] == b["TimeLimit.truncated"]
        n_done += int(d1.sum())
    assert n_done > 0


def test_sb3_wrappers_and_algorithms_run_with_seed():
    """VecMonitor, VecNormalize, VecCheckNan and PPO/SAC(seed=...) (SuperSuit fails here)."""
    from stable_baselines3 import PPO, SAC

    venv = make_vec_env(SHORT, 2)
    env = VecCheckNan(VecNormalize(VecMonitor(venv)), raise_exception=True)
    model = PPO("MlpPolicy", env, seed=3, n_steps=8, batch_size=48, n_epochs=1, device="cpu")
    model.learn(200)
    assert model.num_timesteps >= 200
    infos = model.ep_info_buffer
    assert len(infos) > 0 and np.isfinite([i["r"] for i in infos]).all()
    model = SAC("MlpPolicy", env, seed=3, learning_starts=24, batch_size=16, device="cpu")
    model.learn(120)


def test_ppo_with_same_seed_is_reproducible():
    from stable_baselines3 import PPO

    def train():
        env = VecNormalize(VecMonitor(make_vec_env(SHORT, 2)))
        model = PPO("MlpPolicy", env, seed=11, n_steps=8, batch_size=48, n_epochs=1, device="cpu")
        model.learn(192)
        return np.concatenate([p.detach().numpy().ravel() for p in model.policy.parameters()])

    np.testing.assert_array_equal(train(), train())


def test_attribute_access_per_slot():
    """Every slot's env is the one batched env: attributes read per slot, set once."""
    venv = make_vec_env(SHORT, 2)
    assert venv.get_attr("max_cycles") == [6] * 12
    assert venv.get_attr("render_mode", indices=[0, 7]) == [None, None]
    venv.set_attr("max_cycles", 3, indices=[7])
    assert venv.get_attr("max_cycles") == [3] * 12
    calls = venv.env_method("vehicle_states", indices=[0, 1, 6])
    assert len(calls) == 3 and calls[0] is calls[1] is calls[2]  # one call for all slots
    assert calls[0].shape == (2, 7, 2)
    assert venv.env_is_wrapped(VecMonitor) == [False] * 12


def test_varying_platoon_size_is_a_value_error():
    with pytest.raises(ValueError, match="fixed size"):
        venv = make_vec_env(EnvOptions(scenario="random-size", horizon=1.0), 4)
        venv.seed(0)
        venv.reset()


def test_bad_arguments_are_value_errors():
    with pytest.raises(ValueError, match="n_platoons"):
        make_vec_env(SHORT, 0)
    venv = make_vec_env(SHORT, 1)
    venv.seed(0)
    venv.reset()
    with pytest.raises(ValueError, match="not finite"):
        venv.step(np.full((6, 1), np.nan, np.float32))
