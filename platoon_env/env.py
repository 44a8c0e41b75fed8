"""The platoon as a PettingZoo ``ParallelEnv``."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.error import ResetNeeded
from gymnasium.utils import seeding
from pettingzoo import ParallelEnv

from platoon_env.config import EnvConfig, from_dict
from platoon_env.dynamics import PlantParameters
from platoon_env.graph import CommunicationGraph
from platoon_env.observations import ObservationLayout
from platoon_env.scenarios import LEADER, ScenarioConfig, make_scenario
from platoon_env.simulation import KnownParameters, PlatoonBatch

_ENV_KEYS = {f.name for f in dataclasses.fields(EnvConfig)}
# Lowest reward of a terminal step: the most negative float32, so that it stays finite in the
# float32 buffers of RL libraries.
_REWARD_FLOOR = float(-np.finfo(np.float32).max)


def split_env_kwargs(
    scenario: str | ScenarioConfig | dict[str, Any],
    config: EnvConfig | dict[str, Any] | None,
    kwargs: dict[str, Any],
) -> tuple[ScenarioConfig, EnvConfig]:
    """Resolve ``scenario``, ``config`` and keyword overrides of either into typed configs.

    Keywords that name an :class:`EnvConfig` field go to the config, every other keyword is a
    scenario override (:func:`platoon_env.scenarios.make_scenario`); an unknown keyword is a
    ``ValueError`` that lists the valid ones.
    """
    env_changes = {k: v for k, v in kwargs.items() if k in _ENV_KEYS}
    scenario_changes = {k: v for k, v in kwargs.items() if k not in _ENV_KEYS}
    try:
        scenario_cfg = make_scenario(scenario, **scenario_changes)
    except ValueError as err:
        if "unknown scenario key" in str(err):
            raise ValueError(f"{err}; env keys: {sorted(_ENV_KEYS)}") from None
        raise
    if config is None:
        config = EnvConfig()
    elif isinstance(config, dict):
        config = from_dict(EnvConfig, config)
    elif not isinstance(config, EnvConfig):
        raise ValueError(f"config must be an EnvConfig or a dict, got {type(config).__name__}")
    if env_changes:
        config = from_dict(EnvConfig, {**dataclasses.asdict(config), **env_changes})
    return scenario_cfg, config


def initial_state_bound(scenario: ScenarioConfig) -> float:
    """Largest ``|p|`` or ``|v|`` an episode of ``scenario`` can start from (leader included)."""
    if scenario.vehicles is not None:
        return max(abs(c) for x in scenario.vehicles.x0 for c in x)
    cfg = scenario.randomization
    assert cfg is not None
    return max(*(abs(c) for c in LEADER[3]), *map(abs, (*cfg.position, *cfg.velocity)))


class PlatoonParallelEnv(ParallelEnv):
    """## Description

    A platoon of ``N`` heterogeneous vehicles with unknown linear second-order dynamics and a
    matched nonlinear input uncertainty must synchronize with a leader (the reference model
    ``dx_0/dt = A_0 x_0 + b_0 r(t)``) while each follower sees only its in-neighbours on a
    directed communication graph (Arevalo-Castiblanco et al., *Adaptive Control for Unknown
    Heterogeneous Vehicles Synchronization with Unstructured Uncertainty*). Follower ``i``:

        dx_i/dt = A_i x_i + b_i (u_i + f_i(x_i)),  A_i = [[0, 1], [a1_i, a2_i]],  b_i = [0, b1_i]

    integrated with fixed-step RK4 under inputs held over the control period. Agents are
    ``follower_1 .. follower_N``; all act at once.

    ## Action Space

    ``Box(-1, 1, (1,), float32)`` per agent: the input is ``u_i = u_max * a_i``. Finite actions
    outside [-1, 1] are clipped; NaN/inf or wrong-shaped actions raise ``ValueError``.

    ## Observation Space

    ``Box(low, high, (9 + 5 D,), float32)``, the same for every agent, from local information
    only: own state and last input, local synchronization error ``e_i``, leader state and ``r``
    when the leader is an in-neighbour, and ``D`` neighbour slots (state, input when
    communicated and received). See :mod:`platoon_env.observations` for the layout and
    :meth:`split_observation` to take one apart.

    ## Rewards

    ``-sum_k tau (w_p e_p^2 + w_v e_v^2 + w_u u_i^2)`` over the ``action_repeat`` control
    periods of the step (``tau`` the control period, ``e`` at the end of each period): an episode
    return is minus the integral of the running cost, comparable across decision periods. On a
    terminal step whose state overflowed, the reward is clipped to ``-3.4e38`` (float32's lowest).

    ## Starting State

    The scenario's initial states (Table I for ``paper``; drawn for ``random``), inputs 0.

    ## Episode End

    Truncation after ``max_cycles`` steps (``horizon`` seconds); termination of every agent when
    a state leaves ``[-divergence_bound, divergence_bound]`` or stops being finite.

    ## Info

    ``tracking_error`` (``x_i - x_0``, float64, shape (2,)) and ``applied_input`` (the clipped,
    scaled input actually applied over the step).

    ## Arguments

    * ``scenario``: a name of :data:`platoon_env.scenarios.SCENARIOS`, a
      :class:`~platoon_env.scenarios.ScenarioConfig` or a dict.
    * ``config``: an :class:`~platoon_env.config.EnvConfig` or a dict.
    * ``render_mode``: ``None``, ``"rgb_array"`` or ``"human"``.
    * ``max_cycles``: overrides ``config.max_cycles``.
    * any other keyword: a field of ``EnvConfig`` or a scenario override.
    """

    metadata = {  # noqa: RUF012 (PettingZoo reads it from the class)
        "name": "platoon_v0",
        "render_modes": ["human", "rgb_array"],
        "render_fps": 25,
        "is_parallelizable": True,
    }

    def __init__(
        self,
        scenario: str | ScenarioConfig | dict[str, Any] = "paper",
        config: EnvConfig | dict[str, Any] | None = None,
        render_mode: str | None = None,
        max_cycles: int | None = None,
        **kwargs: Any,
    ):
        self.scenario, self.config = split_env_kwargs(scenario, config, kwargs)
        start = initial_state_bound(self.scenario)
        if not start <= self.config.divergence_bound:
            raise ValueError(
                f"scenario {self.scenario.name!r} can start at |x| = {start:g}, beyond "
                f"divergence_bound {self.config.divergence_bound:g} (episodes would start "
                "diverged): raise divergence_bound or narrow the initial states"
            )
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be one of {self.metadata['render_modes']} or None, "
                f"got {render_mode!r}"
            )
        self.render_mode = render_mode
        if max_cycles is not None and (
            isinstance(max_cycles, bool) or not isinstance(max_cycles, int) or max_cycles < 1
        ):
            raise ValueError(f"max_cycles must be an integer >= 1, got {max_cycles!r}")
        self.max_cycles = self.config.max_cycles if max_cycles is None else max_cycles
        self.layout = ObservationLayout(self.scenario.neighbor_slots)
        self.possible_agents = [f"follower_{i}" for i in range(1, self.scenario.max_followers + 1)]
        self.agents: list[str] = []
        self.np_random, self.np_random_seed = seeding.np_random()
        # A first platoon, so that spaces and the plant exist before reset (no random draw for
        # fixed scenarios; a throw-away draw otherwise).
        self._batch = self._new_batch(self.scenario.sample(np.random.default_rng(0)))
        obs_space = self._batch.observation_space
        self.observation_spaces = {
            a: spaces.Box(obs_space.low, obs_space.high, dtype=np.float32)
            for a in self.possible_agents
        }
        self.action_spaces = {
            a: spaces.Box(-1.0, 1.0, (1,), dtype=np.float32) for a in self.possible_agents
        }
        n_state = 2 * (self.scenario.max_followers + 1)
        bound = np.float32(self.config.divergence_bound)
        self.state_space = spaces.Box(-bound, bound, (n_state,), dtype=np.float32)
        self._cycles = 0
        self._needs_reset = True
        self._renderer = None
        self._bound = self.config.divergence_bound

    # -- spaces ----------------------------------------------------------------------------------
    def observation_space(self, agent: str) -> spaces.Box:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Box:
        return self.action_spaces[agent]

    # -- episode ---------------------------------------------------------------------------------
    def _new_batch(self, instance) -> PlatoonBatch:
        return PlatoonBatch(self.scenario, self.config, [instance])

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict[str, Any]]]:
        if seed is not None:
            self.np_random, self.np_random_seed = seeding.np_random(seed)
        loss_key = self.np_random.integers(0, 2**63, dtype=np.uint64, size=1)
        if self.scenario.randomized:
            instance = self.scenario.sample(self.np_random)
            if instance.plant.n_followers == self._batch.n_followers:
                self._batch.load([instance], np.array([0]), loss_key)
            else:
                self._batch = self._new_batch(instance)
                self._batch.reset(loss_keys=loss_key)
        else:
            self._batch.reset(loss_keys=loss_key)
        self.agents = self.possible_agents[: self._batch.n_followers]
        self._cycles = 0
        self._needs_reset = False
        obs = self._batch.observe()[0]
        zeros = np.zeros(len(self.agents))
        infos = self._infos(zeros)
        if self.render_mode is not None:
            self._ensure_renderer().reset(self)
        if self.render_mode == "human":
            self.render()
        return dict(zip(self.agents, obs)), infos

    def _infos(self, applied: np.ndarray) -> dict[str, dict[str, Any]]:
        errors = self._batch.tracking_error()[0]
        return {
            agent: {"tracking_error": err, "applied_input": u}
            for agent, err, u in zip(self.agents, errors, applied.tolist())
        }

    def _inputs(self, actions: dict[str, Any]) -> np.ndarray:
        """Validate the action dict and return the clipped, scaled inputs, shape (N,)."""
        agents = self.agents
        try:
            a = np.array([actions[agent] for agent in agents], dtype=np.float64)
        except (KeyError, IndexError, TypeError, ValueError):  # IndexError: an array, no dict
            a = self._checked_actions(actions)  # raises the reason, or scalars mixed with (1,)
        n = len(agents)
        if a.shape not in ((n, 1), (n,)) or (len(actions) != n and self._action_error(actions)):
            raise self._action_error(actions) or ValueError(f"invalid actions {actions!r}")
        a = a.reshape(n)
        if (
            not np.maximum.reduce(np.abs(a)) <= 1.0
        ):  # rare: out of range or not finite (NaN fails <=)
            if not np.isfinite(a).all():
                bad = [agent for agent, value in zip(agents, a) if not np.isfinite(value)]
                raise ValueError(
                    f"actions of {bad} are not finite ({a[~np.isfinite(a)].tolist()}); "
                    "actions must be finite numbers in [-1, 1]"
                )
            np.clip(a, -1.0, 1.0, out=a)
        return a * self.config.u_max

    def _checked_actions(self, actions: Any) -> np.ndarray:
        """Slow path of :meth:`_inputs` when numpy cannot stack the actions: raise the reason,
        or (valid actions of mixed shapes, scalars and (1,)) convert them one by one."""
        error = self._action_error(actions)
        if error is not None:
            raise error from None
        return np.array([np.asarray(actions[a], dtype=np.float64).reshape(()) for a in self.agents])

    def _action_error(self, actions: Any) -> ValueError | None:
        """The reason an action dict is invalid, or None (off the hot path)."""
        if not isinstance(actions, dict):
            return ValueError(
                f"actions must be a dict {{agent: action}}, got {type(actions).__name__}"
            )
        missing = [a for a in self.agents if a not in actions]
        if missing:
            return ValueError(
                f"no action for live agent(s) {missing}; step() needs one per agent in env.agents"
            )
        # Possible agents that are not in this episode (random-size) are ignored, as PettingZoo's
        # aec_to_parallel does (TorchRL sends an action for every possible agent).
        unknown = [a for a in actions if a not in self.possible_agents]
        if unknown:
            return ValueError(
                f"action(s) for unknown agent(s) {unknown}; possible agents are "
                f"{self.possible_agents}"
            )
        for agent in self.agents:
            if actions[agent] is None:  # numpy would make it NaN
                return ValueError(f"action of {agent} is None; a live agent needs one in [-1, 1]")
            try:
                value = np.asarray(actions[agent], dtype=np.float64)
            except (TypeError, ValueError):
                return ValueError(f"action of {agent} is not numeric: {actions[agent]!r}")
            if value.shape not in ((1,), ()):
                return ValueError(
                    f"action of {agent} has shape {value.shape}; expected (1,) (or a scalar)"
                )
        return None

    def step(self, actions: dict[str, Any]):
        if self._needs_reset:
            raise ResetNeeded(
                "step() called before reset() or after the episode ended; call reset() first"
            )
        u = self._inputs(actions)
        reward, largest = self._batch.step(u[None])
        self._cycles += 1
        terminated = not float(largest[0]) <= self._bound  # NaN fails <= too
        truncated = not terminated and self._cycles >= self.max_cycles
        obs = self._batch.observe(clip=terminated)[0]
        if terminated:  # an overflowed state makes the cost inf or NaN (inf - inf): keep finite
            reward = np.clip(np.nan_to_num(reward, nan=_REWARD_FLOOR), _REWARD_FLOOR, 0.0)
        agents = self.agents
        observations = dict(zip(agents, obs))
        rewards = dict(zip(agents, reward[0].tolist()))
        terminations = dict.fromkeys(agents, terminated)
        truncations = dict.fromkeys(agents, truncated)
        infos = self._infos(u)
        if terminated or truncated:
            self.agents = []
            self._needs_reset = True
        if self._renderer is not None:
            self._renderer.record(self)
        if self.render_mode == "human":
            self.render()
        return observations, rewards, terminations, truncations, infos

    # -- read-outs -------------------------------------------------------------------------------
    def state(self) -> np.ndarray:
        """Global state: ``[p_0, v_0, p_1, v_1, ...]`` of all vehicles (zero-padded), float32."""
        out = np.zeros(self.state_space.shape, dtype=np.float32)
        x = self._batch.state[0].ravel()
        # Clipped in float64, before the cast: a diverged state may not fit in float32.
        out[: x.size] = np.clip(np.nan_to_num(x), -self._bound, self._bound)
        return out

    @property
    def plant(self) -> PlantParameters:
        """The true plant of the current episode (leader at index 0), shapes (N+1,) / (N+1, 2)."""
        return self._batch.integrator.plant[0]

    @property
    def graph(self) -> CommunicationGraph:
        """The communication graph of the current episode."""
        return self._batch.graphs[0]

    @property
    def known_parameters(self) -> KnownParameters:
        """What the paper lets a controller know: ``b_i``, the reference model, the period."""
        return self._batch.known_parameters()[0]

    @property
    def time(self) -> float:
        """Time since reset [s]."""
        return float(self._batch.time[0])

    def vehicle_states(self) -> np.ndarray:
        """True states of every vehicle, leader at index 0, shape (N+1, 2), float64."""
        return self._batch.state[0]

    def split_observation(self, obs: np.ndarray) -> dict[str, np.ndarray]:
        """Named parts of one or more observations (see :mod:`platoon_env.observations`)."""
        return self.layout.split(obs)

    # -- rendering -------------------------------------------------------------------------------
    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            import warnings

            warnings.warn(
                "render() called without a render_mode; pass render_mode= to the env", stacklevel=2
            )
            return None
        return self._ensure_renderer().render(self)

    def _ensure_renderer(self):
        if self._renderer is None:
            from platoon_env.rendering import PlatoonRenderer  # matplotlib only when rendering

            self._renderer = PlatoonRenderer(self.render_mode)
            self._renderer.reset(self)
        return self._renderer

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
