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
import importlib
import json
import logging
import re
from collections.abc import AsyncIterator
from typing import Annotated, Any

import numpy as np
from fastapi import APIRouter, Body, Request
from starlette.responses import Response

from kinematics.robot import Robot
from service.common.examples import body_schema, ex
from service.common.jsonutil import json_response, nan_to_none, require_finite
from service.common.routing import StrictRoute
from service.common.types import PathId
from service.compute.pool import (
    ComputeCrashed,
    ComputeFailed,
    ComputeTimeout,
    PoolFull,
    pool_for,
)
from service.db import Database
from service.deps import AppSettings, Viewer
from service.problems import Problem, invalid, not_implemented, unavailable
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


def _mod(name: str) -> Any:
    try:
        return importlib.import_module(name)
    except ModuleNotFoundError as exc:
        if exc.name == name:
            raise not_implemented(name) from None
        raise


def _robot(db: Any, target: str, ident: int) -> Robot:
    return Robot.from_dict(json.loads(_robot_json(db, target, ident)))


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
    ws = _mod("kinematics.workspace")
    require_finite(body, "")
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
    fkm = _mod("kinematics.fk")
    require_finite(body, "")
    mode = body.get("mode", "numerical")
    if mode not in ("numerical", "sensor"):
        raise invalid("mode", "must be 'numerical' (from the actuated joints) or 'sensor'")
    nested = body.get("joint_values")
    if not isinstance(nested, list) or not nested:
        raise invalid("joint_values", "required: [pose][leg][dyad] joint values")
    if len(nested) > max_poses:
        raise invalid("joint_values", f"{len(nested)} poses; at most {max_poses} per request")
    for p, pose in enumerate(nested):
        if not isinstance(pose, list) or len(pose) != robot.n_legs:
            raise invalid(f"joint_values[{p}]", f"must list {robot.n_legs} legs")
        for i, leg in enumerate(pose):
            n = robot.leg_sizes[i]
            if (
                not isinstance(leg, list)
                or len(leg) != n
                or not all(isinstance(x, int | float) and not isinstance(x, bool) for x in leg)
            ):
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


def _is_pose(m: Any) -> bool:
    return (
        isinstance(m, list)
        and len(m) == 4
        and all(
            isinstance(row, list)
            and len(row) == 4
            and all(isinstance(x, int | float) and not isinstance(x, bool) for x in row)
            for row in m
        )
    )


def _ik_poses(body: dict[str, Any]) -> list[Any]:
    """``T_base_platform``: one 4x4 pose or a non-empty list of them (a ragged one is a 422)."""
    T = body.get("T_base_platform")
    if not isinstance(T, list) or not T:
        raise invalid("T_base_platform", "required: one 4x4 pose or a list of them")
    if not _is_pose(T):
        for p, pose in enumerate(T):
            if not _is_pose(pose):
                raise invalid(f"T_base_platform[{p}]", "must be a 4x4 matrix of numbers")
    return T


def ik(robot: Robot, body: dict[str, Any], max_poses: int) -> dict[str, Any]:
    ikm = _mod("kinematics.ik")
    require_finite(body, "")
    T = _ik_poses(body)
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


_NUMBERS = {"type": "array", "items": {"type": "number"}}
_FK_BODY = body_schema(
    {
        "joint_values": {
            "type": "array",
            "minItems": 1,
            "items": {"type": "array", "items": _NUMBERS},
            "description": "[pose][leg][dyad] joint values (rad, mm)",
        },
        "mode": {"enum": ["numerical", "sensor"]},
    },
    ("joint_values",),
)
_ROW4 = {"type": "array", "items": {"type": "number"}, "minItems": 4, "maxItems": 4}
_POSE = {"type": "array", "items": _ROW4, "minItems": 4, "maxItems": 4}
_IK_BODY = body_schema(
    {
        "T_base_platform": {
            "oneOf": [_POSE, {"type": "array", "minItems": 1, "items": _POSE}],
            "description": "one 4x4 pose or a list of them",
        }
    },
    ("T_base_platform",),
)
_WORKSPACE_BODY = body_schema(
    {
        "R_base_platform": {
            "type": "array",
            "minItems": 3,
            "maxItems": 3,
            "items": {**_NUMBERS, "minItems": 3, "maxItems": 3},
        },
        "n_samples": {"type": "integer", "minimum": 100, "maximum": 50_000},
        "seed": {"type": "integer", "minimum": 0, "maximum": 2**31 - 1},
        "section_z": {**_NUMBERS, "minItems": 1, "maxItems": 8},
    }
)

BUSY: dict[int | str, dict[str, Any]] = {
    503: {
        "description": "every compute process is busy, a compute process died, or the "
        "database connection was lost (see Retry-After)"
    },
    504: {"description": "the computation was stopped at PARCAL_COMPUTE_TIMEOUT_S"},
}

for target in ("configurations", "versions"):

    def _make(target: str = target) -> None:
        @router.post(
            f"/{target}/{{ident}}/fk",
            summary=f"Forward kinematics on a {target[:-1]} (bounded batch)",
            name=f"fk_{target}",
            openapi_extra=_FK_BODY,
            responses=BUSY,
        )
        def post_fk(
            ident: PathId,
            request: Request,
            who: Viewer,
            settings: AppSettings,
            body: Annotated[dict[str, Any], Body(openapi_examples=_fk_examples())],
        ) -> Response:
            doc = _read_robot(request, target, ident)
            return json_response(_compute(request, "fk", doc, body, settings.max_kinematics_poses))

        @router.post(
            f"/{target}/{{ident}}/ik",
            summary=f"Inverse kinematics on a {target[:-1]}: every branch (bounded batch)",
            name=f"ik_{target}",
            openapi_extra=_IK_BODY,
            responses=BUSY,
        )
        def post_ik(
            ident: PathId,
            request: Request,
            who: Viewer,
            settings: AppSettings,
            body: Annotated[dict[str, Any], Body(openapi_examples=_ik_examples())],
        ) -> Response:
            _ik_poses(body)  # bad input: 422 before a compute process is taken
            doc = _read_robot(request, target, ident)
            return json_response(_compute(request, "ik", doc, body, settings.max_kinematics_poses))

        @router.post(
            f"/{target}/{{ident}}/workspace.png",
            summary=f"Picture of the positioning workspace of a {target[:-1]}",
            name=f"workspace_{target}",
            response_class=Response,
            responses={200: {"content": {"image/png": {"schema": {"type": "string"}}}}, **BUSY},
            openapi_extra=_WORKSPACE_BODY,
        )
        def post_workspace(
            ident: PathId,
            request: Request,
            who: Viewer,
            body: Annotated[dict[str, Any], Body(openapi_examples={"default": ex("Defaults", {})})],
        ) -> Response:
            require_finite(body, "")
            _workspace_args(body)  # bad input: 422 before a compute process is taken
            doc = _read_robot(request, target, ident)
            return Response(_compute(request, "workspace", doc, body), media_type="image/png")

    _make()


MAX_WORKSPACE_SAMPLES = 50_000
#: At most this many inside points are drawn in the 3-D view (drawing is most of the time).
MAX_DRAWN_POINTS = 5_000


def _workspace_args(body: dict[str, Any]) -> tuple[dict[str, Any], list[float] | None]:
    """positioning_workspace keyword arguments and section heights, bounded."""
    allowed = ("R_base_platform", "n_samples", "seed", "section_z")
    out: dict[str, Any] = {"n_samples": 20_000}
    section_z: list[float] | None = None
    for k, v in body.items():
        if k not in allowed:
            raise invalid(k, f"unknown field; known: {', '.join(allowed)}")
        if k == "R_base_platform":
            if not (
                isinstance(v, list)
                and len(v) == 3
                and all(
                    isinstance(row, list)
                    and len(row) == 3
                    and all(isinstance(x, int | float) and not isinstance(x, bool) for x in row)
                    for row in v
                )
            ):
                raise invalid(k, "must be a 3x3 rotation matrix (3 lists of 3 numbers)")
            out[k] = np.asarray(v, dtype=float)
        elif k in ("n_samples", "seed"):
            hi = MAX_WORKSPACE_SAMPLES if k == "n_samples" else 2**31 - 1
            lo = 100 if k == "n_samples" else 0
            if not isinstance(v, int) or isinstance(v, bool) or not lo <= v <= hi:
                raise invalid(k, f"must be an integer from {lo} to {hi}")
            out[k] = v
        elif k == "section_z":
            if (
                not isinstance(v, list)
                or not 1 <= len(v) <= 8
                or not all(isinstance(z, int | float) and not isinstance(z, bool) for z in v)
            ):
                raise invalid(k, "must be a list of 1 to 8 heights in mm")
            section_z = [float(z) for z in v]
    return out, section_z
