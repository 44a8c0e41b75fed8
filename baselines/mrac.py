"""The paper's distributed MRAC with NN uncertainty cancellation and input estimation
([the model](../model.md#the-controller)).

One controller per follower `i`, computed from that follower's observation and its own adaptive
state only. What it knows
([`platoon_env.parameters.KnownParameters`][platoon_env.parameters.KnownParameters]): its `b_i`
(hence `sgn k*_ri = +1`), the reference model `A_0, b_0` and the control period. It never reads
`A_i`, `f_i` or another agent's internals.

The law
-------
Let `N_i` be the in-neighbours of `i` with weights `a_ij` (the leader, `j = 0`, is one
when `a_i0 > 0`: its "input" is `r`, always known to it), `d_i = sum_j a_ij` and
`e_i = sum_j a_ij (x_i - x_j)`. With `rho_ij = 1` when `u_j` is known this period (the
leader's `r` always; a follower's input when the link carries it and it arrived):

```text
u_i = (1 / d_i) [ sum_{j in N_i} a_ij (k_mij^T x_j + rho_ij k_rij u_j + (1 - rho_ij) uhat_ji)
                  + k_mi^T e_i ] - theta_i^T phi_i
```

This is Theorem 1 (all `rho = 1`), Theorem 2 (all `rho = 0`), or a mix per link, and a lost
input falls back to that link's estimator. An agent whose only in-neighbour is the leader uses
Proposition 1 instead: `u_i = k_mi0^T x_i + k_ri0 r - theta_i^T phi_i` (its state regressor
is its own `x_i`, no `k_mi^T e_i` term). Collect the regressors of agent `i` as

```text
omega_i = [a_ij x_j (every slot), a_ij rho_ij u_j, a_ij (1 - rho_ij), e_i]
```

(Proposition 1: `a_i0 x_i` in the leader slot, no `e_i`) with parameters
`K_i = [k_mij, k_rij, uhat_ji, k_mi]`, and let `beta_i = b_0^T P e_i` with `P` from
`P A_0 + A_0^T P = -Q`, `n_i = 1 + |omega_i|^2 + |phi_i|^2` (normalised laws) or
`n_i = 1` (the paper's laws). The adaptive laws ([the model](../model.md#the-controller),
with [the paper's errata](../model.md#errata-of-the-paper-and-how-they-are-corrected)
corrected) are

```text
dK_i/dt     = -gamma beta_i omega_i / n_i
dtheta_i/dt = +gamma (b1_i / b1_0) beta_i phi_i / n_i
dW_i/dt     = +gamma (b1_i / b1_0) beta_i xbar_i (v_i * sigma'(s_i))^T / n_i
```

(`e_i^T P b_i = (b1_i / b1_0) beta_i`; `*` elementwise), with the NN `xbar_i = [1, x_i]`,
`s_i = W_i^T xbar_i`, `phi_i = [1, sigma(s_i)]`, `sigma(s) = 1 / (1 + exp(-a s))`,
`v_i = theta_i[1:]`.

Robust modifications (`MRACConfig`'s `sigma_mod`, `e_mod`, `dead_zone` and `gain_bounds`, all
off by default, when every law above runs as written): a leakage of every gain, a dead zone on
`beta_i`, and a projection of every gain onto a box after each step
([their laws](../mrac.md#robust-modifications)).

Sampled data and discretization
-------------------------------
The controller acts once per control period `dt` on the sampled observation: states at
`t_k` and the neighbours' inputs of the previous period. At each call the laws take one
explicit Euler step of length `dt` with the regressors and error sampled at `t_k`
("update, then act"), then `u_i(t_k)` is computed with the updated gains and held by the env.
The first call after a reset only acts (gains at their initial values at `t = 0`). With the
normalised laws this is the discrete-time normalised gradient algorithm; its per-step gain
`gamma dt |b_0^T P|` is what has to stay small
([measured](../model.md#measured-facts-that-shaped-the-baseline)).
While a communicated input arrives, the link's estimator is kept equal to the term it replaces
(`uhat_ji = k_rij u_j`), so that a lost packet switches to the estimator without a jump.

Default gains (measured, `scripts/baseline_checks.py`; README)
-----------------------------------------------------------------
`gamma = 0.5`, `Q = diag(100, 1)` (the paper's), normalised laws, `m = 5`, `a = 1`, and
`gamma` capped at `0.005 / dt` for control periods above 0.01 s. At `dt = 0.01 s` the
normalised laws synchronize `paper` and `paper-estimation` to below 1e-4 for
`gamma` in [0.3, 1] (`gamma dt <= 0.01`) and fail at `gamma = 3`; at `dt = 0.05 s` they
need `gamma dt <= 0.005`. The paper's literal gains
([`PAPER_GAINS`][baselines.mrac.PAPER_GAINS], unnormalised `gamma = 10`) diverge at
`dt = 0.01 s` with communicated inputs and do not synchronize with estimated ones.

Implementation
--------------
No Python loop over platoons or agents in [`MRACPolicy.act`][baselines.mrac.MRACPolicy.act]: the
arrays are feature-major, one row per quantity and one column per agent, so every numpy call runs
over contiguous runs of agents. The columns are cut into blocks of about `MRACPolicy.block_agents`
agents (one block up to 2048 agents, 12 at B = 4096 platoons of 6), stepped one after the other so
that the per-step scratch rows, shared by the blocks, stay in cache. Every operation is per agent
(sums over rows run row by row: `np.add.reduce` along the row axis, in the same order for any number
>= 2 of columns), so a platoon's result does not depend on B or on the blocking, bitwise. The
graph structure is read from the first observation after a (partial) reset, so each platoon of a
batch may have its own graph. Per step the observation is cast into a float64 buffer (a row per
entry) and the regressors `Omega_i` are those rows times the link weights, in the order of the
observation entries they come from; the gains of agent `i` are one vector `Theta_i` with an
entry per regressor, and `u_i = (1 / d_i) Theta_lin,i . omega_i - theta_i^T phi_i`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.linalg import solve_continuous_lyapunov

from baselines.policy import PlatoonPolicy
from platoon_env.config import config_of, from_dict
from platoon_env.config import replace as replace_fields
from platoon_env.graph import CommunicationGraph
from platoon_env.observations import ObservationLayout
from platoon_env.parameters import KnownParameters, PlantParameters

LEADER_RUN = {"sync_error": "e", "leader_weight": "0", "leader_state": "w", "reference": "w"}
"""The observation fields the regressor reads per agent, as one run of the observation (from
`sync_error` to `reference`) and per neighbour slot (from `neighbor_state` to
`neighbor_input`), and the multiplier of each field's rows in the regressor: `e` for the
error term (0 for a Proposition-1 agent), `w` for the link weight, `-w` for the estimator's
`a_ij (1 - rho_ij) = -a_ij rho_ij + a_ij`, 0 for a row that is no regressor."""
SLOT_RUN = {"neighbor_state": "w", "input_received": "-w", "neighbor_input": "w"}
"""The same for each neighbour slot (see [`LEADER_RUN`][baselines.mrac.LEADER_RUN])."""


def regressor_layout(layout: ObservationLayout) -> dict[str, Any]:
    """Where the MRAC's regressor rows come from in `layout` (checked: the runs it reads as
    blocks must be contiguous and in this order; a layout that breaks that is an error here,
    not a silent misread)."""
    names = list(LEADER_RUN)
    first, last = names[0], names[-1]
    lead = slice(layout.index(first).start, layout.index(last).stop)
    if [f.name for s, f in layout.placements() if lead.start <= s.start < lead.stop] != list(
        LEADER_RUN
    ):
        raise ValueError(f"the MRAC needs the fields {list(LEADER_RUN)} in one run")
    fields = list(SLOT_RUN)
    slot_lo = layout.slot_offset(fields[0])
    slot_hi = layout.slot_offset(fields[-1]) + layout.field(fields[-1]).size
    covered = sum(layout.field(f).size for f in fields)
    if covered != slot_hi - slot_lo or sorted(fields, key=layout.slot_offset) != fields:
        raise ValueError(f"the MRAC needs the slot fields {fields} in one run")
    if layout.index("own_state") != slice(0, 2):
        raise ValueError("the MRAC's NN input [1, p_i, v_i] reads own_state as entries 0, 1")

    def rel(name: str, run_start: int, slot: bool) -> int:
        at = layout.slot_offset(name) if slot else layout.index(name).start
        return at - run_start

    def multipliers(run: dict[str, str]) -> list[str]:
        return [kind for name, kind in run.items() for _ in range(layout.field(name).size)]

    return {
        "lead": lead,
        "slot": slice(slot_lo, slot_hi),
        "lead_len": lead.stop - lead.start,
        "slot_len": slot_hi - slot_lo,
        "lead_mul": multipliers(LEADER_RUN),
        "slot_mul": multipliers(SLOT_RUN),
        # rows within the runs
        "e": rel("sync_error", lead.start, False),
        "leader_state": rel("leader_state", lead.start, False),
        "reference": rel("reference", lead.start, False),
        "leader_weight": rel("leader_weight", lead.start, False),
        "state": rel("neighbor_state", slot_lo, True),
        "received": rel("input_received", slot_lo, True),
        "input": rel("neighbor_input", slot_lo, True),
    }


@dataclass(frozen=True)
class GainBounds:
    """The box the projection keeps every adaptive gain in: `|g| <= bound`, entry by entry.

    A box is convex, so clipping each entry after the Euler step of the laws is the Euclidean
    projection of that step onto it (Ioannou and Sun, *Robust Adaptive Control*, the projection
    of discrete-time laws). The defaults are the smallest box that holds the ideal matching gains
    of every plant the default randomization ranges can draw (`k_m`, `k_r`, `k_e`, and `uhat`
    as `k_r u_max` with `u_max = 50`; the projection's theory needs the ideal gains inside
    it), and for the NN, which has no ideal values, the largest weights the unmodified `mrac`
    reaches without effects on the training platoons, rounded up (measured:
    [The MRAC baseline](../mrac.md#projection)).

    Attributes
    ----------
    k_m : (float, float)
        Position and velocity entries of every state gain of a link, `k_mij` (and of
        Proposition 1's `k_mi0`, which multiplies `x_i`).
    k_r : float
        Every input gain `k_rij` (and `k_ri0` of `r`).
    uhat : float
        Every input estimator `uhat_ji` (an estimate of `k*_rij u_j`, so at most about
        `k_r u_max`).
    k_e : (float, float)
        Position and velocity entries of `k_mi`, the gain of the local error `e_i`.
    theta : float
        Every output weight of the NN, `theta_i` (bias included).
    w : float
        Every input weight of the NN, `W_i`.
    """

    k_m: tuple[float, float] = (2.5, 6.0)
    k_r: float = 3.0
    uhat: float = 150.0
    k_e: tuple[float, float] = (2.5, 6.0)
    theta: float = 5.3
    w: float = 3.2

    def __post_init__(self) -> None:
        for name in ("k_m", "k_e"):
            value = getattr(self, name)
            try:
                pair = tuple(float(v) for v in value)
            except (TypeError, ValueError):
                raise ValueError(f"GainBounds.{name} must be two numbers, got {value!r}") from None
            if len(pair) != 2 or not all(np.isfinite(v) and v > 0 for v in pair):
                raise ValueError(f"GainBounds.{name} must be two finite numbers > 0, got {value!r}")
            object.__setattr__(self, name, pair)
        for name in ("k_r", "uhat", "theta", "w"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.floating)):
                raise ValueError(f"GainBounds.{name} must be a number > 0, got {value!r}")
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"GainBounds.{name} must be a finite number > 0, got {value!r}")
            object.__setattr__(self, name, float(value))


@dataclass(frozen=True)
class MRACConfig:
    """Gains and options of the distributed MRAC.

    Attributes
    ----------
    gamma : float
        Adaptation gain `gamma > 0` (the paper: 10).
    max_gamma_dt : float or None
        Cap on the per-period gain: the laws use `min(gamma, max_gamma_dt / dt)` at control
        period `dt` (`None`: no cap). The normalised laws stay stable for
        `gamma * dt <= ~0.01` (measured; README), so the default 0.005 keeps
        `gamma = 0.5` for `dt <= 0.01 s` and lowers it for longer periods.
    q : (float, float)
        `Q = diag(q)` of the Lyapunov equation `P A_0 + A_0^T P = -Q` (the paper: (100, 1)).
    normalized : bool
        Divide every law by `n_i = 1 + |omega_i|^2 + |phi_i|^2` (the paper: no).
    hidden : int
        Hidden units `m` of the NN (an assumption: 5).
    slope : float
        Sigmoid slope `a` (an assumption: 1).
    init_scale : float
        NN weights `theta_i` and `W_i` start uniform in `[-init_scale, init_scale]`.
    neural_network : bool
        Use the NN term `-theta^T phi` (off: `theta = 0`, no NN laws).
    adapt : bool
        Run the adaptive laws (off: gains stay at their initial or
        [`set_gains`][baselines.mrac.MRACPolicy.set_gains] values).
    sigma_mod : float
        sigma-modification, the leakage rate `sigma` [1/s] (0: off): every adaptive gain `g`
        (matching gains, estimators, both NN layers) obeys `dg/dt = (its law) - sigma g`, so
        with no error the gains decay as `exp(-sigma t)`. Needs `sigma dt < 1`.
    e_mod : float
        e-modification, `mu >= 0` (0: off): every gain obeys `dg/dt = (its law) -
        gamma mu |beta_i| g / n_i` (Narendra and Annaswamy's leakage, scaled by the error that
        drives the laws: none once the error is zero).
    dead_zone : float
        Width `delta >= 0` of a continuous dead zone on the adaptation error `beta_i =
        b_0^T P e_i` (0: off): every law (and the e-modification) is driven by
        `beta_i - clip(beta_i, -delta, delta)` instead of `beta_i`, so nothing but the
        sigma-modification moves a gain while `|beta_i| <= delta`.
    gain_bounds : GainBounds, dict or None
        Projection of every gain onto the box [`GainBounds`][baselines.mrac.GainBounds] after
        each step (`None`: off). Its `theta` and `w` bounds must hold the initial NN weights
        (`>= init_scale`).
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
    sigma_mod: float = 0.0
    e_mod: float = 0.0
    dead_zone: float = 0.0
    gain_bounds: GainBounds | None = None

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
        for name in ("sigma_mod", "e_mod", "dead_zone"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.floating)):
                raise ValueError(f"MRACConfig.{name} must be a number >= 0, got {value!r}")
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"MRACConfig.{name} must be a finite number >= 0, got {value!r}")
            object.__setattr__(self, name, float(value))
        bounds = self.gain_bounds
        if isinstance(bounds, dict):
            bounds = from_dict(GainBounds, bounds)
            object.__setattr__(self, "gain_bounds", bounds)
        elif bounds is not None and not isinstance(bounds, GainBounds):
            raise ValueError(
                f"MRACConfig.gain_bounds must be a GainBounds, a dict or None, got {bounds!r}"
            )
        if bounds is not None and min(bounds.theta, bounds.w) < self.init_scale:
            raise ValueError(
                f"MRACConfig.gain_bounds.theta and .w ({bounds.theta}, {bounds.w}) must hold the "
                f"initial NN weights: at least init_scale = {self.init_scale}"
            )

    def sigma_factor(self, dt: float) -> float:
        """`1 - sigma dt`, one period's sigma-modification at control period `dt`.

        Raises `ValueError` unless `sigma dt < 1` (an explicit Euler step would flip signs).
        """
        factor = 1.0 - self.sigma_mod * dt
        if not factor > 0:
            raise ValueError(
                f"MRACConfig.sigma_mod = {self.sigma_mod} 1/s is too large for the control "
                f"period {dt} s: sigma_mod * control_period must be < 1"
            )
        return factor

    def effective_gamma(self, dt: float) -> float:
        """The gain used at control period `dt`: `min(gamma, max_gamma_dt / dt)`."""
        if self.max_gamma_dt is None:
            return float(self.gamma)
        return float(min(self.gamma, self.max_gamma_dt / dt))

    def replace(self, **changes: Any) -> MRACConfig:
        """A copy with some fields changed (unknown keys are a `ValueError`)."""
        return replace_fields(self, **changes)


PAPER_GAINS = MRACConfig(gamma=10.0, max_gamma_dt=None, q=(100.0, 1.0), normalized=False)
"""The paper's literal gains: gamma = 10, Q = diag(100, 1), unnormalised laws. Unstable as a
sampled-data controller at the env's control period
([measured](../model.md#measured-facts-that-shaped-the-baseline))."""


def lyapunov_matrix(q: tuple[float, float], leader_a1: float, leader_a2: float) -> np.ndarray:
    """`P` solving `P A_0 + A_0^T P = -diag(q)` for `A_0 = [[0, 1], [a1_0, a2_0]]`.

    Raises `ValueError` unless `A_0` is Hurwitz (then no `P > 0` exists).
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
    """Initial NN weights: `theta` (batch, N, m+1) then `W` (batch, N, 3, m), uniform.

    The one place both implementations (this policy and
    [`baselines.continuous`][baselines.continuous]) draw them, so that the same seed gives the same
    network.
    """
    theta = rng.uniform(-scale, scale, size=(batch, n_followers, hidden + 1))
    w = rng.uniform(-scale, scale, size=(batch, n_followers, 3, hidden))
    return theta, w


def slot_table(graph: CommunicationGraph, slots: int) -> dict[str, np.ndarray]:
    """The controller's neighbour slots of one graph: `slots` follower slots, then the leader.

    Returns `node` (N, S) node index per slot (the own index `i` in the leader slot of a
    Proposition-1 agent, whose state regressor is `x_i`), `weight` (N, S) `a_ij`,
    `communicated` (N, S) whether `u_j` is sent (the leader's `r` always), `prop1` (N,)
    and `degree` (N,) `d_i`.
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
    """Matching gains of one platoon in this controller's slot layout
    ([the model](../model.md#the-controller)).

    `k_m` (N, S, 2): `k*_mij = (A_j - A_i)[1, :] / b1_i` in follower slots,
    `k*_mi0 = (A_0 - A_i)[1, :] / b1_i` in the leader slot (also Proposition 1's `k*_m1`);
    `k_r` (N, S): `k*_rij = b1_j / b1_i`; `k_e` (N, 2): `k*_mi = (A_0 - A_i)[1, :] / b1_i`
    (0 for Proposition-1 agents, which have no `e_i` term); `uhat` (N, S): zeros (the ideal
    estimate `k*_rij u_j` is a signal, not a constant). Empty slots are 0.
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


class _BlockViews:
    """Views of one column block's rows (see `MRACPolicy._make_views`); slotted, since
    [`MRACPolicy.act`][baselines.mrac.MRACPolicy.act] reads about 60 of them per block and per
    step."""

    __slots__ = (
        "add",
        "agents",
        "b1_ratio",
        "c",
        "cn",
        "dw",
        "dz",
        "err",
        "fresh",
        "inv_d",
        "lead_state",
        "lf",
        "mask",
        "mul_lead",
        "mul_slot",
        "nrm",
        "ob_in",
        "ob_lead",
        "ob_slot",
        "own_state",
        "p",
        "p1",
        "pb",
        "q",
        "q3",
        "recv",
        "sig",
        "t",
        "th_all",
        "th_lin",
        "th_nn",
        "th_u",
        "theta_est",
        "theta_u",
        "theta_v",
        "thr",
        "tmp2",
        "tmp2_0",
        "tmp2_1",
        "tmp_lin",
        "tmp_nn",
        "tmp_u",
        "tmp_var",
        "ts",
        "u",
        "uraw",
        "v",
        "w",
        "w0",
        "w1",
        "w2",
        "xbar",
        "z_est",
        "z_lead",
        "z_lin",
        "z_nn",
        "z_slot",
        "z_u",
        "z_var",
    )

    def __init__(self, **views: np.ndarray) -> None:
        for name, view in views.items():
            setattr(self, name, view)


class MRACPolicy(PlatoonPolicy):
    """The distributed MRAC baseline as a batched [`PlatoonPolicy`][baselines.policy.PlatoonPolicy].

    Parameters
    ----------
    config : MRACConfig, dict or None
        Gains and options (default [`MRACConfig`][baselines.mrac.MRACConfig]: the documented in-env
        default).
    seed : int or None
        Seeds the generator of the initial NN weights;
        [`reset_platoons`][baselines.mrac.MRACPolicy.reset_platoons] with a `seed` re-seeds it.
        `reset(env, seed)` with the same seed gives the same weights.
    **overrides
        Fields of [`MRACConfig`][baselines.mrac.MRACConfig], e.g. `MRACPolicy(gamma=2.0)`.
    """

    platoon_independent = True

    def __init__(
        self, config: MRACConfig | dict | None = None, seed: int | None = 0, **overrides: Any
    ):
        config = config_of(MRACConfig, config, "config")
        if overrides:
            config = config.replace(**overrides)
        self.config = config
        self._rng = np.random.default_rng(seed)
        self._shape: tuple[int, int, int] | None = None

    # -- layout ----------------------------------------------------------------------------------
    block_agents: int = 2048
    """Agents per column block of the feature-major buffers: small enough that a block's scratch
    rows stay in a core's cache, large enough that a numpy call's fixed cost is amortised.
    Measured in the closed loop at B = 4096 platoons of 6: 1024 to 4096 alike (within the
    noise of a shared machine), 256 about 1.5x and one block of 24576 about 1.2x slower.
    It changes no result (every operation is per agent)."""

    def _allocate(self, known: KnownParameters) -> None:
        b, n = np.shape(known.b1)
        d = known.layout.slots
        cfg = self.config
        m = cfg.hidden
        a = b * n
        # nb blocks of w >= 2 columns (a sum over rows then runs row by row, in the same order
        # for every B); agent k (platoon-major) sits in column k % w of block k // w.
        block = self.block_agents
        if isinstance(block, bool) or not isinstance(block, int) or block < 1:
            raise ValueError(f"MRACPolicy.block_agents must be an integer >= 1, got {block!r}")
        w = max(-(-a // -(-a // block)), 2)  # ceil(a / number of blocks), at least 2
        nb = -(-a // w)
        self._shape = (b, n, d)
        self._obs_shape = (b, n, known.layout.size)
        self._agents = a
        self._blocks = (nb, w)
        self.control_period = float(known.control_period)
        # Omega rows, in the order of the observation entries they are read from
        # (regressor_layout): [e_i (2), 0, x_0 (2), r | per follower slot: x_j (2),
        # a_ij (1 - rho_ij), u_j] (regressors, weights included; a Proposition-1 agent has x_i
        # in place of x_0 and no e_i), then [-sigma(s_i), -1] (the NN rows, -phi_i with its
        # constant last).
        rl = self._rl = regressor_layout(known.layout)
        lead_len, slot_len = rl["lead_len"], rl["slot_len"]
        o_nn = lead_len + slot_len * d
        n_omega = o_nn + m + 1
        slot_rows = lead_len + slot_len * np.arange(d)
        self._gain_rows = {
            "k_m": np.stack(
                [
                    np.append(slot_rows + rl["state"], rl["leader_state"]),
                    np.append(slot_rows + rl["state"] + 1, rl["leader_state"] + 1),
                ],
                axis=-1,
            ),  # (S, 2)
            "k_r": np.append(slot_rows + rl["input"], rl["reference"]),
            "uhat": np.append(slot_rows + rl["received"], rl["leader_weight"]),
            "k_e": np.array([rl["e"], rl["e"] + 1]),
            "theta": np.append(n_omega - 1, np.arange(o_nn, n_omega - 1)),
        }
        self._n_omega = n_omega
        self._o_nn = o_nn
        f64 = np.float64

        def buf(*rows: int, fill: float | bool = 0.0, dtype: type = f64) -> np.ndarray:
            return np.full((nb, *rows, w), fill, dtype=dtype)

        def scratch(*rows: int, dtype: type = f64) -> np.ndarray:
            return np.zeros((*rows, w), dtype=dtype)

        # Feature-major buffers (block, rows..., column): a row per quantity, a column per
        # agent, so that every operation runs over contiguous runs of agents. Per-step values
        # live in scratch buffers (rows..., column) that every block reuses (they stay in cache).
        self._ob = scratch(1 + known.layout.size)  # [1, observation entries...] as float64
        self._ob[0] = 1.0
        self._z = scratch(n_omega)  # Omega
        if self.config.neural_network:
            self._z[-1] = -1.0
        # n_i = 1 + |omega_i|^2 + |phi_i|^2 = n0 + (sum of squares of the rows that vary)
        self._n0 = 2.0 if self.config.neural_network else 1.0
        self._neg_slope = -float(self.config.slope)
        self._mul_lead = buf(lead_len)  # [1, 1, 0, a_i0, a_i0, a_i0] (e_i: 0 for Proposition 1)
        self._mul_slot = buf(d, slot_len)  # a_ij [1, 1, -1, 1]
        self._add = buf(d)  # a_ij on the estimator rows
        self._p1 = buf(2, dtype=bool)  # Proposition-1 agents (two rows: no broadcasting)
        self._inv_d = buf()  # 1 / d_i
        self._b1_ratio = buf()  # b1_i / b1_0
        self._thr = buf(d, fill=np.inf)  # 0.5 on links that may carry an input
        self._pb = buf(2)  # gamma dt P b_0 of the agent's platoon
        # Adaptive state: Theta, one gain per row of Omega (names: _gain_rows); W_i[k, j] in
        # _w[block, k, j, column].
        self._theta = buf(n_omega)
        self._w = buf(3, m)
        self._fresh = np.ones(b, dtype=bool)
        self._fresh_agents = buf(dtype=bool)
        self._any_fresh = True
        self._carries = np.zeros(b, dtype=bool)
        # Per-step buffers (views of them: _make_views).
        self._c = scratch()
        self._dz = scratch()
        self._lf = scratch()
        self._cn = scratch()
        self._nrm = scratch()
        self._tmp = scratch(n_omega)
        self._tmp2 = scratch(2)
        self._q = scratch(m)
        self._tmp_m = scratch(m)
        self._dw = scratch(3, m)
        self._tmp_s = scratch(d)
        self._recv_mask = scratch(d, dtype=bool)
        self._u = buf()
        self._a64 = np.zeros(a, dtype=f64)
        self._inv_umax = np.full(a, 1.0 / float(known.u_max))
        self._act = np.zeros((b, n, 1), dtype=np.float32)
        self._lo = np.full(a, -1.0)
        self._hi = np.full(a, 1.0)
        self._track = True
        # The robust modifications (all off: these values skip them, so that the plain laws run
        # the same operations as without them, bitwise).
        gdt = cfg.effective_gamma(self.control_period) * self.control_period
        self._dead_zone = gdt * cfg.dead_zone  # delta in the units of c = gamma dt beta_i
        self._sigma = cfg.sigma_factor(self.control_period) if cfg.sigma_mod else 1.0
        self._e_mod = cfg.e_mod
        self._bounds = None
        if cfg.gain_bounds is not None:
            gb = cfg.gain_bounds
            bound = np.empty((n_omega, 1))
            rows = self._gain_rows
            bound[rows["k_m"][:, 0]], bound[rows["k_m"][:, 1]] = gb.k_m
            bound[rows["k_e"]] = np.array(gb.k_e)[:, None]
            bound[rows["k_r"]], bound[rows["uhat"]], bound[rows["theta"]] = (
                gb.k_r, gb.uhat, gb.theta
            )  # fmt: skip
            self._bounds, self._lower, self._w_bound = bound, -bound, gb.w
        self._make_views()

    def _columns(self, platoons: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(block, column) of every agent of `platoons`, shape (len(platoons), N) each."""
        n = self._shape[1]
        agent = np.asarray(platoons)[:, None] * n + np.arange(n)
        w = self._blocks[1]
        return agent // w, agent % w

    def _get(self, x: np.ndarray, platoons: np.ndarray) -> np.ndarray:
        """Entries of `x` (block, rows..., column) for `platoons`: (len, N, rows...), a copy."""
        blk, col = self._columns(platoons)
        return np.moveaxis(x, -1, 1)[blk, col]

    def _put(self, x: np.ndarray, platoons: np.ndarray, value: Any) -> None:
        """Write `value` (broadcast to (len, N, rows...)) into `x` for `platoons`."""
        blk, col = self._columns(platoons)
        np.moveaxis(x, -1, 1)[blk, col] = value

    def _make_views(self) -> None:
        """Views into the buffers, one set per column block, made once (slicing costs as much as
        arithmetic on arrays this small). Rebuilt after unpickling or copying, since views do not
        survive either."""
        b, n, d = self._shape
        nb, w = self._blocks
        o_nn, o_one = self._o_nn, self._n_omega - 1  # o_one: the constant -1 of -phi_i
        rl = self._rl
        layout = ObservationLayout(d)
        lead, slot = rl["lead"], rl["slot"]
        lead_len, slot_len = rl["lead_len"], rl["slot_len"]
        own = layout.index("own_state")
        x0 = layout.index("leader_state")
        err = layout.index("sync_error")
        slots_start = layout.slot_index(0, "neighbor_weight").start if d else layout.size
        received, u_in = rl["received"], rl["input"]
        blocks = []
        for k in range(nb):
            lo, hi = k * w, min((k + 1) * w, self._agents)
            z, th, ob, tmp, q = self._z, self._theta[k], self._ob, self._tmp, self._q
            slot_rows = ob[1 + slots_start : 1 + layout.size].reshape(d, -1, w)
            blocks.append(
                _BlockViews(
                    agents=slice(lo, hi),
                    ob_in=ob[1:, : hi - lo].T if nb > 1 else ob[1:, :hi].T.reshape(b, n, -1),
                    lead_state=ob[1 + x0.start : 1 + x0.stop],
                    own_state=ob[1 + own.start : 1 + own.stop],
                    p1=self._p1[k],
                    ob_lead=ob[1 + lead.start : 1 + lead.stop],  # e, a_i0, x_0, r
                    mul_lead=self._mul_lead[k],
                    z_lead=z[0:lead_len],
                    ob_slot=slot_rows[:, slot],  # x_j, flag, u_j
                    mul_slot=self._mul_slot[k],
                    z_slot=z[lead_len:o_nn].reshape(d, slot_len, w),
                    z_est=z[lead_len + received : o_nn : slot_len],
                    add=self._add[k],
                    w0=self._w[k, 0],
                    w1=self._w[k, 1],
                    w2=self._w[k, 2],
                    p=ob[1 + own.start],
                    v=ob[1 + own.start + 1],
                    t=self._tmp_m,
                    sig=z[o_nn:o_one],  # -sigma(s_i)
                    err=ob[1 + err.start : 1 + err.stop],
                    pb=self._pb[k],
                    tmp2=self._tmp2,
                    tmp2_0=self._tmp2[0],
                    tmp2_1=self._tmp2[1],
                    c=self._c,
                    z_var=z[:o_one],
                    tmp_var=tmp[:o_one],
                    nrm=self._nrm,
                    fresh=self._fresh_agents[k],
                    z_lin=z[:o_nn],
                    th_lin=th[:o_nn],
                    th_all=th,
                    dz=self._dz,
                    lf=self._lf,
                    tmp_lin=tmp[:o_nn],
                    cn=self._cn,
                    b1_ratio=self._b1_ratio[k],
                    q=q,
                    theta_v=th[o_nn:o_one],  # v_i = theta_i[1:]
                    xbar=ob[0:3][:, None, :],  # [1, p_i, v_i] (own_state at 0, 1: checked)
                    q3=q[None],
                    dw=self._dw,
                    w=self._w[k],
                    z_nn=z[o_nn:],
                    th_nn=th[o_nn:],
                    tmp_nn=tmp[o_nn:],
                    theta_u=th[lead_len + u_in : o_nn : slot_len],
                    theta_est=th[lead_len + received : o_nn : slot_len],
                    uraw=slot_rows[:, slot.start + u_in],
                    recv=slot_rows[:, slot.start + received],
                    thr=self._thr[k],
                    ts=self._tmp_s,
                    mask=self._recv_mask,
                    z_u=z,
                    th_u=th,
                    tmp_u=tmp,
                    inv_d=self._inv_d[k],
                    u=self._u[k],
                )
            )
        self._v_blocks = blocks
        self._v_u = self._u.reshape(-1)[: self._agents]  # agent order
        self._v_act = self._act.reshape(-1)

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
        """Zero the gains of platoons `index` (all when `None`) and draw their NN weights.

        The graph of each reset platoon is read from its next observation (the first of its new
        episode). `seed` re-seeds the weight generator first.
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
        # Reference model, P and the known b_i of the reset platoons.
        gdt = cfg.effective_gamma(self.control_period) * self.control_period
        for k in np.unique(np.stack([known.leader_a1[index], known.leader_a2[index]], -1), axis=0):
            p = lyapunov_matrix(cfg.q, *k)
            rows = index[(known.leader_a1[index] == k[0]) & (known.leader_a2[index] == k[1])]
            pb = gdt * p[:, 1] * np.asarray(known.leader_b1)[rows, None]
            self._put(self._pb, rows, pb[:, None])
        b1_ratio = known.b1[index] / np.asarray(known.leader_b1)[index, None]
        self._put(self._b1_ratio, index, b1_ratio)
        theta = np.zeros((index.size, n, self._n_omega))
        w = np.zeros((index.size, n, 3, cfg.hidden))
        active = known.active_followers[index]
        if cfg.neural_network and active.all():
            theta[..., self._gain_rows["theta"]], w[...] = draw_nn_weights(
                self._rng, index.size, n, cfg.hidden, cfg.init_scale
            )
        elif cfg.neural_network:  # platoons of drawn sizes: weights for their followers only
            for k, size in enumerate(active.sum(axis=1).tolist()):
                drawn = draw_nn_weights(self._rng, 1, size, cfg.hidden, cfg.init_scale)
                platoon = theta[k]  # a view: the rows of its followers get their weights
                platoon[:size, self._gain_rows["theta"]] = drawn[0][0]
                w[k, :size] = drawn[1][0]
        self._active = getattr(self, "_active", None)
        if self._active is None or self._active.shape != (b, n):
            self._active = np.ones((b, n), dtype=bool)
        self._active[index] = active
        self._put(self._theta, index, theta)
        self._put(self._w, index, w)
        self._fresh[index] = True
        self._any_fresh = True

    def _read_structure(self, obs: np.ndarray) -> None:
        """Regressor tables of the freshly reset platoons, from their first observation."""
        rows = np.flatnonzero(self._fresh)
        d = self._shape[2]
        o = obs[rows]
        parts = ObservationLayout(d).split(o)
        weight = np.concatenate(
            [parts["neighbor_weight"], parts["leader_weight"][..., None]], axis=-1
        )
        if not (np.isfinite(weight).all() and (weight >= 0).all()):
            raise ValueError("observation weights must be finite and >= 0")
        used = weight > 0
        degree = weight.sum(axis=-1)
        active = self._active[rows]  # the padding of a smaller platoon: no neighbour, u = 0
        if not (degree[active] > 0).all():
            bad = np.argwhere(active & (degree <= 0))[0]
            raise ValueError(
                f"follower {bad[1] + 1} of platoon {rows[bad[0]]} has no in-neighbour in its "
                "observation: the graph violates Assumption 3"
            )
        prop1 = used[..., d] & ~used[..., :d].any(axis=-1)
        self._put(self._p1, rows, prop1[..., None])
        lead = weight[..., d, None]
        e = (~prop1)[..., None].astype(float)
        kinds = {"e": e, "0": 0 * lead, "w": lead}
        mul_lead = np.concatenate([kinds[kind] for kind in self._rl["lead_mul"]], -1)
        self._put(self._mul_lead, rows, mul_lead)
        follower_w = weight[..., :d]  # the leader's r is always known: no estimator
        # a_ij [x_j, 1 - rho_ij, u_j], with a_ij (1 - rho_ij) = -a_ij rho_ij + a_ij
        signs = np.array([{"w": 1.0, "-w": -1.0}[kind] for kind in self._rl["slot_mul"]])
        self._put(self._mul_slot, rows, follower_w[..., None] * signs)
        self._put(self._add, rows, follower_w)
        self._put(self._thr, rows, np.where(follower_w > 0, 0.5, np.inf))
        inv_d = np.divide(1.0, degree, out=np.zeros_like(degree), where=active)
        self._put(self._inv_d, rows, inv_d)
        self._put(self._fresh_agents, rows, True)
        # Estimators track communicated terms only where some input arrives (first observation:
        # the links that carry inputs).
        self._carries[rows] = (parts["input_received"] > 0.5).any(axis=(1, 2))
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
        blocks = self._v_blocks
        if len(blocks) == 1:
            self._act_block(blocks[0], obs, first)
        else:
            obs = obs.reshape(self._agents, -1)
            for v in blocks:
                self._act_block(v, obs[v.agents], first)
        if first:
            self._fresh[:] = False
            self._fresh_agents[:] = False
            self._any_fresh = False
        a = self._a64
        np.multiply(self._v_u, self._inv_umax, out=a)
        np.maximum(a, self._lo, out=a)
        np.minimum(a, self._hi, out=self._v_act)
        return self._act.copy()

    def _act_block(self, v: _BlockViews, obs: np.ndarray, first: bool) -> None:
        """[`act`][baselines.mrac.MRACPolicy.act] for the agents of one column block (every
        operation is per agent)."""
        np.copyto(v.ob_in, obs)  # float32 -> float64, one row per entry
        np.copyto(v.lead_state, v.own_state, where=v.p1)  # Proposition 1: x_i in x_0's place
        np.multiply(v.ob_lead, v.mul_lead, out=v.z_lead)
        np.multiply(v.ob_slot, v.mul_slot, out=v.z_slot)
        v.z_est += v.add
        cfg = self.config
        nn = cfg.neural_network
        if nn:  # -sigma(s_i), s_i = W_i^T [1, x_i]
            sig, t = v.sig, v.t
            np.multiply(v.w1, v.p, out=t)
            t += v.w0
            np.multiply(v.w2, v.v, out=sig)
            t += sig
            np.multiply(t, self._neg_slope, out=t)
            np.minimum(t, 700.0, out=t)  # exp(700) ~ 1e304: no overflow (sigma ~ 1e-304)
            np.exp(t, out=t)
            t += 1.0
            np.divide(-1.0, t, out=sig)  # -1 / (1 + exp(-a s_i))
        if cfg.adapt:
            c = v.c
            np.multiply(v.err, v.pb, out=v.tmp2)
            np.add(v.tmp2_0, v.tmp2_1, out=c)  # gamma dt beta_i = gamma dt b_0^T P e_i
            if self._dead_zone:  # gamma dt (beta_i - clip(beta_i, -delta, delta))
                np.clip(c, -self._dead_zone, self._dead_zone, out=v.dz)
                c -= v.dz
            if cfg.normalized:
                np.multiply(v.z_var, v.z_var, out=v.tmp_var)
                c /= np.add.reduce(v.tmp_var, axis=0, out=v.nrm, initial=self._n0)
            if first:
                c[v.fresh] = 0.0  # t = 0: act with the initial gains
            np.multiply(v.z_lin, c, out=v.tmp_lin)
            if nn:  # W law, with v_i = theta_i[1:] before this step's update
                cn = v.cn
                np.multiply(c, v.b1_ratio, out=cn)  # gamma dt (b1_i / b1_0) beta_i / n_i
                q = v.q
                np.subtract(-1.0, v.sig, out=q)  # sigma - 1
                q *= v.sig
                q *= v.theta_v
                q *= cn  # gamma dt (b1_i / b1_0) beta_i sigma'(s_i) v_i / (a n_i)
                if cfg.slope != 1.0:
                    q *= cfg.slope
                np.multiply(v.xbar, v.q3, out=v.dw)
            if self._sigma != 1.0 or self._e_mod:  # explicit Euler of the leakage: g_k f, then
                f = self._sigma  # the law, with f = 1 - sigma dt - gamma dt mu |beta_i| / n_i
                if self._e_mod:
                    f = v.lf
                    np.abs(c, out=f)
                    np.multiply(f, -self._e_mod, out=f)
                    f += self._sigma
                    np.maximum(f, 0.0, out=f)  # a step never flips a gain's sign
                if first:  # t = 0: the fresh agents keep their initial gains
                    f = np.where(v.fresh, 1.0, f)
                v.th_all *= f
                v.w *= f
            v.th_lin -= v.tmp_lin  # K_i -= gamma dt beta_i omega_i / n_i
            if nn:
                v.w += v.dw
                np.multiply(v.z_nn, cn, out=v.tmp_nn)
                v.th_nn -= v.tmp_nn  # theta_i += gamma dt (b1_i / b1_0) beta_i phi_i / n_i
            if self._track:  # keep each estimator at the communicated term it would replace
                np.multiply(v.theta_u, v.uraw, out=v.ts)
                np.greater(v.recv, v.thr, out=v.mask)
                np.copyto(v.theta_est, v.ts, where=v.mask)
            if self._bounds is not None:  # projection onto the box of GainBounds
                np.clip(v.th_all, self._lower, self._bounds, out=v.th_all)
                np.clip(v.w, -self._w_bound, self._w_bound, out=v.w)
        # u_i = (1 / d_i) Theta_lin . omega_i - theta_i^T phi_i
        np.multiply(v.th_u, v.z_u, out=v.tmp_u)
        v.tmp_lin *= v.inv_d
        np.add.reduce(v.tmp_u, axis=0, out=v.u)

    # -- read-outs -------------------------------------------------------------------------------
    def input(self) -> np.ndarray:
        """The unclipped inputs `u_i` [physical units] of the last
        [`act`][baselines.mrac.MRACPolicy.act], shape (B, N)."""
        return self._v_u.reshape(self._shape[:2]).copy()

    def gains(self) -> dict[str, np.ndarray]:
        """Copies of the adaptive state, named as in [the model](../model.md#the-controller).

        `k_m` (B, N, S, 2), `k_r` (B, N, S), `uhat` (B, N, S) per slot (the `D`
        follower slots, then the leader slot: Proposition 1's `k_m1, k_r1` sit there),
        `k_e` (B, N, 2) (`k_mi`), `theta` (B, N, m+1), `W` (B, N, 3, m).
        """
        if self._shape is None:
            raise ValueError("no gains before reset: call policy.reset(env)")
        everyone = np.arange(self._shape[0])
        th = self._get(self._theta, everyone)
        out = {name: th[..., rows] for name, rows in self._gain_rows.items()}
        out["W"] = self._get(self._w, everyone)
        return out

    def state_dict(self) -> dict[str, Any]:
        """The policy's whole state after a reset, to continue it later (a copy).

        Returns `{"arrays": {name: ndarray}, "meta": {...}}`: every array the policy holds
        (adaptive gains, NN weights, estimator and filter states, the regressor tables read
        from the graphs, scratch rows included) and JSON-able metadata (class, configuration,
        batch shape, the weight generator's state, the scalar flags).
        [`load_state_dict`][baselines.mrac.MRACPolicy.load_state_dict] on a policy of the same
        class and configuration, reset on an env of the same shape, continues it bitwise
        (tested through a resumed residual training run). Nothing in it is code.
        """
        if self._shape is None:
            raise ValueError("no state before reset: call policy.reset(env)")
        state = vars(self)
        arrays = {k: np.array(v) for k, v in state.items() if isinstance(v, np.ndarray)}
        scalars = {k: v for k, v in state.items() if isinstance(v, (bool, int, float))}
        meta = {
            "identity": self._identity(),
            "rng": self._rng.bit_generator.state,
            "scalars": scalars,
        }
        return {"arrays": arrays, "meta": meta}

    def _identity(self) -> dict[str, Any]:
        return {
            "class": type(self).__name__,
            "config": repr(self.config),
            "observations": list(self._obs_shape),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Continue the policy of a [`state_dict`][baselines.mrac.MRACPolicy.state_dict]. The
        policy must be reset on an env of the same shape first; a `ValueError` names what
        differs (class, configuration, an array's name, shape or dtype, a NaN, a flag)."""
        if self._shape is None:
            raise ValueError("reset the policy on its env before loading a state into it")
        if not isinstance(state, dict) or set(state) != {"arrays", "meta"}:
            raise ValueError("state must be a dict {'arrays': ..., 'meta': ...} of state_dict()")
        arrays, meta = state["arrays"], state["meta"]
        if not isinstance(meta, dict) or set(meta) != {"identity", "rng", "scalars"}:
            raise ValueError("state['meta'] must have the keys ['identity', 'rng', 'scalars']")
        if meta["identity"] != self._identity():
            raise ValueError(
                f"the state is of another policy: {meta['identity']} (this: {self._identity()})"
            )
        mine = vars(self)
        own_arrays = {k for k, v in mine.items() if isinstance(v, np.ndarray)}
        if not isinstance(arrays, dict) or set(arrays) != own_arrays:
            raise ValueError("the state's arrays are not those of this policy")
        for name in sorted(own_arrays):
            value, target = arrays[name], mine[name]
            if not (
                isinstance(value, np.ndarray)
                and value.shape == target.shape
                and value.dtype == target.dtype
            ):
                raise ValueError(
                    f"state array {name!r} must be {target.dtype} of shape {target.shape}"
                )
            if value.dtype.kind == "f" and np.isnan(value).any():
                raise ValueError(f"state array {name!r} holds NaN")
        scalars = meta["scalars"]
        own_scalars = {k: v for k, v in mine.items() if isinstance(v, (bool, int, float))}
        if not isinstance(scalars, dict) or set(scalars) != set(own_scalars):
            raise ValueError("the state's flags are not those of this policy")
        for name, value in scalars.items():
            if type(value) is not type(own_scalars[name]):
                raise ValueError(f"state flag {name!r} must be a {type(own_scalars[name])}")
        rng = np.random.default_rng()
        try:
            rng.bit_generator.state = meta["rng"]
        except (TypeError, ValueError, KeyError) as err:
            raise ValueError(f"state['meta']['rng'] is not a generator state: {err}") from None
        # Everything checked: copy into the buffers in place (the column-block views stay valid).
        for name in own_arrays:
            np.copyto(mine[name], arrays[name])
        for name, value in scalars.items():
            setattr(self, name, value)
        self._rng = rng

    def set_gains(self, index: np.ndarray | None = None, **gains: np.ndarray) -> None:
        """Overwrite some of the adaptive state (names as
        [`gains`][baselines.mrac.MRACPolicy.gains]), e.g. ideal gains.

        Each value broadcasts to the shape [`gains`][baselines.mrac.MRACPolicy.gains] reports for
        the platoons `index` (all when `None`).
        """
        if self._shape is None:
            raise ValueError("set_gains needs a reset policy: call policy.reset(env) first")
        platoons = np.arange(self._shape[0])[slice(None) if index is None else np.asarray(index)]
        th = self._get(self._theta, platoons)
        w = None
        for name, value in gains.items():
            value = np.asarray(value, dtype=float)
            if not np.isfinite(value).all():
                raise ValueError(f"gain {name} must be finite")
            if name in self._gain_rows:
                th[..., self._gain_rows[name]] = value
            elif name == "W":
                w = self._get(self._w, platoons)
                w[...] = value
            else:
                raise ValueError(f"unknown gain {name!r}; choose from {[*self._gain_rows, 'W']}")
        self._put(self._theta, platoons, th)
        if w is not None:
            self._put(self._w, platoons, w)
