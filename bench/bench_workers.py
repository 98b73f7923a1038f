"""Worker benchmark: submit-to-result latency and throughput of calibration jobs.

A job is a linear-distance self-calibration (calibration.linear, section 5.4)
of the section 6.1 robot on a 50-pose simulated session. "Submit" is what the
API does after validation (INSERT the job, record the dispatch, send the id to
the broker); "result" is the moment the job row reads ``succeeded`` (polled
every 2 ms). Real worker processes:

* ``redis``     - ``celery -A workers.app worker`` on Redis (production), SQLite or PostgreSQL;
* ``embedded``  - ``python -m workers.embedded --wake-stdin``, the database-polling
  default as ``parcal serve`` runs it (woken through a pipe for every new job);
* ``celery-sqla`` / ``celery-fs`` - Celery on kombu's SQLAlchemy / filesystem
  transports (the embedded candidates that were not chosen).

The plain implementation (ratio column) is the same job run in the benchmark
process: :func:`service.jobs.runner.execute` (the one job runner, called
directly), and the bare :func:`calibration.api.calibrate` call for reference.
``--loss-check`` also SIGKILLs each worker mid-job with the reconciler
switched off and reports whether the broker alone redelivers the job.

Run: ``.venv/bin/python bench/bench_workers.py [--jobs 30] [--throughput-jobs 40]
[--postgres] [--loss-check]``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.common import CELERY_QUIET, CELERY_WORKER  # noqa: E402 (the root is on sys.path now)

REDIS = "redis://127.0.0.1:6379/12"
PG = "postgresql+psycopg://postgres@127.0.0.1:5432/test"


def _session_doc() -> dict[str, Any]:
    from calibration.simulation import make_true_robot, simulate_session, thesis_true_errors
    from kinematics.examples import thesis_robot

    nominal = thesis_robot()
    doc = simulate_session(make_true_robot(nominal, thesis_true_errors()), 50, seed=1).to_dict(
        nominal
    )
    doc["robot"] = nominal.name
    return doc


class Setup:
    """A fresh database with one configuration and its 50-pose session."""

    def __init__(self, database_url: str | None) -> None:
        from fastapi.testclient import TestClient

        from kinematics.examples import thesis_robot_document
        from service.app import create_app
        from service.db import Database, upgrade
        from service.settings import Settings

        self.dir = Path(tempfile.mkdtemp(prefix="parcal-bench-workers-"))
        self.pg_name: str | None = None
        if database_url:
            from sqlalchemy import create_engine, text

            self.pg_name = f"parcal_bench_{uuid.uuid4().hex[:8]}"
            eng = create_engine(database_url, isolation_level="AUTOCOMMIT")
            with eng.connect() as c:
                c.execute(text(f'CREATE DATABASE "{self.pg_name}"'))
            eng.dispose()
            database_url = database_url.rsplit("/", 1)[0] + f"/{self.pg_name}"
        token = "pcl_bench-workers-token-0123456789abcdef"
        self.settings = Settings(
            data_dir=self.dir, database_url=database_url, bootstrap_token=token, log_level="ERROR"
        )
        upgrade(self.settings)
        self.db = Database(self.settings)
        app = create_app(self.settings, database=self.db)
        h = {"Authorization": f"Bearer {token}"}
        with TestClient(app) as c:
            r = c.post(
                "/robots", json={"name": "bench", "robot": thesis_robot_document()}, headers=h
            )
            self.cid = int(r.json()["configuration"]["id"])
            r = c.post(f"/configurations/{self.cid}/sessions", json=_session_doc(), headers=h)
            self.sid = int(r.json()["id"])

    def env(self, broker: str | None, **extra: str) -> dict[str, str]:
        env = {k: v for k, v in os.environ.items() if not k.startswith("PARCAL_")}
        env.update(
            PARCAL_DATA_DIR=str(self.dir),
            PARCAL_LOG_LEVEL="ERROR",
            PYTHONPATH=str(ROOT),
            PARCAL_POLL_INTERVAL_SECONDS="0.02",
            PARCAL_TEST_HOOKS="1",
        )
        if self.settings.database_url:
            env["PARCAL_DATABASE_URL"] = self.settings.database_url
        if broker:
            env["PARCAL_BROKER_URL"] = broker
        env.update(extra)
        return env

    def create_job(self, options: dict[str, Any] | None = None) -> int:
        from service.jobs.models import Job

        with self.db.transaction() as s:
            j = Job(
                configuration_id=self.cid,
                method="linear-distance",
                options_json=json.dumps(options or {}),
                session_ids_json=json.dumps([self.sid]),
                status="queued",
            )
            s.add(j)
            s.flush()
            return int(j.id)

    def status(self, job_id: int) -> str:
        from sqlalchemy import select

        from service.jobs.models import Job

        with self.db.read() as s:
            return str(s.scalar(select(Job.status).where(Job.id == job_id)))

    def close(self) -> None:
        self.db.dispose()
        if self.pg_name:
            from sqlalchemy import create_engine, text

            eng = create_engine(PG, isolation_level="AUTOCOMMIT")
            with eng.connect() as c:
                c.execute(text(f'DROP DATABASE IF EXISTS "{self.pg_name}" WITH (FORCE)'))
            eng.dispose()
        shutil.rmtree(self.dir, ignore_errors=True)


def start_workers(kind: str, st: Setup, n: int, **extra: str) -> list[subprocess.Popen[bytes]]:
    broker = {
        "redis": REDIS,
        "embedded": None,
        "celery-sqla": f"sqla+sqlite:///{st.dir / 'broker.db'}",
        "celery-fs": "filesystem://",
    }[kind]
    procs = []
    for k in range(n):
        if kind == "embedded":  # as `parcal serve` runs it: woken through stdin per job
            cmd = [sys.executable, "-m", "workers.embedded", "--wake-stdin"]
        else:
            node = f"bench{k}-{uuid.uuid4().hex[:4]}@%h"
            cmd = [*CELERY_WORKER, "-c", "1", "--loglevel", "ERROR", "-n", node, *CELERY_QUIET]
        procs.append(
            subprocess.Popen(
                cmd,
                cwd=ROOT,
                env=st.env(broker, **extra),
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
                stdin=subprocess.PIPE if kind == "embedded" else subprocess.DEVNULL,
                start_new_session=True,
            )
        )
    if kind == "embedded":
        for p in procs:
            assert p.stdin is not None
            os.set_blocking(p.stdin.fileno(), False)
        WAKE[:] = procs
    return procs


WAKE: list[subprocess.Popen[bytes]] = []


def _wake() -> None:
    for p in WAKE:
        if p.stdin is not None and p.poll() is None:
            with contextlib.suppress(OSError):
                os.write(p.stdin.fileno(), b"j")


def sender(kind: str, st: Setup) -> Callable[[int], None]:
    from workers.reconciler import record_dispatch

    if kind == "embedded":

        def record_and_wake(job_id: int) -> None:
            record_dispatch(st.db, job_id)
            _wake()

        return record_and_wake
    from celery import Celery

    broker = {
        "redis": REDIS,
        "celery-sqla": f"sqla+sqlite:///{st.dir / 'broker.db'}",
        "celery-fs": "filesystem://",
    }[kind]
    client = Celery("bench-client", broker=broker)
    if kind == "celery-fs":
        folder = st.dir / "broker"
        folder.mkdir(exist_ok=True)
        client.conf.broker_transport_options = {
            "data_folder_in": str(folder),
            "data_folder_out": str(folder),
        }

    def send(job_id: int) -> None:
        record_dispatch(st.db, job_id)
        client.send_task("parcal.run_job", args=[job_id], queue="parcal")

    return send


def wait_done(st: Setup, ids: list[int], timeout: float = 300.0) -> None:
    t_end = time.monotonic() + timeout
    pending = set(ids)
    while pending and time.monotonic() < t_end:
        pending = {j for j in pending if st.status(j) not in ("succeeded", "failed")}
        if pending:
            time.sleep(0.002)
    if pending:
        raise RuntimeError(f"{len(pending)} jobs did not finish")
    bad = [j for j in ids if st.status(j) != "succeeded"]
    if bad:
        raise RuntimeError(f"jobs failed: {bad}")


def stop(procs: list[subprocess.Popen[bytes]]) -> None:
    for p in procs:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(p.pid, signal.SIGKILL)
        p.wait(10)


def measure(kind: str, st: Setup, n_jobs: int, n_tp: int) -> dict[str, float]:
    send = sender(kind, st)

    def run(n: int, timeout: float) -> float:
        """Seconds until ``n`` new jobs, sent at once, have finished."""
        t0 = time.perf_counter()
        ids = [st.create_job() for _ in range(n)]
        for j in ids:
            send(j)
        wait_done(st, ids, timeout)
        return time.perf_counter() - t0

    procs = start_workers(kind, st, 1)
    try:
        run(3, 120)  # warm-up
        lat = [run(1, 60) for _ in range(n_jobs)]
    finally:
        stop(procs)
    procs = start_workers(kind, st, 2)
    try:
        run(4, 120)  # warm-up
        tp = n_tp / run(n_tp, 600)
    finally:
        stop(procs)
    q = statistics.quantiles(lat, n=20)
    return {"p50": statistics.median(lat), "p95": q[18], "throughput": tp}


def loss_check(kind: str, st: Setup) -> str:
    """SIGKILL a worker mid-job with the reconciler off; does the broker alone redeliver?"""
    send = sender(kind, st)
    off = {"PARCAL_RECONCILE_INTERVAL_SECONDS": "100000", "PARCAL_LEASE_SECONDS": "1"}
    procs = start_workers(kind, st, 1, **off)
    try:
        j = st.create_job({"test_hooks": {"sleep_per_iteration_s": 0.5}})
        send(j)
        t_end = time.monotonic() + 60
        while st.status(j) != "running" and time.monotonic() < t_end:
            time.sleep(0.05)
        time.sleep(1.0)
        stop(procs)
        procs = start_workers(kind, st, 1, **off)
        t_end = time.monotonic() + 30
        while st.status(j) != "succeeded" and time.monotonic() < t_end:
            time.sleep(0.1)
        return "redelivered" if st.status(j) == "succeeded" else "LOST (needs the reconciler)"
    finally:
        stop(procs)


def plain(st: Setup, n: int) -> dict[str, float]:
    import numpy as np

    from calibration.api import calibrate
    from calibration.session import Session
    from kinematics.examples import thesis_robot
    from service.jobs.runner import execute

    r = thesis_robot()
    sess = Session.from_dict(_session_doc(), r)
    calibrate(r, [sess], "linear-distance")
    cal = []
    for _ in range(n):
        t0 = time.perf_counter()
        calibrate(r, [sess], "linear-distance")
        cal.append(time.perf_counter() - t0)
    run = []
    for _ in range(n):
        j = st.create_job()
        t0 = time.perf_counter()
        execute(st.db, j, "bench")
        run.append(time.perf_counter() - t0)
    return {"calibrate": float(np.median(cal)), "execute": float(np.median(run))}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--jobs", type=int, default=30)
    ap.add_argument("--throughput-jobs", type=int, default=40)
    ap.add_argument("--postgres", action="store_true", help="also Redis + PostgreSQL")
    ap.add_argument("--loss-check", action="store_true")
    ap.add_argument("--kinds", default="redis,embedded,celery-sqla,celery-fs")
    args = ap.parse_args()
    import redis

    redis.Redis.from_url(REDIS).flushdb()
    rows = []
    base = Setup(None)
    try:
        ref = plain(base, 10)
    finally:
        base.close()
    configs: list[tuple[str, str | None]] = [(k, None) for k in args.kinds.split(",")]
    if args.postgres:
        configs.insert(1, ("redis", PG))
    losses: dict[str, str] = {}
    for kind, db_url in configs:
        st = Setup(db_url)
        print(f"... {kind} on {'PostgreSQL' if db_url else 'SQLite'}", file=sys.stderr, flush=True)
        try:
            m = measure(kind, st, args.jobs, args.throughput_jobs)
            if args.loss_check and db_url is None:
                losses[kind] = loss_check(kind, st)
        finally:
            st.close()
        rows.append((kind, "PostgreSQL" if db_url else "SQLite", m))
    print(f"load average: {os.getloadavg()[0]:.2f} (2 cores)")
    print(
        f"plain: calibrate() {ref['calibrate'] * 1e3:.1f} ms, "
        f"execute() in-process {ref['execute'] * 1e3:.1f} ms (median of 10)"
    )
    print(
        f"{'worker':<12} {'database':<11} {'p50 ms':>8} {'p95 ms':>8} "
        f"{'p50/execute':>12} {'2 workers jobs/s':>17}"
    )
    for kind, dbn, m in rows:
        print(
            f"{kind:<12} {dbn:<11} {m['p50'] * 1e3:8.1f} {m['p95'] * 1e3:8.1f} "
            f"{m['p50'] / ref['execute']:12.2f} {m['throughput']:17.2f}"
        )
    for kind, res in losses.items():
        print(f"SIGKILL mid-job, reconciler off, {kind}: {res}")


if __name__ == "__main__":
    main()
