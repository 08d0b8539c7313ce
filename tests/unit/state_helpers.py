"""State-dict helpers shared by the backbone tests."""

from __future__ import annotations

import io
from typing import Any

import torch


def saved(state: Any) -> Any:
    """``state`` after a torch.save / torch.load(weights_only=True) round trip."""
    f = io.BytesIO()
    torch.save(state, f)
    f.seek(0)
    return torch.load(f, weights_only=True)


def assert_same(a: Any, b: Any, path: str = "state") -> None:
    """Exact equality of two state trees: types (a list and a tuple count as the same sequence —
    the checkpoint format stores tuples as lists), tensor dtypes and values, dict key order."""
    same_kind = (
        type(a) is type(b)
        or all(isinstance(x, dict) for x in (a, b))
        or all(isinstance(x, (list, tuple)) for x in (a, b))
    )
    assert same_kind, path
    if isinstance(a, torch.Tensor):
        assert a.dtype == b.dtype and torch.equal(a, b), path
    elif isinstance(a, dict):
        assert list(a) == list(b), path
        for k in a:
            assert_same(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            assert_same(x, y, f"{path}[{i}]")
    else:
        assert a == b, path
