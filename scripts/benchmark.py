"""The benchmark protocol: policies x suite tasks x evaluation seeds -> normalized scores with
stratified-bootstrap confidence intervals (the score: docs/model.md; the protocol:
docs/benchmark.md).

Every policy runs every task of a suite (:mod:`platoon_env.suite`, ``PlatoonSuite-v0`` by
default) on the task's fixed evaluation seeds, all seeds of a task at once in the batched env, at
the control period over the suite's horizon (a learned agent decides every ``decision_period``
control periods of its card and holds its action in between). Per (task, seed) the normalized
score is ``IAE_track(mrac) / IAE_track(policy)`` (:mod:`platoon_env.scoring`: MRAC = 1, higher
is better, a diverged run 0). Per training run and task the score is the mean over the seeds;
``rliable`` (Agarwal et al. 2021) aggregates the (runs x tasks) matrix of each algorithm: IQM,
mean, optimality gap (to 1, the MRAC) with 95 % stratified-bootstrap confidence intervals, the
probability of improvement over the MRAC per task and over all tasks, and a performance
profile.

Policies (``--policies``) are registry names (:func:`baselines.make_policy`) or groups of
independent training runs of one algorithm:

* ``NAME``: one policy, e.g. ``mrac``, ``zero``, ``sb3:runs/my_run``;
* ``LABEL=SPEC,SPEC,...``: several runs under one label, e.g.
  ``ppo=sb3:runs/ppo_s1,sb3:runs/ppo_s2``;
* ``LABEL=DIRECTORY/``: every agent directory (with an ``agent.json``) in ``DIRECTORY``;
* ``shipped``: every group of shipped agents (``agents/<algo>-<k>`` under the label ``<algo>``).

The MRAC (the normalizer) is always evaluated. Examples::

    python scripts/benchmark.py                                   # the README table
    python scripts/benchmark.py --policies mrac zero my=runs/ --tasks paper random

Output (``--output-dir``): ``table.md`` (aggregates and per-task IQM), ``table.csv`` (per
algorithm and task: scores and the mean raw metrics), ``runs.csv`` (one row per run, task and
seed, every metric), ``marl_eval.json`` (``marl-eval``'s raw format: environment -> task ->
algorithm -> run -> metrics), ``aggregate.png`` and ``performance_profile.png``.
"""

from __future__ import annotations

import contextlib
import csv
import json
import re
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cli
import numpy as np

from platoon_env.recording import record_batch
from platoon_env.scoring import METRICS, episode_metrics, normalized_score
from platoon_env.suite import DEFAULT_SUITE, Suite, get_suite
from platoon_env.vector_env import PlatoonVectorEnv

REFERENCE = "mrac"
"""The normalizer of every score."""

AGGREGATES = ("IQM", "Mean", "Optimality Gap")


@dataclass
class Args:
    """Benchmark settings."""

    policies: tuple[str, ...] = ("mrac", "zero", "nominal", "oracle", "shipped")
    """policies and groups of runs: NAME, LABEL=SPEC[,SPEC...], LABEL=DIRECTORY/, shipped"""
    suite: str = DEFAULT_SUITE
    """the task suite"""
    tasks: tuple[str, ...] = ()
    """a subset of the suite's tasks (default: all)"""
    n_seeds: int | None = None
    """the first n evaluation seeds of each task (default: all)"""
    reps: int = 2000
    """bootstrap resamples of the confidence intervals"""
    bootstrap_seed: int = 0
    """seed of the bootstrap (the intervals are reproducible)"""
    output_dir: str = "outputs/benchmark"
    """where the tables, JSON and plots go"""
    plots: bool = True
    """write aggregate.png and performance_profile.png"""
    progress: bool = True
    """a progress bar on stderr"""
    trust_checkpoint: bool = False
    """load SB3-native or RLlib checkpoints (their pickles run code: only files you trust)"""
    from_runs: str | None = None
    """aggregate and plot the episodes of an earlier run's runs.csv instead of evaluating
    (--policies, --tasks and --n-seeds are then those of the file)"""


# -- which policies ------------------------------------------------------------------------------


def shipped_groups() -> dict[str, list[str]]:
    """Shipped agents named ``<algo>-<k>`` grouped under ``<algo>`` (others alone)."""
    from baselines.rl.cards import shipped_agents

    groups: dict[str, list[str]] = {}
    for name in sorted(shipped_agents(), key=_natural):
        match = re.fullmatch(r"(.+)-(\d+)", name)
        groups.setdefault(match.group(1) if match else name, []).append(name)
    return groups


def _natural(name: str) -> list[Any]:
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", name)]


def parse_groups(specs: tuple[str, ...] | list[str]) -> dict[str, list[str]]:
    """``--policies`` entries -> {label: [registry name of each run]}, MRAC first."""
    groups: dict[str, list[str]] = {REFERENCE: [REFERENCE]}
    for spec in specs:
        if spec == "shipped":
            for label, runs in shipped_groups().items():
                _add(groups, label, runs)
            continue
        label, sep, rest = spec.partition("=")
        if not sep:
            if spec != REFERENCE:
                _add(groups, spec, [spec])
            continue
        if not label or not rest:
            raise ValueError(f"a policy group is LABEL=SPEC[,SPEC...] or LABEL=DIR/, got {spec!r}")
        if rest.endswith("/"):
            directory = Path(rest)
            if not directory.is_dir():
                raise FileNotFoundError(f"{spec!r}: no directory {directory}")
            runs = [
                f"sb3:{d}" for d in sorted(directory.iterdir(), key=lambda p: _natural(p.name))
                if (d / "agent.json").is_file()
            ]  # fmt: skip
            if not runs:
                raise ValueError(f"{spec!r}: {directory} holds no agent directory (agent.json)")
        else:
            runs = [r for r in rest.split(",") if r]
        _add(groups, label, runs)
    return groups


def _add(groups: dict[str, list[str]], label: str, runs: list[str]) -> None:
    if label in groups:
        raise ValueError(f"policy label {label!r} appears twice in --policies")
    groups[label] = runs


# -- evaluation ----------------------------------------------------------------------------------


def evaluate(name: str, suite: Suite, task: str, seeds: list[int], trust: bool = False) -> dict:
    """Every metric (:data:`platoon_env.scoring.METRICS`) of policy ``name`` on every seed of a
    task, as arrays of shape ``(len(seeds),)``."""
    from baselines import make_policy

    trusted = {"trust_checkpoint": True} if trust and name.startswith(("sb3:", "rllib:")) else {}
    policy = make_policy(name, **trusted)
    env = PlatoonVectorEnv(len(seeds), autoreset_mode="NextStep", **suite.env_kwargs(task))
    trajectory = record_batch(env, policy, seeds, policy_seed=list(seeds))
    bound = env.config.divergence_bound
    rows = [episode_metrics(trajectory, k, bound) for k in range(len(seeds))]
    return {key: np.array([row[key] for row in rows]) for key in METRICS}


@dataclass
class Results:
    """Raw metrics and scores of every run of every group on every task."""

    suite: Suite
    seeds: list[int]
    tasks: list[str]
    groups: dict[str, list[str]]
    metrics: dict[str, list[dict[str, dict[str, np.ndarray]]]]  # label -> run -> task -> metric
    wall_time: float = 0.0

    def seed_scores(self, label: str, run: int, task: str) -> np.ndarray:
        """Normalized score per seed, shape (n_seeds,) (the MRAC: 1, the unit)."""
        if label == REFERENCE:
            return np.ones(len(self.seeds))
        ours = self.metrics[label][run][task]
        reference = self.metrics[REFERENCE][0][task]["tracking_iae"]
        return normalized_score(
            reference, ours["tracking_iae"], ours["diverged"] > 0, cap=self.suite.score_cap
        )

    def score_matrix(self, label: str) -> np.ndarray:
        """Mean score over seeds, shape (runs, tasks): what ``rliable`` aggregates."""
        return np.array(
            [
                [self.seed_scores(label, run, task).mean() for task in self.tasks]
                for run in range(len(self.groups[label]))
            ]
        )


def run_benchmark(args: Args) -> Results:
    suite = get_suite(args.suite)
    tasks = list(args.tasks) or suite.task_names
    for task in tasks:
        suite.task(task)  # a ValueError naming the valid tasks
    seeds = list(suite.eval_seeds)
    if args.n_seeds is not None:
        if not 1 <= args.n_seeds <= len(seeds):
            raise ValueError(f"n_seeds must be in [1, {len(seeds)}], got {args.n_seeds}")
        seeds = seeds[: args.n_seeds]
    if args.reps < 1:
        raise ValueError(f"reps must be >= 1, got {args.reps}")
    groups = parse_groups(args.policies)
    jobs = [(label, k, name) for label, runs in groups.items() for k, name in enumerate(runs)]
    metrics: dict[str, list[dict]] = {label: [{} for _ in runs] for label, runs in groups.items()}
    start = time.perf_counter()
    bar = _progress(len(jobs) * len(tasks), args.progress)
    for label, k, name in jobs:
        for task in tasks:
            if bar is not None:
                bar.set_description(f"{label} run {k + 1} {task}")
            metrics[label][k][task] = evaluate(name, suite, task, seeds, args.trust_checkpoint)
            if bar is not None:
                bar.update()
    if bar is not None:
        bar.close()
    return Results(suite, seeds, tasks, groups, metrics, time.perf_counter() - start)


def load_runs(path: str | Path, suite: Suite) -> Results:
    """The :class:`Results` of a ``runs.csv`` written by this script (no evaluation)."""
    with Path(path).open() as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise ValueError(f"{path}: no episodes")
    tasks = list(dict.fromkeys(r["task"] for r in rows))
    seeds = list(dict.fromkeys(int(r["seed"]) for r in rows))
    column = {seed: k for k, seed in enumerate(seeds)}
    groups: dict[str, list[str]] = {}
    for r in rows:
        runs = groups.setdefault(r["algorithm"], [])
        if int(r["run"]) > len(runs):
            runs.append(r["policy"])
    if REFERENCE not in groups:
        raise ValueError(f"{path}: no {REFERENCE} episodes (the normalizer)")
    metrics: dict[str, list[dict]] = {
        label: [{t: {k: np.full(len(seeds), np.nan) for k in METRICS} for t in tasks} for _ in runs]
        for label, runs in groups.items()
    }
    for r in rows:
        cell = metrics[r["algorithm"]][int(r["run"]) - 1][r["task"]]
        for key in METRICS:
            cell[key][column[int(r["seed"])]] = float(r[key])
    return Results(suite, seeds, tasks, groups, metrics)


def _progress(total: int, enabled: bool) -> Any:
    if not enabled:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, unit="episode batch", dynamic_ncols=True)


# -- aggregation (rliable) -----------------------------------------------------------------------


def aggregate(results: Results, reps: int, seed: int) -> dict[str, Any]:
    """Point estimates and 95 % stratified-bootstrap intervals of IQM, mean and optimality gap
    per algorithm, per-task IQM, and the probability of improvement over the MRAC (per task
    and over all), all from ``rliable``."""
    with _global_numpy_seed(seed):
        return _aggregate(results, reps)


@contextlib.contextmanager
def _global_numpy_seed(seed: int) -> Iterator[None]:
    """Seed numpy's global generator for the block, then restore it: rliable 1.2's stratified
    bootstrap draws its resamples from ``np.random.choice`` and ignores ``random_state``, so
    without this the intervals would change from run to run."""
    state = np.random.get_state()  # noqa: NPY002 (the global generator is what rliable uses)
    np.random.seed(seed)  # noqa: NPY002
    try:
        yield
    finally:
        np.random.set_state(state)  # noqa: NPY002


def _aggregate(results: Results, reps: int) -> dict[str, Any]:
    from rliable import library as rly
    from rliable import metrics as rlm

    scores = {label: results.score_matrix(label) for label in results.groups}
    tasks = results.tasks

    # One bootstrap per quantity family: every estimate of an algorithm comes from the same
    # resamples (runs resampled within each task: a per-task column's resamples are distributed
    # as those of a bootstrap of that task alone).
    def aggregates(x: np.ndarray) -> np.ndarray:
        per_task = [rlm.aggregate_iqm(x[:, [j]]) for j in range(len(tasks))]
        overall = [rlm.aggregate_iqm(x), rlm.aggregate_mean(x), rlm.aggregate_optimality_gap(x)]
        return np.array(overall + per_task)

    def improvement(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        per_task = [rlm.probability_of_improvement(x[:, [j]], y[:, [j]]) for j in range(len(tasks))]
        return np.array([rlm.probability_of_improvement(x, y), *per_task])

    point, interval = rly.get_interval_estimates(scores, aggregates, reps=reps)

    def estimate(label: str, k: int) -> tuple[float, list[float]]:
        return float(point[label][k]), interval[label][:, k].tolist()

    n = len(AGGREGATES)
    per_task = {
        task: {label: estimate(label, n + j) for label in scores} for j, task in enumerate(tasks)
    }
    reference = scores[REFERENCE]
    pairs = {label: (x, reference) for label, x in scores.items() if label != REFERENCE}
    poi_point, poi_interval = (
        rly.get_interval_estimates(pairs, improvement, reps=reps) if pairs else ({}, {})
    )
    probability = {
        label: {
            name: (float(poi_point[label][k]), poi_interval[label][:, k].tolist())
            for k, name in enumerate(["all", *tasks])
        }
        for label in pairs
    }
    return {
        "scores": scores,
        "aggregates": {
            label: {name: estimate(label, i) for i, name in enumerate(AGGREGATES)}
            for label in scores
        },
        "per_task_iqm": per_task,
        "probability_of_improvement": probability,
    }


# -- output --------------------------------------------------------------------------------------


def _ci(value: tuple[float, list[float]]) -> str:
    p, (lo, hi) = value
    return f"{p:.2f} [{lo:.2f}, {hi:.2f}]"


def markdown(results: Results, agg: dict[str, Any]) -> str:
    suite = results.suite
    labels = list(results.groups)
    lines = [
        f"Suite `{suite.name}` (sha256 {suite.content_hash()[:16]}), {len(results.tasks)} tasks "
        f"x {len(results.seeds)} evaluation seeds, {suite.horizon:g} s episodes. Normalized "
        f"score = IAE_track(mrac) / IAE_track(policy) per task and seed (MRAC = 1, a diverged "
        f"run 0, at most {suite.score_cap:g}); point estimate [95 % stratified-bootstrap CI "
        f"over runs, {_reps(agg)} resamples].",
        "",
        "| algorithm | runs | IQM | mean | optimality gap | P(better than MRAC) |",
        "|---|---|---|---|---|---|",
    ]
    for label in labels:
        a = agg["aggregates"][label]
        poi = agg["probability_of_improvement"].get(label)
        lines.append(
            f"| {label} | {len(results.groups[label])} | {_ci(a['IQM'])} | {_ci(a['Mean'])} | "
            f"{_ci(a['Optimality Gap'])} | {_ci(poi['all']) if poi else '-'} |"
        )
    lines += ["", "IQM score per task [95 % CI]; in brackets below it, the fraction of diverged "
              "episodes where any diverged:", ""]  # fmt: skip
    lines.append("| task | " + " | ".join(labels) + " |")
    lines.append("|---|" + "---|" * len(labels))
    for task in results.tasks:
        cells = []
        for label in labels:
            cell = _ci(agg["per_task_iqm"][task][label])
            diverged = np.mean([m[task]["diverged"].mean() for m in results.metrics[label]])
            if diverged > 0:
                cell += f" ({diverged:.0%} div.)"
            cells.append(cell)
        lines.append(f"| `{task}` | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _reps(agg: dict[str, Any]) -> int:
    return agg.get("reps", 0)


def table_rows(results: Results, agg: dict[str, Any]) -> list[dict[str, Any]]:
    """Per algorithm and task: IQM score, its CI, P(improvement) and mean raw metrics."""
    rows = []
    for label in results.groups:
        for j, task in enumerate(results.tasks):
            iqm, (lo, hi) = agg["per_task_iqm"][task][label]
            row: dict[str, Any] = {
                "algorithm": label,
                "task": task,
                "runs": len(results.groups[label]),
                "score_iqm": iqm,
                "score_ci_low": lo,
                "score_ci_high": hi,
                "score_mean": float(agg["scores"][label][:, j].mean()),
            }
            poi = agg["probability_of_improvement"].get(label)
            row["p_improvement"] = poi[task][0] if poi else float("nan")
            for key in METRICS:
                values = np.concatenate([m[task][key] for m in results.metrics[label]])
                finite = values[np.isfinite(values)]
                row[key] = float(finite.mean()) if finite.size else float("nan")
            rows.append(row)
    return rows


def run_rows(results: Results) -> list[dict[str, Any]]:
    rows = []
    for label, runs in results.groups.items():
        for k, name in enumerate(runs):
            for task in results.tasks:
                scores = results.seed_scores(label, k, task)
                m = results.metrics[label][k][task]
                for s, seed in enumerate(results.seeds):
                    row = {"algorithm": label, "run": k + 1, "policy": name, "task": task}
                    row |= {"seed": seed, "score": float(scores[s])}
                    row |= {key: float(m[key][s]) for key in METRICS}
                    rows.append(row)
    return rows


MARL_EVAL_METRICS = ("normalized_score", "tracking_iae", "return", "energy", "diverged")
"""Per-episode metrics of the JSON (always finite, as marl-eval needs)."""


def marl_eval(results: Results) -> dict[str, Any]:
    """``marl-eval``'s raw format (environment -> task -> algorithm -> run -> step -> metric
    lists, plus ``absolute_metrics``), one evaluation step per run (the final agent)."""
    env: dict[str, Any] = {}
    for task in results.tasks:
        env[task] = {}
        for label, runs in results.groups.items():
            env[task][label] = {}
            for k, name in enumerate(runs):
                m = results.metrics[label][k][task]
                values = {
                    "normalized_score": results.seed_scores(label, k, task).tolist(),
                    **{key: m[key].tolist() for key in MARL_EVAL_METRICS[1:]},
                }
                env[task][label][f"run_{k + 1}"] = {
                    "step_1": {"step_count": _agent_steps(name), **values},
                    "absolute_metrics": values,
                }
    return {results.suite.name: env}


def _agent_steps(name: str) -> int:
    """Training budget of a learned run (0 for a controller)."""
    from baselines.rl.cards import AGENTS_DIR

    path = None
    if name.startswith("sb3:"):
        path = Path(name[4:])
    elif (AGENTS_DIR / name / "agent.json").is_file():
        path = AGENTS_DIR / name
    if path is None or not (path / "agent.json").is_file():
        return 0
    return int(json.loads((path / "agent.json").read_text()).get("agent_steps", 0))


def write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def plot(results: Results, agg: dict[str, Any], out: Path, reps: int, seed: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from rliable import library as rly
    from rliable import plot_utils

    labels = list(results.groups)
    point = {k: np.array([agg["aggregates"][k][m][0] for m in AGGREGATES]) for k in labels}
    interval = {k: np.array([agg["aggregates"][k][m][1] for m in AGGREGATES]).T for k in labels}
    palette = plt.get_cmap("tab10")  # one color per algorithm, the same in both plots
    colors = {label: palette(k % 10) for k, label in enumerate(labels)}
    fig, _ = plot_utils.plot_interval_estimates(
        point, interval, metric_names=list(AGGREGATES), algorithms=labels, colors=colors,
        xlabel="Normalized score (MRAC = 1)",
    )  # fmt: skip
    fig.savefig(out / "aggregate.png", dpi=120, bbox_inches="tight")
    plt.close(fig)
    scores = agg["scores"]
    top = max(2.0, float(np.nanmax([x.max() for x in scores.values()])))
    taus = np.linspace(0.0, top, 101)
    with _global_numpy_seed(seed):
        profiles, cis = rly.create_performance_profile(scores, taus, reps=min(reps, 2000))
    fig, ax = plt.subplots(figsize=(7, 4))
    plot_utils.plot_performance_profiles(
        profiles, taus, performance_profile_cis=cis, ax=ax, colors=colors,
        xlabel=r"Normalized score $\tau$ (MRAC = 1)",
        ylabel=r"Fraction of (run, task) with score $> \tau$",
    )  # fmt: skip
    ax.axvline(1.0, color="0.5", lw=0.8, ls="--")
    lines = ax.get_lines()[: len(labels)]  # one per algorithm, in order (not the CI bands)
    ax.legend(lines, labels, loc="upper right", fontsize=8)
    fig.savefig(out / "performance_profile.png", dpi=120, bbox_inches="tight")
    plt.close(fig)


def main(args: Args) -> dict[str, Any]:
    if args.from_runs is not None:
        results = load_runs(args.from_runs, get_suite(args.suite))
    else:
        results = run_benchmark(args)
    agg = aggregate(results, args.reps, args.bootstrap_seed)
    agg["reps"] = args.reps
    out = Path(args.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    table = markdown(results, agg)
    (out / "table.md").write_text(table + "\n")
    write_csv(out / "table.csv", table_rows(results, agg))
    write_csv(out / "runs.csv", run_rows(results))
    (out / "marl_eval.json").write_text(json.dumps(marl_eval(results), indent=1) + "\n")
    if args.plots:
        plot(results, agg, out, args.reps, args.bootstrap_seed)
    print(table)
    episodes = (
        sum(len(r) for r in results.groups.values()) * len(results.tasks) * len(results.seeds)
    )
    source = (
        f"{episodes} episodes of {args.from_runs}" if args.from_runs is not None
        else f"{episodes} episodes in {results.wall_time:.1f} s"
    )  # fmt: skip
    print(
        f"\n{source}; wrote {out}/table.md, table.csv, "
        "runs.csv, marl_eval.json" + (", aggregate.png, performance_profile.png" if args.plots
                                       else "")
    )  # fmt: skip
    return {"results": results, "aggregate": agg}


if __name__ == "__main__":
    cli.run(main, Args)
