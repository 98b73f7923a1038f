"""Annotated dependencies: database session, caller, role checks, pagination."""

from __future__ import annotations

import contextlib
import logging
from collections.abc import AsyncIterator, Awaitable, Callable
from typing import Annotated

from fastapi import Depends, Header, Query, Request
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool

from service.auth.authn import Authenticator, too_many
from service.auth.models import Role
from service.auth.service import Principal, hash_token
from service.common.http import Page
from service.common.types import MAX_ID
from service.db import Database
from service.problems import Problem, db_connection_lost
from service.settings import Settings

log = logging.getLogger("parcal.service")
_READ_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})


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


def _unauthorized(detail: str) -> Problem:
    return Problem(
        401,
        "Unauthorized",
        detail,
        slug="unauthorized",
        headers={"WWW-Authenticate": 'Bearer realm="parcal"'},
    )


def _check_header(request: Request) -> str:
    header = request.headers.get("authorization")
    if not header:
        raise _unauthorized("an API token is required: Authorization: Bearer <token>")
    scheme, _, token = header.partition(" ")
    token = token.strip()
    if scheme.lower() != "bearer" or not token:
        raise _unauthorized("Authorization must be 'Bearer <token>'")
    return token


def _verify(request: Request, token: str) -> Principal | None:
    auth: Authenticator = request.app.state.auth
    with get_database(request).read() as session:
        return auth.verify(session, token)


async def get_principal(request: Request) -> Principal:
    """The caller's principal from ``Authorization: Bearer``; 401 otherwise.

    A cache hit costs a dict lookup on the event loop. Otherwise the client
    address's failed-auth bucket is checked (429 when empty), a malformed token
    is refused without a lookup, and a well-formed one is verified in the
    threadpool: blocking the loop on a pooled connection could deadlock, because
    the loop is what returns connections (session teardown). See
    :mod:`service.auth.authn`.
    """
    token = _check_header(request)
    auth: Authenticator = request.app.state.auth
    h = hash_token(token)
    principal = auth.cache.get(h)
    if principal is None:
        address = request.client.host if request.client else "unknown"
        wait = auth.limiter.retry_after(address)
        if wait is not None:
            raise too_many(wait)
        if auth.well_formed(token):
            principal = await run_in_threadpool(_verify, request, token)
        if principal is None:
            auth.limiter.failed(address)
            raise _unauthorized("the API token is unknown or revoked")
        auth.cache.put(h, principal)
    request.state.principal = principal
    return principal


def require(role: Role) -> Callable[[Request], Awaitable[Principal]]:
    """A dependency that needs a token with at least ``role``.

    ``async`` so that FastAPI runs it on the event loop instead of a thread hop.
    """

    async def dep(request: Request) -> Principal:
        p = await get_principal(request)
        if not p.allows(role):
            raise Problem(
                403,
                "Forbidden",
                f"this needs the {role.name} role; the token has {p.role.name}",
                slug="forbidden",
            )
        return p

    dep.__name__ = f"require_{role.name}"
    return dep


Viewer = Annotated[Principal, Depends(require(Role.viewer))]
Operator = Annotated[Principal, Depends(require(Role.operator))]
Deployer = Annotated[Principal, Depends(require(Role.deployer))]
Admin = Annotated[Principal, Depends(require(Role.admin))]


def get_page(
    request: Request,
    limit: Annotated[int, Query(ge=1, le=1000, description="Page size.")] = 50,
    after: Annotated[
        int, Query(ge=0, le=MAX_ID, description="Return items with id > after.")
    ] = 0,
) -> Page:
    settings = get_settings(request)
    return Page(limit=min(limit, settings.max_page_size), after=after)


Pagination = Annotated[Page, Depends(get_page)]


def request_id(request: Request) -> str | None:
    rid: str | None = getattr(request.state, "request_id", None)
    return rid


RequestId = Annotated[str | None, Depends(request_id)]


#: The Idempotency-Key header of the POSTs that start work (sessions, jobs, versions,
#: deployments, workflows).
IdemKey = Annotated[
    str | None, Header(description="Retries with the same key return the first response")
]
