"""The audit trail (deployer and admin)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query, Request
from starlette.responses import Response

from service.audit.service import event_view, list_events
from service.common.http import page_response
from service.common.routing import StrictRoute
from service.common.types import Text
from service.deps import DbSession, Deployer, Pagination

router = APIRouter(tags=["audit"], route_class=StrictRoute)


@router.get("/audit", summary="Audit records: alias moves, deployments, token changes")
def get_audit(
    db: DbSession,
    who: Deployer,
    request: Request,
    page: Pagination,
    action: Annotated[Text | None, Query(examples=["alias.move"])] = None,
    resource: Annotated[Text | None, Query(examples=["configurations/1/aliases/deployed"])] = None,
) -> Response:
    rows = list_events(db, page.after, page.limit, action, resource)
    return page_response(
        request, [event_view(e) for e in rows], page, rows[-1].id if rows else None
    )
