"""kinematics.io: exact JSON round trips and the fk/ik/poses document builders."""

from __future__ import annotations

import json
from importlib import resources
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from kinematics import se3
from kinematics.examples import section44_robot, thesis_robot
from kinematics.io import (
    FK_FORMAT,
    IK_FORMAT,
    dumps,
    fk_document,
    ik_document,
    load_robot,
    parse_json,
    poses_document,
    robot_from_json,
    robot_to_json,
)
from kinematics.robot import with_T0
from kinematics.validation import ModelValidationError, validate_poses_document


def _floats(x: Any) -> list[str]:
    """Every float of a JSON value, as its exact hex form, in document order."""
    if isinstance(x, float):
        return [x.hex()]
    if isinstance(x, dict):
        return [f for k in sorted(x) for f in [k, *_floats(x[k])]]
    if isinstance(x, list):
        return [f for v in x for f in _floats(v)]
    return [repr(x)]


def test_thesis_robot_json_round_trip_bit_for_bit() -> None:
    text = resources.files("kinematics").joinpath("data", "thesis_robot.json").read_text()
    robot = robot_from_json(text)
    out = robot_to_json(robot)
    assert _floats(json.loads(out)) == _floats(json.loads(text))
    # and again, from our own output
    assert robot_to_json(robot_from_json(out)) == out


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_perturbed_robot_round_trip(seed: int) -> None:
    # Calibrated robots carry arbitrary floats: T0 <- exp(dt) T0 (eq. 5.2).
    rng = np.random.default_rng(seed)
    base = thesis_robot()
    T0s = [
        se3.exp(rng.normal(size=(len(leg.dyads), 6)) * [1, 1, 1, 0.01, 0.01, 0.01]) @ leg.T0s
        for leg in base.legs
    ]
    robot = with_T0(base, T0s)
    text = robot_to_json(robot)
    back = robot_from_json(text)
    for la, lb in zip(robot.legs, back.legs, strict=True):
        for da, db in zip(la.dyads, lb.dyads, strict=True):
            assert np.array_equal(da.T0, db.T0)
    assert robot_to_json(back) == text


def test_load_robot_accepts_dict_and_text() -> None:
    doc = section44_robot().to_dict()
    assert load_robot(doc).name == load_robot(json.dumps(doc)).name == "thesis-4.4-workspace"


def test_bad_json_is_a_validation_error() -> None:
    with pytest.raises(ModelValidationError, match=r"^\(document\): not valid JSON: .* line 1"):
        robot_from_json('{"format": ')
    with pytest.raises(ModelValidationError, match=r"legs\[0\]\.dyads\[0\]\.T0\[0\]\[0\]: nan"):
        doc = thesis_robot().to_dict()
        text = json.dumps(doc).replace("-0.5", "NaN", 1)  # Python's json reads NaN
        robot_from_json(text)
    assert parse_json("[1, 2.5]") == [1, 2.5]


def test_dumps_refuses_nan() -> None:
    with pytest.raises(ValueError):
        dumps({"x": float("nan")})


def test_poses_document_round_trip() -> None:
    T = se3.exp(np.random.default_rng(0).normal(size=(5, 6)))
    doc = poses_document(T)
    assert doc["format"] == "parcal.poses/1"
    assert np.array_equal(validate_poses_document(json.loads(dumps(doc))), T)
    with pytest.raises(ValueError, match="T_base_platform"):
        poses_document(np.full((1, 4, 4), np.nan))


def test_fk_document_writes_null_for_unsolved() -> None:
    robot = thesis_robot()
    T = se3.exp(np.random.default_rng(2).normal(size=(2, 6)))
    T[1] = np.nan
    q = np.arange(18, dtype=float).reshape(2, 9)
    q[1, robot.passive_mask] = np.nan
    doc = fk_document(
        robot, T, q, [True, False], status=["converged", "singular"], residual=[1e-12, np.nan]
    )
    text = dumps(doc)  # no NaN reaches the text
    back = json.loads(text)
    assert back["format"] == FK_FORMAT
    assert back["converged"] == [True, False]
    assert back["T_base_platform"][1] is None
    assert np.array_equal(np.array(back["T_base_platform"][0]), T[0])
    assert back["joint_values"][0] == robot.nest_q(q[0])
    assert back["joint_values"][1] == [[9.0, None, 11.0], [12.0, None, 14.0], [15.0, None, 17.0]]
    assert back["status"] == ["converged", "singular"] and back["residual_mm"] == [1e-12, None]


def test_ik_document_lists_valid_branches() -> None:
    robot = thesis_robot()
    q = np.arange(2 * 3 * 9, dtype=float).reshape(2, 3, 9)
    valid = np.array([[True, False, True], [False, False, False]])
    doc = ik_document(robot, q, valid)
    assert doc["format"] == IK_FORMAT
    assert doc["solutions"][0] == [robot.nest_q(q[0, 0]), robot.nest_q(q[0, 2])]
    assert doc["solutions"][1] == []
    assert json.loads(dumps(doc)) == doc
