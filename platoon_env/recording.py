"""Record rollouts of a policy as arrays, for metrics and plots.

A policy here is anything with the interface of `baselines.policy.PlatoonPolicy`: `reset(env,
seed)` or `reset_platoons(known, plant=None, index=None, seed=None)`, and batched `act(obs
(B, N, obs_dim)) -> (B, N, 1)` in [-1, 1]. This module does not import `baselines`.

Two recorders:

* [`record_episode`][platoon_env.recording.record_episode] drives a
  [`PlatoonParallelEnv`][platoon_env.env.PlatoonParallelEnv] (one platoon, the PettingZoo API, the
  episode ends where the env ends it);
* [`record_batch`][platoon_env.recording.record_batch] drives a
  [`PlatoonVectorEnv`][platoon_env.vector_env.PlatoonVectorEnv] of `B` platoons at once (for many
  seeds); a platoon that diverges is marked and its samples after that are NaN, the others go on.

Both give a [`Trajectory`][platoon_env.recording.Trajectory] with a leading batch axis (`B = 1` for
an episode), sampled once per env step: at the control period `dt` for an env with
`action_repeat = 1` (how the benchmark records every policy: a learned agent then holds its own
decisions, see [`platoon_env.decision`][platoon_env.decision]), at the decision period
`action_repeat dt` otherwise. Time alignment: `states` and `sync_error` are sampled at
`time[k] = k dt`, `k = 0..T`; `inputs[k]` is the input held over `[time[k], time[k+1])` (zero-order
hold).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from platoon_env.env import PlatoonParallelEnv
from platoon_env.graph import CommunicationGraph
from platoon_env.vector_env import PlatoonVectorEnv


@dataclass
class Trajectory:
    """A recorded rollout of `B` platoons over `T` control periods.

    Attributes
    ----------
    time : ndarray, shape (T+1,)
        Sample times [s].
    states : ndarray, shape (B, T+1, N+1, 2)
        `[p, v]` of every vehicle, leader at index 0 (NaN after a platoon's end).
    sync_error : ndarray, shape (B, T+1, N, 2)
        Local synchronization errors `e_i = sum_j a_ij (x_i - x_j)` (leader included).
    inputs : ndarray, shape (B, T, N)
        Applied (clipped) inputs [physical units], held over each period.
    commanded : ndarray or None, shape (B, T, N)
        The policy's unclipped inputs, when it reports them (`policy.input()`).
    rewards : ndarray, shape (B, T, N)
        Per-agent rewards.
    end_step : ndarray of int, shape (B,)
        Periods simulated before the platoon ended (samples after it are NaN in a batch).
    horizon_steps : int
        Periods the rollout was meant to last: a platoon with `end_step < horizon_steps`
        diverged (a state left `divergence_bound` or stopped being finite).
    graphs : list of CommunicationGraph
        The graph of each platoon.
    control_period : float
        `dt` [s], the sample period (the env's decision period: its control period when
        `action_repeat = 1`).
    active : ndarray of bool, shape (B, N), or None
        Which followers exist in each platoon (platoons of drawn size are padded to the
        largest, `random-size`); None: all of them.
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
    active: np.ndarray | None = None
    labels: dict[str, Any] = field(default_factory=dict)

    @property
    def tracking_error(self) -> np.ndarray:
        """`x_i - x_0` of every follower, shape (B, T+1, N, 2)."""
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
    """`e_i = sum_j a_ij (x_i - x_j)` from states (..., N+1, 2) and `adjacency` (N+1, N+1).

    Returns shape (..., N, 2); `adjacency` may carry the leading axes too (..., N+1, N+1).
    """
    a = np.asarray(adjacency, dtype=float)[..., 1:, :]
    degree = a.sum(axis=-1)
    return degree[..., None] * states[..., 1:, :] - a @ states


def record_batch(
    env: PlatoonVectorEnv,
    policy: Any,
    seeds: list[int] | np.ndarray,
    steps: int | None = None,
    policy_seed: int | list[int] | None = 0,
) -> Trajectory:
    """Run `policy` on a batch of platoons for `steps` env steps.

    Parameters
    ----------
    env : PlatoonVectorEnv
        `len(seeds)` platoons (one sample per env step: per control period with
        `action_repeat = 1`) and
        `autoreset_mode = NEXT_STEP` (a platoon's episode ends where it diverges; what the env
        does with it afterwards is not recorded).
    policy : PlatoonPolicy-like
        Reset with `env.reset_policy(policy, seed=policy_seed)`.
    seeds : list of int
        Platoon `k` is reset with `seeds[k]`: the platoon and episode a ParallelEnv
        `reset(seed=seeds[k])` gives.
    steps : int or None
        Control periods (default: the env's `max_cycles`).
    policy_seed : int, list of int, or None
        Passed to the policy's reset; a list gives each platoon its own seed (platoon `k` then
        starts as it would in a single-platoon run with `policy_seed[k]`).
    """
    if env.autoreset_mode.name != "NEXT_STEP":
        raise ValueError("record_batch needs an env with autoreset_mode='NextStep'")
    seeds = [int(s) for s in seeds]
    if len(seeds) != env.num_envs:
        raise ValueError(f"got {len(seeds)} seeds for {env.num_envs} platoons")
    steps = env.max_cycles if steps is None else int(steps)
    if steps < 1 or steps > env.max_cycles:
        raise ValueError(f"steps must be in [1, max_cycles={env.max_cycles}], got {steps}")
    obs, _ = env.reset(seed=seeds)
    env.reset_policy(policy, seed=policy_seed)
    b, n = env.num_envs, env.n_agents
    states = np.full((b, steps + 1, n + 1, 2), np.nan)
    inputs = np.zeros((b, steps, n))
    rewards = np.zeros((b, steps, n))
    commanded = None
    report = callable(getattr(policy, "input", None))
    if report:
        commanded = np.zeros((b, steps, n))
    end = np.full(b, steps, dtype=np.int64)
    alive = np.ones(b, dtype=bool)
    states[:, 0] = env.vehicle_states()
    graphs = env.graphs
    active = env.active_agents
    with np.errstate(all="ignore"):
        for k in range(steps):
            actions = np.nan_to_num(np.asarray(policy.act(obs), dtype=np.float64), nan=0.0)
            obs, reward, terminated, _, infos = env.step(actions)
            inputs[alive, k] = infos["applied_input"][alive]
            rewards[alive, k] = reward[alive]
            if report:
                commanded[alive, k] = policy.input()[alive]
            states[alive, k + 1] = env.vehicle_states()[alive]
            died = alive & terminated
            if died.any():
                end[died] = k + 1
                alive &= ~died
    # Graphs of drawn-size platoons are padded (no links) to the batch's N + 1 vehicles.
    adjacency = np.zeros((b, n + 1, n + 1))
    for k, graph in enumerate(graphs):
        m = graph.adjacency.shape[0]
        adjacency[k, :m, :m] = graph.adjacency
    return Trajectory(
        time=np.arange(steps + 1) * env.config.decision_period,
        states=states,
        sync_error=sync_errors(states, adjacency[:, None]),
        inputs=inputs,
        commanded=commanded,
        rewards=rewards,
        end_step=end,
        horizon_steps=steps,
        graphs=list(graphs),
        control_period=env.config.decision_period,
        active=None if active.all() else active,
        labels={"scenario": env.scenario.name, "seeds": seeds},
    )


def record_seeds(
    scenario: Any,
    seeds: list[int] | np.ndarray,
    policy: Any,
    policy_seed: int | list[int] | None = 0,
    steps: int | None = None,
    **env_kwargs: Any,
) -> Trajectory:
    """[`record_batch`][platoon_env.recording.record_batch] of a new batched env: one platoon per
    seed of `scenario` (`env_kwargs`: `EnvConfig` fields and scenario overrides, as the env takes
    them)."""
    env = PlatoonVectorEnv(len(seeds), scenario=scenario, autoreset_mode="NextStep", **env_kwargs)
    return record_batch(env, policy, seeds, steps=steps, policy_seed=policy_seed)


def record_episode(
    env: PlatoonParallelEnv, policy: Any, seed: int | None = 0, policy_seed: int | None = None
) -> Trajectory:
    """Run one episode of a ParallelEnv with a policy (`act` on the stacked observations).

    `env.reset(seed=seed)` then `policy.reset(env, policy_seed)` (default: `seed`). The
    trajectory has `B = 1` and ends where the env ended the episode.
    """
    config = env.config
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
        time=np.arange(steps + 1) * config.decision_period,
        states=states_arr,
        sync_error=sync_errors(states_arr, env.graph.adjacency),
        inputs=np.array(inputs, dtype=float)[None],
        commanded=np.array(commanded)[None] if report else None,
        rewards=np.array(rewards, dtype=float)[None],
        end_step=np.array([steps]),
        horizon_steps=env.max_cycles,
        graphs=[env.graph],
        control_period=config.decision_period,
        labels={"scenario": env.scenario.name, "seed": seed, "terminated": terminated},
    )
