"""Import every table so that ``Base.metadata`` is complete (for Alembic's env).

Each ORM model lives in its domain (``service/<domain>/models.py``); the
idempotency keys of the POSTs are shared (:mod:`service.common.idempotency`).
"""

from service.audit.models import AuditEvent
from service.auth.models import ApiToken
from service.common.idempotency import IdempotencyRecord
from service.console.models import ConsoleSession
from service.db import Base
from service.deployments.models import Collection, Deployment
from service.jobs.models import Job, JobDispatch, JobProgress
from service.robots.models import Configuration, RobotRecord
from service.schedules.models import AcceptanceRule, DriftFlag, Schedule, ScheduleRun
from service.sessions.models import MeasurementSession
from service.versions.models import Alias, ModelVersion, VersionTag
from service.workflows.models import Workflow, WorkflowStep

__all__ = [
    "AcceptanceRule",
    "Alias",
    "ApiToken",
    "AuditEvent",
    "Base",
    "Collection",
    "Configuration",
    "ConsoleSession",
    "Deployment",
    "DriftFlag",
    "IdempotencyRecord",
    "Job",
    "JobDispatch",
    "JobProgress",
    "MeasurementSession",
    "ModelVersion",
    "RobotRecord",
    "Schedule",
    "ScheduleRun",
    "VersionTag",
    "Workflow",
    "WorkflowStep",
]
