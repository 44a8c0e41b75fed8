"""A cut and resumed training run equals an uncut one, bit for bit, for every algorithm of
``scripts/train.py``; saves that are killed at any write leave either a loadable state or a clear
error, never a mix; a card cannot redirect where a resumed run writes, and its recorded settings
are checked like command-line flags."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from safetensors.numpy import load_file
from stable_baselines3.common.callbacks import BaseCallback

from baselines import make_policy
from baselines.rl.cards import CARD_FILE, WEIGHTS_FILE, read_agent
from baselines.rl.storage import PartialSaveError
from baselines.rl.training import Args, check_args, main

ROOT = Path(__file__).resolve().parents[1]
SUITE = ["--suite", "PlatoonSuite-v0", "--n-platoons", "4", "--env.horizon", "1.0"]
QUIET = ["--eval-freq", "0", "--checkpoint-freq", "0", "--no-progress-bar"]
ROLLOUT = 16 * 4 * 6  # n_steps x slots (4 platoons of 6 followers)
SETTINGS = {
    "ppo": ["--n-steps", "16", "--total-timesteps", str(3 * ROLLOUT)],
    "recurrent-ppo": [
        "--n-steps", "16", "--total-timesteps", str(3 * ROLLOUT), "--lstm-hidden-size", "8",
    ],
    "sac": [
        "--total-timesteps", "480", "--learning-starts", "100", "--buffer-size", "1000",
        "--off-policy-batch-size", "32",
    ],
    "td3": [
        "--total-timesteps", "360", "--learning-starts", "100", "--buffer-size", "1000",
        "--off-policy-batch-size", "32",
    ],
    # residual PPO on the MRAC: the base controller's adaptive state is part of the env's
    "residual-ppo": [
        "--residual", "--n-steps", "16",
        "--total-timesteps", str(3 * ROLLOUT),
    ],
}  # fmt: skip
CUTS = {
    "ppo": (1, 17, 31), "recurrent-ppo": (1, 20), "sac": (1, 6), "td3": (1, 8),
    "residual-ppo": (1, 17, 31),
}  # fmt: skip
"""Calls of the step callback at which the run gets SIGINT: the first step, within a rollout,
at its end; off-policy before and after learning starts (100 agent-steps = 5 steps)."""


class SignalAt(BaseCallback):
    """Sends this process SIGINT at the ``k``-th step, as Ctrl-C would."""

    def __init__(self, k: int):
        super().__init__()
        self.k = k

    def _on_step(self) -> bool:
        if self.n_calls == self.k:
            os.kill(os.getpid(), signal.SIGINT)
        return True


def _train(argv: list[str], callbacks=()) -> Path:
    import tyro

    return main(tyro.cli(Args, args=argv), callbacks)


def _state(run: Path) -> dict[str, np.ndarray]:
    """Every tensor and array a run leaves: its agent and its whole resume state."""
    out = {f"weights:{k}": v for k, v in load_file(run / WEIGHTS_FILE).items()}
    for path in sorted((run / "resume").glob("*.safetensors")):
        out.update({f"{path.name}:{k}": v for k, v in load_file(path).items()})
    if (run / "resume" / "replay.npz").is_file():
        with np.load(run / "resume" / "replay.npz") as data:
            out.update({f"replay:{k}": data[k] for k in data.files})
    return out


@pytest.mark.filterwarnings("ignore::UserWarning")
@pytest.mark.parametrize("algo", list(SETTINGS))
def test_a_resumed_run_equals_the_uncut_run_bitwise(tmp_path, algo):
    algo_flag = algo.removeprefix("residual-")
    common = [*SUITE, *QUIET, "--algo", algo_flag, *SETTINGS[algo], "--output-dir", str(tmp_path)]
    uncut = _state(_train([*common, "--run-name", "uncut"]))
    assert len(uncut) > 40
    for k in CUTS[algo]:
        run = _train([*common, "--run-name", f"cut{k}"], [SignalAt(k)])
        card = json.loads((run / CARD_FILE).read_text())
        assert card["interrupted"], k
        steps = card["agent_steps"]
        assert 0 < steps < card["total_timesteps"]
        if algo in ("ppo", "recurrent-ppo", "residual-ppo"):
            assert steps % ROLLOUT == 0  # stopped at a rollout boundary
        make_policy(f"sb3:{run}")  # the interrupted agent loads as it is
        _train(["--resume-from", str(run)])
        resumed = _state(run)
        assert sorted(resumed) == sorted(uncut)
        differ = [n for n in uncut if uncut[n].tobytes() != resumed[n].tobytes()]
        assert not differ, (algo, k, differ)
        card = json.loads((run / CARD_FILE).read_text())
        assert not card["interrupted"] and card["extra"]["resumed_by"]


def test_a_card_cannot_redirect_a_resumed_run(tmp_path):
    common = [*SUITE, *QUIET, "--n-steps", "16", "--total-timesteps", str(ROLLOUT)]
    run = _train([*common, "--output-dir", str(tmp_path / "runs"), "--run-name", "a"])
    victim = tmp_path / "victim"
    victim.mkdir()
    (victim / "keep").write_text("mine")
    card = json.loads((run / CARD_FILE).read_text())
    args = card["hyperparameters"]["args"]
    args.update(
        total_timesteps=2 * ROLLOUT,
        save_to=str(victim),
        output_dir=str(victim),
        run_name="x",
        resume_from=str(victim),
    )
    (run / CARD_FILE).write_text(json.dumps(card))
    # The card changed: a shipped-style hash check is not what stops this, the rebuild does.
    _train(["--resume-from", str(run)])
    assert sorted(p.name for p in victim.iterdir()) == ["keep"]
    assert json.loads((run / CARD_FILE).read_text())["agent_steps"] == 2 * ROLLOUT


@pytest.mark.parametrize(
    "key, value, message",
    [
        ("gamma", 5.0, r"--gamma must be in \(0, 1\]"),
        ("learning_rate", float("nan"), "--learning-rate must be finite"),
        ("net_arch", [0], r"--net-arch\[0\] must be an integer in \[1, 1024\]"),
        ("net_arch", [64] * 200_000, "at most 8 are allowed"),
        ("n_lstm_layers", 100_000, r"--n-lstm-layers must be an integer in \[1, 4\]"),
        ("batch_size", 0, r"--batch-size must be an integer in \[2,"),
        ("clip_obs", -1.0, r"--clip-obs must be in \(0"),
        ("n_platoons", "8", "--n-platoons must be an integer"),
        ("algo", "a2c", "--algo must be one of"),
        ("eval_baseline", "sb3:/elsewhere", "--eval-baseline must be a controller"),
        ("residual_base", "ppo-1", "--residual-base must be a controller"),
        ("eval_seeds", [2**31], "training seeds must be in"),
        ("net_arch", "64", "--net-arch must be a list"),
        ("unknown", 1, r"unknown Args key\(s\) \['unknown'\]"),
    ],
)
def test_a_cards_settings_are_checked_like_flags(tmp_path, key, value, message):
    from baselines.rl.training import args_from_json

    args = json.loads((ROOT / "agents" / "ppo-1" / CARD_FILE).read_text())
    data = args["hyperparameters"]["args"]
    data[key] = value
    with pytest.raises((ValueError, TypeError), match=message):
        args_from_json(data, tmp_path / "run")


def test_path_settings_of_a_card_are_ignored(tmp_path):
    from baselines.rl.training import args_from_json

    data = json.loads((ROOT / "agents" / "ppo-1" / CARD_FILE).read_text())
    data = data["hyperparameters"]["args"]
    data.update(save_to="/etc", output_dir="/etc", run_name="..", resume_from="/")
    args = args_from_json(data, tmp_path / "run")
    assert args.save_to is None and args.output_dir == str(tmp_path)
    assert args.run_name == "run" and args.resume_from == str(tmp_path / "run")
    args = args_from_json(data, tmp_path / "run", save_to=str(tmp_path / "agent"))
    assert args.save_to == str(tmp_path / "agent")


def test_flags_are_type_and_range_checked():
    check_args(Args())
    for changes, message in (
        ({"run_name": "../x"}, "--run-name must be a plain directory name"),
        ({"gamma": 0.0}, r"--gamma must be in \(0, 1\]"),
        ({"tau": 2.0}, r"--tau must be in \(0, 1\]"),
        ({"target_entropy": float("inf")}, "--target-entropy must be finite"),
        ({"eval_horizon": 0.0}, r"--eval-horizon must be in \(0"),
        ({"torch_threads": 0}, r"--torch-threads must be an integer in \[1, 1024\]"),
        ({"residual_u_max": -1.0}, r"--residual-u-max must be in \(0"),
        ({"progress_bar": 1}, "--progress-bar must be True or False"),
        ({"lr_schedule": "cosine"}, "--lr-schedule must be one of"),
        ({"activation": "Identity"}, "--activation must be one of"),
        ({"residual": True, "algo": "recurrent-ppo"}, "--residual is for feed-forward"),
    ):
        import dataclasses

        with pytest.raises((ValueError, TypeError), match=message):
            check_args(dataclasses.replace(Args(), **changes))


# -- torn saves ----------------------------------------------------------------------------------
_KILLER = """
import os, signal, sys
import baselines.rl.storage as storage
count, limit = 0, int(sys.argv[1])
original = os.replace
def replace(src, dst):
    global count
    if str(dst).startswith(sys.argv[2]) and not str(dst).endswith("status.json"):
        count += 1
        if count == limit:
            os.kill(os.getpid(), signal.SIGKILL)  # after the data, before this rename
    original(src, dst)
storage.os.replace = replace
import tyro
from baselines.rl.training import Args, main
main(tyro.cli(Args, args=sys.argv[3:]))
"""


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_a_save_killed_at_any_write_is_never_half_trusted(tmp_path):
    """A run continued for one more rollout is killed before each of the renames of its final
    save in turn: afterwards the agent loads (the old or the new one, whole) or is refused as
    a partial save, and ``--resume-from`` resumes a consistent state or refuses it."""
    common = [*SUITE, *QUIET, "--n-steps", "16"]
    good = _train([*common, "--total-timesteps", str(ROLLOUT), "--output-dir", str(tmp_path),
                   "--run-name", "good"])  # fmt: skip
    card = json.loads((good / CARD_FILE).read_text())
    card["total_timesteps"] = card["hyperparameters"]["args"]["total_timesteps"] = 2 * ROLLOUT
    (good / CARD_FILE).write_text(json.dumps(card))
    # That edit changed the card, not its weights: the good run still loads and resumes.
    before = read_agent(good).card.agent_steps
    outcomes = []
    for k in range(1, 20):
        run = tmp_path / f"kill{k}"
        shutil.copytree(good, run)
        proc = subprocess.run(
            [sys.executable, "-c", _KILLER, str(k), str(run), "--resume-from", str(run)],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=300,
            env={**os.environ, "PYTHONPATH": str(ROOT)},
        )
        if proc.returncode == 0:  # fewer renames than k: the save completed
            assert read_agent(run).card.agent_steps == 2 * ROLLOUT
            break
        assert proc.returncode == -signal.SIGKILL, proc.stderr[-2000:]
        try:
            agent = read_agent(run)
        except PartialSaveError as err:
            assert "interrupted" in str(err) or "incomplete" in str(err), err
            outcomes.append((k, "agent refused"))
            continue
        make_policy(f"sb3:{run}")
        assert agent.card.agent_steps in (before, 2 * ROLLOUT)
        try:
            _train(["--resume-from", str(run)])
        except PartialSaveError as err:
            outcomes.append((k, f"resume refused: {err}"))
            continue
        except ValueError as err:  # the new state was complete: nothing left to run
            assert "already ran" in str(err), err
            outcomes.append((k, "complete"))
            continue
        outcomes.append((k, "resumed"))
        assert read_agent(run).card.agent_steps == 2 * ROLLOUT
    else:
        pytest.fail("the save never completed")
    kinds = {outcome.split(":")[0] for _, outcome in outcomes}
    assert "agent refused" in kinds and "resume refused" in kinds and "resumed" in kinds, outcomes
