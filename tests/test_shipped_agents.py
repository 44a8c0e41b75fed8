"""The shipped reference agents (``agents/<algo>-<k>/``): five independent training runs per
algorithm, complete, small, safe, loadable by name, and reproducing their rows of the benchmark
table (``docs/benchmark/v1/runs.csv``, written by ``scripts/benchmark.py``).

Re-running an episode must give the recorded numbers up to floating-point noise: the evaluation
is deterministic (fixed seeds, deterministic actions, policy on CPU), so the only differences
come from the summation order of BLAS/torch kernels on another CPU, library build or batch
size, relative 1e-7 per operation; a converged closed loop does not amplify them. ``rtol =
1e-3`` leaves a wide margin over that and is still far below the spread between runs.
"""

from __future__ import annotations

import csv
import json
import re
from pathlib import Path

import numpy as np
import pytest

from baselines.rl.cards import AGENTS_DIR, CARD_FILE, FORMAT, WEIGHTS_FILE, manifest, shipped_agents
from platoon_env.suite import get_suite

ROOT = Path(__file__).resolve().parents[1]
ALGORITHMS = ("ppo", "residual-ppo", "recurrent-ppo", "sac")
RUNS = 5
EXPECTED = tuple(f"{algo}-{k}" for algo in ALGORITHMS for k in range(1, RUNS + 1))
BENCHMARK_RUNS = ROOT / "docs" / "benchmark" / "v1" / "runs.csv"
RTOL = 1e-3


def test_the_reference_agents_are_shipped():
    assert set(shipped_agents()) == set(EXPECTED)


@pytest.mark.parametrize("name", EXPECTED)
def test_agent_files_are_complete_small_and_safe(name):
    directory = AGENTS_DIR / name
    for file in (WEIGHTS_FILE, CARD_FILE, "agent.md"):
        path = directory / file
        assert path.is_file(), path
        assert path.stat().st_size < 2_000_000, f"{path} is {path.stat().st_size} bytes"
    assert not list(directory.glob("*.zip")) and not list(directory.glob("*.pkl"))  # no pickles
    meta = json.loads((directory / CARD_FILE).read_text())
    assert meta["format"] == FORMAT and not meta["interrupted"]
    algo, k = name.rsplit("-", 1)
    assert meta["seed"] == int(k)  # independent runs differ in their seed only
    command = meta["command"]
    assert command.startswith("python scripts/train.py")
    # saved where the training script was told (`--agents-dir`), then shipped as agents/<name>
    assert re.search(rf"--save-to \S*/{name}( |$)", command)
    assert "--suite PlatoonSuite-v1" in command
    assert ("--residual" in command) == (algo == "residual-ppo")
    assert meta["wall_time_s"] > 0 and meta["agent_steps"] >= meta["total_timesteps"] > 0
    assert meta["env"]["observation_slots"] == get_suite().observation_slots
    card = (directory / "agent.md").read_text()
    assert command in card and "training throughput" in card and "wall time" in card
    assert set(manifest()[name]) == {CARD_FILE, WEIGHTS_FILE}


def test_runs_of_one_algorithm_share_their_command_but_the_seed():
    for algo in ALGORITHMS:
        commands = set()
        for k in range(1, RUNS + 1):
            command = json.loads((AGENTS_DIR / f"{algo}-{k}" / CARD_FILE).read_text())["command"]
            commands.add(command.replace(f"-{k}", "-K").replace(f"--seed {k}", "--seed K"))
        assert len(commands) == 1, algo


@pytest.mark.parametrize("name", EXPECTED)
def test_agent_loads_by_name(name):
    from baselines import make_policy

    policy = make_policy(name)
    meta = json.loads((AGENTS_DIR / name / CARD_FILE).read_text())
    assert policy.decision_period == meta["env"]["action_repeat"]
    assert type(make_policy(f"sb3:{AGENTS_DIR / name}")) is type(policy)


@pytest.mark.parametrize("algo", ALGORITHMS)
def test_first_run_reproduces_its_benchmark_rows(algo):
    """Two recorded episodes (two tasks, the first evaluation seed) of each algorithm's first
    run, re-run through the benchmark's own evaluation."""
    from baselines import make_policy
    from baselines.benchmark import evaluate_task

    with BENCHMARK_RUNS.open() as f:
        rows = [r for r in csv.DictReader(f) if r["policy"] == f"{algo}-1"]
    suite = get_suite()
    seed = suite.eval_seeds[0]
    for task in ("paper-drawn", "random"):
        (old,) = [r for r in rows if r["task"] == task and int(r["seed"]) == seed]
        new = evaluate_task(make_policy(f"{algo}-1"), suite, task, [seed])
        for key in ("tracking_iae", "energy", "return", "diverged"):
            assert float(new[key][0]) == pytest.approx(float(old[key]), rel=RTOL), (task, key)
        assert np.isfinite(new["tracking_iae"]).all()
