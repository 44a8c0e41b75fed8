"""Learning curves of the reference runs, scored with the suite's rule: every run's checkpoints at
20, 40, 60, 80 and 100 % of its budget on every task of the suite and the validation seeds
(`baselines.benchmark.learning`), `rliable`'s sample-efficiency curves (IQM over runs and
tasks with 95 % CIs) and the plateau test of each algorithm.

    python scripts/learning_curves.py                      # runs/reference-v1 -> docs/benchmark/v1
    python scripts/learning_curves.py --jobs 2 --resume    # continue a cut evaluation

Writes `learning_curves.csv` (every episode's cost and score), `learning_curves.png` and
`learning_curves.md` (the IQM at each point, the gain over the last 20 % and whether the
algorithm plateaued) into `--out-dir`.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from pathlib import Path

import cli

from baselines.benchmark.learning import (
    FRACTIONS,
    PLATEAU_TOLERANCE,
    VALIDATION_SEEDS,
    curves_from_rows,
    evaluate_runs,
    plateau,
    plot_curves,
    reference_runs,
    run_card,
    sample_efficiency,
)
from platoon_env.config import integer
from platoon_env.suite import get_suite


@dataclass
class Args:
    """Learning-curve settings."""

    runs_root: str = "runs/reference-v1"
    """the run directories `<algo>-<k>` of scripts/train_reference_agents.py"""
    suite: str = "PlatoonSuite-v1"
    """the suite whose tasks and score rule the curves use"""
    out_dir: str = "docs/benchmark/v1"
    """where the curve file, the plot and the table go"""
    jobs: int = 2
    """curve points evaluated at once (one process and one torch thread each)"""
    resume: bool = False
    """keep the rows already in the curve file and evaluate only the missing points"""
    reps: int = 2000
    """bootstrap resamples of the confidence intervals"""


def table(curves, estimates, budgets: dict[str, int]) -> str:
    """The Markdown table of the curves: IQM [95 % CI] at each point and the plateau test."""
    head = ["algorithm", "runs", "budget [agent-steps]"]
    head += [f"IQM at {f:.0%}" for f in curves.fractions]
    head += ["gain over the last 20 %", "plateau"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for algo, (iqm, ci) in estimates.items():
        gain, flat = plateau(iqm, curves.fractions)
        cells = [algo, str(curves.scores[algo].shape[0]), f"{budgets[algo]:,}"]
        cells += [f"{m:.3f} [{lo:.3f}, {hi:.3f}]" for m, lo, hi in zip(iqm, ci[0], ci[1])]
        cells += [f"{gain:+.1%}", "yes" if flat else "no"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(args: Args) -> int:
    integer("--jobs", args.jobs, 1, 64)
    integer("--reps", args.reps, 1, 10**6)
    suite = get_suite(args.suite)
    root = Path(args.runs_root)
    if not root.is_dir():
        raise FileNotFoundError(f"--runs-root {root}: no such directory")
    runs = reference_runs(root)
    if not runs:
        raise ValueError(f"--runs-root {root}: no finished run directories <algo>-<k>")
    out_dir = Path(args.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    out = out_dir / "learning_curves.csv"
    if out.exists() and not args.resume:
        out.unlink()
    n_points = sum(len(r) for r in runs.values()) * len(FRACTIONS)
    groups = ", ".join(f"{algo} x{len(r)}" for algo, r in runs.items())
    print(
        f"{suite.name}: {n_points} curve points ({groups}) "
        f"x {len(suite.tasks)} tasks x {len(VALIDATION_SEEDS)} validation seeds",
        flush=True,
    )
    start, done = time.perf_counter(), [0]

    def progress(point) -> None:
        done[0] += 1
        print(
            f"[{time.perf_counter() - start:6.0f} s] {point.algo}-{point.run} at "
            f"{point.fraction:.0%} ({point.agent_steps} agent-steps) [{done[0]}]",
            flush=True,
        )

    rows = evaluate_runs(runs, suite, out, jobs=args.jobs, progress=progress)
    curves = curves_from_rows(rows)
    estimates = sample_efficiency(curves, reps=args.reps)
    budgets = {algo: run_card(algo_runs[0][1]).total_timesteps for algo, algo_runs in runs.items()}
    plot_curves(curves, estimates, out_dir / "learning_curves.png")
    text = table(curves, estimates, budgets)
    (out_dir / "learning_curves.md").write_text(
        f"Learning curves on {suite.name}: the IQM score over runs and tasks at each point of "
        f"training (validation seeds {VALIDATION_SEEDS[0]}..{VALIDATION_SEEDS[-1]}, every task), "
        f"95 % stratified-bootstrap CIs ({args.reps} resamples); plateau: the gain over the last "
        f"20 % below {PLATEAU_TOLERANCE:.0%}. Made by `python scripts/learning_curves.py`.\n\n"
        + text
    )
    print(text)
    print(f"{time.perf_counter() - start:.0f} s; wrote {out}, learning_curves.png, .md")
    return 0


if __name__ == "__main__":
    sys.exit(cli.run(main, Args))
