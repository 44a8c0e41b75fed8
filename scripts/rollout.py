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

``--video PATH`` also writes an animation of the rollout from the env's ``rgb_array`` frames
(640x480): an MP4 when ``PATH`` ends in ``.mp4`` (needs the ``video`` extra, ``pip install -e
".[video]"``: imageio and imageio-ffmpeg), a GIF when it ends in ``.gif`` (Pillow only).
``--video .mp4`` or ``--video .gif`` names it as the plot, in ``--output-dir``::

    python scripts/rollout.py --video .mp4                    # outputs/rollout_paper_mrac_seed0.mp4
    python scripts/rollout.py --video paper.gif --video-fps 10

A frame is drawn every ``--video-stride`` control periods (default: real time at
``--video-fps``, 25: every 4th period of 0.01 s, 1001 frames for the 40 s episode), the last
period always. Drawing does not change the rollout: the metrics are those without ``--video``
(the JSON's ``wall_seconds`` leaves the drawing out; its ``video`` entry has the frame count
and the seconds spent on frames). A progress bar goes to stderr.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import cli
import matplotlib.pyplot as plt
import numpy as np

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
    video: Path | None = None
    """Write an animation of the rollout: PATH.mp4 (the `video` extra) or PATH.gif; `.mp4` or
    `.gif` alone: rollout_<scenario>_<policy>_seed<seed> in --output-dir."""
    video_fps: float = 25.0
    """Frames per second of the animation (at most 50 for a GIF)."""
    video_stride: int | None = None
    """Draw a frame every this many control periods (default: real time at --video-fps)."""
    trust_checkpoint: bool = False
    """Load an SB3-native or RLlib checkpoint (their pickles run code: only files you trust)."""


VIDEO_SUFFIXES = (".mp4", ".gif")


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


def video_settings(args: Args, stem: str, control_period: float) -> tuple[Path, int]:
    """The video's path and frame stride, checked before the rollout.

    Raises
    ------
    SystemExit
        With a one-line message: a suffix other than ``.mp4``/``.gif``, a bad frame rate or
        stride, or an MP4 without imageio-ffmpeg installed.
    """
    path = args.video
    if str(path).lower() in VIDEO_SUFFIXES:
        path = args.output_dir / f"{stem}{str(path).lower()}"
    suffix = path.suffix.lower()
    if suffix not in VIDEO_SUFFIXES:
        raise SystemExit(f"error: --video {args.video} must end in .mp4 or .gif")
    if not (math.isfinite(args.video_fps) and args.video_fps > 0):
        raise SystemExit(f"error: --video-fps must be positive, got {args.video_fps}")
    if suffix == ".gif" and args.video_fps > 50:
        raise SystemExit(
            "error: a GIF plays at most 50 frames per second (delays are in 1/100 s and viewers "
            f"slow shorter ones down): use --video-fps 50 or less, got {args.video_fps}"
        )
    if args.video_stride is not None and args.video_stride < 1:
        raise SystemExit(f"error: --video-stride must be at least 1, got {args.video_stride}")
    if suffix == ".mp4":
        try:
            import imageio.v2  # noqa: F401
            import imageio_ffmpeg

            imageio_ffmpeg.get_ffmpeg_exe()
        except (ImportError, RuntimeError):
            raise SystemExit(
                f"error: --video {path} needs imageio and imageio-ffmpeg: "
                'pip install -e ".[video]" (or write a .gif, which needs neither)'
            ) from None
    stride = args.video_stride or max(1, round(1.0 / (args.video_fps * control_period)))
    return path, stride


class GifWriter:
    """A GIF written frame by frame with Pillow (no frame is kept in memory), looping forever.

    Each frame has its own 256-color palette (median cut: the plot's colors come out almost
    exactly); frame delays are whole 1/100 s, rounded so that the total time stays right.
    """

    def __init__(self, path: Path, fps: float):
        self._file = open(path, "wb")
        self._fps = fps
        self._count = 0

    def append_data(self, frame: np.ndarray) -> None:
        from PIL import GifImagePlugin, Image

        image = Image.fromarray(frame).quantize(256)
        k = self._count
        centiseconds = round(100 * (k + 1) / self._fps) - round(100 * k / self._fps)
        params = {"duration": 10 * centiseconds}  # ms, a whole number of 1/100 s
        if k == 0:
            header, _ = GifImagePlugin.getheader(image, info={"loop": 0})
            self._file.write(b"".join(header))
        else:
            params["include_color_table"] = True
        self._file.write(b"".join(GifImagePlugin.getdata(image, **params)))
        self._count += 1

    def close(self) -> None:
        if not self._file.closed:
            self._file.write(b";")  # GIF trailer
            self._file.close()


def open_video(path: Path, fps: float):
    """A writer with ``append_data(frame)`` and ``close()``: imageio's FFMPEG for ``.mp4``
    (H.264, yuv420p), :class:`GifWriter` for ``.gif``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".gif":
        return GifWriter(path, fps)
    import imageio.v2 as imageio

    return imageio.get_writer(
        path,
        format="FFMPEG",
        mode="I",
        fps=fps,
        codec="libx264",
        pixelformat="yuv420p",
        quality=6,
        macro_block_size=16,
        ffmpeg_log_level="error",
    )


class FrameRecorder:
    """The env, drawing a frame after reset and every ``stride``-th step (and the last).

    Everything but ``reset`` and ``step`` goes to the env unchanged; frames are drawn after
    the env has stepped, so the episode is the one without recording.

    Parameters
    ----------
    env : PlatoonParallelEnv
        Made with ``render_mode="rgb_array"``.
    stride : int
        Control periods between frames.
    on_frame : callable
        Called with each frame, an RGB uint8 array (H, W, 3).
    """

    def __init__(self, env: Any, stride: int, on_frame: Callable[[np.ndarray], None]):
        self.env, self.stride, self.on_frame = env, stride, on_frame
        self.steps = 0
        self.frames = 0
        self.seconds = 0.0  # drawing and writing frames

    def __getattr__(self, name: str) -> Any:
        return getattr(self.env, name)

    def _frame(self) -> None:
        t0 = time.perf_counter()
        self.on_frame(self.env.render())
        self.frames += 1
        self.seconds += time.perf_counter() - t0

    def reset(self, *args: Any, **kwargs: Any):
        out = self.env.reset(*args, **kwargs)
        self.steps = 0
        self._frame()
        return out

    def step(self, actions: dict[str, Any]):
        out = self.env.step(actions)
        self.steps += 1
        if self.steps % self.stride == 0 or not self.env.agents:
            self._frame()
        return out


def record_with_video(env: Any, policy: Any, args: Args, path: Path, stride: int):
    """:func:`record_episode` with the frames written to ``path``; returns the trajectory and
    the :class:`FrameRecorder` (frame count, seconds spent on frames)."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeRemainingColumn

    t0 = time.perf_counter()
    writer = open_video(path, args.video_fps)
    opening = time.perf_counter() - t0
    columns = (f"writing {path.name}", BarColumn(), MofNCompleteColumn(), TimeRemainingColumn())
    try:
        with Progress(*columns, console=Console(stderr=True), transient=True) as progress:
            task = progress.add_task("periods", total=env.max_cycles)

            def write(frame: np.ndarray) -> None:
                writer.append_data(frame)
                progress.update(task, completed=recorder.steps)

            recorder = FrameRecorder(env, stride, write)
            trajectory = record_episode(recorder, policy, seed=args.seed)
    finally:
        t0 = time.perf_counter()
        writer.close()
    recorder.seconds += opening + time.perf_counter() - t0
    return trajectory, recorder


def run(args: Args) -> dict[str, Any]:
    overrides = parse_overrides(args.env)
    if args.horizon is not None:
        overrides["horizon"] = args.horizon
    render_mode = "rgb_array" if args.video is not None else None
    env = platoon_v0.parallel_env(scenario=args.scenario, render_mode=render_mode, **overrides)
    stem = f"rollout_{args.scenario}_{args.policy}_seed{args.seed}".replace("/", "_")
    if args.video is not None:  # checked before the rollout
        video_path, stride = video_settings(args, stem, env.config.control_period)
    policy_kwargs = {**parse_overrides(args.policy_kwargs), **cli.trust(args.policy, args)}
    policy = make_policy(args.policy, seed=args.seed, **policy_kwargs)
    t0 = time.perf_counter()
    video = None
    if args.video is None:
        trajectory = record_episode(env, policy, seed=args.seed)
    else:
        trajectory, recorder = record_with_video(env, policy, args, video_path, stride)
        fps = args.video_fps
        video = {
            "path": str(video_path),
            "frames": recorder.frames,
            "fps": fps,
            "stride": stride,
            "speed": stride * env.config.control_period * fps,  # x real time
            "seconds": recorder.seconds,
        }
    # The rollout's wall time, without the time spent drawing and writing frames.
    seconds = time.perf_counter() - t0 - (video["seconds"] if video else 0.0)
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
    if video is not None:
        print(
            f"wrote {video['path']}: {video['frames']} frames at {video['fps']:g} fps, every "
            f"{stride} periods ({video['speed']:.3g}x real time; {video['seconds']:.1f} s)"
        )
    args.output_dir.mkdir(parents=True, exist_ok=True)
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
    if video is not None:
        result["video"] = video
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
    cli.run(run, Args)
