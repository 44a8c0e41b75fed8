"""The benchmark's plots stay legible from 1 to 10 algorithms: one style per algorithm, a figure
that grows with them, and the axis says which score it shows."""

from __future__ import annotations

import numpy as np
import pytest
from matplotlib.image import imread

from baselines.benchmark import run_benchmark
from baselines.benchmark.plots import styles


def test_ten_algorithms_get_ten_distinct_styles():
    labels = [f"algo-{k}" for k in range(10)]
    drawn = {(s["color"], s["linestyle"]) for s in styles(labels).values()}
    assert len(drawn) == 10


def _gain(k: float):
    def act(obs: np.ndarray) -> np.ndarray:
        return np.clip(-k * (obs[..., 3:4] + obs[..., 4:5]), -1.0, 1.0)

    return act


@pytest.mark.parametrize("suite", ["PlatoonSuite-v0", "PlatoonSuite-v1"])
def test_plots_of_one_and_of_ten_algorithms(tmp_path, suite):
    task = "paper" if suite.endswith("v0") else "paper-drawn"
    heights = {}
    for count in (1, 9):  # with the MRAC: 2 and 10 algorithms
        out = tmp_path / f"{suite}-{count}"
        policies = {f"pd-{k}": _gain(0.05 * (k + 1)) for k in range(count)}
        result = run_benchmark(policies, suite, tasks=[task], seeds=1, reps=20, output_dir=out)
        assert len(result.results.groups) == count + 1
        image = imread(out / "aggregate.png")
        heights[count] = image.shape[0]
        assert imread(out / "performance_profile.png").size > 0
    assert heights[9] > heights[1]  # a row per algorithm: the figure grows
