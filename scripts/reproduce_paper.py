"""Reproduce Figs. 2 and 3 of the paper with the continuous-time closed loop.

Both simulations of the paper (Table I vehicles, predecessor chain, r = 1, gamma = 10,
Q = diag(100, 1), NN with m = 5, gains from 0, NN weights uniform in [-0.3, 0.3]) integrated as
one ODE of plant and adaptive states (`baselines.continuous`):

* **Fig. 3** (input estimation, Theorem 2): the paper's literal laws.
* **Fig. 2** (communicated inputs, Theorem 1): with the literal laws the inputs explode within
  a millisecond (`u_j` is the regressor of `k_rij`, so inputs multiply down the chain); that
  run is shown as a result (`fig2_literal_blowup.png`, the time `|u|` crosses
  `--blowup-input`). Fig. 2 proper is the nearest configuration that synchronizes: the same
  gains and Q with normalised laws (every law divided by `1 + |omega_i|^2 + |phi_i|^2`).

Outputs in `--output-dir`: `fig2.png`, `fig3.png`, `fig2_literal_blowup.png` and
`reproduction.json` (the tables, timings and settings); the tables are printed too.

    python scripts/reproduce_paper.py                  # 40 s, as the paper
    python scripts/reproduce_paper.py --horizon 5      # a short run (CI)
"""

from __future__ import annotations

import os

# Dense linear algebra of the stiff solver is tiny: a multi-threaded BLAS only adds contention.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import cli
import matplotlib.pyplot as plt
import numpy as np

from baselines.continuous import ContinuousMRAC, ContinuousSolution
from baselines.mrac import PAPER_GAINS, MRACConfig
from platoon_env import metrics
from platoon_env.config import integer, real


@dataclass
class Args:
    """Options of the reproduction."""

    output_dir: Path = Path("outputs")
    """Directory for the figures and `reproduction.json`."""
    horizon: float = 40.0
    """Simulated time [s] of Figs. 2 and 3 (the paper: 40 s; smaller for CI)."""
    seed: int = 0
    """Seed of the initial NN weights."""
    method: str = "LSODA"
    """`solve_ivp` method for Figs. 2 and 3 (stiff-capable; see baselines.continuous)."""
    rtol: float = 1e-8
    """Relative tolerance."""
    atol: float = 1e-10
    """Absolute tolerance (every state, gains included)."""
    window: float = 5.0
    """Final window [s] of the synchronization criterion."""
    sync_tol: float = 1e-2
    """A run synchronizes when max |x_i - x_0| over the final window is below this."""
    blowup_input: float = 1e6
    """The literal Fig. 2 run stops when some |u_i| exceeds this."""
    blowup_horizon: float = 0.01
    """Longest simulated time [s] of the literal Fig. 2 run."""


def vehicle_table(sol: ContinuousSolution, window: float) -> dict[str, list[float]]:
    """Per follower: final error, settling time, overshoot, peak |u| (platoon_env.metrics)."""
    err = sol.tracking_error
    return {
        "max_error_last_window": metrics.final_error(sol.time, err, window).tolist(),
        "settling_time": metrics.settling_time(sol.time, err).tolist(),
        "overshoot": metrics.overshoot(err[..., 0]).tolist(),
        "peak_input": metrics.peak(sol.inputs).tolist(),
        "tracking_iae": metrics.iae(sol.time, err).tolist(),
    }


def print_table(title: str, table: dict[str, list[float]], window: float) -> None:
    print(f"\n{title}")
    head = f"max|x_i-x_0| last {window:g} s"
    print(f"{'vehicle':>8s} {head:>24s} {'settling [s]':>13s} {'overshoot':>10s} {'peak |u|':>10s}")
    for i in range(len(table["peak_input"])):
        print(
            f"{i + 1:8d} {table['max_error_last_window'][i]:24.3e} "
            f"{table['settling_time'][i]:13.2f} {table['overshoot'][i]:10.3f} "
            f"{table['peak_input'][i]:10.1f}"
        )


def plot_run(sol: ContinuousSolution, title: str, path: Path) -> None:
    """States of every follower against the leader, tracking errors and inputs."""
    fig, axes = plt.subplots(2, 2, figsize=(11, 7), sharex=True)
    t = sol.time
    n = sol.states.shape[1] - 1
    colors = plt.cm.viridis(np.linspace(0, 0.9, n))
    for k, (ax, name) in enumerate(zip(axes[0], ("position p [m]", "velocity v [m/s]"))):
        for i in range(n):
            ax.plot(t, sol.states[:, i + 1, k], color=colors[i], lw=1.0, label=f"vehicle {i + 1}")
        ax.plot(t, sol.states[:, 0, k], "k--", lw=1.5, label="leader (reference)")
        ax.set_ylabel(name)
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7, ncol=2)
    err = metrics.error_norm(sol.tracking_error)
    for i in range(n):
        axes[1, 0].semilogy(t, np.maximum(err[:, i], 1e-12), color=colors[i], lw=1.0)
        axes[1, 1].plot(t, sol.inputs[:, i], color=colors[i], lw=1.0)
    axes[1, 0].set_ylabel("|x_i - x_0|")
    axes[1, 1].set_ylabel("input u_i")
    axes[1, 1].set_yscale("symlog", linthresh=10.0)
    for ax in axes[1]:
        ax.set_xlabel("time [s]")
        ax.grid(alpha=0.3)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_blowup(sol: ContinuousSolution, title: str, path: Path) -> None:
    """Inputs and states of the literal Theorem-1 run over its first milliseconds."""
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    t_ms = sol.time * 1e3
    n = sol.inputs.shape[1]
    colors = plt.cm.viridis(np.linspace(0, 0.9, n))
    for i in range(n):
        axes[0].semilogy(
            t_ms,
            np.maximum(np.abs(sol.inputs[:, i]), 1e-6),
            color=colors[i],
            lw=0.8,
            label=f"vehicle {i + 1}",
        )
    axes[0].set_ylabel("|u_i|")
    axes[0].legend(fontsize=7)
    gains = np.concatenate([np.abs(v).reshape(v.shape[0], -1) for v in sol.gains.values()], 1)
    axes[1].plot(t_ms, np.abs(sol.states).reshape(len(t_ms), -1).max(1), label="max |x|")
    axes[1].plot(t_ms, gains.max(1), label="max |gain| (k, theta, W)")
    axes[1].set_yscale("log")
    axes[1].legend(fontsize=8)
    for ax in axes:
        ax.set_xlabel("time [ms]")
        ax.grid(alpha=0.3)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def synchronizing_run(
    args: Args, scenario: str, config: MRACConfig, title: str, path: Path
) -> dict[str, Any]:
    """Integrate one figure's closed loop over the horizon, plot it, and report its table."""
    t0 = time.perf_counter()
    cl = ContinuousMRAC.from_scenario(scenario, config, seed=args.seed)
    sol = cl.solve(args.horizon, method=args.method, rtol=args.rtol, atol=args.atol)
    table = vehicle_table(sol, args.window)
    plot_run(sol, title, path)
    return {
        "scenario": scenario,
        "config": asdict(config),
        "solver_success": sol.success,
        "t_final": sol.t_final,
        "nfev": sol.nfev,
        "seconds": time.perf_counter() - t0,
        "table": table,
        "synchronized": bool(sol.success and max(table["max_error_last_window"]) < args.sync_tol),
    }


METHODS = ("LSODA", "BDF", "Radau", "RK45", "RK23", "DOP853")
"""The `solve_ivp` methods."""


def check_args(args: Args) -> None:
    """`ValueError`/`TypeError` naming the flag of a setting out of range (a NaN tolerance
    included: the solver would never finish)."""
    real("--horizon", args.horizon, 0.0, 1e5, low_open=True)
    integer("--seed", args.seed, 0, 2**32 - 1)
    if args.method not in METHODS:
        raise ValueError(f"--method must be one of {list(METHODS)}, got {args.method!r}")
    real("--rtol", args.rtol, 1e-14, 1.0)
    real("--atol", args.atol, 1e-300, 1e3)
    real("--window", args.window, 0.0, args.horizon, low_open=True)
    real("--sync-tol", args.sync_tol, 0.0, 1e6, low_open=True)
    real("--blowup-input", args.blowup_input, 0.0, 1e300, low_open=True)
    real("--blowup-horizon", args.blowup_horizon, 0.0, 1e5, low_open=True)


def run(args: Args) -> dict:
    check_args(args)
    if not args.horizon > args.window:
        raise ValueError(f"--horizon ({args.horizon}) must exceed --window ({args.window})")
    out = args.output_dir
    out.mkdir(parents=True, exist_ok=True)
    results: dict = {"args": {k: str(v) for k, v in asdict(args).items()}, "runs": {}}
    literal = PAPER_GAINS
    normalised = PAPER_GAINS.replace(normalized=True)
    t_start = time.perf_counter()

    # Fig. 3: input estimation, literal laws.
    results["runs"]["fig3"] = synchronizing_run(
        args,
        "paper-estimation",
        literal,
        "Fig. 3: input estimation (Theorem 2), paper's gains and laws "
        f"(gamma=10, Q=diag(100,1)); {args.method}",
        out / "fig3.png",
    )

    # Fig. 2 with the literal laws: integrate until the inputs explode.
    t0 = time.perf_counter()
    cl = ContinuousMRAC.from_scenario("paper", literal, seed=args.seed)
    blow = cl.solve(
        args.blowup_horizon,
        t_eval=np.linspace(0.0, args.blowup_horizon, 10001),
        method="DOP853",
        rtol=args.rtol,
        atol=args.atol,
        input_bound=args.blowup_input,
    )
    crossing = {}
    for level in (1e2, 1e3, 1e4, 1e6):
        hit = np.abs(blow.inputs) > level
        crossing[f"{level:g}"] = [
            float(blow.time[np.argmax(hit[:, i])]) if hit[:, i].any() else None
            for i in range(hit.shape[1])
        ]
    plot_blowup(
        blow,
        "Fig. 2 with the paper's literal laws (communicated inputs, Theorem 1): "
        f"|u| > {args.blowup_input:g} at t = {blow.t_final * 1e3:.3f} ms",
        out / "fig2_literal_blowup.png",
    )
    results["runs"]["fig2_literal"] = {
        "scenario": "paper",
        "config": asdict(literal),
        "blew_up": not blow.success,
        "blowup_time": blow.t_final,
        "nfev": blow.nfev,
        "first_time_abs_u_exceeds": crossing,
        "peak_input": metrics.peak(blow.inputs).tolist(),
        "max_abs_state": float(np.abs(blow.states).max()),
        "max_abs_gain": float(max(np.abs(v).max() for v in blow.gains.values())),
        "seconds": time.perf_counter() - t0,
    }

    # Fig. 2, nearest configuration that synchronizes: normalised laws, same gains.
    results["runs"]["fig2"] = synchronizing_run(
        args,
        "paper",
        normalised,
        "Fig. 2: communicated inputs (Theorem 1), gamma=10, Q=diag(100,1), "
        f"normalised laws (the literal laws blow up); {args.method}",
        out / "fig2.png",
    )
    results["total_seconds"] = time.perf_counter() - t_start

    lit = results["runs"]["fig2_literal"]
    print(
        f"Fig. 2, literal laws: |u| > {args.blowup_input:g} at t = {lit['blowup_time'] * 1e3:.3f} "
        f"ms ({lit['nfev']} right-hand-side evaluations of DOP853); "
        f"max |x| = {lit['max_abs_state']:.2f}, max |gain| = {lit['max_abs_gain']:.1f}"
    )
    print_table(
        f"Fig. 2 (normalised laws), {args.horizon:g} s, synchronized: "
        f"{results['runs']['fig2']['synchronized']}",
        results["runs"]["fig2"]["table"],
        args.window,
    )
    print_table(
        f"Fig. 3 (literal laws), {args.horizon:g} s, synchronized: "
        f"{results['runs']['fig3']['synchronized']}",
        results["runs"]["fig3"]["table"],
        args.window,
    )
    print(
        f"\ntime: fig. 3 {results['runs']['fig3']['seconds']:.1f} s, fig. 2 literal "
        f"{lit['seconds']:.1f} s, fig. 2 {results['runs']['fig2']['seconds']:.1f} s, "
        f"total {results['total_seconds']:.1f} s; outputs in {out}"
    )
    with open(out / "reproduction.json", "w") as f:
        json.dump(results, f, indent=2, default=float)
    return results


if __name__ == "__main__":
    cli.run(run, Args)
