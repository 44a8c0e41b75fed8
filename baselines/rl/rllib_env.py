"""The platoon as an RLlib multi-agent environment (Ray RLlib's default, "new" API stack).

RLlib's new stack samples `ray.rllib.env.multi_agent_env.MultiAgentEnv` instances that
declare `possible_agents` and *exhaustive* `observation_spaces` / `action_spaces` dicts
and keep `agents` equal to the live agents. RLlib's own PettingZoo wrapper
(`ray.rllib.env.wrappers.pettingzoo_env.ParallelPettingZooEnv`, Ray 2.60) builds its spaces
from the agents of one reset and never updates `agents`, which breaks scenarios whose platoon
size is drawn per episode (`random-size`: an episode has 4-8 of 8 possible followers). So
[`PlatoonMultiAgentEnv`][baselines.rl.rllib_env.PlatoonMultiAgentEnv] wraps
[`platoon_env.env.PlatoonParallelEnv`][platoon_env.env.PlatoonParallelEnv] directly, with the same
semantics otherwise (`"__all__"` flags added to `terminateds` / `truncateds`).

RLlib passes the env's configuration as `env_config`, a plain dict (an `EnvContext`); it is
parsed by
[`baselines.rl.env_options.EnvOptions.from_dict`][baselines.rl.env_options.EnvOptions.from_dict], so
an unknown key is a `ValueError` on the env runner, never silently ignored:

```python
from ray.rllib.algorithms.ppo import PPOConfig
from baselines.rl.rllib_env import ENV_NAME, multi_agent_setup, register

register()
policies, mapping = multi_agent_setup(EnvOptions(scenario="paper"), "shared")
config = (
    PPOConfig()
    .environment(ENV_NAME, env_config=EnvOptions(scenario="paper").to_dict())
    .multi_agent(policies=policies, policy_mapping_fn=mapping)
)
```

Seeds: RLlib seeds env runner `w`'s `k`-th env with `seed + w + k` at its first reset
(`config.debugging(seed=...)`), so with several envs per runner two runners' envs share seeds
(runner 1's second env and runner 2's first get the same). With
[`training_env_config`][baselines.rl.rllib_env.training_env_config] the env config names the run
seed and the envs per runner instead, and env `k` of runner `w` steps the run's platoon `w K + k` of
`platoon_env.suite.training_seeds(run_seed, ...)`: every env of every runner its own platoon.

Vectorization: RLlib 2.59/2.60's `MultiAgentEnvRunner` vectorizes a `MultiAgentEnv` only
by `num_envs_per_env_runner` copies stepped one after the other in Python
(`SyncVectorMultiAgentEnv`, `gym_env_vectorize_mode="sync"`, the only mode it implements
for multi-agent envs); it has no hook for an env that steps many platoons in one call. Each copy
here is one platoon.

Policies: `"shared"` maps every follower to one RLModule
([`SHARED_POLICY`][baselines.rl.rllib_env.SHARED_POLICY], parameter sharing: every agent has the
same observation and action spaces by design, see the env's observations in docs/environment.md);
`"per-vehicle"` gives each possible follower its own RLModule, named after the agent.
"""

from __future__ import annotations

import contextlib
import logging
import warnings
from collections.abc import Iterator
from typing import Any, Literal

import gymnasium as gym
import numpy as np
from ray.rllib.env.multi_agent_env import MultiAgentEnv
from ray.rllib.utils.pre_checks.env import check_multiagent_environments
from ray.tune.registry import register_env

from baselines.rl.env_options import EnvOptions
from platoon_env.config import integer
from platoon_env.suite import training_seeds

ENV_NAME = "platoon_v0"
"""Name under which [`register`][baselines.rl.rllib_env.register] registers the env with
`ray.tune`."""

SHARED_POLICY = "shared_follower"
"""Module id of the policy shared by all followers (`policy_mode="shared"`)."""

PolicyMode = Literal["shared", "per-vehicle"]
POLICY_MODES: tuple[str, ...] = ("shared", "per-vehicle")


SEED_PLAN_KEY = "training_seeds"
"""Key of the env config that holds the run's seed plan
([`training_env_config`][baselines.rl.rllib_env.training_env_config])."""


def training_env_config(options: EnvOptions, run_seed: int, envs_per_runner: int) -> dict[str, Any]:
    """RLlib's `env_config` for a training run: `options` and the seed plan that gives env
    `k` of env runner `w` the run's platoon `w * envs_per_runner + k`. Use it with
    `config.debugging(seed=run_seed)`, whose first-reset seeds `run_seed + w + k` the env
    decodes."""
    integer("run seed", run_seed, 0)
    training_seeds(run_seed, 1)  # a valid run seed
    integer("envs_per_runner", envs_per_runner, 1)
    plan = {"run_seed": int(run_seed), "envs_per_runner": int(envs_per_runner)}
    return {**options.to_dict(), SEED_PLAN_KEY: plan}


def _options(env_config: EnvOptions | dict[str, Any] | None) -> EnvOptions:
    if isinstance(env_config, EnvOptions):
        return env_config
    if env_config is None:
        return EnvOptions()
    if not isinstance(env_config, dict):
        raise ValueError(
            f"env_config must be a dict of EnvOptions fields (or an EnvOptions), "
            f"got {type(env_config).__name__}"
        )
    values = {k: v for k, v in dict(env_config).items() if k != SEED_PLAN_KEY}
    return EnvOptions.from_dict(values)  # EnvContext -> plain dict


class PlatoonMultiAgentEnv(MultiAgentEnv):
    """[`PlatoonParallelEnv`][platoon_env.env.PlatoonParallelEnv] as an RLlib `MultiAgentEnv`.

    Parameters
    ----------
    env_config : dict, EnvOptions or None
        Fields of [`EnvOptions`][baselines.rl.env_options.EnvOptions] (RLlib's `env_config`);
        unknown keys raise `ValueError`.

    Attributes
    ----------
    par_env : PlatoonParallelEnv
        The wrapped env (read its `plant`, `graph`, `known_parameters`, ...).
    options : EnvOptions
        The parsed options.
    platoon_seed : int or None
        The seed of the platoon's first reset.
    """

    def __init__(self, env_config: EnvOptions | dict[str, Any] | None = None):
        self.options = _options(env_config)
        plan = env_config.get(SEED_PLAN_KEY) if isinstance(env_config, dict) else None
        self._seed_plan = None
        if plan is not None:
            if not isinstance(plan, dict) or set(plan) != {"run_seed", "envs_per_runner"}:
                raise ValueError(
                    f"env_config[{SEED_PLAN_KEY!r}] must be a dict with run_seed and "
                    "envs_per_runner (training_env_config)"
                )
            worker = integer("worker_index", getattr(env_config, "worker_index", 0), 0)
            self._seed_plan = (plan["run_seed"], plan["envs_per_runner"], worker)
        self.platoon_seed: int | None = None
        self.par_env = self.options.parallel_env()
        self.possible_agents = list(self.par_env.possible_agents)
        self.agents = []
        super().__init__()
        self.observation_spaces = {
            a: self.par_env.observation_space(a) for a in self.possible_agents
        }
        self.action_spaces = {a: self.par_env.action_space(a) for a in self.possible_agents}
        # Old-stack attributes (RLlib's env pre-check still looks for them).
        self._agent_ids = set(self.possible_agents)
        self.observation_space = gym.spaces.Dict(self.observation_spaces)
        self.action_space = gym.spaces.Dict(self.action_spaces)
        self.metadata = self.par_env.metadata
        self.render_mode = self.par_env.render_mode

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None and self._seed_plan is not None:
            seed = self._planned_seed(seed)
        if seed is not None:
            self.platoon_seed = int(seed)
        obs, infos = self.par_env.reset(seed=seed, options=options)
        self.agents = list(self.par_env.agents)
        return obs, infos

    def _planned_seed(self, seed: int) -> int:
        """The run's platoon seed of RLlib's first-reset seed `run_seed + worker + k`; another
        seed (RLlib's env check resets with 42) is used as given."""
        run_seed, per_runner, worker = self._seed_plan
        k = int(seed) - run_seed - worker
        if not 0 <= k < per_runner:
            return int(seed)
        return training_seeds(run_seed, (worker + 1) * per_runner)[worker * per_runner + k]

    def step(self, action_dict: dict[str, Any]):
        obs, rewards, terminations, truncations, infos = self.par_env.step(action_dict)
        if self.par_env.agents:  # the env ends every agent at once, at the same step
            terminations["__all__"] = truncations["__all__"] = False
        else:
            terminated = any(terminations.values())
            terminations["__all__"] = terminated
            truncations["__all__"] = not terminated
            self.agents = []
        return obs, rewards, terminations, truncations, infos

    def render(self):
        return self.par_env.render()

    def close(self) -> None:
        self.par_env.close()


def env_creator(env_config: EnvOptions | dict[str, Any] | None = None) -> PlatoonMultiAgentEnv:
    """The env creator registered with `ray.tune`: `env_config` -> env."""
    return PlatoonMultiAgentEnv(env_config)


def register(name: str = ENV_NAME) -> str:
    """Register [`env_creator`][baselines.rl.rllib_env.env_creator] under `name`
    (`ray.tune.registry.register_env`)."""
    register_env(name, env_creator)
    return name


def shared_policy_mapping(agent_id: str, episode: Any = None, **kwargs: Any) -> str:
    """Every follower acts with [`SHARED_POLICY`][baselines.rl.rllib_env.SHARED_POLICY]
    (parameter sharing)."""
    return SHARED_POLICY


def per_vehicle_mapping(agent_id: str, episode: Any = None, **kwargs: Any) -> str:
    """Each follower has its own policy, named after the agent (`follower_i`)."""
    return agent_id


def multi_agent_setup(options: EnvOptions, policy_mode: PolicyMode = "shared"):
    """`(policies, policy_mapping_fn)` for `AlgorithmConfig.multi_agent`.

    Parameters
    ----------
    options : EnvOptions
        The env options (`per-vehicle` needs the scenario's `possible_agents`).
    policy_mode : {"shared", "per-vehicle"}
        One policy for all followers, or one per possible follower.
    """
    if policy_mode == "shared":
        return {SHARED_POLICY}, shared_policy_mapping
    if policy_mode == "per-vehicle":
        env = options.parallel_env()
        agents = list(env.possible_agents)
        env.close()
        return set(agents), per_vehicle_mapping
    raise ValueError(f"policy_mode must be one of {POLICY_MODES}, got {policy_mode!r}")


def observation_filter_connector(env: Any = None, spaces: Any = None, device: Any = None):
    """`env_to_module_connector` of `AlgorithmConfig.env_runners`: a per-agent running
    mean/std observation filter (RLlib's `MeanStdFilter`, clipped to +-10), whose statistics
    RLlib merges across env runners and saves with checkpoints."""
    from ray.rllib.connectors.env_to_module import MeanStdFilter

    return MeanStdFilter(multi_agent=True)


class _WarningRecorder(logging.Handler):
    def __init__(self) -> None:
        super().__init__(level=logging.WARNING)
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)


@contextlib.contextmanager
def _no_warnings() -> Iterator[None]:
    """Turn Python warnings into errors and fail on any WARNING logged by Ray's loggers."""
    recorder = _WarningRecorder()
    # "ray.rllib" does not propagate to "ray": listen on both.
    loggers = [logging.getLogger("ray"), logging.getLogger("ray.rllib")]
    for logger in loggers:
        logger.addHandler(recorder)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            yield
    finally:
        for logger in loggers:
            logger.removeHandler(recorder)
    if recorder.records:
        messages = "; ".join(r.getMessage() for r in recorder.records)
        raise ValueError(f"RLlib's env check logged warning(s): {messages}")


def check_rllib_env(env: MultiAgentEnv | None = None, **env_config: Any) -> None:
    """Run RLlib's env pre-check (`check_multiagent_environments`) with no warning allowed.

    This is the check RLlib's `MultiAgentEnvRunner` runs on every env it creates (unless
    `disable_env_checking`); here any Python warning is an error and any warning that the
    `ray` loggers emit makes it raise `ValueError`. Additionally every observation of a
    short rollout with sampled actions must lie in its agent's observation space.
    """
    if env is None:
        env = env_creator(env_config)
    with _no_warnings():
        check_multiagent_environments(env)
    with _no_warnings():
        obs, _ = env.reset(seed=0)
        for _ in range(3):
            _check_in_spaces(env, obs)
            actions = {a: env.get_action_space(a).sample() for a in obs}
            obs, _, terminateds, truncateds, _ = env.step(actions)
            if terminateds["__all__"] or truncateds["__all__"]:
                break
        _check_in_spaces(env, obs)


def _check_in_spaces(env: MultiAgentEnv, obs: dict[str, np.ndarray]) -> None:
    for agent, value in obs.items():
        space = env.get_observation_space(agent)
        if not space.contains(value):
            raise ValueError(
                f"observation of {agent} (dtype {np.asarray(value).dtype}, shape "
                f"{np.shape(value)}) is not in its space {space}"
            )
