"""Calibration results as ``parcal.result/1`` documents (``shared/formats/result.schema.json``).

:func:`to_result_document` writes the exchange form: ``format``, ``method``,
``calibrated_robot`` (a ``parcal.robot/1`` document), ``history``,
``metrics``, ``outliers``, ``timings``. With ``full=True`` it adds parcal's
own richer fields (allowed by the schema, ignored by other tools):
``nominal_robot``, ``identified`` (errors of the calibrated model against the
nominal one, :func:`calibration.error_model.identified_errors`),
``diagnostics`` (rank, condition number, ...) and ``residuals`` (per-pose
objective on the calibration data).

Values are made JSON-safe: numpy arrays and scalars become lists and Python
numbers, NaN and inf become ``null`` (JSON has no NaN), tuples become lists.

:func:`from_result_document` reads the calibrated robot back;
:func:`result_from_document` rebuilds a :class:`CalibrationResult`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, is_dataclass
from typing import Any

import numpy as np

from calibration.api import RESULT_FORMAT, CalibrationResult, ProgressEvent
from calibration.error_model import ModelErrors, identified_errors
from kinematics.robot import ROBOT_FORMAT, Robot

__all__ = ["from_result_document", "jsonable", "result_from_document", "to_result_document"]


def jsonable(x: Any) -> Any:
    """A JSON-serialisable copy of ``x`` (NaN / inf -> None, arrays -> lists)."""
    if isinstance(x, (Robot, ModelErrors)):
        return jsonable(x.to_dict())
    if is_dataclass(x) and not isinstance(x, type):
        return jsonable(asdict(x))
    if isinstance(x, Mapping):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, (list, tuple, set, frozenset)):
        return [jsonable(v) for v in x]
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        f = float(x)
        return f if math.isfinite(f) else None
    if x is None or isinstance(x, str):
        return x
    if isinstance(x, np.str_):
        return str(x)
    return str(x)


def to_result_document(result: CalibrationResult, *, full: bool = False) -> dict[str, Any]:
    """The result as a ``parcal.result/1`` document.

    Parameters
    ----------
    result : CalibrationResult
    full : bool
        Also write ``nominal_robot``, ``identified``, ``diagnostics`` and
        ``residuals`` (parcal's own fields).

    Raises
    ------
    ValueError
        If the identification time is missing or negative (the schema requires it).
    """
    t_id = result.timings.get("identification_s")
    if t_id is None or not math.isfinite(float(t_id)) or float(t_id) < 0:
        raise ValueError(f"timings.identification_s: {t_id!r} must be a number >= 0")
    history = [
        {
            "iteration": int(e.iteration),
            "metric": str(e.metric),
            "value": jsonable(e.value),
        }
        for e in result.history
        if math.isfinite(float(e.value))  # the schema wants a number; NaN cannot be written
    ]
    doc: dict[str, Any] = {
        "format": RESULT_FORMAT,
        "method": str(result.method),
        "calibrated_robot": result.robot.to_dict(),
        "history": history,
        "metrics": jsonable(result.metrics),
        "outliers": [int(i) for i in result.outliers],
        "timings": {str(k): float(v) for k, v in result.timings.items()},
    }
    if full:
        doc["nominal_robot"] = result.nominal.to_dict()
        identified = result.identified or identified_errors(result.robot, result.nominal).to_dict()
        doc["identified"] = jsonable(identified)
        doc["diagnostics"] = jsonable(result.diagnostics)
        doc["residuals"] = jsonable(np.asarray(result.residuals, dtype=float))
    return doc


def _need(doc: Mapping[str, Any], key: str, kind: type | tuple[type, ...]) -> Any:
    if key not in doc:
        raise ValueError(f"{key}: missing")
    v = doc[key]
    if not isinstance(v, kind) or (isinstance(v, bool) and kind is not bool):
        raise ValueError(f"{key}: must be a {getattr(kind, '__name__', kind)}")
    return v


def _robot(doc: Any, path: str) -> Robot:
    if not isinstance(doc, Mapping):
        raise ValueError(f"{path}: must be an object (a parcal.robot/1 document)")
    if doc.get("format") != ROBOT_FORMAT:
        raise ValueError(f"{path}.format: {doc.get('format')!r}, must be {ROBOT_FORMAT!r}")
    try:
        from kinematics.validation import validate_robot_document
    except ImportError:  # pragma: no cover - validation module always shipped
        return Robot.from_dict(dict(doc))
    try:
        return validate_robot_document(dict(doc))
    except ValueError as exc:
        raise ValueError(f"{path}.{exc}") from None


def from_result_document(doc: Any) -> Robot:
    """The calibrated robot of a ``parcal.result/1`` document.

    Raises
    ------
    ValueError
        ``"<field>: <reason>"`` for a malformed document.
    """
    if not isinstance(doc, Mapping):
        raise ValueError("document: must be a JSON object")
    fmt = doc.get("format")
    if fmt != RESULT_FORMAT:
        raise ValueError(f"format: {fmt!r}, must be {RESULT_FORMAT!r}")
    return _robot(_need(doc, "calibrated_robot", Mapping), "calibrated_robot")


def result_from_document(doc: Any, nominal: Robot | None = None) -> CalibrationResult:
    """Rebuild a :class:`CalibrationResult` from a ``parcal.result/1`` document.

    ``nominal`` defaults to the document's ``nominal_robot`` (full form), else
    to the calibrated robot.
    """
    robot = from_result_document(doc)
    method = _need(doc, "method", str)
    hist_doc = _need(doc, "history", list)
    history = []
    for k, h in enumerate(hist_doc):
        if not isinstance(h, Mapping) or not {"iteration", "metric", "value"} <= set(h):
            raise ValueError(f"history[{k}]: needs iteration, metric and value")
        history.append(
            ProgressEvent(
                method=method,
                iteration=int(h["iteration"]),
                metric=str(h["metric"]),
                value=float(h["value"]),
            )
        )
    timings = _need(doc, "timings", Mapping)
    if "identification_s" not in timings:
        raise ValueError("timings.identification_s: missing")
    outliers = doc.get("outliers", [])
    if not isinstance(outliers, list) or not all(
        isinstance(i, int) and not isinstance(i, bool) and i >= 0 for i in outliers
    ):
        raise ValueError("outliers: must be a list of pose indices >= 0")
    if nominal is None:
        nominal = _robot(doc["nominal_robot"], "nominal_robot") if "nominal_robot" in doc else robot
    residuals = doc.get("residuals") or []
    return CalibrationResult(
        method=method,
        robot=robot,
        nominal=nominal,
        history=history,
        metrics=dict(_need(doc, "metrics", Mapping)),
        diagnostics=dict(doc.get("diagnostics") or {}),
        residuals=np.array([np.nan if r is None else r for r in residuals], dtype=float),
        outliers=list(outliers),
        identified=dict(doc.get("identified") or {}),
        timings={str(k): float(v) for k, v in timings.items()},
    )
