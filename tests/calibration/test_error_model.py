"""Error model (section 5.2): layout, apply / identified_errors, analytic Jacobians."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pytransform3d import transformations as pt

from calibration.error_model import (
    ModelErrors,
    ParameterLayout,
    apply,
    identified_errors,
    joint_jacobian,
    leg_end_jacobian,
    tool_poses,
)
from kinematics import se3
from kinematics.examples import thesis_errors, thesis_robot
from kinematics.robot import Leg

ROBOT = thesis_robot()
HOME_Q = ROBOT.flatten_q(thesis_errors()["home"]["joint_values"])


def _poses(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return HOME_Q + 0.2 * rng.standard_normal((n, ROBOT.n_joints))


def _full_layout() -> ParameterLayout:
    return ParameterLayout.for_robot(
        ROBOT, distances=True, platform_points=True, world_base=True, platform_tool=True
    )


def test_layout_counts_and_names() -> None:
    L = ParameterLayout.for_robot(ROBOT)
    assert L.n_params == 63  # eq. 5.10: 9 dyads x 6 + 3 legs x 3
    assert ParameterLayout.for_robot(ROBOT, distances=True).n_params == 66
    ee = ParameterLayout.for_robot(
        ROBOT, dyads=False, leg_ends=False, world_base=True, platform_tool=True
    )
    assert ee.n_params == 12
    assert L.names[L.dyad_slice(0, 1)][3] == "legs[0].dyads[1].dt[3]"
    assert L.names[L.leg_end_slice(2)] == ("legs[2].dp[0]", "legs[2].dp[1]", "legs[2].dp[2]")
    full = _full_layout()
    assert full.n_params == 63 + 3 + 9 + 12
    assert len(set(full.names)) == full.n_params
    assert full.names[full.world_base_slice()][0] == "T_world_base.dt[0]"
    assert full.names[full.platform_tool_slice()][5] == "T_platform_tool.dt[5]"
    assert full.index("leg_end_distances[1]") == 64
    # the groups tile the vector without gaps
    stops = sorted((s.start, s.stop) for s in full.groups.values())
    assert stops[0][0] == 0 and stops[-1][1] == full.n_params
    assert all(a[1] == b[0] for a, b in itertools.pairwise(stops))


def test_layout_fixed_and_bad_input() -> None:
    L = ParameterLayout.for_robot(ROBOT, fixed=["legs[0].dp[0]", "legs[1].dyads[2].dt[5]"])
    assert L.n_active == 61
    assert not L.active[L.index("legs[0].dp[0]")]
    with pytest.raises(ValueError, match="unknown parameter"):
        L.with_fixed(["legs[9].dp[0]"])
    with pytest.raises(KeyError, match="world_base"):
        L.world_base_slice()
    with pytest.raises(ValueError, match="63 parameters"):
        apply(ROBOT, np.zeros(10), L)
    with pytest.raises(ValueError, match="NaN"):
        apply(ROBOT, np.full(63, np.nan), L)
    with pytest.raises(ValueError, match="n_joints"):
        leg_end_jacobian(ROBOT, np.zeros((2, 4)))
    with pytest.raises(IndexError):
        L.dyad_slice(0, 3)


def test_apply_matches_definition() -> None:
    """T0 <- exp(dt) T0 checked with pytransform3d's exponential as the oracle."""
    L = _full_layout()
    rng = np.random.default_rng(1)
    dx = 0.01 * rng.standard_normal(L.n_params)
    r = apply(ROBOT, dx, L)
    dt = dx[L.dyad_slice(1, 2)]
    oracle = (
        pt.transform_from_exponential_coordinates(np.r_[dt[3:], dt[:3]]) @ ROBOT.legs[1].dyads[2].T0
    )
    np.testing.assert_allclose(r.legs[1].dyads[2].T0, oracle, atol=1e-12)
    np.testing.assert_allclose(r.legs[2].leg_end, ROBOT.legs[2].leg_end + dx[L.leg_end_slice(2)])
    expected_d = np.asarray(ROBOT.distances) + dx[L.distances_slice()]
    np.testing.assert_allclose(np.asarray(r.distances), expected_d)
    np.testing.assert_allclose(
        r.platform_points[0], ROBOT.platform_points[0] + dx[L.platform_point_slice(0)]
    )
    dwb = dx[L.world_base_slice()]
    np.testing.assert_allclose(
        r.T_world_base,
        pt.transform_from_exponential_coordinates(np.r_[dwb[3:], dwb[:3]]) @ ROBOT.T_world_base,
        atol=1e-12,
    )
    # twists, actuation stay nominal; the input robot is unchanged
    for lc, ln in zip(r.legs, ROBOT.legs, strict=True):
        for dc, dn in zip(lc.dyads, ln.dyads, strict=True):
            np.testing.assert_array_equal(dc.twist, dn.twist)
            assert dc.actuated == dn.actuated
    assert ROBOT.legs[1].dyads[2].T0[0, 3] == 260.0


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), scale=st.floats(1e-6, 0.5))
def test_apply_identified_errors_round_trip(seed: int, scale: float) -> None:
    L = _full_layout()
    dx = scale * np.random.default_rng(seed).uniform(-1, 1, L.n_params)
    e = identified_errors(apply(ROBOT, dx, L), ROBOT)
    np.testing.assert_allclose(L.pack(e), dx, atol=1e-10)
    np.testing.assert_allclose(L.pack(L.unpack(dx)), dx, atol=0)
    back = ModelErrors.from_dict(e.to_dict())
    np.testing.assert_allclose(L.pack(back), dx, atol=1e-10)


def test_identified_errors_zero_on_same_robot_and_mismatch() -> None:
    e = identified_errors(ROBOT, ROBOT)
    assert np.abs(_full_layout().pack(e)).max() < 1e-12
    short = Leg(dyads=ROBOT.legs[2].dyads[:2], leg_end=ROBOT.legs[2].leg_end)
    other = ROBOT.replace(legs=(*ROBOT.legs[:2], short))
    with pytest.raises(ValueError, match="leg sizes"):
        identified_errors(other, ROBOT)


@pytest.mark.parametrize("seed", [0, 1])
def test_leg_end_jacobian_vs_finite_differences(seed: int) -> None:
    L = _full_layout()
    q = _poses(4, seed)
    base = apply(ROBOT, 0.01 * np.random.default_rng(seed).standard_normal(L.n_params), L)
    p, J = leg_end_jacobian(base, q, L)
    np.testing.assert_allclose(p, base.leg_end_positions(q), atol=1e-12)
    assert J.shape == (4, 3, 3, L.n_params)
    eps = 1e-6
    Jfd = np.empty_like(J)
    for k in range(L.n_params):
        d = L.zeros()
        d[k] = eps
        plus = apply(base, d, L).leg_end_positions(q)
        d[k] = -eps
        minus = apply(base, d, L).leg_end_positions(q)
        Jfd[..., k] = (plus - minus) / (2 * eps)
    np.testing.assert_allclose(J, Jfd, atol=1e-6)
    # leg i's end depends only on leg i's dyads and leg end
    assert np.all(J[:, 0, :, L.dyad_slice(1, 0)] == 0)
    assert np.all(J[..., L.world_base_slice()] == 0)


def test_leg_end_jacobian_single_pose_shape() -> None:
    p, J = leg_end_jacobian(ROBOT, HOME_Q)
    assert p.shape == (3, 3) and J.shape == (3, 3, 63)
    np.testing.assert_allclose(p[:, 2], 650.0, atol=1e-9)


def test_joint_jacobian_vs_finite_differences() -> None:
    q = _poses(5, 3)
    _, Jq = joint_jacobian(ROBOT, q)
    eps = 1e-6
    for k in range(ROBOT.n_joints):
        d = np.zeros(ROBOT.n_joints)
        d[k] = eps
        fd = (ROBOT.leg_end_positions(q + d) - ROBOT.leg_end_positions(q - d)) / (2 * eps)
        np.testing.assert_allclose(Jq[..., k], fd, atol=1e-6)


def test_joint_jacobian_equals_kinematics_leg_end_jacobian() -> None:
    """The calibration copy computes what kinematics.fk does, and also propagates NaN."""
    from kinematics import fk

    q = _poses(7, 11)
    p, Jq = joint_jacobian(ROBOT, q)
    p2, Jq2 = fk.leg_end_jacobian(ROBOT, q)
    np.testing.assert_allclose(p, p2, atol=1e-9)
    np.testing.assert_allclose(Jq, Jq2, atol=1e-9)
    bad = q.copy()
    bad[2, 4] = np.nan
    pb, Jb = joint_jacobian(ROBOT, bad)
    assert np.isnan(pb[2]).any() and np.all(np.isfinite(pb[[0, 1, 3]]))
    np.testing.assert_allclose(Jb[3], Jq[3])


def test_tool_poses() -> None:
    T = se3.make_transform(se3.rot_z(0.3), [1.0, 2.0, 600.0])
    E = tool_poses(ROBOT, np.stack([T, T]))
    np.testing.assert_allclose(E[1], ROBOT.T_world_base @ T @ ROBOT.T_platform_tool)


def test_table_6_3_calibrated_tool_frame() -> None:
    """Table 6.3: the calibrated T_{A,E} is exp(hat((2,2,2,0.03,0.03,0.03))) @ T_{A,E}."""
    L = ParameterLayout.for_robot(ROBOT, dyads=False, leg_ends=False, platform_tool=True)
    T = apply(ROBOT, np.array([2.0, 2.0, 2.0, 0.03, 0.03, 0.03]), L).T_platform_tool
    # printed digits of the thesis (signs restored, shared/reference-robot/README.md)
    np.testing.assert_allclose(T[:3, 3], [8.08728, -3.90732, 201.82], atol=5e-5)
    np.testing.assert_allclose(np.diag(T)[:3], 0.9991, atol=5e-5)
    np.testing.assert_allclose([T[1, 0], T[2, 1], T[0, 2]], 0.0304364, atol=5e-8)
    np.testing.assert_allclose([T[0, 1], T[1, 2], T[2, 0]], -0.0295366, atol=5e-8)
