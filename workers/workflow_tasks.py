"""Workflow steps as queue tasks: the Celery task ``parcal.advance_workflow`` and its helpers.

The body is :func:`service.workflows.engine.advance` (claim, one step under a
renewed lease, record, release) with the steps of
:mod:`service.workflows.steps`. A message carries only the workflow id: a
duplicate or late delivery finds the lease held (or the workflow finished) and
does nothing. After a step the task sends the next one; the reconciler
(:func:`workers.reconciler.resend_workflows`) re-sends a workflow whose message
was lost or whose worker died (expired lease). The
embedded worker (:mod:`workers.embedded`) calls :func:`advance_workflow` for the
runnable workflows it polls.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable
from typing import Any

from service.db import Database
from service.settings import Settings
from service.workflows import engine
from service.workflows.steps import STEP_FUNCS
from workers.app import ADVANCE_WORKFLOW, app, database, send_workflow
from workers.settings import WorkerSettings

log = logging.getLogger("parcal.workers")


def runtime(dispatch_deployment: Callable[[int], Any] | None) -> engine.Runtime:
    """The steps' runtime in a worker: its settings, the deployment dispatch, test hooks."""
    cfg = WorkerSettings()
    hooks = cfg.test_hooks or os.environ.get("PARCAL_TEST_HOOKS") == "1"
    pause = float(os.environ.get("PARCAL_TEST_WORKFLOW_PAUSE_S") or 0.0) if hooks else 0.0
    return engine.Runtime(
        dispatch_deployment=dispatch_deployment,
        max_poses=Settings().max_poses,
        runner=cfg,
        pause_s=pause,
    )


def advance_workflow(
    db: Database, workflow_id: int, dispatch_deployment: Callable[[int], Any] | None
) -> str:
    """Run one step of workflow ``workflow_id`` here; returns the workflow's status."""
    status = engine.advance(db, workflow_id, STEP_FUNCS, runtime(dispatch_deployment))
    log.info("workflow %s: %s", workflow_id, status)
    return status


@app.task(name=ADVANCE_WORKFLOW, bind=True, acks_late=True, reject_on_worker_lost=True)
def advance_workflow_task(self: Any, workflow_id: int) -> str:
    """One step of workflow ``workflow_id``; sends the next step when one is due.

    The deploy step pushes its deployment here, with the deployment task's body and
    retries (:func:`workers.deploy_tasks.deploy`): waiting for a ``parcal.run_deployment``
    message instead would need a second free pool process (a deadlock at concurrency 1).
    """
    from workers.deploy_tasks import deploy

    db = database()
    status = advance_workflow(db, int(workflow_id), lambda dep_id: deploy(db, dep_id))
    if status == "queued":
        send_workflow(int(workflow_id))
    return status
