"""Run one episode of a scenario (or a benchmark task) with a named policy: metrics, plot, JSON.

With no arguments: the `paper` scenario with the MRAC baseline (`make_policy("mrac")`):

    python scripts/rollout.py
    python scripts/rollout.py --scenario paper-estimation --policy oracle
    python scripts/rollout.py --scenario random-24            # a PlatoonSuite-v1 task
    python scripts/rollout.py --scenario random --seed 3 --env control_period=0.005 u_max=100
    python scripts/rollout.py --policy mrac --policy-kwargs gamma=0.3 normalized=true
    python scripts/rollout.py --horizon 10 --video .gif       # an animation beside the plot

`--scenario` takes a named scenario or a task of the benchmark suite (`random-24`, or
`PlatoonSuite-v1/<task>` for a task named like a scenario), which brings the suite's settings
and its observation layout (`platoon_env.suite.env_kwargs_for`); the first line printed says
which observation size the run uses. `--policy` takes any registered name
(`baselines.available_policies()`): the controllers and the shipped agents. `--env` takes
`key=value` overrides of the scenario or of `EnvConfig` (values parsed as JSON when they can
be: numbers, `true`, lists, objects; otherwise kept as strings).

Outputs go to `--output-dir`, named by everything that changes them
(`platoon_env.outputs.output_stem`): `rollout_<scenario>_<policy>_seed<seed>` and every setting
not at its default, e.g. `rollout_paper_mrac_seed0_horizon=10.0.json` and `.png`. A file that
exists already is refused, before the rollout, unless `--overwrite`.

`--video PATH` also writes an animation of the rollout from the env's `rgb_array` frames
(640x480): a GIF when `PATH` ends in `.gif` (Pillow only), an MP4 when it ends in `.mp4`
(the `video` extra, `pip install -e ".[video]"`: imageio and imageio-ffmpeg). `--video .gif`
or `--video .mp4` names it as the plot (with `--video-fps` and `--video-stride` when set).
A frame is drawn every `--video-stride` control periods (default: real time at `--video-fps`,
25: every 4th period of 0.01 s), the last period always. Drawing does not change the rollout:
the metrics are those without `--video` (the JSON's `wall_seconds` leaves the drawing out; its
`video` entry has the frame count, the clip length and the seconds spent on frames). A
progress bar goes to stderr. `scripts/bench_video.py` times the writing.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import matplotlib

matplotlib.use("Agg")
import cli
import numpy as np
import tyro

from baselines import available_policies, make_policy
from platoon_env import SCENARIOS, platoon_v0
from platoon_env.metrics import compute_metrics, format_table
from platoon_env.outputs import check_new, output_stem
from platoon_env.plotting import plot_rollout
from platoon_env.recording import Trajectory, record_episode
from platoon_env.suite import DEFAULT_SUITE, env_kwargs_for, get_suite
from platoon_env.video import VIDEO_SUFFIXES, FrameRecorder, open_video

_SUITE = get_suite(DEFAULT_SUITE)
_OWN_TASKS = [name for name in _SUITE.task_names if name not in SCENARIOS]
SCENARIO_HELP = (
    f"A named scenario: {', '.join(sorted(SCENARIOS))}. Or a task of {DEFAULT_SUITE}, with its "
    f"settings and observation layout ({_SUITE.observation_slots} neighbour slots): "
    f"{', '.join(_OWN_TASKS)}, or {DEFAULT_SUITE}/TASK for any of its tasks "
    f"({', '.join(_SUITE.task_names)})."
)
_POLICIES = [name for name in available_policies() if not name.endswith("...")]
_PREFIXES = [name.removesuffix("...") for name in available_policies() if name.endswith("...")]
POLICY_HELP = (
    f"A registered policy: {', '.join(_POLICIES)}; or a saved run: "
    f"{', '.join(f'{prefix}PATH' for prefix in _PREFIXES)}."
)
DEFAULT_FPS = 25.0


@dataclass
class Args:
    """Run one episode with a named policy: metrics table, plot and JSON in --output-dir."""

    scenario: Annotated[str, tyro.conf.arg(help=SCENARIO_HELP)] = "paper"
    policy: Annotated[str, tyro.conf.arg(help=POLICY_HELP)] = "mrac"
    seed: int = 0
    """Seed of the env reset and of the policy (>= 0)."""
    horizon: float | None = None
    """Episode length [s] (default: the scenario's or task's, 40 s)."""
    output_dir: Path = Path("outputs")
    """Directory for the plot and the metrics JSON (and the video, by default)."""
    overwrite: bool = False
    """Replace outputs that exist (otherwise the run is refused before it starts)."""
    env: tuple[str, ...] = ()
    """Env/scenario overrides as key=value (JSON values), e.g. control_period=0.005."""
    policy_kwargs: tuple[str, ...] = ()
    """Policy factory arguments as key=value (JSON values), e.g. gamma=0.3."""
    plot: bool = True
    """Write the PNG."""
    video: Path | None = None
    """Write an animation: PATH.gif (Pillow only) or PATH.mp4 (the `video` extra); `.gif` or
    `.mp4` alone: named as the plot, in --output-dir."""
    video_fps: float = DEFAULT_FPS
    """Frames per second of the animation (at most 50 for a GIF)."""
    video_stride: int | None = None
    """Draw a frame every this many control periods (default: real time at --video-fps)."""
    trust_checkpoint: bool = False
    """Load an SB3-native or RLlib checkpoint (their pickles run code: only files you trust)."""


def parse_overrides(items: tuple[str, ...] | list[str]) -> dict[str, Any]:
    """`["a=1", "b=none"]` -> `{"a": 1, "b": "none"}` (JSON where it parses)."""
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


def check_video_options(args: Args) -> None:
    """One-line errors for the video options, before anything runs.

    Raises
    ------
    SystemExit
        A suffix other than `.mp4`/`.gif`, a bad frame rate or stride, or an MP4 without
        imageio-ffmpeg installed.
    """
    suffix = Path(str(args.video).lower()).suffix or str(args.video).lower()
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
                f"error: --video {args.video} needs imageio and imageio-ffmpeg: "
                'pip install -e ".[video]" (or write a .gif, which needs neither)'
            ) from None


def video_path(args: Args, parts: list[str], settings: dict[str, Any]) -> Path:
    """The video's path: as given, or (`--video .gif`) named as the plot plus the video
    options that differ from their defaults."""
    given = str(args.video)
    if given.lower() not in VIDEO_SUFFIXES:
        return Path(given)
    options = dict(settings)
    if args.video_fps != DEFAULT_FPS:
        options["video_fps"] = args.video_fps
    if args.video_stride is not None:
        options["video_stride"] = args.video_stride
    return args.output_dir / f"{output_stem(parts, options)}{given.lower()}"


def record_with_video(
    env: Any, policy: Any, seed: int, path: Path, fps: float, stride: int
) -> tuple[Trajectory, FrameRecorder]:
    """[`record_episode`][platoon_env.recording.record_episode] with the frames written to
    `path` as they are drawn; returns the trajectory and the recorder (frames, seconds)."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeRemainingColumn

    t0 = time.perf_counter()
    writer = open_video(path, fps)
    opening = time.perf_counter() - t0
    columns = (f"writing {path.name}", BarColumn(), MofNCompleteColumn(), TimeRemainingColumn())
    try:
        with Progress(*columns, console=Console(stderr=True), transient=True) as progress:
            task = progress.add_task("periods", total=env.max_cycles)

            def write(frame: np.ndarray) -> None:
                writer.append_data(frame)
                progress.update(task, completed=recorder.steps)

            recorder = FrameRecorder(env, stride, write)
            trajectory = record_episode(recorder, policy, seed=seed)
    finally:
        t0 = time.perf_counter()
        writer.close()
    recorder.seconds += opening + time.perf_counter() - t0
    return trajectory, recorder


def run(args: Args) -> dict[str, Any]:
    if args.seed < 0:
        raise ValueError(f"--seed must be a non-negative integer, got {args.seed}")
    env_kwargs = env_kwargs_for(args.scenario)
    overrides = parse_overrides(args.env)
    if args.horizon is not None:
        overrides["horizon"] = args.horizon
    policy_kwargs = parse_overrides(args.policy_kwargs)
    parts = ["rollout", args.scenario, args.policy, f"seed{args.seed}"]
    settings = {**overrides, **{f"policy.{k}": v for k, v in policy_kwargs.items()}}
    stem = output_stem(parts, settings)
    outputs = [args.output_dir / f"{stem}.json"]
    if args.plot:
        outputs.append(args.output_dir / f"{stem}.png")
    if args.video is not None:  # checked before the rollout
        check_video_options(args)
        outputs.append(video_path(args, parts, settings))
    check_new(outputs, args.overwrite)

    render_mode = "rgb_array" if args.video is not None else None
    env = platoon_v0.parallel_env(render_mode=render_mode, **{**env_kwargs, **overrides})
    dt = env.config.control_period
    policy = make_policy(
        args.policy, seed=args.seed, **policy_kwargs, **cli.trust(args.policy, args)
    )
    t0 = time.perf_counter()
    video = None
    if args.video is None:
        trajectory = record_episode(env, policy, seed=args.seed)
    else:
        stride = args.video_stride or max(1, round(1.0 / (args.video_fps * dt)))
        trajectory, recorder = record_with_video(
            env, policy, args.seed, outputs[-1], args.video_fps, stride
        )
        video = {
            "path": str(outputs[-1]),
            "frames": recorder.frames,
            "fps": args.video_fps,
            "stride": stride,
            "clip_seconds": recorder.frames / args.video_fps,
            "speed": stride * dt * args.video_fps,  # x real time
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
    task = "" if env_kwargs == {"scenario": args.scenario} else f", a {_SUITE.name} task"
    obs_size = env.observation_space(env.possible_agents[0]).shape[0]
    slots = env.scenario.neighbor_slots
    print(
        f"scenario {args.scenario} ({env.scenario.name}{task}; observation size {obs_size}, "
        f"{slots} neighbour slot{'s' if slots != 1 else ''}), policy {args.policy}, seed "
        f"{args.seed}: {trajectory.inputs.shape[1]} control periods of {dt} s "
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
            f"wrote {video['path']}: {video['frames']} frames at {video['fps']:g} fps, "
            f"{video['clip_seconds']:.1f} s of video for {end:.1f} s of rollout "
            f"({video['speed']:.3g}x real time, a frame every {video['stride']} periods); "
            f"drawing and writing the frames took {video['seconds']:.1f} s"
        )
    args.output_dir.mkdir(parents=True, exist_ok=True)
    result = {
        "scenario": args.scenario,
        "env_kwargs": {k: str(v) for k, v in env_kwargs.items()},
        "policy": args.policy,
        "seed": args.seed,
        "env_overrides": {k: str(v) for k, v in overrides.items()},
        "policy_kwargs": {k: str(v) for k, v in policy_kwargs.items()},
        "control_period": dt,
        "observation_size": obs_size,
        "diverged": diverged,
        "end_time": end,
        "wall_seconds": seconds,
        "metrics": {k: np.asarray(v).tolist() for k, v in m.as_dict().items()},
    }
    if video is not None:
        result["video"] = video
    with open(outputs[0], "w") as f:
        json.dump(result, f, indent=2)
    if args.plot:
        title = f"{args.scenario}, policy {args.policy}, seed {args.seed}"
        plot_rollout(trajectory, m, title, outputs[1])
    print(f"wrote {outputs[0]}" + (f" and {outputs[1].name}" if args.plot else ""))
    return result


if __name__ == "__main__":
    cli.run(run, Args)
