"""The quantization of received states, against an independent implementation: the same
platoon without the effect (its true states are the same, since the effect changes only what is
observed), received states rounded here with Python's own `round` (half to even)."""

from __future__ import annotations

import numpy as np
import pytest

from platoon_env import platoon_v0
from platoon_env.effects import Quantization
from platoon_env.scenarios import SCENARIOS, make_scenario
from platoon_env.vector_env import PlatoonVectorEnv


def _quantized(x: float, step: float) -> float:
    return x if step == 0.0 else round(x / step) * step


@pytest.mark.parametrize(("scenario", "steps"), [("paper-dag", (0.1, 0.05)), ("paper", (0.2, 0.0))])
def test_received_states_are_rounded_to_the_grid(scenario, steps) -> None:
    plain = platoon_v0.parallel_env(scenario=scenario)
    quantized = platoon_v0.parallel_env(scenario=scenario, quantization=steps)
    obs_p, _ = plain.reset(seed=3)
    obs_q, _ = quantized.reset(seed=3)
    layout = plain.layout
    rng = np.random.default_rng(1)
    for t in range(60):
        x = plain.vehicle_states()
        assert np.array_equal(x, quantized.vehicle_states())  # the plant does not see it
        a = plain.graph.adjacency
        for i, agent in enumerate(plain.agents, start=1):
            got = layout.split(obs_q[agent])
            truth = layout.split(obs_p[agent])
            # own measurement and inputs: exact
            assert np.array_equal(got["own_state"], truth["own_state"])
            assert np.array_equal(got["neighbor_input"], truth["neighbor_input"])
            senders = [j for j in range(1, a.shape[0]) if a[i, j] > 0]
            want_e = a[i].sum() * x[i]
            for k, j in enumerate(senders):
                q = [_quantized(float(c), s) for c, s in zip(x[j], steps)]
                assert np.array_equal(got["neighbor_state"][k], np.float32(q)), (t, i, k)
                want_e = want_e - a[i, j] * np.array(q)
            if a[i, 0] > 0:
                q = [_quantized(float(c), s) for c, s in zip(x[0], steps)]
                assert np.array_equal(got["leader_state"], np.float32(q)), (t, i)
                want_e = want_e - a[i, 0] * np.array(q)
            np.testing.assert_allclose(got["sync_error"], want_e, rtol=1e-6, atol=1e-6)
        actions = {ag: rng.uniform(-0.1, 0.1, size=1).astype(np.float32) for ag in plain.agents}
        obs_p, r_p, *_ = plain.step(actions)
        obs_q, r_q, *_ = quantized.step(actions)
        assert r_p == r_q  # rewards see the true states


def test_the_named_scenario_and_the_keyword_make_the_same_effect() -> None:
    assert SCENARIOS["paper-quantized"].effect(Quantization) == Quantization(0.1, 0.05)
    made = make_scenario("paper", quantization=(0.1, 0.05))
    assert made.effects == SCENARIOS["paper-quantized"].effects
    assert make_scenario("paper-quantized", quantization=0).effects == ()  # 0 switches it off


def test_quantized_batch_equals_its_platoons_alone() -> None:
    env = PlatoonVectorEnv(3, scenario="random", quantization=0.1)
    obs, _ = env.reset(seed=8)
    singles = [platoon_v0.parallel_env(scenario="random", quantization=0.1) for _ in range(3)]
    first = [s.reset(seed=8 + b)[0] for b, s in enumerate(singles)]
    for b, o in enumerate(first):
        assert np.array_equal(obs[b], np.stack(list(o.values())))
    rng = np.random.default_rng(0)
    for _ in range(30):
        a = rng.uniform(-0.2, 0.2, size=(3, env.n_agents, 1)).astype(np.float32)
        obs, *_ = env.step(a)
        for b, single in enumerate(singles):
            o, *_ = single.step(dict(zip(single.agents, a[b])))
            assert np.array_equal(obs[b], np.stack(list(o.values())))
