"""Measure the score constants of a `log-cost` suite (`PlatoonSuite-v1`) on its calibration
seeds: per task, the floor cost and the median cost of the best shipped non-learned controller
(`baselines.benchmark.calibration`). Prints each median as it is measured, then the table;
`--write` puts it into `platoon_env/suite.py` (then the suite's hash changes: a new version
unless the suite is still a draft).

    python scripts/score_constants.py            # print
    python scripts/score_constants.py --write    # and write platoon_env/suite.py
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from pathlib import Path

import cli

from baselines.benchmark.calibration import (
    CANDIDATES,
    constants_source,
    score_constants,
    write_constants,
)
from platoon_env.suite import get_suite

SUITE_FILE = Path(__file__).resolve().parents[1] / "platoon_env" / "suite.py"


@dataclass
class Args:
    """Score-constants settings."""

    suite: str = "PlatoonSuite-v1"
    """the suite (its score rule must be log-cost)"""
    tasks: tuple[str, ...] = ()
    """a subset of its tasks (default: all; --write needs all)"""
    candidates: tuple[str, ...] = CANDIDATES
    """the controllers a task's reference is chosen from"""
    write: bool = False
    """write the table into platoon_env/suite.py"""


def main(args: Args) -> int:
    suite = get_suite(args.suite)
    if suite.score_rule != "log-cost":
        print(
            f"error: {suite.name} has no score constants (rule {suite.score_rule})", file=sys.stderr
        )
        return 2
    if args.write and args.tasks:
        print("error: --write needs every task (leave --tasks out)", file=sys.stderr)
        return 2
    start = time.perf_counter()
    print(
        f"{suite.name}: {len(args.tasks) or len(suite.tasks)} tasks x {len(args.candidates)} "
        f"controllers x {len(suite.calibration_seeds)} calibration seeds "
        f"({suite.calibration_seeds[0]}..{suite.calibration_seeds[-1]})",
        flush=True,
    )

    def progress(line: str) -> None:
        print(f"[{time.perf_counter() - start:6.1f} s] {line}", flush=True)

    constants, _ = score_constants(suite, args.tasks or None, args.candidates, progress=progress)
    print()
    print(constants_source(constants))
    if args.write:
        write_constants(SUITE_FILE, constants)
        print(f"\nwrote {SUITE_FILE}")
    print(f"\n{time.perf_counter() - start:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(cli.run(main, Args))
