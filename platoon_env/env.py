"""The platoon as a PettingZoo `ParallelEnv`: a dict face over the batched env with one platoon.

Everything but the dicts (seeding, draws, physics, rewards, episode ends) is
[`PlatoonVectorEnv`][platoon_env.vector_env.PlatoonVectorEnv]'s, so the ParallelEnv and platoon `b`
of a batch are the same decision process by construction.
"""

from __future__ import annotations

import operator
import warnings
from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.error import ResetNeeded
from gymnasium.vector import AutoresetMode
from pettingzoo import ParallelEnv

from platoon_env.config import EnvConfig
from platoon_env.graph import CommunicationGraph
from platoon_env.parameters import KnownParameters, PlantParameters
from platoon_env.reference import Reference
from platoon_env.scenarios import ScenarioConfig
from platoon_env.vector_env import PlatoonVectorEnv, check_max_cycles

_DTYPE = operator.attrgetter("dtype")


def _all_real(values: list) -> bool:
    """Every action value of a real type (`_is_real`); fast when all are numpy arrays."""
    try:
        return all(d.kind in "fiu" for d in set(map(_DTYPE, values)))
    except AttributeError:  # Python numbers or lists among them
        return all(map(_is_real, values))


def _is_real(value: Any) -> bool:
    """An action value of a real type: float or int (not bool), or a numpy array/scalar of a
    float or integer dtype."""
    dtype = getattr(value, "dtype", None)
    if dtype is None:
        if type(value) in (list, tuple):
            return all(map(_is_real, value))
        return type(value) in (float, int)
    return dtype.kind in "fiu"


class PlatoonParallelEnv(ParallelEnv):
    """## Description

    A platoon of `N` heterogeneous vehicles with unknown linear second-order dynamics and a
    matched nonlinear input uncertainty must synchronize with a leader (the reference model
    `dx_0/dt = A_0 x_0 + b_0 r(t)`) while each follower sees only its in-neighbours on a
    directed communication graph (Arevalo-Castiblanco et al., *Adaptive Control for Unknown
    Heterogeneous Vehicles Synchronization with Unstructured Uncertainty*). Follower `i`:

        dx_i/dt = A_i x_i + b_i (u_i + f_i(x_i)),  A_i = [[0, 1], [a1_i, a2_i]],  b_i = [0, b1_i]

    integrated with fixed-step RK4 under inputs held over the control period. Agents are
    `follower_1 .. follower_N`; all act at once.

    | Import             | `from platoon_env import platoon_v0`                  |
    |--------------------|-------------------------------------------------------|
    | Actions            | Continuous                                            |
    | Parallel API       | Yes                                                   |
    | Manual Control     | No                                                    |
    | Agents             | `agents= ['follower_1', ..., 'follower_N']`           |
    | Agents             | N = 6 (`paper`, `random`), 4 to 8 drawn (`random-size`) |
    | Action Shape       | (1,)                                                  |
    | Action Values      | [-1, 1] (input `u_max * a`)                           |
    | Observation Shape  | (9 + 5 D,), D neighbour slots                         |
    | Observation Values | finite Box (states within `divergence_bound`)         |
    | State Shape        | (2 (N_max + 1),)                                      |

    ## Action Space

    `Box(-1, 1, (1,), float32)` per agent: the input is `u_i = u_max * a_i`. Finite actions
    outside [-1, 1] are clipped; NaN/inf or wrong-shaped actions raise `ValueError`. Actions
    for possible agents that are not in the episode (`random-size`) are ignored, as
    PettingZoo's `aec_to_parallel` does; an unknown agent name is an error.

    ## Observation Space

    `Box(low, high, (9 + 5 D,), float32)`, the same for every agent, from local information
    only: own state and last input, local synchronization error `e_i`, leader state and `r`
    when the leader is an in-neighbour, and `D` neighbour slots (state, input when
    communicated and received). See [`platoon_env.observations`][platoon_env.observations] for the
    layout and [`split_observation`][platoon_env.env.PlatoonParallelEnv.split_observation] to take
    one apart.

    ## Rewards

    `-scale sum_k tau (w_p rho(e_p) + w_v rho(e_v) + w_u u_i^2)` over the `action_repeat`
    control periods of the step (`tau` the control period, `e` the true local
    synchronization error at the end of each period, `rho(e) = e^2 s^2 / (s^2 + e^2)` with
    `s = error_scale`, 5 by default: quadratic for small errors, never more than `s^2`): an
    episode return is minus the integral of the running cost, comparable across decision
    periods. A terminal step (divergence) instead returns `-scale c_i (T - t)`: the most the
    rest of the horizon could cost within the divergence bound (`c_i = (w_p + w_v) rho(2 bound
    d_i) + w_u u_max^2`, `t` the step's start), so that ending an episode early never pays,
    for any learner (`termination_penalty`). With the defaults the MRAC returns about -5 per
    agent on `paper` (-5.3 with the plain quadratic); the zero input, which diverges at
    1.7 s, about -2.0e3 (measured over the 40 s episode, seed 0).

    ## Starting State

    The scenario's initial states (Table I for `paper`; drawn for `random` and the
    `-drawn`, stop-and-go and smooth-drive scenarios), inputs 0.

    ## Episode End

    Truncation after `max_cycles` steps (`horizon` seconds); termination of every agent when
    a state leaves `[-divergence_bound, divergence_bound]` (default 50) or stops being finite.

    ## Info

    `tracking_error` (`x_i - x_0`, float64, shape (2,)) and `applied_input` (the clipped,
    scaled input actually applied over the step).

    ## Arguments

    * `scenario`: a name of [`SCENARIOS`][platoon_env.scenarios.SCENARIOS], a
      [`ScenarioConfig`][platoon_env.scenarios.ScenarioConfig] or a dict.
    * `config`: an [`EnvConfig`][platoon_env.config.EnvConfig] or a dict.
    * `render_mode`: `None`, `"rgb_array"` or `"human"`.
    * `max_cycles`: overrides `config.max_cycles`.
    * any other keyword: a field of `EnvConfig` or a scenario override.

    ## Version History

    * v0: the paper's plant and MRAC setting. Since the first release: the termination
      penalty (remaining horizon at the bound's largest running cost), the saturating error
      cost (`error_scale` 5) and `divergence_bound` 50 by default
      (`termination_penalty=0, error_scale=None, divergence_bound=1e3` give the first
      release's MDP, bitwise); one engine for the ParallelEnv and the batched env; the
      realism models ([the model](../model.md#realism-models)): `comm_delay`,
      `measurement_noise`, `actuator_lag`, off by default.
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
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be one of {self.metadata['render_modes']} or None, "
                f"got {render_mode!r}"
            )
        check_max_cycles(max_cycles)
        self._core = PlatoonVectorEnv(
            1,
            scenario,
            config,
            max_cycles=max_cycles,
            autoreset_mode=AutoresetMode.DISABLED,
            **kwargs,
        )
        core = self._core
        self.scenario, self.config = core.scenario, core.config
        self.render_mode = render_mode
        self.layout = core.layout
        self.possible_agents = list(core.possible_agents)
        self.agents: list[str] = []
        agent_space = core.single_agent_observation_space
        self.observation_spaces = {
            a: spaces.Box(agent_space.low, agent_space.high, dtype=np.float32)
            for a in self.possible_agents
        }
        self.action_spaces = {
            a: spaces.Box(-1.0, 1.0, (1,), dtype=np.float32) for a in self.possible_agents
        }
        n_state = 2 * (self.scenario.max_followers + 1)
        bound = np.float32(self.config.divergence_bound)
        self.state_space = spaces.Box(-bound, bound, (n_state,), dtype=np.float32)
        self._bound = self.config.divergence_bound
        self._n = self._n_max = len(self.possible_agents)
        self._needs_reset = True
        self._renderer = None

    @property
    def batched(self) -> PlatoonVectorEnv:
        """The batched env of one platoon this env is a dict face of (`autoreset_mode`
        `DISABLED`): a face that steps it (the residual env) owns this env's episodes."""
        return self._core

    def record_frame(self) -> None:
        """Record the current state for rendering (for faces that step `batched`)."""
        if self._renderer is not None:
            self._renderer.record(self)

    @property
    def max_cycles(self) -> int:
        """Steps per episode (truncation after this many)."""
        return self._core.max_cycles

    @max_cycles.setter
    def max_cycles(self, value: int) -> None:
        self._core.max_cycles = value

    # -- spaces ----------------------------------------------------------------------------------
    def observation_space(self, agent: str) -> spaces.Box:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Box:
        return self.action_spaces[agent]

    # -- seeding ---------------------------------------------------------------------------------
    @property
    def np_random(self) -> np.random.Generator:
        """The generator of the episodes (seeded by `reset(seed=...)`)."""
        return self._core.platoon_rng(0)

    @np_random.setter
    def np_random(self, value: np.random.Generator) -> None:
        self._core.set_platoon_rng(0, value)

    @property
    def np_random_seed(self) -> int | None:
        self._core.platoon_rng(0)
        return self._core.np_random_seeds[0]

    @np_random_seed.setter
    def np_random_seed(self, value: int | None) -> None:
        self._core.np_random_seeds[0] = value

    # -- episode ---------------------------------------------------------------------------------
    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict[str, Any]]]:
        if options:
            # The ecosystem's contract (PettingZoo's checkers pass {"options": 1}): an option
            # the env does not know is named in a warning, never an error.
            warnings.warn(
                f"unknown reset option(s) {sorted(options)} ignored; this env takes none",
                UserWarning,
                stacklevel=2,
            )
        if seed is not None and (
            isinstance(seed, (bool, np.bool_))
            or not isinstance(seed, (int, np.integer))
            or seed < 0
        ):
            raise ValueError(f"seed must be an integer >= 0 or None, got {seed!r}")
        obs, core_infos = self._core.reset(seed=seed)
        self._n = n = int(self._core.platoon_sizes[0])
        self.agents = self.possible_agents[:n]
        self._needs_reset = False
        infos = self._infos(core_infos["tracking_error"][0], np.zeros(n))
        if self.render_mode is not None:
            self._ensure_renderer().reset(self)
        if self.render_mode == "human":
            self.render()
        return dict(zip(self.agents, obs[0])), infos

    def _infos(self, errors: np.ndarray, applied: np.ndarray) -> dict[str, dict[str, Any]]:
        return {
            agent: {"tracking_error": err, "applied_input": u}
            for agent, err, u in zip(self.agents, errors, applied.tolist())
        }

    def _actions(self, actions: dict[str, Any]) -> np.ndarray:
        """Validate the action dict's keys, types and shapes; return the actions as an array
        (1, N_max) for the batched env (which checks their values; the padding of a smaller
        platoon at 0)."""
        agents = self.agents
        try:
            values = [actions[agent] for agent in agents]
            a = np.asarray(values)
        except (KeyError, IndexError, TypeError, ValueError, OverflowError):  # IndexError: no dict
            values = None
            a = self._checked_actions(actions)  # raises the reason, or scalars mixed with (1,)
        n = len(agents)
        if (
            a.dtype.kind not in "fiu"  # no bools, strings, bytes, complex or objects
            or (values is not None and not _all_real(values))  # no bool hid in a mix
            or a.shape not in ((n, 1), (n,))
            or (len(actions) != n and self._action_error(actions))
        ):
            raise self._action_error(actions) or ValueError(f"invalid actions {actions!r}")
        if n == self._n_max:
            return a.reshape(1, n)
        padded = np.zeros((1, self._n_max))  # the padding of a smaller platoon stays at rest
        padded[0, :n] = a.reshape(n)
        return padded

    def _checked_actions(self, actions: Any) -> np.ndarray:
        """Slow path of `_actions` when numpy cannot stack the actions: raise the reason,
        or (valid actions of mixed shapes, scalars and (1,)) convert them one by one."""
        error = self._action_error(actions)
        if error is not None:
            raise error from None
        return np.array([np.asarray(actions[a]).reshape(()) for a in self.agents], np.float64)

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
                value = np.asarray(actions[agent])
            except (TypeError, ValueError, OverflowError):
                return ValueError(f"action of {agent} is not numeric: {actions[agent]!r}")
            if value.dtype.kind not in "fiu":
                return ValueError(
                    f"action of {agent} is not a real number: {actions[agent]!r} "
                    f"({value.dtype}); actions are finite numbers in [-1, 1]"
                )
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
        core = self._core
        u = core.inputs(self._actions(actions))
        obs, reward, terminated, truncated = core.transition(u)
        term, trunc = bool(terminated[0]), bool(truncated[0])
        agents = self.agents
        observations = dict(zip(agents, obs[0]))  # zip stops at the episode's agents
        rewards = dict(zip(agents, reward[0].tolist()))
        terminations = dict.fromkeys(agents, term)
        truncations = dict.fromkeys(agents, trunc)
        infos = self._infos(core.tracking_error()[0], u[0])
        if term or trunc:
            self.agents = []
            self._needs_reset = True
        if self._renderer is not None:
            self._renderer.record(self)
        if self.render_mode == "human":
            self.render()
        return observations, rewards, terminations, truncations, infos

    # -- read-outs -------------------------------------------------------------------------------
    def state(self) -> np.ndarray:
        """Global state: `[p_0, v_0, p_1, v_1, ...]` of all vehicles (zero-padded), float32."""
        x = self._core.vehicle_states()[0].ravel()
        # Clipped in float64, before the cast: a diverged state may not fit in float32.
        return np.clip(np.nan_to_num(x), -self._bound, self._bound).astype(np.float32)

    @property
    def plant(self) -> PlantParameters:
        """The true plant of the current episode (leader at index 0), shapes (N+1,) / (N+1, 2)."""
        return self._core.plant[0].followers(self._n)

    @property
    def graph(self) -> CommunicationGraph:
        """The communication graph of the current episode."""
        return self._core.graphs[0]

    @property
    def reference(self) -> Reference:
        """The reference `r(t)` the leader follows in the current episode (the drawn profile
        of a scenario with a drawn reference, else the scenario's)."""
        return self._core.references[0]

    @property
    def known_parameters(self) -> KnownParameters:
        """What the paper lets a controller know: `b_i`, the reference model, the period."""
        return self._core.known_parameters[0].followers(self._n)

    @property
    def time(self) -> float:
        """Time since reset [s]."""
        return float(self._core.time[0])

    def vehicle_states(self) -> np.ndarray:
        """True states of every vehicle, leader at index 0, shape (N+1, 2), float64."""
        return self._core.vehicle_states()[0, : self._n + 1]

    def split_observation(self, obs: np.ndarray) -> dict[str, np.ndarray]:
        """Named parts of one or more observations (see
        [`platoon_env.observations`][platoon_env.observations])."""
        return self.layout.split(obs)

    # -- rendering -------------------------------------------------------------------------------
    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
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
