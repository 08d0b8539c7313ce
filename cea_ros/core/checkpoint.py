"""The checkpoint format: an agent's state dict <-> bytes. Pure (no files); never unpickles objects.

Layout: ``MAGIC`` (8 bytes) + SHA-256 of the payload (32 bytes) + payload, where the payload is
``torch.save`` of a tree of tensors, numbers, strings, bools, None, lists and dicts (numpy arrays
are stored as tensors). Loading uses ``torch.load(weights_only=True)``, so a checkpoint cannot run
code, and the digest catches a truncated or corrupted file before torch sees it.
"""

from __future__ import annotations

import hashlib
import io
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import torch

MAGIC = b"CEACKPT1"
FORMAT = 1
"""Version of the :class:`Envelope` layout."""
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


@dataclass(frozen=True)
class Envelope:
    """What a checkpoint file holds: the agent's state dict and what it takes to resume it.

    The agent node writes ``algo``, ``spec_json``, ``agent`` and ``node``; the trainer adds its own
    counters (``trainer``) before it writes the file. One definition for every reader (the nodes,
    ``run_stack.py``, ``evaluate.py``).
    """

    algo: str
    """The agent's algorithm name (the factory's)."""
    spec_json: str
    """The EnvSpec the agent was built for, as JSON."""
    agent: dict[str, Any]
    """The agent's ``state_dict()``."""
    node: dict[str, int] = field(default_factory=dict)
    """The agent node's counters: ``actions``, ``transitions``."""
    trainer: dict[str, int] = field(default_factory=dict)
    """The trainer's counters when it asked: ``steps``, ``episodes``, ``next_episode``."""
    format: int = FORMAT

    def pack(self) -> bytes:
        """The checkpoint bytes."""
        return pack_state(
            {
                "format": self.format,
                "algo": self.algo,
                "spec": self.spec_json,
                "agent": self.agent,
                "node": dict(self.node),
                "trainer": dict(self.trainer),
            }
        )

    @classmethod
    def unpack(cls, data: bytes) -> Envelope:
        """Check and read checkpoint bytes; :class:`CheckpointError` names what is wrong or missing."""
        state = unpack_state(data)
        missing = [k for k in ("algo", "spec", "agent") if k not in state]
        if missing:
            raise CheckpointError(f"checkpoint has no {', '.join(missing)}: it was not written by an agent node")
        if state.get("format", FORMAT) != FORMAT:
            raise CheckpointError(
                f"checkpoint format {state.get('format')!r} is not {FORMAT}; this version reads {FORMAT}"
            )
        return cls(
            algo=str(state["algo"]),
            spec_json=str(state["spec"]),
            agent=state["agent"],
            node={k: int(v) for k, v in (state.get("node") or {}).items()},
            trainer={k: int(v) for k, v in (state.get("trainer") or {}).items()},
            format=int(state.get("format", FORMAT)),
        )

    def with_trainer(self, counters: dict[str, int]) -> Envelope:
        """A copy carrying the trainer's counters."""
        return replace(self, trainer=dict(counters))
