"""Worker settings from the environment (prefix ``PARCAL_``), beside the service's Settings.

``PARCAL_BROKER_URL`` selects Redis (production); unset means the embedded
default (a database-polling worker, see :mod:`workers.embedded`).
"""

from __future__ import annotations

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict


class WorkerSettings(BaseSettings):
    """Leases, retries, time limits and the reconciler's cadence."""

    model_config = SettingsConfigDict(env_prefix="PARCAL_", extra="ignore")

    broker_url: str | None = Field(default=None, description="Celery broker, e.g. redis://...")
    lease_seconds: float = Field(
        default=60.0, gt=0, description="A running job's lease; the worker's heartbeat renews it."
    )
    heartbeat_seconds: float | None = Field(
        default=None,
        gt=0,
        description="How often a worker renews the lease of its running job (default lease/4).",
    )
    job_time_limit_seconds: float = Field(
        default=1800.0, gt=0, description="Default per-job wall-clock limit (options.time_limit_s)."
    )
    requeue_after_seconds: float = Field(
        default=30.0, gt=0, description="Re-send a queued job not picked up after this long."
    )
    reconcile_interval_seconds: float = Field(
        default=10.0, gt=0, description="How often the reconciler runs (beat and each worker)."
    )
    retry_backoff_seconds: float = Field(
        default=5.0, ge=0, description="First retry delay after a transient failure (doubles)."
    )
    retry_backoff_max_seconds: float = Field(default=300.0, ge=0)
    schedule_interval_seconds: float = Field(
        default=30.0, gt=0, description="How often beat looks for due recalibration schedules."
    )
    compute_nice: int = Field(
        default=10,
        ge=0,
        le=19,
        description="Niceness of a job's computation process (the API and heartbeats first).",
    )
    poll_interval_seconds: float = Field(
        default=0.05, gt=0, description="Embedded worker: database poll period when idle."
    )
    test_hooks: bool = Field(
        default=False, description="Honour options.test_hooks (slow iterations) - tests only."
    )

    def heartbeat_interval(self) -> float:
        """Seconds between lease renewals: ``heartbeat_seconds``, else a quarter of the lease."""
        hb = self.heartbeat_seconds or self.lease_seconds / 4.0
        return max(min(hb, self.lease_seconds / 2.0), 0.02)
