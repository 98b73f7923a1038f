"""``workflow reconfigure`` through the API of the docker-compose stack, without Docker.

The services run as :mod:`tests.deploy.test_compose_processes` runs them (the command
line, environment and volumes of docker-compose.yml and the Dockerfile), with one thing
more: each parcal service gets a mount namespace of its own (``unshare --mount``) in
which its ``/run/...`` mounts sit at their container paths, as in its container. The
``canbus`` volume is bind-mounted on ``/run/parcal`` for the worker and the controller
simulator only; the API has an empty ``/run/parcal`` of its own (the image's directory)
and this test process (the host) none at all. So the controller address
``hub:///run/parcal/can.sock`` - the API's ``PARCAL_CONTROLLER_URL``, stored in the
workflow - names the simulator's socket for the worker and nothing for the API, exactly
as in compose.

A reconfiguration workflow started through the API (admin token: it deploys on its
own) then runs every step on the worker - collection and deployment over the CAN hub,
calibration jobs - and ends ``succeeded`` with the new model active on the controller,
which this test checks from inside the worker's namespace (``parcal powercube active``,
as ``docker compose exec worker`` would). Beat is not started: the workflow needs no
schedule. Needs root (mount namespaces); skipped otherwise.
"""

from __future__ import annotations

import json
import os
import shlex
import shutil
import subprocess
import time
from pathlib import Path
from typing import Any

import httpx
import pytest

from kinematics.examples import thesis_robot_document
from kinematics.modules import thesis_assembly
from tests.deploy import test_compose_processes as processes
from tests.deploy.test_compose_processes import NO_DAC, PASSWORD, TOKEN, Container, Stack

pytestmark = [pytest.mark.slow, pytest.mark.extended, pytest.mark.postgres, pytest.mark.redis]

CAN_SOCKET = "/run/parcal/can.sock"
SERVICES = ("postgres", "redis", "api", "controller-sim", "worker")
PLAN = {"calibration_poses": 20, "end_effector_poses": 8, "validation_poses": 6, "seed": 3}
H = {"Authorization": f"Bearer {TOKEN}"}

# the fixtures of the process-level compose test: a fresh PostgreSQL database, Redis 15/14
database = processes.database
redis_dbs = processes.redis_dbs


def _own_run_mounts(c: Container, no_dac: list[str]) -> None:
    """Run ``c`` (command and healthcheck) in a mount namespace with its ``/run/...`` mounts
    at their container paths (a tmpfs on /run, then bind mounts), and give its arguments and
    environment those paths back instead of the host directories standing in for them.

    ``exec_prefix`` (in ``c.extra``) runs another command the same way, as ``docker compose
    exec`` would (``no_dac``: the image user's missing capabilities, when emulated)."""
    binds = {t: h for t, h in c.extra["mounts"].items() if t.startswith("/run/")}
    steps = ["set -e", "mount -t tmpfs parcal-run /run"]
    for target, host in binds.items():
        steps += [f"mkdir -p {target}", f"mount --bind {shlex.quote(str(host))} {target}"]
    prefix = ["unshare", "--mount", "--propagation", "private", "/bin/sh", "-c"]
    prefix += ["; ".join([*steps, 'exec "$@"']), "sh"]

    def unmap(s: str) -> str:
        for target, host in binds.items():
            s = s.replace(str(host), target)
        return s

    c.argv = [*prefix, *(unmap(a) for a in c.argv)]
    c.env = {k: unmap(v) for k, v in c.env.items()}
    if c.health is not None:
        c.health = [*prefix, *(unmap(a) for a in c.health)]
    c.extra["exec_prefix"] = [*prefix, *no_dac]


def _start_stack(stack: Stack) -> list[Container]:
    """The services of :data:`SERVICES` in ``depends_on`` order, each once its dependencies
    are healthy (postgres and redis: the local test servers)."""
    started: list[Container] = []
    for name in [n for n in stack.order() if n in SERVICES]:
        svc = stack.doc["services"][name]
        c = stack.container(name)
        if "build" not in svc:
            c.health = None  # the local servers stand in for the images (checked by fixtures)
            continue
        _own_run_mounts(c, NO_DAC if stack.emulate_user else [])
        for dep, cond in (svc.get("depends_on") or {}).items():
            dc = stack.containers.get(dep)
            if cond.get("condition") == "service_healthy" and dc is not None and dc.health:
                stack.wait_healthy(dc)
        stack.start(c)
        started.append(c)
    for c in started:
        if c.health is not None:
            stack.wait_healthy(c)
    return started


def _workflow(base: str) -> dict[str, Any]:
    """Start the reconfiguration through the API and wait for its end (a hang guard)."""
    r = httpx.post(
        f"{base}/robots",
        json={"name": "compose-reconf", "robot": thesis_robot_document()},
        headers=H,
        timeout=30.0,
    )
    assert r.status_code == 201, r.text
    body = {
        "robot_id": r.json()["id"],
        "assembly": thesis_assembly(),
        "controller": f"hub://{CAN_SOCKET}",
        "plan": PLAN,
    }
    r = httpx.post(f"{base}/workflows/reconfigure", json=body, headers=H, timeout=30.0)
    assert r.status_code == 202, r.text
    url = f"{base}/workflows/{r.json()['id']}"
    deadline = time.monotonic() + 900
    while True:
        v: dict[str, Any] = httpx.get(url, headers=H, timeout=30.0).json()
        if v["status"] in ("succeeded", "failed", "awaiting-approval", "cancelled"):
            return v
        assert time.monotonic() < deadline, v
        time.sleep(1.0)


def test_workflow_reconfigure_reaches_the_controller_only_through_the_worker(
    tmp_path: Path, database: tuple[str, str], redis_dbs: tuple[str, int]
) -> None:
    if os.geteuid() != 0 or shutil.which("unshare") is None:
        pytest.skip("mount namespaces need root and unshare(1)")
    assert not Path(CAN_SOCKET).exists(), f"{CAN_SOCKET} exists on this host"
    pg_url, dbname = database
    env = {"PARCAL_BOOTSTRAP_TOKEN": TOKEN, "PARCAL_POSTGRES_PASSWORD": PASSWORD}
    stack = Stack(tmp_path, env, pg_url, dbname, redis_dbs)
    services = stack.doc["services"]
    # the compose file: the socket's volume is the worker's and the simulator's, not the API's
    assert not [v for v in services["api"].get("volumes", []) if "canbus" in v]
    assert "canbus:/run/parcal" in services["worker"]["volumes"]
    assert "canbus:/run/parcal" in services["controller-sim"]["volumes"]
    started: list[Container] = []
    try:
        started = _start_stack(stack)
        api, worker = stack.containers["api"], stack.containers["worker"]
        assert api.env["PARCAL_CONTROLLER_URL"] == worker.env["PARCAL_CONTROLLER_URL"]
        assert api.env["PARCAL_CONTROLLER_URL"] == f"hub://{CAN_SOCKET}"
        v = _workflow(f"http://127.0.0.1:{api.extra['ports']['8000']}")
        assert v["status"] == "succeeded", (v.get("error"), worker.output()[-6000:])
        deploy = {st["name"]: st for st in v["steps"]}["deploy"]["output"]
        assert deploy["status"] == "deployed" and deploy["active_hash"] == deploy["expected_hash"]
        # what `docker compose exec worker parcal powercube active` shows
        active = subprocess.run(
            [
                *worker.extra["exec_prefix"],
                "parcal",
                "powercube",
                "active",
                "--bus",
                f"hub://{CAN_SOCKET}",
            ],
            env=worker.env,
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert active.returncode == 0, active.stdout + active.stderr
        assert json.loads(active.stdout)["hash"] == deploy["expected_hash"]
        # the API's namespace has the directory, never the socket
        probe = subprocess.run(
            [*api.extra["exec_prefix"], "test", "-e", CAN_SOCKET], env=api.env, timeout=60
        )
        assert probe.returncode == 1
    finally:
        results = {c.name: stack.stop(c) for c in reversed(started)}
    for c in started:
        assert "Traceback" not in c.output(), f"{c.name}:\n{c.output()[-6000:]}"
    assert all(in_time for in_time, _ in results.values()), results
