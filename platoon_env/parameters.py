"""The two contracts between the environment and its controllers: the true plant and what a
controller may know of it.

[`PlantParameters`][platoon_env.parameters.PlantParameters] is the true platoon ([the
plant](../model.md#the-plant)), unknown to the controller; the engine integrates it and only the
privileged `oracle` comparison controller reads it.
[`KnownParameters`][platoon_env.parameters.KnownParameters] is what the paper lets a controller
know: its input gain `b_i` (hence `sgn k*_ri = +1`), the reference model and the sampling period.
Both are plain data: the engine ([`platoon_env.engine`][platoon_env.engine]) writes them, the
baselines read them, and neither side imports the other.

Vehicle `i` (0 = leader, 1..N = followers), state `x_i = [p_i, v_i]`:

```text
dx_i/dt = A_i x_i + b_i (u_i + f_i(x_i)),    A_i = [[0, 1], [a1_i, a2_i]],    b_i = [0, b1_i]
```

and the leader is the reference model `dx_0/dt = A_0 x_0 + b_0 r(t)` (`f_0 = 0`,
`u_0 = r`). Arrays carry the leader at index 0 along the vehicle axis, so that `a1[..., i]` is
vehicle `i` of the paper's Table I, and any number of leading batch axes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from platoon_env.observations import ObservationLayout
from platoon_env.uncertainty import UncertaintyFamily


@dataclass(frozen=True, eq=False)
class PlantParameters:
    """True parameters of one platoon or a batch of platoons (unknown to the controller).

    Attributes
    ----------
    a1, a2 : ndarray, shape (..., N+1)
        Second row of `A_i` [1/s^2, 1/s]; index 0 is the leader.
    b1 : ndarray, shape (..., N+1)
        Input gain [m/s^2 per unit input]; `> 0` for every vehicle (`sgn k*_ri = +1`).
    x0 : ndarray, shape (..., N+1, 2)
        Initial states `[p, v]`.
    family : UncertaintyFamily
        Shape of `f_i` (see [`platoon_env.uncertainty`][platoon_env.uncertainty]).
    coefficients : ndarray, shape (..., N+1, 2)
        `(c1, c2)` of `f_i` per vehicle; row 0 (the leader) is zero.
    """

    a1: np.ndarray
    a2: np.ndarray
    b1: np.ndarray
    x0: np.ndarray
    family: UncertaintyFamily
    coefficients: np.ndarray

    def __post_init__(self) -> None:
        shape = np.shape(self.a1)
        for name in ("a2", "b1"):
            if np.shape(getattr(self, name)) != shape:
                raise ValueError(
                    f"{name} has shape {np.shape(getattr(self, name))}, a1 has {shape}"
                )
        if np.shape(self.x0) != (*shape, 2) or np.shape(self.coefficients) != (*shape, 2):
            raise ValueError(f"x0 and coefficients must have shape {(*shape, 2)}")
        for name in ("a1", "a2", "b1", "x0", "coefficients"):
            if not np.isfinite(getattr(self, name)).all():
                raise ValueError(f"plant parameter {name} must be finite")
        if not (np.asarray(self.b1) > 0).all():
            raise ValueError("b1 must be > 0 for every vehicle (the paper assumes sgn k*_r = +1)")
        if np.any(np.asarray(self.coefficients)[..., 0, :]):
            raise ValueError("the leader (index 0) has no uncertainty: its coefficients must be 0")

    @property
    def n_followers(self) -> int:
        return np.shape(self.a1)[-1] - 1

    @property
    def A(self) -> np.ndarray:
        """State matrices, shape (..., N+1, 2, 2)."""
        a = np.zeros((*np.shape(self.a1), 2, 2))
        a[..., 0, 1] = 1.0
        a[..., 1, 0] = self.a1
        a[..., 1, 1] = self.a2
        return a

    @property
    def b(self) -> np.ndarray:
        """Input vectors, shape (..., N+1, 2)."""
        b = np.zeros((*np.shape(self.b1), 2))
        b[..., 1] = self.b1
        return b

    def uncertainty(self, x: np.ndarray) -> np.ndarray:
        """`f_i(x_i)` for states `x` of shape (..., N+1, 2); returns shape (..., N+1)."""
        x = np.asarray(x, dtype=float)
        return self.family(x[..., 0], x[..., 1], self.coefficients)

    def derivative(self, x: np.ndarray, u: np.ndarray, r: np.ndarray | float) -> np.ndarray:
        """`dx/dt` of every vehicle, in a form `scipy.integrate.solve_ivp` can use.

        Parameters
        ----------
        x : ndarray, shape (..., N+1, 2)
            States; index 0 is the leader.
        u : ndarray, shape (..., N)
            Followers' inputs.
        r : float or ndarray, shape (...)
            The leader's input (the reference).
        """
        x = np.asarray(x, dtype=float)
        inputs = np.concatenate(
            [np.broadcast_to(np.asarray(r, dtype=float)[..., None], (*np.shape(u)[:-1], 1)), u],
            axis=-1,
        )
        dx = np.empty_like(x)
        dx[..., 0] = x[..., 1]
        dx[..., 1] = (
            self.a1 * x[..., 0] + self.a2 * x[..., 1] + self.b1 * (inputs + self.uncertainty(x))
        )
        return dx

    def astype(self, dtype: np.dtype) -> PlantParameters:
        return PlantParameters(
            *(np.asarray(getattr(self, k), dtype=dtype) for k in ("a1", "a2", "b1", "x0")),
            family=self.family,
            coefficients=np.asarray(self.coefficients, dtype=dtype),
        )

    def __getitem__(self, index: int | slice | np.ndarray) -> PlantParameters:
        """Select platoons along the (single) batch axis."""
        return PlantParameters(
            self.a1[index],
            self.a2[index],
            self.b1[index],
            self.x0[index],
            self.family,
            self.coefficients[index],
        )

    def followers(self, n: int) -> PlantParameters:
        """The leader and the first `n` followers (drops the padding of a smaller platoon)."""
        return PlantParameters(
            self.a1[..., : n + 1],
            self.a2[..., : n + 1],
            self.b1[..., : n + 1],
            self.x0[..., : n + 1, :],
            self.family,
            self.coefficients[..., : n + 1, :],
        )


def stack_plants(plants: list[PlantParameters]) -> PlantParameters:
    """Stack single-platoon parameters of one family into a batch (new leading axis)."""
    family = plants[0].family
    if any(p.family is not family for p in plants):
        raise ValueError("a batch of platoons must share one uncertainty family")
    return PlantParameters(
        *(np.stack([getattr(p, k) for p in plants]) for k in ("a1", "a2", "b1", "x0")),
        family=family,
        coefficients=np.stack([p.coefficients for p in plants]),
    )


@dataclass(frozen=True, eq=False)
class KnownParameters:
    """What the paper lets a controller know (everything else about the plant is unknown).

    Attributes
    ----------
    b1 : ndarray, shape (..., N)
        Followers' input gains `b_i = [0, b1_i]` (known, hence `sgn k*_ri = +1`).
    leader_a1, leader_a2, leader_b1 : ndarray, shape (...)
        The reference model `A_0 = [[0, 1], [a1_0, a2_0]]`, `b_0 = [0, b1_0]` (a design
        choice, known to every follower).
    control_period : float
        Sampling period [s] of the controller.
    u_max : float
        Input bound (an action `a` is the input `u_max * a`).
    layout : ObservationLayout
        Where each quantity sits in the observation.
    active : ndarray of bool, shape (..., N), or None
        Which followers exist in the episode (a batch of platoons of drawn sizes pads the
        smaller ones; their observations are zero and their actions ignored). `None`: all.
    """

    b1: np.ndarray
    leader_a1: np.ndarray
    leader_a2: np.ndarray
    leader_b1: np.ndarray
    control_period: float
    u_max: float
    layout: ObservationLayout
    active: np.ndarray | None = None

    @property
    def is_batched(self) -> bool:
        return np.ndim(self.b1) == 2

    @property
    def active_followers(self) -> np.ndarray:
        """`active`, with `None` spelled out (all True), shape of `b1`."""
        if self.active is None:
            return np.ones(np.shape(self.b1), dtype=bool)
        return np.asarray(self.active)

    def batched(self) -> KnownParameters:
        """The same with a leading batch axis of size 1 (unchanged if already batched)."""
        if self.is_batched:
            return self
        return self._map(lambda x: np.asarray(x)[None])

    def __getitem__(self, index: int) -> KnownParameters:
        return self._map(lambda x: x[index])

    def followers(self, n: int) -> KnownParameters:
        """The first `n` followers of every platoon (drops the padding of a smaller one)."""
        return KnownParameters(
            self.b1[..., :n],
            self.leader_a1,
            self.leader_a2,
            self.leader_b1,
            self.control_period,
            self.u_max,
            self.layout,
            None if self.active is None else self.active[..., :n],
        )

    def _map(self, f) -> KnownParameters:
        return KnownParameters(
            f(self.b1),
            f(self.leader_a1),
            f(self.leader_a2),
            f(self.leader_b1),
            self.control_period,
            self.u_max,
            self.layout,
            None if self.active is None else f(self.active),
        )
