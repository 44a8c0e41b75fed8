"""The paper's distributed MRAC with NN uncertainty cancellation and input estimation (SPEC 2).

One controller per follower ``i``, computed from that follower's observation and its own adaptive
state only. What it knows (:class:`platoon_env.simulation.KnownParameters`): its ``b_i`` (hence
``sgn k*_ri = +1``), the reference model ``A_0, b_0`` and the control period. It never reads
``A_i``, ``f_i`` or another agent's internals.

The law
-------
Let ``N_i`` be the in-neighbours of ``i`` with weights ``a_ij`` (the leader, ``j = 0``, is one
when ``a_i0 > 0``: its "input" is ``r``, always known to it), ``d_i = sum_j a_ij`` and
``e_i = sum_j a_ij (x_i - x_j)``. With ``rho_ij = 1`` when ``u_j`` is known this period (the
leader's ``r`` always; a follower's input when the link carries it and it arrived):

.. math::

    u_i = \\frac{1}{d_i}\\Big[\\sum_{j\\in N_i} a_{ij}\\big(k_{mij}^\\top x_j
          + \\rho_{ij} k_{rij} u_j + (1-\\rho_{ij}) \\hat u_{ji}\\big) + k_{mi}^\\top e_i\\Big]
          - \\theta_i^\\top \\phi_i .

This is Theorem 1 (all ``rho = 1``), Theorem 2 (all ``rho = 0``), or a mix per link, and a lost
input falls back to that link's estimator. An agent whose only in-neighbour is the leader uses
Proposition 1 instead: ``u_i = k_mi0^T x_i + k_ri0 r - theta_i^T phi_i`` (its state regressor
is its own ``x_i``, no ``k_mi^T e_i`` term). Collect the regressors of agent ``i`` as

    ``omega_i = [a_ij x_j (every slot), a_ij rho_ij u_j, a_ij (1 - rho_ij), e_i]``

(Proposition 1: ``a_i0 x_i`` in the leader slot, no ``e_i``) with parameters
``K_i = [k_mij, k_rij, uhat_ji, k_mi]``, and let ``beta_i = b_0^T P e_i`` with ``P`` from
``P A_0 + A_0^T P = -Q``, ``n_i = 1 + |omega_i|^2 + |phi_i|^2`` (normalised laws) or
``n_i = 1`` (the paper's laws). The adaptive laws (SPEC section 2 with the errata fixed) are

.. math::

    \\dot K_i = -\\gamma \\beta_i \\omega_i / n_i, \\qquad
    \\dot\\theta_i = +\\gamma \\tfrac{b_{1i}}{b_{10}} \\beta_i \\phi_i / n_i, \\qquad
    \\dot W_i = +\\gamma \\tfrac{b_{1i}}{b_{10}} \\beta_i \\bar x_i
                (v_i \\odot \\sigma'(s_i))^\\top / n_i,

(``e_i^T P b_i = (b1_i / b1_0) beta_i``), with the NN ``s_i = W_i^T [1, x_i]``,
``phi_i = [1, sigma(s_i)]``, ``sigma(s) = 1 / (1 + exp(-a s))``, ``v_i = theta_i[1:]``.

Sampled data and discretization
-------------------------------
The controller acts once per control period ``dt`` on the sampled observation: states at
``t_k`` and the neighbours' inputs of the previous period. At each call the laws take one
explicit Euler step of length ``dt`` with the regressors and error sampled at ``t_k``
("update, then act"), then ``u_i(t_k)`` is computed with the updated gains and held by the env.
The first call after a reset only acts (gains at their initial values at ``t = 0``). With the
normalised laws this is the discrete-time normalised gradient algorithm; its per-step gain
``gamma dt |b_0^T P|`` is what has to stay small (SPEC section 4; measurements in the README).
While a communicated input arrives, the link's estimator is kept equal to the term it replaces
(``uhat_ji = k_rij u_j``), so that a lost packet switches to the estimator without a jump.

Default gains (measured, ``scripts/baseline_checks.py``; README)
-----------------------------------------------------------------
``gamma = 0.5``, ``Q = diag(100, 1)`` (the paper's), normalised laws, ``m = 5``, ``a = 1``, and
``gamma`` capped at ``0.005 / dt`` for control periods above 0.01 s. At ``dt = 0.01 s`` the
normalised laws synchronize ``paper`` and ``paper-estimation`` to below 1e-4 for
``gamma`` in [0.3, 1] (``gamma dt <= 0.01``) and fail at ``gamma = 3``; at ``dt = 0.05 s`` they
need ``gamma dt <= 0.005``. The paper's literal gains (:data:`PAPER_GAINS`, unnormalised
``gamma = 10``) diverge at ``dt = 0.01 s`` with communicated inputs and do not synchronize with
estimated ones.

Implementation
--------------
Everything is an array over (platoon ``B``, follower ``N``, ...): no Python loop over platoons or
agents in :meth:`MRACPolicy.act`. The graph structure is read from the first observation after a
(partial) reset, so each platoon of a batch may have its own graph. Per step, one gather pulls
every observation entry the law needs into a flat regressor buffer; the gains of agent ``i`` are
one flat vector ``Theta_i`` with ``u_i = (S_i * Theta_i) . Omega_i``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.linalg import solve_continuous_lyapunov
from scipy.special import expit

from baselines.policy import PlatoonPolicy
from platoon_env.config import from_dict
from platoon_env.dynamics import PlantParameters
from platoon_env.graph import CommunicationGraph
from platoon_env.observations import OWN, SLOT
from platoon_env.simulation import KnownParameters


@dataclass(frozen=True)
class MRACConfig:
    """Gains and options of the distributed MRAC.

    Attributes
    ----------
    gamma : float
        Adaptation gain ``gamma > 0`` (the paper: 10).
    max_gamma_dt : float or None
        Cap on the per-period gain: the laws use ``min(gamma, max_gamma_dt / dt)`` at control
        period ``dt`` (``None``: no cap). The normalised laws stay stable for
        ``gamma * dt <= ~0.01`` (measured; README), so the default 0.005 keeps
        ``gamma = 0.5`` for ``dt <= 0.01 s`` and lowers it for longer periods.
    q : (float, float)
        ``Q = diag(q)`` of the Lyapunov equation ``P A_0 + A_0^T P = -Q`` (the paper: (100, 1)).
    normalized : bool
        Divide every law by ``n_i = 1 + |omega_i|^2 + |phi_i|^2`` (the paper: no).
    hidden : int
        Hidden units ``m`` of the NN (SPEC: 5).
    slope : float
        Sigmoid slope ``a`` (SPEC: 1).
    init_scale : float
        NN weights ``theta_i`` and ``W_i`` start uniform in ``[-init_scale, init_scale]``.
    neural_network : bool
        Use the NN term ``-theta^T phi`` (off: ``theta = 0``, no NN laws).
    adapt : bool
        Run the adaptive laws (off: gains stay at their initial or :meth:`~MRACPolicy.set_gains`
        values).
    """

    gamma: float = 0.5
    max_gamma_dt: float | None = 0.005
    q: tuple[float, float] = (100.0, 1.0)
    normalized: bool = True
    hidden: int = 5
    slope: float = 1.0
    init_scale: float = 0.3
    neural_network: bool = True
    adapt: bool = True

    def __post_init__(self) -> None:
        for name in ("gamma", "slope"):
            value = getattr(self, name)
            if isinstance(value, bool) or not np.isfinite(value) or value <= 0:
                raise ValueError(f"MRACConfig.{name} must be a finite number > 0, got {value!r}")
        try:
            q = tuple(float(v) for v in self.q)
        except (TypeError, ValueError):
            raise ValueError(
                f"MRACConfig.q must be two numbers (Q = diag(q)), got {self.q!r}"
            ) from None
        if len(q) != 2 or not all(np.isfinite(v) and v > 0 for v in q):
            raise ValueError(f"MRACConfig.q must be two finite numbers > 0, got {self.q!r}")
        object.__setattr__(self, "q", q)
        if isinstance(self.hidden, bool) or not isinstance(self.hidden, int) or self.hidden < 1:
            raise ValueError(f"MRACConfig.hidden must be an integer >= 1, got {self.hidden!r}")
        if self.max_gamma_dt is not None and not (
            np.isfinite(self.max_gamma_dt) and self.max_gamma_dt > 0
        ):
            raise ValueError(
                f"MRACConfig.max_gamma_dt must be > 0 or None, got {self.max_gamma_dt!r}"
            )
        if not np.isfinite(self.init_scale) or self.init_scale < 0:
            raise ValueError(f"MRACConfig.init_scale must be >= 0, got {self.init_scale!r}")

    def effective_gamma(self, dt: float) -> float:
        """The gain used at control period ``dt``: ``min(gamma, max_gamma_dt / dt)``."""
        if self.max_gamma_dt is None:
            return float(self.gamma)
        return float(min(self.gamma, self.max_gamma_dt / dt))

    def replace(self, **changes: Any) -> MRACConfig:
        """A copy with some fields changed (unknown keys are a ``ValueError``)."""
        return from_dict(MRACConfig, {**dataclasses.asdict(self), **changes})


#: The paper's literal gains: gamma = 10, Q = diag(100, 1), unnormalised laws. Unstable as a
#: sampled-data controller at the env's control period (SPEC section 4; README).
PAPER_GAINS = MRACConfig(gamma=10.0, max_gamma_dt=None, q=(100.0, 1.0), normalized=False)


def lyapunov_matrix(q: tuple[float, float], leader_a1: float, leader_a2: float) -> np.ndarray:
    """``P`` solving ``P A_0 + A_0^T P = -diag(q)`` for ``A_0 = [[0, 1], [a1_0, a2_0]]``.

    Raises ``ValueError`` unless ``A_0`` is Hurwitz (then no ``P > 0`` exists).
    """
    a0 = np.array([[0.0, 1.0], [float(leader_a1), float(leader_a2)]])
    if not (np.linalg.eigvals(a0).real < 0).all():
        raise ValueError(
            f"the reference model A_0 = {a0.tolist()} is not Hurwitz: the Lyapunov equation "
            "P A_0 + A_0^T P = -Q has no positive definite solution (use a1_0 < 0 and a2_0 < 0)"
        )
    p = solve_continuous_lyapunov(a0.T, -np.diag(q))
    return 0.5 * (p + p.T)


def draw_nn_weights(
    rng: np.random.Generator, batch: int, n_followers: int, hidden: int, scale: float
) -> tuple[np.ndarray, np.ndarray]:
    """Initial NN weights: ``theta`` (batch, N, m+1) then ``W`` (batch, N, 3, m), uniform.

    The one place both implementations (this policy and :mod:`baselines.continuous`) draw them,
    so that the same seed gives the same network.
    """
    theta = rng.uniform(-scale, scale, size=(batch, n_followers, hidden + 1))
    w = rng.uniform(-scale, scale, size=(batch, n_followers, 3, hidden))
    return theta, w


def slot_table(graph: CommunicationGraph, slots: int) -> dict[str, np.ndarray]:
    """The controller's neighbour slots of one graph: ``slots`` follower slots, then the leader.

    Returns ``node`` (N, S) node index per slot (the own index ``i`` in the leader slot of a
    Proposition-1 agent, whose state regressor is ``x_i``), ``weight`` (N, S) ``a_ij``,
    ``communicated`` (N, S) whether ``u_j`` is sent (the leader's ``r`` always), ``prop1`` (N,)
    and ``degree`` (N,) ``d_i``.
    """
    nbr, weight, comm = graph.neighbor_table(slots)
    n = graph.n_followers
    leader = graph.leader_weight
    prop1 = (leader > 0) & ~(weight > 0).any(axis=1)
    node = np.concatenate([nbr, np.where(prop1, np.arange(1, n + 1), 0)[:, None]], axis=1)
    weight = np.concatenate([weight, leader[:, None]], axis=1)
    comm = np.concatenate([comm, (leader > 0)[:, None]], axis=1)
    return {
        "node": node,
        "weight": weight,
        "communicated": comm & (weight > 0),
        "prop1": prop1,
        "degree": weight.sum(axis=1),
    }


def ideal_gains(plant: PlantParameters, graph: CommunicationGraph, slots: int) -> dict:
    """Matching gains of one platoon in this controller's slot layout (SPEC section 2).

    ``k_m`` (N, S, 2): ``k*_mij = (A_j - A_i)[1, :] / b1_i`` in follower slots,
    ``k*_mi0 = (A_0 - A_i)[1, :] / b1_i`` in the leader slot (also Proposition 1's ``k*_m1``);
    ``k_r`` (N, S): ``k*_rij = b1_j / b1_i``; ``k_e`` (N, 2): ``k*_mi = (A_0 - A_i)[1, :] / b1_i``
    (0 for Proposition-1 agents, which have no ``e_i`` term); ``uhat`` (N, S): zeros (the ideal
    estimate ``k*_rij u_j`` is a signal, not a constant). Empty slots are 0.
    """
    table = slot_table(graph, slots)
    a1 = np.asarray(plant.a1, dtype=float)
    a2 = np.asarray(plant.a2, dtype=float)
    b1 = np.asarray(plant.b1, dtype=float)
    n = graph.n_followers
    i = np.arange(1, n + 1)[:, None]
    used = table["weight"] > 0
    # The leader slot's comparison vehicle is the leader, even for Proposition 1 (node = i).
    j = table["node"].copy()
    j[:, -1] = 0
    k_m = np.stack([(a1[j] - a1[i]) / b1[i], (a2[j] - a2[i]) / b1[i]], axis=-1)
    k_m *= used[..., None]
    k_r = np.where(used, b1[j] / b1[i], 0.0)
    row = np.stack([a1[0] - a1[1:], a2[0] - a2[1:]], axis=-1) / b1[1:, None]
    k_e = np.where(table["prop1"][:, None], 0.0, row)
    return {"k_m": k_m, "k_r": k_r, "uhat": np.zeros_like(k_r), "k_e": k_e}


class MRACPolicy(PlatoonPolicy):
    """The distributed MRAC baseline as a batched :class:`~baselines.policy.PlatoonPolicy`.

    Parameters
    ----------
    config : MRACConfig, dict or None
        Gains and options (default :class:`MRACConfig`: the documented in-env default).
    seed : int or None
        Seeds the generator of the initial NN weights; :meth:`reset_platoons` with a ``seed``
        re-seeds it. ``reset(env, seed)`` with the same seed gives the same weights.
    **overrides
        Fields of :class:`MRACConfig`, e.g. ``MRACPolicy(gamma=2.0)``.
    """

    def __init__(
        self, config: MRACConfig | dict | None = None, seed: int | None = 0, **overrides: Any
    ):
        if config is None:
            config = MRACConfig()
        elif isinstance(config, dict):
            config = from_dict(MRACConfig, config)
        elif not isinstance(config, MRACConfig):
            raise ValueError(f"config must be an MRACConfig or a dict, got {type(config).__name__}")
        if overrides:
            config = config.replace(**overrides)
        self.config = config
        self._rng = np.random.default_rng(seed)
        self._shape: tuple[int, int, int] | None = None

    # -- layout ----------------------------------------------------------------------------------
    def _allocate(self, known: KnownParameters) -> None:
        b, n = np.shape(known.b1)
        d = known.layout.slots
        m = self.config.hidden
        s = d + 1
        self._shape = (b, n, d)
        self._obs_shape = (b, n, known.layout.size)
        self.control_period = float(known.control_period)
        # Omega = [state 2S | input S | estimator S | e 2 | phi m+1 | 1]; then xbar 3, e 2, recv S.
        o_state, o_input, o_est, o_e = 0, 2 * s, 3 * s, 4 * s
        o_phi = 4 * s + 2
        o_one = o_phi + m + 1
        n_omega = o_one + 1
        o_xbar = n_omega
        o_err = o_xbar + 3
        o_recv = o_err + 2
        o_uraw = o_recv + s
        n_total = o_uraw + s
        self._sl = {
            "state": slice(o_state, o_input),
            "input": slice(o_input, o_est),
            "est": slice(o_est, o_e),
            "e": slice(o_e, o_phi),
            "lin": slice(0, o_phi),
            "phi": slice(o_phi, o_one),
            "omega": slice(0, n_omega),
            "xbar": slice(o_xbar, o_err),
            "err": slice(o_err, o_recv),
            "recv": slice(o_recv, o_uraw),
            "uraw": slice(o_uraw, n_total),
        }
        self._n_omega = n_omega
        # Gather table (local observation indices) for a Theorem-1/2 agent, and its variant for
        # a Proposition-1 agent (leader slot state -> own state).
        local = np.zeros(n_total, dtype=np.intp)
        slot_base = np.array([OWN + SLOT * k for k in range(d)], dtype=np.intp)
        local[o_state:o_input:2] = np.append(slot_base + 1, 6)
        local[o_state + 1 : o_input : 2] = np.append(slot_base + 2, 7)
        local[o_input:o_est] = np.append(slot_base + 4, 8)
        local[o_est:o_e] = np.append(slot_base + 3, 0)
        local[o_e:o_phi] = (3, 4)
        local[o_xbar:o_err] = (0, 0, 1)
        local[o_err:o_recv] = (3, 4)
        local[o_recv:o_uraw] = np.append(slot_base + 3, 0)
        local[o_uraw:n_total] = np.append(slot_base + 4, 0)
        local_p1 = local.copy()
        local_p1[o_input - 2 : o_input] = (0, 1)
        self._local = np.stack([local, local_p1])
        self._agent_base = (np.arange(b * n, dtype=np.intp) * known.layout.size).reshape(b, n, 1)
        f64 = np.float64
        self._idx = np.zeros((b, n, n_total), dtype=np.intp)
        self._mul = np.zeros((b, n, n_total), dtype=f64)
        self._add = np.zeros((b, n, n_total), dtype=f64)
        self._scale = np.zeros((b, n, n_omega), dtype=f64)  # S_i: 1/d_i (lin), -1 (NN), 0
        self._h = np.zeros((b, n, n_omega), dtype=f64)  # gamma dt [1 (lin), b1_i/b1_0 (NN), 0]
        self._hw = np.zeros((b, n, 1), dtype=f64)  # gamma dt a b1_i / b1_0
        self._b1_ratio = np.zeros((b, n), dtype=f64)
        self._pb = np.zeros((b, 1, 2), dtype=f64)  # P b_0 per platoon
        # Adaptive state: Theta = [k_m (2S), k_r (S), uhat (S), k_e (2), theta (m+1), 0].
        self._theta = np.zeros((b, n, n_omega), dtype=f64)
        self._w = np.zeros((b, n, 3, m), dtype=f64)
        self._fresh = np.ones(b, dtype=bool)
        self._any_fresh = True
        self._carries = np.zeros(b, dtype=bool)
        # Per-step buffers (views of them: _make_views).
        self._z = np.zeros((b, n, n_total), dtype=f64)
        self._s = np.zeros((b, n, 1, m), dtype=f64)
        self._c = np.zeros((b, n, 1), dtype=f64)
        self._cw = np.zeros((b, n, 1), dtype=f64)
        self._tmp = np.zeros((b, n, n_omega), dtype=f64)
        self._q = np.zeros((b, n, m), dtype=f64)
        self._dw = np.zeros((b, n, 3, m), dtype=f64)
        self._ones_m = np.ones((b, n, m), dtype=f64)
        self._tmp_s = np.zeros((b, n, s), dtype=f64)
        self._recv_mask = np.zeros((b, n, s), dtype=bool)
        self._u = np.zeros((b, n), dtype=f64)
        self._a64 = np.zeros((b, n), dtype=f64)
        self._inv_umax = np.full((b, n), 1.0 / float(known.u_max))
        self._act = np.zeros((b, n, 1), dtype=np.float32)
        self._lo = np.full((b, n), -1.0)
        self._hi = np.full((b, n), 1.0)
        self._track = True
        self._make_views()

    def _make_views(self) -> None:
        """Views into the buffers, made once (slicing costs as much as arithmetic on arrays this
        small). Rebuilt after unpickling or copying, since views do not survive either."""
        z, sl, th = self._z, self._sl, self._theta
        phi = sl["phi"]
        self._v_omega = z[..., sl["omega"]]
        self._v_phi_sig = z[..., phi.start + 1 : phi.stop]
        self._v_xbar_row = z[..., sl["xbar"]][..., None, :]
        self._v_xbar_col = z[..., sl["xbar"]][..., :, None]
        self._v_err = z[..., sl["err"]]
        self._v_recv = z[..., sl["recv"]]
        self._v_uraw = z[..., sl["uraw"]]
        self._v_s = self._s[..., 0, :]
        self._v_theta_u = th[..., sl["input"]]
        self._v_theta_est = th[..., sl["est"]]
        self._v_theta_v = th[..., phi.start + 1 : phi.stop]  # v_i = theta_i[1:]
        self._v_c = self._c[..., 0]
        self._v_q_row = self._q[..., None, :]
        self._v_act = self._act[..., 0]

    def __getstate__(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if not k.startswith("_v_")}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        if self._shape is not None:
            self._make_views()

    # -- reset -----------------------------------------------------------------------------------
    def reset_platoons(
        self,
        known: KnownParameters,
        plant: PlantParameters | None = None,
        index: np.ndarray | None = None,
        seed: int | None = None,
    ) -> None:
        """Zero the gains of platoons ``index`` (all when ``None``) and draw their NN weights.

        The graph of each reset platoon is read from its next observation (the first of its new
        episode). ``seed`` re-seeds the weight generator first.
        """
        if not known.is_batched:
            known = known.batched()
        b, n = np.shape(known.b1)
        shape = (b, n, known.layout.slots)
        if index is None or self._shape != shape or self.control_period != known.control_period:
            if index is not None and self._shape is not None and self._shape != shape:
                raise ValueError(
                    f"reset_platoons(index=...) got parameters for (B, N, slots) = {shape}, but "
                    f"the policy holds {self._shape}; reset every platoon (index=None) to resize"
                )
            self._allocate(known)
            index = np.arange(b)
        index = np.atleast_1d(np.asarray(index))
        if index.dtype == bool:
            index = np.flatnonzero(index)
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        cfg = self.config
        sl = self._sl
        # Reference model, P and the known b_i of the reset platoons.
        for k in np.unique(np.stack([known.leader_a1[index], known.leader_a2[index]], -1), axis=0):
            p = lyapunov_matrix(cfg.q, *k)
            rows = index[(known.leader_a1[index] == k[0]) & (known.leader_a2[index] == k[1])]
            self._pb[rows, 0] = p[:, 1] * np.asarray(known.leader_b1)[rows, None]
        self._b1_ratio[index] = known.b1[index] / np.asarray(known.leader_b1)[index, None]
        self._theta[index] = 0.0
        self._w[index] = 0.0
        if cfg.neural_network:
            theta, w = draw_nn_weights(self._rng, index.size, n, cfg.hidden, cfg.init_scale)
            self._theta[index, :, sl["phi"]] = theta
            self._w[index] = w
        self._fresh[index] = True
        self._any_fresh = True

    def _read_structure(self, obs: np.ndarray) -> None:
        """Gather tables of the freshly reset platoons, from their first observation."""
        rows = np.flatnonzero(self._fresh)
        _, n, d = self._shape
        cfg = self.config
        sl = self._sl
        o = obs[rows]
        weight = np.concatenate([o[..., OWN::SLOT][..., :d], o[..., 5:6]], axis=-1)
        if not (np.isfinite(weight).all() and (weight >= 0).all()):
            raise ValueError("observation weights must be finite and >= 0")
        used = weight > 0
        degree = weight.sum(axis=-1)
        if not (degree > 0).all():
            bad = np.argwhere(degree <= 0)[0]
            raise ValueError(
                f"follower {bad[1] + 1} of platoon {rows[bad[0]]} has no in-neighbour in its "
                "observation: the graph violates Assumption 3"
            )
        prop1 = used[..., d] & ~used[..., :d].any(axis=-1)
        self._idx[rows] = self._local[prop1.astype(np.intp)] + self._agent_base[rows]
        mul = np.zeros((rows.size, n, self._z.shape[-1]))
        add = np.zeros_like(mul)
        mul[..., sl["state"]] = np.repeat(weight, 2, axis=-1)
        mul[..., sl["input"]] = weight
        follower_w = weight.copy()
        follower_w[..., d] = 0.0  # the leader's r is always known: no estimator
        mul[..., sl["est"]] = -follower_w
        add[..., sl["est"]] = follower_w
        mul[..., sl["e"]] = (~prop1)[..., None]
        if cfg.neural_network:
            add[..., sl["phi"].start] = 1.0
        add[..., sl["omega"].stop - 1] = 1.0
        add[..., sl["xbar"].start] = 1.0
        mul[..., sl["xbar"].start + 1 : sl["xbar"].stop] = 1.0
        mul[..., sl["err"]] = 1.0
        mul[..., sl["recv"]] = follower_w > 0
        mul[..., sl["uraw"]] = follower_w > 0
        self._mul[rows] = mul
        self._add[rows] = add
        scale = np.zeros((rows.size, n, self._n_omega))
        scale[..., sl["lin"]] = 1.0 / degree[..., None]
        scale[..., sl["phi"]] = -1.0 if cfg.neural_network else 0.0  # u = ... - theta^T phi
        self._scale[rows] = scale
        gdt = cfg.effective_gamma(self.control_period) * self.control_period
        h = np.zeros_like(scale)
        if cfg.adapt:
            h[..., sl["lin"]] = gdt
            if cfg.neural_network:  # theta's law has the opposite sign: theta -= -h c phi
                h[..., sl["phi"]] = -gdt * self._b1_ratio[rows][..., None]
        self._h[rows] = h
        self._hw[rows, :, 0] = gdt * cfg.slope * self._b1_ratio[rows] if cfg.adapt else 0.0
        # Estimators track communicated terms only where some input arrives (first observation:
        # the links that carry inputs).
        self._carries[rows] = (o[..., OWN + 3 :: SLOT][..., :d] > 0.5).any(axis=(1, 2))
        self._track = bool(self._carries.any())

    # -- acting ----------------------------------------------------------------------------------
    def act(self, obs: np.ndarray) -> np.ndarray:
        """Update every follower's laws with its sampled observation, then its input (B, N, 1)."""
        if self._shape is None or obs.shape != self._obs_shape:
            if self._shape is None:
                raise ValueError("MRACPolicy.act called before reset: call policy.reset(env)")
            raise ValueError(
                f"observations of shape {obs.shape}, but the policy was reset for "
                f"{self._obs_shape} (B, N, obs_dim); reset it with the env"
            )
        first = self._any_fresh
        if first:
            self._read_structure(np.asarray(obs, dtype=np.float64))
        z = self._z
        z[...] = obs.reshape(-1)[self._idx]  # the gather (float32 -> float64)
        z *= self._mul
        z += self._add
        cfg = self.config
        if cfg.neural_network:
            np.matmul(self._v_xbar_row, self._w, out=self._s)
            if cfg.slope != 1.0:
                self._s *= cfg.slope
            expit(self._v_s, out=self._v_phi_sig)
        omega = self._v_omega
        theta = self._theta
        if cfg.adapt:
            c = self._v_c
            np.vecdot(self._v_err, self._pb, out=c)  # beta_i = b_0^T P e_i
            if cfg.normalized:
                c /= np.vecdot(omega, omega)
            if first:
                c[self._fresh] = 0.0  # t = 0: act with the initial gains
            if cfg.neural_network:  # W law, with v_i = theta_i[1:] before this step's update
                q = self._q
                sig = self._v_phi_sig
                np.subtract(self._ones_m, sig, out=q)
                q *= sig
                q *= self._v_theta_v
                np.multiply(self._c, self._hw, out=self._cw)
                q *= self._cw
                np.multiply(self._v_xbar_col, self._v_q_row, out=self._dw)
                self._w += self._dw
            tmp = self._tmp
            np.multiply(self._c, self._h, out=tmp)
            tmp *= omega
            theta -= tmp
            if self._track:  # keep each estimator at the communicated term it would replace
                ts = self._tmp_s
                np.multiply(self._v_theta_u, self._v_uraw, out=ts)
                np.greater(self._v_recv, 0.5, out=self._recv_mask)
                np.copyto(self._v_theta_est, ts, where=self._recv_mask)
        if first:
            self._fresh[:] = False
            self._any_fresh = False
        tmp = self._tmp
        np.multiply(theta, self._scale, out=tmp)
        np.vecdot(tmp, omega, out=self._u)
        a = self._a64
        np.multiply(self._u, self._inv_umax, out=a)
        np.maximum(a, self._lo, out=a)
        np.minimum(a, self._hi, out=self._v_act)
        return self._act.copy()

    # -- read-outs -------------------------------------------------------------------------------
    def input(self) -> np.ndarray:
        """The unclipped inputs ``u_i`` [physical units] of the last :meth:`act`, shape (B, N)."""
        return self._u.copy()

    def gains(self) -> dict[str, np.ndarray]:
        """Copies of the adaptive state, named as in SPEC section 2.

        ``k_m`` (B, N, S, 2), ``k_r`` (B, N, S), ``uhat`` (B, N, S) per slot (the ``D``
        follower slots, then the leader slot: Proposition 1's ``k_m1, k_r1`` sit there),
        ``k_e`` (B, N, 2) (``k_mi``), ``theta`` (B, N, m+1), ``W`` (B, N, 3, m).
        """
        if self._shape is None:
            raise ValueError("no gains before reset: call policy.reset(env)")
        b, n, d = self._shape
        th, sl = self._theta, self._sl
        return {
            "k_m": th[..., sl["state"]].reshape(b, n, d + 1, 2).copy(),
            "k_r": th[..., sl["input"]].copy(),
            "uhat": th[..., sl["est"]].copy(),
            "k_e": th[..., sl["e"]].copy(),
            "theta": th[..., sl["phi"]].copy(),
            "W": self._w.copy(),
        }

    def set_gains(self, index: np.ndarray | None = None, **gains: np.ndarray) -> None:
        """Overwrite some of the adaptive state (names as :meth:`gains`), e.g. ideal gains.

        Each value broadcasts to the shape :meth:`gains` reports for the platoons ``index``
        (all when ``None``).
        """
        if self._shape is None:
            raise ValueError("set_gains needs a reset policy: call policy.reset(env) first")
        b, n, d = self._shape
        sel = slice(None) if index is None else np.asarray(index)
        th, sl = self._theta, self._sl
        views = {
            "k_m": th[..., sl["state"]].reshape(b, n, d + 1, 2),
            "k_r": th[..., sl["input"]],
            "uhat": th[..., sl["est"]],
            "k_e": th[..., sl["e"]],
        }
        for name, value in gains.items():
            value = np.asarray(value, dtype=float)
            if not np.isfinite(value).all():
                raise ValueError(f"gain {name} must be finite")
            if name in views:
                views[name][sel] = value
            elif name == "theta":
                th[sel, :, sl["phi"]] = value
            elif name == "W":
                self._w[sel] = value
            else:
                raise ValueError(f"unknown gain {name!r}; choose from {[*views, 'theta', 'W']}")
