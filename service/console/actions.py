"""The console's three "start something" forms, each through the domain service the API's
route calls, with the same checks:

- :func:`create_robot`: a robot with its first configuration from a ``parcal.robot/1``
  (or ``parcal.assembly/1``) file, as ``POST /robots`` (:mod:`service.robots.service`);
- :func:`start_job`: a calibration job, as ``POST /jobs``
  (:func:`service.jobs.service.create_job`);
- :func:`deploy`: a deployment of a version to a controller, as
  ``POST /versions/{id}/deployments`` (:func:`service.deployments.service.create_deployment`).

The caller (the page's route) has checked the session, the CSRF token and the role; it
commits and hands the record to the workers. A refusal is a :class:`FormRefused` whose
errors name the form field, or the line and column of the file at fault.
"""

from __future__ import annotations

import json
from typing import Any

from pydantic import TypeAdapter
from sqlalchemy.orm import Session

from kinematics.robot import ROBOT_FORMAT
from service.auth.service import Principal
from service.common.jsonutil import check_tree
from service.common.schemas import validated
from service.console.robot_service import Located, UploadRefused, decode, locate_json
from service.deployments import service as deployments
from service.deployments.models import Deployment
from service.jobs import service as jobs
from service.jobs.models import Job
from service.problems import Problem
from service.robots import service as robots
from service.robots.schemas import RobotCreate
from service.versions import service as versions

#: A refused form: HTTP status, title and the located errors (the upload's type).
FormRefused = UploadRefused
_ROBOT = TypeAdapter(RobotCreate)
ASSEMBLY_FORMAT = "parcal.assembly/1"


def _form_errors(p: Problem) -> FormRefused:
    """A refusal whose errors concern form fields (no place in a file)."""
    errs = p.errors or [{"field": "form", "reason": p.detail}]
    return FormRefused(p.status, p.title, [Located(e["field"], e["reason"]) for e in errs])


def _robot_refused(p: Problem, text: str, doc: Any) -> FormRefused:
    """The errors of a refused robot file: the model's fields at their line and column."""
    out = []
    for e in p.errors or [{"field": "file", "reason": p.detail}]:
        f = e["field"]
        if f.startswith(("robot", "assembly")):
            out.append(locate_json(text, doc, e, drop=("body", "robot", "assembly")))
        else:
            out.append(Located(f, e["reason"]))
    return FormRefused(p.status, p.title, out)


def create_robot(
    db: Session, raw: bytes, name: str, description: str, label: str
) -> tuple[int, int]:
    """(robot id, configuration id) of a new robot whose first configuration is the model
    file ``raw`` (``parcal.robot/1``, or a ``parcal.assembly/1`` module assembly).

    ``name`` empty: the document's ``name``. The body is the one ``POST /robots`` takes
    (``{"name", "description", "robot"|"assembly", "label"}``), checked by the same
    schema, then stored by the robots service (kinematics validation, unique name).
    """
    text = decode(raw)
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        loc = Located("file", f"not valid JSON: {exc.msg}", exc.lineno, exc.colno)
        raise FormRefused(400, "Bad request", [loc]) from None
    except RecursionError:
        raise FormRefused(400, "Bad request", [Located("file", "JSON nested too deep")]) from None
    if not isinstance(doc, dict) or doc.get("format") not in (ROBOT_FORMAT, ASSEMBLY_FORMAT):
        reason = f"a {ROBOT_FORMAT} or {ASSEMBLY_FORMAT} document (a JSON object with 'format')"
        raise FormRefused(422, "Invalid input", [Located("file", reason)])
    key = "robot" if doc["format"] == ROBOT_FORMAT else "assembly"
    body: dict[str, Any] = {"name": name.strip() or str(doc.get("name") or ""), key: doc}
    if description.strip():
        body["description"] = description.strip()
    if label.strip():
        body["label"] = label.strip()
    try:
        check_tree(doc)
        fields = validated(_ROBOT, body).model_dump(
            exclude_unset=True, include={"robot", "assembly", "label"}
        )
        row = robots.create_robot(db, body["name"], body.get("description", ""))
        cfg = robots.create_configuration(db, row, fields)
    except Problem as p:
        raise _robot_refused(p, text, doc) from None
    return row.id, cfg.id


def start_job(
    db: Session,
    config_id: int,
    method: str,
    session_ids: list[int],
    validation_session_ids: list[int],
    max_iterations: int | None,
    who: Principal,
) -> Job:
    """Record a calibration job on configuration ``config_id`` as ``POST /jobs`` does
    (queued; the caller commits and dispatches it)."""
    options: dict[str, Any] = {}
    if max_iterations is not None:
        options["max_iterations"] = max_iterations
    body: dict[str, Any] = {
        "configuration_id": config_id,
        "method": method,
        "session_ids": session_ids,
        "options": options,
    }
    if validation_session_ids:
        body["validation_session_ids"] = validation_session_ids
    if not session_ids:
        raise FormRefused(
            422, "Invalid input", [Located("session_ids", "choose at least one session")]
        )
    try:
        return jobs.create_job(db, body, who)
    except Problem as p:
        raise _form_errors(p) from None


def deploy(
    db: Session,
    version_id: int,
    controller: str,
    who: Principal,
    request_id: str | None,
    settings: Any,
) -> Deployment:
    """Record a deployment of version ``version_id`` to ``controller`` (the server's
    ``PARCAL_CONTROLLER_URL`` when empty), as ``POST /versions/{id}/deployments``; the
    caller commits and dispatches it. Deployer role, controller allow-list and audit are
    the deployments service's."""
    deployments.check_deployer(who)
    v = versions.get_version(db, version_id)
    allowed = deployments.allowed_controllers(settings)
    try:
        target = deployments.resolve_controller(
            controller.strip() or None, settings.controller_url, allowed=allowed
        )
        return deployments.create_deployment(db, v, target, who, request_id, allowed=allowed)
    except Problem as p:
        if p.status == 403:
            raise
        raise _form_errors(p) from None


def controller_choices(settings: Any) -> list[str]:
    """The controllers the deploy form offers: the allow-list, the default first."""
    allowed = deployments.allowed_controllers(settings) or []
    default = settings.controller_url
    return ([default] if default else []) + [c for c in allowed if c != default]
