"""The factory reconfiguration workflow: recorded, inspectable, resumable steps.

A robot is rebuilt from its modules; this workflow takes it from the new
module assembly to a calibrated model running on the controller::

    configure -> check -> plan -> collect -> self_calibration -> end_effector
              -> validation -> approval -> deploy

=================  ===========================================================
step               what it does (output recorded in ``workflow_steps``)
=================  ===========================================================
configure          new configuration from the ``parcal.assembly/1`` (validated)
check              mobility (eq. 3.1), the 6-DOF conditions of section 3.2,
                   positioning workspace at the home orientation (volume > 0)
plan               measurement poses inside the workspace (seeded), checked
                   against the workspace (eq. 4.57) and the joint limits
collect            drives the (simulated) robot through the plan via the
                   PowerCube gateway, reads every joint; the tracker measures
                   T_{B0,E} at the end-effector poses; stores 3 sessions:
                   self-calibration, end-effector, held-out end-effector
self_calibration   calibration job (``nonlinear`` by default) -> version
end_effector       ``end-effector`` job on top of it -> the final version
validation         accuracy of the nominal and the calibrated model on the
                   held-out poses (tool position deviation, eq. 5.62;
                   leg-end distance error, eq. 5.34); must improve
approval           ``candidate`` alias; ``approved`` at once (approval
                   ``auto``) or by ``POST /workflows/{id}/approve``
deploy             ``deployed`` alias, deployment record, push through the
                   gateway and check of the controller's active model hash
=================  ===========================================================

Crash safety: a step's database effects (configuration, sessions, job ids,
alias moves, the deployment row) are committed in the same transaction as the
step output that names them, so a step that ran again after a crash finds
them and does not repeat them. Effects outside the database are repeatable:
collecting again re-measures, pushing again uses the same transfer id (the
controller treats it as a retry). A runner holds a lease on the workflow;
:func:`resume` takes a failed or abandoned (lease expired) workflow back.
"""

from __future__ import annotations

import datetime as dt
import json
import logging
import os
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from sqlalchemy import or_, select, update
from sqlalchemy.orm import Session

from kinematics.robot import Robot
from service.auth.models import ApiToken, Role
from service.auth.service import Principal
from service.common.types import is_id
from service.db import Database, utcnow
from service.problems import Problem, invalid
from service.workflows.models import Workflow, WorkflowStep

log = logging.getLogger("parcal.workflows")

KIND = "reconfigure"
STEPS = (
    "configure",
    "check",
    "plan",
    "collect",
    "self_calibration",
    "end_effector",
    "validation",
    "approval",
    "deploy",
)
LEASE_SECONDS = 120.0
DEFAULT_PLAN = {
    "calibration_poses": 30,
    "end_effector_poses": 15,
    "validation_poses": 10,
    "seed": 0,
}
MAX_PLAN_POSES = 500

GatewayFactory = Callable[[str, Robot], Any]
#: A measuring device: joint readings (P, n_joints) -> measured tool poses T_{B0,E} (P, 4, 4).
Tracker = Callable[[np.ndarray], np.ndarray]


class _NoHeaders:
    """Stands in for a request without conditional headers (set_alias checks If-Match)."""

    def __init__(self) -> None:
        self.headers: dict[str, str] = {}


_NO_HEADERS = _NoHeaders()


class SimulatedCrash(RuntimeError):
    """Raised by :func:`run` after a step when ``crash_after`` names it (tests, demos)."""


class StepFailed(RuntimeError):
    """A step cannot complete; the workflow fails with this message (``resume`` retries)."""


@dataclass
class Runtime:
    """What a runner needs besides the database (injectable in tests)."""

    gateway_factory: GatewayFactory | None = None
    tracker_factory: Callable[[str, Robot], Tracker] | None = None
    max_poses: int = 10_000
    job_timeout: float = 600.0


# ------------------------------------------------------------------ params
def _int(params: dict[str, Any], key: str, lo: int, hi: int, path: str) -> int:
    v = params.get(key)
    if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
        raise invalid(f"{path}.{key}", f"must be an integer in [{lo}, {hi}]")
    return v


def check_params(body: Any) -> dict[str, Any]:
    """Validate a ``POST /workflows/reconfigure`` body; returns the normalised parameters."""
    if not isinstance(body, dict):
        raise invalid("body", "must be a JSON object")
    known = {
        "robot_id",
        "assembly",
        "label",
        "controller",
        "tracker",
        "plan",
        "methods",
        "approval",
        "acceptance",
    }
    extra = set(body) - known
    if extra:
        raise invalid(sorted(extra)[0], f"unknown field; known: {', '.join(sorted(known))}")
    rid = body.get("robot_id")
    if not is_id(rid):
        raise invalid("robot_id", "required: the id of the robot being reconfigured (1 to 2^31-1)")
    if not isinstance(body.get("assembly"), dict):
        raise invalid("assembly", "required: a parcal.assembly/1 module assembly")
    ctl = body.get("controller")
    if not isinstance(ctl, str) or not ctl.strip():
        raise invalid(
            "controller",
            "required (the server has no PARCAL_CONTROLLER_URL): the controller bus, "
            "e.g. hub:///tmp/pc.sock",
        )
    tracker = body.get("tracker", "simulated:thesis")
    if not isinstance(tracker, str) or not tracker.startswith("simulated:"):
        raise invalid("tracker", "only simulated trackers are available: 'simulated:thesis'")
    plan = {**DEFAULT_PLAN, **(body.get("plan") or {})}
    if not isinstance(body.get("plan", {}), dict):
        raise invalid("plan", "must be an object")
    for key in ("calibration_poses", "end_effector_poses", "validation_poses"):
        _int(plan, key, 3, MAX_PLAN_POSES, "plan")
    _int(plan, "seed", 0, 2**31 - 1, "plan")
    if set(plan) - set(DEFAULT_PLAN):
        raise invalid(f"plan.{sorted(set(plan) - set(DEFAULT_PLAN))[0]}", "unknown field")
    methods = {"self_calibration": "nonlinear", "end_effector": "end-effector"}
    mbody = body.get("methods") or {}
    if not isinstance(mbody, dict) or set(mbody) - set(methods):
        raise invalid("methods", "an object with self_calibration and/or end_effector")
    methods.update(mbody)
    approval = body.get("approval", "auto")
    if approval not in ("auto", "manual"):
        raise invalid("approval", "must be 'auto' or 'manual'")
    acceptance = body.get("acceptance") or {}
    if not isinstance(acceptance, dict) or set(acceptance) - {"max_tool_position_rms_mm"}:
        raise invalid("acceptance", "an object with max_tool_position_rms_mm")
    limit = acceptance.get("max_tool_position_rms_mm")
    if limit is not None and (
        isinstance(limit, bool) or not isinstance(limit, int | float) or not limit > 0
    ):
        raise invalid("acceptance.max_tool_position_rms_mm", "must be a positive number (mm)")
    label = body.get("label", "reconfiguration")
    if not isinstance(label, str) or len(label) > 200:
        raise invalid("label", "must be a string of at most 200 characters")
    return {
        "robot_id": rid,
        "assembly": body["assembly"],
        "label": label,
        "controller": ctl.strip(),
        "tracker": tracker,
        "plan": plan,
        "methods": methods,
        "approval": approval,
        "acceptance": acceptance,
    }


def _check_plan_poses(params: dict[str, Any]) -> None:
    """422 on ``plan.calibration_poses`` / ``plan.end_effector_poses`` when the plan has
    too few poses for the chosen methods on this assembly (docs/chaos.md finding 4: the
    workflow used to collect, then fail, and fail again on every resume)."""
    from service.jobs.poses import pose_shortfall
    from service.robots.validation import assembly_to_robot

    try:
        robot = assembly_to_robot(params["assembly"])
    except Problem:  # the configure step reports a bad assembly with its field
        return
    plan, methods = params["plan"], params["methods"]
    for step, key in (
        ("self_calibration", "calibration_poses"),
        ("end_effector", "end_effector_poses"),
    ):
        reason = pose_shortfall(robot, str(methods[step]), int(plan[key]))
        if reason is not None:
            raise invalid(f"plan.{key}", f"{reason} for methods.{step} {methods[step]!r}")


# ------------------------------------------------------------------ records
def create(db: Session, body: Any, who: Principal) -> Workflow:
    """Store a new workflow (``queued``) with its pending steps; the caller commits."""
    from service.robots.service import get_robot

    params = check_params(body)
    if not who.allows(Role.deployer):
        raise Problem(
            403,
            "Forbidden",
            "the reconfiguration workflow deploys the model: it needs the deployer role",
            slug="forbidden",
        )
    get_robot(db, params["robot_id"])
    _check_plan_poses(params)
    wf = Workflow(
        kind=KIND,
        robot_id=params["robot_id"],
        status="queued",
        current_step=STEPS[0],
        params_json=json.dumps(params),
        result_json="{}",
        created_by_id=who.token_id,
    )
    db.add(wf)
    db.flush()
    for k, name in enumerate(STEPS):
        db.add(
            WorkflowStep(workflow_id=wf.id, index=k, name=name, status="pending", output_json="{}")
        )
    db.flush()
    return wf


def get(db: Session, workflow_id: int) -> Workflow:
    wf = db.get(Workflow, workflow_id)
    if wf is None:
        raise Problem(404, "Not found", f"workflow {workflow_id} does not exist", slug="not-found")
    return wf


def steps_of(db: Session, workflow_id: int) -> list[WorkflowStep]:
    return list(
        db.scalars(
            select(WorkflowStep)
            .where(WorkflowStep.workflow_id == workflow_id)
            .order_by(WorkflowStep.index)
        )
    )


def _iso(t: dt.datetime | None) -> str | None:
    return t.isoformat() if t is not None else None


def view(db: Session, wf: Workflow) -> dict[str, Any]:
    """The workflow with every step's state and output."""
    return {
        "id": wf.id,
        "kind": wf.kind,
        "robot_id": wf.robot_id,
        "status": wf.status,
        "current_step": wf.current_step,
        "params": json.loads(wf.params_json),
        "steps": [
            {
                "name": s.name,
                "index": s.index,
                "status": s.status,
                "attempt": s.attempt,
                "started_at": _iso(s.started_at),
                "finished_at": _iso(s.finished_at),
                "output": json.loads(s.output_json),
                "error": s.error,
            }
            for s in steps_of(db, wf.id)
        ],
        "result": json.loads(wf.result_json),
        "error": wf.error,
        "lease_owner": wf.lease_owner,
        "lease_expires_at": _iso(wf.lease_expires_at),
        "created_at": wf.created_at.isoformat(),
        "updated_at": wf.updated_at.isoformat(),
    }


def list_workflows(db: Session, after: int, limit: int) -> list[Workflow]:
    return list(
        db.scalars(select(Workflow).where(Workflow.id > after).order_by(Workflow.id).limit(limit))
    )


def resume(db: Session, workflow_id: int) -> Workflow:
    """Put a failed or abandoned workflow back in the queue (the caller commits and runs it).

    Abandoned: ``running`` with an expired lease (its runner crashed) or
    ``queued``. A failed step is run again; succeeded steps are kept.
    """
    wf = get(db, workflow_id)
    now = utcnow()
    abandoned = wf.status == "running" and (
        wf.lease_expires_at is None or wf.lease_expires_at < now
    )
    if wf.status not in ("failed", "queued") and not abandoned:
        raise Problem(
            409,
            "Conflict",
            f"workflow {workflow_id} is {wf.status}"
            + (" (its runner holds the lease)" if wf.status == "running" else "")
            + ": only failed or abandoned workflows resume",
            slug="conflict",
        )
    wf.status, wf.error, wf.lease_owner, wf.lease_expires_at = "queued", None, None, None
    wf.updated_at = now
    return wf


def approve(db: Session, workflow_id: int, who: Principal, reason: str | None) -> Workflow:
    """Approve a workflow that waits for approval: moves ``approved``; the caller runs it on."""
    from service.versions.service import set_alias

    wf = get(db, workflow_id)
    if wf.status != "awaiting-approval":
        raise Problem(
            409,
            "Conflict",
            f"workflow {workflow_id} is {wf.status}, not awaiting-approval",
            slug="conflict",
        )
    step = _step(db, wf.id, "approval")
    out = json.loads(step.output_json)
    set_alias(
        db,
        out["configuration_id"],
        "approved",
        {"version": out["version"], "reason": reason or f"workflow {wf.id} approved"},
        who,
        _NO_HEADERS,
        None,
    )
    out.update({"approved": True, "approved_by": who.name})
    step.output_json = json.dumps(out)
    step.status, step.finished_at = "succeeded", utcnow()
    wf.status, wf.current_step, wf.updated_at = "queued", "deploy", utcnow()
    return wf


def _step(db: Session, workflow_id: int, name: str) -> WorkflowStep:
    row = db.scalar(
        select(WorkflowStep).where(
            WorkflowStep.workflow_id == workflow_id, WorkflowStep.name == name
        )
    )
    assert row is not None, f"workflow {workflow_id} has no step {name}"
    return row


# ------------------------------------------------------------------- runner
def claim(db: Database, workflow_id: int, owner: str) -> bool:
    """Take the lease of a queued (or abandoned running) workflow; False if someone holds it."""
    now = utcnow()
    with db.transaction() as s:
        n = s.execute(
            update(Workflow)
            .where(
                Workflow.id == workflow_id,
                or_(
                    Workflow.status == "queued",
                    (Workflow.status == "running") & (Workflow.lease_expires_at < now),
                ),
            )
            .values(
                status="running",
                lease_owner=owner,
                lease_expires_at=now + dt.timedelta(seconds=LEASE_SECONDS),
                updated_at=now,
            )
            .execution_options(synchronize_session=False)
        ).rowcount  # type: ignore[attr-defined]
    return bool(n == 1)


def default_owner() -> str:
    return f"workflow:{socket.gethostname()}:{os.getpid()}:{threading.get_ident()}"


def run(
    db: Database,
    workflow_id: int,
    runtime: Runtime | None = None,
    *,
    owner: str | None = None,
    crash_after: str | None = None,
    crash_during: str | None = None,
) -> str:
    """Run workflow ``workflow_id`` from its first unfinished step; returns its status.

    ``crash_after`` / ``crash_during`` name a step after (or in the middle of)
    which :class:`SimulatedCrash` is raised with the lease still held: what a
    killed process leaves behind. A step that fails makes the workflow
    ``failed`` with the step's error (resume runs it again).
    """
    runtime = runtime or Runtime()
    owner = owner or default_owner()
    if not claim(db, workflow_id, owner):
        with db.read() as s:
            return get(s, workflow_id).status
    for name in STEPS:
        with db.transaction() as s:
            step = _step(s, workflow_id, name)
            if step.status == "succeeded":
                continue
            if step.status == "waiting":  # approval not given yet
                _set_status(s, workflow_id, "awaiting-approval", name, release=True)
                return "awaiting-approval"
            step.status, step.attempt = "running", step.attempt + 1
            step.started_at, step.error = utcnow(), None
            wf = get(s, workflow_id)
            wf.current_step, wf.updated_at = name, utcnow()
            wf.lease_expires_at = utcnow() + dt.timedelta(seconds=LEASE_SECONDS)
            attempt = step.attempt
        log.info("workflow %s: step %s (attempt %s)", workflow_id, name, attempt)
        try:
            status = _STEP_FUNCS[name](db, workflow_id, runtime, crash_during == name)
        except SimulatedCrash:
            raise
        except Exception as exc:  # the step's reason is recorded; resume retries it
            msg = (
                str(exc)
                if isinstance(exc, StepFailed | Problem)
                else f"{type(exc).__name__}: {exc}"
            )
            if isinstance(exc, Problem):
                msg = exc.detail
            log.warning("workflow %s: step %s failed: %s", workflow_id, name, msg)
            with db.transaction() as s:
                step = _step(s, workflow_id, name)
                step.status, step.error, step.finished_at = "failed", msg[:4000], utcnow()
                wf = get(s, workflow_id)
                wf.error = f"{name}: {msg}"[:4000]
                _set_status(s, workflow_id, "failed", name, release=True)
            return "failed"
        if status == "waiting":
            with db.transaction() as s:
                _set_status(s, workflow_id, "awaiting-approval", name, release=True)
            return "awaiting-approval"
        if crash_after == name:
            raise SimulatedCrash(f"simulated crash after step {name}")
    with db.transaction() as s:
        wf = get(s, workflow_id)
        wf.result_json = json.dumps(_result(s, workflow_id))
        _set_status(s, workflow_id, "succeeded", None, release=True)
    return "succeeded"


def _set_status(s: Session, workflow_id: int, status: str, step: str | None, release: bool) -> None:
    wf = get(s, workflow_id)
    wf.status, wf.current_step, wf.updated_at = status, step, utcnow()
    if release:
        wf.lease_owner, wf.lease_expires_at = None, None


def _result(s: Session, workflow_id: int) -> dict[str, Any]:
    outs = {st.name: json.loads(st.output_json) for st in steps_of(s, workflow_id)}
    val = outs.get("validation", {})
    dep = outs.get("deploy", {})
    return {
        "configuration_id": outs.get("configure", {}).get("configuration_id"),
        "version_id": dep.get("version_id"),
        "version": dep.get("version"),
        "accuracy": val.get("accuracy"),
        "deployment_id": dep.get("deployment_id"),
        "deployment_status": dep.get("status"),
        "active_hash": dep.get("active_hash"),
    }


def _finish_step(
    s: Session, workflow_id: int, name: str, output: dict[str, Any], status: str = "succeeded"
) -> None:
    step = _step(s, workflow_id, name)
    step.output_json = json.dumps(output, allow_nan=False)
    step.status = status
    step.finished_at = utcnow() if status == "succeeded" else None


def _outputs(
    db: Database, workflow_id: int
) -> tuple[dict[str, Any], dict[str, dict[str, Any]], Principal]:
    with db.read() as s, s.begin():
        wf = get(s, workflow_id)
        params = json.loads(wf.params_json)
        outs = {st.name: json.loads(st.output_json) for st in steps_of(s, workflow_id)}
        who = _principal(s, wf.created_by_id)
    return params, outs, who


def _principal(s: Session, token_id: int | None) -> Principal:
    if token_id is not None:
        row = s.get(ApiToken, token_id)
        if row is not None:
            return Principal(row.id, row.name, Role[row.role])
    return Principal(None, "parcal-workflow", Role.admin)  # type: ignore[arg-type]


def _nominal(db: Database, config_id: int) -> Robot:
    from service.robots.service import configuration_robot, get_configuration

    with db.read() as s, s.begin():
        return configuration_robot(get_configuration(s, config_id))


# -------------------------------------------------------------------- steps
def _configure(db: Database, wid: int, rt: Runtime, crash: bool) -> str:
    from service.robots.service import create_configuration, get_robot

    params, _outs, _ = _outputs(db, wid)
    with db.transaction() as s:
        robot_row = get_robot(s, params["robot_id"])
        cfg = create_configuration(
            s, robot_row, {"assembly": params["assembly"], "label": params["label"]}
        )
        if crash:  # the configuration is rolled back with the step: nothing half-made
            raise SimulatedCrash("simulated crash during configure")
        _finish_step(
            s,
            wid,
            "configure",
            {
                "configuration_id": cfg.id,
                "content_hash": cfg.content_hash,
                "n_legs": cfg.n_legs,
                "n_joints": cfg.n_joints,
            },
        )
    return "succeeded"


def _check(db: Database, wid: int, rt: Runtime, crash: bool) -> str:
    from calibration.simulation import default_home
    from kinematics.modules import mobility, six_dof_problems
    from kinematics.workspace import inside_mask, positioning_workspace

    _, outs, _ = _outputs(db, wid)
    robot = _nominal(db, outs["configure"]["configuration_id"])
    m = int(mobility(robot))
    problems = [{"field": p, "reason": r} for p, r in six_dof_problems(robot)]
    if problems:
        raise StepFailed(
            f"the assembly cannot move its platform with 6 DOF: {problems[0]['field']}: "
            f"{problems[0]['reason']}"
        )
    try:
        T_home, _q_home = default_home(robot)
    except ValueError as exc:
        raise StepFailed(f"workspace: {exc}") from None
    ws = positioning_workspace(robot, T_home[:3, :3], n_samples=20_000, seed=0)
    home_inside, _ = inside_mask(robot, T_home[None, :3, 3], T_home[:3, :3])
    if ws.volume <= 0 or not bool(home_inside[0]):
        raise StepFailed("workspace: empty at the home orientation, or the home pose outside it")
    with db.transaction() as s:
        _finish_step(
            s,
            wid,
            "check",
            {
                "mobility": m,
                "six_dof_problems": problems,
                "workspace_volume_mm3": float(ws.volume),
                "workspace_fraction": float(ws.fraction),
                "home_position_mm": [float(x) for x in T_home[:3, 3]],
                "home_inside": True,
            },
        )
    return "succeeded"


def _plan(db: Database, wid: int, rt: Runtime, crash: bool) -> str:
    from calibration.simulation import default_home, sample_poses
    from kinematics.workspace import inside_mask

    params, outs, _ = _outputs(db, wid)
    robot = _nominal(db, outs["configure"]["configuration_id"])
    p = params["plan"]
    sizes = [p["calibration_poses"], p["end_effector_poses"], p["validation_poses"]]
    try:
        T, q = sample_poses(robot, sum(sizes), p["seed"])
    except ValueError as exc:
        raise StepFailed(f"plan: {exc}") from None
    # every pose must lie in the workspace of its own orientation (eq. 4.57 per leg)
    ok = np.array(
        [bool(inside_mask(robot, T[k, None, :3, 3], T[k, :3, :3])[0][0]) for k in range(len(T))]
    )
    if not ok.all():
        raise StepFailed(f"plan: poses {np.flatnonzero(~ok).tolist()} are outside the workspace")
    act = q[:, robot.actuated_mask]
    _, q_home = default_home(robot)
    cuts = np.cumsum(sizes)[:-1]
    # each part is driven from home in nearest-neighbour order: short moves keep the
    # controller's closure solution on the assembly mode of the home pose
    parts = [_nearest_order(x, q_home[robot.actuated_mask]) for x in np.split(act, cuts)]
    with db.transaction() as s:
        _finish_step(
            s,
            wid,
            "plan",
            {
                "seed": p["seed"],
                "n_poses": len(T),
                "inside_workspace": True,
                "home": [float(x) for x in q_home[robot.actuated_mask]],
                "calibration": parts[0].tolist(),
                "end_effector": parts[1].tolist(),
                "validation": parts[2].tolist(),
            },
        )
    return "succeeded"


def _nearest_order(targets: np.ndarray, start: np.ndarray) -> np.ndarray:
    """``targets`` (P, n) reordered greedily: each next one the nearest to the last."""
    left = list(range(len(targets)))
    order: list[int] = []
    cur = start
    while left:
        k = min(left, key=lambda i: float(np.linalg.norm(targets[i] - cur)))
        order.append(k)
        left.remove(k)
        cur = targets[k]
    out: np.ndarray = targets[order]
    return out


def default_gateway(controller: str, robot: Robot) -> Any:
    """A gateway on ``controller`` (``hub://...``); module replies may take 0.5 s under load.

    The gateway owns the bus it opens here: its ``close()`` also shuts the bus down (a
    Gateway never closes the bus it is given), so no socket or reader thread outlives a
    step, and no ``HubBus was not properly shut down`` warning appears at exit.
    """
    from devices.powercube.gateway import Gateway
    from devices.powercube.transport import open_bus

    bus = open_bus(controller)
    try:
        gw = Gateway(bus, robot, module_timeout=0.5)
    except BaseException:
        bus.shutdown()
        raise
    close_gateway = gw.close

    def close() -> None:
        try:
            close_gateway()
        finally:
            bus.shutdown()

    gw.close = close  # type: ignore[method-assign]
    return gw


def simulated_tracker(spec: str, nominal: Robot) -> Tracker:
    """``simulated:thesis``: a noise-free tracker on the thesis true robot (Tables 6.1-6.2),
    the robot that ``parcal controller-sim --errors thesis`` simulates."""
    from calibration.simulation import fit_platform, make_true_robot, thesis_true_errors

    if spec != "simulated:thesis":
        raise StepFailed(f"tracker: unknown simulated tracker {spec!r} (known: simulated:thesis)")
    true = make_true_robot(nominal, thesis_true_errors())

    def measure(q: np.ndarray) -> np.ndarray:
        T_bp = fit_platform(true, true.leg_end_positions(q))
        out: np.ndarray = true.T_world_base @ T_bp @ true.T_platform_tool
        return out

    return measure


#: Largest actuated joint change between two readings while driving (rad, mm): the
#: controller solves the closure from its previous solution, so short moves keep the
#: robot on one assembly mode (a long jump can land the solver on the flipped one).
MAX_STEP = {"revolute": 0.1, "prismatic": 5.0}


def drive_and_read(gw: Any, robot: Robot, start: np.ndarray, targets: Any) -> np.ndarray:
    """Drive the robot from ``start`` through ``targets`` (P, n_act) and read every joint.

    Between two poses the motion is cut into steps of at most :data:`MAX_STEP` per
    joint, with an encoder reading after each (what a controller that follows the
    motion continuously does). Returns the joint readings (P, n_joints).
    """
    act = np.asarray(robot.actuated_mask, dtype=bool)
    twists = np.array([d.twist for leg in robot.legs for d in leg.dyads])[act]
    revolute = np.linalg.norm(twists[:, 3:], axis=1) > 0.5
    limit = np.where(revolute, MAX_STEP["revolute"], MAX_STEP["prismatic"])
    cur = np.asarray(start, dtype=float)
    out = []
    for target in np.asarray(targets, dtype=float):
        n = max(1, int(np.ceil(np.max(np.abs(target - cur) / limit))))
        for k in range(1, n):
            gw.move_to(cur + (target - cur) * (k / n))
            gw.read_encoders()
        gw.move_to(target)
        out.append(gw.read_joints())
        cur = target
    return np.array(out)


def _collect(db: Database, wid: int, rt: Runtime, crash: bool) -> str:
    from calibration.session import Session as MeasSession
    from service.robots.service import get_configuration
    from service.sessions.service import create_session

    params, outs, who = _outputs(db, wid)
    cid = outs["configure"]["configuration_id"]
    robot = _nominal(db, cid)
    plan = outs["plan"]
    tracker = (rt.tracker_factory or simulated_tracker)(params["tracker"], robot)
    t0 = time.perf_counter()
    gw = (rt.gateway_factory or default_gateway)(params["controller"], robot)
    try:
        home = np.array(plan["home"])

        def from_home(targets: list[list[float]]) -> Any:
            gw.robot = robot
            gw.move_to(home)
            return MeasSession("self-calibration", drive_and_read(gw, robot, home, targets))

        s_cal = from_home(plan["calibration"])
        s_ee = from_home(plan["end_effector"])
        if crash:
            raise SimulatedCrash("simulated crash during collect")
        s_val = from_home(plan["validation"])
    finally:
        if hasattr(gw, "close"):
            gw.close()
    collect_s = time.perf_counter() - t0
    sessions = {
        "calibration": MeasSession("self-calibration", s_cal.q, robot=robot.name),
        "end_effector": MeasSession(
            "end-effector", s_ee.q, T_world_tool=tracker(s_ee.q), robot=robot.name
        ),
        "validation": MeasSession(
            "end-effector", s_val.q, T_world_tool=tracker(s_val.q), robot=robot.name
        ),
    }
    ids: dict[str, int] = {}
    with db.transaction() as s:
        cfg = get_configuration(s, cid)
        for part, sess in sessions.items():
            prov = {
                "device": f"powercube-gateway {params['controller']}"
                + ("" if part == "calibration" else f" + {params['tracker']}"),
                "operator": who.name,
                "notes": f"workflow {wid}: {part} poses",
            }
            row = create_session(s, cfg, sess.to_dict(robot), prov, who, rt.max_poses)
            ids[part] = row.id
        _finish_step(
            s,
            wid,
            "collect",
            {
                "session_ids": ids,
                "n_poses": {k: int(v.n_poses) for k, v in sessions.items()},
                "collect_s": collect_s,
            },
        )
    return "succeeded"


def _run_job_step(
    db: Database, wid: int, rt: Runtime, name: str, method: str, sids: list[int], base: int | None
) -> str:
    from service.jobs.models import Job
    from service.jobs.service import create_job, run_job

    _params, outs, who = _outputs(db, wid)
    cid = outs["configure"]["configuration_id"]
    mine = outs.get(name, {})
    job_id = mine.get("job_id")
    if job_id is not None:  # a run before the crash created it: reuse unless it is lost
        with db.read() as s, s.begin():
            job = s.get(Job, job_id)
            stale = (
                job is None
                or job.status in ("failed", "cancelled")
                or (
                    job.status == "running"
                    and job.lease_expires_at is not None
                    and job.lease_expires_at < utcnow()
                )
            )
        if stale:
            job_id = None
    if job_id is None:
        body: dict[str, Any] = {
            "configuration_id": cid,
            "session_ids": sids,
            "validation_session_ids": [outs["collect"]["session_ids"]["validation"]],
            "method": method,
        }
        if base is not None:
            body["base_version_id"] = base
        with db.transaction() as s:
            job_id = create_job(s, body, who).id
            step = _step(s, wid, name)
            step.output_json = json.dumps({"job_id": job_id})
    run_job(db.write, job_id, worker=f"workflow-{wid}")  # no-op if a worker took it
    t_end = time.monotonic() + rt.job_timeout
    while True:
        with db.read() as s, s.begin():
            job = s.get(Job, job_id)
            assert job is not None
            status, vid, err = job.status, job.result_version_id, job.error_json
        if status in ("succeeded", "failed", "cancelled"):
            break
        if time.monotonic() > t_end:
            raise StepFailed(f"job {job_id} still {status} after {rt.job_timeout} s")
        time.sleep(0.2)
    if status != "succeeded" or vid is None:
        raise StepFailed(f"{method} job {job_id} {status}: {err or 'no version'}")
    from service.versions.models import ModelVersion

    with db.transaction() as s:
        v = s.get(ModelVersion, vid)
        assert v is not None
        _finish_step(
            s,
            wid,
            name,
            {
                "job_id": job_id,
                "method": method,
                "version_id": vid,
                "version": f"v{v.number}",
                "metrics": json.loads(v.metrics_json),
            },
        )
    return "succeeded"


def _self_calibration(db: Database, wid: int, rt: Runtime, crash: bool) -> str:
    params, outs, _ = _outputs(db, wid)
    sid = outs["collect"]["session_ids"]["calibration"]
    return _run_job_step(
        db, wid, rt, "self_calibration", params["methods"]["self_calibration"], [sid], None
    )


def _end_effector(db: Database, wid: int, rt: Runtime, crash: bool) -> str:
    params, outs, _ = _outputs(db, wid)
    sid = outs["collect"]["session_ids"]["end_effector"]
    base = outs["self_calibration"]["version_id"]
    return _run_job_step(
        db, wid, rt, "end_effector", params["methods"]["end_effector"], [sid], base
    )


def _summary(metrics: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {"n_poses": metrics["n_poses"]}
    for key in (
        "tool_position_deviation_mm",
        "tool_orientation_deviation_rad",
        "leg_end_distance_error_mm",
    ):
        if key in metrics:
            out[key] = {k: float(v) for k, v in metrics[key].items()}
    return out


def _validation(db: Database, wid: int, rt: Runtime, crash: bool) -> str:
    from calibration.metrics import evaluate
    from service.jobs.service import _load_sessions
    from service.versions.models import ModelVersion

    params, outs, _ = _outputs(db, wid)
    cid = outs["configure"]["configuration_id"]
    nominal = _nominal(db, cid)
    vid = outs["end_effector"]["version_id"]
    with db.read() as s, s.begin():
        v = s.get(ModelVersion, vid)
        assert v is not None
        calibrated = Robot.from_dict(json.loads(v.robot_json))
        held_out = _load_sessions(s, [outs["collect"]["session_ids"]["validation"]], nominal)
    before = _summary(evaluate(nominal, held_out))
    after = _summary(evaluate(calibrated, held_out))
    key = "tool_position_deviation_mm"
    improved = after[key]["rms"] < before[key]["rms"]
    limit = params["acceptance"].get("max_tool_position_rms_mm")
    within = limit is None or after[key]["rms"] <= float(limit)
    output = {
        "version_id": vid,
        "version": outs["end_effector"]["version"],
        "accuracy": {"before": before, "after": after},
        "improved": bool(improved),
        "within_limit": bool(within),
        "limit_mm": limit,
        "passed": bool(improved and within),
    }
    with db.transaction() as s:
        if not output["passed"]:
            step = _step(s, wid, "validation")
            step.output_json = json.dumps(output)
        else:
            _finish_step(s, wid, "validation", output)
    if not output["passed"]:
        raise StepFailed(
            f"validation: tool position rms {after[key]['rms']:.4g} mm after vs "
            f"{before[key]['rms']:.4g} mm before"
            + (f", limit {limit} mm" if limit is not None else "")
        )
    return "succeeded"


def _approval(db: Database, wid: int, rt: Runtime, crash: bool) -> str:
    from service.versions.service import set_alias

    params, outs, who = _outputs(db, wid)
    cid = outs["configure"]["configuration_id"]
    version = outs["validation"]["version"]
    with db.transaction() as s:
        set_alias(
            s,
            cid,
            "candidate",
            {"version": version, "reason": f"workflow {wid}"},
            who,
            _NO_HEADERS,
            None,
        )
        out = {
            "configuration_id": cid,
            "version": version,
            "version_id": outs["validation"]["version_id"],
        }
        if params["approval"] == "auto":
            set_alias(
                s,
                cid,
                "approved",
                {"version": version, "reason": f"workflow {wid}: validation passed (auto)"},
                who,
                _NO_HEADERS,
                None,
            )
            out.update({"approved": True, "approved_by": "auto"})
            _finish_step(s, wid, "approval", out)
            return "succeeded"
        out["approved"] = False
        _finish_step(s, wid, "approval", out, status="waiting")
    return "waiting"


def _deploy(db: Database, wid: int, rt: Runtime, crash: bool) -> str:
    from service.versions.models import Deployment, ModelVersion
    from service.versions.service import create_deployment, set_alias

    params, outs, who = _outputs(db, wid)
    cid = outs["configure"]["configuration_id"]
    vid = outs["validation"]["version_id"]
    mine = outs.get("deploy", {})
    dep_id = mine.get("deployment_id")
    if dep_id is None:
        with db.transaction() as s:
            v = s.get(ModelVersion, vid)
            assert v is not None
            set_alias(
                s,
                cid,
                "deployed",
                {"version": f"v{v.number}", "reason": f"workflow {wid}"},
                who,
                _NO_HEADERS,
                None,
            )
            dep_id = create_deployment(s, v, params["controller"], who, None).id
            step = _step(s, wid, "deploy")
            step.output_json = json.dumps({"deployment_id": dep_id})
    if crash:
        raise SimulatedCrash("simulated crash during deploy (before the push)")
    with db.read() as s, s.begin():
        v = s.get(ModelVersion, vid)
        assert v is not None
        robot = Robot.from_dict(json.loads(v.robot_json))
        label = f"v{v.number}"
    factory = rt.gateway_factory or default_gateway
    status = _push(db, dep_id, factory)
    gw = factory(params["controller"], robot)
    try:
        active = gw.query_active()
    finally:
        if hasattr(gw, "close"):
            gw.close()
    from devices.powercube import codec

    expected = codec.model_hash(codec.encode(robot, label)).hex()
    with db.transaction() as s:
        d = s.get(Deployment, dep_id)
        assert d is not None
        detail = d.detail
    if status != "deployed" or active.hash != expected:
        raise StepFailed(
            f"deployment {dep_id} {status}: {detail}; controller's active model "
            f"{active.hash[:12]} ({active.version}), expected {expected[:12]} ({label})"
        )
    with db.transaction() as s:
        _finish_step(
            s,
            wid,
            "deploy",
            {
                "deployment_id": dep_id,
                "status": status,
                "version_id": vid,
                "version": label,
                "active_hash": active.hash,
                "active_version": active.version,
                "expected_hash": expected,
            },
        )
    return "succeeded"


def _push(db: Database, deployment_id: int, factory: GatewayFactory) -> str:
    """Push through the workers' deployment task (the one the gateway workers run)."""
    from workers.tasks_extra import deploy

    status: str = deploy(db, deployment_id, factory)
    if status in ("pending", "pushing"):  # another pusher holds it: wait for its outcome
        from service.versions.models import Deployment

        t_end = time.monotonic() + 60.0
        while status in ("pending", "pushing") and time.monotonic() < t_end:
            time.sleep(0.2)
            with db.read() as s, s.begin():
                d = s.get(Deployment, deployment_id)
                assert d is not None
                status = d.status
    return status


_STEP_FUNCS: dict[str, Callable[[Database, int, Runtime, bool], str]] = {
    "configure": _configure,
    "check": _check,
    "plan": _plan,
    "collect": _collect,
    "self_calibration": _self_calibration,
    "end_effector": _end_effector,
    "validation": _validation,
    "approval": _approval,
    "deploy": _deploy,
}


# ------------------------------------------------------------ background run
def start_background(
    db: Database, workflow_id: int, runtime: Runtime | None = None
) -> threading.Thread:
    """Run the workflow in a daemon thread of this process (the API's default runner)."""

    def target() -> None:
        try:
            run(db, workflow_id, runtime)
        except Exception:  # recorded on the step where possible; never kill the server
            log.exception("workflow %s: runner failed", workflow_id)

    t = threading.Thread(target=target, name=f"parcal-workflow-{workflow_id}", daemon=True)
    t.start()
    return t


def _owner_dead(owner: str | None) -> bool:
    """True if ``owner`` is a runner of a process on this host that no longer exists."""
    parts = (owner or "").split(":")
    if len(parts) < 3 or parts[0] != "workflow" or parts[1] != socket.gethostname():
        return False
    try:
        pid = int(parts[2])
    except ValueError:
        return False
    if pid == os.getpid():
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except PermissionError:
        return False
    return False


def abandoned(db: Database) -> list[int]:
    """Workflows to resume at start-up: queued, running with an expired lease, or running
    under a runner process of this host that has died (its lease is then given up)."""
    now = utcnow()
    with db.transaction() as s:
        rows = list(s.scalars(select(Workflow).where(Workflow.status.in_(("queued", "running")))))
        out = []
        for w in rows:
            expired = w.lease_expires_at is None or w.lease_expires_at < now
            if w.status == "queued" or expired or _owner_dead(w.lease_owner):
                if w.status == "running":
                    w.status, w.lease_owner, w.lease_expires_at = "queued", None, None
                out.append(w.id)
        return out
