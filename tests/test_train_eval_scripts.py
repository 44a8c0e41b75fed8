"""Smoke tests of scripts/train.py and scripts/evaluate.py through the real scripts.

A tiny budget (a few thousand agent-steps) trains PPO, SAC and residual PPO; the result is loaded
by name (``sb3:<run dir>``) and evaluated by scripts/evaluate.py, whose table must hold finite
numbers.
"""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent


def _run(*args: str, cwd: Path) -> str:
    proc = subprocess.run(
        [sys.executable, *args], cwd=cwd, capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, f"{args} failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    return proc.stdout


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> dict[str, Path]:
    out = tmp_path_factory.mktemp("runs")
    common = [
        "--n-platoons", "2",
        "--env.horizon", "2.0",
        "--env.action-repeat", "5",
        "--eval-freq", "1200",
        "--eval-horizon", "1.0",
        "--eval-seeds", "10000", "10001",
        "--checkpoint-freq", "1200",
        "--output-dir", str(out),
        "--no-progress-bar",
    ]  # fmt: skip
    runs = {
        "ppo": ["--algo", "ppo", "--total-timesteps", "3000", "--n-steps", "64"],
        "sac": ["--algo", "sac", "--total-timesteps", "1500", "--learning-starts", "300"],
        "residual-ppo": ["--algo", "ppo", "--residual", "--total-timesteps", "1500"],
    }
    paths = {}
    for name, extra in runs.items():
        _run(str(ROOT / "scripts" / "train.py"), *common, *extra, "--run-name", name, cwd=out)
        paths[name] = out / name
    return paths


@pytest.mark.parametrize("name", ["ppo", "sac", "residual-ppo"])
def test_train_writes_a_loadable_agent(trained, name):
    run = trained[name]
    for file in ("model.zip", "vecnormalize.pkl", "agent.json", "agent.md", "eval.jsonl"):
        assert (run / file).is_file(), file
    assert list((run / "checkpoints").glob("model_*_steps.zip"))
    assert list(run.glob("tb_*/events.out.tfevents.*"))
    meta = json.loads((run / "agent.json").read_text())
    assert meta["algo"] == name.split("-")[-1]
    assert meta["env"]["action_repeat"] == 5 and meta["decision_period_s"] == pytest.approx(0.05)
    assert (meta["residual"] is not None) == name.startswith("residual")
    assert meta["seed"] == 1 and meta["command"].startswith("python scripts/train.py")
    assert meta["wall_time_s"] > 0 and meta["extra"]["agent_steps"] >= meta["total_timesteps"]
    assert 0 < meta["extra"]["env_share"] < 1
    evals = [json.loads(line) for line in (run / "eval.jsonl").read_text().splitlines()]
    assert len(evals) >= 2
    for row in evals:
        for key in ("agent_return", "agent_tracking_iae", "baseline_return"):
            assert math.isfinite(row[key]), (key, row)

    from baselines import make_policy

    policy = make_policy(f"sb3:{run}")
    assert policy.decision_period == 5


def test_evaluate_tables_the_trained_agents(trained, tmp_path):
    policies = ["zero", "mrac", *(f"sb3:{trained[n]}" for n in ("ppo", "sac", "residual-ppo"))]
    _run(
        str(ROOT / "scripts" / "evaluate.py"),
        "--policies", *policies,
        "--scenarios", "paper", "random",
        "--n-seeds", "2",
        "--env.horizon", "2.0",
        "--env.divergence-bound", "1000",  # barely trained agents and zero: finite for 2 s
        "--output-dir", str(tmp_path),
        cwd=tmp_path,
    )  # fmt: skip
    for file in ("table.md", "table.csv", "runs.csv", "tracking_iae.png", "trajectories_paper.png"):
        assert (tmp_path / file).is_file(), file
    with (tmp_path / "table.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert {(r["policy"], r["scenario"]) for r in rows} == {
        (p, s) for p in policies for s in ("paper", "random")
    }
    for row in rows:
        if row["policy"].startswith("sb3:") and row["scenario"] == "random":
            assert row["note"].startswith("n/a")  # trained on the chain: one neighbour slot
            continue
        assert int(row["n"]) == 2
        for key in ("tracking_iae_mean", "tracking_iae_std", "return_mean", "energy_mean"):
            assert np.isfinite(float(row[key])), (row["policy"], key, row[key])
    with (tmp_path / "runs.csv").open() as fh:
        episodes = list(csv.DictReader(fh))
    assert len(episodes) == 2 * (len(policies) + 2)  # the agents' random cells are skipped
    table = (tmp_path / "table.md").read_text()
    assert "### `paper`" in table and f"sb3:{trained['ppo']}" in table
