"""The training state of ``--resume-from`` (``baselines.rl.resume``) against crafted files: every
file verified against the index's SHA-256 and the index against the card's, every tensor and
array against the fresh model's, every JSON value against its type; nothing is put into the model
before all of it is checked. Fast (tiny models, no subprocess): the mutation run uses it."""

from __future__ import annotations

import json
import random
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.numpy import load as load_numpy
from safetensors.numpy import save as save_numpy
from safetensors.torch import load as load_torch
from safetensors.torch import save as save_torch
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.vec_env import VecMonitor, VecNormalize

from baselines.rl import resume, storage
from baselines.rl.env_options import EnvOptions
from baselines.rl.resume import load_training_state, read_resume_index, save_training_state
from baselines.rl.sb3_adapter import make_vec_env
from baselines.rl.storage import PartialSaveError

OPTIONS = EnvOptions(scenario="paper", action_repeat=5, horizon=1.0)


def _model(algo: str = "ppo", seed: int = 3):
    vec_env = make_vec_env(OPTIONS, 2)
    env = VecNormalize(VecMonitor(vec_env))
    if algo == "ppo":
        model = PPO("MlpPolicy", env, n_steps=8, batch_size=16, seed=seed, device="cpu")
    else:
        model = SAC(
            "MlpPolicy", env, buffer_size=200, learning_starts=24, batch_size=8, seed=seed,
            device="cpu",
        )  # fmt: skip
    return model, env, vec_env


def _saved(directory: Path, algo: str = "ppo") -> tuple[Path, str]:
    model, env, vec_env = _model(algo)
    model.learn(96 if algo == "ppo" else 48)
    digest = save_training_state(directory, model, env, vec_env, {"next_eval": 7})
    return directory, digest


@pytest.fixture(scope="module")
def saved(tmp_path_factory) -> tuple[Path, str]:
    return _saved(tmp_path_factory.mktemp("run"))


@pytest.fixture
def run(saved, tmp_path) -> tuple[Path, str]:
    directory, digest = saved
    copy = tmp_path / "run"
    shutil.copytree(directory, copy)
    return copy, digest


def _index(run: Path) -> dict:
    return json.loads((run / "resume" / "state.json").read_text())


def _write_index(run: Path, index: dict) -> str:
    return storage.write_atomic(run / "resume" / "state.json", json.dumps(index).encode())


def _replace_file(run: Path, name: str, data: bytes) -> str:
    """New content for a resume file, the index updated: only the checks on content refuse it."""
    index = _index(run)
    index["files"][name] = storage.write_atomic(run / "resume" / name, data)
    return _write_index(run, index)


def _load(run: Path, digest: str | None, algo: str = "ppo"):
    model, env, vec_env = _model(algo, seed=11)
    return load_training_state(run, model, env, vec_env, digest), model, env, vec_env


def test_a_loaded_state_is_the_saved_one(run):
    directory, digest = run
    plain, model, env, vec_env = _load(directory, digest)
    assert plain["extra"] == {"next_eval": 7} and model.num_timesteps == 96
    tensors = load_torch((directory / "resume" / "state.safetensors").read_bytes())
    for name, tensor in model.policy.state_dict().items():
        assert tensor.equal(tensors[f"policy.{name}"]), name
    assert torch.get_rng_state().equal(tensors["torch_rng"])
    rollout = load_numpy((directory / "resume" / "rollout.safetensors").read_bytes())
    np.testing.assert_array_equal(model._last_obs, rollout["last_obs"])
    np.testing.assert_array_equal(model._last_original_obs, rollout["last_original_obs"])
    norm = load_numpy((directory / "resume" / "normalization.safetensors").read_bytes())
    np.testing.assert_array_equal(env.obs_rms.var, norm["obs_rms.var"])
    np.testing.assert_array_equal(env.obs_rms.mean, norm["obs_rms.mean"])
    np.testing.assert_array_equal(env.ret_rms.mean, norm["ret_rms.mean"])
    assert env.obs_rms.count == norm["obs_rms.count"][0]
    np.testing.assert_array_equal(env.returns, norm["returns"])
    index = _index(directory)
    assert model.action_space.np_random.bit_generator.state == index["action_space_rng"]
    assert random.getstate()[1] == tuple(index["python_rng"][1])
    assert np.random.get_state()[2] == index["numpy_rng"][2]  # noqa: NPY002
    assert model._n_updates == index["n_updates"] > 0
    assert model._episode_num == index["episode_num"]
    assert len(model.ep_info_buffer) == len(index["ep_info_buffer"])
    state = vec_env.state_dicts()[0]
    saved_env = load_numpy((directory / "resume" / "env.safetensors").read_bytes())
    for name, array in state["arrays"].items():
        np.testing.assert_array_equal(array, saved_env[f"env.0.{name}"])
    optimizer = model.policy.optimizer.state_dict()
    groups = json.loads(json.dumps(optimizer["param_groups"]))  # betas: a tuple, a list in JSON
    assert groups == index["optimizers"]["policy"]["param_groups"]
    assert isinstance(optimizer["param_groups"][0]["betas"], tuple)
    assert optimizer["state"][0]["exp_avg"].equal(tensors["optim.policy.0.exp_avg"])


def test_the_replay_buffer_of_an_off_policy_run_comes_back(tmp_path):
    directory, digest = _saved(tmp_path / "sac", "sac")
    _, model, _, _ = _load(directory, digest, "sac")
    with np.load(directory / "resume" / "replay.npz") as data:
        np.testing.assert_array_equal(model.replay_buffer.observations, data["observations"])
        assert model.replay_buffer.pos == data["position"][0] > 0
        assert model.replay_buffer.full is bool(data["position"][1]) is False
    assert model.log_ent_coef.item() != 0.0
    _replace_file(
        directory, "replay.npz", _npz({**_arrays(directory / "resume" / "replay.npz"),
                                      "position": np.array([10**6, 0])})
    )  # fmt: skip
    with pytest.raises(ValueError, match=r"position .* is out of range"):
        _load(directory, None, "sac")


def _arrays(path: Path) -> dict[str, np.ndarray]:
    with np.load(path) as data:
        return {k: data[k] for k in data.files}


def _npz(arrays: dict[str, np.ndarray]) -> bytes:
    import io

    stream = io.BytesIO()
    np.savez(stream, **arrays)
    return stream.getvalue()


def test_an_index_that_is_not_the_cards_is_a_partial_save(run):
    directory, digest = run
    index = _index(directory)
    index["num_timesteps"] = 48
    _write_index(directory, index)
    with pytest.raises(PartialSaveError, match="does not match its SHA-256"):
        _load(directory, digest)
    _load(directory, None)  # a card of the first release records no index hash


@pytest.mark.parametrize(
    "name",
    ["state.safetensors", "normalization.safetensors", "rollout.safetensors", "env.safetensors"],
)
def test_every_resume_file_is_checked_against_the_index(run, name):
    directory, digest = run
    path = directory / "resume" / name
    blob = bytearray(path.read_bytes())
    blob[-1] ^= 1
    path.write_bytes(bytes(blob))
    with pytest.raises(PartialSaveError, match=f"{name} does not match its SHA-256"):
        _load(directory, digest)


def test_a_missing_resume_file_or_index(run):
    directory, digest = run
    (directory / "resume" / "env.safetensors").unlink()
    with pytest.raises(PartialSaveError, match="is missing"):
        _load(directory, digest)
    (directory / "resume" / "state.json").unlink()
    with pytest.raises(ValueError, match="cannot be resumed"):
        _load(directory, digest)


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda i: i.update(format="x"), "is not a resume index"),
        (lambda i: i["files"].update({"../evil": "0" * 64}), "files must be state.safetensors"),
        (lambda i: i["files"].pop("state.safetensors"), "files must be state.safetensors"),
        (lambda i: i["files"].update({"state.safetensors": "x"}), "files must map file names"),
        (lambda i: i.update(files=[]), "files must map file names"),
        (lambda i: i.update(num_timesteps=-1), "num_timesteps must be an integer >= 0"),
        (lambda i: i.update(n_updates=1.5), "n_updates must be an integer >= 0"),
        (lambda i: i.update(episode_num=True), "episode_num must be an integer >= 0"),
        (lambda i: i.update(python_rng=[3, [0] * 624, None]), "python_rng is not a state"),
        (lambda i: i["python_rng"].__setitem__(0, 2), "python_rng is not a state"),
        (lambda i: i["python_rng"][1].__setitem__(0, -1), "python_rng is not a state"),
        (lambda i: i["python_rng"].__setitem__(2, "x"), "python_rng is not a state"),
        (lambda i: i.update(numpy_rng=["PCG64", [0] * 624, 0, 0, 0.0]), "numpy_rng is not"),
        (lambda i: i["numpy_rng"].__setitem__(2, 625), "numpy_rng is not"),
        (lambda i: i["numpy_rng"].__setitem__(3, 2), "numpy_rng is not"),
        (lambda i: i["numpy_rng"].__setitem__(4, 1), "numpy_rng is not"),
        (lambda i: i["numpy_rng"][1].__setitem__(5, 2**32), "numpy_rng is not"),
        (lambda i: i.update(action_space_rng={"bit_generator": "MT"}), "action_space_rng is not"),
        (lambda i: i.update(optimizers={}), r"optimizers must be \['policy'\]"),
        (lambda i: i["optimizers"].update(policy=[]), "must have param_groups and state"),
        (
            lambda i: i["optimizers"]["policy"]["param_groups"][0].update(lr=float("nan")),
            "must be finite",
        ),
        (
            lambda i: i["optimizers"]["policy"]["param_groups"][0].update(lr="0.1"),
            "must be a number",
        ),
        (
            lambda i: i["optimizers"]["policy"]["param_groups"][0].update(code="x"),
            "must have the keys",
        ),
        (
            lambda i: i["optimizers"]["policy"]["param_groups"][0].update(amsgrad=1),
            "amsgrad",
        ),
        (
            lambda i: i["optimizers"]["policy"]["param_groups"][0]["params"].reverse(),
            "its parameters are another model's",
        ),
        (lambda i: i["optimizers"]["policy"]["state"].update({"99": {}}), "no parameter '99'"),
        (lambda i: i["optimizers"]["policy"]["state"].update({"x": {}}), "no parameter 'x'"),
        (
            lambda i: i["optimizers"]["policy"]["state"]["0"].update(extra=None),
            "Adam state has exp_avg, exp_avg_sq, step",
        ),
        (
            lambda i: i["optimizers"]["policy"]["state"]["0"].update(step=3),
            "step must be a tensor",
        ),
        (lambda i: i["optimizers"]["policy"].update(state=[]), "state must be a dict"),
        (lambda i: i.update(ep_info_buffer=[{"r": 1.0}]), "ep_info_buffer must be a list"),
        (lambda i: i.update(ep_info_buffer="x"), "ep_info_buffer must be a list"),
        (lambda i: i.update(monitor_episodes=-2), "monitor_episodes must be an integer >= 0"),
        (lambda i: i.update(env_meta=None), "env_meta must be a list of 1 env states"),
        (lambda i: i.update(env_meta=[{}, {}]), "env_meta must be a list of 1 env states"),
        (lambda i: i.update(extra=[]), "extra must be a dict"),
    ],
)
def test_every_value_of_the_index_is_checked(run, change, message):
    directory, _ = run
    index = _index(directory)
    change(index)
    _write_index(directory, index)
    with pytest.raises(ValueError, match=message):
        _load(directory, None)


def test_a_foreign_env_state_is_refused_by_the_env(run):
    directory, _ = run
    index = _index(directory)
    index["env_meta"][0]["identity"] = {"num_envs": 99}
    _write_index(directory, index)
    with pytest.raises(ValueError, match="the state is of another env"):
        _load(directory, None)


def _tensors(directory: Path) -> dict[str, torch.Tensor]:
    return load_torch((directory / "resume" / "state.safetensors").read_bytes())


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda t: t.pop("torch_rng"), r"lacks the tensors \['torch_rng'\]"),
        (lambda t: t.update(torch_rng=torch.zeros(3, dtype=torch.uint8)), "torch_rng"),
        (lambda t: t.update(x=torch.zeros(1)), r"unexpected tensors \['x'\]"),
        (lambda t: t["policy.log_std"].fill_(float("nan")), "NaN or infinite"),
        (
            lambda t: t.update({"optim.policy.0.exp_avg": torch.zeros(3)}),
            "'optim.policy.0.exp_avg' is F32",
        ),
        (
            lambda t: t.update({"policy.value_net.weight": torch.zeros(1, 64).double()}),
            r"is F64\[1, 64\]",
        ),
    ],
)
def test_the_model_tensors_must_match_the_fresh_model(run, change, message):
    directory, _ = run
    tensors = _tensors(directory)
    change(tensors)
    _replace_file(directory, "state.safetensors", save_torch(tensors))
    with pytest.raises(ValueError, match=message):
        _load(directory, None)


@pytest.mark.parametrize(
    "file, change, message",
    [
        ("normalization.safetensors", ("obs_rms.var", 0, -1.0), "negative variances"),
        ("normalization.safetensors", ("obs_rms.count", 0, 0.0), r"obs_rms.count must be > 0"),
        ("normalization.safetensors", ("returns", 0, np.inf), "returns holds NaN or infinite"),
        ("normalization.safetensors", ("ret_rms.mean", None, 1.0), r"is float64\[1\]"),
        ("normalization.safetensors", ("extra", None, 1.0), "holds"),
        ("rollout.safetensors", ("last_obs", None, 1.0), "last_obs is float64"),
        ("rollout.safetensors", ("last_episode_starts", None, 1.0), "last_episode_starts is"),
        ("rollout.safetensors", ("monitor.lengths", None, 1.0), "monitor.lengths is"),
        ("env.safetensors", ("env.0.bogus", None, 1.0), "other env arrays than the env's"),
    ],
)
def test_arrays_must_match_the_fresh_model(run, file, change, message):
    directory, _ = run
    arrays = load_numpy((directory / "resume" / file).read_bytes())
    name, index, value = change
    if index is None:
        arrays[name] = np.full(1, value)
    else:
        arrays[name] = arrays[name].copy()
        arrays[name].reshape(-1)[index] = value
    _replace_file(directory, file, save_numpy(arrays))
    with pytest.raises(ValueError, match=message):
        _load(directory, None)


def test_nothing_is_put_into_the_model_before_everything_is_checked(run):
    directory, _ = run
    index = _index(directory)
    index["extra"] = []  # the last check of the index
    _write_index(directory, index)
    model, env, vec_env = _model(seed=11)
    before = {k: v.clone() for k, v in model.policy.state_dict().items()}
    count, rng = model.num_timesteps, torch.get_rng_state()
    with pytest.raises(ValueError, match="extra must be a dict"):
        load_training_state(directory, model, env, vec_env, None)
    assert all(v.equal(before[k]) for k, v in model.policy.state_dict().items())
    assert model.num_timesteps == count and torch.get_rng_state().equal(rng)
    assert model._last_obs is None


def test_a_run_without_env_state_restarts_its_episodes(run):
    """The first release's resume state (no env state, no rollout): generators only."""
    directory, _ = run
    index = _index(directory)
    for name in ("env.safetensors", "rollout.safetensors"):
        del index["files"][name]
        (directory / "resume" / name).unlink()
    index["env_meta"] = None
    tensors = _tensors(directory)
    _write_index(directory, index)
    _replace_file(directory, "state.safetensors", save_torch(tensors))
    _, model, _, _ = _load(directory, None)
    assert model._last_obs is None  # learn() resets the env
    for bad in ("x", [None] * 3):
        index["env_rngs"] = bad
        _write_index(directory, index)
        with pytest.raises(ValueError, match="env_rngs must be a list of 2"):
            _load(directory, None)


def test_the_index_is_read_bounded(run):
    directory, _ = run
    (directory / "resume" / "state.json").write_text(" " * (2 << 20))
    with pytest.raises(ValueError, match="allowed"):
        read_resume_index(directory, None)
    (directory / "resume" / "state.json").write_text("[")
    with pytest.raises(ValueError, match="not valid JSON"):
        read_resume_index(directory, None)


def test_the_card_records_a_hash_or_nothing():
    from baselines.rl.cards import AgentCard

    card = AgentCard(algo="ppo", env={}, policy_kwargs={})
    assert resume.resume_sha256(card) is None
    card = AgentCard(algo="ppo", env={}, policy_kwargs={}, extra={"resume_state": "0" * 64})
    assert resume.resume_sha256(card) == "0" * 64
    card = AgentCard(algo="ppo", env={}, policy_kwargs={}, extra={"resume_state": "../x"})
    with pytest.raises(PartialSaveError, match="not a SHA-256"):
        resume.resume_sha256(card)


# -- the checks one by one (no model) --------------------------------------------------------------
def test_values_are_checked_against_a_template():
    like = resume._like
    template = {"a": 1.0, "b": (0.9, 0.99), "c": None, "d": False, "e": "x", "f": [3]}
    value = {"a": 2, "b": [0.5, 0.6], "c": None, "d": True, "e": "y", "f": [4]}
    out = like(template, value, "g")
    assert out == {"a": 2.0, "b": (0.5, 0.6), "c": None, "d": True, "e": "y", "f": [4]}
    assert isinstance(out["a"], float) and isinstance(out["b"], tuple)
    assert isinstance(out["f"], list) and isinstance(out["f"][0], int)
    for bad, message in (
        ({**value, "a": "2"}, r"g\['a'\] must be a number, got '2'"),
        ({**value, "a": True}, r"g\['a'\] must be a number, got True"),
        ({**value, "a": float("inf")}, r"g\['a'\] must be finite, got inf"),
        ({**value, "b": [0.5]}, r"g\['b'\] must be a list of 2, got \[0.5\]"),
        ({**value, "b": (0.5, 0.6)}, r"g\['b'\] must be a list of 2"),
        ({**value, "b": [0.5, "x"]}, r"g\['b'\]\[1\] must be a number"),
        ({**value, "c": 0}, r"g\['c'\] must be null, got 0"),
        ({**value, "d": 0}, r"g\['d'\] must be true or false, got 0"),
        ({**value, "e": 1}, r"g\['e'\] must be a string, got 1"),
        ({k: v for k, v in value.items() if k != "f"}, r"g must have the keys \['a', 'b'"),
        ([], "g must have the keys"),
    ):
        with pytest.raises(ValueError, match=message):
            like(template, bad, "g")
    with pytest.raises(ValueError, match="g: cannot check a set"):
        like({1}, {1}, "g")


def test_generator_states_are_checked():
    python = random.Random(5).getstate()
    as_json = json.loads(json.dumps(python))
    assert resume._python_rng(as_json) == python
    numpy = np.random.RandomState(5).get_state()
    state = [numpy[0], numpy[1].tolist(), *numpy[2:]]
    restored = resume._numpy_rng(json.loads(json.dumps(state)))
    assert restored[0] == "MT19937" and restored[1].dtype == np.uint32
    np.testing.assert_array_equal(restored[1], numpy[1])
    assert restored[2:] == tuple(numpy[2:])
    for k, bad in ((2, 624), (3, 1)):
        ok = list(state)
        ok[k] = bad
        resume._numpy_rng(ok)  # the edges of the valid range
    pcg = np.random.default_rng(1).bit_generator.state
    assert resume._generator_state(pcg, "g") is pcg
    with pytest.raises(ValueError, match="resume state: g is not a PCG64 state"):
        resume._generator_state({"bit_generator": "PCG64"}, "g")
    for plain, message in (
        ({"k": 0}, None),
        ({"k": 5}, None),
        ({"k": -1}, "resume state: k must be an integer >= 0, got -1"),
        ({}, "resume state: k must be an integer >= 0, got None"),
    ):
        if message is None:
            assert resume._count(plain, "k") == plain["k"]
        else:
            with pytest.raises(ValueError, match=message):
                resume._count(plain, "k")
    assert resume._ep_infos([{"r": 1.0, "l": 2.0, "t": 3.0}]) == [{"r": 1.0, "l": 2.0, "t": 3.0}]
    assert resume._ep_infos([]) == []
    for bad in ([{"r": 1.0, "l": 2.0, "t": float("nan")}], [{"r": 1, "l": 2.0, "t": 3.0}], [3]):
        with pytest.raises(ValueError, match="ep_info_buffer"):
            resume._ep_infos(bad)


def test_arrays_are_checked_against_a_template():
    template = {"a": np.zeros(3), "b": np.zeros((2, 2), np.int32)}
    arrays = {"a": np.ones(3), "b": np.ones((2, 2), np.int32)}
    assert resume._checked_arrays(arrays, template, "s") is arrays
    for bad, message in (
        ({**arrays, "a": np.ones(4)}, r"s: a is float64\[4\], expected float64\[3\]"),
        ({**arrays, "a": np.ones(3, np.float32)}, r"s: a is float32\[3\], expected float64\[3\]"),
        ({**arrays, "a": np.array([1.0, np.nan, 1.0])}, "s: a holds NaN or infinite values"),
        ({"a": arrays["a"]}, r"s holds \['a'\], expected \['a', 'b'\]"),
    ):
        with pytest.raises(ValueError, match=message):
            resume._checked_arrays(bad, template, "s")


def test_an_optimizer_state_is_checked_against_the_fresh_optimizer():
    params = [torch.nn.Parameter(torch.zeros(2, 3)), torch.nn.Parameter(torch.zeros(4))]
    optimizer = torch.optim.Adam(params, lr=0.1)
    sum(p.sum() for p in params).backward()
    optimizer.step()
    tensors, plain = resume._split_optimizer("o", optimizer.state_dict())
    assert sorted(tensors) == sorted(
        f"o.{i}.{k}" for i in (0, 1) for k in ("exp_avg", "exp_avg_sq", "step")
    )
    plain = json.loads(json.dumps(plain))
    fresh = torch.optim.Adam(
        [torch.nn.Parameter(torch.zeros(2, 3)), torch.nn.Parameter(torch.zeros(4))], lr=0.1
    )
    state, specs = resume._optimizer_state("o", fresh, plain)
    assert specs["optim.o.0.exp_avg"].shape == (2, 3) and specs["optim.o.1.exp_avg_sq"].shape == (
        4,
    )
    assert specs["optim.o.0.step"].shape == () and specs["optim.o.0.step"].dtype == "F32"
    assert state["param_groups"][0]["betas"] == (0.9, 0.999) and sorted(state["state"]) == [0, 1]
    empty = {"param_groups": plain["param_groups"], "state": {}}
    assert resume._optimizer_state("o", fresh, empty)[1] == {}  # not yet stepped: no state
