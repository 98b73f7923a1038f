"""docker-compose.yml, run the way compose would run it, as real processes on this machine.

There is no Docker engine here, so each parcal service of the compose file is started as
a process with what its container would have:

- its command line: the service's ``command`` (else the image's CMD), after the image's
  ENTRYPOINT (none), both read from docker-compose.yml and the Dockerfile;
- its environment: the image's ENV, then the service's ``environment`` with ``${VAR}``
  interpolated from a test environment (the required secrets set), plus HOME and
  HOSTNAME as Docker sets them;
- its file system: every named volume is one temporary directory shared by the services
  that mount it, every other image directory (/data, /home/parcal) a directory of its
  own per service; the volume directories get the ownership Docker gives a fresh named
  volume (that of the image directory it is mounted on, root when the image has none)
  and, when this test runs as root, the processes run without CAP_DAC_OVERRIDE
  (``setpriv``) so that a directory the image's user does not own is not writable, as in
  the container;
- its network: the service names map to 127.0.0.1 (postgres to the test PostgreSQL
  server with a fresh database, redis to the test Redis server's databases 15 and 14),
  the container port of ``ports`` to a free local port, 0.0.0.0 to 127.0.0.1.

The services start in ``depends_on`` order, each after the healthchecks of its
``service_healthy`` dependencies pass; postgres and redis are the local servers, checked
with their own healthcheck commands. Every healthcheck must fail before its service runs
and pass once it does. Then the stack is used across containers (the worker reaches the
simulator's socket through the shared volume, the API answers the bootstrap token) and
torn down in reverse order with SIGTERM, each process given compose's 10 s grace.
"""

from __future__ import annotations

import contextlib
import os
import re
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.parse
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import pytest
import yaml

from tests.deploy.composelib import Stage, interpolate, parse_dockerfile

ROOT = Path(__file__).resolve().parents[2]
TOKEN = "pcl_compose-processes-test-token-0123456789"
PASSWORD = "compose-test-pw-0123"
VENV_BIN = Path(sys.executable).parent
OTHER_UID = 65534  # owner of the directories the image's user does not own
STOP_GRACE = 10.0  # docker compose stop's default
NO_DAC = ["setpriv", "--bounding-set=-dac_override,-dac_read_search,-fowner", "--"]

pytestmark = [pytest.mark.slow, pytest.mark.extended, pytest.mark.postgres, pytest.mark.redis]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _seconds(value: str | None, default: float) -> float:
    if value is None:
        return default
    total = 0.0
    for num, unit in re.findall(r"([\d.]+)(ms|s|m|h)", str(value)):
        total += float(num) * {"ms": 0.001, "s": 1.0, "m": 60.0, "h": 3600.0}[unit]
    return total


@dataclass
class Container:
    """One service of the compose file as a process, and how to reach its 'container'."""

    name: str
    argv: list[str]
    env: dict[str, str]
    cwd: Path
    health: list[str] | None
    interval: float
    timeout: float
    retries: int
    start_period: float
    log: Path
    proc: subprocess.Popen[bytes] | None = None
    mapper: Any = None
    extra: dict[str, Any] = field(default_factory=dict)

    def output(self) -> str:
        return self.log.read_text(errors="replace") if self.log.exists() else ""

    def check(self) -> subprocess.CompletedProcess[str]:
        assert self.health is not None
        try:
            return subprocess.run(
                self.health,
                env=self.env,
                cwd=self.cwd,
                capture_output=True,
                text=True,
                timeout=self.timeout + 10,  # the check's own timeout, plus start-up here
            )
        except subprocess.TimeoutExpired as exc:
            return subprocess.CompletedProcess(self.health, 124, "", f"timed out: {exc}")


class Stack:
    """The compose file mapped onto this machine (see the module docstring)."""

    def __init__(
        self,
        tmp: Path,
        env: dict[str, str],
        pg_url: str,
        database: str,
        redis_hostport: tuple[str, int],
    ) -> None:
        self.tmp = tmp
        self.database = database
        self.doc: dict[str, Any] = interpolate(
            yaml.safe_load((ROOT / "docker-compose.yml").read_text()), env
        )
        self.image: Stage = parse_dockerfile((ROOT / "Dockerfile").read_text())[-1]
        self.pg = urllib.parse.urlsplit(pg_url)
        self.redis = redis_hostport
        self.emulate_user = (
            os.geteuid() == 0 and self.image.user != "root" and shutil.which("setpriv") is not None
        )
        self.volumes: dict[str, Path] = {}
        self.containers: dict[str, Container] = {}

    # ---------------------------------------------------------------- mapping
    def _owned(self, path: Path, container_path: str) -> Path:
        """A directory with the ownership ``container_path`` has in the image."""
        path.mkdir(parents=True, exist_ok=True)
        made = self.image.dirs.get(container_path)
        if self.emulate_user:
            mine = made is not None and made.owner == self.image.user
            os.chown(path, 0 if mine else OTHER_UID, 0 if mine else OTHER_UID)
            path.chmod(0o750 if mine else 0o755)
        return path

    def _mounts(self, name: str, svc: dict[str, Any]) -> dict[str, Path]:
        mounts: dict[str, Path] = {}
        for vol in svc.get("volumes", []):
            source, target = str(vol).split(":")[:2]
            if source not in self.volumes:  # a fresh named volume: copy-up of the mount point
                self.volumes[source] = self._owned(self.tmp / "volumes" / source, target)
            mounts[target] = self.volumes[source]
        for path in self.image.dirs:
            if path not in mounts:
                mounts[path] = self._owned(self.tmp / "rootfs" / name / path.lstrip("/"), path)
        mounts["/opt/parcal/bin"] = VENV_BIN
        return mounts

    def _url(self, value: str, name: str) -> str:
        u = urllib.parse.urlsplit(value)
        if u.scheme.startswith("postgresql") and u.hostname == "postgres":
            netloc = self.pg.netloc.rsplit("@", 1)[-1]
            if self.pg.username:
                cred = self.pg.username + (f":{self.pg.password}" if self.pg.password else "")
                netloc = f"{cred}@{netloc}"
            return urllib.parse.urlunsplit((u.scheme, netloc, f"/{self.database}", "", ""))
        if u.scheme == "redis" and u.hostname == "redis":
            db = {"/0": "/15", "/1": "/14", "": "/15"}[u.path]
            return f"redis://{self.redis[0]}:{self.redis[1]}{db}"
        return value

    def _map(self, text: str, mounts: dict[str, Path], ports: dict[str, str]) -> str:
        """Container paths (whole path segments), container ports and 0.0.0.0, in one pass."""
        paths = "|".join(re.escape(p) for p in sorted(mounts, key=len, reverse=True))
        rx = rf"(?<![\w.-])(?P<path>{paths})(?=/|$|\s|'|\"|:)|(?P<any>0\.0\.0\.0)"
        if ports:
            rx += "|(?<![\\w.])(?P<port>" + "|".join(ports) + ")(?![\\w.])"

        def sub(m: re.Match[str]) -> str:
            if m.group("path"):
                return str(mounts[m.group("path")])
            if m.group("any"):
                return "127.0.0.1"
            return ports[m.group("port")]

        return re.sub(rx, sub, text)

    # ------------------------------------------------------------- containers
    def container(self, name: str) -> Container:
        svc = self.doc["services"][name]
        mounts = self._mounts(name, svc)
        ports: dict[str, str] = {}
        for spec in svc.get("ports", []):
            cport = str(spec).split(":")[-1]
            ports[cport] = str(_free_port())

        def m(s: str) -> str:
            return self._map(s, mounts, ports)

        env = {
            k: v
            for k, v in os.environ.items()
            if not k.startswith(("PARCAL_", "CELERY", "VIRTUAL_ENV"))
        }
        env.update({k: m(v) for k, v in self.image.env.items()})
        env["PATH"] = m(self.image.env.get("PATH", env.get("PATH", "")))
        env["HOME"] = str(mounts.get(f"/home/{self.image.user}", self.tmp))
        env["HOSTNAME"] = socket.gethostname()  # what celery's default node name uses
        for k, v in (svc.get("environment") or {}).items():
            env[k] = m(self._url(str(v), name))
        entry = svc.get("entrypoint", self.image.entrypoint) or []
        command = svc.get("command", self.image.cmd) or []
        argv = [m(a) for a in [*entry, *command]]
        health = None
        hc = svc.get("healthcheck")
        if hc:
            test = hc["test"]
            kind, rest = test[0], test[1:]
            health = [m(a) for a in rest] if kind == "CMD" else ["/bin/sh", "-c", m(rest[0])]
            if self.emulate_user and "build" in svc:  # runs as the image's user
                health = [*NO_DAC, *health]
        if self.emulate_user:
            argv = [*NO_DAC, *argv]
        c = Container(
            name,
            argv,
            env,
            mounts[self.image.workdir],
            health,
            _seconds(hc and hc.get("interval"), 30.0),
            _seconds(hc and hc.get("timeout"), 30.0),
            int(hc.get("retries", 3)) if hc else 3,
            _seconds(hc and hc.get("start_period"), 0.0),
            self.tmp / "logs" / f"{name}.log",
        )
        c.mapper = m
        c.extra["ports"] = ports
        c.extra["mounts"] = mounts
        self.containers[name] = c
        return c

    def order(self) -> list[str]:
        done: list[str] = []

        def visit(n: str) -> None:
            if n in done:
                return
            for dep in self.doc["services"][n].get("depends_on", {}):
                visit(dep)
            done.append(n)

        for n in self.doc["services"]:
            visit(n)
        return done

    def start(self, c: Container) -> None:
        c.log.parent.mkdir(parents=True, exist_ok=True)
        with open(c.log, "wb") as out:
            c.proc = subprocess.Popen(
                c.argv,
                env=c.env,
                cwd=c.cwd,
                stdin=subprocess.DEVNULL,
                stdout=out,
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )

    def wait_healthy(self, c: Container, cap: float = 180.0) -> None:
        """Poll the healthcheck every second until it passes, within compose's budget."""
        budget = min(cap, c.start_period + c.interval * c.retries + c.timeout)
        deadline = time.monotonic() + max(budget, 30.0)
        last: subprocess.CompletedProcess[str] | None = None
        while time.monotonic() < deadline:
            if c.proc is not None and c.proc.poll() is not None:
                pytest.fail(f"{c.name} exited with {c.proc.returncode}:\n{c.output()[-4000:]}")
            last = c.check()
            if last.returncode == 0:
                return
            time.sleep(1.0)
        detail = "" if last is None else last.stdout + last.stderr
        pytest.fail(f"{c.name}: healthcheck never passed: {detail}\n{c.output()[-4000:]}")

    def stop(self, c: Container) -> tuple[bool, int | None]:
        """SIGTERM, compose's grace, then SIGKILL to the group; (stopped in time, code)."""
        if c.proc is None:
            return True, None
        if c.proc.poll() is None:
            c.proc.send_signal(signal.SIGTERM)
        try:
            c.proc.wait(STOP_GRACE)
            in_time = True
        except subprocess.TimeoutExpired:
            in_time = False
        with contextlib.suppress(ProcessLookupError):
            os.killpg(c.proc.pid, signal.SIGKILL)  # stragglers of the group (celery children)
        c.proc.wait(10)
        return in_time, c.proc.returncode


@pytest.fixture
def database(postgres_url: str) -> Iterator[tuple[str, str]]:
    """A fresh database on the test server: (server URL, database name)."""
    from sqlalchemy import create_engine, text

    name = f"parcal_compose_{uuid.uuid4().hex[:10]}"
    engine = create_engine(postgres_url, isolation_level="AUTOCOMMIT")
    with engine.connect() as conn:
        conn.execute(text(f'CREATE DATABASE "{name}"'))
    try:
        yield postgres_url, name
    finally:
        with engine.connect() as conn:
            conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        engine.dispose()


@pytest.fixture
def redis_dbs(redis_url: str) -> Iterator[tuple[str, int]]:
    import redis

    u = urllib.parse.urlsplit(redis_url)
    host, port = u.hostname or "127.0.0.1", u.port or 6379

    def flush() -> None:
        for db in (14, 15):
            r = redis.Redis(host=host, port=port, db=db)
            r.flushdb()
            r.close()

    flush()
    try:
        yield host, port
    finally:
        flush()


def test_every_service_starts_as_compose_would_run_it(
    tmp_path: Path, database: tuple[str, str], redis_dbs: tuple[str, int]
) -> None:
    pg_url, dbname = database
    env = {"PARCAL_BOOTSTRAP_TOKEN": TOKEN, "PARCAL_POSTGRES_PASSWORD": PASSWORD}
    stack = Stack(tmp_path, env, pg_url, dbname, redis_dbs)
    order = stack.order()
    assert order.index("api") > max(order.index("postgres"), order.index("redis"))
    assert order.index("worker") > max(order.index("api"), order.index("controller-sim"))
    started: list[Container] = []
    try:
        for name in order:
            svc = stack.doc["services"][name]
            c = stack.container(name)
            for dep, cond in (svc.get("depends_on") or {}).items():
                if cond.get("condition") == "service_healthy":
                    stack.wait_healthy(stack.containers[dep])
            if "build" not in svc:
                # postgres / redis: the local test servers stand in for their images; their
                # own healthcheck commands run here (pg_isready, redis-cli on 127.0.0.1)
                assert c.health is not None
                tool = c.health[-1].split()[0] if c.health[0] == "/bin/sh" else c.health[0]
                if shutil.which(tool) is None:
                    c.health = None
                else:
                    c.env.update(PGHOST="127.0.0.1", PGPORT=str(stack.pg.port or 5432))
                    stack.wait_healthy(c)
                continue
            if c.health is not None:
                before = c.check()
                assert before.returncode != 0, f"{name}: healthcheck passes before the service runs"
            stack.start(c)
            started.append(c)
        for c in started:
            if c.health is not None:
                stack.wait_healthy(c)
        # beat has no healthcheck: it runs and writes its schedule to its volume
        beat = stack.containers["beat"]
        schedule_dir = beat.extra["mounts"]["/data"]
        deadline = time.monotonic() + 90
        while not list(schedule_dir.glob("celerybeat-schedule*")):
            assert beat.proc is not None and beat.proc.poll() is None, beat.output()[-4000:]
            assert time.monotonic() < deadline, f"beat wrote no schedule:\n{beat.output()}"
            time.sleep(0.5)
        # across containers: the worker reaches the simulator through the canbus volume
        worker = stack.containers["worker"]
        exec_argv = [
            worker.mapper(a)
            for a in ["parcal", "powercube", "active", "--bus", "hub:///run/parcal/can.sock"]
        ]
        if stack.emulate_user:
            exec_argv = [*NO_DAC, *exec_argv]
        active = subprocess.run(
            exec_argv, env=worker.env, capture_output=True, text=True, timeout=120
        )
        assert active.returncode == 0, active.stdout + active.stderr
        # the API: ready on PostgreSQL and Redis, and the bootstrap token is an admin
        api = stack.containers["api"]
        base = f"http://127.0.0.1:{api.extra['ports']['8000']}"
        ready = httpx.get(f"{base}/health/ready", timeout=10).json()
        assert ready["checks"]["database"]["dialect"] == "postgresql", ready
        assert ready["checks"]["broker"]["status"] == "ok", ready
        me = httpx.get(
            f"{base}/tokens/me", headers={"Authorization": f"Bearer {TOKEN}"}, timeout=30.0
        )
        assert me.status_code == 200 and me.json()["role"] == "admin", me.text
    finally:
        results = {c.name: stack.stop(c) for c in reversed(started)}
    late = {n: r for n, r in results.items() if not r[0]}
    assert not late, f"not stopped within {STOP_GRACE} s of SIGTERM: {late}"
    for c in started:
        out = c.output()
        assert "not properly shut down" not in out, f"{c.name}:\n{out[-3000:]}"
        assert "Traceback" not in out, f"{c.name}:\n{out[-6000:]}"


def test_the_mapping_follows_the_compose_file(tmp_path: Path) -> None:
    """The emulation itself: argv, environment and paths of one service, read not run."""
    env = {"PARCAL_BOOTSTRAP_TOKEN": TOKEN, "PARCAL_POSTGRES_PASSWORD": PASSWORD}
    pg = "postgresql+psycopg://postgres@127.0.0.1:5432/x"
    stack = Stack(tmp_path, env, pg, "fresh", ("127.0.0.1", 6379))
    sim = stack.container("controller-sim")
    worker = stack.container("worker")
    api = stack.container("api")
    canbus = stack.volumes["canbus"]
    sock = str(canbus / "can.sock")
    k = sim.argv.index("controller-sim")
    assert sim.argv[k - 1 : k + 3] == ["parcal", "controller-sim", "--socket", sock]
    assert worker.env["PARCAL_CONTROLLER_URL"] == f"hub://{sock}"
    assert worker.env["PARCAL_BROKER_URL"] == "redis://127.0.0.1:6379/15"
    assert worker.env["PARCAL_RESULT_BACKEND_URL"] == "redis://127.0.0.1:6379/14"
    assert worker.env["PARCAL_DATABASE_URL"] == "postgresql+psycopg://postgres@127.0.0.1:5432/fresh"
    assert api.env["PARCAL_BOOTSTRAP_TOKEN"] == TOKEN
    assert "PARCAL_BOOTSTRAP_TOKEN" not in worker.env
    port = api.extra["ports"]["8000"]
    assert api.argv[-5:] == ["--host", "127.0.0.1", "--port", port, "--no-worker"]
    assert api.health is not None and f"127.0.0.1:{port}/health/ready" in api.health[-1]
    assert Path(api.env["PARCAL_DATA_DIR"]).is_relative_to(tmp_path / "rootfs" / "api")
    assert shlex.join(worker.health or []).endswith("celery@$HOSTNAME --timeout 3'")
    if stack.emulate_user:  # a fresh volume has the image directory's ownership
        assert canbus.stat().st_uid == 0 and (canbus.stat().st_mode & 0o777) == 0o750
