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
