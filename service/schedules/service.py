"""Recalibration schedules, acceptance rules and drift flags: validation and views."""

from __future__ import annotations

import datetime as dt
import json
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from service.auth.models import Role
from service.auth.service import Principal
from service.common.http import newest
from service.common.jsonutil import dumps, require_finite
from service.common.schemas import answer
from service.db import utcnow
from service.problems import Problem, invalid, not_found
from service.robots.service import get_configuration
from service.schedules.cron import cron_next, parse_cron
from service.schedules.models import (
    AcceptanceRule,
    DriftFlag,
    Schedule,
    ScheduleRun,
)
from service.schedules.schemas import (
    AcceptanceRuleOut,
    AcceptanceRuleSet,
    DriftFlagOut,
    ScheduleCreate,
    ScheduleOut,
    ScheduleRunOut,
)


def create_schedule(db: Session, config_id: int, body: ScheduleCreate, who: Principal) -> Schedule:
    """Store a schedule; the request model has checked the shape, this the method, the cron
    expression, the options and the role ``policy`` needs (the caller commits)."""
    from calibration.api import methods as known_methods  # the calibration registry

    get_configuration(db, config_id)
    now = utcnow()
    if body.cron is not None:
        try:
            first = cron_next(parse_cron(body.cron), now)
        except ValueError as exc:
            raise invalid("cron", str(exc).removeprefix("cron: ")) from None
    else:
        assert body.interval_seconds is not None  # one of the two (the model checks it)
        first = now + dt.timedelta(seconds=body.interval_seconds)
    if body.start_at is not None:
        first = body.start_at
    if body.method not in known_methods():
        raise invalid(
            "method", f"unknown method {body.method!r}; known: {', '.join(known_methods())}"
        )
    options = body.options or {}
    require_finite(options, "options")
    if "collection" in options and (
        body.source != "gateway" or not isinstance(options["collection"], dict)
    ):
        raise invalid(
            "options.collection",
            "only with source 'gateway': {'poses': [[...], ...]} or {'plan': {'n_poses': N}}",
        )
    require_policy_role(body.policy, who)
    row = Schedule(
        configuration_id=config_id,
        name=body.name,
        interval_seconds=body.interval_seconds,
        cron=body.cron,
        method=body.method,
        options_json=dumps(options),
        source=body.source,
        policy=body.policy,
        enabled=body.enabled,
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


def set_enabled(db: Session, schedule_id: int, enabled: bool, who: Principal) -> Schedule:
    """Enable or disable; the same role rule as creation (auto-deploy: deployer)."""
    row = get_schedule(db, schedule_id)
    require_policy_role(row.policy, who, "changing")
    row.enabled = enabled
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
    runs = newest(db, ScheduleRun, 10, ScheduleRun.schedule_id == s.id)
    return answer(
        ScheduleOut,
        s,
        options=json.loads(s.options_json),
        recent_runs=[answer(ScheduleRunOut, r) for r in runs],
    )


def set_rule(db: Session, config_id: int, body: AcceptanceRuleSet) -> AcceptanceRule:
    """Create or replace the configuration's acceptance rule (the model checked the body)."""
    get_configuration(db, config_id)
    row = db.get(AcceptanceRule, config_id) or AcceptanceRule(configuration_id=config_id)
    row.alias = body.alias
    row.metric = body.metric
    row.min_improvement = body.min_improvement
    row.max_value = body.max_value
    row.drift_threshold_mm = body.drift_threshold_mm
    row.drift_threshold_rad = body.drift_threshold_rad
    poses = body.working_poses
    row.working_poses_json = dumps(poses) if poses is not None else None
    row.updated_at = utcnow()
    db.add(row)
    db.flush()
    return row


def rule_view(r: AcceptanceRule) -> dict[str, Any]:
    poses = json.loads(r.working_poses_json) if r.working_poses_json else None
    return answer(AcceptanceRuleOut, r, working_poses=poses)


def flag_view(f: DriftFlag) -> dict[str, Any]:
    return answer(DriftFlagOut, f)
