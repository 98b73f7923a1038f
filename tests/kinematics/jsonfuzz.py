"""Fuzzing exchange documents: replace any node of a JSON document by any JSON value.

Shared by the "never crash" property tests of the robot, session and assembly
validators: a validator must answer a document changed anywhere with its own
error naming a field, never with another exception.
"""

from __future__ import annotations

import copy
from typing import Any

from hypothesis import strategies as st


def node_paths(x: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    """The path (keys and list indices) of every node of ``x``, the root ``()`` first."""
    out = [prefix]
    if isinstance(x, dict):
        for k, v in x.items():
            out += node_paths(v, (*prefix, k))
    elif isinstance(x, list):
        for k, v in enumerate(x):
            out += node_paths(v, (*prefix, k))
    return out


def json_values(max_int: int) -> st.SearchStrategy[Any]:
    """Small JSON values: scalars (integers within +-``max_int``, NaN, inf), lists, objects."""
    return st.recursive(
        st.none()
        | st.booleans()
        | st.integers(-max_int, max_int)
        | st.floats(allow_nan=True, allow_infinity=True)
        | st.text(max_size=3),
        lambda children: (
            st.lists(children, max_size=4)
            | st.dictionaries(st.text(max_size=3), children, max_size=3)
        ),
        max_leaves=8,
    )


def replaced(doc: Any, path: tuple[Any, ...], value: Any) -> Any:
    """A copy of ``doc`` with the node at ``path`` replaced by ``value`` (``()``: ``value``)."""
    if not path:
        return value
    out = copy.deepcopy(doc)
    x = out
    for k in path[:-1]:
        x = x[k]
    x[path[-1]] = value
    return out
