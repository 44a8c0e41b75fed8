"""Learning curves scored with the suite's rule (`baselines.benchmark.learning`): a real tiny run
on PlatoonSuite-v1's training mixture, its checkpoints picked by fraction and scored, the
sample-efficiency IQM against rliable's own aggregate, the plateau rule, the validation seeds."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from baselines.benchmark.learning import (
    VALIDATION_SEEDS,
    check_validation_seeds,
    curves_from_rows,
    evaluate_point,
    plateau,
    reference_runs,
    run_points,
    sample_efficiency,
)
from platoon_env.suite import EVAL_SEED_BASE, TRAINING_BLOCK, get_suite, training_seeds

ROOT = Path(__file__).resolve().parent.parent
pytest.importorskip("stable_baselines3")


def test_v1_training_mixture_keeps_each_task_scenario():
    """v1 trains on three base scenarios (constant, stop-and-go and smooth-drive references):
    each part of the SB3 mixture runs its own task's scenario and overrides."""
    from baselines.rl.sb3_adapter import make_vec_env
    from baselines.rl.training import Args, training_options

    suite = get_suite("PlatoonSuite-v1")
    options, mixture = training_options(Args(suite=suite.name))
    vec = make_vec_env(options, len(mixture), None, mixture)
    for task, part in zip(suite.training, vec.backend.parts):
        env = getattr(part, "env", part)
        assert env.scenario == suite.scenario(task), task.name


def _rows(scores: np.ndarray, algo: str = "a") -> list[dict]:
    """Curve rows of a `(runs, tasks, points)` array, two seeds per cell with the given mean."""
    fractions = [0.2, 0.4, 0.6, 0.8, 1.0][: scores.shape[2]]
    rows = []
    for i in range(scores.shape[0]):
        for j in range(scores.shape[1]):
            for k, f in enumerate(fractions):
                for d in (-0.1, 0.1):
                    rows.append({"algo": algo, "run": i + 1, "agent_steps": 1000 * (k + 1),
                                 "fraction": f, "task": f"t{j}", "seed": 0, "cost": 1.0,
                                 "score": scores[i, j, k] + d, "diverged": 0.0})  # fmt: skip
    return rows


def test_sample_efficiency_is_rliables_iqm_of_the_seed_means():
    from rliable import metrics as rlm

    rng = np.random.default_rng(0)
    scores = rng.uniform(0, 2, size=(5, 4, 5))
    curves = curves_from_rows(_rows(scores))
    np.testing.assert_allclose(curves.scores["a"], scores)
    iqm, ci = sample_efficiency(curves, reps=200, seed=1)["a"]
    expected = [rlm.aggregate_iqm(scores[..., k]) for k in range(5)]
    np.testing.assert_allclose(iqm, expected)
    assert ci.shape == (2, 5) and np.all(ci[0] <= iqm + 1e-12) and np.all(iqm <= ci[1] + 1e-12)
    with pytest.raises(ValueError, match="no rows at"):
        curves_from_rows(_rows(scores)[2:])  # run 1 lacks a (point, task)


def test_plateau_is_the_relative_gain_over_the_last_fifth():
    fractions = [0.2, 0.4, 0.6, 0.8, 1.0]
    assert plateau(np.array([0.1, 0.5, 0.8, 1.0, 1.04]), fractions) == pytest.approx((0.04, True))
    gain, flat = plateau(np.array([0.1, 0.5, 0.8, 1.0, 1.06]), fractions)
    assert gain == pytest.approx(0.06) and not flat
    assert plateau(np.array([0.1, 0.5, 0.8, 1.0, 0.7]), fractions)[1]  # worse at the end: flat
    with pytest.raises(ValueError, match=r"0\.8 and 1\.0"):
        plateau(np.array([0.1, 0.2]), [0.5, 1.0])


def test_validation_seeds_never_meet_training_or_evaluation_seeds():
    check_validation_seeds(VALIDATION_SEEDS)
    assert max(VALIDATION_SEEDS) < EVAL_SEED_BASE
    reference_blocks = {s // TRAINING_BLOCK for r in range(1, 6) for s in training_seeds(r, 64)}
    assert not reference_blocks & {s // TRAINING_BLOCK for s in VALIDATION_SEEDS}
    for bad in ([], [10000], [EVAL_SEED_BASE], [EVAL_SEED_BASE - TRAINING_BLOCK - 1]):
        with pytest.raises(ValueError, match="validation seeds"):
            check_validation_seeds(bad)


def test_a_tiny_v1_run_gives_curve_points_scored_by_the_suite(tmp_path):
    proc = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "train.py"), "--suite", "PlatoonSuite-v1",
         "--algo", "ppo", "--n-platoons", "6", "--n-steps", "16", "--batch-size", "64",
         "--total-timesteps", "2400", "--checkpoint-freq", "600", "--eval-freq", "0",
         "--env.action-repeat", "5", "--no-progress-bar", "--output-dir", str(tmp_path),
         "--run-name", "ppo-1"],
        cwd=tmp_path, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert set(reference_runs(tmp_path)) == {"ppo"}
    points = run_points(tmp_path / "ppo-1", "ppo", 1)
    assert [p.fraction for p in points] == [0.2, 0.4, 0.6, 0.8, 1.0]
    steps = [p.agent_steps for p in points]
    assert steps == sorted(steps) and points[-1].path == tmp_path / "ppo-1"
    for p in points[:-1]:  # the checkpoint nearest to its fraction of the budget
        assert abs(p.agent_steps - p.fraction * 2400) <= 600 / 2 + 6 * 6 * 16
    suite = get_suite("PlatoonSuite-v1")
    rows = evaluate_point(points[0], suite, ["paper-drawn"], VALIDATION_SEEDS[:2])
    assert [r["seed"] for r in rows] == list(VALIDATION_SEEDS[:2])
    from platoon_env.scoring import log_cost_score

    constants = suite.score_constants["paper-drawn"]
    for r in rows:
        assert r["score"] == pytest.approx(
            float(log_cost_score(np.array([r["cost"]]), constants.floor, constants.reference)[0])
        )
    with pytest.raises(ValueError, match="validation seeds"):
        evaluate_point(points[0], suite, ["paper-drawn"], list(suite.eval_seeds[:1]))
