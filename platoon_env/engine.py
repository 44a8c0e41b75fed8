"""The engine: `B` platoons stepped together, as arrays. It knows no env API.

[`PlatoonEngine`][platoon_env.engine.PlatoonEngine] is three parts and the cost around them:

* the **plant** ([`Plant`][platoon_env.dynamics.Plant]): the vehicles, integrated by fixed-step
  RK4 under inputs held over the control period;
* the **channel** ([`Channel`][platoon_env.channel.Channel]): the communication graph and the
  links, what every follower measures and receives, with the scenario's effects
  ([`platoon_env.effects`][platoon_env.effects]);
* the **observer** ([`Observer`][platoon_env.observations.Observer]): every follower's
  observation, written from the channel's measured signals by the field table of
  [`platoon_env.observations`][platoon_env.observations];

and the running cost and divergence, all as numpy calls over every vehicle of every platoon at
once. The batched env ([`PlatoonVectorEnv`][platoon_env.vector_env.PlatoonVectorEnv]) puts
episodes, seeding and auto-reset around it, and the PettingZoo `ParallelEnv` is a dict face over
that with `B = 1`: one engine for every env of the package.

Layout
------
Every per-vehicle quantity is one contiguous array over all vehicles of all platoons, in the
plant's order (followers first, platoon by platoon, then the `B` leaders), plus one trailing
zero that empty neighbour slots gather: `signals[0]` positions, `signals[1]` velocities,
`signals[2]` inputs (the leader's is `r`). A step makes a fixed number of numpy calls, each over
all `B N` followers, into preallocated buffers. The arithmetic is element-wise, so platoon `b`
of a batch follows exactly (bitwise) the trajectory it follows alone, whatever `B`.

Platoons of a batch may differ in size (`random-size`): every platoon has `N` (the scenario's
largest) follower entries, and those beyond its own size are padding (`active` false): at rest,
in no graph, zero observation, zero reward, never diverging.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from platoon_env.channel import Channel, SlotTable, slot_table
from platoon_env.config import EnvConfig
from platoon_env.dynamics import Plant, RK4Integrator
from platoon_env.effects import ActuatorLag, CommLoss
from platoon_env.graph import CommunicationGraph
from platoon_env.observations import ObservationLayout, Observer
from platoon_env.parameters import KnownParameters, PlantParameters
from platoon_env.reference import Reference, ReferenceRows
from platoon_env.scenarios import (
    MAX_PARAMETER,
    DrawnGraph,
    PlatoonDraws,
    ScenarioConfig,
    platoon_draws,
)

_max, _min = np.maximum.reduce, np.minimum.reduce  # without the wrappers of ndarray.max/min

KERNELS = ("auto", "stacked", "chunked")


def scenario_weight_bound(scenario: ScenarioConfig) -> float:
    """Largest edge weight a scenario can produce (drawn graphs have unit weights)."""
    if scenario.vehicles is None:
        return 1.0
    return max(1.0, float(scenario.fixed_graph().adjacency.max()))


class PlatoonEngine:
    """`B` platoons of (up to) `N` followers stepped together; see the module docs.

    Parameters
    ----------
    scenario : ScenarioConfig
        The vehicles (or their ranges), graph, reference, effects and observation slots.
    config : EnvConfig
        Control period, sub-steps, action repeat, reward weights, bounds.
    batch_size : int
        Platoons `B`. They start as copies of the scenario's first draw from a fixed generator;
        [`start`][platoon_env.engine.PlatoonEngine.start] puts others in.
    dtype : numpy dtype
        Floating type of the plant state (float64 default, float32 optional).
    kernel : {"auto", "stacked", "chunked"}
        `stacked`: the forms of small batches (the stacked RK4 kernel, the leaders integrated
        with their platoons, short-loop read-outs); `chunked`: those of large batches (the
        chunked kernel, one shared leader trajectory, long-loop read-outs); `auto` by size.
        Results do not depend on it (tested).
    share_leader : bool or None
        Read the leaders from one trajectory computed once (the platoons of a scenario share
        their leader) instead of integrating them; `None`: in the chunked form, unless the
        scenario draws its leaders' initial states or references (then each platoon's leader
        is integrated with it; `True` is a `ValueError` there). `False` lets
        [`load_instances`][platoon_env.engine.PlatoonEngine.load_instances] bring platoons of
        different leaders into a large batch.
    """

    def __init__(
        self,
        scenario: ScenarioConfig,
        config: EnvConfig,
        batch_size: int,
        dtype: np.dtype = np.float64,
        kernel: str = "auto",
        share_leader: bool | None = None,
    ):
        if kernel not in KERNELS:
            raise ValueError(f"kernel must be one of {KERNELS}, got {kernel!r}")
        self.scenario, self.config, self.kernel = scenario, config, kernel
        self.dtype = dt = np.dtype(dtype)
        self.layout = ObservationLayout(scenario.neighbor_slots)
        self.batch_size = b = int(batch_size)
        self.n_followers = n = scenario.max_followers
        self.draws: PlatoonDraws = platoon_draws(scenario)
        size = self._size = b * (n + 1)
        # Small batches cost numpy's per-call overhead, large ones arithmetic and memory: each
        # takes its own form of a few operations (same results; tested).
        self.small_batch = kernel == "stacked" or (
            kernel == "auto" and size <= RK4Integrator.STACKED_MAX
        )
        # A placeholder platoon in every row until start (a fixed scenario uses no random
        # numbers; a randomized one draws a single throw-away platoon).
        arrays = self.draws.arrays(1)
        first = np.random.default_rng(0)
        first_n, first_graph = self.draws.draw(first, 0, arrays)
        first_reference = self.draws.draw_start(first, 0, arrays, first_n)
        arrays = tuple(np.repeat(x, b, axis=0) for x in arrays)
        # Drawn references: every platoon's own profile, as rows over the batch.
        reference = scenario.reference
        if first_reference is not None:
            reference = scenario.reference.rows(b)
            reference.set_rows(np.arange(b), [first_reference] * b)
        self.reference = reference
        params = PlantParameters(*arrays[:4], self.draws.family, arrays[4])
        # (p, v, u) of every vehicle in the plant's order, and the trailing zero entry.
        self.signals = np.zeros((3, size + 1), dtype=dt)
        self._own = self.signals[:, : b * n].reshape(3, b, n)  # p, v, u of the followers
        lag = scenario.effect(ActuatorLag)
        if lag is not None:
            h = config.control_period / config.substeps
            if h > 2.0 * lag.min_tau:  # RK4 of du_a/dt = (u - u_a) / tau is stable for h < 2.8 tau
                raise ValueError(
                    f"actuator_lag {lag.tau} s needs an RK4 step <= 2 tau: control_period / "
                    f"substeps = {h:g} s; raise substeps to at least "
                    f"{int(np.ceil(config.control_period / (2.0 * lag.min_tau)))}"
                )
        stacked = self.small_batch and self.draws.family.name == "sin_tanh"
        if share_leader is None:
            share_leader = not self.small_batch and scenario.shared_leader
        elif share_leader and not scenario.shared_leader:
            raise ValueError(
                f"scenario {scenario.name!r} draws its leaders' initial states or references "
                "per episode: its platoons cannot share one leader trajectory (share_leader)"
            )
        self.plant = Plant(
            params,
            reference,
            config.control_period,
            config.substeps,
            dt,
            "stacked" if stacked else "chunked",
            self.signals,
            lag=None if lag is None else lag.min_tau,
            share_leader=bool(share_leader),
        )
        self.share_leader = self.plant.leader is not None
        self.channel = Channel(
            self.layout.slots,
            self.signals,
            self._own,
            self.plant.steps,
            scenario.effects,
            self.plant,
            config.action_repeat,
        )
        loss = scenario.effect(CommLoss)
        self.observer = self._make_observer(masked=loss is not None)
        self._tables: dict = {}
        # The running cost: -tau (w_p rho(e_p) + w_v rho(e_v) + w_u u^2) per period.
        tau = config.control_period
        self._w_pv = np.array([-tau * config.position_weight, -tau * config.velocity_weight], dt)
        self._w_pv = self._w_pv[:, None, None]
        # Constants as arrays of the operands' shapes: numpy combines two small arrays faster
        # than an array and a Python number (the same arithmetic).
        self._w_u = np.full((b, n), -tau * config.effort_weight, dtype=dt)
        s2 = None if config.error_scale is None else config.error_scale**2
        self._error_scale2 = None if s2 is None else np.full((2, b, n), s2, dtype=dt)
        if s2 is not None:  # rho(e) = e^2 s^2 / (s^2 + e^2): weights carry s^2
            self._w_pv = self._w_pv * s2
        self._sq = np.zeros((2, b, n), dtype=dt)
        self._sq_den = np.zeros((2, b, n), dtype=dt)
        self._sq_p, self._sq_v = self._sq
        self._bound = config.divergence_bound
        self._pv = self.signals[:2, :size]
        self._pv_padded = self.signals[:2]  # contiguous; its trailing zeros change no min or max
        self._own_t = self._own[:2].transpose(1, 2, 0)  # (B, N, 2)
        self._lead = self.signals[:, b * n : size]
        self._lead_t = self._lead[:2].T[:, None, :]  # (B, 1, 2)
        self._variable_size = scenario.n_followers_range[0] != n
        # States are observed as measured and received: within the bound plus the effects'
        # margins (noise, rounding) while the true states are within the bound.
        self.observation_low, self.observation_high = self.layout.bounds(
            state_bound=config.divergence_bound + self.channel.state_margin(),
            input_bound=config.u_max,
            reference_bound=reference.bound,
            weight_bound=scenario_weight_bound(scenario),
        )
        self.any_diverged = False
        table = self.graph_table(first_graph, first_n)
        self._set_graphs([table] * b, [first_graph] * b, np.arange(b))
        self._start_rows(None, None, self.effect_buffers(b))

    def _make_observer(self, masked: bool) -> Observer:
        """The observer of this engine's signals (`masked`: some input may be missing)."""
        constant = {"weight"} if masked else {"weight", "received"}
        return Observer(
            self.layout,
            self.channel.sources(),
            constant,
            inputs_masked=masked,
            overrides=self.channel.observed(),
        )

    # -- platoons --------------------------------------------------------------------------------
    def graph_table(self, graph: CommunicationGraph | DrawnGraph, n: int) -> SlotTable:
        """The [`SlotTable`][platoon_env.channel.SlotTable] of a graph, cached (named graphs by
        object, drawn ones by matrix: drawn graphs repeat, N = 6 has a few thousand)."""
        key = graph.key if isinstance(graph, DrawnGraph) else id(graph)
        hit = self._tables.get(key)
        if hit is not None and (isinstance(graph, DrawnGraph) or hit[0] is graph):
            return hit[1]
        if not isinstance(graph, DrawnGraph) and graph.n_followers != n:
            raise ValueError(f"graph {graph.name!r} has {graph.n_followers} followers, not {n}")
        table = slot_table(graph.adjacency, graph.communicated, self.layout.slots, self.n_followers)
        if len(self._tables) > 16384:  # drawn graphs: keep the cache bounded
            self._tables.clear()
        self._tables[key] = (graph, table)
        return table

    def _set_graphs(self, tables: list[SlotTable], graphs: list, index: np.ndarray) -> None:
        self.channel.set_graphs(tables, graphs, index)
        if not self.observer.inputs_masked and not self.channel.all_communicated:
            self.observer = self._make_observer(masked=True)  # a link that carries no input

    def effect_buffers(self, k: int) -> dict[str, np.ndarray]:
        """Buffers of the effects' per-episode draws for `k` platoons
        ([`draw_effects`][platoon_env.engine.PlatoonEngine.draw_effects])."""
        return self.channel.effect_buffers(k)

    def draw_effects(self, rng: np.random.Generator, row: int, draws: dict, size: int) -> None:
        """An episode's draws of the effects (delays and time constants drawn from ranges, the
        noise key), into row `row` of [`effect_buffers`][
        platoon_env.engine.PlatoonEngine.effect_buffers], from the platoon's generator (after
        its loss key and platoon). Nothing is drawn for an effect that is off or fixed."""
        self.channel.draw_effects(rng, row, draws, size)

    def start(
        self,
        index: np.ndarray,
        loss_keys: np.ndarray,
        draws: dict[str, np.ndarray],
        platoons: tuple | None = None,
        references: list[Reference] | None = None,
        initial_states: np.ndarray | None = None,
    ) -> None:
        """Start new episodes in platoons `index`: at their initial states, inputs zero.

        `platoons = (arrays, graphs, sizes)` replaces them first: `arrays = (a1, a2, b1, x0,
        coefficients)` of shapes (k, N+1) and (k, N+1, 2) as [`PlatoonDraws`][
        platoon_env.scenarios.PlatoonDraws] writes them (padded, valid: nothing is checked), a
        graph per platoon (or a drawn graph, made on first access of `graphs`), the followers of
        each. `loss_keys` (k,) and `draws` ([`draw_effects`][
        platoon_env.engine.PlatoonEngine.draw_effects]) are the episodes' draws; `references`
        the platoons' drawn reference profiles (scenarios with a drawn reference), as
        [`draw_start`][platoon_env.scenarios.PlatoonDraws.draw_start] returns them;
        `initial_states` (k, N+1, 2) new initial states of platoons that keep their vehicles
        and graph (fixed vehicles with drawn initial states).
        """
        index = np.asarray(index)
        if platoons is not None:
            arrays, graphs, sizes = platoons
            self.plant.set_rows(index, arrays)
            tables = [self.graph_table(g, k) for g, k in zip(graphs, sizes)]
            self._set_graphs(tables, graphs, index)
        if initial_states is not None:
            self.plant.set_initial_states(index, initial_states)
        if references is not None:
            self.plant.set_references(index, references)
        self._start_rows(index, loss_keys, draws)

    def _start_rows(self, index: np.ndarray | None, loss_keys: Any, draws: dict) -> None:
        sel = slice(None) if index is None else index
        self.plant.reset(index)
        self._own[2, sel] = 0.0
        self.channel.start(index, loss_keys, draws)
        self.observer.write_constants(index)

    def load_instances(
        self,
        index: np.ndarray,
        plants: list[PlantParameters],
        graphs: list,
        loss_keys: np.ndarray | None = None,
        references: list[Reference] | None = None,
    ) -> None:
        """[`start`][platoon_env.engine.PlatoonEngine.start] from validated plants and graphs
        (one per platoon in `index`), effects at their first draw's buffers; `references`:
        profiles of a drawn reference (e.g. [`PlatoonInstance.reference`][
        platoon_env.scenarios.PlatoonInstance])."""
        sizes = [p.n_followers for p in plants]
        if max(sizes) > self.n_followers:
            raise ValueError(f"platoons of at most {self.n_followers} followers, got {max(sizes)}")
        arrays = self.draws.arrays(len(plants))
        for row, plant in enumerate(plants):
            if plant.family is not self.draws.family:
                raise ValueError("a batch of platoons must share one uncertainty family")
            for out, k in zip(arrays, ("a1", "a2", "b1", "x0", "coefficients")):
                out[row, : plant.n_followers + 1] = getattr(plant, k)
        if loss_keys is None:
            loss_keys = np.zeros(len(plants), dtype=np.uint64)
        draws = self.effect_buffers(len(plants))
        self.start(index, loss_keys, draws, (arrays, graphs, sizes), references)

    # -- hot path --------------------------------------------------------------------------------
    def advance(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Hold inputs `u` (B, N) [physical units] for `action_repeat` control periods.

        Returns
        -------
        reward : ndarray, shape (B, N), new
            `-sum over periods of tau (w_p rho(e_p) + w_v rho(e_v) + w_u u^2)` (`e` at the end
            of each period, `rho` [`EnvConfig.error_cost`][platoon_env.config.EnvConfig]).
        diverged : bool ndarray, shape (B,)
            [`diverged`][platoon_env.engine.PlatoonEngine.diverged] after the step
            (`any_diverged` tells whether any is true).
        """
        effort = np.multiply(u, u)
        effort *= self._w_u
        self._own[2] = u
        reward = None
        mul, add = np.multiply, np.add
        channel, plant = self.channel, self.plant
        e, sq, sq_p, sq_v, w_pv = channel.e, self._sq, self._sq_p, self._sq_v, self._w_pv
        s2 = self._error_scale2
        for _ in range(self.config.action_repeat):
            plant.step(u)
            channel.refresh()
            channel.end_period()
            mul(e, e, out=sq)
            if s2 is not None:
                den = add(sq, s2, out=self._sq_den)
                np.divide(sq, den, out=sq)
            mul(sq, w_pv, out=sq)
            period = add(sq_p, sq_v)
            add(period, effort, out=period)
            if reward is None:
                reward = period
            else:
                add(reward, period, out=reward)
        channel.end_step()
        return reward, self.diverged()

    def diverged(self) -> np.ndarray:
        """Platoons with a state beyond `divergence_bound` or not finite, shape (B,)."""
        bound = self._bound
        out = np.zeros(self.batch_size, dtype=bool)
        # One pass over the batch decides whether any platoon needs a look (NaN fails <=).
        padded = self._pv_padded
        if _max(padded, axis=None) <= bound and -_min(padded, axis=None) <= bound:
            self.any_diverged = False
            return out
        self.any_diverged = True
        b, n = self.batch_size, self.n_followers
        bad = np.flatnonzero(~(np.abs(self._pv) <= bound).all(axis=0))  # the offending entries
        out[np.where(bad < b * n, bad // n, bad - b * n)] = True
        return out

    def observe(self, rows: np.ndarray | None = None) -> np.ndarray:
        """Every follower's observation, shape (B, N, obs_dim) (or `(len(rows), N, obs_dim)`),
        float32, C-contiguous and new at every call. Unclipped: project the rows of diverged
        platoons into the observation bounds with [`clip_observation`][
        platoon_env.engine.PlatoonEngine.clip_observation]."""
        self.channel.measure(rows)
        if rows is None:
            return self.observer.observe()
        return self.observer.observe_rows(rows)

    def clip_observation(self, obs: np.ndarray) -> np.ndarray:
        """Project observations into their bounds, NaN to 0 (in place)."""
        return np.clip(
            np.nan_to_num(obs, copy=False), self.observation_low, self.observation_high, out=obs
        )

    # -- read-outs -------------------------------------------------------------------------------
    @property
    def graphs(self) -> list[CommunicationGraph]:
        """The graph of every platoon (drawn graphs are made on first access)."""
        graphs = self.channel.graphs
        for k, g in enumerate(graphs):
            if isinstance(g, DrawnGraph):
                graphs[k] = g()
        return graphs

    @property
    def active(self) -> np.ndarray:
        """Which followers exist in each platoon, (B, N) (a view)."""
        return self.channel.active

    @property
    def n_active(self) -> np.ndarray:
        """Followers of each platoon's episode, (B,) (a view)."""
        return self.channel.n_active

    def known_parameters(self) -> KnownParameters:
        """Controller-known quantities of every platoon (shapes (B, N) and (B,))."""
        plant = self.plant.parameters
        return KnownParameters(
            np.array(plant.b1[:, 1:], dtype=np.float64),
            np.array(plant.a1[:, 0], dtype=np.float64),
            np.array(plant.a2[:, 0], dtype=np.float64),
            np.array(plant.b1[:, 0], dtype=np.float64),
            self.config.control_period,
            self.config.u_max,
            self.layout,
            self.active.copy(),
        )

    @property
    def degree(self) -> np.ndarray:
        """In-degree `d_i` (sum of the link weights, leader included) of every follower,
        shape (B, N), float64 (0 for the padding of smaller platoons)."""
        return self.channel.degree.astype(np.float64)

    def sync_error(self) -> np.ndarray:
        """True `e_i = sum_j a_ij (x_i - x_j)` of every follower, shape (B, N, 2) (a copy)."""
        return np.moveaxis(self.channel.e, 0, -1).copy()

    @property
    def state(self) -> np.ndarray:
        """States of every vehicle, leader at index 0, shape (B, N+1, 2) (a copy)."""
        return self.plant.state

    @property
    def last_input(self) -> np.ndarray:
        """Inputs applied over the last control period, shape (B, N) (a copy)."""
        return self._own[2].copy()

    @property
    def time(self) -> np.ndarray:
        """Time since reset [s] of every platoon, shape (B,)."""
        return self.plant.time

    def reference_profile(self, b: int) -> Reference:
        """The `r(t)` platoon `b`'s leader follows in its episode (the scenario's own when it
        is not drawn)."""
        if isinstance(self.reference, ReferenceRows):
            return self.reference.profile(b)
        return self.reference

    def tracking_error(self, rows: np.ndarray | None = None) -> np.ndarray:
        """`x_i - x_0` of every follower (or of `rows`), shape (B, N, 2); zero for the padding
        of smaller platoons."""
        n = self.n_followers
        if rows is None and self.small_batch:  # one call; its inner loops are short
            out = np.empty((self.batch_size, n, 2), dtype=self.dtype)
            np.subtract(self._own_t, self._lead_t, out=out)
        else:  # long 1-D loops: each leader repeated per follower, strided outputs
            sel = slice(None) if rows is None else rows
            own_p, own_v = self._own[0, sel], self._own[1, sel]
            out = np.empty((own_p.shape[0], n, 2), dtype=self.dtype)
            flat = out.reshape(-1, 2)
            np.subtract(own_p.reshape(-1), np.repeat(self._lead[0, sel], n), out=flat[:, 0])
            np.subtract(own_v.reshape(-1), np.repeat(self._lead[1, sel], n), out=flat[:, 1])
        if self._variable_size:
            sel = slice(None) if rows is None else rows
            np.copyto(out, 0.0, where=~self.active[sel, :, None])
        return out

    # -- episode state ---------------------------------------------------------------------------
    def state_dict(self) -> dict[str, np.ndarray]:
        """Every platoon's mid-episode state as numeric arrays (a copy): plants, graphs, the
        plant state, the step counters, the loss keys and flags of the period, and the state
        of the effects. [`load_state_dict`][platoon_env.engine.PlatoonEngine.load_state_dict]
        continues the episodes bitwise."""
        plant = self.plant.parameters
        b, n = self.batch_size, self.n_followers
        adjacency = np.zeros((b, n + 1, n + 1))
        communicated = np.zeros((b, n + 1, n + 1), dtype=bool)
        for k, graph in enumerate(self.graphs):
            size = graph.n_followers + 1
            adjacency[k, :size, :size] = graph.adjacency
            communicated[k, :size, :size] = graph.communicated
        state = {
            "a1": plant.a1,
            "a2": plant.a2,
            "b1": plant.b1,
            "x0": plant.x0,
            "coefficients": plant.coefficients,
            "adjacency": adjacency,
            "communicated": communicated,
            "sizes": self.n_active,
            "signals": self.signals,
            "steps": self.plant.steps,
            **self.channel.state(),
        }
        if isinstance(self.reference, ReferenceRows):
            state.update(self.reference.state())
        return {k: np.array(v) for k, v in state.items()}

    def load_state_dict(self, state: dict[str, np.ndarray], graph_names: list[str]) -> None:
        """Put every platoon in a state of [`state_dict`][
        platoon_env.engine.PlatoonEngine.state_dict] (checked: keys, shapes, dtypes, ranges;
        graphs rebuilt from their matrices and validated). `graph_names`: one per platoon."""
        expected = self.state_dict()
        if set(state) != set(expected):
            raise ValueError(
                f"engine state has keys {sorted(state)}, this env needs {sorted(expected)}"
            )
        for key, mine in expected.items():
            value = state[key]
            if not isinstance(value, np.ndarray) or (value.shape, value.dtype) != (
                mine.shape,
                mine.dtype,
            ):
                got = (
                    (value.shape, str(value.dtype))
                    if isinstance(value, np.ndarray)
                    else type(value).__name__
                )
                raise ValueError(
                    f"engine state {key!r} must be an array of shape {mine.shape} and dtype "
                    f"{mine.dtype}, got {got}"
                )
        if len(graph_names) != self.batch_size:
            raise ValueError(f"got {len(graph_names)} graph names for {self.batch_size} platoons")
        sizes = state["sizes"]
        if not ((sizes >= 1) & (sizes <= self.n_followers)).all():
            raise ValueError(f"engine state 'sizes' must be in [1, {self.n_followers}]")
        for k in ("a1", "a2", "b1", "x0", "coefficients"):
            if not (np.abs(state[k]) <= MAX_PARAMETER).all():
                raise ValueError(f"engine state {k!r} must be finite, within +-{MAX_PARAMETER:g}")
        if not (state["b1"] > 0).all():
            raise ValueError("engine state 'b1' must be > 0")
        graphs = [
            CommunicationGraph(
                state["adjacency"][k, : m + 1, : m + 1],
                state["communicated"][k, : m + 1, : m + 1],
                name=str(name),
            )
            for k, (m, name) in enumerate(zip(sizes.tolist(), graph_names))
        ]
        arrays = tuple(state[k] for k in ("a1", "a2", "b1", "x0", "coefficients"))
        index = np.arange(self.batch_size)
        if isinstance(self.reference, ReferenceRows):
            self.reference.load_state(state)
            self.plant.references_changed(index)
        self.start(index, state["loss_keys"], self.effect_buffers(self.batch_size),
                   (arrays, graphs, sizes.tolist()))  # fmt: skip
        self.signals[...] = state["signals"]
        self.plant.steps[...] = state["steps"]
        self.channel.load_state(state)
        self.channel.refresh()

    def __reduce__(self) -> tuple:
        # rebuilt and put in its state: the views between its parts do not survive pickling
        graph_names = [g.name for g in self.graphs]
        args = (
            self.scenario,
            self.config,
            self.batch_size,
            self.dtype,
            self.kernel,
            self.share_leader,
        )
        return (_rebuild_engine, (args, self.state_dict(), graph_names))


def _rebuild_engine(args: tuple, state: dict, graph_names: list[str]) -> PlatoonEngine:
    engine = PlatoonEngine(*args)
    engine.load_state_dict(state, graph_names)
    return engine
