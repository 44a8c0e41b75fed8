"""How every script of ``scripts/`` starts: ``tyro`` arguments, and user errors in one line.

A known user error (a bad name or value, a file that is not an agent, a missing optional
dependency) prints one line, ``error: ...``, to stderr and exits with status 2. What counts as
one: a ``ValueError`` or ``TypeError`` raised by this project's own code (the validation of
configs, names and files: every such message names the field and what is valid), a
``FileNotFoundError``, and a ``ModuleNotFoundError`` of an optional dependency (the message says
which extra to install). Anything else is a bug and keeps its traceback; ``--debug`` (or
``PLATOON_DEBUG=1``) shows the traceback of user errors too.
"""

from __future__ import annotations

import os
import sys
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import tyro

ROOT = Path(__file__).resolve().parents[1]
_OWN = tuple(str(ROOT / d) for d in ("platoon_env", "baselines", "scripts"))

#: Optional dependencies and the extra that installs each.
EXTRAS = {
    "torch": "rl",
    "stable_baselines3": "rl",
    "sb3_contrib": "rl",
    "safetensors": "rl",
    "tensorboard": "rl",
    "ray": "rllib",
    "torchrl": "torchrl",
    "tensordict": "torchrl",
    "benchmarl": "benchmarl",
    "tianshou": "tianshou",
    "rliable": "scripts",
    "imageio": "video",
    "imageio_ffmpeg": "video",
    "mpe2": "bench",
    "vmas": "bench",
}

T = TypeVar("T")


def user_error(err: BaseException) -> str | None:
    """The one-line message of a known user error, or ``None`` for a bug."""
    if isinstance(err, ModuleNotFoundError):
        top = (err.name or "").partition(".")[0]
        if top in EXTRAS:
            return f'{err} (install with: pip install -e ".[{EXTRAS[top]}]")'
        return None
    if isinstance(err, FileNotFoundError):
        return str(err)
    if isinstance(err, (ValueError, TypeError)):
        frames = traceback.extract_tb(err.__traceback__)
        if frames and frames[-1].filename.startswith(_OWN):  # raised by our own checks
            return str(err)
    return None


def trust(policy: str, args: Any) -> dict[str, bool]:
    """The keyword that lets a learned-agent name (``sb3:``, ``rllib:``) load a checkpoint with
    pickles, when the script was given ``--trust-checkpoint`` (controllers take none)."""
    if getattr(args, "trust_checkpoint", False) and policy.startswith(("sb3:", "rllib:")):
        return {"trust_checkpoint": True}
    return {}


def missing_dependency(err: ModuleNotFoundError) -> None:
    """For a script's optional imports: one line and exit 2 if the module is an optional
    dependency, else the error as it is."""
    message = user_error(err)
    if message is None:
        raise err
    print(f"error: {message}", file=sys.stderr)
    sys.exit(2)


def run(main: Callable[[T], Any], args_type: type[T], argv: list[str] | None = None) -> Any:
    """Parse ``args_type`` with tyro (plus ``--debug``) and run ``main``; exit 2 with one line
    on a user error."""
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv or os.environ.get("PLATOON_DEBUG") == "1"
    argv = [a for a in argv if a != "--debug"]
    args = tyro.cli(args_type, args=argv)
    try:
        return main(args)
    except Exception as err:
        message = user_error(err)
        if message is None or debug:
            raise
        print(f"error: {message}", file=sys.stderr)
        sys.exit(2)
