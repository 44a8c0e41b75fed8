"""The env package stays light: importing it (and making every env) loads no RL framework."""

from __future__ import annotations

import re
import subprocess
import sys
from importlib import metadata
from pathlib import Path

import numpy as np
import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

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


def test_controllers_import_no_rl_framework() -> None:
    """The baselines package (controllers, registry, learned-agent names) loads no RL library
    until a learned agent is made."""
    code = (
        "import sys\n"
        "from baselines import available_policies, make_policy\n"
        "import baselines.rl.env_options, baselines.rl.residual\n"
        "assert 'ppo-1' in available_policies() and 'sb3:...' in available_policies()\n"
        "make_policy('mrac'); make_policy('oracle'); make_policy('nominal')\n"
        f"print(sorted(m for m in {HEAVY[:-1]!r} if m in sys.modules))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT
    )
    assert out.stdout.strip() == "[]", out.stdout


_BLOCKER = """
import importlib.abc, runpy, sys
from importlib import metadata
from packaging.utils import canonicalize_name
allowed = set({allowed!r})
owners = metadata.packages_distributions()
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        top = name.partition(".")[0]
        dists = {{canonicalize_name(d) for d in owners.get(top, [])}}
        if dists and not dists & allowed:
            raise ModuleNotFoundError(f"No module named {{top!r}} (not installed)")
        return None
sys.meta_path.insert(0, Block())
sys.path.insert(0, {script_dir!r})  # as `python scripts/<script>.py` does
sys.argv = {argv!r}
runpy.run_path({script!r}, run_name="__main__")
"""


def _run_with_only(extras: set[str], script: str, argv: list[str]):
    """Run a script with imports of anything ``pip install -e .[extras]`` would not bring
    blocked (a fresh machine with only those installed)."""
    allowed = sorted(_installed_closure(extras))
    path = ROOT / script
    code = _BLOCKER.format(
        allowed=allowed, argv=[script, *argv], script=str(path), script_dir=str(path.parent)
    )
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)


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


def _quick_start_extras() -> set[str]:
    """The extras that the README's main-job command installs (``pip install -e ".[a,b]"``)."""
    readme = (ROOT / "README.md").read_text()
    line = next(ln for ln in readme.splitlines() if "pip install" in ln and "rollout.py" in ln)
    match = re.search(r"pip install -e \"?\.(?:\[([\w,-]+)\])?\"?", line)
    assert match, line
    return set(match.group(1).split(",")) if match.group(1) else set()


def _installed_closure(extras: set[str]) -> set[str]:
    """Distributions a fresh ``pip install -e .[extras]`` brings (as installed here)."""
    todo, seen, names = [("platoon-env", frozenset(extras))], set(), set()
    while todo:
        name, wanted = todo.pop()
        key = (canonicalize_name(name), wanted)
        if key in seen:
            continue
        seen.add(key)
        try:
            requires = metadata.distribution(name).requires or []
        except metadata.PackageNotFoundError:
            continue
        names.add(canonicalize_name(name))
        for text in requires:
            req = Requirement(text)
            if req.marker is None or any(req.marker.evaluate({"extra": e}) for e in (*wanted, "")):
                todo.append((req.name, frozenset(req.extras)))
    return names


def test_readme_main_job_runs_with_only_what_its_install_command_installs(tmp_path) -> None:
    """The quick start on a fresh machine: imports of anything its ``pip install`` would not
    bring are blocked, then the real ``scripts/rollout.py`` runs (a short horizon)."""
    extras = _quick_start_extras()
    argv = ["--horizon", "2", "--output-dir", str(tmp_path)]
    out = _run_with_only(extras, "scripts/rollout.py", argv)
    assert out.returncode == 0, out.stderr[-2000:]
    written = list(tmp_path.glob("rollout_*.json")) + list(tmp_path.glob("rollout_*.png"))
    assert len(written) == 2, written
    allowed = _installed_closure(extras)
    assert "torch" not in allowed and "stable-baselines3" not in allowed


def test_evaluating_the_baseline_needs_no_rl_framework(tmp_path) -> None:
    """``scripts/evaluate.py`` of the controllers runs with only the env's and the scripts'
    dependencies (no torch, stable-baselines3 or Ray)."""
    argv = ["--policies", "mrac", "oracle", "--scenarios", "paper", "--n-seeds", "1"]
    argv += ["--env.horizon", "1", "--output-dir", str(tmp_path), "--no-plots"]
    out = _run_with_only({"scripts"}, "scripts/evaluate.py", argv)
    assert out.returncode == 0, out.stderr[-2000:]
    table = (tmp_path / "table.md").read_text()
    assert "| mrac |" in table and "| oracle |" in table


def test_readme_python_examples_run() -> None:
    """Every ``python`` block of the README runs as written, in order, in one namespace (a
    later block may use what an earlier one defined, as a reader would)."""
    blocks = re.findall(r"```python\n(.*?)```", (ROOT / "README.md").read_text(), re.S)
    assert len(blocks) >= 3
    namespace: dict = {}
    batched_obs = None
    for i, block in enumerate(blocks):
        exec(compile(block, f"README.md python block {i}", "exec"), namespace)
        if "vector_env(" in block:
            batched_obs = namespace["obs"]
    # The batched MRAC example ran 1000 steps of 4096 platoons and stayed finite ...
    assert batched_obs.shape[:2] == (4096, 6) and np.isfinite(batched_obs).all()
    # ... and the last example (MRAC on paper-estimation) ran its whole episode, synchronized.
    assert namespace["env"].agents == []
    final = np.array([info["tracking_error"] for info in namespace["infos"].values()])
    assert np.abs(final).max() < 2e-2
