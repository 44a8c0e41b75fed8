"""Overhead of TorchRL's `PettingZooWrapper` over the bare ParallelEnv, in microseconds per step.

Usage:

```bash
python scripts/bench_torchrl.py                     # paper, action_repeat 1, ~1 min
python scripts/bench_torchrl.py --action-repeat 10 --steps 2000
python scripts/bench_torchrl.py --json runs/bench_torchrl.json
```

or from Python: `measure_overhead(scenario="paper", steps=2000)` returns the same numbers as a
dict. Three loops over the same pre-drawn random actions (64 of them, cycled), each resetting
when the episode ends, single-threaded (`OMP_NUM_THREADS` = 1, `torch.set_num_threads(1)`):

* `bare`: `env.step(actions)` of `platoon_v0.parallel_env` (action dicts built beforehand);
* `torchrl_step`: `env.step_and_maybe_reset(td)` of the TorchRL env
  (`baselines.rl.torchrl_env.make_torchrl_env`), the loop TorchRL's collectors run, the
  action tensor set into the tensordict at each step;
* `torchrl_rollout`: `env.rollout(steps, policy)` with a policy that sets the same actions,
  the tensordicts of every step stacked at the end as `rollout` does.

Before timing, the first steps of the bare env and of the TorchRL env are checked to give the
same float32 rewards for the same actions. Each figure is the median (and best) of `--repeats`
timed runs; the overhead is `torchrl - bare` per step. Needs torchrl (see
`.ci/constraints.txt`).
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # before numpy and torch are imported

import cli  # noqa: E402
import numpy as np  # noqa: E402

try:
    import torch

    from baselines.rl.torchrl_env import GROUP, make_torchrl_env
except ModuleNotFoundError as _err:
    cli.missing_dependency(_err, "torchrl")
from platoon_env import platoon_v0  # noqa: E402
from platoon_env.config import integer  # noqa: E402
from platoon_env.scenarios import make_scenario  # noqa: E402

N_ACTIONS = 64


def _timed(run: Callable[[], None], repeats: int) -> list[float]:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        run()
        times.append(time.perf_counter() - start)
    return times


def _check_same_rewards(bare, env, actions: np.ndarray, steps: int) -> None:
    """The bare env and the TorchRL env give the same float32 rewards for the same actions."""
    bare.reset(seed=0)
    td = env.reset(seed=0)
    n = len(bare.agents)
    for i in range(steps):
        if not bare.agents:
            bare.reset()
        a = actions[i % N_ACTIONS]
        _, rewards, _, _, _ = bare.step({agent: a[k] for k, agent in enumerate(bare.agents)})
        td.set((GROUP, "action"), torch.from_numpy(a))
        td, nxt = env.step_and_maybe_reset(td)
        got = td["next", GROUP, "reward"].numpy()[:n, 0]
        want = np.array(list(rewards.values()), dtype=np.float32)
        if not np.array_equal(got, want):
            raise AssertionError(f"step {i}: TorchRL rewards {got} != bare env rewards {want}")
        td = nxt


def measure_overhead(
    scenario: str = "paper",
    steps: int = 2000,
    repeats: int = 5,
    action_repeat: int = 1,
    check_steps: int = 200,
    seed: int = 0,
) -> dict[str, Any]:
    """Microseconds per step of the bare ParallelEnv and of the TorchRL env (two loops) on the
    same actions, and the overhead of each TorchRL loop; medians (and bests) of `repeats`."""
    torch.set_num_threads(1)
    kwargs = {"scenario": scenario, "action_repeat": action_repeat}
    bare = platoon_v0.parallel_env(**kwargs)
    env = make_torchrl_env(seed=seed, **kwargs)
    m = len(bare.possible_agents)
    rng = np.random.default_rng(seed)
    actions = rng.uniform(-1, 1, size=(N_ACTIONS, m, 1)).astype(np.float32)
    if check_steps:
        _check_same_rewards(platoon_v0.parallel_env(**kwargs), env, actions, check_steps)

    bare.reset(seed=seed)
    agents = bare.possible_agents
    dicts = [{a: actions[k, i] for i, a in enumerate(agents)} for k in range(N_ACTIONS)]

    def run_bare() -> None:
        for i in range(steps):
            if not bare.agents:
                bare.reset()
            bare.step(dicts[i % N_ACTIONS])

    tensors = [torch.from_numpy(actions[k]) for k in range(N_ACTIONS)]
    state = {"td": env.reset(seed=seed)}

    def run_step() -> None:
        td = state["td"]
        for i in range(steps):
            td.set((GROUP, "action"), tensors[i % N_ACTIONS])
            _, td = env.step_and_maybe_reset(td)
        state["td"] = td

    def run_rollout() -> None:
        counter = iter(range(steps))

        def policy(td):
            return td.set((GROUP, "action"), tensors[next(counter) % N_ACTIONS])

        env.rollout(steps, policy=policy, break_when_any_done=False)

    for run in (run_bare, run_step, run_rollout):  # warm-up
        _timed(run, 1)
    per_step = {
        name: [1e6 * t / steps for t in _timed(run, repeats)]
        for name, run in (
            ("bare", run_bare),
            ("torchrl_step", run_step),
            ("torchrl_rollout", run_rollout),
        )
    }
    median = {name: statistics.median(v) for name, v in per_step.items()}
    return {
        "scenario": scenario,
        "action_repeat": action_repeat,
        "steps": steps,
        "repeats": repeats,
        "us_per_step_median": median,
        "us_per_step_best": {name: min(v) for name, v in per_step.items()},
        "overhead_us_per_step": {
            name: median[name] - median["bare"] for name in ("torchrl_step", "torchrl_rollout")
        },
        "slowdown": {
            name: median[name] / median["bare"] for name in ("torchrl_step", "torchrl_rollout")
        },
        "machine": {
            "platform": platform.platform(),
            "python": platform.python_version(),
            "cpus": os.cpu_count(),
            "load_avg_1min": os.getloadavg()[0],
        },
        "versions": _versions(),
    }


def _versions() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for name in ("torch", "torchrl", "tensordict", "numpy", "pettingzoo"):
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = "missing"
    return out


class Args(NamedTuple):  # not a dataclass: tests load this file without a module entry
    """Overhead of the TorchRL env over the bare ParallelEnv."""

    scenario: str = "paper"
    """the scenario"""
    steps: int = 2000
    """steps per timed run"""
    repeats: int = 5
    """timed runs per loop"""
    action_repeat: int = 1
    """control periods per step"""
    json: Path | None = None
    """also write the results here"""


def run(args: Args) -> dict[str, Any]:
    integer("--steps", args.steps, 1, 10**8)
    integer("--repeats", args.repeats, 1, 1000)
    integer("--action-repeat", args.action_repeat, 1, 100_000)
    make_scenario(args.scenario)  # a known name
    result = measure_overhead(
        scenario=args.scenario,
        steps=args.steps,
        repeats=args.repeats,
        action_repeat=args.action_repeat,
    )
    median, best = result["us_per_step_median"], result["us_per_step_best"]
    print(
        f"{result['scenario']}, action_repeat {result['action_repeat']}, "
        f"{result['steps']} steps x {result['repeats']} runs, single-threaded "
        f"(load {result['machine']['load_avg_1min']:.2f}; {result['versions']})"
    )
    print(f"{'loop':<16} {'us/step median':>15} {'best':>9} {'steps/s':>9} {'overhead':>10}")
    for name in median:
        overhead = result["overhead_us_per_step"].get(name)
        extra = f"{overhead:+9.1f}  (x{result['slowdown'][name]:.1f})" if overhead else ""
        print(
            f"{name:<16} {median[name]:>15.1f} {best[name]:>9.1f} {1e6 / median[name]:>9.0f} "
            f"{extra}"
        )
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    return result


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """The command line (`argv`: the flags, default `sys.argv[1:]`)."""
    return cli.run(run, Args, argv)


if __name__ == "__main__":
    main()
