"""The shipped agents (agents/<name>/): complete, small, loadable by name, and reproducing their
rows of the benchmark table.

``agents/<name>/eval.json`` holds the per-episode metrics scripts/evaluate.py measured for the
agent (the README table). Re-running two of those episodes must give the same numbers up to
floating-point noise: the evaluation is deterministic (fixed seeds, deterministic actions,
policy on CPU), so the only differences come from the summation order of BLAS/torch kernels on
another CPU or library build, relative 1e-7 per operation; the closed loop of a converged agent is
stable, so such differences do not grow over the episode. ``rtol = 1e-3`` leaves a wide margin
over that and is still far below the spread between seeds and between agents (tens of per cent).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from baselines.rl.cards import AGENTS_DIR, CARD_FILE, FORMAT, WEIGHTS_FILE, manifest, shipped_agents

METADATA_FILE = CARD_FILE
EXPECTED = ("ppo-paper", "sac-paper", "residual-ppo-paper", "ppo-random", "sac-random")
RTOL = 1e-3


def test_the_expected_agents_are_shipped():
    assert set(EXPECTED) <= set(shipped_agents())


@pytest.mark.parametrize("name", EXPECTED)
def test_agent_files_are_complete_small_and_safe(name):
    directory = AGENTS_DIR / name
    for file in (WEIGHTS_FILE, METADATA_FILE, "agent.md", "eval.json"):
        path = directory / file
        assert path.is_file(), path
        assert path.stat().st_size < 2_000_000, f"{path} is {path.stat().st_size} bytes"
    assert not list(directory.glob("*.zip")) and not list(directory.glob("*.pkl"))  # no pickles
    meta = json.loads((directory / METADATA_FILE).read_text())
    assert meta["format"] == FORMAT
    for key in ("algo", "env", "seed", "total_timesteps", "command", "wall_time_s"):
        assert key in meta, key
    assert meta["command"].startswith("python scripts/train.py")
    assert f"--save-to agents/{name}" in meta["command"]
    assert meta["env"]["action_repeat"] >= 1 and meta["decision_period_s"] > 0
    assert meta["wall_time_s"] > 0 and meta["agent_steps"] >= meta["total_timesteps"]
    assert (meta["residual"] is not None) == name.startswith("residual")
    card = (directory / "agent.md").read_text()
    assert meta["command"] in card and "decision period" in card
    assert set(manifest()[name]) == {METADATA_FILE, WEIGHTS_FILE}


@pytest.mark.parametrize("name", EXPECTED)
def test_agent_loads_by_name(name):
    from baselines import make_policy

    policy = make_policy(name)
    meta = json.loads((AGENTS_DIR / name / METADATA_FILE).read_text())
    assert policy.decision_period == meta["env"]["action_repeat"]
    assert type(make_policy(f"sb3:{AGENTS_DIR / name}")) is type(policy)


@pytest.mark.parametrize("name", EXPECTED)
def test_agent_reproduces_its_table_row(name):
    """Two recorded episodes of the agent on its training scenario, re-run."""
    import sys

    sys.path.insert(0, str(AGENTS_DIR.parent / "scripts"))
    try:
        from evaluate import run_cell
    finally:
        sys.path.pop(0)
    from baselines.rl.env_options import EnvOptions

    recorded = json.loads((AGENTS_DIR / name / "eval.json").read_text())
    scenario = json.loads((AGENTS_DIR / name / METADATA_FILE).read_text())["env"]["scenario"]
    rows = [r for r in recorded["rows"] if r["scenario"] == scenario][:2]
    assert len(rows) == 2
    # Rows recorded before the saturated running cost (error_scale) existed: quadratic cost.
    options = EnvOptions.from_dict({"error_scale": None, **recorded["env"]})
    cell = run_cell(name, scenario, [r["seed"] for r in rows], options)
    for old, new in zip(rows, cell.rows):
        assert new["seed"] == old["seed"]
        for key in ("tracking_iae", "sync_iae", "energy", "return"):
            assert new[key] == pytest.approx(old[key], rel=RTOL), (key, old["seed"])
        assert new["diverged"] == old["diverged"]
    assert np.isfinite([r["tracking_iae"] for r in cell.rows]).all()
