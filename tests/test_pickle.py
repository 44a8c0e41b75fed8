"""A running env, pickled or deep-copied, continues exactly like the original.

Mid-episode copies (with comm loss, randomized platoons, variable size, ``rgb_array`` rendering)
are stepped next to the original with the same actions, across episode boundaries (``reset()``
without a seed: the env's generator state travels with the copy); every later output is equal
bitwise, and so are the rendered frames.
"""

from __future__ import annotations

import copy
import pickle

import numpy as np
import pytest

from platoon_env import platoon_v0

COPIES = {
    "pickle": lambda env: pickle.loads(pickle.dumps(env)),
    "deepcopy": copy.deepcopy,
}


def run_in_step(a, b, steps, same, actions, seed=3, render_every=0):
    rng_a, rng_b = np.random.default_rng(seed), np.random.default_rng(seed)
    for k in range(steps):
        if not a.agents:
            same(a.reset(), b.reset())
        else:
            same(a.step(actions(rng_a, a.agents)), b.step(actions(rng_b, b.agents)))
        same(a.state(), b.state())
        if render_every and k % render_every == 0:
            same(a.render(), b.render(), f"frame {k}")


@pytest.mark.parametrize("how", list(COPIES))
@pytest.mark.parametrize(
    "scenario, kwargs",
    [
        ("paper", {}),
        ("paper-comm-loss", {}),
        ("paper-estimation", {"reference": "sine", "action_repeat": 2}),
        ("random", {"comm_loss_prob": 0.2}),
        ("random-size", {}),
    ],
)
def test_copy_continues_identically(how, scenario, kwargs, same, actions):
    env = platoon_v0.parallel_env(scenario=scenario, max_cycles=60, **kwargs)
    env.reset(seed=9)
    rng = np.random.default_rng(0)
    for _ in range(25):
        env.step(actions(rng, env.agents))
    clone = COPIES[how](env)
    assert clone is not env and clone.time == env.time
    run_in_step(env, clone, 250, same, actions)  # four episode boundaries


@pytest.mark.parametrize(
    "how, scenario", [("pickle", "paper-comm-loss"), ("deepcopy", "random-size")]
)
def test_copy_of_a_rendering_env(how, scenario, same, actions):
    """With ``render_mode='rgb_array'`` and a figure already drawn: the copy steps identically
    and draws the same frames (the episode's traces travel with it)."""
    env = platoon_v0.parallel_env(scenario=scenario, render_mode="rgb_array", max_cycles=30)
    env.reset(seed=1)
    rng = np.random.default_rng(1)
    for _ in range(10):
        env.step(actions(rng, env.agents))
    first = env.render()
    clone = COPIES[how](env)
    same(clone.render(), first)
    run_in_step(env, clone, 35, same, actions, render_every=6)  # crosses a reset
    env.close()
    clone.close()


def test_copy_before_reset_and_of_the_aec_env(same, actions):
    fresh = copy.deepcopy(platoon_v0.parallel_env(scenario="random"))
    other = platoon_v0.parallel_env(scenario="random")
    same(fresh.reset(seed=4), other.reset(seed=4))
    aec = platoon_v0.env(scenario="paper-comm-loss")
    aec.reset(seed=2)
    for _ in range(15):
        aec.step(np.full(1, 0.3, np.float32))
    clone = pickle.loads(pickle.dumps(aec))
    for _ in range(30):
        assert aec.agent_selection == clone.agent_selection
        same(aec.last(), clone.last())
        aec.step(np.full(1, -0.2, np.float32))
        clone.step(np.full(1, -0.2, np.float32))
