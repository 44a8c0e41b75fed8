"""Beyond the paper's idealizations (docs/model.md, realism models): communication delay,
measurement noise and actuator lag.

* Off (zero) is the env as it was, bitwise; on, the ParallelEnv and the batched env agree
  bitwise (platoon ``b`` is the ParallelEnv seeded ``seed + b``).
* Delay: a received value is the sender's value ``k`` periods earlier, exactly (the initial
  state before ``k`` periods have passed); per-link delays drawn from a range are per link.
* Noise: zero-mean Gaussian with the configured standard deviations, reproducible per seed; the
  true state drives the plant, the reward and ``infos``.
* Lag: the plant with first-order actuators against ``solve_ivp`` of the augmented ODE, and the
  lag-free plant as ``tau -> 0``.
* Bad values are errors naming the field; PettingZoo's checkers pass on the new scenarios.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from platoon_env import platoon_v0
from platoon_env.observations import ObservationLayout
from platoon_env.vector_env import PlatoonVectorEnv

with warnings.catch_warnings():
    warnings.simplefilter("ignore")

REALISM = ["paper-delay", "random-delay", "paper-noise", "paper-lag", "realistic"]


_LAYOUT1 = ObservationLayout(1)  # the chain's observation: one neighbour slot


def _actions(rng, agents, scale=0.3):
    values = rng.uniform(-scale, scale, size=len(agents)).astype(np.float32)
    return {a: values[k : k + 1] for k, a in enumerate(agents)}


def _run(env, seed, steps, scale=0.3):
    """Observations, rewards and states of ``steps`` steps of random actions."""
    rng = np.random.default_rng(seed)
    out = [env.reset(seed=seed)[0]]
    states = [env.vehicle_states().copy()]
    rewards = []
    for _ in range(steps):
        if not env.agents:
            break
        obs, r, *_ = env.step(_actions(rng, env.agents, scale))
        out.append(obs)
        rewards.append(r)
        states.append(env.vehicle_states().copy())
    return out, rewards, states


@pytest.mark.parametrize("scenario", ["paper", "paper-comm-loss", "random", "random-size"])
def test_effects_at_zero_are_the_env_as_it_was(scenario, same):
    zero = {"comm_delay": 0, "measurement_noise": 0.0, "actuator_lag": 0.0}
    plain = platoon_v0.parallel_env(scenario=scenario)
    zeroed = platoon_v0.parallel_env(scenario=scenario, **zero)
    assert not zeroed.scenario.realistic and zeroed.scenario.effects == plain.scenario.effects
    same(_run(plain, 4, 150), _run(zeroed, 4, 150))
    venv, vzero = (PlatoonVectorEnv(3, scenario=scenario, **kw) for kw in ({}, zero))
    same(venv.reset(seed=1), vzero.reset(seed=1))
    actions = np.random.default_rng(0).uniform(-0.3, 0.3, size=(50, 3, venv.n_agents, 1))
    for a in actions:
        same(venv.step(a)[:4], vzero.step(a)[:4])


@pytest.mark.parametrize(
    ("scenario", "b", "action_repeat"),
    [(name, 3, 1) for name in REALISM]
    + [
        ("realistic", 200, 1),  # a large batch: the noise of the measurements taken only
        ("realistic", 3, 3),  # noise blocks of observations 3 periods apart
        ("paper-noise", 200, 2),
    ],
)
def test_batched_platoons_equal_parallel_envs_with_effects(scenario, b, action_repeat):
    """Platoon k of a batch is, bitwise, the ParallelEnv seeded with seed + k, across
    auto-resets, for each effect, for small and large batches (two ways of drawing the noise)
    and with action repeats (observations every few periods)."""
    seed = 20
    kwargs = {"max_cycles": 60 // action_repeat, "action_repeat": action_repeat}
    venv = PlatoonVectorEnv(b, scenario=scenario, **kwargs)
    envs = [platoon_v0.parallel_env(scenario=scenario, **kwargs) for _ in range(b)]
    obs, _ = venv.reset(seed=seed)
    singles = [env.reset(seed=seed + k)[0] for k, env in enumerate(envs)]
    rng = np.random.default_rng(2)
    for t in range(150 // action_repeat):  # two auto-resets
        for k, o in enumerate(singles):
            assert obs[k].tobytes() == np.stack(list(o.values())).tobytes(), (t, k)
        actions = rng.uniform(-0.3, 0.3, size=(b, venv.n_agents, 1)).astype(np.float32)
        obs, rewards, _, _, _info = venv.step(actions)
        for k, env in enumerate(envs):
            o, r, te, tr, _ = env.step({a: actions[k, j] for j, a in enumerate(env.agents)})
            assert rewards[k].tobytes() == np.array(list(r.values())).tobytes(), (t, k)
            singles[k] = env.reset()[0] if (te["follower_1"] or tr["follower_1"]) else o


@pytest.mark.parametrize("k", [1, 3, 7])
def test_delayed_link_delivers_the_senders_value_k_periods_earlier(k):
    env = platoon_v0.parallel_env(scenario="paper", comm_delay=k)
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    states = [env.vehicle_states().copy()]
    inputs = [np.zeros(6)]
    for t in range(40):
        obs, _, _, _, infos = env.step(_actions(rng, env.agents))
        states.append(env.vehicle_states().copy())
        inputs.append(np.array([infos[a]["applied_input"] for a in env.agents]))
        for i in range(2, 7):  # follower i hears i - 1 (the chain), in slot 0
            seen = obs[f"follower_{i}"][_LAYOUT1.slot_index(0, "neighbor_state")]
            sent = states[max(0, t + 1 - k)][i - 1]
            assert np.array_equal(seen, sent.astype(np.float32)), (t, i)
            u = obs[f"follower_{i}"][_LAYOUT1.slot_index(0, "neighbor_input")][0]
            assert u == np.float32(inputs[max(0, t + 1 - k)][i - 2]), (t, i)
        leader = obs["follower_1"][6:9]  # the leader's state and r over the leader link
        assert np.array_equal(leader[:2], states[max(0, t + 1 - k)][0].astype(np.float32))


def test_per_link_delays_are_drawn_per_link_and_episode():
    env = PlatoonVectorEnv(4, scenario="random-delay")
    env.reset(seed=0)
    channel = env._engine.channel
    (delay,) = channel.effects  # the DelayRuntime of the scenario's CommDelay
    used = channel.weight > 0
    delays = delay.delay[used]
    assert delays.min() >= 0 and delays.max() <= 10 and len(np.unique(delays)) > 3
    assert (delay.delay[~used] == 0).all()
    first = delay.delay.copy()
    env.reset()
    assert not np.array_equal(first, delay.delay)  # drawn again for the next episode


def test_a_delay_matrix_sets_each_link():
    matrix = np.zeros((7, 7), dtype=int)
    matrix[3, 2] = 4  # only the link 2 -> 3 is late
    env = platoon_v0.parallel_env(scenario="paper", comm_delay=matrix)
    env.reset(seed=0)
    rng = np.random.default_rng(1)
    states = [env.vehicle_states().copy()]
    for t in range(10):
        obs, *_ = env.step(_actions(rng, env.agents))
        states.append(env.vehicle_states().copy())
        for i, lag in ((3, 4), (4, 0), (2, 0)):
            seen = obs[f"follower_{i}"][_LAYOUT1.slot_index(0, "neighbor_state")]
            assert np.array_equal(seen, states[max(0, t + 1 - lag)][i - 1].astype(np.float32))


def test_noise_is_gaussian_with_the_given_deviations_and_reproducible():
    # Short episodes at small inputs: the open-loop unstable followers stay small enough that
    # float32 observations resolve the noise.
    env = platoon_v0.parallel_env(scenario="paper", measurement_noise=(0.05, 0.02), horizon=2.0)
    errors_own, errors_nb = [], []
    rng = np.random.default_rng(0)
    for seed in range(5):
        obs, _ = env.reset(seed=seed)
        while env.agents:
            x = env.vehicle_states()
            for i in range(1, 7):
                errors_own.append(obs[f"follower_{i}"][0:2] - x[i])
                if i > 1:
                    errors_nb.append(
                        obs[f"follower_{i}"][_LAYOUT1.slot_index(0, "neighbor_state")] - x[i - 1]
                    )
            obs, *_ = env.step(_actions(rng, env.agents, 0.05))
    for errors in (np.array(errors_own), np.array(errors_nb)):
        n = len(errors)
        assert n > 4000
        np.testing.assert_allclose(errors.std(axis=0), [0.05, 0.02], rtol=0.05)
        assert (np.abs(errors.mean(axis=0)) < 4 * np.array([0.05, 0.02]) / np.sqrt(n)).all()
        kurtosis = ((errors - errors.mean(0)) ** 4).mean(0) / errors.var(0) ** 2
        np.testing.assert_allclose(kurtosis, 3.0, atol=0.3)  # Gaussian tails
    a, b = (_run(platoon_v0.parallel_env(scenario="paper-noise"), 5, 30) for _ in range(2))
    c = _run(platoon_v0.parallel_env(scenario="paper-noise"), 6, 30)
    assert all(np.array_equal(np.stack(list(x.values())), np.stack(list(y.values())))
               for x, y in zip(a[0], b[0]))  # fmt: skip
    assert not np.array_equal(np.stack(list(a[0][3].values())), np.stack(list(c[0][3].values())))


def test_noise_leaves_the_plant_and_the_reward_true(same):
    """The same actions give the same true states, rewards and tracking errors with and without
    noise: noise is in what the followers see only."""
    clean = platoon_v0.parallel_env(scenario="paper")
    noisy = platoon_v0.parallel_env(scenario="paper", measurement_noise=0.1)
    clean.reset(seed=0)
    noisy.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(50):
        actions = _actions(rng, clean.agents)
        o1, r1, _, _, i1 = clean.step(actions)
        o2, r2, _, _, i2 = noisy.step(actions)
        same(r1, r2)
        same(i1, i2)
        assert not np.array_equal(o1["follower_2"], o2["follower_2"])
    assert np.array_equal(clean.vehicle_states(), noisy.vehicle_states())


def test_actuator_lag_matches_solve_ivp_of_the_augmented_plant():
    tau, dt = 0.1, 0.01
    env = platoon_v0.parallel_env(scenario="random", actuator_lag=tau, reference="sine")
    env.reset(seed=2)
    plant, reference = env.plant, env.scenario.reference
    n = plant.n_followers

    def rhs(t, y, u):
        x, ua = y[: 2 * (n + 1)].reshape(n + 1, 2), y[2 * (n + 1) :]
        return np.concatenate([plant.derivative(x, ua, reference(t)).ravel(), (u - ua) / tau])

    rng = np.random.default_rng(0)
    worst = 0.0
    for k in range(100):
        y0 = np.concatenate([env.vehicle_states().ravel(), env.batched._engine.plant.applied[0]])
        actions = _actions(rng, env.agents, 0.2)
        _, _, _, _, infos = env.step(actions)
        u = np.array([infos[a]["applied_input"] for a in env.agents])
        sol = solve_ivp(
            rhs, (k * dt, (k + 1) * dt), y0, method="DOP853", rtol=1e-11, atol=1e-12, args=(u,)
        )
        mine = np.concatenate([env.vehicle_states().ravel(), env.batched._engine.plant.applied[0]])
        worst = max(worst, float(np.abs(mine - sol.y[:, -1]).max()))
    assert worst < 1e-6, worst
    obs, *_ = env.step(dict.fromkeys(env.agents, np.ones(1, np.float32)))
    assert obs["follower_1"][2] == np.float32(env.batched._engine.plant.applied[0, 0])  # u_a seen


def test_short_lags_approach_the_lag_free_plant():
    rng = np.random.default_rng(3)
    actions = [_actions(rng, [f"follower_{i}" for i in range(1, 7)]) for _ in range(100)]

    def final_state(**kwargs):
        env = platoon_v0.parallel_env(scenario="paper", **kwargs)
        env.reset(seed=0)
        for a in actions:
            env.step(a)
        return env.vehicle_states()

    free = final_state()
    gaps = [
        float(np.abs(final_state(actuator_lag=tau, substeps=substeps) - free).max())
        for tau, substeps in ((0.01, 1), (0.003, 2), (0.001, 5))
    ]
    assert gaps[0] > gaps[1] > gaps[2] and gaps[2] < 0.2 * gaps[0], gaps


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"comm_delay": -1}, r"comm_delay must be an integer in \[0, 100\]"),
        ({"comm_delay": 101}, r"comm_delay must be an integer in \[0, 100\]"),
        ({"comm_delay": 2.5}, r"comm_delay must be an integer"),
        ({"comm_delay": True}, r"comm_delay must be an integer"),
        ({"comm_delay": (5, 2)}, r"comm_delay must have low <= high"),
        ({"comm_delay": (0, 500)}, r"comm_delay range must be in \[0, 100\] periods"),
        ({"comm_delay": np.ones((3, 3), int)}, r"comm_delay matrix must be \(7, 7\) integers"),
        ({"measurement_noise": -0.1}, r"measurement_noise must be in \[0, 10\]"),
        ({"measurement_noise": (0.1,)}, r"measurement_noise must be a number or \(s_p, s_v\)"),
        ({"measurement_noise": "0.1"}, r"measurement_noise must be a real number"),
        ({"actuator_lag": -0.1}, r"actuator_lag must be in \[0, 10\]"),
        ({"actuator_lag": (0.0, 0.1)}, r"actuator_lag range must be in \(0, 10\] s"),
        ({"actuator_lag": 0.001}, r"needs an RK4 step <= 2 tau.*raise substeps to at least 5"),
    ],
)
def test_bad_realism_values_are_errors(kwargs, message):
    with pytest.raises((ValueError, TypeError), match=message):
        platoon_v0.parallel_env(scenario="paper", **kwargs)


def test_a_delay_matrix_needs_fixed_vehicles():
    with pytest.raises(ValueError, match="needs fixed vehicles"):
        platoon_v0.parallel_env(scenario="random", comm_delay=np.zeros((7, 7), int))
