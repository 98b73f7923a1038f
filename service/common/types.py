"""Input types shared by every route: ids and text.

Ids are 32-bit database keys (``INTEGER`` on PostgreSQL, where a bind parameter is cast
to the column type, so 2**31 is an error there and 2**63 one on SQLite). Every id a
client sends (path, query or body) has the bounds 1 .. :data:`MAX_ID`: out of range is
a 422 problem naming the parameter, never a database error.

Text a client sends must not contain NUL (PostgreSQL text cannot hold it) or lone UTF-16
surrogates (``"\\ud800"`` in JSON: not encodable as UTF-8, so neither storable nor
printable). :func:`text_problem` is the one check; :data:`Text` applies it to path and
query parameters and pydantic fields, :func:`check_text` to values of free-form bodies,
and :func:`service.common.jsonutil.parse_json` to every string of a JSON body.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from typing import Annotated, Any

from fastapi import Path, Query
from pydantic import AfterValidator, Field

from service.problems import invalid

#: The largest id (32-bit signed ``INTEGER`` columns).
MAX_ID = 2**31 - 1

_BAD_TEXT = re.compile("[\x00\ud800-\udfff]")


def text_problem(value: str) -> str | None:
    """Why ``value`` cannot be stored as text, or None if it can."""
    m = _BAD_TEXT.search(value)
    if m is None:
        return None
    if m[0] == "\x00":
        return f"must not contain a NUL character (at index {m.start()})"
    return f"must not contain a lone UTF-16 surrogate (U+{ord(m[0]):04X} at index {m.start()})"


def _text(value: str) -> str:
    reason = text_problem(value)
    if reason is not None:
        raise ValueError(reason)
    return value


def check_text(value: Any, field: str) -> Any:
    """``value`` unchanged; a 422 naming ``field`` if it is a string that cannot be stored."""
    if isinstance(value, str):
        reason = text_problem(value)
        if reason is not None:
            raise invalid(field, reason)
    return value


def is_id(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and 1 <= value <= MAX_ID


def check_id(value: Any, field: str, what: str = "an id") -> int:
    """``value`` if it is an id (an integer 1 .. 2^31-1), else a 422 naming ``field``."""
    if not is_id(value):
        raise invalid(field, f"must be {what}: an integer from 1 to {MAX_ID}")
    return int(value)


def one_of(choices: Sequence[str]) -> Any:
    """The query parameter of a text filter that takes one of ``choices`` (listed as its
    description): ``status: Annotated[Text | None, one_of(STATES)] = None``; the view
    checks the value with :func:`check_one_of`."""
    return Query(description=", ".join(choices))


def check_one_of(value: str | None, choices: Sequence[str], field: str) -> None:
    """Nothing if ``value`` is None or one of ``choices``; else a 422 naming ``field``."""
    if value is not None and value not in choices:
        raise invalid(field, f"must be one of {', '.join(choices)}")


#: A string parameter or field with the text check (NUL, lone surrogates).
Text = Annotated[str, AfterValidator(_text)]

#: An id in a path: ``robot_id: PathId``.
PathId = Annotated[int, Path(ge=1, le=MAX_ID, description="An id (1 .. 2^31-1)")]

#: An optional id in a query string (a filter).
QueryId = Annotated[int | None, Query(ge=1, le=MAX_ID, description="An id (1 .. 2^31-1)")]

#: An id field of a pydantic request model.
BodyId = Annotated[int, Field(ge=1, le=MAX_ID, strict=True)]
