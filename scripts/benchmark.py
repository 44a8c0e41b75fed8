"""The benchmark protocol on the command line: policies x suite tasks x evaluation seeds ->
normalized scores with stratified-bootstrap confidence intervals.

The library is `baselines.benchmark` (`run_benchmark` and its modules); this script parses the
arguments and calls it. Policies (`--policies`): registry names (`mrac`, `ppo-1`,
`sb3:runs/x`), `path/to/file.py:factory`, `package.module:factory`, installed entry points
(group `platoon_env.policies`), `LABEL=SPEC[,SPEC...]` (several runs of one algorithm),
`LABEL=DIRECTORY/` and `shipped`. Every policy is made and takes one step on each task before
the first episode. Episodes stream to `runs.csv` as they finish; `--resume` runs only the
missing ones. Examples:

    python scripts/benchmark.py                                   # the README table
    python scripts/benchmark.py --policies pd=~/pd.py:make_policy --tasks random --n-seeds 3

Output (`--output-dir`): `runs.csv` (one row per run, task and seed, every metric),
`benchmark.json` (the suite, its hash, the command, the versions), `table.md`, `table.csv`,
`marl_eval.json`, `aggregate.png` and `performance_profile.png`.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import cli

from baselines.benchmark.policies import parse_policy_args
from baselines.benchmark.runner import (
    BENCHMARK_MODULES,
    BenchmarkResult,
    command_line,
    print_summary,
    report_runs,
    run_benchmark,
)
from platoon_env.suite import DEFAULT_SUITE


@dataclass
class Args:
    """Benchmark settings."""

    policies: tuple[str, ...] = (
        "mrac", "mrac-no-nn", "mrac-robust", "mrac-lag", "mrac-lag-robust", "nominal", "oracle",
        "zero", "shipped",
    )  # fmt: skip
    """NAME, path/file.py:factory, package.module:factory, an installed entry point,
    LABEL=SPEC[,SPEC...], LABEL=DIRECTORY/, shipped"""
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
    """where runs.csv, benchmark.json, the tables and plots go"""
    resume: bool = False
    """continue the benchmark in --output-dir: run only the episodes its runs.csv lacks"""
    overwrite: bool = False
    """replace a benchmark already in --output-dir"""
    plots: bool = True
    """write aggregate.png and performance_profile.png"""
    progress: bool = True
    """a progress bar on stderr"""
    torch_threads: int = 1
    """torch's intra-op threads while evaluating learned policies (1 is fastest here)"""
    trust_checkpoint: bool = False
    """load SB3-native or RLlib checkpoints (their pickles run code: only files you trust)"""
    from_runs: str | None = None
    """aggregate and plot the episodes of an earlier run's runs.csv instead of evaluating
    (--policies, --tasks and --n-seeds are then those of the file)"""


def main(args: Args) -> BenchmarkResult:
    try:
        return benchmark(args)
    except ModuleNotFoundError as err:
        if err.name not in BENCHMARK_MODULES:
            raise
        print(f"error: {err}", file=sys.stderr)  # the message names the install command
        sys.exit(2)


def benchmark(args: Args) -> BenchmarkResult:
    if args.from_runs is not None:
        result = report_runs(
            args.from_runs, args.suite, args.output_dir, args.overwrite, args.reps,
            args.bootstrap_seed, args.plots,
        )  # fmt: skip
        print_summary(result, source=args.from_runs)
        return result
    try:
        result = run_benchmark(
            parse_policy_args(args.policies), args.suite, args.tasks or None, args.n_seeds,
            output_dir=args.output_dir, resume=args.resume, overwrite=args.overwrite,
            reps=args.reps, bootstrap_seed=args.bootstrap_seed, plots=args.plots,
            progress=args.progress, trust_checkpoint=args.trust_checkpoint,
            command=command_line(), torch_threads=args.torch_threads,
        )  # fmt: skip
    except KeyboardInterrupt:
        runs = Path(args.output_dir) / "runs.csv"
        kept = (
            f"the finished episodes are in {runs}; the same command with --resume runs the rest"
            if runs.is_file()
            else "no episode had finished"
        )
        print(f"\ninterrupted: {kept}", file=sys.stderr)
        sys.exit(130)
    print_summary(result)
    return result


if __name__ == "__main__":
    cli.run(main, Args)
