"""``B`` platoons stepped together: the batched environment, for RL and large evaluations.

:class:`PlatoonVectorEnv` steps ``num_envs`` platoons of the same size ``N`` in one set of numpy
calls (:class:`~platoon_env.simulation.WidePlatoonBatch`). Each platoon has its own vehicles,
uncertainty coefficients, graph, communication losses and random generator, and platoon ``b``
follows exactly (bitwise, in float64) the trajectory of a
:class:`~platoon_env.env.PlatoonParallelEnv` seeded with ``seed + b`` and given the same
actions, across auto-resets too::

    from platoon_env.vector_env import PlatoonVectorEnv

    env = PlatoonVectorEnv(4096, scenario="random")
    obs, infos = env.reset(seed=0)                  # obs (B, N, obs_dim) float32
    actions = np.zeros((env.num_envs, env.n_agents, 1), dtype=np.float32)
    obs, rewards, terminations, truncations, infos = env.step(actions)
    # rewards (B, N); terminations, truncations (B,); infos["reset_mask"] (B,)

API: Gymnasium's vector conventions, for a multi-agent platoon
---------------------------------------------------------------
It follows :class:`gymnasium.vector.VectorEnv`: ``num_envs``, ``single_observation_space``
(one platoon: ``Box`` of shape ``(N, obs_dim)``), ``observation_space`` (``(B, N, obs_dim)``),
``single_action_space`` (``(N, 1)``), ``action_space`` (``(B, N, 1)``),
``reset(seed=..., options=...) -> (obs, infos)``, ``step(actions) -> (obs, rewards,
terminations, truncations, infos)``, ``metadata["autoreset_mode"]``, ``reset(options={
"reset_mask": mask})``, ``close()``. It is *not* a subclass: a sub-environment here is a
platoon of ``N`` agents with a reward per agent, so rewards have shape ``(B, N)``, which
Gymnasium's vector wrappers (rewards of shape ``(num_envs,)``) would mis-handle. Terminations
and truncations are per platoon (every agent of a platoon ends together, as in the
ParallelEnv). Per-agent views (``single_agent_observation_space``, ...) are given for
parameter-sharing adapters that flatten ``B N`` agents.

Autoreset
---------
``autoreset_mode`` is one of Gymnasium 1.x's :class:`~gymnasium.vector.AutoresetMode`:

* ``SAME_STEP`` (default): a platoon that terminates (divergence) or truncates (horizon) in
  ``step`` is reset in the same call. The returned observation of that platoon is the first
  of its new episode; the last one of the ended episode is in ``infos["final_obs"]`` (an
  array ``(B, N, obs_dim)``, valid where ``infos["_final_obs"]``), and its tracking error in
  ``infos["final_info"]["tracking_error"]``. Its reward, termination and truncation are the
  ended episode's.
* ``NEXT_STEP``: the platoon is reset at the next ``step``, whose action for it is ignored; that
  step returns its first observation, reward 0 and no termination or truncation.
* ``DISABLED``: no auto-reset; reset ended platoons with ``reset(options={"reset_mask": m})``
  (stepping an ended platoon is an error).

``infos["reset_mask"]`` (B,) tells which platoons started a new episode in the call (in
``reset``, those reset): stateful policies must reset those, e.g. with
:meth:`PlatoonVectorEnv.reset_policy`.

Seeding
-------
As Gymnasium's vector envs: ``reset(seed=s)`` gives platoon ``b`` its own generator
``seeding.np_random(s + b)`` (``seed`` may also be a list of ``B`` ints or ``None``), from
which it draws, like a ParallelEnv, its communication-loss key and, in randomized scenarios,
its vehicles and graph (domain randomization per platoon). Later resets without a seed,
auto-resets included, continue each platoon's generator, as a ParallelEnv reset again without
a seed does. ``reset()`` without any seed before draws fresh entropy per platoon.

Precision
---------
``dtype=np.float64`` (default) is the reference. ``dtype=np.float32`` integrates, rewards and
reports tracking errors in float32 (1.5 to 3 times faster at large B). Measured against float64
on 16 platoons over 40 s episodes of a stable closed loop (a local PD on the synchronization
error), the largest difference was 3e-5 in the states (which reach 4.6), 1.8e-4 in the
observations (inputs reach 50) and 1.1e-7 in a step's reward; the tests hold it to 1e-4, 1e-3
and 1e-6. (An open-loop unstable platoon amplifies any rounding difference exponentially: there
the two precisions part ways, as two float64 runs with a 1-ulp difference would.)

Speed
-----
``scripts/bench.py`` measures it; at B = 4096 one step takes about 2 ms in float64 (12 M
agent-steps/s) while the states stay bounded, and roughly twice that under random actions, whose
large states make float64 ``sin`` (glibc, scalar) slower and make platoons diverge and reset.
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

from platoon_env.config import EnvConfig
from platoon_env.dynamics import PlantParameters
from platoon_env.env import split_env_kwargs
from platoon_env.graph import CommunicationGraph, random_adjacency
from platoon_env.scenarios import LEADER, ScenarioConfig
from platoon_env.simulation import KnownParameters, WidePlatoonBatch

#: Lowest reward of a terminal step (float32's lowest), as in the ParallelEnv.
REWARD_FLOOR = float(-np.finfo(np.float32).max)


class _RandomDraws:
    """The draws of :meth:`ScenarioConfig.sample` for a randomized scenario, as arrays.

    Draw for draw the same generator calls as ``ScenarioConfig._sample_random`` and
    :func:`platoon_env.graph.random_graph` (so the same platoon from the same generator state),
    written straight into the batch's arrays: no :class:`PlantParameters` or
    :class:`CommunicationGraph` is built or validated per platoon (drawn graphs are made on
    first access of ``env.graphs``). That is what makes an auto-reset of a randomized platoon
    cheap (about 25 us instead of 150). :meth:`matches` checks it against ``sample`` itself;
    the env uses it only when that check passes.
    """

    def __init__(self, scenario: ScenarioConfig, batch: WidePlatoonBatch):
        self.scenario = scenario
        self.cfg = scenario.randomization
        self.batch = batch
        self.comm = True if scenario.inputs_communicated is None else scenario.inputs_communicated
        self.n = scenario.n_followers_range[0]
        n, cfg = self.n, self.cfg
        self.usable = [
            t
            for t in cfg.topologies
            if t == "random"
            or CommunicationGraph.named(t, n, True).max_in_degree <= cfg.max_in_degree
        ]
        self.named = {
            t: CommunicationGraph.named(t, n, bool(self.comm)) for t in self.usable if t != "random"
        }
        self.comm_matrix = np.full((n + 1, n + 1), bool(self.comm))
        self.tables: dict[bytes, tuple] = {}

    def draw(self, rng: np.random.Generator, row: int, arrays: tuple) -> tuple:
        """Draw one platoon into row ``row`` of ``arrays`` = (a1, a2, b1, x0, coefficients);
        return its (slot table, graph or graph factory)."""
        cfg = self.cfg
        a1, a2, b1, x0, coefficients = arrays
        n = int(rng.integers(cfg.n_followers[0], cfg.n_followers[1] + 1))
        a1[row, 1:] = rng.uniform(*cfg.a1, size=n)
        a2[row, 1:] = rng.uniform(*cfg.a2, size=n)
        b1[row, 1:] = rng.uniform(*cfg.b1, size=n)
        x0[row, 1:, 0] = rng.uniform(*cfg.position, size=n)
        x0[row, 1:, 1] = rng.uniform(*cfg.velocity, size=n)
        coefficients[row, 1:] = rng.uniform(*cfg.coefficient, size=(n, 2))
        topology = self.usable[int(rng.integers(len(self.usable)))]
        if topology != "random":
            graph = self.named[topology]
            return self.batch.graph_table(graph), graph
        a = random_adjacency(rng, n, cfg.max_in_degree)
        key = a.tobytes()  # drawn graphs repeat: N = 6 has a few thousand
        table = self.tables.get(key)
        if table is None:
            if len(self.tables) > 16384:
                self.tables.clear()
            table = self.tables[key] = self.batch.adjacency_table(a, self.comm_matrix)
        return table, functools.partial(CommunicationGraph, a, self.comm, name="random")

    def arrays(self, k: int) -> tuple:
        """Buffers for ``k`` draws, the leaders' entries (and zero coefficients) filled in."""
        nv = self.n + 1
        la1, la2, lb1, lx0 = LEADER
        a1, a2, b1 = np.empty((k, nv)), np.empty((k, nv)), np.empty((k, nv))
        x0, coefficients = np.empty((k, nv, 2)), np.zeros((k, nv, 2))
        a1[:, 0], a2[:, 0], b1[:, 0] = la1, la2, lb1
        x0[:, 0] = lx0
        return a1, a2, b1, x0, coefficients

    def matches(self, trials: int = 24) -> bool:
        """Whether :meth:`draw` gives what ``scenario.sample`` gives (and leaves the generator
        in the same state), for ``trials`` seeds, also with only drawn (random) graphs."""
        scenarios = [self.scenario]
        if "random" in self.usable and len(self.usable) > 1:
            only = dataclasses.replace(self.cfg, topologies=("random",))
            scenarios.append(dataclasses.replace(self.scenario, randomization=only))
        for scenario in scenarios:
            draws = self if scenario is self.scenario else _RandomDraws(scenario, self.batch)
            for seed in range(trials):
                rng_a, rng_b = np.random.default_rng(seed), np.random.default_rng(seed)
                inst = scenario.sample(rng_a)
                arrays = draws.arrays(1)
                _, graph = draws.draw(rng_b, 0, arrays)
                graph = graph if isinstance(graph, CommunicationGraph) else graph()
                plant = inst.plant
                same = all(
                    np.array_equal(np.asarray(getattr(plant, k))[None], x)
                    for k, x in zip(("a1", "a2", "b1", "x0", "coefficients"), arrays)
                )
                if not (
                    same
                    and graph == inst.graph
                    and rng_a.bit_generator.state == rng_b.bit_generator.state
                ):
                    return False
        return True


_MATCHED: dict[Any, bool] = {}


def _loss_key(rng: np.random.Generator) -> np.uint64:
    """``rng.integers(0, 2**63, dtype=np.uint64, size=1)[0]``: the loss key the ParallelEnv
    draws at reset."""
    return rng.integers(0, 2**63, dtype=np.uint64, size=1)[0]


def _loss_key_raw(rng: np.random.Generator) -> np.uint64:
    """The same draw, 20 times cheaper: numpy's bounded uint64 sampler (Lemire's method) maps
    one raw 64-bit output ``x`` to ``x >> 1`` for the range ``[0, 2**63)``, with no rejection.
    Used only if :func:`_raw_keys_match` confirms it on this numpy."""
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


def _draws_match(draws: _RandomDraws) -> bool:
    """:meth:`_RandomDraws.matches`, once per scenario."""
    try:
        return _MATCHED[draws.scenario]
    except KeyError:
        result = _MATCHED[draws.scenario] = draws.matches()
    except TypeError:  # unhashable scenario
        result = draws.matches()
    return result


class PlatoonVectorEnv:
    """``num_envs`` platoons of ``N`` followers as one batched environment.

    Parameters
    ----------
    num_envs : int
        Number of platoons ``B``.
    scenario : str, ScenarioConfig or dict
        As :class:`~platoon_env.env.PlatoonParallelEnv`; every platoon must have the same
        number of followers (``random-size`` is rejected unless ``n_followers`` fixes it).
    config : EnvConfig, dict or None
        As the ParallelEnv.
    max_cycles : int or None
        Steps per episode (default ``config.max_cycles``).
    dtype : float64 or float32
        Precision of the simulation, rewards and tracking errors (observations are float32).
    autoreset_mode : AutoresetMode or str
        ``SAME_STEP`` (default), ``NEXT_STEP`` or ``DISABLED`` (see the module docs).
    **kwargs
        Fields of ``EnvConfig`` or scenario overrides, as the ParallelEnv.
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
        low, high = self.scenario.n_followers_range
        if low != high:
            raise ValueError(
                f"scenario {self.scenario.name!r} draws platoons of {low} to {high} followers, "
                "but a batch needs one size: fix it, e.g. "
                f"PlatoonVectorEnv({self.num_envs}, scenario={self.scenario.name!r}, "
                f"n_followers={high}), or step platoons of different sizes in separate envs"
            )
        if max_cycles is not None and (
            isinstance(max_cycles, bool) or not isinstance(max_cycles, int) or max_cycles < 1
        ):
            raise ValueError(f"max_cycles must be an integer >= 1, got {max_cycles!r}")
        self.max_cycles = self.config.max_cycles if max_cycles is None else max_cycles
        try:
            self.dtype = np.dtype(dtype)
        except TypeError:
            self.dtype = None
        if self.dtype not in (np.dtype(np.float64), np.dtype(np.float32)):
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
        self.n_agents = high
        self.possible_agents = [f"follower_{i}" for i in range(1, high + 1)]
        # Placeholder platoons until reset (a fixed scenario uses no random numbers; a
        # randomized one draws a single throw-away platoon, as the ParallelEnv does).
        first = self.scenario.sample(np.random.default_rng(0))
        self._batch = WidePlatoonBatch(
            self.scenario, self.config, [first] * self.num_envs, dtype=self.dtype
        )
        agent_space = self._batch.observation_space
        self.single_agent_observation_space = agent_space
        self.single_agent_action_space = spaces.Box(-1.0, 1.0, (1,), dtype=np.float32)
        n, b = self.n_agents, self.num_envs
        self.single_observation_space = spaces.Box(
            np.tile(agent_space.low, (n, 1)), np.tile(agent_space.high, (n, 1)), dtype=np.float32
        )
        self.single_action_space = spaces.Box(-1.0, 1.0, (n, 1), dtype=np.float32)
        self.layout = self._batch.layout
        self._draws = None
        if self.scenario.randomized and type(self.scenario) is ScenarioConfig:
            draws = _RandomDraws(self.scenario, self._batch)
            if _draws_match(draws):
                self._draws = draws
            else:  # scenarios.py draws differently now: stay exact, use its sample()
                warnings.warn(
                    "PlatoonVectorEnv: the fast per-platoon draws no longer match "
                    "ScenarioConfig.sample; using sample() (slower resets)",
                    RuntimeWarning,
                    stacklevel=2,
                )
        self._rngs: list[np.random.Generator] | None = None
        self.np_random_seeds: list[int | None] = [None] * b
        self._cycles = np.zeros(b, dtype=np.int64)
        self._ended = np.zeros(b, dtype=bool)  # ended, not reset yet (NEXT_STEP, DISABLED)
        self._needs_reset = True
        self._finals: dict[str, list] = {}  # reusable final_obs / final_info buffers
        self._u_max = float(self.config.u_max)
        self._obs_low = agent_space.low
        self._obs_high = agent_space.high

    @cached_property
    def observation_space(self) -> spaces.Box:
        """``Box`` of shape (B, N, obs_dim) (made on first use: its bounds take 8 obs_dim N B
        bytes)."""
        low = self.single_observation_space.low
        high = self.single_observation_space.high
        shape = (self.num_envs, *low.shape)
        return spaces.Box(
            np.broadcast_to(low, shape), np.broadcast_to(high, shape), dtype=np.float32
        )

    @cached_property
    def action_space(self) -> spaces.Box:
        """``Box(-1, 1)`` of shape (B, N, 1)."""
        return spaces.Box(-1.0, 1.0, (self.num_envs, self.n_agents, 1), dtype=np.float32)

    # -- episode ---------------------------------------------------------------------------------
    def reset(
        self,
        *,
        seed: int | Sequence[int | None] | None = None,
        options: dict[str, Any] | None = None,
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset every platoon (or those of ``options["reset_mask"]``).

        Parameters
        ----------
        seed : int, list of B ints (or None entries), or None
            ``s`` seeds platoon ``b`` with ``s + b``; ``None`` continues each platoon's
            generator (fresh entropy on the first reset).
        options : dict or None
            ``{"reset_mask": bool array (B,)}`` resets only those platoons (the others keep
            their state; their observation is returned unchanged).

        Returns
        -------
        obs : float32 ndarray, shape (B, N, obs_dim)
        infos : dict
            ``tracking_error`` (B, N, 2) and ``reset_mask`` (B,).
        """
        b = self.num_envs
        options = dict(options or {})
        mask = options.pop("reset_mask", None)
        if options:
            raise ValueError(f"unknown reset option(s) {sorted(options)}; valid: ['reset_mask']")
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
        if self._rngs is None:
            self._rngs = [None] * b  # type: ignore[list-item]
        index = np.flatnonzero(mask)
        for k in index.tolist():
            if seeds[k] is not None or self._rngs[k] is None:
                self._rngs[k], self.np_random_seeds[k] = seeding.np_random(seeds[k])
        self._reset_platoons(index)
        self._needs_reset = False
        obs = self._batch.observe()
        return obs, {"tracking_error": self._batch.tracking_error(), "reset_mask": mask.copy()}

    def _seed_list(self, seed: Any) -> list[int | None]:
        b = self.num_envs
        if seed is None:
            return [None] * b
        if isinstance(seed, (int, np.integer)) and not isinstance(seed, bool):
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
            if s is not None and (isinstance(s, bool) or not isinstance(s, (int, np.integer))):
                raise ValueError(f"seeds must be ints or None, got {s!r}")
        return [None if s is None else int(s) for s in seeds]

    def _reset_platoons(self, index: np.ndarray) -> None:
        """New episodes for platoons ``index``, drawn from their own generators."""
        if index.size == 0:
            return
        rngs = self._rngs
        keys = np.empty(index.size, dtype=np.uint64)
        key = _loss_key_raw if _raw_keys_match() else _loss_key
        randomized = self.scenario.randomized
        draws = self._draws
        if draws is not None:
            arrays = draws.arrays(index.size)
            tables, graphs = [], []
        instances = []
        for j, k in enumerate(index.tolist()):
            rng = rngs[k]
            # The draws of PlatoonParallelEnv.reset, in its order: the loss key, then the platoon.
            keys[j] = key(rng)
            if draws is not None:
                table, graph = draws.draw(rng, j, arrays)
                tables.append(table)
                graphs.append(graph)
            elif randomized:
                instances.append(self.scenario.sample(rng))
        if draws is not None:
            self._batch.load_rows(index, *arrays, tables, graphs, keys)
        elif randomized:
            self._batch.load(instances, index, keys)
        else:
            self._batch.reset(index, keys)
        self._cycles[index] = 0
        self._ended[index] = False

    def _inputs(self, actions: Any) -> np.ndarray:
        """Validate actions (B, N, 1) or (B, N) and return the clipped inputs (B, N)."""
        b, n = self.num_envs, self.n_agents
        a = actions if isinstance(actions, np.ndarray) else np.asarray(actions)
        if a.shape != (b, n, 1) and a.shape != (b, n):
            raise ValueError(
                f"actions must have shape ({b}, {n}, 1) (or ({b}, {n})), got {a.shape}"
            )
        if a.dtype.kind not in "fiu":
            raise ValueError(f"actions must be numeric, got dtype {a.dtype}")
        u = a.reshape(b, n).astype(self.dtype if self.dtype == np.float32 else np.float64)
        if not (u.max() <= 1.0 and u.min() >= -1.0):  # rare: out of range, or NaN/inf
            bad = ~np.isfinite(u)
            if bad.any():
                platoon, agent = np.argwhere(bad)[0]
                raise ValueError(
                    f"{int(bad.sum())} action(s) are not finite, e.g. platoon {platoon}, "
                    f"{self.possible_agents[agent]}: {u[platoon, agent]}; actions must be "
                    "finite numbers in [-1, 1]"
                )
            np.clip(u, -1.0, 1.0, out=u)
        u *= self._u_max
        return u

    def step(
        self, actions: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """Apply actions (B, N, 1) in [-1, 1] for one decision period.

        Returns
        -------
        obs : float32 ndarray, shape (B, N, obs_dim)
        rewards : ndarray, shape (B, N), ``dtype``
        terminations, truncations : bool ndarray, shape (B,)
        infos : dict
            ``applied_input`` (B, N): the clipped, scaled inputs; ``tracking_error``
            (B, N, 2): ``x_i - x_0`` of the returned observation's state; ``reset_mask`` (B,);
            with ``SAME_STEP``, when a platoon ended: ``final_obs``, ``_final_obs`` and
            ``final_info`` (``tracking_error``, ``_tracking_error``) (see the module docs).
        """
        if self._needs_reset:
            raise ResetNeeded("step() called before reset(); call reset() first")
        u = self._inputs(actions)
        mode = self.autoreset_mode
        pending = self._ended if mode is AutoresetMode.NEXT_STEP and self._ended.any() else None
        if mode is AutoresetMode.DISABLED and self._ended.any():
            raise ResetNeeded(
                f"platoon(s) {np.flatnonzero(self._ended).tolist()} ended; with autoreset_mode "
                "DISABLED reset them first: env.reset(options={'reset_mask': mask})"
            )
        batch = self._batch
        if pending is None:
            reward, terminated = batch.advance(u)
        else:
            with np.errstate(all="ignore"):  # ended platoons may hold inf/NaN: stepped, dropped
                reward, terminated = batch.advance(u)
        self._cycles += 1
        truncated = self._cycles >= self.max_cycles
        truncated &= ~terminated
        reset_mask = None
        if pending is not None:
            reset_mask = pending.copy()
            index = np.flatnonzero(reset_mask)
            self._reset_platoons(index)
            reward[index] = 0.0
            terminated[index] = False
            truncated[index] = False
        obs = batch.observe()
        any_terminated = terminated.any()
        if any_terminated:  # as the ParallelEnv: finite rewards, observations in their Box
            rows = np.flatnonzero(terminated)
            reward[rows] = np.clip(np.nan_to_num(reward[rows], nan=REWARD_FLOOR), REWARD_FLOOR, 0.0)
            obs[rows] = batch.clip_observation(obs[rows])
        ended = (terminated | truncated) if (any_terminated or truncated.any()) else None
        infos: dict[str, Any] = {"applied_input": u}
        if ended is not None and mode is AutoresetMode.SAME_STEP:
            index = np.flatnonzero(ended)
            final_obs = self._final_buffer("obs", obs.shape, obs.dtype, index)
            final_obs[index] = obs[index]
            final_error = self._final_buffer(
                "error", (self.num_envs, self.n_agents, 2), self.dtype, index
            )
            final_error[index] = batch.tracking_error(index)
            infos["final_obs"] = final_obs
            infos["_final_obs"] = ended
            infos["final_info"] = {"tracking_error": final_error, "_tracking_error": ended}
            self._reset_platoons(index)
            obs[index] = batch.observe(index)
            reset_mask = ended
        elif ended is not None:
            self._ended |= ended
        infos["tracking_error"] = batch.tracking_error()
        infos["reset_mask"] = (
            np.zeros(self.num_envs, dtype=bool) if reset_mask is None else reset_mask
        )
        return obs, reward, terminated, truncated, infos

    def _final_buffer(self, name: str, shape: tuple, dtype: Any, index: np.ndarray) -> np.ndarray:
        """A zero array for ``infos["final_obs"]`` / ``final_info``, rows ``index`` to be filled.

        Reuses one returned before if nobody holds it any more (CPython reference count: the
        pool's and the call's; a view or any other reference keeps it alive), zeroing the rows
        written then; a loop that keeps the last ``infos`` frees the one of two steps ago, so
        the pool holds up to three. Two fresh arrays of about 0.5 kB per platoon at every step
        with an auto-reset made glibc return and re-map the memory each time: some 600 page
        faults per step at B = 4096.
        """
        pool = self._finals.setdefault(name, [])
        for k, (buf, written) in enumerate(pool):
            if sys.getrefcount(buf) == 3:  # the pool's tuple, ``buf``, the argument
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
        """Reset a :class:`~baselines.policy.PlatoonPolicy` for platoons ``mask`` (all: None).

        Calls ``policy.reset_platoons(known, plant, index=..., seed=...)`` with this env's
        :attr:`known_parameters` (and :attr:`plant` for a privileged policy). Pass
        ``infos["reset_mask"]`` after every ``step`` so that a stateful policy starts afresh
        in the platoons that auto-reset. ``seed`` may be a list with one seed per reset
        platoon: each is then reset on its own with its seed (as B single-env runs would be).
        """
        known = self.known_parameters
        plant = self.plant if getattr(policy, "privileged", False) else None
        if mask is None:
            index = np.arange(self.num_envs)
        else:
            mask = np.asarray(mask)
            index = np.flatnonzero(mask) if mask.dtype == np.bool_ else mask.astype(np.intp)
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
        """What a controller may know, batched: ``b1`` (B, N), reference model (B,)."""
        return self._batch.known_parameters()

    @property
    def plant(self) -> PlantParameters:
        """True plants of the current episodes (leader at index 0), shapes (B, N+1) (a copy)."""
        plant = self._batch.integrator.plant
        return PlantParameters(
            *(np.array(getattr(plant, k), dtype=np.float64) for k in ("a1", "a2", "b1", "x0")),
            family=plant.family,
            coefficients=np.array(plant.coefficients, dtype=np.float64),
        )

    @property
    def graphs(self) -> list:
        """Communication graph of every platoon's current episode."""
        return list(self._batch.graphs)

    @property
    def time(self) -> np.ndarray:
        """Time since each platoon's reset [s], shape (B,)."""
        return self._batch.time

    @property
    def episode_steps(self) -> np.ndarray:
        """Steps since each platoon's reset, shape (B,)."""
        return self._cycles.copy()

    def vehicle_states(self) -> np.ndarray:
        """True states of every vehicle, leader at index 0, shape (B, N+1, 2)."""
        return self._batch.state

    def split_observation(self, obs: np.ndarray) -> dict[str, np.ndarray]:
        """Named parts of observations (see :mod:`platoon_env.observations`)."""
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
