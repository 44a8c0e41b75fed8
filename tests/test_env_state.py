"""``PlatoonVectorEnv.state_dict`` / ``load_state_dict``: a stored episode state continues the
episodes bitwise in a new env, through a file that holds no code."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest

from platoon_env.vector_env import PlatoonVectorEnv

CASES = [
    ("paper", 3, {}),
    ("paper-comm-loss", 3, {}),
    ("random", 3, {}),
    ("random-size", 3, {}),
    ("realistic", 3, {}),
    ("paper-delay", 2, {}),
    ("paper-noise", 2, {}),
    ("paper-lag", 2, {}),
    ("paper", 64, {"reference": {"kind": "sine", "amplitude": 2.0, "frequency": 0.5}}),
    ("random", 64, {}),
]


def _run(env: PlatoonVectorEnv, actions: np.ndarray) -> list[np.ndarray]:
    out = []
    for a in actions:
        obs, rewards, terms, truncs, infos = env.step(a)
        out += [obs, rewards, terms, truncs, infos["tracking_error"], infos["reset_mask"]]
        if "final_obs" in infos:
            out.append(infos["final_obs"][infos["_final_obs"]])
    return out


def _through_a_file(state: dict) -> dict:
    """The state stored as a plain ``.npz`` (no pickles) and JSON, and read back."""
    buffer = io.BytesIO()
    np.savez(buffer, **state["arrays"])
    buffer.seek(0)
    with np.load(buffer, allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files}
    return {"arrays": arrays, "meta": json.loads(json.dumps(state["meta"]))}


@pytest.mark.parametrize("mode", ["SameStep", "NextStep"])
@pytest.mark.parametrize(("scenario", "batch", "extra"), CASES)
def test_a_loaded_state_continues_the_episodes_bitwise(scenario, batch, extra, mode) -> None:
    kwargs = dict(scenario=scenario, autoreset_mode=mode, horizon=0.6, **extra)
    env = PlatoonVectorEnv(batch, **kwargs)
    env.reset(seed=5)
    rng = np.random.default_rng(0)
    # large random actions: platoons diverge and auto-reset in the cut and after it
    before = rng.uniform(-1, 1, size=(37, batch, env.n_agents, 1)).astype(np.float32)
    after = rng.uniform(-1, 1, size=(120, batch, env.n_agents, 1)).astype(np.float32)
    _run(env, before)
    state = _through_a_file(env.state_dict())
    expected = _run(env, after)

    other = PlatoonVectorEnv(batch, **kwargs)
    other.reset(seed=999)  # another episode, overwritten by the state
    other.load_state_dict(state)
    got = _run(other, after)
    assert len(got) == len(expected)
    for x, y in zip(got, expected):
        assert x.dtype == y.dtype and x.shape == y.shape
        assert x.tobytes() == y.tobytes()


def test_a_state_loads_before_the_first_reset() -> None:
    env = PlatoonVectorEnv(2, scenario="random")
    env.reset(seed=1)
    env.step(np.zeros((2, 6, 1), np.float32))
    state = env.state_dict()
    fresh = PlatoonVectorEnv(2, scenario="random")
    fresh.load_state_dict(state)
    a = np.full((2, 6, 1), 0.1, np.float32)
    assert env.step(a)[0].tobytes() == fresh.step(a)[0].tobytes()
    assert fresh.graphs[0].name == env.graphs[0].name


def test_a_state_of_another_env_is_refused() -> None:
    env = PlatoonVectorEnv(2, scenario="paper")
    env.reset(seed=0)
    state = env.state_dict()
    with pytest.raises(ValueError, match="another env"):
        PlatoonVectorEnv(3, scenario="paper").load_state_dict(state)
    with pytest.raises(ValueError, match="another env"):
        PlatoonVectorEnv(2, scenario="paper-dag").load_state_dict(state)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda s: s["arrays"].pop("signals"), "keys"),
        (lambda s: s["arrays"].__setitem__("signals", s["arrays"]["signals"][:, :3]), "shape"),
        (lambda s: s["arrays"].__setitem__("steps", s["arrays"]["steps"] * 1.0), "dtype"),
        (lambda s: s["arrays"].__setitem__("sizes", s["arrays"]["sizes"] * 0), "sizes"),
        (lambda s: s["arrays"]["b1"].__setitem__((0, 1), np.inf), "'b1'"),
        (lambda s: s["arrays"].__setitem__("cycles", s["arrays"]["cycles"][:1]), "cycles"),
        (lambda s: s["meta"].__setitem__("rng_states", [{"bit_generator": "x"}] * 2), "rng"),
        (lambda s: s["meta"].__setitem__("max_cycles", 0), "max_cycles"),
        (lambda s: s["meta"].pop("seeds"), "keys"),
    ],
)
def test_a_damaged_state_is_a_clear_error(change, message) -> None:
    env = PlatoonVectorEnv(2, scenario="paper")
    env.reset(seed=0)
    state = env.state_dict()
    change(state)
    with pytest.raises(ValueError, match=message):
        PlatoonVectorEnv(2, scenario="paper").load_state_dict(state)


def test_a_cyclic_graph_in_a_state_is_refused() -> None:
    env = PlatoonVectorEnv(1, scenario="paper")
    env.reset(seed=0)
    state = env.state_dict()
    state["arrays"]["adjacency"][0, 1, 2] = 1.0  # 2 -> 1 closes a cycle with 1 -> 2
    with pytest.raises(ValueError, match="cycl"):
        PlatoonVectorEnv(1, scenario="paper").load_state_dict(state)
