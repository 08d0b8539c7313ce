"""The docstrings under a dataclass's fields, read from its source (no ROS): for parameter
descriptions and command-line help."""

from __future__ import annotations

import ast
import functools
import inspect
import textwrap


@functools.cache
def field_docs(cls: type) -> dict[str, str]:
    """The docstrings written under the fields of a dataclass (``x: int = 0`` then ``\"\"\"...\"\"\"``),
    by field name, read from its source and its bases' (a field inherited from a shared block, such
    as PERConfig, keeps its docstring); empty when no source is available."""
    docs: dict[str, str] = {}
    for base in reversed(cls.__mro__[1:]):
        if base is not object and "__dataclass_fields__" in vars(base):
            docs.update(field_docs(base))
    return {**docs, **_own_field_docs(cls)}


def _own_field_docs(cls: type) -> dict[str, str]:
    """The field docstrings in ``cls``'s own source."""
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
