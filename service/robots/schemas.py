"""Request and response bodies of the robots and configurations routes.

A configuration is posted as ``{"robot": parcal.robot/1}``, ``{"assembly":
parcal.assembly/1}`` or a bare ``parcal.robot/1`` document, each with ``label`` and
``valid_from``; a robot as ``{"name", "description"}`` with optionally its first
configuration, or as a bare ``parcal.robot/1`` document (its name from the document).
The documents themselves are checked by the kinematics validation
(:mod:`service.robots.validation`), which names the field (``robot.legs[0].dyads[1].T0``).
"""

from __future__ import annotations

import datetime as dt
from typing import Annotated, Any, Literal

from pydantic import Discriminator, Field, Tag

from kinematics.robot import ROBOT_FORMAT
from service.common.schemas import (
    AssemblyDocument,
    DocumentBody,
    RequestBody,
    ResponseBody,
    RobotDocument,
)

Name = Annotated[str, Field(min_length=1, max_length=200, description="unique robot name")]
Label = Annotated[str, Field(max_length=200, description="a label of the configuration")]
#: ``valid_from``: ISO 8601 (``2026-12-01T08:00:00Z``); parsed by the service as before
#: (Python's ``fromisoformat``, which accepts more than RFC 3339).
ValidFrom = Annotated[
    str,
    Field(
        json_schema_extra={"format": "date-time"},
        description="when the assembly came into use (ISO 8601; default: now)",
    ),
]


def _is_robot_document(value: Any) -> str:
    return (
        "document" if isinstance(value, dict) and value.get("format") == ROBOT_FORMAT else "fields"
    )


class ConfigurationFields(RequestBody):
    """A configuration as ``{"robot": ...}`` or ``{"assembly": ...}`` (exactly one)."""

    robot: RobotDocument | None = None
    assembly: AssemblyDocument | None = None
    label: Label | None = None
    valid_from: ValidFrom | None = None


class BareRobotDocument(DocumentBody):
    """A bare ``parcal.robot/1`` document (every field of the format), with the
    configuration's ``label`` and ``valid_from`` beside the document's fields."""

    format: Literal["parcal.robot/1"]
    name: str | None = Field(default=None, description="the model's name")
    label: Label | None = None
    valid_from: ValidFrom | None = None


#: The body of ``POST /robots/{id}/configurations`` and ``PUT /configurations/{id}``.
ConfigurationIn = Annotated[
    Annotated[ConfigurationFields, Tag("fields")] | Annotated[BareRobotDocument, Tag("document")],
    Discriminator(_is_robot_document),
]


class RobotCreate(ConfigurationFields):
    """A robot, with its first configuration when ``robot`` or ``assembly`` is given."""

    name: Name
    description: str = ""


#: The body of ``POST /robots``: the fields, or a bare parcal.robot/1 document.
RobotIn = Annotated[
    Annotated[RobotCreate, Tag("fields")] | Annotated[BareRobotDocument, Tag("document")],
    Discriminator(_is_robot_document),
]


class RobotPatch(RequestBody):
    """The fields to change (a field left out or null keeps its value)."""

    name: Name | None = None
    description: str | None = None


# ------------------------------------------------------------------ responses
class References(ResponseBody):
    """How many sessions, versions and jobs refer to a configuration."""

    sessions: int
    versions: int
    jobs: int


class ConfigurationSummary(ResponseBody):
    """A configuration without its model (lists, the robot's first configuration)."""

    id: int
    robot_id: int
    label: str
    source_kind: Literal["dyad-model", "module-assembly"]
    valid_from: dt.datetime
    created_at: dt.datetime
    n_legs: int
    n_joints: int
    content_hash: str
    immutable: bool = Field(description="sessions, versions or jobs refer to it")
    references: References
    etag: str


class ConfigurationOut(ConfigurationSummary):
    """A configuration with its validated model (and the posted assembly, if it was one)."""

    robot: RobotDocument
    assembly: AssemblyDocument | None = Field(
        default=None, description="present when the configuration was posted as an assembly"
    )


class RobotOut(ResponseBody):
    id: int
    name: str
    description: str
    current_configuration_id: int | None
    created_at: dt.datetime
    updated_at: dt.datetime
    etag: str


class RobotCreated(RobotOut):
    """A new robot; ``configuration`` when it was created with one."""

    configuration: ConfigurationSummary | None = None
