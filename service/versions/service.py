"""The model registry: immutable numbered versions, aliases, tags, diff, export.

Deploying a version is :mod:`service.deployments.service`'s.

Version numbers are unique and gapless per configuration, also under
concurrency: :func:`allocate_number` locks the configuration's counter row
(``SELECT ... FOR UPDATE`` on PostgreSQL; SQLite write transactions start with
``BEGIN IMMEDIATE`` and are serial), and a unique constraint on
(configuration, number) backs it up.
"""

from __future__ import annotations

import json
import re
import time
from importlib.metadata import PackageNotFoundError
from importlib.metadata import version as pkg_version
from typing import Any

import numpy as np
from sqlalchemy import literal, select, union_all
from sqlalchemy.orm import Session

from kinematics import se3
from kinematics.robot import Robot
from service.audit.service import record
from service.auth.models import Role
from service.auth.service import Principal
from service.common.http import check_etag, etag, keyset_page, newest
from service.common.jsonutil import canonical_hash, dumps, require_finite
from service.common.types import MAX_ID, is_id
from service.db import utcnow
from service.problems import Problem, conflict, invalid, not_found
from service.robots.models import Configuration
from service.robots.service import get_configuration, robot_document
from service.robots.validation import validate_robot
from service.versions.models import ALIASES, Alias, ModelVersion, VersionTag
from service.versions.schemas import VersionImport

TAG_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._:-]{0,99}$")


def parcal_version() -> str:
    try:
        return pkg_version("parcal")
    except PackageNotFoundError:  # pragma: no cover - running from a plain checkout
        return "0+unknown"


def allocate_number(db: Session, config_id: int) -> int:
    """The next version number of a configuration, taken under a row lock."""
    cfg = get_configuration(db, config_id, for_update=True)
    number = cfg.next_version
    cfg.next_version = number + 1
    db.flush()
    return number


def create_version(
    db: Session,
    config_id: int,
    robot: Robot,
    *,
    method: str,
    options: dict[str, Any] | None = None,
    parent_version_id: int | None = None,
    job_id: int | None = None,
    session_ids: list[int] | None = None,
    validation_session_ids: list[int] | None = None,
    metrics: dict[str, Any] | None = None,
    diagnostics: dict[str, Any] | None = None,
    identified: dict[str, Any] | None = None,
    note: str = "",
    created_by_id: int | None = None,
) -> ModelVersion:
    """Store a new immutable version of ``config_id`` (in the caller's transaction)."""
    number = allocate_number(db, config_id)
    cfg = db.get(Configuration, config_id)
    assert cfg is not None
    name = json.loads(cfg.robot_json).get("name", "")
    doc = robot_document(robot, name)
    row = ModelVersion(
        configuration_id=config_id,
        number=number,
        robot_json=dumps(doc),
        content_hash=canonical_hash(doc),
        parent_version_id=parent_version_id,
        job_id=job_id,
        session_ids_json=dumps(session_ids or []),
        validation_session_ids_json=dumps(validation_session_ids or []),
        method=method,
        options_json=dumps(options or {}),
        parcal_version=parcal_version(),
        metrics_json=dumps(metrics or {}),
        diagnostics_json=dumps(diagnostics or {}),
        identified_json=dumps(identified or {}),
        note=note,
        created_by_id=created_by_id,
    )
    db.add(row)
    db.flush()
    return row


def import_version(
    db: Session, config_id: int, body: VersionImport, who: Principal
) -> ModelVersion:
    """Store a calibrated model from elsewhere as a new version of ``config_id``.

    The request model has checked the types; this checks the model (kinematics
    validation), that its structure is the configuration's, that ``metrics`` are finite
    and that ``parent_version_id`` is a version of this configuration (422 naming the
    field).
    """
    cfg = get_configuration(db, config_id)
    robot = validate_robot(body.robot, "robot")
    existing = [len(leg["dyads"]) for leg in json.loads(cfg.robot_json)["legs"]]
    if existing != list(robot.leg_sizes):
        raise invalid(
            "robot.legs",
            f"dyads per leg {list(robot.leg_sizes)} differ from configuration {config_id}'s "
            f"{existing}; a new structure is a new configuration",
        )
    metrics = body.metrics or {}
    require_finite(metrics, "metrics")
    parent = body.parent_version_id
    if parent is not None:
        pv = db.get(ModelVersion, parent)
        if pv is None or pv.configuration_id != config_id:
            raise invalid("parent_version_id", f"configuration {config_id} has no version {parent}")
    return create_version(
        db,
        config_id,
        robot,
        method=body.method,
        parent_version_id=parent,
        metrics=metrics,
        note=body.note,
        created_by_id=who.token_id,
    )


def get_version(db: Session, version_id: int) -> ModelVersion:
    row = db.get(ModelVersion, version_id)
    if row is None:
        raise not_found("model version", version_id)
    return row


def resolve(db: Session, config_id: int, ref: str) -> ModelVersion:
    """A version of a configuration by number (``3`` or ``v3``) or alias name."""
    m = re.fullmatch(r"v?(\d+)", ref)
    if m and (len(m[1]) > 10 or int(m[1]) > MAX_ID):  # no such number (and no 500 on it)
        get_configuration(db, config_id)
        raise not_found(f"version of configuration {config_id}", ref)
    if m:
        row = db.scalar(
            select(ModelVersion).where(
                ModelVersion.configuration_id == config_id, ModelVersion.number == int(m[1])
            )
        )
        if row is None:
            get_configuration(db, config_id)
            raise not_found(f"version of configuration {config_id}", ref)
        return row
    alias = db.scalar(select(Alias).where(Alias.configuration_id == config_id, Alias.name == ref))
    if alias is None:
        get_configuration(db, config_id)
        raise not_found(f"alias of configuration {config_id}", ref)
    return get_version(db, alias.version_id)


def list_versions(db: Session, config_id: int, after: int, limit: int) -> list[ModelVersion]:
    return keyset_page(db, ModelVersion, after, limit, ModelVersion.configuration_id == config_id)


def version_labels(db: Session, v: ModelVersion) -> tuple[list[str], list[str]]:
    return labels_of(db.connection(), v.id)


def labels_of(conn: Any, version_id: int) -> tuple[list[str], list[str]]:
    """(aliases, tags) pointing at a version, in one query."""
    q = union_all(
        select(literal("a").label("k"), Alias.name).where(Alias.version_id == version_id),
        select(literal("t").label("k"), VersionTag.name).where(VersionTag.version_id == version_id),
    )
    aliases: list[str] = []
    tags: list[str] = []
    for kind, name in conn.execute(q):
        (aliases if kind == "a" else tags).append(name)
    return sorted(aliases), sorted(tags)


def static_parts(v: ModelVersion, *, full: bool = True) -> tuple[dict[str, Any], str]:
    """The immutable part of a version's JSON: (head fields, the JSON text after them)."""
    head = {
        "id": v.id,
        "configuration_id": v.configuration_id,
        "number": v.number,
        "label": f"v{v.number}",
        "content_hash": v.content_hash,
        "created_at": v.created_at.isoformat(),
        "created_by": v.created_by_id,
        "note": v.note,
    }
    lineage = (
        '{"parent_version_id":'
        + dumps(v.parent_version_id)
        + ',"job_id":'
        + dumps(v.job_id)
        + ',"session_ids":'
        + v.session_ids_json
        + ',"validation_session_ids":'
        + v.validation_session_ids_json
        + ',"method":'
        + dumps(v.method)
        + ',"options":'
        + v.options_json
        + ',"parcal_version":'
        + dumps(v.parcal_version)
        + "}"
    )
    parts = [',"lineage":', lineage, ',"metrics":', v.metrics_json]
    if full:
        diagnostics, uncertainty = split_uncertainty(v.diagnostics_json)
        parts += [
            ',"diagnostics":',
            diagnostics,
            ',"uncertainty":',
            uncertainty,
            ',"identified":',
            v.identified_json,
            ',"robot":',
            v.robot_json,
        ]
    parts.append("}")
    return head, "".join(parts)


def split_uncertainty(diagnostics_json: str) -> tuple[str, str]:
    """(diagnostics without ``uncertainty``, the uncertainty or ``null``) as JSON texts.

    The job runner stores the per-parameter standard deviations
    (:func:`service.jobs.runner.uncertainty`) in the version's diagnostics; the read model
    sends them as their own field. The stored text is parsed only when it holds them.
    """
    if '"uncertainty"' not in diagnostics_json:
        return diagnostics_json, "null"
    diag = json.loads(diagnostics_json)
    unc = diag.pop("uncertainty", None)
    return dumps(diag), dumps(unc)


def compose(head: dict[str, Any], tail: str, aliases: list[str], tags: list[str]) -> str:
    return dumps({**head, "aliases": aliases, "tags": tags})[:-1] + tail


def version_json(db: Session, v: ModelVersion, *, full: bool = True) -> str:
    """The version as JSON text, built around the stored JSON fragments (no re-parsing)."""
    head, tail = static_parts(v, full=full)
    return compose(head, tail, *version_labels(db, v))


class VersionCache:
    """Recently read versions for the hot ``GET /versions/{id}``.

    The immutable parts never change, so they are kept without invalidation.
    The labels (aliases, tags) are kept for ``labels_ttl`` seconds and dropped
    at once when this process changes an alias or a tag
    (:meth:`invalidate_labels`); another process's change shows after at most
    ``labels_ttl`` (``PARCAL_VERSION_LABELS_CACHE_SECONDS``; 0 disables it).
    """

    def __init__(self, labels_ttl: float = 1.0, size: int = 1024) -> None:
        self.size = size
        self.labels_ttl = labels_ttl
        self._static: dict[int, tuple[dict[str, Any], str]] = {}
        self._labels: dict[int, tuple[tuple[list[str], list[str]], float]] = {}

    def invalidate_labels(self) -> None:
        self._labels = {}

    def get_cached(self, version_id: int) -> str | None:
        """The version's JSON if everything is cached and fresh (no I/O), else None."""
        hit = self._static.get(version_id)
        lab = self._labels.get(version_id)
        if hit is not None and lab is not None and lab[1] > time.monotonic():
            return compose(*hit, *lab[0])
        return None

    def get_json(self, session_factory: Any, version_id: int) -> str:
        """Full JSON of a version (at most two indexed queries; none on a fresh hit)."""
        cached = self.get_cached(version_id)
        if cached is not None:
            return cached
        now = time.monotonic()
        hit = self._static.get(version_id)
        labels_gen = self._labels
        with session_factory() as db:
            if hit is None:
                v = get_version(db, version_id)
                hit = static_parts(v)
                if len(self._static) >= self.size:
                    self._static.pop(next(iter(self._static)))
                self._static[version_id] = hit
            labels = labels_of(db.connection(), version_id)
        # only cache if no invalidation happened while we were reading
        if self.labels_ttl > 0 and labels_gen is self._labels:
            if len(self._labels) >= self.size:
                self._labels = {}
            self._labels[version_id] = (labels, now + self.labels_ttl)
        return compose(*hit, *labels)


def version_etag(body: str) -> str:
    import hashlib

    return '"' + hashlib.blake2b(body.encode(), digest_size=12).hexdigest() + '"'


# ------------------------------------------------------------------ aliases
def alias_etag(a: Alias) -> str:
    return etag("a", a.id, a.revision)


def alias_resource(config_id: int, name: str) -> str:
    return f"configurations/{config_id}/aliases/{name}"


def _check_alias_name(name: str) -> None:
    if name not in ALIASES:
        raise Problem(
            404,
            "Not found",
            f"alias {name!r} does not exist; aliases are {', '.join(ALIASES)}",
            slug="not-found",
        )


def _check_alias_role(name: str, who: Principal) -> None:
    need = Role.deployer if name == "deployed" else Role.operator
    if not who.allows(need):
        raise Problem(
            403,
            "Forbidden",
            f"moving the {name!r} alias needs the {need.name} role; the token has {who.role.name}",
            slug="forbidden",
        )


def get_alias(db: Session, config_id: int, name: str) -> Alias:
    _check_alias_name(name)
    get_configuration(db, config_id)
    row = db.scalar(select(Alias).where(Alias.configuration_id == config_id, Alias.name == name))
    if row is None:
        raise not_found(f"alias of configuration {config_id}", name)
    return row


def alias_view(db: Session, a: Alias) -> dict[str, Any]:
    v = get_version(db, a.version_id)
    return {
        "configuration_id": a.configuration_id,
        "name": a.name,
        "version_id": v.id,
        "version": f"v{v.number}",
        "number": v.number,
        "updated_at": a.updated_at.isoformat(),
        "updated_by": a.updated_by_id,
        "etag": alias_etag(a),
    }


def _version_by_number(db: Session, config_id: int, ref: int | str) -> ModelVersion:
    m = re.fullmatch(r"v?(\d+)", str(ref))
    if not m:
        raise invalid("version", f"not a version number or label: {ref!r}")
    if len(m[1]) > 10 or int(m[1]) > MAX_ID:
        raise invalid("version", f"configuration {config_id} has no version v{m[1][:12]}")
    found = db.scalar(
        select(ModelVersion).where(
            ModelVersion.configuration_id == config_id, ModelVersion.number == int(m[1])
        )
    )
    if found is None:
        raise invalid("version", f"configuration {config_id} has no version v{m[1]}")
    return found


def alias_target(
    db: Session, config_id: int, version: int | str | None, version_id: int | None
) -> ModelVersion:
    """The version an alias move names: ``version_id``, else ``version`` (3 or 'v3').

    The request model (:class:`service.versions.schemas.AliasMove`) has checked the types;
    this checks that the version exists and belongs to ``config_id`` (422 naming the field).
    """
    if version_id is not None:
        v = db.get(ModelVersion, version_id)
        if v is None:
            raise invalid("version_id", f"model version {version_id} does not exist")
        if v.configuration_id != config_id:
            raise invalid(
                "version_id",
                f"version {version_id} belongs to configuration {v.configuration_id}, "
                f"not {config_id}",
            )
        return v
    if version is None:
        raise invalid("version", "required: a version number (3) or label ('v3')")
    return _version_by_number(db, config_id, version)


def move_alias(
    db: Session,
    config_id: int,
    name: str,
    who: Principal,
    request_id: str | None,
    *,
    version: int | str | None = None,
    version_id: int | None = None,
    reason: str | None = None,
    expected_etag: str | None = None,
    create_only: bool = False,
) -> tuple[Alias, bool]:
    """Point alias ``name`` at a version (:func:`alias_target`), audited.

    Returns (alias, created). ``expected_etag`` (the request's If-Match) and
    ``create_only`` (If-None-Match: *) are compared with the alias row read under the
    configuration's row lock, in the transaction that moves it: 412 when they fail.
    """
    _check_alias_name(name)
    _check_alias_role(name, who)
    get_configuration(db, config_id, for_update=True)  # serialises moves of this config's aliases
    v = alias_target(db, config_id, version, version_id)
    row = db.scalar(select(Alias).where(Alias.configuration_id == config_id, Alias.name == name))
    if create_only and row is not None:
        raise Problem(
            412,
            "Precondition failed",
            f"alias {name} already exists (If-None-Match: *)",
            slug="precondition-failed",
            errors=[{"field": "header.If-None-Match", "reason": f"alias {name} already exists"}],
        )
    check_etag(expected_etag, alias_etag(row) if row else None, what=f"alias {name}")
    before = row.version_id if row else None
    created = row is None
    if row is None:
        row = Alias(
            configuration_id=config_id, name=name, version_id=v.id, updated_by_id=who.token_id
        )
        db.add(row)
    else:
        row.version_id = v.id
        row.revision += 1
        row.updated_at = utcnow()
        row.updated_by_id = who.token_id
    db.flush()
    before_v = db.get(ModelVersion, before) if before else None
    record(
        db,
        who,
        "alias.move",
        alias_resource(config_id, name),
        {
            "from_version_id": before,
            "from": f"v{before_v.number}" if before_v else None,
            "to_version_id": v.id,
            "to": f"v{v.number}",
            "reason": reason,
        },
        request_id,
    )
    return row, created


def set_alias(
    db: Session,
    config_id: int,
    name: str,
    body: dict[str, Any],
    who: Principal,
    if_match_request: Any,
    request_id: str | None,
) -> tuple[Alias, bool]:
    """:func:`move_alias` for a ``{"version" | "version_id", "reason"}`` dict and an object
    with the request's ``headers`` (If-Match, If-None-Match).

    Kept for the workflow steps, which still call it this way; new code calls
    :func:`alias_target` and :func:`move_alias`.
    """
    vid = body.get("version_id")
    headers = if_match_request.headers
    reason = body.get("reason")
    return move_alias(
        db,
        config_id,
        name,
        who,
        request_id,
        version=body.get("version"),
        version_id=vid if is_id(vid) else None,
        reason=reason if isinstance(reason, str) else None,
        expected_etag=headers.get("if-match"),
        create_only=headers.get("if-none-match", "").strip() == "*",
    )


def delete_alias(
    db: Session,
    config_id: int,
    name: str,
    who: Principal,
    request_id: str | None,
    *,
    expected_etag: str | None = None,
) -> None:
    """Remove alias ``name`` (audited); ``expected_etag`` as in :func:`move_alias`."""
    _check_alias_role(name, who)
    get_configuration(db, config_id, for_update=True)
    row = get_alias(db, config_id, name)
    check_etag(expected_etag, alias_etag(row), what=f"alias {name}")
    record(
        db,
        who,
        "alias.delete",
        alias_resource(config_id, name),
        {"from_version_id": row.version_id},
        request_id,
    )
    db.delete(row)
    db.flush()


def rollback_alias(
    db: Session,
    config_id: int,
    name: str,
    who: Principal,
    request_id: str | None,
    *,
    expected_etag: str | None = None,
) -> Alias:
    """Move the alias back to the version it pointed at before its last move."""
    from service.audit.models import AuditEvent

    row = get_alias(db, config_id, name)
    moves = newest(
        db,
        AuditEvent,
        1,
        AuditEvent.action == "alias.move",
        AuditEvent.resource == alias_resource(config_id, name),
    )
    last = moves[0] if moves else None
    prev = json.loads(last.details_json).get("from_version_id") if last else None
    if prev is None:
        raise conflict(f"alias {name} has no earlier version to roll back to")
    moved, _ = move_alias(
        db,
        config_id,
        name,
        who,
        request_id,
        version_id=prev,
        reason="rollback",
        expected_etag=expected_etag,
    )
    assert moved.id == row.id
    return moved


def list_aliases(db: Session, config_id: int) -> list[Alias]:
    get_configuration(db, config_id)
    return list(
        db.scalars(select(Alias).where(Alias.configuration_id == config_id).order_by(Alias.name))
    )


# ------------------------------------------------------------------ tags
def add_tag(db: Session, v: ModelVersion, tag: str, who: Principal, request_id: str | None) -> bool:
    if not TAG_RE.match(tag):
        raise invalid("tag", "1-100 characters of letters, digits and . _ : - (not first)")
    exists = db.get(VersionTag, (v.id, tag))
    if exists is not None:
        return False
    db.add(VersionTag(version_id=v.id, name=tag))
    record(db, who, "tag.add", f"versions/{v.id}", {"tag": tag}, request_id)
    db.flush()
    return True


def remove_tag(
    db: Session, v: ModelVersion, tag: str, who: Principal, request_id: str | None
) -> None:
    row = db.get(VersionTag, (v.id, tag))
    if row is None:
        raise not_found(f"tag of version {v.id}", tag)
    db.delete(row)
    record(db, who, "tag.remove", f"versions/{v.id}", {"tag": tag}, request_id)
    db.flush()


# ------------------------------------------------------------------ diff
def _twist_change(Ta: Any, Tb: Any) -> list[float]:
    """Twist coordinates (v, w) of the left error: T_b = exp(hat(d)) T_a (as in Table 6.3)."""
    Ta, Tb = np.asarray(Ta, dtype=float), np.asarray(Tb, dtype=float)
    if np.array_equal(Ta, Tb):  # unchanged: exactly zero, not the round-off of T T^-1
        return [0.0] * 6
    d = se3.log(Tb @ se3.inv(Ta))
    return [float(x) for x in d]


def _flatten_numbers(doc: Any, prefix: str = "") -> dict[str, float]:
    out: dict[str, float] = {}
    if isinstance(doc, dict):
        for k, v in doc.items():
            out.update(_flatten_numbers(v, f"{prefix}.{k}" if prefix else str(k)))
    elif isinstance(doc, int | float) and not isinstance(doc, bool):
        out[prefix] = float(doc)
    return out


def diff(a: ModelVersion, b: ModelVersion) -> dict[str, Any]:
    """What changed from version ``a`` to version ``b``.

    Per dyad the change of T(0) as twist coordinates ``d = vee(log(T0_b T0_a^-1))``
    (mm, rad; the left-multiplied error of eq. 5.8), the twist change, the leg-end
    change, the fixed transforms T_{B0,B} and T_{A,E} the same way, and the
    metric deltas (b - a) for every metric present in both.
    """
    ra = Robot.from_dict(json.loads(a.robot_json))
    rb = Robot.from_dict(json.loads(b.robot_json))
    if ra.leg_sizes != rb.leg_sizes:
        raise invalid(
            "other",
            f"the versions have different structures (dyads per leg {list(ra.leg_sizes)} "
            f"and {list(rb.leg_sizes)}); only versions of the same structure can be compared",
        )
    legs = []
    for i, (la, lb) in enumerate(zip(ra.legs, rb.legs, strict=True)):
        dyads = []
        for j, (da, db_) in enumerate(zip(la.dyads, lb.dyads, strict=True)):
            d = _twist_change(da.T0, db_.T0)
            dyads.append(
                {
                    "dyad": j,
                    "T0_change": d,
                    "translation_mm": float(np.linalg.norm(d[:3])),
                    "rotation_rad": float(np.linalg.norm(d[3:])),
                    "twist_change": [float(x) for x in db_.twist - da.twist],
                }
            )
        dl = lb.leg_end - la.leg_end
        legs.append(
            {
                "leg": i,
                "name": lb.name,
                "dyads": dyads,
                "leg_end_change": [float(x) for x in dl],
                "leg_end_change_mm": float(np.linalg.norm(dl)),
            }
        )
    ma = _flatten_numbers(json.loads(a.metrics_json))
    mb = _flatten_numbers(json.loads(b.metrics_json))
    metrics = {
        k: {"a": ma[k], "b": mb[k], "delta": mb[k] - ma[k]} for k in sorted(ma.keys() & mb.keys())
    }
    pp = rb.platform_points - ra.platform_points
    return {
        "a": {"id": a.id, "configuration_id": a.configuration_id, "version": f"v{a.number}"},
        "b": {"id": b.id, "configuration_id": b.configuration_id, "version": f"v{b.number}"},
        "identical": a.content_hash == b.content_hash,
        "legs": legs,
        "T_world_base_change": _twist_change(ra.T_world_base, rb.T_world_base),
        "T_platform_tool_change": _twist_change(ra.T_platform_tool, rb.T_platform_tool),
        "platform_points_change": [[float(x) for x in p] for p in pp],
        "leg_end_distances_change": ([float(x) for x in rb.distances - ra.distances]),
        "metrics": metrics,
    }
