"""The env against PettingZoo's own checkers, plus the API facts those checkers miss.

* PettingZoo's ``parallel_api_test``, ``api_test`` (AEC version), ``parallel_seed_test``,
  ``seed_test``, ``max_cycles_test`` and ``render_test`` pass, run as users run them, on every
  scenario family, with every warning an error but the one the env owes PettingZoo's probe of
  ``reset(options=...)`` (an unknown option is named in a warning, never an error).
* Our seed test compares every step of whole episodes (PettingZoo's parallel seed test stops after
  its first step: it calls ``any()`` on a dict whose keys are non-empty strings).
* Observations of long random rollouts are float32, finite and in their space, the terminal ones
  after divergence included; ``state()`` too.
* Observations, rewards and infos hold what the docs say (recomputed here from the true states).
"""

from __future__ import annotations

import contextlib
import functools
import re
import types
import warnings

import numpy as np
import pytest

with warnings.catch_warnings():  # pettingzoo.test warns (DeprecationWarning) on import
    warnings.simplefilter("ignore")
    import pettingzoo.test as pzt

from gymnasium.utils import seeding
from pettingzoo.utils import wrappers
from pettingzoo.utils.conversions import parallel_to_aec

from platoon_env import PlatoonParallelEnv, platoon_v0

FIXED = ["paper", "paper-estimation", "paper-comm-loss", "paper-dag"]
VARIABLE_N_WARNING = "No agents present but not all possible_agents are terminated or truncated"


class SeedShiftedEnv(PlatoonParallelEnv):
    """The env with every reset seed shifted by ``shift`` (and its generator seeded at
    construction), so that PettingZoo's checkers, which always reset with seed 0 or 42 or none,
    see other random draws. Nothing else changes."""

    def __init__(self, shift: int, **kwargs):
        self.shift = shift
        super().__init__(**kwargs)
        self.np_random, self.np_random_seed = seeding.np_random(10_000 + shift)

    def reset(self, seed=None, options=None):
        return super().reset(seed=None if seed is None else seed + self.shift, options=options)


# (scenario, seed shift or None, scenario overrides)
REALISM = [
    "paper-delay",
    "random-delay",
    "paper-noise",
    "paper-lag",
    "paper-quantized",
    "realistic",
]
#: Scenarios that draw initial states and references per episode.
DRAWN = [
    "paper-drawn",
    "paper-estimation-drawn",
    "paper-lag-drawn",
    "paper-stop-and-go",
    "paper-smooth-drive",
    "random-stop-and-go",
    "random-smooth-drive",
]
CASES = [(name, None, {}) for name in (*FIXED, *REALISM, *DRAWN)] + [
    ("random", None, {}),
    ("random", 1, {}),
    ("random", 2, {"uncertainty": "gaussian"}),
    ("random", 3, {"topologies": ("random",), "inputs_communicated": False}),
    ("random", 4, {"comm_loss_prob": 0.5, "reference": "sine"}),
]
IDS = [f"{name}-{shift}-{'-'.join(map(str, over))}" for name, shift, over in CASES]


def parallel_factory(case):
    name, shift, overrides = case

    def make(**kwargs):
        kwargs = {"scenario": name, **overrides, **kwargs}
        if shift is None:
            return platoon_v0.parallel_env(**kwargs)
        return SeedShiftedEnv(shift, **kwargs)

    return make


def aec_factory(case):
    name, shift, overrides = case
    if shift is None:
        return functools.partial(platoon_v0.env, scenario=name, **overrides)
    par = parallel_factory(case)
    return lambda **kwargs: wrappers.OrderEnforcingWrapper(parallel_to_aec(par(**kwargs)))


@contextlib.contextmanager
def strict_warnings(*allow: str):
    """Every warning is an error, except (recorded, not raised) those containing one of
    ``allow``."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("error")
        for message in allow:
            warnings.filterwarnings("always", message=re.escape(message))
        yield caught
    assert all(any(a in str(w.message) for a in allow) for w in caught), [
        str(w.message) for w in caught
    ]


PROBE = {"options": 1}
"""What PettingZoo's ``api_test`` and ``parallel_api_test`` pass to ``reset`` to check that it
takes ``options``."""
PROBE_WARNING = "unknown reset option(s) ['options'] ignored"


def test_unknown_reset_options_are_named_in_a_warning_never_an_error():
    env = platoon_v0.parallel_env()
    reference, _ = env.reset(seed=0)
    for options in ({"bogus": 1}, PROBE, {"reset_mask": np.ones(1, bool)}):
        key = next(iter(options))
        with pytest.warns(UserWarning, match=re.escape(f"unknown reset option(s) ['{key}']")):
            obs, _ = env.reset(seed=0, options=options)
        assert all(np.array_equal(obs[a], reference[a]) for a in obs)  # nothing else changed
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        env.reset(seed=0, options={})  # empty: nothing to name
    venv = platoon_v0.vector_env(2)
    with pytest.warns(UserWarning, match=re.escape("unknown reset option(s) ['mask']")):
        venv.reset(seed=0, options={"mask": 1})


# -- PettingZoo's checkers ------------------------------------------------------------------------
@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_pettingzoo_parallel_api(case):
    with strict_warnings(PROBE_WARNING) as caught:
        pzt.parallel_api_test(parallel_factory(case)(), num_cycles=1000)
    assert any(PROBE_WARNING in str(w.message) for w in caught)  # the probe reached the env


@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_pettingzoo_aec_api(case):
    with strict_warnings(PROBE_WARNING) as caught:
        pzt.api_test(aec_factory(case)(), num_cycles=1000)
    assert any(PROBE_WARNING in str(w.message) for w in caught)


@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_pettingzoo_seed_tests(case):
    with strict_warnings():
        pzt.parallel_seed_test(parallel_factory(case))
        pzt.seed_test(aec_factory(case))


@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_pettingzoo_max_cycles(case):
    module = types.SimpleNamespace(parallel_env=parallel_factory(case), env=aec_factory(case))
    with strict_warnings():
        pzt.max_cycles_test(module)


def test_pettingzoo_max_cycles_on_the_module():
    with strict_warnings():
        pzt.max_cycles_test(platoon_v0)  # the module itself: default scenario ``paper``


@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_pettingzoo_render(case):
    with strict_warnings():
        pzt.render_test(aec_factory(case))


@pytest.mark.parametrize("shift", [None, 5])
def test_pettingzoo_checkers_variable_size(shift):
    """``random-size`` draws N in [4, 8] out of 8 possible agents, so an episode ends with some
    possible agents never present: PettingZoo warns about exactly that (and its probe of the
    reset options), and only that."""
    case = ("random-size", shift, {})
    with strict_warnings(VARIABLE_N_WARNING, PROBE_WARNING):
        pzt.parallel_api_test(parallel_factory(case)(), num_cycles=1000)
        pzt.api_test(aec_factory(case)(), num_cycles=1000)
        pzt.parallel_seed_test(parallel_factory(case))
        pzt.seed_test(aec_factory(case))
        pzt.render_test(aec_factory(case))


def test_max_cycles_variable_size():
    """``max_cycles_test`` counts possible agents absent from an episode as 0 steps, so its median
    check needs N > 4 of 8; here every drawn size (4 included) truncates exactly at max_cycles."""
    env = platoon_v0.parallel_env(scenario="random-size", max_cycles=7)
    sizes = set()
    env.reset(seed=3)
    for _ in range(30):
        sizes.add(len(env.agents))
        for k in range(7):
            _, _, term, trunc, _ = env.step(dict.fromkeys(env.agents, np.zeros(1, np.float32)))
            assert not any(term.values())
            assert all(trunc.values()) == (k == 6)
        assert env.agents == []
        env.reset()
    assert sizes == {4, 5, 6, 7, 8}


# -- our own seed test ----------------------------------------------------------------------------
def record(env, seed: int, action_seed: int, n_steps: int, actions) -> list:
    """Every reset/step output (and ``state()``) of ``n_steps`` random-action steps; a finished
    episode is followed by ``reset()`` without a seed (the env's generator goes on)."""
    rng = np.random.default_rng(action_seed)
    out = [(env.reset(seed=seed), env.state())]
    boundaries = 0
    for _ in range(n_steps):
        if not env.agents:
            boundaries += 1
            out.append((env.reset(), env.state()))
        else:
            out.append((env.step(actions(rng, env.agents)), env.state()))
    assert boundaries >= 2, "the rollout should cross episode boundaries"
    return out


@pytest.mark.parametrize("scenario", [*FIXED, "random", "random-size"])
def test_same_seed_same_episodes(scenario, same, actions):
    """Two envs reset with one seed and fed the same actions agree bitwise at every step of
    several whole episodes (obs, rewards, terminations, truncations, infos, state)."""
    a = record(platoon_v0.parallel_env(scenario=scenario, max_cycles=150), 7, 1, 700, actions)
    b = record(platoon_v0.parallel_env(scenario=scenario, max_cycles=150), 7, 1, 700, actions)
    for k, (x, y) in enumerate(zip(a, b)):
        same(x, y, f"step {k}")


def test_comm_loss_seeded_and_different_seeds_differ(actions):
    """Lost inputs are drawn from the seed: same seed, same losses; other seed, other losses."""

    def received(seed):
        env = platoon_v0.parallel_env(scenario="paper-comm-loss", divergence_bound=1e3)
        env.reset(seed=seed)
        rng = np.random.default_rng(0)
        flags = []
        for _ in range(200):
            obs, *_ = env.step(actions(rng, env.agents, 0.1))
            flags.append([env.split_observation(o)["input_received"] for o in obs.values()])
        return np.array(flags)

    assert np.array_equal(received(1), received(1))
    assert not np.array_equal(received(1), received(2))


def test_comm_loss_rate_and_lost_inputs_read_zero(actions):
    """About ``1 - comm_loss_prob`` of communicated inputs arrive; a lost one reads 0, one that
    arrived is the neighbour's input of the last period."""
    env = platoon_v0.parallel_env(scenario="paper-comm-loss", max_cycles=10_000)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    arrived = []
    for _ in range(2000):
        if not env.agents:
            env.reset()
        obs, _, _, _, infos = env.step(actions(rng, env.agents))
        u = {a: info["applied_input"] for a, info in infos.items()}
        for i in range(2, 7):  # chain: follower i's only follower slot holds i-1
            part = env.split_observation(obs[f"follower_{i}"])
            got = part["input_received"][0]
            arrived.append(got)
            expected = np.float32(u[f"follower_{i - 1}"]) if got == 1.0 else 0.0
            assert part["neighbor_input"][0] == expected
    rate = float(np.mean(arrived))
    # 10,000 Bernoulli(0.7) draws: standard deviation 0.0046.
    assert abs(rate - 0.7) < 0.03, rate


def test_fixed_scenario_does_not_depend_on_seed(same, actions):
    """Without comm loss a fixed scenario uses no random numbers: any seed, the same episode."""
    a = record(platoon_v0.parallel_env(scenario="paper", max_cycles=100), 1, 5, 300, actions)
    b = record(platoon_v0.parallel_env(scenario="paper", max_cycles=100), 2, 5, 300, actions)
    for k, (x, y) in enumerate(zip(a, b)):
        same(x, y, f"step {k}")


def test_random_seeds_differ():
    """Different seeds draw different platoons; a repeated seed redraws the same one."""
    env = platoon_v0.parallel_env(scenario="random")
    plants = []
    for seed in (1, 2, 3, 1):
        obs, _ = env.reset(seed=seed)
        plants.append((env.plant.a1.copy(), env.plant.x0.copy(), obs["follower_1"].copy()))
    for k in range(3):
        for j in range(k + 1, 3):
            assert not np.array_equal(plants[k][0], plants[j][0])
            assert not np.array_equal(plants[k][2], plants[j][2])
    for x, y in zip(plants[0], plants[3]):
        assert np.array_equal(x, y)


# -- observations in their space ------------------------------------------------------------------
LONG_ROLLOUTS = [
    "paper-comm-loss",
    "paper-estimation",
    "random",
    "random-size",
    "paper-smooth-drive",
    "paper-stop-and-go",
]


@pytest.mark.parametrize("scenario", LONG_ROLLOUTS)
def test_observations_in_space_long_random_rollouts(scenario, actions):
    """6,000 random-action steps (about 20 episodes, each ending in divergence): every
    observation and every ``state()`` is float32, finite and inside its Box; the terminal
    observations, whose true states left the bound, are clipped into it."""
    env = platoon_v0.parallel_env(scenario=scenario)
    obs, _ = env.reset(seed=11)
    rng = np.random.default_rng(11)
    bound = env.config.divergence_bound
    terminal = 0
    for _ in range(6000):
        if not env.agents:
            obs, _ = env.reset()
        else:
            obs, rewards, term, _, _ = env.step(actions(rng, env.agents))
            assert all(np.isfinite(r) and r <= 0 for r in rewards.values())
        for agent, o in obs.items():
            space = env.observation_space(agent)
            assert o.dtype == np.float32 and o.shape == space.shape
            assert np.isfinite(o).all()
            assert space.contains(o), (agent, o)
        state = env.state()
        assert state.dtype == np.float32 and np.isfinite(state).all()
        assert env.state_space.contains(state)
        if env.agents == [] and any(term.values()):
            terminal += 1
            largest = np.abs(env.vehicle_states()).max()
            assert largest > bound  # it diverged: the observation had to be clipped
            assert np.abs(state).max() == np.float32(bound)
    assert terminal >= 10


@pytest.mark.parametrize(
    "config",
    [
        {"control_period": 1e4, "substeps": 100, "horizon": 1e4},  # overflows to inf, then NaN
        {"action_repeat": 20_000, "horizon": 200.0},  # 200 s of open-loop growth in one step
        {"u_max": 1e30, "control_period": 1.0, "effort_weight": 0.0},
    ],
)
def test_overflowing_step_returns_finite_values(config):
    """Valid but extreme configs whose first step overflows the state (inf or NaN): the episode
    terminates and the observations, rewards and ``state()`` are still finite (no NaN)."""
    env = platoon_v0.parallel_env(scenario="paper", **config)
    env.reset(seed=0)
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # numpy's overflow warnings
        obs, rewards, term, _, _ = env.step(dict.fromkeys(env.agents, np.ones(1, np.float32)))
        state = env.state()
    assert all(term.values())
    assert not np.abs(env.vehicle_states()).max() < 1e29  # far out (or NaN): not a mild overshoot
    for agent, o in obs.items():
        assert np.isfinite(o).all() and env.observation_space(agent).contains(o)
        assert np.isfinite(rewards[agent]) and rewards[agent] <= 0.0, rewards
    assert np.isfinite(state).all() and env.state_space.contains(state)


def test_spaces_shared_shapes_and_identity():
    env = platoon_v0.parallel_env(scenario="random-size")
    assert env.possible_agents == [f"follower_{i}" for i in range(1, 9)]
    shapes = {env.observation_space(a).shape for a in env.possible_agents}
    assert shapes == {(env.layout.size,)}
    for a in env.possible_agents:
        assert env.observation_space(a) is env.observation_space(a)
        assert env.action_space(a) is env.action_space(a)
        space = env.action_space(a)
        assert space.dtype == np.float32 and space.shape == (1,)
        assert np.array_equal(space.low, [-1.0]) and np.array_equal(space.high, [1.0])
    assert env.state_space.shape == (2 * 9,)


# -- what the observation, reward and infos hold --------------------------------------------------
def expected_observation(env, agent_index: int, last_u: np.ndarray) -> np.ndarray:
    """The documented layout, rebuilt from the true states and the graph (one agent)."""
    x = env.vehicle_states()
    graph = env.graph
    i = agent_index
    a = graph.adjacency
    r = float(env.scenario.reference(np.array(env.time)))
    obs = np.zeros(env.layout.size)
    obs[0:2] = x[i]
    obs[2] = last_u[i - 1]
    obs[3:5] = sum(a[i, j] * (x[i] - x[j]) for j in range(graph.n_followers + 1))
    if a[i, 0] > 0:
        obs[5] = a[i, 0]
        obs[6:8] = x[0]
        obs[8] = r
    senders = [j for j in range(1, graph.n_followers + 1) if a[i, j] > 0]
    for k, j in enumerate(senders):
        base = 9 + 5 * k
        obs[base] = a[i, j]
        obs[base + 1 : base + 3] = x[j]
        if graph.communicated[i, j]:
            obs[base + 3] = 1.0
            obs[base + 4] = last_u[j - 1]
    return obs.astype(np.float32)


@pytest.mark.parametrize(
    "scenario, overrides",
    [
        ("paper", {}),
        ("paper-estimation", {}),
        ("paper-dag", {"reference": {"kind": "sine", "amplitude": 2.0}}),
        ("random", {"topologies": ("random",), "max_in_degree": 3}),
    ],
)
def test_observation_reward_info_contents(scenario, overrides, actions):
    env = platoon_v0.parallel_env(scenario=scenario, **overrides)
    obs, infos = env.reset(seed=4)
    rng = np.random.default_rng(4)
    cfg = env.config
    n = len(env.agents)
    last_u = np.zeros(n)
    for step in range(60):
        for k, agent in enumerate(env.agents):
            np.testing.assert_allclose(
                obs[agent], expected_observation(env, k + 1, last_u), rtol=1e-6, atol=1e-6
            )
            x = env.vehicle_states()
            assert np.array_equal(infos[agent]["tracking_error"], x[k + 1] - x[0])
        acts = actions(rng, env.agents, 1.5)  # some out of range: clipped
        obs, rewards, _, _, infos = env.step(acts)
        applied = np.array([infos[a]["applied_input"] for a in env.agents])
        expected_u = cfg.u_max * np.clip([float(acts[a][0]) for a in env.agents], -1, 1)
        np.testing.assert_allclose(applied, expected_u, rtol=1e-12)
        last_u = applied
        x = env.vehicle_states()
        adjacency = env.graph.adjacency
        e = np.array(
            [sum(adjacency[i, j] * (x[i] - x[j]) for j in range(n + 1)) for i in range(1, n + 1)]
        )
        sq = e**2  # the running cost saturates at error_scale (Geman-McClure)
        rho = sq if cfg.error_scale is None else sq * cfg.error_scale**2 / (cfg.error_scale**2 + sq)
        cost = cfg.position_weight * rho[:, 0] + cfg.velocity_weight * rho[:, 1]
        cost += cfg.effort_weight * applied**2
        np.testing.assert_allclose(
            [rewards[a] for a in env.agents], -cfg.control_period * cost, rtol=1e-10
        )
        assert env.time == pytest.approx((step + 1) * cfg.control_period, abs=1e-12)


def test_action_repeat_is_the_same_as_repeating_the_action(actions):
    """``action_repeat=3``: one step equals three single-period steps with the same action
    (state bitwise, reward the sum of the three)."""
    slow = platoon_v0.parallel_env(scenario="paper-dag", action_repeat=3, divergence_bound=1e3)
    fast = platoon_v0.parallel_env(scenario="paper-dag", divergence_bound=1e3)
    slow.reset(seed=0)
    fast.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(50):
        acts = actions(rng, slow.agents)
        obs3, rew3, *_ = slow.step(acts)
        total = dict.fromkeys(fast.agents, 0.0)
        for _ in range(3):
            obs1, rew1, *_ = fast.step(acts)
            total = {a: total[a] + rew1[a] for a in total}
        assert np.array_equal(slow.vehicle_states(), fast.vehicle_states())
        for a in obs3:
            assert np.array_equal(obs3[a], obs1[a])
            assert rew3[a] == pytest.approx(total[a], rel=1e-12)
    assert slow.time == pytest.approx(fast.time)


def test_truncation_at_horizon():
    env = platoon_v0.parallel_env(scenario="paper", horizon=1.0)
    assert env.max_cycles == 100
    env.reset(seed=0)
    for k in range(100):
        _, _, term, trunc, _ = env.step(dict.fromkeys(env.agents, np.zeros(1, np.float32)))
        assert not any(term.values())
        assert set(trunc.values()) == {k == 99}
    assert env.agents == [] and env.time == pytest.approx(1.0)


def test_reset_returns_documented_start():
    env = platoon_v0.parallel_env(scenario="paper")
    obs, infos = env.reset(seed=0)
    assert env.agents == env.possible_agents and env.time == 0.0
    assert set(obs) == set(infos) == set(env.agents)
    for agent, info in infos.items():
        assert set(info) == {"tracking_error", "applied_input"}
        assert info["applied_input"] == 0.0
        assert env.split_observation(obs[agent])["own_input"] == 0.0
