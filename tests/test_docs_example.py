"""The example of `docs/evaluate-your-policy.md` runs exactly as written: its files (the code
blocks with a `title`) are written where the title says, in a fresh home directory outside the
repository, then its shell commands run from the checkout (all but the install line, which
`.ci/run` runs in a fresh venv of its own before this test)."""

from __future__ import annotations

import csv
import os
import re
import subprocess
from pathlib import Path

from platoon_env.suite import get_suite

ROOT = Path(__file__).resolve().parents[1]
PAGE = ROOT / "docs" / "evaluate-your-policy.md"
BLOCK = re.compile(r'^```(\w+)(?: title="([^"]+)")?\n(.*?)^```$', re.S | re.M)


def page_blocks() -> list[tuple[str, str | None, str]]:
    """(language, title or None, text) of every fenced code block of the page, in order."""
    return [(lang, title or None, text) for lang, title, text in BLOCK.findall(PAGE.read_text())]


def test_the_evaluate_your_policy_example_runs_as_written(tmp_path):
    blocks = page_blocks()
    files = [(title, text) for _, title, text in blocks if title]
    commands = [text for lang, title, text in blocks if lang == "bash" and not title]
    installs = [c for c in commands if c.startswith("pip install")]
    commands = [c for c in commands if c not in installs]
    assert [t for t, _ in files] == ["~/my-policy/pd.py", "~/my-policy/run.py"]
    assert installs == ['pip install -e ".[benchmark]"\n'] and len(commands) == 2

    home = tmp_path / "home"
    for title, text in files:
        path = home / title.removeprefix("~/")
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    assert not home.resolve().is_relative_to(ROOT)
    env = {**os.environ, "HOME": str(home)}
    outputs = []
    for command in commands:
        proc = subprocess.run(
            ["bash", "-euo", "pipefail", "-c", command],
            cwd=ROOT, env=env, capture_output=True, text=True, timeout=600,
        )  # fmt: skip
        assert proc.returncode == 0, (command, proc.stderr[-3000:])
        outputs.append(proc.stdout)

    results = home / "my-policy" / "results"
    for name in ("runs.csv", "benchmark.json", "table.md", "table.csv", "marl_eval.json",
                 "aggregate.png", "performance_profile.png"):  # fmt: skip
        assert (results / name).stat().st_size > 0, name
    with (results / "runs.csv").open() as f:
        rows = list(csv.DictReader(f))
    mrac_runs = get_suite().seeded_runs  # the default suite runs the MRAC with its seeds
    assert len(rows) == (mrac_runs + 1) * 2 * 3  # the MRAC's runs and pd, 2 tasks, 3 seeds
    assert {r["policy"] for r in rows} == {"mrac", f"{home}/my-policy/pd.py:make_policy"}
    assert all(r["diverged"] == "0.0" for r in rows if r["algorithm"] == "pd")
    assert "| pd | 1 |" in outputs[0]
    assert "| pd | 1 |" in outputs[1] and "| pd-stiff | 1 |" in outputs[1]
    assert re.search(r"^pd-stiff: IQM \d\.\d\d \[\d\.\d\d, \d\.\d\d\]$", outputs[1], re.M)
