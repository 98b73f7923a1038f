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
        default=1.0,
        gt=0,
        # The API wakes the embedded worker through its stdin pipe the moment it stores a
        # job, deployment, collection or workflow, so the poll only catches what no request
        # announced (leases that ran out, schedules). At 0.05 s an idle worker spent a
        # quarter of a core on its queries.
        description="Embedded worker: database poll period when idle (the API wakes it at once).",
    )
