"""Environment options shared by every training script (SB3, RLlib, TorchRL) and by evaluation.

[`EnvOptions`][baselines.rl.env_options.EnvOptions] is the env's own
[`EnvConfig`][platoon_env.config.EnvConfig] (inherited: one set of fields, defaults and checks)
with the scenario's name and its size and layout overrides: a flat dataclass of plain types,
so that `tyro` turns it into command-line flags and RLlib can pass it through `env_config` as
a dict. [`env_kwargs`][baselines.rl.env_options.EnvOptions.env_kwargs] gives the env's keyword
arguments.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from platoon_env.config import EnvConfig, from_dict, integer
from platoon_env.env import PlatoonParallelEnv
from platoon_env.scenarios import MAX_FOLLOWERS, SCENARIOS
from platoon_env.vector_env import PlatoonVectorEnv


@dataclass(frozen=True)
class EnvOptions(EnvConfig):
    """The environment a policy is trained or evaluated in: a scenario by name and the env's
    configuration.

    Every field of [`EnvConfig`][platoon_env.config.EnvConfig] (the decision period
    `action_repeat * control_period`, horizon, `u_max`, reward, bounds), inherited with its
    default and its checks, plus:

    Attributes
    ----------
    scenario : str
        A name of [`platoon_env.scenarios.SCENARIOS`][platoon_env.scenarios.SCENARIOS].
    n_followers : int or None
        Platoon size of randomized scenarios (None: the scenario's default).
    observation_slots : int or None
        Neighbour slots of the observation (None: the scenario's; a benchmark suite fixes it).
    """

    scenario: str = "paper"
    n_followers: int | None = None
    observation_slots: int | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        # Checked when made (a flag, a card, an env_config), not when an env is first built.
        if not isinstance(self.scenario, str) or self.scenario not in SCENARIOS:
            raise ValueError(
                f"unknown scenario {self.scenario!r}; choose one of {sorted(SCENARIOS)}"
            )
        if self.n_followers is not None:
            integer("n_followers", self.n_followers, 1, MAX_FOLLOWERS)
        if self.observation_slots is not None:
            integer("observation_slots", self.observation_slots, 0, MAX_FOLLOWERS)

    @property
    def config(self) -> EnvConfig:
        """The env's configuration part of these options."""
        return EnvConfig(**{f.name: getattr(self, f.name) for f in dataclasses.fields(EnvConfig)})

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> EnvOptions:
        """From a plain dict (RLlib `env_config`, JSON); an unknown key is a `ValueError`."""
        return from_dict(cls, values)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def env_kwargs(self, **changes: Any) -> dict[str, Any]:
        """Keyword arguments of [`PlatoonParallelEnv`][platoon_env.env.PlatoonParallelEnv] (and
        batched env)."""
        options = dataclasses.replace(self, **changes) if changes else self
        # None means "the scenario's default" for these two, and is passed on for the others.
        return {
            k: v
            for k, v in options.to_dict().items()
            if v is not None or k not in ("n_followers", "observation_slots")
        }

    def require_plant_settings(self, u_max: float, control_period: float) -> None:
        """Raise a `ValueError` unless an env's `u_max` and control period are these (an agent
        trained with these options acts in physical units at this period)."""
        if not np.isclose(u_max, self.u_max) or not np.isclose(control_period, self.control_period):
            raise ValueError(
                f"this agent was trained with u_max={self.u_max}, control_period="
                f"{self.control_period} s; the env has u_max={u_max}, control_period="
                f"{control_period} s (run it in an env with the agent's settings)"
            )

    def parallel_env(self, **changes: Any) -> PlatoonParallelEnv:
        """A ParallelEnv with these options (`changes` override fields, e.g. `horizon=5`)."""
        extra = {k: changes.pop(k) for k in ("render_mode", "max_cycles") if k in changes}
        return PlatoonParallelEnv(**self.env_kwargs(**changes), **extra)

    def vector_env(self, num_envs: int, **changes: Any) -> PlatoonVectorEnv:
        """A batched env of `num_envs` platoons with these options (`changes` override
        fields, or are other env keywords, as
        [`env_kwargs`][baselines.rl.env_options.env_kwargs])."""
        own = ("max_cycles", "dtype", "autoreset_mode")
        extra = {k: changes.pop(k) for k in own if k in changes}
        return PlatoonVectorEnv(num_envs, **env_kwargs(self, **changes), **extra)


def env_kwargs(options: EnvOptions, **changes: Any) -> dict[str, Any]:
    """Env keyword arguments of `options` with `changes`: fields of
    [`EnvOptions`][baselines.rl.env_options.EnvOptions] replace the option, any other keyword (an
    `EnvConfig` field such as `divergence_bound`, a scenario override) is passed to the env as
    is."""
    fields = set(options.to_dict())
    own = {k: v for k, v in changes.items() if k in fields}
    other = {k: v for k, v in changes.items() if k not in fields}
    return {**options.env_kwargs(**own), **other}
