"""The per-agent observation: layout, bounds, and a helper to split it into named parts.

Every follower sees only local information (SPEC section 5): its own state and last input, its
local synchronization error, the leader's state and ``r`` if the leader is an in-neighbour, and
for each of ``D`` follower-neighbour slots the neighbour's state and, where the link carries it
and it arrived, the neighbour's last input. Unused slots (and the leader part, when the leader
is not a neighbour) are zero, with weight 0. Every agent's observation has the same shape
``9 + 5 D`` so that one policy can be shared.

===========  ===================  ==========================================================
index        name                 meaning
===========  ===================  ==========================================================
0, 1         ``own_state``        ``p_i`` [m], ``v_i`` [m/s]
2            ``own_input``        ``u_i`` applied over the last control period
3, 4         ``sync_error``       ``e_i = sum_{j in N_i} a_ij (x_i - x_j)`` (leader included)
5            ``leader_weight``    ``a_i0`` (0 when the leader is not a neighbour)
6, 7         ``leader_state``     ``p_0``, ``v_0`` (zero unless the leader is a neighbour)
8            ``reference``        ``r(t)`` (zero unless the leader is a neighbour)
9 + 5k       ``neighbor_weight``  ``a_ij`` of slot ``k`` (0: empty slot)
10 + 5k, +1  ``neighbor_state``   ``p_j``, ``v_j``
12 + 5k      ``input_received``   1 if ``u_j`` arrived over the link this period, else 0
13 + 5k      ``neighbor_input``   ``u_j`` of the last control period (0 if not received)
===========  ===================  ==========================================================

Neighbour slots are filled in increasing vehicle index. Values are float32. The observation is
clipped to its Box: this only bites at a terminal step after divergence, when a state has left
``[-divergence_bound, divergence_bound]``; ``infos`` always carry the unclipped tracking error.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from gymnasium import spaces

OWN = 9  # entries before the neighbour slots
SLOT = 5  # entries per neighbour slot


@dataclass(frozen=True)
class ObservationLayout:
    """Index map of the flat observation with ``slots`` follower-neighbour slots."""

    slots: int

    @property
    def size(self) -> int:
        return OWN + SLOT * self.slots

    def split(self, obs: np.ndarray) -> dict[str, np.ndarray]:
        """Split observations of shape (..., size) into named parts.

        Returns arrays with the leading shape of ``obs``: ``own_state`` (..., 2), ``own_input``
        (...), ``sync_error`` (..., 2), ``leader_weight`` (...), ``leader_state`` (..., 2),
        ``reference`` (...), ``neighbor_weight`` (..., D), ``neighbor_state`` (..., D, 2),
        ``input_received`` (..., D), ``neighbor_input`` (..., D).
        """
        obs = np.asarray(obs)
        if obs.shape[-1:] != (self.size,):
            raise ValueError(
                f"observation must end in an axis of size {self.size}, got shape {obs.shape}"
            )
        slots = obs[..., OWN:].reshape(*obs.shape[:-1], self.slots, SLOT)
        return {
            "own_state": obs[..., 0:2],
            "own_input": obs[..., 2],
            "sync_error": obs[..., 3:5],
            "leader_weight": obs[..., 5],
            "leader_state": obs[..., 6:8],
            "reference": obs[..., 8],
            "neighbor_weight": slots[..., 0],
            "neighbor_state": slots[..., 1:3],
            "input_received": slots[..., 3],
            "neighbor_input": slots[..., 4],
        }

    def names(self) -> list[str]:
        """A name per entry, for logs and plots."""
        names = [
            "own_p",
            "own_v",
            "own_u",
            "sync_err_p",
            "sync_err_v",
            "leader_w",
            "leader_p",
            "leader_v",
            "r",
        ]
        for k in range(self.slots):
            names += [f"nb{k}_w", f"nb{k}_p", f"nb{k}_v", f"nb{k}_received", f"nb{k}_u"]
        return names

    def space(
        self, state_bound: float, input_bound: float, reference_bound: float, weight_bound: float
    ) -> spaces.Box:
        """The Box of one agent's observation (finite bounds, float32)."""
        degree_bound = weight_bound * (self.slots + 1)
        high = np.empty(self.size, dtype=np.float32)
        high[0:2] = state_bound
        high[2] = input_bound
        high[3:5] = 2.0 * state_bound * degree_bound
        high[5] = weight_bound
        high[6:8] = state_bound
        high[8] = max(reference_bound, 1.0)
        slot_high = high[OWN:].reshape(self.slots, SLOT)
        slot_high[:, 0] = weight_bound
        slot_high[:, 1:3] = state_bound
        slot_high[:, 3] = 1.0
        slot_high[:, 4] = input_bound
        low = -high
        low[5] = 0.0
        low[OWN:].reshape(self.slots, SLOT)[:, [0, 3]] = 0.0
        return spaces.Box(low=low, high=high, dtype=np.float32)
