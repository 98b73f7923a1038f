"""Integrated calibration exact on every random robot (issue 14, item 1).

The robots and the ideal sessions come from ``random_cases``. The nominal robot of
a 4- to 6-leg robot does not close at most true actuated readings, so the iteration
starts from the nonlinear self-calibration and end-effector calibration
(:func:`calibration.integrated.start_robot`); from there it must converge, say so,
and predict held-out tool poses to 1e-8 mm.
"""

from __future__ import annotations

import pytest

from calibration.api import calibrate
from calibration.families import tool_errors
from tests.calibration.random_cases import SEEDS, case, tool_sessions


@pytest.mark.parametrize("seed", SEEDS)
def test_integrated_calibration_is_exact(seed: int) -> None:
    nom, true, cal, _ = case(seed)
    ee, val = tool_sessions(seed)
    res = calibrate(nom, [cal, ee], "integrated")
    d = res.diagnostics
    assert d["status"] == "converged", d["solver_message"]
    assert d["rank"] == d["expected_rank"]
    assert d["start"]["model"] == "self-calibration", d["start"]
    err = tool_errors(res.robot, true, val.meta["q_true"], val.meta["T_base_platform_true"])
    assert err <= 1e-8, err
    before = tool_errors(nom, true, val.meta["q_true"], val.meta["T_base_platform_true"])
    assert before > 0.1  # the errors are there to be found (inf: nominal FK fails)
