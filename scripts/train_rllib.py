"""Train followers with PPO on Ray RLlib (new API stack), locally or on a Ray cluster.

CleanRL-style: a dataclass of arguments parsed by `tyro` (the env flags are the shared
`baselines.rl.env_options.EnvOptions`, `--env.scenario`, `--env.action-repeat`, ... as in
`scripts/train.py`), a seeding block, a run name, TensorBoard scalars and a progress bar.

Outputs under `<output-dir>/<run-name>/`:

* `args.json`: the command, every argument, the env options, the decision period (in control
  periods and in seconds), wall time and final metrics;
* `checkpoint/`: the final RLlib algorithm checkpoint (with `platoon_rllib.json`, the same
  record, inside it), `checkpoints/iter_XXXXXX/`: periodic ones;
* `progress.jsonl`: one line of metrics per training iteration, `summary.json`: the last;
* TensorBoard event files.

Evaluate a checkpoint with the project's tools: its policy name is `rllib:<path>` (a run
directory or a checkpoint), e.g. `python scripts/evaluate.py --policies mrac
rllib:runs/<run-name>`; in code `baselines.make_policy` or
`baselines.rl.rllib_policy.load_rllib_policy` (a `PlatoonPolicy`).

On a cluster every node needs this checkout installed (`pip install -e ".[rllib]"`): env
runners import `platoon_env` and `baselines`.

Examples:

```text
python scripts/train_rllib.py --env.scenario paper --env.action-repeat 10 \
    --total-timesteps 200000 --num-env-runners 2
python scripts/train_rllib.py --address auto --num-env-runners 32 --seed 3   # on a cluster
python scripts/train_rllib.py --bench                                        # throughput
```

"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import random
import shlex
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import cli
import numpy as np

try:
    from baselines.rl.cards import check_layers, require_trust
    from baselines.rl.env_options import EnvOptions
    from baselines.rl.rllib_env import (
        ENV_NAME,
        PlatoonMultiAgentEnv,
        multi_agent_setup,
        observation_filter_connector,
        register,
        training_env_config,
    )
    from baselines.rl.rllib_policy import METADATA_FILE, resolve_checkpoint
except ModuleNotFoundError as _err:
    cli.missing_dependency(_err, "rllib")
from platoon_env.config import integer, real
from platoon_env.suite import training_seeds


@dataclass
class Args:
    """PPO on RLlib for the platoon followers. Budgets count agent-steps (one follower's decision),
    as in `scripts/train.py`."""

    env: EnvOptions = field(default_factory=lambda: EnvOptions(action_repeat=10))
    """scenario, decision period (action_repeat control periods), reward weights"""
    exp_name: str = "rllib_ppo"
    """experiment name (part of the run name)"""
    run_name: str | None = None
    """run name (default: scenario__rllib-ppo__exp_name__seed__time)"""
    output_dir: str = "runs"
    """where runs are written"""
    seed: int = 1
    """run seed: of Python, numpy, torch and RLlib; env k of env runner w steps the platoon
    w * num_envs_per_env_runner + k of platoon_env.suite.training_seeds(seed, ...)"""
    policy_mode: Literal["shared", "per-vehicle"] = "shared"
    """one policy shared by all followers (parameter sharing) or one policy per vehicle"""
    total_timesteps: int = 2_000_000
    """training budget in agent-steps"""
    num_iterations: int | None = None
    """optional cap on the training iterations of this invocation (whichever budget ends first)"""
    num_env_runners: int = 2
    """remote sampling actors (0: sample in the driver process)"""
    num_envs_per_env_runner: int = 1
    """platoons per env runner (RLlib steps them one after the other: its multi-agent runner
    has only sync vectorization, see docs/rl-libraries.md)"""
    rollout_fragment_length: int | None = None
    """env steps per env and sample call of a runner (None: RLlib's "auto", the train batch
    split over the runners' envs)"""
    sample_timeout_s: float = 60.0
    """RLlib's sample_timeout_s: how long a training iteration waits for remote runners"""
    no_progress_timeout_s: float = 600.0
    """stop with an error when no env step was sampled for this long (a run whose runners time
    out would otherwise loop without end)"""
    episodes_to_numpy: bool = False
    """RLlib's episodes_to_numpy (its default True). Ray 2.60 numpy-izes every episode finished
    so far in a sample call again each time one finishes: quadratic in the episodes per call,
    measured 2.2x slower per env step for 4000-step samples of short (diverging) episodes"""
    address: str | None = None
    """Ray cluster to join (`auto` or `HOST:PORT`); default: start a local Ray instance"""
    num_cpus: int | None = None
    """CPUs of the local Ray instance (default max(1, num_env_runners)); not with --address"""
    resume_from: str | None = None
    """continue training from this checkpoint (or run directory) of a run with the same env and
    policy options; the budget counts the agent-steps of the restored run"""
    trust_checkpoint: bool = False
    """required with --resume-from: RLlib checkpoints hold pickles, which run code when loaded"""
    torch_threads: int = 1
    """torch.set_num_threads of the driver (the learner)"""
    progress_bar: bool = True
    """show a progress bar"""
    tensorboard: bool = True
    """write TensorBoard scalars to the run directory"""
    checkpoint_every: int = 10
    """save a checkpoint every this many iterations (0: only the final one)"""
    eval_every: int = 0
    """every this many iterations (and after the last) evaluate the deterministic policy on one
    episode of --eval-horizon s at the control period (a checkpoint is saved for it):
    `eval_*` in progress.jsonl, `final_eval` in args.json (0: never)"""
    eval_horizon: float = 40.0
    """length [s] of the evaluation episode"""

    # normalisation
    norm_obs: bool = True
    """normalise observations (RLlib's MeanStdFilter connector, per agent; saved in checkpoints)"""

    reward_scale: float = 1.0
    """learner-side: GAE, the value targets and the loss see the env's reward times this
    (baselines.rl.rllib_learner); the env, RLlib's logged returns and evaluations are unscaled"""

    # PPO
    train_batch_size: int = 16_000
    """agent-steps per training iteration (train_batch_size_per_learner)"""
    minibatch_size: int = 2048
    """SGD minibatch in agent-steps"""
    n_epochs: int = 10
    """SGD passes over each training batch"""
    learning_rate: float = 3e-4
    """Adam learning rate"""
    gamma: float = 0.99
    """discount per decision"""
    gae_lambda: float = 0.95
    """GAE lambda"""
    clip_range: float = 0.2
    """clipping of the probability ratio"""
    vf_clip_param: float = 1e4
    """clip of the value loss (RLlib's default 10 is far below the scale of these returns)"""
    ent_coef: float = 0.0
    """entropy bonus"""
    max_grad_norm: float = 0.5
    """gradient clipping (global norm)"""
    net_arch: tuple[int, ...] = (64, 64)
    """hidden layers of the actor and of the critic (tanh)"""

    # benchmark
    bench: bool = False
    """instead of training: measure env steps/s of the bare env, the RLlib wrappers and RLlib
    sampling with --bench-runners env runners; writes bench.json to the run directory"""
    bench_steps: int = 4000
    """env steps per measurement (per env runner when sampling)"""
    bench_runners: tuple[int, ...] = (1, 2)
    """numbers of env runners to measure sampling with"""


# -- configuration ---------------------------------------------------------------------------------
def ppo_config(args: Args, num_env_runners: int | None = None):
    """The `PPOConfig` of `args` (env registered)."""
    from ray.rllib.algorithms.ppo import PPOConfig

    register()
    policies, mapping = multi_agent_setup(args.env, args.policy_mode)
    runners = args.num_env_runners if num_env_runners is None else num_env_runners
    env_to_module = observation_filter_connector if args.norm_obs else None
    config = PPOConfig()
    if args.reward_scale != 1.0:
        from baselines.rl.rllib_learner import REWARD_SCALE_KEY, PlatoonPPOTorchLearner

        config.training(
            learner_class=PlatoonPPOTorchLearner,
            learner_config_dict={REWARD_SCALE_KEY: args.reward_scale},
        )
    return (
        config.environment(
            ENV_NAME,
            env_config=training_env_config(args.env, args.seed, args.num_envs_per_env_runner),
        )
        .env_runners(
            num_env_runners=runners,
            num_envs_per_env_runner=args.num_envs_per_env_runner,
            rollout_fragment_length=args.rollout_fragment_length or "auto",
            sample_timeout_s=args.sample_timeout_s,
            env_to_module_connector=env_to_module,
            episodes_to_numpy=args.episodes_to_numpy,
        )
        .multi_agent(policies=policies, policy_mapping_fn=mapping, count_steps_by="agent_steps")
        .rl_module(
            model_config={
                "fcnet_hiddens": list(args.net_arch),
                "fcnet_activation": "tanh",
                "vf_share_layers": False,
            }
        )
        .training(
            train_batch_size_per_learner=args.train_batch_size,
            minibatch_size=args.minibatch_size,
            num_epochs=args.n_epochs,
            lr=args.learning_rate,
            gamma=args.gamma,
            lambda_=args.gae_lambda,
            clip_param=args.clip_range,
            vf_clip_param=args.vf_clip_param,
            entropy_coeff=args.ent_coef,
            grad_clip=args.max_grad_norm,
            grad_clip_by="global_norm",
        )
        .debugging(seed=args.seed)
    )


def check_args(args: Args) -> None:
    """Type and range checks (`ValueError`/`TypeError` naming the flag) before Ray starts."""
    for name, value, low in (
        ("total_timesteps", args.total_timesteps, 1),
        ("train_batch_size", args.train_batch_size, 1),
        ("minibatch_size", args.minibatch_size, 1),
        ("n_epochs", args.n_epochs, 1),
        ("torch_threads", args.torch_threads, 1),
        ("num_envs_per_env_runner", args.num_envs_per_env_runner, 1),
        ("bench_steps", args.bench_steps, 1),
        ("num_env_runners", args.num_env_runners, 0),
        ("checkpoint_every", args.checkpoint_every, 0),
        ("eval_every", args.eval_every, 0),
    ):
        integer(f"--{name.replace('_', '-')}", value, low, 10**12)
    if args.num_iterations is not None:
        integer("--num-iterations", args.num_iterations, 1, 10**9)
    if args.rollout_fragment_length is not None:
        integer("--rollout-fragment-length", args.rollout_fragment_length, 1, 10**9)
    real("--sample-timeout-s", args.sample_timeout_s, 0.0, 1e7, low_open=True)
    real("--no-progress-timeout-s", args.no_progress_timeout_s, 0.0, 1e9, low_open=True)
    if args.num_cpus is not None:
        integer("--num-cpus", args.num_cpus, 1, 1 << 16)
    training_seeds(args.seed, 1)  # a run seed in [0, 2047]
    real("--reward-scale", args.reward_scale, 0.0, 1e12, low_open=True)
    real("--eval-horizon", args.eval_horizon, 0.0, 1e7, low_open=True)
    real("--learning-rate", args.learning_rate, 0.0, 1.0, low_open=True)
    real("--gamma", args.gamma, 0.0, 1.0, low_open=True)
    real("--gae-lambda", args.gae_lambda, 0.0, 1.0)
    real("--clip-range", args.clip_range, 0.0, 10.0, low_open=True)
    real("--vf-clip-param", args.vf_clip_param, 0.0, 1e12, low_open=True)
    real("--ent-coef", args.ent_coef, 0.0, 1e3)
    real("--max-grad-norm", args.max_grad_norm, 0.0, 1e6, low_open=True)
    if args.address is not None and args.num_cpus is not None:
        raise ValueError("--num-cpus sizes a local Ray instance; drop it with --address")
    if not args.net_arch:
        raise ValueError("--net-arch needs at least one layer")
    check_layers("--net-arch", list(args.net_arch))
    for k, runners in enumerate(args.bench_runners):
        integer(f"--bench-runners[{k}]", runners, 0, 1024)
    PlatoonMultiAgentEnv(args.env).close()  # the env options are valid
    if args.resume_from is not None:
        require_trust(
            f"--resume-from {args.resume_from}",
            "RLlib checkpoints hold pickles, which run code when loaded",
            args.trust_checkpoint,
        )


def run_record(args: Args) -> dict[str, Any]:
    """Everything needed to rebuild the env and interpret a checkpoint (JSON-serialisable).

    `decision_period` is in control periods (= `env_options["action_repeat"]`), as in the
    `agent.json` of `scripts/train.py`; `decision_period_s` in seconds.
    """
    import ray

    env = args.env.parallel_env()
    record = {
        "algo": "ppo",
        "framework": "ray-rllib",
        "ray_version": ray.__version__,
        "command": shlex.join([Path(sys.argv[0]).name, *sys.argv[1:]]),
        "seed": args.seed,
        "total_timesteps": args.total_timesteps,
        "args": dataclasses.asdict(args),
        "env_options": args.env.to_dict(),
        "policy_mode": args.policy_mode,
        "possible_agents": list(env.possible_agents),
        "decision_period": env.config.action_repeat,
        "decision_period_s": env.config.decision_period,
        "control_period": env.config.control_period,
        "norm_obs": args.norm_obs,
    }
    env.close()
    return record


# -- Ray -------------------------------------------------------------------------------------------
def init_ray(args: Args, num_env_runners: int) -> bool:
    """Start (or join) Ray unless it already runs; returns whether this call started it."""
    import ray

    if ray.is_initialized():
        return False
    if args.address is not None:
        ray.init(address=args.address, include_dashboard=False)
    else:
        num_cpus = args.num_cpus if args.num_cpus is not None else max(1, num_env_runners)
        ray.init(num_cpus=num_cpus, include_dashboard=False)
    return True


def _get(result: dict[str, Any], path: str, default: float = math.nan) -> Any:
    value: Any = result
    for key in path.split("/"):
        if not isinstance(value, dict) or key not in value:
            return default
        value = value[key]
    return value


def iteration_metrics(result: dict[str, Any]) -> dict[str, float]:
    """Scalars of one `algo.train()` result (NaN where RLlib did not report them).

    `episode_return_mean` is RLlib's: the sum over followers of an episode's rewards (the
    `episode_return` of `baselines.evaluation`); `agent_return_mean` the mean over
    followers of their own returns.
    """
    agent_returns = _get(result, "env_runners/agent_episode_returns_mean", {})
    agent_steps = _get(result, "env_runners/num_agent_steps_sampled_lifetime", {})
    metrics = {
        "iteration": float(result["training_iteration"]),
        "agent_steps": float(sum(float(v) for v in agent_steps.values())),
        "env_steps": float(_get(result, "env_runners/num_env_steps_sampled_lifetime")),
        "episode_return_mean": float(_get(result, "env_runners/episode_return_mean")),
        "agent_return_mean": (
            float(np.mean([float(v) for v in agent_returns.values()]))
            if agent_returns
            else math.nan
        ),
        "episode_len_mean": float(_get(result, "env_runners/episode_len_mean")),
        "num_episodes": float(_get(result, "env_runners/num_episodes", 0)),
        "time_this_iter_s": float(result.get("time_this_iter_s", math.nan)),
        "sample_time_s": float(_get(result, "timers/env_runner_sampling_timer")),
        "learn_time_s": float(_get(result, "timers/learner_update_timer")),
    }
    for module_id, values in result.get("learners", {}).items():
        if module_id.startswith("__") or not isinstance(values, dict):
            continue
        for key in ("policy_loss", "vf_loss", "entropy", "mean_kl_loss", "vf_explained_var"):
            if key in values:
                metrics[f"{module_id}/{key}"] = float(values[key])
    return metrics


def evaluate_checkpoint(path: Path, horizon: float = 40.0) -> dict[str, float]:
    """`eval_*` metrics of `baselines.rl.curves.evaluate_episode` for a checkpoint."""
    import warnings

    from baselines.rl.cards import TrustedCheckpointWarning
    from baselines.rl.curves import evaluate_episode
    from baselines.rl.rllib_policy import RLlibPolicy

    with warnings.catch_warnings():  # the checkpoint this run has just written: trusted
        warnings.simplefilter("ignore", TrustedCheckpointWarning)
        policy = RLlibPolicy(path, trust_checkpoint=True)
    result = evaluate_episode(policy, policy.env_options, horizon=horizon)
    return {f"eval_{key}": value for key, value in result.items()}


def save_checkpoint(algo: Any, path: Path, record: dict[str, Any]) -> Path:
    path = path.resolve()
    path.mkdir(parents=True, exist_ok=True)
    algo.save_to_path(str(path))
    (path / METADATA_FILE).write_text(json.dumps(record, indent=2, default=str))
    return path


# -- training --------------------------------------------------------------------------------------
class NoProgressCheck:
    """Raises `TimeoutError` when the lifetime env steps have not grown for `timeout_s`."""

    def __init__(self, timeout_s: float, sample_timeout_s: float):
        self.timeout_s, self.sample_timeout_s = timeout_s, sample_timeout_s
        self.steps, self.since = -1.0, time.perf_counter()

    def update(self, env_steps: float) -> None:
        now = time.perf_counter()
        steps = 0.0 if math.isnan(env_steps) else env_steps
        if steps > self.steps:
            self.steps, self.since = steps, now
        elif now - self.since > self.timeout_s:
            raise TimeoutError(
                f"no env step sampled for {now - self.since:.0f} s (--no-progress-timeout-s "
                f"{self.timeout_s:g}): the env runners returned nothing within "
                f"--sample-timeout-s {self.sample_timeout_s:g}; raise it, lower "
                "--rollout-fragment-length, or use fewer --num-env-runners"
            )


def seed_everything(seed: int, torch_threads: int = 1) -> None:
    import torch

    random.seed(seed)
    np.random.seed(seed)  # noqa: NPY002 (the global generator, CleanRL-style)
    torch.manual_seed(seed)
    torch.set_num_threads(torch_threads)


def make_run_dir(args: Args) -> Path:
    name = args.run_name or (
        f"{args.env.scenario}__rllib-ppo__{args.exp_name}__{args.seed}__{int(time.time())}"
    )
    run_dir = Path(args.output_dir).resolve() / name  # absolute: pyarrow takes no relative URI
    run_dir.mkdir(parents=True, exist_ok=True)
    return run_dir


def train(args: Args) -> dict[str, Any]:
    """Train; returns `{"run_dir", "checkpoint", "metrics", ...}` (last iteration's metrics)."""
    import ray

    check_args(args)
    seed_everything(args.seed, args.torch_threads)
    run_dir = make_run_dir(args)
    record = run_record(args)
    (run_dir / "args.json").write_text(json.dumps(record, indent=2, default=str))
    writer = None
    if args.tensorboard:
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(str(run_dir))
        table = "\n".join(f"|{k}|{v}|" for k, v in dataclasses.asdict(args).items())
        writer.add_text("hyperparameters", f"|param|value|\n|-|-|\n{table}")

    started = init_ray(args, args.num_env_runners)
    algo = None
    bar = None
    start = time.perf_counter()
    try:
        algo = ppo_config(args).build_algo()
        if args.resume_from is not None:
            algo.restore_from_path(str(resolve_checkpoint(args.resume_from).resolve()))
        if args.progress_bar:
            from tqdm import tqdm

            bar = tqdm(total=args.total_timesteps, unit="agent-step", desc=run_dir.name)
        metrics: dict[str, float] = {}
        steps = 0
        iteration = 0
        progress = NoProgressCheck(args.no_progress_timeout_s, args.sample_timeout_s)
        with (run_dir / "progress.jsonl").open("w") as log:
            while steps < args.total_timesteps and (
                args.num_iterations is None or iteration < args.num_iterations
            ):
                result = algo.train()
                iteration += 1
                metrics = iteration_metrics(result)
                steps = int(metrics["agent_steps"])  # lifetime: counts a restored run's too
                progress.update(metrics["env_steps"])
                done_iterations = int(metrics["iteration"])
                if args.eval_every and done_iterations % args.eval_every == 0:
                    path = run_dir / "checkpoints" / f"iter_{done_iterations:06d}"
                    save_checkpoint(algo, path, record)
                    metrics.update(evaluate_checkpoint(path, args.eval_horizon))
                log.write(json.dumps(metrics) + "\n")
                log.flush()
                if writer is not None:
                    for key, value in metrics.items():
                        if key not in ("iteration", "agent_steps") and math.isfinite(value):
                            writer.add_scalar(f"rllib/{key}", value, steps)
                if bar is not None:
                    bar.update(max(0, min(steps, args.total_timesteps) - bar.n))
                    bar.set_postfix(
                        it=done_iterations,
                        ret=f"{metrics['episode_return_mean']:.4g}",
                        agent_ret=f"{metrics['agent_return_mean']:.4g}",
                    )
                if args.checkpoint_every and done_iterations % args.checkpoint_every == 0:
                    path = run_dir / "checkpoints" / f"iter_{done_iterations:06d}"
                    save_checkpoint(algo, path, record)
        wall = time.perf_counter() - start
        record["wall_time_s"] = wall
        record["agent_steps"] = steps
        record["iterations"] = int(metrics.get("iteration", 0))
        record["final_metrics"] = metrics
        checkpoint = save_checkpoint(algo, run_dir / "checkpoint", record)
        if args.eval_every:
            record["final_eval"] = evaluate_checkpoint(checkpoint, args.eval_horizon)
    finally:
        if bar is not None:
            bar.close()
        if writer is not None:
            writer.close()
        if algo is not None:
            algo.stop()
        if started:
            ray.shutdown()
    (run_dir / "args.json").write_text(json.dumps(record, indent=2, default=str))
    summary = {
        "run_dir": str(run_dir),
        "checkpoint": str(checkpoint),
        "wall_time_s": wall,
        "metrics": metrics,
        **({"final_eval": record["final_eval"]} if "final_eval" in record else {}),
    }
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    print(json.dumps(summary, indent=2))
    return summary


# -- benchmark -------------------------------------------------------------------------------------
def _random_actions(n_steps: int, agents: list[str], seed: int) -> list[dict[str, np.ndarray]]:
    rng = np.random.default_rng(seed)
    values = rng.uniform(-1.0, 1.0, size=(n_steps, len(agents), 1)).astype(np.float32)
    return [dict(zip(agents, row)) for row in values]


def _loop_rate(env: Any, actions: list[dict[str, np.ndarray]], seed: int) -> float:
    """Env steps/s of a reset/step loop over pre-drawn actions (resets counted, not stepped)."""
    env.reset(seed=seed)
    start = time.perf_counter()
    for action in actions:
        step = env.step(action)
        terminateds, truncateds = step[2], step[3]
        if "__all__" in terminateds:
            done = terminateds["__all__"] or truncateds["__all__"]
        else:
            done = any(terminateds.values()) or any(truncateds.values())
        if done:
            env.reset()
    return len(actions) / (time.perf_counter() - start)


def wrapper_overhead(options: EnvOptions, n_steps: int, seed: int = 0, repeats: int = 5):
    """Steps/s of the bare ParallelEnv and of the RLlib wrappers on the same random actions.

    Best of `repeats` interleaved runs each (a fixed platoon size: actions are drawn for
    `possible_agents`).
    """
    from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv

    bare = options.parallel_env()
    agents = list(bare.possible_agents)
    actions = _random_actions(n_steps, agents, seed)
    envs = {
        "bare ParallelEnv": bare,
        "PlatoonMultiAgentEnv": PlatoonMultiAgentEnv(options),
        "RLlib ParallelPettingZooEnv": ParallelPettingZooEnv(options.parallel_env()),
    }
    rates = dict.fromkeys(envs, 0.0)
    for _ in range(repeats):  # interleaved, so that load changes hit every env alike
        for name, env in envs.items():
            rates[name] = max(rates[name], _loop_rate(env, actions, seed))
    return rates


class _ReplayEnv:
    """Stands in for the ParallelEnv: replays one recorded transition (fresh dicts) per step."""

    def __init__(self, env: Any, seed: int):
        self.possible_agents = list(env.possible_agents)
        self.metadata, self.render_mode = env.metadata, None
        self._spaces = env
        self._reset = env.reset(seed=seed)
        self.agents = list(env.agents)
        zeros = {a: np.zeros(1, np.float32) for a in self.agents}
        self._step = env.step(zeros)

    def observation_space(self, agent: str):
        return self._spaces.observation_space(agent)

    def action_space(self, agent: str):
        return self._spaces.action_space(agent)

    def reset(self, seed: int | None = None, options: dict | None = None):
        obs, infos = self._reset
        return dict(obs), dict(infos)

    def step(self, actions: dict):
        obs, rewards, terminations, truncations, infos = self._step
        return dict(obs), dict(rewards), dict(terminations), dict(truncations), dict(infos)


def wrapper_cost(
    options: EnvOptions, n_steps: int = 20_000, seed: int = 0, repeats: int = 7
) -> dict[str, float]:
    """Microseconds per step that each RLlib wrapper adds to the env, measured in isolation.

    The wrapped env is replaced by `_ReplayEnv` (no physics), and the cost of stepping the
    replay env directly is subtracted: what remains is the wrapper's own work per step. Best of
    `repeats` runs; robust to the load of a shared machine, unlike the difference of two
    loops that each spend ~100x more time in the physics.
    """
    from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv

    def replay() -> _ReplayEnv:
        return _ReplayEnv(options.parallel_env(), seed)

    direct = replay()
    ours = PlatoonMultiAgentEnv(options)
    ours.par_env = replay()
    ours.agents = list(ours.par_env.agents)
    theirs = ParallelPettingZooEnv(replay())
    action = {a: np.zeros(1, np.float32) for a in direct.agents}

    def per_step(env: Any) -> float:
        best = math.inf
        for _ in range(repeats):
            start = time.perf_counter()
            for _ in range(n_steps):
                env.step(action)
            best = min(best, (time.perf_counter() - start) / n_steps)
        return best

    base = per_step(direct)
    return {
        "PlatoonMultiAgentEnv": 1e6 * (per_step(ours) - base),
        "RLlib ParallelPettingZooEnv": 1e6 * (per_step(theirs) - base),
    }


def _timed_sample(runner: Any, n_steps: int) -> tuple[int, float, float, int]:
    """`(env steps, CPU s, wall s, agent steps)` of one `sample` call, measured inside the
    env runner (agent steps: the live followers' decisions)."""
    cpu, wall = time.process_time(), time.perf_counter()
    episodes = runner.sample(num_timesteps=n_steps)
    cpu, wall = time.process_time() - cpu, time.perf_counter() - wall
    steps = sum(e.env_steps() for e in episodes)
    return int(steps), cpu, wall, int(sum(e.agent_steps() for e in episodes))


def sampling_rate(args: Args, num_env_runners: int, n_steps: int) -> dict[str, float]:
    """Env steps/s of RLlib sampling (policy inference included) with `num_env_runners`.

    Builds the PPO algorithm, samples once to warm up, then times one `sample` call of
    `n_steps` env steps on every env runner at once (in the driver for 0 runners). Reports
    the wall-clock rate seen by the driver and, from the CPU time of each runner process, the
    rate per busy core (what each runner reaches when it has a core to itself, robust to other
    load on the machine).
    """
    config = ppo_config(args, num_env_runners=num_env_runners)
    # ``sample(num_timesteps=...)`` counts agent-steps (count_steps_by="agent_steps").
    n_agents = len(PlatoonMultiAgentEnv(args.env).possible_agents)
    per_call = n_steps * n_agents if config.count_steps_by == "agent_steps" else n_steps
    algo = config.build_algo()
    try:
        group = algo.env_runner_group
        local = num_env_runners == 0

        def sample(runner: Any) -> tuple[int, float, float, int]:
            return _timed_sample(runner, per_call)

        group.foreach_env_runner(sample, local_env_runner=local)  # warm-up
        start = time.perf_counter()
        per_runner = group.foreach_env_runner(sample, local_env_runner=local)
        elapsed = time.perf_counter() - start
    finally:
        algo.stop()
    steps = sum(r[0] for r in per_runner)
    agent_steps = sum(r[3] for r in per_runner)
    return {
        "env_steps": float(steps),
        "agent_steps": float(agent_steps),
        "seconds": elapsed,
        "env_steps_per_s": steps / elapsed,
        "agent_steps_per_s": agent_steps / elapsed,
        "env_steps_per_cpu_s": [r[0] / r[1] for r in per_runner],
        "runner_cpu_share": [r[1] / r[2] for r in per_runner],
    }


def bench(args: Args) -> dict[str, Any]:
    """Throughput figures (printed and written to `<run dir>/bench.json`)."""
    import ray

    check_args(args)
    seed_everything(args.seed, args.torch_threads)
    run_dir = make_run_dir(args)
    n_agents = len(PlatoonMultiAgentEnv(args.env).possible_agents)
    results: dict[str, Any] = {"record": run_record(args), "n_agents": n_agents}
    if args.env.scenario != "random-size":
        rates = wrapper_overhead(args.env, args.bench_steps, seed=args.seed)
        bare = rates["bare ParallelEnv"]
        results["env_loop_steps_per_s"] = rates
        for name, rate in rates.items():
            print(
                f"{name:30s} {rate:10.0f} env steps/s  "
                f"({1e6 / rate:7.1f} us/step, {rate / bare:5.3f} of bare)"
            )
        cost = wrapper_cost(args.env, seed=args.seed)
        results["wrapper_cost_us_per_step"] = cost
        for name, us in cost.items():
            print(
                f"{name:30s} adds {us:6.2f} us/step in isolation "
                f"({100 * us * 1e-6 * bare:5.2f} % of a bare env step)"
            )
    started = init_ray(args, max(args.bench_runners))
    try:
        results["sampling"] = {}
        for n in args.bench_runners:
            rate = sampling_rate(args, n, args.bench_steps)
            results["sampling"][str(n)] = rate
            per_core = rate["env_steps_per_cpu_s"]
            share = rate["runner_cpu_share"]
            print(
                f"RLlib sampling, {n} env runner(s): {rate['env_steps_per_s']:8.0f} env steps/s "
                f"({rate['agent_steps_per_s']:8.0f} agent steps/s) wall; per busy "
                f"core {', '.join(f'{r:.0f}' for r in per_core)} env steps/s "
                f"(runners got {', '.join(f'{100 * c:.0f}%' for c in share)} of a core)"
            )
    finally:
        if started:
            ray.shutdown()
    (run_dir / "bench.json").write_text(json.dumps(results, indent=2, default=str))
    return results


def main(args: Args) -> dict[str, Any]:
    os.environ.setdefault("RAY_DEDUP_LOGS", "1")
    return bench(args) if args.bench else train(args)


if __name__ == "__main__":
    cli.run(main, Args)
