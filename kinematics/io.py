"""Parsing and serialising the exchange documents (no file I/O: str and dict only).

- :func:`robot_from_json` / :func:`robot_to_json`: ``parcal.robot/1`` text <-> Robot,
  validated (:mod:`kinematics.validation`). Floats are written by ``json``,
  i.e. with ``repr`` precision, so text -> Robot -> text reproduces every
  float bit for bit.
- :func:`load_robot`: a parsed document (dict) or text -> validated Robot.
- :func:`fk_document`, :func:`ik_document`, :func:`poses_document`: the
  ``parcal.fk/1``, ``parcal.ik/1`` and ``parcal.poses/1`` documents of
  ``shared/formats/README.md``.

JSON cannot hold NaN: where a pose did not converge (FK) its
``T_base_platform`` entry is ``null`` and its unsolved passive joint values
are ``null`` (the actuated values stay), with the reason in ``status``.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from kinematics.robot import Robot
from kinematics.validation import (
    POSES_FORMAT,
    ModelValidationError,
    ValidationError,
    validate_robot_document,
)

FK_FORMAT = "parcal.fk/1"
IK_FORMAT = "parcal.ik/1"


def parse_json(text: str) -> Any:
    """``json.loads`` whose errors are a :class:`ModelValidationError` at ``(document)``."""
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise ModelValidationError(
            [
                ValidationError(
                    "(document)",
                    f"not valid JSON: {exc.msg} at line {exc.lineno} column {exc.colno}",
                )
            ]
        ) from None


def dumps(doc: Any, indent: int | None = 1) -> str:
    """JSON text with repr-precision floats; NaN or inf is an error, never written."""
    return json.dumps(doc, indent=indent, allow_nan=False)


def load_robot(doc: Mapping[str, Any] | str) -> Robot:
    """A validated robot from a ``parcal.robot/1`` document or its JSON text."""
    if isinstance(doc, str):
        doc = parse_json(doc)
    return validate_robot_document(doc)


def robot_from_json(text: str) -> Robot:
    """Parse and validate ``parcal.robot/1`` JSON text."""
    return load_robot(text)


def robot_to_json(robot: Robot, indent: int | None = 1) -> str:
    """``parcal.robot/1`` JSON text of ``robot`` (floats at repr precision)."""
    return dumps(robot.to_dict(), indent=indent)


def _matrices(T: ArrayLike) -> list[Any]:
    A = np.asarray(T, dtype=float)
    return [None if not np.all(np.isfinite(M)) else M.tolist() for M in A]


def poses_document(T_base_platform: ArrayLike) -> dict[str, Any]:
    """``parcal.poses/1``: platform poses T_{B,A}, shape (P, 4, 4), mm."""
    T = np.asarray(T_base_platform, dtype=float).reshape(-1, 4, 4)
    if not np.all(np.isfinite(T)):
        raise ValueError("T_base_platform: contains NaN or inf")
    return {"format": POSES_FORMAT, "T_base_platform": T.tolist()}


def _nest_nullable(robot: Robot, q: np.ndarray) -> list[Any]:
    """(n_joints,) -> [leg][dyad] with None where q is NaN."""
    return [
        [None if not np.isfinite(x) else float(x) for x in q[robot.leg_slice(i)]]
        for i in range(robot.n_legs)
    ]


def fk_document(
    robot: Robot,
    T_base_platform: ArrayLike,
    q: ArrayLike,
    converged: ArrayLike,
    status: list[str] | None = None,
    residual: ArrayLike | None = None,
) -> dict[str, Any]:
    """``parcal.fk/1`` from FK results.

    Parameters
    ----------
    T_base_platform : (P, 4, 4)
        Solved platform poses T_{B,A}; NaN where not converged (written as null).
    q : (P, n_joints)
        All joint values with the solved passive ones; NaN entries -> null.
    converged : (P,) bool
    status, residual : optional per-pose status words and closure residuals (mm).
    """
    T = np.asarray(T_base_platform, dtype=float)
    Q = np.asarray(q, dtype=float)
    doc: dict[str, Any] = {
        "format": FK_FORMAT,
        "T_base_platform": _matrices(T),
        "joint_values": [_nest_nullable(robot, row) for row in Q],
        "converged": [bool(c) for c in np.asarray(converged)],
    }
    if status is not None:
        doc["status"] = [str(s) for s in status]
    if residual is not None:
        doc["residual_mm"] = [
            None if not np.isfinite(r) else float(r) for r in np.asarray(residual, dtype=float)
        ]
    return doc


def ik_document(robot: Robot, q: ArrayLike, valid: ArrayLike) -> dict[str, Any]:
    """``parcal.ik/1``: per pose the list of valid branches, each ``[leg][dyad]``.

    Parameters
    ----------
    q : (P, S, n_joints)
        Joint values of every branch (kinematics.ik.IKResult.q).
    valid : (P, S) bool
        Which branches exist; an unreachable pose gets an empty list.
    """
    Q = np.asarray(q, dtype=float)
    V = np.asarray(valid, dtype=bool)
    sols = []
    for p in range(Q.shape[0]):
        sols.append([robot.nest_q(Q[p, s]) for s in range(Q.shape[1]) if V[p, s]])
    return {"format": IK_FORMAT, "solutions": sols}
