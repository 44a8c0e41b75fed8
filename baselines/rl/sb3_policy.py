"""A [`PlatoonPolicy`][baselines.policy.PlatoonPolicy] backed by a trained stable-baselines3 policy.

A learned agent is a directory in the safe format of [`baselines.rl.cards`][baselines.rl.cards]
(`agent.json` and `weights.safetensors`): [`SB3Policy.load`][baselines.rl.sb3_policy.SB3Policy.load]
rebuilds the policy from the card and loads the tensors
([`baselines.rl.checkpoint`][baselines.rl.checkpoint]), without running any code from the files.

A directory written by SB3 itself (`model.zip`, `vecnormalize.pkl`) is another matter: SB3's
loader `cloudpickle`-loads parts of `model.zip` and `vecnormalize.pkl` is a `pickle`,
so opening such a file runs whatever code it was made to run. It loads only with
`trust_checkpoint=True` (`--trust-checkpoint` in the scripts), after a warning that says so;
`python scripts/convert_agent.py` turns a trusted one into the safe format once.

[`SB3Policy`][baselines.rl.sb3_policy.SB3Policy] runs the agent at the env's control period
(`action_repeat = 1`, like every other policy of the project): it decides every `decision_period`
control periods, starting at reset, and holds its action in between, which reproduces the training
env's action repeat step for step. A residual agent adds its held action to its base controller's
input (the MRAC baseline, acting every period). A recurrent agent (RecurrentPPO) keeps its LSTM
state per follower, cleared at every reset.
"""

from __future__ import annotations

import json
import pickle
from pathlib import Path
from typing import Any

import numpy as np

from baselines.policy import PlatoonPolicy
from baselines.registry import resolve_policy
from baselines.rl.cards import (
    AGENTS_DIR,
    CARD_FILE,
    AgentCard,
    is_safe_agent,
    missing_agent_error,
    read_shipped,
    require_trust,
    shipped_agents,
)
from baselines.rl.checkpoint import algorithm_class, load_agent_policy, policy_kwargs_to_json
from platoon_env.decision import DecisionLoop
from platoon_env.observations import ObservationLayout
from platoon_env.parameters import KnownParameters, PlantParameters

MODEL_FILE = "model.zip"
NORMALIZE_FILE = "vecnormalize.pkl"


class SB3Policy(PlatoonPolicy):
    """A trained SB3 policy as a batched, parameter-shared platoon policy.

    Parameters
    ----------
    policy : stable_baselines3 BasePolicy
        The trained policy; its observation space is one follower's.
    card : AgentCard
        Decision period, residual settings and the env options of training.
    obs_mean, obs_var : ndarray or None
        Observation statistics of training (`None`: no normalization).
    deterministic : bool
        Use the mean action (default) rather than a sample.
    """

    def __init__(
        self,
        policy: Any,
        card: AgentCard,
        obs_mean: np.ndarray | None = None,
        obs_var: np.ndarray | None = None,
        deterministic: bool = True,
    ):
        self.policy = policy
        self.card = card
        self.decision_period = card.decision_period
        self.deterministic = deterministic
        self.obs_dim = int(policy.observation_space.shape[0])
        self.recurrent = card.algo == "recurrent-ppo"
        if obs_mean is not None:
            self._obs_shift = np.asarray(obs_mean, dtype=np.float32)
            self._obs_scale = (1.0 / np.sqrt(np.asarray(obs_var) + card.epsilon)).astype(np.float32)
        else:
            self._obs_shift = None
            self._obs_scale = None
        self.clip_obs = float(card.clip_obs)
        residual = card.residual_options
        options = card.env_options
        self._train_options = options
        base, scale = None, 1.0
        if residual is not None:
            base = resolve_policy(residual.base)
            self.privileged = base.privileged
            scale = residual.u_max / options.u_max
        self.loop = DecisionLoop(card.decision_period, base, scale)
        """Holds the decisions over the training decision period (and the residual's base)."""
        self._lstm: tuple | None = None
        self._starts: np.ndarray | None = None

    # -- loading ---------------------------------------------------------------------------------
    @classmethod
    def load(
        cls, path: str | Path, deterministic: bool = True, trust_checkpoint: bool = False
    ) -> SB3Policy:
        """Load an agent directory: the safe format, or (only with `trust_checkpoint`) a
        directory or `model.zip` written by SB3."""
        path = Path(path)
        directory = path.parent if path.suffix == ".zip" else path
        if path.suffix != ".zip" and is_safe_agent(directory):
            loaded = load_agent_policy(directory)
            return cls(loaded.policy, loaded.card, loaded.obs_mean, loaded.obs_var, deterministic)
        model_path = path if path.suffix == ".zip" else directory / MODEL_FILE
        if not model_path.is_file():
            if (directory / CARD_FILE).is_file():
                AgentCard.load(directory)  # a card not of the safe format: says what is wrong
            raise missing_agent_error(directory)
        return cls(*load_native(directory, model_path, trust_checkpoint), deterministic)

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
                    "; give the env observation_slots="
                    f"{ObservationLayout.for_size(self.obs_dim).slots}"
                    if self.obs_dim > known.layout.size
                    else ""
                )
            )
        b, n = np.shape(known.b1)
        held = self.loop.held
        if index is None or held is None or held.shape[:2] != (b, n):
            self._starts = np.ones(b * n, dtype=bool)
            self._lstm = None
        else:
            self._starts.reshape(b, n)[index] = True
        self.loop.reset((b, n), index)
        if self.loop.base is not None:
            self.loop.base.reset_platoons(known, plant=plant, index=index, seed=seed)

    def normalize(self, obs: np.ndarray) -> np.ndarray:
        """The observation normalization of training."""
        obs = np.asarray(obs, dtype=np.float32)
        if self._obs_shift is None:
            return obs
        return np.clip((obs - self._obs_shift) * self._obs_scale, -self.clip_obs, self.clip_obs)

    def decide(self, obs: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray:
        """The policy's actions (M, 1) for follower observations (M, obs_dim), no holding
        (`rows`: which of the policy's B N followers they are, for a recurrent state)."""
        x = self.normalize(obs)
        if not self.recurrent:
            actions, _ = self.policy.predict(x, deterministic=self.deterministic)
            return np.asarray(actions, dtype=np.float64).reshape(-1, 1)
        if self._lstm is None:  # zeros for every follower: every episode starts now
            layers, _, hidden = self.policy.lstm_hidden_state_shape
            size = (layers, self._starts.size, hidden)
            self._lstm = (np.zeros(size, np.float32), np.zeros(size, np.float32))
        sel = slice(None) if rows is None else rows
        state = tuple(s[:, sel] for s in self._lstm)
        actions, new = self.policy.predict(
            x, state=state, episode_start=self._starts[sel], deterministic=self.deterministic
        )
        for s, value in zip(self._lstm, new):
            s[:, sel] = value
        self._starts[sel] = False
        return np.asarray(actions, dtype=np.float64).reshape(-1, 1)

    def act(self, obs: np.ndarray) -> np.ndarray:
        held = self.loop.held
        if held is None:
            raise ValueError("call reset(env) (or reset_platoons) before act()")
        obs = np.asarray(obs)
        b, n = held.shape[:2]
        if obs.shape != (b, n, self.obs_dim):
            raise ValueError(
                f"observations must have shape {(b, n, self.obs_dim)}, got {obs.shape}"
            )
        return self.loop.act(obs, self._decide_platoons)

    def _decide_platoons(self, obs: np.ndarray, rows: np.ndarray | None) -> np.ndarray:
        """Fresh decisions (k, N, 1) of the platoons `rows` (their followers' recurrent
        states are rows `rows * N + j` of the policy's)."""
        k, n = obs.shape[:2]
        agents = None if rows is None else (rows[:, None] * n + np.arange(n)).ravel()
        return self.decide(obs.reshape(-1, self.obs_dim), agents).reshape(k, n, 1)


def load_native(
    directory: Path, model_path: Path, trust_checkpoint: bool
) -> tuple[Any, AgentCard, np.ndarray | None, np.ndarray | None]:
    """An SB3-native agent (`model.zip`, `vecnormalize.pkl` and a card of the first
    release's `agent.json`): only with `trust_checkpoint`, since loading runs its pickles."""
    require_trust(
        f"{model_path} (an SB3-native checkpoint)",
        "loading it unpickles code from the file (SB3's loader cloudpickles parts of model.zip; "
        "vecnormalize.pkl is a pickle); scripts/convert_agent.py converts a trusted one into the "
        "safe format once",
        trust_checkpoint,
    )
    card_path = directory / CARD_FILE
    if not card_path.is_file():
        raise ValueError(f"{directory} has {MODEL_FILE} but no {CARD_FILE} (its env options)")
    legacy = json.loads(card_path.read_text())
    model = algorithm_class(legacy["algo"]).load(model_path, device="cpu")
    mean = var = None
    clip_obs, epsilon = 10.0, 1e-8
    norm_path = directory / NORMALIZE_FILE
    if norm_path.is_file():
        with norm_path.open("rb") as fh:
            vecnorm = pickle.load(fh)  # trusted by the caller
        if vecnorm.norm_obs:
            mean, var = vecnorm.obs_rms.mean, vecnorm.obs_rms.var
        clip_obs, epsilon = float(vecnorm.clip_obs), float(vecnorm.epsilon)
    kwargs = dict(model.policy_kwargs)
    kwargs.setdefault("activation_fn", model.policy.activation_fn)
    extra = dict(legacy.get("extra", {}))
    card = AgentCard(
        algo=legacy["algo"],
        env=legacy["env"],
        policy_kwargs=policy_kwargs_to_json(kwargs),
        residual=legacy.get("residual"),
        normalize_observations=mean is not None,
        clip_obs=clip_obs,
        epsilon=epsilon,
        seed=int(legacy.get("seed", 0)),
        total_timesteps=int(legacy.get("total_timesteps", 0)),
        agent_steps=int(extra.get("agent_steps", legacy.get("total_timesteps", 0))),
        n_platoons=int(legacy.get("n_platoons", 1)),
        hyperparameters=legacy.get("hyperparameters", {}),
        command=legacy.get("command", ""),
        wall_time_s=float(legacy.get("wall_time_s", 0.0)),
        extra=extra,
    )
    model.policy.set_training_mode(False)
    return model.policy, card, mean, var


def load_agent(
    name_or_path: str | Path, deterministic: bool = True, trust_checkpoint: bool = False
) -> SB3Policy:
    """A shipped agent by name (checked against `agents/manifest.json`), `sb3:<path>`, or
    a path."""
    text = str(name_or_path)
    if text.startswith("sb3:"):
        return SB3Policy.load(text[4:], deterministic, trust_checkpoint)
    if text in shipped_agents():  # its files read once, checked against the manifest
        loaded = load_agent_policy(read_shipped(text))
        return SB3Policy(loaded.policy, loaded.card, loaded.obs_mean, loaded.obs_var, deterministic)
    path = Path(text)
    if path.exists():
        return SB3Policy.load(path, deterministic, trust_checkpoint)
    raise ValueError(
        f"no SB3 agent {text!r}: shipped agents are {shipped_agents()}; or give sb3:<path> to "
        f"a directory written by scripts/train.py (shipped agents live in {AGENTS_DIR})"
    )
