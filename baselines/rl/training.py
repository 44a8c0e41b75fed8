"""Training of parameter-shared agents with stable-baselines3 (PPO, SAC, TD3 and sb3-contrib's
RecurrentPPO): what `scripts/train.py` runs.

CleanRL style: every setting is a field of [`Args`][baselines.rl.training.Args] (`tyro` turns
them into flags), one seeding block, a run name, TensorBoard logs under `runs/<run_name>/`, a
progress bar. Every follower of `n_platoons` platoons is one slot of the VecEnv
([`baselines.rl.sb3_adapter`][baselines.rl.sb3_adapter]): one policy, shared by all followers,
trained on all their transitions, on the env's own reward. Observations (and by default
rewards) are normalized by SB3's `VecNormalize`. `--suite PlatoonSuite-v1` trains on a
suite's training distribution with training seeds that never meet its evaluation seeds.
Periodically the agent and the MRAC baseline run on fixed evaluation seeds and both scores are
logged.

Every setting is type- and range-checked before anything is built or written
([`check_args`][baselines.rl.training.check_args]), the same way for flags and for the
settings a resumed run reads back from its card
([`args_from_json`][baselines.rl.training.args_from_json]), where no setting may name a path:
a resumed run writes into the directory given to `--resume-from` (and `--save-to`, if given
on the command line) only.

Ctrl-C or SIGTERM stops the run at the next rollout boundary (after the update on the rollout
in progress; a second Ctrl-C stops at once, unsaved) and saves all of it
([`save_training_state`][baselines.rl.resume.save_training_state]): the model, the
optimizers, every generator, the normalization statistics, the last observations and the
episodes of every platoon (`PlatoonVectorEnv.state_dict`). `--resume-from` continues from
there without a reset, so that a cut and resumed run ends with the tensors of an uncut one,
bit for bit (tested for PPO, RecurrentPPO, SAC, TD3 and residual PPO on the MRAC, whose
adaptive state is saved with the episodes: `ResidualVectorEnv.state_dict`).

Saves cannot tear (every file written to a temporary name and renamed; the resume state, then
the weights, then the card, which records the resume index's SHA-256); a directory an
interrupted save left is a clear error at resume or load.
"""

from __future__ import annotations

import dataclasses
import json
import random
import shlex
import signal
import sys
import time
import types
import typing
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.vec_env import VecMonitor, VecNormalize
from torch import nn

from baselines import resolve_policy
from baselines.rl.cards import (
    CARD_FILE,
    MAX_LSTM_LAYERS,
    MAX_LSTM_UNITS,
    README_FILE,
    RESIDUAL_BASES,
    WEIGHTS_FILE,
    AgentCard,
    check_layers,
    read_agent,
)
from baselines.rl.checkpoint import algorithm_class, policy_kwargs_to_json, save_agent
from baselines.rl.env_options import EnvOptions, env_kwargs
from baselines.rl.residual import ResidualOptions
from baselines.rl.resume import load_training_state, resume_sha256, save_training_state
from baselines.rl.sb3_adapter import make_vec_env
from baselines.rl.sb3_policy import SB3Policy
from baselines.rl.storage import PartialSaveError, write_atomic
from platoon_env.config import MAX_MAGNITUDE, boolean, from_dict, integer, real
from platoon_env.env import PlatoonParallelEnv
from platoon_env.recording import Trajectory, record_episode
from platoon_env.suite import check_training_seed, get_suite, training_seeds

ALGOS = ("ppo", "sac", "td3", "recurrent-ppo")

PATH_SETTINGS = ("output_dir", "run_name", "save_to", "resume_from")
"""Settings that name a place to write: taken from the command line, never from a card."""


@dataclass
class Args:
    """Training settings. Budgets count agent-steps: one follower's decision (a VecEnv slot)."""

    env: EnvOptions = field(default_factory=lambda: EnvOptions(action_repeat=10))
    """scenario, decision period (action_repeat control periods), reward, observation slots"""
    suite: str | None = None
    """train on this suite's training distribution (replaces env.scenario and its slots)"""
    algo: Literal["ppo", "sac", "td3", "recurrent-ppo"] = "ppo"
    """the algorithm (recurrent-ppo: sb3-contrib's RecurrentPPO, an LSTM policy)"""
    residual: bool = False
    """learn a residual on the base controller (u = u_base + residual_u_max * a, clipped)"""
    residual_base: str = "mrac"
    """the base controller of the residual (a model-based controller of the registry)"""
    residual_u_max: float = 10.0
    """authority of the residual [input units]"""
    total_timesteps: int = 2_000_000
    """training budget in agent-steps"""
    seed: int = 1
    """seed of the run, in [0, 2047]: the model's initialization and the platoons (platoon b of
    the VecEnv starts from seed * 2**20 + b, a block no other run draws from)"""
    n_platoons: int = 8
    """platoons simulated in parallel (n_platoons * N VecEnv slots)"""
    exp_name: str = "train"
    """experiment name (part of the run name)"""
    run_name: str | None = None
    """run name (default: scenario__algo__exp_name__seed__time)"""
    output_dir: str = "runs"
    """where runs are written"""
    save_to: str | None = None
    """also copy the final agent into this directory (e.g. agents/ppo-1)"""
    resume_from: str | None = None
    """continue the run of this directory (every other setting but --save-to is the run's)"""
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
    activation: Literal["Tanh", "ReLU"] | None = None
    """hidden activation (default: SB3's, Tanh for PPO, ReLU for SAC and TD3)"""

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
    lstm_hidden_size: int = 64
    """RecurrentPPO: LSTM units"""
    n_lstm_layers: int = 1
    """RecurrentPPO: LSTM layers"""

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
    """evaluation seeds of training (training-range seeds, never a suite's evaluation seeds)"""
    eval_baseline: str = "mrac"
    """the baseline to compare with (a model-based controller of the registry)"""
    eval_horizon: float | None = None
    """horizon [s] of evaluation episodes (default: the env's)"""
    checkpoint_freq: int = 500_000
    """agent-steps between checkpoints (0: off)"""


_HINTS = typing.get_type_hints(Args)


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _check_type(name: str, value: Any, kind: Any) -> None:
    """`TypeError` unless `value` has the annotated type `kind` (no coercion)."""
    origin, params = typing.get_origin(kind), typing.get_args(kind)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in params:
            return
        (kind,) = [p for p in params if p is not type(None)]
        _check_type(name, value, kind)
        return
    if origin is Literal:
        if not any(value == p and type(value) is type(p) for p in params):
            raise ValueError(f"{_flag(name)} must be one of {list(params)}, got {value!r}")
        return
    if origin is tuple:
        if not isinstance(value, tuple):
            raise TypeError(f"{_flag(name)} must be a tuple, got {value!r}")
        for k, item in enumerate(value):
            _check_type(f"{name}[{k}]", item, params[0])
        return
    if kind is bool:
        boolean(_flag(name), value)
    elif kind is int:
        integer(_flag(name), value)
    elif kind is float:
        real(_flag(name), value)
    elif kind is str:
        if not isinstance(value, str):
            raise TypeError(f"{_flag(name)} must be a string, got {value!r}")
    elif not isinstance(value, kind):
        raise TypeError(f"{_flag(name)} must be a {kind.__name__}, got {value!r}")


def _run_name(name: str) -> None:
    if not name or name in (".", "..") or "/" in name or "\\" in name or "\0" in name:
        raise ValueError(f"--run-name must be a plain directory name, got {name!r}")


def check_args(args: Args) -> None:
    """`ValueError`/`TypeError` naming the flag of every setting of the wrong type or out
    of range, and of bad combinations (before anything is built or written)."""
    for item in dataclasses.fields(Args):
        _check_type(item.name, getattr(args, item.name), _HINTS[item.name])
    if args.total_timesteps < 1:
        raise ValueError(f"--total-timesteps must be >= 1 agent-step, got {args.total_timesteps}")
    integer("--total-timesteps", args.total_timesteps, 1, 10**12)
    integer("--n-platoons", args.n_platoons, 1, 4096)
    training_seeds(args.seed, args.n_platoons)  # the run's block of platoon seeds exists
    for seed in args.eval_seeds:
        check_training_seed(seed)
    if args.run_name is not None:
        _run_name(args.run_name)
    integer("--torch-threads", args.torch_threads, 1, 1024)
    integer("--verbose", args.verbose, 0, 2)
    real("--residual-u-max", args.residual_u_max, 0.0, MAX_MAGNITUDE, low_open=True)
    for name, base in (
        ("--residual-base", args.residual_base),
        ("--eval-baseline", args.eval_baseline),
    ):
        if base not in RESIDUAL_BASES:
            raise ValueError(f"{name} must be a controller of {list(RESIDUAL_BASES)}, got {base!r}")
    real("--clip-obs", args.clip_obs, 0.0, 1e6, low_open=True)
    real("--gamma", args.gamma, 0.0, 1.0, low_open=True)
    real("--learning-rate", args.learning_rate, 0.0, 1.0, low_open=True)
    check_layers("--net-arch", list(args.net_arch))
    integer("--n-steps", args.n_steps, 1, 10**7)
    integer("--batch-size", args.batch_size, 2, 10**8)
    integer("--n-epochs", args.n_epochs, 1, 10**4)
    real("--gae-lambda", args.gae_lambda, 0.0, 1.0)
    real("--clip-range", args.clip_range, 0.0, 10.0, low_open=True)
    real("--ent-coef", args.ent_coef, 0.0, 1e3)
    real("--max-grad-norm", args.max_grad_norm, 0.0, 1e6, low_open=True)
    real("--log-std-init", args.log_std_init, -20.0, 2.0)
    integer("--lstm-hidden-size", args.lstm_hidden_size, 1, MAX_LSTM_UNITS)
    integer("--n-lstm-layers", args.n_lstm_layers, 1, MAX_LSTM_LAYERS)
    integer("--buffer-size", args.buffer_size, 1, 10**8)
    integer("--learning-starts", args.learning_starts, 0, 10**12)
    integer("--off-policy-batch-size", args.off_policy_batch_size, 1, 10**7)
    real("--tau", args.tau, 0.0, 1.0, low_open=True)
    integer("--train-freq", args.train_freq, 1, 10**6)
    integer("--gradient-steps", args.gradient_steps, 1, 10**5)
    if args.target_entropy is not None:
        real("--target-entropy", args.target_entropy, -1e3, 1e3)
    integer("--eval-freq", args.eval_freq, 0, 10**12)
    if args.eval_horizon is not None:
        real("--eval-horizon", args.eval_horizon, 0.0, 1e7, low_open=True)
    integer("--checkpoint-freq", args.checkpoint_freq, 0, 10**12)
    if args.residual and args.algo == "recurrent-ppo":
        raise ValueError("--residual is for feed-forward agents (ppo, sac, td3)")
    if args.suite is not None:
        get_suite(args.suite)


def default_run_name(args: Args) -> str:
    algo = f"residual-{args.algo}" if args.residual else args.algo
    where = args.suite or args.env.scenario
    return f"{where}__{algo}__{args.exp_name}__{args.seed}__{int(time.time())}"


def training_options(args: Args) -> tuple[EnvOptions, list[dict[str, Any]] | None]:
    """The env options of training and, with `--suite`, the mixture of its training tasks (the
    first task's scenario is the base; a task on another scenario names it in its part)."""
    if args.suite is None:
        return args.env, None
    suite = get_suite(args.suite)
    base = suite.training[0].scenario
    options = dataclasses.replace(
        args.env, scenario=base, observation_slots=suite.observation_slots
    )
    # a task on another scenario (v1's drawn references) names it in its part of the mixture
    return options, [
        {**({} if t.scenario == base else {"scenario": t.scenario}), **t.overrides}
        for t in suite.training
    ]


def run_episodes(
    policy: Any, options: EnvOptions, seeds: list[int], **changes: Any
) -> list[Trajectory]:
    """Episodes of `policy` at the control period (`action_repeat = 1`), one per seed."""
    env = PlatoonParallelEnv(**env_kwargs(options, **{**changes, "action_repeat": 1}))
    return [record_episode(env, policy, seed=int(seed)) for seed in seeds]


def score(episodes: list[Trajectory]) -> dict[str, float]:
    """Mean return, tracking-error IAE and divergence fraction of evaluation episodes."""
    from platoon_env.metrics import tracking_iae

    return {
        "return": float(np.mean([ep.rewards.sum() for ep in episodes])),
        "tracking_iae": float(np.mean([tracking_iae(ep.time, ep.states[0]) for ep in episodes])),
        "diverged": float(np.mean([ep.diverged.mean() for ep in episodes])),
    }


@dataclass(frozen=True)
class LinearSchedule:
    """`initial * progress_remaining` (SB3 calls it with progress going from 1 to 0)."""

    initial: float

    def __call__(self, progress_remaining: float) -> float:
        return self.initial * progress_remaining


def _jsonable(value: Any) -> Any:
    if isinstance(value, LinearSchedule):
        return f"linear({value.initial:g} -> 0)"
    if isinstance(value, type):
        return value.__name__
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    return value


def policy_kwargs(args: Args) -> dict[str, Any]:
    """The policy architecture (recorded on the card, rebuilt from it at load)."""
    arch = list(args.net_arch)
    default = "Tanh" if args.algo in ("ppo", "recurrent-ppo") else "ReLU"
    activation = {"Tanh": nn.Tanh, "ReLU": nn.ReLU}[args.activation or default]
    if args.algo in ("ppo", "recurrent-ppo"):
        kwargs: dict[str, Any] = {
            "net_arch": {"pi": arch, "vf": arch},
            "activation_fn": activation,
            "log_std_init": args.log_std_init,
        }
        if args.algo == "recurrent-ppo":
            kwargs.update(lstm_hidden_size=args.lstm_hidden_size, n_lstm_layers=args.n_lstm_layers)
        return kwargs
    return {"net_arch": arch, "activation_fn": activation}


def algorithm_kwargs(args: Args, n_slots: int) -> dict[str, Any]:
    """Keyword arguments of the SB3 constructor (recorded on the card)."""
    common: dict[str, Any] = {"gamma": args.gamma, "learning_rate": args.learning_rate}
    if args.lr_schedule == "linear":
        common["learning_rate"] = LinearSchedule(args.learning_rate)
    common["policy_kwargs"] = policy_kwargs(args)
    if args.algo in ("ppo", "recurrent-ppo"):
        return {
            **common,
            "n_steps": args.n_steps,
            "batch_size": min(args.batch_size, args.n_steps * n_slots),
            "n_epochs": args.n_epochs,
            "gae_lambda": args.gae_lambda,
            "clip_range": args.clip_range,
            "ent_coef": args.ent_coef,
            "max_grad_norm": args.max_grad_norm,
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
    }


class Run:
    """One training run: its env, model, card and files, and how they are saved."""

    def __init__(self, args: Args, run_dir: Path, command: str, previous: AgentCard | None):
        """`previous`: the card of the run to continue (`None` for a new run)."""
        self.args, self.run_dir, self.command = args, run_dir, command
        self.options, mixture = training_options(args)
        residual = (
            ResidualOptions(base=args.residual_base, u_max=args.residual_u_max)
            if args.residual
            else None
        )
        self.residual = residual
        self.vec_env = make_vec_env(self.options, args.n_platoons, residual, mixture)
        self.env = VecNormalize(
            VecMonitor(self.vec_env),
            norm_obs=args.norm_obs,
            norm_reward=args.norm_reward,
            clip_obs=args.clip_obs,
            gamma=args.gamma,
        )
        self.kwargs = algorithm_kwargs(args, self.vec_env.num_envs)
        policy = "MlpLstmPolicy" if args.algo == "recurrent-ppo" else "MlpPolicy"
        self.model = algorithm_class(args.algo)(
            policy,
            self.env,
            seed=args.seed,
            device="cpu",
            verbose=args.verbose,
            tensorboard_log=str(run_dir),
            **self.kwargs,
        )
        self.card = AgentCard(
            algo=args.algo,
            env=self.options.to_dict(),
            policy_kwargs=policy_kwargs_to_json(self.kwargs["policy_kwargs"]),
            residual=None if residual is None else dataclasses.asdict(residual),
            normalize_observations=args.norm_obs,
            clip_obs=args.clip_obs,
            epsilon=float(self.env.epsilon),
            seed=args.seed,
            total_timesteps=args.total_timesteps,
            n_platoons=args.n_platoons,
            hyperparameters={
                **_jsonable({k: v for k, v in self.kwargs.items() if k != "policy_kwargs"}),
                "norm_obs": args.norm_obs,
                "norm_reward": args.norm_reward,
                "mixture": mixture,
                "args": _args_json(args),
            },
            command=command,
        )
        self.wall_before = 0.0  # wall time of earlier sessions of a resumed run
        self.resumed_extra: dict[str, Any] = {}
        if previous is not None:
            plain = load_training_state(
                run_dir, self.model, self.env, self.vec_env, resume_sha256(previous)
            )
            if plain["num_timesteps"] != previous.agent_steps:
                raise PartialSaveError(
                    f"{run_dir}: the resume state is at agent-step {plain['num_timesteps']}, "
                    f"the card at {previous.agent_steps} (an interrupted save)"
                )
            self.resumed_extra = plain["extra"]
            self.wall_before = previous.wall_time_s
            self.card = dataclasses.replace(
                self.card,
                command=previous.command,
                extra={"resumed_by": [*previous.extra.get("resumed_by", []), command]},
            )

    def policy(self) -> SB3Policy:
        """The current model as a policy (with the current normalization statistics)."""
        rms = self.env.obs_rms
        mean, var = (rms.mean.copy(), rms.var.copy()) if self.args.norm_obs else (None, None)
        return SB3Policy(self.model.policy, self.card, mean, var)

    def save(self, directory: Path, wall: float, interrupted: bool, extra: dict) -> AgentCard:
        """The agent into `directory`: the weights, then the card, then `agent.md`."""
        rms = self.env.obs_rms
        card = dataclasses.replace(
            self.card,
            agent_steps=int(self.model.num_timesteps),
            interrupted=interrupted,
            wall_time_s=self.wall_before + wall,
            extra={**self.card.extra, **extra},
        )
        if self.args.norm_obs:
            card = save_agent(directory, self.model.policy, card, rms.mean, rms.var)
        else:
            card = save_agent(directory, self.model.policy, card)
        write_agent_md(directory / README_FILE, directory.name, card)
        return card


def _args_json(args: Args) -> dict[str, Any]:
    data = dataclasses.asdict(args)
    data["net_arch"] = list(args.net_arch)
    data["eval_seeds"] = list(args.eval_seeds)
    return data


def args_from_json(data: Any, run_dir: Path, save_to: str | None = None) -> Args:
    """The settings a run's card records, checked like command-line flags
    ([`check_args`][baselines.rl.training.check_args]); the settings that name a path
    ([`PATH_SETTINGS`][baselines.rl.training.PATH_SETTINGS]) are not read from the card: the
    run writes into `run_dir` (and `save_to`, given on the command line) only."""
    if not isinstance(data, dict):
        raise ValueError(f"{run_dir / CARD_FILE}: hyperparameters.args must be a JSON object")
    data = {k: v for k, v in data.items() if k not in PATH_SETTINGS}
    if not isinstance(data.get("env"), dict):
        raise ValueError(f"{run_dir / CARD_FILE}: hyperparameters.args.env must be an object")
    data["env"] = EnvOptions.from_dict(data["env"])
    for key in ("net_arch", "eval_seeds"):
        if key in data:
            if not isinstance(data[key], list):
                raise TypeError(f"--{key.replace('_', '-')} must be a list, got {data[key]!r}")
            data[key] = tuple(data[key])
    paths = {
        "output_dir": str(run_dir.parent),
        "run_name": run_dir.name,
        "save_to": save_to,
        "resume_from": str(run_dir),
    }
    args = from_dict(Args, {**data, **paths})
    check_args(args)
    return args


class StopAtBoundary(Exception):
    """Raised at the start of a rollout after a stop signal: the run stops at a rollout
    boundary, where its state is that of an uncut run at the same step."""


class StopOnSignal(BaseCallback):
    """After SIGINT (Ctrl-C) or SIGTERM, ends training at the next rollout boundary (after the
    update on the rollout in progress) so that the run is saved as it stands there; a second
    Ctrl-C interrupts at once."""

    def __init__(self):
        super().__init__()
        self.signal: int | None = None
        self._previous: dict[int, Any] = {}

    def _handler(self, signum: int, frame: Any) -> None:
        if self.signal is not None and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.signal = signum
        print(f"\nsignal {signum}: stopping after this rollout and saving the run", flush=True)

    def _on_training_start(self) -> None:
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._previous[sig] = signal.signal(sig, self._handler)

    def _on_rollout_start(self) -> None:
        if self.signal is not None:
            raise StopAtBoundary

    def _on_training_end(self) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous = {}

    def _on_step(self) -> bool:
        return True


class StatusCallback(BaseCallback):
    """`status.json` (agent-steps, wall time, throughput) and TensorBoard `perf/*` after
    every rollout (every 1000 steps off-policy)."""

    def __init__(self, run: Run):
        super().__init__()
        self.run = run
        self.start = time.perf_counter()

    def _on_rollout_end(self) -> None:
        elapsed = time.perf_counter() - self.start
        steps = self.model.num_timesteps
        status = {
            "agent_steps": int(steps),
            "total_timesteps": self.run.args.total_timesteps,
            "wall_time_s": elapsed,
            "env_share": self.run.vec_env.step_time / max(elapsed, 1e-9),
        }
        self.logger.record("perf/env_share", status["env_share"])
        write_atomic(self.run.run_dir / "status.json", (json.dumps(status) + "\n").encode())

    def _on_step(self) -> bool:
        if self.model.__class__.__name__ in ("SAC", "TD3") and self.n_calls % 1000 == 0:
            self._on_rollout_end()
        return True


class CheckpointCallback(BaseCallback):
    """Every `checkpoint_freq` agent-steps, the agent into `checkpoints/step_<n>/` (safe
    format, loadable with `sb3:`)."""

    def __init__(self, run: Run):
        super().__init__()
        self.run = run
        self.start = time.perf_counter()
        self._next = run.resumed_extra.get("next_checkpoint", run.args.checkpoint_freq)

    def _on_step(self) -> bool:
        freq = self.run.args.checkpoint_freq
        if freq > 0 and self.model.num_timesteps >= self._next:
            steps = self.model.num_timesteps
            target = self.run.run_dir / "checkpoints" / f"step_{steps}"
            self.run.save(target, time.perf_counter() - self.start, False, {})
            self._next = steps + freq
        return True


class EvalAgainstBaselineCallback(BaseCallback):
    """Every `eval_freq` agent-steps, run the agent and the baseline on the eval seeds.

    Logs `eval/agent_*` and `eval/baseline_*` (return, tracking-error IAE, divergence
    fraction). The baseline is deterministic, so its score is computed once.
    """

    def __init__(self, run: Run):
        super().__init__()
        self.run = run
        args = run.args
        self.changes = {} if args.eval_horizon is None else {"horizon": args.eval_horizon}
        self.baseline: dict[str, float] | None = None
        self.history: list[dict[str, float]] = []
        self._next = run.resumed_extra.get("next_eval", 0)

    def evaluate(self) -> None:
        args, options = self.run.args, self.run.options
        seeds = list(args.eval_seeds)
        if self.baseline is None:
            baseline = resolve_policy(args.eval_baseline)
            self.baseline = score(run_episodes(baseline, options, seeds, **self.changes))
        agent = score(run_episodes(self.run.policy(), options, seeds, **self.changes))
        for key, value in agent.items():
            self.logger.record(f"eval/agent_{key}", value)
        for key, value in self.baseline.items():
            self.logger.record(f"eval/baseline_{key}", value)
        row = {"timesteps": self.num_timesteps, **{f"agent_{k}": v for k, v in agent.items()}}
        row.update({f"baseline_{k}": v for k, v in self.baseline.items()})
        self.history.append(row)
        with (self.run.run_dir / "eval.jsonl").open("a") as fh:
            fh.write(json.dumps(row) + "\n")

    def _on_step(self) -> bool:
        if self.run.args.eval_freq > 0 and self.num_timesteps >= self._next:
            self.evaluate()
            self._next = self.num_timesteps + self.run.args.eval_freq
        return True


def write_agent_md(path: Path, name: str, card: AgentCard) -> None:
    """`agent.md`: a human-readable summary of the card."""
    env = card.env_options
    extra = card.extra
    status = (
        f"interrupted at {card.agent_steps} of {card.total_timesteps} agent-steps"
        if card.interrupted
        else f"{card.agent_steps} agent-steps (budget {card.total_timesteps})"
    )
    mixture = card.hyperparameters.get("mixture")
    trained_on = f"`{env.scenario}`" + (f" mixture {mixture}" if mixture else "")
    lines = [
        f"# {name}",
        "",
        f"- algorithm: {card.algo.upper()}"
        + (f", residual on `{card.residual['base']}`" if card.residual else ""),
        f"- trained on: {trained_on}, {env.observation_slots} neighbour slots",
        f"- decision period: {env.action_repeat} control periods = "
        f"{env.action_repeat * env.control_period:g} s (control period {env.control_period} s)",
        f"- reward weights: position {env.position_weight:g}, velocity {env.velocity_weight:g}, "
        f"effort {env.effort_weight:g}; episodes end at |x| > {env.divergence_bound:g} "
        f"(termination penalty {env.termination_penalty}, reward scale {env.reward_scale:g})",
        f"- seed: {card.seed}",
        f"- budget: {status} ({card.n_platoons} platoons in parallel)",
        f"- wall time: {card.wall_time_s:.0f} s",
        f"- training throughput: {extra.get('agent_steps_per_s', float('nan')):.0f} agent-steps/s"
        f" (env share {extra.get('env_share', float('nan')):.1%})",
        "",
        "Reproduce:",
        "",
        "```",
        card.command,
        "```",
        "",
        "Hyperparameters:",
        "",
        "```json",
        json.dumps({k: v for k, v in card.hyperparameters.items() if k != "args"}, indent=2),
        "```",
        "",
    ]
    write_atomic(path, "\n".join(lines).encode())


def main(args: Args, callbacks: Sequence[BaseCallback] = ()) -> Path:
    """Train (or, with `--resume-from`, continue) a run; return its directory.

    `callbacks`: more SB3 callbacks, called after the run's own."""
    command = "python scripts/train.py " + shlex.join(sys.argv[1:])
    resumed = args.resume_from is not None
    if resumed:
        run_dir = Path(args.resume_from)
        if not (run_dir / CARD_FILE).is_file():
            raise ValueError(f"--resume-from {run_dir}: no {CARD_FILE} there (not a run)")
        if args.save_to is not None:
            _check_type("save_to", args.save_to, str)
        previous = read_agent(run_dir).card  # the card and its weights agree (no torn save)
        args = args_from_json(previous.hyperparameters.get("args"), run_dir, args.save_to)
    else:
        previous = None
        check_args(args)
        run_name = args.run_name or default_run_name(args)
        _run_name(run_name)
        run_dir = Path(args.output_dir) / run_name
        run_dir.mkdir(parents=True, exist_ok=True)

    # Seeding ------------------------------------------------------------------------------------
    random.seed(args.seed)
    np.random.seed(args.seed)  # noqa: NPY002 (the global generators some libraries use)
    torch.manual_seed(args.seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    torch.set_num_threads(args.torch_threads)

    run = Run(args, run_dir, command, previous)
    done = run.model.num_timesteps
    remaining = args.total_timesteps - done
    if remaining <= 0:
        raise ValueError(f"{run_dir} already ran its {args.total_timesteps} agent-steps")
    stopper = StopOnSignal()
    checkpoints = CheckpointCallback(run)
    evaluator = EvalAgainstBaselineCallback(run)
    own = [stopper, StatusCallback(run), checkpoints, evaluator]
    callback = CallbackList([*own, *callbacks])

    start = time.perf_counter()
    try:
        run.model.learn(
            total_timesteps=remaining,
            callback=callback,
            tb_log_name="tb",
            reset_num_timesteps=not resumed,
            progress_bar=args.progress_bar,
        )
    except StopAtBoundary:
        callback.on_training_end()
    wall = time.perf_counter() - start
    interrupted = stopper.signal is not None
    if args.eval_freq > 0 and not interrupted:
        evaluator.evaluate()

    # Save: the resume state, the weights, the card (last) ----------------------------------------
    steps = run.model.num_timesteps - done
    extra: dict[str, Any] = {
        "agent_steps_per_s": steps / wall,
        "env_share": run.vec_env.step_time / wall,
        "run_name": run_dir.name,
        "versions": {
            "stable_baselines3": __import__("stable_baselines3").__version__,
            "torch": torch.__version__,
            "numpy": np.__version__,
        },
    }
    if evaluator.history:
        extra["final_eval"] = evaluator.history[-1]
    extra["resume_state"] = save_training_state(
        run_dir,
        run.model,
        run.env,
        run.vec_env,
        {"next_checkpoint": checkpoints._next, "next_eval": evaluator._next},
    )
    card = run.save(run_dir, wall, interrupted, extra)
    run.env.close()
    state = "interrupted" if interrupted else "done"
    print(
        f"{run_dir.name}: {state} at {card.agent_steps} agent-steps in {wall:.1f} s "
        f"({extra['agent_steps_per_s']:.0f}/s, env share {extra['env_share']:.1%}) -> {run_dir}"
        + (f"; continue with --resume-from {run_dir}" if interrupted else "")
    )
    if evaluator.history:
        print("final eval:", json.dumps(evaluator.history[-1]))
    if args.save_to and not interrupted:
        target = Path(args.save_to)
        target.mkdir(parents=True, exist_ok=True)
        files = read_agent(run_dir)  # the bytes just written, verified
        write_atomic(target / WEIGHTS_FILE, files.weights)
        card.save(target)
        write_agent_md(target / README_FILE, target.name, card)
    return run_dir
