"""Synchronous kinematics on a configuration or a model version: FK, IK, workspace picture.

Request sizes are bounded (``PARCAL_MAX_KINEMATICS_POSES`` poses per call,
``MAX_WORKSPACE_SAMPLES`` samples). The numerics are :mod:`kinematics.fk`,
:mod:`kinematics.ik` and :mod:`kinematics.workspace`; a module that is not
installed gives 501.

A route reads the model in a short read transaction, ends it, and only then
computes - in the bounded process pool of :mod:`service.compute.pool`, never
inside a database transaction (a POST used to hold SQLite's write lock while it
computed, and every writer of the service waited). All processes busy: 503 with
``Retry-After``; past ``PARCAL_COMPUTE_TIMEOUT_S``: the work is killed, 504.
"""

from __future__ import annotations

import contextlib
import json
import logging
import re
from collections.abc import AsyncIterator
from typing import Annotated, Any

import numpy as np
from fastapi import APIRouter, Body, Request
from starlette.responses import Response

from kinematics.robot import Robot
from service.common.examples import ex
from service.common.jsonutil import json_response, nan_to_none
from service.common.routing import Routes, StrictRoute
from service.common.types import PathId
from service.compute.pool import (
    ComputeCrashed,
    ComputeFailed,
    ComputeTimeout,
    PoolFull,
    pool_for,
)
from service.compute.schemas import FkIn, FkOut, IkIn, IkOut, WorkspaceIn
from service.db import Database
from service.deps import AppSettings, Viewer
from service.problems import Problem, import_feature, invalid, unavailable
from service.robots.service import get_configuration
from service.versions.service import get_version

log = logging.getLogger("parcal.service")


@contextlib.asynccontextmanager
async def _prewarm(app: Any) -> AsyncIterator[None]:
    """Start the compute processes with the server (``PARCAL_COMPUTE_PREWARM``).

    Their imports (numpy, the kinematics, matplotlib) took 21 s on a cold, loaded
    host; started here they import while the server comes up, and the first FK/IK
    request does not wait. ``pool_for`` only spawns them (no waiting here). Off,
    the pool starts on the first compute request, as before.
    """
    if app.state.settings.compute_prewarm:
        pool_for(app)
    try:
        yield
    finally:
        pool = getattr(app.state, "compute_pool", None)
        if pool is not None:
            pool.close()
            app.state.compute_pool = None


router = APIRouter(tags=["kinematics"], route_class=StrictRoute, lifespan=_prewarm)
api = Routes(router)


def _robot_json(db: Any, target: str, ident: int) -> str:
    if target == "configurations":
        return str(get_configuration(db, ident).robot_json)
    return str(get_version(db, ident).robot_json)


def _read_robot(request: Request, target: str, ident: int) -> str:
    """The model's document, read in a short read transaction that ends here."""
    db: Database = request.app.state.db
    with db.read() as s, s.begin():
        return _robot_json(s, target, ident)


#: What the compute processes run ("module:function"; tests swap in slow ones).
TARGETS = {
    "fk": "service.compute.views:fk_job",
    "ik": "service.compute.views:ik_job",
    "workspace": "service.compute.views:workspace_job",
}


def _compute(request: Request, kind: str, *args: Any) -> Any:
    pool = pool_for(request.app)
    try:
        return pool.run(TARGETS[kind], *args)
    except PoolFull:
        raise unavailable(
            f"all {pool.size} compute processes are busy; try again shortly", 2
        ) from None
    except ComputeTimeout:
        raise Problem(
            504,
            "Computation timed out",
            f"the computation was stopped at the time limit of {pool.timeout_s:g} s; "
            "ask for fewer poses or samples",
            slug="compute-timeout",
        ) from None
    except ComputeCrashed as exc:
        raise unavailable(f"the computation failed: {exc}; try again", 2) from None
    except ComputeFailed as exc:  # a bug, not the input (input errors are 422s)
        log.error("compute %s failed: %s", kind, exc, extra={"path": request.url.path})
        raise Problem(
            500, "Internal server error", "the computation failed unexpectedly; see the logs"
        ) from None


def fk_job(robot_json: str, body: dict[str, Any], max_poses: int) -> dict[str, Any]:
    """In a compute process: :func:`fk` on the stored model."""
    return fk(Robot.from_dict(json.loads(robot_json)), body, max_poses)


def ik_job(robot_json: str, body: dict[str, Any], max_poses: int) -> dict[str, Any]:
    """In a compute process: :func:`ik` on the stored model."""
    return ik(Robot.from_dict(json.loads(robot_json)), body, max_poses)


def workspace_job(robot_json: str, body: dict[str, Any]) -> bytes:
    """In a compute process: the workspace picture (PNG bytes)."""
    ws = import_feature("kinematics.workspace")
    kwargs, section_z = _workspace_args(body)
    robot = Robot.from_dict(json.loads(robot_json))
    try:
        w = ws.positioning_workspace(robot, **kwargs)
        return bytes(ws.render_png(w, section_z, max_points=MAX_DRAWN_POINTS))
    except (ValueError, TypeError) as exc:
        raise invalid(*_field_from(str(exc), "body")) from None


def _field_from(msg: str, default: str) -> tuple[str, str]:
    m = re.match(r"^([A-Za-z_][\w.\[\]]*): (.*)$", msg)
    return (m[1], m[2]) if m else (default, msg)


def fk(robot: Robot, body: dict[str, Any], max_poses: int) -> dict[str, Any]:
    """FK of ``body`` (an :class:`FkIn` as a dict): the shapes that depend on ``robot``
    (legs, joints per leg) and the poses per request are checked here."""
    fkm = import_feature("kinematics.fk")
    mode = body.get("mode", "numerical")
    nested = body["joint_values"]
    if len(nested) > max_poses:
        raise invalid("joint_values", f"{len(nested)} poses; at most {max_poses} per request")
    for p, pose in enumerate(nested):
        if len(pose) != robot.n_legs:
            raise invalid(f"joint_values[{p}]", f"must list {robot.n_legs} legs")
        for i, leg in enumerate(pose):
            n = robot.leg_sizes[i]
            if len(leg) != n:
                raise invalid(f"joint_values[{p}][{i}]", f"must be {n} numbers (leg {i + 1})")
    q = robot.flatten_q(nested)
    q = np.atleast_2d(q)
    if mode == "sensor":
        res = fkm.forward_sensor(robot, q)
        return {
            "format": "parcal.fk/1",
            "mode": "sensor",
            "T_base_platform": nan_to_none(res.T_base_platform.tolist()),
            "fit_residual": nan_to_none(res.fit_residual.tolist()),
        }
    try:
        res = fkm.forward(robot, q[:, robot.actuated_mask], q[:, robot.passive_mask])
    except ValueError as exc:
        raise invalid(*_field_from(str(exc), "joint_values")) from None
    return {
        "format": "parcal.fk/1",
        "mode": "numerical",
        "T_base_platform": nan_to_none(res.T_base_platform.tolist()),
        "joint_values": nan_to_none(robot.nest_q(res.q)),
        "converged": [bool(x) for x in res.converged],
        "status": [str(s) for s in res.status],
        "residual": nan_to_none(np.asarray(res.residual, dtype=float).tolist()),
        "iterations": [int(x) for x in res.iterations],
    }


def ik(robot: Robot, body: dict[str, Any], max_poses: int) -> dict[str, Any]:
    ikm = import_feature("kinematics.ik")
    T = body["T_base_platform"]
    if np.ndim(T) == 3 and len(T) > max_poses:
        raise invalid("T_base_platform", f"{len(T)} poses; at most {max_poses} per request")
    try:
        A = ikm.check_poses("T_base_platform", T)
    except ValueError as exc:
        raise invalid(*_field_from(str(exc), "T_base_platform")) from None
    res = ikm.inverse(robot, A)
    solutions = [
        [robot.nest_q(res.q[p, s]) for s in np.flatnonzero(res.valid[p])] for p in range(A.shape[0])
    ]
    return {"format": "parcal.ik/1", "solutions": solutions}


def _fk_examples() -> dict[str, Any]:
    return {
        "one-pose": ex(
            "One pose of the section 6.1 robot ([pose][leg][dyad]; passive values = start guess)",
            {"joint_values": [[[0.0, 0.0, 0.5], [0.0, 0.0, 0.5], [0.0, 0.0, 0.5]]]},
        )
    }


def _ik_examples() -> dict[str, Any]:
    T = np.eye(4)
    T[2, 3] = 650.0
    return {"home": ex("The home pose", {"T_base_platform": [T.tolist()]})}


BUSY: dict[int | str, dict[str, Any]] = {
    503: {
        "description": "every compute process is busy, a compute process died, or the "
        "database connection was lost (see Retry-After)"
    },
    504: {"description": "the computation was stopped at PARCAL_COMPUTE_TIMEOUT_S"},
}


def _kinematics_route(
    target: str, kind: str, body_model: type[Any], examples: dict[str, Any], summary: str
) -> None:
    """POST /{target}/{ident}/{kind} (fk or ik): the batch on the stored model, in the pool."""

    def post(
        ident: PathId, request: Request, who: Viewer, settings: AppSettings, body: Any
    ) -> Response:
        doc = _read_robot(request, target, ident)
        args = (doc, body.model_dump(), settings.max_kinematics_poses)
        return json_response(_compute(request, kind, *args))

    # the body's model is this route's: FastAPI reads it from the annotation
    post.__annotations__["body"] = Annotated[body_model, Body(openapi_examples=examples)]
    post.__name__ = f"post_{kind}"
    out = FkOut if kind == "fk" else IkOut
    api.post(f"/{target}/{{ident}}/{kind}", out, summary, name=f"{kind}_{target}", responses=BUSY)(
        post
    )


for target in ("configurations", "versions"):
    what = target[:-1]
    _kinematics_route(
        target, "fk", FkIn, _fk_examples(), f"Forward kinematics on a {what} (bounded batch)"
    )
    _kinematics_route(
        target,
        "ik",
        IkIn,
        _ik_examples(),
        f"Inverse kinematics on a {what}: every branch (bounded batch)",
    )

    def _make(target: str = target) -> None:
        @api.post(
            f"/{target}/{{ident}}/workspace.png",
            None,
            f"Picture of the positioning workspace of a {target[:-1]}",
            name=f"workspace_{target}",
            response_class=Response,
            responses={200: {"content": {"image/png": {"schema": {"type": "string"}}}}, **BUSY},
        )
        def post_workspace(
            ident: PathId,
            request: Request,
            who: Viewer,
            body: Annotated[WorkspaceIn, Body(openapi_examples={"default": ex("Defaults", {})})],
        ) -> Response:
            doc = _read_robot(request, target, ident)
            args = (doc, body.model_dump(exclude_none=True))
            return Response(_compute(request, "workspace", *args), media_type="image/png")

    _make()


#: At most this many inside points are drawn in the 3-D view (drawing is most of the time).
MAX_DRAWN_POINTS = 5_000


def _workspace_args(body: dict[str, Any]) -> tuple[dict[str, Any], list[float] | None]:
    """positioning_workspace keyword arguments and section heights of a :class:`WorkspaceIn`."""
    out: dict[str, Any] = {"n_samples": body.get("n_samples", 20_000)}
    if body.get("R_base_platform") is not None:
        out["R_base_platform"] = np.asarray(body["R_base_platform"], dtype=float)
    if body.get("seed") is not None:
        out["seed"] = body["seed"]
    section_z = body.get("section_z")
    return out, [float(z) for z in section_z] if section_z else None
