"""``GET /jobs/{id}/events``: a job's progress as Server-Sent Events, live.

Each stored (iteration, metric, value) row becomes ``event: progress`` with
``id: <row id>`` (a reconnecting client sends ``Last-Event-ID`` and continues
after it); every change of the job's status is ``event: status``; the stream
ends after the status event of a finished job. The database is polled every
``poll`` seconds (default 0.2), one short read transaction per poll, so a
stream holds no connection while it waits.
"""

from __future__ import annotations

import asyncio
import json
from collections.abc import AsyncIterator
from typing import Annotated

from fastapi import APIRouter, Header, Query, Request
from sqlalchemy import select
from starlette.responses import StreamingResponse

from service.common.routing import StrictRoute
from service.common.types import MAX_ID, PathId
from service.db import Database
from service.deps import Viewer
from service.jobs.models import TERMINAL, Job, JobProgress
from service.jobs.service import progress_view
from service.problems import not_found

router = APIRouter(tags=["jobs"], route_class=StrictRoute)


def _poll(db: Database, job_id: int, after: int) -> tuple[str, str | None, list[JobProgress]]:
    with db.read() as s, s.begin():
        job = s.get(Job, job_id)
        if job is None:
            raise not_found("job", job_id)
        rows = list(
            s.scalars(
                select(JobProgress)
                .where(JobProgress.job_id == job_id, JobProgress.id > after)
                .order_by(JobProgress.id)
                .limit(500)
            )
        )
        return job.status, job.error_json, rows


def _event(name: str, data: object, event_id: int | None = None) -> str:
    head = f"id: {event_id}\n" if event_id is not None else ""
    return f"{head}event: {name}\ndata: {json.dumps(data, separators=(',', ':'))}\n\n"


@router.get(
    "/jobs/{job_id}/events",
    summary="Progress per iteration as Server-Sent Events (ends when the job finishes)",
    response_class=StreamingResponse,
    responses={200: {"content": {"text/event-stream": {}}}},
)
async def job_events(
    job_id: PathId,
    request: Request,
    who: Viewer,
    poll: Annotated[float, Query(ge=0.05, le=10.0, description="Poll period, s")] = 0.2,
    last_event_id: Annotated[int | None, Header(alias="Last-Event-ID", ge=0, le=MAX_ID)] = None,
) -> StreamingResponse:
    db: Database = request.app.state.db
    status, _, _ = await asyncio.to_thread(_poll, db, job_id, 0)  # 404 before streaming

    async def gen() -> AsyncIterator[str]:
        after = last_event_id or 0
        last_status: str | None = None
        while True:
            st, err, rows = await asyncio.to_thread(_poll, db, job_id, after)
            for p in rows:
                after = p.id
                yield _event("progress", progress_view(p), p.id)
            if st != last_status:
                last_status = st
                doc = {"id": job_id, "status": st, "error": json.loads(err) if err else None}
                yield _event("status", doc)
            if st in TERMINAL and not rows:
                return
            if await request.is_disconnected():
                return
            await asyncio.sleep(poll)

    del status
    return StreamingResponse(
        gen(),
        media_type="text/event-stream",
        headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"},
    )
