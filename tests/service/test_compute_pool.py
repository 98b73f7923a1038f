"""The FK/IK/workspace routes compute outside any transaction, in a bounded process pool.

Regression tests: a viewer's ``POST .../workspace.png`` used to hold SQLite's
write lock (``BEGIN IMMEDIATE``) while it computed, so every write of the
service waited for it and failed with ``database is locked`` after 30 s.

A real uvicorn server on a real SQLite file; the slow computations are
injected (``service.compute.views.TARGETS`` names a function of this module,
which the compute processes import), so nothing depends on the host's speed.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import pytest

from service.settings import Settings
from tests.service.conftest import ADMIN, robot_doc, uvicorn_app

H = {"Authorization": f"Bearer {ADMIN}"}
SLOW = "tests.service.test_compute_pool:slow_fk"


#: What :func:`bad_input_fk` raises, by the first joint value of the request (the route
#: takes only FK bodies, so the injected computations read their orders from it).
RAISES = ("calibration", "value-with-field", "value", "bug")


def order(x: float) -> dict[str, Any]:
    """A valid FK body whose first joint value is ``x`` (an order to the injected target)."""
    return {"joint_values": [[[float(x)]]]}


def _order(body: dict[str, Any]) -> float:
    return float(body["joint_values"][0][0][0])


def bad_input_fk(robot_json: str, body: dict[str, Any], max_poses: int) -> dict[str, Any]:
    """Runs in a compute process: the input errors the numerics raise."""
    from calibration.api import CalibrationError

    kind = RAISES[int(_order(body))]
    if kind == "calibration":
        raise CalibrationError("5 poses are too few", field="sessions")
    if kind == "value-with-field":
        raise ValueError("joint_values[2][1]: outside the joint limits")
    if kind == "value":
        raise ValueError("the leg cannot reach the platform")
    raise KeyError("a bug")


def slow_fk(robot_json: str, body: dict[str, Any], max_poses: int) -> dict[str, Any]:
    """Runs in a compute process: sleep as many seconds as the order says, then answer."""
    time.sleep(_order(body))
    return {"slept": _order(body), "pid": __import__("os").getpid()}


@dataclass
class Server:
    base: str
    app: Any
    cid: int
    rid: int

    def post_fk(self, body: dict[str, Any], timeout: float = 120) -> httpx.Response:
        return httpx.post(
            f"{self.base}/configurations/{self.cid}/fk", json=body, headers=H, timeout=timeout
        )

    def wait_busy(self, n: int, timeout: float = 60) -> None:
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            pool = getattr(self.app.state, "compute_pool", None)
            if pool is not None and pool.busy() >= n:
                return
            time.sleep(0.02)
        raise AssertionError(f"{n} compute processes never became busy")


def _serve(tmp_path: Path, **settings: Any) -> Iterator[Server]:
    s = Settings(data_dir=tmp_path, bootstrap_token=ADMIN, log_level="WARNING", **settings)
    with uvicorn_app(s) as (base, app):
        r = httpx.post(
            f"{base}/robots", json={"name": "pool", "robot": robot_doc()}, headers=H, timeout=30.0
        )
        assert r.status_code == 201, r.text
        yield Server(base, app, int(r.json()["configuration"]["id"]), int(r.json()["id"]))


@pytest.fixture
def server(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Server]:
    import service.compute.views as views

    monkeypatch.setitem(views.TARGETS, "fk", SLOW)
    yield from _serve(tmp_path, compute_workers=1, compute_timeout_s=600.0)


def _in_thread(fn: Any) -> tuple[threading.Thread, list[Any]]:
    out: list[Any] = []
    t = threading.Thread(target=lambda: out.append(fn()), daemon=True)
    t.start()
    return t, out


def test_slow_compute_does_not_block_a_write_on_sqlite(server: Server) -> None:
    t, out = _in_thread(lambda: server.post_fk(order(30)))
    server.wait_busy(1)  # the computation runs now
    t0 = time.monotonic()
    r = httpx.patch(
        f"{server.base}/robots/{server.rid}", json={"description": "moved"}, headers=H, timeout=60
    )
    took = time.monotonic() - t0
    assert r.status_code == 200, r.text
    assert t.is_alive(), "the computation should still be running"
    assert took < 10, took  # before: waited for the computation's write lock (30 s, then 500)
    server.app.state.compute_pool.close()  # end the slow computation; the request gets 503
    t.join(30)
    assert out and out[0].status_code == 503


def test_full_pool_answers_503_with_retry_after(server: Server) -> None:
    t, _ = _in_thread(lambda: server.post_fk(order(30)))
    server.wait_busy(1)
    r = server.post_fk(order(0))
    assert r.status_code == 503, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    assert int(r.headers["retry-after"]) >= 1
    assert "busy" in r.json()["detail"]
    # a cheap read is not affected
    assert (
        httpx.get(f"{server.base}/robots/{server.rid}", headers=H, timeout=30.0).status_code == 200
    )
    server.app.state.compute_pool.close()
    t.join(30)


def test_time_limit_kills_an_over_long_request(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import service.compute.views as views

    monkeypatch.setitem(views.TARGETS, "fk", SLOW)
    for srv in _serve(tmp_path, compute_workers=1, compute_timeout_s=600.0):
        r = srv.post_fk(order(0))  # the process is up and has imported this module
        assert r.status_code == 200, r.text
        first = r.json()["pid"]
        srv.app.state.compute_pool.timeout_s = 1.0  # now a short limit
        t0 = time.monotonic()
        r = srv.post_fk(order(600))
        took = time.monotonic() - t0
        assert r.status_code == 504, r.text
        assert "1 s" in r.json()["detail"]
        assert took < 60, took
        assert first not in srv.app.state.compute_pool.pids()  # killed, not left running
        with pytest.raises(ProcessLookupError):
            __import__("os").kill(first, 0)
        srv.app.state.compute_pool.timeout_s = 600.0  # the fresh process imports this module
        r = srv.post_fk(order(0))  # a fresh process serves the next request
        assert r.status_code == 200 and r.json()["pid"] != first


def test_real_routes_through_the_pool(tmp_path: Path) -> None:
    for srv in _serve(tmp_path, compute_workers=2, compute_timeout_s=120.0):
        q = [[[0.0, 0.0, 0.5], [0.0, 0.0, 0.5], [0.0, 0.0, 0.5]]]
        r = srv.post_fk({"joint_values": q})
        assert r.status_code == 200, r.text
        assert r.json()["format"] == "parcal.fk/1"
        r = srv.post_fk({"joint_values": [[[0.0]]]})  # validation in the compute process: 422
        assert r.status_code == 422 and r.json()["errors"][0]["field"] == "joint_values[0]"
        r = httpx.post(
            f"{srv.base}/configurations/{srv.cid}/workspace.png",
            json={"n_samples": 100_000},
            headers=H,
            timeout=30.0,
        )
        assert r.status_code == 422  # bounded before a process is taken
        r = httpx.post(
            f"{srv.base}/configurations/999999/fk", json={"joint_values": q}, headers=H, timeout=30
        )
        assert r.status_code == 404
        r = httpx.post(f"{srv.base}/configurations/{srv.cid}/fk", json={}, headers=H, timeout=30)
        assert r.status_code == 422 and r.json()["errors"] == [
            {"field": "joint_values", "reason": "required"}
        ]


def test_pool_outlives_the_request_thread_that_started_it() -> None:
    """The pool starts in whichever request thread comes first; that thread may end at once."""
    import json

    from kinematics.examples import thesis_robot_document
    from service.compute.pool import ComputePool

    made: list[ComputePool] = []
    t = threading.Thread(target=lambda: made.append(ComputePool(1, 120.0)))
    t.start()
    t.join()
    pool = made[0]
    try:
        time.sleep(1.0)
        doc = json.dumps(thesis_robot_document())
        q = [[[0.0, 0.0, 0.5], [0.0, 0.0, 0.5], [0.0, 0.0, 0.5]]]
        out = pool.run("service.compute.views:fk_job", doc, {"joint_values": q}, 10)
        assert out["converged"] == [True]
    finally:
        pool.close()


def test_input_errors_in_a_compute_process_are_422_naming_the_field(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import service.compute.views as views

    monkeypatch.setitem(views.TARGETS, "fk", "tests.service.test_compute_pool:bad_input_fk")
    for srv in _serve(tmp_path, compute_workers=1, compute_timeout_s=600.0):
        for kind, field, reason in [
            ("calibration", "sessions", "5 poses are too few"),
            ("value-with-field", "joint_values[2][1]", "outside the joint limits"),
            ("value", "body", "the leg cannot reach the platform"),
        ]:
            r = srv.post_fk(order(RAISES.index(kind)))
            assert r.status_code == 422, r.text  # before: RuntimeError -> 500
            assert r.headers["content-type"].startswith("application/problem+json")
            assert r.json()["errors"] == [{"field": field, "reason": reason}]
        r = srv.post_fk(order(RAISES.index("bug")))  # genuinely unexpected: still a 500 problem
        assert r.status_code == 500, r.text
        assert r.headers["content-type"].startswith("application/problem+json")
        assert "KeyError" not in r.text  # the traceback goes to the log, not the client


@pytest.mark.parametrize("prewarm", [True, False])
def test_the_pool_is_started_with_the_server_when_prewarm_is_on(
    tmp_path: Path, prewarm: bool
) -> None:
    for srv in _serve(tmp_path, compute_workers=1, compute_prewarm=prewarm):
        pool = getattr(srv.app.state, "compute_pool", None)
        if prewarm:
            assert pool is not None and len(pool.pids()) == 1  # before any compute request
        else:
            assert pool is None


def test_serve_turns_prewarm_on_by_default() -> None:
    assert Settings.model_fields["compute_prewarm"].default is True
