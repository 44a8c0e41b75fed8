"""Aggregate scores over runs and tasks with `rliable` (Agarwal et al. 2021).

Per run and task the score is the mean over the seeds; `rliable` aggregates each algorithm's
`(runs, tasks)` matrix over all tasks and over each tier's tasks (in-distribution,
generalization, robustness): the IQM (interquartile mean), the mean, the median and the
optimality gap (to 1, the reference), each with a 95 % stratified-bootstrap confidence
interval, and the probability of improvement over the MRAC over all tasks, per tier and per
task. One bootstrap serves the aggregates
and per-task IQMs, one the probabilities of improvement. `rliable` is imported when called.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any

import numpy as np

from baselines.benchmark.results import Results
from platoon_env.scoring import REFERENCE_POLICY
from platoon_env.suite import TIERS

AGGREGATES = ("IQM", "Mean", "Median", "Optimality Gap")
"""The aggregate metrics of every algorithm, in table order."""


def aggregate(results: Results, reps: int, seed: int) -> dict[str, Any]:
    """Point estimates and 95 % stratified-bootstrap intervals of IQM, mean and optimality gap
    per algorithm, per-task IQM, and the probability of improvement over the reference (per
    task and over all), all from `rliable`; reproducible for a `seed`.

    `results` must have every episode
    ([`Results.complete`][baselines.benchmark.results.Results.complete] gives the part that
    has).
    """
    check_reps(reps)
    with global_numpy_seed(seed):
        out = _aggregate(results, reps)
    out["reps"] = reps
    return out


def check_reps(reps: int) -> None:
    """`ValueError` unless `reps` (bootstrap resamples) is an int >= 1."""
    if isinstance(reps, bool) or not isinstance(reps, int) or reps < 1:
        raise ValueError(f"reps must be an int >= 1, got {reps!r}")


@contextlib.contextmanager
def global_numpy_seed(seed: int) -> Iterator[None]:
    """Seed numpy's global generator for the block, then restore it: rliable 1.2's stratified
    bootstrap draws its resamples from `np.random.choice` and ignores `random_state`, so
    without this the intervals would change from run to run."""
    state = np.random.get_state()  # noqa: NPY002 (the global generator is what rliable uses)
    np.random.seed(seed)  # noqa: NPY002
    try:
        yield
    finally:
        np.random.set_state(state)  # noqa: NPY002


def task_improvement(scores_x: np.ndarray, scores_y: np.ndarray) -> np.ndarray:
    """Per task `m`, `P(X_m > Y_m) + P(X_m = Y_m) / 2` over the runs of `X` and `Y` (shapes
    `(runs_x, tasks)` and `(runs_y, tasks)`): the terms that `rliable`'s
    `probability_of_improvement` averages, equal to them bitwise (tested), 0.5 where the two
    columns are equal as `rliable` has it.

    `rliable` computes each term with a Mann-Whitney U test (`scipy.stats.mannwhitneyu`, about
    2.7 ms per call here), 85 % of a v1 table's bootstrap; this counts the pairs at once. Both
    give the count of wins plus half the ties over `runs_x * runs_y`, an exact multiple of 0.5
    before the one division."""
    x, y = np.asarray(scores_x, dtype=float), np.asarray(scores_y, dtype=float)
    wins = (x[:, None, :] > y[None, :, :]).sum(axis=(0, 1))
    ties = (x[:, None, :] == y[None, :, :]).sum(axis=(0, 1))
    probability = (wins + 0.5 * ties) / (x.shape[0] * y.shape[0])
    if x.shape == y.shape:
        probability[(x == y).all(axis=0)] = 0.5
    if np.isnan(x).any() or np.isnan(y).any():
        probability[np.isnan(x).any(axis=0) | np.isnan(y).any(axis=0)] = np.nan
    return probability


def tier_tasks(results: Results) -> dict[str, list[str]]:
    """`all` and every tier ([`TIERS`][platoon_env.suite.TIERS]) with a task in `results`, to
    their task names (in task order)."""
    tiers = {"all": list(results.tasks)}
    for tier in TIERS:
        names = [t for t in results.tasks if results.suite.task(t).kind == tier]
        if names:
            tiers[tier] = names
    return tiers


def _aggregate(results: Results, reps: int) -> dict[str, Any]:
    from rliable import library as rly
    from rliable import metrics as rlm

    scores = {label: results.score_matrix(label) for label in results.groups}
    tasks = results.tasks
    tiers = tier_tasks(results)
    columns = {tier: [tasks.index(t) for t in names] for tier, names in tiers.items()}

    # One bootstrap per quantity family: every estimate of an algorithm comes from the same
    # resamples (runs resampled within each task: a per-task column's resamples are distributed
    # as those of a bootstrap of that task alone, a tier's as those of a bootstrap of its tasks).
    def aggregates(x: np.ndarray) -> np.ndarray:
        out = []
        for cols in columns.values():
            y = x[:, cols]
            out += [
                rlm.aggregate_iqm(y),
                rlm.aggregate_mean(y),
                rlm.aggregate_median(y),
                rlm.aggregate_optimality_gap(y),
            ]
        return np.array(out + [rlm.aggregate_iqm(x[:, [j]]) for j in range(len(tasks))])

    def improvement(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        task_probability = task_improvement(x, y)  # rliable's per-task terms, bitwise
        per_tier = [np.mean(list(task_probability[c])) for c in columns.values()]
        return np.array(per_tier + list(task_probability))

    point, interval = rly.get_interval_estimates(scores, aggregates, reps=reps)

    def estimate(label: str, k: int) -> tuple[float, list[float]]:
        return float(point[label][k]), interval[label][:, k].tolist()

    n = len(AGGREGATES)
    by_tier = {
        tier: {
            label: {name: estimate(label, t * n + i) for i, name in enumerate(AGGREGATES)}
            for label in scores
        }
        for t, tier in enumerate(tiers)
    }
    first_task = n * len(tiers)
    per_task = {
        task: {label: estimate(label, first_task + j) for label in scores}
        for j, task in enumerate(tasks)
    }
    reference = scores[REFERENCE_POLICY]
    pairs = {label: (x, reference) for label, x in scores.items() if label != REFERENCE_POLICY}
    poi_point, poi_interval = (
        rly.get_interval_estimates(pairs, improvement, reps=reps) if pairs else ({}, {})
    )
    keys = [*tiers, *tasks]  # "all", the tiers, the tasks (no task is named like a tier)
    probability = {
        label: {
            name: (float(poi_point[label][k]), poi_interval[label][:, k].tolist())
            for k, name in enumerate(keys)
        }
        for label in pairs
    }
    return {
        "scores": scores,
        "aggregates": by_tier["all"],
        "tiers": by_tier,
        "tier_tasks": tiers,
        "per_task_iqm": per_task,
        "probability_of_improvement": probability,
    }
