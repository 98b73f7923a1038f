"""Run one computation in a forked child process that the worker can kill at once.

A calibration can spend minutes inside one numpy call (the nonlinear model's
SVD runs before its first iteration), so a flag checked at iterations cannot
stop it promptly, and a Python thread cannot be stopped at all. The worker
therefore forks a child for the computation and stays free itself: it renews
the job's lease on a clock (the heartbeat, :func:`service.jobs.runner.execute`),
stores the progress events the child streams back, and SIGKILLs the child the
moment the lease is lost, a cancel is requested or the time limit passes.

* ``fork``: the child inherits the loaded robot and sessions (nothing to
  pickle on the way in, a few milliseconds per job); only the result comes back
  through the pipe (pickled). The child never touches the database and leaves
  with ``os._exit`` (no atexit handlers, no finalizers of inherited
  connections).
* The child runs at a lower CPU priority (``nice``, its own session and
  autogroup): on a shared host the API's cheap reads and the worker's own
  heartbeat come first.
* The child dies with its parent (``PR_SET_PDEATHSIG`` on Linux): a SIGKILLed
  worker leaves no orphan computing on.
"""

from __future__ import annotations

import contextlib
import os
import select
import signal
import sys
import traceback
from collections.abc import Callable
from multiprocessing.connection import Connection
from typing import Any

Emit = Callable[[Any], None]


class ChildDied(RuntimeError):
    """The computation process ended without an answer (killed, out of memory, crashed)."""


class ChildCrashed(RuntimeError):
    """The computation raised an exception that the function did not turn into a result."""


def _die_with_parent(parent: int) -> None:
    if sys.platform.startswith("linux"):
        with contextlib.suppress(Exception):
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(1, int(signal.SIGKILL), 0, 0, 0)  # PR_SET_PDEATHSIG
    if os.getppid() != parent:  # the parent died before prctl took effect
        os._exit(1)


def _lower_priority(nice: int) -> None:
    """Run this process at ``nice`` - also against other sessions' processes.

    With the kernel's autogroup scheduling (Linux desktop and many server kernels)
    a nice value only counts inside its session's group; the API in another session
    would still share the CPU half and half with this group. So the child starts its
    own session (its own autogroup) and lowers the group's priority as well.
    """
    with contextlib.suppress(OSError):
        os.setsid()  # the parent kills it by pid, and it dies with the parent
    with contextlib.suppress(OSError), open("/proc/self/autogroup", "w") as f:
        f.write(str(nice))
    with contextlib.suppress(OSError):
        os.nice(nice)


class Isolated:
    """``fn(emit)`` running in a forked child; ``emit(obj)`` streams ``obj`` to the parent.

    Messages from :meth:`receive`: ``("event", obj)`` for each ``emit`` and one
    final ``("done", fn's return value)``. An exception escaping ``fn`` raises
    :class:`ChildCrashed` in the parent; a child that dies without a final
    message raises :class:`ChildDied`.
    """

    def __init__(self, fn: Callable[[Emit], Any], nice: int = 0) -> None:
        parent = os.getpid()
        r, w = os.pipe()
        pid = os.fork()
        if pid == 0:  # pragma: no cover - runs in the child (covered by the process tests)
            code = 0
            try:
                os.close(r)
                _die_with_parent(parent)
                if nice > 0:  # the API and the heartbeat first, the long computation after
                    _lower_priority(nice)
                for sig in (signal.SIGTERM, signal.SIGUSR1, signal.SIGHUP):
                    signal.signal(sig, signal.SIG_DFL)
                signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides
                conn = Connection(w, readable=False)
                try:
                    out: tuple[Any, ...] = ("done", fn(lambda obj: conn.send(("event", obj))))
                except BaseException as exc:
                    out = ("crash", f"{type(exc).__name__}: {exc}", traceback.format_exc())
                try:
                    conn.send(out)
                except Exception as exc:  # e.g. an unpicklable result
                    conn.send(("crash", f"{type(exc).__name__}: {exc}", traceback.format_exc()))
            except BaseException:
                code = 1
            finally:
                os._exit(code)
        os.close(w)
        self.pid = pid
        self._conn = Connection(r, writable=False)
        self._alive = True

    def receive(self, timeout: float) -> list[tuple[str, Any]]:
        """Messages that arrive within ``timeout`` s (at least one if any is ready)."""
        out: list[tuple[str, Any]] = []
        wait = max(timeout, 0.0)
        while True:
            ready, _, _ = select.select([self._conn.fileno()], [], [], wait)
            if not ready:
                return out
            try:
                msg = self._conn.recv()
            except (EOFError, OSError):
                status = self._reap()
                raise ChildDied(
                    f"the computation process ended without an answer ({status})"
                ) from None
            if msg[0] == "crash":
                self._reap()
                raise ChildCrashed(msg[1] + "\n" + msg[2])
            out.append(msg)
            if msg[0] == "done":
                self._reap()
                return out
            wait = 0.0  # drain what is ready, then return

    def _reap(self) -> str:
        if not self._alive:
            return "already reaped"
        self._alive = False
        with contextlib.suppress(OSError):
            self._conn.close()
        try:
            _, status = os.waitpid(self.pid, 0)
        except ChildProcessError:
            return "already reaped"
        if os.WIFSIGNALED(status):
            return f"killed by signal {os.WTERMSIG(status)}"
        return f"exit status {os.WEXITSTATUS(status)}"

    def kill(self) -> None:
        """SIGKILL the child now (if it still runs) and reap it."""
        if self._alive:
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.pid, signal.SIGKILL)
            self._reap()

    @property
    def alive(self) -> bool:
        return self._alive
