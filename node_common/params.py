"""ROS parameters from frozen config dataclasses: one set of defaults, declared and validated.

Each field of the dataclass becomes a parameter of the same name, typed by its default; the
node reads them back into an instance, whose ``__post_init__`` validates the values.
"""

from __future__ import annotations

import dataclasses
from typing import Any, TypeVar

from rcl_interfaces.msg import ParameterDescriptor

T = TypeVar("T")

_ALLOWED = (bool, int, float, str)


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
        param = node.declare_parameter(f.name, default, ParameterDescriptor(description=doc))
        v = param.value
        if isinstance(f.default, tuple):
            v = tuple(v)
        values[f.name] = v
    return cls(**values)
