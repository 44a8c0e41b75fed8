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
from baselines.registry import resolve_policy


@dataclass(frozen=True)
class ResidualOptions:
    """Settings of the residual formulation.

    Attributes
    ----------
    base : str
        Name of the base controller in the policy registry (:func:`baselines.make_policy`).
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


def base_seed(seed: int | None, episode: int) -> int | None:
    """Seed of the base controller (e.g. the MRAC's initial NN weights) for an episode.

    The platoon's own seed for its first episode after seeding (as ``policy.reset(env, seed)``
    everywhere else), a distinct one derived from it for later episodes (auto-resets), ``None``
    when the env was never seeded. Both front ends use it, so they agree episode by episode.
    """
    if seed is None:
        return None
    return int(seed) + _EPISODE_STRIDE * int(episode)


_EPISODE_STRIDE = 1_000_003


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

    Notes
    -----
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
        self._seed: int | None = None
        self._episode = 0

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
        if seed is not None:
            self._seed, self._episode = seed, 0
        else:
            self._episode += 1
        self.base.reset(self.env, seed=base_seed(self._seed, self._episode))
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


class ResidualVectorEnv:
    """The residual formulation around a batched env of ``B`` platoons (same API as the env).

    Parameters
    ----------
    env : PlatoonVectorEnv
        ``B`` platoons with ``action_repeat = 1`` and ``autoreset_mode = SAME_STEP``.
    base : str or PlatoonPolicy
        Base controller, run on all ``B`` platoons at once (one batched instance).
    decision_period : int
        Control periods per decision of the learning agent.
    residual_u_max : float
        Residual authority [input units].

    Notes
    -----
    ``step(actions (B, N, 1))`` runs ``decision_period`` control periods: every period the base
    controller acts on the current observation and the held residual is added. Rewards are summed
    per platoon over the periods of the decision it was in. A platoon whose episode ends inside
    a decision (divergence, or the horizon when it is not a multiple of the decision period)
    ends its decision there, as in :class:`ResidualParallelEnv`: its final observation is
    returned in ``infos["final_obs"]``; the batched env resets it at once and, for the rest of
    the decision, its new episode runs under the base controller alone (residual 0), so that its
    first observation comes with the other platoons' at the decision boundary. That is the only
    difference from ``B`` :class:`ResidualParallelEnv` (whose next episode starts exactly at the
    next decision): it happens only after such an early end, and then shifts that platoon's
    later decisions by less than one decision period.
    """

    def __init__(
        self,
        env: Any,
        base: str | PlatoonPolicy = "mrac",
        decision_period: int = 10,
        residual_u_max: float = 10.0,
    ):
        from gymnasium.vector import AutoresetMode

        _check_inner(env.config, decision_period)
        if env.metadata.get("autoreset_mode") is not AutoresetMode.SAME_STEP:
            raise ValueError("ResidualVectorEnv needs a batched env with autoreset_mode=SAME_STEP")
        self.env = env
        self.base = resolve_policy(base)
        self.decision_period = decision_period
        self.controller = ResidualController(self.base, residual_u_max, env.config.u_max)
        self.num_envs = env.num_envs
        self.n_agents = env.n_agents
        self.possible_agents = list(env.possible_agents)
        self.single_agent_observation_space = env.single_agent_observation_space
        self.single_agent_action_space = env.single_agent_action_space
        self.single_observation_space = env.single_observation_space
        self.single_action_space = env.single_action_space
        self.observation_space = env.observation_space
        self.action_space = env.action_space
        self.metadata = dict(env.metadata)
        self.render_mode = None
        self.max_cycles = math.ceil(env.max_cycles / decision_period)
        self._obs: np.ndarray | None = None
        self._seeds: list[int | None] = [None] * self.num_envs
        self._episodes = np.zeros(self.num_envs, dtype=np.int64)

    def __getattr__(self, name: str) -> Any:
        # Read-outs of the batched env (config, known_parameters, plant, graphs, ...).
        if name.startswith("_") or name == "env":
            raise AttributeError(name)
        return getattr(self.env, name)

    @property
    def unwrapped(self) -> Any:
        return self.env

    def _reset_base(self, mask: np.ndarray) -> None:
        index = np.flatnonzero(mask)
        seeds = [base_seed(self._seeds[k], int(self._episodes[k])) for k in index.tolist()]
        if all(s is None for s in seeds):
            self.env.reset_policy(self.base, None if mask.all() else mask)
        else:
            if mask.all():
                self.env.reset_policy(self.base, None, seed=seeds)
            else:
                self.env.reset_policy(self.base, mask, seed=seeds)

    def reset(self, *, seed: Any = None, options: dict[str, Any] | None = None):
        obs, infos = self.env.reset(seed=seed, options=options)
        mask = infos["reset_mask"]
        if seed is not None:
            seeds = [seed + k for k in range(self.num_envs)] if np.ndim(seed) == 0 else seed
            for k in np.flatnonzero(mask).tolist():
                if seeds[k] is not None:
                    self._seeds[k] = seeds[k]
                    self._episodes[k] = -1
        self._episodes[mask] += 1
        self._reset_base(mask)
        self._obs = obs
        return obs, infos

    def step(self, actions: np.ndarray):
        if self._obs is None:
            return self.env.step(actions)  # the env raises ResetNeeded
        b, n = self.num_envs, self.n_agents
        residual = np.asarray(actions, dtype=np.float64)
        if residual.shape not in ((b, n, 1), (b, n)):
            raise ValueError(
                f"actions must have shape ({b}, {n}, 1) (or ({b}, {n})), got {residual.shape}"
            )
        residual = _residual_actions(residual.reshape(b, n, 1)).copy()
        total = np.zeros((b, n))
        active = np.ones(b, dtype=bool)
        terminated = np.zeros(b, dtype=bool)
        truncated = np.zeros(b, dtype=bool)
        final_obs = None
        final_tracking = None
        last_applied = np.zeros((b, n))
        last_base = np.zeros((b, n))
        obs = self._obs
        for _ in range(self.decision_period):
            a = self.controller.combine(obs, residual)
            obs, reward, term, trunc, infos = self.env.step(a)
            total[active] += reward[active]
            last_applied[active] = infos["applied_input"][active]
            last_base[active] = self.controller.last_base[active, :, 0]
            ended = (term | trunc) & active
            if ended.any():
                terminated |= term & active
                truncated |= trunc & active
                if final_obs is None:
                    final_obs = np.zeros_like(obs)
                    final_tracking = np.zeros((b, n, 2))
                final_obs[ended] = infos["final_obs"][ended]
                final_tracking[ended] = infos["final_info"]["tracking_error"][ended]
                active &= ~ended
                residual[ended] = 0.0
            reset = infos["reset_mask"]
            if reset.any():
                self._episodes[reset] += 1
                self._reset_base(reset)
            if not active.any():
                break
        self._obs = obs
        out_infos: dict[str, Any] = {
            "applied_input": last_applied,
            "base_action": last_base,
            "tracking_error": infos["tracking_error"],
            "reset_mask": terminated | truncated,
        }
        if final_obs is not None:
            ended = terminated | truncated
            out_infos["final_obs"] = final_obs
            out_infos["_final_obs"] = ended
            out_infos["final_info"] = {"tracking_error": final_tracking, "_tracking_error": ended}
        return obs, total, terminated, truncated, out_infos

    def reset_policy(self, policy: Any, mask: Any = None, seed: Any = None) -> None:
        self.env.reset_policy(policy, mask, seed)

    def close(self, **kwargs: Any) -> None:
        self.env.close(**kwargs)
