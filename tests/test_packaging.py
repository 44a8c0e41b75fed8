"""The env package stays light: importing it (and making every env) loads no RL framework."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

HEAVY = ("torch", "stable_baselines3", "ray", "supersuit", "vmas", "baselines")


def test_env_package_imports_no_rl_framework() -> None:
    code = (
        "import sys\n"
        "import platoon_env\n"
        "from platoon_env import platoon_v0\n"
        "import gymnasium\n"
        "platoon_v0.parallel_env().reset(seed=0)\n"
        "platoon_v0.env().reset(seed=0)\n"
        "platoon_v0.vector_env(2, scenario='random').reset(seed=0)\n"
        "gymnasium.make('platoon_env/PlatoonCentralized-v0').reset(seed=0)\n"
        f"print(sorted(m for m in {HEAVY!r} if m in sys.modules))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT
    )
    assert out.stdout.strip() == "[]", out.stdout


@pytest.mark.parametrize("module", ["platoon_env", "baselines"])
def test_package_is_installed_from_this_checkout(module: str) -> None:
    mod = __import__(module)
    assert Path(mod.__file__).resolve().is_relative_to(ROOT)


def test_ci_runs_the_readme_test_command() -> None:
    """The README's test command is what `.ci/run` runs (the quick start stays true)."""
    readme = (ROOT / "README.md").read_text()
    ci = (ROOT / ".ci" / "run").read_text()
    test_line = next(line for line in readme.splitlines() if "pytest" in line and "pip" in line)
    for command in test_line.split("&&"):
        command = command.strip()
        if command.startswith("pip install"):
            assert f"python -m {command.replace('pip install', 'pip install --quiet')}" in ci
        elif command.startswith("python -m pytest"):
            assert command in ci
