"""The decision process of ``B`` platoons as arrays: the engine behind every env of the package.

:class:`PlatoonBatch` integrates the plant (:mod:`platoon_env.dynamics`), gathers each
follower's local observation (:mod:`platoon_env.observations`), computes rewards and detects
divergence, all as numpy calls over every vehicle of every platoon at once. The PettingZoo
``ParallelEnv`` is its ``B = 1`` view with dicts; the batched env steps ``B`` platoons through it.
Because the arithmetic is element-wise, platoon ``b`` of a batch follows exactly the trajectory it
would follow alone.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from platoon_env.config import EnvConfig
from platoon_env.dynamics import PlantParameters, RK4Integrator, stack_plants
from platoon_env.graph import CommunicationGraph
from platoon_env.observations import OWN, SLOT, ObservationLayout
from platoon_env.scenarios import PlatoonInstance, ScenarioConfig
from platoon_env.uncertainty import Forcing

_MASK64 = np.uint64(0xFFFFFFFFFFFFFFFF)


def _splitmix64(x: np.ndarray) -> np.ndarray:
    """A counter-based hash (SplitMix64): uint64 -> uint64, vectorized."""
    with np.errstate(over="ignore"):
        z = x + np.uint64(0x9E3779B97F4A7C15)
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        return z ^ (z >> np.uint64(31))


@dataclass(frozen=True, eq=False)
class KnownParameters:
    """What the paper lets a controller know (everything else about the plant is unknown).

    Attributes
    ----------
    b1 : ndarray, shape (..., N)
        Followers' input gains ``b_i = [0, b1_i]`` (known, hence ``sgn k*_ri = +1``).
    leader_a1, leader_a2, leader_b1 : ndarray, shape (...)
        The reference model ``A_0 = [[0, 1], [a1_0, a2_0]]``, ``b_0 = [0, b1_0]`` (a design
        choice, known to every follower).
    control_period : float
        Sampling period [s] of the controller.
    u_max : float
        Input bound (an action ``a`` is the input ``u_max * a``).
    layout : ObservationLayout
        Where each quantity sits in the observation.
    """

    b1: np.ndarray
    leader_a1: np.ndarray
    leader_a2: np.ndarray
    leader_b1: np.ndarray
    control_period: float
    u_max: float
    layout: ObservationLayout

    @property
    def is_batched(self) -> bool:
        return np.ndim(self.b1) == 2

    def batched(self) -> KnownParameters:
        """The same with a leading batch axis of size 1 (unchanged if already batched)."""
        if self.is_batched:
            return self
        return KnownParameters(
            np.asarray(self.b1)[None],
            np.asarray(self.leader_a1)[None],
            np.asarray(self.leader_a2)[None],
            np.asarray(self.leader_b1)[None],
            self.control_period,
            self.u_max,
            self.layout,
        )

    def __getitem__(self, index: int) -> KnownParameters:
        return KnownParameters(
            self.b1[index],
            self.leader_a1[index],
            self.leader_a2[index],
            self.leader_b1[index],
            self.control_period,
            self.u_max,
            self.layout,
        )


def scenario_weight_bound(scenario: ScenarioConfig) -> float:
    """Largest edge weight a scenario can produce (drawn graphs have unit weights)."""
    if scenario.vehicles is None:
        return 1.0
    return max(1.0, float(scenario.fixed_graph().adjacency.max()))


class PlatoonBatch:
    """``B`` platoons of ``N`` followers stepped together.

    Parameters
    ----------
    scenario : ScenarioConfig
        Used for the reference, the observation slots and the communication-loss probability.
    config : EnvConfig
        Control period, sub-steps, action repeat, reward weights, bounds.
    instances : list of PlatoonInstance
        One platoon per batch entry, all with the same number of followers.
    dtype : numpy dtype
        Floating type of the plant state (float64 default, float32 optional).
    """

    def __init__(
        self,
        scenario: ScenarioConfig,
        config: EnvConfig,
        instances: list[PlatoonInstance],
        dtype: np.dtype = np.float64,
    ):
        self.scenario = scenario
        self.config = config
        self.dtype = np.dtype(dtype)
        self.layout = ObservationLayout(scenario.neighbor_slots)
        self.batch_size = len(instances)
        self.n_followers = instances[0].plant.n_followers
        self.loss_prob = float(scenario.comm_loss_prob)
        b, n, d = self.batch_size, self.n_followers, self.layout.slots
        self.integrator = RK4Integrator(
            stack_plants([inst.plant for inst in instances]),
            scenario.reference,
            config.control_period,
            config.substeps,
            dtype=self.dtype,
        )
        # Graph tables, one row per platoon. Each follower gathers D follower-neighbour slots
        # and, last, a leader slot; empty slots point to a zero row (see ``signals``).
        self._flat_index = np.zeros((b, n, d + 1), dtype=np.intp)
        self._comm = np.zeros((b, n, d), dtype=bool)
        # a_ij per slot and the in-degree, broadcast to (B, N, 2) for same-shape arithmetic.
        self._slot_weight = np.zeros((d + 1, b, n, 2), dtype=self.dtype)
        self._degree = np.zeros((b, n, 2), dtype=self.dtype)
        # Observations are assembled here; the constant entries (weights) are written once.
        self._obs_buffer = np.zeros((b, n, self.layout.size), dtype=np.float32)
        self.loss_keys = np.zeros(b, dtype=np.uint64)
        self.graphs = [inst.graph for inst in instances]
        self._set_graphs(instances, np.arange(b))
        self.received = self._comm.copy()
        self._received_f = self.received.astype(self.dtype)
        self._constant_r = scenario.reference.is_constant
        # (p, v, u) of every vehicle plus one zero row that empty neighbour slots point to.
        self.signals = np.zeros((b, n + 2, 3), dtype=self.dtype)
        if self._constant_r:
            self.signals[:, 0, 2] = scenario.reference.value
        # Running-cost weights with the reward's sign and the period folded in.
        tau = config.control_period
        weights = np.array([-tau * config.position_weight, -tau * config.velocity_weight])
        self._error_weights = np.broadcast_to(weights, (b, n, 2)).astype(self.dtype)
        self._effort_weight = np.full((b, n), -tau * config.effort_weight, dtype=self.dtype)
        self.observation_space = self.layout.space(
            state_bound=config.divergence_bound,
            input_bound=config.u_max,
            reference_bound=scenario.reference.bound,
            weight_bound=scenario_weight_bound(scenario),
        )
        self._make_views()
        self.integrator.reset()
        self._refresh()

    # -- set-up ----------------------------------------------------------------------------------
    def _set_graphs(self, instances: list[PlatoonInstance], index: np.ndarray) -> None:
        n, d = self.n_followers, self.layout.slots
        for b, inst in zip(index, instances):
            graph = inst.graph
            if graph.n_followers != n:
                raise ValueError(
                    f"every platoon of a batch needs {n} followers, "
                    f"got one with {graph.n_followers}"
                )
            nbr, weight, comm = graph.neighbor_table(d)
            leader_weight = graph.leader_weight
            zero_row = n + 1
            index = np.concatenate(
                [
                    np.where(weight > 0, nbr, zero_row),
                    np.where(leader_weight > 0, 0, zero_row)[:, None],
                ],
                axis=1,
            )
            self._flat_index[b] = index + b * (n + 2)  # rows of signals.reshape(-1, 3)
            self._comm[b] = comm
            self.graphs[b] = graph
            all_weights = np.concatenate([weight, leader_weight[:, None]], axis=1)
            self._slot_weight[:, b] = all_weights.T[..., None]
            self._degree[b] = all_weights.sum(axis=1)[:, None]
            obs = self._obs_buffer[b]
            obs[:, 5] = graph.leader_weight
            slots = obs[:, OWN:].reshape(n, d, SLOT)
            slots[..., 0] = weight
            slots[..., 3] = comm
        self._all_communicated = bool(
            self._comm[self._slot_weight[:d, ..., 0].transpose(1, 2, 0) > 0].all()
        )

    def load(
        self, instances: list[PlatoonInstance], index: np.ndarray, loss_keys: np.ndarray
    ) -> None:
        """Replace platoons ``index`` by ``instances`` and put them at their initial state."""
        index = np.asarray(index)
        plants = stack_plants([inst.plant for inst in instances])
        if plants.n_followers != self.n_followers:
            raise ValueError(f"every platoon of a batch needs {self.n_followers} followers")
        self.integrator.set_plant(plants, index)
        self._set_graphs(instances, index)
        self.reset(index, loss_keys)

    def reset(self, index: np.ndarray | None = None, loss_keys: np.ndarray | None = None) -> None:
        """Put platoons (all, or ``index``) at their initial state, inputs zero."""
        sel = slice(None) if index is None else index
        self.integrator.reset(index)
        self.received[sel] = self._comm[sel]
        self._received_f[sel] = self.received[sel]
        self.signals[sel, 1:-1, 2] = 0.0
        if loss_keys is not None:
            self.loss_keys[sel] = loss_keys
        self._refresh()

    # -- hot path --------------------------------------------------------------------------------
    def _make_views(self) -> None:
        """Views into the persistent buffers, made once: slicing costs as much as arithmetic
        on arrays this small. (Rebuilt after unpickling, since views do not survive it.)"""
        sig, obs = self.signals, self._obs_buffer
        b, n, d = self.batch_size, self.n_followers, self.layout.slots
        self._v_sig_p = sig[:, :-1, 0]
        self._v_sig_v = sig[:, :-1, 1]
        self._v_sig_r = sig[:, 0, 2]
        self._v_sig_u = sig[:, 1:-1, 2]
        self._v_own = sig[:, 1:-1, :]
        self._v_own_state = sig[:, 1:-1, :2]
        self._v_leader_state = sig[:, :1, :2]
        self._v_sig_rows = sig.reshape(-1, 3)
        self._v_weights = list(self._slot_weight)
        self._v_obs_own = obs[..., 0:3]
        self._v_obs_error = obs[..., 3:5]
        self._v_obs_leader = obs[..., 6:9]
        slots = obs[..., OWN:].reshape(b, n, d, SLOT)
        self._v_obs_slot_state = slots[..., 1:3]
        self._v_obs_slot_received = slots[..., 3]
        self._v_obs_slot_input = slots[..., 4]

    def __getstate__(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if not k.startswith("_v_")}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._make_views()

    def _refresh(self) -> None:
        """Gather neighbours and the synchronization error from the current state.

        ``signals[b, k] = (p_k, v_k, u_k)`` for every vehicle (the leader's ``u`` is ``r``);
        ``neighbors`` holds it for every follower's slots, shape (B, N, D + 1, 3), the leader
        slot last.
        """
        self._v_sig_p[...] = self.integrator.p
        self._v_sig_v[...] = self.integrator.v
        if not self._constant_r:
            self._v_sig_r[...] = self.integrator.reference(self.integrator.t)
        nb = self._v_sig_rows[self._flat_index]
        e = self._degree * self._v_own_state
        for k, w in enumerate(self._v_weights):
            e -= w * nb[:, :, k, :2]
        self.neighbors = nb
        self.last_error = e

    def sync_error(self) -> np.ndarray:
        """``e_i = sum_j a_ij (x_i - x_j)`` (leader included) of every follower, shape (B, N, 2)."""
        return self.last_error

    def _draw_losses(self) -> None:
        """Which communicated inputs arrive this period: a hash of (episode key, period, link)."""
        _, n, d = self._comm.shape
        link = np.arange(n * d, dtype=np.uint64).reshape(1, n, d)
        steps = self.integrator.steps.astype(np.uint64)[:, None, None]
        counter = self.loss_keys[:, None, None] ^ _splitmix64(steps * np.uint64(n * d + 1) + link)
        uniform = (_splitmix64(counter) >> np.uint64(11)).astype(np.float64) * (1.0 / 2**53)
        self.received = self._comm & (uniform >= self.loss_prob)
        self._received_f = self.received.astype(self.dtype)

    def step(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Hold inputs ``u`` (B, N) [physical units] for ``action_repeat`` control periods.

        Returns
        -------
        reward : ndarray, shape (B, N)
            ``-sum over periods of tau (w_p e_p^2 + w_v e_v^2 + w_u u^2)``.
        largest : ndarray, shape (B,)
            :meth:`largest_state`: the platoon diverged unless ``largest <= divergence_bound``
            (a NaN fails the comparison too).
        """
        effort = u * u * self._effort_weight
        self._v_sig_u[...] = u
        reward = None
        for _ in range(self.config.action_repeat):
            self.integrator.step(u)
            self._refresh()
            e = self.last_error
            sq = e * e * self._error_weights
            period_reward = sq[..., 0] + sq[..., 1] + effort
            reward = period_reward if reward is None else reward + period_reward
        if self.loss_prob > 0.0:
            self._draw_losses()
        return reward, self.largest_state()

    def largest_state(self) -> np.ndarray:
        """``max |p|, |v|`` over the vehicles of every platoon, shape (B,) (NaN if any is NaN)."""
        return np.maximum.reduce(np.abs(self.signals[:, :-1, :2]), axis=(1, 2))

    def diverged(self) -> np.ndarray:
        """Platoons with a state beyond ``divergence_bound`` or not finite, shape (B,)."""
        return ~(self.largest_state() <= self.config.divergence_bound)  # NaN counts

    def observe(self, clip: bool = False) -> np.ndarray:
        """Every follower's observation, shape (B, N, 9 + 5 D), float32.

        ``clip`` projects it into :attr:`observation_space` (NaN to 0); needed only after
        divergence, when a state may have left the bounds.
        """
        self._v_obs_own[...] = self._v_own
        self._v_obs_error[...] = self.last_error
        self._v_obs_leader[...] = self.neighbors[:, :, -1, :]  # (p0, v0, r), or the zero row
        if self.layout.slots:
            nb = self.neighbors[:, :, :-1]  # follower slots
            self._v_obs_slot_state[...] = nb[..., :2]  # empty slots gathered the zero row
            if self.loss_prob > 0.0:
                self._v_obs_slot_received[...] = self.received
                self._v_obs_slot_input[...] = self._received_f * nb[..., 2]
            elif self._all_communicated:
                self._v_obs_slot_input[...] = nb[..., 2]
            else:  # received flags are the constant link flags already in the buffer
                self._v_obs_slot_input[...] = self._received_f * nb[..., 2]
        obs = self._obs_buffer.copy()
        if clip:
            space = self.observation_space
            np.clip(np.nan_to_num(obs, copy=False), space.low, space.high, out=obs)
        return obs

    # -- read-outs -------------------------------------------------------------------------------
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
        )

    @property
    def state(self) -> np.ndarray:
        """States of every vehicle, leader at index 0, shape (B, N+1, 2)."""
        return self.integrator.state

    @property
    def last_input(self) -> np.ndarray:
        """Inputs applied over the last control period, shape (B, N)."""
        return self.signals[:, 1:-1, 2].copy()

    @property
    def time(self) -> np.ndarray:
        """Time since reset [s] of every platoon, shape (B,)."""
        return self.integrator.t

    def tracking_error(self) -> np.ndarray:
        """``x_i - x_0`` of every follower, shape (B, N, 2) (the true error, for infos/metrics)."""
        return self._v_own_state - self._v_leader_state


def _splitmix64_inplace(z: np.ndarray, tmp: np.ndarray) -> None:
    """:func:`_splitmix64` of ``z`` in place (``tmp``: scratch of the same shape), bitwise equal."""
    with np.errstate(over="ignore"):
        np.add(z, np.uint64(0x9E3779B97F4A7C15), out=z)
        np.right_shift(z, np.uint64(30), out=tmp)
        np.bitwise_xor(z, tmp, out=z)
        np.multiply(z, np.uint64(0xBF58476D1CE4E5B9), out=z)
        np.right_shift(z, np.uint64(27), out=tmp)
        np.bitwise_xor(z, tmp, out=z)
        np.multiply(z, np.uint64(0x94D049BB133111EB), out=z)
        np.right_shift(z, np.uint64(31), out=tmp)
        np.bitwise_xor(z, tmp, out=z)


class LeaderTrajectory:
    """The leader's states after ``k`` control periods, ``k = 0, 1, ...``, computed once.

    The leader (the reference model) is driven by ``r(t)`` alone, so in a batch whose platoons
    share the leader's parameters and initial state its state depends only on the time since
    the platoon's reset. This integrates one leader with :class:`RK4Integrator` (the arithmetic
    a leader entry of any batch goes through, the zero uncertainty terms included when the
    batch has them) and keeps every state, extending the table on demand.
    """

    def __init__(
        self,
        plant: PlantParameters,
        reference,
        control_period: float,
        substeps: int,
        dtype: np.dtype,
        with_forcing: bool,
    ):
        leader = PlantParameters(
            plant.a1[:1, :1],
            plant.a2[:1, :1],
            plant.b1[:1, :1],
            plant.x0[:1, :1],
            plant.family,
            np.zeros((1, 1, 2)),
        )
        self.key = self.leader_of(plant, 0)
        self._integ = RK4Integrator(leader, reference, control_period, substeps, dtype=dtype)
        self.with_forcing = with_forcing
        if with_forcing:  # the zero terms a leader entry gets when its batch has a forcing
            gain = self._integ._flat(self._integ.plant.b1)
            self._integ._forcing = Forcing(plant.family, gain, np.zeros((1, 2), dtype=dtype))
        self._integ.reset()
        self._u = np.zeros((1, 0), dtype=dtype)
        self.p = np.empty(1, dtype=dtype)
        self.v = np.empty(1, dtype=dtype)
        self.p[0], self.v[0] = self._integ._p[0], self._integ._v[0]
        self.size = 1

    @staticmethod
    def leader_of(plant: PlantParameters, b: int) -> tuple:
        return (plant.a1[b, 0], plant.a2[b, 0], plant.b1[b, 0], *plant.x0[b, 0])

    def ensure(self, k: int) -> None:
        """Extend the table to hold the state after ``k`` periods (at least doubling it, so that
        a long episode pays for its leader in a few bursts, not at every step)."""
        if k < self.size:
            return
        target = max(k + 1, 2 * self.size)
        if target > self.p.size:
            self.p, self.v = (
                np.concatenate([x, np.empty(target - x.size, x.dtype)]) for x in (self.p, self.v)
            )
        integ = self._integ
        for j in range(self.size, target):
            integ.step(self._u)
            self.p[j], self.v[j] = integ._p[0], integ._v[0]
        self.size = target


class WidePlatoonBatch:
    """:class:`PlatoonBatch` laid out for large batches: the same decision process, bitwise.

    Every quantity is a contiguous array per component (positions, velocities, inputs; one
    array per neighbour slot), updated in place in preallocated buffers, so that a step makes
    a fixed number of numpy calls, each over all ``B N`` followers, with little memory traffic:

    * the plant is stepped by :meth:`RK4Integrator.step_inplace`;
    * neighbours are gathered with one flat ``take`` per component and slot from padded state
      arrays (one trailing zero for empty slots) instead of a gather of ``(p, v, u)`` rows;
    * the observation is assembled column by column in a column-major buffer, then transposed
      into a C-contiguous ``(B, N, obs_dim)`` array in one copy;
    * divergence is detected by one min/max over the whole batch, and per platoon only when
      that finds a state beyond the bound.

    Each element goes through the operations :class:`PlatoonBatch` applies to it, in the same
    order, so platoon ``b`` follows exactly (bitwise) the trajectory it follows alone; the
    tests check it. It has the read-outs of :class:`PlatoonBatch` (same names, shapes and
    values) and, for auto-resets, :meth:`observe` and :meth:`reset` of a subset of platoons.

    Parameters are those of :class:`PlatoonBatch`.
    """

    def __init__(
        self,
        scenario: ScenarioConfig,
        config: EnvConfig,
        instances: list[PlatoonInstance],
        dtype: np.dtype = np.float64,
    ):
        self.scenario = scenario
        self.config = config
        self.dtype = np.dtype(dtype)
        self.layout = ObservationLayout(scenario.neighbor_slots)
        self.batch_size = b = len(instances)
        self.n_followers = n = instances[0].plant.n_followers
        d = self.layout.slots
        nv = n + 1
        self.loss_prob = float(scenario.comm_loss_prob)
        self._constant_r = scenario.reference.is_constant
        dt = self.dtype
        self.integrator = RK4Integrator(
            stack_plants([inst.plant for inst in instances]),
            scenario.reference,
            config.control_period,
            config.substeps,
            dtype=dt,
            followers_first=True,
        )
        # Padded state and inputs in the integrator's followers-first order: entry b N + k - 1
        # is follower k of platoon b, entry B N + b its leader (whose input is r); the last
        # entry stays 0 and is what empty neighbour slots gather.
        size = b * nv
        self._p_ext = np.zeros(size + 1, dtype=dt)
        self._v_ext = np.zeros(size + 1, dtype=dt)
        self._u_ext = np.zeros(size + 1, dtype=dt)
        self.integrator.bind_state(self._p_ext[:-1], self._v_ext[:-1])
        self._views()
        self._setup_leaders()
        if self._constant_r:
            self._r[...] = scenario.reference.value
        # Graph tables, slot-major (D follower slots, then the leader slot).
        self._gather = np.full((d + 1, b, n), size, dtype=np.intp)
        self._weight = np.zeros((d + 1, b, n), dtype=dt)
        self._degree = np.zeros((b, n), dtype=dt)
        self._comm = np.zeros((d, b, n), dtype=bool)
        self._unit = np.zeros(b, dtype=bool)  # platoons whose weights are all 0 or 1
        # Gathered neighbours and the synchronization error.
        self._nb_p = np.zeros((d + 1, b, n), dtype=dt)
        self._nb_v = np.zeros((d + 1, b, n), dtype=dt)
        self._nb_u = np.zeros((d + 1, b, n), dtype=dt)
        self._e_p = np.zeros((b, n), dtype=dt)
        self._e_v = np.zeros((b, n), dtype=dt)
        self._tmp = np.zeros((b, n), dtype=dt)
        self._tmp2 = np.zeros((b, n), dtype=dt)
        # Column-major observation; constant columns (weights, link flags) are written by load.
        self._cols = np.zeros((self.layout.size, b, n), dtype=np.float32)
        self.loss_keys = np.zeros(b, dtype=np.uint64)
        self.received = np.zeros((d, b, n), dtype=bool)
        self._received_f = np.zeros((d, b, n), dtype=dt)
        if self.loss_prob > 0.0:
            link = np.arange(n * d, dtype=np.uint64).reshape(n, d).T  # link i D + k, slot-major
            self._link = link[:, None, :]
            self._hash = np.zeros((d, b, n), dtype=np.uint64)
            self._hash_tmp = np.zeros((d, b, n), dtype=np.uint64)
            self._uniform = np.zeros((d, b, n), dtype=np.float64)
        self._graphs: list = [None] * b
        self._tables: dict = {}
        self._comm_ok = np.zeros(b, dtype=bool)  # platoons whose follower links all carry u
        self._set_graphs(
            [self.graph_table(inst.graph) for inst in instances],
            [inst.graph for inst in instances],
            np.arange(b),
        )
        tau = config.control_period
        self._w_p = -tau * config.position_weight
        self._w_v = -tau * config.velocity_weight
        self._w_u = -tau * config.effort_weight
        self._bound = config.divergence_bound
        self.observation_space = self.layout.space(
            state_bound=config.divergence_bound,
            input_bound=config.u_max,
            reference_bound=scenario.reference.bound,
            weight_bound=scenario_weight_bound(scenario),
        )
        self.reset()

    # -- set-up ----------------------------------------------------------------------------------
    def graph_table(self, graph: CommunicationGraph) -> tuple:
        """:meth:`adjacency_table` of a graph, cached per graph object."""
        key = id(graph)
        hit = self._tables.get(key)
        if hit is not None and hit[0] is graph:
            return hit[1]
        if graph.n_followers != self.n_followers:
            raise ValueError(
                f"every platoon of a batch needs {self.n_followers} followers, got one with "
                f"{graph.n_followers}"
            )
        table = self.adjacency_table(graph.adjacency, graph.communicated)
        if len(self._tables) > 4096:  # drawn graphs: keep the cache bounded
            self._tables.clear()
        self._tables[key] = (graph, table)
        return table

    def adjacency_table(self, adjacency: np.ndarray, communicated: np.ndarray) -> tuple:
        """The slot tables of a (valid) graph, from its matrices.

        The follower slots are :meth:`CommunicationGraph.neighbor_table`'s (in-neighbours in
        increasing index), vectorized. Returns ``(local (D+1, N)`` node per slot, -1 empty, 0
        the leader, ``weight (D+1, N)``, ``communicated (D, N)``, ``degree (N,)``,
        ``leader_weight (N,)``, ``unit`` (all weights 0 or 1), ``all_comm`` (every follower
        link carries its input)``)``.
        """
        n, d = self.n_followers, self.layout.slots
        a = np.asarray(adjacency, dtype=float)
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
        comm = valid & np.asarray(communicated)[1:, 1:][rows, order]
        leader_weight = a[1:, 0].copy()
        local = np.concatenate(
            [np.where(weight > 0, nbr, -1), np.where(leader_weight > 0, 0, -1)[:, None]], axis=1
        )
        all_weights = np.concatenate([weight, leader_weight[:, None]], axis=1)
        unit = bool(((all_weights == 0.0) | (all_weights == 1.0)).all())
        all_comm = bool((comm | ~(weight > 0)).all())
        degree = all_weights.sum(axis=1)
        return (local.T, all_weights.T, comm.T, degree, leader_weight, unit, all_comm)

    def _setup_leaders(self) -> None:
        """Take the leaders out of the integration when every platoon has the same leader."""
        plant, integ = self.integrator.plant, self.integrator
        shared = all(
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
            integ.set_inplace_range(None)

    def _views(self) -> None:
        b, n = self.batch_size, self.n_followers
        bn = b * n
        self._own_p = self._p_ext[:bn].reshape(b, n)
        self._own_v = self._v_ext[:bn].reshape(b, n)
        self._u = self._u_ext[:bn].reshape(b, n)
        self._lead_p = self._p_ext[bn:-1]
        self._lead_v = self._v_ext[bn:-1]
        self._r = self._u_ext[bn:-1]

    def _set_graphs(self, tables: list[tuple], graphs: list, index: np.ndarray) -> None:
        b, n = self.batch_size, self.n_followers
        local = np.stack([t[0] for t in tables], axis=1)  # (D+1, k, N): -1 none, 0 leader, j
        rows = np.asarray(index)[None, :, None]
        self._gather[:, index] = np.where(
            local > 0, rows * n + local - 1, np.where(local == 0, b * n + rows, b * (n + 1))
        )
        self._weight[:, index] = np.stack([t[1] for t in tables], axis=1)
        self._degree[index] = np.stack([t[3] for t in tables])
        comm = np.stack([t[2] for t in tables], axis=1)
        self._comm[:, index] = comm
        cols = self._cols
        cols[5, index] = np.stack([t[4] for t in tables])
        for k in range(self.layout.slots):
            cols[OWN + SLOT * k, index] = self._weight[k, index]
            cols[OWN + SLOT * k + 3, index] = comm[k]
        for j, graph in zip(np.asarray(index).tolist(), graphs):
            self._graphs[j] = graph
        self._unit[index] = [t[5] for t in tables]
        self._comm_ok[index] = [t[6] for t in tables]
        self._all_unit = bool(self._unit.all())
        self._all_communicated = bool(self._comm_ok.all())

    @property
    def graphs(self) -> list[CommunicationGraph]:
        """The graph of every platoon (made on first access where drawn as matrices)."""
        graphs = self._graphs
        for k, g in enumerate(graphs):
            if not isinstance(g, CommunicationGraph):
                graphs[k] = g()  # a functools.partial(CommunicationGraph, ...)
        return graphs

    def load(
        self, instances: list[PlatoonInstance], index: np.ndarray, loss_keys: np.ndarray
    ) -> None:
        """Replace platoons ``index`` by ``instances`` and put them at their initial state."""
        family = self.integrator.plant.family
        for inst in instances:
            if inst.plant.n_followers != self.n_followers:
                raise ValueError(f"every platoon of a batch needs {self.n_followers} followers")
            if inst.plant.family is not family:
                raise ValueError("a batch of platoons must share one uncertainty family")
        arrays = [
            np.stack([getattr(inst.plant, k) for inst in instances])
            for k in ("a1", "a2", "b1", "x0", "coefficients")
        ]
        tables = [self.graph_table(inst.graph) for inst in instances]
        self.load_rows(index, *arrays, tables, [inst.graph for inst in instances], loss_keys)

    def load_rows(
        self,
        index: np.ndarray,
        a1: np.ndarray,
        a2: np.ndarray,
        b1: np.ndarray,
        x0: np.ndarray,
        coefficients: np.ndarray,
        tables: list[tuple],
        graphs: list,
        loss_keys: np.ndarray,
    ) -> None:
        """:meth:`load` from arrays (k, N+1) / (k, N+1, 2), slot tables (:meth:`graph_table`,
        :meth:`adjacency_table`) and graphs (or zero-argument callables that make them), all
        valid: nothing is checked."""
        index = np.asarray(index)
        self.integrator.set_rows(index, a1, a2, b1, x0, coefficients)
        leader = self._leader
        if leader is not None:
            key = leader.key
            same = all(
                (np.asarray(x, dtype=self.dtype) == k).all()
                for x, k in zip((a1[:, 0], a2[:, 0], b1[:, 0], x0[:, 0, 0], x0[:, 0, 1]), key)
            )
            if not same or leader.with_forcing != (self.integrator._forcing is not None):
                self._setup_leaders()
        self._set_graphs(tables, graphs, index)
        self.reset(index, loss_keys)

    def reset(self, index: np.ndarray | None = None, loss_keys: np.ndarray | None = None) -> None:
        """Put platoons (all, or ``index``) at their initial state, inputs zero."""
        sel = slice(None) if index is None else index
        self.integrator.reset(index)
        self._u[sel] = 0.0
        self.received[:, sel] = self._comm[:, sel]
        self._received_f[:, sel] = self.received[:, sel]
        if loss_keys is not None:
            self.loss_keys[sel] = loss_keys
        self._refresh(None if index is None else np.asarray(index))

    # -- hot path --------------------------------------------------------------------------------
    def _refresh(self, rows: np.ndarray | None = None) -> None:
        """Gather the neighbours and the synchronization error ``e_i`` (all, or ``rows``)."""
        if not self._constant_r:
            self._r[...] = self.integrator.reference(self.integrator.t)
        take, mul, sub = np.take, np.multiply, np.subtract
        if rows is None:
            g = self._gather
            take(self._p_ext, g, out=self._nb_p, mode="clip")
            take(self._v_ext, g, out=self._nb_v, mode="clip")
            take(self._u_ext, g, out=self._nb_u, mode="clip")
            tmp = self._tmp
            for e, own, nb in (
                (self._e_p, self._own_p, self._nb_p),
                (self._e_v, self._own_v, self._nb_v),
            ):
                mul(self._degree, own, out=e)
                if self._all_unit:  # w x == x exactly for w = 1, and x = +0 where w = 0
                    for x in nb:
                        sub(e, x, out=e)
                else:
                    for w, x in zip(self._weight, nb):
                        mul(w, x, out=tmp)
                        sub(e, tmp, out=e)
            return
        g = self._gather[:, rows]
        for nb, src in (
            (self._nb_p, self._p_ext),
            (self._nb_v, self._v_ext),
            (self._nb_u, self._u_ext),
        ):
            nb[:, rows] = take(src, g)
        degree, weight = self._degree[rows], self._weight[:, rows]
        for e, own, nb in (
            (self._e_p, self._own_p, self._nb_p),
            (self._e_v, self._own_v, self._nb_v),
        ):
            er = degree * own[rows]
            for w, x in zip(weight, nb[:, rows]):
                er -= w * x
            e[rows] = er

    def _draw_losses(self) -> None:
        """:meth:`PlatoonBatch._draw_losses` in place, slot-major."""
        n, d = self.n_followers, self.layout.slots
        z, tmp = self._hash, self._hash_tmp
        steps = self.integrator.steps.astype(np.uint64)
        with np.errstate(over="ignore"):
            np.multiply(steps[None, :, None], np.uint64(n * d + 1), out=z)
            np.add(z, self._link, out=z)
            _splitmix64_inplace(z, tmp)
            np.bitwise_xor(self.loss_keys[None, :, None], z, out=z)
            _splitmix64_inplace(z, tmp)
        np.right_shift(z, np.uint64(11), out=z)
        uniform = self._uniform
        np.copyto(uniform, z, casting="unsafe")
        np.multiply(uniform, 1.0 / 2**53, out=uniform)
        np.greater_equal(uniform, self.loss_prob, out=self.received)
        np.logical_and(self._comm, self.received, out=self.received)
        np.copyto(self._received_f, self.received)

    def advance(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Hold inputs ``u`` (B, N) for ``action_repeat`` control periods.

        Returns
        -------
        reward : ndarray, shape (B, N)
            As :meth:`PlatoonBatch.step`.
        diverged : bool ndarray, shape (B,)
            :meth:`diverged` after the step.
        """
        effort = np.multiply(u, u)
        effort *= self._w_u
        self._u[...] = u
        reward = None
        mul, add = np.multiply, np.add
        tmp2 = self._tmp2
        leader = self._leader
        for _ in range(self.config.action_repeat):
            self.integrator.step_inplace(u)
            if leader is not None:  # leaders from their shared trajectory, by time since reset
                steps = self.integrator.steps
                leader.ensure(int(steps.max()))
                np.take(leader.p, steps, out=self._lead_p)
                np.take(leader.v, steps, out=self._lead_v)
            self._refresh()
            period = mul(self._e_p, self._e_p)
            period *= self._w_p
            mul(self._e_v, self._e_v, out=tmp2)
            tmp2 *= self._w_v
            add(period, tmp2, out=period)
            add(period, effort, out=period)
            if reward is None:
                reward = period
            else:
                add(reward, period, out=reward)
        if self.loss_prob > 0.0:
            self._draw_losses()
        return reward, self.diverged()

    def step(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`PlatoonBatch.step`: ``(reward, largest_state)``."""
        reward, _ = self.advance(u)
        return reward, self.largest_state()

    def largest_state(self) -> np.ndarray:
        """``max |p|, |v|`` over the vehicles of every platoon, shape (B,) (NaN if any is NaN)."""
        own = np.maximum(np.abs(self._own_p), np.abs(self._own_v)).max(axis=1)
        return np.maximum(own, np.maximum(np.abs(self._lead_p), np.abs(self._lead_v)))

    def diverged(self) -> np.ndarray:
        """Platoons with a state beyond ``divergence_bound`` or not finite, shape (B,)."""
        p, v, bound = self.integrator._p, self.integrator._v, self._bound
        out = np.zeros(self.batch_size, dtype=bool)
        # One pass over the batch decides whether any platoon needs a look (NaN fails <=).
        if max(p.max(), v.max()) <= bound and -min(p.min(), v.min()) <= bound:
            return out
        b, n = self.batch_size, self.n_followers
        for x in (p, v):  # the few offending entries, then their platoons
            bad = np.flatnonzero(~(np.abs(x) <= bound))
            out[np.where(bad < b * n, bad // n, bad - b * n)] = True
        return out

    def observe(self, rows: np.ndarray | None = None) -> np.ndarray:
        """Every follower's observation, shape (B, N, 9 + 5 D) (or (len(rows), N, ...)), float32.

        C-contiguous and new at every call. Unclipped: project the rows of diverged platoons
        into :attr:`observation_space` as :meth:`PlatoonBatch.observe` with ``clip`` does.
        """
        d = self.layout.slots
        if rows is None:
            cols = self._cols

            def pick(x):
                return x

            def pick_slots(x):
                return x
        else:
            cols = self._cols[:, rows]

            def pick(x):
                return x[rows]

            def pick_slots(x):
                return x[:, rows]

        copyto = np.copyto
        copyto(cols[0], pick(self._own_p), casting="same_kind")
        copyto(cols[1], pick(self._own_v), casting="same_kind")
        copyto(cols[2], pick(self._u), casting="same_kind")
        copyto(cols[3], pick(self._e_p), casting="same_kind")
        copyto(cols[4], pick(self._e_v), casting="same_kind")
        nb_p, nb_v, nb_u = pick_slots(self._nb_p), pick_slots(self._nb_v), pick_slots(self._nb_u)
        copyto(cols[6], nb_p[d], casting="same_kind")
        copyto(cols[7], nb_v[d], casting="same_kind")
        copyto(cols[8], nb_u[d], casting="same_kind")
        lossy = self.loss_prob > 0.0
        if lossy or not self._all_communicated:
            received_f = pick_slots(self._received_f)
        if lossy:
            received = pick_slots(self.received)
        for k in range(d):
            c = OWN + SLOT * k
            copyto(cols[c + 1], nb_p[k], casting="same_kind")
            copyto(cols[c + 2], nb_v[k], casting="same_kind")
            if lossy:
                copyto(cols[c + 3], received[k], casting="same_kind")
                np.multiply(received_f[k], nb_u[k], out=cols[c + 4], casting="same_kind")
            elif self._all_communicated:
                copyto(cols[c + 4], nb_u[k], casting="same_kind")
            else:
                np.multiply(received_f[k], nb_u[k], out=cols[c + 4], casting="same_kind")
        obs = np.empty((cols.shape[1], self.n_followers, self.layout.size), dtype=np.float32)
        copyto(obs, cols.transpose(1, 2, 0))
        return obs

    def clip_observation(self, obs: np.ndarray) -> np.ndarray:
        """Project observations into :attr:`observation_space`, NaN to 0 (in place)."""
        space = self.observation_space
        return np.clip(np.nan_to_num(obs, copy=False), space.low, space.high, out=obs)

    # -- read-outs -------------------------------------------------------------------------------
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
        )

    def sync_error(self) -> np.ndarray:
        """``e_i = sum_j a_ij (x_i - x_j)`` of every follower, shape (B, N, 2) (a copy)."""
        return np.stack([self._e_p, self._e_v], axis=-1)

    @property
    def state(self) -> np.ndarray:
        """States of every vehicle, leader at index 0, shape (B, N+1, 2)."""
        return self.integrator.state

    @property
    def last_input(self) -> np.ndarray:
        """Inputs applied over the last control period, shape (B, N)."""
        return self._u.copy()

    @property
    def time(self) -> np.ndarray:
        """Time since reset [s] of every platoon, shape (B,)."""
        return self.integrator.t

    def tracking_error(self, rows: np.ndarray | None = None) -> np.ndarray:
        """``x_i - x_0`` of every follower (or of ``rows``), shape (B, N, 2)."""
        sel = slice(None) if rows is None else rows
        n = self.n_followers
        own_p, own_v = self._own_p[sel], self._own_v[sel]
        out = np.empty((own_p.shape[0], n, 2), dtype=self.dtype)
        flat = out.reshape(-1, 2)  # 1-D strided outputs: faster than broadcasting (B, 1)
        np.subtract(own_p.reshape(-1), np.repeat(self._lead_p[sel], n), out=flat[:, 0])
        np.subtract(own_v.reshape(-1), np.repeat(self._lead_v[sel], n), out=flat[:, 1])
        return out

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        for k in ("_own_p", "_own_v", "_u", "_lead_p", "_lead_v", "_r"):
            state.pop(k)
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self.integrator.bind_state(self._p_ext[:-1], self._v_ext[:-1])
        self._views()
