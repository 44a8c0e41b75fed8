"""The policy registry: every controller and learned agent by name (`make_policy`).

Controllers ([`baselines.controllers`][baselines.controllers]) and learned-agent loaders
([`baselines.rl.agents`][baselines.rl.agents]) register into it; it imports none of them, so nothing
imports back. Scripts and users look policies up with
[`make_policy`][baselines.registry.make_policy] only:

```python
from baselines import make_policy

policy = make_policy("mrac", seed=0)
```

"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from baselines.policy import PlatoonPolicy

_REGISTRY: dict[str, Callable[..., PlatoonPolicy]] = {}
_PREFIXES: dict[str, Callable[..., PlatoonPolicy]] = {}


def register_policy(
    name: str, factory: Callable[..., PlatoonPolicy], overwrite: bool = False
) -> None:
    """Make `make_policy(name, **kwargs)` return `factory(**kwargs)`.

    Raises `ValueError` if the name is taken (unless `overwrite`) or not a non-empty string.
    """
    if not isinstance(name, str) or not name:
        raise ValueError(f"policy name must be a non-empty string, got {name!r}")
    if not callable(factory):
        raise ValueError(f"factory for {name!r} must be callable")
    if name in _REGISTRY and not overwrite:
        raise ValueError(f"policy {name!r} is already registered (pass overwrite=True)")
    _REGISTRY[name] = factory


def register_policy_prefix(
    prefix: str, factory: Callable[..., PlatoonPolicy], overwrite: bool = False
) -> None:
    """Make `make_policy(prefix + rest, **kwargs)` return `factory(rest, **kwargs)`.

    For families of policies named by a path or an id, e.g. `"sb3:runs/ppo"`. Exact names
    registered with [`register_policy`][baselines.registry.register_policy] win over prefixes.
    """
    if not isinstance(prefix, str) or not prefix:
        raise ValueError(f"policy prefix must be a non-empty string, got {prefix!r}")
    if not callable(factory):
        raise ValueError(f"factory for prefix {prefix!r} must be callable")
    if prefix in _PREFIXES and not overwrite:
        raise ValueError(f"policy prefix {prefix!r} is already registered (pass overwrite=True)")
    _PREFIXES[prefix] = factory


def available_policies() -> list[str]:
    """Registered policy names (prefixes end in `...`)."""
    return sorted(_REGISTRY) + sorted(f"{p}..." for p in _PREFIXES)


def make_policy(name: str, **kwargs: Any) -> PlatoonPolicy:
    """A new policy by name (see [`baselines.controllers`][baselines.controllers] and
    [`register_policy`][baselines.registry.register_policy]).

    `kwargs` go to the factory: for the MRAC names any [`MRACConfig`][baselines.mrac.MRACConfig]
    field and `seed`; for `nominal` `a1, a2, b1, seed`.
    """
    if not isinstance(name, str):
        raise TypeError(f"policy name must be a string, got {type(name).__name__}")
    if name in _REGISTRY:
        factory, args = _REGISTRY[name], ()
    else:
        match = [p for p in _PREFIXES if name.startswith(p)]
        if not match:
            raise ValueError(f"unknown policy {name!r}; choose one of {available_policies()}")
        prefix = max(match, key=len)
        factory, args = _PREFIXES[prefix], (name[len(prefix) :],)
    try:
        return factory(*args, **kwargs)
    except TypeError as err:
        raise ValueError(f"bad arguments for policy {name!r}: {err}") from None


def resolve_policy(policy: str | PlatoonPolicy) -> PlatoonPolicy:
    """A [`PlatoonPolicy`][baselines.policy.PlatoonPolicy] from a registry name or an instance
    (returned as is)."""
    if isinstance(policy, PlatoonPolicy):
        return policy
    if not isinstance(policy, str):
        raise ValueError(f"a policy must be a registry name or a PlatoonPolicy, got {policy!r}")
    return make_policy(policy)
