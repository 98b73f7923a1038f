"""The job runner: one calibration job runs exactly once, whatever workers or brokers do.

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

This is the one job runner: the Celery task ``parcal.run_job``
(:mod:`workers.app`), the embedded worker (:mod:`workers.embedded`) and the
workflow's calibration steps (:mod:`service.workflows.steps`) all call
:func:`execute`; its settings are :class:`service.jobs.settings.RunnerSettings`.
"""

from __future__ import annotations

import datetime as dt
import json
import logging
import math
import os
import time
from dataclasses import dataclass, field
from typing import Any

from sqlalchemy import and_, exists, or_, select, update
from sqlalchemy.exc import DBAPIError, OperationalError

from calibration.api import CalibrationError, Cancelled
from calibration.session import Session as MeasSession
from kinematics.robot import Robot
from service.common.jsonutil import dumps, jsonable
from service.db import Database, utcnow
from service.jobs.models import Job, JobDispatch, JobProgress
from service.jobs.settings import RunnerSettings
from service.robots.service import configuration_robot, get_configuration
from service.sessions.service import load_sessions
from service.versions.models import ModelVersion
from service.versions.service import create_version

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


def backoff_seconds(attempt: int, cfg: RunnerSettings) -> float:
    """Delay before retry number ``attempt`` (1-based): base * 2^(attempt-1), capped."""
    return float(
        min(cfg.retry_backoff_max_seconds, cfg.retry_backoff_seconds * 2 ** max(attempt - 1, 0))
    )


def claim(db: Database, job_id: int, owner: str, cfg: RunnerSettings) -> Claim | None:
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
    queued_s: float


def _load(db: Database, c: Claim, cfg: RunnerSettings) -> _Inputs:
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
            sessions=load_sessions(s, sids, robot),
            validation=load_sessions(s, vids, robot),
            sids=sids,
            vids=vids,
            base_version_id=job.base_version_id,
            created_by=job.created_by_id,
            configuration_id=job.configuration_id,
            # from the request to this attempt's claim (the job's first wait, or its retry's)
            queued_s=(job.started_at - job.created_at).total_seconds()
            if job.started_at is not None and job.created_at is not None
            else 0.0,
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


def _requeue(db: Database, c: Claim, cfg: RunnerSettings, reason: str, timings: Any) -> str:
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


def _compute(inp: _Inputs, sleep_s: float, block_s: float, emit: Any) -> tuple[Any, ...]:
    """The computation (runs in the forked child): identification plus validation metrics.

    Returns ``("ok", result, metrics, timings)`` or ``("calibration_error", reason,
    field)``; progress events go to the parent through ``emit``.
    """
    from calibration.api import ProgressEvent, calibrate

    def progress(ev: ProgressEvent) -> bool:
        emit((int(ev.iteration), str(ev.metric)[:100], float(ev.value)))
        if sleep_s > 0:
            time.sleep(sleep_s)
        return True  # the parent stops this process itself (SIGKILL) when it must

    try:
        if block_s > 0:  # test hook: a long step before the first iteration (cf. the SVD)
            time.sleep(block_s)
        t_cal = time.perf_counter()
        result = calibrate(inp.robot, inp.sessions, inp.method, inp.options, progress)
        timings = {"calibrate_s": time.perf_counter() - t_cal}
        for name, sec in (result.timings or {}).items():
            if isinstance(sec, int | float) and math.isfinite(sec):
                timings[name] = float(sec)
        t_unc = time.perf_counter()
        unc = uncertainty(inp.robot, inp.sessions, inp.method, inp.options, result)
        result.diagnostics = {**(result.diagnostics or {}), "uncertainty": unc}
        timings["uncertainty_s"] = time.perf_counter() - t_unc
        metrics = jsonable(result.metrics) or {}
        if inp.validation:
            from calibration.metrics import evaluate_before_after

            metrics["validation"] = jsonable(
                evaluate_before_after(inp.robot, result.robot, inp.validation)
            )
    except CalibrationError as exc:
        return ("calibration_error", exc.reason, exc.field)
    return ("ok", result, metrics, timings)


def uncertainty(
    start: Robot,
    sessions: list[MeasSession],
    method: str,
    options: dict[str, Any],
    result: Any,
) -> dict[str, Any]:
    """Per-parameter standard deviations of a finished calibration, stored with its version.

    :func:`calibration.uncertainty.parameter_uncertainty` at the calibrated model on the
    calibration sessions without the method's outliers: the Gauss-Markov covariance
    ``sigma0^2 S (S J^T J S)^+ S`` of the linearised least-squares estimate, rank-truncated
    and restricted to the method's scale convention, with ``sigma0^2 = r^T r / (m - rank)``
    (a-posteriori) when the method has no measurement sigma (the self-calibration
    methods, ``integrated`` without ``sigma_*`` options). Gauge parameters are marked
    ``not identifiable`` (no sigma). ``end-effector`` without ``sigma_*`` options (the
    unweighted eq. 5.57, mm and rad rows mixed) uses the covariance of that estimate itself,
    ``(J^T J)^-1 J^T Sigma J (J^T J)^-1`` with a position and an orientation noise level
    estimated from the residuals. Degenerate data give ``{"available": false, "reason":
    ...}``: the job still succeeds.
    ``start`` is the model the job started from, ``result`` the method's
    :class:`calibration.api.CalibrationResult`.
    """
    from calibration.uncertainty import parameter_uncertainty

    try:
        u = parameter_uncertainty(start, result.robot, sessions, method, options, result.outliers)
    except CalibrationError as exc:
        return {"available": False, "reason": exc.reason}
    except (ValueError, ArithmeticError) as exc:  # numpy's LinAlgError is a ValueError
        return {"available": False, "reason": f"{type(exc).__name__}: {exc}"}
    out: dict[str, Any] = jsonable(u.to_dict())
    out["poses_left_out"] = [int(i) for i in result.outliers]
    return out


class _Heartbeat:
    """Lease renewal of one claim, by fenced UPDATE, plus the progress rows and the cancel flag."""

    def __init__(self, db: Database, c: Claim, cfg: RunnerSettings) -> None:
        self.db, self.c, self.cfg = db, c, cfg
        self.interval = cfg.heartbeat_interval()
        self.renewed_at = time.monotonic()  # the claim itself granted a full lease
        self.pending: list[tuple[int, str, float]] = []

    def beat(self, events: list[tuple[int, str, float]]) -> bool:
        """Renew the lease and store ``events``; True if a cancel was requested.

        Raises :class:`LeaseLost` when the fence fails (another worker owns the
        job, or the reconciler ended it), or when the database could not be
        reached for longer than the lease (someone may have taken the job over).
        """
        self.pending.extend(events)
        c, now = self.c, utcnow()
        t0 = time.monotonic()
        try:
            with self.db.transaction() as s:
                n = s.execute(
                    update(Job)
                    .where(_fenced(c))
                    .values(
                        heartbeat_at=now,
                        lease_expires_at=now + dt.timedelta(seconds=self.cfg.lease_seconds),
                    )
                    .execution_options(synchronize_session=False)
                ).rowcount  # type: ignore[attr-defined]
                if n != 1:
                    last = self.pending[-1][0] if self.pending else None
                    where = f"at iteration {last}" if last is not None else "before iteration 0"
                    raise LeaseLost(f"job {c.job_id}: lease lost {where} (heartbeat)")
                for it, metric, value in self.pending:
                    s.add(
                        JobProgress(
                            job_id=c.job_id,
                            attempt=c.attempt,
                            iteration=it,
                            metric=metric,
                            value=value if math.isfinite(value) else None,
                        )
                    )
                cancel = bool(s.scalar(select(Job.cancel_requested).where(Job.id == c.job_id)))
        except TRANSIENT as exc:
            if time.monotonic() - self.renewed_at > self.cfg.lease_seconds:
                raise LeaseLost(
                    f"job {c.job_id}: could not renew the lease for "
                    f"{time.monotonic() - self.renewed_at:.0f} s ({exc})"
                ) from exc
            log.warning("job %s: heartbeat failed, retrying: %s", c.job_id, exc)
            return False
        self.pending.clear()
        self.renewed_at = t0
        return cancel


def execute(db: Database, job_id: int, owner: str, cfg: RunnerSettings | None = None) -> str:
    """Claim and run job ``job_id``; returns the outcome.

    Outcomes: ``succeeded``, ``failed``, ``cancelled``, ``retry`` (queued again
    with backoff), ``skipped`` (not claimable: a duplicate delivery, finished,
    owned by a live worker or backing off) and ``lost`` (the lease was taken
    over while running; nothing was written).

    The computation runs in a forked child (:class:`service.jobs.isolate.Isolated`);
    this process is the heartbeat: every ``heartbeat_interval()`` s, and at
    every progress event, it renews the lease by a fenced UPDATE, stores the
    events and reads the cancel flag. A lost lease, a cancel or the time limit
    SIGKILLs the child at once.
    """
    cfg = cfg or RunnerSettings()
    c = claim(db, job_id, owner, cfg)
    if c is None:
        return "skipped"
    run = _Attempt(db, c, cfg)
    try:
        inp = run.inp = _load(db, c, cfg)
        run.timings["queued_s"] = inp.queued_s
        run.timings["load_s"] = time.perf_counter() - run.t_start
        result, metrics, child_timings = _compute_in_child(run, inp)
        run.timings.update(child_timings)
        return _store(db, c, inp, result, metrics, run.timings, run.t_start)
    except LeaseLost as exc:
        log.warning("%s; the computation was stopped", exc)
        return "lost"
    except Exception as exc:
        return _failed(run, exc)
    finally:
        if run.child is not None:
            run.child.kill()  # never leave a computation running (soft time limit, any error)


@dataclass
class _Attempt:
    """One claimed attempt of a job: its clock, timings and computation child."""

    db: Database
    c: Claim
    cfg: RunnerSettings
    t_start: float = field(default_factory=time.perf_counter)
    timings: dict[str, float] = field(default_factory=dict)
    inp: _Inputs | None = None
    child: Any = None
    timed_out: bool = False

    def end(self, status: str, error: dict[str, Any]) -> str:
        """Record the final ``status`` with ``error`` (the outcome, or ``lost``)."""
        self.timings["total_s"] = time.perf_counter() - self.t_start
        return _guard(lambda: _finish(self.db, self.c, status, error, self.timings), status)

    def retry(self, reason: str, *, timed: bool = True) -> str:
        """Queue the job again with backoff (or fail it after its last attempt)."""
        if timed:
            self.timings["total_s"] = time.perf_counter() - self.t_start
        return _guard(lambda: _requeue(self.db, self.c, self.cfg, reason, self.timings), "retry")


def _compute_in_child(run: _Attempt, inp: _Inputs) -> tuple[Any, dict[str, Any], dict[str, Any]]:
    """Run the computation in a forked child while this process beats the lease.

    Returns ``(result, metrics, timings)``. Raises :class:`Cancelled` (cancel
    requested, or the time limit: ``run.timed_out``), :class:`CalibrationError`
    (the method's refusal) or :class:`LeaseLost`.
    """
    from service.jobs.isolate import Isolated

    deadline = time.monotonic() - (time.perf_counter() - run.t_start) + inp.time_limit_s
    sleep_s = float(inp.hooks.get("sleep_per_iteration_s", 0.0) or 0.0)
    block_s = float(inp.hooks.get("block_before_calibrate_s", 0.0) or 0.0)
    fail_n = int(inp.hooks.get("transient_failures", 0) or 0)
    if run.c.attempt <= fail_n:
        raise ConnectionError(f"test hook: simulated outage on attempt {run.c.attempt}")
    hb = _Heartbeat(run.db, run.c, run.cfg)
    child = Isolated(lambda emit: _compute(inp, sleep_s, block_s, emit), run.cfg.compute_nice)
    run.child = child
    next_beat = time.monotonic() + hb.interval
    answer: tuple[Any, ...] | None = None
    while answer is None:
        msgs = child.receive(min(next_beat, deadline) - time.monotonic())
        events = [m[1] for m in msgs if m[0] == "event"]
        answer = next((m[1] for m in msgs if m[0] == "done"), None)
        if events or time.monotonic() >= next_beat:
            if hb.beat(events):
                child.kill()
                raise Cancelled("cancel requested")
            next_beat = time.monotonic() + hb.interval
        if answer is None and time.monotonic() > deadline:
            child.kill()
            run.timed_out = True
            raise Cancelled("stopped at the time limit")
    if hb.pending:
        hb.beat([])
    if answer[0] == "calibration_error":
        raise CalibrationError(answer[1], answer[2])
    _, result, metrics, child_timings = answer
    return result, metrics, child_timings


def _internal_error(what: str) -> dict[str, Any]:
    return {
        "title": "Internal error",
        "detail": f"the calibration stopped on an unexpected error: {what}",
    }


def _failed(run: _Attempt, exc: Exception) -> str:
    """The outcome of an attempt that raised ``exc``: recorded, or queued again if transient.

    Called inside the ``except`` block (``log.exception`` logs the traceback).
    """
    from service.jobs.isolate import ChildCrashed, ChildDied

    if isinstance(exc, Cancelled):
        if run.timed_out:
            assert run.inp is not None
            detail = (
                f"the job ran longer than its limit of {run.inp.time_limit_s:g} s "
                f"and was stopped ({exc})"
            )
            return run.end("failed", {"title": "Time limit exceeded", "detail": detail})
        return run.end("cancelled", {"title": "Cancelled", "detail": str(exc)})
    if isinstance(exc, CalibrationError):  # bad data: no retry
        err = {"title": "Calibration failed", "detail": exc.reason, "field": exc.field}
        return run.end("failed", err)
    if isinstance(exc, TRANSIENT):
        return run.retry(f"{type(exc).__name__}: {exc}")
    if isinstance(exc, ChildCrashed | ChildDied):
        log.error("job %s: %s", run.c.job_id, exc)
        return run.end("failed", _internal_error(str(exc).splitlines()[0]))
    if _is_soft_time_limit(exc):
        detail = "the job exceeded the worker's time limit and was stopped"
        return run.end("failed", {"title": "Time limit exceeded", "detail": detail})
    if isinstance(exc, DBAPIError) and exc.connection_invalidated:
        return run.retry(str(exc), timed=False)
    log.exception("job %s failed", run.c.job_id)
    return run.end("failed", _internal_error(f"{type(exc).__name__}: {exc}"))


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
    from service.deployments.service import create_deployment
    from service.versions.acceptance import apply_rules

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
            diagnostics=jsonable(result.diagnostics),
            identified=jsonable(result.identified),
            created_by_id=inp.created_by,
        )
        if inp.hooks.get("fail_after_version_write"):
            raise RuntimeError("test hook: failure after the version row was written")
        apply_rules(s, job, v, result.robot, inp.sessions, create_deployment)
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
