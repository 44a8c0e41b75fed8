"""Scenarios: which platoon is simulated (vehicles, uncertainty, graph, reference).

A scenario is a frozen [`ScenarioConfig`][platoon_env.scenarios.ScenarioConfig]. It either fixes the
vehicles (`vehicles`, a [`VehicleTable`][platoon_env.scenarios.VehicleTable]) or draws them at every
reset from documented ranges (`randomization`, a
[`RandomizationConfig`][platoon_env.scenarios.RandomizationConfig]) through the env's seeded
generator.

Named scenarios ([`make_scenario`][platoon_env.scenarios.make_scenario]):

| name | platoon |
|---|---|
| `paper` | Table I of the paper, predecessor chain, `r = 1`, inputs communicated (Theorem 1) |
| `paper-estimation` | the same with no inputs communicated (Theorem 2: input estimation) |
| `paper-comm-loss` | `paper` with each communicated input lost with probability 0.3 per period |
| `paper-dag` | Table I on the DAG of the assumptions (vehicle 4 has two in-neighbours) |
| `random` | domain randomization: vehicles, initial states, uncertainty, graph drawn; N = 6 |
| `random-size` | `random` with the platoon size drawn too, N in [4, 8] |
| `paper-delay` | `paper` with every link 5 control periods (50 ms) late |
| `random-delay` | `random` with each link's delay drawn per episode in 0..10 periods |
| `paper-noise` | `paper` with measurement noise of std 0.05 m and 0.05 m/s |
| `paper-lag` | `paper` with a first-order actuator lag of 0.1 s (Ploeg et al. 2011) |
| `paper-quantized` | `paper` with received states rounded to 0.1 m and 0.05 m/s |
| `realistic` | `random` with 10 % losses, 2..5 periods of delay, noise std 0.02, lags 0.05-0.2 s |
| `<name>-drawn` | a Table I scenario with initial states and a constant `r` drawn per episode |
| `paper-stop-and-go` | Table I, chain, initial states drawn, a drawn stop-and-go reference |
| `paper-smooth-drive` | Table I, chain, initial states drawn, a drawn smooth drive profile |
| `random-stop-and-go` | `random` with the stop-and-go reference |
| `random-smooth-drive` | `random` with the smooth drive reference |

In `paper-comm-loss` the baseline falls back to its estimator for a lost input. `random` draws
a1, a2, b1, the initial states, the uncertainty coefficients and the topology per episode
([`RandomizationConfig`][platoon_env.scenarios.RandomizationConfig]); in `random-size`
`possible_agents` has 8 and an episode N of them. `paper-quantized` stands for a coarse link
encoding; `realistic` draws its lags in [0.05, 0.2] s. The `-drawn` twins
([`DRAWN_TWINS`][platoon_env.scenarios.DRAWN_TWINS]: `paper`, `paper-estimation`,
`paper-comm-loss`, `paper-dag`, `paper-delay`, `paper-noise`, `paper-lag`) draw every
vehicle's initial state in [-1, 1] ([`TABLE_I_STATES`][platoon_env.scenarios.TABLE_I_STATES])
and a constant `r` in [0.5, 1.5] ([`DRAWN_R`][platoon_env.scenarios.DRAWN_R]); the references
are [`StopAndGo`][platoon_env.reference.StopAndGo] and
[`SmoothDrive`][platoon_env.reference.SmoothDrive].

Assumptions where the paper is silent
([the model](../model.md#assumptions-where-the-paper-is-silent)): the uncertainty is
`f_i = c1_i sin(p_i) + c2_i tanh(v_i)` with the coefficients
[`PAPER_COEFFICIENTS`][platoon_env.scenarios.PAPER_COEFFICIENTS], the graph is the predecessor
chain, and `r = 1`.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np

from platoon_env.config import boolean, from_dict, integer, real
from platoon_env.effects import (
    EFFECTS,
    ActuatorLag,
    CommDelay,
    CommLoss,
    EffectSpec,
    MeasurementNoise,
    Quantization,
    effect_specs,
)
from platoon_env.graph import MAX_GRAPH_FOLLOWERS, TOPOLOGIES, CommunicationGraph, random_adjacency
from platoon_env.parameters import PlantParameters
from platoon_env.reference import (
    Constant,
    DrawnConstant,
    Reference,
    ReferenceSpec,
    SmoothDrive,
    StopAndGo,
    is_drawn,
    make_reference,
)
from platoon_env.uncertainty import get_uncertainty_family

E = TypeVar("E", bound=EffectSpec)

MAX_FOLLOWERS = MAX_GRAPH_FOLLOWERS
"""Largest platoon a scenario may describe."""
MAX_PARAMETER = 1e6
"""Largest magnitude of a plant parameter, initial state or uncertainty coefficient."""


@dataclass(frozen=True)
class VehicleTable:
    """Fixed vehicle parameters, index 0 = the leader (as Table I of the paper).

    Attributes
    ----------
    a1, a2, b1 : tuple of float, length N+1
        Second row of `A_i` and input gain of each vehicle.
    x0 : tuple of (p, v), length N+1
        Initial states [m, m/s].
    """

    a1: tuple[float, ...]
    a2: tuple[float, ...]
    b1: tuple[float, ...]
    x0: tuple[tuple[float, float], ...]

    def __post_init__(self) -> None:
        for name in ("a1", "a2", "b1", "x0"):
            if not isinstance(getattr(self, name), (tuple, list, np.ndarray)):
                raise TypeError(
                    f"VehicleTable.{name} must be a sequence (one entry per vehicle), got "
                    f"{getattr(self, name)!r}"
                )
        n = len(self.a1)
        if n < 2:
            raise ValueError("a VehicleTable needs the leader and at least one follower")
        if n > MAX_FOLLOWERS + 1:
            raise ValueError(f"a VehicleTable has at most {MAX_FOLLOWERS} followers, got {n - 1}")
        for name in ("a2", "b1", "x0"):
            if len(getattr(self, name)) != n:
                raise ValueError(
                    f"VehicleTable.{name} has {len(getattr(self, name))} entries, a1 has {n}"
                )

        def numbers_of(name: str, values: Any) -> tuple[float, ...]:
            return tuple(
                real(f"VehicleTable.{name}[{k}]", v, -MAX_PARAMETER, MAX_PARAMETER)
                for k, v in enumerate(values)
            )

        object.__setattr__(self, "a1", numbers_of("a1", self.a1))
        object.__setattr__(self, "a2", numbers_of("a2", self.a2))
        object.__setattr__(self, "b1", numbers_of("b1", self.b1))
        if any(not isinstance(x, (tuple, list, np.ndarray)) or len(x) != 2 for x in self.x0):
            raise ValueError("every VehicleTable.x0 entry must be (position, velocity)")
        x0 = tuple(numbers_of(f"x0[{k}]", x) for k, x in enumerate(self.x0))
        object.__setattr__(self, "x0", x0)
        bad = [i for i, b in enumerate(self.b1) if b <= 0]
        if bad:
            raise ValueError(
                f"b1 must be > 0 (sgn k*_r = +1 is known to the controller); "
                f"vehicle(s) {bad} have b1 <= 0"
            )

    @property
    def n_followers(self) -> int:
        return len(self.a1) - 1


PAPER_TABLE = VehicleTable(
    a1=(-0.25, -1.25, -0.5, -0.75, -1.5, -1.0, -0.75),
    a2=(-0.5, 1.0, 2.5, 2.0, 2.5, 2.0, 1.0),
    b1=(1.0, 0.5, 0.75, 1.5, 1.0, 1.0, 0.5),
    x0=((1.0, -1.0), (1.0, 0.0), (-1.0, 0.5), (1.0, 0.0), (-1.0, 1.0), (-0.5, 1.0), (0.0, -1.0)),
)
"""Table I of the paper (row 0: the leader / reference model)."""

PAPER_COEFFICIENTS: tuple[tuple[float, float], ...] = (
    (0.5, 0.3),
    (-0.4, 0.5),
    (0.3, -0.4),
    (-0.5, 0.2),
    (0.4, -0.3),
    (-0.3, 0.4),
)
"""Assumed `(c1, c2)` of the followers' uncertainty for the paper scenarios
([an assumption](../model.md#assumptions-where-the-paper-is-silent))."""

LEADER = (PAPER_TABLE.a1[0], PAPER_TABLE.a2[0], PAPER_TABLE.b1[0], PAPER_TABLE.x0[0])


def _check_range(name: str, value: Any, *, whole: bool = False) -> tuple:
    """A `(low, high)` pair of real numbers (integers when `whole`), `low <= high`."""
    if isinstance(value, (str, bytes)) or not hasattr(value, "__len__") or len(value) != 2:
        raise ValueError(f"{name} must be a (low, high) pair, got {value!r}")
    low, high = value
    if whole:
        low = integer(f"{name}[0]", low, 0, MAX_FOLLOWERS)
        high = integer(f"{name}[1]", high, 0, MAX_FOLLOWERS)
    else:
        low = real(f"{name}[0]", low, -MAX_PARAMETER, MAX_PARAMETER)
        high = real(f"{name}[1]", high, -MAX_PARAMETER, MAX_PARAMETER)
    if low > high:
        raise ValueError(f"{name} must have low <= high, got {value!r}")
    return (low, high)


@dataclass(frozen=True)
class RandomizationConfig:
    """Ranges of the domain randomization; every draw is uniform and independent.

    The leader is the paper's reference model. Followers are open-loop unstable like the paper's:
    with `A_i = [[0, 1], [a1, a2]]` a vehicle is Hurwitz only when `a1 < 0` and `a2 < 0`,
    so ranges with `a2 > 0` make every draw unstable (checked when `require_unstable`).
    Matching conditions (Assumptions 1-2) hold for every draw: every `A_i` is in companion form
    and every `b1 > 0`.

    Attributes
    ----------
    n_followers : (int, int)
        Inclusive range of the platoon size N.
    a1, a2, b1 : (float, float)
        Ranges of the plant parameters.
    position, velocity : (float, float)
        Ranges of the initial states of the followers.
    coefficient : (float, float)
        Range of each uncertainty coefficient `c1, c2`.
    topologies : tuple of str
        Graphs to draw from: names of [`TOPOLOGIES`][platoon_env.graph.TOPOLOGIES] and `"random"`
        ([`platoon_env.graph.random_adjacency`][platoon_env.graph.random_adjacency]).
    max_in_degree : int
        Largest number of follower in-neighbours (observation slots); draws with more are
        rejected.
    require_unstable : bool
        Reject ranges that can draw an open-loop stable follower.
    """

    n_followers: tuple[int, int] = (6, 6)
    a1: tuple[float, float] = (-1.5, -0.25)
    a2: tuple[float, float] = (0.5, 2.5)
    b1: tuple[float, float] = (0.5, 1.5)
    position: tuple[float, float] = (-1.0, 1.0)
    velocity: tuple[float, float] = (-1.0, 1.0)
    coefficient: tuple[float, float] = (-0.5, 0.5)
    topologies: tuple[str, ...] = ("chain", "dag", "two_predecessor", "star", "tree", "random")
    max_in_degree: int = 2
    require_unstable: bool = True

    def __post_init__(self) -> None:
        object.__setattr__(
            self, "n_followers", _check_range("n_followers", self.n_followers, whole=True)
        )
        if self.n_followers[0] < 1:
            raise ValueError(f"n_followers must be >= 1, got {self.n_followers}")
        for name in ("a1", "a2", "b1", "position", "velocity", "coefficient"):
            object.__setattr__(self, name, _check_range(name, getattr(self, name)))
        if self.b1[0] <= 0:
            raise ValueError(f"b1 range must be > 0 (sgn k*_r = +1 is known), got {self.b1}")
        object.__setattr__(
            self, "require_unstable", boolean("require_unstable", self.require_unstable)
        )
        if self.require_unstable and not (self.a2[0] > 0 or self.a1[0] > 0):
            raise ValueError(
                f"ranges a1={self.a1}, a2={self.a2} can draw an open-loop stable follower; "
                "use a2 > 0 (or a1 > 0), or set require_unstable=False"
            )
        if isinstance(self.topologies, str) or not hasattr(self.topologies, "__iter__"):
            raise TypeError(f"topologies must be a sequence of names, got {self.topologies!r}")
        object.__setattr__(self, "topologies", tuple(self.topologies))
        unknown = [t for t in self.topologies if t not in (*TOPOLOGIES, "random")]
        if unknown or not self.topologies:
            raise ValueError(f"unknown topologies {unknown}; choose from {[*TOPOLOGIES, 'random']}")
        degree = integer("max_in_degree", self.max_in_degree, 1, MAX_FOLLOWERS)
        object.__setattr__(self, "max_in_degree", degree)
        usable = [
            t for t in self.topologies if _topology_fits(t, self.n_followers, self.max_in_degree)
        ]
        if not usable:
            raise ValueError(
                f"no topology of {self.topologies} has follower in-degree <= {self.max_in_degree}"
            )


@functools.lru_cache(maxsize=256)
def _named_graph(name: str, n_followers: int, communicated: bool) -> CommunicationGraph:
    """`CommunicationGraph.named`, built once per arguments (graphs are immutable): drawing a
    platoon then costs no graph validation for named topologies."""
    return CommunicationGraph.named(name, n_followers, communicated)


def _topology_fits(name: str, n_range: tuple[int, int], max_in_degree: int) -> bool:
    if name == "random":
        return True
    return all(
        CommunicationGraph.named(name, n).max_in_degree <= max_in_degree
        for n in range(n_range[0], n_range[1] + 1)
    )


@dataclass(frozen=True)
class InitialStateRange:
    """Initial states drawn per episode for a scenario of fixed vehicles (a `VehicleTable`):
    every follower's position and velocity uniform and independent in `position` and
    `velocity` (and the leader's too when `leader`), replacing the table's `x0`.

    Drawn from the platoon's generator after every other draw of its episode (the loss key,
    the effects), followers' positions, then velocities, then the leader's position and
    velocity: a scenario without it draws what it drew before. Randomized scenarios draw
    their initial states through `RandomizationConfig.position` and `velocity`.

    Attributes
    ----------
    position, velocity : (float, float)
        Ranges [m, m/s]; default `[-1, 1]`, the range of Table I's initial states.
    leader : bool
        Draw the leader's initial state from the same ranges (default True); False keeps the
        table's.
    """

    position: tuple[float, float] = (-1.0, 1.0)
    velocity: tuple[float, float] = (-1.0, 1.0)
    leader: bool = True

    def __post_init__(self) -> None:
        for name in ("position", "velocity"):
            value = _check_range(f"InitialStateRange.{name}", getattr(self, name))
            object.__setattr__(self, name, value)
        object.__setattr__(self, "leader", boolean("InitialStateRange.leader", self.leader))

    @property
    def bound(self) -> float:
        """Largest `|p|` or `|v|` a drawn state can have."""
        return max(abs(c) for c in (*self.position, *self.velocity))

    def draw(self, rng: np.random.Generator, x0: np.ndarray, n: int) -> None:
        """Draw the states of followers `1..n` (and the leader) into `x0` (N+1, 2), in place."""
        x0[1 : n + 1, 0] = rng.uniform(*self.position, size=n)
        x0[1 : n + 1, 1] = rng.uniform(*self.velocity, size=n)
        if self.leader:
            x0[0, 0] = rng.uniform(*self.position)
            x0[0, 1] = rng.uniform(*self.velocity)


TABLE_I_STATES = InitialStateRange()
"""Initial states of every vehicle drawn in `[-1, 1]` (the range of Table I's) per episode."""


@dataclass(frozen=True)
class PlatoonInstance:
    """One drawn (or fixed) platoon: its true plant, its graph and its leader's reference (the
    episode's profile; the scenario's own when it is not drawn)."""

    plant: PlantParameters
    graph: CommunicationGraph
    reference: Reference | None = None


@dataclass(frozen=True)
class ScenarioConfig:
    """A scenario: fixed vehicles or a randomization, plus graph, uncertainty and reference.

    Attributes
    ----------
    name : str
        Label.
    vehicles : VehicleTable or None
        Fixed vehicles (row 0 the leader). `None` requires `randomization`.
    randomization : RandomizationConfig or None
        Ranges to draw the platoon from at every reset.
    graph : str or CommunicationGraph
        A topology name, `"random"` (drawn from `randomization.topologies`), or a graph.
    inputs_communicated : bool or None
        For named or drawn graphs: whether every follower-to-follower link carries `u_j`
        (default True). Must stay `None` for a
        [`CommunicationGraph`][platoon_env.graph.CommunicationGraph], which carries its own per-link
        flags.
    uncertainty : str
        Uncertainty family ([`platoon_env.uncertainty`][platoon_env.uncertainty]).
    coefficients : tuple of (c1, c2) or None
        Per-follower coefficients of a fixed scenario (default
        [`PAPER_COEFFICIENTS`][platoon_env.scenarios.PAPER_COEFFICIENTS] for six followers, zeros
        otherwise); drawn for randomized scenarios.
    reference : Reference or DrawnReference
        The leader's input r(t): a fixed signal, or a spec drawn per episode
        ([`platoon_env.reference`][platoon_env.reference]: `drawn_constant`, `stop_and_go`,
        `smooth_drive`).
    observation_slots : int or None
        Observation slots for follower neighbours; default: the graph's largest follower
        in-degree (or `randomization.max_in_degree`).
    effects : tuple of EffectSpec
        Imperfections of the links and vehicles ([`platoon_env.effects`][platoon_env.effects]:
        losses, delay, actuator lag, measurement noise, quantization), at most one of each
        kind, kept in their fixed order of application; dicts `{"kind": keyword, ...}` are
        accepted. Empty (default): the paper's idealized platoon. `make_scenario` and the envs
        take each by its keyword (`comm_loss_prob=0.3`, `comm_delay=5`, ...).
    initial_states : InitialStateRange or None
        Fixed-vehicle scenarios only: initial states drawn per episode (`None`: the table's
        `x0` in every episode); a dict of its fields is accepted.
    """

    name: str = "custom"
    vehicles: VehicleTable | None = PAPER_TABLE
    randomization: RandomizationConfig | None = None
    graph: str | CommunicationGraph = "chain"
    inputs_communicated: bool | None = None
    uncertainty: str = "sin_tanh"
    coefficients: tuple[tuple[float, float], ...] | None = None
    reference: ReferenceSpec = field(default_factory=lambda: Constant(1.0))
    observation_slots: int | None = None
    effects: tuple[EffectSpec, ...] = ()
    initial_states: InitialStateRange | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.name, str):
            raise TypeError(f"scenario name must be a string, got {self.name!r}")
        if (self.vehicles is None) == (self.randomization is None):
            raise ValueError("a scenario needs exactly one of vehicles (fixed) or randomization")
        if isinstance(self.vehicles, dict):
            object.__setattr__(self, "vehicles", from_dict(VehicleTable, self.vehicles))
        if isinstance(self.randomization, dict):
            object.__setattr__(
                self, "randomization", from_dict(RandomizationConfig, self.randomization)
            )
        if self.vehicles is not None and not isinstance(self.vehicles, VehicleTable):
            raise TypeError(
                f"vehicles must be a VehicleTable or a dict of its fields, got {self.vehicles!r}"
            )
        if self.randomization is not None and not isinstance(
            self.randomization, RandomizationConfig
        ):
            raise TypeError(
                "randomization must be a RandomizationConfig or a dict of its fields, got "
                f"{self.randomization!r}"
            )
        object.__setattr__(self, "reference", make_reference(self.reference))
        if isinstance(self.initial_states, dict):
            states = from_dict(InitialStateRange, self.initial_states)
            object.__setattr__(self, "initial_states", states)
        if self.initial_states is not None:
            if not isinstance(self.initial_states, InitialStateRange):
                raise TypeError(
                    "initial_states must be an InitialStateRange, a dict of its fields or None, "
                    f"got {self.initial_states!r}"
                )
            if self.randomization is not None:
                raise ValueError(
                    "initial_states applies to fixed vehicles; a randomized scenario draws its "
                    "initial states from randomization.position and randomization.velocity"
                )
        get_uncertainty_family(self.uncertainty)
        if self.inputs_communicated is not None:
            flag = boolean("inputs_communicated", self.inputs_communicated)
            object.__setattr__(self, "inputs_communicated", flag)
        if not isinstance(self.graph, (str, CommunicationGraph)):  # a matrix: a custom graph
            try:
                comm = True if self.inputs_communicated is None else self.inputs_communicated
                graph = CommunicationGraph(self.graph, comm)
            except (TypeError, ValueError) as err:
                raise type(err)(f"graph: {err}") from None
            object.__setattr__(self, "graph", graph)
            object.__setattr__(self, "inputs_communicated", None)
        if isinstance(self.graph, CommunicationGraph):
            if self.inputs_communicated is not None:
                raise ValueError(
                    "inputs_communicated applies to named graphs; a CommunicationGraph carries its "
                    "own per-link flags (use graph.with_communication(...))"
                )
            if self.vehicles is None or self.graph.n_followers != self.vehicles.n_followers:
                raise ValueError("a CommunicationGraph needs fixed vehicles with as many followers")
        elif self.graph == "random":
            if self.randomization is None:
                raise ValueError('graph="random" needs a randomization (or pick a topology)')
        elif self.graph not in TOPOLOGIES:
            raise ValueError(
                f"unknown graph {self.graph!r}; choose one of {[*TOPOLOGIES, 'random']}"
            )
        if self.vehicles is not None:
            n = self.vehicles.n_followers
            if self.coefficients is not None:
                pairs = self.coefficients
                if (
                    not isinstance(pairs, (tuple, list, np.ndarray))
                    or len(pairs) != n
                    or any(
                        not isinstance(p, (tuple, list, np.ndarray)) or len(p) != 2 for p in pairs
                    )
                ):
                    raise ValueError(f"coefficients must be {n} (c1, c2) pairs, one per follower")
                coeffs = tuple(
                    tuple(
                        real(f"coefficients[{k}]", c, -MAX_PARAMETER, MAX_PARAMETER) for c in pair
                    )
                    for k, pair in enumerate(pairs)
                )
                object.__setattr__(self, "coefficients", coeffs)
        elif self.coefficients is not None:
            raise ValueError(
                "coefficients are drawn in a randomized scenario; set randomization.coefficient"
            )
        self._check_effects()
        slots = self.observation_slots
        if slots is not None:
            slots = integer("observation_slots", slots, 0, MAX_FOLLOWERS)
            object.__setattr__(self, "observation_slots", slots)
            if slots < self._graph_in_degree():
                raise ValueError(
                    f"observation_slots={slots} is smaller than the graph's largest "
                    f"follower in-degree {self._graph_in_degree()}"
                )

    def _check_effects(self) -> None:
        effects = effect_specs(self.effects)
        n = self.vehicles.n_followers if self.vehicles is not None else None
        for spec in effects:
            spec.check_scenario(n)
        object.__setattr__(self, "effects", effects)

    # -- derived ---------------------------------------------------------------------------------
    def effect(self, kind: type[E]) -> E | None:
        """The scenario's effect of a kind (e.g. `scenario.effect(CommDelay)`), or `None`."""
        for spec in self.effects:
            if type(spec) is kind:
                return spec
        return None

    def effect_keywords(self) -> dict[str, Any]:
        """The effects as `{keyword: value}`, the keywords `make_scenario` takes (e.g.
        `{"comm_delay": (2, 5), "actuator_lag": 0.1}`); effects that are off are absent."""
        return {type(spec).keyword: spec.keyword_value() for spec in self.effects}

    @property
    def comm_loss_prob(self) -> float:
        """The probability that a communicated input is lost (0 without a `CommLoss`)."""
        loss = self.effect(CommLoss)
        return 0.0 if loss is None else loss.probability

    @property
    def realistic(self) -> bool:
        """Whether an effect beyond the paper's communication losses is on (delay, lag, noise,
        quantization)."""
        return any(type(spec) is not CommLoss for spec in self.effects)

    @property
    def randomized(self) -> bool:
        return self.randomization is not None

    @property
    def reference_drawn(self) -> bool:
        """Whether every episode draws its own leader reference."""
        return is_drawn(self.reference)

    @property
    def draws_start(self) -> bool:
        """Whether an episode's start draws anything after the platoon and its effects (initial
        states of fixed vehicles, or the reference):
        [`PlatoonDraws.draw_start`][platoon_env.scenarios.PlatoonDraws.draw_start]."""
        return self.initial_states is not None or self.reference_drawn

    @property
    def shared_leader(self) -> bool:
        """Whether every episode's leader starts in the same state and follows the same `r`
        (so that a batch may compute the leader's trajectory once)."""
        drawn_leader = self.initial_states is not None and self.initial_states.leader
        return not (drawn_leader or self.reference_drawn)

    @property
    def n_followers_range(self) -> tuple[int, int]:
        if self.vehicles is not None:
            return (self.vehicles.n_followers, self.vehicles.n_followers)
        assert self.randomization is not None
        return self.randomization.n_followers

    @property
    def max_followers(self) -> int:
        """The largest platoon this scenario can produce (`possible_agents`)."""
        return self.n_followers_range[1]

    def _graph_in_degree(self) -> int:
        if self.vehicles is None:
            assert self.randomization is not None
            return self.randomization.max_in_degree
        return self.fixed_graph().max_in_degree

    @property
    def neighbor_slots(self) -> int:
        """Observation slots for follower neighbours."""
        return self._graph_in_degree() if self.observation_slots is None else self.observation_slots

    def fixed_graph(self) -> CommunicationGraph:
        """The graph of a fixed-vehicle scenario."""
        assert self.vehicles is not None
        if isinstance(self.graph, CommunicationGraph):
            return self.graph
        comm = True if self.inputs_communicated is None else self.inputs_communicated
        return CommunicationGraph.named(str(self.graph), self.vehicles.n_followers, comm)

    # -- sampling --------------------------------------------------------------------------------
    def sample(self, rng: np.random.Generator) -> PlatoonInstance:
        """The platoon of the next episode (fixed scenarios use no random numbers unless they
        draw initial states or the reference).

        The draws of [`PlatoonDraws`][platoon_env.scenarios.PlatoonDraws], the path every env draws
        through (without the loss key and the effects), returned as a validated
        [`PlantParameters`][platoon_env.parameters.PlantParameters],
        [`CommunicationGraph`][platoon_env.graph.CommunicationGraph] and the episode's reference
        profile.
        """
        draws = platoon_draws(self)
        arrays = draws.arrays(1)
        n, graph = draws.draw(rng, 0, arrays)
        reference = draws.draw_start(rng, 0, arrays, n)
        a1, a2, b1, x0, coefficients = (x[0, : n + 1] for x in arrays)
        plant = PlantParameters(a1, a2, b1, x0, draws.family, coefficients)
        graph = graph if isinstance(graph, CommunicationGraph) else graph()
        return PlatoonInstance(plant, graph, self.reference if reference is None else reference)


class DrawnGraph:
    """A drawn random graph as its matrix, made into a
    [`CommunicationGraph`][platoon_env.graph.CommunicationGraph] on demand.

    Drawn graphs are valid by construction
    ([`platoon_env.graph.random_adjacency`][platoon_env.graph.random_adjacency]), so an env that
    only needs the matrix skips the validation; calling the object builds the graph.
    """

    __slots__ = ("adjacency", "communicated", "key")

    def __init__(self, adjacency: np.ndarray, communicated: bool):
        self.adjacency = adjacency
        self.communicated = bool(communicated)
        self.key = (adjacency.tobytes(), self.communicated)

    def __call__(self) -> CommunicationGraph:
        return CommunicationGraph(self.adjacency, self.communicated, name="random")


class PlatoonDraws:
    """Draws platoons of a scenario into batch arrays: the one random-draw path of the package.

    [`draw`][platoon_env.scenarios.PlatoonDraws.draw] writes one platoon into a row of arrays shaped
    for the scenario's largest platoon (`N_max` followers; a smaller platoon's trailing followers
    are padding: `a1 = a2 = 0`, `b1 = 1`, zero state and coefficients, so that they stay at rest and
    take part in nothing) and returns its size and its graph. Every env draws through it, and
    [`ScenarioConfig.sample`][platoon_env.scenarios.ScenarioConfig.sample] too, so the same
    generator state gives the same platoon everywhere. Nothing is validated per draw: the ranges
    were, when the scenario was made. [`draw`][platoon_env.scenarios.PlatoonDraws.draw] uses no
    random numbers for fixed scenarios;
    [`draw_start`][platoon_env.scenarios.PlatoonDraws.draw_start] draws what a scenario draws at the
    start of an episode (initial states of fixed vehicles, the reference).
    """

    def __init__(self, scenario: ScenarioConfig):
        self.scenario = scenario
        self.family = get_uncertainty_family(scenario.uncertainty)
        self.n_max = scenario.max_followers
        comm = scenario.inputs_communicated
        self.communicated = True if comm is None else bool(comm)
        self._fixed: tuple | None = None
        self._usable: dict[int, list[str]] = {}
        if scenario.vehicles is not None:
            v = scenario.vehicles
            n = v.n_followers
            if scenario.coefficients is not None:
                followers = np.array(scenario.coefficients)
            elif n == len(PAPER_COEFFICIENTS):
                followers = np.array(PAPER_COEFFICIENTS)
            else:
                followers = np.zeros((n, 2))
            coefficients = np.vstack([np.zeros((1, 2)), followers])
            self._fixed = (
                (np.array(v.a1), np.array(v.a2), np.array(v.b1), np.array(v.x0), coefficients),
                scenario.fixed_graph(),
            )

    def arrays(self, k: int) -> tuple[np.ndarray, ...]:
        """Buffers `(a1, a2, b1, x0, coefficients)` for `k` platoons, shapes (k, N_max+1)
        and (k, N_max+1, 2): the leader's entries filled in, followers as padding."""
        nv = self.n_max + 1
        la1, la2, lb1, lx0 = LEADER
        a1, a2, b1 = np.zeros((k, nv)), np.zeros((k, nv)), np.ones((k, nv))
        x0, coefficients = np.zeros((k, nv, 2)), np.zeros((k, nv, 2))
        a1[:, 0], a2[:, 0], b1[:, 0] = la1, la2, lb1
        x0[:, 0] = lx0
        return a1, a2, b1, x0, coefficients

    def usable_topologies(self, n: int) -> list[str]:
        """The topologies of the randomization that fit `n` followers in its slots."""
        usable = self._usable.get(n)
        if usable is None:
            cfg = self.scenario.randomization
            assert cfg is not None
            usable = self._usable[n] = [
                t
                for t in cfg.topologies
                if t == "random" or _named_graph(t, n, True).max_in_degree <= cfg.max_in_degree
            ]
        return usable

    def draw(
        self, rng: np.random.Generator, row: int, arrays: tuple[np.ndarray, ...]
    ) -> tuple[int, CommunicationGraph | DrawnGraph]:
        """Draw one platoon into row `row` of `arrays`; return `(N, graph)`."""
        a1, a2, b1, x0, coefficients = arrays
        if self._fixed is not None:
            values, graph = self._fixed
            for out, x in zip(arrays, values):
                out[row] = x
            return self.n_max, graph
        cfg = self.scenario.randomization
        assert cfg is not None
        n = int(rng.integers(cfg.n_followers[0], cfg.n_followers[1] + 1))
        followers = slice(1, n + 1)
        if n < self.n_max:  # padding of a smaller platoon (the row may hold a larger one)
            a1[row, n + 1 :] = a2[row, n + 1 :] = 0.0
            b1[row, n + 1 :] = 1.0
            x0[row, n + 1 :] = coefficients[row, n + 1 :] = 0.0
        a1[row, followers] = rng.uniform(*cfg.a1, size=n)
        a2[row, followers] = rng.uniform(*cfg.a2, size=n)
        b1[row, followers] = rng.uniform(*cfg.b1, size=n)
        x0[row, followers, 0] = rng.uniform(*cfg.position, size=n)
        x0[row, followers, 1] = rng.uniform(*cfg.velocity, size=n)
        coefficients[row, followers] = rng.uniform(*cfg.coefficient, size=(n, 2))
        usable = self.usable_topologies(n)
        topology = usable[int(rng.integers(len(usable)))]
        if topology == "random":
            return n, DrawnGraph(random_adjacency(rng, n, cfg.max_in_degree), self.communicated)
        return n, _named_graph(topology, n, self.communicated)

    def draw_start(
        self, rng: np.random.Generator, row: int, arrays: tuple[np.ndarray, ...], n: int
    ) -> Reference | None:
        """The episode's start, drawn after every other draw of the platoon (its loss key,
        plant, graph and effects), so that a scenario without these specs draws exactly what it
        drew before: the initial states (`initial_states`, into row `row` of the `x0` of
        `arrays`; `n` followers), then the reference profile (a drawn `reference`), returned
        (`None` for a fixed reference)."""
        states = self.scenario.initial_states
        if states is not None:
            states.draw(rng, arrays[3][row], n)
        reference = self.scenario.reference
        return reference.draw(rng) if is_drawn(reference) else None


def platoon_draws(scenario: ScenarioConfig) -> PlatoonDraws:
    """The [`PlatoonDraws`][platoon_env.scenarios.PlatoonDraws] of a scenario (made once per
    scenario)."""
    try:
        return _cached_draws(scenario)
    except TypeError:  # a scenario with an unhashable field
        return PlatoonDraws(scenario)


@functools.lru_cache(maxsize=64)
def _cached_draws(scenario: ScenarioConfig) -> PlatoonDraws:
    return PlatoonDraws(scenario)


SCENARIOS: dict[str, ScenarioConfig] = {
    "paper": ScenarioConfig(name="paper"),
    "paper-estimation": ScenarioConfig(name="paper-estimation", inputs_communicated=False),
    "paper-comm-loss": ScenarioConfig(name="paper-comm-loss", effects=(CommLoss(0.3),)),
    "paper-dag": ScenarioConfig(name="paper-dag", graph="dag"),
    "random": ScenarioConfig(
        name="random", vehicles=None, randomization=RandomizationConfig(), graph="random"
    ),
    "random-size": ScenarioConfig(
        name="random-size",
        vehicles=None,
        randomization=RandomizationConfig(n_followers=(4, 8)),
        graph="random",
    ),
    # Beyond the paper's idealizations (docs/model.md, realism models): values from the CACC
    # literature, set
    # before the baseline was measured on them.
    "paper-delay": ScenarioConfig(name="paper-delay", effects=(CommDelay(5),)),
    "random-delay": ScenarioConfig(
        name="random-delay",
        vehicles=None,
        randomization=RandomizationConfig(),
        graph="random",
        effects=(CommDelay((0, 10)),),
    ),
    "paper-noise": ScenarioConfig(name="paper-noise", effects=(MeasurementNoise(0.05, 0.05),)),
    "paper-lag": ScenarioConfig(name="paper-lag", effects=(ActuatorLag(0.1),)),
    "paper-quantized": ScenarioConfig(name="paper-quantized", effects=(Quantization(0.1, 0.05),)),
    "realistic": ScenarioConfig(
        name="realistic",
        vehicles=None,
        randomization=RandomizationConfig(),
        graph="random",
        effects=(
            CommLoss(0.1),
            CommDelay((2, 5)),
            ActuatorLag((0.05, 0.2)),
            MeasurementNoise(0.02, 0.02),
        ),
    ),
}
"""Every named scenario by name (the table of the module docstring), as
[`make_scenario`][platoon_env.scenarios.make_scenario] looks them up."""


DRAWN_R = DrawnConstant((0.5, 1.5))
"""The drawn constant reference of the `-drawn` scenarios: `r` uniform in [0.5, 1.5] (the
paper's `r = 1` in the middle), constant over the episode as Theorem 2 needs."""

DRAWN_TWINS = (
    "paper",
    "paper-estimation",
    "paper-comm-loss",
    "paper-dag",
    "paper-delay",
    "paper-noise",
    "paper-lag",
)
"""The scenarios of fixed Table I vehicles that have a `-drawn` twin."""

# Every seed a different episode: the Table I scenarios with the initial states of every vehicle
# drawn in [-1, 1] and a drawn constant r (the originals keep the paper's x0 and r = 1).
for _name in DRAWN_TWINS:
    SCENARIOS[f"{_name}-drawn"] = dataclasses.replace(
        SCENARIOS[_name], name=f"{_name}-drawn", initial_states=TABLE_I_STATES, reference=DRAWN_R
    )
del _name

# Time-varying leaders (Theorem 1: bounded r), on Table I with drawn initial states and on
# drawn platoons.
SCENARIOS.update(
    {
        "paper-stop-and-go": ScenarioConfig(
            name="paper-stop-and-go", initial_states=TABLE_I_STATES, reference=StopAndGo()
        ),
        "paper-smooth-drive": ScenarioConfig(
            name="paper-smooth-drive", initial_states=TABLE_I_STATES, reference=SmoothDrive()
        ),
        "random-stop-and-go": ScenarioConfig(
            name="random-stop-and-go",
            vehicles=None,
            randomization=RandomizationConfig(),
            graph="random",
            reference=StopAndGo(),
        ),
        "random-smooth-drive": ScenarioConfig(
            name="random-smooth-drive",
            vehicles=None,
            randomization=RandomizationConfig(),
            graph="random",
            reference=SmoothDrive(),
        ),
    }
)


def make_scenario(
    spec: str | ScenarioConfig | dict[str, Any] = "paper", **overrides: Any
) -> ScenarioConfig:
    """A scenario by name ([`SCENARIOS`][platoon_env.scenarios.SCENARIOS]), dict, or object, with
    field overrides.

    Overrides that belong to the randomization (for example `n_followers=6` or
    `topologies=("chain",)`) are applied to `randomization`. Unknown names or keys are a
    `ValueError` that lists the valid ones.
    """
    effect_changes = {k: overrides.pop(k) for k in list(overrides) if k in EFFECTS}
    if isinstance(spec, ScenarioConfig):
        base = spec
    elif isinstance(spec, str):
        if spec not in SCENARIOS:
            raise ValueError(f"unknown scenario {spec!r}; choose one of {sorted(SCENARIOS)}")
        base = SCENARIOS[spec]
    elif isinstance(spec, dict):
        # {"scenario": "paper", **overrides}, or the fields of a ScenarioConfig.
        fields_ = dict(spec)
        if "scenario" in fields_:
            return make_scenario(fields_.pop("scenario"), **fields_, **overrides, **effect_changes)
        effect_changes.update({k: fields_.pop(k) for k in list(fields_) if k in EFFECTS})
        return make_scenario(from_dict(ScenarioConfig, fields_), **overrides, **effect_changes)
    else:
        raise ValueError(f"cannot make a scenario from {spec!r}")
    if effect_changes:
        effects = {type(e).keyword: e for e in effect_specs(overrides.pop("effects", base.effects))}
        for keyword, value in effect_changes.items():
            made = EFFECTS[keyword].from_keyword(value)
            if made is None:
                effects.pop(keyword, None)
            else:
                effects[keyword] = made
        overrides["effects"] = tuple(effects.values())
    if not overrides:
        return base
    own = {f.name for f in dataclasses.fields(ScenarioConfig)}
    rand_keys = {f.name for f in dataclasses.fields(RandomizationConfig)}
    scenario_changes = {k: v for k, v in overrides.items() if k in own}
    rand_changes = {k: v for k, v in overrides.items() if k in rand_keys and k not in own}
    unknown = sorted(set(overrides) - own - rand_keys)
    if unknown:
        raise ValueError(
            f"unknown scenario key(s) {unknown}; valid keys: {sorted(own)}, the effects "
            f"{list(EFFECTS)} and, for randomized scenarios, {sorted(rand_keys)}"
        )
    if rand_changes:
        if base.randomization is None:
            raise ValueError(f"{sorted(rand_changes)} apply to randomized scenarios only")
        size = rand_changes.get("n_followers")
        if isinstance(size, (int, np.integer)) and not isinstance(size, (bool, np.bool_)):
            rand_changes["n_followers"] = (rand_changes["n_followers"],) * 2
        scenario_changes["randomization"] = dataclasses.replace(base.randomization, **rand_changes)
    if "reference" in scenario_changes:
        scenario_changes["reference"] = make_reference(scenario_changes["reference"])
    return dataclasses.replace(base, **scenario_changes)
