"""Scripts fail in one line: a user error (a bad name, a bad value, a missing optional
dependency) prints ``error: ...`` to stderr and exits 2; ``--debug`` shows the traceback; a bug
keeps its traceback."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cli
import pytest

ROOT = Path(__file__).resolve().parents[1]


def _script(name: str, *args: str, blocked: tuple[str, ...] = ()) -> subprocess.CompletedProcess:
    code = (
        "import importlib.abc, runpy, sys\n"
        "class Block(importlib.abc.MetaPathFinder):\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        f"        if name.partition('.')[0] in {set(blocked)!r}:\n"
        "            raise ModuleNotFoundError(f'No module named {name!r}', name=name)\n"
        "sys.meta_path.insert(0, Block())\n"
        f"sys.path.insert(0, {str(ROOT / 'scripts')!r})\n"
        f"sys.argv = {[name, *args]!r}\n"
        f"runpy.run_path({str(ROOT / 'scripts' / name)!r}, run_name='__main__')\n"
    )
    return subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120
    )


@pytest.mark.parametrize(
    "args, message",
    [
        (["--env", "inputs_communicated=no"], "inputs_communicated must be True or False"),
        (["--env", "comm_loss_prob=1.5"], r"comm_loss_prob must be in [0, 1], got 1.5"),
        (["--policy", "mracc"], "unknown policy 'mracc'; choose one of ["),
        (["--scenario", "papr"], "unknown scenario 'papr'"),
        (["--env", "controlperiod=0.1"], "unknown scenario key(s) ['controlperiod']"),
        (["--policy", "sb3:/no/such/run"], "holds no agent"),
    ],
)
def test_user_errors_are_one_line_with_exit_2(tmp_path, args, message):
    out = _script("rollout.py", *args, "--horizon", "0.1", "--output-dir", str(tmp_path))
    assert out.returncode == 2, out.stderr[-2000:]
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], lines


def test_debug_shows_the_traceback(tmp_path):
    out = _script("rollout.py", "--policy", "mracc", "--debug", "--output-dir", str(tmp_path))
    assert out.returncode == 1 and "Traceback" in out.stderr and "unknown policy" in out.stderr


def test_a_missing_optional_dependency_names_its_extra(tmp_path):
    out = _script("train.py", "--output-dir", str(tmp_path), blocked=("torch",))
    assert out.returncode == 2, out.stderr[-2000:]
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and 'pip install -e ".[rl]"' in lines[0], lines


def test_bugs_keep_their_traceback():
    """Errors raised outside the project's own checks (a library's internals) are not user
    errors."""
    try:
        int("x")  # a ValueError raised by Python, not by a check of ours
    except ValueError as err:
        assert cli.user_error(err) is None
    try:
        raise ValueError("a check of ours")
    except ValueError as err:  # raised in tests/: not one of the project's modules either
        assert cli.user_error(err) is None
    assert cli.user_error(ModuleNotFoundError("No module named 'numpyy'", name="numpyy")) is None


# -- every script of the training and reproduction tools -------------------------------------------
@pytest.mark.parametrize(
    "script, args, message",
    [
        ("train.py", ["--gamma", "5"], r"--gamma must be in (0, 1], got 5.0"),
        ("train.py", ["--learning-rate", "nan"], "--learning-rate must be finite"),
        ("train.py", ["--batch-size", "0"], "--batch-size must be an integer in [2,"),
        ("train.py", ["--net-arch", "0"], "--net-arch[0] must be an integer in [1, 1024]"),
        ("train.py", ["--clip-obs", "-1"], "--clip-obs must be in (0"),
        ("train.py", ["--n-steps", "0"], "--n-steps must be an integer in [1,"),
        ("train.py", ["--env.action-repeat", "0"], "action_repeat must be an integer in [1,"),
        ("train.py", ["--gamma", "abc"], "could not convert string to float: 'abc'"),
        ("train.py", ["--no-such-flag"], "Unrecognized options: --no-such-flag"),
        ("train.py", ["--run-name", "../x"], "--run-name must be a plain directory name"),
        ("train.py", ["--resume-from", "/no/such/run"], "no agent.json there"),
        ("train_torchrl.py", ["--total-timesteps", "0"], "--total-timesteps must be an integer"),
        ("train_torchrl.py", ["--gamma", "-1"], "--gamma must be in [0, 1]"),
        ("train_rllib.py", ["--learning-rate", "0"], "--learning-rate must be in (0, 1]"),
        ("train_rllib.py", ["--net-arch", "5000"], "--net-arch[0] must be an integer in [1, 1024]"),
        ("train_reference_agents.py", ["--jobs", "0"], "--jobs must be an integer in [1, 256]"),
        ("bench.py", ["--duration", "-1"], "--duration must be in (0, 3600], got -1.0"),
        ("bench.py", ["--batch-sizes", "0"], "--batch-sizes[0] must be an integer in [1,"),
        ("bench_torchrl.py", ["--repeats", "0"], "--repeats must be an integer in [1, 1000]"),
        ("bench_torchrl.py", ["--scenario", "papr"], "unknown scenario 'papr'"),
        ("baseline_checks.py", ["--sync-tol", "nan"], "--sync-tol must be finite"),
        ("baseline_checks.py", ["--checks", "bogus"], "unknown checks ['bogus']"),
        ("reproduce_paper.py", ["--rtol", "nan"], "--rtol must be finite"),
        ("reproduce_paper.py", ["--horizon", "0"], "--horizon must be in (0"),
        ("plot_learning_curves.py", ["/no/such/curve.csv"], "No such file or directory"),
        ("plot_learning_curves.py", [str(ROOT / "pyproject.toml")], "is not a learning curve"),
        ("realism_study.py", ["--delays", "-1"], "--delays[0] must be an integer in [0, 100]"),
        ("convert_agent.py", ["/no/such", "/tmp/x"], "--trust-checkpoint"),
        (
            "rollout.py",
            ["--policy", "sb3:/x", "--policy-kwargs", "trust_checkpoint=true"],
            "--policy-kwargs may not set trust_checkpoint: give --trust-checkpoint",
        ),
    ],
)
def test_bad_flags_of_every_script_are_one_line_with_exit_2(tmp_path, script, args, message):
    out = _script(script, *args)
    assert out.returncode == 2, out.stderr[-2000:]
    lines = [line for line in out.stderr.strip().splitlines() if "Warning" not in line]
    lines = [line for line in lines if line.startswith("error: ") or not line.startswith(" ")]
    assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], lines


@pytest.mark.parametrize(
    "script, blocked, extra",
    [
        ("train.py", "torch", "rl"),
        ("train_torchrl.py", "torchrl", "torchrl"),
        ("bench_torchrl.py", "torch", "torchrl"),
        ("convert_agent.py", "stable_baselines3", "rl"),
        ("train_rllib.py", "ray", "rllib"),
    ],
)
def test_a_missing_extra_is_one_line_with_the_cpu_torch_first(script, blocked, extra):
    args = ["/x", "/y"] if script == "convert_agent.py" else []
    out = _script(script, *args, blocked=(blocked,))
    assert out.returncode == 2, out.stderr[-2000:]
    lines = out.stderr.strip().splitlines()
    command = f'pip install torch==2.13.0, then pip install -e ".[{extra}]"'
    assert len(lines) == 1 and command in lines[0], lines


def test_make_policy_names_the_install_command_of_a_missing_extra():
    code = (
        "import importlib.abc, sys\n"
        "class Block(importlib.abc.MetaPathFinder):\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name.partition('.')[0] == 'torch':\n"
        "            raise ModuleNotFoundError(f'No module named {name!r}', name=name)\n"
        "sys.meta_path.insert(0, Block())\n"
        "from baselines import make_policy\n"
        "try:\n"
        "    make_policy('ppo-1')\n"
        "except ModuleNotFoundError as err:\n"
        "    print(type(err).__name__, err)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120
    )
    assert out.stdout.strip() == (
        "MissingExtraError policy 'ppo-1' needs torch (install with: pip install torch==2.13.0, "
        'then pip install -e ".[rl]")'
    ), out.stderr[-2000:]


def test_the_install_commands():
    from baselines.extras import install_command, missing_extra_message

    assert install_command("rl") == 'pip install torch==2.13.0, then pip install -e ".[rl]"'
    assert install_command("benchmark") == 'pip install -e ".[benchmark]"'
    assert install_command("video") == 'pip install -e ".[video]"'
    with pytest.raises(ValueError, match="unknown extra 'gpu'"):
        install_command("gpu")
    err = ModuleNotFoundError("No module named 'rliable.library'", name="rliable.library")
    assert missing_extra_message(err) == (
        "No module named 'rliable' (install with: pip install -e \".[benchmark]\")"
    )
    assert missing_extra_message(ModuleNotFoundError("x", name="numpyy")) is None
    assert cli.user_error(ModuleNotFoundError("x", name="tqdm")).endswith('-e ".[rl]")')


def test_tyro_errors_become_one_line():
    box = (
        "╭─ Value error ───────────────╮\n"
        "│ Error parsing --gamma: could │\n"
        "│ not convert 'abc'            │\n"
        "│ ─────────────────────────── │\n"
        "│ Argument helptext:           │\n"
        "│     --gamma FLOAT            │\n"
        "╰──────────────────────────────╯\n"
    )
    assert cli._parse_error(box) == ("Error parsing --gamma: could not convert 'abc' (see --help)")
    assert cli._parse_error("") == "could not parse the arguments (see --help)"
