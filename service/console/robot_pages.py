"""The console's robot, configuration and measurement-session pages (docs/console-robots.md).

Permanent URLs, mirroring the API's resources (``/robots/{id}``,
``/configurations/{id}``, ``/sessions/{id}``):

- ``/console/robots?q=&after=``: the robots, 50 a page, searched by name, and the form
  creating a robot from a model file (``POST /console/robots``, operator and up);
- ``/console/robots/{id}?before=``: a robot, its current configuration in 3-D, its
  modules and its history of configurations (newest first, 20 a page);
- ``/console/configurations/{id}?version=&sessions_after=&versions_before=``: one
  configuration in 3-D (nominal against the deployed, newest or chosen version), its
  modules, versions and sessions, and the session upload form (operator and up);
- ``POST /console/configurations/{id}/sessions``: the upload (JSON or CSV), with the
  CSRF token and role check of every console form;
- ``POST /console/configurations/{id}/jobs``: start a calibration job (as ``POST /jobs``),
  then its live page ``/console/jobs/{id}``;
- ``/console/sessions/{id}``: a session's pose coverage, plots and outliers.

Pages are the templates ``robots.html``, ``robot.html``, ``configuration.html`` and
``session.html`` with the scripts ``static/robot3d.js`` (three.js) and
``static/session.js`` (uPlot); the data a script draws is embedded in the page as JSON.
"""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, File, Form, Query, Request, UploadFile
from starlette.responses import HTMLResponse, RedirectResponse, Response

from service.auth.models import Role
from service.common.types import MAX_ID, PathId
from service.console import actions
from service.console import robot_service as rs
from service.console.views import (
    Csrf,
    _authorize,
    _error,
    _page,
    _record_page,
    _search_page,
)
from service.deployments.views import dispatch
from service.deps import DbSession
from service.jobs.service import known_methods
from service.problems import Problem
from service.robots.service import get_configuration
from service.sessions.service import KINDS

router = APIRouter(include_in_schema=False)

Cursor = Annotated[int, Query(ge=0, le=MAX_ID)]
#: The form's text fields (provenance), as long as the API's ``Text``.
FormText = Annotated[str, Form(max_length=2000)]
#: A model file pasted into the robot form (the API's body limit is larger; a thesis
#: robot is 5 kB).
PastedDoc = Annotated[str, Form(max_length=2_000_000)]


@router.get("/console/robots", response_class=HTMLResponse)
def robots_list(
    request: Request,
    db: DbSession,
    q: Annotated[str, Query(max_length=200, description="name contains")] = "",
    after: Cursor = 0,
) -> Response:
    """The robots, :data:`robot_service.ROBOTS_PAGE` a page, by id; ``q`` searches names."""
    extra: dict[str, Any] = {"create": {}, "create_errors": []}
    return _search_page(request, db, "robots.html", rs.robots_page, q, after, extra)


@router.post("/console/robots", response_class=HTMLResponse)
def robot_create(
    request: Request,
    db: DbSession,
    csrf: Csrf,
    file: Annotated[UploadFile | None, File()] = None,
    document: PastedDoc = "",
    name: Annotated[str, Form(max_length=200)] = "",
    description: FormText = "",
    label: Annotated[str, Form(max_length=200)] = "",
) -> Response:
    """Create a robot with its first configuration from a model file or pasted text
    (operator and up, as ``POST /robots``): 303 to the new robot's page, or the robots
    page again with the errors (at their line and column in the file)."""
    _, refused = _authorize(request, db, Role.operator, csrf)
    if refused is not None:
        return refused
    raw = (file.file.read() if file is not None else b"") or document.encode()
    try:
        if not raw.strip():
            why = "choose a parcal.robot/1 JSON file or paste one"
            raise actions.FormRefused(422, "Invalid input", [rs.Located("file", why)])
        robot_id, _ = actions.create_robot(db, raw, name, description, label)
    except actions.FormRefused as r:
        db.rollback()
        given = {"name": name, "description": description, "label": label}
        extra = {"create": given, "create_errors": r.errors, "create_title": r.title}
        return _search_page(request, db, "robots.html", rs.robots_page, "", 0, extra, r.status)
    db.commit()
    return RedirectResponse(f"/console/robots/{robot_id}", status_code=303)


@router.get("/console/robots/{robot_id}", response_class=HTMLResponse)
def robot_page(request: Request, db: DbSession, robot_id: PathId, before: Cursor = 0) -> Response:
    """A robot: its current configuration in 3-D, modules, history of configurations."""
    return _record_page(request, db, "robot.html", lambda: rs.robot_page(db, robot_id, before))


def _configuration_context(ctx: dict[str, Any], **extra: Any) -> dict[str, Any]:
    """The configuration page's template context: its data ``ctx`` (from
    :func:`robot_service.configuration_page`) and the state of its forms (empty, or a
    refused form's values and errors in ``extra``)."""
    base = {"kinds": KINDS, "methods": known_methods(), "upload": {}, "upload_errors": []}
    return {**base, "job": {}, "job_errors": [], **ctx, **extra}


def _configuration_refused(
    request: Request, db: Any, me: Any, config_id: int, status: int, **extra: Any
) -> Response:
    """The configuration page again after a refused form (``extra``: its errors), with
    the status the API would answer."""
    db.rollback()
    ctx = _configuration_context(rs.configuration_page(db, config_id, None, 0, 0), **extra)
    return _page(request, "configuration.html", me, ctx, status)


@router.get("/console/configurations/{config_id}", response_class=HTMLResponse)
def configuration_page(
    request: Request,
    db: DbSession,
    config_id: PathId,
    version: Annotated[int | None, Query(ge=1, le=MAX_ID)] = None,
    sessions_after: Cursor = 0,
    versions_before: Cursor = 0,
) -> Response:
    """A configuration: 3-D view (nominal and calibrated), modules, versions, sessions and
    the session upload form."""
    return _record_page(
        request,
        db,
        "configuration.html",
        lambda: _configuration_context(
            rs.configuration_page(db, config_id, version, sessions_after, versions_before)
        ),
    )


@router.post("/console/configurations/{config_id}/sessions", response_class=HTMLResponse)
def upload_session(
    request: Request,
    db: DbSession,
    csrf: Csrf,
    config_id: PathId,
    file: Annotated[UploadFile | None, File()] = None,
    kind: Annotated[str, Form(max_length=40)] = "",
    device: FormText = "",
    operator: FormText = "",
    measured_at: Annotated[str, Form(max_length=100)] = "",
    notes: FormText = "",
) -> Response:
    """Upload a session file (operator and up, as ``POST /configurations/{id}/sessions``).

    Stored: 303 to the session's page (the configuration's, for several). Refused: the
    configuration page again with the errors at their line and column, and the status
    the API would answer (400, 422).
    """
    me, refused = _authorize(request, db, Role.operator, csrf)
    if refused is not None:
        return refused
    assert me is not None
    given = {"device": device, "operator": operator, "measured_at": measured_at, "notes": notes}
    form = rs.UploadForm(file.filename or "" if file else "", kind, given)
    try:
        cfg = get_configuration(db, config_id)
        raw = file.file.read() if file is not None else b""
        if not raw:
            raise rs.UploadRefused(
                422, "Invalid input", [rs.Located("file", "choose a non-empty JSON or CSV file")]
            )
        ids = rs.upload(db, cfg, raw, form, me.principal, request.app.state.settings.max_poses)
    except Problem as p:
        return _error(request, me, p.status, p.detail)
    except rs.UploadRefused as r:
        upload = {"kind": kind, "filename": form.filename, **given}
        return _configuration_refused(
            request,
            db,
            me,
            config_id,
            r.status,
            upload=upload,
            upload_errors=r.errors,
            upload_title=r.title,
        )
    db.commit()
    target = (
        f"/console/sessions/{ids[0]}" if len(ids) == 1 else f"/console/configurations/{config_id}"
    )
    return RedirectResponse(target, status_code=303)


@router.get("/console/sessions/{session_id}", response_class=HTMLResponse)
def session_page(request: Request, db: DbSession, session_id: PathId) -> Response:
    """A measurement session: pose coverage, joint and platform plots, outliers."""
    return _record_page(request, db, "session.html", lambda: rs.session_page(db, session_id))


@router.post("/console/configurations/{config_id}/jobs", response_class=HTMLResponse)
def start_job(
    request: Request,
    db: DbSession,
    csrf: Csrf,
    config_id: PathId,
    method: Annotated[str, Form(max_length=40)] = "",
    session_ids: Annotated[list[int], Form(max_length=1000)] = [],  # noqa: B006
    validation_session_ids: Annotated[list[int], Form(max_length=1000)] = [],  # noqa: B006
    max_iterations: Annotated[str, Form(max_length=10)] = "",
) -> Response:
    """Start a calibration job on this configuration (operator and up, as ``POST /jobs``):
    303 to the job's live page, or the configuration page with the refusal."""
    me, refused = _authorize(request, db, Role.operator, csrf)
    if refused is not None:
        return refused
    assert me is not None
    try:
        get_configuration(db, config_id)
        budget = _positive(max_iterations, "max_iterations")
        job = actions.start_job(
            db, config_id, method, session_ids, validation_session_ids, budget, me.principal
        )
    except Problem as p:
        return _error(request, me, p.status, p.detail)
    except actions.FormRefused as r:
        given = {
            "method": method,
            "session_ids": session_ids,
            "validation_session_ids": validation_session_ids,
            "max_iterations": max_iterations,
        }
        return _configuration_refused(
            request, db, me, config_id, r.status, job=given, job_errors=r.errors
        )
    db.commit()
    request.app.state.metrics.jobs_created.inc()
    dispatch(request, "dispatch_job", job.id)
    return RedirectResponse(f"/console/jobs/{job.id}", status_code=303)


def _positive(text: str, field: str) -> int | None:
    """The form's optional positive integer ``field`` (empty: None)."""
    text = text.strip()
    if not text:
        return None
    if not text.isdigit() or not 0 < int(text) <= 10_000:
        why = "a whole number from 1 to 10000, or empty for the method's default"
        raise actions.FormRefused(422, "Invalid input", [rs.Located(field, why)])
    return int(text)
