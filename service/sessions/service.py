"""Measurement sessions: upload (parcal.session/1 or CSV), provenance, read-only afterwards.

A session is validated against its configuration's dyad model (joint counts,
shapes, SE(3) poses, finiteness, the robot it names) before anything is
stored; it cannot be changed or deleted afterwards.

CSV layout (one row per pose, a header row first): joint columns ``q<leg>_<dyad>``
(1-based, every joint of the configuration, in any order), and for
end-effector sessions ``T_world_tool_<r><c>`` for rows r = 0..2 and columns
c = 0..3 (the last row is [0, 0, 0, 1]); optional ``T_base_platform_<r><c>``.
"""

from __future__ import annotations

import csv
import datetime as dt
import io
import json
import math
from typing import Any

from sqlalchemy.orm import Session

from calibration.session import SESSION_FORMAT
from calibration.session import Session as MeasSession
from kinematics.robot import Robot
from service.auth.service import Principal
from service.common.http import get_or_404, keyset_page
from service.common.jsonutil import canonical_hash, dumps
from service.problems import Problem, invalid
from service.robots.models import Configuration, RobotRecord
from service.robots.service import configuration_robot
from service.robots.validation import validate_session
from service.sessions.models import MeasurementSession
from service.sessions.schemas import BareSession, Provenance, WrappedSession

KINDS = ("self-calibration", "end-effector")


def provenance(given: Provenance | None, field: str = "provenance") -> dict[str, Any]:
    """The provenance to store (left-out and null fields dropped; ``measured_at`` a time).

    ``field`` names the provenance in the request (``sessions[2].provenance``).
    """
    if given is None:
        return {}
    out = given.model_dump(exclude_none=True)
    if "measured_at" in out:
        try:
            t = dt.datetime.fromisoformat(out["measured_at"].replace("Z", "+00:00"))
        except ValueError:
            raise invalid(f"{field}.measured_at", "not an ISO 8601 time") from None
        out["measured_at"] = t if t.tzinfo else t.replace(tzinfo=dt.UTC)
    return out


def session_input(
    item: WrappedSession | BareSession, prefix: str = ""
) -> tuple[dict[str, Any], dict[str, Any], str]:
    """(session document, provenance, where the document sits) of one uploaded session.

    ``prefix`` names where the item sits in the request (``sessions[2]`` in a bulk upload).
    """
    if isinstance(item, BareSession):
        return item.model_dump(), {}, prefix
    at = f"{prefix}.session" if prefix else "session"
    prov_field = f"{prefix}.provenance" if prefix else "provenance"
    return item.session, provenance(item.provenance, prov_field), at


def create_session(
    db: Session,
    config: Configuration,
    doc: Any,
    provenance: dict[str, Any],
    who: Principal,
    max_poses: int,
    prefix: str = "session",
) -> MeasurementSession:
    robot = configuration_robot(config)
    robot_row = db.get(RobotRecord, config.robot_id)
    assert robot_row is not None
    if isinstance(doc, dict):
        jv = doc.get("joint_values")
        if isinstance(jv, list) and len(jv) > max_poses:
            raise invalid(
                f"{prefix}.joint_values", f"{len(jv)} poses; at most {max_poses} per session"
            )
        named = doc.get("robot")
        if named not in (None, "", robot.name, robot_row.name):
            raise invalid(
                f"{prefix}.robot",
                f"the session was taken on robot {named!r}, but configuration {config.id} "
                f"belongs to {robot_row.name!r} (model {robot.name!r})",
                title="Invalid session",
            )
        if named == robot_row.name and robot.name and named != robot.name:
            doc = {**doc, "robot": robot.name}  # the robot's name in the registry is fine too
    sess = validate_session(doc, robot, prefix=prefix)
    norm = sess.to_dict(robot)
    norm["robot"] = robot.name
    row = MeasurementSession(
        configuration_id=config.id,
        kind=sess.kind,
        device=provenance.get("device", ""),
        operator=provenance.get("operator", ""),
        measured_at=provenance.get("measured_at"),
        notes=provenance.get("notes", ""),
        n_poses=sess.n_poses,
        document_json=dumps(norm),
        content_hash=canonical_hash(norm),
        created_by_id=who.token_id,
    )
    db.add(row)
    db.flush()
    return row


def csv_to_document(
    text: str, n_leg_dyads: tuple[int, ...], kind: str, robot: str
) -> dict[str, Any]:
    """A ``parcal.session/1`` document from CSV text (see the module docstring)."""
    if kind not in KINDS:
        raise invalid("query.kind", f"must be one of {', '.join(KINDS)}")
    reader = csv.reader(io.StringIO(text))
    try:
        header = [h.strip() for h in next(reader)]
    except StopIteration:
        raise invalid("csv", "empty: a header row is needed") from None
    if len(set(header)) != len(header):
        raise invalid("csv.header", "duplicate column names")
    col = {h: i for i, h in enumerate(header)}
    q_cols = [[f"q{i + 1}_{j + 1}" for j in range(n)] for i, n in enumerate(n_leg_dyads)]
    missing = [c for leg in q_cols for c in leg if c not in col]
    if missing:
        raise invalid("csv.header", f"missing joint columns {', '.join(missing[:6])}")
    mats = {
        name: [[f"{name}_{r}{c}" for c in range(4)] for r in range(3)]
        for name in ("T_world_tool", "T_base_platform")
    }
    present = {name: all(c in col for row in cols for c in row) for name, cols in mats.items()}
    known = {c for leg in q_cols for c in leg} | {
        c for cols in mats.values() for row in cols for c in row
    }
    unknown = [h for h in header if h not in known]
    if unknown:
        raise invalid("csv.header", f"unknown columns {', '.join(unknown[:6])}")

    def num(cells: list[str], name: str, line: int) -> float:
        raw = cells[col[name]].strip()
        try:
            x = float(raw)
        except ValueError:
            raise invalid(f"csv line {line}, column {name}", f"not a number: {raw!r}") from None
        if not math.isfinite(x):
            raise invalid(f"csv line {line}, column {name}", "must be finite")
        return x

    jv: list[Any] = []
    mat_rows: dict[str, list[Any]] = {k: [] for k in mats if present[k]}
    for line, cells in enumerate(reader, start=2):
        if not cells or all(not c.strip() for c in cells):
            continue
        if len(cells) != len(header):
            raise invalid(f"csv line {line}", f"{len(cells)} cells, the header has {len(header)}")
        jv.append([[num(cells, c, line) for c in leg] for leg in q_cols])
        for name in mat_rows:
            M = [[num(cells, c, line) for c in row] for row in mats[name]]
            mat_rows[name].append([*M, [0.0, 0.0, 0.0, 1.0]])
    if not jv:
        raise invalid("csv", "no data rows")
    doc: dict[str, Any] = {
        "format": SESSION_FORMAT,
        "kind": kind,
        "robot": robot,
        "units": {"length": "mm", "angle": "rad"},
        "joint_values": jv,
    }
    doc.update(mat_rows)
    return doc


def get_session(db: Session, session_id: int) -> MeasurementSession:
    return get_or_404(db, MeasurementSession, session_id, "session")


def list_sessions(
    db: Session, config_id: int | None, after: int, limit: int
) -> list[MeasurementSession]:
    where = [] if config_id is None else [MeasurementSession.configuration_id == config_id]
    return keyset_page(db, MeasurementSession, after, limit, *where)


def immutable() -> Problem:
    return Problem(
        409,
        "Conflict",
        "measurement sessions are immutable once stored; upload a new one",
        slug="immutable",
    )


def session_view(row: MeasurementSession, robot_id: int | None = None) -> dict[str, Any]:
    return {
        "id": row.id,
        "configuration_id": row.configuration_id,
        "robot_id": robot_id,
        "kind": row.kind,
        "n_poses": row.n_poses,
        "provenance": {
            "device": row.device,
            "operator": row.operator,
            "measured_at": row.measured_at.isoformat() if row.measured_at else None,
            "notes": row.notes,
        },
        "content_hash": row.content_hash,
        "created_at": row.created_at.isoformat(),
    }


def session_document(row: MeasurementSession) -> dict[str, Any]:
    doc: dict[str, Any] = json.loads(row.document_json)
    return doc


def load_sessions(db: Session, ids: list[int], robot: Robot) -> list[MeasSession]:
    """The stored sessions ``ids`` as :class:`calibration.session.Session` objects on ``robot``
    (in the order given); a LookupError names a session that no longer exists."""
    out = []
    for sid in ids:
        row = db.get(MeasurementSession, sid)
        if row is None:
            raise LookupError(f"session {sid} vanished")
        out.append(MeasSession.from_dict(json.loads(row.document_json), robot))
    return out
