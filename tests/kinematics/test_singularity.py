"""Tests of the singularity analysis (kinematics/singularity.py, issue 8 goal 5)."""

from __future__ import annotations

import numpy as np
import pytest

from kinematics import fk, se3
from kinematics import singularity as sg
from kinematics.examples import section44_robot, thesis_errors, thesis_robot
from tests.kinematics.oracles import closed_configuration

ROBOT = thesis_robot()
Q_HOME = ROBOT.flatten_q(thesis_errors()["home"]["joint_values"])
ACT = ROBOT.actuated_mask


def _closed(T: np.ndarray) -> np.ndarray:
    """Joints putting every leg end on T p''_i (leg-wise least squares from home)."""
    return closed_configuration(ROBOT, T, Q_HOME)


def test_platform_jacobian_matches_forward_kinematics_differences() -> None:
    """Oracle: central differences of kinematics.fk.forward in the actuated joints."""
    T = se3.make_transform(se3.rot_x(0.1) @ se3.rot_z(0.2), [20.0, -15.0, 620.0])
    q = _closed(T)
    pj = sg.platform_jacobian(ROBOT, q)
    h = 1e-6
    Jfd = np.zeros((6, 6))
    c = ROBOT.leg_end_positions(q).mean(axis=0)
    for k in range(6):
        qa = q[ACT].copy()
        qa[k] += h
        Tp = fk.forward(ROBOT, qa[None], q[~ACT][None]).T_base_platform[0]
        qa[k] -= 2 * h
        Tm = fk.forward(ROBOT, qa[None], q[~ACT][None]).T_base_platform[0]
        xi = se3.log(Tp @ se3.inv(Tm)) / (2 * h)  # spatial twist at B's origin
        Jfd[:3, k] = xi[:3] + np.cross(xi[3:], c)
        Jfd[3:, k] = xi[3:]
    np.testing.assert_allclose(pj.J[0], Jfd, atol=1e-6 * np.abs(Jfd).max())
    L = pj.length
    S = np.diag([1, 1, 1, L, L, L])
    assert pj.condition[0] == pytest.approx(np.linalg.cond(S @ Jfd), rel=1e-6)
    assert 0 < pj.index[0] <= 1


def test_known_singular_configuration_is_flagged() -> None:
    """Platform level with the shoulders (z = 260 mm): dp_i/dq_i2 normal to the platform,
    the closure matrix A is singular (the configuration test_fk reports as singular)."""
    q_sing = _closed(se3.make_transform(np.eye(3), [0.0, 0.0, 260.0]))
    flag, pj = sg.flag_poses(ROBOT, np.stack([Q_HOME, q_sing]))
    assert list(flag) == [False, True]
    assert np.isinf(pj.condition[1]) or pj.condition[1] > 1e6
    assert pj.closure_condition[1] > 1e10
    assert pj.condition[0] < 10  # the home pose is well conditioned
    # approaching the singularity the condition grows without bound
    conds = [
        sg.platform_jacobian(ROBOT, _closed(se3.make_transform(np.eye(3), [0, 0, z]))).condition[0]
        for z in (400.0, 300.0, 270.0)
    ]
    assert conds[0] < conds[1] < conds[2]


def test_condition_map_and_png() -> None:
    xs = np.linspace(-150, 150, 7)
    m = sg.condition_map(ROBOT, 650.0, xs, xs, q_ref=Q_HOME)
    assert m.condition.shape == (7, 7)
    centre = m.condition[3, 3]
    assert centre == pytest.approx(sg.platform_jacobian(ROBOT, Q_HOME).condition[0], rel=1e-6)
    s = m.summary()
    assert s["reachable"] > 0.5 and s["condition_min"] <= centre
    png = sg.render_png([m, sg.condition_map(ROBOT, 450.0, xs, xs, q_ref=Q_HOME)], title="t")
    assert png.startswith(b"\x89PNG\r\n\x1a\n") and len(png) > 1000
    far = sg.condition_map(ROBOT, 5000.0, xs[:2], xs[:2], q_ref=Q_HOME)
    assert np.all(np.isnan(far.condition))  # outside the workspace


def test_section44_robot_has_a_condition() -> None:
    rob = section44_robot()
    q = np.zeros((1, rob.n_joints))
    pj = sg.platform_jacobian(rob, q)
    assert pj.condition.shape == (1,)


def test_bad_input() -> None:
    with pytest.raises(ValueError, match="q: shape"):
        sg.platform_jacobian(ROBOT, np.zeros((2, 4)))
    with pytest.raises(ValueError, match="NaN"):
        sg.platform_jacobian(ROBOT, np.full(9, np.nan))
    with pytest.raises(ValueError, match="max_condition"):
        sg.flag_poses(ROBOT, Q_HOME, max_condition=0.5)
    with pytest.raises(ValueError, match="R_base_platform"):
        sg.condition_map(ROBOT, 600.0, [0.0], [0.0], R_base_platform=np.ones((3, 3)))
    with pytest.raises(ValueError, match="maps"):
        sg.render_png([])


def test_leg_singularity_leg_end_on_the_yaw_axis() -> None:
    """Platform at x = 162.5 mm: leg 2's sphere centre (x = 162.5 + 187.5 = 350 mm) lies on
    its yaw axis, so the yaw actuator cannot move the platform (an inverse singularity)."""
    q = _closed(se3.make_transform(np.eye(3), [162.5, 0.0, 650.0]))
    flag, pj = sg.flag_poses(ROBOT, q)
    assert flag[0] and pj.condition[0] > 1e3
    assert pj.leg_condition[0] > 1e3 and pj.closure_condition[0] < 1e3
    away = sg.platform_jacobian(ROBOT, _closed(se3.make_transform(np.eye(3), [100, 0, 650.0])))
    assert away.leg_condition[0] < 50
