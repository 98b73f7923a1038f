"""Every malformed document gets a 4xx problem+json naming the field, and changes nothing."""

from __future__ import annotations

import copy
import json
from typing import Any

import pytest

from tests.service.conftest import Backend, make_robot, robot_doc, session_doc, unique


def _problem(r: Any, status: int, field_part: str | None = None) -> dict[str, Any]:
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    body = r.json()
    assert body["status"] == status and body["title"] and body["detail"]
    if field_part is not None:
        fields = [e["field"] for e in body.get("errors", [])]
        assert any(field_part in f for f in fields), (field_part, fields)
    return body


def _raw(doc: Any) -> dict[str, Any]:
    """Request kwargs sending ``doc`` as JSON with NaN/Infinity tokens (httpx refuses them)."""
    return {"content": json.dumps(doc), "headers": {"Content-Type": "application/json"}}


def _bad_robots() -> list[tuple[str, dict[str, Any], str]]:
    out = []
    d = robot_doc()
    d["legs"][0]["dyads"][1]["T0"][0][0] = 2.0  # not orthonormal
    out.append(("non-SE(3) T0", d, "legs[0].dyads[1].T0"))
    d = robot_doc()
    d["legs"][1]["dyads"][0]["T0"] = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]
    out.append(("wrong shape", d, "legs[1].dyads[0].T0"))
    d = robot_doc()
    d["legs"][2]["leg_end"] = [float("nan"), 0.0, 0.0]
    out.append(("NaN", d, "legs[2].leg_end"))
    d = robot_doc()
    d["legs"][0]["dyads"][0]["twist"] = [0.0, 0.0, 0.0, 0.0, 0.0, 2.0]
    out.append(("non-unit twist", d, "legs[0].dyads[0].twist"))
    d = robot_doc()
    d["platform_points"] = d["platform_points"][:2]
    out.append(("platform points", d, "platform_points"))
    return out


@pytest.mark.parametrize("case", _bad_robots(), ids=lambda c: c[0])
def test_bad_robot_documents(backend: Backend, case: tuple[str, dict[str, Any], str]) -> None:
    op = backend.as_("operator")
    _, doc, field = case
    name = unique()
    before = op.get("/robots?limit=1000").json()["items"]
    r = op.post("/robots", **_raw({"name": name, "robot": doc}))
    _problem(r, 422, field)
    after = op.get("/robots?limit=1000").json()["items"]
    assert [x["name"] for x in after] == [x["name"] for x in before]  # nothing stored


def test_nan_token_in_json_is_named(backend: Backend) -> None:
    op = backend.as_("operator")
    _, cid = make_robot(op)
    doc = session_doc(2)
    doc["joint_values"][1][0][2] = float("nan")
    r = op.post(f"/configurations/{cid}/sessions", **_raw({"session": doc}))
    _problem(r, 422, "session.joint_values[1][0][2]")
    r = op.post(
        f"/configurations/{cid}/sessions",
        content=b'{"session": [1,',
        headers={"Content-Type": "application/json"},
    )
    _problem(r, 400, "body")
    assert op.get(f"/configurations/{cid}/sessions").json()["items"] == []


def _bad_sessions() -> list[tuple[str, Any, str]]:
    out: list[tuple[str, Any, str]] = []
    d = session_doc(2)
    d["joint_values"][1][2] = [0.1, 0.2]  # 2 joints in a 3-joint leg
    out.append(("joint counts", d, "joint_values[1][2]"))
    d = session_doc(2)
    d["robot"] = "another-robot"
    out.append(("another robot", d, "robot"))
    d = session_doc(2)
    d["joint_values"][0][0][0] = float("inf")
    out.append(("infinite", d, "joint_values[0][0][0]"))
    d = session_doc(2, kind="end-effector")
    d["T_world_tool"][1][0][0] = 5.0
    out.append(("non-SE(3) tool pose", d, "T_world_tool[1]"))
    d = session_doc(2)
    d["kind"] = "psychic"
    out.append(("kind", d, "kind"))
    return out


@pytest.mark.parametrize("case", _bad_sessions(), ids=lambda c: c[0])
def test_bad_sessions(backend: Backend, case: tuple[str, Any, str]) -> None:
    op = backend.as_("operator")
    _, cid = make_robot(op)
    _, doc, field = case
    r = op.post(f"/configurations/{cid}/sessions", **_raw({"session": doc}))
    _problem(r, 422, f"session.{field}")
    assert op.get(f"/configurations/{cid}/sessions").json()["items"] == []
    assert op.get(f"/configurations/{cid}").json()["immutable"] is False


def test_absurd_sizes(backend: Backend) -> None:
    op = backend.as_("operator")
    _, cid = make_robot(op)
    limit = backend.settings.max_poses
    doc = session_doc(1)
    doc["joint_values"] = doc["joint_values"] * (limit + 1)
    _problem(op.post(f"/configurations/{cid}/sessions", json=doc), 422, "joint_values")
    r = op.post(
        f"/configurations/{cid}/fk",
        json={"joint_values": [[[0.0] * 3] * 3] * (backend.settings.max_kinematics_poses + 1)},
    )
    _problem(r, 422, "joint_values")
    huge = b"[" + b"0," * (backend.settings.max_request_bytes // 2) + b"0]"
    r = op.post(
        f"/configurations/{cid}/sessions",
        content=huge,
        headers={"Content-Type": "application/json"},
    )
    _problem(r, 413, "body")
    assert op.get(f"/configurations/{cid}/sessions").json()["items"] == []


def test_bad_csv(backend: Backend) -> None:
    op = backend.as_("operator")
    _, cid = make_robot(op)
    header = ",".join(f"q{i}_{j}" for i in range(1, 4) for j in range(1, 4))
    cases = [
        ("q1_1,q1_2\n0.1,0.2\n", "csv.header"),
        (header + "\n" + ",".join(["0.1"] * 8 + ["abc"]) + "\n", "csv line 2, column q3_3"),
        (header + "\n" + ",".join(["0.1"] * 8) + "\n", "csv line 2"),
    ]
    for text, field in cases:
        r = op.post(
            f"/configurations/{cid}/sessions?kind=self-calibration",
            content=text,
            headers={"Content-Type": "text/csv"},
        )
        _problem(r, 422, field)
    r = op.post(
        f"/configurations/{cid}/sessions", content="x", headers={"Content-Type": "text/plain"}
    )
    _problem(r, 415)
    assert op.get(f"/configurations/{cid}/sessions").json()["items"] == []


def test_not_found_and_conflicts(backend: Backend) -> None:
    op = backend.as_("operator")
    _problem(op.get("/robots/999999"), 404)
    _problem(op.get("/versions/999999"), 404)
    _problem(op.get("/configurations/999999/versions/v1"), 404)
    _problem(op.post("/configurations/999999/sessions", json=session_doc(1)), 404)
    _problem(op.get("/no/such/route"), 404)
    _, cid = make_robot(op)
    _problem(
        op.put(f"/configurations/{cid}/aliases/candidate", json={"version": "v7"}), 422, "version"
    )
    body = _problem(
        op.post(
            "/jobs", json={"configuration_id": cid, "method": "nonlinear", "session_ids": [999999]}
        ),
        422,
    )
    assert body["errors"][0]["field"] in ("session_ids[0]", "method")


def test_version_import_validated(backend: Backend) -> None:
    op = backend.as_("operator")
    _, cid = make_robot(op)
    doc = robot_doc()
    doc["legs"][0]["dyads"][0]["T0"][3] = [0.0, 0.0, 1.0, 1.0]
    _problem(
        op.post(f"/configurations/{cid}/versions", json={"robot": doc}),
        422,
        "robot.legs[0].dyads[0].T0",
    )
    short = copy.deepcopy(robot_doc())
    short["legs"][0]["dyads"] = short["legs"][0]["dyads"][:2]
    r = op.post(f"/configurations/{cid}/versions", json={"robot": short})
    assert r.status_code == 422
    assert op.get(f"/configurations/{cid}/versions").json()["items"] == []


def test_model_errors_name_the_field_as_the_hand_written_checks_did(
    sqlite_backend: Backend,
) -> None:
    """The one validation handler: no ``body.`` prefix, list indices in brackets, the
    union's labels (which shape of body) left out, readable reasons, every error listed."""
    op = sqlite_backend.as_("operator")
    rid, cid = make_robot(op)

    def errors(r: Any) -> list[dict[str, str]]:
        body = _problem(r, 422)
        assert body["type"].endswith("/invalid-input")
        return list(body["errors"])

    assert errors(op.post("/robots", json={})) == [{"field": "name", "reason": "required"}]
    assert errors(op.post("/robots", json={"name": "x", "colour": "red", "description": 3})) == [
        {"field": "description", "reason": "must be a string"},
        {"field": "colour", "reason": "unknown field"},
    ]
    assert errors(op.post("/robots", json=[1])) == [
        {"field": "body", "reason": "must be a JSON object"}
    ]
    assert errors(op.patch(f"/robots/{rid}", json={"name": ""})) == [
        {"field": "name", "reason": "must not be empty"}
    ]
    r = op.post(f"/configurations/{cid}/fk", json={"joint_values": [[[0.0, "a", 0.5]]]})
    assert errors(r) == [{"field": "joint_values[0][0][1]", "reason": "must be a number"}]
    r = op.post(f"/configurations/{cid}/fk", json={"joint_values": [[[0.0]]], "mode": "x"})
    assert errors(r) == [{"field": "mode", "reason": "must be 'numerical' or 'sensor'"}]
    r = op.post(f"/configurations/{cid}/workspace.png", json={"n_samples": 10})
    assert errors(r) == [{"field": "n_samples", "reason": "must be at least 100"}]
    r = op.post(f"/configurations/{cid}/sessions", json={"sessions": [5, {"session": {}, "x": 1}]})
    assert errors(r) == [
        {"field": "sessions[0]", "reason": "must be a JSON object"},
        {"field": "sessions[1].x", "reason": "unknown field"},
    ]
    r = op.post("/robots/0/configurations", json={"label": 5})
    assert {"field": "path.robot_id", "reason": "must be at least 1"} in errors(r)
    assert op.get(f"/configurations/{cid}/sessions").json()["items"] == []
