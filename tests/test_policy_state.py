"""A controller's saved state continues it bitwise; a state of another controller, shape or
with a NaN is refused and changes nothing."""

from __future__ import annotations

import json

import numpy as np
import pytest

from baselines import make_policy
from platoon_env.vector_env import PlatoonVectorEnv


def _run(env, policy, obs, steps):
    actions = []
    for _ in range(steps):
        a = policy.act(obs)
        obs, *_ = env.step(a)
        actions.append(a)
    return obs, np.stack(actions)


@pytest.mark.parametrize("name", ["mrac", "mrac-robust", "mrac-lag-robust"])
def test_a_loaded_controller_continues_bitwise(name):
    scenario = {"scenario": "random", "actuator_lag": 0.1 if "lag" in name else 0.0}
    env = PlatoonVectorEnv(3, **scenario)
    policy = make_policy(name, seed=4)
    obs, _ = env.reset(seed=7)
    policy.reset(env)
    obs, _ = _run(env, policy, obs, 25)
    env_state, state = env.state_dict(), policy.state_dict()
    json.dumps(state["meta"])  # storable as the resume index stores it
    _, expected = _run(env, policy, obs, 40)

    other_env = PlatoonVectorEnv(3, **scenario)
    other = make_policy(name, seed=99)  # another seed: its own weights until loaded
    other_env.reset(seed=1)
    other.reset(other_env)
    other_env.load_state_dict(env_state)
    other.load_state_dict(state)
    _, got = _run(other_env, other, obs, 40)
    assert got.tobytes() == expected.tobytes()


def test_a_foreign_state_is_refused_and_changes_nothing():
    env = PlatoonVectorEnv(2, scenario="random")
    policy = make_policy("mrac")
    obs, _ = env.reset(seed=0)
    policy.reset(env)
    policy.act(obs)
    state = policy.state_dict()
    before = policy.state_dict()

    robust = make_policy("mrac-robust")
    robust.reset(env)
    with pytest.raises(ValueError, match="another policy"):
        robust.load_state_dict(state)

    bigger = PlatoonVectorEnv(3, scenario="random")
    bigger.reset(seed=0)
    resized = make_policy("mrac")
    resized.reset(bigger)
    with pytest.raises(ValueError, match="another policy"):
        resized.load_state_dict(state)

    poisoned = {"arrays": dict(state["arrays"]), "meta": state["meta"]}
    poisoned["arrays"]["_theta"] = np.full_like(state["arrays"]["_theta"], np.nan)
    with pytest.raises(ValueError, match="'_theta' holds NaN"):
        policy.load_state_dict(poisoned)
    wrong = {"arrays": dict(state["arrays"]), "meta": state["meta"]}
    wrong["arrays"]["_w"] = state["arrays"]["_w"][..., :1]
    with pytest.raises(ValueError, match="'_w' must be float64 of shape"):
        policy.load_state_dict(wrong)
    extra = {"arrays": {**state["arrays"], "payload": np.zeros(1)}, "meta": state["meta"]}
    with pytest.raises(ValueError, match="not those of this policy"):
        policy.load_state_dict(extra)
    after = policy.state_dict()
    for name, value in after["arrays"].items():
        assert value.tobytes() == before["arrays"][name].tobytes(), name
    with pytest.raises(ValueError, match="before reset"):
        make_policy("mrac").state_dict()
