"""Learned agents as weights and plain data: save them, and load them without running any code.

:func:`save_agent` writes an agent directory in the safe format (:mod:`baselines.rl.cards`):
the card as JSON and, in ``weights.safetensors``, the policy's state dict, the observation
normalization statistics and the observation bounds. :func:`load_agent_policy` reads them back
(``safetensors`` and ``json``: no ``pickle``, no ``cloudpickle``) and rebuilds the SB3 policy
from the card's architecture (an allowlist of policy classes, keyword arguments and activation
functions), then loads the tensors into it with ``strict=True``.

Training state, for ``scripts/train.py --resume-from`` (:func:`save_training_state`): the
optimizers' state (tensors in safetensors, the rest in JSON), the running normalization
statistics, the step counters, the random generators and, for off-policy algorithms, the replay
buffer (``numpy.savez``, read back with ``allow_pickle=False``).
"""

from __future__ import annotations

import dataclasses
import json
import random
from pathlib import Path
from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from safetensors.numpy import load_file as load_numpy
from safetensors.numpy import save_file as save_numpy
from safetensors.torch import load_file, save_file
from stable_baselines3.common.policies import ActorCriticPolicy, BasePolicy
from stable_baselines3.sac.policies import SACPolicy
from stable_baselines3.td3.policies import TD3Policy
from torch import nn

from baselines.rl.cards import CARD_FILE, WEIGHTS_FILE, AgentCard, sha256

ACTIVATIONS: dict[str, type[nn.Module]] = {
    cls.__name__: cls for cls in (nn.Tanh, nn.ReLU, nn.ELU, nn.LeakyReLU, nn.GELU, nn.SiLU)
}
"""Activation functions a card may name."""

#: Policy keyword arguments a card may hold (JSON values; ``activation_fn`` by name).
POLICY_KWARGS = (
    "net_arch",
    "activation_fn",
    "log_std_init",
    "ortho_init",
    "use_sde",
    "squash_output",
    "share_features_extractor",
    "n_critics",
    "lstm_hidden_size",
    "n_lstm_layers",
    "shared_lstm",
    "enable_critic_lstm",
)


def policy_class(algo: str) -> type[BasePolicy]:
    """The SB3 policy class of an algorithm of :data:`~baselines.rl.cards.ALGORITHMS`."""
    if algo == "ppo":
        return ActorCriticPolicy
    if algo == "sac":
        return SACPolicy
    if algo == "td3":
        return TD3Policy
    if algo == "recurrent-ppo":
        from sb3_contrib.common.recurrent.policies import RecurrentActorCriticPolicy

        return RecurrentActorCriticPolicy
    raise ValueError(f"no policy class for algorithm {algo!r}")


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


def policy_kwargs_from_json(kwargs: dict[str, Any]) -> dict[str, Any]:
    """A card's policy keyword arguments for the policy class (only allowlisted ones)."""
    out = {}
    for key, value in kwargs.items():
        if key not in POLICY_KWARGS:
            raise ValueError(
                f"a card may not set policy argument {key!r}; allowed: {POLICY_KWARGS}"
            )
        if key == "activation_fn":
            if value not in ACTIVATIONS:
                raise ValueError(
                    f"unknown activation {value!r}; a card may name {sorted(ACTIVATIONS)}"
                )
            value = ACTIVATIONS[value]
        out[key] = value
    return out


def _constant_schedule(_: float) -> float:
    return 0.0


def build_policy(card: AgentCard, observation_space: spaces.Box) -> BasePolicy:
    """An untrained SB3 policy of the card's algorithm and architecture, on the CPU."""
    action_space = spaces.Box(-1.0, 1.0, (1,), dtype=np.float32)
    cls = policy_class(card.algo)
    return cls(
        observation_space,
        action_space,
        _constant_schedule,
        **policy_kwargs_from_json(card.policy_kwargs),
    )


@dataclasses.dataclass
class LoadedAgent:
    """What :func:`load_agent_policy` reads: the card, the rebuilt policy and the observation
    normalization statistics (``None`` when the agent saw raw observations)."""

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
    """Write ``weights.safetensors`` and ``agent.json`` into ``directory``; return the card
    (with the SHA-256 of the weights)."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    space = policy.observation_space
    tensors = {f"policy.{k}": v.detach().cpu().contiguous() for k, v in policy.state_dict().items()}
    tensors["observation_space.low"] = torch.from_numpy(np.asarray(space.low, np.float32))
    tensors["observation_space.high"] = torch.from_numpy(np.asarray(space.high, np.float32))
    if obs_mean is not None:
        tensors["obs_rms.mean"] = torch.from_numpy(np.asarray(obs_mean, np.float64).copy())
        tensors["obs_rms.var"] = torch.from_numpy(np.asarray(obs_var, np.float64).copy())
    path = directory / WEIGHTS_FILE
    save_file(tensors, str(path), metadata={"format": card.format, "algo": card.algo})
    card = dataclasses.replace(
        card, normalize_observations=obs_mean is not None, files={WEIGHTS_FILE: sha256(path)}
    )
    card.save(directory)
    return card


def load_agent_policy(directory: str | Path) -> LoadedAgent:
    """Read an agent directory of the safe format (no code runs: JSON and safetensors only).

    The weights must match the card's SHA-256; the policy is rebuilt from the card and loaded
    with ``strict=True`` (a tensor of the wrong name or shape is an error).
    """
    directory = Path(directory)
    card = AgentCard.load(directory)
    path = directory / WEIGHTS_FILE
    if not path.is_file():
        raise ValueError(f"{path} not found: a saved agent is {CARD_FILE} with {WEIGHTS_FILE}")
    expected = card.files.get(WEIGHTS_FILE)
    if expected is not None and sha256(path) != expected:
        raise ValueError(f"{path} does not match the SHA-256 in its {CARD_FILE}")
    tensors = load_file(str(path))
    low = tensors.pop("observation_space.low").numpy()
    high = tensors.pop("observation_space.high").numpy()
    space = spaces.Box(low, high, dtype=np.float32)
    mean = var = None
    if "obs_rms.mean" in tensors:
        mean = tensors.pop("obs_rms.mean").numpy()
        var = tensors.pop("obs_rms.var").numpy()
    if card.normalize_observations != (mean is not None):
        raise ValueError(f"{path}: the card and the weights disagree on observation statistics")
    policy = build_policy(card, space)
    state = {k.removeprefix("policy."): v for k, v in tensors.items() if k.startswith("policy.")}
    unknown = sorted(k for k in tensors if not k.startswith("policy."))
    if unknown:
        raise ValueError(f"{path} holds unexpected tensors {unknown}")
    try:
        policy.load_state_dict(state, strict=True)
    except RuntimeError as err:
        raise ValueError(f"{path} does not fit the card's architecture: {err}") from None
    policy.set_training_mode(False)
    return LoadedAgent(card, policy, mean, var)


# -- training state ------------------------------------------------------------------------------
RESUME_DIR = "resume"


def _optimizers(model: Any) -> dict[str, torch.optim.Optimizer]:
    if hasattr(model, "actor") and hasattr(model, "critic"):  # SAC, TD3
        out = {"actor": model.actor.optimizer, "critic": model.critic.optimizer}
        if getattr(model, "ent_coef_optimizer", None) is not None:
            out["ent_coef"] = model.ent_coef_optimizer
        return out
    return {"policy": model.policy.optimizer}


def _split_optimizer(name: str, state: dict) -> tuple[dict[str, torch.Tensor], dict]:
    tensors, plain = {}, {"param_groups": state["param_groups"], "state": {}}
    for index, entries in state["state"].items():
        plain["state"][str(index)] = {}
        for key, value in entries.items():
            if torch.is_tensor(value):
                tensors[f"{name}.{index}.{key}"] = value.detach().cpu().contiguous()
                plain["state"][str(index)][key] = None
            else:
                plain["state"][str(index)][key] = value
    return tensors, plain


def _join_optimizer(name: str, tensors: dict, plain: dict) -> dict:
    state = {}
    for index, entries in plain["state"].items():
        state[int(index)] = {
            key: tensors[f"{name}.{index}.{key}"] if value is None else value
            for key, value in entries.items()
        }
    groups = [
        {**g, "betas": tuple(g["betas"])} if "betas" in g else g for g in plain["param_groups"]
    ]
    return {"state": state, "param_groups": groups}


def _rms(rms: Any) -> dict[str, np.ndarray]:
    return {
        "mean": np.asarray(rms.mean, np.float64),
        "var": np.asarray(rms.var, np.float64),
        "count": np.asarray([rms.count], np.float64),
    }


def save_training_state(run_dir: str | Path, model: Any, vecnorm: Any, env_rngs: list) -> Path:
    """Everything ``--resume-from`` needs beyond the agent itself, in ``run_dir/resume/``."""
    out = Path(run_dir) / RESUME_DIR
    out.mkdir(parents=True, exist_ok=True)
    tensors = {f"policy.{k}": v.detach().cpu() for k, v in model.policy.state_dict().items()}
    plain: dict[str, Any] = {"optimizers": {}}
    for name, optimizer in _optimizers(model).items():
        t, p = _split_optimizer(name, optimizer.state_dict())
        tensors.update({f"optim.{k}": v for k, v in t.items()})
        plain["optimizers"][name] = p
    if getattr(model, "log_ent_coef", None) is not None:
        tensors["log_ent_coef"] = model.log_ent_coef.detach().cpu()
    tensors["torch_rng"] = torch.get_rng_state()
    save_file({k: v.contiguous() for k, v in tensors.items()}, str(out / "state.safetensors"))
    arrays: dict[str, np.ndarray] = {}
    if vecnorm is not None:
        for key, value in _rms(vecnorm.obs_rms).items():
            arrays[f"obs_rms.{key}"] = value
        for key, value in _rms(vecnorm.ret_rms).items():
            arrays[f"ret_rms.{key}"] = value
        arrays["returns"] = np.asarray(vecnorm.returns, np.float64)
    if arrays:
        save_numpy(arrays, str(out / "normalization.safetensors"))
    np_state = np.random.get_state()  # noqa: NPY002 (the global generator SB3 uses)
    plain.update(
        num_timesteps=int(model.num_timesteps),
        n_updates=int(getattr(model, "_n_updates", 0)),
        episode_num=int(getattr(model, "_episode_num", 0)),
        python_rng=_jsonable(random.getstate()),
        numpy_rng=[np_state[0], np_state[1].tolist(), *np_state[2:]],
        env_rngs=env_rngs,
    )
    (out / "state.json").write_text(json.dumps(plain) + "\n")
    buffer = getattr(model, "replay_buffer", None)
    if buffer is not None:
        np.savez(
            out / "replay.npz",
            observations=buffer.observations,
            next_observations=buffer.next_observations,
            actions=buffer.actions,
            rewards=buffer.rewards,
            dones=buffer.dones,
            timeouts=buffer.timeouts,
            position=np.array([buffer.pos, int(buffer.full)]),
        )
    return out


def _jsonable(value: Any) -> Any:
    if isinstance(value, tuple):
        return [_jsonable(v) for v in value]
    return value


def _tuples(value: Any) -> Any:
    if isinstance(value, list):
        return tuple(_tuples(v) for v in value)
    return value


def load_training_state(run_dir: str | Path, model: Any, vecnorm: Any) -> dict[str, Any]:
    """Put the training state of ``run_dir/resume/`` into a freshly built ``model`` (and its
    ``VecNormalize``); return the plain part (step counters, env generator states)."""
    root = Path(run_dir) / RESUME_DIR
    if not (root / "state.json").is_file():
        raise ValueError(f"{run_dir} has no {RESUME_DIR}/state.json: it cannot be resumed")
    plain = json.loads((root / "state.json").read_text())
    tensors = load_file(str(root / "state.safetensors"))
    policy = {k.removeprefix("policy."): v for k, v in tensors.items() if k.startswith("policy.")}
    model.policy.load_state_dict(policy, strict=True)
    optim = {k.removeprefix("optim."): v for k, v in tensors.items() if k.startswith("optim.")}
    for name, optimizer in _optimizers(model).items():
        optimizer.load_state_dict(_join_optimizer(name, optim, plain["optimizers"][name]))
    if "log_ent_coef" in tensors:
        with torch.no_grad():
            model.log_ent_coef.copy_(tensors["log_ent_coef"])
    torch.set_rng_state(tensors["torch_rng"])
    if vecnorm is not None and (root / "normalization.safetensors").is_file():
        arrays = load_numpy(str(root / "normalization.safetensors"))
        for rms, prefix in ((vecnorm.obs_rms, "obs_rms"), (vecnorm.ret_rms, "ret_rms")):
            rms.mean = arrays[f"{prefix}.mean"]
            rms.var = arrays[f"{prefix}.var"]
            rms.count = float(arrays[f"{prefix}.count"][0])
        vecnorm.returns = arrays["returns"]
    model.num_timesteps = int(plain["num_timesteps"])
    if hasattr(model, "_n_updates"):
        model._n_updates = int(plain["n_updates"])
    if hasattr(model, "_episode_num"):
        model._episode_num = int(plain["episode_num"])
    random.setstate(_tuples(plain["python_rng"]))
    kind, keys, *rest = plain["numpy_rng"]
    np.random.set_state((kind, np.array(keys, dtype=np.uint32), *rest))  # noqa: NPY002
    buffer = getattr(model, "replay_buffer", None)
    if buffer is not None and (root / "replay.npz").is_file():
        with np.load(root / "replay.npz", allow_pickle=False) as data:
            for key in ("observations", "next_observations", "actions", "rewards", "dones"):
                getattr(buffer, key)[...] = data[key]
            buffer.timeouts[...] = data["timeouts"]
            buffer.pos, full = (int(x) for x in data["position"])
            buffer.full = bool(full)
    return plain
