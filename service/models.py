"""Import every table so that ``Base.metadata`` is complete (for Alembic's env)."""

from service.audit.models import AuditEvent
from service.auth.models import ApiToken
from service.common.idempotency import IdempotencyRecord
from service.db import Base
from service.deployments.models import Collection, Deployment
from service.jobs.models import Job, JobDispatch, JobProgress
from service.robots.models import Configuration, RobotRecord
from service.sessions.models import MeasurementSession
from service.versions.models import Alias, ModelVersion, VersionTag

__all__ = [
    "Alias",
    "ApiToken",
    "AuditEvent",
    "Base",
    "Collection",
    "Configuration",
    "Deployment",
    "IdempotencyRecord",
    "Job",
    "JobDispatch",
    "JobProgress",
    "MeasurementSession",
    "ModelVersion",
    "RobotRecord",
    "VersionTag",
]
