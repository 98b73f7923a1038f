"""Tokens and roles, audit, migrations, health/readiness/metrics, limits, request ids, OpenAPI."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import create_engine, inspect

from service.app import SchemaMissing, create_app
from service.db import upgrade
from service.settings import Settings
from tests.service.conftest import ADMIN, Api, Backend, make_robot, robot_doc, unique


def test_every_route_needs_a_token_except_health_and_docs(backend: Backend) -> None:
    anon = Api(backend.client, None)
    for url in ("/health/live", "/health/ready", "/docs", "/openapi.json"):
        assert anon.get(url).status_code == 200, url
    for url in ("/robots", "/jobs", "/versions/1", "/metrics", "/tokens/me"):
        r = anon.get(url)
        assert r.status_code == 401, url
        assert r.headers["content-type"] == "application/problem+json"
        assert r.headers["www-authenticate"].startswith("Bearer")
    assert Api(backend.client, "pcl_wrong").get("/robots").status_code == 401
    r = backend.client.get("/robots", headers={"Authorization": "Basic abc"})
    assert r.status_code == 401


def test_roles(backend: Backend) -> None:
    viewer, op = backend.as_("viewer"), backend.as_("operator")
    assert viewer.get("/robots").status_code == 200
    assert viewer.post("/robots", json={"name": unique()}).status_code == 403
    _, cid = make_robot(op)
    v = op.post(f"/configurations/{cid}/versions", json={"robot": robot_doc()}).json()
    assert (
        viewer.put(f"/configurations/{cid}/aliases/candidate", json={"version": 1}).status_code
        == 403
    )
    assert viewer.put(f"/versions/{v['id']}/tags/x").status_code == 403
    assert op.put(f"/configurations/{cid}/aliases/approved", json={"version": 1}).status_code == 201
    assert op.put(f"/configurations/{cid}/aliases/deployed", json={"version": 1}).status_code == 403
    assert op.get("/tokens").status_code == 403
    assert backend.as_("deployer").get("/tokens").status_code == 403
    assert viewer.get("/tokens/me").json()["role"] == "viewer"


def test_token_management_and_audit(backend: Backend) -> None:
    admin = backend.as_("admin")
    r = admin.post("/tokens", json={"name": "tmp", "role": "deployer"})
    assert r.status_code == 201
    tok = r.json()
    # pcl_<public id>_<secret>: the listed prefix is the public id, no part of the secret
    assert tok["token"].startswith("pcl_") and tok["prefix"] == tok["token"][:20]
    listed = admin.get("/tokens?limit=1000").json()["items"]
    assert all("token" not in t and "token_hash" not in t for t in listed)
    new = Api(backend.client, tok["token"])
    assert new.get("/tokens/me").json()["role"] == "deployer"
    assert admin.delete(f"/tokens/{tok['id']}").status_code == 204
    assert new.get("/tokens/me").status_code == 401
    assert admin.delete(f"/tokens/{tok['id']}").status_code == 409
    assert admin.post("/tokens", json={"name": "x", "role": "god"}).status_code == 422
    ev = admin.get("/audit", params={"resource": f"tokens/{tok['id']}"}).json()["items"]
    assert [e["action"] for e in ev] == ["token.create", "token.revoke"]


def test_tokens_are_stored_hashed(backend: Backend) -> None:
    import hashlib
    import hmac

    from sqlalchemy import select

    from service.auth.models import ApiToken

    with backend.db.read() as s:
        rows = list(s.scalars(select(ApiToken)))
    hashes = [r.token_hash for r in rows]
    op = backend.tokens["operator"]
    assert op not in hashes
    assert hashlib.sha256(op.encode()).hexdigest() not in hashes  # salted, not bare SHA-256
    _, public_id, secret = op.split("_", 2)
    row = next(r for r in rows if r.lookup_key == public_id)
    assert row.kdf == "hmac-sha256" and row.salt
    salt = bytes.fromhex(row.salt)
    assert row.token_hash == hmac.new(salt, secret.encode(), hashlib.sha256).hexdigest()


def test_alias_moves_are_audited(backend: Backend) -> None:
    op, dep = backend.as_("operator"), backend.as_("deployer")
    _, cid = make_robot(op)
    for _ in range(2):
        op.post(f"/configurations/{cid}/versions", json={"robot": robot_doc()})
    r = dep.put(
        f"/configurations/{cid}/aliases/deployed",
        json={"version": 1},
        headers={"X-Request-ID": "rid-123"},
    )
    assert r.headers["x-request-id"] == "rid-123"
    dep.put(f"/configurations/{cid}/aliases/deployed", json={"version": 2})
    tag = dep.get(f"/configurations/{cid}/aliases/deployed").headers["etag"]
    assert (
        dep.delete(
            f"/configurations/{cid}/aliases/deployed", headers={"If-Match": '"x"'}
        ).status_code
        == 412
    )
    assert (
        dep.delete(f"/configurations/{cid}/aliases/deployed", headers={"If-Match": tag}).status_code
        == 204
    )
    ev = dep.get("/audit", params={"resource": f"configurations/{cid}/aliases/deployed"}).json()[
        "items"
    ]
    assert [(e["action"], e["details"].get("to")) for e in ev] == [
        ("alias.move", "v1"),
        ("alias.move", "v2"),
        ("alias.delete", None),
    ]
    assert ev[0]["request_id"] == "rid-123" and ev[1]["details"]["from"] == "v1"


def test_migration_creates_the_schema(tmp_path: Path) -> None:
    settings = Settings(data_dir=tmp_path, bootstrap_token=ADMIN)
    with pytest.raises(SchemaMissing):
        create_app(settings)  # the app never creates tables itself
    upgrade(settings)
    eng = create_engine(settings.resolved_database_url())
    names = set(inspect(eng).get_table_names())
    with eng.connect() as c:
        mode = c.exec_driver_sql("PRAGMA journal_mode").scalar()
    eng.dispose()
    assert {
        "robots",
        "configurations",
        "measurement_sessions",
        "jobs",
        "job_progress",
        "model_versions",
        "aliases",
        "version_tags",
        "api_tokens",
        "audit_events",
        "deployments",
        "idempotency_keys",
        "alembic_version",
    } <= names
    assert mode == "wal"
    app = create_app(settings)
    with TestClient(app) as c:
        assert c.get("/robots", headers={"Authorization": f"Bearer {ADMIN}"}).status_code == 200
    app.state.db.dispose()


def test_ready_metrics_openapi(backend: Backend) -> None:
    r = backend.client.get("/health/ready")
    assert r.json()["checks"]["database"]["status"] == "ok"
    assert r.json()["checks"]["database"]["dialect"] == backend.name
    m = backend.as_("viewer").get("/metrics")
    assert m.status_code == 200 and "parcal_http_requests_total" in m.text
    assert 'route="/robots"' in m.text
    spec = backend.client.get("/openapi.json").json()
    assert spec["components"]["securitySchemes"]["bearer"]["scheme"] == "bearer"
    paths = spec["paths"]
    for p in (
        "/robots",
        "/jobs",
        "/versions/{version_id}",
        "/configurations/{config_id}/aliases/{name}",
        "/versions/{version_id}/diff",
        "/configurations/{ident}/fk",
    ):
        assert p in paths, p
    post_robot = paths["/robots"]["post"]
    assert post_robot["requestBody"]["content"]["application/json"]["examples"]
    assert "security" not in paths["/health/live"]["get"]


def test_ready_reports_broker_down(backend: Backend, tmp_path: Path) -> None:
    settings = Settings(data_dir=tmp_path, broker_url="redis://127.0.0.1:1/0")
    upgrade(settings)
    app = create_app(settings)
    r = TestClient(app).get("/health/ready")
    assert r.status_code == 503 and r.json()["checks"]["broker"]["status"] == "down"
    app.state.db.dispose()


def test_fk_ik_on_configuration_and_version(sqlite_backend: Backend) -> None:
    # compute-bound and database-independent: once, on SQLite (the routes' storage is
    # tested on both backends elsewhere)
    backend = sqlite_backend
    pytest.importorskip("kinematics.fk")
    pytest.importorskip("kinematics.ik")
    import numpy as np

    op = backend.as_("operator")
    _, cid = make_robot(op)
    v = op.post(f"/configurations/{cid}/versions", json={"robot": robot_doc()}).json()
    T = np.eye(4)
    T[2, 3] = 650.0
    ik = op.post(f"/versions/{v['id']}/ik", json={"T_base_platform": [T.tolist()]})
    assert ik.status_code == 200, ik.text
    sols = ik.json()["solutions"][0]
    assert sols
    fk = op.post(f"/configurations/{cid}/fk", json={"joint_values": [sols[0]]})
    assert fk.status_code == 200, fk.text
    got = fk.json()
    assert got["converged"] == [True]
    np.testing.assert_allclose(got["T_base_platform"][0], T, atol=1e-6)
    bad = T.copy()
    bad[0, 0] = 3.0
    r = op.post(f"/versions/{v['id']}/ik", json={"T_base_platform": [bad.tolist()]})
    assert r.status_code == 422 and r.json()["errors"][0]["field"].startswith("T_base_platform")


def test_json_logs_carry_the_request_id() -> None:
    import json
    import logging

    from service.ops.middleware import JsonFormatter

    rec = logging.makeLogRecord(
        {
            "name": "parcal.access",
            "levelname": "INFO",
            "levelno": 20,
            "msg": "request",
            "request_id": "abc",
            "status": 200,
            "duration_ms": 1.5,
        }
    )
    doc = json.loads(JsonFormatter().format(rec))
    assert doc["msg"] == "request" and doc["request_id"] == "abc" and doc["status"] == 200
    assert doc["level"] == "info" and doc["ts"].endswith("Z")


def test_cli_db_upgrade_and_current(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from clients.api.cli import app

    runner = CliRunner()
    r = runner.invoke(app, ["db", "current", "--data-dir", str(tmp_path)])
    assert r.exit_code == 0 and "(empty database)" in r.output
    r = runner.invoke(app, ["db", "upgrade", "--data-dir", str(tmp_path)])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["db", "current", "--data-dir", str(tmp_path)])
    assert "up to date" in r.output
    assert (tmp_path / "parcal.db").exists()


def test_openapi_has_response_examples_and_problem_schema(backend: Backend) -> None:
    spec = backend.client.get("/openapi.json").json()
    get_v = spec["paths"]["/versions/{version_id}"]["get"]["responses"]
    assert get_v["200"]["content"]["application/json"]["example"]["label"] == "v3"
    post_job = spec["paths"]["/jobs"]["post"]["responses"]
    assert post_job["202"]["content"]["application/json"]["example"]["status"] == "queued"
    assert post_job["422"]["content"]["application/problem+json"]["schema"]["$ref"].endswith(
        "/Problem"
    )
    assert spec["components"]["schemas"]["Problem"]["example"]["errors"][0]["field"]


def test_streamed_bodies_over_the_limit_get_413(tmp_path: Path) -> None:
    """Without Content-Length (chunked) the limit is enforced while reading, on every route."""
    settings = Settings(
        data_dir=tmp_path, bootstrap_token=ADMIN, max_request_bytes=2048, log_level="WARNING"
    )
    upgrade(settings)
    app = create_app(settings)
    api = Api(TestClient(app), ADMIN)

    def chunks() -> Iterator[bytes]:
        for _ in range(10):
            yield b" " * 1000

    for url in ("/robots", "/jobs", "/configurations/1/sessions"):
        r = api.post(url, content=chunks(), headers={"Content-Type": "application/json"})
        assert r.status_code == 413, (url, r.text)
        assert r.json()["errors"][0]["field"] == "body"
    small = api.post("/robots", json={"name": "fits"})
    assert small.status_code == 201
    assert [x["name"] for x in api.get("/robots").json()["items"]] == ["fits"]
    app.state.db.dispose()


def test_concurrent_upgrades_on_postgresql(postgres_url: str) -> None:
    """Three processes upgrading one empty database at once (api, workers starting together)."""
    import os
    import subprocess
    import sys
    import uuid

    from sqlalchemy import text

    from service.db import current_revision, head_revision

    name = f"parcal_mig_{uuid.uuid4().hex[:8]}"
    admin = create_engine(postgres_url, isolation_level="AUTOCOMMIT")
    with admin.connect() as c:
        c.execute(text(f'CREATE DATABASE "{name}"'))
    try:
        url = postgres_url.rsplit("/", 1)[0] + "/" + name
        env = {**os.environ, "PARCAL_DATABASE_URL": url}
        code = (
            "from service.db import upgrade; from service.settings import Settings; "
            "upgrade(Settings())"
        )
        procs = [
            subprocess.Popen([sys.executable, "-c", code], env=env, stderr=subprocess.PIPE)
            for _ in range(3)
        ]
        # a hang guard: three interpreters importing the app on a loaded host can take minutes
        results = [
            (p.wait(300), p.stderr.read().decode()[-500:] if p.stderr else "") for p in procs
        ]
        assert all(rc == 0 for rc, _ in results), results
        assert current_revision(Settings(database_url=url)) == head_revision()
    finally:
        with admin.connect() as c:
            c.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        admin.dispose()


def test_revoked_bootstrap_token_stays_revoked(tmp_path: Path) -> None:
    settings = Settings(data_dir=tmp_path, bootstrap_token=ADMIN, log_level="WARNING")
    upgrade(settings)
    app = create_app(settings)
    admin = Api(TestClient(app), ADMIN)
    other = admin.post("/tokens", json={"name": "second-admin", "role": "admin"}).json()
    boot_id = admin.get("/tokens/me").json()["id"]
    assert Api(TestClient(app), other["token"]).delete(f"/tokens/{boot_id}").status_code == 204
    app.state.db.dispose()
    app2 = create_app(settings)  # a restart with the same environment
    assert Api(TestClient(app2), ADMIN).get("/robots").status_code == 401
    assert Api(TestClient(app2), other["token"]).get("/robots").status_code == 200
    app2.state.db.dispose()


def test_access_log_line_has_request_id_and_actor(backend: Backend) -> None:
    import io
    import json
    import logging

    from service.ops.middleware import JsonFormatter

    buf = io.StringIO()
    handler = logging.StreamHandler(buf)
    handler.setFormatter(JsonFormatter())
    lg = logging.getLogger("parcal.access")
    old_level = lg.level
    lg.addHandler(handler)
    lg.setLevel(logging.INFO)
    try:
        backend.as_("viewer").get("/robots", headers={"X-Request-ID": "log-test-1"})
    finally:
        lg.removeHandler(handler)
        lg.setLevel(old_level)
    lines = [json.loads(x) for x in buf.getvalue().splitlines()]
    line = next(x for x in lines if x.get("request_id") == "log-test-1")
    assert line["actor"] == "test-viewer" and line["status"] == 200
    assert line["route"] == "/robots" and line["duration_ms"] >= 0


def test_migrations_match_the_models(tmp_path: Path) -> None:
    """Alembic's autogenerate finds nothing to change in this issue's tables after upgrade."""
    from alembic.autogenerate import compare_metadata
    from alembic.runtime.migration import MigrationContext

    import service.models  # noqa: F401
    from service.db import Base

    mine = {
        "api_tokens",
        "audit_events",
        "robots",
        "configurations",
        "measurement_sessions",
        "jobs",
        "job_progress",
        "idempotency_keys",
        "model_versions",
        "aliases",
        "version_tags",
    }  # deployments is shared with the gateway issue's migration

    def table_of(diff: object) -> str | None:
        if isinstance(diff, list):  # modify_* entries: (op, schema, table, column, ...)
            return str(diff[0][2])
        assert isinstance(diff, tuple)
        if len(diff) > 2 and isinstance(diff[2], str):  # add_column: (op, schema, table, col)
            return diff[2]
        obj = diff[1]
        table = getattr(obj, "table", obj)
        return getattr(table, "name", None)

    settings = Settings(data_dir=tmp_path)
    upgrade(settings)
    eng = create_engine(settings.resolved_database_url())
    with eng.connect() as conn:
        diffs = compare_metadata(MigrationContext.configure(conn), Base.metadata)
    eng.dispose()
    assert [d for d in diffs if table_of(d) in mine] == []
