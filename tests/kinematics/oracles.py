"""Independent oracles for the kinematics tests (scipy on the leg chains, no parcal solver)."""

from __future__ import annotations

import numpy as np
from scipy.optimize import least_squares

from kinematics import se3
from kinematics.robot import Robot


def leg_end_solution(robot: Robot, i: int, target: np.ndarray, q_leg0: np.ndarray) -> np.ndarray:
    """Joints of leg ``i`` putting its leg end on ``target`` (scipy LM from ``q_leg0``)."""
    sol = least_squares(
        lambda x: robot.leg_end_position(i, x) - target,
        q_leg0,
        method="lm",
        xtol=1e-15,
        ftol=1e-15,
    )
    return np.asarray(sol.x)


def closed_configuration(robot: Robot, T: np.ndarray, q0: np.ndarray) -> np.ndarray:
    """Joints putting every leg end on ``T p''_i`` (leg-wise least squares from ``q0``).

    Asserts that the leg ends reach their targets within 1e-9 mm.
    """
    targets = se3.transform_points(T, robot.platform_points)
    q = q0.copy()
    for i in range(robot.n_legs):
        sl = robot.leg_slice(i)
        q[sl] = leg_end_solution(robot, i, targets[i], q[sl])
    np.testing.assert_allclose(robot.leg_end_positions(q), targets, atol=1e-9)
    return q
