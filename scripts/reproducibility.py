"""Record a policy's benchmark rows, or compare them with a recorded file: how far they move
between processes, thread counts (`OMP_NUM_THREADS`) and rounding-level noise on the actions
(`--eps`, a stand-in for another machine). `baselines.benchmark.reproducibility` has the code.

    OMP_NUM_THREADS=1 python scripts/reproducibility.py --record tests/data/v1_rows.json
    OMP_NUM_THREADS=2 python scripts/reproducibility.py --compare tests/data/v1_rows.json
    OMP_NUM_THREADS=1 python scripts/reproducibility.py --compare tests/data/v1_rows.json --eps 1e-7
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import cli

from baselines.benchmark.reproducibility import ROW_KEYS, largest_differences, policy_rows
from platoon_env.suite import get_suite


@dataclass
class Args:
    """Reproducibility settings."""

    policies: tuple[str, ...] = ("mrac", "ppo-1", "recurrent-ppo-1", "residual-ppo-1", "sac-1")
    """registry names"""
    suite: str = "PlatoonSuite-v1"
    """the suite (every task)"""
    n_seeds: int = 1
    """the first n evaluation seeds of each task"""
    record: str | None = None
    """write the rows to this JSON file"""
    compare: str | None = None
    """compare the rows with this JSON file (its policies and seeds)"""
    eps: float = 0.0
    """relative noise on every action (0: none)"""


def main(args: Args) -> int:
    suite = get_suite(args.suite)
    seeds = list(suite.eval_seeds[: args.n_seeds])
    policies = list(args.policies)
    recorded = None
    if args.compare is not None:
        recorded = json.loads(Path(args.compare).read_text())
        seeds, policies = recorded["seeds"], list(recorded["rows"])
    start = time.perf_counter()
    rows = policy_rows(policies, suite, seeds, args.eps)
    print(f"{len(policies)} policies x {len(suite.tasks)} tasks x {len(seeds)} seeds in "
          f"{time.perf_counter() - start:.1f} s")  # fmt: skip
    if args.record is not None:
        data = {"suite": suite.name, "sha256": suite.content_hash(), "seeds": seeds, "rows": rows}
        Path(args.record).write_text(json.dumps(data, indent=1) + "\n")
        print(f"wrote {args.record}")
    if recorded is not None:
        diff = largest_differences(recorded["rows"], rows)
        keys = [k for k in ROW_KEYS if k not in ("diverged", "end_time")]
        print(f"largest relative difference (eps {args.eps:g}):")
        print(f"{'policy':16s} " + " ".join(f"{k[:12]:>12s}" for k in keys))
        for name, by_key in diff.items():
            print(f"{name:16s} " + " ".join(f"{by_key[k]:12.2e}" for k in keys))
        flips = {n: d["diverged"] for n, d in diff.items() if d["diverged"] > 0}
        print(f"divergence flips: {flips or 'none'}")
    return 0


if __name__ == "__main__":
    sys.exit(cli.run(main, Args))
