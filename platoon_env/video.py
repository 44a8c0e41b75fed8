"""Animations of a rollout, written frame by frame as the env draws them (GIF or MP4).

[`FrameRecorder`][platoon_env.video.FrameRecorder] wraps a `render_mode="rgb_array"` env and
hands every `stride`-th frame to a writer from [`open_video`][platoon_env.video.open_video]:
[`GifWriter`][platoon_env.video.GifWriter] (Pillow only, which comes with matplotlib) or
imageio's FFMPEG writer for `.mp4` (the `video` extra). No frame is kept in memory.
`scripts/rollout.py --video` and `scripts/bench_video.py` use them.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol

import numpy as np

VIDEO_SUFFIXES = (".mp4", ".gif")
"""The animation formats, by file suffix."""

_TRANSPARENT = 255  # palette index of "unchanged since the last frame"
_FREQUENT = 128  # palette entries that are a first frame's most frequent colours, exactly


class VideoWriter(Protocol):
    """What [`open_video`][platoon_env.video.open_video] returns."""

    def append_data(self, frame: np.ndarray) -> None: ...

    def close(self) -> None: ...


class GifWriter:
    """A looping GIF written frame by frame with Pillow.

    One palette for the whole clip, taken from the first frame (the frames of a rollout share
    their colours: axes, road, one colour per vehicle): its 128 most frequent colours exactly
    (the flat colours of a plot, each vehicle's among them) and a median cut of it for the
    other 127 entries (the antialiased blends). Every frame is mapped onto that palette by
    nearest colour, with a lookup table of every colour seen so far. Each frame after the
    first stores only the rectangle that changed, its unchanged pixels transparent over the
    previous frame, which keeps the file small and the encoding fast. Frame delays are whole
    1/100 s, rounded so that the total time stays right.

    Parameters
    ----------
    path : Path
        The `.gif` to write (replaced if it exists).
    fps : float
        Frames per second (at most 50: GIF delays are in 1/100 s).
    """

    def __init__(self, path: Path, fps: float):
        self._file = open(path, "wb")
        self._fps = fps
        self._count = 0
        self._palette = np.zeros((0, 3), dtype=np.int32)  # RGB of each index
        self._lookup = np.zeros(0, dtype=np.uint8)  # index of every 24-bit colour (or unknown)
        self._previous = np.zeros((0, 0), dtype=np.uint8)

    def append_data(self, frame: np.ndarray) -> None:
        """Add one RGB `uint8` frame (H, W, 3)."""
        from PIL import GifImagePlugin

        k = self._count
        centiseconds = round(100 * (k + 1) / self._fps) - round(100 * k / self._fps)
        params: dict[str, Any] = {"duration": 10 * centiseconds, "disposal": 1}  # ms; keep
        packed = _pack(frame)
        if k == 0:
            self._start(frame, packed)
        indices = self._indices(packed)
        if k == 0:
            image = self._image(indices)
            header, _ = GifImagePlugin.getheader(image, info={"loop": 0})
            self._file.write(b"".join(header))
            offset = (0, 0)
        else:
            changed = indices != self._previous
            rows, cols = np.flatnonzero(changed.any(axis=1)), np.flatnonzero(changed.any(axis=0))
            if rows.size == 0:  # nothing moved: one transparent pixel holds the delay
                y0, y1, x0, x1 = 0, 1, 0, 1
            else:
                y0, y1, x0, x1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
            patch = np.where(changed[y0:y1, x0:x1], indices[y0:y1, x0:x1], _TRANSPARENT)
            image = self._image(patch.astype(np.uint8))
            params["transparency"] = _TRANSPARENT
            offset = (int(x0), int(y0))
        self._file.write(b"".join(GifImagePlugin.getdata(image, offset=offset, **params)))
        self._previous = indices
        self._count += 1

    def _start(self, frame: np.ndarray, packed: np.ndarray) -> None:
        """The palette from the first frame, and an empty lookup table."""
        from PIL import Image

        colours, counts = np.unique(packed, return_counts=True)
        frequent = _unpack(colours[np.argsort(-counts, kind="stable")[:_FREQUENT]])
        cut = Image.fromarray(frame).quantize(_TRANSPARENT, dither=Image.Dither.NONE)
        blends = np.asarray(cut.getpalette(), dtype=np.int32).reshape(-1, 3)
        palette = np.concatenate([frequent, blends])
        _, first = np.unique(_pack(palette.astype(np.uint8)), return_index=True)
        self._palette = palette[np.sort(first)][:_TRANSPARENT]
        self._lookup = np.full(1 << 24, _TRANSPARENT, dtype=np.uint8)  # 255: not seen yet

    def _indices(self, packed: np.ndarray) -> np.ndarray:
        """Palette index of every pixel (nearest colour), filling the lookup table."""
        indices = self._lookup[packed]
        unseen = indices == _TRANSPARENT
        if unseen.any():
            new = np.unique(packed[unseen])
            distance = ((_unpack(new)[:, None, :] - self._palette[None]) ** 2).sum(axis=-1)
            self._lookup[new] = distance.argmin(axis=1)
            indices[unseen] = self._lookup[packed[unseen]]
        return indices

    def _image(self, indices: np.ndarray) -> Any:
        from PIL import Image

        image = Image.fromarray(indices, mode="P")
        image.putpalette(self._palette.astype(np.uint8).tobytes())
        return image

    def close(self) -> None:
        """Write the GIF trailer and close the file."""
        if not self._file.closed:
            self._file.write(b";")
            self._file.close()


def _pack(rgb: np.ndarray) -> np.ndarray:
    """A 24-bit integer per RGB triple (the last axis): the bytes R, G, B, 0 read as one
    `uint32` (in native byte order, as [`_unpack`][platoon_env.video._unpack] reads it)."""
    rgbx = np.zeros((*rgb.shape[:-1], 4), dtype=np.uint8)
    rgbx[..., :3] = rgb
    return rgbx.view(np.uint32)[..., 0]


def _unpack(packed: np.ndarray) -> np.ndarray:
    """RGB triples (int32) of [`_pack`][platoon_env.video._pack]'s integers."""
    rgbx = np.ascontiguousarray(packed, dtype=np.uint32)[..., None].view(np.uint8)
    return rgbx[..., :3].astype(np.int32)


def open_video(path: Path, fps: float) -> VideoWriter:
    """A writer with `append_data(frame)` and `close()` for `path`'s suffix.

    `.gif`: a [`GifWriter`][platoon_env.video.GifWriter]; `.mp4`: imageio's FFMPEG writer
    (H.264, yuv420p; needs the `video` extra). Creates the parent directory.
    """
    suffix = path.suffix.lower()
    if suffix not in VIDEO_SUFFIXES:
        raise ValueError(f"a video path must end in .mp4 or .gif, got {str(path)!r}")
    path.parent.mkdir(parents=True, exist_ok=True)
    if suffix == ".gif":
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
    """The env, drawing a frame after reset and every `stride`-th step (and the last).

    Everything but `reset` and `step` goes to the env unchanged; frames are drawn after the
    env has stepped, so the episode is the one without recording.

    Parameters
    ----------
    env : PlatoonParallelEnv
        Made with `render_mode="rgb_array"`.
    stride : int
        Env steps between frames.
    on_frame : callable
        Called with each frame, an RGB `uint8` array (H, W, 3).

    Attributes
    ----------
    frames : int
        Frames drawn so far.
    seconds : float
        Wall time spent drawing frames and in `on_frame` (writing them).
    """

    def __init__(self, env: Any, stride: int, on_frame: Callable[[np.ndarray], None]):
        self.env, self.stride, self.on_frame = env, stride, on_frame
        self.steps = 0
        self.frames = 0
        self.seconds = 0.0

    def __getattr__(self, name: str) -> Any:
        return getattr(self.env, name)

    def _frame(self) -> None:
        t0 = time.perf_counter()
        self.on_frame(self.env.render())
        self.frames += 1
        self.seconds += time.perf_counter() - t0

    def reset(self, *args: Any, **kwargs: Any) -> Any:
        out = self.env.reset(*args, **kwargs)
        self.steps = 0
        self._frame()
        return out

    def step(self, actions: dict[str, Any]) -> Any:
        out = self.env.step(actions)
        self.steps += 1
        if self.steps % self.stride == 0 or not self.env.agents:
            self._frame()
        return out
