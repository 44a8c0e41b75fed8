"""Every bad input is a documented error whose message names the problem, and loses nothing.

Actions (``ValueError`` naming the agent; ``gymnasium.error.ResetNeeded`` out of an episode),
env arguments, graphs (Assumption 3 and malformed input: ``ValueError`` naming the vehicles or
edge) and configs (unknown keys, out-of-range values: ``ValueError`` naming the field). A rejected
step changes nothing: the next valid step gives exactly what it would have given without the bad
call. Out-of-range finite actions are clipped: bitwise the trajectory of the bound.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from gymnasium.error import ResetNeeded

from platoon_env import EnvConfig, platoon_v0
from platoon_env.config import from_dict
from platoon_env.effects import CommDelay, CommLoss
from platoon_env.graph import CommunicationGraph
from platoon_env.parameters import PlantParameters
from platoon_env.reference import (
    Constant,
    MultiSine,
    PiecewiseLinear,
    Sine,
    SquareWave,
    Step,
    make_reference,
)
from platoon_env.scenarios import (
    PAPER_TABLE,
    RandomizationConfig,
    ScenarioConfig,
    VehicleTable,
    make_scenario,
)
from platoon_env.uncertainty import get_uncertainty_family

ZERO = np.zeros(1, dtype=np.float32)


def live_env(scenario="paper", seed=0, steps=3, **kwargs):
    env = platoon_v0.parallel_env(scenario=scenario, **kwargs)
    env.reset(seed=seed)
    for k in range(steps):
        env.step({a: np.full(1, 0.1 * (k + 1), np.float32) for a in env.agents})
    return env


def with_action(env, agent, value):
    actions = dict.fromkeys(env.agents, ZERO)
    actions[agent] = value
    return actions


def bad_value(agent, value):
    """Valid actions for everyone but ``agent``, who gets ``value``."""
    return lambda env: with_action(env, agent, value)


F = r"\['{}'\].*finite"  # a non-finite action of that agent
# (description, make bad actions from the env, expected message pattern)
BAD_ACTIONS = [
    ("nan", bad_value("follower_3", np.array([np.nan])), F.format("follower_3")),
    ("inf", bad_value("follower_2", np.float32(np.inf)), F.format("follower_2")),
    ("-inf", bad_value("follower_6", [-math.inf]), F.format("follower_6")),
    ("shape (2,)", bad_value("follower_2", np.zeros(2)), r"follower_2 has shape \(2,\)"),
    ("shape (1, 1)", bad_value("follower_5", np.zeros((1, 1))), r"follower_5 has shape \(1, 1\)"),
    ("shape (0,)", bad_value("follower_1", np.zeros(0)), r"follower_1 has shape \(0,\)"),
    ("ragged", bad_value("follower_4", [0.1, [0.2]]), r"follower_4 is not numeric"),
    ("text", bad_value("follower_1", "fast"), r"follower_1 is not a real number"),
    ("numeric text", bad_value("follower_2", "0.5"), r"follower_2 is not a real number: '0.5'"),
    ("bytes", bad_value("follower_2", b"0.5"), r"follower_2 is not a real number: b'0.5'"),
    ("bool", bad_value("follower_4", True), r"follower_4 is not a real number: True"),
    ("bool array", bad_value("follower_5", np.array([True])), r"follower_5 is not a real number"),
    ("complex", bad_value("follower_6", 0.5 + 1j), r"follower_6 is not a real number: \(0.5\+1j\)"),
    ("huge int", bad_value("follower_3", 10**400), r"follower_3 is not a real number: 1000"),
    ("None", bad_value("follower_2", None), r"follower_2 is None"),
    (
        "missing",
        lambda env: {a: ZERO for a in env.agents if a != "follower_4"},
        r"no action for live agent\(s\) \['follower_4'\]",
    ),
    (
        "unknown",
        lambda env: {**dict.fromkeys(env.agents, ZERO), "follower_9": ZERO},
        r"unknown agent\(s\) \['follower_9'\]",
    ),
    (
        "unknown instead",
        lambda env: {**{a: ZERO for a in env.agents[1:]}, "bus": ZERO},
        r"no action for live agent\(s\) \['follower_1'\]",
    ),
    ("list", lambda env: [ZERO] * 6, r"must be a dict .* got list"),
    ("array", lambda env: np.zeros((6, 1)), r"must be a dict .* got ndarray"),
    ("none", lambda env: None, r"must be a dict .* got NoneType"),
]


@pytest.mark.parametrize("name, make, message", BAD_ACTIONS, ids=[b[0] for b in BAD_ACTIONS])
@pytest.mark.parametrize("scenario", ["paper", "paper-comm-loss"])
def test_bad_action_is_rejected_and_loses_nothing(name, make, message, scenario, same, actions):
    """The bad call raises ValueError with the message; then time, state and the rest of the
    episode (across a reset: the generator was not touched) are those of a twin env that never
    saw the bad call."""
    env, twin = live_env(scenario, max_cycles=40), live_env(scenario, max_cycles=40)
    before = (env.time, env.vehicle_states().copy(), env.state())
    with pytest.raises(ValueError, match=message):
        env.step(make(env))
    same((env.time, env.vehicle_states(), env.state()), before)
    rng_a, rng_b = np.random.default_rng(1), np.random.default_rng(1)
    for _ in range(60):
        if not env.agents:
            same(env.reset(), twin.reset())
            continue
        same(env.step(actions(rng_a, env.agents)), twin.step(actions(rng_b, twin.agents)))


def test_inactive_agent_in_variable_size_episode_is_ignored(same):
    """An action for a possible agent that is not in the episode (random-size) is ignored, as
    PettingZoo's aec_to_parallel does; TorchRL's wrapper sends one for every possible agent."""
    env, twin = (platoon_v0.parallel_env(scenario="random-size") for _ in range(2))
    env.reset(seed=0)
    twin.reset(seed=0)
    while len(env.agents) == 8:
        env.reset()
        twin.reset()
    absent = env.possible_agents[-1]
    same(
        env.step({**dict.fromkeys(env.agents, ZERO), absent: np.array([np.nan])}),
        twin.step(dict.fromkeys(twin.agents, ZERO)),
    )
    with pytest.raises(ValueError, match=r"unknown agent\(s\) \['follower_9'\]"):
        env.step({**dict.fromkeys(env.agents, ZERO), "follower_9": ZERO})


def test_actions_of_mixed_valid_shapes_are_accepted(same):
    """Scalars, 0-d arrays and arrays of shape (1,) are all valid; mixed in one dict too."""
    mixed, plain = live_env(), live_env()
    values = [0.5, np.float32(-0.25), np.array(0.75), np.array([0.125]), [1.0], np.float64(0)]
    out = mixed.step(dict(zip(mixed.agents, values)))
    ref = plain.step({a: np.array([float(np.ravel(v)[0])]) for a, v in zip(plain.agents, values)})
    same(out, ref)


def test_aec_bad_action():
    env = platoon_v0.env(scenario="paper")
    env.reset(seed=0)
    for _ in env.possible_agents[:-1]:
        env.step(ZERO)
    with pytest.raises(ValueError, match=r"\['follower_6'\].*finite"):
        env.step(np.array([np.nan], dtype=np.float32))


def test_step_before_reset_and_after_the_end():
    env = platoon_v0.parallel_env(scenario="paper", max_cycles=3)
    with pytest.raises(ResetNeeded, match="reset"):
        env.step({})
    env.reset(seed=0)
    for _ in range(3):
        env.step(dict.fromkeys(env.agents, ZERO))
    assert env.agents == []
    with pytest.raises(ResetNeeded, match="reset"):  # truncated
        env.step({})
    with pytest.raises(ResetNeeded):
        env.step(dict.fromkeys(env.possible_agents, ZERO))
    env.reset()
    env = platoon_v0.parallel_env(scenario="paper")
    env.reset(seed=0)
    while env.agents:  # open-loop unstable: full throttle diverges
        _, _, term, _, _ = env.step(dict.fromkeys(env.agents, np.ones(1, np.float32)))
    assert all(term.values())
    with pytest.raises(ResetNeeded):  # terminated
        env.step(dict.fromkeys(env.possible_agents, ZERO))


@pytest.mark.parametrize(
    "high, bound", [(7.5, 1.0), (-3.0, -1.0), (1.0000001, 1.0), (-1e300, -1.0)]
)
def test_clipping_gives_the_trajectory_of_the_bound(high, bound, same):
    """Out-of-range finite actions give bitwise the trajectory of the bound, for every step."""
    clipped, exact = live_env("paper-dag", steps=0), live_env("paper-dag", steps=0)
    rng = np.random.default_rng(0)
    for _ in range(100):
        if not clipped.agents:
            same(clipped.reset(), exact.reset())
        values = rng.uniform(-0.5, 0.5, size=6)
        values[[1, 4]] = np.nan  # placeholders for the clipped agents
        out_a = {a: np.array([high if np.isnan(v) else v]) for a, v in zip(clipped.agents, values)}
        out_b = {a: np.array([bound if np.isnan(v) else v]) for a, v in zip(exact.agents, values)}
        step_a, step_b = clipped.step(out_a), exact.step(out_b)
        same(step_a, step_b)
        assert step_a[4]["follower_2"]["applied_input"] == bound * clipped.config.u_max


# -- env arguments --------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"render_mode": "rgb"}, r"render_mode must be one of \['human', 'rgb_array'\]"),
        ({"max_cycles": 0}, r"max_cycles must be an integer in \[1, 1e\+09\]"),
        ({"max_cycles": 2.5}, r"max_cycles must be an integer in \[1, 1e\+09\]"),
        ({"max_cycles": True}, r"max_cycles must be an integer in \[1, 1e\+09\]"),
        ({"contol_period": 0.1}, r"unknown scenario key\(s\) \['contol_period'\].*env keys"),
        ({"config": [0.01]}, r"config must be an EnvConfig or a dict"),
        ({"config": {"u_maximum": 1.0}}, r"unknown EnvConfig key\(s\) \['u_maximum'\]"),
        ({"scenario": "papr"}, r"unknown scenario 'papr'; choose one of \["),
        ({"scenario": 3}, r"cannot make a scenario from 3"),
        ({"n_followers": 3}, r"\['n_followers'\] apply to randomized scenarios only"),
        ({"divergence_bound": 0.9}, r"'paper' can start at \|x\| = 1, beyond divergence_bound 0.9"),
        (
            {"scenario": "random", "velocity": (-0.5, 4.0), "divergence_bound": 3.0},
            r"'random' can start at \|x\| = 4, beyond divergence_bound 3",
        ),
    ],
)
def test_bad_env_arguments(kwargs, message):
    with pytest.raises(ValueError, match=message):
        platoon_v0.parallel_env(**kwargs)


# -- graphs ---------------------------------------------------------------------------------------
def adjacency(n, edges):
    a = np.zeros((n + 1, n + 1))
    for j, i, *w in edges:
        a[i, j] = w[0] if w else 1.0
    return a


@pytest.mark.parametrize(
    "edges, n, message",
    [
        ([(0, 1), (1, 2), (2, 3), (3, 2)], 3, r"cycle 2 -> 3 -> 2|cycle 3 -> 2 -> 3"),
        ([(0, 1), (1, 2), (4, 2), (2, 3), (3, 4)], 4, r"cycle (2|3|4) -> (2|3|4) -> (2|3|4) -> "),
        ([(0, 1), (1, 1)], 1, r"self-loop at vehicle\(s\) \[1\]"),
        ([(0, 1), (0, 2)], 3, r"follower\(s\) \[3\] cannot be reached from the leader"),
        ([(0, 1), (3, 2), (2, 3)], 3, r"cycle"),  # unreachable pair that is also a cycle
        ([(0, 1), (2, 3)], 3, r"follower\(s\) \[2, 3\] cannot be reached from the leader"),
        ([(0, 1), (1, 2, -0.5)], 2, r"edge 1 -> 2 has negative weight -0.5"),
        ([(0, 1), (1, 2, np.inf)], 2, r"weight of edge 1 -> 2 is not finite"),
        ([(0, 1), (1, 2, np.nan)], 2, r"weight of edge 1 -> 2 is not finite"),
        ([(0, 1), (2, 0), (1, 2)], 2, r"edge\(s\) from vehicle\(s\) \[2\] into the leader"),
    ],
)
def test_invalid_adjacency(edges, n, message):
    with pytest.raises(ValueError, match=message):
        CommunicationGraph(adjacency(n, edges))


def test_cycle_message_names_the_whole_cycle():
    with pytest.raises(ValueError) as info:
        CommunicationGraph(adjacency(5, [(0, 1), (1, 2), (5, 2), (2, 3), (3, 4), (4, 5)]))
    cycle = str(info.value).split("cycle ")[1].split(";")[0]
    nodes = [int(k) for k in cycle.split(" -> ")]
    assert nodes[0] == nodes[-1] and sorted(nodes[:-1]) == [2, 3, 4, 5]
    a = adjacency(5, [(0, 1), (1, 2), (5, 2), (2, 3), (3, 4), (4, 5)])
    assert all(a[i, j] > 0 for j, i in itertools.pairwise(nodes))  # printed sender -> receiver


@pytest.mark.parametrize("shape", [(3, 2), (2, 2, 2), (1, 1), (4,), ()])
def test_adjacency_wrong_shape(shape):
    with pytest.raises(ValueError, match=rf"square \(N\+1, N\+1\).*got shape {re_shape(shape)}"):
        CommunicationGraph(np.zeros(shape))


def re_shape(shape):
    return str(tuple(shape)).replace("(", r"\(").replace(")", r"\)")


@pytest.mark.parametrize(
    "edges, n, kwargs, message",
    [
        ([(0, 4)], 2, {}, r"edge \(0, 4\): vehicle 4 is not in 0..2"),
        ([(0, 1), (-1, 2)], 2, {}, r"vehicle -1 is not in 0..2"),
        ([(0, 1), (0.5, 2)], 2, {}, r"vehicle 0.5 is not in 0..2"),
        ([(0, 1), (0, 1)], 1, {}, r"edge 0 -> 1 is given twice"),
        ([(0, 1, 0.0)], 1, {}, r"edge 0 -> 1 has weight 0.0; weights must be > 0"),
        ([(0, 1, -2.0)], 1, {}, r"edge 0 -> 1 has weight -2.0"),
        ([(0, 1, 1.0, 5)], 1, {}, r"must be \(sender, receiver\) or \(sender, receiver, weight\)"),
        (
            [(0, 1), (1, 2)],
            2,
            {"communicated": [(0, 2)]},
            r"communicated link 0 -> 2 is not an edge",
        ),
        ([(0, 1)], 0, {}, r"n_followers must be an integer in \[1, 512\], got 0"),
        ([(0, 1)], 1.5, {}, r"n_followers must be an integer in \[1, 512\], got 1.5"),
        ([(0, 1)], True, {}, r"n_followers must be an integer in \[1, 512\], got True"),
    ],
)
def test_invalid_edge_lists(edges, n, kwargs, message):
    with pytest.raises(ValueError, match=message):
        CommunicationGraph.from_edges(edges, n, **kwargs)


def test_unknown_topology():
    with pytest.raises(ValueError, match=r"unknown topology 'ring'; choose one of \['chain'"):
        CommunicationGraph.named("ring", 3)


# -- configs --------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "field, values",
    [
        ("control_period", [0.0, -0.01, math.nan, math.inf, "0.01", True, None]),
        ("substeps", [0, -1, 1.5, True, "2"]),
        ("action_repeat", [0, 2.0, False]),
        ("horizon", [0.0, -1.0, math.nan, math.inf]),
        ("u_max", [0.0, -1.0, math.inf, 1e31]),
        ("position_weight", [-1.0, math.nan, math.inf]),
        ("velocity_weight", [-1e-9]),
        ("effort_weight", [-0.1, "1e-3"]),
        ("divergence_bound", [0.0, -5.0, math.nan, 1e31, "50"]),
        ("termination_penalty", [-1.0, math.nan, "remaining", True, None]),
        ("reward_scale", [0.0, -1.0, math.inf, "1", False]),
    ],
)
def test_env_config_out_of_range(field, values):
    """A wrong type is a TypeError, a value out of range a ValueError; both name the field."""
    for value in values:
        with pytest.raises((ValueError, TypeError), match=field):
            EnvConfig(**{field: value})
        with pytest.raises((ValueError, TypeError), match=field):  # through the env's keywords
            platoon_v0.parallel_env(**{field: value})


def test_env_config_takes_numpy_scalars():
    config = EnvConfig(control_period=np.float32(0.02), substeps=np.int64(2), u_max=np.float64(10))
    assert type(config.control_period) is float and config.control_period == float(np.float32(0.02))
    assert type(config.substeps) is int and config.substeps == 2


def test_env_config_horizon_shorter_than_a_decision():
    with pytest.raises(ValueError, match=r"horizon 0.02 s is shorter than one decision period"):
        EnvConfig(horizon=0.02, action_repeat=3)
    with pytest.raises(ValueError, match=r"unknown EnvConfig key\(s\) \['dt'\]; valid keys"):
        from_dict(EnvConfig, {"dt": 0.1})


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"vehicles": None}, r"exactly one of vehicles \(fixed\) or randomization"),
        ({"randomization": RandomizationConfig()}, r"exactly one of vehicles"),
        ({"effects": "comm_loss"}, r"effects must be a sequence of effect specs"),
        ({"effects": ({"kind": "jitter"},)}, r"unknown effect kind 'jitter'; choose one of"),
        ({"effects": ({"kind": "comm_delay", "steps": 2},)}, r"bad fields for effect"),
        ({"effects": (0.3,)}, r"an effect must be an effect spec or a dict"),
        (
            {"effects": (CommLoss(0.1), CommLoss(0.2))},
            r"effects repeat a kind: \['comm_loss_prob'\]",
        ),
        ({"effects": (CommDelay(np.zeros((3, 3), int)),)}, r"comm_delay matrix must be \(7, 7\)"),
        ({"inputs_communicated": "false"}, r"inputs_communicated must be True or False"),
        ({"inputs_communicated": "no"}, r"inputs_communicated must be True or False"),
        ({"inputs_communicated": 0}, r"inputs_communicated must be True or False"),
        ({"vehicles": 5}, r"vehicles must be a VehicleTable or a dict"),
        ({"graph": [[0, 0], [1, 0]]}, r"cannot be reached|has 1 followers|as many followers"),
        ({"graph": np.eye(7)}, r"self-loop"),
        ({"graph": 3.0}, r"graph: adjacency must be a square"),
        ({"reference": 1e300}, r"reference must be in \[-1e\+06, 1e\+06\]"),
        ({"reference": {"kind": "constant", "value": "1"}}, r"Constant.value must be a real"),
        ({"uncertainty": "cubic"}, r"unknown uncertainty family 'cubic'; choose one of \["),
        ({"graph": "ring"}, r"unknown graph 'ring'; choose one of \["),
        ({"graph": "random"}, r'graph="random" needs a randomization'),
        (
            {"graph": CommunicationGraph.named("chain", 6), "inputs_communicated": False},
            r"inputs_communicated applies to named graphs",
        ),
        ({"graph": CommunicationGraph.named("chain", 4)}, r"needs fixed vehicles with as many"),
        ({"coefficients": ((0.1, 0.2),) * 5}, r"coefficients must be 6 \(c1, c2\) pairs"),
        ({"coefficients": ((0.1, 0.2, 0.3),) * 6}, r"coefficients must be 6 \(c1, c2\) pairs"),
        ({"coefficients": ((math.nan, 0.2),) * 6}, r"coefficients\[0\] must be finite"),
        ({"observation_slots": -1}, r"observation_slots must be an integer in \[0, 512\]"),
        ({"observation_slots": 1.5}, r"observation_slots must be an integer, got 1.5"),
        ({"graph": "dag", "observation_slots": 1}, r"observation_slots=1 is smaller than .* 2"),
        ({"reference": "ramp"}, r"unknown reference kind 'ramp'"),
    ],
)
def test_scenario_config_invalid(kwargs, message):
    with pytest.raises((ValueError, TypeError), match=message):
        ScenarioConfig(**kwargs)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"comm_loss_prob": -0.1}, r"comm_loss_prob must be in \[0, 1\]"),
        ({"comm_loss_prob": 1.5}, r"comm_loss_prob must be in \[0, 1\]"),
        ({"comm_loss_prob": math.nan}, r"comm_loss_prob must be finite"),
        ({"comm_loss_prob": "0.3"}, r"comm_loss_prob must be a real number, got '0.3'"),
        ({"comm_loss_prob": True}, r"comm_loss_prob must be a real number, got True"),
        ({"quantization": -0.1}, r"quantization must be in \[0, 1000\]"),
        ({"quantization": (0.1, 0.2, 0.3)}, r"quantization must be a number or \(q_p, q_v\)"),
    ],
)
def test_effect_keywords_invalid(kwargs, message):
    with pytest.raises((ValueError, TypeError), match=message):
        make_scenario("paper", **kwargs)


def test_scenario_overrides_invalid():
    with pytest.raises(ValueError, match=r"unknown scenario key\(s\) \['topology'\]; valid keys"):
        make_scenario("random", topology="chain")
    with pytest.raises(ValueError, match=r"coefficients are drawn in a randomized scenario"):
        make_scenario("random", coefficients=((0.1, 0.1),) * 6)
    with pytest.raises(ValueError, match=r"unknown ScenarioConfig key\(s\) \['vehicle'\]"):
        make_scenario({"vehicle": None})
    with pytest.raises(ValueError, match=r"max_in_degree must be an integer in \[1, 512\]"):
        make_scenario("random", max_in_degree=0)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"n_followers": (0, 3)}, r"n_followers must be >= 1"),
        ({"n_followers": (2.5, 3)}, r"n_followers\[0\] must be an integer, got 2.5"),
        ({"n_followers": (4, math.inf)}, r"n_followers\[1\] must be an integer, got inf"),
        ({"n_followers": (5, 3)}, r"n_followers must have low <= high"),
        ({"n_followers": 6}, r"n_followers must be a \(low, high\) pair"),
        ({"a1": (math.nan, 1.0)}, r"a1\[0\] must be finite"),
        ({"a2": (1.0, 2.0, 3.0)}, r"a2 must be a \(low, high\) pair"),
        ({"position": (1.0, -1.0)}, r"position must have low <= high"),
        ({"velocity": (0.0, math.inf)}, r"velocity\[1\] must be finite"),
        ({"velocity": (0.0, "1")}, r"velocity\[1\] must be a real number"),
        ({"require_unstable": "no"}, r"require_unstable must be True or False"),
        ({"coefficient": "small"}, r"coefficient must be a \(low, high\) pair"),
        ({"b1": (0.0, 1.0)}, r"b1 range must be > 0"),
        ({"b1": (-1.0, 1.0)}, r"b1 range must be > 0"),
        ({"a1": (-1.0, -0.5), "a2": (-2.0, -1.0)}, r"can draw an open-loop stable follower"),
        ({"a1": (-1.0, -0.5), "a2": (0.0, 1.0)}, r"can draw an open-loop stable follower"),
        ({"topologies": ("ring",)}, r"unknown topologies \['ring'\]"),
        ({"topologies": ()}, r"unknown topologies \[\]"),
        ({"max_in_degree": 0}, r"max_in_degree must be an integer in \[1, 512\]"),
        ({"max_in_degree": 1.5}, r"max_in_degree must be an integer, got 1.5"),
        ({"max_in_degree": True}, r"max_in_degree must be an integer, got True"),
        ({"topologies": ("dag",), "max_in_degree": 1}, r"no topology of \('dag',\) has .* <= 1"),
    ],
)
def test_randomization_config_invalid(kwargs, message):
    with pytest.raises((ValueError, TypeError), match=message):
        RandomizationConfig(**kwargs)


def test_stable_ranges_allowed_when_asked():
    cfg = RandomizationConfig(a1=(-1.0, -0.5), a2=(-2.0, -1.0), require_unstable=False)
    assert cfg.a2 == (-2.0, -1.0)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"a1": (0.0,)}, r"needs the leader and at least one follower"),
        ({"a2": (0.0,) * 6}, r"VehicleTable.a2 has 6 entries, a1 has 7"),
        ({"b1": (1.0, 0.5, -0.75, 1.5, 0.0, 1.0, 0.5)}, r"vehicle\(s\) \[2, 4\] have b1 <= 0"),
        ({"x0": ((1.0, 0.0, 2.0),) * 7}, r"x0 entry must be \(position, velocity\)"),
        ({"a1": (math.nan,) * 7}, r"VehicleTable.a1\[0\] must be finite"),
        ({"a1": 5}, r"VehicleTable.a1 must be a sequence"),
        ({"x0": (("1", 0.0),) * 7}, r"VehicleTable.x0\[0\]\[0\] must be a real number"),
    ],
)
def test_vehicle_table_invalid(kwargs, message):
    fields = {k: getattr(PAPER_TABLE, k) for k in ("a1", "a2", "b1", "x0")}
    with pytest.raises((ValueError, TypeError), match=message):
        VehicleTable(**{**fields, **kwargs})


def test_plant_parameters_invalid():
    ok = {
        "a1": np.zeros(3),
        "a2": np.zeros(3),
        "b1": np.ones(3),
        "x0": np.zeros((3, 2)),
        "family": get_uncertainty_family("sin_tanh"),
        "coefficients": np.zeros((3, 2)),
    }
    cases = [
        ({"a2": np.zeros(4)}, r"a2 has shape \(4,\), a1 has \(3,\)"),
        ({"x0": np.zeros((3, 3))}, r"x0 and coefficients must have shape \(3, 2\)"),
        ({"b1": np.array([1.0, 0.0, 1.0])}, r"b1 must be > 0 for every vehicle"),
        ({"a1": np.array([0.0, np.nan, 0.0])}, r"plant parameter a1 must be finite"),
        ({"coefficients": np.ones((3, 2))}, r"the leader \(index 0\) has no uncertainty"),
    ]
    for change, message in cases:
        with pytest.raises(ValueError, match=message):
            PlantParameters(**{**ok, **change})


@pytest.mark.parametrize(
    "make, message",
    [
        (lambda: Constant(math.nan), r"Constant.value must be finite"),
        (lambda: Step(time=math.inf), r"Step.time must be finite"),
        (lambda: SquareWave(period=0.0), r"SquareWave.period must be > 0 s"),
        (lambda: SquareWave(amplitude=math.nan), r"SquareWave.amplitude must be finite"),
        (lambda: Sine(frequency=-1.0), r"Sine.frequency must be >= 0 Hz"),
        (lambda: Sine(phase=math.inf), r"Sine.phase must be finite"),
        (lambda: MultiSine((1.0,), (0.1, 0.2)), r"as many amplitudes as frequencies"),
        (lambda: MultiSine((), ()), r"as many amplitudes as frequencies \(at least one\)"),
        (lambda: MultiSine((math.nan,), (0.1,)), r"MultiSine.amplitudes must be finite"),
        (lambda: PiecewiseLinear((0.0, 2.0, 1.0), (0, 1, 2)), r"times must be strictly increasing"),
        (lambda: PiecewiseLinear((0.0, 0.0), (0, 1)), r"times must be strictly increasing"),
        (lambda: PiecewiseLinear((0.0, 1.0), (0.0,)), r"as many times as values"),
        (lambda: make_reference("ramp"), r"unknown reference kind 'ramp'; choose one of \["),
        (lambda: make_reference({"kind": "sine", "amp": 1}), r"unknown key\(s\) \['amp'\]"),
        (lambda: make_reference([1.0]), r"reference must be a number, a kind name, a dict"),
        (lambda: make_reference(True), r"reference must be a number, a kind name, a dict"),
        (lambda: get_uncertainty_family("cubic"), r"unknown uncertainty family 'cubic'"),
    ],
)
def test_invalid_signals_and_families(make, message):
    with pytest.raises((ValueError, TypeError), match=message):
        make()


# -- strict types at every public entry (numbers from real numbers, booleans from booleans) ------
@pytest.mark.parametrize(
    "make, message",
    [
        (lambda: CommunicationGraph.from_edges([(0, 1), (math.inf, 2)], 2), r"vehicle inf is not"),
        (
            lambda: CommunicationGraph.from_edges([(0, 1), (1, 2)], 2, communicated=[(5, 9)]),
            r"communicated link \(5, 9\) must be \(sender, receiver\) with vehicles in 0..2",
        ),
        (
            lambda: CommunicationGraph(adjacency(2, [(0, 1), (1, 2)]), np.ones((2, 2), bool)),
            r"communicated must be True/False or a bool array of shape \(3, 3\)",
        ),
        (
            lambda: CommunicationGraph(adjacency(2, [(0, 1), (1, 2)]), "yes"),
            r"communicated must be True/False",
        ),
        (lambda: CommunicationGraph(np.eye(3, dtype=bool)), r"adjacency must be a matrix of real"),
        (lambda: CommunicationGraph.named("chain", math.inf), r"n_followers must be an integer in"),
        (lambda: make_scenario("random", n_followers=(4, math.inf)), r"n_followers\[1\] must be"),
        (lambda: platoon_v0.parallel_env(inputs_communicated="no"), r"inputs_communicated must be"),
        (lambda: platoon_v0.parallel_env(comm_loss_prob=True), r"comm_loss_prob must be a real"),
        (lambda: platoon_v0.parallel_env().reset(seed=True), r"seed must be an integer >= 0"),
        (lambda: platoon_v0.parallel_env().reset(seed=-1), r"seed must be an integer >= 0"),
        (lambda: platoon_v0.parallel_env().reset(seed=1.0), r"seed must be an integer >= 0"),
        (lambda: platoon_v0.vector_env(2).reset(seed=True), r"seed must be an int"),
        (lambda: platoon_v0.vector_env(2).reset(seed=[0, False]), r"seeds must be integers"),
    ],
)
def test_strict_types_and_ranges(make, message):
    with pytest.raises((ValueError, TypeError), match=message):
        make()


def test_numpy_scalars_and_arrays_are_welcome(same):
    """np.float32 settings, np.int64 seeds and adjacency matrices: the same env as plain ones."""
    plain = platoon_v0.parallel_env(scenario="paper-dag", comm_loss_prob=0.3)
    numpy = platoon_v0.parallel_env(
        scenario="paper",
        graph=CommunicationGraph.named("dag", 6).adjacency,
        comm_loss_prob=np.float32(0.3),
        control_period=np.float64(0.01),
    )
    same(plain.reset(seed=3), numpy.reset(seed=np.int64(3)))
    for _ in range(20):
        actions = dict.fromkeys(plain.agents, np.full(1, 0.1, np.float32))
        same(plain.step(actions), numpy.step(actions))


def test_reset_policy_mask_is_checked():
    from baselines import make_policy

    env = platoon_v0.vector_env(3)
    env.reset(seed=0)
    policy = make_policy("mrac")
    env.reset_policy(policy)
    with pytest.raises(ValueError, match=r"mask must be a bool array of shape \(3,\)"):
        env.reset_policy(policy, np.array([True, False]))
    with pytest.raises(ValueError, match=r"platoon indices must be in \[0, 3\)"):
        env.reset_policy(policy, np.array([0, 5]))


def test_float32_batch_clips_large_finite_actions():
    env = platoon_v0.vector_env(2, dtype=np.float32)
    env.reset(seed=0)
    actions = np.zeros((2, 6, 1))
    actions[1, 2] = 1e39  # finite in float64, inf in float32: still a large finite action
    _, _, _, _, info = env.step(actions)
    assert info["applied_input"][1, 2] == env.config.u_max


# -- limits: a value that would overflow later is refused when it is given ---------------------
@pytest.mark.parametrize(
    ("make", "error", "message"),
    [
        (
            lambda: platoon_v0.parallel_env(graph=np.diag(np.full(6, 1e308), -1)),
            ValueError,
            r"weight 1e\+308; weights must be in \[0, 1e\+06\]",
        ),
        (
            lambda: platoon_v0.parallel_env(u_max=1e30, effort_weight=1e12),
            ValueError,
            r"effort_weight \* u_max\*\*2 = 1e\+72 per second; at most 1e\+30",
        ),
        (
            lambda: platoon_v0.parallel_env(divergence_bound=1e30, error_scale=None),
            ValueError,
            r"rewards must stay finite in float32",
        ),
        (
            lambda: platoon_v0.parallel_env(control_period=5e-324),
            ValueError,
            r"steps; at most 1e\+09",
        ),
        (
            lambda: platoon_v0.parallel_env(horizon=1e7, control_period=1e-6),
            ValueError,
            r"1e\+13 steps; at most 1e\+09",
        ),
        (lambda: platoon_v0.parallel_env(max_cycles=10**30), ValueError, r"max_cycles must be an"),
        (lambda: platoon_v0.vector_env(2, dtype="bogus"), ValueError, r"dtype must be np.float64"),
        (lambda: platoon_v0.vector_env(2, dtype=None), ValueError, r"dtype must be np.float64"),
        (
            lambda: CommunicationGraph.named("chain", 10**6),
            ValueError,
            r"n_followers must be an integer in \[1, 512\]",
        ),
    ],
)
def test_values_that_would_overflow_later_are_refused(make, error, message):
    with pytest.raises(error, match=message):
        make()


def test_numpy_integers_are_integers():
    env = platoon_v0.parallel_env(max_cycles=np.int64(10))
    assert env.max_cycles == 10
    env = platoon_v0.parallel_env(scenario="random", n_followers=np.int64(5))
    assert env.reset(seed=0) and len(env.agents) == 5


@pytest.mark.parametrize("seed", [math.nan, True, 1.5, "3"])
def test_training_seeds_are_integers(seed):
    from platoon_env.suite import check_training_seed

    with pytest.raises((TypeError, ValueError), match="seed must be an integer"):
        check_training_seed(seed)


@pytest.mark.parametrize("action", [np.array([True] * 6), np.array(["0.1"] * 6)])
def test_the_centralized_env_takes_real_actions_only(action):
    from platoon_env import PlatoonCentralizedEnv

    env = PlatoonCentralizedEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="real numbers"):
        env.step(action)
