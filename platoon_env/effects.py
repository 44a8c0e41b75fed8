"""Imperfections of the links and the vehicles, as typed effects: spec, validation, per-episode
draw, load and application, one class each.

A scenario lists its effects in `ScenarioConfig.effects` (all off by default: the paper's
idealized platoon). Each effect is a frozen spec (what the scenario says, validated once) and a
runtime part that the engine builds from it (the arrays it needs, its per-episode draws, what
it does to a step). The engine applies them in a fixed order, by [`EffectSpec.order`][
platoon_env.effects.EffectSpec]:

| order | spec (keyword) | what it does |
|---|---|---|
| 0 | `CommLoss` (`comm_loss_prob`) | a communicated input is lost, per link and period |
| 1 | `CommDelay` (`comm_delay`) | what arrives over a link is `k` periods old |
| 2 | `ActuatorLag` (`actuator_lag`) | first-order lag `tau du_a/dt = u - u_a` before the plant |
| 3 | `MeasurementNoise` (`measurement_noise`) | Gaussian noise on measured and received states |
| 4 | `Quantization` (`quantization`) | received states rounded to a grid |

The keyword is the shortcut of [`make_scenario`][platoon_env.scenarios.make_scenario] and of the
envs (`platoon_v0.parallel_env("paper", comm_delay=5)`). Measurement effects (delay, noise,
quantization, and lag for the own input) change what the followers observe only: the true states
drive the plant, the rewards and the metrics. Every random number is either drawn once per
episode from the platoon's generator (delays and time constants drawn from a range, the noise
key; in this order, after the platoon itself) or is a counter-based hash of (episode key,
control period, link): a platoon's numbers do not depend on the batch it runs in.

Adding an effect: a spec class with its validation and keyword, a runtime class with the hooks
it needs, and its entry in [`EFFECTS`][platoon_env.effects.EFFECTS].
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from platoon_env.config import integer, real

MAX_DELAY = 100
"""Longest communication delay [control periods]."""
MAX_NOISE = 10.0
"""Largest measurement-noise standard deviation [m, m/s]."""
MAX_LAG = 10.0
"""Longest actuator time constant [s]."""
MAX_QUANTUM = 1e3
"""Coarsest quantization step [m, m/s]."""


# -- counter-based random numbers ------------------------------------------------------------------
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)


def splitmix64(z: np.ndarray, tmp: np.ndarray | None = None) -> np.ndarray:
    """SplitMix64, a counter-based hash uint64 -> uint64, of `z` in place (`tmp`: scratch of its
    shape): random numbers that depend only on (key, period, link), for any batch."""
    if tmp is None:
        tmp = np.empty_like(z)
    with np.errstate(over="ignore"):
        np.add(z, _GOLDEN, out=z)
        np.right_shift(z, np.uint64(30), out=tmp)
        np.bitwise_xor(z, tmp, out=z)
        np.multiply(z, _MIX1, out=z)
        np.right_shift(z, np.uint64(27), out=tmp)
        np.bitwise_xor(z, tmp, out=z)
        np.multiply(z, _MIX2, out=z)
        np.right_shift(z, np.uint64(31), out=tmp)
        np.bitwise_xor(z, tmp, out=z)
    return z


def lowbias32(x: np.ndarray, tmp: np.ndarray | None = None) -> np.ndarray:
    """A 32-bit integer hash (C. Wellons' lowbias32), in place: counter-based noise. `tmp`, a
    uint32 scratch array of the same shape, saves the shifts' temporaries."""
    rshift, xor, mul = np.right_shift, np.bitwise_xor, np.multiply
    if tmp is None:
        tmp = np.empty_like(x)
    xor(x, rshift(x, np.uint32(16), out=tmp), out=x)
    mul(x, np.uint32(0x7FEB352D), out=x)
    xor(x, rshift(x, np.uint32(15), out=tmp), out=x)
    mul(x, np.uint32(0x846CA68B), out=x)
    xor(x, rshift(x, np.uint32(16), out=tmp), out=x)
    return x


def _pair(name: str, value: Any, low: float, high: float, pair: str) -> tuple[float, float]:
    """A number (both entries) or a pair of numbers (`pair` names them), each in `[low, high]`."""
    if isinstance(value, (tuple, list, np.ndarray)):
        if len(value) != 2:
            raise ValueError(f"{name} must be a number or {pair}, got {value!r}")
        return (real(f"{name}[0]", value[0], low, high), real(f"{name}[1]", value[1], low, high))
    x = real(name, value, low, high)
    return (x, x)


def _range(name: str, value: Any, low: float, high: float | None, *, whole: bool) -> tuple:
    """A `(low, high)` pair with `low <= high`, each in `[low, high]` (integers when `whole`)."""
    if isinstance(value, (str, bytes)) or not hasattr(value, "__len__") or len(value) != 2:
        raise ValueError(f"{name} must be a (low, high) pair, got {value!r}")
    check = integer if whole else real
    a = check(f"{name}[0]", value[0], low, high)
    b = check(f"{name}[1]", value[1], low, high)
    if a > b:
        raise ValueError(f"{name} must have low <= high, got {value!r}")
    return (a, b)


_SP_SV = "(s_p, s_v)"
_QP_QV = "(q_p, q_v)"


NOISE_RADIUS = 6.0
"""A bound of the standard normal draws of the noise (their largest is sqrt(-2 ln 2^-25) =
5.89: the uniforms have 24 bits)."""

_STALE = 2**62  # a block start no period counter meets: the block is drawn again


# -- specs -----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class EffectSpec:
    """Base of the effect specs (frozen, validated at construction).

    Class attributes: `order` (position in the fixed order of application and of the
    per-episode draws), `keyword` (the shortcut of `make_scenario` and the envs).
    """

    order: ClassVar[int]
    keyword: ClassVar[str]

    @classmethod
    def from_keyword(cls, value: Any) -> EffectSpec | None:
        """The spec of a keyword value (`None`: the value switches the effect off)."""
        raise NotImplementedError

    def keyword_value(self) -> Any:
        """The keyword value that makes this spec (inverse of `from_keyword`)."""
        raise NotImplementedError

    def check_scenario(self, n_followers: int | None) -> None:
        """Checks that need the scenario (`n_followers`: the fixed platoon's size, or `None`
        for a randomized scenario)."""

    @property
    def draws_per_episode(self) -> bool:
        """Whether the effect draws from the platoon's generator at every reset."""
        return False


@dataclass(frozen=True)
class CommLoss(EffectSpec):
    """Each communicated input is lost with probability `probability`, independently per link
    and control period (a lost input reads 0 with its received flag 0; a controller falls back
    on its estimator). States always arrive."""

    probability: float

    order: ClassVar[int] = 0
    keyword: ClassVar[str] = "comm_loss_prob"

    def __post_init__(self) -> None:
        p = real("comm_loss_prob", self.probability, 0.0, 1.0)
        if p == 0.0:
            raise ValueError("comm_loss_prob must be > 0 for a CommLoss effect (0: no effect)")
        object.__setattr__(self, "probability", p)

    @classmethod
    def from_keyword(cls, value: Any) -> CommLoss | None:
        return None if real("comm_loss_prob", value, 0.0, 1.0) == 0.0 else cls(value)

    def keyword_value(self) -> float:
        return self.probability


@dataclass(frozen=True)
class CommDelay(EffectSpec):
    """What a follower receives over a link, the sender's state and (where communicated) its
    input, is `periods` control periods old.

    `periods`: an integer (every link), a `(low, high)` pair (drawn per link and episode,
    uniformly in `[low, high]`), or an `(N+1, N+1)` integer matrix of a fixed platoon (`[i, j]`
    for the link `j -> i`). At most [`MAX_DELAY`][platoon_env.effects.MAX_DELAY]. Before a link
    has carried `k` periods of an episode it delivers the initial state.
    """

    periods: int | tuple[int, int] | tuple[tuple[int, ...], ...]

    order: ClassVar[int] = 1
    keyword: ClassVar[str] = "comm_delay"

    def __post_init__(self) -> None:
        value = self.periods
        if (
            isinstance(value, (tuple, list))
            and len(value) == 2
            and not hasattr(value[0], "__len__")
        ):
            value = _range("comm_delay", value, 0, None, whole=True)
            if value[1] > MAX_DELAY:
                raise ValueError(
                    f"comm_delay range must be in [0, {MAX_DELAY}] periods, got {value}"
                )
        elif isinstance(value, (list, tuple, np.ndarray)):
            matrix = np.asarray(value)
            if (
                matrix.ndim != 2
                or matrix.shape[0] != matrix.shape[1]
                or matrix.dtype.kind not in "iu"
            ):
                raise ValueError(
                    f"a comm_delay matrix must be a square (N+1, N+1) integer matrix, got "
                    f"{matrix.dtype} of shape {matrix.shape}"
                )
            if matrix.size and (matrix.min() < 0 or matrix.max() > MAX_DELAY):
                raise ValueError(f"comm_delay entries must be in [0, {MAX_DELAY}] periods")
            value = tuple(tuple(int(k) for k in row) for row in matrix)
        else:
            value = integer("comm_delay", value, 0, MAX_DELAY)
            if value == 0:
                raise ValueError("comm_delay must be > 0 for a CommDelay effect (0: no effect)")
        object.__setattr__(self, "periods", value)

    @classmethod
    def from_keyword(cls, value: Any) -> CommDelay | None:
        if (
            not isinstance(value, (tuple, list, np.ndarray))
            and integer("comm_delay", value, 0, MAX_DELAY) == 0
        ):
            return None
        return cls(value)

    def keyword_value(self) -> Any:
        return self.periods

    @property
    def is_matrix(self) -> bool:
        return isinstance(self.periods, tuple) and isinstance(self.periods[0], tuple)

    @property
    def draws_per_episode(self) -> bool:
        return isinstance(self.periods, tuple) and not self.is_matrix

    @property
    def max_periods(self) -> int:
        """The longest delay the effect can give."""
        if isinstance(self.periods, int):
            return self.periods
        if self.is_matrix:
            return max(max(row) for row in self.periods)  # type: ignore[arg-type]
        return int(self.periods[1])  # type: ignore[index]

    def check_scenario(self, n_followers: int | None) -> None:
        if not self.is_matrix:
            return
        if n_followers is None:
            raise ValueError(
                "a comm_delay matrix needs fixed vehicles (a (low, high) range draws delays in a "
                "randomized scenario)"
            )
        if len(self.periods) != n_followers + 1:
            n = n_followers + 1
            raise ValueError(
                f"a comm_delay matrix must be ({n}, {n}) integers, got {len(self.periods)} rows"
            )


@dataclass(frozen=True)
class ActuatorLag(EffectSpec):
    """A first-order actuator between command and plant, `tau_i du_a/dt = u_i - u_a` (Ploeg et
    al. 2011's engine model), per follower; the plant is driven by `u_a` and the follower
    observes `u_a` as its own input (communicated inputs are the commands). `tau` [s]: a number,
    or `(low, high)` drawn per follower and episode. The plant is then third order, outside the
    paper's matching conditions. RK4 needs a step of at most `2 tau`."""

    tau: float | tuple[float, float]

    order: ClassVar[int] = 2
    keyword: ClassVar[str] = "actuator_lag"

    def __post_init__(self) -> None:
        if isinstance(self.tau, (tuple, list, np.ndarray)):
            tau = _range("actuator_lag", self.tau, 0.0, MAX_LAG, whole=False)
            if not tau[0] > 0.0:
                raise ValueError(f"actuator_lag range must be in (0, {MAX_LAG:g}] s, got {tau}")
        else:
            tau = real("actuator_lag", self.tau, 0.0, MAX_LAG, low_open=True)
        object.__setattr__(self, "tau", tau)

    @classmethod
    def from_keyword(cls, value: Any) -> ActuatorLag | None:
        if (
            not isinstance(value, (tuple, list, np.ndarray))
            and real("actuator_lag", value, 0.0, MAX_LAG) == 0.0
        ):
            return None
        return cls(value)

    def keyword_value(self) -> Any:
        return self.tau

    @property
    def draws_per_episode(self) -> bool:
        return isinstance(self.tau, tuple)

    @property
    def min_tau(self) -> float:
        """The shortest time constant [s] the effect can draw."""
        return self.tau[0] if isinstance(self.tau, tuple) else self.tau


@dataclass(frozen=True)
class MeasurementNoise(EffectSpec):
    """Additive Gaussian noise of standard deviation `(position_std [m], velocity_std [m/s])`
    on the follower's own measured state and, independently, on every state it receives, drawn
    per control period. The true state drives the plant, the reward and the metrics."""

    position_std: float
    velocity_std: float

    order: ClassVar[int] = 3
    keyword: ClassVar[str] = "measurement_noise"

    def __post_init__(self) -> None:
        sp, sv = _pair(
            "measurement_noise", (self.position_std, self.velocity_std), 0.0, MAX_NOISE, _SP_SV
        )
        if sp == sv == 0.0:
            raise ValueError("measurement_noise must be > 0 for a MeasurementNoise effect")
        object.__setattr__(self, "position_std", sp)
        object.__setattr__(self, "velocity_std", sv)

    @classmethod
    def from_keyword(cls, value: Any) -> MeasurementNoise | None:
        sp, sv = _pair("measurement_noise", value, 0.0, MAX_NOISE, _SP_SV)
        return None if sp == sv == 0.0 else cls(sp, sv)

    def keyword_value(self) -> tuple[float, float]:
        return (self.position_std, self.velocity_std)

    @property
    def draws_per_episode(self) -> bool:
        return True  # the episode's noise key


@dataclass(frozen=True)
class Quantization(EffectSpec):
    """Received states rounded to the nearest multiple of `(position_step [m], velocity_step
    [m/s])` (a step of 0 leaves that component exact): a link of finite resolution. Applied to
    what arrives over every link (follower and leader slots, after delay and noise); the
    follower's own measurement is not quantized."""

    position_step: float
    velocity_step: float

    order: ClassVar[int] = 4
    keyword: ClassVar[str] = "quantization"

    def __post_init__(self) -> None:
        qp, qv = _pair(
            "quantization", (self.position_step, self.velocity_step), 0.0, MAX_QUANTUM, _QP_QV
        )
        if qp == qv == 0.0:
            raise ValueError("quantization must be > 0 for a Quantization effect")
        object.__setattr__(self, "position_step", qp)
        object.__setattr__(self, "velocity_step", qv)

    @classmethod
    def from_keyword(cls, value: Any) -> Quantization | None:
        qp, qv = _pair("quantization", value, 0.0, MAX_QUANTUM, _QP_QV)
        return None if qp == qv == 0.0 else cls(qp, qv)

    def keyword_value(self) -> tuple[float, float]:
        return (self.position_step, self.velocity_step)


EFFECTS: dict[str, type[EffectSpec]] = {
    cls.keyword: cls for cls in (CommLoss, CommDelay, ActuatorLag, MeasurementNoise, Quantization)
}
"""Every effect spec class by its keyword, in the order of application."""


def effect_specs(effects: Any) -> tuple[EffectSpec, ...]:
    """Validated effects in their fixed order: specs, or dicts `{"kind": keyword, ...fields}`
    (JSON); at most one of each kind."""
    if isinstance(effects, (EffectSpec, dict, str)) or not isinstance(effects, Sequence):
        raise TypeError(f"effects must be a sequence of effect specs, got {effects!r}")
    specs: list[EffectSpec] = []
    for item in effects:
        if isinstance(item, dict):
            item = dict(item)
            kind = item.pop("kind", None)
            if kind not in EFFECTS:
                raise ValueError(f"unknown effect kind {kind!r}; choose one of {list(EFFECTS)}")
            try:
                item = EFFECTS[kind](**item)
            except TypeError as err:
                raise ValueError(f"bad fields for effect {kind!r}: {err}") from None
        if not isinstance(item, EffectSpec):
            raise TypeError(f"an effect must be an effect spec or a dict, got {item!r}")
        specs.append(item)
    kinds = [type(s).keyword for s in specs]
    repeated = sorted({k for k in kinds if kinds.count(k) > 1})
    if repeated:
        raise ValueError(f"effects repeat a kind: {repeated} (one spec per kind)")
    return tuple(sorted(specs, key=lambda s: s.order))


def effect_dict(spec: EffectSpec) -> dict[str, Any]:
    """A spec as a JSON-able dict `{"kind": keyword, ...fields}` (inverse of `effect_specs`)."""
    fields = {k: v for k, v in vars(spec).items()}
    return {"kind": type(spec).keyword, **fields}


# -- runtime ---------------------------------------------------------------------------------------
class Effect:
    """The runtime part of an effect, built by the engine; hooks default to nothing.

    Hooks: `draw(rng, row, draws, size)` per episode into `draws` (buffers of `buffers(k)`),
    `load(index, draws)` after the engine loaded or reset platoons `index`, `reset(index)` at
    every episode start, `end_period()` after every control period, `end_step()` after every
    env step, `measure(rows)` on the measured signals of the current period, and
    `state()` / `load_state(state)` for [`state_dict`][platoon_env.engine.PlatoonEngine.state_dict].
    """

    spec: EffectSpec

    def buffers(self, k: int) -> dict[str, np.ndarray]:
        return {}

    def draw(self, rng: np.random.Generator, row: int, draws: dict, size: int) -> None:
        pass

    def load(self, index: np.ndarray, draws: dict[str, np.ndarray]) -> None:
        pass

    def reset(self, index: np.ndarray | None) -> None:
        pass

    def state(self) -> dict[str, np.ndarray]:
        return {}

    def load_state(self, state: dict[str, np.ndarray]) -> None:
        for key, value in self.state().items():
            value[...] = state[key]

    # Hot-path hooks are looked up once: an effect without one is not called for it.
    end_period: Any = None
    end_step: Any = None
    measure: Any = None
    touches: frozenset[str] = frozenset()
    """What `measure` changes of the measurement: "own" (the follower's measured state) and
    "neighbors" (what it receives); the channel copies only those from the truth."""

    def observed(self) -> dict[str, np.ndarray]:
        """Observation fields read from another signal than the measurement (field name ->
        its source, `(components, B, N)`), e.g. the own input under actuator lag."""
        return {}

    def state_margin(self) -> float:
        """How far beyond the true state a measured or received state can be [m, m/s]: the
        observation's state bounds are the divergence bound plus the effects' margins."""
        return 0.0


class LossRuntime(Effect):
    """Which communicated inputs arrive: a SplitMix64 hash of (episode key, period, link)
    against the loss probability, drawn after every env step for the period that follows."""

    def __init__(self, spec: CommLoss, channel: Any, plant: Any = None):
        self.spec = spec
        self.channel = channel
        d, b, n = channel.comm.shape
        self.probability = spec.probability
        link = np.arange(n * d, dtype=np.uint64).reshape(n, d).T  # link i D + k, slot-major
        self._link = link[:, None, :]
        self._mult = np.full((1, b, 1), n * d + 1, dtype=np.uint64)
        self._hash = np.zeros((d, b, n), dtype=np.uint64)
        self._tmp = np.zeros((d, b, n), dtype=np.uint64)
        self._uniform = np.zeros((d, b, n), dtype=np.float64)

    def load(self, index: np.ndarray, draws: dict[str, np.ndarray]) -> None:
        sizes = self.channel.n_active[index]
        self._mult[0, index, 0] = sizes * self.channel.slots + 1

    def end_step(self) -> None:
        ch = self.channel
        z, tmp = self._hash, self._tmp
        steps = ch.steps.astype(np.uint64)
        with np.errstate(over="ignore"):
            np.multiply(steps[None, :, None], self._mult, out=z)
            np.add(z, self._link, out=z)
            splitmix64(z, tmp)
            np.bitwise_xor(ch.loss_keys[None, :, None], z, out=z)
            splitmix64(z, tmp)
        np.right_shift(z, np.uint64(11), out=z)
        uniform = self._uniform
        np.copyto(uniform, z, casting="unsafe")
        np.multiply(uniform, 1.0 / 2**53, out=uniform)
        np.greater_equal(uniform, self.probability, out=ch.received)
        np.logical_and(ch.comm, ch.received, out=ch.received)
        np.copyto(ch.received_f, ch.received)


class DelayRuntime(Effect):
    """A ring of the last `max_delay + 1` periods' signals; a link delayed by `k` periods reads
    the entry written `k` periods ago (the initial state before the episode had `k` periods)."""

    def __init__(self, spec: CommDelay, channel: Any, plant: Any = None):
        self.spec = spec
        self.channel = channel
        d1, b, n = channel.gather.shape
        self.ring = spec.max_periods + 1
        self.period = 0  # control periods since the engine was made: the ring's clock
        # (component, ring position, entry): a slot's delayed value is one flat index per
        # component, ring position * (size + 1) + entry
        self.history = np.zeros((3, self.ring, channel.signals.shape[1]), dtype=channel.dtype)
        self.delay = np.zeros((d1, b, n), dtype=np.int64)
        # The gather positions of every ring phase, when they fit in 16 MB: one take a period.
        self._positions = None
        if self.ring * d1 * b * n <= 2**21:
            self._positions = np.zeros((self.ring, d1, b, n), dtype=np.intp)

    touches = frozenset({"neighbors"})

    def buffers(self, k: int) -> dict[str, np.ndarray]:
        if not self.spec.draws_per_episode:
            return {}
        return {"delay": np.zeros((k, *self.delay.shape[::2]), dtype=np.int64)}

    def draw(self, rng: np.random.Generator, row: int, draws: dict, size: int) -> None:
        if not self.spec.draws_per_episode:
            return
        low, high = self.spec.periods  # type: ignore[misc]
        draws["delay"][row, :, :size] = rng.integers(
            low, high + 1, size=(self.delay.shape[0], size)
        )

    def load(self, index: np.ndarray, draws: dict[str, np.ndarray]) -> None:
        ch, periods = self.channel, self.spec.periods
        used = ch.weight[:, index] > 0  # (D+1, k, N)
        if isinstance(periods, int):
            self.delay[:, index] = np.where(used, periods, 0)
        elif not self.spec.is_matrix:
            self.delay[:, index] = np.where(used, draws["delay"].transpose(1, 0, 2), 0)
        else:  # a matrix [receiver, sender] of a fixed graph
            matrix = np.asarray(periods)
            local = ch.local[:, index]  # node per slot, -1 empty
            receiver = np.arange(1, ch.n_followers + 1)[None, None, :]
            self.delay[:, index] = np.where(local >= 0, matrix[receiver, np.maximum(local, 0)], 0)
        self._place(index)

    def _positions_at(self, phase: int, sel: Any) -> np.ndarray:
        """Flat history positions of what the slots of platoons `sel` receive at a ring phase:
        `((phase - delay) mod ring) * (size + 1) + gather`, (D+1, k, N)."""
        pos = phase - self.delay[:, sel]  # ring position of each slot's delayed value
        pos += self.ring * (pos < 0)  # (phase - delay) mod ring, without an integer modulo
        pos *= self.channel.signals.shape[1]
        pos += self.channel.gather[:, sel]
        return pos

    def _place(self, index: np.ndarray | None) -> None:
        if self._positions is None:
            return
        sel = slice(None) if index is None else index
        for phase in range(self.ring):
            self._positions[phase][:, sel] = self._positions_at(phase, sel)

    def reset(self, index: np.ndarray | None) -> None:
        # before a link carried k periods, it delivers the initial state
        entries = self.channel.entries(index)
        self.history[:, :, entries] = self.channel.signals[:, None, entries]

    def end_period(self) -> None:
        self.period += 1
        self.history[:, self.period % self.ring] = self.channel.signals

    def measure(self, m: Any) -> None:
        phase = self.period % self.ring
        if m.rows is None and self._positions is not None:
            pos = self._positions[phase]
        else:
            pos = self._positions_at(phase, m.sel)
        np.take(self.history.reshape(3, -1), pos, axis=1, out=m.neighbor)

    def state(self) -> dict[str, np.ndarray]:
        return {"history": self.history, "delay": self.delay, "period": self._period_array}

    @property
    def _period_array(self) -> np.ndarray:
        return np.array(self.period, dtype=np.int64)

    def load_state(self, state: dict[str, np.ndarray]) -> None:
        self.history[...] = state["history"]
        self.delay[...] = state["delay"]
        self.period = int(state["period"])
        self._place(None)


class LagRuntime(Effect):
    """The actuators' time constants, drawn or fixed, installed in the plant (which integrates
    `u_a`); the follower observes `u_a` as its own input."""

    def __init__(self, spec: ActuatorLag, channel: Any, plant: Any):
        self.spec = spec
        self.plant = plant
        self.n_followers = channel.n_followers

    def buffers(self, k: int) -> dict[str, np.ndarray]:
        return {"tau": np.ones((k, self.n_followers))}

    def draw(self, rng: np.random.Generator, row: int, draws: dict, size: int) -> None:
        tau = self.spec.tau
        if isinstance(tau, tuple):
            draws["tau"][row, :size] = rng.uniform(tau[0], tau[1], size=size)
        else:
            draws["tau"][row] = tau

    def load(self, index: np.ndarray, draws: dict[str, np.ndarray]) -> None:
        self.plant.set_time_constants(index, draws["tau"])

    def observed(self) -> dict[str, np.ndarray]:
        return {"own_input": self.plant.applied[None]}

    def state(self) -> dict[str, np.ndarray]:
        return {"applied": self.plant.applied, "inverse_lag": self.plant.inverse_lag}


class NoiseRuntime(Effect):
    """Counter-based Gaussian noise of (episode key, period, measurement): lowbias32 hashes,
    then Box-Muller on 24-bit uniforms in float32 (numpy's float32 `cos`/`sin` are vectorized,
    its float64 ones scalar: the noise would cost the batched env two thirds of its speed)."""

    def __init__(self, spec: MeasurementNoise, channel: Any, plant: Any = None):
        self.spec = spec
        self.channel = channel
        d1, b, n = channel.gather.shape
        d = d1 - 1
        self.std = np.array([spec.position_std, spec.velocity_std], dtype=np.float64)
        self.keys = np.zeros((2, b), dtype=np.uint32)
        self._pairs = np.uint32((d + 2) * n)  # measurements per period
        self._measurement = np.arange((d + 2) * n, dtype=np.uint32).reshape(d + 2, 1, n)
        grid = (d + 2) * b * n
        # Few platoons (the cost is numpy's per call): the noise of the next `blocks`
        # observations of every platoon is drawn at once (the numbers of (key, period,
        # measurement) do not depend on when they are drawn). Observations are every `stride`
        # control periods (the env's action repeat). Many platoons (the cost is arithmetic):
        # only the measurements that are taken are drawn (the own state, and the slots with a
        # link), each observation.
        self.stride = channel.action_repeat
        self.compact = grid > 4096
        self.blocks = 1 if self.compact else max(1, min(64, 2**16 // grid))
        self._block = np.zeros((2, d + 2, self.blocks, b, n))
        self._first = np.zeros(b, dtype=np.int64)  # period of each platoon's block entry 0
        # the period each platoon's block entry is for (first + stride j), (blocks, B)
        self._expected = np.zeros((self.blocks, b), dtype=np.int64)
        self._late = np.zeros(b, dtype=bool)
        self._next = self.blocks  # the block entry of the next observation (none yet)
        self._entries: tuple | None = None  # compact: (platoon, flat index, measurement)
        self._graphs = -1  # the channel's graph version of the entries

    touches = frozenset({"own", "neighbors"})

    def buffers(self, k: int) -> dict[str, np.ndarray]:
        return {"noise_key": np.zeros(k, dtype=np.uint64)}

    def draw(self, rng: np.random.Generator, row: int, draws: dict, size: int) -> None:
        draws["noise_key"][row] = rng.bit_generator.random_raw()

    def load(self, index: np.ndarray, draws: dict[str, np.ndarray]) -> None:
        keys = draws["noise_key"]
        self.keys[0, index] = (keys & np.uint64(0xFFFFFFFF)).astype(np.uint32)
        self.keys[1, index] = (keys >> np.uint64(32)).astype(np.uint32)
        self._first[index] = _STALE  # their block is drawn again at their next observation
        self._expected[:, index] = _STALE
        self._entries = None  # (compact) the entries' keys are gathered again

    def gaussians(self, counters: np.ndarray, key0: np.ndarray, key1: np.ndarray) -> np.ndarray:
        """Standard-deviation-scaled normal pairs (2, *counters.shape) of uint32 counters
        `period * measurements + measurement` and their platoons' keys (broadcast to them):
        lowbias32 hashes of (key, counter), then Box-Muller on 24-bit uniforms. Element-wise:
        a number depends on its counter and keys only. `counters` (of the broadcast shape) is
        overwritten."""
        x = np.bitwise_xor(counters, key0, out=counters)  # the counters are consumed
        tmp = np.empty_like(x)
        lowbias32(x, tmp)
        y = np.bitwise_xor(x, key1, out=np.empty_like(x))
        lowbias32(y, tmp)
        f32 = np.float32
        radius = np.right_shift(x, np.uint32(8), out=x).astype(f32)
        radius += f32(0.5)
        radius *= f32(2.0**-24)
        np.log(radius, out=radius)
        radius *= f32(-2.0)
        np.sqrt(radius, out=radius)
        angle = np.right_shift(y, np.uint32(8), out=y).astype(f32)
        angle *= f32(2.0 * math.pi * 2.0**-24)
        noise = np.empty((2, *angle.shape))  # float64
        # float32 cos and radius multiplied in float64: the product of two float32 is exact there
        trig = np.cos(angle)
        np.multiply(trig, radius, out=noise[0], dtype=np.float64)
        np.sin(angle, out=trig)
        np.multiply(trig, radius, out=noise[1], dtype=np.float64)
        noise *= self.std.reshape(2, *(1,) * angle.ndim)
        return noise

    def noise(self, steps: np.ndarray, key0: np.ndarray, key1: np.ndarray) -> np.ndarray:
        """The noise (2, D+2, k, N) of platoons with period counters `steps` and keys
        `key0, key1` (k,): entry 0 the own measurement, then one per received slot."""
        # (D+2, k, N) counters; uint32 array arithmetic wraps mod 2**32 (no warning for arrays)
        counters = steps.astype(np.uint32)[None, :, None] * self._pairs + self._measurement
        return self.gaussians(counters, key0[None, :, None], key1[None, :, None])

    def sample(self, rows: np.ndarray | None) -> np.ndarray:
        """The noise of the current period, (2, D+2, k, N) (of `rows`; all: None)."""
        steps = self.channel.steps
        if rows is not None:
            return self.noise(steps[rows], self.keys[0, rows], self.keys[1, rows])
        if self.compact:
            return self._sample_taken(steps)
        j, n = self._next, self.blocks
        if j < n:
            late = np.not_equal(self._expected[j], steps, out=self._late)  # reset since drawn
            if np.logical_or.reduce(late):
                self._draw_block(np.flatnonzero(late), j)
        else:
            j = 0
            self._draw_block(None, 0)
        self._next = j + 1
        return self._block[:, :, j]

    def _draw_block(self, rows: np.ndarray | None, j: int) -> None:
        """The block of platoons `rows` (all: None) so that its entry `j` is the current period
        (entry `i` is `stride (i - j)` periods after it)."""
        sel = slice(None) if rows is None else rows
        first = self.channel.steps[sel] - self.stride * j
        self._first[sel] = first
        n, k = self.blocks, first.shape[0]
        periods = first[None, :] + self.stride * np.arange(n)[:, None]  # (blocks, k)
        key0 = np.broadcast_to(self.keys[0, sel], (n, k)).ravel()
        key1 = np.broadcast_to(self.keys[1, sel], (n, k)).ravel()
        noise = self.noise(periods.ravel(), key0, key1)  # (2, D+2, blocks k, N)
        noise = noise.reshape(*noise.shape[:2], n, k, -1)
        noise[:, 1:] *= self.channel.used[:, sel][:, None]  # slots without a link get none
        self._block[:, :, :, sel] = noise
        self._expected[:, sel] = periods

    def _sample_taken(self, steps: np.ndarray) -> np.ndarray:
        """Compact: the noise of the measurements taken (every own state, the slots with a
        link) in a grid of zeros (2, D+2, B, N), the others zero."""
        ch = self.channel
        out = self._block[:, :, 0]
        if self._graphs != ch.graph_version or self._entries is None:
            taken = np.concatenate([np.ones((1, *ch.used.shape[1:]), bool), ch.used])
            flat = np.flatnonzero(taken)
            per_platoon = taken.shape[2]
            platoon = (flat // per_platoon) % taken.shape[1]
            measurement = (flat // (taken.shape[1] * per_platoon)) * per_platoon + (
                flat % per_platoon
            )
            both = np.concatenate([flat, flat + taken.size])  # the entries of both components
            keys = (np.take(self.keys[0], platoon), np.take(self.keys[1], platoon))
            self._entries = (platoon, both, measurement.astype(np.uint32), keys)
            self._graphs = ch.graph_version
            out[...] = 0.0
        platoon, both, measurement, (key0, key1) = self._entries
        counters = np.take(steps, platoon).astype(np.uint32)
        counters *= self._pairs
        counters += measurement
        noise = self.gaussians(counters, key0, key1)
        out.reshape(-1)[both] = noise.reshape(-1)
        return out

    def state_margin(self) -> float:
        # Box-Muller on 24-bit uniforms: |n| <= std sqrt(-2 ln(2^-25)) < 5.9 std, exactly
        return NOISE_RADIUS * float(self.std.max())

    def measure(self, m: Any) -> None:
        noise = self.sample(m.rows)
        m.own[:2] += noise[:, 0]
        if m.rows is None:  # the slots without a link have zero noise already
            m.neighbor[:2] += noise[:, 1:]
        else:
            m.neighbor[:2] += noise[:, 1:] * m.used  # empty slots stay zero

    def state(self) -> dict[str, np.ndarray]:
        return {"noise_keys": self.keys}


class QuantizationRuntime(Effect):
    """Received states rounded to multiples of the steps (round half to even, numpy's)."""

    def __init__(self, spec: Quantization, channel: Any, plant: Any = None):
        self.spec = spec
        steps = np.array([spec.position_step, spec.velocity_step])
        active = steps > 0
        self._components = np.flatnonzero(active)
        self._steps = steps[active][:, None, None, None]

    touches = frozenset({"neighbors"})

    def state_margin(self) -> float:
        return 0.5 * float(self._steps.max())  # rounding to the nearest multiple

    def measure(self, m: Any) -> None:
        c = self._components
        x = m.neighbor[c] if c.size < 2 else m.neighbor[:2]
        x /= self._steps  # (a division: x * (1 / q) can round the other way at a half)
        np.round(x, out=x)
        x *= self._steps
        if c.size < 2:
            m.neighbor[c] = x


RUNTIMES: dict[type[EffectSpec], type[Effect]] = {
    CommLoss: LossRuntime,
    CommDelay: DelayRuntime,
    ActuatorLag: LagRuntime,
    MeasurementNoise: NoiseRuntime,
    Quantization: QuantizationRuntime,
}
"""The runtime class of every effect spec."""
