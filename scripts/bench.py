"""Throughput of the platoon envs against peer simulators, measured in one process and run.

Usage:

```bash
python scripts/bench.py                      # everything (several minutes)
python scripts/bench.py --quick              # a few seconds (CI smoke test)
python scripts/bench.py --parts batched vmas --batch-sizes 4096
python scripts/bench.py --json runs/bench.json
```

What it measures, single-threaded (`OMP_NUM_THREADS` / BLAS threads / torch threads = 1; numpy's
element-wise ufuncs are single-threaded anyway):

* `parallel`: the PettingZoo ParallelEnv (paper scenario, 6 followers): 64 pre-drawn random
  action dicts, reset when the episode ends; steps/s over a fixed number of steps.
* `batched`: `platoon_env.vector_env.PlatoonVectorEnv` at each batch size, scenario and
  dtype: 16 pre-drawn random action arrays (B, N, 1), auto-resets included (open-loop, random
  actions make platoons diverge and reset every few hundred steps), timed after a warm-up into
  that steady state. Also `batched, PD loop`: the same env under a stabilizing local PD
  (bounded states, no resets), only `env.step` timed.
* `mrac`: the batched closed loop with the MRAC baseline (`make_policy("mrac")`:
  `policy.act` + `env.step` + per-platoon policy resets), when `baselines` is importable;
  then the same loop with each robust and lag-aware variant (`MRAC_FAMILY`), and its rate
  as a share of the MRAC's (target: >= 50 %).
* `realism`: the cost of the realism effects (docs/model.md, realism models): the batched env
  (`--realism-batch-sizes`) and the ParallelEnv, both on `--realism-scenario` under the
  stabilizing PD (only `env.step` timed), without effects and with all three at the values of
  the `realistic` scenario (`comm_delay` (2, 5) periods, `measurement_noise` 0.02,
  `actuator_lag` (0.05, 0.2) s; its 10 % losses are left out), and with each effect alone.
  Variants are timed in turns, `--repeats` rounds, in the same run; printed: steps/s with
  effects over steps/s without (targets: >= 70 % batched, >= 80 % ParallelEnv).
* `mpe2`: `simple_spread_v4` (and `simple_spread_v3` where the installed `mpe2` still
  has it) parallel env, N = 6, continuous actions, 64 pre-drawn random action dicts, reset when
  done (the same loop as `parallel`).
* `vmas`: VMAS `navigation`, 6 agents, device cpu, `num_envs` from `--vmas-envs`,
  8 pre-drawn random action lists.
* `memory`: peak traced memory (`tracemalloc`: numpy buffers and Python objects) of making,
  resetting and stepping the batched env, per platoon.
* `horizon`: cost per `env.step` over the first and the last 10 % of one long episode
  (closed loop with a local PD so that no platoon diverges; only `env.step` is timed).
* `size`: cost per `env.step` and per agent-step for N followers on a chain graph (same PD,
  timed over the steps before any platoon could diverge).

Each rate is the median (and best) of `--repeats` timed runs of `--duration` seconds.
Peers are optional (`pip install -e .[bench]`); a missing one is a row of the table that says
"not installed" (and a line of the log).
The numbers depend on the machine and its load: the header prints both.
"""

from __future__ import annotations

import dataclasses
import gc
import json
import os
import platform
import time
import tracemalloc
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # before numpy (and torch) are imported

import cli  # noqa: E402
import numpy as np  # noqa: E402

from platoon_env import platoon_v0  # noqa: E402
from platoon_env.config import integer, real  # noqa: E402
from platoon_env.scenarios import MAX_FOLLOWERS, make_scenario  # noqa: E402
from platoon_env.vector_env import PlatoonVectorEnv  # noqa: E402

CLOCK = time.perf_counter  # set by Args (--clock)
PARTS = (
    "parallel",
    "batched",
    "mrac",
    "agents",
    "realism",
    "mpe2",
    "vmas",
    "memory",
    "horizon",
    "size",
)
AGENTS = ("ppo-1", "residual-ppo-1", "recurrent-ppo-1", "sac-1")
"""One shipped agent of each kind, timed by the `agents` part."""
REALISM = ("comm_delay", "measurement_noise", "actuator_lag")
"""The realism effects (docs/model.md), timed at the values of the `realistic` scenario."""
MPE2_VERSIONS = ("simple_spread_v4", "simple_spread_v3")
"""mpe2's simple_spread, newest first (the `x mpe2` column: the first one measured)."""


@dataclass
class Args:
    """Benchmark options (`--quick` shrinks every size and duration)."""

    parts: tuple[str, ...] = PARTS
    """Which measurements to run (any of: parallel batched mrac realism mpe2 vmas memory horizon
    size)."""
    quick: bool = False
    """A few seconds in all: tiny batches and durations (for CI)."""
    duration: float = 2.0
    """Seconds per timed run."""
    repeats: int = 3
    """Timed runs per measurement (median and best are reported)."""
    parallel_steps: int = 20000
    """Steps per timed run of the ParallelEnv and mpe2 loops."""
    parallel_repeats: int = 7
    """Timed runs of the ParallelEnv and mpe2 loops."""
    batch_sizes: tuple[int, ...] = (1, 64, 1024, 4096, 16384)
    warmup_steps: int = 1000
    """Batched env: steps run before timing (capped by `warmup_seconds`), so that the timed
    runs see the steady state of random actions, auto-resets included (platoons diverge after
    a few hundred steps)."""
    warmup_seconds: float = 8.0
    closed_loop_batch_sizes: tuple[int, ...] = (1024, 4096)
    """Batched env also timed under a stabilizing PD (states stay bounded, no resets; only
    `env.step` is timed): float64 `sin` costs about twice as much on the large states that
    random actions produce before divergence."""
    closed_loop_steps: int = 300
    scenarios: tuple[str, ...] = ("paper", "random")
    dtypes: tuple[str, ...] = ("float64", "float32")
    mrac_batch_sizes: tuple[int, ...] = (1024, 4096)
    realism_scenario: str = "random"
    """Base scenario of the realism comparison (the `realistic` scenario is `random` with the
    effects)."""
    realism_batch_sizes: tuple[int, ...] = (1024,)
    realism_steps: int = 300
    """Batched env steps per timed run of the realism comparison (the first 20 % not counted)."""
    realism_parallel_steps: int = 4000
    """ParallelEnv steps per timed run of the realism comparison."""
    vmas_envs: tuple[int, ...] = (1024, 4096)
    memory_batch_sizes: tuple[int, ...] = (1024, 4096, 16384, 65536)
    horizon_batch: int = 1024
    horizon_steps: int = 10000
    size_batch: int = 1024
    sizes: tuple[int, ...] = (6, 24, 96)
    size_steps: int = 300
    size_agents: int = 24576
    """The second size series keeps B N at this (B = size_agents / N)."""
    seed: int = 0
    clock: str = "wall"
    """`wall` (time.perf_counter) or `cpu` (time.process_time: this process's CPU time, for a
    machine shared with other jobs)."""
    json: str | None = None
    """Also write every result to this JSON file."""

    def check(self) -> None:
        """`ValueError`/`TypeError` naming the flag of a size or duration out of range."""
        real("--duration", self.duration, 0.0, 3600.0, low_open=True)
        real("--warmup-seconds", self.warmup_seconds, 0.0, 3600.0)
        for name in ("repeats", "parallel_repeats"):
            integer(f"--{name.replace('_', '-')}", getattr(self, name), 1, 1000)
        for name in (
            "parallel_steps",
            "closed_loop_steps",
            "realism_steps",
            "realism_parallel_steps",
            "horizon_steps",
            "size_steps",
        ):
            integer(f"--{name.replace('_', '-')}", getattr(self, name), 1, 10**8)
        integer("--warmup-steps", self.warmup_steps, 0, 10**8)
        for name in ("horizon_batch", "size_batch", "size_agents"):
            integer(f"--{name.replace('_', '-')}", getattr(self, name), 1, 1 << 20)
        for name in (
            "batch_sizes",
            "closed_loop_batch_sizes",
            "mrac_batch_sizes",
            "realism_batch_sizes",
            "vmas_envs",
            "memory_batch_sizes",
        ):
            for k, size in enumerate(getattr(self, name)):
                integer(f"--{name.replace('_', '-')}[{k}]", size, 1, 1 << 20)
        for k, size in enumerate(self.sizes):
            integer(f"--sizes[{k}]", size, 1, MAX_FOLLOWERS)
        integer("--seed", self.seed, 0, 2**63 - 1)
        for name in ("scenarios", "dtypes"):
            if not getattr(self, name):
                raise ValueError(f"--{name} needs at least one value")
        for dtype in self.dtypes:
            if dtype not in ("float64", "float32"):
                raise ValueError(f"--dtypes are float64 or float32, got {dtype!r}")

    def __post_init__(self) -> None:
        if self.clock not in ("wall", "cpu"):
            raise ValueError(f"clock must be 'wall' or 'cpu', got {self.clock!r}")
        global CLOCK
        CLOCK = time.perf_counter if self.clock == "wall" else time.process_time
        unknown = sorted(set(self.parts) - set(PARTS))
        if unknown:
            raise ValueError(f"unknown part(s) {unknown}; choose from {list(PARTS)}")
        self.check()
        if self.quick:
            self.duration = min(self.duration, 0.15)
            self.repeats = 1
            self.parallel_steps = min(self.parallel_steps, 1000)
            self.parallel_repeats = 1
            self.batch_sizes = tuple(b for b in self.batch_sizes if b <= 64) or (64,)
            self.warmup_steps = 20
            self.closed_loop_batch_sizes, self.closed_loop_steps = (64,), 30
            self.mrac_batch_sizes = (64,)
            self.realism_batch_sizes, self.realism_steps = (64,), 30
            self.realism_parallel_steps = 200
            self.vmas_envs = (64,)
            self.memory_batch_sizes = (64, 256)
            self.horizon_batch, self.horizon_steps = 16, 400
            self.size_batch, self.sizes, self.size_steps = 16, (6, 24), 60
            self.size_agents = 96


@dataclass
class Result:
    """One measured rate."""

    name: str
    batch: int
    agents: int
    dtype: str = ""
    steps_per_s: float = 0.0
    best_steps_per_s: float = 0.0
    note: str = ""

    @property
    def agent_steps_per_s(self) -> float:
        return self.steps_per_s * self.batch * self.agents


@dataclass
class Report:
    results: list[Result] = field(default_factory=list)
    missing: list[tuple[str, str]] = field(default_factory=list)
    """Peers that are not installed: (name, why), printed as rows of the table."""
    notes: list[str] = field(default_factory=list)
    extra: dict[str, Any] = field(default_factory=dict)

    def say(self, text: str) -> None:
        print(text, flush=True)
        self.notes.append(text)


# -- timing ------------------------------------------------------------------------------------
def timed_rate(step: Callable[[], None], duration: float, repeats: int) -> tuple[float, float]:
    """Median and best calls/s of `step` over `repeats` runs of `duration` seconds."""
    step()  # warm-up (first-call costs, caches)
    rates = []
    for _ in range(repeats):
        gc.collect()
        n, start = 0, CLOCK()
        while True:
            step()
            n += 1
            elapsed = CLOCK() - start
            if elapsed >= duration:
                break
        rates.append(n / elapsed)
    return float(np.median(rates)), float(max(rates))


def counted_rate(loop: Callable[[int], None], steps: int, repeats: int) -> tuple[float, float]:
    """Median and best steps/s of `loop(steps)` over `repeats` runs."""
    loop(min(steps, 100))
    rates = []
    for _ in range(repeats):
        gc.collect()
        start = CLOCK()
        loop(steps)
        rates.append(steps / (CLOCK() - start))
    return float(np.median(rates)), float(max(rates))


def pd_actions(obs: np.ndarray) -> np.ndarray:
    """A local PD on the synchronization error (kp = 20, kd = 10, u_max = 50): keeps the
    open-loop unstable vehicles bounded, so that a long episode does not end."""
    a = np.clip(-(20.0 * obs[..., 3] + 10.0 * obs[..., 4]) / 50.0, -1.0, 1.0)
    return a[..., None].astype(np.float32)


# -- parts -------------------------------------------------------------------------------------
def bench_parallel(args: Args, report: Report) -> None:
    env = platoon_v0.parallel_env(scenario="paper")
    env.reset(seed=args.seed)
    rng = np.random.default_rng(args.seed)
    agents = list(env.possible_agents)
    pool = [
        {a: rng.uniform(-1, 1, size=(1,)).astype(np.float32) for a in agents} for _ in range(64)
    ]

    def loop(steps: int) -> None:
        for i in range(steps):
            env.step(pool[i & 63])
            if not env.agents:
                env.reset()

    med, best = counted_rate(loop, args.parallel_steps, args.parallel_repeats)
    report.results.append(Result("ParallelEnv (paper)", 1, len(agents), "float64", med, best))


def bench_batched(args: Args, report: Report) -> None:
    for scenario in args.scenarios:
        for dtype in args.dtypes:
            for b in args.batch_sizes:
                start = time.perf_counter()
                env = PlatoonVectorEnv(b, scenario=scenario, dtype=np.dtype(dtype))
                env.reset(seed=args.seed)
                made = time.perf_counter() - start
                rng = np.random.default_rng(args.seed)
                shape = (b, env.n_agents, 1)
                pool = [rng.uniform(-1, 1, size=shape).astype(np.float32) for _ in range(16)]
                resets = [0, 0]
                k = [0]

                def step(env=env, pool=pool, k=k, resets=resets) -> None:
                    info = env.step(pool[k[0] & 15])[4]
                    k[0] += 1
                    resets[0] += int(np.count_nonzero(info["reset_mask"]))
                    resets[1] += 1

                start, warm = time.perf_counter(), 0
                while (
                    warm < args.warmup_steps and time.perf_counter() - start < args.warmup_seconds
                ):
                    step()
                    warm += 1
                resets[:] = [0, 0]
                med, best = timed_rate(step, args.duration, args.repeats)
                note = (
                    f"resets/step {resets[0] / resets[1]:.1f} (after {warm} warm-up steps); "
                    f"make+reset {made:.2f} s"
                )
                report.results.append(
                    Result(f"batched ({scenario})", b, env.n_agents, dtype, med, best, note)
                )
                del env, pool
            for b in args.closed_loop_batch_sizes:
                env = PlatoonVectorEnv(b, scenario=scenario, dtype=np.dtype(dtype))
                times, terminated = _timed_closed_loop(env, args.closed_loop_steps)
                rates = 1.0 / times[args.closed_loop_steps // 5 :]
                note = f"env.step only, {terminated} terminations"
                report.results.append(
                    Result(
                        f"batched, PD loop ({scenario})",
                        b,
                        env.n_agents,
                        dtype,
                        float(np.median(rates)),
                        float(rates.max()),
                        note,
                    )
                )
                del env


MRAC_FAMILY = ("mrac", "mrac-sigma", "mrac-emod", "mrac-projection", "mrac-deadzone",
               "mrac-robust", "mrac-lag", "mrac-lag-robust")  # fmt: skip
"""The MRAC and its robust and lag-aware variants (docs/mrac.md), timed in the same run."""


def bench_mrac(args: Args, report: Report) -> None:
    try:
        from baselines import make_policy
    except ImportError as err:
        report.say(f"mrac: skipped, the MRAC baseline is missing ({err})")
        return
    for scenario in args.scenarios:
        for b in args.mrac_batch_sizes:
            plain = None
            for name in MRAC_FAMILY:
                env = PlatoonVectorEnv(b, scenario=scenario)
                policy = make_policy(name)
                state = {"obs": env.reset(seed=args.seed)[0]}
                env.reset_policy(policy)

                def step(env=env, policy=policy, state=state) -> None:
                    obs, _, _, _, info = env.step(policy.act(state["obs"]))
                    state["obs"] = obs
                    if info["reset_mask"].any():
                        env.reset_policy(policy, info["reset_mask"])

                med, best = timed_rate(step, args.duration, args.repeats)
                label = "MRAC" if name == "mrac" else name
                result = Result(f"{label} closed loop ({scenario})", b, env.n_agents, "float64",
                                med, best)  # fmt: skip
                if plain is None:
                    plain = result
                else:
                    result.note = f"{med / plain.steps_per_s:.0%} of the MRAC's rate"
                report.results.append(result)


def bench_agents(args: Args, report: Report) -> None:
    """Loading a shipped agent (its files read once and checked against the manifest, the card
    checked and bounded, the weights' header against the rebuilt policy, the tensors finite)
    and the agent's closed loop (no check runs per step)."""
    start = time.perf_counter()
    try:
        import torch  # noqa: F401  (the import is timed apart from the load)
        from stable_baselines3.common.policies import ActorCriticPolicy  # noqa: F401

        from baselines import make_policy
        from platoon_env.suite import get_suite
    except ImportError as err:
        report.say(f"agents: skipped, the rl extra is missing ({err})")
        return
    report.say(
        f"agents: importing torch and stable-baselines3 took {time.perf_counter() - start:.2f} s"
    )
    suite = get_suite()
    for name in AGENTS:
        start = time.perf_counter()
        make_policy(name)
        first = time.perf_counter() - start
        times = []
        for _ in range(max(3, args.repeats)):
            start = time.perf_counter()
            policy = make_policy(name)
            times.append(time.perf_counter() - start)
        report.say(
            f"agents: make_policy({name!r}) first {1e3 * first:.1f} ms, then median "
            f"{1e3 * float(np.median(times)):.1f} ms"
        )
        report.extra.setdefault("agent_load_ms", {})[name] = {
            "first": 1e3 * first,
            "median": 1e3 * float(np.median(times)),
        }
        b = min(args.mrac_batch_sizes)
        env = PlatoonVectorEnv(b, **suite.env_kwargs("random"))
        state = {"obs": env.reset(seed=2**31)[0]}
        env.reset_policy(policy)

        def step(env=env, policy=policy, state=state) -> None:
            obs, _, _, _, info = env.step(policy.act(state["obs"]))
            state["obs"] = obs
            if info["reset_mask"].any():
                env.reset_policy(policy, info["reset_mask"])

        med, best = timed_rate(step, args.duration, args.repeats)
        report.results.append(
            Result(f"{name} closed loop (random)", b, env.n_agents, "", med, best)
        )


def realism_variants() -> dict[str, dict[str, Any]]:
    """Scenario overrides of the realism comparison: none, all three effects at the values of
    the `realistic` scenario, and each alone."""
    realistic = make_scenario("realistic")
    effects = {name: realistic.effect_keywords()[name] for name in REALISM}
    variants: dict[str, dict[str, Any]] = {"none": {}, "all three": effects}
    variants |= {name: {name: value} for name, value in effects.items()}
    return variants


def _timed_parallel_loop(env: Any, steps: int) -> tuple[np.ndarray, int]:
    """Per-step time of the ParallelEnv's `step` under the PD (actions made outside the
    timer; an ended episode is reset outside it too), and how many episodes ended."""
    obs, _ = env.reset(seed=0)
    times = np.empty(steps)
    ended = 0
    clock = CLOCK
    for t in range(steps):
        if not env.agents:
            ended += 1
            obs, _ = env.reset()
        agents = env.agents
        actions = dict(zip(agents, pd_actions(np.stack([obs[a] for a in agents]))))
        start = clock()
        obs, *_ = env.step(actions)
        times[t] = clock() - start
    return times, ended


def bench_realism(args: Args, report: Report) -> None:
    scenario = args.realism_scenario
    variants = realism_variants()
    kinds = [("batched", b) for b in args.realism_batch_sizes] + [("parallel", 1)]
    rates: dict[tuple[str, int, str], list[float]] = {}
    ended: dict[tuple[str, int, str], int] = {}
    agents: dict[tuple[str, int, str], int] = {}
    for _ in range(args.repeats):  # rounds: every variant timed in turn, load drifts shared
        for kind, b in kinds:
            for label, overrides in variants.items():
                key = (kind, b, label)
                if kind == "batched":
                    env = PlatoonVectorEnv(b, scenario=scenario, **overrides)
                    steps = args.realism_steps
                    times, n_ended = _timed_closed_loop(env, steps)
                    agents[key] = env.n_agents
                else:
                    env = platoon_v0.parallel_env(scenario=scenario, **overrides)
                    steps = args.realism_parallel_steps
                    times, n_ended = _timed_parallel_loop(env, steps)
                    agents[key] = len(env.possible_agents)
                rates.setdefault(key, []).append(float(np.median(1.0 / times[steps // 5 :])))
                ended[key] = ended.get(key, 0) + n_ended
                del env
    summary = []
    for kind, b in kinds:
        what = "batched, PD loop" if kind == "batched" else "ParallelEnv, PD loop"
        base = float(np.median(rates[kind, b, "none"]))
        for label in variants:
            key = (kind, b, label)
            med, best = float(np.median(rates[key])), float(max(rates[key]))
            name = f"{what} ({scenario}, {'no effects' if label == 'none' else label})"
            stop = "terminations" if kind == "batched" else "episodes ended"
            note = f"env.step only, {ended[key]} {stop} over {len(rates[key])} runs"
            report.results.append(Result(name, b, agents[key], "float64", med, best, note))
            summary.append({"env": kind, "batch": b, "effects": label, "ratio": med / base})
    report.extra["realism"] = {
        "scenario": scenario,
        "effects": dict(variants["all three"]),
        "ratios": summary,
    }
    values = ", ".join(f"{k} {v}" for k, v in variants["all three"].items())
    report.say(
        f"realism: {scenario} with {values} (the realistic scenario's), steps/s with / without:"
    )
    for row in summary:
        if row["effects"] == "none":
            continue
        target = 0.7 if row["env"] == "batched" else 0.8
        verdict = ("meets" if row["ratio"] >= target else "BELOW") + f" the {target:.0%} target"
        verdict = verdict if row["effects"] == "all three" else "(one effect)"
        report.say(
            f"  {row['env']:8s} B = {row['batch']:>5}, {row['effects']:17s}: "
            f"{row['ratio']:6.1%} {verdict}"
        )


def bench_mpe2(args: Args, report: Report) -> None:
    import importlib

    for version in MPE2_VERSIONS:
        name = f"mpe2 {version}"
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                module = importlib.import_module(f"mpe2.{version}")
        except ImportError as err:
            report.say(f"mpe2: skipped {version}, not installed ({err}); pip install -e .[bench]")
            report.missing.append((name, "not installed"))
            continue
        env = module.parallel_env(N=6, continuous_actions=True)
        env.reset(seed=args.seed)
        rng = np.random.default_rng(args.seed)
        agents = list(env.possible_agents)
        pool = [
            {
                a: rng.uniform(0, 1, size=env.action_space(a).shape).astype(np.float32)
                for a in agents
            }
            for _ in range(64)
        ]

        def loop(steps: int, env: Any = env, pool: list = pool) -> None:
            for i in range(steps):
                env.step(pool[i & 63])
                if not env.agents:
                    env.reset()

        steps = max(200, args.parallel_steps // 20)  # ~40x slower than ours: keep runs short
        med, best = counted_rate(loop, steps, args.parallel_repeats)
        report.results.append(Result(name, 1, len(agents), "float64", med, best))


def bench_vmas(args: Args, report: Report) -> None:
    try:
        import torch
        import vmas
    except ImportError as err:
        report.say(f"vmas: skipped, not installed ({err}); pip install -e .[bench]")
        report.missing.append(("VMAS navigation (cpu)", "not installed"))
        return
    torch.set_num_threads(1)
    for b in args.vmas_envs:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            env = vmas.make_env(
                "navigation",
                num_envs=b,
                device="cpu",
                continuous_actions=True,
                n_agents=6,
                seed=args.seed,
            )
        env.reset()
        torch.manual_seed(args.seed)
        pool = [[env.get_random_action(agent) for agent in env.agents] for _ in range(8)]
        k = [0]

        def step(env=env, pool=pool, k=k) -> None:
            env.step(pool[k[0] & 7])
            k[0] += 1

        with torch.no_grad():
            med, best = timed_rate(step, args.duration, args.repeats)
        report.results.append(
            Result("VMAS navigation (cpu)", b, len(env.agents), "float32", med, best)
        )
    report.extra["torch_threads"] = torch.get_num_threads()


def bench_memory(args: Args, report: Report) -> None:
    rows = []
    for b in args.memory_batch_sizes:
        actions = np.zeros((b, 6, 1), dtype=np.float32)
        gc.collect()
        tracemalloc.start()
        env = PlatoonVectorEnv(b, scenario="paper")
        env.reset(seed=args.seed)
        for _ in range(3):
            env.step(actions)
        current, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        del env
        rows.append({"batch": b, "peak_bytes": peak, "kept_bytes": current})
    per = [r["peak_bytes"] / r["batch"] for r in rows]
    report.extra["memory"] = rows
    lines = [
        f"  B = {r['batch']:>6}: peak {r['peak_bytes'] / 2**20:8.1f} MiB, "
        f"{r['peak_bytes'] / r['batch']:7.0f} B/platoon (kept after the steps: "
        f"{r['kept_bytes'] / r['batch']:.0f} B/platoon)"
        for r in rows
    ]
    report.say("memory (tracemalloc peak of make + reset + 3 steps, paper, float64):")
    for line in lines:
        report.say(line)
    if len(rows) >= 2:
        b0, b1 = rows[0], rows[-1]
        slope = (b1["peak_bytes"] - b0["peak_bytes"]) / (b1["batch"] - b0["batch"])
        report.say(f"  marginal cost {slope:.0f} B/platoon (linear fit between the ends)")
    big = [r for r in rows if r["batch"] >= 65536]
    for r in big:
        verdict = "fits" if r["peak_bytes"] < 2**30 else "does NOT fit"
        report.say(f"  B = {r['batch']} {verdict} in 1 GiB ({r['peak_bytes'] / 2**30:.3f} GiB)")
    report.extra["bytes_per_platoon"] = per


def _timed_closed_loop(env: PlatoonVectorEnv, steps: int) -> tuple[np.ndarray, int]:
    """Per-step wall time of `env.step` under the PD; also how many platoons terminated."""
    obs = env.reset(seed=0)[0]
    times = np.empty(steps)
    terminated = 0
    clock = CLOCK
    for t in range(steps):
        a = pd_actions(obs)
        start = clock()
        obs, _, term, _, _ = env.step(a)
        times[t] = clock() - start
        terminated += int(term.sum())
    return times, terminated


def bench_horizon(args: Args, report: Report) -> None:
    steps = args.horizon_steps
    env = PlatoonVectorEnv(args.horizon_batch, scenario="paper", max_cycles=steps + 10)
    times, terminated = _timed_closed_loop(env, steps)
    w = max(1, steps // 10)
    first, last = np.median(times[:w]) * 1e6, np.median(times[-w:]) * 1e6
    report.extra["horizon"] = {"first_us": first, "last_us": last, "terminated": terminated}
    report.say(
        f"horizon: B = {args.horizon_batch}, one episode of {steps} steps (PD closed loop, "
        f"{terminated} terminations): median env.step {first:.0f} us over steps 0-{w}, "
        f"{last:.0f} us over steps {steps - w}-{steps} (ratio {last / first:.2f})"
    )


def bench_size(args: Args, report: Report) -> None:
    rows = []
    for fixed in ("B", "B N"):
        for n in args.sizes:
            b = args.size_batch if fixed == "B" else max(1, args.size_agents // n)
            scenario = make_scenario("random", n_followers=n, topologies=("chain",))
            env = PlatoonVectorEnv(b, scenario=scenario)
            times, terminated = _timed_closed_loop(env, args.size_steps)
            per_step = float(np.median(times[args.size_steps // 5 :]))
            rows.append(
                {
                    "fixed": fixed,
                    "n": n,
                    "batch": b,
                    "step_us": per_step * 1e6,
                    "ns_per_agent_step": per_step / (b * n) * 1e9,
                    "terminated": terminated,
                }
            )
            del env
    report.extra["size"] = rows
    report.say("size: chain graph, PD closed loop, median env.step:")
    for r in rows:
        report.say(
            f"  {r['fixed']:>3} fixed, N = {r['n']:>3}, B = {r['batch']:>5}: {r['step_us']:9.0f} "
            f"us/step, {r['ns_per_agent_step']:6.1f} ns/agent-step "
            f"({r['terminated']} terminations)"
        )


# -- table ---------------------------------------------------------------------------------------
def print_table(report: Report) -> None:
    results = report.results
    vmas = {r.batch: r for r in results if r.name.startswith("VMAS")}
    mpe = next((r for r in results if r.name.startswith("mpe2")), None)  # the newest measured
    x_mpe_name = f"x {mpe.name.split()[-1]}" if mpe else "x mpe2"
    header = ["what", "B", "N", "dtype", "steps/s", "best", "agent-steps/s", "x VMAS", x_mpe_name]
    rows = []
    for r in results:
        peer = vmas.get(r.batch)
        x_vmas = (
            f"{r.agent_steps_per_s / peer.agent_steps_per_s:.1f}"
            if peer and not r.name.startswith("VMAS")
            else ""
        )
        x_mpe = f"{r.agent_steps_per_s / mpe.agent_steps_per_s:.0f}" if mpe and r is not mpe else ""
        rows.append(
            [
                r.name,
                str(r.batch),
                str(r.agents),
                r.dtype,
                f"{r.steps_per_s:,.0f}",
                f"{r.best_steps_per_s:,.0f}",
                f"{r.agent_steps_per_s:,.0f}",
                x_vmas,
                x_mpe,
            ]
        )
    rows += [[name, "", "", "", why, "", "", "", ""] for name, why in report.missing]
    try:
        from rich.console import Console
        from rich.table import Table
    except ImportError:
        widths = [max(len(h), *(len(row[i]) for row in rows)) for i, h in enumerate(header)]
        print("  ".join(h.ljust(w) for h, w in zip(header, widths)))
        for row in rows:
            print("  ".join(c.ljust(w) for c, w in zip(row, widths)))
    else:
        table = Table(title="steps/s: median of the timed runs; x: agent-steps/s ratio")
        for h in header:
            table.add_column(h, justify="left" if h in ("what", "dtype") else "right")
        for row in rows:
            table.add_row(*row)
        Console(width=160).print(table)
    for r in results:
        if r.note:
            print(f"  {r.name} B={r.batch} {r.dtype}: {r.note}")


def header(args: Args) -> dict[str, Any]:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if "model name" in line)
    except (OSError, StopIteration):
        pass
    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    info = {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "load_average": load,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "threads": {v: os.environ.get(v) for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS")},
        "args": dataclasses.asdict(args),
    }
    print(
        f"platoon-env benchmark: {cpu}, {info['cores']} cores, load average {load}, "
        f"numpy {np.__version__}, one thread (OMP/BLAS/torch = 1; numpy ufuncs are "
        f"single-threaded), clock: {args.clock}",
        flush=True,
    )
    return info


def main(args: Args) -> Report:
    report = Report()
    report.extra["machine"] = header(args)
    runners = {
        "parallel": bench_parallel,
        "batched": bench_batched,
        "mrac": bench_mrac,
        "agents": bench_agents,
        "realism": bench_realism,
        "mpe2": bench_mpe2,
        "vmas": bench_vmas,
        "memory": bench_memory,
        "horizon": bench_horizon,
        "size": bench_size,
    }
    for part in PARTS:  # fixed order: the table reads the same whatever --parts says
        if part in args.parts:
            start = time.perf_counter()
            runners[part](args, report)
            print(f"[{part}: {time.perf_counter() - start:.1f} s]", flush=True)
    print_table(report)
    if args.json:
        path = Path(args.json)
        path.parent.mkdir(parents=True, exist_ok=True)
        data = {
            "results": [
                {**dataclasses.asdict(r), "agent_steps_per_s": r.agent_steps_per_s}
                for r in report.results
            ],
            "notes": report.notes,
            "missing": [{"name": n, "why": why} for n, why in report.missing],
            **report.extra,
        }
        path.write_text(json.dumps(data, indent=2, default=str))
        print(f"results written to {path}")
    return report


if __name__ == "__main__":
    cli.run(main, Args)
