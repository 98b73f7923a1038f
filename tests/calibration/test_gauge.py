"""Tests of calibration.gauge: gauge-fixed steps, rank handling, outliers, geometry guard.

Oracles: numpy.linalg.lstsq / matrix_rank (minimum-norm least squares), a
large-penalty formulation for the constrained step, rigid / reparametrised /
scaled copies of the thesis robot for the invariants.
"""

from __future__ import annotations

import itertools
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from calibration import gauge as gg
from calibration.api import CalibrationError
from kinematics import se3
from kinematics.examples import thesis_robot
from kinematics.robot import Robot


def _rank_deficient(rng: np.random.Generator, m: int, n: int, r: int) -> np.ndarray:
    return rng.normal(size=(m, r)) @ rng.normal(size=(r, n))


# ------------------------------------------------------------------ solve_step
def test_solve_step_is_minimum_norm_lstsq() -> None:
    rng = np.random.default_rng(0)
    J = _rank_deficient(rng, 40, 12, 8)
    r = rng.normal(size=40)
    res = gg.solve_step(J, r, gg.Gauge.make(np.ones(12)))
    ref = np.linalg.lstsq(J, r, rcond=None)[0]  # minimum-norm solution
    assert res.rank == 8 == np.linalg.matrix_rank(J)
    assert res.null_dim == 4
    np.testing.assert_allclose(res.dx, ref, atol=1e-10)


def test_solve_step_metric_minimum_norm() -> None:
    rng = np.random.default_rng(1)
    J = _rank_deficient(rng, 30, 10, 6)
    r = rng.normal(size=30)
    scale = np.array([1, 1, 1, 300, 300, 300, 1, 5, 5, 1.0])
    res = gg.solve_step(J, r, gg.Gauge.make(scale))
    # min ||dx/scale||: substitute dx = scale * y and take the min-norm y
    y = np.linalg.lstsq(J * scale, r, rcond=None)[0]
    np.testing.assert_allclose(res.dx, scale * y, atol=1e-9)


def test_solve_step_with_constraint_matches_penalty() -> None:
    rng = np.random.default_rng(2)
    J = rng.normal(size=(25, 8))
    r = rng.normal(size=25)
    C = gg.scale_constraint(8, np.array([5, 6, 7]))
    res = gg.solve_step(J, r, gg.Gauge.make(np.ones(8), C))
    assert abs(float((C @ res.dx)[0])) < 1e-12
    # independent oracle: the constraint as a heavily weighted row
    ref = np.linalg.lstsq(np.vstack([J, 1e7 * C]), np.concatenate([r, [0.0]]), rcond=None)[0]
    np.testing.assert_allclose(res.dx, ref, atol=1e-6)


def test_solve_step_null_space_step_has_no_null_component() -> None:
    rng = np.random.default_rng(3)
    J = _rank_deficient(rng, 50, 10, 7)
    r = rng.normal(size=50)
    res = gg.solve_step(J, r, gg.Gauge.make(np.ones(10)))
    Vt = np.linalg.svd(J)[2]
    null = Vt[7:]
    assert np.abs(null @ res.dx).max() < 1e-10
    assert res.singular_values[0] == pytest.approx(1.0)
    assert np.isfinite(res.condition)


def test_damping_shrinks_the_step_and_zero_is_gauss_newton() -> None:
    rng = np.random.default_rng(4)
    J = rng.normal(size=(30, 6)) * np.array([1, 1, 1, 1, 1, 1e-3])
    r = rng.normal(size=30)
    g = gg.Gauge.make(np.ones(6))
    norms = [np.linalg.norm(gg.solve_step(J, r, g, damping=d).dx) for d in (0, 1e-6, 1e-2, 1)]
    assert all(a >= b for a, b in itertools.pairwise(norms))
    np.testing.assert_allclose(
        gg.solve_step(J, r, g).dx, np.linalg.lstsq(J, r, rcond=None)[0], atol=1e-8
    )


def test_subspace_solver_gram_route_matches_accurate() -> None:
    rng = np.random.default_rng(5)
    J = _rank_deficient(rng, 200, 12, 9)
    C = gg.scale_constraint(12, np.array([10, 11]))
    g = gg.Gauge.make(np.linspace(1, 3, 12), C)
    solver = gg.SubspaceSolver(g)
    r1 = rng.normal(size=200)
    first = solver.step(J, r1)
    assert first.method == "qr-svd"
    # a slightly different Jacobian and residual (next iteration)
    J2 = J + 1e-6 * rng.normal(size=J.shape) @ np.diag(np.ones(12))
    J2 = J2 - (J2 @ np.linalg.svd(J)[2][9:].T) @ np.linalg.svd(J)[2][9:]  # same null space
    r2 = rng.normal(size=200)
    second = solver.step(J2, r2)
    assert second.method == "gram"
    ref = gg.solve_step(J2, r2, g)
    np.testing.assert_allclose(second.dx, ref.dx, rtol=1e-6, atol=1e-9)
    assert second.rank == first.rank == 9


def test_subspace_solver_row_subset_decision_matches_full() -> None:
    rng = np.random.default_rng(9)
    J = _rank_deficient(rng, 900, 10, 7)
    r = rng.normal(size=900)
    g = gg.Gauge.make(np.ones(10))
    solver = gg.SubspaceSolver(g, max_rows=60)
    res = solver.step(J, r)
    assert res.method == "gram" and solver.decision_rows == 60 and solver.rank == 7
    np.testing.assert_allclose(res.dx, np.linalg.lstsq(J, r, rcond=None)[0], atol=1e-9)


@settings(max_examples=25, deadline=None)
@given(
    m=st.integers(min_value=10, max_value=40),
    n=st.integers(min_value=2, max_value=9),
    seed=st.integers(min_value=0, max_value=10_000),
)
def test_solve_step_normal_equations_property(m: int, n: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    r_ = int(rng.integers(1, n + 1))
    J = _rank_deficient(rng, m, n, r_)
    r = rng.normal(size=m)
    res = gg.solve_step(J, r, gg.Gauge.make(np.ones(n)))
    # least squares: the gradient J^T (J dx - r) vanishes
    grad = J.T @ (J @ res.dx - r)
    assert np.abs(grad).max() <= 1e-8 * max(1.0, np.abs(J.T @ r).max())
    assert res.rank == np.linalg.matrix_rank(J)


# -------------------------------------------------------------------- outliers
def test_flag_outliers_detects_gross_and_spares_clean() -> None:
    rng = np.random.default_rng(6)
    e = np.abs(rng.normal(1.0, 0.1, size=50))
    assert not gg.flag_outliers(e).any()
    e[[3, 17]] = [5.0, 9.0]
    assert np.flatnonzero(gg.flag_outliers(e)).tolist() == [3, 17]


def test_flag_outliers_floor_and_nan() -> None:
    e = np.full(20, 1e-13)
    e[4] = 1e-11  # round-off: far above the MAD but below the floor
    assert not gg.flag_outliers(e, floor=1e-6).any()
    assert gg.flag_outliers(e, floor=0.0)[4]
    e[7] = np.nan
    assert gg.flag_outliers(e, floor=1e-6)[7]


def test_robust_sigma_of_normal_sample() -> None:
    rng = np.random.default_rng(7)
    assert gg.robust_sigma(rng.normal(0, 2.0, 20000)) == pytest.approx(2.0, rel=0.03)


# ------------------------------------------------------------------ invariants
def _move_base(robot: Robot, g: np.ndarray) -> Robot:
    legs = tuple(
        replace(leg, dyads=(replace(leg.dyads[0], T0=g @ leg.dyads[0].T0), *leg.dyads[1:]))
        for leg in robot.legs
    )
    return robot.replace(legs=legs)


def _slide_joint(robot: Robot, i: int, j: int, delta: float) -> Robot:
    """Move dyad j's frame along / about its own axis, compensate in the next dyad."""
    leg = robot.legs[i]
    d = leg.dyads[j]
    E = se3.exp(d.twist * delta)
    dy = list(leg.dyads)
    dy[j] = replace(d, T0=d.T0 @ E)
    if j + 1 < len(dy):
        dy[j + 1] = replace(dy[j + 1], T0=se3.inv(E) @ dy[j + 1].T0)
        new_leg = replace(leg, dyads=tuple(dy))
    else:
        new_leg = replace(
            leg, dyads=tuple(dy), leg_end=se3.transform_points(se3.inv(E), leg.leg_end)
        )
    legs = list(robot.legs)
    legs[i] = new_leg
    return robot.replace(legs=tuple(legs))


def _scaled(robot: Robot, s: float) -> Robot:
    legs = tuple(
        replace(
            leg,
            dyads=tuple(replace(d, T0=_scale_T(d.T0, s)) for d in leg.dyads),
            leg_end=leg.leg_end * s,
        )
        for leg in robot.legs
    )
    return robot.replace(
        legs=legs, platform_points=robot.platform_points * s, leg_end_distances=robot.distances * s
    )


def _scale_T(T: np.ndarray, s: float) -> np.ndarray:
    out = T.copy()
    out[:3, 3] *= s
    return out


def _q(robot: Robot, n: int = 8) -> np.ndarray:
    rng = np.random.default_rng(8)
    return rng.uniform(-1, 1, (n, robot.n_joints))


def test_invariant_lengths_of_the_thesis_robot() -> None:
    robot = thesis_robot()
    names, vals = gg.invariant_lengths(robot, _q(robot))
    by = dict(zip(names, vals, strict=True))
    for i in range(3):
        assert by[f"legs[{i}].leg_end-axis3"] == pytest.approx(305.0)
        assert by[f"leg_end_distances[{i}]"] == pytest.approx(187.5 * np.sqrt(3))


def test_invariant_lengths_gauge_invariance_and_scale() -> None:
    robot = thesis_robot()
    q = _q(robot)
    _, ref = gg.invariant_lengths(robot, q)
    g = se3.exp(np.array([5.0, -3.0, 7.0, 0.1, -0.2, 0.3]))
    _, moved = gg.invariant_lengths(_move_base(robot, g), q)
    np.testing.assert_allclose(moved, ref, rtol=1e-12, atol=1e-9)
    rep = robot
    for i in range(3):
        for j in range(3):
            rep = _slide_joint(rep, i, j, 0.3 * (i + 1) - 0.2 * j)
    # the reparametrised robot has the same kinematics (same leg ends) ...
    np.testing.assert_allclose(rep.leg_end_positions(q), robot.leg_end_positions(q), atol=1e-9)
    _, r2 = gg.invariant_lengths(rep, q)
    np.testing.assert_allclose(r2, ref, rtol=1e-10, atol=1e-9)
    _, sc = gg.invariant_lengths(_scaled(robot, 0.9), q)
    np.testing.assert_allclose(sc, 0.9 * ref, rtol=1e-12)
    assert gg.scale_drift(robot, _scaled(robot, 0.9), q) == pytest.approx(-0.1)


def test_check_geometry_accepts_same_and_refuses_shrunk_or_collapsed() -> None:
    robot = thesis_robot()
    q = _q(robot)
    out = gg.check_geometry(robot, robot, q)
    assert out["scale_drift"] == pytest.approx(0.0, abs=1e-12)
    with pytest.raises(CalibrationError, match="global scale") as exc:
        gg.check_geometry(robot, _scaled(robot, 0.9), q)
    assert exc.value.field == "robot"
    # one link collapsing: leg 0's last link shrinks to 1 %
    legs = list(robot.legs)
    legs[0] = replace(legs[0], leg_end=legs[0].leg_end * 0.01)
    with pytest.raises(CalibrationError, match="collapsed"):
        gg.check_geometry(robot, robot.replace(legs=tuple(legs)), q)


def test_scale_constraint_row() -> None:
    C = gg.scale_constraint(6, np.array([3, 4, 5]))
    np.testing.assert_array_equal(C, [[0, 0, 0, 1, 1, 1]])
    g = gg.Gauge.make(np.ones(6), C)
    assert g.n_free == 5
    np.testing.assert_allclose(C @ g.Z, 0, atol=1e-14)


def test_single_threaded_blas_context() -> None:
    with gg.single_threaded_blas():
        a = np.linalg.qr(np.eye(3), mode="r")
    assert np.allclose(np.abs(np.asarray(a)), np.eye(3))
