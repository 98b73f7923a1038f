"""HTTP conventions shared by the views: ETags, If-Match, pagination, Idempotency-Key."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import Any

from fastapi import Request
from sqlalchemy import select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session
from starlette.responses import Response

from service.common.jsonutil import RawJSON, dumps
from service.problems import Problem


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
def request_fingerprint(request: Request, body: bytes) -> str:
    h = hashlib.sha256()
    h.update(request.method.encode())
    h.update(b"\0")
    h.update(request.url.path.encode())
    h.update(b"\0")
    h.update(body)
    return h.hexdigest()


def idempotent_replay(
    db: Session, request: Request, token_id: int, key: str | None, fingerprint: str
) -> Response | None:
    """The stored response for ``key`` if this request was seen before, else None.

    The same key with a different request is a 409 (the key must not be reused).
    """
    if not key:
        return None
    from service.jobs.models import IdempotencyRecord

    if len(key) > 200:
        raise Problem(
            400,
            "Bad request",
            "Idempotency-Key: at most 200 characters",
            slug="bad-request",
            errors=[{"field": "header.Idempotency-Key", "reason": "at most 200 characters"}],
        )
    rec = db.scalar(
        select(IdempotencyRecord).where(
            IdempotencyRecord.token_id == token_id, IdempotencyRecord.key == key
        )
    )
    if rec is None:
        return None
    if rec.request_hash != fingerprint or rec.path != request.url.path:
        raise Problem(
            409,
            "Conflict",
            "Idempotency-Key was already used for a different request",
            slug="idempotency-key-reused",
            errors=[{"field": "header.Idempotency-Key", "reason": "reused with another request"}],
        )
    headers = {"Idempotent-Replayed": "true"}
    if rec.location:
        headers["Location"] = rec.location
    return RawJSON(rec.response_body, status_code=rec.status_code, headers=headers)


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
    """Remember the response (in the same transaction as the work it describes)."""
    if not key:
        return
    from service.jobs.models import IdempotencyRecord

    db.add(
        IdempotencyRecord(
            token_id=token_id,
            key=key,
            method=request.method,
            path=request.url.path,
            request_hash=fingerprint,
            status_code=status_code,
            response_body=body,
            location=location,
        )
    )
    try:
        db.flush()
    except IntegrityError:  # a concurrent request with the same key won the race
        raise Problem(
            409,
            "Conflict",
            "a request with this Idempotency-Key is already being processed",
            slug="idempotency-key-in-use",
        ) from None
