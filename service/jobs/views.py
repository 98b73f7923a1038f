"""Routes for calibration jobs: start (202, Location, Idempotency-Key), status, progress, cancel."""

from __future__ import annotations

import logging
from typing import Annotated

from fastapi import APIRouter, Body, Request
from starlette.responses import Response

from service.common.http import page_of
from service.common.idempotency import IdempotentPost
from service.common.jsonutil import dumps, json_response
from service.common.routing import Routes, StrictRoute
from service.common.schemas import PageOut
from service.common.types import PathId, QueryId, Text, check_one_of, one_of
from service.deps import DbSession, IdemKey, Operator, Pagination, Viewer
from service.jobs import schemas as sch
from service.jobs import service as svc
from service.jobs.models import JOB_STATUSES

router = APIRouter(tags=["jobs"], route_class=StrictRoute)
api = Routes(router)
log = logging.getLogger("parcal.service")

_JOB_EXAMPLES = {
    "nonlinear": {
        "summary": "Nonlinear self-calibration with a validation session",
        "value": {
            "configuration_id": 1,
            "session_ids": [1, 2],
            "validation_session_ids": [3],
            "method": "nonlinear",
            "options": {},
        },
    }
}


@api.accepted(
    "/jobs",
    sch.JobOut,
    "Start a calibration job (202 with Location; Idempotency-Key supported)",
    responses={
        202: "queued; poll the Location",
        409: "Idempotency-Key reused for a different request",
        422: "unknown method, sessions of another configuration, ...",
    },
)
def post_job(
    request: Request,
    db: DbSession,
    who: Operator,
    body: Annotated[sch.JobCreate, Body(openapi_examples=_JOB_EXAMPLES)],
    idempotency_key: IdemKey = None,
) -> Response:
    idem = IdempotentPost(
        db, request, who.token_id, idempotency_key, body.model_dump(exclude_unset=True)
    )
    if (replay := idem.replay()) is not None:
        return replay
    job = svc.create_job(db, body, who)
    out = svc.job_view(db, job)
    location = f"/jobs/{job.id}"
    idem.store(202, dumps(out), location)
    db.commit()
    request.app.state.metrics.jobs_created.inc()
    dispatch = getattr(request.app.state, "dispatch_job", None)
    if dispatch is not None:  # hook for the workers (Celery send / embedded worker)
        try:
            dispatch(job.id)
        except Exception:  # the job stays queued; the reconciler picks it up
            log.exception("dispatching job %s failed", job.id)
    return json_response(out, 202, headers={"Location": location, "Retry-After": "1"})


@api.get("/jobs", PageOut[sch.JobOut], "List jobs")
def list_jobs(
    db: DbSession,
    who: Viewer,
    request: Request,
    page: Pagination,
    status: Annotated[Text | None, one_of(JOB_STATUSES)] = None,
    configuration_id: QueryId = None,
) -> Response:
    check_one_of(status, JOB_STATUSES, "query.status")
    rows = svc.list_jobs(db, page.after, page.limit, status, configuration_id)
    return page_of(request, page, rows, lambda j: svc.job_view(db, j))


@api.get("/jobs/{job_id}", sch.JobOut, "Job status, latest progress, timings, error, result")
def get_job(job_id: PathId, db: DbSession, who: Viewer) -> Response:
    return json_response(svc.job_view(db, svc.get_job(db, job_id)))


@api.get("/jobs/{job_id}/progress", PageOut[sch.ProgressRow], "Progress per iteration")
def get_progress(
    job_id: PathId, db: DbSession, who: Viewer, request: Request, page: Pagination
) -> Response:
    svc.get_job(db, job_id)
    rows = svc.progress_rows(db, job_id, page.after, page.limit)
    return page_of(request, page, rows, svc.progress_view)


@api.accepted(
    "/jobs/{job_id}/cancel",
    sch.JobOut,
    "Cancel: a queued job at once, a running one at its next iteration",
    responses={409: "the job has already finished"},
)
def cancel(job_id: PathId, db: DbSession, who: Operator) -> Response:
    job = svc.cancel_job(db, job_id)
    db.commit()
    return json_response(svc.job_view(db, job), 202)
