"""Agent cards and their loader against crafted files: every card field type- and range-checked,
architectures bounded before anything is built, weights checked against the card on their header
(names, dtypes, shapes) before any tensor is made, NaN/inf weights and negative variances refused
at load, files read once and verified from the same bytes (a racing writer never gets its file
loaded), saves atomic with the card last. Fast (no training, no subprocess): the mutation run of
``scripts/mutation.sh`` uses these tests."""

from __future__ import annotations

import dataclasses
import json
import shutil
import threading
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load as load_tensor_bytes
from safetensors.torch import save as save_tensor_bytes

from baselines import make_policy
from baselines.rl import cards, checkpoint, storage, tensors
from baselines.rl.cards import (
    CARD_FILE,
    WEIGHTS_FILE,
    AgentCard,
    check_obs_dim,
    check_policy_kwargs,
    parameter_count,
    read_agent,
)
from baselines.rl.checkpoint import build_policy, load_agent_policy
from baselines.rl.storage import PartialSaveError

SHIPPED = ("ppo-1", "sac-1", "recurrent-ppo-1", "residual-ppo-1")


def _copy(tmp_path: Path, name: str = "ppo-1") -> Path:
    target = tmp_path / name
    shutil.copytree(cards.AGENTS_DIR / name, target)
    return target


def _card(directory: Path) -> dict:
    return json.loads((directory / CARD_FILE).read_text())


def _write_card(directory: Path, card: dict) -> None:
    (directory / CARD_FILE).write_text(json.dumps(card))


def _weights(directory: Path) -> dict[str, torch.Tensor]:
    return load_tensor_bytes((directory / WEIGHTS_FILE).read_bytes())


def _write_weights(directory: Path, weights: dict[str, torch.Tensor]) -> None:
    """New weights with the card's hash updated: only the checks on the content can refuse them."""
    data = save_tensor_bytes(weights)
    (directory / WEIGHTS_FILE).write_bytes(data)
    card = _card(directory)
    card["files"] = {WEIGHTS_FILE: storage.sha256_bytes(data)}
    _write_card(directory, card)


# -- card fields ---------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "path, value, message",
    [
        (("env", "action_repeat"), 0, r"action_repeat must be an integer in \[1,"),
        (("env", "action_repeat"), -3, r"action_repeat must be an integer in \[1,"),
        (("env", "action_repeat"), "5", "action_repeat must be an integer"),
        (("env", "action_repeat"), 2.7, "action_repeat must be an integer"),
        (("env", "action_repeat"), True, "action_repeat must be an integer"),
        (("env", "scenario"), "bogus", "unknown scenario 'bogus'"),
        (("env", "horizon"), float("nan"), "horizon must be finite"),
        (("env", "u_max"), -1.0, r"u_max must be in \(0"),
        (("env", "observation_slots"), -1, r"observation_slots must be an integer in \[0, 512\]"),
        (("env", "n_followers"), 10**6, r"n_followers must be an integer in \[1, 512\]"),
        (("env", "bogus_key"), 1, r"unknown EnvOptions key\(s\) \['bogus_key'\]"),
        (("clip_obs",), -1.0, r"clip_obs must be in \(0, 1e\+06\]"),
        (("clip_obs",), 0.0, r"clip_obs must be in \(0, 1e\+06\]"),
        (("clip_obs",), float("inf"), "clip_obs must be finite"),
        (("clip_obs",), "10", "clip_obs must be a real number"),
        (("epsilon",), 0.0, r"epsilon must be in \(0, 1\]"),
        (("epsilon",), 2.0, r"epsilon must be in \(0, 1\]"),
        (("seed",), -1, r"seed must be an integer in \[0,"),
        (("seed",), 1.0, "seed must be an integer"),
        (("total_timesteps",), -5, r"total_timesteps must be an integer in \[0,"),
        (("agent_steps",), "3", "agent_steps must be an integer"),
        (("n_platoons",), 0, r"n_platoons must be an integer in \[1,"),
        (("n_platoons",), True, "n_platoons must be an integer"),
        (("interrupted",), 0, "interrupted must be True or False"),
        (("normalize_observations",), "yes", "normalize_observations must be True or False"),
        (("wall_time_s",), -1.0, r"wall_time_s must be in \[0, inf\]"),
        (("command",), 3, "command must be a string"),
        (("hyperparameters",), [], "hyperparameters must be a JSON object"),
        (("extra",), "x", "extra must be a JSON object"),
        (("env",), "paper", "env must be a JSON object"),
        (("files",), {}, "a card's files are"),
        (("files",), {WEIGHTS_FILE: "abc"}, "must be a SHA-256"),
        (("files",), {WEIGHTS_FILE: "A" * 64}, "must be a SHA-256"),
        (("files",), {"../../x": "0" * 64}, "a card's files are"),
        (("format",), "platoon-agent/0", "format 'platoon-agent/0' is not"),
        (("algo",), "a2c", "unknown algorithm 'a2c'"),
        (("algo",), None, "unknown algorithm None"),
        (("bogus_field",), 1, r"unknown AgentCard key\(s\) \['bogus_field'\]"),
    ],
)
def test_every_card_field_is_checked_at_load(tmp_path, path, value, message):
    directory = _copy(tmp_path)
    card = _card(directory)
    target = card
    for key in path[:-1]:
        target = target[key]
    target[path[-1]] = value
    _write_card(directory, card)
    with pytest.raises((ValueError, TypeError), match=message):
        make_policy(f"sb3:{directory}")


@pytest.mark.parametrize(
    "residual, message",
    [
        ({"base": "sb3:/somewhere/else", "u_max": 10.0}, "base must be a controller"),
        ({"base": "ppo-1", "u_max": 10.0}, "base must be a controller"),
        ({"base": "mrac", "u_max": 0.0}, r"residual u_max must be in \(0"),
        ({"base": "mrac", "u_max": True}, "residual u_max must be a real number"),
        ({"base": "mrac", "u_max": float("nan")}, "residual u_max must be finite"),
        ({"base": "mrac", "u_max": 10.0, "code": "x"}, r"unknown residual key\(s\) \['code'\]"),
        ("mrac", "residual must be a JSON object"),
    ],
)
def test_residual_settings_are_checked(tmp_path, residual, message):
    directory = _copy(tmp_path, "residual-ppo-1")
    card = _card(directory)
    card["residual"] = residual
    _write_card(directory, card)
    with pytest.raises((ValueError, TypeError), match=message):
        make_policy(f"sb3:{directory}")


def test_a_recurrent_agent_cannot_be_residual(tmp_path):
    directory = _copy(tmp_path, "recurrent-ppo-1")
    card = _card(directory)
    card["residual"] = {"base": "mrac", "u_max": 10.0}
    _write_card(directory, card)
    with pytest.raises(ValueError, match="cannot be residual"):
        make_policy(f"sb3:{directory}")


def test_a_card_that_is_not_json_or_not_an_object(tmp_path):
    directory = _copy(tmp_path)
    (directory / CARD_FILE).write_text("{" * 100_000)  # deep nesting: RecursionError in json
    with pytest.raises(ValueError, match=f"^{directory / CARD_FILE} is not valid JSON"):
        make_policy(f"sb3:{directory}")
    with pytest.raises(ValueError, match=f"^{directory / CARD_FILE} is not valid JSON"):
        AgentCard.load(directory)
    (directory / CARD_FILE).write_text("[1, 2]")
    with pytest.raises(ValueError, match="must hold a JSON object"):
        make_policy(f"sb3:{directory}")
    (directory / CARD_FILE).write_bytes(b"\xff\xfe")
    with pytest.raises(ValueError, match="not valid JSON"):
        make_policy(f"sb3:{directory}")


def test_an_oversized_card_is_not_read(tmp_path):
    directory = _copy(tmp_path)
    card = _card(directory)
    card["extra"] = {"pad": "x" * (cards.MAX_CARD_BYTES + 1)}
    _write_card(directory, card)
    with pytest.raises(ValueError, match="more than the 1048576 allowed"):
        make_policy(f"sb3:{directory}")


# -- architectures -------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"net_arch": [64] * 200_000}, "200000 layers; at most 8"),
        ({"net_arch": {"pi": [64] * 9, "vf": [64]}}, "9 layers; at most 8"),
        ({"net_arch": [10**6]}, r"net_arch\[0\] must be an integer in \[1, 1024\]"),
        ({"net_arch": [0]}, r"net_arch\[0\] must be an integer in \[1, 1024\]"),
        ({"net_arch": [64.0]}, "must be an integer"),
        ({"net_arch": "64"}, "must be a list of layer sizes"),
        ({"net_arch": {"pi": [64]}}, "net_arch dict has the keys"),
        ({"n_lstm_layers": 100_000}, r"n_lstm_layers must be an integer in \[1, 4\]"),
        ({"lstm_hidden_size": 10**6}, r"lstm_hidden_size must be an integer in \[1, 1024\]"),
        ({"activation_fn": "Identity"}, "unknown activation 'Identity'"),
        ({"activation_fn": "Softmax"}, "unknown activation 'Softmax'"),
        ({"activation_fn": "Module"}, "unknown activation 'Module'"),
        ({"activation_fn": ["Tanh"]}, "unknown activation"),
        ({"log_std_init": 1e9}, r"log_std_init must be in \[-20, 2\]"),
        ({"ortho_init": 1}, "ortho_init must be True or False"),
        ({"features_extractor_class": "X"}, "may not set policy argument"),
        ({"optimizer_class": "SGD"}, "may not set policy argument"),
        ({"shared_lstm": True}, "shared_lstm=true needs enable_critic_lstm=false"),
        ({"squash_output": True}, "squash_output=true needs use_sde=true"),
    ],
)
def test_recurrent_architectures_are_bounded_before_anything_is_built(tmp_path, kwargs, message):
    directory = _copy(tmp_path, "recurrent-ppo-1")
    card = _card(directory)
    card["policy_kwargs"].update(kwargs)
    _write_card(directory, card)
    with pytest.raises((ValueError, TypeError), match=message):
        make_policy(f"sb3:{directory}")


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"n_critics": 10**9}, r"n_critics must be an integer in \[1, 4\]"),
        ({"n_critics": 0}, r"n_critics must be an integer in \[1, 4\]"),
        ({"lstm_hidden_size": 64}, "may not set policy argument"),
        ({"net_arch": {"pi": [64], "vf": [64]}}, "net_arch dict has the keys"),
        ({"net_arch": [1024] * 8, "n_critics": 4}, "parameters; at most 16777216"),
    ],
)
def test_off_policy_architectures_are_bounded(tmp_path, kwargs, message):
    directory = _copy(tmp_path, "sac-1")
    card = _card(directory)
    card["policy_kwargs"].update(kwargs)
    _write_card(directory, card)
    with pytest.raises((ValueError, TypeError), match=message):
        make_policy(f"sb3:{directory}")


def test_the_allowed_activations_are_exactly_the_listed_torch_classes():
    assert set(checkpoint.ACTIVATIONS) == set(cards.ACTIVATIONS)
    assert set(cards.ACTIVATIONS) == {"Tanh", "ReLU", "ELU", "LeakyReLU", "GELU", "SiLU"}
    for name, cls in checkpoint.ACTIVATIONS.items():
        assert cls is getattr(torch.nn, name)
    for name in ("Identity", "Sequential", "Module", "Softmax", "Linear"):
        with pytest.raises(ValueError, match="unknown activation"):
            check_policy_kwargs("ppo", {"activation_fn": name})


def test_each_algorithm_takes_its_own_keywords_only():
    for algo, keys in cards.POLICY_KWARGS.items():
        for key in ("n_critics", "lstm_hidden_size", "log_std_init", "ortho_init"):
            if key in keys:
                continue
            with pytest.raises(ValueError, match="may not set policy argument"):
                check_policy_kwargs(algo, {key: 1})
    assert check_policy_kwargs("td3", {"n_critics": 2}) == {"n_critics": 2}
    with pytest.raises(TypeError, match="policy_kwargs must be a dict"):
        check_policy_kwargs("ppo", [])


@pytest.mark.parametrize(
    "algo, kwargs",
    [
        ("ppo", {"net_arch": {"pi": [64, 64], "vf": [32]}}),
        ("ppo", {"net_arch": []}),
        ("ppo", {"net_arch": [16], "share_features_extractor": False}),
        ("recurrent-ppo", {"lstm_hidden_size": 16, "n_lstm_layers": 2}),
        ("recurrent-ppo", {"lstm_hidden_size": 8, "enable_critic_lstm": False}),
        (
            "recurrent-ppo",
            {"lstm_hidden_size": 8, "enable_critic_lstm": False, "shared_lstm": True},
        ),
        ("recurrent-ppo", {"net_arch": {"pi": [8], "vf": [4, 4]}, "lstm_hidden_size": 4}),
        ("recurrent-ppo", {"net_arch": [8]}),  # SB3's default LSTM: one layer of 256
        ("sac", {"net_arch": [32, 16], "n_critics": 3}),
        ("sac", {"net_arch": {"pi": [8], "qf": [4, 4]}}),
        ("sac", {"net_arch": []}),
        ("td3", {"net_arch": [32, 16], "n_critics": 1}),
        ("td3", {"net_arch": {"pi": [8], "qf": [4]}}),
    ],
)
def test_the_parameter_count_of_a_card_is_that_of_the_policy_it_builds(algo, kwargs):
    """The bound is checked on a count from the card alone: it must be the real one."""
    obs_dim = 13
    card = AgentCard(algo=algo, env={}, policy_kwargs=kwargs)
    space = __import__("gymnasium").spaces.Box(-1.0, 1.0, (obs_dim,), np.float32)
    policy = build_policy(card, space, initialize=False)
    built = sum(t.numel() for t in policy.state_dict().values())
    assert parameter_count(algo, kwargs, obs_dim) == built


def test_the_parameter_count_of_a_torchrl_card_is_that_of_its_actor():
    pytest.importorskip("torchrl")
    from baselines.rl.torchrl_agent import make_actor

    for layers in ([64, 64], [], [5]):
        actor = make_actor(7, layers)
        built = sum(t.numel() for t in actor.state_dict().values())
        assert parameter_count("torchrl-ippo", {"net_arch": layers}, 7) == built


def test_observation_sizes_are_bounded():
    assert check_obs_dim("ppo", {}, 19) == 19
    for bad in (0, cards.MAX_OBS_DIM + 1):
        with pytest.raises(ValueError, match="observation size must be an integer"):
            check_obs_dim("ppo", {}, bad)
    limit = cards.MAX_PARAMETERS
    wide = {"net_arch": [1024] * 8}
    assert parameter_count("ppo", wide, 4096) > limit
    with pytest.raises(ValueError, match=f"at most {limit} are allowed"):
        check_obs_dim("ppo", wide, 4096)
    ok = {"net_arch": [1024] * 7}
    assert parameter_count("ppo", ok, 64) <= limit
    check_obs_dim("ppo", ok, 64)


# -- weights -------------------------------------------------------------------------------------
def test_weights_of_another_dtype_are_refused_not_cast(tmp_path):
    directory = _copy(tmp_path)
    weights = _weights(directory)
    name = "policy.action_net.weight"
    weights[name] = weights[name].double()
    _write_weights(directory, weights)
    with pytest.raises(ValueError, match=r"'policy.action_net.weight' is F64\[1, 64\].*F32"):
        make_policy(f"sb3:{directory}")


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda w: w.pop("policy.log_std"), r"lacks the tensors \['policy.log_std'\]"),
        (lambda w: w.update(extra=torch.zeros(1)), r"unexpected tensors \['extra'\]"),
        (lambda w: w.pop("obs_rms.var"), r"lacks the tensors \['obs_rms.var'\]"),
        (
            lambda w: w.update({"policy.value_net.weight": torch.zeros(1, 65)}),
            r"is F32\[1, 65\], the card's architecture needs F32\[1, 64\]",
        ),
        (
            lambda w: w.update({"observation_space.low": torch.zeros(20)}),
            "is F32",
        ),
        (
            lambda w: w.update({"observation_space.low": torch.zeros(19, dtype=torch.float64)}),
            "has no float32 vector",
        ),
        (lambda w: w.pop("observation_space.low"), "has no float32 vector"),
    ],
)
def test_weights_must_match_the_card_tensor_by_tensor(tmp_path, change, message):
    directory = _copy(tmp_path)
    weights = _weights(directory)
    change(weights)
    _write_weights(directory, weights)
    with pytest.raises(ValueError, match=message):
        make_policy(f"sb3:{directory}")


def test_a_huge_observation_size_in_the_weights_is_refused_before_building(tmp_path):
    directory = _copy(tmp_path)
    weights = _weights(directory)
    weights["observation_space.low"] = torch.zeros(10**6)
    _write_weights(directory, weights)
    with pytest.raises(ValueError, match="observation size must be an integer in"):
        make_policy(f"sb3:{directory}")


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_nan_or_infinite_weights_are_refused_at_load(tmp_path, bad):
    directory = _copy(tmp_path)
    weights = _weights(directory)
    weights["policy.mlp_extractor.policy_net.0.weight"][3, 4] = bad
    _write_weights(directory, weights)
    with pytest.raises(ValueError, match="holds NaN or infinite values"):
        make_policy(f"sb3:{directory}")


def test_invalid_statistics_are_refused_at_load(tmp_path):
    directory = _copy(tmp_path)
    weights = _weights(directory)
    weights["obs_rms.var"][0] = -1.0
    _write_weights(directory, weights)
    with pytest.raises(ValueError, match="negative variances"):
        make_policy(f"sb3:{directory}")
    weights["obs_rms.var"][0] = float("nan")
    _write_weights(directory, weights)
    with pytest.raises(ValueError, match="NaN or infinite"):
        make_policy(f"sb3:{directory}")
    weights = _weights(_copy(tmp_path / "b"))
    weights["observation_space.low"][0] = float("nan")
    _write_weights(tmp_path / "b" / "ppo-1", weights)
    with pytest.raises(ValueError, match="holds NaN values"):
        make_policy(f"sb3:{tmp_path / 'b' / 'ppo-1'}")
    weights["observation_space.low"][0] = 1e9  # above its high bound
    _write_weights(tmp_path / "b" / "ppo-1", weights)
    with pytest.raises(ValueError, match="low > high"):
        make_policy(f"sb3:{tmp_path / 'b' / 'ppo-1'}")


def test_infinite_observation_bounds_are_allowed(tmp_path):
    directory = _copy(tmp_path)
    weights = _weights(directory)
    weights["observation_space.low"][:] = -float("inf")
    weights["observation_space.high"][:] = float("inf")
    _write_weights(directory, weights)
    assert make_policy(f"sb3:{directory}").obs_dim == 19


def test_statistics_the_card_does_not_announce_are_refused(tmp_path):
    directory = _copy(tmp_path)
    card = _card(directory)
    card["normalize_observations"] = False
    _write_card(directory, card)
    with pytest.raises(ValueError, match=r"unexpected tensors \['obs_rms.mean', 'obs_rms.var'\]"):
        make_policy(f"sb3:{directory}")


def _header(text: str) -> bytes:
    return len(text).to_bytes(8, "little") + text.encode()


def test_a_weights_file_that_is_not_safetensors(tmp_path):
    directory = _copy(tmp_path)
    for data, message in (
        (b"", "not a safetensors file"),
        (b"\xff" * 8 + b"{}", "too large or cut"),
        (_header("[1,2]"), "must be a JSON object"),
        (_header("{{{"), "not valid JSON"),
        (_header('{"a": {"dtype": "X", "shape": [1]}}'), "no known dtype"),
        (_header('{"a": 3}'), "no known dtype"),
        (_header('{"a": {"dtype": "F32", "shape": [-1]}}'), "no valid shape"),
        (_header('{"a": {"dtype": "F32", "shape": [true]}}'), "no valid shape"),
        (_header('{"a": {"dtype": "F32", "shape": 3}}'), "no valid shape"),
    ):
        with pytest.raises(ValueError, match=message):
            tensors.read_header(data, "w")
    good = (directory / WEIGHTS_FILE).read_bytes()
    spec = tensors.read_header(good, "w")
    with pytest.raises(ValueError, match="not a valid safetensors file"):
        tensors.load_tensors(good[:-4], spec, "w")  # the header says more data than there is


def test_the_loaded_policy_is_the_shipped_one_bitwise():
    files = cards.read_shipped("ppo-1")
    loaded = load_agent_policy(files)
    weights = load_tensor_bytes(files.weights)
    for name, tensor in loaded.policy.state_dict().items():
        assert tensor.equal(weights[f"policy.{name}"]), name
    np.testing.assert_array_equal(loaded.obs_var, weights["obs_rms.var"].numpy())


@pytest.mark.parametrize("name", SHIPPED)
def test_every_kind_of_shipped_agent_loads(name):
    policy = make_policy(name)
    assert policy.card.algo in cards.SB3_ALGORITHMS and policy.obs_dim == 19


# -- hashes: user agents, the manifest, racing writers ---------------------------------------------
def test_a_user_agents_weights_are_checked_against_its_card(tmp_path):
    directory = _copy(tmp_path)
    blob = bytearray((directory / WEIGHTS_FILE).read_bytes())
    blob[-1] ^= 1
    (directory / WEIGHTS_FILE).write_bytes(bytes(blob))
    with pytest.raises(PartialSaveError, match="does not match its SHA-256"):
        make_policy(f"sb3:{directory}")
    with pytest.raises(PartialSaveError, match="does not match its SHA-256"):
        read_agent(directory)


def test_a_card_without_its_weights_hash_is_refused(tmp_path):
    directory = _copy(tmp_path)
    card = _card(directory)
    del card["files"]
    _write_card(directory, card)
    with pytest.raises(ValueError, match="a card's files are"):
        make_policy(f"sb3:{directory}")


def test_a_directory_without_weights_or_card_is_a_clear_error(tmp_path):
    directory = _copy(tmp_path)
    (directory / WEIGHTS_FILE).unlink()
    with pytest.raises(PartialSaveError, match="is missing: the directory is incomplete"):
        make_policy(f"sb3:{directory}")
    other = _copy(tmp_path / "b")
    (other / CARD_FILE).rename(other / f".{CARD_FILE}.x{storage.TEMP_SUFFIX}")
    with pytest.raises(PartialSaveError, match="temporary files"):
        make_policy(f"sb3:{other}")
    with pytest.raises(ValueError, match="holds no agent"):
        make_policy(f"sb3:{tmp_path / 'empty'}")


@pytest.fixture
def agents_dir(tmp_path, monkeypatch):
    """A copy of ppo-1 as the only shipped agent."""
    agents = tmp_path / "agents"
    shutil.copytree(cards.AGENTS_DIR / "ppo-1", agents / "ppo-1")
    monkeypatch.setattr(cards, "AGENTS_DIR", agents)
    monkeypatch.setattr(cards, "MANIFEST", agents / "manifest.json")
    cards.write_manifest(["ppo-1"])
    return agents


def test_a_shipped_agent_is_checked_file_by_file(agents_dir):
    assert cards.read_shipped("ppo-1").card.algo == "ppo"
    card = agents_dir / "ppo-1" / CARD_FILE
    good = card.read_bytes()
    card.write_bytes(good.replace(b'"seed": 1', b'"seed": 2'))
    with pytest.raises(ValueError, match=r"does not match agents/manifest\.json"):
        cards.read_shipped("ppo-1")
    card.write_bytes(good)
    weights = agents_dir / "ppo-1" / WEIGHTS_FILE
    blob = bytearray(weights.read_bytes())
    blob[-1] ^= 1
    weights.write_bytes(bytes(blob))
    with pytest.raises(ValueError, match=r"does not match agents/manifest\.json"):
        cards.read_shipped("ppo-1")


def test_a_shipped_card_must_name_the_manifests_weights(agents_dir):
    data = json.loads(cards.MANIFEST.read_text())
    data["agents"]["ppo-1"][WEIGHTS_FILE] = "0" * 64
    cards.MANIFEST.write_text(json.dumps(data))
    with pytest.raises(ValueError, match=r"names other weights than agents/manifest\.json"):
        cards.read_shipped("ppo-1")


@pytest.mark.parametrize(
    "entry, message",
    [
        ({CARD_FILE: "0" * 64}, "must list agent.json and weights.safetensors"),
        ({CARD_FILE: "0" * 64, WEIGHTS_FILE: "x"}, "not a SHA-256"),
        ([], "must list"),
    ],
)
def test_a_manifest_entry_lists_both_files_with_hashes(agents_dir, entry, message):
    data = json.loads(cards.MANIFEST.read_text())
    data["agents"]["ppo-1"] = entry
    cards.MANIFEST.write_text(json.dumps(data))
    with pytest.raises(ValueError, match=message):
        cards.shipped_agents()


def test_a_manifest_of_another_format_is_refused(agents_dir):
    cards.MANIFEST.write_text(json.dumps({"format": cards.FORMAT, "agents": []}))
    with pytest.raises(TypeError, match=r"^manifest agents must be a JSON object, got list$"):
        cards.manifest()
    cards.MANIFEST.write_text(json.dumps({"format": "x", "agents": {}}))
    with pytest.raises(ValueError, match="is not a manifest"):
        cards.manifest()
    cards.MANIFEST.write_text("{")
    with pytest.raises(ValueError, match="not valid JSON"):
        cards.manifest()


def test_a_racing_writer_never_gets_its_weights_loaded(agents_dir):
    """A writer swaps the shipped weights for others (valid, same shapes) and back while the
    agent is loaded again and again: every load either refuses the file or loads the shipped
    tensors, never the swapped-in ones."""
    path = agents_dir / "ppo-1" / WEIGHTS_FILE
    good = path.read_bytes()
    weights = load_tensor_bytes(good)
    evil = save_tensor_bytes({k: torch.zeros_like(v) for k, v in weights.items()})
    stop = threading.Event()

    def writer() -> None:
        spare = path.with_name("spare")
        while not stop.is_set():
            for data in (evil, good):
                spare.write_bytes(data)
                spare.replace(path)  # atomic: a reader sees one file or the other

    thread = threading.Thread(target=writer)
    thread.start()
    loaded = refused = 0
    try:
        for _ in range(150):
            try:
                policy = load_agent_policy(cards.read_shipped("ppo-1")).policy
            except ValueError as err:
                assert "does not match agents/manifest.json" in str(err)
                refused += 1
                continue
            loaded += 1
            for name, tensor in policy.state_dict().items():
                assert tensor.equal(weights[f"policy.{name}"]), name
    finally:
        stop.set()
        thread.join()
    assert loaded + refused == 150 and refused > 0  # the writer did get in


def test_a_file_is_read_once(tmp_path, monkeypatch):
    """The loader hashes and deserializes the same bytes: no second read of any file."""
    directory = _copy(tmp_path)
    reads: list[str] = []
    original = storage.read_bytes

    def counting(path, max_bytes=storage.MAX_FILE_BYTES):
        reads.append(Path(path).name)
        return original(path, max_bytes)

    monkeypatch.setattr(cards, "read_bytes", counting)
    monkeypatch.setattr(storage, "read_bytes", counting)
    load_agent_policy(directory)
    assert sorted(reads) == [CARD_FILE, WEIGHTS_FILE]


# -- saves ---------------------------------------------------------------------------------------
def test_save_writes_the_card_last_and_atomically(tmp_path, monkeypatch):
    loaded = load_agent_policy(cards.read_shipped("ppo-1"))
    order: list[str] = []
    original = storage.os.replace

    def recording(src, dst):
        src, dst = Path(src), Path(dst)
        assert src.parent == dst.parent  # a rename within the directory: atomic
        assert src.name.startswith(f".{dst.name}.") and src.name.endswith(storage.TEMP_SUFFIX)
        order.append(dst.name)
        original(src, dst)

    monkeypatch.setattr(storage.os, "replace", recording)
    card = dataclasses.replace(loaded.card, files={})
    saved = checkpoint.save_agent(tmp_path, loaded.policy, card, loaded.obs_mean, loaded.obs_var)
    assert order == [WEIGHTS_FILE, CARD_FILE]
    assert saved.files[WEIGHTS_FILE] == storage.sha256_bytes((tmp_path / WEIGHTS_FILE).read_bytes())
    assert AgentCard.load(tmp_path) == saved
    assert not storage.leftover_temporaries(tmp_path)
    again = load_agent_policy(tmp_path)
    for name, tensor in again.policy.state_dict().items():
        assert tensor.equal(loaded.policy.state_dict()[name]), name


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path, monkeypatch):
    target = tmp_path / "f"
    target.write_bytes(b"old")

    def failing(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(storage.os, "replace", failing)
    with pytest.raises(OSError, match="disk full"):
        storage.write_atomic(target, b"new")
    assert target.read_bytes() == b"old" and not storage.leftover_temporaries(tmp_path)


def test_storage_reads_are_bounded_and_verified(tmp_path):
    path = tmp_path / "f"
    path.write_bytes(b"12345")
    assert storage.write_atomic(path, b"abc") == storage.sha256_bytes(b"abc")
    assert storage.read_bytes(path, 3) == b"abc"
    with pytest.raises(ValueError, match="has 3 bytes, more than the 2 allowed"):
        storage.read_bytes(path, 2)
    assert storage.read_verified(path, storage.sha256_bytes(b"abc")) == b"abc"
    with pytest.raises(PartialSaveError, match="does not match its SHA-256"):
        storage.read_verified(path, storage.sha256_bytes(b"abd"))
    with pytest.raises(PartialSaveError, match="is missing"):
        storage.read_verified(tmp_path / "g", "0" * 64)
    assert storage.is_sha256("0123456789abcdef" * 4) and not storage.is_sha256("0" * 63)
    for bad in ("g" * 64, "X" * 64, "A" * 64, "0" * 65, None, 0):
        assert not storage.is_sha256(bad), bad
    with pytest.raises(ValueError, match="has 3 bytes, more than the 2 allowed"):
        storage.read_verified(path, storage.sha256_bytes(b"abc"), 2)
    message = (
        f"{path} does not match its SHA-256 on record: the save that wrote it was "
        "interrupted, or the file was changed afterwards"
    )
    with pytest.raises(PartialSaveError) as caught:
        storage.read_verified(path, "0" * 64)
    assert str(caught.value) == message


def test_a_file_that_grows_is_read_no_further_than_the_bound(tmp_path, monkeypatch):
    """A file whose size says little (a device, a file still being written) is read up to one
    byte past the bound, never to its end."""
    path = tmp_path / "f"
    path.write_bytes(b"x" * 1000)
    requested: list[int | None] = []
    real_open, real_fstat = Path.open, storage.os.fstat

    class Recorder:
        def __init__(self, fh):
            self.fh = fh

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.fh.close()

        def fileno(self):
            return self.fh.fileno()

        def read(self, size=None):
            requested.append(size)
            return self.fh.read(size)

    monkeypatch.setattr(Path, "open", lambda self, *a, **k: Recorder(real_open(self, *a, **k)))
    monkeypatch.setattr(storage.os, "fstat", lambda fd: type("S", (), {"st_size": 0})())
    with pytest.raises(ValueError) as caught:
        storage.read_bytes(path, 10)
    assert str(caught.value) == f"{path} has more than the 10 bytes allowed"
    assert requested == [11]
    monkeypatch.setattr(storage.os, "fstat", real_fstat)
    with pytest.raises(ValueError) as caught:
        storage.read_bytes(path, 10)
    assert str(caught.value) == f"{path} has 1000 bytes, more than the 10 allowed"


def test_the_trust_switch_is_only_true(tmp_path):
    with pytest.raises(cards.UntrustedCheckpointError, match="trust_checkpoint=True"):
        cards.require_trust("x", "it holds pickles", "yes")
    with pytest.raises(cards.UntrustedCheckpointError):
        cards.require_trust("x", "it holds pickles", 1)
    with pytest.warns(cards.TrustedCheckpointWarning, match="arbitrary code"):
        cards.require_trust("x", "it holds pickles", True)


# -- what the mutation run found untested ----------------------------------------------------
def test_a_residual_without_a_base_sits_on_the_mrac(tmp_path):
    directory = _copy(tmp_path, "residual-ppo-1")
    card = _card(directory)
    card["residual"] = {"u_max": 10.0}
    _write_card(directory, card)
    assert AgentCard.load(directory).residual_options.base == "mrac"
    for residual, message in (
        ({"base": "mrac", "u_max": 1e31}, r"residual u_max must be in \(0, 1e\+30\]"),
        ({1: 2, "code": 3}, r"unknown residual key\(s\) \[1, 'code'\]"),
    ):
        with pytest.raises(ValueError, match=message):
            cards._residual(residual)


def test_the_trust_error_and_warning_say_what_to_do():
    with pytest.raises(cards.UntrustedCheckpointError) as caught:
        cards.require_trust("x.zip", "it holds pickles", False)
    assert str(caught.value) == (
        "x.zip: it holds pickles. Load it only if you trust its source, with "
        "trust_checkpoint=True (--trust-checkpoint in the scripts)"
    )

    with pytest.warns(cards.TrustedCheckpointWarning) as record:
        cards.require_trust("x.zip", "it holds pickles", True)
    assert str(record[0].message) == (
        "loading x.zip with trust_checkpoint=True: its pickles can run arbitrary code"
    )


def test_a_partial_directory_names_its_temporary_files(tmp_path):
    (tmp_path / f".agent.json.1{storage.TEMP_SUFFIX}").write_text("{")
    error = cards.missing_agent_error(tmp_path)
    assert isinstance(error, PartialSaveError)
    assert str(error) == (
        f"{tmp_path} has no {CARD_FILE} but the temporary files "
        f"['.agent.json.1{storage.TEMP_SUFFIX}'] of an interrupted save: it is not a complete "
        "agent"
    )
    assert not isinstance(cards.missing_agent_error(tmp_path / "none"), PartialSaveError)


def test_save_agent_writes_the_dtypes_of_the_format(tmp_path):
    from safetensors import safe_open

    loaded = load_agent_policy(cards.read_shipped("ppo-1"))
    policy = loaded.policy
    policy.observation_space = __import__("gymnasium").spaces.Box(
        policy.observation_space.low.astype(np.float64),
        policy.observation_space.high.astype(np.float64),
        dtype=np.float64,
    )
    target = tmp_path / "a" / "b"  # parents made
    card = dataclasses.replace(loaded.card, files={})
    mean, var = loaded.obs_mean.astype(np.float32), loaded.obs_var.astype(np.float32)
    checkpoint.save_agent(target, policy, card, mean, var)
    with safe_open(target / WEIGHTS_FILE, "pt") as fh:
        assert fh.metadata() == {"format": cards.FORMAT, "algo": "ppo"}
        dtypes = {name: fh.get_slice(name).get_dtype() for name in fh.keys()}
    assert dtypes["observation_space.low"] == dtypes["observation_space.high"] == "F32"
    assert dtypes["obs_rms.mean"] == dtypes["obs_rms.var"] == "F64"
    again = load_agent_policy(target)
    np.testing.assert_array_equal(again.obs_mean, mean.astype(np.float64))
    raw = checkpoint.save_agent(tmp_path / "raw", policy, card)  # no statistics
    assert card.normalize_observations and not raw.normalize_observations


def test_the_sb3_names_of_the_algorithms_and_their_keywords():
    from sb3_contrib import RecurrentPPO
    from sb3_contrib.common.recurrent.policies import RecurrentActorCriticPolicy
    from stable_baselines3 import PPO, SAC, TD3
    from stable_baselines3.common.policies import ActorCriticPolicy
    from stable_baselines3.sac.policies import SACPolicy
    from stable_baselines3.td3.policies import TD3Policy

    classes = {"ppo": PPO, "sac": SAC, "td3": TD3, "recurrent-ppo": RecurrentPPO}
    policies = {
        "ppo": ActorCriticPolicy,
        "sac": SACPolicy,
        "td3": TD3Policy,
        "recurrent-ppo": RecurrentActorCriticPolicy,
    }
    for algo in cards.SB3_ALGORITHMS:
        assert checkpoint.algorithm_class(algo) is classes[algo]
        assert checkpoint.policy_class(algo) is policies[algo]
    with pytest.raises(ValueError) as caught:
        checkpoint.algorithm_class("a2c")
    assert str(caught.value) == (
        "unknown algorithm 'a2c'; choose one of ['ppo', 'sac', 'td3', 'recurrent-ppo']"
    )
    with pytest.raises(ValueError, match="no SB3 policy class for algorithm 'torchrl-ippo'"):
        checkpoint.policy_class("torchrl-ippo")
    kwargs = {"net_arch": [8], "activation_fn": torch.nn.ReLU, "n_critics": 2}
    assert checkpoint.policy_kwargs_to_json(kwargs) == {
        "net_arch": [8],
        "activation_fn": "ReLU",
        "n_critics": 2,
    }
    with pytest.raises(ValueError) as caught:
        checkpoint.policy_kwargs_to_json({"optimizer_class": torch.optim.SGD})
    assert str(caught.value) == (
        f"policy argument 'optimizer_class' cannot be saved; savable: {checkpoint.POLICY_KWARGS}"
    )
    assert set(checkpoint.POLICY_KWARGS) == {
        key for algo in cards.SB3_ALGORITHMS for key in cards.POLICY_KWARGS[algo]
    }


def test_verify_shipped_returns_the_checked_directory(agents_dir):
    assert cards.verify_shipped("ppo-1") == agents_dir / "ppo-1"
    with pytest.raises(ValueError, match=r"no shipped agent 'x'; shipped agents are \['ppo-1'\]"):
        cards.verify_shipped("x")


def test_is_safe_agent_reads_only_a_bounded_card_of_the_format(tmp_path):
    assert cards.is_safe_agent(cards.AGENTS_DIR / "ppo-1")
    assert not cards.is_safe_agent(tmp_path / "none")
    directory = _copy(tmp_path)
    card = _card(directory)
    for text in ("{", "[1]", json.dumps({**card, "format": "other"})):
        (directory / CARD_FILE).write_text(text)
        assert not cards.is_safe_agent(directory), text
    card["extra"] = {"pad": "x" * cards.MAX_CARD_BYTES}
    _write_card(directory, card)
    assert not cards.is_safe_agent(directory)  # too large to be read


def test_write_manifest_reproduces_the_shipped_manifest(tmp_path, monkeypatch):
    agents = tmp_path / "agents"
    shutil.copytree(cards.AGENTS_DIR, agents)
    monkeypatch.setattr(cards, "AGENTS_DIR", agents)
    monkeypatch.setattr(cards, "MANIFEST", agents / "manifest.json")
    names = cards.shipped_agents()
    (agents / "manifest.json").unlink()
    assert cards.manifest() == {}
    cards.write_manifest(names)
    shipped = (Path(__file__).resolve().parents[1] / "agents" / "manifest.json").read_bytes()
    assert (agents / "manifest.json").read_bytes() == shipped
    (agents / "manifest.json").write_text(" " * (cards.MAX_CARD_BYTES + 1))
    with pytest.raises(ValueError, match="allowed"):
        cards.manifest()


@pytest.mark.parametrize("name", SHIPPED)
def test_a_card_round_trips_byte_for_byte(name):
    data = (cards.AGENTS_DIR / name / CARD_FILE).read_bytes()
    card = AgentCard.from_bytes(data)
    assert card.to_json() == data
    assert json.loads(card.to_json())["decision_period_s"] == 0.05  # 5 periods of 0.01 s


def test_a_policy_to_load_is_built_without_init_or_optimizer():
    from gymnasium import spaces

    card = AgentCard.from_bytes((cards.AGENTS_DIR / "ppo-1" / CARD_FILE).read_bytes())
    space = spaces.Box(-1.0, 1.0, (19,), np.float32)
    trained = build_policy(card, space)
    assert isinstance(trained.optimizer, torch.optim.Adam) and trained.ortho_init is True
    assert trained.optimizer.param_groups[0]["lr"] == 0.0
    assert trained.action_space == spaces.Box(-1.0, 1.0, (1,), np.float32)
    loaded = build_policy(card, space, initialize=False)
    assert not isinstance(loaded.optimizer, torch.optim.Optimizer) and loaded.ortho_init is False
    recurrent = AgentCard.from_bytes(
        (cards.AGENTS_DIR / "recurrent-ppo-1" / CARD_FILE).read_bytes()
    )
    assert build_policy(recurrent, space, initialize=False).ortho_init is False
    assert not isinstance(load_agent_policy(cards.read_shipped("sac-1")).policy.actor.optimizer,
                          torch.optim.Optimizer)  # fmt: skip
    assert not isinstance(make_policy("ppo-1").policy.optimizer, torch.optim.Optimizer)
    with pytest.raises(ValueError) as caught:
        build_policy(dataclasses.replace(card, algo="torchrl-ippo", policy_kwargs={}), space)
    assert str(caught.value) == (
        "a torchrl-ippo agent is not an SB3 policy (load it with torchrl:<dir>)"
    )


def test_zero_variances_and_equal_bounds_load(tmp_path):
    directory = _copy(tmp_path)
    weights = _weights(directory)
    weights["obs_rms.var"][0] = 0.0  # a constant observation component
    weights["observation_space.low"][1] = weights["observation_space.high"][1]
    _write_weights(directory, weights)
    assert make_policy(f"sb3:{directory}").obs_dim == 19
    tensors.check_positive("x.scale", torch.zeros(0), "s")  # nothing to check
    tensors.check_positive("x.var", torch.zeros(3), "s")
    with pytest.raises(ValueError, match=r"^s: x.scale must be > 0 \(min 0\)$"):
        tensors.check_positive("x.scale", torch.zeros(3), "s")
    with pytest.raises(ValueError, match=r"^s: x.var holds negative variances \(min -1\)$"):
        tensors.check_positive("x.var", -torch.ones(3), "s")


def test_load_errors_name_the_weights_file(tmp_path):
    directory = _copy(tmp_path)
    weights = _weights(directory)
    weights.pop("observation_space.low")
    _write_weights(directory, weights)
    with pytest.raises(ValueError) as caught:
        make_policy(f"sb3:{directory}")
    assert str(caught.value) == (
        f"{directory / WEIGHTS_FILE} has no float32 vector 'observation_space.low'"
    )
    weights = _weights(_copy(tmp_path / "b"))
    weights["policy.log_std"][0] = float("nan")
    _write_weights(tmp_path / "b" / "ppo-1", weights)
    with pytest.raises(ValueError, match=f"^{tmp_path / 'b' / 'ppo-1' / WEIGHTS_FILE}: tensor"):
        make_policy(f"sb3:{tmp_path / 'b' / 'ppo-1'}")


def test_an_agent_without_statistics_loads_without_them(tmp_path):
    directory = _copy(tmp_path)
    weights = _weights(directory)
    del weights["obs_rms.mean"], weights["obs_rms.var"]
    _write_weights(directory, weights)
    card = _card(directory)
    card["normalize_observations"] = False
    _write_card(directory, card)
    loaded = load_agent_policy(directory)
    assert loaded.obs_mean is None and loaded.obs_var is None
    assert loaded.policy.training is False
    assert make_policy(f"sb3:{directory}").normalize(np.full((1, 19), 3.0))[0, 0] == 3.0


def test_header_errors_list_at_most_five_names_and_the_file(tmp_path):
    directory = _copy(tmp_path)
    weights = _weights(directory)
    source = directory / WEIGHTS_FILE
    _write_weights(directory, {**weights, **{f"x{k}": torch.zeros(1) for k in range(7)}})
    with pytest.raises(ValueError) as caught:
        make_policy(f"sb3:{directory}")
    assert str(caught.value) == f"{source} holds unexpected tensors ['x0', 'x1', 'x2', 'x3', 'x4']"
    names = sorted(k for k in weights if k.startswith("policy.mlp"))
    _write_weights(directory, {k: v for k, v in weights.items() if k not in names})
    with pytest.raises(ValueError) as caught:
        make_policy(f"sb3:{directory}")
    assert str(caught.value) == (
        f"{source} lacks the tensors {names[:5]} of the card's architecture"
    )
    weights["obs_rms.var"][0] = -2.0
    _write_weights(directory, weights)
    with pytest.raises(ValueError) as caught:
        make_policy(f"sb3:{directory}")
    assert str(caught.value) == f"{source}: obs_rms.var holds negative variances (min -2)"
    (directory / WEIGHTS_FILE).write_bytes(b"x")
    card = _card(directory)
    card["files"] = {WEIGHTS_FILE: storage.sha256_bytes(b"x")}
    _write_card(directory, card)
    with pytest.raises(ValueError) as caught:
        make_policy(f"sb3:{directory}")
    assert str(caught.value) == (
        f"{source} is not a safetensors file (shorter than its header length)"
    )


def test_the_parameter_bound_is_inclusive():
    exactly = {"net_arch": [683] * 7, "n_critics": 1}  # 2^24 parameters with 4081 inputs
    assert parameter_count("sac", exactly, 4081) == cards.MAX_PARAMETERS
    assert check_obs_dim("sac", exactly, 4081) == 4081
    with pytest.raises(ValueError, match="16779265 parameters; at most 16777216"):
        check_obs_dim("sac", exactly, 4082)
    assert check_obs_dim("ppo", {}, 1) == 1
    with pytest.raises(ValueError) as caught:
        check_policy_kwargs("torchrl-ippo", {"net_arch": [0]})
    assert str(caught.value) == "net_arch[0] must be an integer in [1, 1024], got 0"


def test_card_files_and_sources_in_messages(tmp_path):
    with pytest.raises(ValueError) as caught:
        AgentCard(algo="ppo", env={}, policy_kwargs={}, files={1: "0" * 64, "a": "0" * 64})
    assert str(caught.value).endswith("got [1, 'a']")
    with pytest.raises(TypeError, match=r"^files must be a JSON object, got list$"):
        AgentCard(algo="ppo", env={}, policy_kwargs={}, files=[1])
    with pytest.raises(ValueError, match=r"^x\.json is not valid JSON"):
        AgentCard.from_bytes(b"[", "x.json")
    data = json.loads((cards.AGENTS_DIR / "ppo-1" / CARD_FILE).read_bytes())
    del data["decision_period_s"]  # written for people, not required
    assert AgentCard.from_bytes(json.dumps(data).encode()).seed == 1
    directory = _copy(tmp_path)
    (directory / CARD_FILE).write_text("{")
    with pytest.raises(ValueError, match=f"^{directory / CARD_FILE} is not valid JSON"):
        read_agent(directory)
    with pytest.raises(ValueError) as caught:
        read_agent(tmp_path / "none")
    assert str(caught.value).startswith(f"{tmp_path / 'none'} holds no agent")


def test_read_agent_bounds_both_files(tmp_path):
    directory = _copy(tmp_path)
    card = _card(directory)
    card["extra"] = {"pad": "x" * cards.MAX_CARD_BYTES}
    _write_card(directory, card)
    with pytest.raises(ValueError, match="more than the 1048576 allowed"):
        read_agent(directory)
    digest = storage.sha256_bytes((directory / CARD_FILE).read_bytes())
    with pytest.raises(ValueError, match="more than the 1048576 allowed"):
        read_agent(directory, {CARD_FILE: digest, WEIGHTS_FILE: "0" * 64})
    other = _copy(tmp_path / "b")
    with (other / WEIGHTS_FILE).open("r+b") as fh:
        fh.truncate(cards.MAX_WEIGHTS_BYTES + 1)  # sparse: nothing of it is read
    with pytest.raises(ValueError, match=f"more than the {cards.MAX_WEIGHTS_BYTES} allowed"):
        read_agent(other)


def test_header_lengths_at_their_edges():
    with pytest.raises(ValueError, match="the safetensors header is not valid JSON"):
        tensors.read_header(bytes(8), "w")  # a header of 0 bytes
    with pytest.raises(ValueError, match="shorter than its header length"):
        tensors.read_header(bytes(7), "w")
    with pytest.raises(ValueError, match="too large or cut"):
        tensors.read_header((20).to_bytes(8, "little") + b"{}" + bytes(10), "w")
    header = json.dumps({"a": {"dtype": "F32", "shape": [0, 2], "data_offsets": [0, 0]}})
    data = len(header).to_bytes(8, "little") + header.encode()
    assert tensors.read_header(data, "w") == {"a": tensors.TensorSpec("F32", (0, 2))}


@pytest.mark.parametrize(
    "field, good, bad",
    [
        ("seed", 2**63 - 1, 2**63),
        ("total_timesteps", 10**15, 10**15 + 1),
        ("agent_steps", 10**15, 10**15 + 1),
        ("agent_steps", 0, -1),
        ("n_platoons", 10**6, 10**6 + 1),
        ("clip_obs", 1e6, 1.0000001e6),
        ("epsilon", 1.0, 1.0000001),
    ],
)
def test_card_numbers_at_the_edges_of_their_ranges(field, good, bad):
    base = {"algo": "ppo", "env": {}, "policy_kwargs": {}}
    assert getattr(AgentCard(**base, **{field: good}), field) == good
    with pytest.raises(ValueError, match=f"^{field} must be"):
        AgentCard(**base, **{field: bad})


def test_policy_keyword_types_and_combinations():
    for flag in ("shared_lstm", "enable_critic_lstm"):
        with pytest.raises(TypeError, match=f"^{flag} must be True or False"):
            check_policy_kwargs("recurrent-ppo", {flag: 1})
    assert check_policy_kwargs("ppo", {"squash_output": True, "use_sde": True})
    with pytest.raises(ValueError) as caught:
        check_policy_kwargs("ppo", {"squash_output": True})
    assert str(caught.value) == (
        "squash_output=true needs use_sde=true (SB3 squashes gSDE actions only)"
    )
    with pytest.raises(ValueError) as caught:
        check_policy_kwargs("recurrent-ppo", {"shared_lstm": True})
    assert str(caught.value) == (
        "shared_lstm=true needs enable_critic_lstm=false (one LSTM or two)"
    )
    with pytest.raises(ValueError, match=r"policy argument\(s\) \[1, 'x'\]"):
        check_policy_kwargs("ppo", {1: 2, "x": 3})
    with pytest.raises(TypeError, match=r"^policy_kwargs must be a dict, got list$"):
        check_policy_kwargs("ppo", [])
    with pytest.raises(TypeError, match=r"^command must be a string, got int$"):
        AgentCard(algo="ppo", env={}, policy_kwargs={}, command=3)
    with pytest.raises(ValueError) as caught:
        check_policy_kwargs("ppo", {"net_arch": {"pi": [0], "vf": [1]}})
    assert str(caught.value) == "net_arch['pi'][0] must be an integer in [1, 1024], got 0"
    for algo in ("sac", "td3", "ppo"):  # the feed-forward agents may be residual
        card = AgentCard(algo=algo, env={}, policy_kwargs={}, residual={"base": "mrac"})
        assert card.residual_options.base == "mrac"


def test_tensor_specs_and_header_sources():
    state = {"a": torch.zeros(2, 3), "b": torch.zeros(1, dtype=torch.float64)}
    assert tensors.spec_dict(state) == {
        "a": tensors.TensorSpec("F32", (2, 3)),
        "b": tensors.TensorSpec("F64", (1,)),
    }
    assert set(tensors.spec_dict(state, "p.")) == {"p.a", "p.b"}
    with pytest.raises(ValueError, match=r"^w\.safetensors is not a safetensors file"):
        tensors.load_tensors(b"", {}, "w.safetensors")
