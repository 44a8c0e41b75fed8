"""Tensors of an agent, from the bytes of a `safetensors` file, checked before they are made.

[`read_header`][baselines.rl.tensors.read_header] parses the file's header (the JSON table of
names, dtypes and shapes at its start) without touching the data;
[`load_tensors`][baselines.rl.tensors.load_tensors] compares it with the names, dtypes and
shapes a card implies, and only then lets `safetensors` build the tensors, which must be finite.
A file that declares a tensor of another shape or dtype, or one tensor more or less, is a
`ValueError` naming it, before any tensor of it is allocated.
"""

from __future__ import annotations

import json
import math
import struct
from dataclasses import dataclass

import torch
from safetensors.torch import load as load_safetensors

MAX_HEADER_BYTES = 1 << 20
"""Largest header a weights file may have (1 MiB; an agent's has about 2 KiB)."""

_ITEM_BYTES = {"F64": 8, "F32": 4, "F16": 2, "BF16": 2, "I64": 8, "I32": 4, "U8": 1, "BOOL": 1}
_TORCH_DTYPES = {torch.float64: "F64", torch.float32: "F32", torch.int64: "I64"}


@dataclass(frozen=True)
class TensorSpec:
    """The dtype (a safetensors tag such as `"F32"`) and shape of a tensor."""

    dtype: str
    shape: tuple[int, ...]

    @classmethod
    def of(cls, tensor: torch.Tensor) -> TensorSpec:
        """The spec of a tensor (float64, float32 or int64)."""
        return cls(_TORCH_DTYPES[tensor.dtype], tuple(tensor.shape))


def read_header(data: bytes, source: str) -> dict[str, TensorSpec]:
    """The tensors a safetensors file declares, by name (its `__metadata__` left out); a
    `ValueError` naming `source` if the header is not one."""
    if len(data) < 8:
        raise ValueError(f"{source} is not a safetensors file (shorter than its header length)")
    (size,) = struct.unpack("<Q", data[:8])
    if size > min(MAX_HEADER_BYTES, len(data) - 8):
        raise ValueError(f"{source}: safetensors header of {size} bytes is too large or cut")
    try:
        header = json.loads(data[8 : 8 + size])
    except (ValueError, RecursionError) as err:
        raise ValueError(f"{source}: the safetensors header is not valid JSON ({err})") from None
    if not isinstance(header, dict):
        raise ValueError(f"{source}: the safetensors header must be a JSON object")
    specs = {}
    for name, entry in header.items():
        if name == "__metadata__":
            continue
        if not isinstance(entry, dict) or entry.get("dtype") not in _ITEM_BYTES:
            raise ValueError(f"{source}: tensor {name!r} has no known dtype")
        shape = entry.get("shape")
        if not isinstance(shape, list) or not all(
            isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape
        ):
            raise ValueError(f"{source}: tensor {name!r} has no valid shape")
        specs[name] = TensorSpec(entry["dtype"], tuple(shape))
    return specs


def check_header(header: dict[str, TensorSpec], expected: dict[str, TensorSpec], source: str):
    """A `ValueError` naming the first tensor of `header` that `expected` lacks or declares with
    another dtype or shape, or the first expected tensor `header` lacks."""
    unexpected = sorted(set(header) - set(expected))
    if unexpected:
        raise ValueError(f"{source} holds unexpected tensors {unexpected[:5]}")
    missing = sorted(set(expected) - set(header))
    if missing:
        raise ValueError(f"{source} lacks the tensors {missing[:5]} of the card's architecture")
    for name, spec in expected.items():
        if header[name] != spec:
            raise ValueError(
                f"{source}: tensor {name!r} is {header[name].dtype}{list(header[name].shape)}, "
                f"the card's architecture needs {spec.dtype}{list(spec.shape)}"
            )


def load_tensors(
    data: bytes,
    expected: dict[str, TensorSpec],
    source: str,
    unbounded: tuple[str, ...] = (),
) -> dict[str, torch.Tensor]:
    """The tensors of the safetensors bytes `data`, once their header matches `expected`
    exactly ([`check_header`][baselines.rl.tensors.check_header]); a `ValueError` if one holds
    a NaN, or an infinity (except the tensors named in `unbounded`, such as the bounds of an
    observation space)."""
    check_header(read_header(data, source), expected, source)
    try:
        tensors = load_safetensors(data)
    except Exception as err:  # safetensors' own checks of the offsets
        raise ValueError(f"{source} is not a valid safetensors file: {err}") from None
    for name, tensor in tensors.items():
        if name in unbounded:
            if bool(torch.isnan(tensor).any()):
                raise ValueError(f"{source}: tensor {name!r} holds NaN values")
        elif not bool(torch.isfinite(tensor).all()):
            raise ValueError(f"{source}: tensor {name!r} holds NaN or infinite values")
    return tensors


def spec_dict(tensors: dict[str, torch.Tensor], prefix: str = "") -> dict[str, TensorSpec]:
    """The specs of a state dict, its names prefixed."""
    return {f"{prefix}{name}": TensorSpec.of(t) for name, t in tensors.items()}


def check_positive(name: str, tensor: torch.Tensor, source: str) -> None:
    """A `ValueError` unless every entry of `tensor` is > 0 (a scale) or, for a variance, >= 0
    (`name` ending in `var`)."""
    low = float(tensor.min()) if tensor.numel() else math.inf
    if name.endswith("var") and low < 0:
        raise ValueError(f"{source}: {name} holds negative variances (min {low:g})")
    if not name.endswith("var") and low <= 0:
        raise ValueError(f"{source}: {name} must be > 0 (min {low:g})")
