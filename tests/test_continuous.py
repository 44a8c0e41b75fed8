"""The continuous-time reference: right-hand side, ideal gains, Lyapunov, consistency, blow-up."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import expm

from baselines.continuous import ContinuousMRAC
from baselines.mrac import PAPER_GAINS, MRACConfig, MRACPolicy, ideal_gains, lyapunov_matrix
from platoon_env.graph import CommunicationGraph
from platoon_env.parameters import PlantParameters
from platoon_env.recording import record_seeds
from platoon_env.reference import MultiSine
from platoon_env.uncertainty import get_uncertainty_family

A0 = np.array([[0.0, 1.0], [-0.25, -0.5]])


@pytest.mark.parametrize(
    "scenario, overrides",
    [
        ("paper", {}),
        ("paper-estimation", {}),
        ("paper-dag", {}),
        ("random", {"env_seed": 3}),
        ("random", {"env_seed": 8, "inputs_communicated": False}),
    ],
)
@pytest.mark.parametrize("config", [PAPER_GAINS, MRACConfig(), MRACConfig(neural_network=False)])
def test_fast_and_batched_right_hand_sides_agree(scenario, overrides, config):
    over = dict(overrides)
    cl = ContinuousMRAC.from_scenario(scenario, config, env_seed=over.pop("env_seed", 0), **over)
    rng = np.random.default_rng(0)
    y = cl.y0 + rng.normal(size=cl.y0.size)
    single = cl.rhs(0.3, y)
    batch = cl.rhs(0.3, np.stack([y, 2 * y], axis=1))
    np.testing.assert_allclose(single, batch[:, 0], rtol=1e-10, atol=1e-8 * np.abs(single).max())
    assert not np.allclose(batch[:, 1], batch[:, 0])
    jac = cl.jacobian(0.3, y)
    h = 1e-6
    col = (cl.rhs(0.3, y + h * np.eye(y.size)[3]) - cl.rhs(0.3, y - h * np.eye(y.size)[3])) / 2 / h
    np.testing.assert_allclose(jac[:, 3], col, rtol=1e-4, atol=1e-4 * np.abs(col).max() + 1e-9)


def test_ideal_gains_give_the_reference_model_exactly():
    """Continuous time, no uncertainty, gains at their matching values: e_i = expm(A_0 t) e_i(0)
    for every follower (communicated inputs, Theorem 1's k*)."""
    cfg = MRACConfig(adapt=False, neural_network=False)
    cl = ContinuousMRAC.from_scenario("paper-dag", cfg, initial_gains="ideal", uncertainty="none")
    sol = cl.solve(10.0, t_eval=np.linspace(0.0, 10.0, 101), method="DOP853", rtol=1e-11)
    pred = np.einsum("tij,nj->tni", expm(A0[None] * sol.time[:, None, None]), sol.sync_error[0])
    np.testing.assert_allclose(sol.sync_error, pred, atol=1e-7)


def _leader_and_vehicle_1(x1=(1.0, 0.0)):
    plant = PlantParameters(
        np.array([-0.25, -1.25]),
        np.array([-0.5, 1.0]),
        np.array([1.0, 0.5]),
        np.array([[1.0, -1.0], list(x1)]),
        get_uncertainty_family("none"),
        np.zeros((2, 2)),
    )
    return plant, CommunicationGraph.named("chain", 1)


def test_gains_converge_to_the_matching_gains_under_persistent_excitation():
    """Vehicle 1 of Table I behind the leader, multi-sine r, no uncertainty, NN off (Q = I,
    gamma = 2, unnormalised): (k_m1, k_r1) -> ((A_0 - A_1)[1, :] / b1_1, 1 / b1_1)."""
    plant, graph = _leader_and_vehicle_1()
    ref = MultiSine(amplitudes=(1.0, 1.0, 1.0), frequencies=(0.1, 0.3, 0.7))
    cfg = MRACConfig(gamma=2.0, q=(1.0, 1.0), normalized=False, neural_network=False)
    sol = ContinuousMRAC(plant, graph, ref, cfg).solve(100.0, t_eval=np.linspace(0, 100, 11))
    g = ideal_gains(plant, graph, 1)
    np.testing.assert_allclose(g["k_m"][0, -1], [2.0, -3.0])  # (A_0 - A_1)[1, :] / b1_1
    assert g["k_r"][0, -1] == 2.0  # 1 / b1_1
    k = np.concatenate([sol.gains["k_m"][:, 0, -1], sol.gains["k_r"][:, 0, -1, None]], axis=1)
    dist = np.linalg.norm(k - [2.0, -3.0, 2.0], axis=1)
    assert dist[-1] < 0.1 * dist[0]  # measured: 4.12 -> 0.14
    assert dist[-1] < dist[5] < dist[0]


def test_lyapunov_function_decreases_by_the_integral_of_eQe():
    """Unnormalised laws, no uncertainty, NN off, communicated inputs on the paper's chain:
    V = sum_i e_i^T P e_i + (b1_i / b1_0) |K_i - K*_i|^2 / gamma obeys dV/dt = -sum e_i^T Q e_i."""
    gamma = 0.1  # larger gains work too but are slow to integrate (inputs of 1e4 and more)
    cfg = MRACConfig(gamma=gamma, normalized=False, neural_network=False)
    cl = ContinuousMRAC.from_scenario("paper", cfg, uncertainty="none")
    t = np.linspace(0.0, 10.0, 4001)
    sol = cl.solve(10.0, t_eval=t, method="DOP853", rtol=1e-9, atol=1e-11)
    assert sol.success
    g = ideal_gains(cl.plant, cl.graph, cl.slots)
    n = cl.n_followers
    k = np.concatenate(
        [
            sol.gains["k_m"].reshape(t.size, n, -1) - g["k_m"].reshape(1, n, -1),
            sol.gains["k_r"] - g["k_r"],
            sol.gains["uhat"],
            sol.gains["k_e"] - g["k_e"],
        ],
        axis=-1,
    )
    p = lyapunov_matrix(cfg.q, -0.25, -0.5)
    e = sol.sync_error
    b1r = cl.plant.b1[1:] / cl.plant.b1[0]
    v = np.einsum("tni,ij,tnj->t", e, p, e) + (b1r * (k**2).sum(-1)).sum(-1) / gamma
    eqe = np.einsum("tni,ij,tnj->t", e, np.diag(cfg.q), e)
    dissipated = np.concatenate([[0.0], np.cumsum(0.5 * (eqe[1:] + eqe[:-1]) * np.diff(t))])
    np.testing.assert_allclose(v - v[0], -dissipated, atol=1e-4 * v[0])
    assert np.all(np.diff(v) <= 1e-9 * v[0])


def test_sampled_policy_converges_to_the_continuous_reference():
    """Same gains, control periods 0.01, 0.005, 0.0025 s, no input bound: first-order convergence
    of the in-env baseline to the continuous-time closed loop."""
    cfg = MRACConfig()
    horizon = 5.0
    for name in ("paper", "paper-estimation"):
        cl = ContinuousMRAC.from_scenario(name, cfg, seed=0)
        grid = np.linspace(0.0, horizon, round(horizon / 0.01) + 1)
        ref = cl.solve(horizon, t_eval=grid, method="DOP853", rtol=1e-10, atol=1e-12)
        diffs = []
        for dt in (0.01, 0.005, 0.0025):
            conf = {"control_period": dt, "horizon": horizon, "u_max": 1e6}
            tr = record_seeds(name, [0], MRACPolicy(cfg, seed=0), **conf)
            diffs.append(np.abs(tr.states[0, :: round(0.01 / dt)] - ref.states).max())
        assert diffs[1] < 0.75 * diffs[0] and diffs[2] < 0.75 * diffs[1], (name, diffs)


def test_literal_theorem_1_inputs_explode_within_milliseconds():
    """docs/model.md, measured facts: with the paper's laws and communicated inputs on the chain
    the inputs multiply down the chain (u_j is the regressor of k_rij) while states and gains
    stay bounded."""
    cl = ContinuousMRAC.from_scenario("paper", PAPER_GAINS, seed=0)
    sol = cl.solve(0.01, t_eval=np.linspace(0, 0.01, 2001), method="DOP853", input_bound=1e6)
    assert not sol.success and sol.t_final < 2e-3
    peak = np.abs(sol.inputs).max(axis=0)
    assert peak[-1] > 1e5 and peak[0] < 1e2  # grows down the chain
    assert np.abs(sol.states).max() < 10.0


def test_bad_arguments():
    plant, graph = _leader_and_vehicle_1()
    with pytest.raises(ValueError, match="initial_gains"):
        ContinuousMRAC(plant, graph, 1.0, initial_gains="best")
    with pytest.raises(ValueError, match="t_eval"):
        ContinuousMRAC(plant, graph, 1.0).solve(1.0, t_eval="every")
    with pytest.raises(ValueError, match="followers"):
        ContinuousMRAC(plant, CommunicationGraph.named("chain", 2), 1.0)
