"""The controller laws as `docs/model.md` states them, checked against the code.

One sampled-data step of the MRAC (`baselines.mrac.MRACPolicy`) is recomputed here from the
formulas of the model page, the observation's named parts and the gains before the step: every
adaptive law (with the paper's errata corrected: regressors `x_j` and `u_j`, the NN laws' `+`
sign, `sigma'` and the output weights `v_i` in the `W` law, the aggregated error `e_i`, one
input estimator per link) and the control law (no `1/d_i` on the NN term). Also: the paper's
Table I plant, open-loop unstable followers and a stable leader, and the docs page itself (it
exists, is in the site's navigation, and every test it names exists).
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import numpy as np
import pytest
from mrac_laws import expected_step, stacked

from baselines.mrac import PAPER_GAINS, MRACConfig, MRACPolicy
from platoon_env import EnvConfig, platoon_v0
from platoon_env.scenarios import PAPER_COEFFICIENTS
from platoon_env.scoring import completed_tracking_iae, normalized_score

ROOT = Path(__file__).resolve().parents[1]
MODEL_PAGE = ROOT / "docs" / "model.md"


@pytest.mark.parametrize("scenario", ["paper", "paper-estimation", "paper-dag", "paper-comm-loss"])
@pytest.mark.parametrize("normalized", [False, True])
def test_one_step_is_the_documented_laws(scenario, normalized):
    """After a few periods (gains away from zero), one more step of the policy equals the
    laws of the model page applied to that step's observation."""
    env = platoon_v0.parallel_env(scenario=scenario)
    config = MRACConfig(gamma=0.5, normalized=normalized)
    policy = MRACPolicy(config, seed=0)
    obs, _ = env.reset(seed=0)
    policy.reset(env, seed=0)
    for _ in range(30):
        obs, *_ = env.step(dict(zip(env.agents, policy.act(stacked(env, obs)[None])[0])))
    before = {k: v[0] for k, v in policy.gains().items()}
    parts = {k: v.astype(np.float64) for k, v in env.split_observation(stacked(env, obs)).items()}
    want, u = expected_step(env, parts, before, config)
    policy.act(stacked(env, obs)[None])
    got = {k: v[0] for k, v in policy.gains().items()}
    for name in want:
        assert not np.allclose(got[name], before[name]) or name == "uhat", name  # it moved
        np.testing.assert_allclose(got[name], want[name], rtol=1e-9, atol=1e-12, err_msg=name)
    np.testing.assert_allclose(policy.input()[0], u, rtol=1e-9, atol=1e-9)


def test_table_i_followers_are_open_loop_unstable_and_the_leader_stable():
    env = platoon_v0.parallel_env(scenario="paper")
    env.reset(seed=0)
    plant = env.plant
    for i in range(7):
        a = np.array([[0.0, 1.0], [plant.a1[i], plant.a2[i]]])
        largest = np.linalg.eigvals(a).real.max()
        assert (largest < 0) if i == 0 else (largest > 0), (i, largest)


def test_documented_defaults():
    """The assumptions table: uncertainty coefficients, NN, gains, input bound, horizon."""
    assert PAPER_COEFFICIENTS == (
        (0.5, 0.3), (-0.4, 0.5), (0.3, -0.4), (-0.5, 0.2), (0.4, -0.3), (-0.3, 0.4)
    )  # fmt: skip
    env = platoon_v0.parallel_env(scenario="paper")
    env.reset(seed=0)
    np.testing.assert_array_equal(env.plant.coefficients[1:], PAPER_COEFFICIENTS)
    config = MRACConfig()
    assert (config.hidden, config.slope, config.init_scale) == (5, 1.0, 0.3)
    assert (config.gamma, config.q, config.normalized) == (0.5, (100.0, 1.0), True)
    assert (PAPER_GAINS.gamma, PAPER_GAINS.normalized) == (10.0, False)
    cfg = EnvConfig()
    assert (cfg.control_period, cfg.horizon, cfg.u_max, cfg.substeps) == (0.01, 40.0, 50.0, 1)


def test_a_diverged_mrac_run_is_completed_at_the_bound_and_caps_survivors():
    """The MRAC diverging at 2 s of 40 (IAE 3 so far, bound 50) counts 3 + 50 * 38; against it
    surviving policies with IAEs of 5 and 150 both score the cap, 10 (a flaw of v0)."""
    mrac = completed_tracking_iae(np.array([3.0]), np.array([2.0]), horizon=40.0, bound=50.0)
    assert mrac[0] == 3.0 + 50.0 * 38.0
    assert completed_tracking_iae(np.array([3.0]), np.array([40.0]), 40.0, 50.0)[0] == 3.0
    scores = normalized_score(np.repeat(mrac, 2), np.array([5.0, 150.0]), np.zeros(2, bool), 10)
    np.testing.assert_array_equal(scores, [10.0, 10.0])


def _test_names(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    return {n.name for n in ast.walk(tree) if isinstance(n, ast.FunctionDef)}


def test_the_model_page_is_in_the_site_and_names_only_tests_that_exist():
    text = MODEL_PAGE.read_text()
    assert "model.md" in (ROOT / "mkdocs.yml").read_text()
    cited = re.findall(r"`(tests/test_\w+\.py)::(test_\w+)`", text)
    assert len(cited) >= 30, len(cited)
    for path, name in cited:
        assert name in _test_names(ROOT / path), f"{path}::{name}"
    for heading in ("The plant", "The controller", "Errata", "Assumptions", "Realism",
                    "benchmark score"):  # fmt: skip
        assert heading.lower() in text.lower(), heading
