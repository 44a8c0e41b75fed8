"""Parameter-shared multi-agent training with stable-baselines3: every follower is a VecEnv slot.

[`PlatoonVecEnv`][baselines.rl.sb3_adapter.PlatoonVecEnv] presents `B` platoons of `N` followers as
an SB3 `VecEnv` of `B * N` slots, so a single-agent algorithm
(PPO, SAC, TD3) trains one policy shared by all followers (parameter sharing). Slot `k` is
follower `k % N + 1` of platoon `k // N`: the ordering is fixed for the whole run
(`PlatoonVecEnv.slot_agents`).

Conventions (as SB3's own `DummyVecEnv`):

* **auto-reset**: a platoon whose episode ends (divergence: `terminated`; horizon:
  `truncated`) is reset at once; its slots return the first observation of the new episode,
  `done = True`, and `infos[k]["terminal_observation"]` (the last observation of the old one)
  and `infos[k]["TimeLimit.truncated"]` (truncated and not terminated, for bootstrapping).
  A platoon ends all its followers' episodes at once.
* **seeding**: `seed(s)` stores `s + b` for platoon `b` (one seed per platoon, as the
  Gymnasium vector convention `seed + i` for sub-env `i`); the next `reset` uses them,
  later resets continue each platoon's generator. Same seed, same actions: identical rollouts.
* **infos**: every slot's info carries its follower's `tracking_error` (`x_i - x_0`) and
  `applied_input` (and `base_action` in residual mode); `reset_infos` after a reset.

The platoons are one batched env
([`platoon_env.vector_env.PlatoonVectorEnv`][platoon_env.vector_env.PlatoonVectorEnv], or a
[`ResidualVectorEnv`][baselines.rl.residual.ResidualVectorEnv] around one), stepped as arrays; its
auto-reset is the one this adapter passes on, and its rewards (the env's MDP: termination penalty,
reward scale) go to the learner as they are.

The platoon size must be fixed (`random-size` changes N per episode: its padded followers
would be slots with no agent): that is a `ValueError`.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode
from stable_baselines3.common.vec_env import VecEnv
from stable_baselines3.common.vec_env.base_vec_env import VecEnvIndices, VecEnvStepReturn

from baselines.rl.env_options import EnvOptions, env_kwargs
from baselines.rl.residual import ResidualOptions, ResidualVectorEnv
from platoon_env.suite import MAX_TRAINING_RUN, training_seeds
from platoon_env.vector_env import PlatoonVectorEnv

# A back end steps B platoons with actions (B, N, 1) and returns, per platoon and follower:
#   obs (B, N, D) float32 (first observation of the new episode where a platoon ended),
#   rewards (B, N), terminated (B,), truncated (B,),
#   infos: dict of arrays (B, N, ...) of the step (the ended episode's last step where ended),
#   final_obs: (B, N, D) last observations of ended episodes (rows valid where ended) or None,
#   reset_infos: dict of arrays (B, N, ...) of the new episodes (rows valid where ended) or None.


class _BatchedBackend:
    """One batched env of `B` platoons: the
    [`PlatoonVectorEnv`][platoon_env.vector_env.PlatoonVectorEnv] API."""

    kind = "batched"

    def __init__(self, env: Any):
        if env.metadata.get("autoreset_mode") is not AutoresetMode.SAME_STEP:
            raise ValueError(
                "the SB3 adapter needs a batched env with autoreset_mode=SAME_STEP (SB3 resets "
                f"in the same step), got {env.metadata.get('autoreset_mode')}"
            )
        if getattr(env, "variable_size", False):
            raise ValueError(
                f"scenario {env.scenario.name!r} draws the platoon size per episode; the SB3 "
                "adapter needs a fixed size (give n_followers=...)"
            )
        self.env = env
        self.agents = list(env.possible_agents)
        self.num_platoons = int(env.num_envs)
        self.n_followers = int(env.n_agents)
        self.observation_space = env.single_agent_observation_space
        self.action_space = env.single_agent_action_space
        self._zeros = np.zeros((self.num_platoons, self.n_followers))

    def reset(self, seeds: Sequence[int | None], options: Sequence[dict]) -> tuple:
        if any(options):
            raise ValueError(
                f"the batched back end takes no per-platoon reset options, got {list(options)}"
            )
        seed = None if all(s is None for s in seeds) else list(seeds)
        obs, info = self.env.reset(seed=seed)
        infos = {"tracking_error": info["tracking_error"], "applied_input": self._zeros}
        return obs, infos

    def step(self, actions: np.ndarray) -> tuple:
        obs, rewards, terminated, truncated, info = self.env.step(actions)
        infos = {k: v for k, v in info.items() if k in _STEP_INFO_KEYS}
        final_obs = reset_infos = None
        if "_final_obs" in info:
            final_obs = info["final_obs"]
            ended = info["_final_obs"]
            reset_infos = {"tracking_error": info["tracking_error"], "applied_input": self._zeros}
            tracking = info["tracking_error"].copy()
            tracking[ended] = info["final_info"]["tracking_error"][ended]
            infos["tracking_error"] = tracking
        return obs, rewards, terminated, truncated, infos, final_obs, reset_infos

    def platoon_envs(self) -> list[Any]:
        return [self.env] * self.num_platoons

    def rng_states(self) -> list:
        return list(self.env.rng_states())

    def set_rng_states(self, states: list) -> None:
        self.env.set_rng_states(states)

    def state_dicts(self) -> list[dict[str, Any]] | None:
        return [self.env.state_dict()]  # a residual env's holds its base controller's

    def load_state_dicts(self, states: list[dict[str, Any]]) -> None:
        (state,) = states
        self.env.load_state_dict(state)

    def close(self) -> None:
        self.env.close()


_STEP_INFO_KEYS = ("tracking_error", "applied_input", "base_action")


class _MixtureBackend:
    """Several batched envs (e.g. one per scenario of a training distribution) as one: their
    platoons one after the other, the same observation layout and platoon size."""

    kind = "mixture"

    def __init__(self, envs: Sequence[Any]):
        self.parts = [_BatchedBackend(env) for env in envs]
        first = self.parts[0]
        for part in self.parts[1:]:
            if part.n_followers != first.n_followers:
                raise ValueError("every env of a mixture needs the same platoon size")
            if part.observation_space.shape != first.observation_space.shape:
                raise ValueError(
                    "every env of a mixture needs the same observation layout (give them the "
                    "same observation_slots)"
                )
        self.agents = first.agents
        self.n_followers = first.n_followers
        # The smallest Box that holds every part's (parts with noise observe states a margin
        # beyond the divergence bound).
        spaces_ = [p.observation_space for p in self.parts]
        self.observation_space = spaces.Box(
            np.min([b.low for b in spaces_], axis=0),
            np.max([b.high for b in spaces_], axis=0),
            dtype=first.observation_space.dtype,
        )
        self.action_space = first.action_space
        self.num_platoons = sum(p.num_platoons for p in self.parts)
        self._bounds = np.cumsum([0] + [p.num_platoons for p in self.parts])

    def _split(self, x: Sequence | np.ndarray) -> list:
        return [x[lo:hi] for lo, hi in zip(self._bounds[:-1], self._bounds[1:])]

    def reset(self, seeds: Sequence[int | None], options: Sequence[dict]) -> tuple:
        outs = [
            p.reset(s, o) for p, s, o in zip(self.parts, self._split(seeds), self._split(options))
        ]
        return np.concatenate([o[0] for o in outs]), _concat([o[1] for o in outs])

    def step(self, actions: np.ndarray) -> tuple:
        outs = [p.step(a) for p, a in zip(self.parts, self._split(actions))]
        obs, rewards, terminated, truncated = (
            np.concatenate([o[k] for o in outs]) for k in range(4)
        )
        infos = _concat([o[4] for o in outs])
        final_obs = reset_infos = None
        if any(o[5] is not None for o in outs):
            final_obs = np.concatenate(
                [o[5] if o[5] is not None else np.zeros_like(o[0]) for o in outs]
            )
            reset_infos = _concat([o[6] if o[6] is not None else o[4] for o in outs])
        return obs, rewards, terminated, truncated, infos, final_obs, reset_infos

    def platoon_envs(self) -> list[Any]:
        return [env for p in self.parts for env in p.platoon_envs()]

    def rng_states(self) -> list:
        return [s for p in self.parts for s in p.rng_states()]

    def set_rng_states(self, states: list) -> None:
        for p, part in zip(self.parts, self._split(states)):
            p.set_rng_states(list(part))

    def state_dicts(self) -> list[dict[str, Any]] | None:
        states = [p.state_dicts() for p in self.parts]
        return None if any(s is None for s in states) else [s for (s,) in states]

    def load_state_dicts(self, states: list[dict[str, Any]]) -> None:
        if len(states) != len(self.parts):
            raise ValueError(f"got {len(states)} env states for {len(self.parts)} envs")
        for part, state in zip(self.parts, states):
            part.load_state_dicts([state])

    def close(self) -> None:
        for p in self.parts:
            p.close()


def _concat(dicts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    # The keys every part has: a part that did not reset lends its step infos to the reset
    # infos, and a residual env's step infos have keys (base_action) its reset infos lack.
    keys = [k for k in dicts[0] if all(k in d for d in dicts[1:])]
    return {k: np.concatenate([d[k] for d in dicts]) for k in keys}


def make_batched_env(
    options: EnvOptions,
    n_platoons: int,
    residual: ResidualOptions | None = None,
    decision_period: int | None = None,
    **env_changes: Any,
) -> Any:
    """The batched env of `n_platoons` platoons (residual-wrapped when `residual`)."""
    kwargs = env_kwargs(options, **env_changes)
    if residual is None:
        return PlatoonVectorEnv(n_platoons, **kwargs)
    period = kwargs.get("action_repeat", 1) if decision_period is None else decision_period
    kwargs["action_repeat"] = 1
    return ResidualVectorEnv(
        PlatoonVectorEnv(n_platoons, autoreset_mode="Disabled", **kwargs),
        residual.base,
        period,
        residual.u_max,
    )


class PlatoonVecEnv(VecEnv):
    """An SB3 VecEnv with one slot per (platoon, follower); see the module docstring.

    Parameters
    ----------
    platoons : PlatoonVectorEnv, ResidualVectorEnv, or a list of them
        `B` platoons as one batched env (`autoreset_mode = SAME_STEP`), or several (a
        mixture of scenarios, e.g. a training distribution): their platoons one after the
        other.
    """

    def __init__(
        self,
        platoons: Any,
    ):
        if isinstance(platoons, (list, tuple)):
            self.backend: Any = _MixtureBackend(platoons)
        else:
            self.backend = _BatchedBackend(platoons)
        be = self.backend
        self.num_platoons = be.num_platoons
        self.n_followers = be.n_followers
        self.agents: list[str] = list(be.agents)
        self.slot_agents: list[tuple[int, str]] = [
            (b, a) for b in range(self.num_platoons) for a in self.agents
        ]
        """`(platoon, agent)` of every slot, in slot order."""
        self._actions: np.ndarray | None = None
        self.step_time = 0.0
        """Seconds spent in `step_wait` (the environment's share of a training loop)."""
        self.step_count = 0
        """Calls of `step_wait`."""
        super().__init__(be.num_platoons * be.n_followers, be.observation_space, be.action_space)

    # -- helpers ---------------------------------------------------------------------------------
    def _slot_infos(self, infos: dict[str, np.ndarray]) -> list[dict[str, Any]]:
        """Per-slot info dicts from arrays (B, N, ...)."""
        keys = list(infos)
        columns = [list(infos[k].reshape(self.num_envs, *infos[k].shape[2:])) for k in keys]
        return [dict(zip(keys, row)) for row in zip(*columns)]

    def _platoon_of(self, indices: VecEnvIndices) -> list[int]:
        return [k // self.n_followers for k in self._get_indices(indices)]

    # -- VecEnv API ------------------------------------------------------------------------------
    def seed(self, seed: int | None = None) -> list[int | None]:
        """Seed the platoons of training run `seed` at the next `reset`: platoon `b`
        gets `platoon_env.suite.training_seeds(seed, B)[b]` (disjoint blocks per run, below
        every evaluation seed).

        Returns the seed of every slot (its platoon's). `None` draws a run seed, as SB3 does,
        from the training runs' range.
        """
        if seed is None:
            seed = int(np.random.randint(0, MAX_TRAINING_RUN + 1))  # noqa: NPY002 (SB3's draw)
        platoon_seeds = training_seeds(seed, self.num_platoons)
        self._seeds = [platoon_seeds[b] for b, _ in self.slot_agents]
        return list(self._seeds)

    def reset(self) -> np.ndarray:
        n = self.n_followers
        seeds = [self._seeds[b * n] for b in range(self.num_platoons)]
        options = [self._options[b * n] for b in range(self.num_platoons)]
        obs, infos = self.backend.reset(seeds, options)
        self.reset_infos = self._slot_infos(infos)
        self._reset_seeds()
        self._reset_options()
        return obs.reshape(self.num_envs, -1)

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions

    def step_wait(self) -> VecEnvStepReturn:
        if self._actions is None:
            raise RuntimeError("step_wait() called without step_async()")
        start = time.perf_counter()
        actions = np.asarray(self._actions, dtype=np.float32).reshape(
            self.num_platoons, self.n_followers, 1
        )
        self._actions = None
        obs, rewards, terminated, truncated, infos, final_obs, reset_infos = self.backend.step(
            actions
        )
        slot_infos = self._slot_infos(infos)
        ended = terminated | truncated
        dones = np.repeat(ended, self.n_followers)
        if final_obs is not None:
            n = self.n_followers
            fresh = self._slot_infos(reset_infos)
            for b in np.flatnonzero(ended).tolist():
                timeout = bool(truncated[b] and not terminated[b])
                for k in range(b * n, (b + 1) * n):
                    info = slot_infos[k]
                    info["terminal_observation"] = final_obs[b, k - b * n]
                    info["TimeLimit.truncated"] = timeout
                    self.reset_infos[k] = fresh[k]
        self.step_time += time.perf_counter() - start
        self.step_count += 1
        return (
            obs.reshape(self.num_envs, -1),
            rewards.reshape(-1).astype(np.float32),
            dones,
            slot_infos,
        )

    def close(self) -> None:
        self.backend.close()

    def rng_states(self) -> list:
        """The platoons' generator states (for a resumed run to continue their draws)."""
        return self.backend.rng_states()

    def set_rng_states(self, states: list) -> None:
        """Continue the platoons' generators from
        [`rng_states`][baselines.rl.sb3_adapter.PlatoonVecEnv.rng_states] at the next reset (no
        reseeding: the seeds given by [`seed`][baselines.rl.sb3_adapter.PlatoonVecEnv.seed] are
        dropped)."""
        self.backend.set_rng_states(states)
        self._seeds = [None] * self.num_envs

    def state_dicts(self) -> list[dict[str, Any]] | None:
        """The episodes of every batched env (one per part of a mixture) as
        [`PlatoonVectorEnv.state_dict`][platoon_env.vector_env.PlatoonVectorEnv.state_dict]
        gives them (a residual env's with its base controller's state), or `None` when an env
        cannot save them."""
        return self.backend.state_dicts()

    def load_state_dicts(self, states: list[dict[str, Any]]) -> None:
        """Continue the episodes of `state_dicts()` (an env made with the same settings);
        no reset is pending any more."""
        self.backend.load_state_dicts(states)
        self._seeds = [None] * self.num_envs

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """Attribute of the platoon env of each slot (a platoon's followers share one env; the
        batched back end has one env for all platoons)."""
        envs = self.backend.platoon_envs()
        return [getattr(envs[b], attr_name) for b in self._platoon_of(indices)]

    def _distinct(self, indices: VecEnvIndices) -> tuple[list[int], dict[int, Any]]:
        envs = self.backend.platoon_envs()
        platoons = self._platoon_of(indices)
        distinct = {id(envs[b]): envs[b] for b in platoons}
        return [id(envs[b]) for b in platoons], distinct

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        """Set an attribute of the platoon envs of the slots (once per env)."""
        for env in self._distinct(indices)[1].values():
            setattr(env, attr_name, value)

    def env_method(
        self, method_name: str, *method_args: Any, indices: VecEnvIndices = None, **kwargs: Any
    ) -> list[Any]:
        """Call a method of the slots' platoon envs, once per env; the result of each slot."""
        keys, distinct = self._distinct(indices)
        results = {
            key: getattr(env, method_name)(*method_args, **kwargs) for key, env in distinct.items()
        }
        return [results[key] for key in keys]

    def env_is_wrapped(
        self, wrapper_class: type[gym.Wrapper], indices: VecEnvIndices = None
    ) -> list[bool]:
        """Platoon envs are PettingZoo envs, never Gymnasium wrappers: all False."""
        return [False for _ in self._get_indices(indices)]

    def get_images(self) -> Sequence[np.ndarray | None]:
        envs = self.backend.platoon_envs()
        return [env.render() for env in envs]


def make_vec_env(
    options: EnvOptions,
    n_platoons: int,
    residual: ResidualOptions | None = None,
    mixture: Sequence[dict[str, Any]] | None = None,
    **env_changes: Any,
) -> PlatoonVecEnv:
    """A [`PlatoonVecEnv`][baselines.rl.sb3_adapter.PlatoonVecEnv] of `n_platoons` platoons with the
    given env options.

    Parameters
    ----------
    options : EnvOptions
        Scenario, decision period (`action_repeat`), reward weights...
    n_platoons : int
        Platoons `B`; the VecEnv has `B * N` slots.
    residual : ResidualOptions or None
        Residual RL on the base controller: the env then runs at `action_repeat = 1` and the
        wrapper holds the agent's action for `options.action_repeat` control periods.
    mixture : list of dict or None
        Env overrides of each part of a mixture (e.g. a training distribution: `[{},
        {"inputs_communicated": False}, {"comm_loss_prob": 0.3}]`): the platoons are split
        between the parts in equal shares (the first ones take the remainder).
    env_changes
        Overrides of `options` fields (e.g. `horizon=5.0`) or other env keywords
        ([`env_kwargs`][baselines.rl.env_options.env_kwargs]).
    """
    if isinstance(n_platoons, bool) or not isinstance(n_platoons, int) or n_platoons < 1:
        raise ValueError(f"n_platoons must be an integer >= 1, got {n_platoons!r}")
    decision_period = int(env_changes.get("action_repeat", options.action_repeat))
    if residual is not None:
        env_changes = {**env_changes, "action_repeat": 1}
    if not mixture:
        return PlatoonVecEnv(
            make_batched_env(options, n_platoons, residual, decision_period, **env_changes)
        )
    if n_platoons < len(mixture):
        raise ValueError(f"a mixture of {len(mixture)} parts needs at least as many platoons")
    shares = [
        n_platoons // len(mixture) + (k < n_platoons % len(mixture)) for k in range(len(mixture))
    ]
    envs = [
        make_batched_env(options, share, residual, decision_period, **{**env_changes, **part})
        for share, part in zip(shares, mixture)
    ]
    return PlatoonVecEnv(envs)
