"""The channel: what every follower measures and receives, for `B` platoons at once.

The communication graph of each platoon is laid out as slot tables (`D` follower-neighbour
slots in increasing sender index, then the leader slot). Every control period the channel
gathers every slot's `(p, v, u)` with one `take` per call and forms the true synchronization
error `e_i = sum_j a_ij (x_i - x_j)` (the reward's). Once per env step, before an observation,
it applies the scenario's effects ([`platoon_env.effects`][platoon_env.effects]) in their fixed
order to a copy of what the followers sense (delay, then lag for the own input, noise,
quantization) and forms the measured synchronization error from it; without effects the
measurement is the truth itself (no copy). Loss draws which communicated inputs arrive after
every env step.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from platoon_env.effects import RUNTIMES, DelayRuntime, Effect, EffectSpec


@dataclass(frozen=True, eq=False)
class SlotTable:
    """A graph as the channel's slot tables, for platoons of `n` followers padded to `N`.

    `local` (D+1, N): node of each slot (-1 empty, 0 the leader, j a follower), the `D` follower
    slots in increasing sender index, then the leader slot; `weight` (D+1, N); `communicated`
    (D, N); `degree` (N,); `leader_weight` (N,); `unit`: every weight 0 or 1;
    `all_communicated`: every follower link carries its input.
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
    """The [`SlotTable`][platoon_env.channel.SlotTable] of a (valid) graph from its matrices
    (the follower slots of `CommunicationGraph.neighbor_table`, vectorized)."""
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


class Measurement:
    """What the followers of platoons `sel` sense this period, while the effects act on it in
    place: `own` (3, k, N) and `neighbor` (3, D+1, k, N) `(p, v, u)`, `used` (D+1, k, N) the
    slots with a link; `rows` the platoons (`None`: every platoon, in the measured buffers)."""

    __slots__ = ("neighbor", "own", "rows", "sel", "used")

    def __init__(
        self, sel: Any, rows: Any, own: np.ndarray, neighbor: np.ndarray, used: np.ndarray
    ):
        self.sel = sel
        self.rows = rows
        self.own = own
        self.neighbor = neighbor
        self.used = used


class Channel:
    """Slot tables, the gather and the effects of `B` platoons; see the module docs.

    Parameters
    ----------
    slots : int
        Follower-neighbour slots `D` of the observation.
    signals : ndarray, shape (3, B (N+1) + 1)
        The engine's `(p, v, u)` of every vehicle in the plant's order (followers platoon by
        platoon, then the `B` leaders) and a trailing zero that empty slots gather.
    own : ndarray, shape (3, B, N)
        The followers' part of `signals` (a view).
    steps : ndarray, shape (B,)
        The plant's control periods since each platoon's reset (the counters of the
        counter-based draws; read, never written).
    effects : tuple of EffectSpec
        The scenario's effects, in their fixed order.
    plant : Plant
        For the effects that act on the vehicles (actuator lag).
    action_repeat : int
        Control periods per env step (the followers observe once per step).
    """

    def __init__(
        self,
        slots: int,
        signals: np.ndarray,
        own: np.ndarray,
        steps: np.ndarray,
        effects: tuple[EffectSpec, ...],
        plant: Any,
        action_repeat: int = 1,
    ):
        d = self.slots = int(slots)
        self.action_repeat = int(action_repeat)  # control periods between observations
        b, n = own.shape[1:]
        self.batch_size, self.n_followers = b, n
        self.signals, self.own, self.steps = signals, own, steps
        self.dtype = dt = signals.dtype
        size = self.size = signals.shape[1] - 1
        self.gather = np.full((d + 1, b, n), size, dtype=np.intp)
        self.local = np.full((d + 1, b, n), -1, dtype=np.intp)  # node per slot, -1 empty
        self.weight = np.zeros((d + 1, b, n), dtype=dt)
        self.degree = np.zeros((b, n), dtype=dt)
        self.comm = np.zeros((d, b, n), dtype=bool)
        self._unit = np.zeros(b, dtype=bool)  # platoons whose weights are all 0 or 1
        self._comm_ok = np.zeros(b, dtype=bool)  # platoons whose follower links all carry u
        self.all_unit = self.all_communicated = False
        self.n_active = np.full(b, n, dtype=np.int64)
        self.active = np.ones((b, n), dtype=bool)
        self.graphs: list = [None] * b
        self.graph_version = 0  # counts set_graphs calls (caches keyed on the slot tables)
        # Gathered neighbours (p, v, u) per slot, and the true synchronization error (e_p, e_v).
        self.nb = np.zeros((3, d + 1, b, n), dtype=dt)
        self.e = np.zeros((2, b, n), dtype=dt)
        self._tmp = np.zeros((2, b, n), dtype=dt)
        self.loss_keys = np.zeros(b, dtype=np.uint64)
        self.received = np.zeros((d, b, n), dtype=bool)
        self.received_f = np.zeros((d, b, n), dtype=dt)
        self.effects: list[Effect] = [RUNTIMES[type(s)](s, self, plant) for s in effects]
        self.lossy = any(e.end_step is not None for e in self.effects)
        self._period_hooks = [e.end_period for e in self.effects if e.end_period is not None]
        self._step_hooks = [e.end_step for e in self.effects if e.end_step is not None]
        self._measuring = [e for e in self.effects if e.measure is not None]
        self._delayed = any(isinstance(e, DelayRuntime) for e in self._measuring)
        touched = frozenset().union(*(e.touches for e in self._measuring))
        self._own_touched = "own" in touched
        self._neighbors_touched = "neighbors" in touched
        # The measured signals: buffers of their own where an effect changes them, the true
        # signals (no copy) where none does.
        self.measured_own = np.zeros((3, b, n), dtype=dt) if self._own_touched else own
        self.measured_nb = (
            np.zeros((3, d + 1, b, n), dtype=dt) if self._neighbors_touched else self.nb
        )
        self.measured_e = np.zeros((2, b, n), dtype=dt) if touched else self.e
        self.used = np.zeros((d + 1, b, n), dtype=bool)  # slots with a link
        self._everyone = Measurement(
            slice(None), None, self.measured_own, self.measured_nb, self.used
        )
        self._observed: dict[str, np.ndarray] = {}
        for effect in self.effects:
            self._observed.update(effect.observed())

    # -- graphs ----------------------------------------------------------------------------------
    def set_graphs(self, tables: list[SlotTable], graphs: list, index: np.ndarray) -> None:
        """Install the slot tables (and graph objects) of platoons `index`."""
        b, n = self.batch_size, self.n_followers
        index = np.asarray(index)
        local = np.stack([t.local for t in tables], axis=1)  # (D+1, k, N)
        rows = index[None, :, None]
        self.local[:, index] = local
        self.gather[:, index] = np.where(
            local > 0, rows * n + local - 1, np.where(local == 0, b * n + rows, self.size)
        )
        self.weight[:, index] = np.stack([t.weight for t in tables], axis=1)
        self.used[:, index] = self.weight[:, index] > 0
        self.graph_version += 1
        self.degree[index] = np.stack([t.degree for t in tables])
        self.comm[:, index] = np.stack([t.communicated for t in tables], axis=1)
        for j, graph in zip(index.tolist(), graphs):
            self.graphs[j] = graph
        sizes = np.array([t.n for t in tables])
        self.n_active[index] = sizes
        self.active[index] = np.arange(n) < sizes[:, None]
        self._unit[index] = [t.unit for t in tables]
        self._comm_ok[index] = [t.all_communicated for t in tables]
        self.all_unit = bool(self._unit.all())
        self.all_communicated = bool(self._comm_ok.all())

    def entries(self, rows: np.ndarray | None) -> np.ndarray | slice:
        """Flat entries of the vehicles of platoons `rows` (followers, then leaders)."""
        if rows is None:
            return slice(None)
        b, n = self.batch_size, self.n_followers
        followers = (rows[:, None] * n + np.arange(n)).ravel()
        return np.concatenate([followers, b * n + rows])

    # -- episodes --------------------------------------------------------------------------------
    def effect_buffers(self, k: int) -> dict[str, np.ndarray]:
        """Buffers of the effects' per-episode draws for `k` platoons."""
        out: dict[str, np.ndarray] = {}
        for effect in self.effects:
            out.update(effect.buffers(k))
        return out

    def draw_effects(self, rng: np.random.Generator, row: int, draws: dict, size: int) -> None:
        """The effects' draws of one episode of `size` followers, into row `row` of `draws`,
        from the platoon's generator, in the effects' order."""
        for effect in self.effects:
            effect.draw(rng, row, draws, size)

    def start(self, index: np.ndarray | None, loss_keys: np.ndarray | None, draws: dict) -> None:
        """Put platoons (all, or `index`) at the start of an episode: every communicated input
        arrives, the loss keys and the effects' draws are installed (after the plant was reset
        and the graphs set)."""
        sel = slice(None) if index is None else index
        self.received[:, sel] = self.comm[:, sel]
        self.received_f[:, sel] = self.received[:, sel]
        if loss_keys is not None:
            self.loss_keys[sel] = loss_keys
        rows = None if index is None else np.asarray(index)
        self.refresh(rows)
        every = np.arange(self.batch_size) if index is None else np.asarray(index)
        for effect in self.effects:
            effect.load(every, draws)
            effect.reset(rows)

    # -- hot path --------------------------------------------------------------------------------
    def refresh(self, rows: np.ndarray | None = None) -> None:
        """Gather the neighbours and the true synchronization error `e_i` (all, or `rows`)."""
        mul, sub = np.multiply, np.subtract
        e, nb = self.e, self.nb
        if rows is None:
            np.take(self.signals, self.gather, axis=1, out=nb, mode="clip")
            mul(self.degree, self.own[:2], out=e)
            if self.all_unit:  # w x == x exactly for w = 1, and x = +0 where w = 0
                for k in range(nb.shape[1]):
                    sub(e, nb[:2, k], out=e)
            else:
                tmp = self._tmp
                for w, k in zip(self.weight, range(nb.shape[1])):
                    mul(w, nb[:2, k], out=tmp)
                    sub(e, tmp, out=e)
            return
        nb[:, :, rows] = np.take(self.signals, self.gather[:, rows], axis=1)
        er = self.degree[rows] * self.own[:2, rows]
        for w, x in zip(self.weight[:, rows], np.moveaxis(nb[:2, :, rows], 1, 0)):
            er -= w * x
        e[:, rows] = er

    def end_period(self) -> None:
        """After every control period (the delay ring records it)."""
        for hook in self._period_hooks:
            hook()

    def end_step(self) -> None:
        """After every env step (losses are drawn for the period that follows)."""
        for hook in self._step_hooks:
            hook()

    def measure(self, rows: np.ndarray | None = None) -> None:
        """What the followers (of `rows`) sense now, into the measured signals: the truth
        where no effect changes it, then the effects in their order, then the synchronization
        error of what is sensed. Nothing to do without effects (the measured signals are the
        true ones)."""
        if not self._measuring:
            return
        if rows is None:
            m = self._everyone
            if self._own_touched:
                np.copyto(m.own, self.own)
            if self._neighbors_touched and not self._delayed:
                np.copyto(m.neighbor, self.nb)
        else:  # a few platoons after their reset: on copies, written back below
            m = Measurement(
                rows,
                rows,
                np.array(self.own[:, rows]),
                np.array(self.nb[:, :, rows]),
                self.used[:, rows],
            )
        for effect in self._measuring:
            effect.measure(m)
        self._measured_error(m)

    def _measured_error(self, m: Measurement) -> None:
        """`e_i` of the measured states, in the order of the true one's arithmetic."""
        mul, sub = np.multiply, np.subtract
        sel = m.sel
        weight = self.weight[:, sel]
        if m.rows is None:
            e, tmp = self.measured_e, self._tmp
            mul(self.degree, m.own[:2], out=e)
            for k in range(weight.shape[0]):
                if self.all_unit:  # w x == x exactly for w = 1, and x = +0 where w = 0
                    sub(e, m.neighbor[:2, k], out=e)
                else:
                    mul(weight[k], m.neighbor[:2, k], out=tmp)
                    sub(e, tmp, out=e)
            return
        e = self.degree[sel] * m.own[:2]
        for k in range(weight.shape[0]):
            e -= weight[k] * m.neighbor[:2, k]
        if self._own_touched:
            self.measured_own[:, sel] = m.own
        if self._neighbors_touched:
            self.measured_nb[:, :, sel] = m.neighbor
        self.measured_e[:, sel] = e

    def state_margin(self) -> float:
        """How far measured and received states can lie beyond the true ones (the effects')."""
        return sum(effect.state_margin() for effect in self.effects)

    def observed(self) -> dict[str, np.ndarray]:
        """Observation fields that the effects read from another signal (field -> source)."""
        return dict(self._observed)

    def sources(self) -> dict[str, np.ndarray]:
        """The observer's sources (see [`Observer`][platoon_env.observations.Observer])."""
        return {
            "own": self.measured_own,
            "sync": self.measured_e,
            "neighbor": self.measured_nb,
            "weight": self.weight,
            "received": self.received_f,
        }

    # -- state -----------------------------------------------------------------------------------
    def state(self) -> dict[str, np.ndarray]:
        """The channel's episode state (views: the caller copies)."""
        out = {"loss_keys": self.loss_keys, "received": self.received}
        for effect in self.effects:
            out.update(effect.state())
        return out

    def load_state(self, state: dict[str, np.ndarray]) -> None:
        self.loss_keys[...] = state["loss_keys"]
        self.received[...] = state["received"]
        self.received_f[...] = self.received
        for effect in self.effects:
            effect.load_state(state)
