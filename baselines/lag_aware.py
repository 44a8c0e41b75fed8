"""The MRAC with a lag-aware input stage: it estimates each follower's actuator time constant
from the follower's own applied input, inverts the lag on its command, and models its
neighbours' actuators ([The MRAC baseline](../mrac.md#lag-aware-mrac)).

With a first-order actuator `tau_i du_a/dt = u_i - u_a` between command and plant (the env's
`actuator_lag`), the plant is third order and the MRAC's matching conditions fail: the plant
sees `u_a`, a lagged copy of the input `u_d` the MRAC computes. This controller keeps the
MRAC's laws and control law for `u_d` and adds three things, each from the follower's own
observation only:

- **Lag estimate.** The observation's `own_input` is the applied input `u_a(t_k)`, and the
  follower knows its last command `u(t_{k-1})`, held over the period, so the exact discrete
  actuator `u_a(t_k) - u(t_{k-1}) = alpha (u_a(t_{k-1}) - u(t_{k-1}))`,
  `alpha = exp(-dt / tau)`, gives `alpha` by least squares over the episode
  (`alpha = sum x y / sum x^2`, `x = u_a(t_{k-1}) - u(t_{k-1})`, `y = u_a(t_k) - u(t_{k-1})`)
  and `tau = -dt / ln(alpha)`. It is exact up to the float32 of the observation from the
  second step on; a `tau` below `dt / 10` counts as no lag. A fixed `time_constant` replaces
  the estimate.

- **Lag inversion.** The command is

    ```text
    u_i = u_d + tau du_d/dt + k_a (u_d - u_a)
    ```

    so that `tau d(u_a - u_d)/dt = -(1 + k_a) (u_a - u_d)`: the applied input converges to
    `u_d` with the time constant `tau / (1 + k_a)`, and stays on it once there. In the sampled
    controller `du_d/dt` is the backward difference `(u_d(t_k) - u_d(t_{k-1})) / dt` (0 at the
    first step after a reset).

- **Neighbour actuators.** The MRAC's feed-forward `k_rij u_j` needs the input that drives
  neighbour `j`'s plant, but the link carries `j`'s command. Each link runs a model of the
  neighbour's actuator, `u_aj(t_k) = alpha u_aj(t_{k-1}) + (1 - alpha) u_j(t_{k-1})` from the
  received commands (the last one held over a lost period), and the MRAC reads that model in
  place of `u_j`. The neighbour's `alpha` is the follower's own estimate: this assumes the
  actuators of a platoon alike (exact in the env's fixed-lag scenarios; with per-follower
  draws, e.g. `realistic`, a mismatch).

Without a lag the estimate stays 0 and every added term is exactly 0: the controller then acts
as its MRAC, bitwise. It reads no plant parameter: it is not privileged.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from baselines.mrac import MRACConfig, MRACPolicy
from platoon_env.config import config_of, replace
from platoon_env.observations import ObservationLayout
from platoon_env.parameters import KnownParameters, PlantParameters

MIN_LAG_PERIODS = 0.1
"""Time constants below this many control periods count as no lag (`alpha < e^-10`): float32
rounding of the observed input alone gives estimates far below it."""
MAX_LAG = 10.0
"""The longest time constant the estimate may return [s] (the env's largest `actuator_lag`)."""


@dataclass(frozen=True)
class LagConfig:
    """The lag-aware input stage of [`LagAwareMRACPolicy`][baselines.lag_aware.LagAwareMRACPolicy].

    Attributes
    ----------
    feedback : float
        `k_a >= 0`, the gain of the applied-input error in the command (dimensionless): the
        applied input converges to the MRAC's input with the time constant `tau / (1 + k_a)`.
    time_constant : float or None
        The actuators' `tau` [s] if known (a design value, the same for every follower);
        `None`: estimated online per follower from its applied input.
    model_neighbors : bool
        Feed the MRAC each neighbour's modelled applied input instead of its command.
    """

    feedback: float = 1.0
    time_constant: float | None = None
    model_neighbors: bool = True

    def __post_init__(self) -> None:
        k = self.feedback
        if isinstance(k, bool) or not isinstance(k, (int, float)) or not (0 <= k < math.inf):
            raise ValueError(f"LagConfig.feedback must be a finite number >= 0, got {k!r}")
        tau = self.time_constant
        if tau is not None and (
            isinstance(tau, bool) or not isinstance(tau, (int, float)) or not 0 < tau <= MAX_LAG
        ):
            raise ValueError(
                f"LagConfig.time_constant must be None or in (0, {MAX_LAG:g}] s, got {tau!r}"
            )
        if not isinstance(self.model_neighbors, bool):
            raise ValueError(
                f"LagConfig.model_neighbors must be a bool, got {self.model_neighbors!r}"
            )


LAG_FIELDS = tuple(f.name for f in dataclasses.fields(LagConfig))


class LagAwareMRACPolicy(MRACPolicy):
    """The MRAC ([`MRACPolicy`][baselines.mrac.MRACPolicy], any of its configurations, the robust
    modifications included) behind a lag-estimating, lag-inverting input stage (module docs).

    Parameters
    ----------
    config : MRACConfig, dict or None
        The MRAC's gains and options.
    seed : int or None
        Seeds the MRAC's initial NN weights.
    lag : LagConfig, dict or None
        The input stage (default [`LagConfig`][baselines.lag_aware.LagConfig]).
    **overrides
        Fields of `LagConfig` or of `MRACConfig`.
    """

    def __init__(
        self,
        config: MRACConfig | dict | None = None,
        seed: int | None = 0,
        lag: LagConfig | dict | None = None,
        **overrides: Any,
    ):
        lag_changes = {k: overrides.pop(k) for k in LAG_FIELDS if k in overrides}
        super().__init__(config, seed=seed, **overrides)
        lag = config_of(LagConfig, lag, "lag")
        self.lag = replace(lag, **lag_changes) if lag_changes else lag

    def reset_platoons(
        self,
        known: KnownParameters,
        plant: PlantParameters | None = None,
        index: np.ndarray | None = None,
        seed: int | None = None,
    ) -> None:
        shape = getattr(self, "_shape", None)
        super().reset_platoons(known, plant, index, seed)
        b = self._shape[0]
        if index is None or shape != self._shape or not hasattr(self, "_stage_shape"):
            self._allocate_stage(known)
            index = np.arange(b)
        index = np.atleast_1d(np.asarray(index))
        for x in (self._sxx, self._sxy, self._ua_prev, self._u_prev, self._ud_prev):
            x[index] = 0.0
        self._last_cmd[index] = 0.0
        self._model[index] = 0.0
        self._started[index] = False
        if self.lag.time_constant is None:  # no lag known until the episode's first steps
            self._alpha[index] = 0.0
            self._tau[index] = 0.0

    def _allocate_stage(self, known: KnownParameters) -> None:
        b, n, d = self._shape
        layout = ObservationLayout(d)
        self._stage_shape = (b, n, d)
        self._dt = float(known.control_period)
        self._u_max = float(known.u_max)
        self._own_input = layout.index("own_input").start
        self._slot_input = np.array(
            [layout.slot_index(k, "neighbor_input").start for k in range(d)]
        )
        self._slot_received = np.array(
            [layout.slot_index(k, "input_received").start for k in range(d)], dtype=np.intp
        )
        self._alpha_min = math.exp(-1.0 / MIN_LAG_PERIODS)
        self._alpha_max = math.exp(-self._dt / MAX_LAG)
        z = np.zeros((b, n))
        self._sxx, self._sxy, self._ua_prev, self._u_prev, self._ud_prev = (
            z.copy() for _ in range(5)
        )
        self._alpha, self._tau, self._cmd = z.copy(), z.copy(), z.copy()
        self._last_cmd = np.zeros((b, n, d))
        self._model = np.zeros((b, n, d))
        self._started = np.zeros((b, 1), dtype=bool)
        self._obs = np.zeros((b, n, layout.size), dtype=np.float32)
        if self.lag.time_constant is not None:
            self._tau[...] = self.lag.time_constant
            self._alpha[...] = math.exp(-self._dt / self.lag.time_constant)

    # -- the lag ---------------------------------------------------------------------------------
    def _estimate(self, ua: np.ndarray) -> None:
        """Update `alpha` and `tau` of every follower from its applied input `ua` (B, N)."""
        x = np.subtract(self._ua_prev, self._u_prev)
        y = np.subtract(ua, self._u_prev)
        x *= self._started  # the first step after a reset has no previous command
        y *= x
        self._sxy += y
        x *= x
        self._sxx += x
        alpha = np.divide(self._sxy, self._sxx, out=np.zeros_like(x), where=self._sxx > 0)
        np.clip(alpha, 0.0, self._alpha_max, out=alpha)
        lagged = alpha >= self._alpha_min
        alpha[~lagged] = 0.0
        self._alpha = alpha
        self._tau = np.divide(
            -self._dt, np.log(alpha, out=np.ones_like(alpha), where=lagged), where=lagged,
            out=np.zeros_like(alpha),
        )  # fmt: skip

    def lag_estimate(self) -> np.ndarray:
        """The time constant [s] each follower uses, (B, N) (0: no lag detected)."""
        if getattr(self, "_stage_shape", None) is None:
            raise ValueError("no lag estimate before reset: call policy.reset(env)")
        return self._tau.copy()

    # -- acting ----------------------------------------------------------------------------------
    def act(self, obs: np.ndarray) -> np.ndarray:
        """The MRAC's input `u_d` from the observation with modelled neighbour inputs, then the
        lag-inverting command (B, N, 1) (module docs)."""
        if getattr(self, "_stage_shape", None) is None:
            raise ValueError("LagAwareMRACPolicy.act called before reset: call policy.reset(env)")
        if np.shape(obs) != self._obs.shape:
            raise ValueError(
                f"observations of shape {np.shape(obs)}, but the policy was reset for "
                f"{self._obs.shape} (B, N, obs_dim); reset it with the env"
            )
        np.copyto(self._obs, obs)
        ua = self._obs[..., self._own_input].astype(np.float64)
        if self.lag.time_constant is None:
            self._estimate(ua)
        if self.lag.model_neighbors and self._slot_input.size:
            received = self._obs[..., self._slot_received] > 0.5
            np.copyto(self._last_cmd, self._obs[..., self._slot_input], where=received)
            alpha = self._alpha[..., None]
            self._model *= alpha
            self._model += (1.0 - alpha) * self._last_cmd
            self._obs[..., self._slot_input] = np.where(received, self._model, 0.0)
        super().act(self._obs)
        ud = self._v_u.reshape(self._shape[:2])
        rate = np.subtract(ud, self._ud_prev)
        rate *= self._started
        rate *= self._tau / self._dt  # tau du_d/dt
        u = ud + rate
        if self.lag.feedback:
            u += (self.lag.feedback * (self._tau > 0)) * (ud - ua)
        self._cmd = u
        self._ud_prev[...] = ud
        self._ua_prev[...] = ua
        action = np.clip(u * (1.0 / self._u_max), -1.0, 1.0).astype(np.float32)  # as the MRAC
        np.multiply(action, self._u_max, out=self._u_prev, dtype=np.float64)  # the env's input
        self._started[...] = True
        return action[..., None]

    def input(self) -> np.ndarray:
        """The unclipped commands `u_i` of the last `act` (what the controller asks of its
        actuator), shape (B, N)."""
        return self._cmd.copy()

    def mrac_input(self) -> np.ndarray:
        """The MRAC's input `u_d` of the last `act`, before the lag stage, shape (B, N)."""
        return super().input()
