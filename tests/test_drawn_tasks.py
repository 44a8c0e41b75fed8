"""The tasks whose every seed is a different episode: initial states drawn per episode
(`InitialStateRange`) and leader references drawn per episode (`DrawnConstant`, `StopAndGo`,
`SmoothDrive`), and the scenarios that use them."""

from __future__ import annotations

import itertools
import math
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from baselines import make_policy
from platoon_env import platoon_v0
from platoon_env.config import EnvConfig
from platoon_env.engine import PlatoonEngine
from platoon_env.metrics import final_error, tracking_iae
from platoon_env.recording import record_seeds
from platoon_env.reference import (
    Constant,
    DrawnConstant,
    MultiSine,
    PiecewiseLinear,
    SmoothDrive,
    StopAndGo,
    make_reference,
)
from platoon_env.scenarios import (
    DRAWN_TWINS,
    PAPER_TABLE,
    SCENARIOS,
    InitialStateRange,
    make_scenario,
)
from platoon_env.suite import EVAL_SEED_BASE
from platoon_env.vector_env import PlatoonVectorEnv

NEW_SCENARIOS = [
    *(f"{name}-drawn" for name in DRAWN_TWINS),
    "paper-stop-and-go",
    "paper-smooth-drive",
    "random-stop-and-go",
    "random-smooth-drive",
]
SEEDS = [EVAL_SEED_BASE + k for k in range(6)]


def oracle_rollout(scenario: str, seeds: list[int], steps: int) -> np.ndarray:
    """Observations (steps + 1, B, N, obs_dim) of the deterministic oracle, one platoon a seed."""
    env = PlatoonVectorEnv(len(seeds), scenario=scenario, autoreset_mode="NextStep")
    policy = make_policy("oracle")
    obs, _ = env.reset(seed=seeds)
    env.reset_policy(policy, seed=0)
    out = [obs]
    for _ in range(steps):
        obs, *_ = env.step(policy.act(obs))
        out.append(obs)
    return np.array(out)


def test_new_scenarios_are_registered():
    for name in NEW_SCENARIOS:
        assert SCENARIOS[name].name == name
        assert SCENARIOS[name].draws_start
    for name in DRAWN_TWINS:  # the originals keep the paper's initial state and r = 1
        assert SCENARIOS[name].initial_states is None
        assert SCENARIOS[name].reference == Constant(1.0)


@pytest.mark.parametrize("scenario", NEW_SCENARIOS)
def test_a_deterministic_policy_plays_a_different_episode_on_every_seed(scenario):
    obs = oracle_rollout(scenario, SEEDS, 100)
    for i in range(len(SEEDS)):
        for j in range(i):
            assert not np.array_equal(obs[:, i], obs[:, j]), (scenario, SEEDS[i], SEEDS[j])
            assert not np.array_equal(obs[0, i], obs[0, j])  # already the first observation


def test_the_paper_scenario_still_plays_one_episode():
    """The contrast: on `paper` the same deterministic policy plays the same episode on every
    seed (what the `-drawn` twins change)."""
    obs = oracle_rollout("paper", SEEDS[:3], 100)
    assert np.array_equal(obs[:, 0], obs[:, 1]) and np.array_equal(obs[:, 0], obs[:, 2])


@pytest.mark.parametrize("scenario", NEW_SCENARIOS)
def test_the_same_seed_reproduces_the_episode_bitwise(scenario):
    a = oracle_rollout(scenario, SEEDS[:2], 60)
    b = oracle_rollout(scenario, SEEDS[:2], 60)
    assert a.tobytes() == b.tobytes()


def _durations(times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    steps = np.diff(times)
    return steps[0::2], steps[1::2]  # holds, ramps


@pytest.mark.parametrize("scenario", NEW_SCENARIOS)
def test_drawn_values_lie_in_their_documented_ranges(scenario):
    env = PlatoonVectorEnv(200, scenario=scenario)
    obs, _ = env.reset(seed=EVAL_SEED_BASE)
    sc = env.scenario
    x0 = env.plant.x0
    if sc.initial_states is not None:
        states = sc.initial_states
        first = 0 if states.leader else 1
        low_p, high_p = states.position
        low_v, high_v = states.velocity
        assert ((low_p <= x0[:, first:, 0]) & (x0[:, first:, 0] <= high_p)).all()
        assert ((low_v <= x0[:, first:, 1]) & (x0[:, first:, 1] <= high_v)).all()
        # drawn, not the table's: 200 platoons, all different
        assert len({row.tobytes() for row in x0}) == 200
        assert x0[:, 1:, 0].min() < low_p + 0.1 and x0[:, 1:, 0].max() > high_p - 0.1
    references = env.references
    spec = sc.reference
    if isinstance(spec, DrawnConstant):
        values = np.array([r.value for r in references])
        assert ((spec.value[0] <= values) & (values <= spec.value[1])).all()
        assert values.std() > 0.2  # uniform on [0.5, 1.5]: std 0.29
    elif isinstance(spec, StopAndGo):
        for r in references:
            assert isinstance(r, PiecewiseLinear) and len(r.times) == spec.knots
            levels = np.array(r.values)
            assert ((spec.levels[0] <= levels) & (levels <= spec.levels[1])).all()
            holds, ramps = _durations(np.array(r.times))
            assert (levels[1::2] == levels[0:-1:2]).all()  # holds keep the level
            tol = 1e-9
            assert ((spec.hold[0] - tol <= holds) & (holds <= spec.hold[1] + tol)).all()
            assert ((spec.ramp[0] - tol <= ramps) & (ramps <= spec.ramp[1] + tol)).all()
            ticks = np.array(r.times) / spec.resolution
            np.testing.assert_allclose(ticks, np.round(ticks), atol=1e-6)
    elif isinstance(spec, SmoothDrive):
        for r in references:
            assert isinstance(r, MultiSine) and len(r.amplitudes) == spec.components
            assert spec.offset[0] <= r.offset <= spec.offset[1]
            for values, (low, high) in (
                (r.amplitudes, spec.amplitude),
                (r.frequencies, spec.frequency),
                (r.phases, (0.0, 2 * math.pi)),
            ):
                assert all(low <= v <= high for v in values)
    else:
        raise AssertionError(f"unexpected reference {spec!r}")
    # the observed r stays within the bound the observation space takes from the spec
    t = np.linspace(0.0, 60.0, 601)
    bound = max(float(np.abs(r(t)).max()) for r in references)
    assert bound <= spec.bound
    assert env.single_agent_observation_space.contains(obs[0, 0])


def _leader_by_solve_ivp(env, reference, t_eval: np.ndarray) -> np.ndarray:
    """The leader `dx_0/dt = A_0 x_0 + b_0 r(t)` integrated by solve_ivp (DOP853, rtol 1e-10),
    piece by piece between the kinks of a piecewise-linear `r`."""
    plant = env.plant
    a1, a2, b1 = plant.a1[0], plant.a2[0], plant.b1[0]
    x = np.array(plant.x0[0], dtype=float)

    def rhs(t, y):
        return [y[1], a1 * y[0] + a2 * y[1] + b1 * float(reference(np.asarray(t)))]

    breaks = [0.0, t_eval[-1]]
    if isinstance(reference, PiecewiseLinear):
        breaks = sorted({0.0, t_eval[-1], *(t for t in reference.times if 0 < t < t_eval[-1])})
    out = np.empty((t_eval.size, 2))
    for lo, hi in itertools.pairwise(breaks):
        inside = (t_eval >= lo) & (t_eval <= hi)
        sol = solve_ivp(
            rhs, (lo, hi), x, method="DOP853", rtol=1e-10, atol=1e-12, t_eval=t_eval[inside]
        )
        assert sol.success, sol.message
        out[inside] = sol.y.T
        x = solve_ivp(rhs, (lo, hi), x, method="DOP853", rtol=1e-10, atol=1e-12).y[:, -1]
    return out


@pytest.mark.parametrize(
    "scenario, batch",
    [
        ("paper-stop-and-go", 1),
        ("paper-smooth-drive", 1),
        ("paper-estimation-drawn", 1),
        ("random-stop-and-go", 64),  # the large-batch (chunked) kernel, leaders integrated
        ("random-smooth-drive", 64),
    ],
)
def test_the_leader_follows_its_drawn_profile(scenario, batch):
    """The env's leader against an independent integration of the drawn profile it reports."""
    env = PlatoonVectorEnv(batch, scenario=scenario, horizon=40.0, autoreset_mode="NextStep")
    policy = make_policy("oracle")  # keeps the followers bounded; the leader ignores them
    obs, _ = env.reset(seed=EVAL_SEED_BASE + 3)
    env.reset_policy(policy, seed=0)
    row = batch - 1
    reference = env.references[row]
    leader = [env.vehicle_states()[row, 0]]
    r_observed = []
    for _ in range(env.max_cycles):
        obs, _, terminated, _, _ = env.step(policy.act(obs))
        assert not terminated[row]
        leader.append(env.vehicle_states()[row, 0])
        r_observed.append(env.split_observation(obs[row])["reference"][0])
    t = np.arange(env.max_cycles + 1) * env.config.control_period
    expected = _leader_by_solve_ivp(_Row(env, row), reference, t)
    assert np.abs(np.array(leader) - expected).max() < 1e-6
    assert np.ptp(np.array(leader)[:, 0]) > 1.0  # the leader moved
    # follower 1 listens to the leader: it observes r(t) of the profile (float32)
    if env.graphs[row].adjacency[1, 0] > 0:
        np.testing.assert_allclose(r_observed, reference(t[1:]), rtol=1e-6, atol=1e-6)


class _Row:
    """Platoon `row` of a batched env, as `_leader_by_solve_ivp` reads it."""

    def __init__(self, env: PlatoonVectorEnv, row: int):
        self.plant = env.plant[row]


@pytest.mark.parametrize(
    "scenario",
    [
        "paper-stop-and-go",
        "paper-smooth-drive",
        "paper-drawn",
        "paper-lag-drawn",  # drawn constants in the lagged kernels
        "random-stop-and-go",
        {"scenario": "paper-delay", "reference": {"kind": "smooth_drive"}},  # r drawn alone
    ],
    ids=str,
)
@pytest.mark.parametrize("batch", [3, 300])
def test_parallel_env_and_vector_env_play_the_same_episode(scenario, batch):
    """Platoon `b` of a batch seeded `s` is the ParallelEnv seeded `s + b` (small batch: the
    stacked kernel; 300 platoons: the chunked one), given the same actions."""
    rng = np.random.default_rng(0)
    steps = 120
    actions = rng.uniform(-0.05, 0.05, size=(steps, batch, 6, 1)).astype(np.float32)
    vec = PlatoonVectorEnv(batch, scenario=scenario, autoreset_mode="Disabled")
    obs, _ = vec.reset(seed=EVAL_SEED_BASE)
    vec_obs = [obs]
    for k in range(steps):
        obs, *_ = vec.step(actions[k])
        vec_obs.append(obs)
    vec_obs = np.array(vec_obs)
    for b in (0, batch - 1):
        env = platoon_v0.parallel_env(scenario=scenario)
        obs, _ = env.reset(seed=EVAL_SEED_BASE + b)
        assert env.reference == vec.references[b]
        par = [np.stack(list(obs.values()))]
        for k in range(steps):
            obs, *_ = env.step({a: actions[k, b, i] for i, a in enumerate(env.agents)})
            par.append(np.stack(list(obs.values())))
        assert np.array(par).tobytes() == vec_obs[:, b].tobytes()


def test_a_drawn_constant_gives_the_fixed_constant_bitwise():
    """Platoon rows of a drawn constant `c` integrate as `reference=c` does (same arithmetic,
    another code path), from the same drawn initial states."""
    env = platoon_v0.parallel_env(scenario="paper-drawn")
    obs, _ = env.reset(seed=EVAL_SEED_BASE + 5)
    value = env.reference.value
    states = env.plant.x0
    table = dict(vars(PAPER_TABLE))
    table["x0"] = tuple(map(tuple, states.tolist()))
    fixed = platoon_v0.parallel_env(scenario="paper", vehicles=table, reference=value)
    obs_fixed, _ = fixed.reset(seed=EVAL_SEED_BASE + 5)
    for _ in range(50):
        actions = {a: np.array([0.01], dtype=np.float32) for a in env.agents}
        obs, *_ = env.step(actions)
        obs_fixed, *_ = fixed.step(actions)
    assert env.vehicle_states().tobytes() == fixed.vehicle_states().tobytes()
    assert np.stack(list(obs.values())).tobytes() == np.stack(list(obs_fixed.values())).tobytes()


@pytest.mark.parametrize("scenario", ["paper-stop-and-go", "paper-estimation-drawn"])
def test_state_dict_and_pickle_continue_a_drawn_episode(scenario):
    env = PlatoonVectorEnv(4, scenario=scenario)
    env.reset(seed=EVAL_SEED_BASE)
    actions = np.full((4, 6, 1), 0.01, dtype=np.float32)
    for _ in range(30):
        env.step(actions)
    other = PlatoonVectorEnv(4, scenario=scenario)
    other.reset(seed=1)
    other.load_state_dict(env.state_dict())
    assert other.references == env.references
    copy = pickle.loads(pickle.dumps(env))
    for _ in range(30):
        a = env.step(actions)[0]
        assert other.step(actions)[0].tobytes() == a.tobytes()
        assert copy.step(actions)[0].tobytes() == a.tobytes()


def test_a_loaded_state_with_a_bad_profile_is_rejected():
    env = PlatoonVectorEnv(2, scenario="paper-stop-and-go")
    env.reset(seed=EVAL_SEED_BASE)
    before = env.references
    state = env.state_dict()
    state["arrays"]["reference_times"][1, 3] = state["arrays"]["reference_times"][1, 2]
    with pytest.raises(ValueError, match=r"drawn references is invalid.*strictly increasing"):
        env.load_state_dict(state)
    state = env.state_dict()
    state["arrays"]["reference_values"][0, 0] = 1e3
    with pytest.raises(ValueError, match="beyond the spec's bound"):
        env.load_state_dict(state)
    state = env.state_dict()
    state["arrays"]["reference_times"][0, 0] = -0.5
    with pytest.raises(ValueError, match="starts at t = 0"):
        env.load_state_dict(state)
    assert env.references == before  # the rejected states changed nothing


@pytest.mark.parametrize(
    "make, error, match",
    [
        (lambda: DrawnConstant((2.0, 1.0)), ValueError, r"DrawnConstant.value must have low <="),
        (lambda: DrawnConstant("ab"), ValueError, r"DrawnConstant.value must be a \(low, high\)"),
        (lambda: DrawnConstant((0.0, math.inf)), ValueError, r"DrawnConstant.value\[1\] must be"),
        (lambda: StopAndGo(levels=(1.0, "2")), TypeError, r"StopAndGo.levels\[1\] must be a real"),
        (lambda: StopAndGo(hold=(0.0, 1.0)), ValueError, r"StopAndGo.hold\[0\] must be in \[0.1"),
        (lambda: StopAndGo(ramp=(1.0, 2e4)), ValueError, r"StopAndGo.ramp must be at most 1e4"),
        (lambda: StopAndGo(moves=0), ValueError, r"StopAndGo.moves must be an integer in \[1, 1"),
        (lambda: StopAndGo(moves=2.0), TypeError, r"StopAndGo.moves must be an integer"),
        (lambda: StopAndGo(resolution=0.0), ValueError, r"StopAndGo.resolution must be in \(0,"),
        (
            lambda: StopAndGo(hold=(0.15, 0.18)),
            ValueError,
            r"StopAndGo.hold \(0.15, 0.18\) holds no whole multiple of resolution 0.1",
        ),
        (lambda: SmoothDrive(amplitude=(-1, 1)), ValueError, r"SmoothDrive.amplitude\[0\] must"),
        (lambda: SmoothDrive(frequency=(0, 20)), ValueError, r"SmoothDrive.frequency must be at"),
        (lambda: SmoothDrive(components=0), ValueError, r"SmoothDrive.components must be an int"),
        (lambda: SmoothDrive(components=True), TypeError, r"SmoothDrive.components must be an"),
        (lambda: MultiSine((1.0,), (0.1,), 0.0, (0.0, 1.0)), ValueError, r"MultiSine.phases has"),
        (lambda: InitialStateRange(position=(1, -1)), ValueError, r"InitialStateRange.position"),
        (lambda: InitialStateRange(leader=1), TypeError, r"InitialStateRange.leader must be True"),
        (
            lambda: make_scenario("random", initial_states={}),
            ValueError,
            r"initial_states applies to fixed vehicles",
        ),
        (
            lambda: make_scenario("paper", initial_states={"pos": (0, 1)}),
            ValueError,
            r"unknown InitialStateRange key\(s\) \['pos'\]",
        ),
        (
            lambda: make_scenario("paper", initial_states=(0, 1)),
            TypeError,
            r"initial_states must be an InitialStateRange",
        ),
        (
            lambda: make_reference({"kind": "stop_and_go", "level": (0, 1)}),
            ValueError,
            r"unknown key\(s\) \['level'\] for reference 'stop_and_go'",
        ),
        (
            lambda: PlatoonEngine(
                SCENARIOS["paper-smooth-drive"], EnvConfig(), 4, share_leader=True
            ),
            ValueError,
            r"cannot share one leader trajectory",
        ),
        (
            lambda: PlatoonVectorEnv(1, "paper-drawn", position=(-100, 100)),
            ValueError,
            r"randomized scenarios only",
        ),
        (
            lambda: PlatoonVectorEnv(
                1, "paper", initial_states={"position": (-60.0, 60.0)}, divergence_bound=50.0
            ),
            ValueError,
            r"can start at \|x\| = 60, beyond divergence_bound 50",
        ),
    ],
)
def test_bad_parameters_raise_naming_the_field(make, error, match):
    with pytest.raises(error, match=match):
        make()


def test_specs_come_from_dicts_and_overrides():
    scenario = make_scenario(
        "paper",
        initial_states={"position": [-0.5, 0.5], "leader": False},
        reference={"kind": "stop_and_go", "levels": [0, 1], "moves": 2},
    )
    assert scenario.initial_states == InitialStateRange((-0.5, 0.5), (-1.0, 1.0), False)
    assert scenario.reference == StopAndGo(levels=(0.0, 1.0), moves=2)
    env = platoon_v0.parallel_env(scenario=scenario)
    env.reset(seed=EVAL_SEED_BASE)
    x0 = env.plant.x0
    assert tuple(x0[0]) == PAPER_TABLE.x0[0]  # the leader keeps the table's state
    assert (np.abs(x0[1:, 0]) <= 0.5).all() and tuple(map(tuple, x0)) != PAPER_TABLE.x0
    assert len(env.reference.times) == 5
    # a scenario drawn from its own generator: sample() draws the same initial states
    instance = scenario.sample(np.random.default_rng(7))
    assert isinstance(instance.reference, PiecewiseLinear)
    assert (np.abs(instance.plant.x0[1:, 0]) <= 0.5).all()


def test_the_study_script_reports_the_episodes_it_ran(tmp_path):
    """`scripts/drawn_tasks_study.py` on two seeds: its cell is the episodes' own numbers."""
    root = Path(__file__).resolve().parents[1]
    out = tmp_path / "table.md"
    args = ["--n-seeds", "2", "--scenarios", "paper-stop-and-go", "--controllers", "mrac"]
    args += ["--extra", "estimated=paper-stop-and-go:inputs_communicated=False"]
    script = str(root / "scripts" / "drawn_tasks_study.py")
    proc = subprocess.run(
        [sys.executable, script, *args, "--output", str(out)],
        cwd=root, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    lines = out.read_text().splitlines()
    assert lines[0] == "| task | `mrac` |" and len(lines) == 4
    seeds = [EVAL_SEED_BASE, EVAL_SEED_BASE + 1]
    for line, overrides in zip(lines[2:], ({}, {"inputs_communicated": False})):
        run = record_seeds("paper-stop-and-go", seeds, make_policy("mrac"), 0, **overrides)
        assert not run.diverged.any()
        finals = [final_error(run.time, x[:, 1:] - x[:, :1], 5.0).max() for x in run.states]
        iae = np.median([tracking_iae(run.time, x) for x in run.states])
        cell = f"0% · {np.median(finals):.2g} ({max(finals):.2g}) · {iae:.3g}"
        assert line.endswith(f"| {cell} |"), (line, cell)
