"""The episodes of a benchmark: in memory ([`Results`][baselines.benchmark.results.Results]) and
on disk (`runs.csv`, written as episodes finish, and `benchmark.json`, what was asked).

`runs.csv` has one row per (algorithm, run, task, seed): the policy's name, its score and every
raw metric ([`METRICS`][platoon_env.scoring.METRICS]). The runner appends the rows of each
(run, task) as soon as its episodes end and flushes them, so a crash or Ctrl-C keeps every
finished episode; `resume` reads them back and runs only what is missing; at the end the file
is rewritten in the canonical order (algorithm, run, task, seed), so a resumed benchmark's
files are those of an uninterrupted one. `benchmark.json` holds the suite (name and hash), the
tasks, seeds and policies asked for, the command and the versions: what to publish beside the
tables.
"""

from __future__ import annotations

import csv
import io
import json
import os
import platform
from collections.abc import Sequence
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from baselines.benchmark.policies import PolicyError, PolicyRun
from platoon_env.scoring import METRICS, REFERENCE_POLICY, V0_METRICS, seed_scores
from platoon_env.suite import DEFAULT_SUITE, Suite, get_suite

RUNS_FILE = "runs.csv"
MANIFEST_FILE = "benchmark.json"
FORMAT = "platoon-benchmark/1"
"""Format tag of `benchmark.json`."""

RUN_COLUMNS = ("algorithm", "run", "policy", "task", "seed", "score", *METRICS)
"""The columns of `runs.csv`."""
V0_RUN_COLUMNS = (*RUN_COLUMNS[:6], *V0_METRICS)
"""The columns of a `runs.csv` written before the cost and saturation (read: those are NaN)."""

Cell = dict[str, np.ndarray]
"""Metric name to an array over the seeds (NaN where an episode is missing)."""


@dataclass
class Results:
    """Raw metrics of every run of every algorithm on every task and seed.

    Attributes
    ----------
    suite
        The suite the tasks belong to.
    seeds
        The evaluation seeds (the columns of every metric array).
    tasks
        The task names.
    groups
        Algorithm label to the policy name of each run.
    metrics
        `metrics[label][run][task][metric]`: an array over `seeds` (`run` from 0); a missing
        episode is NaN in every metric, a missing (run, task) has no entry.
    wall_time
        Seconds spent evaluating.
    evaluated
        Episodes evaluated in this process (the others were read back from a file).
    """

    suite: Suite
    seeds: list[int]
    tasks: list[str]
    groups: dict[str, list[str]]
    metrics: dict[str, list[dict[str, Cell]]]
    wall_time: float = 0.0
    evaluated: int = 0

    def present(self, label: str, run: int, task: str) -> np.ndarray:
        """Which seeds have an episode, shape `(len(seeds),)` of bool."""
        cell = self.metrics[label][run].get(task)
        if cell is None:
            return np.zeros(len(self.seeds), dtype=bool)
        return ~np.isnan(cell["diverged"])

    def seed_scores(self, label: str, run: int, task: str) -> np.ndarray:
        """The score per seed (NaN where the episode or the reference's is missing), by the
        suite's rule ([`seed_scores`][platoon_env.scoring.seed_scores])."""
        scores = np.full(len(self.seeds), np.nan)
        ok = self.present(label, run, task)
        reference = None
        if label != REFERENCE_POLICY and self.suite.score_rule == "mrac-ratio":
            ok &= self.present(REFERENCE_POLICY, 0, task)
            if ok.any():
                reference = _select(self.metrics[REFERENCE_POLICY][0][task], ok)
        if ok.any():
            cell = _select(self.metrics[label][run][task], ok)
            scores[ok] = seed_scores(self.suite, task, cell, reference)
        return scores

    def score_matrix(self, label: str) -> np.ndarray:
        """Mean score over seeds, shape `(runs, tasks)`: what `rliable` aggregates."""
        return np.array(
            [
                [self.seed_scores(label, run, task).mean() for task in self.tasks]
                for run in range(len(self.groups[label]))
            ]
        )

    @property
    def episodes(self) -> int:
        """How many episodes are recorded."""
        return sum(
            int(self.present(label, run, task).sum())
            for label, names in self.groups.items()
            for run in range(len(names))
            for task in self.tasks
        )

    def rows(self) -> list[dict[str, Any]]:
        """The rows of `runs.csv` in the canonical order, only recorded episodes."""
        rows = []
        for label, names in self.groups.items():
            for run in range(len(names)):
                for task in self.tasks:
                    rows += self.task_rows(label, run, task)
        return rows

    def task_rows(
        self, label: str, run: int, task: str, only: np.ndarray | None = None
    ) -> list[dict[str, Any]]:
        """The `runs.csv` rows of one run on one task (`only`: those seeds' indices)."""
        present = self.present(label, run, task)
        if only is not None:
            mask = np.zeros_like(present)
            mask[only] = True
            present &= mask
        scores = self.seed_scores(label, run, task)
        cell = self.metrics[label][run].get(task, {})
        name = self.groups[label][run]
        return [
            {"algorithm": label, "run": run + 1, "policy": name, "task": task}
            | {"seed": seed, "score": float(scores[s])}
            | {key: float(cell[key][s]) for key in METRICS}
            for s, seed in enumerate(self.seeds)
            if present[s]
        ]

    def complete(self) -> tuple[Results, list[str]]:
        """The part that can be aggregated, and what is missing (one line per run, empty when
        every episode is there).

        Tasks are those on which the reference has every episode; a run counts if it has
        every episode of those tasks; an algorithm if one of its runs counts.
        """
        missing: list[str] = []
        reference_tasks = [
            t for t in self.tasks if self.present(REFERENCE_POLICY, 0, t).all()
        ]  # fmt: skip
        if not reference_tasks:
            raise ValueError(
                f"no task has every episode of the reference policy {REFERENCE_POLICY!r}: "
                "nothing to aggregate"
            )
        dropped = [t for t in self.tasks if t not in reference_tasks]
        if dropped:
            missing.append(
                f"tasks {dropped} left out: the reference {REFERENCE_POLICY!r} lacks episodes"
            )
        groups: dict[str, list[str]] = {}
        metrics: dict[str, list[dict[str, Cell]]] = {}
        for label, names in self.groups.items():
            for run, name in enumerate(names):
                gaps = []
                for task in self.tasks:
                    have = int(self.present(label, run, task).sum())
                    if have < len(self.seeds):
                        gaps.append(f"{task} ({have}/{len(self.seeds)} seeds)")
                counted = all(self.present(label, run, t).all() for t in reference_tasks)
                if gaps:
                    note = "" if counted else "; run left out"
                    missing.append(f"{label} run {run + 1} ({name}) lacks {', '.join(gaps)}{note}")
                if counted:
                    groups.setdefault(label, []).append(name)
                    metrics.setdefault(label, []).append(
                        {t: self.metrics[label][run][t] for t in reference_tasks}
                    )
        part = Results(self.suite, self.seeds, reference_tasks, groups, metrics)
        return part, missing


def _select(cell: Cell, mask: np.ndarray) -> Cell:
    return {key: value[mask] for key, value in cell.items()}


def empty_results(
    suite: Suite, tasks: Sequence[str], seeds: Sequence[int], groups: dict[str, list[str]]
) -> Results:
    """Results with no episode yet."""
    metrics: dict[str, list[dict[str, Cell]]] = {
        label: [{} for _ in names] for label, names in groups.items()
    }
    return Results(suite, list(seeds), list(tasks), groups, metrics)


def record(results: Results, label: str, run: int, task: str, seeds: Sequence[int], cell: Cell):
    """Put the metrics of episodes on `seeds` (arrays over them) into `results`."""
    columns = [results.seeds.index(seed) for seed in seeds]
    target = results.metrics[label][run].setdefault(
        task, {key: np.full(len(results.seeds), np.nan) for key in METRICS}
    )
    for key in METRICS:
        target[key][columns] = np.asarray(cell[key], dtype=np.float64)


# -- files ---------------------------------------------------------------------------------------


def _csv_text(rows: list[dict[str, Any]], header: bool) -> str:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=list(RUN_COLUMNS))  # "\r\n", as csv writes
    if header:
        writer.writeheader()
    writer.writerows(rows)
    return buffer.getvalue()


def write_runs(path: str | Path, results: Results) -> None:
    """`runs.csv` of every recorded episode in the canonical order (replaced atomically)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(_csv_text(results.rows(), header=True))
    os.replace(tmp, path)


def read_rows(path: str | Path) -> list[dict[str, str]]:
    """The rows of a `runs.csv` (a last line cut off by a crash mid-write is dropped)."""
    path = Path(path)
    text = path.read_text()
    if text and not text.endswith("\n"):
        text = text[: text.rfind("\n") + 1]  # an interrupted write: its row is not complete
    reader = csv.DictReader(io.StringIO(text))
    if reader.fieldnames is None:
        return []
    if tuple(reader.fieldnames) not in (RUN_COLUMNS, V0_RUN_COLUMNS):
        raise ValueError(
            f"{path}: columns {reader.fieldnames} are not those of a benchmark runs.csv "
            f"{list(RUN_COLUMNS)}"
        )
    return list(reader)


def versions() -> dict[str, str]:
    """Python and the versions of the packages that decide the numbers."""
    out = {"python": platform.python_version()}
    for dist in ("platoon-env", "numpy", "torch", "stable-baselines3", "rliable"):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            continue
    return out


def manifest(
    suite: Suite,
    tasks: Sequence[str],
    seeds: Sequence[int],
    groups: dict[str, list[str]],
    command: str | None,
) -> dict[str, Any]:
    """The content of `benchmark.json`."""
    return {
        "format": FORMAT,
        "suite": suite.name,
        "suite_sha256": suite.content_hash(),
        "tasks": list(tasks),
        "seeds": list(seeds),
        "policies": groups,
        "command": command,
        "versions": versions(),
    }


class RunsFile:
    """`runs.csv` and `benchmark.json` of a benchmark being run in `directory`.

    Making one only checks what is there (nothing is written until
    [`start`][baselines.benchmark.results.RunsFile.start]): without `resume` an existing
    `runs.csv` is an error unless `overwrite`; with `resume` its rows must belong to this
    benchmark (the same suite hash, the same policy behind each (algorithm, run), no task or
    seed outside those asked for), and become `done` (the rows read back).
    """

    def __init__(
        self,
        directory: str | Path,
        results: Results,
        runs: list[PolicyRun],
        resume: bool = False,
        overwrite: bool = False,
        command: str | None = None,
    ):
        self.directory = Path(directory)
        self.path = self.directory / RUNS_FILE
        self.results = results
        self.command = command
        self.done: list[dict[str, str]] = []
        self._file: Any = None
        if self.path.exists():
            if resume:
                self.done = self._check_resume(results, runs)
            elif not overwrite:
                raise ValueError(
                    f"{self.path} exists: pass resume to continue that benchmark, overwrite "
                    "to start afresh, or another output directory"
                )
        elif resume:
            raise ValueError(f"nothing to resume: {self.path} does not exist")

    def start(self) -> None:
        """Write `benchmark.json` and the rows read back (an interrupted last line is gone),
        then keep `runs.csv` open to append."""
        results = self.results
        self.directory.mkdir(parents=True, exist_ok=True)
        text = json.dumps(
            manifest(results.suite, results.tasks, results.seeds, results.groups, self.command),
            indent=1,
        )
        (self.directory / MANIFEST_FILE).write_text(text + "\n")
        self.path.write_text(_csv_text([dict(r) for r in self.done], header=True))
        self._file = self.path.open("a", newline="")

    def _check_resume(self, results: Results, runs: list[PolicyRun]) -> list[dict[str, str]]:
        old = self.directory / MANIFEST_FILE
        if old.is_file():
            recorded = json.loads(old.read_text())
            if recorded.get("suite_sha256") != results.suite.content_hash():
                raise ValueError(
                    f"{self.path} holds episodes of suite {recorded.get('suite')} "
                    f"(sha256 {str(recorded.get('suite_sha256'))[:16]}), not of "
                    f"{results.suite.name} as defined now: resume needs the same suite"
                )
        names = {(r.label, r.run): r.name for r in runs}
        seen = set()
        rows = read_rows(self.path)
        for row in rows:
            key = (row["algorithm"], int(row["run"]))
            if key not in names:
                raise ValueError(
                    f"{self.path} has episodes of {key[0]!r} run {key[1]}, which this benchmark "
                    "does not run: resume with the same policies (or more), see "
                    f"{MANIFEST_FILE}"
                )
            if row["policy"] != names[key]:
                raise PolicyError(
                    f"{self.path}: {key[0]!r} run {key[1]} was {row['policy']!r}, now "
                    f"{names[key]!r}: resume needs the same policy behind each label and run"
                )
            if row["task"] not in results.tasks or int(row["seed"]) not in results.seeds:
                raise ValueError(
                    f"{self.path} has an episode of task {row['task']!r}, seed {row['seed']}, "
                    "which this benchmark does not ask for: resume with the same tasks and "
                    "seeds (or more)"
                )
            cell = (*key, row["task"], int(row["seed"]))
            if cell in seen:
                raise ValueError(f"{self.path}: episode {cell} appears twice")
            seen.add(cell)
        return rows

    def append(self, rows: list[dict[str, Any]]) -> None:
        """Append rows and push them to disk (they survive a crash from here on)."""
        self._file.write(_csv_text(rows, header=False))
        self._file.flush()
        os.fsync(self._file.fileno())

    def close(self) -> None:
        if self._file is not None:
            self._file.close()

    def __enter__(self) -> RunsFile:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def fill_from_rows(results: Results, rows: list[dict[str, str]]) -> None:
    """Put the episodes of `runs.csv` rows into `results` (their labels, runs, tasks and seeds
    must be in it)."""
    for row in rows:
        run = int(row["run"]) - 1
        label, task, seed = row["algorithm"], row["task"], int(row["seed"])
        if not 0 <= run < len(results.groups.get(label, [])):
            raise ValueError(f"an episode of {label!r} run {run + 1}, not in {results.groups}")
        if task not in results.tasks or seed not in results.seeds:
            raise ValueError(f"an episode of task {task!r}, seed {seed}, not asked for")
        cell = {key: np.array([float(row.get(key, "nan"))]) for key in METRICS}
        record(results, label, run, task, [seed], cell)


def load_runs(path: str | Path, suite: Suite | str | None = None) -> Results:
    """The [`Results`][baselines.benchmark.results.Results] of a `runs.csv` (no evaluation).

    With the `benchmark.json` beside it, what was asked for (tasks, seeds, policies) comes from
    there, so the results know what is missing; without it (a file from elsewhere), from the
    rows. The suite is the one the manifest names (its hash checked), else `suite`.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no runs file {path}")
    rows = read_rows(path)
    if not rows:
        raise ValueError(f"{path}: no episodes")
    manifest_path = path.with_name(MANIFEST_FILE)
    if manifest_path.is_file():
        recorded = json.loads(manifest_path.read_text())
        chosen = get_suite(recorded["suite"])
        if recorded.get("suite_sha256") != chosen.content_hash():
            raise ValueError(
                f"{path} was made with {chosen.name} sha256 {recorded['suite_sha256'][:16]}, "
                f"which differs from its definition now ({chosen.content_hash()[:16]})"
            )
        tasks, seeds = recorded["tasks"], [int(s) for s in recorded["seeds"]]
        groups = {label: list(names) for label, names in recorded["policies"].items()}
    else:
        if suite is None:
            suite = DEFAULT_SUITE  # a file without its manifest: the default suite's
        chosen = get_suite(suite) if isinstance(suite, str) else suite
        tasks = list(dict.fromkeys(r["task"] for r in rows))
        seeds = list(dict.fromkeys(int(r["seed"]) for r in rows))
        groups = {}
        for r in rows:
            names = groups.setdefault(r["algorithm"], [])
            while len(names) < int(r["run"]):
                names.append("")
            names[int(r["run"]) - 1] = r["policy"]
    if REFERENCE_POLICY not in groups:
        raise ValueError(f"{path}: no {REFERENCE_POLICY} episodes (the normalizer)")
    results = empty_results(chosen, tasks, seeds, groups)
    fill_from_rows(results, rows)
    return results
