"""Recalibration schedules, acceptance rules and drift flags: validation and views."""

from __future__ import annotations

import datetime as dt
import json
import math
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from service.auth.models import Role
from service.auth.service import Principal
from service.common.jsonutil import dumps, require_finite
from service.db import utcnow
from service.problems import Problem, invalid, not_found
from service.robots.service import get_configuration
from service.schedules.cron import cron_next, parse_cron
from service.schedules.models import (
    POLICIES,
    SOURCES,
    AcceptanceRule,
    DriftFlag,
    Schedule,
    ScheduleRun,
)

MIN_INTERVAL_S = 60.0
#: The aliases an acceptance rule may move (``deployed`` needs a person or a schedule with
#: policy auto-deploy). Spelled here: the versions domain reads the rules, not the reverse.
RULE_ALIASES = ("candidate", "approved")
#: At most one year between runs (larger values overflowed the due-time arithmetic: 500).
MAX_INTERVAL_S = 366 * 86_400.0


def _iso(t: dt.datetime | None) -> str | None:
    return t.isoformat() if t else None


def _number(body: dict[str, Any], key: str, *, positive: bool = False) -> float | None:
    v = body.get(key)
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise invalid(key, "must be a finite number")
    try:
        finite = math.isfinite(v)
    except OverflowError:  # an integer beyond float range
        finite = False
    if not finite:
        raise invalid(key, "must be a finite number")
    if positive and v <= 0:
        raise invalid(key, "must be positive")
    return float(v)


def create_schedule(db: Session, config_id: int, body: Any, who: Principal) -> Schedule:
    from calibration.api import methods as known_methods  # the calibration registry

    get_configuration(db, config_id)
    if not isinstance(body, dict):
        raise invalid("body", "must be a JSON object")
    unknown = set(body) - {
        "name",
        "interval_seconds",
        "cron",
        "method",
        "options",
        "source",
        "policy",
        "enabled",
        "start_at",
    }
    if unknown:
        raise invalid(sorted(unknown)[0], "unknown field")
    interval = _number(body, "interval_seconds", positive=True)
    cron = body.get("cron")
    if (interval is None) == (cron is None):
        raise invalid("interval_seconds", "give exactly one of interval_seconds and cron")
    if interval is not None and not MIN_INTERVAL_S <= interval <= MAX_INTERVAL_S:
        raise invalid(
            "interval_seconds", f"must be between {MIN_INTERVAL_S:g} and {MAX_INTERVAL_S:g} s"
        )
    now = utcnow()
    if cron is not None:
        if not isinstance(cron, str):
            raise invalid("cron", "must be a string 'minute hour day-of-month month day-of-week'")
        try:
            first = cron_next(parse_cron(cron), now)
        except ValueError as exc:
            raise invalid("cron", str(exc).removeprefix("cron: ")) from None
    else:
        assert interval is not None
        first = now + dt.timedelta(seconds=interval)
    start = body.get("start_at")
    if start is not None:
        try:
            first = dt.datetime.fromisoformat(str(start))
        except ValueError:
            raise invalid("start_at", "must be an ISO 8601 date-time") from None
        if first.tzinfo is None:
            first = first.replace(tzinfo=dt.UTC)
    method = body.get("method")
    if method not in known_methods():
        raise invalid("method", f"unknown method {method!r}; known: {', '.join(known_methods())}")
    options = body.get("options") or {}
    if not isinstance(options, dict):
        raise invalid("options", "must be an object")
    require_finite(options, "options")
    source = body.get("source", "latest-session")
    if source not in SOURCES:
        raise invalid("source", f"must be one of {', '.join(SOURCES)}")
    if "collection" in options and (
        source != "gateway" or not isinstance(options["collection"], dict)
    ):
        raise invalid(
            "options.collection",
            "only with source 'gateway': {'poses': [[...], ...]} or {'plan': {'n_poses': N}}",
        )
    policy = body.get("policy", "propose")
    if policy not in POLICIES:
        raise invalid("policy", f"must be one of {', '.join(POLICIES)}")
    require_policy_role(policy, who)
    enabled = body.get("enabled", True)
    if not isinstance(enabled, bool):
        raise invalid("enabled", "must be true or false")
    name = body.get("name", "")
    if not isinstance(name, str) or len(name) > 200:
        raise invalid("name", "must be a string of at most 200 characters")
    row = Schedule(
        configuration_id=config_id,
        name=name,
        interval_seconds=interval,
        cron=cron,
        method=method,
        options_json=dumps(options),
        source=source,
        policy=policy,
        enabled=enabled,
        next_run_at=first,
        created_by_id=who.token_id,
    )
    db.add(row)
    db.flush()
    return row


def require_policy_role(policy: str, who: Principal, action: str = "") -> None:
    """An ``auto-deploy`` schedule needs the deployer role to create, change or delete (403)."""
    if policy == "auto-deploy" and not who.allows(Role.deployer):
        what = f"{action} a schedule with policy auto-deploy" if action else "policy auto-deploy"
        raise Problem(
            403,
            "Forbidden",
            f"{what} needs the deployer role; the token has {who.role.name}",
            slug="forbidden",
        )


def set_enabled(db: Session, schedule_id: int, body: Any, who: Principal) -> Schedule:
    """PATCH ``{"enabled": bool}``; the same role rule as creation (auto-deploy: deployer)."""
    row = get_schedule(db, schedule_id)
    if (
        not isinstance(body, dict)
        or set(body) - {"enabled"}
        or not isinstance(body.get("enabled"), bool)
    ):
        raise invalid("enabled", "only {'enabled': true|false} can be changed")
    require_policy_role(row.policy, who, "changing")
    row.enabled = body["enabled"]
    db.flush()
    return row


def delete_schedule(db: Session, schedule_id: int, who: Principal) -> None:
    """Delete a schedule; the same role rule as creation (auto-deploy: deployer)."""
    row = get_schedule(db, schedule_id)
    require_policy_role(row.policy, who, "deleting")
    db.delete(row)
    db.flush()


def get_schedule(db: Session, schedule_id: int) -> Schedule:
    row = db.get(Schedule, schedule_id)
    if row is None:
        raise not_found("schedule", schedule_id)
    return row


def list_schedules(db: Session, config_id: int) -> list[Schedule]:
    get_configuration(db, config_id)
    return list(
        db.scalars(
            select(Schedule).where(Schedule.configuration_id == config_id).order_by(Schedule.id)
        )
    )


def schedule_view(db: Session, s: Schedule) -> dict[str, Any]:
    runs = db.scalars(
        select(ScheduleRun)
        .where(ScheduleRun.schedule_id == s.id)
        .order_by(ScheduleRun.id.desc())
        .limit(10)
    )
    return {
        "id": s.id,
        "configuration_id": s.configuration_id,
        "name": s.name,
        "interval_seconds": s.interval_seconds,
        "cron": s.cron,
        "method": s.method,
        "options": json.loads(s.options_json),
        "source": s.source,
        "policy": s.policy,
        "enabled": s.enabled,
        "next_run_at": _iso(s.next_run_at),
        "last_run_at": _iso(s.last_run_at),
        "last_job_id": s.last_job_id,
        "last_error": s.last_error,
        "recent_runs": [
            {"due_at": _iso(r.due_at), "job_id": r.job_id, "detail": r.detail} for r in runs
        ],
    }


def set_rule(db: Session, config_id: int, body: Any) -> AcceptanceRule:
    get_configuration(db, config_id)
    if not isinstance(body, dict):
        raise invalid("body", "must be a JSON object")
    unknown = set(body) - {
        "alias",
        "metric",
        "min_improvement",
        "max_value",
        "drift_threshold_mm",
        "drift_threshold_rad",
        "working_poses",
    }
    if unknown:
        raise invalid(sorted(unknown)[0], "unknown field")
    alias = body.get("alias", "candidate")
    if alias not in RULE_ALIASES:
        raise invalid(
            "alias",
            "must be candidate or approved (deploying needs a person or a "
            "schedule with policy auto-deploy)",
        )
    metric = body.get("metric", "validation.after.leg_end_distance_error_mm.mean")
    if not isinstance(metric, str) or not metric or len(metric) > 200:
        raise invalid("metric", "must be a dotted path into the version's metrics")
    poses = body.get("working_poses")
    if poses is not None:
        if not isinstance(poses, list) or not poses or not all(isinstance(p, list) for p in poses):
            raise invalid("working_poses", "must be a non-empty list of actuated joint vectors")
        require_finite(poses, "working_poses")
    row = db.get(AcceptanceRule, config_id) or AcceptanceRule(configuration_id=config_id)
    row.alias = alias
    row.metric = metric
    row.min_improvement = _number(body, "min_improvement")
    row.max_value = _number(body, "max_value")
    row.drift_threshold_mm = _number(body, "drift_threshold_mm", positive=True)
    row.drift_threshold_rad = _number(body, "drift_threshold_rad", positive=True)
    row.working_poses_json = dumps(poses) if poses is not None else None
    row.updated_at = utcnow()
    db.add(row)
    db.flush()
    return row


def rule_view(r: AcceptanceRule) -> dict[str, Any]:
    return {
        "configuration_id": r.configuration_id,
        "alias": r.alias,
        "metric": r.metric,
        "min_improvement": r.min_improvement,
        "max_value": r.max_value,
        "drift_threshold_mm": r.drift_threshold_mm,
        "drift_threshold_rad": r.drift_threshold_rad,
        "working_poses": json.loads(r.working_poses_json) if r.working_poses_json else None,
        "updated_at": _iso(r.updated_at),
    }


def flag_view(f: DriftFlag) -> dict[str, Any]:
    return {
        "id": f.id,
        "configuration_id": f.configuration_id,
        "version_id": f.version_id,
        "deployed_version_id": f.deployed_version_id,
        "max_translation_mm": f.max_translation_mm,
        "max_rotation_rad": f.max_rotation_rad,
        "n_poses": f.n_poses,
        "detail": f.detail,
        "acknowledged": f.acknowledged,
        "created_at": _iso(f.created_at),
    }
