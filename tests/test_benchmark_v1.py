"""`PlatoonSuite-v1`: the fixed-scale score, its frozen constants, the hash over the resolved
definition, the tiers, seeded controllers as several runs, and the gaming cases (a policy that
survives but tracks badly, a bang-bang controller) that v0's score let win."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from baselines import make_policy
from baselines.benchmark import run_benchmark
from baselines.benchmark.calibration import CANDIDATES, controller_costs, score_constants
from baselines.benchmark.runner import evaluate_task
from platoon_env import suite as suite_module
from platoon_env import vector_env
from platoon_env.config import EnvConfig
from platoon_env.reference import Constant
from platoon_env.scenarios import SCENARIOS
from platoon_env.scoring import floor_cost, log_cost_score
from platoon_env.suite import (
    CALIBRATION_SEED_BASE,
    EVAL_SEED_BASE,
    SUITE_V0,
    SUITE_V1,
    TIERS,
    get_suite,
)

V0_HASH = "15da73422766f692b39ec3b991950b625050d2aae8cf2ae2e181628e1e3a39b6"

U_MAX = EnvConfig().u_max


def test_v1_has_constants_for_every_task_and_disjoint_seed_ranges():
    suite = get_suite("PlatoonSuite-v1")
    assert suite.score_rule == "log-cost"
    assert set(suite.score_constants) == set(suite.task_names)
    suite.check_score_constants()
    assert all(EVAL_SEED_BASE <= s < CALIBRATION_SEED_BASE for s in suite.eval_seeds)
    assert all(CALIBRATION_SEED_BASE <= s < 2**32 for s in suite.calibration_seeds)
    assert {t.kind for t in suite.tasks} == set(TIERS)
    for task in suite.task_names:
        c = suite.score_constants[task]
        assert c.floor == floor_cost(suite.env_config(task))
        assert c.controller in CANDIDATES and c.privileged == (c.controller == "oracle")


def test_frozen_constants_are_what_the_calibration_computes():
    """Every task's reference: the named controller's median cost on the calibration seeds,
    recomputed; on `paper-drawn`, also the choice among every candidate."""
    suite = SUITE_V1
    for task in suite.task_names:
        c = suite.score_constants[task]
        median = np.median(controller_costs(suite, task, c.controller, suite.calibration_seeds))
        assert median == pytest.approx(c.reference, rel=1e-9), task
    constants, medians = score_constants(suite, ["paper-drawn"])
    assert constants["paper-drawn"] == suite.score_constants["paper-drawn"]
    assert min(medians["paper-drawn"].values()) == suite.score_constants["paper-drawn"].reference


def test_a_missing_constant_is_a_clear_error_at_the_start():
    draft = dataclasses.replace(SUITE_V1, score_constants={})
    with pytest.raises(ValueError, match=r"score_constants\.py --write"):
        run_benchmark({}, draft, tasks=["paper-drawn"], seeds=1)


# -- the score -----------------------------------------------------------------------------------


def test_log_cost_score_fixed_points_and_resolution():
    floor, ref = 2100.0, 5.0
    s = log_cost_score(np.array([floor, ref, 2.5, 150.0, 5.0 * 1.01]), floor, ref)
    assert s[0] == 0.0 and s[1] == pytest.approx(1.0)
    assert s[2] > 1  # better than the reference: no cap
    assert s[3] < s[4] < s[1]  # IAE 150 and 5 score differently
    with pytest.raises(ValueError, match="positive"):
        log_cost_score(np.array([0.0]), floor, ref)


def test_a_better_tracking_episode_never_scores_lower_on_the_same_task_and_seed():
    """Monotone: on each task and seed, the episodes of several controllers, sorted by cost,
    score in the opposite order (the MRAC with its network and without, the nominal, a P
    controller, the zero input)."""
    suite = SUITE_V1
    seeds = list(suite.eval_seeds[:3])
    policies = {name: make_policy(name) for name in ("mrac", "mrac-no-nn", "nominal", "zero")}
    for task in ("paper-drawn", "random", "paper-lag-drawn"):
        cells = [evaluate_task(p, suite, task, seeds) for p in policies.values()]
        costs = np.array([c["cost"] for c in cells])  # (policies, seeds)
        scores = np.array([suite_module_score(suite, task, c) for c in cells])
        for k in range(len(seeds)):
            order = np.argsort(costs[:, k])
            assert (np.diff(scores[order, k]) <= 0).all(), (task, costs[:, k], scores[:, k])
        zero = cells[-1]
        assert (zero["diverged"] == 1).all() and (scores[-1] < 0.2).all()


def suite_module_score(suite, task, cell):
    from platoon_env.scoring import seed_scores

    return seed_scores(suite, task, cell, None)


def test_a_diverged_episode_costs_the_floor_when_it_diverges_at_once():
    from platoon_env.scoring import completed_effort, completed_tracking_iae

    config = SUITE_V1.env_config("paper-drawn")
    t = config.horizon
    iae = completed_tracking_iae(0.0, 0.0, t, config.divergence_bound)
    effort = completed_effort(0.0, 0.0, t, config.u_max, config.effort_weight)
    assert iae + effort == pytest.approx(floor_cost(config))


# -- the hash ------------------------------------------------------------------------------------


def test_v0_keeps_its_pinned_hash():
    assert SUITE_V0.content_hash() == V0_HASH


def _changed_env_default(monkeypatch, **defaults):
    fields = [(k, type(v), v) for k, v in defaults.items()]
    changed = dataclasses.make_dataclass("EnvConfig", fields, bases=(EnvConfig,), frozen=True)
    monkeypatch.setattr(vector_env, "EnvConfig", changed)
    monkeypatch.setattr(suite_module, "EnvConfig", changed)


def _scenario_change(monkeypatch, name, **changes):
    monkeypatch.setitem(SCENARIOS, name, dataclasses.replace(SCENARIOS[name], **changes))


@pytest.mark.parametrize(
    "change",
    [
        "comm_delay",
        "reference",
        "randomization",
        "graph",
        "env_default",
        "reward_parameter",
        "score_constant",
        "seed",
        "calibration_seed",
        "tier",
        "seeded_runs",
    ],
)
def test_the_v1_hash_changes_with_every_kind_of_field_behind_a_task(monkeypatch, change):
    before = SUITE_V1.content_hash()
    suite = SUITE_V1
    if change == "comm_delay":
        from platoon_env.effects import CommDelay

        _scenario_change(monkeypatch, "paper-delay-drawn", effects=(CommDelay(periods=9),))
    elif change == "reference":
        _scenario_change(monkeypatch, "paper-drawn", reference=Constant(2.0))
    elif change == "randomization":
        r = SCENARIOS["random"].randomization
        _scenario_change(
            monkeypatch, "random", randomization=dataclasses.replace(r, position=(-2.0, 2.0))
        )
    elif change == "graph":
        _scenario_change(monkeypatch, "paper-dag-drawn", graph="two_predecessor")
    elif change == "env_default":
        _changed_env_default(monkeypatch, u_max=40.0)
    elif change == "reward_parameter":
        _changed_env_default(monkeypatch, error_scale=4.0)
    elif change == "score_constant":
        c = suite.score_constants["paper-drawn"]
        constants = {
            **suite.score_constants,
            "paper-drawn": dataclasses.replace(c, reference=c.reference * 1.001),
        }
        suite = dataclasses.replace(suite, score_constants=constants)
    elif change == "seed":
        suite = dataclasses.replace(
            suite, eval_seeds=(*suite.eval_seeds[:-1], suite.eval_seeds[-1] + 1)
        )
    elif change == "calibration_seed":
        suite = dataclasses.replace(suite, calibration_seeds=suite.calibration_seeds[:-1])
    elif change == "tier":
        tasks = tuple(
            dataclasses.replace(t, kind="robustness") if t.name == "random" else t
            for t in suite.tasks
        )
        suite = dataclasses.replace(suite, tasks=tasks)
    elif change == "seeded_runs":
        suite = dataclasses.replace(suite, seeded_runs=3)
    assert suite.content_hash() != before, change
    assert SUITE_V0.content_hash() == V0_HASH  # v0's definition stays the pinned one


def test_the_hash_refuses_what_it_cannot_spell_out():
    with pytest.raises(TypeError, match="suite definition"):
        suite_module.canonical(object())


# -- runs of seeded controllers ------------------------------------------------------------------


def test_seeded_controllers_run_as_several_runs_with_their_own_policy_seeds():
    suite = SUITE_V1
    result = run_benchmark({"nominal": "nominal"}, suite, tasks=["paper-drawn"], seeds=2, reps=50)
    assert result.results.groups["mrac"] == ["mrac"] * suite.seeded_runs
    assert result.results.groups["nominal"] == ["nominal"]
    costs = np.array([m["paper-drawn"]["cost"] for m in result.results.metrics["mrac"]])
    assert len({tuple(c) for c in costs}) == suite.seeded_runs  # other weights, other episodes
    assert suite.policy_seeds(2, [5]) == [5 + 2**32]
    assert SUITE_V0.policy_seeds(2, [5]) == [5]  # v0 as its results were made


# -- gaming --------------------------------------------------------------------------------------


def biased_pd(obs: np.ndarray) -> np.ndarray:
    """Tracks with a steady offset: a PD on the local error that holds it 2 m off zero
    (stable on every in-distribution task, an IAE about 60 where the MRAC has 2 to 7:
    the case that v0 scored above the MRAC)."""
    e_p, e_v = obs[..., 3] - 2.0, obs[..., 4]
    return np.clip(-(3.0 * e_p + 6.0 * e_v) / U_MAX, -1, 1)[..., None]


def bang_bang(obs: np.ndarray) -> np.ndarray:
    """u = -u_max sign(e_p + e_v) on the local error: chattering at the input bound."""
    return -np.sign(obs[..., 3] + obs[..., 4])[..., None]


@pytest.fixture(scope="module")
def gaming_run():
    suite = SUITE_V1
    tasks = suite.tier_tasks("in-distribution")
    return run_benchmark(
        {"biased-pd": biased_pd, "bang-bang": bang_bang}, suite, tasks=tasks, seeds=3, reps=200
    )


def test_a_policy_that_survives_but_tracks_badly_does_not_outrank_the_mrac(gaming_run):
    metrics = gaming_run.results.metrics
    tasks = gaming_run.results.tasks
    survived = all((metrics["biased-pd"][0][t]["diverged"] == 0).all() for t in tasks)
    iae = np.mean([metrics["biased-pd"][0][t]["tracking_iae"] for t in tasks])
    mrac_iae = np.median([m[t]["tracking_iae"] for m in metrics["mrac"] for t in tasks])
    assert survived and iae > 5 * mrac_iae  # the gaming case is what it claims to be
    tier = gaming_run.aggregate["tiers"]["in-distribution"]
    assert tier["biased-pd"]["IQM"][0] < tier["mrac"]["IQM"][0]
    assert tier["biased-pd"]["Mean"][0] < tier["mrac"]["Mean"][0]


def test_a_bang_bang_controller_does_not_outrank_the_mrac(gaming_run):
    metrics = gaming_run.results.metrics
    tasks = gaming_run.results.tasks
    saturation = np.mean([metrics["bang-bang"][0][t]["saturation"] for t in tasks])
    assert saturation > 0.9
    tier = gaming_run.aggregate["tiers"]["in-distribution"]
    assert tier["bang-bang"]["IQM"][0] < tier["mrac"]["IQM"][0]
    assert tier["bang-bang"]["Mean"][0] < tier["mrac"]["Mean"][0]
    assert "sat.)" in gaming_run.table  # reported beside the score


# -- independent training runs -------------------------------------------------------------------


def _benchmarl_seeds(run_seed: int, n: int) -> list[int]:
    """The platoon seeds of the env BenchMARL's env function builds for experiment seed
    `run_seed` (read from the function, the env not built)."""
    from baselines.rl.benchmarl_task import PlatoonTask

    task = PlatoonTask.RANDOM.get_task()
    make = task.get_env_fun(num_envs=n, continuous_actions=True, seed=run_seed, device="cpu")
    return list(make.keywords["seed"])


def test_no_two_training_runs_share_a_platoon_in_any_trainer(monkeypatch):
    from platoon_env.suite import MAX_TRAINING_RUN, training_seeds

    pytest.importorskip("benchmarl")
    runs = [_benchmarl_seeds(r, 4) for r in (0, 1, 2)]
    assert runs[1] == training_seeds(1, 4)
    for a in range(3):
        for b in range(a + 1, 3):
            assert not set(runs[a]) & set(runs[b])
    assert max(max(r) for r in runs) < EVAL_SEED_BASE
    with pytest.raises(ValueError, match="run seed"):
        _benchmarl_seeds(MAX_TRAINING_RUN + 1, 1)

    import train_torchrl

    seen: list[list[int]] = []

    def record(num_envs, seed=None, **kwargs):
        seen.append(list(seed))
        raise ZeroDivisionError  # recorded: nothing is built

    monkeypatch.setattr(train_torchrl, "PlatoonTorchRLEnv", record)
    for run in (1, 2):
        with pytest.raises(ZeroDivisionError):
            train_torchrl.make_env(train_torchrl.Args(seed=run))
    envs = train_torchrl.Args().num_envs
    assert seen == [training_seeds(1, envs), training_seeds(2, envs)]
    with pytest.raises(ValueError, match="run seed"):
        train_torchrl.check_args(train_torchrl.Args(seed=MAX_TRAINING_RUN + 1))


def test_train_rllib_seeds_its_env_runners_from_the_runs_block():
    pytest.importorskip("ray")
    import train_rllib

    from baselines.rl.rllib_env import SEED_PLAN_KEY
    from platoon_env.suite import MAX_TRAINING_RUN

    config = train_rllib.ppo_config(train_rllib.Args(seed=3), num_env_runners=0)
    assert config.env_config[SEED_PLAN_KEY]["run_seed"] == 3  # platoons of training_seeds(3, ...)
    with pytest.raises(ValueError, match="run seed"):
        train_rllib.check_args(train_rllib.Args(seed=MAX_TRAINING_RUN + 1))


def test_an_unseeded_env_draws_no_evaluation_seed():
    """`reset()` without a seed draws 128 bits of fresh entropy per platoon, not a seed below
    2^32: its platoons are no evaluation (or calibration) episode (but with probability 2^-96)."""
    from platoon_env.vector_env import PlatoonVectorEnv

    env = PlatoonVectorEnv(4, scenario="random")
    env.reset()
    assert all(s >= 2**32 for s in env.np_random_seeds)
