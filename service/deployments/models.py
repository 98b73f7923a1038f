"""Collection jobs: drive the robot through a pose plan and store the measured session.

The deployment record itself is :class:`service.versions.models.Deployment`
(the registry's table, extended by migration ``0003_deployments`` with the
gateway's outcome: attempts, NACK reason, model and active hashes, lease).
"""

from __future__ import annotations

import datetime as dt

from sqlalchemy import ForeignKey, Integer, String, Text
from sqlalchemy.orm import Mapped, mapped_column

from service.db import Base, UTCDateTime, utcnow
from service.versions.models import Deployment

__all__ = ["COLLECTION_STATES", "DEPLOYMENT_STATES", "Collection", "Deployment"]

#: pending -> pushing -> deployed (ACK verified) | rejected (final NACK) | failed.
DEPLOYMENT_STATES = ("pending", "pushing", "deployed", "rejected", "failed")
#: pending -> running -> done (session stored) | failed.
COLLECTION_STATES = ("pending", "running", "done", "failed")


class Collection(Base):
    """A request to measure a session on a robot through the gateway (a worker runs it)."""

    __tablename__ = "collections"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    configuration_id: Mapped[int] = mapped_column(ForeignKey("configurations.id"), index=True)
    controller: Mapped[str] = mapped_column(String(200))
    status: Mapped[str] = mapped_column(String(20), default="pending", index=True)
    #: actuated joint targets, JSON (P, n_act), rad / mm
    plan_json: Mapped[str] = mapped_column(Text)
    plan_source: Mapped[str] = mapped_column(String(20))  # "explicit" | "sampled"
    n_poses: Mapped[int] = mapped_column(Integer)
    session_id: Mapped[int | None] = mapped_column(
        ForeignKey("measurement_sessions.id"), nullable=True
    )
    detail: Mapped[str] = mapped_column(Text, default="")
    tries: Mapped[int] = mapped_column(Integer, default=0)
    lease_owner: Mapped[str | None] = mapped_column(String(200), nullable=True)
    lease_expires_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime, nullable=True)
    created_at: Mapped[dt.datetime] = mapped_column(UTCDateTime, default=utcnow)
    created_by_id: Mapped[int | None] = mapped_column(ForeignKey("api_tokens.id"), nullable=True)
    started_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime, nullable=True)
    finished_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime, nullable=True)
