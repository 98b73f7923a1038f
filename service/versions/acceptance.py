"""Acceptance rules and drift detection, applied inside a job's version transaction.

A new version moves an alias automatically when the configuration's
:class:`~service.schedules.models.AcceptanceRule` passes (its metric - by default
the validation leg-end distance error, mm - is at most ``max_value`` and at
least ``min_improvement`` below the metric of the version the alias points at
now) or when the job was started by a schedule whose policy says so
(``propose`` -> candidate, ``auto-approve`` -> approved, ``auto-deploy`` ->
approved plus a deployment request that the gateway workers push; they move
``deployed`` once the controller has verified the model).

Drift: the predicted tool pose T_world_tool = T_world_base T_base_platform(q)
T_platform_tool of the new model is compared with that of the deployed
version at the robot's working poses (the rule's list of actuated joint values,
else the job's calibration poses); the largest translation (mm) and rotation
(rad, angle of R_old^T R_new) changes are stored as a drift flag when either
exceeds the rule's threshold. Forward kinematics is the numerical one of
:func:`kinematics.fk.forward` (eqs. 4.16-4.25).
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from calibration.session import Session as MeasSession
from kinematics.robot import Robot
from service.audit.service import record
from service.auth.models import Role
from service.auth.service import Principal
from service.schedules.models import AcceptanceRule, DriftFlag, ScheduleRun
from service.versions.models import Alias, ModelVersion
from service.versions.service import move_alias

log = logging.getLogger("parcal.workers")


class Job(Protocol):
    """What the rules read of the job that made the version (a ``service.jobs.models.Job``;
    a protocol, so that versions does not import jobs, which imports versions)."""

    @property
    def id(self) -> int: ...

    @property
    def created_by_id(self) -> int | None: ...


MAX_WORKING_POSES = 200


def metric_value(metrics: dict[str, Any], path: str) -> float | None:
    """The number at dotted ``path`` in a metrics document (None if absent or not finite)."""
    cur: Any = metrics
    for part in path.split("."):
        if not isinstance(cur, dict) or part not in cur:
            return None
        cur = cur[part]
    if isinstance(cur, bool) or not isinstance(cur, int | float) or not np.isfinite(cur):
        return None
    return float(cur)


def judge(rule: AcceptanceRule, new: float | None, current: float | None) -> tuple[bool, str]:
    """Does a version with metric ``new`` pass ``rule`` against the alias's ``current``?"""
    if new is None:
        return False, f"the version has no metric {rule.metric!r}"
    if rule.max_value is not None and new > rule.max_value:
        return False, f"{rule.metric} = {new:.6g} is above the limit {rule.max_value:g}"
    if rule.min_improvement is not None and current is not None:
        gain = current - new
        if gain < rule.min_improvement:
            return False, (
                f"{rule.metric} improved by {gain:.6g} ({current:.6g} -> {new:.6g}), "
                f"less than the required {rule.min_improvement:g}"
            )
    return True, f"{rule.metric} = {new:.6g} passes"


def tool_pose_change(
    old: Robot, new: Robot, q_actuated: np.ndarray, q_start: Any = None
) -> dict[str, Any]:
    """Largest predicted tool-pose change between two models at actuated poses (P, n_act).

    Returns ``{"max_translation_mm", "max_rotation_rad", "n_poses", "n_failed"}``;
    poses where either forward kinematics does not converge are left out.
    """
    from kinematics import fk

    def tool(r: Robot) -> tuple[np.ndarray, np.ndarray]:
        res = fk.forward(r, q_actuated, q_start)
        T = r.T_world_base @ res.T_base_platform @ r.T_platform_tool
        return T, np.asarray(res.converged, dtype=bool)

    Ta, oka = tool(old)
    Tb, okb = tool(new)
    ok = oka & okb
    if not ok.any():
        return {
            "max_translation_mm": float("nan"),
            "max_rotation_rad": float("nan"),
            "n_poses": 0,
            "n_failed": int(ok.size),
        }
    Ta, Tb = Ta[ok], Tb[ok]
    dt_mm = np.linalg.norm(Tb[:, :3, 3] - Ta[:, :3, 3], axis=1)
    R = np.einsum("nji,njk->nik", Ta[:, :3, :3], Tb[:, :3, :3])
    cos = np.clip((np.trace(R, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    ang = np.arccos(cos)
    return {
        "max_translation_mm": float(dt_mm.max()),
        "max_rotation_rad": float(ang.max()),
        "n_poses": int(ok.sum()),
        "n_failed": int((~ok).sum()),
    }


def _system(job: Job, why: str) -> Principal:
    """The actor of automatic changes: the job's creator token (may be None), admin rights."""
    return Principal(
        token_id=job.created_by_id,  # type: ignore[arg-type]
        name=f"parcal-worker ({why})",
        role=Role.admin,
    )


def _move(s: Session, job: Job, v: ModelVersion, alias: str, reason: str) -> None:
    who = _system(job, reason)
    move_alias(s, v.configuration_id, alias, who, None, version_id=v.id, reason=reason)


#: Records a deployment: ``(db, version, controller, who, request_id) -> row`` - the one
#: deployment service, :func:`service.deployments.service.create_deployment`, given by the
#: caller (deployments imports versions, so versions does not import deployments).
CreateDeployment = Callable[[Session, ModelVersion, str, Principal, str | None], Any]


def _auto_deploy(s: Session, job: Job, v: ModelVersion, create: CreateDeployment) -> Any:
    """A pending deployment of ``v`` (pushed by the gateway workers, which move ``deployed``).

    Returns its id, or the reason in words when none could be made (no controller).
    """
    from service.problems import Problem
    from service.settings import Settings

    controller = Settings().controller_url
    if not controller:
        return "not deployed: PARCAL_CONTROLLER_URL is not set"
    try:
        row = create(s, v, controller, _system(job, "auto-deploy"), None)
    except Problem as exc:  # an invalid controller address: keep the version, say why
        return f"not deployed: {exc.detail}"
    return int(row.id)


def apply_rules(
    s: Session,
    job: Job,
    v: ModelVersion,
    robot: Robot,
    sessions: list[MeasSession],
    create_deployment: CreateDeployment,
) -> list[dict[str, Any]]:
    """Alias moves, deployment requests (``create_deployment``) and drift flags for the new
    version ``v``."""
    decisions: list[dict[str, Any]] = []
    rule = s.get(AcceptanceRule, v.configuration_id)
    run = s.scalar(select(ScheduleRun).where(ScheduleRun.job_id == job.id))
    metrics = json.loads(v.metrics_json)
    passed = True
    if rule is not None:
        cur_alias = s.scalar(
            select(Alias).where(
                Alias.configuration_id == v.configuration_id, Alias.name == rule.alias
            )
        )
        current = None
        if cur_alias is not None:
            cv = s.get(ModelVersion, cur_alias.version_id)
            current = metric_value(json.loads(cv.metrics_json), rule.metric) if cv else None
        passed, why = judge(rule, metric_value(metrics, rule.metric), current)
        decisions.append({"rule": rule.alias, "passed": passed, "reason": why})
        if passed and run is None:
            _move(s, job, v, rule.alias, f"acceptance rule: {why}")
    if run is not None and passed:
        targets = {
            "propose": ["candidate"],
            "auto-approve": ["approved"],
            "auto-deploy": ["approved"],
        }.get(run.policy, [])
        for alias in targets:
            _move(s, job, v, alias, f"schedule {run.schedule_id} policy {run.policy}")
        decision: dict[str, Any] = {
            "schedule": run.schedule_id,
            "policy": run.policy,
            "aliases": targets,
        }
        if run.policy == "auto-deploy":
            decision["deployment"] = _auto_deploy(s, job, v, create_deployment)
        decisions.append(decision)
    if rule is not None and (
        rule.drift_threshold_mm is not None or rule.drift_threshold_rad is not None
    ):
        flag = _drift(s, rule, v, robot, sessions)
        if flag is not None:
            decisions.append({"drift_flag": flag.id})
    if decisions:
        record(
            s,
            _system(job, "acceptance"),
            "version.acceptance",
            f"versions/{v.id}",
            {"job_id": job.id, "decisions": decisions},
            None,
        )
    return decisions


def _drift(
    s: Session, rule: AcceptanceRule, v: ModelVersion, robot: Robot, sessions: list[MeasSession]
) -> DriftFlag | None:
    dep = s.scalar(
        select(Alias).where(Alias.configuration_id == v.configuration_id, Alias.name == "deployed")
    )
    if dep is None or dep.version_id == v.id:
        return None
    old_row = s.get(ModelVersion, dep.version_id)
    assert old_row is not None
    old = Robot.from_dict(json.loads(old_row.robot_json))
    q_start = None
    if rule.working_poses_json:
        qa = np.asarray(json.loads(rule.working_poses_json), dtype=float)
    else:
        q = np.concatenate([ss.q for ss in sessions])[:MAX_WORKING_POSES]
        qa = q[:, robot.actuated_mask]
        q_start = q[:, robot.passive_mask]
    change = tool_pose_change(old, robot, qa, q_start)
    over_t = (
        rule.drift_threshold_mm is not None
        and change["max_translation_mm"] > rule.drift_threshold_mm
    )
    over_r = (
        rule.drift_threshold_rad is not None
        and change["max_rotation_rad"] > rule.drift_threshold_rad
    )
    if not (over_t or over_r):
        return None
    flag = DriftFlag(
        configuration_id=v.configuration_id,
        version_id=v.id,
        deployed_version_id=old_row.id,
        max_translation_mm=change["max_translation_mm"],
        max_rotation_rad=change["max_rotation_rad"],
        n_poses=change["n_poses"],
        detail=(
            f"v{v.number} moves the tool by up to {change['max_translation_mm']:.3f} mm and "
            f"{change['max_rotation_rad']:.2e} rad against the deployed v{old_row.number} at "
            f"{change['n_poses']} working poses (thresholds {rule.drift_threshold_mm} mm, "
            f"{rule.drift_threshold_rad} rad)"
        ),
        acknowledged=False,
    )
    s.add(flag)
    s.flush()
    return flag
