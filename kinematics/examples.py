"""Built-in example robots.

- :func:`thesis_robot`: the 6-DOF R-R-R-S robot of section 6.1 (signs restored,
  see ``shared/reference-robot/README.md``), shipped as package data.
- :func:`thesis_errors`: the preset errors of Tables 6.1-6.2 and a home pose.
"""

from __future__ import annotations

import json
from functools import cache
from importlib import resources
from typing import Any

from kinematics.robot import Robot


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
