"""BenchMARL tasks of the platoon: one :class:`PlatoonTask` member per named scenario.

::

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

On a small shared CPU, ``torch.set_num_threads(1)`` first: a PPO update on two busy cores was
~10x slower with torch's default of one thread per core.

**Tasks.** ``PlatoonTask`` is a BenchMARL :class:`~benchmarl.environments.Task` enum built from
:data:`platoon_env.scenarios.SCENARIOS`: ``PAPER``, ``PAPER_ESTIMATION``, ``PAPER_COMM_LOSS``,
``PAPER_DAG``, ``RANDOM``, ``RANDOM_SIZE`` (the scenario name upper-cased, ``-`` as ``_``;
:func:`scenario_of` maps back). Its :class:`PlatoonClass` follows BenchMARL's own
``PettingZooClass`` (``benchmarl/environments/pettingzoo/common.py``), which it extends: the env is
TorchRL's ``PettingZooWrapper`` around ``platoon_v0.parallel_env`` and the specs are read off it
the same way.

**Config.** A task's config is the env options of :class:`baselines.rl.env_options.EnvOptions`
without ``scenario`` (``action_repeat``, ``control_period``, ``horizon``, ``u_max``, the reward
weights, ``n_followers``), the same flat options as the SB3 and RLlib training scripts; an
unknown key is a ``ValueError``. :data:`DEFAULT_CONFIG` is what ``get_task()`` (and
``get_from_yaml()`` without a path) uses, since BenchMARL looks for task yaml files in its own
package: the env's defaults with ``action_repeat = 10`` (a 0.1 s decision period, 400 steps per
40 s episode), as ``scripts/train.py``. ``get_from_yaml(path)`` reads a yaml file of such keys.

**Settings of the env, and why** (:func:`baselines.rl.torchrl_env.make_torchrl_env`):

* one group ``"follower"`` of every possible agent, so that BenchMARL shares one policy across
  the followers (``share_policy_params``) and tensors keep the shape ``(max_followers, ...)``;
* ``use_mask=True`` and ``done_on_any=False``: ``random-size`` episodes have fewer followers than
  the possible 8; TorchRL marks the absent ones done at every step, so the episode's done flag
  must be the *all* of the agents', or every such episode would end after one step. The reset is
  padded for them (zeros) by :class:`~baselines.rl.torchrl_env.PlatoonPettingZooWrapper`, since
  TorchRL's wrapper raises a ``KeyError`` there. BenchMARL has no agent masking in its losses: in
  ``RANDOM_SIZE`` the absent followers are trained on as done agents with zero observations and
  rewards (their actions are ignored by the env);
* ``return_state=True``: ``env.state()`` (every vehicle's position and velocity) is the global
  state of the centralized critics (MAPPO, MASAC, ...), as BenchMARL's MPE tasks give theirs;
* :meth:`PlatoonClass.log_info` logs the mean episode return per follower of the episode
  (BenchMARL's ``episode_reward`` divides by the 8 possible followers in ``RANDOM_SIZE``);
* continuous actions only (``Box(-1, 1, (1,))``); no rendering (``has_render`` is False: the env
  would have to record every step for it);
* seeds: BenchMARL builds all its ``n_envs_per_worker`` collection envs with one env function and
  one seed; here the ``k``-th env a function builds is seeded ``training_seeds(seed, k + 1)[k]``
  (``seed * 2**20 + k``, run ``seed``'s block of platoon seeds: runs share no platoon), so that
  the envs of
  ``RANDOM``/``RANDOM_SIZE`` (and the link losses of ``PAPER_COMM_LOSS``) draw different platoons
  instead of the same sequence.

BenchMARL's hydra entry point (``benchmarl/run.py task=...``) is not wired up: it reads task
configs from BenchMARL's own package. Needs benchmarl 1.5.2 (torchrl 0.11.x); see
``.ci/constraints.txt``. Nothing in the project imports this module.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable
from typing import Any

from benchmarl.environments.common import Task
from benchmarl.environments.pettingzoo.common import PettingZooClass
from benchmarl.utils import DEVICE_TYPING, _read_yaml_config
from tensordict import TensorDictBase
from torchrl.envs import EnvBase

from baselines.rl.env_options import EnvOptions
from baselines.rl.torchrl_env import GROUP, make_torchrl_env
from platoon_env.config import EnvConfig
from platoon_env.scenarios import SCENARIOS
from platoon_env.suite import training_seeds

ENV_NAME = "platoon"
"""The environment name BenchMARL reports (``experiment.environment_name``, loggers)."""

DEFAULT_CONFIG: dict[str, Any] = {
    k: v for k, v in EnvOptions(action_repeat=10).to_dict().items() if k != "scenario"
}
"""Task config of ``get_task()``: :class:`EnvOptions` without ``scenario``, ``action_repeat=10``."""


def task_name(scenario: str) -> str:
    """The :class:`PlatoonTask` member name of a scenario (``"paper-dag"`` -> ``"PAPER_DAG"``)."""
    return scenario.upper().replace("-", "_")


_SCENARIO_OF_TASK = {task_name(scenario): scenario for scenario in SCENARIOS}


def scenario_of(name: str) -> str:
    """The scenario of a :class:`PlatoonTask` member name (``"PAPER_DAG"`` -> ``"paper-dag"``)."""
    return _SCENARIO_OF_TASK[name]


def _check_config(config: dict[str, Any]) -> dict[str, Any]:
    """``config`` completed with :data:`DEFAULT_CONFIG`; an unknown key or a scenario in it is a
    ``ValueError`` (the scenario is the task's)."""
    if "scenario" in config:
        raise ValueError("the scenario is the task's (PlatoonTask.<SCENARIO>), not a config key")
    options = EnvOptions.from_dict({**DEFAULT_CONFIG, **config})  # raises on unknown keys
    return {k: v for k, v in options.to_dict().items() if k != "scenario"}


class PlatoonClass(PettingZooClass):
    """A platoon task: :meth:`get_env_fun` builds the TorchRL env, the specs are
    ``PettingZooClass``'s (observation, info and state read off the env)."""

    @property
    def scenario(self) -> str:
        """The scenario name of this task (``self.name`` is the enum member's)."""
        return scenario_of(self.name)

    def env_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of ``platoon_v0.parallel_env`` for this task and config."""
        options = EnvOptions.from_dict({**_check_config(self.config), "scenario": self.scenario})
        return options.env_kwargs()

    def get_env_fun(
        self,
        num_envs: int,
        continuous_actions: bool,
        seed: int | None,
        device: DEVICE_TYPING,
    ) -> Callable[[], EnvBase]:
        kwargs = self.env_kwargs()  # validated now, not in a worker
        built = itertools.count()

        def make_env() -> EnvBase:
            k = next(built)
            return make_torchrl_env(
                seed=None if seed is None else training_seeds(seed, k + 1)[k],
                device=device,
                return_state=self.has_state(),
                **kwargs,
            )

        return make_env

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
        """``collection/platoon/follower_episode_reward_mean``: the mean episode return of the
        followers of each episode ended in ``batch``. BenchMARL's own ``episode_reward`` is the
        mean over the group's agents, which in ``RANDOM_SIZE`` counts the absent followers' zeros
        (the sum over the ``N`` followers divided by 8); here each episode is divided by its
        ``N``. The same number for the fixed-size tasks."""
        done = batch.get(("next", "done")).squeeze(-1)
        episode_reward = batch.get(("next", GROUP, "episode_reward"), None)
        if episode_reward is None or not done.any():
            return {}
        returns = episode_reward.squeeze(-1)[done]  # (episodes, max_followers)
        live = batch.get((GROUP, "mask"))[done]  # the followers that acted in the last step
        per_follower = (returns * live).sum(-1) / live.sum(-1)
        return {"collection/platoon/follower_episode_reward_mean": per_follower.mean().item()}


class _PlatoonTaskBase(Task):
    """The methods of :class:`PlatoonTask` (an enum with members cannot be subclassed)."""

    @staticmethod
    def associated_class() -> type[PlatoonClass]:
        return PlatoonClass

    def get_from_yaml(self, path: str | None = None) -> PlatoonClass:
        """The task with the config of the yaml file ``path`` (keys of :data:`DEFAULT_CONFIG`,
        missing ones at their default), or :data:`DEFAULT_CONFIG` without ``path``."""
        config = {} if path is None else _read_yaml_config(path)
        return self.get_task(config=_check_config(config))

    def get_task(self, config: dict[str, Any] | None = None) -> PlatoonClass:
        """The task with ``config`` (missing keys at :data:`DEFAULT_CONFIG`'s values)."""
        if config is None:
            return self.get_from_yaml()
        return self.associated_class()(name=self.name, config=_check_config(config))


PlatoonTask = _PlatoonTaskBase(
    "PlatoonTask",
    [(task_name(scenario), None) for scenario in SCENARIOS],
    module=__name__,
    qualname="PlatoonTask",
)
"""BenchMARL task enum: one member per scenario of :data:`platoon_env.scenarios.SCENARIOS`."""


__all__ = [
    "DEFAULT_CONFIG",
    "ENV_NAME",
    "PlatoonClass",
    "PlatoonTask",
    "scenario_of",
    "task_name",
]
