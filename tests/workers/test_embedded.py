"""The embedded default: ``python -m workers.embedded`` and ``parcal serve`` as real processes."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from tests.workers.conftest import ADMIN, World, session_document

pytestmark = pytest.mark.slow
SLOW = {"test_hooks": {"sleep_per_iteration_s": 0.4}}


def _rows(w: World, job_id: int) -> int:
    from sqlalchemy import func, select

    from service.jobs.models import JobProgress

    with w.db.read() as s:
        return int(s.scalar(select(func.count()).where(JobProgress.job_id == job_id)) or 0)


def test_embedded_worker_sigkill_mid_job_completes_exactly_once(sqlite_world: World) -> None:
    w = sqlite_world
    cid = w.add_configuration()
    first = w.start_embedded()
    job_id = w.create_job(cid, SLOW)
    w.wait(lambda: _rows(w, job_id) >= 2, 40, "two iterations of attempt 1")
    w.kill_group(first)
    assert w.job(job_id).status == "running" and w.versions_of_job(job_id) == 0
    w.start_embedded()
    job = w.wait_status(job_id, ("succeeded", "failed"), 60)
    assert job.status == "succeeded", (job.error_json, w.logs())
    assert job.attempt == 2 and w.versions_of_job(job_id) == 1
    assert w.progress_attempts(job_id) == {1, 2}
    assert w.numbers(cid) == [1]


def test_embedded_failure_in_version_transaction_leaves_no_version(sqlite_world: World) -> None:
    w = sqlite_world
    cid = w.add_configuration()
    w.start_embedded()
    bad = w.create_job(cid, {"test_hooks": {"fail_after_version_write": True}})
    job = w.wait_status(bad, ("succeeded", "failed"), 40)
    assert job.status == "failed" and job.error_json is not None
    assert "after the version row was written" in job.error_json
    assert w.versions_of_job(bad) == 0 and w.numbers(cid) == []
    good = w.create_job(cid)  # the counter was rolled back too: the next number is v1
    assert w.wait_status(good, ("succeeded", "failed"), 40).status == "succeeded"
    assert w.numbers(cid) == [1]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _robot_over_http(w: World, base: str, name: str) -> tuple[int, int]:
    """Once the API at ``base`` is up: robot ``name`` and a session of it (config, session ids)."""
    from kinematics.examples import thesis_robot_document

    def up() -> bool:
        try:
            return httpx.get(f"{base}/health/live", timeout=5).status_code == 200
        except httpx.HTTPError:
            return False

    w.wait(up, 120, "parcal serve listening")
    h = {"Authorization": f"Bearer {ADMIN}"}
    robot = {"name": name, "robot": thesis_robot_document()}
    r = httpx.post(f"{base}/robots", json=robot, headers=h, timeout=30.0)
    assert r.status_code == 201, r.text
    cid = int(r.json()["configuration"]["id"])
    sessions = f"{base}/configurations/{cid}/sessions"
    r = httpx.post(sessions, json=session_document(), headers=h, timeout=30.0)
    assert r.status_code == 201, r.text
    return cid, int(r.json()["id"])


def test_parcal_serve_runs_api_and_worker_and_survives_worker_sigkill(
    sqlite_world: World, tmp_path: Path
) -> None:
    w = sqlite_world
    port = _free_port()
    serve = w.start(
        [str(Path(sys.executable).parent / "parcal"), "serve", "--port", str(port)],
        {"PARCAL_BOOTSTRAP_TOKEN": ADMIN},
    )
    base = f"http://127.0.0.1:{port}"
    h = {"Authorization": f"Bearer {ADMIN}"}
    cid, sid = _robot_over_http(w, base, "serve-r")
    body = {
        "configuration_id": cid,
        "session_ids": [sid],
        "method": "linear-distance",
        "options": SLOW,
    }
    r = httpx.post(f"{base}/jobs", json=body, headers=h, timeout=30.0)
    assert r.status_code == 202, r.text
    job_id = r.json()["id"]
    w.wait(lambda: _rows(w, job_id) >= 2, 40, "the embedded child running the job")
    # serve's children: the embedded worker and the compute pool's processes
    ps = subprocess.run(
        ["ps", "-o", "pid=,args=", "--ppid", str(serve.pid)], capture_output=True, text=True
    ).stdout.splitlines()
    kids = [line.split()[0] for line in ps if "workers.embedded" in line]
    assert len(kids) == 1, ps
    os.kill(int(kids[0]), signal.SIGKILL)  # the supervisor starts a new child
    job = w.wait_status(job_id, ("succeeded", "failed"), 60)
    assert job.status == "succeeded", (job.error_json, w.logs())
    assert job.attempt == 2 and w.versions_of_job(job_id) == 1
    r = httpx.get(f"{base}/jobs/{job_id}", headers=h, timeout=30.0)
    assert r.json()["status"] == "succeeded" and r.json()["result_version"] == "v1"
    r = httpx.post(f"{base}/jobs", json={**body, "options": {}}, headers=h, timeout=30.0)
    second = r.json()["id"]
    # the restarted child takes new work: a hang guard, generous for a loaded host
    assert w.wait_status(second, ("succeeded", "failed"), 120).status == "succeeded"


def test_production_topology_serve_no_worker_celery_redis_postgresql(
    pg_redis_world: World,
) -> None:
    """`parcal serve --no-worker` + `parcal worker` on Redis + PostgreSQL, through HTTP + SSE."""
    w = pg_redis_world
    port = _free_port()
    bin_dir = Path(sys.executable).parent
    w.start(
        [str(bin_dir / "parcal"), "serve", "--no-worker", "--port", str(port)],
        {"PARCAL_BOOTSTRAP_TOKEN": ADMIN},
    )
    # the worker's reconciler runs only at its start: the job must come through the API's send
    w.start(
        [str(bin_dir / "parcal"), "worker", "--concurrency", "1"],
        {"PARCAL_RECONCILE_INTERVAL_SECONDS": "1000", "PARCAL_REQUEUE_AFTER_SECONDS": "1000"},
    )
    log = w.settings.data_dir / f"proc-{len(w.procs) - 1}.log"
    w.wait(lambda: b" ready." in log.read_bytes(), 60, "the Celery worker ready")
    base = f"http://127.0.0.1:{port}"
    h = {"Authorization": f"Bearer {ADMIN}"}
    cid, sid = _robot_over_http(w, base, "prod-r")
    body = {"configuration_id": cid, "session_ids": [sid], "method": "linear-distance"}
    t0 = time.monotonic()
    r = httpx.post(f"{base}/jobs", json=body, headers=h, timeout=30.0)
    assert r.status_code == 202, r.text
    job_id = r.json()["id"]
    events: list[str] = []
    with httpx.stream("GET", f"{base}/jobs/{job_id}/events", headers=h, timeout=60) as s:
        for line in s.iter_lines():
            if line.startswith("event: "):
                events.append(line[7:])
    assert events.count("progress") >= 3 and events[-1] == "status"
    job = w.wait_status(job_id, ("succeeded", "failed"), 30)
    assert job.status == "succeeded", (job.error_json, w.logs())
    # generous: only a job that waited for the workers' requeue sweep (or hung) is this slow;
    # dispatch_count == 1 below is the exact check that the API's own send ran it
    assert time.monotonic() - t0 < 120
    with w.db.read() as s2:
        from service.jobs.models import JobDispatch

        d = s2.get(JobDispatch, job_id)
        assert d is not None and d.dispatch_count == 1  # sent once by the API
    r = httpx.get(f"{base}/jobs/{job_id}", headers=h, timeout=30.0)
    assert r.json()["result_version"] == "v1"


_SERVE_DEPLOY_SCRIPT = """
import json, sys, threading, time
from fastapi.testclient import TestClient
from service.app import create_app
from service.db import upgrade
from service.settings import Settings
from workers.embedded import attach

settings = Settings(data_dir=sys.argv[1], bootstrap_token=sys.argv[2], log_level="WARNING")
upgrade(settings)
app = create_app(settings)
attach(app, settings)  # what parcal serve does: the dispatcher and the worker child
h = {"Authorization": "Bearer " + sys.argv[2]}
robot, true_robot, controller = json.loads(sys.argv[3]), json.loads(sys.argv[4]), sys.argv[5]
with TestClient(app) as c:
    r = c.post("/robots", json={"name": "emb-deploy", "robot": robot}, headers=h)
    assert r.status_code == 201, r.text
    cid = r.json()["configuration"]["id"]
    r = c.post(f"/configurations/{cid}/versions", json={"robot": true_robot}, headers=h)
    assert r.status_code == 201, r.text
    r = c.post(f"/configurations/{cid}/versions", json={"robot": robot}, headers=h)
    assert r.status_code == 201, r.text
    threads, done = [], []
    for version in ("v1", "v2"):  # the worker is idle for the second: only a wake starts it
        body = {"version": version, "controller": controller}
        r = c.post(f"/configurations/{cid}/deployments", json=body, headers=h)
        assert r.status_code == 202, r.text
        threads += [t.name for t in threading.enumerate()]
        t_end = time.monotonic() + 180  # a hang guard for a loaded host, < the 600 s poll
        while (d := c.get(r.headers["location"], headers=h).json())["status"] in (
            "pending", "pushing"
        ):
            assert time.monotonic() < t_end, d
            time.sleep(0.2)
        done.append(d)
print(json.dumps({
    "deployments": done,
    "transport": "devices.powercube.transport" in sys.modules,
    "devices": sorted(m for m in sys.modules if m.startswith("devices.")),
    "threads": threads + [t.name for t in threading.enumerate()],
    "worker_pids": app.state.worker_supervisor.pids(),
}))
"""


def test_serve_leaves_a_deployment_to_the_embedded_worker_process(tmp_path: Path) -> None:
    """``parcal serve``'s hooks without a broker: the API stores each deployment and wakes the
    worker child, which pushes it. The API process never imports the CAN transport nor
    starts a deployment thread. The worker polls only every 600 s: the second deployment,
    posted while it is idle, is pushed within the 180 s guard only because of the wake."""
    import json
    import tempfile

    from clients.api.demo import controller_sim
    from devices.powercube.sim import thesis_true_robot
    from kinematics.examples import thesis_robot, thesis_robot_document
    from tests.workers.apiproc import run_api_script

    env = {
        "PARCAL_POLL_INTERVAL_SECONDS": "600",
        "PARCAL_RECONCILE_INTERVAL_SECONDS": "600",
        "PARCAL_DEPLOY_DEADLINE_S": "120",  # deployed, not failed, on a loaded host
    }
    with tempfile.TemporaryDirectory(prefix="pck-") as d, controller_sim(Path(d) / "c.sock") as sim:
        env["PARCAL_CONTROLLERS"] = sim.bus_spec
        args = [str(tmp_path), "pcl_serve-deploy-test-admin-token-0123456789"]
        args += [json.dumps(thesis_robot_document())]
        args += [json.dumps(thesis_true_robot(thesis_robot()).to_dict()), sim.bus_spec]
        got = run_api_script(_SERVE_DEPLOY_SCRIPT, args, env)
        first, second = got["deployments"]
        assert first["status"] == second["status"] == "deployed", got["deployments"]
        assert first["active_hash"] == first["model_hash"] != second["model_hash"]
        assert second["active_hash"] == second["model_hash"] == sim.active_hash()
    assert len(got["worker_pids"]) == 1
    assert got["transport"] is False, got["devices"]
    assert not [t for t in got["threads"] if "deploy" in t or "lease" in t], got["threads"]


def test_embedded_worker_pushes_a_deployment_while_a_job_computes(sqlite_world: World) -> None:
    """The worker's main loop is inside a long job; its sweeper thread still starts the
    deployment, which ends deployed before the job does."""
    import tempfile

    from fastapi.testclient import TestClient

    from clients.api.demo import controller_sim
    from devices.powercube.sim import thesis_true_robot
    from kinematics.examples import thesis_robot
    from service.app import create_app
    from service.deployments.models import Deployment

    w = sqlite_world
    cid = w.add_configuration()
    w.env["PARCAL_DEPLOY_DEADLINE_S"] = "40"  # deployed, not failed, on a loaded host
    w.start_embedded()
    job_id = w.create_job(cid, {"test_hooks": {"block_before_calibrate_s": 60}})
    w.wait(lambda: w.job(job_id).status == "running", 60, "the job running")
    h = {"Authorization": f"Bearer {ADMIN}"}
    with tempfile.TemporaryDirectory(prefix="pck-") as d, controller_sim(Path(d) / "c.sock") as sim:
        app = create_app(w.settings.model_copy(update={"controllers": sim.bus_spec}), database=w.db)
        with TestClient(app) as c:
            robot = thesis_true_robot(thesis_robot()).to_dict()
            r = c.post(f"/configurations/{cid}/versions", json={"robot": robot}, headers=h)
            assert r.status_code == 201, r.text
            body = {"version": "v1", "controller": sim.bus_spec}
            r = c.post(f"/configurations/{cid}/deployments", json=body, headers=h)
            assert r.status_code == 202, r.text
            did = r.json()["id"]

        def finished() -> bool:
            with w.db.read() as s:
                dep = s.get(Deployment, did)
                return dep is not None and dep.status not in ("pending", "pushing")

        w.wait(finished, 50, "the deployment pushed while the job blocks")  # < the 60 s block
        assert w.job(job_id).status == "running"
        with w.db.read() as s:
            dep = s.get(Deployment, did)
            assert dep is not None and dep.status == "deployed", dep and dep.detail
            assert dep.active_hash == sim.active_hash()
