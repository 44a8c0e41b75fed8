"""TorchRL agents (`scripts/train_torchrl.py`'s IPPO) in the safe format, and as a policy.

The actor is TorchRL's: an `MLP` on each follower's observation giving the mean of a Normal
with a state-independent scale (CleanRL's continuous PPO, TorchRL's multi-agent PPO tutorial),
shared by every follower.
[`save_torchrl_agent`][baselines.rl.torchrl_agent.save_torchrl_agent] writes it as every
learned agent of the project is written ([`baselines.rl.cards`][baselines.rl.cards]):
`weights.safetensors` (the actor's tensors and the observation statistics, `obs_norm.loc`
and `obs_norm.scale`) and then the card, atomically.
[`load_torchrl_agent`][baselines.rl.torchrl_agent.load_torchrl_agent] rebuilds the actor from
the card (its hidden layers and activation from the allowlist), checks the weights' header
against it before any tensor is made, and loads the finite tensors: no `torch.load`, no
pickle. `make_policy("torchrl:<dir>")` loads one.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import save as save_torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from tensordict.nn.distributions import AddStateIndependentNormalScale
from torch import nn
from torchrl.envs import ExplorationType, set_exploration_type
from torchrl.modules import MLP, IndependentNormal, ProbabilisticActor

from baselines.policy import PlatoonPolicy
from baselines.rl import cards
from baselines.rl.cards import WEIGHTS_FILE, AgentCard, AgentFiles, check_obs_dim, read_agent
from baselines.rl.storage import write_atomic
from baselines.rl.tensors import TensorSpec, check_positive, load_tensors, read_header, spec_dict
from baselines.rl.torchrl_env import GROUP
from platoon_env.scenarios import MAX_FOLLOWERS

OBS = (GROUP, "observation")
ALGO = "torchrl-ippo"
_FIRST_LAYER = "actor.module.0.module.0.0.weight"  # (units, observation size)


def _activation(name: str) -> type[nn.Module]:
    if name not in cards.ACTIVATIONS:
        raise ValueError(f"unknown activation {name!r}; a card may name {list(cards.ACTIVATIONS)}")
    return getattr(nn, name)


def make_actor(
    obs_dim: int, net_arch: tuple[int, ...] | list[int], init_std: float = 1.0, activation="Tanh"
) -> ProbabilisticActor:
    """The shared actor: an MLP on each follower's observation -> the mean of a Normal with a
    state-independent scale; the env clips actions to [-1, 1]."""
    net = nn.Sequential(
        MLP(
            in_features=obs_dim,
            out_features=1,
            num_cells=list(net_arch),
            activation_class=_activation(activation),
        ),
        AddStateIndependentNormalScale(1, init_value=math.log(init_std)),
    )
    module = TensorDictModule(net, in_keys=[OBS], out_keys=[(GROUP, "loc"), (GROUP, "scale")])
    return ProbabilisticActor(
        module,
        in_keys=[(GROUP, "loc"), (GROUP, "scale")],
        out_keys=[(GROUP, "action")],
        distribution_class=IndependentNormal,
        return_log_prob=True,
        log_prob_key=(GROUP, "action_log_prob"),
    )


def make_critic(
    obs_dim: int, net_arch: tuple[int, ...] | list[int], activation="Tanh"
) -> TensorDictModule:
    """The shared critic on each follower's own observation (IPPO)."""
    net = MLP(
        in_features=obs_dim,
        out_features=1,
        num_cells=list(net_arch),
        activation_class=_activation(activation),
    )
    return TensorDictModule(net, in_keys=[OBS], out_keys=[(GROUP, "state_value")])


class TorchRLPolicy(PlatoonPolicy):
    """The deterministic actor as a [`PlatoonPolicy`][baselines.policy.PlatoonPolicy]:
    observations normalized with frozen statistics, a fresh decision every `decision_period`
    control periods (in an env with `action_repeat = 1`), held in between."""

    def __init__(
        self,
        actor: ProbabilisticActor,
        loc: torch.Tensor | None,
        scale: torch.Tensor | None,
        decision_period: int,
        clip: float = math.inf,
    ):
        self.actor, self.decision_period, self.clip = actor, decision_period, clip
        self.loc = None if loc is None else loc.detach().clone()
        self.scale = None if scale is None else scale.detach().clone()
        self._count = 0
        self._held: np.ndarray | None = None

    def reset_platoons(self, known, plant=None, index=None, seed=None) -> None:
        self._count, self._held = 0, None

    def decide(self, obs: np.ndarray) -> np.ndarray:
        x = torch.as_tensor(np.asarray(obs), dtype=torch.float32)
        if self.loc is not None:
            x = ((x - self.loc[: x.shape[1]]) / self.scale[: x.shape[1]]).clamp(
                -self.clip, self.clip
            )
        td = TensorDict({OBS: x}, batch_size=x.shape[:1])
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            action = self.actor(td)[GROUP, "action"]
        return action.clamp(-1.0, 1.0).numpy()

    def act(self, obs: np.ndarray) -> np.ndarray:
        if self._count % self.decision_period == 0 or self._held is None:
            self._held = self.decide(obs)
        self._count += 1
        return self._held.copy()


def save_torchrl_agent(
    directory: str | Path,
    actor: ProbabilisticActor,
    card: AgentCard,
    loc: torch.Tensor | None = None,
    scale: torch.Tensor | None = None,
) -> AgentCard:
    """Write the actor and the observation statistics (`weights.safetensors`) and then the
    card into `directory`, each atomically; return the card with the weights' SHA-256."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    tensors = {f"actor.{k}": v.detach().cpu().contiguous() for k, v in actor.state_dict().items()}
    if loc is not None:
        tensors["obs_norm.loc"] = loc.detach().cpu().to(torch.float32).contiguous()
        tensors["obs_norm.scale"] = scale.detach().cpu().to(torch.float32).contiguous()
    data = save_torch(tensors, metadata={"format": card.format, "algo": card.algo})
    digest = write_atomic(directory / WEIGHTS_FILE, data)
    card = dataclasses.replace(
        card, normalize_observations=loc is not None, files={WEIGHTS_FILE: digest}
    )
    card.save(directory)
    return card


def load_torchrl_agent(agent: str | Path | AgentFiles) -> TorchRLPolicy:
    """The deterministic policy of a TorchRL agent directory (or of its files as
    [`read_agent`][baselines.rl.cards.read_agent] verified them): the actor rebuilt from the
    card, its tensors checked against it on the header, finite, the scales > 0."""
    files = agent if isinstance(agent, AgentFiles) else read_agent(agent)
    card, source = files.card, str(files.directory / WEIGHTS_FILE)
    if card.algo != ALGO:
        raise ValueError(f"{files.directory} is a {card.algo} agent, not a TorchRL one")
    header = read_header(files.weights, source)
    first = header.get(_FIRST_LAYER)
    if first is None or len(first.shape) != 2:
        raise ValueError(f"{source} has no first layer {_FIRST_LAYER!r}")
    obs_dim = check_obs_dim(card.algo, card.policy_kwargs, first.shape[1])
    kwargs = card.policy_kwargs
    actor = make_actor(
        obs_dim, kwargs.get("net_arch", [64, 64]), activation=kwargs.get("activation_fn", "Tanh")
    )
    expected = spec_dict(actor.state_dict(), "actor.")
    if card.normalize_observations:
        stats = header.get("obs_norm.loc")
        followers = stats.shape[0] if stats is not None and len(stats.shape) == 2 else 0
        if not 1 <= followers <= MAX_FOLLOWERS:
            raise ValueError(f"{source}: obs_norm.loc must be (followers, {obs_dim}) float32")
        spec = TensorSpec("F32", (followers, obs_dim))
        expected.update({"obs_norm.loc": spec, "obs_norm.scale": spec})
    tensors = load_tensors(files.weights, expected, source)
    loc = scale = None
    if card.normalize_observations:
        loc, scale = tensors.pop("obs_norm.loc"), tensors.pop("obs_norm.scale")
        check_positive("obs_norm.scale", scale, source)
    actor.load_state_dict({k.removeprefix("actor."): v for k, v in tensors.items()}, strict=True)
    clip = card.clip_obs if card.normalize_observations else math.inf
    return TorchRLPolicy(actor, loc, scale, card.decision_period, clip)
