"""Pieces the benchmark scripts share: a free port, ``parcal serve`` as a child process.

Import as ``bench.common`` (scripts run as files put the repository root on
``sys.path`` first, see ``bench/bench_api.py``).
"""

from __future__ import annotations

import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import IO

import httpx

ROOT = Path(__file__).resolve().parents[1]
#: ``celery -A workers.app worker`` run by this interpreter (then its options).
CELERY_WORKER = [sys.executable, "-m", "celery", "-A", "workers.app", "worker"]
#: The Celery worker options that keep a benchmark's workers from talking to each other.
CELERY_QUIET = ["--without-gossip", "--without-mingle", "--without-heartbeat"]


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def start_serve(
    port: int,
    env: dict[str, str],
    *,
    log: IO[bytes] | None = None,
    tries: int = 400,
    what: str = "server did not start",
) -> subprocess.Popen[bytes]:
    """``parcal serve --no-worker`` on 127.0.0.1:``port``, returned once /health/live answers.

    Runs ``clients.api.cli.main`` with this Python (the module has no
    ``__main__`` guard) from the repository root, stdout and stderr to
    ``log``. Polls every 0.05 s up to ``tries`` times; a child that exits or
    does not answer is killed and ``RuntimeError(what)`` raised.
    """
    cmd = [sys.executable, "-c", "from clients.api.cli import main; main()"]
    cmd += ["serve", "--host", "127.0.0.1", "--port", str(port), "--no-worker"]
    out = subprocess.STDOUT if log is not None else None
    proc = subprocess.Popen(cmd, env=env, cwd=ROOT, stdout=log, stderr=out)
    for _ in range(tries):
        try:
            if httpx.get(f"http://127.0.0.1:{port}/health/live", timeout=0.5).status_code == 200:
                return proc
        except httpx.HTTPError:
            pass
        if proc.poll() is not None:
            break
        time.sleep(0.05)
    proc.kill()
    raise RuntimeError(what)
