"""Tests of the integrated calibration (calibration/integrated.py, issue 8 goal 1)."""

from __future__ import annotations

import json
from functools import cache

import numpy as np
import pytest

from bench.integrated_floor import ENC, FULL  # the thesis noise (section 6.1)
from calibration import integrated as ig
from calibration.api import CalibrationError, Cancelled, ProgressEvent, calibrate, methods
from calibration.error_model import apply
from calibration.result import to_result_document
from calibration.session import Session
from calibration.simulation import (
    make_true_robot,
    simulate_session,
    thesis_true_errors,
)
from kinematics import fk, se3
from kinematics.examples import thesis_robot
from kinematics.robot import Robot


@cache
def _robots() -> tuple[Robot, Robot]:
    nom = thesis_robot()
    return nom, make_true_robot(nom, thesis_true_errors())


@cache
def _scenario(noisy: bool, seed: int = 1) -> tuple[Session, Session, Session]:
    """50 self-calibration + 50 end-effector poses, 50 held-out poses (section 6.1 robot)."""
    _, true = _robots()
    sc = simulate_session(true, 50, seed, noise=ENC if noisy else None)
    ee = simulate_session(true, 50, seed + 100, kind="end-effector", noise=FULL if noisy else None)
    ho = simulate_session(true, 50, seed + 1000, kind="end-effector", noise=FULL if noisy else None)
    return sc, ee, ho


def _heldout_error(robot: Robot, ho: Session) -> float:
    """Mean |p_E predicted - p_E true| (mm) at the held-out poses, from the actuated commands.

    Independent oracle: kinematics.fk.forward (distance-constraint Newton + rigid fit).
    """
    _, true = _robots()
    T_true = true.T_world_base @ ho.meta["T_base_platform_true"] @ true.T_platform_tool
    act = robot.actuated_mask
    res = fk.forward(robot, ho.q[:, act], ho.q[:, ~act])
    assert res.converged.all()
    T = robot.T_world_base @ res.T_base_platform @ robot.T_platform_tool
    return float(np.mean(np.linalg.norm(T[:, :3, 3] - T_true[:, :3, 3], axis=1)))


@cache
def _noisy_results() -> tuple[float, float, float]:
    nom, _ = _robots()
    sc, ee, ho = _scenario(True)
    integ = calibrate(nom, [sc, ee], "integrated")
    r1 = calibrate(nom, [sc], "linear-distance")
    two = calibrate(r1.robot, [ee], "end-effector")
    return _heldout_error(integ.robot, ho), _heldout_error(two.robot, ho), _heldout_error(nom, ho)


def test_registered() -> None:
    assert "integrated" in methods()


def test_goal_noisy_scenario_heldout_tool_error_below_half_mm() -> None:
    """Issue 8 goal 1: <= 0.5 mm held-out with +-0.002 rad encoders, +-1 mm / +-0.001 rad CMM."""
    integ, two, nominal = _noisy_results()
    assert nominal > 20.0  # the preset errors are large
    assert integ <= 0.5
    # the thesis's two-stage calibration on the same data is clearly worse
    assert two > 2.0 * integ


def test_noise_free_recovers_the_true_robot() -> None:
    nom, true = _robots()
    sc, ee, ho = _scenario(False, seed=3)
    res = calibrate(nom, [sc, ee], "integrated")
    assert res.diagnostics["status"] == "converged"
    assert _heldout_error(res.robot, ho) < 1e-6
    # gauge-invariant geometry: platform distances and T_{B0,B} T_{B,A} T_{A,E} agree
    np.testing.assert_allclose(res.robot.platform_distances, true.platform_distances, atol=1e-7)
    assert res.diagnostics["rank"] == res.diagnostics["expected_rank"] == 84 - 30


def test_jacobian_matches_finite_differences() -> None:
    nom, _ = _robots()
    sc, ee, _ = _scenario(True)
    data = ig.collect(nom, [sc.subset(slice(0, 4)), ee.subset(slice(0, 4))])
    lay = ig.layout_for(nom)
    sig = (0.002, 0.5, 0.0005)
    lin = ig.linearise(nom, data, lay, sig)
    h = 1e-6
    Jfd = np.empty_like(lin.J)
    for k in range(lay.n_params):
        dx = np.zeros(lay.n_params)
        dx[k] = h
        rp = ig.linearise(apply(nom, dx, lay), data, lay, sig, lin.closure, jacobian=False).r
        rm = ig.linearise(apply(nom, -dx, lay), data, lay, sig, lin.closure, jacobian=False).r
        Jfd[:, k] = -(rp - rm) / (2 * h)  # r = measured - predicted
    scale = np.abs(lin.J).max(axis=0) + 1.0
    assert np.max(np.abs(Jfd - lin.J) / scale) < 1e-5


def test_closure_agrees_with_forward_kinematics() -> None:
    _, true = _robots()
    _, ee, _ = _scenario(False)
    cl = ig.closure(true, ee.q + np.where(true.passive_mask, 0.01, 0.0))  # perturbed start
    assert cl.ok.all()
    np.testing.assert_allclose(cl.T_base_platform, ee.meta["T_base_platform_true"], atol=1e-8)
    np.testing.assert_allclose(cl.q, ee.meta["q_true"], atol=1e-9)


def test_gauge_directions_are_in_the_null_space() -> None:
    """Base rigid motion (first dyads + T_{B0,B}) and platform rigid motion (p'' + T_{A,E})."""
    nom, _ = _robots()
    sc, ee, _ = _scenario(False)
    data = ig.collect(nom, [sc.subset(slice(0, 5)), ee.subset(slice(0, 5))])
    lay = ig.layout_for(nom)
    J = ig.linearise(nom, data, lay, (1.0, 1.0, 1.0)).J
    rng = np.random.default_rng(0)
    xi = rng.normal(size=6)
    v = np.zeros(lay.n_params)
    for i in range(nom.n_legs):  # T0_i1 <- exp(xi) T0_i1 in B ...
        v[lay.dyad_slice(i, 0)] = xi
    # ... and T_{B0,B} <- T_{B0,B} exp(-xi): left twist -Ad(T_{B0,B}) xi
    v[lay.world_base_slice()] = -se3.adjoint(nom.T_world_base) @ xi
    assert np.abs(J @ v).max() < 1e-9 * np.abs(J).max()
    w = np.zeros(lay.n_params)
    for i in range(nom.n_legs):
        w[lay.platform_point_slice(i)] = xi[:3] + np.cross(xi[3:], nom.platform_points[i])
    w[lay.platform_tool_slice()] = xi  # T_{B,A} <- T_{B,A} exp(-xi), T_{A,E} <- exp(xi) T_{A,E}
    assert np.abs(J @ w).max() < 1e-9 * np.abs(J).max()


def test_progress_and_cancel() -> None:
    nom, _ = _robots()
    sc, ee, _ = _scenario(True)
    seen: list[ProgressEvent] = []
    # from the nominal robot the weighted RMS falls from ~56 to ~0.93
    res = calibrate(nom, [sc, ee], "integrated", {"start": "nominal"}, progress=seen.append)
    assert seen and all(e.method == "integrated" for e in seen)
    assert seen[-1].value < seen[0].value / 20
    assert res.diagnostics["sigma0"] == pytest.approx(1.0, abs=0.15)  # sigmas describe the data
    assert res.diagnostics["start"]["model"] == "nominal"
    # the default start (self-calibration, then end-effector) is nearer; same optimum
    seen2: list[ProgressEvent] = []
    res2 = calibrate(nom, [sc, ee], "integrated", progress=seen2.append)
    assert res2.diagnostics["start"]["model"] == "self-calibration"
    assert seen[0].value > 10 * seen2[0].value > seen2[-1].value
    assert seen2[-1].value == pytest.approx(seen[-1].value, rel=1e-9)
    assert res2.diagnostics["status"] == res.diagnostics["status"] == "converged"
    with pytest.raises(Cancelled):
        calibrate(nom, [sc, ee], "integrated", progress=lambda e: e.iteration < 1)


def test_result_document_is_json() -> None:
    nom, _ = _robots()
    sc, ee, ho = _scenario(False, seed=5)
    res = calibrate(nom, [sc, ee], "integrated", {"validation": [ho]})
    doc = to_result_document(res, full=True)
    json.dumps(doc, allow_nan=False)
    assert res.metrics["validation"]["after"]["position_deviation_mm"] < 1e-6
    assert res.metrics["validation"]["before"]["position_deviation_mm"] > 10


def test_outlier_pose_is_flagged_and_left_out() -> None:
    nom, _ = _robots()
    sc, ee, ho = _scenario(True)
    assert ee.T_world_tool is not None
    T = ee.T_world_tool.copy()
    T[7, :3, 3] += 25.0  # a gross CMM error
    bad = Session("end-effector", ee.q, T_world_tool=T)
    res = calibrate(nom, [sc, bad], "integrated")
    assert 50 + 7 in res.outliers
    assert _heldout_error(res.robot, ho) <= 0.5


def test_fixed_parameters_stay_nominal() -> None:
    nom, _ = _robots()
    sc, ee, _ = _scenario(False)
    names = [f"T_platform_tool.dt[{k}]" for k in range(6)]
    res = calibrate(nom, [sc, ee], "integrated", {"fixed": names})
    np.testing.assert_allclose(res.robot.T_platform_tool, nom.T_platform_tool, atol=0)


@pytest.mark.parametrize(
    ("sessions", "options", "field"),
    [
        ("self-only", {}, "sessions"),
        ("ok", {"sigma_passive": -1.0}, "options.sigma_passive"),
        ("ok", {"bogus": 1}, "options.bogus"),
        ("ok", {"fixed": ["nope"]}, "options.fixed"),
        ("ok", {"max_iterations": 0}, "options.max_iterations"),
        ("ok", {"start": "true"}, "options.start"),
        ("nan", {}, "sessions[0].joint_values"),
        ("few", {}, "sessions"),
    ],
)
def test_bad_input(sessions: str, options: dict[str, object], field: str) -> None:
    nom, _ = _robots()
    sc, ee, _ = _scenario(False)
    ss = {
        "self-only": [sc],
        "ok": [sc, ee],
        "nan": [Session("self-calibration", np.where(np.arange(9) == 2, np.nan, sc.q)), ee],
        "few": [ee.subset(slice(0, 2))],
    }[sessions]
    with pytest.raises(CalibrationError) as exc:
        calibrate(nom, ss, "integrated", options)
    assert exc.value.field == field


def test_near_singular_calibration_pose_is_flagged() -> None:
    """A pose at the z = 260 mm singularity (platform level with the shoulders) is flagged."""
    from scipy.optimize import least_squares

    nom, true = _robots()
    sc, ee, _ = _scenario(False)
    T = se3.make_transform(np.eye(3), [0.0, 0.0, 262.0])
    targets = se3.transform_points(T, true.platform_points)
    q = sc.q[0].copy()
    for i in range(3):
        sl = true.leg_slice(i)
        q[sl] = least_squares(
            lambda x, i=i: true.leg_end_position(i, x) - targets[i], q[sl], method="lm"
        ).x
    s2 = Session("self-calibration", np.vstack([sc.q, q]))
    # the nominal robot does not close there: the pose is left out at first, and taken
    # back once the model closes there; the self-calibrated start closes there at once
    for start in ("nominal", "self-calibration"):
        res = calibrate(nom, [s2, ee], "integrated", {"outlier_k": 0.0, "start": start})
        assert 50 in res.diagnostics["near_singular_poses"] and 50 not in res.outliers
        assert any("singularity" in w for w in res.diagnostics["warnings"])
        assert res.diagnostics["status"] == "converged"
        assert _heldout_error(res.robot, _scenario(False)[2]) < 1e-6
    assert not ig.closure(nom, q[None]).ok[0]
    clean = calibrate(nom, [sc, ee], "integrated")
    assert clean.diagnostics["near_singular_poses"] == []


def test_platform_from_leg_ends_undoes_a_mirrored_platform() -> None:
    """Distances fix the platform only up to a reflection (the nonlinear fit of random
    robot 8 ended there); the start rebuilds the points from the leg ends, chirality
    included."""
    from calibration.families import RANGES, random_robot
    from calibration.simulation import PoseRanges
    from kinematics.fk import rigid_fit

    rr = random_robot(15)  # 4 legs: a mirror image is not a rigid motion
    rob = rr.robot
    q = simulate_session(rob, 6, 0, home=rr.home, ranges=PoseRanges(**RANGES), max_cond=1000.0).q
    mirrored = rob.replace(platform_points=rob.platform_points * np.array([1.0, 1.0, -1.0]))

    def dist(x: np.ndarray) -> np.ndarray:
        return np.asarray(np.linalg.norm(x[:, None] - x[None], axis=2))

    np.testing.assert_allclose(dist(mirrored.platform_points), dist(rob.platform_points))
    p = rob.leg_end_positions(q)
    assert rigid_fit(mirrored.platform_points, p)[1].min() > 1.0  # mm: not congruent
    pts = ig.platform_from_leg_ends(mirrored, q)
    assert rigid_fit(pts, p)[1].max() < 1e-9
    np.testing.assert_allclose(dist(pts), dist(rob.platform_points), atol=1e-9)


def test_a_pose_that_stops_closing_along_a_step_is_left_out_then_taken_back() -> None:
    """Random robot 18 (3 legs RrR-PRr-PrR), noisy: along the Gauss-Newton direction pose 63
    has no forward kinematics at any step length down to 1/128 (the iterate sits near its
    fold), and the iteration stalled at 75 x the optimal cost. Left out, the fit goes on;
    at the result the pose closes again and is taken back: the optimum of all poses."""
    from calibration.families import RANGES, random_robot
    from calibration.simulation import PoseRanges, random_true_errors

    rr = random_robot(18, n_legs=3)
    nom = rr.robot
    true = make_true_robot(nom, random_true_errors(nom, 18, common_platform_shift=False))
    kw: dict[str, object] = {"home": rr.home, "ranges": PoseRanges(**RANGES), "max_cond": 1000.0}
    sc = simulate_session(true, 50, 7, noise=ENC, **kw)  # type: ignore[arg-type]
    ee = simulate_session(true, 50, 107, kind="end-effector", noise=FULL, **kw)  # type: ignore[arg-type]
    res = calibrate(nom, [sc, ee], "integrated")
    d = res.diagnostics
    assert d["status"] == "converged", d["solver_message"]
    assert 63 in d["readmitted_poses"] and res.outliers == []
    assert d["sigma0"] == pytest.approx(1.0, abs=0.1)  # the optimum: residuals at the noise


def test_the_weighted_floor_uses_information_integrated_calibration_lacks() -> None:
    """Issue 14.2, from the Fisher information (bench/integrated_floor.py, one pose set):
    exact platform poses make the weighted end-effector floor ~1.2 x better than any
    unbiased estimate from the readings can be, while the thesis's unweighted floor
    (eq. 5.57) is above the integrated bound."""
    from bench.integrated_floor import floor_bounds, integrated_bound

    _, true = _robots()
    sc, ee, ho = _scenario(True)
    b_int = integrated_bound(true, sc, ee, ho)
    b_weighted, b_thesis = floor_bounds(true, ee, ho)
    assert 1.15 < b_int / b_weighted < 1.3
    assert b_int / b_thesis < 0.95


@pytest.mark.extended
@pytest.mark.parametrize("robot", ["section 6.1", "random 18"])
def test_integrated_reaches_its_bound_and_the_thesis_floor(robot: str) -> None:
    """Issue 14.2 measured (20 noise seeds, 50 + 50 calibration and 50 held-out poses):
    held-out RMS tool error within 10 % of the floor of eq. 5.57 with exact platform
    poses, and within 10 % of the integrated model's own Cramer-Rao bound."""
    from bench.integrated_floor import run, scenarios

    sc_ = {s.name.split(" (")[0]: s for s in scenarios()}[
        "section 6.1 robot" if robot == "section 6.1" else "random robot 18"
    ]
    r = run(sc_, list(range(1, 21)))
    assert all(w["status"] == "converged" for w in r["rows"])
    assert r["integrated_rms"] <= 1.10 * r["floor_rms"], r
    assert r["integrated_rms"] <= 1.10 * r["bound_integrated"], r
