"""`scripts/rollout.py` as a newcomer meets it: `--help` names what it takes, a suite task is
accepted where a scenario is asked, bad input is one line, outputs never overwrite each other
silently."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from baselines import available_policies
from platoon_env import SCENARIOS
from platoon_env.suite import env_kwargs_for, get_suite

ROOT = Path(__file__).resolve().parents[1]


def rollout(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "rollout.py"), *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )


def one_line_error(proc: subprocess.CompletedProcess) -> str:
    assert proc.returncode == 2, proc.stderr[-2000:]
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), lines
    return lines[0]


def test_help_lists_scenarios_suite_tasks_and_policies():
    proc = rollout("--help")
    assert proc.returncode == 0
    text = " ".join(proc.stdout.replace("│", " ").split())  # the help box, unwrapped
    policies = [p.replace("...", "PATH") for p in available_policies()]  # sb3:PATH
    for name in [*SCENARIOS, *get_suite().task_names, *policies]:
        assert any(f" {name}{end}" in text for end in ",.;)"), name
    assert "PlatoonSuite-v1/TASK" in text


def test_env_kwargs_for_scenarios_and_suite_tasks():
    suite = get_suite()
    assert env_kwargs_for("paper") == {"scenario": "paper"}  # a scenario wins over a task
    assert env_kwargs_for("random-24") == suite.env_kwargs("random-24")
    assert env_kwargs_for("PlatoonSuite-v1/random") == suite.env_kwargs("random")
    v0 = get_suite("PlatoonSuite-v0")
    assert env_kwargs_for("PlatoonSuite-v0/paper") == v0.env_kwargs("paper")
    assert env_kwargs_for("random-24")["observation_slots"] == suite.observation_slots
    with pytest.raises(ValueError, match=r"unknown scenario 'papr'.*random-24"):
        env_kwargs_for("papr")
    with pytest.raises(ValueError, match="no task 'x'"):
        env_kwargs_for("PlatoonSuite-v1/x")


def test_a_suite_task_runs_with_the_suites_layout(tmp_path):
    """`--scenario random-24` and `PlatoonSuite-v0/paper`: the task's platoon and the suite's
    observation (2 neighbour slots: 19 entries), which the first line says; `paper` is the
    plain env's (14)."""
    common = ("--horizon", "0.2", "--output-dir", str(tmp_path), "--no-plot")
    out = rollout("--scenario", "random-24", *common)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "PlatoonSuite-v1 task; observation size 19, 2 neighbour slots" in out.stdout
    res = json.loads((tmp_path / "rollout_random-24_mrac_seed0_horizon=0.2.json").read_text())
    assert res["observation_size"] == 19 and len(res["metrics"]["tracking_iae"]) == 24
    out = rollout("--scenario", "PlatoonSuite-v0/paper", *common)
    assert out.returncode == 0 and "observation size 19" in out.stdout
    out = rollout("--scenario", "paper", *common)
    assert out.returncode == 0 and "observation size 14, 1 neighbour slot)" in out.stdout


@pytest.mark.parametrize(
    "args, message",
    [
        (["--seed", "-1"], "--seed must be a non-negative integer, got -1"),
        (["--scenario", "random-25"], "unknown scenario 'random-25' (nor a suite task)"),
        (["--scenario", "PlatoonSuite-v9/paper"], "unknown suite 'PlatoonSuite-v9'"),
    ],
)
def test_bad_input_is_one_line(tmp_path, args, message):
    line = one_line_error(rollout(*args, "--horizon", "0.1", "--output-dir", str(tmp_path)))
    assert message in line
    assert list(tmp_path.iterdir()) == []


def test_outputs_are_named_by_what_changes_them(tmp_path):
    """A 0.3 s run and a 0.2 s run, and one with an override, write three sets of files."""
    for args in (["--horizon", "0.3"], ["--horizon", "0.2"], ["--horizon", "0.2", "--env",
                                                              "u_max=40"]):  # fmt: skip
        assert rollout(*args, "--output-dir", str(tmp_path)).returncode == 0
    names = sorted(p.name for p in tmp_path.iterdir())
    stems = [
        "rollout_paper_mrac_seed0_horizon=0.2",
        "rollout_paper_mrac_seed0_horizon=0.2_u_max=40",
        "rollout_paper_mrac_seed0_horizon=0.3",
    ]
    assert names == sorted(f"{s}{ext}" for s in stems for ext in (".json", ".png"))
    ends = {s: json.loads((tmp_path / f"{s}.json").read_text())["end_time"] for s in stems}
    assert ends[stems[0]] == pytest.approx(0.2) and ends[stems[2]] == pytest.approx(0.3)


def test_the_same_run_again_is_refused_without_overwrite(tmp_path):
    args = ("--horizon", "0.2", "--output-dir", str(tmp_path))
    assert rollout(*args).returncode == 0
    json_path = tmp_path / "rollout_paper_mrac_seed0_horizon=0.2.json"
    json_path.write_text("{}")  # so that a rewrite shows
    line = one_line_error(rollout(*args))
    assert f"{json_path}" in line and "pass --overwrite" in line
    assert json_path.read_text() == "{}"  # refused before anything was written
    proc = rollout(*args, "--overwrite")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert json.loads(json_path.read_text())["policy"] == "mrac"


def test_an_explicit_video_path_is_refused_too(tmp_path):
    video = tmp_path / "clip.gif"
    video.write_bytes(b"GIF89a")
    args = ("--horizon", "0.1", "--output-dir", str(tmp_path), "--video", str(video))
    line = one_line_error(rollout(*args))
    assert "clip.gif already exists" in line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["clip.gif"]
