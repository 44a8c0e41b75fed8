"""Matched input uncertainties f_i(x_i) of the followers.

Each vehicle's uncertainty enters through its input channel ([the plant](../model.md#the-plant)):

```text
dx_i/dt = A_i x_i + b_i (u_i + f_i(x_i)),
```

so `f_i` is a scalar function of the vehicle's own state `x_i = [p_i, v_i]`.
The paper only asks `f_i` to be bounded and Lipschitz. Every family here is a linear
combination of two fixed, bounded, Lipschitz basis functions with two per-vehicle coefficients
`(c1, c2)`:

| name | `f(p, v)` | bound | Lipschitz const |
|---|---|---|---|
| `none` | `0` | `0` | `0` |
| `sin_tanh` | `c1 sin(p) + c2 tanh(v)` (default) | `|c1| + |c2|` | `|c1| + |c2|` |
| `saturation` | `c1 sat(p) + c2 sat(v)` | `|c1| + |c2|` | `|c1| + |c2|` |
| `gaussian` | `c1 exp(-p^2/2) + c2 exp(-v^2/2)` | `|c1| + |c2|` | `0.61 (|c1| + |c2|)` |
| `friction` | `c1 tanh(5 v) + c2 sin(p) cos(v)` | `|c1| + |c2|` | `5 |c1| + |c2|` |

`sat` clips to `[-1, 1]`. The default family and its use with per-vehicle coefficients is an
assumption ([the model](../model.md#assumptions-where-the-paper-is-silent): the paper gives no f_i).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class UncertaintyFamily:
    """A named family `f(p, v) = c1 * g1(p, v) + c2 * g2(p, v)`.

    Attributes
    ----------
    name : str
        Registry name.
    basis : callable or None
        `basis(p, v) -> (g1, g2)`, vectorized over any array shape. `None` for the zero family.
    lipschitz_factor : tuple of float
        Lipschitz constants of `g1` and `g2` (with respect to the Euclidean norm of x).
    description : str
        The formula, for documentation and error messages.
    """

    name: str
    basis: Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]] | None
    lipschitz_factor: tuple[float, float]
    description: str

    def __call__(self, p: np.ndarray, v: np.ndarray, coefficients: np.ndarray) -> np.ndarray:
        """Evaluate `f` element-wise.

        Parameters
        ----------
        p, v : ndarray
            Positions [m] and velocities [m/s], any common shape `S`.
        coefficients : ndarray, shape `S + (2,)`
            Per-vehicle `(c1, c2)`.
        """
        p = np.asarray(p, dtype=float)
        if self.basis is None:
            return np.zeros(np.broadcast(p, v).shape)
        g1, g2 = self.basis(p, np.asarray(v, dtype=float))
        coefficients = np.asarray(coefficients, dtype=float)
        return coefficients[..., 0] * g1 + coefficients[..., 1] * g2

    def bound(self, coefficients: np.ndarray) -> np.ndarray:
        """Supremum of `|f|` over the state space, per vehicle (each basis function is <= 1)."""
        if self.basis is None:
            return np.zeros(np.shape(coefficients)[:-1])
        return np.abs(np.asarray(coefficients, dtype=float)).sum(axis=-1)

    def lipschitz(self, coefficients: np.ndarray) -> np.ndarray:
        """A Lipschitz constant of `f` per vehicle."""
        c = np.abs(np.asarray(coefficients, dtype=float))
        return c[..., 0] * self.lipschitz_factor[0] + c[..., 1] * self.lipschitz_factor[1]


def _sin_tanh(p: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return np.sin(p), np.tanh(v)


def _saturation(p: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return np.clip(p, -1.0, 1.0), np.clip(v, -1.0, 1.0)


def _gaussian(p: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return np.exp(-0.5 * p * p), np.exp(-0.5 * v * v)


def _friction(p: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return np.tanh(5.0 * v), np.sin(p) * np.cos(v)


UNCERTAINTY_FAMILIES: dict[str, UncertaintyFamily] = {
    family.name: family
    for family in (
        UncertaintyFamily("none", None, (0.0, 0.0), "f = 0"),
        UncertaintyFamily("sin_tanh", _sin_tanh, (1.0, 1.0), "f = c1 sin(p) + c2 tanh(v)"),
        UncertaintyFamily(
            "saturation",
            _saturation,
            (1.0, 1.0),
            "f = c1 sat(p) + c2 sat(v), sat = clip to [-1, 1]",
        ),
        UncertaintyFamily(
            "gaussian",
            _gaussian,
            (float(np.exp(-0.5)), float(np.exp(-0.5))),
            "f = c1 exp(-p^2/2) + c2 exp(-v^2/2)",
        ),
        UncertaintyFamily(
            "friction", _friction, (5.0, float(np.sqrt(2.0))), "f = c1 tanh(5 v) + c2 sin(p) cos(v)"
        ),
    )
}


def get_uncertainty_family(name: str) -> UncertaintyFamily:
    """Look up a family by name; an unknown name is a `ValueError` listing the valid ones."""
    try:
        return UNCERTAINTY_FAMILIES[name]
    except (KeyError, TypeError):
        raise ValueError(
            f"unknown uncertainty family {name!r}; choose one of {sorted(UNCERTAINTY_FAMILIES)}"
        ) from None


class Forcing:
    """`(p, v) -> b1 * f(p, v)`, precomputed for the integrator's hot path (picklable).

    `gain` is `b1` per vehicle, so the result is the uncertainty's contribution to the
    acceleration. Use [`make_forcing`][platoon_env.uncertainty.make_forcing], which returns `None`
    for an identically zero forcing so that the integrator can skip it.
    """

    def __init__(self, family: UncertaintyFamily, gain: np.ndarray, coefficients: np.ndarray):
        coefficients = np.asarray(coefficients)
        self.family = family
        self.k1 = gain * coefficients[..., 0]
        self.k2 = gain * coefficients[..., 1]
        self.default = family.name == "sin_tanh"  # the kernels inline this family

    def __call__(self, p: np.ndarray, v: np.ndarray) -> np.ndarray:
        if self.default:  # skip the tuple of the generic path
            return self.k1 * np.sin(p) + self.k2 * np.tanh(v)
        g1, g2 = self.family.basis(p, v)
        return self.k1 * g1 + self.k2 * g2


def make_forcing(
    family: UncertaintyFamily, gain: np.ndarray, coefficients: np.ndarray
) -> Forcing | None:
    """The uncertainty's acceleration `b1 * f`, or `None` when it is identically zero."""
    forcing = Forcing(family, gain, coefficients)
    if family.basis is None or (not forcing.k1.any() and not forcing.k2.any()):
        return None
    return forcing
