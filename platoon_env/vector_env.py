"""`B` platoons stepped together: the batched environment, for RL and large evaluations.

[`PlatoonVectorEnv`][platoon_env.vector_env.PlatoonVectorEnv] steps `num_envs` platoons in one set
of numpy calls (the engine, [`PlatoonEngine`][platoon_env.engine.PlatoonEngine]) and puts the
episodes around them: seeding, action validation, the horizon, terminal rewards, auto-reset. Each
platoon has its own vehicles, uncertainty coefficients, graph, communication losses and random
generator. The PettingZoo [`PlatoonParallelEnv`][platoon_env.env.PlatoonParallelEnv] is a dict face
over this env with one platoon, so platoon `b` follows exactly the trajectory of a ParallelEnv
seeded with `seed + b` and given the same actions, across auto-resets too, by construction:

```python
from platoon_env.vector_env import PlatoonVectorEnv

env = PlatoonVectorEnv(4096, scenario="random")
obs, infos = env.reset(seed=0)                  # obs (B, N, obs_dim) float32
actions = np.zeros((env.num_envs, env.n_agents, 1), dtype=np.float32)
obs, rewards, terminations, truncations, infos = env.step(actions)
# rewards (B, N); terminations, truncations (B,); infos["reset_mask"] (B,)
```

API: Gymnasium's vector conventions, for a multi-agent platoon
---------------------------------------------------------------
It follows `gymnasium.vector.VectorEnv`: `num_envs`, `single_observation_space`
(one platoon: `Box` of shape `(N, obs_dim)`), `observation_space` (`(B, N, obs_dim)`),
`single_action_space` (`(N, 1)`), `action_space` (`(B, N, 1)`),
`reset(seed=..., options=...) -> (obs, infos)`, `step(actions) -> (obs, rewards,
terminations, truncations, infos)`, `metadata["autoreset_mode"]`, `reset(options={
"reset_mask": mask})`, `close()`. It is *not* a subclass: a sub-environment here is a
platoon of `N` agents with a reward per agent, so rewards have shape `(B, N)`, which
Gymnasium's vector wrappers (rewards of shape `(num_envs,)`) would mis-handle. Terminations
and truncations are per platoon (every agent of a platoon ends together, as in the
ParallelEnv). Per-agent views (`single_agent_observation_space`, ...) are given for
parameter-sharing adapters that flatten `B N` agents.

Platoons of drawn sizes (`random-size`) share one batch: every platoon has `N` = the
scenario's largest size agent entries, and those beyond its own size are padding:
`infos["active"]` (B, N) marks the followers of each episode; padding has zero observations,
rewards and tracking errors, and its actions are ignored.

Autoreset
---------
`autoreset_mode` is one of Gymnasium 1.x's `AutoresetMode`:

* `SAME_STEP` (default): a platoon that terminates (divergence) or truncates (horizon) in
  `step` is reset in the same call. The returned observation of that platoon is the first
  of its new episode; the last one of the ended episode is in `infos["final_obs"]` (an
  array `(B, N, obs_dim)`, valid where `infos["_final_obs"]`), and its tracking error in
  `infos["final_info"]["tracking_error"]`. Its reward, termination and truncation are the
  ended episode's.
* `NEXT_STEP`: the platoon is reset at the next `step`, whose action for it is ignored; that
  step returns its first observation, reward 0 and no termination or truncation.
* `DISABLED`: no auto-reset; reset ended platoons with `reset(options={"reset_mask": m})`
  (stepping an ended platoon is an error).

`infos["reset_mask"]` (B,) tells which platoons started a new episode in the call (in
`reset`, those reset): stateful policies must reset those, e.g. with
[`PlatoonVectorEnv.reset_policy`][platoon_env.vector_env.PlatoonVectorEnv.reset_policy].

Seeding
-------
As Gymnasium's vector envs: `reset(seed=s)` gives platoon `b` its own generator
`seeding.np_random(s + b)` (`seed` may also be a list of `B` ints or `None`), from
which it draws, like a ParallelEnv, its communication-loss key and, in randomized scenarios,
its vehicles and graph (domain randomization per platoon). Later resets without a seed,
auto-resets included, continue each platoon's generator, as a ParallelEnv reset again without
a seed does. `reset()` without any seed before draws fresh entropy per platoon.

Precision
---------
`dtype=np.float64` (default) is the reference. `dtype=np.float32` integrates, rewards and
reports tracking errors in float32 (1.5 to 3 times faster at large B). Measured against float64
on 16 platoons over 40 s episodes of a stable closed loop (a local PD on the synchronization
error), the largest difference was 3e-5 in the states (which reach 4.6), 1.8e-4 in the
observations (inputs reach 50) and 1.1e-7 in a step's reward; the tests hold it to 1e-4, 1e-3
and 1e-6. (An open-loop unstable platoon amplifies any rounding difference exponentially: there
the two precisions part ways, as two float64 runs with a 1-ulp difference would.)

Speed
-----
`scripts/bench.py` measures it (the figures are in the README). Random actions are slower per
step than a stable closed loop: their large states make float64 `sin` (glibc, scalar) slower
and make platoons diverge and reset.
"""

from __future__ import annotations

import dataclasses
import functools
import sys
import warnings
from collections.abc import Sequence
from functools import cached_property
from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.error import ResetNeeded
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode

from platoon_env.config import MAX_STEPS, EnvConfig, config_of, replace
from platoon_env.engine import PlatoonEngine, scenario_weight_bound
from platoon_env.parameters import KnownParameters, PlantParameters
from platoon_env.reference import Reference
from platoon_env.scenarios import LEADER, ScenarioConfig, make_scenario

REWARD_FLOOR = float(-np.finfo(np.float32).max)
"""Lowest reward of a terminal step: the most negative float32, so that it stays finite in the
float32 buffers of RL libraries."""

_ENV_KEYS = {f.name for f in dataclasses.fields(EnvConfig)}
# without the Python wrappers of ndarray.max/min/any
_max, _min, _any = np.maximum.reduce, np.minimum.reduce, np.logical_or.reduce


def split_env_kwargs(
    scenario: str | ScenarioConfig | dict[str, Any],
    config: EnvConfig | dict[str, Any] | None,
    kwargs: dict[str, Any],
) -> tuple[ScenarioConfig, EnvConfig]:
    """Resolve `scenario`, `config` and keyword overrides of either into typed configs.

    Keywords that name an [`EnvConfig`][platoon_env.config.EnvConfig] field go to the config, every
    other keyword is a scenario override
    ([`platoon_env.scenarios.make_scenario`][platoon_env.scenarios.make_scenario]); an unknown
    keyword is a `ValueError` that lists the valid ones.
    """
    env_changes = {k: v for k, v in kwargs.items() if k in _ENV_KEYS}
    scenario_changes = {k: v for k, v in kwargs.items() if k not in _ENV_KEYS}
    try:
        scenario_cfg = make_scenario(scenario, **scenario_changes)
    except ValueError as err:
        if "unknown scenario key" in str(err):
            raise ValueError(f"{err}; env keys: {sorted(_ENV_KEYS)}") from None
        raise
    config = config_of(EnvConfig, config, "config")
    if env_changes:
        config = replace(config, **env_changes)
    return scenario_cfg, config


def initial_state_bound(scenario: ScenarioConfig) -> float:
    """Largest `|p|` or `|v|` an episode of `scenario` can start from (leader included)."""
    if scenario.vehicles is not None:
        states = scenario.initial_states
        if states is None:
            return max(abs(c) for x in scenario.vehicles.x0 for c in x)
        leader = () if states.leader else scenario.vehicles.x0[0]  # the table's, if kept
        return max([states.bound, *map(abs, leader)])
    cfg = scenario.randomization
    assert cfg is not None
    return max(*(abs(c) for c in LEADER[3]), *map(abs, (*cfg.position, *cfg.velocity)))


def check_max_cycles(max_cycles: Any) -> None:
    """`None`, or an integer (numpy integers welcome) in [1, `MAX_STEPS`]."""
    if max_cycles is not None and (
        isinstance(max_cycles, (bool, np.bool_))
        or not isinstance(max_cycles, (int, np.integer))
        or not 1 <= max_cycles <= MAX_STEPS
    ):
        raise ValueError(f"max_cycles must be an integer in [1, {MAX_STEPS:g}], got {max_cycles!r}")


def _loss_key(rng: np.random.Generator) -> np.uint64:
    """`rng.integers(0, 2**63, dtype=np.uint64, size=1)[0]`: an episode's loss key."""
    return rng.integers(0, 2**63, dtype=np.uint64, size=1)[0]


def _loss_key_raw(rng: np.random.Generator) -> np.uint64:
    """The same draw, 20 times cheaper: numpy's bounded uint64 sampler (Lemire's method) maps
    one raw 64-bit output `x` to `x >> 1` for the range `[0, 2**63)`, with no rejection.
    Used only if `_raw_keys_match` confirms it on this numpy."""
    return np.uint64(rng.bit_generator.random_raw() >> 1)


@functools.cache
def _raw_keys_match() -> bool:
    for seed in range(64):
        a, b = np.random.default_rng(seed), np.random.default_rng(seed)
        for _ in range(3):
            if _loss_key(a) != _loss_key_raw(b):
                return False
        if a.bit_generator.state != b.bit_generator.state:
            return False
    return True


def _unshared_refcount() -> int:
    """`sys.getrefcount` of an array that only a pool's tuple holds, read as
    `PlatoonVectorEnv._final_buffer` reads it (measured, not assumed: interpreters differ in
    the references they borrow)."""
    pool = [(np.zeros(1), None)]
    for buf, _ in pool:
        return sys.getrefcount(buf)
    raise AssertionError("unreachable")


_UNSHARED_REFCOUNT = _unshared_refcount()


class PlatoonVectorEnv:
    """`num_envs` platoons as one batched environment.

    Parameters
    ----------
    num_envs : int
        Number of platoons `B`.
    scenario : str, ScenarioConfig or dict
        As [`PlatoonParallelEnv`][platoon_env.env.PlatoonParallelEnv].
    config : EnvConfig, dict or None
        As the ParallelEnv.
    max_cycles : int or None
        Steps per episode (default `config.max_cycles`).
    dtype : float64 or float32
        Precision of the simulation, rewards and tracking errors (observations are float32).
    autoreset_mode : AutoresetMode or str
        `SAME_STEP` (default), `NEXT_STEP` or `DISABLED` (see the module docs).
    **kwargs
        Fields of `EnvConfig` or scenario overrides, as the ParallelEnv.
    """

    def __init__(
        self,
        num_envs: int,
        scenario: str | ScenarioConfig | dict[str, Any] = "paper",
        config: EnvConfig | dict[str, Any] | None = None,
        max_cycles: int | None = None,
        dtype: Any = np.float64,
        autoreset_mode: AutoresetMode | str = AutoresetMode.SAME_STEP,
        **kwargs: Any,
    ):
        if (
            isinstance(num_envs, bool)
            or not isinstance(num_envs, (int, np.integer))
            or num_envs < 1
        ):
            raise ValueError(f"num_envs must be an integer >= 1, got {num_envs!r}")
        self.num_envs = int(num_envs)
        self.scenario, self.config = split_env_kwargs(scenario, config, kwargs)
        start = initial_state_bound(self.scenario)
        if not start <= self.config.divergence_bound:
            raise ValueError(
                f"scenario {self.scenario.name!r} can start at |x| = {start:g}, beyond "
                f"divergence_bound {self.config.divergence_bound:g} (episodes would start "
                "diverged): raise divergence_bound or narrow the initial states"
            )
        check_max_cycles(max_cycles)
        self._horizon = np.empty(self.num_envs, dtype=np.int64)
        self.max_cycles = self.config.max_cycles if max_cycles is None else max_cycles
        try:
            self.dtype = np.dtype(dtype) if dtype is not None else None
        except TypeError:
            self.dtype = None
        if self.dtype is None or self.dtype.name not in ("float64", "float32"):
            raise ValueError(f"dtype must be np.float64 or np.float32, got {dtype!r}")
        try:
            self.autoreset_mode = AutoresetMode(autoreset_mode)
        except ValueError:
            raise ValueError(
                f"autoreset_mode must be one of {[m.value for m in AutoresetMode]} "
                f"(or gymnasium.vector.AutoresetMode), got {autoreset_mode!r}"
            ) from None
        self.metadata = {"autoreset_mode": self.autoreset_mode, "render_modes": []}
        self.render_mode = None
        self.closed = False
        n = self.n_agents = self.scenario.max_followers
        self.possible_agents = [f"follower_{i}" for i in range(1, n + 1)]
        self.variable_size = self.scenario.n_followers_range[0] != n
        self._engine = PlatoonEngine(self.scenario, self.config, self.num_envs, self.dtype)
        engine = self._engine
        self.layout = engine.layout
        agent_space = spaces.Box(engine.observation_low, engine.observation_high, dtype=np.float32)
        self.single_agent_observation_space = agent_space
        self.single_agent_action_space = spaces.Box(-1.0, 1.0, (1,), dtype=np.float32)
        self.single_observation_space = spaces.Box(
            np.tile(agent_space.low, (n, 1)), np.tile(agent_space.high, (n, 1)), dtype=np.float32
        )
        self.single_action_space = spaces.Box(-1.0, 1.0, (n, 1), dtype=np.float32)
        b = self.num_envs
        self._rngs: list[np.random.Generator | None] = [None] * b
        self.np_random_seeds: list[int | None] = [None] * b
        self._cycles = np.zeros(b, dtype=np.int64)
        self._ones = np.ones(b, dtype=np.int64)
        self._ended = np.zeros(b, dtype=bool)  # ended, not reset yet (NEXT_STEP, DISABLED)
        self._any_ended = False  # _ended.any(), kept up to date (a Python bool is cheaper)
        self._needs_reset = True
        self._finals: dict[str, list] = {}  # reusable final_obs / final_info buffers
        self._u_max = float(self.config.u_max)
        self._check_reward_range()
        self._reward_scale = self.config.reward_scale
        self._input_dtype = np.float32 if self.dtype == np.float32 else np.float64

    def _check_reward_range(self) -> None:
        """A `ValueError` unless every reward (and an episode's sum) fits float32: the largest
        running cost the bound and the graphs allow, over the horizon."""
        config, layout = self.config, self.layout
        degree = scenario_weight_bound(self.scenario) * (layout.slots + 1)
        worst = float(config.running_cost_bound(degree)) * config.horizon * config.reward_scale
        if config.termination_penalty != "horizon":
            worst += config.reward_scale * float(config.termination_penalty)
        if not worst <= 1e38:
            raise ValueError(
                f"an episode could cost {worst:.3g} (the largest running cost the divergence "
                f"bound {config.divergence_bound:g}, u_max {config.u_max:g} and the weights "
                "allow, over the horizon): rewards must stay finite in float32 (below 1e38); "
                "lower divergence_bound, u_max, the weights or reward_scale"
            )
        if not np.isfinite(self.single_agent_observation_space.high).all():
            raise ValueError(
                f"the observation bounds overflow float32 (divergence_bound "
                f"{config.divergence_bound:g} times the largest link weight and the slots): "
                "lower divergence_bound"
            )

    @property
    def max_cycles(self) -> int:
        """Steps per episode: a platoon truncates after this many steps of its episode."""
        return self._max_cycles

    @max_cycles.setter
    def max_cycles(self, value: int) -> None:
        check_max_cycles(value)
        self._max_cycles = int(value)
        self._horizon[:] = value

    @cached_property
    def observation_space(self) -> spaces.Box:
        """`Box` of shape (B, N, obs_dim) (made on first use: its bounds take 8 obs_dim N B
        bytes)."""
        low = self.single_observation_space.low
        high = self.single_observation_space.high
        shape = (self.num_envs, *low.shape)
        return spaces.Box(
            np.broadcast_to(low, shape), np.broadcast_to(high, shape), dtype=np.float32
        )

    @cached_property
    def action_space(self) -> spaces.Box:
        """`Box(-1, 1)` of shape (B, N, 1)."""
        return spaces.Box(-1.0, 1.0, (self.num_envs, self.n_agents, 1), dtype=np.float32)

    # -- episode ---------------------------------------------------------------------------------
    def reset(
        self,
        *,
        seed: int | Sequence[int | None] | None = None,
        options: dict[str, Any] | None = None,
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset every platoon (or those of `options["reset_mask"]`).

        Parameters
        ----------
        seed : int, list of B ints (or None entries), or None
            `s` seeds platoon `b` with `s + b`; `None` continues each platoon's
            generator (fresh entropy on the first reset).
        options : dict or None
            `{"reset_mask": bool array (B,)}` resets only those platoons (the others keep
            their state; their observation is returned unchanged).

        Returns
        -------
        obs : float32 ndarray, shape (B, N, obs_dim)
        infos : dict
            `tracking_error` (B, N, 2), `reset_mask` (B,) (and `active` (B, N) when
            platoon sizes are drawn).
        """
        b = self.num_envs
        options = dict(options or {})
        mask = options.pop("reset_mask", None)
        if options:  # the ecosystem's contract: an unknown option is named, never an error
            warnings.warn(
                f"unknown reset option(s) {sorted(options)} ignored; valid: ['reset_mask']",
                UserWarning,
                stacklevel=2,
            )
        if mask is None:
            mask = np.ones(b, dtype=bool)
        else:
            mask = np.asarray(mask)
            if mask.shape != (b,) or mask.dtype != np.bool_:
                raise ValueError(
                    f"options['reset_mask'] must be a bool array of shape ({b},), "
                    f"got {mask.dtype} {mask.shape}"
                )
            if self._needs_reset and not mask.all():
                raise ValueError("the first reset must reset every platoon (no reset_mask)")
        seeds = self._seed_list(seed)
        index = np.flatnonzero(mask)
        for k in index.tolist():
            if seeds[k] is not None or self._rngs[k] is None:
                self._rngs[k], self.np_random_seeds[k] = seeding.np_random(seeds[k])
        self._reset_platoons(index)
        self._needs_reset = False
        obs = self._engine.observe()
        infos = {"tracking_error": self._engine.tracking_error(), "reset_mask": mask.copy()}
        if self.variable_size:
            infos["active"] = self._engine.active.copy()
        return obs, infos

    def _seed_list(self, seed: Any) -> list[int | None]:
        b = self.num_envs
        if seed is None:
            return [None] * b
        if isinstance(seed, (int, np.integer)) and not isinstance(seed, (bool, np.bool_)):
            if seed < 0:
                raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
            return [int(seed) + k for k in range(b)]
        try:
            seeds = list(seed)
        except TypeError:
            raise ValueError(
                f"seed must be an int, a list of {b} ints (or None), or None; got {seed!r}"
            ) from None
        if len(seeds) != b:
            raise ValueError(f"seed list must have num_envs={b} entries, got {len(seeds)}")
        for s in seeds:
            if s is not None and (
                isinstance(s, (bool, np.bool_)) or not isinstance(s, (int, np.integer)) or s < 0
            ):
                raise ValueError(f"seeds must be integers >= 0 or None, got {s!r}")
        return [None if s is None else int(s) for s in seeds]

    def platoon_rng(self, b: int) -> np.random.Generator:
        """Platoon `b`'s generator (made from fresh entropy if it was never seeded)."""
        if self._rngs[b] is None:
            self._rngs[b], self.np_random_seeds[b] = seeding.np_random()
        return self._rngs[b]  # type: ignore[return-value]

    def set_platoon_rng(self, b: int, rng: np.random.Generator) -> None:
        """Give platoon `b` the generator `rng` (its next episodes draw from it)."""
        if not isinstance(rng, np.random.Generator):
            raise TypeError(f"np_random must be a numpy Generator, got {type(rng).__name__}")
        self._rngs[b] = rng

    def rng_states(self) -> list[dict | None]:
        """The state of every platoon's generator (JSON-able; `None` if never made): with
        [`set_rng_states`][platoon_env.vector_env.PlatoonVectorEnv.set_rng_states], a later
        process continues the episodes' draws."""
        return [None if r is None else r.bit_generator.state for r in self._rngs]

    def set_rng_states(self, states: Sequence[dict | None]) -> None:
        """Put every platoon's generator in a state of
        [`rng_states`][platoon_env.vector_env.PlatoonVectorEnv.rng_states]."""
        if len(states) != self.num_envs:
            raise ValueError(f"got {len(states)} generator states for {self.num_envs} platoons")
        for k, state in enumerate(states):
            if state is None:
                continue
            rng = np.random.Generator(np.random.PCG64())
            rng.bit_generator.state = state
            self._rngs[k] = rng

    def state_dict(self) -> dict[str, Any]:
        """The state of every episode, to continue it later (a copy).

        Returns `{"arrays": {name: ndarray}, "meta": {...}}`: numeric numpy arrays (the
        platoons' plants, graphs, plant states, step counters, loss keys, realism states; all
        storable with safetensors) and JSON-able metadata (the env's identity, the generators'
        states, the graph names).
        [`load_state_dict`][platoon_env.vector_env.PlatoonVectorEnv.load_state_dict] on an env made
        with the same arguments continues every episode bitwise, auto-resets included (tested).
        Nothing in it is code: a stored state can be loaded from an untrusted file (it is
        validated).
        """
        engine = self._engine
        arrays = engine.state_dict()
        arrays["cycles"] = self._cycles.copy()
        arrays["ended"] = self._ended.copy()
        meta = {
            "identity": self._identity(),
            "needs_reset": self._needs_reset,
            "max_cycles": self._max_cycles,
            "rng_states": self.rng_states(),
            "seeds": list(self.np_random_seeds),
            "graph_names": [g.name for g in engine.graphs],
        }
        return {"arrays": arrays, "meta": meta}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Continue the episodes of a
        [`state_dict`][platoon_env.vector_env.PlatoonVectorEnv.state_dict] (of an env made with
        the same arguments: a `ValueError` names what differs)."""
        if not isinstance(state, dict) or set(state) != {"arrays", "meta"}:
            raise ValueError("state must be a dict {'arrays': ..., 'meta': ...} of state_dict()")
        arrays, meta = dict(state["arrays"]), state["meta"]
        keys = {"identity", "needs_reset", "max_cycles", "rng_states", "seeds", "graph_names"}
        if not isinstance(meta, dict) or set(meta) != keys:
            raise ValueError(f"state['meta'] must have the keys {sorted(keys)}")
        if meta["identity"] != self._identity():
            raise ValueError(
                f"the state is of another env: {meta['identity']} (this env: {self._identity()})"
            )
        b = self.num_envs
        for key, dtype in (("cycles", np.int64), ("ended", np.bool_)):
            value = arrays.pop(key, None)
            if not isinstance(value, np.ndarray) or value.shape != (b,) or value.dtype != dtype:
                raise ValueError(f"state array {key!r} must have shape ({b},) and dtype {dtype}")
            arrays[f"_{key}"] = value
        check_max_cycles(meta["max_cycles"])
        if not isinstance(meta["needs_reset"], bool):
            raise ValueError("state['meta']['needs_reset'] must be a bool")
        seeds = meta["seeds"]
        if not isinstance(seeds, list) or len(seeds) != b:
            raise ValueError(f"state['meta']['seeds'] must be a list of {b} entries")
        cycles, ended = arrays.pop("_cycles"), arrays.pop("_ended")
        self._engine.load_state_dict(arrays, list(meta["graph_names"]))
        try:
            self.set_rng_states(meta["rng_states"])
        except (TypeError, ValueError, KeyError) as err:
            raise ValueError(
                f"state['meta']['rng_states'] are not generator states: {err}"
            ) from None
        self.np_random_seeds = [None if s is None else int(s) for s in seeds]
        self.max_cycles = meta["max_cycles"]
        self._cycles[...] = cycles
        self._ended[...] = ended
        self._any_ended = bool(ended.any())
        self._needs_reset = meta["needs_reset"]

    def _identity(self) -> dict[str, Any]:
        """What an env must share with the one a state came from (JSON-able)."""
        return {
            "num_envs": self.num_envs,
            "scenario": repr(self.scenario),
            "config": repr(self.config),
            "dtype": self.dtype.name,
            "autoreset_mode": self.autoreset_mode.value,
        }

    def _reset_platoons(self, index: np.ndarray) -> None:
        """New episodes for platoons `index`, drawn from their own generators: the loss key,
        then (randomized scenarios) the platoon, the effects, then (scenarios that draw them)
        the initial states of fixed vehicles and the reference profile."""
        if index.size == 0:
            return
        engine = self._engine
        keys = np.empty(index.size, dtype=np.uint64)
        key = _loss_key_raw if _raw_keys_match() else _loss_key
        draws = engine.effect_buffers(index.size)
        platoons = references = initial_states = None
        scenario = self.scenario
        if scenario.randomized or scenario.initial_states is not None:
            arrays = engine.draws.arrays(index.size)
            graphs, sizes = [], []
            references = [] if scenario.reference_drawn else None
            for j, k in enumerate(index.tolist()):
                rng = self._rngs[k]
                keys[j] = key(rng)
                n, graph = engine.draws.draw(rng, j, arrays)
                sizes.append(n)
                graphs.append(graph)
                engine.draw_effects(rng, j, draws, n)
                reference = engine.draws.draw_start(rng, j, arrays, n)
                if references is not None:
                    references.append(reference)
            if scenario.randomized:
                platoons = (arrays, graphs, sizes)
            else:  # fixed vehicles and graph: only the drawn initial states are new
                initial_states = arrays[3]
        else:
            n = self.n_agents
            references = [] if scenario.reference_drawn else None
            for j, k in enumerate(index.tolist()):
                keys[j] = key(self._rngs[k])
                engine.draw_effects(self._rngs[k], j, draws, n)
                if references is not None:
                    references.append(scenario.reference.draw(self._rngs[k]))
        engine.start(index, keys, draws, platoons, references, initial_states)
        self._cycles[index] = 0
        self._ended[index] = False
        self._any_ended = bool(self._ended.any())

    def _checked_inputs(self, a: np.ndarray) -> np.ndarray:
        """Inputs (B, N) [physical units] from actions `a` (B, N) in [-1, 1]: the one place
        actions are checked. Finite values out of range are clipped; NaN or inf is a
        `ValueError` naming the platoon and agent; actions of the padding of a smaller
        platoon are ignored."""
        engine = self._engine
        if self.variable_size and not engine.active.all():
            a = np.where(engine.active, a, 0.0)
        if not (_max(a, axis=None) <= 1.0 and _min(a, axis=None) >= -1.0):  # rare: out of range
            bad = ~np.isfinite(a)
            if bad.any():
                if self.num_envs == 1:  # one platoon (the ParallelEnv): the agents by name
                    names = [self.possible_agents[j] for j in np.flatnonzero(bad[0])]
                    raise ValueError(
                        f"actions of {names} are not finite ({a[bad].tolist()}); actions must "
                        "be finite numbers in [-1, 1]"
                    )
                platoon, agent = np.argwhere(bad)[0]
                raise ValueError(
                    f"{int(bad.sum())} action(s) are not finite, e.g. platoon {platoon}, "
                    f"{self.possible_agents[agent]}: {a[platoon, agent]}; actions must be "
                    "finite numbers in [-1, 1]"
                )
            a = np.clip(a, -1.0, 1.0)
        return np.multiply(a, self._u_max, dtype=self._input_dtype)  # = a.astype(dtype) * u_max

    def inputs(self, actions: Any) -> np.ndarray:
        """The inputs (B, N) [physical units] of actions (B, N, 1) or (B, N) in [-1, 1]: checked
        (shape, real type, finite: a `ValueError` names the platoon and agent), clipped to
        [-1, 1], scaled by `u_max`; the padding of a smaller platoon at 0. `step` uses it."""
        b, n = self.num_envs, self.n_agents
        a = actions if isinstance(actions, np.ndarray) else np.asarray(actions)
        if a.shape != (b, n, 1) and a.shape != (b, n):
            raise ValueError(
                f"actions must have shape ({b}, {n}, 1) (or ({b}, {n})), got {a.shape}"
            )
        if a.dtype.kind not in "fiu":
            raise ValueError(f"actions must be real numbers, got dtype {a.dtype}")
        return self._checked_inputs(a.reshape(b, n))

    def transition(
        self, u: np.ndarray, pending: np.ndarray | None = None, held: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """One decision period of every platoon with inputs `u` (B, N) (of
        [`inputs`][platoon_env.vector_env.PlatoonVectorEnv.inputs]): the MDP's transition, the
        primitive [`step`][platoon_env.vector_env.PlatoonVectorEnv.step] and the dict faces
        build on (no auto-reset, no infos: a face that calls it owns the episodes' ends).

        `pending` (NEXT_STEP): platoons that ended at the previous step, reset here; `held`
        (DISABLED): ended platoons that wait (their outputs are zero). Returns `obs` (B, N,
        obs_dim), `reward` (B, N), `terminated` and `truncated` (B,): a terminal step's
        reward is finite (floored) and its observation within bounds.
        """
        engine = self._engine
        if pending is None and held is None:
            reward, terminated = engine.advance(u)
        else:
            with np.errstate(all="ignore"):  # ended platoons may hold inf/NaN: stepped, dropped
                reward, terminated = engine.advance(u)
        cycles = self._cycles
        if held is not None:
            cycles[held] -= 1  # a held platoon's episode does not go on
            terminated &= ~held
            reward[held] = 0.0
        np.add(cycles, self._ones, out=cycles)
        truncated = np.greater_equal(cycles, self._horizon)
        any_terminated = engine.any_diverged
        if any_terminated:
            truncated &= ~terminated
        if pending is not None:
            index = np.flatnonzero(pending)
            self._reset_platoons(index)
            reward[index] = 0.0
            terminated[index] = False
            truncated[index] = False
        if self._reward_scale != 1.0:
            reward *= self._reward_scale
        obs = engine.observe()
        if any_terminated and terminated.any():  # finite rewards, observations in their Box
            rows = np.flatnonzero(terminated)
            reward[rows] = self._terminal_reward(rows, reward[rows])
            obs[rows] = engine.clip_observation(obs[rows])
        if held is not None:
            obs[held] = 0.0
            truncated &= ~held
        if self.variable_size:  # the padding of smaller platoons: zero, not -0.0
            np.copyto(reward, 0.0, where=~engine.active)
        return obs, reward, terminated, truncated

    def _terminal_reward(self, rows: np.ndarray, reward: np.ndarray) -> np.ndarray:
        """Rewards (k, N) of the terminal step of platoons `rows` (`EnvConfig.termination_penalty`):
        the remaining horizon at the largest running cost the bound allows, or the step's own
        reward (floored) minus a fixed penalty."""
        config = self.config
        if config.termination_penalty == "horizon":
            start = (self._cycles[rows] - 1) * config.decision_period
            remaining = self._max_cycles * config.decision_period - start
            rate = config.running_cost_bound(self._engine.degree[rows])
            return (-config.reward_scale * rate * remaining[:, None]).astype(reward.dtype)
        floored = np.clip(np.nan_to_num(reward, nan=REWARD_FLOOR), REWARD_FLOOR, 0.0)
        if config.termination_penalty:
            floored -= config.reward_scale * config.termination_penalty
        return floored

    def step(
        self, actions: np.ndarray, *, hold: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """Apply actions (B, N, 1) in [-1, 1] for one decision period.

        Parameters
        ----------
        actions : array, shape (B, N, 1) or (B, N)
        hold : bool array (B,) or None
            With `autoreset_mode` `DISABLED`: ended platoons that wait for their reset while
            the others step (a `ValueError` for a platoon that has not ended). Their entries
            of the returned arrays are zero (no termination or truncation) and
            `infos["held"]` marks them; their episode is over, so nothing of it changes.

        Returns
        -------
        obs : float32 ndarray, shape (B, N, obs_dim)
        rewards : ndarray, shape (B, N), `dtype`
        terminations, truncations : bool ndarray, shape (B,)
        infos : dict
            `applied_input` (B, N): the clipped, scaled inputs; `tracking_error`
            (B, N, 2): `x_i - x_0` of the returned observation's state; `reset_mask` (B,);
            with `SAME_STEP`, when a platoon ended: `final_obs`, `_final_obs` and
            `final_info` (`tracking_error`, `_tracking_error`) (see the module docs);
            `active` (B, N) when platoon sizes are drawn.
        """
        if self._needs_reset:
            raise ResetNeeded("step() called before reset(); call reset() first")
        u = self.inputs(actions)
        mode = self.autoreset_mode
        ended_before = self._any_ended
        pending = self._ended if ended_before and mode is AutoresetMode.NEXT_STEP else None
        held = None
        if hold is not None:
            held = self._held_platoons(hold)
        if ended_before and mode is AutoresetMode.DISABLED:
            waiting = self._ended if held is None else self._ended & ~held
            if waiting.any():
                raise ResetNeeded(
                    f"platoon(s) {np.flatnonzero(waiting).tolist()} ended; with autoreset_mode "
                    "DISABLED reset them first (env.reset(options={'reset_mask': mask})) or "
                    "hold them (env.step(actions, hold=mask))"
                )
        reset_mask = None if pending is None else pending.copy()
        obs, reward, terminated, truncated = self.transition(u, pending, held)
        engine = self._engine
        ended = (terminated | truncated) if (_any(terminated) or _any(truncated)) else None
        infos: dict[str, Any] = {"applied_input": u}
        if ended is not None and mode is AutoresetMode.SAME_STEP:
            index = np.flatnonzero(ended)
            final_obs = self._final_buffer("obs", obs.shape, obs.dtype, index)
            final_obs[index] = obs[index]
            final_error = self._final_buffer(
                "error", (self.num_envs, self.n_agents, 2), self.dtype, index
            )
            final_error[index] = engine.tracking_error(index)
            infos["final_obs"] = final_obs
            infos["_final_obs"] = ended
            infos["final_info"] = {"tracking_error": final_error, "_tracking_error": ended}
            if self.variable_size:
                infos["final_info"]["active"] = engine.active.copy()
            self._reset_platoons(index)
            obs[index] = engine.observe(index)
            reset_mask = ended
        elif ended is not None:
            self._ended |= ended
            self._any_ended = True
        infos["tracking_error"] = engine.tracking_error()
        if held is not None:
            infos["tracking_error"][held] = 0.0
            infos["held"] = held
        infos["reset_mask"] = (
            np.zeros(self.num_envs, dtype=bool) if reset_mask is None else reset_mask
        )
        if self.variable_size:
            infos["active"] = engine.active.copy()
        return obs, reward, terminated, truncated, infos

    def _held_platoons(self, hold: Any) -> np.ndarray | None:
        """The checked `hold` mask of `step` (None when it holds nothing)."""
        hold = np.asarray(hold)
        if hold.shape != (self.num_envs,) or hold.dtype != np.bool_:
            raise ValueError(
                f"hold must be a bool array of shape ({self.num_envs},), got {hold.dtype} "
                f"{hold.shape}"
            )
        if not hold.any():
            return None
        if self.autoreset_mode is not AutoresetMode.DISABLED or (hold & ~self._ended).any():
            raise ValueError(
                "hold is for ended platoons that wait for their reset (autoreset_mode "
                f"DISABLED); platoon(s) {np.flatnonzero(hold & ~self._ended).tolist()} have "
                "not ended"
            )
        return hold.copy()

    def _final_buffer(self, name: str, shape: tuple, dtype: Any, index: np.ndarray) -> np.ndarray:
        """A zero array for `infos["final_obs"]` / `final_info`, rows `index` to be filled.

        Reuses one returned before if nobody holds it any more (CPython reference count: that
        of an array held by the pool alone, measured at import, `_UNSHARED_REFCOUNT`; a view or
        any other reference keeps it alive), zeroing the rows
        written then; a loop that keeps the last `infos` frees the one of two steps ago, so
        the pool holds up to three. Two fresh arrays of about 0.5 kB per platoon at every step
        with an auto-reset made glibc return and re-map the memory each time: some 600 page
        faults per step at B = 4096.
        """
        pool = self._finals.setdefault(name, [])
        for k, (buf, written) in enumerate(pool):
            if sys.getrefcount(buf) == _UNSHARED_REFCOUNT:
                buf[written] = 0
                pool[k] = (buf, index)
                return buf
        buf = np.zeros(shape, dtype=dtype)
        if len(pool) < 3:
            pool.append((buf, index))
        return buf

    # -- policies --------------------------------------------------------------------------------
    def reset_policy(
        self,
        policy: Any,
        mask: np.ndarray | None = None,
        seed: int | Sequence[int] | None = None,
    ) -> None:
        """Reset a [`PlatoonPolicy`][baselines.policy.PlatoonPolicy] for platoons `mask` (all:
        None).

        Calls `policy.reset_platoons(known, plant, index=..., seed=...)` with this env's
        [`known_parameters`][platoon_env.vector_env.PlatoonVectorEnv.known_parameters] (and
        [`plant`][platoon_env.vector_env.PlatoonVectorEnv.plant] for a privileged policy). Pass
        `infos["reset_mask"]` after every `step` so that a stateful policy starts afresh in the
        platoons that auto-reset. `seed` may be a list with one seed per reset platoon: each is then
        reset on its own with its seed (as B single-env runs would be).
        """
        known = self.known_parameters
        plant = self.plant if getattr(policy, "privileged", False) else None
        if mask is None:
            index = np.arange(self.num_envs)
        else:
            mask = np.asarray(mask)
            if mask.dtype == np.bool_:
                if mask.shape != (self.num_envs,):
                    raise ValueError(
                        f"mask must be a bool array of shape ({self.num_envs},) or platoon "
                        f"indices, got shape {mask.shape}"
                    )
                index = np.flatnonzero(mask)
            elif mask.dtype.kind in "iu" and mask.ndim == 1:
                index = mask.astype(np.intp)
                if index.size and not (0 <= index.min() and index.max() < self.num_envs):
                    raise ValueError(
                        f"platoon indices must be in [0, {self.num_envs}), got {index.tolist()}"
                    )
            else:
                raise ValueError(
                    f"mask must be a bool array of shape ({self.num_envs},) or platoon indices, "
                    f"got {mask.dtype} {mask.shape}"
                )
            if index.size == 0:
                return
        if seed is None or isinstance(seed, (int, np.integer)):
            policy.reset_platoons(
                known, plant=plant, index=None if mask is None else index, seed=seed
            )
            return
        seeds = list(seed)
        if len(seeds) != index.size:
            raise ValueError(f"got {len(seeds)} seeds for {index.size} platoons to reset")
        if mask is None:  # size the policy for the batch first
            policy.reset_platoons(known, plant=plant, index=None, seed=seeds[0])
        for k, s in zip(index.tolist(), seeds):
            policy.reset_platoons(known, plant=plant, index=np.array([k]), seed=s)

    # -- read-outs -------------------------------------------------------------------------------
    @property
    def known_parameters(self) -> KnownParameters:
        """What a controller may know, batched: `b1` (B, N), reference model (B,), which
        followers exist (`active`)."""
        return self._engine.known_parameters()

    @property
    def plant(self) -> PlantParameters:
        """True plants of the current episodes (leader at index 0), shapes (B, N+1) (a copy;
        the padding of smaller platoons included)."""
        plant = self._engine.plant.parameters
        return PlantParameters(
            *(np.array(getattr(plant, k), dtype=np.float64) for k in ("a1", "a2", "b1", "x0")),
            family=plant.family,
            coefficients=np.array(plant.coefficients, dtype=np.float64),
        )

    @property
    def graphs(self) -> list:
        """Communication graph of every platoon's current episode."""
        return list(self._engine.graphs)

    @property
    def references(self) -> list[Reference]:
        """The reference `r(t)` every platoon's leader follows in its current episode: its
        drawn profile (scenarios with a drawn reference), else the scenario's."""
        return [self._engine.reference_profile(b) for b in range(self.num_envs)]

    def tracking_error(self) -> np.ndarray:
        """`x_i - x_0` of every follower now, shape (B, N, 2), `dtype` (new; zero for the
        padding of smaller platoons)."""
        return self._engine.tracking_error()

    @property
    def platoon_sizes(self) -> np.ndarray:
        """Followers of each platoon's episode, shape (B,) (a copy)."""
        return self._engine.n_active.copy()

    @property
    def active_agents(self) -> np.ndarray:
        """Which followers exist in each platoon's episode, shape (B, N) (a copy)."""
        return self._engine.active.copy()

    @property
    def time(self) -> np.ndarray:
        """Time since each platoon's reset [s], shape (B,)."""
        return self._engine.time

    @property
    def episode_steps(self) -> np.ndarray:
        """Steps since each platoon's reset, shape (B,)."""
        return self._cycles.copy()

    def vehicle_states(self) -> np.ndarray:
        """True states of every vehicle, leader at index 0, shape (B, N+1, 2)."""
        return self._engine.state

    def split_observation(self, obs: np.ndarray) -> dict[str, np.ndarray]:
        """Named parts of observations (see
        [`platoon_env.observations`][platoon_env.observations])."""
        return self.layout.split(obs)

    @property
    def unwrapped(self) -> PlatoonVectorEnv:
        return self

    def render(self) -> None:
        raise NotImplementedError(
            "the batched env does not render; render one platoon with the ParallelEnv"
        )

    def close(self, **kwargs: Any) -> None:
        self.closed = True

    def __repr__(self) -> str:
        return (
            f"PlatoonVectorEnv(num_envs={self.num_envs}, scenario={self.scenario.name!r}, "
            f"n_agents={self.n_agents}, dtype={self.dtype.name}, "
            f"autoreset_mode={self.autoreset_mode.name})"
        )
