"""Adapter to :mod:`kinematics.validation` (the kinematics checks behind every 422).

Maps ``ModelValidationError`` (a list of errors with ``.path`` and
``.reason``) to a 422 problem whose ``errors`` name each field, prefixed
with where the document sits in the request. If the kinematics validation
module is not installed the routes answer 501 instead of accepting
unchecked documents.
"""

from __future__ import annotations

from typing import Any

from calibration.session import Session
from kinematics.robot import Robot
from service.common.jsonutil import require_finite
from service.problems import import_feature, invalid, invalid_many


def _validator(doc: Any, prefix: str, fmt: str, module: str, what: str) -> Any:
    """The validating module, once ``doc`` is a JSON object of finite numbers."""
    if not isinstance(doc, dict):
        raise invalid(prefix, f"must be a {fmt} JSON object")
    require_finite(doc, prefix)
    return import_feature(module, f"{what} ({module})")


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
    mod = _validator(doc, prefix, "parcal.robot/1", "kinematics.validation", "robot validation")
    try:
        robot: Robot = mod.validate_robot_document(doc)
    except mod.ModelValidationError as exc:
        raise _as_problem(exc, prefix, "Invalid robot") from None
    return robot


def validate_session(doc: Any, robot: Robot, prefix: str = "session") -> Session:
    """A valid session for ``robot`` from a ``parcal.session/1`` document, or a 422."""
    mod = _validator(
        doc, prefix, "parcal.session/1", "calibration.validation", "session validation"
    )
    try:
        session: Session = mod.validate_session_document(doc, robot)
    except mod.ModelValidationError as exc:
        raise _as_problem(exc, prefix, "Invalid session") from None
    return session


def assembly_to_robot(doc: Any, prefix: str = "assembly") -> Robot:
    """The dyad model of a module assembly (:func:`kinematics.modules.compile_assembly`).

    The compiled model goes through the same robot validation as a posted one.
    """
    mod = _validator(doc, prefix, "parcal.assembly/1", "kinematics.modules", "module assemblies")
    try:
        robot: Robot = mod.compile_assembly(doc)
    except mod.AssemblyError as exc:
        raise invalid(
            _join(prefix, exc.path), exc.reason, title="Invalid module assembly"
        ) from None
    except (ValueError, KeyError, TypeError) as exc:
        raise invalid(prefix, str(exc), title="Invalid module assembly") from None
    return validate_robot(robot.to_dict(), prefix=prefix)
