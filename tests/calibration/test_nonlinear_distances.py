"""The nonlinear model with identified leg-end distances (issue 14, item 1).

A real platform is not exact: with platform-point errors that make the three true
leg-end distances differ from nominal and from each other, the model that takes the
nominal distances as exact cannot fit ideal data, and the one that identifies them
(the default) fits them exactly, with the scale fixed by the nominal perimeter or by
a length the user knows.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from calibration import nonlinear as nl
from calibration.api import CalibrationError, calibrate
from calibration.metrics import passive_residue
from calibration.session import Session
from calibration.simulation import (
    Noise,
    NoiseModel,
    make_true_robot,
    random_true_errors,
    simulate_session,
)
from kinematics.examples import section44_robot, thesis_robot
from kinematics.robot import Robot


def _platform_case(robot: Robot, seed: int) -> tuple[Robot, Session, Session]:
    """A true robot whose platform points have independent errors, ideal sessions."""
    true = make_true_robot(robot, random_true_errors(robot, seed, common_platform_shift=False))
    cal = simulate_session(true, 120, seed=300 + seed)
    val = simulate_session(true, 30, seed=400 + seed)
    return true, cal, val


@pytest.mark.parametrize("make", [thesis_robot, section44_robot], ids=["thesis", "section44"])
def test_platform_errors_are_fitted_exactly(make: Callable[[], Robot]) -> None:
    nom = make()
    true, cal, val = _platform_case(nom, 7)
    # the true distances differ from nominal and from each other by up to a few mm
    assert np.abs(true.distances - nom.distances).max() > 0.5
    res = calibrate(nom, [cal], "nonlinear", {"validation": [val]})
    d = res.diagnostics
    assert d["distances"] == "identify" and d["status"] == "converged"
    assert d["rank"] == d["expected_rank"] == 41
    # held-out: loops closed and passive joints predicted at the level of round-off
    assert res.metrics["validation"]["after"][nl.METRIC] < 1e-9
    dq, ok = passive_residue(res.robot, val.q)
    assert ok.all() and np.abs(dq).max() < 1e-9
    # the scale gauge: the perimeter keeps its nominal value; the shape is the true one
    assert abs(res.robot.distances.sum() - nom.distances.sum()) < 1e-9
    ratio = res.robot.distances / true.distances
    assert np.ptp(ratio) < 1e-9
    # the model of eq. 5.11 (nominal distances exact) cannot fit these data
    old = calibrate(nom, [cal], "nonlinear", {"distances": "nominal", "validation": [val]})
    assert old.metrics["validation"]["after"][nl.METRIC] > 1e-4


def test_a_known_length_fixes_the_scale_instead() -> None:
    nom = thesis_robot()
    true, cal, val = _platform_case(nom, 3)
    a12 = float(true.distances[0])
    res = calibrate(nom, [cal], "nonlinear", {"known_length": {"legs": [1, 2], "mm": a12}})
    # with the true length known, the identified distances are the true ones
    np.testing.assert_allclose(res.robot.distances, true.distances, atol=1e-8)
    assert "known length 1-2" in res.diagnostics["gauge"]
    # the gauge does not change what the model predicts
    dq, ok = passive_residue(res.robot, val.q)
    assert ok.all() and np.abs(dq).max() < 1e-9


@pytest.mark.parametrize(
    ("options", "field", "words"),
    [
        ({"distances": "free"}, "options.distances", "identify, nominal"),
        ({"known_length": {"legs": [1, 1], "mm": 300.0}}, "options.known_length.legs", "two"),
        ({"known_length": {"legs": [1, 4], "mm": 300.0}}, "options.known_length.legs", "1..3"),
        ({"known_length": {"legs": [1, 2], "mm": -1.0}}, "options.known_length.mm", "> 0"),
        ({"known_length": {"legs": [1, 2]}}, "options.known_length", "legs"),
        (
            {"known_length": {"legs": [1, 2], "mm": 300.0}, "distances": "nominal"},
            "options.known_length",
            "nominal distances",
        ),
    ],
)
def test_bad_distance_options_name_the_field(
    options: dict[str, object], field: str, words: str
) -> None:
    nom = thesis_robot()
    cal = simulate_session(nom, 20, seed=1)
    with pytest.raises(CalibrationError) as ei:
        calibrate(nom, [cal], "nonlinear", options)
    assert ei.value.field == field and words in str(ei.value)


def test_scale_direction_is_an_exact_symmetry_of_the_angles() -> None:
    """Scaling every length (fix_scale's move) leaves the residuals of ideal data at 0."""
    nom = thesis_robot()
    _, cal, _ = _platform_case(nom, 5)
    res = calibrate(nom, [cal], "nonlinear")
    x = nl.layout_for(nom).pack(nl.identified_errors(res.robot, nom))
    for mm in (100.0, 450.0):
        xs = nl.fix_scale(nom, x, (0, 1, mm))
        r, _ = nl.distance_residuals(nom, xs, cal.q)
        cal_s = nl.calibrated_robot(nom, xs)
        assert abs(cal_s.distances[0] - mm) < 1e-9 and np.abs(r).max() < 1e-9 * mm


@pytest.mark.parametrize("known", [False, True], ids=["perimeter", "known-length"])
def test_noisy_solution_is_the_minimum_among_the_models_of_the_gauge_length(known: bool) -> None:
    """Issue 14, item 2: the solve is constrained to the gauge, not scaled afterwards.

    At the minimum of the cost ``|r|^2 / 2`` among the models whose gauge length (the
    leg-end perimeter, or the known distance) has its value, the gradient ``J^T r`` is
    parallel to the gradient ``g`` of that length (Lagrange). Minimising off the scale
    direction and scaling afterwards gives a point where it is not (measured on these
    data: the part of ``J^T r`` off ``g`` was 0.94 / 0.97 of ``|J^T r|``; 2e-6 / 1.2e-5
    with the constrained solve, the level of its stop at ``ftol`` 1e-12).
    """
    nom = thesis_robot()
    true = make_true_robot(nom, random_true_errors(nom, 7, common_platform_shift=False))
    noise = NoiseModel(passive=Noise("uniform", 0.002))
    cal = simulate_session(true, 50, seed=11, noise=noise)
    a31 = float(true.distances[2])  # legs 3-1, the third ring pair
    opts = {"known_length": {"legs": [1, 3], "mm": a31}} if known else {}
    res = calibrate(nom, [cal], "nonlinear", opts)
    lay = nl.layout_for(nom)
    x = lay.pack(nl.identified_errors(res.robot, nom))
    r, J = nl.distance_residuals(nom, x, cal.q, jacobian=True)
    assert J is not None and np.abs(r).max() > 1e-2  # noisy: far from an exact fit

    def length(y: np.ndarray) -> float:
        a = nl.calibrated_robot(nom, y).distances
        return float(a[2]) if known else float(a.sum())

    target = a31 if known else float(nom.distances.sum())
    assert abs(length(x) - target) < 1e-9
    g = np.zeros_like(x)
    for k in range(lay.groups["platform_points"].start, x.size):
        e = np.zeros_like(x)
        e[k] = 1e-6
        g[k] = (length(x + e) - length(x - e)) / 2e-6
    grad = J.T @ r.ravel()
    off = grad - g * (g @ grad) / (g @ g)
    assert np.linalg.norm(off) <= 1e-3 * np.linalg.norm(grad), np.linalg.norm(off)
