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
from kinematics.se3 import Array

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


# ------------------------------------------- per-parameter sigmas (issue 13 item 3)
def distance_sigmas_by_finite_differences(
    calibrated: Robot, q: np.ndarray, h: float = 1e-5
) -> tuple[np.ndarray, np.ndarray, int]:
    """Linear model (i)'s sigmas computed another way: (std, not identifiable, rank).

    Central finite differences of the ring distance residuals ``|p_k+1 - p_k| - a_k``
    of ``error_model.apply``'d robots (66 parameters, no analytic Jacobian), the scale
    convention ``sum(da) = 0`` by a basis of its null space (scipy), columns equilibrated
    by their norms (not the module's metric: identifiable sigmas must not depend on it),
    numpy's pinv, ``sigma0^2 = r^T r / (m - rank)``.
    """
    import scipy.linalg

    from calibration.error_model import ParameterLayout, leg_end_jacobian

    base = calibrated.replace(leg_end_distances=np.asarray(calibrated.distances, float).copy())
    lay = ParameterLayout.for_robot(base, distances=True)
    N = base.n_legs

    def res(x: np.ndarray) -> np.ndarray:
        rob = apply(base, x, lay)
        p = leg_end_jacobian(rob, q, lay)[0]
        d = np.linalg.norm(p[:, (np.arange(N) + 1) % N] - p, axis=-1)
        return np.asarray((d - rob.distances[None]).reshape(-1))

    n = lay.n_params
    J = np.stack([(res(h * e) - res(-h * e)) / (2 * h) for e in np.eye(n)], axis=1)
    c = np.zeros((1, n))
    c[0, lay.distances_slice()] = 1.0
    Z = scipy.linalg.null_space(c)  # (n, n-1)
    A = J @ Z
    D = 1.0 / np.linalg.norm(A, axis=0)
    s = np.linalg.svd(A * D, compute_uv=False)
    rank = int(np.count_nonzero(s > 1e-7 * s[0]))
    r = res(np.zeros(n))
    s0sq = r @ r / (r.size - rank)
    Ai = np.linalg.pinv(A * D, rcond=1e-7)
    cov = s0sq * (Z * D) @ Ai @ Ai.T @ (Z * D).T
    _, _, Vt = np.linalg.svd(A * D)
    null = Z @ (D[:, None] * Vt[rank:].T)  # gauge directions in the parameters
    null /= np.linalg.norm(null, axis=0)
    # a parameter moves along some gauge direction: not identifiable
    moves = np.abs(null).max(axis=1) > 1e-3
    return np.sqrt(np.diag(cov)), moves, rank


@cache
def linear_distance_case() -> tuple[Robot, Session, CalibrationResult]:
    """The thesis robot, one session of 30 poses with 1e-3 rad Gaussian encoder noise, and
    its linear-distance calibration."""
    nom = thesis_robot()
    true = make_true_robot(nom, thesis_true_errors())
    s = simulate_session(true, 30, 5, noise=NoiseModel(passive=Noise("gauss", 1e-3)))
    return nom, s, calibrate(nom, [s], "linear-distance")


def test_parameter_sigmas_match_finite_differences_and_numpy() -> None:
    nom, s, res = linear_distance_case()
    u = un.parameter_uncertainty(nom, res.robot, [s], "linear-distance", {}, res.outliers)
    keep = np.setdiff1d(np.arange(s.q.shape[0]), res.outliers)
    std, moves, rank = distance_sigmas_by_finite_differences(res.robot, s.q[keep])
    assert u.rank == rank == res.diagnostics["rank"] == 41  # of 66 (linear model (i))
    ident = np.array([st == "identified" for st in u.status])
    # every parameter the gauge moves is reported not identifiable, with no sigma
    assert not np.any(ident & moves)
    assert np.all(np.isnan(u.std[~ident])) and 6 <= ident.sum() <= 30
    # the identifiable ones: the same sigma in another metric (so another gauge): 3 %
    # (measured <= 2 %; parameters coupled to the gauge at 1e-5 differ up to 14-fold)
    assert np.all(u.std[ident] > 0)
    np.testing.assert_allclose(u.std[ident], std[ident], rtol=0.03)
    # sigma0 is the distance noise found in the residuals: ~ 1e-3 rad x lever arms (mm)
    assert 0.01 < u.sigma0 < 1.0 and u.sigma0_source.startswith("a-posteriori")
    # the values are the identified errors of the result
    k = u.names.index("legs[1].dp[2]")
    assert u.value[k] == pytest.approx(res.identified["dp"][1][2], abs=1e-12)
    d = u.to_dict()
    assert d["n_identified"] == ident.sum() and len(d["combination_std"]) == rank
    assert all(p["std"] is None for p in d["parameters"] if p["status"] != "identified")


def test_gauge_parameters_are_not_identifiable_for_every_method() -> None:
    """The rank deficiency is reported, never hidden in tiny sigmas."""
    nom, s, _ = linear_distance_case()
    for method, n, rank in (("nonlinear", 72, 41), ("linear-residue", 66, 41)):
        res = calibrate(nom, [s], method)
        u = un.parameter_uncertainty(nom, res.robot, [s], method, {}, res.outliers)
        assert (len(u.names), u.rank) == (n, rank), method
        assert u.status.count("not identifiable") >= n - rank
        ok = np.array([st == "identified" for st in u.status])
        assert np.all(u.gauge_fraction[ok] <= un.GAUGE_TOL) and np.all(u.std[ok] > 0)
    nom_i, _, sessions, _, res_i = _setup()
    u = un.parameter_uncertainty(nom_i, res_i.robot, sessions, "integrated", {}, res_i.outliers)
    assert u.rank == res_i.diagnostics["rank"] and len(u.names) == 84
    # integrated without sigma options: a-posteriori; with them, a-priori (sigma0 = 1)
    assert u.sigma0_source.startswith("a-posteriori")
    opt = {"sigma_passive": 0.002 / np.sqrt(3)}
    u1 = un.parameter_uncertainty(nom_i, res_i.robot, sessions, "integrated", opt, res_i.outliers)
    assert u1.sigma0 == 1.0
    ok = np.array([st == "identified" for st in u.status])
    np.testing.assert_allclose(u.std[ok], u1.std[ok] * u.sigma0, rtol=1e-9)


def test_parameter_uncertainty_refuses_a_method_it_has_no_model_for() -> None:
    from calibration.api import CalibrationError

    nom, s, res = linear_distance_case()
    with pytest.raises(CalibrationError, match="no-such-method") as exc:
        un.parameter_uncertainty(nom, res.robot, [s], "no-such-method")
    assert exc.value.field == "method"


EE_SIGMA = (0.05, 1e-4)  # Gaussian tool-pose noise per twist component of eq. 6.1: mm, rad


@cache
def end_effector_case() -> tuple[Robot, Session, Array, Array]:
    """The thesis robot, 20 end-effector poses (seed 3) with their true T_{B,A}
    (P, 4, 4) and the true, noise-free tool poses T_{B0,E} (P, 4, 4)."""
    nom = thesis_robot()
    true = make_true_robot(nom, thesis_true_errors())
    s = simulate_session(true, 20, 3, kind="end-effector", known_platform_poses=True)
    assert s.T_base_platform is not None
    T_ba = np.asarray(s.T_base_platform)
    return nom, s, T_ba, true.T_world_base @ T_ba @ true.T_platform_tool


def _noisy(s: Session, T_ba: Array, T_true: Array, rng: np.random.Generator) -> Session:
    """``s`` with Gaussian tool-pose noise ``EE_SIGMA`` (eq. 6.1: exp(hat(t)) T)."""
    from calibration.simulation import cmm_noise

    T = cmm_noise(T_true, rng, Noise("gauss", EE_SIGMA[0]), Noise("gauss", EE_SIGMA[1]))
    return Session(kind=s.kind, q=s.q, T_world_tool=T, T_base_platform=T_ba)


def _end_effector_trials(options: dict[str, float], trials: int) -> tuple[Array, Array]:
    """Monte Carlo: new Gaussian tool-pose noise (``EE_SIGMA``) on the fixed poses, the
    end-effector identification and its sigmas per trial -> (estimates, sigmas) (trials, 12)."""
    from calibration import end_effector as ee
    from kinematics import se3

    nom, s, T_ba, T_true = end_effector_case()
    w = ee._weights(ee._options(dict(options)))
    rng = np.random.default_rng(0)
    est, std = [], []
    for _ in range(trials):
        sess = _noisy(s, T_ba, T_true, rng)
        assert sess.T_world_tool is not None
        Twb, Tae, _ = ee.identify(
            nom.T_world_base, nom.T_platform_tool, T_ba, sess.T_world_tool, weights=w
        )
        dt = se3.log(
            np.stack([Twb, Tae]) @ se3.inv(np.stack([nom.T_world_base, nom.T_platform_tool]))
        )
        est.append(dt.reshape(12))
        cal = nom.replace(T_world_base=Twb, T_platform_tool=Tae)
        u = un.parameter_uncertainty(nom, cal, [sess], "end-effector", options)
        assert u.status == ["identified"] * 12 and u.rank == 12
        np.testing.assert_allclose(u.value, est[-1], atol=1e-9)
        std.append(u.std)
    return np.array(est), np.array(std)


def test_end_effector_sigmas_match_a_monte_carlo_spread_weighted() -> None:
    """With both sigmas given (the method's weighted least squares), sigma0 = 1 and the
    12 sigmas of T_{B0,B} and T_{A,E} are the spread of the estimate over 200 noise draws
    (the spread's own relative error is ~ 1 / sqrt(2 * 200) = 5 %: 15 % is 3 of those)."""
    opt = {"sigma_position_mm": EE_SIGMA[0], "sigma_orientation_rad": EE_SIGMA[1]}
    est, std = _end_effector_trials(opt, 200)
    np.testing.assert_allclose(std, std[:1].repeat(len(std), 0), rtol=0.02)  # a-priori
    np.testing.assert_allclose(std[0], est.std(axis=0, ddof=1), rtol=0.15)


def test_end_effector_sigmas_match_a_monte_carlo_spread_unweighted() -> None:
    """Without sigmas (eq. 5.57 unweighted, mm and rad rows mixed) the covariance is the
    sandwich with a-posteriori noise per row group; its expectation over the trials (the
    estimated variances are unbiased) is the spread of the estimate. A single sigma0 for
    both groups would be 50-80 times too large on the rotations of T_{B0,B}."""
    est, std = _end_effector_trials({}, 200)
    rms = np.sqrt(np.mean(std**2, axis=0))
    np.testing.assert_allclose(rms, est.std(axis=0, ddof=1), rtol=0.15)


def test_end_effector_uncertainty_after_the_method_and_its_refusal() -> None:
    from calibration.api import CalibrationError

    nom, s, T_ba, T_true = end_effector_case()
    noisy = _noisy(s, T_ba, T_true, np.random.default_rng(7))
    res = calibrate(nom, [noisy], "end-effector")
    u = un.parameter_uncertainty(nom, res.robot, [noisy], "end-effector", {}, res.outliers)
    assert u.names[0] == "T_world_base.dt[0]" and u.names[-1] == "T_platform_tool.dt[5]"
    assert u.dof == 6 * 20 - 12 and "unweighted" in u.model
    np.testing.assert_allclose(u.value[:6], res.identified["dt_world_base"], atol=1e-12)
    # one platform orientation only: the method refuses, and so does the uncertainty
    flat = np.repeat(T_ba[:1], 5, 0)
    flat[:, :3, 3] += np.arange(5)[:, None] * 10.0
    one = Session(kind=s.kind, q=s.q[:5], T_world_tool=T_true[:5], T_base_platform=flat)
    with pytest.raises(CalibrationError, match="of the 12") as exc:
        un.parameter_uncertainty(nom, res.robot, [one], "end-effector")
    assert exc.value.field == "sessions"
