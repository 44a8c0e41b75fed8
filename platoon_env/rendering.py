"""Matplotlib rendering of a platoon: the vehicles on a road strip and their position traces.

Positions are [synchronization coordinates](../model.md#synchronization-coordinates): every
follower converges onto the leader's position, so the road strip draws vehicle `i` at
`p_i - i * GAP` and a synchronized platoon shows evenly spaced cars.

Frames are cheap because nothing is drawn twice that need not be: the axes, ticks, road and
legend of an episode are drawn once (at its first frame) into a background; each frame
restores that background and draws only what moves (cars, traces) on it, and copies the
pixels of the vehicle labels and of the clock's characters, rendered once, to their places
(text is the slowest thing Agg draws).
The axes are fixed for the episode: sized at its first frame to hold the leader's trajectory
over the whole horizon (the reference model, which the followers converge onto) and every
initial state, with a margin. If a vehicle leaves them (a diverging run) they widen once to
the divergence bound.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import matplotlib
import matplotlib.patches
import numpy as np
import scipy.linalg
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

if TYPE_CHECKING:
    from platoon_env.env import PlatoonParallelEnv

GAP = 2.0
"""Drawn inter-vehicle gap [m] of the road strip."""

LEADER_STYLE: dict[str, Any] = {"color": "black", "linestyle": "--", "linewidth": 2.0}
"""How the leader is drawn in every figure of the project."""

_LINESTYLES = ("-", "--", "-.", ":")
_DPI = 80
_ROAD_RECT = (0.05, 0.70, 0.92, 0.21)  # figure fractions: left, bottom, width, height
_TRACES_RECT = (0.08, 0.10, 0.74, 0.48)
_LABEL_ROWS = (0.62, 1.02, 1.42)  # y of the vehicle labels above the road, in rows
_CAR_WIDTH = 0.8  # [m]


def follower_styles(n: int) -> list[dict[str, Any]]:
    """Colour and line style of followers `1..n`, told apart for any `n`.

    The ten colours of matplotlib's `tab10` with solid lines, then the same colours dashed,
    dash-dotted and dotted (40 distinct styles; beyond that they repeat).

    Parameters
    ----------
    n : int
        Number of followers.

    Returns
    -------
    list of dict
        `color` and `linestyle` of each follower, keywords of `Axes.plot`.
    """
    colors = matplotlib.colormaps["tab10"].colors
    return [
        {
            "color": colors[i % len(colors)],
            "linestyle": _LINESTYLES[(i // len(colors)) % len(_LINESTYLES)],
        }
        for i in range(n)
    ]


def label_rows(x: np.ndarray, widths: np.ndarray, rows: int) -> np.ndarray:
    """Row of each label so that labels in one row do not overlap (greedy, left to right).

    Parameters
    ----------
    x : ndarray, shape (n,)
        Label centres (non-finite: not placed, row 0).
    widths : ndarray, shape (n,)
        Label widths, in the units of `x`.
    rows : int
        Rows available; where every row is taken, the row whose last label ends first.

    Returns
    -------
    ndarray of int, shape (n,)
    """
    row = np.zeros(len(x), dtype=int)
    ends = np.full(rows, -np.inf)  # right edge of the last label in each row
    finite = np.flatnonzero(np.isfinite(x))
    for k in finite[np.argsort(x[finite], kind="stable")]:
        left = x[k] - widths[k] / 2
        free = np.flatnonzero(ends <= left)
        row[k] = free[0] if free.size else int(np.argmin(ends))
        ends[row[k]] = x[k] + widths[k] / 2
    return row


def leader_trajectory(env: PlatoonParallelEnv, x0: np.ndarray, samples: int = 400) -> np.ndarray:
    """The leader's position over the episode, from its state `x0` at reset.

    The leader is the reference model `dx_0/dt = A_0 x_0 + b_0 r(t)`: it does not depend on
    the followers, so its whole trajectory is known at reset. Exact for `r` held over each of
    the `samples` intervals (sampled at their midpoints); used to size the axes only.
    """
    plant = env.plant
    horizon = env.max_cycles * env.config.decision_period
    h = horizon / samples
    augmented = np.zeros((3, 3))
    augmented[0, 1] = 1.0
    augmented[1] = (plant.a1[0], plant.a2[0], plant.b1[0])
    step = scipy.linalg.expm(augmented * h)  # [[Phi, Gamma], [0, 1]]: zero-order hold of r
    r = env.reference(h * (np.arange(samples) + 0.5))
    x = np.asarray(x0, dtype=float)
    p = np.empty(samples + 1)
    p[0] = x[0]
    for k in range(samples):
        x = step[:2, :2] @ x + step[:2, 2] * r[k]
        p[k + 1] = x[0]
    return p


@dataclass
class _Stamp:
    """The pixels of a text rendered once, to be copied where the text goes in later frames."""

    region: Any  # an Agg BufferRegion
    left: int  # the region's top-left corner from the text's anchor [px, x right, y down]
    top: int
    width: int
    height: int


@dataclass
class _Scene:
    """The artists of one episode: static ones drawn into `background`, moving ones above."""

    n_vehicles: int
    widened: bool
    cars: list[matplotlib.patches.FancyBboxPatch]
    labels: list[Any]  # matplotlib Text
    connectors: list[Line2D]
    lines: list[Line2D]
    clock: Any  # matplotlib Text, monospace
    label_widths: np.ndarray  # [m]
    background: Any = None
    label_stamps: list[_Stamp] = field(default_factory=list)
    glyph_stamps: dict[str, _Stamp] = field(default_factory=dict)  # the clock's characters
    advance: float = 0.0  # the clock font's character advance [px]

    @property
    def moving(self) -> list[Any]:
        return [*self.cars, *self.connectors, *self.labels, *self.lines, self.clock]


class PlatoonRenderer:
    """Draws one platoon; keeps the history of the current episode for the traces.

    Parameters
    ----------
    render_mode : str
        `"rgb_array"` (frames as arrays) or `"human"` (a window when the matplotlib backend is
        interactive; off-screen otherwise).
    width : int
        Frame width in pixels.
    height : int
        Frame height in pixels.
    """

    def __init__(self, render_mode: str, width: int = 640, height: int = 480):
        self.render_mode = render_mode
        self.size = (width, height)
        self.times: list[float] = []
        self.positions: list[np.ndarray] = []
        self.start: np.ndarray | None = None  # every vehicle's state at reset
        self._make_figure()

    def _make_figure(self) -> None:
        width, height = self.size
        if self.render_mode == "human" and _interactive_backend():
            import matplotlib.pyplot as plt

            self.figure = plt.figure(figsize=(width / _DPI, height / _DPI), dpi=_DPI)
            self._pyplot = True
        else:
            # Off-screen: an Agg canvas of our own, no pyplot global state.
            self.figure = Figure(figsize=(width / _DPI, height / _DPI), dpi=_DPI)
            FigureCanvasAgg(self.figure)
            self._pyplot = False
        self.road = self.figure.add_axes(_ROAD_RECT)
        self.traces = self.figure.add_axes(_TRACES_RECT)
        self._scene: _Scene | None = None

    def __getstate__(self) -> dict:
        """The episode's history without the figure (a copied env draws the same frames)."""
        skip = ("figure", "road", "traces", "_pyplot", "_scene")
        return {k: v for k, v in self.__dict__.items() if k not in skip}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._make_figure()

    def reset(self, env: PlatoonParallelEnv) -> None:
        """Start a new episode's history (and a new scene at its first frame)."""
        self.times.clear()
        self.positions.clear()
        self.start = np.array(env.vehicle_states(), dtype=float)
        self._scene = None
        self.record(env)

    def record(self, env: PlatoonParallelEnv) -> None:
        """Append the current time and positions to the history."""
        self.times.append(env.time)
        self.positions.append(env.vehicle_states()[:, 0].copy())

    def render(self, env: PlatoonParallelEnv) -> np.ndarray | None:
        """Draw the current frame: an RGB `uint8` array (H, W, 3) in `rgb_array` mode."""
        positions = np.array(self.positions)
        drawn = positions[-1] - GAP * np.arange(positions.shape[1])
        scene = self._scene
        if scene is None or scene.n_vehicles != positions.shape[1]:
            scene = self._scene = self._build(env, positions.shape[1], widened=False)
        if not scene.widened and self._outside(drawn, positions[-1]):
            scene = self._scene = self._build(env, positions.shape[1], widened=True)
        self._update(env, scene, positions, drawn)
        canvas = self.figure.canvas
        if self._pyplot:
            import matplotlib.pyplot as plt

            canvas.draw_idle()
            plt.pause(1.0 / env.metadata["render_fps"])
            return None
        canvas.restore_region(scene.background)
        for artist in [*scene.cars, *scene.connectors, *scene.lines]:
            artist.axes.draw_artist(artist)
        for label, stamp in zip(scene.labels, scene.label_stamps):
            if label.get_visible():
                self._put(stamp, self.road.transData.transform(label.get_position()))
        self._put_clock(scene)
        if self.render_mode == "rgb_array":
            return np.asarray(canvas.buffer_rgba())[..., :3].copy()
        return None

    def _outside(self, drawn: np.ndarray, positions: np.ndarray) -> bool:
        """Whether a finite state has left the episode's axes."""
        lo, hi = self.road.get_xlim()
        bottom, top = self.traces.get_ylim()
        d, p = drawn[np.isfinite(drawn)], positions[np.isfinite(positions)]
        return bool(
            ((d - _CAR_WIDTH / 2 < lo) | (d + _CAR_WIDTH / 2 > hi)).any()
            or ((p < bottom) | (p > top)).any()
        )

    def _build(self, env: PlatoonParallelEnv, n_vehicles: int, widened: bool) -> _Scene:
        """Set the episode's axes and static artists, draw them once as the background."""
        road, traces = self.road, self.traces
        road.clear()
        traces.clear()
        n = n_vehicles - 1
        horizon = env.max_cycles * env.config.decision_period
        offsets = GAP * np.arange(n_vehicles)
        if widened:
            bound = env.config.divergence_bound
            p_lo, p_hi = -bound, bound
            d_lo, d_hi = -bound - offsets[-1], bound
        else:
            start = self.start if self.start is not None else env.vehicle_states()
            leader = leader_trajectory(env, start[0])
            p0 = start[:, 0][np.isfinite(start[:, 0])]
            p_lo, p_hi = min(leader.min(), p0.min()), max(leader.max(), p0.max())
            d0 = (start[:, 0] - offsets)[np.isfinite(start[:, 0])]
            d_lo = min(leader.min() - offsets[-1], d0.min())
            d_hi = max(leader.max(), d0.max())
        margin = max(0.15 * (p_hi - p_lo), 0.5)
        traces.set_ylim(p_lo - margin, p_hi + margin)
        road.set_xlim(d_lo - GAP, d_hi + GAP)
        road.set_ylim(-0.6, 1.7)

        road.axhspan(-0.45, 0.45, color="0.85")
        road.axhline(0.0, color="white", linestyle=(0, (4, 4)), linewidth=1.5)
        road.set_yticks([])
        road.set_xlabel("p_i - i * gap [m] (gap = 2 m)", fontsize=9, labelpad=1)
        road.tick_params(labelsize=8)
        road.set_title(env.scenario.name, fontsize=10, loc="left")
        clock = road.text(1.0, 1.03, "", ha="right", va="baseline", fontsize=10,
                          family="monospace", transform=road.transAxes)  # fmt: skip

        styles = [LEADER_STYLE, *follower_styles(n)]
        colors = [s["color"] for s in styles]
        traces.set_xlim(0.0, horizon)
        traces.set_xlabel("t [s]", fontsize=9)
        traces.set_ylabel("position p_i [m]", fontsize=9)
        traces.tick_params(labelsize=8)
        traces.grid(alpha=0.3)
        handles = [
            Line2D([], [], **styles[k], **({} if k == 0 else {"linewidth": 1.4}))
            for k in range(n_vehicles)
        ]
        traces.legend(
            handles,
            ["leader", *(f"follower {k}" for k in range(1, n_vehicles))],
            loc="upper left",
            bbox_to_anchor=(1.01, 1.0),
            fontsize=7,
            ncol=1 if n_vehicles <= 13 else 2,
            frameon=False,
            borderaxespad=0.0,
        )

        texts = ["L", *(str(k) for k in range(1, n_vehicles))]
        cars = [
            matplotlib.patches.FancyBboxPatch(
                (0.0, -0.25),
                _CAR_WIDTH,
                0.5,
                boxstyle="round,pad=0.05",
                color=colors[k],
                zorder=2.5,  # above the lane markings
            )
            for k in range(n_vehicles)
        ]
        for car in cars:
            road.add_patch(car)
        labels = [
            road.text(0.0, _LABEL_ROWS[0], t, ha="center", va="bottom", fontsize=9) for t in texts
        ]
        connectors = [road.plot([], [], color="0.4", linewidth=0.6)[0] for _ in texts]
        lines = [
            traces.plot([], [], **styles[k], **({} if k == 0 else {"linewidth": 1.2}))[0]
            for k in range(n_vehicles)
        ]
        # Label widths in metres: about 0.6 em per character plus a little space.
        axes_px = _ROAD_RECT[2] * self.size[0]
        metres_per_px = np.diff(road.get_xlim())[0] / axes_px
        char_px = 0.6 * 9 * _DPI / 72
        widths = np.array([(len(t) * char_px + 4.0) * metres_per_px for t in texts])
        scene = _Scene(n_vehicles, widened, cars, labels, connectors, lines, clock, widths)
        if not self._pyplot:  # blit: static parts once, the moving ones drawn per frame
            for artist in scene.moving:
                artist.set_animated(True)
            self.figure.canvas.draw()
            scene.background = self.figure.canvas.copy_from_bbox(self.figure.bbox)
            self._make_stamps(scene, (float(np.mean(road.get_xlim())), _LABEL_ROWS[0]))
        return scene

    def _stamp(self, text: Any, background: Any, pad: int) -> _Stamp:
        """Render `text` once where it is, keep its pixels, and erase it again."""
        canvas = self.figure.canvas
        text.axes.draw_artist(text)
        box = text.get_window_extent(canvas.get_renderer()).padded(pad)
        region = canvas.copy_from_bbox(box)
        canvas.restore_region(background)
        x1, y1, x2, y2 = region.get_extents()  # pixels from the top-left corner
        anchor_x, anchor_y = text.get_transform().transform(text.get_position())
        height = canvas.get_width_height()[1]
        return _Stamp(region, round(x1 - anchor_x), round(y1 - (height - anchor_y)),
                      x2 - x1, y2 - y1)  # fmt: skip

    def _make_stamps(self, scene: _Scene, place: tuple[float, float]) -> None:
        """The label and clock stamps, rendered on the road's empty strip above the lane."""
        for label in scene.labels:
            label.set_position(place)
            scene.label_stamps.append(self._stamp(label, scene.background, pad=1))
        clock = scene.clock
        for glyph in "0123456789.-t=s":
            clock.set_text(glyph)
            scene.glyph_stamps[glyph] = self._stamp(clock, scene.background, pad=0)
        renderer = self.figure.canvas.get_renderer()
        clock.set_text("0" * 10)
        ten = clock.get_window_extent(renderer).width
        clock.set_text("0")
        scene.advance = (ten - clock.get_window_extent(renderer).width) / 9

    def _put(self, stamp: _Stamp, anchor: np.ndarray) -> None:
        """Copy a stamp so that its text's anchor is at `anchor` (display pixels)."""
        width, height = self.figure.canvas.get_width_height()
        x = min(max(round(anchor[0]) + stamp.left, 0), width - stamp.width)
        y = min(max(round(height - anchor[1]) + stamp.top, 0), height - stamp.height)
        self.figure.canvas.restore_region(stamp.region, xy=(x, y))

    def _put_clock(self, scene: _Scene) -> None:
        """The clock's text, right-aligned, one character stamp at a time (monospace)."""
        text = scene.clock.get_text()
        right, baseline = scene.clock.get_transform().transform(scene.clock.get_position())
        for k, glyph in enumerate(text):
            if glyph in scene.glyph_stamps:
                x = right - (len(text) - 1 - k) * scene.advance  # its right edge
                self._put(scene.glyph_stamps[glyph], np.array([x, baseline]))

    def _update(
        self, env: PlatoonParallelEnv, scene: _Scene, positions: np.ndarray, drawn: np.ndarray
    ) -> None:
        """Move the cars, labels and traces to the current frame."""
        finite = np.isfinite(drawn)
        rows = label_rows(np.where(finite, drawn, np.nan), scene.label_widths, len(_LABEL_ROWS))
        for k in range(scene.n_vehicles):
            visible = bool(finite[k])
            for artist in (scene.cars[k], scene.labels[k], scene.connectors[k]):
                artist.set_visible(visible)
            if not visible:
                continue
            scene.cars[k].set_x(drawn[k] - _CAR_WIDTH / 2)
            y = _LABEL_ROWS[rows[k]]
            scene.labels[k].set_position((drawn[k], y))
            scene.connectors[k].set_data([drawn[k], drawn[k]], [0.3, y])
            scene.connectors[k].set_visible(rows[k] > 0)
        t = np.array(self.times)
        traced = np.where(np.isfinite(positions), positions, np.nan)
        for k, line in enumerate(scene.lines):
            line.set_data(t, traced[:, k])
        scene.clock.set_text(f"t = {env.time:.2f} s")

    def close(self) -> None:
        """Close the window of `human` mode (nothing to do off-screen)."""
        if self._pyplot:
            import matplotlib.pyplot as plt

            plt.close(self.figure)


def _interactive_backend() -> bool:
    backend = matplotlib.get_backend().lower()
    return (
        backend not in {"agg", "pdf", "ps", "svg", "cairo", "template", "pgf"}
        and "inline" not in backend
    )
