"""Robots, configurations, sessions, versions, aliases, tags, diff and export through HTTP."""

from __future__ import annotations

import json
import struct
from typing import Any

import numpy as np
import pytest

from kinematics import se3
from tests.service.conftest import Api, Backend, make_robot, robot_doc, session_doc, unique


def test_robot_and_configuration_lifecycle(backend: Backend) -> None:
    op = backend.as_("operator")
    name = unique()
    r = op.post("/robots", json={"name": name, "description": "cell"})
    assert r.status_code == 201
    rid = r.json()["id"]
    assert r.headers["location"] == f"/robots/{rid}"
    assert op.get(f"/robots/{rid}").json()["current_configuration_id"] is None
    r = op.post(f"/robots/{rid}/configurations", json={"robot": robot_doc(), "label": "as built"})
    assert r.status_code == 201, r.text
    c1 = r.json()["id"]
    # a bare parcal.robot/1 document is accepted too: the reconfiguration
    doc = robot_doc()
    doc["legs"][0]["leg_end"] = [300.0, 0.0, 0.0]
    r = op.post(f"/robots/{rid}/configurations", json=doc)
    assert r.status_code == 201, r.text
    c2 = r.json()["id"]
    assert op.get(f"/robots/{rid}").json()["current_configuration_id"] == c2
    got = op.get(f"/configurations/{c2}/robot").json()
    assert got["legs"][0]["leg_end"] == [300.0, 0.0, 0.0]
    items = op.get(f"/robots/{rid}/configurations").json()["items"]
    assert [c["id"] for c in items] == [c1, c2]
    # duplicate name -> 409 naming the field
    r = op.post("/robots", json={"name": name})
    assert r.status_code == 409
    assert r.headers["content-type"] == "application/problem+json"
    assert r.json()["errors"][0]["field"] == "name"


def test_robot_patch_etag_if_match(backend: Backend) -> None:
    op = backend.as_("operator")
    rid, _ = make_robot(op)
    r = op.get(f"/robots/{rid}")
    tag = r.headers["etag"]
    r = op.patch(f"/robots/{rid}", json={"description": "x"}, headers={"If-Match": '"stale"'})
    assert r.status_code == 412
    assert r.json()["status"] == 412
    assert r.json()["errors"][0]["field"] == "header.If-Match"
    assert r.json()["current_etag"] == tag
    r = op.patch(f"/robots/{rid}", json={"description": "x"}, headers={"If-Match": tag})
    assert r.status_code == 200
    assert r.headers["etag"] != tag
    r = op.patch(f"/robots/{rid}", json={"description": "y"}, headers={"If-Match": tag})
    assert r.status_code == 412


def test_session_upload_json_and_csv_and_immutability(backend: Backend) -> None:
    op = backend.as_("operator")
    _, cid = make_robot(op)
    body = {
        "session": session_doc(4),
        "provenance": {
            "device": "AT960",
            "operator": "jdoe",
            "measured_at": "2026-12-01T09:30:00Z",
            "notes": "n",
        },
    }
    r = op.post(f"/configurations/{cid}/sessions", json=body)
    assert r.status_code == 201, r.text
    s = r.json()
    assert s["n_poses"] == 4 and s["provenance"]["device"] == "AT960"
    assert s["provenance"]["measured_at"].startswith("2026-12-01T09:30:00")
    doc = op.get(f"/sessions/{s['id']}/document").json()
    assert doc["joint_values"] == body["session"]["joint_values"]  # exact floats
    # CSV
    header = ",".join(f"q{i}_{j}" for i in range(1, 4) for j in range(1, 4))
    rows = ["0.1,0.2,-0.3,0.0,0.1,0.2,-0.1,0.3,0.1", "0.2,0.1,0.3,0.1,0.0,0.2,0.1,0.3,-0.1"]
    r = op.post(
        f"/configurations/{cid}/sessions?kind=self-calibration&device=encoders",
        content="\n".join([header, *rows]) + "\n",
        headers={"Content-Type": "text/csv"},
    )
    assert r.status_code == 201, r.text
    csv_id = r.json()["id"]
    doc = op.get(f"/sessions/{csv_id}/document").json()
    assert doc["joint_values"][1] == [[0.2, 0.1, 0.3], [0.1, 0.0, 0.2], [0.1, 0.3, -0.1]]
    # immutable: no change, no delete; the configuration is now immutable too
    for method in ("put", "patch", "delete"):
        r = getattr(op, method)(
            f"/sessions/{s['id']}", **({} if method == "delete" else {"json": {}})
        )
        assert r.status_code == 409, method
        assert r.json()["type"].endswith("/immutable")
    cfg = op.get(f"/configurations/{cid}")
    assert cfg.json()["immutable"] is True
    r = op.put(f"/configurations/{cid}", json={"robot": robot_doc()})
    assert r.status_code == 409
    assert op.get(f"/configurations/{cid}/robot").json() == cfg.json()["robot"]
    listed = op.get(f"/configurations/{cid}/sessions").json()["items"]
    assert [x["id"] for x in listed] == [s["id"], csv_id]


def test_unreferenced_configuration_can_be_replaced_with_if_match(backend: Backend) -> None:
    op = backend.as_("operator")
    _, cid = make_robot(op)
    tag = op.get(f"/configurations/{cid}").headers["etag"]
    doc = robot_doc()
    doc["legs"][1]["leg_end"] = [310.0, 0.0, 0.0]
    assert (
        op.put(
            f"/configurations/{cid}", json={"robot": doc}, headers={"If-Match": '"x"'}
        ).status_code
        == 412
    )
    r = op.put(f"/configurations/{cid}", json={"robot": doc}, headers={"If-Match": tag})
    assert r.status_code == 200, r.text
    assert r.json()["robot"]["legs"][1]["leg_end"] == [310.0, 0.0, 0.0]


def _import(op: Api, cid: int, doc: dict[str, Any], **extra: Any) -> dict[str, Any]:
    r = op.post(f"/configurations/{cid}/versions", json={"robot": doc, **extra})
    assert r.status_code == 201, r.text
    return r.json()


def test_float64_round_trip_is_bit_exact(backend: Backend) -> None:
    op = backend.as_("operator")
    _, cid = make_robot(op)
    doc = robot_doc()
    T0 = np.array(doc["legs"][0]["dyads"][1]["T0"], dtype=float)
    T0[:3, 3] += [0.1 + 0.2, 1e-17 + 1.0 / 3.0, np.nextafter(45.0, 50.0)]
    doc["legs"][0]["dyads"][1]["T0"] = T0.tolist()
    v = _import(op, cid, doc)
    back = op.get(f"/versions/{v['id']}/export").json()
    got = back["legs"][0]["dyads"][1]["T0"]
    for row_a, row_b in zip(got, T0.tolist(), strict=True):
        for a, b in zip(row_a, row_b, strict=True):
            assert struct.pack("<d", a) == struct.pack("<d", b)
    assert got[0][3] == 0.1 + 0.2 and got[0][3] != 0.3


def test_versions_numbering_aliases_tags_diff_export(backend: Backend) -> None:
    op = backend.as_("operator")
    dep = backend.as_("deployer")
    _, cid = make_robot(op)
    nominal = robot_doc()
    v1 = _import(op, cid, nominal, metrics={"calibration": {"after": {"rms_mm": 2.0}}})
    cal = robot_doc()
    d = np.array([0.5, -0.2, 0.1, 0.001, -0.002, 0.003])
    T0 = np.array(cal["legs"][1]["dyads"][2]["T0"])
    cal["legs"][1]["dyads"][2]["T0"] = (se3.exp(d) @ T0).tolist()
    cal["legs"][2]["leg_end"] = [305.25, 0.0, 0.0]
    v2 = _import(
        op,
        cid,
        cal,
        parent_version_id=v1["id"],
        metrics={"calibration": {"after": {"rms_mm": 0.5}}},
    )
    assert (v1["number"], v2["number"]) == (1, 2)
    assert v2["lineage"]["parent_version_id"] == v1["id"]
    assert v2["lineage"]["parcal_version"]
    assert len(v2["content_hash"]) == 64 and v2["content_hash"] != v1["content_hash"]
    # by ref
    assert op.get(f"/configurations/{cid}/versions/v2").json()["id"] == v2["id"]
    assert op.get(f"/configurations/{cid}/versions/1").json()["id"] == v1["id"]
    assert op.get(f"/configurations/{cid}/versions/v9").status_code == 404
    # immutable
    for method in ("put", "patch", "delete"):
        r = getattr(op, method)(
            f"/versions/{v1['id']}", **({} if method == "delete" else {"json": {}})
        )
        assert r.status_code == 409
    # diff: the T0 change comes back as the twist we applied, leg end change, metric delta
    r = op.get(f"/versions/{v1['id']}/diff", params={"other": v2["id"]})
    assert r.status_code == 200, r.text
    diff = r.json()
    np.testing.assert_allclose(diff["legs"][1]["dyads"][2]["T0_change"], d, atol=1e-12)
    np.testing.assert_allclose(diff["legs"][0]["dyads"][0]["T0_change"], 0.0, atol=1e-15)
    np.testing.assert_allclose(diff["legs"][2]["leg_end_change"], [0.25, 0.0, 0.0])
    assert diff["metrics"]["calibration.after.rms_mm"]["delta"] == pytest.approx(-1.5)
    assert diff["identical"] is False
    # export is parcal.robot/1 and equals the imported model
    exp = op.get(f"/versions/{v2['id']}/export").json()
    assert exp["format"] == "parcal.robot/1"
    assert exp["legs"] == json.loads(json.dumps(cal["legs"]))
    # aliases: create, move with If-Match, 412 on stale, deployer-only for deployed
    r = op.put(f"/configurations/{cid}/aliases/candidate", json={"version": "v1"})
    assert r.status_code == 201, r.text
    tag1 = r.headers["etag"]
    r = op.put(
        f"/configurations/{cid}/aliases/candidate", json={"version": 2}, headers={"If-Match": tag1}
    )
    assert r.status_code == 200 and r.json()["number"] == 2
    r = op.put(
        f"/configurations/{cid}/aliases/candidate", json={"version": 1}, headers={"If-Match": tag1}
    )
    assert r.status_code == 412
    assert op.get(f"/configurations/{cid}/versions/candidate").json()["id"] == v2["id"]
    assert op.put(f"/configurations/{cid}/aliases/deployed", json={"version": 2}).status_code == 403
    r = dep.put(f"/configurations/{cid}/aliases/deployed", json={"version": 1})
    assert r.status_code == 201
    r = dep.put(
        f"/configurations/{cid}/aliases/deployed",
        json={"version": 2},
        headers={"If-Match": r.headers["etag"]},
    )
    assert r.status_code == 200
    # rollback moves it back to v1
    r = dep.post(f"/configurations/{cid}/aliases/deployed/rollback")
    assert r.status_code == 200 and r.json()["number"] == 1
    assert op.get(f"/configurations/{cid}/aliases/nonsense").status_code == 404
    # tags
    assert op.put(f"/versions/{v2['id']}/tags/lab-ok").status_code == 201
    assert op.put(f"/versions/{v2['id']}/tags/lab-ok").status_code == 200
    assert op.get(f"/versions/{v2['id']}").json()["tags"] == ["lab-ok"]
    assert op.delete(f"/versions/{v2['id']}/tags/lab-ok").status_code == 204
    assert op.delete(f"/versions/{v2['id']}/tags/lab-ok").status_code == 404
    # the version's ETag and If-None-Match
    r = op.get(f"/versions/{v1['id']}")
    assert (
        op.get(f"/versions/{v1['id']}", headers={"If-None-Match": r.headers["etag"]}).status_code
        == 304
    )
    assert sorted(r.json()["aliases"]) == ["deployed"]


def test_pagination(backend: Backend) -> None:
    op = backend.as_("operator")
    _, cid = make_robot(op)
    ids = [_import(op, cid, robot_doc())["id"] for _ in range(5)]
    seen = []
    url = f"/configurations/{cid}/versions?limit=2"
    pages = 0
    while url:
        r = op.get(url)
        assert r.status_code == 200
        body = r.json()
        seen += [v["id"] for v in body["items"]]
        url = body["next"]
        if url:
            assert r.headers["link"].endswith('rel="next"')
            url = url.replace("http://testserver", "")
        pages += 1
    assert seen == ids and pages == 3
    assert [v["number"] for v in op.get(f"/configurations/{cid}/versions").json()["items"]] == [
        1,
        2,
        3,
        4,
        5,
    ]
    assert op.get(f"/configurations/{cid}/versions?limit=0").status_code == 422


def test_deployment_and_audit(backend: Backend) -> None:
    op, dep = backend.as_("operator"), backend.as_("deployer")
    _, cid = make_robot(op)
    v = _import(op, cid, robot_doc())
    ctl = "hub:///run/parcal/cell3.sock"  # a well-formed address (the service checks it)
    assert op.post(f"/versions/{v['id']}/deployments", json={"controller": ctl}).status_code == 403
    key = {"Idempotency-Key": unique("dep")}
    r1 = dep.post(f"/versions/{v['id']}/deployments", json={"controller": ctl}, headers=key)
    assert r1.status_code == 202, r1.text
    r2 = dep.post(f"/versions/{v['id']}/deployments", json={"controller": ctl}, headers=key)
    assert r2.status_code == 202 and r2.json() == r1.json()
    assert r2.headers["location"] == r1.headers["location"]
    assert dep.get(r1.headers["location"]).json()["status"] == "pending"
    events = dep.get(
        "/audit", params={"resource": f"versions/{v['id']}", "action": "deployment.create"}
    ).json()["items"]
    assert len(events) == 1 and events[0]["details"]["controller"] == ctl
    dep.put(f"/configurations/{cid}/aliases/deployed", json={"version": 1})
    events = dep.get("/audit", params={"resource": f"configurations/{cid}/aliases/deployed"}).json()
    assert [e["details"]["to"] for e in events["items"]] == ["v1"]
    assert events["items"][0]["actor"] == "test-deployer"
    assert backend.as_("viewer").get("/audit").status_code == 403


def test_module_assembly_configuration(backend: Backend) -> None:
    modules = pytest.importorskip("kinematics.modules")
    if not hasattr(modules, "thesis_assembly"):
        pytest.skip("kinematics.modules.thesis_assembly not available")
    op = backend.as_("operator")
    r = op.post("/robots", json={"name": unique()})
    rid = r.json()["id"]
    asm = modules.thesis_assembly()
    r = op.post(f"/robots/{rid}/configurations", json={"assembly": asm, "label": "modules"})
    assert r.status_code == 201, r.text
    cfg = r.json()
    assert cfg["source_kind"] == "module-assembly" and cfg["assembly"] == json.loads(
        json.dumps(asm)
    )
    # the compiled model is the thesis robot, bit for bit
    assert cfg["robot"]["legs"] == robot_doc()["legs"]
    bad = json.loads(json.dumps(asm))
    bad["legs"][0]["parts"][2]["rotations"][0] = ["x", 45]
    r = op.post(f"/robots/{rid}/configurations", json={"assembly": bad})
    assert r.status_code == 422
    assert r.json()["errors"][0]["field"].startswith("assembly.legs[0].parts[2]")
    assert len(op.get(f"/robots/{rid}/configurations").json()["items"]) == 1


def test_workspace_picture_or_clear_501(sqlite_backend: Backend) -> None:
    # compute-bound and database-independent: once, on SQLite (the routes' storage is
    # tested on both backends elsewhere)
    backend = sqlite_backend
    op = backend.as_("operator")
    _, cid = make_robot(op)
    r = op.post(f"/configurations/{cid}/workspace.png", json={"n_samples": 2000, "seed": 1})
    try:
        import kinematics.workspace  # noqa: F401
    except ModuleNotFoundError:
        assert r.status_code == 501
        assert "kinematics.workspace" in r.json()["detail"]
    else:
        assert r.status_code == 200, r.text
        assert r.headers["content-type"] == "image/png" and r.content[:8] == b"\x89PNG\r\n\x1a\n"
    assert op.post(
        f"/configurations/{cid}/workspace.png", json={"resolution": 1000}
    ).status_code in (
        422,
        501,
    )


def test_session_upload_idempotency_and_registry_name(backend: Backend) -> None:
    op = backend.as_("operator")
    name = unique()
    r = op.post("/robots", json={"name": name, "robot": robot_doc()})
    cid = r.json()["configuration"]["id"]
    doc = session_doc(2)
    doc["robot"] = name  # the registry's name is accepted as well as the model's
    key = {"Idempotency-Key": unique("s")}
    a = op.post(f"/configurations/{cid}/sessions", json=doc, headers=key)
    b = op.post(f"/configurations/{cid}/sessions", json=doc, headers=key)
    assert a.status_code == b.status_code == 201, a.text
    assert a.json() == b.json() and b.headers["idempotent-replayed"] == "true"
    assert len(op.get(f"/configurations/{cid}/sessions").json()["items"]) == 1
    doc["joint_values"][0][0][0] += 1e-9
    assert op.post(f"/configurations/{cid}/sessions", json=doc, headers=key).status_code == 409
    stored = op.get(f"/sessions/{a.json()['id']}/document").json()
    assert stored["robot"] == robot_doc()["name"]


def test_labels_seen_across_processes_within_the_ttl(backend: Backend) -> None:
    """A second app on the same database (another process) sees alias moves."""
    from fastapi.testclient import TestClient

    from service.app import create_app
    from tests.service.conftest import ADMIN

    op = backend.as_("operator")
    _, cid = make_robot(op)
    v = _import(op, cid, robot_doc())
    other = create_app(backend.settings.model_copy(update={"version_labels_cache_seconds": 0.0}))
    c2 = Api(TestClient(other), ADMIN)
    assert c2.get(f"/versions/{v['id']}").json()["aliases"] == []
    op.put(f"/configurations/{cid}/aliases/candidate", json={"version": 1})
    assert c2.get(f"/versions/{v['id']}").json()["aliases"] == ["candidate"]
    other.state.db.dispose()


def test_concurrent_alias_moves_with_the_same_etag_one_wins(backend: Backend) -> None:
    from concurrent.futures import ThreadPoolExecutor

    op = backend.as_("operator")
    _, cid = make_robot(op)
    for _ in range(3):
        _import(op, cid, robot_doc())
    tag = op.put(f"/configurations/{cid}/aliases/approved", json={"version": 1}).headers["etag"]

    def move(n: int) -> int:
        r = op.put(
            f"/configurations/{cid}/aliases/approved",
            json={"version": n},
            headers={"If-Match": tag},
        )
        return r.status_code

    with ThreadPoolExecutor(4) as pool:
        codes = sorted(pool.map(move, [2, 3, 2, 3]))
    assert codes == [200, 412, 412, 412]
    moves = (
        backend.as_("deployer")
        .get("/audit", params={"resource": f"configurations/{cid}/aliases/approved"})
        .json()["items"]
    )
    assert len(moves) == 2  # the create and the one successful move


def test_bulk_session_upload_is_all_or_nothing(backend: Backend) -> None:
    op = backend.as_("operator")
    _, cid = make_robot(op)
    good = [
        session_doc(2, seed=1),
        {"session": session_doc(3, seed=2), "provenance": {"operator": "jdoe"}},
    ]
    r = op.post(f"/configurations/{cid}/sessions", json={"sessions": good})
    assert r.status_code == 201, r.text
    items = r.json()["items"]
    assert [s["n_poses"] for s in items] == [2, 3]
    assert items[1]["provenance"]["operator"] == "jdoe"
    bad = session_doc(2, seed=3)
    bad["joint_values"][1][1] = [0.0]
    r = op.post(
        f"/configurations/{cid}/sessions",
        json={"sessions": [session_doc(2, seed=4), {"session": bad}]},
    )
    assert r.status_code == 422
    assert r.json()["errors"][0]["field"] == "sessions[1].session.joint_values[1][1]"
    r = op.post(
        f"/configurations/{cid}/sessions",
        json={"sessions": [{"session": session_doc(1), "provenance": {"when": "x"}}]},
    )
    assert r.status_code == 422
    assert r.json()["errors"][0]["field"] == "sessions[0].provenance.when"
    assert len(op.get(f"/configurations/{cid}/sessions").json()["items"]) == 2  # only the good
    assert op.post(f"/configurations/{cid}/sessions", json={"sessions": []}).status_code == 422
