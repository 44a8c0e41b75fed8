"""The benchmark protocol: the suite's definition, the normalized score, the rliable
aggregation, the marl-eval JSON and ``scripts/benchmark.py`` end to end (the library,
``baselines.benchmark``, has its own tests in ``tests/test_benchmark_api.py``)."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from baselines.benchmark import aggregation, tables
from baselines.benchmark.results import Results
from platoon_env.observations import ObservationLayout
from platoon_env.recording import record_batch
from platoon_env.scoring import normalized_score
from platoon_env.suite import EVAL_SEED_BASE, SUITES, check_training_seed, get_suite
from platoon_env.vector_env import PlatoonVectorEnv

ROOT = Path(__file__).resolve().parents[1]

PINNED_HASHES = {
    "PlatoonSuite-v0": "15da73422766f692b39ec3b991950b625050d2aae8cf2ae2e181628e1e3a39b6",
    # v1's hash covers the resolved definition (scenarios, env defaults, score constants); it
    # is a draft until its tasks are final: pin the new hash with the new tasks and constants
    "PlatoonSuite-v1": "6fb76899d67d8f71979028f166fc8ef3425b8ae429235c77e8a8450ee12e3465",
}
"""A suite version's definition never changes: a changed task is a new version."""


def test_every_suite_version_is_pinned_by_its_content_hash():
    assert set(SUITES) == set(PINNED_HASHES)
    for name, suite in SUITES.items():
        assert suite.content_hash() == PINNED_HASHES[name], name
    changed = get_suite("PlatoonSuite-v0").to_dict()
    changed["tasks"][0]["overrides"] = {"comm_loss_prob": 0.1}
    text = json.dumps(changed, sort_keys=True, separators=(",", ":"))
    import hashlib

    assert hashlib.sha256(text.encode()).hexdigest() != PINNED_HASHES["PlatoonSuite-v0"]


def test_evaluation_seeds_are_out_of_every_training_range():
    suite = get_suite()
    assert min(suite.eval_seeds) >= EVAL_SEED_BASE
    check_training_seed(EVAL_SEED_BASE - 256, 256)  # the last training range that fits
    for seed, platoons in ((EVAL_SEED_BASE - 255, 256), (EVAL_SEED_BASE, 1), (-1, 1)):
        with pytest.raises(ValueError, match="training seeds must be in"):
            check_training_seed(seed, platoons)


def test_training_runs_draw_disjoint_platoon_blocks_below_the_evaluation_seeds():
    from platoon_env.suite import MAX_TRAINING_RUN, TRAINING_BLOCK, training_seeds

    assert training_seeds(0, 3) == [0, 1, 2]
    assert training_seeds(1, 2) == [TRAINING_BLOCK, TRAINING_BLOCK + 1]
    # Runs 1 and 2 share no platoon (v0's runs k and k+1 shared 31 of 32).
    assert not set(training_seeds(1, 32)) & set(training_seeds(2, 32))
    last = training_seeds(MAX_TRAINING_RUN, TRAINING_BLOCK)
    assert last[-1] == EVAL_SEED_BASE - 1
    check_training_seed(last[0], len(last))
    for run, platoons in ((MAX_TRAINING_RUN + 1, 1), (-1, 1), (0, TRAINING_BLOCK + 1)):
        with pytest.raises(ValueError, match=r"run seed|n_platoons"):
            training_seeds(run, platoons)


def test_every_task_presents_the_same_observation_layout():
    suite = get_suite()
    shapes = set()
    for task in suite.task_names:
        env = PlatoonVectorEnv(1, **suite.env_kwargs(task))
        shapes.add(env.single_observation_space.shape[1:])  # (followers, per-agent size)
    assert shapes == {(ObservationLayout(suite.observation_slots).size,)}


def test_the_realistic_training_share_is_the_realistic_scenario_physics():
    """The training distribution sees the effects of the ``realistic`` task (on drawn
    platoons, other seeds): the same effect settings, so ``realistic`` is in distribution."""
    suite = get_suite()
    share = suite.scenario(next(t for t in suite.training if t.name == "random-realistic"))
    task = suite.scenario("realistic")
    assert share.effects == task.effects and len(share.effects) == 4


def test_normalized_score_rules():
    reference = np.array([2.0, 2.0, 2.0, 2.0])
    ours = np.array([2.0, 1.0, 4.0, 0.01])
    diverged = np.array([False, False, False, False])
    np.testing.assert_allclose(normalized_score(reference, ours, diverged, cap=10), [1, 2, 0.5, 10])
    np.testing.assert_array_equal(
        normalized_score(reference, ours, np.array([True, False, True, False]), cap=10) == 0,
        [True, False, True, False],
    )


def _fake_results(tasks: list[str], matrices: dict[str, np.ndarray]) -> Results:
    """Results whose per-seed tracking IAEs give the score matrix ``matrices[label]`` exactly
    (one seed: score = IAE_mrac / IAE = 1 / IAE with IAE_mrac = 1)."""
    ones = {t: {"tracking_iae": np.ones(1), "diverged": np.zeros(1)} for t in tasks}
    metrics = {"mrac": [ones]}
    groups = {"mrac": ["mrac"]}
    for label, x in matrices.items():
        groups[label] = [f"{label}-{k}" for k in range(x.shape[0])]
        metrics[label] = [
            {t: {"tracking_iae": np.array([1.0 / x[k, j]]), "diverged": np.zeros(1)}
             for j, t in enumerate(tasks)}
            for k in range(x.shape[0])
        ]  # fmt: skip
    return Results(get_suite("PlatoonSuite-v0"), [EVAL_SEED_BASE], tasks, groups, metrics)


def test_aggregation_is_rliables_on_a_hand_made_score_matrix():
    from rliable import library as rly
    from rliable import metrics as rlm

    rng = np.random.default_rng(0)
    tasks = ["paper", "random", "paper-lag"]
    x = rng.uniform(0.2, 3.0, size=(5, len(tasks)))
    results = _fake_results(tasks, {"algo": x})
    np.testing.assert_allclose(results.score_matrix("algo"), x, rtol=1e-12)
    agg = aggregation.aggregate(results, reps=300, seed=3)

    iqm, (lo, hi) = agg["aggregates"]["algo"]["IQM"]
    assert iqm == pytest.approx(stats.trim_mean(x.ravel(), 0.25), rel=1e-12)
    assert agg["aggregates"]["algo"]["Mean"][0] == pytest.approx(x.mean(), rel=1e-12)
    gap = np.mean(np.maximum(1.0 - x, 0.0))
    assert agg["aggregates"]["algo"]["Optimality Gap"][0] == pytest.approx(gap, rel=1e-12)
    # rliable's own interval from the same resamples: rliable 1.2 draws them from numpy's
    # global generator (benchmark seeds it), algorithm by algorithm in the same order
    np.random.seed(3)  # noqa: NPY002
    point, interval = rly.get_interval_estimates(
        {"mrac": np.ones((1, len(tasks))), "algo": x},
        lambda s: np.array([rlm.aggregate_iqm(s)]),
        reps=300,
    )
    assert iqm == pytest.approx(point["algo"][0], rel=1e-12)
    np.testing.assert_allclose([lo, hi], interval["algo"][:, 0], rtol=1e-12)
    assert lo < iqm < hi
    for j, task in enumerate(tasks):
        p, (tlo, thi) = agg["per_task_iqm"][task]["algo"]
        assert p == pytest.approx(stats.trim_mean(x[:, j], 0.25), rel=1e-12)
        assert tlo <= p <= thi
    reference = np.ones_like(x)
    poi = agg["probability_of_improvement"]["algo"]
    assert poi["all"][0] == pytest.approx(rlm.probability_of_improvement(x, reference))
    for j, task in enumerate(tasks):
        # P(X > 1) per task from the Mann-Whitney count (a tie counts one half)
        expected = np.mean((x[:, j] > 1) + 0.5 * (x[:, j] == 1))
        assert poi[task][0] == pytest.approx(expected)
    assert agg["aggregates"]["mrac"]["IQM"] == (1.0, [1.0, 1.0])
    again = aggregation.aggregate(results, reps=300, seed=3)  # reproducible intervals
    assert again["aggregates"]["algo"] == agg["aggregates"]["algo"]
    assert again["probability_of_improvement"] == agg["probability_of_improvement"]
    other = aggregation.aggregate(results, reps=300, seed=4)
    assert other["aggregates"]["algo"]["IQM"][1] != agg["aggregates"]["algo"]["IQM"][1]


@pytest.fixture(scope="module")
def benchmark_run(tmp_path_factory):
    """The real script on every task of v0, two seeds, the MRAC and the zero input (v0's rule:
    the MRAC scores 1 by definition)."""
    out = tmp_path_factory.mktemp("benchmark")
    proc = subprocess.run(
        [sys.executable, "scripts/benchmark.py", "--suite", "PlatoonSuite-v0", "--policies",
         "mrac", "zero", "--n-seeds", "2", "--reps", "200", "--output-dir", str(out),
         "--no-progress"],
        cwd=ROOT, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out, proc.stdout


def test_benchmark_writes_every_output(benchmark_run):
    out, stdout = benchmark_run
    for name in ("table.md", "table.csv", "runs.csv", "marl_eval.json", "aggregate.png",
                 "performance_profile.png"):  # fmt: skip
        assert (out / name).stat().st_size > 0, name
    assert "| mrac | 1 | 1.00 [1.00, 1.00]" in stdout
    assert f"{len(get_suite('PlatoonSuite-v0').tasks) * 2 * 2} episodes in" in stdout


def test_mrac_scores_one_and_zero_input_zero_on_every_task(benchmark_run):
    out, _ = benchmark_run
    with (out / "runs.csv").open() as f:
        rows = list(csv.DictReader(f))
    suite = get_suite("PlatoonSuite-v0")
    by = {(r["algorithm"], r["task"], int(r["seed"])): r for r in rows}
    assert len(rows) == 2 * len(suite.tasks) * 2
    for task in suite.task_names:
        for seed in suite.eval_seeds[:2]:
            mrac, zero = by["mrac", task, seed], by["zero", task, seed]
            assert float(mrac["score"]) == 1.0
            # the MRAC's own IAE (completed to the horizon where it diverged) is the unit
            assert float(mrac["tracking_iae"]) > 0 and np.isfinite(float(mrac["tracking_iae"]))
            assert float(zero["diverged"]) == 1.0 and float(zero["score"]) == 0.0
            assert float(zero["end_time"]) < suite.horizon


def test_runs_csv_reloads_to_the_same_tables(benchmark_run, tmp_path):
    """``--from-runs``: aggregating the saved episodes again gives the same outputs."""
    out, _ = benchmark_run
    proc = subprocess.run(
        [sys.executable, "scripts/benchmark.py", "--from-runs", str(out / "runs.csv"),
         "--reps", "200", "--output-dir", str(tmp_path), "--no-plots"],
        cwd=ROOT, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    for name in ("table.md", "table.csv", "runs.csv", "marl_eval.json"):
        assert (tmp_path / name).read_text() == (out / name).read_text(), name


def test_marl_eval_json_has_its_keys_and_loads_back(benchmark_run):
    out, _ = benchmark_run
    data = json.loads((out / "marl_eval.json").read_text())
    suite = get_suite("PlatoonSuite-v0")
    assert list(data) == [suite.name]
    tasks = data[suite.name]
    assert set(tasks) == set(suite.task_names)
    with (out / "runs.csv").open() as f:
        rows = list(csv.DictReader(f))
    for task, algorithms in tasks.items():
        assert set(algorithms) == {"mrac", "zero"}
        for algorithm, runs in algorithms.items():
            assert list(runs) == ["run_1"]
            run = runs["run_1"]
            assert set(run) == {"step_1", "absolute_metrics"}
            assert isinstance(run["step_1"]["step_count"], int)
            for metric in tables.MARL_EVAL_METRICS:
                values = run["absolute_metrics"][metric]
                assert values == run["step_1"][metric] and len(values) == 2
                assert np.isfinite(values).all()
            ours = [r for r in rows if r["algorithm"] == algorithm and r["task"] == task]
            np.testing.assert_allclose(
                run["absolute_metrics"]["normalized_score"], [float(r["score"]) for r in ours]
            )


def test_benchmark_rejects_bad_arguments():
    for extra, message in (
        (["--tasks", "nope"], "has no task 'nope'"),
        (["--n-seeds", "0"], "n_seeds must be in"),
        (["--policies", "no-such-policy", "--tasks", "random"], "no-such-policy"),
        (["--policies", "x="], "LABEL=SPEC"),
        (["--policies", "x=/nonexistent/"], "no directory"),
    ):
        proc = subprocess.run(
            [sys.executable, "scripts/benchmark.py", "--no-progress", "--no-plots", *extra],
            cwd=ROOT, capture_output=True, text=True, timeout=120,
        )  # fmt: skip
        assert proc.returncode != 0, extra
        assert message in proc.stderr, (extra, proc.stderr[-500:])


def test_every_shipped_agent_runs_on_every_task():
    """One observation layout: each shipped agent acts on every task of the suite (a short
    episode; the full ones are the benchmark's)."""
    from baselines import make_policy
    from baselines.rl.cards import shipped_agents

    suite = get_suite()
    names = sorted(shipped_agents())
    assert names
    for name in names:
        policy = make_policy(name)
        for task in suite.task_names:
            kwargs = {**suite.env_kwargs(task), "horizon": 0.3}
            env = PlatoonVectorEnv(2, autoreset_mode="NextStep", **kwargs)
            trajectory = record_batch(env, policy, list(suite.eval_seeds[:2]))
            active = np.ones(trajectory.inputs.shape[::2], bool)
            if trajectory.active is not None:
                active = trajectory.active
            for b in range(2):
                acted = trajectory.inputs[b, : trajectory.end_step[b]][:, active[b]]
                assert acted.size and np.isfinite(acted).all(), (name, task)


@pytest.mark.parametrize(
    ("controller", "task"),
    [
        ("mrac", "paper-drawn"),
        ("mrac-robust", "random-size"),
        ("mrac-lag-robust", "paper-lag-drawn"),
        ("oracle", "paper-comm-loss-drawn"),
        ("nominal", "random-stop-and-go"),
        ("zero", "paper-delay-drawn"),
    ],
)
def test_seeded_runs_in_one_batch_equal_one_batch_per_run(controller, task):
    """The benchmark evaluates a platoon-independent controller's runs side by side in one
    batch; every metric equals that of one evaluation per run, bitwise."""
    from baselines.benchmark.runner import evaluate_task, evaluate_task_runs
    from baselines.registry import make_policy

    suite = get_suite("PlatoonSuite-v1")
    first, second, third = suite.eval_seeds[:3]
    seeds = {1: [first, second], 2: [second, third], 4: [first]}
    policy = make_policy(controller)
    assert policy.platoon_independent
    merged = evaluate_task_runs(policy, suite, task, seeds)
    for run, run_seeds in seeds.items():
        alone = evaluate_task(make_policy(controller), suite, task, run_seeds, run)
        for key, values in alone.items():
            np.testing.assert_array_equal(merged[run][key], values, err_msg=f"run {run} {key}")
    if controller.startswith("mrac"):  # the same episode under another run's network seed
        assert merged[1]["cost"][1] != merged[2]["cost"][0]


def test_the_runner_batches_the_mrac_runs_and_keeps_each_run_apart():
    from baselines.benchmark.runner import evaluate_task, run_benchmark
    from baselines.registry import make_policy

    suite = get_suite("PlatoonSuite-v1")
    result = run_benchmark(["zero"], suite, tasks=["paper-drawn"], seeds=2, reps=10, plots=False)
    assert len(result.results.groups["mrac"]) == suite.seeded_runs
    for run in range(1, suite.seeded_runs + 1):
        alone = evaluate_task(make_policy("mrac"), suite, "paper-drawn", suite.eval_seeds[:2], run)
        cell = result.results.metrics["mrac"][run - 1]["paper-drawn"]
        np.testing.assert_array_equal(cell["cost"], alone["cost"])


def test_task_improvement_is_rliables_probability_of_improvement_bitwise():
    """The counted pairs equal rliable's Mann-Whitney terms and their mean rliable's overall
    probability, bitwise: on ties, equal columns, unequal run counts."""
    from rliable import metrics as rlm

    rng = np.random.default_rng(7)
    for trial in range(400):
        m, n, t = rng.integers(1, 7, size=3).tolist()
        x = rng.integers(0, 4, size=(m, t)) / 3 if trial % 2 else rng.normal(size=(m, t))
        y = rng.integers(0, 4, size=(n, t)) / 3 if trial % 3 else rng.normal(size=(n, t))
        if trial % 5 == 0 and m == n:
            y = x.copy()
            y[:, : t // 2] += 1.0  # some columns equal, some not
        terms = aggregation.task_improvement(x, y)
        expected = [rlm.probability_of_improvement(x[:, [j]], y[:, [j]]) for j in range(t)]
        np.testing.assert_array_equal(terms, expected)
        assert np.mean(list(terms)) == rlm.probability_of_improvement(x, y)
