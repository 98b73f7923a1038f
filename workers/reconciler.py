"""The reconciler: makes the database, not the broker, decide which jobs still have to run.

Run periodically by celery beat, by every worker (a background thread, and
once at start) and by the embedded worker. Each step is an atomic, guarded
UPDATE, so any number of reconcilers may run at once:

1. A ``running`` job whose lease expired (its worker was SIGKILLed, lost the
   database, or hangs) goes back to ``queued`` with backoff - or is failed with
   a plain explanation once it has used ``max_attempts``.
2. A ``queued`` job that was never sent, or whose message is presumably lost
   (sent longer than ``requeue_after * 2^k`` ago, k = earlier re-sends), is
   sent again. A duplicate message is harmless: the claim lets one through.
"""

from __future__ import annotations

import datetime as dt
import logging
from collections.abc import Callable
from typing import Any

from sqlalchemy import and_, or_, select, update
from sqlalchemy.exc import IntegrityError

from service.common.jsonutil import dumps
from service.db import Database, utcnow
from service.jobs.models import Job, JobDispatch
from service.jobs.runner import backoff_seconds
from workers.settings import WorkerSettings

log = logging.getLogger("parcal.workers")
Sender = Callable[[int], None]
BATCH = 500


def record_dispatch(db: Database, job_id: int) -> None:
    """Note that job ``job_id`` is being sent now (before the broker send)."""
    now = utcnow()
    bump = (
        update(JobDispatch)
        .where(JobDispatch.job_id == job_id)
        .values(enqueued_at=now, dispatch_count=JobDispatch.dispatch_count + 1)
    )
    with db.transaction() as s:
        if s.execute(bump).rowcount:  # type: ignore[attr-defined]
            return
    try:
        with db.transaction() as s:
            s.add(JobDispatch(job_id=job_id, enqueued_at=now, dispatch_count=1))
    except IntegrityError:
        # a reconciler inserted the job's placeholder row between the two statements
        with db.transaction() as s:
            s.execute(bump)


def _set_job(s: Any, guard: Any, **values: Any) -> int:
    """UPDATE the job row matched by ``guard``; the number of rows changed (0 or 1)."""
    return int(
        s.execute(
            update(Job).where(guard).values(**values).execution_options(synchronize_session=False)
        ).rowcount
    )


def _end_job(s: Any, guard: Any, status: str, err: dict[str, Any], now: dt.datetime) -> int:
    """Finish the job matched by ``guard`` as ``status`` with ``err`` (its lease given up)."""
    return _set_job(
        s,
        guard,
        status=status,
        error_json=dumps(err),
        finished_at=now,
        lease_owner=None,
        lease_expires_at=None,
    )


def _expire_leases(db: Database, cfg: WorkerSettings, now: dt.datetime) -> tuple[int, int]:
    requeued = failed = 0
    with db.read() as s, s.begin():
        rows = s.execute(
            select(Job.id, Job.attempt, Job.max_attempts, Job.lease_owner, Job.cancel_requested)
            .where(Job.status == "running", Job.lease_expires_at < now)
            .limit(BATCH)
        ).all()
    for job_id, attempt, max_attempts, owner, cancel in rows:
        guard = and_(
            Job.id == job_id,
            Job.status == "running",
            Job.attempt == attempt,
            Job.lease_expires_at < now,
        )
        with db.transaction() as s:
            if cancel:  # the cancel was asked for; its worker died before it could stop
                err = {
                    "title": "Cancelled",
                    "detail": f"cancelled; the worker ({owner}) stopped before finishing",
                }
                _end_job(s, guard, "cancelled", err, now)
                continue
            if attempt >= max_attempts:
                err = {
                    "title": "The worker stopped responding",
                    "detail": (
                        f"the job was started {attempt} times and each time its worker stopped "
                        f"renewing its lease (crashed, killed or cut off from the database); "
                        f"giving up (last worker: {owner})"
                    ),
                }
                failed += _end_job(s, guard, "failed", err, now)
                continue
            n = _set_job(s, guard, status="queued", lease_owner=None, lease_expires_at=None)
            if n == 1:
                requeued += 1
                d = s.get(JobDispatch, job_id) or JobDispatch(job_id=job_id, dispatch_count=0)
                d.not_before = now + dt.timedelta(seconds=backoff_seconds(attempt, cfg))
                d.enqueued_at = None
                d.last_error = f"lease of {owner} expired (attempt {attempt})"
                s.add(d)
                log.warning("job %s: lease of %s expired, queued again", job_id, owner)
    return requeued, failed


def _resend(db: Database, cfg: WorkerSettings, now: dt.datetime, send: Sender | None) -> list[int]:
    with db.read() as s, s.begin():
        missing = list(
            s.scalars(
                select(Job.id)
                .outerjoin(JobDispatch, JobDispatch.job_id == Job.id)
                .where(Job.status == "queued", JobDispatch.job_id.is_(None))
                .limit(BATCH)
            )
        )
    for job_id in missing:
        try:
            with db.transaction() as s:
                s.add(JobDispatch(job_id=job_id, enqueued_at=None, dispatch_count=0))
        except IntegrityError:  # another reconciler (or the API) made it first
            pass
    with db.read() as s, s.begin():
        rows = s.execute(
            select(JobDispatch.job_id, JobDispatch.enqueued_at, JobDispatch.dispatch_count)
            .join(Job, Job.id == JobDispatch.job_id)
            .where(
                Job.status == "queued",
                Job.cancel_requested.is_(False),
                or_(JobDispatch.not_before.is_(None), JobDispatch.not_before <= now),
            )
            .limit(BATCH)
        ).all()
    sent = []
    for job_id, enqueued_at, count in rows:
        if enqueued_at is not None:
            wait = cfg.requeue_after_seconds * 2 ** min(max(count - 1, 0), 6)
            if enqueued_at > now - dt.timedelta(seconds=wait):
                continue
        cond = (
            JobDispatch.enqueued_at.is_(None)
            if enqueued_at is None
            else JobDispatch.enqueued_at == enqueued_at
        )
        with db.transaction() as s:
            n = s.execute(
                update(JobDispatch)
                .where(JobDispatch.job_id == job_id, cond)
                .values(enqueued_at=now, dispatch_count=JobDispatch.dispatch_count + 1)
            ).rowcount  # type: ignore[attr-defined]
        if n == 1:
            sent.append(job_id)
            if send is not None:
                try:
                    send(job_id)
                except Exception as exc:  # broker down: try again next round
                    log.warning("re-sending job %s failed: %s", job_id, exc)
    return sent


def reconcile(
    db: Database, cfg: WorkerSettings | None = None, send: Sender | None = None
) -> dict[str, Any]:
    """One reconciliation round; ``send`` puts a job id on the broker (None: embedded poller).

    Returns ``{"requeued": n, "failed": n, "sent": [job ids]}``.
    """
    cfg = cfg or WorkerSettings()
    now = utcnow()
    requeued, failed = _expire_leases(db, cfg, now)
    sent = _resend(db, cfg, now, send)
    if requeued or failed or sent:
        log.info("reconciler: requeued %s, failed %s, sent %s", requeued, failed, sent)
    return {"requeued": requeued, "failed": failed, "sent": sent}


def resend_workflows(db: Database, cfg: WorkerSettings, send: Sender) -> list[int]:
    """Send every workflow a worker may advance that has waited ``requeue_after_seconds``:
    a lost ``parcal.advance_workflow`` message, or a worker that died in a step (its lease
    expired), delays a workflow but never loses it. A duplicate is harmless (the claim)."""
    from service.workflows.engine import runnable

    ids = runnable(db, cfg.requeue_after_seconds)
    for wid in ids:
        send(wid)
    if ids:
        log.info("reconciler: sent workflows %s", ids)
    return ids
