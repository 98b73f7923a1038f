"""Request and response bodies of the job routes.

:class:`JobCreate` checks the shape of ``POST /jobs`` (types, unknown fields, id lists);
:func:`service.jobs.service.create_job` checks what needs the database (the
configuration and sessions exist and belong together, the method is known, there are
enough poses). The response models document ``job_view`` and ``progress_view``.
"""

from __future__ import annotations

from typing import Annotated

from pydantic import AfterValidator, Field

from service.common.schemas import FreeForm, RequestBody, ResponseBody
from service.common.types import BodyId


def _unique(ids: list[int]) -> list[int]:
    if len(set(ids)) != len(ids):
        raise ValueError("contains duplicate ids")
    return ids


#: A list of session ids (1 .. 1000 distinct ids).
SessionIds = Annotated[list[BodyId], Field(min_length=1, max_length=1000), AfterValidator(_unique)]


class JobCreate(RequestBody):
    """``POST /jobs``: calibrate a configuration from sessions with a method."""

    configuration_id: BodyId
    session_ids: SessionIds
    validation_session_ids: (
        Annotated[list[BodyId], Field(max_length=1000), AfterValidator(_unique)] | None
    ) = None
    method: str = Field(min_length=1, examples=["nonlinear", "linear-distance"])
    options: FreeForm | None = None
    base_version_id: BodyId | None = None


class JobProgressSummary(ResponseBody):
    """The job's latest progress row (all None before the first iteration)."""

    iteration: int | None
    metric: str | None
    value: float | None
    url: str


class JobError(ResponseBody):
    """Why a job failed or was cancelled (``field``: the input at fault, if one is)."""

    title: str
    detail: str
    field: str | None = None


class JobOut(ResponseBody):
    """A calibration job: its request, state, latest progress, timings, error, result."""

    id: int
    configuration_id: int
    method: str
    options: FreeForm
    session_ids: list[int]
    validation_session_ids: list[int]
    base_version_id: int | None
    status: str
    cancel_requested: bool
    attempt: int
    progress: JobProgressSummary
    timings: dict[str, float]
    error: JobError | None
    result_version_id: int | None
    result_version: str | None
    created_at: str
    started_at: str | None
    finished_at: str | None
    #: the worker holding the job's lease, and until when (renewed by heartbeats)
    heartbeat_at: str | None
    lease_owner: str | None
    lease_expires_at: str | None


class ProgressRow(ResponseBody):
    """One iteration of a job's calibration (``value`` None when not finite)."""

    id: int
    attempt: int
    iteration: int
    metric: str
    value: float | None
    at: str
