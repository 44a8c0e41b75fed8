"""Ray RLlib: the multi-agent env wrapper, RLlib's env checks, the training script, checkpoints.

One local Ray instance (2 CPUs, no dashboard) serves the whole module; the training runs go
through the real ``scripts/train_rllib.py`` (its ``main``, flags parsed by tyro) with a tiny
budget.
"""

from __future__ import annotations

import importlib.util
import json
import math
import os
import pickle
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

ray = pytest.importorskip("ray", reason="the rllib extra is not installed (pip install .[rllib])")

import tyro  # noqa: E402
from ray.rllib.env.env_context import EnvContext  # noqa: E402
from ray.rllib.env.multi_agent_env import MultiAgentEnv  # noqa: E402

from baselines.rl.cards import TrustedCheckpointWarning, UntrustedCheckpointError  # noqa: E402
from baselines.rl.env_options import EnvOptions  # noqa: E402
from baselines.rl.rllib_env import (  # noqa: E402
    SHARED_POLICY,
    PlatoonMultiAgentEnv,
    check_rllib_env,
    env_creator,
    multi_agent_setup,
    per_vehicle_mapping,
    shared_policy_mapping,
)
from baselines.rl.rllib_policy import RLlibPolicy, resolve_checkpoint  # noqa: E402
from baselines.rl.rllib_policy import load_rllib_policy as _load  # noqa: E402

# RLlib checkpoints hold pickles: every load here opts in (the tests made them) and the warning
# that comes with it is expected.
pytestmark = pytest.mark.filterwarnings("ignore::baselines.rl.cards.TrustedCheckpointWarning")


def load_rllib_policy(path):
    return _load(path, trust_checkpoint=True)


def make_rllib_policy(spec):
    from baselines import make_policy

    return make_policy(spec, trust_checkpoint=True)


ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "train_rllib.py"
# A short episode (1 s at a 0.05 s decision period: 20 decisions) so that iterations end episodes.
TINY = ["--env.horizon", "1.0", "--env.action-repeat", "5"]


def rollout(policy, env, seed: int):
    """One episode of ``policy`` in a ParallelEnv: applied inputs (T, N), return, diverged."""
    obs, _ = env.reset(seed=seed)
    policy.reset(env, seed=seed)
    inputs, total, terminated = [], 0.0, False
    while env.agents:
        agents = list(env.agents)
        obs, rewards, terminations, _, infos = env.step(policy(obs))
        inputs.append([infos[a]["applied_input"] for a in agents])
        total += sum(rewards.values())
        terminated = any(terminations.values())
    return np.array(inputs), total, terminated


def _load_script():
    spec = importlib.util.spec_from_file_location("train_rllib", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses need it; Ray workers never import it
    spec.loader.exec_module(module)
    return module


train_rllib = _load_script()


@pytest.fixture(scope="module")
def local_ray():
    """One local Ray instance for the module's tests that need it (requested lazily)."""
    if ray.is_initialized():  # pragma: no cover - another module left one running
        yield
        return
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


SHARED_ARGV = [
    *TINY,
    "--num-env-runners", "2",
    "--train-batch-size", "600",
    "--minibatch-size", "300",
    "--n-epochs", "2",
    "--num-iterations", "2",
    "--checkpoint-every", "1",
    "--run-name", "shared",
    "--seed", "3",
]  # fmt: skip


@pytest.fixture(scope="module")
def shared_run(request, tmp_path_factory):
    """Two PPO iterations, shared policy, 2 env runners, through the script's CLI.

    Trained once per test session (the outputs are files): under pytest-xdist the first worker
    that needs it trains, holding a file lock, and the others read its outputs.
    """
    from filelock import FileLock  # a dependency of ray

    worker = os.environ.get("PYTEST_XDIST_WORKER")
    root = tmp_path_factory.getbasetemp()
    if worker is not None:
        root = root.parent  # shared by the workers of this session
    out = root / "rllib_runs"
    argv = [*SHARED_ARGV, "--output-dir", str(out)]
    args = tyro.cli(train_rllib.Args, args=argv)
    summary_file = out / "shared" / "summary.json"
    with FileLock(str(root / "rllib_shared_run.lock")):
        if not summary_file.exists():
            request.getfixturevalue("local_ray")
            train_rllib.main(args)
    return args, json.loads(summary_file.read_text())


# -- the env wrapper -------------------------------------------------------------------------------
@pytest.mark.parametrize("scenario", ["paper", "paper-dag", "random-size"])
def test_env_passes_rllib_checks_without_warnings(scenario):
    env = env_creator({"scenario": scenario, "horizon": 1.0, "action_repeat": 5})
    check_rllib_env(env)  # RLlib's check_multiagent_environments, warnings as errors
    assert env.observation_spaces.keys() == set(env.possible_agents)
    assert env.action_spaces.keys() == set(env.possible_agents)


class _WarningEnv(PlatoonMultiAgentEnv):
    def step(self, action_dict):
        warnings.warn("something is off", UserWarning, stacklevel=2)
        return super().step(action_dict)


class _OutOfSpaceEnv(PlatoonMultiAgentEnv):
    def reset(self, *, seed=None, options=None):
        obs, infos = super().reset(seed=seed, options=options)
        return {a: o.astype(np.float64) for a, o in obs.items()}, infos


class _NoSuperEnv(MultiAgentEnv):  # forgets super().__init__: RLlib logs a warning
    def __init__(self):
        pass


def test_env_check_fails_on_warnings_and_bad_observations():
    with pytest.raises(ValueError, match="step") as info:  # RLlib wraps the step's error
        check_rllib_env(_WarningEnv({"horizon": 1.0}))
    assert isinstance(info.value.__cause__, UserWarning)
    with pytest.raises(ValueError, match="not in its space"):
        check_rllib_env(_OutOfSpaceEnv({"horizon": 1.0}))


def test_env_check_fails_on_logged_warning():
    with pytest.raises(ValueError, match="warning"):
        check_rllib_env(_NoSuperEnv())


def test_env_config_is_typed():
    with pytest.raises(ValueError, match="unknown EnvOptions key"):
        env_creator({"scenario": "paper", "horizon_s": 5})
    with pytest.raises(ValueError, match="action_repeat"):
        env_creator({"action_repeat": 0})
    with pytest.raises(ValueError, match="env_config must be a dict"):
        env_creator(["paper"])
    context = EnvContext({"scenario": "paper-dag", "action_repeat": 2}, worker_index=3)
    env = env_creator(context)
    assert env.options == EnvOptions(scenario="paper-dag", action_repeat=2)
    assert env.par_env.config.action_repeat == 2


def test_wrapper_reproduces_the_bare_env(actions, same):
    options = EnvOptions(scenario="random-size", horizon=0.3, action_repeat=3)
    bare, wrapped = options.parallel_env(), PlatoonMultiAgentEnv(options)
    rng = np.random.default_rng(0)
    sizes = set()
    for episode in range(4):
        obs_b, info_b = bare.reset(seed=episode)
        obs_w, info_w = wrapped.reset(seed=episode)
        same(obs_w, obs_b)
        same(info_w, info_b)
        assert wrapped.agents == bare.agents
        sizes.add(len(wrapped.agents))
        while bare.agents:
            act = actions(rng, bare.agents)
            out_b = bare.step(act)
            obs_w, rew_w, term_w, trunc_w, info_w = wrapped.step(act)
            same(obs_w, out_b[0])
            same(rew_w, out_b[1])
            assert term_w.pop("__all__") is False
            assert trunc_w.pop("__all__") is (not bare.agents)
            same(term_w, out_b[2])
            same(trunc_w, out_b[3])
            same(info_w, out_b[4])
            assert wrapped.agents == bare.agents
    assert len(sizes) > 1  # the platoon size changed between episodes: agents follow


def test_wrapper_flags_termination_for_all():
    env = PlatoonMultiAgentEnv({"horizon": 5.0, "u_max": 1e4})
    env.reset(seed=0)
    for _ in range(500):
        _, _, term, trunc, _ = env.step({a: np.ones(1, np.float32) for a in env.agents})
        if term["__all__"]:
            break
    assert term["__all__"] and not trunc["__all__"]
    assert env.agents == []


def test_multi_agent_setup():
    policies, mapping = multi_agent_setup(EnvOptions(), "shared")
    assert policies == {SHARED_POLICY} and mapping is shared_policy_mapping
    assert mapping("follower_3", None) == SHARED_POLICY
    policies, mapping = multi_agent_setup(EnvOptions(scenario="random-size"), "per-vehicle")
    assert policies == {f"follower_{i}" for i in range(1, 9)}
    assert mapping is per_vehicle_mapping and mapping("follower_7", None) == "follower_7"
    pickle.loads(pickle.dumps(mapping))  # shipped to the env runners
    with pytest.raises(ValueError, match="policy_mode"):
        multi_agent_setup(EnvOptions(), "one-per-platoon")


def test_script_rejects_bad_flags():
    for argv, flag in [
        (["--num-env-runners", "-1"], "num-env-runners"),
        (["--train-batch-size", "0"], "train-batch-size"),
        (["--address", "auto", "--num-cpus", "2"], "num-cpus"),
        (["--sample-timeout-s", "0"], "sample-timeout-s"),
        (["--no-progress-timeout-s", "-1"], "no-progress-timeout-s"),
        (["--rollout-fragment-length", "0"], "rollout-fragment-length"),
    ]:
        with pytest.raises(ValueError, match=flag):
            train_rllib.check_args(tyro.cli(train_rllib.Args, args=argv))
    with pytest.raises(ValueError, match="unknown scenario 'nope'"):  # when the flag is parsed
        EnvOptions(scenario="nope")


def test_wrapper_overhead_bench_runs():
    rates = train_rllib.wrapper_overhead(EnvOptions(horizon=1.0), n_steps=50, repeats=1)
    assert set(rates) == {"bare ParallelEnv", "PlatoonMultiAgentEnv", "RLlib ParallelPettingZooEnv"}
    assert all(math.isfinite(r) and r > 0 for r in rates.values())
    cost = train_rllib.wrapper_cost(EnvOptions(horizon=1.0), n_steps=200, repeats=1)
    assert set(cost) == {"PlatoonMultiAgentEnv", "RLlib ParallelPettingZooEnv"}
    assert all(math.isfinite(us) for us in cost.values())


@pytest.mark.filterwarnings("ignore:.*Overriding environment rllib-multi-agent-env-v0")
def test_sampling_bench_runs(local_ray):
    args = tyro.cli(
        train_rllib.Args, args=[*TINY, "--train-batch-size", "120", "--minibatch-size", "60"]
    )
    rate = train_rllib.sampling_rate(args, num_env_runners=0, n_steps=40)
    assert rate["env_steps"] >= 40 and rate["env_steps_per_s"] > 0
    assert rate["agent_steps"] == 6 * rate["env_steps"] and rate["agent_steps_per_s"] > 0
    assert len(rate["env_steps_per_cpu_s"]) == 1 and rate["env_steps_per_cpu_s"][0] > 0


# -- training through the script -----------------------------------------------------------------
def test_training_reports_a_finite_return_and_writes_its_outputs(shared_run):
    args, summary = shared_run
    run_dir = Path(summary["run_dir"])
    metrics = summary["metrics"]
    assert metrics["iteration"] == 2
    assert metrics["agent_steps"] >= 2 * 600
    assert metrics["num_episodes"] > 0
    assert math.isfinite(metrics["episode_return_mean"]) and metrics["episode_return_mean"] < 0
    assert math.isfinite(metrics[f"{SHARED_POLICY}/policy_loss"])
    lines = [json.loads(x) for x in (run_dir / "progress.jsonl").read_text().splitlines()]
    assert [x["iteration"] for x in lines] == [1, 2]
    assert all(math.isfinite(x["episode_return_mean"]) for x in lines)
    record = json.loads((run_dir / "args.json").read_text())
    assert record["decision_period"] == 5
    assert math.isclose(record["decision_period_s"], 0.05)
    assert record["env_options"] == args.env.to_dict()
    assert record["args"]["num_env_runners"] == 2
    assert record["possible_agents"] == [f"follower_{i}" for i in range(1, 7)]
    assert list(run_dir.glob("events.out.tfevents.*"))
    assert (run_dir / "checkpoints" / "iter_000001").is_dir()
    checkpoint = resolve_checkpoint(run_dir)
    assert checkpoint == Path(summary["checkpoint"])
    assert json.loads((checkpoint / "platoon_rllib.json").read_text())["iterations"] == 2


def test_checkpoint_restores_as_a_policy(shared_run):
    _, summary = shared_run
    policy = load_rllib_policy(summary["run_dir"])
    assert isinstance(policy, RLlibPolicy) and policy.module_ids == [SHARED_POLICY]
    assert policy.decision_period == 5 and policy._filter is not None
    assert policy.evaluation_options.action_repeat == 1
    env = policy.evaluation_options.parallel_env()  # at the control period
    inputs, episode_return, diverged = rollout(policy, env, seed=0)
    assert inputs.shape == (100, 6) and not diverged
    assert np.all(np.abs(inputs) <= env.config.u_max)
    assert math.isfinite(episode_return)
    held = inputs.reshape(20, 5, 6)  # one decision held over 5 control periods
    assert np.all(held == held[:, :1])
    # the same episode in the training env (action_repeat = 5), one decision per step
    train_env = policy.env_options.parallel_env()
    obs, _ = train_env.reset(seed=0)
    policy.reset(train_env, seed=0)
    total = 0.0
    while train_env.agents:
        actions = policy(obs)
        assert all(a.shape == (1,) and a.dtype == np.float32 for a in actions.values())
        assert all(-1.0 <= float(a[0]) <= 1.0 for a in actions.values())
        obs, rewards, *_ = train_env.step(actions)
        total += sum(rewards.values())
    assert math.isclose(total, episode_return, rel_tol=1e-9)


def test_policy_is_batched_greedy_and_checks_its_input(shared_run):
    _, summary = shared_run
    policy = make_rllib_policy(f"rllib:{summary['checkpoint']}")
    d = policy.obs_shape[0]
    rng = np.random.default_rng(1)
    obs = rng.normal(scale=5.0, size=(4, 6, d)).astype(np.float32)
    actions = policy.decide(obs)
    assert actions.shape == (4, 6, 1) and actions.dtype == np.float32
    assert np.all(np.abs(actions) <= 1.0)
    np.testing.assert_array_equal(policy.decide(obs), actions)  # deterministic
    for b in range(4):  # batching does not change a platoon's actions
        np.testing.assert_allclose(policy.decide(obs[b : b + 1])[0], actions[b], atol=1e-6)
    with pytest.raises(ValueError, match="shape"):
        policy.decide(obs[..., :-1])
    with pytest.raises(ValueError, match="finite"):
        policy.decide(np.full((1, 6, d), np.nan, np.float32))
    with pytest.raises(ValueError, match="reset"):
        make_rllib_policy(f"rllib:{summary['checkpoint']}").act(obs)
    with pytest.raises(ValueError, match="layouts differ"):
        policy.reset(EnvOptions(scenario="paper-dag").parallel_env())
    with pytest.raises(ValueError, match="not an RLlib"):
        load_rllib_policy(summary["run_dir"] + "/checkpoints")
    with pytest.raises(ValueError, match="rllib:<checkpoint path>"):
        make_rllib_policy("rllib:")


def test_checkpoint_loads_through_the_registry_only_with_the_opt_in(shared_run):
    from baselines import make_policy

    _, summary = shared_run
    name = f"rllib:{summary['run_dir']}"
    with pytest.raises(UntrustedCheckpointError, match="trust_checkpoint=True"):
        make_policy(name)
    with pytest.warns(TrustedCheckpointWarning, match="arbitrary code"):
        policy = make_policy(name, seed=0, trust_checkpoint=True)
    assert isinstance(policy, RLlibPolicy) and policy.checkpoint == Path(summary["checkpoint"])
    by_checkpoint = make_rllib_policy(f"rllib:{summary['checkpoint']}")
    assert by_checkpoint.checkpoint == Path(summary["checkpoint"])
    with pytest.raises(ValueError, match="rllib:<checkpoint path>"):
        make_policy("rllib:")


def test_policy_normalizes_as_rllibs_filter(shared_run):
    from ray.rllib.connectors.env_to_module import EnvToModulePipeline

    _, summary = shared_run
    policy = load_rllib_policy(summary["checkpoint"])
    path = Path(summary["checkpoint"], "env_runner", "env_to_module_connector")
    (mean_std,) = [
        c
        for c in EnvToModulePipeline.from_checkpoint(str(path)).connectors
        if type(c).__name__ == "MeanStdFilter"
    ]
    obs = np.random.default_rng(2).normal(scale=3.0, size=(3, 6, policy.obs_shape[0]))
    obs = obs.astype(np.float32)
    filters = [mean_std._filters[a] for a in policy.possible_agents]  # RLlib's own filters
    expected = np.stack([f(obs[:, i], update=False) for i, f in enumerate(filters)], axis=1)
    np.testing.assert_allclose(policy._filter(obs), expected, rtol=1e-5, atol=1e-5)
    assert min(policy._filter.num_pushes) > 0


# RLlib's local env runner gym-registers its env again in a process that built one before.
@pytest.mark.filterwarnings("ignore:.*Overriding environment rllib-multi-agent-env-v0")
def test_training_resumes_from_a_checkpoint_and_per_vehicle_policies(
    shared_run, local_ray, tmp_path
):
    """Resume the shared run (1 more iteration, sampling in the driver), then a per-vehicle run."""
    _, summary = shared_run
    argv = [
        *TINY,
        "--num-env-runners", "0",
        "--train-batch-size", "600",
        "--minibatch-size", "300",
        "--n-epochs", "1",
        "--num-iterations", "1",
        "--checkpoint-every", "0",
        "--output-dir", str(tmp_path),
        "--seed", "3",
        "--no-progress-bar",
        "--no-tensorboard",
    ]  # fmt: skip
    resumed = train_rllib.main(
        tyro.cli(
            train_rllib.Args,
            args=[
                *argv,
                "--run-name",
                "resumed",
                "--resume-from",
                summary["run_dir"],
                "--trust-checkpoint",
            ],
        )
    )
    assert resumed["metrics"]["iteration"] == 3  # continued from iteration 2
    assert resumed["metrics"]["agent_steps"] > summary["metrics"]["agent_steps"]

    per_vehicle = train_rllib.main(
        tyro.cli(
            train_rllib.Args,
            args=[*argv, "--run-name", "per-vehicle", "--policy-mode", "per-vehicle"],
        )
    )
    assert math.isfinite(per_vehicle["metrics"]["episode_return_mean"])
    policy = load_rllib_policy(per_vehicle["checkpoint"])
    assert policy.module_ids == [f"follower_{i}" for i in range(1, 7)]
    env = policy.evaluation_options.parallel_env()
    inputs, episode_return, _ = rollout(policy, env, seed=1)
    assert math.isfinite(episode_return)
    assert np.all(np.abs(inputs) <= env.config.u_max)


def test_rllib_agent_appears_in_the_evaluation_table(shared_run, tmp_path):
    """``scripts/evaluate.py --policies rllib:<run>``: the same table as every other policy; a
    layout the agent was not trained on (``random``: two neighbour slots) is not applicable."""
    from baselines.evaluation import run_evaluation
    from baselines.rl.env_options import EnvOptions

    _, summary = shared_run
    name = f"rllib:{summary['run_dir']}"
    options = EnvOptions(horizon=2.0, divergence_bound=1000.0)
    run_evaluation(["mrac", name], ["paper", "random"], [20_000, 20_001], options, tmp_path,
                   plots=False, trust_checkpoint=True, log=lambda line: None)  # fmt: skip
    rows = {(r["policy"], r["scenario"]): r for r in evaluate_rows(tmp_path / "table.csv")}
    assert set(rows) == {(p, s) for p in ("mrac", name) for s in ("paper", "random")}
    assert rows[(name, "random")]["note"].startswith("n/a")
    agent = rows[(name, "paper")]
    assert int(agent["n"]) == 2
    for key in ("tracking_iae_mean", "return_mean"):
        assert np.isfinite(float(agent[key])), (key, agent[key])
    assert name in (tmp_path / "table.md").read_text()


def evaluate_rows(path: Path) -> list[dict[str, str]]:
    import csv

    with path.open() as fh:
        return list(csv.DictReader(fh))


# -- runners: their own platoons, sampling that stalls ---------------------------------------------
@pytest.mark.filterwarnings("ignore:.*Overriding environment rllib-multi-agent-env-v0")
def test_each_env_of_each_runner_steps_its_own_platoon(local_ray):
    """2 remote env runners x 2 envs: the envs step the run's training platoons 2..5 (runner w,
    env k: platoon 2 w + k), four different platoons."""
    from platoon_env.suite import training_seeds

    args = tyro.cli(
        train_rllib.Args,
        args=[
            *TINY,
            "--env.scenario", "random",
            "--num-env-runners", "2",
            "--num-envs-per-env-runner", "2",
            "--train-batch-size", "240",
            "--minibatch-size", "120",
            "--seed", "6",
        ],
    )  # fmt: skip
    algo = train_rllib.ppo_config(args).build_algo()
    try:
        group = algo.env_runner_group

        def platoons(runner):
            runner.sample(num_timesteps=60)
            envs = [env.unwrapped for env in runner.env.envs]
            return [env.platoon_seed for env in envs], [env.par_env.plant.a1 for env in envs]

        seeds, plants = zip(*group.foreach_env_runner(platoons, local_env_runner=False))
    finally:
        algo.stop()
    assert [s for runner in seeds for s in runner] == training_seeds(6, 6)[2:]
    assert len({tuple(np.ravel(a)) for runner in plants for a in runner}) == 4


@pytest.mark.filterwarnings("ignore:.*Overriding environment rllib-multi-agent-env-v0")
def test_a_run_whose_runners_time_out_stops_with_an_error(local_ray, tmp_path):
    """Remote runners that cannot return a fragment within --sample-timeout-s: RLlib's
    iterations sample nothing; the run stops after --no-progress-timeout-s with one error."""
    args = tyro.cli(
        train_rllib.Args,
        args=[
            *TINY,
            "--num-env-runners", "2",
            "--train-batch-size", "12000",
            "--minibatch-size", "3000",
            "--rollout-fragment-length", "6000",
            "--sample-timeout-s", "0.01",
            "--no-progress-timeout-s", "5",
            "--no-progress-bar",
            "--no-tensorboard",
            "--output-dir", str(tmp_path),
            "--run-name", "stalled",
        ],
    )  # fmt: skip
    with pytest.raises(TimeoutError, match=r"no env step sampled for \d+ s \(--no-progress"):
        train_rllib.main(args)
    assert (tmp_path / "stalled" / "progress.jsonl").read_text().count("\n") >= 1


def test_seed_plan_decodes_rllibs_first_reset_seed():
    """RLlib seeds runner w's env k with run_seed + w + k; the plan maps it to the run's platoon
    w K + k (K envs per runner); another seed (RLlib's env check uses 42) is used as given."""
    from baselines.rl.rllib_env import training_env_config
    from platoon_env.suite import training_seeds

    config = training_env_config(EnvOptions(scenario="random"), run_seed=5, envs_per_runner=3)
    env = env_creator(EnvContext(config, worker_index=2))
    env.reset(seed=5 + 2 + 1)
    assert env.platoon_seed == training_seeds(5, 9)[2 * 3 + 1]
    bare = EnvOptions(scenario="random").parallel_env()
    obs, _ = bare.reset(seed=env.platoon_seed)
    again, _ = env.reset(seed=5 + 2 + 1)
    assert all(np.array_equal(obs[a], again[a]) for a in obs)
    env.reset(seed=42)
    assert env.platoon_seed == 42
    with pytest.raises(ValueError, match="run seed must be an integer"):
        training_env_config(EnvOptions(), run_seed=-1, envs_per_runner=1)
