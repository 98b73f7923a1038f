"""Typed response models of the parcal REST API (pydantic v2), derived from the service's.

The record models (``Job``, ``Version``, ``Robot`` ...) are written by the generator at
the end of this module, ``python -m clients.api.models``, from the service's response
models (``service/<domain>/schemas.py``, the ``response_model`` of each route): each
response shape is written once, on the server, and
``tests/clients/test_client.py::test_models_are_generated_from_the_service_schemas``
fails when this file is not what the generator writes today. So the SDK does not import
the server at run time (``parcal`` starts without loading FastAPI or SQLAlchemy).

The generator keeps every field of the server's model, in the server's order (a dump
reads like the answer), with the client's rules:

- unknown fields are kept (``extra="allow"``): a newer server that adds a field does
  not break an older client, and ``parcal ... --json`` (``model_dump``) still shows it;
- only the fields that identify a record are required (:data:`DERIVED`); every other
  field has a default (None, ``""``, 0, False, ``[]``, ``{}``, an empty nested record),
  so an older server that did not send it does not break a newer client;
- times are the ISO 8601 strings and enumerations the plain strings of the wire, and
  exchange documents (``parcal.robot/1``, ``parcal.session/1``) plain dicts: they are
  formats with their own JSON schemas (``shared/formats``), not API records.

The list shapes are written once (:class:`Items`, :class:`Page`); :class:`Health` is
written here because its ``checks`` stay a dict (``ready.checks["database"]``).
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any, Generic, Protocol, TypeVar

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
    """``/health/live`` and ``/health/ready``: ``status`` and, when ready, ``checks``."""

    status: str
    checks: dict[str, Any] = Field(default_factory=dict)


class _Stateful(Protocol):
    @property
    def status(self) -> str: ...


class _JobState:
    """``finished`` of a job (a mixin: pydantic reads no field from it)."""

    @property
    def finished(self: _Stateful) -> bool:
        """True once the job is succeeded, failed or cancelled."""
        return self.status in ("succeeded", "failed", "cancelled")


class _WorkflowState:
    """``finished`` of a workflow."""

    @property
    def finished(self: _Stateful) -> bool:
        """True once the workflow succeeded or failed (``awaiting-approval`` is not finished)."""
        return self.status in ("succeeded", "failed")


#: The derived models, dependencies first: client name -> (the service's response model,
#: the fields the client requires, a mixin of client-side helpers or "").
DERIVED: dict[str, tuple[str, tuple[str, ...], str]] = {
    "Me": ("service.auth.schemas:TokenMe", ("id", "name", "role"), ""),
    "Token": ("service.auth.schemas:TokenOut", ("id", "name", "role"), ""),
    "TokenCreated": ("service.auth.schemas:TokenCreated", ("token",), ""),
    "References": ("service.robots.schemas:References", (), ""),
    "Configuration": ("service.robots.schemas:ConfigurationOut", ("id", "robot_id"), ""),
    "Robot": ("service.robots.schemas:RobotCreated", ("id", "name"), ""),
    "Provenance": ("service.sessions.schemas:ProvenanceOut", (), ""),
    "SessionInfo": (
        "service.sessions.schemas:SessionOut",
        ("id", "configuration_id", "robot_id", "kind", "n_poses"),
        "",
    ),
    "JobProgressSummary": ("service.jobs.schemas:JobProgressSummary", (), ""),
    "JobError": ("service.jobs.schemas:JobError", (), ""),
    "Job": (
        "service.jobs.schemas:JobOut",
        ("id", "configuration_id", "method", "status"),
        "_JobState",
    ),
    "ProgressRow": ("service.jobs.schemas:ProgressRow", ("id", "iteration", "metric", "value"), ""),
    "Lineage": ("service.versions.schemas:Lineage", (), ""),
    "ParameterSigma": ("service.versions.schemas:ParameterSigma", ("name",), ""),
    "ParameterUncertainty": ("service.versions.schemas:ParameterUncertainty", ("available",), ""),
    "Version": (
        "service.versions.schemas:VersionOut",
        ("id", "configuration_id", "number", "label", "content_hash"),
        "",
    ),
    "Alias": (
        "service.versions.schemas:AliasOut",
        ("configuration_id", "name", "version_id", "version", "number"),
        "",
    ),
    "Deployment": (
        "service.deployments.schemas:DeploymentOut",
        ("id", "version_id", "controller", "status"),
        "",
    ),
    "AuditRecord": (
        "service.auth.schemas:AuditEventOut",
        ("id", "at", "actor", "action", "resource"),
        "",
    ),
    "ScheduleRun": ("service.schedules.schemas:ScheduleRunOut", (), ""),
    "Schedule": ("service.schedules.schemas:ScheduleOut", ("id", "configuration_id"), ""),
    "WorkflowStep": ("service.workflows.schemas:WorkflowStepOut", ("name", "index", "status"), ""),
    "Workflow": (
        "service.workflows.schemas:WorkflowOut",
        ("id", "kind", "robot_id", "status"),
        "_WorkflowState",
    ),
}
#: Other response models of the service that a derived model stands for (a summary
#: inside a larger record, the record without its create-only fields).
STANDS_FOR: dict[str, str] = {
    "service.robots.schemas:ConfigurationSummary": "Configuration",
    "service.robots.schemas:RobotOut": "Robot",
}


# ---- generated by `python -m clients.api.models` from the service's schemas: do not edit


class Me(ApiModel):
    """The calling token."""

    id: int
    name: str
    role: str


class Token(ApiModel):
    """A token (never its secret)."""

    id: int
    name: str
    role: str
    kind: str = ""
    prefix: str | None = None
    created_at: str = ""
    created_by: int | None = None
    revoked_at: str | None = None


class TokenCreated(Token):
    """A new token with its secret: shown this once."""

    token: str


class References(ApiModel):
    """How many sessions, versions and jobs refer to a configuration."""

    sessions: int = 0
    versions: int = 0
    jobs: int = 0


class Configuration(ApiModel):
    """A configuration with its validated model (and the posted assembly, if it was one)."""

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
    """A new robot; ``configuration`` when it was created with one."""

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
    id: int
    configuration_id: int
    robot_id: int | None
    kind: str
    n_poses: int
    provenance: Provenance = Field(default_factory=Provenance)
    content_hash: str = ""
    created_at: str = ""


class JobProgressSummary(ApiModel):
    """The job's latest progress row (all None before the first iteration)."""

    iteration: int | None = None
    metric: str | None = None
    value: float | None = None
    url: str = ""


class JobError(ApiModel):
    """Why a job failed or was cancelled (``field``: the input at fault, if one is)."""

    title: str = ""
    detail: str = ""
    field: str | None = None


class Job(_JobState, ApiModel):
    """A calibration job: its request, state, latest progress, timings, error, result."""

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
    heartbeat_at: str | None = None
    lease_owner: str | None = None
    lease_expires_at: str | None = None


class ProgressRow(ApiModel):
    """One iteration of a job's calibration (``value`` None when not finite)."""

    id: int
    attempt: int = 0
    iteration: int
    metric: str
    value: float | None
    at: str = ""


class Lineage(ApiModel):
    """Where a version came from."""

    parent_version_id: int | None = None
    job_id: int | None = None
    session_ids: list[int] = Field(default_factory=list)
    validation_session_ids: list[int] = Field(default_factory=list)
    method: str = ""
    options: dict[str, Any] = Field(default_factory=dict)
    parcal_version: str = ""


class ParameterSigma(ApiModel):
    """One identified parameter and its standard deviation."""

    name: str
    value: float = 0.0
    std: float | None = None
    status: str = ""
    gauge_fraction: float = 0.0


class ParameterUncertainty(ApiModel):
    """Per-parameter uncertainty of a calibrated version (see docs/console.md).

    The Gauss-Markov covariance ``sigma0^2 S (S J^T J S)^+ S`` of the linearised
    least-squares estimate at the calibrated model (rank-truncated pseudo-inverse, the
    method's scale convention held), from :func:`calibration.uncertainty.parameter_uncertainty`.
    ``available`` is false (with ``reason``) where the data do not determine the estimate.
    """

    available: bool
    reason: str | None = None
    model: str | None = None
    sigma0: float | None = None
    sigma0_source: str | None = None
    rank: int | None = None
    n_parameters: int | None = None
    n_identified: int | None = None
    n_not_identifiable: int | None = None
    dof: int | None = None
    length_scale_mm: float | None = None
    scale_convention: str | None = None
    gauge_tolerance: float | None = None
    combination_std: list[float] = Field(default_factory=list)
    parameters: list[ParameterSigma] = Field(default_factory=list)
    poses_left_out: list[int] = Field(default_factory=list)


class Version(ApiModel):
    """A model version. ``diagnostics``, ``uncertainty``, ``identified`` and ``robot`` are
    sent for one version (``GET /versions/{id}``, by reference, import), not in lists.
    """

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
    diagnostics: dict[str, Any] = Field(default_factory=dict)
    identified: dict[str, Any] = Field(default_factory=dict)
    uncertainty: ParameterUncertainty | None = None
    robot: dict[str, Any] | None = None


class Alias(ApiModel):
    """An alias and the version it points at (``etag`` for If-Match)."""

    configuration_id: int
    name: str
    version_id: int
    version: str
    number: int
    updated_at: str = ""
    updated_by: int | None = None
    etag: str = ""


class Deployment(ApiModel):
    """A push of a version to a controller (field meanings: docs/deployments.md)."""

    id: int
    version_id: int
    controller: str
    status: str
    detail: str = ""
    created_at: str = ""
    created_by: int | None = None
    attempts: int = 0
    tries: int = 0
    nack_reason: str | None = None
    model_hash: str | None = None
    active_hash: str | None = None
    previous_hash: str | None = None
    transfer_id: int | None = None
    version_label: str | None = None
    move_alias: bool = False
    started_at: str | None = None
    finished_at: str | None = None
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
    """A recalibration schedule with its ten most recent runs."""

    id: int
    configuration_id: int
    name: str = ""
    interval_seconds: float | None = None
    cron: str | None = None
    method: str = ""
    options: dict[str, Any] = Field(default_factory=dict)
    source: str = ""
    policy: str = ""
    enabled: bool = False
    next_run_at: str | None = None
    last_run_at: str | None = None
    last_job_id: int | None = None
    last_error: str | None = None
    recent_runs: list[ScheduleRun] = Field(default_factory=list)


class WorkflowStep(ApiModel):
    name: str
    index: int
    status: str
    attempt: int = 0
    started_at: str | None = None
    finished_at: str | None = None
    output: dict[str, Any] = Field(default_factory=dict)
    error: str | None = None


class Workflow(_WorkflowState, ApiModel):
    """A factory reconfiguration workflow: its parameters and every step's state."""

    id: int
    kind: str
    robot_id: int
    status: str
    current_step: str | None = None
    params: dict[str, Any] = Field(default_factory=dict)
    steps: list[WorkflowStep] = Field(default_factory=list)
    result: dict[str, Any] = Field(default_factory=dict)
    error: str | None = None
    lease_owner: str | None = None
    lease_expires_at: str | None = None
    created_at: str = ""
    updated_at: str = ""


# ---- end of the generated models


AliasList = Items[Alias]
ScheduleList = Items[Schedule]


# ------------------------------------------------------------------ the generator
_BEGIN = (
    "# ---- generated by `python -m clients.api.models` from the service's schemas: do not edit"
)
_END = "# ---- end of the generated models"
_SCALAR_DEFAULTS = {"str": '""', "int": "0", "float": "0.0", "bool": "False"}


def generate() -> str:
    """The generated section of this module: a model per :data:`DERIVED` entry.

    Imports the service's schema modules (only here: the SDK never does at run time).
    """
    import importlib

    def load(ref: str) -> type[BaseModel]:
        module, name = ref.split(":")
        cls: type[BaseModel] = getattr(importlib.import_module(module), name)
        return cls

    names = {load(ref): name for ref, name in STANDS_FOR.items()}
    names.update({load(ref): name for name, (ref, _, _) in DERIVED.items()})
    classes = []
    for name, (ref, required, mixin) in DERIVED.items():
        # a field that not every model this one stands for has is optional (None)
        partial = {
            k
            for other, n in names.items()
            if n == name
            for k in load(ref).model_fields
            if k not in other.model_fields
        }
        classes.append(_class_source(name, load(ref), required, mixin, names, partial))
    return "\n\n\n".join([_BEGIN, *classes, _END]) + "\n"


def _class_source(
    name: str,
    server: type[BaseModel],
    required: tuple[str, ...],
    mixin: str,
    names: dict[type[BaseModel], str],
    partial: set[str],
) -> str:
    """The source of client model ``name`` derived from ``server`` (``partial``: fields
    that some of the server's models it stands for do not have)."""
    import inspect

    fields = dict(server.model_fields)
    unknown = set(required) - set(fields)
    if unknown:
        raise ValueError(f"{name}: DERIVED requires fields {sorted(unknown)} {server} has not")
    base = server.__mro__[1]
    parent = names.get(base)  # a record the server's model extends
    if parent is not None and parent != name and issubclass(base, BaseModel):
        fields = {k: f for k, f in fields.items() if k not in base.model_fields}
        bases = parent
    else:
        bases = f"{mixin}, ApiModel" if mixin else "ApiModel"
    lines = [f"class {name}({bases}):"]
    doc = inspect.cleandoc(server.__dict__.get("__doc__") or "")  # not a base's docstring
    if doc:
        body = doc.splitlines()
        lines += [f'    """{body[0]}'] + [f"    {x}".rstrip() for x in body[1:]]
        lines[-1] += '"""' if len(body) == 1 else '\n    """'
        lines.append("")
    for key, f in fields.items():
        rendered = _render(f.annotation, names)
        if key in required:
            lines.append(f"    {key}: {rendered}")
            continue
        if key in partial and not rendered.endswith("| None"):
            rendered += " | None"
        rendered, default = _default(f, rendered)
        lines.append(f"    {key}: {rendered} = {default}")
    return "\n".join(lines)


def _default(f: Any, rendered: str) -> tuple[str, str]:
    """(type, default) of a field the client does not require."""
    import json

    if not f.is_required() and not (f.default is None and not rendered.endswith("| None")):
        if f.default_factory is not None:
            return rendered, f"Field(default_factory={f.default_factory.__name__})"
        value = f.default
        return rendered, json.dumps(value) if isinstance(value, str) else repr(value)
    if rendered.endswith("| None"):
        return rendered, "None"
    if rendered in _SCALAR_DEFAULTS:
        return rendered, _SCALAR_DEFAULTS[rendered]
    if rendered.startswith(("list[", "dict[")):
        return rendered, f"Field(default_factory={rendered[:4]})"
    if DERIVED.get(rendered, ("", ("?",)))[1] == ():  # a record with every field optional
        return rendered, f"Field(default_factory={rendered})"
    return f"{rendered} | None", "None"


def _render(tp: Any, names: dict[type[BaseModel], str]) -> str:
    """The client's annotation for the server's ``tp`` (see the module docstring)."""
    import datetime as dt
    import types
    from typing import Annotated, Literal, Union, get_args, get_origin

    origin, args = get_origin(tp), get_args(tp)
    if origin is Annotated:
        return _render(args[0], names)
    if tp is type(None):
        return "None"
    if tp is Any:
        return "Any"
    if isinstance(tp, type) and issubclass(tp, BaseModel):
        return names[tp]
    if tp in (dt.datetime, dt.date) or origin is Literal:
        return "str"
    if tp in (int, float, str, bool):
        return str(tp.__name__)
    if origin in (Union, types.UnionType):
        parts = list(dict.fromkeys(_render(a, names) for a in args if a is not type(None)))
        return " | ".join(parts + (["None"] if type(None) in args else []))
    if origin is list:
        return f"list[{_render(args[0], names)}]"
    if origin is dict:
        return f"dict[{_render(args[0], names)}, {_render(args[1], names)}]"
    raise TypeError(f"no client annotation for {tp!r}")


def generated_section(text: str) -> str:
    """The part of this module's ``text`` that :func:`generate` writes."""
    start = text.index(_BEGIN)
    end = text.index(_END) + len(_END) + 1
    return text[start:end]


if __name__ == "__main__":  # python -m clients.api.models: rewrite the generated section
    path = Path(__file__)
    text = path.read_text()
    path.write_text(text.replace(generated_section(text), generate()))
    sys.stdout.write(f"{path}: the generated models rewritten\n")
