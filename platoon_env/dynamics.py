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
from typing import ClassVar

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
    followers_first : bool
        Order of the flat state. ``False`` (default): platoon by platoon, leader first (entry
        ``b (N+1) + k`` is vehicle ``k`` of platoon ``b``; :attr:`p` and :attr:`v` are views).
        ``True``: every follower first, platoon by platoon (entry ``b N + k - 1``), then the
        ``B`` leaders (entry ``B N + b``), so that the followers form one contiguous (B, N)
        block (:attr:`p` and :attr:`v` are then copies). The arithmetic is element-wise, so
        the order changes no result.
    """

    def __init__(
        self,
        plant: PlantParameters,
        reference: Reference,
        control_period: float,
        substeps: int = 1,
        dtype: np.dtype = np.float64,
        followers_first: bool = False,
    ):
        self.dtype = np.dtype(dtype)
        self.control_period = float(control_period)
        self.substeps = int(substeps)
        self.reference = reference
        self.followers_first = bool(followers_first)
        self.batch_size, self.n_vehicles = np.shape(plant.a1)
        self._inplace_stop: int | None = None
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
        self._a1 = self._flat(plant.a1)
        self._a2 = self._flat(plant.a2)
        self._b1_leader = plant.b1[:, 0].copy()
        self._b1_followers = plant.b1[:, 1:].copy()
        self._forcing = make_forcing(
            plant.family,
            self._flat(plant.b1),
            np.stack([self._flat(plant.coefficients[..., k]) for k in (0, 1)], axis=-1),
        )
        # b1 * input, held over a period; the leader's entries are b1_0 r for a constant r.
        self._drive_held = np.zeros(plant.a1.size, dtype=self.dtype)
        self._drive_followers = self._followers(self._drive_held)
        if self.reference.is_constant:
            self._leaders(self._drive_held)[...] = self._b1_leader * self.reference.value
        self._chunks = None  # views for step_inplace, made on first use
        self._stack = None  # buffers of _step_stacked, made on first use
        self._owns_plant = False  # set_plant_rows copies the plant before writing into it

    # -- flat layout -----------------------------------------------------------------------------
    def _flat(self, x: np.ndarray) -> np.ndarray:
        """Per-vehicle values (B, N+1) in the order of the flat state (a view if possible)."""
        if self.followers_first:
            return np.concatenate([x[:, 1:].ravel(), x[:, 0]])
        return x.ravel()

    def _followers(self, flat: np.ndarray) -> np.ndarray:
        """The followers' entries of a flat per-vehicle array, as a (B, N) view."""
        b = self.batch_size
        if self.followers_first:
            return flat[: flat.size - b].reshape(b, -1)
        return flat.reshape(b, -1)[:, 1:]

    def _leaders(self, flat: np.ndarray) -> np.ndarray:
        """The leaders' entries of a flat per-vehicle array, as a (B,) view."""
        b = self.batch_size
        if self.followers_first:
            return flat[flat.size - b :]
        return flat.reshape(b, -1)[:, 0]

    def reset(self, index: np.ndarray | None = None) -> None:
        """Put platoons (all, or those in ``index``) at their initial states and time 0."""
        sel = slice(None) if index is None else index
        x0 = self.plant.x0
        if self.followers_first:
            for k, x in enumerate((self._p, self._v)):
                self._followers(x)[sel] = x0[sel, 1:, k]
                self._leaders(x)[sel] = x0[sel, 0, k]
        else:
            self.p[sel] = x0[sel, :, 0]
            self.v[sel] = x0[sel, :, 1]
        self.steps[sel] = 0

    @property
    def p(self) -> np.ndarray:
        """Positions, shape (B, N+1) (a view of the state; a copy if ``followers_first``)."""
        if self.followers_first:
            return np.concatenate([self._leaders(self._p)[:, None], self._followers(self._p)], 1)
        return self._p.reshape(self.batch_size, self.n_vehicles)

    @property
    def v(self) -> np.ndarray:
        """Velocities, shape (B, N+1) (a view of the state; a copy if ``followers_first``)."""
        if self.followers_first:
            return np.concatenate([self._leaders(self._v)[:, None], self._followers(self._v)], 1)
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
        self._leaders(drive)[...] = self._b1_leader * self.reference(t)
        return drive

    def step(self, u: np.ndarray) -> None:
        """Advance every platoon by one control period with followers' inputs ``u`` (B, N) held."""
        hh, h, h6, two = self._hh, self._h, self._h6, self._two
        a1, a2 = self._a1, self._a2
        forcing = self._forcing
        b1u = self._drive_held
        np.multiply(self._b1_followers, u, out=self._drive_followers)
        constant_r = self.reference.is_constant
        if forcing is not None and forcing._default:
            self._step_stacked(b1u, constant_r)
            return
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

    def _step_stacked(self, b1u: np.ndarray, constant_r: bool) -> None:
        """:meth:`step` for the default family (``c1 sin p + c2 tanh v``), bitwise the same.

        Small batches (the ParallelEnv) pay per numpy call, not per element, so the stages are
        stacked to take fewer calls (40 instead of 64 per RK4 step, with views made once):
        stage ``s`` lives in the rows ``[p_s, v_s, sin p_s, tanh v_s, k_s]`` of one buffer, so
        that one multiply by the rows ``[a1, a2, c1, c2]`` forms every product of the
        acceleration and the rows ``[v_s, k_s]`` (a strided view) are the stage's derivative.
        Every element still goes through the operations of the unstacked formula in the same
        order (tested bitwise against :meth:`step_inplace`):
        ``(((a1 p + a2 v) + d) + c1 sin p) + c2 tanh v``.
        """
        if self._stack is None:
            self._make_stack()
        x, stages, derivs, (a1p, a2v, c1s, c2t), coef, prod, acc_sum, h6, two = self._stack
        mul, add, sin, tanh = np.multiply, np.add, np.sin, np.tanh
        x[0] = self._p
        x[1] = self._v
        if constant_r:
            drives = (b1u, b1u, b1u, b1u)
        else:
            t = self.t
            h_t = self.control_period / self.substeps
        for sub in range(self.substeps):
            if not constant_r:
                d2 = self._drive(b1u, t + 0.5 * h_t)
                drives = (self._drive(b1u, t + _INSIDE * h_t), d2, d2)
                drives += (self._drive(b1u, t + (1.0 - _INSIDE) * h_t),)
                t = t + h_t
            for (p, v, sin_p, tanh_v, y, k, deriv, to, nxt), d in zip(stages, drives):
                sin(p, out=sin_p)
                tanh(v, out=tanh_v)
                mul(coef, y, out=prod)
                add(a1p, a2v, out=k)
                add(k, d, out=k)
                add(k, c1s, out=k)
                add(k, c2t, out=k)
                if nxt is not None:
                    mul(to, deriv, out=nxt)
                    add(x, nxt, out=nxt)
            dx1, dx2, dx3, dx4 = derivs  # x + h/6 (dx1 + 2 (dx2 + dx3) + dx4)
            add(dx2, dx3, out=acc_sum)
            mul(two, acc_sum, out=acc_sum)
            add(dx1, acc_sum, out=acc_sum)
            add(acc_sum, dx4, out=acc_sum)
            mul(h6, acc_sum, out=acc_sum)
            if sub + 1 < self.substeps:
                add(x, acc_sum, out=x)
            else:  # new arrays: views of the old state taken by a caller stay valid
                new = add(x, acc_sum)
                self._p, self._v = new[0], new[1]
        self.steps += 1

    def _make_stack(self) -> None:
        """Buffers, their views and the row-stacked constants of :meth:`_step_stacked`, made
        once per plant (slicing costs as much as arithmetic on arrays this small)."""
        size, dt = self._p.size, self.dtype
        h = self.control_period / self.substeps
        forcing = self._forcing
        z = np.zeros((4, 5, size), dtype=dt)
        hh_, h_, h6, two = (np.full((2, size), c, dtype=dt) for c in (0.5 * h, h, h / 6.0, 2.0))
        steps_to = (hh_, hh_, h_, None)  # stage s + 1 starts at x + steps_to[s] * deriv_s
        deriv = [z[s, 1::3] for s in range(4)]  # rows v_s and k_s: the derivative of stage s
        stages = tuple(
            (
                *(z[s, r] for r in range(4)),  # p_s, v_s, sin p_s, tanh v_s
                z[s, :4],
                z[s, 4],  # k_s
                deriv[s],
                steps_to[s],
                z[s + 1, :2] if s < 3 else None,
            )
            for s in range(4)
        )
        prod = np.zeros((4, size), dtype=dt)
        coef = np.stack([self._a1, self._a2, forcing.k1, forcing.k2]).astype(dt)
        acc_sum = np.zeros((2, size), dtype=dt)
        self._stack = (z[0, :2], stages, tuple(deriv), tuple(prod), coef, prod, acc_sum, h6, two)

    # -- large batches ---------------------------------------------------------------------------
    #: Elements per chunk of :meth:`step_inplace`, by item size. Measured at B = 4096, N = 6:
    #: float64 is fastest at 4096 (its scalar ``sin`` dominates; the working set stays in L2),
    #: float32 (SIMD ``sin``) at 16384 to 32768 (fewer calls).
    CHUNK: ClassVar[dict[int, int]] = {8: 4096, 4: 32768}

    def bind_state(self, p: np.ndarray, v: np.ndarray) -> None:
        """Keep the state in caller-owned flat arrays ``p``, ``v`` of shape (B (N+1),).

        They receive the current state. :meth:`step_inplace` updates them in place (views of them
        stay valid); :meth:`step` would replace them by new arrays.
        """
        for name, x in (("p", p), ("v", v)):
            if x.shape != self._p.shape or x.dtype != self.dtype:
                raise ValueError(
                    f"{name} must have shape {self._p.shape} and dtype {self.dtype}, "
                    f"got {x.shape} {x.dtype}"
                )
        p[...] = self._p
        v[...] = self._v
        self._p, self._v = p, v
        self._chunks = None

    def set_plant_rows(self, plant: PlantParameters, index: np.ndarray) -> None:
        """:meth:`set_plant` with ``index``, in place: cost proportional to ``len(index)``.

        The arrays of :attr:`plant` are written in place (they are the integrator's own copy
        after the first call), so views of them and of the step constants stay valid.
        """
        if plant.family is not self.plant.family:
            raise ValueError("a batch of platoons must share one uncertainty family")
        self.set_rows(index, plant.a1, plant.a2, plant.b1, plant.x0, plant.coefficients)

    def set_rows(
        self,
        index: np.ndarray,
        a1: np.ndarray,
        a2: np.ndarray,
        b1: np.ndarray,
        x0: np.ndarray,
        coefficients: np.ndarray,
    ) -> None:
        """:meth:`set_plant_rows` from arrays (shapes (k, N+1) and (k, N+1, 2)), unchecked:
        they must be valid plant parameters (as :class:`PlantParameters` checks them)."""
        index = np.asarray(index)
        self._stack = None  # its row-stacked constants are copies
        if not self._owns_plant:  # never write into arrays a caller passed
            own = self.plant
            self.plant = PlantParameters(
                *(np.array(getattr(own, k)) for k in ("a1", "a2", "b1", "x0")),
                family=own.family,
                coefficients=np.array(own.coefficients),
            )
            self._owns_plant = True
            self._a1 = self._flat(self.plant.a1)
            self._a2 = self._flat(self.plant.a2)
            self._chunks = None
        mine = self.plant
        dt = self.dtype
        a1, a2, b1, x0, coefficients = (
            np.asarray(x, dtype=dt) for x in (a1, a2, b1, x0, coefficients)
        )
        for k, x in (
            ("a1", a1),
            ("a2", a2),
            ("b1", b1),
            ("x0", x0),
            ("coefficients", coefficients),
        ):
            getattr(mine, k)[index] = x
        for flat, x in ((self._a1, a1), (self._a2, a2)):
            self._followers(flat)[index] = x[:, 1:]
            self._leaders(flat)[index] = x[:, 0]
        self._b1_leader[index] = b1[:, 0]
        self._b1_followers[index] = b1[:, 1:]
        forcing = self._forcing
        if forcing is None or not forcing._default:
            # rare (zero forcing so far, or a generic family): rebuild it whole, as set_plant
            self._forcing = make_forcing(
                mine.family,
                self._flat(mine.b1),
                np.stack([self._flat(mine.coefficients[..., k]) for k in (0, 1)], axis=-1),
            )
            self._chunks = None
        else:  # gain * coefficient, as Forcing computes it
            for flat, k in ((forcing.k1, 0), (forcing.k2, 1)):
                self._followers(flat)[index] = b1[:, 1:] * coefficients[:, 1:, k]
                self._leaders(flat)[index] = b1[:, 0] * coefficients[:, 0, k]
        if self.reference.is_constant:
            self._leaders(self._drive_held)[index] = self._b1_leader[index] * self.reference.value

    def set_inplace_range(self, stop: int | None) -> None:
        """Let :meth:`step_inplace` integrate only the flat entries ``[0, stop)`` (all: None).

        With ``followers_first``, ``stop = B N`` leaves the leaders out, for a caller that
        knows their trajectory otherwise; the entries left out are not touched.
        """
        self._inplace_stop = None if stop is None else int(stop)
        self._chunks = None

    def step_inplace(self, u: np.ndarray) -> None:
        """:meth:`step` for large batches: the same result, bitwise, with less memory traffic.

        Every element goes through exactly the operations of :meth:`step`, in the same order
        (only the constants are Python scalars instead of arrays of one value, which IEEE
        arithmetic does not tell apart), into preallocated buffers, chunk by chunk so that the
        working set stays in cache. The state is updated in place.
        """
        b1u = self._drive_held
        np.multiply(self._b1_followers, u, out=self._drive_followers)
        if self._chunks is None or self._chunked_state[0] is not self._p:
            self._make_chunks()  # first use, new plant, or step() replaced the state arrays
        h = self.control_period / self.substeps
        hh, h6 = 0.5 * h, h / 6.0
        constant_r = self.reference.is_constant
        if not constant_r:
            t = self.t
        mul, add = np.multiply, np.add
        for _ in range(self.substeps):
            if constant_r:
                drives = None
            else:
                drives = (
                    self._drive(b1u, t + _INSIDE * h),
                    self._drive(b1u, t + 0.5 * h),
                    self._drive(b1u, t + (1.0 - _INSIDE) * h),
                )
                t = t + h
            for sl, p, v, a1, a2, c1, c2, d, bufs in self._chunks:
                if drives is not None:
                    d1, d2, d4 = (x[sl] for x in drives)
                else:
                    d1 = d2 = d4 = d
                k1, k2, k3, k4, v2, v3, v4, q, s = bufs
                coef = (a1, a2, c1, c2, sl, s)
                accel = self._accel
                accel(p, v, d1, k1, *coef)
                mul(hh, v, out=q)
                add(p, q, out=q)  # p2
                mul(hh, k1, out=v2)
                add(v, v2, out=v2)
                accel(q, v2, d2, k2, *coef)
                mul(hh, v2, out=q)
                add(p, q, out=q)  # p3
                mul(hh, k2, out=v3)
                add(v, v3, out=v3)
                accel(q, v3, d2, k3, *coef)
                mul(h, v3, out=q)
                add(p, q, out=q)  # p4
                mul(h, k3, out=v4)
                add(v, v4, out=v4)
                accel(q, v4, d4, k4, *coef)
                # p + h6 * (v + 2 * (v2 + v3) + v4), then the same for v with the k's
                add(v2, v3, out=q)
                mul(2.0, q, out=q)
                add(v, q, out=q)
                add(q, v4, out=q)
                mul(h6, q, out=q)
                add(p, q, out=p)
                add(k2, k3, out=q)
                mul(2.0, q, out=q)
                add(k1, q, out=q)
                add(q, k4, out=q)
                mul(h6, q, out=q)
                add(v, q, out=v)
        self.steps += 1

    def _accel(self, p, v, d, out, a1, a2, c1, c2, sl, s) -> None:
        """``out = a1 p + a2 v + d + b1 f(p, v)`` with the operations of :meth:`step` (``s``:
        scratch)."""
        mul, add = np.multiply, np.add
        mul(a1, p, out=out)
        mul(a2, v, out=s)
        add(out, s, out=out)
        add(out, d, out=out)
        if c1 is not None:  # the default family, inlined as in step
            np.sin(p, out=s)
            mul(c1, s, out=s)
            add(out, s, out=out)
            np.tanh(v, out=s)
            mul(c2, s, out=s)
            add(out, s, out=out)
        elif self._forcing is not None:
            g1, g2 = self._forcing.family.basis(p, v)
            add(out, self._forcing.k1[sl] * g1 + self._forcing.k2[sl] * g2, out=out)

    def _make_chunks(self) -> None:
        """Views of the state, parameters and drive per chunk, and the shared scratch buffers."""
        size = self._p.size
        if self._inplace_stop is not None:
            size = min(size, self._inplace_stop)
        chunk = min(self.CHUNK.get(self.dtype.itemsize, 4096), size)
        forcing = self._forcing
        c1 = c2 = None
        if forcing is not None and forcing._default:
            c1, c2 = forcing.k1, forcing.k2
        scratch = [np.empty(chunk, dtype=self.dtype) for _ in range(9)]
        chunks = []
        for lo in range(0, size, chunk):
            sl = slice(lo, min(lo + chunk, size))
            n = sl.stop - sl.start
            chunks.append(
                (
                    sl,
                    self._p[sl],
                    self._v[sl],
                    self._a1[sl],
                    self._a2[sl],
                    None if c1 is None else c1[sl],
                    None if c2 is None else c2[sl],
                    self._drive_held[sl],
                    [buf[:n] for buf in scratch],
                )
            )
        self._chunks = chunks
        self._chunked_state = (self._p, self._v)

    def __getstate__(self) -> dict:
        # views would unpickle as copies, detached from their base: rebuild them instead
        skip = ("_chunks", "_chunked_state", "_drive_followers", "_stack")
        return {k: v for k, v in self.__dict__.items() if k not in skip}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._drive_followers = self._followers(self._drive_held)
        self._chunks = None
        self._stack = None
