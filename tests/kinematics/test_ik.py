"""Inverse kinematics: FK(IK(T)) round trips, branches, fallbacks, bad input."""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from kinematics import fk, ik, se3
from kinematics.examples import thesis_errors, thesis_robot, thesis_robot_with_frame_errors
from kinematics.paden_kahan import wrap
from kinematics.robot import Dyad, Leg, Robot

TOL_MM = 1e-9


@cache
def nominal() -> Robot:
    return thesis_robot()


@cache
def calibrated() -> Robot:
    """Thesis robot with the Table 6.1 frame errors: T0_true = expm(hat(dt)) @ T0."""
    return thesis_robot_with_frame_errors()


@cache
def prismatic() -> Robot:
    """Three R-R-P-S legs (yaw, tilt, slider; section 3 lists prismatic leg modules)."""
    legs = []
    pts = []
    for k, th in enumerate(np.deg2rad([90.0, -30.0, 210.0])):
        base = se3.make_transform(se3.rot_z(th), [300 * np.cos(th), 300 * np.sin(th), 0.0])
        tilt = se3.make_transform(
            np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]]), [0.0, 0.0, 100.0]
        )
        slide = se3.make_transform(None, [200.0, 0.0, 0.0])
        dyads = (
            Dyad(base, np.array([0, 0, 0, 0, 0, 1.0]), True, (-np.pi, np.pi)),
            Dyad(tilt, np.array([0, 0, 0, 0, 0, 1.0]), False, (-np.pi, np.pi)),
            Dyad(slide, np.array([1.0, 0, 0, 0, 0, 0]), True, (-150.0, 250.0)),
        )
        legs.append(Leg(dyads=dyads, leg_end=np.zeros(3), name=f"leg{k + 1}"))
        pts.append([150 * np.cos(th), 150 * np.sin(th), 0.0])
    return Robot(legs=tuple(legs), platform_points=np.array(pts), name="rrp-s")


def home_T() -> np.ndarray:
    return np.array(thesis_errors()["home"]["T_base_platform"])


def home_q() -> np.ndarray:
    return nominal().flatten_q(thesis_errors()["home"]["joint_values"])


def reachable(
    robot: Robot, q0: np.ndarray, n: int, seed: int, spread: float = 0.1
) -> tuple[np.ndarray, np.ndarray]:
    """Poses from random actuated joints near q0 (numerical FK): (T, q) of the converged."""
    rng = np.random.default_rng(seed)
    act = robot.actuated_mask.astype(bool)
    qa = q0[act] + rng.uniform(-spread, spread, size=(n, int(act.sum())))
    res = fk.forward(robot, qa, q_passive0=q0[~act])
    ok = res.converged
    assert ok.sum() >= n // 2
    return res.T_base_platform[ok], res.q[ok]


def targets(robot: Robot, T: np.ndarray) -> np.ndarray:
    """Leg-end targets T p''_i, shape (P, N, 3)."""
    return np.einsum("pij,nj->pni", T[:, :3, :3], robot.platform_points) + T[:, None, :3, 3]


def assert_branches_exact(robot: Robot, T: np.ndarray, res: ik.IKResult) -> None:
    """Every valid branch puts every leg end on target; FK of it gives T back."""
    P, S = res.valid.shape
    assert res.q.shape == (P, S, robot.n_joints)
    assert np.isfinite(res.q[res.valid]).all()
    assert np.isnan(res.q[~res.valid]).all()
    qv = res.q[res.valid]
    tg = np.broadcast_to(targets(robot, T)[:, None], (P, S, robot.n_legs, 3))[res.valid]
    assert np.abs(robot.leg_end_positions(qv) - tg).max() < TOL_MM
    Tfk = fk.forward_sensor(robot, qv).T_base_platform
    Tref = np.broadcast_to(T[:, None], (P, S, 4, 4))[res.valid]
    assert np.abs(Tfk[:, :3, 3] - Tref[:, :3, 3]).max() < TOL_MM
    assert np.abs(Tfk[:, :3, :3] - Tref[:, :3, :3]).max() < 1e-11
    rev = robot.revolute_mask
    assert (qv[:, rev] > -np.pi - 1e-12).all() and (qv[:, rev] <= np.pi).all()


def contains(res_q: np.ndarray, valid: np.ndarray, q: np.ndarray, atol: float = 1e-7) -> np.ndarray:
    """Per pose: is joint vector q (P, n) among the valid branches (P, S, n)?"""
    d = np.abs(wrap(res_q - q[:, None, :])).max(axis=2)
    return ((d < atol) & valid).any(axis=1)


# ------------------------------------------------------------ closed form


def test_thesis_legs_use_closed_form() -> None:
    for i in range(3):
        method, reason = ik.leg_method(nominal(), i)
        assert method == "closed-form", reason


def test_home_pose_all_64_branches_and_home_joints_among_them() -> None:
    res = ik.inverse(nominal(), home_T())
    assert res.q.shape == (1, 64, 9)
    assert res.leg_branches == (4, 4, 4)
    assert res.methods == ("closed-form",) * 3
    assert res.n_solutions.tolist() == [64]
    assert contains(res.q, res.valid, home_q()[None], atol=1e-12).all()
    assert_branches_exact(nominal(), home_T()[None], res)
    # the 64 branches are distinct joint vectors
    q = res.q[0]
    d = np.abs(wrap(q[:, None] - q[None])).max(axis=2)
    assert (d + np.eye(64) * 10 > 1e-6).all()


def test_fk_of_ik_random_reachable_poses() -> None:
    T, q = reachable(nominal(), home_q(), 300, seed=11)
    res = ik.inverse(nominal(), T)
    assert res.valid.any(axis=1).all()
    assert_branches_exact(nominal(), T, res)
    assert contains(res.q, res.valid, q).all()


def test_fk_of_ik_random_platform_poses() -> None:
    rng = np.random.default_rng(5)
    P = 500
    T = np.tile(home_T(), (P, 1, 1))
    T[:, :3, :3] = Rotation.from_rotvec(rng.uniform(-0.3, 0.3, (P, 3))).as_matrix()
    T[:, :3, 3] += rng.uniform(-80, 80, (P, 3))
    res = ik.inverse(nominal(), T)
    assert (res.n_solutions == 64).mean() > 0.9
    assert_branches_exact(nominal(), T, res)


def test_leg_ik_matches_oracle_per_leg_and_single_target() -> None:
    rob = nominal()
    qh = home_q()
    for i in range(3):
        p = rob.leg_end_position(i, qh[rob.leg_slice(i)])
        q, valid = ik.leg_ik(rob, i, p)
        assert q.shape == (4, 3) and valid.all()
        assert np.abs(rob.leg_end_position(i, q) - p).max() < TOL_MM
        assert (np.abs(wrap(q - qh[rob.leg_slice(i)])).max(axis=1) < 1e-12).any()


def test_unreachable_poses_are_invalid_nan() -> None:
    T = np.tile(home_T(), (3, 1, 1))
    T[0, 2, 3] = 3000.0  # far above: no leg reaches
    T[1, 0, 3] = 700.0  # sideways: some legs reach, not all
    res = ik.inverse(nominal(), T)
    assert res.n_solutions.tolist()[:2] == [0, 0]
    assert np.isnan(res.q[:2]).all()
    assert res.n_solutions[2] == 64
    q, valid = ik.leg_ik(nominal(), 0, [0.0, 0.0, 5000.0])
    assert not valid.any() and np.isnan(q).all()


def test_workspace_boundary_single_elbow_branch() -> None:
    rob = nominal()
    # stretched leg (q3 = 0): the elbow branches coincide -> 2 of 4 slots
    p = rob.leg_end_position(0, np.array([0.3, 0.2, 0.0]))
    q, valid = ik.leg_ik(rob, 0, p)
    assert valid.sum() == 2
    assert np.abs(rob.leg_end_position(0, q[valid]) - p).max() < TOL_MM


def test_near_singular_targets_stay_exact() -> None:
    # targets a hair off the yaw axis and just inside the stretched boundary:
    # every branch still reproduces its target to 1e-9 mm; just outside: invalid
    rob = nominal()
    r = rob.leg_chain(0, np.zeros(3))[1, :3, 3]
    offs = np.array([1e-1, 1e-3, 1e-5, 1e-7, 1e-9, 1e-12])
    near_axis = r + np.array([0.0, 0.0, 400.0]) + offs[:, None] * np.array([1.0, 0.3, 0.0])
    q, valid = ik.leg_ik(rob, 0, near_axis)
    assert (valid.sum(axis=1) == 4).all()
    p = rob.leg_end_position(0, np.array([0.3, 0.2, 0.0]))  # stretched (q3 = 0)
    d = (p - r) / np.linalg.norm(p - r)
    inner = p - np.array([1e-9, 1e-6, 1e-3])[:, None] * d
    outer = p + np.array([1e-8, 1e-6, 1e-3])[:, None] * d
    qi, vi = ik.leg_ik(rob, 0, inner)
    assert (vi.sum(axis=1) == 4).all()
    for qq, vv, tg in ((q, valid, near_axis), (qi, vi, inner)):
        got = rob.leg_end_position(0, qq[vv])
        want = np.broadcast_to(tg[:, None], (*vv.shape, 3))[vv]
        assert np.abs(got - want).max() < TOL_MM
    assert not ik.leg_ik(rob, 0, outer).valid.any()


def test_joint_limits_remove_branches_thesis_count_8() -> None:
    rob = nominal()
    legs = tuple(
        Leg(
            dyads=(
                Dyad(l.dyads[0].T0, l.dyads[0].twist, True, (-np.pi / 2, np.pi / 2)),
                *l.dyads[1:],
            ),
            leg_end=l.leg_end,
            name=l.name,
        )
        for l in rob.legs
    )
    lim = rob.replace(legs=legs)
    res = ik.inverse(lim, home_T())
    # yaw limited to the front half: 2 elbow branches per leg, 2^3 = 8 (section 4.3.2)
    assert res.n_solutions.tolist() == [8]
    assert contains(res.q, res.valid, home_q()[None]).all()
    assert (np.abs(res.q[res.valid][:, [0, 3, 6]]) <= np.pi / 2).all()


def test_limits_shift_by_two_pi_into_range() -> None:
    rob = nominal()
    leg = rob.legs[0]
    d3 = leg.dyads[2]
    legs = (
        Leg(
            dyads=(*leg.dyads[:2], Dyad(d3.T0, d3.twist, True, (0.0, 2 * np.pi))),
            leg_end=leg.leg_end,
        ),
        *rob.legs[1:],
    )
    lim = rob.replace(legs=legs)
    p = rob.leg_end_position(0, home_q()[:3])
    q, valid = ik.leg_ik(lim, 0, p)
    assert valid.sum() == 4
    assert (q[:, 2] >= 0).all() and (q[:, 2] <= 2 * np.pi).all()
    assert np.abs(lim.leg_end_position(0, q) - p).max() < TOL_MM


# ------------------------------------------------------------ numerical


def test_calibrated_legs_fall_back_to_numerical() -> None:
    for i in range(3):
        method, reason = ik.leg_method(calibrated(), i)
        assert method == "numerical"
        assert "do not intersect" in reason
    with pytest.raises(ValueError, match=r"^method: leg 0 has no closed form"):
        ik.leg_ik(calibrated(), 0, [0.0, 300.0, 600.0], method="closed-form")


def test_calibrated_robot_fk_of_ik_finds_all_branches() -> None:
    rob = calibrated()
    T, q = reachable(rob, home_q(), 12, seed=3, spread=0.08)
    res = ik.inverse(rob, T)
    assert res.methods == ("numerical",) * 3
    assert_branches_exact(rob, T, res)
    assert contains(res.q, res.valid, q).all()
    # small frame errors do not change the number of branches of the nominal robot
    nom = ik.inverse(nominal(), T)
    assert (res.n_solutions == nom.n_solutions).all()


def test_numerical_agrees_with_closed_form_on_nominal() -> None:
    rob = nominal()
    T, _ = reachable(rob, home_q(), 10, seed=8)
    cf = ik.inverse(rob, T)
    nu = ik.inverse(rob, T, method="numerical")
    assert nu.methods == ("numerical",) * 3
    assert_branches_exact(rob, T, nu)
    assert (cf.n_solutions == nu.n_solutions).all()
    for p in range(T.shape[0]):
        found = contains(
            np.broadcast_to(nu.q[p], (int(cf.valid[p].sum()), 64, 9)),
            np.broadcast_to(nu.valid[p], (int(cf.valid[p].sum()), 64)),
            cf.q[p][cf.valid[p]],
        )
        assert found.all()


def test_prismatic_robot_numerical_branches() -> None:
    rob = prismatic()
    method, reason = ik.leg_method(rob, 0)
    assert method == "numerical" and "prismatic" in reason
    T0 = se3.make_transform(None, [0.0, 0.0, 320.0])
    r0 = ik.inverse(rob, T0)
    # slider length must stay positive: one direction, two (yaw, tilt) twins per leg
    assert r0.n_solutions.tolist() == [8]
    assert_branches_exact(rob, T0[None], r0)
    q0 = r0.q[0][r0.valid[0]][0]
    T, q = reachable(rob, q0, 20, seed=4, spread=0.1)
    res = ik.inverse(rob, T)
    assert_branches_exact(rob, T, res)
    assert contains(res.q, res.valid, q).all()
    sl = res.q[res.valid][:, [2, 5, 8]]
    assert (sl >= -150).all() and (sl <= 250).all()


def test_numerical_unreachable_is_invalid() -> None:
    q, valid = ik.leg_ik(calibrated(), 1, np.array([[0.0, 0.0, 5000.0], [350.0, 0.0, 600.0]]))
    assert not valid[0].any() and np.isnan(q[0]).all()
    assert valid[1].any()


# ------------------------------------------------------------ bad input


@pytest.mark.parametrize(
    ("T", "match"),
    [
        (np.eye(3), r"^T_base_platform: shape"),
        (np.zeros((2, 4, 3)), r"^T_base_platform: shape"),
        (np.diag([2.0, 1.0, 1.0, 1.0]), r"^T_base_platform\[0\]: rotation is not in SO\(3\)"),
        (np.diag([-1.0, -1.0, -1.0, 1.0]), r"^T_base_platform\[0\]: rotation"),
        (np.full((4, 4), np.nan), r"^T_base_platform\[0\]: contains NaN"),
        (np.array([[1.0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1]]), "last row"),
        ("abc", r"^T_base_platform: not a numeric array"),
    ],
)
def test_inverse_bad_pose_raises(T: object, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        ik.inverse(nominal(), T)  # type: ignore[arg-type]


def test_leg_ik_bad_inputs_name_argument() -> None:
    rob = nominal()
    with pytest.raises(ValueError, match=r"^p_target: shape"):
        ik.leg_ik(rob, 0, np.zeros((5, 2)))
    with pytest.raises(ValueError, match=r"^p_target: contains NaN"):
        ik.leg_ik(rob, 0, [np.nan, 0, 0])
    with pytest.raises(ValueError, match=r"^i: leg index"):
        ik.leg_ik(rob, 3, [0.0, 0, 0])
    with pytest.raises(ValueError, match=r"^robot: expected a Robot"):
        ik.inverse("robot", np.eye(4))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"^method:"):
        ik.leg_ik(rob, 0, [0.0, 0, 0], method="magic")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"^q_start: shape"):
        ik.leg_ik(calibrated(), 0, [0.0, 300, 600], q_start=np.zeros((2, 4)))


def test_empty_batch() -> None:
    for rob in (nominal(), calibrated()):
        res = ik.inverse(rob, np.zeros((0, 4, 4)))
        assert res.q.shape == (0, 64, 9) and res.valid.shape == (0, 64)


def test_numerical_chunks_match_single_call() -> None:
    # more targets than one numerical chunk: same answers as pose-by-pose calls
    rob = calibrated()
    T, _ = reachable(rob, home_q(), 4, seed=21, spread=0.05)
    p = targets(rob, T)[:, 0]
    many = np.repeat(p, 1100, axis=0)[:4100]
    q, valid = ik.leg_ik(rob, 0, many, n_starts=4, max_iter=60)
    q1, v1 = ik.leg_ik(rob, 0, many[[0, 1100, 2200, 3300, 4099]], n_starts=4, max_iter=60)
    assert (valid[[0, 1100, 2200, 3300, 4099]] == v1).all()
    both = v1
    assert np.allclose(q[[0, 1100, 2200, 3300, 4099]][both], q1[both], atol=1e-9)


def test_target_on_yaw_axis_is_solved_with_q1_zero() -> None:
    # leg end straight above the shoulder: q1 is arbitrary (reported 0), gamma = 0
    rob = nominal()
    cl_r = rob.leg_chain(0, np.zeros(3))[1, :3, 3]  # shoulder point (axes 1-2 intersection)
    p = cl_r + np.array([0.0, 0.0, 400.0])
    q, valid = ik.leg_ik(rob, 0, p)
    assert valid.sum() == 2  # the two elbow branches, no yaw twin
    assert np.allclose(q[valid][:, 0], 0.0)
    assert np.abs(rob.leg_end_position(0, q[valid]) - p).max() < TOL_MM


def test_mixed_leg_sizes_assemble() -> None:
    # leg 2 gets an extra (redundant) wrist joint: 3 + 3 + 4 joints, numerical on leg 2
    rob = nominal()
    leg = rob.legs[2]
    extra = Dyad(se3.make_transform(None, [100.0, 0.0, 0.0]), np.array([0, 0, 0, 0, 1.0, 0]), True)
    end = leg.leg_end - np.array([100.0, 0.0, 0.0])
    legs = (*rob.legs[:2], Leg(dyads=(*leg.dyads, extra), leg_end=end, name="leg3"))
    mixed = rob.replace(legs=legs)
    assert mixed.leg_sizes == (3, 3, 4)
    assert ik.leg_method(mixed, 2)[0] == "numerical"
    T = home_T()[None]
    res = ik.inverse(mixed, T)
    assert res.q.shape == (1, 64, 10)
    assert res.valid.any()
    assert_branches_exact(mixed, T, res)
    # leg 0/1 slices of every valid branch are closed-form branches of those legs
    for k in (0, 1):
        sl = mixed.leg_slice(k)
        lq = res.leg_q[k][0]
        d = np.abs(wrap(res.q[0][res.valid[0]][:, None, sl] - lq[None])).max(axis=2)
        assert (np.nanmin(d, axis=1) == 0).all()
