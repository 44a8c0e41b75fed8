"""Environment options shared by every training script (SB3, RLlib) and by evaluation.

A flat dataclass of plain types so that ``tyro`` turns it into command-line flags and RLlib can
pass it through ``env_config`` as a dict; :meth:`EnvOptions.env_kwargs` maps it onto the typed
configs of the env (:class:`platoon_env.config.EnvConfig` and scenario overrides), which do the
validation.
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

#: The fields of [`EnvOptions`][baselines.rl.env_options.EnvOptions] that are
#: [`EnvConfig`][platoon_env.config.EnvConfig] fields (validated by it).
_CONFIG_FIELDS = (
    "control_period",
    "action_repeat",
    "horizon",
    "u_max",
    "position_weight",
    "velocity_weight",
    "effort_weight",
    "error_scale",
    "divergence_bound",
    "termination_penalty",
    "reward_scale",
)


@dataclass(frozen=True)
class EnvOptions:
    """Scenario, decision period and reward of the environment a policy is trained/evaluated in.

    Attributes
    ----------
    scenario : str
        A name of :data:`platoon_env.scenarios.SCENARIOS`.
    action_repeat : int
        Control periods per decision: a learning agent's decision period is
        ``action_repeat * control_period`` (SPEC section 5: a 0.01 s decision with discount
        0.99 looks only ~1 s ahead).
    control_period : float
        The plant's control period [s] (the baseline acts every period).
    horizon : float
        Episode length [s].
    u_max : float
        Input bound (actions in [-1, 1] are scaled by it).
    position_weight, velocity_weight, effort_weight : float
        Reward weights (see :class:`platoon_env.config.EnvConfig`).
    error_scale : float or None
        Where the running cost of an error saturates (``EnvConfig.error_scale``; None: the
        plain quadratic).
    divergence_bound : float
        Episodes terminate when a state leaves it.
    termination_penalty : "horizon" or float
        Reward of a terminal step (:class:`~platoon_env.config.EnvConfig`).
    reward_scale : float
        Multiplies every reward.
    n_followers : int or None
        Platoon size of randomized scenarios (None: the scenario's default).
    observation_slots : int or None
        Neighbour slots of the observation (None: the scenario's; a benchmark suite fixes it).
    """

    scenario: str = "paper"
    action_repeat: int = 1
    control_period: float = 0.01
    horizon: float = 40.0
    u_max: float = 50.0
    position_weight: float = 1.0
    velocity_weight: float = 1.0
    effort_weight: float = 1e-3
    error_scale: float | None = 5.0
    divergence_bound: float = 50.0
    termination_penalty: float | str = "horizon"
    reward_scale: float = 1.0
    n_followers: int | None = None
    observation_slots: int | None = None

    def __post_init__(self) -> None:
        # Checked when made (a flag, a card, an env_config), not when an env is first built.
        if not isinstance(self.scenario, str) or self.scenario not in SCENARIOS:
            raise ValueError(
                f"unknown scenario {self.scenario!r}; choose one of {sorted(SCENARIOS)}"
            )
        EnvConfig(**{name: getattr(self, name) for name in _CONFIG_FIELDS})
        if self.n_followers is not None:
            integer("n_followers", self.n_followers, 1, MAX_FOLLOWERS)
        if self.observation_slots is not None:
            integer("observation_slots", self.observation_slots, 0, MAX_FOLLOWERS)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> EnvOptions:
        """From a plain dict (RLlib ``env_config``, JSON); an unknown key is a ``ValueError``."""
        return from_dict(cls, values)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def env_kwargs(self, **changes: Any) -> dict[str, Any]:
        """Keyword arguments of :class:`~platoon_env.env.PlatoonParallelEnv` (and batched env)."""
        options = dataclasses.replace(self, **changes) if changes else self
        # None means "the scenario's default" for these two, and is passed on for the others.
        return {
            k: v
            for k, v in options.to_dict().items()
            if v is not None or k not in ("n_followers", "observation_slots")
        }

    def require_plant_settings(self, u_max: float, control_period: float) -> None:
        """Raise a ``ValueError`` unless an env's ``u_max`` and control period are these (an agent
        trained with these options acts in physical units at this period)."""
        if not np.isclose(u_max, self.u_max) or not np.isclose(control_period, self.control_period):
            raise ValueError(
                f"this agent was trained with u_max={self.u_max}, control_period="
                f"{self.control_period} s; the env has u_max={u_max}, control_period="
                f"{control_period} s (run it in an env with the agent's settings)"
            )

    def parallel_env(self, **changes: Any) -> PlatoonParallelEnv:
        """A ParallelEnv with these options (``changes`` override fields, e.g. ``horizon=5``)."""
        extra = {k: changes.pop(k) for k in ("render_mode", "max_cycles") if k in changes}
        return PlatoonParallelEnv(**self.env_kwargs(**changes), **extra)

    def vector_env(self, num_envs: int, **changes: Any) -> PlatoonVectorEnv:
        """A batched env of ``num_envs`` platoons with these options (``changes`` override
        fields, or are other env keywords, as :func:`env_kwargs`)."""
        own = ("max_cycles", "dtype", "autoreset_mode")
        extra = {k: changes.pop(k) for k in own if k in changes}
        return PlatoonVectorEnv(num_envs, **env_kwargs(self, **changes), **extra)


def env_kwargs(options: EnvOptions, **changes: Any) -> dict[str, Any]:
    """Env keyword arguments of ``options`` with ``changes``: fields of :class:`EnvOptions`
    replace the option, any other keyword (an ``EnvConfig`` field such as
    ``divergence_bound``, a scenario override) is passed to the env as is."""
    fields = set(options.to_dict())
    own = {k: v for k, v in changes.items() if k in fields}
    other = {k: v for k, v in changes.items() if k not in fields}
    return {**options.env_kwargs(**own), **other}
