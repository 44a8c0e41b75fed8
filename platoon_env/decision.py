"""A policy at its own decision period inside the control-period loop: the one place where
decisions are held and where a residual is put on a base controller.

Every policy of the project is run, compared and recorded at the env's control period. A
learned agent trained with a decision period of `k` control periods decides every `k` calls
and holds its decision in between (which reproduces its training env's action repeat step for
step); a residual agent adds its held decision to a base controller that acts every period,
`u = clip(u_base + scale * a, -1, 1)` (in action units `u / u_max`). [`DecisionLoop`][
platoon_env.decision.DecisionLoop] does both, per platoon of a batch (a platoon's counter
restarts at its reset): the SB3 and RLlib policies, the residual envs of training and the
recorders use it. It knows no RL library: a decision is any function of observations.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from platoon_env.config import integer, real

Decide = Callable[[np.ndarray, np.ndarray | None], np.ndarray]
"""`decide(obs (k, N, obs_dim), rows) -> actions (k, N, 1)`: fresh decisions of the platoons
`rows` (their indices in the batch; `None`: every platoon)."""


class DecisionLoop:
    """Decisions of `B` platoons held over `period` calls, optionally a residual on `base`.

    Parameters
    ----------
    period : int
        Calls (control periods) per decision, >= 1.
    base : PlatoonPolicy-like or None
        A controller that acts at every call (`act(obs) -> (B, N, 1)`, reset with the
        platoons: `reset_platoons(known, plant, index, seed)`); the held decisions are then
        residuals on it.
    scale : float
        Residual authority in action units: `a = +-1` adds `+-scale` to the base action (the
        residual's `u_max` over the env's).
    """

    def __init__(self, period: int = 1, base: Any = None, scale: float = 1.0):
        self.period = integer("decision period", period, 1, 1_000_000)
        self.base = base
        self.scale = real("residual scale", scale, 0.0, 1e6, low_open=True)
        self._counter: np.ndarray | None = None
        self._held: np.ndarray | None = None
        self.last_base: np.ndarray | None = None
        """The base controller's last actions (B, N, 1), for infos and diagnostics."""

    @property
    def held(self) -> np.ndarray | None:
        """The decisions held now, (B, N, 1) (a view; `None` before a reset)."""
        return self._held

    def reset(self, shape: tuple[int, int], index: np.ndarray | None = None) -> None:
        """Start platoons `index` (all when `None`, or when the batch shape `(B, N)` changed)
        afresh: their next call decides; their held decisions are zero until then."""
        if index is None or self._held is None or self._held.shape[:2] != tuple(shape):
            self._counter = np.zeros(shape[0], dtype=np.int64)
            self._held = np.zeros((*shape, 1), dtype=np.float64)
        else:
            self._counter[index] = 0
            self._held[index] = 0.0

    def due(self) -> np.ndarray:
        """Which platoons decide at the next call, (B,)."""
        self._require_reset()
        return self._counter == 0

    def act(self, obs: np.ndarray, decide: Decide) -> np.ndarray:
        """The actions of this control period (B, N, 1): fresh decisions where due (from
        `decide`), held ones elsewhere; with a base controller, base + scaled residual."""
        self._require_reset()
        held, counter = self._held, self._counter
        due = counter == 0
        if due.all():
            held[:] = decide(obs, None)
        elif due.any():
            rows = np.flatnonzero(due)
            held[due] = decide(obs[due], rows)
        counter += 1
        counter %= self.period
        if self.base is not None:
            return self.combine(obs, held)
        return held.astype(np.float32)

    def combine(self, obs: np.ndarray, residual: np.ndarray) -> np.ndarray:
        """`clip(base.act(obs) + scale * residual, -1, 1)`, float64 (B, N, 1)."""
        base = np.asarray(self.base.act(obs), dtype=np.float64)
        self.last_base = base
        a = base + self.scale * residual
        np.clip(a, -1.0, 1.0, out=a)
        return a

    def _require_reset(self) -> None:
        if self._held is None:
            raise ValueError("reset the policy (policy.reset(env)) before it acts")
