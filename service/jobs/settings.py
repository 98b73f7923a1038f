"""Settings of the job runner (:mod:`service.jobs.runner`), from the environment (``PARCAL_``).

They live in the jobs domain because the runner does: any process that runs a
job (a Celery task, the embedded worker, a workflow step) reads the same
leases, retries and limits. :class:`workers.settings.WorkerSettings` extends
this class with the transport's own settings (broker, reconciler, beat), so
the variable names and defaults are the same for every process.
"""

from __future__ import annotations

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict


class RunnerSettings(BaseSettings):
    """Leases, heartbeats, retries, time limits and the computation's priority."""

    model_config = SettingsConfigDict(env_prefix="PARCAL_", extra="ignore")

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
    retry_backoff_seconds: float = Field(
        default=5.0, ge=0, description="First retry delay after a transient failure (doubles)."
    )
    retry_backoff_max_seconds: float = Field(default=300.0, ge=0)
    compute_nice: int = Field(
        default=10,
        ge=0,
        le=19,
        description="Niceness of a job's computation process (the API and heartbeats first).",
    )
    test_hooks: bool = Field(
        default=False, description="Honour options.test_hooks (slow iterations) - tests only."
    )

    def heartbeat_interval(self) -> float:
        """Seconds between lease renewals: ``heartbeat_seconds``, else a quarter of the lease."""
        hb = self.heartbeat_seconds or self.lease_seconds / 4.0
        return max(min(hb, self.lease_seconds / 2.0), 0.02)
