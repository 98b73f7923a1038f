"""Why the linear models are exact on random robots (issue 14, item 1), piece by piece.

The property test is ``test_random_robots_linear``; these check the mechanisms
(calibration/linear.py, docs/linear-exactness.md): the step metric weighs a
rotation as rad x L, the solver never calls a stalled or creeping iteration
converged, and linear-residue restarts from the linear-distance estimate when
it does not converge from the nominal model.
"""

from __future__ import annotations

import numpy as np
import pytest

from calibration import linear as ln
from calibration.api import CalibrationError, calibrate
from calibration.error_model import ParameterLayout
from calibration.simulation import make_true_robot, simulate_session, thesis_true_errors
from kinematics.examples import thesis_robot
from tests.calibration.random_cases import case, errors


def test_step_metric_weighs_rotations_by_the_lever_arm() -> None:
    robot = thesis_robot()
    lay = ParameterLayout.for_robot(
        robot.replace(leg_end_distances=robot.distances), distances=True
    )
    L = ln.length_scale(robot)
    scale = ln.step_metric(lay, L)
    s = lay.dyad_slice(1, 2)
    # gauge coordinates z = dx / scale: a rotation w counts as w L (mm at the lever arm)
    np.testing.assert_array_equal(scale[s], [1.0, 1.0, 1.0, 1 / L, 1 / L, 1 / L])
    assert np.all(scale[lay.leg_end_slice(0)] == 1.0)
    assert np.all(scale[lay.distances_slice()] == 1.0)


def test_first_step_on_a_prismatic_robot_lowers_the_residual() -> None:
    # random robot 29 (legs PRr, PrR, RRr): with rotations weighed rad / L the first
    # step multiplied the residual by 30 and the iteration stalled at 10 mm
    nom, _, cal, val = case(29)
    res = calibrate(nom, [cal], "linear-distance", {"damping": 0.0})
    h = [e.value for e in res.history]
    assert h[1] < 0.1 * h[0]
    assert res.diagnostics["status"] == "converged"
    assert max(errors(res.robot, val)) <= 1e-9


def test_residue_from_the_nominal_model_is_not_called_converged() -> None:
    # random robot 11 (3 x PRr): the residues start at 0.1-0.5 rad; from the nominal
    # model the iteration does not reach the solution -- and must not say it did
    nom, _, cal, val = case(11)
    res = calibrate(nom, [cal], "linear-residue", {"start": "nominal"})
    d = res.diagnostics
    assert max(errors(res.robot, val)) > 1e-3  # the model is wrong ...
    assert d["status"] in ("stalled", "max_iterations")  # ... and the status says so
    assert d["message"] and d["start"] == {"model": "starting robot"}
    # the default restarts from the linear-distance estimate, and is exact
    auto = calibrate(nom, [cal], "linear-residue")
    assert auto.diagnostics["status"] == "converged"
    assert auto.diagnostics["start"]["model"] == "linear-distance estimate"
    assert auto.diagnostics["start"]["reason"].startswith(f"from the starting robot: {d['status']}")
    assert max(errors(auto.robot, val)) <= 1e-9
    # one history, iterations numbered on through the restart, metrics named per model
    its = [e.iteration for e in auto.history]
    assert its == sorted(its)
    assert {e.metric for e in auto.history} == {ln.METRIC_RESIDUE, ln.METRIC_DISTANCE}


@pytest.mark.parametrize("method", ["linear-distance", "linear-residue"])
def test_every_stop_says_why(method: str) -> None:
    nominal = thesis_robot()
    sess = simulate_session(make_true_robot(nominal, thesis_true_errors()), 40, seed=3)
    short = calibrate(nominal, [sess], method, {"max_iterations": 1, "start": "nominal"})
    assert short.diagnostics["status"] == "max_iterations"
    assert "options.max_iterations" in short.diagnostics["message"]
    full = calibrate(nominal, [sess], method)
    d = full.diagnostics
    assert d["status"] == "converged" and d["message"]
    if d["stop_reason"] in ("step_below_xtol", "metric_change_below_ftol"):
        # the loose tests are confirmed by the Gauss-Newton step's promise
        assert d["predicted_decrease"] <= 1e-4 or full.history[-1].value < 1e-11


@pytest.mark.parametrize(("key", "value"), [("start", "distance"), ("gtol", -1.0)])
def test_new_options_are_checked(key: str, value: object) -> None:
    nominal = thesis_robot()
    sess = simulate_session(nominal, 30, seed=1)
    with pytest.raises(CalibrationError) as ei:
        calibrate(nominal, [sess], "linear-residue", {key: value})
    assert ei.value.field == f"options.{key}"


def test_residue_that_gives_up_on_ideal_data_restarts() -> None:
    # random robot 75 (3 x RRr, outside the 30 of the property test): from the nominal
    # model the residues of 18 of 60 ideal poses look like outliers
    nom, _, cal, val = case(75)
    with pytest.raises(CalibrationError, match="look like outliers") as ei:
        calibrate(nom, [cal], "linear-residue", {"start": "nominal"})
    assert ei.value.field == "sessions"
    res = calibrate(nom, [cal], "linear-residue")
    assert res.diagnostics["status"] == "converged"
    assert res.diagnostics["start"]["model"] == "linear-distance estimate"
    assert "look like outliers" in res.diagnostics["start"]["reason"]
    assert max(errors(res.robot, val)) <= 1e-9
