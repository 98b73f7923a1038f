"""Request and response bodies of the reconfiguration workflow routes (docs/workflow.md).

:class:`WorkflowStart` checks the shape of ``POST /workflows/reconfigure``;
:func:`service.workflows.engine.create` normalises the parameters and checks the rest
(the robot exists, the tracker, enough poses for the methods on this assembly).
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from service.common.schemas import AssemblyDocument, FreeForm, RequestBody, ResponseBody
from service.common.types import MAX_ID, BodyId
from service.workflows.engine import MAX_PLAN_POSES


class WorkflowPlan(RequestBody):
    """How many poses each measurement takes (defaults 30, 15, 10; seed 0)."""

    calibration_poses: int | None = Field(None, ge=3, le=MAX_PLAN_POSES)
    end_effector_poses: int | None = Field(None, ge=3, le=MAX_PLAN_POSES)
    validation_poses: int | None = Field(None, ge=3, le=MAX_PLAN_POSES)
    seed: int | None = Field(None, ge=0, le=MAX_ID)


class WorkflowMethods(RequestBody):
    """The calibration methods (defaults ``nonlinear`` and ``end-effector``)."""

    self_calibration: str | None = Field(None, min_length=1)
    end_effector: str | None = Field(None, min_length=1)


class WorkflowAcceptance(RequestBody):
    """When the validated model is good enough to deploy."""

    max_tool_position_rms_mm: float | None = Field(None, gt=0)


class WorkflowStart(RequestBody):
    """``POST /workflows/reconfigure``: rebuild a robot and deploy its calibrated model."""

    robot_id: BodyId
    assembly: AssemblyDocument
    label: str | None = Field(None, max_length=200, description="default 'reconfiguration'")
    controller: str | None = Field(None, description="default PARCAL_CONTROLLER_URL")
    tracker: str | None = Field(None, description="default 'simulated:thesis'")
    plan: WorkflowPlan | None = None
    methods: WorkflowMethods | None = None
    approval: Literal["auto", "manual"] | None = Field(None, description="default 'auto'")
    acceptance: WorkflowAcceptance | None = None


class WorkflowApprove(RequestBody):
    """``POST /workflows/{id}/approve``: a deployer's approval (and why)."""

    reason: str | None = None


# ------------------------------------------------------------------ responses
class WorkflowStepOut(ResponseBody):
    name: str
    index: int
    status: str
    attempt: int
    started_at: str | None
    finished_at: str | None
    output: FreeForm
    error: str | None


class WorkflowOut(ResponseBody):
    """A factory reconfiguration workflow: its parameters and every step's state."""

    id: int
    kind: str
    robot_id: int
    status: str
    current_step: str | None
    params: FreeForm
    steps: list[WorkflowStepOut]
    result: FreeForm
    error: str | None
    lease_owner: str | None
    lease_expires_at: str | None
    created_at: str
    updated_at: str
