"""The reconfiguration workflow end to end against the controller simulator; crash and resume.

The controller simulator runs in this process behind a CAN hub on a Unix
socket (the thesis robot with the Table 6.1-6.2 errors); the steps run in
this process (:func:`_run`: the engine's advance, step after step, as one
worker does) and talk to it through the PowerCube gateway exactly as a worker
does. The real-process tests (worker SIGKILL in the middle of a step) are in
tests/workers/test_workflow_kill.py.
"""

from __future__ import annotations

import copy
import datetime as dt
import json
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select

from clients.api.demo import ControllerSimHandle, controller_sim
from devices.powercube import codec
from kinematics.examples import thesis_robot_document
from kinematics.modules import thesis_assembly
from kinematics.robot import Robot
from service.app import create_app
from service.auth.models import Role
from service.auth.service import Principal
from service.db import Database, upgrade
from service.deployments.models import Deployment
from service.problems import Problem
from service.robots.models import Configuration
from service.robots.service import create_configuration, create_robot
from service.sessions.models import MeasurementSession
from service.settings import Settings
from service.versions.models import Alias, ModelVersion
from service.workflows import engine as wf
from service.workflows.models import Workflow, WorkflowStep
from service.workflows.schemas import WorkflowOut
from service.workflows.steps import STEP_FUNCS

ADMIN = "pcl_workflow-test-admin-token-0123456789"
#: Small plans keep the simulated collect short: one pose above the nonlinear model's
#: minimum for the thesis robot (13, service/jobs/poses.py), a few end-effector poses.
PLAN = {"calibration_poses": 14, "end_effector_poses": 5, "validation_poses": 4, "seed": 3}
WHO = Principal(1, "bootstrap", Role.admin)


@pytest.fixture(scope="module")
def sim() -> Iterator[ControllerSimHandle]:
    with tempfile.TemporaryDirectory(prefix="pcw-") as d, controller_sim(Path(d) / "c.sock") as h:
        yield h


@pytest.fixture(scope="module")
def app(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Any]:
    settings = Settings(
        data_dir=tmp_path_factory.mktemp("wf"), bootstrap_token=ADMIN, log_level="WARNING"
    )
    upgrade(settings)
    a = create_app(settings)
    yield a
    a.state.db.dispose()


@pytest.fixture
def db(app: Any) -> Database:
    d: Database = app.state.db
    return d


_counter = iter(range(10_000))


def _robot(db: Database) -> int:
    with db.transaction() as s:
        r = create_robot(s, f"wf-robot-{next(_counter)}-{id(s)}")
        create_configuration(s, r, {"robot": thesis_robot_document()})
        return r.id


def _body(robot_id: int, sim: ControllerSimHandle | None, **over: Any) -> dict[str, Any]:
    body = {
        "robot_id": robot_id,
        "assembly": thesis_assembly(),
        "label": "after rebuild",
        "controller": sim.bus_spec if sim is not None else "",
        "tracker": "simulated:thesis",
        "plan": dict(PLAN),
        "approval": "auto",
    }
    body.update(over)
    return body


def _new(db: Database, body: dict[str, Any]) -> int:
    with db.transaction() as s:
        return wf.create(s, body, WHO).id


def _run(db: Database, wid: int, **kw: Any) -> str:
    """Advance the workflow step by step until it stops being queued (as one worker)."""
    return wf.run(db, wid, STEP_FUNCS, **kw)


def _crash(db: Database, wid: int, **where: str) -> None:
    """Run the workflow until the simulated crash ``where`` says (crash_after/crash_during)."""
    with pytest.raises(wf.SimulatedCrash):
        _run(db, wid, **where)


def _view(db: Database, wid: int) -> dict[str, Any]:
    with db.read() as s, s.begin():
        return wf.view(s, wf.get(s, wid))


def _steps(db: Database, wid: int) -> dict[str, dict[str, Any]]:
    return {st["name"]: st for st in _view(db, wid)["steps"]}


def _expire_lease(db: Database, wid: int) -> None:
    with db.transaction() as s:
        row = s.get(Workflow, wid)
        assert row is not None
        row.lease_expires_at = dt.datetime.now(dt.UTC) - dt.timedelta(seconds=1)


def _count(db: Database, model: Any, **where: Any) -> int:
    with db.read() as s, s.begin():
        q = select(func.count()).select_from(model)
        for k, v in where.items():
            q = q.where(getattr(model, k) == v)
        return int(s.scalar(q) or 0)


# ------------------------------------------------------------------ end to end
def test_workflow_end_to_end_deploys_calibrated_model(
    db: Database, sim: ControllerSimHandle
) -> None:
    wid = _new(db, _body(_robot(db), sim))
    assert _run(db, wid) == "succeeded"
    v = _view(db, wid)
    steps = {st["name"]: st for st in v["steps"]}
    assert [st["name"] for st in v["steps"]] == list(wf.STEPS)
    assert all(st["status"] == "succeeded" and st["attempt"] == 1 for st in v["steps"])
    assert steps["check"]["output"]["mobility"] == 6  # eq. 3.1 for 3 RRR-S legs
    assert steps["check"]["output"]["workspace_volume_mm3"] > 0
    assert steps["plan"]["output"]["n_poses"] == 14 + 5 + 4
    assert len(steps["plan"]["output"]["calibration"][0]) == 6  # actuated joints only
    assert steps["collect"]["output"]["n_poses"] == {
        "calibration": 14,
        "end_effector": 5,
        "validation": 4,
    }
    # accuracy on held-out poses: the nominal model is mm off, the calibrated one is not
    acc = v["result"]["accuracy"]
    before = acc["before"]["tool_position_deviation_mm"]["rms"]
    after = acc["after"]["tool_position_deviation_mm"]["rms"]
    assert before > 1.0
    assert after < 1e-3 * before
    # the deployed version is the end-effector version, and the controller runs it
    cid = steps["configure"]["output"]["configuration_id"]
    vid = steps["end_effector"]["output"]["version_id"]
    assert v["result"]["version_id"] == vid
    with db.read() as s, s.begin():
        version = s.get(ModelVersion, vid)
        assert version is not None
        expected = codec.model_hash(
            codec.encode(Robot.from_dict(json.loads(version.robot_json)), f"v{version.number}")
        ).hex()
        aliases = {
            a.name: a.version_id
            for a in s.scalars(select(Alias).where(Alias.configuration_id == cid))
        }
        dep = s.get(Deployment, steps["deploy"]["output"]["deployment_id"])
        assert dep is not None and dep.status == "deployed"
    assert sim.active_hash() == expected == v["result"]["active_hash"]
    assert aliases == {"candidate": vid, "approved": vid, "deployed": vid}
    # the end-effector job started from the self-calibration version
    assert steps["end_effector"]["output"]["version"] == "v2"


def test_crash_after_a_step_resumes_without_repeating_it(
    db: Database, sim: ControllerSimHandle
) -> None:
    wid = _new(db, _body(_robot(db), sim))
    _crash(db, wid, crash_after="collect")
    steps = _steps(db, wid)
    assert steps["collect"]["status"] == "succeeded"
    assert steps["self_calibration"]["status"] == "pending"
    cid = steps["configure"]["output"]["configuration_id"]
    sessions_before = steps["collect"]["output"]["session_ids"]
    # the crashed runner still holds the lease: no second runner, no resume
    assert _run(db, wid) == "running"
    with db.transaction() as s, pytest.raises(Problem) as err:
        wf.resume(s, wid)
    assert err.value.status == 409 and "lease" in err.value.detail
    _expire_lease(db, wid)
    with db.transaction() as s:
        wf.resume(s, wid)
    assert _run(db, wid) == "succeeded"
    steps = _steps(db, wid)
    assert steps["collect"]["attempt"] == 1  # not collected again
    assert steps["collect"]["output"]["session_ids"] == sessions_before
    assert _count(db, MeasurementSession, configuration_id=cid) == 3
    assert _count(db, Configuration, robot_id=_view(db, wid)["robot_id"]) == 2  # initial + new


def test_crash_in_the_middle_of_a_step_reruns_it_once(
    db: Database, sim: ControllerSimHandle
) -> None:
    rid = _robot(db)
    wid = _new(db, _body(rid, sim))
    _crash(db, wid, crash_during="configure")
    steps = _steps(db, wid)
    assert steps["configure"]["status"] == "running"  # what a killed process leaves
    assert _count(db, Configuration, robot_id=rid) == 1  # rolled back with the step
    _expire_lease(db, wid)
    _crash(db, wid, crash_during="collect")  # claim of the abandoned workflow, crash in collect
    steps = _steps(db, wid)
    assert steps["configure"]["attempt"] == 2 and steps["configure"]["status"] == "succeeded"
    assert steps["collect"]["status"] == "running"
    cid = steps["configure"]["output"]["configuration_id"]
    assert _count(db, MeasurementSession, configuration_id=cid) == 0
    _expire_lease(db, wid)
    assert _run(db, wid) == "succeeded"
    assert _count(db, Configuration, robot_id=rid) == 2
    assert _count(db, MeasurementSession, configuration_id=cid) == 3
    assert _steps(db, wid)["collect"]["attempt"] == 2


def test_crash_during_deploy_pushes_the_same_deployment(
    db: Database, sim: ControllerSimHandle
) -> None:
    wid = _new(db, _body(_robot(db), sim))
    _crash(db, wid, crash_during="deploy")
    dep_id = _steps(db, wid)["deploy"]["output"]["deployment_id"]
    with db.read() as s, s.begin():
        d = s.get(Deployment, dep_id)
        assert d is not None and d.status == "pending"
        vid = d.version_id
    _expire_lease(db, wid)
    assert _run(db, wid) == "succeeded"
    assert _steps(db, wid)["deploy"]["output"]["deployment_id"] == dep_id
    assert _count(db, Deployment, version_id=vid) == 1


def test_manual_approval_waits_then_deploys(db: Database, sim: ControllerSimHandle) -> None:
    wid = _new(db, _body(_robot(db), sim, approval="manual"))
    assert _run(db, wid) == "awaiting-approval"
    v = _view(db, wid)
    steps = {st["name"]: st for st in v["steps"]}
    assert steps["approval"]["status"] == "waiting"
    assert steps["deploy"]["status"] == "pending"
    cid = steps["configure"]["output"]["configuration_id"]
    with db.read() as s, s.begin():
        names = set(s.scalars(select(Alias.name).where(Alias.configuration_id == cid)))
    assert names == {"candidate"}
    # running it again does not pass the approval
    with db.transaction() as s:
        s.get(Workflow, wid).status = "queued"  # type: ignore[union-attr]
    assert _run(db, wid) == "awaiting-approval"
    with db.transaction() as s:
        wf.approve(s, wid, Principal(1, "jdoe", Role.deployer), "checked the report")
    assert _run(db, wid) == "succeeded"
    steps = _steps(db, wid)
    assert steps["approval"]["output"]["approved_by"] == "jdoe"
    assert sim.active_hash() == steps["deploy"]["output"]["active_hash"]
    with db.transaction() as s, pytest.raises(Problem) as err:
        wf.approve(s, wid, WHO, None)
    assert err.value.status == 409


def test_validation_that_fails_the_acceptance_stops_before_deploying(
    db: Database, sim: ControllerSimHandle
) -> None:
    hash_before = sim.active_hash()
    body = _body(_robot(db), sim, acceptance={"max_tool_position_rms_mm": 1e-300})
    wid = _new(db, body)
    assert _run(db, wid) == "failed"
    v = _view(db, wid)
    steps = {st["name"]: st for st in v["steps"]}
    assert steps["validation"]["status"] == "failed"
    assert "limit 1e-300 mm" in steps["validation"]["error"]
    assert steps["validation"]["output"]["improved"] is True
    assert steps["validation"]["output"]["within_limit"] is False
    assert steps["deploy"]["status"] == "pending"
    assert v["error"].startswith("validation:")
    assert sim.active_hash() == hash_before


def test_unreachable_controller_fails_collect_and_resume_retries(
    db: Database, tmp_path: Path
) -> None:
    sock = tmp_path / "later.sock"
    body = _body(_robot(db), None, controller=f"hub://{sock}")
    wid = _new(db, body)
    assert _run(db, wid) == "failed"
    steps = _steps(db, wid)
    assert steps["collect"]["status"] == "failed"
    assert steps["plan"]["status"] == "succeeded"
    assert str(sock) in steps["collect"]["error"] or "connect" in steps["collect"]["error"].lower()
    with controller_sim(sock):
        with db.transaction() as s:
            wf.resume(s, wid)
        plan_out = steps["plan"]["output"]
        assert _run(db, wid) == "succeeded"
    steps = _steps(db, wid)
    assert steps["collect"]["attempt"] == 2
    assert steps["plan"]["attempt"] == 1 and steps["plan"]["output"] == plan_out


def test_bad_assembly_fails_configure_naming_the_field(
    db: Database, sim: ControllerSimHandle
) -> None:
    asm = copy.deepcopy(thesis_assembly())
    asm["legs"][1]["parts"][0]["axis"] = "+w"
    wid = _new(db, _body(_robot(db), sim, assembly=asm))
    assert _run(db, wid) == "failed"
    err = _steps(db, wid)["configure"]["error"]
    assert "legs[1].parts[0].axis" in err


def test_assembly_without_six_dof_is_refused_before_measuring(
    db: Database, sim: ControllerSimHandle
) -> None:
    asm = copy.deepcopy(thesis_assembly())
    # leg 1: the passive bend becomes actuated -> 7 actuated joints (redundant actuation)
    parts = asm["legs"][0]["parts"]
    k = next(i for i, p in enumerate(parts) if p["type"] == "bend")
    parts[k] = {"type": "revolute-actuator", "axis": parts[k]["axis"]}
    rid = _robot(db)
    wid = _new(db, _body(rid, sim, assembly=asm))
    assert _run(db, wid) == "failed"
    steps = _steps(db, wid)
    assert steps["configure"]["status"] == "failed"
    assert "7 actuated joints" in steps["configure"]["error"]
    assert "section 3.2" in steps["configure"]["error"]
    assert all(steps[n]["status"] == "pending" for n in wf.STEPS[1:])
    assert _count(db, Configuration, robot_id=rid) == 1


# ------------------------------------------------------------------ HTTP
@pytest.fixture
def http(app: Any) -> Iterator[tuple[TestClient, list[int]]]:
    dispatched: list[int] = []
    app.state.dispatch_workflow = dispatched.append
    with TestClient(app) as c:
        c.headers["Authorization"] = f"Bearer {ADMIN}"
        yield c, dispatched
    app.state.dispatch_workflow = None


def test_http_resource_start_inspect_resume(
    http: tuple[TestClient, list[int]], db: Database, sim: ControllerSimHandle
) -> None:
    c, dispatched = http
    body = _body(_robot(db), sim)
    r = c.post("/workflows/reconfigure", json=body, headers={"Idempotency-Key": "wf-1"})
    assert r.status_code == 202, r.text
    wid = r.json()["id"]
    assert r.headers["location"] == f"/workflows/{wid}"
    assert r.json()["status"] == "queued"
    assert [s["status"] for s in r.json()["steps"]] == ["pending"] * len(wf.STEPS)
    assert dispatched == [wid]
    again = c.post("/workflows/reconfigure", json=body, headers={"Idempotency-Key": "wf-1"})
    assert again.json()["id"] == wid and again.headers.get("idempotent-replayed") == "true"
    _crash(db, wid, crash_after="plan")
    got = c.get(f"/workflows/{wid}").json()
    assert got["status"] == "running" and got["current_step"] == "plan"
    assert c.post(f"/workflows/{wid}/resume").status_code == 409
    _expire_lease(db, wid)
    r = c.post(f"/workflows/{wid}/resume")
    assert r.status_code == 202 and r.json()["status"] == "queued"
    assert dispatched == [wid, wid]
    assert _run(db, wid) == "succeeded"
    got = c.get(f"/workflows/{wid}").json()
    assert got["status"] == "succeeded"
    WorkflowOut.model_validate(got)  # the documented answer (unknown fields refused)
    assert got["result"]["active_hash"] == sim.active_hash()
    listed = c.get("/workflows", params={"limit": 200}).json()["items"]
    assert wid in [w["id"] for w in listed]
    assert c.post(f"/workflows/{wid}/approve").status_code == 409
    assert c.get("/workflows/999999").status_code == 404


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"robot_id": "1"}, "robot_id"),
        ({"assembly": None}, "assembly"),
        ({"controller": ""}, "controller"),
        ({"tracker": "laser:at960"}, "tracker"),
        ({"plan": {"calibration_poses": 2}}, "plan.calibration_poses"),
        ({"plan": {"seed": -1}}, "plan.seed"),
        ({"approval": "later"}, "approval"),
        ({"acceptance": {"max_tool_position_rms_mm": -1}}, "acceptance.max_tool_position_rms_mm"),
        ({"colour": "red"}, "colour"),
        ({"plan": {"calibration_poses": 30, "speed": 1}}, "plan.speed"),
        ({"plan": [30]}, "plan"),
        ({"methods": {"self_calibration": "nonlinear", "other": "x"}}, "methods.other"),
        ({"label": "x" * 201}, "label"),
        ({"acceptance": {"max_tool_position_rms_mm": "1"}}, "acceptance.max_tool_position_rms_mm"),
    ],
)
def test_http_bad_body_names_the_field(
    http: tuple[TestClient, list[int]], change: dict[str, Any], field: str
) -> None:
    c, dispatched = http
    body = {
        "robot_id": 1,
        "assembly": thesis_assembly(),
        "controller": "hub:///tmp/x.sock",
    }
    body.update(change)
    r = c.post("/workflows/reconfigure", json=body)
    assert r.status_code == 422, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    assert r.json()["errors"][0]["field"] == field
    assert dispatched == []


def test_http_unknown_robot_and_roles(http: tuple[TestClient, list[int]]) -> None:
    c, _ = http
    body = {"robot_id": 987654, "assembly": thesis_assembly(), "controller": "hub:///tmp/x.sock"}
    assert c.post("/workflows/reconfigure", json=body).status_code == 404
    tok = c.post("/tokens", json={"name": "wf-viewer", "role": "viewer"}).json()["token"]
    r = c.post("/workflows/reconfigure", json=body, headers={"Authorization": f"Bearer {tok}"})
    assert r.status_code == 403  # starting one needs the operator role
    assert c.get("/workflows", headers={"Authorization": "Bearer nope"}).status_code == 401


def test_http_workflow_of_an_operator_waits_for_a_deployers_approval(
    http: tuple[TestClient, list[int]], db: Database, sim: ControllerSimHandle
) -> None:
    """Started without the deployer role, a workflow never deploys on its own (even with
    approval "auto"): it waits at the approval step, an operator's approval is refused, and
    the deploy step deploys as the deployer who approved."""
    c, dispatched = http
    tokens = {}
    for role in ("operator", "deployer"):
        r = c.post("/tokens", json={"name": f"wf-{role}-{next(_counter)}", "role": role})
        assert r.status_code == 201, r.text
        tokens[role] = (r.json()["id"], {"Authorization": f"Bearer {r.json()['token']}"})
    r = c.post("/workflows/reconfigure", json=_body(_robot(db), sim), headers=tokens["operator"][1])
    assert r.status_code == 202, r.text
    wid = r.json()["id"]
    assert dispatched[-1] == wid
    assert _run(db, wid) == "awaiting-approval"
    steps = _steps(db, wid)
    assert steps["approval"]["status"] == "waiting" and steps["deploy"]["status"] == "pending"
    cid = steps["configure"]["output"]["configuration_id"]
    vid = steps["validation"]["output"]["version_id"]
    assert _count(db, Deployment, version_id=vid) == 0
    assert _run(db, wid) == "awaiting-approval"  # advancing again does not pass it
    r = c.post(f"/workflows/{wid}/approve", headers=tokens["operator"][1])
    assert r.status_code == 403
    assert _view(db, wid)["status"] == "awaiting-approval"
    for bad, field in (({"reason": 5}, "reason"), ({"reason": "ok", "by": "me"}, "by")):
        r = c.post(f"/workflows/{wid}/approve", json=bad, headers=tokens["deployer"][1])
        assert r.status_code == 422 and r.json()["errors"][0]["field"] == field, r.text
    r = c.post(f"/workflows/{wid}/approve", json={"reason": "ok"}, headers=tokens["deployer"][1])
    assert r.status_code == 202, r.text
    assert r.json()["status"] == "queued" and dispatched[-1] == wid
    assert _run(db, wid) == "succeeded"
    steps = _steps(db, wid)
    assert steps["approval"]["output"]["approved_by_token_id"] == tokens["deployer"][0]
    with db.read() as s, s.begin():
        deps = list(s.scalars(select(Deployment).where(Deployment.version_id == vid)))
        aliases = {
            a.name: a.version_id
            for a in s.scalars(select(Alias).where(Alias.configuration_id == cid))
        }
    assert len(deps) == 1 and deps[0].status == "deployed"
    assert deps[0].created_by_id == tokens["deployer"][0]  # deployed as the approver
    assert aliases == {"candidate": vid, "approved": vid, "deployed": vid}
    assert sim.active_hash() == steps["deploy"]["output"]["active_hash"]


def test_steps_table_has_one_row_per_step(db: Database, sim: ControllerSimHandle) -> None:
    wid = _new(db, _body(_robot(db), sim))
    assert _count(db, WorkflowStep, workflow_id=wid) == len(wf.STEPS)
    assert wf.abandoned(db).count(wid) == 1  # queued: a restarted server would pick it up


def test_server_start_resumes_workflows_of_a_dead_runner(
    app: Any, db: Database, sim: ControllerSimHandle
) -> None:
    import os
    import socket
    import subprocess
    import sys

    dead = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"],
        capture_output=True,
        text=True,
        check=True,
    )
    wid = _new(db, _body(_robot(db), sim))
    live = _new(db, _body(_robot(db), sim))
    with db.transaction() as s:
        for w, owner in ((wid, int(dead.stdout)), (live, os.getpid())):
            row = s.get(Workflow, w)
            assert row is not None
            row.status = "running"
            row.lease_owner = f"workflow:{socket.gethostname()}:{owner}:1"
            row.lease_expires_at = dt.datetime.now(dt.UTC) + dt.timedelta(seconds=600)
    dispatched: list[int] = []
    app.state.dispatch_workflow = dispatched.append
    try:
        with TestClient(app):  # the lifespan start-up takes the dead runner's workflow back
            pass
    finally:
        app.state.dispatch_workflow = None
    assert wid in dispatched and live not in dispatched
    assert _view(db, wid)["status"] == "queued"
    assert _view(db, live)["status"] == "running"  # its runner (this process) still lives
    assert _run(db, wid) == "succeeded"
    with db.transaction() as s:  # leave nothing half-running for other tests
        row = s.get(Workflow, live)
        assert row is not None
        row.status, row.lease_owner, row.lease_expires_at = "failed", None, None


def test_drive_and_read_stays_on_the_assembly_mode_of_home() -> None:
    import numpy as np

    from calibration.metrics import leg_end_distance_errors
    from calibration.simulation import default_home, sample_poses
    from devices.powercube.sim import simulated_link, thesis_true_robot
    from kinematics.examples import thesis_robot
    from service.workflows.devices import drive_and_read
    from service.workflows.steps import nearest_order

    nominal = thesis_robot()
    act = nominal.actuated_mask
    _, q_home = default_home(nominal)
    _, q_plan = sample_poses(nominal, 12, 5)
    order = nearest_order(q_plan[:, act], q_home[act])
    idx = [int(np.argmin(np.linalg.norm(q_plan[:, act] - x, axis=1))) for x in order]
    with simulated_link() as link:
        link.gateway.move_to(q_home[act])
        q = drive_and_read(link.gateway, nominal, q_home[act], order)
    assert q.shape == (12, 9)
    np.testing.assert_allclose(q[:, act], order, atol=1e-6)  # float32 module positions
    # the readings close the loops of the true robot (eq. 5.34 residual ~ 0) ...
    assert np.abs(leg_end_distance_errors(thesis_true_robot(nominal), q)).max() < 1e-6
    # ... on the assembly mode of the plan: passive values within the size of the errors
    assert np.abs(q[:, ~act] - q_plan[idx][:, ~act]).max() < 0.3


def test_motion_steps_counts_the_moves_drive_and_read_makes() -> None:
    """The collect step's one deadline is sized from :func:`motion_steps`: it must count
    exactly the ``move_to`` calls of :func:`drive_and_read` (each at most MAX_STEP)."""
    import numpy as np

    from kinematics.examples import thesis_robot
    from service.workflows.devices import MAX_STEP, drive_and_read, motion_steps

    nominal = thesis_robot()
    n_act = int(np.sum(nominal.actuated_mask))
    rng = np.random.default_rng(3)
    start = rng.uniform(-0.2, 0.2, n_act)
    targets = start + rng.uniform(-0.5, 0.5, (4, n_act))
    targets[1] = targets[0]  # no motion at all is still one move

    class Recorder:
        def __init__(self) -> None:
            self.moves: list[np.ndarray] = []

        def move_to(self, q: np.ndarray) -> None:
            self.moves.append(np.asarray(q))

        def read_encoders(self) -> None:
            pass

        def read_joints(self) -> np.ndarray:
            return np.zeros(nominal.n_joints)

    gw = Recorder()
    drive_and_read(gw, nominal, start, targets)
    steps = motion_steps(nominal, start, targets)
    assert steps[1] == 1 and len(gw.moves) == sum(steps)
    path = np.vstack([start[None, :], *gw.moves])
    assert np.abs(np.diff(path, axis=0)).max() <= MAX_STEP["revolute"] + 1e-12


@pytest.mark.parametrize(
    ("methods", "poses", "need"),
    [({}, 13, 14), ({"self_calibration": "linear-distance"}, 21, 22)],
)
def test_http_plan_with_too_few_calibration_poses_is_refused(
    http: tuple[TestClient, list[int]],
    db: Database,
    methods: dict[str, str],
    poses: int,
    need: int,
) -> None:
    """docs/chaos.md finding 4: the workflow used to collect, then fail at self_calibration,
    and make another failed job on every resume."""
    c, dispatched = http
    before, sent = _count(db, Workflow), len(dispatched)  # (start-up resumes queued ones)
    plan = {**PLAN, "calibration_poses": poses}
    body = _body(_robot(db), None, controller="hub:///tmp/x.sock", plan=plan, methods=methods)
    r = c.post("/workflows/reconfigure", json=body)
    assert r.status_code == 422, r.text
    err = r.json()["errors"][0]
    assert err["field"] == "plan.calibration_poses"
    assert f"{poses} poses give" in err["reason"]
    assert f"at least {need} poses are needed" in err["reason"]
    assert len(dispatched) == sent and _count(db, Workflow) == before
    body["plan"]["calibration_poses"] = need  # the minimum itself is accepted
    r = c.post("/workflows/reconfigure", json=body)
    assert r.status_code == 202, r.text
