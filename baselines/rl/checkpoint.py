"""Learned agents as weights and plain data: save them, and load them without running any code.

[`save_agent`][baselines.rl.checkpoint.save_agent] writes an agent directory in the safe format
([`baselines.rl.cards`][baselines.rl.cards]): in `weights.safetensors` the policy's state
dict, the observation normalization statistics and the observation bounds, then the card
(atomically, the card last: [`baselines.rl.storage`][baselines.rl.storage]).
[`load_agent_policy`][baselines.rl.checkpoint.load_agent_policy] reads them back (`json` and
`safetensors` only: no `pickle`, no `cloudpickle`): the card is checked and bounded first,
the policy is rebuilt from its architecture (an allowlist of policy classes, keyword arguments
and activation functions), the header of the weights is compared with the rebuilt policy's
tensors before any tensor is made, and the tensors, finite, are loaded with `strict=True`.

The training state of a run (for `--resume-from`) is [`baselines.rl.resume`][baselines.rl.resume].
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from safetensors.torch import save as save_torch
from stable_baselines3.common.policies import ActorCriticPolicy, BasePolicy
from stable_baselines3.sac.policies import SACPolicy
from stable_baselines3.td3.policies import TD3Policy
from torch import nn

from baselines.rl import cards
from baselines.rl.cards import (
    CARD_FILE,
    SB3_ALGORITHMS,
    WEIGHTS_FILE,
    AgentCard,
    AgentFiles,
    check_obs_dim,
    read_agent,
)
from baselines.rl.storage import write_atomic
from baselines.rl.tensors import TensorSpec, check_positive, load_tensors, read_header, spec_dict

ACTIVATIONS: dict[str, type[nn.Module]] = {name: getattr(nn, name) for name in cards.ACTIVATIONS}
"""Activation functions a card may name ([`cards.ACTIVATIONS`][baselines.rl.cards.ACTIVATIONS])."""

POLICY_KWARGS = tuple(dict.fromkeys(k for a in SB3_ALGORITHMS for k in cards.POLICY_KWARGS[a]))
"""Policy keyword arguments an SB3 agent's card may hold (JSON values; `activation_fn` by
name); which of them each algorithm takes:
[`cards.POLICY_KWARGS`][baselines.rl.cards.POLICY_KWARGS]."""

OBSERVATION_BOUNDS = ("observation_space.low", "observation_space.high")


def policy_class(algo: str) -> type[BasePolicy]:
    """The SB3 policy class of an algorithm of
    [`SB3_ALGORITHMS`][baselines.rl.cards.SB3_ALGORITHMS]."""
    if algo == "ppo":
        return ActorCriticPolicy
    if algo == "sac":
        return SACPolicy
    if algo == "td3":
        return TD3Policy
    if algo == "recurrent-ppo":
        from sb3_contrib.common.recurrent.policies import RecurrentActorCriticPolicy

        return RecurrentActorCriticPolicy
    raise ValueError(f"no SB3 policy class for algorithm {algo!r}")


def algorithm_class(algo: str) -> type:
    """The SB3 (or sb3-contrib) algorithm class of a name."""
    if algo == "recurrent-ppo":
        from sb3_contrib import RecurrentPPO

        return RecurrentPPO
    from stable_baselines3 import PPO, SAC, TD3

    classes = {"ppo": PPO, "sac": SAC, "td3": TD3}
    if algo not in classes:
        raise ValueError(f"unknown algorithm {algo!r}; choose one of {[*classes, 'recurrent-ppo']}")
    return classes[algo]


def policy_kwargs_to_json(kwargs: dict[str, Any]) -> dict[str, Any]:
    """The policy keyword arguments of a model as JSON (activation by name)."""
    out = {}
    for key, value in kwargs.items():
        if key not in POLICY_KWARGS:
            raise ValueError(f"policy argument {key!r} cannot be saved; savable: {POLICY_KWARGS}")
        if key == "activation_fn":
            value = value.__name__
        out[key] = value
    return out


def policy_kwargs_from_json(algo: str, kwargs: dict[str, Any]) -> dict[str, Any]:
    """A card's policy keyword arguments for the policy class (checked by
    [`check_policy_kwargs`][baselines.rl.cards.check_policy_kwargs]; the activation by name from
    [`ACTIVATIONS`][baselines.rl.checkpoint.ACTIVATIONS])."""
    out = cards.check_policy_kwargs(algo, kwargs)
    if "activation_fn" in out:
        out["activation_fn"] = ACTIVATIONS[out["activation_fn"]]
    return out


def _constant_schedule(_: float) -> float:
    return 0.0


class _NoOptimizer:
    """Stands in for the optimizer of a policy that is loaded to act, never trained (a torch
    optimizer's first construction imports `torch._dynamo`: seconds)."""

    def __init__(self, params: Any, **_: Any):
        pass


def build_policy(
    card: AgentCard, observation_space: spaces.Box, initialize: bool = True
) -> BasePolicy:
    """An SB3 policy of the card's algorithm and architecture, on the CPU (`initialize`:
    with SB3's orthogonal initialization and its optimizer, which a policy about to be loaded
    to act skips)."""
    if card.algo not in SB3_ALGORITHMS:
        raise ValueError(f"a {card.algo} agent is not an SB3 policy (load it with torchrl:<dir>)")
    check_obs_dim(card.algo, card.policy_kwargs, observation_space.shape[0])
    action_space = spaces.Box(-1.0, 1.0, (1,), dtype=np.float32)
    kwargs = policy_kwargs_from_json(card.algo, card.policy_kwargs)
    if not initialize:  # a policy to load: no init, no optimizer
        kwargs["optimizer_class"] = _NoOptimizer
        if card.algo in ("ppo", "recurrent-ppo"):
            kwargs["ortho_init"] = False
    return policy_class(card.algo)(observation_space, action_space, _constant_schedule, **kwargs)


@dataclasses.dataclass
class LoadedAgent:
    """What [`load_agent_policy`][baselines.rl.checkpoint.load_agent_policy] reads: the card,
    the rebuilt policy and the observation normalization statistics (`None` when the agent
    saw raw observations)."""

    card: AgentCard
    policy: BasePolicy
    obs_mean: np.ndarray | None
    obs_var: np.ndarray | None


def save_agent(
    directory: str | Path,
    policy: BasePolicy,
    card: AgentCard,
    obs_mean: np.ndarray | None = None,
    obs_var: np.ndarray | None = None,
) -> AgentCard:
    """Write `weights.safetensors` and then `agent.json` into `directory`, each
    atomically; return the card (with the SHA-256 of the weights)."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    space = policy.observation_space
    tensors = {f"policy.{k}": v.detach().cpu().contiguous() for k, v in policy.state_dict().items()}
    tensors["observation_space.low"] = torch.from_numpy(np.asarray(space.low, np.float32))
    tensors["observation_space.high"] = torch.from_numpy(np.asarray(space.high, np.float32))
    if obs_mean is not None:
        tensors["obs_rms.mean"] = torch.from_numpy(np.asarray(obs_mean, np.float64).copy())
        tensors["obs_rms.var"] = torch.from_numpy(np.asarray(obs_var, np.float64).copy())
    data = save_torch(tensors, metadata={"format": card.format, "algo": card.algo})
    digest = write_atomic(directory / WEIGHTS_FILE, data)
    card = dataclasses.replace(
        card, normalize_observations=obs_mean is not None, files={WEIGHTS_FILE: digest}
    )
    card.save(directory)
    return card


def load_agent_policy(agent: str | Path | AgentFiles) -> LoadedAgent:
    """Read an agent directory of the safe format (no code runs: JSON and safetensors only),
    or the files [`read_agent`][baselines.rl.cards.read_agent] /
    [`read_shipped`][baselines.rl.cards.read_shipped] read and verified.

    The weights must match the card's SHA-256 and, tensor by tensor, the dtypes and shapes of
    the policy the card describes (checked on the file's header, before any tensor is made);
    they must be finite, the variances >= 0; they are loaded with `strict=True`.
    """
    files = agent if isinstance(agent, AgentFiles) else read_agent(agent)
    card, source = files.card, str(files.directory / WEIGHTS_FILE)
    if card.algo not in SB3_ALGORITHMS:
        raise ValueError(
            f"{files.directory} is a {card.algo} agent, not an SB3 one: load it as "
            f"torchrl:{files.directory}"
        )
    low = read_header(files.weights, source).get(OBSERVATION_BOUNDS[0])
    if low is None or low.dtype != "F32" or len(low.shape) != 1:
        raise ValueError(f"{source} has no float32 vector {OBSERVATION_BOUNDS[0]!r}")
    obs_dim = check_obs_dim(card.algo, card.policy_kwargs, low.shape[0])
    unbounded = spaces.Box(-np.inf, np.inf, (obs_dim,), dtype=np.float32)
    policy = build_policy(card, unbounded, initialize=False)
    expected = spec_dict(policy.state_dict(), "policy.")
    expected.update(dict.fromkeys(OBSERVATION_BOUNDS, TensorSpec("F32", (obs_dim,))))
    if card.normalize_observations:
        expected.update(
            dict.fromkeys(("obs_rms.mean", "obs_rms.var"), TensorSpec("F64", (obs_dim,)))
        )
    tensors = load_tensors(files.weights, expected, source, unbounded=OBSERVATION_BOUNDS)
    low_bound, high_bound = (tensors.pop(name).numpy() for name in OBSERVATION_BOUNDS)
    if (low_bound > high_bound).any():
        raise ValueError(f"{source}: an observation bound has low > high")
    policy.observation_space = spaces.Box(low_bound, high_bound, dtype=np.float32)
    mean = var = None
    if card.normalize_observations:
        check_positive("obs_rms.var", tensors["obs_rms.var"], source)
        mean, var = tensors.pop("obs_rms.mean").numpy(), tensors.pop("obs_rms.var").numpy()
    state = {k.removeprefix("policy."): v for k, v in tensors.items()}
    policy.load_state_dict(state, strict=True)
    policy.set_training_mode(False)
    return LoadedAgent(card, policy, mean, var)


__all__ = [
    "ACTIVATIONS",
    "CARD_FILE",
    "LoadedAgent",
    "algorithm_class",
    "build_policy",
    "load_agent_policy",
    "policy_class",
    "policy_kwargs_from_json",
    "policy_kwargs_to_json",
    "save_agent",
]
