"""Matplotlib rendering of a platoon: the vehicles on a road strip and their state traces.

Positions are synchronization coordinates (SPEC section 1): vehicle ``i`` is drawn at
``p_i - i * gap`` so that a synchronized platoon shows evenly spaced cars.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import matplotlib
import matplotlib.patches
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

if TYPE_CHECKING:
    from platoon_env.env import PlatoonParallelEnv

GAP = 2.0  # drawn inter-vehicle gap [m]


class PlatoonRenderer:
    """Draws one platoon; keeps the history of the current episode for the traces."""

    def __init__(self, render_mode: str, width: int = 640, height: int = 480):
        self.render_mode = render_mode
        self.size = (width, height)
        self._make_figure()
        self.times: list[float] = []
        self.positions: list[np.ndarray] = []
        self.velocities: list[np.ndarray] = []

    def _make_figure(self) -> None:
        width, height = self.size
        dpi = 80
        if self.render_mode == "human" and _interactive_backend():
            import matplotlib.pyplot as plt

            self.figure = plt.figure(figsize=(width / dpi, height / dpi), dpi=dpi)
            self._pyplot = True
        else:
            # Off-screen: an Agg canvas of our own, no pyplot global state.
            self.figure = Figure(figsize=(width / dpi, height / dpi), dpi=dpi)
            FigureCanvasAgg(self.figure)
            self._pyplot = False
        self.road, self.traces = self.figure.subplots(2, 1, height_ratios=(1, 2))

    def __getstate__(self) -> dict:
        """The episode's history without the figure (a copied env draws the same frames)."""
        skip = ("figure", "road", "traces", "_pyplot")
        return {k: v for k, v in self.__dict__.items() if k not in skip}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._make_figure()

    def reset(self, env: PlatoonParallelEnv) -> None:
        self.times.clear()
        self.positions.clear()
        self.velocities.clear()
        self.record(env)

    def record(self, env: PlatoonParallelEnv) -> None:
        x = env.vehicle_states()
        self.times.append(env.time)
        self.positions.append(x[:, 0].copy())
        self.velocities.append(x[:, 1].copy())

    def render(self, env: PlatoonParallelEnv) -> np.ndarray | None:
        self._draw(env)
        canvas = self.figure.canvas
        canvas.draw()
        if self.render_mode == "rgb_array":
            return np.asarray(canvas.buffer_rgba())[..., :3].copy()
        if self._pyplot:
            import matplotlib.pyplot as plt

            plt.pause(1.0 / env.metadata["render_fps"])
        return None

    def _draw(self, env: PlatoonParallelEnv) -> None:
        positions = np.array(self.positions)
        n_vehicles = positions.shape[1]
        colors = ["black"] + [
            matplotlib.colormaps["viridis"](k / max(n_vehicles - 1, 1))
            for k in range(n_vehicles - 1)
        ]
        road, traces = self.road, self.traces
        _remove_drawn(road)
        drawn = positions[-1] - GAP * np.arange(n_vehicles)
        finite = np.isfinite(drawn)
        center = float(np.nanmean(drawn[finite])) if finite.any() else 0.0
        span = max(
            GAP * n_vehicles, float(np.ptp(drawn[finite])) + 2 * GAP if finite.any() else 1.0
        )
        road.set_xlim(center - 0.6 * span, center + 0.6 * span)
        road.set_ylim(-1.0, 1.0)
        road.axhspan(-0.6, 0.6, color="0.85")
        road.axhline(0.0, color="white", linestyle=(0, (4, 4)), linewidth=1.5)
        for k in range(n_vehicles):
            if not finite[k]:
                continue
            road.add_patch(
                matplotlib.patches.FancyBboxPatch(
                    (drawn[k] - 0.4, -0.25), 0.8, 0.5, boxstyle="round,pad=0.05", color=colors[k]
                )
            )
            road.text(drawn[k], 0.7, "L" if k == 0 else str(k), ha="center", fontsize=9)
        road.set_yticks([])
        road.set_xlabel("p_i - i * gap [m]")
        road.set_title(f"{env.scenario.name}  t = {env.time:6.2f} s")
        _remove_drawn(traces)
        t = np.array(self.times)
        for k in range(n_vehicles):
            traces.plot(
                t,
                positions[:, k],
                color=colors[k],
                linewidth=2.5 if k == 0 else 1.2,
                label="leader" if k == 0 else None,
            )
        traces.relim()  # autoscale to this frame's lines only, as after ax.clear()
        traces.set_xlabel("t [s]")
        traces.set_ylabel("position p_i [m]")
        traces.set_xlim(0.0, max(env.max_cycles * env.config.decision_period, t[-1]))
        traces.legend(loc="upper right", fontsize=8)
        traces.grid(alpha=0.3)
        self.figure.tight_layout()

    def close(self) -> None:
        if self._pyplot:
            import matplotlib.pyplot as plt

            plt.close(self.figure)


def _remove_drawn(ax) -> None:
    """Remove what the last frame drew on ``ax``: as ``ax.clear()`` for :meth:`_draw`, which sets
    everything else again, but keeps the axes' ticks (rebuilding them was a quarter of a frame)."""
    for artist in [*ax.lines, *ax.patches, *ax.texts, *ax.collections]:
        artist.remove()
    if ax.legend_ is not None:
        ax.legend_.remove()


def _interactive_backend() -> bool:
    backend = matplotlib.get_backend().lower()
    return (
        backend not in {"agg", "pdf", "ps", "svg", "cairo", "template", "pgf"}
        and "inline" not in backend
    )
