"""HTTP conventions shared by the views: ETags, If-Match, pagination, Idempotency-Key."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from fastapi import Request
from sqlalchemy.orm import Session
from starlette.responses import Response

from service.common.idempotency import IdempotentPost, request_fingerprint
from service.common.jsonutil import RawJSON, dumps
from service.problems import Problem

__all__ = [
    "Page",
    "check_if_match",
    "check_if_none_match_star",
    "etag",
    "idempotent_replay",
    "idempotent_store",
    "page_response",
    "request_fingerprint",
]


def etag(kind: str, ident: int, revision: int) -> str:
    """A strong ETag for a mutable resource at ``revision``."""
    return f'"{kind}{ident}.{revision}"'


def check_if_match(request: Request, current: str | None, *, what: str) -> None:
    """412 if the request has If-Match and it does not match ``current``.

    ``current`` None means the resource does not exist: only ``If-Match: *``
    fails then (a create with ``If-None-Match: *`` is checked by the caller).
    """
    header = request.headers.get("if-match")
    if header is None:
        return
    tags = [t.strip() for t in header.split(",")]
    if current is None:
        raise Problem(
            412,
            "Precondition failed",
            f"{what} does not exist yet, If-Match cannot match",
            slug="precondition-failed",
            errors=[{"field": "header.If-Match", "reason": f"{what} does not exist"}],
        )
    if "*" in tags or current in tags or f"W/{current}" in tags:
        return
    raise Problem(
        412,
        "Precondition failed",
        f"{what} has changed: its ETag is {current}, the request's If-Match is {header}",
        slug="precondition-failed",
        current_etag=current,
        errors=[{"field": "header.If-Match", "reason": f"does not match the ETag {current}"}],
    )


def check_if_none_match_star(request: Request, exists: bool, *, what: str) -> None:
    if request.headers.get("if-none-match", "").strip() == "*" and exists:
        raise Problem(
            412,
            "Precondition failed",
            f"{what} already exists (If-None-Match: *)",
            slug="precondition-failed",
            errors=[{"field": "header.If-None-Match", "reason": f"{what} already exists"}],
        )


@dataclass(frozen=True)
class Page:
    limit: int
    after: int


def page_response(
    request: Request, items: list[dict[str, Any]], page: Page, last_id: int | None
) -> Response:
    """``{"items": [...], "next": url|null}`` plus a ``Link: <...>; rel="next"`` header."""
    next_url = None
    headers: dict[str, str] = {}
    if last_id is not None and len(items) == page.limit:
        next_url = str(request.url.include_query_params(after=last_id, limit=page.limit))
        headers["Link"] = f'<{next_url}>; rel="next"'
    return RawJSON(dumps({"items": items, "next": next_url}), headers=headers)


# ---------------------------------------------------------------- idempotency
# The views of jobs and workflows still call these two; the others use
# service.common.idempotency.IdempotentPost directly (which these delegate to).
def idempotent_replay(
    db: Session, request: Request, token_id: int, key: str | None, fingerprint: str
) -> Response | None:
    """:meth:`IdempotentPost.replay` for a precomputed ``fingerprint``."""
    return IdempotentPost.with_fingerprint(db, request, token_id, key, fingerprint).replay()


def idempotent_store(
    db: Session,
    request: Request,
    token_id: int,
    key: str | None,
    fingerprint: str,
    status_code: int,
    body: str,
    location: str | None,
) -> None:
    """:meth:`IdempotentPost.store` for a precomputed ``fingerprint``."""
    IdempotentPost.with_fingerprint(db, request, token_id, key, fingerprint).store(
        status_code, body, location
    )
