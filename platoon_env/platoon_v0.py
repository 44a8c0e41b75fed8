"""`platoon_v0`: the PettingZoo module of the platoon environment.

Follows PettingZoo's convention (`from platoon_env import platoon_v0`):

```python
env = platoon_v0.parallel_env(scenario="paper")      # ParallelEnv
aec = platoon_v0.env(scenario="paper")               # AEC, order-enforced
raw = platoon_v0.raw_env(scenario="paper")           # AEC without wrappers
vec = platoon_v0.vector_env(1024, scenario="random") # 1024 platoons as arrays
```

"""

from __future__ import annotations

from typing import Any

from pettingzoo.utils import wrappers
from pettingzoo.utils.conversions import parallel_to_aec

from platoon_env.env import PlatoonParallelEnv
from platoon_env.vector_env import PlatoonVectorEnv


def parallel_env(**kwargs: Any) -> PlatoonParallelEnv:
    """The ParallelEnv; keywords as [`PlatoonParallelEnv`][platoon_env.env.PlatoonParallelEnv]."""
    return PlatoonParallelEnv(**kwargs)


def raw_env(**kwargs: Any):
    """The AEC version through PettingZoo's `parallel_to_aec` converter."""
    return parallel_to_aec(parallel_env(**kwargs))


def env(**kwargs: Any):
    """The AEC version wrapped in PettingZoo's `OrderEnforcingWrapper`."""
    return wrappers.OrderEnforcingWrapper(raw_env(**kwargs))


def vector_env(num_envs: int, **kwargs: Any) -> PlatoonVectorEnv:
    """`num_envs` platoons stepped together (the batched fast path); keywords as
    [`PlatoonVectorEnv`][platoon_env.vector_env.PlatoonVectorEnv]."""
    return PlatoonVectorEnv(num_envs, **kwargs)


__all__ = ["PlatoonParallelEnv", "PlatoonVectorEnv", "env", "parallel_env", "raw_env", "vector_env"]
