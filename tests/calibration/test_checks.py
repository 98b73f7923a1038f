"""Shared input checks of the calibration methods (calibration.checks)."""

from __future__ import annotations

import numpy as np
import pytest

from calibration import checks
from calibration.api import CalibrationError, calibrate
from calibration.session import Session
from kinematics.examples import thesis_robot

ROBOT = thesis_robot()


def _sessions(n: int = 4) -> list[Session]:
    rng = np.random.default_rng(3)
    return [Session("self-calibration", rng.uniform(-0.1, 0.1, (n, ROBOT.n_joints)))]


def test_joint_values_concatenates_in_order() -> None:
    a, b = _sessions(4)[0], _sessions(3)[0]
    q = checks.joint_values(ROBOT, [a, b])
    assert q.shape == (7, ROBOT.n_joints)
    np.testing.assert_array_equal(q[:4], a.q)
    np.testing.assert_array_equal(q[4:], b.q)


def test_joint_values_empty() -> None:
    with pytest.raises(CalibrationError) as ei:
        checks.joint_values(ROBOT, [], name="options.validation")
    assert ei.value.field == "options.validation" and "at least one" in ei.value.reason


@pytest.mark.parametrize(
    ("style", "detail", "field", "reason"),
    [
        ("pose-in-field", False, "sessions[1].joint_values[2]", "contains NaN or inf"),
        ("pose-in-message", False, "sessions[1].joint_values", "pose 2 contains NaN or inf"),
        (
            "pose-in-message",
            True,
            "sessions[1].joint_values",
            "pose 2 contains NaN or inf (2 such poses)",
        ),
    ],
)
def test_non_finite_pose_reported_per_style(
    style: checks.JointStyle, detail: bool, field: str, reason: str
) -> None:
    q = _sessions()[0].q.copy()
    q[2, 5] = np.nan
    q[3, 0] = np.inf
    with pytest.raises(CalibrationError) as ei:
        checks.joint_values(
            ROBOT, [_sessions()[0], Session("self-calibration", q)], style=style, detail=detail
        )
    assert ei.value.field == field and ei.value.reason == reason


def test_wrong_shape_messages() -> None:
    short = Session("self-calibration", np.zeros((4, 8)))
    with pytest.raises(CalibrationError) as ei:
        checks.joint_values(ROBOT, [short], style="pose-in-field")
    assert ei.value.reason == f"8 joint values per pose, robot {ROBOT.name!r} has 9"
    with pytest.raises(CalibrationError) as ei:
        checks.joint_values(
            ROBOT, [Session("self-calibration", np.zeros(9))], style="pose-in-field"
        )
    assert ei.value.reason == "must be (poses, joints), got shape (9,)"
    with pytest.raises(CalibrationError) as ei:
        checks.joint_values(ROBOT, [short])
    assert ei.value.reason == "shape (4, 8), must be (poses, 9)"
    with pytest.raises(CalibrationError) as ei:
        checks.joint_values(ROBOT, [short], detail=True)
    assert ei.value.field == "sessions[0].joint_values"
    assert ei.value.reason.endswith("(3 legs, 9 joints)")


def test_option_checks() -> None:
    defaults = {"a": 1, "b": 0.5}
    assert checks.merge_options({"b": 2.0}, defaults) == {"a": 1, "b": 2.0}
    with pytest.raises(CalibrationError) as ei:
        checks.merge_options({"zz": 1, "c": 2}, defaults)
    assert ei.value.field == "options.c" and "known: a, b" in ei.value.reason
    for bad in (0, -1, True, 1.5, "3"):
        with pytest.raises(CalibrationError, match="positive integer"):
            checks.positive_int({"k": bad}, "k")
    checks.positive_int({"k": 3}, "k")
    for bad in (0.0, -1.0, np.inf, np.nan, True, "1"):
        with pytest.raises(CalibrationError, match="positive number") as ei:
            checks.positive_number({"k": bad}, "k")
        assert ei.value.field == "options.k"
    checks.non_negative_number({"k": 0.0}, "k")
    with pytest.raises(CalibrationError, match="non-negative number"):
        checks.non_negative_number({"k": -1e-9}, "k")


def test_validation_sessions_and_metrics_layout() -> None:
    s = _sessions()[0]
    assert checks.validation_sessions(None) is None
    assert checks.validation_sessions(s) == [s]
    assert checks.validation_sessions((s, s)) == [s, s]
    m = checks.before_after(({"x": 2.0}, {"x": 1.0}))
    assert m == {"calibration": {"before": {"x": 2.0}, "after": {"x": 1.0}}, "validation": {}}
    m = checks.before_after(({"x": 2.0}, {"x": 1.0}), ({"x": 3.0}, {"x": 0.5}))
    assert m["validation"] == {"before": {"x": 3.0}, "after": {"x": 0.5}}


def test_methods_share_the_checks() -> None:
    """Each method reports bad readings through the shared checks, in its own style."""
    q = _sessions(20)[0].q.copy()
    q[5, 1] = np.nan
    fields = {}
    for method in ("linear-distance", "nonlinear"):
        with pytest.raises(CalibrationError) as ei:
            calibrate(ROBOT, [Session("self-calibration", q)], method)
        fields[method] = ei.value.field
    assert fields == {
        "linear-distance": "sessions[0].joint_values[5]",
        "nonlinear": "sessions[0].joint_values",
    }
    # the decorated entry points keep their names and docstrings
    from calibration.nonlinear import calibrate_nonlinear

    assert getattr(calibrate_nonlinear, "__name__", "") == "calibrate_nonlinear"
    assert "section 5.3" in (calibrate_nonlinear.__doc__ or "")
