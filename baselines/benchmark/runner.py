"""Run a benchmark: every run of every policy on every task of a suite and its evaluation seeds,
then the tables (and files) of [`report`][baselines.benchmark.runner.report].

Every policy runs every task on the task's evaluation seeds, all seeds of a task at once in the
batched env, at the control period over the suite's horizon (a learned agent decides every
`decision_period` control periods and holds its action in between). Before the first episode,
every run is made and takes one step on each task's first observation (the check step): a
name that resolves to nothing, a file that does not load, a policy that raises or returns
actions of the wrong shape fails there, in one line, before anything is evaluated.
"""

from __future__ import annotations

import contextlib
import importlib.util
import json
import shutil
import sys
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from baselines.benchmark.aggregation import aggregate, check_reps
from baselines.benchmark.policies import PolicyError, PolicyRun, resolve_policies
from baselines.benchmark.results import (
    MANIFEST_FILE,
    RUNS_FILE,
    Cell,
    Results,
    RunsFile,
    empty_results,
    fill_from_rows,
    load_runs,
    record,
    write_runs,
)
from baselines.benchmark.tables import markdown, marl_eval_files, table_rows, write_csv
from baselines.policy import PlatoonPolicy
from platoon_env.config import integer
from platoon_env.recording import record_batch
from platoon_env.scoring import METRICS, episode_metrics
from platoon_env.suite import DEFAULT_SUITE, Suite, get_suite
from platoon_env.vector_env import PlatoonVectorEnv


@dataclass
class BenchmarkResult:
    """What a benchmark returns.

    Attributes
    ----------
    results
        Every episode (the content of `runs.csv`).
    aggregated
        The part of `results` the tables aggregate (all of it unless episodes are missing).
    missing
        What is missing, one line per run (empty for a complete benchmark).
    aggregate
        `rliable`'s estimates ([`aggregate`][baselines.benchmark.aggregation.aggregate]).
    table
        `table.md`: the aggregates and the IQM per task, in Markdown.
    rows
        `table.csv`: per algorithm and task, scores and mean raw metrics.
    output_dir
        Where the files went (`None`: nowhere).
    files
        The files written there.
    """

    results: Results
    aggregated: Results
    missing: list[str]
    aggregate: dict[str, Any]
    table: str
    rows: list[dict[str, Any]]
    output_dir: Path | None = None
    files: list[str] = field(default_factory=list)


def evaluate_task(
    policy: PlatoonPolicy, suite: Suite, task: str, seeds: Sequence[int], run: int = 1
) -> Cell:
    """Every metric ([`METRICS`][platoon_env.scoring.METRICS]) of `policy` on every seed of a
    task, as arrays of shape `(len(seeds),)`: one batch of `len(seeds)` platoons, the policy
    reset with run `run`'s policy seeds ([`Suite.policy_seeds`][platoon_env.suite.Suite])."""
    return evaluate_task_runs(policy, suite, task, {run: seeds})[run]


def evaluate_task_runs(
    policy: PlatoonPolicy, suite: Suite, task: str, seeds: Mapping[int, Sequence[int]]
) -> dict[int, Cell]:
    """[`evaluate_task`][baselines.benchmark.runner.evaluate_task] of several runs of one
    policy in one batch: `seeds` maps each run to its episode seeds, the platoons of every run
    side by side, each with its run's policy seeds. For a
    [`platoon_independent`][baselines.policy.PlatoonPolicy.platoon_independent] policy the
    cells are those of one call per run, bitwise (tested); it takes one batched episode instead
    of one per run."""
    runs = list(seeds)
    episode_seeds = [int(s) for run in runs for s in seeds[run]]
    policy_seeds = [p for run in runs for p in suite.policy_seeds(run, list(seeds[run]))]
    env = PlatoonVectorEnv(len(episode_seeds), autoreset_mode="NextStep", **suite.env_kwargs(task))
    trajectory = record_batch(env, policy, episode_seeds, policy_seed=policy_seeds)
    rows = [episode_metrics(trajectory, k, env.config) for k in range(len(episode_seeds))]
    cells, start = {}, 0
    for run in runs:
        part = rows[start : start + len(seeds[run])]
        cells[run] = {key: np.array([row[key] for row in part]) for key in METRICS}
        start += len(seeds[run])
    return cells


def check_step(policy: PlatoonPolicy, env: PlatoonVectorEnv, seed: int) -> None:
    """One step of `policy` on `env`'s first observation (one platoon, `seed`): `ValueError`
    unless it returns finite actions of shape `(1, N, 1)`."""
    obs, _ = env.reset(seed=[seed])
    env.reset_policy(policy, seed=[seed])
    actions = np.asarray(policy.act(obs))
    expected = (*obs.shape[:-1], 1)
    if actions.shape != expected:
        raise ValueError(
            f"actions of shape {actions.shape} for observations {obs.shape}; expected {expected}"
        )
    if not np.isfinite(actions).all():
        raise ValueError(f"non-finite actions {actions.ravel().tolist()}")


def check_policies(
    runs: Sequence[PolicyRun], suite: Suite, tasks: Sequence[str], seed: int
) -> None:
    """Make every run and take its check step on each task (one platoon of `seed`);
    [`PolicyError`][baselines.benchmark.policies.PolicyError] naming the run and the task on
    the first failure."""
    envs = {task: PlatoonVectorEnv(1, **suite.env_kwargs(task)) for task in tasks}
    for run in runs:
        policy = run.make()
        for task, env in envs.items():
            try:
                check_step(policy, env, seed)
            except ModuleNotFoundError:
                raise
            except Exception as err:
                shape = env.single_observation_space.shape
                raise PolicyError(
                    f"policy {run.title} fails its check step on task {task!r} (observations "
                    f"(B, N, obs_dim) = (1, {shape[0]}, {shape[1]})): {type(err).__name__}: {err}"
                ) from err


BENCHMARK_MODULES = ("rliable", "tqdm")
"""What the benchmark needs beyond the env (the extra `benchmark`)."""


def require_modules(progress: bool = True) -> None:
    """`ModuleNotFoundError` naming the install command unless `rliable` (and `tqdm` for the
    progress bar) can be imported: checked before anything runs, not after the episodes."""
    wanted = BENCHMARK_MODULES if progress else BENCHMARK_MODULES[:1]
    missing = [name for name in wanted if not _importable(name)]
    if missing:
        raise ModuleNotFoundError(
            f"the benchmark needs {' and '.join(missing)}, not installed: "
            'pip install -e ".[benchmark]"',
            name=missing[0],
        )


def _importable(name: str) -> bool:
    try:
        return importlib.util.find_spec(name) is not None
    except ImportError:
        return False


def _suite_tasks_seeds(
    suite: Suite | str, tasks: Sequence[str] | None, seeds: int | Sequence[int] | None
) -> tuple[Suite, list[str], list[int]]:
    suite = get_suite(suite) if isinstance(suite, str) else suite
    if isinstance(tasks, str):
        raise TypeError(f"tasks must be a list of task names, got {tasks!r}")
    tasks = list(tasks) if tasks else suite.task_names
    for task in tasks:
        suite.task(task)  # a ValueError naming the valid tasks
    suite.check_score_constants(tasks)
    if len(set(tasks)) != len(tasks):
        raise ValueError(f"tasks repeat: {tasks}")
    every = list(suite.eval_seeds)
    if seeds is None:
        chosen = every
    elif isinstance(seeds, (int, np.integer)) and not isinstance(seeds, bool):
        if not 1 <= seeds <= len(every):
            raise ValueError(f"n_seeds must be in [1, {len(every)}], got {seeds}")
        chosen = every[: int(seeds)]
    else:
        chosen = [int(s) for s in seeds]
        outside = [s for s in chosen if s not in every]
        if outside or not chosen or len(set(chosen)) != len(chosen):
            raise ValueError(
                f"seeds must be distinct evaluation seeds of {suite.name} "
                f"({every[0]}..{every[-1]}), got {list(seeds)}"
            )
    return suite, tasks, chosen


def run_benchmark(
    policies: Mapping[str, Any] | Sequence[str],
    suite: Suite | str = DEFAULT_SUITE,
    tasks: Sequence[str] | None = None,
    seeds: int | Sequence[int] | None = None,
    *,
    output_dir: str | Path | None = None,
    resume: bool = False,
    overwrite: bool = False,
    reps: int = 2000,
    bootstrap_seed: int = 0,
    plots: bool = True,
    progress: bool = False,
    trust_checkpoint: bool = False,
    command: str | None = None,
    torch_threads: int | None = 1,
) -> BenchmarkResult:
    """Evaluate policies on a suite and aggregate their scores.

    Parameters
    ----------
    policies
        `{label: policy}`: a registry name (`"mrac"`, `"ppo-1"`, `"sb3:runs/x"`), a
        `"path/file.py:factory"` or `"package.module:factory"` spec, an installed entry point's
        name, a `PlatoonPolicy`, a factory, a function `obs -> actions`, an SB3 model, a TorchRL
        module, or a list of those (the runs of one algorithm); or `--policies` strings. See
        [`baselines.benchmark.policies`][baselines.benchmark.policies]. The reference (`mrac`)
        is added and always runs first.
    suite
        A suite or its name.
    tasks
        A subset of the suite's tasks (default: all).
    seeds
        The first `n` evaluation seeds (an int), a list of them, or all (`None`).
    output_dir
        Write `runs.csv` (episodes as they finish), `benchmark.json`, the tables and plots
        there; `None`: write nothing.
    resume
        Continue the benchmark in `output_dir`: run only the episodes its `runs.csv` lacks.
    overwrite
        Replace an existing benchmark in `output_dir` (without it, and without `resume`, an
        existing `runs.csv` is a `ValueError`).
    reps
        Bootstrap resamples of the confidence intervals.
    bootstrap_seed
        Seed of the bootstrap.
    plots
        Write `aggregate.png` and `performance_profile.png` (with `output_dir`).
    progress
        A progress bar on stderr.
    trust_checkpoint
        Let `sb3:` / `rllib:` names load checkpoints with pickles (only files you trust).
    command
        The command line to record in `benchmark.json`.
    torch_threads
        torch's intra-op threads while the episodes run, restored afterwards (`None`: leave
        them). One is fastest for the benchmark's batches of a few dozen followers, and torch's
        default (every core) slows a recurrent policy 19x on a machine whose cores are busy
        (measured: 38 s against 2.0 s for one task of 5 seeds on 2 loaded cores). Only set when a
        policy has loaded torch.

    Returns
    -------
    BenchmarkResult
        The episodes, the aggregates and the tables.
    """
    require_modules(progress)
    suite, tasks, seeds = _suite_tasks_seeds(suite, tasks, seeds)
    check_reps(reps)  # before the episodes, not after them
    if torch_threads is not None:
        integer("torch_threads", torch_threads, 1, 1024)
    if (resume or overwrite) and output_dir is None:
        raise ValueError("resume and overwrite need an output_dir")
    runs = resolve_policies(policies, trust_checkpoint, suite.seeded_runs)
    groups: dict[str, list[str]] = {}
    for run in runs:
        groups.setdefault(run.label, []).append(run.name)
    results = empty_results(suite, tasks, seeds, groups)
    files: contextlib.AbstractContextManager[Any] = contextlib.nullcontext()
    if output_dir is not None:
        files = RunsFile(output_dir, results, runs, resume, overwrite, command)
    with files as runs_file:
        if runs_file is not None:
            fill_from_rows(results, runs_file.done)
        check_policies(runs, suite, tasks, seeds[0])
        if runs_file is not None:
            runs_file.start()
        with torch_threads_set(torch_threads):
            _evaluate(runs, results, runs_file, progress)
    return report(results, reps, bootstrap_seed, output_dir, plots)


@contextlib.contextmanager
def torch_threads_set(threads: int | None) -> Iterator[None]:
    """torch's intra-op threads set to `threads` for the block, if a policy has imported torch."""
    torch = sys.modules.get("torch")
    if threads is None or torch is None:
        yield
        return
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _batches(runs: Sequence[PolicyRun], results: Results) -> list[tuple[list[PolicyRun], str]]:
    """The episode batches still to run: `(runs, task)`, the runs of one label batched together
    when they name the same policy and it is platoon-independent (a seeded controller's runs),
    else one run per batch."""
    by_label: dict[str, list[PolicyRun]] = {}
    for run in runs:
        by_label.setdefault(run.label, []).append(run)
    batches = []
    for label_runs in by_label.values():
        same = len({r.name for r in label_runs}) == 1 and len(label_runs) > 1
        groups = [label_runs] if same and _independent(label_runs[0]) else [[r] for r in label_runs]
        for group in groups:
            for task in results.tasks:
                todo = [r for r in group if not results.present(r.label, r.run - 1, task).all()]
                if todo:
                    batches.append((todo, task))
    return batches


def _independent(run: PolicyRun) -> bool:
    return bool(getattr(run.make(), "platoon_independent", False))


def _evaluate(
    runs: Sequence[PolicyRun], results: Results, runs_file: RunsFile | None, progress: bool
) -> None:
    todo = _batches(runs, results)
    start = time.perf_counter()
    bar = _progress_bar(sum(len(group) for group, _ in todo), progress)
    try:
        for group, task in todo:
            which = ", ".join(str(r.run) for r in group)
            if bar is not None:
                bar.set_description(f"{group[0].label} run {which} {task}")
            missing = {
                r.run: np.flatnonzero(~results.present(r.label, r.run - 1, task)) for r in group
            }
            seeds = {run: [results.seeds[i] for i in idx] for run, idx in missing.items()}
            policy = group[0].make()
            try:
                cells = evaluate_task_runs(policy, results.suite, task, seeds)
            except ModuleNotFoundError:
                raise
            except Exception as err:
                kept = (
                    f"; the {results.episodes} finished episodes are in {runs_file.path}: fix "
                    "it and resume"
                    if runs_file is not None
                    else ""
                )
                title = group[0].title if len(group) == 1 else f"{group[0].label!r} runs {which}"
                raise PolicyError(
                    f"policy {title} failed on task {task!r}: {type(err).__name__}: {err}" + kept
                ) from err
            for run in group:
                record(results, run.label, run.run - 1, task, seeds[run.run], cells[run.run])
                results.evaluated += len(seeds[run.run])
                if runs_file is not None:
                    runs_file.append(
                        results.task_rows(run.label, run.run - 1, task, only=missing[run.run])
                    )
                if bar is not None:
                    bar.update()
    finally:
        results.wall_time += time.perf_counter() - start
        if bar is not None:
            bar.close()


def _progress_bar(total: int, enabled: bool) -> Any:
    if not enabled:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, unit="episode batch", dynamic_ncols=True)


def report(
    results: Results,
    reps: int = 2000,
    bootstrap_seed: int = 0,
    output_dir: str | Path | None = None,
    plots: bool = True,
) -> BenchmarkResult:
    """Aggregate the episodes of `results` (the complete part, saying what is missing) and
    write `runs.csv`, the tables and the plots to `output_dir` (if given)."""
    aggregated, missing = results.complete()
    agg = aggregate(aggregated, reps, bootstrap_seed)
    table = markdown(aggregated, agg, missing)
    rows = table_rows(aggregated, agg)
    out = BenchmarkResult(results, aggregated, missing, agg, table, rows)
    if output_dir is None:
        return out
    from baselines.benchmark.plots import plot

    directory = Path(output_dir)
    directory.mkdir(parents=True, exist_ok=True)
    write_runs(directory / RUNS_FILE, results)
    (directory / "table.md").write_text(table + "\n")
    write_csv(directory / "table.csv", rows)
    out.output_dir = directory
    out.files = [RUNS_FILE, "table.md", "table.csv"]
    for name, data in marl_eval_files(aggregated).items():
        (directory / name).write_text(json.dumps(data, indent=1) + "\n")
        out.files.append(name)
    if plots:
        out.files += plot(aggregated, agg, directory, reps, bootstrap_seed)
    return out


def report_runs(
    path: str | Path,
    suite: Suite | str | None = None,
    output_dir: str | Path | None = None,
    overwrite: bool = False,
    reps: int = 2000,
    bootstrap_seed: int = 0,
    plots: bool = True,
) -> BenchmarkResult:
    """[`report`][baselines.benchmark.runner.report] of a saved `runs.csv` (no evaluation;
    a partial file gives the tables of what it has and says what is missing)."""
    require_modules(progress=False)
    path = Path(path)
    results = load_runs(path, suite)
    if output_dir is not None:
        directory = Path(output_dir)
        target = directory / RUNS_FILE
        same = target.exists() and target.resolve() == path.resolve()
        if target.exists() and not same and not overwrite:
            raise ValueError(f"{target} exists: pass overwrite, or another output directory")
        source = path.with_name(MANIFEST_FILE)
        if not same and source.is_file():
            directory.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(source, directory / MANIFEST_FILE)
    return report(results, reps, bootstrap_seed, output_dir, plots)


def print_summary(result: BenchmarkResult, source: str | None = None) -> None:
    """The table and one line on what was run and written (the command line's output)."""
    print(result.table)
    results = result.results
    if source is not None:
        what = f"{results.episodes} episodes of {source}"
    else:
        what = f"{results.evaluated} episodes in {results.wall_time:.1f} s"
        if results.episodes > results.evaluated:
            what += f" (and {results.episodes - results.evaluated} read back)"
    if result.output_dir is not None:
        what += f"; wrote {result.output_dir}/" + ", ".join(result.files)
    print(f"\n{what}", file=sys.stdout)


def command_line() -> str:
    """How this process was started, for `benchmark.json`."""
    import shlex

    return shlex.join(["python", *sys.argv])
