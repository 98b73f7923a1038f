"""Adapter to :mod:`kinematics.validation` (the kinematics checks behind every 422).

Maps ``ModelValidationError`` (a list of errors with ``.path`` and
``.reason``) to a 422 problem whose ``errors`` name each field, prefixed
with where the document sits in the request. If the kinematics validation
module is not installed the routes answer 501 instead of accepting
unchecked documents.
"""

from __future__ import annotations

import importlib
from typing import Any

from calibration.session import Session
from kinematics.robot import Robot
from service.common.jsonutil import require_finite
from service.problems import invalid, invalid_many, not_implemented


def _module(name: str, what: str) -> Any:
    try:
        return importlib.import_module(name)
    except ModuleNotFoundError as exc:
        if exc.name == name:
            raise not_implemented(what) from None
        raise


def _join(prefix: str, path: str) -> str:
    path = str(path or "").lstrip(".")
    if not prefix:
        return path or "document"
    if not path:
        return prefix
    return f"{prefix}{path}" if path.startswith("[") else f"{prefix}.{path}"


def _as_problem(exc: Exception, prefix: str, title: str) -> Exception:
    errs = getattr(exc, "errors", None)
    items: list[dict[str, str]] = []
    if isinstance(errs, list | tuple):
        for e in errs:
            items.append(
                {
                    "field": _join(prefix, getattr(e, "path", "")),
                    "reason": str(getattr(e, "reason", e)),
                }
            )
    if not items:
        items = [{"field": prefix or "document", "reason": str(exc)}]
    return invalid_many(items, title=title)


def validate_robot(doc: Any, prefix: str = "robot") -> Robot:
    """A valid robot from a ``parcal.robot/1`` document, or a 422 naming the fields."""
    if not isinstance(doc, dict):
        raise invalid(prefix, "must be a parcal.robot/1 JSON object")
    require_finite(doc, prefix)
    mod = _module("kinematics.validation", "robot validation (kinematics.validation)")
    try:
        robot: Robot = mod.validate_robot_document(doc)
    except mod.ModelValidationError as exc:
        raise _as_problem(exc, prefix, "Invalid robot") from None
    return robot


def validate_session(doc: Any, robot: Robot, prefix: str = "session") -> Session:
    """A valid session for ``robot`` from a ``parcal.session/1`` document, or a 422."""
    if not isinstance(doc, dict):
        raise invalid(prefix, "must be a parcal.session/1 JSON object")
    require_finite(doc, prefix)
    mod = _module("calibration.validation", "session validation (calibration.validation)")
    try:
        session: Session = mod.validate_session_document(doc, robot)
    except mod.ModelValidationError as exc:
        raise _as_problem(exc, prefix, "Invalid session") from None
    return session


def assembly_to_robot(doc: Any, prefix: str = "assembly") -> Robot:
    """The dyad model of a module assembly (:func:`kinematics.modules.compile_assembly`).

    The compiled model goes through the same robot validation as a posted one.
    """
    if not isinstance(doc, dict):
        raise invalid(prefix, "must be a parcal.assembly/1 JSON object")
    require_finite(doc, prefix)
    mod = _module("kinematics.modules", "module assemblies (kinematics.modules)")
    try:
        robot: Robot = mod.compile_assembly(doc)
    except mod.AssemblyError as exc:
        raise invalid(
            _join(prefix, exc.path), exc.reason, title="Invalid module assembly"
        ) from None
    except (ValueError, KeyError, TypeError) as exc:
        raise invalid(prefix, str(exc), title="Invalid module assembly") from None
    return validate_robot(robot.to_dict(), prefix=prefix)
