"""The embedded default worker: a child process that takes jobs straight from the database.

Chosen over Celery's embedded transports (measurements in docs/workers.md):
kombu's SQLAlchemy and filesystem transports poll as well, add a second
queue beside the ``jobs`` table that can disagree with it, and lose a fetched
message when the worker is SIGKILLed - so the reconciler is needed anyway.
Here the ``jobs`` table IS the queue: the worker polls for the oldest
claimable job every ``poll_interval_seconds`` (an indexed one-row query),
claims it with the same atomic UPDATE as the Celery task
(:func:`service.jobs.runner.claim`) and runs the reconciler every
``reconcile_interval_seconds`` to take back jobs of a killed worker. The
``workflows`` table is a queue the same way: when no job waits, the worker
advances the oldest runnable workflow by one step
(:func:`workers.workflow_tasks.advance_workflow`: queued, or its lease
expired because its worker died), so workflows never run in the API process.
So are the ``deployments`` and ``collections`` tables: every round, and every
poll period from a thread of its own while a job computes, the worker starts
each pending record in a thread of its own
(:meth:`workers.deploy_tasks.ThreadRunner.sweep`, with the Celery task's
retries), so the API process never opens a controller bus.

``parcal serve`` starts it as a supervised child process (restarted when it
dies; it exits when its parent does), so the API stays responsive while a job
computes. ``parcal worker --embedded`` runs it stand-alone.
"""

from __future__ import annotations

import argparse
import atexit
import contextlib
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

from sqlalchemy import and_, exists, or_, select

from service.db import Database, utcnow
from service.jobs.models import Job, JobDispatch
from service.settings import Settings
from workers.settings import WorkerSettings

log = logging.getLogger("parcal.workers")


def next_job(db: Database) -> int | None:
    """The oldest job that a worker may claim now (None if there is none)."""
    now = utcnow()
    backing_off = exists().where(and_(JobDispatch.job_id == Job.id, JobDispatch.not_before > now))
    with db.read() as s, s.begin():
        return s.scalar(
            select(Job.id)
            .where(
                Job.cancel_requested.is_(False),
                Job.attempt < Job.max_attempts,
                or_(
                    and_(Job.status == "queued", ~backing_off),
                    and_(Job.status == "running", Job.lease_expires_at < now),
                ),
            )
            .order_by(Job.id)
            .limit(1)
        )


def run(
    db: Database,
    cfg: WorkerSettings,
    stop: threading.Event,
    owner: str,
    parent_pid: int | None = None,
    wake_fd: int | None = None,
) -> None:
    """Poll, claim and execute jobs, workflow steps, deployments and collections until
    ``stop`` is set (or the parent process is gone).

    ``wake_fd``: a pipe the parent writes a byte to for every new job, workflow,
    deployment or collection (``parcal serve``), so an idle worker starts at once
    instead of at its next poll; its end of file means the parent is gone.
    """
    from service.jobs.runner import execute
    from workers.reconciler import reconcile
    from workers.scheduler import run_due

    next_reconcile = 0.0
    gateway = _gateway_runner(db)
    if gateway is not None:  # also while a job computes: a deployment never waits for one
        sweeper = threading.Thread(
            target=_sweep_while_busy,
            args=(gateway, cfg, stop),
            name="parcal-gateway-sweep",
            daemon=True,
        )
        sweeper.start()
    while not stop.is_set():
        if parent_pid is not None and os.getppid() != parent_pid:
            log.warning("embedded worker: parent %s is gone, exiting", parent_pid)
            return
        try:
            if time.monotonic() >= next_reconcile:
                reconcile(db, cfg, None)
                run_due(db, cfg, None)
                next_reconcile = time.monotonic() + cfg.reconcile_interval_seconds
            if gateway is not None:  # each round: the pending deployments and collections
                gateway.sweep(cfg)
            job_id = next_job(db)
            if job_id is None and _advance_a_workflow(db):
                continue
            if job_id is None:
                if not _idle(stop, cfg, wake_fd):
                    log.warning("embedded worker: the parent closed the wake pipe, exiting")
                    return
                continue
            outcome = execute(db, job_id, owner, cfg)
            log.info("job %s: %s", job_id, outcome)
        except Exception:  # database briefly gone: wait and try again
            log.exception("embedded worker round failed")
            stop.wait(1.0)


def _sweep_while_busy(gateway: Any, cfg: WorkerSettings, stop: threading.Event) -> None:
    """Start the claimable deployments and collections every poll period, so that they
    start while the main loop runs a job or a workflow step too (the main loop also sweeps
    at once when the API wakes it)."""
    while not stop.wait(cfg.poll_interval_seconds):
        try:
            gateway.sweep(cfg)
        except Exception:  # database briefly gone: wait and try again
            log.exception("embedded worker: deployment sweep failed")
            stop.wait(1.0)


def _advance_a_workflow(db: Database) -> bool:
    """Advance the oldest runnable workflow by one step; False if none is runnable.

    The deploy step's deployment is pushed here, like the other steps' work.
    """
    from service.workflows.engine import next_runnable
    from workers.deploy_tasks import deploy
    from workers.workflow_tasks import advance_workflow

    wid = next_runnable(db)
    if wid is None:
        return False
    advance_workflow(db, wid, lambda dep_id: deploy(db, dep_id))
    return True


def _idle(stop: threading.Event, cfg: WorkerSettings, wake_fd: int | None) -> bool:
    """Wait one poll period, or until woken; False when the parent closed the wake pipe."""
    if wake_fd is None:
        stop.wait(cfg.poll_interval_seconds)
        return True
    return _wait_for_wake(wake_fd, cfg.poll_interval_seconds)


def _wait_for_wake(fd: int, timeout: float) -> bool:
    """Wait up to ``timeout`` s for a wake byte on ``fd``; False on end of file."""
    import select

    ready, _, _ = select.select([fd], [], [], timeout)
    if ready:
        return os.read(fd, 4096) != b""
    return True


def _gateway_runner(db: Database) -> Any:
    """The gateway issue's thread runner for deployments and collections (None if absent)."""
    try:
        from workers.deploy_tasks import ThreadRunner
    except ImportError:  # pragma: no cover - the gateway part is not installed
        return None
    return ThreadRunner(db)


def main(argv: list[str] | None = None) -> None:
    """``python -m workers.embedded [--parent PID]``: one embedded worker process."""
    import socket

    p = argparse.ArgumentParser(prog="python -m workers.embedded")
    p.add_argument("--parent", type=int, default=None, help="exit when this parent exits")
    p.add_argument(
        "--wake-stdin", action="store_true", help="a byte on stdin means: look for a job now"
    )
    args = p.parse_args(argv)
    logging.basicConfig(level=os.environ.get("PARCAL_LOG_LEVEL", "INFO"))
    from calibration import api

    api.load_builtin_methods()
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    db = Database(Settings())
    owner = f"embedded:{socket.gethostname()}:{os.getpid()}"
    try:
        wake = sys.stdin.fileno() if args.wake_stdin else None
        run(db, WorkerSettings(), stop, owner, args.parent, wake)
    finally:
        db.dispose()


# ------------------------------------------------------------ supervision
class Supervisor:
    """Keep ``concurrency`` worker child processes alive (restart after a crash or SIGKILL)."""

    def __init__(
        self,
        cmd: list[str],
        concurrency: int = 1,
        env: dict[str, str] | None = None,
        wake: bool = False,
    ):
        self.cmd = cmd
        self.env = env
        self.wake_pipe = wake
        self.procs: list[subprocess.Popen[bytes] | None] = [None] * concurrency
        self.restarts = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="parcal-supervisor", daemon=True)

    def start(self) -> Supervisor:
        for k in range(len(self.procs)):
            self.procs[k] = self._spawn()
        self._thread.start()
        atexit.register(self.stop)
        return self

    def _spawn(self) -> subprocess.Popen[bytes]:
        if not self.wake_pipe:
            return subprocess.Popen(self.cmd, env=self.env)
        p = subprocess.Popen(self.cmd, env=self.env, stdin=subprocess.PIPE)
        assert p.stdin is not None
        os.set_blocking(p.stdin.fileno(), False)  # a busy child must never block the API
        return p

    def wake(self) -> None:
        """Tell idle children that a job is waiting (one byte each; a full pipe is fine)."""
        for p in self.procs:
            if p is not None and p.stdin is not None and p.poll() is None:
                with contextlib.suppress(BlockingIOError, BrokenPipeError, OSError):
                    os.write(p.stdin.fileno(), b"j")

    def _loop(self) -> None:
        while not self._stop.wait(0.5):
            for k, p in enumerate(self.procs):
                if p is not None and p.poll() is not None and not self._stop.is_set():
                    log.warning("worker process %s exited (%s); restarting", p.pid, p.returncode)
                    self.restarts += 1
                    self.procs[k] = self._spawn()

    def pids(self) -> list[int]:
        return [p.pid for p in self.procs if p is not None]

    def stop(self) -> None:
        self._stop.set()
        for p in self.procs:
            if p is not None and p.poll() is None:
                p.terminate()
        for p in self.procs:
            if p is not None:
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    p.kill()


def worker_command(settings: Any) -> list[str]:
    """The child command: Celery against the broker if one is configured, else the DB poller."""
    if WorkerSettings().broker_url:
        return [
            sys.executable,
            "-m",
            "celery",
            "-A",
            "workers.app",
            "worker",
            "--concurrency",
            "1",
            "--loglevel",
            "INFO",
            "-n",
            f"embedded-{os.getpid()}@%h",
        ]
    return [
        sys.executable,
        "-m",
        "workers.embedded",
        "--parent",
        str(os.getpid()),
        "--wake-stdin",
    ]


def attach_dispatcher(app: Any, settings: Any) -> None:
    """Set the API's dispatch hooks: Celery sends with a broker, else records only.

    Without a broker the ``jobs`` (a dispatch record), ``workflows``,
    ``deployments`` and ``collections`` tables are the queue: the embedded
    worker process polls them (:func:`attach` adds the wake-ups). Either way the
    API process runs none of that work itself and never opens a controller bus.
    """
    from workers.deploy_tasks import attach_dispatcher as attach_gateway_dispatcher
    from workers.reconciler import record_dispatch

    db: Database = app.state.db
    if WorkerSettings().broker_url:
        from workers.app import send_job, send_workflow

        def dispatch(job_id: int) -> None:
            record_dispatch(db, job_id)
            send_job(job_id)

        app.state.dispatch_job = dispatch
        app.state.dispatch_workflow = send_workflow
    else:
        app.state.dispatch_job = lambda job_id: record_dispatch(db, job_id)
        app.state.dispatch_workflow = lambda workflow_id: None
    attach_gateway_dispatcher(app, settings)  # deployments and collections


def attach(app: Any, settings: Any) -> None:
    """The ``parcal serve`` hook: dispatcher plus one supervised worker child process."""
    attach_dispatcher(app, settings)
    env = dict(os.environ)
    if settings.data_dir is not None:
        env.setdefault("PARCAL_DATA_DIR", str(settings.data_dir))
    if settings.database_url:
        env.setdefault("PARCAL_DATABASE_URL", settings.database_url)
    embedded = not WorkerSettings().broker_url
    sup = Supervisor(worker_command(settings), 1, env, wake=embedded).start()
    app.state.worker_supervisor = sup
    if embedded:  # the records are stored: wake the worker so it takes them now
        for hook in ("dispatch_job", "dispatch_deployment", "dispatch_collection"):
            setattr(app.state, hook, _and_wake(getattr(app.state, hook), sup))
        app.state.dispatch_workflow = lambda workflow_id: sup.wake()


def _and_wake(dispatch: Callable[[int], Any], sup: Supervisor) -> Callable[[int], None]:
    """``dispatch`` (it records the id), then a wake byte to the worker children."""

    def dispatch_and_wake(ident: int) -> None:
        dispatch(ident)
        sup.wake()

    return dispatch_and_wake


if __name__ == "__main__":
    main()
