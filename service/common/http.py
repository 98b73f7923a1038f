"""HTTP conventions shared by the views: ETags, If-Match, pagination, Idempotency-Key,
and the request dependencies that do not depend on the caller (database session,
settings, page, request id; the caller's are :mod:`service.auth.deps`)."""

from __future__ import annotations

import contextlib
import logging
from collections.abc import AsyncIterator, Callable, Sequence
from dataclasses import dataclass
from typing import Annotated, Any, Protocol, TypeVar

from fastapi import Depends, Header, Query, Request
from sqlalchemy import ColumnElement, select
from sqlalchemy import inspect as sa_inspect
from sqlalchemy.orm import QueryableAttribute, Session
from starlette.responses import Response

from service.common.jsonutil import RawJSON, dumps
from service.common.types import MAX_ID
from service.db import Database
from service.problems import db_connection_lost, not_found, precondition_failed
from service.settings import Settings

log = logging.getLogger("parcal.service")
_READ_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})

__all__ = [
    "AppSettings",
    "DbSession",
    "IdemKey",
    "IfMatch",
    "Page",
    "Pagination",
    "RequestId",
    "check_etag",
    "etag",
    "get_database",
    "get_or_404",
    "get_page",
    "get_session",
    "get_settings",
    "given",
    "keyset_page",
    "newest",
    "page_of",
    "page_response",
    "request_id",
]


def etag(kind: str, ident: int, revision: int) -> str:
    """A strong ETag for a mutable resource at ``revision``."""
    return f'"{kind}{ident}.{revision}"'


def check_etag(expected: str | None, current: str | None, *, what: str) -> None:
    """412 unless ``expected`` (an If-Match value; None: no condition) matches ``current``.

    The services call it with the row they are about to change, read in the
    transaction that changes it (``SELECT ... FOR UPDATE``), so the comparison and the
    change cannot be separated by another writer. ``current`` None: the resource
    does not exist (any If-Match fails).
    """
    if expected is None:
        return
    tags = [t.strip() for t in expected.split(",")]
    if current is None:
        raise precondition_failed(
            f"{what} does not exist yet, If-Match cannot match",
            "If-Match",
            f"{what} does not exist",
        )
    if "*" in tags or current in tags or f"W/{current}" in tags:
        return
    raise precondition_failed(
        f"{what} has changed: its ETag is {current}, the request's If-Match is {expected}",
        "If-Match",
        f"does not match the ETag {current}",
        current_etag=current,
    )


M = TypeVar("M")


def get_or_404(
    db: Session, model: type[M], ident: int, what: str, *, for_update: bool = False
) -> M:
    """The ``model`` row ``ident`` (locked ``FOR UPDATE`` if asked), or the 404 problem.

    A locked row is read again from the database (``populate_existing``): what the
    session holds from before the lock may be stale.
    """
    row = db.get(
        model, ident, with_for_update=True if for_update else None, populate_existing=for_update
    )
    if row is None:
        raise not_found(what, ident)
    return row


def keyset_page(
    db: Session, model: type[M], after: int, limit: int, *where: ColumnElement[bool]
) -> list[M]:
    """At most ``limit`` rows of ``model`` with an id above ``after`` (and ``where``), by id."""
    pk = sa_inspect(model).primary_key[0]
    return list(db.scalars(select(model).where(pk > after, *where).order_by(pk).limit(limit)))


def newest(db: Session, model: type[M], limit: int, *where: ColumnElement[bool]) -> list[M]:
    """At most ``limit`` rows of ``model`` (with ``where``), the highest ids first."""
    pk = sa_inspect(model).primary_key[0]
    return list(db.scalars(select(model).where(*where).order_by(pk.desc()).limit(limit)))


def given(*filters: tuple[QueryableAttribute[Any], object]) -> list[ColumnElement[bool]]:
    """``column == value`` for each ``(column, value)`` filter whose value was given.

    A value of None or ``""`` (an empty query parameter) is no filter; ``0`` is one.
    """
    return [column == value for column, value in filters if value is not None and value != ""]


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


class _Row(Protocol):
    id: int


R = TypeVar("R", bound=_Row)


def page_of(
    request: Request, page: Page, rows: Sequence[R], view: Callable[[R], dict[str, Any]]
) -> Response:
    """:func:`page_response` of ``rows`` (ordered by id), each written by ``view``."""
    return page_response(request, [view(r) for r in rows], page, rows[-1].id if rows else None)


# ---------------------------------------------------------------- request dependencies
def get_database(request: Request) -> Database:
    db: Database = request.app.state.db
    return db


def get_settings(request: Request) -> Settings:
    settings: Settings = request.app.state.settings
    return settings


async def get_session(request: Request) -> AsyncIterator[Session]:
    """A session per request: deferred read transaction for GET, write transaction otherwise.

    Views commit explicitly when their work is done; anything left is rolled back.
    An async generator on purpose: a sync one would need a threadpool thread for
    its teardown, and under load every thread can be waiting for a pooled
    connection that only that teardown would return (a deadlock until the pool
    timeout). Creating a Session does no I/O; closing it returns the connection.
    """
    db = get_database(request)
    factory = db.read if request.method in _READ_METHODS else db.write
    session = factory()
    try:
        yield session
    finally:
        _close(session)


def _close(session: Session) -> None:
    """Close ``session``; a failure here must not escape.

    The teardown runs after the response is sent: an error raised now (the rollback
    of a connection that ``pg_terminate_backend`` cut after the commit) cannot become a
    problem response, and uvicorn would close the keep-alive connection under the
    client's next request instead (docs/chaos.md, finding 1). The connection is
    invalidated, so the pool opens a fresh one.
    """
    try:
        session.close()
    except Exception as exc:
        if db_connection_lost(exc):
            log.warning("database connection lost at the end of a request: %s", exc)
        else:
            log.exception("closing a database session failed")
        with contextlib.suppress(Exception):
            session.invalidate()


DbSession = Annotated[Session, Depends(get_session)]
AppSettings = Annotated[Settings, Depends(get_settings)]


def get_page(
    request: Request,
    limit: Annotated[int, Query(ge=1, le=1000, description="Page size.")] = 50,
    after: Annotated[int, Query(ge=0, le=MAX_ID, description="Return items with id > after.")] = 0,
) -> Page:
    settings = get_settings(request)
    return Page(limit=min(limit, settings.max_page_size), after=after)


Pagination = Annotated[Page, Depends(get_page)]


def request_id(request: Request) -> str | None:
    rid: str | None = getattr(request.state, "request_id", None)
    return rid


RequestId = Annotated[str | None, Depends(request_id)]


#: The If-Match header of the changes that honour it (the view passes it to the service as
#: ``expected_etag``; the service compares it with the row's ETag in its transaction).
IfMatch = Annotated[
    str | None,
    Header(
        alias="If-Match",
        description="The ETag the change expects (412 if the resource has another)",
    ),
]

#: The Idempotency-Key header of the POSTs that start work (sessions, jobs, versions,
#: deployments, workflows).
IdemKey = Annotated[
    str | None, Header(description="Retries with the same key return the first response")
]
