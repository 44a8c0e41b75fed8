"""Rendering: ``rgb_array`` gives a real uint8 HxWx3 image, ``human`` on the headless Agg backend
returns None without warnings, and odd states (divergence, a new platoon size) still draw."""

from __future__ import annotations

import warnings

import matplotlib
import numpy as np
import pytest

from platoon_env import platoon_v0


def check_image(frame) -> None:
    assert isinstance(frame, np.ndarray) and frame.dtype == np.uint8
    assert frame.ndim == 3 and frame.shape[2] == 3 and frame.shape[:2] == (480, 640)
    assert frame.min() < 100 and frame.max() > 200  # drawn, not a constant canvas
    colors = np.unique(frame.reshape(-1, 3), axis=0)
    assert len(colors) > 20


def test_rgb_array_frames(actions):
    env = platoon_v0.parallel_env(scenario="paper-dag", render_mode="rgb_array")
    env.reset(seed=0)
    first = env.render()
    check_image(first)
    rng = np.random.default_rng(0)
    for _ in range(30):
        env.step(actions(rng, env.agents))
    later = env.render()
    check_image(later)
    assert np.count_nonzero(np.any(first != later, axis=-1)) > 1000  # the picture moved on
    assert np.array_equal(later, env.render())  # rendering does not change the state
    env.close()


def test_human_mode_headless_returns_none_without_warnings():
    assert matplotlib.get_backend().lower() == "agg"
    import matplotlib.pyplot as plt

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        env = platoon_v0.parallel_env(scenario="paper", render_mode="human")
        env.reset(seed=0)  # human mode draws at reset and at every step
        for _ in range(3):
            env.step(dict.fromkeys(env.agents, np.zeros(1, np.float32)))
        assert env.render() is None
        env.close()
    assert plt.get_fignums() == []  # off-screen figure: no pyplot state left behind


def test_render_without_mode_warns():
    env = platoon_v0.parallel_env(scenario="paper")
    env.reset(seed=0)
    with pytest.warns(UserWarning, match="render_mode"):
        assert env.render() is None


def test_render_after_divergence_and_size_change():
    """Non-finite states (an overflowing step) draw without error, and a new episode of another
    platoon size draws with its own number of vehicles."""
    env = platoon_v0.parallel_env(
        scenario="random-size",
        render_mode="rgb_array",
        control_period=1e4,
        substeps=100,
        horizon=1e4,
    )
    env.reset(seed=0)
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        env.step(dict.fromkeys(env.agents, np.ones(1, np.float32)))
        assert not np.isfinite(env.vehicle_states()).all()
        check_image(env.render())
    sizes = set()
    for _ in range(6):
        env.reset()
        sizes.add(len(env.agents))
        check_image(env.render())
    assert len(sizes) > 1
    env.close()
    check_image(env.render())  # a closed env draws again on demand


def test_a_new_episode_draws_as_a_new_renderer():
    """Frames are redrawn on the same axes: nothing of an earlier episode (its lines' data
    limits) is left in a later one's frames."""
    env = platoon_v0.parallel_env(scenario="paper", render_mode="rgb_array")
    env.reset(seed=0)
    for _ in range(150):  # full input: positions far beyond the next episode's
        env.step(dict.fromkeys(env.agents, np.ones(1, np.float32)))
        if env.agents == []:
            break
    env.render()
    fresh = platoon_v0.parallel_env(scenario="paper", render_mode="rgb_array")
    for e in (env, fresh):
        e.reset(seed=1)
        for _ in range(20):
            e.step(dict.fromkeys(e.agents, np.zeros(1, np.float32)))
    assert np.array_equal(env.render(), fresh.render())
