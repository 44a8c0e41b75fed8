"""The benchmark as a protocol: versioned task suites with fixed evaluation seeds.

A suite ([`SUITES`][platoon_env.suite.SUITES]: `PlatoonSuite-v0`, `PlatoonSuite-v1`) is a list
of named tasks, each a scenario with env settings, a tier, a horizon and a fixed list of
evaluation seeds, plus the training distribution that learned reference agents are trained on,
and one observation layout: every task presents the same per-agent observation
(`observation_slots` neighbour slots, fixed by the suite, not by the graph), so every policy
runs on every task. `PlatoonSuite-v1` adds the fixed-scale `log-cost` score with its constants
per task ([`ScoreConstants`][platoon_env.suite.ScoreConstants], measured on calibration seeds
by `scripts/score_constants.py`); its task list is [`V1_TASKS`][platoon_env.suite.V1_TASKS].

Seeds: evaluation seeds are in `[2^31, 2^31 + 2^30)`, calibration seeds in
`[2^31 + 2^30, 2^32)`, training seeds below `2^31`: run `r` trains on the block
[`training_seeds(r, n)`][platoon_env.suite.training_seeds], and auto-resets continue a
platoon's generator without drawing a seed, so no training code path can draw an evaluation
seed. Changing a task means a new suite version; the old one stays as it was, and
[`Suite.content_hash`][platoon_env.suite.Suite.content_hash] (tested) pins every version's
definition (v1's: every resolved field behind every task).

List and describe the suites:

```bash
python -m platoon_env.suite
python -m platoon_env.suite PlatoonSuite-v1 --json
```
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import sys
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from platoon_env.config import EnvConfig, integer
from platoon_env.graph import CommunicationGraph
from platoon_env.observations import ObservationLayout
from platoon_env.scenarios import SCENARIOS, ScenarioConfig
from platoon_env.vector_env import split_env_kwargs

EVAL_SEED_BASE = 2**31
"""Every evaluation seed is at least this; every training seed is below it."""


CALIBRATION_SEED_BASE = 2**31 + 2**30
"""Calibration seeds (the episodes that measure a suite's score constants) are in
`[CALIBRATION_SEED_BASE, 2^32)`, evaluation seeds in `[EVAL_SEED_BASE, CALIBRATION_SEED_BASE)`:
the scale of the score is not measured on the episodes it scores."""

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


TIERS = ("in-distribution", "generalization", "robustness")
"""The tiers of a suite's tasks (a task's `kind`): aggregates are reported per tier and over all."""

SCORE_RULES = ("mrac-ratio", "log-cost")
"""`mrac-ratio`: `PlatoonSuite-v0`'s score (the MRAC's IAE over the policy's, per seed);
`log-cost`: the fixed-scale score of `PlatoonSuite-v1`
([`platoon_env.scoring`][platoon_env.scoring])."""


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
        The tier ([`TIERS`][platoon_env.suite.TIERS]): `in-distribution` (its platoons are in
        the support of the training distribution), `generalization` (outside it: other sizes)
        or `robustness` (one effect alone, at a level or on a plant the training distribution
        does not have: it sees delay, noise and lag only together, on drawn plants, in its
        `realistic` share).
    description : str
        One line.
    """

    name: str
    scenario: str
    overrides: dict[str, Any] = field(default_factory=dict)
    kind: str = "in-distribution"
    description: str = ""


@dataclass(frozen=True)
class ScoreConstants:
    """The fixed scale of a task's score (`log-cost` rule), frozen in the suite definition.

    Attributes
    ----------
    floor : float
        `J_floor`: the cost of an episode that diverges at once (the error held at the
        divergence bound and the input at `u_max` over the whole horizon); scores 0.
    reference : float
        `J_ref`: the median cost of `controller` on the suite's calibration seeds; scores 1.
    controller : str
        The registry name of the reference controller: the shipped non-learned controller with
        the lowest median cost on the calibration seeds.
    privileged : bool
        Whether that controller knows what a policy does not (the true plant: `oracle`).
    """

    floor: float
    reference: float
    controller: str
    privileged: bool

    def __post_init__(self) -> None:
        if not (np.isfinite(self.floor) and np.isfinite(self.reference)):
            raise ValueError(f"score constants must be finite, got {self}")
        if not 0 < self.reference < self.floor:
            raise ValueError(
                f"score constants need 0 < reference < floor, got reference {self.reference} "
                f"and floor {self.floor}"
            )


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
        The env's divergence bound in every task.
    score_cap : float
        The largest normalized score of an episode under the `mrac-ratio` rule (v0).
    score_rule : str
        How an episode is scored ([`SCORE_RULES`][platoon_env.suite.SCORE_RULES]).
    score_constants : dict of str to ScoreConstants
        Per task, the floor and reference cost of the `log-cost` rule.
    calibration_seeds : tuple of int
        The seeds the score constants were measured on (in
        `[CALIBRATION_SEED_BASE, 2^32)`, disjoint from the evaluation seeds).
    seeded_runs : int
        Runs of a seeded controller (one whose policy seed draws its initial network weights,
        the MRAC's): run `k` resets the policy with seed `seed + (k - 1) 2^32` on episode seed
        `seed`, so the runs of one controller are as independent as training runs.
    """

    name: str
    tasks: tuple[Task, ...]
    eval_seeds: tuple[int, ...]
    horizon: float
    observation_slots: int
    training: tuple[Task, ...]
    divergence_bound: float = 50.0
    score_cap: float = 10.0
    score_rule: str = "mrac-ratio"
    score_constants: dict[str, ScoreConstants] = field(default_factory=dict)
    calibration_seeds: tuple[int, ...] = ()
    seeded_runs: int = 1

    def __post_init__(self) -> None:
        names = [t.name for t in self.tasks]
        if len(set(names)) != len(names):
            raise ValueError(f"suite {self.name}: task names repeat: {names}")
        if min(self.eval_seeds) < EVAL_SEED_BASE:
            raise ValueError(f"suite {self.name}: evaluation seeds must be >= {EVAL_SEED_BASE}")
        for task in self.tasks:
            if task.name in ("all", *TIERS):
                raise ValueError(f"suite {self.name}: a task cannot be named {task.name!r}")
            if task.kind not in TIERS:
                raise ValueError(
                    f"suite {self.name}: task {task.name!r} has kind {task.kind!r}; tiers: "
                    f"{list(TIERS)}"
                )
        if self.score_rule not in SCORE_RULES:
            raise ValueError(
                f"suite {self.name}: score_rule must be one of {list(SCORE_RULES)}, got "
                f"{self.score_rule!r}"
            )
        integer("seeded_runs", self.seeded_runs, 1, 1000)
        if self.score_rule == "log-cost":
            self._check_log_cost()
        for task in (*self.tasks, *self.training):
            self.scenario(task)  # every task makes a valid scenario

    def _check_log_cost(self) -> None:
        if max(self.eval_seeds) >= CALIBRATION_SEED_BASE:
            raise ValueError(
                f"suite {self.name}: evaluation seeds must be < {CALIBRATION_SEED_BASE} (the "
                "calibration seeds start there)"
            )
        if not self.calibration_seeds or not all(
            CALIBRATION_SEED_BASE <= s < 2**32 for s in self.calibration_seeds
        ):
            raise ValueError(
                f"suite {self.name}: calibration seeds must be in [{CALIBRATION_SEED_BASE}, "
                f"2**32), got {self.calibration_seeds[:3]}..."
            )

    def check_score_constants(self, tasks: list[str] | None = None) -> None:
        """`ValueError` unless every task of `tasks` (default: all) has its score constants
        (a `log-cost` suite whose task list changed needs `scripts/score_constants.py --write`
        before it can score; it still loads, so that the script can run)."""
        if self.score_rule != "log-cost":
            return
        missing = [t for t in (tasks or self.task_names) if t not in self.score_constants]
        if missing:
            raise ValueError(
                f"suite {self.name}: no score constants for tasks {missing}: measure them with "
                "python scripts/score_constants.py --write"
            )

    def task(self, name: str) -> Task:
        for task in self.tasks:
            if task.name == name:
                return task
        raise ValueError(f"suite {self.name} has no task {name!r}; tasks: {self.task_names}")

    @property
    def task_names(self) -> list[str]:
        return [t.name for t in self.tasks]

    def tier_tasks(self, tier: str) -> list[str]:
        """The names of the tasks of one tier ([`TIERS`][platoon_env.suite.TIERS])."""
        if tier not in TIERS:
            raise ValueError(f"unknown tier {tier!r}; tiers: {list(TIERS)}")
        return [t.name for t in self.tasks if t.kind == tier]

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
        return self.resolve(task)[0]

    def env_config(self, task: Task | str) -> EnvConfig:
        """The env settings of a task (horizon, bounds, reward parameters)."""
        return self.resolve(task)[1]

    def resolve(self, task: Task | str) -> tuple[ScenarioConfig, EnvConfig]:
        """The fully resolved scenario and env settings of a task."""
        kwargs = self.env_kwargs(task)
        return split_env_kwargs(kwargs.pop("scenario"), None, kwargs)

    def policy_seeds(self, run: int, seeds: list[int]) -> list[int]:
        """The policy seeds of run `run` (from 1) of a policy on episode `seeds`: the episode
        seeds for run 1, `seed + (run - 1) 2^32` for run `run` (so a seeded controller's runs
        start from different network weights on the same platoons). `mrac-ratio` suites (v0)
        keep the episode seeds for every run, as their results were made."""
        run = integer("run", run, 1, None)
        if self.score_rule == "mrac-ratio":
            return [int(s) for s in seeds]
        return [int(s) + (run - 1) * 2**32 for s in seeds]

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def definition(self) -> dict[str, Any]:
        """What [`content_hash`][platoon_env.suite.Suite.content_hash] covers.

        `mrac-ratio` suites (v0): the declared definition as it was pinned (names, overrides,
        seeds, horizon, layout, bound, cap). `log-cost` suites: the fully resolved definition:
        every field of the scenario and of the env settings behind every task and training
        share (effects, reference, randomization, graph, reward parameters), the env
        defaults, the score constants, the seeds, the tiers.
        """
        declared = self.to_dict()
        if self.score_rule == "mrac-ratio":
            for name in ("score_rule", "score_constants", "calibration_seeds", "seeded_runs"):
                declared.pop(name)  # v0 was pinned before these fields existed
            return declared

        def resolved(task: Task) -> dict[str, Any]:
            scenario, config = self.resolve(task)
            return {
                **asdict(task),
                "scenario_config": canonical(scenario),
                "env_config": canonical(config),
            }

        declared["tasks"] = [resolved(t) for t in self.tasks]
        declared["training"] = [resolved(t) for t in self.training]
        declared["score_constants"] = {
            k: canonical(v) for k, v in sorted(self.score_constants.items())
        }
        declared["env_defaults"] = canonical(EnvConfig())
        return canonical(declared)

    def content_hash(self) -> str:
        """SHA-256 of the suite's [`definition`][platoon_env.suite.Suite.definition] (canonical
        JSON): it changes with any field behind any task."""
        text = json.dumps(self.definition(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()

    def describe(self) -> str:
        if self.score_rule == "log-cost":
            rule = "score log(J_floor / J) / log(J_floor / J_ref)"
        else:
            rule = f"scores capped at {self.score_cap:g}"
        lines = [
            f"{self.name}: {len(self.tasks)} tasks x {len(self.eval_seeds)} evaluation seeds "
            f"({self.eval_seeds[0]}..{self.eval_seeds[-1]}), {self.horizon:g} s episodes, "
            f"{self.observation_slots} neighbour slots (observation size "
            f"{ObservationLayout(self.observation_slots).size}), divergence bound "
            f"{self.divergence_bound:g}, {rule}, sha256 {self.content_hash()[:16]}",
            "",
            f"{'task':22s} {'tier':16s} description",
        ]
        for task in self.tasks:
            lines.append(f"{task.name:22s} {task.kind:16s} {task.description}")
        if self.score_constants:
            lines += ["", f"{'task':22s} {'J_floor':>9s} {'J_ref':>9s} reference controller"]
            for name, c in self.score_constants.items():
                note = " (privileged)" if c.privileged else ""
                lines.append(f"{name:22s} {c.floor:9.1f} {c.reference:9.3f} {c.controller}{note}")
        lines += ["", "training distribution (equal shares of platoons):"]
        for task in self.training:
            lines.append(f"  {task.name:20s} {task.description}")
        return "\n".join(lines)


def canonical(value: Any) -> Any:
    """`value` as plain JSON data, every field spelled out: dataclasses (with their type),
    graphs, arrays, mappings and sequences; a `TypeError` for anything else, so that no part
    of a definition can escape the hash."""
    if value is None or isinstance(value, (bool, int, str)):
        return value
    if isinstance(value, float):
        return value if np.isfinite(value) else repr(value)
    if isinstance(value, np.generic):
        return canonical(value.item())
    if isinstance(value, np.ndarray):
        return {"dtype": str(value.dtype), "shape": list(value.shape),
                "values": canonical(value.ravel().tolist())}  # fmt: skip
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        out = {f.name: canonical(getattr(value, f.name)) for f in dataclasses.fields(value)}
        return {"type": type(value).__qualname__, **out}
    if isinstance(value, CommunicationGraph):
        return {
            "type": "CommunicationGraph",
            "adjacency": canonical(value.adjacency),
            "communicated": canonical(value.communicated),
            "name": value.name,
        }
    if isinstance(value, Mapping):
        return {str(k): canonical(v) for k, v in sorted(value.items(), key=lambda kv: str(kv[0]))}
    if isinstance(value, (list, tuple)):
        return [canonical(v) for v in value]
    raise TypeError(
        f"cannot put a {type(value).__qualname__} into a suite definition (add it to "
        "platoon_env.suite.canonical)"
    )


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

DRAWN_REFERENCE: dict[str, Any] = {"kind": "drawn_constant", "value": (0.5, 1.5)}
"""The reference of v1's drawn-plant tasks and training shares: a constant `r` drawn per episode
in [0.5, 1.5] (the `-drawn` scenarios' [`DRAWN_R`][platoon_env.scenarios.DRAWN_R])."""


def _v1_training() -> tuple[Task, ...]:
    drawn = {"reference": DRAWN_REFERENCE}
    return (
        Task("random", "random", drawn, description="drawn plants, graphs and constant r"),
        Task(
            "random-estimation",
            "random",
            {**drawn, "inputs_communicated": False},
            description="drawn plants, graphs and constant r, inputs estimated",
        ),
        Task(
            "random-comm-loss",
            "random",
            {**drawn, "comm_loss_prob": 0.3},
            description="drawn plants, graphs and constant r, 30 % of inputs lost",
        ),
        Task(
            "random-realistic",
            "random",
            {**drawn, **REALISTIC_EFFECTS},
            description="drawn plants, graphs and constant r with losses, delays, noise, lag",
        ),
        Task(
            "random-stop-and-go",
            "random-stop-and-go",
            description="drawn plants and graphs, a drawn stop-and-go reference",
        ),
        Task(
            "random-smooth-drive",
            "random-smooth-drive",
            description="drawn plants and graphs, a drawn smooth drive profile",
        ),
    )


V1_TASKS: tuple[Task, ...] = (
    # in-distribution: Table I vehicles (inside the drawn plants' ranges) or drawn platoons of 6,
    # with the initial states and the reference drawn per episode
    Task(
        "paper-drawn",
        "paper-drawn",
        description="Table I, chain, inputs communicated; initial states and constant r drawn",
    ),
    Task(
        "paper-estimation-drawn",
        "paper-estimation-drawn",
        description="Table I, chain, inputs estimated (Theorem 2: constant r, drawn)",
    ),
    Task(
        "paper-comm-loss-drawn",
        "paper-comm-loss-drawn",
        description="Table I, chain, each input lost with probability 0.3; states and r drawn",
    ),
    Task(
        "paper-dag-drawn",
        "paper-dag-drawn",
        description="Table I on the DAG (two in-neighbours); initial states and r drawn",
    ),
    Task(
        "paper-stop-and-go",
        "paper-stop-and-go",
        description="Table I, chain, a drawn stop-and-go reference (Theorem 1: bounded r)",
    ),
    Task(
        "paper-smooth-drive",
        "paper-smooth-drive",
        description="Table I, chain, a drawn smooth drive profile (Theorem 1: bounded r)",
    ),
    Task(
        "random",
        "random",
        {"reference": DRAWN_REFERENCE},
        description="unseen drawn plants, graphs and constant r, N = 6",
    ),
    Task(
        "random-stop-and-go",
        "random-stop-and-go",
        description="unseen drawn plants and graphs, a drawn stop-and-go reference",
    ),
    Task(
        "random-smooth-drive",
        "random-smooth-drive",
        description="unseen drawn plants and graphs, a drawn smooth drive profile",
    ),
    Task(
        "realistic",
        "realistic",
        {"reference": DRAWN_REFERENCE},
        description="unseen drawn platoons and r: 10 % losses, 2-5 period delays, noise 0.02, "
        "lag 0.05-0.2 s",
    ),
    # generalization: other platoon sizes
    Task(
        "random-size",
        "random-size",
        {"reference": DRAWN_REFERENCE},
        kind="generalization",
        description="drawn plants, graphs and r, N drawn in 4..8",
    ),
    Task(
        "random-24",
        "random",
        {"n_followers": 24, "reference": DRAWN_REFERENCE},
        kind="generalization",
        description="a large drawn platoon, N = 24, constant r drawn",
    ),
    # robustness: one effect alone on Table I vehicles
    Task(
        "paper-delay-drawn",
        "paper-delay-drawn",
        kind="robustness",
        description="Table I, chain, every link 5 periods (50 ms) late; states and r drawn",
    ),
    Task(
        "paper-noise-drawn",
        "paper-noise-drawn",
        kind="robustness",
        description="Table I, chain, measurement noise s_p = s_v = 0.05; states and r drawn",
    ),
    Task(
        "paper-lag-drawn",
        "paper-lag-drawn",
        kind="robustness",
        description="Table I, chain, actuator lag tau = 0.1 s; initial states and r drawn",
    ),
)
"""The tasks of `PlatoonSuite-v1`, the one place to edit its task list (each task's `kind` is
its tier). Every task draws a different episode on every seed (initial states, the reference
and, on drawn platoons, the plant and graph); two tasks on Table I vehicles and two on drawn
platoons have time-varying references. After an edit, `python scripts/score_constants.py
--write` measures the score constants of the new list and writes them below."""

# score constants: written by `python scripts/score_constants.py --write` (do not edit by hand)
V1_SCORE_CONSTANTS: dict[str, ScoreConstants] = {
    "paper-drawn": ScoreConstants(
        floor=2100.0,
        reference=5.678992550087964,
        controller="mrac-no-nn",
        privileged=False,
    ),
    "paper-estimation-drawn": ScoreConstants(
        floor=2100.0,
        reference=4.283311707563468,
        controller="mrac-no-nn",
        privileged=False,
    ),
    "paper-comm-loss-drawn": ScoreConstants(
        floor=2100.0,
        reference=4.228835223008443,
        controller="mrac-no-nn",
        privileged=False,
    ),
    "paper-dag-drawn": ScoreConstants(
        floor=2100.0,
        reference=3.900575981467371,
        controller="mrac-no-nn",
        privileged=False,
    ),
    "paper-stop-and-go": ScoreConstants(
        floor=2100.0,
        reference=6.504807851068442,
        controller="mrac-no-nn",
        privileged=False,
    ),
    "paper-smooth-drive": ScoreConstants(
        floor=2100.0,
        reference=6.433362271594966,
        controller="mrac-no-nn",
        privileged=False,
    ),
    "random": ScoreConstants(
        floor=2100.0,
        reference=3.3367277157013975,
        controller="mrac-no-nn",
        privileged=False,
    ),
    "random-stop-and-go": ScoreConstants(
        floor=2100.0,
        reference=4.946475370347152,
        controller="mrac-no-nn",
        privileged=False,
    ),
    "random-smooth-drive": ScoreConstants(
        floor=2100.0,
        reference=4.093520852685259,
        controller="mrac-no-nn",
        privileged=False,
    ),
    "realistic": ScoreConstants(
        floor=2100.0,
        reference=7.164059867717838,
        controller="mrac-lag-robust",
        privileged=False,
    ),
    "random-size": ScoreConstants(
        floor=2100.0,
        reference=3.2360143349754615,
        controller="mrac-no-nn",
        privileged=False,
    ),
    "random-24": ScoreConstants(
        floor=2100.0,
        reference=3.7826706486689847,
        controller="mrac",
        privileged=False,
    ),
    "paper-delay-drawn": ScoreConstants(
        floor=2100.0,
        reference=5.228650942150338,
        controller="mrac-no-nn",
        privileged=False,
    ),
    "paper-noise-drawn": ScoreConstants(
        floor=2100.0,
        reference=10.899964145672612,
        controller="mrac-robust",
        privileged=False,
    ),
    "paper-lag-drawn": ScoreConstants(
        floor=2100.0,
        reference=7.707778595473229,
        controller="mrac-lag",
        privileged=False,
    ),
}
# end of score constants

SUITE_V1 = Suite(
    name="PlatoonSuite-v1",
    tasks=V1_TASKS,
    eval_seeds=tuple(range(EVAL_SEED_BASE, EVAL_SEED_BASE + 10)),
    horizon=40.0,
    observation_slots=2,
    training=_v1_training(),
    score_rule="log-cost",
    score_constants={
        t.name: V1_SCORE_CONSTANTS[t.name] for t in V1_TASKS if t.name in V1_SCORE_CONSTANTS
    },
    calibration_seeds=tuple(range(CALIBRATION_SEED_BASE, CALIBRATION_SEED_BASE + 10)),
    seeded_runs=5,
)

SUITES: dict[str, Suite] = {SUITE_V0.name: SUITE_V0, SUITE_V1.name: SUITE_V1}
"""Every suite version by name; the default is [`DEFAULT_SUITE`][platoon_env.suite.DEFAULT_SUITE].
v0 stays loadable as it was (its results in `docs/benchmark/` are v0's)."""

DEFAULT_SUITE = SUITE_V1.name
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
