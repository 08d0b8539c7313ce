"""The checkpoint format: an agent's state dict <-> bytes. Pure (no files); never unpickles objects.

Layout: ``MAGIC`` (8 bytes) + SHA-256 of the payload (32 bytes) + payload, where the payload is
``torch.save`` of a tree of tensors, numbers, strings, bools, None, lists and dicts (numpy arrays
are stored as tensors). Loading uses ``torch.load(weights_only=True)``, so a checkpoint cannot run
code, and the digest catches a truncated or corrupted file before torch sees it.
"""

from __future__ import annotations

import hashlib
import io
from typing import Any

import numpy as np
import torch

MAGIC = b"CEACKPT1"
_DIGEST = 32


class CheckpointError(ValueError):
    """The bytes are not a valid checkpoint (truncated, corrupted, wrong format); says which."""


def _to_safe(x: Any, path: str) -> Any:
    if isinstance(x, np.ndarray):
        return torch.from_numpy(np.ascontiguousarray(x))
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, torch.Tensor) or x is None or isinstance(x, (bool, int, float, str)):
        return x
    if isinstance(x, dict):
        # int keys stay ints (optimizer state dicts are keyed by parameter index)
        return {(k if isinstance(k, (int, str)) else str(k)): _to_safe(v, f"{path}.{k}") for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_to_safe(v, f"{path}[{i}]") for i, v in enumerate(x)]
    raise TypeError(
        f"checkpoint value at {path} has type {type(x).__name__}; use tensors, arrays, numbers, strings, lists or dicts"
    )


def pack_state(state: dict[str, Any]) -> bytes:
    """Serialise an agent state dict (numpy arrays become tensors)."""
    buf = io.BytesIO()
    torch.save(_to_safe(state, "state"), buf)
    payload = buf.getvalue()
    return MAGIC + hashlib.sha256(payload).digest() + payload


def unpack_state(data: bytes) -> dict[str, Any]:
    """Check and deserialise :func:`pack_state` bytes; raises :class:`CheckpointError`."""
    head = len(MAGIC) + _DIGEST
    if len(data) < head or data[: len(MAGIC)] != MAGIC:
        raise CheckpointError(f"not a cea-ros checkpoint ({len(data)} bytes, no {MAGIC!r} header)")
    digest, payload = data[len(MAGIC) : head], data[head:]
    if hashlib.sha256(payload).digest() != digest:
        raise CheckpointError(f"checkpoint is truncated or corrupted (digest mismatch over {len(payload)} bytes)")
    try:
        state = torch.load(io.BytesIO(payload), weights_only=True, map_location="cpu")
    except Exception as exc:  # torch raises several types for a bad payload
        raise CheckpointError(f"checkpoint payload could not be read safely: {exc}") from None
    if not isinstance(state, dict):
        raise CheckpointError(f"checkpoint holds a {type(state).__name__}, expected a dict")
    return state
