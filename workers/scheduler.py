"""Scheduled recalibration: due schedules become calibration jobs, once per due time.

Beat only triggers :func:`run_due` every ``schedule_interval_seconds``; the
schedules themselves live in the database (``schedules``), so a restarted beat
loses nothing and two beats do not double a run: a run is taken by an atomic
``UPDATE schedules SET next_run_at = <next> WHERE id = ? AND next_run_at = <due>``
and recorded in ``schedule_runs`` with a unique (schedule, due time) key, in the
same transaction as the job it creates.

Source ``latest-session`` starts the job at once. Source ``gateway`` first
records a collection (:func:`service.deployments.service.create_collection`:
``options.collection`` = ``{"poses": [...]}`` or ``{"plan": {"n_poses": N}}``,
default 50 sampled poses) that the gateway workers run and sweep; a later
:func:`run_due` (:func:`follow_collections`) starts the calibration job once the
collection's session exists - again guarded, so exactly one job per run.

Times: ``interval_seconds`` (next = due + interval, skipping missed slots) or a
5-field cron expression in UTC (``minute hour day-of-month month day-of-week``);
the schedules domain computes them (:func:`service.schedules.cron.next_due`).
"""

from __future__ import annotations

import datetime as dt
import json
import logging
from collections.abc import Callable
from typing import Any

from sqlalchemy import select, update
from sqlalchemy.exc import IntegrityError

from service.db import Database, dumps, utcnow
from service.jobs.models import Job
from service.schedules.cron import next_due
from service.schedules.models import Schedule, ScheduleRun
from service.sessions.models import MeasurementSession
from workers.settings import WorkerSettings

log = logging.getLogger("parcal.workers")


class ScheduleError(ValueError):
    """A schedule that cannot run, with the reason in plain words."""


def _latest_session(s: Any, config_id: int) -> int | None:
    return s.scalar(
        select(MeasurementSession.id)
        .where(MeasurementSession.configuration_id == config_id)
        .order_by(MeasurementSession.id.desc())
        .limit(1)
    )


def run_due(
    db: Database,
    cfg: WorkerSettings | None = None,
    dispatch: Callable[[int], None] | None = None,
    now: dt.datetime | None = None,
) -> list[int]:
    """Create the jobs of every due schedule (at most one per schedule and due time)."""
    now = now or utcnow()
    with db.read() as s, s.begin():
        due = s.execute(
            select(Schedule.id, Schedule.next_run_at).where(
                Schedule.enabled.is_(True), Schedule.next_run_at <= now
            )
        ).all()
    jobs: list[int] = follow_collections(db, dispatch)
    for sid, due_at in due:
        try:
            job_id = _run_one(db, sid, due_at, now)
        except IntegrityError:  # another beat recorded this due time first
            continue

        if job_id is not None:
            jobs.append(job_id)
            if dispatch is not None:
                try:
                    dispatch(job_id)
                except Exception as exc:  # the reconciler sends it later
                    log.warning("schedule %s: dispatching job %s failed: %s", sid, job_id, exc)
    return jobs


def _run_one(db: Database, sid: int, due_at: dt.datetime, now: dt.datetime) -> int | None:
    with db.transaction() as s:
        sch = s.get(Schedule, sid)
        assert sch is not None
        try:
            nxt = next_due(sch.interval_seconds, sch.cron, due_at, now)
        except ValueError as exc:  # a malformed or never-firing cron
            sch.enabled = False
            sch.last_error = f"disabled: {exc}"
            return None
        taken = s.execute(
            update(Schedule)
            .where(Schedule.id == sid, Schedule.next_run_at == due_at)
            .values(next_run_at=nxt, last_run_at=now)
            .execution_options(synchronize_session=False)
        ).rowcount  # type: ignore[attr-defined]
        if taken != 1:
            return None
        run = ScheduleRun(schedule_id=sid, due_at=due_at, policy=sch.policy, detail="")
        s.add(run)
        s.flush()  # the unique (schedule, due) key: a second beat fails here
        if sch.source == "gateway":
            try:
                run.collection_id = _request_collection(s, sch, due_at)
            except ScheduleError as exc:  # this due time is skipped, the next one is kept
                run.detail = str(exc)[:2000]
                sch.last_error = f"run for {due_at.isoformat()}: {run.detail}"
                return None
            run.detail = f"waiting for collection {run.collection_id}"
            return None
        session_id = _latest_session(s, sch.configuration_id)
        if session_id is None:
            run.detail = "no measurement session to calibrate from"
            sch.last_error = f"run for {due_at.isoformat()}: {run.detail}"
            return None
        return _start_job(s, sch, run, session_id)


def _job_options(sch: Schedule) -> str:
    opts = json.loads(sch.options_json)
    opts.pop("collection", None)  # the gateway request, not a calibration option
    return dumps(opts)


def _start_job(s: Any, sch: Schedule, run: ScheduleRun, session_id: int) -> int:
    job = Job(
        configuration_id=sch.configuration_id,
        method=sch.method,
        options_json=_job_options(sch),
        session_ids_json=dumps([session_id]),
        validation_session_ids_json="[]",
        status="queued",
        created_by_id=sch.created_by_id,
    )
    s.add(job)
    s.flush()
    run.job_id = job.id
    run.detail = f"calibrating session {session_id}"
    sch.last_job_id = job.id
    sch.last_error = None
    return int(job.id)


def _request_collection(s: Any, sch: Schedule, due_at: dt.datetime) -> int:
    """A pending gateway collection (run by the gateway workers) for this due time."""
    from service.auth.models import Role
    from service.auth.service import Principal
    from service.deployments.service import create_collection
    from service.problems import Problem
    from service.settings import Settings

    settings = Settings()
    body = json.loads(sch.options_json).get("collection") or {
        "plan": {"n_poses": 50, "seed": int(due_at.timestamp()) % 1_000_000}
    }
    who = Principal(token_id=sch.created_by_id, name="parcal-beat", role=Role.admin)  # type: ignore[arg-type]
    try:
        row = create_collection(
            s, sch.configuration_id, body, who, settings.controller_url, settings.max_poses
        )
    except Problem as exc:
        raise ScheduleError(f"cannot request a collection: {exc.detail}") from None
    return int(row.id)


def follow_collections(db: Database, dispatch: Callable[[int], None] | None = None) -> list[int]:
    """Start the jobs of gateway runs whose collection is done (once: guarded by job_id)."""
    from service.deployments.models import Collection

    with db.read() as s, s.begin():
        waiting = s.execute(
            select(ScheduleRun.id, Collection.status, Collection.session_id, Collection.detail)
            .join(Collection, Collection.id == ScheduleRun.collection_id)
            .where(ScheduleRun.job_id.is_(None), ScheduleRun.collection_id.is_not(None))
            .where(~ScheduleRun.detail.startswith("collection failed"))
        ).all()
    jobs = []
    for run_id, status, session_id, detail in waiting:
        with db.transaction() as s:
            run = s.scalar(
                select(ScheduleRun)
                .where(ScheduleRun.id == run_id, ScheduleRun.job_id.is_(None))
                .with_for_update()
            )
            if run is None:
                continue
            sch = s.get(Schedule, run.schedule_id)
            if sch is None:
                continue
            if status == "done" and session_id is not None:
                jobs.append(_start_job(s, sch, run, int(session_id)))
            elif status in ("failed", "rejected", "cancelled"):
                run.detail = f"collection failed: {detail}"[:2000]
                sch.last_error = f"run for {run.due_at.isoformat()}: {run.detail}"
    for job_id in jobs:
        if dispatch is not None:
            try:
                dispatch(job_id)
            except Exception as exc:  # the reconciler sends it later
                log.warning("dispatching job %s failed: %s", job_id, exc)
    return jobs
