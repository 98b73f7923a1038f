"""Request and response bodies of the schedule, acceptance-rule and drift-flag routes.

The request models check the shape (types, bounds, unknown fields, exactly one of
``interval_seconds`` and ``cron``); :mod:`service.schedules.service` checks what needs
more than the body (the method registry, the cron expression, the role a policy needs).
"""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass
from typing import Annotated, Any

from pydantic import Field, PlainValidator, WithJsonSchema
from pydantic_core import core_schema

from service.common.schemas import FreeForm, RequestBody, ResponseBody, exactly_one
from service.schedules.models import POLICIES, SOURCES

MIN_INTERVAL_S = 60.0
#: At most one year between runs (larger values overflowed the due-time arithmetic: 500).
MAX_INTERVAL_S = 366 * 86_400.0
#: The aliases an acceptance rule may move (``deployed`` needs a person or a schedule with
#: policy auto-deploy). Spelled here: the versions domain reads the rules, not the reverse.
RULE_ALIASES = ("candidate", "approved")


@dataclass(frozen=True)
class OneOf:
    """Metadata of a string field that must be one of ``values`` (an enum in the document)."""

    values: tuple[str, ...]

    def _check(self, value: str) -> str:
        if value not in self.values:
            raise ValueError(f"must be one of {', '.join(self.values)}")
        return value

    def __get_pydantic_core_schema__(self, source: Any, handler: Any) -> Any:
        return core_schema.no_info_after_validator_function(self._check, handler(source))

    def __get_pydantic_json_schema__(self, core: Any, handler: Any) -> dict[str, Any]:
        return {"type": "string", "enum": list(self.values)}


Source = Annotated[str, OneOf(SOURCES)]
Policy = Annotated[str, OneOf(POLICIES)]


def _iso_time(value: Any) -> dt.datetime:
    """An ISO 8601 time (UTC when it names no offset)."""
    try:
        t = dt.datetime.fromisoformat(value) if isinstance(value, str) else None
    except ValueError:
        t = None
    if t is None:
        raise ValueError("must be an ISO 8601 date-time")
    return t if t.tzinfo is not None else t.replace(tzinfo=dt.UTC)


#: A time as ISO 8601 text (``2026-12-01T08:00:00+00:00``).
IsoTime = Annotated[
    dt.datetime,
    PlainValidator(_iso_time),
    WithJsonSchema({"type": "string", "format": "date-time"}),
]


class ScheduleCreate(RequestBody):
    """``POST /configurations/{id}/schedules``: every ``interval_seconds`` or by ``cron``."""

    name: str = Field("", max_length=200)
    interval_seconds: float | None = Field(None, ge=MIN_INTERVAL_S, le=MAX_INTERVAL_S)
    cron: str | None = Field(None, description="minute hour day-of-month month day-of-week")
    method: str
    options: FreeForm | None = None
    source: Source = "latest-session"
    policy: Policy = "propose"
    enabled: bool = True
    start_at: IsoTime | None = None

    _one_timing = exactly_one(
        "interval_seconds", "cron", "give exactly one of interval_seconds and cron"
    )


class SchedulePatch(RequestBody):
    """``PATCH /schedules/{id}``: enable or disable."""

    enabled: bool


class AcceptanceRuleSet(RequestBody):
    """``PUT /configurations/{id}/acceptance-rule``: when a new version moves an alias."""

    alias: Annotated[str, OneOf(RULE_ALIASES)] = Field(
        "candidate",
        description="deploying needs a person or a schedule with policy auto-deploy",
    )
    metric: str = Field(
        "validation.after.leg_end_distance_error_mm.mean",
        min_length=1,
        max_length=200,
        description="a dotted path into the version's metrics",
    )
    min_improvement: float | None = None
    max_value: float | None = None
    drift_threshold_mm: float | None = Field(None, gt=0)
    drift_threshold_rad: float | None = Field(None, gt=0)
    working_poses: list[list[float]] | None = Field(
        None, min_length=1, description="actuated joint vectors (rad) the drift is checked at"
    )


# ------------------------------------------------------------------ responses
class ScheduleRunOut(ResponseBody):
    """One due run of a schedule: the job it started, or why none."""

    due_at: str | None
    job_id: int | None
    detail: str | None


class ScheduleOut(ResponseBody):
    """A recalibration schedule with its ten most recent runs."""

    id: int
    configuration_id: int
    name: str
    interval_seconds: float | None
    cron: str | None
    method: str
    options: FreeForm
    source: str
    policy: str
    enabled: bool
    next_run_at: str | None
    last_run_at: str | None
    last_job_id: int | None
    last_error: str | None
    recent_runs: list[ScheduleRunOut]


class ScheduleList(ResponseBody):
    items: list[ScheduleOut]


class AcceptanceRuleOut(ResponseBody):
    configuration_id: int
    alias: str
    metric: str
    min_improvement: float | None
    max_value: float | None
    drift_threshold_mm: float | None
    drift_threshold_rad: float | None
    working_poses: list[list[float]] | None
    updated_at: str | None


class DriftFlagOut(ResponseBody):
    """A new calibration that moves the tool more than the rule's threshold."""

    id: int
    configuration_id: int
    version_id: int
    deployed_version_id: int
    max_translation_mm: float
    max_rotation_rad: float
    n_poses: int
    detail: str
    acknowledged: bool
    created_at: str | None


class DriftFlagList(ResponseBody):
    items: list[DriftFlagOut]
