"""Learning curves of training runs scored with a suite's rule: each run's checkpoints on every
task of the suite, on validation seeds, aggregated over runs and tasks with `rliable`'s
sample-efficiency curves (the IQM at each point of training with its 95 % stratified-bootstrap
interval), and the plateau test of each algorithm.

A run directory of `scripts/train.py` holds its checkpoints as `checkpoints/step_<n>/` and its
final agent at the top (all in the safe format). A curve's points are the fractions
[`FRACTIONS`][baselines.benchmark.learning.FRACTIONS] of the run's budget: at each, the
checkpoint nearest to it (the final agent at 1.0).

**Validation seeds.** [`VALIDATION_SEEDS`][baselines.benchmark.learning.VALIDATION_SEEDS] are
training-range seeds of the last run block (run seed 2047), which no reference run trains on,
never a suite's evaluation or calibration seeds: a curve does not look at the episodes the
benchmark scores.

**Plateau.** An algorithm has plateaued when its IQM score at the end of training improves on
its IQM at 80 % of the budget by less than 5 % (`(s_1.0 - s_0.8) / |s_0.8| < 0.05`).
"""

from __future__ import annotations

import csv
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from baselines.benchmark.aggregation import check_reps, global_numpy_seed
from baselines.benchmark.runner import evaluate_task, torch_threads_set
from platoon_env.scoring import seed_scores
from platoon_env.suite import MAX_TRAINING_RUN, TRAINING_BLOCK, Suite

if TYPE_CHECKING:
    from baselines.rl.cards import AgentCard

VALIDATION_SEEDS: tuple[int, ...] = tuple(MAX_TRAINING_RUN * TRAINING_BLOCK + k for k in range(5))
"""The episodes of every curve point on every task: seeds of run block 2047 (below the
evaluation seeds; no reference run uses run seed 2047)."""

FRACTIONS: tuple[float, ...] = (0.2, 0.4, 0.6, 0.8, 1.0)
"""The points of a curve, as fractions of a run's budget."""

PLATEAU_TOLERANCE = 0.05
"""The largest relative improvement of the IQM over the last 20 % of training that counts as a
plateau."""

COLUMNS = ("algo", "run", "agent_steps", "fraction", "task", "seed", "cost", "score", "diverged")
"""The columns of a curve file (one row per algorithm, run, point, task and seed)."""

_STEP = re.compile(r"step_(\d+)$")


@dataclass(frozen=True)
class CurvePoint:
    """One point of a run's curve: the agent saved after `agent_steps` agent-steps at `path`."""

    algo: str
    run: int
    fraction: float
    agent_steps: int
    path: Path


def run_card(run_dir: str | Path) -> AgentCard:
    """The card of a finished run's final agent; `ValueError` if the run has none."""
    from baselines.rl.cards import CARD_FILE, AgentCard
    from baselines.rl.storage import read_bytes

    path = Path(run_dir) / CARD_FILE
    if not path.is_file():
        raise ValueError(f"{run_dir}: no {CARD_FILE} (not a finished run)")
    return AgentCard.from_bytes(read_bytes(path), str(path))


def run_points(
    run_dir: str | Path, algo: str, run: int, fractions: Sequence[float] = FRACTIONS
) -> list[CurvePoint]:
    """The curve points of one run directory: for each fraction of the run's budget, the
    checkpoint nearest to it, and the final agent at 1.0. `ValueError` if the run has no final
    agent card or no checkpoint."""
    from baselines.rl.cards import CARD_FILE

    run_dir = Path(run_dir)
    card = run_card(run_dir)
    saved = sorted(
        (int(m.group(1)), d)
        for d in (run_dir / "checkpoints").glob("step_*")
        if (m := _STEP.search(d.name)) and (d / CARD_FILE).is_file()
    )
    if not saved:
        raise ValueError(f"{run_dir}: no checkpoints/step_<n> (train with --checkpoint-freq)")
    points = []
    for fraction in fractions:
        if fraction >= 1.0:
            points.append(CurvePoint(algo, run, 1.0, int(card.agent_steps), run_dir))
            continue
        target = fraction * card.total_timesteps
        steps, path = min(saved, key=lambda s: abs(s[0] - target))
        points.append(CurvePoint(algo, run, float(fraction), steps, path))
    return points


def reference_runs(root: str | Path) -> dict[str, list[tuple[int, Path]]]:
    """The run directories `<root>/<algo>-<k>` with a final agent, by algorithm, runs in order."""
    from baselines.rl.cards import CARD_FILE

    groups: dict[str, list[tuple[int, Path]]] = {}
    for d in sorted(Path(root).iterdir()):
        m = re.fullmatch(r"(.+)-(\d+)", d.name)
        if m and (d / CARD_FILE).is_file():
            groups.setdefault(m.group(1), []).append((int(m.group(2)), d))
    return {algo: sorted(runs) for algo, runs in sorted(groups.items())}


def evaluate_point(
    point: CurvePoint, suite: Suite, tasks: Sequence[str], seeds: Sequence[int]
) -> list[dict[str, Any]]:
    """The rows ([`COLUMNS`][baselines.benchmark.learning.COLUMNS]) of one curve point: its agent
    on every task and seed, scored by the suite's rule."""
    from baselines.registry import make_policy

    check_validation_seeds(seeds)
    policy = make_policy(f"sb3:{point.path}")
    rows = []
    for task in tasks:
        with torch_threads_set(1):  # as the benchmark plays its agents
            cell = evaluate_task(policy, suite, task, list(seeds))
        scores = seed_scores(suite, task, cell, None)
        for k, seed in enumerate(seeds):
            rows.append(
                {
                    "algo": point.algo,
                    "run": point.run,
                    "agent_steps": point.agent_steps,
                    "fraction": point.fraction,
                    "task": task,
                    "seed": int(seed),
                    "cost": float(cell["cost"][k]),
                    "score": float(scores[k]),
                    "diverged": float(cell["diverged"][k]),
                }
            )
    return rows


def check_validation_seeds(seeds: Sequence[int]) -> None:
    """`ValueError` unless every seed is a training-range seed outside every reference run's
    block (run seeds 1..2046 may train; the validation block is run 2047's)."""
    low = MAX_TRAINING_RUN * TRAINING_BLOCK
    bad = [s for s in seeds if not low <= int(s) < low + TRAINING_BLOCK]
    if not seeds or bad:
        raise ValueError(
            f"validation seeds must be in [{low}, {low + TRAINING_BLOCK}) (run block 2047), "
            f"got {list(seeds)}"
        )


def read_curves(path: str | Path) -> list[dict[str, Any]]:
    """The rows of a curve file, typed."""
    with Path(path).open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    ints, floats = ("run", "agent_steps", "seed"), ("fraction", "cost", "score", "diverged")
    return [
        {k: int(v) if k in ints else float(v) if k in floats else v for k, v in row.items()}
        for row in rows
    ]


def append_rows(path: str | Path, rows: list[dict[str, Any]]) -> None:
    """Append rows to a curve file (the header first if the file is new)."""
    path = Path(path)
    new = not path.is_file()
    with path.open("a", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=COLUMNS)
        if new:
            writer.writeheader()
        writer.writerows(rows)


@dataclass
class Curves:
    """Scores of every algorithm's runs at every curve point.

    Attributes
    ----------
    fractions
        The points, as fractions of the budget.
    tasks
        The tasks (in the order of the score arrays).
    scores
        `scores[algo]`: shape `(runs, tasks, points)`, the mean score over the validation seeds.
    steps
        `steps[algo]`: shape `(points,)`, the mean agent-steps of the runs at each point.
    """

    fractions: list[float]
    tasks: list[str]
    scores: dict[str, np.ndarray]
    steps: dict[str, np.ndarray]


def curves_from_rows(rows: Sequence[Mapping[str, Any]]) -> Curves:
    """[`Curves`][baselines.benchmark.learning.Curves] from curve rows; `ValueError` if a run
    lacks a (point, task)."""
    fractions = sorted({float(r["fraction"]) for r in rows})
    tasks = list(dict.fromkeys(r["task"] for r in rows))
    cells: dict[tuple, list[float]] = {}
    steps: dict[tuple, int] = {}
    for r in rows:
        key = (r["algo"], int(r["run"]), float(r["fraction"]))
        cells.setdefault((*key, r["task"]), []).append(float(r["score"]))
        steps[key] = int(r["agent_steps"])
    scores, mean_steps = {}, {}
    for algo in dict.fromkeys(r["algo"] for r in rows):
        runs = sorted({int(r["run"]) for r in rows if r["algo"] == algo})
        array = np.full((len(runs), len(tasks), len(fractions)), np.nan)
        for i, run in enumerate(runs):
            for j, task in enumerate(tasks):
                for k, fraction in enumerate(fractions):
                    values = cells.get((algo, run, fraction, task))
                    if values is None:
                        raise ValueError(f"{algo} run {run}: no rows at {fraction} on {task}")
                    array[i, j, k] = np.mean(values)
        scores[algo] = array
        mean_steps[algo] = np.array(
            [np.mean([steps[(algo, run, f)] for run in runs]) for f in fractions]
        )
    return Curves(fractions, tasks, scores, mean_steps)


def sample_efficiency(
    curves: Curves, reps: int = 2000, seed: int = 0
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per algorithm, the IQM score over runs and tasks at each point, shape `(points,)`, and
    its 95 % stratified-bootstrap interval, shape `(2, points)`: `rliable`'s sample-efficiency
    curve (`get_interval_estimates` on the `(runs, tasks, points)` scores)."""
    from rliable import library as rly
    from rliable import metrics as rlm

    check_reps(reps)

    def iqm(scores: np.ndarray) -> np.ndarray:
        return np.array([rlm.aggregate_iqm(scores[..., k]) for k in range(scores.shape[-1])])

    with global_numpy_seed(seed):
        point, interval = rly.get_interval_estimates(curves.scores, iqm, reps=reps)
    return {algo: (point[algo], interval[algo]) for algo in curves.scores}


def plateau(iqm: np.ndarray, fractions: Sequence[float]) -> tuple[float, bool]:
    """The relative improvement of the IQM from 80 % of the budget to the end, and whether it is
    below [`PLATEAU_TOLERANCE`][baselines.benchmark.learning.PLATEAU_TOLERANCE]."""
    fractions = list(fractions)
    if 0.8 not in fractions or 1.0 not in fractions:
        raise ValueError(f"the plateau test needs the points 0.8 and 1.0, got {fractions}")
    start, end = float(iqm[fractions.index(0.8)]), float(iqm[fractions.index(1.0)])
    gain = (end - start) / abs(start) if start != 0 else float("inf") if end > start else 0.0
    return gain, gain < PLATEAU_TOLERANCE


def plot_curves(
    curves: Curves,
    estimates: Mapping[str, tuple[np.ndarray, np.ndarray]],
    path: str | Path,
    reference: float = 1.0,
) -> None:
    """The sample-efficiency curves (IQM and 95 % CI over agent-steps, one panel per algorithm's
    own budget on a shared score axis), the reference controller's score as a line."""
    from matplotlib.figure import Figure

    from baselines.benchmark.plots import styles

    labels = list(curves.scores)
    style = styles(labels)
    fig = Figure(figsize=(3.2 * len(labels), 3.2), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, len(labels), sharey=True))
    for ax, algo in zip(axes, labels):
        iqm, ci = estimates[algo]
        steps = curves.steps[algo] / 1e6
        ax.fill_between(steps, ci[0], ci[1], color=style[algo]["color"], alpha=0.25, lw=0)
        ax.plot(steps, iqm, marker="o", ms=3.5, color=style[algo]["color"])
        ax.axhline(reference, color="k", lw=0.8, ls="--", label="reference controller")
        ax.set_title(algo, fontsize=10)
        ax.set_xlabel("agent-steps [millions]")
        ax.set_xlim(0, steps[-1] * 1.05)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("IQM score (validation seeds)")
    axes[0].legend(fontsize=8, loc="lower right")
    fig.savefig(path, dpi=120)


def evaluate_runs(
    runs: Mapping[str, Sequence[tuple[int, Path]]],
    suite: Suite,
    out: str | Path,
    tasks: Sequence[str] | None = None,
    seeds: Sequence[int] = VALIDATION_SEEDS,
    fractions: Sequence[float] = FRACTIONS,
    jobs: int = 1,
    progress: Callable[[CurvePoint], None] | None = None,
) -> list[dict[str, Any]]:
    """Evaluate every curve point of every run not yet in the curve file `out`, appending its
    rows as each point finishes (a cut run resumes where it stopped); return every row."""
    from concurrent.futures import ProcessPoolExecutor, as_completed

    check_validation_seeds(seeds)
    tasks = list(tasks) if tasks else suite.task_names
    out = Path(out)
    rows = read_curves(out) if out.is_file() else []
    done = {(r["algo"], r["run"], r["fraction"]) for r in rows}
    todo = [
        p
        for algo, algo_runs in runs.items()
        for run, run_dir in algo_runs
        for p in run_points(run_dir, algo, run, fractions)
        if (p.algo, p.run, p.fraction) not in done
    ]
    if jobs <= 1:
        for p in todo:
            append_rows(out, evaluate_point(p, suite, tasks, seeds))
            if progress:
                progress(p)
    else:
        with ProcessPoolExecutor(jobs) as pool:
            futures = {pool.submit(evaluate_point, p, suite, tasks, seeds): p for p in todo}
            for future in as_completed(futures):
                append_rows(out, future.result())
                if progress:
                    progress(futures[future])
    return read_curves(out) if out.is_file() else []


__all__ = [
    "COLUMNS",
    "FRACTIONS",
    "PLATEAU_TOLERANCE",
    "VALIDATION_SEEDS",
    "CurvePoint",
    "Curves",
    "append_rows",
    "check_validation_seeds",
    "curves_from_rows",
    "evaluate_point",
    "evaluate_runs",
    "plateau",
    "plot_curves",
    "read_curves",
    "reference_runs",
    "run_card",
    "run_points",
    "sample_efficiency",
]
