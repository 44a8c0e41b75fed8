"""Learning curves: the deterministic evaluation (``baselines.rl.curves``), a tiny-budget run of
``scripts/train_torchrl.py`` (its ``main``, flags parsed by tyro), ``--eval-every`` and
``--reward-scale`` of ``scripts/train_rllib.py``, and ``scripts/plot_learning_curves.py`` on
their outputs."""

from __future__ import annotations

import csv
import importlib.util
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from baselines import make_policy
from baselines.rl.curves import EVAL_FIELDS, evaluate_episode
from baselines.rl.env_options import EnvOptions

ROOT = Path(__file__).resolve().parents[1]


def _load(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / "scripts" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses need it
    spec.loader.exec_module(module)
    return module


def test_evaluate_episode_of_the_baselines():
    mrac = evaluate_episode(make_policy("mrac"), EnvOptions(scenario="paper"))
    assert set(mrac) == set(EVAL_FIELDS)
    assert mrac["diverged"] == 0.0 and mrac["end_time"] == pytest.approx(40.0)
    assert -10.0 < mrac["agent_return"] < -1.0  # about -5 (README)
    zero = evaluate_episode(make_policy("zero"), EnvOptions(scenario="paper"), horizon=10.0)
    assert zero["diverged"] == 1.0 and zero["end_time"] < 10.0
    # the termination penalty: diverging never pays (-469 measured, the MRAC about -5 in 40 s)
    assert zero["agent_return"] < -100.0 < mrac["agent_return"]


TINY_TORCHRL = [
    "--env.horizon", "1.0",
    "--total-timesteps", "1200",
    "--num-envs", "5",
    "--frames-per-batch", "100",
    "--minibatch-size", "50",
    "--num-epochs", "1",
    "--eval-every", "1",
    "--eval-horizon", "1.0",
    "--run-name", "tiny",
]  # fmt: skip


@pytest.mark.filterwarnings("ignore::UserWarning", "ignore::DeprecationWarning")
def test_train_torchrl_tiny_run(tmp_path):
    pytest.importorskip("torchrl", reason="torchrl is not installed (see .ci/constraints.txt)")
    import torch
    import tyro

    script = _load("train_torchrl")
    threads = torch.get_num_threads()
    try:
        result = script.main(
            tyro.cli(script.Args, args=[*TINY_TORCHRL, "--output-dir", str(tmp_path)])
        )
    finally:
        torch.set_num_threads(threads)
    run = tmp_path / "tiny"
    rows = list(csv.DictReader((run / "curve.csv").open()))
    assert len(rows) == 2  # 1200 agent-steps = 200 platoon steps = 2 batches of 5 x 20
    assert [int(r["agent_steps"]) for r in rows] == [600, 1200]
    for row in rows:
        assert math.isfinite(float(row["train_agent_return"]))  # 1 s episodes end in a batch
        assert float(row["eval_diverged"]) in (0.0, 1.0)
        assert float(row["eval_agent_return"]) < 0.0
    assert result["final_eval"]["agent_return"] == float(rows[-1]["eval_agent_return"])
    # the saved policy is the evaluated one
    policy = script.load_policy(run)
    again = evaluate_episode(policy, EnvOptions(scenario="paper"), horizon=1.0)
    assert again["agent_return"] == pytest.approx(float(rows[-1]["eval_agent_return"]), rel=1e-6)
    plot = _load("plot_learning_curves")
    plot.main(
        plot.Args(
            curves=(str(run / "curve.csv"),),
            out=str(tmp_path / "curves.png"),
            save_csv=(str(tmp_path / "curve.csv"),),
        )
    )
    assert (tmp_path / "curves.png").stat().st_size > 0
    saved = plot.load_curve(tmp_path / "curve.csv")
    assert np.allclose(saved["agent_steps"], [600, 1200])


@pytest.mark.filterwarnings("ignore::UserWarning", "ignore::DeprecationWarning")
def test_train_torchrl_counts_live_followers_on_random_size(tmp_path):
    """On ``random-size`` the budget and ``agent_steps`` count the live followers of each platoon
    step (the platoons are the run's training seeds; a wide bound: episodes end at the horizon
    only, so their sizes do not depend on the actions)."""
    pytest.importorskip("torchrl", reason="torchrl is not installed (see .ci/constraints.txt)")
    import torch
    import tyro

    from platoon_env.suite import training_seeds
    from platoon_env.vector_env import PlatoonVectorEnv

    script = _load("train_torchrl")
    argv = [
        *TINY_TORCHRL,
        "--env.scenario", "random-size",
        "--env.divergence-bound", "1000",
        "--num-envs", "4",
        "--frames-per-batch", "80",
        "--minibatch-size", "40",
        "--total-timesteps", "900",
        "--eval-every", "0",
        "--seed", "3",
        "--output-dir", str(tmp_path),
    ]  # fmt: skip
    threads = torch.get_num_threads()
    try:
        script.main(tyro.cli(script.Args, args=argv))
    finally:
        torch.set_num_threads(threads)
    rows = list(csv.DictReader((tmp_path / "tiny" / "curve.csv").open()))
    bare = PlatoonVectorEnv(4, "random-size", horizon=1.0, action_repeat=10, divergence_bound=1e3)
    _, infos = bare.reset(seed=training_seeds(3, 4))
    live, expected = [], []
    actions = np.zeros((4, bare.n_agents, 1), dtype=np.float32)
    for _ in range(len(rows)):
        for _ in range(20):  # 80 platoon steps per batch = 20 steps of 4 platoons
            live.append(int(infos["active"].sum()))
            _, _, _, _, infos = bare.step(actions)
        expected.append(sum(live))
    assert [int(r["agent_steps"]) for r in rows] == expected
    assert expected[-1] >= 900 > expected[-2]  # the budget ends the run
    assert expected[-1] < len(rows) * 80 * 8  # fewer than the 8 possible followers counted


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_train_rllib_eval_every(tmp_path):
    ray = pytest.importorskip("ray", reason="the rllib extra is not installed")
    import tyro

    script = _load("train_rllib")
    argv = [
        "--env.horizon", "1.0", "--env.action-repeat", "5",
        "--num-env-runners", "0", "--num-cpus", "1",
        "--train-batch-size", "240", "--minibatch-size", "120", "--n-epochs", "1",
        "--num-iterations", "2", "--checkpoint-every", "0",
        "--eval-every", "2", "--eval-horizon", "1.0", "--reward-scale", "1e-4",
        "--no-progress-bar", "--no-tensorboard",
        "--run-name", "eval", "--output-dir", str(tmp_path),
    ]  # fmt: skip
    if ray.is_initialized():  # pragma: no cover - another module left one running
        pytest.skip("a Ray instance is running")
    script.main(tyro.cli(script.Args, args=argv))
    lines = [json.loads(x) for x in (tmp_path / "eval" / "progress.jsonl").read_text().splitlines()]
    assert "eval_agent_return" not in lines[0]
    # the env's returns are logged (a 1 s episode at random costs ~1e3 per follower), the
    # value loss is of the scaled ones (unscaled it is ~5e3)
    assert lines[0]["agent_return_mean"] < -10.0
    assert lines[0]["shared_follower/vf_loss"] < 1.0
    assert {f"eval_{k}" for k in EVAL_FIELDS} <= set(lines[1])
    record = json.loads((tmp_path / "eval" / "args.json").read_text())
    assert record["final_eval"] == {k: lines[1][k] for k in lines[1] if k.startswith("eval_")}
