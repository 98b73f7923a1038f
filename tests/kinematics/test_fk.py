"""Forward kinematics: analytic Jacobians vs finite differences, reference configurations
built independently with scipy's least_squares on the leg chains, the thesis's frame
construction (eq. 4.25) and scipy's Kabsch as oracles for the rigid fit."""

from __future__ import annotations

from dataclasses import replace
from functools import cache

import numpy as np
import pytest
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from kinematics import fk, se3
from kinematics.examples import thesis_errors, thesis_robot
from kinematics.robot import Dyad, Leg, Robot
from tests.kinematics.oracles import closed_configuration, leg_end_solution

ROBOT = thesis_robot()
Q_HOME = ROBOT.flatten_q(thesis_errors()["home"]["joint_values"])
T_HOME = np.array(thesis_errors()["home"]["T_base_platform"])
ACT = ROBOT.actuated_mask
PAS = ROBOT.passive_mask


def _pair_distances(robot: Robot, q: np.ndarray) -> np.ndarray:
    pairs, _ = fk.constraint_pairs(robot)
    p = robot.leg_end_positions(q)
    return np.linalg.norm(p[..., pairs[:, 0], :] - p[..., pairs[:, 1], :], axis=-1)


def _solve_elbows(robot: Robot, q: np.ndarray, free: np.ndarray) -> np.ndarray | None:
    """Oracle: adjust the joints ``free`` of q (scipy least_squares on robot.leg_end_positions)
    until all leg-end distances equal their targets; independent of kinematics.fk's solver.
    None if the sampled joints admit no closure nearby."""
    _, a = fk.constraint_pairs(robot)

    def res(x: np.ndarray) -> np.ndarray:
        qq = q.copy()
        qq[free] = x
        return _pair_distances(robot, qq) - a

    sol = least_squares(res, q[free], method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15)
    if np.abs(res(sol.x)).max() > 1e-11 or np.abs(sol.x - q[free]).max() > 0.5:
        return None
    out = q.copy()
    out[free] = sol.x
    return out


@cache
def reference_configs(n: int = 12, seed: int = 7) -> np.ndarray:
    """Consistent thesis-robot configurations near home: passive and yaw joints sampled,
    the elbows solved so that the platform closes."""
    rng = np.random.default_rng(seed)
    elbows = np.array([2, 5, 8])
    out: list[np.ndarray] = []
    while len(out) < n:
        q = Q_HOME.copy()
        q[[0, 3, 6]] += rng.uniform(-0.1, 0.1, 3)  # yaw joints
        q[PAS] += rng.uniform(-0.1, 0.1, 3)  # passive shoulders
        sol = _solve_elbows(ROBOT, q, elbows)
        if sol is not None:
            out.append(sol)
    return np.array(out)


def _close_angles(a: np.ndarray, b: np.ndarray, tol: float) -> bool:
    return bool(np.all(np.abs(np.angle(np.exp(1j * (a - b)))) < tol))


# ------------------------------------------------------------ Jacobians


def test_leg_end_jacobian_matches_central_differences() -> None:
    rng = np.random.default_rng(0)
    q = Q_HOME + rng.uniform(-0.5, 0.5, (5, ROBOT.n_joints))
    p, dp = fk.leg_end_jacobian(ROBOT, q)
    np.testing.assert_allclose(p, ROBOT.leg_end_positions(q), atol=1e-10)
    h = 1e-6
    for k in range(ROBOT.n_joints):
        e = np.zeros(ROBOT.n_joints)
        e[k] = h
        fd = (ROBOT.leg_end_positions(q + e) - ROBOT.leg_end_positions(q - e)) / (2 * h)
        np.testing.assert_allclose(dp[..., k], fd, atol=1e-6, rtol=1e-7)


def test_passive_jacobian_matches_central_differences() -> None:
    rng = np.random.default_rng(1)
    q = Q_HOME + rng.uniform(-0.3, 0.3, (6, ROBOT.n_joints))
    r, J = fk.passive_jacobian(ROBOT, q)
    _, a = fk.constraint_pairs(ROBOT)
    np.testing.assert_allclose(r, _pair_distances(ROBOT, q) - a, atol=1e-10)
    assert J.shape == (6, 3, 3)
    h = 1e-6
    for c, k in enumerate(np.flatnonzero(PAS)):
        e = np.zeros(ROBOT.n_joints)
        e[k] = h
        fd = (_pair_distances(ROBOT, q + e) - _pair_distances(ROBOT, q - e)) / (2 * h)
        np.testing.assert_allclose(J[..., c], fd, atol=1e-6, rtol=1e-7)
    # One passive joint per leg: pair (i, j) does not depend on the third leg's joint.
    assert np.all(J[:, 0, 2] == 0) and np.all(J[:, 1, 0] == 0) and np.all(J[:, 2, 1] == 0)


def test_fast_path_residual_and_jacobian_equal_the_chain_ones() -> None:
    rng = np.random.default_rng(2)
    q = Q_HOME + rng.uniform(-0.4, 0.4, (50, ROBOT.n_joints))
    prep = fk._Prepared.of(ROBOT)
    ev = fk._SingleEval(prep, q.T.copy())
    r, J, p, _ = ev(q.T[PAS].copy())
    r_ref, J_ref = fk.passive_jacobian(ROBOT, q)
    np.testing.assert_allclose(r.T, r_ref, atol=1e-10)
    np.testing.assert_allclose(np.moveaxis(J, -1, 0), J_ref, atol=1e-9)
    np.testing.assert_allclose(p.transpose(2, 1, 0), ROBOT.leg_end_positions(q), atol=1e-10)


# ------------------------------------------------------------ rigid fit


def _frame_construction(P2: np.ndarray, P: np.ndarray) -> np.ndarray:
    """Eq. 4.25 literally: T = [p1 p2 p3 n; 1 1 1 0] [p''1 p''2 p''3 n''; 1 1 1 0]^-1."""

    def M(X: np.ndarray) -> np.ndarray:
        n = np.cross(X[1] - X[0], X[2] - X[1])
        out = np.zeros((4, 4))
        out[:3, :3] = X.T
        out[:3, 3] = n
        out[3, :3] = 1.0
        return out

    return M(P) @ np.linalg.inv(M(P2))


def test_sensor_fk_equals_thesis_frame_construction_for_three_legs() -> None:
    q = reference_configs()
    res = fk.forward_sensor(ROBOT, q)
    p = ROBOT.leg_end_positions(q)
    for k in range(len(q)):
        T = _frame_construction(ROBOT.platform_points, p[k])
        np.testing.assert_allclose(res.T_base_platform[k], T, atol=1e-9)
        assert se3.check_transform(res.T_base_platform[k], tol=1e-12) is None
    assert np.all(res.fit_residual < 1e-9)


def test_sensor_fk_at_home_is_the_home_pose() -> None:
    res = fk.forward_sensor(ROBOT, Q_HOME)
    assert res.T_base_platform.shape == (4, 4)
    np.testing.assert_allclose(res.T_base_platform, T_HOME, atol=1e-9)


@pytest.mark.parametrize("n_points", [3, 4, 7])
def test_rigid_fit_matches_scipy_kabsch_on_noisy_points(n_points: int) -> None:
    rng = np.random.default_rng(n_points)
    X = rng.uniform(-200, 200, (n_points, 3))
    R_true = Rotation.random(40, random_state=rng)
    t_true = rng.uniform(-500, 500, (40, 3))
    Y = np.stack([R_true[k].apply(X) for k in range(40)]) + t_true[:, None]
    Y += rng.normal(0, 2.0, Y.shape)
    T, rms = fk.rigid_fit(X, Y)
    for k in range(40):
        yc, xc = Y[k].mean(0), X.mean(0)
        R_ref, _ = Rotation.align_vectors(Y[k] - yc, X - xc)
        np.testing.assert_allclose(T[k, :3, :3], R_ref.as_matrix(), atol=1e-9)
        np.testing.assert_allclose(T[k, :3, 3], yc - R_ref.apply(xc), atol=1e-7)
        fitted = se3.transform_points(T[k], X)
        np.testing.assert_allclose(rms[k], np.sqrt(np.mean(np.sum((fitted - Y[k]) ** 2, 1))))
        assert se3.check_transform(T[k], tol=1e-12) is None


def test_rigid_fit_returns_a_proper_rotation_for_mirrored_targets() -> None:
    rng = np.random.default_rng(3)
    X = rng.uniform(-100, 100, (5, 3))
    Y = X * np.array([1.0, 1.0, -1.0])  # a reflection: best proper rotation, det +1
    T, rms = fk.rigid_fit(X, Y)
    assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0, abs=1e-12)
    # Oracle: SVD Kabsch with the determinant fix.
    Xc, Yc = X - X.mean(0), Y - Y.mean(0)
    U, _, Vt = np.linalg.svd(Xc.T @ Yc)
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    np.testing.assert_allclose(T[:3, :3], R, atol=1e-9)
    assert rms > 1.0


def test_rigid_fit_batched_sources_and_bad_shapes() -> None:
    rng = np.random.default_rng(4)
    X = rng.uniform(-100, 100, (2, 3, 4, 3))
    T_true = se3.exp(rng.normal(0, 1, (2, 3, 6)) * [100, 100, 100, 1, 1, 1])
    Y = se3.transform_points(T_true[..., None, :, :], X)
    T, rms = fk.rigid_fit(X, Y)
    assert T.shape == (2, 3, 4, 4) and rms.shape == (2, 3)
    np.testing.assert_allclose(T, T_true, atol=1e-9)
    with pytest.raises(ValueError, match="source"):
        fk.rigid_fit(np.zeros((2, 3)), np.zeros((2, 3)))
    with pytest.raises(ValueError, match="target"):
        fk.rigid_fit(np.zeros((3, 3)), np.zeros((5, 4, 3)))


# --------------------------------------------------------- numerical FK


@pytest.mark.parametrize("method", ["auto", "general"])
def test_forward_recovers_reference_configurations(method: str) -> None:
    q = reference_configs()
    ref = fk.forward_sensor(ROBOT, q)
    res = fk.forward(ROBOT, q[:, ACT], Q_HOME[PAS], method=method)  # type: ignore[arg-type]
    assert np.all(res.status == "converged") and res.converged.all()
    assert np.all(res.residual <= 1e-10)
    np.testing.assert_allclose(res.q, q, atol=1e-9)
    np.testing.assert_array_equal(res.q[:, ACT], q[:, ACT])  # actuated values are passed through
    np.testing.assert_allclose(res.T_base_platform, ref.T_base_platform, atol=1e-9)
    assert np.all(res.iterations >= 1) and np.all(res.iterations <= 8)


def test_forward_default_initial_guess_is_zero_and_documented_behaviour() -> None:
    q = reference_configs()
    res = fk.forward(ROBOT, q[:, ACT])  # from q_passive = 0: a valid closure, maybe another mode
    assert res.converged.all()
    _, a = fk.constraint_pairs(ROBOT)
    np.testing.assert_allclose(
        _pair_distances(ROBOT, res.q), np.broadcast_to(a, (12, 3)), atol=1e-9
    )
    np.testing.assert_allclose(
        res.T_base_platform, fk.forward_sensor(ROBOT, res.q).T_base_platform, atol=1e-9
    )
    same = fk.forward(ROBOT, q[:, ACT], np.zeros(3))
    np.testing.assert_array_equal(same.q, res.q)
    res0 = fk.forward(ROBOT, q[:, ACT], np.zeros(3), max_iter=0)
    assert not res0.converged.any() and np.all(res0.status == "max_iterations")
    assert np.all(np.isnan(res0.T_base_platform)) and np.all(np.isnan(res0.q[:, PAS]))


def test_forward_home_pose_and_batch_shapes() -> None:
    one = fk.forward(ROBOT, Q_HOME[ACT], Q_HOME[PAS] + 0.05)
    assert one.T_base_platform.shape == (4, 4) and one.q.shape == (9,)
    assert one.status.shape == () and bool(one.converged)
    np.testing.assert_allclose(one.T_base_platform, T_HOME, atol=1e-9)
    q = reference_configs()[:6]
    many = fk.forward(ROBOT, q[:, ACT].reshape(2, 3, 6), Q_HOME[PAS])
    assert many.T_base_platform.shape == (2, 3, 4, 4) and many.q.shape == (2, 3, 9)
    assert many.status.shape == (2, 3) and many.fit_residual.shape == (2, 3)
    np.testing.assert_allclose(many.q.reshape(6, 9), q, atol=1e-9)


def test_per_pose_initial_guesses_and_blocks(monkeypatch: pytest.MonkeyPatch) -> None:
    q = reference_configs()
    guesses = q[:, PAS] + np.random.default_rng(5).uniform(-0.05, 0.05, (len(q), 3))
    whole = fk.forward(ROBOT, q[:, ACT], guesses)
    monkeypatch.setattr(fk, "_BLOCK", 5)  # several blocks, the last one partial
    blocked = fk.forward(ROBOT, q[:, ACT], guesses)
    np.testing.assert_array_equal(blocked.T_base_platform, whole.T_base_platform)
    np.testing.assert_array_equal(blocked.iterations, whole.iterations)
    np.testing.assert_allclose(blocked.q, q, atol=1e-9)


def test_unreachable_actuated_values_give_nan_never_a_plausible_pose() -> None:
    q = reference_configs()[:4].copy()
    bad = q.copy()
    bad[:, [2, 5, 8]] = np.pi  # elbows folded: leg ends within 45 mm of the shoulders
    mixed = np.concatenate([q, bad])  # good and bad poses in one batch
    res = fk.forward(ROBOT, mixed[:, ACT], Q_HOME[PAS], max_iter=30)
    assert res.converged[:4].all()
    np.testing.assert_allclose(res.q[:4], q, atol=1e-9)
    assert not res.converged[4:].any()
    assert set(res.status[4:]) <= {"max_iterations", "diverged", "singular"}
    assert np.all(np.isnan(res.T_base_platform[4:]))
    assert np.all(np.isnan(res.q[4:][:, PAS])) and np.all(np.isnan(res.fit_residual[4:]))
    np.testing.assert_array_equal(res.q[4:][:, ACT], bad[:, ACT])
    assert np.all(res.residual[4:] > 1.0)  # the diagnostic residual is kept


def test_inconsistent_leg_end_distances_do_not_converge() -> None:
    robot = ROBOT.replace(leg_end_distances=np.array([5000.0, 5000.0, 5000.0]))
    res = fk.forward(robot, reference_configs()[:3, ACT], Q_HOME[PAS])
    assert not res.converged.any() and np.all(np.isnan(res.T_base_platform))


def test_identified_distances_are_used_and_the_fit_residual_reports_the_mismatch() -> None:
    a = ROBOT.platform_distances + np.array([0.3, -0.2, 0.1])
    robot = ROBOT.replace(leg_end_distances=a)
    res = fk.forward(robot, reference_configs()[:5, ACT], Q_HOME[PAS])
    assert res.converged.all()
    p = robot.leg_end_positions(res.q)
    d = np.linalg.norm(p[:, [0, 1, 2]] - p[:, [1, 2, 0]], axis=-1)
    np.testing.assert_allclose(d, np.broadcast_to(a, d.shape), atol=1e-9)
    T_ref, rms_ref = fk.rigid_fit(robot.platform_points, p)
    np.testing.assert_allclose(res.T_base_platform, T_ref, atol=1e-9)
    np.testing.assert_allclose(res.fit_residual, rms_ref, atol=1e-12)
    assert np.all(res.fit_residual > 0.01)


def _singular_configuration() -> np.ndarray:
    """Platform level with the shoulders (z = 260): every shoulder-to-leg-end line is
    horizontal, so dp_i/dq_i2 is vertical, normal to the platform: J = 0 (eq. 4.19)."""
    T = se3.make_transform(np.eye(3), [0.0, 0.0, 260.0])
    return closed_configuration(ROBOT, T, Q_HOME)


def test_singular_configuration_is_reported() -> None:
    q = _singular_configuration()
    _, J = fk.passive_jacobian(ROBOT, q)
    assert np.abs(J).max() < 1e-6  # the oracle's claim about this configuration
    for guess in (q[PAS], q[PAS] + 0.02):
        res = fk.forward(ROBOT, q[ACT], guess)
        assert res.status == "singular" and not res.converged
        assert np.all(np.isnan(res.T_base_platform)) and np.all(np.isnan(res.q[PAS]))
        gen = fk.forward(ROBOT, q[ACT], guess, method="general")
        assert gen.status == "singular"
    # The sensor-based FK is unaffected by the singularity.
    np.testing.assert_allclose(
        fk.forward_sensor(ROBOT, q).T_base_platform[:3, 3], [0.0, 0.0, 260.0], atol=1e-9
    )


# ------------------------------------------------------- other robots


def _four_leg_robot() -> Robot:
    """The thesis robot plus a fourth leg (leg 2's geometry) at azimuth 60 degrees."""
    leg2 = ROBOT.legs[1]
    th = np.pi / 3
    base = se3.make_transform(se3.rot_z(th), [350 * np.cos(th), 350 * np.sin(th), 45.0])
    first = replace(leg2.dyads[0], T0=base)
    leg4 = Leg(dyads=(first, *leg2.dyads[1:]), leg_end=leg2.leg_end.copy(), name="leg4")
    p4 = 187.5 * np.array([np.cos(th), np.sin(th), 0.0])
    return Robot(
        legs=(*ROBOT.legs, leg4),
        platform_points=np.vstack([ROBOT.platform_points, p4]),
        T_world_base=ROBOT.T_world_base,
        T_platform_tool=ROBOT.T_platform_tool,
        name="four-legs",
    )


def test_four_leg_robot_gauss_newton() -> None:
    robot = _four_leg_robot()
    q3 = reference_configs()[:6]
    T = fk.forward_sensor(ROBOT, q3).T_base_platform
    rows = []
    for k in range(len(q3)):
        target = se3.transform_points(T[k], robot.platform_points[3])
        rows.append(np.concatenate([q3[k], leg_end_solution(robot, 3, target, Q_HOME[3:6])]))
    q = np.array(rows)
    assert robot.n_joints == 12 and int(robot.passive_mask.sum()) == 4
    pas0 = np.concatenate([Q_HOME[PAS], Q_HOME[[4]]])
    for method in ("auto", "general"):
        res = fk.forward(robot, q[:, robot.actuated_mask], pas0, method=method)
        assert res.converged.all(), res.status
        np.testing.assert_allclose(res.q, q, atol=1e-8)
        np.testing.assert_allclose(res.T_base_platform, T, atol=1e-8)
        np.testing.assert_allclose(fk.forward_sensor(robot, q).T_base_platform, T, atol=1e-8)
    _, J = fk.passive_jacobian(robot, q)
    assert J.shape == (6, 6, 4)


def _shift_dyad_frames(robot: Robot, d: np.ndarray) -> Robot:
    """Same kinematics, different local frames: every dyad frame moved by d, so that the
    twists get a linear part v = w x d (exercises the v != 0 terms of the fast path)."""
    legs = []
    for leg in robot.legs:
        dyads = []
        n = len(leg.dyads)
        for j, dy in enumerate(leg.dyads):
            T0 = dy.T0 if j == 0 else se3.make_transform(p=-d) @ dy.T0
            T0 = T0 @ se3.make_transform(p=d)
            w = dy.twist[3:]
            dyads.append(
                Dyad(T0=T0, twist=np.concatenate([np.cross(w, d), w]), actuated=dy.actuated)
            )
        legs.append(Leg(dyads=tuple(dyads), leg_end=leg.leg_end - d, name=leg.name))
        assert n == len(dyads)
    return robot.replace(legs=tuple(legs))


def test_reparameterised_robot_with_offset_twists_gives_the_same_fk() -> None:
    moved = _shift_dyad_frames(ROBOT, np.array([12.0, -7.0, 30.0]))
    q = reference_configs()
    np.testing.assert_allclose(moved.leg_end_positions(q), ROBOT.leg_end_positions(q), atol=1e-9)
    assert all(np.abs(d.twist[:3]).max() > 1.0 for leg in moved.legs for d in leg.dyads)
    res = fk.forward(moved, q[:, ACT], Q_HOME[PAS])
    assert res.converged.all()
    np.testing.assert_allclose(res.q, q, atol=1e-9)
    np.testing.assert_allclose(
        res.T_base_platform, fk.forward_sensor(ROBOT, q).T_base_platform, atol=1e-9
    )


def _prismatic_robot() -> tuple[Robot, np.ndarray]:
    leg = ROBOT.legs[0]
    d1, d2, d3 = leg.dyads
    frozen = replace(d2, T0=d2.T0 @ se3.exp(d2.twist * Q_HOME[1]), actuated=True)
    slide = Dyad(T0=np.eye(4), twist=np.array([1.0, 0, 0, 0, 0, 0]), actuated=False)
    leg1 = Leg(dyads=(d1, frozen, slide, d3), leg_end=leg.leg_end, name="leg1")
    q_home = np.concatenate([[Q_HOME[0], 0.0, 0.0, Q_HOME[2]], Q_HOME[3:]])
    return ROBOT.replace(legs=(leg1, *ROBOT.legs[1:])), q_home


def test_prismatic_passive_joint() -> None:
    """Leg 1's shoulder frozen at its home angle and an extra passive slide along the upper
    arm: the home configuration stays consistent with slide = 0."""
    robot, q_home = _prismatic_robot()
    np.testing.assert_allclose(robot.leg_end_positions(q_home), ROBOT.leg_end_positions(Q_HOME))
    guess = np.array([8.0, Q_HOME[4] + 0.05, Q_HOME[7] - 0.05])
    for method in ("auto", "general"):
        res = fk.forward(robot, q_home[robot.actuated_mask], guess, method=method)
        assert bool(res.converged), res.status
        np.testing.assert_allclose(res.q, q_home, atol=1e-9)
        np.testing.assert_allclose(res.T_base_platform, T_HOME, atol=1e-9)


def test_runaway_iterate_is_reported_diverged() -> None:
    robot, q_home = _prismatic_robot()
    res = fk.forward(robot, q_home[robot.actuated_mask], np.array([1e9, 0.4, -0.4]))
    assert res.status == "diverged" and not res.converged
    assert np.all(np.isnan(res.T_base_platform)) and np.all(np.isnan(res.q[robot.passive_mask]))


def test_robot_without_passive_joints_only_checks_consistency() -> None:
    robot = ROBOT.replace(
        legs=tuple(
            replace(leg, dyads=tuple(replace(d, actuated=True) for d in leg.dyads))
            for leg in ROBOT.legs
        )
    )
    q = reference_configs()[:2]
    bad = q[1] + 0.05
    res = fk.forward(robot, np.stack([q[0], bad]))
    assert res.status.tolist() == ["converged", "max_iterations"]
    assert res.iterations.tolist() == [0, 0]
    np.testing.assert_allclose(
        res.T_base_platform[0], fk.forward_sensor(ROBOT, q[0]).T_base_platform, atol=1e-9
    )
    assert np.all(np.isnan(res.T_base_platform[1]))


# ------------------------------------------------------------ bad input


def test_bad_input_raises_value_error_naming_the_argument() -> None:
    qa = Q_HOME[ACT]
    with pytest.raises(ValueError, match=r"q_actuated: shape \(5,\), expected \(\.\.\., 6\)"):
        fk.forward(ROBOT, qa[:5])
    with pytest.raises(ValueError, match="q_actuated: contains NaN"):
        fk.forward(ROBOT, np.full(6, np.nan))
    with pytest.raises(ValueError, match="q_actuated: not a numeric array"):
        fk.forward(ROBOT, ["a"] * 6)
    with pytest.raises(ValueError, match="q_passive0"):
        fk.forward(ROBOT, qa, np.zeros(4))
    with pytest.raises(ValueError, match="q_passive0"):
        fk.forward(ROBOT, np.tile(qa, (3, 1)), np.zeros((2, 3)))
    with pytest.raises(ValueError, match="tol"):
        fk.forward(ROBOT, qa, tol=-1.0)
    with pytest.raises(ValueError, match="max_iter"):
        fk.forward(ROBOT, qa, max_iter=2.5)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="singular_tol"):
        fk.forward(ROBOT, qa, singular_tol=2.0)
    with pytest.raises(ValueError, match="method"):
        fk.forward(ROBOT, qa, method="fast")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"q: shape \(8,\), expected \(\.\.\., 9\)"):
        fk.forward_sensor(ROBOT, Q_HOME[:8])
    with pytest.raises(ValueError, match="q: contains NaN"):
        fk.forward_sensor(ROBOT, np.full(9, np.inf))
    with pytest.raises(ValueError, match=r"robot\.legs"):
        fk.forward(
            ROBOT.replace(legs=ROBOT.legs[:2], platform_points=ROBOT.platform_points[:2]), qa[:4]
        )
    collinear = ROBOT.replace(platform_points=np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]]))
    with pytest.raises(ValueError, match=r"robot\.platform_points: collinear"):
        fk.forward_sensor(collinear, Q_HOME)
    all_passive = ROBOT.replace(
        legs=tuple(
            replace(leg, dyads=tuple(replace(d, actuated=False) for d in leg.dyads))
            for leg in ROBOT.legs
        )
    )
    with pytest.raises(ValueError, match="robot: 9 passive joints"):
        fk.forward(all_passive, np.zeros((1, 0)))


def test_constraint_pairs_layout() -> None:
    pairs, a = fk.constraint_pairs(_four_leg_robot())
    assert pairs.tolist() == [[0, 1], [1, 2], [2, 3], [3, 0], [0, 2], [1, 3]]
    P = _four_leg_robot().platform_points
    np.testing.assert_allclose(a, np.linalg.norm(P[pairs[:, 0]] - P[pairs[:, 1]], axis=1))
    pairs3, a3 = fk.constraint_pairs(ROBOT.replace(leg_end_distances=np.array([1.0, 2.0, 3.0])))
    assert pairs3.tolist() == [[0, 1], [1, 2], [2, 0]] and a3.tolist() == [1.0, 2.0, 3.0]


def test_screw_twists_with_pitch_use_the_third_rodrigues_term() -> None:
    """A small pitch (v . w != 0) on every joint, as a calibrated twist may have: the
    closed-form path must match the leg-chain path and finite differences."""
    legs = tuple(
        replace(
            leg,
            dyads=tuple(
                replace(d, twist=d.twist + np.r_[0.0, 0.0, 0.8 * d.twist[5], 0, 0, 0])
                for d in leg.dyads
            ),
        )
        for leg in ROBOT.legs
    )
    robot = ROBOT.replace(legs=legs)
    prep = fk._Prepared.of(robot)
    assert prep.p_has_s3
    rng = np.random.default_rng(8)
    q = Q_HOME + rng.uniform(-0.3, 0.3, (20, 9))
    r, J, p, _ = fk._SingleEval(prep, q.T.copy())(q.T[PAS].copy())
    r_ref, J_ref = fk.passive_jacobian(robot, q)
    np.testing.assert_allclose(p.transpose(2, 1, 0), robot.leg_end_positions(q), atol=1e-9)
    np.testing.assert_allclose(r.T, r_ref, atol=1e-9)
    np.testing.assert_allclose(np.moveaxis(J, -1, 0), J_ref, atol=1e-8)
    fast = fk.forward(robot, q[:, ACT], Q_HOME[PAS])
    slow = fk.forward(robot, q[:, ACT], Q_HOME[PAS], method="general")
    assert fast.converged.any()
    np.testing.assert_array_equal(fast.status, slow.status)
    ok = fast.converged
    np.testing.assert_allclose(fast.q[ok], slow.q[ok], atol=1e-9)
    np.testing.assert_allclose(fast.T_base_platform[ok], slow.T_base_platform[ok], atol=1e-9)


@pytest.mark.filterwarnings("ignore:Optimal rotation is not uniquely")
def test_rigid_fit_degenerate_targets_still_reach_the_optimum() -> None:
    """Collinear or coincident targets: the rotation is not unique (fallback path), but the
    returned one must be proper and attain scipy's optimal residual."""
    X = np.array([[0.0, 0, 0], [100, 0, 0], [0, 100, 0]])
    Y = np.array([[[0.0, 0, 0], [50, 0, 0], [100, 0, 0]], np.zeros((3, 3))])
    T, rms = fk.rigid_fit(X, Y)
    for k in range(2):
        assert np.linalg.det(T[k, :3, :3]) == pytest.approx(1.0, abs=1e-12)
        R_ref, _ = Rotation.align_vectors(Y[k] - Y[k].mean(0), X - X.mean(0))
        fitted = R_ref.apply(X - X.mean(0)) + Y[k].mean(0)
        rms_ref = np.sqrt(np.mean(np.sum((fitted - Y[k]) ** 2, axis=1)))
        assert rms[k] == pytest.approx(rms_ref, rel=1e-9)


def test_two_passive_joints_in_one_leg_use_the_general_path() -> None:
    """Leg 1 with shoulder and elbow passive, leg 2 fully actuated, leg 3 as in the thesis."""
    flags = [[True, False, False], [True, True, True], [True, False, True]]
    robot = ROBOT.replace(
        legs=tuple(
            replace(
                leg, dyads=tuple(replace(d, actuated=f) for d, f in zip(leg.dyads, fl, strict=True))
            )
            for leg, fl in zip(ROBOT.legs, flags, strict=True)
        )
    )
    prep = fk._Prepared.of(robot)
    assert not prep.single and prep.m == 3
    q = reference_configs()
    pm = robot.passive_mask
    _, J = fk.passive_jacobian(robot, q)
    h = 1e-6
    for c, k in enumerate(np.flatnonzero(pm)):
        e = np.zeros(9)
        e[k] = h
        fd = (_pair_distances(robot, q + e) - _pair_distances(robot, q - e)) / (2 * h)
        np.testing.assert_allclose(J[..., c], fd, atol=1e-6, rtol=1e-7)
    res = fk.forward(robot, q[:, robot.actuated_mask], q[:, pm] + 0.03)
    assert res.converged.all(), res.status
    np.testing.assert_allclose(res.q, q, atol=1e-9)
    np.testing.assert_allclose(
        res.T_base_platform, fk.forward_sensor(ROBOT, q).T_base_platform, atol=1e-9
    )
