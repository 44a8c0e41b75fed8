"""Train a parameter-shared RL agent on the platoon with stable-baselines3 (PPO, SAC, TD3).

CleanRL style: every setting is a field of :class:`Args` (``tyro`` turns them into flags), one
seeding block, a run name, TensorBoard logs under ``runs/<run_name>/``, a progress bar. Every
follower of ``n_platoons`` platoons is one slot of the VecEnv (:mod:`baselines.rl.sb3_adapter`): one
policy, shared by all followers, trained on all their transitions. Observations and rewards are
normalised by SB3's ``VecNormalize`` (its statistics are saved with the model and used at
evaluation). Periodically the agent and the MRAC baseline are run on fixed evaluation seeds and
both scores are logged (``eval/*``).

Examples::

    python scripts/train.py --algo ppo --env.scenario paper --env.action-repeat 10
    python scripts/train.py --algo sac --env.scenario random --total-timesteps 500000
    python scripts/train.py --algo ppo --residual --env.scenario paper
    tensorboard --logdir runs

Output (``runs/<run_name>/``): ``model.zip``, ``vecnormalize.pkl``, ``agent.json`` (how it was
trained: command, seed, budget, decision period, wall time, throughput), ``agent.md``,
``checkpoints/`` and the TensorBoard events. ``--save-to agents/<name>`` also copies the final
agent there (how the shipped agents were made).
"""

from __future__ import annotations

import dataclasses
import json
import random
import shlex
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
import tyro
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, CheckpointCallback
from stable_baselines3.common.vec_env import VecMonitor, VecNormalize

from baselines import resolve_policy
from baselines.rl.env_options import EnvOptions, env_kwargs
from baselines.rl.residual import ResidualOptions
from baselines.rl.sb3_adapter import PlatoonVecEnv, make_vec_env
from baselines.rl.sb3_policy import (
    METADATA_FILE,
    MODEL_FILE,
    NORMALIZE_FILE,
    AgentMetadata,
    SB3Policy,
    algorithm_class,
)
from platoon_env.env import PlatoonParallelEnv
from platoon_env.recording import Trajectory, record_episode


@dataclass
class Args:
    """Training settings. Budgets count agent-steps: one follower's decision (a VecEnv slot)."""

    env: EnvOptions = field(default_factory=lambda: EnvOptions(action_repeat=10))
    """scenario, decision period (action_repeat control periods), reward weights"""
    algo: Literal["ppo", "sac", "td3"] = "ppo"
    """the SB3 algorithm"""
    residual: bool = False
    """learn a residual on the base controller (u = u_base + residual_u_max * a, clipped)"""
    residual_base: str = "mrac"
    """registry name of the base controller of the residual"""
    residual_u_max: float = 10.0
    """authority of the residual [input units]"""
    total_timesteps: int = 2_000_000
    """training budget in agent-steps"""
    seed: int = 1
    """seed of everything (platoon b of the VecEnv starts from seed + b)"""
    n_platoons: int = 8
    """platoons simulated in parallel (n_platoons * N VecEnv slots)"""
    exp_name: str = "train"
    """experiment name (part of the run name)"""
    run_name: str | None = None
    """run name (default: scenario__algo__exp_name__seed__time)"""
    output_dir: str = "runs"
    """where runs are written"""
    save_to: str | None = None
    """also copy the final agent into this directory (e.g. agents/ppo-paper)"""
    torch_threads: int = 1
    """torch.set_num_threads"""
    torch_deterministic: bool = True
    """torch.backends.cudnn.deterministic"""
    progress_bar: bool = True
    """show SB3's progress bar (tqdm + rich)"""
    verbose: int = 0
    """SB3 verbosity"""

    # normalisation
    norm_obs: bool = True
    """normalise observations (VecNormalize running mean/std)"""
    norm_reward: bool = True
    """normalise rewards by the running std of the discounted return"""
    clip_obs: float = 10.0
    """clip normalised observations to +-clip_obs"""

    # shared hyperparameters
    gamma: float = 0.99
    """discount per decision"""
    learning_rate: float = 3e-4
    """Adam learning rate (initial value when the schedule is linear)"""
    lr_schedule: Literal["constant", "linear"] = "linear"
    """learning rate constant, or decayed linearly to 0 over the budget"""
    net_arch: tuple[int, ...] = (64, 64)
    """hidden layers of the actor and of the critic"""

    # PPO
    n_steps: int = 128
    """PPO: rollout length per slot (rollout = n_steps * slots transitions)"""
    batch_size: int = 2048
    """PPO: minibatch size"""
    n_epochs: int = 10
    """PPO: epochs per rollout"""
    gae_lambda: float = 0.95
    """PPO: GAE lambda"""
    clip_range: float = 0.2
    """PPO: clipping of the probability ratio"""
    ent_coef: float = 0.0
    """PPO: entropy bonus"""
    max_grad_norm: float = 0.5
    """PPO: gradient clipping"""
    log_std_init: float = -0.5
    """PPO: initial log std of the Gaussian policy"""

    # SAC / TD3
    buffer_size: int = 1_000_000
    """SAC/TD3: replay buffer size"""
    learning_starts: int = 10_000
    """SAC/TD3: random transitions before learning"""
    off_policy_batch_size: int = 256
    """SAC/TD3: minibatch size"""
    tau: float = 0.005
    """SAC/TD3: target network update rate"""
    train_freq: int = 1
    """SAC/TD3: VecEnv steps between updates"""
    gradient_steps: int = 2
    """SAC/TD3: gradient steps per update"""
    target_entropy: float | None = None
    """SAC: target entropy (None: SB3's -dim(action) = -1; lower means less exploration noise)"""

    # evaluation and checkpoints
    eval_freq: int = 250_000
    """agent-steps between evaluations against the baseline (0: off)"""
    eval_seeds: tuple[int, ...] = (10_000, 10_001, 10_002)
    """evaluation seeds (never used for training)"""
    eval_baseline: str = "mrac"
    """registry name of the baseline to compare with"""
    eval_horizon: float | None = None
    """horizon [s] of evaluation episodes (default: the env's)"""
    checkpoint_freq: int = 500_000
    """agent-steps between checkpoints (0: off)"""


def default_run_name(args: Args) -> str:
    algo = f"residual-{args.algo}" if args.residual else args.algo
    return f"{args.env.scenario}__{algo}__{args.exp_name}__{args.seed}__{int(time.time())}"


def vecnormalize_of(env: Any) -> VecNormalize | None:
    while env is not None:
        if isinstance(env, VecNormalize):
            return env
        env = getattr(env, "venv", None)
    return None


def policy_from_model(model: Any, metadata: AgentMetadata, vecnorm: VecNormalize | None):
    """The current model as an :class:`SB3Policy` (with the current normalisation statistics)."""
    if vecnorm is None or not vecnorm.norm_obs:
        return SB3Policy(model, metadata)
    rms = vecnorm.obs_rms
    return SB3Policy(
        model, metadata, rms.mean.copy(), rms.var.copy(), vecnorm.clip_obs, vecnorm.epsilon
    )


def run_episodes(
    policy: Any, options: EnvOptions, seeds: list[int], **changes: Any
) -> list[Trajectory]:
    """Episodes of ``policy`` at the control period (``action_repeat = 1``), one per seed."""
    env = PlatoonParallelEnv(**env_kwargs(options, **{**changes, "action_repeat": 1}))
    return [record_episode(env, policy, seed=int(seed)) for seed in seeds]


def score(episodes: list[Trajectory]) -> dict[str, float]:
    """Mean return, tracking-error IAE and divergence fraction of evaluation episodes."""
    from platoon_env.metrics import iae

    def tracking_iae(ep: Trajectory) -> float:  # mean over followers, as scripts/evaluate.py
        return float(np.mean(iae(ep.time, ep.tracking_error[0])))

    return {
        "return": float(np.mean([ep.rewards.sum() for ep in episodes])),
        "tracking_iae": float(np.mean([tracking_iae(ep) for ep in episodes])),
        "diverged": float(np.mean([ep.diverged.mean() for ep in episodes])),
    }


class EvalAgainstBaselineCallback(BaseCallback):
    """Every ``eval_freq`` agent-steps, run the agent and the baseline on the eval seeds.

    Logs ``eval/agent_*`` and ``eval/baseline_*`` (return, tracking-error IAE, divergence
    fraction). The baseline is deterministic, so its score is computed once.
    """

    def __init__(self, args: Args, metadata: AgentMetadata, log_path: Path):
        super().__init__()
        self.args = args
        self.metadata = metadata
        self.log_path = log_path
        self.options = args.env
        self.changes = {} if args.eval_horizon is None else {"horizon": args.eval_horizon}
        self.baseline: dict[str, float] | None = None
        self.history: list[dict[str, float]] = []
        self._next = 0

    def _evaluate(self) -> None:
        seeds = list(self.args.eval_seeds)
        if self.baseline is None:
            baseline = resolve_policy(self.args.eval_baseline)
            self.baseline = score(run_episodes(baseline, self.options, seeds, **self.changes))
        policy = policy_from_model(self.model, self.metadata, vecnormalize_of(self.training_env))
        agent = score(run_episodes(policy, self.options, seeds, **self.changes))
        for key, value in agent.items():
            self.logger.record(f"eval/agent_{key}", value)
        for key, value in self.baseline.items():
            self.logger.record(f"eval/baseline_{key}", value)
        row = {"timesteps": self.num_timesteps, **{f"agent_{k}": v for k, v in agent.items()}}
        row.update({f"baseline_{k}": v for k, v in self.baseline.items()})
        self.history.append(row)
        with self.log_path.open("a") as fh:
            fh.write(json.dumps(row) + "\n")

    def _on_step(self) -> bool:
        if self.args.eval_freq > 0 and self.num_timesteps >= self._next:
            self._evaluate()
            self._next = self.num_timesteps + self.args.eval_freq
        return True

    def _on_training_end(self) -> None:
        if self.args.eval_freq > 0:
            self._evaluate()


class EnvTimeCallback(BaseCallback):
    """Logs ``perf/env_share``: time inside the VecEnv's ``step_wait`` over total wall time."""

    def __init__(self, vec_env: PlatoonVecEnv):
        super().__init__()
        self.vec_env = vec_env
        self.start = time.perf_counter()

    def _on_rollout_end(self) -> None:
        elapsed = time.perf_counter() - self.start
        self.logger.record("perf/env_share", self.vec_env.step_time / max(elapsed, 1e-9))
        self.logger.record("perf/agent_steps_per_s", self.num_timesteps / max(elapsed, 1e-9))

    def _on_step(self) -> bool:
        if self.model.__class__.__name__ != "PPO" and self.n_calls % 1000 == 0:
            self._on_rollout_end()
        return True


@dataclass(frozen=True)
class LinearSchedule:
    """``initial * progress_remaining`` (SB3 calls it with progress going from 1 to 0)."""

    initial: float

    def __call__(self, progress_remaining: float) -> float:
        return self.initial * progress_remaining


def _jsonable(value: Any) -> Any:
    if isinstance(value, LinearSchedule):
        return f"linear({value.initial:g} -> 0)"
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    return value


def algorithm_kwargs(args: Args, n_slots: int) -> dict[str, Any]:
    """Keyword arguments of the SB3 constructor (recorded in ``agent.json``)."""
    arch = list(args.net_arch)
    common: dict[str, Any] = {"gamma": args.gamma, "learning_rate": args.learning_rate}
    if args.lr_schedule == "linear":
        common["learning_rate"] = LinearSchedule(args.learning_rate)
    if args.algo == "ppo":
        batch = min(args.batch_size, args.n_steps * n_slots)
        return {
            **common,
            "n_steps": args.n_steps,
            "batch_size": batch,
            "n_epochs": args.n_epochs,
            "gae_lambda": args.gae_lambda,
            "clip_range": args.clip_range,
            "ent_coef": args.ent_coef,
            "max_grad_norm": args.max_grad_norm,
            "policy_kwargs": {
                "net_arch": {"pi": arch, "vf": arch},
                "log_std_init": args.log_std_init,
            },
        }
    off_policy = {}
    if args.algo == "sac" and args.target_entropy is not None:
        off_policy["target_entropy"] = args.target_entropy
    return {
        **common,
        **off_policy,
        "buffer_size": args.buffer_size,
        "learning_starts": args.learning_starts,
        "batch_size": args.off_policy_batch_size,
        "tau": args.tau,
        "train_freq": args.train_freq,
        "gradient_steps": args.gradient_steps,
        "policy_kwargs": {"net_arch": arch},
    }


def write_agent_card(path: Path, name: str, metadata: AgentMetadata) -> None:
    """``agent.md``: a human-readable summary of ``agent.json``."""
    env = metadata.env_options
    extra = metadata.extra
    lines = [
        f"# {name}",
        "",
        f"- algorithm: {metadata.algo.upper()}"
        + (f", residual on `{metadata.residual['base']}`" if metadata.residual else ""),
        f"- scenario: `{env.scenario}`",
        f"- decision period: {env.action_repeat} control periods = "
        f"{env.action_repeat * env.control_period:g} s (control period {env.control_period} s)",
        f"- reward weights: position {env.position_weight:g}, velocity {env.velocity_weight:g}, "
        f"effort {env.effort_weight:g}; episodes end at |x| > {env.divergence_bound:g} "
        f"(termination penalty {env.termination_penalty}, reward scale {env.reward_scale:g})",
        f"- seed: {metadata.seed}",
        f"- budget: {metadata.total_timesteps} agent-steps ({metadata.n_platoons} platoons in "
        "parallel)",
        f"- wall time: {metadata.wall_time_s:.0f} s",
        f"- training throughput: {extra.get('agent_steps_per_s', float('nan')):.0f} agent-steps/s"
        f" (env share {extra.get('env_share', float('nan')):.1%})",
        "",
        "Reproduce:",
        "",
        "```",
        metadata.command,
        "```",
        "",
        "Hyperparameters:",
        "",
        "```json",
        json.dumps(metadata.hyperparameters, indent=2),
        "```",
        "",
    ]
    path.write_text("\n".join(lines))


def main(args: Args) -> Path:
    run_name = args.run_name or default_run_name(args)
    run_dir = Path(args.output_dir) / run_name
    run_dir.mkdir(parents=True, exist_ok=True)
    command = "python scripts/train.py " + shlex.join(sys.argv[1:])

    # Seeding ------------------------------------------------------------------------------------
    random.seed(args.seed)
    np.random.seed(args.seed)  # noqa: NPY002 (the global generators some libraries use)
    torch.manual_seed(args.seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    torch.set_num_threads(args.torch_threads)

    # Env ----------------------------------------------------------------------------------------
    residual = (
        ResidualOptions(base=args.residual_base, u_max=args.residual_u_max)
        if args.residual
        else None
    )
    vec_env = make_vec_env(
        args.env,
        args.n_platoons,
        residual=residual,
    )
    env = VecNormalize(
        VecMonitor(vec_env),
        norm_obs=args.norm_obs,
        norm_reward=args.norm_reward,
        clip_obs=args.clip_obs,
        gamma=args.gamma,
    )

    # Agent --------------------------------------------------------------------------------------
    kwargs = algorithm_kwargs(args, vec_env.num_envs)
    metadata = AgentMetadata(
        algo=args.algo,
        env=args.env.to_dict(),
        residual=None if residual is None else dataclasses.asdict(residual),
        seed=args.seed,
        total_timesteps=args.total_timesteps,
        n_platoons=args.n_platoons,
        hyperparameters={
            **_jsonable(kwargs),
            "norm_obs": args.norm_obs,
            "norm_reward": args.norm_reward,
            "clip_obs": args.clip_obs,
        },
        command=command,
    )
    model = algorithm_class(args.algo)(
        "MlpPolicy",
        env,
        seed=args.seed,
        device="cpu",
        verbose=args.verbose,
        tensorboard_log=str(run_dir),
        **kwargs,
    )
    callbacks: list[BaseCallback] = [EnvTimeCallback(vec_env)]
    if args.checkpoint_freq > 0:
        callbacks.append(
            CheckpointCallback(
                save_freq=max(1, args.checkpoint_freq // vec_env.num_envs),
                save_path=str(run_dir / "checkpoints"),
                name_prefix="model",
                save_vecnormalize=True,
            )
        )
    evaluator = EvalAgainstBaselineCallback(args, metadata, run_dir / "eval.jsonl")
    callbacks.append(evaluator)

    start = time.perf_counter()
    model.learn(
        total_timesteps=args.total_timesteps,
        callback=CallbackList(callbacks),
        tb_log_name="tb",
        progress_bar=args.progress_bar,
    )
    wall = time.perf_counter() - start

    # Save ---------------------------------------------------------------------------------------
    extra: dict[str, Any] = {
        "agent_steps": int(model.num_timesteps),
        "agent_steps_per_s": model.num_timesteps / wall,
        "env_share": vec_env.step_time / wall,
        "backend": vec_env.backend.kind,
        "run_name": run_name,
        "versions": {
            "stable_baselines3": __import__("stable_baselines3").__version__,
            "torch": torch.__version__,
            "numpy": np.__version__,
        },
    }
    if evaluator.history:
        extra["final_eval"] = evaluator.history[-1]
    metadata = dataclasses.replace(metadata, wall_time_s=wall, extra=extra)
    model.save(run_dir / MODEL_FILE)
    env.save(str(run_dir / NORMALIZE_FILE))
    metadata.save(run_dir / METADATA_FILE)
    write_agent_card(run_dir / "agent.md", run_name, metadata)
    env.close()
    print(
        f"{run_name}: {model.num_timesteps} agent-steps in {wall:.1f} s "
        f"({extra['agent_steps_per_s']:.0f}/s, env share {extra['env_share']:.1%}) -> {run_dir}"
    )
    if evaluator.history:
        print("final eval:", json.dumps(evaluator.history[-1]))
    if args.save_to:
        target = Path(args.save_to)
        target.mkdir(parents=True, exist_ok=True)
        for name in (MODEL_FILE, NORMALIZE_FILE, METADATA_FILE):
            shutil.copy2(run_dir / name, target / name)
        write_agent_card(target / "agent.md", target.name, metadata)
    return run_dir


if __name__ == "__main__":
    main(tyro.cli(Args))
