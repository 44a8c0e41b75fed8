"""How every script of `scripts/` starts: `tyro` arguments, and user errors in one line.

A known user error (a bad name or value, a file that is not an agent, a missing optional
dependency, a flag tyro cannot parse) prints one line, `error: ...`, to stderr and exits with
status 2. What counts as one: a `ValueError` or `TypeError` raised by this project's own
code (the validation of configs, names, flags and files: every such message names the field and
what is valid), a `FileNotFoundError`, and a `ModuleNotFoundError` of an optional dependency
(the message gives the install command, `baselines.extras`). Anything else is a bug and
keeps its traceback; `--debug` (or `PLATOON_DEBUG=1`) shows the traceback of user errors
too.
"""

from __future__ import annotations

import contextlib
import io
import os
import re
import sys
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

from baselines.extras import EXTRAS, MissingExtraError, missing_extra_message

try:
    import tyro
except ModuleNotFoundError as _err:  # the scripts' own extra
    print(f"error: {missing_extra_message(_err)}", file=sys.stderr)
    sys.exit(2)

ROOT = Path(__file__).resolve().parents[1]
_OWN = tuple(str(ROOT / d) for d in ("platoon_env", "baselines", "scripts"))

__all__ = ["EXTRAS", "missing_dependency", "run", "trust", "user_error"]

T = TypeVar("T")


def user_error(err: BaseException) -> str | None:
    """The one-line message of a known user error, or `None` for a bug."""
    if isinstance(err, MissingExtraError):
        return str(err)
    if isinstance(err, ModuleNotFoundError):
        return missing_extra_message(err)
    if isinstance(err, FileNotFoundError):
        return str(err)
    if isinstance(err, (ValueError, TypeError, TimeoutError)):
        frames = traceback.extract_tb(err.__traceback__)
        if frames and frames[-1].filename.startswith(_OWN):  # raised by our own checks
            return str(err)
    return None


def trust(policy: str, args: Any) -> dict[str, bool]:
    """The keyword that lets a learned-agent name (`sb3:`, `rllib:`) load a checkpoint with
    pickles, when the script was given `--trust-checkpoint` (controllers take none).

    `--trust-checkpoint` is the only switch: a `trust_checkpoint` given among a script's
    `--policy-kwargs` is a `ValueError`."""
    for item in getattr(args, "policy_kwargs", ()) or ():
        if str(item).partition("=")[0].strip() == "trust_checkpoint":
            raise ValueError(
                "--policy-kwargs may not set trust_checkpoint: give --trust-checkpoint (the one "
                "switch that lets a checkpoint with pickles load, after its warning)"
            )
    if getattr(args, "trust_checkpoint", False) and policy.startswith(("sb3:", "rllib:")):
        return {"trust_checkpoint": True}
    return {}


def missing_dependency(err: ModuleNotFoundError, extra: str | None = None) -> None:
    """For a script's optional imports: one line and exit 2 if the module is an optional
    dependency (naming the install command of `extra`, the script's extra, or else of the
    module's own), else the error as it is."""
    message = missing_extra_message(err, extra=extra) if extra else user_error(err)
    if message is None:
        raise err
    print(f"error: {message}", file=sys.stderr)
    sys.exit(2)


_BOX = re.compile(r"^[\s│╭╮╰╯─]*(.*?)[\s│╭╮╰╯─]*$")


def _parse_error(text: str) -> str:
    """The first message of a tyro error box, on one line."""
    lines = [_BOX.match(line).group(1) for line in text.splitlines()]
    lines = [line for line in lines if line]
    body: list[str] = []
    for line in lines[1:]:  # lines[0] is the box's title
        if line.startswith(("Argument helptext", "For full helptext")):
            break
        body.append(line)
    message = " ".join(body) or (lines[0] if lines else "could not parse the arguments")
    return f"{message} (see --help)"


def parse(args_type: type[T], argv: list[str]) -> T:
    """`tyro.cli` with its errors on one line (`error: ...`, exit 2); `--help` as tyro
    prints it."""
    captured = io.StringIO()
    try:
        with contextlib.redirect_stderr(captured):
            return tyro.cli(args_type, args=argv)
    except SystemExit as stop:
        if stop.code in (0, None):
            sys.stderr.write(captured.getvalue())
            raise
        print(f"error: {_parse_error(captured.getvalue())}", file=sys.stderr)
        sys.exit(2)


def guard(main: Callable[..., Any], *args: Any, debug: bool = False) -> Any:
    """`main(*args)`, a user error printed in one line with exit status 2 (`debug`: the
    traceback instead)."""
    try:
        return main(*args)
    except Exception as err:
        message = user_error(err)
        if message is None or debug:
            raise
        print(f"error: {message}", file=sys.stderr)
        sys.exit(2)


def debug_requested(argv: list[str]) -> tuple[bool, list[str]]:
    """Whether `--debug` (or `PLATOON_DEBUG=1`) was given, and `argv` without it."""
    debug = "--debug" in argv or os.environ.get("PLATOON_DEBUG") == "1"
    return debug, [a for a in argv if a != "--debug"]


def run(main: Callable[[T], Any], args_type: type[T], argv: list[str] | None = None) -> Any:
    """Parse `args_type` with tyro (plus `--debug`) and run `main`; exit 2 with one line
    on a user error (a flag tyro rejects, or a check of the arguments that fails while they
    are built, included)."""
    debug, argv = debug_requested(list(sys.argv[1:] if argv is None else argv))
    args = guard(parse, args_type, argv, debug=debug)
    return guard(main, args, debug=debug)
