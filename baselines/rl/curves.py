"""Deterministic evaluation of a learned policy on the true episode, for learning curves.

[`evaluate_episode`][baselines.rl.curves.evaluate_episode] runs a policy (anything with
`reset(env, seed)` and batched `act(obs (B, N, D)) -> (B, N, 1)`, e.g.
[`RLlibPolicy`][baselines.rl.rllib_policy.RLlibPolicy]) in the env at its control period
(`action_repeat = 1`) over the full horizon (40 s by default) with
[`platoon_env.recording.record_episode`][platoon_env.recording.record_episode]; a learned policy
holds each decision over its own decision period. The numbers are the env's own reward and
[`platoon_env.metrics`][platoon_env.metrics]:

```python
from baselines import make_policy
evaluate_episode(make_policy("mrac"), EnvOptions(scenario="paper"))
# {'agent_return': -5.1..., 'tracking_iae': 2.96..., 'diverged': 0.0, 'end_time': 40.0}
```

`agent_return` is the mean over followers of their episode returns (the terminal reward of a
diverging step included), `tracking_iae` the mean over followers of `int |x_i - x_0| dt`
(over the time simulated: it is small for an early divergence, so read it with `diverged`).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from baselines.rl.env_options import EnvOptions
from platoon_env.metrics import tracking_iae
from platoon_env.recording import record_episode

EVAL_FIELDS = ("agent_return", "tracking_iae", "diverged", "end_time")
"""The keys of [`evaluate_episode`][baselines.rl.curves.evaluate_episode]'s result."""


def evaluate_episode(
    policy: Any, options: EnvOptions, seed: int = 0, horizon: float = 40.0
) -> dict[str, float]:
    """One deterministic episode of `policy` in `options`' scenario at the control period
    (`action_repeat = 1`, `horizon` seconds); see the module docstring."""
    env = options.parallel_env(action_repeat=1, horizon=horizon)
    try:
        trajectory = record_episode(env, policy, seed=seed)
    finally:
        env.close()
    returns = trajectory.rewards[0].sum(axis=0)  # (N,)
    return {
        "agent_return": float(np.mean(returns)),
        "tracking_iae": tracking_iae(trajectory.time, trajectory.states[0]),
        "diverged": float(trajectory.diverged[0]),
        "end_time": float(trajectory.end_time[0]),
    }


__all__ = ["EVAL_FIELDS", "evaluate_episode"]
