"""Metrics against hand-computable signals, and the rollout recorder they are fed from."""

from __future__ import annotations

import numpy as np
import pytest

from platoon_env import metrics, platoon_v0
from platoon_env.graph import CommunicationGraph
from platoon_env.recording import record_episode, record_seeds, sync_errors


def _exp_error(t: np.ndarray, rates: np.ndarray) -> np.ndarray:
    """e_i(t) = [3, 4] exp(-rate_i t): |e_i| = 5 exp(-rate_i t); shape (T, N, 2)."""
    decay = np.exp(-np.outer(t, rates))
    return np.stack([3.0 * decay, 4.0 * decay], axis=-1)


def test_integrals_of_exponentials():
    t = np.linspace(0.0, 10.0, 20001)
    rates = np.array([0.5, 1.0, 2.0])
    e = _exp_error(t, rates)
    expected_iae = 5.0 * (1 - np.exp(-rates * 10.0)) / rates
    expected_ise = 25.0 * (1 - np.exp(-2 * rates * 10.0)) / (2 * rates)
    np.testing.assert_allclose(metrics.iae(t, e), expected_iae, rtol=1e-6)
    np.testing.assert_allclose(metrics.ise(t, e), expected_ise, rtol=1e-6)


def test_control_energy_sampled_and_held():
    t = np.linspace(0.0, 2 * np.pi, 4001)
    u = np.stack([np.sin(t), 2 * np.cos(t)], axis=-1)  # int sin^2 = pi, int 4 cos^2 = 4 pi
    np.testing.assert_allclose(metrics.control_energy(t, u), [np.pi, 4 * np.pi], rtol=1e-6)
    # Held inputs (one sample fewer): the rectangle sum is exact.
    t = np.array([0.0, 0.5, 2.0, 3.0])
    held = np.array([[1.0], [-2.0], [3.0]])
    np.testing.assert_allclose(metrics.control_energy(t, held), [0.5 + 4 * 1.5 + 9 * 1.0])


def test_leading_batch_axes_are_kept():
    t = np.linspace(0.0, 5.0, 501)
    e = np.stack([_exp_error(t, np.array([1.0, 2.0])) * k for k in (1.0, 2.0, 3.0)])
    out = metrics.iae(t, e)
    assert out.shape == (3, 2)
    np.testing.assert_allclose(out[2], 3 * out[0])
    assert metrics.settling_time(t, e).shape == (3, 2)
    assert metrics.overshoot(e[..., 0]).shape == (3, 2)


def test_final_error_and_peak():
    t = np.linspace(0.0, 40.0, 4001)
    e = _exp_error(t, np.array([0.1, 1.0]))
    np.testing.assert_allclose(
        metrics.final_error(t, e, window=5.0), 5.0 * np.exp(-np.array([0.1, 1.0]) * 35.0)
    )
    u = np.stack([np.sin(t), -3.0 + 0 * t], axis=-1)
    np.testing.assert_allclose(metrics.peak(u), [1.0, 3.0], atol=1e-6)


def test_settling_time():
    t = np.linspace(0.0, 10.0, 10001)
    e = _exp_error(t, np.array([1.0]))  # |e| = 5 exp(-t): below 0.05 * 5 after ln 20
    assert metrics.settling_time(t, e, rel_tol=0.05)[0] == pytest.approx(np.log(20), abs=2e-3)
    assert metrics.settling_time(t, e, tol=0.5)[0] == pytest.approx(np.log(10), abs=2e-3)
    assert metrics.settling_time(t, e, tol=10.0)[0] == 0.0  # never outside the band
    assert metrics.settling_time(t, e, tol=1e-6)[0] == np.inf  # never inside at the end


def test_overshoot_of_a_damped_oscillation():
    # e(t) = exp(-a t) cos(b t): peak 1 at t = 0, then the first minimum at
    # t1 = (pi - atan(a / b)) / b with value exp(-a t1) cos(b t1) < 0.
    a, b = 0.5, 2.0
    t = np.linspace(0.0, 20.0, 200001)
    e = (np.exp(-a * t) * np.cos(b * t))[:, None]
    t1 = (np.pi - np.arctan(a / b)) / b
    expected = -np.exp(-a * t1) * np.cos(b * t1)
    assert metrics.overshoot(e)[0] == pytest.approx(expected, rel=1e-6)
    # A monotone decay has none; a negative start is mirrored.
    assert metrics.overshoot(np.exp(-t)[:, None])[0] == 0.0
    assert metrics.overshoot(-e)[0] == pytest.approx(expected, rel=1e-6)


def test_string_stability_ratios():
    graph = CommunicationGraph.named("chain", 3)
    t = np.linspace(0.0, 8.0, 8001)
    decay = np.exp(-t)
    # Spacing errors z_k = x_k - x_{k-1} = c_k exp(-t) in position: ratios c_k / c_{k-1}.
    c = np.array([2.0, 1.0, 3.0])
    states = np.zeros((t.size, 4, 2))
    states[:, 1:, 0] = np.cumsum(c)[None, :] * decay[:, None]
    ratios = metrics.string_stability(t, states, graph)
    np.testing.assert_allclose(ratios[(0, 1, 2, 3)], [0.5, 3.0], rtol=1e-9)
    assert metrics.max_string_ratio(ratios) == pytest.approx(3.0)
    tree = CommunicationGraph.named("star", 3)  # paths 0-1-2 and 0-1-3
    assert set(metrics.string_stability(t, states, tree)) == {(0, 1, 2), (0, 1, 3)}


def test_compute_metrics_per_vehicle():
    graph = CommunicationGraph.named("chain", 2)
    t = np.linspace(0.0, 10.0, 1001)
    states = np.zeros((t.size, 3, 2))
    states[:, 1, 0] = np.exp(-t)  # follower 1: e = exp(-t) in position
    states[:, 2, 0] = 2 * np.exp(-t)
    u = np.ones((t.size - 1, 2))
    m = metrics.compute_metrics(t, states, u, graph=graph)
    np.testing.assert_allclose(m.tracking_iae, [1.0, 2.0], rtol=1e-4)
    np.testing.assert_allclose(m.sync_iae, [1.0, 1.0], rtol=1e-4)  # e_2 = x_2 - x_1
    np.testing.assert_allclose(m.control_energy, [10.0, 10.0])
    assert np.isnan(m.string_ratio[0]) and m.string_ratio[1] == pytest.approx(1.0)
    table = metrics.format_table(m)
    assert "vehicle 2" in table and "tracking_iae" in table


def test_bad_inputs_are_value_errors():
    t = np.linspace(0.0, 1.0, 11)
    with pytest.raises(ValueError, match="strictly increasing"):
        metrics.iae(t[::-1], np.zeros((11, 1, 2)))
    with pytest.raises(ValueError, match="time axis"):
        metrics.iae(t, np.zeros((12, 1, 2)))
    with pytest.raises(ValueError, match="graph= or sync_error="):
        metrics.compute_metrics(t, np.zeros((11, 2, 2)), np.zeros((10, 1)))


# -- recording ---------------------------------------------------------------------------------
class _ConstantPolicy:
    """A minimal policy (duck-typed): a constant action."""

    def __init__(self, value: float):
        self.value = value

    def reset(self, env, seed=None):
        pass

    def reset_platoons(self, known, plant=None, index=None, seed=None):
        pass

    def act(self, obs):
        return np.full((*obs.shape[:-1], 1), self.value, dtype=np.float32)


def test_episode_and_batch_recorders_agree():
    wide = {"horizon": 2.0, "divergence_bound": 1e3}  # open loop: no divergence within 2 s
    env = platoon_v0.parallel_env(scenario="random", **wide)
    episode = record_episode(env, _ConstantPolicy(0.01), seed=5)
    batch = record_seeds(env.scenario, [5], _ConstantPolicy(0.01), policy_seed=5, **wide)
    assert episode.states.shape == batch.states.shape == (1, 201, 7, 2)
    np.testing.assert_allclose(episode.states, batch.states, rtol=0, atol=1e-12)
    np.testing.assert_allclose(episode.inputs, 0.01 * env.config.u_max)
    assert not episode.diverged[0] and not batch.diverged[0]
    # The recorded synchronization error is the env's (its observations carry it as float32).
    obs, _ = env.reset(seed=5)
    e_obs = np.stack([o[3:5] for o in obs.values()])
    np.testing.assert_allclose(episode.sync_error[0, 0], e_obs, atol=1e-6)
    np.testing.assert_allclose(
        sync_errors(episode.states[0], episode.graphs[0].adjacency), episode.sync_error[0]
    )


def test_divergence_is_marked_and_metrics_follow():
    env = platoon_v0.parallel_env(scenario="paper", horizon=20.0)
    episode = record_episode(env, _ConstantPolicy(0.0), seed=0)  # open loop: unstable
    assert episode.diverged[0] and episode.end_time[0] < 20.0
    assert episode.states.shape[1] == episode.inputs.shape[1] + 1
    batch = record_seeds(env.scenario, [0, 1], _ConstantPolicy(0.0), horizon=20.0)
    assert batch.diverged.all()
    assert np.isnan(batch.states[:, -1]).all()
    m = metrics.compute_metrics(batch.time, batch.states, batch.inputs, graph=batch.graphs[0])
    assert np.isnan(m.tracking_iae).all()  # a run's samples after its end are NaN


def test_per_vehicle_string_ratio_is_the_largest_over_every_path():
    """``compute_metrics`` finds each follower's worst ratio from the edges; the same as going
    through every path of :func:`string_stability`, on DAGs with many paths."""
    from platoon_env.vector_env import PlatoonVectorEnv

    rng = np.random.default_rng(3)
    for n in (6, 10):
        env = PlatoonVectorEnv(2, scenario="random", n_followers=n, observation_slots=4)
        env.reset(seed=[11, 12])
        t = np.linspace(0.0, 3.0, 61)
        for graph in env.graphs:
            states = rng.normal(size=(2, t.size, n + 1, 2)).cumsum(axis=1)
            per_path = np.full((2, n), np.nan)
            for path, r in metrics.string_stability(t, states, graph).items():
                for m, vehicle in enumerate(path[2:]):
                    per_path[:, vehicle - 1] = np.fmax(per_path[:, vehicle - 1], r[..., m])
            got = metrics.compute_metrics(t, states, np.zeros((2, t.size, n)), graph=graph)
            np.testing.assert_allclose(got.string_ratio, per_path, rtol=1e-12)
            assert np.isfinite(per_path).any()
