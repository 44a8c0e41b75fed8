"""The per-agent observation: one table of fields, and everything derived from it.

Every follower sees only local information: its own state and last input, its local
synchronization error, the leader's state and `r` if the leader is an in-neighbour, and for each
of `D` follower-neighbour slots the neighbour's state and, where the link carries it and it
arrived, the neighbour's last input. Unused slots (and the leader part, when the leader is not
a neighbour) are zero, with weight 0. Every agent's observation has the same shape, so that one
policy can be shared.

The table below is [`FIELDS`][platoon_env.observations.FIELDS] and
[`SLOT_FIELDS`][platoon_env.observations.SLOT_FIELDS] (a test checks that it is
[`markdown_table`][platoon_env.observations.markdown_table]'s output); offsets, bounds, names,
[`ObservationLayout.split`][platoon_env.observations.ObservationLayout.split] and the engine's
writer ([`Observer`][platoon_env.observations.Observer]) are all derived from it, so a new field
is one entry (and, if it reads a new signal, that signal in the engine).

| index | field | meaning |
|---|---|---|
| 0, 1 | `own_state` | `p_i` [m], `v_i` [m/s] (measured) |
| 2 | `own_input` | `u_i` applied over the last control period |
| 3, 4 | `sync_error` | `e_i = sum_{j in N_i} a_ij (x_i - x_j)` (leader included; measured) |
| 5 | `leader_weight` | `a_i0` (0 when the leader is not a neighbour) |
| 6, 7 | `leader_state` | `p_0`, `v_0` (zero unless the leader is a neighbour) |
| 8 | `reference` | `r(t)` (zero unless the leader is a neighbour) |
| 9 + 5k | `neighbor_weight` | `a_ij` of slot `k` (0: empty slot) |
| 10 + 5k, 11 + 5k | `neighbor_state` | `p_j`, `v_j` (as received) |
| 12 + 5k | `input_received` | 1 if `u_j` arrived over the link this period, else 0 |
| 13 + 5k | `neighbor_input` | `u_j` of the last control period (0 if not received) |

Neighbour slots are filled in increasing vehicle index. Values are float32. The observation is
clipped to its Box: this only bites at a terminal step after divergence, when a state has left
`[-divergence_bound, divergence_bound]`; `infos` always carry the unclipped tracking error.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from gymnasium import spaces


@dataclass(frozen=True)
class Field:
    """One named part of the observation.

    Attributes
    ----------
    name : str
        The key of [`ObservationLayout.split`][platoon_env.observations.ObservationLayout.split].
    entries : tuple of str
        A name per entry (for logs and plots); slot fields contain `{k}`, the slot index.
    description : str
        Its meaning, with units (the docs table).
    bound : str
        Its Box bound: `"state"` (the divergence bound), `"input"` (`u_max`), `"sync"`
        (`2 bound (D + 1) w_max`: any local error of states within the bound), `"weight"`
        (the largest link weight, low 0), `"reference"` (the reference's bound, at least 1) or
        `"flag"` (`[0, 1]`).
    source : str
        The engine signal it is written from: `"own"` `(p, v, u)` of the follower, `"sync"` its
        synchronization error, `"neighbor"` `(p, v, u)` of a slot (the leader slot: `(p_0,
        v_0, r)`), `"weight"` a slot's link weight, `"received"` a slot's received flag,
        `"received_input"` a slot's input times its received flag.
    components : tuple of int
        The components of `source` it takes, one per entry.
    leader : bool
        Read from the leader slot of a per-slot source (per-agent fields only).
    """

    name: str
    entries: tuple[str, ...]
    description: str
    bound: str
    source: str
    components: tuple[int, ...] = (0,)
    leader: bool = False

    @property
    def size(self) -> int:
        return len(self.entries)


FIELDS: tuple[Field, ...] = (
    Field(
        "own_state", ("own_p", "own_v"), "`p_i` [m], `v_i` [m/s] (measured)", "state", "own", (0, 1)
    ),
    Field(
        "own_input", ("own_u",), "`u_i` applied over the last control period", "input", "own", (2,)
    ),
    Field(
        "sync_error",
        ("sync_err_p", "sync_err_v"),
        "`e_i = sum_{j in N_i} a_ij (x_i - x_j)` (leader included; measured)",
        "sync",
        "sync",
        (0, 1),
    ),
    Field(
        "leader_weight",
        ("leader_w",),
        "`a_i0` (0 when the leader is not a neighbour)",
        "weight",
        "weight",
        leader=True,
    ),
    Field(
        "leader_state",
        ("leader_p", "leader_v"),
        "`p_0`, `v_0` (zero unless the leader is a neighbour)",
        "state",
        "neighbor",
        (0, 1),
        leader=True,
    ),
    Field(
        "reference",
        ("r",),
        "`r(t)` (zero unless the leader is a neighbour)",
        "reference",
        "neighbor",
        (2,),
        leader=True,
    ),
)
"""The per-agent fields, in order."""

SLOT_FIELDS: tuple[Field, ...] = (
    Field(
        "neighbor_weight", ("nb{k}_w",), "`a_ij` of slot `k` (0: empty slot)", "weight", "weight"
    ),
    Field(
        "neighbor_state",
        ("nb{k}_p", "nb{k}_v"),
        "`p_j`, `v_j` (as received)",
        "state",
        "neighbor",
        (0, 1),
    ),
    Field(
        "input_received",
        ("nb{k}_received",),
        "1 if `u_j` arrived over the link this period, else 0",
        "flag",
        "received",
    ),
    Field(
        "neighbor_input",
        ("nb{k}_u",),
        "`u_j` of the last control period (0 if not received)",
        "input",
        "received_input",
    ),
)
"""The fields of each follower-neighbour slot, in order (slot `k` after slot `k - 1`)."""

_BY_NAME = {f.name: f for f in (*FIELDS, *SLOT_FIELDS)}
_SLOT_NAMES = {f.name for f in SLOT_FIELDS}


def _offsets(fields: tuple[Field, ...]) -> dict[str, int]:
    out, at = {}, 0
    for f in fields:
        out[f.name] = at
        at += f.size
    return out


_AGENT_OFFSET = _offsets(FIELDS)
_SLOT_OFFSET = _offsets(SLOT_FIELDS)
AGENT_SIZE = sum(f.size for f in FIELDS)
"""Entries before the neighbour slots."""
SLOT_SIZE = sum(f.size for f in SLOT_FIELDS)
"""Entries per neighbour slot."""


def markdown_table() -> str:
    """The table of the module docs, from the field tables."""
    rows = ["| index | field | meaning |", "|---|---|---|"]
    for f in FIELDS:
        at = _AGENT_OFFSET[f.name]
        index = ", ".join(str(at + j) for j in range(f.size))
        rows.append(f"| {index} | `{f.name}` | {f.description} |")
    for f in SLOT_FIELDS:
        at = AGENT_SIZE + _SLOT_OFFSET[f.name]
        index = ", ".join(f"{at + j} + {SLOT_SIZE}k" for j in range(f.size))
        rows.append(f"| {index} | `{f.name}` | {f.description} |")
    return "\n".join(rows)


@dataclass(frozen=True)
class ObservationLayout:
    """Index map of the flat observation with `slots` follower-neighbour slots.

    Every offset is derived from [`FIELDS`][platoon_env.observations.FIELDS] and
    [`SLOT_FIELDS`][platoon_env.observations.SLOT_FIELDS]; read them by name
    ([`index`][platoon_env.observations.ObservationLayout.index],
    [`slot_index`][platoon_env.observations.ObservationLayout.slot_index]), never as numbers.
    """

    slots: int

    @property
    def size(self) -> int:
        """Entries of one agent's observation, `AGENT_SIZE + SLOT_SIZE * slots`."""
        return AGENT_SIZE + SLOT_SIZE * self.slots

    @classmethod
    def for_size(cls, size: int) -> ObservationLayout:
        """The layout whose observation has `size` entries (a `ValueError` if none has)."""
        slots, rest = divmod(int(size) - AGENT_SIZE, SLOT_SIZE)
        if slots < 0 or rest:
            raise ValueError(
                f"no observation layout has {size} entries (sizes are {AGENT_SIZE} + "
                f"{SLOT_SIZE} x slots)"
            )
        return cls(slots)

    @staticmethod
    def field(name: str) -> Field:
        """The [`Field`][platoon_env.observations.Field] called `name`."""
        try:
            return _BY_NAME[name]
        except KeyError:
            raise ValueError(
                f"unknown observation field {name!r}; fields: {list(_BY_NAME)}"
            ) from None

    def index(self, name: str) -> slice:
        """Where a per-agent field sits, as a slice of the observation."""
        f = self.field(name)
        if name in _SLOT_NAMES:
            raise ValueError(f"{name!r} is a slot field: use slot_index(k, {name!r})")
        at = _AGENT_OFFSET[name]
        return slice(at, at + f.size)

    def slot_index(self, k: int, name: str) -> slice:
        """Where slot field `name` of neighbour slot `k` sits, as a slice."""
        f = self.field(name)
        if name not in _SLOT_NAMES:
            raise ValueError(f"{name!r} is not a slot field: use index({name!r})")
        if not 0 <= k < self.slots:
            raise ValueError(f"slot {k} out of range: the layout has {self.slots} slots")
        at = AGENT_SIZE + SLOT_SIZE * k + _SLOT_OFFSET[name]
        return slice(at, at + f.size)

    def slot_offset(self, name: str) -> int:
        """Offset of slot field `name` within a slot (the stride between slots is
        `SLOT_SIZE`)."""
        self.field(name)
        if name not in _SLOT_NAMES:
            raise ValueError(f"{name!r} is not a slot field")
        return _SLOT_OFFSET[name]

    def split(self, obs: np.ndarray) -> dict[str, np.ndarray]:
        """Split observations of shape `(..., size)` into their fields (views).

        Per-agent fields have the leading shape of `obs` plus their entries (one-entry fields
        none): `own_state` `(..., 2)`, `own_input` `(...)`, `sync_error` `(..., 2)`,
        `leader_weight` `(...)`, `leader_state` `(..., 2)`, `reference` `(...)`; slot fields
        add a slot axis: `neighbor_weight` `(..., D)`, `neighbor_state` `(..., D, 2)`,
        `input_received` `(..., D)`, `neighbor_input` `(..., D)`.
        """
        obs = np.asarray(obs)
        if obs.shape[-1:] != (self.size,):
            raise ValueError(
                f"observation must end in an axis of size {self.size}, got shape {obs.shape}"
            )
        out = {}
        for f in FIELDS:
            part = obs[..., self.index(f.name)]
            out[f.name] = part[..., 0] if f.size == 1 else part
        slots = obs[..., AGENT_SIZE:].reshape(*obs.shape[:-1], self.slots, SLOT_SIZE)
        for f in SLOT_FIELDS:
            at = _SLOT_OFFSET[f.name]
            part = slots[..., at : at + f.size]
            out[f.name] = part[..., 0] if f.size == 1 else part
        return out

    def names(self) -> list[str]:
        """A name per entry, for logs and plots."""
        names = [e for f in FIELDS for e in f.entries]
        for k in range(self.slots):
            names += [e.format(k=k) for f in SLOT_FIELDS for e in f.entries]
        return names

    def space(
        self, state_bound: float, input_bound: float, reference_bound: float, weight_bound: float
    ) -> spaces.Box:
        """The Box of one agent's observation (finite bounds, float32)."""
        low, high = self.bounds(state_bound, input_bound, reference_bound, weight_bound)
        return spaces.Box(low=low, high=high, dtype=np.float32)

    def bounds(
        self, state_bound: float, input_bound: float, reference_bound: float, weight_bound: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """`(low, high)` of one agent's observation (finite, float32), per field
        ([`Field.bound`][platoon_env.observations.Field])."""
        degree_bound = weight_bound * (self.slots + 1)
        high_of = {
            "state": state_bound,
            "input": input_bound,
            "sync": 2.0 * state_bound * degree_bound,
            "weight": weight_bound,
            "reference": max(reference_bound, 1.0),
            "flag": 1.0,
        }
        nonnegative = ("weight", "flag")
        high = np.empty(self.size, dtype=np.float32)
        low = np.empty(self.size, dtype=np.float32)
        for where, f in self.placements():
            high[where] = high_of[f.bound]
            low[where] = 0.0 if f.bound in nonnegative else -high_of[f.bound]
        return low, high

    def placements(self) -> list[tuple[slice, Field]]:
        """`(slice, field)` of every field occurrence, per-agent fields first, then the slots."""
        out = [(self.index(f.name), f) for f in FIELDS]
        for k in range(self.slots):
            out += [(self.slot_index(k, f.name), f) for f in SLOT_FIELDS]
        return out


class Observer:
    """Writes every follower's observation from the engine's signals, by the field table.

    Parameters
    ----------
    layout : ObservationLayout
    sources : dict of str to ndarray
        The engine's persistent signal buffers, by [`Field.source`][platoon_env.observations.Field]
        name: `own` `(3, B, N)`, `sync` `(2, B, N)`, `neighbor` `(3, D+1, B, N)` (slot `D`: the
        leader), `weight` `(D+1, B, N)`, `received` `(D, B, N)` (0 or 1, float). The observer
        keeps views of them: the engine updates them in place.
    constant : set of str
        Sources that change only when platoons are loaded ([`write_constants`][
        platoon_env.observations.Observer.write_constants]), e.g. `weight`, and `received` when
        no link loses inputs.
    inputs_masked : bool
        Whether some link's input can be missing (`received_input = received * u`); otherwise
        it is the neighbour's input as is.
    overrides : dict of str to ndarray
        Per-agent fields read from another signal than their source, `(entries, B, N)` (the
        own input under actuator lag: the applied input).

    Notes
    -----
    The observation is assembled column-major, `(obs_dim, B, N)`, a field per numpy call (long
    contiguous runs at any batch size), then transposed into a new C-contiguous `(B, N,
    obs_dim)` array in one copy.
    """

    def __init__(
        self,
        layout: ObservationLayout,
        sources: dict[str, np.ndarray],
        constant: set[str],
        inputs_masked: bool,
        overrides: dict[str, np.ndarray] | None = None,
    ):
        self.layout = layout
        self.inputs_masked = bool(inputs_masked)
        overrides = dict(overrides or {})
        b, n = sources["own"].shape[1:]
        self._shape = (b, n, layout.size)
        self._cols = np.zeros((layout.size, b, n), dtype=np.float32)
        # (dst start, dst stop, source, slot, first component) of every field occurrence, with
        # neighbours in the observation and in their source merged into one copy.
        runs: list[list] = []
        self._masked: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        for where, f in layout.placements():
            slot = layout.slots if f.leader else None
            if f in SLOT_FIELDS:
                slot = (where.start - AGENT_SIZE) // SLOT_SIZE
            if f.source == "received_input" and self.inputs_masked:
                received, u = sources["received"][slot], sources["neighbor"][2, slot]
                self._masked.append((self._cols[where.start], received, u))
                continue
            source, components = f.source, f.components
            if source == "received_input":  # every input arrives: the input itself
                source, components = "neighbor", (2,)
            if f.name in overrides:  # a per-agent field read from another signal
                source, components = f"field:{f.name}", tuple(range(f.size))
            first = components[0]
            if components != tuple(range(first, first + f.size)):
                raise ValueError(f"field {f.name!r}: its components must be consecutive")
            last = runs[-1] if runs else None
            if (
                last is not None
                and last[1] == where.start
                and last[2] == source
                and last[3] == slot
                and last[4] + (last[1] - last[0]) == first
            ):
                last[1] = where.stop
            else:
                runs.append([where.start, where.stop, source, slot, first])
        self._copies: list[tuple[np.ndarray, np.ndarray]] = []
        self._constant: list[tuple[np.ndarray, np.ndarray]] = []
        for lo, hi, source, slot, first in runs:
            src = overrides.get(source[6:]) if source.startswith("field:") else sources[source]
            if slot is not None:
                src = src[:, slot] if src.ndim == 4 else src[slot]
            src = src[first : first + hi - lo] if src.ndim == 3 else src[None]
            (self._constant if source in constant else self._copies).append(
                (self._cols[lo:hi], src)
            )
        self._transposed = self._cols.transpose(1, 2, 0)

    def write_constants(self, index: np.ndarray | None = None) -> None:
        """Write the fields of constant sources (after platoons `index` were loaded)."""
        sel = slice(None) if index is None else index
        for dst, src in self._constant:
            dst[:, sel] = src[:, sel]

    def observe(self) -> np.ndarray:
        """Every follower's observation, shape `(B, N, obs_dim)`, float32, new."""
        for dst, src in self._copies:
            dst[...] = src  # (setitem: fewer instructions than copyto)
        mul = np.multiply
        for dst, received, u in self._masked:
            mul(received, u, out=dst, casting="same_kind")
        obs = np.empty(self._shape, dtype=np.float32)
        obs[...] = self._transposed
        return obs

    def observe_rows(self, rows: np.ndarray) -> np.ndarray:
        """The observation of platoons `rows` only, `(len(rows), N, obs_dim)` (after
        [`observe`][platoon_env.observations.Observer.observe] wrote the others' columns: it
        writes those rows' columns again)."""
        for dst, src in self._copies:
            dst[:, rows] = src[:, rows]
        for dst, received, u in self._masked:
            dst[rows] = received[rows] * u[rows]
        return np.ascontiguousarray(self._cols[:, rows].transpose(1, 2, 0))
