"""The plant against an independent integration: ``scipy.integrate.solve_ivp`` (DOP853,
rtol 1e-10, atol 1e-12) of :meth:`PlantParameters.derivative` under the same held inputs.

Why a per-period check (a) and a closed-loop check (b), and not an open-loop replay: the followers
are open-loop unstable (eigenvalues with real part up to about 2.4 /s), so replaying recorded
inputs open loop amplifies any rounding difference between two correct integrators by
``e^(lambda t)``. Measured on ``paper`` (the inputs of case (b) below, whose env trajectory stays
within |x| <= 4.5 and whose per-period error is 7e-9): the open-loop replay by solve_ivp is off by
4.9e-4 at 5 s, 1.1e2 at 10 s and 8.7e11 at 20 s. A 20 s open-loop comparison says nothing about
either integrator. Instead:

(a) per period: solve_ivp from the env's own state at ``t_k`` over one decision period with the
    input the env reports it applied (``infos["applied_input"]``), compared with the env's state
    at ``t_{k+1}``: the integrator's local error, max over a whole 20 s rollout;
(b) globally, closed loop: the same sampled-data loop integrated by solve_ivp alone (a stabilizing
    state feedback computed from the true plant, evaluated on solve_ivp's own state at every
    ``t_k``, plus the same pre-drawn random excitation, held over the period), compared with the
    env's trajectory over 20 s. The feedback keeps the states bounded and the error dynamics
    stable, so the comparison measures the integrators, not the instability.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from platoon_env import platoon_v0
from platoon_env.dynamics import RK4Integrator
from platoon_env.engine import PlatoonEngine
from platoon_env.parameters import stack_plants
from platoon_env.scenarios import make_scenario

TOLERANCE = 1e-6
SINE = {"kind": "sine", "amplitude": 1.0, "frequency": 0.2, "offset": 0.5}


def stabilizing_gains(plant, omega: float = 2.0, zeta: float = 1.0):
    """``u_i = g_p p_i + g_v v_i`` placing the poles of ``A_i + b_i g^T`` at the roots of
    ``s^2 + 2 zeta omega s + omega^2`` (from the true plant: a test oracle, not a controller)."""
    a1, a2, b1 = plant.a1[1:], plant.a2[1:], plant.b1[1:]
    return (-(omega**2) - a1) / b1, (-2.0 * zeta * omega - a2) / b1


def compare_with_solve_ivp(scenario, seed, overrides, seconds=20.0, amplitude=10.0):
    """Run the env and solve_ivp side by side; return the max per-period error (a), the max
    closed-loop trajectory error (b) and the largest follower state (to show it moved)."""
    env = platoon_v0.parallel_env(scenario=scenario, horizon=seconds, **overrides)
    env.reset(seed=seed)
    plant, reference = env.plant, env.scenario.reference
    period, u_max = env.config.decision_period, env.config.u_max
    n = plant.n_followers
    gain_p, gain_v = stabilizing_gains(plant)
    excitation = np.random.default_rng(seed).uniform(-amplitude, amplitude, (env.max_cycles, n))

    def rhs(t, y, u):
        return plant.derivative(y.reshape(n + 1, 2), u, reference(t)).ravel()

    def flow(x, t0, u):
        sol = solve_ivp(
            rhs, (t0, t0 + period), x.ravel(), method="DOP853", rtol=1e-10, atol=1e-12, args=(u,)
        )
        assert sol.success, sol.message
        return sol.y[:, -1].reshape(n + 1, 2)

    def law(x, k):
        return np.clip(gain_p * x[1:, 0] + gain_v * x[1:, 1] + excitation[k], -u_max, u_max)

    agents = list(env.agents)
    x_ref = env.vehicle_states().copy()
    local = trajectory = largest = 0.0
    for k in range(env.max_cycles):
        x, t = env.vehicle_states().copy(), env.time
        assert t == pytest.approx(k * period, abs=1e-12)
        u = law(x, k)
        actions = {a: np.array([u[i] / u_max]) for i, a in enumerate(agents)}
        _, _, term, trunc, infos = env.step(actions)
        assert not any(term.values())
        applied = np.array([infos[a]["applied_input"] for a in agents])
        local = max(local, np.abs(flow(x, t, applied) - env.vehicle_states()).max())
        x_ref = flow(x_ref, t, law(x_ref, k))
        trajectory = max(trajectory, np.abs(x_ref - env.vehicle_states()).max())
        largest = max(largest, np.abs(env.vehicle_states()[1:]).max())
    assert all(trunc.values()) and env.time == pytest.approx(seconds)
    return local, trajectory, largest


CASES = [
    ("paper", 0, {}),
    ("random", 1, {}),
    ("random", 2, {}),
    ("random", 3, {"topologies": ("random",)}),
    ("random-size", 4, {}),
    ("paper", 0, {"reference": SINE}),
    ("random", 5, {"reference": SINE, "substeps": 2}),
    ("paper", 0, {"substeps": 2}),
    ("paper-dag", 0, {"uncertainty": "gaussian"}),
    ("random", 6, {"uncertainty": "friction", "substeps": 4}),
    ("paper", 0, {"uncertainty": "none", "reference": "piecewise_linear"}),
    ("paper", 0, {"action_repeat": 2, "reference": "multisine"}),
    ("paper", 0, {"reference": "step"}),  # r jumps at t = 5 s, a period boundary
    ("paper", 0, {"reference": {"kind": "square", "period": 4.0}}),  # jumps every 2 s
]
# Not here: the ``saturation`` family, whose kinks cost RK4 its order (measured per-period error
# 8.6e-6 at one substep, 5.8e-7 at four, on ``paper`` with this excitation over 5 s).


@pytest.mark.parametrize(
    "scenario, seed, overrides", CASES, ids=[f"{s}-{d}-{'-'.join(o)}" for s, d, o in CASES]
)
def test_plant_matches_solve_ivp(scenario, seed, overrides):
    local, trajectory, largest = compare_with_solve_ivp(scenario, seed, overrides)
    assert largest > 0.5, "the excitation should move the followers"
    assert local < TOLERANCE, f"per-period error {local:.3g}"
    assert trajectory < TOLERANCE, f"closed-loop trajectory error {trajectory:.3g}"


def test_rk4_order():
    """Halving the step (substeps 1 -> 2) divides the per-period error by about 2^4 = 16 (RK4:
    local error C h^5 per substep, s substeps per period give C h^5 / s^4). Uses the friction
    family (``tanh(5 v)``), whose error at one substep is large enough (~4e-6) to stand well above
    solve_ivp's own. An order-3 method would give 8, order 5 32 (measured: 20)."""
    errors = [
        compare_with_solve_ivp("paper", 0, {"uncertainty": "friction", "substeps": s}, 5.0)[0]
        for s in (1, 2)
    ]
    ratio = errors[0] / errors[1]
    assert 12.0 < ratio < 32.0, (errors, ratio)


def test_derivative_is_the_paper_model():
    """``derivative`` is ``A_i x_i + b_i (u_i + f_i(x_i))`` with the leader driven by ``r``."""
    env = platoon_v0.parallel_env(scenario="paper")
    env.reset(seed=0)
    plant = env.plant
    rng = np.random.default_rng(0)
    x = rng.normal(size=(7, 2))
    u = rng.normal(size=6)
    dx = plant.derivative(x, u, 0.7)
    c = plant.coefficients
    for i in range(7):
        a = np.array([[0.0, 1.0], [plant.a1[i], plant.a2[i]]])
        b = np.array([0.0, plant.b1[i]])
        inp = 0.7 if i == 0 else u[i - 1]
        f = c[i, 0] * np.sin(x[i, 0]) + c[i, 1] * np.tanh(x[i, 1])
        np.testing.assert_allclose(dx[i], a @ x[i] + b * (inp + f), rtol=1e-14, atol=1e-14)
    assert np.all(c[0] == 0.0)


def test_batched_platoons_follow_their_own_trajectories():
    """A platoon stepped in a batch of three follows bitwise the trajectory it follows alone."""
    scenario = make_scenario("random", reference=SINE, uncertainty="gaussian")
    rng = np.random.default_rng(0)
    instances = [scenario.sample(rng) for _ in range(3)]
    config = platoon_v0.parallel_env(scenario=scenario).config

    def engine(insts):
        e = PlatoonEngine(scenario, config, len(insts))
        e.load_instances(np.arange(len(insts)), [i.plant for i in insts], [i.graph for i in insts])
        return e

    batch = engine(instances)
    alone = [engine([inst]) for inst in instances]
    for _ in range(200):
        u = rng.uniform(-5, 5, size=(3, batch.n_followers))
        batch.advance(u)
        for b, single in enumerate(alone):
            single.advance(u[b : b + 1])
            assert np.array_equal(batch.state[b], single.state[0])
            assert np.array_equal(batch.observe()[b], single.observe()[0])


@pytest.mark.parametrize("reference", [None, SINE, {"kind": "square", "period": 0.37}])
@pytest.mark.parametrize("substeps", [1, 3])
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_stacked_and_chunked_kernels_agree_bitwise(reference, substeps, dtype):
    """The two RK4 kernels are the same arithmetic: equal bitwise, state by state (default
    family; the stacked kernel integrates no other), and the state stays in its buffer."""
    overrides = {} if reference is None else {"reference": reference}
    scenario = make_scenario("random", **overrides)
    rng = np.random.default_rng(1)
    plant = stack_plants([scenario.sample(rng).plant for _ in range(4)])
    config = platoon_v0.parallel_env(scenario=scenario, substeps=substeps).config
    a, b = (
        RK4Integrator(plant, scenario.reference, 0.01, config.substeps, dtype, kernel)
        for kernel in ("stacked", "chunked")
    )
    assert a._stacked and not b._stacked
    buffer = a._pv
    for k in range(150):
        u = rng.uniform(-3, 3, size=(4, plant.n_followers)).astype(dtype)
        a.step(u)
        b.step(u)
        assert np.array_equal(a.p, b.p) and np.array_equal(a.v, b.v), k
    assert a._pv is buffer
    assert np.isfinite(a.p).all() and np.abs(a.p).max() > 0.1


def test_stacked_kernel_refuses_other_families():
    scenario = make_scenario("random", uncertainty="gaussian")
    plant = stack_plants([scenario.sample(np.random.default_rng(0)).plant])
    with pytest.raises(ValueError, match="default uncertainty family"):
        RK4Integrator(plant, scenario.reference, 0.01, 1, np.float64, "stacked")
    assert not RK4Integrator(plant, scenario.reference, 0.01)._stacked  # auto: chunked
