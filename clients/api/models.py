"""Typed response models of the parcal REST API (pydantic v2).

Each model names every field the service sends today
(``tests/clients/test_client.py::test_models_name_every_field_the_server_sends``
checks it against a live server) and keeps any further field
(``extra="allow"``): a newer server that adds a field does not break an older
client, and ``parcal ... --json`` (``model_dump``) still shows the new field.
Fields are declared in the order the server sends them, so a dump reads
like the answer. The list shapes are written once (:class:`Items`,
:class:`Page`). The models are self-contained: the SDK does not import the
server. Model documents (``parcal.robot/1``, ``parcal.session/1``) stay plain
dicts: they are exchange formats with their own JSON schemas
(``shared/formats``), not API records.
"""

from __future__ import annotations

from typing import Any, Generic, TypeVar

from pydantic import BaseModel, ConfigDict, Field

T = TypeVar("T")


class ApiModel(BaseModel):
    """Base: unknown fields are kept, field names are the wire names."""

    model_config = ConfigDict(extra="allow", populate_by_name=True, protected_namespaces=())


class Items(ApiModel, Generic[T]):
    """A whole list: ``{"items": [...]}``."""

    items: list[T]


class Page(Items[T], Generic[T]):
    """One page of a list: ``items`` and the URL of the next page (None on the last)."""

    next: str | None = None


class Health(ApiModel):
    status: str
    checks: dict[str, Any] = Field(default_factory=dict)


class Me(ApiModel):
    id: int | None
    name: str
    role: str


class Token(ApiModel):
    id: int
    name: str
    role: str
    kind: str = "generated"
    #: ``pcl_<public id>`` of a generated token; None for a bootstrap token
    prefix: str | None = None
    created_at: str = ""
    created_by: int | None = None
    revoked_at: str | None = None


class TokenCreated(Token):
    """A new token: ``token`` is the secret, shown only in this response."""

    token: str


class References(ApiModel):
    sessions: int = 0
    versions: int = 0
    jobs: int = 0


class Configuration(ApiModel):
    id: int
    robot_id: int
    label: str = ""
    source_kind: str = ""
    valid_from: str = ""
    created_at: str = ""
    n_legs: int = 0
    n_joints: int = 0
    content_hash: str = ""
    immutable: bool = False
    references: References = Field(default_factory=References)
    etag: str = ""
    robot: dict[str, Any] | None = None
    assembly: dict[str, Any] | None = None


class Robot(ApiModel):
    id: int
    name: str
    description: str = ""
    current_configuration_id: int | None = None
    created_at: str = ""
    updated_at: str = ""
    etag: str = ""
    configuration: Configuration | None = None


class Provenance(ApiModel):
    device: str = ""
    operator: str = ""
    measured_at: str | None = None
    notes: str = ""


class SessionInfo(ApiModel):
    """A stored measurement session (its document: ``Client.session_document``)."""

    id: int
    configuration_id: int
    robot_id: int
    kind: str
    n_poses: int
    provenance: Provenance = Field(default_factory=Provenance)
    content_hash: str = ""
    created_at: str = ""


class JobProgressSummary(ApiModel):
    iteration: int | None = None
    metric: str | None = None
    value: float | None = None
    url: str = ""


class JobError(ApiModel):
    title: str = ""
    detail: str = ""
    field: str | None = None


class Job(ApiModel):
    id: int
    configuration_id: int
    method: str
    options: dict[str, Any] = Field(default_factory=dict)
    session_ids: list[int] = Field(default_factory=list)
    validation_session_ids: list[int] = Field(default_factory=list)
    base_version_id: int | None = None
    status: str
    cancel_requested: bool = False
    attempt: int = 0
    progress: JobProgressSummary = Field(default_factory=JobProgressSummary)
    timings: dict[str, float] = Field(default_factory=dict)
    error: JobError | None = None
    result_version_id: int | None = None
    result_version: str | None = None
    created_at: str = ""
    started_at: str | None = None
    finished_at: str | None = None
    #: the worker holding the job's lease, and until when (the lease is renewed by heartbeats)
    heartbeat_at: str | None = None
    lease_owner: str | None = None
    lease_expires_at: str | None = None

    @property
    def finished(self) -> bool:
        """True once the job is succeeded, failed or cancelled."""
        return self.status in ("succeeded", "failed", "cancelled")


class ProgressRow(ApiModel):
    id: int
    attempt: int = 1
    iteration: int
    metric: str
    value: float | None
    at: str = ""


class Lineage(ApiModel):
    parent_version_id: int | None = None
    job_id: int | None = None
    session_ids: list[int] = Field(default_factory=list)
    validation_session_ids: list[int] = Field(default_factory=list)
    method: str | None = None
    options: dict[str, Any] = Field(default_factory=dict)
    parcal_version: str | None = None


class Version(ApiModel):
    id: int
    configuration_id: int
    number: int
    label: str
    content_hash: str
    created_at: str = ""
    created_by: int | None = None
    note: str = ""
    aliases: list[str] = Field(default_factory=list)
    tags: list[str] = Field(default_factory=list)
    lineage: Lineage = Field(default_factory=Lineage)
    metrics: dict[str, Any] = Field(default_factory=dict)
    #: sent for one version (``get_version``, ``resolve_version``); empty in lists
    diagnostics: dict[str, Any] = Field(default_factory=dict)
    identified: dict[str, Any] = Field(default_factory=dict)
    robot: dict[str, Any] | None = None


class Alias(ApiModel):
    configuration_id: int
    name: str
    version_id: int
    version: str
    number: int
    updated_at: str = ""
    updated_by: int | None = None
    etag: str = ""


AliasList = Items[Alias]


class Deployment(ApiModel):
    """A push of a version to a controller (docs/deployments.md)."""

    id: int
    version_id: int
    controller: str
    status: str
    detail: str = ""
    created_at: str = ""
    created_by: int | None = None
    #: field meanings: docs/deployments.md (the deployment record)
    attempts: int = 0
    tries: int = 0
    nack_reason: str | None = None
    model_hash: str | None = None
    active_hash: str | None = None
    previous_hash: str | None = None
    transfer_id: int | None = None
    version_label: str | None = None
    move_alias: bool | None = None
    started_at: str | None = None
    finished_at: str | None = None
    #: the gateway's report once the push has ended
    outcome: dict[str, Any] = Field(default_factory=dict)


class AuditRecord(ApiModel):
    id: int
    at: str
    actor: str
    actor_token_id: int | None = None
    action: str
    resource: str
    details: dict[str, Any] = Field(default_factory=dict)
    request_id: str | None = None


class ScheduleRun(ApiModel):
    """One due run of a schedule: the job it started, or why none."""

    due_at: str | None = None
    job_id: int | None = None
    detail: str | None = None


class Schedule(ApiModel):
    """A recalibration schedule (interval or cron, source, acceptance policy)."""

    id: int
    configuration_id: int
    name: str = ""
    interval_seconds: float | None = None
    cron: str | None = None
    method: str = ""
    options: dict[str, Any] = Field(default_factory=dict)
    source: str = ""
    policy: str = ""
    enabled: bool = True
    next_run_at: str | None = None
    last_run_at: str | None = None
    last_job_id: int | None = None
    last_error: str | None = None
    recent_runs: list[ScheduleRun] = Field(default_factory=list)


ScheduleList = Items[Schedule]


class WorkflowStep(ApiModel):
    name: str
    index: int
    status: str
    attempt: int = 0
    started_at: str | None = None
    finished_at: str | None = None
    output: dict[str, Any] = Field(default_factory=dict)
    error: str | None = None


class Workflow(ApiModel):
    """A factory reconfiguration workflow (docs/workflow.md): recorded, resumable steps."""

    id: int
    kind: str
    robot_id: int
    status: str
    current_step: str | None = None
    params: dict[str, Any] = Field(default_factory=dict)
    steps: list[WorkflowStep] = Field(default_factory=list)
    result: dict[str, Any] = Field(default_factory=dict)
    error: str | None = None
    created_at: str = ""
    updated_at: str = ""

    @property
    def finished(self) -> bool:
        """True once the workflow succeeded or failed (``awaiting-approval`` is not finished)."""
        return self.status in ("succeeded", "failed")
