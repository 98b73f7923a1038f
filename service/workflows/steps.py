"""The nine step bodies of the reconfiguration workflow (the engine is
:mod:`service.workflows.engine`; device I/O is :mod:`service.workflows.devices`)::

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
self_calibration   calibration job (``nonlinear`` by default) -> version, run
                   by the one job runner (:func:`service.jobs.runner.execute`)
end_effector       ``end-effector`` job on top of it -> the final version
validation         accuracy of the nominal and the calibrated model on the
                   held-out poses (tool position deviation, eq. 5.62;
                   leg-end distance error, eq. 5.34); must improve
approval           ``candidate`` alias; ``approved`` at once (approval
                   ``auto`` by a deployer) or by a deployer's
                   ``POST /workflows/{id}/approve``
deploy             a deployment record by
                   :func:`service.deployments.service.create_deployment` as the
                   approving deployer (role and controller checked), handed to
                   a deployment worker, then a check of the controller's active
                   model hash; the worker moves ``deployed``
=================  ===========================================================

Crash safety: a step's database effects (configuration, sessions, job ids,
alias moves, the deployment row) are committed in the same transaction as the
step output that names them, so a step that runs again after a crash finds
them and does not repeat them: a job is run again by the runner (its fenced
claim takes over a dead worker's job), a deployment is pushed again under the
same transfer id (the controller treats it as a retry). Collecting again
re-measures.
"""

from __future__ import annotations

import json
import time
from typing import Any

import numpy as np

from kinematics.robot import Robot
from service.db import Database
from service.deployments.service import collect_deadline, gateway_deadline
from service.workflows.devices import (
    default_gateway,
    drive_and_read,
    motion_steps,
    simulated_tracker,
)
from service.workflows.engine import (
    NO_HEADERS,
    Runtime,
    SimulatedCrash,
    StepFailed,
    StepFunc,
    finish_step,
    needs_approval,
    nominal,
    outputs,
    principal,
    step_row,
)


def _configure(db: Database, wid: int, rt: Runtime, owner: str, crash: bool) -> str:
    from service.robots.service import create_configuration, get_robot

    params, _outs, _ = outputs(db, wid)
    with db.transaction() as s:
        robot_row = get_robot(s, params["robot_id"])
        cfg = create_configuration(
            s, robot_row, {"assembly": params["assembly"], "label": params["label"]}
        )
        if crash:  # the configuration is rolled back with the step: nothing half-made
            raise SimulatedCrash("simulated crash during configure")
        finish_step(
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


def _check(db: Database, wid: int, rt: Runtime, owner: str, crash: bool) -> str:
    from calibration.simulation import default_home
    from kinematics.modules import mobility, six_dof_problems
    from kinematics.workspace import inside_mask, positioning_workspace

    _, outs, _ = outputs(db, wid)
    robot = nominal(db, outs["configure"]["configuration_id"])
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
        finish_step(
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


def _plan(db: Database, wid: int, rt: Runtime, owner: str, crash: bool) -> str:
    from calibration.simulation import default_home, sample_poses
    from kinematics.workspace import inside_mask

    params, outs, _ = outputs(db, wid)
    robot = nominal(db, outs["configure"]["configuration_id"])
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
    parts = [nearest_order(x, q_home[robot.actuated_mask]) for x in np.split(act, cuts)]
    with db.transaction() as s:
        finish_step(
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


def nearest_order(targets: np.ndarray, start: np.ndarray) -> np.ndarray:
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


def _collect(db: Database, wid: int, rt: Runtime, owner: str, crash: bool) -> str:
    from calibration.session import Session as MeasSession
    from service.robots.service import get_configuration
    from service.sessions.service import create_session

    params, outs, who = outputs(db, wid)
    cid = outs["configure"]["configuration_id"]
    robot = nominal(db, cid)
    plan = outs["plan"]
    tracker = (rt.tracker_factory or simulated_tracker)(params["tracker"], robot)
    t0 = time.perf_counter()
    home = np.array(plan["home"])
    # One deadline for the whole collection (PARCAL_COLLECT_DEADLINE_S, else 10 s + 5 s
    # per move), as for a collection run: no request has a fixed deadline of its own.
    parts = ("calibration", "end_effector", "validation")
    n_moves = sum(1 + sum(motion_steps(robot, home, plan[p])) for p in parts)
    gw = (rt.gateway_factory or default_gateway)(params["controller"], robot)
    try:

        def from_home(targets: list[list[float]]) -> Any:
            gw.robot = robot
            gw.move_to(home)
            return MeasSession("self-calibration", drive_and_read(gw, robot, home, targets))

        with gateway_deadline(gw, collect_deadline(n_moves)):
            s_cal = from_home(plan["calibration"])
            s_ee = from_home(plan["end_effector"])
            if rt.pause_s > 0:  # test hook: a window to kill the worker mid-step
                time.sleep(rt.pause_s)
            if crash:
                raise SimulatedCrash("simulated crash during collect")
            s_val = from_home(plan["validation"])
    finally:
        if hasattr(gw, "close"):
            gw.close()
    collect_s = time.perf_counter() - t0
    sessions = {"calibration": MeasSession("self-calibration", s_cal.q, robot=robot.name)}
    dropouts: dict[str, list[int]] = {}
    for part, read in (("end_effector", s_ee), ("validation", s_val)):
        T = tracker(read.q)
        seen = np.all(np.isfinite(T), axis=(1, 2))  # a lost pose comes back as NaN
        dropouts[part] = [int(i) for i in np.flatnonzero(~seen)]
        if int(seen.sum()) < 3:
            raise StepFailed(
                f"collect: the tracker saw {int(seen.sum())} of {len(seen)} {part} poses; "
                "at least 3 are needed"
            )
        sessions[part] = MeasSession(
            "end-effector", read.q[seen], T_world_tool=T[seen], robot=robot.name
        )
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
        finish_step(
            s,
            wid,
            "collect",
            {
                "session_ids": ids,
                "n_poses": {k: int(v.n_poses) for k, v in sessions.items()},
                "tracker_dropouts": dropouts,
                "collect_s": collect_s,
            },
        )
    return "succeeded"


def _job_reusable(db: Database, job_id: int | None) -> bool:
    """A job an earlier run of the step created is run on (or read) unless it failed or
    was cancelled: only a resumed, failed workflow makes a new one."""
    from service.jobs.models import Job

    if job_id is None:
        return False
    with db.read() as s, s.begin():
        job = s.get(Job, job_id)
        return job is not None and job.status not in ("failed", "cancelled")


def _run_to_end(db: Database, job_id: int, rt: Runtime, owner: str) -> tuple[str, int | None, Any]:
    """Run job ``job_id`` with the one job runner until it ends; returns its final state.

    The runner's fenced claim decides who computes: this worker, or another one
    that holds the job (then this step waits for it); a job whose worker died
    is taken over here once its lease expires.
    """
    from service.jobs.models import Job
    from service.jobs.runner import execute

    t_end = time.monotonic() + rt.job_timeout
    while True:
        execute(db, job_id, owner, rt.runner)
        with db.read() as s, s.begin():
            job = s.get(Job, job_id)
            assert job is not None
            status, vid, err = job.status, job.result_version_id, job.error_json
        if status in ("succeeded", "failed", "cancelled"):
            return status, vid, err
        if time.monotonic() > t_end:
            raise StepFailed(f"job {job_id} still {status} after {rt.job_timeout} s")
        time.sleep(0.2)


def _run_job_step(
    db: Database,
    wid: int,
    rt: Runtime,
    owner: str,
    step: tuple[str, str],
    sids: list[int],
    base: int | None,
) -> str:
    """A calibration step: ``step`` = (name, method); its job, run by the one job runner."""
    from service.jobs.service import create_job
    from service.versions.models import ModelVersion

    name, method = step
    _params, outs, who = outputs(db, wid)
    job_id = outs.get(name, {}).get("job_id")
    if not _job_reusable(db, job_id):
        body: dict[str, Any] = {
            "configuration_id": outs["configure"]["configuration_id"],
            "session_ids": sids,
            "validation_session_ids": [outs["collect"]["session_ids"]["validation"]],
            "method": method,
        }
        if base is not None:
            body["base_version_id"] = base
        if rt.pause_s > 0:  # test hook: slow iterations, so that a test can kill mid-job
            body["options"] = {"test_hooks": {"sleep_per_iteration_s": rt.pause_s / 10}}
        with db.transaction() as s:  # the job and the step output naming it, together
            job_id = create_job(s, body, who).id
            step_row(s, wid, name).output_json = json.dumps({"job_id": job_id})
    assert job_id is not None
    status, vid, err = _run_to_end(db, job_id, rt, owner)
    if status != "succeeded" or vid is None:
        raise StepFailed(f"{method} job {job_id} {status}: {err or 'no version'}")
    with db.transaction() as s:
        v = s.get(ModelVersion, vid)
        assert v is not None
        finish_step(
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


def _self_calibration(db: Database, wid: int, rt: Runtime, owner: str, crash: bool) -> str:
    params, outs, _ = outputs(db, wid)
    sid = outs["collect"]["session_ids"]["calibration"]
    step = ("self_calibration", params["methods"]["self_calibration"])
    return _run_job_step(db, wid, rt, owner, step, [sid], None)


def _end_effector(db: Database, wid: int, rt: Runtime, owner: str, crash: bool) -> str:
    params, outs, _ = outputs(db, wid)
    sid = outs["collect"]["session_ids"]["end_effector"]
    base = outs["self_calibration"]["version_id"]
    step = ("end_effector", params["methods"]["end_effector"])
    return _run_job_step(db, wid, rt, owner, step, [sid], base)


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


def _validation(db: Database, wid: int, rt: Runtime, owner: str, crash: bool) -> str:
    from calibration.metrics import evaluate
    from service.sessions.service import load_sessions
    from service.versions.models import ModelVersion

    params, outs, _ = outputs(db, wid)
    cid = outs["configure"]["configuration_id"]
    robot0 = nominal(db, cid)
    vid = outs["end_effector"]["version_id"]
    with db.read() as s, s.begin():
        v = s.get(ModelVersion, vid)
        assert v is not None
        calibrated = Robot.from_dict(json.loads(v.robot_json))
        held_out = load_sessions(s, [outs["collect"]["session_ids"]["validation"]], robot0)
    before = _summary(evaluate(robot0, held_out))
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
            step = step_row(s, wid, "validation")
            step.output_json = json.dumps(output)
        else:
            finish_step(s, wid, "validation", output)
    if not output["passed"]:
        raise StepFailed(
            f"validation: tool position rms {after[key]['rms']:.4g} mm after vs "
            f"{before[key]['rms']:.4g} mm before"
            + (f", limit {limit} mm" if limit is not None else "")
        )
    return "succeeded"


def _approval(db: Database, wid: int, rt: Runtime, owner: str, crash: bool) -> str:
    """``candidate`` now; ``approved`` now only if a deployer started the workflow with
    approval ``auto``, else the workflow waits for a deployer's :func:`engine.approve`."""
    from service.versions.service import set_alias

    params, outs, who = outputs(db, wid)
    cid = outs["configure"]["configuration_id"]
    version = outs["validation"]["version"]
    with db.transaction() as s:
        set_alias(
            s,
            cid,
            "candidate",
            {"version": version, "reason": f"workflow {wid}"},
            who,
            NO_HEADERS,
            None,
        )
        out = {
            "configuration_id": cid,
            "version": version,
            "version_id": outs["validation"]["version_id"],
        }
        if needs_approval(params, who):
            out["approved"] = False
            finish_step(s, wid, "approval", out, status="waiting")
            return "waiting"
        reason = f"workflow {wid}: validation passed (auto)"
        set_alias(s, cid, "approved", {"version": version, "reason": reason}, who, NO_HEADERS, None)
        out.update({"approved": True, "approved_by": "auto", "approved_by_token_id": who.token_id})
        finish_step(s, wid, "approval", out)
    return "succeeded"


def _deployer(db: Database, outs: dict[str, dict[str, Any]], creator: Any) -> Any:
    """As whom the workflow deploys: the deployer who approved it, else (auto) its creator."""
    approval = outs.get("approval", {})
    if approval.get("approved_by") == "auto" or "approved_by_token_id" not in approval:
        return creator
    with db.read() as s, s.begin():
        return principal(s, approval["approved_by_token_id"])


def _deploy(db: Database, wid: int, rt: Runtime, owner: str, crash: bool) -> str:
    """Record the deployment (once), hand it to a deployment worker, check the controller."""
    from service.deployments import service as dsvc
    from service.versions.models import ModelVersion

    params, outs, who = outputs(db, wid)
    vid = outs["validation"]["version_id"]
    dep_id = outs.get("deploy", {}).get("deployment_id")
    if dep_id is None:
        with db.transaction() as s:  # the record and the step output naming it, together
            v = s.get(ModelVersion, vid)
            assert v is not None
            # the deployer role is checked here: a workflow never deploys on its own; the
            # server's allow-list (PARCAL_CONTROLLERS) was applied when the API took the
            # request, with the API's settings
            d = dsvc.create_deployment(s, v, params["controller"], _deployer(db, outs, who), None)
            dep_id = d.id
            step_row(s, wid, "deploy").output_json = json.dumps({"deployment_id": dep_id})
        if rt.pause_s > 0:  # test hook: a window to kill the worker in the middle of the step
            time.sleep(rt.pause_s)
    if crash:
        raise SimulatedCrash("simulated crash during deploy (before the push)")
    with db.read() as s, s.begin():
        v = s.get(ModelVersion, vid)
        assert v is not None
        robot = Robot.from_dict(json.loads(v.robot_json))
        label = f"v{v.number}"
    status, detail = _push(db, dep_id, rt, owner)
    gw = (rt.gateway_factory or default_gateway)(params["controller"], robot)
    try:
        with gateway_deadline(gw, dsvc.deploy_deadline()):
            active = gw.query_active()
    finally:
        if hasattr(gw, "close"):
            gw.close()
    expected = dsvc.model_hash(robot, label)
    if status != "deployed" or active.hash != expected:
        raise StepFailed(
            f"deployment {dep_id} {status}: {detail}; controller's active model "
            f"{active.hash[:12]} ({active.version}), expected {expected[:12]} ({label})"
        )
    with db.transaction() as s:
        finish_step(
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


def _push(db: Database, deployment_id: int, rt: Runtime, owner: str) -> tuple[str, str | None]:
    """Have the deployment pushed and wait for its outcome.

    ``rt.dispatch_deployment`` is what the workers give: the deployment task's
    body with its retries, run in this worker; without one the push runs here
    once (:func:`service.deployments.service.run_deployment`). The record's
    claim lets one pusher win (a deployment worker's sweep may race this one);
    a record held by a dead worker is tried again once per lease until its
    lease has expired and someone takes it.
    """
    from service.deployments import service as dsvc
    from service.deployments.models import Deployment

    def dispatch() -> None:
        if rt.dispatch_deployment is not None:
            rt.dispatch_deployment(deployment_id)
            return
        factory: dsvc.GatewayFactory = dsvc.open_gateway
        if rt.gateway_factory is not None:
            factory = dsvc.plain_factory(rt.gateway_factory)
        dsvc.run_deployment(db.write, deployment_id, factory, owner=owner, final=True)

    t_end = time.monotonic() + rt.job_timeout
    next_send = 0.0
    while True:
        with db.read() as s, s.begin():
            d = s.get(Deployment, deployment_id)
            assert d is not None
            status, detail = d.status, d.detail
        if status not in ("pending", "pushing"):
            return status, detail
        if time.monotonic() > t_end:
            raise StepFailed(f"deployment {deployment_id} still {status} after {rt.job_timeout} s")
        if time.monotonic() >= next_send:
            dispatch()
            next_send = time.monotonic() + max(rt.runner.lease_seconds, 1.0)
            continue
        time.sleep(0.2)


STEP_FUNCS: dict[str, StepFunc] = {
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
