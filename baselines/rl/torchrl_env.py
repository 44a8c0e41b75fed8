"""The platoon as a TorchRL env: PettingZoo's ParallelEnv through TorchRL's `PettingZooWrapper`.

```python
from baselines.rl.torchrl_env import make_torchrl_env

env = make_torchrl_env("random-size", seed=0, action_repeat=10)
td = env.rollout(100, break_when_any_done=False)
td["next", "follower", "reward"]  # shape (100, 8, 1)
```

One group, `"follower"`, holds every *possible* agent (`follower_1 .. follower_M`,
`M = scenario.max_followers`), so the tensors have a fixed shape `(M, ...)` even in
`random-size`, where an episode has `N <= M` of them. The settings, and why:

* `use_mask=True`: the group gets a `"mask"` entry, True for the agents of the episode.
  `random-size` needs it (without it TorchRL raises on agents that are absent from a step);
  the other scenarios get it too, all True, so every scenario has the same keys. The mask in
  `td["follower", "mask"]` is that of the agents that act at that step. The one in
  `td["next", "follower", "mask"]` is all False on the last step of an episode (the env
  empties `env.agents` at the end, as PettingZoo's API says).
* `done_on_any=False`: the episode's `done`/`terminated`/`truncated` are the *all* of the
  agents' flags, not the *any*. TorchRL marks absent agents done at every step, so with *any* a
  `random-size` episode of fewer than `M` followers would end after one step. Every
  follower of a platoon ends at once (horizon: truncated; divergence: terminated), so for the
  fixed-size scenarios *all* and *any* are the same.
* [`PlatoonPettingZooWrapper`][baselines.rl.torchrl_env.PlatoonPettingZooWrapper] pads the reset:
  `PettingZooWrapper` reads an observation and an info for every possible agent at reset (a
  `KeyError: 'follower_7'` on a `random-size` episode of 6, in torchrl 0.11.1 and still in 0.15.0);
  the agents absent from the episode get zeros there (within the observation space), as they get
  from TorchRL at every step.
* `categorical_actions` is irrelevant (continuous actions); the action spec is the env's
  `Box(-1, 1, (1,))` per agent. TorchRL sends an action for every possible agent; the env
  ignores those of agents absent from the episode.
* `return_state`: off by default; on, `td["state"]` is `env.state()` (every vehicle's
  position and velocity, zero-padded to `M`), the global state a centralized critic can use.

Rewards are the env's (float64) as float32, per agent, `td["next", "follower", "reward"]`;
absent agents get 0. Only torchrl (and tensordict, torch) is imported here, never at
`import baselines` time.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from torchrl.envs import PettingZooWrapper

from platoon_env import platoon_v0

GROUP = "follower"
"""TorchRL's group name for the followers (its default grouping of `follower_<i>` agents)."""


class PlatoonPettingZooWrapper(PettingZooWrapper):
    """`PettingZooWrapper` whose reset fills in the possible agents absent from the episode.

    Their observation is zeros of the observation space's shape and dtype, their info zeros
    shaped like a live agent's. Everything else is `PettingZooWrapper`'s; build it with
    `use_mask=True, done_on_any=False`
    ([`make_torchrl_env`][baselines.rl.torchrl_env.make_torchrl_env] does).
    """

    def _reset_parallel(self, **kwargs: Any) -> tuple[dict, dict]:
        observations, infos = self._env.reset(**kwargs)
        missing = [agent for agent in self.possible_agents if agent not in observations]
        if missing:
            template = next(iter(infos.values()), {})
            for agent in missing:
                space = self.observation_space(agent)
                observations[agent] = np.zeros(space.shape, dtype=space.dtype)
                infos[agent] = {key: np.zeros_like(value) for key, value in template.items()}
        return observations, infos


def make_torchrl_env(
    scenario: str = "paper",
    *,
    seed: int | None = None,
    device: Any = "cpu",
    return_state: bool = False,
    **env_kwargs: Any,
) -> PlatoonPettingZooWrapper:
    """A TorchRL env of `platoon_v0.parallel_env(scenario=scenario, **env_kwargs)`.

    `env_kwargs` are the env's own keywords (`action_repeat`, `horizon`, `max_cycles`,
    scenario overrides...). `seed` seeds the first reset (TorchRL resets at construction);
    later resets continue the env's generator, as the bare env's do.
    """
    return PlatoonPettingZooWrapper(
        env=platoon_v0.parallel_env(scenario=scenario, **env_kwargs),
        use_mask=True,
        done_on_any=False,
        categorical_actions=True,
        return_state=return_state,
        seed=seed,
        device=device,
    )


__all__ = ["GROUP", "PlatoonPettingZooWrapper", "make_torchrl_env"]
