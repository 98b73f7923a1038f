"""HTTP benchmark of the service: GET of a model version with one uvicorn worker.

Starts ``parcal serve``'s app (one uvicorn process) on a fresh SQLite data
directory (or ``--database-url`` for PostgreSQL), stores a robot and one model
version of the section 6.1 robot through the API, then drives
``GET /versions/{id}`` with wrk (Debian package ``wrk``) and reports
throughput and latency percentiles. The plain implementation it is compared
with (ratio column) is the same version read the ordinary way in the same
server: ``GET /configurations/{cid}/versions/v1``, a sync route with an ORM
session per request and both queries every time (no cache). ``/health/live``
(no token, no database) shows the framework's ceiling.

Run: ``.venv/bin/python bench/bench_api.py [--seconds 10] [--connections 32]``.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

if __package__ in (None, ""):  # run as a file: bench/ is a namespace package of the repository
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import httpx

from bench.common import free_port, start_serve

TOKEN = "pcl_bench-bootstrap-token-0123456789abcdef"


def start_server(data_dir: Path, port: int, database_url: str | None) -> subprocess.Popen[bytes]:
    env = dict(os.environ)
    env.update(
        PARCAL_DATA_DIR=str(data_dir),
        PARCAL_BOOTSTRAP_TOKEN=TOKEN,
        PARCAL_LOG_LEVEL="WARNING",
    )
    if database_url:
        env["PARCAL_DATABASE_URL"] = database_url
    return start_serve(port, env, tries=200)


def seed(base: str) -> tuple[int, int]:
    from kinematics.examples import thesis_robot_document

    h = {"Authorization": f"Bearer {TOKEN}"}
    r = httpx.post(
        f"{base}/robots", json={"name": "bench", "robot": thesis_robot_document()}, headers=h
    )
    r.raise_for_status()
    cid = r.json()["configuration"]["id"]
    r = httpx.post(
        f"{base}/configurations/{cid}/versions",
        json={"robot": thesis_robot_document(), "note": "bench"},
        headers=h,
    )
    r.raise_for_status()
    return cid, int(r.json()["id"])


_UNITS = {"us": 1e-3, "ms": 1.0, "s": 1e3}


def _ms(text: str) -> float:
    m = re.fullmatch(r"([\d.]+)(us|ms|s)", text)
    assert m, text
    return float(m[1]) * _UNITS[m[2]]


def wrk(url: str, seconds: int, connections: int, auth: bool) -> dict[str, float]:
    cmd = ["wrk", "-t", "2", "-c", str(connections), "-d", f"{seconds}s", "--latency", url]
    if auth:
        cmd[1:1] = ["-H", f"Authorization: Bearer {TOKEN}"]
    out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
    rps = float(re.search(r"Requests/sec:\s+([\d.]+)", out)[1])  # type: ignore[index]
    pct = {k: _ms(v) for k, v in re.findall(r"\s+(50|90|99)%\s+(\S+)", out)}
    non2xx = re.search(r"Non-2xx or 3xx responses: (\d+)", out)
    return {
        "rps": rps,
        "p50": pct["50"],
        "p90": pct["90"],
        "p99": pct["99"],
        "errors": float(non2xx[1]) if non2xx else 0.0,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=int, default=10)
    ap.add_argument("--connections", type=int, default=32)
    ap.add_argument("--database-url", default=None, help="PostgreSQL URL (default: SQLite)")
    args = ap.parse_args()
    if shutil.which("wrk") is None:
        sys.exit("bench_api: wrk is not installed (apt-get install -y wrk)")
    data_dir = Path(tempfile.mkdtemp(prefix="parcal-bench-"))
    port = free_port()
    proc = start_server(data_dir, port, args.database_url)
    try:
        base = f"http://127.0.0.1:{port}"
        cid, vid = seed(base)
        size = len(
            httpx.get(
                f"{base}/versions/{vid}", headers={"Authorization": f"Bearer {TOKEN}"}
            ).content
        )
        wrk(f"{base}/versions/{vid}", 2, args.connections, True)  # warm-up
        live = wrk(f"{base}/health/live", args.seconds, args.connections, False)
        plain = wrk(
            f"{base}/configurations/{cid}/versions/v1", args.seconds, args.connections, True
        )
        ver = wrk(f"{base}/versions/{vid}", args.seconds, args.connections, True)
    finally:
        proc.terminate()
        proc.wait(10)
        shutil.rmtree(data_dir, ignore_errors=True)
    backend = "postgresql" if args.database_url else "sqlite"
    print(
        f"backend={backend} connections={args.connections} duration={args.seconds}s "
        f"body={size} bytes, 1 uvicorn worker, wrk -t2"
    )
    print(
        f"{'endpoint':<30}{'req/s':>10}{'p50 ms':>9}{'p90 ms':>9}{'p99 ms':>9}{'non-2xx':>9}"
        f"{'vs plain':>10}"
    )
    rows = (
        ("GET /health/live (ceiling)", live),
        ("GET .../versions/v1 (plain)", plain),
        ("GET /versions/{id}", ver),
    )
    for name, r in rows:
        print(
            f"{name:<30}{r['rps']:>10.0f}{r['p50']:>9.2f}{r['p90']:>9.2f}{r['p99']:>9.2f}"
            f"{r['errors']:>9.0f}{r['rps'] / plain['rps']:>10.2f}"
        )


if __name__ == "__main__":
    main()
