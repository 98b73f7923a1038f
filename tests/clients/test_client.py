"""The typed client against a real server (uvicorn in a thread, SQLite file), and its retries.

Every endpoint family is called through :class:`clients.api.client.Client`;
the async client is checked against the same server and for the same method
set. Retries are checked on ``httpx.MockTransport``: 503 and connection
errors are retried for idempotent calls only, with ``Retry-After`` honoured.
"""

from __future__ import annotations

import asyncio
import inspect
import json
import re
import threading
import typing
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from clients.api import client as cl
from clients.api import models as m
from clients.api.client import AsyncClient, Client, RetryPolicy
from clients.api.demo import ServerHandle, start_server
from kinematics.examples import thesis_robot_document
from kinematics.modules import thesis_assembly

ADMIN = "pcl_client-test-admin-token-0123456789"


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerHandle]:
    from service.jobs.runner import execute

    srv = start_server(tmp_path_factory.mktemp("client-api"), ADMIN)
    db = srv.app.state.db
    # stands in for the worker: run each new job in a thread of the server process
    srv.app.state.dispatch_job = lambda jid: threading.Thread(
        target=execute, args=(db, jid, "client-test"), daemon=True
    ).start()
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def admin(server: ServerHandle) -> Iterator[Client]:
    # generous: the first compute request may start the compute pool on a loaded host
    with Client(server.url, ADMIN, retry=RetryPolicy(retries=0), timeout=180.0) as c:
        yield c


_n = iter(range(100_000))


def _name(prefix: str = "robot") -> str:
    return f"{prefix}-{next(_n)}-{np.random.default_rng().integers(1 << 30)}"


def _session(n: int = 20, seed: int = 1, kind: str = "self-calibration") -> dict[str, Any]:
    from calibration.simulation import make_true_robot, simulate_session, thesis_true_errors
    from kinematics.examples import thesis_robot

    nominal = thesis_robot()
    true = make_true_robot(nominal, thesis_true_errors())
    s = simulate_session(true, n, seed, kind=kind, robot_name=nominal.name)  # type: ignore[arg-type]
    doc: dict[str, Any] = s.to_dict(nominal)
    return doc


@pytest.fixture(scope="module")
def calibrated(admin: Client) -> dict[str, Any]:
    """A robot with a configuration, two sessions and two versions (two jobs)."""
    r = admin.create_robot(_name(), robot=thesis_robot_document(), description="client test")
    assert r.configuration is not None
    cid = r.configuration.id
    s1 = admin.upload_session(cid, document=_session(20, 1), device="sim", operator="t")
    s2 = admin.upload_session(cid, document=_session(10, 2))
    j1 = admin.wait_job(admin.submit_job(cid, [s1.id], "nonlinear").id, timeout=60)
    j2 = admin.wait_job(
        admin.submit_job(cid, [s1.id], "nonlinear", validation_session_ids=[s2.id]).id,
        timeout=60,
    )
    assert j1.status == "succeeded" and j2.status == "succeeded", (j1.error, j2.error)
    return {"robot": r, "cid": cid, "s1": s1, "s2": s2, "j1": j1, "j2": j2}


# ------------------------------------------------------------------ families
def test_health_and_metrics(admin: Client) -> None:
    assert admin.health_live().status == "ok"
    ready = admin.health_ready()
    assert ready.status == "ok" and ready.checks["database"]["status"] == "ok"
    assert "parcal" in admin.metrics() or "http" in admin.metrics()


def test_tokens(admin: Client, server: ServerHandle) -> None:
    me = admin.me()
    assert me.role == "admin" and me.name == "bootstrap"
    t = admin.create_token(_name("tok"), "viewer")
    assert isinstance(t, m.TokenCreated) and t.token.startswith("pcl_") and t.role == "viewer"
    assert t.id in [x.id for x in admin.list_tokens(limit=200).items]
    with Client(server.url, t.token) as viewer:
        assert viewer.me().role == "viewer"
        with pytest.raises(cl.Forbidden) as err:
            viewer.create_robot(_name())
        assert err.value.status == 403
    admin.revoke_token(t.id)
    with (
        Client(server.url, t.token, retry=RetryPolicy(retries=0)) as revoked,
        pytest.raises(cl.Unauthorized),
    ):
        revoked.me()


def test_robots_and_configurations(admin: Client) -> None:
    name = _name()
    r = admin.create_robot(name, robot=thesis_robot_document(), label="as built")
    assert r.name == name and r.configuration is not None
    assert r.configuration.n_joints == 9 and r.configuration.label == "as built"
    got = admin.get_robot(r.id)
    assert got.current_configuration_id == r.configuration.id
    page = admin.list_robots(limit=1)
    assert len(page.items) == 1 and page.next is not None
    renamed = admin.update_robot(r.id, name=name + "-b", if_match=got.etag)
    assert renamed.name == name + "-b" and renamed.etag != got.etag
    with pytest.raises(cl.PreconditionFailed) as err:
        admin.update_robot(r.id, description="x", if_match=got.etag)
    assert err.value.current_etag == renamed.etag
    assert err.value.field == "header.If-Match"
    # a reconfiguration from a module assembly
    c2 = admin.create_configuration(r.id, assembly=thesis_assembly(), label="rebuilt")
    assert c2.source_kind == "module-assembly" and c2.id != r.configuration.id
    full = admin.get_configuration(c2.id)
    assert full.robot is not None and full.assembly is not None
    assert admin.configuration_robot(c2.id)["format"] == "parcal.robot/1"
    ids = [c.id for c in admin.list_configurations(r.id).items]
    assert ids == [r.configuration.id, c2.id]
    replaced = admin.replace_configuration(
        c2.id, {"robot": thesis_robot_document()}, if_match=full.etag
    )
    assert replaced.source_kind == "dyad-model"


def test_sessions(admin: Client, calibrated: dict[str, Any]) -> None:
    cid = calibrated["cid"]
    s1 = calibrated["s1"]
    assert s1.n_poses == 20 and s1.kind == "self-calibration"
    assert s1.provenance.device == "sim"
    assert admin.get_session(s1.id).content_hash == s1.content_hash
    doc = admin.session_document(s1.id)
    assert doc["format"] == "parcal.session/1" and len(doc["joint_values"]) == 20
    # CSV with provenance; the same Idempotency-Key replays the first answer
    csv = "q1_1,q1_2,q1_3,q2_1,q2_2,q2_3,q3_1,q3_2,q3_3\n" + "\n".join(
        ",".join(f"{x:.6f}" for x in np.array(p).ravel()) for p in doc["joint_values"][:4]
    )
    a = admin.upload_session(
        cid, csv=csv, kind="self-calibration", device="csv", idempotency_key="k1"
    )
    b = admin.upload_session(
        cid, csv=csv, kind="self-calibration", device="csv", idempotency_key="k1"
    )
    assert a.id == b.id and a.n_poses == 4 and a.provenance.device == "csv"
    assert {x.id for x in admin.list_sessions(cid, limit=200).items} >= {s1.id, a.id}
    with pytest.raises(ValueError, match="exactly one"):
        admin.upload_session(cid)


def test_jobs(admin: Client, calibrated: dict[str, Any]) -> None:
    j1: m.Job = calibrated["j1"]
    assert j1.finished and j1.result_version == "v1" and j1.timings["total_s"] > 0
    rows = admin.job_progress(j1.id, limit=500).items
    assert rows[0].iteration == 0 and rows[-1].iteration == j1.progress.iteration
    assert rows[0].value is not None and rows[-1].value is not None
    assert rows[-1].value < rows[0].value  # the metric decreased
    listed = admin.list_jobs(status="succeeded", configuration_id=calibrated["cid"]).items
    assert {j.id for j in listed} == {j1.id, calibrated["j2"].id}
    with pytest.raises(cl.Conflict):  # finished jobs cannot be cancelled
        admin.cancel_job(j1.id)
    with pytest.raises(cl.InvalidInput) as err:
        admin.submit_job(calibrated["cid"], [calibrated["s1"].id], "no-such-method")
    assert err.value.field == "method" and "unknown method" in err.value.detail


def test_versions_aliases_tags(admin: Client, calibrated: dict[str, Any]) -> None:
    cid = calibrated["cid"]
    vs = admin.list_versions(cid).items
    assert [v.label for v in vs] == ["v1", "v2"]
    v1, v2 = vs
    assert admin.get_version(v1.id).lineage.job_id == calibrated["j1"].id
    assert admin.resolve_version(cid, "v2").id == v2.id
    exported = admin.export_version(v1.id)
    assert exported["format"] == "parcal.robot/1"
    d = admin.diff_versions(v1.id, v2.id)
    assert isinstance(d, dict) and d  # per-leg twist changes and metrics
    assert admin.add_tag(v1.id, "golden") is not None
    assert "golden" in admin.get_version(v1.id).tags
    admin.remove_tag(v1.id, "golden")
    assert "golden" not in admin.get_version(v1.id).tags
    a = admin.set_alias(cid, "candidate", "v1", reason="first")
    assert a.version == "v1" and a.etag
    with pytest.raises(cl.PreconditionFailed):
        admin.set_alias(cid, "candidate", "v2", if_none_match="*")
    b = admin.set_alias(cid, "candidate", "v2", if_match=a.etag)
    assert admin.get_alias(cid, "candidate").version == "v2"
    assert [x.name for x in admin.list_aliases(cid).items] == ["candidate"]
    back = admin.rollback_alias(cid, "candidate", if_match=b.etag)
    assert back.version == "v1"
    assert admin.resolve_version(cid, "candidate").id == v1.id
    admin.delete_alias(cid, "candidate")
    with pytest.raises(cl.NotFound):
        admin.get_alias(cid, "candidate")
    imported = admin.import_version(cid, {"robot": exported, "note": "round trip"})
    assert imported.number == 3 and imported.content_hash == v1.content_hash
    with pytest.raises(cl.InvalidInput) as err:
        admin.import_version(cid, {"robot": {"format": "parcal.robot/1"}})
    assert err.value.field.startswith("robot")


def test_deployments_audit(admin: Client, calibrated: dict[str, Any], server: ServerHandle) -> None:
    v1 = admin.list_versions(calibrated["cid"]).items[0]
    d = admin.deploy(v1.id, "hub:///tmp/nowhere.sock", idempotency_key="dep-1")
    again = admin.deploy(v1.id, "hub:///tmp/nowhere.sock", idempotency_key="dep-1")
    assert again.id == d.id and d.version_id == v1.id
    assert admin.get_deployment(d.id).controller == "hub:///tmp/nowhere.sock"
    with pytest.raises(cl.Conflict):  # same key, other body
        admin.deploy(v1.id, "hub:///tmp/other.sock", idempotency_key="dep-1")
    op = admin.create_token(_name("op"), "operator")
    with Client(server.url, op.token) as c, pytest.raises(cl.Forbidden):
        c.deploy(v1.id, "x")
    recs = admin.audit(action="deployment.create", limit=200).items
    assert d.id in [r.details.get("deployment_id") for r in recs]


def test_kinematics(admin: Client, calibrated: dict[str, Any]) -> None:
    cid = calibrated["cid"]
    q = [[[0.0, 0.0, 0.5], [0.0, 0.0, 0.5], [0.0, 0.0, 0.5]]]
    out = admin.fk(cid, {"joint_values": q})
    assert len(out["T_base_platform"]) == 1
    T = out["T_base_platform"][0]
    ik = admin.ik(cid, {"T_base_platform": [T]})
    assert ik
    png = admin.workspace_png(cid, {"n_samples": 2000})
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    v1 = admin.list_versions(cid).items[0]
    out_v = admin.fk(v1.id, {"joint_values": q}, on="versions")
    assert out_v["T_base_platform"][0] != T  # the calibrated model differs from the nominal one
    with pytest.raises(ValueError, match="on"):
        admin.fk(cid, {}, on="robots")
    with pytest.raises(cl.InvalidInput) as err:
        admin.fk(cid, {"joint_values": [[[0.0], [0.0], [0.0]]]})
    assert err.value.field.startswith("joint_values[0]")


def test_schedules(admin: Client, calibrated: dict[str, Any]) -> None:
    cid = calibrated["cid"]
    s = admin.create_schedule(cid, {"method": "nonlinear", "interval_seconds": 3600, "name": "h"})
    assert s.configuration_id == cid and s.enabled and s.interval_seconds == 3600
    assert s.id in [x.id for x in admin.list_schedules(cid).items]
    assert admin.get_schedule(s.id).name == "h"
    assert admin.set_schedule_enabled(s.id, False).enabled is False
    admin.delete_schedule(s.id)
    with pytest.raises(cl.NotFound):
        admin.get_schedule(s.id)


def test_workflows_family(admin: Client) -> None:
    with pytest.raises(cl.InvalidInput) as err:
        admin.start_reconfigure({"robot_id": "x"})
    assert err.value.field == "robot_id"
    assert isinstance(admin.list_workflows().items, list)
    with pytest.raises(cl.NotFound):
        admin.get_workflow(987654)
    with pytest.raises(cl.NotFound):
        admin.resume_workflow(987654)
    with pytest.raises(cl.NotFound):
        admin.approve_workflow(987654)


# ------------------------------------------------------------------ errors
def test_problem_json_becomes_typed_error(admin: Client) -> None:
    with pytest.raises(cl.NotFound) as err:
        admin.get_robot(987654)
    e = err.value
    assert e.status == 404 and e.title == "Not found"
    assert e.detail == "robot 987654 does not exist"
    assert e.type.endswith("/not-found") and e.instance == "/robots/987654"
    assert len(e.request_id) > 0
    assert str(e) == "404 Not found: robot 987654 does not exist"
    bad = thesis_robot_document()
    bad["legs"][0]["dyads"][1]["T0"][0][0] = 7.0
    with pytest.raises(cl.InvalidInput) as err2:
        admin.create_robot(_name(), robot=bad)
    assert err2.value.field == "robot.legs[0].dyads[1].T0"
    assert "orthonormal" in err2.value.errors[0]["reason"]
    with pytest.raises(cl.Conflict):
        name = _name()
        admin.create_robot(name)
        admin.create_robot(name)


def test_error_from_non_problem_bodies() -> None:
    req = httpx.Request("GET", "http://x/y")
    e = cl.error_from_response(
        httpx.Response(502, text="Bad gateway from proxy\nmore", request=req)
    )
    assert (
        isinstance(e, cl.ServerError) and e.status == 502 and e.detail == "Bad gateway from proxy"
    )
    e2 = cl.error_from_response(httpx.Response(418, json=[1, 2], request=req))
    assert type(e2) is cl.ParcalError and e2.status == 418


# ------------------------------------------------------------------ retries
class Recorder:
    """A MockTransport handler: answers from a script, records what was sent."""

    def __init__(self, script: list[Any]) -> None:
        self.script = list(script)
        self.requests: list[httpx.Request] = []

    def __call__(self, request: httpx.Request) -> httpx.Response:
        self.requests.append(request)
        step = self.script.pop(0) if len(self.script) > 1 else self.script[0]
        if isinstance(step, Exception):
            raise step
        status, body, headers = step
        return httpx.Response(status, json=body, headers=headers)


ROBOT = {"id": 1, "name": "r"}
UNAVAILABLE: tuple[int, dict[str, Any], dict[str, str]] = (
    503,
    {"title": "Service unavailable", "status": 503, "detail": "db down"},
    {},
)


def _mock(script: list[Any], retries: int = 3) -> tuple[Client, Recorder, list[float]]:
    rec = Recorder(script)
    sleeps: list[float] = []
    c = Client(
        "http://parcal.test",
        "tok",
        transport=httpx.MockTransport(rec),
        retry=RetryPolicy(retries=retries, backoff=0.1, max_backoff=2.0),
        sleep=sleeps.append,
    )
    return c, rec, sleeps


def test_retry_503_on_get_then_success() -> None:
    c, rec, sleeps = _mock([UNAVAILABLE, UNAVAILABLE, (200, ROBOT, {})])
    assert c.get_robot(1).name == "r"
    assert len(rec.requests) == 3 and len(sleeps) == 2
    assert 0.05 <= sleeps[0] <= 0.1 and 0.1 <= sleeps[1] <= 0.2  # jittered doubling
    assert rec.requests[0].headers["authorization"] == "Bearer tok"


def test_retry_gives_up_after_the_budget() -> None:
    c, rec, _ = _mock([UNAVAILABLE], retries=2)
    with pytest.raises(cl.ServiceUnavailable) as err:
        c.get_robot(1)
    assert len(rec.requests) == 3 and err.value.detail == "db down"


def test_retry_after_header_is_honoured() -> None:
    c, _, sleeps = _mock([(503, {}, {"Retry-After": "1.5"}), (200, ROBOT, {})])
    c.get_robot(1)
    assert sleeps == [1.5]
    c2, _, sleeps2 = _mock([(503, {}, {"Retry-After": "3600"}), (200, ROBOT, {})])
    c2.get_robot(1)
    assert sleeps2 == [2.0]  # capped at max_backoff


def test_connection_error_retried_for_get_only() -> None:
    c, rec, _ = _mock([httpx.ConnectError("refused"), (200, ROBOT, {})])
    assert c.get_robot(1).id == 1 and len(rec.requests) == 2
    c2, rec2, _ = _mock([httpx.ConnectError("refused"), (201, ROBOT, {})])
    with pytest.raises(cl.ConnectionFailed) as err:
        c2.create_robot("r")  # POST without Idempotency-Key: sent once
    assert len(rec2.requests) == 1 and err.value.status == 0 and "refused" in err.value.detail
    c3, rec3, _ = _mock([httpx.ConnectError("refused")], retries=1)
    with pytest.raises(cl.ConnectionFailed):
        c3.get_robot(1)
    assert len(rec3.requests) == 2


def test_post_without_key_not_retried_on_503() -> None:
    c, rec, _ = _mock([UNAVAILABLE, (202, {}, {})])
    with pytest.raises(cl.ServiceUnavailable):
        c.cancel_job(3)
    assert len(rec.requests) == 1


def test_post_with_idempotency_key_is_retried_with_the_same_key() -> None:
    job = {"id": 7, "configuration_id": 1, "method": "nonlinear", "status": "queued"}
    c, rec, _ = _mock([UNAVAILABLE, httpx.ReadTimeout("slow"), (202, job, {})])
    assert c.submit_job(1, [2], "nonlinear").id == 7
    keys = {r.headers["idempotency-key"] for r in rec.requests}
    assert len(rec.requests) == 3 and len(keys) == 1  # one key for all attempts
    assert json.loads(rec.requests[0].content)["session_ids"] == [2]
    # without automatic keys the same POST is sent once
    rec2 = Recorder([UNAVAILABLE, (202, job, {})])
    c2 = Client(
        "http://parcal.test",
        transport=httpx.MockTransport(rec2),
        auto_idempotency=False,
        sleep=lambda s: None,
    )
    with pytest.raises(cl.ServiceUnavailable):
        c2.submit_job(1, [2], "nonlinear")
    assert len(rec2.requests) == 1 and "idempotency-key" not in rec2.requests[0].headers


def test_4xx_is_not_retried() -> None:
    c, rec, _ = _mock([(404, {"title": "Not found", "detail": "robot 1 does not exist"}, {})])
    with pytest.raises(cl.NotFound):
        c.get_robot(1)
    assert len(rec.requests) == 1


def test_call_idempotency_classification() -> None:
    calls = cl.Calls()
    assert calls.get_robot(1).idempotent
    assert calls.set_alias(1, "candidate", "v1").idempotent  # PUT
    assert calls.delete_alias(1, "candidate").idempotent
    assert not calls.create_robot("x").idempotent
    assert not calls.cancel_job(1).idempotent
    assert calls.deploy(1, "c").idempotent  # carries a key
    assert not cl.Calls(auto_idempotency=False).deploy(1, "c").idempotent


# ------------------------------------------------------------------ async
def test_async_client_same_methods_and_signatures() -> None:
    def public(cls: type) -> dict[str, inspect.Signature]:
        return {
            n: inspect.signature(f)
            for n, f in inspect.getmembers(cls, inspect.isfunction)
            if not n.startswith("_") and n not in ("close", "aclose")
        }

    sync, asyn = public(Client), public(AsyncClient)
    assert set(sync) == set(asyn)
    endpoint_names = {n for n in dir(cl.Calls) if not n.startswith("_") and n != "auto_idempotency"}
    assert endpoint_names <= set(sync)
    for name in sync:
        assert list(sync[name].parameters) == list(asyn[name].parameters), name
        if name in endpoint_names:
            assert inspect.iscoroutinefunction(getattr(AsyncClient, name)), name
    # one table: the same signature, return type (T of the builder's Call[T]) and docstring
    built = inspect.signature(cl.Calls.get_robot)
    assert built.return_annotation == "Call[m.Robot]"  # as the table writes it
    for f in (Client.get_robot, AsyncClient.get_robot):
        assert inspect.signature(f) == built.replace(return_annotation=m.Robot)
        assert f.__doc__ == cl.Calls.get_robot.__doc__ and "/robots/{robot_id}" in (f.__doc__ or "")
    assert inspect.signature(Client.wait_job).return_annotation is m.Job
    assert inspect.signature(AsyncClient.list_jobs).return_annotation == m.Page[m.Job]


def test_async_client_against_the_server(server: ServerHandle, calibrated: dict[str, Any]) -> None:
    async def go() -> tuple[Any, ...]:
        async with AsyncClient(server.url, ADMIN) as ac:
            name = _name("async")
            r = await ac.create_robot(name, robot=thesis_robot_document())
            got, page = await asyncio.gather(ac.get_robot(r.id), ac.list_robots(limit=500))
            job = await ac.wait_job(calibrated["j1"].id, timeout=10)
            try:
                await ac.get_robot(987654)
            except cl.NotFound as exc:
                nf: Exception = exc
            return r, got, page, job, nf

    r, got, page, job, nf = asyncio.run(go())
    assert got.name == r.name and r.id in [x.id for x in page.items]
    assert job.status == "succeeded"
    assert isinstance(nf, cl.NotFound) and nf.status == 404


def test_async_retry_on_503() -> None:
    rec = Recorder([UNAVAILABLE, (200, ROBOT, {})])

    async def go() -> m.Robot:
        async with AsyncClient(
            "http://parcal.test",
            transport=httpx.MockTransport(rec),
            retry=RetryPolicy(backoff=0.001),
        ) as ac:
            return await ac.get_robot(1)

    assert asyncio.run(go()).id == 1 and len(rec.requests) == 2


def test_async_waits_and_connection_failure_share_the_sync_logic() -> None:
    job = {"id": 5, "configuration_id": 1, "method": "nonlinear", "status": "running"}
    rec = Recorder([(200, job, {}), (200, job, {}), (200, {**job, "status": "succeeded"}, {})])
    seen: list[str] = []
    refused = Recorder([httpx.ConnectError("refused")])

    async def go() -> tuple[m.Job, Exception]:
        async with AsyncClient("http://parcal.test", transport=httpx.MockTransport(rec)) as ac:
            done = await ac.wait_job(5, poll=0.001, on_update=lambda j: seen.append(j.status))
        async with AsyncClient("http://parcal.test", transport=httpx.MockTransport(refused)) as ac2:
            try:
                await ac2.cancel_job(5)  # a POST without Idempotency-Key: sent once
            except cl.ConnectionFailed as exc:
                return done, exc
        raise AssertionError("no ConnectionFailed")

    done, exc = asyncio.run(go())
    assert done.status == "succeeded" and seen == ["running", "running", "succeeded"]
    assert [r.url.path for r in rec.requests] == ["/jobs/5"] * 3
    assert isinstance(exc, cl.ConnectionFailed) and "refused" in exc.detail
    assert len(refused.requests) == 1


def test_wait_job_times_out(admin: Client, calibrated: dict[str, Any]) -> None:
    job = {"id": 5, "configuration_id": 1, "method": "nonlinear", "status": "running"}
    c, rec, _ = _mock([(200, job, {})])
    with pytest.raises(TimeoutError, match="still running"):
        c.wait_job(5, timeout=0.0)
    assert len(rec.requests) >= 1


def test_models_keep_unknown_fields() -> None:
    r = m.Robot.model_validate({"id": 1, "name": "x", "colour": "red"})
    assert r.model_extra == {"colour": "red"}
    assert m.Job.model_validate(
        {"id": 1, "configuration_id": 1, "method": "m", "status": "failed"}
    ).finished
    assert not m.Workflow.model_validate(
        {"id": 1, "kind": "reconfigure", "robot_id": 1, "status": "awaiting-approval"}
    ).finished


def test_models_are_generated_from_the_service_schemas() -> None:
    """The record models are what ``python -m clients.api.models`` writes from the service's
    response models today (a changed server schema needs the models regenerated), and the
    SDK does not load the server to use them."""
    import subprocess
    import sys

    assert m.generated_section(Path(m.__file__).read_text()) == m.generate()
    for name, (ref, _, _) in m.DERIVED.items():
        module, cls = ref.split(":")
        server = getattr(__import__(module, fromlist=[cls]), cls)
        assert list(getattr(m, name).model_fields) == list(server.model_fields), name
    probe = "import sys, clients.api.client as c; print({'fastapi', 'sqlalchemy'} & {*sys.modules})"
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "set()"


def test_default_url_and_trailing_slash(tmp_path: Path) -> None:
    assert Client().base_url == "http://127.0.0.1:8000"
    assert Client("http://h:1/").base_url == "http://h:1"


def _unlisted(model: Any, raw: Any, path: str = "") -> list[str]:
    """The members of ``raw`` that the client model ``model`` does not name (recursively)."""
    if not isinstance(model, m.ApiModel) or not isinstance(raw, dict):
        return []
    out: list[str] = []
    for key, value in raw.items():
        if key not in type(model).model_fields:
            out.append(path + key)
            continue
        sub = getattr(model, key)
        pairs = zip(sub, value, strict=False) if isinstance(sub, list) else [(sub, value)]
        for i, (s, v) in enumerate(pairs):
            where = f"{path}{key}[{i}]." if isinstance(sub, list) else f"{path}{key}."
            out += _unlisted(s, v, where)
    return out


def test_models_name_every_field_the_server_sends(
    admin: Client, calibrated: dict[str, Any]
) -> None:
    """Each record the server sends parses into a client model that names all its fields."""
    cid, s1, j1 = calibrated["cid"], calibrated["s1"], calibrated["j1"]
    v1 = admin.list_versions(cid).items[0]
    # alias, deployment and schedule on a robot of this test's own (others list theirs)
    own = admin.create_robot(_name("fields"), robot=thesis_robot_document())
    assert own.configuration is not None
    own_cid = own.configuration.id
    own_v = admin.import_version(own_cid, {"robot": admin.export_version(v1.id)})
    admin.set_alias(own_cid, "approved", own_v.label)
    dep = admin.deploy(own_v.id, "hub:///tmp/nowhere.sock")
    sched = admin.create_schedule(own_cid, {"method": "nonlinear", "interval_seconds": 3600})
    calls = admin.calls
    checked: list[cl.Call[Any]] = [
        calls.health_ready(),
        calls.me(),
        calls.list_tokens(),
        calls.get_robot(calibrated["robot"].id),
        calls.list_robots(limit=5),
        calls.get_configuration(cid),
        calls.list_configurations(calibrated["robot"].id),
        calls.get_session(s1.id),
        calls.list_sessions(cid),
        calls.get_job(j1.id),
        calls.list_jobs(configuration_id=cid),
        calls.job_progress(j1.id, limit=3),
        calls.get_version(v1.id),
        calls.list_versions(cid),
        calls.get_alias(own_cid, "approved"),
        calls.list_aliases(own_cid),
        calls.get_deployment(dep.id),
        calls.list_deployments(version_id=own_v.id),
        calls.audit(limit=20),
        calls.get_schedule(sched.id),
        calls.list_schedules(own_cid),
        calls.list_workflows(),
    ]
    missing: dict[str, list[str]] = {}
    for call in checked:
        r = admin.http.request(call.method, call.path, **call.request_kwargs())
        assert r.status_code == 200, (call.path, r.text)
        if gaps := _unlisted(call.parse(r), r.json()):
            missing[f"{call.method} {call.path}"] = gaps
    assert missing == {}, json.dumps(missing, indent=1)


def _sample_call(name: str) -> cl.Call[Any]:
    """The request of endpoint ``name`` with a placeholder for each required argument."""
    build = getattr(cl.Calls(), name)
    hints = typing.get_type_hints(build)
    samples = {int: 1, str: "x", bool: True, dict: {}, list: [1]}
    args: dict[str, Any] = {}
    for p in inspect.signature(build).parameters.values():
        if p.default is inspect.Parameter.empty:
            t = hints[p.name]
            args[p.name] = samples[typing.get_origin(t) or t]
    if name == "upload_session":
        args["document"] = {}  # one of document or csv
    call: cl.Call[Any] = build(**args)
    return call


def test_every_endpoint_of_the_table_is_a_route_of_the_server(server: ServerHandle) -> None:
    """Method and path of each endpoint match a route of the server's OpenAPI document;
    where the route declares its answer's properties, the client model names them all."""
    doc = server.app.openapi()
    routes = [
        (re.compile("^" + "[^/]+".join(map(re.escape, re.split(r"\{[^/]+?\}", p))) + "$"), m_, op)
        for p, ops in doc["paths"].items()
        for m_, op in ((k.upper(), v) for k, v in ops.items())
    ]
    names = [n for n in dir(cl.Calls) if not n.startswith("_") and n != "auto_idempotency"]
    assert len(names) > 50
    unmatched: list[str] = []
    unnamed: dict[str, list[str]] = {}
    for name in names:
        call = _sample_call(name)
        ops = [op for rx, meth, op in routes if meth == call.method and rx.match(call.path)]
        if not ops:
            unmatched.append(f"{name}: {call.method} {call.path}")
            continue
        answer = typing.get_args(typing.get_type_hints(getattr(cl.Calls, name))["return"])[0]
        for status, resp in ops[0]["responses"].items():
            schema = resp.get("content", {}).get("application/json", {}).get("schema", {})
            if "$ref" in schema:
                schema = doc["components"]["schemas"][schema["$ref"].rsplit("/", 1)[-1]]
            props = set(schema.get("properties", {}))
            missing = props - set(getattr(answer, "model_fields", {}))
            if status.startswith("2") and isinstance(answer, type) and missing:
                unnamed[name] = sorted(missing)
    assert unmatched == [] and unnamed == {}
