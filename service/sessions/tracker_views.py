"""``POST /sessions/{id}/tracker``: measured tool poses from a tracker export.

The body (:class:`service.sessions.tracker_schemas.TrackerUpload`) carries the
tracker file's text and its layout; the rows are matched to the poses of the
stored session ``id`` (its joint readings), the tracker frame is registered,
and a NEW end-effector session is stored on the same configuration (sessions
are immutable) by :func:`service.sessions.service.create_session`, with the
measured T_{B0,E} on the measured poses. The conversion is
:func:`calibration.tracker.import_tool_poses` (docs/tracker-import.md).

A bad file is a 422 problem whose error names the line, column and field
(``tracker line 5, column 3 (qx)``), with ``line`` and ``column`` also as
extension members of the problem document (RFC 9457 section 3.2).
"""

from __future__ import annotations

import json
from typing import Annotated, Any

import numpy as np
from fastapi import APIRouter, Body, Header, Request
from starlette.responses import Response

from calibration.session import Session as MeasSession
from service.common.idempotency import IdempotentPost
from service.common.jsonutil import dumps, json_response
from service.common.routing import StrictRoute
from service.common.types import PathId
from service.deps import AppSettings, DbSession, Operator
from service.problems import Problem, invalid
from service.robots.service import configuration_robot, get_configuration
from service.sessions import service as svc
from service.sessions.tracker_schemas import TrackerUpload, TrackerUploadOut

router = APIRouter(tags=["sessions"], route_class=StrictRoute)

_EXAMPLE = {
    "tracker": "pose,x,y,z,qw,qx,qy,qz\n"
    "0,12.5,-3.2,655.1,0.99,0.01,-0.02,0.14\n"
    "1,,,,,,,\n"
    "2,40.1,18.0,640.7,0.98,0.03,0.05,0.19\n",
    "format": {"orientation": "quat-wxyz", "units": "mm", "match": "index"},
    "registration": {"mode": "estimate"},
    "provenance": {"device": "Leica AT960 #2", "operator": "jdoe"},
}


def tracker_problem(exc: Any) -> Problem:
    """The 422 of a :class:`calibration.tracker.TrackerError`, naming line, column and field."""
    if exc.line is not None or exc.column is not None:
        fld = f"tracker {exc.where}"
    elif exc.field.startswith("pose_times"):
        fld = exc.field
    elif exc.field:
        fld = f"format.{exc.field}"
    else:
        fld = "tracker"
    extra = {k: v for k, v in (("line", exc.line), ("column", exc.column)) if v is not None}
    return Problem(
        422,
        "Invalid input",
        f"{fld}: {exc.reason}",
        slug="invalid-input",
        errors=[{"field": fld, "reason": exc.reason}],
        **extra,
    )


def _format(body: TrackerUpload) -> Any:
    from calibration.tracker import TrackerFormat

    f = body.format
    cols = {} if f.columns is None else f.columns.model_dump(exclude_none=True)
    # the request model's fields are TrackerFormat's, by name (tracker_schemas.py)
    return TrackerFormat(
        **f.model_dump(exclude={"columns", "markers"}),
        columns={k: tuple(v) for k, v in cols.items()},
        markers=None if f.markers is None else np.array(f.markers, dtype=float),
    )


def _registration(body: TrackerUpload) -> Any:
    reg = body.registration
    if reg.mode == "given":
        if reg.T_world_tracker is None:
            raise invalid("registration.T_world_tracker", "required with mode 'given'")
        return np.array(reg.T_world_tracker, dtype=float)
    if reg.T_world_tracker is not None:
        raise invalid("registration.T_world_tracker", "only with mode 'given'")
    return "estimate" if reg.mode == "estimate" else None


def _import(body: TrackerUpload, source: MeasSession, robot: Any) -> Any:
    """Run :func:`calibration.tracker.import_tool_poses`; its errors become 422 problems."""
    from calibration.tracker import TrackerError, import_tool_poses, parse_pose_times

    try:
        fmt = _format(body)
        times, kind = (None, "")
        if body.pose_times is not None:
            times, kind = parse_pose_times(body.pose_times)
        elif fmt.match == "time":
            raise invalid("pose_times", "required with match 'time': the time of every pose")
        return import_tool_poses(
            body.tracker,
            fmt,
            source,
            robot,
            registration=_registration(body),
            registration_method=body.registration.method,
            pose_times=times,
            pose_time_kind=kind,
            time_tolerance=body.time_tolerance,
        )
    except TrackerError as exc:
        raise tracker_problem(exc) from None
    except ValueError as exc:
        reason = str(exc).removeprefix("registration: ")
        raise invalid("registration", reason) from None


@router.post(
    "/sessions/{session_id}/tracker",
    status_code=201,
    summary="Merge a tracker export (CSV/TSV tool poses) into a session's poses: a new "
    "end-effector session",
    response_model=TrackerUploadOut,
    response_description="stored; Location names the new session",
    responses={422: {"description": "a bad tracker file (line, column, field) or options"}},
)
def upload_tracker(
    session_id: PathId,
    request: Request,
    db: DbSession,
    who: Operator,
    settings: AppSettings,
    body: Annotated[TrackerUpload, Body(openapi_examples={"quaternions": {"value": _EXAMPLE}})],
    idempotency_key: Annotated[str | None, Header()] = None,
) -> Response:
    row = svc.get_session(db, session_id)
    cfg = get_configuration(db, row.configuration_id)
    idem = IdempotentPost(db, request, who.token_id, idempotency_key, body.model_dump(mode="json"))
    if (replay := idem.replay()) is not None:
        return replay
    robot = configuration_robot(cfg)
    source = MeasSession.from_dict(json.loads(row.document_json), robot)
    res = _import(body, source, robot)
    prov = svc.provenance(body.provenance)
    prov.setdefault("device", "tracker import")
    note = f"tracker import onto session {row.id}"
    prov["notes"] = f"{prov['notes']} ({note})" if prov.get("notes") else note
    new = svc.create_session(
        db, cfg, res.session.to_dict(robot), prov, who, settings.max_poses, prefix="tracker"
    )
    summary = {"source_session_id": row.id, **res.summary()}
    out = {"session": svc.session_view(new, cfg.robot_id), "tracker_import": summary}
    location = f"/sessions/{new.id}"
    idem.store(201, dumps(out), location)
    db.commit()
    return json_response(out, 201, headers={"Location": location})
