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

# Offsets of the table above, by name: writers (the engine) and readers (the controllers) use
# these, never raw numbers.
OWN_P, OWN_V, OWN_INPUT = 0, 1, 2
SYNC_P, SYNC_V = 3, 4
LEADER_WEIGHT = 5
LEADER_P, LEADER_V, REFERENCE = 6, 7, 8
OWN = 9  # entries before the neighbour slots
SLOT = 5  # entries per neighbour slot
# Within slot k (entry OWN + SLOT k + offset):
SLOT_WEIGHT, SLOT_P, SLOT_V, SLOT_RECEIVED, SLOT_INPUT = 0, 1, 2, 3, 4


def slot_entry(k: int, offset: int) -> int:
    """Index of ``offset`` (``SLOT_*``) of neighbour slot ``k`` in the observation."""
    return OWN + SLOT * k + offset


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
            "own_state": obs[..., OWN_P : OWN_V + 1],
            "own_input": obs[..., OWN_INPUT],
            "sync_error": obs[..., SYNC_P : SYNC_V + 1],
            "leader_weight": obs[..., LEADER_WEIGHT],
            "leader_state": obs[..., LEADER_P : LEADER_V + 1],
            "reference": obs[..., REFERENCE],
            "neighbor_weight": slots[..., SLOT_WEIGHT],
            "neighbor_state": slots[..., SLOT_P : SLOT_V + 1],
            "input_received": slots[..., SLOT_RECEIVED],
            "neighbor_input": slots[..., SLOT_INPUT],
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
        low, high = self.bounds(state_bound, input_bound, reference_bound, weight_bound)
        return spaces.Box(low=low, high=high, dtype=np.float32)

    def bounds(
        self, state_bound: float, input_bound: float, reference_bound: float, weight_bound: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """``(low, high)`` of one agent's observation (finite, float32): states within the
        divergence bound, inputs within ``u_max``, weights and flags within their ranges."""
        degree_bound = weight_bound * (self.slots + 1)
        high = np.empty(self.size, dtype=np.float32)
        high[[OWN_P, OWN_V]] = state_bound
        high[OWN_INPUT] = input_bound
        high[[SYNC_P, SYNC_V]] = 2.0 * state_bound * degree_bound
        high[LEADER_WEIGHT] = weight_bound
        high[[LEADER_P, LEADER_V]] = state_bound
        high[REFERENCE] = max(reference_bound, 1.0)
        slot_high = high[OWN:].reshape(self.slots, SLOT)
        slot_high[:, SLOT_WEIGHT] = weight_bound
        slot_high[:, [SLOT_P, SLOT_V]] = state_bound
        slot_high[:, SLOT_RECEIVED] = 1.0
        slot_high[:, SLOT_INPUT] = input_bound
        low = -high
        low[LEADER_WEIGHT] = 0.0
        low[OWN:].reshape(self.slots, SLOT)[:, [SLOT_WEIGHT, SLOT_RECEIVED]] = 0.0
        return low, high
