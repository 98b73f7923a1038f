"""The data and the actions behind the console's operations pages (issue 13, item 3).

Model versions, deployments, workflows, schedules and drift: every read is a bounded
query (a page, a limit, a cursor), every action goes through the domain service that the
API's route calls (:func:`service.versions.service.move_alias`,
:func:`service.deployments.service.create_deployment`,
:func:`service.workflows.engine.resume` / :func:`~service.workflows.engine.approve`),
so the console applies the same rules (roles, If-Match, controller checks, audit) and
never runs long work: a deployment or a resumed workflow is only recorded, and the
caller hands its id to the workers after the commit.

The per-pose residuals of a version are the one computed thing: the leg-end distance
errors of eq. 5.34, ``| |p_{i+1} - p_i| - a_i |`` averaged over the N loops of a pose
(mm), of the starting model ("before") and of the version ("after") on the version's
calibration and held-out sessions. They are a closed-form forward map of the stored
readings (no iteration), fetched by the page as JSON only when it is shown, and cached
per version (a version and its sessions are immutable).
"""

from __future__ import annotations

import datetime as dt
import json
import math
import re
from dataclasses import dataclass
from typing import Any

import numpy as np
from sqlalchemy import literal, select
from sqlalchemy.orm import Session

from calibration.metrics import leg_end_distance_errors
from calibration.session import Session as MeasSession
from kinematics.robot import Robot
from service.auth.service import Principal
from service.common.http import newest
from service.console.robot_service import Lru
from service.db import utcnow
from service.deployments import service as deployments
from service.deployments.models import Deployment
from service.problems import Problem, conflict
from service.robots.models import Configuration, RobotRecord
from service.robots.service import configuration_robot, get_configuration
from service.schedules.models import DriftFlag, Schedule
from service.sessions.models import MeasurementSession
from service.versions import service as versions
from service.versions.models import ALIASES, ModelVersion
from service.workflows import engine as workflows
from service.workflows.models import Workflow

#: How many ancestors and children the lineage graph of a version shows.
LINEAGE_DEPTH = 6
#: Deployments looked at for the overview (newest first), and shown per controller there.
DEPLOYMENT_WINDOW = 200
CONTROLLERS_SHOWN = 20
DEPLOYMENTS_PER_CONTROLLER = 6
#: One controller's timeline, workflows and schedules: rows per page.
PAGE = 25
#: Versions on one accuracy-over-time chart (newest), and drift flags marked on it.
ACCURACY_POINTS = 500
DRIFT_FLAGS = 100
#: Residual JSON of this many versions kept in memory (immutable data: no invalidation).
RESIDUAL_CACHE = 64
#: The held-out accuracy the fleet is judged by, then the calibration one (old documents).
ACCURACY_METRICS = (
    ("validation.after.leg_end_distance_error_mm.mean", "held-out"),
    ("calibration.after.leg_end_distance_error_mm.mean", "calibration"),
    ("calibration.after.mean_leg_end_distance_error_mm", "calibration"),
)


def _labels_of(db: Session, ids: list[int]) -> dict[int, tuple[str, int]]:
    """(robot name, configuration id) of each version id (one query)."""
    if not ids:
        return {}
    q = (
        select(ModelVersion.id, ModelVersion.number, RobotRecord.name, Configuration.id)
        .join(Configuration, Configuration.id == ModelVersion.configuration_id)
        .join(RobotRecord, RobotRecord.id == Configuration.robot_id)
        .where(ModelVersion.id.in_(ids))
    )
    return {vid: (f"{name} v{number}", cid) for vid, number, name, cid in db.execute(q)}


# ---------------------------------------------------------------- model version


@dataclass(frozen=True)
class AliasState:
    """One of a configuration's three aliases as the version page offers to move it.

    ``etag`` is the alias's current ETag (what an alias move sends as If-Match), None
    when the alias does not exist yet (the move then creates it, ``If-None-Match: *``).
    """

    name: str
    version_id: int | None
    number: int | None
    etag: str | None

    @property
    def needs(self) -> str:
        """The role moving this alias needs (the versions service's rule)."""
        return "deployer" if self.name == "deployed" else "operator"


def alias_states(db: Session, config_id: int) -> list[AliasState]:
    """The configuration's aliases in :data:`ALIASES` order, absent ones included."""
    rows = {a.name: a for a in versions.list_aliases(db, config_id)}
    out = []
    for name in ALIASES:
        a = rows.get(name)
        if a is None:
            out.append(AliasState(name, None, None, None))
            continue
        v = versions.get_version(db, a.version_id)
        out.append(AliasState(name, v.id, v.number, versions.alias_etag(a)))
    return out


def lineage(db: Session, v: ModelVersion) -> dict[str, Any]:
    """Up to :data:`LINEAGE_DEPTH` ancestors (oldest first) and children of ``v``.

    Two queries: the ancestors by a recursive CTE along ``parent_version_id`` (id,
    number and method only: no model text is read), the children by the configuration's
    index.
    """
    mv = ModelVersion
    cols = (mv.id, mv.number, mv.method, mv.parent_version_id)
    up = select(*cols, literal(1).label("depth")).where(mv.id == v.parent_version_id)
    chain = up.cte("chain", recursive=True)
    chain = chain.union_all(
        select(*cols, (chain.c.depth + 1).label("depth"))
        .join(chain, mv.id == chain.c.parent_version_id)
        .where(chain.c.depth < LINEAGE_DEPTH)
    )
    found = list(db.execute(select(chain).order_by(chain.c.depth.desc())))
    ancestors = [{"id": r.id, "label": f"v{r.number}", "method": r.method} for r in found]
    more = bool(found) and len(found) >= LINEAGE_DEPTH and found[0].parent_version_id is not None
    q = (
        select(mv.id, mv.number, mv.method)
        .where(mv.configuration_id == v.configuration_id, mv.parent_version_id == v.id)
        .order_by(mv.id)
        .limit(LINEAGE_DEPTH)
    )
    children = [{"id": i, "label": f"v{n}", "method": m} for i, n, m in db.execute(q)]
    return {"ancestors": ancestors, "children": children, "more_ancestors": more}


def identified_rows(identified: dict[str, Any]) -> list[dict[str, Any]]:
    """The identified errors per leg and dyad: ``dt`` (twist of eq. 5.8: v mm, w rad) and,
    per leg, ``dp`` (leg end p', mm) -- the rows of the version page's parameter table."""
    rows: list[dict[str, Any]] = []
    dts = identified.get("dt")
    dps = identified.get("dp") or []
    if not isinstance(dts, list):
        return rows
    for i, leg in enumerate(dts):
        for j, d in enumerate(leg if isinstance(leg, list) else []):
            rows.append({"leg": i, "dyad": j, "dt": d if isinstance(d, list) else []})
        if i < len(dps) and isinstance(dps[i], list):
            rows.append({"leg": i, "dyad": None, "dp": dps[i]})
    return rows


_UNC_ROW = re.compile(
    r"^(?:legs\[(?P<leg>\d+)\](?:\.dyads\[(?P<dyad>\d+)\])?|(?P<group>\w+)(?:\[(?P<i>\d+)\])?)"
    r"(?:\.(?:dt|dp))?\[(?P<k>\d+)\]$"
)
_GROUP_LABELS = {
    "platform_points": "platform point p″",
    "T_world_base": "T_B0,B (base frame)",
    "T_platform_tool": "T_A,E (tool)",
}


def _unc_label(m: re.Match[str]) -> tuple[str, str]:
    """(row label, the cells' kind: twist (v mm, ω rad) or point (mm)) of a parameter name."""
    if m["leg"] is not None:
        leg = int(m["leg"]) + 1
        if m["dyad"] is not None:
            return f"Leg {leg}, dyad {int(m['dyad']) + 1}", "twist"
        return f"Leg {leg}, leg end p′", "point"
    group = m["group"] or ""
    label = _GROUP_LABELS.get(group, group.replace("_", " "))
    if m["i"] is not None and group != "leg_end_distances":
        label = f"{label} {int(m['i']) + 1}"
    return label, "twist" if group.startswith("T_") else "point"


def uncertainty_rows(unc: Any) -> list[dict[str, Any]]:
    """The rows of the version page's uncertainty table, one per dyad, leg end, platform
    point or frame, from the stored :func:`service.jobs.runner.uncertainty`.

    Every cell holds ``value`` and ``std`` in the unit shown (mm; rotations in mrad) and
    the parameter's ``status`` (``identified``, ``not identifiable`` (gauge), ``fixed``).
    """
    rows: dict[str, dict[str, Any]] = {}
    if not isinstance(unc, dict):
        return []
    for p in unc.get("parameters") or []:
        m = _UNC_ROW.match(str(p.get("name", "")))
        if m is None or not _is_float(p.get("value")):
            continue
        label, kind = _unc_label(m)
        if m["group"] == "leg_end_distances":
            label, k = "leg-end distances a", int(m["i"] or m["k"])
        else:
            k = int(m["k"])
        row = rows.setdefault(label, {"label": label, "kind": kind, "cells": [None] * 6})
        f = 1000.0 if kind == "twist" and k >= 3 else 1.0  # rad -> mrad
        std = p.get("std")
        if k < 6:
            row["cells"][k] = {
                "name": p["name"],
                "value": float(p["value"]) * f,
                "std": float(std) * f if _is_float(std) else None,
                "status": str(p.get("status", "")),
            }
    return list(rows.values())


def parent_diff(db: Session, v: ModelVersion) -> dict[str, Any] | None:
    """:func:`service.versions.service.diff` from the parent to ``v``, None without parent."""
    if v.parent_version_id is None:
        return None
    parent = db.get(ModelVersion, v.parent_version_id)
    if parent is None:
        return None
    try:
        return versions.diff(parent, v)
    except Problem as p:  # another structure: say so instead of a table
        return {"error": p.detail}


_STAT_PREFIXES = ("mean", "max", "rms")


def metric_rows(metrics: Any, path: str = "") -> list[tuple[str, dict[str, float]]]:
    """:func:`service.console.service.metric_rows` plus the plain-number statistics some
    methods store (``calibration.after.mean_leg_end_distance_error_mm``: the mean of
    ``calibration.after.leg_end_distance_error_mm``), merged into the same rows."""
    rows: dict[str, dict[str, float]] = {}

    def walk(doc: Any, at: str) -> None:
        if not isinstance(doc, dict):
            return
        if "mean" in doc or "max" in doc:
            stats = {k: float(doc[k]) for k in _STAT_PREFIXES if _is_float(doc.get(k))}
            rows.setdefault(at or "value", {}).update(stats)
            return
        for key, value in doc.items():
            stat, _, rest = str(key).partition("_")
            if _is_float(value) and stat in _STAT_PREFIXES and rest:
                rows.setdefault(f"{at}.{rest}" if at else rest, {})[stat] = float(value)
            else:
                walk(value, f"{at}.{key}" if at else str(key))

    walk(metrics, path)
    return list(rows.items())


def _is_float(x: Any) -> bool:
    """A finite number (bools are not numbers here)."""
    return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)


def version_context(db: Session, summary: dict[str, Any]) -> dict[str, Any]:
    """What the version page adds to :func:`service.console.service.version_page`'s
    ``summary``: aliases with their ETags, lineage, identified rows, diagnostics and the
    diff against the parent (a handful of indexed queries, none over the poses)."""
    v = versions.get_version(db, summary["id"])
    diag = json.loads(v.diagnostics_json)
    unc = diag.pop("uncertainty", None) if isinstance(diag, dict) else None
    return {
        "uncertainty": unc if isinstance(unc, dict) else None,
        "uncertainty_rows": uncertainty_rows(unc),
        "metric_rows": metric_rows(summary["metrics"]),
        "alias_states": alias_states(db, v.configuration_id),
        "lineage": lineage(db, v),
        "identified_rows": identified_rows(summary["identified"]),
        "identified_extra": {
            k: val for k, val in summary["identified"].items() if k not in ("dt", "dp")
        },
        "diag": diag if isinstance(diag, dict) else {},
        "diff": parent_diff(db, v),
        "session_ids": json.loads(v.session_ids_json),
        "validation_session_ids": json.loads(v.validation_session_ids_json),
        "content_hash": v.content_hash,
        "note": v.note,
    }


def move_alias(
    db: Session,
    version_id: int,
    name: str,
    who: Principal,
    request_id: str | None,
    if_match: str | None,
    reason: str | None,
) -> None:
    """Point alias ``name`` of the version's configuration at the version (and commit).

    ``if_match`` is the alias's ETag as the page saw it (sent as If-Match: 412 when
    someone moved it since); empty when the page saw no such alias (then
    ``If-None-Match: *``: 412 when someone created it since). Roles, locking and the
    audit row are :func:`service.versions.service.move_alias`'s.
    """
    v = versions.get_version(db, version_id)
    expected = (if_match or "").strip() or None
    versions.move_alias(
        db,
        v.configuration_id,
        name,
        who,
        request_id,
        version_id=v.id,
        reason=(reason or "").strip() or "moved in the console",
        expected_etag=expected,
        create_only=expected is None,
    )
    db.commit()


#: The residual documents of the last :data:`RESIDUAL_CACHE` versions, keyed by the
#: database's URL and the version id (one process may serve several databases: tests,
#: benches), so a version id never finds another database's document.
RESIDUALS = Lru(RESIDUAL_CACHE)


def _starting_model(db: Session, v: ModelVersion) -> Robot:
    """The model the version was calibrated from: its parent's, else the configuration's."""
    if v.parent_version_id is not None:
        parent = db.get(ModelVersion, v.parent_version_id)
        if parent is not None:
            return Robot.from_dict(json.loads(parent.robot_json))
    return configuration_robot(get_configuration(db, v.configuration_id))


def _pose_errors(robot: Robot, q: np.ndarray) -> list[float]:
    """Per pose the mean over loops of |leg-end distance error| (mm, eq. 5.34's terms)."""
    e = np.abs(leg_end_distance_errors(robot, q)).mean(axis=1)
    return [round(float(x), 6) for x in e]


def _data_set(db: Session, ids: list[int], before: Robot, after: Robot) -> dict[str, Any] | None:
    """Residuals before/after on the sessions ``ids`` (None without sessions)."""
    if not ids:
        return None
    rows = db.scalars(select(MeasurementSession).where(MeasurementSession.id.in_(ids)))
    by_id = {r.id: r for r in rows}
    missing = [i for i in ids if i not in by_id]
    if missing:
        return {"error": f"session {missing[0]} no longer exists", "session_ids": ids}
    try:
        qs = [
            np.asarray(MeasSession.from_dict(json.loads(by_id[i].document_json), before).q)
            for i in ids
        ]
        q = np.concatenate(qs)
        return {
            "session_ids": ids,
            "n_poses": int(q.shape[0]),
            "before": _pose_errors(before, q),
            "after": _pose_errors(after, q),
        }
    except (ValueError, KeyError) as exc:  # a session the model cannot evaluate
        return {"error": str(exc), "session_ids": ids}


def residuals(db: Session, version_id: int) -> dict[str, Any]:
    """Per-pose residuals of a version (404 if unknown), as the version page plots them.

    ``{"version_id", "quantity", "unit", "calibration": {...} | None, "validation": ...}``
    with per data set ``n_poses``, ``before`` and ``after`` (lists of P floats, mm).
    """
    key = (db.get_bind().engine.url.render_as_string(hide_password=True), version_id)
    cached: dict[str, Any] | None = RESIDUALS.get(key)
    if cached is not None:
        return cached
    v = versions.get_version(db, version_id)
    before = _starting_model(db, v)
    after = Robot.from_dict(json.loads(v.robot_json))
    doc = {
        "version_id": v.id,
        "quantity": "mean |leg-end distance error| per pose (eq. 5.34)",
        "unit": "mm",
        "calibration": _data_set(db, json.loads(v.session_ids_json), before, after),
        "validation": _data_set(db, json.loads(v.validation_session_ids_json), before, after),
    }
    RESIDUALS.put(key, doc)
    return doc


def export_name(v: ModelVersion) -> str:
    """The file name of a version's exported model (as ``GET /versions/{id}/export``)."""
    return f"config{v.configuration_id}-v{v.number}.robot.json"


# ---------------------------------------------------------------- deployments


@dataclass(frozen=True)
class DeploymentRow:
    """One deployment on a controller's timeline."""

    id: int
    version_id: int
    version: str
    configuration_id: int | None
    controller: str
    status: str
    detail: str
    nack_reason: str | None
    model_hash: str | None
    active_hash: str | None
    attempts: int
    created_at: dt.datetime
    finished_at: dt.datetime | None

    @property
    def outcome(self) -> str:
        """What a person reads: verified / rejected (reason) / failed / waiting."""
        if self.status == "deployed":
            return "verified"
        if self.status == "rejected":
            return f"rejected ({self.nack_reason or 'no reason given'})"
        if self.status == "failed":
            return "failed"
        return "waiting for the gateway" if self.status == "pending" else "pushing"

    @property
    def hashes_match(self) -> bool | None:
        """Pushed hash equals the hash the controller reports active (None: not known)."""
        if not self.model_hash or not self.active_hash:
            return None
        return self.model_hash == self.active_hash


#: The columns a timeline shows (plain rows: no ORM objects for a page of history).
_DEPLOYMENT_COLUMNS = (
    Deployment.id,
    Deployment.version_id,
    Deployment.version_label,
    Deployment.controller,
    Deployment.status,
    Deployment.detail,
    Deployment.nack_reason,
    Deployment.model_hash,
    Deployment.active_hash,
    Deployment.attempts,
    Deployment.created_at,
    Deployment.finished_at,
)


def _deployment_rows(found: list[Any], labels: dict[int, tuple[str, int]]) -> list[DeploymentRow]:
    """Timeline rows of the deployment rows ``found`` (:data:`_DEPLOYMENT_COLUMNS`), with the
    robot and version label of each (``labels``: :func:`_labels_of`)."""
    out = []
    for d in found:
        fields = d._asdict()  # the other columns carry over by name
        stored = fields.pop("version_label") or f"version {d.version_id}"
        label, cid = labels.get(d.version_id, (stored, None))
        fields.update(
            version=label,
            configuration_id=cid,
            detail=d.detail or "",
            attempts=d.attempts or 0,
        )
        out.append(DeploymentRow(**fields))
    return out


@dataclass
class ControllerTimeline:
    """A controller's deployments, newest first, and the versions it may roll back to."""

    controller: str
    rows: list[DeploymentRow]

    @property
    def active(self) -> DeploymentRow | None:
        """The newest verified deployment: what runs on the controller now."""
        return next((r for r in self.rows if r.status == "deployed"), None)

    @property
    def rollback_targets(self) -> list[DeploymentRow]:
        """Earlier verified deployments of other versions (one per version, newest first)."""
        active = self.active
        seen = {active.version_id} if active else set()
        out = []
        for r in self.rows:
            if r.status == "deployed" and r.version_id not in seen:
                seen.add(r.version_id)
                out.append(r)
        return out


def deployment_overview(db: Session) -> list[ControllerTimeline]:
    """The :data:`CONTROLLERS_SHOWN` controllers most recently deployed to (among the
    newest :data:`DEPLOYMENT_WINDOW` deployments), each with its newest
    :data:`DEPLOYMENTS_PER_CONTROLLER` deployments: two queries."""
    q = select(*_DEPLOYMENT_COLUMNS).order_by(Deployment.id.desc()).limit(DEPLOYMENT_WINDOW)
    groups: dict[str, list[Any]] = {}
    for d in db.execute(q):
        if d.controller not in groups and len(groups) >= CONTROLLERS_SHOWN:
            continue
        rows = groups.setdefault(d.controller, [])
        if len(rows) < DEPLOYMENTS_PER_CONTROLLER:
            rows.append(d)
    labels = _labels_of(db, sorted({d.version_id for rows in groups.values() for d in rows}))
    return [ControllerTimeline(c, _deployment_rows(rows, labels)) for c, rows in groups.items()]


def controller_timeline(
    db: Session, controller: str, before: int | None
) -> tuple[ControllerTimeline, int | None]:
    """One page (:data:`PAGE`, newest first, id < ``before``) of a controller's deployments
    and the cursor of the next (older) page."""
    q = select(*_DEPLOYMENT_COLUMNS).where(Deployment.controller == controller)
    if before is not None:
        q = q.where(Deployment.id < before)
    found = list(db.execute(q.order_by(Deployment.id.desc()).limit(PAGE + 1)))
    more = len(found) > PAGE
    found = found[:PAGE]
    labels = _labels_of(db, sorted({d.version_id for d in found}))
    timeline = ControllerTimeline(controller, _deployment_rows(found, labels))
    return timeline, (found[-1].id if more else None)


def rollback(
    db: Session,
    deployment_id: int,
    who: Principal,
    request_id: str | None,
    allowed: list[str] | None,
) -> Deployment:
    """Deploy again the version a verified deployment put on its controller (the caller
    commits and dispatches). Role, controller check and audit are
    :func:`service.deployments.service.create_deployment`'s; 409 unless the deployment
    was verified (an unverified one is nothing to go back to)."""
    deployments.check_deployer(who)
    d = deployments.get_deployment(db, deployment_id)
    if d.status != "deployed":
        raise conflict(
            f"deployment {d.id} is {d.status}: only a verified deployment can be rolled back to",
            "deployment_id",
        )
    v = versions.get_version(db, d.version_id)
    return deployments.create_deployment(db, v, d.controller, who, request_id, allowed=allowed)


# ---------------------------------------------------------------- workflows

#: What each step of the reconfiguration workflow does (docs/workflow.md).
STEP_PURPOSE = {
    "configure": "stores the new assembly as the robot's configuration",
    "check": "checks mobility, 6-DOF problems and the workspace around home",
    "plan": "plans the poses to measure (calibration, end-effector, validation)",
    "collect": "drives the robot through the poses and stores the sessions",
    "self_calibration": "runs the self-calibration job",
    "end_effector": "runs the end-effector calibration job",
    "validation": "compares held-out accuracy before and after with the limit",
    "approval": "moves 'approved' (automatically, or when a deployer approves)",
    "deploy": "pushes the approved model and verifies it on the controller",
}


def workflow_list(db: Session, before: int | None) -> tuple[list[dict[str, Any]], int | None]:
    """One page of workflows, newest first, with the robot's name; and the next cursor."""
    q = select(Workflow, RobotRecord.name).join(RobotRecord, RobotRecord.id == Workflow.robot_id)
    if before is not None:
        q = q.where(Workflow.id < before)
    found = list(db.execute(q.order_by(Workflow.id.desc()).limit(PAGE + 1)))
    more = len(found) > PAGE
    rows: list[dict[str, Any]] = [
        {
            "id": wf.id,
            "robot": name,
            "robot_id": wf.robot_id,
            "status": wf.status,
            "current_step": wf.current_step,
            "error": wf.error,
            "created_at": wf.created_at,
            "updated_at": wf.updated_at,
        }
        for wf, name in found[:PAGE]
    ]
    return rows, (found[PAGE - 1][0].id if more else None)


def summarise(value: Any, depth: int = 0) -> str:
    """A step output value in one short line (long lists become their length)."""
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, list):
        if len(value) > 6 or (depth > 0 and any(isinstance(x, list | dict) for x in value)):
            return f"{len(value)} items"
        return "[" + ", ".join(summarise(x, depth + 1) for x in value) + "]"
    if isinstance(value, dict):
        if depth > 1:
            return f"{len(value)} fields"
        return ", ".join(f"{k}: {summarise(x, depth + 1)}" for k, x in value.items())
    if value is None:
        return "none"
    text = str(value)
    return text if len(text) <= 200 else text[:197] + "..."


def workflow_page(db: Session, workflow_id: int) -> dict[str, Any]:
    """The workflow's view (:func:`service.workflows.engine.view`; 404 if unknown) with the
    robot's name, each step's purpose and its output summarised field by field."""
    wf = workflows.get(db, workflow_id)
    view = workflows.view(db, wf)
    robot = db.get(RobotRecord, wf.robot_id)
    view["robot"] = robot.name if robot else f"robot {wf.robot_id}"
    for s in view["steps"]:
        s["purpose"] = STEP_PURPOSE.get(s["name"], "")
        out = s["output"] if isinstance(s["output"], dict) else {}
        s["fields"] = [(k, summarise(v), v) for k, v in out.items()]
    view["resumable"] = workflows_resumable(wf)
    return view


def workflows_resumable(wf: Workflow) -> bool:
    """The rule of :func:`service.workflows.engine.resume`: failed, queued or abandoned."""
    if wf.status in ("failed", "queued"):
        return True
    now = utcnow()
    return wf.status == "running" and (wf.lease_expires_at is None or wf.lease_expires_at < now)


# ---------------------------------------------------------------- schedules and drift


def schedule_list(db: Session, after: int) -> tuple[list[dict[str, Any]], int | None]:
    """One page (:data:`PAGE`) of schedules by id with their robot, and the next cursor."""
    q = (
        select(Schedule, RobotRecord.name)
        .join(Configuration, Configuration.id == Schedule.configuration_id)
        .join(RobotRecord, RobotRecord.id == Configuration.robot_id)
        .where(Schedule.id > after)
        .order_by(Schedule.id)
        .limit(PAGE + 1)
    )
    found = list(db.execute(q))
    more = len(found) > PAGE
    rows: list[dict[str, Any]] = [{"s": s, "robot": name} for s, name in found[:PAGE]]
    return rows, (found[PAGE - 1][0].id if more else None)


def _dig(doc: Any, path: str) -> float | None:
    for key in path.split("."):
        if not isinstance(doc, dict):
            return None
        doc = doc.get(key)
    ok = isinstance(doc, int | float) and not isinstance(doc, bool) and math.isfinite(doc)
    return float(doc) if ok else None


def accuracy_of(metrics: Any) -> tuple[float, str] | None:
    """(held-out accuracy in mm, data set) of a version's metrics; calibration if none."""
    for path, data_set in ACCURACY_METRICS:
        value = _dig(metrics, path)
        if value is not None:
            return value, data_set
    return None


def _epoch(t: dt.datetime) -> float:
    return (t if t.tzinfo else t.replace(tzinfo=dt.UTC)).timestamp()


_FLAG_COLUMNS = (
    DriftFlag.id,
    DriftFlag.created_at,
    DriftFlag.version_id,
    DriftFlag.deployed_version_id,
    DriftFlag.max_translation_mm,
    DriftFlag.max_rotation_rad,
    DriftFlag.acknowledged,
    DriftFlag.detail,
)


def accuracy_series(db: Session, config_id: int) -> dict[str, Any]:
    """The accuracy over time of a configuration (404 if unknown), for the drift chart.

    ``points``: the newest :data:`ACCURACY_POINTS` versions with an accuracy
    (:func:`accuracy_of`), oldest first, ``t`` in Unix seconds and ``value`` in mm;
    ``flags``: its newest :data:`DRIFT_FLAGS` drift flags (when and how far the tool
    moved).
    """
    cfg = get_configuration(db, config_id)
    robot = db.get(RobotRecord, cfg.robot_id)
    q = (
        select(
            ModelVersion.id, ModelVersion.number, ModelVersion.created_at, ModelVersion.metrics_json
        )
        .where(ModelVersion.configuration_id == config_id)
        .order_by(ModelVersion.id.desc())
        .limit(ACCURACY_POINTS)
    )
    points = []
    for vid, number, created, metrics_json in db.execute(q):
        got = accuracy_of(json.loads(metrics_json))
        if got is not None:
            points.append(
                {
                    "t": _epoch(created),
                    "value": got[0],
                    "set": got[1],
                    "id": vid,
                    "version": f"v{number}",
                }
            )
    points.reverse()
    fq = (
        select(*_FLAG_COLUMNS)
        .where(DriftFlag.configuration_id == config_id)
        .order_by(DriftFlag.id.desc())
        .limit(DRIFT_FLAGS)
    )
    flags = [
        {
            "id": f.id,
            "t": _epoch(f.created_at),
            "version_id": f.version_id,
            "deployed_version_id": f.deployed_version_id,
            "max_translation_mm": f.max_translation_mm,
            "max_rotation_rad": f.max_rotation_rad,
            "acknowledged": f.acknowledged,
            "detail": f.detail,
        }
        for f in reversed(list(db.execute(fq)))
    ]
    name = robot.name if robot else f"robot {cfg.robot_id}"
    return {
        "configuration_id": cfg.id,
        "robot": name,
        "unit": "mm",
        "points": points,
        "flags": flags,
    }


def robot_name(db: Session, config_id: int) -> str:
    """The name of the robot a configuration belongs to (404 if the configuration is unknown)."""
    cfg = get_configuration(db, config_id)
    robot = db.get(RobotRecord, cfg.robot_id)
    return robot.name if robot else f"robot {cfg.robot_id}"


def drift_flags(db: Session, config_id: int, limit: int = 20) -> list[DriftFlag]:
    """The newest ``limit`` drift flags of a configuration (newest first)."""
    return newest(db, DriftFlag, limit, DriftFlag.configuration_id == config_id)
