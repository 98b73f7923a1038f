"""Tests of the nonlinear self-calibration model (section 5.3, eqs. 5.10-5.15)."""

from __future__ import annotations

from functools import cache
from typing import Any

import numpy as np
import pytest
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from calibration import nonlinear as nl
from calibration.api import CalibrationError, Cancelled, ProgressEvent, calibrate, methods
from calibration.error_model import (
    ParameterLayout,
    apply,
    identified_errors,
    joint_jacobian,
    leg_end_jacobian,
)
from calibration.session import Session
from calibration.simulation import (
    Noise,
    NoiseModel,
    default_home,
    make_true_robot,
    simulate_session,
    thesis_true_errors,
)
from kinematics import se3
from kinematics.examples import thesis_robot
from kinematics.fk import forward
from kinematics.robot import Robot
from kinematics.se3 import Array
from tests.calibration.result_schema import schema_checked_document


@cache
def _data() -> tuple[Robot, Robot, Session, Session]:
    """Nominal and true (Table 6.1 errors) robot, 60 calibration + 20 held-out poses."""
    nom = thesis_robot()
    true = make_true_robot(nom, thesis_true_errors())
    cal = simulate_session(true, 60, seed=11)
    val = simulate_session(true, 20, seed=12)
    return nom, true, cal, val


@cache
def _ideal_result() -> Any:
    nom, _, cal, _ = _data()
    return calibrate(nom, [cal], "nonlinear")


def _solve_passive(robot: Robot, q: Array, q_start: Array, iters: int = 30) -> Array:
    """Closed-loop FK for the test: passive joints so that the leg-end distances are a_ij.

    Newton on the 3 distance equations with the analytic joint Jacobian of
    ``calibration.error_model`` (independent of the code under test).
    """
    ii, jj, aa = nl.leg_pairs(robot)
    pas = np.flatnonzero(robot.passive_mask)
    q = np.array(q, dtype=float)
    q[:, pas] = q_start[:, pas]
    for _ in range(iters):
        p, Jq = joint_jacobian(robot, q)  # (P, N, 3), (P, N, 3, n)
        d = p[:, ii] - p[:, jj]
        dist = np.linalg.norm(d, axis=-1)
        u = d / dist[..., None]
        Jd = np.einsum("pkc,pkcn->pkn", u, Jq[:, ii] - Jq[:, jj])[:, :, pas]
        q[:, pas] -= np.linalg.solve(Jd, (dist - aa)[..., None])[..., 0]
    return q


# -------------------------------------------------------------------- SE(3)
def test_left_jacobian_matches_expm_finite_differences() -> None:
    rng = np.random.default_rng(0)
    for _ in range(5):
        xi = np.concatenate([rng.uniform(-5, 5, 3), rng.uniform(-1.2, 1.2, 3)])
        J = nl.left_jacobian(xi)
        E0 = scipy.linalg.expm(se3.hat(xi))
        h = 1e-6
        Jn = np.empty((6, 6))
        for k in range(6):
            d = np.zeros(6)
            d[k] = h
            Ep = scipy.linalg.expm(se3.hat(xi + d)) @ np.linalg.inv(E0)
            Em = scipy.linalg.expm(se3.hat(xi - d)) @ np.linalg.inv(E0)
            Jn[:, k] = (
                se3.vee(scipy.linalg.logm(Ep).real) - se3.vee(scipy.linalg.logm(Em).real)
            ) / (2 * h)
        np.testing.assert_allclose(J, Jn, atol=1e-7)


def test_left_jacobian_small_angle_and_identity() -> None:
    np.testing.assert_allclose(nl.left_jacobian(np.zeros(6)), np.eye(6), atol=0)
    xi = np.array([1.0, -2.0, 0.5, 1e-9, 0.0, 0.0])
    J = nl.left_jacobian(xi)
    # first order: I + ad/2
    np.testing.assert_allclose(J, np.eye(6) + 0.5 * nl.ad(xi), atol=1e-8)


# ------------------------------------------------------------------- model
def test_parameter_count_and_gauge_dimension_of_thesis_robot() -> None:
    nom = thesis_robot()
    assert nl.layout_for(nom, free_distances=False).n_params == 63
    assert nl.expected_gauge_dim(nom, free_distances=False) == 24  # 6 base + 2 x 9 dyads
    # identified distances: + 9 platform-point errors, + 6 platform rigid motion + 1 scale
    assert nl.layout_for(nom).n_params == 72
    assert nl.expected_gauge_dim(nom) == 31
    assert nl.observable_count(nom) == (41, 3)


def test_analytic_jacobian_matches_finite_differences() -> None:
    nom, _, cal, _ = _data()
    rng = np.random.default_rng(3)
    x = rng.normal(0.0, 1.0, 72) * np.tile([1, 1, 1, 0.01, 0.01, 0.01], 12)[:72]
    x[63:] = rng.normal(0.0, 2.0, 9)  # platform points (identified distances)
    q = cal.q[:15]
    _, J = nl.distance_residuals(nom, x, q, jacobian=True)
    assert J is not None
    h = 1e-6
    Jn = np.empty_like(J)
    for k in range(72):
        d = np.zeros(72)
        d[k] = h
        rp, _ = nl.distance_residuals(nom, x + d, q)
        rm, _ = nl.distance_residuals(nom, x - d, q)
        Jn[:, k] = (rp - rm).ravel() / (2 * h)
    np.testing.assert_allclose(J, Jn, atol=1e-6 * np.abs(J).max())


def test_jacobian_at_nominal_matches_error_model() -> None:
    nom, _, cal, _ = _data()
    p, Je = leg_end_jacobian(nom, cal.q[:10])
    pm, jl = nl.leg_ends(nom, np.zeros(63), cal.q[:10], jacobian=True)
    assert jl is not None
    np.testing.assert_allclose(pm, p, atol=1e-9)
    lay = nl.layout_for(nom)
    for i in range(3):
        s0 = lay.dyad_slice(i, 0).start
        np.testing.assert_allclose(jl[i][:, :, :18], Je[:, i, :, s0 : s0 + 18], atol=1e-9)
        np.testing.assert_allclose(jl[i][:, :, 18:], Je[:, i, :, lay.leg_end_slice(i)], atol=1e-9)


def test_leg_ends_with_errors_equal_robot_with_errors_applied() -> None:
    nom, _, cal, _ = _data()
    x = np.random.default_rng(4).normal(0, 0.01, 63)
    p, _ = nl.leg_ends(nom, x, cal.q)
    np.testing.assert_allclose(p, apply(nom, x).leg_end_positions(cal.q), atol=1e-9)


def test_rank_and_gauge_directions() -> None:
    nom, _, cal, _ = _data()
    _, J = nl.distance_residuals(nom, np.zeros(63), cal.q, jacobian=True)
    assert J is not None
    s = np.linalg.svd(J, compute_uv=False)
    assert int(np.sum(s > 1e-9 * s[0])) == 63 - 24
    lay = nl.layout_for(nom)
    # a rigid motion of the base: the same left twist on every leg's first dyad
    xi = np.array([1.0, -2.0, 0.5, 0.01, 0.02, -0.03])
    v = np.zeros(63)
    for i in range(3):
        v[lay.dyad_slice(i, 0)] = xi
    assert np.abs(J @ v).max() < 1e-9 * np.abs(J).max()
    # a motion X commuting with joint 11 (rotation about / slide along its axis), moved
    # from dyad 11's T0 into dyad 12's: T0 X exp(s q) X^-1 T0' = T0 exp(s q) T0'
    T0 = nom.legs[0].dyads[0].T0
    s11 = nom.legs[0].dyads[0].twist  # joint 11's unit twist, its own frame
    for gen in (s11, np.concatenate([s11[3:], np.zeros(3)])):  # rotation, slide
        w = np.zeros(63)
        w[lay.dyad_slice(0, 0)] = se3.adjoint(T0) @ gen  # T0 exp(g) = exp(Ad(T0) g) T0
        w[lay.dyad_slice(0, 1)] = -gen
        assert np.abs(J @ w).max() < 1e-9 * np.abs(J).max()


# -------------------------------------------------------------------- ideal
def test_registered() -> None:
    assert "nonlinear" in methods()


def test_ideal_data_predicts_held_out_passive_angles() -> None:
    nom, _, _, val = _data()
    res = _ideal_result()
    qt = val.meta["q_true"]
    pas = nom.passive_mask
    # start the closed loop 0.05 rad away from the truth
    start = qt.copy()
    start[:, pas] += 0.05
    q_pred = _solve_passive(res.robot, val.q, start)
    err = np.abs(q_pred[:, pas] - qt[:, pas]).max()
    assert err <= 1e-9
    # the nominal model predicts them badly (the errors are observable)
    q_nom = _solve_passive(nom, val.q, start)
    assert np.abs(q_nom[:, pas] - qt[:, pas]).max() > 1e-3
    # eq. 5.34 on the held-out poses
    assert nl.mean_distance_error(res.robot, val.q) <= 1e-9
    assert nl.mean_distance_error(nom, val.q) > 10.0


def test_held_out_passive_angles_by_numerical_fk() -> None:
    """Same judgement through kinematics.fk.forward, started at the home pose."""
    nom, _, _, val = _data()
    res = _ideal_result()
    _, q_home = default_home(nom)
    act, pas = nom.actuated_mask, nom.passive_mask
    fk = forward(res.robot, val.q[:, act], q_passive0=q_home[pas], tol=1e-12)
    assert bool(np.all(fk.converged))
    assert np.abs(fk.q[:, pas] - val.meta["q_true"][:, pas]).max() <= 1e-9
    fk_nom = forward(nom, val.q[:, act], q_passive0=q_home[pas])
    assert np.nanmax(np.abs(fk_nom.q[:, pas] - val.meta["q_true"][:, pas])) > 1e-3


def test_ideal_result_fields() -> None:
    res = _ideal_result()
    nom = thesis_robot()
    m = res.metrics["calibration"]
    assert m["before"][nl.METRIC] > 10.0 and m["after"][nl.METRIC] < 1e-9
    assert res.metrics["validation"] == {}
    d = res.diagnostics
    assert d["rank"] == 41 and d["expected_rank"] == 41 and d["gauge_dimension"] == 31
    assert d["status"] == "converged" and d["distances"] == "identify"
    assert len(d["singular_values"]) == 72
    assert np.isfinite(d["condition_number"]) and d["condition_number"] > 1
    assert res.outliers == []
    assert res.residuals.shape == (60,) and res.residuals.max() < 1e-9
    assert len(res.identified["dt"]) == 3 and len(res.identified["dt"][0]) == 3
    # identified = log(T0_c T0_n^-1), consistent with the calibrated robot
    dt = np.array(res.identified["dt"][1][2])
    T0c = res.robot.legs[1].dyads[2].T0
    np.testing.assert_allclose(se3.exp(dt) @ nom.legs[1].dyads[2].T0, T0c, atol=1e-12)
    # history: one event per iteration, decreasing to the floor
    vals = [e.value for e in res.history]
    assert res.history[0].metric == nl.METRIC
    assert [e.iteration for e in res.history] == list(range(len(vals)))
    assert vals[0] > 10 and vals[-1] < 1e-9
    assert res.timings["identification_s"] > 0
    # tool and base transforms untouched by self-calibration
    np.testing.assert_array_equal(res.robot.T_world_base, nom.T_world_base)


def test_identified_errors_have_no_gauge_component() -> None:
    """Off the scale, the update has no component along the structural gauge (the null
    space of the nominal Jacobian) in the metric ``|M dx|`` (1 rad counted as the median
    link length); the scale is fixed by the nominal perimeter."""
    nom, _, cal, _ = _data()
    res = _ideal_result()
    lay = ParameterLayout.for_robot(nom, platform_points=True)
    x = lay.pack(identified_errors(res.robot, nom))
    _, J = nl.distance_residuals(nom, np.zeros(72), cal.q, jacobian=True)
    assert J is not None
    sv = np.linalg.svd(J, compute_uv=False)
    # 41 directions seen, the scale only through the nominal model's misfit, 30 not at all
    assert sv[40] > 1e-6 * sv[0] and sv[41] > 1e-9 * sv[0] and sv[42] < 1e-12 * sv[0]
    M = nl.metric(nom, lay)
    assert M.max() > 100 and M.min() == 1.0  # rad x L, L = median link length (mm)
    # the null space in the metric coordinates M x: the 30 smallest of J diag(1/M)
    sm, Vt = np.linalg.svd(J / M, full_matrices=True)[1:]
    assert sm[42] < 1e-12 * sm[0]
    null = Vt[42:] * M  # rows: n with n . (M x) = 0 for the metric-orthogonal update x
    # the scale direction at the solution, by central differences of an exact scaling
    h = 1e-6
    s_x = (
        lay.pack(identified_errors(nl.scaled_robot(res.robot, 1 + h), nom))
        - lay.pack(identified_errors(nl.scaled_robot(res.robot, 1 - h), nom))
    ) / (2 * h)
    g, c = null @ x, null @ s_x
    off_scale = g - c * (g @ c) / (c @ c)
    assert np.abs(off_scale).max() < 1e-9 * np.linalg.norm(x)
    assert abs(np.sum(res.robot.distances) - np.sum(nom.distances)) < 1e-9  # scale fixed
    assert res.robot.leg_end_distances is None  # the distances follow the platform points


def test_true_errors_recovered_up_to_gauge() -> None:
    """The calibrated leg ends equal the true ones up to one rigid motion of the base."""
    _, true, _, val = _data()
    res = _ideal_result()
    pc = res.robot.leg_end_positions(val.meta["q_true"]).reshape(-1, 3)
    pt = true.leg_end_positions(val.meta["q_true"]).reshape(-1, 3)
    # Kabsch fit pc -> pt
    cc, ct = pc.mean(0), pt.mean(0)
    U, _, Vt = np.linalg.svd((pc - cc).T @ (pt - ct))
    D = np.diag([1, 1, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    assert np.abs((pc - cc) @ R.T + ct - pt).max() < 1e-8


# -------------------------------------------------------------------- noise
def test_encoder_noise_improves_by_an_order_of_magnitude() -> None:
    nom = thesis_robot()
    true = make_true_robot(nom, thesis_true_errors())
    noise = NoiseModel(passive=Noise("uniform", 0.002))
    cal = simulate_session(true, 60, seed=21, noise=noise)
    val = simulate_session(true, 40, seed=22, noise=noise)
    res = calibrate(nom, [cal], "nonlinear", {"validation": [val]})
    v = {k: d[nl.METRIC] for k, d in res.metrics["validation"].items()}
    # thesis Fig. 6.4: from about 25 mm to about 0.5 mm; 0.002 rad on a ~300 mm lever
    assert v["before"] > 10.0
    assert v["after"] < 0.05 * v["before"]
    assert v["after"] < 1.0


def test_robust_loss_and_outlier_flags() -> None:
    nom, _, cal, val = _data()
    q = cal.q.copy()
    bad = [5, 17, 40]
    q[bad, 1] += 0.2  # passive encoder glitch on leg 1
    s = Session("self-calibration", q)
    for opts in ({}, {"loss": "soft_l1", "f_scale": 0.1}, {"loss": "huber"}):
        res = calibrate(nom, [s], "nonlinear", opts)
        assert res.outliers == bad, opts
        assert res.residuals[bad].min() > 1.0  # still large at the solution
        assert np.delete(res.residuals, bad).max() < 1e-8
        assert nl.mean_distance_error(res.robot, val.q) < 1e-8
    # without removal the robust fit is still pulled off: flagged, or refused as degenerate
    try:
        res2 = calibrate(nom, [s], "nonlinear", {"loss": "soft_l1", "remove_outliers": False})
    except CalibrationError as exc:
        assert exc.field == "robot" and "degenerate" in str(exc)
    else:
        assert res2.outliers == bad
        assert nl.mean_distance_error(res2.robot, val.q) > 1e-6
    # outlier_k = 0 disables the flags
    res3 = calibrate(nom, [cal], "nonlinear", {"outlier_k": 0})
    assert res3.outliers == []
    # plain least squares with the glitches kept runs away and is refused
    with pytest.raises(CalibrationError, match="diverged") as ei:
        calibrate(nom, [s], "nonlinear", {"remove_outliers": False})
    assert ei.value.field == "result"


# ------------------------------------------------------------- progress
def test_progress_and_cancel() -> None:
    nom, _, cal, _ = _data()
    seen: list[ProgressEvent] = []

    def cb(e: ProgressEvent) -> bool:
        seen.append(e)
        return e.iteration < 2

    with pytest.raises(Cancelled):
        calibrate(nom, [cal], "nonlinear", progress=cb)
    assert [e.iteration for e in seen] == [0, 1, 2]
    assert all(e.method == "nonlinear" and e.metric == nl.METRIC for e in seen)
    assert seen[1].value < seen[0].value


# ------------------------------------------------------------ bad input
def test_too_few_poses() -> None:
    nom, _, cal, _ = _data()
    with pytest.raises(CalibrationError) as ei:
        calibrate(nom, [cal.subset(slice(0, 5))], "nonlinear")
    assert ei.value.field == "sessions" and "at least 14 poses" in str(ei.value)
    with pytest.raises(CalibrationError, match="at least 13 poses"):  # nominal distances
        calibrate(nom, [cal.subset(slice(0, 5))], "nonlinear", {"distances": "nominal"})


def test_nan_and_wrong_count_name_the_field() -> None:
    nom, _, cal, _ = _data()
    q = cal.q.copy()
    q[7, 3] = np.nan
    with pytest.raises(CalibrationError) as ei:
        calibrate(nom, [cal, Session("self-calibration", q)], "nonlinear")
    assert ei.value.field == "sessions[1].joint_values" and "pose 7" in str(ei.value)
    with pytest.raises(CalibrationError) as ei:
        calibrate(nom, [Session("self-calibration", cal.q[:, :8])], "nonlinear")
    assert ei.value.field == "sessions[0].joint_values" and "(poses, 9)" in str(ei.value)


def test_bad_options() -> None:
    nom, _, cal, _ = _data()
    for opts, fld in (
        ({"loss": "l3"}, "options.loss"),
        ({"frobnicate": 1}, "options.frobnicate"),
        ({"max_iterations": 0}, "options.max_iterations"),
        ({"f_scale": -1.0}, "options.f_scale"),
        ({"outlier_k": float("nan")}, "options.outlier_k"),
    ):
        with pytest.raises(CalibrationError) as ei:
            calibrate(nom, [cal], "nonlinear", opts)
        assert ei.value.field == fld


def test_degenerate_identical_poses() -> None:
    nom, _, cal, _ = _data()
    q = np.repeat(cal.q[:1], 60, axis=0)
    with pytest.raises(CalibrationError) as ei:
        calibrate(nom, [Session("self-calibration", q)], "nonlinear")
    assert ei.value.field == "sessions" and "excite only" in str(ei.value)


def test_refuses_diverged_and_collapsed_solutions() -> None:
    nom, _, cal, _ = _data()
    lay = nl.layout_for(nom)
    opt = nl._options({})
    x = np.zeros(63)
    # shrink the 260 mm link of leg 2 (dyad 3 offset) to 5 mm, within the translation limit
    x[lay.dyad_slice(1, 2)] = [-255.0, 0, 0, 0, 0, 0]
    r, _ = nl.distance_residuals(nom, x, cal.q)
    sol = nl._Solution(x, r, 1, 1, 1, "", 0.0, np.ones(1), 39, 1.0)
    with pytest.raises(CalibrationError, match="shrinks the link of dyad 3 of leg 2"):
        nl._check_solution(nom, sol, {**opt, "max_translation_mm": 1000.0})
    with pytest.raises(CalibrationError, match="diverged"):
        nl._check_solution(nom, sol, opt)
    x2 = np.zeros(63)
    x2[lay.dyad_slice(2, 0)] = [0, 0, 0, 0.0, 0.9, 0.0]
    sol2 = nl._Solution(x2, r, 1, 1, 1, "", 0.0, np.ones(1), 39, 1.0)
    with pytest.raises(CalibrationError, match=r"rotated by 0\.9 rad"):
        nl._check_solution(nom, sol2, opt)


def test_data_of_another_robot_are_refused() -> None:
    """Readings taken on the thesis robot, fitted to a model with a 100 mm elbow link."""
    from dataclasses import replace

    nom, _, cal, _ = _data()
    legs = list(nom.legs)
    d = legs[0].dyads[2]
    T0 = d.T0.copy()
    T0[:3, 3] *= 100.0 / np.linalg.norm(T0[:3, 3])
    legs[0] = replace(legs[0], dyads=(*legs[0].dyads[:2], replace(d, T0=T0)))
    wrong = nom.replace(legs=tuple(legs))
    with pytest.raises(CalibrationError) as ei:
        calibrate(wrong, [cal], "nonlinear")
    assert ei.value.field in ("result", "robot")
    assert any(w in str(ei.value) for w in ("diverged", "shrinks", "degenerate"))


def test_result_document_is_schema_valid() -> None:
    from calibration.result import from_result_document

    res = _ideal_result()
    doc = schema_checked_document(res, "nonlinear")
    back = from_result_document(doc)
    np.testing.assert_allclose(back.legs[2].dyads[1].T0, res.robot.legs[2].dyads[1].T0, atol=0)


@pytest.mark.parametrize("robot_name", ["thesis", "section44"])
@pytest.mark.parametrize("seed", [0, 1])
def test_random_errors_and_another_robot(robot_name: str, seed: int) -> None:
    """Random errors of Table 6.1's magnitudes, also on the section 4.4 robot."""
    from calibration.simulation import random_true_errors
    from kinematics.examples import section44_robot

    nom = thesis_robot() if robot_name == "thesis" else section44_robot()
    true = make_true_robot(nom, random_true_errors(nom, seed))
    cal = simulate_session(true, 60, seed=100 + seed)
    val = simulate_session(true, 20, seed=200 + seed)
    res = calibrate(nom, [cal], "nonlinear")
    assert res.diagnostics["rank"] == res.diagnostics["expected_rank"] == 41
    assert nl.mean_distance_error(nom, val.q) > 1.0
    assert nl.mean_distance_error(res.robot, val.q) <= 1e-9
    pas = nom.passive_mask
    qt = val.meta["q_true"]
    start = qt.copy()
    start[:, pas] += 0.05
    q_pred = _solve_passive(res.robot, val.q, start)
    assert np.abs(q_pred[:, pas] - qt[:, pas]).max() <= 1e-9


@settings(max_examples=40, deadline=None)
@given(
    v=hnp.arrays(np.float64, 3, elements=st.floats(-50, 50)),
    w=hnp.arrays(np.float64, 3, elements=st.floats(-2.0, 2.0)),
    d=hnp.arrays(np.float64, 6, elements=st.floats(-1, 1)),
)
def test_left_jacobian_property(v: Array, w: Array, d: Array) -> None:
    """exp(hat(xi + h d)) exp(hat(xi))^-1 = exp(hat(h J_l(xi) d)) + O(h^2)."""
    xi = np.concatenate([v, w])
    h = 1e-5
    lhs = se3.exp(xi + h * d) @ se3.inv(se3.exp(xi))
    rhs = se3.exp(h * nl.left_jacobian(xi) @ d)
    scale = 1.0 + np.linalg.norm(v)
    assert np.abs(lhs - rhs).max() < 1e-8 * scale


def test_sessions_are_concatenated() -> None:
    nom, _, cal, _ = _data()
    one = calibrate(nom, [cal], "nonlinear")
    two = calibrate(nom, [cal.subset(slice(0, 25)), cal.subset(slice(25, 60))], "nonlinear")
    np.testing.assert_allclose(
        two.robot.legs[1].dyads[1].T0, one.robot.legs[1].dyads[1].T0, atol=1e-9
    )
    assert two.residuals.shape == (60,)
