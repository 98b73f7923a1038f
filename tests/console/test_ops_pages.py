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
import re
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import numpy as np
import pytest
from fastapi.testclient import TestClient
from markupsafe import escape
from sqlalchemy import select

from service.console import ops_service as ops
from service.console import service as console
from service.console.views import SESSION_COOKIE, SIGNIN_COOKIE
from service.db import utcnow
from service.deployments.models import Deployment
from service.schedules.models import DriftFlag
from service.settings import Settings
from service.workflows import engine
from tests.console.browsing import UNLABELLED, save_shot, sign_in_as, tab_to, watched_walk
from tests.console.browsing import path as _path
from tests.console.browsing import see as _see
from tests.console.conftest import ADMIN, ConsoleServer, robot_doc, unique

pytestmark = pytest.mark.xdist_group(name="console")
WAIT = 90  # s: a loaded 2-core host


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
    from service.jobs.runner import uncertainty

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
    result = calibrate(nominal, [cal], "nonlinear")
    # the per-parameter standard deviations, as the job runner adds them to the diagnostics
    unc = uncertainty(nominal, [cal], "nonlinear", {}, result)
    result.diagnostics = {**result.diagnostics, "uncertainty": unc}
    return [ids[0]], [ids[1]], result, (nominal, val)


def _store_version(
    srv: ConsoleServer, config_id: int, parent: int
) -> tuple[int, list[int], list[int], dict[str, Any]]:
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


def _deployment(
    srv: ConsoleServer, version_id: int, controller: str, status: str, **kw: Any
) -> int:
    """A deployment row with the gateway's outcome, as the deploy worker leaves it."""
    return srv.insert(
        Deployment(
            version_id=version_id,
            controller=controller,
            status=status,
            attempts=1,
            started_at=utcnow(),
            finished_at=utcnow(),
            **kw,
        )
    )


def _workflow(srv: ConsoleServer, robot_id: int, status: str, outputs: dict[str, Any]) -> int:
    """A workflow stopped at the step after ``outputs``' (as its runner leaves it)."""
    from service.auth.models import Role
    from service.auth.service import Principal

    with srv.db.transaction() as s:
        wf = engine.create(
            s,
            {
                "robot_id": robot_id,
                "assembly": robot_doc(),
                "label": "rebuilt",
                "approval": "manual",
                "controller": "hub:///tmp/ops-ctl.sock",
                "tracker": "simulated:thesis",
            },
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


def _step_outputs(config_id: int, v2: int) -> dict[str, dict[str, Any]]:
    """What the steps of a reconfiguration write (service/workflows/steps.py), in short."""
    return {
        "configure": {"configuration_id": config_id, "n_legs": 3, "n_joints": 9},
        "check": {"mobility": 6, "six_dof_problems": [], "workspace_fraction": 0.41},
        "plan": {"seed": 0, "n_poses": 55, "calibration": [[0.1] * 6] * 30},
        "collect": {"session_ids": {"calibration": 1, "validation": 2}, "collect_s": 41.5},
        "self_calibration": {"job_id": None, "version_id": v2, "version": "v2"},
        "end_effector": {"job_id": None, "version_id": v2, "version": "v2"},
        "validation": {"version_id": v2, "improved": True, "within_limit": True, "passed": True},
    }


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
    d1 = _deployment(
        srv, v1, controller, "deployed", model_hash=h1, active_hash=h1, version_label="v1"
    )
    d2 = _deployment(
        srv,
        v2,
        controller,
        "rejected",
        model_hash=h2,
        active_hash=h1,
        nack_reason="crc",
        detail="the controller refused the model: checksum mismatch",
        version_label="v2",
    )
    d3 = _deployment(
        srv, v2, controller, "deployed", model_hash=h2, active_hash=h2, version_label="v2"
    )
    done = _step_outputs(config_id, v2)
    failed = {
        **{k: done[k] for k in ("configure", "check", "plan")},
        "collect": {"_status": "failed", "_error": "the gateway did not answer"},
    }
    waiting = {
        **{k: done[k] for k in engine.STEPS[:7]},
        "approval": {
            "_status": "waiting",
            "configuration_id": config_id,
            "version": "v2",
            "version_id": v2,
        },
    }
    wf_failed = _workflow(srv, robot_id, "failed", failed)
    wf_waiting = _workflow(srv, robot_id, "awaiting-approval", waiting)
    with srv.api("operator") as api:
        r = api.post(
            f"/configurations/{config_id}/schedules",
            json={"name": "nightly", "interval_seconds": 86400, "method": "nonlinear"},
        )
        assert r.status_code == 201, r.text
    flag = srv.insert(
        DriftFlag(
            configuration_id=config_id,
            version_id=v2,
            deployed_version_id=v1,
            max_translation_mm=0.42,
            max_rotation_rad=0.0012,
            n_poses=20,
            detail="tool moved",
        )
    )
    return World(
        srv,
        app,
        name,
        config_id,
        v1,
        v2,
        sids,
        vids,
        controller,
        d1,
        d2,
        d3,
        wf_failed,
        wf_waiting,
        flag,
        metrics,
    )


def test_metric_rows_merge_plain_statistics_into_their_quantity() -> None:
    metrics = {
        "calibration": {
            "before": {"mean_leg_end_distance_error_mm": 2.5, "n_poses": 30},
            "after": {
                "mean_leg_end_distance_error_mm": 0.01,
                "leg_end_distance_error_mm": {"mean": 0.5, "max": 0.04, "rms": 2},
            },
        },
        "validation": {"after": {"passive_residue": {"mean": 0.1, "max": True}}},
    }
    assert ops.metric_rows(metrics) == [
        ("calibration.before.leg_end_distance_error_mm", {"mean": 2.5}),
        ("calibration.after.leg_end_distance_error_mm", {"mean": 0.5, "max": 0.04, "rms": 2.0}),
        ("validation.after.passive_residue", {"mean": 0.1}),
    ]
    plain = {"a": {"x": {"mean": 1.0, "max": 2.0, "rms": 1.5}}}
    assert ops.metric_rows(plain) == [("a.x", {"mean": 1.0, "max": 2.0, "rms": 1.5})]


# ---------------------------------------------------------------- HTTP (TestClient)


@pytest.fixture(scope="module")
def http_app(world: World) -> Any:
    from service.app import create_app

    app = create_app(world.srv.db.settings, database=world.srv.db)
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


def viewed(world: World, app: Any, url: str) -> tuple[TestClient, Any]:
    """A viewer's client (signed in through the form) and its answer to ``GET url``,
    which must be 200."""
    c, _ = client(app, world.srv.tokens["viewer"])
    r = c.get(url)
    assert r.status_code == 200, r.text
    return c, r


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
    _, r = viewed(world, http_app, f"/console/versions/{world.v2}")
    page = _text(r.text)
    assert "Model version v2" in page and "configuration #" in page
    # the three aliases with their current ETags (what a move sends as If-Match)
    etag = _alias(world, "approved")["etag"]
    assert f"<code>{escape(etag)}</code>" in r.text
    assert re.search(r'id="alias-deployed".*?not set', r.text, re.S)
    assert "needs the operator role" in page  # a viewer is offered no move
    # lineage: the parent v1, then this version
    lineage = r.text.split('id="lineage"')[1].split("</ol>")[0]
    assert (
        f'href="/console/versions/{world.v1}">v1<' in lineage and "<strong>v2</strong>" in lineage
    )
    # identified parameters: 3 legs x (3 dyads + leg end); diff against v1 the same
    ident = r.text.split('id="identified"')[1].split("</table>")[0]
    assert ident.count("<tr>") - 1 == 9 and ident.count('class="leg-end"') == 3
    diff = r.text.split('id="diff"')[1].split("</table>")[0]
    assert diff.count('class="leg-end"') == 3 and "From v1 to v2" in diff
    # the diff's numbers are the versions service's (GET /versions/{id}/diff)
    with world.srv.api("viewer") as api:
        d = api.get(f"/versions/{world.v1}/diff", params={"other": world.v2}).json()
    first = d["legs"][0]["dyads"][0]
    assert f"{first['translation_mm']:.4g}" in diff
    assert f"{first['rotation_rad'] * 1000:.4g}" in diff
    assert f"{d['legs'][2]['leg_end_change_mm']:.4g}" in diff
    assert "Rank" in page and "Singular values" in page
    # identified parameters with their sigma per dyad, gauge ones marked, not given a sigma
    unc = r.text.split('id="uncertainty"')[1].split("</table>")[0].split("<tbody>")[1]
    assert unc.count("<tr class=") == 3 * 3 + 3 + 3  # dyads, leg ends, platform points
    with world.srv.api("viewer") as api:
        stored = api.get(f"/versions/{world.v2}").json()["uncertainty"]
    by_status = {
        s: [p for p in stored["parameters"] if p["status"] == s]
        for s in ("identified", "not identifiable")
    }
    assert unc.count('data-status="identified"') == len(by_status["identified"]) > 0
    assert unc.count('data-status="not identifiable"') == len(by_status["not identifiable"]) > 0
    assert unc.count("± ") == len(by_status["identified"])
    first = by_status["identified"][0]
    k = int(first["name"][-2])
    unit = 1000.0 if ".dt[" in first["name"] and k >= 3 else 1.0  # rotations in mrad
    assert f"± {first['std'] * unit:.2g}" in unc
    # the calibration's own statistics (stored as plain numbers) are in the accuracy table
    mean_after = world.metrics["calibration"]["after"]["mean_leg_end_distance_error_mm"]
    table = _text(r.text.split('id="metrics"')[1].split("</table>")[0])
    assert f"calibration.after.leg_end_distance_error_mm {mean_after:.4g}" in table


def test_lineage_walks_a_bounded_chain_of_parents(world: World) -> None:
    from kinematics.examples import thesis_robot
    from service.versions.service import create_version

    srv = world.srv
    with srv.api() as admin:
        r = admin.post("/robots", json={"name": unique("chain"), "robot": robot_doc()})
        config_id = r.json()["configuration"]["id"]
    ids: list[int] = []
    with srv.db.transaction() as s:
        for _ in range(ops.LINEAGE_DEPTH + 3):
            parent = ids[-1] if ids else None
            v = create_version(
                s, config_id, thesis_robot(), method="nonlinear", parent_version_id=parent
            )
            ids.append(v.id)
        sibling = create_version(
            s, config_id, thesis_robot(), method="linear-distance", parent_version_id=ids[2]
        ).id
    with srv.db.read() as s:
        from service.versions.service import get_version

        tip = ops.lineage(s, get_version(s, ids[-1]))
        assert [a["id"] for a in tip["ancestors"]] == ids[-1 - ops.LINEAGE_DEPTH : -1]
        assert tip["more_ancestors"] is True and tip["children"] == []
        mid = ops.lineage(s, get_version(s, ids[2]))
        assert [a["label"] for a in mid["ancestors"]] == ["v1", "v2"]
        assert mid["more_ancestors"] is False
        assert [c["id"] for c in mid["children"]] == [ids[3], sibling]
        root = ops.lineage(s, get_version(s, ids[0]))
        assert root["ancestors"] == [] and root["more_ancestors"] is False


def test_residuals_are_those_of_the_stored_metrics(world: World, http_app: Any) -> None:
    from calibration.metrics import evaluate
    from calibration.session import Session as MeasSession
    from kinematics.robot import Robot

    _, r = viewed(world, http_app, f"/console/versions/{world.v2}/residuals.json")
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
    c, r = viewed(world, http_app, f"/console/versions/{world.v2}/export")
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
    r = c.post(
        url,
        data={"csrf_token": csrf, "if_match": current, "reason": "passed"},
        follow_redirects=False,
    )
    assert r.status_code == 303 and r.headers["location"].endswith("?moved=approved")
    assert _alias(world, "approved")["version_id"] == world.v2
    # a script sends the same as headers (If-Match, X-CSRF-Token)
    r = c.post(url, headers={"If-Match": current, "X-CSRF-Token": csrf})
    assert r.status_code == 412 and "has changed" in _text(r.text)
    with world.srv.api() as admin:
        audit = admin.get("/audit", params={"action": "alias.move", "limit": 1000}).json()["items"]
    assert any(a["details"].get("reason") == "passed" for a in audit)
    # an alias the page saw absent is created only if still absent (If-None-Match: *)
    d = c.post(f"/console/versions/{world.v2}/aliases/deployed", data={"csrf_token": csrf})
    assert d.status_code == 403 and "needs the deployer role" in _text(d.text)  # API's rule
    cd, dcsrf = client(http_app, world.srv.tokens["deployer"])
    with world.srv.api("deployer") as api:
        api.put(
            f"/configurations/{world.config_id}/aliases/deployed",
            json={"version_id": world.v1},
            headers={"If-None-Match": "*"},
        )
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
    assert (
        c.post(
            f"/console/versions/{world.v1}/aliases/nonsense", data={"csrf_token": csrf}
        ).status_code
        == 403
    )  # the role check comes first
    op2, csrf2 = client(http_app, world.srv.tokens["operator"])
    r = op2.post(f"/console/versions/{world.v1}/aliases/nonsense", data={"csrf_token": csrf2})
    assert r.status_code == 404 and "aliases are candidate, approved, deployed" in _text(r.text)


def test_deployments_show_the_outcome_and_hashes_per_controller(
    world: World, http_app: Any
) -> None:
    c, r = viewed(world, http_app, "/console/deployments")
    assert world.controller in r.text
    rows = {
        int(m[1]): _text(m[2])
        for m in re.finditer(r'<tr id="deployment-(\d+)"[^>]*>(.*?)</tr>', r.text, re.S)
    }
    assert "verified" in rows[world.deployed_v1] and "= pushed" in rows[world.deployed_v1]
    rejected = rows[world.rejected_v2]
    assert "rejected (crc)" in rejected and "checksum mismatch" in rejected
    assert "≠ pushed" in rejected  # the controller kept the old model active
    assert "b2b2b2b2b2b2" in rejected and "a1a1a1a1a1a1" in rejected
    # newest first, and what runs now is the newest verified one
    order = [int(m) for m in re.findall(r'<tr id="deployment-(\d+)"', r.text)]
    assert order.index(world.deployed_v2) < order.index(world.deployed_v1)
    assert f"Active now: {world.robot} v2 (deployment {world.deployed_v2}" in _text(r.text)
    assert "Rolling back needs the deployer role" in _text(r.text)  # viewer: no button
    one = c.get("/console/deployments", params={"controller": world.controller})
    assert one.status_code == 200 and f'id="deployment-{world.deployed_v1}"' in one.text


def test_a_deployers_rollback_records_a_deployment_and_others_get_403(
    world: World, http_app: Any
) -> None:
    def count() -> int:
        with world.srv.db.read() as s:
            return len(list(s.scalars(select(Deployment.id))))

    n = count()
    for role in ("viewer", "operator"):
        c, csrf = client(http_app, world.srv.tokens[role])
        r = c.post(
            "/console/deployments/rollback",
            data={"csrf_token": csrf, "deployment_id": world.deployed_v1},
        )
        assert r.status_code == 403 and f"the token has {role}" in _text(r.text)
    c, csrf = client(http_app, world.srv.tokens["deployer"])
    page = c.get("/console/deployments").text
    assert f'id="rollback-{world.deployed_v1}"' in page and "Roll back to" in page
    assert f'id="rollback-{world.deployed_v2}"' not in page  # what is active now
    r = c.post("/console/deployments/rollback", data={"deployment_id": world.deployed_v1})
    assert r.status_code == 403  # no CSRF token
    r = c.post(
        "/console/deployments/rollback",
        data={"csrf_token": csrf, "deployment_id": world.rejected_v2},
    )
    assert r.status_code == 409 and "only a verified deployment" in _text(r.text)
    assert count() == n
    r = c.post(
        "/console/deployments/rollback",
        data={"csrf_token": csrf, "deployment_id": world.deployed_v1},
        follow_redirects=False,
    )
    assert r.status_code == 303
    assert count() == n + 1
    new_id = int(r.headers["location"].rsplit("#deployment-", 1)[1])
    with world.srv.api("viewer") as api:
        d = api.get(f"/deployments/{new_id}").json()
    assert (d["version_id"], d["controller"], d["status"]) == (
        world.v1,
        world.controller,
        "pending",
    )  # recorded for the workers, not pushed by the API process
    with world.srv.api() as admin:
        audit = admin.get("/audit", params={"action": "deployment.create", "limit": 1000})
    assert any(a["details"]["deployment_id"] == new_id for a in audit.json()["items"])
    assert f'id="deployment-{new_id}"' in c.get(r.headers["location"]).text


def test_deployment_pages_are_bounded(
    world: World, http_app: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(ops, "PAGE", 2)
    c, _ = client(http_app, world.srv.tokens["viewer"])
    first = c.get("/console/deployments", params={"controller": world.controller}).text
    ids = [int(m) for m in re.findall(r'<tr id="deployment-(\d+)"', first)]
    assert len(ids) == 2 and ids == sorted(ids, reverse=True)
    older = re.search(r'id="older-page" href="([^"]+)"', first)
    assert older is not None
    second = c.get(older[1].replace("&amp;", "&")).text
    more = [int(m) for m in re.findall(r'<tr id="deployment-(\d+)"', second)]
    assert more and max(more) < min(ids)


def test_workflow_pages_show_the_steps_and_offer_resume_and_approve(
    world: World, http_app: Any
) -> None:
    c, csrf = client(http_app, world.srv.tokens["viewer"])
    listing = c.get("/console/workflows")
    assert listing.status_code == 200
    assert f'href="/console/workflows/{world.wf_failed}"' in listing.text
    r = c.get(f"/console/workflows/{world.wf_failed}")
    page = _text(r.text)
    assert "Workflow" in page and "failed" in page and "the gateway did not answer" in page
    steps = re.findall(r'<li class="step-(\w[\w-]*)" id="step-(\w+)"', r.text)
    assert [name for _, name in steps] == list(engine.STEPS)
    assert dict((n, s) for s, n in steps)["collect"] == "failed"
    assert "This step drives the robot through the poses" in page
    assert "Resuming needs the operator role" in page
    r = c.post(f"/console/workflows/{world.wf_failed}/resume", data={"csrf_token": csrf})
    assert r.status_code == 403
    waiting = c.get(f"/console/workflows/{world.wf_waiting}").text
    assert "waits for a deployer" in _text(waiting)
    assert f'href="/console/versions/{world.v2}"' in waiting  # the step's version, linked
    op, ocsrf = client(http_app, world.srv.tokens["operator"])
    assert 'id="resume-workflow"' in op.get(f"/console/workflows/{world.wf_failed}").text
    r = op.post(f"/console/workflows/{world.wf_waiting}/approve", data={"csrf_token": ocsrf})
    assert r.status_code == 403 and "deployer" in _text(r.text)
    r = op.post(f"/console/workflows/{world.wf_waiting}/resume", data={"csrf_token": ocsrf})
    assert r.status_code == 409 and "awaiting-approval" in _text(r.text)  # engine's rule
    with world.srv.api("viewer") as api:
        assert api.get(f"/workflows/{world.wf_waiting}").json()["status"] == "awaiting-approval"


def test_schedules_list_and_accuracy_series(world: World, http_app: Any) -> None:
    c, r = viewed(world, http_app, "/console/schedules")
    page = _text(r.text)
    assert "nightly" in page and "every 24 h" in page and world.robot in page
    assert "0.42" in page and "1.2" in page  # the drift flag: mm and mrad
    assert (
        f'data-src="/console/schedules/accuracy.json?configuration_id={world.config_id}"' in r.text
    )
    doc = c.get(f"/console/schedules/accuracy.json?configuration_id={world.config_id}").json()
    pts = {p["version"]: p for p in doc["points"]}
    assert pts["v1"]["value"] == 0.9 and pts["v1"]["set"] == "calibration"
    held_out = world.metrics["validation"]["after"]["leg_end_distance_error_mm"]["mean"]
    assert pts["v2"] == {**pts["v2"], "value": held_out, "set": "held-out"}
    assert [p["t"] for p in doc["points"]] == sorted(p["t"] for p in doc["points"])
    assert [f["id"] for f in doc["flags"]] == [world.flag]
    assert doc["unit"] == "mm"
    assert c.get("/console/schedules/accuracy.json?configuration_id=999999").status_code == 404
    assert c.get("/console/schedules?configuration_id=999999").status_code == 404
    anon = TestClient(http_app).get("/console/schedules/accuracy.json?configuration_id=1")
    assert anon.status_code == 401


def test_pages_without_a_session_send_to_sign_in(world: World, http_app: Any) -> None:
    anon = TestClient(http_app)
    for path in (
        f"/console/versions/{world.v2}",
        f"/console/versions/{world.v2}/export",
        "/console/deployments",
        "/console/workflows",
        f"/console/workflows/{world.wf_failed}",
        "/console/schedules",
    ):
        r = anon.get(path, follow_redirects=False)
        assert r.status_code == 303 and r.headers["location"].startswith("/console/sign-in?next=")
    r = anon.post("/console/deployments/rollback", data={"deployment_id": 1})
    assert r.status_code == 401
    c, _ = client(http_app, world.srv.tokens["viewer"])
    assert c.get("/console/versions/999999").status_code == 404
    assert c.get("/console/workflows/999999").status_code == 404


# ---------------------------------------------------------------- in the browser

#: Per canvas under a selector: [reddish pixels (before, alarms), bluish pixels (after)].
SERIES_PIXELS = """
return [...document.querySelectorAll(arguments[0] + ' canvas')].map(c => {
  const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
  let red = 0, blue = 0;
  for (let i = 0; i < d.length; i += 4) {
    if (d[i + 3] < 100) continue;
    if (d[i] > 120 && d[i + 1] < 100 && d[i + 2] < 110) red++;
    if (d[i] < 90 && d[i + 2] > 100) blue++;
  }
  return [red, blue];
});
"""

#: POST ``arguments[0]`` with the page's CSRF token and form fields ``arguments[1]``.
FORGED_POST = """
const done = arguments[arguments.length - 1];
const body = new URLSearchParams(arguments[1]);
body.set('csrf_token', document.querySelector('input[name=csrf_token]').value);
fetch(arguments[0], {method: 'POST', body, redirect: 'manual'})
  .then(r => done(r.status), e => done(String(e)));
"""


@pytest.fixture(scope="module")
def shots(screenshots: Path) -> Any:
    """Save a screenshot under the test's folder (and docs/img/console/ when
    ``PARCAL_SCREENSHOTS=1``, to refresh the documentation's pictures)."""
    return lambda browser, name: save_shot(browser, screenshots, name)


@pytest.fixture(scope="module")
def wait(browser: Any) -> Iterator[Any]:
    with watched_walk(browser, WAIT) as w:
        yield w


def _sign_in_as(browser: Any, wait: Any, srv: ConsoleServer, role: str, path: str) -> None:
    """Sign in as ``role`` with the keyboard alone and land on ``path``."""
    sign_in_as(browser, wait, srv.url, srv.tokens[role], role, path)


def test_browser_version_page_draws_the_residuals(
    browser: Any, wait: Any, world: World, shots: Any
) -> None:
    from selenium.webdriver.common.by import By

    _sign_in_as(browser, wait, world.srv, "viewer", f"/console/versions/{world.v2}")
    assert _see(browser, "h1").startswith("Model version v2")
    wait.until(lambda b: b.find_element(By.ID, "residuals").get_attribute("data-loaded"))
    assert browser.find_element(By.ID, "residuals").get_attribute("data-loaded") == "yes"
    captions = [
        e.text for e in browser.find_elements(By.CSS_SELECTOR, "#residual-plots figcaption")
    ]
    assert captions[0].startswith("Residual per pose, calibration sessions (30 poses")
    assert "held-out sessions (12 poses" in captions[2] and captions[3].startswith("Histogram")
    pixels = browser.execute_script(SERIES_PIXELS, "#residual-plots")
    assert len(pixels) == 4 and all(red > 50 and blue > 50 for red, blue in pixels), pixels
    legend = _see(browser, "#residuals-calibration .u-legend")
    assert "before (mm)" in legend and "after (mm)" in legend
    assert browser.execute_script(SERIES_PIXELS, "#singular-values")[0][1] > 50
    # singular values at round-off (zeros of the gauge) are counted, not drawn
    sv = json.loads(browser.find_element(By.ID, "singular-values").get_attribute("data-values"))
    zeros = sum(1 for v in sv if not v > 1e-16 * max(sv))
    notes = browser.find_elements(By.ID, "singular-values-zeros")
    assert len(notes) == (1 if zeros else 0)
    if zeros:
        assert notes[0].text.startswith(f"{zeros} of {len(sv)} singular values are below round-off")
    # the parameter table with value ± sigma, the gauge ones said to be not identifiable
    table = browser.find_element(By.ID, "uncertainty")
    browser.execute_script("arguments[0].scrollIntoView()", table)
    assert table.is_displayed()
    sigmas = [e.text for e in table.find_elements(By.CSS_SELECTOR, 'td[data-status="identified"]')]
    assert sigmas and all(re.fullmatch(r"-?[\d.e+-]+ ± [\d.e+-]+", t) for t in sigmas), sigmas
    assert any(float(t.split(" ± ")[1]) > 0 for t in sigmas)
    gauge = table.find_elements(By.CSS_SELECTOR, 'td[data-status="not identifiable"]')
    assert gauge and all("not identifiable" in e.text for e in gauge)
    assert "Leg 1, dyad 1" in table.text and "standard deviation" in _see(
        browser, "#uncertainty caption"
    )
    browser.execute_script("window.scrollTo(0, 0); document.activeElement.blur()")
    region = tab_to(browser, "uncertainty-region", tabs=150, press=None)  # keyboard alone
    assert region.get_attribute("role") == "region"
    assert browser.execute_script(UNLABELLED) == []
    shots(browser, "version")
    # every script and style came from the service itself (no CDN)
    hosts = browser.execute_script(
        "return performance.getEntriesByType('resource').map(e => new URL(e.name).host)"
    )
    assert set(hosts) == {urlsplit(world.srv.url).netloc}


def test_browser_a_viewers_forged_rollback_is_refused(
    browser: Any, wait: Any, world: World, shots: Any
) -> None:
    browser.get(world.srv.url + "/console/deployments")
    assert "Rolling back needs the deployer role" in _see(browser, "main")
    with world.srv.db.read() as s:
        n = len(list(s.scalars(select(Deployment.id))))
    status = browser.execute_async_script(
        FORGED_POST, "/console/deployments/rollback", {"deployment_id": str(world.deployed_v1)}
    )
    assert status == 403
    browser.get_log("browser")  # the refused fetch is logged as a failed request: expected
    with world.srv.db.read() as s:
        assert len(list(s.scalars(select(Deployment.id)))) == n


def test_browser_a_stale_alias_move_shows_the_conflict(
    browser: Any, wait: Any, world: World, shots: Any
) -> None:
    from selenium.webdriver.common.by import By

    _sign_in_as(browser, wait, world.srv, "deployer", f"/console/versions/{world.v1}")
    assert _see(browser, "#alias-candidate .target") == "v2"
    # someone else moves 'candidate' while the page is open
    seen = _alias(world, "candidate")["etag"]
    with world.srv.api("operator") as api:
        r = api.put(
            f"/configurations/{world.config_id}/aliases/candidate",
            json={"version_id": world.v2, "reason": "touched elsewhere"},
            headers={"If-Match": seen},
        )
        assert r.status_code == 200
    browser.find_element(By.ID, "reason-candidate").send_keys("retest the old model")
    browser.find_element(By.ID, "move-candidate-button").click()
    wait.until(lambda b: b.find_elements(By.ID, "alias-conflict"))
    text = _see(browser, "#alias-conflict")
    assert "Conflict: “candidate” was not moved (412)" in text and "has changed" in text
    assert browser.switch_to.active_element.get_attribute("id") == "alias-conflict"
    browser.get_log("browser")  # the 412 answer is logged as a failed load: expected
    shots(browser, "version-conflict")
    assert _alias(world, "candidate")["version_id"] == world.v2
    # the page now holds the current ETag: moving again works, with the keyboard alone
    browser.find_element(By.ID, "reason-candidate").send_keys("retest the old model")
    tab_to(browser, "move-candidate-button", tabs=5)
    wait.until(lambda b: b.find_elements(By.ID, "alias-moved"))
    assert "“candidate” now points at v1" in _see(browser, "#alias-moved")
    assert _see(browser, "#alias-candidate td").startswith("points here") or (
        _alias(world, "candidate")["version_id"] == world.v1
    )
    assert _alias(world, "candidate")["version_id"] == world.v1


def test_browser_a_deployer_rolls_back(browser: Any, wait: Any, world: World, shots: Any) -> None:

    browser.get(world.srv.url + "/console/deployments?controller=" + world.controller)
    assert world.controller in _see(browser, "h1")
    assert "rejected (crc)" in _see(browser, f"#deployment-{world.rejected_v2}")
    assert "= pushed" in _see(browser, f"#deployment-{world.deployed_v2}")
    assert browser.execute_script(UNLABELLED) == []
    shots(browser, "deployments")
    with world.srv.db.read() as s:
        before = set(s.scalars(select(Deployment.id)))
    tab_to(browser, f"rollback-{world.deployed_v1}-button")
    wait.until(lambda b: "#deployment-" in b.current_url)
    new_id = int(browser.current_url.rsplit("#deployment-", 1)[1])
    assert new_id not in before
    row = _see(browser, f"#deployment-{new_id}")
    assert "waiting for the gateway" in row and "v1" in row
    with world.srv.api("viewer") as api:
        d = api.get(f"/deployments/{new_id}").json()
    assert (d["version_id"], d["controller"]) == (world.v1, world.controller)
    shots(browser, "deployments-rollback")


def test_browser_workflows_resume_and_approve(
    browser: Any, wait: Any, world: World, shots: Any
) -> None:
    from selenium.webdriver.common.by import By

    browser.get(world.srv.url + "/console/workflows")
    browser.find_element(By.CSS_SELECTOR, f'a[href="/console/workflows/{world.wf_failed}"]').click()
    wait.until(lambda b: _path(b) == f"/console/workflows/{world.wf_failed}")
    assert _see(browser, "#workflow-status") == "failed"
    assert "the gateway did not answer" in _see(browser, "#step-collect")
    shots(browser, "workflow-failed")
    browser.find_element(By.ID, "resume-workflow").click()
    wait.until(lambda b: b.find_element(By.ID, "workflow-status").text == "queued")
    with world.srv.api("viewer") as api:
        assert api.get(f"/workflows/{world.wf_failed}").json()["status"] == "queued"
    browser.get(world.srv.url + f"/console/workflows/{world.wf_waiting}")
    assert _see(browser, "#workflow-status") == "awaiting-approval"
    assert browser.execute_script(UNLABELLED) == []
    shots(browser, "workflow-approval")
    browser.find_element(By.ID, "approve-reason").send_keys("checked on the floor")
    browser.find_element(By.ID, "approve-workflow").click()
    wait.until(lambda b: b.find_element(By.ID, "workflow-status").text == "queued")
    assert _see(browser, "#step-approval .step-status") == "succeeded"
    assert "approved by\nops-deployer" in _see(browser, "#step-approval")
    assert _alias(world, "approved")["version_id"] == world.v2
    with world.srv.api("viewer") as api:
        wf = api.get(f"/workflows/{world.wf_waiting}").json()
    assert wf["status"] == "queued" and wf["current_step"] == "deploy"


def test_browser_schedules_chart_accuracy_and_drift(
    browser: Any, wait: Any, world: World, shots: Any
) -> None:
    from selenium.webdriver.common.by import By

    browser.get(world.srv.url + "/console/schedules")
    assert "nightly" in _see(browser, "#schedules")
    wait.until(lambda b: b.find_element(By.ID, "accuracy-chart").get_attribute("data-drawn"))
    assert browser.find_element(By.ID, "accuracy-chart").get_attribute("data-drawn") == "yes"
    caption = _see(browser, "#accuracy-caption")
    assert f"Accuracy of {world.robot} over time: 2 versions" in caption
    assert "1 drift alarm marked in red" in caption
    red, blue = browser.execute_script(SERIES_PIXELS, "#accuracy-chart")[0]
    assert red > 50 and blue > 50  # the accuracy line and the alarm marker
    legend = _see(browser, "#accuracy-chart .u-legend")
    assert "held-out accuracy (mm)" in legend and "drift alarm" in legend
    assert "0.42" in _see(browser, f"#drift-{world.flag}")
    assert browser.execute_script(UNLABELLED) == []
    shots(browser, "schedules")
