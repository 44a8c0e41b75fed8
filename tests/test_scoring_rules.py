"""The score rules of `platoon_env.scoring` on hand-made numbers (fast): the cost completion and
the log-cost score in float64 whatever the input dtype, the bounds of a task's constants, and
`seed_scores` dispatching each suite's rule (written for the survivors of a mutation sample)."""

from __future__ import annotations

import numpy as np
import pytest

from platoon_env.scoring import (
    completed_effort,
    completed_tracking_iae,
    log_cost_score,
    normalized_score,
    seed_scores,
)
from platoon_env.suite import get_suite


@pytest.mark.parametrize("dtype", [np.float32, np.int64])
def test_costs_and_scores_are_float64_whatever_the_input(dtype):
    iae = completed_tracking_iae(np.array([3, 7], dtype=dtype), np.array([40, 10], dtype=dtype),
                                 40.0, 50.0)  # fmt: skip
    assert iae.dtype == np.float64 and iae.tolist() == [3.0, 7.0 + 50.0 * 30.0]
    effort = completed_effort(np.array([2, 4], dtype=dtype), np.array([40, 20], dtype=dtype),
                              40.0, 50.0, 1e-3)  # fmt: skip
    assert effort.dtype == np.float64
    np.testing.assert_allclose(effort, [2e-3, 1e-3 * (4 + 2500 * 20)], rtol=1e-15)
    score = log_cost_score(np.array([21, 2100], dtype=dtype), 2100.0, 21.0)
    assert score.dtype == np.float64 and score.tolist() == [1.0, 0.0]
    ratio = normalized_score(np.array([2, 2], dtype=dtype), np.array([1, 4], dtype=dtype),
                             np.array([False, False]))  # fmt: skip
    assert ratio.dtype == np.float64 and ratio.tolist() == [2.0, 0.5]


def test_log_cost_constants_must_leave_a_scale():
    for reference, floor in ((2100.0, 2100.0), (0.0, 2100.0), (3000.0, 2100.0), (-1.0, 2100.0)):
        with pytest.raises(ValueError, match="0 < reference < floor"):
            log_cost_score(np.array([10.0]), floor, reference)


def test_seed_scores_apply_each_suites_rule():
    v0, v1 = get_suite("PlatoonSuite-v0"), get_suite("PlatoonSuite-v1")
    cell = {
        "tracking_iae": np.array([2.0, 8.0]),
        "diverged": np.array([0.0, 1.0]),
        "cost": np.array([4.0, 2000.0]),
    }
    mrac = {"tracking_iae": np.array([4.0, 4.0]), "diverged": np.array([0.0, 0.0])}
    # v0: the reference's IAE over the policy's, 0 where the policy diverged; the MRAC itself 1
    assert seed_scores(v0, "paper", cell, mrac).tolist() == [2.0, 0.0]
    assert seed_scores(v0, "paper", cell, None).tolist() == [1.0, 1.0]
    # v1: the frozen constants of the task, whatever reference is given
    constants = v1.score_constants["random"]
    expected = log_cost_score(cell["cost"], constants.floor, constants.reference)
    np.testing.assert_array_equal(seed_scores(v1, "random", cell, None), expected)
    np.testing.assert_array_equal(seed_scores(v1, "random", cell, mrac), expected)


def test_episode_metrics_of_an_episode_that_diverges_at_once_and_of_one_that_lasts():
    """An episode that leaves the bound in its first period costs nearly the floor (completed:
    the error at the bound, the input at `u_max` to the horizon); one that lasts the horizon did not
    diverge, ends at the horizon and has a saturation share in [0, 1]."""
    from baselines import make_policy
    from baselines.policy import PlatoonPolicy
    from platoon_env.recording import record_batch
    from platoon_env.scoring import METRICS, episode_metrics, floor_cost
    from platoon_env.vector_env import PlatoonVectorEnv

    class FullThrottle(PlatoonPolicy):
        def act(self, obs):
            return np.ones((*obs.shape[:-1], 1), dtype=np.float32)

    for bound, u_max, policy, diverges in (
        (1.5, 1000.0, FullThrottle(), True),
        (50.0, 50.0, make_policy("mrac"), False),
    ):
        env = PlatoonVectorEnv(2, autoreset_mode="NextStep", scenario="paper", horizon=0.5,
                               divergence_bound=bound, u_max=u_max)  # fmt: skip
        trajectory = record_batch(env, policy, [3, 4])
        for k in range(2):
            m = episode_metrics(trajectory, k, env.config)
            assert set(m) == set(METRICS)
            if diverges:
                period = env.config.control_period  # it leaves the bound in its first period
                assert m["diverged"] == 1.0 and m["end_time"] == pytest.approx(period)
                assert m["tracking_iae"] >= bound * (0.5 - period)  # completed at the bound
                assert m["saturation"] == 1.0  # the input at u_max all along
                assert m["cost"] == pytest.approx(floor_cost(env.config), rel=0.01)
                assert np.isfinite(m["return"]) and m["return"] < 0
            else:
                assert m["diverged"] == 0.0 and m["end_time"] == pytest.approx(0.5)
                assert 0.0 <= m["saturation"] <= 1.0
                assert m["cost"] == pytest.approx(m["tracking_iae"] + m["effort_cost"])
