"""Reference signals r(t) that drive the leader (the reference model, paper eq. 2).

Every signal is a frozen dataclass, vectorized over time: `signal(t)` takes an array of times
[s] and returns `r` of the same shape. `bound` is `sup |r|` (used for observation bounds).
The paper uses a constant `r` (Theorem 2 needs it); the others are for studies and for
persistent excitation in the ideal-gain checks.

Drawn references ([`DrawnReference`][platoon_env.reference.DrawnReference]) are specs of
ranges: at every reset each platoon draws its own profile from its generator (after every other
draw of its episode), a fixed signal of this module: [`DrawnConstant`][
platoon_env.reference.DrawnConstant] a `Constant`, [`StopAndGo`][
platoon_env.reference.StopAndGo] a `PiecewiseLinear` of holds and ramps, [`SmoothDrive`][
platoon_env.reference.SmoothDrive] a `MultiSine` with phases. Their `bound` covers every draw.
A batch evaluates its platoons' profiles together through [`ReferenceRows`][
platoon_env.reference.ReferenceRows].
"""

from __future__ import annotations

import itertools
import math
import numbers
from dataclasses import dataclass, field, fields
from typing import Any, ClassVar

import numpy as np

from platoon_env.config import integer, real

MAX_REFERENCE = 1e6
"""Largest magnitude of any reference parameter (values reach the float32 observations)."""


def _finite(name: str, value: Any) -> float:
    """A real number within `+-MAX_REFERENCE` (`TypeError`/`ValueError` naming it)."""
    return real(name, value, -MAX_REFERENCE, MAX_REFERENCE)


def _sequence(name: str, values: Any) -> tuple[float, ...]:
    """A tuple of real numbers within `+-MAX_REFERENCE` from a sequence (not a string)."""
    if isinstance(values, (str, bytes)) or not hasattr(values, "__iter__"):
        raise TypeError(f"{name} must be a sequence of numbers, got {values!r}")
    return tuple(_finite(name, v) for v in values)


@dataclass(frozen=True)
class Constant:
    """`r(t) = value`."""

    kind: ClassVar[str] = "constant"
    value: float = 1.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "value", _finite("Constant.value", self.value))

    is_constant: ClassVar[bool] = True

    def __call__(self, t: np.ndarray) -> np.ndarray:
        return np.full(np.shape(t), float(self.value))

    @property
    def bound(self) -> float:
        return abs(float(self.value))


@dataclass(frozen=True)
class Step:
    """`r(t) = before` for `t < time`, `after` from then on."""

    kind: ClassVar[str] = "step"
    is_constant: ClassVar[bool] = False
    time: float = 5.0
    before: float = 0.0
    after: float = 1.0

    def __post_init__(self) -> None:
        for f in fields(self):
            object.__setattr__(self, f.name, _finite(f"Step.{f.name}", getattr(self, f.name)))

    def __call__(self, t: np.ndarray) -> np.ndarray:
        return np.where(np.asarray(t) < self.time, float(self.before), float(self.after))

    @property
    def bound(self) -> float:
        return max(abs(self.before), abs(self.after))


@dataclass(frozen=True)
class SquareWave:
    """`offset + amplitude` on the first half of each period, `offset - amplitude` after."""

    kind: ClassVar[str] = "square"
    is_constant: ClassVar[bool] = False
    amplitude: float = 1.0
    period: float = 10.0
    offset: float = 0.0

    def __post_init__(self) -> None:
        for f in fields(self):
            value = _finite(f"SquareWave.{f.name}", getattr(self, f.name))
            object.__setattr__(self, f.name, value)
        if self.period <= 0:
            raise ValueError(f"SquareWave.period must be > 0 s, got {self.period}")

    def __call__(self, t: np.ndarray) -> np.ndarray:
        phase = np.mod(np.asarray(t, dtype=float), self.period)
        return np.where(
            phase < 0.5 * self.period, self.offset + self.amplitude, self.offset - self.amplitude
        )

    @property
    def bound(self) -> float:
        return abs(self.offset) + abs(self.amplitude)


@dataclass(frozen=True)
class Sine:
    """`offset + amplitude * sin(2 pi frequency t + phase)`; frequency in Hz, phase in rad."""

    kind: ClassVar[str] = "sine"
    is_constant: ClassVar[bool] = False
    amplitude: float = 1.0
    frequency: float = 0.1
    offset: float = 0.0
    phase: float = 0.0

    def __post_init__(self) -> None:
        for f in fields(self):
            object.__setattr__(self, f.name, _finite(f"Sine.{f.name}", getattr(self, f.name)))
        if self.frequency < 0:
            raise ValueError(f"Sine.frequency must be >= 0 Hz, got {self.frequency}")

    def __call__(self, t: np.ndarray) -> np.ndarray:
        return self.offset + self.amplitude * np.sin(
            2 * np.pi * self.frequency * np.asarray(t) + self.phase
        )

    @property
    def bound(self) -> float:
        return abs(self.offset) + abs(self.amplitude)


@dataclass(frozen=True)
class MultiSine:
    """`offset + sum_k amplitude_k sin(2 pi f_k t + phase_k)`: persistently exciting for
    adaptation, and the drawn profile of [`SmoothDrive`][platoon_env.reference.SmoothDrive].
    `phases` [rad] may be empty (all zero)."""

    kind: ClassVar[str] = "multisine"
    is_constant: ClassVar[bool] = False
    amplitudes: tuple[float, ...] = (1.0, 0.5, 0.5)
    frequencies: tuple[float, ...] = (0.05, 0.13, 0.31)
    offset: float = 0.0
    phases: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        for name in ("amplitudes", "frequencies", "phases"):
            values = _sequence(f"MultiSine.{name}", getattr(self, name))
            object.__setattr__(self, name, values)
        object.__setattr__(self, "offset", _finite("MultiSine.offset", self.offset))
        if len(self.amplitudes) != len(self.frequencies) or not self.amplitudes:
            raise ValueError("MultiSine needs as many amplitudes as frequencies (at least one)")
        if self.phases and len(self.phases) != len(self.amplitudes):
            raise ValueError(
                f"MultiSine.phases has {len(self.phases)} entries for {len(self.amplitudes)} "
                "amplitudes (give one per component, or none)"
            )

    def __call__(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        r = np.full(t.shape, float(self.offset))
        if not self.phases:
            for a, f in zip(self.amplitudes, self.frequencies):
                r = r + a * np.sin(2 * np.pi * f * t)
            return r
        for a, f, phase in zip(self.amplitudes, self.frequencies, self.phases):
            r = r + a * np.sin(2 * np.pi * f * t + phase)
        return r

    @property
    def bound(self) -> float:
        return abs(self.offset) + sum(abs(a) for a in self.amplitudes)


@dataclass(frozen=True)
class PiecewiseLinear:
    """Linear interpolation through `(times[k], values[k])`, constant outside (speed profile)."""

    kind: ClassVar[str] = "piecewise_linear"
    is_constant: ClassVar[bool] = False
    times: tuple[float, ...] = (0.0, 10.0, 20.0, 30.0)
    values: tuple[float, ...] = (0.0, 1.0, 1.0, 0.5)
    _t: np.ndarray = field(init=False, repr=False, compare=False)
    _v: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        times = tuple(_finite("PiecewiseLinear.times", t) for t in self.times)
        values = tuple(_finite("PiecewiseLinear.values", v) for v in self.values)
        if len(times) != len(values) or not times:
            raise ValueError("PiecewiseLinear needs as many times as values (at least one)")
        if any(b <= a for a, b in itertools.pairwise(times)):
            raise ValueError(f"PiecewiseLinear.times must be strictly increasing, got {times}")
        object.__setattr__(self, "times", times)
        object.__setattr__(self, "values", values)
        object.__setattr__(self, "_t", np.array(times))
        object.__setattr__(self, "_v", np.array(values))

    def __call__(self, t: np.ndarray) -> np.ndarray:
        return np.interp(np.asarray(t, dtype=float), self._t, self._v)

    @property
    def bound(self) -> float:
        return max(abs(v) for v in self.values)


Reference = Constant | Step | SquareWave | Sine | MultiSine | PiecewiseLinear
"""A fixed signal: every episode's leader follows the same `r(t)`."""


# -- drawn references ----------------------------------------------------------------------------
def _range(name: str, value: Any, low: float = -MAX_REFERENCE) -> tuple[float, float]:
    """A `(low, high)` pair of real numbers in `[low, MAX_REFERENCE]` with `low <= high`."""
    if isinstance(value, (str, bytes)) or not hasattr(value, "__len__") or len(value) != 2:
        raise ValueError(f"{name} must be a (low, high) pair, got {value!r}")
    pair = (real(f"{name}[0]", value[0], low, MAX_REFERENCE),
            real(f"{name}[1]", value[1], low, MAX_REFERENCE))  # fmt: skip
    if pair[0] > pair[1]:
        raise ValueError(f"{name} must have low <= high, got {value!r}")
    return pair


@dataclass(frozen=True)
class DrawnConstant:
    """`r(t) = c`, `c` drawn per episode uniformly in `value`: a constant reference, as
    Theorem 2 (input estimation) needs, different on every seed.

    Attributes
    ----------
    value : (float, float)
        Range of `c`. The leader rests at `p = -b1_0 c / a1_0` (`4 c` for Table I's leader).
    """

    kind: ClassVar[str] = "drawn_constant"
    is_constant: ClassVar[bool] = True
    value: tuple[float, float] = (0.5, 1.5)

    def __post_init__(self) -> None:
        object.__setattr__(self, "value", _range("DrawnConstant.value", self.value))

    @property
    def bound(self) -> float:
        return max(abs(v) for v in self.value)

    def draw(self, rng: np.random.Generator) -> Constant:
        """The episode's profile (one uniform draw)."""
        return Constant(float(rng.uniform(*self.value)))

    def rows(self, batch_size: int) -> ReferenceRows:
        return ConstantRows(self, batch_size)


@dataclass(frozen=True)
class StopAndGo:
    """Stop-and-go: `r` holds a level, ramps to a new one, holds it, ... (piecewise linear),
    with every level and duration drawn per episode; the leader rests while `r` holds and
    drives while it ramps (at about `-b1_0 / a1_0` times the ramp's rate: 4 times for Table I's
    leader). Bounded by the levels, so Theorem 1 applies.

    The profile starts at a level at `t = 0`, then makes `moves` moves, each a hold of a
    drawn duration in `hold` followed by a ramp of a drawn duration in `ramp` to a new level;
    after the last ramp `r` stays at its level. Draw order: the first level, then per move its
    hold, ramp and level. Durations are whole multiples of `resolution` (drawn uniformly among
    those in the range), so that the kinks of `r` fall on control-period boundaries whenever the
    period divides `resolution` (a kink inside an RK4 substep costs accuracy there).

    Attributes
    ----------
    levels : (float, float)
        Range of every level of `r`.
    hold, ramp : (float, float)
        Ranges of the durations [s] of the holds and the ramps (each at least `resolution`).
    moves : int
        Number of hold-and-ramp moves, in [1, 100].
    resolution : float
        Grid [s] of the durations, in (0, 100].
    """

    kind: ClassVar[str] = "stop_and_go"
    is_constant: ClassVar[bool] = False
    levels: tuple[float, float] = (0.0, 2.0)
    hold: tuple[float, float] = (2.0, 6.0)
    ramp: tuple[float, float] = (1.0, 4.0)
    moves: int = 6
    resolution: float = 0.1

    def __post_init__(self) -> None:
        object.__setattr__(self, "levels", _range("StopAndGo.levels", self.levels))
        res = real("StopAndGo.resolution", self.resolution, 0.0, 100.0, low_open=True)
        object.__setattr__(self, "resolution", res)
        for name in ("hold", "ramp"):
            pair = _range(f"StopAndGo.{name}", getattr(self, name), res)
            if pair[1] > 1e4:
                raise ValueError(f"StopAndGo.{name} must be at most 1e4 s, got {pair}")
            if self._ticks(pair)[0] > self._ticks(pair)[1]:
                raise ValueError(
                    f"StopAndGo.{name} {pair} holds no whole multiple of resolution {res:g} s"
                )
            object.__setattr__(self, name, pair)
        object.__setattr__(self, "moves", integer("StopAndGo.moves", self.moves, 1, 100))

    def _ticks(self, pair: tuple[float, float]) -> tuple[int, int]:
        """The whole multiples of `resolution` within a duration range, as `(low, high)`."""
        res = self.resolution
        return (math.ceil(pair[0] / res - 1e-9), math.floor(pair[1] / res + 1e-9))

    @property
    def knots(self) -> int:
        """Knots of every drawn profile: the start and two per move."""
        return 1 + 2 * self.moves

    @property
    def bound(self) -> float:
        return max(abs(v) for v in self.levels)

    def draw(self, rng: np.random.Generator) -> PiecewiseLinear:
        """The episode's profile, a [`PiecewiseLinear`][platoon_env.reference.PiecewiseLinear]
        through the knots."""
        hold, ramp = self._ticks(self.hold), self._ticks(self.ramp)
        level = float(rng.uniform(*self.levels))
        ticks, times, values = 0, [0.0], [level]
        for _ in range(self.moves):
            ticks += int(rng.integers(hold[0], hold[1] + 1))
            times.append(ticks * self.resolution)
            values.append(level)
            ticks += int(rng.integers(ramp[0], ramp[1] + 1))
            level = float(rng.uniform(*self.levels))
            times.append(ticks * self.resolution)
            values.append(level)
        return PiecewiseLinear(tuple(times), tuple(values))

    def rows(self, batch_size: int) -> ReferenceRows:
        return PiecewiseLinearRows(self, batch_size, self.knots)


@dataclass(frozen=True)
class SmoothDrive:
    """A smooth drive profile: `r(t) = c + sum_k a_k sin(2 pi f_k t + phi_k)` with the offset
    `c`, the amplitudes `a_k`, the frequencies `f_k` and the phases `phi_k` drawn per episode
    (uniformly: `c` in `offset`, each `a_k` in `amplitude`, each `f_k` in `frequency`, each
    `phi_k` in `[0, 2 pi)`; in this order). Bounded (`|r| <= max |c| + components max |a|`),
    so Theorem 1 applies.

    Attributes
    ----------
    offset : (float, float)
        Range of the mean level `c`.
    amplitude : (float, float)
        Range of each component's amplitude (>= 0).
    frequency : (float, float)
        Range of each component's frequency [Hz] (>= 0, at most 10). Table I's leader (the
        reference model) has its resonance near 0.06 Hz.
    components : int
        Number of sines, in [1, 16].
    """

    kind: ClassVar[str] = "smooth_drive"
    is_constant: ClassVar[bool] = False
    offset: tuple[float, float] = (0.5, 1.5)
    amplitude: tuple[float, float] = (0.2, 0.5)
    frequency: tuple[float, float] = (0.02, 0.1)
    components: int = 3

    def __post_init__(self) -> None:
        object.__setattr__(self, "offset", _range("SmoothDrive.offset", self.offset))
        object.__setattr__(self, "amplitude", _range("SmoothDrive.amplitude", self.amplitude, 0.0))
        frequency = _range("SmoothDrive.frequency", self.frequency, 0.0)
        if frequency[1] > 10.0:
            raise ValueError(f"SmoothDrive.frequency must be at most 10 Hz, got {frequency}")
        object.__setattr__(self, "frequency", frequency)
        k = integer("SmoothDrive.components", self.components, 1, 16)
        object.__setattr__(self, "components", k)

    @property
    def bound(self) -> float:
        return max(abs(v) for v in self.offset) + self.components * self.amplitude[1]

    def draw(self, rng: np.random.Generator) -> MultiSine:
        """The episode's profile, a [`MultiSine`][platoon_env.reference.MultiSine] with phases."""
        k = self.components
        offset = float(rng.uniform(*self.offset))
        amplitudes = rng.uniform(*self.amplitude, size=k)
        frequencies = rng.uniform(*self.frequency, size=k)
        phases = rng.uniform(0.0, 2.0 * np.pi, size=k)
        return MultiSine(
            tuple(amplitudes.tolist()), tuple(frequencies.tolist()), offset, tuple(phases.tolist())
        )

    def rows(self, batch_size: int) -> ReferenceRows:
        return SineRows(self, batch_size, self.components)


DrawnReference = DrawnConstant | StopAndGo | SmoothDrive
"""A reference drawn per episode (per platoon, from its generator): every seed's leader follows
its own profile, a fixed [`Reference`][platoon_env.reference.Reference]."""

DRAWN_REFERENCES: tuple[type, ...] = (DrawnConstant, StopAndGo, SmoothDrive)


def is_drawn(reference: Any) -> bool:
    """Whether a scenario's reference is drawn per episode."""
    return isinstance(reference, DRAWN_REFERENCES)


class ReferenceRows:
    """The drawn profiles of a batch's platoons as arrays: `r` of every platoon at its own time
    in one set of numpy calls (no loop over platoons), for the integrator and the leaders'
    signals. Made by a drawn spec's `rows`; a reset installs the platoons' new profiles with
    [`set_rows`][platoon_env.reference.ReferenceRows.set_rows]."""

    is_constant: bool = False

    def __init__(self, spec: DrawnReference, arrays: dict[str, np.ndarray]):
        self.spec = spec
        self.arrays = arrays

    @property
    def bound(self) -> float:
        return self.spec.bound

    @property
    def batch_size(self) -> int:
        return next(iter(self.arrays.values())).shape[0]

    def set_rows(self, index: np.ndarray, profiles: list[Reference]) -> None:
        """Install the profiles (of the spec's `draw`) of platoons `index`."""
        for row, profile in zip(np.asarray(index).tolist(), profiles):
            self._write(row, profile)

    def _write(self, row: int, profile: Reference) -> None:
        raise NotImplementedError

    def profile(self, row: int) -> Reference:
        """The fixed profile of platoon `row`."""
        raise NotImplementedError

    def __call__(self, t: np.ndarray) -> np.ndarray:
        """`r` of every platoon at its time `t` (B,)."""
        raise NotImplementedError

    def state(self) -> dict[str, np.ndarray]:
        """The profiles' arrays (copies), keyed `reference_<name>`."""
        return {f"reference_{k}": v.copy() for k, v in self.arrays.items()}

    def load_state(self, state: dict[str, np.ndarray]) -> None:
        """Profiles from [`state`][platoon_env.reference.ReferenceRows.state] arrays (shapes
        checked by the caller), each row validated as its fixed profile."""
        saved = {k: self.arrays[k].copy() for k in self.arrays}
        for k in self.arrays:
            self.arrays[k][...] = state[f"reference_{k}"]
        try:
            for row in range(self.batch_size):
                self._checked(self.profile(row))
        except (TypeError, ValueError) as err:
            for k, v in saved.items():
                self.arrays[k][...] = v
            raise ValueError(f"engine state of the drawn references is invalid: {err}") from None

    def _checked(self, profile: Reference) -> None:
        """A `ValueError` unless a loaded profile lies within the spec's bound."""
        if not profile.bound <= self.spec.bound * (1.0 + 1e-12):
            raise ValueError(
                f"a profile reaches |r| = {profile.bound:g}, beyond the spec's bound "
                f"{self.spec.bound:g}"
            )


class ConstantRows(ReferenceRows):
    """Drawn constants: `value` (B,)."""

    is_constant = True

    def __init__(self, spec: DrawnConstant, batch_size: int):
        value = np.full(batch_size, spec.value[0])
        super().__init__(spec, {"value": value})
        self.value = value

    def _write(self, row: int, profile: Reference) -> None:
        self.value[row] = profile.value

    def profile(self, row: int) -> Constant:
        return Constant(float(self.value[row]))

    def __call__(self, t: np.ndarray) -> np.ndarray:
        return self.value.copy()


class PiecewiseLinearRows(ReferenceRows):
    """Piecewise-linear profiles of `K` knots starting at `t = 0`: `times`, `values` (B, K),
    evaluated as `numpy.interp` does (bitwise): `r = slope_j (t - t_j) + r_j` on segment `j`,
    the last value from the last knot on.

    Each platoon's segment is kept from one call to the next (time only moves on within an
    episode) and searched again only where `t` left it (a knot passed, a reset): a call costs a
    few gathers over the batch, not a search over every knot."""

    def __init__(self, spec: StopAndGo, batch_size: int, knots: int):
        times = np.tile(np.arange(knots, dtype=float), (batch_size, 1))
        super().__init__(spec, {"times": times, "values": np.zeros((batch_size, knots))})
        # Segment j of row b at flat index b K + j: its start, end (the last one's is +inf),
        # slope (the last one's 0) and value at its start.
        self._knots = knots
        self._start = np.zeros((batch_size, knots))
        self._end = np.full((batch_size, knots), np.inf)
        self._slopes = np.zeros((batch_size, knots))
        self._segment = np.zeros(batch_size, dtype=np.intp)
        self._base = np.arange(batch_size, dtype=np.intp) * knots
        self._tables(slice(None))

    def _write(self, row: int, profile: Reference) -> None:
        self.arrays["times"][row] = profile.times
        self.arrays["values"][row] = profile.values
        self._tables(row)

    def _tables(self, row: Any) -> None:
        t, v = self.arrays["times"][row], self.arrays["values"][row]
        self._start[row] = t
        self._end[row, :-1] = t[..., 1:]
        self._slopes[row, :-1] = (v[..., 1:] - v[..., :-1]) / (t[..., 1:] - t[..., :-1])
        self._segment[row] = 0

    def _checked(self, profile: Reference) -> None:
        super()._checked(profile)
        if profile.times[0] != 0.0:
            raise ValueError(f"a drawn profile starts at t = 0, got {profile.times[0]}")

    def load_state(self, state: dict[str, np.ndarray]) -> None:
        super().load_state(state)
        self._tables(slice(None))

    def profile(self, row: int) -> PiecewiseLinear:
        return PiecewiseLinear(
            tuple(self.arrays["times"][row].tolist()), tuple(self.arrays["values"][row].tolist())
        )

    def __call__(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        if self._segment.size == 1:  # one platoon (the ParallelEnv): one call, the same numbers
            return np.interp(t, self.arrays["times"][0], self.arrays["values"][0])
        index = self._base + self._segment
        start = self._start.take(index)
        left = (t < start) | (t >= self._end.take(index))
        if left.any():  # rows whose time left their segment: search their knots again
            rows = np.flatnonzero(left)
            passed = np.count_nonzero(self._start[rows] <= t[rows, None], axis=1)
            self._segment[rows] = np.maximum(passed - 1, 0)
            index = self._base + self._segment
            start = self._start.take(index)
        r = self._slopes.take(index) * (t - start)
        r += self.arrays["values"].take(index)
        return r


class SineRows(ReferenceRows):
    """Sums of `K` sines: `offset` (B,), `amplitudes`, `frequencies`, `phases` (B, K), evaluated
    as [`MultiSine`][platoon_env.reference.MultiSine] does (bitwise)."""

    def __init__(self, spec: SmoothDrive, batch_size: int, components: int):
        shape = (batch_size, components)
        super().__init__(
            spec,
            {
                "offset": np.zeros(batch_size),
                "amplitudes": np.zeros(shape),
                "frequencies": np.zeros(shape),
                "phases": np.zeros(shape),
            },
        )

        self._omega = np.zeros(shape)  # 2 pi f, as MultiSine forms it

    def _write(self, row: int, profile: Reference) -> None:
        for name in ("amplitudes", "frequencies", "phases"):
            self.arrays[name][row] = getattr(profile, name)
        self.arrays["offset"][row] = profile.offset
        self._omega[row] = 2 * np.pi * self.arrays["frequencies"][row]

    def load_state(self, state: dict[str, np.ndarray]) -> None:
        super().load_state(state)
        self._omega[...] = 2 * np.pi * self.arrays["frequencies"]

    def profile(self, row: int) -> MultiSine:
        a = self.arrays
        return MultiSine(
            tuple(a["amplitudes"][row].tolist()),
            tuple(a["frequencies"][row].tolist()),
            float(a["offset"][row]),
            tuple(a["phases"][row].tolist()),
        )

    def __call__(self, t: np.ndarray) -> np.ndarray:
        a = self.arrays
        t = np.asarray(t, dtype=float)
        terms = np.multiply(self._omega, t[:, None])
        np.add(terms, a["phases"], out=terms)
        np.sin(terms, out=terms)
        np.multiply(a["amplitudes"], terms, out=terms)
        r = a["offset"].copy()
        for k in range(terms.shape[1]):  # summed component by component, as MultiSine does
            r += terms[:, k]
        return r


ReferenceSpec = Reference | DrawnReference
"""What a scenario's `reference` may be: a fixed signal or a drawn spec."""

REFERENCES: dict[str, type] = {
    cls.kind: cls
    for cls in (Constant, Step, SquareWave, Sine, MultiSine, PiecewiseLinear, *DRAWN_REFERENCES)
}


def make_reference(spec: ReferenceSpec | str | float | dict[str, Any]) -> ReferenceSpec:
    """A reference from a signal object, a number (constant), a kind name, or a dict.

    `{"kind": "sine", "amplitude": 2.0}` gives `Sine(amplitude=2.0)`, `{"kind":
    "stop_and_go", "levels": (0, 1)}` a drawn spec. An unknown kind or key is a `ValueError`
    listing the valid ones.
    """
    if isinstance(spec, tuple(REFERENCES.values())):
        return spec
    if isinstance(spec, numbers.Real) and not isinstance(spec, (bool, np.bool_)):
        return Constant(_finite("reference", spec))
    if isinstance(spec, str):
        spec = {"kind": spec}
    if not isinstance(spec, dict):
        raise TypeError(
            f"reference must be a number, a kind name, a dict or a signal, got {spec!r}"
        )
    spec = dict(spec)
    kind = spec.pop("kind", "constant")
    if not isinstance(kind, str) or kind not in REFERENCES:
        raise ValueError(f"unknown reference kind {kind!r}; choose one of {sorted(REFERENCES)}")
    cls = REFERENCES[kind]
    valid = [f.name for f in fields(cls) if f.init]
    unknown = sorted(set(spec) - set(valid))
    if unknown:
        raise ValueError(f"unknown key(s) {unknown} for reference {kind!r}; valid keys: {valid}")
    return cls(**spec)
