"""The engine: ``B`` platoons stepped together, as arrays. It knows no env API.

:class:`PlatoonEngine` integrates the plant (:mod:`platoon_env.dynamics`), gathers every
follower's local observation (layout: :mod:`platoon_env.observations`), computes the running
cost and detects divergence, all as numpy calls over every vehicle of every platoon at once.
The batched env (:class:`platoon_env.vector_env.PlatoonVectorEnv`) puts episodes, seeding and
auto-reset around it, and the PettingZoo ``ParallelEnv`` is a dict face over that with ``B = 1``:
one engine for every env of the package.

Layout
------
Every per-vehicle quantity is one contiguous array over all vehicles of all platoons, in the
integrator's order (followers first, platoon by platoon, then the ``B`` leaders), plus one
trailing zero that empty neighbour slots gather: ``signals[0]`` positions, ``signals[1]``
velocities, ``signals[2]`` inputs (the leader's is ``r``). A step makes a fixed number of numpy
calls, each over all ``B N`` followers, into preallocated buffers:

* the plant is stepped by :class:`~platoon_env.dynamics.RK4Integrator` in place;
* the neighbours of every follower are gathered with one ``take`` of ``(p, v, u)`` per slot
  (slot-major: ``D`` follower slots, then the leader slot);
* the observation is assembled in a column-major ``(obs_dim, B, N)`` buffer, a few columns per
  call, then transposed into a C-contiguous ``(B, N, obs_dim)`` array in one copy;
* divergence is one min/max over the whole batch, and per platoon only when that finds a state
  beyond the bound.

The arithmetic is element-wise, so platoon ``b`` of a batch follows exactly (bitwise) the
trajectory it follows alone, whatever ``B``.

Platoons of a batch may differ in size (``random-size``): every platoon has ``N`` (the scenario's
largest) follower entries, and those beyond its own size are padding (:attr:`active` false): at
rest, in no graph, zero observation, zero reward, never diverging.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from platoon_env.config import EnvConfig
from platoon_env.dynamics import LeaderTrajectory, RK4Integrator
from platoon_env.graph import CommunicationGraph
from platoon_env.observations import (
    LEADER_P,
    LEADER_WEIGHT,
    OWN,
    OWN_P,
    SLOT,
    SLOT_INPUT,
    SLOT_P,
    SLOT_RECEIVED,
    SLOT_WEIGHT,
    SYNC_P,
    ObservationLayout,
    slot_entry,
)
from platoon_env.parameters import KnownParameters, PlantParameters
from platoon_env.scenarios import (
    MAX_PARAMETER,
    DrawnGraph,
    PlatoonDraws,
    ScenarioConfig,
    platoon_draws,
)

_max, _min = np.maximum.reduce, np.minimum.reduce  # without the wrappers of ndarray.max/min
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)


def splitmix64(z: np.ndarray, tmp: np.ndarray | None = None) -> np.ndarray:
    """SplitMix64, a counter-based hash uint64 -> uint64, of ``z`` in place (``tmp``: scratch of
    its shape). Random numbers that depend only on (key, period, link), for any batch."""
    if tmp is None:
        tmp = np.empty_like(z)
    with np.errstate(over="ignore"):
        np.add(z, _GOLDEN, out=z)
        np.right_shift(z, np.uint64(30), out=tmp)
        np.bitwise_xor(z, tmp, out=z)
        np.multiply(z, _MIX1, out=z)
        np.right_shift(z, np.uint64(27), out=tmp)
        np.bitwise_xor(z, tmp, out=z)
        np.multiply(z, _MIX2, out=z)
        np.right_shift(z, np.uint64(31), out=tmp)
        np.bitwise_xor(z, tmp, out=z)
    return z


def _lowbias32(x: np.ndarray) -> np.ndarray:
    """A 32-bit integer hash (C. Wellons' lowbias32), in place: counter-based noise."""
    x ^= x >> np.uint32(16)
    x *= np.uint32(0x7FEB352D)
    x ^= x >> np.uint32(15)
    x *= np.uint32(0x846CA68B)
    x ^= x >> np.uint32(16)
    return x


def scenario_weight_bound(scenario: ScenarioConfig) -> float:
    """Largest edge weight a scenario can produce (drawn graphs have unit weights)."""
    if scenario.vehicles is None:
        return 1.0
    return max(1.0, float(scenario.fixed_graph().adjacency.max()))


@dataclass(frozen=True, eq=False)
class SlotTable:
    """A graph as the engine's slot tables, for platoons of ``n`` followers padded to ``N``.

    ``local`` (D+1, N): node of each slot (-1 empty, 0 the leader, j a follower), the ``D``
    follower slots in increasing sender index, then the leader slot; ``weight`` (D+1, N);
    ``communicated`` (D, N); ``degree`` (N,); ``leader_weight`` (N,); ``unit``: every weight 0 or
    1; ``all_communicated``: every follower link carries its input.
    """

    n: int
    local: np.ndarray
    weight: np.ndarray
    communicated: np.ndarray
    degree: np.ndarray
    leader_weight: np.ndarray
    unit: bool
    all_communicated: bool


def slot_table(
    adjacency: np.ndarray, communicated: np.ndarray | bool, slots: int, n_max: int
) -> SlotTable:
    """The :class:`SlotTable` of a (valid) graph from its matrices.

    The follower slots are :meth:`CommunicationGraph.neighbor_table`'s (in-neighbours in
    increasing index), vectorized.
    """
    a = np.asarray(adjacency, dtype=float)
    n, d = a.shape[0] - 1, slots
    f = a[1:, 1:]
    mask = f != 0
    if d < n and mask.sum(axis=1).max() > d:
        raise ValueError(
            f"a graph has a follower with {int(mask.sum(axis=1).max())} follower "
            f"in-neighbours but only {d} observation slot(s); raise max_in_degree"
        )
    order = np.argsort(~mask, axis=1, kind="stable")[:, :d]  # senders first, in order
    rows = np.arange(n)[:, None]
    valid = mask[rows, order]
    if order.shape[1] < d:  # more slots than followers
        order = np.concatenate([order, np.zeros((n, d - order.shape[1]), np.intp)], axis=1)
        valid = np.concatenate([valid, np.zeros((n, d - valid.shape[1]), bool)], axis=1)
    nbr = np.where(valid, order + 1, 0)
    weight = np.where(valid, f[rows, order], 0.0)
    comm = np.broadcast_to(np.asarray(communicated, dtype=bool), a.shape)
    comm = valid & comm[1:, 1:][rows, order]
    leader_weight = a[1:, 0].copy()
    local = np.concatenate(
        [np.where(weight > 0, nbr, -1), np.where(leader_weight > 0, 0, -1)[:, None]], axis=1
    )
    all_weights = np.concatenate([weight, leader_weight[:, None]], axis=1)
    unit = bool(((all_weights == 0.0) | (all_weights == 1.0)).all())
    all_comm = bool((comm | ~(weight > 0)).all())
    degree = all_weights.sum(axis=1)
    pad = n_max - n  # followers beyond the platoon's size: in no slot, weight 0
    if pad:
        local = np.concatenate([local, np.full((pad, d + 1), -1)])
        all_weights = np.concatenate([all_weights, np.zeros((pad, d + 1))])
        comm = np.concatenate([comm, np.zeros((pad, d), bool)])
        degree = np.concatenate([degree, np.zeros(pad)])
        leader_weight = np.concatenate([leader_weight, np.zeros(pad)])
    return SlotTable(n, local.T, all_weights.T, comm.T, degree, leader_weight, unit, all_comm)


class PlatoonEngine:
    """``B`` platoons of (up to) ``N`` followers stepped together; see the module docs.

    Parameters
    ----------
    scenario : ScenarioConfig
        The reference, the observation slots, the communication-loss probability, the largest
        platoon ``N``.
    config : EnvConfig
        Control period, sub-steps, action repeat, reward weights, bounds.
    batch_size : int
        Platoons ``B``. They start as copies of the scenario's first draw from a fixed
        generator; :meth:`load` puts others in.
    dtype : numpy dtype
        Floating type of the plant state (float64 default, float32 optional).
    kernel : {"auto", "stacked", "chunked"}
        ``stacked``: the forms of small batches (the stacked RK4 kernel, the leaders integrated
        with their platoons, short-loop read-outs); ``chunked``: those of large batches (the
        chunked kernel, one shared leader trajectory, long-loop read-outs); ``auto`` by size.
        Results do not depend on it (tested).
    """

    def __init__(
        self,
        scenario: ScenarioConfig,
        config: EnvConfig,
        batch_size: int,
        dtype: np.dtype = np.float64,
        kernel: str = "auto",
    ):
        self.scenario = scenario
        self.config = config
        self.dtype = dt = np.dtype(dtype)
        self.layout = ObservationLayout(scenario.neighbor_slots)
        self.batch_size = b = int(batch_size)
        self.n_followers = n = scenario.max_followers
        self.draws: PlatoonDraws = platoon_draws(scenario)
        d = self.layout.slots
        self.loss_prob = float(scenario.comm_loss_prob)
        self._constant_r = scenario.reference.is_constant
        # A placeholder platoon in every row until load (a fixed scenario uses no random
        # numbers; a randomized one draws a single throw-away platoon).
        arrays = self.draws.arrays(1)
        first_n, first_graph = self.draws.draw(np.random.default_rng(0), 0, arrays)
        arrays = tuple(np.repeat(x, b, axis=0) for x in arrays)
        plant = PlantParameters(*arrays[:4], self.draws.family, arrays[4])
        size = b * (n + 1)
        if kernel not in ("auto", "stacked", "chunked"):
            raise ValueError(f"kernel must be 'auto', 'stacked' or 'chunked', got {kernel!r}")
        # Small batches cost numpy's per-call overhead, large ones arithmetic and memory: each
        # takes its own form of a few operations (same results; tested).
        self.small_batch = kernel == "stacked" or (
            kernel == "auto" and size <= RK4Integrator.STACKED_MAX
        )
        stacked = self.small_batch and self.draws.family.name == "sin_tanh"
        self.integrator = RK4Integrator(
            plant,
            scenario.reference,
            config.control_period,
            config.substeps,
            dt,
            "stacked" if stacked else "chunked",
        )
        self._size = size
        # (p, v, u) of every vehicle in the integrator's order, and the trailing zero entry.
        self.signals = np.zeros((3, size + 1), dtype=dt)
        self.integrator.bind_state(self.signals[:2, :size])
        # Graph tables, slot-major (D follower slots, then the leader slot).
        self._gather = np.full((d + 1, b, n), size, dtype=np.intp)
        self._local = np.full((d + 1, b, n), -1, dtype=np.intp)  # node per slot, -1 empty
        self._weight = np.zeros((d + 1, b, n), dtype=dt)
        self._degree = np.zeros((b, n), dtype=dt)
        self._comm = np.zeros((d, b, n), dtype=bool)
        self._unit = np.zeros(b, dtype=bool)  # platoons whose weights are all 0 or 1
        self._comm_ok = np.zeros(b, dtype=bool)  # platoons whose follower links all carry u
        self.n_active = np.full(b, n, dtype=np.int64)
        self.active = np.ones((b, n), dtype=bool)
        self._variable_size = scenario.n_followers_range[0] != n
        # Gathered neighbours (p, v, u) per slot, and the synchronization error (e_p, e_v).
        self._nb = np.zeros((3, d + 1, b, n), dtype=dt)
        self._e = np.zeros((2, b, n), dtype=dt)
        self._sq = np.zeros((2, b, n), dtype=dt)
        # Column-major observation; constant columns (weights, link flags) are written by load.
        self._cols = np.zeros((self.layout.size, b, n), dtype=np.float32)
        self.loss_keys = np.zeros(b, dtype=np.uint64)
        self.received = np.zeros((d, b, n), dtype=bool)
        self._received_f = np.zeros((d, b, n), dtype=dt)
        if self.loss_prob > 0.0:
            link = np.arange(n * d, dtype=np.uint64).reshape(n, d).T  # link i D + k, slot-major
            self._link = link[:, None, :]
            self._loss_mult = np.full((1, b, 1), n * d + 1, dtype=np.uint64)
            self._hash = np.zeros((d, b, n), dtype=np.uint64)
            self._hash_tmp = np.zeros((d, b, n), dtype=np.uint64)
            self._uniform = np.zeros((d, b, n), dtype=np.float64)
        self._graphs: list = [None] * b
        self._tables: dict = {}
        tau = config.control_period
        self._w_pv = np.array([-tau * config.position_weight, -tau * config.velocity_weight], dt)
        self._w_pv = self._w_pv[:, None, None]
        self._w_u = -tau * config.effort_weight
        self._error_scale2 = None if config.error_scale is None else config.error_scale**2
        if self._error_scale2 is not None:  # rho(e) = e^2 s^2 / (s^2 + e^2): weights carry s^2
            self._w_pv = self._w_pv * self._error_scale2
            self._sq_den = np.zeros_like(self._sq)
        self._bound = config.divergence_bound
        self.observation_low, self.observation_high = self.layout.bounds(
            state_bound=config.divergence_bound,
            input_bound=config.u_max,
            reference_bound=scenario.reference.bound,
            weight_bound=scenario_weight_bound(scenario),
        )
        self._leader: LeaderTrajectory | None = None
        self.any_diverged = False
        self._setup_realism()
        self._views()
        self._setup_leaders()
        if self._constant_r:
            self._lead[2] = scenario.reference.value
        table = self.graph_table(first_graph, first_n)
        self._set_graphs([table] * b, [first_graph] * b, np.arange(b))
        self.reset()

    # -- set-up ----------------------------------------------------------------------------------
    def _views(self) -> None:
        """Views into the persistent buffers, made once (slicing costs as much as arithmetic on
        arrays this small); rebuilt after unpickling, since views do not survive it."""
        b, n, size = self.batch_size, self.n_followers, self._size
        sig = self.signals
        self._own = sig[:, : b * n].reshape(3, b, n)  # p, v, u of the followers
        self._own_pv = self._own[:2]
        self._own_u = self._own[2]
        self._lead = sig[:, b * n : size]  # p, v, r of the leaders
        self._pv = sig[:2, :size]
        self._pv_padded = sig[:2]  # contiguous; its trailing zeros change no min or max
        self._sq_p, self._sq_v = self._sq
        self._own_t = self._own_pv.transpose(1, 2, 0)  # (B, N, 2)
        self._lead_t = self._lead[:2].T[:, None, :]  # (B, 1, 2)
        cols, nb, d = self._cols, self._nb, self.layout.slots
        self._obs_copies = (
            [
                (cols[OWN_P : OWN_P + 3], self._own),  # p, v, u
                (cols[SYNC_P : SYNC_P + 2], self._e),
                (cols[LEADER_P : LEADER_P + 3], nb[:, d]),  # p0, v0, r
            ]
            + [
                (cols[slot_entry(k, SLOT_P) : slot_entry(k, SLOT_P) + 2], nb[:2, k])
                for k in range(d)
            ]
        )
        self._obs_inputs = [
            (cols[slot_entry(k, SLOT_RECEIVED)], cols[slot_entry(k, SLOT_INPUT)], nb[2, k])
            for k in range(d)
        ]
        self._obs_t = cols.transpose(1, 2, 0)

    def graph_table(self, graph: CommunicationGraph | DrawnGraph, n: int) -> SlotTable:
        """The :class:`SlotTable` of a graph, cached (named graphs by object, drawn ones by
        matrix: drawn graphs repeat, N = 6 has a few thousand)."""
        key = graph.key if isinstance(graph, DrawnGraph) else id(graph)
        hit = self._tables.get(key)
        if hit is not None and (isinstance(graph, DrawnGraph) or hit[0] is graph):
            return hit[1]
        if isinstance(graph, DrawnGraph):
            adjacency, communicated = graph.adjacency, graph.communicated
        else:
            if graph.n_followers != n:
                raise ValueError(f"graph {graph.name!r} has {graph.n_followers} followers, not {n}")
            adjacency, communicated = graph.adjacency, graph.communicated
        table = slot_table(adjacency, communicated, self.layout.slots, self.n_followers)
        if len(self._tables) > 16384:  # drawn graphs: keep the cache bounded
            self._tables.clear()
        self._tables[key] = (graph, table)
        return table

    def _set_graphs(self, tables: list[SlotTable], graphs: list, index: np.ndarray) -> None:
        b, n = self.batch_size, self.n_followers
        index = np.asarray(index)
        local = np.stack([t.local for t in tables], axis=1)  # (D+1, k, N)
        rows = index[None, :, None]
        self._local[:, index] = local
        self._gather[:, index] = np.where(
            local > 0, rows * n + local - 1, np.where(local == 0, b * n + rows, self._size)
        )
        self._weight[:, index] = np.stack([t.weight for t in tables], axis=1)
        self._degree[index] = np.stack([t.degree for t in tables])
        comm = np.stack([t.communicated for t in tables], axis=1)
        self._comm[:, index] = comm
        cols = self._cols
        cols[LEADER_WEIGHT, index] = np.stack([t.leader_weight for t in tables])
        for k in range(self.layout.slots):
            cols[OWN + SLOT * k + SLOT_WEIGHT, index] = self._weight[k, index]
            cols[OWN + SLOT * k + SLOT_RECEIVED, index] = comm[k]
        for j, graph in zip(index.tolist(), graphs):
            self._graphs[j] = graph
        sizes = np.array([t.n for t in tables])
        self.n_active[index] = sizes
        self.active[index] = np.arange(n) < sizes[:, None]
        if self.loss_prob > 0.0:
            self._loss_mult[0, index, 0] = sizes * self.layout.slots + 1
        self._unit[index] = [t.unit for t in tables]
        self._comm_ok[index] = [t.all_communicated for t in tables]
        self._all_unit = bool(self._unit.all())
        self._all_communicated = bool(self._comm_ok.all())

    def _setup_leaders(self) -> None:
        """Take the leaders out of the integration when every platoon has the same leader and
        the batch is integrated by the chunked kernel (large batches)."""
        plant, integ = self.integrator.plant, self.integrator
        shared = not self.small_batch and all(
            (x == x[0]).all()
            for x in (
                plant.a1[:, 0],
                plant.a2[:, 0],
                plant.b1[:, 0],
                plant.x0[:, 0, 0],
                plant.x0[:, 0, 1],
            )
        )
        if shared:
            self._leader = LeaderTrajectory(
                plant,
                integ.reference,
                integ.control_period,
                integ.substeps,
                self.dtype,
                with_forcing=integ._forcing is not None,
            )
            integ.set_inplace_range(self.batch_size * self.n_followers)
        else:
            self._leader = None
            if not self.small_batch:
                integ.set_inplace_range(None)

    def load(
        self,
        index: np.ndarray,
        arrays: tuple[np.ndarray, ...],
        graphs: list,
        sizes: list[int],
        loss_keys: np.ndarray,
    ) -> None:
        """Replace platoons ``index`` and put them at their initial state.

        ``arrays`` = ``(a1, a2, b1, x0, coefficients)`` of shapes (k, N+1) and (k, N+1, 2), as
        :class:`~platoon_env.scenarios.PlatoonDraws` writes them (padded, valid: nothing is
        checked); ``graphs`` one per platoon (a graph, or a drawn graph made on first access of
        :attr:`graphs`); ``sizes`` the followers of each.
        """
        index = np.asarray(index)
        a1, a2, b1, x0, _ = arrays
        self.integrator.set_rows(index, *arrays)
        leader = self._leader
        if leader is not None:
            key = leader.key
            same = all(
                (np.asarray(x, dtype=self.dtype) == k).all()
                for x, k in zip((a1[:, 0], a2[:, 0], b1[:, 0], x0[:, 0, 0], x0[:, 0, 1]), key)
            )
            if not same or leader.with_forcing != (self.integrator._forcing is not None):
                self._setup_leaders()
        tables = [self.graph_table(g, k) for g, k in zip(graphs, sizes)]
        self._set_graphs(tables, graphs, index)
        self.reset(index, loss_keys)

    def load_instances(
        self,
        index: np.ndarray,
        plants: list[PlantParameters],
        graphs: list,
        loss_keys: np.ndarray | None = None,
    ) -> None:
        """:meth:`load` from validated plants and graphs (one per platoon in ``index``)."""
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
        self.load(index, arrays, graphs, sizes, loss_keys)

    def reset(self, index: np.ndarray | None = None, loss_keys: np.ndarray | None = None) -> None:
        """Put platoons (all, or ``index``) at their initial state, inputs zero."""
        sel = slice(None) if index is None else index
        self.integrator.reset(index)
        self._own_u[sel] = 0.0
        self.received[:, sel] = self._comm[:, sel]
        self._received_f[:, sel] = self.received[:, sel]
        if loss_keys is not None:
            self.loss_keys[sel] = loss_keys
        self._refresh(None if index is None else np.asarray(index))
        if self._delay_on:  # before a link carried k periods, it delivers the initial state
            entries = self._entries(None if index is None else np.asarray(index))
            self._hist[:, :, entries] = self.signals[:, None, entries]

    # -- realism (SPEC section 6) ------------------------------------------------------------------
    def _setup_realism(self) -> None:
        """Buffers of the effects the scenario has (none by default: the paths stay as they are)."""
        sc, b, n, d = self.scenario, self.batch_size, self.n_followers, self.layout.slots
        self._delay_on = sc.max_delay > 0
        self._noise_on = sc.has_noise
        self._lag_on = sc.has_lag
        self._effects = self._delay_on or self._noise_on or self._lag_on
        self._period = 0  # control periods since the engine was made: the delay ring's clock
        if self._delay_on:
            self._ring = sc.max_delay + 1
            # (component, ring position, entry): a slot's delayed value is one flat index per
            # component, ring position * (size + 1) + entry
            self._hist = np.zeros((3, self._ring, self._size + 1), dtype=self.dtype)
            self._delay = np.zeros((d + 1, b, n), dtype=np.int64)
        if self._noise_on:
            self._noise_std = np.array(sc.measurement_noise, dtype=np.float64)
            self._noise_keys = np.zeros((2, b), dtype=np.uint32)
            self._noise_pairs = np.uint32((d + 2) * n)  # measurements per period
            self._noise_measurement = np.arange((d + 2) * n, dtype=np.uint32).reshape(d + 2, 1, n)
        if self._lag_on:
            h = self.config.control_period / self.config.substeps
            if h > 2.0 * sc.min_lag:  # RK4 of du_a/dt = (u - u_a) / tau is stable for h < 2.8 tau
                raise ValueError(
                    f"actuator_lag {sc.actuator_lag} s needs an RK4 step <= 2 tau: control_period "
                    f"/ substeps = {h:g} s; raise substeps to at least "
                    f"{int(np.ceil(self.config.control_period / (2.0 * sc.min_lag)))}"
                )
            tau = sc.min_lag if isinstance(sc.actuator_lag, float) else sc.actuator_lag[0]
            self.integrator.set_lag(np.full((b, n), tau))

    def _entries(self, rows: np.ndarray | None) -> np.ndarray | slice:
        """Flat entries of the vehicles of platoons ``rows`` (followers, then leaders)."""
        if rows is None:
            return slice(None)
        b, n = self.batch_size, self.n_followers
        followers = (rows[:, None] * n + np.arange(n)).ravel()
        return np.concatenate([followers, b * n + rows])

    def realism_arrays(self, k: int) -> dict[str, np.ndarray]:
        """Buffers of the per-episode draws of :meth:`draw_realism` for ``k`` platoons."""
        d, n = self.layout.slots, self.n_followers
        return {
            "delay": np.zeros((k, d + 1, n), dtype=np.int64),
            "tau": np.ones((k, n)),
            "noise_key": np.zeros(k, dtype=np.uint64),
        }

    def draw_realism(
        self, rng: np.random.Generator, row: int, arrays: dict[str, np.ndarray], size: int
    ) -> None:
        """The episode's draws of the effects, into row ``row`` of :meth:`realism_arrays`, from
        the platoon's generator (after its loss key and platoon): link delays drawn from a range,
        actuator time constants drawn from a range, the noise key. Nothing is drawn for an
        effect that is off or fixed, so that scenarios without effects draw as before."""
        sc, d = self.scenario, self.layout.slots
        delay = sc.comm_delay
        if isinstance(delay, tuple) and len(delay) == 2 and isinstance(delay[0], int):
            arrays["delay"][row, :, :size] = rng.integers(
                delay[0], delay[1] + 1, size=(d + 1, size)
            )
        lag = sc.actuator_lag
        if isinstance(lag, tuple):
            arrays["tau"][row, :size] = rng.uniform(lag[0], lag[1], size=size)
        elif lag:
            arrays["tau"][row] = lag
        if self._noise_on:
            arrays["noise_key"][row] = rng.bit_generator.random_raw()

    def load_realism(self, index: np.ndarray, arrays: dict[str, np.ndarray]) -> None:
        """Install the draws of platoons ``index`` (after :meth:`load` or :meth:`reset`)."""
        index = np.asarray(index)
        sc = self.scenario
        if self._delay_on:
            delay = sc.comm_delay
            used = self._weight[:, index] > 0  # (D+1, k, N)
            if isinstance(delay, int):
                self._delay[:, index] = np.where(used, delay, 0)
            elif len(delay) == 2 and isinstance(delay[0], int):
                self._delay[:, index] = np.where(used, arrays["delay"].transpose(1, 0, 2), 0)
            else:  # a matrix [receiver, sender] of a fixed graph
                matrix = np.asarray(delay)
                n = self.n_followers
                local = self._local[:, index]  # node per slot, -1 empty
                receiver = np.arange(1, n + 1)[None, None, :]
                self._delay[:, index] = np.where(
                    local >= 0, matrix[receiver, np.maximum(local, 0)], 0
                )
        if self._lag_on:
            self.integrator.set_lag_rows(index, arrays["tau"])
        if self._noise_on:
            keys = arrays["noise_key"]
            self._noise_keys[0, index] = (keys & np.uint64(0xFFFFFFFF)).astype(np.uint32)
            self._noise_keys[1, index] = (keys >> np.uint64(32)).astype(np.uint32)

    def _noise(self, rows: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """The measurement noise of the current period: ``(own (2, k, N), received (2, D+1, k,
        N))``, a counter-based draw of (episode key, period, measurement): the same numbers for
        a platoon whatever the batch."""
        sel = slice(None) if rows is None else rows
        steps = self.integrator.steps[sel].astype(np.uint32)
        # (D+2, k, N) counters; uint32 array arithmetic wraps mod 2**32 (no warning for arrays)
        x = steps[None, :, None] * self._noise_pairs + self._noise_measurement
        x ^= self._noise_keys[0, sel][None, :, None]
        _lowbias32(x)
        y = x ^ self._noise_keys[1, sel][None, :, None]
        _lowbias32(y)
        # Box-Muller on 24-bit uniforms, in float32 (exact for them): numpy's float32 cos/sin
        # are vectorized, its float64 ones scalar (about 40x slower: the noise cost the batched
        # env two thirds of its speed).
        radius = (x >> np.uint32(8)).astype(np.float32)
        radius += np.float32(0.5)
        radius *= np.float32(2.0**-24)
        np.log(radius, out=radius)
        radius *= np.float32(-2.0)
        np.sqrt(radius, out=radius)
        angle = (y >> np.uint32(8)).astype(np.float32)
        angle *= np.float32(2.0 * np.pi * 2.0**-24)
        noise = np.empty((2, *angle.shape))  # (2, D+2, k, N), float64
        noise[0] = np.cos(angle)
        noise[1] = np.sin(angle)
        noise *= radius
        noise *= self._noise_std[:, None, None, None]
        return noise[:, 0], noise[:, 1:]

    def _measured(self, rows: np.ndarray | None = None) -> tuple:
        """What the followers measure and receive this period: own ``(p, v, u)`` (3, k, N) (the
        applied input under actuator lag), neighbours' ``(p, v, u)`` per slot (3, D+1, k, N)
        (delayed, noisy states) and the synchronization error they make (2, k, N)."""
        sel = slice(None) if rows is None else rows
        own = np.array(self._own[:, sel])
        if self._lag_on:
            own[2] = self.integrator.applied[sel]
        if self._delay_on:
            pos = self._period % self._ring - self._delay[:, sel]  # (D+1, k, N), ring position
            pos += self._ring * (pos < 0)  # (period - delay) mod ring, without an integer modulo
            pos *= self._size + 1
            pos += self._gather[:, sel]
            nb = np.take(self._hist.reshape(3, -1), pos, axis=1)
        else:
            nb = np.array(self._nb[:, :, sel])
        if not (self._delay_on or self._noise_on):
            return own, nb, self._e[:, sel]
        weight = self._weight[:, sel]
        if self._noise_on:
            own_noise, nb_noise = self._noise(rows)
            own[:2] += own_noise
            nb[:2] += nb_noise * (weight > 0)  # empty slots stay zero
        e = self._degree[sel] * own[:2]
        for k in range(weight.shape[0]):
            e -= weight[k] * nb[:2, k]
        return own, nb, e

    # -- hot path --------------------------------------------------------------------------------
    def _refresh(self, rows: np.ndarray | None = None) -> None:
        """Gather the neighbours and the synchronization error ``e_i`` (all, or ``rows``)."""
        if not self._constant_r:
            self._lead[2] = self.integrator.reference(self.integrator.t)
        mul, sub = np.multiply, np.subtract
        e, nb = self._e, self._nb
        if rows is None:
            np.take(self.signals, self._gather, axis=1, out=nb, mode="clip")
            mul(self._degree, self._own_pv, out=e)
            if self._all_unit:  # w x == x exactly for w = 1, and x = +0 where w = 0
                for k in range(nb.shape[1]):
                    sub(e, nb[:2, k], out=e)
            else:
                tmp = self._sq
                for w, k in zip(self._weight, range(nb.shape[1])):
                    mul(w, nb[:2, k], out=tmp)
                    sub(e, tmp, out=e)
            return
        nb[:, :, rows] = np.take(self.signals, self._gather[:, rows], axis=1)
        er = self._degree[rows] * self._own_pv[:, rows]
        for w, x in zip(self._weight[:, rows], np.moveaxis(nb[:2, :, rows], 1, 0)):
            er -= w * x
        e[:, rows] = er

    def _draw_losses(self) -> None:
        """Which communicated inputs arrive this period: a hash of (episode key, period, link)."""
        z, tmp = self._hash, self._hash_tmp
        steps = self.integrator.steps.astype(np.uint64)
        with np.errstate(over="ignore"):
            np.multiply(steps[None, :, None], self._loss_mult, out=z)
            np.add(z, self._link, out=z)
            splitmix64(z, tmp)
            np.bitwise_xor(self.loss_keys[None, :, None], z, out=z)
            splitmix64(z, tmp)
        np.right_shift(z, np.uint64(11), out=z)
        uniform = self._uniform
        np.copyto(uniform, z, casting="unsafe")
        np.multiply(uniform, 1.0 / 2**53, out=uniform)
        np.greater_equal(uniform, self.loss_prob, out=self.received)
        np.logical_and(self._comm, self.received, out=self.received)
        np.copyto(self._received_f, self.received)

    def advance(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Hold inputs ``u`` (B, N) [physical units] for ``action_repeat`` control periods.

        Returns
        -------
        reward : ndarray, shape (B, N), new
            ``-sum over periods of tau (w_p rho(e_p) + w_v rho(e_v) + w_u u^2)`` (``e`` at the
            end of each period, ``rho`` :meth:`EnvConfig.error_cost`).
        diverged : bool ndarray, shape (B,)
            :meth:`diverged` after the step (:attr:`any_diverged` tells whether any is true).
        """
        effort = np.multiply(u, u)
        effort *= self._w_u
        self._own_u[...] = u
        reward = None
        mul, add = np.multiply, np.add
        e, sq, sq_p, sq_v, w_pv = self._e, self._sq, self._sq_p, self._sq_v, self._w_pv
        leader = self._leader
        lead = self._lead
        s2 = self._error_scale2
        for _ in range(self.config.action_repeat):
            self.integrator.step(u)
            if leader is not None:  # leaders from their shared trajectory, by time since reset
                steps = self.integrator.steps
                leader.ensure(int(steps.max()))
                np.take(leader.p, steps, out=lead[0])
                np.take(leader.v, steps, out=lead[1])
            self._refresh()
            if self._delay_on:
                self._period += 1
                self._hist[:, self._period % self._ring] = self.signals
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
        if self.loss_prob > 0.0:
            self._draw_losses()
        return reward, self.diverged()

    def diverged(self) -> np.ndarray:
        """Platoons with a state beyond ``divergence_bound`` or not finite, shape (B,)."""
        pv, bound = self._pv, self._bound
        out = np.zeros(self.batch_size, dtype=bool)
        # One pass over the batch decides whether any platoon needs a look (NaN fails <=).
        padded = self._pv_padded
        if _max(padded, axis=None) <= bound and -_min(padded, axis=None) <= bound:
            self.any_diverged = False
            return out
        self.any_diverged = True
        b, n = self.batch_size, self.n_followers
        bad = np.flatnonzero(~(np.abs(pv) <= bound).all(axis=0))  # the few offending entries
        out[np.where(bad < b * n, bad // n, bad - b * n)] = True
        return out

    def observe(self, rows: np.ndarray | None = None) -> np.ndarray:
        """Every follower's observation, shape (B, N, 9 + 5 D) (or (len(rows), N, ...)), float32.

        C-contiguous and new at every call. Unclipped: project the rows of diverged platoons
        into the observation bounds with :meth:`clip_observation`.
        """
        mul = np.multiply
        lossy = self.loss_prob > 0.0
        if rows is not None or self._effects:
            return self._observe_rows(rows, lossy)
        for dst, src in self._obs_copies:
            dst[...] = src  # (setitem: fewer instructions than copyto)
        if lossy:
            for k, (flag, dst, u) in enumerate(self._obs_inputs):
                flag[...] = self.received[k]
                mul(self._received_f[k], u, out=dst)
        elif self._all_communicated:
            for _, dst, u in self._obs_inputs:
                dst[...] = u
        else:  # received flags are the constant link flags already in the buffer
            for k, (_, dst, u) in enumerate(self._obs_inputs):
                mul(self._received_f[k], u, out=dst)
        obs = np.empty((self.batch_size, self.n_followers, self.layout.size), dtype=np.float32)
        obs[...] = self._obs_t
        return obs

    def _observe_rows(self, rows: np.ndarray | None, lossy: bool) -> np.ndarray:
        """:meth:`observe` of platoons ``rows`` (the same values, off the hot path), and of
        every platoon when an effect of SPEC section 6 is on."""
        d = self.layout.slots
        sel = slice(None) if rows is None else rows
        cols = self._cols[:, sel]
        if rows is None:
            cols = cols.copy()
        if self._effects:
            own, nb, e = self._measured(rows)
        else:
            own, nb, e = self._own[:, rows], self._nb[:, :, rows], self._e[:, rows]
        received_f, received = self._received_f[:, sel], self.received[:, sel]
        cols[OWN_P : OWN_P + 3] = own
        cols[SYNC_P : SYNC_P + 2] = e
        cols[LEADER_P : LEADER_P + 3] = nb[:, d]
        for k in range(d):
            c = OWN + SLOT * k
            cols[c + SLOT_P : c + SLOT_P + 2] = nb[:2, k]
            if lossy:
                cols[c + SLOT_RECEIVED] = received[k]
                np.multiply(received_f[k], nb[2, k], out=cols[c + SLOT_INPUT], casting="same_kind")
            elif self._all_communicated:
                cols[c + SLOT_INPUT] = nb[2, k]
            else:
                np.multiply(received_f[k], nb[2, k], out=cols[c + SLOT_INPUT], casting="same_kind")
        return np.ascontiguousarray(cols.transpose(1, 2, 0))

    def clip_observation(self, obs: np.ndarray) -> np.ndarray:
        """Project observations into their bounds, NaN to 0 (in place)."""
        return np.clip(
            np.nan_to_num(obs, copy=False), self.observation_low, self.observation_high, out=obs
        )

    # -- read-outs -------------------------------------------------------------------------------
    @property
    def graphs(self) -> list[CommunicationGraph]:
        """The graph of every platoon (drawn graphs are made on first access)."""
        graphs = self._graphs
        for k, g in enumerate(graphs):
            if isinstance(g, DrawnGraph):
                graphs[k] = g()
        return graphs

    def known_parameters(self) -> KnownParameters:
        """Controller-known quantities of every platoon (shapes (B, N) and (B,))."""
        plant = self.integrator.plant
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
        """In-degree ``d_i`` (sum of the link weights, leader included) of every follower,
        shape (B, N), float64 (0 for the padding of smaller platoons)."""
        return self._degree.astype(np.float64)

    def sync_error(self) -> np.ndarray:
        """``e_i = sum_j a_ij (x_i - x_j)`` of every follower, shape (B, N, 2) (a copy)."""
        return np.moveaxis(self._e, 0, -1).copy()

    @property
    def state(self) -> np.ndarray:
        """States of every vehicle, leader at index 0, shape (B, N+1, 2) (a copy)."""
        return self.integrator.state

    @property
    def last_input(self) -> np.ndarray:
        """Inputs applied over the last control period, shape (B, N) (a copy)."""
        return self._own_u.copy()

    @property
    def time(self) -> np.ndarray:
        """Time since reset [s] of every platoon, shape (B,)."""
        return self.integrator.t

    def tracking_error(self, rows: np.ndarray | None = None) -> np.ndarray:
        """``x_i - x_0`` of every follower (or of ``rows``), shape (B, N, 2); zero for the
        padding of smaller platoons."""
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

    # -- episode state -------------------------------------------------------------------------
    def state_dict(self) -> dict[str, np.ndarray]:
        """Every platoon's mid-episode state as numeric arrays (a copy): plants, graphs, the
        plant state, the step counters, the loss keys and flags of the period, and the state
        of the realism effects. :meth:`load_state_dict` continues the episodes bitwise."""
        plant = self.integrator.plant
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
            "loss_keys": self.loss_keys,
            "received": self.received,
            "signals": self.signals,
            "steps": self.integrator.steps,
        }
        if self._lag_on:
            state["applied"] = self.integrator.applied
            state["inverse_lag"] = self.integrator._lag
        if self._delay_on:
            state["history"] = self._hist
            state["period"] = np.array(self._period, dtype=np.int64)
            state["delay"] = self._delay
        if self._noise_on:
            state["noise_keys"] = self._noise_keys
        return {k: np.array(v) for k, v in state.items()}

    def load_state_dict(self, state: dict[str, np.ndarray], graph_names: list[str]) -> None:
        """Put every platoon in a state of :meth:`state_dict` (checked: keys, shapes, dtypes).

        ``graph_names`` label the rebuilt graphs (one per platoon); the graphs themselves are
        rebuilt from the matrices and validated."""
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
        graphs = [
            CommunicationGraph(
                state["adjacency"][k, : m + 1, : m + 1],
                state["communicated"][k, : m + 1, : m + 1],
                name=str(name),
            )
            for k, (m, name) in enumerate(zip(sizes.tolist(), graph_names))
        ]
        for k in ("a1", "a2", "b1", "x0", "coefficients"):
            if not (np.abs(state[k]) <= MAX_PARAMETER).all():
                raise ValueError(f"engine state {k!r} must be finite, within +-{MAX_PARAMETER:g}")
        if not (state["b1"] > 0).all():
            raise ValueError("engine state 'b1' must be > 0")
        arrays = tuple(state[k] for k in ("a1", "a2", "b1", "x0", "coefficients"))
        index = np.arange(self.batch_size)
        self.load(index, arrays, graphs, sizes.tolist(), state["loss_keys"])
        self.signals[...] = state["signals"]
        self.integrator.steps[...] = state["steps"]
        self.received[...] = state["received"]
        self._received_f[...] = self.received
        if self._lag_on:
            self.integrator._lag[...] = state["inverse_lag"]
            self.integrator.applied[...] = state["applied"]
        if self._delay_on:
            self._hist[...] = state["history"]
            self._period = int(state["period"])
            self._delay[...] = state["delay"]
        if self._noise_on:
            self._noise_keys[...] = state["noise_keys"]
        self._refresh()

    def __getstate__(self) -> dict:
        skip = (
            "_own",
            "_own_pv",
            "_own_u",
            "_lead",
            "_pv",
            "_pv_padded",
            "_own_t",
            "_lead_t",
            "_sq_p",
            "_sq_v",
            "_obs_copies",
            "_obs_inputs",
            "_obs_t",
        )
        return {k: v for k, v in self.__dict__.items() if k not in skip}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self.integrator.bind_state(self.signals[:2, : self._size])
        self._views()
