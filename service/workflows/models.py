"""Tables of the factory reconfiguration workflow: one row per workflow, one per step."""

from __future__ import annotations

import datetime as dt

from sqlalchemy import ForeignKey, Integer, String, Text, UniqueConstraint
from sqlalchemy.orm import Mapped, mapped_column

from service.db import Base, Created, CreatedBy, IntPk, MaybeTime, UTCDateTime, utcnow

#: Workflow states: ``queued`` (waiting for a runner), ``running`` (a runner holds the
#: lease), ``awaiting-approval`` (validated, a person approves), ``succeeded``, ``failed``.
WORKFLOW_STATUSES = ("queued", "running", "awaiting-approval", "succeeded", "failed")
#: Step states; a step left ``running`` by a crashed runner is run again on resume.
STEP_STATUSES = ("pending", "running", "waiting", "succeeded", "failed")


class Workflow(Base):
    __tablename__ = "workflows"

    id: Mapped[IntPk]
    kind: Mapped[str] = mapped_column(String(32))
    robot_id: Mapped[int] = mapped_column(ForeignKey("robots.id"), index=True)
    status: Mapped[str] = mapped_column(String(20), index=True)
    current_step: Mapped[str | None] = mapped_column(String(40), nullable=True)
    params_json: Mapped[str] = mapped_column(Text)
    result_json: Mapped[str] = mapped_column(Text, default="{}")
    error: Mapped[str | None] = mapped_column(Text, nullable=True)
    lease_owner: Mapped[str | None] = mapped_column(String(200), nullable=True)
    lease_expires_at: Mapped[MaybeTime]
    created_by_id: Mapped[CreatedBy]
    created_at: Mapped[Created]
    updated_at: Mapped[dt.datetime] = mapped_column(UTCDateTime, default=utcnow)


class WorkflowStep(Base):
    __tablename__ = "workflow_steps"
    __table_args__ = (UniqueConstraint("workflow_id", "index", name="uq_workflow_step"),)

    id: Mapped[IntPk]
    workflow_id: Mapped[int] = mapped_column(
        ForeignKey("workflows.id", ondelete="CASCADE"), index=True
    )
    index: Mapped[int] = mapped_column(Integer)
    name: Mapped[str] = mapped_column(String(40))
    status: Mapped[str] = mapped_column(String(20), default="pending")
    attempt: Mapped[int] = mapped_column(Integer, default=0)
    started_at: Mapped[MaybeTime]
    finished_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime, nullable=True)
    output_json: Mapped[str] = mapped_column(Text, default="{}")
    error: Mapped[str | None] = mapped_column(Text, nullable=True)
