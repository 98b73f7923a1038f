"""Deployments and collections through the PowerCube gateway, against controller simulators.

The controller runs in-process on a fresh python-can ``virtual`` channel (the
service opens its own gateway with ``virtual://CHANNEL``) and, once, as a real
``parcal controller-sim`` subprocess behind the cross-process hub. The true
robot is the thesis robot with the Table 6.1-6.2 errors; the initially active
model is the nominal one. The expected model hashes are computed here from the
codec, the expected tool poses from :func:`kinematics.fk.forward_sensor`
(independent of the controller's own rigid fit).
"""

from __future__ import annotations

import copy
import json
import os
import signal
import subprocess
import sys
import tempfile
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from sqlalchemy import select

from devices.powercube import codec
from devices.powercube.controller_sim import ControllerSim
from devices.powercube.sim import home_joints, thesis_true_robot
from devices.powercube.transport import open_virtual_bus
from kinematics.examples import thesis_robot
from kinematics.fk import forward_sensor
from kinematics.robot import Robot
from service.audit.models import AuditEvent
from service.auth.models import Role
from service.deployments import service as dsvc
from service.deployments.schemas import CollectionOut, DeploymentOut
from tests.service.conftest import Api, Backend, make_robot, robot_doc

PARCAL = str(Path(sys.executable).with_name("parcal"))


@pytest.fixture(autouse=True)
def _generous_deadline(monkeypatch: pytest.MonkeyPatch) -> None:
    """Deployments and collections here must end deployed / done on a loaded host too:
    a generous deadline (tests about the deadline inject their own)."""
    monkeypatch.setenv("PARCAL_DEPLOY_DEADLINE_S", "120")
    monkeypatch.setenv("PARCAL_COLLECT_DEADLINE_S", "300")


@dataclass
class Controller:
    sim: ControllerSim
    url: str

    @property
    def active_hash(self) -> str:
        return self.sim.active.hash.hex()


@contextmanager
def virtual_controller() -> Iterator[Controller]:
    nominal = thesis_robot()
    true = thesis_true_robot(nominal)
    home = home_joints(nominal)
    channel = f"dep-{uuid.uuid4().hex[:10]}"
    bus = open_virtual_bus(channel)
    sim = ControllerSim(
        bus,
        true,
        nominal,
        q_act0=home[nominal.actuated_mask],
        q_passive0=home[nominal.passive_mask],
    ).start()
    try:
        yield Controller(sim, f"virtual://{channel}")
    finally:
        sim.stop()
        bus.shutdown()


@pytest.fixture
def controller() -> Iterator[Controller]:
    with virtual_controller() as c:
        yield c


@pytest.fixture
def sync(backend: Backend) -> Iterator[Backend]:
    """Run dispatched deployments / collections synchronously (the worker's function)."""
    app = backend.app
    saved = (
        getattr(app.state, "dispatch_deployment", None),
        getattr(app.state, "dispatch_collection", None),
    )
    db = backend.db
    app.state.dispatch_deployment = lambda i: dsvc.run_deployment(db.write, i)
    app.state.dispatch_collection = lambda i: dsvc.run_collection(db.write, i)
    yield backend
    app.state.dispatch_deployment, app.state.dispatch_collection = saved


def true_model() -> Robot:
    return thesis_true_robot(thesis_robot())


def import_version(api: Api, cid: int, robot: dict[str, Any]) -> dict[str, Any]:
    r = api.post(f"/configurations/{cid}/versions", json={"robot": robot, "note": "test"})
    assert r.status_code == 201, r.text
    body: dict[str, Any] = r.json()
    return body


def expected_hash(api: Api, version_id: int) -> str:
    """SHA-256 of the PCRM blob of the stored version (its export), labelled ``v<number>``."""
    v = api.get(f"/versions/{version_id}").json()
    doc = api.get(f"/versions/{version_id}/export").json()
    return codec.model_hash(codec.encode(Robot.from_dict(doc), f"v{v['number']}")).hex()


def deploy(api: Api, cid: int, version: str, url: str, **extra: Any) -> dict[str, Any]:
    r = api.post(
        f"/configurations/{cid}/deployments",
        json={"version": version, "controller": url, **extra},
    )
    assert r.status_code == 202, r.text
    assert r.headers["location"] == f"/deployments/{r.json()['id']}"
    got = api.get(r.headers["location"])
    assert got.status_code == 200, got.text
    body: dict[str, Any] = got.json()
    return body


def audit(backend: Backend, resource: str) -> list[AuditEvent]:
    with backend.db.read() as s:
        return list(
            s.scalars(
                select(AuditEvent).where(AuditEvent.resource == resource).order_by(AuditEvent.id)
            )
        )


def swapped_layout() -> dict[str, Any]:
    """The true model with leg 1's first two actuated flags swapped (6 actuated joints)."""
    doc = true_model().to_dict()
    doc["legs"][0]["dyads"][0]["actuated"] = False
    doc["legs"][0]["dyads"][1]["actuated"] = True
    return doc


# ---------------------------------------------------------------- deploy
def test_deployment_is_verified_and_moves_the_tool_as_the_model_predicts(
    sync: Backend, controller: Controller
) -> None:
    api = sync.as_("deployer")
    _, cid = make_robot(api)
    doc = true_model().to_dict()
    v = import_version(api, cid, doc)
    initial = controller.active_hash
    tool_before = controller.sim.tool_pose()

    d = deploy(api, cid, "v1", controller.url)

    assert d["status"] == "deployed", d
    assert d["attempts"] >= 1
    assert d["nack_reason"] is None
    want = expected_hash(api, v["id"])
    assert d["model_hash"] == want
    assert d["active_hash"] == want == controller.active_hash
    assert d["previous_hash"] == initial != want
    assert d["transfer_id"] == d["id"] and d["version_label"] == "v1"
    assert controller.sim.active.version == "v1"
    # The controller's tool pose is where the deployed model puts it at the controller's
    # own readings (our FK, not the controller's), and it moved by millimetres.
    q = controller.sim.joint_values()
    model = true_model()
    T_pred = model.T_world_base @ forward_sensor(model, q[None]).T_base_platform[0]
    T_pred = T_pred @ model.T_platform_tool
    np.testing.assert_allclose(controller.sim.tool_pose(), T_pred, atol=1e-9)
    out = d["outcome"]
    np.testing.assert_allclose(np.array(out["tool_after"]), T_pred, atol=1e-9)
    np.testing.assert_allclose(np.array(out["tool_before"]), tool_before, atol=1e-9)
    np.testing.assert_allclose(np.array(out["q"]), q, atol=1e-12)
    assert out["tool_error_mm"] < 1e-9 and out["tool_error_rad"] < 1e-9
    change = float(np.linalg.norm(T_pred[:3, 3] - tool_before[:3, 3]))
    assert change > 0.5  # the thesis errors move the tool by millimetres
    assert out["tool_change_mm"] == pytest.approx(change, rel=1e-9)

    # the deployed alias follows, and every step is audited
    alias = api.get(f"/configurations/{cid}/aliases/deployed").json()
    assert alias["version_id"] == v["id"]
    actions = [e.action for e in audit(sync, f"deployments/{d['id']}")]
    assert actions == ["deployment.finish"]
    created = [
        e
        for e in audit(sync, f"versions/{v['id']}")
        if e.action == "deployment.create"
        and json.loads(e.details_json)["deployment_id"] == d["id"]
    ]
    assert len(created) == 1
    moves = audit(sync, f"configurations/{cid}/aliases/deployed")
    assert [json.loads(m.details_json)["to_version_id"] for m in moves] == [v["id"]]

    # a second delivery of the same deployment changes nothing
    n = len(controller.sim.activation_log)
    assert dsvc.run_deployment(sync.db.write, d["id"]) == "deployed"
    assert len(controller.sim.activation_log) == n
    assert api.get(f"/deployments/{d['id']}").json()["attempts"] == d["attempts"]


def test_rejected_model_keeps_the_previous_one_and_shows_the_reason(
    sync: Backend, controller: Controller
) -> None:
    api = sync.as_("deployer")
    _, cid = make_robot(api)
    good = import_version(api, cid, true_model().to_dict())
    first = deploy(api, cid, "v1", controller.url)
    assert first["status"] == "deployed"
    good_hash = controller.active_hash
    tool = controller.sim.tool_pose()

    bad = import_version(api, cid, swapped_layout())  # valid kinematics, wrong wiring
    d = deploy(api, cid, f"v{bad['number']}", controller.url)

    assert d["status"] == "rejected", d
    assert d["nack_reason"] == "LAYOUT"
    assert "joint 0" in d["detail"] and "actuated" in d["detail"]
    assert d["attempts"] == 1  # a final NACK is not retried
    assert d["active_hash"] == good_hash == d["previous_hash"] == controller.active_hash
    assert d["model_hash"] == expected_hash(api, bad["id"]) != good_hash
    np.testing.assert_allclose(controller.sim.tool_pose(), tool, atol=1e-12)
    assert "tool_after" not in d["outcome"]
    alias = api.get(f"/configurations/{cid}/aliases/deployed").json()
    assert alias["version_id"] == good["id"]  # not moved
    (fin,) = audit(sync, f"deployments/{d['id']}")
    det = json.loads(fin.details_json)
    assert (det["status"], det["nack_reason"]) == ("rejected", "LAYOUT")
    listed = api.get(f"/deployments?configuration_id={cid}&status=rejected").json()["items"]
    assert [x["id"] for x in listed] == [d["id"]]


@pytest.mark.parametrize(
    ("change", "reason"),
    [("twist", "BAD_TWIST"), ("modules", "MODULE_COUNT")],
)
def test_models_refused_at_the_codec_level_are_rejected(
    sqlite_backend: Backend, controller: Controller, change: str, reason: str
) -> None:
    """Versions the API would refuse (stored by other means) are refused by the controller."""
    from service.auth.service import Principal
    from service.versions.service import create_version, get_version

    b = sqlite_backend
    _, cid = make_robot(b.as_("admin"))
    doc = copy.deepcopy(robot_doc())
    if change == "twist":
        doc["legs"][1]["dyads"][2]["twist"] = [0.0, 0.0, 0.0, 0.0, 0.0, 2.0]
    else:
        doc["legs"][2]["dyads"][1]["actuated"] = True  # 7 actuated joints, 6 modules
    who = Principal(1, "test-admin", Role.admin)
    with b.db.transaction() as s:
        v = create_version(s, cid, Robot.from_dict(doc), method="import", created_by_id=1)
        d = dsvc.create_deployment(s, get_version(s, v.id), controller.url, who)
        did = d.id
    before = controller.active_hash
    assert dsvc.run_deployment(b.db.write, did) == "rejected"
    got = b.as_("viewer").get(f"/deployments/{did}").json()
    assert got["nack_reason"] == reason
    assert got["active_hash"] == before == controller.active_hash


def test_deploying_needs_the_deployer_role(sync: Backend, controller: Controller) -> None:
    admin = sync.as_("admin")
    _, cid = make_robot(admin)
    v = import_version(admin, cid, true_model().to_dict())
    for role in ("viewer", "operator"):
        api = sync.as_(role)
        r = api.post(
            f"/configurations/{cid}/deployments",
            json={"version": "v1", "controller": controller.url},
        )
        assert r.status_code == 403, r.text
        assert r.headers["content-type"].startswith("application/problem+json")
        assert "deployer" in r.json()["detail"]
        r2 = api.post(f"/versions/{v['id']}/deployments", json={"controller": controller.url})
        assert r2.status_code == 403, r2.text
        # the registry's route refuses with the same problem as the configuration's route
        same = ("type", "title", "status", "detail")
        assert {k: r2.json()[k] for k in same} == {k: r.json()[k] for k in same}
        r = api.put(f"/configurations/{cid}/aliases/deployed", json={"version": "v1"})
        assert r.status_code == 403, r.text
    assert api.get(f"/deployments?version_id={v['id']}").json()["items"] == []
    assert controller.sim.activation_log == []
    # the domain function refuses too (a worker or script cannot bypass the role)
    from service.auth.service import Principal
    from service.problems import Problem
    from service.versions.service import get_version

    with sync.db.transaction() as s, pytest.raises(Problem) as exc:
        dsvc.create_deployment(
            s, get_version(s, v["id"]), controller.url, Principal(9, "op", Role.operator)
        )
    assert exc.value.status == 403


def test_registry_route_runs_the_same_deployment(sync: Backend, controller: Controller) -> None:
    api = sync.as_("deployer")
    _, cid = make_robot(api)
    doc = true_model().to_dict()
    v = import_version(api, cid, doc)
    r = api.post(f"/versions/{v['id']}/deployments", json={"controller": controller.url})
    assert r.status_code == 202, r.text
    d = api.get(r.headers["location"]).json()
    assert d["status"] == "deployed", d
    assert d["active_hash"] == expected_hash(api, v["id"]) == controller.active_hash


def test_deployment_bad_input(sync: Backend, controller: Controller) -> None:
    api = sync.as_("deployer")
    _, cid = make_robot(api)
    import_version(api, cid, true_model().to_dict())
    url = f"/configurations/{cid}/deployments"
    cases: list[tuple[dict[str, Any], str]] = [
        ({"version": "v1", "controller": "cell-3"}, "controller"),
        ({"version": "v1", "controller": "hub://10.0.0.1:5000"}, "controller"),
        ({"version": "v1"}, "controller"),  # no PARCAL_CONTROLLER_URL in the test settings
        ({"controller": controller.url}, "version"),
        ({"version": True, "controller": controller.url}, "version"),
        ({"version": "v1", "controller": controller.url, "move_alias": "yes"}, "move_alias"),
        ({"version": "v1", "controller": controller.url, "target": 1}, "target"),
    ]
    for body, field in cases:
        r = api.post(url, json=body)
        assert r.status_code == 422, (body, r.text)
        assert r.json()["errors"][0]["field"] == field, r.json()
    # the registry's route checks the controller address the same way (one service)
    vid = api.get(f"/configurations/{cid}/versions").json()["items"][0]["id"]
    for ctl in ("cell-3", "hub://10.0.0.1:5000", None, 7):
        r = api.post(f"/versions/{vid}/deployments", json={"controller": ctl})
        assert r.status_code == 422, (ctl, r.text)
        assert r.json()["errors"][0]["field"] == "controller", r.json()
    assert api.post(url, json={"version": "v9", "controller": controller.url}).status_code == 404
    assert api.get(f"/deployments?configuration_id={cid}").json()["items"] == []
    assert api.get("/deployments?status=bogus").status_code == 422
    assert controller.sim.activation_log == []


def test_unreachable_controller_fails_with_the_reason(sqlite_backend: Backend) -> None:
    b = sqlite_backend
    api = b.as_("deployer")
    _, cid = make_robot(api)
    import_version(api, cid, true_model().to_dict())
    sock = os.path.join(tempfile.gettempdir(), f"parcal-none-{uuid.uuid4().hex}.sock")
    r = api.post(
        f"/configurations/{cid}/deployments", json={"version": "v1", "controller": f"hub://{sock}"}
    )
    did = r.json()["id"]
    with pytest.raises(dsvc.DeploymentRetry):
        dsvc.run_deployment(b.db.write, did, final=False)
    assert api.get(f"/deployments/{did}").json()["status"] == "pending"  # back for a retry
    assert dsvc.run_deployment(b.db.write, did, final=True) == "failed"
    d = api.get(f"/deployments/{did}").json()
    # one message for every connection failure (the reason is in the server log only)
    assert d["status"] == "failed" and d["detail"] == dsvc.UNREACHABLE
    assert d["active_hash"] is None


# ---------------------------------------------------------------- collections
def test_planned_collection_stores_an_immutable_session(
    sync: Backend, controller: Controller
) -> None:
    api = sync.as_("operator")
    _, cid = make_robot(api)
    r = api.post(
        f"/configurations/{cid}/collections",
        json={"plan": {"n_poses": 4, "seed": 3}, "controller": controller.url},
    )
    assert r.status_code == 202, r.text
    c = api.get(r.headers["location"] + "?poses=true").json()
    assert c["status"] == "done", c
    assert c["plan_source"] == "sampled" and c["n_poses"] == 4
    plan = np.array(c["poses"])
    nominal = thesis_robot()
    assert plan.shape == (4, int(nominal.actuated_mask.sum()))

    sid = c["session_id"]
    meta = api.get(f"/sessions/{sid}").json()
    assert meta["configuration_id"] == cid and meta["n_poses"] == 4
    assert meta["kind"] == "self-calibration"
    doc = api.get(f"/sessions/{sid}/document").json()
    jv = doc["joint_values"]
    assert len(jv) == 4
    assert all([len(leg) for leg in pose] == [3, 3, 3] for pose in jv)
    q = np.array([nominal.flatten_q(pose) for pose in jv])
    # the modules reached the plan (float32 positions on the wire) ...
    np.testing.assert_allclose(q[:, nominal.actuated_mask], plan, atol=1e-6)
    # ... and the encoders close the TRUE robot's loops: its leg ends form the platform
    true = true_model()
    ends = true.leg_end_positions(q)
    P = true.platform_points
    for i, k in [(0, 1), (0, 2), (1, 2)]:
        np.testing.assert_allclose(
            np.linalg.norm(ends[:, i] - ends[:, k], axis=-1),
            np.linalg.norm(P[i] - P[k]),
            atol=1e-6,
        )
    assert api.put(f"/sessions/{sid}", json=doc).status_code == 409
    assert api.delete(f"/sessions/{sid}").status_code == 409
    assert [e.action for e in audit(sync, f"collections/{c['id']}")] == [
        "collection.create",
        "collection.finish",
    ]
    listed = api.get(f"/collections?configuration_id={cid}").json()["items"]
    assert [x["id"] for x in listed] == [c["id"]]


def test_explicit_collection_and_bad_plans(sync: Backend, controller: Controller) -> None:
    api = sync.as_("operator")
    _, cid = make_robot(api)
    home = home_joints(thesis_robot())[thesis_robot().actuated_mask]
    poses = [(home + d).tolist() for d in (0.0, 0.02, -0.02)]
    r = api.post(
        f"/configurations/{cid}/collections", json={"poses": poses, "controller": controller.url}
    )
    assert r.status_code == 202, r.text
    c = api.get(r.headers["location"]).json()
    assert c["status"] == "done" and c["plan_source"] == "explicit", c
    CollectionOut.model_validate(api.get(r.headers["location"] + "?poses=true").json())
    doc = api.get(f"/sessions/{c['session_id']}/document").json()
    q = np.array([thesis_robot().flatten_q(p) for p in doc["joint_values"]])
    np.testing.assert_allclose(q[:, thesis_robot().actuated_mask], poses, atol=1e-6)

    url = f"/configurations/{cid}/collections"
    bad: list[tuple[dict[str, Any], str]] = [
        ({"controller": controller.url}, "poses"),
        ({"poses": poses, "plan": {"n_poses": 2}, "controller": controller.url}, "poses"),
        ({"poses": [[0.1] * 5], "controller": controller.url}, "poses[0]"),
        ({"poses": [[*poses[0][:5], 99.0]], "controller": controller.url}, "poses[0][5]"),
        ({"poses": [[*poses[0][:5], "x"]], "controller": controller.url}, "poses[0][5]"),
        ({"plan": {"n_poses": 0}, "controller": controller.url}, "plan.n_poses"),
        ({"plan": {"n_poses": 2, "seed": -1}, "controller": controller.url}, "plan.seed"),
        ({"plan": {"n_poses": 2, "speed": 1}, "controller": controller.url}, "plan.speed"),
        ({"plan": {"n_poses": 2}, "controller": "somewhere"}, "controller"),
        ({"plan": {"n_poses": 2}, "controller": controller.url, "x": 1}, "x"),
    ]
    for body, field in bad:
        r = api.post(url, json=body)
        assert r.status_code == 422, (body, r.text)
        assert r.json()["errors"][0]["field"] == field, (body, r.json())
    assert sync.as_("viewer").post(url, json={"plan": {"n_poses": 2}}).status_code == 403
    assert len(api.get(f"/collections?configuration_id={cid}").json()["items"]) == 1


# ---------------------------------------------------------------- cross-process
def test_deploy_to_a_controller_sim_process_over_the_hub(sqlite_backend: Backend) -> None:
    """The service's own gateway talks to ``parcal controller-sim`` in another process."""
    b = sqlite_backend
    api = b.as_("deployer")
    _, cid = make_robot(api)
    good = import_version(api, cid, true_model().to_dict())
    import_version(api, cid, swapped_layout())
    with tempfile.TemporaryDirectory() as d:
        sock = os.path.join(d, "pc.sock")
        proc = subprocess.Popen(
            [
                PARCAL,
                "controller-sim",
                "--socket",
                sock,
                "--bitrate",
                "1000000",
                "--errors",
                "thesis",
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            start_new_session=True,
        )
        try:
            assert proc.stdout is not None
            line = proc.stdout.readline()
            assert line.startswith("parcal controller-sim: ready on"), line
            url = f"hub://{sock}"
            ids = []
            for ref in ("v1", "v2"):
                r = api.post(
                    f"/configurations/{cid}/deployments", json={"version": ref, "controller": url}
                )
                assert r.status_code == 202, r.text
                ids.append(r.json()["id"])
                dsvc.run_deployment(b.db.write, ids[-1])
            ok, rejected = (api.get(f"/deployments/{i}").json() for i in ids)
            assert ok["status"] == "deployed", ok
            assert ok["active_hash"] == expected_hash(api, good["id"])
            assert ok["outcome"]["tool_error_mm"] < 1e-6
            assert ok["outcome"]["tool_change_mm"] > 0.5
            assert rejected["status"] == "rejected" and rejected["nack_reason"] == "LAYOUT"
            assert rejected["active_hash"] == ok["active_hash"]
            # and the controller process itself reports the first model as active
            from devices.powercube.gateway import Gateway
            from devices.powercube.hub import HubBus

            bus = HubBus(sock)
            try:
                with Gateway(bus, thesis_robot()) as gw:
                    active = gw.query_active()
            finally:
                bus.shutdown()
            assert (active.hash, active.version) == (ok["active_hash"], "v1")
        finally:
            os.killpg(proc.pid, signal.SIGTERM)
            proc.wait(10)


# ---------------------------------------------------------------- leases, faults, defaults
def test_lease_takeover_and_fenced_outcome(sqlite_backend: Backend, controller: Controller) -> None:
    """A worker that died mid-push is taken over after its lease; its late write is dropped."""
    import datetime as dt

    from service.db import utcnow
    from service.deployments.models import Deployment

    b = sqlite_backend
    api = b.as_("deployer")
    _, cid = make_robot(api)
    import_version(api, cid, true_model().to_dict())
    r = api.post(
        f"/configurations/{cid}/deployments", json={"version": "v1", "controller": controller.url}
    )
    did = r.json()["id"]
    with b.db.transaction() as s:  # worker A claims it and dies
        assert dsvc._claim(s, Deployment, did, "pushing", "worker-A", 60.0)
    # B's delivery while A's lease runs: nothing happens
    assert dsvc.run_deployment(b.db.write, did, owner="worker-B") == "pushing"
    assert controller.sim.activation_log == []
    with b.db.transaction() as s:
        d = s.get(Deployment, did)
        assert d is not None and d.lease_owner == "worker-A"
        d.lease_expires_at = utcnow() - dt.timedelta(seconds=1)
    assert dsvc.run_deployment(b.db.write, did, owner="worker-B") == "deployed"
    # A wakes up and tries to write "failed": fenced out, the record keeps B's outcome
    late = dsvc._finish_deployment(
        b.db.write, did, "worker-A", "failed", "late", {"attempts": 9}, {}, cid, 0
    )
    assert late == "deployed"
    got = api.get(f"/deployments/{did}").json()
    assert got["status"] == "deployed" and got["detail"] == "ACK"
    DeploymentOut.model_validate(got)  # the documented answer (unknown fields refused)
    assert got["attempts"] == 1 and got["active_hash"] == controller.active_hash
    assert got["tries"] == 2  # A's claim and B's
    assert len(controller.sim.activation_log) == 1
    with b.db.read() as s:
        d = s.get(Deployment, did)
        assert d is not None and d.tries == 2 and d.lease_owner is None


def test_deployment_over_a_lossy_link(sqlite_backend: Backend) -> None:
    """Frames lost both ways: the gateway retransmits; the record shows the rounds it took."""
    from contextlib import nullcontext

    from devices.powercube.faults import FaultConfig
    from devices.powercube.sim import simulated_link

    b = sqlite_backend
    api = b.as_("deployer")
    _, cid = make_robot(api)
    v = import_version(api, cid, true_model().to_dict())
    r = api.post(
        f"/configurations/{cid}/deployments",
        json={"version": "v1", "controller": "virtual://lossy"},
    )
    did = r.json()["id"]
    faults = FaultConfig(drop=0.05, seed=7)
    with simulated_link(
        controller_faults=faults, gateway_faults=FaultConfig(drop=0.05, seed=8)
    ) as link:
        status = dsvc.run_deployment(
            b.db.write, did, lambda url, layout: nullcontext(link.gateway), deadline_s=120.0
        )
        active = link.controller.active.hash.hex()
    d = api.get(f"/deployments/{did}").json()
    assert status == d["status"] == "deployed", d
    assert d["active_hash"] == active == expected_hash(api, v["id"])
    assert d["outcome"]["rounds"] >= 2  # the first round lost chunks
    assert d["outcome"]["bytes_sent"] > 1700


def test_controller_default_from_settings(
    sync: Backend, controller: Controller, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(sync.app.state.settings, "controller_url", controller.url)
    api = sync.as_("deployer")
    _, cid = make_robot(api)
    import_version(api, cid, true_model().to_dict())
    r = api.post(f"/configurations/{cid}/deployments", json={"version": "v1"})
    assert r.status_code == 202, r.text
    d = api.get(r.headers["location"]).json()
    assert d["controller"] == controller.url and d["status"] == "deployed", d
    # Idempotency-Key: the retry replays the first answer and pushes nothing new
    h = {"Idempotency-Key": f"k-{uuid.uuid4().hex}"}
    r1 = api.post(f"/configurations/{cid}/deployments", json={"version": "v1"}, headers=h)
    n = len(controller.sim.activation_log)
    r2 = api.post(f"/configurations/{cid}/deployments", json={"version": "v1"}, headers=h)
    assert r1.status_code == r2.status_code == 202
    assert r1.json()["id"] == r2.json()["id"]
    assert len(controller.sim.activation_log) == n


def test_collection_with_a_module_fault_fails_and_stores_nothing(sqlite_backend: Backend) -> None:
    from devices.powercube.module_sim import ModuleFault

    b = sqlite_backend
    api = b.as_("operator")
    _, cid = make_robot(api)
    nominal = thesis_robot()
    home = home_joints(nominal)
    channel = f"tow-{uuid.uuid4().hex[:8]}"
    bus = open_virtual_bus(channel)
    sim = ControllerSim(
        bus,
        true_model(),
        nominal,
        q_act0=home[nominal.actuated_mask],
        q_passive0=home[nominal.passive_mask],
        module_faults={3: ModuleFault(tow_error=True)},
    ).start()
    try:
        target = home[nominal.actuated_mask] + 0.05
        r = api.post(
            f"/configurations/{cid}/collections",
            json={"poses": [target.tolist()], "controller": f"virtual://{channel}"},
        )
        cid_ = r.json()["id"]
        assert dsvc.run_collection(b.db.write, cid_) == "failed"
    finally:
        sim.stop()
        bus.shutdown()
    c = api.get(f"/collections/{cid_}").json()
    assert c["status"] == "failed" and c["session_id"] is None
    assert "module 3" in c["detail"] and "TOW_ERROR" in c["detail"], c["detail"]
    assert api.get(f"/configurations/{cid}/sessions").json()["items"] == []


def test_one_deadline_for_the_run_and_an_unverified_push_is_retried(
    sqlite_backend: Backend, controller: Controller
) -> None:
    """The controller answers queries but never COMMIT: the run ends at its deadline with
    the reason; not final, it goes back to pending, and the retry (same transfer id) deploys
    once the controller answers again, with a single activation."""
    import time

    from devices.powercube import app_protocol as ap

    b = sqlite_backend
    api = b.as_("deployer")
    _, cid = make_robot(api)
    v = import_version(api, cid, true_model().to_dict())
    r = api.post(
        f"/configurations/{cid}/deployments", json={"version": "v1", "controller": controller.url}
    )
    did = r.json()["id"]
    sim = controller.sim
    handle = sim._handle
    sim._handle = lambda mtype, ident, body: (  # type: ignore[method-assign]
        None if mtype == ap.MsgType.COMMIT else handle(mtype, ident, body)
    )
    t0 = time.monotonic()
    with pytest.raises(dsvc.DeploymentRetry, match="not verified"):
        dsvc.run_deployment(b.db.write, did, final=False, deadline_s=5.0)
    assert 4.0 < time.monotonic() - t0 < 120.0  # it used its deadline, then gave up
    assert api.get(f"/deployments/{did}").json()["status"] == "pending"
    sim._handle = handle  # type: ignore[method-assign]
    assert dsvc.run_deployment(b.db.write, did, final=False, deadline_s=30.0) == "deployed"
    d = api.get(f"/deployments/{did}").json()
    assert d["tries"] == 2 and d["active_hash"] == expected_hash(api, v["id"])
    assert len(sim.activation_log) == 1
    # final: the same silence ends "failed", with the reason and the active model (another
    # version: the same model again would be found active and count as verified)
    import_version(api, cid, thesis_robot().to_dict())
    r = api.post(
        f"/configurations/{cid}/deployments", json={"version": "v2", "controller": controller.url}
    )
    did2 = r.json()["id"]
    sim._handle = lambda mtype, ident, body: (  # type: ignore[method-assign]
        None if mtype == ap.MsgType.COMMIT else handle(mtype, ident, body)
    )
    assert dsvc.run_deployment(b.db.write, did2, final=True, deadline_s=5.0) == "failed"
    d2 = api.get(f"/deployments/{did2}").json()
    assert d2["detail"].startswith("not verified after") and "COMMIT" in d2["detail"], d2
    assert d2["active_hash"] == d["active_hash"]  # the previous model is still active
    assert len(sim.activation_log) == 1


# ---------------------------------------------------------------- broker outage
def closed_port() -> int:
    import socket

    with socket.socket() as s:  # bound and closed again: nothing listens there
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
    return port


def test_broker_outage_answers_202_and_the_sweep_runs_the_records_later(
    sqlite_backend: Backend, controller: Controller
) -> None:
    """The record is the system of record: a send the broker refuses is logged, the
    request answers 202 with the pending record, and the worker sweep runs it later."""
    from celery import Celery

    from workers.deploy_tasks import RUN_COLLECTION, RUN_DEPLOYMENT, sweep

    b = sqlite_backend
    broker = Celery("refused", broker=f"redis://127.0.0.1:{closed_port()}/0")
    broker.conf.broker_connection_retry = False
    app = b.app
    saved = (
        getattr(app.state, "dispatch_deployment", None),
        getattr(app.state, "dispatch_collection", None),
    )
    app.state.dispatch_deployment = lambda i: broker.send_task(
        RUN_DEPLOYMENT, args=[i], retry=False
    )
    app.state.dispatch_collection = lambda i: broker.send_task(
        RUN_COLLECTION, args=[i], retry=False
    )
    try:
        from kombu.exceptions import OperationalError

        with pytest.raises(OperationalError):  # the broker really refuses
            app.state.dispatch_deployment(0)
        api = b.as_("deployer")
        _, cid = make_robot(api)
        v = import_version(api, cid, true_model().to_dict())
        made = [
            api.post(
                f"/configurations/{cid}/deployments",
                json={"version": "v1", "controller": controller.url},
            ),
            api.post(f"/versions/{v['id']}/deployments", json={"controller": controller.url}),
        ]
        col = b.as_("operator").post(
            f"/configurations/{cid}/collections",
            json={"poses": [[0.0] * 6], "controller": controller.url},
        )
        for r in [*made, col]:
            assert r.status_code == 202, r.text
            assert r.json()["status"] == "pending"
            assert api.get(r.headers["location"]).json()["status"] == "pending"
    finally:
        app.state.dispatch_deployment, app.state.dispatch_collection = saved
    assert controller.sim.activation_log == []

    def run_deployment(i: int) -> None:
        dsvc.run_deployment(b.db.write, i)

    def run_collection(i: int) -> None:
        dsvc.run_collection(b.db.write, i)

    found = sweep(b.db, run_deployment, run_collection)
    # the backend is shared by the module's tests: other pending records may be swept too
    assert {r.json()["id"] for r in made} <= set(found["deployments"])
    assert col.json()["id"] in found["collections"]
    for r in made:
        assert api.get(r.headers["location"]).json()["status"] == "deployed"
    assert api.get(col.headers["location"]).json()["status"] == "done"


# ---------------------------------------------------------------- lease from settings, heartbeat
def new_deployment(b: Backend, controller: Controller) -> tuple[int, int]:
    api = b.as_("deployer")
    _, cid = make_robot(api)
    import_version(api, cid, true_model().to_dict())
    r = api.post(
        f"/configurations/{cid}/deployments", json={"version": "v1", "controller": controller.url}
    )
    assert r.status_code == 202, r.text
    return cid, int(r.json()["id"])


def test_the_deployment_lease_comes_from_the_settings(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("PARCAL_DEPLOY_LEASE_S", raising=False)
    monkeypatch.delenv("PARCAL_LEASE_SECONDS", raising=False)
    assert dsvc.deploy_lease() == dsvc.DEFAULT_LEASE_SECONDS
    monkeypatch.setenv("PARCAL_LEASE_SECONDS", "7")  # the job lease
    assert dsvc.deploy_lease() == 7.0
    monkeypatch.setenv("PARCAL_DEPLOY_LEASE_S", "0.5")  # its own, first
    assert dsvc.deploy_lease() == 0.5
    monkeypatch.setenv("PARCAL_DEPLOY_LEASE_S", "-1")
    with pytest.raises(ValueError, match="PARCAL_DEPLOY_LEASE_S"):
        dsvc.deploy_lease()


def test_a_dead_workers_deployment_is_taken_over_after_one_short_lease(
    sqlite_backend: Backend, controller: Controller, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Claimed by a worker that died (its lease never renewed): claimable again once the
    (injected, short) lease has run out, not after a fixed two minutes."""
    import time as _time

    from service.deployments.models import Deployment

    monkeypatch.setenv("PARCAL_DEPLOY_LEASE_S", "0.3")
    b = sqlite_backend
    _, did = new_deployment(b, controller)
    with b.db.transaction() as s:  # worker A claims it with the configured lease, then dies
        assert dsvc._claim(s, Deployment, did, "pushing", "worker-A", dsvc.deploy_lease())
    with b.db.read() as s:
        d = s.get(Deployment, did)
        assert d is not None and d.lease_expires_at is not None and d.started_at is not None
        assert (d.lease_expires_at - d.started_at).total_seconds() == pytest.approx(0.3)
        expires = d.lease_expires_at
    # the lease runs: another worker's delivery does nothing (unless the host stalled past it)
    from service.db import utcnow

    if utcnow() < expires:
        assert dsvc.run_deployment(b.db.write, did, owner="worker-B") == "pushing"
    while utcnow() <= expires:
        _time.sleep(0.02)
    # worker B's own push holds a lease a loaded host can keep renewing (a 0.3 s lease
    # lapses when the heartbeat thread waits 0.3 s for the CPU, and B then rightly stops)
    monkeypatch.setenv("PARCAL_DEPLOY_LEASE_S", "30")
    assert dsvc.run_deployment(b.db.write, did, owner="worker-B") == "deployed"
    assert len(controller.sim.activation_log) == 1


def test_a_live_push_longer_than_the_lease_is_not_taken_over(
    sqlite_backend: Backend, controller: Controller, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The heartbeat renews the lease while the push runs: a delivery to another worker
    after the first lease has run out finds the record still held."""
    import time as _time

    from service.db import utcnow
    from service.deployments.models import Deployment

    lease = 2.0  # the heartbeat (lease / 4) must keep it on a loaded host
    monkeypatch.setenv("PARCAL_DEPLOY_LEASE_S", str(lease))
    b = sqlite_backend
    _, did = new_deployment(b, controller)
    seen: dict[str, Any] = {}

    def row() -> Deployment:
        with b.db.read() as s:
            d = s.get(Deployment, did)
            assert d is not None
            return d

    class SlowPush:
        """The real gateway, but the push starts only after the first lease ran out."""

        def __init__(self, gw: Any) -> None:
            self.gw = gw

        def __getattr__(self, name: str) -> Any:
            return getattr(self.gw, name)

        def push_model(self, *args: Any, **kwargs: Any) -> Any:
            first = row()
            assert first.lease_expires_at is not None and first.started_at is not None
            seen["lease"] = (first.lease_expires_at - first.started_at).total_seconds()
            seen["ahead"] = (first.lease_expires_at - utcnow()).total_seconds()
            t_end = _time.monotonic() + 60.0
            while _time.monotonic() < t_end:  # past the first expiry, just renewed
                d, now = row(), utcnow()
                assert d.lease_expires_at is not None
                if now > first.lease_expires_at and (d.lease_expires_at - now).total_seconds() > (
                    lease / 2
                ):
                    break
                _time.sleep(0.02)
            seen["renewed"] = row().lease_expires_at
            seen["other"] = dsvc.run_deployment(b.db.write, did, owner="worker-B")
            return self.gw.push_model(*args, **kwargs)

    @contextmanager
    def factory(url: str, layout: Robot) -> Iterator[Any]:
        with dsvc.open_gateway(url, layout) as gw:
            yield SlowPush(gw)

    assert dsvc.run_deployment(b.db.write, did, factory, owner="worker-A") == "deployed"
    # the configured lease: at least one lease from the claim (the heartbeat may already have
    # renewed it, every lease / 4, on a slow host), and never more than one lease ahead of now
    assert seen["lease"] >= lease - 1e-3
    assert seen["ahead"] <= lease + 1e-3
    assert seen["renewed"] > row().started_at
    assert seen["other"] == "pushing"
    d = row()
    assert d.tries == 1 and d.lease_owner is None
    assert len(controller.sim.activation_log) == 1


def test_a_worker_that_lost_its_lease_stops_before_commit(
    sqlite_backend: Backend, controller: Controller
) -> None:
    """The lease is renewed (fenced) before the COMMIT: once another worker holds the
    record, this one never activates its transfer and writes nothing."""
    from service.deployments.models import Deployment

    b = sqlite_backend
    _, did = new_deployment(b, controller)

    @contextmanager
    def stolen(url: str, layout: Robot) -> Iterator[Any]:
        with dsvc.open_gateway(url, layout) as gw:
            with b.db.transaction() as s:  # worker B takes the record over meanwhile
                d = s.get(Deployment, did)
                assert d is not None and d.lease_owner == "worker-A"
                d.lease_owner = "worker-B"
            yield gw

    assert dsvc.run_deployment(b.db.write, did, stolen, owner="worker-A", heartbeat_s=60) == (
        "pushing"
    )
    assert controller.sim.activation_log == []
    with b.db.read() as s:
        d = s.get(Deployment, did)
        assert d is not None and d.lease_owner == "worker-B" and d.status == "pushing"
        assert d.finished_at is None and not d.attempts and d.model_hash is None


def test_the_periodic_sweep_leaves_a_record_in_its_retry_backoff_to_its_retry(
    sqlite_backend: Backend, controller: Controller, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A record released for a retry is ``pending``; the workers' periodic sweep does not
    start a second retry chain for it while its backoff runs, but sends it once the
    retry is overdue (lost). The sweep at start (no backoff regard) sends it."""
    import datetime as dt

    from service.db import utcnow
    from service.deployments.models import Deployment
    from workers.deploy_tasks import sweep
    from workers.settings import WorkerSettings

    monkeypatch.setenv("PARCAL_DEPLOY_DEADLINE_S", "10")
    cfg = WorkerSettings(
        retry_backoff_seconds=5.0, retry_backoff_max_seconds=300.0, requeue_after_seconds=30.0
    )
    b = sqlite_backend
    _, did = new_deployment(b, controller)
    _, fresh = new_deployment(b, controller)  # never tried: always swept
    with b.db.transaction() as s:  # tried once, released for a retry just now
        d = s.get(Deployment, did)
        assert d is not None
        d.tries, d.started_at = 1, utcnow()
    sent: list[int] = []

    def swept(**kw: Any) -> list[int]:
        sent.clear()
        sweep(b.db, sent.append, lambda i: None, cfg=cfg, **kw)
        # the backend is shared by the module's tests: look only at this test's records
        return sorted(i for i in sent if i in (did, fresh))

    assert swept(respect_backoff=True) == [fresh]
    assert swept() == sorted([did, fresh])  # the sweep at start sends everything
    with b.db.transaction() as s:  # the retry is overdue: its message was lost
        d = s.get(Deployment, did)
        assert d is not None and d.started_at is not None
        d.started_at -= dt.timedelta(seconds=10 + 1.2 * 5 + 30 + 1)  # deadline 10 s
    assert swept(respect_backoff=True) == sorted([did, fresh])
