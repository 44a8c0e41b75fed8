"""Agent cards: how a learned agent was made, as plain data (JSON), and the shipped agents'
manifest. No RL library is imported here.

An agent directory (``agents/<name>/`` for the shipped ones, ``runs/<run>/`` for a training run)
in the safe format (:data:`FORMAT`) holds

* ``agent.json``: the :class:`AgentCard`: algorithm, policy architecture, observation
  normalization settings, the env options of training (scenario, decision period, reward),
  residual settings, seed, budget, command line, wall time, throughput, whether the run was
  interrupted, and the SHA-256 of the weights file;
* ``weights.safetensors``: the policy's tensors, the observation normalization statistics and
  the observation bounds (:mod:`baselines.rl.checkpoint`);
* ``agent.md``: the card for people.

Nothing in it is code: the policy is rebuilt from the card's architecture and the tensors are
loaded with ``safetensors`` (no ``pickle``). The shipped agents are those of
``agents/manifest.json``, which lists each one's files with their SHA-256, checked at load: a
folder dropped into ``agents/`` registers nothing.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from baselines.rl.env_options import EnvOptions
from baselines.rl.residual import ResidualOptions
from platoon_env.config import from_dict

FORMAT = "platoon-agent/1"
"""Format tag of the safe agent directory."""

CARD_FILE = "agent.json"
WEIGHTS_FILE = "weights.safetensors"
README_FILE = "agent.md"
AGENTS_DIR = Path(__file__).resolve().parents[2] / "agents"
"""Where the shipped agents live (``agents/<name>/``)."""
MANIFEST = AGENTS_DIR / "manifest.json"

ALGORITHMS = ("ppo", "sac", "td3", "recurrent-ppo")
"""The algorithms a card may name (SB3's PPO, SAC, TD3 and sb3-contrib's RecurrentPPO)."""


class UntrustedCheckpointError(ValueError):
    """A checkpoint with pickles inside (SB3-native, RLlib) asked for without
    ``trust_checkpoint``."""


class TrustedCheckpointWarning(UserWarning):
    """A checkpoint is being loaded with ``trust_checkpoint=True``: its pickles can run code."""


def require_trust(what: str, why: str, trust_checkpoint: bool) -> None:
    """Raise :class:`UntrustedCheckpointError` unless ``trust_checkpoint``; warn if it is."""
    if not trust_checkpoint:
        raise UntrustedCheckpointError(
            f"{what}: {why}. Load it only if you trust its source, with "
            "trust_checkpoint=True (--trust-checkpoint in the scripts)"
        )
    warnings.warn(
        f"loading {what} with trust_checkpoint=True: its pickles can run arbitrary code",
        TrustedCheckpointWarning,
        stacklevel=3,
    )


#: Controllers a residual agent may sit on: registry names of model-based controllers (a card
#: never makes the loader fetch another learned agent).
RESIDUAL_BASES = ("mrac", "mrac-no-nn", "mrac-paper", "nominal", "oracle", "zero")


@dataclass(frozen=True)
class AgentCard:
    """How an agent was trained; ``agent.json``.

    Attributes
    ----------
    algo : str
        One of :data:`ALGORITHMS`.
    env : dict
        The :class:`~baselines.rl.env_options.EnvOptions` of training. ``env["action_repeat"]``
        is the decision period in control periods (also for residual agents, whose env ran at
        ``action_repeat = 1`` inside the residual wrapper).
    policy_kwargs : dict
        The policy architecture, as JSON (``net_arch``, ``activation_fn`` by name,
        ``log_std_init``, LSTM sizes for recurrent policies, ...).
    residual : dict or None
        :class:`~baselines.rl.residual.ResidualOptions` of a residual agent.
    normalize_observations : bool
        Observations were normalized by running statistics (stored with the weights).
    clip_obs, epsilon : float
        ``clip((obs - mean) / sqrt(var + epsilon), -clip_obs, clip_obs)``.
    seed : int
        Training seed.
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
        ``{file name: SHA-256}`` of the weights.
    extra : dict
        Anything else (versions, throughput, final evaluation).
    format : str
        :data:`FORMAT`.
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
        if self.algo not in ALGORITHMS:
            raise ValueError(f"unknown algorithm {self.algo!r}; choose one of {list(ALGORITHMS)}")
        self.env_options  # noqa: B018 (validates the env options)
        if self.residual is not None:
            base = self.residual_options.base
            if base not in RESIDUAL_BASES:
                raise ValueError(
                    f"a residual agent's base must be a controller of {list(RESIDUAL_BASES)}, "
                    f"got {base!r}"
                )

    @property
    def env_options(self) -> EnvOptions:
        return EnvOptions.from_dict(self.env)

    @property
    def residual_options(self) -> ResidualOptions | None:
        return None if self.residual is None else from_dict(ResidualOptions, self.residual)

    @property
    def decision_period(self) -> int:
        """Control periods per decision."""
        return int(self.env["action_repeat"])

    def save(self, directory: str | Path) -> None:
        data = dataclasses.asdict(self)
        options = self.env_options
        data["decision_period_s"] = options.action_repeat * options.control_period
        (Path(directory) / CARD_FILE).write_text(json.dumps(data, indent=2) + "\n")

    @classmethod
    def load(cls, directory: str | Path) -> AgentCard:
        path = Path(directory) / CARD_FILE
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as err:
            raise ValueError(f"{path} is not valid JSON: {err}") from None
        if not isinstance(data, dict):
            raise ValueError(f"{path} must hold a JSON object")
        data.pop("decision_period_s", None)
        return from_dict(cls, data)


def is_safe_agent(directory: str | Path) -> bool:
    """Whether ``directory`` holds an agent in the safe format (a card of :data:`FORMAT`)."""
    path = Path(directory) / CARD_FILE
    if not path.is_file():
        return False
    try:
        return json.loads(path.read_text()).get("format") == FORMAT
    except (json.JSONDecodeError, AttributeError):
        return False


def sha256(path: str | Path) -> str:
    digest = hashlib.sha256()
    with Path(path).open("rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def manifest() -> dict[str, dict[str, str]]:
    """``{agent name: {file name: SHA-256}}`` of the shipped agents (``agents/manifest.json``)."""
    if not MANIFEST.is_file():
        return {}
    data = json.loads(MANIFEST.read_text())
    if data.get("format") != FORMAT:
        raise ValueError(f"{MANIFEST} is not a manifest of {FORMAT!r}")
    return data["agents"]


def shipped_agents() -> list[str]:
    """Names of the shipped agents (those of the manifest)."""
    return sorted(manifest())


def verify_shipped(name: str) -> Path:
    """The directory of shipped agent ``name``, after checking its files against the manifest
    (``ValueError`` naming the file that differs)."""
    entries = manifest()
    if name not in entries:
        raise ValueError(f"no shipped agent {name!r}; shipped agents are {sorted(entries)}")
    directory = AGENTS_DIR / name
    for file, expected in entries[name].items():
        path = directory / file
        if not path.is_file():
            raise ValueError(f"shipped agent {name!r} lacks {file}")
        if sha256(path) != expected:
            raise ValueError(
                f"{path} does not match agents/manifest.json (SHA-256 differs): the file was "
                "changed after it was shipped"
            )
    return directory


def write_manifest(names: list[str]) -> None:
    """Write ``agents/manifest.json`` for the agents ``names`` (their card and weights)."""
    agents = {}
    for name in sorted(names):
        directory = AGENTS_DIR / name
        agents[name] = {
            file: sha256(directory / file)
            for file in (CARD_FILE, WEIGHTS_FILE)
            if (directory / file).is_file()
        }
    data = {"format": FORMAT, "agents": agents}  # the files the loader reads
    MANIFEST.write_text(json.dumps(data, indent=2) + "\n")
