"""JSON helpers: strict parsing, finite checks, hashing, fast responses.

Floats are written with ``repr`` precision (Python's json does), so a float64
sent to the API comes back bit-identical.
"""

from __future__ import annotations

import hashlib
import json
import math
from typing import Any

from starlette.responses import Response

from service.problems import bad_request, invalid

#: How deeply a request's JSON may nest (the deepest document, a bulk session upload,
#: nests 7 levels).
MAX_DEPTH = 64


def parse_json(data: bytes | str, field: str = "body", max_depth: int = MAX_DEPTH) -> Any:
    """The one parser of request JSON: syntax, depth, finite numbers, storable text.

    A syntax error (or invalid UTF-8) is a 400 naming the position, nesting deeper than
    ``max_depth`` a 400, and a NaN / Infinity token or a number too large for a float
    (``1e999``), a NUL character or a lone surrogate in a string or a key a 422 naming
    the path of the value (``session.joint_values[1][0][2]``).
    """
    try:
        doc = json.loads(data)
    except RecursionError:
        raise bad_request(field, f"JSON nested deeper than {max_depth} levels") from None
    except ValueError as exc:  # JSONDecodeError, UnicodeDecodeError, int digits limit
        raise bad_request(field, f"not valid JSON: {exc}") from None
    check_tree(doc, field, max_depth)
    return doc


def check_tree(doc: Any, field: str = "body", max_depth: int = MAX_DEPTH) -> None:
    """Depth, finite numbers and storable text of a parsed document (see :func:`parse_json`)."""
    from service.common.types import text_problem

    # paths are linked (parent, key) pairs, formatted only for an error
    stack: list[tuple[Any, Any, int]] = [(doc, None, 0)]
    while stack:
        node, where, depth = stack.pop()
        if depth >= max_depth:
            raise bad_request(field, f"JSON nested deeper than {max_depth} levels")
        if isinstance(node, dict):
            for k, v in node.items():
                reason = text_problem(k)
                if reason is not None:
                    safe = k.encode("utf-8", "backslashreplace").decode()
                    raise invalid(_path((where, safe), field), f"key {reason}")
                if isinstance(v, dict | list):
                    stack.append((v, (where, k), depth + 1))
                else:
                    _check_scalar(v, (where, k), field)
        elif isinstance(node, list):
            try:  # fast path: a list of numbers whose sum is finite has only finite numbers
                if math.isfinite(sum(node)):
                    continue
            except (TypeError, OverflowError):
                pass
            for i, v in enumerate(node):
                if isinstance(v, dict | list):
                    stack.append((v, (where, i), depth + 1))
                else:
                    _check_scalar(v, (where, i), field)
        else:
            _check_scalar(node, where, field)


def _path(where: Any, field: str) -> str:
    keys: list[Any] = []
    while where is not None:
        where, key = where
        keys.append(key)
    out = ""
    for key in reversed(keys):
        out += f"[{key}]" if isinstance(key, int) else (f".{key}" if out else str(key))
    return out or field


def _check_scalar(v: Any, where: Any, field: str) -> None:
    if isinstance(v, float):
        if not math.isfinite(v):
            raise invalid(
                _path(where, field), "must be a finite number (NaN and infinity are not allowed)"
            )
    elif isinstance(v, str):
        from service.common.types import text_problem

        reason = text_problem(v)
        if reason is not None:
            raise invalid(_path(where, field), reason)


def loads_strict(data: bytes | str, field: str = "body") -> Any:
    """Same as :func:`parse_json` (the name the views used first)."""
    return parse_json(data, field)


def find_nonfinite(doc: Any, path: str = "") -> str | None:
    """The path of the first NaN or infinite number in ``doc``, or None."""
    stack: list[tuple[Any, str]] = [(doc, path)]
    while stack:
        node, p = stack.pop()
        if isinstance(node, float):
            if not math.isfinite(node):
                return p
        elif isinstance(node, dict):
            stack.extend((v, f"{p}.{k}" if p else str(k)) for k, v in node.items())
        elif isinstance(node, list):
            stack.extend((v, f"{p}[{i}]") for i, v in enumerate(node))
    return None


def require_finite(doc: Any, path: str) -> None:
    bad = find_nonfinite(doc, path)
    if bad is not None:
        raise invalid(bad, "must be a finite number (NaN and infinity are not allowed)")


def dumps(doc: Any) -> str:
    return json.dumps(doc, allow_nan=False, separators=(",", ":"))


def canonical_hash(doc: Any) -> str:
    """SHA-256 of the canonical JSON (sorted keys, repr floats) of ``doc``."""
    text = json.dumps(doc, allow_nan=False, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def nan_to_none(x: Any) -> Any:
    """Replace non-finite floats by None (JSON null) in nested lists."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, list):
        return [nan_to_none(v) for v in x]
    return x


def jsonable(x: Any) -> Any:
    """``x`` as plain JSON data: numpy arrays and scalars to lists and numbers,
    non-finite floats to None, dict keys to str, objects to their attributes.

    Calibration results carry numpy values; stored documents (versions, job
    timings, audit details) must be strict JSON.
    """
    import numpy as np

    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, np.generic):
        return jsonable(x.item())
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if x is None or isinstance(x, bool | int | str):
        return x
    if hasattr(x, "__dict__"):
        return jsonable(vars(x))
    return str(x)


class RawJSON(Response):
    """A response whose body is already JSON text."""

    media_type = "application/json"


def json_response(
    doc: Any, status_code: int = 200, headers: dict[str, str] | None = None
) -> Response:
    return RawJSON(dumps(doc), status_code=status_code, headers=headers)
