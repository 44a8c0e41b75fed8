"""``scripts/rollout.py --video``: the real script writes a GIF (with Pillow only: imageio is
blocked) and an MP4 (the ``video`` extra; skipped without it) whose frames read back with the
expected count and size and show the platoon moving; drawing does not change the rollout; a bad
suffix or a missing imageio-ffmpeg is one line on stderr, before any rollout."""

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


def test_gif_frames_and_unchanged_rollout(tmp_path):
    """60 periods, a frame every 8th and the last: 1 + ceil(60 / 8) = 9 frames at 10 fps
    (delays of 100 ms); the PNG and JSON are written as without --video, with the same
    metrics; the first frame is the env's own rgb_array frame at reset."""
    from PIL import Image, ImageSequence

    from platoon_env import platoon_v0

    common = ("--horizon", "0.6", "--seed", "1")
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
    assert f"wrote {video}: 9 frames at 10 fps" in out
    ok(rollout(*common, "--output-dir", str(tmp_path / "without"), "--no-plot"))
    with_video = json.loads((tmp_path / "with" / "rollout_paper_mrac_seed1.json").read_text())
    without = json.loads((tmp_path / "without" / "rollout_paper_mrac_seed1.json").read_text())
    assert with_video["metrics"] == without["metrics"]
    assert with_video["video"]["frames"] == 9 and with_video["video"]["stride"] == 8
    assert math.isclose(with_video["video"]["speed"], 0.8)
    assert (tmp_path / "with" / "rollout_paper_mrac_seed1.png").stat().st_size > 10_000

    with Image.open(video) as gif:
        assert gif.format == "GIF" and gif.size == (640, 480) and gif.n_frames == 9
        assert gif.info["loop"] == 0
        durations, frames = [], []
        for frame in ImageSequence.Iterator(gif):
            durations.append(frame.info["duration"])
            frames.append(np.asarray(frame.convert("RGB")))
    assert durations == [100] * 9
    check_frames(frames, 9)
    env = platoon_v0.parallel_env(scenario="paper", render_mode="rgb_array", horizon=0.6)
    env.reset(seed=1)
    first = env.render().astype(int)
    assert np.abs(frames[0] - first).mean() < 0.5  # 256 colors of a median cut: near exact


def test_mp4_frames(tmp_path):
    """100 periods, every 10th: 11 frames of 640x480 at 25 fps (the MP4 is lossy: the frames
    are compared loosely)."""
    pytest.importorskip("imageio_ffmpeg", reason="the video extra is not installed")
    imageio = pytest.importorskip("imageio.v2")
    video = tmp_path / "paper.mp4"
    args = ("--horizon", "1", "--output-dir", str(tmp_path), "--no-plot")
    out = ok(rollout(*args, "--video", str(video), "--video-stride", "10"))
    assert "11 frames at 25 fps, every 10 periods (2.5x real time" in out
    with imageio.get_reader(video, format="FFMPEG") as reader:
        assert reader.get_meta_data()["fps"] == 25
        frames = list(reader.iter_data())  # (list(reader) asks len(): inf)
    check_frames(frames, 11)


def test_default_name_in_output_dir(tmp_path):
    """``--video .gif`` is the plot's name in --output-dir."""
    args = ("--horizon", "0.2", "--output-dir", str(tmp_path), "--no-plot", "--video", ".gif")
    ok(rollout(*args, "--video-stride", "10"))
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "rollout_paper_mrac_seed0.gif",
        "rollout_paper_mrac_seed0.json",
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
