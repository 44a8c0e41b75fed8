"""The controller laws as `docs/model.md` states them, checked against the code.

One sampled-data step of the MRAC (`baselines.mrac.MRACPolicy`) is recomputed here from the
formulas of the model page, the observation's named parts and the gains before the step: every
adaptive law (with the paper's errata corrected: regressors `x_j` and `u_j`, the NN laws' `+`
sign, `sigma'` and the output weights `v_i` in the `W` law, the aggregated error `e_i`, one
input estimator per link) and the control law (no `1/d_i` on the NN term). Also: the paper's
Table I plant, open-loop unstable followers and a stable leader, and the docs page itself (it
exists, is in the site's navigation, and every test it names exists).
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import numpy as np
import pytest

from baselines.mrac import PAPER_GAINS, MRACConfig, MRACPolicy, lyapunov_matrix
from platoon_env import EnvConfig, platoon_v0
from platoon_env.scenarios import PAPER_COEFFICIENTS
from platoon_env.scoring import completed_tracking_iae, normalized_score

ROOT = Path(__file__).resolve().parents[1]
MODEL_PAGE = ROOT / "docs" / "model.md"


def stacked(env, obs: dict) -> np.ndarray:
    return np.stack([obs[a] for a in env.agents])


def expected_step(env, parts: dict, gains: dict, config: MRACConfig) -> tuple[dict, np.ndarray]:
    """The gains after one Euler step of the documented laws, and the input they give."""
    dt = env.config.control_period
    gamma = config.effective_gamma(dt)
    known = env.known_parameters
    b1_ratio = known.b1 / known.leader_b1
    p = lyapunov_matrix(config.q, known.leader_a1, known.leader_a2)
    b0 = np.array([0.0, known.leader_b1])
    e = parts["sync_error"]  # e_i = sum_j a_ij (x_i - x_j), leader included
    beta = e @ (p @ b0)  # b_0^T P e_i
    x_i = parts["own_state"]
    a_ij = parts["neighbor_weight"]  # (N, D): follower slots
    rho = parts["input_received"]  # u_j known over the link this period
    a_i0 = parts["leader_weight"]
    prop1 = (a_i0 > 0) & ~(a_ij > 0).any(axis=1)  # only the leader: Proposition 1
    # Regressors, slot by slot: D follower slots, then the leader slot.
    x_j = np.concatenate([parts["neighbor_state"], parts["leader_state"][:, None]], axis=1)
    x_j[prop1, -1] = x_i[prop1]  # Proposition 1: k_m1 multiplies x_1
    weight = np.concatenate([a_ij, a_i0[:, None]], axis=1)
    u_j = np.concatenate([parts["neighbor_input"] * rho, parts["reference"][:, None]], axis=1)
    known_input = np.concatenate([rho, np.ones_like(a_i0)[:, None]], axis=1)
    est = np.concatenate([a_ij * (1 - rho), np.zeros_like(a_i0)[:, None]], axis=1)
    omega = {
        "k_m": weight[..., None] * x_j,  # erratum 2: x_j, not x_i
        "k_r": weight * u_j,  # erratum 2: u_j, not u_i
        "uhat": est,  # erratum 6: one estimator per link, of k*_rij u_j
        "k_e": np.where(prop1[:, None], 0.0, e),  # erratum 5: the aggregated e_i
    }
    # The NN, with the weights before the step.
    theta, w = gains["theta"], gains["W"]
    xbar = np.concatenate([np.ones((len(x_i), 1)), x_i], axis=1)
    s = np.einsum("nkm,nk->nm", w, xbar)  # s_i = W_i^T xbar_i
    sigma = 1.0 / (1.0 + np.exp(-config.slope * s))
    phi = np.concatenate([np.ones((len(s), 1)), sigma], axis=1)
    norm = np.ones(len(x_i))
    if config.normalized:
        norm += sum((r.reshape(len(x_i), -1) ** 2).sum(axis=1) for r in omega.values())
        norm += (phi**2).sum(axis=1)
    rate = gamma * dt * beta / norm
    after = {name: gains[name] - rate.reshape(-1, *[1] * (omega[name].ndim - 1)) * omega[name]
             for name in omega}  # fmt: skip
    nn_rate = rate * b1_ratio  # e_i^T P b_i = (b1_i / b1_0) b_0^T P e_i
    v = theta[:, 1:]  # erratum 4: the output weights, not a bias vector
    sigma_prime = config.slope * sigma * (1 - sigma)  # erratum 4: sigma', not sigma
    after["theta"] = theta + nn_rate[:, None] * phi  # erratum 3: +, not Nguyen's -
    after["W"] = w + nn_rate[:, None, None] * xbar[:, :, None] * (v * sigma_prime)[:, None, :]
    # A received input: its estimator holds the term it replaces, k_rij u_j.
    after["uhat"] = np.where(known_input > 0.5, after["k_r"] * u_j, after["uhat"])
    after["uhat"][:, -1] = gains["uhat"][:, -1]  # the leader's r is always known
    # The control law, with the updated gains and this period's phi_i (from W_i at its start;
    # erratum 7: no 1/d_i on theta^T phi).
    linear = (
        (after["k_m"] * weight[..., None] * x_j).sum(axis=(1, 2))
        + (after["k_r"] * weight * u_j).sum(axis=1)
        + (after["uhat"] * est).sum(axis=1)
        + (after["k_e"] * omega["k_e"]).sum(axis=1)
    )
    u = linear / weight.sum(axis=1) - (after["theta"] * phi).sum(axis=1)
    return after, u


@pytest.mark.parametrize("scenario", ["paper", "paper-estimation", "paper-dag", "paper-comm-loss"])
@pytest.mark.parametrize("normalized", [False, True])
def test_one_step_is_the_documented_laws(scenario, normalized):
    """After a few periods (gains away from zero), one more step of the policy equals the
    laws of the model page applied to that step's observation."""
    env = platoon_v0.parallel_env(scenario=scenario)
    config = MRACConfig(gamma=0.5, normalized=normalized)
    policy = MRACPolicy(config, seed=0)
    obs, _ = env.reset(seed=0)
    policy.reset(env, seed=0)
    for _ in range(30):
        obs, *_ = env.step(dict(zip(env.agents, policy.act(stacked(env, obs)[None])[0])))
    before = {k: v[0] for k, v in policy.gains().items()}
    parts = {k: v.astype(np.float64) for k, v in env.split_observation(stacked(env, obs)).items()}
    want, u = expected_step(env, parts, before, config)
    policy.act(stacked(env, obs)[None])
    got = {k: v[0] for k, v in policy.gains().items()}
    for name in want:
        assert not np.allclose(got[name], before[name]) or name == "uhat", name  # it moved
        np.testing.assert_allclose(got[name], want[name], rtol=1e-9, atol=1e-12, err_msg=name)
    np.testing.assert_allclose(policy.input()[0], u, rtol=1e-9, atol=1e-9)


def test_table_i_followers_are_open_loop_unstable_and_the_leader_stable():
    env = platoon_v0.parallel_env(scenario="paper")
    env.reset(seed=0)
    plant = env.plant
    for i in range(7):
        a = np.array([[0.0, 1.0], [plant.a1[i], plant.a2[i]]])
        largest = np.linalg.eigvals(a).real.max()
        assert (largest < 0) if i == 0 else (largest > 0), (i, largest)


def test_documented_defaults():
    """The assumptions table: uncertainty coefficients, NN, gains, input bound, horizon."""
    assert PAPER_COEFFICIENTS == (
        (0.5, 0.3), (-0.4, 0.5), (0.3, -0.4), (-0.5, 0.2), (0.4, -0.3), (-0.3, 0.4)
    )  # fmt: skip
    env = platoon_v0.parallel_env(scenario="paper")
    env.reset(seed=0)
    np.testing.assert_array_equal(env.plant.coefficients[1:], PAPER_COEFFICIENTS)
    config = MRACConfig()
    assert (config.hidden, config.slope, config.init_scale) == (5, 1.0, 0.3)
    assert (config.gamma, config.q, config.normalized) == (0.5, (100.0, 1.0), True)
    assert (PAPER_GAINS.gamma, PAPER_GAINS.normalized) == (10.0, False)
    cfg = EnvConfig()
    assert (cfg.control_period, cfg.horizon, cfg.u_max, cfg.substeps) == (0.01, 40.0, 50.0, 1)


def test_a_diverged_mrac_run_is_completed_at_the_bound_and_caps_survivors():
    """The MRAC diverging at 2 s of 40 (IAE 3 so far, bound 50) counts 3 + 50 * 38; against it
    surviving policies with IAEs of 5 and 150 both score the cap, 10 (a flaw of v0)."""
    mrac = completed_tracking_iae(np.array([3.0]), np.array([2.0]), horizon=40.0, bound=50.0)
    assert mrac[0] == 3.0 + 50.0 * 38.0
    assert completed_tracking_iae(np.array([3.0]), np.array([40.0]), 40.0, 50.0)[0] == 3.0
    scores = normalized_score(np.repeat(mrac, 2), np.array([5.0, 150.0]), np.zeros(2, bool), 10)
    np.testing.assert_array_equal(scores, [10.0, 10.0])


def _test_names(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    return {n.name for n in ast.walk(tree) if isinstance(n, ast.FunctionDef)}


def test_the_model_page_is_in_the_site_and_names_only_tests_that_exist():
    text = MODEL_PAGE.read_text()
    assert "model.md" in (ROOT / "mkdocs.yml").read_text()
    cited = re.findall(r"`(tests/test_\w+\.py)::(test_\w+)`", text)
    assert len(cited) >= 30, len(cited)
    for path, name in cited:
        assert name in _test_names(ROOT / path), f"{path}::{name}"
    for heading in ("The plant", "The controller", "Errata", "Assumptions", "Realism",
                    "benchmark score"):  # fmt: skip
        assert heading.lower() in text.lower(), heading
