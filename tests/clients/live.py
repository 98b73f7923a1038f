"""A live API server for the remote CLI tests, with threads standing in for the workers."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from clients.api.demo import ServerHandle, start_server


@contextmanager
def threaded_server(data_dir: Path, admin: str, owner: str) -> Iterator[ServerHandle]:
    """``parcal serve`` in-process on ``data_dir`` while the block runs; each dispatched
    job, deployment and workflow runs in a thread (the API itself never runs one)."""
    from service.jobs.runner import execute
    from service.workflows import engine
    from service.workflows.steps import STEP_FUNCS
    from workers.deploy_tasks import deploy

    srv = start_server(data_dir, admin)
    db = srv.app.state.db

    def in_thread(fn: Any, *args: Any) -> None:
        threading.Thread(target=fn, args=args, daemon=True).start()

    srv.app.state.dispatch_job = lambda jid: in_thread(execute, db, jid, owner)
    srv.app.state.dispatch_deployment = lambda did: in_thread(deploy, db, did)
    srv.app.state.dispatch_workflow = lambda wid: in_thread(engine.run, db, wid, STEP_FUNCS)
    try:
        yield srv
    finally:
        srv.stop()
