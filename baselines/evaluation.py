"""Evaluation of any policies on any scenarios: policies x scenarios x seeds -> a metrics table
(Markdown and CSV) and plots; `scripts/evaluate.py` is its command line. (The benchmark
protocol, fixed tasks and normalized scores with confidence intervals, is
`baselines.benchmark`.)

Every policy, learned or not, runs in the env at its control period (`action_repeat = 1`) over
the same physical horizon (40 s by default) with the same seeds, and every metric is computed at
that control period from the recorded trajectory (`platoon_env.metrics`). A learned agent
decides every `decision_period` control periods (its own, from its `agent.json`) and holds its
action in between (`baselines.rl.sb3_policy.SB3Policy`). The default seeds (20000 +) are
never used in training (`scripts/train.py` seeds platoon `b` with `seed + b` for small
seeds and evaluates on 10000 +).

Policies are registry names (`baselines.make_policy`): the comparison controllers (`zero`,
`nominal`, `mrac`, `oracle`, ...), the shipped agents (`ppo-1`, `residual-ppo-2`,
`recurrent-ppo-3`, `sac-4`, ...) and `sb3:<run directory>`. A learned agent trained with
more neighbour slots than a scenario has (`random`: two; the chain: one) sees it through empty
slots, as its training graphs; one trained with fewer slots than a scenario's graph needs is
reported as not applicable.

Output of [`run_evaluation`][baselines.evaluation.run_evaluation]: `table.md`, `table.csv`
(mean and std over seeds per policy and scenario), `runs.csv` (one row per episode),
`tracking_iae.png` and one `trajectories_<scenario>.png` per scenario.
"""

from __future__ import annotations

import csv
import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from baselines.rl.env_options import EnvOptions, env_kwargs
from platoon_env.env import PlatoonParallelEnv
from platoon_env.observations import ObservationLayout
from platoon_env.recording import Trajectory, record_episode

DEFAULT_POLICIES = (
    "zero",
    "nominal",
    "mrac",
    "oracle",
    "ppo-1",
    "residual-ppo-1",
    "recurrent-ppo-1",
    "sac-1",
)
DEFAULT_SCENARIOS = ("paper", "paper-estimation", "random", "paper-comm-loss")

COLUMNS = (
    ("tracking_iae", "tracking IAE", "{:.3g}"),
    ("tracking_ise", "tracking ISE", "{:.3g}"),
    ("sync_iae", "sync IAE", "{:.3g}"),
    ("energy", "energy", "{:.3g}"),
    ("settling_time", "settling [s]", "{:.3g}"),
    ("overshoot", "overshoot", "{:.3g}"),
    ("string_stability", "string ratio", "{:.3g}"),
    ("return", "return", "{:.4g}"),
)
"""Metric columns of the table: (key, header, format)."""


@dataclass
class Cell:
    """The episodes of one policy on one scenario (or why it could not run)."""

    policy: str
    scenario: str
    rows: list[dict[str, Any]] = field(default_factory=list)
    skipped: str | None = None
    trajectory: Trajectory | None = None


def episode_metrics(trajectory: Trajectory) -> dict[str, float]:
    """The table's metrics of one recorded episode (`B = 1`), one number each.

    From [`compute_metrics`][platoon_env.metrics.compute_metrics] per follower, summarized as
    the benchmark does ([`follower_summary`][platoon_env.scoring.follower_summary]: IAE, ISE
    and energy averaged over the followers; settling time, overshoot and the string-stability
    ratio the worst follower's), but the tracking IAE not completed past a divergence.
    `return` is the sum over followers and periods of the env rewards. A diverged episode ends
    at its divergence (its integrals cover the time until then).
    """
    from platoon_env.metrics import compute_metrics
    from platoon_env.scoring import follower_summary

    m = compute_metrics(
        trajectory.time,
        trajectory.states[0],
        trajectory.inputs[0],
        graph=trajectory.graphs[0],
        sync_error=trajectory.sync_error[0],
    )
    summary = follower_summary(m)
    keys = ("tracking_iae", "tracking_ise", "sync_iae", "energy", "settling_time", "overshoot")
    out = {key: summary[key] for key in keys}
    out["string_stability"] = summary["string_ratio"]
    out["return"] = float(trajectory.rewards[0].sum())
    out["diverged"] = float(trajectory.diverged[0])
    out["end_time"] = float(trajectory.end_time[0])
    return out


def run_cell(
    name: str, scenario: str, seeds: list[int], options: EnvOptions, trust: bool = False
) -> Cell:
    """Run policy `name` on `scenario` for every seed."""
    from baselines import make_policy

    cell = Cell(name, scenario)
    env_options = EnvOptions.from_dict({**options.to_dict(), "scenario": scenario})
    if env_options.action_repeat != 1:
        raise ValueError(
            "evaluate at the control period: --env.action-repeat must be 1 (learned agents hold "
            "their own decision period)"
        )
    trusted = {"trust_checkpoint": True} if trust and name.startswith(("sb3:", "rllib:")) else {}
    policy = make_policy(name, **trusted)
    env = env_options.parallel_env()
    slots = env.layout.slots
    wanted = getattr(policy, "obs_dim", None)  # a learned agent's observation size
    if wanted is not None and wanted != env.layout.size:
        # An agent trained with more neighbour slots (e.g. on `random`, two) sees a scenario
        # with fewer through empty slots (weight 0), exactly as in its training graphs; the
        # physics and seeds are the same. Fewer slots than the graph needs: not applicable.
        try:
            slots = ObservationLayout.for_size(wanted).slots
        except ValueError:
            slots = -1
        if slots < env.scenario.neighbor_slots:
            cell.skipped = "n/a (observation layout)"
            return cell
        env = PlatoonParallelEnv(**env_kwargs(env_options, observation_slots=slots))
    for seed in seeds:
        trajectory = record_episode(env, policy, seed=seed)
        if cell.trajectory is None:
            cell.trajectory = trajectory
        cell.rows.append(
            {
                "policy": name,
                "scenario": scenario,
                "seed": seed,
                "observation_slots": slots,
                **episode_metrics(trajectory),
            }
        )
    return cell


def summarize(cell: Cell) -> dict[str, Any]:
    """Mean and std over seeds of each metric, the fraction of diverged runs and when.

    Metrics are averaged over the runs that did not diverge (`n_finished`): a diverged run has
    no value over the horizon (its error integrals would be infinite); the `diverged` column
    and `divergence_time` (mean time [s] of the divergence of those that did) report them.
    """
    out: dict[str, Any] = {"policy": cell.policy, "scenario": cell.scenario}
    if cell.skipped:
        out["note"] = cell.skipped
        return out
    rows = cell.rows
    ok = [row for row in rows if not row["diverged"]]
    out["n"] = len(rows)
    out["n_finished"] = len(ok)
    for key in [k for k, _, _ in COLUMNS]:
        values = np.array([row.get(key, np.nan) for row in ok], dtype=float)
        out[f"{key}_mean"] = float(np.mean(values)) if ok else math.nan
        # inf (a follower that never settled) has no spread; std of [inf, ...] would be nan.
        finite = ok and bool(np.isfinite(values).all())
        out[f"{key}_std"] = float(np.std(values)) if finite else math.nan
    out["diverged"] = float(np.mean([row["diverged"] for row in rows]))
    times = [row["end_time"] for row in rows if row["diverged"]]
    out["divergence_time"] = float(np.mean(times)) if times else math.nan
    return out


def _fmt(mean: float, std: float, fmt: str) -> str:
    if math.isnan(mean):
        return "—"
    if math.isinf(mean):
        return "never" if mean > 0 else "-inf"
    if not math.isfinite(std) or std <= 1e-9 * abs(mean):
        std = 0.0  # identical runs (a deterministic policy on a fixed scenario): rounding noise
    return f"{fmt.format(mean)} ± {fmt.format(std)}"


def _diverged(s: dict[str, Any]) -> str:
    if s["diverged"] == 0:
        return "0%"
    return f"{s['diverged']:.0%} (at {s['divergence_time']:.1f} s)"


def markdown(
    summaries: list[dict[str, Any]],
    scenarios: Sequence[str],
    seeds: Sequence[int],
    options: EnvOptions,
) -> str:
    """One Markdown table per scenario: policies as rows, metrics (mean ± std) as columns."""
    lines = [
        f"Mean ± std over {len(seeds)} seeds ({seeds[0]}-{seeds[-1]}) of the runs that did not "
        f"diverge, {options.horizon:g} s at a {options.control_period:g} s control period "
        "(metrics: `platoon_env.metrics`; IAE, ISE, energy: mean over followers; settling, "
        "overshoot, string ratio: worst follower; return: sum over followers of the env "
        "rewards). `—`: every run diverged; `never`: some follower never settled.",
        "",
    ]
    for scenario in scenarios:
        lines += [f"### `{scenario}`", ""]
        header = ["policy", *(h for _, h, _ in COLUMNS), "diverged"]
        lines.append("| " + " | ".join(header) + " |")
        lines.append("|" + "---|" * len(header))
        for s in summaries:
            if s["scenario"] != scenario:
                continue
            if "note" in s:
                lines.append(f"| {s['policy']} | {s['note']} |" + " |" * (len(header) - 2))
                continue
            cells = [_fmt(s[f"{k}_mean"], s[f"{k}_std"], f) for k, _, f in COLUMNS]
            cells.append(_diverged(s))
            lines.append(f"| {s['policy']} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    keys: list[str] = []
    for row in rows:
        keys += [k for k in row if k not in keys]
    with path.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=keys)
        writer.writeheader()
        writer.writerows(rows)


def plot(
    cells: list[Cell],
    summaries: list[dict[str, Any]],
    policies: Sequence[str],
    scenarios: Sequence[str],
    first_seed: int,
    out: Path,
) -> None:
    """Bar chart of the tracking IAE, and tracking-error trajectories per scenario."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    policies = list(policies)
    fig, ax = plt.subplots(figsize=(max(6, 1.1 * len(policies) * len(scenarios) / 2), 4))
    width = 0.8 / max(1, len(scenarios))
    for j, scenario in enumerate(scenarios):
        xs, means, stds = [], [], []
        for i, name in enumerate(policies):
            s = next(
                (s for s in summaries if s["policy"] == name and s["scenario"] == scenario), None
            )
            if s is None or "note" in s or not math.isfinite(s["tracking_iae_mean"]):
                continue
            xs.append(i + j * width)
            means.append(s["tracking_iae_mean"])
            stds.append(s["tracking_iae_std"])
        ax.bar(xs, means, width, yerr=stds, label=scenario, capsize=2)
    ax.set_yscale("log")
    ax.set_xticks(np.arange(len(policies)) + 0.4 - width / 2, policies, rotation=30, ha="right")
    ax.set_ylabel("tracking-error IAE")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "tracking_iae.png", dpi=120)
    plt.close(fig)
    for scenario in scenarios:
        shown = [c for c in cells if c.scenario == scenario and c.trajectory is not None]
        if not shown:
            continue
        fig, axes = plt.subplots(len(shown), 1, figsize=(7, 1.6 * len(shown)), sharex=True)
        axes = np.atleast_1d(axes)
        for ax, cell in zip(axes, shown):
            tr = cell.trajectory
            err = tr.tracking_error[0, :, :, 0]
            ax.plot(tr.time, err, lw=0.8)
            ax.set_ylabel(cell.policy, fontsize=8)
            finite = err[np.isfinite(err)]
            bound = max(1e-3, min(10.0, float(np.abs(finite).max()) if finite.size else 1.0))
            ax.set_ylim(-bound, bound)
        axes[0].set_title(f"{scenario}: position tracking error p_i - p_0, seed {first_seed}")
        axes[-1].set_xlabel("time [s]")
        fig.tight_layout()
        fig.savefig(out / f"trajectories_{scenario}.png", dpi=110)
        plt.close(fig)


def write_agent_rows(
    cells: list[Cell], options: EnvOptions, seeds: Sequence[int], command: str
) -> None:
    """`agents/<name>/eval.json`: the episodes of each shipped agent in this evaluation."""
    from baselines.rl.cards import AGENTS_DIR, shipped_agents

    for name in shipped_agents():
        rows = [row for c in cells if c.policy == name for row in c.rows]
        if not rows:
            continue
        data = {
            "command": command,
            "env": options.to_dict(),
            "seeds": list(seeds),
            "rows": rows,
        }
        (AGENTS_DIR / name / "eval.json").write_text(json.dumps(data, indent=1) + "\n")


def run_evaluation(
    policies: Sequence[str] = DEFAULT_POLICIES,
    scenarios: Sequence[str] = DEFAULT_SCENARIOS,
    seeds: Sequence[int] = tuple(range(20_000, 20_010)),
    options: EnvOptions | None = None,
    output_dir: str | Path = "outputs/evaluation",
    plots: bool = True,
    trust_checkpoint: bool = False,
    agent_rows: bool = False,
    command: str = "",
    log: Callable[[str], None] = print,
) -> list[dict[str, Any]]:
    """Run every policy on every scenario and seed; write the tables (and plots) to
    `output_dir`; return the per-(policy, scenario) summaries.

    `options` are the env settings (default: `EnvOptions()`; `action_repeat` must be 1);
    `agent_rows` also writes `agents/<name>/eval.json` for the shipped agents, recording
    `command`; `log` gets one line per (scenario, policy) and the table.
    """
    options = EnvOptions() if options is None else options
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ValueError("seeds must hold at least one seed")
    out = Path(output_dir)
    out.mkdir(parents=True, exist_ok=True)
    cells: list[Cell] = []
    start = time.perf_counter()
    for scenario in scenarios:
        for name in policies:
            t0 = time.perf_counter()
            cell = run_cell(name, scenario, seeds, options, trust_checkpoint)
            cells.append(cell)
            log(
                f"{scenario:>18} {name:>20}: "
                + (cell.skipped or f"{len(cell.rows)} episodes")
                + f" ({time.perf_counter() - t0:.1f} s)"
            )
    summaries = [summarize(c) for c in cells]
    write_csv(out / "runs.csv", [row for c in cells for row in c.rows])
    write_csv(out / "table.csv", summaries)
    table = markdown(summaries, scenarios, seeds, options)
    (out / "table.md").write_text(table + "\n")
    if plots:
        plot(cells, summaries, policies, scenarios, seeds[0], out)
    if agent_rows:
        write_agent_rows(cells, options, seeds, command)
    log(table)
    log(f"wrote {out}/table.md, table.csv, runs.csv ({time.perf_counter() - start:.0f} s)")
    return summaries
