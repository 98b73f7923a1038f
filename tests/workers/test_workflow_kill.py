"""Workflows on the queue with real worker processes: SIGKILL in the middle of a step.

An embedded worker (``python -m workers.embedded``) advances a reconfiguration
workflow against the controller simulator (in this process, behind a CAN hub
on a Unix socket). A test hook (``PARCAL_TEST_WORKFLOW_PAUSE_S`` with
``PARCAL_TEST_HOOKS=1``) holds the collect and deploy steps in their middle and
slows the calibration jobs' iterations, so the worker's process group is
SIGKILLed while the step runs; a second worker takes the workflow over once
the lease (2 s) has expired and finishes it. Every step's effect happens once:
one set of three sessions, one version per job, one deployment, verified on
the controller.

The last test builds the API in a fresh interpreter, starts a workflow and a
deployment through it, and checks that it never imports the CAN transport
(``devices.powercube.transport``) and starts no workflow or deployment thread,
with and without a broker.
"""

from __future__ import annotations

import json
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import func, select

from clients.api.demo import ControllerSimHandle, controller_sim
from kinematics.examples import thesis_robot_document
from kinematics.modules import thesis_assembly
from service.auth.models import Role
from service.auth.service import Principal
from service.deployments.models import Deployment
from service.jobs.models import Job, JobProgress
from service.robots.service import create_configuration, create_robot
from service.sessions.models import MeasurementSession
from service.versions.models import ModelVersion
from service.workflows import engine
from tests.conftest import require_server
from tests.workers.apiproc import run_api_script
from tests.workers.conftest import World

pytestmark = pytest.mark.slow
PLAN = {"calibration_poses": 20, "end_effector_poses": 8, "validation_poses": 6, "seed": 3}
PAUSE = {"PARCAL_TEST_WORKFLOW_PAUSE_S": "6"}
NO_PAUSE = {"PARCAL_TEST_WORKFLOW_PAUSE_S": "0"}


@pytest.fixture
def sim() -> Iterator[ControllerSimHandle]:
    with tempfile.TemporaryDirectory(prefix="pck-") as d, controller_sim(Path(d) / "c.sock") as h:
        yield h


def _start_workflow(w: World, sim: ControllerSimHandle) -> int:
    with w.db.transaction() as s:
        robot = create_robot(s, "kill-robot")
        create_configuration(s, robot, {"robot": thesis_robot_document()})
        body = {
            "robot_id": robot.id,
            "assembly": thesis_assembly(),
            "controller": sim.bus_spec,
            "plan": dict(PLAN),
        }
        return engine.create(s, body, Principal(None, "kill-test", Role.admin)).id  # type: ignore[arg-type]


def _view(w: World, wid: int) -> dict[str, Any]:
    with w.db.read() as s, s.begin():
        return engine.view(s, engine.get(s, wid))


def _steps(w: World, wid: int) -> dict[str, dict[str, Any]]:
    return {st["name"]: st for st in _view(w, wid)["steps"]}


def _count(w: World, model: Any, *where: Any) -> int:
    with w.db.read() as s, s.begin():
        return int(s.scalar(select(func.count()).select_from(model).where(*where)) or 0)


def _in_the_middle(w: World, wid: int, step: str) -> bool:
    """The worker is inside ``step``: past its first effect, not yet finished."""
    st = _steps(w, wid)[step]
    if st["status"] != "running":
        return False
    if step == "collect":
        return True  # the hook holds it between the driven parts, before the sessions
    if step == "deploy":
        return "deployment_id" in st["output"]  # recorded, not yet pushed
    job_id = st["output"].get("job_id")
    return job_id is not None and _count(w, JobProgress, JobProgress.job_id == job_id) >= 2


def _finished_by_worker_2(w: World, wid: int) -> tuple[dict[str, Any], dict[str, dict[str, Any]]]:
    """Wait for the second worker to end the workflow; its view and its steps by name."""
    w.wait(
        lambda: _view(w, wid)["status"] in ("succeeded", "failed", "awaiting-approval"),
        300,
        "worker 2 finishing the workflow",
    )
    v = _view(w, wid)
    assert v["status"] == "succeeded", (v["error"], w.logs())
    return v, {st["name"]: st for st in v["steps"]}


@pytest.mark.parametrize("step", ["collect", "self_calibration", "deploy"])
def test_worker_sigkill_in_the_middle_of_a_step_then_a_second_worker_finishes(
    sqlite_world: World, sim: ControllerSimHandle, step: str
) -> None:
    w = sqlite_world
    w.add_configuration()  # the bootstrap token and the schema through the API
    first = w.start([sys.executable, "-m", "workers.embedded"], PAUSE)
    wid = _start_workflow(w, sim)
    w.wait(lambda: _in_the_middle(w, wid, step), 240, f"worker 1 in the middle of {step}")
    w.kill_group(first)
    killed = _view(w, wid)
    assert killed["status"] == "running" and killed["current_step"] == step
    w.start([sys.executable, "-m", "workers.embedded"], NO_PAUSE)
    v, steps = _finished_by_worker_2(w, wid)
    # the killed step ran again once; completed steps were not repeated
    assert {n: st["attempt"] for n, st in steps.items()} == {
        n: 2 if n == step else 1 for n in engine.STEPS
    }
    cid = steps["configure"]["output"]["configuration_id"]
    # collect: one session set (three sessions), whatever was driven before the kill
    assert _count(w, MeasurementSession, MeasurementSession.configuration_id == cid) == 3
    # calibration: one job per calibration step, one version per job
    jobs = [steps[n]["output"]["job_id"] for n in ("self_calibration", "end_effector")]
    assert _count(w, Job, Job.configuration_id == cid) == 2
    for job_id in jobs:
        assert _count(w, ModelVersion, ModelVersion.job_id == job_id) == 1
    with w.db.read() as s, s.begin():
        first_job = s.get(Job, jobs[0])
        assert first_job is not None
        attempts = set(s.scalars(select(JobProgress.attempt).where(JobProgress.job_id == jobs[0])))
    if step == "self_calibration":  # the dead worker's job was taken over, not duplicated
        assert first_job.attempt == 2 and attempts == {1, 2}
    else:
        assert first_job.attempt == 1
    # deploy: one deployment, pushed and verified on the controller
    vid = steps["end_effector"]["output"]["version_id"]
    with w.db.read() as s, s.begin():
        deps = list(s.scalars(select(Deployment).where(Deployment.version_id == vid)))
    assert [d.status for d in deps] == ["deployed"]
    assert deps[0].id == steps["deploy"]["output"]["deployment_id"]
    assert (
        sim.active_hash()
        == v["result"]["active_hash"]
        == steps["deploy"]["output"]["expected_hash"]
    )


def test_celery_worker_sigkill_in_collect_the_reconciler_resends_the_workflow(
    redis_world: World, sim: ControllerSimHandle
) -> None:
    """The Celery transport: ``parcal.advance_workflow`` runs one step per message and sends
    the next; after a SIGKILL mid-step nobody sends it again, so the second worker's
    reconciler re-sends the workflow once its lease has expired."""
    from celery import Celery

    w = redis_world
    w.add_configuration()
    w.env.update(PAUSE)
    first = w.start_celery("wf-a")
    wid = _start_workflow(w, sim)
    client = Celery("parcal-test-client", broker=w.env["PARCAL_BROKER_URL"])
    client.send_task("parcal.advance_workflow", args=[wid], queue="parcal")
    w.wait(lambda: _in_the_middle(w, wid, "collect"), 240, "worker 1 in the middle of collect")
    w.kill_group(first)
    w.env.update(NO_PAUSE)
    w.start_celery("wf-b")
    v, steps = _finished_by_worker_2(w, wid)
    assert steps["collect"]["attempt"] == 2
    assert all(st["attempt"] == 1 for n, st in steps.items() if n != "collect")
    cid = steps["configure"]["output"]["configuration_id"]
    assert _count(w, MeasurementSession, MeasurementSession.configuration_id == cid) == 3
    vid = steps["end_effector"]["output"]["version_id"]
    assert _count(w, Deployment, Deployment.version_id == vid) == 1
    assert sim.active_hash() == v["result"]["active_hash"]


_API_SCRIPT = """
import json, sys, threading
from fastapi.testclient import TestClient
from service.app import create_app
from service.db import upgrade
from service.settings import Settings
from workers.embedded import attach_dispatcher

settings = Settings(data_dir=sys.argv[1], bootstrap_token=sys.argv[2], log_level="WARNING")
upgrade(settings)
app = create_app(settings)
attach_dispatcher(app, settings)  # what parcal serve does (the worker child aside)
h = {"Authorization": "Bearer " + sys.argv[2]}
with TestClient(app) as c:  # the lifespan hands unfinished workflows to the workers
    r = c.post("/robots", json={"name": "api-only", "robot": json.loads(sys.argv[3])}, headers=h)
    assert r.status_code == 201, r.text
    cid = r.json()["configuration"]["id"]
    body = {"robot_id": r.json()["id"], "assembly": json.loads(sys.argv[4]),
            "controller": "hub:///nonexistent/parcal.sock"}
    r = c.post("/workflows/reconfigure", json=body, headers=h)
    assert r.status_code == 202, r.text
    wid = r.json()["id"]
    status = c.get(f"/workflows/{wid}", headers=h).json()["status"]
    r = c.post(f"/configurations/{cid}/versions", json={"robot": json.loads(sys.argv[3])},
               headers=h)
    assert r.status_code == 201, r.text
    r = c.post(f"/configurations/{cid}/deployments", headers=h,
               json={"version": "v1", "controller": "hub:///nonexistent/parcal.sock"})
    assert r.status_code == 202, r.text
    deployment = c.get(r.headers["location"], headers=h).json()["status"]
print(json.dumps({
    "transport": "devices.powercube.transport" in sys.modules,
    "devices": sorted(m for m in sys.modules if m.startswith("devices.")),
    "threads": sorted(t.name for t in threading.enumerate()),
    "status": status,
    "deployment": deployment,
}))
"""


#: A Redis database of its own: the API's workflow message lands there, no worker reads it.
API_ONLY_BROKER = "redis://127.0.0.1:6379/9"


@pytest.mark.parametrize("broker", [None, API_ONLY_BROKER])
def test_api_process_never_imports_the_can_transport(tmp_path: Path, broker: str | None) -> None:
    env = {"PARCAL_CONTROLLERS": "hub:///nonexistent/parcal.sock"}  # never opened here
    if broker:  # Celery mode: the API sends parcal.advance_workflow and runs nothing
        require_server("Redis", "127.0.0.1", 6379)
        env["PARCAL_BROKER_URL"] = broker
    args = [str(tmp_path), "pcl_api-only-test-admin-token-0123456789"]
    args += [json.dumps(thesis_robot_document()), json.dumps(thesis_assembly())]
    got = run_api_script(_API_SCRIPT, args, env, timeout=300)
    assert got["status"] == "queued"  # the API stored it; only a worker runs it
    assert got["deployment"] == "pending"  # the same for a deployment
    assert got["transport"] is False, got["devices"]
    busy = [t for t in got["threads"] if "workflow" in t or "deploy" in t or "lease" in t]
    assert not busy, got["threads"]
    if broker:
        import redis

        r = redis.Redis.from_url(broker)
        r.flushdb()  # only this test's database
        r.close()
