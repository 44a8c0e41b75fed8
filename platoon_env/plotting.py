"""Figures of a recorded rollout: the quick-start plot and the two views of the coordinates.

[`plot_rollout`][platoon_env.plotting.plot_rollout] is what `python scripts/rollout.py` writes:
positions, velocities, tracking errors and inputs on a split time axis (the transient wide on
the left, the rest of the episode compressed on the right), the communication graph, and the
tracking IAE and settling time of every follower.
[`plot_coordinates`][platoon_env.plotting.plot_coordinates] draws the same positions in the
synchronization coordinates of the model and in the spacing view of a CACC platoon
(`p_i - i d`), side by side. Both draw on their own figure (no pyplot state).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from platoon_env.graph import CommunicationGraph
from platoon_env.metrics import RolloutMetrics, error_norm
from platoon_env.recording import Trajectory
from platoon_env.rendering import GAP, LEADER_STYLE, follower_styles

SPLIT_FRACTION = 0.6
"""The time axis is split only where the transient ends before this share of the episode."""


def transient_end(time: np.ndarray, settling_time: np.ndarray) -> float:
    """Where the split time axis breaks: a little after the last follower settles.

    `1.25 *` the largest finite settling time, rounded up to a whole second (at least 1 s),
    or the end of `time` when a follower never settles (or the run diverged).
    """
    end = float(time[-1])
    settling = np.asarray(settling_time, dtype=float)
    if settling.size == 0 or not np.isfinite(settling).all():
        return end
    return min(end, max(1.0, math.ceil(1.25 * float(settling.max()))))


def draw_graph(ax: Axes, graph: CommunicationGraph) -> None:
    """The communication graph: the leader `L` and followers on a line, an arrow per link.

    Links between neighbours in index order are straight; the others arc (above when the
    sender has the lower index). Solid: the link carries the sender's input `u_j` (or `r`,
    from the leader); dashed: it does not (the receiver estimates it).
    """
    n = graph.n_followers
    colors = [LEADER_STYLE["color"], *(s["color"] for s in follower_styles(n))]
    x = np.arange(n + 1, dtype=float)
    for sender, receiver, _ in graph.edges():
        communicated = sender == 0 or bool(graph.communicated[receiver, sender])
        distance = receiver - sender
        rad = 0.0 if abs(distance) == 1 else -0.5 * np.sign(distance)
        ax.annotate(
            "",
            xy=(x[receiver], 0.0),
            xytext=(x[sender], 0.0),
            arrowprops={
                "arrowstyle": "-|>",
                "color": "0.3",
                "linewidth": 1.0,
                "linestyle": "-" if communicated else "--",
                "shrinkA": 7,
                "shrinkB": 7,
                "connectionstyle": f"arc3,rad={rad}",
            },
        )
    ax.scatter(x, np.zeros_like(x), s=150, c=colors, zorder=3)
    for k in range(n + 1):
        ax.text(x[k], 0.0, "L" if k == 0 else str(k), ha="center", va="center", fontsize=7,
                color="white", zorder=4)  # fmt: skip
    span = max(n, 1)
    ax.set_xlim(-0.6, n + 0.6)
    ax.set_ylim(-0.35 * span, 0.35 * span)
    ax.set_aspect("equal")
    ax.axis("off")
    links = graph.adjacency[1:, 1:] > 0
    estimated = (links & ~graph.communicated[1:, 1:]).any()
    legend = "dashed: input not sent, estimated" if estimated else "inputs communicated"
    ax.set_title(f"communication graph ({graph.name or 'custom'}; {legend})", fontsize=8)


def _summary(ax: Axes, metrics: RolloutMetrics, diverged_at: float | None) -> None:
    """Tracking IAE and settling time per follower (and their mean and worst) as a table."""
    iae = np.asarray(metrics.tracking_iae, dtype=float)
    settle = np.asarray(metrics.settling_time, dtype=float)
    n = iae.size
    styles = follower_styles(n)

    def when(t: float) -> str:
        return f"{t:.2f} s" if np.isfinite(t) else "never"

    rows = [[str(i + 1), f"{iae[i]:.3g}", when(settle[i])] for i in range(n)] if n <= 8 else []
    rows += [
        ["mean", f"{iae.mean():.3g}", when(settle.mean())],
        ["worst", f"{iae.max():.3g}", when(settle.max())],
    ]
    ax.axis("off")
    table = ax.table(
        cellText=rows,
        colLabels=["follower", "tracking IAE", "settles at"],
        loc="upper center",
        cellLoc="center",
    )
    table.auto_set_font_size(False)
    table.set_fontsize(8)
    table.scale(1.0, 1.25)
    for i in range(len(rows) - 2):
        table[i + 1, 0].set_text_props(color=styles[i]["color"], fontweight="bold")
    note = (
        "tracking IAE: integral of |x_i - x_0| over the episode [m s]\n"
        "settles at: from then on |x_i - x_0| stays within 2 % of its peak"
    )
    if diverged_at is not None:
        note = f"DIVERGED at t = {diverged_at:.2f} s\n" + note
    ax.set_title("summary", fontsize=9)
    ax.text(0.5, 0.02, note, ha="center", va="bottom", fontsize=7, transform=ax.transAxes)


def plot_rollout(
    trajectory: Trajectory, metrics: RolloutMetrics, title: str, path: Path | str
) -> Path:
    """The quick-start plot of one recorded episode (platoon 0 of `trajectory`), as a PNG.

    Rows: positions (synchronization coordinates, the leader dashed), velocities, tracking
    errors `|x_i - x_0|` (log scale) and applied inputs; the time axis is split at
    [`transient_end`][platoon_env.plotting.transient_end] when the transient is short (left:
    the transient; right, compressed: the rest of the episode). Beside them the communication
    graph ([`draw_graph`][platoon_env.plotting.draw_graph]) and a table of each follower's
    tracking IAE and settling time (from `metrics`).

    Returns
    -------
    Path
        Where the PNG was written.
    """
    t = trajectory.time
    x = trajectory.states[0]
    n = x.shape[1] - 1
    styles = follower_styles(n)
    split = transient_end(t, metrics.settling_time)
    halves = [(0.0, split), (split, float(t[-1]))] if split < SPLIT_FRACTION * t[-1] else []
    columns = len(halves) or 1
    fig = Figure(figsize=(13, 9))
    FigureCanvasAgg(fig)
    grid = fig.add_gridspec(
        4,
        columns + 1,
        width_ratios=[3, 1, 1.6] if columns == 2 else [4, 1.6],
        hspace=0.12,
        wspace=0.06,
        left=0.06,
        right=0.98,
        top=0.93,
        bottom=0.07,
    )
    err = error_norm(trajectory.tracking_error[0])
    u = trajectory.inputs[0]
    series = [
        ("position p_i [m]", x[:, :, 0], "linear"),
        ("velocity v_i [m/s]", x[:, :, 1], "linear"),
        ("|x_i - x_0|", np.maximum(err, 1e-12), "log"),
        ("applied input u_i", u, "linear"),
    ]
    for row, (label, values, scale) in enumerate(series):
        first = None
        for col in range(columns):
            ax = fig.add_subplot(grid[row, col], sharey=first)
            first = first or ax
            leader = values.shape[1] == n + 1
            times = t if values.shape[0] == t.size else t[:-1]
            for i in range(n):
                y = values[:, i + 1] if leader else values[:, i]
                if row == 3:
                    ax.step(times, y, where="post", linewidth=0.9, **styles[i])
                else:
                    ax.plot(times, y, linewidth=1.1, label=f"follower {i + 1}", **styles[i])
            if leader:
                ax.plot(t, values[:, 0], label="leader", **LEADER_STYLE)
            ax.set_yscale(scale)
            ax.grid(alpha=0.3)
            if halves:
                ax.set_xlim(*halves[col])
                if col == 1:  # no tick at the break: the left half's last one is there
                    lo, hi = halves[1]
                    ax.set_xticks([x for x in ax.get_xticks() if lo < x <= hi])
            else:
                ax.set_xlim(0.0, float(t[-1]))
            if col == 0:
                ax.set_ylabel(label, fontsize=9)
            else:
                ax.tick_params(labelleft=False)
                ax.spines["left"].set_linestyle((0, (2, 2)))  # the break
            if row < 3:
                ax.tick_params(labelbottom=False)
            else:
                ax.set_xlabel(
                    "time [s]" if col == 0 else "time [s] (rest of the episode, compressed)",
                    fontsize=9,
                )
            if row == 0 and col == 0:
                ax.legend(fontsize=7, ncol=2 if n <= 12 else 4, loc="best")
                if halves:
                    ax.set_title(f"transient: 0 to {split:g} s", fontsize=9)
            if row == 0 and col == 1:
                ax.set_title(f"{split:g} to {t[-1]:g} s", fontsize=9)
    draw_graph(fig.add_subplot(grid[0:2, columns]), trajectory.graphs[0])
    diverged = float(trajectory.end_time[0]) if trajectory.diverged[0] else None
    _summary(fig.add_subplot(grid[2:4, columns]), metrics, diverged)
    fig.suptitle(title + "  (positions in synchronization coordinates)", fontsize=11)
    path = Path(path)
    fig.savefig(path, dpi=100)
    return path


def plot_coordinates(trajectory: Trajectory, path: Path | str, gap: float = GAP) -> Path:
    """The same positions in synchronization coordinates and in the CACC spacing view.

    Left: `p_i(t)` as the env and the controllers see them: every follower converges onto the
    leader's position `p_0(t)`. Right: `p_i(t) - i gap`, the picture a CACC reader expects,
    each vehicle settling `gap` behind its predecessor. Over the transient
    ([`transient_end`][platoon_env.plotting.transient_end], with the 2 % settling times of the
    positions).

    Returns
    -------
    Path
        Where the PNG was written.
    """
    t = trajectory.time
    p = trajectory.states[0, :, :, 0]
    n = p.shape[1] - 1
    tracking = np.abs(p[:, 1:] - p[:, :1])
    peak = tracking.max(axis=0)
    outside = tracking > 0.02 * peak
    last = np.where(outside.any(axis=0), t.size - 1 - np.argmax(outside[::-1], axis=0), 0)
    end = transient_end(t, t[np.minimum(last + 1, t.size - 1)])
    shown = t <= end
    styles = [LEADER_STYLE, *follower_styles(n)]
    fig = Figure(figsize=(11, 4.2))
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, 2)
    offsets = gap * np.arange(n + 1)
    titles = (
        "synchronization coordinates: p_i(t)\n(the env's states: every vehicle converges onto "
        "the leader)",
        f"spacing view: p_i(t) - i d, d = {gap:g} m\n(the same run: each vehicle settles d "
        "behind its predecessor)",
    )
    for ax, shift, heading in zip(axes, (0.0, 1.0), titles):
        for k in range(n + 1):
            ax.plot(
                t[shown],
                p[shown, k] - shift * offsets[k],
                label="leader" if k == 0 else f"follower {k}",
                **({"linewidth": 1.2} if k else {}),
                **styles[k],
            )
        ax.set_title(heading, fontsize=9)
        ax.set_xlabel("time [s]", fontsize=9)
        ax.set_xlim(0.0, float(t[shown][-1]))
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("position [m]", fontsize=9)
    axes[1].legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5), frameon=False)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=100)
    return path
