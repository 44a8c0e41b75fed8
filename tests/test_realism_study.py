"""``scripts/realism_study.py`` end to end on a tiny budget: its outputs, its level-0 rows
against a direct run of the env, and the effect options it passes being the env's own."""

from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from baselines import make_policy
from platoon_env import platoon_v0
from platoon_env.effects import EFFECTS
from platoon_env.metrics import final_error
from platoon_env.recording import record_batch

ROOT = Path(__file__).resolve().parents[1]
SEEDS, HORIZON = 2, 6.0
LEVELS = {"delay": 2.0, "noise": 0.05, "lag": 0.1}


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    out = tmp_path_factory.mktemp("realism")
    proc = subprocess.run(
        [sys.executable, "scripts/realism_study.py", "--n-seeds", str(SEEDS),
         "--horizon", str(HORIZON), "--controllers", "mrac", "oracle",
         "--delays", "2", "--noises", "0.05", "--lags", "0.1", "--output-dir", str(out)],
        cwd=ROOT, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    with (out / "table.csv").open() as f:
        table = list(csv.DictReader(f))
    with (out / "runs.csv").open() as f:
        runs = list(csv.DictReader(f))
    return out, table, runs, proc.stdout


def _row(table, effect, controller, scenario):
    (row,) = [
        r for r in table
        if (r["effect"], r["controller"], r["scenario"]) == (effect, controller, scenario)
    ]  # fmt: skip
    return row


def test_writes_every_output_with_one_row_per_cell(study):
    out, table, runs, stdout = study
    for name in ("table.md", "table.csv", "runs.csv", "realism.png"):
        assert (out / name).stat().st_size > 0, name
    # (level 0 + one level per effect) x 2 controllers x (paper, random)
    assert len(table) == 4 * 2 * 2
    for r in table:
        paper_episodes = SEEDS if r["effect"] == "noise" else 1  # paper draws only the noise
        expected = paper_episodes if r["scenario"] == "paper" else SEEDS
        assert int(r["episodes"]) == expected, r
        assert 0.0 <= float(r["synchronized"]) <= float(r["within_loose"]) <= 1.0
    assert len(runs) == sum(int(r["episodes"]) for r in table)
    text = (out / "table.md").read_text()
    assert text.count("\n| ") == len(table) + 1 and "episodes in" in stdout


def test_effect_options_are_the_envs_and_take_effect(study):
    _, table, _, _ = study
    fields = set(EFFECTS)
    for effect, level in LEVELS.items():
        row = _row(table, effect, "mrac", "paper")
        option = row["option"]
        assert option in fields and float(row["level"]) == level
        value = int(level) if effect == "delay" else level  # comm_delay takes whole periods
        env = platoon_v0.parallel_env(scenario="paper", **{option: value})
        expected = (level, level) if effect == "noise" else value  # one std sets both
        assert env.scenario.effect_keywords()[option] == expected and env.scenario.realistic
        assert float(row["final_error_median"]) != float(
            _row(table, "none", "mrac", "paper")["final_error_median"]
        ), effect  # the effect changed the run


@pytest.mark.parametrize("scenario", ["paper", "random"])
def test_level_zero_rows_equal_a_direct_run(study, scenario):
    _, table, runs, _ = study
    row = _row(table, "none", "mrac", scenario)
    seeds = list(range(SEEDS)) if scenario == "random" else [0]
    env = platoon_v0.vector_env(
        len(seeds), scenario=scenario, autoreset_mode="NextStep", horizon=HORIZON
    )
    policy_seeds = seeds if scenario == "random" else [0]
    tr = record_batch(env, make_policy("mrac"), seeds, policy_seed=policy_seeds)
    assert not tr.diverged.any()
    final = final_error(tr.time, tr.tracking_error, 5.0).max(axis=-1)
    peak = np.abs(tr.commanded).max(axis=(1, 2))
    assert float(row["final_error_median"]) == float(np.median(final))
    assert float(row["final_error_worst"]) == float(final.max())
    assert float(row["peak_input_median"]) == float(np.median(peak))
    assert float(row["synchronized"]) == float(np.mean(final < 2e-2))
    assert float(row["diverged"]) == 0.0
    episodes = [
        r for r in runs
        if (r["effect"], r["controller"], r["scenario"]) == ("none", "mrac", scenario)
    ]  # fmt: skip
    assert [float(r["final_error"]) for r in episodes] == final.tolist()
