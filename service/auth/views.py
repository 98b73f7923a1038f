"""Token management (admin), ``/tokens/me`` and the audit trail (deployer and admin).

The audit trail's route is here, not in :mod:`service.audit`: every domain writes
audit records (:func:`service.audit.service.record`), so the audit package stays
below all of them, the caller's role checks (:mod:`service.auth.deps`) included.
"""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Body, Path, Query, Request
from sqlalchemy import select
from starlette.responses import Response

from service.audit.service import event_view, list_events, record
from service.auth.deps import Admin, Deployer, Viewer
from service.auth.models import ApiToken, Role
from service.auth.schemas import AuditEventOut, TokenCreate, TokenCreated, TokenMe, TokenOut
from service.auth.service import create_token, revoke_token, token_view
from service.common.http import DbSession, Pagination, RequestId, page_of
from service.common.jsonutil import json_response
from service.common.routing import Routes, StrictRoute
from service.common.schemas import PageOut
from service.common.types import Text, check_id

router = APIRouter(tags=["tokens"], route_class=StrictRoute)
api = Routes(router)
audit_router = APIRouter(tags=["audit"], route_class=StrictRoute)

#: A canonical positive integer id: no sign, no leading zero, no spaces or decimals
#: (``1.0``, `` 1``, ``+1`` and ``01`` are not token 1).
TOKEN_ID_PATTERN = r"^[1-9][0-9]{0,9}$"
TokenId = Annotated[
    str, Path(pattern=TOKEN_ID_PATTERN, description="Token id (a positive integer)")
]


@api.get("/tokens/me", TokenMe, "The calling token")
def me(who: Viewer) -> dict[str, Any]:
    return {"id": who.token_id, "name": who.name, "role": who.role.name}


@api.get("/tokens", PageOut[TokenOut], "List tokens (admin)")
def list_tokens(db: DbSession, who: Admin, request: Request, page: Pagination) -> Response:
    rows = list(
        db.scalars(
            select(ApiToken).where(ApiToken.id > page.after).order_by(ApiToken.id).limit(page.limit)
        )
    )
    return page_of(request, page, rows, token_view)


@api.created("/tokens", TokenCreated, "Create a token (admin); the secret is shown once")
def post_token(
    db: DbSession,
    who: Admin,
    rid: RequestId,
    body: Annotated[
        TokenCreate,
        Body(openapi_examples={"operator": {"value": {"name": "lab-pc", "role": "operator"}}}),
    ],
) -> Response:
    row, secret = create_token(db, body.name, Role[body.role], who)
    record(db, who, "token.create", f"tokens/{row.id}", {"name": row.name, "role": row.role}, rid)
    db.commit()
    return json_response(
        {**token_view(row), "token": secret}, 201, headers={"Location": f"/tokens/{row.id}"}
    )


@api.delete(
    "/tokens/{token_id}",
    None,
    "Revoke a token (admin); the last active admin token cannot be revoked (409)",
    status_code=204,
    response_class=Response,
)
def delete_token(
    token_id: TokenId, db: DbSession, who: Admin, rid: RequestId, request: Request
) -> Response:
    row = revoke_token(db, check_id(int(token_id), "path.token_id"))
    record(db, who, "token.revoke", f"tokens/{row.id}", {"name": row.name}, rid)
    db.commit()
    request.app.state.token_cache.clear()
    return Response(status_code=204)


@audit_router.get(
    "/audit",
    summary="Audit records: alias moves, deployments, token changes",
    response_model=PageOut[AuditEventOut],
)
def get_audit(
    db: DbSession,
    who: Deployer,
    request: Request,
    page: Pagination,
    action: Annotated[Text | None, Query(examples=["alias.move"])] = None,
    resource: Annotated[Text | None, Query(examples=["configurations/1/aliases/deployed"])] = None,
) -> Response:
    rows = list_events(db, page.after, page.limit, action, resource)
    return page_of(request, page, rows, event_view)
