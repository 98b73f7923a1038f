"""Routes for measurement sessions: upload as parcal.session/1 (JSON) or CSV, read, never change."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Header, Query, Request
from starlette.concurrency import run_in_threadpool
from starlette.responses import Response

from service.common.examples import session_doc
from service.common.http import page_of
from service.common.idempotency import IdempotentPost
from service.common.jsonutil import RawJSON, dumps, json_response, loads_strict
from service.common.routing import Routes, StrictRoute, refuse_changes
from service.common.schemas import PageOut, SessionDocument, request_schema, validated
from service.common.types import PathId, Text
from service.deps import AppSettings, DbSession, Operator, Pagination, RequestId, Viewer
from service.problems import Problem
from service.robots.models import Configuration
from service.robots.service import configuration_robot, get_configuration
from service.sessions import schemas as sch
from service.sessions import service as svc

router = APIRouter(tags=["sessions"], route_class=StrictRoute)
api = Routes(router)

_UPLOAD_DOC = {
    "requestBody": {
        "required": True,
        "content": {
            "application/json": {
                "schema": request_schema("SessionUpload", sch.UPLOAD),
                "examples": {
                    "wrapped": {
                        "summary": "A session with provenance",
                        "value": {
                            "session": session_doc(),
                            "provenance": {
                                "device": "Leica AT960 #2",
                                "operator": "jdoe",
                                "measured_at": "2026-12-01T09:30:00Z",
                                "notes": "after crash",
                            },
                        },
                    },
                    "bare": {"summary": "A bare parcal.session/1", "value": session_doc()},
                    "bulk": {
                        "summary": "Several sessions at once (all or none are stored)",
                        "value": {"sessions": [session_doc(), {"session": session_doc()}]},
                    },
                },
            },
            "text/csv": {
                "schema": {"type": "string"},
                "example": "q1_1,q1_2,q1_3,q2_1,q2_2,q2_3,q3_1,q3_2,q3_3\n"
                "0.1,0.2,-0.3,0.0,0.1,0.2,-0.1,0.3,0.1\n",
            },
        },
    }
}


def _store(
    db: Any,
    cfg_id: int,
    raw: bytes,
    content_type: str,
    who: Any,
    request: Request,
    params: dict[str, Any],
    max_poses: int,
    key: str | None,
    rid: str | None,
) -> Response:
    cfg: Configuration = get_configuration(db, cfg_id)
    idem = IdempotentPost(db, request, who.token_id, key, raw + content_type.encode())
    if (replay := idem.replay()) is not None:
        return replay
    if content_type.startswith("text/csv"):
        try:
            text = raw.decode("utf-8-sig")
        except UnicodeDecodeError:
            raise Problem(
                400, "Bad request", "body: CSV must be UTF-8", slug="bad-request"
            ) from None
        robot = configuration_robot(cfg)
        kind = params.get("kind") or ""
        doc: Any = svc.csv_to_document(text, robot.leg_sizes, kind, robot.name)
        given = {k: v for k, v in params.items() if k != "kind" and v is not None}
        prov = svc.provenance(validated(sch.PROVENANCE, given, "provenance"))
        prefix = "csv"
    elif content_type.startswith("application/json") or not content_type:
        body = loads_strict(raw)
        upload = validated(sch.UPLOAD, body)
        if isinstance(upload, sch.SessionBatch):
            return _store_many(db, cfg, upload, who, max_poses, idem)
        doc, prov, prefix = svc.session_input(upload)
        if params.get("kind") and doc.get("kind") != params["kind"]:
            raise Problem(
                422,
                "Invalid input",
                "kind: the query's kind differs from the document's",
                slug="invalid-input",
            )
    else:
        raise Problem(
            415,
            "Unsupported media type",
            f"Content-Type {content_type!r}: use application/json or text/csv",
            slug="unsupported-media-type",
        )
    row = svc.create_session(db, cfg, doc, prov, who, max_poses, prefix=prefix or "session")
    out = svc.session_view(row, cfg.robot_id)
    location = f"/sessions/{row.id}"
    idem.store(201, dumps(out), location)
    db.commit()
    return json_response(out, 201, headers={"Location": location})


def _store_many(
    db: Any,
    cfg: Configuration,
    body: sch.SessionBatch,
    who: Any,
    max_poses: int,
    idem: IdempotentPost,
) -> Response:
    """Bulk upload: all sessions are stored in one transaction, or none (422 names which)."""
    rows = []
    for k, item in enumerate(body.sessions):
        doc, prov, prefix = svc.session_input(item, prefix=f"sessions[{k}]")
        rows.append(svc.create_session(db, cfg, doc, prov, who, max_poses, prefix=prefix))
    out = {"items": [svc.session_view(r, cfg.robot_id) for r in rows]}
    idem.store(201, dumps(out))
    db.commit()
    return json_response(out, 201)


@api.created(
    "/configurations/{config_id}/sessions",
    sch.SessionOut | sch.SessionBatchOut,
    "Upload a measurement session (parcal.session/1 JSON or CSV); immutable once stored",
    openapi_extra=_UPLOAD_DOC,
    response_description="stored; Location names the session",
    responses={415: "neither JSON nor CSV", 422: "the session fails the kinematics validation"},
)
async def upload_session(
    config_id: PathId,
    request: Request,
    db: DbSession,
    who: Operator,
    settings: AppSettings,
    rid: RequestId,
    kind: Annotated[Text | None, Query(description="CSV: self-calibration or end-effector")] = None,
    device: Annotated[Text | None, Query(description="CSV: measuring device")] = None,
    operator: Annotated[Text | None, Query(description="CSV: who measured")] = None,
    measured_at: Annotated[Text | None, Query(description="CSV: ISO 8601 time")] = None,
    notes: Annotated[Text | None, Query()] = None,
    idempotency_key: Annotated[str | None, Header()] = None,
) -> Response:
    raw = await request.body()
    ctype = request.headers.get("content-type", "").lower()
    params = {
        "kind": kind,
        "device": device,
        "operator": operator,
        "measured_at": measured_at,
        "notes": notes,
    }
    return await run_in_threadpool(
        _store,
        db,
        config_id,
        raw,
        ctype,
        who,
        request,
        params,
        settings.max_poses,
        idempotency_key,
        rid,
    )


@api.get(
    "/configurations/{config_id}/sessions", PageOut[sch.SessionOut], "Sessions of a configuration"
)
def list_config_sessions(
    config_id: PathId, db: DbSession, who: Viewer, request: Request, page: Pagination
) -> Response:
    cfg = get_configuration(db, config_id)
    rows = svc.list_sessions(db, config_id, page.after, page.limit)
    return page_of(request, page, rows, lambda r: svc.session_view(r, cfg.robot_id))


@api.get("/sessions/{session_id}", sch.SessionOut, "A session's provenance and summary")
def get_session(session_id: PathId, db: DbSession, who: Viewer) -> Response:
    row = svc.get_session(db, session_id)
    cfg = get_configuration(db, row.configuration_id)
    return json_response(
        svc.session_view(row, cfg.robot_id), headers={"ETag": f'"{row.content_hash[:24]}"'}
    )


@api.get("/sessions/{session_id}/document", SessionDocument, "The session as parcal.session/1")
def get_session_document(session_id: PathId, db: DbSession, who: Viewer) -> Response:
    row = svc.get_session(db, session_id)
    return RawJSON(row.document_json, headers={"ETag": f'"{row.content_hash[:24]}"'})


@refuse_changes(router, "/sessions/{session_id}", "session", "Sessions are immutable (always 409)")
def change_session(session_id: PathId, db: DbSession, who: Operator) -> Response:
    svc.get_session(db, session_id)
    raise svc.immutable()
