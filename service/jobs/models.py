"""Calibration job records, their per-iteration progress and their dispatch bookkeeping.

(Idempotency keys are :class:`service.common.idempotency.IdempotencyRecord`.)

The lease/heartbeat/attempt columns are for the workers' reconciler (a job
whose lease expired without a heartbeat is re-queued or failed).
"""

from __future__ import annotations

import datetime as dt

from sqlalchemy import Boolean, Float, ForeignKey, Integer, String, Text
from sqlalchemy.orm import Mapped, mapped_column

from service.db import Base, Created, CreatedBy, IntPk, MaybeTime, UTCDateTime

JOB_STATUSES = ("queued", "running", "succeeded", "failed", "cancelled")
TERMINAL = frozenset({"succeeded", "failed", "cancelled"})


class Job(Base):
    __tablename__ = "jobs"

    id: Mapped[IntPk]
    configuration_id: Mapped[int] = mapped_column(ForeignKey("configurations.id"), index=True)
    base_version_id: Mapped[int | None] = mapped_column(
        ForeignKey("model_versions.id", use_alter=True, name="fk_jobs_base_version"),
        nullable=True,
    )
    method: Mapped[str] = mapped_column(String(64))
    options_json: Mapped[str] = mapped_column(Text, default="{}")
    session_ids_json: Mapped[str] = mapped_column(Text)
    validation_session_ids_json: Mapped[str] = mapped_column(Text, default="[]")
    status: Mapped[str] = mapped_column(String(16), default="queued", index=True)
    cancel_requested: Mapped[bool] = mapped_column(Boolean, default=False)
    error_json: Mapped[str | None] = mapped_column(Text, nullable=True)
    timings_json: Mapped[str] = mapped_column(Text, default="{}")
    result_version_id: Mapped[int | None] = mapped_column(
        ForeignKey("model_versions.id", use_alter=True, name="fk_jobs_result_version"),
        nullable=True,
    )
    attempt: Mapped[int] = mapped_column(Integer, default=0)
    max_attempts: Mapped[int] = mapped_column(Integer, default=3)
    lease_owner: Mapped[str | None] = mapped_column(String(200), nullable=True)
    lease_expires_at: Mapped[MaybeTime]
    heartbeat_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime, nullable=True)
    created_at: Mapped[Created]
    started_at: Mapped[MaybeTime]
    finished_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime, nullable=True)
    created_by_id: Mapped[CreatedBy]


class JobProgress(Base):
    __tablename__ = "job_progress"

    id: Mapped[IntPk]
    job_id: Mapped[int] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"), index=True)
    attempt: Mapped[int] = mapped_column(Integer, default=1)
    iteration: Mapped[int] = mapped_column(Integer)
    metric: Mapped[str] = mapped_column(String(100))
    value: Mapped[float | None] = mapped_column(Float, nullable=True)
    at: Mapped[Created]


class JobDispatch(Base):
    """When a job id was last handed to the broker, how often, and the earliest time of
    its next try (backoff after a transient failure).

    The broker only carries job ids; this row lets the reconciler re-enqueue jobs
    whose message was lost (Redis restart, SIGKILLed worker on an embedded
    transport) without flooding the queue.
    """

    __tablename__ = "job_dispatches"

    job_id: Mapped[int] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"), primary_key=True)
    enqueued_at: Mapped[MaybeTime]
    dispatch_count: Mapped[int] = mapped_column(Integer, default=0)
    not_before: Mapped[MaybeTime]
    last_error: Mapped[str | None] = mapped_column(Text, nullable=True)
