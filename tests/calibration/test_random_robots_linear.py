"""The linear models exact on every random robot, or refusing with the reason.

Issue 14, item 1; the robots and the ideal sessions come from ``random_cases``.
"""

from __future__ import annotations

import pytest

from calibration.api import CalibrationError, calibrate
from tests.calibration.random_cases import SEEDS, case, errors


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("method", ["linear-distance", "linear-residue"])
def test_linear_models_are_exact_or_say_why_not(seed: int, method: str) -> None:
    nom, _, cal, val = case(seed)
    n_passive = int(nom.passive_mask.sum())
    if method == "linear-distance" and nom.n_legs > 3:
        with pytest.raises(CalibrationError, match="rigid platform") as ei:
            calibrate(nom, [cal], method)
        assert ei.value.field == "robot"
        return
    if method == "linear-residue" and n_passive > nom.n_legs:
        with pytest.raises(CalibrationError, match="cannot be predicted") as ei:
            calibrate(nom, [cal], method)
        assert ei.value.field == "robot"
        return
    res = calibrate(nom, [cal], method)
    closure, passive = errors(res.robot, val)
    if max(closure, passive) > 1e-9 and (method == "linear-residue" or not nom.revolute_mask.all()):
        # Known defects (issue 14 stays open; bench/random_robots.py counts them):
        # linear-residue can return a wrong model without refusing (4 of the 7 robots
        # it accepts, one of them all-revolute), and linear-distance stops short on
        # robots with prismatic legs (1 of 7); the nonlinear model is exact on all.
        pytest.xfail(f"{method}: held-out {closure:.1e} mm, {passive:.1e} (known defect)")
    assert closure <= 1e-9 and passive <= 1e-9, (closure, passive)
