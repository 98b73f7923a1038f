"""Robots and configurations: create, read, update while unreferenced.

A configuration is the robot's assembly at a given time, stored both as it
was posted (a dyad model or a module assembly) and as the validated
``parcal.robot/1`` dyad model. A reconfiguration is a new configuration; a
configuration that a measurement session or model version refers to is
immutable (409 on change).
"""

from __future__ import annotations

import datetime as dt
import json
from collections.abc import Mapping
from typing import Any

from sqlalchemy import column, func, select, table
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from kinematics.robot import ROBOT_FORMAT, Robot
from service.common.http import check_etag, etag, get_or_404, keyset_page
from service.common.jsonutil import canonical_hash, dumps
from service.db import utcnow
from service.problems import Problem, conflict, invalid
from service.robots.models import Configuration, RobotRecord
from service.robots.validation import assembly_to_robot, validate_robot


def robot_etag(r: RobotRecord) -> str:
    return etag("r", r.id, r.revision)


def configuration_etag(c: Configuration) -> str:
    return etag("c", c.id, c.revision)


def _check_name(name: Any) -> str:
    if not isinstance(name, str) or not name.strip() or len(name) > 200:
        raise invalid("name", "must be a non-empty string of at most 200 characters")
    return name.strip()


def create_robot(db: Session, name: str, description: str = "") -> RobotRecord:
    name = _check_name(name)
    if db.scalar(select(RobotRecord.id).where(RobotRecord.name == name)) is not None:
        raise conflict(f"a robot named {name!r} already exists", field="name")
    row = RobotRecord(name=name, description=description)
    db.add(row)
    try:
        db.flush()
    except IntegrityError:
        raise conflict(f"a robot named {name!r} already exists", field="name") from None
    return row


def get_robot(db: Session, robot_id: int, *, for_update: bool = False) -> RobotRecord:
    return get_or_404(db, RobotRecord, robot_id, "robot", for_update=for_update)


def list_robots(db: Session, after: int, limit: int) -> list[RobotRecord]:
    return keyset_page(db, RobotRecord, after, limit)


def update_robot(
    db: Session, robot_id: int, changes: Mapping[str, Any], *, expected_etag: str | None = None
) -> RobotRecord:
    """Rename or describe robot ``robot_id`` (``changes``: name, description; None keeps).

    ``expected_etag`` is the request's If-Match: compared with the row, locked in this
    transaction, before anything changes (412 on a mismatch).
    """
    row = get_robot(db, robot_id, for_update=True)
    check_etag(expected_etag, robot_etag(row), what=f"robot {robot_id}")
    if "name" in changes and changes["name"] is not None:
        name = _check_name(changes["name"])
        other = db.scalar(select(RobotRecord.id).where(RobotRecord.name == name))
        if other is not None and other != row.id:
            raise conflict(f"a robot named {name!r} already exists", field="name")
        row.name = name
    if changes.get("description") is not None:
        row.description = str(changes["description"])
    row.revision += 1
    row.updated_at = utcnow()
    db.flush()
    return row


def current_configuration_id(db: Session, robot_id: int) -> int | None:
    """The most recent configuration (by valid_from, then id)."""
    return db.scalar(
        select(Configuration.id)
        .where(Configuration.robot_id == robot_id)
        .order_by(Configuration.valid_from.desc(), Configuration.id.desc())
        .limit(1)
    )


def robot_view(db: Session, r: RobotRecord) -> dict[str, Any]:
    return {
        "id": r.id,
        "name": r.name,
        "description": r.description,
        "current_configuration_id": current_configuration_id(db, r.id),
        "created_at": r.created_at.isoformat(),
        "updated_at": r.updated_at.isoformat(),
        "etag": robot_etag(r),
    }


# ---------------------------------------------------------------- configurations
def parse_configuration_input(body: Any) -> tuple[str, Any, Robot, dict[str, Any]]:
    """(source_kind, source document, validated robot, extras) from a request body.

    Accepts ``{"robot": <parcal.robot/1>}``, ``{"assembly": <module assembly>}``
    or a bare ``parcal.robot/1`` document; extras are ``label`` and ``valid_from``.
    """
    if not isinstance(body, dict):
        raise invalid("body", "must be a JSON object")
    extras = {k: body[k] for k in ("label", "valid_from") if k in body}
    if body.get("format") == ROBOT_FORMAT:
        src = {k: v for k, v in body.items() if k not in ("label", "valid_from")}
        return "dyad-model", src, validate_robot(src, prefix=""), extras
    has_robot, has_asm = "robot" in body, "assembly" in body
    if has_robot == has_asm:
        raise invalid("robot", "give exactly one of 'robot' (parcal.robot/1) or 'assembly'")
    if has_robot:
        return "dyad-model", body["robot"], validate_robot(body["robot"], "robot"), extras
    return "module-assembly", body["assembly"], assembly_to_robot(body["assembly"]), extras


def _parse_time(value: Any, field: str) -> dt.datetime:
    if isinstance(value, dt.datetime):
        t = value
    elif isinstance(value, str):
        try:
            t = dt.datetime.fromisoformat(value.replace("Z", "+00:00"))
        except ValueError:
            raise invalid(field, f"not an ISO 8601 time: {value!r}") from None
    else:
        raise invalid(field, "must be an ISO 8601 time string")
    return t if t.tzinfo else t.replace(tzinfo=dt.UTC)


def robot_document(robot: Robot, name: str) -> dict[str, Any]:
    doc = robot.to_dict()
    doc["name"] = name
    return doc


def create_configuration(db: Session, robot_row: RobotRecord, body: Any) -> Configuration:
    kind, src, robot, extras = parse_configuration_input(body)
    label = extras.get("label") or ""  # a string of at most 200 characters (the model's)
    valid_from = (
        _parse_time(extras["valid_from"], "valid_from") if "valid_from" in extras else utcnow()
    )
    doc = robot_document(robot, robot.name or robot_row.name)
    row = Configuration(
        robot_id=robot_row.id,
        label=label,
        source_kind=kind,
        source_json=dumps(src),
        robot_json=dumps(doc),
        content_hash=canonical_hash(doc),
        n_legs=robot.n_legs,
        n_joints=robot.n_joints,
        valid_from=valid_from,
    )
    db.add(row)
    db.flush()
    return row


def get_configuration(db: Session, config_id: int, *, for_update: bool = False) -> Configuration:
    return get_or_404(db, Configuration, config_id, "configuration", for_update=for_update)


def list_configurations(db: Session, robot_id: int, after: int, limit: int) -> list[Configuration]:
    return keyset_page(db, Configuration, after, limit, Configuration.robot_id == robot_id)


#: The tables whose rows refer to a configuration (``configuration_id``), by the name the
#: API reports them under. Named as tables (lightweight ``table()`` constructs), not as
#: the other domains' ORM classes: robots is below sessions, versions and jobs.
REFERRING_TABLES = {
    "sessions": "measurement_sessions",
    "versions": "model_versions",
    "jobs": "jobs",
}


def references(db: Session, config_id: int) -> dict[str, int]:
    """How many sessions, versions and jobs refer to the configuration."""

    def count(name: str) -> int:
        t = table(name, column("configuration_id"))
        return int(
            db.scalar(select(func.count()).select_from(t).where(t.c.configuration_id == config_id))
            or 0
        )

    return {key: count(name) for key, name in REFERRING_TABLES.items()}


def replace_configuration(
    db: Session, config_id: int, body: Any, *, expected_etag: str | None = None
) -> Configuration:
    """Replace an unreferenced configuration's model (409 once anything refers to it).

    ``expected_etag`` (the request's If-Match) is compared with the row, locked in this
    transaction (412 on a mismatch), before the references are counted.
    """
    row = get_configuration(db, config_id, for_update=True)
    check_etag(expected_etag, configuration_etag(row), what=f"configuration {config_id}")
    refs = references(db, row.id)
    if any(refs.values()):
        used = ", ".join(f"{n} {k}" for k, n in refs.items() if n)
        raise Problem(
            409,
            "Conflict",
            f"configuration {row.id} is immutable: {used} refer to it; "
            "post a new configuration for a reconfiguration",
            slug="immutable",
        )
    robot_row = db.get(RobotRecord, row.robot_id)
    assert robot_row is not None
    kind, src, robot, extras = parse_configuration_input(body)
    doc = robot_document(robot, robot.name or robot_row.name)
    row.source_kind = kind
    row.source_json = dumps(src)
    row.robot_json = dumps(doc)
    row.content_hash = canonical_hash(doc)
    row.n_legs, row.n_joints = robot.n_legs, robot.n_joints
    if extras.get("label") is not None:
        row.label = str(extras["label"])
    if "valid_from" in extras:
        row.valid_from = _parse_time(extras["valid_from"], "valid_from")
    row.revision += 1
    row.updated_at = utcnow()
    db.flush()
    return row


def configuration_robot(row: Configuration) -> Robot:
    return Robot.from_dict(json.loads(row.robot_json))


def configuration_view(db: Session, c: Configuration, *, full: bool = True) -> dict[str, Any]:
    refs = references(db, c.id)
    out: dict[str, Any] = {
        "id": c.id,
        "robot_id": c.robot_id,
        "label": c.label,
        "source_kind": c.source_kind,
        "valid_from": c.valid_from.isoformat(),
        "created_at": c.created_at.isoformat(),
        "n_legs": c.n_legs,
        "n_joints": c.n_joints,
        "content_hash": c.content_hash,
        "immutable": bool(refs["sessions"] or refs["versions"] or refs["jobs"]),
        "references": refs,
        "etag": configuration_etag(c),
    }
    if full:
        out["robot"] = json.loads(c.robot_json)
        if c.source_kind == "module-assembly":
            out["assembly"] = json.loads(c.source_json)
    return out
