"""The tables of a benchmark: `table.md`, `table.csv` and `marl_eval.json`."""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import numpy as np

from baselines.benchmark.results import Results
from platoon_env.scoring import METRICS, REFERENCE_POLICY

MARL_EVAL_METRICS = (
    "normalized_score", "tracking_iae", "cost", "saturation", "return", "energy", "diverged"
)  # fmt: skip
"""Per-episode metrics of `marl_eval.json` (always finite, as marl-eval needs)."""


def _ci(value: tuple[float, list[float]]) -> str:
    p, (lo, hi) = value
    return f"{p:.2f} [{lo:.2f}, {hi:.2f}]"


def _score_sentence(results: Results, reps: int) -> str:
    suite = results.suite
    head = (
        f"Suite `{suite.name}` (sha256 {suite.content_hash()[:16]}), {len(results.tasks)} tasks "
        f"x {len(results.seeds)} evaluation seeds, {suite.horizon:g} s episodes."
    )
    if suite.score_rule == "log-cost":
        rule = (
            "Score = log(J_floor / J) / log(J_floor / J_ref) per task and seed, J = tracking "
            "IAE + effort (completed to the horizon), constants frozen in the suite (0: "
            "diverged at once, 1: the reference controller's median cost, no cap)"
        )
    else:
        rule = (
            f"Normalized score = IAE_track({REFERENCE_POLICY}) / IAE_track(policy) per task and "
            f"seed (MRAC = 1, a diverged run 0, at most {suite.score_cap:g})"
        )
    return (
        f"{head} {rule}; point estimate [95 % stratified-bootstrap CI over runs, {reps} resamples]."
    )


def markdown(results: Results, agg: dict[str, Any], missing: list[str] | None = None) -> str:
    """`table.md`: the suite and its hash, the aggregates with CIs per algorithm (over all
    tasks, and per tier where the suite has several), the IQM per task; for a partial
    benchmark, first what is missing."""
    labels = list(results.groups)
    lines = []
    if missing:
        lines += ["**Partial results**: aggregated over what every counted run has; missing:", ""]
        lines += [f"- {line}" for line in missing] + [""]
    lines += [_score_sentence(results, agg.get("reps", 0)), ""]
    tiers = agg.get("tiers", {"all": agg["aggregates"]})
    tier_tasks = agg.get("tier_tasks", {"all": results.tasks})
    for tier, by_label in tiers.items():
        if len(tiers) > 1:
            lines += [f"**{tier}** ({len(tier_tasks[tier])} tasks):", ""]
        lines += [
            "| algorithm | runs | IQM | mean | median | optimality gap | P(better than MRAC) |",
            "|---|---|---|---|---|---|---|",
        ]
        for label in labels:
            a = by_label[label]
            poi = agg["probability_of_improvement"].get(label)
            lines.append(
                f"| {label} | {len(results.groups[label])} | {_ci(a['IQM'])} | {_ci(a['Mean'])} "
                f"| {_ci(a['Median'])} | {_ci(a['Optimality Gap'])} | "
                f"{_ci(poi[tier]) if poi else '-'} |"
            )
        lines.append("")
    lines += ["IQM score per task [95 % CI]; below it, the fraction of diverged episodes where "
              "any diverged, and the mean saturation (share of periods at u_max) where above "
              "1 %:", ""]  # fmt: skip
    lines.append("| task | " + " | ".join(labels) + " |")
    lines.append("|---|" + "---|" * len(labels))
    for task in results.tasks:
        cells = []
        for label in labels:
            cell = _ci(agg["per_task_iqm"][task][label])
            diverged = np.mean([m[task]["diverged"].mean() for m in results.metrics[label]])
            if diverged > 0:
                cell += f" ({diverged:.0%} div.)"
            saturation = np.concatenate([m[task]["saturation"] for m in results.metrics[label]])
            saturation = saturation[np.isfinite(saturation)]  # NaN in v0 files
            if saturation.size and saturation.mean() > 0.01:
                cell += f" ({saturation.mean():.0%} sat.)"
            cells.append(cell)
        lines.append(f"| `{task}` | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def table_rows(results: Results, agg: dict[str, Any]) -> list[dict[str, Any]]:
    """`table.csv`: per algorithm and task, the IQM score, its CI, P(improvement) and the
    mean raw metrics."""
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


def marl_eval(results: Results, labels: list[str] | None = None) -> dict[str, Any]:
    """`marl-eval`'s raw format (environment -> task -> algorithm -> run -> step -> metric
    lists, plus `absolute_metrics`), one evaluation step per run (the final agent), for the
    algorithms `labels` (default: all; marl-eval reads the run count of the first algorithm
    and assumes it for every algorithm, so give it labels with equal run counts:
    [`marl_eval_files`][baselines.benchmark.tables.marl_eval_files])."""
    env: dict[str, Any] = {}
    chosen = list(results.groups) if labels is None else labels
    for task in results.tasks:
        env[task] = {}
        for label in chosen:
            env[task][label] = {}
            for k, name in enumerate(results.groups[label]):
                m = results.metrics[label][k][task]
                values = {
                    "normalized_score": results.seed_scores(label, k, task).tolist(),
                    **{key: np.nan_to_num(m[key]).tolist() for key in MARL_EVAL_METRICS[1:]},
                }
                env[task][label][f"run_{k + 1}"] = {
                    "step_1": {"step_count": agent_steps(name), **values},
                    "absolute_metrics": values,
                }
    return {results.suite.name: env}


def marl_eval_files(results: Results) -> dict[str, dict[str, Any]]:
    """marl-eval files with equal run counts per algorithm in each: `marl_eval.json` holds the
    algorithms with as many runs as the reference (the MRAC first), `marl_eval_<k>_runs.json`
    those with `k` runs (e.g. the deterministic controllers, one run each)."""
    by_count: dict[int, list[str]] = {}
    for label, names in results.groups.items():
        by_count.setdefault(len(names), []).append(label)
    reference = len(results.groups[REFERENCE_POLICY])
    files = {}
    for count, labels in by_count.items():
        name = "marl_eval.json" if count == reference else f"marl_eval_{count}_runs.json"
        files[name] = marl_eval(results, labels)
    return files


def agent_steps(name: str) -> int:
    """Training budget of a learned run from its card (0 for a controller or an object)."""
    from baselines.rl.cards import AGENTS_DIR, CARD_FILE

    path = None
    if name.startswith("sb3:"):
        path = Path(name[4:])
    elif name and (AGENTS_DIR / name / CARD_FILE).is_file():
        path = AGENTS_DIR / name
    if path is None or not (path / CARD_FILE).is_file():
        return 0
    return int(json.loads((path / CARD_FILE).read_text()).get("agent_steps", 0))


def write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    """Rows with the same keys as a CSV file."""
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
