"""IPPO on TorchRL for the platoon followers: PPO with one actor and one critic shared by all
followers, each acting and valued on its own observation (TorchRL's multi-agent PPO tutorial),
on `--num-envs` platoons stepped together by the batched TorchRL env
(`baselines.rl.torchrl_batched.PlatoonTorchRLEnv`), seeded with the run's training seeds
(`platoon_env.suite.training_seeds(seed, num_envs)`).

CleanRL-style: a dataclass of arguments parsed by `tyro` (the env flags are the shared
`baselines.rl.env_options.EnvOptions`, `--env.action-repeat`, ... as in the other
training scripts), a seeding block, progress lines, and a learning curve. The env's reward is
the MDP's; TorchRL transforms on the training env only: `VecNorm` and `ClipTransform`
(running mean/std of the observations per follower, clipped to +-10, as RLlib's
`MeanStdFilter`), `RewardSum` (the episode returns that are logged, of the env's reward) and
`RewardScaling` (`--reward-scale`: the reward the loss sees is the env's times a constant,
which leaves the optimal policy unchanged).

Live followers only: the budget and the curve's `agent_steps` count the followers of each
platoon step (not the padding of smaller `random-size` platoons), the logged returns are per
live follower of each episode, and the loss is computed on live followers' samples only.

Every `--eval-every` iterations (and after the last) the deterministic policy (the mean of
its Normal, clipped to [-1, 1] as the env clips) is evaluated on the true episode
(`baselines.rl.curves.evaluate_episode`: the full horizon at the control period, each
decision held over the decision period), with the observation statistics frozen.

Outputs under `<output-dir>/<run-name>/`: `curve.csv` (one row per iteration: agent-steps,
env steps, wall time, mean training return per follower of the episodes ended in the batch and
their length, losses, and the evaluation columns where evaluated), `args.json`, and the agent in
the safe format (`agent.json`, `weights.safetensors`: the actor and the observation
statistics, no pickle; `baselines.rl.torchrl_agent`), loadable as
`make_policy("torchrl:<run dir>")`.

Example:

```bash
python scripts/train_torchrl.py --env.action-repeat 5 --total-timesteps 1500000
```

"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import random
import shlex
import sys
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cli
import numpy as np

try:
    import torch
    from tensordict import TensorDict
    from torchrl.collectors import SyncDataCollector
    from torchrl.envs import (
        ClipTransform,
        Compose,
        RewardScaling,
        RewardSum,
        StepCounter,
        TransformedEnv,
        VecNorm,
    )
    from torchrl.objectives import ClipPPOLoss, ValueEstimators

    from baselines.rl.cards import AgentCard, check_layers
    from baselines.rl.curves import EVAL_FIELDS, evaluate_episode
    from baselines.rl.torchrl_agent import (
        ALGO,
        OBS,
        TorchRLPolicy,
        load_torchrl_agent,
        make_actor,
        make_critic,
        save_torchrl_agent,
    )
    from baselines.rl.torchrl_batched import (
        MASK,
        REWARD,
        PlatoonTorchRLEnv,
        follower_episode_returns,
        live_agent_steps,
    )
    from baselines.rl.torchrl_env import GROUP
except ModuleNotFoundError as _err:
    cli.missing_dependency(_err, "torchrl")
from baselines.rl.env_options import EnvOptions
from platoon_env.config import integer, real
from platoon_env.suite import check_training_seed, training_seeds

__all__ = ["Args", "TorchRLPolicy", "load_policy", "main", "make_actor", "make_critic", "train"]


@dataclass
class Args:
    """IPPO on TorchRL. Budgets count agent-steps (one follower's decision)."""

    env: EnvOptions = field(default_factory=lambda: EnvOptions(action_repeat=10))
    """scenario, decision period (action_repeat control periods), reward weights"""
    exp_name: str = "torchrl_ippo"
    """experiment name (part of the run name)"""
    run_name: str | None = None
    """run name (default: scenario__torchrl-ippo__exp_name__seed__time)"""
    output_dir: str = "runs"
    """where runs are written"""
    seed: int = 1
    """seed of Python, numpy, torch and the env"""
    torch_threads: int = 1
    """torch.set_num_threads"""
    total_timesteps: int = 3_000_000
    """training budget in agent-steps (live followers' decisions)"""
    num_envs: int = 20
    """platoons stepped together (the batched env's B)"""
    frames_per_batch: int = 2000
    """platoon steps collected per iteration (a multiple of --num-envs)"""
    minibatch_size: int = 400
    """platoon steps per SGD minibatch (the batch's live followers' samples are split into
    frames_per_batch / minibatch_size minibatches)"""
    num_epochs: int = 10
    """SGD passes over each batch"""
    learning_rate: float = 3e-4
    """Adam learning rate"""
    anneal_lr: bool = True
    """anneal the learning rate linearly to 0 over the budget"""
    gamma: float = 0.99
    """discount per decision"""
    gae_lambda: float = 0.95
    """GAE lambda"""
    clip_epsilon: float = 0.2
    """clipping of the probability ratio"""
    ent_coef: float = 0.0
    """entropy bonus"""
    critic_coef: float = 1.0
    """weight of the critic loss (smooth L1, TorchRL's default)"""
    max_grad_norm: float = 0.5
    """gradient clipping (global norm)"""
    net_arch: tuple[int, ...] = (64, 64)
    """hidden layers of the actor and of the critic (tanh)"""
    init_std: float = 1.0
    """initial standard deviation of the actions (in [-1, 1] units)"""
    norm_obs: bool = True
    """normalise observations (TorchRL VecNorm, running statistics per follower)"""
    obs_norm_decay: float = 1.0
    """VecNorm decay per env step (1: every step weighs the same, as RLlib's MeanStdFilter)"""
    obs_clip: float = 10.0
    """clip the normalised observations to [-obs_clip, obs_clip] (TorchRL ClipTransform)"""
    reward_scale: float = 1e-3
    """TorchRL RewardScaling of the reward the loss sees (the logged returns are the env's): at
    1e-3 the termination penalty (about -2e3) is about -2, so the critic's loss does not swamp
    the actor's under the shared gradient clip (1.0 and 1e-2 did not learn to stay in bounds in
    0.25M and 0.6M agent-steps on paper; 1e-3 did at 1.4M)"""
    eval_every: int = 5
    """evaluate the deterministic policy every this many iterations (0: only at the end)"""
    eval_seed: int = 0
    """seed of the evaluation episode"""
    eval_horizon: float = 40.0
    """length [s] of the evaluation episode"""
    log_every: int = 1
    """print a progress line every this many iterations"""


def check_args(args: Args) -> None:
    """`ValueError`/`TypeError` naming the flag of a setting out of range (before anything
    is built or written)."""
    integer("--total-timesteps", args.total_timesteps, 1)
    integer("--num-envs", args.num_envs, 1, 2**16)
    integer("--frames-per-batch", args.frames_per_batch, 1, 10**7)
    if args.frames_per_batch % args.num_envs:
        raise ValueError(
            f"--frames-per-batch ({args.frames_per_batch}) must be a multiple of --num-envs "
            f"({args.num_envs})"
        )
    integer("--minibatch-size", args.minibatch_size, 1, args.frames_per_batch)
    integer("--num-epochs", args.num_epochs, 1, 10**4)
    integer("--torch-threads", args.torch_threads, 1, 1024)
    integer("--eval-every", args.eval_every, 0)
    integer("--log-every", args.log_every, 1)
    training_seeds(args.seed, args.num_envs)  # a run seed in [0, 2047], its block
    check_training_seed(args.eval_seed)
    real("--learning-rate", args.learning_rate, 0.0, 1.0, low_open=True)
    real("--gamma", args.gamma, 0.0, 1.0)
    real("--gae-lambda", args.gae_lambda, 0.0, 1.0)
    real("--clip-epsilon", args.clip_epsilon, 0.0, 10.0, low_open=True)
    real("--ent-coef", args.ent_coef, 0.0, 1e6)
    real("--critic-coef", args.critic_coef, 0.0, 1e6)
    real("--max-grad-norm", args.max_grad_norm, 0.0, 1e6, low_open=True)
    real("--init-std", args.init_std, 0.0, 1e3, low_open=True)
    real("--obs-norm-decay", args.obs_norm_decay, 0.0, 1.0, low_open=True)
    real("--obs-clip", args.obs_clip, 0.0, 1e6, low_open=True)
    real("--reward-scale", args.reward_scale, 0.0, 1e12, low_open=True)
    real("--eval-horizon", args.eval_horizon, 0.0, 1e7, low_open=True)
    check_layers("--net-arch", list(args.net_arch))


def obs_stats(env: TransformedEnv, args: Args) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    """The VecNorm's current (loc, scale) of the observations, or (None, None)."""
    if not args.norm_obs:
        return None, None
    norm = env.transform[0].to_observation_norm()
    return norm.loc, norm.scale


def load_policy(run_dir: str | Path) -> TorchRLPolicy:
    """The deterministic policy saved in `run_dir`
    (`baselines.rl.torchrl_agent.load_torchrl_agent`)."""
    return load_torchrl_agent(run_dir)


# -- training --------------------------------------------------------------------------------------
def make_env(args: Args) -> TransformedEnv:
    base = PlatoonTorchRLEnv(
        args.num_envs, seed=training_seeds(args.seed, args.num_envs), **args.env.env_kwargs()
    )
    transforms = [
        RewardSum(in_keys=[REWARD], out_keys=[(GROUP, "episode_reward")]),
        RewardScaling(loc=0.0, scale=args.reward_scale, in_keys=[REWARD]),
        StepCounter(),
    ]
    if args.norm_obs:  # statistics per follower, over the platoons
        transforms[:0] = [
            VecNorm(in_keys=[OBS], new_api=True, decay=args.obs_norm_decay, reduce_batch_dims=True),
            ClipTransform(in_keys=[OBS], low=-args.obs_clip, high=args.obs_clip),
        ]
    return TransformedEnv(base, Compose(*transforms))


def train(args: Args) -> dict[str, Any]:
    check_args(args)
    random.seed(args.seed)
    np.random.seed(args.seed)  # noqa: NPY002 (the global generator, CleanRL-style)
    torch.manual_seed(args.seed)
    torch.set_num_threads(args.torch_threads)
    warnings.filterwarnings("ignore", message=".*PettingZoo in TorchRL.*")
    warnings.filterwarnings("ignore", message=".*VecNorm.*experimental.*")

    name = args.run_name or (
        f"{args.env.scenario}__torchrl-ippo__{args.exp_name}__{args.seed}__{int(time.time())}"
    )
    run_dir = Path(args.output_dir) / name
    run_dir.mkdir(parents=True, exist_ok=True)
    record: dict[str, Any] = {
        "algo": "ippo",
        "framework": "torchrl",
        "command": shlex.join([Path(sys.argv[0]).name, *sys.argv[1:]]),
        "args": dataclasses.asdict(args),
    }
    (run_dir / "args.json").write_text(json.dumps(record, indent=2, default=str))

    env = make_env(args)
    obs_dim = env.observation_spec[OBS].shape[-1]
    actor = make_actor(obs_dim, args.net_arch, args.init_std)
    critic = make_critic(obs_dim, args.net_arch)
    with torch.no_grad():  # initialise lazy shapes
        critic(actor(env.fake_tensordict()))  # (a reset would draw an episode)
    # The budget is in live agent-steps, which random-size platoons do not know ahead: the
    # collector runs until it is spent.
    collector = SyncDataCollector(
        env, actor, frames_per_batch=args.frames_per_batch, total_frames=-1
    )
    loss = ClipPPOLoss(
        actor_network=actor,
        critic_network=critic,
        clip_epsilon=args.clip_epsilon,
        entropy_coeff=args.ent_coef,
        critic_coeff=args.critic_coef,
        normalize_advantage=True,
    )
    loss.set_keys(
        reward=REWARD,
        action=(GROUP, "action"),
        sample_log_prob=(GROUP, "action_log_prob"),
        value=(GROUP, "state_value"),
        advantage=(GROUP, "advantage"),
        value_target=(GROUP, "value_target"),
        done=(GROUP, "done"),
        terminated=(GROUP, "terminated"),
    )
    loss.make_value_estimator(ValueEstimators.GAE, gamma=args.gamma, lmbda=args.gae_lambda)
    optimizer = torch.optim.Adam(loss.parameters(), lr=args.learning_rate)
    n_minibatches = args.frames_per_batch // args.minibatch_size

    def evaluate() -> dict[str, float]:
        policy = TorchRLPolicy(actor, *obs_stats(env, args), args.env.action_repeat, args.obs_clip)
        return evaluate_episode(policy, args.env, seed=args.eval_seed, horizon=args.eval_horizon)

    rows: list[dict[str, Any]] = []
    start = time.perf_counter()
    csv_file = (run_dir / "curve.csv").open("w", newline="")
    writer: csv.DictWriter | None = None
    agent_steps = 0
    for iteration, data in enumerate(collector, start=1):
        returns = follower_episode_returns(data)
        done = data["next", "done"].squeeze(-1)
        lengths = data["next", "step_count"][done]
        with torch.no_grad():
            loss.value_estimator(
                data,
                params=loss.critic_network_params,
                target_params=loss.target_critic_network_params,
            )
        # The loss sees the live followers' samples only (not the padding of smaller platoons).
        followers = data.get(GROUP).reshape(-1)
        followers = followers[followers.get(MASK[1:])]
        samples = TensorDict({GROUP: followers}, batch_size=followers.batch_size)
        if args.anneal_lr:
            for group in optimizer.param_groups:
                group["lr"] = args.learning_rate * max(
                    0.0, 1.0 - agent_steps / args.total_timesteps
                )
        agent_steps += live_agent_steps(data)
        losses: dict[str, list[float]] = {}
        for _ in range(args.num_epochs):
            for index in torch.randperm(len(samples)).chunk(n_minibatches):
                values = loss(samples[index])
                total = sum(v for k, v in values.items() if k.startswith("loss_"))
                optimizer.zero_grad()
                total.backward()
                torch.nn.utils.clip_grad_norm_(loss.parameters(), args.max_grad_norm)
                optimizer.step()
                for key in ("loss_objective", "loss_critic", "entropy"):
                    if key in values.keys():
                        losses.setdefault(key, []).append(float(values[key]))
        collector.update_policy_weights_()
        row: dict[str, Any] = {
            "iteration": iteration,
            "agent_steps": agent_steps,
            "env_steps": iteration * args.frames_per_batch,
            "wall_s": round(time.perf_counter() - start, 2),
            "train_agent_return": float(returns.mean()) if len(returns) else math.nan,
            "train_episodes": len(returns),
            "train_episode_len": float(lengths.float().mean()) if len(lengths) else math.nan,
            **{k: float(np.mean(v)) for k, v in losses.items()},
            **dict.fromkeys(("eval_" + f for f in EVAL_FIELDS), ""),
        }
        last = agent_steps >= args.total_timesteps
        if last or (args.eval_every and iteration % args.eval_every == 0):
            row.update({f"eval_{k}": v for k, v in evaluate().items()})
        if writer is None:
            writer = csv.DictWriter(csv_file, fieldnames=list(row))
            writer.writeheader()
        writer.writerow(row)
        csv_file.flush()
        rows.append(row)
        if iteration % args.log_every == 0 or last:
            evaluated = (
                f", eval {row['eval_agent_return']:.4g}" if row["eval_diverged"] != "" else ""
            )
            print(
                f"it {iteration} agent-steps {row['agent_steps']}/{args.total_timesteps} "
                f"train return {row['train_agent_return']:.4g} len {row['train_episode_len']:.1f}"
                f"{evaluated} ({row['wall_s']:.0f} s)",
                flush=True,
            )
        if last:
            break
    csv_file.close()
    collector.shutdown()
    loc, scale = obs_stats(env, args)
    final = {k: rows[-1][f"eval_{k}"] for k in EVAL_FIELDS}
    card = AgentCard(
        algo=ALGO,
        env=args.env.to_dict(),
        policy_kwargs={"net_arch": list(args.net_arch), "activation_fn": "Tanh"},
        normalize_observations=args.norm_obs,
        clip_obs=args.obs_clip,
        seed=args.seed,
        total_timesteps=args.total_timesteps,
        agent_steps=rows[-1]["agent_steps"],
        hyperparameters=record["args"],
        command=record["command"],
        wall_time_s=time.perf_counter() - start,
        extra={"final_eval": final, "framework": "torchrl", "torchrl_algo": "ippo"},
    )
    save_torchrl_agent(run_dir, actor, card, loc, scale)
    record.update(
        wall_time_s=time.perf_counter() - start,
        agent_steps=rows[-1]["agent_steps"],
        final_eval=final,
    )
    (run_dir / "args.json").write_text(json.dumps(record, indent=2, default=str))
    env.close()
    return {"run_dir": str(run_dir), **record}


def main(args: Args) -> dict[str, Any]:
    return train(args)


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    cli.run(main, Args)
