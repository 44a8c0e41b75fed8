"""The measurements behind the parameters of the robust and lag-aware MRAC variants
(docs/mrac.md, "Robust modifications" and "Lag-aware MRAC").

Every run is on *training-range* seeds, disjoint from the benchmark's evaluation seeds
(`>= 2**31`) and from the realism study's seeds (0..99): `random` platoons with env seeds
`first_seed .. first_seed + n_seeds - 1` (policy seed = env seed) and, with measurement noise,
`paper` with the same env seeds drawing the noise (policy seed 0); `paper` without noise is
one episode (env seed `first_seed`, policy seed 0). 40 s episodes.

Parts (`--parts`):

* `envelope`: the largest `|gain|` per group of the unmodified `mrac` along every episode
  without effects, and the largest ideal gain of any plant the default randomization ranges
  can draw: what the projection's box must hold.
* `sigma`, `emod`, `deadzone`, `projection`, `combined`: each setting of a
  modification, without effects (final error, synchronized share) and at measurement noise
  `--noise` (diverged share, gain drift against the noise-free run of the same platoon and
  setting, largest final gain).
* `lag`: the lag-aware MRAC over its feedback gain `k_a` (and without its neighbour model)
  at each lag of `--lags`, and the lag-aware robust variant.

The selection rule of every parameter (docs/mrac.md): the strongest setting of the grid that
keeps the noise-free synchronization (final error below 2e-2) on `paper` and on every
training platoon. Output: `<output-dir>/tuning.md` and `tuning.json`.

    python scripts/tune_robust_mrac.py                          # every part (about 6 min)
    python scripts/tune_robust_mrac.py --parts lag --n-seeds 20
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cli
import numpy as np
import realism_study

from baselines import make_policy
from baselines.lag_aware import LagAwareMRACPolicy
from baselines.mrac import GainBounds, MRACConfig, MRACPolicy
from baselines.robust import ROBUST_CONFIGS, ideal_gain_envelope
from platoon_env import platoon_v0
from platoon_env.recording import record_batch
from platoon_env.scenarios import RandomizationConfig

PARTS = ("envelope", "sigma", "emod", "deadzone", "projection", "combined", "lag")
BOUND = 50.0
"""The env's divergence bound (the default)."""


@dataclass
class Args:
    """Tuning settings."""

    parts: tuple[str, ...] = PARTS
    """which parts to run"""
    n_seeds: int = 50
    """training platoons of `random` (and noise episodes of `paper`)"""
    first_seed: int = 1000
    """the first env seed (training range, not the realism study's 0..99)"""
    noise: float = 0.1
    """measurement-noise std of the noise runs (position [m] and velocity [m/s])"""
    sigmas: tuple[float, ...] = (0.005, 0.01, 0.02, 0.05)
    """sigma-modification rates [1/s]"""
    e_mods: tuple[float, ...] = (0.005, 0.01, 0.02, 0.03, 0.05)
    """e-modification gains"""
    dead_zones: tuple[float, ...] = (0.25, 0.5, 1.0, 2.0, 5.0, 20.0, 100.0)
    """dead-zone widths (units of beta = b_0^T P e)"""
    margins: tuple[float, ...] = (1.0, 1.25, 1.5, 2.0, 3.0)
    """projection: the box is margin x (ideal-gain envelope, NN envelope)"""
    feedbacks: tuple[float, ...] = (0.0, 0.5, 1.0, 2.0, 4.0)
    """lag-aware: feedback gains k_a"""
    lags: tuple[float, ...] = (0.05, 0.1, 0.2, 0.3)
    """actuator time constants [s] of the lag part"""
    output_dir: str = "outputs/robust_tuning"
    """where tuning.md and tuning.json go"""


# -- runs ------------------------------------------------------------------------------------------


def run(factory: Callable[[], Any], scenario: str, seeds: list[int], policy_seeds: list[int],
        **effect: Any) -> dict[str, Any]:  # fmt: skip
    """One batch: per-episode rows of the realism study's metrics and the final gains."""
    env = platoon_v0.vector_env(len(seeds), scenario=scenario, autoreset_mode="NextStep", **effect)
    policy = factory()
    trajectory = record_batch(env, policy, seeds, policy_seed=policy_seeds)
    rows, state = realism_study.episode_rows(
        trajectory, policy, float(env.config.u_max), BOUND, (2e-2, 0.1)
    )
    return {"rows": rows, "state": state}


def seeds_of(args: Args, scenario: str, noisy: bool) -> tuple[list[int], list[int]]:
    if scenario == "paper" and not noisy:
        return [args.first_seed], [0]
    seeds = list(range(args.first_seed, args.first_seed + args.n_seeds))
    return seeds, ([0] * len(seeds) if scenario == "paper" else seeds)


def summary(runs: dict[str, Any], key: str, clean: dict[str, Any] | None = None) -> dict:
    rows = runs["rows"]
    final = np.array([r["final_error"] for r in rows])
    out = {
        "synchronized": float(np.mean([r["synchronized"] for r in rows])),
        "diverged": float(np.mean([r["diverged"] for r in rows])),
        "final_error_median": float(np.median(final)),
        "final_error_worst": float(final.max()),
        "peak_input_median": float(np.median([r["peak_input"] for r in rows])),
    }
    state = runs["state"]
    if state is not None:
        alive = np.isfinite(state).all(axis=1)
        out["gain_max_median"] = (
            float(np.median(np.abs(state[alive]).max(axis=1))) if alive.any() else float("nan")
        )
        if clean is not None and clean["state"] is not None:
            base = np.broadcast_to(clean["state"], state.shape)
            with np.errstate(invalid="ignore", divide="ignore"):
                drift = np.linalg.norm(state - base, axis=1) / np.linalg.norm(base, axis=1)
            drift = drift[np.isfinite(drift)]
            out["drift_median"] = float(np.median(drift)) if drift.size else float("nan")
    return {f"{key}_{k}": v for k, v in out.items()}


def evaluate(args: Args, factory: Callable[[], Any], noisy: bool = True) -> dict[str, float]:
    """Noise-free and noisy runs of one setting on both scenarios."""
    out: dict[str, float] = {}
    for scenario in ("paper", "random"):
        seeds, pseeds = seeds_of(args, scenario, noisy=False)
        clean = run(factory, scenario, seeds, pseeds)
        out |= summary(clean, f"{scenario}_clean")
        if noisy:
            seeds, pseeds = seeds_of(args, scenario, noisy=True)
            noise = run(factory, scenario, seeds, pseeds, measurement_noise=args.noise)
            out |= summary(noise, f"{scenario}_noise", clean)
    return out


def evaluate_lag(args: Args, factory: Callable[[], Any]) -> dict[str, float]:
    out: dict[str, float] = {}
    for tau in args.lags:
        for scenario in ("paper", "random"):
            seeds, pseeds = seeds_of(args, scenario, noisy=False)
            out |= summary(run(factory, scenario, seeds, pseeds, actuator_lag=tau),
                           f"{scenario}_lag{tau:g}")  # fmt: skip
    return out


# -- parts -----------------------------------------------------------------------------------------


def gain_envelope(args: Args) -> dict[str, Any]:
    """The largest |gain| per group of `mrac` over the noise-free episodes (every 10th step)."""
    out: dict[str, Any] = {}
    for scenario in ("paper", "random"):
        seeds, pseeds = seeds_of(args, scenario, noisy=False)
        env = platoon_v0.vector_env(len(seeds), scenario=scenario, autoreset_mode="NextStep")
        policy = make_policy("mrac")
        obs, _ = env.reset(seed=seeds)
        env.reset_policy(policy, seed=pseeds)
        peak: dict[str, float] = {}
        alive = np.ones(len(seeds), dtype=bool)
        for k in range(env.max_cycles):
            obs, _, terminated, _, _ = env.step(policy.act(obs))
            alive &= ~terminated.any(axis=-1)
            if k % 10 == 0:
                for name, value in policy.gains().items():
                    value = np.abs(value[alive])
                    if name in ("k_m", "k_e"):  # position and velocity entries apart
                        parts = value.reshape(-1, 2).max(axis=0).tolist()
                    else:
                        parts = [float(value.max())]
                    old = peak.get(name, [0.0] * len(parts))
                    peak[name] = [max(a, b) for a, b in zip(old, parts)]
        out[scenario] = {"alive": float(alive.mean()), "peak": peak}
    out["ideal"] = ideal_gain_envelope(RandomizationConfig(), u_max=50.0)
    return out


def bounds_for(margin: float, envelope: dict[str, Any]) -> GainBounds:
    """margin x the ideal-gain envelope (matching gains) and the NN's noise-free envelope."""
    ideal = envelope["ideal"]
    nn = {k: max(envelope[s]["peak"][k][0] for s in ("paper", "random")) for k in ("theta", "W")}
    return GainBounds(
        k_m=tuple(margin * x for x in ideal["k_m"]),
        k_r=margin * ideal["k_r"],
        uhat=margin * ideal["uhat"],
        k_e=tuple(margin * x for x in ideal["k_e"]),
        theta=margin * nn["theta"],
        w=margin * nn["W"],
    )


def sweep(args: Args, label: str, settings: dict[str, MRACConfig]) -> list[dict[str, Any]]:
    rows = []
    for name, config in settings.items():
        t0 = time.perf_counter()
        row = {"part": label, "setting": name} | evaluate(args, lambda c=config: MRACPolicy(c))
        print(_line(row, time.perf_counter() - t0), flush=True)
        rows.append(row)
    return rows


def lag_sweep(args: Args) -> list[dict[str, Any]]:
    settings: dict[str, Callable[[], Any]] = {"mrac": lambda: make_policy("mrac")}
    for k in args.feedbacks:
        settings[f"mrac-lag k_a={k:g}"] = lambda k=k: LagAwareMRACPolicy(feedback=k)
    settings["mrac-lag k_a=1, no neighbour model"] = lambda: LagAwareMRACPolicy(
        feedback=1.0, model_neighbors=False
    )
    settings["mrac-lag-robust"] = lambda: make_policy("mrac-lag-robust")
    rows = []
    for name, factory in settings.items():
        t0 = time.perf_counter()
        row = {"part": "lag", "setting": name} | evaluate_lag(args, factory)
        print(_line(row, time.perf_counter() - t0), flush=True)
        rows.append(row)
    return rows


def _line(row: dict[str, Any], wall: float) -> str:
    shown = {k: v for k, v in row.items() if k not in ("part", "setting")}
    numbers = " ".join(f"{k}={v:.3g}" for k, v in shown.items() if "median" in k or "sync" in k
                       or "diverged" in k)  # fmt: skip
    return f"{row['part']:10s} {row['setting']:34s} ({wall:.0f} s) {numbers}"


# -- tables ----------------------------------------------------------------------------------------


def _pct(x: float) -> str:
    return "-" if np.isnan(x) else f"{x:.0%}"


def _g(x: float) -> str:
    if np.isnan(x):
        return "-"
    return "diverged" if np.isinf(x) else f"{x:.2g}"


def markdown(rows: list[dict[str, Any]], envelope: dict[str, Any] | None, args: Args) -> str:
    lines = [
        f"Training seeds {args.first_seed}..{args.first_seed + args.n_seeds - 1} "
        f"(`random`: {args.n_seeds} platoons; `paper` with noise: {args.n_seeds} noise draws), "
        f"40 s. Noise runs at std {args.noise:g}.",
        "",
    ]
    if envelope is not None:
        lines += ["Largest |gain| without effects (`mrac`) and the ideal-gain envelope:", ""]
        lines += ["| group | paper | random | ideal (default ranges) |", "|---|---|---|---|"]
        for name in envelope["random"]["peak"]:
            cells = [
                ", ".join(f"{x:.3g}" for x in envelope[s]["peak"][name])
                for s in ("paper", "random")
            ]
            ideal = envelope["ideal"].get(name)
            ideal_text = (
                "-" if ideal is None else ", ".join(f"{x:.3g}" for x in np.atleast_1d(ideal))
            )
            lines.append(f"| {name} | {cells[0]} | {cells[1]} | {ideal_text} |")
        lines.append("")
    noise_rows = [r for r in rows if r["part"] != "lag"]
    if noise_rows:
        lines += [
            "| part | setting | paper final error | random sync | random final error (median) "
            f"| noise {args.noise:g}: paper div | random div | paper drift | random drift | "
            "paper max gain | random max gain |",
            "|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for r in noise_rows:
            lines.append(
                f"| {r['part']} | {r['setting']} | {_g(r['paper_clean_final_error_median'])} | "
                f"{_pct(r['random_clean_synchronized'])} | "
                f"{_g(r['random_clean_final_error_median'])} | "
                f"{_pct(r['paper_noise_diverged'])} | {_pct(r['random_noise_diverged'])} | "
                f"{_g(r.get('paper_noise_drift_median', np.nan))} | "
                f"{_g(r.get('random_noise_drift_median', np.nan))} | "
                f"{_g(r.get('paper_noise_gain_max_median', np.nan))} | "
                f"{_g(r.get('random_noise_gain_max_median', np.nan))} |"
            )
        lines.append("")
    lag_rows = [r for r in rows if r["part"] == "lag"]
    if lag_rows:
        head = " | ".join(f"tau {t:g}: paper / random sync" for t in args.lags)
        lines += [f"| setting | {head} | peak \\|u\\| at tau 0.1 (paper / random) |",
                  "|---|" + "---|" * (len(args.lags) + 1)]  # fmt: skip
        for r in lag_rows:
            cells = " | ".join(
                f"{_pct(r[f'paper_lag{t:g}_synchronized'])} / "
                f"{_pct(r[f'random_lag{t:g}_synchronized'])}"
                for t in args.lags
            )
            peak = (
                f"{_g(r.get('paper_lag0.1_peak_input_median', np.nan))} / "
                f"{_g(r.get('random_lag0.1_peak_input_median', np.nan))}"
            )
            lines.append(f"| {r['setting']} | {cells} | {peak} |")
    return "\n".join(lines)


def main(args: Args) -> dict[str, Any]:
    unknown = sorted(set(args.parts) - set(PARTS))
    if unknown:
        raise ValueError(f"unknown part(s) {unknown}; choose from {list(PARTS)}")
    if args.n_seeds < 1 or args.first_seed < 0 or args.first_seed + args.n_seeds > 2**31:
        raise ValueError("n_seeds >= 1 and the seeds in the training range [0, 2**31)")
    start = time.perf_counter()
    rows: list[dict[str, Any]] = []
    envelope = None
    if "envelope" in args.parts or "projection" in args.parts:
        envelope = gain_envelope(args)
        print(json.dumps(envelope, indent=1), flush=True)
    base = MRACConfig()
    if "sigma" in args.parts:
        grid = {"off": base} | {f"sigma={s:g}": base.replace(sigma_mod=s) for s in args.sigmas}
        rows += sweep(args, "sigma", grid)
    if "emod" in args.parts:
        rows += sweep(args, "emod", {f"mu={m:g}": base.replace(e_mod=m) for m in args.e_mods})
    if "deadzone" in args.parts:
        grid = {f"delta={d:g}": base.replace(dead_zone=d) for d in args.dead_zones}
        rows += sweep(args, "deadzone", grid)
    if "projection" in args.parts:
        grid = {f"margin={m:g}": base.replace(gain_bounds=bounds_for(m, envelope))
                for m in args.margins}  # fmt: skip
        rows += sweep(args, "projection", grid)
    if "combined" in args.parts:
        rows += sweep(args, "combined", dict(ROBUST_CONFIGS))
    if "lag" in args.parts:
        rows += lag_sweep(args)
    wall = time.perf_counter() - start
    out = Path(args.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    text = markdown(rows, envelope, args) + f"\n\n({wall:.0f} s)\n"
    (out / "tuning.md").write_text(text)
    (out / "tuning.json").write_text(
        json.dumps({"args": vars(args), "envelope": envelope, "rows": rows}, indent=1)
    )
    print(text)
    return {"rows": rows, "envelope": envelope}


if __name__ == "__main__":
    cli.run(main, Args)
