"""Tests of the linear self-calibration models (calibration.linear, sections 5.4-5.5).

Accuracy is judged on HELD-OUT poses, never on the method's own residual:
the calibrated robot's passive angles are predicted from the actuated values
with the project's numerical forward kinematics (kinematics.fk.forward) and
with calibration.metrics, started away from the readings, and compared with
the noise-free readings of the simulated true robot (calibration.simulation,
Table 6.1 preset errors including twist and joint-offset errors).
Jacobians are checked against calibration.error_model and finite differences.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest

from calibration import gauge as gg
from calibration import metrics
from calibration.api import CalibrationError, Cancelled, ProgressEvent, calibrate, methods
from calibration.error_model import ParameterLayout, apply, joint_jacobian, leg_end_jacobian
from calibration.linear import (
    METRIC_DISTANCE,
    METRIC_RESIDUE,
    _distance_rows,
    _loop_terms,
    _Model,
    _residue_rows,
    distance_residuals,
    predict_passive,
)
from calibration.result import to_result_document
from calibration.session import Session
from calibration.simulation import (
    Noise,
    NoiseModel,
    make_true_robot,
    simulate_session,
    thesis_true_errors,
)
from kinematics import fk
from kinematics.examples import thesis_robot
from kinematics.robot import Robot

METHODS = ("linear-distance", "linear-residue")


@dataclass
class Data:
    nominal: Robot
    true: Robot
    ideal: Session
    noisy: Session
    held: Session


@pytest.fixture(scope="module")
def data() -> Data:
    nominal = thesis_robot()
    true = make_true_robot(nominal, thesis_true_errors())
    noise = NoiseModel(passive=Noise("uniform", 0.002))
    return Data(
        nominal=nominal,
        true=true,
        ideal=simulate_session(true, 50, seed=11),
        noisy=simulate_session(true, 50, seed=12, noise=noise),
        held=simulate_session(true, 60, seed=13),
    )


@pytest.fixture(scope="module")
def ideal_results(data: Data) -> dict[str, Any]:
    return {m: calibrate(data.nominal, [data.ideal], m) for m in METHODS}


@pytest.fixture(scope="module")
def noisy_results(data: Data) -> dict[str, Any]:
    return {m: calibrate(data.nominal, [data.noisy], m) for m in METHODS}


def heldout_passive_error(robot: Robot, held: Session) -> tuple[float, float]:
    """max |q_pred - q_true| and rms over held-out passive joints, predicted with
    kinematics.fk.forward from actuated values, started 0.05 rad off."""
    pm = robot.passive_mask
    q0 = held.q[:, pm] + 0.05
    res = fk.forward(robot, held.q[:, robot.actuated_mask], q_passive0=q0, tol=1e-12)
    assert res.converged.all(), res.status
    err = res.q[:, pm] - held.q[:, pm]
    return float(np.abs(err).max()), float(np.sqrt(np.mean(err**2)))


# --------------------------------------------------------------- Jacobians
def test_loop_terms_match_error_model_jacobians(data: Data) -> None:
    robot = data.true.replace(leg_end_distances=data.true.distances)
    q = data.ideal.q[:7]
    lay = ParameterLayout.for_robot(robot, distances=True)
    y, rows, Gq = _loop_terms(_Model(robot), q, lay, True)
    assert rows is not None and Gq is not None
    p, J = leg_end_jacobian(robot, q, lay)
    nxt = [1, 2, 0]
    d = p[:, nxt] - p
    u = d / np.linalg.norm(d, axis=-1)[..., None]
    ref = np.einsum("pkc,pkcn->pkn", u, J[:, nxt] - J)
    ref[:, :, lay.distances_slice()] -= np.eye(3)
    np.testing.assert_allclose(rows, ref, atol=1e-10)
    _, Jq = joint_jacobian(robot, q)
    refq = np.einsum("pkc,pkcj->pkj", u, Jq[:, nxt] - Jq)[:, :, robot.passive_mask]
    np.testing.assert_allclose(Gq, refq, atol=1e-10)
    np.testing.assert_allclose(y, robot.distances - np.linalg.norm(d, axis=-1), atol=1e-10)


def test_distance_rows_finite_differences(data: Data) -> None:
    robot = data.nominal.replace(leg_end_distances=data.nominal.distances)
    q = data.ideal.q[:5]
    lay = ParameterLayout.for_robot(robot, distances=True)
    rows = _distance_rows(robot, q, lay)[1]
    h = 1e-6
    for k in range(lay.n_params):
        dx = np.zeros(lay.n_params)
        dx[k] = h
        yp = distance_residuals(apply(robot, dx, lay), q)
        dx[k] = -h
        ym = distance_residuals(apply(robot, dx, lay), q)
        # y = a - |d|, rows = d|d|/dx - da/dx = -dy/dx
        np.testing.assert_allclose(rows[:, :, k], -(yp - ym) / (2 * h), atol=2e-6)


def test_residue_jacobian_finite_differences(data: Data) -> None:
    robot = data.nominal.replace(leg_end_distances=data.nominal.distances)
    q = data.ideal.q[:5]
    lay = ParameterLayout.for_robot(robot, distances=True)
    pred = predict_passive(robot, q, tol=1e-11)
    assert pred.converged.all()
    r0, K = _residue_rows(_Model(robot), q, pred.q, lay)
    pm = robot.passive_mask
    h = 1e-6
    rng = np.random.default_rng(0)
    for k in rng.choice(lay.n_params, 20, replace=False):
        dx = np.zeros(lay.n_params)
        dx[k] = h
        qp = predict_passive(apply(robot, dx, lay), q, pred.q[:, pm], tol=1e-11).q
        dx[k] = -h
        qm = predict_passive(apply(robot, dx, lay), q, pred.q[:, pm], tol=1e-11).q
        np.testing.assert_allclose(K[:, :, k], (qp[:, pm] - qm[:, pm]) / (2 * h), atol=1e-6)
    np.testing.assert_allclose(r0, q[:, pm] - pred.q[:, pm], atol=1e-15)


def test_predict_passive_matches_project_fk(data: Data) -> None:
    q = data.held.q
    pm = data.true.passive_mask
    mine = predict_passive(data.true, q, q[:, pm] - 0.05, tol=1e-12)
    ref = fk.forward(data.true, q[:, data.true.actuated_mask], q_passive0=q[:, pm] - 0.05)
    assert mine.converged.all() and ref.converged.all()
    np.testing.assert_allclose(mine.q[:, pm], ref.q[:, pm], atol=1e-9)
    np.testing.assert_allclose(mine.q[:, pm], q[:, pm], atol=1e-9)  # the simulated truth


def test_model_chains_match_robot_leg_chain(data: Data) -> None:
    m = _Model(data.true)
    q = data.held.q[:4]
    for i, c in enumerate(m.chains(q)):
        np.testing.assert_allclose(
            c, data.true.leg_chain(i, q[:, data.true.leg_slice(i)]), atol=1e-10
        )


# ---------------------------------------------------------------- accuracy
@pytest.mark.parametrize("method", METHODS)
def test_ideal_data_recovers_held_out_passive_angles(
    method: str, data: Data, ideal_results: dict[str, Any]
) -> None:
    res = ideal_results[method]
    worst, _ = heldout_passive_error(res.robot, data.held)
    assert worst <= 1e-9
    # the same through calibration.metrics (its own FK), started off the readings
    q = data.held.q.copy()
    q[:, res.robot.passive_mask] += 0.03
    q_pred, ok = metrics.predict_passive(res.robot, q, tol=1e-12)
    assert ok.all()
    pm = res.robot.passive_mask
    assert np.abs(q_pred[:, pm] - data.held.q[:, pm]).max() <= 1e-9
    # and the nominal robot is far off (the test can fail)
    assert heldout_passive_error(data.nominal, data.held)[0] > 0.05
    assert res.diagnostics["status"] == "converged"
    assert res.outliers == []


@pytest.mark.parametrize("method", METHODS)
def test_ideal_data_recovers_true_lengths_without_shrinking(
    method: str, data: Data, ideal_results: dict[str, Any]
) -> None:
    res = ideal_results[method]
    q = data.held.q[:20]
    _, true_len = gg.invariant_lengths(data.true, q)
    _, cal_len = gg.invariant_lengths(res.robot, q)
    _, nom_len = gg.invariant_lengths(data.nominal, q)
    np.testing.assert_allclose(cal_len, true_len, rtol=1e-8)
    assert np.abs(nom_len - true_len).max() > 1.0  # nominal lengths are wrong by mm
    # the scale gauge: the perimeter of the leg-end triangle stays the nominal one
    assert res.robot.distances.sum() == pytest.approx(data.nominal.distances.sum(), abs=1e-9)
    # the platform points of the result form the identified triangle
    np.testing.assert_allclose(res.robot.platform_distances, res.robot.distances, atol=1e-9)


@pytest.mark.parametrize("method", METHODS)
def test_rank_and_diagnostics(method: str, ideal_results: dict[str, Any]) -> None:
    d = ideal_results[method].diagnostics
    assert d["n_params"] == 66
    assert d["n_free"] == 65  # one scale constraint
    # 6 base motion + 2 per revolute joint (18) unobservable; + the fixed scale = 25
    assert d["rank"] == 41
    assert d["null_dim"] == 24
    sv = np.asarray(d["singular_values"])
    assert sv.shape == (65,)
    assert sv[40] > 1e3 * d["rank_rtol"] and sv[41] < 1e-3 * d["rank_rtol"]
    assert 1.0 < d["condition_number"] < 1e6
    assert len(d["parameter_names"]) == 66


@pytest.mark.parametrize("method", METHODS)
def test_noisy_data_close_to_thesis(method: str, data: Data, noisy_results: dict[str, Any]) -> None:
    res = noisy_results[method]
    before = metrics.leg_end_distance_errors(data.nominal, data.held.q)
    after = metrics.leg_end_distance_errors(res.robot, data.held.q)
    # Fig. 6.5b: 29.5 mm -> 0.469 mm (model (i)); same order of magnitude here
    assert np.mean(np.abs(before)) > 20.0
    assert np.mean(np.abs(after)) < 0.8
    _, rms = heldout_passive_error(res.robot, data.held)
    assert rms < 0.002  # Fig. 6.7b: 0.062 -> 0.00142 rad on its own data
    # identification is of the order of the noise, not far below it (no overfit claim)
    assert res.metrics["calibration"]["after"][METRIC_DISTANCE] > 0.05
    # the scale is still fixed
    assert res.robot.distances.sum() == pytest.approx(data.nominal.distances.sum(), abs=1e-9)


# ------------------------------------------------------------------ gauge
def test_without_scale_gauge_model_i_shrinks_and_is_refused(data: Data) -> None:
    with pytest.raises(CalibrationError) as exc:
        calibrate(data.nominal, [data.noisy], "linear-distance", {"gauge": "none"})
    assert exc.value.field == "robot"
    assert "degenerate" in str(exc.value)
    # left to run, the iteration shrinks the leg-end polygon to a point: even a relaxed
    # guard refuses that
    relaxed = {"gauge": "none", "max_scale_drift": 10.0, "min_length_ratio": 1e-6}
    with pytest.raises(CalibrationError, match="collapsed"):
        calibrate(data.nominal, [data.noisy], "linear-distance", relaxed)
    # stopped on its way there, the robot is visibly shrunken ...
    res = calibrate(data.nominal, [data.noisy], "linear-distance", {**relaxed, "max_iterations": 4})
    assert res.diagnostics["status"] == "max_iterations"
    assert gg.scale_drift(data.true, res.robot, data.held.q[:20]) < -0.2
    assert res.robot.distances.sum() < 0.8 * data.nominal.distances.sum()
    # ... while its own objective looks better than the honest fit's: why it must be refused
    honest = calibrate(data.nominal, [data.noisy], "linear-distance")
    assert (
        res.metrics["calibration"]["after"][METRIC_DISTANCE]
        < honest.metrics["calibration"]["after"][METRIC_DISTANCE]
    )


def test_shrunken_robot_cannot_be_produced(data: Data) -> None:
    # whatever the data, the result keeps the starting perimeter exactly ...
    for sess in (data.ideal, data.noisy):
        for m in METHODS:
            res = calibrate(data.nominal, [sess], m)
            assert res.robot.distances.sum() == pytest.approx(
                data.nominal.distances.sum(), abs=1e-9
            )
            assert abs(res.diagnostics["scale_drift"]) < 0.03
    # ... and a robot shrunk by scale is refused by the guard
    shrunk = data.nominal.replace(
        legs=tuple(
            leg.__class__(
                dyads=tuple(
                    d.__class__(
                        T0=np.vstack([np.hstack([d.T0[:3, :3], 0.9 * d.T0[:3, 3:]]), d.T0[3:]]),
                        twist=d.twist,
                        actuated=d.actuated,
                        limits=d.limits,
                    )
                    for d in leg.dyads
                ),
                leg_end=0.9 * leg.leg_end,
                name=leg.name,
            )
            for leg in data.nominal.legs
        ),
        leg_end_distances=0.9 * data.nominal.distances,
    )
    with pytest.raises(CalibrationError, match="scale"):
        gg.check_geometry(data.nominal, shrunk, data.held.q[:10])


# --------------------------------------------------------------- outliers
def _with_gross_errors(sess: Session, robot: Robot) -> tuple[Session, list[int]]:
    q = sess.q.copy()
    pm = np.flatnonzero(robot.passive_mask)
    q[9, pm[0]] += 0.5
    q[33, pm[2]] -= 0.5
    return Session("self-calibration", q), [9, 33]


@pytest.mark.parametrize("method", METHODS)
def test_gross_errors_flagged_and_kept_out(
    method: str, data: Data, noisy_results: dict[str, Any]
) -> None:
    bad, idx = _with_gross_errors(data.noisy, data.nominal)
    clean_rms = heldout_passive_error(noisy_results[method].robot, data.held)[1]
    res = calibrate(data.nominal, [bad], method)
    assert res.outliers == idx
    assert res.residuals.shape == (50,)
    others = np.delete(res.residuals, idx)
    assert res.residuals[idx].min() > 20 * np.median(others)
    rms = heldout_passive_error(res.robot, data.held)[1]
    assert rms < 1.5 * clean_rms
    # without robustness the model is wrecked: refused as degenerate, or far worse
    try:
        plain = calibrate(data.nominal, [bad], method, {"robust": False})
    except CalibrationError as exc:
        assert exc.field == "robot"
    else:
        assert plain.outliers == []
        assert heldout_passive_error(plain.robot, data.held)[1] > 5 * clean_rms


# ------------------------------------------------- progress, cancel, input
@pytest.mark.parametrize(
    ("method", "metric"), [(METHODS[0], METRIC_DISTANCE), (METHODS[1], METRIC_RESIDUE)]
)
def test_progress_per_iteration(method: str, metric: str, data: Data) -> None:
    events: list[ProgressEvent] = []
    res = calibrate(data.nominal, [data.ideal], method, progress=events.append)
    assert events == res.history
    assert [e.iteration for e in events] == list(range(len(events)))
    assert all(e.metric == metric and e.method == method for e in events)
    assert events[0].value > 100 * events[-1].value
    assert len(events) == res.diagnostics["iterations"] + 1


@pytest.mark.parametrize("method", METHODS)
def test_cancel_raises(method: str, data: Data) -> None:
    seen: list[int] = []

    def stop_at_2(e: ProgressEvent) -> bool:
        seen.append(e.iteration)
        return e.iteration < 2

    with pytest.raises(Cancelled):
        calibrate(data.nominal, [data.ideal], method, progress=stop_at_2)
    assert seen == [0, 1, 2]


@pytest.mark.parametrize("method", METHODS)
def test_bad_input_names_the_field(method: str, data: Data) -> None:
    nom = data.nominal
    with pytest.raises(CalibrationError) as e1:
        calibrate(nom, [Session("self-calibration", data.ideal.q[:, :8])], method)
    assert e1.value.field == "sessions[0].joint_values"
    q = data.ideal.q.copy()
    q[3, 4] = np.nan
    with pytest.raises(CalibrationError) as e2:
        calibrate(nom, [data.ideal, Session("self-calibration", q)], method)
    assert e2.value.field == "sessions[1].joint_values[3]"
    with pytest.raises(CalibrationError) as e3:
        calibrate(nom, [data.ideal.subset(slice(0, 10))], method)
    assert e3.value.field == "sessions"
    assert "at least" in e3.value.reason
    with pytest.raises(CalibrationError) as e4:
        calibrate(nom, [data.ideal], method, {"max_iterations": 0})
    assert e4.value.field == "options.max_iterations"
    with pytest.raises(CalibrationError) as e5:
        calibrate(nom, [data.ideal], method, {"bogus": 1})
    assert e5.value.field == "options.bogus"
    with pytest.raises(CalibrationError) as e6:
        calibrate(nom, [data.ideal], method, {"gauge": "off"})
    assert e6.value.field == "options.gauge"


def test_residue_needs_passive_joints(data: Data) -> None:
    from dataclasses import replace

    legs = tuple(
        replace(leg, dyads=tuple(replace(d, actuated=True) for d in leg.dyads))
        for leg in data.nominal.legs
    )
    with pytest.raises(CalibrationError) as exc:
        calibrate(data.nominal.replace(legs=legs), [data.ideal], "linear-residue")
    assert exc.value.field == "robot"


# ----------------------------------------------------------------- result
def test_result_fields_and_document(ideal_results: dict[str, Any], data: Data) -> None:
    assert set(METHODS) <= set(methods())
    res = ideal_results["linear-distance"]
    assert res.method == "linear-distance"
    assert res.nominal is data.nominal
    assert res.timings["identification_s"] > 0
    ident = res.identified
    assert len(ident["dt"]) == 3 and len(ident["dp"]) == 3
    m = res.metrics["calibration"]
    assert m["before"][METRIC_DISTANCE] > 10.0
    assert m["after"][METRIC_DISTANCE] < 1e-9
    assert m["after"][METRIC_RESIDUE] < 1e-9
    doc = to_result_document(res, full=True)
    assert doc["format"] == "parcal.result/1"


def test_residue_passive_update_modes_agree(data: Data) -> None:
    one = calibrate(data.nominal, [data.noisy], "linear-residue")
    newton = calibrate(data.nominal, [data.noisy], "linear-residue", {"passive_update": "newton"})
    for res in (one, newton):
        # the first progress value is the exact eq. 5.49 of the starting model
        assert res.history[0].value == pytest.approx(
            res.metrics["calibration"]["before"][METRIC_RESIDUE], rel=1e-9
        )
        assert res.history[-1].value == pytest.approx(
            res.metrics["calibration"]["after"][METRIC_RESIDUE], rel=1e-6
        )
    # run to convergence (not to the default ftol, where the two paths stop at different
    # points ~1e-6 rad apart), both reach the same model (ii) solution
    tight = {"ftol": 1e-12}
    one = calibrate(data.nominal, [data.noisy], "linear-residue", tight)
    newton = calibrate(
        data.nominal, [data.noisy], "linear-residue", {"passive_update": "newton", **tight}
    )
    assert one.diagnostics["status"] == newton.diagnostics["status"] == "converged"
    a = metrics.passive_residue(one.robot, data.held.q)[0]
    b = metrics.passive_residue(newton.robot, data.held.q)[0]
    np.testing.assert_allclose(a, b, atol=1e-9)
    with pytest.raises(CalibrationError) as exc:
        calibrate(data.nominal, [data.noisy], "linear-residue", {"passive_update": "exact"})
    assert exc.value.field == "options.passive_update"


@pytest.mark.parametrize("method", METHODS)
def test_validation_sessions_give_held_out_metrics(data: Data, method: str) -> None:
    """``options.validation`` (as the service's jobs pass it) adds held-out metrics that
    agree with the independent metrics module; bad held-out data names the field."""
    res = calibrate(data.nominal, [data.ideal], method, {"validation": [data.held]})
    val = res.metrics["validation"]
    assert set(val) == {"before", "after"}
    before = val["before"]["mean_leg_end_distance_error_mm"]
    after = val["after"]["mean_leg_end_distance_error_mm"]
    assert before > 1.0 and after < 1e-6
    independent = metrics.evaluate(res.robot, [data.held])
    assert after == pytest.approx(independent["leg_end_distance_error_mm"]["mean"], abs=1e-9)
    bad = Session(kind="self-calibration", q=data.held.q[:, :5])
    with pytest.raises(CalibrationError, match=r"options\.validation\[0\]\.joint_values"):
        calibrate(data.nominal, [data.ideal], method, {"validation": [bad]})
