"""Typed configs, reference signals, uncertainty families, scenarios and their sampling.

Rejected configs (unknown keys, out-of-range values) are in ``test_bad_input.py``.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from platoon_env import EnvConfig, ObservationLayout, make_scenario, platoon_v0
from platoon_env.config import from_dict, replace
from platoon_env.graph import TOPOLOGIES, CommunicationGraph
from platoon_env.reference import (
    REFERENCES,
    Constant,
    MultiSine,
    PiecewiseLinear,
    Sine,
    SquareWave,
    Step,
    make_reference,
)
from platoon_env.scenarios import SCENARIOS, RandomizationConfig
from platoon_env.uncertainty import UNCERTAINTY_FAMILIES, get_uncertainty_family, make_forcing
from platoon_env.vector_env import split_env_kwargs

# Table I of the paper (docs/model.md, the plant): (a1, a2, b1, p0, v0), row 0 the leader.
TABLE_I = np.array(
    [
        [-0.25, -0.5, 1.0, 1.0, -1.0],
        [-1.25, 1.0, 0.5, 1.0, 0.0],
        [-0.5, 2.5, 0.75, -1.0, 0.5],
        [-0.75, 2.0, 1.5, 1.0, 0.0],
        [-1.5, 2.5, 1.0, -1.0, 1.0],
        [-1.0, 2.0, 1.0, -0.5, 1.0],
        [-0.75, 1.0, 0.5, 0.0, -1.0],
    ]
)


# -- EnvConfig ------------------------------------------------------------------------------------
def test_env_config_defaults_and_derived():
    cfg = EnvConfig()
    assert cfg.control_period == 0.01 and cfg.substeps == 1 and cfg.action_repeat == 1
    assert cfg.decision_period == 0.01 and cfg.max_cycles == 4000
    cfg = EnvConfig(action_repeat=5, horizon=20.0)
    assert cfg.decision_period == pytest.approx(0.05) and cfg.max_cycles == 400
    assert from_dict(EnvConfig, {"u_max": 3.0}, horizon=2.0) == EnvConfig(u_max=3.0, horizon=2.0)
    assert replace(cfg, u_max=7.0) == EnvConfig(action_repeat=5, horizon=20.0, u_max=7.0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.u_max = 1.0  # type: ignore[misc]


def test_env_kwargs_are_routed_to_config_or_scenario():
    scenario, cfg = split_env_kwargs(
        "random", {"u_max": 5.0}, {"horizon": 3.0, "n_followers": 3, "uncertainty": "none"}
    )
    assert cfg == EnvConfig(u_max=5.0, horizon=3.0)
    assert scenario.randomization.n_followers == (3, 3) and scenario.uncertainty == "none"
    env = platoon_v0.parallel_env(scenario="paper", u_max=2.0, reference=0.5, max_cycles=9)
    assert env.config.u_max == 2.0 and env.scenario.reference == Constant(0.5)
    assert env.max_cycles == 9


# -- reference signals ----------------------------------------------------------------------------
T = np.linspace(-1.0, 45.0, 4601)


@pytest.mark.parametrize(
    "signal, times, values",
    [
        (Constant(2.5), [0.0, 7.0], [2.5, 2.5]),
        (Step(time=5.0, before=-1.0, after=3.0), [0.0, 4.999, 5.0, 9.0], [-1.0, -1.0, 3.0, 3.0]),
        (SquareWave(2.0, 4.0, 0.5), [0.0, 1.9, 2.0, 3.9, 4.0], [2.5, 2.5, -1.5, -1.5, 2.5]),
        (Sine(2.0, 0.25, 1.0, 0.0), [0.0, 1.0, 2.0, 3.0], [1.0, 3.0, 1.0, -1.0]),
        (MultiSine((1.0, 0.5), (0.25, 0.5), 0.0), [1.0, 0.5], [1.0, np.sqrt(0.5) + 0.5]),
        (PiecewiseLinear((0.0, 10.0), (0.0, 2.0)), [-5.0, 0.0, 2.5, 10.0, 99.0], [0, 0, 0.5, 2, 2]),
    ],
)
def test_reference_values(signal, times, values):
    np.testing.assert_allclose(signal(np.array(times)), values, atol=1e-12)
    # Vectorized: any array shape in, the same shape out, element by element.
    grid = T.reshape(43, 107)
    out = signal(grid)
    assert out.shape == grid.shape
    np.testing.assert_array_equal(out.ravel(), signal(T))
    assert np.ndim(signal(np.float64(1.0))) == 0
    # ``bound`` bounds |r|; it is the sup (attained to the grid's resolution) except for a
    # multisine, whose peaks need not line up (its bound is the sum of the amplitudes).
    assert np.abs(out).max() <= signal.bound + 1e-12
    if not isinstance(signal, MultiSine):
        assert np.abs(out).max() >= 0.95 * signal.bound
    assert signal.is_constant == isinstance(signal, Constant)


def test_make_reference():
    assert make_reference(2) == Constant(2.0)
    assert make_reference("sine") == Sine()
    assert make_reference({"kind": "step", "time": 1.0}) == Step(time=1.0)
    assert make_reference({"value": 3.0}) == Constant(3.0)
    s = SquareWave(period=3.0)
    assert make_reference(s) is s
    assert set(REFERENCES) >= {
        "constant",
        "step",
        "square",
        "sine",
        "multisine",
        "piecewise_linear",
    }


# -- uncertainty families -------------------------------------------------------------------------
FAMILIES = sorted(UNCERTAINTY_FAMILIES)


def test_family_registry():
    assert set(FAMILIES) >= {"none", "sin_tanh", "saturation", "gaussian", "friction"}
    assert get_uncertainty_family("sin_tanh").name == "sin_tanh"


@pytest.mark.parametrize("name", FAMILIES)
def test_uncertainty_bounded_and_lipschitz(name):
    """``|f| <= bound`` on states far and near, and ``|f(x) - f(y)| <= L |x - y|`` on random
    pairs (near pairs estimate the local slope, so the estimate approaches ``L``)."""
    family = get_uncertainty_family(name)
    rng = np.random.default_rng(0)
    c = rng.uniform(-1.0, 1.0, size=(50, 2))
    bound, lip = family.bound(c), family.lipschitz(c)
    assert bound.shape == lip.shape == (50,)
    x = rng.normal(scale=rng.choice([0.3, 3.0, 300.0], size=(2000, 1, 1)), size=(2000, 50, 2))
    f = family(x[..., 0], x[..., 1], c)
    assert f.shape == (2000, 50) and np.isfinite(f).all()
    assert np.all(np.abs(f) <= bound + 1e-12)
    y = x + rng.normal(scale=rng.choice([1e-4, 0.1, 2.0], size=(2000, 1, 1)), size=x.shape)
    g = family(y[..., 0], y[..., 1], c)
    slope = np.abs(f - g) / np.linalg.norm(x - y, axis=-1)
    assert np.all(slope <= lip * (1 + 1e-6) + 1e-12)
    if name == "none":
        assert np.all(f == 0) and np.all(bound == 0) and np.all(lip == 0)
        assert make_forcing(family, np.ones(50), c) is None
    else:
        assert np.abs(f).max() > 0.5 * bound.max()
        assert np.all(slope.max(axis=0) >= 0.3 * lip)  # the constant is not grossly loose
        forcing = make_forcing(family, np.full(50, 2.0), c)
        np.testing.assert_allclose(forcing(x[0, :, 0], x[0, :, 1]), 2.0 * f[0], rtol=1e-12)
        assert make_forcing(family, np.ones(50), np.zeros((50, 2))) is None


def test_default_family_formula():
    family = get_uncertainty_family("sin_tanh")
    p, v, c = np.array([0.3, -2.0]), np.array([1.5, 0.2]), np.array([[0.5, 0.3], [-0.4, 0.5]])
    np.testing.assert_allclose(
        family(p, v, c), c[:, 0] * np.sin(p) + c[:, 1] * np.tanh(v), rtol=1e-15
    )


# -- scenarios ------------------------------------------------------------------------------------
def test_scenario_registry():
    assert set(SCENARIOS) >= {
        "paper",
        "paper-estimation",
        "paper-comm-loss",
        "paper-dag",
        "random",
        "random-size",
    }
    for name, scenario in SCENARIOS.items():
        assert make_scenario(name) is scenario and scenario.name == name


@pytest.mark.parametrize("name", ["paper", "paper-estimation", "paper-comm-loss", "paper-dag"])
def test_fixed_scenarios_use_table_i(name):
    env = platoon_v0.parallel_env(scenario=name)
    env.reset(seed=0)
    plant = env.plant
    got = np.column_stack([plant.a1, plant.a2, plant.b1, plant.x0])
    assert np.array_equal(got, TABLE_I)
    assert np.array_equal(env.vehicle_states(), TABLE_I[:, 3:])
    assert env.scenario.reference == Constant(1.0) and plant.family.name == "sin_tanh"
    graph = env.graph
    topology = "dag" if name == "paper-dag" else "chain"
    assert {(j, i) for j, i, _ in graph.edges()} == {
        (j, i) for j, i, _ in CommunicationGraph.named(topology, 6).edges()
    }
    follower_links = graph.communicated[1:, 1:][graph.adjacency[1:, 1:] > 0]
    assert follower_links.all() == (name != "paper-estimation")
    assert not follower_links.any() == (name == "paper-estimation")
    assert env.scenario.comm_loss_prob == (0.3 if name == "paper-comm-loss" else 0.0)
    # Sampling a fixed scenario draws no random numbers.
    rng = np.random.default_rng(5)
    before = rng.bit_generator.state
    env.scenario.sample(rng)
    assert rng.bit_generator.state == before


def open_loop_unstable(a1: np.ndarray, a2: np.ndarray) -> np.ndarray:
    """Largest real part of the eigenvalues of ``[[0, 1], [a1, a2]]``, per vehicle."""
    matrices = np.zeros((len(a1), 2, 2))
    matrices[:, 0, 1] = 1.0
    matrices[:, 1, 0] = a1
    matrices[:, 1, 1] = a2
    return np.linalg.eigvals(matrices).real.max(axis=1)


@pytest.mark.parametrize(
    "name, overrides",
    [
        ("random", {}),
        ("random-size", {}),
        ("random", {"n_followers": (1, 12), "max_in_degree": 3, "a1": (0.1, 2.0), "a2": (-2, 2)}),
        ("random", {"topologies": ("leader_broadcast", "random"), "b1": (0.1, 5.0)}),
    ],
)
def test_every_random_draw_is_valid(name, overrides):
    """300 draws: parameters in their ranges, b1 > 0, every follower open-loop unstable, the
    graph satisfies Assumption 3 (it was validated when built) with in-degree <= max_in_degree,
    the leader is the paper's reference model."""
    scenario = make_scenario(name, **overrides)
    cfg = scenario.randomization
    rng = np.random.default_rng(0)
    sizes, topologies = set(), set()
    for _ in range(300):
        inst = scenario.sample(rng)
        plant, graph = inst.plant, inst.graph
        n = plant.n_followers
        sizes.add(n)
        topologies.add(graph.name)
        assert cfg.n_followers[0] <= n <= cfg.n_followers[1] and graph.n_followers == n
        np.testing.assert_array_equal(
            np.column_stack([plant.a1, plant.a2, plant.b1, plant.x0])[0], TABLE_I[0]
        )
        for key, values in (("a1", plant.a1), ("a2", plant.a2), ("b1", plant.b1)):
            low, high = getattr(cfg, key)
            assert np.all((low <= values[1:]) & (values[1:] <= high)), key
        assert np.all(plant.b1 > 0)
        assert np.all(open_loop_unstable(plant.a1[1:], plant.a2[1:]) > 0)
        assert np.all(open_loop_unstable(plant.a1[:1], plant.a2[:1]) < 0)  # the leader
        assert np.all((cfg.position[0] <= plant.x0[1:, 0]) & (plant.x0[1:, 0] <= cfg.position[1]))
        assert np.all((cfg.velocity[0] <= plant.x0[1:, 1]) & (plant.x0[1:, 1] <= cfg.velocity[1]))
        c = plant.coefficients
        assert np.all(c[0] == 0)
        assert np.all((cfg.coefficient[0] <= c[1:]) & (c[1:] <= cfg.coefficient[1]))
        assert graph.max_in_degree <= cfg.max_in_degree
        assert graph.name in (*cfg.topologies,)
        assert {v for path in graph.paths_from_leader for v in path} == set(range(n + 1))
    assert sizes == set(range(cfg.n_followers[0], cfg.n_followers[1] + 1))
    assert len(topologies) > 1


def test_random_topologies_respect_max_in_degree():
    """Named topologies whose in-degree exceeds max_in_degree are never drawn."""
    scenario = make_scenario("random", max_in_degree=1)
    rng = np.random.default_rng(1)
    names = {scenario.sample(rng).graph.name for _ in range(200)}
    assert "dag" not in names and "two_predecessor" not in names
    assert names == {"chain", "star", "tree", "random"}
    assert set(RandomizationConfig().topologies) <= {*TOPOLOGIES, "random"}


def test_make_scenario_overrides():
    s = make_scenario("random", n_followers=3, uncertainty="gaussian", reference="sine")
    assert s.randomization.n_followers == (3, 3) and s.uncertainty == "gaussian"
    assert s.reference == Sine() and s.name == "random"
    s = make_scenario({"scenario": "paper", "graph": "star"})
    assert s.graph == "star" and s.vehicles == SCENARIOS["paper"].vehicles
    s = make_scenario({"name": "mine", "comm_loss_prob": 0.1})
    assert s.name == "mine" and s.comm_loss_prob == 0.1
    assert make_scenario(s) is s
    assert make_scenario("paper", observation_slots=3).neighbor_slots == 3
    env = platoon_v0.parallel_env(scenario="paper", observation_slots=3)
    assert env.observation_space("follower_1").shape == (9 + 5 * 3,)


# -- observation layout ---------------------------------------------------------------------------
@pytest.mark.parametrize("slots", [0, 1, 3])
def test_observation_layout_split(slots):
    layout = ObservationLayout(slots)
    assert layout.size == 9 + 5 * slots and len(layout.names()) == layout.size
    obs = np.arange(2 * layout.size, dtype=np.float32).reshape(2, layout.size)
    parts = layout.split(obs)
    assert parts["own_state"].tolist() == obs[:, 0:2].tolist()
    assert parts["own_input"].tolist() == obs[:, 2].tolist()
    assert parts["sync_error"].tolist() == obs[:, 3:5].tolist()
    assert parts["leader_weight"].tolist() == obs[:, 5].tolist()
    assert parts["leader_state"].tolist() == obs[:, 6:8].tolist()
    assert parts["reference"].tolist() == obs[:, 8].tolist()
    for k in range(slots):
        base = 9 + 5 * k
        assert parts["neighbor_weight"][:, k].tolist() == obs[:, base].tolist()
        assert parts["neighbor_state"][:, k].tolist() == obs[:, base + 1 : base + 3].tolist()
        assert parts["input_received"][:, k].tolist() == obs[:, base + 3].tolist()
        assert parts["neighbor_input"][:, k].tolist() == obs[:, base + 4].tolist()
    assert sum(np.prod(p.shape[1:], dtype=int) for p in parts.values()) == layout.size
    with pytest.raises(ValueError, match=f"size {layout.size}"):
        layout.split(np.zeros(layout.size + 1))
