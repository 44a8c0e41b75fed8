"""The figures of the README and the docs that show a rollout, regenerated from the code.

    python scripts/docs_figures.py              # into docs/img/

Writes, for the `paper` scenario with the MRAC (seed 0):

* `rollout_paper.gif`: the first `--gif-horizon` seconds (the transient) in real time at
  `--gif-fps`, as `scripts/rollout.py --video` draws it;
* `quickstart.png`: the plot `python scripts/rollout.py` writes (40 s);
* `coordinates.png`: the synchronization coordinates against the spacing view.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cli

from baselines import make_policy
from platoon_env import platoon_v0
from platoon_env.metrics import compute_metrics
from platoon_env.plotting import plot_coordinates, plot_rollout
from platoon_env.recording import record_episode
from platoon_env.video import FrameRecorder, open_video

ROOT = Path(__file__).resolve().parents[1]


@dataclass
class Args:
    """Regenerate the rollout figures of the README and the docs."""

    output_dir: Path = ROOT / "docs" / "img"
    """Where the figures go."""
    gif_horizon: float = 8.0
    """Seconds of the episode in the GIF."""
    gif_fps: float = 12.5
    """Frames per second of the GIF (real time: a frame every 1 / (fps * dt) periods)."""


def run(args: Args) -> None:
    args.output_dir.mkdir(parents=True, exist_ok=True)
    gif = args.output_dir / "rollout_paper.gif"
    env = platoon_v0.parallel_env(
        scenario="paper", render_mode="rgb_array", horizon=args.gif_horizon
    )
    stride = max(1, round(1.0 / (args.gif_fps * env.config.control_period)))
    writer = open_video(gif, args.gif_fps)
    recorder = FrameRecorder(env, stride, writer.append_data)
    record_episode(recorder, make_policy("mrac", seed=0), seed=0)
    writer.close()
    print(f"wrote {gif}: {recorder.frames} frames, {gif.stat().st_size / 1e3:.0f} kB")

    trajectory = record_episode(platoon_v0.parallel_env(scenario="paper"), make_policy("mrac"), 0)
    metrics = compute_metrics(
        trajectory.time,
        trajectory.states[0],
        trajectory.inputs[0],
        graph=trajectory.graphs[0],
        sync_error=trajectory.sync_error[0],
    )
    for path in (
        plot_rollout(
            trajectory, metrics, "paper, policy mrac, seed 0", args.output_dir / "quickstart.png"
        ),
        plot_coordinates(trajectory, args.output_dir / "coordinates.png"),
    ):
        print(f"wrote {path}: {path.stat().st_size / 1e3:.0f} kB")


if __name__ == "__main__":
    cli.run(run, Args)
