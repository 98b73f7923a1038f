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
    """Poll, claim and execute jobs and workflow steps until ``stop`` is set (or the parent
    process is gone).

    ``wake_fd``: a pipe the parent writes a byte to for every new job or workflow
    (``parcal serve``), so an idle worker starts at once instead of at its next
    poll; its end of file means the parent is gone.
    """
    from service.jobs.runner import execute
    from service.workflows.engine import next_runnable
    from workers.deploy_tasks import deploy
    from workers.reconciler import reconcile
    from workers.scheduler import run_due
    from workers.workflow_tasks import advance_workflow

    next_reconcile = 0.0
    runner = _gateway_runner(db)
    while not stop.is_set():
        if parent_pid is not None and os.getppid() != parent_pid:
            log.warning("embedded worker: parent %s is gone, exiting", parent_pid)
            return
        try:
            if time.monotonic() >= next_reconcile:
                reconcile(db, cfg, None)
                run_due(db, cfg, None)
                if runner is not None:  # deployments / collections left pending (auto-deploy)
                    from workers.deploy_tasks import sweep

                    sweep(db, runner.deployment, runner.collection, cfg.requeue_after_seconds)
                next_reconcile = time.monotonic() + cfg.reconcile_interval_seconds
            job_id = next_job(db)
            if job_id is None and (wid := next_runnable(db)) is not None:
                # the deploy step's deployment is pushed here, like the other steps' work
                advance_workflow(db, wid, lambda dep_id: deploy(db, dep_id))
                continue
            if job_id is None:
                if wake_fd is None:
                    stop.wait(cfg.poll_interval_seconds)
                elif not _wait_for_wake(wake_fd, cfg.poll_interval_seconds):
                    log.warning("embedded worker: the parent closed the wake pipe, exiting")
                    return
                continue
            outcome = execute(db, job_id, owner, cfg)
            log.info("job %s: %s", job_id, outcome)
        except Exception:  # database briefly gone: wait and try again
            log.exception("embedded worker round failed")
            stop.wait(1.0)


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
    """Set ``app.state.dispatch_job``: Celery send with a broker, else a dispatch record only."""
    from workers.reconciler import record_dispatch

    db: Database = app.state.db
    if WorkerSettings().broker_url:
        from workers.app import send_deploy, send_job

        def dispatch(job_id: int) -> None:
            record_dispatch(db, job_id)
            send_job(job_id)

        app.state.dispatch_job = dispatch
        app.state.dispatch_deployment = lambda dep_id: send_deploy(dep_id)
        from workers.app import send_workflow

        app.state.dispatch_workflow = send_workflow
    else:
        app.state.dispatch_job = lambda job_id: record_dispatch(db, job_id)
        # the workflows table is the queue: the embedded worker polls it (woken by attach)
        app.state.dispatch_workflow = lambda workflow_id: None
        app.state.dispatch_deployment = lambda dep_id: threading.Thread(
            target=_deploy_in_thread, args=(db, dep_id), daemon=True
        ).start()
    from workers.deploy_tasks import attach_dispatcher as attach_gateway_dispatcher

    attach_gateway_dispatcher(app, settings)  # collection jobs; sweeps pending records


def _deploy_in_thread(db: Database, deployment_id: int) -> None:
    from workers.deploy_tasks import deploy

    try:
        deploy(db, deployment_id)
    except Exception:
        log.exception("deployment %s failed", deployment_id)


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
    if embedded:
        record = app.state.dispatch_job

        def dispatch(job_id: int) -> None:
            record(job_id)
            sup.wake()

        app.state.dispatch_job = dispatch
        app.state.dispatch_workflow = lambda workflow_id: sup.wake()


if __name__ == "__main__":
    main()
