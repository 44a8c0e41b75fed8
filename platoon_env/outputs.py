"""Names of output files that say what made them, and no silent overwrites.

A script's outputs are named by everything that changes them, with
[`output_stem`][platoon_env.outputs.output_stem]: fixed parts (scenario, policy, seed) and
every setting that differs from its default (horizon, env overrides, policy arguments), so
that two different runs never share a file. A file that exists already (the same run before,
or a path the user chose) is refused by [`check_new`][platoon_env.outputs.check_new] unless
the script was given `--overwrite`, before anything is computed or written.
"""

from __future__ import annotations

import hashlib
import json
import re
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

_UNSAFE_KEY = re.compile(r"[^A-Za-z0-9_.+-]")
_UNSAFE = re.compile(r"[^A-Za-z0-9.,+-]")
MAX_NAME = 120
"""Longest stem [`output_stem`][platoon_env.outputs.output_stem] writes out in full."""


def _text(value: Any) -> str:
    """A value as it appears in a name: strings as they are, lists comma-joined, else JSON."""
    if isinstance(value, str):
        return value
    if isinstance(value, (list, tuple)):
        return ",".join(_text(v) for v in value)
    return json.dumps(value, sort_keys=True)


def output_stem(parts: Sequence[Any], settings: Mapping[str, Any] | None = None) -> str:
    """A file stem that names a run by everything that changes its outputs.

    Parameters
    ----------
    parts : sequence
        What always names the run, in order, e.g. `["rollout", "paper", "mrac", "seed0"]`.
    settings : mapping, optional
        Every setting that is not at its default, e.g. `{"horizon": 10, "u_max": 100}`
        (values as parsed: numbers, strings, lists, dicts), appended as `key=value` in key
        order.

    Returns
    -------
    str
        Parts and settings joined by `_`, e.g. `rollout_paper_mrac_seed0_horizon=10_u_max=100`.
        Lists are comma-joined; characters other than letters, digits and `.,+-` (and `_` in
        keys) become `-`. Where that changed a character (or a string holds a comma), or the
        stem would be longer than [`MAX_NAME`][platoon_env.outputs.MAX_NAME], the stem is cut
        short and an 8-digit hash of the parts and settings appended, so that different runs
        always get different names.
    """
    texts = [_text(p) for p in parts]
    settings = dict(settings or {})
    raw = [(str(key), _text(settings[key])) for key in sorted(settings)]
    safe = [(_UNSAFE_KEY.sub("-", key), _UNSAFE.sub("-", text)) for key, text in raw]
    head = [_UNSAFE.sub("-", text) for text in texts]
    stem = "_".join([*head, *(f"{key}={text}" for key, text in safe)])
    # A string with a comma would read as a list: hash it too.
    ambiguous = any(isinstance(v, str) and "," in v for v in [*parts, *settings.values()])
    if head == texts and safe == raw and not ambiguous and len(stem) <= MAX_NAME:
        return stem
    canonical = json.dumps(
        [texts, {str(k): v for k, v in settings.items()}], sort_keys=True, default=str
    )
    digest = hashlib.sha256(canonical.encode()).hexdigest()[:8]
    return f"{stem[: MAX_NAME - 9].rstrip('_')}_{digest}"


def check_new(paths: Iterable[Path], overwrite: bool = False) -> None:
    """Refuse to replace files, unless `overwrite`.

    Parameters
    ----------
    paths : iterable of Path
        Every file a run is about to write.
    overwrite : bool
        Allow replacing files that exist.

    Raises
    ------
    ValueError
        Naming the files that exist and the `--overwrite` flag, when `overwrite` is false.
    """
    existing = [str(p) for p in paths if Path(p).exists()]
    if existing and not overwrite:
        raise ValueError(
            f"{', '.join(existing)} already exist{'s' if len(existing) == 1 else ''}: "
            "pass --overwrite to replace, or change --output-dir"
        )
