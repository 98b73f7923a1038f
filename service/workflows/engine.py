"""The workflow engine: records, leases and the advance of a workflow one step at a time.

A workflow is a row in ``workflows`` with one row per step in
``workflow_steps`` (the step bodies are :mod:`service.workflows.steps`). The
engine never runs in the API process: the API stores a workflow (``queued``)
and hands its id to a worker (``app.state.dispatch_workflow``); a worker calls
:func:`advance`, which

1. claims the workflow with one atomic UPDATE (``queued``, or ``running`` with
   an expired lease, becomes ``running`` under this worker's lease),
2. runs the first unfinished step while a heartbeat thread renews the lease by
   a fenced UPDATE every lease / 4,
3. records the step's outcome and puts the workflow back to ``queued`` (the
   next step is the next queue task), or ends it (``succeeded``, ``failed``,
   ``awaiting-approval``).

A worker SIGKILLed in the middle of a step leaves the workflow ``running``
with a lease that nobody renews: once it expires, the next worker's claim
takes the workflow over and runs that step again. A step's database effects
are committed with the step output that names them, so completed steps are
never repeated and a re-run step finds what its first run made.

Deploying needs a deployer's decision: a workflow started by a token without
the deployer role waits at the ``approval`` step (``awaiting-approval``) until
a deployer calls :func:`approve`; the deploy step then deploys as that
deployer (:func:`service.deployments.service.create_deployment` checks the
role), so the workflow never deploys on its own.
"""

from __future__ import annotations

import datetime as dt
import json
import logging
import os
import socket
import threading
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TypedDict, Unpack

from sqlalchemy import and_, or_, select, update
from sqlalchemy.orm import Session

from kinematics.robot import Robot
from service.auth.models import ApiToken, Role
from service.auth.service import Principal
from service.common.types import is_id
from service.db import Database, utcnow
from service.jobs.settings import RunnerSettings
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
DEFAULT_PLAN = {
    "calibration_poses": 30,
    "end_effector_poses": 15,
    "validation_poses": 10,
    "seed": 0,
}
MAX_PLAN_POSES = 500

#: A plain gateway maker: ``(controller, robot) -> Gateway`` (closed by the caller).
GatewayFactory = Callable[[str, Robot], Any]


class NoHeaders:
    """Stands in for a request without conditional headers (set_alias checks If-Match)."""

    def __init__(self) -> None:
        self.headers: dict[str, str] = {}


NO_HEADERS = NoHeaders()


class SimulatedCrash(RuntimeError):
    """Raised by :func:`advance` after a step when ``crash_after`` names it (tests, demos)."""


class StepFailed(RuntimeError):
    """A step cannot complete; the workflow fails with this message (``resume`` retries)."""


@dataclass
class Runtime:
    """What a worker running steps needs besides the database (injectable in tests).

    ``dispatch_deployment``: how the deploy step has its deployment pushed (the
    workers pass the deployment task's body with its retries,
    :func:`workers.deploy_tasks.deploy`, run in place); None: one
    :func:`service.deployments.service.run_deployment` here.
    """

    gateway_factory: GatewayFactory | None = None
    tracker_factory: Callable[[str, Robot], Any] | None = None
    dispatch_deployment: Callable[[int], Any] | None = None
    max_poses: int = 10_000
    job_timeout: float = 600.0
    runner: RunnerSettings = field(default_factory=RunnerSettings)
    #: test hook (``PARCAL_TEST_WORKFLOW_PAUSE_S`` with ``PARCAL_TEST_HOOKS=1``): the
    #: collect and deploy steps pause this long in their middle, calibration jobs
    #: iterate slowly, so that a test can SIGKILL the worker there
    pause_s: float = 0.0


#: A step body: ``(db, workflow id, runtime, owner, crash in the middle) -> status``.
StepFunc = Callable[[Database, int, Runtime, str, bool], str]


# ------------------------------------------------------------------ params
def _int(params: dict[str, Any], key: str, lo: int, hi: int, path: str) -> int:
    v = params.get(key)
    if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
        raise invalid(f"{path}.{key}", f"must be an integer in [{lo}, {hi}]")
    return v


def _check_fields(body: dict[str, Any]) -> None:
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
    if not is_id(body.get("robot_id")):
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
        raise invalid(
            "tracker",
            "only simulated trackers are available: 'simulated:thesis', or "
            "'simulated:thesis:NOISE' with tracker noise (docs/tracker-import.md)",
        )


def _check_plan(body: dict[str, Any]) -> dict[str, Any]:
    plan = {**DEFAULT_PLAN, **(body.get("plan") or {})}
    if not isinstance(body.get("plan", {}), dict):
        raise invalid("plan", "must be an object")
    for key in ("calibration_poses", "end_effector_poses", "validation_poses"):
        _int(plan, key, 3, MAX_PLAN_POSES, "plan")
    _int(plan, "seed", 0, 2**31 - 1, "plan")
    if set(plan) - set(DEFAULT_PLAN):
        raise invalid(f"plan.{sorted(set(plan) - set(DEFAULT_PLAN))[0]}", "unknown field")
    return plan


def check_params(body: Any) -> dict[str, Any]:
    """Validate a ``POST /workflows/reconfigure`` body; returns the normalised parameters."""
    if not isinstance(body, dict):
        raise invalid("body", "must be a JSON object")
    _check_fields(body)
    plan = _check_plan(body)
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
        "robot_id": body["robot_id"],
        "assembly": body["assembly"],
        "label": label,
        "controller": body["controller"].strip(),
        "tracker": body.get("tracker", "simulated:thesis"),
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
    """Store a new workflow (``queued``) with its pending steps; the caller commits.

    An operator may start one; without the deployer role it waits for a
    deployer's approval before deploying (see :func:`needs_approval`).
    """
    from service.robots.service import get_robot

    params = check_params(body)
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
    """Put a failed or abandoned workflow back in the queue (the caller commits and dispatches).

    Abandoned: ``running`` with an expired lease (its worker died) or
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


def needs_approval(params: dict[str, Any], creator: Principal) -> bool:
    """True if a deployer must approve before the deploy step: approval ``manual``, or a
    workflow started by a token without the deployer role (it may not deploy itself)."""
    return params["approval"] != "auto" or not creator.allows(Role.deployer)


def approve(db: Session, workflow_id: int, who: Principal, reason: str | None) -> Workflow:
    """A deployer approves a workflow that waits for approval: moves ``approved`` and records
    the approver, as whom the deploy step deploys; the caller commits and dispatches."""
    from service.deployments.service import check_deployer
    from service.versions.service import set_alias

    check_deployer(who)  # 403: only a deployer's approval lets the workflow deploy
    wf = get(db, workflow_id)
    if wf.status != "awaiting-approval":
        raise Problem(
            409,
            "Conflict",
            f"workflow {workflow_id} is {wf.status}, not awaiting-approval",
            slug="conflict",
        )
    step = step_row(db, wf.id, "approval")
    out = json.loads(step.output_json)
    set_alias(
        db,
        out["configuration_id"],
        "approved",
        {"version": out["version"], "reason": reason or f"workflow {wf.id} approved"},
        who,
        NO_HEADERS,
        None,
    )
    out.update({"approved": True, "approved_by": who.name, "approved_by_token_id": who.token_id})
    step.output_json = json.dumps(out)
    step.status, step.finished_at = "succeeded", utcnow()
    wf.status, wf.current_step, wf.updated_at = "queued", "deploy", utcnow()
    return wf


def step_row(db: Session, workflow_id: int, name: str) -> WorkflowStep:
    """The row of step ``name`` of the workflow."""
    row = db.scalar(
        select(WorkflowStep).where(
            WorkflowStep.workflow_id == workflow_id, WorkflowStep.name == name
        )
    )
    assert row is not None, f"workflow {workflow_id} has no step {name}"
    return row


def finish_step(
    s: Session, workflow_id: int, name: str, output: dict[str, Any], status: str = "succeeded"
) -> None:
    """Record a step's output and state (in the caller's transaction, with its effects)."""
    step = step_row(s, workflow_id, name)
    step.output_json = json.dumps(output, allow_nan=False)
    step.status = status
    step.finished_at = utcnow() if status == "succeeded" else None


def outputs(
    db: Database, workflow_id: int
) -> tuple[dict[str, Any], dict[str, dict[str, Any]], Principal]:
    """The workflow's parameters, every step's output so far, and who started it."""
    with db.read() as s, s.begin():
        wf = get(s, workflow_id)
        params = json.loads(wf.params_json)
        outs = {st.name: json.loads(st.output_json) for st in steps_of(s, workflow_id)}
        who = principal(s, wf.created_by_id)
    return params, outs, who


def principal(s: Session, token_id: int | None) -> Principal:
    """The token ``token_id`` as a principal: the system for a workflow without a token,
    a viewer for a token deleted since (it may not deploy any more)."""
    if token_id is None:
        return Principal(None, "parcal-workflow", Role.admin)  # type: ignore[arg-type]
    row = s.get(ApiToken, token_id)
    if row is None:
        return Principal(token_id, f"deleted token {token_id}", Role.viewer)
    return Principal(row.id, row.name, Role[row.role])


def nominal(db: Database, config_id: int) -> Robot:
    """The nominal model of configuration ``config_id``."""
    from service.robots.service import configuration_robot, get_configuration

    with db.read() as s, s.begin():
        return configuration_robot(get_configuration(s, config_id))


# ------------------------------------------------------------------- leases
def default_owner() -> str:
    """This process's runner name: ``workflow:<host>:<pid>:<random>`` (see :func:`abandoned`)."""
    return f"workflow:{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:8]}"


def _runnable(now: dt.datetime) -> Any:
    return or_(
        Workflow.status == "queued",
        and_(Workflow.status == "running", Workflow.lease_expires_at < now),
    )


def claim(db: Database, workflow_id: int, owner: str, lease_seconds: float) -> bool:
    """Take the lease of a queued (or abandoned running) workflow; False if someone holds it."""
    now = utcnow()
    with db.transaction() as s:
        n = s.execute(
            update(Workflow)
            .where(Workflow.id == workflow_id, _runnable(now))
            .values(
                status="running",
                lease_owner=owner,
                lease_expires_at=now + dt.timedelta(seconds=lease_seconds),
                updated_at=now,
            )
            .execution_options(synchronize_session=False)
        ).rowcount  # type: ignore[attr-defined]
    return bool(n == 1)


def next_runnable(db: Database) -> int | None:
    """The oldest workflow a worker may advance now (queued, or its lease expired)."""
    with db.read() as s, s.begin():
        return s.scalar(
            select(Workflow.id).where(_runnable(utcnow())).order_by(Workflow.id).limit(1)
        )


def runnable(db: Database, idle_seconds: float = 0.0) -> list[int]:
    """Workflows a worker may advance now that were last touched ``idle_seconds`` ago or
    more (the reconciler re-sends these: a lost message delays a workflow, never loses it)."""
    now = utcnow()
    cutoff = now - dt.timedelta(seconds=idle_seconds)
    with db.read() as s, s.begin():
        return list(
            s.scalars(
                select(Workflow.id)
                .where(_runnable(now), Workflow.updated_at <= cutoff)
                .order_by(Workflow.id)
            )
        )


class LeaseHeartbeat:
    """Renews a workflow's lease by fenced UPDATE (owner) every lease / 4 in a thread,
    while a step runs; a worker that dies stops renewing, and the lease expires."""

    def __init__(self, db: Database, workflow_id: int, owner: str, cfg: RunnerSettings):
        self.db, self.wid, self.owner, self.cfg = db, workflow_id, owner, cfg
        self._stop = threading.Event()
        self._thread = threading.Thread(
            target=self._loop, name=f"parcal-workflow-lease-{workflow_id}", daemon=True
        )

    def __enter__(self) -> LeaseHeartbeat:
        self._thread.start()
        return self

    def __exit__(self, *_: Any) -> None:
        self._stop.set()
        self._thread.join(10)

    def _loop(self) -> None:
        while not self._stop.wait(self.cfg.heartbeat_interval()):
            now = utcnow()
            try:
                with self.db.transaction() as s:
                    s.execute(
                        update(Workflow)
                        .where(
                            Workflow.id == self.wid,
                            Workflow.status == "running",
                            Workflow.lease_owner == self.owner,
                        )
                        .values(lease_expires_at=now + dt.timedelta(seconds=self.cfg.lease_seconds))
                        .execution_options(synchronize_session=False)
                    )
            except Exception as exc:  # the database may be back at the next beat
                log.warning("workflow %s: lease renewal failed: %s", self.wid, exc)


# ------------------------------------------------------------------ advance
def _start_step(db: Database, workflow_id: int, owner: str, lease_s: float) -> tuple[str, str]:
    """Mark the first unfinished step ``running``; returns ``(name, kind)`` with kind
    ``run``, ``waiting`` (approval not given) or ``done`` (every step succeeded)."""
    with db.transaction() as s:
        for name in STEPS:
            step = step_row(s, workflow_id, name)
            if step.status == "succeeded":
                continue
            if step.status == "waiting":
                return name, "waiting"
            step.status, step.attempt = "running", step.attempt + 1
            step.started_at, step.error = utcnow(), None
            wf = get(s, workflow_id)
            wf.current_step, wf.updated_at = name, utcnow()
            wf.lease_expires_at = utcnow() + dt.timedelta(seconds=lease_s)
            log.info(
                "workflow %s: step %s (attempt %s, %s)", workflow_id, name, step.attempt, owner
            )
            return name, "run"
    return "", "done"


def _fail_step(db: Database, workflow_id: int, name: str, exc: Exception) -> None:
    msg = f"{type(exc).__name__}: {exc}"
    if isinstance(exc, StepFailed):
        msg = str(exc)
    if isinstance(exc, Problem):
        msg = exc.detail
    log.warning("workflow %s: step %s failed: %s", workflow_id, name, msg)
    with db.transaction() as s:
        step = step_row(s, workflow_id, name)
        step.status, step.error, step.finished_at = "failed", msg[:4000], utcnow()
        get(s, workflow_id).error = f"{name}: {msg}"[:4000]
        set_status(s, workflow_id, "failed", name)


def advance(
    db: Database,
    workflow_id: int,
    steps: dict[str, StepFunc],
    runtime: Runtime | None = None,
    *,
    owner: str | None = None,
    crash_after: str | None = None,
    crash_during: str | None = None,
) -> str:
    """Run the first unfinished step of workflow ``workflow_id`` (one queue task).

    Returns the workflow's status afterwards: ``queued`` (a step succeeded and
    more remain: advance it again), ``awaiting-approval``, ``succeeded`` or
    ``failed``; or its current status (e.g. ``running``) when another worker
    holds the lease. ``crash_after`` / ``crash_during`` name a step after (or in
    the middle of) which :class:`SimulatedCrash` is raised with the lease still
    held: what a killed worker leaves behind.
    """
    rt = runtime or Runtime()
    owner = owner or default_owner()
    if not claim(db, workflow_id, owner, rt.runner.lease_seconds):
        with db.read() as s, s.begin():
            return get(s, workflow_id).status
    name, kind = _start_step(db, workflow_id, owner, rt.runner.lease_seconds)
    if kind == "waiting":  # approval not given yet
        with db.transaction() as s:
            set_status(s, workflow_id, "awaiting-approval", name)
        return "awaiting-approval"
    if kind == "done":
        return _succeed(db, workflow_id)
    try:
        with LeaseHeartbeat(db, workflow_id, owner, rt.runner):
            status = steps[name](db, workflow_id, rt, owner, crash_during == name)
    except SimulatedCrash:
        raise
    except Exception as exc:  # the step's reason is recorded; resume retries it
        _fail_step(db, workflow_id, name, exc)
        return "failed"
    if status == "waiting":
        with db.transaction() as s:
            set_status(s, workflow_id, "awaiting-approval", name)
        return "awaiting-approval"
    if crash_after == name:
        raise SimulatedCrash(f"simulated crash after step {name}")
    if name == STEPS[-1]:
        return _succeed(db, workflow_id)
    with db.transaction() as s:  # the next step is the next queue task
        set_status(s, workflow_id, "queued", STEPS[STEPS.index(name) + 1])
    return "queued"


def _succeed(db: Database, workflow_id: int) -> str:
    with db.transaction() as s:
        wf = get(s, workflow_id)
        wf.result_json = json.dumps(_result(s, workflow_id))
        set_status(s, workflow_id, "succeeded", None)
    return "succeeded"


class AdvanceOptions(TypedDict, total=False):
    """The keyword options of :func:`advance` (``run`` passes them on)."""

    owner: str | None
    crash_after: str | None
    crash_during: str | None


def run(
    db: Database,
    workflow_id: int,
    steps: dict[str, StepFunc],
    runtime: Runtime | None = None,
    **options: Unpack[AdvanceOptions],
) -> str:
    """:func:`advance` until the workflow stops being ``queued`` (one worker, step by step)."""
    options["owner"] = options.get("owner") or default_owner()
    while True:
        status = advance(db, workflow_id, steps, runtime, **options)
        if status != "queued":
            return status


def set_status(s: Session, workflow_id: int, status: str, step: str | None) -> None:
    """Set the workflow's status and current step, and give its lease up."""
    wf = get(s, workflow_id)
    wf.status, wf.current_step, wf.updated_at = status, step, utcnow()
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
    """Workflows to hand to a worker at start-up: queued, running with an expired lease, or
    running under a runner process of this host that has died (its lease is given up)."""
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
