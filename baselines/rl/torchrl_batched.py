"""`B` platoons as one TorchRL env: an `EnvBase` of batch size `[B]` over the batched engine.

```python
from baselines.rl.torchrl_batched import PlatoonTorchRLEnv
from platoon_env.suite import training_seeds

env = PlatoonTorchRLEnv(1024, "random-size", seed=training_seeds(0, 1024), action_repeat=10)
td = env.rollout(400, break_when_any_done=False)  # auto-resets ended platoons
td["next", "follower", "reward"]  # shape (1024, 400, 8, 1)
```

It is to [`PlatoonVectorEnv`][platoon_env.vector_env.PlatoonVectorEnv] what TorchRL's
`VmasEnv` is to VMAS: every call steps all `B` platoons with one call of the batched env,
tensors in and out, no loop over platoons or agents. The keys (`N` = the scenario's largest
platoon, `d` the observation size):

| key | shape | |
|---|---|---|
| `("follower", "observation")` | `(B, N, d)` float32 | the observation, in its `Box` |
| `("follower", "mask")` | `(B, N)` bool | the live followers of each platoon's episode |
| `("follower", "done")`, `"terminated"`, `"truncated"` | `(B, N, 1)` bool | per follower |
| `"state"` (with `return_state=True`) | `(B, 2 (N + 1))` float32 | every vehicle's `p, v` |
| `("follower", "action")` | `(B, N, 1)` float32 | in `[-1, 1]` (clipped by the env) |
| `("follower", "reward")` | `(B, N, 1)` float32 | the env's reward (0 for padding) |
| `"done"`, `"terminated"`, `"truncated"` | `(B, 1)` bool | per platoon |

**One reset key.** The done spec holds only the platoon's flags, so the env has the single
reset key `"_reset"` of shape `(B, 1)` (TorchRL's partial resets) and TorchRL's transforms
that need one (`CatFrames`, `RewardSum`, `StepCounter`, ...) work. Every follower of a platoon
ends together (horizon: truncated, divergence: terminated), so the per-follower flags are the
platoon's, given as observations for the multi-agent losses (`loss.set_keys(done=("follower",
"done"), ...)`), as TorchRL's multi-agent tutorials expand VMAS's. The padding of a smaller
platoon (`random-size`: `mask` False) has zero observations and rewards, is always `done` and
`terminated` (a loss that bootstraps stops there) and its actions are ignored.

**Resets.** The batched env runs with `autoreset_mode` `DISABLED`: a platoon that ends
returns its last observation in `"next"` and TorchRL resets it (`"_reset"`), as its collectors
and `rollout` do; its next episode draws from its own generator, as the batched env's
auto-reset would, so a rollout here is step for step the bare batched env's (tested bitwise on
every suite task).

**Seeds.** `seed` is a list of `B` platoon seeds (`platoon_env.suite.training_seeds(run_seed,
B)` for a training run), an int `s` (platoon `b` gets `s + b`, as
`PlatoonVectorEnv.reset(seed=s)`), or None (fresh entropy per platoon). `set_seed(s)` seeds the
platoons `s + b` for the next reset and returns `s + B`, so the workers of a `SerialEnv` or
`ParallelEnv` seeded with `set_seed` draw disjoint blocks;
[`worker_env_fns`][baselines.rl.torchrl_batched.worker_env_fns] gives each worker its own block
of a run's training seeds without any `set_seed`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from functools import partial
from typing import Any

import numpy as np
import torch
from gymnasium.vector import AutoresetMode
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from baselines.rl.torchrl_env import GROUP
from platoon_env.config import integer
from platoon_env.suite import training_seeds
from platoon_env.vector_env import PlatoonVectorEnv

OBS = (GROUP, "observation")
MASK = (GROUP, "mask")
ACTION = (GROUP, "action")
REWARD = (GROUP, "reward")


class PlatoonTorchRLEnv(EnvBase):
    """`num_envs` platoons of `scenario` as a TorchRL env of batch size `[num_envs]`.

    Parameters
    ----------
    num_envs : int
        Platoons `B` stepped together.
    scenario : str
        A named scenario (or what `PlatoonVectorEnv` accepts).
    seed : list of int, int or None
        Platoon seeds of the first reset (see the module docs).
    device : torch device
        Where the tensors are (the env itself runs in numpy on the CPU).
    return_state : bool
        Add `"state"`, every vehicle's position and velocity (a centralized critic's input).
    dtype : float64 or float32
        Precision of the batched env's simulation (observations and rewards are float32 here).
    **env_kwargs
        The batched env's keywords (`action_repeat`, `horizon`, `max_cycles`, scenario
        overrides, ...; `platoon_env.suite.Suite.env_kwargs` gives a task's).
    """

    _batch_locked = True

    def __init__(
        self,
        num_envs: int,
        scenario: Any = "paper",
        *,
        seed: int | Sequence[int] | None = None,
        device: Any = "cpu",
        return_state: bool = False,
        dtype: Any = np.float64,
        **env_kwargs: Any,
    ):
        if "autoreset_mode" in env_kwargs:
            raise ValueError("autoreset_mode is the env's own (TorchRL resets ended platoons)")
        self._env = PlatoonVectorEnv(
            num_envs, scenario, dtype=dtype, autoreset_mode=AutoresetMode.DISABLED, **env_kwargs
        )
        super().__init__(device=device, batch_size=torch.Size([self._env.num_envs]))
        self.return_state = bool(return_state)
        self._bound = float(self._env.config.divergence_bound)
        self._make_specs()
        self._seeds: list[int | None] | None = None  # seeds for the next reset
        if seed is not None:
            self._set_seed(seed)

    # -- specs -----------------------------------------------------------------------------------
    def _make_specs(self) -> None:
        env = self._env
        b, n = env.num_envs, env.n_agents
        space = env.single_agent_observation_space
        d = space.shape[0]
        low = torch.as_tensor(space.low).expand(b, n, d).clone()
        high = torch.as_tensor(space.high).expand(b, n, d).clone()

        def flag(*shape: int) -> Categorical:
            return Categorical(2, shape=shape, dtype=torch.bool, device=self.device)

        group = Composite(
            observation=Bounded(
                low, high, shape=(b, n, d), dtype=torch.float32, device=self.device
            ),
            mask=flag(b, n),
            done=flag(b, n, 1),
            terminated=flag(b, n, 1),
            truncated=flag(b, n, 1),
            shape=(b, n),
            device=self.device,
        )
        observation = Composite({GROUP: group}, shape=(b,), device=self.device)
        if self.return_state:
            observation["state"] = Bounded(
                -self._bound,
                self._bound,
                shape=(b, 2 * (n + 1)),
                dtype=torch.float32,
                device=self.device,
            )
        self.observation_spec = observation
        self.action_spec = Composite(
            {
                GROUP: Composite(
                    action=Bounded(
                        -1.0, 1.0, shape=(b, n, 1), dtype=torch.float32, device=self.device
                    ),
                    shape=(b, n),
                    device=self.device,
                )
            },
            shape=(b,),
            device=self.device,
        )
        self.reward_spec = Composite(
            {
                GROUP: Composite(
                    reward=Unbounded(shape=(b, n, 1), dtype=torch.float32, device=self.device),
                    shape=(b, n),
                    device=self.device,
                )
            },
            shape=(b,),
            device=self.device,
        )
        self.done_spec = Composite(
            done=flag(b, 1), terminated=flag(b, 1), truncated=flag(b, 1), shape=(b,)
        )

    # -- read-outs -------------------------------------------------------------------------------
    @property
    def num_envs(self) -> int:
        """Platoons `B`."""
        return self._env.num_envs

    @property
    def n_agents(self) -> int:
        """Follower entries `N` per platoon (the scenario's largest platoon)."""
        return self._env.n_agents

    @property
    def group_map(self) -> dict[str, list[str]]:
        """The one group, `"follower"`, of every possible follower (TorchRL's MARL grouping)."""
        return {GROUP: list(self._env.possible_agents)}

    @property
    def vector_env(self) -> PlatoonVectorEnv:
        """The batched env stepped here (read it; stepping or resetting it directly desynchronizes
        this env)."""
        return self._env

    # -- seeding ---------------------------------------------------------------------------------
    def _set_seed(self, seed: int | Sequence[int] | None) -> None:
        b = self.num_envs
        if seed is None:
            self._seeds = None
            return
        if isinstance(seed, (int, np.integer)) and not isinstance(seed, (bool, np.bool_)):
            first = integer("seed", seed, 0)
            self._seeds = list(range(first, first + b))
            return
        if isinstance(seed, (str, bytes)) or not isinstance(seed, Sequence):
            raise TypeError(f"seed must be an int, a list of {b} ints or None, got {seed!r}")
        if len(seed) != b:
            raise ValueError(f"seed must list num_envs={b} platoon seeds, got {len(seed)}")
        self._seeds = [integer("seed", s, 0) for s in seed]

    def set_seed(self, seed: int | None = None, static_seed: bool = False) -> int | None:
        """Seed platoon `b` with `seed + b` at the next reset; return the next unused seed
        `seed + B` (TorchRL's chain over the workers of a batched env), or `seed` if
        `static_seed`."""
        self._set_seed(seed)
        if seed is None or static_seed:
            return seed
        return int(seed) + self.num_envs

    # -- episodes --------------------------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        mask = None
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(self.num_envs).cpu().numpy()
        seeds, self._seeds = self._seeds, None
        if mask is None or mask.all() or seeds is not None:
            obs, infos = self._env.reset(seed=seeds)
        else:
            obs, infos = self._env.reset(options={"reset_mask": mask})
        live = self._live(infos)
        ended = np.zeros((self.num_envs, 1), dtype=bool)
        return self._output(obs, live, ended, ended)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(ACTION).detach()
        if action.device.type != "cpu":
            action = action.cpu()
        obs, reward, terminated, truncated, infos = self._env.step(action.numpy())
        out = self._output(obs, self._live(infos), terminated[:, None], truncated[:, None])
        out.set(REWARD, torch.from_numpy(reward.astype(np.float32)[..., None]).to(self.device))
        return out

    def _live(self, infos: dict[str, Any]) -> np.ndarray:
        live = infos.get("active")
        return np.ones((self.num_envs, self.n_agents), dtype=bool) if live is None else live

    def _output(
        self, obs: np.ndarray, live: np.ndarray, terminated: np.ndarray, truncated: np.ndarray
    ) -> TensorDict:
        """The tensordict of a reset or step: `terminated`, `truncated` (B, 1)."""
        done = terminated | truncated
        padding = ~live[..., None]
        group = {
            "observation": torch.from_numpy(obs),
            "mask": torch.from_numpy(live),
            "done": torch.from_numpy(np.broadcast_to(done[:, None], padding.shape) | padding),
            "terminated": torch.from_numpy(
                np.broadcast_to(terminated[:, None], padding.shape) | padding
            ),
            "truncated": torch.from_numpy(
                np.broadcast_to(truncated[:, None], padding.shape) & live[..., None]
            ),
        }
        source: dict[str, Any] = {
            GROUP: TensorDict(group, batch_size=(self.num_envs, self.n_agents)),
            "done": torch.from_numpy(done),
            "terminated": torch.from_numpy(terminated),
            "truncated": torch.from_numpy(truncated),
        }
        if self.return_state:
            states = self._env.vehicle_states().reshape(self.num_envs, -1)
            # Clipped in float64, before the cast (a diverged state may not fit in float32).
            clipped = np.clip(np.nan_to_num(states), -self._bound, self._bound)
            source["state"] = torch.from_numpy(clipped.astype(np.float32))
        return TensorDict(source, batch_size=self.batch_size).to(self.device)

    def close(self, *, raise_if_closed: bool = True) -> None:
        self._env.close()
        super().close(raise_if_closed=raise_if_closed)


def live_agent_steps(batch: TensorDictBase) -> int:
    """Agent-steps of a collected batch: the live followers of every platoon step (the padding
    of smaller platoons does not count)."""
    return int(batch.get(MASK).sum())


def follower_episode_returns(
    batch: TensorDictBase, episode_reward: Any = (GROUP, "episode_reward")
) -> torch.Tensor:
    """The return per live follower of every episode that ended in `batch`: the sum of its
    followers' episode returns (a `RewardSum` at `("next", *episode_reward)`) divided by
    their number, one value per ended episode (time-major order is not kept)."""
    done = batch.get(("next", "done")).squeeze(-1)
    returns = batch.get(("next", *episode_reward)).squeeze(-1)[done]  # (episodes, N)
    live = batch.get(("next", *MASK))[done]  # the followers of each ended episode
    return (returns * live).sum(-1) / live.sum(-1)


def worker_env_fns(
    n_workers: int,
    num_envs: int,
    scenario: Any = "paper",
    *,
    run_seed: int,
    **kwargs: Any,
) -> list[Callable[[], PlatoonTorchRLEnv]]:
    """One env function per worker of a `SerialEnv` or `ParallelEnv`: worker `w` steps the
    platoons `w B .. (w + 1) B - 1` of run `run_seed`'s training seeds
    ([`training_seeds`][platoon_env.suite.training_seeds]), so no two workers share a platoon
    and no `set_seed` is needed (`ParallelEnv(n, worker_env_fns(n, ...))`). `kwargs` are
    [`PlatoonTorchRLEnv`][baselines.rl.torchrl_batched.PlatoonTorchRLEnv]'s."""
    n_workers = integer("n_workers", n_workers, 1)
    num_envs = integer("num_envs", num_envs, 1)
    seeds = training_seeds(run_seed, n_workers * num_envs)
    return [
        partial(
            PlatoonTorchRLEnv,
            num_envs,
            scenario,
            seed=seeds[w * num_envs : (w + 1) * num_envs],
            **kwargs,
        )
        for w in range(n_workers)
    ]


__all__ = [
    "ACTION",
    "MASK",
    "OBS",
    "REWARD",
    "PlatoonTorchRLEnv",
    "follower_episode_returns",
    "live_agent_steps",
    "worker_env_fns",
]
