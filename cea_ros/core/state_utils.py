"""State dicts and seeds: what every learner needs to save, copy and restore itself exactly."""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
import torch


def saveable(obj: Any) -> Any:
    """A copy of ``obj`` with numpy arrays as tensors and numpy scalars as Python numbers.

    The result holds only what ``torch.load(weights_only=True)`` accepts (given ``obj`` holds
    nothing stranger than numpy values, containers and plain Python values).
    """
    if isinstance(obj, np.ndarray):
        return torch.from_numpy(np.ascontiguousarray(obj).copy())
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, dict):
        return {k: saveable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(saveable(v) for v in obj)
    return obj


def derive_seeds(seed: int, n: int) -> list[int]:
    """``n`` independent integer seeds from one seed (numpy ``SeedSequence``)."""
    return [int(s) for s in np.random.SeedSequence(int(seed)).generate_state(n)]


def clone_state(obj: Any) -> Any:
    """Deep copy of a state dict with every tensor detached, cloned and moved to the CPU."""
    if isinstance(obj, torch.Tensor):
        return obj.detach().cpu().clone()
    if isinstance(obj, dict):
        return type(obj)((k, clone_state(v)) for k, v in obj.items())
    if isinstance(obj, (list, tuple)):
        return type(obj)(clone_state(v) for v in obj)
    return copy.deepcopy(obj)


def load_optimizer_state(optimizer: torch.optim.Optimizer, state: dict[str, Any]) -> None:
    """``optimizer.load_state_dict`` that also accepts the state with string keys and lists.

    A serialiser that turns dict keys into strings (JSON-like formats) would otherwise make torch
    drop the per-parameter state silently: it looks the state up by the integer parameter ids.
    """
    per_param = {int(k): v for k, v in state["state"].items()}
    groups = [{**g, "params": [int(i) for i in g["params"]]} for g in state["param_groups"]]
    optimizer.load_state_dict({"state": per_param, "param_groups": groups})
