"""The plots of a benchmark: `aggregate.png` (IQM, mean and optimality gap with their CIs) and
`performance_profile.png` (the fraction of (run, task) scores above each threshold, with
bootstrap bands), one color and line style per algorithm in both, legible from 1 to 10
algorithms (the figure grows with them; the legend sits outside the axes)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from baselines.benchmark.aggregation import AGGREGATES, global_numpy_seed
from baselines.benchmark.results import Results

LINE_STYLES = ("-", "--", "-.", ":")
"""Algorithms with the same profile (e.g. two that always diverge) stay visible apart."""


def score_label(results: Results) -> str:
    """What the score axis shows, by the suite's rule (v0: the MRAC's IAE over the policy's;
    v1: the log-cost score, 1 at the task's reference controller)."""
    if results.suite.score_rule == "log-cost":
        return "Score (0: diverged at once, 1: reference controller)"
    return "Normalized score (MRAC = 1)"


def styles(labels: list[str]) -> dict[str, dict[str, Any]]:
    """A color and a line style per algorithm (tab10 colors; styles cycle too)."""
    import matplotlib

    palette = matplotlib.colormaps["tab10"]
    return {
        label: {"color": palette(k % 10), "linestyle": LINE_STYLES[k % len(LINE_STYLES)]}
        for k, label in enumerate(labels)
    }


def plot_aggregates(results: Results, agg: dict[str, Any], path: Path) -> None:
    """`aggregate.png`: one panel per aggregate, one row per algorithm (the first on top),
    the CI as a bar and the point estimate as a tick."""
    from matplotlib.figure import Figure
    from matplotlib.ticker import MaxNLocator

    labels = list(results.groups)
    style = styles(labels)
    n = len(labels)
    fig = Figure(figsize=(9.0, 1.2 + 0.32 * n), layout="constrained")
    axes = fig.subplots(1, len(AGGREGATES), sharey=True)
    for ax, metric in zip(axes, AGGREGATES):
        for row, label in enumerate(labels):
            point, (lo, hi) = agg["aggregates"][label][metric]
            y = n - 1 - row
            ax.barh(y, max(hi - lo, 0.0), left=lo, height=0.6, color=style[label]["color"],
                    alpha=0.75)  # fmt: skip
            # The point as a colored dot too: a controller's interval has zero width.
            ax.plot([point, point], [y - 0.3, y + 0.3], color="k", lw=1.2)
            ax.plot(point, y, "o", ms=4.5, color=style[label]["color"], mec="k", mew=0.6)
        ax.set_title(metric, fontsize=10)
        ax.xaxis.set_major_locator(MaxNLocator(nbins=4))
        ax.tick_params(axis="x", labelsize=8)
        ax.tick_params(axis="y", length=0)
        ax.grid(axis="x", alpha=0.3)
        for side in ("top", "right", "left"):
            ax.spines[side].set_visible(False)
        ax.set_ylim(-0.6, n - 0.4)
        low, high = ax.get_xlim()
        pad = max(0.05 * (high - low), 0.02)
        ax.set_xlim(low - pad, high + pad)  # ticks of neighbouring panels keep apart
    axes[0].set_yticks(range(n), labels[::-1], fontsize=9)
    fig.supxlabel(score_label(results), fontsize=10)
    fig.savefig(path, dpi=120)


def plot_profile(results: Results, agg: dict[str, Any], path: Path, reps: int, seed: int):
    """`performance_profile.png`: rliable's performance profile of every algorithm's
    (run, task) scores with 95 % bootstrap bands."""
    from matplotlib.figure import Figure
    from rliable import library as rly

    labels = list(results.groups)
    style = styles(labels)
    scores = agg["scores"]
    top = max(2.0, float(np.nanmax([x.max() for x in scores.values()])))
    taus = np.linspace(0.0, top, 101)
    with global_numpy_seed(seed):
        profiles, cis = rly.create_performance_profile(scores, taus, reps=min(reps, 2000))
    fig = Figure(figsize=(7.5, 4.0), layout="constrained")
    ax = fig.subplots()
    for label in labels:
        ax.plot(taus, profiles[label], lw=1.8, label=label, **style[label])
        lower, upper = cis[label]
        ax.fill_between(taus, lower, upper, color=style[label]["color"], alpha=0.1, lw=0)
    ax.axvline(1.0, color="0.5", lw=0.8, ls="--")
    ax.set_xlim(0.0, top)
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel(score_label(results) + r", threshold $\tau$")
    ax.set_ylabel(r"Fraction of (run, task) with score $> \tau$")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False)
    fig.savefig(path, dpi=120)


def plot(results: Results, agg: dict[str, Any], out: Path, reps: int, seed: int) -> list[str]:
    """Both plots into `out` (matplotlib figures without pyplot: no backend is switched);
    returns their file names."""
    plot_aggregates(results, agg, out / "aggregate.png")
    plot_profile(results, agg, out / "performance_profile.png", reps, seed)
    return ["aggregate.png", "performance_profile.png"]
