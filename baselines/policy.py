"""The interface every controller of the project implements (baselines and learned agents).

A policy acts on a batch of platoons at once: observations of shape (B, N, obs_dim) in, actions
of shape (B, N, 1) in [-1, 1] out (the env scales them by `u_max`). One platoon is B = 1, and
`PlatoonPolicy.__call__` gives the PettingZoo dict form for a `ParallelEnv`:

    env = platoon_v0.parallel_env(scenario="paper")
    policy = make_policy("mrac")
    obs, infos = env.reset(seed=0)
    policy.reset(env, seed=0)
    while env.agents:
        obs, rewards, terminations, truncations, infos = env.step(policy(obs))

A stateful policy (the MRAC baseline) keeps its adaptive state between calls and must be reset
with the env. What it may read at reset is
[`platoon_env.parameters.KnownParameters`][platoon_env.parameters.KnownParameters] (`b_i`, the
reference model, the control period); only the `oracle` comparison controller also reads the true
plant.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from platoon_env.parameters import KnownParameters, PlantParameters, stack_plants


class PlatoonPolicy:
    """Base class: batched `act`, dict `__call__`, and reset hooks.

    Subclasses implement [`act`][baselines.policy.PlatoonPolicy.act] and, when stateful,
    [`reset_platoons`][baselines.policy.PlatoonPolicy.reset_platoons].
    """

    privileged: bool = False
    """True for policies that read the true plant (only the oracle)."""

    platoon_independent: bool = False
    """True when each platoon's actions depend on its own observations and seed only, bitwise,
    whatever else is in the batch (the vectorized controllers): the benchmark then evaluates the
    seeded runs of one such policy on a task in one batch."""

    def reset(self, env: Any, seed: int | None = None) -> None:
        """Reset for a new episode of `env` (a ParallelEnv or a batched env).

        Reads `env.known_parameters` (and `env.plant` if `privileged`), then resets
        every platoon's internal state.
        """
        known = env.known_parameters.batched()
        plant = None
        if self.privileged:
            plant = env.plant
            if np.ndim(plant.a1) == 1:
                plant = stack_plants([plant])
        self.reset_platoons(known, plant=plant, index=None, seed=seed)

    def reset_platoons(
        self,
        known: KnownParameters,
        plant: PlantParameters | None = None,
        index: np.ndarray | None = None,
        seed: int | None = None,
    ) -> None:
        """(Re)initialise the state of platoons `index` (all when `None`).

        `known` (and `plant`) hold every platoon's parameters, always with a batch axis:
        shapes (B, N) and (B,) (`plant`: (B, N+1)). The default does nothing (stateless).
        """

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Actions (B, N, 1) in [-1, 1] for observations (B, N, obs_dim)."""
        raise NotImplementedError

    def __call__(self, observations: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """The PettingZoo form for one platoon: `{agent: obs}` -> `{agent: action}`."""
        agents = list(observations)
        obs = np.stack([observations[a] for a in agents])[None]
        actions = self.act(obs)[0]
        return dict(zip(agents, actions.astype(np.float32)))


class ZeroPolicy(PlatoonPolicy):
    """`u = 0`: the open-loop plant (every follower is open-loop unstable)."""

    platoon_independent = True

    def act(self, obs: np.ndarray) -> np.ndarray:
        return np.zeros((*obs.shape[:-1], 1), dtype=np.float32)
