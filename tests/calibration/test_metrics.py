"""Metrics (eqs. 5.34, 5.49, 5.61, 5.62): exact on the true robot, large on the nominal one."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calibration.metrics import (
    evaluate,
    evaluate_before_after,
    leg_end_distance_errors,
    passive_residue,
    predict_passive,
    summary,
    tool_deviations,
)
from calibration.session import Session
from calibration.simulation import (
    Noise,
    NoiseModel,
    fit_platform,
    make_true_robot,
    simulate_session,
    thesis_true_errors,
)
from kinematics import se3
from kinematics.examples import thesis_robot

NOMINAL = thesis_robot()
TRUE = make_true_robot(NOMINAL, thesis_true_errors())
EXACT = simulate_session(TRUE, 40, seed=21, kind="end-effector")
NOISY = simulate_session(
    TRUE,
    40,
    seed=21,
    kind="end-effector",
    noise=NoiseModel(
        passive=Noise("uniform", 0.002),
        cmm_position=Noise("uniform", 1.0),
        cmm_orientation=Noise("uniform", 0.001),
    ),
)


def test_summary() -> None:
    s = summary([3.0, -4.0, np.nan])
    assert s == {"mean": 3.5, "max": 4.0, "rms": pytest.approx(np.sqrt(12.5))}
    assert np.isnan(summary([])["mean"])


def test_ideal_metrics_vanish_on_true_robot() -> None:
    m = evaluate(TRUE, [EXACT])
    assert m["n_poses"] == 40
    assert m["leg_end_distance_error_mm"]["max"] < 1e-9
    assert m["passive_residue"]["max"] < 1e-9 and m["passive_fk_failures"] == 0
    assert m["tool_position_deviation_mm"]["max"] < 1e-9
    assert m["tool_orientation_deviation_rad"]["max"] < 1e-12


def test_metrics_large_on_nominal_robot() -> None:
    m = evaluate(NOMINAL, [EXACT])
    # Table 6.1 errors: tens of mm (thesis: 29.5 mm at its poses) and tens of mrad
    assert 10.0 < m["leg_end_distance_error_mm"]["mean"] < 80.0
    assert m["passive_residue"]["rms"] > 0.01
    assert m["tool_position_deviation_mm"]["mean"] > 10.0
    ba = evaluate_before_after(NOMINAL, TRUE, [EXACT])
    assert ba["before"]["leg_end_distance_error_mm"]["mean"] > 10.0
    assert ba["after"]["leg_end_distance_error_mm"]["mean"] < 1e-9


def test_initial_end_effector_error_matches_thesis() -> None:
    """With known platform poses only T_{B0,B}, T_{A,E} errors remain: 24-26 mm (README)."""
    s = simulate_session(TRUE, 50, seed=3, kind="end-effector", known_platform_poses=True)
    dev = evaluate(NOMINAL, [s])["tool_position_deviation_mm"]["mean"]
    assert 22.0 < dev < 28.0


def test_noise_floor() -> None:
    m = evaluate(TRUE, [NOISY])
    r = m["passive_residue"]
    # residue = injected uniform noise: max <= 0.002, rms ~ 0.002 / sqrt(3)
    assert r["max"] <= 0.002 + 1e-9
    assert abs(r["rms"] - 0.002 / np.sqrt(3)) < 0.0003
    assert 0.0 < m["leg_end_distance_error_mm"]["mean"] < 2.0


def test_leg_end_distance_errors_definition() -> None:
    q = EXACT.q[:3]
    p = NOMINAL.leg_end_positions(q)
    e = leg_end_distance_errors(NOMINAL, q)
    want = np.linalg.norm(p[:, 1] - p[:, 0], axis=-1) - NOMINAL.distances[0]
    np.testing.assert_allclose(e[:, 0], want)
    want = np.linalg.norm(p[:, 0] - p[:, 2], axis=-1) - NOMINAL.distances[2]
    np.testing.assert_allclose(e[:, 2], want)
    # identified distances are used when present
    shifted = NOMINAL.replace(leg_end_distances=NOMINAL.distances + 1.0)
    np.testing.assert_allclose(leg_end_distance_errors(shifted, q), e - 1.0)


def test_predict_passive_against_truth_and_kinematics_fk() -> None:
    start = EXACT.q.copy()
    pas = TRUE.passive_mask
    start[:, pas] += 0.05  # start away from the answer
    q_pred, ok = predict_passive(TRUE, start)
    assert ok.all()
    np.testing.assert_allclose(q_pred[:, pas], EXACT.meta["q_true"][:, pas], atol=1e-8)
    fk = pytest.importorskip("kinematics.fk")
    res = fk.forward(NOMINAL, EXACT.q[:, NOMINAL.actuated_mask], EXACT.q[:, pas])
    mine, ok2 = predict_passive(NOMINAL, EXACT.q)
    both = ok2 & np.asarray(res.converged)
    assert both.sum() >= 35
    np.testing.assert_allclose(mine[both][:, pas], res.q[both][:, pas], atol=1e-7)


def test_passive_residue_wraps_and_flags_failures() -> None:
    q = EXACT.q[:2].copy()
    q[0, TRUE.passive_mask] += 2 * np.pi  # same angles, one turn away
    d, ok = passive_residue(TRUE, q)
    assert ok[1]
    assert np.abs(d[1]).max() < 1e-8
    # unreachable: actuated values that cannot close the loops
    bad = EXACT.q[:1].copy()
    bad[0, TRUE.actuated_mask] = [3.0, 0.0, 3.0, 0.0, 3.0, 0.0]
    _, okb = predict_passive(TRUE, bad, max_iter=15)
    if not okb[0]:
        db, _ = passive_residue(TRUE, bad)
        assert np.all(np.isnan(db))


def test_fit_platform_against_scipy() -> None:
    rng = np.random.default_rng(4)
    R = Rotation.random(random_state=5).as_matrix()
    T = se3.make_transform(R, [10.0, -20.0, 600.0])
    p = se3.transform_points(T, NOMINAL.platform_points) + 1e-3 * rng.standard_normal((3, 3))
    Tf = fit_platform(NOMINAL, p[None])[0]
    A = NOMINAL.platform_points
    Rs, _ = Rotation.align_vectors(p - p.mean(0), A - A.mean(0))
    np.testing.assert_allclose(Tf[:3, :3], Rs.as_matrix(), atol=1e-9)
    np.testing.assert_allclose(se3.transform_points(Tf, A).mean(0), p.mean(0), atol=1e-9)


def test_tool_deviation_orientation_forms() -> None:
    """Frobenius norm of the skew log = sqrt(2) x angle (README remark on eq. 5.61)."""
    s = NOISY
    dev = tool_deviations(TRUE, s)
    np.testing.assert_allclose(dev["orientation_frobenius"], np.sqrt(2) * dev["orientation_rad"])
    # oracle: scipy's rotation magnitude of R_a R_c^T
    Tc = TRUE.T_world_base @ fit_platform(TRUE, TRUE.leg_end_positions(s.q)) @ TRUE.T_platform_tool
    assert s.T_world_tool is not None
    Rrel = s.T_world_tool[:, :3, :3] @ np.swapaxes(Tc[:, :3, :3], -1, -2)
    np.testing.assert_allclose(
        dev["orientation_rad"], Rotation.from_matrix(Rrel).magnitude(), atol=1e-12
    )
    np.testing.assert_allclose(
        dev["position_mm"], np.linalg.norm(s.T_world_tool[:, :3, 3] - Tc[:, :3, 3], axis=-1)
    )


def test_per_pose_and_mixed_sessions() -> None:
    sc = simulate_session(TRUE, 10, seed=2)
    m = evaluate(NOMINAL, [sc, EXACT], per_pose=True)
    assert m["n_poses"] == 50
    assert len(m["per_pose"]["leg_end_distance_error_mm"]) == 50
    assert len(m["per_pose"]["tool_position_deviation_mm"]) == 40
    m2 = evaluate(NOMINAL, [sc])
    assert "tool_position_deviation_mm" not in m2


def test_bad_input() -> None:
    with pytest.raises(ValueError, match="at least one"):
        evaluate(NOMINAL, [])
    bad = Session(kind="self-calibration", q=np.zeros((3, 8)))
    with pytest.raises(ValueError, match=r"sessions\[1\]\.q: shape"):
        evaluate(NOMINAL, [EXACT, bad])
    nan = Session(kind="self-calibration", q=np.full((2, 9), np.nan))
    with pytest.raises(ValueError, match=r"sessions\[0\]\.q: contains NaN"):
        evaluate(NOMINAL, [nan])
    with pytest.raises(ValueError, match="T_world_tool: missing"):
        tool_deviations(NOMINAL, Session(kind="self-calibration", q=EXACT.q))
    short = Session(kind="end-effector", q=EXACT.q, T_world_tool=np.zeros((2, 4, 4)))
    with pytest.raises(ValueError, match=r"sessions\[0\]\.T_world_tool: shape"):
        evaluate(NOMINAL, [short])
