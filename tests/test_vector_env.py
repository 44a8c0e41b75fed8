"""The batched env against B ParallelEnvs, bitwise, and its Gymnasium-vector API.

* Platoon ``b`` of ``PlatoonVectorEnv(B).reset(seed=s)`` is ``ParallelEnv.reset(seed=s+b)``:
  observations, rewards, terminations, truncations, tracking errors, final observations and
  reset masks are bitwise equal for the same actions, across auto-resets (short horizons, and
  divergence with large actions), for several B, fixed and randomized scenarios, communication
  losses, and both auto-reset modes.
* The engine's large-batch forms equal its small-batch forms bitwise on what the env tests do not
  reach: other uncertainty families, a time-varying reference, sub-steps, action repeat, and
  the read-outs.
* float32 stays within a measured tolerance of float64 over 40 s closed-loop episodes.
* The batched MRAC closed loop reproduces the single-env baseline run, per-platoon policy resets
  included.
"""

from __future__ import annotations

import json
import pickle
import re
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
from gymnasium.error import ResetNeeded
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode

from baselines import make_policy
from platoon_env import platoon_v0
from platoon_env.config import EnvConfig
from platoon_env.engine import PlatoonEngine
from platoon_env.graph import CommunicationGraph
from platoon_env.parameters import PlantParameters
from platoon_env.scenarios import PlatoonInstance, make_scenario
from platoon_env.vector_env import PlatoonVectorEnv


def _joint(obs_dict: dict, n: int | None = None) -> np.ndarray:
    """A dict's values stacked, zero-padded to ``n`` rows (a batch pads smaller platoons)."""
    x = np.stack(list(obs_dict.values()))
    if n is None or n == x.shape[0]:
        return x
    return np.concatenate([x, np.zeros((n - x.shape[0], *x.shape[1:]), x.dtype)])


def _bitwise(a: np.ndarray, b: np.ndarray, what: str) -> None:
    a, b = np.asarray(a), np.asarray(b)
    assert a.shape == b.shape, f"{what}: shape {a.shape} != {b.shape}"
    assert a.tobytes() == b.tobytes(), f"{what}: {np.count_nonzero(a != b)} entries differ"


def compare_with_parallel_envs(
    b: int, scenario: str, steps: int, scale: float, mode: str = "SameStep", **kwargs
) -> dict[str, int]:
    """Step ``b`` platoons together and ``b`` ParallelEnvs with the same seeds and actions;
    assert bitwise equality of everything; return how many episodes ended and how."""
    seed = 11
    venv = PlatoonVectorEnv(b, scenario=scenario, autoreset_mode=mode, **kwargs)
    envs = [platoon_v0.parallel_env(scenario=scenario, **kwargs) for _ in range(b)]
    obs, info = venv.reset(seed=seed)
    n = venv.n_agents
    for k, env in enumerate(envs):
        o, i = env.reset(seed=seed + k)
        _bitwise(obs[k], _joint(o, n), f"reset obs {k}")
        error = np.stack([x["tracking_error"] for x in i.values()])
        _bitwise(info["tracking_error"][k], _joint(dict(enumerate(error)), n), "")
    rng = np.random.default_rng(5)
    counts = {"terminated": 0, "truncated": 0}
    pending = [False] * b
    for t in range(steps):
        actions = rng.uniform(-scale, scale, size=(b, n, 1)).astype(np.float32)
        obs, rewards, term, trunc, info = venv.step(actions)
        assert obs.dtype == np.float32 and obs.flags.c_contiguous
        for k, env in enumerate(envs):
            where = f"step {t}, platoon {k}"
            if pending[k]:  # NEXT_STEP: this step resets platoon k, its action is ignored
                o, i = env.reset()
                pending[k] = False
                _bitwise(obs[k], _joint(o, n), f"{where}: next-step reset obs")
                assert info["reset_mask"][k] and not term[k] and not trunc[k]
                assert (rewards[k] == 0).all()
                continue
            o, r, te, tr, i = env.step({a: actions[k, j] for j, a in enumerate(env.agents)})
            _bitwise(rewards[k], _joint(dict(enumerate(r.values())), n), f"{where}: rewards")
            assert term[k] == te["follower_1"] and trunc[k] == tr["follower_1"], where
            error = _joint(dict(enumerate(x["tracking_error"] for x in i.values())), n)
            applied = np.array([x["applied_input"] for x in i.values()])
            _bitwise(info["applied_input"][k], _joint(dict(enumerate(applied)), n), where)
            ended = te["follower_1"] or tr["follower_1"]
            if ended:
                counts["terminated" if te["follower_1"] else "truncated"] += 1
            if ended and mode == "SameStep":
                assert info["_final_obs"][k] and info["reset_mask"][k], where
                _bitwise(info["final_obs"][k], _joint(o, n), f"{where}: final obs")
                _bitwise(info["final_info"]["tracking_error"][k], error, f"{where}: final error")
                o, i = env.reset()  # the auto-reset: no seed, the platoon's generator goes on
                _bitwise(obs[k], _joint(o, n), f"{where}: first obs of the next episode")
                error = _joint(dict(enumerate(x["tracking_error"] for x in i.values())), n)
            else:
                assert not info["reset_mask"][k], where
                _bitwise(obs[k], _joint(o, n), f"{where}: obs")
                pending[k] = ended and mode == "NextStep"
            _bitwise(info["tracking_error"][k], error, f"{where}: tracking error")
            if venv.variable_size:  # the followers of the episode the returned obs belongs to
                followers = len(env.agents) if env.agents else len(o)
                assert info["active"][k].sum() == followers, where
    return counts


@pytest.mark.parametrize(
    ("b", "scenario", "steps", "scale", "kwargs"),
    [
        (1, "paper", 60, 0.05, {"max_cycles": 25}),
        (3, "paper", 80, 0.05, {"max_cycles": 30}),
        (8, "random", 90, 1.0, {"max_cycles": 40, "divergence_bound": 3.0}),
        (3, "paper-comm-loss", 120, 1.0, {"max_cycles": 50, "divergence_bound": 5.0}),
        (4, "paper-dag", 60, 1.0, {"divergence_bound": 2.0}),
        (5, "random", 60, 1.0, {"comm_loss_prob": 0.4, "inputs_communicated": False}),
        (6, "random-size", 120, 1.0, {"max_cycles": 30, "divergence_bound": 3.0}),
        (4, "random-size", 60, 1.0, {"comm_loss_prob": 0.3, "max_cycles": 20}),
    ],
)
def test_platoons_equal_parallel_envs_bitwise(b, scenario, steps, scale, kwargs):
    counts = compare_with_parallel_envs(b, scenario, steps, scale, **kwargs)
    if "max_cycles" in kwargs:
        assert counts["truncated"] > 0, counts  # the auto-reset boundary was crossed
    if "divergence_bound" in kwargs:
        assert counts["terminated"] > 0, counts


def test_next_step_autoreset_equals_parallel_envs():
    counts = compare_with_parallel_envs(
        5, "random", 80, 1.0, mode="NextStep", max_cycles=20, divergence_bound=3.0
    )
    assert counts["terminated"] > 0 and counts["truncated"] > 0, counts


def test_final_obs_rows_and_no_aliasing():
    """``final_obs`` is zero outside the platoons that ended, and an ``infos`` a caller keeps
    is never written again (the env reuses only buffers nobody holds)."""
    env = PlatoonVectorEnv(6, scenario="random", divergence_bound=2.0, max_cycles=15)
    env.reset(seed=3)
    rng = np.random.default_rng(0)
    kept = []
    for t in range(120):
        info = env.step(rng.uniform(-1, 1, size=(6, 6, 1)).astype(np.float32))[4]
        if "final_obs" in info:
            ended = info["_final_obs"]
            assert not info["final_obs"][~ended].any()
            assert not info["final_info"]["tracking_error"][~ended].any()
            assert np.isfinite(info["final_obs"][ended]).all()
            if t % 3 == 0:  # keep some, drop the others
                kept.append(
                    (info, info["final_obs"].copy(), info["final_info"]["tracking_error"].copy())
                )
    assert len(kept) > 5
    for info, obs, error in kept:
        _bitwise(info["final_obs"], obs, "a kept final_obs changed")
        _bitwise(info["final_info"]["tracking_error"], error, "a kept final error changed")


def test_divergence_to_overflow_keeps_rewards_finite_and_obs_in_space():
    """Inputs of 1e30 drive the state to 1e30 in 150 steps: the terminal cost (e^2 ~ 1e60) is
    floored at float32's lowest, as in the ParallelEnv."""
    kwargs = {"u_max": 1e30, "divergence_bound": 1e30, "effort_weight": 0.0}
    counts = compare_with_parallel_envs(3, "paper", 170, 1.0, **kwargs)
    assert counts["terminated"] > 0
    env = PlatoonVectorEnv(3, scenario="paper", **kwargs)
    env.reset(seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        for _ in range(60):
            obs, rewards, term, _, info = env.step(np.ones((3, 6, 1), dtype=np.float32))
            assert np.isfinite(rewards).all() and env.observation_space.contains(obs)
            if term.any():
                assert env.observation_space.contains(info["final_obs"])


# -- the engine ------------------------------------------------------------------------------
def _engines(sc, cfg, instances, keys, dtype, share_leader=None):
    """One engine of every platoon in the large-batch forms, and one small engine per
    platoon (the ParallelEnv's forms)."""
    wide = PlatoonEngine(
        sc, cfg, len(instances), dtype, kernel="chunked", share_leader=share_leader
    )
    wide.load_instances(
        np.arange(len(instances)), [i.plant for i in instances], [i.graph for i in instances], keys
    )
    singles = []
    for inst, key in zip(instances, keys):
        single = PlatoonEngine(sc, cfg, 1, dtype, kernel="stacked")
        single.load_instances(np.array([0]), [inst.plant], [inst.graph], np.array([key]))
        singles.append(single)
    return wide, singles


def _same_platoons(wide, singles, reward, diverged, t):
    obs = wide.observe()
    for k, single in enumerate(singles):
        r, d = single.advance(wide.last_input[k : k + 1])
        _bitwise(reward[k], r[0], f"reward {t} {k}")
        _bitwise(diverged[k], d[0], f"diverged {t} {k}")
        _bitwise(obs[k], single.observe()[0], f"obs {t} {k}")
        _bitwise(wide.sync_error()[k], single.sync_error()[0], "sync error")
        _bitwise(wide.tracking_error()[k], single.tracking_error()[0], "tracking error")
        _bitwise(wide.state[k], single.state[0], "state")
        _bitwise(wide.time[k], single.time[0], "time")


@pytest.mark.parametrize(
    ("scenario", "changes", "config", "dtype"),
    [
        ("paper", {"uncertainty": "friction"}, {"substeps": 2}, np.float64),
        ("paper", {"uncertainty": "none"}, {}, np.float64),
        ("random", {"reference": {"kind": "sine"}}, {"action_repeat": 3}, np.float64),
        ("random", {"reference": {"kind": "square"}, "comm_loss_prob": 0.3}, {}, np.float64),
        ("random", {}, {"action_repeat": 2}, np.float32),
        ("random-size", {}, {}, np.float64),
        (
            "paper",
            {"actuator_lag": 0.05, "reference": {"kind": "sine"}},
            {"substeps": 2},
            np.float64,
        ),
        ("random", {"actuator_lag": (0.05, 0.2)}, {}, np.float32),
    ],
)
def test_large_batch_forms_equal_small_batch_forms(scenario, changes, config, dtype):
    """The engine's two forms (chunked RK4 kernel, shared leader trajectory, long-loop
    read-outs; stacked kernel, leaders integrated, short loops) on what the env tests do not
    reach: other uncertainty families, a time-varying reference, sub-steps, action repeat,
    losses, platoons of drawn sizes, platoons replaced mid-run."""
    sc = make_scenario(scenario, **changes)
    cfg = EnvConfig(**config)
    rng = np.random.default_rng(2)
    instances = [sc.sample(rng) for _ in range(5)]
    keys = rng.integers(0, 2**63, dtype=np.uint64, size=5)
    wide, singles = _engines(sc, cfg, instances, keys, dtype)
    assert wide.plant.integrator.kernel == "chunked" and not wide.small_batch
    for t in range(60):
        u = (rng.uniform(-1, 1, size=(5, wide.n_followers)) * 10).astype(dtype)
        u *= wide.active  # the padding of a smaller platoon stays at rest
        if t == 30:  # replace two platoons mid-run, as an auto-reset does
            fresh = [sc.sample(rng) for _ in range(2)]
            wide.load_instances(
                np.array([1, 3]), [f.plant for f in fresh], [f.graph for f in fresh], keys[[1, 3]]
            )
            for k, inst in zip((1, 3), fresh):
                singles[k] = _engines(sc, cfg, [inst], keys[[k]], dtype)[1][0]
        reward, diverged = wide.advance(u)
        _same_platoons(wide, singles, reward, diverged, t)
    known, one = wide.known_parameters(), singles[2].known_parameters()
    _bitwise(known.b1[2], one.b1[0], "known b1")
    assert known.layout == one.layout and known.u_max == one.u_max


def _with(instance, leader_x0=None, graph=None):
    """A copy of a platoon with another leader initial state and/or graph."""
    plant = instance.plant
    x0 = np.array(plant.x0)
    if leader_x0 is not None:
        x0[0] = leader_x0
    return PlatoonInstance(
        PlantParameters(plant.a1, plant.a2, plant.b1, x0, plant.family, plant.coefficients),
        instance.graph if graph is None else graph,
    )


def test_large_batch_forms_mixed_leaders_and_weighted_graphs():
    """Platoons with different leaders (no shared leader trajectory), a weighted graph (no
    unit-weight shortcut), and a load that brings a different leader into the batch: still
    bitwise equal to the small-batch forms. An engine that shares one leader trajectory
    refuses a platoon of another leader."""
    sc = make_scenario("paper-dag")
    cfg = EnvConfig()
    base = sc.sample(np.random.default_rng(0))
    a = np.array(base.graph.adjacency)
    a[a > 0] = np.linspace(0.5, 2.0, np.count_nonzero(a))
    weighted = CommunicationGraph(a, base.graph.communicated)
    fresh = _with(base, leader_x0=(-1.0, 2.0), graph=weighted)
    keys = np.arange(3, dtype=np.uint64)
    for first, share in (
        ([base, _with(base, leader_x0=(0.5, 0.0)), _with(base, graph=weighted)], False),
        ([base, base, base], None),
    ):
        wide, singles = _engines(sc, cfg, list(first), keys, np.float64, share_leader=share)
        assert wide.share_leader == (share is None)
        assert wide.channel.all_unit == (share is None)  # the paths
        rng = np.random.default_rng(1)
        for t in range(40):
            if t == 20 and wide.share_leader:
                with pytest.raises(ValueError, match="share_leader=False"):
                    wide.load_instances(np.array([0]), [fresh.plant], [fresh.graph], keys[[0]])
                wide.load_instances(np.array([0]), [base.plant], [weighted], keys[[0]])
                assert not wide.channel.all_unit
                one = _with(base, graph=weighted)
                singles[0] = _engines(sc, cfg, [one], keys[[0]], np.float64)[1][0]
            elif t == 20:
                wide.load_instances(np.array([0]), [fresh.plant], [fresh.graph], keys[[0]])
                singles[0] = _engines(sc, cfg, [fresh], keys[[0]], np.float64, False)[1][0]
            reward, diverged = wide.advance(rng.uniform(-5, 5, size=(3, 6)))
            _same_platoons(wide, singles, reward, diverged, t)


def test_engine_pickles_mid_run():
    sc = make_scenario("random", comm_loss_prob=0.2)
    rng = np.random.default_rng(0)
    instances = [sc.sample(rng) for _ in range(3)]
    for kernel in ("stacked", "chunked"):
        engine = PlatoonEngine(sc, EnvConfig(), 3, kernel=kernel)
        engine.load_instances(
            np.arange(3),
            [i.plant for i in instances],
            [i.graph for i in instances],
            np.arange(3, dtype=np.uint64),
        )
        u = rng.uniform(-5, 5, size=(3, 6))
        engine.advance(u)
        copy = pickle.loads(pickle.dumps(engine))
        for _ in range(5):
            _bitwise(engine.advance(u)[0], copy.advance(u)[0], "reward after unpickling")
            _bitwise(engine.observe(), copy.observe(), "obs after unpickling")
            _bitwise(engine.state, copy.state, "state after unpickling")


@pytest.mark.parametrize(
    "changes",
    [
        {},
        {"inputs_communicated": False, "comm_loss_prob": 0.2},
        {"topologies": ("random",), "max_in_degree": 3},
        {"n_followers": 9, "topologies": ("chain", "random", "star")},
        {"n_followers": (2, 7)},
    ],
)
def test_platoon_b_is_the_scenario_sample_of_its_generator(changes):
    """Platoon ``b`` of ``reset(seed=s)`` is ``ScenarioConfig.sample`` of the generator
    ``seeding.np_random(s + b)`` after its loss key: the documented draws, one path."""
    scenario = make_scenario("random", **changes)
    env = PlatoonVectorEnv(4, scenario=scenario)
    env.reset(seed=30)
    plant, graphs = env.plant, env.graphs
    for b in range(4):
        rng, _ = seeding.np_random(30 + b)
        rng.integers(0, 2**63, dtype=np.uint64, size=1)
        inst = scenario.sample(rng)
        n = inst.plant.n_followers
        for name in ("a1", "a2", "b1", "x0", "coefficients"):
            got = np.asarray(getattr(plant, name))[b, : n + 1]
            _bitwise(got, np.asarray(getattr(inst.plant, name)), name)
        assert graphs[b] == inst.graph
        assert env.active_agents[b].sum() == n and env.active_agents[b, :n].all()


# -- float32 ---------------------------------------------------------------------------------
def _pd(obs: np.ndarray) -> np.ndarray:
    """A stabilizing local PD on the synchronization error (kp = 20, kd = 10)."""
    return np.clip(-(20.0 * obs[..., 3] + 10.0 * obs[..., 4]) / 50.0, -1, 1)[..., None]


#: float32 against float64, 40 s episodes of a stable closed loop (local PD), 16 platoons:
#: measured max |state difference| 3e-5 (states up to 4.6), observation 1.8e-4 (inputs up to
#: 50), reward per step 1.1e-7. Tested with some margin:
F32_STATE_TOL, F32_OBS_TOL, F32_REWARD_TOL = 1e-4, 1e-3, 1e-6


@pytest.mark.parametrize("scenario", ["paper", "random"])
def test_float32_within_tolerance_of_float64(scenario):
    envs = [PlatoonVectorEnv(16, scenario=scenario, dtype=d) for d in (np.float64, np.float32)]
    obs = [env.reset(seed=1)[0] for env in envs]
    assert envs[1].vehicle_states().dtype == np.float32
    for _ in range(envs[0].max_cycles):  # 4000 steps, 40 s
        out = [env.step(_pd(o).astype(np.float32)) for env, o in zip(envs, obs)]
        obs = [x[0] for x in out]
        assert out[1][1].dtype == np.float32
        states = [env.vehicle_states().astype(np.float64) for env in envs]
        assert np.abs(states[0] - states[1]).max() <= F32_STATE_TOL
        assert np.abs(obs[0].astype(np.float64) - obs[1]).max() <= F32_OBS_TOL
        assert np.abs(out[0][1] - out[1][1]).max() <= F32_REWARD_TOL
        assert not out[0][2].any() and not out[1][2].any()
    assert out[0][3].all()  # the whole horizon ran


# -- API -------------------------------------------------------------------------------------
def test_spaces_and_shapes():
    env = PlatoonVectorEnv(4, scenario="random")
    n, d = env.n_agents, env.layout.size
    assert env.single_observation_space.shape == (n, d)
    assert env.observation_space.shape == (4, n, d)
    assert env.single_action_space.shape == (n, 1)
    assert env.action_space.shape == (4, n, 1)
    assert env.single_agent_observation_space.shape == (d,)
    assert env.metadata["autoreset_mode"] is AutoresetMode.SAME_STEP
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs) and info["reset_mask"].all()
    env.action_space.seed(0)
    for _ in range(20):
        obs, rewards, term, trunc, info = env.step(env.action_space.sample())
        assert env.observation_space.contains(obs)
        assert rewards.shape == (4, n) and rewards.dtype == np.float64
        assert term.shape == trunc.shape == (4,) and term.dtype == np.bool_
        assert info["tracking_error"].shape == (4, n, 2)
    assert len(env.graphs) == 4 and env.known_parameters.b1.shape == (4, n)
    assert env.plant.a1.shape == (4, n + 1) and env.vehicle_states().shape == (4, n + 1, 2)


def test_seeding():
    env = PlatoonVectorEnv(3, scenario="random")
    first, _ = env.reset(seed=7)
    again, _ = env.reset(seed=7)
    _bitwise(first, again, "same seed")
    listed, _ = env.reset(seed=[7, 8, 9])
    _bitwise(first, listed, "seed list")
    other, _ = env.reset(seed=[9, 8, 7])
    _bitwise(other[0], first[2], "seed follows the platoon")
    # Without a seed each platoon's generator continues, as a ParallelEnv reset again.
    single = platoon_v0.parallel_env(scenario="random")
    single.reset(seed=8)
    env.reset(seed=7)
    nxt, _ = env.reset()
    _bitwise(nxt[1], _joint(single.reset()[0]), "unseeded reset continues the generator")
    # Unseeded first reset: fresh entropy, platoons differ.
    fresh, _ = PlatoonVectorEnv(2, scenario="random").reset()
    assert fresh[0].tobytes() != fresh[1].tobytes()


def test_partial_reset_with_reset_mask():
    env = PlatoonVectorEnv(3, scenario="paper", autoreset_mode="Disabled", max_cycles=5)
    start, _ = env.reset(seed=0)
    for _ in range(5):
        obs, _, _, trunc, info = env.step(np.full((3, 6, 1), 0.01, dtype=np.float32))
    assert trunc.all() and not info["reset_mask"].any()
    with pytest.raises(ResetNeeded, match="reset_mask"):
        env.step(np.zeros((3, 6, 1), dtype=np.float32))
    mask = np.array([True, False, True])
    again, info = env.reset(options={"reset_mask": mask})
    _bitwise(info["reset_mask"], mask, "reset mask")
    _bitwise(again[[0, 2]], start[[0, 2]], "reset platoons start over")
    _bitwise(again[1], obs[1], "the other platoon keeps its state")
    with pytest.raises(ValueError, match="reset_mask"):
        env.reset(options={"reset_mask": np.array([1, 0, 1])})


def test_bad_input_is_a_clear_value_error():
    assert PlatoonVectorEnv(2, scenario="random-size", n_followers=5).n_agents == 5
    assert PlatoonVectorEnv(2, scenario="random-size").n_agents == 8  # padded platoons
    for bad in (0, -1, 2.5, True):
        with pytest.raises(ValueError, match="num_envs"):
            PlatoonVectorEnv(bad)
    with pytest.raises(ValueError, match="dtype"):
        PlatoonVectorEnv(2, dtype=np.int32)
    with pytest.raises(ValueError, match="autoreset_mode"):
        PlatoonVectorEnv(2, autoreset_mode="sometimes")
    env = PlatoonVectorEnv(2)
    with pytest.raises(ResetNeeded):
        env.step(np.zeros((2, 6, 1), dtype=np.float32))
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"shape \(2, 6, 1\)"):
        env.step(np.zeros((2, 5, 1), dtype=np.float32))
    nan = np.zeros((2, 6, 1), dtype=np.float32)
    nan[1, 3] = np.nan
    with pytest.raises(ValueError, match="platoon 1, follower_4"):
        env.step(nan)
    with pytest.raises(ValueError, match="seed list"):
        env.reset(seed=[1, 2, 3])
    with pytest.warns(UserWarning, match=r"unknown reset option\(s\) \['bogus'\] ignored"):
        env.reset(options={"bogus": 1})  # the ecosystem's contract: named, not an error
    # out-of-range actions are clipped, as in the ParallelEnv
    _, _, _, _, info = env.step(np.full((2, 6, 1), 3.0, dtype=np.float32))
    assert (info["applied_input"] == env.config.u_max).all()


def test_pickle_mid_episode():
    env = PlatoonVectorEnv(3, scenario="random", comm_loss_prob=0.3)
    env.reset(seed=4)
    actions = np.full((3, 6, 1), 0.2, dtype=np.float32)
    env.step(actions)
    copy = pickle.loads(pickle.dumps(env))
    for _ in range(10):
        a, b = env.step(actions), copy.step(actions)
        _bitwise(a[0], b[0], "obs")
        _bitwise(a[1], b[1], "rewards")


class _RecordingPolicy:
    """Records every reset_platoons call."""

    privileged = False

    def __init__(self):
        self.calls = []

    def reset_platoons(self, known, plant=None, index=None, seed=None):
        self.calls.append((None if index is None else np.asarray(index).tolist(), seed))


def test_reset_policy_follows_auto_resets():
    env = PlatoonVectorEnv(4, scenario="paper", max_cycles=3)
    policy = _RecordingPolicy()
    env.reset(seed=0)
    env.reset_policy(policy)
    assert policy.calls == [(None, None)]
    env.step(np.zeros((4, 6, 1), dtype=np.float32))
    env.reset(options={"reset_mask": np.array([False, True, False, False])})
    for _ in range(3):
        _, _, _, trunc, info = env.step(np.zeros((4, 6, 1), dtype=np.float32))
        env.reset_policy(policy, info["reset_mask"])
    # platoon 1 was reset a step later: it truncates a step after the others
    assert trunc.tolist() == [False, True, False, False]
    assert policy.calls[1:] == [([0, 2, 3], None), ([1], None)]
    env.reset_policy(policy, np.array([True, False, True, False]), seed=[5, 6])
    assert policy.calls[-2:] == [([0], 5), ([2], 6)]


# -- the MRAC baseline -----------------------------------------------------------------------


@pytest.mark.parametrize("scenario", ["paper", "random", "random-size"])
def test_batched_mrac_reproduces_single_env_runs(scenario):
    """B platoons under one batched MRAC policy = B single-env MRAC runs (same seeds), over
    three episodes each (truncated by a short horizon), the policy reset per platoon at every
    auto-reset with the seed the single run uses for that episode; platoons of drawn sizes are
    padded in the batch (their actions there: zero)."""
    b, horizon = 3, 70
    seeds = [[100 * k + e for e in range(3)] for k in range(b)]  # platoon k, episode e
    venv = PlatoonVectorEnv(b, scenario=scenario, max_cycles=horizon)
    policy = make_policy("mrac")
    obs, _ = venv.reset(seed=0)
    venv.reset_policy(policy, seed=[s[0] for s in seeds])
    episode = [0] * b
    runs = []
    for k in range(b):
        env = platoon_v0.parallel_env(scenario=scenario, max_cycles=horizon)
        single = make_policy("mrac")
        o, _ = env.reset(seed=k)
        single.reset(env, seed=seeds[k][0])
        runs.append((env, single, o))
    for t in range(3 * horizon - 1):
        actions = policy.act(obs)
        obs, rewards, _, _, info = venv.step(actions)
        n = venv.n_agents
        for k, (env, single, o) in enumerate(runs):
            a = single(o)
            _bitwise(actions[k], _joint(a, n), f"MRAC actions {t} {k}")
            o, r, _, tr, _ = env.step(a)
            _bitwise(rewards[k], _joint(dict(enumerate(r.values())), n), f"rewards {t} {k}")
            if tr["follower_1"]:
                o, _ = env.reset()
                episode[k] += 1
                single.reset(env, seed=seeds[k][episode[k]])
            _bitwise(obs[k], _joint(o, n), f"obs {t} {k}")
            runs[k] = (env, single, o)
        if info["reset_mask"].any():
            index = np.flatnonzero(info["reset_mask"])
            venv.reset_policy(
                policy, info["reset_mask"], seed=[seeds[k][episode[k]] for k in index]
            )
    assert episode == [2] * b
    assert np.isfinite(info["tracking_error"]).all()


# -- the benchmark script --------------------------------------------------------------------
def test_bench_quick_prints_numbers(tmp_path):
    """``scripts/bench.py --quick`` runs every part in seconds and prints measured rates."""
    root = Path(__file__).resolve().parents[1]
    out = tmp_path / "bench.json"
    proc = subprocess.run(
        [sys.executable, str(root / "scripts" / "bench.py"), "--quick", "--json", str(out)],
        cwd=root,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    text = proc.stdout
    assert re.search(r"ParallelEnv \(paper\).*\d[\d,]+", text)
    assert re.search(r"batched \(random\).*float32.*\d[\d,]+", text)
    assert "B/platoon" in text and "ns/agent-step" in text and "ratio" in text
    import importlib.util

    for peer, name in (("mpe2", "mpe2 simple_spread_v4"), ("vmas", "VMAS navigation")):
        assert name in text  # measured, or a table row that says it is missing
        if importlib.util.find_spec(peer) is None:
            assert re.search(rf"{re.escape(name)}.*not installed", text), name
    data = json.loads(out.read_text())
    rates = {(r["name"], r["batch"], r["dtype"]): r["steps_per_s"] for r in data["results"]}
    assert rates[("batched (paper)", 64, "float64")] > 0
    assert all(np.isfinite(v) and v > 0 for v in rates.values())
    assert all(b > 0 for b in data["bytes_per_platoon"])


@pytest.mark.parametrize("name", ["oracle", "nominal"])
def test_batched_comparison_controllers_reproduce_single_env_runs(name):
    """Privileged (oracle: reads env.plant) and stateless controllers on the batched env, reset
    per platoon at auto-resets, equal their single-env runs."""
    b, horizon = 3, 40
    venv = PlatoonVectorEnv(b, scenario="random", max_cycles=horizon)
    policy = make_policy(name)
    obs, _ = venv.reset(seed=20)
    policy.reset(venv)  # the PlatoonPolicy protocol reads known_parameters (and plant)
    runs = []
    for k in range(b):
        env = platoon_v0.parallel_env(scenario="random", max_cycles=horizon)
        single = make_policy(name)
        o, _ = env.reset(seed=20 + k)
        single.reset(env)
        runs.append([env, single, o])
    for t in range(2 * horizon + 5):
        actions = policy.act(obs)
        obs, rewards, _, _, info = venv.step(actions)
        venv.reset_policy(policy, info["reset_mask"])
        for k, run in enumerate(runs):
            env, single, o = run
            a = single(o)
            _bitwise(actions[k], np.stack(list(a.values())), f"{name} actions {t} {k}")
            o, r, te, tr, _ = env.step(a)
            _bitwise(rewards[k], np.array(list(r.values())), f"rewards {t} {k}")
            if te["follower_1"] or tr["follower_1"]:
                o, _ = env.reset()
                single.reset(env)
            _bitwise(obs[k], _joint(o), f"obs {t} {k}")
            run[2] = o
