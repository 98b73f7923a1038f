"""The console's server-side rules over HTTP: session cookie, CSRF, roles, sign-out, schema.

What a person sees is tested in a browser (test_console_browser.py); here are the
rules a forged or replayed request meets, which a browser would not let a test send.
"""

from __future__ import annotations

import hashlib
import importlib
import re
from pathlib import Path

import httpx
import pytest

from service.console import service as console
from service.console.views import SESSION_COOKIE, SIGNIN_COOKIE
from service.jobs.models import Job
from tests.console.conftest import ConsoleServer, make_robot, unique

pytestmark = pytest.mark.xdist_group(name="console")  # one live server for the console tests


def _sign_in(srv: ConsoleServer, token: str, next_path: str = "/") -> httpx.Client:
    """A cookie-holding client signed in with ``token`` (the form's own CSRF round trip)."""
    c = httpx.Client(base_url=srv.url, timeout=60.0)
    r = c.get("/console/sign-in")
    assert r.status_code == 200
    form_csrf = c.cookies[SIGNIN_COOKIE]
    r = c.post(
        "/console/sign-in",
        data={"token": token, "csrf_token": form_csrf, "next": next_path},
        follow_redirects=False,
    )
    assert r.status_code == 303, r.text
    return c


def _csrf(srv: ConsoleServer, db_cookie: str) -> str:
    with srv.db.read() as s:
        found = console.session_of(s, db_cookie)
        assert found is not None
        return found.csrf_token


def _queued_job(srv: ConsoleServer) -> int:
    _, config_id = make_robot(srv, unique("http-job"))
    return srv.insert(Job(configuration_id=config_id, method="nonlinear", session_ids_json="[1]"))


def test_session_cookie_is_httponly_strict_and_opaque(console_server: ConsoleServer) -> None:
    c = httpx.Client(base_url=console_server.url, timeout=60.0)
    r = c.get("/console/sign-in")
    form_csrf = c.cookies[SIGNIN_COOKIE]
    r = c.post(
        "/console/sign-in",
        data={"token": console_server.tokens["viewer"], "csrf_token": form_csrf, "next": "/"},
        follow_redirects=False,
    )
    assert r.status_code == 303 and r.headers["location"] == "/"
    cookie = next(h for h in r.headers.get_list("set-cookie") if h.startswith(SESSION_COOKIE))
    attrs = {a.strip().lower() for a in cookie.split(";")[1:]}
    assert {"httponly", "samesite=strict", "path=/"} <= attrs
    assert "secure" not in attrs  # plain http here; https sets Secure (next test)
    value = c.cookies[SESSION_COOKIE]
    assert console_server.tokens["viewer"] not in value and len(value) >= 40
    with console_server.db.read() as s:  # only its hash is stored
        from service.console.models import ConsoleSession

        hashes = [row.session_hash for row in s.query(ConsoleSession)]
    assert value not in hashes and console._digest(value) in hashes


def test_session_cookie_is_secure_over_https(console_server: ConsoleServer) -> None:
    from fastapi.testclient import TestClient

    from service.app import create_app

    app = create_app(console_server.db.settings, database=console_server.db)
    c = TestClient(app, base_url="https://console.test")
    c.get("/console/sign-in")
    r = c.post(
        "/console/sign-in",
        data={
            "token": console_server.tokens["viewer"],
            "csrf_token": c.cookies[SIGNIN_COOKIE],
            "next": "/",
        },
        follow_redirects=False,
    )
    assert r.status_code == 303
    cookie = next(h for h in r.headers.get_list("set-cookie") if h.startswith(SESSION_COOKIE))
    assert "secure" in {a.strip().lower() for a in cookie.split(";")[1:]}


def test_sign_in_refuses_a_bad_token_a_forged_form_and_an_open_redirect(
    console_server: ConsoleServer,
) -> None:
    c = httpx.Client(base_url=console_server.url, timeout=60.0)
    c.get("/console/sign-in")
    form_csrf = c.cookies[SIGNIN_COOKIE]
    bad = c.post("/console/sign-in", data={"token": "pcl_nope", "csrf_token": form_csrf})
    assert bad.status_code == 401 and SESSION_COOKIE not in c.cookies
    # a cross-site form cannot know the sign-in cookie (double submit)
    forged = httpx.post(
        console_server.url + "/console/sign-in",
        data={"token": console_server.tokens["viewer"], "csrf_token": "guess"},
    )
    assert forged.status_code == 403 and SESSION_COOKIE not in forged.cookies
    r = c.post(
        "/console/sign-in",
        data={
            "token": console_server.tokens["viewer"],
            "csrf_token": form_csrf,
            "next": "//evil.example/x",
        },
        follow_redirects=False,
    )
    assert r.status_code == 303 and r.headers["location"] == "/"


def test_pages_need_a_session(console_server: ConsoleServer) -> None:
    for path in ("/", "/console/jobs/1", "/console/versions/1"):
        r = httpx.get(console_server.url + path, follow_redirects=False)
        assert r.status_code == 303, path
        assert r.headers["location"].startswith("/console/sign-in?next=")
    r = httpx.get(console_server.url + "/console/jobs/1/events")
    assert r.status_code == 401
    # an unknown or made-up session cookie is no session
    r = httpx.get(
        console_server.url + "/", cookies={SESSION_COOKIE: "x" * 43}, follow_redirects=False
    )
    assert r.status_code == 303


def test_a_viewers_forged_post_gets_403_as_from_the_api(console_server: ConsoleServer) -> None:
    job_id = _queued_job(console_server)
    viewer = _sign_in(console_server, console_server.tokens["viewer"])
    csrf = _csrf(console_server, viewer.cookies[SESSION_COOKIE])
    r = viewer.post(f"/console/jobs/{job_id}/cancel", data={"csrf_token": csrf})
    assert r.status_code == 403
    with console_server.api("viewer") as api:  # the API's rule for the same token
        assert api.post(f"/jobs/{job_id}/cancel").status_code == 403
        assert api.get(f"/jobs/{job_id}").json()["status"] == "queued"


def test_state_changes_need_the_sessions_csrf_token(console_server: ConsoleServer) -> None:
    job_id = _queued_job(console_server)
    op = _sign_in(console_server, console_server.tokens["operator"])
    for data in ({}, {"csrf_token": "wrong"}):
        r = op.post(f"/console/jobs/{job_id}/cancel", data=data)
        assert r.status_code == 403
    other = _sign_in(console_server, console_server.tokens["operator"])  # another session's
    r = op.post(
        f"/console/jobs/{job_id}/cancel",
        data={"csrf_token": _csrf(console_server, other.cookies[SESSION_COOKIE])},
    )
    assert r.status_code == 403
    with console_server.api() as api:
        assert api.get(f"/jobs/{job_id}").json()["status"] == "queued"
    csrf = _csrf(console_server, op.cookies[SESSION_COOKIE])
    r = op.post(
        f"/console/jobs/{job_id}/cancel", headers={"X-CSRF-Token": csrf}, follow_redirects=False
    )
    assert r.status_code == 303 and r.headers["location"] == f"/console/jobs/{job_id}"
    with console_server.api() as api:
        assert api.get(f"/jobs/{job_id}").json()["status"] == "cancelled"
    again = op.post(f"/console/jobs/{job_id}/cancel", data={"csrf_token": csrf})
    assert again.status_code == 409  # the jobs service's answer for a finished job


def test_sign_out_ends_the_session_and_a_revoked_token_too(console_server: ConsoleServer) -> None:
    c = _sign_in(console_server, console_server.tokens["viewer"])
    cookie = c.cookies[SESSION_COOKIE]
    assert c.get("/", follow_redirects=False).status_code == 200
    r = c.post(
        "/console/sign-out",
        data={"csrf_token": _csrf(console_server, cookie)},
        follow_redirects=False,
    )
    assert r.status_code == 303 and r.headers["location"] == "/console/sign-in"
    assert SESSION_COOKIE not in c.cookies  # the browser is told to drop it
    replay = httpx.get(
        console_server.url + "/", cookies={SESSION_COOKIE: cookie}, follow_redirects=False
    )
    assert replay.status_code == 303  # the kept cookie is worthless: its row is gone
    with console_server.api() as admin:  # both are in the audit trail, by the viewer
        events = admin.get("/audit", params={"limit": 1000}).json()["items"]
    mine = [e for e in events if e["actor"] == "console-viewer"]
    assert {"console.sign-in", "console.sign-out"} <= {e["action"] for e in mine}

    with console_server.api() as admin:
        r = admin.post("/tokens", json={"name": unique("short-lived"), "role": "operator"})
        token, token_id = r.json()["token"], r.json()["id"]
        c = _sign_in(console_server, token)
        assert c.get("/", follow_redirects=False).status_code == 200
        assert admin.delete(f"/tokens/{token_id}").status_code in (200, 204)
    assert c.get("/", follow_redirects=False).status_code == 303


def test_the_event_stream_is_the_apis(console_server: ConsoleServer) -> None:
    job_id = _queued_job(console_server)
    op = _sign_in(console_server, console_server.tokens["operator"])
    csrf = _csrf(console_server, op.cookies[SESSION_COOKIE])
    op.post(f"/console/jobs/{job_id}/cancel", data={"csrf_token": csrf})
    console_stream = op.get(f"/console/jobs/{job_id}/events")
    with console_server.api("viewer") as api:
        api_stream = api.get(f"/jobs/{job_id}/events")
    assert console_stream.headers["content-type"].startswith("text/event-stream")
    assert console_stream.text == api_stream.text
    assert '"status":"cancelled"' in console_stream.text


def test_the_migration_matches_the_model(tmp_path: Path) -> None:
    from tests.conftest import schema_drift

    assert [d for d in schema_drift(tmp_path) if "console_sessions" in repr(d)] == []


@pytest.mark.parametrize("method", sorted(console.DEFAULT_ITERATIONS))
def test_the_progress_bars_length_is_the_methods_default(method: str) -> None:
    modules = {
        "nonlinear": "calibration.nonlinear",
        "linear-distance": "calibration.linear",
        "linear-residue": "calibration.linear",
        "end-effector": "calibration.end_effector",
        "integrated": "calibration.integrated",
    }
    defaults = importlib.import_module(modules[method])._DEFAULTS
    assert console.DEFAULT_ITERATIONS[method] == defaults["max_iterations"]
    assert console.iteration_budget(method, {}) == defaults["max_iterations"]
    assert console.iteration_budget(method, {"max_iterations": 7}) == 7


def test_vendored_assets_are_shipped_with_their_licences() -> None:
    vendor = Path(console.__file__).parent / "static" / "vendor"
    readme = (vendor / "README.md").read_text()
    for line in re.findall(r"^([0-9a-f]{64})  (\S+)$", readme, re.M):
        digest, name = line
        assert hashlib.sha256((vendor / name).read_bytes()).hexdigest() == digest, name
    for folder in ("swagger-ui", "redoc"):
        assert (vendor / folder / "LICENSE").stat().st_size > 500


def test_fleet_pages_and_searches_and_tells_deployed_from_newest(
    console_server: ConsoleServer, monkeypatch: pytest.MonkeyPatch
) -> None:
    from tests.console.conftest import robot_doc

    prefix = unique("fleet")
    ids = [make_robot(console_server, f"{prefix}-{i}") for i in range(3)]
    config_id = ids[0][1]
    with console_server.api() as admin:
        versions = []
        for _ in range(2):
            r = admin.post(f"/configurations/{config_id}/versions", json={"robot": robot_doc()})
            assert r.status_code == 201, r.text
            versions.append(r.json()["id"])
        r = admin.put(
            f"/configurations/{config_id}/aliases/deployed", json={"version_id": versions[0]}
        )
        assert r.status_code in (200, 201), r.text
    monkeypatch.setattr(console, "FLEET_PAGE", 2)
    with console_server.db.read() as s:
        page, cursor = console.fleet(s, 0, prefix)
        assert [r.name for r in page] == [f"{prefix}-0", f"{prefix}-1"]
        assert cursor == ids[1][0]
        rest, end = console.fleet(s, cursor, prefix)
        assert [r.name for r in rest] == [f"{prefix}-2"] and end is None
        first = page[0]
        assert first.configuration_id == config_id
        assert first.deployed is not None and first.deployed.id == versions[0]
        assert first.last_version is not None and first.last_version.id == versions[1]
        assert page[1].deployed is None and page[1].last_version is None
        assert console.fleet(s, 0, prefix + "-none")[0] == []
        assert console.fleet(s, 0, "%")[0] == []  # LIKE wildcards are searched literally
