"""Train the shipped reference agents: several independent runs of each algorithm on the suite's
training distribution, each saved to `agents/<algo>-<k>` (safe format, with its card).

The commands are listed here once (`commands`) and each run's exact command is on its
card. Runs differ only in `--seed` (1..`runs`): independent training runs of one
configuration, as the benchmark protocol asks (`scripts/benchmark.py` groups
`agents/<algo>-<k>` under `<algo>`). The hyperparameters were chosen before the final runs
from pilot runs on the training distribution and the training-range evaluation seeds
(10000 +), never on the suite's evaluation seeds.

Examples:

```bash
python scripts/train_reference_agents.py --dry-run           # print the commands
python scripts/train_reference_agents.py --jobs 2            # all of them, two at a time
python scripts/train_reference_agents.py --algos ppo --runs 5
```

Then `python scripts/train_reference_agents.py --manifest` writes `agents/manifest.json`
for every agent directory with a card.
"""

from __future__ import annotations

import shlex
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import cli

from platoon_env.config import integer

ROOT = Path(__file__).resolve().parents[1]

COMMON = [
    "--suite", "PlatoonSuite-v1", "--env.action-repeat", "5", "--eval-freq", "0",
    "--no-progress-bar", "--torch-threads", "1",
]  # fmt: skip
"""Every run: the suite's training mixture, a 0.05 s decision period (5 control periods). The
learning curves come from the checkpoints (`scripts/learning_curves.py` scores them with the
suite's rule on training-range seeds), not from an evaluation inside the run."""

CHECKPOINTS = 10
"""Checkpoints per run, evenly spaced over its budget: the points of its learning curve."""

BUDGETS: dict[str, int] = {
    "ppo": 6_000_000,
    "residual-ppo": 3_000_000,
    "recurrent-ppo": 1_200_000,
    "sac": 250_000,
}
"""Agent-steps per run, sized so that the 20 runs train in about 70 minutes on two CPU cores,
two at a time (measured throughput on the v1 mixture, two runs at once: PPO 15,000, residual
PPO 10,000, recurrent PPO 3,200, SAC about 500 agent-steps/s). Whether a group plateaus at its
budget is measured from its curve, not assumed."""

ALGORITHMS: dict[str, list[str]] = {
    "ppo": ["--algo", "ppo", "--n-platoons", "32"],
    "residual-ppo": [
        "--algo", "ppo", "--residual", "--residual-base", "mrac", "--residual-u-max", "10",
        "--n-platoons", "32",
    ],
    "recurrent-ppo": ["--algo", "recurrent-ppo", "--n-platoons", "32", "--n-epochs", "5"],
    "sac": ["--algo", "sac", "--n-platoons", "8", "--gradient-steps", "8"],
}  # fmt: skip
"""Per algorithm, the settings beyond `COMMON` and the budget (v0's reference settings)."""


@dataclass
class Args:
    """Which reference runs to train."""

    algos: tuple[str, ...] = tuple(ALGORITHMS)
    """algorithms to train"""
    runs: int = 5
    """independent runs per algorithm (seeds 1..runs)"""
    jobs: int = 1
    """runs trained at once (one torch thread each)"""
    output_dir: str = "runs/reference-v1"
    """where the full runs go (logs, checkpoints)"""
    agents_dir: str = "agents"
    """where the final agents go, as `<agents_dir>/<algo>-<k>`"""
    dry_run: bool = False
    """print the commands only"""
    manifest: bool = False
    """write agents/manifest.json for every agent directory with a card, and stop"""


def commands(args: Args) -> list[tuple[str, list[str]]]:
    """`(agent name, command)` of every requested run."""
    out = []
    for algo in args.algos:
        if algo not in ALGORITHMS:
            raise ValueError(f"unknown algorithm {algo!r}; choose from {list(ALGORITHMS)}")
    for seed in range(1, args.runs + 1):  # seed by seed: a cut-short batch has every algorithm
        for algo in args.algos:
            name = f"{algo}-{seed}"
            command = [
                "python", "scripts/train.py", *ALGORITHMS[algo], *COMMON, "--seed", str(seed),
                "--total-timesteps", str(BUDGETS[algo]),
                "--checkpoint-freq", str(BUDGETS[algo] // CHECKPOINTS),
                "--output-dir", args.output_dir, "--run-name", name,
                "--save-to", f"{args.agents_dir}/{name}",
            ]  # fmt: skip
            out.append((name, command))
    return out


def _train(name: str, command: list[str], log_dir: Path) -> tuple[str, int, float]:
    start = time.perf_counter()
    log = log_dir / f"{name}.log"
    with log.open("w") as f:
        code = subprocess.call(
            [sys.executable, *command[1:]], cwd=ROOT, stdout=f, stderr=subprocess.STDOUT
        )
    return name, code, time.perf_counter() - start


def main(args: Args) -> int:
    if args.manifest:
        from baselines.rl.cards import AGENTS_DIR, write_manifest

        names = sorted(d.name for d in AGENTS_DIR.iterdir() if (d / "agent.json").is_file())
        write_manifest(names)
        print(f"wrote {AGENTS_DIR / 'manifest.json'}: {len(names)} agents")
        return 0
    integer("--runs", args.runs, 1, 1000)
    integer("--jobs", args.jobs, 1, 256)
    todo = commands(args)
    if args.dry_run:
        for _, command in todo:
            print(shlex.join(command))
        return 0
    log_dir = ROOT / args.output_dir
    log_dir.mkdir(parents=True, exist_ok=True)
    failed = []
    with ThreadPoolExecutor(args.jobs) as pool:
        futures = [pool.submit(_train, name, command, log_dir) for name, command in todo]
        for k, future in enumerate(futures, 1):
            name, code, seconds = future.result()
            status = "done" if code == 0 else f"FAILED (exit {code}, see {log_dir}/{name}.log)"
            print(f"[{k}/{len(todo)}] {name}: {status} in {seconds:.0f} s", flush=True)
            if code:
                failed.append(name)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(cli.run(main, Args))
