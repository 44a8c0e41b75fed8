"""The score constants of a `log-cost` suite: a floor and a reference cost per task, measured
once on the suite's calibration seeds and frozen in its definition.

Per task, `J_floor` is the cost of an episode that diverges at once
([`floor_cost`][platoon_env.scoring.floor_cost]) and `J_ref` the median cost, over the
calibration seeds, of the shipped non-learned controller
([`CANDIDATES`][baselines.benchmark.calibration.CANDIDATES]) with the lowest median there.
`scripts/score_constants.py` runs
[`score_constants`][baselines.benchmark.calibration.score_constants] and prints the table or
writes it into `platoon_env/suite.py`.
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from baselines import make_policy
from baselines.benchmark.runner import evaluate_task
from platoon_env.scoring import floor_cost
from platoon_env.suite import ScoreConstants, Suite

CANDIDATES = (
    "mrac",
    "mrac-paper",
    "mrac-no-nn",
    "mrac-sigma",
    "mrac-emod",
    "mrac-projection",
    "mrac-deadzone",
    "mrac-robust",
    "mrac-lag",
    "mrac-lag-robust",
    "nominal",
    "oracle",
)
"""The shipped non-learned controllers a task's reference is chosen from (`zero`, open loop,
is left out: it diverges everywhere)."""

PRIVILEGED = frozenset({"oracle"})
"""Controllers that know what a policy does not: the oracle knows every vehicle's true
`A_i, b_i, f_i`."""

CONSTANTS_BEGIN = "# score constants: written by `python scripts/score_constants.py --write`"
CONSTANTS_END = "# end of score constants"


def controller_costs(suite: Suite, task: str, controller: str, seeds: Sequence[int]) -> np.ndarray:
    """The cost `J` of `controller` on every seed of `task` (policy seeds: run 1's)."""
    return evaluate_task(make_policy(controller), suite, task, list(seeds))["cost"]


def score_constants(
    suite: Suite,
    tasks: Sequence[str] | None = None,
    candidates: Sequence[str] = CANDIDATES,
    seeds: Sequence[int] | None = None,
    progress: Callable[[str], None] | None = None,
) -> tuple[dict[str, ScoreConstants], dict[str, dict[str, float]]]:
    """The score constants of `tasks` (default: all) and every candidate's median cost.

    Parameters
    ----------
    suite
        The suite (its score constants are not used: they are what is measured).
    tasks
        Task names (default: every task of the suite).
    candidates
        The controllers to choose each task's reference from.
    seeds
        The calibration seeds (default: the suite's `calibration_seeds`).
    progress
        Called with one line after each (task, controller).

    Returns
    -------
    tuple
        `{task: ScoreConstants}` and `{task: {controller: median cost}}`.
    """
    tasks = list(tasks) if tasks is not None else suite.task_names
    seeds = list(seeds) if seeds is not None else list(suite.calibration_seeds)
    if not seeds:
        raise ValueError(f"suite {suite.name} has no calibration seeds")
    constants, medians = {}, {}
    for task in tasks:
        medians[task] = {}
        for controller in candidates:
            cost = float(np.median(controller_costs(suite, task, controller, seeds)))
            medians[task][controller] = cost
            if progress is not None:
                progress(f"{task:22s} {controller:16s} median J {cost:10.3f}")
        best = min(medians[task], key=medians[task].__getitem__)
        constants[task] = ScoreConstants(
            floor=floor_cost(suite.env_config(task)),
            reference=medians[task][best],
            controller=best,
            privileged=best in PRIVILEGED,
        )
    return constants, medians


def constants_source(constants: dict[str, ScoreConstants]) -> str:
    """The block of `platoon_env/suite.py` that holds `constants` (floats as `repr`, exact)."""
    lines = [
        f"{CONSTANTS_BEGIN} (do not edit by hand)",
        "V1_SCORE_CONSTANTS: dict[str, ScoreConstants] = {",
    ]
    for task, c in constants.items():  # one field a line: the layout `ruff format` keeps
        lines += [
            f"    {json.dumps(task)}: ScoreConstants(",
            f"        floor={c.floor!r},",
            f"        reference={c.reference!r},",
            f"        controller={json.dumps(c.controller)},",
            f"        privileged={c.privileged!r},",
            "    ),",
        ]
    return "\n".join([*lines, "}", CONSTANTS_END])


def write_constants(path: str | Path, constants: dict[str, ScoreConstants]) -> None:
    """Replace the score-constants block of `path` (`platoon_env/suite.py`) by `constants`."""
    path = Path(path)
    text = path.read_text()
    pattern = re.compile(re.escape(CONSTANTS_BEGIN) + r".*?" + re.escape(CONSTANTS_END), re.S)
    if len(pattern.findall(text)) != 1:
        raise ValueError(f"{path} has no single score-constants block to replace")
    path.write_text(pattern.sub(lambda _: constants_source(constants), text))
