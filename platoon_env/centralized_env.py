"""A single-agent Gymnasium view of the whole platoon (centralized control), for comparisons.

One agent chooses every follower's input at once. It sees everything the followers see together
and is rewarded with their summed reward, so it solves the same task as the parameter-shared
multi-agent setting without the information constraint of the communication graph (each
follower's observation is still local, but the policy reads all of them).

Registered with Gymnasium as `platoon_env/PlatoonCentralized-v0`:

```python
import gymnasium as gym
import platoon_env  # registers the id

env = gym.make("platoon_env/PlatoonCentralized-v0", scenario="paper", action_repeat=10)
```

"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from platoon_env.config import EnvConfig
from platoon_env.env import PlatoonParallelEnv
from platoon_env.scenarios import ScenarioConfig

ENV_ID = "platoon_env/PlatoonCentralized-v0"
"""Gymnasium id of [`PlatoonCentralizedEnv`][platoon_env.centralized_env.PlatoonCentralizedEnv]."""


class PlatoonCentralizedEnv(gym.Env):
    """## Description

    The platoon of [`PlatoonParallelEnv`][platoon_env.env.PlatoonParallelEnv] driven by one agent
    that sets every follower's input. It runs the ParallelEnv underneath, so dynamics, rewards,
    seeding, episode ends and rendering are exactly the multi-agent env's.

    ## Action Space

    `Box(-1, 1, (N_max,), float32)`: entry `i - 1` is follower `i`'s action (input
    `u_max * a`). `N_max` is the scenario's largest platoon; in an episode with fewer
    followers (`random-size`) the trailing entries are ignored.

    ## Observation Space

    `Box(low, high, (N_max * obs_dim,), float32)`: the concatenation, in follower order, of the
    followers' observations (layout [`platoon_env.observations`][platoon_env.observations]); the
    blocks of followers that do not exist in the episode are zero.

    ## Rewards

    The sum over followers of the multi-agent rewards (minus the integral of the running cost of
    all followers over the step).

    ## Episode End

    As the ParallelEnv: truncation at the horizon, termination on divergence.

    ## Info

    `tracking_error` (N, 2) (`x_i - x_0`), `applied_input` (N,) and `agent_rewards` (N,),
    float64, for the followers of the episode.

    ## Arguments

    As [`PlatoonParallelEnv`][platoon_env.env.PlatoonParallelEnv]: `scenario`, `config`,
    `render_mode`, `max_cycles` and any `EnvConfig` field or scenario override as a keyword.
    """

    metadata = {  # noqa: RUF012 (Gymnasium reads it from the class)
        "render_modes": ["human", "rgb_array"],
        "render_fps": 25,
    }

    def __init__(
        self,
        scenario: str | ScenarioConfig | dict[str, Any] = "paper",
        config: EnvConfig | dict[str, Any] | None = None,
        render_mode: str | None = None,
        max_cycles: int | None = None,
        **kwargs: Any,
    ):
        self.parallel_env = PlatoonParallelEnv(
            scenario, config, render_mode=render_mode, max_cycles=max_cycles, **kwargs
        )
        self.render_mode = render_mode
        par = self.parallel_env
        self.n_max = len(par.possible_agents)
        agent_space = par.observation_space(par.possible_agents[0])
        self.obs_dim = int(agent_space.shape[0])
        self.observation_space = spaces.Box(
            np.tile(agent_space.low, self.n_max),
            np.tile(agent_space.high, self.n_max),
            dtype=np.float32,
        )
        self.action_space = spaces.Box(-1.0, 1.0, (self.n_max,), dtype=np.float32)
        self._obs = np.zeros(self.observation_space.shape, dtype=np.float32)
        self._np_random = par.np_random

    # Delegated read-outs -----------------------------------------------------------------------
    @property
    def config(self) -> EnvConfig:
        return self.parallel_env.config

    @property
    def scenario(self) -> ScenarioConfig:
        return self.parallel_env.scenario

    @property
    def known_parameters(self):
        """What a controller may know
        ([`KnownParameters`][platoon_env.parameters.KnownParameters])."""
        return self.parallel_env.known_parameters

    @property
    def plant(self):
        """The true plant of the episode (for privileged comparison controllers only)."""
        return self.parallel_env.plant

    # Episode -----------------------------------------------------------------------------------
    def _flat(self, observations: dict[str, np.ndarray]) -> np.ndarray:
        obs = self._obs
        obs[:] = 0.0
        n = len(observations)
        if n:
            obs[: n * self.obs_dim] = np.concatenate(list(observations.values()))
        return obs.copy()

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        observations, infos = self.parallel_env.reset(seed=seed, options=options)
        self._np_random = self.parallel_env.np_random
        self._agents = list(self.parallel_env.agents)
        return self._flat(observations), self._info(infos, None)

    def _info(self, infos: dict[str, dict[str, Any]], rewards: dict | None) -> dict[str, Any]:
        agents = self._agents
        info: dict[str, Any] = {
            "tracking_error": np.array([infos[a]["tracking_error"] for a in agents]),
            "applied_input": np.array([infos[a]["applied_input"] for a in agents], dtype=float),
        }
        if rewards is not None:
            info["agent_rewards"] = np.array([rewards[a] for a in agents], dtype=float)
        return info

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        raw = np.asarray(action)
        if raw.dtype.kind not in "fiu":  # no bools, strings or objects
            raise ValueError(
                f"action must be an array of real numbers in [-1, 1], got dtype {raw.dtype}"
            )
        a = raw.astype(np.float32)
        if a.shape != self.action_space.shape:
            raise ValueError(
                f"action must have shape {self.action_space.shape} (one entry per possible "
                f"follower), got {a.shape}"
            )
        agents = self._agents
        actions = {agent: a[i : i + 1] for i, agent in enumerate(agents)}
        observations, rewards, terminations, truncations, infos = self.parallel_env.step(actions)
        reward = float(sum(rewards.values()))
        first = agents[0]
        return (
            self._flat(observations),
            reward,
            bool(terminations[first]),
            bool(truncations[first]),
            self._info(infos, rewards),
        )

    def render(self) -> np.ndarray | None:
        return self.parallel_env.render()

    def close(self) -> None:
        self.parallel_env.close()


def register_envs() -> None:
    """Register [`ENV_ID`][platoon_env.centralized_env.ENV_ID] with Gymnasium (idempotent)."""
    if ENV_ID not in gym.registry:
        gym.register(id=ENV_ID, entry_point="platoon_env.centralized_env:PlatoonCentralizedEnv")
