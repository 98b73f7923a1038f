"""Random robots of the thesis's leg families (issue 14, item 1), for test_random_robots_*.

30 robots from :func:`calibration.families.random_robot` (3 to 6 legs, revolute and
prismatic actuators, random dimensions) with random errors of Tables 6.1-6.2's
magnitudes on every parameter, platform points included (independent per point, so
the true leg-end distances differ from nominal). On ideal data each method must
predict held-out poses exactly -- loop closure and the passive joints to 1e-9 --
or refuse, saying why, where its model cannot represent the robot.

Three robots run in ``make test``; all 30 in the ``extended`` tier (``make test-all``),
and ``bench/random_robots.py`` prints the whole table (docs/beyond-thesis.md).
"""

from __future__ import annotations

from functools import cache

import pytest

from calibration.families import held_out_errors, ideal_case
from calibration.session import Session
from kinematics.robot import Robot

FAST = (2, 11, 18)  # a 6-leg robot, 3 prismatic-revolute legs, 3 revolute legs
SEEDS = [s if s in FAST else pytest.param(s, marks=pytest.mark.extended) for s in range(30)]


_ideal = cache(ideal_case)  # one simulation per robot for all the tests


def case(seed: int) -> tuple[Robot, Robot, Session, Session]:
    c = _ideal(seed)
    return c.nominal, c.true, c.calibration, c.validation


def tool_sessions(seed: int) -> tuple[Session, Session]:
    """Ideal end-effector sessions (tool poses) for calibration and held out."""
    c = _ideal(seed)
    return c.end_effector, c.tool_validation


def errors(robot: Robot, val: Session) -> tuple[float, float]:
    return held_out_errors(robot, val.meta["q_true"])
