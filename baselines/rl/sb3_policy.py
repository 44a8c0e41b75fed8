"""A :class:`~baselines.policy.PlatoonPolicy` backed by a trained stable-baselines3 model.

A learned agent is a directory (``agents/<name>/`` for the shipped ones, ``runs/<run>/`` for
:mod:`scripts.train` output) holding

* ``model.zip``: the SB3 model (PPO, SAC or TD3), one policy shared by every follower;
* ``vecnormalize.pkl``: the observation statistics of SB3's ``VecNormalize`` at the end of
  training (the agent normalises observations with them, exactly as in training);
* ``agent.json``: how it was trained (:class:`AgentMetadata`): algorithm, env options (scenario,
  **decision period**), residual settings, seed, budget, command line, wall time.

:class:`SB3Policy` runs the agent at the env's control period (``action_repeat = 1``, like every
other policy of the project): it decides every ``decision_period`` control periods, starting at
reset, and holds its action in between, which reproduces the training env's action repeat
step for step. A residual agent adds its held action to its base controller's input (the MRAC
baseline, acting every period).

Registry names (:mod:`baselines.rl.agents`): every ``agents/<name>/`` directory, e.g.
``ppo-paper``, ``sac-random``, ``residual-ppo-paper``; and ``sb3:<path>`` for any agent
directory or ``model.zip`` path.
"""

from __future__ import annotations

import dataclasses
import json
import pickle
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from baselines.policy import PlatoonPolicy
from baselines.registry import resolve_policy
from baselines.rl.env_options import EnvOptions
from baselines.rl.residual import ResidualController, ResidualOptions
from platoon_env.config import from_dict
from platoon_env.parameters import KnownParameters, PlantParameters

AGENTS_DIR = Path(__file__).resolve().parents[2] / "agents"
"""Where the shipped agents live (``agents/<name>/``)."""

MODEL_FILE = "model.zip"
NORMALIZE_FILE = "vecnormalize.pkl"
METADATA_FILE = "agent.json"


@dataclass(frozen=True)
class AgentMetadata:
    """How an agent was trained; written as ``agent.json`` next to the model.

    Attributes
    ----------
    algo : str
        ``ppo``, ``sac`` or ``td3``.
    env : dict
        The :class:`~baselines.rl.env_options.EnvOptions` of training. ``env["action_repeat"]``
        is the decision period in control periods (also for residual agents, whose env ran at
        ``action_repeat = 1`` inside the residual wrapper).
    residual : dict or None
        :class:`~baselines.rl.residual.ResidualOptions` of a residual agent, else ``None``.
    seed : int
        Training seed.
    total_timesteps : int
        Training budget in agent-steps (VecEnv slot transitions = follower decisions).
    n_platoons : int
        Platoons trained in parallel (``n_platoons * N`` slots).
    hyperparameters : dict
        Algorithm settings passed to SB3.
    command : str
        The command line that trained it.
    wall_time_s : float
        Training wall time [s].
    extra : dict
        Anything else (versions, final evaluation).
    """

    algo: str
    env: dict[str, Any]
    residual: dict[str, Any] | None
    seed: int
    total_timesteps: int
    n_platoons: int
    hyperparameters: dict[str, Any] = field(default_factory=dict)
    command: str = ""
    wall_time_s: float = float("nan")
    extra: dict[str, Any] = field(default_factory=dict)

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

    def save(self, path: str | Path) -> None:
        data = dataclasses.asdict(self)
        options = self.env_options
        data["decision_period_s"] = options.action_repeat * options.control_period
        Path(path).write_text(json.dumps(data, indent=2, sort_keys=False) + "\n")

    @classmethod
    def load(cls, path: str | Path) -> AgentMetadata:
        data = json.loads(Path(path).read_text())
        data.pop("decision_period_s", None)
        return from_dict(cls, data)


def algorithm_class(algo: str) -> type:
    """The SB3 class of an algorithm name."""
    from stable_baselines3 import PPO, SAC, TD3

    classes = {"ppo": PPO, "sac": SAC, "td3": TD3}
    if algo not in classes:
        raise ValueError(f"unknown algorithm {algo!r}; choose one of {sorted(classes)}")
    return classes[algo]


class SB3Policy(PlatoonPolicy):
    """A trained SB3 model as a batched, parameter-shared platoon policy.

    Parameters
    ----------
    model : stable_baselines3 BaseAlgorithm
        The trained model; its observation space is one follower's.
    metadata : AgentMetadata
        Decision period, residual settings and the env options of training.
    obs_mean, obs_var : ndarray or None
        ``VecNormalize`` observation statistics (``None``: no normalisation).
    clip_obs, epsilon : float
        ``VecNormalize`` settings: ``clip((obs - mean) / sqrt(var + epsilon), +-clip_obs)``.
    deterministic : bool
        Use the mean action (default) rather than a sample.
    """

    def __init__(
        self,
        model: Any,
        metadata: AgentMetadata,
        obs_mean: np.ndarray | None = None,
        obs_var: np.ndarray | None = None,
        clip_obs: float = 10.0,
        epsilon: float = 1e-8,
        deterministic: bool = True,
    ):
        self.model = model
        self.metadata = metadata
        self.decision_period = metadata.decision_period
        self.deterministic = deterministic
        self.obs_dim = int(model.observation_space.shape[0])
        if obs_mean is not None:
            self._obs_shift = np.asarray(obs_mean, dtype=np.float32)
            self._obs_scale = (1.0 / np.sqrt(np.asarray(obs_var) + epsilon)).astype(np.float32)
        else:
            self._obs_shift = None
            self._obs_scale = None
        self.clip_obs = float(clip_obs)
        residual = metadata.residual_options
        options = metadata.env_options
        self._train_options = options
        self.controller: ResidualController | None = None
        if residual is not None:
            base = resolve_policy(residual.base)
            self.privileged = base.privileged
            self.controller = ResidualController(base, residual.u_max, options.u_max)
        self._counter: np.ndarray | None = None
        self._held: np.ndarray | None = None

    # -- loading ---------------------------------------------------------------------------------
    @classmethod
    def load(cls, path: str | Path, deterministic: bool = True) -> SB3Policy:
        """Load an agent directory (or the ``model.zip`` inside one)."""
        path = Path(path)
        directory = path.parent if path.suffix == ".zip" else path
        model_path = path if path.suffix == ".zip" else directory / MODEL_FILE
        meta_path = directory / METADATA_FILE
        for needed in (model_path, meta_path):
            if not needed.is_file():
                raise ValueError(
                    f"{needed} not found: an SB3 agent is a directory with {MODEL_FILE}, "
                    f"{METADATA_FILE} (and {NORMALIZE_FILE}), as written by scripts/train.py"
                )
        metadata = AgentMetadata.load(meta_path)
        model = algorithm_class(metadata.algo).load(model_path, device="cpu")
        norm_path = directory / NORMALIZE_FILE
        mean = var = None
        clip_obs, epsilon = 10.0, 1e-8
        if norm_path.is_file():
            with norm_path.open("rb") as fh:
                vecnorm = pickle.load(fh)
            if vecnorm.norm_obs:
                mean, var = vecnorm.obs_rms.mean, vecnorm.obs_rms.var
            clip_obs, epsilon = vecnorm.clip_obs, vecnorm.epsilon
        return cls(model, metadata, mean, var, clip_obs, epsilon, deterministic)

    # -- PlatoonPolicy ---------------------------------------------------------------------------
    def reset_platoons(
        self,
        known: KnownParameters,
        plant: PlantParameters | None = None,
        index: np.ndarray | None = None,
        seed: int | None = None,
    ) -> None:
        opts = self._train_options
        opts.require_plant_settings(known.u_max, known.control_period)
        if known.layout.size != self.obs_dim:
            raise ValueError(
                f"this agent observes {self.obs_dim} values per follower (scenario "
                f"{opts.scenario!r}); the env's observation has {known.layout.size} "
                f"({known.layout.slots} neighbour slots): the observation layouts differ"
                + (
                    f"; give the env observation_slots={(self.obs_dim - 9) // 5}"
                    if self.obs_dim > known.layout.size
                    else ""
                )
            )
        b, n = np.shape(known.b1)
        if index is None or self._held is None or self._held.shape[:2] != (b, n):
            self._counter = np.zeros(b, dtype=np.int64)
            self._held = np.zeros((b, n, 1), dtype=np.float64)
        else:
            self._counter[index] = 0
            self._held[index] = 0.0
        if self.controller is not None:
            self.controller.base.reset_platoons(known, plant=plant, index=index, seed=seed)

    def normalize(self, obs: np.ndarray) -> np.ndarray:
        """``VecNormalize``'s observation normalisation, as in training."""
        obs = np.asarray(obs, dtype=np.float32)
        if self._obs_shift is None:
            return obs
        return np.clip((obs - self._obs_shift) * self._obs_scale, -self.clip_obs, self.clip_obs)

    def decide(self, obs: np.ndarray) -> np.ndarray:
        """The model's actions (M, 1) for follower observations (M, obs_dim), no holding."""
        actions, _ = self.model.predict(self.normalize(obs), deterministic=self.deterministic)
        return np.asarray(actions, dtype=np.float64).reshape(-1, 1)

    def act(self, obs: np.ndarray) -> np.ndarray:
        if self._held is None or self._counter is None:
            raise ValueError("call reset(env) (or reset_platoons) before act()")
        obs = np.asarray(obs)
        if obs.shape != (*self._held.shape[:2], self.obs_dim):
            raise ValueError(
                f"observations must have shape {(*self._held.shape[:2], self.obs_dim)}, "
                f"got {obs.shape}"
            )
        due = self._counter == 0
        if due.all():
            self._held[:] = self.decide(obs.reshape(-1, self.obs_dim)).reshape(self._held.shape)
        elif due.any():
            fresh = self.decide(obs[due].reshape(-1, self.obs_dim))
            self._held[due] = fresh.reshape(-1, self._held.shape[1], 1)
        self._counter += 1
        self._counter %= self.decision_period
        if self.controller is not None:
            return self.controller.combine(obs, self._held)
        return self._held.astype(np.float32)


def load_agent(name_or_path: str | Path, deterministic: bool = True) -> SB3Policy:
    """A shipped agent by name (``agents/<name>/``), ``sb3:<path>``, or a path."""
    text = str(name_or_path)
    if text.startswith("sb3:"):
        return SB3Policy.load(text[4:], deterministic)
    shipped = AGENTS_DIR / text
    if (shipped / METADATA_FILE).is_file():
        return SB3Policy.load(shipped, deterministic)
    path = Path(text)
    if path.exists():
        return SB3Policy.load(path, deterministic)
    raise ValueError(
        f"no SB3 agent {text!r}: shipped agents are {shipped_agents()}; or give sb3:<path> to "
        f"a directory written by scripts/train.py"
    )


def shipped_agents() -> list[str]:
    """Names of the agents in ``agents/``."""
    if not AGENTS_DIR.is_dir():
        return []
    return sorted(p.name for p in AGENTS_DIR.iterdir() if (p / METADATA_FILE).is_file())
