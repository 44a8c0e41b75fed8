"""Record rollouts of a policy as arrays, for metrics and plots.

A policy here is anything with the interface of ``baselines.policy.PlatoonPolicy``: ``reset(env,
seed)`` or ``reset_platoons(known, plant=None, index=None, seed=None)``, and batched ``act(obs
(B, N, obs_dim)) -> (B, N, 1)`` in [-1, 1]. This module does not import ``baselines``.

Two recorders:

* :func:`record_episode` drives a :class:`~platoon_env.env.PlatoonParallelEnv` (one platoon,
  the PettingZoo API, the episode ends where the env ends it);
* :func:`record_batch` drives a :class:`~platoon_env.simulation.PlatoonBatch` of ``B`` platoons
  at once (for many seeds); a platoon that diverges is frozen and marked, the others go on.

Both give a :class:`Trajectory` with a leading batch axis (``B = 1`` for an episode). Time
alignment: ``states`` and ``sync_error`` are sampled at ``time[k] = k dt``, ``k = 0..T``;
``inputs[k]`` is the input held over ``[time[k], time[k+1])`` (zero-order hold).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from platoon_env.config import EnvConfig
from platoon_env.env import PlatoonParallelEnv
from platoon_env.graph import CommunicationGraph
from platoon_env.scenarios import PlatoonInstance, ScenarioConfig
from platoon_env.simulation import PlatoonBatch


@dataclass
class Trajectory:
    """A recorded rollout of ``B`` platoons over ``T`` control periods.

    Attributes
    ----------
    time : ndarray, shape (T+1,)
        Sample times [s].
    states : ndarray, shape (B, T+1, N+1, 2)
        ``[p, v]`` of every vehicle, leader at index 0 (NaN after a platoon's end).
    sync_error : ndarray, shape (B, T+1, N, 2)
        Local synchronization errors ``e_i = sum_j a_ij (x_i - x_j)`` (leader included).
    inputs : ndarray, shape (B, T, N)
        Applied (clipped) inputs [physical units], held over each period.
    commanded : ndarray or None, shape (B, T, N)
        The policy's unclipped inputs, when it reports them (``policy.input()``).
    rewards : ndarray, shape (B, T, N)
        Per-agent rewards.
    end_step : ndarray of int, shape (B,)
        Periods simulated before the platoon ended (samples after it are NaN in a batch).
    horizon_steps : int
        Periods the rollout was meant to last: a platoon with ``end_step < horizon_steps``
        diverged (a state left ``divergence_bound`` or stopped being finite).
    graphs : list of CommunicationGraph
        The graph of each platoon.
    control_period : float
        ``dt`` [s].
    labels : dict
        Free-form description (scenario, policy, seed).
    """

    time: np.ndarray
    states: np.ndarray
    sync_error: np.ndarray
    inputs: np.ndarray
    commanded: np.ndarray | None
    rewards: np.ndarray
    end_step: np.ndarray
    horizon_steps: int
    graphs: list[CommunicationGraph]
    control_period: float
    labels: dict[str, Any] = field(default_factory=dict)

    @property
    def tracking_error(self) -> np.ndarray:
        """``x_i - x_0`` of every follower, shape (B, T+1, N, 2)."""
        return self.states[..., 1:, :] - self.states[..., :1, :]

    @property
    def diverged(self) -> np.ndarray:
        """Platoons that ended before the horizon (a state left the bound), shape (B,)."""
        return self.end_step < self.horizon_steps

    @property
    def end_time(self) -> np.ndarray:
        """Time [s] each platoon ended (the horizon unless it diverged), shape (B,)."""
        return self.time[self.end_step]


def sync_errors(states: np.ndarray, adjacency: np.ndarray) -> np.ndarray:
    """``e_i = sum_j a_ij (x_i - x_j)`` from states (..., N+1, 2) and ``adjacency`` (N+1, N+1).

    Returns shape (..., N, 2); ``adjacency`` may carry the leading axes too (..., N+1, N+1).
    """
    a = np.asarray(adjacency, dtype=float)[..., 1:, :]
    degree = a.sum(axis=-1)
    return degree[..., None] * states[..., 1:, :] - a @ states


def _reset_policy(policy: Any, batch: PlatoonBatch, seed: int | list[int] | None) -> None:
    known = batch.known_parameters()
    plant = batch.integrator.plant if getattr(policy, "privileged", False) else None
    if seed is None or isinstance(seed, (int, np.integer)):
        policy.reset_platoons(known, plant=plant, index=None, seed=seed)
        return
    seeds = list(seed)
    if len(seeds) != batch.batch_size:
        raise ValueError(f"got {len(seeds)} policy seeds for {batch.batch_size} platoons")
    policy.reset_platoons(known, plant=plant, index=None, seed=seeds[0])
    for k, s in enumerate(seeds):  # each platoon as it would be reset alone
        policy.reset_platoons(known, plant=plant, index=np.array([k]), seed=s)


def record_batch(
    scenario: ScenarioConfig,
    config: EnvConfig,
    instances: list[PlatoonInstance],
    policy: Any,
    steps: int | None = None,
    seed: int | list[int] | None = 0,
) -> Trajectory:
    """Run ``policy`` on a batch of platoons for ``steps`` control periods.

    Parameters
    ----------
    scenario, config : ScenarioConfig, EnvConfig
        As the env would use them (``config.action_repeat`` must be 1: one action per period).
    instances : list of PlatoonInstance
        One per platoon, all with the same number of followers (see :func:`env_instances`).
    policy : PlatoonPolicy-like
        Reset with ``reset_platoons(known, plant, None, seed)`` (``plant`` only if
        ``policy.privileged``).
    steps : int or None
        Control periods (default: ``config.max_cycles``).
    seed : int, list of int, or None
        Passed to the policy's reset; a list gives each platoon its own seed (platoon ``k`` then
        starts as it would in a single-platoon run with ``seeds[k]``).
    """
    if config.action_repeat != 1:
        raise ValueError("record_batch records one action per control period: use action_repeat=1")
    steps = config.max_cycles if steps is None else int(steps)
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    batch = PlatoonBatch(scenario, config, instances)
    batch.reset()
    _reset_policy(policy, batch, seed)
    b, n = batch.batch_size, batch.n_followers
    states = np.full((b, steps + 1, n + 1, 2), np.nan)
    inputs = np.zeros((b, steps, n))
    rewards = np.zeros((b, steps, n))
    commanded = None
    report = callable(getattr(policy, "input", None))
    if report:
        commanded = np.zeros((b, steps, n))
    end = np.full(b, steps, dtype=np.int64)
    alive = np.ones(b, dtype=bool)
    states[:, 0] = batch.state
    u_max = config.u_max
    with np.errstate(all="ignore"):
        for k in range(steps):
            a = np.asarray(policy.act(batch.observe()), dtype=np.float64)[..., 0]
            u = np.clip(np.nan_to_num(a, nan=0.0), -1.0, 1.0) * u_max
            u[~alive] = 0.0
            reward, largest = batch.step(u)
            inputs[:, k] = u
            rewards[:, k] = reward
            if report:
                commanded[:, k] = policy.input()
            states[alive, k + 1] = batch.state[alive]
            died = alive & ~(largest <= config.divergence_bound)
            if died.any():
                end[died] = k + 1
                alive &= ~died
    adjacency = np.stack([g.adjacency for g in batch.graphs])
    return Trajectory(
        time=np.arange(steps + 1) * config.control_period,
        states=states,
        sync_error=sync_errors(states, adjacency[:, None]),
        inputs=inputs,
        commanded=commanded,
        rewards=rewards,
        end_step=end,
        horizon_steps=steps,
        graphs=list(batch.graphs),
        control_period=config.control_period,
        labels={"scenario": scenario.name},
    )


def env_instances(env: PlatoonParallelEnv, seeds: list[int] | np.ndarray) -> list[PlatoonInstance]:
    """The platoons ``env.reset(seed=s)`` draws for each seed (same plant and graph)."""
    instances = []
    for s in seeds:
        env.reset(seed=int(s))
        instances.append(PlatoonInstance(env.plant, env.graph))
    return instances


def record_episode(
    env: PlatoonParallelEnv, policy: Any, seed: int | None = 0, policy_seed: int | None = None
) -> Trajectory:
    """Run one episode of a ParallelEnv with a policy (``act`` on the stacked observations).

    ``env.reset(seed=seed)`` then ``policy.reset(env, policy_seed)`` (default: ``seed``). The
    trajectory has ``B = 1`` and ends where the env ended the episode.
    """
    config = env.config
    if config.action_repeat != 1:
        raise ValueError(
            "record_episode records one sample per control period: use action_repeat=1"
        )
    observations, _ = env.reset(seed=seed)
    policy.reset(env, seed if policy_seed is None else policy_seed)
    report = callable(getattr(policy, "input", None))
    states = [env.vehicle_states().copy()]
    inputs, commanded, rewards = [], [], []
    agents = list(env.agents)
    terminated = False
    while env.agents:
        obs = np.stack([observations[a] for a in agents])[None]
        actions = policy.act(obs)[0]
        observations, reward, terms, _, infos = env.step(dict(zip(agents, actions)))
        inputs.append([infos[a]["applied_input"] for a in agents])
        rewards.append([reward[a] for a in agents])
        if report:
            commanded.append(np.asarray(policy.input())[0])
        states.append(env.vehicle_states().copy())
        terminated = any(terms.values())
    steps = len(inputs)
    states_arr = np.array(states)[None]
    return Trajectory(
        time=np.arange(steps + 1) * config.control_period,
        states=states_arr,
        sync_error=sync_errors(states_arr, env.graph.adjacency),
        inputs=np.array(inputs, dtype=float)[None],
        commanded=np.array(commanded)[None] if report else None,
        rewards=np.array(rewards, dtype=float)[None],
        end_step=np.array([steps]),
        horizon_steps=env.max_cycles,
        graphs=[env.graph],
        control_period=config.control_period,
        labels={"scenario": env.scenario.name, "seed": seed, "terminated": terminated},
    )
