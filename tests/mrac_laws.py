"""One sampled-data step of the MRAC's laws recomputed from `docs/model.md` and `docs/mrac.md`
(the robust modifications), for the tests that check the policy against them
(`tests/test_model.py`, `tests/test_robust_mrac.py`)."""

from __future__ import annotations

import numpy as np

from baselines.mrac import MRACConfig, lyapunov_matrix


def stacked(env, obs: dict) -> np.ndarray:
    return np.stack([obs[a] for a in env.agents])


def adaptation_error(env, parts: dict, config: MRACConfig) -> np.ndarray:
    """`beta_i = b_0^T P e_i` of every follower, (N,)."""
    known = env.known_parameters
    p = lyapunov_matrix(config.q, known.leader_a1, known.leader_a2)
    b0 = np.array([0.0, known.leader_b1])
    return parts["sync_error"] @ (p @ b0)


def expected_step(env, parts: dict, gains: dict, config: MRACConfig) -> tuple[dict, np.ndarray]:
    """The gains after one Euler step of the documented laws, and the input they give.

    With the robust modifications of `config`: the dead zone replaces `beta_i` by
    `beta_i - clip(beta_i, -delta, delta)`; the sigma- and e-modifications add
    `-sigma g - gamma mu |beta_i| g / n_i` to every gain's law (explicit Euler: `g_k` times
    `1 - sigma dt - gamma dt mu |beta_i| / n_i`, floored at 0); the projection clips every gain
    into its box after the step.
    """
    dt = env.config.control_period
    gamma = config.effective_gamma(dt)
    known = env.known_parameters
    b1_ratio = known.b1 / known.leader_b1
    e = parts["sync_error"]  # e_i = sum_j a_ij (x_i - x_j), leader included
    beta = adaptation_error(env, parts, config)  # b_0^T P e_i
    beta = beta - np.clip(beta, -config.dead_zone, config.dead_zone)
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
    keep = np.maximum(1.0 - config.sigma_mod * dt - config.e_mod * np.abs(rate), 0.0)

    def per_agent(x: np.ndarray, like: np.ndarray) -> np.ndarray:
        return x.reshape(-1, *[1] * (like.ndim - 1))

    after = {name: per_agent(keep, gains[name]) * gains[name]
             - per_agent(rate, omega[name]) * omega[name] for name in omega}  # fmt: skip
    nn_rate = rate * b1_ratio  # e_i^T P b_i = (b1_i / b1_0) b_0^T P e_i
    v = theta[:, 1:]  # erratum 4: the output weights, not a bias vector
    sigma_prime = config.slope * sigma * (1 - sigma)  # erratum 4: sigma', not sigma
    after["theta"] = keep[:, None] * theta + nn_rate[:, None] * phi  # erratum 3: +
    after["W"] = (
        keep[:, None, None] * w
        + nn_rate[:, None, None] * xbar[:, :, None] * (v * sigma_prime)[:, None, :]
    )
    # A received input: its estimator holds the term it replaces, k_rij u_j.
    after["uhat"] = np.where(known_input > 0.5, after["k_r"] * u_j, after["uhat"])
    after["uhat"][:, -1] = keep * gains["uhat"][:, -1]  # the leader's r is always known
    bounds = config.gain_bounds
    if bounds is not None:
        box = {
            "k_m": np.array(bounds.k_m),
            "k_r": bounds.k_r,
            "uhat": bounds.uhat,
            "k_e": np.array(bounds.k_e),
            "theta": bounds.theta,
            "W": bounds.w,
        }
        after = {name: np.clip(g, -box[name], box[name]) for name, g in after.items()}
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
