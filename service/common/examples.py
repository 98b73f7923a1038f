"""Request examples for the OpenAPI document (built from the section 6.1 robot)."""

from __future__ import annotations

from functools import lru_cache
from typing import Any


@lru_cache(maxsize=1)
def robot_doc() -> dict[str, Any]:
    from kinematics.examples import thesis_robot_document

    return thesis_robot_document()


def session_doc() -> dict[str, Any]:
    return {
        "format": "parcal.session/1",
        "kind": "self-calibration",
        "robot": robot_doc().get("name", "thesis-6.1-rrrs"),
        "units": {"length": "mm", "angle": "rad"},
        "joint_values": [[[0.1, 0.2, -0.3], [0.0, 0.1, 0.2], [-0.1, 0.3, 0.1]]],
    }


def ex(summary: str, value: Any) -> dict[str, Any]:
    return {"summary": summary, "value": value}
