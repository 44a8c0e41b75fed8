"""Property tests (hypothesis) over random valid configs: EnvConfig fields in their ranges and
scenario overrides (topology, uncertainty family, reference signal, input communication, comm
loss, randomization ranges). For every draw the env runs a short random-action rollout across
episode ends; observations are float32, finite and in their space, rewards finite and <= 0, the
applied input is the clipped, scaled action, and ``state()`` is finite."""

from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from platoon_env import platoon_v0
from platoon_env.graph import TOPOLOGIES
from platoon_env.uncertainty import UNCERTAINTY_FAMILIES

SETTINGS = settings(
    max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow], derandomize=True
)


def ordered_pair(low, high, integers=False):
    number = st.integers(low, high) if integers else st.floats(low, high)
    return st.tuples(number, number).map(lambda pair: tuple(sorted(pair)))


def signal(kind, **fields):
    return st.fixed_dictionaries({"kind": st.just(kind), **fields})


references = st.one_of(
    signal("constant", value=st.floats(-3, 3)),
    signal("step", time=st.floats(0, 2), before=st.floats(-2, 2), after=st.floats(-2, 2)),
    signal(
        "square", amplitude=st.floats(-2, 2), period=st.floats(0.05, 5), offset=st.floats(-1, 1)
    ),
    signal(
        "sine",
        amplitude=st.floats(-2, 2),
        frequency=st.floats(0, 3),
        offset=st.floats(-1, 1),
        phase=st.floats(-4, 4),
    ),
    signal("multisine"),
    st.lists(st.floats(-2, 2), min_size=1, max_size=4).map(
        lambda v: {
            "kind": "piecewise_linear",
            "times": [0.3 * k for k in range(len(v))],
            "values": v,
        }
    ),
)

env_configs = st.fixed_dictionaries(
    {
        "control_period": st.floats(0.002, 0.1),
        "substeps": st.integers(1, 4),
        "action_repeat": st.integers(1, 5),
        "u_max": st.floats(0.1, 1e3),
        "position_weight": st.floats(0, 10),
        "velocity_weight": st.floats(0, 10),
        "effort_weight": st.floats(0, 1),
        # >= 3: every drawn initial state (|x0| <= 3) starts inside the bound (else an error)
        "divergence_bound": st.floats(3.0, 1e6),
    }
)

common = {
    "uncertainty": st.sampled_from(sorted(UNCERTAINTY_FAMILIES)),
    "reference": references,
    "comm_loss_prob": st.one_of(st.just(0.0), st.floats(0, 1)),
    "inputs_communicated": st.booleans(),
}

fixed_scenarios = st.fixed_dictionaries(
    {
        "scenario": st.sampled_from(["paper", "paper-estimation", "paper-comm-loss", "paper-dag"]),
        "graph": st.sampled_from(TOPOLOGIES),
        **common,
    }
)

random_scenarios = st.fixed_dictionaries(
    {
        "scenario": st.sampled_from(["random", "random-size"]),
        "n_followers": st.tuples(st.integers(1, 4), st.integers(0, 5)).map(
            lambda t: (t[0], sum(t))
        ),
        "a1": ordered_pair(-3, 3),
        "a2": ordered_pair(0.01, 3),
        "b1": ordered_pair(0.05, 3),
        "position": ordered_pair(-3, 3),
        "velocity": ordered_pair(-3, 3),
        "coefficient": ordered_pair(-1, 1),
        "topologies": st.lists(
            st.sampled_from([*TOPOLOGIES, "random"]), min_size=1, unique=True
        ).map(lambda t: (*t, "random") if "random" not in t else tuple(t)),
        "max_in_degree": st.integers(1, 3),
        **common,
    }
)


@SETTINGS
@given(
    scenario=st.one_of(fixed_scenarios, random_scenarios),
    config=env_configs,
    cycles=st.integers(1, 30),
    seed=st.integers(0, 2**32 - 1),
)
def test_valid_configs_run_and_stay_valid(scenario, config, cycles, seed):
    scenario = dict(scenario)
    name = scenario.pop("scenario")
    env = platoon_v0.parallel_env(scenario=name, max_cycles=cycles, **config, **scenario)
    obs, infos = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    u_max = env.config.u_max
    ends = 0
    for _ in range(40):
        if not env.agents:
            ends += 1
            obs, infos = env.reset()
        else:
            raw = rng.uniform(-2.0, 2.0, size=len(env.agents))
            acts = {a: raw[k : k + 1].astype(np.float32) for k, a in enumerate(env.agents)}
            obs, rewards, term, trunc, infos = env.step(acts)
            assert set(rewards) == set(term) == set(trunc) == set(obs)
            for agent in obs:
                r = rewards[agent]
                assert isinstance(r, float) and np.isfinite(r) and r <= 0.0
                applied = infos[agent]["applied_input"]
                expected = u_max * float(np.clip(np.float64(acts[agent][0]), -1.0, 1.0))
                assert applied == expected
        for agent, o in obs.items():
            space = env.observation_space(agent)
            assert o.dtype == np.float32 and np.isfinite(o).all() and space.contains(o)
        state = env.state()
        assert np.isfinite(state).all() and env.state_space.contains(state)
    assert ends >= 1  # episodes of at most 30 steps ended within the 40 (truncated or diverged)
