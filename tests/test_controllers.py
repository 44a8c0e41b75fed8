"""Comparison controllers, the registry, and the ranking on the paper scenario."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import expm

from baselines.controllers import NOMINAL_VEHICLE, NominalPolicy, OraclePolicy
from baselines.mrac import MRACPolicy
from baselines.policy import PlatoonPolicy, ZeroPolicy
from baselines.registry import (
    available_policies,
    make_policy,
    register_policy,
    register_policy_prefix,
)
from platoon_env import platoon_v0
from platoon_env.metrics import final_error, iae
from platoon_env.recording import record_episode

A0 = np.array([[0.0, 1.0], [-0.25, -0.5]])


def test_registry_names():
    names = available_policies()
    for name in ("zero", "nominal", "oracle", "mrac", "mrac-paper", "mrac-no-nn"):
        assert name in names
        assert isinstance(make_policy(name), PlatoonPolicy)
    assert isinstance(make_policy("zero"), ZeroPolicy)
    assert make_policy("mrac-paper").config.gamma == 10.0
    assert not make_policy("mrac-paper").config.normalized
    assert make_policy("mrac", gamma=0.3).config.gamma == 0.3
    with pytest.raises(ValueError, match="unknown policy"):
        make_policy("mrca")
    with pytest.raises(ValueError):
        make_policy("zero", gain=2)
    with pytest.raises(ValueError, match="unknown"):
        make_policy("mrac", gama=1.0)


def test_register_policy_and_prefix(monkeypatch):
    import baselines.registry as registry

    monkeypatch.setattr(registry, "_REGISTRY", dict(registry._REGISTRY))
    monkeypatch.setattr(registry, "_PREFIXES", dict(registry._PREFIXES))
    register_policy("test-constant", lambda seed=0, value=0.0: _Constant(value), overwrite=True)
    assert make_policy("test-constant", value=0.5).value == 0.5
    with pytest.raises(ValueError, match="already registered"):
        register_policy("test-constant", lambda: _Constant(0.0))
    register_policy_prefix("test:", lambda rest, seed=0: _Constant(float(rest)), overwrite=True)
    assert make_policy("test:0.25").value == 0.25
    with pytest.raises(ValueError, match="non-empty"):
        register_policy("", lambda: None)


class _Constant(PlatoonPolicy):
    def __init__(self, value):
        self.value = value

    def act(self, obs):
        return np.full((*obs.shape[:-1], 1), self.value, dtype=np.float32)


def test_nominal_gains_and_no_adaptation():
    env = platoon_v0.parallel_env(scenario="paper")
    obs, _ = env.reset(seed=0)
    policy = NominalPolicy()
    policy.reset(env, seed=0)
    a1, a2, b1 = NOMINAL_VEHICLE["a1"], NOMINAL_VEHICLE["a2"], NOMINAL_VEHICLE["b1"]
    assert (a1, a2, b1) == (-0.875, 1.5, 1.0)  # middle of the randomization ranges
    g = policy.gains()
    k = np.array([-0.25 - a1, -0.5 - a2]) / b1  # (A_0 - A_n)[1, :] / b1_n
    np.testing.assert_allclose(g["k_m"][0, :, -1], np.broadcast_to(k, (6, 2)))
    np.testing.assert_allclose(g["k_m"][0, :, :-1], 0.0)
    np.testing.assert_allclose(g["k_r"][0], 1.0)
    np.testing.assert_allclose(g["k_e"][0], np.broadcast_to(k, (6, 2)))
    for _ in range(20):
        obs, *_ = env.step(policy(obs))
    after = policy.gains()
    for name in g:
        np.testing.assert_array_equal(after[name], g[name])


@pytest.mark.parametrize("uncertainty", ["none", "sin_tanh"])
def test_oracle_matches_the_reference_model(uncertainty):
    """True A_i, b_i, f_i: each local error follows expm(A_0 t) e_i(0), whatever f_i is."""
    env = platoon_v0.parallel_env(scenario="paper", uncertainty=uncertainty, horizon=20.0)
    tr = record_episode(env, OraclePolicy(), seed=0)
    e = tr.sync_error[0]
    pred = np.einsum("tij,nj->tni", expm(A0[None] * tr.time[:, None, None]), e[0])
    err = np.abs(e - pred).max(axis=(0, 2))
    assert err[0] < 0.02 * np.abs(e[0, 0]).max()  # the leader-connected vehicle: exact up to ZOH
    assert err.max() < 0.1  # the others estimate neighbours' accelerations from v_j samples


def test_oracle_needs_the_plant():
    env = platoon_v0.parallel_env(scenario="paper")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="privileged"):
        OraclePolicy().reset_platoons(env.known_parameters.batched())


def test_ranking_on_the_paper_scenario():
    """Tracking-error IAE on ``paper`` (40 s). What the numbers show: the MRAC beats the
    oracle (its adaptive error gain k_mi grows past the matching value, a high-gain effect that
    decays the errors faster than the reference model the oracle matches exactly); nominal
    fixed gains and u = 0 both diverge (u = 0 first)."""
    runs = {}
    for name in ("oracle", "mrac", "nominal", "zero"):
        env = platoon_v0.parallel_env(scenario="paper")
        tr = record_episode(env, make_policy(name), seed=0)
        runs[name] = (
            float(iae(tr.time, tr.tracking_error[0]).sum()),
            bool(tr.diverged[0]),
            float(tr.end_time[0]),
            float(final_error(tr.time, tr.tracking_error[0]).max()),
        )
    assert not runs["oracle"][1] and not runs["mrac"][1]
    assert runs["oracle"][3] < 2e-2 and runs["mrac"][3] < 2e-2
    assert runs["nominal"][1] and runs["zero"][1]
    assert runs["zero"][2] < runs["nominal"][2]  # open loop diverges first
    assert runs["mrac"][0] < runs["oracle"][0]


def test_mrac_is_the_default_registry_baseline():
    assert type(make_policy("mrac")) is MRACPolicy
