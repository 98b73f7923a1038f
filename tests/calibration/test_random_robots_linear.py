"""The linear models exact on every random robot, or refusing with the reason.

Issue 14, item 1; the robots and the ideal sessions come from ``random_cases``.
Where a model cannot represent the robot the refusal names the field and gives
the count that proves it (calibration/linear.py, "Where the models cannot
represent the robot"); everywhere else the identified model predicts held-out
poses to 1e-9 and its solver says it converged.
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
    N = nom.n_legs
    if method == "linear-distance" and N > 3:
        with pytest.raises(CalibrationError, match="rigid platform") as ei:
            calibrate(nom, [cal], method)
        assert ei.value.field == "robot"
        assert f"needs 3N - 6 = {3 * N - 6} distances" in ei.value.reason
        return
    if method == "linear-residue" and n_passive > N:
        with pytest.raises(CalibrationError, match="cannot be predicted") as ei:
            calibrate(nom, [cal], method)
        assert ei.value.field == "robot"
        assert f"G_q is {N} x {n_passive}" in ei.value.reason
        return
    res = calibrate(nom, [cal], method)
    closure, passive = errors(res.robot, val)
    assert closure <= 1e-9 and passive <= 1e-9, (closure, passive, res.diagnostics["message"])
    assert res.diagnostics["status"] == "converged", res.diagnostics["message"]
    assert res.outliers == []  # ideal data: no pose is an outlier
