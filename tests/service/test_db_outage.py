"""A cut PostgreSQL connection (``pg_terminate_backend``) gives 503 + Retry-After, never 500.

docs/chaos.md finding 1: requests inside a transaction when the API's backends were
terminated answered 500 (an unhandled ``OperationalError``), and some got no answer
at all (uvicorn closed the keep-alive connection after the unhandled error).

Two kinds of test on a PostgreSQL database of their own:

* deterministic: an engine hook terminates the request's own backend just before a
  chosen statement runs, so the statement meets a dead connection;
* a real uvicorn server with keep-alive clients in threads while every backend of
  the database is terminated again and again.
"""

from __future__ import annotations

import threading
import time
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import create_engine, event, text

from service.app import create_app
from service.db import upgrade
from service.settings import Settings
from tests.conftest import scratch_postgres
from tests.service.conftest import ADMIN, robot_doc, session_doc, unique, uvicorn_app

H = {"Authorization": f"Bearer {ADMIN}"}
TIMEOUT = 60.0  # generous: the host is shared and loaded


@pytest.fixture
def pg_url() -> Iterator[str]:
    with scratch_postgres("parcal_test_outage") as url:
        yield url


def _settings(tmp_path: Path, url: str) -> Settings:
    return Settings(
        data_dir=tmp_path,
        database_url=url,
        bootstrap_token=ADMIN,
        log_level="WARNING",
        token_cache_seconds=0.0,  # every request looks its token up: more DB traffic
        compute_prewarm=False,
    )


def _terminate_all(url: str) -> int:
    """Cut every connection of ``url``'s database but this one; wait until they are gone."""
    eng = create_engine(url, isolation_level="AUTOCOMMIT")
    try:
        with eng.connect() as c:
            return len(
                c.execute(
                    text(
                        "SELECT pg_terminate_backend(pid, 10000) FROM pg_stat_activity "
                        "WHERE datname = current_database() AND pid <> pg_backend_pid()"
                    )
                ).all()
            )
    finally:
        eng.dispose()


class _Cutter:
    """Terminates the executing connection's backend before the next statement matching
    ``marker`` runs (``times`` times per :meth:`arm`)."""

    def __init__(self, app: Any, url: str) -> None:
        self.marker: str | None = None
        self.left = 0
        self.fired = 0
        self.admin = create_engine(url, isolation_level="AUTOCOMMIT")
        event.listen(app.state.db.engine, "before_cursor_execute", self._hook)

    def arm(self, marker: str, times: int = 1) -> None:
        self.marker, self.left = marker, times

    def _hook(self, conn: Any, cursor: Any, statement: str, *args: Any) -> None:
        if self.marker is None or self.marker not in statement:
            return
        self.left -= 1
        if self.left <= 0:
            self.marker = None
        pid = conn.connection.dbapi_connection.info.backend_pid
        with self.admin.connect() as c:
            c.execute(text("SELECT pg_terminate_backend(:p, 10000)"), {"p": pid})
        self.fired += 1


@pytest.fixture
def pg_app(tmp_path: Path, pg_url: str) -> Iterator[tuple[Any, TestClient, _Cutter]]:
    settings = _settings(tmp_path, pg_url)
    upgrade(settings)
    app = create_app(settings)
    cutter = _Cutter(app, pg_url)
    with TestClient(app, raise_server_exceptions=False) as client:
        yield app, client, cutter
    cutter.admin.dispose()
    app.state.db.dispose()


def _is_503(r: httpx.Response) -> bool:
    return (
        r.status_code == 503
        and r.headers["content-type"].startswith("application/problem+json")
        and int(r.headers["retry-after"]) >= 1
    )


def _robot(client: TestClient) -> tuple[int, int]:
    r = client.post("/robots", json={"name": unique(), "robot": robot_doc()}, headers=H)
    assert r.status_code == 201, r.text
    return r.json()["id"], r.json()["configuration"]["id"]


def test_a_read_that_loses_its_connection_is_repeated_once(pg_app: Any) -> None:
    _app, client, cutter = pg_app
    _, cid = _robot(client)
    cutter.arm("FROM configurations")
    r = client.get(f"/configurations/{cid}", headers=H)
    assert cutter.fired == 1
    assert r.status_code == 200, r.text
    cutter.arm("FROM jobs")
    r = client.get("/jobs", headers=H)
    assert cutter.fired == 2
    assert r.status_code == 200, r.text


def test_a_write_that_loses_its_connection_gets_503_with_retry_after(pg_app: Any) -> None:
    _app, client, cutter = pg_app
    _, cid = _robot(client)
    r = client.post(f"/configurations/{cid}/sessions", json=session_doc(30), headers=H)
    assert r.status_code == 201, r.text
    sid = r.json()["id"]
    body = {"configuration_id": cid, "session_ids": [sid], "method": "linear-distance"}
    key = {"Idempotency-Key": unique("job"), **H}
    cutter.arm("INSERT INTO jobs")
    r = client.post("/jobs", json=body, headers=key)
    assert cutter.fired == 1
    assert _is_503(r), (r.status_code, r.headers, r.text)
    assert r.json()["status"] == 503
    # the pool reconnects: the retry with the same key stores the job once
    r = client.post("/jobs", json=body, headers=key)
    assert r.status_code == 202, r.text
    jobs = client.get(f"/jobs?configuration_id={cid}", headers=H).json()["items"]
    assert len(jobs) == 1


def test_a_read_that_loses_its_connection_twice_gets_503(pg_app: Any) -> None:
    _app, client, cutter = pg_app
    _, cid = _robot(client)
    cutter.arm("FROM configurations", times=2)
    r = client.get(f"/configurations/{cid}", headers=H)
    assert cutter.fired == 2
    assert _is_503(r), (r.status_code, r.headers, r.text)
    assert client.get(f"/configurations/{cid}", headers=H).status_code == 200


def test_openapi_declares_503_on_every_operation_that_touches_the_database(
    pg_app: Any,
) -> None:
    _app, client, _ = pg_app
    spec = client.get("/openapi.json").json()
    for path, ops in spec["paths"].items():
        if path in ("/health", "/health/live"):
            continue
        for method, op in ops.items():
            assert "503" in op["responses"], (method, path)


def test_terminated_backends_under_keep_alive_load_never_give_500(
    tmp_path: Path, pg_url: str
) -> None:
    with uvicorn_app(_settings(tmp_path, pg_url)) as (base, _):
        with httpx.Client(base_url=base, headers=H, timeout=TIMEOUT) as c:
            cid = c.post("/robots", json={"name": unique(), "robot": robot_doc()}).json()[
                "configuration"
            ]["id"]
            sid = c.post(f"/configurations/{cid}/sessions", json=session_doc(30)).json()["id"]
        job = {"configuration_id": cid, "session_ids": [sid], "method": "linear-distance"}
        stop = threading.Event()
        seen: Counter[str] = Counter()
        bad: list[str] = []
        lock = threading.Lock()

        def client_loop(k: int) -> None:
            with httpx.Client(base_url=base, headers=H, timeout=TIMEOUT) as c:  # keep-alive
                n = 0
                while not stop.is_set():
                    n += 1
                    try:
                        if n % 4 == 0:
                            r = c.post("/jobs", json=job, headers={"Idempotency-Key": f"j{k}-{n}"})
                        elif n % 4 == 1:
                            r = c.get("/jobs")
                        else:
                            r = c.get(f"/configurations/{cid}")
                    except httpx.TransportError as exc:  # no answer at all
                        with lock:
                            bad.append(f"{type(exc).__name__}: {exc}")
                        continue
                    with lock:
                        seen[str(r.status_code)] += 1
                        if r.status_code >= 500 and not _is_503(r):
                            bad.append(f"{r.request.method} {r.request.url.path}: {r.text}")

        threads = [threading.Thread(target=client_loop, args=(k,)) for k in range(4)]
        for t in threads:
            t.start()
        cuts = 0
        try:
            for _ in range(8):
                time.sleep(0.3)
                cuts += _terminate_all(pg_url)
        finally:
            stop.set()
            for t in threads:
                t.join(TIMEOUT)
        assert cuts > 0
        assert not bad, (bad[:5], seen)
        assert set(seen) <= {"200", "202", "503"}, seen
        # after the outage every request succeeds
        with httpx.Client(base_url=base, headers=H, timeout=TIMEOUT) as c:
            for _ in range(5):
                assert c.get(f"/configurations/{cid}").status_code == 200
                assert c.get("/jobs").status_code == 200
            r = c.post("/jobs", json=job, headers={"Idempotency-Key": unique("after")})
            assert r.status_code == 202, r.text
