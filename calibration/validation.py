"""Validation of measurement-session documents (``parcal.session/1``).

The checks of ``shared/formats/README.md`` for sessions, plus the physical ones the
schema cannot state: joint counts per leg and dyad match the robot, values are finite,
every measured pose is in SE(3) to :data:`kinematics.validation.MEASURED_TOL`, one pose
per joint reading. Problems are collected with :class:`kinematics.validation.Errors`
and raised together as :class:`kinematics.validation.ModelValidationError`, each with
the field path a user reads (``joint_values[3][1][0]``).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from calibration.session import SESSION_FORMAT, Session
from kinematics.robot import Robot
from kinematics.se3 import Array
from kinematics.validation import (
    MEASURED_TOL,
    Errors,
    ModelValidationError,
    ValidationError,
    short_repr,
)

__all__ = [
    "SESSION_FORMAT",
    "SESSION_KINDS",
    "ModelValidationError",
    "session_errors",
    "validate_session_document",
]

SESSION_KINDS = ("self-calibration", "end-effector")


def _joint_values(e: Errors, x: Any, robot: Robot) -> Array | None:
    path = "joint_values"
    if not isinstance(x, list) or not x:
        e.add(path, "missing or empty, must be [pose][leg][dyad] numbers")
        return None
    sizes = robot.leg_sizes
    q = np.empty((len(x), robot.n_joints))
    ok = True
    for p, pose in enumerate(x):
        pp = f"{path}[{p}]"
        if not isinstance(pose, list) or len(pose) != robot.n_legs:
            n = len(pose) if isinstance(pose, list) else short_repr(pose)
            e.add(pp, f"has {n} legs, the robot has {robot.n_legs}")
            ok = False
            continue
        for i, legq in enumerate(pose):
            lp = f"{pp}[{i}]"
            if not isinstance(legq, list) or len(legq) != sizes[i]:
                n = len(legq) if isinstance(legq, list) else short_repr(legq)
                e.add(lp, f"has {n} joint values, leg {i} has {sizes[i]} joints")
                ok = False
                continue
            vals = [e.number(v, f"{lp}[{j}]") for j, v in enumerate(legq)]
            if any(v is None for v in vals):
                ok = False
                continue
            q[p, robot.leg_slice(i)] = vals
        if len(e.items) > 50:  # enough to show; do not drown the user
            break
    return q if ok else None


def session_errors(doc: Any, robot: Robot) -> tuple[list[ValidationError], dict[str, Any]]:
    """All problems of a ``parcal.session/1`` document for ``robot``, and the parsed arrays."""
    e = Errors()
    parsed: dict[str, Any] = {}
    if not e.header(doc, SESSION_FORMAT):
        return e.items, parsed
    kind = doc.get("kind")
    if kind not in SESSION_KINDS:
        e.add("kind", f"{short_repr(kind)}, must be one of {', '.join(SESSION_KINDS)}")
    name = doc.get("robot")
    if name is not None:
        if not isinstance(name, str):
            e.add("robot", f"{short_repr(name)}, must be a string")
        elif robot.name and name and name != robot.name:
            e.add("robot", f"session was taken on {name!r}, the robot is {robot.name!r}")
    e.units(doc, required=False)
    q = _joint_values(e, doc.get("joint_values"), robot)
    n_poses = len(doc["joint_values"]) if isinstance(doc.get("joint_values"), list) else None
    twt = tbp = None
    if "T_world_tool" in doc and doc["T_world_tool"] is not None:
        twt = e.transforms(doc["T_world_tool"], "T_world_tool", n_poses, MEASURED_TOL)
    elif kind == "end-effector":
        e.add(
            "T_world_tool", "missing: an end-effector session needs a measured tool pose per pose"
        )
    if "T_base_platform" in doc and doc["T_base_platform"] is not None:
        tbp = e.transforms(doc["T_base_platform"], "T_base_platform", n_poses, MEASURED_TOL)
    parsed.update(q=q, T_world_tool=twt, T_base_platform=tbp)
    return e.items, parsed


def validate_session_document(doc: Any, robot: Robot) -> Session:
    """Check a ``parcal.session/1`` document against ``robot`` and build the session.

    Joint counts per leg and dyad must match the robot, values be finite,
    ``T_world_tool`` present (end-effector) and every pose in SE(3) with one
    pose per joint reading; a robot name that differs from ``robot.name`` is
    an error (sessions of another robot would calibrate nonsense).

    Returns
    -------
    calibration.session.Session
        ``q`` of shape (P, n_joints), poses (P, 4, 4).
    """
    errors, parsed = session_errors(doc, robot)
    if errors:
        raise ModelValidationError(errors)
    return Session(
        kind=doc["kind"],
        q=parsed["q"],
        T_world_tool=parsed["T_world_tool"],
        T_base_platform=parsed["T_base_platform"],
        robot=str(doc.get("robot", "") or robot.name),
    )
