"""Routes for the model registry: versions, export, diff, aliases, tags.

The deployment routes (``POST /versions/{id}/deployments`` among them) are
:mod:`service.deployments.views`'.
"""

from __future__ import annotations

import json
from typing import Annotated, Any

from fastapi import APIRouter, Body, Query, Request
from starlette.concurrency import run_in_threadpool
from starlette.responses import Response

from service.common.examples import (
    ALIAS_OUT,
    DIFF_OUT,
    ID,
    OBJ,
    TEXT,
    VERSION_OUT,
    VERSION_REF,
    body_schema,
    ex,
    ok,
    robot_doc,
)
from service.common.http import page_response
from service.common.idempotency import IdempotentPost
from service.common.jsonutil import RawJSON, json_response, require_finite
from service.common.routing import StrictRoute
from service.common.types import MAX_ID, PathId, Text, check_id
from service.deps import (
    DbSession,
    IdemKey,
    Operator,
    Pagination,
    RequestId,
    Viewer,
)
from service.problems import Problem, invalid
from service.robots.service import get_configuration
from service.robots.validation import validate_robot
from service.versions import service as svc

router = APIRouter(tags=["versions"], route_class=StrictRoute)


@router.get(
    "/versions/{version_id}",
    summary="A model version (ETag; If-None-Match gives 304)",
    responses={**ok(VERSION_OUT), 304: {"description": "not modified"}},
)
async def get_version(version_id: PathId, who: Viewer, request: Request) -> Response:
    # The hot path: async (no thread hop), immutable parts cached, one indexed query.
    # A miss reads in the threadpool: never block the loop on a pooled connection.
    cache: svc.VersionCache = request.app.state.version_cache
    body = cache.get_cached(version_id)
    if body is None:
        body = await run_in_threadpool(cache.get_json, request.app.state.db.read, version_id)
    tag = svc.version_etag(body)
    if request.headers.get("if-none-match") == tag:
        return Response(status_code=304, headers={"ETag": tag})
    return RawJSON(body, headers={"ETag": tag})


def _version_response(db: Any, v: Any, request: Request) -> Response:
    body = svc.version_json(db, v)
    tag = svc.version_etag(body)
    if request.headers.get("if-none-match") == tag:
        return Response(status_code=304, headers={"ETag": tag})
    return RawJSON(body, headers={"ETag": tag})


@router.post(
    "/configurations/{config_id}/versions",
    status_code=201,
    summary="Import a model version (a calibrated model from elsewhere)",
    responses={422: {"description": "the model fails the kinematics validation"}},
    openapi_extra=body_schema(
        {
            "robot": {**OBJ, "description": "parcal.robot/1 of the configuration's structure"},
            "note": TEXT,
            "metrics": {**OBJ, "additionalProperties": True},
            "parent_version_id": ID,
            "method": {**TEXT, "minLength": 1},
        },
        ("robot",),
    ),
)
def import_version(
    config_id: PathId,
    request: Request,
    db: DbSession,
    who: Operator,
    body: Annotated[
        dict[str, Any],
        Body(
            openapi_examples={
                "import": ex(
                    "A calibrated model measured elsewhere",
                    {"robot": robot_doc(), "note": "from the CMM software", "metrics": {}},
                )
            }
        ),
    ],
    idempotency_key: IdemKey = None,
) -> Response:
    idem = IdempotentPost(db, request, who.token_id, idempotency_key, body)
    if (replay := idem.replay()) is not None:
        return replay
    cfg = get_configuration(db, config_id)
    extra = set(body) - {"robot", "note", "metrics", "parent_version_id", "method"}
    if extra:
        raise invalid(sorted(extra)[0], "unknown field")
    robot = validate_robot(body.get("robot"), "robot")
    existing = json.loads(cfg.robot_json)
    if [len(leg["dyads"]) for leg in existing["legs"]] != list(robot.leg_sizes):
        raise invalid(
            "robot.legs",
            f"dyads per leg {list(robot.leg_sizes)} differ from configuration {config_id}'s "
            f"{[len(leg['dyads']) for leg in existing['legs']]}; a new structure is a new "
            "configuration",
        )
    metrics = body.get("metrics") or {}
    if not isinstance(metrics, dict):
        raise invalid("metrics", "must be an object")
    require_finite(metrics, "metrics")
    note = body.get("note", "")
    if not isinstance(note, str):
        raise invalid("note", "must be a string")
    parent = body.get("parent_version_id")
    if parent is not None:
        parent = check_id(parent, "parent_version_id", "a version id of this configuration")
        pv = db.get(svc.ModelVersion, parent)
        if pv is None or pv.configuration_id != config_id:
            raise invalid("parent_version_id", f"configuration {config_id} has no version {parent}")
    method = body.get("method", "import")
    if not isinstance(method, str) or not method:
        raise invalid("method", "must be a string")
    v = svc.create_version(
        db,
        config_id,
        robot,
        method=method,
        parent_version_id=parent,
        metrics=metrics,
        note=note,
        created_by_id=who.token_id,
    )
    out = svc.version_json(db, v)
    location = f"/versions/{v.id}"
    idem.store(201, out, location)
    db.commit()
    return RawJSON(out, status_code=201, headers={"Location": location})


@router.get("/configurations/{config_id}/versions", summary="Versions of a configuration")
def list_versions(
    config_id: PathId, db: DbSession, who: Viewer, request: Request, page: Pagination
) -> Response:
    get_configuration(db, config_id)
    rows = svc.list_versions(db, config_id, page.after, page.limit)
    items = [json.loads(svc.version_json(db, v, full=False)) for v in rows]
    return page_response(request, items, page, rows[-1].id if rows else None)


@router.get(
    "/configurations/{config_id}/versions/{ref}",
    summary="A version by number (3, v3) or alias (candidate, approved, deployed)",
)
def get_version_ref(
    config_id: PathId, ref: Text, db: DbSession, who: Viewer, request: Request
) -> Response:
    return _version_response(db, svc.resolve(db, config_id, ref), request)


@router.get("/versions/{version_id}/export", summary="The version's model as parcal.robot/1")
def export_version(version_id: PathId, db: DbSession, who: Viewer) -> Response:
    v = svc.get_version(db, version_id)
    return RawJSON(
        v.robot_json,
        headers={
            "ETag": f'"{v.content_hash[:32]}"',
            "Content-Disposition": (
                f'attachment; filename="config{v.configuration_id}-v{v.number}.robot.json"'
            ),
        },
    )


@router.get(
    "/versions/{version_id}/diff",
    summary="What changed from this version to another (T0 as twist coordinates, leg ends, ...)",
    responses=ok(DIFF_OUT),
)
def diff_versions(
    version_id: PathId,
    db: DbSession,
    who: Viewer,
    other: Annotated[int, Query(ge=1, le=MAX_ID, description="id of the version to compare with")],
) -> Response:
    a = svc.get_version(db, version_id)
    b = svc.get_version(db, other)
    return json_response(svc.diff(a, b))


@router.put(
    "/versions/{version_id}",
    summary="Versions are immutable (always 409)",
    responses={409: {}},
    operation_id="put_version",
)
@router.patch(
    "/versions/{version_id}",
    summary="Versions are immutable (always 409)",
    responses={409: {}},
    operation_id="patch_version",
)
@router.delete(
    "/versions/{version_id}",
    summary="Versions are immutable (always 409)",
    responses={409: {}},
    operation_id="delete_version",
)
def change_version(version_id: PathId, db: DbSession, who: Operator) -> Response:
    svc.get_version(db, version_id)
    raise Problem(
        409,
        "Conflict",
        "model versions are immutable; create a new version, or move an alias to roll back",
        slug="immutable",
    )


# ------------------------------------------------------------------- tags
@router.put(
    "/versions/{version_id}/tags/{tag}",
    summary="Add a free tag",
    status_code=201,
    responses={
        200: {"description": "the version had the tag already"},
        201: {"description": "added"},
    },
)
def put_tag(
    version_id: PathId, tag: Text, request: Request, db: DbSession, who: Operator, rid: RequestId
) -> Response:
    v = svc.get_version(db, version_id)
    created = svc.add_tag(db, v, tag, who, rid)
    db.commit()
    request.app.state.version_cache.invalidate_labels()
    _, tags = svc.version_labels(db, v)
    return json_response({"version_id": v.id, "tags": tags}, 201 if created else 200)


@router.delete("/versions/{version_id}/tags/{tag}", status_code=204, summary="Remove a tag")
def delete_tag(
    version_id: PathId, tag: Text, request: Request, db: DbSession, who: Operator, rid: RequestId
) -> Response:
    v = svc.get_version(db, version_id)
    svc.remove_tag(db, v, tag, who, rid)
    db.commit()
    request.app.state.version_cache.invalidate_labels()
    return Response(status_code=204)


# ------------------------------------------------------------------- aliases
@router.get("/configurations/{config_id}/aliases", summary="The configuration's aliases")
def list_aliases(config_id: PathId, db: DbSession, who: Viewer) -> Response:
    return json_response(
        {"items": [svc.alias_view(db, a) for a in svc.list_aliases(db, config_id)]}
    )


@router.get("/configurations/{config_id}/aliases/{name}", summary="An alias (with its ETag)")
def get_alias(config_id: PathId, name: Text, db: DbSession, who: Viewer) -> Response:
    a = svc.get_alias(db, config_id, name)
    return json_response(svc.alias_view(db, a), headers={"ETag": svc.alias_etag(a)})


@router.put(
    "/configurations/{config_id}/aliases/{name}",
    summary="Point an alias at a version (If-Match; 'deployed' needs the deployer role)",
    responses={
        **ok(ALIAS_OUT, 200, "moved"),
        201: {"description": "created"},
        403: {"description": "moving 'deployed' needs deployer"},
        412: {"description": "If-Match does not match the alias's ETag"},
    },
    openapi_extra=body_schema(
        {"version": VERSION_REF, "version_id": ID, "reason": TEXT},
        one_of=(("version",), ("version_id",)),
    ),
)
def put_alias(
    config_id: PathId,
    name: Text,
    request: Request,
    db: DbSession,
    who: Operator,
    rid: RequestId,
    body: Annotated[
        dict[str, Any],
        Body(
            openapi_examples={
                "by-number": ex("Point at v3", {"version": "v3", "reason": "passed validation"}),
                "by-id": ex("Point at version id 17", {"version_id": 17}),
            }
        ),
    ],
) -> Response:
    a, created = svc.set_alias(db, config_id, name, body, who, request, rid)
    db.commit()
    request.app.state.version_cache.invalidate_labels()
    return json_response(
        svc.alias_view(db, a), 201 if created else 200, headers={"ETag": svc.alias_etag(a)}
    )


@router.delete(
    "/configurations/{config_id}/aliases/{name}",
    status_code=204,
    summary="Remove an alias (If-Match honoured)",
    responses={412: {"description": "If-Match does not match the alias's ETag"}},
)
def delete_alias(
    config_id: PathId, name: Text, request: Request, db: DbSession, who: Operator, rid: RequestId
) -> Response:
    svc.delete_alias(db, config_id, name, who, request, rid)
    db.commit()
    request.app.state.version_cache.invalidate_labels()
    return Response(status_code=204)


@router.post(
    "/configurations/{config_id}/aliases/{name}/rollback",
    summary="Move the alias back to where it pointed before its last move (If-Match honoured)",
    responses={
        409: {"description": "the alias has no earlier position"},
        412: {"description": "If-Match does not match the alias's ETag"},
    },
)
def rollback_alias(
    config_id: PathId, name: Text, request: Request, db: DbSession, who: Operator, rid: RequestId
) -> Response:
    a = svc.rollback_alias(db, config_id, name, who, request, rid)
    db.commit()
    request.app.state.version_cache.invalidate_labels()
    return json_response(svc.alias_view(db, a), headers={"ETag": svc.alias_etag(a)})

