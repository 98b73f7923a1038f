"""A bounded pool of compute processes for the synchronous kinematics routes.

Why processes and not threads: a thread cannot be stopped, so a time limit on
a thread only stops *waiting* for it while the work goes on holding a core
(and, under the GIL, slowing every other request of the API process). A
process can be killed when its time is up, and its numerics never compete for
the API's GIL. The processes are started once (``python -m
service.compute.worker``, numpy, the kinematics and matplotlib imported up
front), so a request pays a pickle round trip, not an interpreter start.

* ``size`` processes (``PARCAL_COMPUTE_WORKERS``); a request that finds all of
  them busy is refused at once (:class:`PoolFull` -> 503 with ``Retry-After``),
  it does not queue behind minutes of work.
* ``timeout_s`` per request (``PARCAL_COMPUTE_TIMEOUT_S``): past it the process
  is SIGKILLed (:class:`ComputeTimeout` -> 504) and a fresh one is started.
* Nothing here touches the database: the route reads what it needs in a short
  read transaction before it calls :meth:`ComputePool.run`.
* Children die with the API process (end of file on their socket; a watchdog
  thread on the parent's pid while they compute).
"""

from __future__ import annotations

import atexit
import contextlib
import os
import socket
import subprocess
import sys
import threading
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

from service.problems import Problem

ROOT = Path(__file__).resolve().parents[2]


class PoolFull(RuntimeError):
    """Every compute process is busy."""


class ComputeTimeout(RuntimeError):
    """The request ran past the time limit; its process was killed."""


class ComputeCrashed(RuntimeError):
    """The compute process died (or failed to start) while serving the request."""


class ComputeFailed(RuntimeError):
    """The computation raised an unexpected error (its text and traceback in ``args[0]``)."""


class _Slot:
    def __init__(self, env: dict[str, str]) -> None:
        self.env = env
        self.proc: subprocess.Popen[bytes] | None = None
        self.conn: Connection | None = None
        self.ready = False
        self.busy = False

    def spawn(self) -> None:
        ours, theirs = socket.socketpair()
        parent = os.getpid()
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "service.compute.worker", str(theirs.fileno()), str(parent)],
            pass_fds=(theirs.fileno(),),
            env=self.env,
            cwd=str(ROOT),
            stdin=subprocess.DEVNULL,
        )
        theirs.close()
        self.conn = Connection(ours.detach())
        self.ready = False

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                self.proc.kill()
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.proc.wait(5)
        if self.conn is not None:
            with contextlib.suppress(OSError):
                self.conn.close()
        self.proc, self.conn, self.ready = None, None, False

    def call(self, target: str, args: tuple[Any, ...], timeout: float, startup: float) -> Any:
        if self.proc is None or self.proc.poll() is not None:
            self.kill()
            self.spawn()
        # a local reference: close() from another thread (shutdown) sets self.conn to None,
        # and the waiting request must then end as a crash (503), not an AttributeError
        conn = self.conn
        assert conn is not None
        try:
            if not self.ready:
                if not conn.poll(startup):
                    self.kill()
                    raise ComputeCrashed(f"a compute process did not start within {startup:g} s")
                if conn.recv() != "ready":
                    self.kill()
                    raise ComputeCrashed("a compute process failed to start")
                self.ready = True
            conn.send((target, args))
            if not conn.poll(timeout):
                self.kill()  # the only way to stop the work; a fresh process comes next time
                raise ComputeTimeout(f"stopped after {timeout:g} s")
            msg = conn.recv()
        except (EOFError, OSError, BrokenPipeError) as exc:
            self.kill()
            raise ComputeCrashed(f"the compute process died ({type(exc).__name__})") from None
        kind = msg[0]
        if kind == "ok":
            return msg[1]
        if kind == "problem":
            status, title, detail, slug, errors, headers, extra = msg[1:]
            raise Problem(status, title, detail, slug=slug, errors=errors, headers=headers, **extra)
        raise ComputeFailed(f"compute process: {msg[1]}")


class ComputePool:
    """``size`` compute processes; :meth:`run` calls ``"module:function"`` in an idle one."""

    def __init__(self, size: int, timeout_s: float, startup_timeout_s: float = 120.0) -> None:
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(
            [str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])]
        )
        self.size = size
        self.timeout_s = timeout_s
        self.startup_timeout_s = startup_timeout_s
        self._slots = [_Slot(env) for _ in range(size)]
        self._lock = threading.Lock()
        self.killed = 0  # requests stopped at the time limit
        for s in self._slots:  # start them now: the first request should not wait for imports
            s.spawn()
        atexit.register(self.close)

    def _acquire(self) -> _Slot:
        with self._lock:
            for s in self._slots:
                if not s.busy:
                    s.busy = True
                    return s
        raise PoolFull(f"all {self.size} compute processes are busy")

    def busy(self) -> int:
        with self._lock:
            return sum(s.busy for s in self._slots)

    def run(self, target: str, *args: Any, timeout_s: float | None = None) -> Any:
        """``target(*args)`` in a compute process; raises PoolFull, ComputeTimeout, ComputeCrashed.

        A :class:`service.problems.Problem` raised by ``target`` is raised here, and so is
        a 422 for its ``ValueError`` (input errors); anything else is :class:`ComputeFailed`.
        """
        slot = self._acquire()
        limit = self.timeout_s if timeout_s is None else timeout_s
        try:
            return slot.call(target, args, limit, self.startup_timeout_s)
        except ComputeTimeout:
            self.killed += 1
            raise
        finally:
            slot.busy = False

    def pids(self) -> list[int]:
        return [s.proc.pid for s in self._slots if s.proc is not None]

    def close(self) -> None:
        for s in self._slots:
            s.kill()


_POOLS_LOCK = threading.Lock()


def pool_for(app: Any) -> ComputePool:
    """The app's pool (``app.state.compute_pool``), created on first use."""
    pool: ComputePool | None = getattr(app.state, "compute_pool", None)
    if pool is not None:
        return pool
    with _POOLS_LOCK:
        pool = getattr(app.state, "compute_pool", None)
        if pool is None:
            s = app.state.settings
            pool = ComputePool(s.compute_workers, s.compute_timeout_s)
            app.state.compute_pool = pool
        return pool
