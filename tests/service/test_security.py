"""Security findings of issue 11: tokens, bootstrap, auth limiter, ids, schedules, controllers.

Each test names the finding it pins. Tests that need their own settings (limiter,
allow-list, a fresh token table) build their own app on a fresh SQLite file and a
fresh PostgreSQL database (``fresh``); the others use the shared backends.
"""

from __future__ import annotations

import hashlib
import socket
import stat
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import create_engine, event, select, text, update

from service.app import create_app
from service.auth.models import ApiToken
from service.db import upgrade
from service.settings import Settings
from tests.conftest import POSTGRES_URL, require_server
from tests.service.conftest import ADMIN, Api, Backend, make_robot, robot_doc

BOOT = "correct horse battery staple"  # a person-chosen bootstrap token


# ------------------------------------------------------------------ fresh apps
@dataclass
class Fresh:
    settings: Settings
    apps: list[Any]

    def app(self, **overrides: Any) -> Any:
        s = self.settings.model_copy(update=overrides) if overrides else self.settings
        a = create_app(s)
        self.apps.append(a)
        return a

    def client(self, app: Any, host: str = "testclient") -> TestClient:
        return TestClient(app, client=(host, 50000))


@pytest.fixture(params=["sqlite", "postgresql"])
def fresh(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[Callable[..., Fresh]]:
    """A factory of settings on a new, migrated database (SQLite file or PostgreSQL)."""
    made: list[Fresh] = []
    dbs: list[str] = []

    def make(**kw: Any) -> Fresh:
        kw.setdefault("bootstrap_token", BOOT)
        kw.setdefault("log_level", "WARNING")
        kw.setdefault("controllers", None)  # the default allow-list, not the tests' '*'
        d = tmp_path / f"data-{len(made)}"
        d.mkdir()
        if request.param == "postgresql":
            require_server("PostgreSQL", "127.0.0.1", 5432)
            name = f"parcal_sec_{uuid.uuid4().hex[:10]}"
            eng = create_engine(POSTGRES_URL, isolation_level="AUTOCOMMIT")
            with eng.connect() as c:
                c.execute(text(f'CREATE DATABASE "{name}"'))
            eng.dispose()
            dbs.append(name)
            kw.setdefault("database_url", POSTGRES_URL.rsplit("/", 1)[0] + "/" + name)
        settings = Settings(data_dir=d, **kw)
        upgrade(settings)
        f = Fresh(settings, [])
        made.append(f)
        return f

    yield make
    for f in made:
        for a in f.apps:
            a.state.db.dispose()
    if dbs:
        eng = create_engine(POSTGRES_URL, isolation_level="AUTOCOMMIT")
        with eng.connect() as c:
            for name in dbs:
                c.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        eng.dispose()


def _h(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def _rows(app: Any) -> list[ApiToken]:
    with app.state.db.read() as s:
        return list(s.scalars(select(ApiToken).order_by(ApiToken.id)))


# ------------------------------------------------------------------ parcal serve's token file
def test_serve_prints_the_admin_token_only_when_it_makes_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """Finding: the token was printed on every start; the file must be 0600 in a 0700 dir."""
    from clients.api.server_cmds import _first_start_token

    monkeypatch.delenv("PARCAL_BOOTSTRAP_TOKEN", raising=False)
    data = tmp_path / "new-data"
    s1 = _first_start_token(Settings(data_dir=data))
    out1 = capsys.readouterr().out
    token = s1.bootstrap_token
    path = data / "admin-token"
    assert token and token in out1 and str(path) in out1
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert stat.S_IMODE(data.stat().st_mode) == 0o700
    assert path.read_text().strip() == token

    monkeypatch.delenv("PARCAL_BOOTSTRAP_TOKEN")  # serve exports it for its children
    s2 = _first_start_token(Settings(data_dir=data))  # a restart reuses it silently
    out2 = capsys.readouterr().out
    assert s2.bootstrap_token == token
    assert token not in out2 and str(path) in out2

    path.chmod(0o644)  # a file made readable by someone else is tightened again
    monkeypatch.delenv("PARCAL_BOOTSTRAP_TOKEN")
    _first_start_token(Settings(data_dir=data))
    out3 = capsys.readouterr().out
    assert token not in out3 and stat.S_IMODE(path.stat().st_mode) == 0o600


# ------------------------------------------------------------------ hashing and prefixes
def test_no_prefix_of_a_chosen_secret_and_salted_slow_hash(fresh: Callable[..., Fresh]) -> None:
    """Finding: the bootstrap token's first 8 characters were stored and listed, and its
    hash was an unsalted SHA-256 of a person-chosen secret."""
    f = fresh()
    app = f.app()
    c = f.client(app)
    listed = c.get("/tokens", headers=_h(BOOT)).json()["items"]
    assert [t["kind"] for t in listed] == ["bootstrap"] and listed[0]["prefix"] is None
    (row,) = _rows(app)
    assert BOOT[:8] not in (row.prefix or "") + row.lookup_key + row.token_hash
    assert row.token_hash != hashlib.sha256(BOOT.encode()).hexdigest()
    assert row.kdf == "scrypt" and row.salt
    assert (
        row.token_hash
        == hashlib.scrypt(
            BOOT.encode(), salt=bytes.fromhex(row.salt), n=2**14, r=8, p=1, dklen=32
        ).hex()
    )

    # two tokens, even the same secret part, never share a hash: per-token salts
    a = c.post("/tokens", json={"name": "a", "role": "viewer"}, headers=_h(BOOT)).json()
    b = c.post("/tokens", json={"name": "b", "role": "viewer"}, headers=_h(BOOT)).json()
    assert a["prefix"] == a["token"][:20] and a["token"][21:] not in str(c.get("/tokens").text)
    rows = {r.id: r for r in _rows(app)}
    assert rows[a["id"]].salt != rows[b["id"]].salt
    assert rows[a["id"]].kdf == "hmac-sha256"
    assert c.get("/tokens/me", headers=_h(a["token"])).json()["name"] == "a"
    # the same public id with another secret is refused (compared in constant time)
    forged = a["token"][:21] + ("A" if a["token"][21] != "A" else "B") + a["token"][22:]
    assert c.get("/tokens/me", headers=_h(forged)).status_code == 401


def test_comparisons_are_constant_time(
    sqlite_backend: Backend, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A token-timing probe found nothing: every verification ends in compare_digest."""
    import hmac as hmac_mod

    import service.auth.service as auth_service
    from service.auth.service import lookup

    calls: list[int] = []
    real = hmac_mod.compare_digest

    def spy(a: Any, b: Any) -> bool:
        calls.append(1)
        return real(a, b)

    monkeypatch.setattr(auth_service.hmac, "compare_digest", spy)
    token = sqlite_backend.tokens["viewer"]
    with sqlite_backend.db.read() as s:
        assert lookup(s, token) is not None
        assert lookup(s, token[:-1] + ("x" if token[-1] != "x" else "y")) is None
    assert len(calls) == 2


def test_tokens_from_before_the_migration_keep_working(tmp_path: Path) -> None:
    """Existing rows (unsalted SHA-256, prefix) are migrated by 0006: generated tokens keep
    working; the bootstrap row loses its prefix and is re-hashed with scrypt at start."""
    import datetime as dt

    settings = Settings(
        data_dir=tmp_path, bootstrap_token=BOOT, log_level="WARNING", controllers=None
    )
    upgrade(settings, "0005_schedule_collections")
    legacy = "pcl_" + "k" * 43  # the old format: pcl_ + token_urlsafe(32)
    eng = create_engine(settings.resolved_database_url())
    now = dt.datetime.now(dt.UTC)
    with eng.begin() as c:
        for name, tok in (("bootstrap", BOOT), ("old-ci", legacy)):
            c.execute(
                text(
                    "INSERT INTO api_tokens (name, role, token_hash, prefix, created_at, "
                    "created_by_id) VALUES (:n, :r, :h, :p, :t, :by)"
                ),
                {
                    "n": name,
                    "r": "admin" if name == "bootstrap" else "operator",
                    "h": hashlib.sha256(tok.encode()).hexdigest(),
                    "p": tok[:8],
                    "t": now,
                    "by": None if name == "bootstrap" else 1,
                },
            )
    eng.dispose()
    upgrade(settings)
    app = create_app(settings)
    try:
        c = TestClient(app)
        assert c.get("/tokens/me", headers=_h(legacy)).json()["name"] == "old-ci"
        assert c.get("/tokens/me", headers=_h(BOOT)).json()["name"] == "bootstrap"
        boot, old = _rows(app)
        assert boot.prefix is None and boot.kdf == "scrypt" and boot.kind == "bootstrap"
        assert hashlib.sha256(BOOT.encode()).hexdigest() not in (boot.token_hash, boot.lookup_key)
        assert old.kdf == "sha256" and old.kind == "generated"
    finally:
        app.state.db.dispose()


# ------------------------------------------------------------------ failed-auth limiter
def test_failed_authentications_are_limited_per_address(fresh: Callable[..., Fresh]) -> None:
    """Finding: invalid tokens cost a lookup each, with no rate limit."""
    f = fresh(auth_failure_burst=3, auth_failure_rate=0.2)
    app = f.app()
    c, other = f.client(app, "10.0.0.1"), f.client(app, "10.0.0.2")
    assert c.get("/robots", headers=_h(BOOT)).status_code == 200  # verified: cached
    for _ in range(3):
        r = c.get("/robots", headers=_h("pcl_" + "0" * 16 + "_" + "x" * 43))
        assert r.status_code == 401
    r = c.get("/robots", headers=_h("nope"))
    assert r.status_code == 429
    assert r.headers["content-type"] == "application/problem+json"
    assert 1 <= int(r.headers["retry-after"]) <= 5
    assert r.json()["errors"][0]["field"] == "Authorization"
    assert c.get("/robots", headers=_h(BOOT)).status_code == 200  # a cached token still works
    assert other.get("/robots", headers=_h("nope")).status_code == 401  # another address
    time.sleep(5.1)  # one unit back at 0.2/s
    assert c.get("/robots", headers=_h("nope")).status_code == 401
    assert c.get("/robots", headers=_h("nope")).status_code == 429


def test_malformed_tokens_cost_no_database_lookup(fresh: Callable[..., Fresh]) -> None:
    f = fresh(token_cache_seconds=0.0)
    app = f.app()
    c = f.client(app)
    statements: list[str] = []

    def seen(_conn: Any, _cur: Any, stmt: str, *_: Any) -> None:
        statements.append(stmt)

    event.listen(app.state.db.engine, "before_cursor_execute", seen)
    try:
        for bad in ("x", "pcl_short", "pcl_" + "z" * 600, BOOT + "x", "Zm9vOmJhcg=="):
            assert c.get("/robots", headers=_h(bad)).status_code == 401
        assert not [s for s in statements if "api_tokens" in s]
        assert c.get("/robots", headers=_h("pcl_" + "0" * 16 + "_" + "x" * 43)).status_code == 401
        assert len([s for s in statements if "api_tokens" in s]) == 1  # one indexed lookup
    finally:
        event.remove(app.state.db.engine, "before_cursor_execute", seen)


def test_failure_limiter_bucket() -> None:
    from service.auth.authn import FailureLimiter

    now = [0.0]
    lim = FailureLimiter(2, 0.5, clock=lambda: now[0])
    assert lim.retry_after("a") is None
    lim.failed("a")
    lim.failed("a")
    assert lim.retry_after("a") == pytest.approx(2.0)
    assert lim.retry_after("b") is None
    now[0] = 2.0
    assert lim.retry_after("a") is None
    assert FailureLimiter(0, 1.0).retry_after("a") is None  # burst 0: off


# ------------------------------------------------------------------ the last admin, bootstrap
def test_the_last_admin_token_cannot_be_revoked(fresh: Callable[..., Fresh]) -> None:
    """Finding: revoking the last admin token locked everyone out, even after a restart."""
    f = fresh()
    app = f.app()
    c = f.client(app)
    boot_id = c.get("/tokens/me", headers=_h(BOOT)).json()["id"]
    r = c.delete(f"/tokens/{boot_id}", headers=_h(BOOT))
    assert r.status_code == 409 and r.json()["reason"] == "last-admin"
    assert r.headers["content-type"] == "application/problem+json"
    assert r.json()["errors"][0]["field"] == "token_id"
    second = c.post("/tokens", json={"name": "admin-2", "role": "admin"}, headers=_h(BOOT)).json()
    assert c.delete(f"/tokens/{second['id']}", headers=_h(BOOT)).status_code == 204
    assert c.delete(f"/tokens/{boot_id}", headers=_h(BOOT)).status_code == 409
    assert c.get("/robots", headers=_h(BOOT)).status_code == 200


def test_bootstrap_is_installed_again_when_no_admin_is_left(fresh: Callable[..., Fresh]) -> None:
    """The documented way back in: on start, PARCAL_BOOTSTRAP_TOKEN becomes an admin token
    again when no active admin token exists (e.g. a database from before the 409 rule)."""
    f = fresh()
    app = f.app()
    c = f.client(app)
    op = c.post("/tokens", json={"name": "op", "role": "operator"}, headers=_h(BOOT)).json()
    from service.db import utcnow

    with app.state.db.transaction() as s:  # every admin revoked behind the API's back
        s.execute(update(ApiToken).where(ApiToken.role == "admin").values(revoked_at=utcnow()))
    app.state.token_cache.clear()
    assert c.get("/robots", headers=_h(BOOT)).status_code == 401
    app2 = f.app()  # a restart with the same environment
    c2 = f.client(app2)
    me = c2.get("/tokens/me", headers=_h(BOOT))
    assert me.status_code == 200 and me.json()["role"] == "admin"
    assert c2.get("/tokens/me", headers=_h(op["token"])).json()["role"] == "operator"
    kinds = [(r.kind, r.revoked_at is None) for r in _rows(app2) if r.kind == "bootstrap"]
    assert sorted(kinds) == [("bootstrap", False), ("bootstrap", True)]
    app3 = f.app()  # and a further restart installs nothing more
    assert len(_rows(app3)) == len(_rows(app2))


# ------------------------------------------------------------------ canonical ids
@pytest.mark.parametrize("raw", ["1.0", "%201", "+1", "01", "0", "-1", "1e0", "99999999999"])
def test_token_ids_must_be_canonical(sqlite_backend: Backend, raw: str) -> None:
    """Finding: token ids 1.0, ' 1', '+1' and '01' all meant token 1."""
    admin = sqlite_backend.as_("admin")
    r = admin.delete(f"/tokens/{raw}")
    assert r.status_code == 422, r.text
    assert r.headers["content-type"] == "application/problem+json"
    assert "token_id" in r.json()["errors"][0]["field"]
    assert admin.get("/tokens/me").status_code == 200


# ------------------------------------------------------------------ schedules
def test_auto_deploy_schedules_need_the_deployer_role_to_change(backend: Backend) -> None:
    """Finding: an operator could re-enable or delete a deployer's auto-deploy schedule."""
    op, dep = backend.as_("operator"), backend.as_("deployer")
    _, cid = make_robot(op)
    body = {"interval_seconds": 3600, "method": "nonlinear", "policy": "auto-deploy"}
    r = dep.post(f"/configurations/{cid}/schedules", json={**body, "enabled": False})
    assert r.status_code == 201, r.text
    sid = r.json()["id"]
    r = op.patch(f"/schedules/{sid}", json={"enabled": True})
    assert r.status_code == 403 and "deployer" in r.json()["detail"]
    assert op.delete(f"/schedules/{sid}").status_code == 403
    assert op.get(f"/schedules/{sid}").json()["enabled"] is False
    assert dep.patch(f"/schedules/{sid}", json={"enabled": True}).json()["enabled"] is True
    # a propose schedule stays the operator's to change
    r = op.post(f"/configurations/{cid}/schedules", json={**body, "policy": "propose"})
    pid = r.json()["id"]
    assert op.patch(f"/schedules/{pid}", json={"enabled": False}).status_code == 200
    assert op.delete(f"/schedules/{pid}").status_code == 204
    assert dep.delete(f"/schedules/{sid}").status_code == 204


@pytest.mark.parametrize("value", [1e300, 10**400, 366 * 86400 + 1, 59, -1])
def test_schedule_interval_bounds(backend: Backend, value: float) -> None:
    """Finding: oversized interval_seconds gave 500."""
    op = backend.as_("operator")
    _, cid = make_robot(op)
    r = op.post(
        f"/configurations/{cid}/schedules",
        content=f'{{"interval_seconds": {value}, "method": "nonlinear"}}',
        headers={"Content-Type": "application/json"},
    )
    assert r.status_code == 422, r.text
    assert r.json()["errors"][0]["field"] == "interval_seconds"


# ------------------------------------------------------------------ controllers
def _deployable(c: TestClient, token: str) -> tuple[int, int]:
    api = Api(c, token)
    _, cid = make_robot(api)
    v = api.post(f"/configurations/{cid}/versions", json={"robot": robot_doc()}).json()
    return cid, v["id"]


@pytest.mark.parametrize(
    "controller",
    [
        "hub://localhost:6379",
        "hub://127.0.0.1:6379",
        "hub:///var/run/docker.sock",
        "hub:///tmp/../etc/x.sock",
        "hub://127.0.0.1:6379/x",
        "virtual://probe",
    ],
)
def test_controllers_outside_the_allow_list_are_refused(
    fresh: Callable[..., Fresh], controller: str
) -> None:
    """Finding: the controller field could probe the host (TCP ports, any Unix socket)."""
    f = fresh()
    app = f.app()
    c = f.client(app)
    cid, vid = _deployable(c, BOOT)
    for url, body in (
        (f"/configurations/{cid}/deployments", {"version": "v1", "controller": controller}),
        (f"/versions/{vid}/deployments", {"controller": controller}),
        (f"/configurations/{cid}/collections", {"plan": {"n_poses": 2}, "controller": controller}),
    ):
        r = c.post(url, json=body, headers=_h(BOOT))
        assert r.status_code == 422, (url, r.text)
        assert r.json()["errors"][0]["field"] == "controller"
        for word in ("refused", "no such file", "not a parcal"):
            assert word not in r.text.lower()
    r = c.post(
        "/workflows/reconfigure",
        json={"robot_id": 1, "assembly": {}, "controller": controller},
        headers=_h(BOOT),
    )
    assert r.status_code == 422 and r.json()["errors"][0]["field"] == "controller"


def test_allowed_controllers(fresh: Callable[..., Fresh]) -> None:
    from service.deployments.service import allowed_controllers

    f = fresh()
    sock = f.settings.data_dir.resolve() / "can.sock"
    assert allowed_controllers(f.settings) == [f"hub://{sock}"]
    s = f.settings.model_copy(
        update={"controllers": "hub:///run/a.sock, hub://127.0.0.1:5000", "controller_url": None}
    )
    assert allowed_controllers(s) == ["hub:///run/a.sock", "hub://127.0.0.1:5000"]
    s = s.model_copy(update={"controller_url": "virtual://line-1"})
    assert allowed_controllers(s) == [
        "hub:///run/a.sock",
        "hub://127.0.0.1:5000",
        "virtual://line-1",
    ]
    assert allowed_controllers(s.model_copy(update={"controllers": "*"})) is None

    app = f.app()
    c = f.client(app)
    cid, vid = _deployable(c, BOOT)
    r = c.post(
        f"/configurations/{cid}/deployments",
        json={"version": "v1", "controller": f"hub://{sock}"},
        headers=_h(BOOT),
    )
    assert r.status_code == 202, r.text
    r = c.post(
        f"/versions/{vid}/deployments", json={"controller": f"hub://{sock}"}, headers=_h(BOOT)
    )
    assert r.status_code == 202, r.text


@pytest.fixture
def silent_listener() -> Iterator[int]:
    """A TCP port that accepts connections and never says anything (like Redis)."""
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(8)
    conns: list[socket.socket] = []
    stop = threading.Event()

    def accept() -> None:
        srv.settimeout(0.2)
        while not stop.is_set():
            try:
                conns.append(srv.accept()[0])
            except OSError:
                continue

    t = threading.Thread(target=accept, daemon=True)
    t.start()
    yield int(srv.getsockname()[1])
    stop.set()
    t.join(2)
    for x in conns:
        x.close()
    srv.close()


def test_unreachable_controllers_fail_with_one_message(
    fresh: Callable[..., Fresh], silent_listener: int, tmp_path: Path
) -> None:
    """Finding: errors told 'connection refused', 'not a parcal CAN hub' and 'no such file'
    apart, and a collection on a listener that is not a hub stayed running."""
    from service.deployments import service as dsvc

    dead = tmp_path / "dead.sock"
    controllers = [f"hub://127.0.0.1:{silent_listener}", f"hub://{dead}", "hub://127.0.0.1:9"]
    f = fresh(controllers=",".join(controllers))
    app = f.app()
    c = f.client(app)
    cid, _ = _deployable(c, BOOT)
    details = []
    for ctl in controllers:
        r = c.post(
            f"/configurations/{cid}/collections",
            json={"plan": {"n_poses": 2, "seed": 1}, "controller": ctl},
            headers=_h(BOOT),
        )
        assert r.status_code == 202, r.text
        t0 = time.monotonic()
        assert dsvc.run_collection(app.state.db.write, r.json()["id"]) == "failed"
        assert time.monotonic() - t0 < 15  # ends failed, no hang on a silent listener
        details.append(c.get(f"/collections/{r.json()['id']}", headers=_h(BOOT)).json()["detail"])
        r = c.post(
            f"/configurations/{cid}/deployments",
            json={"version": "v1", "controller": ctl},
            headers=_h(BOOT),
        )
        assert dsvc.run_deployment(app.state.db.write, r.json()["id"]) == "failed"
        details.append(c.get(f"/deployments/{r.json()['id']}", headers=_h(BOOT)).json()["detail"])
    assert details == [dsvc.UNREACHABLE] * 6


def test_the_shared_backend_admin_is_still_the_bootstrap(backend: Backend) -> None:
    """The suites' bootstrap token (not of the pcl_<id>_<secret> form) is found by id."""
    me = backend.as_("admin").get("/tokens/me").json()
    assert me["role"] == "admin" and backend.tokens["admin"] == ADMIN
