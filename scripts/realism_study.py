"""How the controllers degrade under the realism effects (docs/model.md), one effect at a time.

For each effect and level, and level 0 (no effect, the env as in the paper), every controller
(`--controllers`, registry names of `baselines.make_policy`) runs the full horizon on

* `paper` (Table I): one episode (env seed 0, policy seed 0): without noise the scenario draws
  nothing, so every seed gives the same episode. With measurement noise the seed draws the noise:
  then `--n-seeds` episodes (env seeds `0..n-1`, all with the same controller, policy
  seed 0);
* `random`: `--n-seeds` drawn platoons (env seeds `0..n-1`, policy seed = env seed, as
  `scripts/benchmark.py`), all in one batch of the vectorized env.

Effects and levels (env options, passed as the scenario overrides of that name; one number for
the noise sets both standard deviations, position [m] and velocity [m/s]):

| effect | env option | levels |
|---|---|---|
| delay | `comm_delay` | 1, 2, 5, 10 control periods (of 0.01 s) |
| noise | `measurement_noise` | std 0.01, 0.05, 0.1 |
| lag | `actuator_lag` | tau 0.05, 0.1, 0.2, 0.3 s |

Per episode (the true states; metrics of `platoon_env.metrics` and
`platoon_env.scoring`):

* `diverged`: the env ended the episode before the horizon (a state left the divergence
  bound, 50);
* `final_error`: `max |x_i - x_0|` over the last 5 s, worst follower (state norm, m and m/s;
  `final_error`), `inf` for a diverged episode;
* `synchronized`: not diverged and `final_error < --sync-tol` (2e-2, the definition of
  `scripts/baseline_checks.py`); `within_loose`: the same below `--loose-tol` (0.1), a
  looser tolerance reported beside it (measurement noise leaves errors above 2e-2);
* `string_ratio`: the largest L2 string-stability ratio over the paths, worst follower
  (`episode_metrics`; up to the end of a diverged episode);
* `peak_input`: `max |u|` of the controller's command, unclipped, over followers and time
  (what it asks for; the plant gets it clipped to `u_max = 50`); `saturated`: share of
  (period, follower) with `|u| > u_max`;
* `gain_drift` (MRAC-family only, the robust and lag-aware variants included):
  `|K - K_0| / |K_0|` of the final adaptive state (every
  gain of `baselines.mrac.MRACPolicy.gains`) against the same episode at level 0 (same
  platoon, same NN initialisation); NaN where either diverged.

Outputs (`--output-dir`): `table.md` and `table.csv` (per effect, level, controller and
scenario: episodes, synchronized and diverged fractions, median and worst final error, medians
of the rest), `runs.csv` (one row per episode) and `realism.png` (one column per effect:
the median final error, diverged episodes counted at the divergence bound, and the synchronized
fraction against the level). Examples:

```bash
python scripts/realism_study.py                       # 100 seeds, every level (a few min)
python scripts/realism_study.py --n-seeds 10 --controllers mrac
```

"""

from __future__ import annotations

import csv
import math
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cli
import numpy as np

from platoon_env import platoon_v0
from platoon_env.config import EnvConfig, integer, real
from platoon_env.effects import MAX_DELAY, MAX_LAG, MAX_NOISE
from platoon_env.metrics import final_error
from platoon_env.recording import Trajectory, record_batch
from platoon_env.scoring import episode_metrics

EFFECTS = {"delay": "comm_delay", "noise": "measurement_noise", "lag": "actuator_lag"}
"""Effect -> the env option that sets it."""
UNITS = {"delay": "periods", "noise": "std", "lag": "tau [s]"}
SCENARIOS = ("paper", "random")
WINDOW = 5.0
"""Seconds at the end over which the final error is taken."""


@dataclass
class Args:
    """Realism study settings."""

    n_seeds: int = 100
    """episodes of `random` (seeds 0..n-1), and of `paper` with noise"""
    controllers: tuple[str, ...] = (
        "mrac", "oracle", "nominal", "mrac-sigma", "mrac-emod", "mrac-projection",
        "mrac-deadzone", "mrac-robust", "mrac-lag", "mrac-lag-robust",
    )  # fmt: skip
    """controllers (registry names): the MRAC, the comparators, the robust and lag-aware
    variants (docs/mrac.md)"""
    delays: tuple[int, ...] = (1, 2, 5, 10)
    """communication delays [control periods]"""
    noises: tuple[float, ...] = (0.01, 0.05, 0.1)
    """measurement-noise standard deviations (position [m] and velocity [m/s])"""
    lags: tuple[float, ...] = (0.05, 0.1, 0.2, 0.3)
    """actuator time constants [s]"""
    horizon: float = 40.0
    """episode length [s]"""
    sync_tol: float = 2e-2
    """synchronized: not diverged and max |x_i - x_0| over the last 5 s below this"""
    loose_tol: float = 0.1
    """a second, looser column: not diverged and that max below this"""
    output_dir: str = "outputs/realism"
    """where the tables and the plot go"""
    plot: bool = True
    """write realism.png"""


# -- running -------------------------------------------------------------------------------------


def levels(args: Args) -> list[tuple[str, float]]:
    """`(effect, level)` of every run: level 0 first (effect `none`), then each effect."""
    out: list[tuple[str, float]] = [("none", 0)]
    out += [("delay", int(d)) for d in args.delays]
    out += [("noise", float(s)) for s in args.noises]
    out += [("lag", float(t)) for t in args.lags]
    return out


def overrides(effect: str, level: float) -> dict[str, Any]:
    """The env keyword of an effect at a level (none for level 0)."""
    return {} if effect == "none" else {EFFECTS[effect]: level}


def episodes(scenario: str, effect: str, n_seeds: int) -> tuple[list[int], list[int]]:
    """Env seeds and policy seeds of a batch (see the module docs)."""
    if scenario == "paper":
        n = n_seeds if effect == "noise" else 1
        return list(range(n)), [0] * n
    return list(range(n_seeds)), list(range(n_seeds))


def run_batch(
    controller: str, scenario: str, seeds: list[int], policy_seeds: list[int], horizon: float,
    **effect: Any,
) -> tuple[Trajectory, Any, float]:  # fmt: skip
    """One batch: the trajectory, the policy after it, and the env's input bound."""
    from baselines import make_policy

    env = platoon_v0.vector_env(
        len(seeds), scenario=scenario, autoreset_mode="NextStep", horizon=horizon, **effect
    )
    policy = make_policy(controller)
    trajectory = record_batch(env, policy, seeds, policy_seed=policy_seeds)
    return trajectory, policy, float(env.config.u_max)


def final_errors(trajectory: Trajectory) -> np.ndarray:
    """`max |x_i - x_0|` over the last `WINDOW` s, worst follower, per platoon (inf for
    a diverged one), shape (B,)."""
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        window = final_error(trajectory.time, trajectory.tracking_error, WINDOW)  # (B, N)
        worst = np.max(window, axis=-1)
    return np.where(trajectory.diverged | np.isnan(worst), np.inf, worst)


def adaptive_state(policy: Any) -> np.ndarray | None:
    """Every adaptive gain of an adaptive MRAC-family policy, flattened per platoon (B, G)."""
    gains = getattr(policy, "gains", None)
    if not callable(gains) or not getattr(getattr(policy, "config", None), "adapt", False):
        return None  # not adaptive (the oracle; the nominal: the MRAC with adaptation off)
    g = gains()
    b = next(iter(g.values())).shape[0]
    return np.concatenate([np.asarray(v, dtype=np.float64).reshape(b, -1) for v in g.values()], 1)


def episode_rows(
    trajectory: Trajectory, policy: Any, u_max: float, bound: float, tols: tuple[float, float]
) -> tuple[list[dict[str, Any]], np.ndarray | None]:
    """Per-episode metrics of a batch (see the module docs), and the final adaptive state."""
    finals = final_errors(trajectory)
    rows = []
    for k in range(trajectory.states.shape[0]):
        end = int(trajectory.end_step[k])
        m = episode_metrics(trajectory, k, EnvConfig(divergence_bound=bound, u_max=u_max))
        cmd = trajectory.commanded if trajectory.commanded is not None else trajectory.inputs
        u = np.abs(cmd[k, :end])
        diverged = bool(trajectory.diverged[k])
        rows.append(
            {
                "synchronized": float(not diverged and finals[k] < tols[0]),
                "within_loose": float(not diverged and finals[k] < tols[1]),
                "diverged": float(diverged),
                "end_time": float(trajectory.time[end]),
                "final_error": float(finals[k]),
                "string_ratio": m["string_ratio"],
                "peak_input": float(u.max()) if u.size else float("nan"),
                "saturated": float(np.mean(u > u_max)) if u.size else float("nan"),
            }
        )
    state = adaptive_state(policy)
    if state is not None:
        state = np.where(trajectory.diverged[:, None], np.nan, state)
    return rows, state


def run_study(args: Args) -> tuple[list[dict[str, Any]], float]:
    """Every episode of every (effect, level, controller, scenario): rows of `runs.csv`."""
    integer("--n-seeds", args.n_seeds, 1, 10**6)
    if not args.controllers:
        raise ValueError("--controllers: give at least one controller")
    real("--horizon", args.horizon, 0.0, 1e7, low_open=True)
    real("--sync-tol", args.sync_tol, 0.0, 1e6, low_open=True)
    real("--loose-tol", args.loose_tol, 0.0, 1e6, low_open=True)
    for k, delay in enumerate(args.delays):
        integer(f"--delays[{k}]", delay, 0, MAX_DELAY)
    for k, noise in enumerate(args.noises):
        real(f"--noises[{k}]", noise, 0.0, MAX_NOISE)
    for k, lag in enumerate(args.lags):
        real(f"--lags[{k}]", lag, 0.0, MAX_LAG, low_open=True)
    bound = platoon_v0.parallel_env(scenario="paper").config.divergence_bound
    rows: list[dict[str, Any]] = []
    start = time.perf_counter()
    reference: dict[tuple[str, str], np.ndarray] = {}  # level-0 adaptive state
    for controller in args.controllers:
        for scenario in SCENARIOS:
            for effect, level in levels(args):
                seeds, policy_seeds = episodes(scenario, effect, args.n_seeds)
                t0 = time.perf_counter()
                trajectory, policy, u_max = run_batch(
                    controller, scenario, seeds, policy_seeds, args.horizon,
                    **overrides(effect, level),
                )  # fmt: skip
                batch, state = episode_rows(
                    trajectory, policy, u_max, bound, (args.sync_tol, args.loose_tol)
                )
                drift = np.full(len(seeds), np.nan)
                if state is not None:
                    if effect == "none":
                        reference[controller, scenario] = state
                    base = reference[controller, scenario]
                    base = np.broadcast_to(base, state.shape) if base.shape[0] == 1 else base
                    with np.errstate(invalid="ignore", divide="ignore"):
                        drift = np.linalg.norm(state - base, axis=1) / np.linalg.norm(base, axis=1)
                for k, row in enumerate(batch):
                    option = "" if effect == "none" else EFFECTS[effect]
                    head = {"effect": effect, "level": level, "option": option}
                    head |= {"controller": controller, "scenario": scenario}
                    head |= {"seed": seeds[k], "policy_seed": policy_seeds[k]}
                    rows.append(head | row | {"gain_drift": float(drift[k])})
                print(
                    f"{controller:15s} {scenario:6s} {effect:5s} {level:<5g} "
                    f"{len(seeds):4d} episodes: synchronized "
                    f"{np.mean([r['synchronized'] for r in batch]):.2f}, diverged "
                    f"{np.mean([r['diverged'] for r in batch]):.2f} "
                    f"({time.perf_counter() - t0:.1f} s)",
                    flush=True,
                )
    return rows, time.perf_counter() - start


# -- tables --------------------------------------------------------------------------------------


def _median(values: list[float]) -> float:
    x = np.asarray(values, dtype=float)
    x = x[~np.isnan(x)]
    return float(np.median(x)) if x.size else float("nan")


def summarize(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Rows of `table.csv`: one per (effect, level, controller, scenario), in run order."""
    groups: dict[tuple, list[dict[str, Any]]] = {}
    for row in rows:
        key = (row["effect"], row["level"], row["option"], row["controller"], row["scenario"])
        groups.setdefault(key, []).append(row)
    out = []
    for (effect, level, option, controller, scenario), group in groups.items():
        final = np.array([r["final_error"] for r in group])
        out.append(
            {
                "effect": effect,
                "level": level,
                "option": option,
                "controller": controller,
                "scenario": scenario,
                "episodes": len(group),
                "synchronized": float(np.mean([r["synchronized"] for r in group])),
                "within_loose": float(np.mean([r["within_loose"] for r in group])),
                "diverged": float(np.mean([r["diverged"] for r in group])),
                "end_time_median": _median([r["end_time"] for r in group]),
                "final_error_median": float(np.median(final)),
                "final_error_worst": float(final.max()),
                "string_ratio_median": _median([r["string_ratio"] for r in group]),
                "peak_input_median": _median([r["peak_input"] for r in group]),
                "saturated_median": _median([r["saturated"] for r in group]),
                "gain_drift_median": _median([r["gain_drift"] for r in group]),
            }
        )
    return out


def _num(x: float, digits: int = 2) -> str:
    if math.isnan(x):
        return "-"
    if math.isinf(x):
        return "diverged"
    return f"{x:.{digits}g}" if abs(x) < 1e4 else f"{x:.1e}"


def _sci(x: float) -> str:
    if math.isnan(x):
        return "-"
    return "diverged" if math.isinf(x) else f"{x:.1e}"


def markdown(table: list[dict[str, Any]], args: Args, wall: float) -> str:
    loose = f"{args.loose_tol:g}"
    lines = [
        f"Realism study: {', '.join(args.controllers)} on `paper` and `random` "
        f"({args.n_seeds} seeds), {args.horizon:g} s episodes, one effect at a time "
        f"({wall:.0f} s). `sync`: share of episodes that did not diverge and ended with "
        f"max |x_i - x_0| over the last {WINDOW:g} s below {args.sync_tol:g}; `<{loose}`: "
        f"the same below {loose}; `div`: share that diverged; end: median time [s] an "
        "episode lasted; final error: that max, worst follower (median and worst episode); "
        "string ratio: largest L2 ratio along a path (median); peak |u|: largest commanded "
        "input (median; the plant gets it clipped to 50); sat: share of periods x followers "
        "saturated (median); drift: relative change of the final adaptive gains (adaptive "
        "controllers) against level 0 on the same platoon, episodes that did not diverge "
        "(median).",
        "",
        f"| effect | level | controller | scenario | episodes | sync | <{loose} | div | "
        "end | final error (median) | final error (worst) | string ratio | peak \\|u\\| | sat | "
        "drift |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in table:
        effect = "none" if r["effect"] == "none" else f"{r['effect']} (`{r['option']}`)"
        lines.append(
            f"| {effect} | {r['level']:g} | {r['controller']} | {r['scenario']} | "
            f"{r['episodes']} | {r['synchronized']:.0%} | {r['within_loose']:.0%} | "
            f"{r['diverged']:.0%} | {r['end_time_median']:.1f} | "
            f"{_sci(r['final_error_median'])} | {_sci(r['final_error_worst'])} | "
            f"{_num(r['string_ratio_median'])} | {_num(r['peak_input_median'], 3)} | "
            f"{_num(r['saturated_median'])} | {_num(r['gain_drift_median'])} |"
        )
    return "\n".join(lines)


def write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        for row in rows:  # full precision: repr of every float
            writer.writerow({k: repr(v) if isinstance(v, float) else v for k, v in row.items()})


# -- plot ----------------------------------------------------------------------------------------


def plot(table: list[dict[str, Any]], args: Args, bound: float, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    effects = [e for e in EFFECTS if any(r["effect"] == e for r in table)]
    fig, axes = plt.subplots(3, len(effects), figsize=(4.9 * len(effects), 8.4), squeeze=False)
    colors = {c: f"C{k}" for k, c in enumerate(args.controllers)}
    styles = {"paper": ("-", "o"), "random": ("--", "s")}
    for j, effect in enumerate(effects):
        for controller in args.controllers:
            for scenario in SCENARIOS:

                def pick(r: dict[str, Any], c: str = controller, s: str = scenario) -> bool:
                    return r["controller"] == c and r["scenario"] == s

                rows = [r for r in table if pick(r) and r["effect"] in ("none", effect)]
                rows.sort(key=lambda r: r["level"])
                x = [r["level"] for r in rows]
                err = [min(r["final_error_median"], bound) for r in rows]
                ls, marker = styles[scenario]
                kw = {"color": colors[controller], "ls": ls, "marker": marker, "ms": 4}
                axes[0, j].plot(x, err, **kw)
                axes[1, j].plot(x, [r["synchronized"] for r in rows], **kw)
                axes[2, j].plot(x, [r["diverged"] for r in rows], **kw)
        top, bottom = axes[0, j], axes[2, j]
        top.set_yscale("log")
        top.axhline(bound, color="0.6", lw=0.8, ls=":")
        top.axhline(args.sync_tol, color="0.6", lw=0.8, ls="-.")
        top.set_title(f"{effect} ({EFFECTS[effect]})")
        bottom.set_xlabel(f"level ({UNITS[effect]})")
        axes[1, j].set_ylim(-0.05, 1.05)
        bottom.set_ylim(-0.05, 1.05)
    axes[0, 0].set_ylabel(f"median final error\n(diverged = bound {bound:g})")
    axes[1, 0].set_ylabel(f"synchronized fraction\n(final error < {args.sync_tol:g})")
    axes[2, 0].set_ylabel("diverged fraction")
    handles = [Line2D([], [], color=colors[c], marker="o", ms=4) for c in args.controllers]
    fig.legend(handles, args.controllers, loc="center right", fontsize=8, frameon=False)
    fig.suptitle(
        f"paper: solid (1 episode; noise: {args.n_seeds}), random: dashed ({args.n_seeds} "
        f"seeds); {args.horizon:g} s; dash-dot: sync tolerance {args.sync_tol:g}",
        fontsize=9,
    )
    fig.tight_layout(rect=(0.0, 0.0, 0.86, 1.0))  # room for the legend on the right
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(args: Args) -> dict[str, Any]:
    rows, wall = run_study(args)
    table = summarize(rows)
    out = Path(args.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    text = markdown(table, args, wall)
    (out / "table.md").write_text(text + "\n")
    write_csv(out / "table.csv", table)
    write_csv(out / "runs.csv", rows)
    if args.plot:
        bound = platoon_v0.parallel_env(scenario="paper").config.divergence_bound
        plot(table, args, bound, out / "realism.png")
    print(text)
    print(
        f"\n{len(rows)} episodes in {wall:.1f} s; wrote {out}/table.md, table.csv, runs.csv"
        + (", realism.png" if args.plot else "")
    )
    return {"rows": rows, "table": table, "wall_time": wall}


if __name__ == "__main__":
    cli.run(main, Args)
