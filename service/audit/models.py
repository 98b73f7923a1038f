"""Audit records: every alias move, every deployment, every token change."""

from __future__ import annotations

from sqlalchemy import String, Text
from sqlalchemy.orm import Mapped, mapped_column

from service.db import Base, Created, CreatedBy, IntPk


class AuditEvent(Base):
    __tablename__ = "audit_events"

    id: Mapped[IntPk]
    at: Mapped[Created]
    actor_token_id: Mapped[CreatedBy]
    actor: Mapped[str] = mapped_column(String(200))
    action: Mapped[str] = mapped_column(String(64), index=True)
    resource: Mapped[str] = mapped_column(String(200), index=True)
    details_json: Mapped[str] = mapped_column(Text, default="{}")
    request_id: Mapped[str | None] = mapped_column(String(64), nullable=True)
