"""Validation of parcal.robot/1, parcal.poses/1 (kinematics) and parcal.session/1 (calibration)."""

from __future__ import annotations

import copy
import json
import subprocess
import sys
from collections.abc import Callable
from typing import Any

import jsonschema
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from calibration.validation import validate_session_document
from kinematics import se3
from kinematics.examples import section44_robot, thesis_robot, thesis_robot_document
from kinematics.validation import (
    ModelValidationError,
    ValidationError,
    robot_errors,
    validate_poses_document,
    validate_robot_document,
)
from tests.conftest import SHARED
from tests.kinematics.jsonfuzz import json_values, node_paths, replaced

FORMATS = SHARED / "formats"
NAN = float("nan")


def _schema(name: str) -> dict[str, Any]:
    path = FORMATS / name
    if not path.exists():
        pytest.skip(f"{path} not available")
    schema: dict[str, Any] = json.loads(path.read_text())
    return schema


def _errors(doc: Any) -> dict[str, str]:
    return {e.path: e.reason for e in robot_errors(doc)}


# --------------------------------------------------------------- basics
def test_error_strings() -> None:
    e = ValidationError("legs[1].dyads[2].twist", "|w| = 1.03, must be 1")
    assert str(e) == "legs[1].dyads[2].twist: |w| = 1.03, must be 1"
    m = ModelValidationError([e, ValidationError("a", "b"), ValidationError("c", "d")])
    assert str(m) == "legs[1].dyads[2].twist: |w| = 1.03, must be 1 (and 2 more)"
    assert str(ModelValidationError([e])) == str(e)


def test_example_robots_are_valid() -> None:
    for robot in (thesis_robot(), section44_robot()):
        r = validate_robot_document(robot.to_dict())
        assert r.n_joints == 9 and r.name == robot.name
        assert np.array_equal(r.platform_points, robot.platform_points)
    doc = thesis_robot_document()
    jsonschema.validate(doc, _schema("robot.schema.json"))
    assert robot_errors(doc) == []


def test_importing_validation_does_not_import_calibration() -> None:
    code = "import sys, kinematics.validation, kinematics.io; print('calibration' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


# ---------------------------------------------------- one rule at a time
Mut = Callable[[dict[str, Any]], None]


def _set(path: list[Any], value: Any) -> Mut:
    def f(d: dict[str, Any]) -> None:
        x: Any = d
        for k in path[:-1]:
            x = x[k]
        x[path[-1]] = value

    return f


def _scale_twist(i: int, j: int, s: float) -> Mut:
    def f(d: dict[str, Any]) -> None:
        d["legs"][i]["dyads"][j]["twist"] = [s * x for x in d["legs"][i]["dyads"][j]["twist"]]

    return f


def _rot(i: int, j: int, M: np.ndarray) -> Mut:
    def f(d: dict[str, Any]) -> None:
        T = np.array(d["legs"][i]["dyads"][j]["T0"])
        T[:3, :3] = T[:3, :3] @ M
        d["legs"][i]["dyads"][j]["T0"] = T.tolist()

    return f


# (mutation, path, words in the reason, violates the JSON schema too)
CASES: list[tuple[Mut, str, str, bool]] = [
    (_set(["format"], "parcal.robot/2"), "format", "must be 'parcal.robot/1'", True),
    (lambda d: d.pop("format"), "format", "missing", True),
    (_set(["units", "length"], "m"), "units.length", "must be 'mm'", True),
    (lambda d: d.pop("units"), "units", "missing", True),
    (_scale_twist(1, 2, 1.03), "legs[1].dyads[2].twist", "|w| = 1.03, must be 1", False),
    (
        _set(["legs", 0, "dyads", 1, "twist"], [0, 0, 0, 0, 0]),
        "legs[0].dyads[1].twist",
        "has 5",
        True,
    ),
    (
        _set(["legs", 0, "dyads", 1, "twist"], [0, 0, 1, 0, 0, 1]),
        "legs[0].dyads[1].twist",
        "perpendicular",
        False,
    ),
    (
        _set(["legs", 0, "dyads", 1, "twist"], [0, 0, 0.5, 0, 0, 0]),
        "legs[0].dyads[1].twist",
        "|v| = 0.5",
        False,
    ),
    (_set(["legs", 2, "dyads", 0, "T0", 0, 3], NAN), "legs[2].dyads[0].T0[0][3]", "finite", False),
    (
        _set(["legs", 2, "dyads", 0, "T0", 1, 1], "x"),
        "legs[2].dyads[0].T0[1][1]",
        "must be a number",
        True,
    ),
    (
        _set(["legs", 2, "dyads", 0, "T0", 1, 1], True),
        "legs[2].dyads[0].T0[1][1]",
        "must be a number",
        True,
    ),
    (
        _set(["legs", 0, "dyads", 0, "T0", 3], [0, 0, 0.1, 1]),
        "legs[0].dyads[0].T0[3]",
        "last row",
        False,
    ),
    (_set(["legs", 0, "dyads", 0, "T0", 3], [0, 0, 1]), "legs[0].dyads[0].T0[3]", "row of 4", True),
    (_rot(0, 2, np.diag([1.0, 1.0, 1.0 + 1e-6])), "legs[0].dyads[2].T0", "not orthonormal", False),
    (_rot(0, 2, np.diag([1.0, 1.0, -1.0])), "legs[0].dyads[2].T0", "det -1", False),
    (
        _set(["legs", 1, "dyads", 1, "limits"], [1.0, -1.0]),
        "legs[1].dyads[1].limits",
        "lo = 1 > hi = -1",
        False,
    ),
    (_set(["legs", 1, "dyads", 1, "limits"], [1.0]), "legs[1].dyads[1].limits", "has 1", True),
    (
        _set(["legs", 1, "dyads", 1, "actuated"], 1),
        "legs[1].dyads[1].actuated",
        "true or false",
        True,
    ),
    (lambda d: d["legs"][1]["dyads"][1].pop("T0"), "legs[1].dyads[1].T0", "missing", True),
    (_set(["legs", 1, "leg_end"], [1.0, 2.0]), "legs[1].leg_end", "has 2", True),
    (_set(["legs", 1, "dyads"], []), "legs[1].dyads", "empty", True),
    (lambda d: d["legs"].pop(), "legs", "at least 3", True),
    (lambda d: d["platform_points"].pop(), "platform_points", "there are 3 legs", True),
    (
        _set(["platform_points", 2], [187.5, 0.0, 0.0]),
        "platform_points[2]",
        "coincides with platform_points[1]",
        False,
    ),
    (
        _set(["platform_points"], [[0.0, 0, 0], [1.0, 1, 1], [2.0, 2, 2]]),
        "platform_points",
        "one line",
        False,
    ),
    (_set(["T_world_base", 0, 0], -1.0), "T_world_base", "det -1", False),
    (lambda d: d.pop("T_platform_tool"), "T_platform_tool", "missing", True),
    (_set(["leg_end_distances"], [324.7595264191645] * 2), "leg_end_distances", "has 2", False),
    (
        _set(["leg_end_distances"], [-1.0, 324.7595264191645, 324.7595264191645]),
        "leg_end_distances[0]",
        "> 0",
        True,
    ),
    (_set(["legs", 0, "dyads", 1, "actuated"], True), "legs", "7 actuated joints", False),
]


@pytest.mark.parametrize(("mutate", "path", "words", "schema_bad"), CASES)
def test_each_rule(mutate: Mut, path: str, words: str, schema_bad: bool) -> None:
    doc = thesis_robot_document()
    mutate(doc)
    errs = _errors(doc)
    assert path in errs, errs
    assert words in errs[path]
    with pytest.raises(ModelValidationError) as exc:
        validate_robot_document(doc)
    assert any(e.path == path for e in exc.value.errors)
    # Oracle for the structural part: the JSON Schema agrees where it can tell.
    schema = _schema("robot.schema.json")
    schema_errors = list(jsonschema.Draft202012Validator(schema).iter_errors(doc))
    if schema_bad:
        assert schema_errors, "the schema should reject this document too"
    else:
        assert not schema_errors, "a physical rule the schema cannot express"


def test_leg_end_distances_consistency() -> None:
    doc = thesis_robot_document()
    P = np.array(doc["platform_points"])
    d = np.linalg.norm(np.roll(P, -1, axis=0) - P, axis=1)
    doc["leg_end_distances"] = d.tolist()
    robot = validate_robot_document(doc)
    assert np.array_equal(robot.distances, d)
    doc["leg_end_distances"][1] += 1e-7  # > 1e-9 mm off
    errs = _errors(doc)
    assert (
        "leg_end_distances[1]" in errs and "must agree to 1e-09 mm" in errs["leg_end_distances[1]"]
    )


def test_small_but_tolerated_defects() -> None:
    doc = thesis_robot_document()
    doc["legs"][0]["dyads"][0]["twist"][5] *= 1 + 5e-10  # within 1e-9
    _rot(1, 0, se3.exp_so3([0, 0, 1e-3]) @ np.diag([1, 1, 1 + 1e-10]))(doc)
    assert robot_errors(doc) == []


def test_zero_pitch_offset_axis_and_prismatic_twists_are_accepted() -> None:
    doc = thesis_robot_document()
    doc["legs"][0]["dyads"][1]["twist"] = [10.0, -4.0, 0.0, 0.0, 0.0, 1.0]  # v perp w
    assert "legs[0].dyads[1].twist" not in _errors(doc)
    doc["legs"][0]["dyads"][1]["twist"] = [0.0, 0.6, 0.8, 0.0, 0.0, 0.0]  # prismatic
    assert "legs[0].dyads[1].twist" not in _errors(doc)


def test_all_errors_are_collected() -> None:
    doc = thesis_robot_document()
    _scale_twist(1, 2, 1.03)(doc)
    doc["legs"][2]["dyads"][0]["T0"][0][3] = NAN
    doc["units"]["angle"] = "deg"
    doc["platform_points"][0] = [1.0, "y", 0.0]
    with pytest.raises(ModelValidationError) as exc:
        validate_robot_document(doc)
    paths = [e.path for e in exc.value.errors]
    assert set(paths) >= {
        "legs[1].dyads[2].twist",
        "legs[2].dyads[0].T0[0][3]",
        "units.angle",
        "platform_points[0][1]",
    }
    assert str(exc.value).endswith(f"(and {len(paths) - 1} more)")


@pytest.mark.parametrize("doc", [None, [], "robot", 3.0])
def test_not_an_object(doc: Any) -> None:
    errs = _errors(doc)
    assert list(errs) == ["(document)"]


# -------------------------------------------------------------- sessions
def _session_doc(P: int = 4, kind: str = "end-effector", seed: int = 0) -> dict[str, Any]:
    robot = thesis_robot()
    rng = np.random.default_rng(seed)
    q = rng.uniform(-0.5, 0.5, (P, robot.n_joints))
    T = se3.exp(rng.normal(size=(P, 6)) * [50, 50, 50, 0.3, 0.3, 0.3])
    doc: dict[str, Any] = {
        "format": "parcal.session/1",
        "kind": kind,
        "robot": robot.name,
        "units": {"length": "mm", "angle": "rad"},
        "joint_values": robot.nest_q(q),
    }
    if kind == "end-effector":
        doc["T_world_tool"] = T.tolist()
    return doc


def test_valid_session_round_trip() -> None:
    robot = thesis_robot()
    doc = _session_doc()
    jsonschema.validate(doc, _schema("session.schema.json"))
    s = validate_session_document(doc, robot)
    assert s.kind == "end-effector" and s.q.shape == (4, 9)
    assert np.array_equal(s.q, robot.flatten_q(doc["joint_values"]))
    assert s.T_world_tool is not None
    assert np.array_equal(s.T_world_tool, np.array(doc["T_world_tool"]))
    assert s.to_dict(robot) == doc
    doc = _session_doc(kind="self-calibration")
    doc["T_base_platform"] = _session_doc()["T_world_tool"]
    s = validate_session_document(doc, robot)
    assert s.T_world_tool is None and s.T_base_platform is not None


def _bad_T(doc: dict[str, Any]) -> None:
    doc["T_world_tool"][2][0][0] = 2.0


SESSION_CASES: list[tuple[Mut, str, str]] = [
    (_set(["format"], "parcal.robot/1"), "format", "parcal.session/1"),
    (_set(["kind"], "cmm"), "kind", "must be one of"),
    (_set(["robot"], "other-robot"), "robot", "'other-robot'"),
    (
        lambda d: d["joint_values"][1][2].pop(),
        "joint_values[1][2]",
        "has 2 joint values, leg 2 has 3",
    ),
    (lambda d: d["joint_values"][0].pop(), "joint_values[0]", "has 2 legs"),
    (_set(["joint_values", 3, 0, 1], NAN), "joint_values[3][0][1]", "finite"),
    (_set(["joint_values", 3, 0, 1], None), "joint_values[3][0][1]", "must be a number"),
    (_set(["joint_values"], []), "joint_values", "empty"),
    (lambda d: d.pop("T_world_tool"), "T_world_tool", "end-effector session needs"),
    (lambda d: d["T_world_tool"].pop(), "T_world_tool", "has 3 poses, joint_values has 4"),
    (_bad_T, "T_world_tool[2]", "not orthonormal"),
    (_set(["T_world_tool", 1, 3, 3], 2.0), "T_world_tool[1][3]", "last row"),
    (_set(["units", "angle"], "deg"), "units.angle", "'rad'"),
]


@pytest.mark.parametrize(("mutate", "path", "words"), SESSION_CASES)
def test_bad_sessions(mutate: Mut, path: str, words: str) -> None:
    doc = _session_doc()
    mutate(doc)
    with pytest.raises(ModelValidationError) as exc:
        validate_session_document(doc, thesis_robot())
    errs = {e.path: e.reason for e in exc.value.errors}
    assert path in errs, errs
    assert words in errs[path]


def test_measured_pose_tolerance_is_1e_6() -> None:
    doc = _session_doc()
    T = np.array(doc["T_world_tool"][0])
    T[:3, :3] = np.round(T[:3, :3], 7)  # a CMM export with 7 decimals
    doc["T_world_tool"][0] = T.tolist()
    validate_session_document(doc, thesis_robot())


# ----------------------------------------------------------------- poses
def test_poses_document() -> None:
    T = se3.exp(np.random.default_rng(1).normal(size=(3, 6)))
    out = validate_poses_document({"format": "parcal.poses/1", "T_base_platform": T.tolist()})
    assert np.array_equal(out, T)
    with pytest.raises(ModelValidationError, match=r"^T_base_platform: missing"):
        validate_poses_document({"format": "parcal.poses/1"})
    bad = copy.deepcopy(T)
    bad[1, 0, 0] = NAN
    with pytest.raises(ModelValidationError, match=r"T_base_platform\[1\]\[0\]\[0\]: nan"):
        validate_poses_document({"format": "parcal.poses/1", "T_base_platform": bad.tolist()})
    with pytest.raises(ModelValidationError, match=r"^format: "):
        validate_poses_document({"format": "parcal.fk/1", "T_base_platform": T.tolist()})
    with pytest.raises(ModelValidationError, match="at least one pose"):
        validate_poses_document({"format": "parcal.poses/1", "T_base_platform": []})


@settings(max_examples=40, deadline=None)
@given(
    st.integers(0, 2),
    st.integers(0, 2),
    st.integers(0, 2),
    st.integers(0, 2),
    st.floats(-12, -3),
)
def test_rotation_defect_threshold(i: int, j: int, r: int, c: int, log_eps: float) -> None:
    """A rotation entry off by eps is refused iff the defect exceeds 1e-9 (SE(3) check)."""
    doc = thesis_robot_document()
    T = np.array(doc["legs"][i]["dyads"][j]["T0"])
    T[r, c] += 10.0**log_eps
    doc["legs"][i]["dyads"][j]["T0"] = T.tolist()
    R = T[:3, :3]
    defect = max(np.abs(R.T @ R - np.eye(3)).max(), abs(np.linalg.det(R) - 1.0))
    path = f"legs[{i}].dyads[{j}].T0"
    if defect > 1.01e-9:
        assert path in _errors(doc)
    elif defect < 0.99e-9:
        assert path not in _errors(doc)


_json_values = json_values(5)
_ALL_PATHS = node_paths(thesis_robot_document())


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(_ALL_PATHS), _json_values)
def test_fuzzed_robot_documents_never_crash(path: tuple[Any, ...], value: Any) -> None:
    """Any node replaced by any JSON value: a Robot or a ModelValidationError, nothing else."""
    doc = replaced(thesis_robot_document(), path, value)
    try:
        robot = validate_robot_document(doc)
    except ModelValidationError as exc:
        assert exc.errors and all(e.path and e.reason for e in exc.errors)
    else:
        assert robot.n_legs == 3


_SESSION_PATHS = node_paths(_session_doc(P=2))


@settings(max_examples=200, deadline=None)
@given(st.sampled_from(_SESSION_PATHS), _json_values)
def test_fuzzed_session_documents_never_crash(path: tuple[Any, ...], value: Any) -> None:
    doc = replaced(_session_doc(P=2), path, value)
    try:
        validate_session_document(doc, thesis_robot())
    except ModelValidationError as exc:
        assert exc.errors
