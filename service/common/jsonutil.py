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


def loads_strict(data: bytes | str, field: str = "body") -> Any:
    """Parse JSON; a 400 problem names the position on a syntax error.

    ``NaN`` / ``Infinity`` tokens are parsed (as FastAPI does) so that
    :func:`require_finite` can reject them with the path of the field.
    """
    try:
        return json.loads(data)
    except ValueError as exc:
        raise bad_request(field, f"not valid JSON: {exc}") from None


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


class RawJSON(Response):
    """A response whose body is already JSON text."""

    media_type = "application/json"


def json_response(
    doc: Any, status_code: int = 200, headers: dict[str, str] | None = None
) -> Response:
    return RawJSON(dumps(doc), status_code=status_code, headers=headers)
