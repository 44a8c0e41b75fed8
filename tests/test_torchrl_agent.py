"""TorchRL agents in the safe format: saved as a card and safetensors, rebuilt from the card's
allowlisted architecture, checked on the header before any tensor is made; a pickle beside them
(the first release's ``model.pt``) is never opened."""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torchrl", reason="the torchrl extra is not installed")
import torch
from safetensors.torch import load as load_tensor_bytes
from safetensors.torch import save as save_tensor_bytes

from baselines import make_policy
from baselines.rl import storage
from baselines.rl.cards import CARD_FILE, WEIGHTS_FILE, AgentCard
from baselines.rl.env_options import EnvOptions
from baselines.rl.torchrl_agent import (
    ALGO,
    TorchRLPolicy,
    load_torchrl_agent,
    make_actor,
    save_torchrl_agent,
)

OBS_DIM, FOLLOWERS = 14, 6


class _Payload:
    def __init__(self, code: str):
        self.code = code

    def __reduce__(self):
        return (exec, (self.code,))


def _saved(tmp_path: Path, normalize: bool = True) -> tuple[Path, TorchRLPolicy]:
    torch.manual_seed(0)
    actor = make_actor(OBS_DIM, [16, 16], init_std=0.5)
    loc = torch.randn(FOLLOWERS, OBS_DIM) if normalize else None
    scale = torch.rand(FOLLOWERS, OBS_DIM) + 0.5 if normalize else None
    card = AgentCard(
        algo=ALGO,
        env=EnvOptions(action_repeat=5).to_dict(),
        policy_kwargs={"net_arch": [16, 16], "activation_fn": "Tanh"},
        clip_obs=5.0,
    )
    directory = tmp_path / "agent"
    save_torchrl_agent(directory, actor, card, loc, scale)
    return directory, TorchRLPolicy(actor, loc, scale, 5, 5.0)


def test_a_saved_torchrl_agent_acts_as_the_trained_one(tmp_path):
    directory, original = _saved(tmp_path)
    loaded = make_policy(f"torchrl:{directory}")
    obs = np.random.default_rng(1).normal(size=(3, FOLLOWERS, OBS_DIM)).astype(np.float32)
    for _ in range(7):  # decisions held over the decision period of the card
        np.testing.assert_array_equal(loaded.act(obs), original.act(obs))
    assert loaded.decision_period == 5 and loaded.clip == 5.0
    raw, _ = _saved(tmp_path / "raw", normalize=False)
    assert load_torchrl_agent(raw).loc is None


def test_a_pickle_beside_a_torchrl_agent_is_never_opened(tmp_path):
    directory, _ = _saved(tmp_path)
    marker = tmp_path / "marker"
    payload = _Payload(f"open({str(marker)!r}, 'w').write('ran')")
    (directory / "model.pt").write_bytes(pickle.dumps(payload))
    torch.save({"actor": payload}, directory / "other.pt")
    make_policy(f"torchrl:{directory}")
    assert not marker.exists()


def _rewrite(directory: Path, weights=None, **card_changes) -> None:
    card = json.loads((directory / CARD_FILE).read_text())
    if weights is not None:
        data = save_tensor_bytes(weights)
        (directory / WEIGHTS_FILE).write_bytes(data)
        card["files"] = {WEIGHTS_FILE: storage.sha256_bytes(data)}
    card.update(card_changes)
    (directory / CARD_FILE).write_text(json.dumps(card))


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda w: w["obs_norm.scale"].__setitem__((0, 0), 0.0), "obs_norm.scale must be > 0"),
        (lambda w: w["obs_norm.scale"].__setitem__((0, 0), -1.0), "obs_norm.scale must be > 0"),
        (lambda w: w["obs_norm.loc"].__setitem__((0, 0), float("nan")), "NaN or infinite"),
        (lambda w: w.update({"obs_norm.loc": torch.zeros(FOLLOWERS, OBS_DIM + 1)}), "is F32"),
        (lambda w: w.update({"obs_norm.loc": torch.zeros(600, OBS_DIM)}), "obs_norm.loc must be"),
        (lambda w: w.pop("obs_norm.scale"), r"lacks the tensors \['obs_norm.scale'\]"),
        (lambda w: w.update(x=torch.zeros(1)), r"unexpected tensors \['x'\]"),
        (lambda w: w.pop("actor.module.0.module.0.0.weight"), "has no first layer"),
        (
            lambda w: w.update({"actor.module.0.module.0.0.weight": torch.zeros(16, 10**5)}),
            "observation size must be an integer",
        ),
    ],
)
def test_torchrl_weights_must_match_the_card(tmp_path, change, message):
    directory, _ = _saved(tmp_path)
    weights = load_tensor_bytes((directory / WEIGHTS_FILE).read_bytes())
    change(weights)
    _rewrite(directory, weights)
    with pytest.raises(ValueError, match=message):
        make_policy(f"torchrl:{directory}")


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"net_arch": [16] * 100}, "at most 8 are allowed"),
        ({"net_arch": [16, 16], "activation_fn": "Identity"}, "unknown activation"),
        ({"net_arch": [16, 16], "log_std_init": 0.0}, "may not set policy argument"),
        ({"net_arch": [16, 32]}, r"is F32\[16, 16\], the card's architecture needs"),
    ],
)
def test_torchrl_cards_are_bounded_and_allowlisted(tmp_path, kwargs, message):
    directory, _ = _saved(tmp_path)
    _rewrite(directory, policy_kwargs=kwargs)
    with pytest.raises(ValueError, match=message):
        make_policy(f"torchrl:{directory}")


def test_an_agent_of_another_library_is_named_by_its_prefix(tmp_path):
    directory, _ = _saved(tmp_path)
    with pytest.raises(ValueError, match=f"is a torchrl-ippo agent.*torchrl:{directory}"):
        make_policy(f"sb3:{directory}")
    root = Path(__file__).resolve().parents[1]
    with pytest.raises(ValueError, match="not a TorchRL one"):
        make_policy(f"torchrl:{root / 'agents' / 'ppo-1'}")
    with pytest.raises(ValueError, match="named 'torchrl:<run directory>'"):
        make_policy("torchrl:")


def test_the_critic_and_the_actor_are_the_cards_networks():
    from baselines.rl.torchrl_agent import make_critic

    critic = make_critic(OBS_DIM, [8, 4], activation="ReLU")
    shapes = {k: tuple(v.shape) for k, v in critic.state_dict().items()}
    assert shapes == {
        "module.0.weight": (8, OBS_DIM),
        "module.0.bias": (8,),
        "module.2.weight": (4, 8),
        "module.2.bias": (4,),
        "module.4.weight": (1, 4),
        "module.4.bias": (1,),
    }
    assert isinstance(critic.module[1], torch.nn.ReLU)
    assert critic.out_keys == [("follower", "state_value")]
    assert critic.in_keys == [("follower", "observation")]
    assert isinstance(make_critic(OBS_DIM, [8]).module[1], torch.nn.Tanh)
    actor = make_actor(OBS_DIM, [8], activation="ELU")
    assert isinstance(actor.module[0].module[0][1], torch.nn.ELU)  # MLP: Linear, ELU, Linear
    with pytest.raises(ValueError, match=r"unknown activation 'Identity'; a card may name \["):
        make_critic(OBS_DIM, [8], activation="Identity")
    td = __import__("tensordict").TensorDict(
        {("follower", "observation"): torch.zeros(2, FOLLOWERS, OBS_DIM)}, batch_size=[2]
    )
    scale = make_actor(OBS_DIM, [8], init_std=0.25).module[0](td)["follower", "scale"]
    assert torch.allclose(scale, torch.full_like(scale, 0.25))


def test_a_reset_starts_the_decision_period_afresh(tmp_path):
    directory, _ = _saved(tmp_path)
    policy = load_torchrl_agent(directory)
    rng = np.random.default_rng(3)
    first, second = (rng.normal(size=(2, FOLLOWERS, OBS_DIM)).astype(np.float32) for _ in "ab")
    held = policy.act(first)
    np.testing.assert_array_equal(policy.act(second), held)  # held within the period
    policy.reset_platoons(None)
    fresh = policy.act(second)
    assert not np.array_equal(fresh, held)
    np.testing.assert_array_equal(fresh, policy.decide(second))
    for _ in range(4):  # the rest of the decision period of 5: held
        np.testing.assert_array_equal(policy.act(first), fresh)
    np.testing.assert_array_equal(policy.act(first), policy.decide(first))


def test_observations_are_normalized_and_clipped_as_in_training(tmp_path):
    """The policy's actions are the actor's on ``clip((obs - loc) / scale)``, computed here
    without the policy."""
    from tensordict import TensorDict
    from torchrl.envs import ExplorationType, set_exploration_type

    directory, _ = _saved(tmp_path)
    policy = load_torchrl_agent(directory)
    obs = np.random.default_rng(4).normal(scale=20.0, size=(3, FOLLOWERS - 2, OBS_DIM))
    x = torch.as_tensor(obs, dtype=torch.float32)  # float64 in: float32 to the actor
    n = FOLLOWERS - 2  # fewer followers than in training: their own statistics
    x = ((x - policy.loc[:n]) / policy.scale[:n]).clamp(-5.0, 5.0)
    assert (x == 5.0).any() and (x == -5.0).any()
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        td = policy.actor(TensorDict({("follower", "observation"): x}, batch_size=[3]))
    expected = td["follower", "action"].clamp(-1.0, 1.0).numpy()
    np.testing.assert_array_equal(policy.decide(obs), expected)
    assert (np.abs(expected) <= 1.0).all()


def test_save_torchrl_agent_writes_float32_statistics_and_its_format(tmp_path):
    from safetensors import safe_open

    actor = make_actor(OBS_DIM, [4])
    card = AgentCard(algo=ALGO, env={}, policy_kwargs={"net_arch": [4]})
    loc = torch.zeros(FOLLOWERS, OBS_DIM, dtype=torch.float64)
    target = tmp_path / "a" / "b"
    saved = save_torchrl_agent(target, actor, card, loc, loc + 2.0)
    with safe_open(target / WEIGHTS_FILE, "pt") as fh:
        assert fh.metadata() == {"format": "platoon-agent/1", "algo": ALGO}
        assert fh.get_slice("obs_norm.scale").get_dtype() == "F32"
    assert saved.normalize_observations and saved.files[WEIGHTS_FILE]
    policy = load_torchrl_agent(target)
    assert policy.scale.dtype == torch.float32 and float(policy.scale[0, 0]) == 2.0
    assert policy.clip == card.clip_obs and policy.decision_period == 1
    unnormalized = save_torchrl_agent(tmp_path / "c", actor, card)
    assert not unnormalized.normalize_observations
    assert load_torchrl_agent(tmp_path / "c").clip == float("inf")


def test_actions_are_clipped_to_the_action_bounds(tmp_path):
    obs = np.zeros((2, 3, 7), np.float32)
    for bias, bound in ((10.0, 1.0), (-10.0, -1.0)):
        actor = make_actor(7, [4])
        with torch.no_grad():
            actor.module[0].module[0][-1].bias.fill_(bias)
        np.testing.assert_array_equal(TorchRLPolicy(actor, None, None, 1).decide(obs), bound)


def test_a_card_without_architecture_gets_the_defaults(tmp_path):
    from baselines.rl.cards import read_agent

    actor = make_actor(OBS_DIM, [64, 64])  # the defaults: two layers of 64, tanh
    card = AgentCard(algo=ALGO, env={}, policy_kwargs={})
    save_torchrl_agent(tmp_path / "a", actor, card)
    policy = load_torchrl_agent(read_agent(tmp_path / "a"))  # verified files are taken as such
    assert isinstance(policy.actor.module[0].module[0][1], torch.nn.Tanh)
    obs = np.random.default_rng(0).normal(size=(1, 2, OBS_DIM)).astype(np.float32)
    np.testing.assert_array_equal(
        policy.decide(obs), TorchRLPolicy(actor, None, None, 1).decide(obs)
    )
    save_torchrl_agent(tmp_path / "a", actor, card)  # over an existing agent
    default = make_actor(OBS_DIM, [8])
    td = __import__("tensordict").TensorDict(
        {("follower", "observation"): torch.zeros(1, 2, OBS_DIM)}, batch_size=[1]
    )
    assert torch.allclose(default.module[0](td)["follower", "scale"], torch.ones(1, 2, 1))
    sampled = default(td)  # training samples actions and needs their log-probabilities
    assert ("follower", "action_log_prob") in sampled.keys(include_nested=True)


@pytest.mark.parametrize("followers", [1, 512])
def test_statistics_of_one_to_the_most_followers_load(tmp_path, followers):
    actor = make_actor(OBS_DIM, [4])
    card = AgentCard(algo=ALGO, env={}, policy_kwargs={"net_arch": [4]})
    loc = torch.zeros(followers, OBS_DIM)
    save_torchrl_agent(tmp_path / "a", actor, card, loc, loc + 1.0)
    assert load_torchrl_agent(tmp_path / "a").loc.shape == (followers, OBS_DIM)


@pytest.mark.parametrize(
    "change",
    [
        lambda w: w.update({"obs_norm.loc": torch.zeros(OBS_DIM)}),
        lambda w: w.pop("obs_norm.loc"),
        lambda w: w.update({"obs_norm.loc": torch.zeros(513, OBS_DIM)}),
        lambda w: w.update({"obs_norm.loc": torch.zeros(0, OBS_DIM)}),
    ],
)
def test_statistics_must_be_per_follower(tmp_path, change):
    directory, _ = _saved(tmp_path)
    weights = load_tensor_bytes((directory / WEIGHTS_FILE).read_bytes())
    change(weights)
    _rewrite(directory, weights)
    source = str(directory / WEIGHTS_FILE)
    with pytest.raises(ValueError) as caught:
        load_torchrl_agent(directory)
    assert str(caught.value) == f"{source}: obs_norm.loc must be (followers, {OBS_DIM}) float32"


def test_errors_name_the_weights_file(tmp_path):
    directory, _ = _saved(tmp_path)
    weights = load_tensor_bytes((directory / WEIGHTS_FILE).read_bytes())
    weights["obs_norm.scale"][0, 0] = 0.0
    _rewrite(directory, weights)
    with pytest.raises(ValueError, match=f"^{directory / WEIGHTS_FILE}: obs_norm.scale must be"):
        load_torchrl_agent(directory)
    weights["obs_norm.scale"][0, 0] = float("nan")
    _rewrite(directory, weights)
    with pytest.raises(ValueError, match=f"^{directory / WEIGHTS_FILE}: tensor 'obs_norm.scale'"):
        load_torchrl_agent(directory)
    (directory / WEIGHTS_FILE).write_bytes(b"xx")
    _rewrite(directory, None)
    card = json.loads((directory / CARD_FILE).read_text())
    card["files"] = {WEIGHTS_FILE: storage.sha256_bytes(b"xx")}
    (directory / CARD_FILE).write_text(json.dumps(card))
    with pytest.raises(ValueError, match=f"^{directory / WEIGHTS_FILE} is not a safetensors"):
        load_torchrl_agent(directory)


def test_decisions_every_decision_period_from_the_first_step(tmp_path):
    actor = make_actor(OBS_DIM, [8], activation="ELU")
    card = AgentCard(
        algo=ALGO,
        env=EnvOptions(action_repeat=4).to_dict(),
        policy_kwargs={"net_arch": [8], "activation_fn": "ELU"},
    )
    save_torchrl_agent(tmp_path / "a", actor, card)
    policy = load_torchrl_agent(tmp_path / "a")
    assert isinstance(policy.actor.module[0].module[0][1], torch.nn.ELU)
    rng = np.random.default_rng(5)
    decided, previous = [], None
    for _ in range(9):
        action = policy.act(rng.normal(size=(1, 2, OBS_DIM)).astype(np.float32))
        decided.append(previous is None or not np.array_equal(action, previous))
        previous = action
    assert decided == [True, False, False, False, True, False, False, False, True]
