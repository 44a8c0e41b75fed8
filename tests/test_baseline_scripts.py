"""Smoke tests of the baseline scripts: the real scripts with small budgets; outputs hold numbers.

The full 40 s reproduction runs once here: both of its runs must synchronize (max |x_i - x_0|
over the last 5 s below 1e-2) and the literal Theorem-1 run must blow up.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def run_script(name: str, *args: str, timeout: float = 300) -> str:
    proc = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / name), *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc.stdout


def _finite(values) -> bool:
    return all(isinstance(v, (int, float)) and math.isfinite(v) for v in values)


@pytest.mark.parametrize("horizon", [40.0, 6.0])
def test_reproduce_paper(tmp_path, horizon):
    out = run_script("reproduce_paper.py", "--output-dir", str(tmp_path), "--horizon", str(horizon))
    for png in ("fig2.png", "fig3.png", "fig2_literal_blowup.png"):
        assert (tmp_path / png).stat().st_size > 10_000
    res = json.loads((tmp_path / "reproduction.json").read_text())
    for fig in ("fig2", "fig3"):
        table = res["runs"][fig]["table"]
        assert len(table["max_error_last_window"]) == 6
        for name, column in table.items():  # a short run may not settle: inf, never NaN
            assert _finite(column) or (name == "settling_time" and not any(map(math.isnan, column)))
        assert res["runs"][fig]["solver_success"]
    literal = res["runs"]["fig2_literal"]
    assert literal["blew_up"] and 0 < literal["blowup_time"] < 2e-3
    assert "synchronized: True" in out or horizon < 40
    if horizon == 40.0:  # the paper's horizon: both runs synchronize
        assert res["runs"]["fig2"]["synchronized"] and res["runs"]["fig3"]["synchronized"]
        assert max(res["runs"]["fig2"]["table"]["max_error_last_window"]) < 1e-2
        assert max(res["runs"]["fig3"]["table"]["max_error_last_window"]) < 1e-2


def test_rollout_defaults(tmp_path):
    out = run_script("rollout.py", "--output-dir", str(tmp_path), "--horizon", "3")
    assert "follower 6" in out and "tracking_iae" in out
    res = json.loads((tmp_path / "rollout_paper_mrac_seed0_horizon=3.0.json").read_text())
    assert res["policy"] == "mrac" and res["scenario"] == "paper" and not res["diverged"]
    assert len(res["metrics"]["tracking_iae"]) == 6 and _finite(res["metrics"]["tracking_iae"])
    assert (tmp_path / "rollout_paper_mrac_seed0_horizon=3.0.png").stat().st_size > 10_000


def test_rollout_with_overrides(tmp_path):
    run_script(
        "rollout.py",
        "--output-dir",
        str(tmp_path),
        "--scenario",
        "random",
        "--policy",
        "oracle",
        "--seed",
        "2",
        "--horizon",
        "2",
        "--env",
        "control_period=0.005",
        "uncertainty=none",
        "--no-plot",
    )
    stem = "rollout_random_oracle_seed2_control_period=0.005_horizon=2.0_uncertainty=none"
    res = json.loads((tmp_path / f"{stem}.json").read_text())
    assert res["control_period"] == 0.005
    assert _finite(res["metrics"]["control_energy"])


def test_baseline_checks_short(tmp_path):
    out = run_script(
        "baseline_checks.py",
        "--output-dir",
        str(tmp_path),
        "--checks",
        "paper",
        "random",
        "ranking",
        "consistency",
        "timing",
        "--seeds",
        "3",
        "--horizon",
        "6",
        "--consistency-horizon",
        "2",
        "--timing-steps",
        "100",
    )
    assert "ranking (best first)" in out
    res = json.loads((tmp_path / "baseline_checks.json").read_text())
    for mode in res["random"].values():
        if isinstance(mode, dict):
            assert 0.0 <= mode["synchronized_fraction"] <= 1.0 and mode["seeds"] == 3
    assert sorted(res["ranking"]["order"]) == ["mrac", "nominal", "oracle", "zero"]
    for row in res["consistency"]["paper"]["rows"]:
        assert _finite(row.values())
    for timing in (v for v in res["timing"].values() if isinstance(v, dict)):
        assert timing["act_us"] > 0 and timing["env_step_us"] > 0
