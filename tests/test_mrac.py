"""The in-env MRAC baseline: contract, locality, batching, and synchronization at dt = 0.01 s."""

from __future__ import annotations

import copy

import numpy as np
import pytest
from scipy.linalg import expm

from baselines.mrac import (
    PAPER_GAINS,
    MRACConfig,
    MRACPolicy,
    draw_nn_weights,
    ideal_gains,
    lyapunov_matrix,
    slot_table,
)
from platoon_env import platoon_v0
from platoon_env.graph import CommunicationGraph
from platoon_env.metrics import final_error
from platoon_env.recording import record_episode, record_seeds
from platoon_env.scenarios import make_scenario
from platoon_env.vector_env import PlatoonVectorEnv

A0 = np.array([[0.0, 1.0], [-0.25, -0.5]])


def run_batch(scenario, seeds, config=None, horizon=40.0, dt=0.01, policy_seed=0, **overrides):
    sc = make_scenario(scenario, **overrides)
    policy = MRACPolicy(config, seed=0)
    tr = record_seeds(sc, seeds, policy, policy_seed, control_period=dt, horizon=horizon)
    return tr, policy


def final(tr):
    with np.errstate(invalid="ignore"):
        err = np.nanmax(final_error(tr.time, tr.tracking_error, 5.0), axis=-1)
    return np.where(tr.diverged, np.inf, err)


def test_lyapunov_matrix_is_the_papers():
    p = lyapunov_matrix((100.0, 1.0), -0.25, -0.5)
    np.testing.assert_allclose(p, [[200.25, 200.0], [200.0, 401.0]], rtol=1e-12)
    np.testing.assert_allclose(p @ A0 + A0.T @ p, -np.diag([100.0, 1.0]), atol=1e-9)
    with pytest.raises(ValueError, match="Hurwitz"):
        lyapunov_matrix((1.0, 1.0), 0.25, -0.5)


@pytest.mark.parametrize(
    "bad",
    [{"gamma": 0.0}, {"gamma": float("nan")}, {"q": (1.0,)}, {"q": (1.0, -1.0)}, {"hidden": 0}],
)
def test_config_rejects_bad_values(bad):
    with pytest.raises(ValueError):
        MRACConfig(**bad)
    with pytest.raises(ValueError, match="unknown"):
        MRACConfig().replace(gama=1.0)


def test_effective_gain_is_capped_by_the_period():
    cfg = MRACConfig()
    assert cfg.effective_gamma(0.01) == 0.5
    assert cfg.effective_gamma(0.05) == pytest.approx(0.1)
    assert PAPER_GAINS.effective_gamma(0.05) == 10.0


def test_act_contract_and_errors():
    env = platoon_v0.parallel_env(scenario="paper")
    obs, _ = env.reset(seed=0)
    policy = MRACPolicy()
    stacked = np.stack(list(obs.values()))[None]
    with pytest.raises(ValueError, match="before reset"):
        policy.act(stacked)
    policy.reset(env, seed=0)
    actions = policy.act(stacked)
    assert actions.shape == (1, 6, 1) and actions.dtype == np.float32
    assert np.all(np.abs(actions) <= 1.0)
    with pytest.raises(ValueError, match="reset it with the env"):
        policy.act(stacked[:, :3])
    out = policy(obs)  # the PettingZoo dict form
    assert set(out) == set(env.agents) and out["follower_1"].shape == (1,)


def test_nn_weights_come_from_the_seed():
    env = platoon_v0.parallel_env(scenario="paper")
    env.reset(seed=0)
    a, b, c = MRACPolicy(), MRACPolicy(), MRACPolicy()
    a.reset(env, seed=3)
    b.reset(env, seed=3)
    c.reset(env, seed=4)
    theta, w = draw_nn_weights(np.random.default_rng(3), 1, 6, 5, 0.3)
    np.testing.assert_array_equal(a.gains()["theta"], theta)
    np.testing.assert_array_equal(a.gains()["W"], w)
    np.testing.assert_array_equal(a.gains()["W"], b.gains()["W"])
    assert not np.array_equal(a.gains()["W"], c.gains()["W"])
    assert np.abs(w).max() <= 0.3
    for name in ("k_m", "k_r", "uhat", "k_e"):
        assert not a.gains()[name].any()  # matching gains start at zero


def test_each_agent_uses_only_its_own_observation():
    """Agent i's action depends on row i of the observation only (and on its own state)."""
    env = platoon_v0.parallel_env(scenario="paper-dag")
    obs, _ = env.reset(seed=0)
    policy = MRACPolicy()
    policy.reset(env, seed=0)
    assert not policy.privileged
    agents = list(env.agents)
    for _ in range(50):  # a few steps, so that the adaptive states are not trivial
        obs, *_ = env.step(policy(obs))
    stacked = np.stack([obs[a] for a in agents])[None]
    base = copy.deepcopy(policy).act(stacked)
    for j in range(len(agents)):
        perturbed = stacked.copy()
        perturbed[0, j] += 0.1
        act = copy.deepcopy(policy).act(perturbed)
        others = [i for i in range(len(agents)) if i != j]
        np.testing.assert_array_equal(act[0, others], base[0, others])
        assert act[0, j, 0] != base[0, j, 0]


def test_slot_table_treats_the_leader_as_a_neighbour():
    g = CommunicationGraph.named("two_predecessor", 4)
    table = slot_table(g, 2)
    # Vehicle 1 has only the leader: Proposition 1 (own state in the leader slot).
    np.testing.assert_array_equal(table["prop1"], [True, False, False, False])
    assert table["node"][0, -1] == 1
    # Vehicle 2 hears the leader and vehicle 1: a Theorem-1 agent with the leader as j = 0.
    assert table["weight"][1].tolist() == [1.0, 0.0, 1.0] and table["node"][1, -1] == 0
    np.testing.assert_array_equal(table["degree"], [1, 2, 2, 2])


@pytest.mark.parametrize("scenario", ["paper", "paper-estimation"])
def test_synchronizes_the_paper_scenarios(scenario):
    tr, _ = run_batch(scenario, [0])
    assert not tr.diverged[0]
    assert final(tr)[0] < 2e-2


@pytest.mark.parametrize(
    "scenario, overrides",
    [("paper-comm-loss", {}), ("paper-dag", {}), ("paper", {"graph": "two_predecessor"})],
)
def test_synchronizes_other_graphs_and_losses(scenario, overrides):
    tr, _ = run_batch(scenario, [0], **overrides)
    assert final(tr)[0] < 2e-2


@pytest.mark.parametrize("communicated", [True, False])
def test_random_scenarios_mostly_synchronize(communicated):
    """CI version of the 100-seed check of scripts/baseline_checks.py (20 seeds)."""
    tr, _ = run_batch("random", np.arange(20), inputs_communicated=communicated)
    err = final(tr)
    assert not tr.diverged.any()
    assert np.mean(err < 2e-2) >= 0.9, err


def test_batch_equals_single_platoons():
    """Per-platoon graphs in one batch: each platoon follows its single-platoon trajectory."""
    seeds = [1, 2, 3, 4]
    tr, _ = run_batch("random", seeds, horizon=3.0, policy_seed=seeds)
    graphs = {g.adjacency.tobytes() for g in tr.graphs}
    assert len(graphs) > 1  # really different graphs in the batch
    for k, s in enumerate(seeds):
        single, _ = run_batch("random", [s], horizon=3.0, policy_seed=s)
        np.testing.assert_allclose(tr.states[k], single.states[0], rtol=1e-10, atol=1e-10)


def test_partial_reset_restarts_one_platoon():
    venv = PlatoonVectorEnv(2, scenario="random")
    obs, _ = venv.reset(seed=[7, 7])
    policy = MRACPolicy()
    venv.reset_policy(policy, seed=11)
    for _ in range(100):
        obs = venv.step(policy.act(obs))[0]
    obs, _ = venv.reset(seed=[None, 7], options={"reset_mask": np.array([False, True])})
    venv.reset_policy(policy, np.array([False, True]), seed=11)
    fresh = PlatoonVectorEnv(1, scenario="random")
    fresh_obs, _ = fresh.reset(seed=7)
    fresh_policy = MRACPolicy()
    fresh.reset_policy(fresh_policy, seed=11)
    for _ in range(100):
        obs = venv.step(policy.act(obs))[0]
        fresh_obs = fresh.step(fresh_policy.act(fresh_obs))[0]
    states = venv.vehicle_states()
    np.testing.assert_allclose(states[1], fresh.vehicle_states()[0], rtol=1e-10, atol=1e-10)
    assert not np.allclose(states[0], states[1])


def test_lost_input_falls_back_to_its_estimator_without_a_jump():
    env = platoon_v0.parallel_env(scenario="paper-comm-loss")
    obs, _ = env.reset(seed=0)
    policy = MRACPolicy()
    policy.reset(env, seed=0)
    agents = list(env.agents)
    seen_loss = seen_received = False
    for _ in range(300):
        stacked = np.stack([obs[a] for a in agents])[None]
        actions = policy.act(stacked)
        parts = env.split_observation(stacked[0])
        received = parts["input_received"][:, 0] > 0.5  # slot 0: the predecessor
        g = policy.gains()
        # While u_j arrives, the estimator holds the term it would replace, k_rij u_j.
        expected = g["k_r"][0, received, 0] * parts["neighbor_input"][received, 0]
        np.testing.assert_allclose(g["uhat"][0, received, 0], expected, rtol=1e-6, atol=1e-9)
        seen_received |= received[1:].any()
        seen_loss |= (~received[1:]).any()
        obs, *_ = env.step(dict(zip(agents, actions[0])))
    assert seen_loss and seen_received


class FixedGains(MRACPolicy):
    """The MRAC law with its gains set (after every reset) to given values."""

    def __init__(self, gains, **config):
        super().__init__(**config)
        self.fixed = {k: np.asarray(v)[None] for k, v in gains.items()}

    def reset(self, env, seed=None):
        super().reset(env, seed)
        self.set_gains(**self.fixed)


def test_ideal_gains_follow_the_reference_model():
    """Gains fixed at their matching values, no uncertainty: e_i(t) ~ expm(A_0 t) e_i(0)."""
    errors = []
    for dt in (0.01, 0.005):
        env = platoon_v0.parallel_env(
            scenario="paper", uncertainty="none", horizon=20.0, control_period=dt
        )
        env.reset(seed=0)
        gains = ideal_gains(env.plant, env.graph, env.scenario.neighbor_slots)
        tr = record_episode(env, FixedGains(gains, adapt=False, neural_network=False), seed=0)
        e = tr.sync_error[0]
        pred = np.einsum("tij,nj->tni", expm(A0[None] * tr.time[:, None, None]), e[0])
        errors.append(np.abs(e - pred).max(axis=(0, 2)))
    # Vehicle 1 (Proposition 1) is exact up to the zero-order hold; the others carry the
    # neighbours' inputs of the previous period. All first order in dt.
    assert errors[0][0] < 0.02 * np.abs(tr.sync_error[0, 0, 0]).max()
    assert errors[0].max() < 0.1
    assert np.all(errors[1] < 0.6 * errors[0])


def test_paper_gains_fail_at_the_env_period():
    """docs/model.md, measured facts: the literal gains as a sampled-data controller at
    dt = 0.01 s diverge with communicated inputs and do not synchronize with estimated ones."""
    tr, _ = run_batch("paper", [0], config=PAPER_GAINS, horizon=20.0)
    assert tr.diverged[0]
    tr, _ = run_batch("paper-estimation", [0], config=PAPER_GAINS, horizon=40.0)
    assert not tr.diverged[0] and final(tr)[0] > 0.1


def test_policy_survives_copy_and_pickle():
    import pickle

    env = platoon_v0.parallel_env(scenario="paper")
    obs, _ = env.reset(seed=0)
    policy = MRACPolicy()
    policy.reset(env, seed=0)
    for _ in range(20):
        obs, *_ = env.step(policy(obs))
    stacked = np.stack(list(obs.values()))[None]
    clones = [copy.deepcopy(policy), pickle.loads(pickle.dumps(policy))]
    expected = policy.act(stacked)
    for clone in clones:
        np.testing.assert_array_equal(clone.act(stacked), expected)


def _closed_loop(policy, env, steps):
    """Actions (steps, B, N, 1) and final gains of ``policy`` driving the batched ``env``, with a
    partial reset of platoons 1 and 3 half-way."""
    obs, _ = env.reset(seed=0)
    env.reset_policy(policy)
    actions = []
    for t in range(steps):
        if t == steps // 2:
            mask = np.isin(np.arange(env.num_envs), [1, 3])
            obs, _ = env.reset(options={"reset_mask": mask})
            env.reset_policy(policy, mask)
        a = policy.act(obs)
        actions.append(a)
        obs, _, _, _, info = env.step(a)
        if info["reset_mask"].any():
            env.reset_policy(policy, info["reset_mask"])
    return np.stack(actions), policy.gains()


@pytest.mark.parametrize("scenario", ["random", "paper-comm-loss"])
def test_column_blocks_leave_results_bitwise_unchanged(scenario):
    """``act`` steps the agents in column blocks of about ``block_agents``: blocks of 2, 4 and 5
    columns (the last one partly empty) give the one-block result bit for bit."""
    from platoon_env.vector_env import PlatoonVectorEnv

    ref_actions, ref_gains = _closed_loop(MRACPolicy(), PlatoonVectorEnv(7, scenario=scenario), 80)
    for block in (1, 4, 5):
        policy = MRACPolicy()
        policy.block_agents = block
        actions, gains = _closed_loop(policy, PlatoonVectorEnv(7, scenario=scenario), 80)
        assert policy._blocks[0] > 1  # several blocks
        assert actions.tobytes() == ref_actions.tobytes(), block
        for name, value in ref_gains.items():
            assert gains[name].tobytes() == value.tobytes(), (block, name)


def test_one_follower_alone_acts_as_in_a_batch():
    """B = N = 1 (one agent, one padding column) acts bit for bit as the same agent in a batch."""
    from platoon_env.vector_env import PlatoonVectorEnv

    env = PlatoonVectorEnv(3, scenario=make_scenario("random", n_followers=(1, 1)))
    obs, _ = env.reset(seed=0)
    seeds = [5, 6, 7]
    policy = MRACPolicy()
    env.reset_policy(policy, seed=seeds)
    singles = [MRACPolicy() for _ in seeds]
    for k, single in enumerate(singles):
        single.reset_platoons(env.known_parameters[k], seed=seeds[k])
    for t in range(150):
        actions = policy.act(obs)
        for k, single in enumerate(singles):
            assert single.act(obs[k : k + 1]).tobytes() == actions[k : k + 1].tobytes(), (t, k)
        np.testing.assert_array_equal(singles[0].input(), policy.input()[:1])
        obs, _, _, _, info = env.step(actions)
        assert not info["reset_mask"].any()


def test_block_size_must_be_a_positive_integer():
    env = platoon_v0.parallel_env(scenario="paper")
    env.reset(seed=0)
    policy = MRACPolicy()
    policy.block_agents = 0
    with pytest.raises(ValueError, match="block_agents"):
        policy.reset(env)


# -- cases a mutation run of baselines/mrac.py showed untested (docs/security.md) ---------------


def test_nn_weights_have_their_shapes_and_differ_per_entry():
    theta, w = draw_nn_weights(np.random.default_rng(0), 2, 3, 4, 0.3)
    assert theta.shape == (2, 3, 5) and w.shape == (2, 3, 3, 4)
    assert np.unique(theta).size == theta.size and np.unique(w).size == w.size


def test_gain_bounds_and_hidden_size_limits():
    from baselines.mrac import GainBounds

    for field in ("k_m", "k_e"):
        with pytest.raises(ValueError, match=f"GainBounds.{field} must be two finite numbers > 0"):
            GainBounds(**{field: (0.0, 1.0)})
    assert MRACConfig(hidden=1).hidden == 1  # one hidden neuron is a network
    with pytest.raises(ValueError, match="hidden"):
        MRACConfig(hidden=0)


def test_the_first_action_uses_the_initial_gains():
    """t = 0: the laws start adapting from the first sampled error on (for every variant)."""
    for config in (MRACConfig(), MRACConfig(sigma_mod=0.5)):
        env = PlatoonVectorEnv(2, scenario="paper")
        obs, _ = env.reset(seed=0)
        policy = MRACPolicy(config)
        policy.reset(env, seed=0)
        initial = policy.gains()
        policy.act(obs)
        after_first = policy.gains()
        for name, value in initial.items():
            np.testing.assert_array_equal(after_first[name], value, err_msg=name)
        obs, *_ = env.step(policy.act(obs) * 0)
        policy.act(obs)
        assert not np.array_equal(policy.gains()["k_m"], initial["k_m"])


def test_a_follower_without_in_neighbour_is_named():
    env = PlatoonVectorEnv(2, scenario="paper")
    obs, _ = env.reset(seed=0)
    policy = MRACPolicy()
    policy.reset(env)
    layout = env.layout
    cut = obs.copy()
    cut[1, 2, layout.index("leader_weight")] = 0.0
    for k in range(layout.slots):
        cut[1, 2, layout.slot_index(k, "neighbor_weight")] = 0.0
    with pytest.raises(ValueError, match="follower 3 of platoon 1 has no in-neighbour"):
        policy.act(cut)


def test_set_gains_and_state_loading_errors():
    from baselines.lag_aware import LagAwareMRACPolicy

    env = PlatoonVectorEnv(3, scenario="paper", actuator_lag=0.05)
    obs, _ = env.reset(seed=0)
    policy = MRACPolicy()
    with pytest.raises(ValueError, match="set_gains needs a reset policy"):
        policy.set_gains(k_e=1.0)
    with pytest.raises(
        ValueError, match=r"^reset the policy on its env before loading a state into it$"
    ):
        policy.load_state_dict({"arrays": {}, "meta": {}})
    policy.reset(env)
    policy.set_gains(index=[1], k_e=2.0)
    k_e = policy.gains()["k_e"]
    assert (k_e[1] == 2.0).all() and not k_e[[0, 2]].any()
    with pytest.raises(ValueError, match=r"unknown gain 'k_x'; choose from \[.*'W'\]"):
        policy.set_gains(k_x=1.0)
    with pytest.raises(ValueError, match="state must be a dict"):
        policy.load_state_dict({"arrays": {}})
    lag_aware = LagAwareMRACPolicy()
    lag_aware.reset(env)
    lag_aware.act(obs)
    with pytest.raises(ValueError, match="another policy"):
        policy.load_state_dict(lag_aware.state_dict())


def test_a_partial_reset_leaves_the_other_platoons_bitwise_alone():
    def run(reset_at: int | None) -> np.ndarray:
        env = PlatoonVectorEnv(2, scenario="random")
        obs, _ = env.reset(seed=[3, 4])
        policy = MRACPolicy()
        env.reset_policy(policy, seed=5)
        actions = []
        for step in range(60):
            if step == reset_at:
                mask = np.array([True, False])
                obs, _ = env.reset(seed=[9, None], options={"reset_mask": mask})
                env.reset_policy(policy, mask, seed=[6])
            a = policy.act(obs)
            actions.append(a[1])
            obs = env.step(a)[0]
        return np.stack(actions)

    assert run(30).tobytes() == run(None).tobytes()


def test_platoons_of_drawn_sizes_get_weights_for_their_followers():
    env = PlatoonVectorEnv(3, scenario="random-size")
    obs, _ = env.reset(seed=[0, 1, 2])
    policy = MRACPolicy(seed=8)
    policy.reset(env)
    active = env.known_parameters.active_followers
    assert not active.all()  # some platoon is smaller than the padding
    rng = np.random.default_rng(8)
    gains = policy.gains()
    for b in range(3):
        size = int(active[b].sum())
        theta, w = draw_nn_weights(rng, 1, size, policy.config.hidden, policy.config.init_scale)
        np.testing.assert_array_equal(gains["theta"][b, :size], theta[0])
        np.testing.assert_array_equal(gains["W"][b, :size], w[0])
        assert not gains["W"][b, size:].any()
    assert np.isfinite(policy.act(obs)).all()
