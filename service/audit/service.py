"""Writing and listing audit records (in the same transaction as the change)."""

from __future__ import annotations

import json
from typing import Any, Protocol

from sqlalchemy.orm import Session

from service.audit.models import AuditEvent
from service.common.http import given, keyset_page
from service.db import dumps


class Actor(Protocol):
    """Who did it: what an audit record keeps of the caller.

    :class:`service.auth.service.Principal` is one; a protocol here so that the
    audit trail (written by every domain, auth included) depends on no domain.
    """

    @property
    def token_id(self) -> int | None: ...

    @property
    def name(self) -> str: ...


def record(
    db: Session,
    who: Actor,
    action: str,
    resource: str,
    details: dict[str, Any],
    request_id: str | None = None,
) -> AuditEvent:
    ev = AuditEvent(
        actor_token_id=who.token_id,
        actor=who.name,
        action=action,
        resource=resource,
        details_json=dumps(details),
        request_id=request_id,
    )
    db.add(ev)
    db.flush()
    return ev


def list_events(
    db: Session, after: int, limit: int, action: str | None = None, resource: str | None = None
) -> list[AuditEvent]:
    where = given((AuditEvent.action, action), (AuditEvent.resource, resource))
    return keyset_page(db, AuditEvent, after, limit, *where)


def event_view(ev: AuditEvent) -> dict[str, Any]:
    return {
        "id": ev.id,
        "at": ev.at.isoformat(),
        "actor": ev.actor,
        "actor_token_id": ev.actor_token_id,
        "action": ev.action,
        "resource": ev.resource,
        "details": json.loads(ev.details_json),
        "request_id": ev.request_id,
    }
