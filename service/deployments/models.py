"""Deployments (a version pushed to a controller) and collection jobs (a pose plan measured).

:class:`Deployment` is the ``deployments`` table of the initial schema,
extended by migration ``0003_deployments`` with the gateway's outcome
(attempts, NACK reason, model and active hashes, lease).
"""

from __future__ import annotations

import datetime as dt

from sqlalchemy import BigInteger, Boolean, ForeignKey, Integer, String, Text
from sqlalchemy.orm import Mapped, mapped_column

from service.db import Base, Created, CreatedBy, IntPk, MaybeTime, UTCDateTime

__all__ = ["COLLECTION_STATES", "DEPLOYMENT_STATES", "Collection", "Deployment"]

#: pending -> pushing -> deployed (ACK verified) | rejected (final NACK) | failed.
DEPLOYMENT_STATES = ("pending", "pushing", "deployed", "rejected", "failed")
#: pending -> running -> done (session stored) | failed.
COLLECTION_STATES = ("pending", "running", "done", "failed")


class Collection(Base):
    """A request to measure a session on a robot through the gateway (a worker runs it)."""

    __tablename__ = "collections"

    id: Mapped[IntPk]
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
    lease_expires_at: Mapped[MaybeTime]
    created_at: Mapped[Created]
    created_by_id: Mapped[CreatedBy]
    started_at: Mapped[MaybeTime]
    finished_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime, nullable=True)


class Deployment(Base):
    """A request to put a version on a robot controller (pushed by the gateway workers)."""

    __tablename__ = "deployments"

    id: Mapped[IntPk]
    version_id: Mapped[int] = mapped_column(ForeignKey("model_versions.id"), index=True)
    controller: Mapped[str] = mapped_column(String(200))
    status: Mapped[str] = mapped_column(String(20), default="pending")
    detail: Mapped[str] = mapped_column(Text, default="")
    created_at: Mapped[Created]
    created_by_id: Mapped[CreatedBy]
    # The gateway's outcome (migration 0003_deployments; written by service.py here).
    attempts: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    tries: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    nack_reason: Mapped[str | None] = mapped_column(String(32), nullable=True)
    model_hash: Mapped[str | None] = mapped_column(String(64), nullable=True)
    active_hash: Mapped[str | None] = mapped_column(String(64), nullable=True)
    previous_hash: Mapped[str | None] = mapped_column(String(64), nullable=True)
    transfer_id: Mapped[int | None] = mapped_column(BigInteger, nullable=True)
    version_label: Mapped[str | None] = mapped_column(String(100), nullable=True)
    move_alias: Mapped[bool] = mapped_column(Boolean, default=True, server_default="1")
    lease_owner: Mapped[str | None] = mapped_column(String(200), nullable=True)
    lease_expires_at: Mapped[MaybeTime]
    started_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime, nullable=True)
    finished_at: Mapped[MaybeTime]
    outcome_json: Mapped[str] = mapped_column(Text, default="{}", server_default="{}")
