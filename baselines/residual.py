"""Residual RL: a learned correction on top of a model-based controller (the MRAC baseline).

The learning agent's action ``a`` in [-1, 1] is added to the base controller's input,

.. math::

    u_i = \\operatorname{clip}\\big(u^{\\text{base}}_i + u^{\\text{res}}_{\\max}\\, a_i,
    \\; -u_{\\max}, u_{\\max}\\big),

the usual way RL is put on a model-based controller (Johannink et al. 2019, Silver et al. 2018).
The base controller acts every control period, as it was designed to (its adaptive laws are
discretised at the control period, SPEC section 4), so the environment underneath must run with
``action_repeat = 1``; the wrapper holds the agent's action over its own decision period of
``decision_period`` control periods and steps the environment period by period, summing the
rewards. A decision ends early when the episode does (divergence or the horizon).

Two front ends share :class:`ResidualController` (the arithmetic):

* :class:`ResidualParallelEnv`: a PettingZoo ``ParallelEnv`` around one platoon.
* :class:`ResidualVectorEnv`: a batched env of ``B`` platoons (the fast path of the SB3 adapter),
  around :class:`platoon_env.vector_env.PlatoonVectorEnv`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from pettingzoo import ParallelEnv

from baselines.policy import PlatoonPolicy


@dataclass(frozen=True)
class ResidualOptions:
    """Settings of the residual formulation.

    Attributes
    ----------
    base : str
        Name of the base controller in the policy registry (``baselines.controllers``).
    u_max : float
        Authority of the residual [input units]: ``a = +-1`` adds ``+-u_max`` to the base input.
        The sum is clipped to the env's ``u_max``.
    """

    base: str = "mrac"
    u_max: float = 10.0

    def __post_init__(self) -> None:
        if not (isinstance(self.u_max, (int, float)) and math.isfinite(self.u_max)):
            raise ValueError(f"residual u_max must be a finite number, got {self.u_max!r}")
        if self.u_max <= 0:
            raise ValueError(f"residual u_max must be > 0, got {self.u_max!r}")


def resolve_policy(policy: str | PlatoonPolicy) -> PlatoonPolicy:
    """A :class:`PlatoonPolicy` from a registry name or an instance (returned as is)."""
    if isinstance(policy, PlatoonPolicy):
        return policy
    if not isinstance(policy, str):
        raise ValueError(f"base policy must be a registry name or a PlatoonPolicy, got {policy!r}")
    from baselines.controllers import make_policy

    return make_policy(policy)


class ResidualController:
    """``clip(a_base + scale * a_rl, -1, 1)`` in the env's action units (``u / u_max``).

    Parameters
    ----------
    base : PlatoonPolicy
        The model-based controller (acts every control period).
    residual_u_max : float
        Residual authority [input units].
    env_u_max : float
        The env's input bound; ``scale = residual_u_max / env_u_max``.
    """

    def __init__(self, base: PlatoonPolicy, residual_u_max: float, env_u_max: float):
        if residual_u_max <= 0 or env_u_max <= 0:
            raise ValueError("residual_u_max and env_u_max must be > 0")
        self.base = base
        self.scale = float(residual_u_max) / float(env_u_max)
        #: The base controller's last actions (B, N, 1), for infos and diagnostics.
        self.last_base: np.ndarray | None = None

    def combine(self, obs: np.ndarray, residual: np.ndarray) -> np.ndarray:
        """Env actions (B, N, 1) for observations (B, N, D) and residual actions (B, N, 1)."""
        base = np.asarray(self.base.act(obs), dtype=np.float64)
        self.last_base = base
        a = base + self.scale * residual
        np.clip(a, -1.0, 1.0, out=a)
        return a


def _check_inner(config: Any, decision_period: int) -> None:
    if config.action_repeat != 1:
        raise ValueError(
            f"the residual wrapper needs an env with action_repeat=1 (the base controller acts "
            f"every control period), got action_repeat={config.action_repeat}; put the decision "
            "period in the wrapper's decision_period instead"
        )
    if isinstance(decision_period, bool) or not isinstance(decision_period, int):
        raise ValueError(f"decision_period must be an integer >= 1, got {decision_period!r}")
    if decision_period < 1:
        raise ValueError(f"decision_period must be an integer >= 1, got {decision_period!r}")


def _residual_actions(actions: np.ndarray) -> np.ndarray:
    """Validate residual actions (finite) and clip them to [-1, 1]."""
    if not np.isfinite(actions).all():
        raise ValueError(
            f"residual actions must be finite numbers in [-1, 1], got {actions.ravel().tolist()}"
        )
    return np.clip(actions, -1.0, 1.0)


class ResidualParallelEnv(ParallelEnv):
    """A PettingZoo ``ParallelEnv`` whose actions are residuals on a base controller.

    Parameters
    ----------
    env : PlatoonParallelEnv
        The platoon, with ``action_repeat = 1``.
    base : str or PlatoonPolicy
        Base controller (default the MRAC baseline).
    decision_period : int
        Control periods per decision of the learning agent.
    residual_u_max : float
        Residual authority [input units] (:class:`ResidualOptions`).

    Spaces and agents are the env's. ``max_cycles = ceil(env.max_cycles / decision_period)``.
    Rewards are summed over the periods of a decision; ``infos`` are those of the last period,
    plus ``base_action`` (the base controller's action of that period, in [-1, 1]).
    """

    metadata = {  # noqa: RUF012 (PettingZoo reads it from the class)
        "name": "platoon_residual_v0",
        "render_modes": ["human", "rgb_array"],
        "is_parallelizable": True,
    }

    def __init__(
        self,
        env: Any,
        base: str | PlatoonPolicy = "mrac",
        decision_period: int = 10,
        residual_u_max: float = 10.0,
    ):
        _check_inner(env.config, decision_period)
        self.env = env
        self.base = resolve_policy(base)
        self.decision_period = decision_period
        self.controller = ResidualController(self.base, residual_u_max, env.config.u_max)
        self.possible_agents = list(env.possible_agents)
        self.observation_spaces = {a: env.observation_space(a) for a in self.possible_agents}
        self.action_spaces = {a: env.action_space(a) for a in self.possible_agents}
        self.render_mode = env.render_mode
        self.max_cycles = math.ceil(env.max_cycles / decision_period)
        self._obs: np.ndarray | None = None

    def observation_space(self, agent: str):
        return self.observation_spaces[agent]

    def action_space(self, agent: str):
        return self.action_spaces[agent]

    @property
    def agents(self) -> list[str]:
        return self.env.agents

    @property
    def unwrapped(self) -> Any:
        return self.env

    def __getattr__(self, name: str) -> Any:
        # Read-outs of the platoon (plant, known_parameters, config, state, ...).
        if name.startswith("_") or name == "env":
            raise AttributeError(name)
        return getattr(self.env, name)

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None):
        observations, infos = self.env.reset(seed=seed, options=options)
        self.base.reset(self.env, seed=seed)
        self._obs = np.stack(list(observations.values()))[None]
        return observations, infos

    def step(self, actions: dict[str, Any]):
        env = self.env
        agents = list(env.agents)
        if self._obs is None or not agents:
            return env.step(actions)  # the env raises ResetNeeded
        try:
            residual = np.array([actions[a] for a in agents], dtype=np.float64)
        except (KeyError, TypeError, ValueError):
            return env.step(actions)  # the env's validation names the problem
        if len(actions) != len(agents) or residual.size != len(agents):
            return env.step(actions)
        residual = _residual_actions(residual.reshape(1, len(agents), 1))
        rewards = np.zeros(len(agents))
        for _ in range(self.decision_period):
            a = self.controller.combine(self._obs, residual)
            observations, reward, terminations, truncations, infos = env.step(
                dict(zip(agents, a[0]))
            )
            rewards += np.fromiter(reward.values(), float, len(agents))
            self._obs = np.stack(list(observations.values()))[None]
            if not env.agents:
                break
        rewards_dict = dict(zip(agents, rewards.tolist()))
        base = self.controller.last_base[0, :, 0].tolist()
        for agent, value in zip(agents, base):
            infos[agent]["base_action"] = value
        if not env.agents:
            self._obs = None
        return observations, rewards_dict, terminations, truncations, infos

    def render(self):
        return self.env.render()

    def close(self) -> None:
        self.env.close()

    def state(self) -> np.ndarray:
        return self.env.state()
