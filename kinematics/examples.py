"""Built-in example robots.

- :func:`thesis_robot`: the 6-DOF R-R-R-S robot of section 6.1 (signs restored,
  see ``shared/reference-robot/README.md``), shipped as package data.
- :func:`thesis_errors`: the preset errors of Tables 6.1-6.2 and a home pose.
- :func:`thesis_robot_with_frame_errors`: the thesis robot with Table 6.1's
  dyad-frame errors (legs no longer with a closed-form inverse).
- :func:`section44_robot`: the workspace example of section 4.4 (signs restored,
  see ``docs/modules.md``).
"""

from __future__ import annotations

import json
from functools import cache
from importlib import resources
from typing import Any

import numpy as np
import scipy.linalg

from kinematics import se3
from kinematics.robot import Robot, with_T0


@cache
def _load(name: str) -> dict[str, Any]:
    text = resources.files("kinematics").joinpath("data", name).read_text()
    data: dict[str, Any] = json.loads(text)
    return data


def thesis_robot_document() -> dict[str, Any]:
    """The section 6.1 robot as a ``parcal.robot/1`` document (a fresh copy)."""
    return json.loads(json.dumps(_load("thesis_robot.json")))


def thesis_robot() -> Robot:
    """The nominal section 6.1 robot (three R-R-R-S legs, joints i2 passive)."""
    return Robot.from_dict(_load("thesis_robot.json"))


def thesis_errors() -> dict[str, Any]:
    """Preset errors of Tables 6.1-6.2 (``dt``, ``ds``, ``dq``, ``dp_*``) and the home pose."""
    return json.loads(json.dumps(_load("thesis_errors.json")))


def thesis_robot_with_frame_errors() -> Robot:
    """The thesis robot with the Table 6.1 dyad-frame errors: ``T0_true = expm(hat(dt)) @ T0``.

    The frame errors tilt the joint axes, so axes 1-2 of a leg no longer
    intersect: the inverse kinematics of this robot takes its numerical path.
    """
    rob = thesis_robot()
    dt = thesis_errors()["dt"]
    T0s = [
        np.stack(
            [scipy.linalg.expm(se3.hat(np.array(dt[i][j]))) @ d.T0 for j, d in enumerate(leg.dyads)]
        )
        for i, leg in enumerate(rob.legs)
    ]
    return with_T0(rob, T0s)


def section44_robot() -> Robot:
    """The workspace example of section 4.4 (revolute-pointer R-R-R-S legs, signs restored).

    Compiled from :func:`kinematics.modules.section44_assembly` and shipped as
    ``data/section44_robot.json``; docs/modules.md explains the restored signs.
    Joints i1 and i3 are actuated, i2 (roll about the first link) is passive.
    """
    return Robot.from_dict(_load("section44_robot.json"))
