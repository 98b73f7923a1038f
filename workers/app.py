"""The Celery application ``workers.app``: calibration, workflows, validation, deployment, beat.

Run: ``celery -A workers.app worker`` (or ``parcal worker``) and
``celery -A workers.app beat`` (or ``parcal beat``), with
``PARCAL_BROKER_URL=redis://...`` and ``PARCAL_DATABASE_URL`` set.

Messages carry only ids; the database row decides (see :mod:`service.jobs.runner`).
Tasks are acknowledged late and rejected (re-queued) when the pool child dies,
one message is prefetched at a time, and every worker also runs the
reconciler (at start and then every ``reconcile_interval_seconds``), so a
lost message or a killed worker delays a job but never loses it.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import uuid
from collections.abc import Callable
from typing import Any

from celery import Celery, signals

from service.db import Database
from service.settings import Settings
from workers.settings import WorkerSettings

log = logging.getLogger("parcal.workers")

_wcfg = WorkerSettings()
BROKER = _wcfg.broker_url or "redis://127.0.0.1:6379/0"
RUN_JOB = "parcal.run_job"
RUN_DEPLOYMENT = "parcal.run_deployment"
ADVANCE_WORKFLOW = "parcal.advance_workflow"  # the task is in workers.workflow_tasks

app = Celery(
    "parcal",
    broker=BROKER,
    include=["workers.app", "workers.deploy_tasks", "workers.workflow_tasks"],
)
app.conf.update(
    task_acks_late=True,
    task_reject_on_worker_lost=True,
    worker_prefetch_multiplier=1,
    task_ignore_result=True,
    task_default_queue="parcal",
    task_serializer="json",
    accept_content=["json"],
    broker_connection_retry_on_startup=True,
    broker_connection_max_retries=None,
    # a job's own time limit is enforced per iteration; this is the worker's hard stop
    task_soft_time_limit=_wcfg.job_time_limit_seconds + 30.0,
    task_time_limit=_wcfg.job_time_limit_seconds + 60.0,
    worker_cancel_long_running_tasks_on_connection_loss=False,
    worker_hijack_root_logger=False,
    broker_transport_options={"visibility_timeout": 3600},
    beat_schedule={
        "parcal-reconcile": {
            "task": "parcal.reconcile",
            "schedule": _wcfg.reconcile_interval_seconds,
        },
        "parcal-schedules": {
            "task": "parcal.run_schedules",
            "schedule": _wcfg.schedule_interval_seconds,
        },
    },
)


def _embedded_transport_options(broker: str) -> dict[str, Any]:
    """Options of Celery's own embedded transports (measured as candidates, docs/workers.md)."""
    poll = _wcfg.poll_interval_seconds
    if broker.startswith("filesystem://"):
        from pathlib import Path

        folder = Path(os.environ.get("PARCAL_DATA_DIR", "./parcal-data")) / "broker"
        folder.mkdir(parents=True, exist_ok=True)
        return {
            "data_folder_in": str(folder),
            "data_folder_out": str(folder),
            # kombu's default control folder is ./control in the working directory
            "control_folder": str(folder / "control"),
            "store_processed": False,
            "polling_interval": poll,
        }
    if broker.startswith("sqla+"):
        # kombu's SQLAlchemy transport hands its options to create_engine, which refuses
        # polling_interval: set the transport's class default instead
        from kombu.transport import sqlalchemy as kombu_sqla

        kombu_sqla.Transport.polling_interval = poll
    return {}


if not BROKER.startswith(("redis://", "rediss://")):
    app.conf.broker_transport_options = _embedded_transport_options(BROKER)

_DB: dict[int, Database] = {}


def database() -> Database:
    """This process's database (one engine per process: pool children must not share it)."""
    pid = os.getpid()
    if pid not in _DB:
        for db in _DB.values():  # inherited through fork: drop without closing
            db.engine.dispose(close=False)
        _DB.clear()
        _DB[pid] = Database(Settings())
    return _DB[pid]


def owner_name() -> str:
    return f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:8]}"


def send_job(job_id: int) -> None:
    """Put job ``job_id`` on the broker."""
    app.send_task(RUN_JOB, args=[job_id])


def send_workflow(workflow_id: int) -> None:
    """Put workflow ``workflow_id`` on the broker: its next step (``parcal.advance_workflow``)."""
    app.send_task(ADVANCE_WORKFLOW, args=[workflow_id])


def send_deploy(deployment_id: int) -> None:
    """Put deployment ``deployment_id`` on the broker: the one deployment task,
    ``parcal.run_deployment`` (:mod:`workers.deploy_tasks`, retries with backoff)."""
    app.send_task(RUN_DEPLOYMENT, args=[deployment_id])


def dispatch(job_id: int) -> None:
    """Record and send a new job (the API's ``dispatch_job`` hook)."""
    from workers.reconciler import record_dispatch

    record_dispatch(database(), job_id)
    send_job(job_id)


@app.task(name=RUN_JOB, bind=True, acks_late=True, reject_on_worker_lost=True)
def run_job(self: Any, job_id: int) -> str:
    """Claim and run calibration job ``job_id`` (a duplicate delivery does nothing)."""
    from service.jobs.runner import execute

    outcome = execute(database(), int(job_id), owner_name(), WorkerSettings())
    log.info("job %s: %s", job_id, outcome)
    return outcome


@app.task(name="parcal.reconcile")
def reconcile_task() -> dict[str, Any]:
    """One reconciler round: jobs, then the workflows waiting for a worker."""
    from workers.reconciler import reconcile, resend_workflows

    cfg = WorkerSettings()
    out = reconcile(database(), cfg, send_job)
    out["workflows"] = resend_workflows(database(), cfg, send_workflow)
    return out


@app.task(name="parcal.run_schedules")
def run_schedules_task() -> list[int]:
    from workers.scheduler import run_due

    return run_due(database(), WorkerSettings(), dispatch)


@app.task(name="parcal.validate", acks_late=True, reject_on_worker_lost=True)
def validate_task(version_id: int, session_ids: list[int]) -> dict[str, Any]:
    """Evaluate a stored version on sessions (metrics recorded in the audit trail)."""
    from workers.tasks_extra import validate_version

    return validate_version(database(), int(version_id), [int(x) for x in session_ids])


# --------------------------------------------------------------- worker hooks
_stop = threading.Event()


def _reconcile_round(cfg: WorkerSettings) -> None:
    """Jobs, then the workflows waiting for a worker (:mod:`workers.reconciler`)."""
    from workers.reconciler import reconcile, resend_workflows

    reconcile(database(), cfg, send_job)
    resend_workflows(database(), cfg, send_workflow)


#: What every Celery worker runs at its start and then every
#: ``reconcile_interval_seconds``, in one thread: the rounds that re-send what a lost
#: message or a killed worker left behind. Other task modules add theirs
#: (:mod:`workers.deploy_tasks`: the pending deployments and collections).
ROUNDS: list[Callable[[WorkerSettings], Any]] = [_reconcile_round]


def _rounds_loop() -> None:
    cfg = WorkerSettings()
    while not _stop.is_set():
        for round_ in ROUNDS:
            try:
                round_(cfg)
            except Exception:  # keep going: the database or broker may be back next round
                log.exception("worker round %s failed", round_.__name__)
        _stop.wait(cfg.reconcile_interval_seconds)


@signals.worker_ready.connect
def _on_worker_ready(**_: Any) -> None:
    threading.Thread(target=_rounds_loop, name="parcal-reconciler", daemon=True).start()


@signals.worker_shutdown.connect
def _on_worker_shutdown(**_: Any) -> None:
    _stop.set()


@signals.worker_process_init.connect
def _on_child_start(**_: Any) -> None:
    # never reuse the parent's connections after fork, and never close them from here
    # (closing would end the parent's sessions on the shared sockets)
    for db in _DB.values():
        db.engine.dispose(close=False)
    _DB.clear()
    from calibration import api

    api.load_builtin_methods()  # import the methods once, not in the first job
