"""Measurement sessions (immutable once stored)."""

from __future__ import annotations

from sqlalchemy import ForeignKey, Integer, String, Text
from sqlalchemy.orm import Mapped, mapped_column

from service.db import Base, Created, CreatedBy, IntPk, MaybeTime


class MeasurementSession(Base):
    __tablename__ = "measurement_sessions"

    id: Mapped[IntPk]
    configuration_id: Mapped[int] = mapped_column(ForeignKey("configurations.id"), index=True)
    kind: Mapped[str] = mapped_column(String(32))
    device: Mapped[str] = mapped_column(String(200), default="")
    operator: Mapped[str] = mapped_column(String(200), default="")
    measured_at: Mapped[MaybeTime]
    notes: Mapped[str] = mapped_column(Text, default="")
    n_poses: Mapped[int] = mapped_column(Integer)
    document_json: Mapped[str] = mapped_column(Text)
    content_hash: Mapped[str] = mapped_column(String(64))
    created_at: Mapped[Created]
    created_by_id: Mapped[CreatedBy]
