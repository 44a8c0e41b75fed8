"""Agent cards: how a learned agent was made, as plain data (JSON), and the shipped agents'
manifest. No RL library is imported here.

An agent directory (`agents/<name>/` for the shipped ones, `runs/<run>/` for a training run)
in the safe format ([`FORMAT`][baselines.rl.cards.FORMAT]) holds

* `agent.json`: the [`AgentCard`][baselines.rl.cards.AgentCard]: algorithm, policy
  architecture, observation normalization settings, the env options of training (scenario,
  decision period, reward), residual settings, seed, budget, command line, wall time,
  throughput, whether the run was interrupted, and the SHA-256 of the weights file;
* `weights.safetensors`: the policy's tensors, the observation normalization statistics and
  the observation bounds ([`baselines.rl.checkpoint`][baselines.rl.checkpoint]);
* `agent.md`: the card for people.

Nothing in it is code: the policy is rebuilt from the card's architecture and the tensors are
loaded with `safetensors` (no `pickle`). The shipped agents are those of
`agents/manifest.json`, which lists each one's files with their SHA-256, checked at load: a
folder dropped into `agents/` registers nothing.

Every field of a card is type- and range-checked when the card is made or read
([`AgentCard`][baselines.rl.cards.AgentCard]), and the architecture is bounded
([`check_policy_kwargs`][baselines.rl.cards.check_policy_kwargs], the `MAX_*` limits) before
anything is built. A card is read once and its files are verified against their SHA-256 from
the same bytes that are then deserialized ([`read_agent`][baselines.rl.cards.read_agent]).
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from baselines.rl.env_options import EnvOptions
from baselines.rl.residual import ResidualOptions
from baselines.rl.storage import (
    PartialSaveError,
    is_sha256,
    leftover_temporaries,
    read_bytes,
    read_verified,
    sha256_bytes,
    write_atomic,
)
from platoon_env.config import MAX_MAGNITUDE, boolean, from_dict, integer, real

FORMAT = "platoon-agent/1"
"""Format tag of the safe agent directory."""

CARD_FILE = "agent.json"
WEIGHTS_FILE = "weights.safetensors"
README_FILE = "agent.md"
AGENTS_DIR = Path(__file__).resolve().parents[2] / "agents"
"""Where the shipped agents live (`agents/<name>/`)."""
MANIFEST = AGENTS_DIR / "manifest.json"

SB3_ALGORITHMS = ("ppo", "sac", "td3", "recurrent-ppo")
"""SB3's PPO, SAC and TD3 and sb3-contrib's RecurrentPPO."""
TORCHRL_ALGORITHMS = ("torchrl-ippo",)
"""TorchRL's IPPO (`scripts/train_torchrl.py`: a shared actor on each follower's
observation)."""
ALGORITHMS = SB3_ALGORITHMS + TORCHRL_ALGORITHMS
"""The algorithms a card may name."""

MAX_CARD_BYTES = 1 << 20
"""Largest card a load reads (1 MiB; a shipped card has about 4 KiB)."""
MAX_WEIGHTS_BYTES = 256 << 20
"""Largest weights file a load reads (256 MiB; the limits below allow about 70 MB of weights)."""
MAX_HIDDEN_LAYERS = 8
"""Most hidden layers of one network of a card's `net_arch`."""
MAX_UNITS = 1024
"""Most units of a hidden layer."""
MAX_CRITICS = 4
"""Most Q-networks of SAC and TD3 (`n_critics`)."""
MAX_LSTM_LAYERS = 4
"""Most LSTM layers of a recurrent policy (`n_lstm_layers`)."""
MAX_LSTM_UNITS = 1024
"""Most units of an LSTM layer (`lstm_hidden_size`)."""
MAX_PARAMETERS = 1 << 24
"""Most parameters of a card's policy, counted from its architecture before it is built."""
MAX_OBS_DIM = 4096
"""Most observation values per follower."""

ACTIVATIONS = ("Tanh", "ReLU", "ELU", "LeakyReLU", "GELU", "SiLU")
"""The activation functions a card may name (`torch.nn` classes of these names)."""

_NET_KEYS = {
    "ppo": ("pi", "vf"),
    "recurrent-ppo": ("pi", "vf"),
    "sac": ("pi", "qf"),
    "td3": ("pi", "qf"),
}
_FLAGS = ("ortho_init", "use_sde", "squash_output", "share_features_extractor")
POLICY_KWARGS: dict[str, tuple[str, ...]] = {
    "ppo": ("net_arch", "activation_fn", "log_std_init", *_FLAGS),
    "recurrent-ppo": (
        "net_arch",
        "activation_fn",
        "log_std_init",
        *_FLAGS,
        "lstm_hidden_size",
        "n_lstm_layers",
        "shared_lstm",
        "enable_critic_lstm",
    ),
    "sac": (
        "net_arch",
        "activation_fn",
        "log_std_init",
        "use_sde",
        "n_critics",
        "share_features_extractor",
    ),
    "td3": ("net_arch", "activation_fn", "n_critics", "share_features_extractor"),
    "torchrl-ippo": ("net_arch", "activation_fn"),
}
"""The policy keyword arguments a card of each algorithm may hold (JSON values)."""


class UntrustedCheckpointError(ValueError):
    """A checkpoint with pickles inside (SB3-native, RLlib) asked for without
    `trust_checkpoint`."""


class TrustedCheckpointWarning(UserWarning):
    """A checkpoint is being loaded with `trust_checkpoint=True`: its pickles can run code."""


def require_trust(what: str, why: str, trust_checkpoint: bool) -> None:
    """Raise [`UntrustedCheckpointError`][baselines.rl.cards.UntrustedCheckpointError] unless
    `trust_checkpoint` is `True`; warn if it is.

    This is the one trust switch of the project: `trust_checkpoint=True` in Python,
    `--trust-checkpoint` in the scripts."""
    if trust_checkpoint is not True:
        raise UntrustedCheckpointError(
            f"{what}: {why}. Load it only if you trust its source, with "
            "trust_checkpoint=True (--trust-checkpoint in the scripts)"
        )
    warnings.warn(
        f"loading {what} with trust_checkpoint=True: its pickles can run arbitrary code",
        TrustedCheckpointWarning,
        stacklevel=3,
    )


RESIDUAL_BASES = ("mrac", "mrac-no-nn", "mrac-paper", "nominal", "oracle", "zero")
"""Controllers a residual agent may sit on: registry names of model-based controllers (a card
never makes the loader fetch another learned agent)."""


def check_layers(name: str, value: Any) -> list[int]:
    """The hidden layer sizes `value` (a list) if there are at most
    [`MAX_HIDDEN_LAYERS`][baselines.rl.cards.MAX_HIDDEN_LAYERS] of them, each an integer in
    `[1, MAX_UNITS]`; else a `ValueError`/`TypeError` naming `name`."""
    if not isinstance(value, list):
        raise TypeError(f"{name} must be a list of layer sizes, got {value!r}")
    if len(value) > MAX_HIDDEN_LAYERS:
        raise ValueError(f"{name} has {len(value)} layers; at most {MAX_HIDDEN_LAYERS} are allowed")
    return [integer(f"{name}[{k}]", units, 1, MAX_UNITS) for k, units in enumerate(value)]


def net_archcheck_layers(algo: str, net_arch: Any) -> dict[str, list[int]]:
    """The hidden layers of each network of a card's `net_arch` (a list for all of them, or
    a dict by network: `pi`/`vf` for PPO, `pi`/`qf` for SAC and TD3), checked against
    [`MAX_HIDDEN_LAYERS`][baselines.rl.cards.MAX_HIDDEN_LAYERS] and
    [`MAX_UNITS`][baselines.rl.cards.MAX_UNITS]."""
    if algo in TORCHRL_ALGORITHMS:
        return {"pi": check_layers("net_arch", net_arch)}
    keys = _NET_KEYS[algo]
    if isinstance(net_arch, dict):
        if sorted(net_arch) != sorted(keys):
            raise ValueError(
                f"a {algo} net_arch dict has the keys {list(keys)}, got {sorted(net_arch)}"
            )
        return {key: check_layers(f"net_arch[{key!r}]", net_arch[key]) for key in keys}
    layers = check_layers("net_arch", net_arch)
    return dict.fromkeys(keys, layers)


def _mlp(n_in: int, layers: list[int], n_out: int) -> int:
    """Parameters of fully connected layers `n_in -> layers -> n_out` (weights and biases)."""
    sizes = [n_in, *layers, n_out]
    return sum((a + 1) * b for a, b in itertools.pairwise(sizes))


def _lstm(n_in: int, hidden: int, layers: int) -> int:
    """Parameters of a `torch.nn.LSTM` (two bias vectors per layer)."""
    return sum(4 * hidden * ((n_in if k == 0 else hidden) + hidden + 2) for k in range(layers))


def parameter_count(algo: str, policy_kwargs: dict[str, Any], obs_dim: int) -> int:
    """The number of parameters of the policy a card describes, from its architecture alone
    (before anything is built; one action)."""
    nets = net_archcheck_layers(algo, policy_kwargs.get("net_arch", [64, 64]))
    if algo in ("ppo", "recurrent-ppo"):
        features = obs_dim
        count = 1  # log_std (one action)
        if algo == "recurrent-ppo":
            hidden = policy_kwargs.get("lstm_hidden_size", 256)
            layers = policy_kwargs.get("n_lstm_layers", 1)
            count += _lstm(obs_dim, hidden, layers)
            if policy_kwargs.get("enable_critic_lstm", True):
                count += _lstm(obs_dim, hidden, layers)
            elif not policy_kwargs.get("shared_lstm", False):
                count += (obs_dim + 1) * hidden  # the critic's linear layer in place of an LSTM
            features = hidden
        return count + _mlp(features, nets["pi"], 1) + _mlp(features, nets["vf"], 1)
    if algo in ("sac", "td3"):
        critics = policy_kwargs.get("n_critics", 2)
        critic = critics * _mlp(obs_dim + 1, nets["qf"], 1)
        if algo == "sac":  # the mean and log-std heads; one critic and its target
            last = nets["pi"][-1] if nets["pi"] else obs_dim
            return _mlp(obs_dim, nets["pi"], 1) + (last + 1) + 2 * critic
        return 2 * _mlp(obs_dim, nets["pi"], 1) + 2 * critic  # actor, critic and their targets
    return _mlp(obs_dim, nets["pi"], 1) + 1  # torchrl-ippo: the actor and its log-scale


def check_policy_kwargs(algo: str, policy_kwargs: Any) -> dict[str, Any]:
    """`policy_kwargs` of a card of `algo`, if every key is allowed for it
    ([`POLICY_KWARGS`][baselines.rl.cards.POLICY_KWARGS]) and every value has its type and
    range; else a `ValueError` or `TypeError` naming the key. Nothing is built."""
    if not isinstance(policy_kwargs, dict):
        raise TypeError(f"policy_kwargs must be a dict, got {type(policy_kwargs).__name__}")
    allowed = POLICY_KWARGS[algo]
    unknown = sorted(set(policy_kwargs) - set(allowed), key=str)
    if unknown:
        raise ValueError(
            f"a {algo} card may not set policy argument(s) {unknown}; allowed: {list(allowed)}"
        )
    kwargs = dict(policy_kwargs)
    if "net_arch" in kwargs:
        net_archcheck_layers(algo, kwargs["net_arch"])
    if "activation_fn" in kwargs:
        name = kwargs["activation_fn"]
        if not isinstance(name, str) or name not in ACTIVATIONS:
            raise ValueError(f"unknown activation {name!r}; a card may name {list(ACTIVATIONS)}")
    if "log_std_init" in kwargs:
        real("log_std_init", kwargs["log_std_init"], -20.0, 2.0)
    for flag in (*_FLAGS, "shared_lstm", "enable_critic_lstm"):
        if flag in kwargs:
            boolean(flag, kwargs[flag])
    if "n_critics" in kwargs:
        integer("n_critics", kwargs["n_critics"], 1, MAX_CRITICS)
    if "lstm_hidden_size" in kwargs:
        integer("lstm_hidden_size", kwargs["lstm_hidden_size"], 1, MAX_LSTM_UNITS)
    if "n_lstm_layers" in kwargs:
        integer("n_lstm_layers", kwargs["n_lstm_layers"], 1, MAX_LSTM_LAYERS)
    if kwargs.get("shared_lstm", False) and kwargs.get("enable_critic_lstm", True):
        raise ValueError("shared_lstm=true needs enable_critic_lstm=false (one LSTM or two)")
    if kwargs.get("squash_output", False) and not kwargs.get("use_sde", False):
        raise ValueError("squash_output=true needs use_sde=true (SB3 squashes gSDE actions only)")
    return kwargs


def check_obs_dim(algo: str, policy_kwargs: dict[str, Any], obs_dim: Any) -> int:
    """The observation size of a card's policy, if it is within
    [`MAX_OBS_DIM`][baselines.rl.cards.MAX_OBS_DIM] and the policy it makes has at most
    [`MAX_PARAMETERS`][baselines.rl.cards.MAX_PARAMETERS] parameters."""
    obs_dim = integer("observation size", obs_dim, 1, MAX_OBS_DIM)
    count = parameter_count(algo, policy_kwargs, obs_dim)
    if count > MAX_PARAMETERS:
        raise ValueError(
            f"the card's policy would have {count} parameters; at most {MAX_PARAMETERS} are allowed"
        )
    return obs_dim


def _dict(name: str, value: Any) -> dict:
    if not isinstance(value, dict):
        raise TypeError(f"{name} must be a JSON object, got {type(value).__name__}")
    return value


def _residual(value: Any) -> dict[str, Any]:
    residual = _dict("residual", value)
    unknown = sorted(set(residual) - {"base", "u_max"}, key=str)
    if unknown:
        raise ValueError(f"unknown residual key(s) {unknown}; valid keys: ['base', 'u_max']")
    base = residual.get("base", "mrac")
    if not isinstance(base, str) or base not in RESIDUAL_BASES:
        raise ValueError(
            f"a residual agent's base must be a controller of {list(RESIDUAL_BASES)}, got {base!r}"
        )
    if "u_max" in residual:
        real("residual u_max", residual["u_max"], 0.0, MAX_MAGNITUDE, low_open=True)
    return residual


def _files(value: Any) -> dict[str, str]:
    files = _dict("files", value)
    if set(files) != {WEIGHTS_FILE}:
        raise ValueError(
            f"a card's files are {{{WEIGHTS_FILE!r}: <SHA-256>}} (the weights it loads, hashed), "
            f"got {sorted(files, key=str)}"
        )
    if not is_sha256(files[WEIGHTS_FILE]):
        raise ValueError(f"files[{WEIGHTS_FILE!r}] must be a SHA-256 (64 lowercase hex digits)")
    return files


@dataclass(frozen=True)
class AgentCard:
    """How an agent was trained; `agent.json`. Every field is checked when a card is made.

    Attributes
    ----------
    algo : str
        One of [`ALGORITHMS`][baselines.rl.cards.ALGORITHMS].
    env : dict
        The [`EnvOptions`][baselines.rl.env_options.EnvOptions] of training (validated).
        `env["action_repeat"]` is the decision period in control periods (also for residual
        agents, whose env ran at `action_repeat = 1` inside the residual wrapper).
    policy_kwargs : dict
        The policy architecture, as JSON (`net_arch`, `activation_fn` by name,
        `log_std_init`, LSTM sizes for recurrent policies, ...):
        [`check_policy_kwargs`][baselines.rl.cards.check_policy_kwargs].
    residual : dict or None
        [`ResidualOptions`][baselines.rl.residual.ResidualOptions] of a residual agent (its base
        one of [`RESIDUAL_BASES`][baselines.rl.cards.RESIDUAL_BASES]).
    normalize_observations : bool
        Observations were normalized by running statistics (stored with the weights).
    clip_obs, epsilon : float
        `clip((obs - mean) / sqrt(var + epsilon), -clip_obs, clip_obs)`; `clip_obs` in
        `(0, 1e6]`, `epsilon` in `(0, 1]`.
    seed : int
        Training seed (>= 0).
    total_timesteps : int
        Training budget in agent-steps (follower decisions).
    agent_steps : int
        Agent-steps done (less than the budget when interrupted).
    interrupted : bool
        The run was stopped (Ctrl-C, SIGTERM) before its budget; the agent is its state then.
    n_platoons : int
        Platoons trained in parallel.
    hyperparameters : dict
        Algorithm settings.
    command : str
        The command line that trained it.
    wall_time_s : float
        Training wall time [s].
    files : dict
        `{"weights.safetensors": SHA-256}`: the weights the card loads, with their hash (every
        load checks it).
    extra : dict
        Anything else (versions, throughput, final evaluation).
    format : str
        [`FORMAT`][baselines.rl.cards.FORMAT].
    """

    algo: str
    env: dict[str, Any]
    policy_kwargs: dict[str, Any]
    residual: dict[str, Any] | None = None
    normalize_observations: bool = True
    clip_obs: float = 10.0
    epsilon: float = 1e-8
    seed: int = 0
    total_timesteps: int = 0
    agent_steps: int = 0
    interrupted: bool = False
    n_platoons: int = 1
    hyperparameters: dict[str, Any] = field(default_factory=dict)
    command: str = ""
    wall_time_s: float = 0.0
    files: dict[str, str] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)
    format: str = FORMAT

    def __post_init__(self) -> None:
        if self.format != FORMAT:
            raise ValueError(f"agent card format {self.format!r} is not {FORMAT!r}")
        if not isinstance(self.algo, str) or self.algo not in ALGORITHMS:
            raise ValueError(f"unknown algorithm {self.algo!r}; choose one of {list(ALGORITHMS)}")
        EnvOptions.from_dict(_dict("env", self.env))
        check_policy_kwargs(self.algo, self.policy_kwargs)
        if self.residual is not None:
            if self.algo not in ("ppo", "sac", "td3"):
                raise ValueError(f"a {self.algo} agent cannot be residual (ppo, sac, td3 can)")
            _residual(self.residual)
        boolean("normalize_observations", self.normalize_observations)
        real("clip_obs", self.clip_obs, 0.0, 1e6, low_open=True)
        real("epsilon", self.epsilon, 0.0, 1.0, low_open=True)
        integer("seed", self.seed, 0, 2**63 - 1)
        integer("total_timesteps", self.total_timesteps, 0, 10**15)
        integer("agent_steps", self.agent_steps, 0, 10**15)
        boolean("interrupted", self.interrupted)
        integer("n_platoons", self.n_platoons, 1, 10**6)
        _dict("hyperparameters", self.hyperparameters)
        if not isinstance(self.command, str):
            raise TypeError(f"command must be a string, got {type(self.command).__name__}")
        real("wall_time_s", self.wall_time_s, 0.0)
        if self.files:  # a card being made has no files yet; a card read must (from_bytes)
            _files(self.files)
        _dict("extra", self.extra)

    @property
    def env_options(self) -> EnvOptions:
        return EnvOptions.from_dict(self.env)

    @property
    def residual_options(self) -> ResidualOptions | None:
        return None if self.residual is None else from_dict(ResidualOptions, self.residual)

    @property
    def decision_period(self) -> int:
        """Control periods per decision."""
        return self.env_options.action_repeat

    def to_json(self) -> bytes:
        """The card as `agent.json` holds it."""
        data = dataclasses.asdict(self)
        options = self.env_options
        data["decision_period_s"] = options.action_repeat * options.control_period
        return (json.dumps(data, indent=2) + "\n").encode()

    def save(self, directory: str | Path) -> str:
        """Write `agent.json` atomically (a reader sees the old card or the new one); return
        its SHA-256."""
        return write_atomic(Path(directory) / CARD_FILE, self.to_json())

    @classmethod
    def from_bytes(cls, data: bytes, source: str = CARD_FILE) -> AgentCard:
        """A card from the bytes of an `agent.json` (`source` names it in errors); a card
        read must list its weights with their SHA-256."""
        try:
            values = json.loads(data)
        except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as err:
            raise ValueError(f"{source} is not valid JSON: {err}") from None
        if not isinstance(values, dict):
            raise ValueError(f"{source} must hold a JSON object")
        values.pop("decision_period_s", None)
        card = from_dict(cls, values)
        _files(card.files)
        return card

    @classmethod
    def load(cls, directory: str | Path) -> AgentCard:
        """The card of an agent directory (read once, at most
        [`MAX_CARD_BYTES`][baselines.rl.cards.MAX_CARD_BYTES])."""
        path = Path(directory) / CARD_FILE
        return cls.from_bytes(read_bytes(path, MAX_CARD_BYTES), str(path))


@dataclass(frozen=True)
class AgentFiles:
    """An agent directory as read: its card and the bytes of its weights, verified against the
    card's SHA-256 (and the manifest's, for a shipped agent)."""

    directory: Path
    card: AgentCard
    weights: bytes


def missing_agent_error(directory: Path) -> ValueError:
    """The error for a directory without a card: a partial save if an interrupted save left its
    temporary files there, else not an agent."""
    temporaries = leftover_temporaries(directory)
    if temporaries:
        return PartialSaveError(
            f"{directory} has no {CARD_FILE} but the temporary files {temporaries} of an "
            "interrupted save: it is not a complete agent"
        )
    return ValueError(
        f"{directory} holds no agent: an agent is a directory with {CARD_FILE} and "
        f"{WEIGHTS_FILE}, as scripts/train.py writes it"
    )


def read_agent(directory: str | Path, expected: dict[str, str] | None = None) -> AgentFiles:
    """Read an agent directory once: the card, then the weights, verified against the card's
    SHA-256 (and, with `expected`, both files against these SHA-256, as the manifest gives
    them). What is returned are the verified bytes: nothing is read again.

    A directory a save left half-written (weights without a card, weights that do not match the
    card) is a [`PartialSaveError`][baselines.rl.storage.PartialSaveError]."""
    directory = Path(directory)
    card_path = directory / CARD_FILE
    if not card_path.is_file():
        raise missing_agent_error(directory)
    if expected is None:
        card_bytes = read_bytes(card_path, MAX_CARD_BYTES)
    else:
        card_bytes = read_verified(card_path, expected[CARD_FILE], MAX_CARD_BYTES)
    card = AgentCard.from_bytes(card_bytes, str(card_path))
    digest = card.files[WEIGHTS_FILE]
    if expected is not None and digest != expected[WEIGHTS_FILE]:
        raise ValueError(f"{card_path} names other weights than agents/manifest.json")
    weights = read_verified(directory / WEIGHTS_FILE, digest, MAX_WEIGHTS_BYTES)
    return AgentFiles(directory, card, weights)


def is_safe_agent(directory: str | Path) -> bool:
    """Whether `directory` holds an agent in the safe format (a card of
    [`FORMAT`][baselines.rl.cards.FORMAT])."""
    path = Path(directory) / CARD_FILE
    if not path.is_file():
        return False
    try:
        data = json.loads(read_bytes(path, MAX_CARD_BYTES))
    except (ValueError, RecursionError):
        return False
    return isinstance(data, dict) and data.get("format") == FORMAT


def sha256(path: str | Path) -> str:
    """The SHA-256 of a file."""
    return sha256_bytes(read_bytes(path))


def manifest() -> dict[str, dict[str, str]]:
    """`{agent name: {file name: SHA-256}}` of the shipped agents (`agents/manifest.json`),
    each with its card and weights."""
    if not MANIFEST.is_file():
        return {}
    try:
        data = json.loads(read_bytes(MANIFEST, MAX_CARD_BYTES))
    except (ValueError, RecursionError) as err:
        raise ValueError(f"{MANIFEST} is not valid JSON: {err}") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise ValueError(f"{MANIFEST} is not a manifest of {FORMAT!r}")
    agents = _dict("manifest agents", data.get("agents"))
    for name, files in agents.items():
        if not isinstance(files, dict) or sorted(files) != sorted((CARD_FILE, WEIGHTS_FILE)):
            raise ValueError(f"{MANIFEST}: agent {name!r} must list {CARD_FILE} and {WEIGHTS_FILE}")
        if not all(is_sha256(v) for v in files.values()):
            raise ValueError(f"{MANIFEST}: agent {name!r} has a file hash that is not a SHA-256")
    return agents


def shipped_agents() -> list[str]:
    """Names of the shipped agents (those of the manifest)."""
    return sorted(manifest())


def read_shipped(name: str) -> AgentFiles:
    """Shipped agent `name`, its card and weights read once and checked against
    `agents/manifest.json` (a `ValueError` naming the file that differs)."""
    entries = manifest()
    if name not in entries:
        raise ValueError(f"no shipped agent {name!r}; shipped agents are {sorted(entries)}")
    directory = AGENTS_DIR / name
    try:
        return read_agent(directory, entries[name])
    except PartialSaveError as err:
        raise ValueError(
            f"shipped agent {name!r} does not match agents/manifest.json: {err}"
        ) from None


def verify_shipped(name: str) -> Path:
    """The directory of shipped agent `name`, after checking its files against the manifest
    (`ValueError` naming the file that differs). A loader uses
    [`read_shipped`][baselines.rl.cards.read_shipped], which keeps the bytes it checked."""
    return read_shipped(name).directory


def write_manifest(names: list[str]) -> None:
    """Write `agents/manifest.json` for the agents `names` (their card and weights)."""
    agents = {}
    for name in sorted(names):
        directory = AGENTS_DIR / name
        agents[name] = {file: sha256(directory / file) for file in (CARD_FILE, WEIGHTS_FILE)}
    data = {"format": FORMAT, "agents": agents}  # the files the loader reads
    write_atomic(MANIFEST, (json.dumps(data, indent=2) + "\n").encode())
