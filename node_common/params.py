"""ROS parameters from frozen config dataclasses: one set of defaults, declared and validated.

Each field of the dataclass becomes a parameter of the same name, typed by its default and
described by the field's docstring (``ros2 param describe``); the node reads them back into an
instance, whose ``__post_init__`` validates the values.
"""

from __future__ import annotations

import ast
import dataclasses
import functools
import inspect
import textwrap
from typing import Any, TypeVar, cast

from rcl_interfaces.msg import ParameterDescriptor

T = TypeVar("T")

_ALLOWED = (bool, int, float, str)


@functools.cache
def field_docs(cls: type) -> dict[str, str]:
    """The docstrings written under the fields of a dataclass (``x: int = 0`` then ``\"\"\"...\"\"\"``),
    by field name, read from its source; empty when the source is not available."""
    try:
        tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    except (OSError, TypeError, SyntaxError):
        return {}
    body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
    docs: dict[str, str] = {}
    for node, nxt in zip(body, body[1:]):
        if (
            isinstance(node, ast.AnnAssign)
            and isinstance(node.target, ast.Name)
            and isinstance(nxt, ast.Expr)
            and isinstance(nxt.value, ast.Constant)
            and isinstance(nxt.value.value, str)
        ):
            docs[node.target.id] = " ".join(nxt.value.value.split())
    return docs


def declare_config(node: Any, cls: type[T], overrides: dict[str, Any] | None = None) -> T:
    """Declare one parameter per field of ``cls`` on ``node`` and build the config from them.

    ``overrides`` replace the dataclass defaults (used when a script composes nodes in one
    process); ``-p name:=value`` on the command line still wins. Invalid values raise ValueError
    from the dataclass with a message that names the parameter.
    """
    overrides = overrides or {}
    unknown = set(overrides) - {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    if unknown:
        raise ValueError(f"{cls.__name__} has no parameters {sorted(unknown)}")
    values: dict[str, Any] = {}
    for f in dataclasses.fields(cls):  # type: ignore[arg-type]
        default = overrides.get(f.name, f.default)
        if isinstance(default, tuple):
            default = list(default)
        if not isinstance(default, _ALLOWED + (list,)):
            raise TypeError(f"{cls.__name__}.{f.name}: default {default!r} is not a ROS parameter type")
        if isinstance(f.default, float) and isinstance(default, int) and not isinstance(default, bool):
            default = float(default)
        doc = f.metadata.get("doc", "") if f.metadata else ""
        doc = doc or field_docs(cast(type, cls)).get(f.name, "")
        param = node.declare_parameter(f.name, default, ParameterDescriptor(description=doc))
        v = param.value
        if isinstance(f.default, tuple):
            v = tuple(v)
        values[f.name] = v
    return cls(**values)
