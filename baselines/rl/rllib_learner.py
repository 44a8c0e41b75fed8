"""Learner-side reward scaling for RLlib PPO (new API stack), as TorchRL's `RewardScaling`.

The env's returns span about -1e6 (a platoon that diverges: the termination penalty) to -5 (the
MRAC), far beyond what PPO's value network reaches with Adam at `lr ~ 3e-4` and what RLlib's
`vf_clip_param` lets through (squared errors above it give no gradient). RLlib has no reward
normalization on its new API stack, so
[`PlatoonPPOTorchLearner`][baselines.rl.rllib_learner.PlatoonPPOTorchLearner] inserts
[`ScaleRewards`][baselines.rl.rllib_learner.ScaleRewards] into the learner connector pipeline just
before PPO's `GeneralAdvantageEstimation`: GAE, the value targets and the loss see `scale * reward`,
a positive constant times the env's reward (the optimal policy is the same). Nothing else sees it:
the episodes the env runners record, RLlib's `episode_return_mean` metrics and every evaluation are
the env's reward. `scripts/train_rllib.py --reward-scale` sets it:

```python
config.training(
    learner_class=PlatoonPPOTorchLearner, learner_config_dict={"reward_scale": 1e-4}
)
```

"""

from __future__ import annotations

from typing import Any

from ray.rllib.algorithms.ppo.torch.ppo_torch_learner import PPOTorchLearner
from ray.rllib.connectors.connector_v2 import ConnectorV2
from ray.rllib.connectors.learner import GeneralAdvantageEstimation
from ray.rllib.core.columns import Columns

REWARD_SCALE_KEY = "reward_scale"
"""The key of `learner_config_dict` that
[`PlatoonPPOTorchLearner`][baselines.rl.rllib_learner.PlatoonPPOTorchLearner] reads (default 1)."""


class ScaleRewards(ConnectorV2):
    """Multiplies the rewards of every module's train batch by `scale` (a learner piece)."""

    def __init__(self, input_observation_space=None, input_action_space=None, *, scale=1.0):
        super().__init__(input_observation_space, input_action_space)
        self.scale = float(scale)

    def __call__(self, *, rl_module, batch, episodes, **kwargs: Any):
        for module_batch in batch.values():
            if Columns.REWARDS in module_batch:
                module_batch[Columns.REWARDS] = module_batch[Columns.REWARDS] * self.scale
        return batch


class PlatoonPPOTorchLearner(PPOTorchLearner):
    """PPO's torch learner with [`ScaleRewards`][baselines.rl.rllib_learner.ScaleRewards] before
    GAE (`reward_scale` != 1)."""

    def build(self) -> None:
        super().build()
        scale = float(self.config.learner_config_dict.get(REWARD_SCALE_KEY, 1.0))
        if scale != 1.0 and self._learner_connector is not None:
            self._learner_connector.insert_before(
                GeneralAdvantageEstimation, ScaleRewards(scale=scale)
            )


__all__ = ["REWARD_SCALE_KEY", "PlatoonPPOTorchLearner", "ScaleRewards"]
