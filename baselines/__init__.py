"""The baselines of platoon-env: the paper's MRAC and comparison controllers (this package's
top level) and the adapters to RL libraries ([`baselines.rl`][baselines.rl]).

Every policy, controller or learned agent, is made by name:

```python
from baselines import make_policy

policy = make_policy("mrac", seed=0)       # or "oracle", "ppo-1", "sb3:runs/<run>", ...
```

The package re-exports the policy interface [`PlatoonPolicy`][baselines.policy.PlatoonPolicy] and
the registry's [`make_policy`][baselines.registry.make_policy],
[`available_policies`][baselines.registry.available_policies],
[`register_policy`][baselines.registry.register_policy],
[`register_policy_prefix`][baselines.registry.register_policy_prefix] and
[`resolve_policy`][baselines.registry.resolve_policy] (documented in their modules). Importing
the package registers the controllers ([`baselines.controllers`][baselines.controllers])
and the learned agents ([`baselines.rl.agents`][baselines.rl.agents], without importing any RL
library).
"""

from baselines import controllers as _controllers  # noqa: F401 (registers the controllers)
from baselines.policy import PlatoonPolicy
from baselines.registry import (
    available_policies,
    make_policy,
    register_policy,
    register_policy_prefix,
    resolve_policy,
)
from baselines.rl import agents as _agents  # noqa: F401 (registers the learned agents)

__all__ = [
    "PlatoonPolicy",
    "available_policies",
    "make_policy",
    "register_policy",
    "register_policy_prefix",
    "resolve_policy",
]
