"""Reference signals r(t) that drive the leader (the reference model, paper eq. 2).

Every signal is a frozen dataclass, vectorized over time: `signal(t)` takes an array of times
[s] and returns `r` of the same shape. `bound` is `sup |r|` (used for observation bounds).
The paper uses a constant `r` (Theorem 2 needs it); the others are for studies and for
persistent excitation in the ideal-gain checks.
"""

from __future__ import annotations

import itertools
import numbers
from dataclasses import dataclass, field, fields
from typing import Any, ClassVar

import numpy as np

from platoon_env.config import real

MAX_REFERENCE = 1e6
"""Largest magnitude of any reference parameter (values reach the float32 observations)."""


def _finite(name: str, value: Any) -> float:
    """A real number within `+-MAX_REFERENCE` (`TypeError`/`ValueError` naming it)."""
    return real(name, value, -MAX_REFERENCE, MAX_REFERENCE)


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
    """`offset + sum_k amplitude_k sin(2 pi f_k t)`: persistently exciting for adaptation."""

    kind: ClassVar[str] = "multisine"
    is_constant: ClassVar[bool] = False
    amplitudes: tuple[float, ...] = (1.0, 0.5, 0.5)
    frequencies: tuple[float, ...] = (0.05, 0.13, 0.31)
    offset: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(
            self, "amplitudes", tuple(_finite("MultiSine.amplitudes", a) for a in self.amplitudes)
        )
        object.__setattr__(
            self,
            "frequencies",
            tuple(_finite("MultiSine.frequencies", f) for f in self.frequencies),
        )
        object.__setattr__(self, "offset", _finite("MultiSine.offset", self.offset))
        if len(self.amplitudes) != len(self.frequencies) or not self.amplitudes:
            raise ValueError("MultiSine needs as many amplitudes as frequencies (at least one)")

    def __call__(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        r = np.full(t.shape, float(self.offset))
        for a, f in zip(self.amplitudes, self.frequencies):
            r = r + a * np.sin(2 * np.pi * f * t)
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
REFERENCES: dict[str, type] = {
    cls.kind: cls for cls in (Constant, Step, SquareWave, Sine, MultiSine, PiecewiseLinear)
}


def make_reference(spec: Reference | str | float | dict[str, Any]) -> Reference:
    """A reference from a signal object, a number (constant), a kind name, or a dict.

    `{"kind": "sine", "amplitude": 2.0}` gives `Sine(amplitude=2.0)`. An unknown kind or key
    is a `ValueError` listing the valid ones.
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
