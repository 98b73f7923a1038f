"""parcal.result/1 documents: schema validity, JSON safety, round trip."""

from __future__ import annotations

import json
from typing import Any

import jsonschema
import numpy as np
import pytest

from calibration.api import CalibrationResult, ProgressEvent, calibrate, methods
from calibration.error_model import ParameterLayout, apply
from calibration.result import (
    from_result_document,
    jsonable,
    result_from_document,
    to_result_document,
)
from calibration.simulation import make_true_robot, simulate_session, thesis_true_errors
from kinematics.examples import thesis_robot
from tests.conftest import SHARED

SHARED_SCHEMA = SHARED / "formats" / "result.schema.json"
# verbatim copy of shared/formats/result.schema.json (checked below when the file is present)
SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "$id": "parcal.result/1",
    "title": "parcal.result/1: a calibration result",
    "type": "object",
    "required": ["format", "method", "calibrated_robot", "history", "metrics", "timings"],
    "properties": {
        "format": {"const": "parcal.result/1"},
        "method": {"type": "string"},
        "calibrated_robot": {"type": "object", "description": "a parcal.robot/1 document"},
        "history": {
            "type": "array",
            "items": {
                "type": "object",
                "required": ["iteration", "metric", "value"],
                "properties": {
                    "iteration": {"type": "integer"},
                    "metric": {"type": "string"},
                    "value": {"type": "number"},
                },
            },
        },
        "metrics": {"type": "object"},
        "outliers": {"type": "array", "items": {"type": "integer", "minimum": 0}},
        "timings": {
            "type": "object",
            "required": ["identification_s"],
            "properties": {"identification_s": {"type": "number", "minimum": 0}},
        },
    },
}

NOMINAL = thesis_robot()


def _validate(doc: dict[str, Any]) -> None:
    jsonschema.Draft202012Validator(SCHEMA).validate(doc)
    json.dumps(doc, allow_nan=False)  # strict JSON: no NaN / inf


def test_inline_schema_matches_shared_file() -> None:
    if not SHARED_SCHEMA.exists():
        pytest.skip("shared/formats not mounted")
    assert json.loads(SHARED_SCHEMA.read_text()) == SCHEMA


def _synthetic() -> CalibrationResult:
    L = ParameterLayout.for_robot(NOMINAL)
    cal = apply(NOMINAL, 0.01 * np.random.default_rng(0).standard_normal(L.n_params), L)
    return CalibrationResult(
        method="linear-distance",
        robot=cal,
        nominal=NOMINAL,
        history=[
            ProgressEvent("linear-distance", 0, "mean_leg_end_distance_error_mm", 30.0),
            ProgressEvent("linear-distance", 1, "mean_leg_end_distance_error_mm", np.float64(0.1)),
            ProgressEvent("linear-distance", 2, "mean_leg_end_distance_error_mm", float("nan")),
        ],
        metrics={"calibration": {"x": np.float32(1.5), "bad": float("inf"), "v": np.arange(3)}},
        diagnostics={"rank": np.int64(57), "singular_values": np.array([3.0, np.nan])},
        residuals=np.array([0.1, 0.2]),
        outliers=[np.int64(1)],  # type: ignore[list-item]
        timings={"identification_s": 0.25},
    )


def test_minimal_document_validates_and_is_exact() -> None:
    doc = to_result_document(_synthetic())
    _validate(doc)
    assert set(doc) == {
        "format",
        "method",
        "calibrated_robot",
        "history",
        "metrics",
        "outliers",
        "timings",
    }
    assert doc["calibrated_robot"]["format"] == "parcal.robot/1"
    assert [h["iteration"] for h in doc["history"]] == [0, 1]  # NaN entry cannot be written
    assert doc["metrics"]["calibration"] == {"x": 1.5, "bad": None, "v": [0, 1, 2]}
    assert doc["outliers"] == [1] and isinstance(doc["outliers"][0], int)


def test_full_document_and_round_trip() -> None:
    res = _synthetic()
    doc = to_result_document(res, full=True)
    _validate(doc)
    assert doc["diagnostics"] == {"rank": 57, "singular_values": [3.0, None]}
    text = json.dumps(doc, allow_nan=False)
    back = result_from_document(json.loads(text))
    assert back.method == "linear-distance" and back.outliers == [1]
    assert [e.value for e in back.history] == [30.0, 0.1]
    for lb, lr in zip(back.robot.legs, res.robot.legs, strict=True):
        for db, dr in zip(lb.dyads, lr.dyads, strict=True):
            np.testing.assert_array_equal(db.T0, dr.T0)  # repr precision: exact
    np.testing.assert_array_equal(back.nominal.legs[0].dyads[0].T0, NOMINAL.legs[0].dyads[0].T0)
    # identified errors are those of the applied dx
    L = ParameterLayout.for_robot(NOMINAL)
    want = 0.01 * np.random.default_rng(0).standard_normal(L.n_params)
    got = np.concatenate(
        [np.ravel(d) for d in doc["identified"]["dt"]] + [np.ravel(doc["identified"]["dp"])]
    )
    np.testing.assert_allclose(got, want, atol=1e-12)
    np.testing.assert_array_equal(back.residuals, [0.1, 0.2])


def test_bad_documents() -> None:
    doc = to_result_document(_synthetic())
    with pytest.raises(ValueError, match="format"):
        from_result_document({**doc, "format": "parcal.robot/1"})
    with pytest.raises(ValueError, match="calibrated_robot: missing"):
        from_result_document({k: v for k, v in doc.items() if k != "calibrated_robot"})
    broken = json.loads(json.dumps(doc))
    del broken["calibrated_robot"]["legs"][0]["dyads"][0]["twist"]
    with pytest.raises(ValueError, match=r"^calibrated_robot\.legs\[0\]\.dyads\[0\]\.twist"):
        from_result_document(broken)
    with pytest.raises(ValueError, match="outliers"):
        result_from_document({**doc, "outliers": [-1]})
    with pytest.raises(ValueError, match=r"history\[0\]"):
        result_from_document({**doc, "history": [{"iteration": 0}]})
    with pytest.raises(ValueError, match="identification_s"):
        res = _synthetic()
        res.timings = {}
        to_result_document(res)
    assert jsonable({1: (np.bool_(True), None, "s")}) == {"1": [True, None, "s"]}


def test_document_of_a_registered_method() -> None:
    """A real run (whichever method is registered) writes a valid document."""
    avail = [m for m in ("nonlinear", "linear-distance", "linear-residue") if m in methods()]
    if not avail:
        pytest.skip("no self-calibration method registered yet")
    true = make_true_robot(NOMINAL, thesis_true_errors())
    s = simulate_session(true, 30, seed=1, robot_name=NOMINAL.name)
    res = calibrate(NOMINAL, [s], method=avail[0])
    doc = to_result_document(res, full=True)
    _validate(doc)
    cal = from_result_document(json.loads(json.dumps(doc)))
    assert cal.n_legs == 3
