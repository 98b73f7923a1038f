"""The nonlinear model, and end-effector calibration after it, exact on every random robot.

Issue 14, item 1; the robots and the ideal sessions come from ``random_cases``.
"""

from __future__ import annotations

import numpy as np
import pytest

from calibration import nonlinear as nl
from calibration.api import calibrate
from calibration.families import tool_errors
from kinematics.fk import rigid_fit
from tests.calibration.random_cases import SEEDS, case, errors, tool_sessions


@pytest.mark.parametrize("seed", SEEDS)
def test_nonlinear_is_exact_on_every_robot(seed: int) -> None:
    nom, true, cal, val = case(seed)
    assert np.abs(true.distances - nom.distances).max() > 0.1  # the platform has errors
    before = errors(nom, val)
    res = calibrate(nom, [cal], "nonlinear")
    d = res.diagnostics
    assert d["status"] == "converged", d["solver_message"]
    assert d["rank"] == d["expected_rank"]
    closure, passive = errors(res.robot, val)
    assert before[0] > 0.1 and closure <= 1e-9 and passive <= 1e-9, (before, closure, passive)
    # the platform points are the rigid shape of the leg ends, not its mirror image (the
    # distances alone allow both: robots 8 and 14 ended mirrored, 3.8 / 4.5 mm off)
    ends = res.robot.leg_end_positions(np.asarray(val.meta["q_true"]))
    assert rigid_fit(res.robot.platform_points, ends)[1].max() <= 1e-9


@pytest.mark.parametrize("seed", SEEDS)
def test_self_then_end_effector_calibration_is_exact(seed: int) -> None:
    """nonlinear, then end-effector on its result: the tool predicted exactly on held-out
    poses. Joint angles cannot see a uniform scale of an all-revolute robot: there the user
    gives one known length (a leg-end distance), as a real cell would measure it."""
    nom, true, cal, _ = case(seed)
    ee, val = tool_sessions(seed)
    opts: dict[str, object] = {}
    if nl.has_scale_gauge(nom):
        opts = {"known_length": {"legs": [1, 2], "mm": float(true.distances[0])}}
    self_cal = calibrate(nom, [cal], "nonlinear", opts)
    res = calibrate(self_cal.robot, [ee], "end-effector")
    err = tool_errors(res.robot, true, val.meta["q_true"], val.meta["T_base_platform_true"])
    assert err <= 1e-8, err
