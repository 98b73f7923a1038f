"""Routes for robots and configurations (thin: parse, call robots.service, serialise)."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Body, Request
from starlette.responses import Response

from service.common.examples import ex, robot_doc
from service.common.http import IfMatch, page_of
from service.common.jsonutil import RawJSON, json_response
from service.common.routing import Routes, StrictRoute
from service.common.schemas import PageOut, RobotDocument
from service.common.types import PathId
from service.deps import DbSession, Operator, Pagination, Viewer
from service.robots import schemas as sch
from service.robots import service as svc

router = APIRouter(tags=["robots"], route_class=StrictRoute)
api = Routes(router)


def _robot_examples() -> dict[str, Any]:
    return {
        "with-model": ex(
            "A robot with its first configuration (dyad model)",
            {"name": "cell-3", "description": "lab cell 3", "robot": robot_doc()},
        ),
        "bare": ex("A robot without a configuration yet", {"name": "cell-4"}),
        "parcal.robot/1": ex(
            "A bare parcal.robot/1 document (name from the document)", robot_doc()
        ),
    }


@api.created(
    "/robots",
    sch.RobotCreated,
    "Create a robot (optionally with its first configuration)",
    response_description="created; Location names the robot",
    responses={409: {}, 422: {}},
)
def create_robot(
    db: DbSession,
    who: Operator,
    body: Annotated[sch.RobotIn, Body(openapi_examples=_robot_examples())],
) -> Response:
    cfg_body: dict[str, Any] | None
    if isinstance(body, sch.BareRobotDocument):
        name, desc, cfg_body = body.name or "", "", body.model_dump(exclude_unset=True)
    else:
        name, desc = body.name, body.description
        fields = body.model_dump(
            exclude_unset=True, include={"robot", "assembly", "label", "valid_from"}
        )
        cfg_body = fields if ("robot" in fields or "assembly" in fields) else None
    row = svc.create_robot(db, name, desc)
    cfg = svc.create_configuration(db, row, cfg_body) if cfg_body is not None else None
    db.commit()
    out = svc.robot_view(db, row)
    if cfg is not None:
        out["configuration"] = svc.configuration_view(db, cfg, full=False)
    return json_response(
        out, 201, headers={"Location": f"/robots/{row.id}", "ETag": svc.robot_etag(row)}
    )


@api.get("/robots", PageOut[sch.RobotOut], "List robots")
def list_robots(db: DbSession, who: Viewer, request: Request, page: Pagination) -> Response:
    rows = svc.list_robots(db, page.after, page.limit)
    return page_of(request, page, rows, lambda r: svc.robot_view(db, r))


@api.get("/robots/{robot_id}", sch.RobotOut, "A robot")
def get_robot(robot_id: PathId, db: DbSession, who: Viewer) -> Response:
    row = svc.get_robot(db, robot_id)
    return json_response(svc.robot_view(db, row), headers={"ETag": svc.robot_etag(row)})


@api.patch(
    "/robots/{robot_id}",
    sch.RobotOut,
    "Rename or describe a robot (If-Match honoured)",
    responses={409: "the name is taken", 412: "If-Match does not match the current ETag"},
)
def patch_robot(
    robot_id: PathId,
    db: DbSession,
    who: Operator,
    body: Annotated[
        sch.RobotPatch, Body(openapi_examples={"rename": ex("Rename", {"name": "cell-3b"})})
    ],
    if_match: IfMatch = None,
) -> Response:
    row = svc.update_robot(
        db, robot_id, body.model_dump(exclude_unset=True), expected_etag=if_match
    )
    db.commit()
    return json_response(svc.robot_view(db, row), headers={"ETag": svc.robot_etag(row)})


def _config_examples() -> dict[str, Any]:
    return {
        "dyad-model": ex(
            "A configuration given as a dyad model",
            {"label": "as built", "valid_from": "2026-12-01T08:00:00Z", "robot": robot_doc()},
        ),
        "parcal.robot/1": ex("A bare parcal.robot/1 document", robot_doc()),
    }


@api.created(
    "/robots/{robot_id}/configurations",
    sch.ConfigurationOut,
    "Add a configuration (a reconfiguration is a new configuration)",
    response_description="created",
    responses={422: "the model fails the kinematics validation"},
)
def create_configuration(
    robot_id: PathId,
    db: DbSession,
    who: Operator,
    body: Annotated[sch.ConfigurationIn, Body(openapi_examples=_config_examples())],
) -> Response:
    robot = svc.get_robot(db, robot_id)
    cfg = svc.create_configuration(db, robot, body.model_dump(exclude_unset=True))
    db.commit()
    return json_response(
        svc.configuration_view(db, cfg),
        201,
        headers={"Location": f"/configurations/{cfg.id}", "ETag": svc.configuration_etag(cfg)},
    )


@api.get(
    "/robots/{robot_id}/configurations",
    PageOut[sch.ConfigurationSummary],
    "A robot's configurations",
)
def list_configurations(
    robot_id: PathId, db: DbSession, who: Viewer, request: Request, page: Pagination
) -> Response:
    svc.get_robot(db, robot_id)
    rows = svc.list_configurations(db, robot_id, page.after, page.limit)
    return page_of(request, page, rows, lambda c: svc.configuration_view(db, c, full=False))


@api.get("/configurations/{config_id}", sch.ConfigurationOut, "A configuration with its dyad model")
def get_configuration(config_id: PathId, db: DbSession, who: Viewer) -> Response:
    cfg = svc.get_configuration(db, config_id)
    return json_response(
        svc.configuration_view(db, cfg), headers={"ETag": svc.configuration_etag(cfg)}
    )


@api.get(
    "/configurations/{config_id}/robot",
    RobotDocument,
    "The configuration's model as parcal.robot/1",
)
def get_configuration_robot(config_id: PathId, db: DbSession, who: Viewer) -> Response:
    cfg = svc.get_configuration(db, config_id)
    return RawJSON(cfg.robot_json)


@api.put(
    "/configurations/{config_id}",
    sch.ConfigurationOut,
    "Replace an unreferenced configuration's model (If-Match honoured)",
    responses={409: "sessions, versions or jobs refer to it", 412: {}},
)
def put_configuration(
    config_id: PathId,
    db: DbSession,
    who: Operator,
    body: Annotated[sch.ConfigurationIn, Body(openapi_examples=_config_examples())],
    if_match: IfMatch = None,
) -> Response:
    cfg = svc.replace_configuration(
        db, config_id, body.model_dump(exclude_unset=True), expected_etag=if_match
    )
    db.commit()
    return json_response(
        svc.configuration_view(db, cfg), headers={"ETag": svc.configuration_etag(cfg)}
    )
