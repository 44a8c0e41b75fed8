"""The training state of a run, for `scripts/train.py --resume-from`: saved at a rollout
boundary so that a resumed run continues as if it had never stopped, read back without running
code and checked before any of it is used.

[`save_training_state`][baselines.rl.resume.save_training_state] writes, in `<run>/resume/`:
the model's tensors, the optimizers' state (tensors in safetensors, the rest in JSON), the torch
generator (`state.safetensors`), the running normalization statistics
(`normalization.safetensors`), where the next rollout starts (the last observations and
episode starts, LSTM states, the `VecMonitor`'s episode sums: `rollout.safetensors`), every
platoon's episode (`PlatoonVectorEnv.state_dict`: `env.safetensors`), the replay buffer of
off-policy algorithms (`numpy.savez`, read back with `allow_pickle=False`), and last the
index `state.json`: step counters, Python's, numpy's and the action space's generators, the
env's metadata, and every file's SHA-256. The agent's card (written after it) records the
index's SHA-256.

[`load_training_state`][baselines.rl.resume.load_training_state] reads every file once,
verifies it against the index (and the index against the card), checks every tensor and array
against the fresh model's names, dtypes and shapes, every JSON value against its type, and only
then puts it all into the model.
"""

from __future__ import annotations

import io
import json
import math
import random
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.numpy import load as load_numpy
from safetensors.numpy import save as save_numpy
from safetensors.torch import save as save_torch

from baselines.rl import cards
from baselines.rl.cards import AgentCard
from baselines.rl.storage import (
    PartialSaveError,
    is_sha256,
    read_bytes,
    read_verified,
    write_atomic,
)
from baselines.rl.tensors import TensorSpec, check_positive, load_tensors, spec_dict

RESUME_DIR = "resume"
RESUME_INDEX = "state.json"
RESUME_FORMAT = "platoon-resume/1"
MAX_RESUME_BYTES = 1 << 34
"""Largest resume file read (16 GiB: a replay buffer of a million transitions is about 1 GB)."""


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


def _like(template: Any, value: Any, where: str) -> Any:
    """`value` if it has the structure and types of `template` (floats finite), else a
    `ValueError` naming `where`."""
    if template is None:
        if value is not None:
            raise ValueError(f"{where} must be null, got {value!r}")
        return None
    if isinstance(template, bool):
        if not isinstance(value, bool):
            raise ValueError(f"{where} must be true or false, got {value!r}")
        return value
    if isinstance(template, (int, float)):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"{where} must be a number, got {value!r}")
        if not math.isfinite(value):
            raise ValueError(f"{where} must be finite, got {value!r}")
        return type(template)(value) if isinstance(template, float) else value
    if isinstance(template, str):
        if not isinstance(value, str):
            raise ValueError(f"{where} must be a string, got {value!r}")
        return value
    if isinstance(template, (list, tuple)):
        if not isinstance(value, list) or len(value) != len(template):
            raise ValueError(f"{where} must be a list of {len(template)}, got {value!r}")
        items = [_like(t, v, f"{where}[{k}]") for k, (t, v) in enumerate(zip(template, value))]
        return tuple(items) if isinstance(template, tuple) else items
    if isinstance(template, dict):
        if not isinstance(value, dict) or sorted(value) != sorted(template):
            raise ValueError(f"{where} must have the keys {sorted(template)}")
        return {k: _like(template[k], value[k], f"{where}[{k!r}]") for k in template}
    raise ValueError(f"{where}: cannot check a {type(template).__name__}")


def _optimizer_state(
    name: str, optimizer: torch.optim.Optimizer, plain: Any
) -> tuple[dict, dict[str, TensorSpec]]:
    """The state dict of `optimizer` from a resume index, checked against the fresh
    optimizer's parameter groups and parameters (its tensors still to be filled in), and the
    specs of those tensors."""
    fresh = optimizer.state_dict()
    if not isinstance(plain, dict) or sorted(plain) != ["param_groups", "state"]:
        raise ValueError(f"resume optimizer {name!r} must have param_groups and state")
    groups = _like(fresh["param_groups"], plain["param_groups"], f"optimizer {name!r} groups")
    for group, fresh_group in zip(groups, fresh["param_groups"]):
        if group["params"] != fresh_group["params"]:
            raise ValueError(f"resume optimizer {name!r}: its parameters are another model's")
    params = [p for group in optimizer.param_groups for p in group["params"]]
    if not isinstance(plain["state"], dict):
        raise ValueError(f"resume optimizer {name!r}: state must be a dict")
    state, specs = {}, {}
    for index, entries in plain["state"].items():
        if not index.isdigit() or int(index) >= len(params) or not isinstance(entries, dict):
            raise ValueError(f"resume optimizer {name!r}: no parameter {index!r}")
        if sorted(entries) != ["exp_avg", "exp_avg_sq", "step"]:
            raise ValueError(f"resume optimizer {name!r}: Adam state has exp_avg, exp_avg_sq, step")
        param = params[int(index)]
        entry = {}
        for key in entries:
            if entries[key] is not None:
                raise ValueError(f"resume optimizer {name!r}: {key} must be a tensor")
            tensor_name = f"optim.{name}.{index}.{key}"
            shape = () if key == "step" else tuple(param.shape)
            specs[tensor_name] = TensorSpec("F32", shape)
            entry[key] = None
        state[int(index)] = entry
    return {"state": state, "param_groups": groups}, specs


def _rms(rms: Any) -> dict[str, np.ndarray]:
    return {
        "mean": np.asarray(rms.mean, np.float64),
        "var": np.asarray(rms.var, np.float64),
        "count": np.asarray([rms.count], np.float64),
    }


def _normalization_arrays(vecnorm: Any) -> dict[str, np.ndarray]:
    arrays = {}
    for prefix in ("obs_rms", "ret_rms"):
        for key, value in _rms(getattr(vecnorm, prefix)).items():
            arrays[f"{prefix}.{key}"] = value
    arrays["returns"] = np.asarray(vecnorm.returns, np.float64)
    return arrays


def _replay_arrays(buffer: Any) -> dict[str, np.ndarray]:
    return {
        "observations": buffer.observations,
        "next_observations": buffer.next_observations,
        "actions": buffer.actions,
        "rewards": buffer.rewards,
        "dones": buffer.dones,
        "timeouts": buffer.timeouts,
        "position": np.array([buffer.pos, int(buffer.full)]),
    }


def _jsonable(value: Any) -> Any:
    if isinstance(value, tuple):
        return [_jsonable(v) for v in value]
    return value


def _monitor(model: Any) -> Any:
    from stable_baselines3.common.vec_env import VecMonitor, unwrap_vec_wrapper

    return unwrap_vec_wrapper(model.env, VecMonitor)


def _rollout_arrays(model: Any) -> dict[str, np.ndarray]:
    """Where the next rollout starts: the last observations and episode starts of the model,
    and the episode sums of its `VecMonitor`."""
    arrays = {
        "last_obs": np.asarray(model._last_obs),
        "last_episode_starts": np.asarray(model._last_episode_starts),
    }
    if getattr(model, "_last_original_obs", None) is not None:
        arrays["last_original_obs"] = np.asarray(model._last_original_obs)
    monitor = _monitor(model)
    if monitor is not None:
        arrays["monitor.returns"] = monitor.episode_returns
        arrays["monitor.lengths"] = monitor.episode_lengths
    return arrays


def _rollout_template(model: Any) -> dict[str, np.ndarray]:
    """Arrays of the dtypes and shapes `_rollout_arrays` gives for `model`'s env."""
    n, shape = model.env.num_envs, model.env.observation_space.shape
    arrays = {
        "last_obs": np.zeros((n, *shape), np.float32),
        "last_episode_starts": np.zeros(n, bool),
    }
    if model._vec_normalize_env is not None:  # SB3 keeps the observations before normalization
        arrays["last_original_obs"] = np.zeros((n, *shape), np.float32)
    monitor = _monitor(model)
    if monitor is not None:
        arrays["monitor.returns"] = np.zeros(n, monitor.episode_returns.dtype)
        arrays["monitor.lengths"] = np.zeros(n, monitor.episode_lengths.dtype)
    return arrays


def _lstm_tensors(model: Any) -> dict[str, torch.Tensor]:
    states = getattr(model, "_last_lstm_states", None)
    if states is None:
        return {}
    return {
        f"lstm.{net}.{k}": tensor.detach().cpu().contiguous()
        for net in ("pi", "vf")
        for k, tensor in zip("hc", getattr(states, net))
    }


def _env_arrays(states: list[dict[str, Any]]) -> dict[str, np.ndarray]:
    return {
        f"env.{k}.{name}": np.array(array, order="C")  # (ascontiguousarray makes 0-d 1-d)
        for k, state in enumerate(states)
        for name, array in state["arrays"].items()
    }


def save_training_state(
    run_dir: str | Path,
    model: Any,
    vecnorm: Any,
    vec_env: Any,
    extra: dict | None = None,
) -> str:
    """Everything `--resume-from` needs beyond the agent itself, in `run_dir/resume/`, at a
    rollout boundary: the model's tensors and optimizers, every generator, the normalization
    statistics, where the next rollout starts (the last observations, the episodes of every
    platoon of `vec_env`, a [`PlatoonVecEnv`][baselines.rl.sb3_adapter.PlatoonVecEnv]) and
    the replay buffer. The data files go first, each atomically, then the index
    `state.json` with their SHA-256. Returns the SHA-256 of the index (the card records it:
    the card is written last)."""
    out = Path(run_dir) / RESUME_DIR
    out.mkdir(parents=True, exist_ok=True)
    tensors = {f"policy.{k}": v.detach().cpu() for k, v in model.policy.state_dict().items()}
    plain: dict[str, Any] = {"format": RESUME_FORMAT, "optimizers": {}, "files": {}}
    for name, optimizer in _optimizers(model).items():
        t, p = _split_optimizer(name, optimizer.state_dict())
        tensors.update({f"optim.{k}": v for k, v in t.items()})
        plain["optimizers"][name] = p
    if getattr(model, "log_ent_coef", None) is not None:
        tensors["log_ent_coef"] = model.log_ent_coef.detach().cpu()
    tensors["torch_rng"] = torch.get_rng_state()
    tensors.update(_lstm_tensors(model))
    blobs = {"state.safetensors": save_torch({k: v.contiguous() for k, v in tensors.items()})}
    if vecnorm is not None:
        blobs["normalization.safetensors"] = save_numpy(_normalization_arrays(vecnorm))
    if model._last_obs is not None:
        blobs["rollout.safetensors"] = save_numpy(_rollout_arrays(model))
    env_states = vec_env.state_dicts()
    if env_states is not None:
        blobs["env.safetensors"] = save_numpy(_env_arrays(env_states))
    buffer = getattr(model, "replay_buffer", None)
    if buffer is not None:
        stream = io.BytesIO()
        np.savez(stream, **_replay_arrays(buffer))
        blobs["replay.npz"] = stream.getvalue()
    for name, data in blobs.items():
        plain["files"][name] = write_atomic(out / name, data)
    np_state = np.random.get_state()  # noqa: NPY002 (the global generator SB3 uses)
    monitor = _monitor(model)
    plain.update(
        num_timesteps=int(model.num_timesteps),
        n_updates=int(getattr(model, "_n_updates", 0)),
        episode_num=int(getattr(model, "_episode_num", 0)),
        python_rng=_jsonable(random.getstate()),
        numpy_rng=[np_state[0], np_state[1].tolist(), *np_state[2:]],
        action_space_rng=model.action_space.np_random.bit_generator.state,
        env_rngs=vec_env.rng_states(),
        env_meta=None if env_states is None else [state["meta"] for state in env_states],
        monitor_episodes=None if monitor is None else int(monitor.episode_count),
        ep_info_buffer=[
            {k: float(v) for k, v in info.items()} for info in (model.ep_info_buffer or ())
        ],
        extra=extra or {},
    )
    return write_atomic(out / RESUME_INDEX, (json.dumps(plain) + "\n").encode())


def _python_rng(value: Any) -> tuple:
    if (
        not isinstance(value, list)
        or len(value) != 3
        or value[0] != 3
        or not isinstance(value[1], list)
        or len(value[1]) != 625
        or not all(isinstance(k, int) and 0 <= k < 2**32 for k in value[1])
        or not (value[2] is None or isinstance(value[2], float))
    ):
        raise ValueError("resume state: python_rng is not a state of Python's random module")
    return (3, tuple(value[1]), value[2])


def _numpy_rng(value: Any) -> tuple:
    if (
        not isinstance(value, list)
        or len(value) != 5
        or value[0] != "MT19937"
        or not isinstance(value[1], list)
        or len(value[1]) != 624
        or not all(isinstance(k, int) and 0 <= k < 2**32 for k in value[1])
        or not (isinstance(value[2], int) and 0 <= value[2] <= 624)
        or value[3] not in (0, 1)
        or not isinstance(value[4], float)
    ):
        raise ValueError("resume state: numpy_rng is not a state of numpy's global generator")
    return (value[0], np.array(value[1], dtype=np.uint32), value[2], value[3], value[4])


def _count(plain: dict, key: str) -> int:
    value = plain.get(key)
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise ValueError(f"resume state: {key} must be an integer >= 0, got {value!r}")
    return value


def read_resume_index(run_dir: str | Path, expected_sha256: str | None) -> dict[str, Any]:
    """The index `resume/state.json` of a run, read once and checked against the SHA-256 its
    card records (`expected_sha256`; `None` for a card of the first release, which
    recorded none)."""
    path = Path(run_dir) / RESUME_DIR / RESUME_INDEX
    if not path.is_file():
        raise ValueError(f"{run_dir} has no {RESUME_DIR}/{RESUME_INDEX}: it cannot be resumed")
    if expected_sha256 is None:
        data = read_bytes(path, cards.MAX_CARD_BYTES)
    else:
        data = read_verified(path, expected_sha256, cards.MAX_CARD_BYTES)
    try:
        plain = json.loads(data)
    except (ValueError, RecursionError) as err:
        raise ValueError(f"{path} is not valid JSON: {err}") from None
    if not isinstance(plain, dict) or plain.get("format") != RESUME_FORMAT:
        raise ValueError(f"{path} is not a resume index of {RESUME_FORMAT!r}")
    files = plain.get("files")
    if not isinstance(files, dict) or not all(is_sha256(v) for v in files.values()):
        raise ValueError(f"{path}: files must map file names to SHA-256")
    allowed = {
        "state.safetensors",
        "normalization.safetensors",
        "rollout.safetensors",
        "env.safetensors",
        "replay.npz",
    }
    if "state.safetensors" not in files or not set(files) <= allowed:
        raise ValueError(f"{path}: files must be state.safetensors and some of {sorted(allowed)}")
    return plain


def _generator_state(value: Any, what: str) -> dict:
    """`value` if it is the state of a numpy PCG64 generator (checked by setting it)."""
    try:
        np.random.Generator(np.random.PCG64()).bit_generator.state = value
    except (TypeError, ValueError, KeyError) as err:
        raise ValueError(f"resume state: {what} is not a PCG64 state ({err})") from None
    return value


def _ep_infos(value: Any) -> list[dict[str, float]]:
    if not isinstance(value, list) or not all(
        isinstance(info, dict)
        and set(info) == {"r", "l", "t"}
        and all(isinstance(v, float) and math.isfinite(v) for v in info.values())
        for info in value
    ):
        raise ValueError("resume state: ep_info_buffer must be a list of {r, l, t} numbers")
    return value


def _env_states(
    blob: bytes | None, meta: Any, vec_env: Any, source: str
) -> list[dict[str, Any]] | None:
    """The env states of a resume state (`None` if it has none), their array names those of
    `vec_env`'s envs (the env checks the rest when it loads them)."""
    fresh = vec_env.state_dicts()
    if blob is None or fresh is None:
        if (blob is None) != (meta is None) or (blob is not None and fresh is None):
            raise ValueError(f"{source}: the env state and the env do not go together")
        return None
    if not isinstance(meta, list) or len(meta) != len(fresh):
        raise ValueError(f"resume state: env_meta must be a list of {len(fresh)} env states")
    arrays = load_numpy(blob)
    expected = {f"env.{k}.{name}" for k, state in enumerate(fresh) for name in state["arrays"]}
    if set(arrays) != expected:
        raise ValueError(f"{source} holds other env arrays than the env's")
    return [
        {
            "arrays": {name: arrays[f"env.{k}.{name}"] for name in fresh[k]["arrays"]},
            "meta": meta[k],
        }
        for k in range(len(fresh))
    ]


def load_training_state(
    run_dir: str | Path,
    model: Any,
    vecnorm: Any,
    vec_env: Any,
    expected_sha256: str | None = None,
) -> dict[str, Any]:
    """Put the training state of `run_dir/resume/` into a freshly built `model` (and its
    `VecNormalize` and [`PlatoonVecEnv`][baselines.rl.sb3_adapter.PlatoonVecEnv]); return
    the index (step counters, `extra`).

    Every file is read once and checked against the index's SHA-256 (the index against
    `expected_sha256`, which the card records), and every tensor and array against the
    shape of the fresh model's; nothing is put into the model before all of it is checked.
    With the episodes of the env and the last observations, `model.learn` continues where
    the saved run stood, without a reset."""
    root = Path(run_dir) / RESUME_DIR
    plain = read_resume_index(run_dir, expected_sha256)
    blobs = {
        name: read_verified(root / name, digest, MAX_RESUME_BYTES)
        for name, digest in plain["files"].items()
    }
    source = str(root / "state.safetensors")
    expected = spec_dict(model.policy.state_dict(), "policy.")
    expected["torch_rng"] = TensorSpec("U8", tuple(torch.get_rng_state().shape))
    if getattr(model, "log_ent_coef", None) is not None:
        expected["log_ent_coef"] = TensorSpec.of(model.log_ent_coef.detach())
    if "rollout.safetensors" in blobs:
        expected.update(spec_dict(_lstm_tensors(model)))
    optimizers = _optimizers(model)
    saved = plain.get("optimizers")
    if not isinstance(saved, dict) or sorted(saved) != sorted(optimizers):
        raise ValueError(f"resume state: optimizers must be {sorted(optimizers)}")
    optimizer_states = {}
    for name, optimizer in optimizers.items():
        state, specs = _optimizer_state(name, optimizer, saved[name])
        expected.update(specs)
        optimizer_states[name] = state
    tensors = load_tensors(blobs["state.safetensors"], expected, source)
    for name, state in optimizer_states.items():
        for index, entry in state["state"].items():
            for key in entry:
                entry[key] = tensors[f"optim.{name}.{index}.{key}"]
    python_rng = _python_rng(plain.get("python_rng"))
    numpy_rng = _numpy_rng(plain.get("numpy_rng"))
    action_rng = _generator_state(plain.get("action_space_rng"), "action_space_rng")
    counters = {key: _count(plain, key) for key in ("num_timesteps", "n_updates", "episode_num")}
    arrays = None
    if vecnorm is not None:
        if "normalization.safetensors" not in blobs:
            raise ValueError(f"{root} lacks normalization.safetensors")
        arrays = _checked_arrays(
            load_numpy(blobs["normalization.safetensors"]),
            _normalization_arrays(vecnorm),
            str(root / "normalization.safetensors"),
        )
        for prefix in ("obs_rms", "ret_rms"):
            check_positive(f"{prefix}.var", torch.from_numpy(arrays[f"{prefix}.var"]), source)
            check_positive(f"{prefix}.count", torch.from_numpy(arrays[f"{prefix}.count"]), source)
    rollout = ep_infos = None
    if "rollout.safetensors" in blobs:
        rollout = _checked_arrays(
            load_numpy(blobs["rollout.safetensors"]),
            _rollout_template(model),
            str(root / "rollout.safetensors"),
        )
        ep_infos = _ep_infos(plain.get("ep_info_buffer"))
    monitor = _monitor(model)
    episodes = plain.get("monitor_episodes")
    if rollout is not None and monitor is not None:
        _count(plain, "monitor_episodes")
    env_states = _env_states(
        blobs.get("env.safetensors"), plain.get("env_meta"), vec_env, str(root / "env.safetensors")
    )
    if env_states is None:
        env_rngs = plain.get("env_rngs")
        if not isinstance(env_rngs, list) or len(env_rngs) != vec_env.num_platoons:
            raise ValueError(f"resume state: env_rngs must be a list of {vec_env.num_platoons}")
    buffer = getattr(model, "replay_buffer", None)
    replay = None
    if buffer is not None and "replay.npz" in blobs:
        with np.load(io.BytesIO(blobs["replay.npz"]), allow_pickle=False) as data:
            replay = _checked_arrays(
                {k: data[k] for k in data.files}, _replay_arrays(buffer), str(root / "replay.npz")
            )
        pos, full = (int(x) for x in replay["position"])
        if not (0 <= pos < buffer.buffer_size and full in (0, 1)):
            raise ValueError(f"{root / 'replay.npz'}: position {pos, full} is out of range")
    if not isinstance(plain.get("extra", {}), dict):
        raise ValueError("resume state: extra must be a dict")

    # Everything is checked: put it into the model (the env checks its own state as it loads).
    if env_states is not None:
        vec_env.load_state_dicts(env_states)
    else:  # a run of the first release: the episodes start afresh
        vec_env.set_rng_states(plain["env_rngs"])
    model.policy.load_state_dict(
        {k.removeprefix("policy."): v for k, v in tensors.items() if k.startswith("policy.")},
        strict=True,
    )
    for name, optimizer in optimizers.items():
        optimizer.load_state_dict(optimizer_states[name])
    if "log_ent_coef" in tensors:
        with torch.no_grad():
            model.log_ent_coef.copy_(tensors["log_ent_coef"])
    torch.set_rng_state(tensors["torch_rng"])
    if arrays is not None:
        for rms, prefix in ((vecnorm.obs_rms, "obs_rms"), (vecnorm.ret_rms, "ret_rms")):
            rms.mean = arrays[f"{prefix}.mean"]
            rms.var = arrays[f"{prefix}.var"]
            rms.count = float(arrays[f"{prefix}.count"][0])
        vecnorm.returns = arrays["returns"]
    if rollout is not None and env_states is not None:  # else the env is reset: no last obs
        model._last_obs = rollout["last_obs"]
        model._last_episode_starts = rollout["last_episode_starts"]
        if "last_original_obs" in rollout:
            model._last_original_obs = rollout["last_original_obs"]
        if getattr(model, "_last_lstm_states", None) is not None:
            states = model._last_lstm_states
            for net in ("pi", "vf"):
                for tensor, k in zip(getattr(states, net), "hc"):
                    tensor.copy_(tensors[f"lstm.{net}.{k}"])
        if monitor is not None:
            monitor.episode_returns = rollout["monitor.returns"]
            monitor.episode_lengths = rollout["monitor.lengths"]
            monitor.episode_count = episodes
        model.ep_info_buffer = deque(ep_infos, maxlen=model._stats_window_size)
        model.ep_success_buffer = deque(maxlen=model._stats_window_size)  # the env has none
    model.action_space.np_random.bit_generator.state = action_rng
    model.num_timesteps = counters["num_timesteps"]
    if hasattr(model, "_n_updates"):
        model._n_updates = counters["n_updates"]
    if hasattr(model, "_episode_num"):
        model._episode_num = counters["episode_num"]
    random.setstate(python_rng)
    np.random.set_state(numpy_rng)  # noqa: NPY002
    if replay is not None:
        for key in ("observations", "next_observations", "actions", "rewards", "dones"):
            getattr(buffer, key)[...] = replay[key]
        buffer.timeouts[...] = replay["timeouts"]
        buffer.pos, full = (int(x) for x in replay["position"])
        buffer.full = bool(full)
    return plain


def _checked_arrays(
    arrays: dict[str, np.ndarray], template: dict[str, np.ndarray], source: str
) -> dict[str, np.ndarray]:
    """`arrays` if they have exactly the names, dtypes and shapes of `template` and are
    finite; else a `ValueError` naming the array."""
    if sorted(arrays) != sorted(template):
        raise ValueError(f"{source} holds {sorted(arrays)}, expected {sorted(template)}")
    for name, like in template.items():
        value = arrays[name]
        if value.dtype != like.dtype or value.shape != like.shape:
            raise ValueError(
                f"{source}: {name} is {value.dtype}{list(value.shape)}, expected "
                f"{like.dtype}{list(like.shape)}"
            )
        if value.dtype.kind == "f" and not np.isfinite(value).all():
            raise ValueError(f"{source}: {name} holds NaN or infinite values")
    return arrays


def resume_sha256(card: AgentCard) -> str | None:
    """The SHA-256 of `resume/state.json` a run's card records (`None` if it records none)."""
    value = card.extra.get("resume_state")
    if value is not None and not is_sha256(value):
        raise PartialSaveError(f"the card's extra.resume_state is not a SHA-256: {value!r}")
    return value


__all__ = [
    "RESUME_DIR",
    "RESUME_INDEX",
    "load_training_state",
    "read_resume_index",
    "resume_sha256",
    "save_training_state",
]
