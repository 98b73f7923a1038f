"""Hostile input (issue 11): out-of-range ids, deep or non-finite JSON, NUL bytes and lone
surrogates, slow clients, security headers, an honest OpenAPI document, and a small
bounded schemathesis pass. Every bad request is a 4xx problem+json naming the field.
"""

from __future__ import annotations

import asyncio
import json
import re
import time
from typing import Any

import pytest

from tests.service.conftest import Backend, make_robot, robot_doc, session_doc, unique

BIG = (2**31, 2**63, 2**64)
# values for the path parameters that are not ids
_NON_ID = {"ref": "v1", "name": "candidate", "tag": "t1"}


def _problem(r: Any, statuses: tuple[int, ...], field_part: str | None = None) -> dict[str, Any]:
    assert r.status_code in statuses, (r.request.method, str(r.request.url), r.status_code, r.text)
    assert r.headers["content-type"].startswith("application/problem+json"), r.headers
    body = r.json()
    assert body["status"] == r.status_code and body["title"] and body["detail"]
    if field_part is not None and r.status_code in (400, 422):
        fields = [e["field"] for e in body.get("errors", [])]
        assert any(field_part in f for f in fields), (field_part, fields, body)
    return body


def _raw(doc: Any) -> dict[str, Any]:
    return {"content": json.dumps(doc), "headers": {"Content-Type": "application/json"}}


def _spec(backend: Backend) -> dict[str, Any]:
    spec: dict[str, Any] = backend.client.get("/openapi.json").json()
    return spec


def _routes(backend: Backend) -> list[tuple[str, str, list[str]]]:
    """(method, path template, integer path params) of every operation with an id in its path."""
    out = []
    for path, ops in _spec(backend)["paths"].items():
        for method, op in ops.items():
            ints = [
                p["name"]
                for p in op.get("parameters", [])
                if p["in"] == "path" and p["schema"].get("type") == "integer"
            ]
            if ints:
                out.append((method.upper(), path, ints))
    return out


def _url(path: str, values: dict[str, Any]) -> str:
    return re.sub(r"\{(\w+)\}", lambda m: str(values.get(m[1], _NON_ID.get(m[1], "1"))), path)


# ------------------------------------------------------------------ ids
def test_out_of_range_path_ids(backend: Backend) -> None:
    """Every route with an id in its path: 2^31, 2^63, 2^64 are a 404/422 problem, never 500."""
    admin = backend.as_("admin")
    routes = _routes(backend)
    assert len(routes) >= 45
    bad = []
    for method, path, ints in routes:
        for param in ints:
            for big in BIG:
                url = _url(path, {param: big})
                kw: dict[str, Any] = {"json": {}} if method in ("POST", "PUT", "PATCH") else {}
                r = admin.client.request(
                    method, url, headers={"Authorization": f"Bearer {admin.token}"}, **kw
                )
                try:
                    _problem(r, (404, 422), f"path.{param}")
                except AssertionError as exc:
                    bad.append(f"{method} {url}: {exc}"[:300])
    assert not bad, "\n".join(bad)


def test_out_of_range_after(backend: Backend) -> None:
    """Every paginated list: ?after= beyond the id range (or negative) is a 422 naming it."""
    admin = backend.as_("admin")
    lists = [
        path
        for path, ops in _spec(backend)["paths"].items()
        if any(p["name"] == "after" for p in ops.get("get", {}).get("parameters", []))
    ]
    assert len(lists) >= 11, lists
    bad = []
    for path in lists:
        for after in (*BIG, -1):
            r = admin.get(_url(path, {}) + f"?after={after}")
            try:
                _problem(r, (422,), "query.after")
            except AssertionError as exc:
                bad.append(f"{path}?after={after}: {exc}"[:300])
    assert not bad, "\n".join(bad)


def test_out_of_range_ids_in_bodies(backend: Backend) -> None:
    op = backend.as_("operator")
    dep = backend.as_("deployer")
    rid, cid = make_robot(op)
    r = op.post(f"/configurations/{cid}/sessions", json=session_doc(3))
    assert r.status_code == 201, r.text
    sid = r.json()["id"]
    for big in BIG:
        _problem(
            op.post(
                "/jobs", json={"configuration_id": big, "session_ids": [sid], "method": "nonlinear"}
            ),
            (422,),
            "configuration_id",
        )
        _problem(
            op.post(
                "/jobs", json={"configuration_id": cid, "session_ids": [big], "method": "nonlinear"}
            ),
            (422,),
            "session_ids[0]",
        )
        _problem(
            op.post(
                "/jobs",
                json={
                    "configuration_id": cid,
                    "session_ids": [sid],
                    "validation_session_ids": [big],
                    "method": "nonlinear",
                },
            ),
            (422,),
            "validation_session_ids[0]",
        )
        _problem(
            op.put(f"/configurations/{cid}/aliases/candidate", json={"version_id": big}),
            (422,),
            "version_id",
        )
        _problem(
            op.post(
                f"/configurations/{cid}/versions",
                json={"robot": robot_doc(), "parent_version_id": big},
            ),
            (422,),
            "parent_version_id",
        )
        _problem(
            dep.post(f"/configurations/{cid}/deployments", json={"version": big}),
            (404, 422),
            "version",
        )
        _problem(
            dep.post("/workflows/reconfigure", json={"robot_id": big, "assembly": {}}),
            (422,),
            "robot_id",
        )
        _problem(op.get(f"/jobs?configuration_id={big}"), (422,), "query.configuration_id")
        _problem(op.get(f"/deployments?version_id={big}"), (422,), "query.version_id")
        _problem(op.get(f"/versions/1/diff?other={big}"), (404, 422), "query.other")
    assert op.get(f"/configurations/{cid}/versions").json()["items"] == []
    assert rid


# ------------------------------------------------------------------ JSON bodies
def _deep(n: int) -> str:
    return "[" * n + "]" * n


def test_deeply_nested_json(backend: Backend) -> None:
    op = backend.as_("operator")
    _, cid = make_robot(op)
    for n in (100, 1_000, 100_000):
        deep = '{"session": ' + _deep(n) + "}"
        r = op.post(
            f"/configurations/{cid}/sessions",
            content=deep,
            headers={"Content-Type": "application/json"},
        )
        _problem(r, (400,), "body")
        r = op.post(
            "/robots",
            content='{"name": ' + _deep(n) + "}",
            headers={"Content-Type": "application/json"},
        )
        _problem(r, (400,), "body")
        r = op.post("/jobs", content=_deep(n), headers={"Content-Type": "application/json"})
        _problem(r, (400,), "body")
    assert op.get(f"/configurations/{cid}/sessions").json()["items"] == []


@pytest.mark.parametrize("token", ["NaN", "Infinity", "-Infinity", "1e999"])
def test_non_finite_numbers_refused(backend: Backend, token: str) -> None:
    op = backend.as_("operator")
    _, cid = make_robot(op)
    r = op.post(f"/configurations/{cid}/sessions", json=session_doc(3))
    sid = r.json()["id"]

    def post(url: str, text: str) -> Any:
        return op.post(url, content=text, headers={"Content-Type": "application/json"})

    doc = json.dumps({"robot": robot_doc(), "metrics": {"rms": 0.0}}).replace(
        '"rms": 0.0', f'"rms": {token}'
    )
    _problem(post(f"/configurations/{cid}/versions", doc), (422,), "metrics.rms")
    job = {
        "configuration_id": cid,
        "session_ids": [sid],
        "method": "nonlinear",
        "options": {"tol": 0},
    }
    text = json.dumps(job).replace('"tol": 0', f'"tol": {token}')
    _problem(post("/jobs", text), (422,), "options.tol")
    coll = json.dumps({"poses": [[0.1, 0.2, 0.3, 0.0, 0.0, 0.0]]}).replace("0.3", token)
    _problem(post(f"/configurations/{cid}/collections", coll), (422,), "poses[0][2]")
    assert op.get(f"/configurations/{cid}/versions").json()["items"] == []


def test_workspace_rotation_shape(backend: Backend) -> None:
    """A ragged or non-numeric R_base_platform is a 422, not a numpy error (fuzz find)."""
    op = backend.as_("operator")
    _, cid = make_robot(op)
    for bad in ([[1, 0, 0], [0, 1], [0, 0, 1]], [[1, 0, 0], [0, 1, 0], [0, 0, {}]], [1, 2, 3]):
        r = op.post(f"/configurations/{cid}/workspace.png", json={"R_base_platform": bad})
        _problem(r, (422,), "R_base_platform")


def test_ik_ragged_poses(sqlite_backend: Backend) -> None:
    """A ragged T_base_platform is a 422 naming the pose, not a numpy error (fuzz find)."""
    # compute-bound and database-independent: once, on SQLite (the routes' storage is
    # tested on both backends elsewhere)
    backend = sqlite_backend
    op = backend.as_("operator")
    _, cid = make_robot(op)
    eye = [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 650.0], [0, 0, 0, 1]]
    ragged = [[0.0] * 5, [0.0] * 4, [0.0] * 4, [0.0] * 4]
    for bad, field in (([ragged], "T_base_platform[0]"), ([eye, [1, 2]], "T_base_platform[1]")):
        r = op.post(f"/configurations/{cid}/ik", json={"T_base_platform": bad})
        _problem(r, (422,), field)
    r = op.post(f"/configurations/{cid}/ik", json={"T_base_platform": eye})
    assert r.status_code == 200, r.text


def test_tag_put_twice_is_documented(backend: Backend) -> None:
    op = backend.as_("operator")
    _, cid = make_robot(op)
    vid = op.post(f"/configurations/{cid}/versions", json={"robot": robot_doc()}).json()["id"]
    assert op.put(f"/versions/{vid}/tags/t").status_code == 201
    assert op.put(f"/versions/{vid}/tags/t").status_code == 200
    responses = _spec(backend)["paths"]["/versions/{version_id}/tags/{tag}"]["put"]["responses"]
    assert {"200", "201"} <= set(responses)


def test_schedule_interval_bounded(backend: Backend) -> None:
    op = backend.as_("operator")
    _, cid = make_robot(op)
    for v in (1e300, 10**30):
        r = op.post(
            f"/configurations/{cid}/schedules",
            json={"interval_seconds": v, "method": "nonlinear", "source": "sessions"},
        )
        _problem(r, (422,), "interval_seconds")


# ------------------------------------------------------------------ strings
@pytest.mark.parametrize("bad", ["a\x00b", "a\ud800b"], ids=["nul", "surrogate"])
def test_nul_and_lone_surrogates_refused(backend: Backend, bad: str) -> None:
    op = backend.as_("operator")
    admin = backend.as_("admin")
    _problem(op.post("/robots", **_raw({"name": bad})), (422,), "name")
    rid, cid = make_robot(op)
    _problem(op.patch(f"/robots/{rid}", **_raw({"description": bad})), (422,), "description")
    _problem(admin.post("/tokens", **_raw({"name": bad, "role": "viewer"})), (422,), "name")
    doc = session_doc(3)
    doc["robot"] = doc["robot"]
    r = op.post(
        f"/configurations/{cid}/sessions", **_raw({"session": doc, "provenance": {"operator": bad}})
    )
    _problem(r, (422,), "provenance.operator")
    r = op.post(f"/configurations/{cid}/versions", **_raw({"robot": robot_doc(), "note": bad}))
    _problem(r, (422,), "note")
    assert op.get(f"/configurations/{cid}/versions").json()["items"] == []


def test_nul_in_path_and_query_strings(backend: Backend) -> None:
    op = backend.as_("operator")
    dep = backend.as_("deployer")
    rid, cid = make_robot(op)
    r = op.post(f"/configurations/{cid}/versions", json={"robot": robot_doc()})
    assert r.status_code == 201, r.text
    vid = r.json()["id"]
    _problem(op.put(f"/versions/{vid}/tags/a%00b"), (422,), "path.tag")
    _problem(op.delete(f"/versions/{vid}/tags/a%00b"), (404, 422), "path.tag")
    _problem(op.get(f"/configurations/{cid}/versions/v1%00"), (404, 422), "path.ref")
    _problem(op.get(f"/configurations/{cid}/aliases/a%00b"), (404, 422), "path.name")
    _problem(
        op.put(f"/configurations/{cid}/aliases/a%00b", json={"version": "v1"}),
        (404, 422),
        "path.name",
    )
    _problem(dep.get("/audit?action=a%00b"), (422,), "query.action")
    _problem(op.get("/jobs?status=a%00b"), (422,), "query.status")
    header = ",".join(f"q{i}_{j}" for i in range(1, 4) for j in range(1, 4))
    r = op.post(
        f"/configurations/{cid}/sessions?kind=self-calibration&operator=a%00b",
        content=header + "\n" + ",".join(["0.1"] * 9) + "\n",
        headers={"Content-Type": "text/csv"},
    )
    _problem(r, (422,), "query.operator")
    assert op.get(f"/configurations/{cid}/sessions").json()["items"] == []
    assert rid


# ------------------------------------------------------------------ slow clients
def test_slow_body_gets_408(backend: Backend) -> None:
    """A body that stops arriving is answered 408 after PARCAL_BODY_TIMEOUT_SECONDS."""
    from service.app import create_app

    app = create_app(backend.settings.model_copy(update={"body_timeout_seconds": 0.5}))
    token = backend.tokens["operator"]
    sent: list[dict[str, Any]] = []

    async def receive() -> dict[str, Any]:
        if not sent:
            sent.append({})
            return {"type": "http.request", "body": b'{"name":', "more_body": True}
        await asyncio.sleep(3600)  # the client never sends the rest
        raise AssertionError("unreachable")

    messages: list[dict[str, Any]] = []

    async def send(message: dict[str, Any]) -> None:
        messages.append(message)

    scope = {
        "type": "http",
        "asgi": {"version": "3.0"},
        "http_version": "1.1",
        "method": "POST",
        "scheme": "http",
        "path": "/robots",
        "raw_path": b"/robots",
        "query_string": b"",
        "root_path": "",
        "headers": [
            (b"host", b"testserver"),
            (b"content-type", b"application/json"),
            (b"content-length", b"1000"),
            (b"authorization", f"Bearer {token}".encode()),
        ],
        "client": ("127.0.0.1", 5000),
        "server": ("testserver", 80),
        "state": {},
    }
    t0 = time.monotonic()
    asyncio.run(asyncio.wait_for(app(scope, receive, send), 10))
    dt = time.monotonic() - t0
    # answered at the body deadline, not after the client gave up (the old behaviour: > 90 s);
    # the upper bound leaves a loaded host room
    assert 0.4 < dt < 9.0, dt
    start = next(m for m in messages if m["type"] == "http.response.start")
    assert start["status"] == 408
    headers = dict(start["headers"])
    assert headers[b"content-type"] == b"application/problem+json"
    assert headers.get(b"connection") == b"close"
    body = json.loads(
        b"".join(m.get("body", b"") for m in messages if m["type"] == "http.response.body")
    )
    assert body["status"] == 408 and body["errors"][0]["field"] == "body"
    app.state.db.dispose()


def test_body_timeout_only_for_a_declared_body() -> None:
    """A request without a body (an SSE stream waiting for the disconnect) has no deadline."""
    from service.ops.middleware import Metrics, RequestMiddleware

    async def inner(scope: Any, receive: Any, send: Any) -> None:
        await asyncio.sleep(0.3)  # past the deadline, then wait for the client
        msg = await receive()
        await send({"type": "http.response.start", "status": 200, "headers": []})
        await send({"type": "http.response.body", "body": msg["type"].encode()})

    async def receive() -> dict[str, Any]:
        await asyncio.sleep(0.05)
        return {"type": "http.disconnect"}

    out: list[dict[str, Any]] = []

    async def send(message: dict[str, Any]) -> None:
        out.append(message)

    mw = RequestMiddleware(inner, max_body=1024, metrics=Metrics(), body_timeout=0.1)
    scope = {"type": "http", "method": "GET", "path": "/jobs/1/events", "headers": []}
    asyncio.run(mw(scope, receive, send))
    assert out[0]["status"] == 200 and out[1]["body"] == b"http.disconnect"


# ------------------------------------------------------------------ headers
def test_security_headers(backend: Backend) -> None:
    api = backend.as_("viewer")
    for r in (api.get("/robots"), api.get("/robots/999999"), api.client.get("/health/live")):
        assert r.headers["x-content-type-options"] == "nosniff"
        assert r.headers["x-frame-options"] == "DENY"
        assert r.headers["referrer-policy"] == "no-referrer"
        csp = r.headers["content-security-policy"]
        assert "default-src 'none'" in csp and "frame-ancestors 'none'" in csp
    for path in ("/docs", "/redoc"):
        r = backend.client.get(path)
        assert r.status_code == 200
        csp = r.headers["content-security-policy"]
        # the docs load the console's vendored assets: no CDN (they work offline)
        assert "https:" not in csp and "script-src 'self'" in csp
        assert "frame-ancestors 'none'" in csp
        assert r.headers["x-content-type-options"] == "nosniff"


# ------------------------------------------------------------------ OpenAPI
def test_openapi_declares_problem_responses(backend: Backend) -> None:
    spec = backend.client.get("/openapi.json").json()
    missing = []
    for path, ops in spec["paths"].items():
        for method, op in ops.items():
            codes = set(op["responses"])
            need = set()
            if op.get("security"):
                need.add("401")  # and 403 where the route needs more than a viewer token
                viewer_post = re.search(r"/(fk|ik|workspace\.png)$", path)
                if method != "get" and not viewer_post:
                    need.add("403")
            if op.get("parameters") or op.get("requestBody"):
                need.add("422")
            if "{" in path:
                need.add("404")
            if op.get("requestBody"):
                need |= {"400", "413"}
            for code in sorted(need - codes):
                missing.append(f"{method.upper()} {path}: {code}")
            for code, resp in op["responses"].items():
                if code[0] in "45":
                    schema = resp["content"]["application/problem+json"]["schema"]
                    assert schema == {"$ref": "#/components/schemas/Problem"}
    assert not missing, missing
    metrics = spec["paths"]["/metrics"]["get"]["responses"]["200"]["content"]
    assert len(metrics) == 1 and next(iter(metrics)).startswith("text/plain; version=")
    r = backend.as_("viewer").get("/metrics")
    assert r.headers["content-type"] == next(iter(metrics))


def test_dict_bodies_declare_their_fields(backend: Backend) -> None:
    """Free-form request bodies name their required top-level fields in the document."""
    spec = backend.client.get("/openapi.json").json()

    def schema_of(path: str, method: str) -> dict[str, Any]:
        s = spec["paths"][path][method]["requestBody"]["content"]["application/json"]["schema"]
        if "$ref" in s:
            s = spec["components"]["schemas"][s["$ref"].rsplit("/", 1)[1]]
        return dict(s)

    assert set(schema_of("/jobs", "post")["required"]) >= {"configuration_id", "session_ids"}
    assert "version" in schema_of("/configurations/{config_id}/deployments", "post")["required"]
    assert "robot" in schema_of("/configurations/{config_id}/versions", "post")["required"]
    assert "robot_id" in schema_of("/workflows/reconfigure", "post")["required"]


def test_method_not_allowed_lists_every_method(backend: Backend) -> None:
    api = backend.as_("operator")
    r = api.client.request("DELETE", "/robots/1", headers={"Authorization": f"Bearer {api.token}"})
    assert r.status_code == 405
    assert set(r.headers["allow"].replace(" ", "").split(",")) == {"GET", "PATCH"}
    r = api.client.request("PATCH", "/sessions/1/document")
    assert r.status_code == 405 and r.headers["allow"] == "GET"
    r = api.client.request("POST", "/sessions/1", headers={"Authorization": f"Bearer {api.token}"})
    assert set(r.headers["allow"].replace(" ", "").split(",")) == {"GET", "PUT", "PATCH", "DELETE"}
    assert r.headers["content-type"].startswith("application/problem+json")


def test_every_id_parameter_is_bounded(backend: Backend) -> None:
    """The OpenAPI document: every integer path/query parameter has 1 (0 for after) .. 2^31-1."""
    spec = backend.client.get("/openapi.json").json()
    bad = []
    for path, ops in spec["paths"].items():
        for method, op in ops.items():
            for p in op.get("parameters", []):
                s = p["schema"]
                s = next((x for x in s.get("anyOf", [s]) if x.get("type") == "integer"), s)
                if s.get("type") != "integer":
                    continue
                if s.get("maximum", 2**63) > 2**31 - 1 or "minimum" not in s:
                    bad.append(f"{method.upper()} {path} {p['in']}.{p['name']}: {s}")
    assert not bad, bad


def test_unique_helper_used() -> None:
    assert unique("x").startswith("x-")


# ------------------------------------------------------------------ schemathesis
@pytest.mark.extended  # `make fuzz` runs the larger pass (bench/fuzz_api.py)
def test_schemathesis_bounded_pass(tmp_path: Any) -> None:
    """A few generated cases per operation (positive and negative), in-process, on a fresh
    SQLite app: no 500, every status code, content type and body as documented (about
    290 cases in 72 operations).
    ``make fuzz`` (bench/fuzz_api.py) runs the larger pass over HTTP."""
    from hypothesis import HealthCheck, Phase, given, settings
    from hypothesis.errors import Unsatisfiable
    from schemathesis import GenerationMode
    from schemathesis.checks import not_a_server_error
    from schemathesis.openapi import from_asgi
    from schemathesis.specs.openapi.checks import (
        content_type_conformance,
        response_schema_conformance,
        status_code_conformance,
    )

    from service.app import create_app
    from service.db import upgrade
    from service.settings import Settings
    from tests.service.conftest import ADMIN, Api

    cfg = Settings(data_dir=tmp_path, bootstrap_token=ADMIN, log_level="CRITICAL")
    upgrade(cfg)
    app = create_app(cfg)
    from fastapi.testclient import TestClient

    with TestClient(app) as client:
        make_robot(Api(client, ADMIN))  # robot 1, configuration 1 exist
    schema = from_asgi("/openapi.json", app)
    checks = [
        not_a_server_error,
        status_code_conformance,
        content_type_conformance,
        response_schema_conformance,
    ]
    auth = {"Authorization": f"Bearer {ADMIN}"}
    failures: list[str] = []
    n_ops = n_cases = 0
    t0 = time.monotonic()
    for result in schema.get_all_operations():
        op = result.ok()
        if op.label == "DELETE /tokens/{token_id}":  # would revoke the run's own token
            continue
        n_ops += 1
        for mode in (GenerationMode.POSITIVE, GenerationMode.NEGATIVE):

            @settings(
                max_examples=2,
                deadline=None,
                database=None,
                derandomize=True,
                phases=[Phase.explicit, Phase.generate],
                suppress_health_check=list(HealthCheck),
            )
            @given(case=op.as_strategy(generation_mode=mode))
            def run(case: Any) -> None:
                nonlocal n_cases
                n_cases += 1
                case.call_and_validate(headers=auth, checks=checks)

            try:
                run()
            except Unsatisfiable:  # no negative input exists (an operation without inputs)
                pass
            except Exception as exc:
                failures.append(f"{op.label} ({mode.value}): {str(exc)[:600]}")
    dt = time.monotonic() - t0
    app.state.db.dispose()
    assert n_ops >= 70 and n_cases >= 150, (n_ops, n_cases)
    assert dt < 900, dt  # a hang guard only (about 45 s on 2 shared cores at load 16)
    assert not failures, "\n\n".join(failures)
