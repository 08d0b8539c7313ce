"""ROS parameters from frozen config dataclasses: one set of defaults, declared and validated.

Each field of the dataclass becomes a parameter of the same name, typed by its default and
described by the field's docstring (``ros2 param describe``); the node reads them back into an
instance, whose ``__post_init__`` validates the values. A field ``x: int | None = None`` becomes a
parameter typed by its annotation and left unset unless given (``ros2 param get``: not set).
"""

from __future__ import annotations

import dataclasses
import types
import typing
from typing import Any, TypeVar, cast

from rcl_interfaces.msg import ParameterDescriptor
from rclpy.parameter import Parameter

from node_common.docs import field_docs

T = TypeVar("T")

_ALLOWED = (bool, int, float, str)
_UNSET_TYPES: dict[type, Parameter.Type] = {
    bool: Parameter.Type.BOOL,
    int: Parameter.Type.INTEGER,
    float: Parameter.Type.DOUBLE,
    str: Parameter.Type.STRING,
}
"""The ROS type of a parameter declared unset, by its field's annotated type."""


def _optional_type(cls: type, name: str) -> Parameter.Type:
    """The ROS type of a field annotated ``X | None`` (TypeError for anything else)."""
    hint = typing.get_type_hints(cls)[name]
    args = [a for a in typing.get_args(hint) if a is not type(None)]
    if typing.get_origin(hint) not in (typing.Union, types.UnionType) or len(args) != 1 or args[0] not in _UNSET_TYPES:
        raise TypeError(f"{cls.__name__}.{name}: a None default needs an annotation like int | None, got {hint}")
    return _UNSET_TYPES[args[0]]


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
        doc = f.metadata.get("doc", "") if f.metadata else ""
        doc = doc or field_docs(cast(type, cls)).get(f.name, "")
        if default is None:  # "the scenario's own": typed, unset unless given
            unset = node.declare_parameter(
                f.name, _optional_type(cast(type, cls), f.name), ParameterDescriptor(description=doc)
            )
            values[f.name] = unset.value
            continue
        if isinstance(default, tuple):
            default = list(default)
        if not isinstance(default, _ALLOWED + (list,)):
            raise TypeError(f"{cls.__name__}.{f.name}: default {default!r} is not a ROS parameter type")
        if isinstance(f.default, float) and isinstance(default, int) and not isinstance(default, bool):
            default = float(default)
        param = node.declare_parameter(f.name, default, ParameterDescriptor(description=doc))
        v = param.value
        if isinstance(f.default, tuple):
            v = tuple(v)
        values[f.name] = v
    return cls(**values)
