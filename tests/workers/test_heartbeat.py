"""The lease heartbeat with real worker processes: long first steps, stolen leases.

A test hook (``options.test_hooks.block_before_calibrate_s``, honoured only with
PARCAL_TEST_HOOKS=1) makes the computation spend a while before its first
iteration, like the nonlinear model's SVD on thousands of poses. Leases are
short (1 s) and heartbeats shorter (0.2 s), so nothing here waits long.
"""

from __future__ import annotations

import datetime as dt
import sys
import time

import pytest
from sqlalchemy import update

from service.jobs.models import Job
from tests.workers.conftest import World, celery_sender, child_pids
from workers.reconciler import record_dispatch

pytestmark = pytest.mark.slow
SHORT = {"PARCAL_LEASE_SECONDS": "1", "PARCAL_HEARTBEAT_SECONDS": "0.2"}


def test_two_embedded_workers_first_step_longer_than_lease_runs_once(sqlite_world: World) -> None:
    w = sqlite_world
    cid = w.add_configuration()
    for _ in range(2):
        w.start([sys.executable, "-m", "workers.embedded"], SHORT)
    job_id = w.create_job(cid, {"test_hooks": {"block_before_calibrate_s": 5.0}})
    job = w.wait_status(job_id, ("succeeded", "failed"), 90)
    assert job.status == "succeeded", (job.error_json, w.logs())
    assert job.attempt == 1  # never re-queued, never taken over
    assert w.versions_of_job(job_id) == 1 and w.progress_attempts(job_id) == {1}
    assert "lease lost" not in w.logs()


def test_celery_worker_first_step_longer_than_lease_runs_once(redis_world: World) -> None:
    w = redis_world
    cid = w.add_configuration()
    w.env.update(SHORT)
    w.start_celery("hb-a")
    w.start_celery("hb-b")
    job_id = w.create_job(cid, {"test_hooks": {"block_before_calibrate_s": 5.0}})
    record_dispatch(w.db, job_id)
    celery_sender(w.env["PARCAL_BROKER_URL"])(job_id)
    job = w.wait_status(job_id, ("succeeded", "failed"), 120)
    assert job.status == "succeeded", (job.error_json, w.logs())
    assert job.attempt == 1 and w.versions_of_job(job_id) == 1
    assert "lease lost" not in w.logs()


def test_embedded_worker_with_a_stolen_lease_stops_its_computation(sqlite_world: World) -> None:
    w = sqlite_world
    cid = w.add_configuration()
    worker = w.start([sys.executable, "-m", "workers.embedded"], SHORT)
    job_id = w.create_job(cid, {"test_hooks": {"block_before_calibrate_s": 600.0}})
    w.wait(lambda: w.job(job_id).status == "running", 60, "running")
    w.wait(lambda: bool(child_pids(worker.pid)), 30, "the computation process")
    (compute,) = child_pids(worker.pid)
    time.sleep(1.0)  # several heartbeats: the job is still ours
    assert w.job(job_id).status == "running" and w.job(job_id).attempt == 1
    far = dt.datetime.now(dt.UTC) + dt.timedelta(hours=1)
    with w.db.transaction() as s:  # another worker took it over
        s.execute(
            update(Job)
            .where(Job.id == job_id)
            .values(lease_owner="thief", attempt=2, lease_expires_at=far)
        )
    t0 = time.monotonic()
    w.wait(lambda: compute not in child_pids(worker.pid), 30, "the computation stopped")
    assert time.monotonic() - t0 < 10  # ~ a heartbeat (0.2 s); generous for a loaded host
    assert worker.poll() is None  # the worker itself goes on
    assert w.versions_of_job(job_id) == 0 and w.job(job_id).lease_owner == "thief"
    nxt = w.create_job(cid)  # and takes the next job
    assert w.wait_status(nxt, ("succeeded", "failed"), 60).status == "succeeded", w.logs()
