"""Smoke tests of scripts/train.py and scripts/evaluate.py through the real scripts.

A tiny budget (a few thousand agent-steps) trains PPO, SAC and residual PPO; the result is loaded
by name (``sb3:<run dir>``) and evaluated by scripts/evaluate.py, whose table must hold finite
numbers.
"""

from __future__ import annotations

import csv
import json
import math
import signal
import subprocess
import sys
import time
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
    for file in ("agent.json", "weights.safetensors", "agent.md", "eval.jsonl", "status.json"):
        assert (run / file).is_file(), file
    assert not list(run.glob("*.zip")) and not list(run.glob("*.pkl"))  # the safe format only
    assert (run / "resume" / "state.json").is_file()
    checkpoints = sorted((run / "checkpoints").glob("step_*"))
    assert checkpoints and all((c / "weights.safetensors").is_file() for c in checkpoints)
    assert list(run.glob("tb_*/events.out.tfevents.*"))
    meta = json.loads((run / "agent.json").read_text())
    assert meta["algo"] == name.split("-")[-1]
    assert meta["env"]["action_repeat"] == 5 and meta["decision_period_s"] == pytest.approx(0.05)
    assert (meta["residual"] is not None) == name.startswith("residual")
    assert meta["seed"] == 1 and meta["command"].startswith("python scripts/train.py")
    assert meta["wall_time_s"] > 0 and meta["agent_steps"] >= meta["total_timesteps"]
    assert not meta["interrupted"]
    assert 0 < meta["extra"]["env_share"] < 1
    evals = [json.loads(line) for line in (run / "eval.jsonl").read_text().splitlines()]
    assert len(evals) >= 2
    for row in evals:
        for key in ("agent_return", "agent_tracking_iae", "baseline_return"):
            assert math.isfinite(row[key]), (key, row)
    from baselines import make_policy

    assert make_policy(f"sb3:{checkpoints[0]}").decision_period == 5
    policy = make_policy(f"sb3:{run}")
    assert policy.decision_period == 5


TRAIN = str(ROOT / "scripts" / "train.py")
TINY = ["--n-platoons", "3", "--env.horizon", "1.0", "--eval-freq", "0", "--no-progress-bar"]
# The suite's training mixture has four shares: a platoon each at least.
SUITE_TINY = ["--n-platoons", "4", *TINY[2:], "--suite", "PlatoonSuite-v0"]


def test_interrupted_run_is_saved_and_resumes_to_the_same_step_count(tmp_path):
    """Ctrl-C saves a loadable agent whose card says it was interrupted and at which step;
    --resume-from continues it (optimizer, normalization, step counter, generators) to the
    step count of a run that was never interrupted."""
    common = [*SUITE_TINY, "--n-steps", "32", "--checkpoint-freq", "0"]
    budget = ["--total-timesteps", "200000", "--output-dir", str(tmp_path)]
    proc = subprocess.Popen(
        [sys.executable, TRAIN, *common, *budget, "--run-name", "cut"],
        cwd=tmp_path,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    status = tmp_path / "cut" / "status.json"
    deadline = time.monotonic() + 120
    while not status.is_file() and time.monotonic() < deadline:  # training has begun
        time.sleep(0.1)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err[-2000:]
    card = json.loads((tmp_path / "cut" / "agent.json").read_text())
    assert card["interrupted"] and 0 < card["agent_steps"] < 200_000
    assert f"interrupted at {card['agent_steps']}" in (tmp_path / "cut" / "agent.md").read_text()
    rollout = 32 * 4 * 6  # n_steps x slots: PPO trains on whole rollouts
    assert card["agent_steps"] % rollout == 0
    from baselines import make_policy

    make_policy(f"sb3:{tmp_path / 'cut'}")  # loadable as it is
    # Resume to a smaller budget to keep the test short: the card's budget is the run's.
    card["total_timesteps"] = card["agent_steps"] + 2 * rollout
    args = card["hyperparameters"]["args"]
    args["total_timesteps"] = card["total_timesteps"]
    (tmp_path / "cut" / "agent.json").write_text(json.dumps(card))
    _run(TRAIN, "--resume-from", str(tmp_path / "cut"), cwd=tmp_path)
    resumed = json.loads((tmp_path / "cut" / "agent.json").read_text())
    assert not resumed["interrupted"]
    assert resumed["agent_steps"] == card["total_timesteps"]  # whole rollouts, as uncut
    assert resumed["extra"]["resumed_by"][0].endswith(f"--resume-from {tmp_path / 'cut'}")
    assert resumed["command"] == card["command"]


def test_zero_budget_and_eval_range_seeds_are_one_line_errors(tmp_path):
    for bad, message in (
        (["--total-timesteps", "0"], "--total-timesteps must be >= 1"),
        (["--seed", "2048"], "run seed must be an integer in [0, 2047]"),
        (["--suite", "PlatoonSuite-v9"], "unknown suite"),
    ):
        proc = subprocess.run(
            [sys.executable, TRAIN, *TINY, *bad, "--output-dir", str(tmp_path)],
            capture_output=True,
            text=True,
            cwd=tmp_path,
        )
        assert proc.returncode == 2, (bad, proc.stderr[-2000:])
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1 and message in lines[0], (bad, lines)
        assert not list(tmp_path.iterdir())  # nothing half-written


def test_recurrent_ppo_on_the_suite_trains_and_loads(tmp_path):
    _run(
        TRAIN, *SUITE_TINY, "--algo", "recurrent-ppo",
        "--total-timesteps", "1200", "--n-steps", "32", "--lstm-hidden-size", "16",
        "--checkpoint-freq", "0", "--output-dir", str(tmp_path), "--run-name", "lstm",
        cwd=tmp_path,
    )  # fmt: skip
    from baselines import make_policy
    from platoon_env.suite import get_suite
    from platoon_env.vector_env import PlatoonVectorEnv

    policy = make_policy(f"sb3:{tmp_path / 'lstm'}")
    assert policy.recurrent and policy.card.hyperparameters["mixture"]
    suite = get_suite("PlatoonSuite-v0")
    env = PlatoonVectorEnv(2, **{**suite.env_kwargs("random-size"), "horizon": 0.3})
    obs, _ = env.reset(seed=2**31)
    env.reset_policy(policy)
    first = policy.act(obs)
    for _ in range(20):
        obs, *_ = env.step(policy.act(obs))
    env.reset_policy(policy)  # the LSTM state starts afresh with the episode
    obs, _ = env.reset(seed=2**31)
    np.testing.assert_array_equal(policy.act(obs), first)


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
