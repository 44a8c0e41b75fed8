"""BenchMARL tasks of the platoon: one [`PlatoonTask`][baselines.rl.benchmarl_task.PlatoonTask]
member per named scenario.

```python
from benchmarl.algorithms import IppoConfig
from benchmarl.experiment import Experiment, ExperimentConfig
from benchmarl.models import MlpConfig

from baselines.rl.benchmarl_task import PlatoonTask

config = ExperimentConfig.get_from_yaml()
config.loggers = ["csv"]  # BenchMARL's default adds wandb, which is not installed here
task = PlatoonTask.PAPER.get_task()  # or .get_task(config={"action_repeat": 5, ...})
experiment = Experiment(
    task=task,
    algorithm_config=IppoConfig.get_from_yaml(),
    model_config=MlpConfig.get_from_yaml(),
    seed=0,
    config=config,
)
experiment.run()
```

On a small shared CPU, `torch.set_num_threads(1)` first: a PPO update on two busy cores was
~10x slower with torch's default of one thread per core.

**Tasks.** `PlatoonTask` is a BenchMARL `Task` enum built from
[`platoon_env.scenarios.SCENARIOS`][platoon_env.scenarios.SCENARIOS]: `PAPER`, `PAPER_ESTIMATION`,
`PAPER_COMM_LOSS`, `PAPER_DAG`, `RANDOM`, `RANDOM_SIZE`, ... (the scenario name upper-cased, `-` as
`_`; [`scenario_of`][baselines.rl.benchmarl_task.scenario_of] maps back). The env is the batched
TorchRL env [`PlatoonTorchRLEnv`][baselines.rl.torchrl_batched.PlatoonTorchRLEnv]: BenchMARL passes
`num_envs` to [`PlatoonClass.get_env_fun`][baselines.rl.benchmarl_task.PlatoonClass.get_env_fun],
which builds one env of `num_envs` platoons stepped together (BenchMARL then runs it as it runs
VMAS, with no `SerialEnv` or `ParallelEnv` around it; `parallel_collection` does not apply to a
batched env).

**Config.** A task's config is the env options of
[`baselines.rl.env_options.EnvOptions`][baselines.rl.env_options.EnvOptions] without `scenario`
(`action_repeat`, `control_period`, `horizon`, `u_max`, the reward weights, `n_followers`,
`observation_slots`), the same flat options as the other training scripts; an unknown key is a
`ValueError`. [`DEFAULT_CONFIG`][baselines.rl.benchmarl_task.DEFAULT_CONFIG] is what `get_task()`
(and `get_from_yaml()` without a path) uses, since BenchMARL looks for task yaml files in its own
package: the env's defaults with `action_repeat = 10` (a 0.1 s decision period, 400 steps per 40 s
episode), as `scripts/train.py`. `get_from_yaml(path)` reads a yaml file of such keys.

**Seeds.** The seed BenchMARL passes is the run seed: the platoons are
`platoon_env.suite.training_seeds(seed, ...)`, and every env function a task object builds
gets its own slice of that run's block, the next `num_envs` platoons: BenchMARL's
`Experiment` builds its evaluation env first (platoons `0 .. E - 1`, `E` =
`evaluation_episodes`) and its training env second (`E .. E + B - 1`), so evaluation never
replays a training platoon and no two platoons of a run share a seed. `seed=None` draws fresh
entropy per platoon.

**Settings of the env, and why:**

* one group `"follower"` of every possible follower, so that BenchMARL shares one policy
  across the followers (`share_policy_params`) and tensors keep the shape
  `(num_envs, max_followers, ...)`;
* one done flag per platoon (and the single reset key `"_reset"`); BenchMARL expands it to the
  followers, and `("follower", "mask")` marks the live followers of `random-size` platoons.
  BenchMARL has no agent masking in its losses: in `RANDOM_SIZE` the absent followers are
  trained on as agents with zero observations and rewards (their actions are ignored);
* `"state"` (every vehicle's position and velocity) is the global state of the centralized
  critics (MAPPO, MASAC, ...), as BenchMARL's MPE tasks give theirs;
* [`PlatoonClass.log_info`][baselines.rl.benchmarl_task.PlatoonClass.log_info] logs the mean episode
  return per live follower (BenchMARL's `episode_reward` divides by the 8 possible followers in
  `RANDOM_SIZE`);
* continuous actions only (`Box(-1, 1, (1,))`); no rendering.

BenchMARL's hydra entry point (`benchmarl/run.py task=...`) is not wired up: it reads task
configs from BenchMARL's own package. Needs benchmarl 1.5.2 (torchrl 0.11.x); see
`.ci/constraints.txt`. Only `scripts/bench_torchrl.py --benchmarl` imports this module.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from typing import Any

from benchmarl.environments.common import Task, TaskClass
from benchmarl.utils import DEVICE_TYPING, _read_yaml_config
from tensordict import TensorDictBase
from torchrl.data import Composite
from torchrl.envs import EnvBase

from baselines.rl.env_options import EnvOptions
from baselines.rl.torchrl_batched import PlatoonTorchRLEnv, follower_episode_returns
from baselines.rl.torchrl_env import GROUP
from platoon_env.config import EnvConfig, integer
from platoon_env.scenarios import SCENARIOS
from platoon_env.suite import TRAINING_BLOCK, training_seeds

ENV_NAME = "platoon"
"""The environment name BenchMARL reports (`experiment.environment_name`, loggers)."""

DEFAULT_CONFIG: dict[str, Any] = {
    k: v for k, v in EnvOptions(action_repeat=10).to_dict().items() if k != "scenario"
}
"""Task config of `get_task()`: [`EnvOptions`][baselines.rl.env_options.EnvOptions] without
`scenario`, `action_repeat=10`."""


def task_name(scenario: str) -> str:
    """The [`PlatoonTask`][baselines.rl.benchmarl_task.PlatoonTask] member name of a scenario
    (`"paper-dag"` -> `"PAPER_DAG"`)."""
    return scenario.upper().replace("-", "_")


_SCENARIO_OF_TASK = {task_name(scenario): scenario for scenario in SCENARIOS}


def scenario_of(name: str) -> str:
    """The scenario of a [`PlatoonTask`][baselines.rl.benchmarl_task.PlatoonTask] member name
    (`"PAPER_DAG"` -> `"paper-dag"`)."""
    return _SCENARIO_OF_TASK[name]


def _check_config(config: dict[str, Any]) -> dict[str, Any]:
    """`config` completed with [`DEFAULT_CONFIG`][baselines.rl.benchmarl_task.DEFAULT_CONFIG]; an
    unknown key or a scenario in it is a `ValueError` (the scenario is the task's)."""
    if "scenario" in config:
        raise ValueError("the scenario is the task's (PlatoonTask.<SCENARIO>), not a config key")
    options = EnvOptions.from_dict({**DEFAULT_CONFIG, **config})  # raises on unknown keys
    return {k: v for k, v in options.to_dict().items() if k != "scenario"}


class PlatoonClass(TaskClass):
    """A platoon task: [`get_env_fun`][baselines.rl.benchmarl_task.PlatoonClass.get_env_fun] builds
    the batched TorchRL env, the specs are read off it as BenchMARL's VMAS tasks read theirs
    (unbatched)."""

    def __init__(self, name: str, config: dict[str, Any]):
        super().__init__(name=name, config=config)
        self._platoons_handed_out = 0  # of the run's seed block, by the env functions built

    @property
    def scenario(self) -> str:
        """The scenario name of this task (`self.name` is the enum member's)."""
        return scenario_of(self.name)

    def env_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of the batched env for this task and config."""
        options = EnvOptions.from_dict({**_check_config(self.config), "scenario": self.scenario})
        return options.env_kwargs()

    def get_env_fun(
        self,
        num_envs: int,
        continuous_actions: bool,
        seed: int | None,
        device: DEVICE_TYPING,
    ) -> Callable[[], EnvBase]:
        """A function that builds one `PlatoonTorchRLEnv` of `num_envs` platoons: the next
        `num_envs` platoons of run `seed`'s training seeds (see the module docs), fixed now, so
        every call of the function builds the same platoons."""
        kwargs = self.env_kwargs()  # validated now, not in a worker
        num_envs = integer("num_envs", num_envs, 1)
        platoon_seeds = None
        if seed is not None:
            first = self._platoons_handed_out
            if first + num_envs > TRAINING_BLOCK:
                raise ValueError(
                    f"this task's env functions have used {first} of run {seed}'s "
                    f"{TRAINING_BLOCK} platoon seeds; {num_envs} more do not fit (make a new task)"
                )
            platoon_seeds = training_seeds(seed, first + num_envs)[first:]
            self._platoons_handed_out = first + num_envs
        return partial(
            PlatoonTorchRLEnv,
            num_envs,
            seed=platoon_seeds,
            device=device,
            return_state=self.has_state(),
            **kwargs,
        )

    def group_map(self, env: EnvBase) -> dict[str, list[str]]:
        return env.group_map

    def observation_spec(self, env: EnvBase) -> Composite:
        spec = env.full_observation_spec_unbatched.clone()
        for key in list(spec[GROUP].keys()):
            if key != "observation":
                del spec[GROUP, key]
        if "state" in spec.keys():
            del spec["state"]
        return spec

    def info_spec(self, env: EnvBase) -> Composite | None:
        return None

    def state_spec(self, env: EnvBase) -> Composite | None:
        spec = env.full_observation_spec_unbatched
        return Composite({"state": spec["state"].clone()}) if "state" in spec.keys() else None

    def action_spec(self, env: EnvBase) -> Composite:
        return env.full_action_spec_unbatched

    def action_mask_spec(self, env: EnvBase) -> Composite | None:
        return None

    def supports_continuous_actions(self) -> bool:
        return True

    def supports_discrete_actions(self) -> bool:
        return False

    def has_state(self) -> bool:
        return True

    def has_render(self, env: EnvBase) -> bool:
        return False

    def max_steps(self, env: EnvBase) -> int:
        kwargs = self.env_kwargs()
        config = EnvConfig(
            **{k: v for k, v in kwargs.items() if k in EnvConfig.__dataclass_fields__}
        )
        return config.max_cycles

    @staticmethod
    def env_name() -> str:
        return ENV_NAME

    @staticmethod
    def log_info(batch: TensorDictBase) -> dict[str, float]:
        """`collection/platoon/follower_episode_reward_mean`: the mean episode return of the
        followers of each episode ended in `batch`. BenchMARL's own `episode_reward` is the
        mean over the group's agents, which in `RANDOM_SIZE` counts the absent followers' zeros
        (the sum over the `N` followers divided by 8); here each episode is divided by its
        `N`. The same number for the fixed-size tasks."""
        if ("next", GROUP, "episode_reward") not in batch.keys(True):
            return {}
        per_follower = follower_episode_returns(batch)
        if not per_follower.numel():
            return {}
        return {"collection/platoon/follower_episode_reward_mean": per_follower.mean().item()}


class _PlatoonTaskBase(Task):
    """The methods of [`PlatoonTask`][baselines.rl.benchmarl_task.PlatoonTask] (an enum with
    members cannot be subclassed)."""

    @staticmethod
    def associated_class() -> type[PlatoonClass]:
        return PlatoonClass

    def get_from_yaml(self, path: str | None = None) -> PlatoonClass:
        """The task with the config of the yaml file `path` (keys of
        [`DEFAULT_CONFIG`][baselines.rl.benchmarl_task.DEFAULT_CONFIG], missing ones at their
        default), or [`DEFAULT_CONFIG`][baselines.rl.benchmarl_task.DEFAULT_CONFIG] without
        `path`."""
        config = {} if path is None else _read_yaml_config(path)
        return self.get_task(config=_check_config(config))

    def get_task(self, config: dict[str, Any] | None = None) -> PlatoonClass:
        """The task with `config` (missing keys at
        [`DEFAULT_CONFIG`][baselines.rl.benchmarl_task.DEFAULT_CONFIG]'s values)."""
        if config is None:
            return self.get_from_yaml()
        return self.associated_class()(name=self.name, config=_check_config(config))


PlatoonTask = _PlatoonTaskBase(
    "PlatoonTask",
    [(task_name(scenario), None) for scenario in SCENARIOS],
    module=__name__,
    qualname="PlatoonTask",
)
"""BenchMARL task enum: one member per scenario of
[`platoon_env.scenarios.SCENARIOS`][platoon_env.scenarios.SCENARIOS]."""


__all__ = [
    "DEFAULT_CONFIG",
    "ENV_NAME",
    "PlatoonClass",
    "PlatoonTask",
    "scenario_of",
    "task_name",
]
