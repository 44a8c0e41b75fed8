"""The controllers on the tasks whose every seed is a different episode (docs/scenarios.md):
the `-drawn` twins of the Table I scenarios (initial states and a constant `r` drawn per seed)
and the time-varying leaders (`stop_and_go`, `smooth_drive`).

Every controller (`--controllers`, registry names of `baselines.make_policy`) runs the full
horizon (40 s) on every scenario (`--scenarios`) for the evaluation seeds `EVAL_SEED_BASE + k`,
`k < --n-seeds`, all seeds of a scenario in one batch of the vectorized env (platoon `k` is the
episode of seed `EVAL_SEED_BASE + k`), policy seed 0. Per episode, from the true states:

* `diverged`: the env ended the episode before the horizon (a state left the bound, 50);
* `final_error`: `max |x_i - x_0|` over the last 5 s, worst follower
  ([`final_error`][platoon_env.metrics.final_error]; state norm, m and m/s);
* `tracking_iae`: [`tracking_iae`][platoon_env.metrics.tracking_iae], the benchmark's raw
  tracking metric (mean over followers of `int |x_i - x_0| dt`), of the completed episodes.

Printed and written (`--output`, Markdown): a row per task, a column per controller, each cell
`diverged fraction · median final error (worst) · median tracking IAE`, the final errors and
IAEs over the completed episodes.
Extra rows (`--extra`): `name=scenario:key=value,...` with scenario overrides, e.g.
`stop-and-go-estimated=paper-stop-and-go:inputs_communicated=False`.

    python scripts/drawn_tasks_study.py
    python scripts/drawn_tasks_study.py --n-seeds 5 --controllers mrac
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import cli
import numpy as np

from baselines import make_policy
from platoon_env.metrics import final_error, tracking_iae
from platoon_env.recording import record_seeds
from platoon_env.scenarios import DRAWN_TWINS
from platoon_env.suite import EVAL_SEED_BASE

WINDOW = 5.0
"""Seconds at the end over which the final error is taken."""


@dataclass
class Args:
    """Drawn-task study settings."""

    scenarios: tuple[str, ...] = (
        *(f"{name}-drawn" for name in DRAWN_TWINS),
        "paper-stop-and-go",
        "paper-smooth-drive",
        "random-stop-and-go",
        "random-smooth-drive",
    )
    """scenario names"""
    extra: tuple[str, ...] = (
        "paper-stop-and-go-estimated=paper-stop-and-go:inputs_communicated=False",
    )
    """extra rows: name=scenario:key=value,... (values as JSON, else strings)"""
    controllers: tuple[str, ...] = ("mrac", "mrac-robust", "mrac-lag-robust", "oracle")
    """registry names"""
    n_seeds: int = 20
    """evaluation seeds EVAL_SEED_BASE + k, k < n_seeds"""
    output: str = ""
    """Markdown table to write (nothing when empty)"""


def parse_extra(entry: str) -> tuple[str, str, dict]:
    """`name=scenario:key=value,...` -> (name, scenario, overrides)."""
    name, _, rest = entry.partition("=")
    scenario, _, pairs = rest.partition(":")
    if not name or not scenario:
        raise ValueError(f"--extra needs name=scenario[:key=value,...], got {entry!r}")
    overrides = {}
    for pair in filter(None, pairs.split(",")):
        key, _, value = pair.partition("=")
        try:
            overrides[key] = json.loads(value.lower() if value in ("True", "False") else value)
        except json.JSONDecodeError:
            overrides[key] = value
    return name, scenario, overrides


def study(scenario: str, overrides: dict, controller: str, seeds: list[int]) -> dict:
    """The episodes of one controller on one scenario, summarized."""
    trajectory = record_seeds(scenario, seeds, make_policy(controller), policy_seed=0, **overrides)
    diverged = trajectory.diverged
    finals, iaes = [], []
    for b in np.flatnonzero(~diverged):
        states = trajectory.states[b]
        finals.append(final_error(trajectory.time, states[:, 1:] - states[:, :1], WINDOW).max())
        iaes.append(tracking_iae(trajectory.time, states))
    return {
        "diverged": float(diverged.mean()),
        "median_final": float(np.median(finals)) if finals else float("nan"),
        "worst_final": float(np.max(finals)) if finals else float("nan"),
        "median_iae": float(np.median(iaes)) if iaes else float("nan"),
    }


def cell(row: dict) -> str:
    """`diverged · median final error (worst) · median tracking IAE` of one table cell."""
    return (
        f"{row['diverged']:.0%} · {row['median_final']:.2g} ({row['worst_final']:.2g}) · "
        f"{row['median_iae']:.3g}"
    )


def main(args: Args) -> list[dict]:
    seeds = [EVAL_SEED_BASE + k for k in range(args.n_seeds)]
    tasks = [(s, s, {}) for s in args.scenarios] + [parse_extra(e) for e in args.extra]
    print(f"{len(seeds)} seeds from EVAL_SEED_BASE = 2**31, 40 s", flush=True)
    rows = []
    lines = [
        "| task | " + " | ".join(f"`{c}`" for c in args.controllers) + " |",
        "|---|" + "---|" * len(args.controllers),
    ]
    for name, scenario, overrides in tasks:
        cells = []
        for controller in args.controllers:
            start = time.perf_counter()
            row = {"task": name, "controller": controller}
            row.update(study(scenario, overrides, controller, seeds))
            rows.append(row)
            cells.append(cell(row))
            print(f"{name} {controller}: {cells[-1]} ({time.perf_counter() - start:.1f} s)")
        lines.append(f"| `{name}` | " + " | ".join(cells) + " |")
    table = "\n".join(lines) + "\n"
    print(table, flush=True)
    if args.output:
        Path(args.output).write_text(table)
    return rows


if __name__ == "__main__":
    cli.run(main, Args)
