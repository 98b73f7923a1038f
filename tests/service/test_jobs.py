"""Calibration jobs through HTTP and the one job runner, :func:`service.jobs.runner.execute`."""

from __future__ import annotations

import re
import threading
from typing import Any

import numpy as np
import pytest
from sqlalchemy import select

from calibration.api import CalibrationResult, ProgressEvent, register, report
from kinematics.robot import Robot
from service.jobs.models import JobProgress
from service.jobs.runner import execute
from service.jobs.settings import RunnerSettings
from service.versions.models import ModelVersion
from service.versions.service import create_version
from tests.service.conftest import Backend, make_robot, robot_doc, session_doc, unique

_GATE: dict[str, threading.Event] = {}


@register("test-shift")
def _shift(
    robot: Robot, sessions: Any, options: dict[str, Any], progress: Any
) -> CalibrationResult:
    """A test method: moves leg 1's end by options['dx'] mm over 3 reported iterations."""
    history: list[ProgressEvent] = []
    for k in range(3):
        gate = _GATE.get(str(options.get("gate")))
        if gate is not None and k == 1:
            gate.wait(5)
        report(progress, history, ProgressEvent("test-shift", k, "residual_mm", 1.0 / (k + 1)))
    leg = robot.legs[0]
    moved = robot.replace(
        legs=(
            leg.__class__(
                leg.dyads, leg.leg_end + np.array([options.get("dx", 0.5), 0.0, 0.0]), leg.name
            ),
            *robot.legs[1:],
        )
    )
    return CalibrationResult(
        method="test-shift",
        robot=moved,
        nominal=robot,
        history=history,
        metrics={"calibration": {"before": {"r": 1.0}, "after": {"r": 1.0 / 3}}},
        timings={"identification_s": 0.001},
    )


@register("test-fail")
def _fail(robot: Robot, sessions: Any, options: dict[str, Any], progress: Any) -> CalibrationResult:
    from calibration.api import CalibrationError

    raise CalibrationError("rank deficient: 3 of 42 parameters observable", field="sessions")


def _setup(backend: Backend, n_sessions: int = 1) -> tuple[int, list[int]]:
    op = backend.as_("operator")
    _, cid = make_robot(op)
    sids = []
    for k in range(n_sessions):
        r = op.post(f"/configurations/{cid}/sessions", json=session_doc(3, seed=k))
        assert r.status_code == 201, r.text
        sids.append(r.json()["id"])
    return cid, sids


def test_job_lifecycle_and_idempotency(backend: Backend) -> None:
    op = backend.as_("operator")
    cid, sids = _setup(backend, 2)
    body = {
        "configuration_id": cid,
        "session_ids": [sids[0]],
        "validation_session_ids": [sids[1]],
        "method": "test-shift",
        "options": {"dx": 0.25},
    }
    key = {"Idempotency-Key": unique("job")}
    r = op.post("/jobs", json=body, headers=key)
    assert r.status_code == 202, r.text
    loc = r.headers["location"]
    job = r.json()
    assert job["status"] == "queued" and loc == f"/jobs/{job['id']}"
    again = op.post("/jobs", json=body, headers=key)
    assert again.status_code == 202 and again.json()["id"] == job["id"]
    assert again.headers["idempotent-replayed"] == "true"
    other = op.post("/jobs", json={**body, "options": {"dx": 1.0}}, headers=key)
    assert other.status_code == 409
    assert len(op.get(f"/jobs?configuration_id={cid}").json()["items"]) == 1
    assert execute(backend.db, job["id"], "inline") == "succeeded"
    done = op.get(loc).json()
    assert done["status"] == "succeeded" and done["result_version"] == "v1"
    assert done["progress"]["iteration"] == 2
    assert {"queued_s", "load_s", "calibrate_s", "store_s", "total_s", "identification_s"} <= set(
        done["timings"]
    )
    prog = op.get(f"{loc}/progress").json()["items"]
    assert [p["iteration"] for p in prog] == [0, 1, 2]
    assert prog[2]["value"] == pytest.approx(1 / 3)
    v = op.get(f"/versions/{done['result_version_id']}").json()
    assert v["lineage"]["job_id"] == job["id"] and v["lineage"]["session_ids"] == [sids[0]]
    assert v["lineage"]["validation_session_ids"] == [sids[1]]
    assert v["lineage"]["method"] == "test-shift" and v["lineage"]["options"] == {"dx": 0.25}
    assert v["robot"]["legs"][0]["leg_end"][0] == robot_doc()["legs"][0]["leg_end"][0] + 0.25
    assert v["metrics"]["calibration"]["after"]["r"] == pytest.approx(1 / 3)
    # finished: cancel is a conflict, running it again changes nothing
    assert op.post(f"{loc}/cancel").status_code == 409
    assert execute(backend.db, job["id"], "inline") == "skipped"
    assert op.get(loc).json()["status"] == "succeeded"
    assert op.get(f"/configurations/{cid}/versions").json()["items"][-1]["number"] == 1


def test_job_failure_and_cancel_queued(backend: Backend) -> None:
    op = backend.as_("operator")
    cid, sids = _setup(backend)
    r = op.post("/jobs", json={"configuration_id": cid, "session_ids": sids, "method": "test-fail"})
    jid = r.json()["id"]
    assert execute(backend.db, jid, "inline") == "failed"
    err = op.get(f"/jobs/{jid}").json()["error"]
    assert err["field"] == "sessions" and "rank deficient" in err["detail"]
    r = op.post(
        "/jobs", json={"configuration_id": cid, "session_ids": sids, "method": "test-shift"}
    )
    jid = r.json()["id"]
    c = op.post(f"/jobs/{jid}/cancel")
    assert c.status_code == 202 and c.json()["status"] == "cancelled"
    assert execute(backend.db, jid, "inline") == "skipped"  # a cancelled job is not claimed
    assert op.get(f"/jobs/{jid}").json()["status"] == "cancelled"
    assert op.get(f"/configurations/{cid}/versions").json()["items"] == []


def test_cancel_running_job(backend: Backend) -> None:
    op = backend.as_("operator")
    cid, sids = _setup(backend)
    gate = unique("gate")
    _GATE[gate] = threading.Event()
    r = op.post(
        "/jobs",
        json={
            "configuration_id": cid,
            "session_ids": sids,
            "method": "test-shift",
            "options": {"gate": gate},
        },
    )
    jid = r.json()["id"]
    out: list[str] = []
    cfg = RunnerSettings(heartbeat_seconds=0.05)  # the cancel is read at every heartbeat
    t = threading.Thread(target=lambda: out.append(execute(backend.db, jid, "t1", cfg)))
    t.start()
    for _ in range(100):
        if op.get(f"/jobs/{jid}").json()["status"] == "running":
            break
        threading.Event().wait(0.02)
    running = op.get(f"/jobs/{jid}").json()
    assert running["status"] == "running" and running["lease_owner"] == "t1"
    assert op.post(f"/jobs/{jid}/cancel").json()["cancel_requested"] is True
    _GATE[gate].set()
    t.join(10)
    assert out == ["cancelled"]
    assert op.get(f"/jobs/{jid}").json()["status"] == "cancelled"
    assert op.get(f"/configurations/{cid}/versions").json()["items"] == []


def test_job_request_validation(backend: Backend) -> None:
    op = backend.as_("operator")
    cid, sids = _setup(backend)
    _, sids2 = _setup(backend)
    cases = [
        ({"configuration_id": cid, "session_ids": sids, "method": "nope"}, "method"),
        ({"configuration_id": cid, "session_ids": [], "method": "test-shift"}, "session_ids"),
        ({"configuration_id": cid, "session_ids": sids2, "method": "test-shift"}, "session_ids[0]"),
        (
            {"configuration_id": 10**8, "session_ids": sids, "method": "test-shift"},
            "configuration_id",
        ),
        (
            {
                "configuration_id": cid,
                "session_ids": sids,
                "method": "test-shift",
                "validation_session_ids": sids,
            },
            "validation_session_ids",
        ),
    ]
    ok = {"configuration_id": cid, "session_ids": sids, "method": "test-shift"}
    # the shape, checked by the request model (service.jobs.schemas.JobCreate)
    shape = [
        ({**ok, "colour": "red"}, "colour", "unknown field"),
        ({**ok, "configuration_id": str(cid)}, "configuration_id", "must be an integer"),
        ({**ok, "session_ids": [sids[0], "x"]}, "session_ids[1]", "must be an integer"),
        ({**ok, "session_ids": [sids[0], sids[0]]}, "session_ids", "contains duplicate ids"),
        ({**ok, "options": [1]}, "options", "must be a JSON object"),
        ({k: v for k, v in ok.items() if k != "method"}, "method", "required"),
    ]
    for body, field, reason in shape:
        cases.append((body, field))
        r = op.post("/jobs", json=body)
        assert r.json()["errors"][0]["reason"] == reason, r.text
    for body, field in cases:
        r = op.post("/jobs", json=body)
        assert r.status_code == 422, (body, r.text)
        assert r.json()["errors"][0]["field"] == field
    assert backend.as_("viewer").post("/jobs", json=cases[0][0]).status_code == 403
    # null is "none given" for the optional fields, as before
    r = op.post("/jobs", json={**ok, "validation_session_ids": None, "options": None})
    assert r.status_code == 202, r.text
    assert r.json()["validation_session_ids"] == [] and r.json()["options"] == {}


@pytest.mark.parametrize("method", ["nonlinear", "linear-distance", "linear-residue"])
def test_run_job_with_real_self_calibration_method(backend: Backend, method: str) -> None:
    """Each self-calibration method on simulated sessions of the thesis robot's true errors,
    with a held-out validation session."""
    sim = pytest.importorskip("calibration.simulation")
    from kinematics.examples import thesis_robot

    nominal = thesis_robot()
    true = sim.make_true_robot(nominal, sim.thesis_true_errors())
    op = backend.as_("operator")
    _, cid = make_robot(op)
    sids = []
    for seed, n in ((1, 40), (2, 15)):
        s = sim.simulate_session(true, n, seed, robot_name=nominal.name)
        r = op.post(f"/configurations/{cid}/sessions", json=s.to_dict(nominal))
        assert r.status_code == 201, r.text
        sids.append(r.json()["id"])
    r = op.post(
        "/jobs",
        json={
            "configuration_id": cid,
            "session_ids": [sids[0]],
            "validation_session_ids": [sids[1]],
            "method": method,
        },
    )
    jid = r.json()["id"]
    assert execute(backend.db, jid, "inline") == "succeeded", op.get(f"/jobs/{jid}").json()["error"]
    job = op.get(f"/jobs/{jid}").json()
    v = op.get(f"/versions/{job['result_version_id']}").json()
    # the runner's held-out metrics (calibration.metrics.evaluate_before_after)
    held_out = v["metrics"]["validation"]
    assert held_out["after"]["n_poses"] == 15
    assert (
        held_out["after"]["leg_end_distance_error_mm"]["mean"]
        < 0.1 * held_out["before"]["leg_end_distance_error_mm"]["mean"]
    )
    assert len(op.get(f"/jobs/{jid}/progress?limit=1000").json()["items"]) >= 1
    # the calibrated leg-end distances reproduce the true ones far better than the nominal
    cal = Robot.from_dict(v["robot"])
    from calibration.nonlinear import mean_distance_error

    q = np.array(s.q)
    assert mean_distance_error(cal, q) < 0.1 * mean_distance_error(nominal, q)


def test_version_numbers_gapless_under_concurrency(backend: Backend) -> None:
    _, cid = make_robot(backend.as_("operator"))
    robot = Robot.from_dict(robot_doc())
    errors: list[BaseException] = []

    def worker() -> None:
        try:
            for _ in range(5):
                with backend.db.transaction() as s:
                    create_version(s, cid, robot, method="import")
        except BaseException as exc:  # pragma: no cover - reported below
            errors.append(exc)

    threads = [threading.Thread(target=worker) for _ in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert not errors, errors
    with backend.db.read() as s:
        numbers = sorted(
            s.scalars(select(ModelVersion.number).where(ModelVersion.configuration_id == cid))
        )
        assert s.scalars(select(JobProgress.id).limit(1)) is not None
    assert numbers == list(range(1, 31))


def test_two_workers_running_the_same_job_make_one_version(backend: Backend) -> None:
    op = backend.as_("operator")
    cid, sids = _setup(backend)
    jid = op.post(
        "/jobs", json={"configuration_id": cid, "session_ids": sids, "method": "test-shift"}
    ).json()["id"]
    out: list[str] = []
    threads = [
        threading.Thread(target=lambda w=w: out.append(execute(backend.db, jid, w)))
        for w in ("w1", "w2")
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    assert sorted(out) == ["skipped", "succeeded"]  # the fenced claim lets one win
    assert len(op.get(f"/configurations/{cid}/versions").json()["items"]) == 1
    assert op.get(f"/jobs/{jid}").json()["attempt"] == 1


def _conforms(r: Any, method: str, template: str) -> None:
    """The answer ``r`` of route ``method template`` validates against the route's
    response model (``response_model``, or the model of its status in ``responses``): the
    document describes what the server really sends (unknown fields are refused)."""
    from fastapi.routing import APIRoute
    from pydantic import TypeAdapter

    from service.jobs.views import router as jobs
    from service.schedules.views import router as schedules
    from service.versions.views import router as versions

    route = next(
        rt
        for rt in (*jobs.routes, *versions.routes, *schedules.routes)
        if isinstance(rt, APIRoute) and rt.path == template and method in (rt.methods or ())
    )
    model = route.responses.get(r.status_code, {}).get("model") or route.response_model
    assert model is not None, (method, template)
    TypeAdapter(model).validate_python(r.json(), strict=False)


def test_answers_match_the_documented_response_models(backend: Backend) -> None:
    """A job run to its version, the version's registry routes, aliases, tags, a schedule and
    its rule: each answer is an instance of the route's response model."""
    op = backend.as_("operator")
    cid, sids = _setup(backend, 2)
    body = {"configuration_id": cid, "session_ids": [sids[0]], "method": "test-shift"}
    r = op.post("/jobs", json={**body, "validation_session_ids": [sids[1]]})
    _conforms(r, "POST", "/jobs")
    jid = r.json()["id"]
    assert execute(backend.db, jid, "inline") == "succeeded"
    failed = op.post("/jobs", json={**body, "method": "test-fail"}).json()["id"]
    assert execute(backend.db, failed, "inline") == "failed"
    queued = op.post("/jobs", json=body).json()["id"]
    vid = op.get(f"/jobs/{jid}").json()["result_version_id"]
    other = op.post(f"/configurations/{cid}/versions", json={"robot": robot_doc()}).json()["id"]
    alias = "/configurations/{config_id}/aliases/{name}"
    rule = "/configurations/{config_id}/acceptance-rule"
    # (route, its arguments, the JSON body): each answer against the route's model
    answers: list[tuple[str, dict[str, Any], Any]] = [
        ("GET /jobs/{job_id}", {"job_id": jid}, None),
        ("GET /jobs/{job_id}", {"job_id": failed}, None),
        ("GET /jobs", {}, None),
        ("GET /jobs/{job_id}/progress", {"job_id": jid}, None),
        ("POST /jobs/{job_id}/cancel", {"job_id": queued}, None),
        ("GET /versions/{version_id}", {"version_id": vid}, None),
        ("GET /configurations/{config_id}/versions", {}, None),
        ("GET /configurations/{config_id}/versions/{ref}", {"ref": "v1"}, None),
        ("GET /versions/{version_id}/export", {"version_id": vid}, None),
        ("GET /versions/{version_id}/diff", {"version_id": vid, "other": other}, None),
        ("PUT /versions/{version_id}/tags/{tag}", {"version_id": vid, "tag": "ok"}, None),
        ("PUT /versions/{version_id}/tags/{tag}", {"version_id": vid, "tag": "ok"}, None),
        (f"PUT {alias}", {}, {"version_id": vid}),
        (f"PUT {alias}", {}, {"version_id": other, "reason": "newer"}),
        (f"POST {alias}/rollback", {}, None),
        (f"GET {alias}", {}, None),
        ("GET /configurations/{config_id}/aliases", {}, None),
        (
            "POST /configurations/{config_id}/schedules",
            {},
            {"method": "test-shift", "cron": "0 3 * * *"},
        ),
        ("GET /configurations/{config_id}/schedules", {}, None),
        (f"PUT {rule}", {}, {"max_value": 1.0, "working_poses": [[0.0] * 9]}),
        (f"GET {rule}", {}, None),
        ("GET /configurations/{config_id}/drift-flags", {}, None),
    ]
    for route, args, json in answers:
        method, template = route.split(" ")
        url = template.format(**{"config_id": cid, "name": "candidate", **args})
        query = {k: v for k, v in args.items() if "{" + k + "}" not in template}
        r = op.client.request(method, url, params=query, json=json, headers=op._h(None))
        assert r.status_code < 300, (url, r.text)
        _conforms(r, method, template)
    sid = op.get(f"/configurations/{cid}/schedules").json()["items"][0]["id"]
    for method, json in (("GET", None), ("PATCH", {"enabled": False})):
        r = op.client.request(method, f"/schedules/{sid}", json=json, headers=op._h(None))
        _conforms(r, method, "/schedules/{schedule_id}")


def test_the_document_types_every_body_of_these_domains(backend: Backend) -> None:
    """Jobs, versions, aliases, tags, schedules, deployments, collections, workflows: every
    JSON request body is a model with its properties listed (unknown ones refused), and
    every 2xx JSON answer has a schema (204, 304 and the event stream have no body)."""
    spec = backend.client.get("/openapi.json").json()
    components = spec["components"]["schemas"]
    mine = re.compile(
        r"^/(jobs|versions|workflows|deployments|collections|schedules|drift-flags)"
        r"|/(versions|aliases|schedules|acceptance-rule|drift-flags|deployments|collections)"
    )

    def resolved(schema: dict[str, Any]) -> dict[str, Any]:
        for alt in schema.get("anyOf", [schema]):  # an optional body: the model or null
            if "$ref" in alt:
                out: dict[str, Any] = components[alt["$ref"].rsplit("/", 1)[1]]
                return out
        return schema

    untyped: list[str] = []
    n_bodies = 0
    for path, ops in spec["paths"].items():
        if not mine.search(path) or path.endswith(("/fk", "/ik", "/workspace.png")):
            continue
        for method, op in ops.items():
            where = f"{method.upper()} {path}"
            body = op.get("requestBody", {}).get("content", {}).get("application/json")
            if body is not None:
                n_bodies += 1
                s = resolved(body["schema"])
                if not s.get("properties") or s.get("additionalProperties") is not False:
                    untyped.append(f"{where}: request body {s}")
            for status, resp in op["responses"].items():
                answer = resp.get("content", {}).get("application/json")
                if status.startswith("2") and answer is not None and not answer.get("schema"):
                    untyped.append(f"{where}: {status} has no schema")
    assert n_bodies == 11 and untyped == [], untyped
