"""Fixtures for the worker tests: real databases, real worker processes, a dedicated Redis db.

Every test gets a fresh SQLite file (or PostgreSQL database) created by the
Alembic migrations, a robot with the thesis model, and a 50-pose
self-calibration session simulated on the Table 6.1 true robot. Worker
processes are started as real subprocesses (``celery -A workers.app worker``
or ``python -m workers.embedded``) in their own process group, and killed by
their group id at the end.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import json
import os
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import func, select

from service.db import Database, upgrade
from service.jobs.models import Job, JobProgress
from service.settings import Settings
from service.versions.models import ModelVersion
from tests.conftest import REDIS_URL, require_server, scratch_postgres

ROOT = Path(__file__).resolve().parents[2]
ADMIN = "pcl_workers-test-admin-token-0123456789abc"
REDIS_DB = int(os.environ.get("PARCAL_TEST_WORKERS_REDIS_DB", "11"))
#: ``celery -A workers.app`` run by this interpreter (then ``worker ...`` or ``beat ...``).
CELERY = [sys.executable, "-m", "celery", "-A", "workers.app"]

#: Short leases and reconciler periods so that recovery takes seconds, not minutes.
FAST_ENV = {
    "PARCAL_LEASE_SECONDS": "2",
    "PARCAL_RECONCILE_INTERVAL_SECONDS": "0.5",
    "PARCAL_REQUEUE_AFTER_SECONDS": "2",
    "PARCAL_RETRY_BACKOFF_SECONDS": "0.2",
    "PARCAL_POLL_INTERVAL_SECONDS": "0.05",
    "PARCAL_TEST_HOOKS": "1",
    "PARCAL_LOG_LEVEL": "WARNING",
}


def session_document(n_poses: int = 50, seed: int = 1) -> dict[str, Any]:
    """A simulated self-calibration session of the Table 6.1 true robot (parcal.session/1)."""
    from calibration.simulation import make_true_robot, simulate_session, thesis_true_errors
    from kinematics.examples import thesis_robot

    nominal = thesis_robot()
    true = make_true_robot(nominal, thesis_true_errors())
    doc = simulate_session(true, n_poses, seed=seed).to_dict(nominal)
    doc["robot"] = nominal.name
    return doc


@dataclass
class World:
    """A database with one or more calibratable configurations."""

    settings: Settings
    db: Database
    env: dict[str, str]
    configs: list[int] = field(default_factory=list)
    sessions: dict[int, int] = field(default_factory=dict)
    procs: list[subprocess.Popen[bytes]] = field(default_factory=list)

    # ---------------------------------------------------------------- data
    def add_configuration(self, n_poses: int = 50, seed: int = 1) -> int:
        from fastapi.testclient import TestClient

        from kinematics.examples import thesis_robot_document
        from service.app import create_app

        app = create_app(self.settings, database=self.db)
        h = {"Authorization": f"Bearer {ADMIN}"}
        with TestClient(app) as c:
            r = c.post(
                "/robots",
                json={"name": f"r-{uuid.uuid4().hex[:8]}", "robot": thesis_robot_document()},
                headers=h,
            )
            assert r.status_code == 201, r.text
            cid = int(r.json()["configuration"]["id"])
            r = c.post(
                f"/configurations/{cid}/sessions",
                json=session_document(n_poses, seed),
                headers=h,
            )
            assert r.status_code == 201, r.text
        self.configs.append(cid)
        self.sessions[cid] = int(r.json()["id"])
        return cid

    def create_job(
        self, cid: int, options: dict[str, Any] | None = None, method: str = "linear-distance"
    ) -> int:
        with self.db.transaction() as s:
            job = Job(
                configuration_id=cid,
                method=method,
                options_json=json.dumps(options or {}),
                session_ids_json=json.dumps([self.sessions[cid]]),
                validation_session_ids_json="[]",
                status="queued",
            )
            s.add(job)
            s.flush()
            return int(job.id)

    def add_schedule(
        self,
        cid: int,
        *,
        source: str = "latest-session",
        policy: str = "auto-approve",
        options: dict[str, Any] | None = None,
        due: dt.datetime | None = None,
    ) -> int:
        """An enabled hourly linear-distance schedule of ``cid``, due at ``due`` (default: now)."""
        from service.schedules.models import Schedule

        with self.db.transaction() as s:
            sch = Schedule(
                configuration_id=cid,
                interval_seconds=3600.0,
                method="linear-distance",
                options_json=json.dumps(options or {}),
                source=source,
                policy=policy,
                enabled=True,
                next_run_at=due or dt.datetime.now(dt.UTC),
            )
            s.add(sch)
            s.flush()
            return int(sch.id)

    def job(self, job_id: int) -> Job:
        with self.db.read() as s:
            j = s.get(Job, job_id)
            assert j is not None
            return j

    def versions_of_job(self, job_id: int) -> int:
        with self.db.read() as s:
            return int(s.scalar(select(func.count()).where(ModelVersion.job_id == job_id)) or 0)

    def numbers(self, cid: int) -> list[int]:
        with self.db.read() as s:
            return sorted(
                s.scalars(select(ModelVersion.number).where(ModelVersion.configuration_id == cid))
            )

    def progress_attempts(self, job_id: int) -> set[int]:
        with self.db.read() as s:
            return set(s.scalars(select(JobProgress.attempt).where(JobProgress.job_id == job_id)))

    def wait(self, pred: Callable[[], bool], timeout: float, what: str) -> None:
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            if pred():
                return
            for p in self.procs:
                assert p.poll() is None or p.returncode in (-9, 0, -15), f"worker died: {p.args!r}"
            time.sleep(0.05)
        raise AssertionError(f"timed out after {timeout} s waiting for {what}")

    def wait_status(self, job_id: int, statuses: tuple[str, ...], timeout: float = 30.0) -> Job:
        self.wait(lambda: self.job(job_id).status in statuses, timeout, f"job {job_id} {statuses}")
        return self.job(job_id)

    # ------------------------------------------------------------ processes
    def start(
        self, cmd: list[str], extra_env: dict[str, str] | None = None
    ) -> subprocess.Popen[bytes]:
        log = open(self.settings.data_dir / f"proc-{len(self.procs)}.log", "wb")  # noqa: SIM115
        p = subprocess.Popen(
            cmd,
            cwd=ROOT,
            env={**self.env, **(extra_env or {})},
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,  # its own process group: SIGKILL reaches the pool children
        )
        self.procs.append(p)
        return p

    def start_celery(self, name: str, concurrency: int = 1) -> subprocess.Popen[bytes]:
        pool = ["--concurrency", str(concurrency), "--pool", "prefork", "--loglevel", "INFO"]
        quiet = ["--without-gossip", "--without-mingle", "--without-heartbeat"]
        return self.start(
            [*CELERY, "worker", *pool, "-n", f"{name}-{uuid.uuid4().hex[:6]}@%h", *quiet]
        )

    def start_embedded(self) -> subprocess.Popen[bytes]:
        return self.start([sys.executable, "-m", "workers.embedded"])

    def kill_group(self, p: subprocess.Popen[bytes]) -> None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(p.pid, signal.SIGKILL)
        p.wait(10)

    def stop_all(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGTERM)
                except ProcessLookupError:
                    continue
        for p in self.procs:
            try:
                p.wait(3)
            except subprocess.TimeoutExpired:
                self.kill_group(p)

    def logs(self) -> str:
        out = []
        for k in range(len(self.procs)):
            f = self.settings.data_dir / f"proc-{k}.log"
            if f.exists():
                out.append(f"--- proc {k}\n" + f.read_text(errors="replace")[-3000:])
        return "\n".join(out)


def live_processes() -> Iterator[tuple[int, int, int]]:
    """(pid, parent pid, process group) of every live (non-zombie) process, from /proc."""
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            stat = Path(f"/proc/{d}/stat").read_text()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2 :].split()
        if fields[0] != "Z":
            yield int(d), int(fields[1]), int(fields[2])


def child_pids(pid: int) -> list[int]:
    """The children of process ``pid`` (as ``ps --ppid`` lists them)."""
    out = subprocess.run(["ps", "-o", "pid=", "--ppid", str(pid)], capture_output=True, text=True)
    return [int(x) for x in out.stdout.split()]


def _world(settings: Settings, broker: str | None) -> World:
    upgrade(settings)
    db = Database(settings)
    env = {k: v for k, v in os.environ.items() if not k.startswith("PARCAL_")}
    env.update(FAST_ENV)
    env["PARCAL_DATA_DIR"] = str(settings.data_dir)
    if settings.database_url:
        env["PARCAL_DATABASE_URL"] = settings.database_url
    if broker:
        env["PARCAL_BROKER_URL"] = broker
    env["PYTHONPATH"] = str(ROOT)
    return World(settings=settings, db=db, env=env)


def redis_broker() -> str:
    from urllib.parse import urlsplit

    where = urlsplit(REDIS_URL)  # PARCAL_TEST_REDIS_URL may name another server
    require_server("Redis", where.hostname or "127.0.0.1", where.port or 6379)
    import redis

    url = REDIS_URL.rsplit("/", 1)[0] + f"/{REDIS_DB}"
    r = redis.Redis.from_url(url)
    r.flushdb()  # only the dedicated test db
    r.close()
    return url


@contextlib.contextmanager
def _running(
    tmp_path: Path, broker: str | None, database_url: str | None = None
) -> Iterator[World]:
    """A world on a fresh database in ``tmp_path`` (SQLite unless ``database_url``); its
    processes are stopped afterwards."""
    database: dict[str, Any] = {} if database_url is None else {"database_url": database_url}
    settings = Settings(data_dir=tmp_path, bootstrap_token=ADMIN, log_level="WARNING", **database)
    w = _world(settings, broker)
    try:
        yield w
    finally:
        w.stop_all()
        w.db.dispose()


@pytest.fixture
def sqlite_world(tmp_path: Path) -> Iterator[World]:
    with _running(tmp_path, None) as w:
        yield w


@pytest.fixture
def redis_world(tmp_path: Path) -> Iterator[World]:
    with _running(tmp_path, redis_broker()) as w:
        yield w


@pytest.fixture
def pg_redis_world(tmp_path: Path) -> Iterator[World]:
    with scratch_postgres("parcal_wtest") as url, _running(tmp_path, redis_broker(), url) as w:
        yield w


def celery_sender(broker: str) -> Callable[[int], None]:
    """Send job ids the way the API does (a client-only Celery app on ``broker``)."""
    from celery import Celery

    client = Celery("parcal-test-client", broker=broker)
    client.conf.task_default_queue = "parcal"

    def send(job_id: int) -> None:
        client.send_task("parcal.run_job", args=[job_id], queue="parcal")

    return send
