"""The env's MDP cannot be gamed by diverging: ending an episode early never pays.

With the default termination penalty a terminal step returns ``-c_i (T - t)``, the most the rest
of the horizon could cost within the divergence bound, so (property tests over random scenarios)
holding a full input either way, or none, returns less than the MRAC baseline and less than any
run that reaches the horizon, and a diverging run returns no more than the bound on staying in
bounds. The MRAC's returns are of order 1 to 100 per agent.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from baselines import make_policy
from platoon_env import platoon_v0
from platoon_env.config import EnvConfig
from platoon_env.vector_env import PlatoonVectorEnv

B = 4


class _Hold:
    """Every follower holds the action ``value``."""

    def __init__(self, value: float):
        self.value = value

    def reset_platoons(self, *args, **kwargs) -> None:
        pass

    def act(self, obs: np.ndarray) -> np.ndarray:
        return np.full((*obs.shape[:-1], 1), self.value, dtype=np.float32)


def _returns(policy, scenario: str, seed: int, horizon: float, **kwargs):
    """Per-platoon returns (summed over agents and steps of each platoon's first episode), the
    step each first episode ended at, whether it diverged, and the env."""
    env = PlatoonVectorEnv(
        B, scenario=scenario, horizon=horizon, autoreset_mode="NextStep", **kwargs
    )
    obs, _ = env.reset(seed=seed)
    env.reset_policy(policy, seed=0)
    total = np.zeros(B)
    ended = np.full(B, -1)
    diverged = np.zeros(B, dtype=bool)
    for t in range(env.max_cycles):
        alive = ended < 0
        with np.errstate(all="ignore"):
            obs, reward, term, trunc, _ = env.step(policy.act(obs))
        total[alive] += reward[alive].sum(axis=1)
        done = alive & (term | trunc)
        ended[done] = t + 1
        diverged |= done & term
        if (ended >= 0).all():
            break
    return total, ended, diverged, env


SCENARIOS = ["paper", "paper-estimation", "paper-comm-loss", "paper-dag", "random", "random-size"]


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    scenario=st.sampled_from(SCENARIOS),
    seed=st.integers(0, 10_000),
    horizon=st.floats(3.0, 20.0),
)
def test_diverging_never_returns_more_than_reaching_the_horizon(scenario, seed, horizon):
    mrac, _, mrac_diverged, env = _returns(make_policy("mrac"), scenario, seed, horizon)
    oracle, _, oracle_diverged, _ = _returns(make_policy("oracle"), scenario, seed, horizon)
    assert not mrac_diverged.any() and not oracle_diverged.any()
    reached = np.minimum(mrac, oracle)  # runs that reached the horizon, per platoon
    config = env.config
    bound = (config.running_cost_bound(env._engine.degree) * env.active_agents).sum(axis=1)
    for value in (1.0, -1.0, 0.0):
        held, ended, diverged, _ = _returns(_Hold(value), scenario, seed, horizon)
        if value:  # full input diverges within a second; zero input within about 2 to 6 s
            assert diverged.all(), (value, ended)
        assert (held[diverged] < reached[diverged]).all(), (value, held, reached)
        # At least the largest cost of the rest of the horizon within the bound:
        remaining = (env.max_cycles - ended + 1) * config.decision_period
        assert (held[diverged] <= -(bound * remaining)[diverged] * (1 - 1e-12)).all()


def test_terminal_reward_is_the_remaining_horizon_at_the_bound():
    env = platoon_v0.parallel_env(scenario="paper-dag", horizon=10.0)
    env.reset(seed=0)
    t = 0
    while True:
        t += 1
        _, rewards, terms, _, _ = env.step(dict.fromkeys(env.agents, np.ones(1, np.float32)))
        if any(terms.values()):
            break
    config = env.config
    degree = np.array([env.graph.adjacency[i].sum() for i in range(1, 7)])
    expected = -config.running_cost_bound(degree) * (10.0 - (t - 1) * config.decision_period)
    np.testing.assert_allclose(list(rewards.values()), expected, rtol=1e-12)
    # Written out: |e| <= 2 * 50 * d, rho(e) = e^2 25 / (25 + e^2), effort 1e-3 * 50^2;
    # vehicle 4 has two in-neighbours (d = 2).
    e = 100.0 * degree
    rate = 2.0 * e**2 * 25.0 / (25.0 + e**2) + 2.5
    np.testing.assert_allclose(-np.array(list(rewards.values())) / rate, 10.0 - (t - 1) * 0.01)
    quadratic = platoon_v0.parallel_env(scenario="paper-dag", horizon=10.0, error_scale=None)
    e2 = 2.0 * e**2 + 2.5
    np.testing.assert_allclose(quadratic.unwrapped.config.running_cost_bound(degree), e2)


def test_sensible_returns_are_of_order_one_to_a_hundred_per_agent():
    for scenario in ("paper", "paper-estimation", "random"):
        mrac, *_ = _returns(make_policy("mrac"), scenario, 20_000, 40.0)
        per_agent = mrac / 6
        assert ((per_agent > -100) & (per_agent < -0.1)).all(), (scenario, per_agent)


def test_legacy_mdp_and_reward_scale():
    """``termination_penalty=0`` is the first release's terminal reward (the step's own cost,
    floored); a fixed penalty is subtracted; ``reward_scale`` multiplies every reward."""
    hold = _Hold(1.0)
    legacy, ended, *_ = _returns(hold, "paper", 0, 5.0, termination_penalty=0.0)
    fixed, _, *_ = _returns(hold, "paper", 0, 5.0, termination_penalty=100.0)
    np.testing.assert_allclose(fixed, legacy - 6 * 100.0, rtol=1e-12)
    scaled, _, *_ = _returns(hold, "paper", 0, 5.0, termination_penalty=0.0, reward_scale=0.01)
    np.testing.assert_allclose(scaled, 0.01 * legacy, rtol=1e-12)
    auto, _, *_ = _returns(hold, "paper", 0, 5.0)
    auto_scaled, _, *_ = _returns(hold, "paper", 0, 5.0, reward_scale=0.01)
    np.testing.assert_allclose(auto_scaled, 0.01 * auto, rtol=1e-12)
    assert (auto < legacy).all() and (ended > 1).all()


def test_default_bound_and_penalty_are_documented_values():
    config = EnvConfig()
    assert config.divergence_bound == 50.0 and config.termination_penalty == "horizon"
    with pytest.raises(ValueError, match="termination_penalty"):
        EnvConfig(termination_penalty="sometimes")


@pytest.mark.parametrize("error_scale", [5.0, 0.3, None])
def test_running_cost_is_the_saturated_error_of_the_true_states(error_scale):
    """The reward of a step, rebuilt from the states: ``-tau (rho(e_p) + rho(e_v) + w_u u^2)``
    with ``e_i = sum_j a_ij (x_i - x_j)`` and ``rho(e) = e^2 s^2 / (s^2 + e^2)`` (``e^2``
    without a scale)."""
    env = platoon_v0.parallel_env(scenario="paper-dag", error_scale=error_scale)
    env.reset(seed=1)
    adjacency = env.unwrapped.graph.adjacency
    rng = np.random.default_rng(0)
    for _ in range(60):
        actions = {a: rng.uniform(-0.4, 0.4, size=1).astype(np.float32) for a in env.agents}
        _, rewards, terms, _, infos = env.step(actions)
        assert not any(terms.values())
        x = env.unwrapped.vehicle_states()
        e = (adjacency[1:, :, None] * (x[1:, None, :] - x[None, :, :])).sum(axis=1)
        sq = e**2
        rho = sq if error_scale is None else sq * error_scale**2 / (error_scale**2 + sq)
        u = np.array([infos[a]["applied_input"] for a in env.agents]).reshape(-1)
        expected = -0.01 * (rho.sum(axis=1) + 1e-3 * u**2)
        np.testing.assert_allclose(list(rewards.values()), expected, rtol=1e-9, atol=1e-15)


def test_error_scale_is_checked():
    with pytest.raises(ValueError, match=r"error_scale must be in \(0, "):
        EnvConfig(error_scale=0.0)
    with pytest.raises(TypeError, match="error_scale must be a real number"):
        EnvConfig(error_scale="5")
