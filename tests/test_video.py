"""``scripts/rollout.py --video`` and the renderer behind it.

The real script writes a GIF (with Pillow only: imageio is blocked) and an MP4 (the ``video``
extra; skipped without it) whose frames read back with the expected count and size and show
the platoon moving; drawing does not change the rollout; a bad suffix or a missing
imageio-ffmpeg is one line on stderr, before any rollout. The renderer keeps its axes fixed
over an episode (the frames' tick labels are the same pixels), has a legend of every vehicle,
raises the labels of vehicles that overlap, and its copied text pixels are what matplotlib
draws. How long writing takes is measured by ``scripts/bench_video.py``, not here."""

from __future__ import annotations

import itertools
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "rollout.py"

# The script in a fresh interpreter with some top-level modules made uninstalled.
_BLOCKED_RUN = """
import importlib.abc, runpy, sys
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.partition(".")[0] in {blocked!r}:
            raise ModuleNotFoundError(f"No module named {{name!r}} (blocked by the test)")
        return None
sys.meta_path.insert(0, Block())
sys.path.insert(0, {scripts!r})  # as `python scripts/rollout.py` does
sys.argv = {argv!r}
runpy.run_path({script!r}, run_name="__main__")
"""


def rollout(*args: str, blocked: tuple[str, ...] = ()) -> subprocess.CompletedProcess:
    argv = [str(SCRIPT), *args]
    code = _BLOCKED_RUN.format(
        blocked=set(blocked), argv=argv, script=str(SCRIPT), scripts=str(SCRIPT.parent)
    )
    return subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300
    )


def ok(proc: subprocess.CompletedProcess) -> str:
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc.stdout


def check_frames(frames: list[np.ndarray], count: int) -> None:
    assert len(frames) == count
    for frame in frames:
        assert frame.shape == (480, 640, 3) and frame.dtype == np.uint8
    pairs = itertools.pairwise(frames)
    moved = [np.count_nonzero(np.abs(a.astype(int) - b).max(-1) > 40) for a, b in pairs]
    assert min(moved) > 100, moved  # every frame shows something new (the clock, the cars)
    assert np.count_nonzero(np.any(frames[0] != frames[-1], axis=-1)) > 5000


def check_fixed_axes(frames: list[np.ndarray], tolerance: float = 0.0) -> None:
    """The tick labels of both axes (left of the traces, below the road and the traces) are
    the same pixels in every frame (up to `tolerance` in the mean, for a lossy MP4): no axis
    rescales."""
    ticks = [
        (slice(195, 440), slice(0, 49)),  # left of the traces: their y tick labels
        (slice(146, 160), slice(None)),  # below the road: its x tick labels
        (slice(434, 448), slice(40, 560)),  # below the traces: their x tick labels
    ]
    for rows, cols in ticks:
        first = frames[0][rows, cols].astype(int)
        for frame in frames[1:]:
            assert np.abs(frame[rows, cols] - first).mean() <= tolerance


def test_gif_frames_and_unchanged_rollout(tmp_path):
    """60 periods, a frame every 8th and the last: 1 + ceil(60 / 8) = 9 frames at 10 fps
    (delays of 100 ms); the PNG and JSON are written as without --video, with the same
    metrics; the first frame is the env's own rgb_array frame at reset."""
    from PIL import Image, ImageSequence

    from platoon_env import platoon_v0

    common = ("--horizon", "0.6", "--seed", "1")
    stem = "rollout_paper_mrac_seed1_horizon=0.6"
    video = tmp_path / "video" / "paper.gif"  # a directory that does not exist yet
    out = ok(
        rollout(
            *common,
            "--output-dir", str(tmp_path / "with"),
            "--video", str(video),
            "--video-fps", "10",
            "--video-stride", "8",
            blocked=("imageio", "imageio_ffmpeg"),  # a GIF needs neither
        )
    )  # fmt: skip
    assert f"wrote {video}: 9 frames at 10 fps, 0.9 s of video for 0.6 s of rollout (0.8x" in out
    assert "drawing and writing the frames took" in out
    ok(rollout(*common, "--output-dir", str(tmp_path / "without"), "--no-plot"))
    with_video = json.loads((tmp_path / "with" / f"{stem}.json").read_text())
    without = json.loads((tmp_path / "without" / f"{stem}.json").read_text())
    assert with_video["metrics"] == without["metrics"]
    assert with_video["video"]["frames"] == 9 and with_video["video"]["stride"] == 8
    assert math.isclose(with_video["video"]["speed"], 0.8)
    assert math.isclose(with_video["video"]["clip_seconds"], 0.9)
    assert (tmp_path / "with" / f"{stem}.png").stat().st_size > 10_000

    with Image.open(video) as gif:
        assert gif.format == "GIF" and gif.size == (640, 480) and gif.n_frames == 9
        assert gif.info["loop"] == 0
        durations, frames = [], []
        for frame in ImageSequence.Iterator(gif):
            durations.append(frame.info["duration"])
            frames.append(np.asarray(frame.convert("RGB")))
    assert durations == [100] * 9
    check_frames(frames, 9)
    check_fixed_axes(frames)
    env = platoon_v0.parallel_env(scenario="paper", render_mode="rgb_array", horizon=0.6)
    env.reset(seed=1)
    first = env.render().astype(int)
    assert np.abs(frames[0] - first).mean() < 0.5  # one 255-colour palette: near exact


def test_mp4_frames(tmp_path):
    """100 periods, every 10th: 11 frames of 640x480 at 25 fps (the MP4 is lossy: the frames
    are compared loosely)."""
    pytest.importorskip("imageio_ffmpeg", reason="the video extra is not installed")
    imageio = pytest.importorskip("imageio.v2")
    video = tmp_path / "paper.mp4"
    args = ("--horizon", "1", "--output-dir", str(tmp_path), "--no-plot")
    out = ok(rollout(*args, "--video", str(video), "--video-stride", "10"))
    assert "11 frames at 25 fps, 0.4 s of video for 1.0 s of rollout (2.5x real time" in out
    with imageio.get_reader(video, format="FFMPEG") as reader:
        assert reader.get_meta_data()["fps"] == 25
        frames = list(reader.iter_data())  # (list(reader) asks len(): inf)
    check_frames(frames, 11)
    check_fixed_axes(frames, tolerance=1.0)


def test_default_name_in_output_dir(tmp_path):
    """``--video .gif`` is the plot's name in --output-dir, with the video options set."""
    args = ("--horizon", "0.2", "--output-dir", str(tmp_path), "--no-plot", "--video", ".gif")
    ok(rollout(*args, "--video-stride", "10"))
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "rollout_paper_mrac_seed0_horizon=0.2.json",
        "rollout_paper_mrac_seed0_horizon=0.2_video_stride=10.gif",
    ]


@pytest.mark.parametrize(
    ("args", "blocked", "message"),
    [
        (("--video", "out.avi"), (), "error: --video out.avi must end in .mp4 or .gif"),
        (
            ("--video", "out.mp4"),
            ("imageio_ffmpeg",),
            'error: --video out.mp4 needs imageio and imageio-ffmpeg: pip install -e ".[video]"'
            " (or write a .gif, which needs neither)",
        ),
        (("--video", "out.gif", "--video-fps", "60"), (), "error: a GIF plays at most 50 frames"),
    ],
    ids=["suffix", "no-ffmpeg", "gif-fps"],
)
def test_bad_video_options_are_one_line(tmp_path, args, blocked, message):
    proc = rollout("--output-dir", str(tmp_path), *args, blocked=blocked)
    assert proc.returncode != 0
    assert proc.stderr.strip().startswith(message) and "\n" not in proc.stderr.strip()
    assert "Traceback" not in proc.stderr and proc.stdout == ""  # before the rollout
    assert list(tmp_path.iterdir()) == []


def paper_episode_frames(horizon: float = 10.0, every: int = 50):
    """The renderer on the paper episode with the MRAC: the renderer, its frames, and the
    road and traces limits at each frame."""
    from baselines import make_policy
    from platoon_env import platoon_v0
    from platoon_env.rendering import PlatoonRenderer

    env = platoon_v0.parallel_env(scenario="paper", horizon=horizon)
    policy = make_policy("mrac", seed=0)
    obs, _ = env.reset(seed=0)
    policy.reset(env)
    renderer = PlatoonRenderer("rgb_array")
    renderer.reset(env)
    frames, limits, steps = [], [], 0

    def frame():
        frames.append(renderer.render(env))
        limits.append((renderer.road.get_xlim(), renderer.traces.get_xlim(),
                       renderer.traces.get_ylim()))  # fmt: skip

    frame()
    while env.agents:
        obs = env.step(policy(obs))[0]
        renderer.record(env)
        steps += 1
        if steps % every == 0 or not env.agents:
            frame()
    return renderer, frames, limits


def test_axes_are_fixed_over_the_paper_episode_and_hold_every_vehicle():
    """40 s of the paper rollout: the same limits at every frame, which hold every position."""
    renderer, frames, limits = paper_episode_frames(horizon=40.0, every=100)
    assert len(frames) == 41 and all(lim == limits[0] for lim in limits)
    (road_lo, road_hi), (t_lo, t_hi), (p_lo, p_hi) = limits[0]
    assert (t_lo, t_hi) == (0.0, 40.0)
    positions = np.array(renderer.positions)
    assert p_lo < positions.min() and positions.max() < p_hi
    drawn = positions - 2.0 * np.arange(positions.shape[1])
    assert road_lo < drawn.min() and drawn.max() < road_hi
    check_fixed_axes(frames)


def test_axes_widen_once_to_the_divergence_bound():
    """A diverging run (u = 0) leaves the episode's view: the axes widen to the bound, once."""
    from platoon_env import platoon_v0
    from platoon_env.rendering import PlatoonRenderer

    env = platoon_v0.parallel_env(scenario="paper")
    env.reset(seed=0)
    renderer = PlatoonRenderer("rgb_array")
    renderer.reset(env)
    renderer.render(env)
    first = renderer.traces.get_ylim()
    seen = {first}
    while env.agents:
        env.step(dict.fromkeys(env.agents, np.zeros(1, np.float32)))
        renderer.record(env)
        renderer.render(env)
        seen.add(renderer.traces.get_ylim())
    assert seen == {first, (-50.0 - 15.0, 50.0 + 15.0)}  # the bound plus a 15 % margin


def test_legend_names_every_vehicle_in_its_line_style():
    renderer, _, _ = paper_episode_frames(horizon=0.5)
    legend = renderer.traces.get_legend()
    names = [text.get_text() for text in legend.get_texts()]
    assert names == ["leader", *(f"follower {i}" for i in range(1, 7))]
    lines = renderer.traces.get_lines()  # the traces, leader first
    for handle, line in zip(legend.legend_handles, lines):
        assert handle.get_color() == line.get_color()
        assert handle.get_linestyle() == line.get_linestyle()
    assert len({line.get_color() for line in lines}) == 7  # no two vehicles alike


def test_follower_styles_are_distinct_for_many_followers():
    from platoon_env.rendering import follower_styles

    styles = follower_styles(24)
    assert len({(s["color"], s["linestyle"]) for s in styles}) == 24
    assert len({s["color"] for s in follower_styles(10)}) == 10


def test_labels_of_overlapping_vehicles_go_to_other_rows():
    """At t = 0 on `paper`, vehicles 2 and 3 are drawn at the same place (p - i gap = -5):
    their labels are in different rows; labels that do not overlap stay in the first row."""
    from platoon_env.rendering import label_rows

    drawn = np.array([1.0, 1.0, -1.0, 1.0, -1.0, -0.5, 0.0]) - 2.0 * np.arange(7)
    rows = label_rows(drawn, np.full(7, 0.5), rows=3)
    assert rows[2] != rows[3]
    assert rows.tolist() == [0, 0, 0, 1, 0, 0, 0]
    crowded = label_rows(np.zeros(5), np.ones(5), rows=3)  # more overlaps than rows
    assert crowded.tolist() == [0, 1, 2, 0, 0]


def test_copied_text_is_what_matplotlib_draws():
    """A frame with the label and clock pixels copied equals the same scene drawn in full by
    matplotlib, but for the connector lines that the labels now cover."""
    renderer, frames, _ = paper_episode_frames(horizon=1.23, every=1000)
    blitted = frames[-1].astype(int)
    for artist in renderer.figure.findobj(lambda a: a.get_animated()):
        artist.set_animated(False)  # everything drawn by matplotlib this time
    renderer.figure.canvas.draw()
    drawn = np.asarray(renderer.figure.canvas.buffer_rgba())[..., :3].astype(int)
    assert np.count_nonzero(np.abs(blitted - drawn).max(axis=-1) > 40) < 150
    assert np.abs(blitted - drawn).mean() < 0.1
