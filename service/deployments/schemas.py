"""Request and response bodies of the deployment and collection routes.

The request models check the shape (types, unknown fields, one of ``poses`` and
``plan``); :mod:`service.deployments.service` checks the rest: the deployer role, the
controller address (and ``PARCAL_CONTROLLERS``), the pose count and joint limits of the
configuration's robot.
"""

from __future__ import annotations

from typing import Annotated

from pydantic import Field

from service.common.schemas import FreeForm, RequestBody, ResponseBody, exactly_one
from service.common.types import MAX_ID
from service.versions.schemas import VersionRef

#: A controller address (``hub:///PATH``, ``hub://127.0.0.1:PORT``, ``virtual://CHANNEL``).
Controller = Annotated[
    str,
    Field(
        min_length=1,
        max_length=200,
        description="hub:///PATH, hub://127.0.0.1:PORT or virtual://CHANNEL",
        examples=["hub:///run/parcal/cell3.sock"],
    ),
]


class DeploymentCreate(RequestBody):
    """``POST /versions/{id}/deployments``: push this version to ``controller``."""

    controller: Controller


class ReferenceDeploymentCreate(RequestBody):
    """``POST /configurations/{id}/deployments``: push the version ``version`` names
    (``3``, ``"v3"``, ``"approved"``) to ``controller`` (default ``PARCAL_CONTROLLER_URL``)."""

    version: VersionRef
    controller: Controller | None = None
    move_alias: bool = Field(True, description="move 'deployed' once the push is verified")
    reason: str | None = None


class PosePlan(RequestBody):
    """``n_poses`` platform poses sampled inside the workspace (reproducible by ``seed``)."""

    n_poses: int = Field(ge=1)
    seed: int = Field(0, ge=0, le=MAX_ID)


class CollectionCreate(RequestBody):
    """``POST /configurations/{id}/collections``: exactly one of ``poses`` and ``plan``."""

    controller: Controller | None = Field(None, description="default PARCAL_CONTROLLER_URL")
    poses: list[list[float]] | None = Field(
        None, min_length=1, description="actuated joint targets per pose (rad or mm)"
    )
    plan: PosePlan | None = None

    _one_plan = exactly_one(
        "poses", "plan", "give exactly one of 'poses' (actuated targets) or 'plan'"
    )


# ------------------------------------------------------------------ responses
class DeploymentOut(ResponseBody):
    """A push of a version to a controller (field meanings: docs/deployments.md)."""

    id: int
    version_id: int
    controller: str
    status: str
    detail: str
    created_at: str
    created_by: int | None
    attempts: int
    tries: int
    nack_reason: str | None
    model_hash: str | None
    active_hash: str | None
    previous_hash: str | None
    transfer_id: int | None
    version_label: str | None
    move_alias: bool
    started_at: str | None
    finished_at: str | None
    #: the gateway's report once the push has ended
    outcome: FreeForm


class CollectionOut(ResponseBody):
    """A collection job: drive a pose plan through the gateway, store a session."""

    id: int
    configuration_id: int
    controller: str
    status: str
    n_poses: int
    plan_source: str
    session_id: int | None
    detail: str
    tries: int
    created_at: str
    created_by: int | None
    started_at: str | None
    finished_at: str | None
    poses: list[list[float]] | None = Field(None, description="the pose plan (with ?poses=true)")
