"""The data behind the console's robot, configuration and measurement-session pages.

Every list is one bounded query of the columns it shows (a page of at most
:data:`ROBOTS_PAGE` robots, :data:`HISTORY_PAGE` configurations, ...): no page reads a
whole table, and the large text columns (a model's ``robot_json``, a session's
``document_json``) are read only for the one record a page is about.

The 3-D view's geometry is computed here with the project's kinematics: the
assembly at the home pose (actuated joints at 0, passive joints from the numerical
forward kinematics :func:`kinematics.fk.forward`, eqs. 4.16-4.25), for the nominal
model and for the calibrated one (the configuration's deployed version, else its
newest), so the page only draws points. Outliers of a session are the calibration
package's MAD rule (:func:`calibration.gauge.flag_outliers`) on per-pose residuals
of :mod:`calibration.metrics`.

Uploads go through the sessions service (:func:`service.sessions.service.csv_to_document`,
:func:`service.sessions.service.create_session`) with the API's parser and schema;
a refusal is turned into :class:`Located` errors carrying the line and column of
the uploaded file they point at.
"""

from __future__ import annotations

import csv
import datetime as dt
import io
import json
import re
import threading
from collections import OrderedDict
from dataclasses import dataclass, field
from json.decoder import scanstring  # type: ignore[attr-defined]
from typing import Any

import numpy as np
from jinja2.utils import htmlsafe_json_dumps
from markupsafe import Markup
from numpy.typing import NDArray
from sqlalchemy import Row, func, select
from sqlalchemy.orm import Session

from calibration import metrics
from calibration.gauge import flag_outliers
from calibration.session import Session as MeasSession
from calibration.simulation import fit_platform
from kinematics import fk
from kinematics.robot import Robot
from kinematics.se3 import Array
from service.auth.service import Principal
from service.common.jsonutil import check_tree
from service.common.schemas import validated
from service.problems import Problem, not_found
from service.robots.models import Configuration, RobotRecord
from service.sessions import service as sessions
from service.sessions.models import MeasurementSession
from service.sessions.schemas import PROVENANCE, UPLOAD, SessionBatch
from service.versions.models import Alias, ModelVersion

ROBOTS_PAGE = 50
HISTORY_PAGE = 20
VERSIONS_PAGE = 20
SESSIONS_PAGE = 20
#: The MAD rule's threshold (robust standard deviations), as the calibration methods'
#: ``outlier_k`` default (calibration/end_effector.py, calibration/integrated.py).
OUTLIER_K = 5.0
#: Residuals below these are never outliers (round-off on ideal data), mm and rad: the
#: end-effector method's ``outlier_min_mm`` / ``outlier_min_rad`` defaults.
OUTLIER_FLOOR_MM = 1e-6
OUTLIER_FLOOR_RAD = 1e-9


def like_pattern(search: str) -> str:
    """A LIKE pattern matching names that contain ``search`` literally (escape ``\\``)."""
    return "%" + search.replace("\\", "\\\\").replace("%", r"\%").replace("_", r"\_") + "%"


# ---------------------------------------------------------------- robots list


@dataclass(frozen=True)
class RobotRow:
    """One robot of the robots list."""

    id: int
    name: str
    description: str
    created_at: dt.datetime
    n_configurations: int
    current: Row[Any] | None  # id, label, n_legs, n_joints, valid_from


def current_config_subquery() -> Any:
    """The robots service's rule for the current configuration (newest valid_from, then
    id: :func:`service.robots.service.current_configuration_id`) as a correlated subquery."""
    return (
        select(Configuration.id)
        .where(Configuration.robot_id == RobotRecord.id)
        .order_by(Configuration.valid_from.desc(), Configuration.id.desc())
        .limit(1)
        .correlate(RobotRecord)
        .scalar_subquery()
    )


def robots_page(db: Session, after: int, search: str) -> tuple[list[RobotRow], int | None]:
    """At most :data:`ROBOTS_PAGE` robots with an id above ``after`` whose name contains
    ``search`` (case-insensitive), and the next page's cursor (None on the last page).

    Two queries whatever the page's length: the robots with their current configuration's
    id and configuration count (correlated subqueries on the indexed ``robot_id``), then
    those configurations' summaries.
    """
    count = (
        select(func.count(Configuration.id))
        .where(Configuration.robot_id == RobotRecord.id)
        .correlate(RobotRecord)
        .scalar_subquery()
    )
    q = select(
        RobotRecord.id,
        RobotRecord.name,
        RobotRecord.description,
        RobotRecord.created_at,
        current_config_subquery().label("cid"),
        count.label("n"),
    ).where(RobotRecord.id > after)
    if search:
        q = q.where(RobotRecord.name.ilike(like_pattern(search), escape="\\"))
    rows = list(db.execute(q.order_by(RobotRecord.id).limit(ROBOTS_PAGE + 1)))
    more = len(rows) > ROBOTS_PAGE
    rows = rows[:ROBOTS_PAGE]
    cids = [r.cid for r in rows if r.cid is not None]
    configs = {c.id: c for c in config_summaries(db, Configuration.id.in_(cids))} if cids else {}
    out = [
        RobotRow(r.id, r.name, r.description, r.created_at, int(r.n or 0), configs.get(r.cid))
        for r in rows
    ]
    return out, (rows[-1].id if more else None)


def config_summaries(db: Session, *where: Any, limit: int | None = None) -> list[Row[Any]]:
    q = select(
        Configuration.id,
        Configuration.robot_id,
        Configuration.label,
        Configuration.source_kind,
        Configuration.n_legs,
        Configuration.n_joints,
        Configuration.valid_from,
        Configuration.created_at,
    ).where(*where)
    if limit is not None:
        q = q.order_by(Configuration.id.desc()).limit(limit)
    return list(db.execute(q))


# ---------------------------------------------------------------- robot page


def robot_page(db: Session, robot_id: int, before: int) -> dict[str, Any]:
    """A robot, its current configuration (with the 3-D view's data) and one page of its
    configuration history, newest first (ids below ``before`` when it is not 0)."""
    r = db.execute(
        select(
            RobotRecord.id,
            RobotRecord.name,
            RobotRecord.description,
            RobotRecord.created_at,
            RobotRecord.updated_at,
            current_config_subquery().label("cid"),
        ).where(RobotRecord.id == robot_id)
    ).first()
    if r is None:
        raise not_found("robot", robot_id)
    where = [Configuration.robot_id == robot_id]
    if before:
        where.append(Configuration.id < before)
    history = config_summaries(db, *where, limit=HISTORY_PAGE + 1)
    more = len(history) > HISTORY_PAGE
    history = history[:HISTORY_PAGE]
    deployed = _deployed_numbers(db, [c.id for c in history])
    current = _configuration_model(db, r.cid, None) if r.cid is not None else None
    return {
        "robot": r,
        "history": history,
        "deployed": deployed,
        "before": before,
        "next_before": history[-1].id if more else None,
        "current": current,
    }


def _deployed_numbers(db: Session, config_ids: list[int]) -> dict[int, Row[Any]]:
    """configuration id -> (id, number) of its deployed version, for ``config_ids``."""
    if not config_ids:
        return {}
    rows = db.execute(
        select(Alias.configuration_id, ModelVersion.id, ModelVersion.number)
        .join(ModelVersion, ModelVersion.id == Alias.version_id)
        .where(Alias.configuration_id.in_(config_ids), Alias.name == "deployed")
    )
    return {row.configuration_id: row for row in rows}


# ---------------------------------------------------------------- configuration page


@dataclass(frozen=True)
class ShownVersion:
    """The model version whose calibrated frames the 3-D view shows."""

    id: int
    number: int
    method: str
    why: str  # "deployed", "newest" or "chosen"


def _shown_version(
    db: Session, config_id: int, version_id: int | None
) -> tuple[ShownVersion, str, str] | None:
    """(version, its robot_json, content_hash): ``version_id`` (404 unless it belongs to
    the configuration), else the deployed version, else the newest; None if there is none."""
    cols = (
        ModelVersion.id,
        ModelVersion.number,
        ModelVersion.method,
        ModelVersion.robot_json,
        ModelVersion.content_hash,
    )
    why = "chosen"
    if version_id is not None:
        row = db.execute(
            select(*cols).where(
                ModelVersion.id == version_id, ModelVersion.configuration_id == config_id
            )
        ).first()
        if row is None:
            raise not_found(f"version of configuration {config_id}", version_id)
    else:
        why = "deployed"
        row = db.execute(
            select(*cols)
            .join(Alias, Alias.version_id == ModelVersion.id)
            .where(Alias.configuration_id == config_id, Alias.name == "deployed")
        ).first()
        if row is None:
            why = "newest"
            row = db.execute(
                select(*cols)
                .where(ModelVersion.configuration_id == config_id)
                .order_by(ModelVersion.id.desc())
                .limit(1)
            ).first()
    if row is None:
        return None
    return ShownVersion(row.id, row.number, row.method, why), row.robot_json, row.content_hash


def _configuration_model(db: Session, config_id: int, version_id: int | None) -> dict[str, Any]:
    """One configuration's row, modules and 3-D geometry (nominal and calibrated)."""
    cfg = db.get(Configuration, config_id)
    if cfg is None:
        raise not_found("configuration", config_id)
    shown = _shown_version(db, config_id, version_id)
    calibrated = (shown[1], shown[2]) if shown else None
    geo = geometry_of(cfg.robot_json, cfg.content_hash, calibrated)
    return {
        "config": cfg,
        "version": shown[0] if shown else None,
        "geometry": geo,
        "modules": modules(cfg.source_kind, json.loads(cfg.source_json), geo["nominal"]),
    }


def configuration_page(
    db: Session, config_id: int, version_id: int | None, sessions_after: int, versions_before: int
) -> dict[str, Any]:
    """A configuration: its model (3-D view, modules), one page each of its versions
    (newest first, ids below ``versions_before``) and its sessions (ids above
    ``sessions_after``)."""
    model = _configuration_model(db, config_id, version_id)
    cfg: Configuration = model["config"]
    robot_name = db.scalar(select(RobotRecord.name).where(RobotRecord.id == cfg.robot_id))
    vwhere = [ModelVersion.configuration_id == config_id]
    if versions_before:
        vwhere.append(ModelVersion.id < versions_before)
    versions = list(
        db.execute(
            select(
                ModelVersion.id,
                ModelVersion.number,
                ModelVersion.method,
                ModelVersion.created_at,
                ModelVersion.job_id,
            )
            .where(*vwhere)
            .order_by(ModelVersion.id.desc())
            .limit(VERSIONS_PAGE + 1)
        )
    )
    aliases: dict[int, list[str]] = {}
    for name, vid in db.execute(
        select(Alias.name, Alias.version_id).where(Alias.configuration_id == config_id)
    ):
        aliases.setdefault(vid, []).append(name)
    sess = session_summaries(db, config_id, sessions_after)
    return {
        **model,
        "robot_name": robot_name,
        "versions": versions[:VERSIONS_PAGE],
        "next_versions_before": versions[VERSIONS_PAGE - 1].id
        if len(versions) > VERSIONS_PAGE
        else None,
        "versions_before": versions_before,
        "aliases": aliases,
        "sessions": sess[:SESSIONS_PAGE],
        "sessions_after": sessions_after,
        "next_sessions_after": sess[SESSIONS_PAGE - 1].id if len(sess) > SESSIONS_PAGE else None,
    }


def session_summaries(db: Session, config_id: int, after: int) -> list[Row[Any]]:
    """Up to :data:`SESSIONS_PAGE` + 1 sessions of a configuration (id above ``after``),
    without their documents."""
    return list(
        db.execute(
            select(
                MeasurementSession.id,
                MeasurementSession.kind,
                MeasurementSession.n_poses,
                MeasurementSession.device,
                MeasurementSession.operator,
                MeasurementSession.measured_at,
                MeasurementSession.created_at,
            )
            .where(MeasurementSession.configuration_id == config_id, MeasurementSession.id > after)
            .order_by(MeasurementSession.id)
            .limit(SESSIONS_PAGE + 1)
        )
    )


# ---------------------------------------------------------------- geometry


def home_pose(robot: Robot, q_passive0: Array | None = None) -> tuple[Array, bool]:
    """The joints of the home pose: actuated joints at 0, passive ones from the forward
    kinematics (:func:`kinematics.fk.forward`) started at ``q_passive0`` (default 0).

    Returns
    -------
    q : array, shape (n_joints,)
        rad / mm; all zeros when the forward kinematics does not converge.
    closed : bool
        Whether the legs close on the platform at this pose.
    """
    n_act = int(robot.actuated_mask.sum())
    try:
        res = fk.forward(robot, np.zeros((1, n_act)), q_passive0)
    except ValueError:
        return np.zeros(robot.n_joints), False
    q = np.asarray(res.q, dtype=float).reshape(-1, robot.n_joints)[0]
    if not np.all(np.isfinite(q)) or str(np.ravel(res.status)[0]) != "converged":
        return np.zeros(robot.n_joints), False
    return q, True


def assembly_points(robot: Robot, q: Array) -> dict[str, Any]:
    """The assembly at joints ``q`` (n_joints,) in the base frame B, mm.

    Per leg: each joint's point on its axis (the axis point nearest the dyad frame's
    origin, ``w x v`` for a revolute twist (v, w), eq. 4.3; the frame's origin for a
    prismatic one), the axis direction, and the leg end p_i (eq. 4.8). The platform
    pose T_{B,A} is the rigid fit of the platform points p''_i onto the leg ends
    (eqs. 4.22-4.25, :func:`calibration.simulation.fit_platform`); the platform points
    and the tool origin (T_{B,A} T_{A,E}) are given in B.
    """
    legs = []
    for i, leg in enumerate(robot.legs):
        frames = robot.leg_chain(i, q[robot.leg_slice(i)])  # (n_i, 4, 4)
        joints = []
        for d, T in zip(leg.dyads, frames, strict=True):
            v, w = d.twist[:3], d.twist[3:]
            local = np.cross(w, v) if d.revolute else np.zeros(3)
            axis = T[:3, :3] @ (w if d.revolute else v)
            joints.append(
                {
                    "p": (T[:3, :3] @ local + T[:3, 3]).tolist(),
                    "axis": (axis / (np.linalg.norm(axis) or 1.0)).tolist(),
                    "actuated": bool(d.actuated),
                    "revolute": bool(d.revolute),
                }
            )
        end = frames[-1][:3, :3] @ leg.leg_end + frames[-1][:3, 3]
        legs.append({"name": leg.name or f"leg{i + 1}", "joints": joints, "end": end.tolist()})
    ends = np.array([leg["end"] for leg in legs])
    T = fit_platform(robot, ends[None])[0]
    platform = (robot.platform_points @ T[:3, :3].T + T[:3, 3]).tolist()
    tool = (T @ robot.T_platform_tool)[:3, 3].tolist()
    return {"legs": legs, "platform": platform, "tool": tool}


def _largest_difference(a: dict[str, Any], b: dict[str, Any]) -> dict[str, Any]:
    """Where the calibrated assembly ``b`` is farthest from the nominal ``a`` (mm)."""
    best: dict[str, Any] = {"mm": 0.0, "where": ""}
    for la, lb in zip(a["legs"], b["legs"], strict=True):
        pairs = [
            (f"joint {k + 1}", ja["p"], jb["p"])
            for k, (ja, jb) in enumerate(zip(la["joints"], lb["joints"], strict=True))
        ]
        pairs.append(("leg end", la["end"], lb["end"]))
        for what, pa, pb in pairs:
            d = float(np.linalg.norm(np.subtract(pb, pa)))
            if d > best["mm"]:
                best = {"mm": d, "where": f"{la['name']} {what}"}
    for k, (pa, pb) in enumerate(zip(a["platform"], b["platform"], strict=True)):
        d = float(np.linalg.norm(np.subtract(pb, pa)))
        if d > best["mm"]:
            best = {"mm": d, "where": f"platform point {k + 1}"}
    return best


def suggested_factor(nominal: dict[str, Any], difference_mm: float) -> float:
    """A round exaggeration (1, 10, 100, ...) that makes the largest difference about
    5 % of the assembly's size, at most 10^6; 1 when the models agree."""
    pts = [p["p"] for leg in nominal["legs"] for p in leg["joints"]] + nominal["platform"]
    size = float(np.ptp(np.asarray(pts, dtype=float), axis=0).max())
    if difference_mm <= 0 or size <= 0:
        return 1.0
    return float(10 ** min(6, max(0, round(np.log10(0.05 * size / difference_mm)))))


class Lru:
    """A small thread-safe least-recently-used cache of page data (immutable contents)."""

    def __init__(self, size: int) -> None:
        self.size = size
        self._items: OrderedDict[Any, Any] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, key: Any) -> Any:
        with self._lock:
            hit = self._items.get(key)
            if hit is not None:
                self._items.move_to_end(key)
            return hit

    def put(self, key: Any, value: Any) -> Any:
        with self._lock:
            self._items[key] = value
            while len(self._items) > self.size:
                self._items.popitem(last=False)
        return value


_GEOMETRY = Lru(256)


def geometry_of(
    nominal_json: str, nominal_hash: str, calibrated: tuple[str, str] | None
) -> dict[str, Any]:
    """The 3-D view's data: the nominal assembly and, if a version is given as
    ``(robot_json, content_hash)``, the calibrated one at the same actuated values.

    Cached by the two content hashes (models are immutable once referenced; a
    replaced configuration gets a new hash), so a page view reads it in microseconds.
    """
    key = (nominal_hash, calibrated[1] if calibrated else "")
    hit: dict[str, Any] | None = _GEOMETRY.get(key)
    if hit is not None:
        return hit
    nominal = Robot.from_dict(json.loads(nominal_json))
    q, closed = home_pose(nominal)
    geo: dict[str, Any] = {"nominal": assembly_points(nominal, q), "closed": closed}
    robot = Robot.from_dict(json.loads(calibrated[0])) if calibrated is not None else None
    if robot is not None and robot.leg_sizes != nominal.leg_sizes:
        geo["mismatch"] = True  # not the configuration's structure: nothing to compare
    elif robot is not None:
        qc, closed_c = home_pose(robot, q[nominal.passive_mask]) if closed else (q, False)
        geo["calibrated"] = assembly_points(robot, qc if closed_c else q)
        geo["difference"] = _largest_difference(geo["nominal"], geo["calibrated"])
        geo["factor"] = suggested_factor(geo["nominal"], geo["difference"]["mm"])
    _GEOMETRY.put(key, geo)
    return geo


# ---------------------------------------------------------------- modules


def _part_text(part: dict[str, Any]) -> str:
    bits = [str(part.get("type", "?"))]
    for key in ("axis", "along"):
        if key in part:
            bits.append(f"{key} {part[key]}")
    if "length" in part:
        bits.append(f"{part['length']} mm")
    if "rotations" in part:
        bits.append(" ".join(f"{ax}{deg:+g}°" for ax, deg in part["rotations"]))
    return ", ".join(bits)


def modules(source_kind: str, source: Any, nominal: dict[str, Any]) -> list[dict[str, Any]]:
    """Per leg, its parts from the base to the spherical joint.

    A module assembly lists its modules as posted (type, axis, link length, connector
    turns); a dyad model lists its joints (actuated or passive encoder, revolute or
    prismatic, limits). ``nominal`` is :func:`assembly_points` of the model.
    """
    out: list[dict[str, Any]] = []
    if source_kind == "module-assembly" and isinstance(source, dict):
        for leg in source.get("legs", []):
            mount = leg.get("mount", {})
            where = (
                f"socket at {mount.get('azimuth_deg', '?')}°, radius {mount.get('radius', '?')} mm"
                if isinstance(mount, dict) and "azimuth_deg" in mount
                else "base socket"
            )
            parts = [_part_text(p) for p in leg.get("parts", []) if isinstance(p, dict)]
            out.append({"name": str(leg.get("name", "")), "mount": where, "parts": parts})
        return out
    doc = source.get("robot", source) if isinstance(source, dict) else {}
    for k, leg in enumerate(doc.get("legs", [])):
        parts = []
        for j, d in enumerate(leg.get("dyads", [])):
            joint = nominal["legs"][k]["joints"][j]
            text = ("actuated " if d.get("actuated") else "passive (encoder) ") + (
                "revolute" if joint["revolute"] else "prismatic"
            )
            lim = d.get("limits")
            if lim:
                unit = "rad" if joint["revolute"] else "mm"
                text += f", limits {lim[0]:g} … {lim[1]:g} {unit}"
            parts.append(text)
        parts.append("spherical joint (leg end)")
        out.append({"name": str(leg.get("name", f"leg{k + 1}")), "mount": "", "parts": parts})
    return out


# ---------------------------------------------------------------- session page


def _residuals(
    robot: Robot, sess: MeasSession, ends: Array
) -> tuple[dict[str, Array], NDArray[np.bool_]]:
    """Per-pose residuals ({name: (P,)}) and the outlier mask (P,) of the MAD rule.

    ``ends``: the model's leg ends at the session's readings, (P, N, 3) mm.
    Self-calibration: the RMS over the loops of the leg-end distance errors
    ``|p_{i+1} - p_i| - a_i`` (eq. 5.34's terms, as
    :func:`calibration.metrics.leg_end_distance_errors`, from ``ends`` computed once for
    the platform plot too), mm. End-effector: the tool position (eq. 5.62, mm) and
    orientation (rad) deviations (:func:`calibration.metrics.tool_deviations`); a pose
    is an outlier on either, as in the end-effector method.
    """
    if sess.kind == "end-effector" and sess.T_world_tool is not None:
        dev = metrics.tool_deviations(robot, sess)
        pos, rot = dev["position_mm"], dev["orientation_rad"]
        mask = flag_outliers(pos, OUTLIER_K, OUTLIER_FLOOR_MM) | flag_outliers(
            rot, OUTLIER_K, OUTLIER_FLOOR_RAD
        )
        return {"tool position (mm)": pos, "tool orientation (rad)": rot}, mask
    e = np.linalg.norm(np.roll(ends, -1, axis=1) - ends, axis=-1) - robot.distances
    rms = np.sqrt(np.mean(e * e, axis=1))
    return {"leg-end distance error, RMS (mm)": rms}, flag_outliers(
        rms, OUTLIER_K, OUTLIER_FLOOR_MM
    )


def _coverage(robot: Robot, q: Array) -> list[dict[str, Any]]:
    """Per joint: label, unit, min, max and the share of its limits the poses span."""
    out = []
    k = 0
    for i, leg in enumerate(robot.legs):
        for j, d in enumerate(leg.dyads):
            lo, hi = float(q[:, k].min()), float(q[:, k].max())
            share = None
            if d.limits is not None and d.limits[1] > d.limits[0]:
                share = (hi - lo) / (d.limits[1] - d.limits[0])
            out.append(
                {
                    "label": f"q{i + 1}_{j + 1}",
                    "unit": "rad" if d.revolute else "mm",
                    "actuated": d.actuated,
                    "min": lo,
                    "max": hi,
                    "limits": d.limits,
                    "share": share,
                }
            )
            k += 1
    return out


def _analysis(nominal: Robot, model: Robot, model_name: str, doc: dict[str, Any]) -> dict[str, Any]:
    """What the session page shows of a session document: coverage, the plots' data (as
    HTML-safe JSON), the outliers under ``model``."""
    sess = MeasSession.from_dict(doc, nominal)
    ends = model.leg_end_positions(sess.q)
    residuals, mask = _residuals(model, sess, ends)
    if sess.T_base_platform is not None:  # known platform poses (metrics.platform_poses)
        positions = np.asarray(sess.T_base_platform, dtype=float)[:, :3, 3]
    else:
        positions = fit_platform(model, ends)[:, :3, 3]
    coverage = _coverage(nominal, sess.q)
    plot = {
        "joints": {
            "labels": [c["label"] for c in coverage],
            "units": [c["unit"] for c in coverage],
            "values": np.round(sess.q.T, 6).tolist(),
        },
        "platform": {"labels": ["x", "y", "z"], "values": np.round(positions.T, 4).tolist()},
        "residuals": {
            "labels": list(residuals),
            "values": [np.round(v, 9).tolist() for v in residuals.values()],
        },
        "outliers": np.flatnonzero(mask).tolist(),
        "model": model_name,
    }
    outliers = [
        {"pose": int(p) + 1, **{k: float(v[p]) for k, v in residuals.items()}}
        for p in np.flatnonzero(mask)
    ]
    return {
        "coverage": coverage,
        "plot_json": Markup(htmlsafe_json_dumps(plot)),
        "outliers": outliers,
        "model_name": model_name,
        "residual_names": list(residuals),
    }


_ANALYSES = Lru(64)


def session_page(db: Session, session_id: int) -> dict[str, Any]:
    """A session: provenance, per-joint coverage, the plots' data (joint readings,
    platform positions, per-pose residuals) and its outliers.

    The analysis is cached by the contents (session, configuration and reference model
    hashes: sessions are immutable), so a repeated view reads neither the session's
    document nor the models.
    """
    row = db.execute(
        select(
            MeasurementSession.id,
            MeasurementSession.configuration_id,
            MeasurementSession.kind,
            MeasurementSession.n_poses,
            MeasurementSession.device,
            MeasurementSession.operator,
            MeasurementSession.measured_at,
            MeasurementSession.notes,
            MeasurementSession.content_hash,
            MeasurementSession.created_at,
        ).where(MeasurementSession.id == session_id)
    ).first()
    if row is None:
        raise not_found("session", session_id)
    cfg = db.execute(
        select(
            Configuration.id,
            Configuration.robot_id,
            Configuration.label,
            Configuration.content_hash,
        ).where(Configuration.id == row.configuration_id)
    ).one()
    robot_name = db.scalar(select(RobotRecord.name).where(RobotRecord.id == cfg.robot_id))
    shown = _shown_version(db, cfg.id, None)
    key = (row.content_hash, cfg.content_hash, shown[2] if shown else "")
    analysis = _ANALYSES.get(key)
    if analysis is None:
        nominal_json = db.scalar(select(Configuration.robot_json).where(Configuration.id == cfg.id))
        doc = db.scalar(
            select(MeasurementSession.document_json).where(MeasurementSession.id == row.id)
        )
        nominal = Robot.from_dict(json.loads(str(nominal_json)))
        if shown is None:
            model, name = nominal, "the nominal model"
        else:
            v = shown[0]
            model = Robot.from_dict(json.loads(shown[1]))
            name = f"model version v{v.number} ({v.why}, {v.method})"
        analysis = _ANALYSES.put(key, _analysis(nominal, model, name, json.loads(str(doc))))
    return {"s": row, "config": cfg, "robot_name": robot_name, **analysis}


# ---------------------------------------------------------------- upload


@dataclass(frozen=True)
class Located:
    """An upload error and where it is in the file: 1-based line and column (None when
    it concerns the whole file or a form field), the column's name for CSV, the line's
    text."""

    field: str
    reason: str
    line: int | None = None
    column: int | None = None
    column_name: str | None = None
    excerpt: str | None = None
    caret: int | None = None  # where the column is in ``excerpt`` (0-based), JSON only


@dataclass
class UploadRefused(Exception):
    """An upload the sessions service refused: HTTP status and the located errors."""

    status: int
    title: str
    errors: list[Located] = field(default_factory=list)


KEY_RE = re.compile(r"([^.\[\]]+)|\[(\d+)\]")
CSV_FIELD_RE = re.compile(r"^csv line (\d+)(?:, column (.+))?$")
CELLS_RE = re.compile(r"^(\d+) cells, the header has (\d+)$")


def _keys(path: str) -> list[str | int]:
    return [int(m[2]) if m[2] is not None else m[1] for m in KEY_RE.finditer(path)]


_DECODER = json.JSONDecoder()
_WS = re.compile(r"[ \t\n\r]*")


def json_offset(text: str, keys: list[str | int]) -> int:
    """The offset in JSON ``text`` of the value at ``keys`` (object keys and array
    indices), or of the deepest enclosing value found; the text is valid JSON.

    Written by hand: Python's json module keeps no positions and no well-kept library
    in the environment maps a path to a position. Sibling values are skipped with the
    standard decoder (``raw_decode``), so the cost is one pass over the text.
    """
    ws = _WS.match
    i = ws(text, 0).end()  # type: ignore[union-attr]
    try:
        for key in keys:
            start = i
            if isinstance(key, int):
                if text[i] != "[":
                    return start
                i = ws(text, i + 1).end()  # type: ignore[union-attr]
                for _ in range(key):
                    _, i = _DECODER.raw_decode(text, i)
                    i = ws(text, i).end()  # type: ignore[union-attr]
                    if text[i] != ",":
                        return start
                    i = ws(text, i + 1).end()  # type: ignore[union-attr]
                if text[i] == "]":
                    return start
                continue
            if text[i] != "{":
                return start
            i = ws(text, i + 1).end()  # type: ignore[union-attr]
            while text[i] == '"':
                name, i = scanstring(text, i + 1)
                i = ws(text, ws(text, i).end() + 1).end()  # type: ignore[union-attr]
                if name == key:
                    break
                _, i = _DECODER.raw_decode(text, i)
                i = ws(text, i).end()  # type: ignore[union-attr]
                if text[i] == ",":
                    i = ws(text, i + 1).end()  # type: ignore[union-attr]
            else:
                return start
    except (IndexError, ValueError):
        return 0
    return i


def line_column(text: str, offset: int) -> tuple[int, int]:
    """1-based (line, column) of ``offset`` in ``text`` (columns count characters)."""
    line = text.count("\n", 0, offset) + 1
    return line, offset - (text.rfind("\n", 0, offset) + 1) + 1


EXCERPT = 80  # characters of a JSON line shown on each side of the error's column


def _excerpt(text: str, line: int, column: int) -> tuple[str, int]:
    """The part of ``line`` around ``column`` (a long line of compact JSON is cut to a
    window) and the column's place in it."""
    lines = text.splitlines()
    if not 0 < line <= len(lines):
        return "", 0
    start = max(0, column - 1 - EXCERPT)
    return lines[line - 1][start : column - 1 + EXCERPT], column - 1 - start


def locate_json(text: str, doc: Any, err: dict[str, str], drop: tuple[str, ...] = ()) -> Located:
    """Where error ``err`` (``field``: a path such as ``body.robot.legs[0].T0``) is in the
    JSON ``text`` of ``doc``: its line, column and the text around them. A leading key in
    ``drop`` that the document does not have is the request's wrapping (``body``, the
    service's name for a bare document), not a key of the file."""
    keys = _keys(err["field"])
    while keys and keys[0] in drop and not (isinstance(doc, dict) and keys[0] in doc):
        keys = keys[1:]
    if not keys:
        return Located(err["field"], err["reason"])
    line, col = line_column(text, json_offset(text, keys))
    return _with_excerpt(Located(err["field"], err["reason"], line, col), text)


def _json_located(text: str, doc: Any, err: dict[str, str]) -> Located:
    return locate_json(text, doc, err, drop=("body", "session"))


def _csv_located(text: str, err: dict[str, str]) -> Located:
    """Where a CSV upload's error is: ``csv line N, column NAME`` (the parser's),
    ``csv.header`` (line 1) or a path into the converted document
    (``csv.joint_values[p][leg][dyad]``, ``csv.T_world_tool[p][r][c]``)."""
    f, reason = err["field"], err["reason"]
    rows = list(csv.reader(io.StringIO(text)))
    header = [h.strip() for h in rows[0]] if rows else []
    line, name = None, None
    if m := CSV_FIELD_RE.match(f):
        line, name = int(m[1]), m[2]
    elif f in ("csv", "csv.header"):
        line = 1
    elif f.startswith("csv."):
        keys = _keys(f[4:])
        data = [n for n, cells in enumerate(rows[1:], start=2) if any(c.strip() for c in cells)]
        if len(keys) >= 2 and isinstance(keys[1], int) and keys[1] < len(data):
            line = data[keys[1]]
            ix = [k for k in keys[2:] if isinstance(k, int)]
            if keys[0] == "joint_values" and len(ix) == 2:
                name = f"q{ix[0] + 1}_{ix[1] + 1}"
            elif keys[0] in ("T_world_tool", "T_base_platform"):
                r, c = [*ix, 0, 0][:2]
                name = f"{keys[0]}_{min(r, 2)}{c}"
    col = header.index(name) + 1 if name in header else None
    if (cells := CELLS_RE.match(reason)) and line:  # the first cell without a column, or missing
        col = min(int(cells[1]), int(cells[2])) + 1
    excerpt = rows[line - 1] if line and line <= len(rows) else None
    return Located(f, reason, line, col, name, ",".join(excerpt)[:200] if excerpt else None)


def _refused(p: Problem, locate: Any) -> UploadRefused:
    errs = p.errors or [{"field": "file", "reason": p.detail}]
    return UploadRefused(p.status, p.title, [locate(e) for e in errs])


@dataclass(frozen=True)
class UploadForm:
    """What the console's upload form sends besides the file."""

    filename: str
    kind: str
    provenance: dict[str, str]


def _provenance(form: UploadForm) -> dict[str, Any]:
    """The form's provenance, checked as the API checks a CSV upload's (the errors name
    the form field, not a place in the file)."""
    given = {k: v for k, v in form.provenance.items() if v}
    try:
        return sessions.provenance(validated(PROVENANCE, given, "provenance"))
    except Problem as p:
        raise _refused(p, lambda e: Located(e["field"], e["reason"])) from None


def decode(raw: bytes) -> str:
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        text = raw[: exc.start].decode("utf-8", "replace")
        line, col = line_column(text, len(text))
        loc = Located("file", "not UTF-8 text", line, col)
        raise UploadRefused(400, "Bad request", [loc]) from None


def is_csv(form: UploadForm, text: str) -> bool:
    """CSV by the file's extension, else by its first character (JSON starts with ``{``)."""
    name = form.filename.lower()
    if name.endswith(".csv"):
        return True
    if name.endswith(".json"):
        return False
    return not text.lstrip().startswith(("{", "["))


def upload(
    db: Session,
    cfg: Configuration,
    raw: bytes,
    form: UploadForm,
    who: Principal,
    max_poses: int,
) -> list[int]:
    """Store the uploaded sessions as ``POST /configurations/{id}/sessions`` does (the
    same parsers, schema and validation); their ids, or :class:`UploadRefused`."""
    text = decode(raw)
    prov = _provenance(form)
    if is_csv(form, text):
        if form.kind not in sessions.KINDS:
            reason = f"a CSV file needs its kind: one of {', '.join(sessions.KINDS)}"
            raise UploadRefused(422, "Invalid input", [Located("kind", reason)])
        try:
            robot = Robot.from_dict(json.loads(cfg.robot_json))
            doc = sessions.csv_to_document(text, robot.leg_sizes, form.kind, robot.name)
            row = sessions.create_session(db, cfg, doc, prov, who, max_poses, prefix="csv")
        except Problem as p:
            raise _refused(p, lambda e: _csv_located(text, e)) from None
        return [row.id]
    try:
        body = json.loads(text)
    except json.JSONDecodeError as exc:
        loc = Located("file", f"not valid JSON: {exc.msg}", exc.lineno, exc.colno)
        raise UploadRefused(400, "Bad request", [_with_excerpt(loc, text)]) from None
    except RecursionError:
        raise UploadRefused(400, "Bad request", [Located("file", "JSON nested too deep")]) from None
    try:
        return _store_json(db, cfg, body, form, prov, who, max_poses)
    except Problem as p:
        raise _refused(p, lambda e: _json_located(text, body, e)) from None


def _with_excerpt(loc: Located, text: str) -> Located:
    """``loc`` with the JSON text around its line and column."""
    excerpt, caret = _excerpt(text, loc.line or 0, loc.column or 1)
    return Located(loc.field, loc.reason, loc.line, loc.column, None, excerpt, caret)


def _store_json(
    db: Session,
    cfg: Configuration,
    body: Any,
    form: UploadForm,
    form_prov: dict[str, Any],
    who: Principal,
    max_poses: int,
) -> list[int]:
    """The JSON upload's sessions stored (``form_prov``: the form's provenance, for a
    bare document)."""
    check_tree(body)
    upload_ = validated(UPLOAD, body)
    items = list(upload_.sessions) if isinstance(upload_, SessionBatch) else [upload_]
    ids = []
    for k, item in enumerate(items):
        prefix = f"sessions[{k}]" if isinstance(upload_, SessionBatch) else ""
        doc, prov, at = sessions.session_input(item, prefix=prefix)
        if form.kind and doc.get("kind") != form.kind:
            reason = f"the form says {form.kind}, the document {doc.get('kind')!r}"
            raise UploadRefused(422, "Invalid input", [Located("kind", reason)])
        if not prov and not isinstance(upload_, SessionBatch):
            prov = form_prov
        row = sessions.create_session(db, cfg, doc, prov, who, max_poses, prefix=at or "session")
        ids.append(row.id)
    return ids
