"""Cheap reads while the workers calibrate: GET /versions/{id} latency, idle vs busy.

Topologies (real processes, fresh databases):

* ``sqlite``: ``parcal serve`` on a SQLite data directory - the API plus its
  embedded worker child (the default, one command).
* ``pg``: ``parcal serve --no-worker`` on PostgreSQL plus ``parcal worker
  --concurrency 2`` on Redis (the production topology).

For each: ``--clients`` closed-loop client threads GET one model version for
``--seconds`` with no job running (idle), then again while nonlinear
calibrations of a ``--poses``-pose session keep every worker busy (jobs are
submitted so that some are always queued). Prints throughput and latency
percentiles and how many jobs finished in the busy window.

Run: ``.venv/bin/python bench/bench_mixed_load.py [--topology sqlite|pg|both]``.
"""

from __future__ import annotations

import argparse
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
TOKEN = "pcl_bench-mixed-load-token-0123456789abcdef"
H = {"Authorization": f"Bearer {TOKEN}"}
PARCAL = str(Path(sys.executable).parent / "parcal")
PG = os.environ.get(
    "PARCAL_TEST_POSTGRES_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/postgres"
)
REDIS = "redis://127.0.0.1:6379/13"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_up(base: str, procs: list[subprocess.Popen[bytes]]) -> None:
    for _ in range(1200):
        for p in procs:
            if p.poll() is not None:
                raise RuntimeError(f"{p.args!r} exited with {p.returncode}")
        try:
            if httpx.get(f"{base}/health/live", timeout=0.5).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.1)
    raise RuntimeError("server did not start")


def serve_env(data: Path, **extra: str) -> dict[str, str]:
    """This environment without PARCAL_* settings, plus a fresh data dir, token and ``extra``."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("PARCAL_")}
    env.update(PARCAL_DATA_DIR=str(data), PARCAL_BOOTSTRAP_TOKEN=TOKEN, PARCAL_LOG_LEVEL="WARNING")
    env.update(extra)
    return env


def spawn(args: list[str], env: dict[str, str], log: Path) -> subprocess.Popen[bytes]:
    """``parcal ARGS`` in its own session (killed by group), stderr to ``log``."""
    return subprocess.Popen(
        [PARCAL, *args],
        env=env,
        cwd=ROOT,
        start_new_session=True,
        stdout=subprocess.DEVNULL,
        stderr=open(log, "wb"),  # kept open for the child
    )


def serve_args(port: int, *extra: str) -> list[str]:
    """``serve`` on 127.0.0.1:``port`` with ``extra`` options."""
    return ["serve", *extra, "--host", "127.0.0.1", "--port", str(port)]


def session_document(n_poses: int, seed: int) -> dict[str, Any]:
    from calibration.simulation import make_true_robot, simulate_session, thesis_true_errors
    from kinematics.examples import thesis_robot

    nominal = thesis_robot()
    true = make_true_robot(nominal, thesis_true_errors())
    doc = simulate_session(true, n_poses, seed=seed).to_dict(nominal)
    doc["robot"] = nominal.name
    return doc


def seed(base: str, n_poses: int) -> tuple[int, int, int, int]:
    from kinematics.examples import thesis_robot_document

    r = httpx.post(
        f"{base}/robots",
        json={"name": f"mixed-{uuid.uuid4().hex[:6]}", "robot": thesis_robot_document()},
        headers=H,
        timeout=60,
    )
    r.raise_for_status()
    cid, rid = r.json()["configuration"]["id"], int(r.json()["id"])
    r = httpx.post(
        f"{base}/configurations/{cid}/versions",
        json={"robot": thesis_robot_document(), "note": "bench"},
        headers=H,
        timeout=60,
    )
    r.raise_for_status()
    vid = int(r.json()["id"])
    r = httpx.post(
        f"{base}/configurations/{cid}/sessions",
        json=session_document(n_poses, 1),
        headers=H,
        timeout=120,
    )
    r.raise_for_status()
    return cid, vid, int(r.json()["id"]), rid


def load(url: str, clients: int, seconds: float) -> dict[str, float]:
    lat: list[list[float]] = [[] for _ in range(clients)]
    errors = [0] * clients
    t_end = time.monotonic() + seconds

    def run(k: int) -> None:
        with httpx.Client(headers=H, timeout=30) as c:
            while time.monotonic() < t_end:
                t0 = time.perf_counter()
                try:
                    ok = c.get(url).status_code == 200
                except httpx.HTTPError:
                    ok = False
                lat[k].append(time.perf_counter() - t0)
                errors[k] += not ok

    ts = [threading.Thread(target=run, args=(k,)) for k in range(clients)]
    t0 = time.monotonic()
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    dt = time.monotonic() - t0
    a = np.array([x for xs in lat for x in xs] or [float("nan")]) * 1e3
    return {
        "n": float(a.size),
        "rps": a.size / dt,
        "p50": float(np.percentile(a, 50)),
        "p95": float(np.percentile(a, 95)),
        "p99": float(np.percentile(a, 99)),
        "max": float(np.nanmax(a)) if a.size > 1 or np.isfinite(a[0]) else float("nan"),
        "errors": float(sum(errors)),
    }


def job_counts(base: str) -> dict[str, int]:
    out: dict[str, int] = {}
    for status in ("queued", "running", "succeeded", "failed"):
        r = httpx.get(f"{base}/jobs", params={"status": status, "limit": 200}, headers=H)
        r.raise_for_status()
        doc = r.json()
        items = doc.get("items", doc) if isinstance(doc, dict) else doc
        out[status] = len(items)
    return out


class Feeder:
    """Keep ``backlog`` nonlinear jobs queued until stopped."""

    def __init__(self, base: str, cid: int, sid: int, backlog: int) -> None:
        self.base, self.cid, self.sid, self.backlog = base, cid, sid, backlog
        self.stop = threading.Event()
        self.submitted = 0
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        body = {"configuration_id": self.cid, "session_ids": [self.sid], "method": "nonlinear"}
        while not self.stop.is_set():
            try:
                queued = job_counts(self.base)["queued"]
                for _ in range(max(self.backlog - queued, 0)):
                    httpx.post(f"{self.base}/jobs", json=body, headers=H, timeout=30)
                    self.submitted += 1
            except httpx.HTTPError:
                pass
            self.stop.wait(1.0)


def measure(base: str, args: argparse.Namespace, workers: int) -> dict[str, Any]:
    cid, vid, sid, _ = seed(base, args.poses)
    url = f"{base}/versions/{vid}"
    load(url, args.clients, 2)  # warm-up
    idle = load(url, args.clients, args.seconds)
    feeder = Feeder(base, cid, sid, backlog=workers + 2)
    feeder.thread.start()
    t_end = time.monotonic() + 120
    while job_counts(base)["running"] < workers and time.monotonic() < t_end:
        time.sleep(0.2)
    before = job_counts(base)["succeeded"]
    running = job_counts(base)["running"]
    busy = load(url, args.clients, args.seconds)
    done = job_counts(base)["succeeded"] - before
    feeder.stop.set()
    return {"idle": idle, "busy": busy, "jobs_done": done, "running_at_start": running}


def run_sqlite(args: argparse.Namespace) -> dict[str, Any]:
    data = Path(tempfile.mkdtemp(prefix="parcal-mixed-"))
    port = free_port()
    env = serve_env(data, PARCAL_COMPUTE_NICE=str(args.nice))
    p = spawn(serve_args(port), env, data / "serve.log")
    try:
        base = f"http://127.0.0.1:{port}"
        wait_up(base, [p])
        return measure(base, args, 1)
    finally:
        os.killpg(p.pid, 15)
        p.wait(30)
        shutil.rmtree(data, ignore_errors=True)


def run_pg(args: argparse.Namespace) -> dict[str, Any]:
    from sqlalchemy import create_engine, text

    name = f"parcal_mixed_{uuid.uuid4().hex[:8]}"
    admin = create_engine(PG, isolation_level="AUTOCOMMIT")
    with admin.connect() as c:
        c.execute(text(f'CREATE DATABASE "{name}"'))
    url = PG.rsplit("/", 1)[0] + f"/{name}"
    import redis

    redis.Redis.from_url(REDIS).flushdb()
    data = Path(tempfile.mkdtemp(prefix="parcal-mixed-pg-"))
    port = free_port()
    env = serve_env(
        data,
        PARCAL_DATABASE_URL=url,
        PARCAL_BROKER_URL=REDIS,
        PARCAL_COMPUTE_NICE=str(args.nice),
    )
    procs: list[subprocess.Popen[bytes]] = []
    try:
        procs.append(spawn(serve_args(port, "--no-worker"), env, data / "serve.log"))
        base = f"http://127.0.0.1:{port}"
        wait_up(base, procs)
        worker = ["worker", "--concurrency", "2", "--loglevel", "WARNING"]
        procs.append(spawn(worker, env, data / "worker.log"))
        return measure(base, args, 2)
    finally:
        for p in procs:
            os.killpg(p.pid, 9)
            p.wait(30)
        with admin.connect() as c:
            c.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        admin.dispose()
        shutil.rmtree(data, ignore_errors=True)


def writes_during_workspace(args: argparse.Namespace) -> None:
    """Issue 11's finding: a viewer's workspace picture and three concurrent PATCH /robots."""
    data = Path(tempfile.mkdtemp(prefix="parcal-mixed-ws-"))
    port = free_port()
    p = spawn(serve_args(port, "--no-worker"), serve_env(data), data / "serve.log")
    try:
        base = f"http://127.0.0.1:{port}"
        wait_up(base, [p])
        _, vid, _, rid = seed(base, 20)
        out: dict[str, Any] = {}

        def ws() -> None:
            t0 = time.perf_counter()
            r = httpx.post(f"{base}/versions/{vid}/workspace.png", json={}, headers=H, timeout=600)
            out["ws"] = (r.status_code, time.perf_counter() - t0)

        def patch(k: int) -> None:
            t0 = time.perf_counter()
            r = httpx.patch(
                f"{base}/robots/{rid}", json={"description": f"p{k}"}, headers=H, timeout=600
            )
            out[f"patch{k}"] = (r.status_code, time.perf_counter() - t0)

        for round_ in ("first (cold)", "second"):
            out.clear()
            t = threading.Thread(target=ws)
            t.start()
            time.sleep(0.5)
            ps = [threading.Thread(target=patch, args=(k,)) for k in range(3)]
            for x in ps:
                x.start()
            for x in [*ps, t]:
                x.join()
            print(f" {round_}")
            for k, (code, sec) in sorted(out.items()):
                print(f"  {k:<8} {code}  {sec:7.2f} s")
    finally:
        os.killpg(p.pid, 15)
        p.wait(30)
        shutil.rmtree(data, ignore_errors=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--topology", choices=("sqlite", "pg", "both"), default="both")
    ap.add_argument(
        "--workspace-vs-patch",
        action="store_true",
        help="only: POST workspace.png {} and three concurrent PATCH /robots (SQLite)",
    )
    ap.add_argument("--clients", type=int, default=8)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--poses", type=int, default=500, help="poses of the calibration session")
    ap.add_argument(
        "--nice", default="10", help="PARCAL_COMPUTE_NICE of the workers; '0,10': both, in turn"
    )
    args = ap.parse_args()
    if args.workspace_vs_patch:
        writes_during_workspace(args)
        return
    with open("/proc/loadavg") as f:
        print(f"load average at start: {f.read().split()[0]}; cores: {os.cpu_count()}")
    print(
        f"{args.clients} client threads, {args.seconds:g} s per phase, "
        f"nonlinear jobs on {args.poses} poses"
    )
    print(
        f"{'topology':<36}{'nice':>5} {'phase':<6}{'req/s':>8}{'p50 ms':>8}{'p95 ms':>8}"
        f"{'p99 ms':>8}{'max ms':>8}{'errors':>7}{'jobs':>6}"
    )
    tops = ("sqlite", "pg") if args.topology == "both" else (args.topology,)
    nices = [int(x) for x in str(args.nice).split(",")]
    for top, nice in [(t, n) for t in tops for n in nices]:
        args.nice = nice
        res = run_sqlite(args) if top == "sqlite" else run_pg(args)
        label = (
            "SQLite, serve + embedded worker"
            if top == "sqlite"
            else "PostgreSQL, API + 2 Celery workers"
        )
        for phase in ("idle", "busy"):
            r = res[phase]
            jobs = str(res["jobs_done"]) if phase == "busy" else "-"
            print(
                f"{label:<36}{nice:>5} {phase:<6}{r['rps']:>8.0f}{r['p50']:>8.1f}{r['p95']:>8.1f}"
                f"{r['p99']:>8.1f}{r['max']:>8.0f}{r['errors']:>7.0f}{jobs:>6}"
            )
        sys.stdout.flush()


if __name__ == "__main__":
    main()
