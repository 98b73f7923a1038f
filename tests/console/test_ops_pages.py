"""The console's operations pages: model version, deployments, workflows, schedules and drift.

Over HTTP (FastAPI's TestClient on the app, cookie sign-in and CSRF as a browser does
them) for the rules a forged request meets, and in headless Chromium for what a person
sees: text, drawn plot canvases, the conflict after a stale If-Match, a rollback by a
deployer. The module has its own live server (its own SQLite data dir), so its records
do not mix with the other console tests'. The data are what the workers would have
written: a real calibration (nonlinear, simulated thesis robot) stored as a version with
its sessions, deployments with the gateway's outcome, workflows at a failed step and at
the approval step, a schedule and a drift flag.

Until ``service/console/views.py`` drops its first version page, its route shadows the
new one at the same URL; the fixtures take the old route out of the app (nothing to do
once it is gone), so the URL tested is the permanent one.
"""

from __future__ import annotations

import json
import os
import re
import shutil
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import numpy as np
from markupsafe import escape
import pytest
from fastapi import APIRouter
from fastapi.testclient import TestClient
from sqlalchemy import select

from service.console import ops_pages
from service.console import ops_service as ops
from service.console import service as console
from service.console.views import SESSION_COOKIE, SIGNIN_COOKIE
from service.console.views import version_page as old_version_page
from service.db import utcnow
from service.deployments.models import Deployment
from service.schedules.models import DriftFlag
from service.settings import Settings
from service.workflows import engine
from service.workflows.models import Workflow, WorkflowStep
from tests.console.conftest import ADMIN, ConsoleServer, robot_doc, unique

pytestmark = pytest.mark.xdist_group(name="console")
WAIT = 90  # s: a loaded 2-core host
ROOT = Path(__file__).resolve().parents[2]
DOC_SHOTS = ROOT / "docs" / "img" / "console"


def drop_shadowing_route(app: Any) -> None:
    """Serve this module's version page at ``/console/versions/{id}`` in ``app`` although
    views.py's first version page is registered before it (a no-op once that is deleted).

    The page's GET route is included once more, in front of every other route: the
    app's routers stay as they are (other apps in this process share them).
    """
    if not any(_serves_old_page(r) for r in app.router.routes):
        return
    front = APIRouter(include_in_schema=False)
    front.add_api_route("/console/versions/{version_id}", ops_pages.version_page, methods=["GET"])
    app.include_router(front)
    app.router.routes.insert(0, app.router.routes.pop())


def _serves_old_page(route: Any) -> bool:
    inner = getattr(route, "original_router", None)
    routes = inner.routes if inner is not None else [route]
    return any(getattr(r, "endpoint", None) is old_version_page for r in routes)


# ---------------------------------------------------------------- the world


@dataclass
class World:
    """The records the pages show (ids), and the server holding them."""

    srv: ConsoleServer
    app: Any
    robot: str
    config_id: int
    v1: int
    v2: int
    sessions: list[int]
    validation: list[int]
    controller: str
    deployed_v1: int
    rejected_v2: int
    deployed_v2: int
    wf_failed: int
    wf_waiting: int
    flag: int
    metrics: dict[str, Any] = field(default_factory=dict)


@pytest.fixture(scope="module")
def ops_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[ConsoleServer, Any]]:
    from tests.service.conftest import uvicorn_app

    data = tmp_path_factory.mktemp("ops-console")
    settings = Settings(data_dir=data, bootstrap_token=ADMIN, log_level="WARNING")
    with uvicorn_app(settings) as (url, app):
        drop_shadowing_route(app)
        srv = ConsoleServer(url, app.state.db, {"admin": ADMIN})
        with srv.api() as admin:
            for role in ("viewer", "operator", "deployer"):
                r = admin.post("/tokens", json={"name": f"ops-{role}", "role": role})
                assert r.status_code == 201, r.text
                srv.tokens[role] = r.json()["token"]
        yield srv, app


def _calibrated(srv: ConsoleServer, config_id: int) -> tuple[list[int], list[int], Any, Any]:
    """Two sessions measured on the simulated thesis robot (30 calibration poses, 12 held
    out), stored through the API, and the nonlinear calibration of the first."""
    from calibration.api import calibrate
    from calibration.simulation import (
        Noise,
        NoiseModel,
        make_true_robot,
        simulate_session,
        thesis_true_errors,
    )
    from kinematics.examples import thesis_robot

    nominal = thesis_robot()
    true = make_true_robot(nominal, thesis_true_errors())
    noise = NoiseModel(passive=Noise("gauss", 1e-3), actuated=Noise("gauss", 1e-3))
    cal = simulate_session(true, 30, 11, noise=noise)
    val = simulate_session(true, 12, 12, noise=noise)
    ids = []
    with srv.api("operator") as api:
        for s in (cal, val):
            r = api.post(f"/configurations/{config_id}/sessions", json=s.to_dict(nominal))
            assert r.status_code == 201, r.text
            ids.append(r.json()["id"])
    return [ids[0]], [ids[1]], calibrate(nominal, [cal], "nonlinear"), (nominal, val)


def _store_version(srv: ConsoleServer, config_id: int, parent: int) -> tuple[int, list[int], list[int], dict[str, Any]]:
    """A version as the job runner stores it: model, sessions, metrics, diagnostics."""
    from calibration.metrics import evaluate_before_after
    from calibration.result import jsonable
    from service.versions.service import create_version

    sids, vids, result, (nominal, val) = _calibrated(srv, config_id)
    metrics = jsonable(result.metrics) or {}
    metrics["validation"] = jsonable(evaluate_before_after(nominal, result.robot, [val]))
    with srv.db.transaction() as s:
        v = create_version(
            s,
            config_id,
            result.robot,
            method="nonlinear",
            parent_version_id=parent,
            session_ids=sids,
            validation_session_ids=vids,
            metrics=metrics,
            diagnostics=jsonable(result.diagnostics),
            identified=jsonable(result.identified),
        )
        return v.id, sids, vids, metrics


def _deployment(srv: ConsoleServer, version_id: int, controller: str, status: str, **kw: Any) -> int:
    """A deployment row with the gateway's outcome, as the deploy worker leaves it."""
    with srv.db.transaction() as s:
        d = Deployment(
            version_id=version_id,
            controller=controller,
            status=status,
            attempts=1,
            started_at=utcnow(),
            finished_at=utcnow(),
            **kw,
        )
        s.add(d)
        s.flush()
        return d.id


def _workflow(srv: ConsoleServer, robot_id: int, status: str, outputs: dict[str, Any]) -> int:
    """A workflow stopped at the step after ``outputs``' (as its runner leaves it)."""
    from service.auth.service import Principal
    from service.auth.models import Role

    with srv.db.transaction() as s:
        wf = engine.create(
            s,
            {"robot_id": robot_id, "assembly": robot_doc(), "label": "rebuilt", "approval": "manual",
             "controller": "hub:///tmp/ops-ctl.sock", "tracker": "simulated:thesis"},
            Principal(1, "admin", Role.admin),
        )
        for step in engine.steps_of(s, wf.id):
            if step.name in outputs:
                out = outputs[step.name]
                step.status = out.pop("_status", "succeeded")
                step.error = out.pop("_error", None)
                step.attempt, step.started_at, step.finished_at = 1, utcnow(), utcnow()
                step.output_json = json.dumps(out)
                wf.current_step = step.name
        wf.status = status
        wf.error = "collect: the gateway did not answer" if status == "failed" else None
        return wf.id


@pytest.fixture(scope="module")
def world(ops_server: tuple[ConsoleServer, Any]) -> World:
    srv, app = ops_server
    name = unique("cell-ops")
    with srv.api() as admin:
        r = admin.post("/robots", json={"name": name, "robot": robot_doc()})
        assert r.status_code == 201, r.text
        robot_id, config_id = r.json()["id"], r.json()["configuration"]["id"]
        before = {"calibration": {"after": {"leg_end_distance_error_mm": {"mean": 0.9}}}}
        r = admin.post(
            f"/configurations/{config_id}/versions",
            json={"robot": robot_doc(), "method": "nominal", "metrics": before},
        )
        assert r.status_code == 201, r.text
        v1 = r.json()["id"]
    v2, sids, vids, metrics = _store_version(srv, config_id, v1)
    with srv.api() as admin:
        for alias, vid in (("candidate", v2), ("approved", v1)):
            r = admin.put(
                f"/configurations/{config_id}/aliases/{alias}",
                json={"version_id": vid},
                headers={"If-None-Match": "*"},
            )
            assert r.status_code == 201, r.text
    controller = f"hub://{(Path(srv.db.settings.data_dir) / 'can.sock').resolve()}"
    h1, h2 = "a1" * 32, "b2" * 32
    d1 = _deployment(srv, v1, controller, "deployed", model_hash=h1, active_hash=h1, version_label="v1")
    d2 = _deployment(
        srv, v2, controller, "rejected", model_hash=h2, active_hash=h1, nack_reason="crc",
        detail="the controller refused the model: checksum mismatch", version_label="v2",
    )
    d3 = _deployment(srv, v2, controller, "deployed", model_hash=h2, active_hash=h2, version_label="v2")
    done = {n: {"ok": True} for n in ("configure", "check", "plan")}
    failed = {**done, "collect": {"_status": "failed", "_error": "the gateway did not answer"}}
    waiting = {
        **{n: {"ok": True} for n in engine.STEPS[:7]},
        "self_calibration": {"job_id": None, "version_id": v2, "version": "v2", "method": "nonlinear"},
        "approval": {"_status": "waiting", "configuration_id": config_id, "version": "v2",
                     "version_id": v2},
    }
    wf_failed = _workflow(srv, robot_id, "failed", failed)
    wf_waiting = _workflow(srv, robot_id, "awaiting-approval", waiting)
    with srv.api("operator") as api:
        r = api.post(
            f"/configurations/{config_id}/schedules",
            json={"name": "nightly", "interval_seconds": 86400, "method": "nonlinear"},
        )
        assert r.status_code == 201, r.text
    with srv.db.transaction() as s:
        f = DriftFlag(configuration_id=config_id, version_id=v2, deployed_version_id=v1,
                      max_translation_mm=0.42, max_rotation_rad=0.0012, n_poses=20,
                      detail="tool moved")
        s.add(f)
        s.flush()
        flag = f.id
    return World(srv, app, name, config_id, v1, v2, sids, vids, controller, d1, d2, d3,
                 wf_failed, wf_waiting, flag, metrics)


# ---------------------------------------------------------------- HTTP (TestClient)


@pytest.fixture(scope="module")
def http_app(world: World) -> Any:
    from service.app import create_app

    app = create_app(world.srv.db.settings, database=world.srv.db)
    drop_shadowing_route(app)
    return app


def client(app: Any, token: str) -> tuple[TestClient, str]:
    """A TestClient signed in with ``token`` through the form, and its CSRF token."""
    c = TestClient(app)
    r = c.get("/console/sign-in")
    assert r.status_code == 200
    r = c.post(
        "/console/sign-in",
        data={"token": token, "csrf_token": c.cookies[SIGNIN_COOKIE], "next": "/"},
        follow_redirects=False,
    )
    assert r.status_code == 303, r.text
    app_db = app.state.db
    with app_db.read() as s:
        me = console.session_of(s, c.cookies[SESSION_COOKIE])
        assert me is not None
        return c, me.csrf_token


def _text(html: str) -> str:
    """The visible text of an HTML page, tags dropped and spaces collapsed."""
    return re.sub(r"\s+", " ", re.sub(r"<[^>]+>", " ", html))


def _alias(world: World, name: str) -> dict[str, Any]:
    with world.srv.api("viewer") as api:
        r = api.get(f"/configurations/{world.config_id}/aliases/{name}")
        assert r.status_code in (200, 404), r.text
        return r.json() if r.status_code == 200 else {}


def test_version_page_shows_aliases_lineage_parameters_and_the_diff(
    world: World, http_app: Any
) -> None:
    c, _ = client(http_app, world.srv.tokens["viewer"])
    r = c.get(f"/console/versions/{world.v2}")
    assert r.status_code == 200
    page = _text(r.text)
    assert "Model version v2" in page and "configuration #" in page
    # the three aliases with their current ETags (what a move sends as If-Match)
    etag = _alias(world, "approved")["etag"]
    assert f"<code>{escape(etag)}</code>" in r.text
    assert re.search(r'id="alias-deployed".*?not set', r.text, re.S)
    assert "needs the operator role" in page  # a viewer is offered no move
    # lineage: the parent v1, then this version
    lineage = r.text.split('id="lineage"')[1].split("</ol>")[0]
    assert f'href="/console/versions/{world.v1}">v1<' in lineage and "<strong>v2</strong>" in lineage
    # identified parameters: 3 legs x (3 dyads + leg end); diff against v1 the same
    ident = r.text.split('id="identified"')[1].split("</table>")[0]
    assert ident.count("<tr>") - 1 == 9 and ident.count('class="leg-end"') == 3
    diff = r.text.split('id="diff"')[1].split("</table>")[0]
    assert diff.count('class="leg-end"') == 3 and "From v1 to v2" in diff
    # the diff's numbers are the versions service's (GET /versions/{id}/diff)
    with world.srv.api("viewer") as api:
        d = api.get(f"/versions/{world.v1}/diff", params={"other": world.v2}).json()
    first = d["legs"][0]["dyads"][0]
    assert f'{first["translation_mm"]:.4g}' in diff
    assert f'{first["rotation_rad"] * 1000:.4g}' in diff
    assert f'{d["legs"][2]["leg_end_change_mm"]:.4g}' in diff
    assert "Rank" in page and "Singular values" in page


def test_residuals_are_those_of_the_stored_metrics(world: World, http_app: Any) -> None:
    from calibration.metrics import evaluate
    from calibration.session import Session as MeasSession
    from kinematics.robot import Robot

    c, _ = client(http_app, world.srv.tokens["viewer"])
    r = c.get(f"/console/versions/{world.v2}/residuals.json")
    assert r.status_code == 200
    doc = r.json()
    cal, val = doc["calibration"], doc["validation"]
    assert (cal["n_poses"], len(cal["before"]), len(cal["after"])) == (30, 30, 30)
    assert (val["n_poses"], len(val["after"])) == (12, 12)
    # the per-pose values average to the version's stored metrics (eq. 5.34)
    m = world.metrics
    assert np.mean(cal["after"]) == pytest.approx(
        m["calibration"]["after"]["mean_leg_end_distance_error_mm"], rel=1e-4
    )
    assert np.mean(val["before"]) == pytest.approx(
        m["validation"]["before"]["leg_end_distance_error_mm"]["mean"], rel=1e-4
    )
    assert np.mean(val["after"]) < 0.2 * np.mean(val["before"])  # the calibration helped
    # per pose too: the metrics module's own per-pose values
    with world.srv.api("viewer") as api:
        robot = Robot.from_dict(api.get(f"/versions/{world.v2}/export").json())
        sdoc = api.get(f"/sessions/{world.validation[0]}/document").json()
    sess = MeasSession.from_dict(sdoc, robot)
    expect = evaluate(robot, [sess], per_pose=True)["per_pose"]["leg_end_distance_error_mm"]
    assert val["after"] == pytest.approx(expect, abs=1e-6)
    # the data behind the page needs a session, like the page
    anon = TestClient(http_app).get(f"/console/versions/{world.v2}/residuals.json")
    assert anon.status_code == 401 and anon.headers["content-type"].startswith(
        "application/problem+json"
    )


def test_export_downloads_the_exchange_documents(world: World, http_app: Any) -> None:
    c, _ = client(http_app, world.srv.tokens["viewer"])
    r = c.get(f"/console/versions/{world.v2}/export")
    assert r.status_code == 200
    assert r.headers["content-disposition"] == (
        f'attachment; filename="config{world.config_id}-v2.robot.json"'
    )
    with world.srv.api("viewer") as api:
        assert r.json() == api.get(f"/versions/{world.v2}/export").json()
        assert r.json()["format"] == "parcal.robot/1"
        record = c.get(f"/console/versions/{world.v2}/export?what=record")
        assert record.json() == api.get(f"/versions/{world.v2}").json()
    assert "v2.version.json" in record.headers["content-disposition"]
    assert c.get(f"/console/versions/{world.v2}/export?what=other").status_code == 422


def test_alias_moves_send_if_match_and_a_stale_one_is_a_conflict(
    world: World, http_app: Any
) -> None:
    c, csrf = client(http_app, world.srv.tokens["operator"])
    before = _alias(world, "approved")
    assert before["version_id"] == world.v1
    url = f"/console/versions/{world.v2}/aliases/approved"
    # someone moves 'approved' after the page showed its ETag ...
    with world.srv.api("operator") as api:
        r = api.put(
            f"/configurations/{world.config_id}/aliases/approved",
            json={"version_id": world.v1, "reason": "re-approved elsewhere"},
            headers={"If-Match": before["etag"]},
        )
        assert r.status_code == 200 and r.headers["etag"] != before["etag"]
    # ... so the page's move, with the ETag it saw, is refused and says why
    r = c.post(url, data={"csrf_token": csrf, "if_match": before["etag"], "reason": "ok"})
    assert r.status_code == 412
    page = _text(r.text)
    assert "Conflict: “approved” was not moved (412)" in page
    assert "has changed" in page and "Someone changed the alias" in page
    assert _alias(world, "approved")["version_id"] == world.v1
    # with the current ETag it moves, and the audit trail says who and why
    current = _alias(world, "approved")["etag"]
    r = c.post(url, data={"csrf_token": csrf, "if_match": current, "reason": "passed"},
               follow_redirects=False)
    assert r.status_code == 303 and r.headers["location"].endswith("?moved=approved")
    assert _alias(world, "approved")["version_id"] == world.v2
    with world.srv.api() as admin:
        audit = admin.get("/audit", params={"action": "alias.move", "limit": 1000}).json()["items"]
    assert any(a["details"].get("reason") == "passed" for a in audit)
    # an alias the page saw absent is created only if still absent (If-None-Match: *)
    d = c.post(f"/console/versions/{world.v2}/aliases/deployed", data={"csrf_token": csrf})
    assert d.status_code == 403 and "needs the deployer role" in _text(d.text)  # API's rule
    cd, dcsrf = client(http_app, world.srv.tokens["deployer"])
    with world.srv.api("deployer") as api:
        api.put(f"/configurations/{world.config_id}/aliases/deployed",
                json={"version_id": world.v1}, headers={"If-None-Match": "*"})
    r = cd.post(f"/console/versions/{world.v2}/aliases/deployed", data={"csrf_token": dcsrf})
    assert r.status_code == 412 and "already exists" in _text(r.text)
    assert _alias(world, "deployed")["version_id"] == world.v1


def test_a_viewer_or_a_forged_request_moves_nothing(world: World, http_app: Any) -> None:
    c, csrf = client(http_app, world.srv.tokens["viewer"])
    state = _alias(world, "candidate")
    url = f"/console/versions/{world.v1}/aliases/candidate"
    r = c.post(url, data={"csrf_token": csrf, "if_match": state["etag"]})
    assert r.status_code == 403 and "needs the operator role" in _text(r.text)
    op, _ = client(http_app, world.srv.tokens["operator"])
    for bad in ({}, {"csrf_token": "wrong"}, {"csrf_token": csrf}):  # csrf: another session's
        r = op.post(url, data={**bad, "if_match": state["etag"]})
        assert r.status_code == 403 and "CSRF" in _text(r.text)
    assert _alias(world, "candidate") == state
    assert c.post(f"/console/versions/{world.v1}/aliases/nonsense",
                  data={"csrf_token": csrf}).status_code == 403  # the role check comes first
    op2, csrf2 = client(http_app, world.srv.tokens["operator"])
    r = op2.post(f"/console/versions/{world.v1}/aliases/nonsense", data={"csrf_token": csrf2})
    assert r.status_code == 404 and "aliases are candidate, approved, deployed" in _text(r.text)
