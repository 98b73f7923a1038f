"""OpenAPI declares the 429 of the failed-auth limiter and the 503s (schemathesis'
status_code_conformance: every status an operation can answer is declared)."""

from __future__ import annotations

from tests.service.conftest import Backend

PUBLIC = ("/health", "/health/live", "/health/ready")


def test_every_authenticated_operation_declares_429_and_503(sqlite_backend: Backend) -> None:
    spec = sqlite_backend.client.get("/openapi.json").json()
    n = 0
    for path, ops in spec["paths"].items():
        if path in PUBLIC:
            continue
        for method, op in ops.items():
            n += 1
            for code in ("429", "503"):
                resp = op["responses"].get(code)
                assert resp is not None, (code, method, path)
                assert "Retry-After" in resp["headers"], (code, method, path)
                assert "application/problem+json" in resp["content"]
    assert n > 50


def test_compute_routes_keep_their_503_description(sqlite_backend: Backend) -> None:
    spec = sqlite_backend.client.get("/openapi.json").json()
    op = spec["paths"]["/configurations/{ident}/fk"]["post"]
    assert "compute process" in op["responses"]["503"]["description"]


def test_the_limiter_answers_429_with_retry_after(sqlite_backend: Backend) -> None:
    # a client address of its own: the limiter counts per address
    from fastapi.testclient import TestClient

    client = TestClient(sqlite_backend.app, client=("203.0.113.9", 50000))
    codes = [
        client.get("/robots", headers={"Authorization": "Bearer pcl_wrong-token-000"}).status_code
        for _ in range(sqlite_backend.settings.auth_failure_burst + 2)
    ]
    assert codes[-1] == 429
    r = client.get("/robots", headers={"Authorization": "Bearer pcl_wrong-token-000"})
    assert r.status_code == 429 and int(r.headers["retry-after"]) >= 1


def test_which_database_errors_count_as_a_lost_connection() -> None:
    import sqlite3

    from sqlalchemy.exc import IntegrityError, InterfaceError, OperationalError

    from service.problems import db_connection_lost

    def wrap(cls: type, orig: Exception) -> Exception:
        return cls("SELECT 1", {}, orig)

    assert db_connection_lost(wrap(OperationalError, Exception("terminating connection")))
    assert db_connection_lost(wrap(InterfaceError, Exception("connection already closed")))
    assert db_connection_lost(
        wrap(OperationalError, sqlite3.OperationalError("database is locked"))
    )
    # SQLite reports a schema bug as OperationalError too: that stays a 500
    assert not db_connection_lost(
        wrap(OperationalError, sqlite3.OperationalError("no such table: x"))
    )
    assert not db_connection_lost(wrap(IntegrityError, Exception("duplicate key")))
    assert not db_connection_lost(ValueError("not a database error"))
