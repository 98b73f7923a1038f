"""Worker settings from the environment (prefix ``PARCAL_``), beside the service's Settings.

The runner's own settings (leases, heartbeats, retries, time limits) are
:class:`service.jobs.settings.RunnerSettings`; :class:`WorkerSettings` adds the
transport's: ``PARCAL_BROKER_URL`` selects Redis (production), unset means the
embedded default (a database-polling worker, see :mod:`workers.embedded`).
"""

from __future__ import annotations

from pydantic import Field

from service.jobs.settings import RunnerSettings


class WorkerSettings(RunnerSettings):
    """The runner's settings plus the broker, the reconciler's cadence and beat."""

    broker_url: str | None = Field(default=None, description="Celery broker, e.g. redis://...")
    requeue_after_seconds: float = Field(
        default=30.0, gt=0, description="Re-send a queued job not picked up after this long."
    )
    reconcile_interval_seconds: float = Field(
        default=10.0, gt=0, description="How often the reconciler runs (beat and each worker)."
    )
    schedule_interval_seconds: float = Field(
        default=30.0, gt=0, description="How often beat looks for due recalibration schedules."
    )
    poll_interval_seconds: float = Field(
        default=0.05, gt=0, description="Embedded worker: database poll period when idle."
    )
