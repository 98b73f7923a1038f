"""Routes of the factory reconfiguration workflow (``/workflows``), see docs/workflow.md.

``POST /workflows/reconfigure`` stores the workflow and its steps and hands its
id to the workers (``app.state.dispatch_workflow(workflow_id)``: a Celery
message, or a wake-up of the embedded worker, which polls for runnable
workflows); the API process never runs a step or opens a CAN bus.
``GET /workflows/{id}`` shows every step's state and output;
``POST /workflows/{id}/resume`` takes back a failed or abandoned workflow;
``POST /workflows/{id}/approve`` is a deployer's approval of a validated model
(approval ``manual``, or a workflow started without the deployer role).
"""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Annotated, Any

from fastapi import APIRouter, Body, FastAPI, Request
from starlette.responses import Response

from service.common.http import page_of
from service.common.idempotency import IdempotentPost
from service.common.jsonutil import dumps, json_response
from service.common.routing import Routes, StrictRoute
from service.common.schemas import PageOut
from service.common.types import PathId
from service.deployments.service import allowed_controllers, check_controller
from service.deps import AppSettings, DbSession, Deployer, IdemKey, Operator, Pagination, Viewer
from service.workflows import engine as svc
from service.workflows import schemas as sch

log = logging.getLogger("parcal.workflows")


@asynccontextmanager
async def _resume_on_start(app: FastAPI) -> AsyncIterator[None]:
    """At start-up, take back the workflows a stopped or crashed server left unfinished."""
    try:
        for wid in svc.abandoned(app.state.db):
            log.warning("workflow %s was left unfinished: resuming it", wid)
            _dispatch_app(app, wid)
    except Exception:  # never keep the API from starting
        log.exception("resuming unfinished workflows failed")
    yield


router = APIRouter(tags=["workflows"], lifespan=_resume_on_start, route_class=StrictRoute)
api = Routes(router)

_EXAMPLE = {
    "summary": "Rebuild cell 3 and deploy its calibrated model",
    "value": {
        "robot_id": 1,
        "assembly": {"format": "parcal.assembly/1", "name": "cell-3", "legs": ["..."]},
        "label": "after rebuild",
        "controller": "hub:///tmp/parcal-controller.sock",
        "tracker": "simulated:thesis",
        "plan": {"calibration_poses": 30, "end_effector_poses": 15, "validation_poses": 10},
        "approval": "auto",
    },
}


def _dispatch_app(app: Any, workflow_id: int) -> None:
    """Hand the workflow to the workers; without a dispatcher it waits in the queue
    (``workflows`` is the queue: a worker polls it or its reconciler re-sends it)."""
    hook = getattr(app.state, "dispatch_workflow", None)
    if hook is None:
        log.info("workflow %s queued (no dispatcher: a worker picks it up)", workflow_id)
        return
    try:
        hook(workflow_id)
    except Exception:  # the row is queued; a worker's poll or reconciler runs it later
        log.exception(
            "workflow %s: sending to the workers failed; left to the reconciler", workflow_id
        )


def _dispatch(request: Request, workflow_id: int) -> None:
    _dispatch_app(request.app, workflow_id)


@api.accepted(
    "/workflows/reconfigure",
    sch.WorkflowOut,
    "Start a factory reconfiguration workflow (operator; Idempotency-Key supported)",
    description="Started without the deployer role, the workflow waits at its approval step "
    "until a deployer approves it (POST /workflows/{id}/approve); it never deploys on its own.",
    responses={
        202: "queued; poll the Location",
        403: "needs the operator role",
        422: "a field is missing or wrong",
    },
)
def start(
    request: Request,
    db: DbSession,
    who: Operator,
    settings: AppSettings,
    body: Annotated[sch.WorkflowStart, Body(openapi_examples={"reconfigure": _EXAMPLE})],
    idempotency_key: IdemKey = None,
) -> Response:
    sent = body.model_dump(exclude_unset=True)
    idem = IdempotentPost(db, request, who.token_id, idempotency_key, sent)
    if (replay := idem.replay()) is not None:
        return replay
    params = body.model_dump(exclude_none=True)  # null is "not given": the defaults
    if "controller" not in params and settings.controller_url:
        params["controller"] = settings.controller_url  # the server's controller
    allowed = allowed_controllers(settings)
    if allowed is not None and "controller" in params:
        check_controller(params["controller"], "controller", allowed)  # PARCAL_CONTROLLERS
    wf = svc.create(db, params, who)
    out = svc.view(db, wf)
    location = f"/workflows/{wf.id}"
    idem.store(202, dumps(out), location)
    db.commit()
    _dispatch(request, wf.id)
    return json_response(out, 202, headers={"Location": location, "Retry-After": "1"})


@api.get("/workflows", PageOut[sch.WorkflowOut], "List workflows")
def list_workflows(db: DbSession, who: Viewer, request: Request, page: Pagination) -> Response:
    rows = svc.list_workflows(db, page.after, page.limit)
    return page_of(request, page, rows, lambda w: svc.view(db, w))


@api.get(
    "/workflows/{workflow_id}", sch.WorkflowOut, "A workflow with every step's state and output"
)
def get_workflow(workflow_id: PathId, db: DbSession, who: Viewer) -> Response:
    return json_response(svc.view(db, svc.get(db, workflow_id)))


@api.accepted(
    "/workflows/{workflow_id}/resume",
    sch.WorkflowOut,
    "Resume a failed or abandoned workflow from its first unfinished step",
    responses={409: "running (its runner holds the lease) or finished"},
)
def resume(workflow_id: PathId, request: Request, db: DbSession, who: Operator) -> Response:
    wf = svc.resume(db, workflow_id)
    db.commit()
    _dispatch(request, wf.id)
    return json_response(svc.view(db, wf), 202)


@api.accepted(
    "/workflows/{workflow_id}/approve",
    sch.WorkflowOut,
    "Approve the validated model of a workflow awaiting approval (deployer)",
    description="The deployer's approval is what lets the workflow deploy: its deploy step "
    "then deploys as this deployer.",
    responses={403: "needs the deployer role", 409: "the workflow does not await approval"},
)
def approve(
    workflow_id: PathId,
    request: Request,
    db: DbSession,
    who: Deployer,
    body: sch.WorkflowApprove | None = None,
) -> Response:
    wf = svc.approve(db, workflow_id, who, body.reason if body is not None else None)
    db.commit()
    _dispatch(request, wf.id)
    return json_response(svc.view(db, wf), 202)
