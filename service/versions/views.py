"""Routes for the model registry: versions, export, diff, aliases, tags.

The deployment routes (``POST /versions/{id}/deployments`` among them) are
:mod:`service.deployments.views`'.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Annotated, Any

from fastapi import APIRouter, Body, Depends, Header, Query, Request
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool
from starlette.responses import Response

from service.auth.service import Principal
from service.common.examples import ex, robot_doc
from service.common.http import IfMatch, page_of
from service.common.idempotency import IdempotentPost
from service.common.jsonutil import RawJSON, json_response
from service.common.routing import Routes, StrictRoute
from service.common.schemas import PageOut, RobotDocument
from service.common.types import MAX_ID, PathId, Text
from service.deps import DbSession, IdemKey, Operator, Pagination, RequestId, Viewer
from service.problems import Problem
from service.robots.service import get_configuration
from service.versions import schemas as sch
from service.versions import service as svc

router = APIRouter(tags=["versions"], route_class=StrictRoute)
api = Routes(router)

#: ``If-None-Match: *`` on an alias PUT: create it only if it does not exist yet (412 if it does).
IfNoneMatch = Annotated[
    str | None,
    Header(alias="If-None-Match", description="'*': only if the alias does not exist yet"),
]


@api.get(
    "/versions/{version_id}",
    sch.VersionOut,
    "A model version (ETag; If-None-Match gives 304)",
    responses={304: "not modified"},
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


@api.created(
    "/configurations/{config_id}/versions",
    sch.VersionOut,
    "Import a model version (a calibrated model from elsewhere)",
    responses={422: "the model fails the kinematics validation"},
)
def import_version(
    config_id: PathId,
    request: Request,
    db: DbSession,
    who: Operator,
    body: Annotated[
        sch.VersionImport,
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
    sent = body.model_dump(exclude_unset=True)  # the body as sent
    idem = IdempotentPost(db, request, who.token_id, idempotency_key, sent)
    if (replay := idem.replay()) is not None:
        return replay
    v = svc.import_version(db, config_id, body, who)
    out = svc.version_json(db, v)
    location = f"/versions/{v.id}"
    idem.store(201, out, location)
    db.commit()
    return RawJSON(out, status_code=201, headers={"Location": location})


@api.get(
    "/configurations/{config_id}/versions", PageOut[sch.VersionOut], "Versions of a configuration"
)
def list_versions(
    config_id: PathId, db: DbSession, who: Viewer, request: Request, page: Pagination
) -> Response:
    get_configuration(db, config_id)
    rows = svc.list_versions(db, config_id, page.after, page.limit)
    return page_of(request, page, rows, lambda v: json.loads(svc.version_json(db, v, full=False)))


@api.get(
    "/configurations/{config_id}/versions/{ref}",
    sch.VersionOut,
    "A version by number (3, v3) or alias (candidate, approved, deployed)",
    responses={304: "not modified"},
)
def get_version_ref(
    config_id: PathId, ref: Text, db: DbSession, who: Viewer, request: Request
) -> Response:
    return _version_response(db, svc.resolve(db, config_id, ref), request)


@api.get(
    "/versions/{version_id}/export",
    RobotDocument,
    "The version's model as parcal.robot/1",
    responses={200: "the parcal.robot/1 document, as a download"},
)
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


@api.get(
    "/versions/{version_id}/diff",
    sch.VersionDiff,
    "What changed from this version to another (T0 as twist coordinates, leg ends, ...)",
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


def change_version(version_id: PathId, db: DbSession, who: Operator) -> Response:
    svc.get_version(db, version_id)
    raise Problem(
        409,
        "Conflict",
        "model versions are immutable; create a new version, or move an alias to roll back",
        slug="immutable",
    )


for _method in ("PUT", "PATCH", "DELETE"):
    router.add_api_route(
        "/versions/{version_id}",
        change_version,
        methods=[_method],
        summary="Versions are immutable (always 409)",
        status_code=409,
        response_description="versions are immutable (problem+json)",
        response_model=None,
        response_class=Response,
        operation_id=f"{_method.lower()}_version",
    )


# ------------------------------------------------------------------- labels
@dataclass
class LabelChange:
    """What a route that changes a tag or an alias gets: the session, the caller and the
    request id; :meth:`done` commits and drops the cached labels."""

    request: Request
    db: Session
    who: Principal
    rid: str | None

    def done(self) -> None:
        self.db.commit()
        self.request.app.state.version_cache.invalidate_labels()

    def alias(self, a: Any, status: int = 200) -> Response:
        """Commit, and answer with the alias and its ETag."""
        self.done()
        return json_response(
            svc.alias_view(self.db, a), status, headers={"ETag": svc.alias_etag(a)}
        )


def _label_change(request: Request, db: DbSession, who: Operator, rid: RequestId) -> LabelChange:
    return LabelChange(request, db, who, rid)


Change = Annotated[LabelChange, Depends(_label_change)]


@api.put(
    "/versions/{version_id}/tags/{tag}",
    sch.TagsOut,
    "Add a free tag",
    status_code=201,
    responses={200: ("the version had the tag already", sch.TagsOut), 201: "added"},
)
def put_tag(version_id: PathId, tag: Text, c: Change) -> Response:
    v = svc.get_version(c.db, version_id)
    created = svc.add_tag(c.db, v, tag, c.who, c.rid)
    c.done()
    _, tags = svc.version_labels(c.db, v)
    return json_response({"version_id": v.id, "tags": tags}, 201 if created else 200)


@router.delete("/versions/{version_id}/tags/{tag}", status_code=204, summary="Remove a tag")
def delete_tag(version_id: PathId, tag: Text, c: Change) -> Response:
    svc.remove_tag(c.db, svc.get_version(c.db, version_id), tag, c.who, c.rid)
    c.done()
    return Response(status_code=204)


# ------------------------------------------------------------------- aliases
@api.get("/configurations/{config_id}/aliases", sch.AliasList, "The configuration's aliases")
def list_aliases(config_id: PathId, db: DbSession, who: Viewer) -> Response:
    return json_response(
        {"items": [svc.alias_view(db, a) for a in svc.list_aliases(db, config_id)]}
    )


@api.get("/configurations/{config_id}/aliases/{name}", sch.AliasOut, "An alias (with its ETag)")
def get_alias(config_id: PathId, name: Text, db: DbSession, who: Viewer) -> Response:
    a = svc.get_alias(db, config_id, name)
    return json_response(svc.alias_view(db, a), headers={"ETag": svc.alias_etag(a)})


@api.put(
    "/configurations/{config_id}/aliases/{name}",
    sch.AliasOut,
    "Point an alias at a version (If-Match; 'deployed' needs the deployer role)",
    responses={
        200: "moved",
        201: ("created", sch.AliasOut),
        403: "moving 'deployed' needs deployer",
        412: "If-Match does not match the alias's ETag",
    },
)
def put_alias(
    config_id: PathId,
    name: Text,
    c: Change,
    body: Annotated[
        sch.AliasMove,
        Body(
            openapi_examples={
                "by-number": ex("Point at v3", {"version": "v3", "reason": "passed validation"}),
                "by-id": ex("Point at version id 17", {"version_id": 17}),
            }
        ),
    ],
    if_match: IfMatch = None,
    if_none_match: IfNoneMatch = None,
) -> Response:
    a, created = svc.move_alias(
        c.db,
        config_id,
        name,
        c.who,
        c.rid,
        version=body.version,
        version_id=body.version_id,
        reason=body.reason,
        expected_etag=if_match,
        create_only=(if_none_match or "").strip() == "*",
    )
    return c.alias(a, 201 if created else 200)


@router.delete(
    "/configurations/{config_id}/aliases/{name}",
    status_code=204,
    summary="Remove an alias (If-Match honoured)",
    responses={412: {"description": "If-Match does not match the alias's ETag"}},
)
def delete_alias(config_id: PathId, name: Text, c: Change, if_match: IfMatch = None) -> Response:
    svc.delete_alias(c.db, config_id, name, c.who, c.rid, expected_etag=if_match)
    c.done()
    return Response(status_code=204)


@api.post(
    "/configurations/{config_id}/aliases/{name}/rollback",
    sch.AliasOut,
    "Move the alias back to where it pointed before its last move (If-Match honoured)",
    responses={
        409: "the alias has no earlier position",
        412: "If-Match does not match the alias's ETag",
    },
)
def rollback_alias(config_id: PathId, name: Text, c: Change, if_match: IfMatch = None) -> Response:
    a = svc.rollback_alias(c.db, config_id, name, c.who, c.rid, expected_etag=if_match)
    return c.alias(a)
