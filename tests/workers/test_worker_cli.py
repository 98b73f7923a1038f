"""``parcal worker`` and ``parcal beat`` as real processes: stopping them stops Celery.

Before the fix both ran Celery with ``subprocess.call`` and forwarded no
signal: a SIGTERM ended ``parcal`` and left its Celery child re-parented to
PID 1, still taking jobs.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import time
from pathlib import Path

import pytest

from tests.workers.conftest import World, live_processes

pytestmark = pytest.mark.slow
PARCAL = str(Path(sys.executable).parent / "parcal")


def _group(pgid: int) -> list[int]:
    """Live (non-zombie) processes of process group ``pgid``."""
    return [pid for pid, _, group in live_processes() if group == pgid]


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def _wait(pred: object, timeout: float, what: str) -> None:
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if pred():  # type: ignore[operator]
            return
        time.sleep(0.1)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


@pytest.mark.parametrize("command", [["worker", "--concurrency", "2"], ["beat"]])
def test_sigterm_to_parcal_stops_its_celery(redis_world: World, command: list[str]) -> None:
    w = redis_world
    p = w.start([PARCAL, *command])
    # celery's main process (and, for the worker, its pool children) are up
    want = 3 if command[0] == "worker" else 1
    _wait(
        lambda: sum("celery" in _cmdline(pid) for pid in _group(p.pid)) >= want,
        60,
        f"celery {command[0]} running",
    )
    time.sleep(1.0)  # past start-up: its signal handlers are installed
    try:
        os.kill(p.pid, signal.SIGTERM)  # the parcal process only, as systemd / docker stop do
        p.wait(60)
        _wait(lambda: not _group(p.pid), 60, "every celery process gone")
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(p.pid, signal.SIGKILL)  # leave nothing behind if it failed
