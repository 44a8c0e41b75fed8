"""Adapters that make a [`PlatoonPolicy`][baselines.policy.PlatoonPolicy] of what a user has.

The benchmark runs [`PlatoonPolicy`][baselines.policy.PlatoonPolicy] objects: batched `act`
on observations of shape `(B, N, obs_dim)` returning actions `(B, N, 1)` in `[-1, 1]` (the env
scales them by `u_max`), and `reset_platoons` at every episode start. What else it takes, and
how:

- a `PlatoonPolicy` instance: used as it is (one instance for every task, reset per episode);
- a function `obs -> actions` on batched observations:
  [`CallablePolicy`][baselines.benchmark.adapters.CallablePolicy];
- a stable-baselines3 model (`PPO`, `SAC`, ...):
  [`SB3ModelPolicy`][baselines.benchmark.adapters.SB3ModelPolicy];
- a TorchRL / tensordict policy module:
  [`TorchRLPolicy`][baselines.benchmark.adapters.TorchRLPolicy];
- a factory (a class, or a function with no arguments) returning any of these: called once
  per task, its result adapted.

[`as_policy`][baselines.benchmark.adapters.as_policy] picks the adapter by type; a function
with one required argument is an `obs -> actions` function, one with none is a factory.
Stable-baselines3, torch and tensordict are imported only to adapt their own objects.
"""

from __future__ import annotations

import inspect
import sys
from collections.abc import Callable
from typing import Any

import numpy as np

from baselines.policy import PlatoonPolicy
from platoon_env.parameters import KnownParameters, PlantParameters

BatchedFunction = Callable[[np.ndarray], Any]
"""`obs (B, N, obs_dim) -> actions (B, N, 1)`."""


class CallablePolicy(PlatoonPolicy):
    """A stateless function on batched observations as a policy.

    Parameters
    ----------
    function
        `function(obs)` with `obs` of shape `(B, N, obs_dim)` (float32) returns actions of
        shape `(B, N, 1)` in `[-1, 1]` (a numpy array or anything `numpy.asarray` takes). It
        is called with every platoon's observation at once and must keep no state between
        calls (use a `PlatoonPolicy` for that: it is reset at every episode start).
    decision_period
        Control periods between two decisions (a policy trained with an action repeat of `k`
        decides every `k` periods and holds its action in between; the benchmark steps at the
        control period).
    name
        Shown in error messages (default: the function's qualified name).
    """

    def __init__(self, function: BatchedFunction, decision_period: int = 1, name: str = ""):
        if not callable(function):
            raise TypeError(f"function must be callable, got {type(function).__name__}")
        if isinstance(decision_period, bool) or not isinstance(decision_period, int):
            raise TypeError(f"decision_period must be an int, got {decision_period!r}")
        if decision_period < 1:
            raise ValueError(f"decision_period must be >= 1, got {decision_period}")
        self.function = function
        self.decision_period = decision_period
        self.name = name or getattr(function, "__qualname__", type(function).__name__)
        self._counter: np.ndarray | None = None
        self._held: np.ndarray | None = None

    def reset_platoons(
        self,
        known: KnownParameters,
        plant: PlantParameters | None = None,
        index: np.ndarray | None = None,
        seed: int | None = None,
    ) -> None:
        self.check_layout(known)
        b, n = np.shape(known.b1)
        if index is None or self._held is None or self._held.shape[:2] != (b, n):
            self._counter = np.zeros(b, dtype=np.int64)
            self._held = np.zeros((b, n, 1), dtype=np.float32)
        else:
            self._counter[index] = 0

    def check_layout(self, known: KnownParameters) -> None:
        """Raise `ValueError` if the policy cannot read this observation layout (the default
        reads any)."""

    def decide(self, obs: np.ndarray) -> np.ndarray:
        """The function's actions for observations `(M, N, obs_dim)`, checked: `(M, N, 1)`,
        float32."""
        actions = np.asarray(self.function(obs), dtype=np.float32)
        expected = (*obs.shape[:-1], 1)
        if actions.shape != expected:
            raise ValueError(
                f"{self.name} returned actions of shape {actions.shape} for observations of "
                f"shape {obs.shape}; expected {expected}"
            )
        return actions

    def act(self, obs: np.ndarray) -> np.ndarray:
        obs = np.asarray(obs, dtype=np.float32)
        if self._held is None or self._counter is None:
            self._start(obs)
        assert self._held is not None and self._counter is not None
        if obs.shape[:2] != self._held.shape[:2]:
            raise ValueError(
                f"observations of shape {obs.shape} for a policy reset for "
                f"{self._held.shape[0]} platoons of {self._held.shape[1]} followers"
            )
        due = self._counter == 0
        if due.all():
            self._held = self.decide(obs)
        elif due.any():
            self._held[due] = self.decide(obs[due])
        self._counter = (self._counter + 1) % self.decision_period
        return self._held.copy()

    def _start(self, obs: np.ndarray) -> None:
        # `act` before any reset (a loop over a plain env): decide now, as after a reset.
        b, n = obs.shape[:2]
        self._counter = np.zeros(b, dtype=np.int64)
        self._held = np.zeros((b, n, 1), dtype=np.float32)


class SB3ModelPolicy(CallablePolicy):
    """A stable-baselines3 model (`PPO`, `SAC`, `TD3`, ... or its `.policy`) as a policy.

    The model acts on one follower's observation (`observation_space.shape == (obs_dim,)`),
    shared by every follower, as [`PlatoonVecEnv`][baselines.rl.sb3_adapter.PlatoonVecEnv]
    trains it: the batch `(B, N, obs_dim)` goes to `model.predict` as `B N` rows.

    Parameters
    ----------
    model
        An SB3 algorithm or policy (anything with `predict` and `observation_space`).
    deterministic
        The mean action (default) rather than a sample.
    decision_period
        The action repeat it was trained with (see
        [`CallablePolicy`][baselines.benchmark.adapters.CallablePolicy]).
    normalize
        The observation normalization of training, e.g. a `VecNormalize`'s `normalize_obs`
        (`None`: raw observations).
    """

    def __init__(
        self,
        model: Any,
        deterministic: bool = True,
        decision_period: int = 1,
        normalize: Callable[[np.ndarray], np.ndarray] | None = None,
    ):
        if not callable(getattr(model, "predict", None)):
            raise TypeError(f"an SB3 model has a predict method; got {type(model).__name__}")
        shape = getattr(getattr(model, "observation_space", None), "shape", None)
        if shape is None or len(shape) != 1:
            raise ValueError(
                f"the SB3 model must observe one follower (observation shape (obs_dim,)), "
                f"got {shape}"
            )
        self.model = model
        self.obs_dim = int(shape[0])
        self.deterministic = deterministic
        self.normalize = normalize
        super().__init__(self._predict, decision_period, name=type(model).__name__)

    def check_layout(self, known: KnownParameters) -> None:
        if known.layout.size != self.obs_dim:
            raise ValueError(
                f"the SB3 model observes {self.obs_dim} values per follower; this task's "
                f"observation has {known.layout.size} ({known.layout.slots} neighbour slots)"
            )

    def _predict(self, obs: np.ndarray) -> np.ndarray:
        rows = obs.reshape(-1, obs.shape[-1])
        if self.normalize is not None:
            rows = np.asarray(self.normalize(rows), dtype=np.float32)
        actions, _ = self.model.predict(rows, deterministic=self.deterministic)
        return np.asarray(actions).reshape(*obs.shape[:-1], 1)


class TorchRLPolicy(CallablePolicy):
    """A TorchRL policy module (a `TensorDictModule`, `ProbabilisticActor`, ...) as a policy.

    The module reads the observation where TorchRL's env of this project puts it
    ([`baselines.rl.torchrl_env`][baselines.rl.torchrl_env]): `("follower", "observation")`,
    shape `(B, N, obs_dim)`, and `("follower", "mask")` (True for the followers of the
    episode) if it asks for it; it writes `("follower", "action")`, shape `(B, N, 1)`. It runs
    under `torch.no_grad()` with TorchRL's deterministic exploration type unless
    `deterministic=False`.

    Parameters
    ----------
    module
        The policy module.
    observation_key
        Where it reads the observation.
    action_key
        Where it writes the action.
    deterministic
        Mean actions (TorchRL's `ExplorationType.DETERMINISTIC`) rather than samples.
    decision_period
        The action repeat it was trained with (see
        [`CallablePolicy`][baselines.benchmark.adapters.CallablePolicy]).
    """

    def __init__(
        self,
        module: Any,
        observation_key: tuple[str, str] = ("follower", "observation"),
        action_key: tuple[str, str] = ("follower", "action"),
        deterministic: bool = True,
        decision_period: int = 1,
    ):
        if not callable(module):
            raise TypeError(f"a TorchRL module is callable; got {type(module).__name__}")
        self.module = module
        self.observation_key = tuple(observation_key)
        self.action_key = tuple(action_key)
        self.mask_key = (*self.observation_key[:-1], "mask")
        self.deterministic = deterministic
        self._active: np.ndarray | None = None
        super().__init__(self._forward, decision_period, name=type(module).__name__)

    def reset_platoons(
        self,
        known: KnownParameters,
        plant: PlantParameters | None = None,
        index: np.ndarray | None = None,
        seed: int | None = None,
    ) -> None:
        super().reset_platoons(known, plant, index, seed)
        self._active = np.array(known.active_followers, dtype=bool)

    def _forward(self, obs: np.ndarray) -> np.ndarray:
        import torch
        from tensordict import TensorDict
        from torchrl.envs.utils import ExplorationType, set_exploration_type

        data = {self.observation_key: torch.as_tensor(obs)}
        in_keys = [k if isinstance(k, tuple) else (k,) for k in getattr(self.module, "in_keys", [])]
        if self.mask_key in in_keys:
            active = self._active
            if active is None or active.shape != obs.shape[:2]:
                active = np.ones(obs.shape[:2], dtype=bool)
            data[self.mask_key] = torch.as_tensor(active)
        td = TensorDict(data, batch_size=[obs.shape[0]])
        mode = ExplorationType.DETERMINISTIC if self.deterministic else ExplorationType.RANDOM
        with torch.no_grad(), set_exploration_type(mode):
            out = self.module(td)
        return out.get(self.action_key).detach().cpu().numpy()


def _is_instance_of(obj: Any, module: str, path: str) -> bool:
    """`isinstance(obj, module.path)` if `module` is imported (an object of a library that is
    not imported is not one of its objects: nothing is imported here)."""
    if module not in sys.modules:
        return False
    import importlib

    owner, _, name = path.rpartition(".")
    try:
        cls = getattr(importlib.import_module(owner), name)
    except (ImportError, AttributeError):
        return False
    return isinstance(obj, cls)


def is_sb3_model(obj: Any) -> bool:
    """Whether `obj` is a stable-baselines3 algorithm or policy."""
    return _is_instance_of(
        obj, "stable_baselines3", "stable_baselines3.common.base_class.BaseAlgorithm"
    ) or _is_instance_of(obj, "stable_baselines3", "stable_baselines3.common.policies.BasePolicy")


def is_torchrl_module(obj: Any) -> bool:
    """Whether `obj` is a tensordict module (TorchRL's policies are)."""
    return _is_instance_of(obj, "tensordict", "tensordict.nn.TensorDictModuleBase")


def required_positional(function: Callable[..., Any]) -> int | None:
    """How many positional arguments `function` needs (`None` if its signature is unknown)."""
    try:
        signature = inspect.signature(function)
    except (TypeError, ValueError):
        return None
    kinds = (inspect.Parameter.POSITIONAL_ONLY, inspect.Parameter.POSITIONAL_OR_KEYWORD)
    return sum(
        1
        for p in signature.parameters.values()
        if p.kind in kinds and p.default is inspect.Parameter.empty
    )


def adapt(obj: Any, name: str = "") -> PlatoonPolicy:
    """A policy of an object that *is* one (not a factory): a `PlatoonPolicy`, an SB3 model, a
    TorchRL module or a function `obs -> actions`; `TypeError` otherwise."""
    if isinstance(obj, PlatoonPolicy):
        return obj
    if is_sb3_model(obj):
        return SB3ModelPolicy(obj)
    if is_torchrl_module(obj):
        return TorchRLPolicy(obj)
    if callable(obj) and not isinstance(obj, type) and required_positional(obj) == 1:
        return CallablePolicy(obj)
    raise TypeError(
        f"{name or 'the policy'} is a {type(obj).__name__}: give a PlatoonPolicy, a function "
        "obs (B, N, obs_dim) -> actions (B, N, 1), an SB3 model, a TorchRL module, or a "
        "factory with no arguments that returns one"
    )


def is_factory(obj: Any) -> bool:
    """Whether `obj` is called with no arguments to make the policy: a class, or a function
    with no required argument (a `PlatoonPolicy` instance never is)."""
    if isinstance(obj, PlatoonPolicy) or is_sb3_model(obj) or is_torchrl_module(obj):
        return False
    if isinstance(obj, type):
        return True
    return callable(obj) and required_positional(obj) == 0


def as_policy(obj: Any, name: str = "") -> PlatoonPolicy:
    """A [`PlatoonPolicy`][baselines.policy.PlatoonPolicy] of `obj`: called first if it is a
    factory (a class or a function with no required argument), then adapted (see the module
    docs). `TypeError` names what it got."""
    if is_factory(obj):
        obj = obj()
    return adapt(obj, name)
