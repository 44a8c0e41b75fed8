"""Evaluation of any policies on any scenarios: policies x scenarios x seeds -> a metrics table
(Markdown and CSV) and plots. The library is `baselines.evaluation`; this script parses the
arguments and calls it. (The benchmark protocol, fixed tasks and normalized scores with
confidence intervals, is `scripts/benchmark.py`.)

Examples:

    python scripts/evaluate.py              # controllers and the first run of each algorithm
    python scripts/evaluate.py --policies mrac sb3:runs/my_run --scenarios paper --n-seeds 10

Output (`--output-dir`): `table.md`, `table.csv` (mean and std over seeds per policy and
scenario), `runs.csv` (one row per episode), `tracking_iae.png` and one
`trajectories_<scenario>.png` per scenario.
"""

from __future__ import annotations

import shlex
import sys
from dataclasses import dataclass, field
from typing import Any

import cli

from baselines.evaluation import DEFAULT_POLICIES, DEFAULT_SCENARIOS, run_evaluation
from baselines.rl.env_options import EnvOptions


@dataclass
class Args:
    """Evaluation settings."""

    policies: tuple[str, ...] = DEFAULT_POLICIES
    """registry names of the policies (sb3:<path> for a trained run)"""
    scenarios: tuple[str, ...] = DEFAULT_SCENARIOS
    """scenario names"""
    n_seeds: int = 10
    """episodes per policy and scenario (seeds first_seed, first_seed + 1, ...)"""
    first_seed: int = 20_000
    """first evaluation seed (never used in training)"""
    env: EnvOptions = field(default_factory=EnvOptions)
    """control period, horizon, u_max, reward weights (action_repeat must stay 1)"""
    output_dir: str = "outputs/evaluation"
    """where the table and plots go"""
    plots: bool = True
    """write the plots"""
    trust_checkpoint: bool = False
    """load SB3-native or RLlib checkpoints (their pickles run code: only files you trust)"""
    agent_rows: bool = False
    """also write agents/<name>/eval.json (this run's episodes of each shipped agent: the
    reference that tests/test_shipped_agents.py reproduces)"""


def main(args: Args) -> list[dict[str, Any]]:
    if args.n_seeds < 1:
        raise ValueError(f"n_seeds must be >= 1, got {args.n_seeds}")
    return run_evaluation(
        args.policies,
        args.scenarios,
        [args.first_seed + k for k in range(args.n_seeds)],
        args.env,
        args.output_dir,
        plots=args.plots,
        trust_checkpoint=args.trust_checkpoint,
        agent_rows=args.agent_rows,
        command="python scripts/evaluate.py " + shlex.join(sys.argv[1:]),
        log=lambda line: print(line, flush=True),
    )


if __name__ == "__main__":
    cli.run(main, Args)
