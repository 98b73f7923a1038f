"""One compute process of :mod:`service.compute.pool`: ``python -m service.compute.worker FD``.

Reads ``("module:function", args)`` from the socket ``FD``, answers ``("ok",
value)``, ``("problem", ...)`` (a :class:`service.problems.Problem`, field by
field: exceptions with keyword arguments do not pickle; a ``ValueError`` -- the
kinematics' and calibration's input errors, ``CalibrationError`` among them -- is a
422 naming its field) or ``("error", text)`` for anything unexpected (a 500).
Exits at end of file (the API process is gone) and when its parent dies.
"""

from __future__ import annotations

import contextlib
import importlib
import os
import re
import signal
import sys
import threading
import time
import traceback
from multiprocessing.connection import Connection
from typing import Any


def _die_with_parent(parent: int) -> None:
    """Exit when the API process is gone, even in the middle of a computation.

    Not ``PR_SET_PDEATHSIG``: it fires when the *thread* that started the
    process ends, and the pool is started from a request thread that may end
    any time. A daemon thread watching the parent id instead.
    """

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(0)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def _warm() -> None:
    """Import what the routes use now, not in the first request (matplotlib takes seconds)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.figure
    from matplotlib.backends import backend_agg  # noqa: F401
    from mpl_toolkits.mplot3d import Axes3D  # noqa: F401

    import service.compute.views  # noqa: F401


def _resolve(target: str) -> Any:
    module, _, name = target.partition(":")
    return getattr(importlib.import_module(module), name)


def input_error_field(exc: ValueError) -> tuple[str, str]:
    """(field, reason) of an input error raised by the kinematics or calibration code.

    ``CalibrationError`` and friends carry ``field`` and ``reason``; a plain
    ``ValueError("joint_values[0]: ...")`` names the field in its message; anything
    else is about the request ``body``.
    """
    field = getattr(exc, "field", "") or ""
    reason = getattr(exc, "reason", "") or ""
    msg = str(exc)
    if field and reason:
        return str(field), str(reason)
    m = re.match(r"^([A-Za-z_][\w.\[\]]*): (.*)$", msg, re.S)
    if m:
        return m[1], m[2]
    return (str(field) or "body"), msg or type(exc).__name__


def serve(conn: Connection) -> None:
    from service.problems import Problem

    conn.send("ready")
    while True:
        try:
            target, args = conn.recv()
        except (EOFError, OSError):
            return
        try:
            out: tuple[Any, ...] = ("ok", _resolve(target)(*args))
        except Problem as p:
            out = ("problem", p.status, p.title, p.detail, p.slug, p.errors, p.headers, p.extra)
        except ValueError as exc:  # CalibrationError, ModelValidationError, ...: bad input
            field, reason = input_error_field(exc)
            out = (
                "problem",
                422,
                "Invalid input",
                f"{field}: {reason}",
                "invalid-input",
                [{"field": field, "reason": reason}],
                {},
                {},
            )
        except Exception as exc:
            out = ("error", f"{type(exc).__name__}: {exc}\n{traceback.format_exc(limit=5)}")
        conn.send(out)


def main() -> None:
    _die_with_parent(int(sys.argv[2]) if len(sys.argv) > 2 else os.getppid())
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is for the API process
    conn = Connection(int(sys.argv[1]))
    with contextlib.suppress(ImportError):
        _warm()
    os.environ.setdefault("MPLBACKEND", "Agg")
    serve(conn)


if __name__ == "__main__":
    main()
