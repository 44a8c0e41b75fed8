"""TorchRL's cost over the bare env: one platoon through `PettingZooWrapper` (microseconds per
step), or `B` platoons through the batched TorchRL env and BenchMARL (agent-steps per second).

Usage:

```bash
python scripts/bench_torchrl.py                     # paper, action_repeat 1, ~1 min
python scripts/bench_torchrl.py --action-repeat 10 --steps 2000
python scripts/bench_torchrl.py --json runs/bench_torchrl.json
python scripts/bench_torchrl.py --batched 1024 --steps 100 --action-repeat 10 --benchmarl
```

`--batched B` (`measure_batched`) times, in one run on the same pre-drawn actions,
`PlatoonVectorEnv.step` of `B` platoons (`bare`), TorchRL's `SyncDataCollector` on
`baselines.rl.torchrl_batched.PlatoonTorchRLEnv` with a policy that sets those actions
(`torchrl_collector`: the env's and TorchRL's own cost) and with the project's IPPO actor
(`torchrl_collector_actor`, a 64x64 MLP per follower), and with `--benchmarl` the
collection of BenchMARL MAPPO iterations on the same task (`benchmarl_mappo_collection`,
BenchMARL's own `timers/collection_time`, its policy a 64x64 MLP), each as live agent-steps
per second and as a fraction of `bare`.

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


def _collector_rate(env, policy, steps: int, repeats: int) -> list[float]:
    """Live agent-steps per second of `SyncDataCollector` batches of `steps` steps of
    every platoon of `env`."""
    from torchrl.collectors import SyncDataCollector

    from baselines.rl.torchrl_batched import live_agent_steps

    frames = steps * env.num_envs
    collector = SyncDataCollector(
        env, policy, frames_per_batch=frames, total_frames=frames * (repeats + 1)
    )
    rates, start = [], time.perf_counter()
    for k, batch in enumerate(collector):
        now = time.perf_counter()
        if k:  # the first batch warms up
            rates.append(live_agent_steps(batch) / (now - start))
        start = time.perf_counter()
    collector.shutdown()
    return rates


def _benchmarl_rate(scenario: str, num_envs: int, steps: int, repeats: int, action_repeat: int):
    """Live agent-steps per second of the collection of BenchMARL MAPPO iterations (its own
    timer), `num_envs` platoons x `steps` steps per iteration, one optimizer step each."""
    import csv
    import tempfile

    from benchmarl.algorithms import MappoConfig
    from benchmarl.experiment import Experiment, ExperimentConfig
    from benchmarl.models import MlpConfig

    from baselines.rl.benchmarl_task import PlatoonTask, task_name

    frames = num_envs * steps
    config = ExperimentConfig.get_from_yaml()
    config.sampling_device = config.train_device = config.buffer_device = "cpu"
    config.on_policy_collected_frames_per_batch = frames
    config.on_policy_n_envs_per_worker = num_envs
    config.on_policy_minibatch_size = frames
    config.on_policy_n_minibatch_iters = 1
    config.max_n_frames = frames * (repeats + 1)
    config.evaluation = config.render = config.create_json = config.checkpoint_at_end = False
    config.loggers = ["csv"]
    model = MlpConfig.get_from_yaml()
    model.num_cells = [64, 64]
    task = PlatoonTask[task_name(scenario)].get_task(config={"action_repeat": action_repeat})
    with tempfile.TemporaryDirectory() as folder:
        config.save_folder = folder
        experiment = Experiment(
            task=task,
            algorithm_config=MappoConfig.get_from_yaml(),
            model_config=model,
            critic_model_config=model,
            seed=0,
            config=config,
        )
        env = experiment.test_env
        experiment.run()
        (path,) = Path(folder).rglob("scalars/timers_collection_time.csv")
        seconds = [float(row[1]) for row in csv.reader(path.open())]
    n = env.base_env.n_agents  # fixed-size platoons (run() checks it): every follower is live
    return [frames * n / t for t in seconds[1:]]  # the first iteration warms up


def measure_batched(
    scenario: str = "paper",
    num_envs: int = 1024,
    steps: int = 100,
    repeats: int = 3,
    action_repeat: int = 10,
    benchmarl: bool = False,
    seed: int = 0,
) -> dict[str, Any]:
    """Live agent-steps per second of `num_envs` platoons: the bare batched env, TorchRL
    collection on the batched TorchRL env (two policies), and BenchMARL MAPPO's collection;
    medians of `repeats` batches of `steps` steps, and each as a fraction of the bare env's."""
    from baselines.rl.torchrl_agent import make_actor
    from baselines.rl.torchrl_batched import ACTION, PlatoonTorchRLEnv
    from platoon_env.suite import training_seeds
    from platoon_env.vector_env import PlatoonVectorEnv

    torch.set_num_threads(1)
    kwargs = {"scenario": scenario, "action_repeat": action_repeat}
    seeds = training_seeds(seed, num_envs)
    bare = PlatoonVectorEnv(num_envs, **kwargs)
    n = bare.n_agents
    rng = np.random.default_rng(seed)
    actions = rng.uniform(-1, 1, size=(N_ACTIONS, num_envs, n, 1)).astype(np.float32)
    _, infos = bare.reset(seed=seeds)
    live = {"n": 0}

    def run_bare() -> None:
        nonlocal infos
        for i in range(steps):
            live["n"] += int(infos["active"].sum()) if "active" in infos else num_envs * n
            _, _, _, _, infos = bare.step(actions[i % N_ACTIONS])

    run_bare()  # warm-up
    bare_rates = []
    for _ in range(repeats):
        live["n"] = 0
        (seconds,) = _timed(run_bare, 1)
        bare_rates.append(live["n"] / seconds)
    tensors = [torch.from_numpy(actions[k]) for k in range(N_ACTIONS)]
    counter = {"i": 0}

    def replay_actions(td):
        counter["i"] += 1
        return td.set(ACTION, tensors[counter["i"] % N_ACTIONS])

    env = PlatoonTorchRLEnv(num_envs, seed=seeds, **kwargs)
    obs_dim = env.observation_spec[(GROUP, "observation")].shape[-1]
    rates = {
        "bare": bare_rates,
        "torchrl_collector": _collector_rate(env, replay_actions, steps, repeats),
    }
    actor = make_actor(obs_dim, (64, 64))
    env = PlatoonTorchRLEnv(num_envs, seed=seeds, **kwargs)
    with torch.no_grad():
        rates["torchrl_collector_actor"] = _collector_rate(env, actor, steps, repeats)
    if benchmarl:
        rates["benchmarl_mappo_collection"] = _benchmarl_rate(
            scenario, num_envs, steps, repeats, action_repeat
        )
    median = {name: statistics.median(v) for name, v in rates.items()}
    return {
        "scenario": scenario,
        "num_envs": num_envs,
        "action_repeat": action_repeat,
        "steps": steps,
        "repeats": repeats,
        "agent_steps_per_s_median": median,
        "fraction_of_bare": {name: median[name] / median["bare"] for name in median},
        "machine": {
            "platform": platform.platform(),
            "python": platform.python_version(),
            "cpus": os.cpu_count(),
            "load_avg_1min": os.getloadavg()[0],
        },
        "versions": _versions(),
    }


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
    batched: int = 0
    """platoons B of the batched comparison (0: the one-platoon overhead instead)"""
    benchmarl: bool = False
    """with --batched: also BenchMARL MAPPO's collection"""


def run(args: Args) -> dict[str, Any]:
    integer("--steps", args.steps, 1, 10**8)
    integer("--repeats", args.repeats, 1, 1000)
    integer("--action-repeat", args.action_repeat, 1, 100_000)
    integer("--batched", args.batched, 0, 2**20)
    scenario = make_scenario(args.scenario)  # a known name
    if args.benchmarl and (
        not args.batched or scenario.n_followers_range[0] != scenario.max_followers
    ):
        raise ValueError("--benchmarl needs --batched and a scenario of fixed platoon size")
    if args.batched:
        result = measure_batched(
            scenario=args.scenario,
            num_envs=args.batched,
            steps=args.steps,
            repeats=args.repeats,
            action_repeat=args.action_repeat,
            benchmarl=args.benchmarl,
        )
        print(
            f"{result['scenario']}, B = {result['num_envs']}, action_repeat "
            f"{result['action_repeat']}, {result['repeats']} x {result['steps']} steps, "
            f"single-threaded (load {result['machine']['load_avg_1min']:.2f})"
        )
        print(f"{'loop':<28} {'agent-steps/s':>14} {'of bare':>8}")
        for name, rate in result["agent_steps_per_s_median"].items():
            print(f"{name:<28} {rate:>14.0f} {result['fraction_of_bare'][name]:>8.0%}")
        if args.json is not None:
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(json.dumps(result, indent=2) + "\n")
        return result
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
