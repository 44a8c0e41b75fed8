"""Shared test set-up: a headless matplotlib backend, the scripts importable, and helpers to
compare env transitions."""

from __future__ import annotations

import os
import sys
from pathlib import Path

os.environ.setdefault("MPLBACKEND", "Agg")  # before anything imports matplotlib
# The scripts import their shared module (scripts/cli.py) as `python scripts/<name>.py` lets them.
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))

import numpy as np
import pytest


def assert_same(a, b, where: str = "") -> None:
    """Exact (bitwise for floats, NaN equal to NaN) equality of nested dicts/lists/arrays."""
    if isinstance(a, dict):
        assert isinstance(b, dict), f"{where}: dict vs {type(b).__name__}"
        assert list(a) == list(b), f"{where}: keys {list(a)} != {list(b)}"
        for key in a:
            assert_same(a[key], b[key], f"{where}[{key!r}]")
    elif isinstance(a, (list, tuple)):
        assert type(a) is type(b) and len(a) == len(b), f"{where}: {a!r} != {b!r}"
        for k, (x, y) in enumerate(zip(a, b)):
            assert_same(x, y, f"{where}[{k}]")
    elif isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray), f"{where}: ndarray vs {type(b).__name__}"
        assert a.dtype == b.dtype and a.shape == b.shape, f"{where}: {a.dtype}{a.shape}"
        if a.tobytes() != b.tobytes():
            shown = f"{a} != {b}" if a.size <= 32 else f"{np.count_nonzero(a != b)} entries differ"
            raise AssertionError(f"{where}: {shown}")
    else:
        assert type(a) is type(b), f"{where}: {type(a).__name__} vs {type(b).__name__}"
        if isinstance(a, float):
            assert np.float64(a).tobytes() == np.float64(b).tobytes(), f"{where}: {a!r} != {b!r}"
        else:
            assert a == b, f"{where}: {a!r} != {b!r}"


@pytest.fixture
def same():
    """:func:`assert_same` as a fixture (tests do not import conftest)."""
    return assert_same


def random_actions(rng: np.random.Generator, agents: list[str], scale: float = 1.0) -> dict:
    """Uniform actions in ``[-scale, scale]`` as float32 arrays of shape (1,)."""
    values = rng.uniform(-scale, scale, size=len(agents)).astype(np.float32)
    return {agent: values[k : k + 1] for k, agent in enumerate(agents)}


@pytest.fixture
def actions():
    """:func:`random_actions` as a fixture."""
    return random_actions
