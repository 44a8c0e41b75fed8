"""marl-eval's own aggregation on the benchmark's exported files gives the project's numbers.

Runs InstaDeep's marl-eval (PyPI `id-marl-eval`, version 0.0.4, installed beside the project
with `pip install --no-deps id-marl-eval==0.0.4`: its data processing needs only numpy and
colorama; not a dependency of the project, the test is skipped without it) on the
`marl_eval*.json` files of a small `PlatoonSuite-v1` benchmark: `data_process_pipeline`, then
`create_matrices_for_rliable`, and `rliable` on its matrices. marl-eval takes the run list of
the first algorithm for every algorithm, so each file holds algorithms with equal run counts;
the last test shows what a mixed file gives.
"""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest

pytest.importorskip("marl_eval")
pytest.importorskip("colorama")
from marl_eval.utils.data_processing_utils import (
    create_matrices_for_rliable,
    data_process_pipeline,
)

from baselines.benchmark import run_benchmark
from baselines.benchmark.tables import marl_eval
from platoon_env.suite import SUITE_V1

TASKS = ["paper-drawn", "paper-lag-drawn"]


@pytest.fixture(scope="module")
def benchmark(tmp_path_factory):
    out = tmp_path_factory.mktemp("marl_eval")
    # a seeded controller runs as 5 runs, like the MRAC; nominal and oracle are deterministic
    policies = {"mrac-sigma": "mrac-sigma", "nominal": "nominal", "oracle": "oracle"}
    result = run_benchmark(
        policies, SUITE_V1, tasks=TASKS, seeds=2, output_dir=out, reps=100, plots=False
    )
    return result, out


def marl_eval_matrices(raw: dict) -> dict[str, np.ndarray]:
    """marl-eval's `(runs, tasks)` matrices of the mean normalized score, per algorithm."""
    processed = data_process_pipeline(raw_data=copy.deepcopy(raw), metrics_to_normalize=[])
    matrices, _ = create_matrices_for_rliable(
        data_dictionary=processed, environment_name=SUITE_V1.name, metrics_to_normalize=[]
    )
    return matrices["mean_normalized_score"]


def test_each_file_has_equal_run_counts(benchmark):
    _, out = benchmark
    assert sorted(p.name for p in out.glob("marl_eval*.json")) == [
        "marl_eval.json",
        "marl_eval_1_runs.json",
    ]
    for path in out.glob("marl_eval*.json"):
        env = json.loads(path.read_text())[SUITE_V1.name]
        for algorithms in env.values():
            assert len({len(runs) for runs in algorithms.values()}) == 1, path.name
    five = json.loads((out / "marl_eval.json").read_text())[SUITE_V1.name]
    assert set(five["paper-drawn"]) == {"mrac", "mrac-sigma"}
    assert list(five["paper-drawn"]["mrac"]) == [f"run_{k}" for k in range(1, 6)]


def test_marl_evals_aggregation_matches_the_projects(benchmark):
    from rliable import metrics as rlm

    result, out = benchmark
    agg = result.aggregate
    for name, labels in (("marl_eval.json", ["mrac", "mrac-sigma"]),
                         ("marl_eval_1_runs.json", ["nominal", "oracle"])):  # fmt: skip
        theirs = marl_eval_matrices(json.loads((out / name).read_text()))
        assert sorted(theirs) == sorted(labels)
        for label in labels:
            ours = result.aggregated.score_matrix(label)
            np.testing.assert_allclose(theirs[label], ours, rtol=1e-12, err_msg=label)
            iqm, mean = agg["aggregates"][label]["IQM"][0], agg["aggregates"][label]["Mean"][0]
            assert rlm.aggregate_iqm(theirs[label]) == pytest.approx(iqm, rel=1e-12)
            assert rlm.aggregate_mean(theirs[label]) == pytest.approx(mean, rel=1e-12)
    theirs = marl_eval_matrices(json.loads((out / "marl_eval.json").read_text()))
    poi = rlm.probability_of_improvement(theirs["mrac-sigma"], theirs["mrac"])
    assert poi == pytest.approx(
        agg["probability_of_improvement"]["mrac-sigma"]["all"][0], rel=1e-12
    )


def test_a_file_with_unequal_run_counts_is_what_marl_eval_gets_wrong(benchmark):
    """Why the files are split: with the 1-run oracle first, marl-eval reads one run for every
    algorithm (v0's `marl_eval.json` had the MRAC first, one run)."""
    result, _ = benchmark
    mixed = marl_eval(result.aggregated, ["oracle", "mrac-sigma"])
    theirs = marl_eval_matrices(mixed)
    assert theirs["mrac-sigma"].shape == (1, len(TASKS))
    assert result.aggregated.score_matrix("mrac-sigma").shape == (5, len(TASKS))
