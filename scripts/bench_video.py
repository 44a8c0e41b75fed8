"""How long writing the video of a rollout takes: the renderer and GIF writer of an earlier
commit against today's, in the same run, on the same episode.

    python scripts/bench_video.py                         # paper, MRAC, 10 s at 25 fps
    python scripts/bench_video.py --horizon 40 --formats gif

Each way renders the frames of one MRAC episode (a frame every `1 / (fps * dt)` control
periods, and the last) and writes them as they come, GIF and MP4 (the MP4 only with the
`video` extra; both ways use the same imageio writer for it). Timed: recording the history,
drawing and writing every frame, closing the file; not the rollout itself. The earlier way is
the code of `--baseline-commit` (default: the commit before the renderer reused its figure),
read from git (`platoon_env/rendering.py` and the `GifWriter` of `scripts/rollout.py`), so
this needs a git checkout.
"""

from __future__ import annotations

import ast
import subprocess
import tempfile
import time
import types
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cli

from baselines import make_policy
from platoon_env import platoon_v0
from platoon_env.rendering import PlatoonRenderer
from platoon_env.video import open_video

ROOT = Path(__file__).resolve().parents[1]
BASELINE_COMMIT = "9ffffd1"
"""The last commit that cleared and redrew every frame and quantized each on its own."""


@dataclass
class Args:
    """Time writing a rollout's video: an earlier commit's way and today's, same run."""

    scenario: str = "paper"
    """The scenario of the episode (the MRAC drives it, seed 0)."""
    horizon: float = 10.0
    """Episode length [s]."""
    fps: float = 25.0
    """Frames per second (real time: a frame every 1 / (fps * dt) control periods)."""
    formats: tuple[str, ...] = ("gif", "mp4")
    """Formats to time (mp4 needs the video extra)."""
    baseline_commit: str = BASELINE_COMMIT
    """The commit whose renderer and GIF writer are "before"."""
    output_dir: Path | None = None
    """Keep the videos here (default: a temporary directory, removed)."""


def _git_show(commit: str, path: str) -> str:
    try:
        return subprocess.run(
            ["git", "show", f"{commit}:{path}"],
            cwd=ROOT,
            capture_output=True,
            text=True,
            check=True,
        ).stdout
    except (OSError, subprocess.CalledProcessError) as err:
        raise ValueError(
            f"cannot read {path} at commit {commit} (needs git and the project's history): {err}"
        ) from None


def baseline_code(commit: str) -> tuple[type, type]:
    """The renderer class and GIF writer class of `commit`, from git."""
    rendering = types.ModuleType(f"rendering_{commit}")
    exec(compile(_git_show(commit, "platoon_env/rendering.py"), rendering.__name__, "exec"),
         rendering.__dict__)  # fmt: skip
    tree = ast.parse(source := _git_show(commit, "scripts/rollout.py"))
    writer_source = next(
        ast.get_source_segment(source, node)
        for node in tree.body
        if isinstance(node, ast.ClassDef) and node.name == "GifWriter"
    )
    writer = types.ModuleType(f"gif_writer_{commit}")
    exec("from pathlib import Path\nimport numpy as np\n" + writer_source, writer.__dict__)
    return rendering.PlatoonRenderer, writer.GifWriter


def time_video(
    args: Args, renderer_type: type, open_writer: Callable[[Path, float], Any], path: Path
) -> tuple[int, float]:
    """Frames and seconds to record, draw and write the video of one MRAC episode."""
    env = platoon_v0.parallel_env(scenario=args.scenario, horizon=args.horizon)
    policy = make_policy("mrac", seed=0)
    obs, _ = env.reset(seed=0)
    policy.reset(env)
    stride = max(1, round(1.0 / (args.fps * env.config.control_period)))
    spent = 0.0
    t0 = time.perf_counter()
    renderer = renderer_type("rgb_array")
    renderer.reset(env)
    writer = open_writer(path, args.fps)
    writer.append_data(renderer.render(env))
    frames, steps = 1, 0
    spent += time.perf_counter() - t0
    while env.agents:
        obs = env.step(policy(obs))[0]
        steps += 1
        t0 = time.perf_counter()
        renderer.record(env)
        if steps % stride == 0 or not env.agents:
            writer.append_data(renderer.render(env))
            frames += 1
        spent += time.perf_counter() - t0
    t0 = time.perf_counter()
    writer.close()
    renderer.close()
    return frames, spent + time.perf_counter() - t0


def run(args: Args) -> list[dict[str, Any]]:
    old_renderer, old_gif = baseline_code(args.baseline_commit)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        directory = args.output_dir or Path(tmp)
        directory.mkdir(parents=True, exist_ok=True)
        for fmt in args.formats:
            if fmt not in ("gif", "mp4"):
                raise ValueError(f"--formats takes gif and mp4, got {fmt!r}")
            if fmt == "mp4":
                import imageio_ffmpeg  # noqa: F401 (the video extra)
            ways = {
                f"before ({args.baseline_commit})": (
                    old_renderer,
                    old_gif if fmt == "gif" else open_video,
                ),
                "now": (PlatoonRenderer, open_video),
            }
            for way, (renderer, writer) in ways.items():
                path = directory / f"{'before' if way != 'now' else 'now'}.{fmt}"
                frames, seconds = time_video(args, renderer, writer, path)
                rows.append(
                    {
                        "format": fmt,
                        "way": way,
                        "frames": frames,
                        "seconds": seconds,
                        "bytes": path.stat().st_size,
                    }
                )
    clip = rows[0]["frames"] / args.fps
    print(
        f"{args.scenario}, MRAC, {args.horizon:g} s at {args.fps:g} fps ({rows[0]['frames']} "
        f"frames, {clip:.1f} s of video): recording, drawing and writing every frame"
    )
    print(f"{'format':7s} {'way':18s} {'frames':>6s} {'seconds':>8s} {'ms/frame':>9s} "
          f"{'size':>9s} {'speed-up':>8s}")  # fmt: skip
    for row in rows:
        before = next(r for r in rows if r["format"] == row["format"])
        print(
            f"{row['format']:7s} {row['way']:18s} {row['frames']:6d} {row['seconds']:8.2f} "
            f"{1000 * row['seconds'] / row['frames']:9.1f} {row['bytes'] / 1e6:7.2f} MB "
            f"{before['seconds'] / row['seconds']:7.1f}x"
        )
    return rows


if __name__ == "__main__":
    cli.run(run, Args)
