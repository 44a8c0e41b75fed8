"""Optional dependencies: which extra of `pyproject.toml` installs each, and the one message that
every script and [`make_policy`][baselines.registry.make_policy] gives when one is missing.

The extras that bring in torch install the CPU build first (`pip install torch==2.13.0`, the
version the project is tested with): a plain `pip install -e ".[rl]"` would let pip pick the
default torch wheel, a multi-GB CUDA build.
"""

from __future__ import annotations

EXTRAS: dict[str, str] = {
    "torch": "rl",
    "stable_baselines3": "rl",
    "sb3_contrib": "rl",
    "safetensors": "rl",
    "tensorboard": "rl",
    "tqdm": "rl",
    "ray": "rllib",
    "torchrl": "torchrl",
    "tensordict": "torchrl",
    "benchmarl": "benchmarl",
    "tianshou": "tianshou",
    "rliable": "benchmark",
    "imageio": "video",
    "imageio_ffmpeg": "video",
    "mpe2": "bench",
    "vmas": "bench",
    "tyro": "scripts",
    "rich": "scripts",
}
"""Top-level module of each optional dependency -> the extra that installs it."""

TORCH_EXTRAS = ("rl", "rllib", "torchrl", "benchmarl", "tianshou", "bench")
"""The extras that depend on torch (the CPU wheel goes first)."""

TORCH_CPU = "torch==2.13.0"
"""The torch the project is tested with, installed before an extra that needs torch."""


def install_command(extra: str) -> str:
    """The command that installs `extra` (CPU torch first where the extra needs torch)."""
    if extra not in set(EXTRAS.values()):
        raise ValueError(f"unknown extra {extra!r}; extras: {sorted(set(EXTRAS.values()))}")
    command = f'pip install -e ".[{extra}]"'
    if extra in TORCH_EXTRAS:
        return f"pip install {TORCH_CPU}, then {command}"
    return command


def missing_extra_message(
    err: ModuleNotFoundError, what: str | None = None, extra: str | None = None
) -> str | None:
    """The one-line message for a missing optional dependency, or `None` if the missing module
    is not one (a bug, or a dependency every install has).

    Parameters
    ----------
    err
        The import error.
    what
        What needed it (e.g. `"policy 'ppo-1'"`), put at the front of the message.
    extra
        The extra that installs everything the caller needs (e.g. `"torchrl"` for a script
        that imports torch first and torchrl next); default: the missing module's own.
    """
    top = (err.name or "").partition(".")[0]
    if top not in EXTRAS:
        return None
    head = f"{what} needs {top}" if what else f"No module named {top!r}"
    return f"{head} (install with: {install_command(extra or EXTRAS[top])})"


class MissingExtraError(ModuleNotFoundError):
    """An optional dependency is missing; the message names the install command."""


def missing_extra(
    err: ModuleNotFoundError, what: str | None = None, extra: str | None = None
) -> ModuleNotFoundError:
    """A [`MissingExtraError`][baselines.extras.MissingExtraError] with the one-line message of
    `err` (raise it `from err`), or `err` itself when the module is not an optional one."""
    message = missing_extra_message(err, what, extra)
    if message is None:
        return err
    return MissingExtraError(message, name=err.name)
