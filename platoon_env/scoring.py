"""The benchmark scores and the per-episode metrics they are computed from.

Two rules, one per suite version ([`Suite.score_rule`][platoon_env.suite.Suite]):

**`log-cost` (`PlatoonSuite-v1`).** An episode's cost is

```text
J = IAE_track + w_u (1/N) sum_i int_0^T u_i(t)^2 dt
IAE_track = (1/N) sum_i int_0^T |x_i(t) - x_0(t)| dt
```

with `w_u` the env's own effort weight, both completed to the horizon `T` after a divergence
at `t_end`: the error is held at the divergence bound `b` and the input at `u_max` from
`t_end` to `T` ([`completed_tracking_iae`][platoon_env.scoring.completed_tracking_iae],
[`completed_effort`][platoon_env.scoring.completed_effort]). An episode that diverges at once
costs `J_floor = (b + w_u u_max^2) T`. The score of an episode on a task is

```text
s = log(J_floor / J) / log(J_floor / J_ref)
```

with the task's constants frozen in the suite
([`ScoreConstants`][platoon_env.suite.ScoreConstants]): 0 at the floor, 1 at the reference
controller's median cost, above 1 for a cheaper episode; no cap, one rule for every policy (the
MRAC included), strictly decreasing in `J` (a lower cost never scores lower). The log resolves
orders of magnitude: at `J_floor = 2100` and `J_ref = 5`, `J = 5` scores 1, `J = 150` 0.44.
`saturation` (the share of follower periods where the applied input is at `u_max`) is
reported beside it.

**`mrac-ratio` (`PlatoonSuite-v0`, kept as it was).** `IAE_track(MRAC) / IAE_track(policy)` per
seed, 0 for a run that diverges, at most the suite's `score_cap`; the MRAC scores 1 by
definition ([`normalized_score`][platoon_env.scoring.normalized_score]).

[`episode_metrics`][platoon_env.scoring.episode_metrics] gives every raw metric of a recorded
episode that the benchmark tables keep beside the score, and
[`seed_scores`][platoon_env.scoring.seed_scores] the scores of a task's episodes. No RL
dependency; aggregation over runs and tasks (`rliable`) lives in `baselines.benchmark`.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from typing import TYPE_CHECKING

import numpy as np

from platoon_env.config import EnvConfig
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
    "effort_cost",
    "cost",
    "saturation",
)
"""Keys of [`episode_metrics`][platoon_env.scoring.episode_metrics] (`tracking_iae`,
`effort_cost` and `cost` completed to the horizon)."""

V0_METRICS = METRICS[:11]
"""The metrics of `PlatoonSuite-v0`'s `runs.csv` files (before the cost and saturation)."""


def completed_tracking_iae(
    iae: np.ndarray, end_time: np.ndarray, horizon: float, bound: float
) -> np.ndarray:
    """`iae + bound * (horizon - end_time)`: the follower-averaged tracking IAE up to the end
    of a run, completed to the horizon at the divergence bound (units of the state norm times
    seconds). A run that reached the horizon is unchanged."""
    iae = np.asarray(iae, dtype=np.float64)
    remaining = np.maximum(horizon - np.asarray(end_time, dtype=np.float64), 0.0)
    return iae + bound * remaining


def completed_effort(
    energy: np.ndarray, end_time: np.ndarray, horizon: float, u_max: float, effort_weight: float
) -> np.ndarray:
    """`effort_weight * (energy + u_max^2 (horizon - end_time))`: the effort term of the cost,
    from the follower-averaged `int u^2 dt` up to the end of a run, completed to the horizon at
    the input bound."""
    energy = np.asarray(energy, dtype=np.float64)
    remaining = np.maximum(horizon - np.asarray(end_time, dtype=np.float64), 0.0)
    return effort_weight * (energy + u_max * u_max * remaining)


def floor_cost(config: EnvConfig) -> float:
    """`J_floor = (divergence_bound + effort_weight u_max^2) horizon`: the cost of an episode
    that diverges at once, what scores 0 under the `log-cost` rule."""
    per_second = config.divergence_bound + config.effort_weight * config.u_max**2
    return float(per_second * config.horizon)


def log_cost_score(cost: np.ndarray, floor: float, reference: float) -> np.ndarray:
    """`log(floor / cost) / log(floor / reference)` elementwise (the `log-cost` rule)."""
    cost = np.asarray(cost, dtype=np.float64)
    if not (np.isfinite(cost).all() and (cost > 0).all()):
        raise ValueError("episode costs must be finite and positive")
    if not 0 < reference < floor:
        raise ValueError(f"need 0 < reference < floor, got {reference} and {floor}")
    return np.log(floor / cost) / np.log(floor / reference)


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


def episode_metrics(trajectory: Trajectory, index: int, config: EnvConfig) -> dict[str, float]:
    """The raw metrics of platoon `index` of a recorded batch (keys
    [`METRICS`][platoon_env.scoring.METRICS]) under the env settings `config`.

    IAE, ISE, energy and peak input are averaged over the platoon's followers; settling time,
    overshoot and the string-stability ratio are the worst follower's (a platoon has settled
    when its last follower has). `tracking_iae`, `effort_cost` and `cost` are completed to the
    horizon for a run that diverged (error at the divergence bound, input at `u_max`); the
    other integrals cover the time until its end. `return` sums the env's rewards over
    followers and periods; `saturation` is the share of follower periods (until the end) with
    the applied input at `u_max` (the commanded one at or beyond it).
    """
    bound, u_max, w_u = config.divergence_bound, config.u_max, config.effort_weight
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
        effort = float(completed_effort(0.0, 0.0, horizon, u_max, w_u))
        return dict.fromkeys(METRICS, float("nan")) | {
            "tracking_iae": iae,
            "return": float(trajectory.rewards[index, :, :n].sum()),
            "diverged": 1.0,
            "end_time": 0.0,
            "effort_cost": effort,
            "cost": iae + effort,
        }
    m = compute_metrics(time, states, inputs, graph=graph, sync_error=sync)
    end_time = float(time[-1])
    summary = follower_summary(m)
    iae = float(completed_tracking_iae(tracking_iae(time, states), end_time, horizon, bound))
    effort = float(completed_effort(summary["energy"], end_time, horizon, u_max, w_u))
    return {
        **summary,
        "tracking_iae": iae,
        "return": float(trajectory.rewards[index, :end, :n].sum()),
        "diverged": float(end < trajectory.horizon_steps),
        "end_time": end_time,
        "effort_cost": effort,
        "cost": iae + effort,
        "saturation": float(np.mean(np.abs(inputs) >= u_max * (1 - 1e-12))),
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
"""The registry name of the policy every benchmark runs first: under the `mrac-ratio` rule (v0)
its tracking IAE normalizes every score (it scores 1 by definition); under `log-cost` (v1) it
is scored like any policy and is the baseline of the probability of improvement."""


def seed_scores(
    suite: Suite,
    task: str,
    metrics: Mapping[str, np.ndarray],
    reference: Mapping[str, np.ndarray] | None,
) -> np.ndarray:
    """The score of each seed of one policy's episodes on one task of a suite, by the suite's
    rule: the one place where a suite's score rule lives.

    `metrics` maps [`METRICS`][platoon_env.scoring.METRICS] keys to arrays over seeds. Under
    the `mrac-ratio` rule (v0), `reference` holds those of the reference policy
    ([`REFERENCE_POLICY`][platoon_env.scoring.REFERENCE_POLICY]) on the same seeds (`None`:
    the policy is the reference); the `log-cost` rule (v1) ignores it.
    """
    if suite.score_rule == "log-cost":
        constants = suite.score_constants[task]
        return log_cost_score(metrics["cost"], constants.floor, constants.reference)
    if reference is None:
        return np.ones(np.shape(metrics["tracking_iae"]))
    return normalized_score(
        reference["tracking_iae"],
        metrics["tracking_iae"],
        np.asarray(metrics["diverged"]) > 0,
        cap=suite.score_cap,
    )
