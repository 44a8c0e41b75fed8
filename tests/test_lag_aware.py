"""The lag-aware MRAC (`baselines.lag_aware`): its lag estimate, its closed loop against an
independent integration of its continuous-time law on the third-order plant, and what it does
where the MRAC breaks."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.linalg import solve_continuous_lyapunov

from baselines import make_policy
from baselines.lag_aware import LagAwareMRACPolicy, LagConfig
from baselines.mrac import MRACConfig
from platoon_env import platoon_v0
from platoon_env.recording import record_batch

TAU = 0.1


def chain_closed_loop(env, config: MRACConfig, feedback: float, tau: float):
    """The right-hand side of the continuous-time closed loop on `env`'s chain (Proposition 1
    for follower 1, Theorem 1 with communicated inputs for the others, NN off, normalized
    laws), written from the equations of docs/mrac.md, not from the controller's code.

    Plant `dx_i/dt = A_i x_i + b_i (u_a,i + f_i(x_i))`, actuator `tau du_a,i/dt = u_i - u_a,i`;
    the MRAC input `u_d,i`, its laws `dK_i/dt = -gamma beta_i omega_i / n_i`, the neighbour
    model `tau d(ut_i)/dt = u_{i-1} - ut_i` (the modelled applied input of the predecessor)
    and the command `u_i = u_d,i + tau du_d,i/dt + k_a (u_d,i - u_a,i)`, with `du_d,i/dt` the
    exact time derivative of the control law along the flow.

    State: `x_0` (2), then per follower `x_i` (2), `u_a,i`, its gains (follower 1: `k_m`
    (2), `k_r`; the others: `k_mij` (2), `k_rij`, `k_mi` (2)) and (i >= 2) `ut_i`.
    """
    plant, graph = env.plant, env.graph
    n = graph.n_followers
    assert (graph.adjacency == np.eye(n + 1, k=-1)).all()  # the chain 0 -> 1 -> ... -> N
    a1, a2, b1, c = plant.a1, plant.a2, plant.b1, plant.coefficients
    gamma = config.effective_gamma(env.config.control_period)
    a0 = np.array([[0.0, 1.0], [a1[0], a2[0]]])
    p = solve_continuous_lyapunov(a0.T, -np.diag(config.q))
    pb = p @ np.array([0.0, b1[0]])
    r = 1.0
    # offsets of each follower's block
    size = [3 + 3 if i == 1 else 3 + 5 + 1 for i in range(1, n + 1)]
    start = 2 + np.concatenate([[0], np.cumsum(size)[:-1]]).astype(int)

    def rhs(_t: float, y: np.ndarray) -> np.ndarray:
        dy = np.zeros_like(y)
        x = [y[0:2]] + [y[s : s + 2] for s in start]
        ua = [None] + [y[s + 2] for s in start]
        dx = [np.array([x[0][1], a0[1] @ x[0] + b1[0] * r])]
        for i in range(1, n + 1):
            f = c[i, 0] * np.sin(x[i][0]) + c[i, 1] * np.tanh(x[i][1])
            dx.append(np.array([x[i][1], a1[i] * x[i][0] + a2[i] * x[i][1] + b1[i] * (ua[i] + f)]))
        dy[0:2] = dx[0]
        command = [None]
        for i in range(1, n + 1):
            s = start[i - 1]
            dy[s : s + 2] = dx[i]
            e, de = x[i] - x[i - 1], dx[i] - dx[i - 1]
            beta = pb @ e
            if i == 1:  # Proposition 1: u_d = k_m^T x_1 + k_r r
                k = y[s + 3 : s + 6]
                omega = np.array([*x[1], r])
                d_omega = np.array([*dx[1], 0.0])
            else:  # Theorem 1: u_d = k_m^T x_j + k_r ut_i + k_e^T e_i (a_ij = 1, d_i = 1)
                k = y[s + 3 : s + 8]
                ut = y[s + 8]
                d_ut = (command[i - 1] - ut) / tau
                dy[s + 8] = d_ut
                omega = np.array([*x[i - 1], ut, *e])
                d_omega = np.array([*dx[i - 1], d_ut, *de])
            dk = -gamma * beta * omega / (1.0 + omega @ omega)
            dy[s + 3 : s + 3 + k.size] = dk
            ud = k @ omega
            d_ud = dk @ omega + k @ d_omega
            u = ud + tau * d_ud + feedback * (ud - ua[i])
            command.append(u)
            dy[s + 2] = (u - ua[i]) / tau
        return dy

    y0 = np.zeros(2 + sum(size))
    y0[0:2] = plant.x0[0]
    for i in range(1, n + 1):
        y0[start[i - 1] : start[i - 1] + 2] = plant.x0[i]
    return rhs, y0, start


#: The MRAC of the comparison: NN off (the continuous law above has none) and gamma = 0.1, so that
#: the laws' per-period gain `gamma dt |P b_0|` (0.045 at 1 ms) is small enough for the sampled
#: loop to be in its first-order regime at these periods (at the default 0.5 the fastest
#: adaptive mode, about 1 / (gamma |P b_0|) = 4.5 ms, needs periods far below 1 ms).
CONFIG = MRACConfig(neural_network=False, gamma=0.1)


def sampled_states(dt: float, horizon: float, feedback: float):
    env = platoon_v0.parallel_env(
        scenario="paper", actuator_lag=TAU, control_period=dt, u_max=1e4, horizon=horizon
    )
    policy = LagAwareMRACPolicy(CONFIG, feedback=feedback)
    obs, _ = env.reset(seed=0)
    policy.reset(env, seed=0)
    states, peak = [env.vehicle_states().copy()], 0.0
    while env.agents:
        obs, *_ = env.step(policy(obs))
        states.append(env.vehicle_states().copy())
        peak = max(peak, float(np.abs(policy.input()).max()))
    return env, np.array(states), peak


def test_closed_loop_converges_to_the_continuous_time_law_on_the_third_order_plant():
    """The env's sampled loop (RK4 plant with the actuator, controller at period `dt`) against
    `solve_ivp` (DOP853, rtol 1e-10) of the continuous-time closed loop, 4 s of `paper` at
    tau = 0.1 s, for `dt` = 4, 2 and 1 ms. The sampled controller is a first-order
    discretization (explicit Euler laws, held inputs, a backward difference for `du_d/dt`, one
    period without a lag estimate at the start), so the largest state difference must shrink
    like `dt`: each halving at least 1.8x smaller, and below `50 dt` (measured: 0.17, 0.077,
    0.037 m, about `40 dt`, against states of up to 3.9 m)."""
    horizon, feedback = 4.0, 1.0
    errors = []
    for dt in (4e-3, 2e-3, 1e-3):
        env, states, peak = sampled_states(dt, horizon, feedback)
        assert peak < 1e4  # no saturation: the continuous law has no bound
        rhs, y0, start = chain_closed_loop(env, CONFIG, feedback, TAU)
        t = dt * np.arange(len(states))
        sol = solve_ivp(rhs, (0.0, t[-1]), y0, method="DOP853", t_eval=t, rtol=1e-10, atol=1e-10)
        assert sol.success
        ode = np.stack([sol.y[0:2].T] + [sol.y[s : s + 2].T for s in start], axis=1)
        errors.append(float(np.abs(states - ode).max()))
        assert errors[-1] < 50 * dt, (dt, errors)
    assert errors[0] / errors[1] > 1.8 and errors[1] / errors[2] > 1.8, errors


@pytest.mark.parametrize("lag", [0.05, 0.1, (0.05, 0.2)])
def test_the_estimate_is_each_followers_time_constant(lag):
    """From its applied input alone, each follower finds its actuator's `tau` (the env's own
    value, read from its state dict; drawn per follower for a range). Exactly, up to float32:
    the env's actuator is one RK4 step per period, whose factor `1 - z + z^2/2 - z^3/6 + z^4/24`
    (`z = dt / tau`) is what the estimate inverts, within 1e-6; that is `tau` itself within
    2e-5 (`z^5 / 120` at z = 0.2)."""
    env = platoon_v0.vector_env(3, scenario="random", actuator_lag=lag, autoreset_mode="NextStep")
    policy = make_policy("mrac-lag")
    record_batch(env, policy, [1000, 1001, 1002], steps=50, policy_seed=0)
    true = 1.0 / env.state_dict()["arrays"]["inverse_lag"]
    z = env.config.control_period / true
    rk4 = 1 - z + z**2 / 2 - z**3 / 6 + z**4 / 24
    np.testing.assert_allclose(policy.lag_estimate(), -env.config.control_period / np.log(rk4),
                               rtol=1e-6)  # fmt: skip
    np.testing.assert_allclose(policy.lag_estimate(), true, rtol=2e-5)


def test_without_a_lag_the_estimate_is_zero():
    env = platoon_v0.vector_env(2, scenario="random", autoreset_mode="NextStep")
    policy = make_policy("mrac-lag")
    record_batch(env, policy, [1000, 1001], steps=200, policy_seed=0)
    assert (policy.lag_estimate() == 0).all()


def test_it_synchronizes_paper_at_a_lag_where_the_mrac_diverges():
    """`paper` at tau = 0.1 s: the MRAC diverges within 2 s (docs/realism.md), the lag-aware
    MRAC ends within 2e-2 (largest `|x_i - x_0|` entry over the last 5 s); without its
    neighbour model it ends above 0.1 (its feed-forward then reads the neighbours' commands as
    if they were their applied inputs)."""
    final = {}
    for label, policy in [
        ("mrac", make_policy("mrac")),
        ("mrac-lag", make_policy("mrac-lag")),
        ("no neighbour model", make_policy("mrac-lag", model_neighbors=False)),
    ]:
        env = platoon_v0.vector_env(
            1, scenario="paper", actuator_lag=TAU, autoreset_mode="NextStep"
        )
        trajectory = record_batch(env, policy, [0])
        error = np.abs(trajectory.tracking_error[0, -500:]).max()
        final[label] = np.inf if trajectory.diverged[0] else error
    assert final["mrac-lag"] < 2e-2 and np.isinf(final["mrac"]), final
    assert final["no neighbour model"] > 0.1, final


def test_a_platoon_acts_the_same_alone_and_in_a_batch_and_after_a_partial_reset():
    """Every operation of the input stage is per follower: a platoon's commands do not depend
    on the batch around it, and resetting one platoon of a batch resets its stage only."""
    seeds = [1000, 1001, 1002]
    kw = {"scenario": "random", "actuator_lag": (0.05, 0.2), "autoreset_mode": "NextStep"}
    batch = record_batch(platoon_v0.vector_env(3, **kw), make_policy("mrac-lag"), seeds,
                         steps=300, policy_seed=seeds)  # fmt: skip
    for k, seed in enumerate(seeds):
        alone = record_batch(platoon_v0.vector_env(1, **kw), make_policy("mrac-lag"), [seed],
                             steps=300, policy_seed=[seed])  # fmt: skip
        np.testing.assert_array_equal(batch.commanded[k], alone.commanded[0])
    env = platoon_v0.vector_env(2, **kw)
    policy = make_policy("mrac-lag")
    obs, _ = env.reset(seed=[1000, 1001])
    env.reset_policy(policy, seed=[1000, 1001])
    for _ in range(100):
        obs, *_ = env.step(policy.act(obs))
    tau = policy.lag_estimate()
    env.reset_policy(policy, np.array([True, False]))
    assert (policy.lag_estimate()[0] == 0).all() and (policy.lag_estimate()[1] == tau[1]).all()
    obs, *_ = env.step(policy.act(obs))
    obs, *_ = env.step(policy.act(obs))
    np.testing.assert_allclose(policy.lag_estimate(), tau, rtol=1e-5)  # found again at once


@pytest.mark.parametrize(
    "changes, message",
    [
        ({"feedback": -1.0}, "feedback"),
        ({"feedback": True}, "feedback"),
        ({"time_constant": 0.0}, "time_constant"),
        ({"time_constant": 20.0}, "time_constant"),
        ({"model_neighbors": 1}, "model_neighbors"),
    ],
)
def test_bad_lag_settings_are_errors_naming_the_field(changes, message):
    with pytest.raises(ValueError, match=message):
        LagConfig(**changes)
    with pytest.raises(ValueError, match=message):
        make_policy("mrac-lag", **changes)


def test_a_known_time_constant_replaces_the_estimate():
    env = platoon_v0.vector_env(1, scenario="paper", actuator_lag=TAU, autoreset_mode="NextStep")
    policy = make_policy("mrac-lag", time_constant=TAU)
    trajectory = record_batch(env, policy, [0])
    assert (policy.lag_estimate() == TAU).all()
    assert not trajectory.diverged[0]


def test_a_pickled_policy_continues_the_same():
    """Its stage state (estimate sums, neighbour models, previous inputs) travels with it."""
    env = platoon_v0.vector_env(2, scenario="random", actuator_lag=TAU)
    policy = make_policy("mrac-lag-robust")
    obs, _ = env.reset(seed=[1000, 1001])
    env.reset_policy(policy)
    for _ in range(20):
        obs, *_ = env.step(policy.act(obs))
    clone = pickle.loads(pickle.dumps(policy))
    for _ in range(5):
        action = policy.act(obs)
        np.testing.assert_array_equal(clone.act(obs), action)
        obs, *_ = env.step(action)
    np.testing.assert_array_equal(clone.lag_estimate(), policy.lag_estimate())
