"""Typed configuration of the environment (the MDP around the plant).

Configs are frozen dataclasses: every field has a default, every value is range-checked, and an
unknown key is a ``ValueError`` (never silently ignored). :func:`from_dict` builds any config
dataclass from a plain dict (RLlib's ``env_config``, a JSON file, keyword arguments).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, TypeVar

T = TypeVar("T")


def from_dict(cls: type[T], values: dict[str, Any] | None = None, **kwargs: Any) -> T:
    """``cls(**values, **kwargs)`` with unknown keys reported as a ``ValueError``."""
    merged = {**(values or {}), **kwargs}
    valid = [f.name for f in dataclasses.fields(cls) if f.init]  # type: ignore[arg-type]
    unknown = sorted(set(merged) - set(valid))
    if unknown:
        raise ValueError(f"unknown {cls.__name__} key(s) {unknown}; valid keys: {valid}")
    return cls(**merged)


def replace(config: T, **changes: Any) -> T:
    """``dataclasses.replace`` with unknown keys reported as a ``ValueError``."""
    return from_dict(type(config), {**dataclasses.asdict(config), **changes})  # type: ignore[call-overload]


def _positive(name: str, value: float, *, allow_zero: bool = False) -> None:
    if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    if value < 0 or (value == 0 and not allow_zero):
        raise ValueError(f"{name} must be {'>= 0' if allow_zero else '> 0'}, got {value!r}")


def _positive_int(name: str, value: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be an integer >= 1, got {value!r}")


MAX_MAGNITUDE = 1e30
"""Largest ``u_max`` and ``divergence_bound`` [SI units]: float32 observations hold them."""


@dataclass(frozen=True)
class EnvConfig:
    """Settings of the decision process around the plant.

    Attributes
    ----------
    control_period : float
        Sampling period [s] of the controllers; inputs are held over it (default 0.01, SPEC
        section 3).
    substeps : int
        RK4 steps per control period.
    action_repeat : int
        Control periods per env step: a learning agent's decision period is
        ``action_repeat * control_period`` (SPEC section 5). The baseline uses 1.
    horizon : float
        Episode length [s]; ``max_cycles = round(horizon / (action_repeat * control_period))``
        unless ``max_cycles`` is given to the env.
    u_max : float
        Input bound: an action ``a`` in [-1, 1] is the input ``u = u_max * a``; at most
        :data:`MAX_MAGNITUDE`, like ``divergence_bound`` (both appear in float32 observations).
    position_weight, velocity_weight : float
        Weights of the squared local synchronization error ``e_i = sum_j a_ij (x_i - x_j)`` in
        the running cost.
    effort_weight : float
        Weight of ``u_i^2`` in the running cost.
    divergence_bound : float
        The episode terminates when any ``|p|`` or ``|v|`` exceeds this (or is not finite).
    """

    control_period: float = 0.01
    substeps: int = 1
    action_repeat: int = 1
    horizon: float = 40.0
    u_max: float = 50.0
    position_weight: float = 1.0
    velocity_weight: float = 1.0
    effort_weight: float = 1e-3
    divergence_bound: float = 1e3

    def __post_init__(self) -> None:
        _positive("control_period", self.control_period)
        _positive_int("substeps", self.substeps)
        _positive_int("action_repeat", self.action_repeat)
        _positive("horizon", self.horizon)
        _positive("u_max", self.u_max)
        for name in ("position_weight", "velocity_weight", "effort_weight"):
            _positive(name, getattr(self, name), allow_zero=True)
        _positive("divergence_bound", self.divergence_bound)
        for name in ("u_max", "divergence_bound"):  # both are observed, in float32
            if getattr(self, name) > MAX_MAGNITUDE:
                raise ValueError(
                    f"{name} must be <= {MAX_MAGNITUDE:g} (observations are float32), "
                    f"got {getattr(self, name)!r}"
                )
        if self.horizon < self.decision_period:
            raise ValueError(
                f"horizon {self.horizon} s is shorter than one decision period "
                f"({self.decision_period} s)"
            )

    @property
    def decision_period(self) -> float:
        """Duration [s] of one env step."""
        return self.action_repeat * self.control_period

    @property
    def max_cycles(self) -> int:
        """Env steps in an episode of ``horizon`` seconds."""
        return max(1, round(self.horizon / self.decision_period))
