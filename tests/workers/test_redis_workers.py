"""Real ``celery -A workers.app worker`` processes against Redis: kills, restarts, concurrency.

Jobs are real linear-distance calibrations of a 50-pose session; a test hook
(``options.test_hooks.sleep_per_iteration_s``, honoured only with
PARCAL_TEST_HOOKS=1) makes them slow enough to be killed mid-job.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest
from sqlalchemy import select

from service.jobs.models import Job, JobDispatch, JobProgress
from tests.workers.conftest import CELERY, World, celery_sender, child_pids
from workers.reconciler import record_dispatch

pytestmark = pytest.mark.slow
SLOW = {"test_hooks": {"sleep_per_iteration_s": 0.4}}


def _submit(w: World, cid: int, options: dict | None = None) -> int:
    job_id = w.create_job(cid, options)
    record_dispatch(w.db, job_id)
    celery_sender(w.env["PARCAL_BROKER_URL"])(job_id)
    return job_id


def _progress_rows(w: World, job_id: int) -> int:
    with w.db.read() as s:
        return len(list(s.scalars(select(JobProgress.id).where(JobProgress.job_id == job_id))))


def _slow_job_underway(w: World, worker: str) -> tuple[int, subprocess.Popen[bytes], int]:
    """A configuration, a Celery worker named ``worker`` and a slow job two iterations in."""
    cid = w.add_configuration()
    proc = w.start_celery(worker)
    job_id = _submit(w, cid, SLOW)
    w.wait(lambda: _progress_rows(w, job_id) >= 2, 40, "two iterations of attempt 1")
    return cid, proc, job_id


def _succeeded(w: World, job_id: int) -> Job:
    """The job once it has ended; it must have succeeded."""
    job = w.wait_status(job_id, ("succeeded", "failed"), 60)
    assert job.status == "succeeded", (job.error_json, w.logs())
    return job


def test_sigkill_worker_group_mid_job_completes_exactly_once(redis_world: World) -> None:
    w = redis_world
    cid, first, job_id = _slow_job_underway(w, "a")
    w.kill_group(first)  # main process and pool child: SIGKILL
    assert w.job(job_id).status == "running"
    assert w.versions_of_job(job_id) == 0
    w.start_celery("b")
    job = _succeeded(w, job_id)
    assert w.versions_of_job(job_id) == 1
    assert job.attempt == 2
    assert w.progress_attempts(job_id) == {1, 2}
    assert w.numbers(cid) == [1]


def test_sigkill_pool_child_mid_job_completes_exactly_once(redis_world: World) -> None:
    _pool_child_case(redis_world)


def test_sigkill_pool_child_on_postgresql(pg_redis_world: World) -> None:
    """The restarted child forks from a main process that holds PostgreSQL connections."""
    _pool_child_case(pg_redis_world)


def _pool_child_case(w: World) -> None:
    cid, main, job_id = _slow_job_underway(w, "c")
    kids = child_pids(main.pid)
    assert kids, "prefork pool child not found"
    for k in kids:
        os.kill(k, signal.SIGKILL)  # the main process survives and starts a new child
    job = _succeeded(w, job_id)
    assert main.poll() is None
    assert w.versions_of_job(job_id) == 1
    assert job.attempt == 2
    assert w.numbers(cid) == [1]


def test_sigkill_main_process_only_mid_job_completes_exactly_once(redis_world: World) -> None:
    """The orphaned pool child may finish the job or be fenced off: one version either way."""
    w = redis_world
    cid, main, job_id = _slow_job_underway(w, "m")
    os.kill(main.pid, signal.SIGKILL)
    main.wait(10)
    w.start_celery("m2")
    _succeeded(w, job_id)
    time.sleep(1.0)  # an orphan that lost its lease must not write afterwards
    assert w.versions_of_job(job_id) == 1
    assert w.numbers(cid) == [1]


def _redis_up() -> bool:
    return subprocess.run(["redis-cli", "ping"], capture_output=True).returncode == 0


@pytest.fixture
def restartable_redis() -> Iterator[None]:
    yield
    if not _redis_up():
        subprocess.run(
            "redis-server --daemonize yes --bind 127.0.0.1 --port 6379 --save '' --appendonly no",
            shell=True,
            check=False,
        )
        for _ in range(50):
            if _redis_up():
                break
            time.sleep(0.1)
    assert _redis_up(), "could not restart redis-server"


def test_redis_restart_during_job_loses_nothing(
    redis_world: World, restartable_redis: None
) -> None:
    w = redis_world
    cid = w.add_configuration()
    w.start_celery("d", concurrency=1)
    running = _submit(w, cid, SLOW)
    waiting = [_submit(w, cid) for _ in range(3)]  # sit in Redis behind the running job
    w.wait(lambda: _progress_rows(w, running) >= 2, 40, "the first job running")
    # restart Redis without persistence: every queued message is gone
    subprocess.run(["redis-cli", "shutdown", "nosave"], capture_output=True, check=False)
    time.sleep(0.5)
    assert not _redis_up()
    subprocess.run(
        "redis-server --daemonize yes --bind 127.0.0.1 --port 6379 --save '' --appendonly no",
        shell=True,
        check=True,
    )
    w.wait(_redis_up, 10, "redis back")
    for job_id in [running, *waiting]:
        job = w.wait_status(job_id, ("succeeded", "failed"), 60)
        assert job.status == "succeeded", (job_id, job.error_json, w.logs())
        assert w.versions_of_job(job_id) == 1
    assert w.numbers(cid) == [1, 2, 3, 4]


def test_lost_messages_are_resent_by_the_reconciler(redis_world: World) -> None:
    """Messages gone from Redis (restart without persistence, flush) before any worker ran."""
    import redis

    w = redis_world
    cid = w.add_configuration()
    ids = [_submit(w, cid) for _ in range(3)]
    r = redis.Redis.from_url(w.env["PARCAL_BROKER_URL"])
    assert r.llen("parcal") == 3
    r.flushdb()  # the broker forgot every message; the database did not
    r.close()
    w.start_celery("lost")
    for job_id in ids:
        job = w.wait_status(job_id, ("succeeded", "failed"), 60)
        assert job.status == "succeeded", (job.error_json, w.logs())
        assert w.versions_of_job(job_id) == 1
    with w.db.read() as s:
        counts = [s.get(JobDispatch, j).dispatch_count for j in ids]  # type: ignore[union-attr]
    assert min(counts) >= 2  # each was sent again by a reconciler
    assert w.numbers(cid) == [1, 2, 3]


def test_duplicate_delivery_makes_one_version(redis_world: World) -> None:
    w = redis_world
    cid = w.add_configuration()
    # through the CLI: `parcal worker` runs `celery -A workers.app worker` when a broker is set
    w.start([str(Path(sys.executable).parent / "parcal"), "worker", "--concurrency", "2"])
    job_id = w.create_job(cid)
    send = celery_sender(w.env["PARCAL_BROKER_URL"])
    for _ in range(4):
        send(job_id)
    job = w.wait_status(job_id, ("succeeded", "failed"), 40)
    assert job.status == "succeeded", (job.error_json, w.logs())
    time.sleep(1.0)  # let the duplicates be consumed
    assert w.versions_of_job(job_id) == 1
    assert job.attempt == 1


def test_bad_data_fails_at_once_with_reason_and_no_version(redis_world: World) -> None:
    w = redis_world
    cid = w.add_configuration()
    w.start_celery("f")
    job_id = _submit(w, cid, {"no_such_option": 1})
    job = w.wait_status(job_id, ("succeeded", "failed"), 40)
    assert job.status == "failed"
    assert job.attempt == 1  # no retry for bad data
    assert job.error_json is not None and "no_such_option" in job.error_json
    assert "Traceback" not in job.error_json
    assert w.versions_of_job(job_id) == 0 and w.numbers(cid) == []


def test_fifty_concurrent_jobs_on_postgresql_gapless_numbers(pg_redis_world: World) -> None:
    w = pg_redis_world
    cids = [w.add_configuration(seed=1), w.add_configuration(seed=2)]
    w.start_celery("g", concurrency=2)
    w.start_celery("h", concurrency=2)
    send = celery_sender(w.env["PARCAL_BROKER_URL"])

    def submit(k: int) -> int:
        job_id = w.create_job(cids[k % 2])
        record_dispatch(w.db, job_id)
        send(job_id)
        return job_id

    with ThreadPoolExecutor(10) as ex:
        ids = list(ex.map(submit, range(50)))
    for job_id in ids:
        job = w.wait_status(job_id, ("succeeded", "failed"), 120)
        assert job.status == "succeeded", (job.error_json, w.logs())
        assert w.versions_of_job(job_id) == 1
    for cid in cids:
        assert w.numbers(cid) == list(range(1, 26))
    # a job failing inside its version transaction leaves no version and no used number
    bad = _submit(w, cids[0], {"test_hooks": {"fail_after_version_write": True}})
    job = w.wait_status(bad, ("succeeded", "failed"), 60)
    assert job.status == "failed" and w.versions_of_job(bad) == 0
    good = _submit(w, cids[0])
    assert w.wait_status(good, ("succeeded", "failed"), 60).status == "succeeded"
    assert w.numbers(cids[0]) == list(range(1, 27))


def test_two_beats_and_a_worker_run_a_due_schedule_once(redis_world: World) -> None:

    from service.schedules.models import ScheduleRun
    from service.versions.models import Alias

    w = redis_world
    cid = w.add_configuration()
    sid = w.add_schedule(cid)
    fast = {"PARCAL_SCHEDULE_INTERVAL_SECONDS": "0.3"}
    w.start([str(Path(sys.executable).parent / "parcal"), "beat"], fast)  # the CLI
    w.start(
        [*CELERY, "beat", "--loglevel", "INFO", "--schedule", str(w.settings.data_dir / "beat-2")],
        fast,
    )
    w.start_celery("sched", concurrency=2)

    def runs() -> list[ScheduleRun]:
        with w.db.read() as s:
            return list(s.scalars(select(ScheduleRun).where(ScheduleRun.schedule_id == sid)))

    w.wait(lambda: any(r.job_id for r in runs()), 180, "the schedule's job")
    job_id = runs()[0].job_id
    assert job_id is not None
    job = w.wait_status(job_id, ("succeeded", "failed"), 180)
    assert job.status == "succeeded", (job.error_json, w.logs())
    time.sleep(2.0)  # both beats keep scanning: nothing more is due
    assert w.procs[0].poll() is None and w.procs[1].poll() is None, w.logs()  # both beats up
    assert len(runs()) == 1 and w.versions_of_job(job_id) == 1
    with w.db.read() as s:
        a = s.scalar(select(Alias).where(Alias.configuration_id == cid, Alias.name == "approved"))
        assert a is not None and a.version_id == job.result_version_id
