"""The executor, reconciler, acceptance rules, drift, scheduler and event stream, in-process.

These call :func:`service.jobs.runner.execute` directly on a real SQLite
database (the real-process tests are in test_redis_workers / test_embedded).
"""

from __future__ import annotations

import datetime as dt
import json
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select, update

from service.jobs.models import Job, JobDispatch
from service.jobs.runner import claim, execute
from service.schedules.models import AcceptanceRule, DriftFlag, Schedule, ScheduleRun
from service.versions.models import Alias
from tests.workers.conftest import ADMIN, World, live_processes
from workers.reconciler import reconcile
from workers.settings import WorkerSettings

CFG = WorkerSettings(
    lease_seconds=2.0, retry_backoff_seconds=0.0, requeue_after_seconds=1.0, test_hooks=True
)


Configured = tuple[World, int]


@pytest.fixture
def configured(sqlite_world: World) -> Configured:
    """The world and a calibratable configuration in it."""
    return sqlite_world, sqlite_world.add_configuration()


@contextmanager
def _api(w: World) -> Iterator[tuple[TestClient, dict[str, str]]]:
    """The API on the world's database, and the admin's headers."""
    from service.app import create_app

    with TestClient(create_app(w.settings, database=w.db)) as c:
        yield c, {"Authorization": f"Bearer {ADMIN}"}


def _failure(w: World, job_id: int, cfg: WorkerSettings) -> dict[str, Any]:
    """Execute the job, which must fail; its error (problem details)."""
    assert execute(w.db, job_id, "w", cfg) == "failed"
    return dict(json.loads(w.job(job_id).error_json or "{}"))


def _execute_in_thread(
    w: World, job_id: int, owner: str, cfg: WorkerSettings
) -> tuple[threading.Thread, list[str]]:
    """``execute`` the job as worker ``owner`` in a started thread; its outcome goes to the list."""
    out: list[str] = []
    t = threading.Thread(target=lambda: out.append(execute(w.db, job_id, owner, cfg)))
    t.start()
    return t, out


def _set_job(w: World, job_id: int, **values: Any) -> None:
    """Change the job's row as another worker (or the API) would."""
    with w.db.transaction() as s:
        s.execute(update(Job).where(Job.id == job_id).values(**values))


def test_claim_is_exclusive_and_duplicates_do_nothing(configured: Configured) -> None:
    w, cid = configured
    job_id = w.create_job(cid)
    wins: list[Any] = []
    barrier = threading.Barrier(4)

    def go(k: int) -> None:
        barrier.wait()
        wins.append(claim(w.db, job_id, f"w{k}", CFG))

    ts = [threading.Thread(target=go, args=(k,)) for k in range(4)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    assert sum(c is not None for c in wins) == 1
    assert w.job(job_id).attempt == 1 and w.job(job_id).status == "running"
    assert execute(w.db, job_id, "late", CFG) == "skipped"  # owned, lease alive


def test_success_writes_one_version_with_lineage_and_metrics(configured: Configured) -> None:
    w, cid = configured
    job_id = w.create_job(cid)
    assert execute(w.db, job_id, "w", CFG) == "succeeded"
    assert execute(w.db, job_id, "w2", CFG) == "skipped"  # a second delivery
    from service.versions.models import ModelVersion

    with w.db.read() as s:
        v = s.scalar(select(ModelVersion).where(ModelVersion.job_id == job_id))
        assert v is not None and v.number == 1
        assert json.loads(v.session_ids_json) == [w.sessions[cid]]
        m = json.loads(v.metrics_json)
        before = m["calibration"]["before"]["mean_leg_end_distance_error_mm"]
        after = m["calibration"]["after"]["mean_leg_end_distance_error_mm"]
        assert after < 0.01 * before  # the preset errors are identified
    assert w.progress_attempts(job_id) == {1}


def test_lease_taken_over_means_no_write(configured: Configured) -> None:
    w, cid = configured
    job_id = w.create_job(cid, {"test_hooks": {"sleep_per_iteration_s": 0.3}})
    t, out = _execute_in_thread(w, job_id, "old", CFG)
    w.wait(lambda: w.job(job_id).status == "running", 60, "running")
    # another worker's reconciler decided the lease expired and a new owner took it
    _set_job(w, job_id, lease_owner="new", attempt=2)
    t.join(120)
    assert out == ["lost"]
    assert w.versions_of_job(job_id) == 0 and w.job(job_id).lease_owner == "new"


def test_cancel_stops_at_next_iteration(configured: Configured) -> None:
    w, cid = configured
    job_id = w.create_job(cid, {"test_hooks": {"sleep_per_iteration_s": 0.3}})
    t, out = _execute_in_thread(w, job_id, "w", CFG)
    w.wait(lambda: len(w.progress_attempts(job_id)) > 0, 60, "first iteration")
    _set_job(w, job_id, cancel_requested=True)
    t.join(120)
    assert out == ["cancelled"] and w.job(job_id).status == "cancelled"
    assert w.versions_of_job(job_id) == 0


def test_transient_failure_retries_with_backoff_then_succeeds(configured: Configured) -> None:
    w, cid = configured
    job_id = w.create_job(cid, {"test_hooks": {"transient_failures": 1}})
    slow = WorkerSettings(retry_backoff_seconds=30.0, test_hooks=True)
    assert execute(w.db, job_id, "w", slow) == "retry"
    assert w.job(job_id).status == "queued"
    assert execute(w.db, job_id, "w", slow) == "skipped"  # backing off
    with w.db.transaction() as s:
        d = s.get(JobDispatch, job_id)
        assert d is not None and d.not_before is not None and d.last_error
        d.not_before = d.not_before - dt.timedelta(seconds=31)
    assert execute(w.db, job_id, "w", slow) == "succeeded"
    assert w.job(job_id).attempt == 2 and w.versions_of_job(job_id) == 1


def test_transient_failures_exhaust_attempts(configured: Configured) -> None:
    w, cid = configured
    job_id = w.create_job(cid, {"test_hooks": {"transient_failures": 9}})
    outs = [execute(w.db, job_id, "w", CFG) for _ in range(3)]
    assert outs == ["retry", "retry", "failed"]
    err = json.loads(w.job(job_id).error_json or "{}")
    assert "3 attempts" in err["detail"] and "simulated outage" in err["detail"]


def test_reconciler_requeues_expired_lease_and_gives_up_after_max(configured: Configured) -> None:
    w, cid = configured
    job_id = w.create_job(cid)
    past = dt.datetime.now(dt.UTC) - dt.timedelta(seconds=5)
    sent: list[int] = []
    for attempt in (1, 2):
        _set_job(
            w, job_id, status="running", attempt=attempt, lease_owner="dead", lease_expires_at=past
        )
        r = reconcile(w.db, CFG, sent.append)
        assert r["requeued"] == 1 and w.job(job_id).status == "queued"
        assert job_id in r["sent"]
    with w.db.transaction() as s:
        s.execute(
            update(Job)
            .where(Job.id == job_id)
            .values(status="running", attempt=3, lease_owner="dead", lease_expires_at=past)
        )
    assert reconcile(w.db, CFG, sent.append)["failed"] == 1
    job = w.job(job_id)
    assert job.status == "failed" and "stopped renewing its lease" in (job.error_json or "")
    assert sent.count(job_id) == 2


def test_reconciler_resends_unsent_queued_jobs_once_per_period(configured: Configured) -> None:
    w, cid = configured
    job_id = w.create_job(cid)  # never dispatched (e.g. the API crashed before sending)
    sent: list[int] = []
    reconcile(w.db, CFG, sent.append)
    reconcile(w.db, CFG, sent.append)  # within requeue_after: not again
    assert sent == [job_id]


def _rule(w: World, cid: int, **kw: Any) -> None:
    with w.db.transaction() as s:
        s.merge(AcceptanceRule(configuration_id=cid, **kw))


def _alias(w: World, cid: int, name: str) -> int | None:
    with w.db.read() as s:
        a = s.scalar(select(Alias).where(Alias.configuration_id == cid, Alias.name == name))
        return a.version_id if a else None


def test_acceptance_rule_moves_alias_only_when_it_passes(configured: Configured) -> None:
    w, cid = configured
    metric = "calibration.after.mean_leg_end_distance_error_mm"
    _rule(w, cid, alias="candidate", metric=metric, max_value=-1.0)  # unreachable: errors are >= 0
    j1 = w.create_job(cid)
    assert execute(w.db, j1, "w", CFG) == "succeeded"
    assert _alias(w, cid, "candidate") is None
    _rule(w, cid, alias="candidate", metric=metric, max_value=0.1)
    j2 = w.create_job(cid)
    execute(w.db, j2, "w", CFG)
    v2 = w.job(j2).result_version_id
    assert _alias(w, cid, "candidate") == v2
    # the same data again: no improvement of at least 0.01 mm -> the alias stays
    _rule(w, cid, alias="candidate", metric=metric, max_value=0.1, min_improvement=0.01)
    j3 = w.create_job(cid)
    execute(w.db, j3, "w", CFG)
    assert _alias(w, cid, "candidate") == v2


def test_tool_pose_change_matches_a_known_tool_offset() -> None:
    from kinematics.examples import thesis_robot
    from service.versions.acceptance import tool_pose_change

    r = thesis_robot()
    T = np.array(r.T_platform_tool, dtype=float).copy()
    T[:3, 3] += [0.3, -0.4, 0.0]  # 0.5 mm in the platform frame: the same at every pose
    moved = r.replace(T_platform_tool=T)
    rng = np.random.default_rng(3)
    qa = rng.uniform(-0.2, 0.2, (6, int(np.sum(r.actuated_mask))))
    ch = tool_pose_change(r, moved, qa)
    assert ch["n_poses"] > 0
    assert ch["max_translation_mm"] == pytest.approx(0.5, abs=1e-9)
    assert ch["max_rotation_rad"] == pytest.approx(0.0, abs=1e-7)
    same = tool_pose_change(r, r, qa)
    assert same["max_translation_mm"] == pytest.approx(0.0, abs=1e-9)


def test_drift_flag_against_deployed_version(configured: Configured) -> None:
    w, cid = configured
    from kinematics.examples import thesis_robot
    from service.versions.service import create_version

    with w.db.transaction() as s:  # deploy the nominal model
        v = create_version(s, cid, thesis_robot(), method="nominal")
        s.add(Alias(configuration_id=cid, name="deployed", version_id=v.id))
    _rule(w, cid, alias="candidate", metric="none", drift_threshold_mm=0.05)
    job_id = w.create_job(cid)
    assert execute(w.db, job_id, "w", CFG) == "succeeded"
    with w.db.read() as s:
        flags = list(s.scalars(select(DriftFlag).where(DriftFlag.configuration_id == cid)))
    assert len(flags) == 1
    assert flags[0].max_translation_mm > 0.05 and flags[0].deployed_version_id == v.id
    assert "against the deployed v1" in flags[0].detail


def test_schedule_two_beats_create_one_job_per_due_time(configured: Configured) -> None:
    from workers.scheduler import run_due

    w, cid = configured
    due = dt.datetime.now(dt.UTC) - dt.timedelta(seconds=1)
    sid = w.add_schedule(cid, due=due)
    out: list[list[int]] = []
    barrier = threading.Barrier(2)

    def beat() -> None:
        barrier.wait()
        out.append(run_due(w.db, CFG))

    ts = [threading.Thread(target=beat) for _ in range(2)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    jobs = [j for o in out for j in o]
    assert len(jobs) == 1
    with w.db.read() as s:
        assert len(list(s.scalars(select(ScheduleRun).where(ScheduleRun.schedule_id == sid)))) == 1
        nxt = s.get(Schedule, sid).next_run_at  # type: ignore[union-attr]
    assert nxt == due + dt.timedelta(hours=1)
    assert run_due(w.db, CFG) == []  # restarted beat: nothing new is due
    assert execute(w.db, jobs[0], "w", CFG) == "succeeded"
    assert _alias(w, cid, "approved") == w.job(jobs[0]).result_version_id


def test_schedule_api_and_event_stream(configured: Configured) -> None:
    w, cid = configured
    with _api(w) as (c, h):
        r = c.post(
            f"/configurations/{cid}/schedules",
            headers=h,
            json={"cron": "0 3 * * *", "method": "linear-distance"},
        )
        assert r.status_code == 201, r.text
        assert r.json()["next_run_at"].endswith("03:00:00+00:00")
        for body, field in (
            ({"method": "linear-distance"}, "interval_seconds"),
            ({"interval_seconds": 5, "method": "linear-distance"}, "interval_seconds"),
            ({"cron": "x", "method": "linear-distance"}, "cron"),
            ({"interval_seconds": 600, "method": "nope"}, "method"),
            ({"interval_seconds": 600, "method": "linear-distance", "policy": "x"}, "policy"),
        ):
            r = c.post(f"/configurations/{cid}/schedules", headers=h, json=body)
            assert r.status_code == 422, body
            assert r.json()["errors"][0]["field"] == field
        r = c.put(f"/configurations/{cid}/acceptance-rule", headers=h, json={"alias": "deployed"})
        assert r.status_code == 422
        r = c.put(
            f"/configurations/{cid}/acceptance-rule",
            headers=h,
            json={"max_value": 0.1, "drift_threshold_mm": 0.5},
        )
        assert r.status_code == 200 and r.json()["alias"] == "candidate"
        job_id = w.create_job(cid)
        assert execute(w.db, job_id, "w", CFG) == "succeeded"
        r = c.get(f"/jobs/{job_id}/events", headers=h)
        assert r.headers["content-type"].startswith("text/event-stream")
        events = [b for b in r.text.split("\n\n") if b.strip()]
        progress = [json.loads(b.split("data: ", 1)[1]) for b in events if "event: progress" in b]
        assert len(progress) >= 3
        assert [p["iteration"] for p in progress] == sorted(p["iteration"] for p in progress)
        assert "event: status" in events[-1] and '"succeeded"' in events[-1]
        last = progress[1]["id"]
        r = c.get(f"/jobs/{job_id}/events", headers={**h, "Last-Event-ID": str(last)})
        again = [b for b in r.text.split("\n\n") if "event: progress" in b]
        assert len(again) == len(progress) - 2
        assert c.get("/jobs/999999/events", headers=h).status_code == 404


def _scheduled_job(w: World, cid: int, policy: str) -> int:
    from workers.scheduler import run_due

    w.add_schedule(cid, policy=policy, due=dt.datetime.now(dt.UTC) - dt.timedelta(seconds=1))
    (job_id,) = run_due(w.db, CFG)
    return job_id


def test_auto_deploy_policy_requests_a_deployment(
    configured: Configured, monkeypatch: pytest.MonkeyPatch
) -> None:
    from service.audit.models import AuditEvent
    from service.deployments.models import Deployment

    w, cid = configured
    monkeypatch.delenv("PARCAL_CONTROLLER_URL", raising=False)
    j1 = _scheduled_job(w, cid, "auto-deploy")
    assert execute(w.db, j1, "w", CFG) == "succeeded"  # no controller: approved, not deployed
    v1 = w.job(j1).result_version_id
    assert _alias(w, cid, "approved") == v1 and _alias(w, cid, "deployed") is None
    with w.db.read() as s:
        ev = s.scalar(select(AuditEvent).where(AuditEvent.action == "version.acceptance"))
        assert ev is not None and "PARCAL_CONTROLLER_URL is not set" in ev.details_json
        assert list(s.scalars(select(Deployment))) == []
    monkeypatch.setenv("PARCAL_CONTROLLER_URL", "hub://127.0.0.1:9")
    with w.db.transaction() as s:  # the next due time
        s.execute(update(Schedule).values(next_run_at=dt.datetime.now(dt.UTC)))
    from workers.scheduler import run_due

    (j2,) = run_due(w.db, CFG)
    assert execute(w.db, j2, "w", CFG) == "succeeded"
    v2 = w.job(j2).result_version_id
    with w.db.read() as s:
        deps = list(s.scalars(select(Deployment)))
    assert [(d.version_id, d.status, d.controller) for d in deps] == [
        (v2, "pending", "hub://127.0.0.1:9")
    ]
    assert _alias(w, cid, "deployed") is None  # moved by the gateway worker after the ACK


def test_event_stream_is_live_while_the_job_runs(configured: Configured) -> None:
    from service.app import create_app

    w, cid = configured
    job_id = w.create_job(cid, {"test_hooks": {"sleep_per_iteration_s": 0.25}})
    app = create_app(w.settings, database=w.db)
    t = threading.Thread(target=lambda: execute(w.db, job_id, "w", CFG))
    seen: list[tuple[str, str]] = []
    with (
        TestClient(app) as c,
        c.stream(
            "GET", f"/jobs/{job_id}/events?poll=0.05", headers={"Authorization": f"Bearer {ADMIN}"}
        ) as r,
    ):
        t.start()
        event = ""
        for line in r.iter_lines():
            if line.startswith("event: "):
                event = line[7:]
            elif line.startswith("data: ") and event == "progress":
                seen.append((event, w.job(job_id).status))  # the job's state on arrival
            elif line.startswith("data: "):
                seen.append((event, json.loads(line[6:])["status"]))
    t.join(120)
    progress_states = [st for ev, st in seen if ev == "progress"]
    assert len(progress_states) >= 3
    assert progress_states[0] == "running"  # delivered before the job finished
    assert seen[-1] == ("status", "succeeded")


def test_gateway_schedule_waits_for_its_collection_then_starts_one_job(
    configured: Configured, monkeypatch: pytest.MonkeyPatch
) -> None:
    from service.deployments.models import Collection
    from workers.scheduler import run_due

    w, cid = configured
    monkeypatch.setenv("PARCAL_CONTROLLER_URL", "hub://127.0.0.1:9")
    sid = w.add_schedule(
        cid,
        source="gateway",
        policy="propose",
        options={"collection": {"plan": {"n_poses": 5}}},
        due=dt.datetime.now(dt.UTC) - dt.timedelta(seconds=1),
    )
    assert run_due(w.db, CFG) == []  # a collection is requested, no job yet
    with w.db.read() as s:
        (run,) = s.scalars(select(ScheduleRun).where(ScheduleRun.schedule_id == sid))
        col = s.get(Collection, run.collection_id)
        assert col is not None and col.status == "pending" and col.n_poses == 5
    assert run_due(w.db, CFG) == []  # still collecting
    with w.db.transaction() as s:  # the gateway worker finished: a session exists
        c = s.get(Collection, run.collection_id)
        assert c is not None
        c.status, c.session_id = "done", w.sessions[cid]
    jobs = run_due(w.db, CFG) + run_due(w.db, CFG)
    assert len(jobs) == 1
    job = w.job(jobs[0])
    assert json.loads(job.session_ids_json) == [w.sessions[cid]]
    assert "collection" not in json.loads(job.options_json)
    assert execute(w.db, jobs[0], "w", CFG) == "succeeded"
    assert _alias(w, cid, "candidate") == w.job(jobs[0]).result_version_id


def test_gateway_schedule_without_controller_records_why(
    configured: Configured, monkeypatch: pytest.MonkeyPatch
) -> None:
    from workers.scheduler import run_due

    w, cid = configured
    monkeypatch.delenv("PARCAL_CONTROLLER_URL", raising=False)
    due = dt.datetime.now(dt.UTC) - dt.timedelta(seconds=1)
    sid = w.add_schedule(cid, source="gateway", policy="propose", due=due)
    assert run_due(w.db, CFG) == []
    with w.db.read() as s:
        sch2 = s.get(Schedule, sid)
        assert sch2 is not None and sch2.last_error and "collection" in sch2.last_error
        assert sch2.next_run_at == due + dt.timedelta(hours=1)  # the next slot is kept


def test_reconciler_cancels_a_dead_workers_job_with_a_pending_cancel(
    configured: Configured,
) -> None:
    w, cid = configured
    job_id = w.create_job(cid)
    past = dt.datetime.now(dt.UTC) - dt.timedelta(seconds=5)
    _set_job(
        w,
        job_id,
        status="running",
        attempt=1,
        lease_owner="dead",
        lease_expires_at=past,
        cancel_requested=True,
    )
    sent: list[int] = []
    reconcile(w.db, CFG, sent.append)
    job = w.job(job_id)
    assert job.status == "cancelled" and sent == [] and job.finished_at is not None
    assert "stopped before finishing" in (job.error_json or "")


def test_schedule_rule_and_drift_routes(configured: Configured) -> None:
    from kinematics.examples import thesis_robot
    from service.versions.service import create_version

    w, cid = configured
    with _api(w) as (c, h):
        assert c.get(f"/configurations/{cid}/acceptance-rule", headers=h).status_code == 404
        r = c.post(
            f"/configurations/{cid}/schedules",
            headers=h,
            json={"interval_seconds": 600, "method": "linear-distance", "name": "ten"},
        )
        sid = r.json()["id"]
        items = c.get(f"/configurations/{cid}/schedules", headers=h).json()["items"]
        assert [s["name"] for s in items] == ["ten"]
        r = c.patch(f"/schedules/{sid}", headers=h, json={"enabled": False})
        assert r.status_code == 200 and r.json()["enabled"] is False
        assert c.patch(f"/schedules/{sid}", headers=h, json={"cron": "x"}).status_code == 422
        assert c.get(f"/schedules/{sid}", headers={}).status_code == 401
        assert c.delete(f"/schedules/{sid}", headers=h).status_code == 204
        assert c.get(f"/schedules/{sid}", headers=h).status_code == 404
        with w.db.transaction() as s:
            v = create_version(s, cid, thesis_robot(), method="nominal")
            s.add(Alias(configuration_id=cid, name="deployed", version_id=v.id))
        r = c.put(
            f"/configurations/{cid}/acceptance-rule", headers=h, json={"drift_threshold_mm": 0.01}
        )
        assert r.status_code == 200
        job_id = w.create_job(cid)
        assert execute(w.db, job_id, "w", CFG) == "succeeded"
        flags = c.get(f"/configurations/{cid}/drift-flags", headers=h).json()["items"]
        assert len(flags) == 1 and flags[0]["acknowledged"] is False
        r = c.post(f"/drift-flags/{flags[0]['id']}/acknowledge", headers=h)
        assert r.status_code == 200 and r.json()["acknowledged"] is True
        assert c.post("/drift-flags/99999/acknowledge", headers=h).status_code == 404


# ------------------------------------------------- heartbeat independent of iterations
HB = WorkerSettings(
    lease_seconds=1.0,
    heartbeat_seconds=0.1,
    retry_backoff_seconds=0.0,
    requeue_after_seconds=1.0,
    test_hooks=True,
)


def _children() -> list[int]:
    """Live (non-zombie) child processes of this test process."""
    import os

    return [pid for pid, parent, _ in live_processes() if parent == os.getpid()]


def _slow_first_step(monkeypatch: pytest.MonkeyPatch, seconds: float) -> None:
    """Make identification spend ``seconds`` before its first iteration (cf. the nonlinear SVD)."""
    import time

    import calibration.api as api

    real = api.calibrate

    def slow(*args: Any, **kw: Any) -> Any:
        time.sleep(seconds)
        return real(*args, **kw)

    monkeypatch.setattr(api, "calibrate", slow)


def test_compute_longer_than_the_lease_runs_once_and_succeeds(
    configured: Configured, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A step before iteration 0 lasting 3 leases: the heartbeat keeps the job; nobody steals it.

    Before: the lease was renewed only at iterations, so the reconciler re-queued the
    job, a second worker ran it at the same time and the first one lost it.
    """
    w, cid = configured
    _slow_first_step(monkeypatch, 3.0)
    job_id = w.create_job(cid)
    t, out = _execute_in_thread(w, job_id, "first", HB)
    w.wait(lambda: w.job(job_id).status == "running", 60, "running")
    others: list[str] = []
    while t.is_alive():  # other workers and their reconcilers, as fast as they like
        reconcile(w.db, HB, None)
        others.append(execute(w.db, job_id, "second", HB))
        t.join(0.1)
    assert out == ["succeeded"], w.job(job_id).error_json
    assert set(others) <= {"skipped"}
    job = w.job(job_id)
    assert job.status == "succeeded" and job.attempt == 1
    assert w.versions_of_job(job_id) == 1 and w.progress_attempts(job_id) == {1}


def test_stolen_lease_kills_the_computation_within_a_heartbeat(
    configured: Configured, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The copy that lost its lease stops at once, even in a step before any iteration."""
    import time

    w, cid = configured
    _slow_first_step(monkeypatch, 600.0)
    job_id = w.create_job(cid)
    before = set(_children())
    t, out = _execute_in_thread(w, job_id, "old", HB)
    w.wait(lambda: w.job(job_id).status == "running", 60, "running")
    time.sleep(0.5)  # a few heartbeats
    assert w.job(job_id).lease_owner == "old"
    _set_job(w, job_id, lease_owner="new", attempt=2)  # another worker took it over
    t0 = time.monotonic()
    t.join(120)
    took = time.monotonic() - t0
    assert out == ["lost"]
    assert took < 10, took  # a heartbeat is 0.1 s; generous for a loaded host
    assert not set(_children()) - before  # the computation process is gone
    assert w.versions_of_job(job_id) == 0 and w.job(job_id).lease_owner == "new"


def test_cancel_kills_a_computation_between_iterations(configured: Configured) -> None:
    w, cid = configured
    job_id = w.create_job(cid, {"test_hooks": {"block_before_calibrate_s": 600.0}})
    t, out = _execute_in_thread(w, job_id, "w", HB)
    w.wait(lambda: w.job(job_id).status == "running", 60, "running")
    _set_job(w, job_id, cancel_requested=True)
    t.join(120)
    assert out == ["cancelled"] and w.job(job_id).status == "cancelled"


@pytest.mark.parametrize(
    ("limit", "hooks", "cfg", "said"),
    [
        (0.5, {"sleep_per_iteration_s": 0.3}, CFG, "0.5 s"),  # checked at an iteration
        (1.0, {"block_before_calibrate_s": 600.0}, HB, "1 s"),  # kills the computation
    ],
    ids=["fails-with-reason", "kills-a-computation-between-iterations"],
)
def test_time_limit(
    configured: Configured, limit: float, hooks: dict[str, Any], cfg: WorkerSettings, said: str
) -> None:
    w, cid = configured
    job_id = w.create_job(cid, {"time_limit_s": limit, "test_hooks": hooks})
    err = _failure(w, job_id, cfg)
    assert err["title"] == "Time limit exceeded" and said in err["detail"]
    assert w.versions_of_job(job_id) == 0


def test_crashed_computation_fails_the_job_with_a_reason(
    configured: Configured, monkeypatch: pytest.MonkeyPatch
) -> None:
    import os
    import signal

    import service.jobs.runner as ex

    def die(*_: Any) -> Any:
        os.kill(os.getpid(), signal.SIGKILL)  # e.g. the kernel's OOM killer

    monkeypatch.setattr(ex, "_compute", die)
    w, cid = configured
    job_id = w.create_job(cid)
    err = _failure(w, job_id, HB)
    assert "killed by signal 9" in err["detail"], err


def test_computation_runs_at_a_lower_cpu_priority(
    configured: Configured, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Cheap API reads and heartbeats come before a long identification on a shared host."""
    import os

    import calibration.api as api

    def report(*_: Any, **__: Any) -> Any:
        group = "-"
        if os.path.exists("/proc/self/autogroup"):  # autogroup kernels: the group's nice too
            group = open("/proc/self/autogroup").read().split()[-1]  # noqa: SIM115
        raise api.CalibrationError(f"nice={os.nice(0)} group={group}")

    monkeypatch.setattr(api, "calibrate", report)
    w, cid = configured
    job_id = w.create_job(cid)
    err = _failure(w, job_id, HB)
    nice, group = err["detail"].split()
    assert nice == f"nice={min(os.nice(0) + HB.compute_nice, 19)}", err
    if os.path.exists("/proc/self/autogroup"):
        assert group == f"group={HB.compute_nice}", err


def test_record_dispatch_survives_a_reconciler_inserting_the_row_meanwhile(
    sqlite_world: World, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A reconciler sweep inserts the placeholder dispatch row between record_dispatch's
    look-up and its insert. The old look-up-then-insert failed with UniqueViolation in
    test_fifty_concurrent_jobs_on_postgresql_gapless_numbers; this pins the window of the
    update-then-insert form deterministically."""
    from contextlib import contextmanager

    from workers.reconciler import record_dispatch

    w = sqlite_world
    job_id = w.create_job(w.add_configuration())
    real = type(w.db).transaction
    calls = {"n": 0}

    @contextmanager
    def racing(self: Any) -> Any:
        calls["n"] += 1
        if calls["n"] == 2:  # just before record_dispatch's insert: the sweep's insert
            with real(self) as s:
                s.add(JobDispatch(job_id=job_id, enqueued_at=None, dispatch_count=0))
        with real(self) as s:
            yield s

    monkeypatch.setattr(type(w.db), "transaction", racing)
    record_dispatch(w.db, job_id)
    monkeypatch.undo()
    with w.db.read() as s:
        d = s.get(JobDispatch, job_id)
        assert d is not None and d.dispatch_count == 1 and d.enqueued_at is not None
