"""How far a policy's benchmark rows move between processes, thread counts and rounding.

[`policy_rows`][baselines.benchmark.reproducibility.policy_rows] gives the rows (every metric
and the score) of policies on every task of a suite for some seeds,
[`largest_differences`][baselines.benchmark.reproducibility.largest_differences] the largest
relative difference per metric between two sets of rows. `scripts/reproducibility.py` records
and compares them; `tests/test_reproducibility.py` checks a shipped agent's recorded rows at
the tolerance stated in `docs/benchmark.md`.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from baselines import make_policy
from baselines.benchmark.runner import evaluate_task
from baselines.policy import PlatoonPolicy
from platoon_env.scoring import METRICS, seed_scores
from platoon_env.suite import Suite

ROW_KEYS = ("score", *METRICS)
"""The keys of a row."""


class RoundingNoise(PlatoonPolicy):
    """`policy` with its actions multiplied by `1 + eps z`, `z` uniform in `[-1, 1]`: a stand-in
    for another machine's rounding (`eps` of order float32's 6e-8)."""

    def __init__(self, policy: PlatoonPolicy, eps: float, seed: int = 0):
        self.policy, self.eps = policy, float(eps)
        self.rng = np.random.default_rng(seed)
        self.decision_period = getattr(policy, "decision_period", 1)
        self.privileged = policy.privileged

    def reset_platoons(self, *args: Any, **kwargs: Any) -> None:
        self.policy.reset_platoons(*args, **kwargs)

    def act(self, observations: np.ndarray) -> np.ndarray:
        actions = np.asarray(self.policy.act(observations), dtype=np.float64)
        noise = self.rng.uniform(-1.0, 1.0, size=actions.shape)
        return (actions * (1.0 + self.eps * noise)).astype(np.float32)


def policy_rows(
    names: Sequence[str], suite: Suite, seeds: Sequence[int], eps: float = 0.0
) -> dict[str, dict[str, dict[str, list[float]]]]:
    """`rows[policy][task][key]`: a list over `seeds` for every key of
    [`ROW_KEYS`][baselines.benchmark.reproducibility.ROW_KEYS] (`eps > 0`: actions with
    [`RoundingNoise`][baselines.benchmark.reproducibility.RoundingNoise])."""
    rows: dict[str, dict[str, dict[str, list[float]]]] = {}
    for name in names:
        rows[name] = {}
        for task in suite.task_names:
            policy = make_policy(name)
            if eps > 0:
                policy = RoundingNoise(policy, eps)
            cell = evaluate_task(policy, suite, task, list(seeds))
            scores = seed_scores(suite, task, cell, None)
            rows[name][task] = {"score": scores.tolist()} | {
                key: cell[key].tolist() for key in METRICS
            }
    return rows


def largest_differences(a: dict, b: dict) -> dict[str, dict[str, float]]:
    """Per policy and key, the largest `|x - y| / max(|x|, |y|)` over tasks and seeds (0 where
    both are equal, NaN included; inf where one is NaN and the other not)."""
    out: dict[str, dict[str, float]] = {}
    for name in a:
        out[name] = {}
        for key in ROW_KEYS:
            x = np.array([a[name][t][key] for t in a[name]], dtype=np.float64)
            y = np.array([b[name][t][key] for t in a[name]], dtype=np.float64)
            same = (x == y) | (np.isnan(x) & np.isnan(y))
            scale = np.maximum(np.abs(x), np.abs(y))
            with np.errstate(all="ignore"):
                rel = np.where(same, 0.0, np.abs(x - y) / scale)
            out[name][key] = float(np.nan_to_num(rel, nan=np.inf).max())
    return out
