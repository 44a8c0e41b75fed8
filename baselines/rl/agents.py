"""Learned agents in the policy registry: the shipped agents by name, ``sb3:<run>`` and
``rllib:<checkpoint>``.

Registering imports no RL library: the factories load an agent (and import stable-baselines3,
torch or Ray) only when :func:`baselines.make_policy` asks for one.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from baselines.policy import PlatoonPolicy
from baselines.registry import register_policy, register_policy_prefix
from baselines.rl.sb3_policy import AGENTS_DIR, SB3Policy, shipped_agents


def _shipped(path: Path):
    def make(deterministic: bool = True, seed: int | None = None) -> SB3Policy:
        return SB3Policy.load(path, deterministic)

    return make


def _sb3_run(path: str, deterministic: bool = True, seed: int | None = None) -> SB3Policy:
    return SB3Policy.load(path, deterministic)


def _rllib_checkpoint(path: str, seed: int | None = None, **kwargs: Any) -> PlatoonPolicy:
    if not path:
        raise ValueError("an RLlib policy is named 'rllib:<checkpoint path>', got 'rllib:'")
    if kwargs:
        raise ValueError(f"an RLlib policy takes no arguments, got {sorted(kwargs)}")
    try:
        from baselines.rl.rllib_policy import RLlibPolicy
    except ImportError as err:
        raise ValueError(
            f"policy 'rllib:{path}' needs Ray RLlib: pip install -e '.[rllib]' ({err})"
        ) from None
    return RLlibPolicy(path)


def register_learned_agents() -> None:
    """Register every shipped agent (``agents/<name>/``) and the ``sb3:`` / ``rllib:`` prefixes."""
    for name in shipped_agents():
        register_policy(name, _shipped(AGENTS_DIR / name), overwrite=True)
    register_policy_prefix("sb3:", _sb3_run, overwrite=True)
    register_policy_prefix("rllib:", _rllib_checkpoint, overwrite=True)


register_learned_agents()
