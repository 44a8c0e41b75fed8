"""Fixed-step RK4 of the platoon plant ([the plant](../model.md#the-plant)) under zero-order-hold
inputs.

The plant and its right-hand side are
[`platoon_env.parameters.PlantParameters`][platoon_env.parameters.PlantParameters] (its `derivative`
is the form `scipy.integrate.solve_ivp` can use, so anyone can integrate the plant independently;
the tests do). Here is the integrator the engine steps, for any number `B` of platoons at once.

Inputs of the followers are held constant over a control period (zero-order hold); the reference
`r(t)` is evaluated at the RK4 stage times, the first and the last a hair (`_INSIDE` of a
substep) inside the substep: a jump of `r` at a substep boundary (a step at `t = 5` s, a square
wave) then acts on the substep it starts, as in the exact solution, whatever the rounding of `t`
(evaluated exactly at the end, it would leak `h/6` of the jump into the substep before). Jumps
strictly inside a substep cost accuracy (O(h) there), as for any fixed-step method.

One RK4, two kernels of the same arithmetic (every element goes through the same operations in
the same order, so the choice never changes a bit; tested):

* `chunked`: in place, chunk by chunk so that the working set stays in cache, any uncertainty
  family; the kernel of large batches.
* `stacked`: the four stages stacked in one buffer so that one numpy call covers several rows
  (40 calls per step instead of about 60); for the default family in small batches (the
  ParallelEnv), whose step costs numpy's per-call overhead, not arithmetic.
"""

from __future__ import annotations

from typing import ClassVar

import numpy as np

from platoon_env.parameters import PlantParameters
from platoon_env.reference import Reference, ReferenceRows
from platoon_env.uncertainty import Forcing, make_forcing

_INSIDE = 1e-6
"""Offset of the first and last RK4 stage times into the substep, as a fraction of it."""

KERNELS = ("auto", "stacked", "chunked")


def _rk4_update(x, d1, d2, d3, d4, h6, tmp, out=None, two=2.0) -> None:
    """`out = x + h6 (d1 + 2 (d2 + d3) + d4)` through `tmp` (`out` defaults to `x`): the
    RK4 update of every kernel, summed in this one order (the kernels stay bitwise equal)."""
    add = np.add
    add(d2, d3, out=tmp)
    np.multiply(two, tmp, out=tmp)
    add(d1, tmp, out=tmp)
    add(tmp, d4, out=tmp)
    np.multiply(h6, tmp, out=tmp)
    add(x, tmp, out=x if out is None else out)


class RK4Integrator:
    """Fixed-step RK4 of a batch of platoons under zero-order-hold inputs.

    The state is component-major and flat: `pv[0]` the positions, `pv[1]` the velocities of
    every vehicle, followers first, platoon by platoon (entry `b N + k - 1` is follower `k`
    of platoon `b`), then the `B` leaders (entry `B N + b`), so that the followers form one
    contiguous (B, N) block. Every operation of a step is one numpy call over all of them, and
    the arithmetic of a vehicle does not depend on the batch it is in.

    Parameters
    ----------
    plant : PlantParameters
        With one batch axis: arrays of shape (B, N+1).
    reference : Reference or ReferenceRows
        `r(t)`, evaluated at the stage times (a constant is evaluated once); rows of drawn
        profiles give every platoon its own.
    control_period : float
        Duration [s] an input is held.
    substeps : int
        RK4 steps per control period.
    dtype : numpy dtype
        float64 (default) or float32.
    kernel : {"auto", "stacked", "chunked"}
        `auto`: `stacked` for the default family up to `STACKED_MAX` vehicles, else
        `chunked`. Results do not depend on it.
    """

    STACKED_MAX: ClassVar[int] = 256
    """Vehicles up to which `auto` takes the stacked kernel. Measured (B (N+1) vehicles, default
    family, float64): stacked 19 vs chunked 24 us at 7, about equal at 448, chunked ahead above."""

    CHUNK: ClassVar[dict[int, int]] = {8: 4096, 4: 32768}
    """Elements per chunk of the chunked kernel, by item size. Measured at B = 4096, N = 6:
    float64 is fastest at 4096 (its scalar `sin` dominates; the working set stays in L2),
    float32 (SIMD `sin`) at 16384 to 32768 (fewer calls)."""

    def __init__(
        self,
        plant: PlantParameters,
        reference: Reference,
        control_period: float,
        substeps: int = 1,
        dtype: np.dtype = np.float64,
        kernel: str = "auto",
        *,
        lag: float | None = None,
        state: np.ndarray | None = None,
        integrate_leaders: bool = True,
        zero_forcing_terms: bool = False,
    ):
        if kernel not in KERNELS:
            raise ValueError(f"kernel must be one of {KERNELS}, got {kernel!r}")
        self.dtype = np.dtype(dtype)
        self.control_period = float(control_period)
        self.substeps = int(substeps)
        self.reference = reference
        self.batch_size, self.n_vehicles = np.shape(plant.a1)
        self.kernel = kernel
        size = self.batch_size * self.n_vehicles
        if state is None:
            state = np.zeros((2, size), dtype=self.dtype)
        elif state.shape != (2, size) or state.dtype != self.dtype:
            raise ValueError(
                f"state must have shape {(2, size)} and dtype {self.dtype}, "
                f"got {state.shape} {state.dtype}"
            )
        self._pv = state
        # Integrate only the followers when a caller knows the leaders' trajectory otherwise
        # (Plant's shared leader); the chunked kernel only.
        self._inplace_stop = None if integrate_leaders else self.batch_size * (self.n_vehicles - 1)
        # The zero uncertainty terms of a leader entry in a batch that has a forcing, kept so
        # that a lone leader goes through its arithmetic bitwise (LeaderTrajectory).
        self._zero_forcing_terms = bool(zero_forcing_terms)
        self.steps = np.zeros(self.batch_size, dtype=np.int64)  # control periods since reset
        self._one_step = np.ones(self.batch_size, dtype=np.int64)
        self._lag: np.ndarray | None = None  # 1 / tau of every follower when lagged
        if lag is not None:
            self._set_lag(lag)
        self.set_plant(plant)
        if not integrate_leaders and self._stacked:
            raise ValueError("integrate_leaders=False needs the chunked kernel")

    # -- plant -----------------------------------------------------------------------------------
    def set_plant(self, plant: PlantParameters) -> None:
        """Install the plant parameters of every platoon (a copy in the integrator's dtype)."""
        self.plant = PlantParameters(
            *(np.array(getattr(plant, k), dtype=self.dtype) for k in ("a1", "a2", "b1", "x0")),
            family=plant.family,
            coefficients=np.array(plant.coefficients, dtype=self.dtype),
        )
        plant = self.plant
        self._a1 = self._flat(plant.a1)
        self._a2 = self._flat(plant.a2)
        self._b1_leader = plant.b1[:, 0].copy()
        self._b1_followers = plant.b1[:, 1:].copy()
        self._make_forcing()
        # The stacked kernel's coefficient rows [a1, a2, drive, b1 c1, b1 c2] (filled when that
        # kernel is made); its drive row is b1 * input, held over a period (the leader's
        # entries b1_0 r for a constant r), which every kernel reads.
        self._coef = np.zeros((5, plant.a1.size), dtype=self.dtype)
        self._drive_held = self._coef[2]
        if self.reference.is_constant:
            self._leaders(self._drive_held)[...] = self._b1_leader * self.reference.value
        self._views()

    def _make_forcing(self) -> None:
        plant = self.plant
        gain = self._flat(plant.b1)
        coefficients = np.stack([self._flat(plant.coefficients[..., k]) for k in (0, 1)], axis=-1)
        self._forcing: Forcing | None = make_forcing(plant.family, gain, coefficients)
        if self._forcing is None and self._zero_forcing_terms and plant.family.basis is not None:
            self._forcing = Forcing(plant.family, gain, coefficients)
        self._stacked = self.kernel == "stacked" or (
            self.kernel == "auto" and self._pv.shape[1] <= self.STACKED_MAX
        )
        if self._stacked and (self._forcing is None or not self._forcing.default):
            if self.kernel == "stacked" and self._forcing is not None:
                raise ValueError(
                    "the stacked kernel integrates the default uncertainty family only"
                )
            self._stacked = False

    def set_rows(
        self,
        index: np.ndarray,
        a1: np.ndarray,
        a2: np.ndarray,
        b1: np.ndarray,
        x0: np.ndarray,
        coefficients: np.ndarray,
    ) -> None:
        """Replace the parameters of platoons `index` (arrays (k, N+1) and (k, N+1, 2)), in
        place: cost proportional to `len(index)`. Unchecked: they must be valid plant
        parameters (as [`PlantParameters`][platoon_env.parameters.PlantParameters] checks them)."""
        index = np.asarray(index)
        mine = self.plant
        a1, a2, b1, x0, coefficients = (
            np.asarray(x, dtype=self.dtype) for x in (a1, a2, b1, x0, coefficients)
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
        if forcing is None or not forcing.default:
            # rare (zero forcing so far, or a generic family): rebuild it whole
            self._make_forcing()
            self._stack = None
            self._lag_stack = None
            self._chunks = None
        else:  # gain * coefficient, as Forcing computes it
            for flat, k in ((forcing.k1, 0), (forcing.k2, 1)):
                self._followers(flat)[index] = b1[:, 1:] * coefficients[:, 1:, k]
                self._leaders(flat)[index] = b1[:, 0] * coefficients[:, 0, k]
            if self._stack is not None:  # its coefficient rows are copies
                coef = self._coef
                coef[0], coef[1], coef[3], coef[4] = self._a1, self._a2, forcing.k1, forcing.k2
            if self._lag_stack is not None:
                self._lag_coef()
        if self.reference.is_constant:
            self._leaders(self._drive_held)[index] = self._b1_leader[index] * self._r_value(index)

    def _r_value(self, index: np.ndarray) -> float | np.ndarray:
        """The constant `r` of platoons `index`: the signal's value, or the rows' of a drawn
        constant ([`ConstantRows`][platoon_env.reference.ConstantRows])."""
        value = self.reference.value
        return value if np.ndim(value) == 0 else value[index]

    def reference_changed(self, index: np.ndarray) -> None:
        """Platoons `index` got new reference profiles (drawn references): refresh what a
        constant `r` keeps (the leaders' held drive, the lagged stacked kernel's leader rows)."""
        if not self.reference.is_constant:
            return
        value = self._r_value(index)
        self._leaders(self._drive_held)[index] = self._b1_leader[index] * value
        if self._lag_stack is not None:
            bn = self._lag_stack[-1]
            self._lag_stack[0][2, bn:][index] = value

    # -- flat layout -----------------------------------------------------------------------------
    def _flat(self, x: np.ndarray) -> np.ndarray:
        """Per-vehicle values (B, N+1) in the order of the flat state (a new array)."""
        return np.concatenate([x[:, 1:].ravel(), x[:, 0]])

    def _followers(self, flat: np.ndarray) -> np.ndarray:
        """The followers' entries of a flat per-vehicle array, as a (B, N) view."""
        b = self.batch_size
        return flat[: flat.shape[-1] - b].reshape(b, -1)

    def _leaders(self, flat: np.ndarray) -> np.ndarray:
        """The leaders' entries of a flat per-vehicle array, as a (B,) view."""
        return flat[flat.shape[-1] - self.batch_size :]

    def _views(self) -> None:
        self._p, self._v = self._pv[0], self._pv[1]
        self._drive_held = self._coef[2]
        self._drive_followers = self._followers(self._drive_held)
        self._chunks = None  # chunked kernel views, made on first use
        self._stack = None  # stacked kernel buffers, made on first use
        self._lag_stack = None  # the lagged stacked kernel's, made on first use

    def reset(self, index: np.ndarray | None = None) -> None:
        """Put platoons (all, or those in `index`) at their initial states and time 0."""
        sel = slice(None) if index is None else index
        x0 = self.plant.x0
        for k, x in enumerate((self._p, self._v)):
            self._followers(x)[sel] = x0[sel, 1:, k]
            self._leaders(x)[sel] = x0[sel, 0, k]
        if self._lag is not None:
            self._ua[sel] = 0.0
        self.steps[sel] = 0

    # -- read-outs -------------------------------------------------------------------------------
    @property
    def p(self) -> np.ndarray:
        """Positions, shape (B, N+1), leader first (a copy)."""
        return np.concatenate([self._leaders(self._p)[:, None], self._followers(self._p)], 1)

    @property
    def v(self) -> np.ndarray:
        """Velocities, shape (B, N+1), leader first (a copy)."""
        return np.concatenate([self._leaders(self._v)[:, None], self._followers(self._v)], 1)

    @property
    def t(self) -> np.ndarray:
        """Time since reset [s] of every platoon, `steps * control_period` (float64)."""
        return self.steps * self.control_period

    @property
    def state(self) -> np.ndarray:
        """States `[p, v]` of every vehicle, shape (B, N+1, 2) (a copy)."""
        return np.stack([self.p, self.v], axis=-1)

    # -- step ------------------------------------------------------------------------------------
    def _drive(self, b1u: np.ndarray, t: np.ndarray) -> np.ndarray:
        """`b1 * input` at times `t` (B,), the leader's entries set to `b1_0 r(t)`."""
        drive = b1u.copy()
        self._leaders(drive)[...] = self._b1_leader * self.reference(t)
        return drive

    # -- actuator lag ------------------------------------------------------------------------------
    def _set_lag(self, tau: float) -> None:
        """First-order actuators between command and plant: `tau_i du_a/dt = u_i - u_a`, the
        plant driven by `u_a`, every follower's `tau` [s] starting at `tau` (> 0; per-episode
        values: [`set_time_constants`][platoon_env.dynamics.RK4Integrator.set_time_constants]).
        The applied inputs `u_a` ([`applied`][platoon_env.dynamics.RK4Integrator.applied]) are a
        third state component, integrated in the same RK4 step; they start at 0 at every reset."""
        if not tau > 0:
            raise ValueError(f"actuator time constants must be > 0, got {tau}")
        size = self.batch_size * self.n_vehicles
        b, n = self.batch_size, self.n_vehicles - 1
        self._ua = np.zeros((b, n), dtype=self.dtype)
        self._lag_buffers = [np.zeros(size, dtype=self.dtype) for _ in range(9)]
        self._ua_buffers = [np.zeros((b, n), dtype=self.dtype) for _ in range(6)]
        self._lag = np.full((b, n), 1.0 / float(tau)).astype(self.dtype)

    def set_time_constants(self, index: np.ndarray, tau: np.ndarray) -> None:
        """The actuators' time constants `tau` (k, N) [s] of platoons `index` (lagged plants)."""
        if self._lag is None:
            raise ValueError("this integrator has no actuator lag")
        self._lag[index] = (1.0 / np.asarray(tau, dtype=np.float64)).astype(self.dtype)

    @property
    def inverse_lag(self) -> np.ndarray:
        """`1 / tau` of every follower, (B, N) (a view; lagged plants only)."""
        return self._lag

    @property
    def applied(self) -> np.ndarray:
        """Inputs the actuators apply, `u_a` (B, N) (a view; with no lag, not defined)."""
        return self._ua

    def step(self, u: np.ndarray) -> None:
        """Advance every platoon by one control period with followers' inputs `u` (B, N) held."""
        if self._lag is not None:
            if self._stacked:
                self._step_stacked_lagged(u)
            else:
                self._step_lagged(u)
        else:
            np.multiply(self._b1_followers, u, out=self._drive_followers)
            if self._stacked:
                self._step_stacked()
            else:
                self._step_chunked()
        # t = steps * period exactly: no drift from adding h again and again
        np.add(self.steps, self._one_step, out=self.steps)

    def _stage_drives(self, t: np.ndarray, h: float, b1u: np.ndarray | None = None) -> tuple:
        """The drive at the first, middle and last stage times of a substep starting at `t`
        (followers' entries from `b1u`, default the held drive)."""
        b1u = self._drive_held if b1u is None else b1u
        return (
            self._drive(b1u, t + _INSIDE * h),
            self._drive(b1u, t + 0.5 * h),
            self._drive(b1u, t + (1.0 - _INSIDE) * h),
        )

    def _step_stacked(self) -> None:
        """The stacked kernel (default family `c1 sin p + c2 tanh v`).

        Stage `s` lives in the rows `[p_s, v_s, 1, sin p_s, tanh v_s, k_s]` of one buffer, so
        that one multiply by the rows `[a1, a2, d, b1 c1, b1 c2]` (the drive `d` multiplied by
        the constant row, exactly) forms every term of the acceleration, one `np.add.reduce`
        over the rows sums them in the chunked kernel's order, `(((a1 p + a2 v) + d) + c1 sin
        p) + c2 tanh v` (a reduction over the leading axis adds row after row: bitwise that
        order, tested), and the rows `[v_s, k_s]` (a strided view) are the stage's
        derivative: four numpy calls per stage, where numpy's per-call cost is the step's.
        """
        if self._stack is None:
            self._make_stack()
        x, stages, derivs, coef, prod, acc_sum, h6, two = self._stack
        mul, add, sin, tanh, reduce = np.multiply, np.add, np.sin, np.tanh, np.add.reduce
        np.copyto(x, self._pv)
        constant_r = self.reference.is_constant
        h = self.control_period / self.substeps
        t = None if constant_r else self.t
        drive = self._drive_held
        held = None if constant_r else drive.copy()
        for sub in range(self.substeps):
            drives = (None, None, None, None)
            if not constant_r:
                d1, d2, d4 = self._stage_drives(t, h, held)
                drives = (d1, d2, d2, d4)
                t = t + h
            for (p, v, sin_p, tanh_v, y, k, deriv, to, nxt), d in zip(stages, drives):
                sin(p, out=sin_p)
                tanh(v, out=tanh_v)
                if d is not None:
                    drive[...] = d
                mul(coef, y, out=prod)
                reduce(prod, axis=0, out=k)
                if nxt is not None:
                    mul(to, deriv, out=nxt)
                    add(x, nxt, out=nxt)
            out = x if sub + 1 < self.substeps else self._pv
            _rk4_update(x, *derivs, h6, acc_sum, out=out, two=two)
        if held is not None:
            drive[...] = held  # the held drive of the period, for the next

    def _make_stack(self) -> None:
        """Buffers, their views and the row-stacked constants of the stacked kernel, made once
        per plant (slicing costs as much as arithmetic on arrays this small). Step constants
        are arrays: numpy multiplies two small arrays faster than an array and a scalar."""
        size, dt = self._pv.shape[1], self.dtype
        h = self.control_period / self.substeps
        forcing = self._forcing
        z = np.zeros((4, 6, size), dtype=dt)
        z[:, 2] = 1.0  # the constant row that carries the drive through the multiply
        hh_, h_, h6, two = (np.full((2, size), c, dtype=dt) for c in (0.5 * h, h, h / 6.0, 2.0))
        steps_to = (hh_, hh_, h_, None)  # stage s + 1 starts at x + steps_to[s] * deriv_s
        deriv = [z[s, 1::4] for s in range(4)]  # rows v_s and k_s: the derivative of stage s
        stages = tuple(
            (
                z[s, 0],  # p_s
                z[s, 1],  # v_s
                z[s, 3],  # sin p_s
                z[s, 4],  # tanh v_s
                z[s, :5],
                z[s, 5],  # k_s
                deriv[s],
                steps_to[s],
                z[s + 1, :2] if s < 3 else None,
            )
            for s in range(4)
        )
        prod = np.zeros((5, size), dtype=dt)
        coef = self._coef
        coef[0], coef[1], coef[3], coef[4] = self._a1, self._a2, forcing.k1, forcing.k2
        acc_sum = np.zeros((2, size), dtype=dt)
        self._stack = (z[0, :2], stages, tuple(deriv), coef, prod, acc_sum, h6, two)

    def _step_stacked_lagged(self, u: np.ndarray) -> None:
        """The stacked kernel with first-order actuators ([`set_time_constants`][
        platoon_env.dynamics.RK4Integrator.set_time_constants]; the default family).

        The state has a third row, `u_a` (the followers' applied inputs; the leaders' entries
        hold `r`), and stage `s` lives in the rows `[p, v, u_a, sin p, tanh v, k, ., ., ., w]`
        of one buffer: one multiply by `[a1, a2, b1, b1 c1, b1 c2]` forms every term of the
        acceleration (the drive `b1 u_a`, the leaders' `b1_0 r`), `np.add.reduce` sums them in
        the other kernels' order, `w = (u - u_a) / tau` is the followers' `du_a/dt` (the
        leaders' stays 0), and the rows `[v, k, w]` (a strided view) are the derivative of
        `[p, v, u_a]`: each element goes through the operations of the unstacked lagged kernel
        in its order (bitwise, tested)."""
        if self._lag_stack is None:
            self._make_lag_stack()
        x, stages, derivs, prod, acc_sum, h6, two, bn = self._lag_stack
        coef = self._lag_coef_rows
        mul, add, sub, sin, tanh = np.multiply, np.add, np.subtract, np.sin, np.tanh
        reduce = np.add.reduce
        np.copyto(x[:2], self._pv)
        x[2, :bn] = self._ua.reshape(-1)
        u_flat, inv_tau = u.reshape(-1), self._lag.reshape(-1)
        constant_r = self.reference.is_constant
        h = self.control_period / self.substeps
        t = None if constant_r else self.t
        for _ in range(self.substeps):
            refs = (None, None, None, None)
            if not constant_r:
                r1, r2, r4 = (self.reference(t + f * h) for f in (_INSIDE, 0.5, 1.0 - _INSIDE))
                refs = (r1, r2, r2, r4)
                t = t + h
            for (p, v, sin_p, tanh_v, y, k, w, ua, lead_r, deriv, to, nxt), r in zip(stages, refs):
                sin(p, out=sin_p)
                tanh(v, out=tanh_v)
                if r is not None:
                    lead_r[...] = r
                mul(coef, y, out=prod)
                reduce(prod, axis=0, out=k)
                sub(u_flat, ua, out=w)
                mul(w, inv_tau, out=w)
                if nxt is not None:
                    mul(to, deriv, out=nxt)
                    add(x, nxt, out=nxt)
            _rk4_update(x, *derivs, h6, acc_sum, two=two)
        np.copyto(self._pv, x[:2])
        self._ua.reshape(-1)[...] = x[2, :bn]

    def _lag_coef(self) -> None:
        forcing = self._forcing
        coef = self._lag_coef_rows
        coef[0], coef[1], coef[2], coef[3], coef[4] = (
            self._a1,
            self._a2,
            self._flat(self.plant.b1),
            forcing.k1,
            forcing.k2,
        )

    def _make_lag_stack(self) -> None:
        """Buffers and views of the lagged stacked kernel, made once per plant."""
        size, dt = self._pv.shape[1], self.dtype
        bn = self.batch_size * (self.n_vehicles - 1)
        h = self.control_period / self.substeps
        z = np.zeros((4, 10, size), dtype=dt)
        if self.reference.is_constant:
            z[0, 2, bn:] = self.reference.value  # the leaders' r, carried through every stage
        hh_, h_, h6, two = (np.full((3, size), c, dtype=dt) for c in (0.5 * h, h, h / 6.0, 2.0))
        steps_to = (hh_, hh_, h_, None)
        deriv = [z[s, 1::4] for s in range(4)]  # rows v, k, w: the derivative of p, v, u_a
        stages = tuple(
            (
                z[s, 0],  # p
                z[s, 1],  # v
                z[s, 3],  # sin p
                z[s, 4],  # tanh v
                z[s, :5],  # [p, v, u_a, sin p, tanh v]
                z[s, 5],  # k
                z[s, 9, :bn],  # w of the followers
                z[s, 2, :bn],  # u_a of the followers
                z[s, 2, bn:],  # the leaders' r
                deriv[s],
                steps_to[s],
                z[s + 1, :3] if s < 3 else None,
            )
            for s in range(4)
        )
        self._lag_coef_rows = np.zeros((5, size), dtype=dt)
        self._lag_coef()
        prod = np.zeros((5, size), dtype=dt)
        acc_sum = np.zeros((3, size), dtype=dt)
        self._lag_stack = (z[0, :3], stages, tuple(deriv), prod, acc_sum, h6, two, bn)

    def _step_chunked(self) -> None:
        """The chunked kernel: in place, into preallocated buffers, chunk by chunk."""
        if self._chunks is None:
            self._make_chunks()
        h = self.control_period / self.substeps
        hh, h6 = 0.5 * h, h / 6.0
        constant_r = self.reference.is_constant
        t = None if constant_r else self.t
        mul, add = np.multiply, np.add
        accel = self._accel
        for _ in range(self.substeps):
            drives = None
            if not constant_r:
                drives = self._stage_drives(t, h)
                t = t + h
            for sl, p, v, a1, a2, c1, c2, d, bufs in self._chunks:
                if drives is not None:
                    d1, d2, d4 = (x[sl] for x in drives)
                else:
                    d1 = d2 = d4 = d
                k1, k2, k3, k4, v2, v3, v4, q, s = bufs
                coef = (a1, a2, c1, c2, sl, s)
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
                _rk4_update(p, v, v2, v3, v4, h6, q)
                _rk4_update(v, k1, k2, k3, k4, h6, q)

    def _step_lagged(self, u: np.ndarray) -> None:
        """RK4 of the plant with first-order actuators (`set_lag`): the state is
        `(p, v)` of every vehicle and `u_a` of every follower; the followers' drive at a
        stage is `b1 u_a` of that stage, the leaders' `b1_0 r`. Accelerations are summed as
        in the other kernels, `(((a1 p + a2 v) + d) + c1 sin p) + c2 tanh v`."""
        h = self.control_period / self.substeps
        hh, h6 = 0.5 * h, h / 6.0
        mul, add, sub = np.multiply, np.add, np.subtract
        p, v, ua, inv_tau = self._p, self._v, self._ua, self._lag
        k1, k2, k3, k4, v2, v3, v4, q, s = self._lag_buffers
        w1, w2, w3, w4, ub, acc = self._ua_buffers  # du_a/dt of each stage, u_a of a stage
        drive = self._drive_held
        followers = self._drive_followers  # the followers' entries of the drive
        a1, a2, b1f = self._a1, self._a2, self._b1_followers
        forcing = self._forcing
        c1 = c2 = None
        if forcing is not None and forcing.default:
            c1, c2 = forcing.k1, forcing.k2
        sl = slice(None)
        constant_r = self.reference.is_constant
        t = None if constant_r else self.t
        for _ in range(self.substeps):
            drives = None
            if not constant_r:
                drives = self._stage_drives(t, h)
                t = t + h
            stages = ((k1, w1, 0), (k2, w2, 1), (k3, w3, 1), (k4, w4, 2))
            for n, (k, w, which) in enumerate(stages):
                if drives is not None:
                    np.copyto(drive, drives[which])
                if n == 0:
                    p_s, v_s, u_s = p, v, ua
                mul(b1f, u_s, out=followers)
                self._accel(p_s, v_s, drive, k, a1, a2, c1, c2, sl, s)
                sub(u, u_s, out=w)
                mul(w, inv_tau, out=w)
                if n < 3:  # the next stage's state: x + step * derivative
                    step = h if n == 2 else hh
                    p_s = add(p, mul(step, v_s if n else v, out=q), out=q)
                    nxt_v = (v2, v3, v4)[n]
                    mul(step, k, out=nxt_v)
                    add(v, nxt_v, out=nxt_v)
                    v_s = nxt_v
                    mul(step, w, out=ub)
                    u_s = add(ua, ub, out=ub)
            _rk4_update(p, v, v2, v3, v4, h6, q)
            _rk4_update(v, k1, k2, k3, k4, h6, q)
            _rk4_update(ua, w1, w2, w3, w4, h6, acc)

    def _accel(self, p, v, d, out, a1, a2, c1, c2, sl, s) -> None:
        """`out = a1 p + a2 v + d + b1 f(p, v)` (`s`: scratch)."""
        mul, add = np.multiply, np.add
        mul(a1, p, out=out)
        mul(a2, v, out=s)
        add(out, s, out=out)
        add(out, d, out=out)
        if c1 is not None:  # the default family, inlined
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
        size = self._pv.shape[1]
        if self._inplace_stop is not None:
            size = min(size, self._inplace_stop)
        chunk = max(1, min(self.CHUNK.get(self.dtype.itemsize, 4096), size))
        forcing = self._forcing
        c1 = c2 = None
        if forcing is not None and forcing.default:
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

    def __getstate__(self) -> dict:
        # views would unpickle as copies, detached from their base: rebuild them instead
        skip = ("_chunks", "_stack", "_lag_stack", "_p", "_v", "_drive_held", "_drive_followers")
        return {k: v for k, v in self.__dict__.items() if k not in skip}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._views()


class LeaderTrajectory:
    """The leader's states after `k` control periods, `k = 0, 1, ...`, computed once.

    The leader (the reference model) is driven by `r(t)` alone, so in a batch whose platoons
    share the leader's parameters and initial state its state depends only on the time since
    the platoon's reset. This integrates one leader with
    [`RK4Integrator`][platoon_env.dynamics.RK4Integrator] (the arithmetic a leader entry of any
    batch goes through, the zero uncertainty terms included when the batch has them) and keeps every
    state, extending the table on demand.
    """

    def __init__(
        self,
        plant: PlantParameters,
        reference: Reference,
        control_period: float,
        substeps: int,
        dtype: np.dtype,
        with_forcing: bool,
    ):
        leader = PlantParameters(
            plant.a1[:1, :1],
            plant.a2[:1, :1],
            plant.b1[:1, :1],
            plant.x0[:1, :1],
            plant.family,
            np.zeros((1, 1, 2)),
        )
        self.key = self.leader_of(plant, 0)
        self.with_forcing = with_forcing
        # with_forcing: the zero terms a leader entry gets when its batch has a forcing
        self._integ = RK4Integrator(
            leader,
            reference,
            control_period,
            substeps,
            dtype=dtype,
            kernel="chunked",
            zero_forcing_terms=with_forcing,
        )
        self._integ.reset()
        self._u = np.zeros((1, 0), dtype=dtype)
        self.p = np.empty(1, dtype=dtype)
        self.v = np.empty(1, dtype=dtype)
        self.p[0], self.v[0] = self._integ._p[0], self._integ._v[0]
        self.size = 1

    @staticmethod
    def leader_of(plant: PlantParameters, b: int) -> tuple:
        return (plant.a1[b, 0], plant.a2[b, 0], plant.b1[b, 0], *plant.x0[b, 0])

    def ensure(self, k: int) -> None:
        """Extend the table to hold the state after `k` periods (at least doubling it, so that
        a long episode pays for its leader in a few bursts, not at every step)."""
        if k < self.size:
            return
        target = max(k + 1, 2 * self.size)
        if target > self.p.size:
            self.p, self.v = (
                np.concatenate([x, np.empty(target - x.size, x.dtype)]) for x in (self.p, self.v)
            )
        integ = self._integ
        for j in range(self.size, target):
            integ.step(self._u)
            self.p[j], self.v[j] = integ._p[0], integ._v[0]
        self.size = target


class Plant:
    """The vehicles of `B` platoons: the RK4 integrator, and the leaders' part of the signals.

    Built once from its configuration: the kernel, the actuator lag, and whether the leaders
    are integrated with their platoons or read from one [`LeaderTrajectory`][
    platoon_env.dynamics.LeaderTrajectory] computed once (`share_leader`: large batches whose
    platoons all have the same leader and reference, which a scenario guarantees).

    Parameters
    ----------
    plant : PlantParameters
        Initial parameters, arrays of shape (B, N+1).
    reference : Reference or ReferenceRows
        `r(t)` of every leader (rows: each platoon's own drawn profile).
    control_period : float
    substeps : int
    dtype : numpy dtype
    kernel : str
        The integrator's kernel, `"stacked"` or `"chunked"` (the engine chooses it).
    signals : ndarray, shape (3, B (N+1) + 1)
        The caller's `(p, v, u)` of every vehicle (followers platoon by platoon, then the `B`
        leaders, then one trailing zero): the plant keeps `p, v` in its first two rows (every
        step updates them in place) and writes the leaders' `r` into the third.
    lag : float or None
        The actuators' initial time constant [s] (`None`: no actuator lag).
    share_leader : bool
        Read the leaders from one trajectory instead of integrating them (chunked kernel).
    """

    def __init__(
        self,
        plant: PlantParameters,
        reference: Reference,
        control_period: float,
        substeps: int,
        dtype: np.dtype,
        kernel: str,
        signals: np.ndarray,
        lag: float | None,
        share_leader: bool,
    ):
        b, nv = np.shape(plant.a1)
        size = b * nv
        self.batch_size, self.n_followers = b, nv - 1
        self.reference = reference
        self.integrator = RK4Integrator(
            plant,
            reference,
            control_period,
            substeps,
            dtype,
            kernel,
            lag=lag,
            state=signals[:2, :size],
            integrate_leaders=not share_leader,
        )
        self._lead = signals[:, b * (nv - 1) : size]  # p, v, r of the leaders
        self.leader: LeaderTrajectory | None = None
        if share_leader:
            if isinstance(reference, ReferenceRows):
                raise ValueError(
                    "drawn references give every platoon its own leader: share_leader=False"
                )
            self._new_trajectory()
        if reference.is_constant:
            self._lead[2] = reference.value

    def _new_trajectory(self) -> None:
        integ = self.integrator
        self.leader = LeaderTrajectory(
            integ.plant,
            integ.reference,
            integ.control_period,
            integ.substeps,
            integ.dtype,
            with_forcing=integ._forcing is not None,
        )

    # -- episodes --------------------------------------------------------------------------------
    def set_rows(self, index: np.ndarray, arrays: tuple[np.ndarray, ...]) -> None:
        """New parameters `(a1, a2, b1, x0, coefficients)` for platoons `index` (checked
        against the shared leader: a platoon with another leader is a `ValueError`)."""
        integ = self.integrator
        leader = self.leader
        if leader is not None:
            a1, a2, b1, x0, _ = arrays
            given = (a1[:, 0], a2[:, 0], b1[:, 0], x0[:, 0, 0], x0[:, 0, 1])
            if not all(
                (np.asarray(x, dtype=integ.dtype) == k).all() for x, k in zip(given, leader.key)
            ):
                raise ValueError(
                    "every platoon of this batch shares one leader trajectory (the scenario's "
                    "leader); for platoons with other leaders make the engine with "
                    "share_leader=False"
                )
        integ.set_rows(index, *arrays)
        if leader is not None and leader.with_forcing != (integ._forcing is not None):
            self._new_trajectory()  # the table of the other arithmetic (a cache)

    def set_initial_states(self, index: np.ndarray, x0: np.ndarray) -> None:
        """New initial states `x0` (k, N+1, 2) of platoons `index`, the rest of their plant
        kept (unchecked, as `set_rows`; a shared leader keeps its state)."""
        integ = self.integrator
        if (
            self.leader is not None
            and not (np.asarray(x0[:, 0], dtype=integ.dtype) == self.leader.key[3:]).all()
        ):
            raise ValueError("every platoon of this batch shares one leader trajectory")
        integ.plant.x0[index] = np.asarray(x0, dtype=integ.dtype)

    def set_references(self, index: np.ndarray, profiles: list[Reference]) -> None:
        """New reference profiles of platoons `index` (drawn references: the plant's
        reference is a [`ReferenceRows`][platoon_env.reference.ReferenceRows])."""
        rows = self.reference
        if not isinstance(rows, ReferenceRows):
            raise ValueError("this plant's reference is fixed; it has no per-platoon profiles")
        rows.set_rows(index, profiles)
        self.references_changed(index)

    def references_changed(self, index: np.ndarray | slice) -> None:
        """Refresh what the plant keeps of the references of platoons `index`."""
        self.integrator.reference_changed(index)
        if self.reference.is_constant:
            self._lead[2, index] = self.reference.value[index]

    def reset(self, index: np.ndarray | None = None) -> None:
        """Platoons (all, or `index`) at their initial states and time 0."""
        self.integrator.reset(index)
        if not self.reference.is_constant:
            self._lead[2] = self.reference(self.integrator.t)

    # -- hot path --------------------------------------------------------------------------------
    def step(self, u: np.ndarray) -> None:
        """One control period with the followers' inputs `u` (B, N) held."""
        integ = self.integrator
        integ.step(u)
        leader, lead = self.leader, self._lead
        if leader is not None:  # leaders from their shared trajectory, by time since reset
            steps = integ.steps
            leader.ensure(int(steps.max()))
            np.take(leader.p, steps, out=lead[0])
            np.take(leader.v, steps, out=lead[1])
        if not self.reference.is_constant:
            lead[2] = self.reference(integ.t)

    # -- read-outs -------------------------------------------------------------------------------
    @property
    def parameters(self) -> PlantParameters:
        """The parameters of every platoon (the integrator's arrays, leader at index 0)."""
        return self.integrator.plant

    @property
    def steps(self) -> np.ndarray:
        """Control periods since each platoon's reset, (B,) (a view)."""
        return self.integrator.steps

    @property
    def time(self) -> np.ndarray:
        """Time since reset [s], (B,)."""
        return self.integrator.t

    @property
    def lagged(self) -> bool:
        return self.integrator._lag is not None

    @property
    def applied(self) -> np.ndarray:
        """The inputs the actuators apply, `u_a` (B, N) (a view; lagged plants only)."""
        return self.integrator.applied

    @property
    def inverse_lag(self) -> np.ndarray:
        return self.integrator.inverse_lag

    def set_time_constants(self, index: np.ndarray, tau: np.ndarray) -> None:
        self.integrator.set_time_constants(index, tau)

    @property
    def state(self) -> np.ndarray:
        """`[p, v]` of every vehicle, leader at index 0, (B, N+1, 2) (a copy)."""
        return self.integrator.state
