"""The benchmark as a protocol: versioned task suites with fixed evaluation seeds.

A suite ([`SUITES`][platoon_env.suite.SUITES], e.g. `PlatoonSuite-v0`) is a list of named tasks,
each a scenario with env settings, a horizon and a fixed list of evaluation seeds, plus the training
distribution that learned reference agents are trained on, and one observation layout: every task
presents the same per-agent observation (`observation_slots` neighbour slots, fixed by the suite,
not by the graph), so every policy runs on every task.

Seeds: evaluation seeds are `>= EVAL_SEED_BASE = 2**31`, training seeds (`seed + b` for the
platoons of a training run) are `< 2**31` (`scripts/train.py` checks it), and auto-resets
continue a platoon's generator without drawing a seed: no training code path can draw an
evaluation seed. Changing a task means a new suite version; the old one stays as it was, and
[`Suite.content_hash`][platoon_env.suite.Suite.content_hash] (tested) pins every version's
definition.

List and describe the suites:

```bash
python -m platoon_env.suite
python -m platoon_env.suite PlatoonSuite-v0 --json
```

"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from dataclasses import asdict, dataclass, field
from typing import Any

from platoon_env.config import integer
from platoon_env.observations import ObservationLayout
from platoon_env.scenarios import SCENARIOS, ScenarioConfig
from platoon_env.vector_env import split_env_kwargs

EVAL_SEED_BASE = 2**31
"""Every evaluation seed is at least this; every training seed is below it."""


TRAINING_BLOCK = 2**20
"""Platoons per training run: run `r` draws its platoons from the seeds `[r 2^20, (r+1) 2^20)`."""
MAX_TRAINING_RUN = EVAL_SEED_BASE // TRAINING_BLOCK - 1
"""The largest run seed (2047): every run's block is below the evaluation seeds."""


def training_seeds(run_seed: int, n_platoons: int) -> list[int]:
    """The platoon seeds of training run `run_seed`: `run_seed * 2^20 + b` for its platoons `b`.

    Runs with different run seeds draw their platoons from disjoint blocks of seeds (each
    platoon's generator is seeded with its own seed, and auto-resets continue it: no two runs
    share a platoon), all below [`EVAL_SEED_BASE`][platoon_env.suite.EVAL_SEED_BASE]. A
    `ValueError` for a run seed outside `[0, 2047]` or more than 2^20 platoons."""
    run = integer("run seed", run_seed, 0, MAX_TRAINING_RUN)
    n = integer("n_platoons", n_platoons, 1, TRAINING_BLOCK)
    first = run * TRAINING_BLOCK
    return list(range(first, first + n))


def check_training_seed(seed: int, n_platoons: int = 1) -> None:
    """`ValueError` unless the seeds `seed .. seed + n_platoons - 1` of a training run are
    below [`EVAL_SEED_BASE`][platoon_env.suite.EVAL_SEED_BASE] (and not negative)."""
    seed = integer("seed", seed)
    n_platoons = integer("n_platoons", n_platoons, 1, None)
    if seed < 0 or seed + n_platoons > EVAL_SEED_BASE:
        raise ValueError(
            f"training seeds must be in [0, {EVAL_SEED_BASE}) (evaluation seeds start there); "
            f"seed {seed} with {n_platoons} platoons uses {seed}..{seed + n_platoons - 1}"
        )


@dataclass(frozen=True)
class Task:
    """One task of a suite.

    Attributes
    ----------
    name : str
        Task name (unique in its suite).
    scenario : str
        A named scenario of [`SCENARIOS`][platoon_env.scenarios.SCENARIOS].
    overrides : dict
        Scenario overrides and env settings (`make_scenario` / `EnvConfig` keywords).
    kind : str
        `in-distribution` (its platoons are in the support of the training distribution),
        `generalization` (outside it: other sizes) or `robustness` (one effect alone, at a
        level or on a plant the training distribution does not have: it sees delay, noise and
        lag only together, on drawn plants, in its `realistic` share).
    description : str
        One line.
    """

    name: str
    scenario: str
    overrides: dict[str, Any] = field(default_factory=dict)
    kind: str = "in-distribution"
    description: str = ""


@dataclass(frozen=True)
class Suite:
    """A versioned benchmark suite; see the module docs.

    Attributes
    ----------
    name : str
        `PlatoonSuite-v<k>`.
    tasks : tuple of Task
    eval_seeds : tuple of int
        The evaluation seeds of every task (all `>= EVAL_SEED_BASE`).
    horizon : float
        Episode length [s] of every evaluation.
    observation_slots : int
        Neighbour slots of every task's observation.
    training : tuple of Task
        The training distribution: platoons are drawn from these scenarios in equal shares.
    divergence_bound : float
        The env's divergence bound in every task (a run beyond it scores 0).
    score_cap : float
        The largest normalized score of an episode ([`platoon_env.scoring`][platoon_env.scoring]).
    """

    name: str
    tasks: tuple[Task, ...]
    eval_seeds: tuple[int, ...]
    horizon: float
    observation_slots: int
    training: tuple[Task, ...]
    divergence_bound: float = 50.0
    score_cap: float = 10.0

    def __post_init__(self) -> None:
        names = [t.name for t in self.tasks]
        if len(set(names)) != len(names):
            raise ValueError(f"suite {self.name}: task names repeat: {names}")
        if min(self.eval_seeds) < EVAL_SEED_BASE:
            raise ValueError(f"suite {self.name}: evaluation seeds must be >= {EVAL_SEED_BASE}")
        for task in (*self.tasks, *self.training):
            self.scenario(task)  # every task makes a valid scenario

    def task(self, name: str) -> Task:
        for task in self.tasks:
            if task.name == name:
                return task
        raise ValueError(f"suite {self.name} has no task {name!r}; tasks: {self.task_names}")

    @property
    def task_names(self) -> list[str]:
        return [t.name for t in self.tasks]

    def env_kwargs(self, task: Task | str) -> dict[str, Any]:
        """The env keywords of a task: its scenario and overrides, the suite's horizon and
        observation layout (`PlatoonVectorEnv(B, **suite.env_kwargs(task))`)."""
        task = self.task(task) if isinstance(task, str) else task
        return {
            "scenario": task.scenario,
            "horizon": self.horizon,
            "observation_slots": self.observation_slots,
            "divergence_bound": self.divergence_bound,
            **task.overrides,
        }

    def scenario(self, task: Task | str) -> ScenarioConfig:
        """The scenario of a task (with the suite's observation layout)."""
        kwargs = self.env_kwargs(task)
        scenario, _ = split_env_kwargs(kwargs.pop("scenario"), None, kwargs)
        return scenario

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def content_hash(self) -> str:
        """SHA-256 of the suite's definition (canonical JSON): it changes with any task."""
        text = json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()

    def describe(self) -> str:
        lines = [
            f"{self.name}: {len(self.tasks)} tasks x {len(self.eval_seeds)} evaluation seeds "
            f"({self.eval_seeds[0]}..{self.eval_seeds[-1]}), {self.horizon:g} s episodes, "
            f"{self.observation_slots} neighbour slots (observation size "
            f"{ObservationLayout(self.observation_slots).size}), divergence bound "
            f"{self.divergence_bound:g}, "
            f"scores capped at {self.score_cap:g}, sha256 {self.content_hash()[:16]}",
            "",
            f"{'task':22s} {'kind':16s} description",
        ]
        for task in self.tasks:
            lines.append(f"{task.name:22s} {task.kind:16s} {task.description}")
        lines += ["", "training distribution (equal shares of platoons):"]
        for task in self.training:
            lines.append(f"  {task.name:20s} {task.description}")
        return "\n".join(lines)


REALISTIC_EFFECTS: dict[str, Any] = SCENARIOS["realistic"].effect_keywords()
"""The effects of the `realistic` scenario, as overrides of `random` (a training share)."""


def _random_training() -> tuple[Task, ...]:
    return (
        Task("random", "random", {}, description="drawn plants and graphs, inputs communicated"),
        Task(
            "random-estimation",
            "random",
            {"inputs_communicated": False},
            description="drawn plants and graphs, inputs estimated",
        ),
        Task(
            "random-comm-loss",
            "random",
            {"comm_loss_prob": 0.3},
            description="drawn plants and graphs, 30 % of inputs lost",
        ),
        Task(
            "random-realistic",
            "random",
            dict(REALISTIC_EFFECTS),
            description="drawn plants and graphs with losses, delays, noise and actuator lag",
        ),
    )


SUITE_V0 = Suite(
    name="PlatoonSuite-v0",
    tasks=(
        Task("paper", "paper", description="Table I, chain, inputs communicated (Theorem 1)"),
        Task(
            "paper-estimation",
            "paper-estimation",
            description="Table I, chain, inputs estimated (Theorem 2)",
        ),
        Task(
            "paper-comm-loss",
            "paper-comm-loss",
            description="Table I, chain, each input lost with probability 0.3 per period",
        ),
        Task("paper-dag", "paper-dag", description="Table I on the SPEC DAG (two in-neighbours)"),
        Task(
            "random",
            "random",
            description="unseen drawn plants and graphs, N = 6 (evaluation seeds)",
        ),
        Task(
            "random-size",
            "random-size",
            kind="generalization",
            description="drawn plants and graphs, N drawn in 4..8",
        ),
        Task(
            "random-24",
            "random",
            {"n_followers": 24},
            kind="generalization",
            description="a large drawn platoon, N = 24",
        ),
        Task(
            "paper-delay",
            "paper-delay",
            kind="robustness",
            description="Table I, chain, every link 5 periods (50 ms) late",
        ),
        Task(
            "paper-noise",
            "paper-noise",
            kind="robustness",
            description="Table I, chain, measured states with noise s_p = s_v = 0.05",
        ),
        Task(
            "paper-lag",
            "paper-lag",
            kind="robustness",
            description="Table I, chain, actuator lag tau = 0.1 s (a third-order plant)",
        ),
        Task(
            "realistic",
            "realistic",
            description="unseen drawn platoons: 10 % losses, 2-5 period delays, noise 0.02, "
            "lag 0.05-0.2 s",
        ),
    ),
    eval_seeds=tuple(range(EVAL_SEED_BASE, EVAL_SEED_BASE + 10)),
    horizon=40.0,
    observation_slots=2,
    training=_random_training(),
)

SUITES: dict[str, Suite] = {SUITE_V0.name: SUITE_V0}
"""Every suite version by name; the newest is [`DEFAULT_SUITE`][platoon_env.suite.DEFAULT_SUITE]."""

DEFAULT_SUITE = SUITE_V0.name
"""The name of the newest suite, the default of [`get_suite`][platoon_env.suite.get_suite] and of
the scripts."""


def get_suite(name: str = DEFAULT_SUITE) -> Suite:
    """The suite `name` of [`SUITES`][platoon_env.suite.SUITES] (a `ValueError` naming the valid
    ones for another name)."""
    if name not in SUITES:
        raise ValueError(f"unknown suite {name!r}; choose one of {sorted(SUITES)}")
    return SUITES[name]


def env_kwargs_for(name: str) -> dict[str, Any]:
    """The env keywords of a scenario or suite task name, for CLIs that take either.

    Parameters
    ----------
    name : str
        A named scenario (`paper`: `{"scenario": "paper"}`, the plain env), `SUITE/TASK` (a
        task of that suite, e.g. `PlatoonSuite-v0/paper`), or a task of the default suite that
        is not also a scenario name (e.g. `random-24`). A task brings its scenario, its
        overrides and the suite's horizon, divergence bound and observation layout
        ([`Suite.env_kwargs`][platoon_env.suite.Suite.env_kwargs]).

    Raises
    ------
    ValueError
        For any other name, listing the scenarios and the default suite's tasks.
    """
    suite_name, slash, task = name.partition("/")
    if slash:
        return get_suite(suite_name).env_kwargs(task)
    if name in SCENARIOS:
        return {"scenario": name}
    suite = get_suite()
    if name in suite.task_names:
        return suite.env_kwargs(name)
    raise ValueError(
        f"unknown scenario {name!r} (nor a suite task); scenarios: {sorted(SCENARIOS)}; tasks of "
        f"{suite.name}: {suite.task_names} (as {suite.name}/<task> where a scenario has the "
        "same name)"
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="List and describe the benchmark suites.")
    parser.add_argument("suite", nargs="?", help="a suite name (default: every suite)")
    parser.add_argument("--json", action="store_true", help="the definition as JSON")
    args = parser.parse_args(argv)
    names = [args.suite] if args.suite else sorted(SUITES)
    try:
        suites = [get_suite(n) for n in names]
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    for suite in suites:
        if args.json:
            print(json.dumps({**suite.to_dict(), "sha256": suite.content_hash()}, indent=2))
        else:
            print(suite.describe() + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
