"""Typed configuration of the environment (the MDP around the plant), and the checks of every
value a user gives.

Configs are frozen dataclasses: every field has a default, every value is type- and
range-checked, and an unknown key is a `ValueError` (never silently ignored).
[`from_dict`][platoon_env.config.from_dict] builds any config dataclass from a plain dict (RLlib's
`env_config`, a JSON file, keyword arguments). [`real`][platoon_env.config.real],
[`integer`][platoon_env.config.integer] and [`boolean`][platoon_env.config.boolean] are the checks
every public entry of the package uses: a boolean only from a real boolean, a number only from a
real number (numpy scalars welcome, `True` and strings not), finite and in range, or a `TypeError` /
`ValueError` naming the field, the value and what is valid.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np

T = TypeVar("T")


def from_dict(cls: type[T], values: dict[str, Any] | None = None, **kwargs: Any) -> T:
    """`cls(**values, **kwargs)` with unknown keys reported as a `ValueError`."""
    if values is not None and not isinstance(values, dict):
        raise TypeError(f"{cls.__name__} needs a dict of its fields, got {type(values).__name__}")
    merged = {**(values or {}), **kwargs}
    valid = [f.name for f in dataclasses.fields(cls) if f.init]  # type: ignore[arg-type]
    unknown = sorted(set(merged) - set(valid), key=str)
    if unknown:
        raise ValueError(f"unknown {cls.__name__} key(s) {unknown}; valid keys: {valid}")
    return cls(**merged)


def config_of(cls: type[T], value: T | dict[str, Any] | None, name: str) -> T:
    """A `cls` from `value`: itself, `from_dict(cls, value)` for a dict, `cls()` for `None`; a
    `ValueError` naming `name` for anything else."""
    if value is None:
        return cls()
    if isinstance(value, dict):
        return from_dict(cls, value)
    if not isinstance(value, cls):
        article = "an" if cls.__name__[0] in "AEIOU" else "a"
        raise ValueError(
            f"{name} must be {article} {cls.__name__} or a dict, got {type(value).__name__}"
        )
    return value


def replace(config: T, **changes: Any) -> T:
    """`dataclasses.replace` with unknown keys reported as a `ValueError`."""
    return from_dict(type(config), {**dataclasses.asdict(config), **changes})  # type: ignore[call-overload]


def _is_bool(value: Any) -> bool:
    return isinstance(value, (bool, np.bool_))


def real(
    name: str,
    value: Any,
    low: float | None = None,
    high: float | None = None,
    *,
    low_open: bool = False,
    high_open: bool = False,
) -> float:
    """`value` as a float, if it is a real number (int, float or a numpy scalar of either, not
    a bool), finite and in `[low, high]` (open ends where asked); else a `TypeError` or
    `ValueError` naming `name`, the value and the valid range."""
    if _is_bool(value) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be a real number, got {value!r} ({type(value).__name__})")
    x = float(value)
    if not math.isfinite(x):
        raise ValueError(f"{name} must be finite, got {value!r}")
    if (low is not None and (x < low or (low_open and x == low))) or (
        high is not None and (x > high or (high_open and x == high))
    ):
        left = "(" if low_open else "["
        right = ")" if high_open else "]"
        lo = "-inf" if low is None else f"{low:g}"
        hi = "inf" if high is None else f"{high:g}"
        raise ValueError(f"{name} must be in {left}{lo}, {hi}{right}, got {value!r}")
    return x


def integer(name: str, value: Any, low: int | None = None, high: int | None = None) -> int:
    """`value` as an int, if it is an integer (int or numpy integer, not a bool) in
    `[low, high]`; else a `TypeError` or `ValueError` naming `name`."""
    if _is_bool(value) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{name} must be an integer, got {value!r} ({type(value).__name__})")
    k = int(value)
    if (low is not None and k < low) or (high is not None and k > high):
        lo = "-inf" if low is None else str(low)
        hi = "inf" if high is None else str(high)
        raise ValueError(f"{name} must be an integer in [{lo}, {hi}], got {value!r}")
    return k


def boolean(name: str, value: Any) -> bool:
    """`value` as a bool, if it is one (`bool` or `numpy.bool_`: no string, no number)."""
    if not _is_bool(value):
        raise TypeError(
            f"{name} must be True or False, got {value!r} ({type(value).__name__}); strings "
            "and numbers are not booleans"
        )
    return bool(value)


def _set(obj: Any, name: str, value: Any) -> None:
    object.__setattr__(obj, name, value)


MAX_MAGNITUDE = 1e30
"""Largest `u_max` and `divergence_bound` [SI units]: float32 observations hold them."""

MAX_STEPS = 10**9
"""Most env steps an episode may have (`max_cycles`)."""
MAX_COST = 1e30
"""Largest running cost a config may allow per second (rewards must fit float32, ~3.4e38, over
any horizon: with `MAX_STEPS` steps the sum of any episode's rewards stays below 1e39)."""

TERMINATION_PENALTIES = ("horizon",)
"""Named termination penalties (`EnvConfig.termination_penalty`); else a number."""


@dataclass(frozen=True)
class EnvConfig:
    """Settings of the decision process around the plant.

    Attributes
    ----------
    control_period : float
        Sampling period [s] of the controllers; inputs are held over it (default 0.01, an
        assumption: [the model](../model.md#assumptions-where-the-paper-is-silent)).
    substeps : int
        RK4 steps per control period.
    action_repeat : int
        Control periods per env step: a learning agent's decision period is
        `action_repeat * control_period`. The baseline uses 1.
    horizon : float
        Episode length [s]; `max_cycles = round(horizon / (action_repeat * control_period))`
        unless `max_cycles` is given to the env.
    u_max : float
        Input bound: an action `a` in [-1, 1] is the input `u = u_max * a`; at most
        [`MAX_MAGNITUDE`][platoon_env.config.MAX_MAGNITUDE], like `divergence_bound` (both appear in
        float32 observations).
    position_weight, velocity_weight : float
        Weights of the local synchronization error `e_i = sum_j a_ij (x_i - x_j)` in the
        running cost, each component through
        [`error_cost`][platoon_env.config.EnvConfig.error_cost].
    error_scale : float or None
        Where the running cost of an error saturates [m and m/s]: a component `e` costs
        `rho(e) = e^2 s^2 / (s^2 + e^2)` (Geman-McClure), about `e^2` for `|e| << s`, at
        least `e^2 / 2` up to `|e| = s`, and never more than `s^2`. Default 5, about half the
        MRAC's largest excursion, so that a synchronizing transient is costed almost
        quadratically while the costliest step within the bound, and with it the termination
        penalty, stays within a few hundred times a good policy's return (rewards bounded
        like dm_control's). `None`: the plain quadratic `e^2` of the first release.
    effort_weight : float
        Weight of `u_i^2` in the running cost.
    divergence_bound : float
        The episode terminates when any `|p|` or `|v|` exceeds this (or is not finite).
        Default 50: the MRAC baseline's largest excursion on the tasks where it synchronizes
        is about 11 (measured, README), so a controller that keeps the platoon together never
        meets it.
    termination_penalty : "horizon" or float
        The reward of a step that terminates (divergence). `"horizon"` (default): the most
        the rest of the episode could cost within the bound, `-c_i (T - t)` for agent `i`,
        where `t` is the step's start, `T` the horizon and `c_i = (w_p + w_v)
        rho(2 bound d_i) + w_u u_max^2` the largest running cost the bound allows (`|e_i| <=
        2 bound d_i`, `d_i` the in-degree): from any step on, diverging returns no more than
        any way of staying within the bound, so ending an episode early never pays. A number
        `p >= 0`: the step's own reward (floored at float32's lowest) minus `p` (`0`: no
        penalty, the first release's MDP).
    reward_scale : float
        Multiplies every reward (the penalty included); > 0.
    """

    control_period: float = 0.01
    substeps: int = 1
    action_repeat: int = 1
    horizon: float = 40.0
    u_max: float = 50.0
    position_weight: float = 1.0
    velocity_weight: float = 1.0
    effort_weight: float = 1e-3
    error_scale: float | None = 5.0
    divergence_bound: float = 50.0
    termination_penalty: float | str = "horizon"
    reward_scale: float = 1.0

    def __post_init__(self) -> None:
        _set(
            self,
            "control_period",
            real("control_period", self.control_period, 0, 1e6, low_open=True),
        )
        _set(self, "substeps", integer("substeps", self.substeps, 1, 10_000))
        _set(self, "action_repeat", integer("action_repeat", self.action_repeat, 1, 100_000))
        _set(self, "horizon", real("horizon", self.horizon, 0, 1e7, low_open=True))
        _set(self, "u_max", real("u_max", self.u_max, 0, MAX_MAGNITUDE, low_open=True))
        for name in ("position_weight", "velocity_weight", "effort_weight"):
            _set(self, name, real(name, getattr(self, name), 0, 1e12))
        if self.error_scale is not None:
            _set(
                self,
                "error_scale",
                real("error_scale", self.error_scale, 0, MAX_MAGNITUDE, low_open=True),
            )
        _set(
            self,
            "divergence_bound",
            real("divergence_bound", self.divergence_bound, 0, MAX_MAGNITUDE, low_open=True),
        )
        penalty = self.termination_penalty
        if isinstance(penalty, str):
            if penalty not in TERMINATION_PENALTIES:
                raise ValueError(
                    f"termination_penalty must be one of {list(TERMINATION_PENALTIES)} or a "
                    f"number >= 0, got {penalty!r}"
                )
        else:
            _set(self, "termination_penalty", real("termination_penalty", penalty, 0, 1e30))
        _set(self, "reward_scale", real("reward_scale", self.reward_scale, 0, 1e12, low_open=True))
        if self.horizon < self.decision_period:
            raise ValueError(
                f"horizon {self.horizon} s is shorter than one decision period "
                f"({self.decision_period} s)"
            )
        steps = self.horizon / self.decision_period
        if not steps <= MAX_STEPS:
            raise ValueError(
                f"horizon {self.horizon:g} s at a decision period of {self.decision_period:g} s "
                f"is {steps:.3g} steps; at most {MAX_STEPS:g} (raise control_period or "
                "action_repeat, or shorten the horizon)"
            )
        effort = self.effort_weight * self.u_max * self.u_max
        if not effort <= MAX_COST:
            raise ValueError(
                f"effort_weight * u_max**2 = {effort:.3g} per second; at most {MAX_COST:g} "
                "(rewards must stay finite in float32)"
            )

    @property
    def decision_period(self) -> float:
        """Duration [s] of one env step."""
        return self.action_repeat * self.control_period

    @property
    def max_cycles(self) -> int:
        """Env steps in an episode of `horizon` seconds."""
        return max(1, round(self.horizon / self.decision_period))

    def error_cost(self, error: np.ndarray) -> np.ndarray:
        """The running cost `rho(e)` of an error component (before its weight): `e^2 s^2 /
        (s^2 + e^2)` with `s = error_scale`, or `e^2` when `error_scale` is None."""
        sq = np.square(np.asarray(error, dtype=np.float64))
        if self.error_scale is None:
            return sq
        s2 = self.error_scale * self.error_scale
        return sq * s2 / (s2 + sq)

    def running_cost_bound(self, degree: np.ndarray) -> np.ndarray:
        """The largest running cost per second within the divergence bound, per agent of
        in-degree `degree` (sum of its link weights): `(w_p + w_v) rho(2 bound d) + w_u
        u_max^2` (`|x| <= bound` gives `|e_i| <= 2 bound d_i`, `|u| <= u_max`, and
        `rho` grows with `|e|`)."""
        e = 2.0 * self.divergence_bound * np.asarray(degree, dtype=np.float64)
        return (self.position_weight + self.velocity_weight) * self.error_cost(e) + (
            self.effort_weight * self.u_max * self.u_max
        )
