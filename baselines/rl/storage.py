"""Files of agents and training runs: written so that a save cannot tear, read once and verified.

A save never leaves a half-written file under its final name:
[`write_atomic`][baselines.rl.storage.write_atomic] writes the bytes to a temporary file in the
same directory, flushes them to disk and renames the file over the target (`os.replace`, atomic
on POSIX and Windows). Savers write the files that others point to first and the file that
points to them (an agent card, a resume index with the files' SHA-256) last, so an interrupted
save is either the old state, the new one, or a directory whose index does not match its files:
a clear error at load, never a mix that loads.

A load reads each file once ([`read_verified`][baselines.rl.storage.read_verified]), checks its
size and SHA-256, and deserializes from those same bytes: a file swapped between the check and
the use is never the one used. No RL library is imported here.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from pathlib import Path

TEMP_SUFFIX = ".partial"
"""Suffix of the temporary files of a save in progress (left behind only by a killed save)."""

MAX_FILE_BYTES = 1 << 30
"""Largest file a load reads (1 GiB); callers pass a tighter bound where they know one."""


class PartialSaveError(ValueError):
    """A directory whose files do not match its card or index: a save was interrupted, or a file
    was changed afterwards."""


def sha256_bytes(data: bytes) -> str:
    """The SHA-256 of `data` as 64 lowercase hex digits."""
    return hashlib.sha256(data).hexdigest()


def is_sha256(value: object) -> bool:
    """Whether `value` is a SHA-256 in hex (64 lowercase hex digits)."""
    return (
        isinstance(value, str) and len(value) == 64 and all(c in "0123456789abcdef" for c in value)
    )


def write_atomic(path: str | Path, data: bytes) -> str:
    """Write `data` to `path` so that `path` is always the old or the new content; return the
    SHA-256 of `data`.

    The bytes go to a temporary file beside `path`, are flushed to disk (`fsync`), and the file
    is renamed onto `path`; the directory is synced so that the rename survives a crash.
    """
    path = Path(path)
    fd, temp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=TEMP_SUFFIX, dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(temp, path)
    except BaseException:
        os.unlink(temp)  # still there: the rename is the last step that can fail
        raise
    _sync_directory(path.parent)
    return sha256_bytes(data)


def _sync_directory(directory: Path) -> None:
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:  # not every platform opens directories (Windows)
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def read_bytes(path: str | Path, max_bytes: int = MAX_FILE_BYTES) -> bytes:
    """The content of `path`, read once; a `ValueError` if it is larger than `max_bytes`
    (checked before and while reading) and a `FileNotFoundError` if it is missing."""
    path = Path(path)
    with path.open("rb") as fh:
        size = os.fstat(fh.fileno()).st_size
        if size > max_bytes:
            raise ValueError(f"{path} has {size} bytes, more than the {max_bytes} allowed")
        data = fh.read(max_bytes + 1)  # the file may grow while it is read
    if len(data) > max_bytes:
        raise ValueError(f"{path} has more than the {max_bytes} bytes allowed")
    return data


def read_verified(path: str | Path, expected_sha256: str, max_bytes: int = MAX_FILE_BYTES) -> bytes:
    """The content of `path`, read once, if its SHA-256 is `expected_sha256`; else a
    [`PartialSaveError`][baselines.rl.storage.PartialSaveError] naming the file."""
    path = Path(path)
    if not path.is_file():
        raise PartialSaveError(f"{path} is missing: the directory is incomplete")
    data = read_bytes(path, max_bytes)
    if sha256_bytes(data) != expected_sha256:
        raise PartialSaveError(
            f"{path} does not match its SHA-256 on record: the save that wrote it was "
            "interrupted, or the file was changed afterwards"
        )
    return data


def leftover_temporaries(directory: str | Path) -> list[str]:
    """Names of the temporary files an interrupted save left in `directory`."""
    directory = Path(directory)
    if not directory.is_dir():
        return []
    return sorted(p.name for p in directory.iterdir() if p.name.endswith(TEMP_SUFFIX))
