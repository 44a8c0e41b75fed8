"""No tracked file points at a specification outside the repository.

The model's specification is `docs/model.md`; an earlier draft of it lived outside the repository
and was cited by file name and section number. This test fails on any such citation in a tracked
file (the file name with its `.md`, or the word followed by `section`, a section number or a
colon), so that every reference goes to the docs page instead.
"""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
OUTSIDE_SPEC = re.compile(rb"\bSPEC(\.md\b|\s+section\b|\s+\d|:)")


def tracked_files() -> list[str]:
    try:
        out = subprocess.run(
            ["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True
        ).stdout
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout: no list of tracked files")
    return [name for name in out.decode().split("\0") if name]


def test_no_tracked_file_cites_an_outside_specification():
    offenders = {}
    for name in tracked_files():
        path = ROOT / name
        if not path.is_file():
            continue
        text = path.read_bytes()
        lines = [text.count(b"\n", 0, m.start()) + 1 for m in OUTSIDE_SPEC.finditer(text)]
        if lines:
            offenders[name] = lines  # line numbers
    assert not offenders, f"link docs/model.md instead: {offenders}"


def test_the_pattern_catches_the_forms_it_names():
    word = b"SPEC"  # spelled apart, so that this file does not cite it
    for tail in (b".md", b" section 3", b"\n  section 5", b" 2)", b": 5"):
        assert OUTSIDE_SPEC.search(b"see " + word + tail), tail
    for text in (b"LABEL=SPEC,SPEC", b"observation_spec", b"the SPEC DAG", b"specs", b"SPECS"):
        assert not OUTSIDE_SPEC.search(text), text
