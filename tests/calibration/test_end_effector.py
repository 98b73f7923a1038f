"""Tests of the end-effector calibration (section 5.6, eqs. 5.50-5.62, Fig. 5.7)."""

from __future__ import annotations

import itertools
from functools import cache
from typing import Any

import numpy as np
import pytest
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from scipy.spatial.transform import Rotation

from calibration import end_effector as ee
from calibration.api import CalibrationError, Cancelled, ProgressEvent, calibrate, methods
from calibration.session import Session
from calibration.simulation import (
    Noise,
    NoiseModel,
    make_true_robot,
    simulate_session,
    thesis_true_errors,
)
from kinematics import se3
from kinematics.examples import thesis_errors, thesis_robot
from kinematics.robot import Robot
from tests.calibration.result_schema import schema_checked_document

ERR = thesis_errors()
DT_WB = np.array(ERR["dt_world_base"])  # Table 6.2
DT_AE = np.array(ERR["dt_platform_tool"])


@cache
def _robots() -> tuple[Robot, Robot, Robot]:
    """Nominal, true, and the 'self-calibrated' robot (true legs, nominal T_{B0,B}, T_{A,E})."""
    nom = thesis_robot()
    true = make_true_robot(nom, thesis_true_errors())
    selfcal = true.replace(T_world_base=nom.T_world_base, T_platform_tool=nom.T_platform_tool)
    return nom, true, selfcal


@cache
def _sessions(noise: bool = False) -> tuple[Session, Session]:
    _, true, _ = _robots()
    nm = (
        NoiseModel(cmm_position=Noise("uniform", 1.0), cmm_orientation=Noise("uniform", 0.001))
        if noise
        else None
    )
    cal = simulate_session(
        true, 50, seed=41, kind="end-effector", noise=nm, known_platform_poses=True
    )
    val = simulate_session(
        true, 50, seed=42, kind="end-effector", noise=nm, known_platform_poses=True
    )
    return cal, val


def test_registered() -> None:
    assert "end-effector" in methods()


# ------------------------------------------------------------------ model
def test_linearisation_matches_finite_differences() -> None:
    """d log(T(d) T^-1)^vee / d(d_wb, d_ae) at 0 is [I, Ad(T_{B0,A})] (eqs. 5.53-5.55)."""
    nom, _, _ = _robots()
    cal, _ = _sessions()
    T_ba = cal.T_base_platform
    assert T_ba is not None
    Twb, Tae = nom.T_world_base, nom.T_platform_tool
    for k in range(3):
        T0 = Twb @ T_ba[k] @ Tae
        J = np.hstack([np.eye(6), se3.adjoint(Twb @ T_ba[k])])
        h = 1e-6
        Jn = np.empty((6, 12))
        for c in range(12):
            d = np.zeros(12)
            d[c] = h

            def y(
                s: float, d: np.ndarray = d, Tk: np.ndarray = T_ba[k], T0: np.ndarray = T0
            ) -> np.ndarray:
                Ewb = scipy.linalg.expm(se3.hat(s * d[:6]))
                Eae = scipy.linalg.expm(se3.hat(s * d[6:]))
                T = Ewb @ Twb @ Tk @ Eae @ Tae
                return se3.vee(scipy.linalg.logm(T @ np.linalg.inv(T0)).real)

            Jn[:, c] = (y(1.0) - y(-1.0)) / (2 * h)
        np.testing.assert_allclose(J, Jn, atol=1e-6 * np.abs(J).max())


def test_deviation_measures_match_scipy_and_logm() -> None:
    rng = np.random.default_rng(5)
    Ta = se3.make_transform(
        Rotation.random(8, random_state=1).as_matrix(), rng.normal(0, 50, (8, 3))
    )
    Tc = se3.exp(rng.normal(0, 0.05, (8, 6))) @ Ta
    rot, pos = ee.deviations(Ta, Tc)
    for k in range(8):
        RaRc = Ta[k, :3, :3] @ Tc[k, :3, :3].T
        # eq. 5.61 as printed: Frobenius norm of the skew-symmetric log
        assert rot[k] == pytest.approx(np.linalg.norm(scipy.linalg.logm(RaRc).real), rel=1e-9)
        ang = Rotation.from_matrix(RaRc).magnitude()
        assert rot[k] == pytest.approx(np.sqrt(2) * ang, rel=1e-12)
        assert pos[k] == pytest.approx(np.linalg.norm(Ta[k, :3, 3] - Tc[k, :3, 3]), rel=1e-12)
    m = ee.mean_deviations(Ta, Tc)
    assert m[ee.POS_METRIC] == pytest.approx(pos.mean())
    assert m[ee.ROT_METRIC] == pytest.approx(rot.mean())


def test_fast_log_matches_se3_log_and_logm() -> None:
    rng = np.random.default_rng(7)
    angles = np.array([0.0, 1e-12, 1e-7, 1e-4, 0.02, 0.5, 1.5, 2.9, 3.05, np.pi - 1e-6])
    axes = rng.normal(size=(angles.size, 3))
    axes /= np.linalg.norm(axes, axis=1)[:, None]
    xi = np.concatenate([rng.normal(0, 100, (angles.size, 3)), axes * angles[:, None]], axis=1)
    T = se3.exp(xi)
    for k in range(angles.size):  # one at a time (the fallback is per batch)
        y = ee._log_fast(T[k : k + 1])[0]
        np.testing.assert_allclose(y, se3.log(T[k]), atol=1e-9, rtol=1e-9)
        if angles[k] < 3.0:
            np.testing.assert_allclose(
                y, se3.vee(scipy.linalg.logm(T[k]).real), atol=1e-7, rtol=1e-8
            )
    small = T[angles < 3.0]
    np.testing.assert_allclose(ee._log_fast(small), se3.log(small), atol=1e-9)


# ------------------------------------------------------------------ ideal
def test_ideal_given_platform_poses_recover_table_6_2() -> None:
    nom, _, _ = _robots()
    cal, val = _sessions()
    res = calibrate(nom, [cal], "end-effector", {"validation": [val]})
    assert np.abs(np.array(res.identified["dt_world_base"]) - DT_WB).max() <= 1e-9
    assert np.abs(np.array(res.identified["dt_platform_tool"]) - DT_AE).max() <= 1e-9
    # Table 6.3, calibrated T_{A,E}, to the printed digits
    Tae = res.robot.T_platform_tool
    assert Tae[:3, 3] == pytest.approx([8.08728, -3.90732, 201.82], abs=5e-5)
    assert Tae[0, 0] == pytest.approx(0.9991, abs=5e-5)
    assert Tae[1, 0] == pytest.approx(0.0304364, abs=5e-8)
    assert Tae[0, 1] == pytest.approx(-0.0295366, abs=5e-8)
    # legs untouched
    np.testing.assert_array_equal(res.robot.legs[0].dyads[0].T0, nom.legs[0].dyads[0].T0)
    for part in ("calibration", "validation"):
        m = res.metrics[part]
        assert m["before"][ee.POS_METRIC] > 20.0  # thesis: 24.275 mm
        assert m["after"][ee.POS_METRIC] < 1e-9
        assert m["after"][ee.ROT_METRIC] < 1e-12
    d = res.diagnostics
    assert d["status"] == "converged" and d["rank"] == 12 and d["platform_poses"] == "given"
    assert d["iterations"] <= 8
    assert res.outliers == [] and res.residuals.shape == (50,)
    # convergence history (Fig. 6.9a): position deviation falls to ~0
    pos = [e.value for e in res.history if e.metric == ee.POS_METRIC]
    assert pos[0] > 20 and pos[-1] < 1e-9
    assert all(b <= a for a, b in itertools.pairwise(pos))


def test_three_poses_suffice_without_noise() -> None:
    """Section 6.1.4: three poses are the lower bound with perfect data."""
    nom, _, _ = _robots()
    cal, _ = _sessions()
    res = calibrate(nom, [cal.subset(slice(0, 3))], "end-effector")
    assert np.abs(np.array(res.identified["dt_world_base"]) - DT_WB).max() <= 1e-9
    assert np.abs(np.array(res.identified["dt_platform_tool"]) - DT_AE).max() <= 1e-9


def test_ideal_from_joint_readings_of_self_calibrated_robot() -> None:
    """Platform poses from forward_sensor of the (exactly) self-calibrated robot."""
    nom, _, selfcal = _robots()
    cal, _ = _sessions()
    s = Session("end-effector", cal.q, T_world_tool=cal.T_world_tool)
    res = calibrate(selfcal, [s], "end-effector")
    assert res.diagnostics["platform_poses"] == "forward_sensor"
    assert res.diagnostics["platform_fit_residual_mm"]["max"] < 1e-9
    assert res.diagnostics["warnings"] == []
    assert np.abs(np.array(res.identified["dt_world_base"]) - DT_WB).max() <= 1e-9
    assert np.abs(np.array(res.identified["dt_platform_tool"]) - DT_AE).max() <= 1e-9
    np.testing.assert_allclose(res.robot.T_world_base, se3.exp(DT_WB) @ nom.T_world_base, atol=1e-9)


def test_identify_core_matches_method() -> None:
    nom, _, _ = _robots()
    cal, _ = _sessions()
    assert cal.T_base_platform is not None and cal.T_world_tool is not None
    Twb, Tae, diag = ee.identify(
        nom.T_world_base, nom.T_platform_tool, cal.T_base_platform, cal.T_world_tool
    )
    np.testing.assert_allclose(Twb, se3.exp(DT_WB) @ nom.T_world_base, atol=1e-10)
    np.testing.assert_allclose(Tae, se3.exp(DT_AE) @ nom.T_platform_tool, atol=1e-10)
    assert diag["step_norm"] < 1e-12


# ------------------------------------------------------------------ noise
def test_cmm_noise_deviations_at_noise_level() -> None:
    """Eq. 6.1 noise (+-1 mm, +-0.001 rad): held-out deviations at the noise level."""
    nom, _, _ = _robots()
    cal, val = _sessions(noise=True)
    res = calibrate(nom, [cal], "end-effector", {"validation": [val]})
    v = res.metrics["validation"]
    # uniform +-1 mm per axis: |noise| ~ 1 mm; plus 0.001 rad at the tool
    assert v["before"][ee.POS_METRIC] > 20.0
    assert v["after"][ee.POS_METRIC] < 1.5
    assert v["after"][ee.ROT_METRIC] < 3e-3
    dwb = np.array(res.identified["dt_world_base"])
    dae = np.array(res.identified["dt_platform_tool"])
    assert np.abs(dwb[:3] - DT_WB[:3]).max() < 1.0 and np.abs(dwb[3:] - DT_WB[3:]).max() < 2e-3
    assert np.abs(dae[:3] - DT_AE[:3]).max() < 1.0 and np.abs(dae[3:] - DT_AE[3:]).max() < 2e-3
    assert res.outliers == []


def test_outlier_pose_flagged_and_left_out() -> None:
    nom, _, _ = _robots()
    cal, _ = _sessions()
    assert cal.T_world_tool is not None
    Tm = cal.T_world_tool.copy()
    bad = [4, 30]
    Tm[bad, :3, 3] += 20.0  # a misread CMM pose
    s = Session("end-effector", cal.q, T_world_tool=Tm, T_base_platform=cal.T_base_platform)
    res = calibrate(nom, [s], "end-effector")
    assert res.outliers == bad
    assert np.abs(np.array(res.identified["dt_world_base"]) - DT_WB).max() <= 1e-9
    assert res.residuals[bad].min() > 10.0
    res2 = calibrate(nom, [s], "end-effector", {"remove_outliers": False})
    assert res2.outliers == bad
    assert np.abs(np.array(res2.identified["dt_world_base"]) - DT_WB).max() > 1e-3


# --------------------------------------------------------------- progress
def test_progress_and_cancel() -> None:
    nom, _, _ = _robots()
    cal, _ = _sessions()
    seen: list[ProgressEvent] = []

    def cb(e: ProgressEvent) -> bool:
        seen.append(e)
        return not (e.iteration == 1 and e.metric == ee.ROT_METRIC)

    with pytest.raises(Cancelled):
        calibrate(nom, [cal], "end-effector", progress=cb)
    assert [(e.iteration, e.metric) for e in seen] == [
        (0, ee.POS_METRIC),
        (0, ee.ROT_METRIC),
        (1, ee.POS_METRIC),
        (1, ee.ROT_METRIC),
    ]
    assert all(e.method == "end-effector" for e in seen)


# -------------------------------------------------------------- bad input
def _refused(
    nom: Robot, sessions: list[Session], options: dict[str, Any] | None = None
) -> CalibrationError:
    """The error the end-effector method raises for ``sessions``."""
    with pytest.raises(CalibrationError) as ei:
        calibrate(nom, sessions, "end-effector", options)
    return ei.value


def test_missing_and_bad_tool_poses_name_the_field() -> None:
    nom, _, _ = _robots()
    cal, _ = _sessions()
    assert cal.T_world_tool is not None
    err = _refused(nom, [Session("end-effector", cal.q)])
    assert err.field == "sessions[0].T_world_tool" and "missing" in str(err)
    Tm = cal.T_world_tool.copy()
    Tm[3, 0, 0] = np.nan
    s = Session("end-effector", cal.q, T_world_tool=Tm, T_base_platform=cal.T_base_platform)
    err = _refused(nom, [cal, s])
    assert err.field == "sessions[1].T_world_tool[3]" and "NaN" in str(err)
    Tm = cal.T_world_tool.copy()
    Tm[6, :3, :3] *= 1.1  # not a rotation
    s = Session("end-effector", cal.q, T_world_tool=Tm, T_base_platform=cal.T_base_platform)
    err = _refused(nom, [s])
    assert err.field == "sessions[0].T_world_tool[6]" and "orthonormal" in str(err)
    s = Session(
        "end-effector",
        cal.q,
        T_world_tool=cal.T_world_tool[:-1],
        T_base_platform=cal.T_base_platform,
    )
    err = _refused(nom, [s])
    assert err.field == "sessions[0].T_world_tool" and "(50, 4, 4)" in str(err)


def test_bad_joint_readings_name_the_field() -> None:
    nom, _, _ = _robots()
    cal, _ = _sessions()
    q = cal.q.copy()
    q[2, 4] = np.inf
    err = _refused(nom, [Session("end-effector", q, T_world_tool=cal.T_world_tool)])
    assert err.field == "sessions[0].joint_values" and "pose 2" in str(err)
    err = _refused(nom, [Session("end-effector", q[:, :7], T_world_tool=cal.T_world_tool)])
    assert err.field == "sessions[0].joint_values"


def test_too_few_and_degenerate_poses() -> None:
    nom, _, _ = _robots()
    cal, _ = _sessions()
    err = _refused(nom, [cal.subset(slice(0, 2))])
    assert err.field == "sessions" and "at least 3" in str(err)
    # all platform poses with the same orientation: T_{A,E} rotation vs T_{B0,B}
    # translation cannot be told apart
    assert cal.T_base_platform is not None
    T_ba = cal.T_base_platform.copy()
    T_ba[:, :3, :3] = T_ba[0, :3, :3]
    _, true, _ = _robots()
    Tm = true.T_world_base @ T_ba @ true.T_platform_tool
    s = Session("end-effector", cal.q, T_world_tool=Tm, T_base_platform=T_ba)
    err = _refused(nom, [s])
    assert err.field == "sessions" and "different platform orientations" in str(err)


def test_bad_options() -> None:
    nom, _, _ = _robots()
    cal, _ = _sessions()
    for opts, fld in (
        ({"tol": 0}, "options.tol"),
        ({"max_iterations": 2.5}, "options.max_iterations"),
        ({"speed": "fast"}, "options.speed"),
        ({"outlier_k": -1}, "options.outlier_k"),
        ({"sigma_position_mm": 0.5}, "options.sigma_orientation_rad"),
        ({"sigma_position_mm": -1, "sigma_orientation_rad": 1e-3}, "options.sigma_position_mm"),
    ):
        err = _refused(nom, [cal], opts)
        assert err.field == fld


def test_chain_nonlinear_then_end_effector_predicts_held_out_tool_poses() -> None:
    """Section 5.1's scheme: self-calibrate, then end-effector from joint readings only."""
    nom, true, _ = _robots()
    selfcal = simulate_session(true, 60, seed=43)
    res = calibrate(nom, [selfcal], "nonlinear")
    cal, val = _sessions()
    s = Session("end-effector", cal.q, T_world_tool=cal.T_world_tool)
    v = Session("end-effector", val.q, T_world_tool=val.T_world_tool)
    out = calibrate(res.robot, [s], "end-effector", {"validation": [v]})
    m = out.metrics["validation"]
    assert m["before"][ee.POS_METRIC] > 1.0
    assert m["after"][ee.POS_METRIC] < 1e-8
    assert m["after"][ee.ROT_METRIC] < 1e-10


def test_result_document_is_schema_valid() -> None:
    from calibration.result import from_result_document

    nom, _, _ = _robots()
    cal, _ = _sessions()
    res = calibrate(nom, [cal], "end-effector")
    doc = schema_checked_document(res, "end-effector")
    back = from_result_document(doc)
    np.testing.assert_allclose(back.T_platform_tool, res.robot.T_platform_tool, atol=0)


@settings(max_examples=50, deadline=None)
@given(
    v=hnp.arrays(np.float64, 3, elements=st.floats(-500, 500)),
    axis=hnp.arrays(np.float64, 3, elements=st.floats(-1, 1)),
    angle=st.floats(0.0, 3.1),
)
def test_fast_log_round_trip(v: np.ndarray, axis: np.ndarray, angle: float) -> None:
    n = np.linalg.norm(axis)
    w = axis / n * angle if n > 1e-6 else np.zeros(3)
    T = se3.exp(np.concatenate([v, w]))
    np.testing.assert_allclose(se3.exp(ee._log_fast(T[None])[0]), T, atol=1e-9)


def test_uncalibrated_legs_are_warned_about() -> None:
    """Joint readings of the true robot through the NOMINAL legs: leg errors remain."""
    nom, _, _ = _robots()
    cal, _ = _sessions()
    s = Session("end-effector", cal.q, T_world_tool=cal.T_world_tool)
    res = calibrate(nom, [s], "end-effector")
    assert res.diagnostics["platform_fit_residual_mm"]["max"] > 0.5
    assert len(res.diagnostics["warnings"]) == 1
    assert "self-calibrated" in res.diagnostics["warnings"][0]
    assert res.metrics["calibration"]["after"][ee.POS_METRIC] > 1.0


def test_mixed_sessions_given_and_computed_platform_poses() -> None:
    _, _, selfcal = _robots()
    cal, val = _sessions()
    computed = Session("end-effector", val.q, T_world_tool=val.T_world_tool)
    res = calibrate(selfcal, [cal, computed], "end-effector")
    assert res.diagnostics["platform_poses"] == "forward_sensor"
    assert res.residuals.shape == (100,)
    assert np.abs(np.array(res.identified["dt_platform_tool"]) - DT_AE).max() <= 1e-9


@pytest.mark.parametrize(
    "start",
    [[500.0, -300.0, 200.0, 1.0, -0.5, 0.7], [0.0, 0.0, 0.0, 2.5, 0.0, 0.0]],
)
def test_converges_from_a_far_initial_world_frame(start: list[float]) -> None:
    """Fig. 5.7's loop from a T_{B0,B} off by up to 2.5 rad and 600 mm."""
    nom, true, _ = _robots()
    cal, _ = _sessions()
    assert cal.T_base_platform is not None and cal.T_world_tool is not None
    Twb0 = se3.exp(np.array(start)) @ nom.T_world_base
    Twb, Tae, diag = ee.identify(Twb0, nom.T_platform_tool, cal.T_base_platform, cal.T_world_tool)
    assert diag["status"] == "converged"
    np.testing.assert_allclose(Twb, true.T_world_base, atol=1e-9)
    np.testing.assert_allclose(Tae, true.T_platform_tool, atol=1e-9)


def test_weighted_rows_are_the_linear_best_estimate() -> None:
    """options.sigma_*: rows of eq. 5.56 divided by their noise. Exact on ideal data; on
    noisy data the estimate is the weighted least-squares solution of the linearised
    problem about the truth (Gauss-Markov) to first order, and differs from eq. 5.57's."""
    _, true, selfcal = _robots()
    sig = {"sigma_position_mm": 1 / np.sqrt(3), "sigma_orientation_rad": 1e-3 / np.sqrt(3)}
    ideal, _ = _sessions()
    res = calibrate(selfcal, [ideal], "end-effector", sig)
    np.testing.assert_allclose(res.robot.T_world_base, true.T_world_base, atol=1e-9)
    assert res.diagnostics["weighting"].startswith("1/sigma")
    cal, _ = _sessions(noise=True)
    assert cal.T_base_platform is not None and cal.T_world_tool is not None
    w = calibrate(selfcal, [cal], "end-effector", {**sig, "outlier_k": 0})
    u = calibrate(selfcal, [cal], "end-effector", {"outlier_k": 0})
    # one Gauss-Markov step about the truth: J = [I, Ad(T_{B0,A})], Y the noise twists
    T_wa = true.T_world_base @ cal.T_base_platform
    J = np.zeros((50, 6, 12))
    J[:, :, :6] = np.eye(6)
    J[:, :, 6:] = se3.adjoint(T_wa)
    Y = ee._log_fast(cal.T_world_tool @ se3.inv(T_wa @ true.T_platform_tool))
    wt = np.array([1 / sig["sigma_position_mm"]] * 3 + [1 / sig["sigma_orientation_rad"]] * 3)
    x = np.linalg.lstsq((J * wt[None, :, None]).reshape(-1, 12), (Y * wt).ravel(), rcond=None)[0]
    got = ee._log_fast((w.robot.T_world_base @ se3.inv(true.T_world_base))[None])[0]
    assert np.abs(got - x[:6]).max() < 1e-2 * np.abs(x[:6]).max()
    other = ee._log_fast((u.robot.T_world_base @ se3.inv(true.T_world_base))[None])[0]
    assert np.abs(other - x[:6]).max() > 0.1 * np.abs(x[:6]).max()


@pytest.mark.parametrize("max_iterations", [1, 30])
def test_the_solver_says_why_it_stopped(max_iterations: int) -> None:
    """``status`` and ``solver_message``: converged below the step tolerance, or the
    iteration budget spent (issue 14, item 1: every solver reports why it stopped)."""
    from calibration.api import calibrate
    from calibration.simulation import simulate_session, thesis_case

    nominal, true = thesis_case()
    ee = simulate_session(true, 20, 4, kind="end-effector")
    d = calibrate(nominal, [ee], "end-effector", {"max_iterations": max_iterations}).diagnostics
    if max_iterations == 1:
        assert d["status"] == "max_iterations"
        assert d["solver_message"].startswith("options.max_iterations = 1 reached")
    else:
        assert d["status"] == "converged" and d["iterations"] < max_iterations
        assert (
            d["solver_message"].startswith("step norm ")
            and "below options.tol" in d["solver_message"]
        )
