"""Who is calling: the principal from ``Authorization: Bearer`` and the role checks.

``Viewer``, ``Operator``, ``Deployer`` and ``Admin`` are the annotated dependencies
of the routes (each needs at least that role; 401 without a valid token, 403
with too small a role). The views import them from :mod:`service.deps`, which
also holds the request's database session and the other shared dependencies.
"""

from __future__ import annotations

from collections.abc import Awaitable, Callable
from typing import Annotated

from fastapi import Depends, Request
from starlette.concurrency import run_in_threadpool

from service.auth.authn import Authenticator, too_many
from service.auth.models import Role
from service.auth.service import Principal, hash_token
from service.common.http import get_database
from service.problems import Problem

__all__ = ["Admin", "Deployer", "Operator", "Viewer", "get_principal", "require"]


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
