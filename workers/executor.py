"""Execute one calibration job exactly once, whatever happens to workers or the broker.

The database row is the system of record; brokers carry only job ids, and a
message may arrive twice, late, or never (the reconciler re-sends it):

* **claim** - one atomic ``UPDATE jobs SET status='running', attempt=attempt+1,
  lease_owner=..., lease_expires_at=...  WHERE id=? AND (status='queued' OR
  (status='running' AND lease_expires_at < now)) AND attempt < max_attempts``.
  Exactly one deliverer wins; a duplicate delivery changes no row and returns.
* **heartbeat** - each progress event (one per iteration) stores the
  (iteration, metric, value) row and renews the lease with an UPDATE fenced by
  (lease_owner, attempt): if another worker took the job over (our lease had
  expired), the fence fails and this worker stops without writing anything.
* **store** - the new model version, the alias moves of the acceptance rules,
  a drift flag and the job's ``succeeded`` state are written in ONE transaction,
  again fenced by (lease_owner, attempt). A failure before or during it leaves
  no version; a crash after it leaves a finished job that no one re-runs.
* **failures** - :class:`calibration.api.CalibrationError` (bad data) fails the
  job at once with the method's words; transient errors (database or network)
  put it back to ``queued`` with exponential backoff until ``max_attempts``;
  the per-job time limit and cancel requests are checked at every iteration.

This re-implements the claim/progress/store steps of
:func:`service.jobs.service.run_job` (reusing its loaders and
:func:`service.versions.service.create_version`) because the workers need
fencing tokens, configurable leases, retry classification and the acceptance
rules inside the version transaction, which the synchronous service path does
not have.
"""

from __future__ import annotations

import datetime as dt
import json
import logging
import math
import os
import time
from dataclasses import dataclass
from typing import Any

from sqlalchemy import and_, exists, or_, select, update
from sqlalchemy.exc import DBAPIError, OperationalError

from calibration.session import Session as MeasSession
from kinematics.robot import Robot
from service.common.jsonutil import dumps
from service.db import Database, utcnow
from service.jobs.models import Job, JobProgress
from service.jobs.service import _jsonable, _load_sessions
from service.robots.service import configuration_robot, get_configuration
from service.schedules.models import JobDispatch
from service.versions.models import ModelVersion
from service.versions.service import create_version
from workers.settings import WorkerSettings

log = logging.getLogger("parcal.workers")

#: Errors worth a retry: the database or a network peer was briefly unavailable.
TRANSIENT: tuple[type[BaseException], ...] = (
    OperationalError,
    ConnectionError,
    TimeoutError,
)


class LeaseLost(RuntimeError):
    """Another worker owns the job now (our lease expired); stop without writing."""


class TimeLimitExceeded(RuntimeError):
    """The job ran longer than its time limit."""


@dataclass
class Claim:
    job_id: int
    owner: str
    attempt: int
    max_attempts: int


def backoff_seconds(attempt: int, cfg: WorkerSettings) -> float:
    """Delay before retry number ``attempt`` (1-based): base * 2^(attempt-1), capped."""
    return float(
        min(cfg.retry_backoff_max_seconds, cfg.retry_backoff_seconds * 2 ** max(attempt - 1, 0))
    )


def claim(db: Database, job_id: int, owner: str, cfg: WorkerSettings) -> Claim | None:
    """Atomically take job ``job_id`` (None if it is not claimable: done, owned, backing off)."""
    now = utcnow()
    backing_off = exists().where(and_(JobDispatch.job_id == Job.id, JobDispatch.not_before > now))
    stmt = (
        update(Job)
        .where(
            Job.id == job_id,
            Job.cancel_requested.is_(False),
            Job.attempt < Job.max_attempts,
            or_(
                and_(Job.status == "queued", ~backing_off),
                and_(Job.status == "running", Job.lease_expires_at < now),
            ),
        )
        .values(
            status="running",
            attempt=Job.attempt + 1,
            lease_owner=owner,
            lease_expires_at=now + dt.timedelta(seconds=cfg.lease_seconds),
            heartbeat_at=now,
            started_at=now,
        )
        .execution_options(synchronize_session=False)
    )
    with db.transaction() as s:
        if s.execute(stmt).rowcount != 1:  # type: ignore[attr-defined]
            return None
        row = s.execute(select(Job.attempt, Job.max_attempts).where(Job.id == job_id)).one()
    return Claim(job_id, owner, int(row[0]), int(row[1]))


def _fenced(c: Claim) -> Any:
    return and_(
        Job.id == c.job_id,
        Job.status == "running",
        Job.lease_owner == c.owner,
        Job.attempt == c.attempt,
    )


def _own_row(s: Any, c: Claim) -> Job:
    job = s.scalar(
        select(Job).where(_fenced(c)).with_for_update().execution_options(populate_existing=True)
    )
    if job is None:
        raise LeaseLost(f"job {c.job_id}: lease of {c.owner} (attempt {c.attempt}) was taken over")
    return job


@dataclass
class _Inputs:
    robot: Robot
    method: str
    options: dict[str, Any]
    hooks: dict[str, Any]
    sessions: list[MeasSession]
    validation: list[MeasSession]
    sids: list[int]
    vids: list[int]
    base_version_id: int | None
    created_by: int | None
    configuration_id: int
    time_limit_s: float


def _load(db: Database, c: Claim, cfg: WorkerSettings) -> _Inputs:
    with db.read() as s, s.begin():
        job = s.get(Job, c.job_id)
        assert job is not None
        conf = get_configuration(s, job.configuration_id)
        if job.base_version_id is not None:
            base = s.get(ModelVersion, job.base_version_id)
            assert base is not None
            robot = Robot.from_dict(json.loads(base.robot_json))
        else:
            robot = configuration_robot(conf)
        options = dict(json.loads(job.options_json))
        hooks = options.pop("test_hooks", None) or {}
        limit = options.pop("time_limit_s", None)
        sids = json.loads(job.session_ids_json)
        vids = json.loads(job.validation_session_ids_json)
        return _Inputs(
            robot=robot,
            method=job.method,
            options=options,
            hooks=hooks if (cfg.test_hooks or os.environ.get("PARCAL_TEST_HOOKS") == "1") else {},
            sessions=_load_sessions(s, sids, robot),
            validation=_load_sessions(s, vids, robot),
            sids=sids,
            vids=vids,
            base_version_id=job.base_version_id,
            created_by=job.created_by_id,
            configuration_id=job.configuration_id,
            # a job may ask for less time than the worker's limit, never more
            time_limit_s=min(float(limit), cfg.job_time_limit_seconds)
            if isinstance(limit, int | float) and not isinstance(limit, bool) and limit > 0
            else cfg.job_time_limit_seconds,
        )


def _finish(
    db: Database, c: Claim, status: str, error: dict[str, Any] | None, timings: Any
) -> None:
    with db.transaction() as s:
        job = _own_row(s, c)
        job.status = status
        job.error_json = dumps(error) if error else None
        job.timings_json = dumps(timings)
        job.finished_at = utcnow()
        job.lease_owner = None
        job.lease_expires_at = None


def _requeue(db: Database, c: Claim, cfg: WorkerSettings, reason: str, timings: Any) -> str:
    """Put a transiently failed job back to ``queued`` with backoff, or fail it for good."""
    if c.attempt >= c.max_attempts:
        _finish(
            db,
            c,
            "failed",
            {
                "title": "Gave up after repeated temporary failures",
                "detail": f"{c.attempt} attempts failed; the last error was: {reason}",
            },
            timings,
        )
        return "failed"
    delay = backoff_seconds(c.attempt, cfg)
    with db.transaction() as s:
        job = _own_row(s, c)
        job.status = "queued"
        job.lease_owner = None
        job.lease_expires_at = None
        d = s.get(JobDispatch, c.job_id) or JobDispatch(job_id=c.job_id, dispatch_count=0)
        d.not_before = utcnow() + dt.timedelta(seconds=delay)
        d.enqueued_at = None  # the reconciler sends it once not_before has passed
        d.last_error = reason[:2000]
        s.add(d)
    log.warning(
        "job %s attempt %s: transient failure, retry in %.1fs: %s",
        c.job_id,
        c.attempt,
        delay,
        reason,
    )
    return "retry"


def execute(db: Database, job_id: int, owner: str, cfg: WorkerSettings | None = None) -> str:
    """Claim and run job ``job_id``; returns the outcome.

    Outcomes: ``succeeded``, ``failed``, ``cancelled``, ``retry`` (queued again
    with backoff), ``skipped`` (not claimable: a duplicate delivery, finished,
    owned by a live worker or backing off) and ``lost`` (the lease was taken
    over while running; nothing was written).
    """
    from calibration.api import CalibrationError, Cancelled, ProgressEvent, calibrate

    cfg = cfg or WorkerSettings()
    c = claim(db, job_id, owner, cfg)
    if c is None:
        return "skipped"
    t_start = time.perf_counter()
    timings: dict[str, float] = {}
    state = {"timed_out": False}
    try:
        inp = _load(db, c, cfg)
        timings["load_s"] = time.perf_counter() - t_start
        deadline = t_start + inp.time_limit_s
        sleep_s = float(inp.hooks.get("sleep_per_iteration_s", 0.0) or 0.0)
        fail_n = int(inp.hooks.get("transient_failures", 0) or 0)
        if c.attempt <= fail_n:
            raise ConnectionError(f"test hook: simulated outage on attempt {c.attempt}")

        def progress(ev: ProgressEvent) -> bool:
            value = float(ev.value)
            now = utcnow()
            with db.transaction() as s:
                n = s.execute(
                    update(Job)
                    .where(_fenced(c))
                    .values(
                        heartbeat_at=now,
                        lease_expires_at=now + dt.timedelta(seconds=cfg.lease_seconds),
                    )
                    .execution_options(synchronize_session=False)
                ).rowcount  # type: ignore[attr-defined]
                if n != 1:
                    raise LeaseLost(f"job {job_id}: lease lost at iteration {ev.iteration}")
                s.add(
                    JobProgress(
                        job_id=job_id,
                        attempt=c.attempt,
                        iteration=int(ev.iteration),
                        metric=str(ev.metric)[:100],
                        value=value if math.isfinite(value) else None,
                    )
                )
                cancel = bool(s.scalar(select(Job.cancel_requested).where(Job.id == job_id)))
            if sleep_s > 0:
                time.sleep(sleep_s)
            if time.perf_counter() > deadline:
                state["timed_out"] = True
                return False
            return not cancel

        t_cal = time.perf_counter()
        result = calibrate(inp.robot, inp.sessions, inp.method, inp.options, progress)
        timings["calibrate_s"] = time.perf_counter() - t_cal
        for name, sec in (result.timings or {}).items():
            if isinstance(sec, int | float) and math.isfinite(sec):
                timings[name] = float(sec)
        metrics = _jsonable(result.metrics) or {}
        if inp.validation:
            from calibration.metrics import evaluate_before_after

            metrics["validation"] = _jsonable(
                evaluate_before_after(inp.robot, result.robot, inp.validation)
            )
        if time.perf_counter() > deadline:
            state["timed_out"] = True
            raise Cancelled("time limit reached after the last iteration")
        return _store(db, c, inp, result, metrics, timings, t_start)
    except LeaseLost as exc:
        log.warning("%s", exc)
        return "lost"
    except Cancelled as exc:
        timings["total_s"] = time.perf_counter() - t_start
        if state["timed_out"]:
            limit = inp.time_limit_s
            err = {
                "title": "Time limit exceeded",
                "detail": f"the job ran longer than its limit of {limit:g} s "
                f"and was stopped ({exc})",
            }
            return _guard(lambda: _finish(db, c, "failed", err, timings), "failed")
        err = {"title": "Cancelled", "detail": str(exc)}
        return _guard(lambda: _finish(db, c, "cancelled", err, timings), "cancelled")
    except CalibrationError as exc:  # bad data: no retry
        timings["total_s"] = time.perf_counter() - t_start
        err = {"title": "Calibration failed", "detail": exc.reason, "field": exc.field}
        return _guard(lambda: _finish(db, c, "failed", err, timings), "failed")
    except TRANSIENT as exc:
        timings["total_s"] = time.perf_counter() - t_start
        reason = f"{type(exc).__name__}: {exc}"
        return _guard(lambda: _requeue(db, c, cfg, reason, timings), "retry")
    except Exception as exc:
        if _is_soft_time_limit(exc):
            timings["total_s"] = time.perf_counter() - t_start
            err = {
                "title": "Time limit exceeded",
                "detail": "the job exceeded the worker's time limit and was stopped",
            }
            return _guard(lambda: _finish(db, c, "failed", err, timings), "failed")
        if isinstance(exc, DBAPIError) and exc.connection_invalidated:
            why = str(exc)
            return _guard(lambda: _requeue(db, c, cfg, why, timings), "retry")
        log.exception("job %s failed", job_id)
        timings["total_s"] = time.perf_counter() - t_start
        err = {
            "title": "Internal error",
            "detail": "the calibration stopped on an unexpected error: "
            f"{type(exc).__name__}: {exc}",
        }
        return _guard(lambda: _finish(db, c, "failed", err, timings), "failed")


def _guard(fn: Any, outcome: str) -> str:
    """Run the final write ``fn``; its own outcome (if it returns one) wins over ``outcome``."""
    try:
        got = fn()
    except LeaseLost as exc:
        log.warning("%s", exc)
        return "lost"
    return got if isinstance(got, str) else outcome


def _is_soft_time_limit(exc: BaseException) -> bool:
    try:
        from billiard.exceptions import SoftTimeLimitExceeded
    except ImportError:  # pragma: no cover
        return False
    return isinstance(exc, SoftTimeLimitExceeded)


def _store(
    db: Database,
    c: Claim,
    inp: _Inputs,
    result: Any,
    metrics: dict[str, Any],
    timings: dict[str, float],
    t_start: float,
) -> str:
    from workers.acceptance import apply_rules

    t_store = time.perf_counter()
    with db.transaction() as s:
        job = _own_row(s, c)
        if job.cancel_requested:
            job.status, job.finished_at = "cancelled", utcnow()
            job.lease_owner = job.lease_expires_at = None
            job.error_json = dumps({"title": "Cancelled", "detail": "cancelled before storing"})
            timings["total_s"] = time.perf_counter() - t_start
            job.timings_json = dumps(timings)
            return "cancelled"
        v = create_version(
            s,
            inp.configuration_id,
            result.robot,
            method=inp.method,
            options=inp.options,
            parent_version_id=inp.base_version_id,
            job_id=c.job_id,
            session_ids=inp.sids,
            validation_session_ids=inp.vids,
            metrics=metrics,
            diagnostics=_jsonable(result.diagnostics),
            identified=_jsonable(result.identified),
            created_by_id=inp.created_by,
        )
        if inp.hooks.get("fail_after_version_write"):
            raise RuntimeError("test hook: failure after the version row was written")
        apply_rules(s, job, v, result.robot, inp.sessions)
        timings["store_s"] = time.perf_counter() - t_store
        timings["total_s"] = time.perf_counter() - t_start
        job.status = "succeeded"
        job.result_version_id = v.id
        job.finished_at = utcnow()
        job.timings_json = dumps(timings)
        job.error_json = None
        job.lease_owner = None
        job.lease_expires_at = None
        s.execute(
            update(JobDispatch)
            .where(JobDispatch.job_id == c.job_id)
            .values(not_before=None, last_error=None)
        )
    return "succeeded"
