"""The continuous-time closed loop of the MRAC baseline: plant and every adaptive state as one ODE.

This is the reference the sampled-data policy ([`baselines.mrac`][baselines.mrac]) converges to as
the control period goes to zero, and the model the paper's simulations integrate. The state is

    `y = [x_0, ..., x_N | K_1..K_N | theta_1..theta_N | W_1..W_N]`

(`K_i = [k_mij (2S), k_rij (S), uhat_ji (S), k_mi (2)]` in the slot layout of
[`baselines.mrac.slot_table`][baselines.mrac.slot_table]), and the right-hand side is the law of
[`baselines.mrac`][baselines.mrac] in continuous time: every input `u_i(t)` at the same instant.
With inputs communicated over an acyclic graph, `u = c + M u` with `M` strictly triangular in a
topological order; it is solved exactly (one batched linear solve), so any graph and any per-link
mix of communicated and estimated inputs works. Random communication losses are a sampled-data
notion and are not modelled here: a link either carries its input or not (`graph.communicated`).

The right-hand side is vectorized (`y` of shape (n, k)), so
[`ContinuousMRAC.jacobian`][baselines.continuous.ContinuousMRAC.jacobian] gets the whole
finite-difference Jacobian in one call and hands it to the implicit solvers. Gains that can never
change or matter (empty slots, the estimator of a communicated link, the NN when it is off) are left
out of the ODE state, so that the Jacobian has no zero columns.

Solvers (measured on the paper's scenarios, 40 s): with the paper's gains the loop is stiff
(explicit steps are held near 2e-3 s by stability long after the transient: DOP853 needs ~340k
evaluations for Fig. 3), so the default is `LSODA` with
[`jacobian`][baselines.continuous.ContinuousMRAC.jacobian] (about 10k evaluations, 1-5 s);
`BDF`/`Radau` work too. The normalised default gains are mild and `DOP853` is the fastest there.
With the paper's literal laws and communicated inputs on the chain no solver gets past ~2 ms: the
inputs grow to 1e6-1e8 and oscillate on ever shorter time scales (`solve(..., input_bound=...)`
stops there and reports the time).
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass

import numpy as np
from scipy.integrate import solve_ivp
from scipy.special import expit

from baselines.mrac import MRACConfig, draw_nn_weights, ideal_gains, lyapunov_matrix, slot_table
from platoon_env.env import PlatoonParallelEnv
from platoon_env.graph import CommunicationGraph
from platoon_env.parameters import PlantParameters
from platoon_env.reference import Reference, make_reference
from platoon_env.scenarios import ScenarioConfig, make_scenario
from platoon_env.uncertainty import make_forcing


@dataclass
class ContinuousSolution:
    """The closed loop sampled at `time`.

    Attributes
    ----------
    time : ndarray, shape (T,)
    states : ndarray, shape (T, N+1, 2)
        Leader at index 0.
    inputs : ndarray, shape (T, N)
        `u_i(t)` (no saturation: the continuous loop is the paper's, unbounded inputs).
    sync_error : ndarray, shape (T, N, 2)
    gains : dict of ndarray
        `k_m` (T, N, S, 2), `k_r`, `uhat` (T, N, S), `k_e` (T, N, 2), `theta`
        (T, N, m+1), `W` (T, N, 3, m) (names as
        [`baselines.mrac.MRACPolicy.gains`][baselines.mrac.MRACPolicy.gains]).
    success : bool
        The solver reached the final time.
    message : str
        The solver's message (where it stopped, if it did).
    t_final : float
        The last time reached [s].
    nfev : int
        Right-hand-side evaluations.
    """

    time: np.ndarray
    states: np.ndarray
    inputs: np.ndarray
    sync_error: np.ndarray
    gains: dict[str, np.ndarray]
    success: bool
    message: str
    t_final: float
    nfev: int

    @property
    def tracking_error(self) -> np.ndarray:
        """`x_i - x_0`, shape (T, N, 2)."""
        return self.states[:, 1:] - self.states[:, :1]


class ContinuousMRAC:
    """Closed loop of one platoon under the continuous-time MRAC.

    Parameters
    ----------
    plant : PlantParameters
        One platoon (arrays of shape (N+1,)).
    graph : CommunicationGraph
        Communication graph; `graph.communicated` says which links carry `u_j`.
    reference : Reference
        `r(t)`.
    config : MRACConfig
        Gains and options (as the sampled policy's).
    slots : int or None
        Follower slots of the layout (default `graph.max_in_degree`; pass the scenario's
        `neighbor_slots` to compare gains with the in-env policy).
    seed : int or None
        Seeds [`baselines.mrac.draw_nn_weights`][baselines.mrac.draw_nn_weights] (same draw as
        `MRACPolicy(seed=seed)`).
    initial_gains : "zero" or "ideal"
        Matching gains at `t = 0`: zero (the paper) or
        [`baselines.mrac.ideal_gains`][baselines.mrac.ideal_gains].
    """

    def __init__(
        self,
        plant: PlantParameters,
        graph: CommunicationGraph,
        reference: Reference,
        config: MRACConfig | None = None,
        slots: int | None = None,
        seed: int | None = 0,
        initial_gains: str = "zero",
    ):
        if np.ndim(plant.a1) != 1:
            raise ValueError("ContinuousMRAC integrates one platoon: plant arrays of shape (N+1,)")
        if plant.n_followers != graph.n_followers:
            raise ValueError(
                f"plant has {plant.n_followers} followers, graph has {graph.n_followers}"
            )
        if initial_gains not in ("zero", "ideal"):
            raise ValueError(f"initial_gains must be 'zero' or 'ideal', got {initial_gains!r}")
        self.config = cfg = config if config is not None else MRACConfig()
        self.plant = plant
        self.graph = graph
        self.reference = make_reference(reference)
        self.slots = graph.max_in_degree if slots is None else int(slots)
        n, d, m = graph.n_followers, self.slots, cfg.hidden
        s = d + 1
        self.n_followers, self.n_slots, self.hidden = n, s, m
        table = slot_table(graph, d)
        self._node = table["node"]  # (N, S)
        self._w = table["weight"]
        self._comm = table["communicated"]
        self._prop1 = table["prop1"]
        self._degree = table["degree"]
        self._adj = graph.adjacency[1:]  # (N, N+1)
        # Which follower's input each communicated follower slot reads: one-hot (N, S, N).
        onehot = np.zeros((n, s, n))
        fi, fs = np.nonzero(self._comm[:, :d])
        onehot[fi, fs, self._node[fi, fs] - 1] = 1.0
        self._onehot = onehot
        self._follower_comm = np.zeros((n, s))
        self._follower_comm[:, :d] = self._comm[:, :d]
        self._est = self._w * ~self._comm  # a_ij (1 - rho_ij), zero in the leader slot
        self._est[:, d] = 0.0
        self._e_mask = (~self._prop1).astype(float)
        p = lyapunov_matrix(cfg.q, plant.a1[0], plant.a2[0])
        self._pb = p[:, 1] * plant.b1[0]
        self._b1r = plant.b1[1:] / plant.b1[0]
        self.n_lin = 4 * s + 2
        self._nx = 2 * (n + 1)
        self._o_k = self._nx
        self._o_th = self._o_k + n * self.n_lin
        self._o_w = self._o_th + n * (m + 1)
        self.size = self._o_w + n * 3 * m
        y0 = np.zeros(self.size)
        y0[: self._nx] = np.asarray(plant.x0, dtype=float).ravel()
        if initial_gains == "ideal":
            g = ideal_gains(plant, graph, d)
            k0 = np.concatenate([g["k_m"].reshape(n, 2 * s), g["k_r"], g["uhat"], g["k_e"]], axis=1)
            y0[self._o_k : self._o_th] = k0.ravel()
        if cfg.neural_network:
            theta, w = draw_nn_weights(np.random.default_rng(seed), 1, n, m, cfg.init_scale)
            y0[self._o_th : self._o_w] = theta.ravel()
            y0[self._o_w :] = w.ravel()
        self.y_full0 = y0
        # The ODE state: every entry that can change or matter. Structurally unused gains (empty
        # slots, the estimator of a communicated link, ...) are left out, so that the Jacobian
        # has no zero columns (finite-difference Jacobians of implicit solvers trip on them).
        active = np.ones(self.size, dtype=bool)
        used_k = np.concatenate(
            [
                np.repeat(self._w > 0, 2, axis=1),
                (self._w > 0) & self._comm,
                self._est > 0,
                np.repeat(~self._prop1[:, None], 2, axis=1),
            ],
            axis=1,
        )
        active[self._o_k : self._o_th] = used_k.ravel()
        if not cfg.neural_network:
            active[self._o_th :] = False
        self.active = active
        self.y0 = y0[active]
        self._prepare_fast()

    def expand(self, y: np.ndarray) -> np.ndarray:
        """Full states (..., size) from ODE states (..., n_active) (unused entries at y0)."""
        full = np.broadcast_to(self.y_full0, (*y.shape[:-1], self.size)).copy()
        full[..., self.active] = y
        return full

    def _prepare_fast(self) -> None:
        """Constants of `_rhs1`, the lean right-hand side of a single state."""
        n, s = self.n_followers, self.n_slots
        # Flat indices into x (N+1, 2).ravel() of every state regressor, weights per entry.
        self._f_state_idx = (2 * self._node[..., None] + np.arange(2)).reshape(n, 2 * s)
        self._f_state_w = np.repeat(self._w, 2, axis=1)
        self._f_leader_r = self._w[:, -1] * (self._w[:, -1] > 0)
        self._f_est = self._est
        # Coupling matrix pieces (communicated follower inputs): u = c + M u, M nilpotent.
        fi, fs = np.nonzero(self._follower_comm > 0)
        self._f_pairs = (fi, fs, self._node[fi, fs] - 1)
        depth = 0
        if fi.size:
            reach = np.zeros((n, n))
            reach[fi, self._node[fi, fs] - 1] = 1.0
            power = reach.copy()
            while power.any():
                depth += 1
                power = power @ reach
        self._f_depth = depth
        self._f_src = np.clip(self._node[:, :-1] - 1, 0, n - 1)
        self._f_comm_f = self._follower_comm[:, :-1]
        self._f_x1 = np.ones((n, 1, 3))
        self._f_a1 = np.asarray(self.plant.a1, dtype=float)
        self._f_a2 = np.asarray(self.plant.a2, dtype=float)
        self._f_b1 = np.asarray(self.plant.b1, dtype=float)
        self._f_inputs = np.zeros(n + 1)
        plant = self.plant
        self._f_forcing = make_forcing(
            plant.family, np.asarray(plant.b1, dtype=float), np.asarray(plant.coefficients)
        )
        self._r_const = float(self.reference.value) if self.reference.is_constant else None

    @classmethod
    def from_scenario(
        cls,
        scenario: str | ScenarioConfig = "paper",
        config: MRACConfig | None = None,
        seed: int | None = 0,
        env_seed: int = 0,
        initial_gains: str = "zero",
        **overrides,
    ) -> ContinuousMRAC:
        """The platoon `PlatoonParallelEnv(scenario).reset(seed=env_seed)` draws, its graph,
        reference and observation slots (so gains line up with the in-env policy's)."""
        sc = make_scenario(scenario, **overrides)
        env = PlatoonParallelEnv(scenario=sc)
        env.reset(seed=env_seed)
        return cls(
            env.plant, env.graph, sc.reference, config, sc.neighbor_slots, seed, initial_gains
        )

    # -- the right-hand side ---------------------------------------------------------------------
    def _unpack(self, y: np.ndarray):
        """Views of a state batch `y` (k, size)."""
        k = y.shape[0]
        n, m = self.n_followers, self.hidden
        x = y[:, : self._nx].reshape(k, n + 1, 2)
        gains = y[:, self._o_k : self._o_th].reshape(k, n, self.n_lin)
        theta = y[:, self._o_th : self._o_w].reshape(k, n, m + 1)
        w = y[:, self._o_w :].reshape(k, n, 3, m)
        return x, gains, theta, w

    def _loop(self, r: np.ndarray, y: np.ndarray) -> dict[str, np.ndarray]:
        """Inputs, regressors and errors of a state batch `y` (k, size) at references `r`
        (k,)."""
        cfg = self.config
        n, s = self.n_followers, self.n_slots
        x, gains, theta, w = self._unpack(y)
        k = y.shape[0]
        k_state = gains[..., : 2 * s].reshape(k, n, s, 2)
        k_in = gains[..., 2 * s : 3 * s]
        k_est = gains[..., 3 * s : 4 * s]
        k_e = gains[..., 4 * s :]
        e = self._degree[:, None] * x[:, 1:] - self._adj @ x  # (k, N, 2)
        xs = x[:, self._node]  # (k, N, S, 2)
        om_state = self._w[..., None] * xs
        om_e = e * self._e_mask[:, None]
        xbar = np.concatenate([np.ones((k, n, 1)), x[:, 1:]], axis=-1)
        if cfg.neural_network:
            pre = np.einsum("kni,knim->knm", xbar, w)
            sig = expit(cfg.slope * pre)
            phi = np.concatenate([np.ones((k, n, 1)), sig], axis=-1)
            nn = np.einsum("kni,kni->kn", theta, phi)
        else:
            sig = phi = None
            nn = 0.0
        lin = (
            np.einsum("knsc,knsc->kn", k_state, om_state)
            + np.einsum("kns,ns->kn", k_est, self._est)
            + np.einsum("knc,knc->kn", k_e, om_e)
            + k_in[..., -1] * self._w[:, -1] * r[:, None]  # the leader slot's r
        )
        c = lin / self._degree - nn
        # Communicated follower inputs at the same instant: (I - M) u = c.
        coef = k_in * self._w * self._follower_comm / self._degree[:, None]  # (k, N, S)
        if self._onehot.any():
            mat = np.einsum("kns,nsj->knj", coef, self._onehot)
            u = np.linalg.solve(np.eye(n) - mat, c[..., None])[..., 0]
        else:
            u = c
        u_slots = u[:, np.clip(self._node - 1, 0, n - 1)] * self._follower_comm
        u_slots[..., -1] = r[:, None] * (self._w[:, -1] > 0)
        om_in = self._w * u_slots
        return {
            "x": x,
            "e": e,
            "u": u,
            "omega": np.concatenate(
                [
                    om_state.reshape(k, n, 2 * s),
                    om_in,
                    np.broadcast_to(self._est, (k, n, s)),
                    om_e,
                ],
                axis=-1,
            ),
            "phi": phi,
            "sig": sig,
            "xbar": xbar,
            "theta": theta,
        }

    def _rhs1(self, t: float, y: np.ndarray) -> np.ndarray:
        """[`rhs`][baselines.continuous.ContinuousMRAC.rhs] for one state `y` (size,): the same
        law with fewer numpy calls."""
        cfg = self.config
        n, s, m = self.n_followers, self.n_slots, self.hidden
        r = self._r_const if self._r_const is not None else float(self.reference(np.asarray(t)))
        x = y[: self._nx].reshape(n + 1, 2)
        gains = y[self._o_k : self._o_th].reshape(n, self.n_lin)
        e = self._degree[:, None] * x[1:] - self._adj @ x
        omega = np.empty((n, self.n_lin))
        omega[:, : 2 * s] = self._f_state_w * y[self._f_state_idx]
        omega[:, 3 * s : 4 * s] = self._f_est
        omega[:, 4 * s :] = e * self._e_mask[:, None]
        k_in = gains[:, 2 * s : 3 * s]
        # Everything but the input regressors, then the leader's r.
        c = np.vecdot(gains[:, : 2 * s], omega[:, : 2 * s])
        c += np.vecdot(gains[:, 3 * s :], omega[:, 3 * s :])
        c += k_in[:, -1] * self._f_leader_r * r
        c /= self._degree
        if cfg.neural_network:
            theta = y[self._o_th : self._o_w].reshape(n, m + 1)
            w = y[self._o_w :].reshape(n, 3, m)
            xbar = self._f_x1.copy()
            xbar[:, 0, 1:] = x[1:]
            sig = expit(cfg.slope * (xbar @ w)[:, 0, :])
            c -= theta[:, 0] + np.vecdot(theta[:, 1:], sig)
        u = c
        if self._f_depth:
            fi, fs, fj = self._f_pairs
            mat = np.zeros((n, n))
            mat[fi, fj] = k_in[fi, fs] * self._w[fi, fs] / self._degree[fi]
            for _ in range(self._f_depth):
                u = c + mat @ u
        omega[:, 2 * s : 3 * s - 1] = self._w[:, :-1] * self._f_comm_f * u[self._f_src]
        omega[:, 3 * s - 1] = self._f_leader_r * r
        dy = np.empty(self.size)
        inputs = self._f_inputs
        inputs[0] = r
        inputs[1:] = u
        p, v = x[:, 0], x[:, 1]
        acc = self._f_a1 * p + self._f_a2 * v + self._f_b1 * inputs
        if self._f_forcing is not None:
            acc += self._f_forcing(p, v)
        dx = dy[: self._nx].reshape(n + 1, 2)
        dx[:, 0] = v
        dx[:, 1] = acc
        if not cfg.adapt:
            dy[self._nx :] = 0.0
            return dy
        beta = e @ self._pb
        norm = 1.0
        if cfg.normalized:
            norm = 1.0 + np.vecdot(omega, omega)
            if cfg.neural_network:
                norm += 1.0 + np.vecdot(sig, sig)
        g = cfg.gamma * beta / norm
        dy[self._o_k : self._o_th] = (-g[:, None] * omega).ravel()
        if cfg.neural_network:
            gn = g * self._b1r
            dth = dy[self._o_th : self._o_w].reshape(n, m + 1)
            dth[:, 0] = gn
            dth[:, 1:] = gn[:, None] * sig
            q = (gn * cfg.slope)[:, None] * theta[:, 1:] * sig * (1.0 - sig)
            dy[self._o_w :] = (xbar[:, 0, :, None] * q[:, None, :]).ravel()
        else:
            dy[self._o_th :] = 0.0
        return dy

    def rhs(self, t: float, y: np.ndarray) -> np.ndarray:
        """`dy/dt` of the ODE state `y` (n_active,) or (n_active, k) (vectorized)."""
        if y.ndim == 1:
            full = self.y_full0.copy()
            full[self.active] = y
            return self._rhs1(t, full)[self.active]
        full = np.repeat(self.y_full0[:, None], y.shape[1], axis=1)
        full[self.active] = y
        return self._rhs_batch(t, full)[self.active]

    def _rhs_batch(self, t: float, y: np.ndarray) -> np.ndarray:
        """`dy/dt` for a batch `y` (size, k), written for clarity (the reference form)."""
        cfg = self.config
        flat = y.ndim == 1
        yk = y[None, :] if flat else y.T
        k = yk.shape[0]
        r = np.full(k, float(self.reference(np.asarray(t))))
        parts = self._loop(r, yk)
        x, u, e = parts["x"], parts["u"], parts["e"]
        dy = np.empty_like(yk)
        dx = self.plant.derivative(x, u, r)
        dy[:, : self._nx] = dx.reshape(k, -1)
        if cfg.adapt:
            omega, phi = parts["omega"], parts["phi"]
            beta = e @ self._pb  # (k, N)
            norm = 1.0
            if cfg.normalized:
                norm = 1.0 + np.einsum("kni,kni->kn", omega, omega)
                if phi is not None:
                    norm = norm + np.einsum("kni,kni->kn", phi, phi)
            g = cfg.gamma * beta / norm  # (k, N)
            dy[:, self._o_k : self._o_th] = (-g[..., None] * omega).reshape(k, -1)
            if phi is not None:
                gn = g * self._b1r
                dy[:, self._o_th : self._o_w] = (gn[..., None] * phi).reshape(k, -1)
                sig = parts["sig"]
                q = parts["theta"][..., 1:] * cfg.slope * sig * (1.0 - sig)
                dw = gn[..., None, None] * parts["xbar"][..., :, None] * q[..., None, :]
                dy[:, self._o_w :] = dw.reshape(k, -1)
            else:
                dy[:, self._o_th :] = 0.0
        else:
            dy[:, self._nx :] = 0.0
        return dy[0] if flat else dy.T

    # -- solving ---------------------------------------------------------------------------------
    def jacobian(self, t: float, y: np.ndarray) -> np.ndarray:
        """`d(dy/dt)/dy` (n_active, n_active) by forward differences in one vectorized call."""
        f0 = self.rhs(t, y)
        h = _SQRT_EPS * np.maximum(np.abs(y), 1.0)
        return (self.rhs(t, y[:, None] + np.diag(h)) - f0[:, None]) / h

    def inputs(self, t: float, y: np.ndarray) -> np.ndarray:
        """`u_i` (N,) of the ODE state `y` (n_active,) at time `t`."""
        r = np.asarray(self.reference(np.asarray([t])), dtype=float)
        return self._loop(r, self.expand(y)[None])["u"][0]

    def solve(
        self,
        t_end: float = 40.0,
        t_eval: np.ndarray | str | None = None,
        method: str = "LSODA",
        rtol: float = 1e-8,
        atol: float = 1e-10,
        state_bound: float = 1e6,
        input_bound: float | None = None,
        **kwargs,
    ) -> ContinuousSolution:
        """Integrate from 0 to `t_end` with `scipy.integrate.solve_ivp`.

        Parameters
        ----------
        t_end : float
            Final time [s].
        t_eval : ndarray, "steps" or None
            Output times (default every 0.01 s); `"steps"`: every step the solver took.
        method : str
            A `solve_ivp` method. `LSODA` (default; switches between Adams and BDF by
            itself), `BDF` and `Radau` get
            [`jacobian`][baselines.continuous.ContinuousMRAC.jacobian]; `DOP853`/`RK45` are explicit
            (fine for the normalised laws, slow on the paper's stiff gains).
        rtol : float
            Relative tolerance of the solver.
        atol : float
            Absolute tolerance, for every state (gains included).
        state_bound : float
            Stop (`success=False`) when any state (gains included) exceeds this in magnitude.
        input_bound : float or None
            Also stop when any `|u_i|` exceeds this (costs one more input evaluation per step).
        **kwargs
            More `solve_ivp` options (`max_step`, ...).

        Notes
        -----
        Dense linear algebra of the implicit solvers runs in BLAS; on a loaded machine a
        multi-threaded OpenBLAS makes it many times slower. The scripts set
        `OPENBLAS_NUM_THREADS=1`; with `threadpoolctl` installed this method limits BLAS to
        one thread itself.
        """
        if t_eval is None:
            t_eval = np.linspace(0.0, t_end, round(t_end / 0.01) + 1)
        elif isinstance(t_eval, str):
            if t_eval != "steps":
                raise ValueError(f't_eval must be an array, "steps" or None, got {t_eval!r}')
            t_eval = None
        else:
            t_eval = np.asarray(t_eval, dtype=float)

        def state_escape(t, y):
            return state_bound - np.max(np.abs(y))

        state_escape.terminal = True
        events = [state_escape]
        if input_bound is not None:

            def input_escape(t, y):
                return input_bound - np.max(np.abs(self.inputs(t, y)))

            input_escape.terminal = True
            events.append(input_escape)
        if method in ("LSODA", "BDF", "Radau"):
            kwargs.setdefault("jac", self.jacobian)
        with _one_blas_thread():
            sol = solve_ivp(
                self.rhs,
                (0.0, float(t_end)),
                self.y0,
                method=method,
                t_eval=t_eval,
                rtol=rtol,
                atol=atol,
                events=events,
                **kwargs,
            )
        y = self.expand(sol.y.T)  # (T, size)
        time = sol.t
        reached = float(sol.t[-1]) if sol.t.size else 0.0
        if sol.status == 1:
            hits = [ev[0] for ev in sol.t_events if ev.size]
            reached = float(min(hits)) if hits else reached
        parts = self._loop(np.asarray(self.reference(time), dtype=float).reshape(-1), y)
        x, gains, theta, w = self._unpack(y)
        t_n = y.shape[0]
        n, s = self.n_followers, self.n_slots
        return ContinuousSolution(
            time=time,
            states=x.copy(),
            inputs=parts["u"],
            sync_error=parts["e"],
            gains={
                "k_m": gains[..., : 2 * s].reshape(t_n, n, s, 2).copy(),
                "k_r": gains[..., 2 * s : 3 * s].copy(),
                "uhat": gains[..., 3 * s : 4 * s].copy(),
                "k_e": gains[..., 4 * s :].copy(),
                "theta": theta.copy(),
                "W": w.copy(),
            },
            success=bool(sol.status == 0),
            message=str(sol.message) if sol.status != 1 else "a state or input left its bound",
            t_final=reached,
            nfev=int(sol.nfev),
        )


_SQRT_EPS = float(np.sqrt(np.finfo(float).eps))


def _one_blas_thread():
    """A context that limits BLAS to one thread, if `threadpoolctl` is installed."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        return contextlib.nullcontext()
    return threadpool_limits(limits=1, user_api="blas")
