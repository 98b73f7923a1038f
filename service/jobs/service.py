"""Calibration jobs: validation of a request, records, views and cancellation.

The API creates a job in state ``queued`` and hands its id to the dispatcher
hook (``app.state.dispatch_job``: a Celery message, or a dispatch record that
the embedded worker polls). Every job is run by the one runner,
:func:`service.jobs.runner.execute` (fenced claim, lease and heartbeat,
cancel, time limit, retries, acceptance rules, the version stored in the same
transaction as the job's end), whichever process calls it.
"""

from __future__ import annotations

import datetime as dt
import json
from collections.abc import Callable
from typing import Any

from pydantic import ValidationError
from sqlalchemy import select
from sqlalchemy.orm import Session

from service.auth.service import Principal
from service.common.http import given, keyset_page, newest
from service.common.jsonutil import dumps, require_finite
from service.common.schemas import answer
from service.db import utcnow
from service.jobs.models import TERMINAL, Job, JobProgress
from service.jobs.schemas import JobCreate, ProgressRow
from service.problems import Problem, invalid, not_found, validation_problem
from service.robots.models import Configuration
from service.robots.service import configuration_robot
from service.sessions.models import MeasurementSession
from service.versions.models import ModelVersion

SessionFactory = Callable[[], Session]
LEASE_SECONDS = 300.0


def known_methods() -> list[str]:
    from calibration.api import methods

    return methods()


def _check_enough_poses(
    db: Session, cfg: Configuration, method: str, options: dict[str, Any], sids: list[int]
) -> None:
    """422 on ``session_ids`` when the sessions have too few poses for ``method`` on this
    robot, or not the kind it needs (``integrated``: an end-effector session): the refusal
    the calibration would give after running (service.jobs.poses)."""
    from service.jobs.poses import kind_shortfall, pose_shortfall

    n, kinds = 0, []
    for sid in sids:  # each one exists (checked by the caller)
        row = db.get(MeasurementSession, sid)
        n += int(row.n_poses) if row is not None else 0
        kinds += [str(row.kind)] if row is not None else []
    reason = kind_shortfall(method, kinds) or pose_shortfall(
        configuration_robot(cfg), method, n, options
    )
    if reason is not None:
        raise invalid("session_ids", reason)


def create_job(db: Session, body: JobCreate | dict[str, Any], who: Principal) -> Job:
    """Store a job request as ``queued`` (the caller commits).

    The request model has checked the shape (a caller inside the service, such as a
    workflow step, may pass the same fields as a dict: it is checked here the same
    way); this checks the method, the options, that the configuration, sessions and
    base version exist and belong together, and that the sessions have enough poses
    (422 naming the field).
    """
    if not isinstance(body, JobCreate):
        try:
            body = JobCreate.model_validate(body)
        except ValidationError as exc:
            raise validation_problem(list(exc.errors()), body) from None
    cid = body.configuration_id
    cfg = db.get(Configuration, cid)
    if cfg is None:
        raise invalid("configuration_id", f"configuration {cid} does not exist")
    method = body.method
    known = known_methods()
    if method not in known:
        raise invalid("method", f"unknown method {method!r}; known: {', '.join(known) or 'none'}")
    options = body.options or {}
    if "validation" in options:
        raise invalid("options.validation", "give validation data as validation_session_ids")
    require_finite(options, "options")
    sids = body.session_ids
    vids = body.validation_session_ids or []
    for field, ids in (("session_ids", sids), ("validation_session_ids", vids)):
        for k, sid in enumerate(ids):
            s = db.get(MeasurementSession, sid)
            if s is None:
                raise invalid(f"{field}[{k}]", f"session {sid} does not exist")
            if s.configuration_id != cid:
                raise invalid(
                    f"{field}[{k}]",
                    f"session {sid} belongs to configuration {s.configuration_id}, not {cid}",
                )
    if set(sids) & set(vids):
        raise invalid("validation_session_ids", "must not repeat a calibration session")
    _check_enough_poses(db, cfg, method, options, sids)
    base = body.base_version_id
    if base is not None:
        bv = db.get(ModelVersion, base)
        if bv is None or bv.configuration_id != cid:
            raise invalid("base_version_id", f"configuration {cid} has no version with id {base}")
    job = Job(
        configuration_id=cid,
        method=method,
        options_json=dumps(options),
        session_ids_json=dumps(sids),
        validation_session_ids_json=dumps(vids),
        base_version_id=base,
        status="queued",
        created_by_id=who.token_id,
    )
    db.add(job)
    db.flush()
    return job


def get_job(db: Session, job_id: int) -> Job:
    row = db.get(Job, job_id)
    if row is None:
        raise not_found("job", job_id)
    return row


def list_jobs(
    db: Session, after: int, limit: int, status: str | None = None, config_id: int | None = None
) -> list[Job]:
    where = given((Job.status, status), (Job.configuration_id, config_id))
    return keyset_page(db, Job, after, limit, *where)


def cancel_job(db: Session, job_id: int) -> Job:
    """Cancel a queued job at once; ask a running one to stop at its next iteration."""
    job = db.scalar(
        select(Job)
        .where(Job.id == job_id)
        .with_for_update()
        .execution_options(populate_existing=True)
    )
    if job is None:
        raise not_found("job", job_id)
    if job.status in TERMINAL:
        raise Problem(
            409, "Conflict", f"job {job_id} has already finished ({job.status})", slug="conflict"
        )
    job.cancel_requested = True
    if job.status == "queued":
        job.status = "cancelled"
        job.finished_at = utcnow()
    db.flush()
    return job


def progress_rows(db: Session, job_id: int, after: int, limit: int) -> list[JobProgress]:
    return keyset_page(db, JobProgress, after, limit, JobProgress.job_id == job_id)


def progress_view(p: JobProgress) -> dict[str, Any]:
    """The API's JSON of one progress row (:class:`ProgressRow`)."""
    return answer(ProgressRow, p)


def _iso(t: dt.datetime | None) -> str | None:
    return t.isoformat() if t else None


def job_view(db: Session, job: Job) -> dict[str, Any]:
    latest = newest(db, JobProgress, 1, JobProgress.job_id == job.id)
    last = latest[0] if latest else None
    version = db.get(ModelVersion, job.result_version_id) if job.result_version_id else None
    return {
        "id": job.id,
        "configuration_id": job.configuration_id,
        "method": job.method,
        "options": json.loads(job.options_json),
        "session_ids": json.loads(job.session_ids_json),
        "validation_session_ids": json.loads(job.validation_session_ids_json),
        "base_version_id": job.base_version_id,
        "status": job.status,
        "cancel_requested": job.cancel_requested,
        "attempt": job.attempt,
        "progress": {
            "iteration": last.iteration if last else None,
            "metric": last.metric if last else None,
            "value": last.value if last else None,
            "url": f"/jobs/{job.id}/progress",
        },
        "timings": json.loads(job.timings_json),
        "error": json.loads(job.error_json) if job.error_json else None,
        "result_version_id": job.result_version_id,
        "result_version": f"v{version.number}" if version else None,
        "created_at": _iso(job.created_at),
        "started_at": _iso(job.started_at),
        "finished_at": _iso(job.finished_at),
        "heartbeat_at": _iso(job.heartbeat_at),
        "lease_owner": job.lease_owner,
        "lease_expires_at": _iso(job.lease_expires_at),
    }
