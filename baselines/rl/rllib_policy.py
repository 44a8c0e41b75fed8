"""An RLlib checkpoint as a [`PlatoonPolicy`][baselines.policy.PlatoonPolicy] (greedy actions).

`scripts/train_rllib.py` saves RLlib algorithm checkpoints (new API stack). This module loads
the trained RLModules of such a checkpoint (`learner_group/learner/rl_module`) and, when the
run normalized observations, the running mean/std of RLlib's `MeanStdFilter` connector
(`env_runner/env_to_module_connector/MeanStdFilter`), so that an RLlib agent is evaluated with
the same tools as every other controller:

```python
policy = load_rllib_policy("runs/<run>/checkpoint", trust_checkpoint=True)  # or the run
env = policy.evaluation_options.parallel_env()              # action_repeat = 1
obs, infos = env.reset(seed=0)
policy.reset(env, seed=0)
while env.agents:
    obs, rewards, terminations, truncations, infos = env.step(policy(obs))
```

As every learned agent of the project ([`SB3Policy`][baselines.rl.sb3_policy.SB3Policy]), the policy
is run at the control period (`action_repeat = 1`,
[`RLlibPolicy.evaluation_options`][baselines.rl.rllib_policy.RLlibPolicy.evaluation_options]) and
holds each decision over its training decision period (`action_repeat` control periods); in an env
that already repeats actions it holds each decision over
`training action_repeat / env action_repeat` env steps (one, in its training env).

Actions are the deterministic ones RLlib's env runners take with `explore=False`: the mode of
the module's action distribution (the mean of its diagonal Gaussian), clipped to [-1, 1] (RLlib
unsquashes normalized actions to the action space's bounds, which are [-1, 1] here). No Ray
instance is needed to load or run the policy.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from baselines.policy import PlatoonPolicy
from baselines.rl.cards import require_trust
from baselines.rl.env_options import EnvOptions
from baselines.rl.rllib_env import SHARED_POLICY
from platoon_env.decision import DecisionLoop
from platoon_env.parameters import KnownParameters, PlantParameters

METADATA_FILE = "platoon_rllib.json"
"""The run record that `scripts/train_rllib.py` writes into every checkpoint."""


_MODULE_DIR = Path("learner_group", "learner", "rl_module")
_CONNECTOR_DIR = Path("env_runner", "env_to_module_connector")
_FILTER_DIR = _CONNECTOR_DIR / "MeanStdFilter"


def resolve_checkpoint(path: str | Path) -> Path:
    """The algorithm checkpoint directory of `path` (a checkpoint, or a run directory).

    A run directory of `scripts/train_rllib.py` resolves to its final `checkpoint/`.
    """
    path = Path(path).expanduser()
    for candidate in (path, path / "checkpoint"):
        if (candidate / _MODULE_DIR).is_dir():
            return candidate
    if not path.exists():
        raise ValueError(f"RLlib checkpoint {str(path)!r} does not exist")
    raise ValueError(
        f"{str(path)!r} is not an RLlib algorithm checkpoint (no {_MODULE_DIR} inside) nor a run "
        "directory of scripts/train_rllib.py (no checkpoint/ inside)"
    )


class _ObservationFilter:
    """The frozen running mean/std of RLlib's `MeanStdFilter`, vectorized over agents.

    `(x - mean) / (std + SMALL_NUMBER)` clipped to `[-clip, clip]`, per agent, as
    `ray.rllib.utils.filter.MeanStdFilter` with `update=False`.
    """

    def __init__(self, state: dict[str, dict[str, Any]], agents: list[str]):
        from ray.rllib.utils.filter import RunningStat
        from ray.rllib.utils.numpy import SMALL_NUMBER

        missing = [a for a in agents if a not in state]
        if missing:
            raise ValueError(f"the checkpoint's MeanStdFilter has no statistics for {missing}")
        first = state[agents[0]]
        if any(
            state[a][key] != first[key]
            for a in agents
            for key in ("de_mean_to_zero", "de_std_to_one", "clip_by_value")
        ):
            raise ValueError("the MeanStdFilter settings differ between agents")
        stats = []
        for agent in agents:
            running = state[agent]["running_stats"]
            if len(running) != 1:
                raise ValueError(
                    f"expected one running statistic per agent (a flat Box), got {len(running)}"
                )
            stats.append(RunningStat.from_state(running[0]))
        dtype = np.float64
        self.mean = np.stack([np.asarray(s.mean, dtype) for s in stats])  # (N_max, D)
        self.scale = np.stack([np.asarray(s.std, dtype) for s in stats]) + SMALL_NUMBER
        if not first["de_mean_to_zero"]:
            self.mean[:] = 0.0
        if not first["de_std_to_one"]:
            self.scale[:] = 1.0
        self.clip = first["clip_by_value"]
        self.num_pushes = [int(s.num_pushes) for s in stats]

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        n = obs.shape[1]
        x = (obs - self.mean[:n]) / self.scale[:n]
        if self.clip:
            np.clip(x, -self.clip, self.clip, out=x)
        return x.astype(np.float32)


class RLlibPolicy(PlatoonPolicy):
    """Greedy actions of the RLModules of an RLlib checkpoint (stateless).

    Parameters
    ----------
    checkpoint : str or Path
        An algorithm checkpoint of `scripts/train_rllib.py` (or its run directory).
    trust_checkpoint : bool
        Required: RLlib checkpoints hold pickles, which run code when loaded.

    Attributes
    ----------
    checkpoint : Path
        The resolved checkpoint directory.
    record : dict
        The run record (arguments, env options, decision period); empty for checkpoints not
        written by `scripts/train_rllib.py`.
    module_ids : list of str
        The RLModules: `[SHARED_POLICY]` for a shared policy, else one per follower.
    decision_period : int
        Control periods per decision in training (`action_repeat`; 1 without a record).
    """

    def __init__(self, checkpoint: str | Path, trust_checkpoint: bool = False):
        from ray.rllib.core import Columns
        from ray.rllib.core.rl_module.multi_rl_module import MultiRLModule

        self.checkpoint = resolve_checkpoint(checkpoint)
        require_trust(
            f"RLlib checkpoint {str(self.checkpoint)!r}",
            "RLlib checkpoints hold pickles (module classes and their arguments, connector "
            "states), which run code when loaded",
            trust_checkpoint,
        )
        meta = self.checkpoint / METADATA_FILE
        self.record: dict[str, Any] = json.loads(meta.read_text()) if meta.exists() else {}
        self._modules = MultiRLModule.from_checkpoint(str(self.checkpoint / _MODULE_DIR))
        self.module_ids = sorted(self._modules.keys())
        self._obs_key = Columns.OBS
        self._logits_key = Columns.ACTION_DIST_INPUTS
        self.shared = SHARED_POLICY in self.module_ids
        if self.shared and len(self.module_ids) > 1:
            raise ValueError(f"checkpoint has {self.module_ids}: a shared policy and others")
        if "possible_agents" in self.record:
            self.possible_agents: list[str] = list(self.record["possible_agents"])
        elif self.shared:
            raise ValueError(
                f"{str(self.checkpoint)!r} has no {METADATA_FILE}: the agents of a shared "
                "policy are unknown (train with scripts/train_rllib.py)"
            )
        else:
            self.possible_agents = sorted(self.module_ids, key=_agent_index)
        if not self.shared:
            missing = [a for a in self.possible_agents if a not in self.module_ids]
            if missing:
                raise ValueError(f"checkpoint has no RLModule for {missing}")
        modules = [self._modules[m] for m in self.module_ids]
        spaces = {m.observation_space.shape for m in modules}
        if len(spaces) != 1:
            raise ValueError(f"the RLModules have different observation shapes {spaces}")
        (self.obs_shape,) = spaces
        for module in modules:
            module.eval()
        self._dist = {m: self._modules[m].get_inference_action_dist_cls() for m in self.module_ids}
        self._filter = None
        if (self.checkpoint / _FILTER_DIR).is_dir():
            from ray.rllib.connectors.env_to_module import EnvToModulePipeline

            pipeline = EnvToModulePipeline.from_checkpoint(str(self.checkpoint / _CONNECTOR_DIR))
            state = pipeline.get_state()["MeanStdFilter"]
            self._filter = _ObservationFilter(state, self.possible_agents)
        elif self.record.get("norm_obs"):
            raise ValueError(
                f"the run normalized observations but {_FILTER_DIR} is missing from "
                f"{str(self.checkpoint)!r}"
            )
        self.decision_period = int(self.record.get("decision_period", 1))
        self.loop = DecisionLoop(self.decision_period)
        """Holds the decisions over the training decision period (in env steps: reset sets it)."""

    # -- what the policy was trained on ---------------------------------------------------------
    @property
    def env_options(self) -> EnvOptions:
        """The env options of the training run (scenario, decision period, reward)."""
        if "env_options" not in self.record:
            raise ValueError(f"{str(self.checkpoint)!r} has no {METADATA_FILE} with env options")
        return EnvOptions.from_dict(self.record["env_options"])

    @property
    def evaluation_options(self) -> EnvOptions:
        """The training env options at the control period (`action_repeat = 1`)."""
        return EnvOptions.from_dict({**self.env_options.to_dict(), "action_repeat": 1})

    @property
    def decision_period_s(self) -> float:
        """Seconds between two decisions in training (`action_repeat * control_period`)."""
        if "decision_period_s" not in self.record:
            raise ValueError(f"{str(self.checkpoint)!r} has no {METADATA_FILE}")
        return float(self.record["decision_period_s"])

    # -- PlatoonPolicy ---------------------------------------------------------------------------
    def reset(self, env: Any, seed: int | None = None) -> None:
        """Reset for `env`; the hold is `decision_period / env action_repeat` env steps."""
        config = getattr(env, "config", None)
        repeat = int(getattr(config, "action_repeat", 1))
        if self.decision_period % repeat != 0:
            raise ValueError(
                f"this agent decides every {self.decision_period} control period(s); an env with "
                f"action_repeat={repeat} cannot hold that (use action_repeat=1 or a divisor)"
            )
        self.loop = DecisionLoop(self.decision_period // repeat)
        super().reset(env, seed=seed)

    def reset_platoons(
        self,
        known: KnownParameters,
        plant: PlantParameters | None = None,
        index: np.ndarray | None = None,
        seed: int | None = None,
    ) -> None:
        if "env_options" in self.record:
            self.env_options.require_plant_settings(known.u_max, known.control_period)
        if (known.layout.size,) != self.obs_shape:
            raise ValueError(
                f"this agent observes {self.obs_shape[0]} values per follower; the env's "
                f"observation has {known.layout.size} ({known.layout.slots} neighbour slots): "
                "the observation layouts differ (see policy.env_options for its scenario)"
            )
        b, n = np.shape(known.b1)
        if n > len(self.possible_agents):
            raise ValueError(
                f"the env has {n} followers; the policy knows {len(self.possible_agents)} "
                f"({self.possible_agents})"
            )
        self.loop.reset((b, n), index)

    @property
    def obs_dim(self) -> int:
        """Values per follower the agent observes (its training scenario's layout)."""
        return self.obs_shape[0]

    # -- acting -----------------------------------------------------------------------------------
    def _greedy(self, module_id: str, obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            out = self._modules[module_id].forward_inference({self._obs_key: torch.from_numpy(obs)})
            dist = self._dist[module_id].from_logits(out[self._logits_key])
            return dist.to_deterministic().sample().numpy()

    def decide(self, obs: np.ndarray) -> np.ndarray:
        """Greedy actions (B, N, 1) in [-1, 1] for observations (B, N, obs_dim), no holding."""
        obs = np.asarray(obs)
        if obs.ndim != 3 or obs.shape[2:] != self.obs_shape:
            raise ValueError(
                f"observations must have shape (B, N, {self.obs_shape[0]}), got {obs.shape}; "
                "is the env the scenario the policy was trained on (see policy.env_options)?"
            )
        b, n, d = obs.shape
        if n > len(self.possible_agents):
            raise ValueError(
                f"{n} followers observed; the policy knows {len(self.possible_agents)} "
                f"({self.possible_agents})"
            )
        if not np.isfinite(obs).all():
            raise ValueError("observations must be finite")
        x = self._filter(obs) if self._filter is not None else obs.astype(np.float32)
        if self.shared:
            actions = self._greedy(SHARED_POLICY, np.ascontiguousarray(x.reshape(b * n, d)))
            actions = actions.reshape(b, n, -1)
        else:
            actions = np.stack(
                [
                    self._greedy(agent, np.ascontiguousarray(x[:, i]))
                    for i, agent in enumerate(self.possible_agents[:n])
                ],
                axis=1,
            )
        if actions.shape != (b, n, 1):
            raise ValueError(f"the RLModule returned actions of shape {actions.shape[2:]}")
        return np.clip(actions, -1.0, 1.0).astype(np.float32)

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Actions (B, N, 1): a fresh greedy decision every `decision_period / action_repeat`
        calls, held in between ([`DecisionLoop`][platoon_env.decision.DecisionLoop])."""
        held = self.loop.held
        if held is None:
            raise ValueError("call reset(env) (or reset_platoons) before act()")
        obs = np.asarray(obs)
        if obs.shape[:2] != held.shape[:2]:
            raise ValueError(
                f"observations must have shape {(*held.shape[:2], self.obs_shape[0])} "
                f"(the platoons of the last reset), got {obs.shape}"
            )
        return self.loop.act(obs, lambda x, rows: self.decide(x))

    def __repr__(self) -> str:
        return f"RLlibPolicy({str(self.checkpoint)!r}, modules={self.module_ids})"


def _agent_index(agent: str) -> tuple[int, str]:
    tail = agent.rsplit("_", 1)[-1]
    return (int(tail), agent) if tail.isdigit() else (1 << 30, agent)


def load_rllib_policy(path: str | Path, trust_checkpoint: bool = False) -> RLlibPolicy:
    """Load a checkpoint (or run directory) of `scripts/train_rllib.py` as a policy (RLlib
    checkpoints hold pickles: `trust_checkpoint=True` is required)."""
    return RLlibPolicy(path, trust_checkpoint=trust_checkpoint)
