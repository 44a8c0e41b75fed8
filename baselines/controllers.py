"""The comparison controllers and the MRAC baseline, registered by name (`make_policy`).

| name | policy |
|---|---|
| `zero` | `u = 0`, open loop (every follower is open-loop unstable) |
| `nominal` | fixed gains of one nominal vehicle: no adaptation, heterogeneity or cancellation |
| `oracle` | privileged: exact matching and cancellation with the agent's true `A_i, b_i, f_i` |
| `mrac` | the paper's distributed MRAC with the documented in-env default gains |
| `mrac-paper` | the same with the paper's literal gains: unstable at the env's control period |
| `mrac-no-nn` | the default MRAC without the neural network |

`nominal` is [`NominalPolicy`][baselines.controllers.NominalPolicy] (its vehicle: the middle of
[`RandomizationConfig`][platoon_env.scenarios.RandomizationConfig]'s ranges), `oracle`
[`OraclePolicy`][baselines.controllers.OraclePolicy] (feedback linearisation onto the reference
model), the `mrac` family [`MRACPolicy`][baselines.mrac.MRACPolicy] with an
[`MRACConfig`][baselines.mrac.MRACConfig] (`mrac-paper`: gamma = 10, Q = diag(100, 1) and the
unnormalised laws, see docs/model.md).

The robust variants (`mrac-sigma`, `mrac-emod`, `mrac-projection`, `mrac-deadzone`,
`mrac-robust`: [`baselines.robust`][baselines.robust]) and the lag-aware MRAC (`mrac-lag`, and
`mrac-lag-robust` on `mrac-robust`'s laws: [`baselines.lag_aware`][baselines.lag_aware]) are
registered here too.

Each registers into [`baselines.registry`][baselines.registry] on import; learned agents (the
shipped ones, `sb3:<path>`, `rllib:<checkpoint>`) are registered by
[`baselines.rl.agents`][baselines.rl.agents]. Scripts look policies up with `baselines.make_policy`
only.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from baselines.lag_aware import LagAwareMRACPolicy
from baselines.mrac import PAPER_GAINS, MRACConfig, MRACPolicy
from baselines.policy import PlatoonPolicy, ZeroPolicy
from baselines.registry import register_policy
from baselines.robust import ROBUST_CONFIGS
from platoon_env.observations import ObservationLayout
from platoon_env.parameters import KnownParameters, PlantParameters, stack_plants
from platoon_env.scenarios import RandomizationConfig
from platoon_env.uncertainty import make_forcing

_DEFAULT_RANGES = RandomizationConfig()
NOMINAL_VEHICLE = {
    "a1": float(np.mean(_DEFAULT_RANGES.a1)),
    "a2": float(np.mean(_DEFAULT_RANGES.a2)),
    "b1": float(np.mean(_DEFAULT_RANGES.b1)),
}
"""The nominal vehicle: the middle of the default randomization ranges."""


class NominalPolicy(MRACPolicy):
    """Fixed matching gains computed for one nominal vehicle, for every follower.

    The law of [`baselines.mrac`][baselines.mrac] with the adaptation and the NN off and the gains
    at the ideal values *of the nominal vehicle* `A_n = [[0, 1], [a1, a2]]`, `b_n = [0, b1]`:
    `k_m = (A_0 - A_n)[1, :] / b1` (leader slot and `e_i` term), `k_r = b1_0 / b1` for
    the leader's `r`, and for follower neighbours `k_mij = 0`, `k_rij = 1` (a homogeneous
    platoon). A link whose input is not received gets no feed-forward (the estimator stays 0).

    Parameters
    ----------
    a1 : float
        The nominal vehicle's `a1` [1/s^2] (default: that of
        [`NOMINAL_VEHICLE`][baselines.controllers.NOMINAL_VEHICLE]).
    a2 : float
        Its `a2` [1/s] (default: that of `NOMINAL_VEHICLE`).
    b1 : float
        Its input gain `b1`, `> 0` (default: that of `NOMINAL_VEHICLE`).
    seed : int or None
        Seed of the (unused) NN initialisation of the MRAC it runs on.
    """

    def __init__(
        self,
        a1: float = NOMINAL_VEHICLE["a1"],
        a2: float = NOMINAL_VEHICLE["a2"],
        b1: float = NOMINAL_VEHICLE["b1"],
        seed: int | None = 0,
    ):
        if not b1 > 0:
            raise ValueError(f"nominal b1 must be > 0, got {b1}")
        super().__init__(MRACConfig(adapt=False, neural_network=False), seed=seed)
        self.nominal = (float(a1), float(a2), float(b1))

    def reset_platoons(
        self,
        known: KnownParameters,
        plant: PlantParameters | None = None,
        index: np.ndarray | None = None,
        seed: int | None = None,
    ) -> None:
        super().reset_platoons(known, plant, index, seed)
        known = known.batched()
        a1, a2, b1 = self.nominal
        _, _, d = self._shape
        k_leader = (
            np.stack([np.asarray(known.leader_a1) - a1, np.asarray(known.leader_a2) - a2], axis=-1)
            / b1
        )  # (B, 2)
        k_m = np.zeros((*np.shape(known.b1), d + 1, 2))
        k_m[..., d, :] = k_leader[:, None, :]
        k_r = np.ones((*np.shape(known.b1), d + 1))
        k_r[..., d] = np.asarray(known.leader_b1)[:, None] / b1
        k_e = np.broadcast_to(k_leader[:, None, :], (*np.shape(known.b1), 2))
        sel = slice(None) if index is None else index
        self.set_gains(index=index, k_m=k_m[sel], k_r=k_r[sel], k_e=k_e[sel], uhat=0.0)


class OraclePolicy(PlatoonPolicy):
    """Exact matching with the agent's true parameters (privileged), local observations only.

    Follower `i` knows its true `A_i, b_i, f_i` and makes its local error follow the
    reference model, `d e_i / dt = A_0 e_i`, which requires

    ```text
    u_i = (1 / b1_i) [ ((A_0 e_i)_2 + sum_{j in N_i} a_ij dv_j/dt) / d_i - a1_i p_i - a2_i v_i ]
          - f_i(x_i),
    ```

    i.e. Proposition 1's ideal gains with exact cancellation for a leader-connected agent,
    `k*` of Theorem 1 for the others. The neighbours' accelerations: the leader's is exact
    (`(A_0 x_0 + b_0 r)_2`, both known to its neighbours); a follower neighbour's is taken from
    its sampled velocity, `(v_j(t_k) - v_j(t_{k-1})) / dt` (0 at the first step): the oracle
    uses no other agent's parameters or internals. Sampling makes it slightly worse than the
    continuous-time ideal (one period of lag per hop).
    """

    privileged = True
    platoon_independent = True

    def reset_platoons(
        self,
        known: KnownParameters,
        plant: PlantParameters | None = None,
        index: np.ndarray | None = None,
        seed: int | None = None,
    ) -> None:
        if plant is None:
            raise ValueError(
                "the oracle is privileged: reset it with the true plant "
                "(policy.reset(env) does; reset_platoons(known, plant=env plant))"
            )
        known = known.batched()
        if np.ndim(plant.a1) == 1:
            plant = stack_plants([plant])
        b, n = np.shape(known.b1)
        d = known.layout.slots
        if index is None or getattr(self, "_shape", None) != (b, n, d):
            self._shape = (b, n, d)
            self._dt = float(known.control_period)
            self._inv_umax = 1.0 / float(known.u_max)
            self._prev_v = np.zeros((b, n, d))
            self._have_prev = np.zeros(b, dtype=bool)
            self._a = np.zeros((b, n, 2))
            self._b1 = np.ones((b, n))
            self._a0 = np.zeros((b, 1, 2))
            self._b0 = np.zeros((b, 1))
            self._coef = np.zeros((b, n, 2))
            index = np.arange(b)
        index = np.atleast_1d(np.asarray(index))
        self._family = plant.family
        self._a[index, :, 0] = plant.a1[index, 1:]
        self._a[index, :, 1] = plant.a2[index, 1:]
        self._b1[index] = plant.b1[index, 1:]
        self._a0[index, 0, 0] = plant.a1[index, 0]
        self._a0[index, 0, 1] = plant.a2[index, 0]
        self._b0[index, 0] = plant.b1[index, 0]
        self._coef[index] = plant.coefficients[index, 1:]
        self._have_prev[index] = False
        self._forcing = make_forcing(self._family, self._b1.ravel(), self._coef.reshape(-1, 2))

    def act(self, obs: np.ndarray) -> np.ndarray:
        if getattr(self, "_shape", None) is None:
            raise ValueError("OraclePolicy.act called before reset: call policy.reset(env)")
        b, n, d = self._shape
        obs = np.asarray(obs, dtype=np.float64)
        if obs.shape[:2] != (b, n):
            raise ValueError(f"observations of shape {obs.shape}; the oracle was reset for {b, n}")
        parts = ObservationLayout(d).split(obs)
        p, v = parts["own_state"][..., 0], parts["own_state"][..., 1]
        e = parts["sync_error"]
        w0 = parts["leader_weight"]
        x0 = parts["leader_state"]
        r = parts["reference"]
        w = parts["neighbor_weight"]
        vj = parts["neighbor_state"][..., 1]
        acc_j = np.where(self._have_prev[:, None, None], (vj - self._prev_v) / self._dt, 0.0)
        self._prev_v[...] = vj
        self._have_prev[:] = True
        acc_0 = self._a0[..., 0] * x0[..., 0] + self._a0[..., 1] * x0[..., 1] + self._b0 * r
        degree = w0 + w.sum(axis=-1)
        degree = np.where(degree > 0, degree, 1.0)  # the padding of a smaller platoon (u ignored)
        ae = self._a0[..., 0] * e[..., 0] + self._a0[..., 1] * e[..., 1]
        target = (ae + w0 * acc_0 + (w * acc_j).sum(axis=-1)) / degree
        own = self._a[..., 0] * p + self._a[..., 1] * v
        u = (target - own) / self._b1
        if self._forcing is not None:
            u -= self._forcing(p.ravel(), v.ravel()).reshape(b, n) / self._b1
        self._u = u
        return np.clip(u * self._inv_umax, -1.0, 1.0)[..., None].astype(np.float32)

    def input(self) -> np.ndarray:
        """The unclipped inputs of the last `act`, shape (B, N)."""
        return self._u.copy()


# -- registration --------------------------------------------------------------------------------
def _zero(**kwargs: Any) -> PlatoonPolicy:
    kwargs.pop("seed", None)
    if kwargs:
        raise ValueError(f"the zero policy takes no arguments, got {sorted(kwargs)}")
    return ZeroPolicy()


def _oracle(**kwargs: Any) -> PlatoonPolicy:
    kwargs.pop("seed", None)
    if kwargs:
        raise ValueError(f"the oracle takes no arguments, got {sorted(kwargs)}")
    return OraclePolicy()


register_policy("zero", _zero)
register_policy("nominal", NominalPolicy)
register_policy("oracle", _oracle)
register_policy("mrac", lambda seed=0, **kw: MRACPolicy(MRACConfig(), seed=seed, **kw))
register_policy("mrac-paper", lambda seed=0, **kw: MRACPolicy(PAPER_GAINS, seed=seed, **kw))
register_policy(
    "mrac-no-nn",
    lambda seed=0, **kw: MRACPolicy(MRACConfig(neural_network=False), seed=seed, **kw),
)
for _name, _config in ROBUST_CONFIGS.items():
    register_policy(_name, lambda seed=0, _c=_config, **kw: MRACPolicy(_c, seed=seed, **kw))
register_policy("mrac-lag", lambda seed=0, **kw: LagAwareMRACPolicy(MRACConfig(), seed=seed, **kw))
register_policy(
    "mrac-lag-robust",
    lambda seed=0, **kw: LagAwareMRACPolicy(ROBUST_CONFIGS["mrac-robust"], seed=seed, **kw),
)
