"""Residual RL: a learned correction on top of a model-based controller (the MRAC baseline).

The learning agent's action `a` in [-1, 1] is added to the base controller's input,
`u_i = clip(u_base_i + u_res_max a_i, -u_max, u_max)`, the usual way RL is put on a
model-based controller (Johannink et al. 2019, Silver et al. 2018). The base controller acts
every control period, as it was designed to (its adaptive laws are discretised at the control
period), so the environment underneath runs with `action_repeat = 1`; the wrapper holds the
agent's action over its own decision period of `decision_period` control periods
([`DecisionLoop`][platoon_env.decision.DecisionLoop]) and steps the environment period by
period, summing the rewards. A decision ends early for a platoon whose episode ends inside it
(divergence, or the horizon when it is not a multiple of the decision period): that platoon
waits, held, until the decision boundary, where it is reset.

One implementation, [`ResidualVectorEnv`][baselines.rl.residual.ResidualVectorEnv] (`B`
platoons, the fast path of the SB3 adapter), and [`ResidualParallelEnv`][
baselines.rl.residual.ResidualParallelEnv], a PettingZoo dict face over it with `B = 1`:
platoon `b` of a batch is, decision by decision, the single-platoon env seeded with `seed + b`
(tested), across early ends and resets.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from gymnasium.error import ResetNeeded
from gymnasium.vector import AutoresetMode
from pettingzoo import ParallelEnv

from baselines.policy import PlatoonPolicy
from baselines.registry import resolve_policy
from platoon_env.decision import DecisionLoop


@dataclass(frozen=True)
class ResidualOptions:
    """Settings of the residual formulation.

    Attributes
    ----------
    base : str
        Name of the base controller in the policy registry
        ([`baselines.make_policy`][baselines.registry.make_policy]).
    u_max : float
        Authority of the residual [input units]: `a = +-1` adds `+-u_max` to the base input.
        The sum is clipped to the env's `u_max`.
    """

    base: str = "mrac"
    u_max: float = 10.0

    def __post_init__(self) -> None:
        if not (isinstance(self.u_max, (int, float)) and math.isfinite(self.u_max)):
            raise ValueError(f"residual u_max must be a finite number, got {self.u_max!r}")
        if self.u_max <= 0:
            raise ValueError(f"residual u_max must be > 0, got {self.u_max!r}")


def base_seed(seed: int | None, episode: int) -> int | None:
    """Seed of the base controller (e.g. the MRAC's initial NN weights) for an episode.

    The platoon's own seed for its first episode after seeding (as `policy.reset(env, seed)`
    everywhere else), a distinct one derived from it for later episodes (auto-resets), `None`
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


class ResidualVectorEnv:
    """The residual formulation around a batched env of `B` platoons (same API as the env).

    Parameters
    ----------
    env : PlatoonVectorEnv
        `B` platoons with `action_repeat = 1` and `autoreset_mode = DISABLED` (this wrapper
        resets platoons at decision boundaries itself).
    base : str or PlatoonPolicy
        Base controller, run on all `B` platoons at once (one batched instance).
    decision_period : int
        Control periods per decision of the learning agent.
    residual_u_max : float
        Residual authority [input units].
    autoreset_mode : AutoresetMode or str
        At the boundary of a decision in which platoons ended: `SAME_STEP` (default) resets
        them there (their final observation in `infos["final_obs"]`), `DISABLED` leaves them
        ended until `reset(options={"reset_mask": mask})` (the single-platoon face).

    Notes
    -----
    `step(actions (B, N, 1))` runs `decision_period` control periods: every period the base
    controller acts on the current observation and the held residual is added. Rewards are
    summed per platoon over the periods of the decision it was in; a platoon whose episode
    ends inside the decision is held for the rest of it (`PlatoonVectorEnv.step(..., hold=)`)
    and reset at its boundary, so its next episode starts at the next decision, as alone.
    """

    def __init__(
        self,
        env: Any,
        base: str | PlatoonPolicy = "mrac",
        decision_period: int = 10,
        residual_u_max: float = 10.0,
        autoreset_mode: AutoresetMode | str = AutoresetMode.SAME_STEP,
    ):
        _check_inner(env.config, decision_period)
        if env.autoreset_mode is not AutoresetMode.DISABLED:
            raise ValueError(
                "ResidualVectorEnv needs a batched env with autoreset_mode=DISABLED (it resets "
                "platoons at decision boundaries itself)"
            )
        self.autoreset_mode = AutoresetMode(autoreset_mode)
        if self.autoreset_mode is AutoresetMode.NEXT_STEP:
            raise ValueError("ResidualVectorEnv's autoreset_mode is SAME_STEP or DISABLED")
        self.env = env
        self.base = resolve_policy(base)
        self.decision_period = decision_period
        self.loop = DecisionLoop(decision_period, self.base, residual_u_max / env.config.u_max)
        self.num_envs = env.num_envs
        self.n_agents = env.n_agents
        self.possible_agents = list(env.possible_agents)
        self.single_agent_observation_space = env.single_agent_observation_space
        self.single_agent_action_space = env.single_agent_action_space
        self.single_observation_space = env.single_observation_space
        self.single_action_space = env.single_action_space
        self.observation_space = env.observation_space
        self.action_space = env.action_space
        self.metadata = {**env.metadata, "autoreset_mode": self.autoreset_mode}
        self.render_mode = None
        self.max_cycles = math.ceil(env.max_cycles / decision_period)
        self._obs: np.ndarray | None = None
        self._ended = np.zeros(self.num_envs, dtype=bool)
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
        every = bool(mask.all())
        if all(s is None for s in seeds):
            self.env.reset_policy(self.base, None if every else mask)
        else:
            self.env.reset_policy(self.base, None if every else mask, seed=seeds)
        self.loop.reset((self.num_envs, self.n_agents), None if every else index)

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
        self._ended[mask] = False
        self._reset_base(mask)
        if self._obs is None:
            self._obs = obs
        else:
            self._obs[mask] = obs[mask]
        return obs, infos

    def adopt_reset(self, obs: np.ndarray, seed: int | None) -> None:
        """Start every platoon's decisions after the inner env was reset outside the wrapper
        (by a face that owns it): `obs` its observations, `seed` the seed of that reset."""
        every = np.ones(self.num_envs, dtype=bool)
        if seed is not None:
            self._seeds = [seed + k for k in range(self.num_envs)]
            self._episodes[:] = 0
        elif self._obs is not None:
            self._episodes += 1
        self._ended[:] = False
        self._reset_base(every)
        self._obs = np.array(obs)

    def step(self, actions: np.ndarray):
        if self._obs is None:
            return self.env.step(actions)  # the env raises ResetNeeded
        if self._ended.any():
            raise ResetNeeded(
                f"platoon(s) {np.flatnonzero(self._ended).tolist()} ended; reset them first: "
                "env.reset(options={'reset_mask': mask})"
            )
        b, n = self.num_envs, self.n_agents
        residual = np.asarray(actions, dtype=np.float64)
        if residual.shape not in ((b, n, 1), (b, n)):
            raise ValueError(
                f"actions must have shape ({b}, {n}, 1) (or ({b}, {n})), got {residual.shape}"
            )
        residual = _residual_actions(residual.reshape(b, n, 1))
        total = np.zeros((b, n))
        ended = np.zeros(b, dtype=bool)
        terminated = np.zeros(b, dtype=bool)
        truncated = np.zeros(b, dtype=bool)
        final_obs = final_tracking = None
        last_applied = np.zeros((b, n))
        last_base = np.zeros((b, n))
        obs = self._obs
        for _ in range(self.decision_period):
            a = self.loop.combine(obs, residual)
            obs, reward, term, trunc, infos = self.env.step(a, hold=ended if ended.any() else None)
            live = ~ended
            total[live] += reward[live]
            last_applied[live] = infos["applied_input"][live]
            last_base[live] = self.loop.last_base[live, :, 0]
            now = term | trunc
            if now.any():
                terminated |= term
                truncated |= trunc
                if final_obs is None:
                    final_obs = np.zeros_like(obs)
                    final_tracking = np.zeros((b, n, 2))
                final_obs[now] = obs[now]
                final_tracking[now] = infos["tracking_error"][now]
                ended |= now
                if ended.all():
                    break
        tracking = infos["tracking_error"]
        out_infos: dict[str, Any] = {"applied_input": last_applied, "base_action": last_base}
        if final_obs is not None:
            out_infos["final_obs"] = final_obs
            out_infos["_final_obs"] = ended
            out_infos["final_info"] = {"tracking_error": final_tracking, "_tracking_error": ended}
            if self.autoreset_mode is AutoresetMode.SAME_STEP:
                fresh, reset_infos = self.env.reset(options={"reset_mask": ended})
                obs = fresh
                tracking = reset_infos["tracking_error"]
                self._episodes[ended] += 1
                self._reset_base(ended)
            else:
                self._ended |= ended
                obs = np.where(ended[:, None, None], final_obs, obs)
        out_infos["tracking_error"] = tracking
        out_infos["reset_mask"] = (
            ended if self.autoreset_mode is AutoresetMode.SAME_STEP else np.zeros(b, dtype=bool)
        )
        self._obs = obs
        return obs, total, terminated, truncated, out_infos

    def state_dict(self) -> dict[str, Any]:
        """Every episode's state, the base controller's included, to continue it later (a copy):
        `{"arrays": {name: ndarray}, "meta": {...}}` with the batched env's state (`env.`),
        the base controller's (`base.`, [`MRACPolicy.state_dict`][
        baselines.mrac.MRACPolicy.state_dict]) and the decisions' bookkeeping. An env that
        was never reset is reset first (its base controller exists from then on). A `ValueError`
        for a base controller that cannot save its state."""
        save = getattr(self.base, "state_dict", None)
        if save is None:
            raise ValueError(f"the base controller {type(self.base).__name__} has no state_dict")
        if self._obs is None:
            self.reset()
        env, base = self.env.state_dict(), save()
        arrays = {f"env.{k}": v for k, v in env["arrays"].items()}
        arrays.update({f"base.{k}": v for k, v in base["arrays"].items()})
        arrays.update(obs=self._obs.copy(), ended=self._ended.copy())
        arrays["episodes"] = self._episodes.copy()
        meta = {"env": env["meta"], "base": base["meta"], "seeds": list(self._seeds)}
        return {"arrays": arrays, "meta": meta}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Continue the episodes of a [`state_dict`][
        baselines.rl.residual.ResidualVectorEnv.state_dict] (of a residual env made with the
        same arguments; one never reset is reset first): a `ValueError` names what differs,
        and the env keeps its state then."""
        if not isinstance(state, dict) or set(state) != {"arrays", "meta"}:
            raise ValueError("state must be a dict {'arrays': ..., 'meta': ...} of state_dict()")
        arrays, meta = state["arrays"], state["meta"]
        if not isinstance(meta, dict) or set(meta) != {"env", "base", "seeds"}:
            raise ValueError("state['meta'] must have the keys ['base', 'env', 'seeds']")
        if self._obs is None:
            self.reset()
        b = self.num_envs
        seeds = meta["seeds"]
        if not (
            isinstance(seeds, list)
            and len(seeds) == b
            and all(s is None or (type(s) is int and s >= 0) for s in seeds)
        ):
            raise ValueError(f"state['meta']['seeds'] must be {b} seeds (int >= 0 or None)")
        own = {
            "obs": (self._obs.shape, self._obs.dtype),
            "ended": ((b,), np.dtype(bool)),
            "episodes": ((b,), np.dtype(np.int64)),
        }
        for name, (shape, dtype) in own.items():
            value = arrays.get(name) if isinstance(arrays, dict) else None
            if not isinstance(value, np.ndarray) or value.shape != shape or value.dtype != dtype:
                raise ValueError(f"state array {name!r} must be {dtype} of shape {shape}")
        parts = {"env": {}, "base": {}}
        for key, value in arrays.items():
            prefix, _, name = key.partition(".")
            if key not in own:
                if prefix not in parts or not name:
                    raise ValueError(f"unknown state array {key!r}")
                parts[prefix][name] = value
        snapshot = self.env.state_dict()  # to restore if the base controller refuses its state
        self.env.load_state_dict({"arrays": parts["env"], "meta": meta["env"]})
        try:
            self.base.load_state_dict({"arrays": parts["base"], "meta": meta["base"]})
        except ValueError:
            self.env.load_state_dict(snapshot)
            raise
        self._obs = arrays["obs"].copy()
        self._ended = arrays["ended"].copy()
        self._episodes = arrays["episodes"].copy()
        self._seeds = list(seeds)

    def reset_policy(self, policy: Any, mask: Any = None, seed: Any = None) -> None:
        self.env.reset_policy(policy, mask, seed)

    def close(self, **kwargs: Any) -> None:
        self.env.close(**kwargs)


class ResidualParallelEnv(ParallelEnv):
    """A PettingZoo `ParallelEnv` whose actions are residuals on a base controller: the dict
    face of a [`ResidualVectorEnv`][baselines.rl.residual.ResidualVectorEnv] of one platoon.

    Parameters
    ----------
    env : PlatoonParallelEnv
        The platoon, with `action_repeat = 1` (the wrapper steps its batched core, so step
        the platoon through the wrapper only).
    base : str or PlatoonPolicy
        Base controller (default the MRAC baseline).
    decision_period : int
        Control periods per decision of the learning agent.
    residual_u_max : float
        Residual authority [input units] ([`ResidualOptions`][
        baselines.rl.residual.ResidualOptions]).

    Notes
    -----
    Spaces and agents are the env's. `max_cycles = ceil(env.max_cycles / decision_period)`.
    Rewards are summed over the periods of a decision; `infos` are those of the last period,
    plus `base_action` (the base controller's action of that period, in [-1, 1]).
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
        self.env = env
        self.batched = ResidualVectorEnv(
            env.batched, base, decision_period, residual_u_max, AutoresetMode.DISABLED
        )
        self.base = self.batched.base
        self.decision_period = decision_period
        self.possible_agents = list(env.possible_agents)
        self.observation_spaces = {a: env.observation_space(a) for a in self.possible_agents}
        self.action_spaces = {a: env.action_space(a) for a in self.possible_agents}
        self.render_mode = env.render_mode
        self.max_cycles = self.batched.max_cycles
        self.agents: list[str] = []

    def observation_space(self, agent: str):
        return self.observation_spaces[agent]

    def action_space(self, agent: str):
        return self.action_spaces[agent]

    @property
    def unwrapped(self) -> Any:
        return self.env

    def __getattr__(self, name: str) -> Any:
        # Read-outs of the platoon (plant, known_parameters, config, state, ...).
        if name.startswith("_") or name in ("env", "batched"):
            raise AttributeError(name)
        return getattr(self.env, name)

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None):
        observations, infos = self.env.reset(seed=seed, options=options)
        obs = np.zeros((1, self.batched.n_agents, self.env.layout.size), dtype=np.float32)
        obs[0, : len(observations)] = np.stack(list(observations.values()))
        self.batched.adopt_reset(obs, seed)
        self.agents = list(self.env.agents)
        return observations, infos

    def step(self, actions: dict[str, Any]):
        agents = self.agents
        if not agents:
            raise ResetNeeded("step() called before reset() or after the episode ended")
        missing = [a for a in agents if a not in actions]
        if not isinstance(actions, dict) or missing or len(actions) != len(agents):
            return self.env.step(actions)  # the env's validation names the problem
        residual = np.zeros((1, self.batched.n_agents, 1))
        try:
            residual[0, : len(agents)] = np.array([actions[a] for a in agents], np.float64).reshape(
                -1, 1
            )
        except (TypeError, ValueError):
            return self.env.step(actions)
        obs, reward, terminated, truncated, infos = self.batched.step(residual)
        end = bool(terminated[0]) or bool(truncated[0])
        observations = dict(zip(agents, obs[0]))
        rewards = dict(zip(agents, reward[0].tolist()))
        info = {
            agent: {
                "tracking_error": err,
                "applied_input": u,
                "base_action": base,
            }
            for agent, err, u, base in zip(
                agents,
                infos["final_info"]["tracking_error"][0] if end else infos["tracking_error"][0],
                infos["applied_input"][0].tolist(),
                infos["base_action"][0].tolist(),
            )
        }
        terminations = dict.fromkeys(agents, bool(terminated[0]))
        truncations = dict.fromkeys(agents, bool(truncated[0]))
        if end:
            self.agents = []
        if self.render_mode is not None:
            self.env.record_frame()
        return observations, rewards, terminations, truncations, info

    def render(self):
        return self.env.render()

    def close(self) -> None:
        self.env.close()

    def state(self) -> np.ndarray:
        return self.env.state()
