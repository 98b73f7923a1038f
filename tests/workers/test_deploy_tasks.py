"""Deployment and collection tasks in real worker processes against a real controller process.

A ``celery -A workers.app worker`` subprocess (Redis broker, dedicated test db)
and a ``parcal controller-sim`` subprocess on a Unix-socket hub: the worker's
own gateway pushes the model across processes. Without a broker,
:func:`workers.deploy_tasks.attach_dispatcher` leaves the records pending and a
worker process's sweep runs them (``parcal serve``'s embedded mode); the API
process never runs one.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from devices.powercube import codec
from devices.powercube.sim import thesis_true_robot
from kinematics.examples import thesis_robot
from kinematics.robot import Robot
from service.app import create_app
from service.deployments.models import Collection, Deployment
from tests.conftest import controller_sim_process
from tests.workers.conftest import ADMIN, World

PARCAL = str(Path(sys.executable).with_name("parcal"))
H = {"Authorization": f"Bearer {ADMIN}"}


def client(w: World) -> TestClient:
    return TestClient(create_app(w.settings, database=w.db))


def add_version(c: TestClient, cid: int, robot: dict[str, Any] | None = None) -> dict[str, Any]:
    """Import ``robot`` (default: the thesis robot with its true errors) as a version."""
    robot = thesis_true_robot(thesis_robot()).to_dict() if robot is None else robot
    r = c.post(f"/configurations/{cid}/versions", json={"robot": robot}, headers=H)
    assert r.status_code == 201, r.text
    body: dict[str, Any] = r.json()
    return body


def expected_hash(c: TestClient, version_id: int) -> str:
    v = c.get(f"/versions/{version_id}", headers=H).json()
    doc = c.get(f"/versions/{version_id}/export", headers=H).json()
    return codec.model_hash(codec.encode(Robot.from_dict(doc), f"v{v['number']}")).hex()


def deployment(w: World, did: int) -> Deployment:
    with w.db.read() as s:
        d = s.get(Deployment, did)
        assert d is not None
        return d


def collection(w: World, cid: int) -> Collection:
    with w.db.read() as s:
        c = s.get(Collection, cid)
        assert c is not None
        return c


def sender(broker: str, task: str) -> Any:
    from celery import Celery

    app = Celery("parcal-test-deploy-client", broker=broker)
    app.conf.task_default_queue = "parcal"
    return lambda ident: app.send_task(task, args=[ident], queue="parcal")


OnRedis = tuple[World, int, str]


@pytest.fixture
def on_redis(redis_world: World, tmp_path: Path) -> OnRedis:
    """A world on Redis, a 10-pose configuration in it, and a socket path for a controller."""
    return redis_world, redis_world.add_configuration(n_poses=10), str(tmp_path / "pc.sock")


def test_worker_retries_until_the_controller_is_up_then_deploys(on_redis: OnRedis) -> None:
    w, cid, sock = on_redis
    with client(w) as c:
        v = add_version(c, cid)
        r = c.post(
            f"/configurations/{cid}/deployments",
            json={"version": "v1", "controller": f"hub://{sock}"},
            headers=H,
        )
        assert r.status_code == 202, r.text
        did = r.json()["id"]
        want = expected_hash(c, v["id"])
    w.start_celery("deploy")
    sender(w.env["PARCAL_BROKER_URL"], "parcal.run_deployment")(did)
    # no controller yet: the task finds the hub missing and retries with backoff
    # generous waits: a worker process on a loaded host starts and connects slowly
    w.wait(lambda: deployment(w, did).tries >= 2, 120.0, "two delivery attempts")
    assert deployment(w, did).status in ("pending", "pushing")
    with controller_sim_process(sock, "--errors", "thesis"):
        w.wait(lambda: deployment(w, did).status == "deployed", 120.0, "deployed\n" + w.logs())
        d = deployment(w, did)
        assert d.active_hash == d.model_hash == want
        assert d.attempts >= 1 and d.nack_reason is None
        # a duplicate message does nothing (the claim refuses a finished record)
        tries = d.tries
        sender(w.env["PARCAL_BROKER_URL"], "parcal.run_deployment")(did)
        time.sleep(1.5)
        assert deployment(w, did).tries == tries
        assert deployment(w, did).status == "deployed"


def test_worker_sweeps_pending_records_and_collects_a_session(on_redis: OnRedis) -> None:
    """Records whose message never arrived are found by the worker's sweep."""
    w, cid, sock = on_redis
    with controller_sim_process(sock, "--errors", "thesis"), client(w) as c:
        add_version(c, cid)
        bad = thesis_true_robot(thesis_robot()).to_dict()
        bad["legs"][2]["dyads"][0]["actuated"] = False
        bad["legs"][2]["dyads"][1]["actuated"] = True
        add_version(c, cid, bad)
        ids = []
        for ref in ("v1", "v2"):  # no dispatch hook: nothing is sent
            r = c.post(
                f"/configurations/{cid}/deployments",
                json={"version": ref, "controller": f"hub://{sock}"},
                headers=H,
            )
            assert r.status_code == 202, r.text
            ids.append(r.json()["id"])
        r = c.post(
            f"/configurations/{cid}/collections",
            json={"plan": {"n_poses": 3, "seed": 2}, "controller": f"hub://{sock}"},
            headers=H,
        )
        assert r.status_code == 202, r.text
        col = r.json()["id"]
        w.start_celery("sweep")
        w.wait(
            lambda: (
                all(deployment(w, i).status in ("deployed", "rejected") for i in ids)
                and collection(w, col).status in ("done", "failed")
            ),
            180.0,
            "swept records finished\n" + w.logs(),
        )
        ok, rejected = (deployment(w, i) for i in ids)
        # the sweep may send v2 before v1: whatever the order, v1's model is active at the end
        assert ok.status == "deployed"
        assert rejected.status == "rejected" and rejected.nack_reason == "LAYOUT"
        assert rejected.active_hash in (ok.model_hash, ok.previous_hash)
        done = collection(w, col)
        assert done.status == "done", done.detail
        doc = c.get(f"/sessions/{done.session_id}/document", headers=H).json()
        assert [len(leg) for leg in doc["joint_values"][0]] == [3, 3, 3]
        assert len(doc["joint_values"]) == 3


def test_without_a_broker_the_api_stores_and_a_worker_sweep_runs_the_records(
    sqlite_world: World,
) -> None:
    """The API's broker-less dispatch runs nothing (no thread, no bus); the records stay
    pending until a worker process sweeps them (as the embedded worker does)."""
    import threading

    from devices.powercube.sim import virtual_controller
    from workers.deploy_tasks import ThreadRunner, attach_dispatcher, left_to_worker, sweep

    w = sqlite_world
    if os.environ.get("PARCAL_BROKER_URL"):
        pytest.skip("PARCAL_BROKER_URL is set: the dispatcher would use Celery")
    cid = w.add_configuration(n_poses=10)
    with virtual_controller(prefix="emb") as (sim, controller):
        app = create_app(w.settings, database=w.db)
        with TestClient(app) as c:
            add_version(c, cid)
            attach_dispatcher(app, w.settings)
            assert app.state.dispatch_deployment is left_to_worker
            assert app.state.dispatch_collection is left_to_worker
            before = {t.name for t in threading.enumerate()}
            r = c.post(
                f"/configurations/{cid}/deployments",
                json={"version": "v1", "controller": controller},
                headers=H,
            )
            assert r.status_code == 202, r.text
            r2 = c.post(
                f"/configurations/{cid}/collections",
                json={"plan": {"n_poses": 2, "seed": 5}, "controller": controller},
                headers=H,
            )
            assert r2.status_code == 202, r2.text
            started = {t.name for t in threading.enumerate()} - before
            assert not [n for n in started if n.startswith("parcal-")], started
            assert c.get(r.headers["location"], headers=H).json()["status"] == "pending"
            assert c.get(r2.headers["location"], headers=H).json()["status"] == "pending"
            assert sim.activation_log == []
            # the worker side: what the embedded worker process does each round
            runner = ThreadRunner(w.db)
            sent = sweep(w.db, runner.deployment, runner.collection)
            assert sent == {"deployments": [r.json()["id"]], "collections": [r2.json()["id"]]}
            runner.join(60.0)
            d = c.get(r.headers["location"], headers=H).json()
            assert d["status"] == "deployed", d
            assert d["active_hash"] == sim.active.hash.hex()
            col = c.get(r2.headers["location"], headers=H).json()
            assert col["status"] == "done", col
            assert c.get(f"/sessions/{col['session_id']}", headers=H).json()["n_poses"] == 2


# --------------------------------------------------------------- one deployment task
def test_there_is_one_deployment_task_and_the_api_dispatch_sends_it(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The API's Celery dispatch (``workers.app.send_deploy``) sends the retrying task."""
    import workers.app as wapp
    import workers.deploy_tasks as dt

    assert "parcal.deploy" not in wapp.app.tasks  # the duplicate without retries is gone
    task = wapp.app.tasks["parcal.run_deployment"]
    assert task.acks_late and task.reject_on_worker_lost
    sent: list[tuple[str, list[int]]] = []
    monkeypatch.setattr(dt.app, "send_task", lambda name, args: sent.append((name, args)))
    wapp.send_deploy(7)
    assert sent == [("parcal.run_deployment", [7])]


def test_backoff_is_exponential_with_jitter_and_capped() -> None:
    import random

    from workers.deploy_tasks import _backoff
    from workers.settings import WorkerSettings

    cfg = WorkerSettings(retry_backoff_seconds=1.0, retry_backoff_max_seconds=10.0)
    rng = random.Random(1)
    delays = [[_backoff(r, cfg, rng) for r in range(6)] for _ in range(50)]
    for row in delays:
        for r, d in enumerate(row):
            assert 0.8 * min(10.0, 2.0**r) <= d <= min(10.0, 1.2 * 2.0**r)
    assert len({row[2] for row in delays}) > 10  # jittered


class _DownThenUp:
    """A gateway factory whose controller is unreachable for the first ``down`` tries."""

    def __init__(self, url: str, down: int) -> None:
        from service.deployments.service import open_gateway

        self.url, self.down, self.calls = url, down, 0
        self.real = open_gateway

    def __call__(self, controller: str, layout: Robot) -> Any:
        self.calls += 1
        if self.calls <= self.down:
            raise ConnectionRefusedError(f"{controller}: hub not listening (try {self.calls})")
        return self.real(self.url, layout)


@pytest.mark.parametrize("via", ["deploy_with_retries", "deploy_tasks.deploy", "ThreadRunner"])
def test_transient_failure_is_retried_until_deployed(
    sqlite_world: World, via: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Controller down for two tries, then up: the record ends deployed with tries = 3."""
    from devices.powercube.sim import virtual_controller
    from workers import deploy_tasks
    from workers.settings import WorkerSettings

    w = sqlite_world
    monkeypatch.setenv("PARCAL_RETRY_BACKOFF_SECONDS", "0.01")
    cid = w.add_configuration(n_poses=10)
    with virtual_controller(prefix="retry") as (sim, controller):
        factory = _DownThenUp(controller, down=2)
        slept: list[float] = []
        with client(w) as c:
            add_version(c, cid)
            r = c.post(
                f"/configurations/{cid}/deployments",
                json={"version": "v1", "controller": controller},
                headers=H,
            )
            assert r.status_code == 202, r.text
            did = r.json()["id"]
        if via == "deploy_with_retries":
            cfg = WorkerSettings(retry_backoff_seconds=0.5, retry_backoff_max_seconds=60.0)
            status = deploy_tasks.deploy_with_retries(
                w.db, did, factory, sleep=slept.append, cfg=cfg
            )
            assert len(slept) == 2 and 0.4 <= slept[0] <= 0.6 and 0.8 <= slept[1] <= 1.2
        elif via == "deploy_tasks.deploy":
            from contextlib import contextmanager

            from workers.deploy_tasks import deploy

            @contextmanager
            def plain(controller: str, layout: Robot) -> Iterator[Any]:
                with factory(controller, layout) as gw:
                    yield gw

            monkeypatch.setattr("service.deployments.service.open_gateway", plain)
            status = deploy(w.db, did)
        else:
            runner = deploy_tasks.ThreadRunner(w.db, factory)
            runner.deployment(did)
            runner.join(120.0)
            status = deployment(w, did).status
        d = deployment(w, did)
        assert status == d.status == "deployed", d.detail
        assert d.tries == 3 and factory.calls == 3
        assert d.active_hash == d.model_hash == sim.active.hash.hex()
        assert len(sim.activation_log) == 1


def test_retries_end_failed_with_the_reason_after_the_last(
    sqlite_world: World, monkeypatch: pytest.MonkeyPatch
) -> None:
    from workers import deploy_tasks
    from workers.settings import WorkerSettings

    w = sqlite_world
    cid = w.add_configuration(n_poses=10)
    with client(w) as c:
        add_version(c, cid)
        r = c.post(
            f"/configurations/{cid}/deployments",
            json={"version": "v1", "controller": "virtual://never-up"},
            headers=H,
        )
        did = r.json()["id"]
    factory = _DownThenUp("virtual://never-up", down=100)
    cfg = WorkerSettings(retry_backoff_seconds=0.0)
    status = deploy_tasks.deploy_with_retries(w.db, did, factory, sleep=lambda s: None, cfg=cfg)
    d = deployment(w, did)
    assert status == d.status == "failed"
    assert d.tries == deploy_tasks.MAX_RETRIES + 1 == factory.calls
    assert d.detail  # the reason (the API's uniform 'unreachable' text)
