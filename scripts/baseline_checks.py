"""Measurements behind the MRAC baseline's documented choices (README, baseline section).

Each check prints its numbers and all go to `<output-dir>/baseline_checks.json`:

* `random`: fraction of `--seeds` seeds of the `random` scenario on which the in-env
  baseline synchronizes (max `|x_i - x_0|` over the last 5 s below `--sync-tol`) and the
  fraction that diverged; communicated inputs, estimated inputs, and communicated with 30 %
  losses. The seeds' platoons are the env's (`env.reset(seed=s)`), run as one batch.
* `paper`: the in-env baseline on `paper`, `paper-estimation`, `paper-comm-loss` and
  `paper-dag` (final error, peak commanded input, share of saturated periods).
* `gains`: the same over a grid of adaptation gains (`--gammas`) and control periods
  (`--periods`): where the normalised laws stop synchronizing.
* `consistency`: the sampled-data policy at control periods `--consistency-periods` (same
  gains, no input bound) against the continuous-time reference (`baselines.continuous`):
  max state and input difference over `--consistency-horizon` seconds.
* `ranking`: tracking-error IAE (sum over followers) of `oracle`, `mrac`, `nominal`,
  `zero` on `paper`; a diverged run ranks after every run that did not, by how long it
  lasted.
* `ideal`: ideal-gain check of the leader-connected vehicle (continuous time, no
  uncertainty, NN off, multi-sine `r`): the distance of `(k_m1, k_r1)` to
  `(k*_m1, k*_r1)` over time, for the paper's Q and for Q = I.
* `timing`: per step, in the same closed loop, `policy.act` (B = 1, 6 followers) and
  `env.step` of the ParallelEnv.

    python scripts/baseline_checks.py                         # everything (a few minutes)
    python scripts/baseline_checks.py --checks random --seeds 20
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cli
import numpy as np

from baselines import make_policy
from baselines.continuous import ContinuousMRAC
from baselines.mrac import MRACConfig, MRACPolicy, ideal_gains
from platoon_env import platoon_v0
from platoon_env.config import EnvConfig, integer, real
from platoon_env.graph import CommunicationGraph
from platoon_env.metrics import final_error, iae
from platoon_env.parameters import PlantParameters
from platoon_env.recording import record_episode, record_seeds
from platoon_env.reference import MultiSine
from platoon_env.scenarios import make_scenario
from platoon_env.uncertainty import get_uncertainty_family

CHECKS = ("paper", "random", "gains", "consistency", "ranking", "ideal", "timing")


@dataclass
class Args:
    """Options of the checks."""

    checks: tuple[str, ...] = CHECKS
    """Which checks to run."""
    output_dir: Path = Path("outputs")
    """Directory for baseline_checks.json."""
    seeds: int = 100
    """Seeds of the random scenario."""
    horizon: float = 40.0
    """Episode length [s] of the in-env checks."""
    sync_tol: float = 2e-2
    """Synchronized: max |x_i - x_0| over the last 5 s below this."""
    gammas: tuple[float, ...] = (0.1, 0.3, 0.5, 1.0, 3.0)
    """Adaptation gains of the gain grid."""
    periods: tuple[float, ...] = (0.01, 0.02, 0.05)
    """Control periods [s] of the gain grid."""
    consistency_periods: tuple[float, ...] = (0.01, 0.005, 0.0025)
    """Control periods [s] compared with the continuous-time reference."""
    consistency_horizon: float = 10.0
    """Simulated time [s] of the consistency check."""
    ideal_horizon: float = 100.0
    """Simulated time [s] of the ideal-gain check."""
    timing_steps: int = 2000
    """Closed-loop steps timed."""


def batch_final_error(
    scenario: str, config: MRACConfig, seeds, horizon: float, dt: float = 0.01, **overrides
):
    """Final errors (B,) (inf if diverged), peak commanded |u| (B,), saturated share (B,)."""
    sc = make_scenario(scenario, **overrides)
    conf = EnvConfig(control_period=dt, horizon=horizon)
    tr = record_seeds(sc, seeds, MRACPolicy(config, seed=0), control_period=dt, horizon=horizon)
    window = final_error(tr.time, tr.tracking_error, 5.0)
    # A diverged run has no final window (all NaN): it counts as inf, without nanmax's warning.
    window = np.where(np.isnan(window), np.inf, window)
    final = window.max(axis=-1)
    final[tr.diverged] = np.inf
    cmd = np.abs(tr.commanded)
    peak = np.nanmax(cmd, axis=(1, 2))
    saturated = np.nanmean(cmd > conf.u_max, axis=(1, 2))
    return final, peak, saturated


def check_paper(args: Args) -> dict[str, Any]:
    out = {}
    for sc in ("paper", "paper-estimation", "paper-comm-loss", "paper-dag"):
        final, peak, sat = batch_final_error(sc, MRACConfig(), [0], args.horizon)
        out[sc] = {
            "max_error_last_5s": float(final[0]),
            "synchronized": bool(final[0] < args.sync_tol),
            "peak_commanded_input": float(peak[0]),
            "saturated_share": float(sat[0]),
        }
        print(
            f"paper  {sc:18s} final {final[0]:.2e}  peak commanded |u| {peak[0]:.0f}  "
            f"saturated {100 * sat[0]:.2f} % of periods"
        )
    return out


def check_random(args: Args) -> dict[str, Any]:
    seeds = np.arange(args.seeds)
    out = {}
    for label, over in (
        ("communicated", {}),
        ("estimated", {"inputs_communicated": False}),
        ("communicated, 30% losses", {"comm_loss_prob": 0.3}),
    ):
        final, peak, _ = batch_final_error("random", MRACConfig(), seeds, args.horizon, **over)
        out[label] = {
            "seeds": int(seeds.size),
            "synchronized_fraction": float(np.mean(final < args.sync_tol)),
            "diverged_fraction": float(np.mean(np.isinf(final))),
            "median_final_error": float(np.median(final)),
            "worst_final_error": float(np.max(final)),
            "median_peak_commanded_input": float(np.median(peak)),
        }
        print(
            f"random {label:26s} synchronized {out[label]['synchronized_fraction']:.2f}, "
            f"diverged {out[label]['diverged_fraction']:.2f}, median final "
            f"{out[label]['median_final_error']:.1e}, worst {out[label]['worst_final_error']:.1e}"
            f" ({seeds.size} seeds)"
        )
    return out


def check_gains(args: Args) -> dict[str, Any]:
    out = []
    seeds = np.arange(min(args.seeds, 20))
    for dt in args.periods:
        for gamma in args.gammas:
            cfg = MRACConfig(gamma=gamma, max_gamma_dt=None)
            row = {"period": dt, "gamma": gamma, "gamma_dt": gamma * dt}
            for sc in ("paper", "paper-estimation"):
                final, _, _ = batch_final_error(sc, cfg, [0], args.horizon, dt=dt)
                row[sc] = float(final[0])
            final, _, _ = batch_final_error("random", cfg, seeds, args.horizon, dt=dt)
            row["random_synchronized_fraction"] = float(np.mean(final < args.sync_tol))
            out.append(row)
            print(
                f"gains  dt {dt:<6g} gamma {gamma:<5g} (gamma dt {gamma * dt:.4f}): paper "
                f"{row['paper']:.1e}, estimation {row['paper-estimation']:.1e}, random "
                f"{row['random_synchronized_fraction']:.2f} of {seeds.size}"
            )
    return {"grid": out}


def check_consistency(args: Args) -> dict[str, Any]:
    out = {}
    cfg = MRACConfig()
    horizon = args.consistency_horizon
    for sc_name in ("paper", "paper-estimation"):
        cl = ContinuousMRAC.from_scenario(sc_name, cfg, seed=0)
        grid = np.linspace(0.0, horizon, round(horizon / 0.01) + 1)
        t0 = time.perf_counter()
        ref = cl.solve(horizon, t_eval=grid, method="DOP853", rtol=1e-10, atol=1e-12)
        ref_seconds = time.perf_counter() - t0
        rows = []
        for dt in args.consistency_periods:
            conf = {"control_period": dt, "horizon": horizon, "u_max": 1e6}
            tr = record_seeds(sc_name, [0], MRACPolicy(cfg, seed=0), **conf)
            stride = round(0.01 / dt)
            x = tr.states[0, ::stride]
            u = tr.commanded[0, ::stride]
            rows.append(
                {
                    "period": dt,
                    "max_state_difference": float(np.abs(x - ref.states).max()),
                    "max_input_difference": float(np.abs(u - ref.inputs[:-1]).max()),
                    "state_difference_at_end": float(np.abs(x[-1] - ref.states[-1]).max()),
                }
            )
            print(
                f"consistency {sc_name:16s} dt {dt:<7g} max |x - x_ref| "
                f"{rows[-1]['max_state_difference']:.3e}, max |u - u_ref| "
                f"{rows[-1]['max_input_difference']:.3e}"
            )
        out[sc_name] = {"reference_seconds": ref_seconds, "rows": rows}
    return out


def check_ranking(args: Args) -> dict[str, Any]:
    rows = []
    for name in ("oracle", "mrac", "nominal", "zero"):
        env = platoon_v0.parallel_env(scenario="paper", horizon=args.horizon)
        tr = record_episode(env, make_policy(name), seed=0)
        total = float(iae(tr.time, tr.tracking_error[0]).sum())
        rows.append(
            {
                "policy": name,
                "tracking_iae_sum": total,
                "diverged": bool(tr.diverged[0]),
                "end_time": float(tr.end_time[0]),
                "max_error_last_5s": float(final_error(tr.time, tr.tracking_error[0]).max()),
                "peak_applied_input": float(np.abs(tr.inputs).max()),
            }
        )
    order = sorted(rows, key=lambda r: (r["diverged"], -r["end_time"], r["tracking_iae_sum"]))
    for r in rows:
        print(
            f"ranking {r['policy']:8s} IAE {r['tracking_iae_sum']:9.3f}  "
            + (f"DIVERGED at {r['end_time']:.2f} s" if r["diverged"] else "synchronized")
            + f"  peak applied |u| {r['peak_applied_input']:.1f}"
        )
    print("ranking (best first): " + " < ".join(r["policy"] for r in order))
    return {"rows": rows, "order": [r["policy"] for r in order]}


def ideal_run(q: tuple[float, float], gamma: float, horizon: float) -> dict[str, Any]:
    """Vehicle 1 of Table I alone behind the leader, r a multi-sine, no uncertainty, no NN."""
    plant = PlantParameters(
        np.array([-0.25, -1.25]),
        np.array([-0.5, 1.0]),
        np.array([1.0, 0.5]),
        np.array([[1.0, -1.0], [1.0, 0.0]]),
        get_uncertainty_family("none"),
        np.zeros((2, 2)),
    )
    graph = CommunicationGraph.named("chain", 1)
    ref = MultiSine(amplitudes=(1.0, 1.0, 1.0), frequencies=(0.1, 0.3, 0.7))
    cfg = MRACConfig(gamma=gamma, normalized=False, neural_network=False, q=q)
    cl = ContinuousMRAC(plant, graph, ref, cfg)
    g = ideal_gains(plant, graph, 1)
    target = np.append(g["k_m"][0, -1], g["k_r"][0, -1])
    sol = cl.solve(horizon, t_eval=np.linspace(0.0, horizon, 11), rtol=1e-9, atol=1e-11)
    k = np.concatenate([sol.gains["k_m"][:, 0, -1], sol.gains["k_r"][:, 0, -1, None]], axis=1)
    dist = np.linalg.norm(k - target, axis=1)
    return {
        "q": q,
        "gamma": gamma,
        "ideal": target.tolist(),
        "final": k[-1].tolist(),
        "final_error": (k[-1] - target).tolist(),
        "times": sol.time.tolist(),
        "distance": dist.tolist(),
    }


def check_ideal(args: Args) -> dict[str, Any]:
    out = []
    for q, gamma in (((1.0, 1.0), 2.0), ((100.0, 1.0), 0.01), ((100.0, 1.0), 10.0)):
        r = ideal_run(q, gamma, args.ideal_horizon)
        out.append(r)
        print(
            f"ideal  Q=diag{q} gamma {gamma}: |(k_m1, k_r1) - ideal| "
            f"{r['distance'][0]:.3f} -> {r['distance'][-1]:.3f} in {args.ideal_horizon:g} s "
            f"(final {np.round(r['final'], 3).tolist()}, ideal {r['ideal']})"
        )
    return {"runs": out}


def check_timing(args: Args) -> dict[str, Any]:
    out = {}
    for sc in ("paper", "paper-estimation", "paper-comm-loss"):
        env = platoon_v0.parallel_env(scenario=sc)
        policy = make_policy("mrac")
        obs, _ = env.reset(seed=0)
        policy.reset(env, seed=0)
        agents = list(env.agents)
        t_act = t_call = t_step = 0.0
        steps = min(args.timing_steps, env.max_cycles)
        for _ in range(steps):
            stacked = np.stack([obs[a] for a in agents])[None]
            t0 = time.perf_counter()
            actions = policy.act(stacked)
            t1 = time.perf_counter()
            obs, *_ = env.step(dict(zip(agents, actions[0])))
            t2 = time.perf_counter()
            t_act += t1 - t0
            t_step += t2 - t1
        obs, _ = env.reset(seed=0)
        policy.reset(env, seed=0)
        for _ in range(steps):
            t0 = time.perf_counter()
            action_dict = policy(obs)
            t1 = time.perf_counter()
            obs, *_ = env.step(action_dict)
            t_call += t1 - t0
        out[sc] = {
            "steps": steps,
            "act_us": 1e6 * t_act / steps,
            "call_us": 1e6 * t_call / steps,
            "env_step_us": 1e6 * t_step / steps,
        }
        print(
            f"timing {sc:16s} act {out[sc]['act_us']:.1f} us, __call__ (dict) "
            f"{out[sc]['call_us']:.1f} us, env.step {out[sc]['env_step_us']:.1f} us per step"
        )
    return out


def check_args(args: Args) -> None:
    """`ValueError`/`TypeError` naming the flag of a setting out of range."""
    unknown = sorted(set(args.checks) - set(CHECKS))
    if unknown:
        raise ValueError(f"unknown checks {unknown}; choose from {list(CHECKS)}")
    integer("--seeds", args.seeds, 1, 10**6)
    integer("--timing-steps", args.timing_steps, 1, 10**8)
    for name in ("horizon", "consistency_horizon", "ideal_horizon"):
        real(f"--{name.replace('_', '-')}", getattr(args, name), 0.0, 1e7, low_open=True)
    real("--sync-tol", args.sync_tol, 0.0, 1e6, low_open=True)
    for name, values in (
        ("gammas", args.gammas),
        ("periods", args.periods),
        ("consistency_periods", args.consistency_periods),
    ):
        if not values:
            raise ValueError(f"--{name.replace('_', '-')} needs at least one value")
        for k, value in enumerate(values):
            real(f"--{name.replace('_', '-')}[{k}]", value, 0.0, 1e6, low_open=True)


def main(args: Args) -> dict[str, Any]:
    check_args(args)
    funcs = {
        "paper": check_paper,
        "random": check_random,
        "gains": check_gains,
        "consistency": check_consistency,
        "ranking": check_ranking,
        "ideal": check_ideal,
        "timing": check_timing,
    }
    results: dict[str, Any] = {"args": {k: str(v) for k, v in vars(args).items()}}
    for name in CHECKS:
        if name in args.checks:
            t0 = time.perf_counter()
            results[name] = funcs[name](args)
            results[name]["seconds"] = time.perf_counter() - t0
    args.output_dir.mkdir(parents=True, exist_ok=True)
    with open(args.output_dir / "baseline_checks.json", "w") as f:
        json.dump(results, f, indent=2)
    print(f"wrote {args.output_dir / 'baseline_checks.json'}")
    return results


if __name__ == "__main__":
    cli.run(main, Args)
