"""Tianshou: its ``PettingZooEnv`` around the AEC env (``platoon_v0.env``), collected with a
``Collector`` and a ``MultiAgentPolicy`` of one shared random policy.

Every collected AEC step is replayed on the bare ParallelEnv (same seed, same actions): the
acting agent and its observation, the reward vector (zero but on the step that closes a cycle of
the agents, where it is the ParallelEnv step's rewards), episode ends, and the episode returns
of the collector's stats.

Tianshou 2.1.0 keeps the reward list of ``PettingZooEnv`` across resets and writes into it only
the rewards of the agents the AEC env has: in ``random-size`` an episode of fewer followers than
the previous one reports the absent followers' last rewards again at every step. The tests use
:class:`FreshRewardsPettingZooEnv` (the list zeroed at reset) for ``random-size``; a canary test
shows the bug.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

pytest.importorskip("tianshou", reason="tianshou is not installed (see .ci/constraints.txt)")

from tianshou.algorithm.algorithm_base import Policy
from tianshou.algorithm.multiagent.marl import MultiAgentPolicy
from tianshou.data import Batch, Collector, ReplayBuffer
from tianshou.env import DummyVectorEnv, PettingZooEnv

from platoon_env import platoon_v0

pytestmark = pytest.mark.filterwarnings(
    "ignore:Sequence has shape:UserWarning", "ignore::DeprecationWarning"
)

# 10 steps of the ParallelEnv per episode, ending at the horizon (a wide bound: no divergence)
SHORT = {"action_repeat": 10, "horizon": 1.0, "divergence_bound": 1e3}


class FreshRewardsPettingZooEnv(PettingZooEnv):
    """Tianshou's ``PettingZooEnv`` with its reward list zeroed at every reset."""

    def reset(self, *args: Any, **kwargs: Any) -> tuple[dict, dict]:
        self.rewards = [0] * len(self.agents)
        return super().reset(*args, **kwargs)


class RecordingRandomPolicy(Policy):
    """Uniform actions in [-1, 1] from a seeded generator; keeps every action it returns, in
    order (MultiAgentPolicy hands it each acting agent's observation array, one per AEC step
    with one env)."""

    def __init__(self, action_space, seed: int) -> None:
        super().__init__(action_space=action_space)
        self.rng = np.random.default_rng(seed)
        self.actions: list[np.ndarray] = []

    def forward(self, batch: Batch, state: Any = None, **kwargs: Any) -> Batch:
        act = self.rng.uniform(-1, 1, size=(len(batch), 1)).astype(np.float32)
        self.actions.extend(act)
        return Batch(act=act)


def collect(scenario: str, seed: int, n_episode: int, wrapper=PettingZooEnv):
    """``n_episode`` episodes of one env from a reset with ``seed``: (collector, policy)."""

    def make():
        return wrapper(platoon_v0.env(scenario=scenario, **SHORT))

    probe = make()
    policy = RecordingRandomPolicy(probe.action_space, seed=seed)
    multi = MultiAgentPolicy({agent: policy for agent in probe.agents})  # one shared policy
    collector = Collector(multi, DummyVectorEnv([make]), ReplayBuffer(10_000))
    collector.reset(gym_reset_kwargs={"seed": seed})
    stats = collector.collect(n_episode=n_episode)
    return collector, policy, stats


def replay(collector, policy, scenario: str, seed: int) -> list[np.ndarray]:
    """Check every AEC step of the collector's buffer against the bare ParallelEnv fed the same
    actions; return each episode's returns over the possible agents (bare env)."""
    buf = collector.buffer
    env = platoon_v0.parallel_env(scenario=scenario, **SHORT)
    possible = env.possible_agents
    obs, _ = env.reset(seed=seed)
    actions: dict[str, np.ndarray] = {}
    returns, total = [], np.zeros(len(possible))
    assert len(policy.actions) == len(buf)
    for k in range(len(buf)):
        agents = env.agents
        agent = buf.obs.agent_id[k]
        assert agent == agents[len(actions)], "agents act in env.agents order"
        np.testing.assert_array_equal(buf.obs.obs[k], obs[agent])
        np.testing.assert_array_equal(buf.act[k], policy.actions[k])
        actions[agent] = buf.act[k]
        expected = np.zeros(len(possible))
        if len(actions) == len(agents):  # the cycle is closed: the ParallelEnv steps
            obs, rewards, terminations, truncations, _ = env.step(actions)
            actions = {}
            for i, a in enumerate(possible):
                expected[i] = rewards.get(a, 0.0)
            total += expected
            terminated = any(terminations.values())
            truncated = any(truncations.values())
            assert bool(buf.terminated[k]) == terminated
            assert bool(buf.truncated[k]) == truncated
            if terminated or truncated:
                returns.append(total)
                total = np.zeros(len(possible))
                obs, _ = env.reset()
        else:
            assert not buf.done[k]
        np.testing.assert_array_equal(buf.rew[k], expected)
    assert not actions and not total.any(), "the buffer ends with an episode"
    return returns


@pytest.mark.parametrize("scenario", ["paper", "paper-comm-loss", "random"])
def test_collector_matches_bare_env(scenario: str) -> None:
    collector, policy, stats = collect(scenario, seed=2, n_episode=3)
    returns = replay(collector, policy, scenario, seed=2)
    assert len(returns) == stats.n_collected_episodes == 3
    assert list(stats.lens) == [10 * 6] * 3  # AEC steps: 10 cycles of 6 followers
    np.testing.assert_allclose(stats.returns, np.stack(returns), rtol=1e-12)
    assert (stats.returns < 0).all()


def test_random_size_collector_matches_bare_env() -> None:
    collector, policy, stats = collect(
        "random-size", seed=0, n_episode=4, wrapper=FreshRewardsPettingZooEnv
    )
    returns = replay(collector, policy, "random-size", seed=0)
    sizes = [int(np.count_nonzero(r)) for r in returns]
    assert len(set(sizes)) >= 2 and min(sizes) < 8, sizes  # platoons of different sizes
    assert list(stats.lens) == [10 * n for n in sizes]
    np.testing.assert_allclose(stats.returns, np.stack(returns), rtol=1e-12)


def test_tianshou_pettingzoo_env_keeps_stale_rewards_on_random_size() -> None:
    """Canary for the Tianshou bug worked around above: with its own ``PettingZooEnv``, a smaller
    platoon after a larger one gets the absent followers' last rewards at every step. If this
    fails, Tianshou fixed it and :class:`FreshRewardsPettingZooEnv` can go."""
    _, _, stats = collect("random-size", seed=0, n_episode=4)
    _, _, fresh = collect("random-size", seed=0, n_episode=4, wrapper=FreshRewardsPettingZooEnv)
    np.testing.assert_array_equal(stats.lens, fresh.lens)  # the same episodes
    absent = fresh.returns == 0
    assert absent.any()
    assert (stats.returns[absent] != 0).any()
    np.testing.assert_allclose(stats.returns[~absent], fresh.returns[~absent], rtol=1e-12)
