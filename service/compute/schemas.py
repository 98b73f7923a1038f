"""Request and response bodies of the FK, IK and workspace routes.

The shapes that do not depend on the robot are checked here (nested lists of numbers,
4x4 poses, bounds); the ones that do (legs and joints per leg, poses per request)
by :mod:`service.compute.views`, which names the pose and leg (``joint_values[0][1]``).
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import AfterValidator, Field, WithJsonSchema

from service.common.schemas import RequestBody, ResponseBody, field_error
from service.common.types import MAX_ID

#: At most this many samples in a workspace picture.
MAX_WORKSPACE_SAMPLES = 50_000

_NUMBER = (int, float)


def _is_pose(m: Any) -> bool:
    return (
        isinstance(m, list)
        and len(m) == 4
        and all(
            isinstance(row, list)
            and len(row) == 4
            and all(isinstance(x, _NUMBER) and not isinstance(x, bool) for x in row)
            for row in m
        )
    )


def _poses(value: list[Any]) -> list[Any]:
    """One 4x4 pose or a non-empty list of them (a ragged one names the pose)."""
    if not _is_pose(value):
        for p, pose in enumerate(value):
            if not _is_pose(pose):
                raise field_error(f"[{p}]", "must be a 4x4 matrix of numbers")
    return value


_ROW4 = {"type": "array", "items": {"type": "number"}, "minItems": 4, "maxItems": 4}
_POSE = {"type": "array", "items": _ROW4, "minItems": 4, "maxItems": 4}

#: ``T_base_platform`` of an IK request.
Poses = Annotated[
    list[Any],
    Field(min_length=1),
    AfterValidator(_poses),
    WithJsonSchema(
        {
            "oneOf": [_POSE, {"type": "array", "minItems": 1, "items": _POSE}],
            "description": "one 4x4 pose or a list of them (mm)",
        }
    ),
]


class FkIn(RequestBody):
    joint_values: Annotated[
        list[list[list[float]]],
        Field(min_length=1, description="[pose][leg][dyad] joint values (rad, mm)"),
    ]
    mode: Literal["numerical", "sensor"] = Field(
        default="numerical",
        description="numerical: from the actuated joints (the passive values are the start "
        "guess); sensor: from every joint",
    )


class IkIn(RequestBody):
    T_base_platform: Poses


class WorkspaceIn(RequestBody):
    R_base_platform: (
        Annotated[
            list[Annotated[list[float], Field(min_length=3, max_length=3)]],
            Field(min_length=3, max_length=3, description="the platform's orientation (3x3)"),
        ]
        | None
    ) = None
    n_samples: Annotated[int, Field(ge=100, le=MAX_WORKSPACE_SAMPLES)] = 20_000
    seed: Annotated[int, Field(ge=0, le=MAX_ID)] | None = None
    section_z: (
        Annotated[
            list[float], Field(min_length=1, max_length=8, description="section heights (mm)")
        ]
        | None
    ) = None


# ------------------------------------------------------------------ responses
Matrices = list[list[list[float | None]]]


class FkNumericalOut(ResponseBody):
    """Per pose: the platform pose, every joint, and how the solver ended (NaN: null)."""

    format: Literal["parcal.fk/1"]
    mode: Literal["numerical"]
    T_base_platform: Matrices
    joint_values: Matrices
    converged: list[bool]
    status: list[str]
    residual: list[float | None]
    iterations: list[int]


class FkSensorOut(ResponseBody):
    """Per pose: the platform pose fitted to every joint, and the fit's residual."""

    format: Literal["parcal.fk/1"]
    mode: Literal["sensor"]
    T_base_platform: Matrices
    fit_residual: list[float | None]


FkOut = Annotated[FkNumericalOut | FkSensorOut, Field(discriminator="mode")]


class IkOut(ResponseBody):
    """Per pose, every valid branch as [leg][dyad] joint values."""

    format: Literal["parcal.ik/1"]
    solutions: list[list[list[list[float]]]]
