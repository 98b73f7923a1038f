"""``parcal worker`` and ``parcal beat``; plugs the embedded worker into ``parcal serve``.

``parcal worker`` runs a Celery worker (``celery -A workers.app worker``) when
``PARCAL_BROKER_URL`` is set, else the embedded database-polling worker
(``--embedded`` forces it). ``parcal beat`` runs celery beat (the reconciler and
the recalibration schedules).

Both *become* Celery (``os.execv``): same process id, so SIGTERM / SIGINT from
a terminal, systemd or ``docker stop`` reach Celery itself (warm shutdown) and
no Celery process is left behind re-parented to PID 1.
"""

from __future__ import annotations

import os
import signal
import sys
from typing import Annotated, Any

import typer

from clients.api.cli_util import fail


def worker(
    concurrency: Annotated[int, typer.Option(min=1, help="Worker processes")] = 1,
    embedded: Annotated[
        bool, typer.Option("--embedded", help="Poll the database instead of a broker")
    ] = False,
    loglevel: Annotated[str, typer.Option(help="Log level")] = "INFO",
) -> None:
    """Run calibration workers (Celery with PARCAL_BROKER_URL, else the embedded worker)."""
    from workers.settings import WorkerSettings

    if embedded or not WorkerSettings().broker_url:
        if concurrency == 1:
            from workers.embedded import main

            main([])
            return
        from workers.embedded import Supervisor

        sup = Supervisor(
            [sys.executable, "-m", "workers.embedded", "--parent", str(os.getpid())], concurrency
        ).start()
        # SIGTERM like Ctrl-C: stop the children (they finish nothing half-way: a running
        # job's lease lapses and the reconciler hands it to another worker)
        signal.signal(signal.SIGTERM, signal.default_int_handler)
        try:
            sup._thread.join()
        except KeyboardInterrupt:
            sup.stop()
        return
    _become(_celery("worker", "--concurrency", str(concurrency), "--loglevel", loglevel))


def _celery(*args: str) -> list[str]:
    """``celery -A workers.app ARGS...`` run by this Python."""
    return [sys.executable, "-m", "celery", "-A", "workers.app", *args]


def _become(cmd: list[str]) -> None:
    """Replace this process by ``cmd`` (signals then go straight to it; nothing to forward)."""
    sys.stdout.flush()
    sys.stderr.flush()
    os.execv(cmd[0], cmd)


def beat(
    loglevel: Annotated[str, typer.Option(help="Log level")] = "INFO",
) -> None:
    """Run celery beat: the reconciler and the recalibration schedules (needs a broker)."""
    from workers.settings import WorkerSettings

    if not WorkerSettings().broker_url:
        fail("beat: PARCAL_BROKER_URL is not set (the embedded worker runs schedules itself)")
    sched = os.path.join(os.environ.get("PARCAL_DATA_DIR", "."), "celerybeat-schedule")
    _become(_celery("beat", "--loglevel", loglevel, "--schedule", sched))


def register(app: typer.Typer) -> None:
    """Add ``worker`` and ``beat``, and set the ``serve`` hooks of clients.api.server_cmds."""
    app.command("worker")(worker)
    app.command("beat")(beat)
    from clients.api import server_cmds

    server_cmds.EMBEDDED_WORKER = _attach
    if hasattr(server_cmds, "DISPATCHER"):
        server_cmds.DISPATCHER = _attach_dispatcher


def _attach(app: Any, settings: Any) -> None:
    from workers.embedded import attach

    attach(app, settings)


def _attach_dispatcher(app: Any, settings: Any) -> None:
    from workers.embedded import attach_dispatcher

    attach_dispatcher(app, settings)
