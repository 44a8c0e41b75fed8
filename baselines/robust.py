"""The robust variants of the MRAC: the standard modifications of adaptive control (Ioannou and
Sun, *Robust Adaptive Control*; Lavretsky and Wise, *Robust and Adaptive Control*) at measured
settings ([The MRAC baseline](../mrac.md#robust-modifications)).

| name | modification | setting |
|---|---|---|
| `mrac-sigma` | sigma-modification | `sigma_mod = SIGMA_MOD` 1/s |
| `mrac-emod` | e-modification | `e_mod = E_MOD` |
| `mrac-projection` | projection onto a box | `gain_bounds = GAIN_BOUNDS` |
| `mrac-deadzone` | dead zone on `beta_i = b_0^T P e_i` | `dead_zone = DEAD_ZONE` |
| `mrac-robust` | projection and e-modification | both of the above |

Every setting is the strongest of a grid that keeps the noise-free synchronization of the
unmodified `mrac` (final error below 2e-2 on `paper` and on every training platoon), measured
on training seeds by `python scripts/tune_robust_mrac.py`. The laws themselves are
[`MRACConfig`][baselines.mrac.MRACConfig]'s `sigma_mod`, `e_mod`, `dead_zone` and
`gain_bounds`, inside the MRAC's vectorized update.
"""

from __future__ import annotations

from typing import Any

from baselines.mrac import GainBounds, MRACConfig
from platoon_env.scenarios import LEADER, RandomizationConfig

SIGMA_MOD = 0.01
"""sigma-modification rate [1/s] of `mrac-sigma`."""
E_MOD = 0.02
"""e-modification gain of `mrac-emod` and `mrac-robust`."""
DEAD_ZONE = 0.5
"""Dead-zone width of `mrac-deadzone`, in the units of `beta_i = b_0^T P e_i`."""
GAIN_BOUNDS = GainBounds()
"""The box of `mrac-projection` and `mrac-robust` (the defaults of
[`GainBounds`][baselines.mrac.GainBounds])."""

ROBUST_CONFIGS: dict[str, MRACConfig] = {
    "mrac-sigma": MRACConfig(sigma_mod=SIGMA_MOD),
    "mrac-emod": MRACConfig(e_mod=E_MOD),
    "mrac-projection": MRACConfig(gain_bounds=GAIN_BOUNDS),
    "mrac-deadzone": MRACConfig(dead_zone=DEAD_ZONE),
    "mrac-robust": MRACConfig(gain_bounds=GAIN_BOUNDS, e_mod=E_MOD),
}
"""Every robust variant's configuration, by registry name."""


def ideal_gain_envelope(
    ranges: RandomizationConfig, u_max: float, leader: tuple[float, float, float] | None = None
) -> dict[str, Any]:
    """The largest `|ideal gain|` of any plant the randomization `ranges` can draw, per group.

    The ideal gains ([the model](../model.md#the-controller)) are `k*_mij = (A_j - A_i)[1, :] /
    b1_i` (follower links), `k*_mi0 = k*_mi = (A_0 - A_i)[1, :] / b1_i` (the leader slot and the
    local-error gain), `k*_rij = b1_j / b1_i`, `k*_ri0 = b1_0 / b1_i`; the estimators estimate
    `k*_rij u_j` with `|u_j| <= u_max`. Each is monotone in every parameter, so its largest
    magnitude over the box of ranges is at a corner: the formulas below.

    Returns
    -------
    dict
        `k_m`, `k_e`: (position, velocity) entries; `k_r`, `uhat`: numbers.
    """
    a1_0, a2_0, b1_0 = LEADER[:3] if leader is None else leader
    (a1_lo, a1_hi), (a2_lo, a2_hi), (b_lo, b_hi) = ranges.a1, ranges.a2, ranges.b1
    to_leader = (
        max(abs(a1_0 - a1_lo), abs(a1_0 - a1_hi)) / b_lo,
        max(abs(a2_0 - a2_lo), abs(a2_0 - a2_hi)) / b_lo,
    )
    between = ((a1_hi - a1_lo) / b_lo, (a2_hi - a2_lo) / b_lo)
    k_r = max(b_hi / b_lo, b1_0 / b_lo)
    return {
        "k_m": tuple(max(a, b) for a, b in zip(to_leader, between)),
        "k_e": to_leader,
        "k_r": k_r,
        "uhat": k_r * u_max,
    }
