"""The console's operations pages: model version, deployments, workflows, schedules and drift.

Server-rendered like :mod:`service.console.views` (its helpers do the sign-in, CSRF and
role checks), with one static script per page for the plots (``static/version.js``,
``schedules.js``: uPlot, vendored) and for following a running workflow
(``workflow.js``). Every action is a form POST with the session's CSRF token, checked
with the API's role rule, then handed to the domain service the API's route calls
(:mod:`service.console.ops_service`); the page answers with a 303 to the record's
permanent URL, or the page again with the refusal in words (a stale If-Match: 412).
Long work is only recorded and handed to the workers after the commit.

URLs (permanent; see docs/console-operations.md):

* ``/console/versions/{id}`` (+ ``/residuals.json``, ``/export``, ``POST /aliases/{name}``)
* ``/console/deployments`` (``?controller=`` one timeline, ``&before=`` older),
  ``POST /console/deployments/rollback``
* ``/console/workflows`` (``?before=``), ``/console/workflows/{id}`` (+ ``/state.json``,
  ``POST /resume``, ``POST /approve``)
* ``/console/schedules`` (``?after=``, ``?configuration_id=``),
  ``/console/schedules/accuracy.json?configuration_id=``
"""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Form, Header, Path, Query, Request
from starlette.responses import RedirectResponse, Response

from service.auth.models import Role
from service.common.jsonutil import RawJSON, json_response
from service.common.types import MAX_ID, PathId
from service.console import actions
from service.console import ops_service as ops
from service.console import service as svc
from service.console.views import (
    Csrf,
    _authorize,
    _error,
    _page,
    _record_page,
    _rid,
    _signed_in,
    _to_sign_in,
)
from service.deployments.service import allowed_controllers
from service.deployments.views import dispatch
from service.deps import DbSession
from service.problems import Problem
from service.versions import service as versions
from service.workflows import engine as workflows

router = APIRouter(include_in_schema=False)

Cursor = Annotated[int | None, Query(ge=1, le=MAX_ID)]
After = Annotated[int, Query(ge=0, le=MAX_ID)]
ReasonField = Annotated[str, Form(max_length=500)]


def _json_signed_in(request: Request, db: Any) -> None:
    """401 problem+json for a data request without a live session (the page's scripts)."""
    if _signed_in(request, db) is None:
        raise Problem(401, "Unauthorized", "sign in first: the session is missing or ended")


# ---------------------------------------------------------------- model version


def _version_ctx(request: Request, db: Any, version_id: int, **extra: Any) -> dict[str, Any]:
    summary = svc.version_page(db, version_id)
    controllers = actions.controller_choices(request.app.state.settings)
    base = {"v": summary, "controllers": controllers, "deploy": {}, "deploy_errors": []}
    return {**base, **ops.version_context(db, summary), **extra}


@router.get("/console/versions/{version_id}")
def version_page(request: Request, db: DbSession, version_id: PathId) -> Response:
    """A model version: accuracy, residual plots, identified parameters, diff against the
    parent, lineage, alias moves and export."""
    return _record_page(
        request, db, "version_page.html", lambda: _version_ctx(request, db, version_id)
    )


@router.get("/console/versions/{version_id}/residuals.json")
def version_residuals(request: Request, db: DbSession, version_id: PathId) -> Response:
    """Per-pose residuals before/after (calibration and held-out), fetched by the page."""
    _json_signed_in(request, db)
    return json_response(ops.residuals(db, version_id))


@router.get("/console/versions/{version_id}/export")
def version_export(
    request: Request,
    db: DbSession,
    version_id: PathId,
    what: Annotated[str, Query(pattern="^(robot|record)$")] = "robot",
) -> Response:
    """Download the version: its model as ``parcal.robot/1`` (as ``GET /versions/{id}/export``)
    or, ``what=record``, the whole version document (as ``GET /versions/{id}``)."""
    me = _signed_in(request, db)
    if me is None:
        return _to_sign_in(request)
    try:
        v = versions.get_version(db, version_id)
    except Problem as p:
        return _error(request, me, p.status, p.detail)
    name = ops.export_name(v)
    body = v.robot_json
    if what == "record":
        body, name = versions.version_json(db, v), name.replace(".robot.json", ".version.json")
    return RawJSON(body, headers={"Content-Disposition": f'attachment; filename="{name}"'})


@router.post("/console/versions/{version_id}/aliases/{name}")
def version_move_alias(
    request: Request,
    db: DbSession,
    csrf: Csrf,
    version_id: PathId,
    name: Annotated[str, Path(max_length=32)],
    if_match: Annotated[str | None, Form(max_length=100)] = None,
    if_match_header: Annotated[str | None, Header(alias="If-Match", max_length=100)] = None,
    reason: ReasonField = "",
) -> Response:
    """Point alias ``name`` at this version, with If-Match (the alias's ETag as the page
    showed it). A stale ETag shows the page again with the conflict (412)."""
    me, refused = _authorize(request, db, Role.operator, csrf)
    if refused is not None:
        return refused
    assert me is not None
    try:
        ops.move_alias(
            db, version_id, name, me.principal, _rid(request), if_match or if_match_header, reason
        )
    except Problem as p:
        db.rollback()
        if p.status not in (409, 412):
            return _error(request, me, p.status, p.detail)
        try:
            ctx = _version_ctx(request, db, version_id)
        except Problem as again:
            return _error(request, me, again.status, again.detail)
        ctx["conflict"] = {"alias": name, "status": p.status, "detail": p.detail}
        return _page(request, "version_page.html", me, ctx, p.status)
    request.app.state.version_cache.invalidate_labels()
    return RedirectResponse(f"/console/versions/{version_id}?moved={name}", status_code=303)


@router.post("/console/versions/{version_id}/deployments")
def version_deploy(
    request: Request,
    db: DbSession,
    csrf: Csrf,
    version_id: PathId,
    controller: Annotated[str, Form(max_length=500)] = "",
) -> Response:
    """Deploy this version to a controller (deployer, as ``POST /versions/{id}/deployments``):
    recorded here, pushed and verified by a worker after the commit; 303 to the
    controller's timeline, or the version page with the refusal."""
    me, refused = _authorize(request, db, Role.deployer, csrf)
    if refused is not None:
        return refused
    assert me is not None
    settings = request.app.state.settings
    try:
        d = actions.deploy(db, version_id, controller, me.principal, _rid(request), settings)
    except Problem as p:
        return _error(request, me, p.status, p.detail)
    except actions.FormRefused as r:
        db.rollback()
        extra = {"deploy": {"controller": controller}, "deploy_errors": r.errors}
        ctx = _version_ctx(request, db, version_id, **extra)
        return _page(request, "version_page.html", me, ctx, r.status)
    db.commit()
    dispatch(request, "dispatch_deployment", d.id)
    return RedirectResponse(_timeline_url(d), status_code=303)


def _timeline_url(d: Any) -> str:
    """The deployments page of ``d``'s controller, at ``d``."""
    return f"/console/deployments?controller={_q(d.controller)}#deployment-{d.id}"


# ---------------------------------------------------------------- deployments


@router.get("/console/deployments")
def deployments_page(
    request: Request,
    db: DbSession,
    controller: Annotated[str, Query(max_length=200)] = "",
    before: Cursor = None,
) -> Response:
    """Deployments per controller: pushed vs active hash, outcome, rollback (deployer)."""
    me = _signed_in(request, db)
    if me is None:
        return _to_sign_in(request)
    controller = controller.strip()
    if controller:
        timeline, older = ops.controller_timeline(db, controller, before)
        timelines = [timeline]
    else:
        timelines, older = ops.deployment_overview(db), None
    ctx = {
        "timelines": timelines,
        "controller": controller,
        "before": before,
        "older": older,
        "per_controller": ops.DEPLOYMENTS_PER_CONTROLLER,
        "controllers_shown": ops.CONTROLLERS_SHOWN,
        "in_flight": any(r.status in ("pending", "pushing") for t in timelines for r in t.rows),
    }
    return _page(request, "deployments.html", me, ctx)


@router.post("/console/deployments/rollback")
def deployments_rollback(
    request: Request,
    db: DbSession,
    csrf: Csrf,
    deployment_id: Annotated[int, Form(ge=1, le=MAX_ID)],
) -> Response:
    """Deploy again what a verified deployment put on its controller (deployer role, as
    ``POST /versions/{id}/deployments``); the workers push it after the commit."""
    me, refused = _authorize(request, db, Role.deployer, csrf)
    if refused is not None:
        return refused
    assert me is not None
    try:
        allowed = allowed_controllers(request.app.state.settings)
        d = ops.rollback(db, deployment_id, me.principal, _rid(request), allowed)
    except Problem as p:
        return _error(request, me, p.status, p.detail)
    db.commit()
    dispatch(request, "dispatch_deployment", d.id)
    return RedirectResponse(_timeline_url(d), status_code=303)


def _q(text: str) -> str:
    from urllib.parse import quote

    return quote(text, safe="")


# ---------------------------------------------------------------- workflows


@router.get("/console/workflows")
def workflows_page(request: Request, db: DbSession, before: Cursor = None) -> Response:
    """Reconfiguration workflows, newest first (25 per page)."""
    me = _signed_in(request, db)
    if me is None:
        return _to_sign_in(request)
    rows, older = ops.workflow_list(db, before)
    return _page(request, "workflows.html", me, {"rows": rows, "before": before, "older": older})


@router.get("/console/workflows/{workflow_id}")
def workflow_page(request: Request, db: DbSession, workflow_id: PathId) -> Response:
    """A workflow's step timeline, what each step did, resume and approve."""
    return _record_page(
        request, db, "workflow.html", lambda: {"wf": ops.workflow_page(db, workflow_id)}
    )


@router.get("/console/workflows/{workflow_id}/state.json")
def workflow_state(request: Request, db: DbSession, workflow_id: PathId) -> Response:
    """The workflow's status, step and last change: what ``workflow.js`` polls."""
    _json_signed_in(request, db)
    wf = workflows.get(db, workflow_id)
    return json_response(
        {
            "id": wf.id,
            "status": wf.status,
            "current_step": wf.current_step,
            "updated_at": wf.updated_at.isoformat(),
        }
    )


def _workflow_action(
    request: Request, db: Any, workflow_id: int, role: Role, csrf: str | None, act: Any
) -> Response:
    """Check session, CSRF and ``role``; ``act(principal)``; commit; dispatch; back to the
    workflow's page (or the refusal in words)."""
    me, refused = _authorize(request, db, role, csrf)
    if refused is not None:
        return refused
    assert me is not None
    try:
        wf = act(me.principal)
    except Problem as p:
        return _error(request, me, p.status, p.detail)
    db.commit()
    request.app.state.version_cache.invalidate_labels()  # approve moves 'approved'
    dispatch(request, "dispatch_workflow", wf.id)  # the row is the queue: a failed send waits
    return RedirectResponse(f"/console/workflows/{workflow_id}", status_code=303)


@router.post("/console/workflows/{workflow_id}/resume")
def workflow_resume(
    request: Request,
    db: DbSession,
    csrf: Csrf,
    workflow_id: PathId,
) -> Response:
    """Resume a failed or abandoned workflow (operator, as ``POST /workflows/{id}/resume``)."""
    return _workflow_action(
        request,
        db,
        workflow_id,
        Role.operator,
        csrf,
        lambda who: workflows.resume(db, workflow_id),
    )


@router.post("/console/workflows/{workflow_id}/approve")
def workflow_approve(
    request: Request,
    db: DbSession,
    csrf: Csrf,
    workflow_id: PathId,
    reason: ReasonField = "",
) -> Response:
    """Approve the pending deploy (deployer, as ``POST /workflows/{id}/approve``)."""
    return _workflow_action(
        request,
        db,
        workflow_id,
        Role.deployer,
        csrf,
        lambda who: workflows.approve(db, workflow_id, who, reason.strip() or None),
    )


# ---------------------------------------------------------------- schedules and drift


@router.get("/console/schedules")
def schedules_page(
    request: Request,
    db: DbSession,
    after: After = 0,
    configuration_id: Cursor = None,
) -> Response:
    """Schedules (25 per page) and the accuracy over time of one configuration."""
    me = _signed_in(request, db)
    if me is None:
        return _to_sign_in(request)
    rows, next_after = ops.schedule_list(db, after)
    choices: dict[int, str] = {}
    for r in rows:
        choices.setdefault(r["s"].configuration_id, r["robot"])
    chosen = configuration_id or next(iter(choices), None)
    if chosen is not None and chosen not in choices:
        try:
            choices[chosen] = ops.robot_name(db, chosen)
        except Problem as p:
            return _error(request, me, p.status, p.detail)
    ctx = {
        "rows": rows,
        "after": after,
        "next_after": next_after,
        "choices": choices,
        "chosen": chosen,
        "flags": ops.drift_flags(db, chosen) if chosen is not None else [],
    }
    return _page(request, "schedules.html", me, ctx)


@router.get("/console/schedules/accuracy.json")
def schedules_accuracy(
    request: Request,
    db: DbSession,
    configuration_id: Annotated[int, Query(ge=1, le=MAX_ID)],
) -> Response:
    """Accuracy over time (mm) and drift flags of a configuration, for the chart."""
    _json_signed_in(request, db)
    return json_response(ops.accuracy_series(db, configuration_id))
