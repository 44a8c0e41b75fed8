"""The platoon plant (SPEC section 1) and its fixed-step RK4 integrator.

Vehicle ``i`` (0 = leader, 1..N = followers), state ``x_i = [p_i, v_i]``:

.. math::

    \\dot x_i = A_i x_i + b_i (u_i + f_i(x_i)), \\qquad
    A_i = \\begin{bmatrix} 0 & 1 \\\\ a_{1i} & a_{2i} \\end{bmatrix}, \\quad
    b_i = \\begin{bmatrix} 0 \\\\ b_{1i} \\end{bmatrix},

and the leader is the reference model :math:`\\dot x_0 = A_0 x_0 + b_0 r(t)` (``f_0 = 0``,
``u_0 = r``). Every array here carries the leader at index 0 along the vehicle axis, so that
``a1[..., i]`` is vehicle ``i`` of the paper's Table I, and any number of leading batch axes
(one platoon: none; a batch of ``B`` platoons: one).

Inputs of the followers are held constant over a control period (zero-order hold); the reference
``r(t)`` is evaluated at the RK4 stage times, the first and the last a hair (:data:`_INSIDE` of a
substep) inside the substep: a jump of ``r`` at a substep boundary (a step at ``t = 5`` s, a square
wave) then acts on the substep it starts, as in the exact solution, whatever the rounding of ``t``
(evaluated exactly at the end, it would leak ``h/6`` of the jump into the substep before). Jumps
strictly inside a substep cost accuracy (O(h) there), as for any fixed-step method.
:meth:`PlantParameters.derivative` is the same
right-hand side in a form that ``scipy.integrate.solve_ivp`` can use, so anyone can integrate the
plant independently (the tests do).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from platoon_env.reference import Reference
from platoon_env.uncertainty import UncertaintyFamily, make_forcing

_INSIDE = 1e-6
"""Offset of the first and last RK4 stage times into the substep, as a fraction of it."""


@dataclass(frozen=True, eq=False)
class PlantParameters:
    """True parameters of one platoon or a batch of platoons (unknown to the controller).

    Attributes
    ----------
    a1, a2 : ndarray, shape (..., N+1)
        Second row of ``A_i`` [1/s^2, 1/s]; index 0 is the leader.
    b1 : ndarray, shape (..., N+1)
        Input gain [m/s^2 per unit input]; ``> 0`` for every vehicle (``sgn k*_ri = +1``).
    x0 : ndarray, shape (..., N+1, 2)
        Initial states ``[p, v]``.
    family : UncertaintyFamily
        Shape of ``f_i`` (see :mod:`platoon_env.uncertainty`).
    coefficients : ndarray, shape (..., N+1, 2)
        ``(c1, c2)`` of ``f_i`` per vehicle; row 0 (the leader) is zero.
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
        """``f_i(x_i)`` for states ``x`` of shape (..., N+1, 2); returns shape (..., N+1)."""
        x = np.asarray(x, dtype=float)
        return self.family(x[..., 0], x[..., 1], self.coefficients)

    def derivative(self, x: np.ndarray, u: np.ndarray, r: np.ndarray | float) -> np.ndarray:
        """``dx/dt`` of every vehicle.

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


class RK4Integrator:
    """Fixed-step RK4 of a batch of platoons under zero-order-hold inputs.

    The state is kept component-major and flat, ``p`` and ``v`` each one contiguous array over
    all vehicles of all platoons, so that every operation of the step is one numpy call (and
    the arithmetic of a vehicle does not depend on the batch it is in).

    Parameters
    ----------
    plant : PlantParameters
        With one batch axis: arrays of shape (B, N+1).
    reference : Reference
        ``r(t)``, evaluated at the stage times (a constant is evaluated once).
    control_period : float
        Duration [s] an input is held.
    substeps : int
        RK4 steps per control period.
    dtype : numpy dtype
        float64 (default) or float32.
    """

    def __init__(
        self,
        plant: PlantParameters,
        reference: Reference,
        control_period: float,
        substeps: int = 1,
        dtype: np.dtype = np.float64,
    ):
        self.dtype = np.dtype(dtype)
        self.control_period = float(control_period)
        self.substeps = int(substeps)
        self.reference = reference
        self.batch_size, self.n_vehicles = np.shape(plant.a1)
        self.set_plant(plant)
        size = self.batch_size * self.n_vehicles
        self._p = np.zeros(size, dtype=self.dtype)
        self._v = np.zeros(size, dtype=self.dtype)
        self.steps = np.zeros(self.batch_size, dtype=np.int64)  # control periods since reset
        h = self.control_period / self.substeps
        # Step constants as arrays: numpy multiplies two small arrays faster than an array and
        # a scalar, and for small batches the step is dominated by per-call overhead.
        self._hh, self._h, self._h6, self._two = (
            np.full(size, c, dtype=self.dtype) for c in (0.5 * h, h, h / 6.0, 2.0)
        )

    def set_plant(self, plant: PlantParameters, index: np.ndarray | None = None) -> None:
        """Install (or, with ``index``, replace some platoons of) the plant parameters."""
        if index is None:
            self.plant = plant.astype(self.dtype)
        else:
            merged = {
                k: np.array(getattr(self.plant, k))
                for k in ("a1", "a2", "b1", "x0", "coefficients")
            }
            for k in merged:
                merged[k][index] = getattr(plant, k)
            self.plant = PlantParameters(family=self.plant.family, **merged)
        plant = self.plant
        self._a1 = plant.a1.ravel()
        self._a2 = plant.a2.ravel()
        self._b1_leader = plant.b1[:, 0].copy()
        self._b1_followers = plant.b1[:, 1:].copy()
        self._forcing = make_forcing(
            plant.family, plant.b1.ravel(), plant.coefficients.reshape(-1, 2)
        )
        # b1 * input, held over a period; the leader's entries are b1_0 r for a constant r.
        self._drive_held = np.zeros(plant.a1.size, dtype=self.dtype)
        if self.reference.is_constant:
            self._drive_held.reshape(self.batch_size, -1)[:, 0] = (
                self._b1_leader * self.reference.value
            )

    def reset(self, index: np.ndarray | None = None) -> None:
        """Put platoons (all, or those in ``index``) at their initial states and time 0."""
        sel = slice(None) if index is None else index
        self.p[sel] = self.plant.x0[sel, :, 0]
        self.v[sel] = self.plant.x0[sel, :, 1]
        self.steps[sel] = 0

    @property
    def p(self) -> np.ndarray:
        """Positions, shape (B, N+1) (a view of the state)."""
        return self._p.reshape(self.batch_size, self.n_vehicles)

    @property
    def v(self) -> np.ndarray:
        """Velocities, shape (B, N+1) (a view of the state)."""
        return self._v.reshape(self.batch_size, self.n_vehicles)

    @property
    def t(self) -> np.ndarray:
        """Time since reset [s] of every platoon, ``steps * control_period`` (float64)."""
        return self.steps * self.control_period

    @property
    def state(self) -> np.ndarray:
        """States ``[p, v]`` of every vehicle, shape (B, N+1, 2) (a copy)."""
        return np.stack([self.p, self.v], axis=-1)

    def _drive(self, b1u: np.ndarray, t: np.ndarray) -> np.ndarray:
        """``b1 * input`` at times ``t`` (B,), the leader's entries set to ``b1_0 r(t)``."""
        drive = b1u.copy()
        drive.reshape(self.batch_size, -1)[:, 0] = self._b1_leader * self.reference(t)
        return drive

    def step(self, u: np.ndarray) -> None:
        """Advance every platoon by one control period with followers' inputs ``u`` (B, N) held."""
        hh, h, h6, two = self._hh, self._h, self._h6, self._two
        a1, a2 = self._a1, self._a2
        forcing = self._forcing
        b1u = self._drive_held
        np.multiply(self._b1_followers, u, out=b1u.reshape(self.batch_size, -1)[:, 1:])
        constant_r = self.reference.is_constant
        # The default family inlined: saves a call per stage on the hot path.
        sin_tanh = forcing is not None and forcing._default
        if sin_tanh:
            c1, c2 = forcing.k1, forcing.k2
        p, v = self._p, self._v
        if not constant_r:
            t = self.t
            h_t = self.control_period / self.substeps
        for _ in range(self.substeps):
            if constant_r:
                d1 = d2 = d4 = b1u
            else:
                d1 = self._drive(b1u, t + _INSIDE * h_t)
                d2 = self._drive(b1u, t + 0.5 * h_t)
                d4 = self._drive(b1u, t + (1.0 - _INSIDE) * h_t)
                t = t + h_t
            # Stage accelerations k_i; each stage's position derivative is its velocity.
            if sin_tanh:
                k1 = a1 * p + a2 * v + d1 + c1 * np.sin(p) + c2 * np.tanh(v)
                p2 = p + hh * v
                v2 = v + hh * k1
                k2 = a1 * p2 + a2 * v2 + d2 + c1 * np.sin(p2) + c2 * np.tanh(v2)
                p3 = p + hh * v2
                v3 = v + hh * k2
                k3 = a1 * p3 + a2 * v3 + d2 + c1 * np.sin(p3) + c2 * np.tanh(v3)
                p4 = p + h * v3
                v4 = v + h * k3
                k4 = a1 * p4 + a2 * v4 + d4 + c1 * np.sin(p4) + c2 * np.tanh(v4)
            else:
                k1 = a1 * p + a2 * v + d1
                if forcing is not None:
                    k1 += forcing(p, v)
                p2 = p + hh * v
                v2 = v + hh * k1
                k2 = a1 * p2 + a2 * v2 + d2
                if forcing is not None:
                    k2 += forcing(p2, v2)
                p3 = p + hh * v2
                v3 = v + hh * k2
                k3 = a1 * p3 + a2 * v3 + d2
                if forcing is not None:
                    k3 += forcing(p3, v3)
                p4 = p + h * v3
                v4 = v + h * k3
                k4 = a1 * p4 + a2 * v4 + d4
                if forcing is not None:
                    k4 += forcing(p4, v4)
            p = p + h6 * (v + two * (v2 + v3) + v4)
            v = v + h6 * (k1 + two * (k2 + k3) + k4)
        self._p, self._v = p, v
        self.steps += 1  # t = steps * period exactly: no drift from adding h again and again
