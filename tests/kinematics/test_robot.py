"""The dyad robot model: leg chains against a per-dyad scipy.linalg.expm loop (eqs. 4.1, 4.7),
the thesis robot's home pose, joint-vector layout and the parcal.robot/1 round trip."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.linalg import expm

from kinematics import se3
from kinematics.examples import thesis_errors, thesis_robot, thesis_robot_document
from kinematics.robot import Robot, stack_T0, with_T0

ROBOT = thesis_robot()
HOME = thesis_errors()["home"]
Q_HOME = ROBOT.flatten_q(HOME["joint_values"])


def _chain_oracle(robot: Robot, i: int, q_leg: np.ndarray) -> list[np.ndarray]:
    """T_B_ij = prod_k T0_k expm(hat(s_k) q_k), one dyad at a time (eqs. 4.1, 4.7)."""
    T = np.eye(4)
    out = []
    for d, qk in zip(robot.legs[i].dyads, q_leg, strict=True):
        T = T @ d.T0 @ expm(se3.hat(d.twist) * qk)
        out.append(T)
    return out


def test_leg_chain_matches_per_dyad_expm_loop() -> None:
    rng = np.random.default_rng(0)
    q = rng.uniform(-np.pi, np.pi, (20, ROBOT.n_joints))
    for i in range(ROBOT.n_legs):
        chain = ROBOT.leg_chain(i, q[:, ROBOT.leg_slice(i)])
        assert chain.shape == (20, 3, 4, 4)
        for k in range(20):
            ref = _chain_oracle(ROBOT, i, q[k, ROBOT.leg_slice(i)])
            np.testing.assert_allclose(chain[k], np.stack(ref), atol=1e-9)
            p_ref = (ref[-1] @ np.append(ROBOT.legs[i].leg_end, 1.0))[:3]  # eq. 4.8
            np.testing.assert_allclose(ROBOT.leg_end_positions(q[k])[i], p_ref, atol=1e-9)


def test_leg_chain_with_non_unit_and_prismatic_twists() -> None:
    rng = np.random.default_rng(1)
    doc = thesis_robot_document()
    doc["legs"][0]["dyads"][1]["twist"] = [0.0, 0.0, 0.0, 0.01, 0.02, 0.998]  # calibrated-like
    doc["legs"][0]["dyads"][2]["twist"] = [0.6, 0.0, 0.8, 0.0, 0.0, 0.0]  # prismatic
    doc["legs"][0]["dyads"][0]["twist"] = [3.0, -2.0, 1.0, 0.0, 0.6, 0.8]  # screw with offset
    robot = Robot.from_dict(doc)
    q = rng.uniform(-2, 2, (5, 3))
    chain = robot.leg_chain(0, q)
    for k in range(5):
        np.testing.assert_allclose(chain[k], np.stack(_chain_oracle(robot, 0, q[k])), atol=1e-9)
    assert robot.revolute_mask.tolist()[:3] == [True, True, False]


def test_leg_chain_batched_leading_axes() -> None:
    rng = np.random.default_rng(2)
    q = rng.uniform(-1, 1, (2, 3, ROBOT.n_joints))
    p = ROBOT.leg_end_positions(q)
    assert p.shape == (2, 3, 3, 3)
    np.testing.assert_allclose(p.reshape(-1, 3, 3), ROBOT.leg_end_positions(q.reshape(-1, 9)))
    assert ROBOT.leg_chain(1, q[..., ROBOT.leg_slice(1)]).shape == (2, 3, 3, 4, 4)


def test_home_pose_puts_leg_ends_on_the_platform_points() -> None:
    T = np.array(HOME["T_base_platform"])
    p = ROBOT.leg_end_positions(Q_HOME)
    np.testing.assert_allclose(p, se3.transform_points(T, ROBOT.platform_points), atol=1e-9)
    d = np.linalg.norm(p - np.roll(p, -1, axis=0), axis=1)
    np.testing.assert_allclose(d, ROBOT.distances, atol=1e-9)
    np.testing.assert_allclose(ROBOT.distances, 187.5 * np.sqrt(3.0), atol=1e-9)


def test_layout_masks_and_slices() -> None:
    assert ROBOT.n_legs == 3 and ROBOT.n_joints == 9 and ROBOT.leg_sizes == (3, 3, 3)
    assert [ROBOT.leg_slice(i) for i in range(3)] == [slice(0, 3), slice(3, 6), slice(6, 9)]
    assert ROBOT.actuated_mask.tolist() == [True, False, True] * 3
    np.testing.assert_array_equal(ROBOT.passive_mask, np.logical_not(ROBOT.actuated_mask))
    assert ROBOT.limits.shape == (9, 2)


def test_flatten_and_nest_round_trip() -> None:
    nested_one = HOME["joint_values"]
    flat = ROBOT.flatten_q(nested_one)
    assert flat.shape == (9,)
    assert ROBOT.nest_q(flat) == nested_one
    rng = np.random.default_rng(3)
    q = rng.normal(size=(4, 9))
    nested = ROBOT.nest_q(q)
    assert len(nested) == 4 and len(nested[0]) == 3 and len(nested[0][0]) == 3
    np.testing.assert_array_equal(ROBOT.flatten_q(nested), q)
    assert ROBOT.flatten_q([]).shape == (0, 9)


def test_to_dict_from_dict_round_trip_is_exact() -> None:
    doc = ROBOT.to_dict()
    again = Robot.from_dict(json.loads(json.dumps(doc)))
    assert again.to_dict() == doc
    assert doc == thesis_robot_document()  # the package data survives the model unchanged
    for a, b in zip(ROBOT.legs, again.legs, strict=True):
        for da, db in zip(a.dyads, b.dyads, strict=True):
            assert np.array_equal(da.T0, db.T0) and np.array_equal(da.twist, db.twist)
            assert da.actuated == db.actuated and da.limits == db.limits
        assert np.array_equal(a.leg_end, b.leg_end) and a.name == b.name
    assert np.array_equal(ROBOT.platform_points, again.platform_points)
    assert np.array_equal(ROBOT.T_world_base, again.T_world_base)
    assert np.array_equal(ROBOT.T_platform_tool, again.T_platform_tool)


def test_round_trip_keeps_identified_distances_and_limits() -> None:
    doc = thesis_robot_document()
    doc["leg_end_distances"] = [324.1, 325.2, 323.9]
    doc["legs"][1]["dyads"][0]["limits"] = [-1.5, 1.5]
    robot = Robot.from_dict(doc)
    np.testing.assert_array_equal(robot.distances, [324.1, 325.2, 323.9])
    assert robot.legs[1].dyads[0].limits == (-1.5, 1.5)
    assert robot.limits[3].tolist() == [-1.5, 1.5] and np.isinf(robot.limits[0]).all()
    assert Robot.from_dict(robot.to_dict()).to_dict() == robot.to_dict()


def test_with_T0_replaces_frames_and_keeps_the_rest() -> None:
    T0s = stack_T0(ROBOT)
    moved = [t.copy() for t in T0s]
    moved[2][1][:3, 3] += [1.0, 2.0, 3.0]
    robot = with_T0(ROBOT, moved)
    np.testing.assert_array_equal(robot.legs[2].dyads[1].T0, moved[2][1])
    np.testing.assert_array_equal(ROBOT.legs[2].dyads[1].T0, T0s[2][1])  # original untouched
    p0, p1 = ROBOT.leg_end_positions(Q_HOME), robot.leg_end_positions(Q_HOME)
    np.testing.assert_array_equal(p0[:2], p1[:2])
    assert np.abs(p0[2] - p1[2]).max() > 0.5


@pytest.mark.parametrize("leg", [0, 1, 2])
def test_thesis_geometry_of_each_leg(leg: int) -> None:
    """README of the reference robot: base frames at radius 350, height 45; at q = 0 a leg
    points straight up (45 + 215 + 260 + 305 mm)."""
    th = np.deg2rad([120.0, 0.0, 240.0][leg])
    T = ROBOT.leg_chain(leg, np.zeros(3))
    np.testing.assert_allclose(T[0, :3, 3], [350 * np.cos(th), 350 * np.sin(th), 45.0], atol=1e-9)
    p = ROBOT.leg_end_positions(np.zeros(9))[leg]
    np.testing.assert_allclose(p, [350 * np.cos(th), 350 * np.sin(th), 45 + 215 + 260 + 305])
