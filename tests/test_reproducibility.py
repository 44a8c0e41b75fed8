"""A shipped agent's benchmark rows on every `PlatoonSuite-v1` task, against the recorded
`tests/data/v1_shipped_rows.json` (one seed per task; recorded with
`OMP_NUM_THREADS=1 python scripts/reproducibility.py --record tests/data/v1_shipped_rows.json`),
at the tolerance `docs/benchmark.md` states: bit for bit was measured only between processes
with the same thread count on one machine; a different thread count, or another machine's
rounding, moves the rows by up to that tolerance."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from baselines.benchmark.reproducibility import largest_differences, policy_rows
from platoon_env.suite import SUITE_V1

RECORDED = Path(__file__).parent / "data" / "v1_shipped_rows.json"

AGENT = "ppo-1"

TOLERANCE = {"score": 1e-3, "cost": 1e-3, "tracking_iae": 1e-3, "energy": 1e-3}
"""Largest relative difference of a row's score and cost metrics (docs/benchmark.md,
Reproducibility); a divergence must not flip."""


@pytest.fixture(scope="module")
def recorded():
    data = json.loads(RECORDED.read_text())
    if data["sha256"] != SUITE_V1.content_hash():
        pytest.fail(
            f"{RECORDED.name} was recorded on another definition of {SUITE_V1.name}: record it "
            "again (scripts/reproducibility.py --record)"
        )
    return data


def test_a_shipped_agents_rows_on_every_task_are_the_recorded_ones(recorded):
    torch = pytest.importorskip("torch")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as recorded (and much faster on a loaded machine)
    try:
        rows = policy_rows([AGENT], SUITE_V1, recorded["seeds"])
    finally:
        torch.set_num_threads(threads)
    assert set(rows[AGENT]) == set(SUITE_V1.task_names) == set(recorded["rows"][AGENT])
    diff = largest_differences({AGENT: recorded["rows"][AGENT]}, rows)[AGENT]
    assert diff["diverged"] == 0, "a divergence flipped"
    for key, tolerance in TOLERANCE.items():
        assert diff[key] <= tolerance, (key, diff[key])
    scores = np.array([rows[AGENT][t]["score"] for t in SUITE_V1.task_names])
    assert np.isfinite(scores).all()
