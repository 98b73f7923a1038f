"""Routes for deployments (version -> controller) and collection jobs (pose plan -> session).

Deploying by version id (``POST /versions/{id}/deployments``) or by reference
(``POST /configurations/{cid}/deployments``: ``approved``, ``v3``, with the
configured default controller) both go through
:func:`service.deployments.service.create_deployment` (deployer role,
controller check). New records are dispatched to a worker through
``app.state.dispatch_deployment`` / ``app.state.dispatch_collection`` after the
commit (see :mod:`workers.deploy_tasks`).
"""

from __future__ import annotations

import logging
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Annotated, Any

from fastapi import APIRouter, Body, Depends, Query, Request
from pydantic import BaseModel
from sqlalchemy.orm import Session
from starlette.responses import Response

from service.auth.deps import require
from service.auth.models import Role
from service.auth.service import Principal
from service.common.examples import ex
from service.common.http import page_of
from service.common.idempotency import IdempotentPost
from service.common.jsonutil import dumps, json_response
from service.common.routing import Routes, StrictRoute
from service.common.schemas import PageOut
from service.common.types import PathId, QueryId, Text, check_one_of, one_of
from service.deployments import schemas as sch
from service.deployments import service as dsvc
from service.deployments.models import COLLECTION_STATES, DEPLOYMENT_STATES
from service.deps import (
    AppSettings,
    DbSession,
    IdemKey,
    Pagination,
    RequestId,
    Viewer,
)
from service.robots.service import get_configuration
from service.settings import Settings
from service.versions import service as vsvc

router = APIRouter(tags=["deployments"], route_class=StrictRoute)
api = Routes(router)
log = logging.getLogger("parcal.deployments")


def dispatch(request: Request, hook: str, ident: int) -> None:
    """Hand record ``ident`` to a worker through ``app.state.<hook>``, after the commit.

    The record is the system of record: a failed send (broker down) is logged and
    the request still answers with the stored record; the record stays ``pending``
    and a worker's sweep (``workers.deploy_tasks.sweep``) runs it later.
    """
    fn = getattr(request.app.state, hook, None)
    if fn is None:
        return
    try:
        fn(ident)
    except Exception:  # the record stays pending; the worker sweep picks it up
        log.exception("%s %s: sending to the workers failed; left to the sweep", hook, ident)


@dataclass
class Start:
    """What a POST that records work for the workers gets: the request, its session, the
    caller, the request id, the settings and the Idempotency-Key."""

    request: Request
    db: Session
    who: Principal
    rid: str | None
    settings: Settings
    key: str | None

    def idempotent(self, body: BaseModel) -> IdempotentPost:
        """The Idempotency-Key handling of the POST whose request is ``body`` (as sent)."""
        sent = body.model_dump(exclude_unset=True)
        return IdempotentPost(self.db, self.request, self.who.token_id, self.key, sent)

    def accepted(self, idem: IdempotentPost, out: dict[str, Any], location: str) -> None:
        """Store the idempotent 202 answer ``out`` and commit the record with it."""
        idem.store(202, dumps(out), location)
        self.db.commit()


def _start_as(role: Role) -> Callable[..., Awaitable[Start]]:
    """The :class:`Start` dependency of a POST that needs ``role`` (403 below it)."""
    check = require(role)

    async def start(
        request: Request,
        db: DbSession,
        rid: RequestId,
        settings: AppSettings,
        idempotency_key: IdemKey = None,
    ) -> Start:
        return Start(request, db, await check(request), rid, settings, idempotency_key)

    return start


DeployStart = Annotated[Start, Depends(_start_as(Role.deployer))]
CollectStart = Annotated[Start, Depends(_start_as(Role.operator))]


def _deployed(st: Start, idem: IdempotentPost, d: Any) -> Response:
    """202 for a recorded deployment: store the idempotent answer, commit, then send it to
    the workers (a broker outage is logged, not raised: the sweep sends it later)."""
    out = dsvc.deployment_view(d)
    location = f"/deployments/{d.id}"
    st.accepted(idem, out, location)
    dispatch(st.request, "dispatch_deployment", d.id)
    return json_response(out, 202, headers={"Location": location})


#: What the two deployment routes answer (both record the deployment for the workers).
_DEPLOYMENT_ANSWERS: dict[str, Any] = {
    "status_code": 202,
    "response_model": sch.DeploymentOut,
    "responses": {
        202: {"description": "recorded; a worker pushes it (status at Location)"},
        403: {"description": "deploying needs the deployer role"},
    },
}


@router.post(
    "/configurations/{config_id}/deployments",
    summary="Deploy a version (number, 'v3' or alias) to a controller (deployer)",
    **_DEPLOYMENT_ANSWERS,
)
def post_configuration_deployment(
    config_id: PathId,
    st: DeployStart,
    body: Annotated[
        sch.ReferenceDeploymentCreate,
        Body(
            openapi_examples={
                "approved": ex(
                    "Deploy what 'approved' points at",
                    {"version": "approved", "controller": "hub:///run/parcal/cell3.sock"},
                ),
                "default": ex("Version 3 to PARCAL_CONTROLLER_URL", {"version": "v3"}),
            }
        ),
    ],
) -> Response:
    idem = st.idempotent(body)
    if (replay := idem.replay()) is not None:
        return replay
    get_configuration(st.db, config_id)
    v = vsvc.resolve(st.db, config_id, str(body.version))
    controller = dsvc.resolve_controller(body.controller, st.settings.controller_url)
    allowed = dsvc.allowed_controllers(st.settings)
    d = dsvc.create_deployment(
        st.db, v, controller, st.who, st.rid, move_alias=body.move_alias, allowed=allowed
    )
    return _deployed(st, idem, d)


@router.post(
    "/versions/{version_id}/deployments",
    summary="Deploy a version to a robot controller (deployer; Idempotency-Key supported)",
    **_DEPLOYMENT_ANSWERS,
)
def post_deployment(
    version_id: PathId,
    st: DeployStart,
    body: Annotated[
        sch.DeploymentCreate,
        Body(
            openapi_examples={
                "ctl": ex("To a controller", {"controller": "hub:///run/parcal/cell3.sock"})
            }
        ),
    ],
) -> Response:
    idem = st.idempotent(body)
    if (replay := idem.replay()) is not None:
        return replay
    v = vsvc.get_version(st.db, version_id)
    allowed = dsvc.allowed_controllers(st.settings)
    d = dsvc.create_deployment(st.db, v, body.controller, st.who, st.rid, allowed=allowed)
    return _deployed(st, idem, d)


@api.get("/deployments/{deployment_id}", sch.DeploymentOut, "A deployment")
def get_deployment(deployment_id: PathId, db: DbSession, who: Viewer) -> Response:
    return json_response(dsvc.deployment_view(dsvc.get_deployment(db, deployment_id)))


@api.get(
    "/deployments",
    PageOut[sch.DeploymentOut],
    "Deployments, newest last (filter by version, configuration, status)",
)
def list_deployments(
    db: DbSession,
    who: Viewer,
    request: Request,
    page: Pagination,
    version_id: QueryId = None,
    configuration_id: QueryId = None,
    status: Annotated[Text | None, one_of(DEPLOYMENT_STATES)] = None,
) -> Response:
    check_one_of(status, DEPLOYMENT_STATES, "query.status")
    rows = dsvc.list_deployments(
        db,
        page.after,
        page.limit,
        version_id=version_id,
        configuration_id=configuration_id,
        status=status,
    )
    return page_of(request, page, rows, dsvc.deployment_view)


@api.accepted(
    "/configurations/{config_id}/collections",
    sch.CollectionOut,
    "Measure a session through the gateway: explicit poses or N planned poses (operator)",
    responses={202: "recorded; a worker drives the robot (status at Location)"},
)
def post_collection(
    config_id: PathId,
    st: CollectStart,
    body: Annotated[
        sch.CollectionCreate,
        Body(
            openapi_examples={
                "planned": ex(
                    "30 poses sampled inside the workspace",
                    {"plan": {"n_poses": 30, "seed": 1}, "controller": "hub:///tmp/pc.sock"},
                ),
                "explicit": ex(
                    "Actuated joint targets (rad)",
                    {"poses": [[0.1, -0.2, 0.0, 0.1, 0.2, -0.1]]},
                ),
            }
        ),
    ],
) -> Response:
    idem = st.idempotent(body)
    if (replay := idem.replay()) is not None:
        return replay
    c = dsvc.create_collection(
        st.db,
        config_id,
        body.model_dump(exclude_none=True),
        st.who,
        st.settings.controller_url,
        st.settings.max_poses,
        st.rid,
        allowed=dsvc.allowed_controllers(st.settings),
    )
    out = dsvc.collection_view(c)
    location = f"/collections/{c.id}"
    st.accepted(idem, out, location)
    dispatch(st.request, "dispatch_collection", c.id)
    return json_response(out, 202, headers={"Location": location})


@api.get(
    "/collections/{collection_id}", sch.CollectionOut, "A collection job (session_id once done)"
)
def get_collection(
    collection_id: PathId,
    db: DbSession,
    who: Viewer,
    poses: Annotated[bool, Query(description="include the pose plan")] = False,
) -> Response:
    return json_response(
        dsvc.collection_view(dsvc.get_collection(db, collection_id), with_plan=poses)
    )


@api.get("/collections", PageOut[sch.CollectionOut], "Collection jobs, newest last")
def list_collections(
    db: DbSession,
    who: Viewer,
    request: Request,
    page: Pagination,
    configuration_id: QueryId = None,
) -> Response:
    rows = dsvc.list_collections(db, page.after, page.limit, configuration_id)
    return page_of(request, page, rows, dsvc.collection_view)


__all__ = ["COLLECTION_STATES", "router"]
