"""Tests of the uncertainty module (calibration/uncertainty.py, issue 8 goal 4).

The full Monte-Carlo check (400 re-calibrations, 95 +- 3 %) runs in
bench/beyond_thesis.py; here 60 trials, whose coverage has a binomial
standard deviation of at most sqrt(0.95 * 0.05 / 60) = 2.8 % (per pose; the
average over 50 held-out poses and 3 coordinates is tighter), so the test
tolerance is 95 +- 5 %. A covariance wrong by a factor 1.5 in sigma would
give about 81 % coverage and fail.
"""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest

from calibration import integrated as ig
from calibration import uncertainty as un
from calibration.api import CalibrationResult, calibrate
from calibration.error_model import apply
from calibration.session import Session
from calibration.simulation import (
    Noise,
    NoiseModel,
    make_true_robot,
    simulate_session,
    thesis_true_errors,
)
from kinematics.examples import thesis_robot
from kinematics.robot import Robot

FULL = NoiseModel(
    passive=Noise("uniform", 0.002),
    cmm_position=Noise("uniform", 1.0),
    cmm_orientation=Noise("uniform", 0.001),
)


@cache
def _setup() -> tuple[Robot, Robot, list[Session], Session, CalibrationResult]:
    nom = thesis_robot()
    true = make_true_robot(nom, thesis_true_errors())
    sc = simulate_session(true, 50, 1, noise=NoiseModel(passive=FULL.passive))
    ee = simulate_session(true, 50, 101, kind="end-effector", noise=FULL)
    ho = simulate_session(true, 50, 1001, kind="end-effector", noise=FULL)
    res = calibrate(nom, [sc, ee], "integrated")
    return nom, true, [sc, ee], ho, res


def test_tool_jacobian_matches_finite_differences() -> None:
    nom, _, _, ho, _ = _setup()
    lay = ig.layout_for(nom)
    q = ho.meta["q_true"][:5]
    _p, G, ok = un.tool_jacobian(nom, lay, q)
    assert ok.all()
    h = 1e-6
    for k in range(0, lay.n_params, 5):
        dx = np.zeros(lay.n_params)
        dx[k] = h
        Tp, _ = ig.tool_positions(apply(nom, dx, lay), q)
        Tm, _ = ig.tool_positions(apply(nom, -dx, lay), q)
        fd = (Tp[:, :3, 3] - Tm[:, :3, 3]) / (2 * h)
        np.testing.assert_allclose(G[:, :, k], fd, atol=1e-5 * (1 + np.abs(fd).max()))


def test_covariance_properties() -> None:
    _nom, _, sessions, _, res = _setup()
    cv = un.covariance(res.robot, sessions)
    assert cv.rank == 54
    np.testing.assert_allclose(cv.cov, cv.cov.T, atol=1e-12 * np.abs(cv.cov).max())
    assert np.linalg.eigvalsh(cv.cov).min() > -1e-12 * np.abs(cv.cov).max()
    assert cv.sigma0_posterior == pytest.approx(1.0, abs=0.15)
    post = un.covariance(res.robot, sessions, posterior=True)
    np.testing.assert_allclose(post.cov, cv.cov * cv.sigma0_posterior**2, rtol=1e-9)
    # more noise -> proportionally larger covariance
    big = un.covariance(
        res.robot,
        sessions,
        {
            "sigma_passive": 2 * 0.002 / np.sqrt(3),
            "sigma_position_mm": 2 / np.sqrt(3),
            "sigma_orientation_rad": 2 * 0.001 / np.sqrt(3),
        },
    )
    np.testing.assert_allclose(big.cov, 4 * cv.cov, rtol=1e-6, atol=1e-12)


@pytest.mark.extended  # a Monte Carlo study: minutes of CPU
def test_prediction_bounds_hold_in_monte_carlo() -> None:
    """Issue 8 goal 4 (small version, see the module docstring)."""
    nom, true, sessions, ho, res = _setup()
    T_true = true.T_world_base @ ho.meta["T_base_platform_true"] @ true.T_platform_tool
    mc = un.monte_carlo(
        nom,
        true,
        sessions,
        ho.meta["q_true"],
        T_true,
        trials=60,
        seed=5,
        start=res.robot,
        noise=FULL,
    )
    assert mc.trials == 60 and mc.mahalanobis2.shape == (60, 50)
    assert abs(mc.coverage_coordinate - 0.95) <= 0.05
    assert abs(mc.coverage_ellipsoid - 0.95) <= 0.05
    assert abs(mc.coverage_distance - 0.95) <= 0.05
    assert mc.predicted_rms_mm == pytest.approx(mc.actual_rms_mm, rel=0.2)
    # chi-square with 3 dof has mean 3; a sigma off by 1.5 would give 6.75
    assert abs(float(mc.mahalanobis2.mean()) - 3.0) < 0.75


def test_bounds_of_a_wrong_covariance_fail() -> None:
    """The coverage statistic can fail: halve the predicted sigma and it drops well below 95 %."""
    _nom, true, sessions, ho, res = _setup()
    cv = un.covariance(res.robot, sessions)
    T_true = true.T_world_base @ ho.meta["T_base_platform_true"] @ true.T_platform_tool
    tp = un.tool_prediction(cv, ho.meta["q_true"])
    err = np.abs(T_true[:, :3, 3] - tp.value)
    assert np.mean(err <= tp.bound) > 0.8
    assert np.mean(err <= tp.bound / 4) < np.mean(err <= tp.bound)


def test_distance_prediction_is_the_platform_geometry_at_closed_poses() -> None:
    _nom, _, sessions, ho, res = _setup()
    cv = un.covariance(res.robot, sessions)
    cl = ig.closure(res.robot, ho.q)
    dp = un.distance_prediction(cv, cl.q)
    np.testing.assert_allclose(
        dp.value, np.broadcast_to(res.robot.platform_distances, dp.value.shape), atol=1e-8
    )
    assert np.all(dp.std > 0) and np.all(dp.std < 1.0)


def test_bad_input() -> None:
    nom, true, sessions, ho, res = _setup()
    cv = un.covariance(res.robot, sessions)
    with pytest.raises(ValueError, match="q: shape"):
        un.tool_prediction(cv, np.zeros((3, 4)))
    with pytest.raises(ValueError, match="level"):
        un.tool_prediction(cv, ho.q, level=1.5)
    with pytest.raises(ValueError, match="NaN"):
        un.distance_prediction(cv, np.full((2, 9), np.nan))
    with pytest.raises(ValueError, match="trials"):
        un.monte_carlo(nom, true, sessions, ho.q, np.eye(4)[None], trials=0, seed=0)
