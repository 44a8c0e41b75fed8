"""Run one episode of a scenario with a named policy: metrics table, plot and JSON.

With no arguments: the ``paper`` scenario with the MRAC baseline (``make_policy("mrac")``)::

    python scripts/rollout.py
    python scripts/rollout.py --scenario paper-estimation --policy oracle
    python scripts/rollout.py --scenario random --seed 3 --env control_period=0.005 u_max=100
    python scripts/rollout.py --policy mrac --policy-kwargs gamma=0.3 normalized=true

Policies are looked up in the registry (:func:`baselines.make_policy`): ``zero``, ``nominal``,
``oracle``, ``mrac``, ``mrac-paper``, ``mrac-no-nn``, and whatever else is registered, e.g.
learned agents. ``--env`` takes ``key=value`` overrides of the scenario or of
:class:`~platoon_env.config.EnvConfig` (values are parsed as JSON when they can be: numbers,
``true``, lists, objects; otherwise kept as strings). Outputs go to ``--output-dir``:
``rollout_<scenario>_<policy>_seed<seed>.png`` and ``.json``.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import tyro

from baselines import make_policy
from platoon_env import platoon_v0
from platoon_env.metrics import compute_metrics, error_norm, format_table
from platoon_env.recording import Trajectory, record_episode


@dataclass
class Args:
    """Options of a rollout."""

    scenario: str = "paper"
    """A named scenario (platoon_env.scenarios.SCENARIOS)."""
    policy: str = "mrac"
    """A registered policy name (baselines.make_policy)."""
    seed: int = 0
    """Seed of the env reset and of the policy."""
    horizon: float | None = None
    """Episode length [s] (default: the env's, 40 s)."""
    output_dir: Path = Path("outputs")
    """Directory for the plot and the metrics JSON."""
    env: tuple[str, ...] = ()
    """Env/scenario overrides as key=value (JSON values), e.g. control_period=0.005."""
    policy_kwargs: tuple[str, ...] = ()
    """Policy factory arguments as key=value (JSON values), e.g. gamma=0.3."""
    plot: bool = True
    """Write the PNG."""


def parse_overrides(items: tuple[str, ...] | list[str]) -> dict[str, Any]:
    """``["a=1", "b=none"]`` -> ``{"a": 1, "b": "none"}`` (JSON where it parses)."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"override {item!r} must look like key=value")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
        if isinstance(out[key], list):
            out[key] = tuple(out[key])
    return out


def plot_trajectory(trajectory: Trajectory, title: str, path: Path) -> None:
    """Positions and velocities against the leader, tracking errors, applied inputs."""
    fig, axes = plt.subplots(2, 2, figsize=(11, 7), sharex=True)
    t = trajectory.time
    x = trajectory.states[0]
    n = x.shape[1] - 1
    colors = plt.cm.viridis(np.linspace(0, 0.9, n))
    for k, (ax, name) in enumerate(zip(axes[0], ("position p [m]", "velocity v [m/s]"))):
        for i in range(n):
            ax.plot(t, x[:, i + 1, k], color=colors[i], lw=1.0, label=f"follower {i + 1}")
        ax.plot(t, x[:, 0, k], "k--", lw=1.5, label="leader")
        ax.set_ylabel(name)
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7, ncol=2)
    err = error_norm(trajectory.tracking_error[0])
    for i in range(n):
        axes[1, 0].semilogy(t, np.maximum(err[:, i], 1e-12), color=colors[i], lw=1.0)
        axes[1, 1].step(t[:-1], trajectory.inputs[0, :, i], where="post", color=colors[i], lw=0.8)
    axes[1, 0].set_ylabel("|x_i - x_0|")
    axes[1, 1].set_ylabel("applied input u_i")
    for ax in axes[1]:
        ax.set_xlabel("time [s]")
        ax.grid(alpha=0.3)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def run(args: Args) -> dict[str, Any]:
    overrides = parse_overrides(args.env)
    if args.horizon is not None:
        overrides["horizon"] = args.horizon
    env = platoon_v0.parallel_env(scenario=args.scenario, **overrides)
    policy = make_policy(args.policy, seed=args.seed, **parse_overrides(args.policy_kwargs))
    t0 = time.perf_counter()
    trajectory = record_episode(env, policy, seed=args.seed)
    seconds = time.perf_counter() - t0
    m = compute_metrics(
        trajectory.time,
        trajectory.states[0],
        trajectory.inputs[0],
        graph=trajectory.graphs[0],
        sync_error=trajectory.sync_error[0],
    )
    diverged = bool(trajectory.diverged[0])
    end = float(trajectory.end_time[0])
    print(
        f"scenario {args.scenario}, policy {args.policy}, seed {args.seed}: "
        f"{trajectory.inputs.shape[1]} control periods of {env.config.control_period} s "
        f"({seconds:.2f} s wall)" + (f"; DIVERGED at t = {end:.2f} s" if diverged else "")
    )
    columns = [
        "tracking_iae",
        "sync_iae",
        "control_energy",
        "peak_input",
        "final_error",
        "settling_time",
        "overshoot",
    ]
    print(format_table(m, [f"follower {i + 1}" for i in range(len(m.peak_input))], columns))
    if trajectory.commanded is not None:
        peak_cmd = np.abs(trajectory.commanded[0]).max(axis=0)
        saturated = (np.abs(trajectory.commanded[0]) > env.config.u_max).mean()
        print(
            f"peak commanded |u| per follower: {np.array2string(peak_cmd, precision=1)} "
            f"(u_max = {env.config.u_max:g}; saturated {100 * saturated:.2f} % of periods)"
        )
    args.output_dir.mkdir(parents=True, exist_ok=True)
    stem = f"rollout_{args.scenario}_{args.policy}_seed{args.seed}".replace("/", "_")
    result = {
        "scenario": args.scenario,
        "policy": args.policy,
        "seed": args.seed,
        "env_overrides": {k: str(v) for k, v in overrides.items()},
        "control_period": env.config.control_period,
        "diverged": diverged,
        "end_time": end,
        "wall_seconds": seconds,
        "metrics": {k: np.asarray(v).tolist() for k, v in m.as_dict().items()},
    }
    with open(args.output_dir / f"{stem}.json", "w") as f:
        json.dump(result, f, indent=2)
    if args.plot:
        plot_trajectory(
            trajectory,
            f"{args.scenario}, policy {args.policy}, seed {args.seed}"
            + (f" (diverged at {end:.2f} s)" if diverged else ""),
            args.output_dir / f"{stem}.png",
        )
    print(f"wrote {args.output_dir / stem}.json" + (" and .png" if args.plot else ""))
    return result


if __name__ == "__main__":
    run(tyro.cli(Args))
