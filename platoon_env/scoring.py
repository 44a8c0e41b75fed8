"""The benchmark score and the per-episode metrics it is computed from
([the model](../model.md#the-benchmark-score-platoonsuite-v0)).

Per task and evaluation seed, a policy's **normalized score** is

```text
score     = IAE_track(MRAC) / IAE_track(policy),
IAE_track = (1/N) sum_{i=1..N} int_0^T |x_i(t) - x_0(t)| dt,
```

on the same task, seed and physical horizon `T` (higher is better), **0 for a run that
diverges**, and at most the suite's `score_cap` (10 in `PlatoonSuite-v0`). The MRAC is the
unit: it scores 1 on every task and seed by definition. It diverges on some tasks itself
(actuator lag, some long-path platoons of 24): its IAE there, the normalizer, is *completed* to
the horizon as if each follower's tracking error stayed at the divergence bound after the end
([`completed_tracking_iae`][platoon_env.scoring.completed_tracking_iae]), so that it is finite and
grows with how early the MRAC fails. A policy that keeps such a platoon together then has a ratio of
order 100, which says more about the normalizer than about the policy: the cap keeps these few cells
from deciding the mean (a surviving policy scores the cap there).

[`episode_metrics`][platoon_env.scoring.episode_metrics] gives every raw metric of a recorded
episode that the benchmark tables keep beside the score, and
[`seed_scores`][platoon_env.scoring.seed_scores] the score of a task's episodes. No RL dependency;
aggregation over runs and tasks (`rliable`) lives in `baselines.benchmark`.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from typing import TYPE_CHECKING

import numpy as np

from platoon_env.metrics import RolloutMetrics, compute_metrics, tracking_iae
from platoon_env.recording import Trajectory

if TYPE_CHECKING:
    from platoon_env.suite import Suite

METRICS = (
    "tracking_iae",
    "tracking_ise",
    "sync_iae",
    "energy",
    "peak_input",
    "settling_time",
    "overshoot",
    "string_ratio",
    "return",
    "diverged",
    "end_time",
)
"""Keys of [`episode_metrics`][platoon_env.scoring.episode_metrics] (`tracking_iae` completed to
the horizon)."""


def completed_tracking_iae(
    iae: np.ndarray, end_time: np.ndarray, horizon: float, bound: float
) -> np.ndarray:
    """`iae + bound * (horizon - end_time)`: the follower-averaged tracking IAE up to the end
    of a run, completed to the horizon at the divergence bound (units of the state norm times
    seconds). A run that reached the horizon is unchanged."""
    iae = np.asarray(iae, dtype=np.float64)
    remaining = np.maximum(horizon - np.asarray(end_time, dtype=np.float64), 0.0)
    return iae + bound * remaining


def normalized_score(
    reference_iae: np.ndarray,
    policy_iae: np.ndarray,
    diverged: np.ndarray,
    cap: float | None = None,
) -> np.ndarray:
    """`min(reference_iae / policy_iae, cap)` elementwise, 0 where the policy `diverged`.

    `reference_iae` is the MRAC's (completed) tracking IAE on the same task and seed; the
    MRAC's own score is 1 by definition (not computed here: it may have diverged).
    """
    reference = np.asarray(reference_iae, dtype=np.float64)
    policy = np.asarray(policy_iae, dtype=np.float64)
    if not (reference > 0).all() or not (policy > 0).all():
        raise ValueError("tracking IAEs must be positive (a run of zero length?)")
    ratio = reference / policy
    if cap is not None:
        ratio = np.minimum(ratio, cap)
    return np.where(np.asarray(diverged, dtype=bool), 0.0, ratio)


def episode_metrics(trajectory: Trajectory, index: int, bound: float) -> dict[str, float]:
    """The raw metrics of platoon `index` of a recorded batch (keys
    [`METRICS`][platoon_env.scoring.METRICS]).

    IAE, ISE, energy and peak input are averaged over the platoon's followers; settling time,
    overshoot and the string-stability ratio are the worst follower's (a platoon has settled
    when its last follower has). `tracking_iae` is completed to the horizon at `bound` (the
    env's divergence bound) for a run that diverged; the other integrals cover the time until
    its end. `return` sums the env's rewards over followers and periods.
    """
    end = int(trajectory.end_step[index])
    n = trajectory.states.shape[-2] - 1
    if trajectory.active is not None:
        n = int(trajectory.active[index].sum())  # padded followers come last
    states = trajectory.states[index, : end + 1, : n + 1]
    inputs = trajectory.inputs[index, :end, :n]
    sync = trajectory.sync_error[index, : end + 1, :n]
    graph = trajectory.graphs[index]
    time = trajectory.time[: end + 1]
    horizon = float(trajectory.time[trajectory.horizon_steps])
    if end < 1:  # diverged in its first period: nothing to integrate
        iae = float(bound * horizon)
        return dict.fromkeys(METRICS, float("nan")) | {
            "tracking_iae": iae,
            "return": float(trajectory.rewards[index, :, :n].sum()),
            "diverged": 1.0,
            "end_time": 0.0,
        }
    m = compute_metrics(time, states, inputs, graph=graph, sync_error=sync)
    end_time = float(time[-1])
    summary = follower_summary(m)
    iae = tracking_iae(time, states)
    return {
        **summary,
        "tracking_iae": float(completed_tracking_iae(iae, end_time, horizon, bound)),
        "return": float(trajectory.rewards[index, :end, :n].sum()),
        "diverged": float(end < trajectory.horizon_steps),
        "end_time": end_time,
    }


def follower_summary(m: RolloutMetrics) -> dict[str, float]:
    """One number per metric of a platoon's per-follower metrics: IAE, ISE, energy and peak
    input averaged over the followers; settling time, overshoot and the string-stability ratio
    the worst follower's (a platoon has settled when its last follower has)."""
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN string ratios (one follower)
        return {
            "tracking_iae": float(np.mean(m.tracking_iae)),  # = metrics.tracking_iae
            "tracking_ise": float(np.mean(m.tracking_ise)),
            "sync_iae": float(np.mean(m.sync_iae)),
            "energy": float(np.mean(m.control_energy)),
            "peak_input": float(np.mean(m.peak_input)),
            "settling_time": float(np.max(m.settling_time)),
            "overshoot": float(np.max(m.overshoot)),
            "string_ratio": float(np.nanmax(m.string_ratio)),
        }


REFERENCE_POLICY = "mrac"
"""The registry name of the policy whose tracking IAE normalizes every score: every benchmark
runs it first, and it scores 1 on every task and seed by definition."""


def seed_scores(
    suite: Suite,
    task: str,
    metrics: Mapping[str, np.ndarray],
    reference: Mapping[str, np.ndarray] | None,
) -> np.ndarray:
    """The score of each seed of one policy's episodes on one task of a suite.

    `metrics` and `reference` map [`METRICS`][platoon_env.scoring.METRICS] keys to arrays over
    the same seeds: those of the policy and of the reference policy
    ([`REFERENCE_POLICY`][platoon_env.scoring.REFERENCE_POLICY]; `None`: the policy is the
    reference). The one place where a suite's score rule lives.
    """
    if reference is None:
        return np.ones(np.shape(metrics["tracking_iae"]))
    return normalized_score(
        reference["tracking_iae"],
        metrics["tracking_iae"],
        np.asarray(metrics["diverged"]) > 0,
        cap=suite.score_cap,
    )
