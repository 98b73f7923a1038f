"""Simulation (section 6.1): true robot, pose sampling, noise, sessions."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from calibration.error_model import joint_jacobian
from calibration.session import Session
from calibration.simulation import (
    Noise,
    NoiseModel,
    PoseRanges,
    TrueErrors,
    cmm_noise,
    default_home,
    make_true_robot,
    random_true_errors,
    sample_poses,
    simulate_session,
    solve_legs,
    thesis_true_errors,
    truth_document,
)
from kinematics import se3
from kinematics.examples import thesis_errors, thesis_robot
from kinematics.robot import Robot, with_T0

NOMINAL = thesis_robot()
TRUE = make_true_robot(NOMINAL, thesis_true_errors())


def _distances(p: np.ndarray) -> np.ndarray:
    return np.linalg.norm(np.roll(p, -1, axis=-2) - p, axis=-1)


def test_true_robot_follows_the_conventions() -> None:
    """dt left-multiplied, dq folded into T0, ds renormalised, dp added (thesis_errors.json)."""
    e = thesis_true_errors()
    i, j = 1, 2
    d_nom = NOMINAL.legs[i].dyads[j]
    d_true = TRUE.legs[i].dyads[j]
    s_true = d_nom.twist + e.ds[i][j]
    s_true[3:] /= np.linalg.norm(s_true[3:])
    np.testing.assert_allclose(d_true.twist, s_true, atol=1e-15)
    assert abs(np.linalg.norm(d_true.twist[3:]) - 1.0) < 1e-15
    # the true joint transform at reading q is the erroneous dyad at q + dq
    q = 0.7
    want = se3.exp(e.dt[i][j]) @ d_nom.T0 @ se3.exp(s_true * (q + e.dq[i][j]))
    np.testing.assert_allclose(d_true.T0 @ se3.exp(d_true.twist * q), want, atol=1e-12)
    np.testing.assert_allclose(TRUE.legs[0].leg_end, NOMINAL.legs[0].leg_end + 2.0)
    np.testing.assert_allclose(TRUE.platform_points, NOMINAL.platform_points + 2.0)
    np.testing.assert_allclose(
        TRUE.T_platform_tool, se3.exp(e.dt_platform_tool) @ NOMINAL.T_platform_tool
    )
    # equal platform shift: true leg-end distances stay nominal (README)
    np.testing.assert_allclose(TRUE.distances, NOMINAL.distances, atol=1e-12)
    assert TRUE.leg_end_distances is None
    # zero errors give the nominal geometry back
    same = make_true_robot(NOMINAL, TrueErrors.zeros(NOMINAL))
    q9 = np.linspace(-0.5, 0.5, 9)
    np.testing.assert_allclose(same.leg_end_positions(q9), NOMINAL.leg_end_positions(q9))


def test_true_errors_bad_shapes() -> None:
    e = thesis_true_errors()
    e.dq = e.dq[:2]
    with pytest.raises(ValueError, match=r"errors\.dq: 2 legs"):
        make_true_robot(NOMINAL, e)
    e = thesis_true_errors()
    e.dt_world_base = np.zeros(5)
    with pytest.raises(ValueError, match=r"errors\.dt_world_base: shape"):
        make_true_robot(NOMINAL, e)


def test_random_errors_seeded_and_bounded() -> None:
    a = random_true_errors(NOMINAL, seed=5, scale=0.5)
    b = random_true_errors(NOMINAL, seed=5, scale=0.5)
    c = random_true_errors(NOMINAL, seed=6, scale=0.5)
    np.testing.assert_array_equal(a.dt[0], b.dt[0])
    assert not np.allclose(a.dt[0], c.dt[0])
    assert np.abs(np.concatenate(a.dt)[:, :3]).max() <= 1.0
    assert np.abs(np.concatenate(a.dt)[:, 3:]).max() <= 0.01
    # dq only on actuated joints; twists stay unit
    for i, leg in enumerate(NOMINAL.legs):
        for j, d in enumerate(leg.dyads):
            if not d.actuated:
                assert a.dq[i][j] == 0.0
            w = d.twist[3:] + a.ds[i][j][3:]
            assert abs(np.linalg.norm(w) - 1.0) < 1e-12
            assert np.degrees(np.arccos(np.clip(w @ d.twist[3:], -1, 1))) <= np.degrees(0.01) + 1e-9
    np.testing.assert_allclose(a.dp_platform, np.tile(a.dp_platform[0], (3, 1)))
    with pytest.raises(ValueError, match="scale"):
        random_true_errors(NOMINAL, seed=1, scale=-1.0)


def test_home_is_consistent() -> None:
    T, q = default_home(TRUE)
    np.testing.assert_allclose(T, np.array(thesis_errors()["home"]["T_base_platform"]))
    p = TRUE.leg_end_positions(q)
    np.testing.assert_allclose(p, se3.transform_points(T, TRUE.platform_points), atol=1e-9)
    # nominal home joints of thesis_errors.json are reproduced on the nominal robot
    _, qn = default_home(NOMINAL)
    np.testing.assert_allclose(
        qn, NOMINAL.flatten_q(thesis_errors()["home"]["joint_values"]), atol=1e-9
    )


def test_sample_poses_reproducible_and_closed() -> None:
    T1, q1 = sample_poses(TRUE, 40, seed=11)
    T2, q2 = sample_poses(TRUE, 40, seed=11)
    T3, _ = sample_poses(TRUE, 40, seed=12)
    np.testing.assert_array_equal(T1, T2)
    np.testing.assert_array_equal(q1, q2)
    assert not np.allclose(T1, T3)
    # closed loops: leg ends are the platform points; distances equal the true ones
    p = TRUE.leg_end_positions(q1)
    np.testing.assert_allclose(
        p, se3.transform_points(T1[:, None], TRUE.platform_points), atol=1e-9
    )
    np.testing.assert_allclose(
        _distances(p), np.broadcast_to(TRUE.platform_distances, (40, 3)), atol=1e-9
    )
    # poses are spread (not all at home) and rigid transforms
    assert np.ptp(T1[:, :3, 3], axis=0).min() > 30.0
    assert all(se3.check_transform(T) is None for T in T1)


def test_sample_poses_rejects_bad_requests() -> None:
    with pytest.raises(ValueError, match="poses"):
        sample_poses(TRUE, 0, seed=1)
    with pytest.raises(ValueError, match="well conditioned"):
        sample_poses(TRUE, 5, seed=1, max_cond=1.0, max_rounds=2)


def test_solve_legs_marks_unreachable_as_nan() -> None:
    T = np.stack([se3.make_transform(p=[0, 0, 650.0]), se3.make_transform(p=[0, 0, 5000.0])])
    q0 = NOMINAL.flatten_q(thesis_errors()["home"]["joint_values"])
    q, ok = solve_legs(NOMINAL, T, q0)
    assert ok.tolist() == [True, False]
    assert np.all(np.isnan(q[1])) and np.all(np.isfinite(q[0]))


def test_noise_parse_and_statistics() -> None:
    assert Noise.parse("uniform:0.002") == Noise("uniform", 0.002)
    assert Noise.parse("gaussian:0.5") == Noise("gauss", 0.5)
    assert Noise.parse("none").kind == "none"
    for bad in ("uniform", "laplace:1", "uniform:x", "gauss:-1"):
        with pytest.raises(ValueError, match="noise"):
            Noise.parse(bad)
    rng = np.random.default_rng(0)
    u = Noise("uniform", 0.002).sample(rng, (200000,))
    assert np.abs(u).max() <= 0.002
    assert abs(u.std() - 0.002 / np.sqrt(3)) < 2e-5
    g = Noise("gauss", 0.3).sample(rng, (200000,))
    assert abs(g.std() - 0.3) < 3e-3 and abs(g.mean()) < 3e-3


def test_cmm_noise_eq_6_1() -> None:
    rng = np.random.default_rng(2)
    T = np.broadcast_to(se3.make_transform(se3.rot_x(0.4), [10.0, 20.0, 600.0]), (5000, 4, 4))
    Ta = cmm_noise(T, rng, Noise("uniform", 1.0), Noise("uniform", 0.001))
    t = se3.log(Ta @ se3.inv(T))  # the injected t of eq. 6.1
    assert np.abs(t[:, :3]).max() <= 1.0 + 1e-9 and np.abs(t[:, 3:]).max() <= 0.001 + 1e-12
    assert np.abs(t[:, :3]).max() > 0.95
    assert all(se3.check_transform(x) is None for x in Ta[:10])


def test_simulated_session_self_calibration() -> None:
    noise = NoiseModel(passive=Noise("uniform", 0.002))
    s = simulate_session(TRUE, 30, seed=4, noise=noise, robot_name=NOMINAL.name)
    assert isinstance(s, Session) and s.kind == "self-calibration" and s.n_poses == 30
    assert s.T_world_tool is None and s.T_base_platform is None
    d = s.q - s.meta["q_true"]
    assert np.all(d[:, TRUE.actuated_mask] == 0.0)
    assert 0.0015 < np.abs(d[:, TRUE.passive_mask]).max() <= 0.002
    # same seed -> same data; the poses do not depend on the noise
    s2 = simulate_session(TRUE, 30, seed=4)
    np.testing.assert_array_equal(s2.meta["T_base_platform_true"], s.meta["T_base_platform_true"])
    np.testing.assert_array_equal(s2.q, s.meta["q_true"])
    # noise-free readings reproduce the closed loops on the true robot
    p = TRUE.leg_end_positions(s2.q)
    np.testing.assert_allclose(_distances(p), np.broadcast_to(TRUE.distances, (30, 3)), atol=1e-9)
    # ... but not on the nominal robot (the errors are visible)
    assert np.abs(_distances(NOMINAL.leg_end_positions(s2.q)) - NOMINAL.distances).mean() > 1.0
    # the document round-trips
    doc = s.to_dict(NOMINAL)
    assert doc["format"] == "parcal.session/1" and doc["robot"] == NOMINAL.name
    back = Session.from_dict(doc, NOMINAL)
    np.testing.assert_array_equal(back.q, s.q)


def test_simulated_session_end_effector() -> None:
    noise = NoiseModel(cmm_position=Noise("uniform", 1.0), cmm_orientation=Noise("uniform", 0.001))
    s = simulate_session(
        TRUE, 20, seed=8, kind="end-effector", noise=noise, known_platform_poses=True
    )
    assert s.T_world_tool is not None and s.T_base_platform is not None
    T = s.meta["T_base_platform_true"]
    exact = TRUE.T_world_base @ T @ TRUE.T_platform_tool
    t = se3.log(s.T_world_tool @ se3.inv(exact))
    assert np.abs(t[:, :3]).max() <= 1.0 and np.abs(t[:, 3:]).max() <= 0.001
    np.testing.assert_array_equal(s.T_base_platform, T)
    with pytest.raises(ValueError, match="kind"):
        simulate_session(TRUE, 3, seed=1, kind="bogus")  # type: ignore[arg-type]


def test_joint_jacobian_conditioning_detects_singular_leg() -> None:
    from calibration.simulation import conditioning

    _, q = default_home(NOMINAL)
    assert conditioning(NOMINAL, q[None])[0] < 30
    q_straight = q.copy()
    q_straight[2::3] = 0.0  # elbows straight: every leg Jacobian is singular
    assert conditioning(NOMINAL, q_straight[None])[0] > 1e6
    _, Jq = joint_jacobian(NOMINAL, q_straight)
    assert np.linalg.matrix_rank(Jq[0][:, :3], tol=1e-6) == 2


def test_truth_document() -> None:
    doc = truth_document(NOMINAL, TRUE, thesis_true_errors())
    assert doc["format"] == "parcal.truth/1"
    assert doc["true_robot"]["format"] == "parcal.robot/1"
    assert TrueErrors.from_dict(doc["errors"]).dq[0][0] == 0.02


def _scaled(robot: Robot, s: float) -> Robot:
    """The thesis robot shrunk by ``s``: its home (z = 650 mm) is out of reach."""
    T0s = []
    for leg in robot.legs:
        T = leg.T0s.copy()
        T[:, :3, 3] *= s
        T0s.append(T)
    r = with_T0(robot, T0s)
    legs = tuple(replace(leg, leg_end=leg.leg_end * s) for leg in r.legs)
    return r.replace(legs=legs, platform_points=robot.platform_points * s)


def test_generic_home_and_poses_for_another_robot() -> None:
    small = _scaled(NOMINAL, 0.5)
    T, q = default_home(small)
    assert se3.check_transform(T) is None
    np.testing.assert_allclose(
        small.leg_end_positions(q), se3.transform_points(T, small.platform_points), atol=1e-9
    )
    Ts, qs = sample_poses(small, 10, seed=0, ranges=PoseRanges((20, 20, 10), (0.1, 0.1, 0.1)))
    np.testing.assert_allclose(
        small.leg_end_positions(qs),
        se3.transform_points(Ts[:, None], small.platform_points),
        atol=1e-9,
    )


def test_actuated_noise() -> None:
    noise = NoiseModel(actuated=Noise("gauss", 0.001))
    s = simulate_session(TRUE, 50, seed=9, noise=noise)
    d = s.q - s.meta["q_true"]
    assert np.all(d[:, TRUE.passive_mask] == 0.0)
    assert 0.0005 < d[:, TRUE.actuated_mask].std() < 0.0015


def test_solved_joints_are_an_ik_branch_of_kinematics_ik() -> None:
    """Independent oracle: the Newton solution is one of kinematics.ik's branches."""
    ik = pytest.importorskip("kinematics.ik")
    T, q = sample_poses(TRUE, 8, seed=31)
    res = ik.inverse(TRUE, T)
    wrap = lambda a: (a + np.pi) % (2 * np.pi) - np.pi  # noqa: E731
    for k in range(len(T)):
        branches = res.q[k][res.valid[k]]
        assert len(branches) >= 1
        gap = np.abs(wrap(branches - q[k])).max(axis=1).min()
        assert gap < 1e-6


def test_thesis_case_is_the_nominal_robot_and_the_table_errors() -> None:
    from calibration.simulation import make_true_robot, thesis_case, thesis_true_errors
    from kinematics.examples import thesis_robot

    nominal, true = thesis_case()
    assert nominal.to_dict() == thesis_robot().to_dict()
    assert true.to_dict() == make_true_robot(thesis_robot(), thesis_true_errors()).to_dict()
    assert true.to_dict() != nominal.to_dict()
