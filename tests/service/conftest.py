"""Fixtures: the API on a real SQLite file and on a real PostgreSQL database.

One database per backend per test session (PostgreSQL: ``CREATE DATABASE
parcal_test_<random>``, dropped at the end), created by the Alembic
migrations only. Tests use unique robot names, so they do not depend on order.
"""

from __future__ import annotations

import contextlib
import copy
import os
import socket
import threading
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import httpx
import pytest
import uvicorn
from fastapi.testclient import TestClient

from service.app import create_app
from service.db import Database, upgrade
from service.settings import Settings
from tests.conftest import scratch_postgres

ADMIN = "pcl_test-bootstrap-admin-token-0123456789"

# the apps of the tests start their compute processes on the first compute request, not
# at every TestClient/uvicorn start-up (tests that test the prewarm pass it explicitly)
os.environ.setdefault("PARCAL_COMPUTE_PREWARM", "0")


@dataclass
class Backend:
    name: str
    settings: Settings
    app: Any
    client: TestClient
    tokens: dict[str, str]

    def as_(self, role: str) -> Api:
        return Api(self.client, self.tokens[role])

    @property
    def db(self) -> Database:
        db: Database = self.app.state.db
        return db


class Api:
    """A TestClient bound to one token."""

    def __init__(self, client: TestClient, token: str | None) -> None:
        self.client = client
        self.token = token

    def _h(self, headers: dict[str, str] | None) -> dict[str, str]:
        h = dict(headers or {})
        if self.token:
            h["Authorization"] = f"Bearer {self.token}"
        return h

    def get(self, url: str, **kw: Any) -> httpx.Response:
        return self.client.get(url, headers=self._h(kw.pop("headers", None)), **kw)

    def post(self, url: str, **kw: Any) -> httpx.Response:
        return self.client.post(url, headers=self._h(kw.pop("headers", None)), **kw)

    def put(self, url: str, **kw: Any) -> httpx.Response:
        return self.client.put(url, headers=self._h(kw.pop("headers", None)), **kw)

    def patch(self, url: str, **kw: Any) -> httpx.Response:
        return self.client.patch(url, headers=self._h(kw.pop("headers", None)), **kw)

    def delete(self, url: str, **kw: Any) -> httpx.Response:
        return self.client.delete(url, headers=self._h(kw.pop("headers", None)), **kw)


def _make_backend(name: str, settings: Settings) -> Backend:
    upgrade(settings)
    app = create_app(settings)
    client = TestClient(app)
    admin = Api(client, ADMIN)
    tokens = {"admin": ADMIN}
    for role in ("viewer", "operator", "deployer"):
        r = admin.post("/tokens", json={"name": f"test-{role}", "role": role})
        assert r.status_code == 201, r.text
        tokens[role] = r.json()["token"]
    return Backend(name, settings, app, client, tokens)


@pytest.fixture(scope="session")
def sqlite_backend(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Backend]:
    d = tmp_path_factory.mktemp("parcal-sqlite")
    settings = Settings(data_dir=d, bootstrap_token=ADMIN, log_level="WARNING")
    b = _make_backend("sqlite", settings)
    yield b
    b.db.dispose()


@pytest.fixture(scope="session")
def postgres_database() -> Iterator[str]:
    with scratch_postgres("parcal_test") as url:
        yield url


@pytest.fixture(scope="session")
def postgres_backend(
    postgres_database: str, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[Backend]:
    settings = Settings(
        data_dir=tmp_path_factory.mktemp("parcal-pg"),
        database_url=postgres_database,
        bootstrap_token=ADMIN,
        log_level="WARNING",
    )
    b = _make_backend("postgresql", settings)
    yield b
    b.db.dispose()


@pytest.fixture(params=["sqlite", "postgresql"])
def backend(request: pytest.FixtureRequest) -> Backend:
    if request.param == "sqlite":
        b: Backend = request.getfixturevalue("sqlite_backend")
    else:
        b = request.getfixturevalue("postgres_backend")
    return b


# ------------------------------------------------------------------ data
def robot_doc() -> dict[str, Any]:
    from kinematics.examples import thesis_robot_document

    return copy.deepcopy(thesis_robot_document())


def unique(prefix: str = "robot") -> str:
    return f"{prefix}-{uuid.uuid4().hex[:8]}"


def session_doc(n_poses: int = 3, seed: int = 0, kind: str = "self-calibration") -> dict[str, Any]:
    import numpy as np

    rng = np.random.default_rng(seed)
    doc = robot_doc()
    jv = [
        [[float(x) for x in rng.uniform(-0.3, 0.3, len(leg["dyads"]))] for leg in doc["legs"]]
        for _ in range(n_poses)
    ]
    out: dict[str, Any] = {
        "format": "parcal.session/1",
        "kind": kind,
        "robot": doc["name"],
        "units": {"length": "mm", "angle": "rad"},
        "joint_values": jv,
    }
    if kind == "end-effector":
        T = np.eye(4)
        T[:3, 3] = [1.0, 2.0, 650.0]
        out["T_world_tool"] = [T.tolist() for _ in range(n_poses)]
    return out


def make_robot(api: Api, doc: dict[str, Any] | None = None) -> tuple[int, int]:
    """(robot id, configuration id) of a new robot with the thesis model."""
    r = api.post("/robots", json={"name": unique(), "robot": doc or robot_doc()})
    assert r.status_code == 201, r.text
    body = r.json()
    return body["id"], body["configuration"]["id"]


@contextlib.contextmanager
def uvicorn_app(settings: Settings) -> Iterator[tuple[str, Any]]:
    """The app of ``settings`` (database migrated) served by uvicorn in a thread.

    Yields ``(base URL, app)`` once the server accepts connections, on a free
    127.0.0.1 port; on exit stops the server and disposes of the database
    engine (a compute pool the app started is closed first).
    """
    upgrade(settings)
    app = create_app(settings)
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    th = threading.Thread(target=server.run, daemon=True)
    th.start()
    try:
        deadline = time.monotonic() + 120.0  # generous: the host may be loaded
        while not server.started:
            assert time.monotonic() < deadline and th.is_alive(), "server did not start"
            time.sleep(0.05)
        yield f"http://127.0.0.1:{port}", app
    finally:
        pool = getattr(app.state, "compute_pool", None)
        if pool is not None:
            pool.close()
        server.should_exit = True
        th.join(10)
        app.state.db.dispose()
