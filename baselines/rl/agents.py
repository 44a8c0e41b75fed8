"""Learned agents in the policy registry: the shipped agents by name, `sb3:<run>`,
`torchrl:<run>` and `rllib:<checkpoint>`.

The shipped agents are those listed in `agents/manifest.json` with their files' SHA-256
(checked when one is made): a folder dropped into `agents/` registers nothing. `sb3:<run>`
and `torchrl:<run>` load a run directory in the safe format; an SB3-native one
(`model.zip`) and every RLlib checkpoint hold pickles, so they load only with
`trust_checkpoint=True`, the one trust switch (`--trust-checkpoint` in the scripts).

A missing optional dependency is one line naming the install command
([`baselines.extras`][baselines.extras]).

Registering imports no RL library: the factories load an agent (and import stable-baselines3,
torch or Ray) only when [`baselines.make_policy`][baselines.registry.make_policy] asks for one.
"""

from __future__ import annotations

from typing import Any

from baselines.extras import missing_extra
from baselines.policy import PlatoonPolicy
from baselines.registry import register_policy, register_policy_prefix
from baselines.rl.cards import shipped_agents


def _sb3_loader(what: str) -> Any:
    try:
        from baselines.rl.sb3_policy import load_agent
    except ModuleNotFoundError as err:
        raise missing_extra(err, what) from err
    return load_agent


def _shipped(name: str):
    def make(deterministic: bool = True, seed: int | None = None) -> PlatoonPolicy:
        return _sb3_loader(f"policy {name!r}")(name, deterministic)

    return make


def _sb3_run(
    path: str,
    deterministic: bool = True,
    seed: int | None = None,
    trust_checkpoint: bool = False,
) -> PlatoonPolicy:
    if not path:
        raise ValueError("an SB3 run is named 'sb3:<run directory>', got 'sb3:'")
    return _sb3_loader(f"policy 'sb3:{path}'")(f"sb3:{path}", deterministic, trust_checkpoint)


def _torchrl_run(path: str, seed: int | None = None) -> PlatoonPolicy:
    if not path:
        raise ValueError("a TorchRL agent is named 'torchrl:<run directory>', got 'torchrl:'")
    try:
        from baselines.rl.torchrl_agent import load_torchrl_agent
    except ModuleNotFoundError as err:
        raise missing_extra(err, f"policy 'torchrl:{path}'", "torchrl") from err
    return load_torchrl_agent(path)


def _rllib_checkpoint(
    path: str, seed: int | None = None, trust_checkpoint: bool = False
) -> PlatoonPolicy:
    if not path:
        raise ValueError("an RLlib policy is named 'rllib:<checkpoint path>', got 'rllib:'")
    try:
        from baselines.rl.rllib_policy import RLlibPolicy
    except ModuleNotFoundError as err:
        raise missing_extra(err, f"policy 'rllib:{path}'", "rllib") from err
    return RLlibPolicy(path, trust_checkpoint=trust_checkpoint)


def register_learned_agents() -> None:
    """Register every shipped agent of the manifest and the `sb3:` / `torchrl:` /
    `rllib:` prefixes."""
    for name in shipped_agents():
        register_policy(name, _shipped(name), overwrite=True)
    register_policy_prefix("sb3:", _sb3_run, overwrite=True)
    register_policy_prefix("torchrl:", _torchrl_run, overwrite=True)
    register_policy_prefix("rllib:", _rllib_checkpoint, overwrite=True)


register_learned_agents()
