"""Tables of schedules, acceptance rules and drift flags.

(The job dispatch bookkeeping, ``job_dispatches``, is
:class:`service.jobs.models.JobDispatch`.)

* ``schedules`` / ``schedule_runs``: scheduled recalibration per configuration.
  A run is keyed by (schedule, due time) with a unique constraint, so two beat
  processes (or one restarted) create at most one job per due time.
* ``acceptance_rules``: per configuration, when a new version moves an alias.
* ``drift_flags``: a new calibration whose predicted tool poses differ from the
  deployed version's by more than the threshold.
"""

from __future__ import annotations

import datetime as dt

from sqlalchemy import Boolean, Float, ForeignKey, Integer, String, Text, UniqueConstraint
from sqlalchemy.orm import Mapped, mapped_column

from service.db import Base, Created, CreatedBy, IntPk, MaybeTime, UTCDateTime

SOURCES = ("latest-session", "gateway")
POLICIES = ("propose", "auto-approve", "auto-deploy")


class Schedule(Base):
    __tablename__ = "schedules"

    id: Mapped[IntPk]
    configuration_id: Mapped[int] = mapped_column(ForeignKey("configurations.id"), index=True)
    name: Mapped[str] = mapped_column(String(200), default="")
    interval_seconds: Mapped[float | None] = mapped_column(Float, nullable=True)
    cron: Mapped[str | None] = mapped_column(String(100), nullable=True)
    method: Mapped[str] = mapped_column(String(64))
    options_json: Mapped[str] = mapped_column(Text, default="{}")
    source: Mapped[str] = mapped_column(String(20), default="latest-session")
    policy: Mapped[str] = mapped_column(String(20), default="propose")
    enabled: Mapped[bool] = mapped_column(Boolean, default=True)
    next_run_at: Mapped[dt.datetime] = mapped_column(UTCDateTime, index=True)
    last_run_at: Mapped[MaybeTime]
    last_job_id: Mapped[int | None] = mapped_column(Integer, nullable=True)
    last_error: Mapped[str | None] = mapped_column(Text, nullable=True)
    created_at: Mapped[Created]
    created_by_id: Mapped[CreatedBy]


class ScheduleRun(Base):
    __tablename__ = "schedule_runs"
    __table_args__ = (UniqueConstraint("schedule_id", "due_at", name="uq_schedule_run_due"),)

    id: Mapped[IntPk]
    schedule_id: Mapped[int] = mapped_column(ForeignKey("schedules.id", ondelete="CASCADE"))
    due_at: Mapped[dt.datetime] = mapped_column(UTCDateTime)
    job_id: Mapped[int | None] = mapped_column(Integer, nullable=True)
    #: source 'gateway': the collection this run waits for (migration 0005)
    collection_id: Mapped[int | None] = mapped_column(Integer, nullable=True)
    policy: Mapped[str] = mapped_column(String(20))
    detail: Mapped[str] = mapped_column(Text, default="")
    created_at: Mapped[Created]


class AcceptanceRule(Base):
    """Move ``alias`` to a new version when its validation metric passes both limits.

    ``metric`` names a number in the version's metrics (dotted path, default
    ``validation.after.leg_end_distance_error_mm.mean``); ``min_improvement`` is
    how much lower it must be than the same metric of the version the alias
    points at now, ``max_value`` an absolute ceiling (both in the metric's
    unit, mm for the default).
    """

    __tablename__ = "acceptance_rules"

    configuration_id: Mapped[int] = mapped_column(ForeignKey("configurations.id"), primary_key=True)
    alias: Mapped[str] = mapped_column(String(32), default="candidate")
    metric: Mapped[str] = mapped_column(
        String(200), default="validation.after.leg_end_distance_error_mm.mean"
    )
    min_improvement: Mapped[float | None] = mapped_column(Float, nullable=True)
    max_value: Mapped[float | None] = mapped_column(Float, nullable=True)
    drift_threshold_mm: Mapped[float | None] = mapped_column(Float, nullable=True)
    drift_threshold_rad: Mapped[float | None] = mapped_column(Float, nullable=True)
    working_poses_json: Mapped[str | None] = mapped_column(Text, nullable=True)
    updated_at: Mapped[Created]


class DriftFlag(Base):
    __tablename__ = "drift_flags"

    id: Mapped[IntPk]
    configuration_id: Mapped[int] = mapped_column(ForeignKey("configurations.id"), index=True)
    version_id: Mapped[int] = mapped_column(ForeignKey("model_versions.id"))
    deployed_version_id: Mapped[int] = mapped_column(ForeignKey("model_versions.id"))
    max_translation_mm: Mapped[float] = mapped_column(Float)
    max_rotation_rad: Mapped[float] = mapped_column(Float)
    n_poses: Mapped[int] = mapped_column(Integer)
    detail: Mapped[str] = mapped_column(Text, default="")
    acknowledged: Mapped[bool] = mapped_column(Boolean, default=False)
    created_at: Mapped[Created]
