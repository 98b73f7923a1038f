"""The console's work: sign-in sessions, CSRF tokens and the data behind each page.

Sessions are opaque: the cookie holds 32 random bytes, the table their SHA-256
(a stolen database gives no usable cookie). Every request re-reads the session's
API token, so revoking the token signs the browser out at once and the role the
page offers is always the token's current one. Page data comes from the domain
services' public functions; nothing here writes outside ``console_sessions``
except through those functions (e.g. :func:`service.jobs.service.cancel_job`).
"""

from __future__ import annotations

import datetime as dt
import hashlib
import hmac
import json
import secrets
from dataclasses import dataclass
from typing import Any

from sqlalchemy import Row, delete, func, select
from sqlalchemy.orm import Session

from service.auth.models import ApiToken
from service.auth.service import Principal, principal_of
from service.console import robot_service as rs
from service.console.models import ConsoleSession
from service.console.ops_service import accuracy_of
from service.db import utcnow
from service.jobs import service as jobs
from service.robots.models import Configuration, RobotRecord
from service.schedules.models import DriftFlag, Schedule
from service.versions import service as versions
from service.versions.models import Alias, ModelVersion

#: How long a sign-in lasts (a shift, with margin); signing in again opens a new session.
SESSION_SECONDS = 10 * 3600
#: The methods' default ``max_iterations`` (calibration/*.py ``_DEFAULTS``), the progress
#: bar's length when a job does not set its own; tests/console checks they agree.
DEFAULT_ITERATIONS = {
    "nonlinear": 50,
    "linear-distance": 30,
    "linear-residue": 30,
    "end-effector": 30,
    "integrated": 30,
}
FLEET_PAGE = 50


def _digest(session_id: str) -> str:
    return hashlib.sha256(session_id.encode()).hexdigest()


@dataclass(frozen=True)
class SignedIn:
    """A signed-in browser: its session row's id, CSRF token and the token's principal."""

    session_id: int
    csrf_token: str
    principal: Principal


def open_session(db: Session, principal: Principal) -> tuple[str, SignedIn]:
    """A new session for ``principal``: (the cookie value, the session).

    Expired sessions are deleted on the way (one indexed delete), so the table
    holds only live sign-ins.
    """
    now = utcnow()
    db.execute(delete(ConsoleSession).where(ConsoleSession.expires_at < now))
    cookie = secrets.token_urlsafe(32)
    row = ConsoleSession(
        session_hash=_digest(cookie),
        token_id=principal.token_id,
        csrf_token=secrets.token_urlsafe(32),
        created_at=now,
        expires_at=now + dt.timedelta(seconds=SESSION_SECONDS),
    )
    db.add(row)
    db.flush()
    return cookie, SignedIn(row.id, row.csrf_token, principal)


def session_of(db: Session, cookie: str | None) -> SignedIn | None:
    """The live session of a cookie value, or None (unknown, expired, token revoked)."""
    if not cookie or len(cookie) > 100:
        return None
    row = db.scalar(
        select(ConsoleSession).where(ConsoleSession.session_hash == _digest(cookie)).limit(1)
    )
    if row is None or row.expires_at < utcnow():
        return None
    principal = principal_of(db.get(ApiToken, row.token_id))
    if principal is None:
        return None
    return SignedIn(row.id, row.csrf_token, principal)


def close_session(db: Session, session_id: int) -> None:
    """Sign out: the session row is deleted, so the cookie is worthless even if kept."""
    db.execute(delete(ConsoleSession).where(ConsoleSession.id == session_id))


def csrf_ok(expected: str, presented: str | None) -> bool:
    """Constant-time check of a presented CSRF token against the expected one."""
    return bool(presented) and hmac.compare_digest(expected.encode(), str(presented).encode())


# ---------------------------------------------------------------- pages


@dataclass(frozen=True)
class FleetRow:
    """One robot on the fleet overview: its current configuration, the deployed and the
    newest version (id, number, method, created_at, job_id), the deployed version's
    accuracy (mm, and on which data), unacknowledged drift alarms, next scheduled run."""

    robot_id: int
    name: str
    configuration_id: int | None
    configuration: str
    deployed: Row[Any] | None
    last_version: Row[Any] | None
    accuracy: tuple[float, str] | None = None
    drift_alarms: int = 0
    next_run: dt.datetime | None = None


_VERSION_COLUMNS = (
    ModelVersion.id,
    ModelVersion.configuration_id,
    ModelVersion.number,
    ModelVersion.method,
    ModelVersion.created_at,
    ModelVersion.job_id,
)


def _per_config(db: Session, cids: list[int]) -> dict[str, dict[int, Any]]:
    """For configurations ``cids``: the deployed version (with its metrics), the newest
    version, the number of unacknowledged drift flags and the next enabled schedule's
    time; one grouped or indexed query each, whatever the page's length."""
    out: dict[str, dict[int, Any]] = {"deployed": {}, "newest": {}, "drift": {}, "next": {}}
    if not cids:
        return out
    for row in db.execute(
        select(*_VERSION_COLUMNS, ModelVersion.metrics_json)
        .join(Alias, Alias.version_id == ModelVersion.id)
        .where(Alias.configuration_id.in_(cids), Alias.name == "deployed")
    ):
        out["deployed"][row.configuration_id] = row
    latest = (
        select(func.max(ModelVersion.id))
        .where(ModelVersion.configuration_id.in_(cids))
        .group_by(ModelVersion.configuration_id)
    )
    for newest in db.execute(select(*_VERSION_COLUMNS).where(ModelVersion.id.in_(latest))):
        out["newest"][newest.configuration_id] = newest
    for cid, n in db.execute(
        select(DriftFlag.configuration_id, func.count(DriftFlag.id))
        .where(DriftFlag.configuration_id.in_(cids), DriftFlag.acknowledged.is_(False))
        .group_by(DriftFlag.configuration_id)
    ):
        out["drift"][cid] = int(n)
    for cid, t in db.execute(
        select(Schedule.configuration_id, func.min(Schedule.next_run_at))
        .where(Schedule.configuration_id.in_(cids), Schedule.enabled.is_(True))
        .group_by(Schedule.configuration_id)
    ):
        out["next"][cid] = t
    return out


def fleet(db: Session, after: int, search: str) -> tuple[list[FleetRow], int | None]:
    """One page of robots (id > ``after``, name containing ``search``) and the next cursor.

    The current configuration is the robots service's rule (newest ``valid_from``, then
    id) as a correlated subquery; with the page's configurations and
    :func:`_per_config`, six queries whatever the page's length (none reads a model or a
    session document).
    """
    q = select(RobotRecord.id, RobotRecord.name, rs.current_config_subquery().label("cid"))
    q = q.where(RobotRecord.id > after)
    if search:
        q = q.where(RobotRecord.name.ilike(rs.like_pattern(search), escape="\\"))
    rows = list(db.execute(q.order_by(RobotRecord.id).limit(FLEET_PAGE + 1)))
    more = len(rows) > FLEET_PAGE
    rows = rows[:FLEET_PAGE]
    cids = [r.cid for r in rows if r.cid is not None]
    configs = {c.id: c for c in rs.config_summaries(db, Configuration.id.in_(cids))} if cids else {}
    per = _per_config(db, cids)
    out = []
    for r in rows:
        c = configs.get(r.cid)
        d = per["deployed"].get(r.cid)
        out.append(
            FleetRow(
                robot_id=r.id,
                name=r.name,
                configuration_id=c.id if c else None,
                configuration=(
                    f"#{c.id} {c.label or 'unlabelled'} ({c.n_legs} legs, {c.n_joints} joints)"
                    if c
                    else "none yet"
                ),
                deployed=d,
                last_version=per["newest"].get(r.cid),
                accuracy=accuracy_of(json.loads(d.metrics_json)) if d is not None else None,
                drift_alarms=per["drift"].get(r.cid, 0),
                next_run=per["next"].get(r.cid),
            )
        )
    return out, (rows[-1].id if more else None)


def iteration_budget(method: str, options: dict[str, Any]) -> int:
    """How many iterations a job may take: its ``max_iterations`` or the method's default."""
    value = options.get("max_iterations")
    if isinstance(value, int) and not isinstance(value, bool) and value > 0:
        return value
    return DEFAULT_ITERATIONS.get(method, 30)


def job_page(db: Session, job_id: int) -> dict[str, Any]:
    """What the job page shows: the job's view plus its iteration budget (404 if unknown)."""
    view = jobs.job_view(db, jobs.get_job(db, job_id))
    view["iteration_budget"] = iteration_budget(view["method"], view["options"])
    return view


def cancel_job(db: Session, job_id: int) -> dict[str, Any]:
    """Cancel through the jobs service (409 when finished), then the job's view."""
    job = jobs.cancel_job(db, job_id)
    db.commit()
    return jobs.job_view(db, job)


def version_page(db: Session, version_id: int) -> dict[str, Any]:
    """A version's summary: metrics before/after, identified parameters, labels (404 if unknown)."""
    v = versions.get_version(db, version_id)
    aliases, tags = versions.version_labels(db, v)
    return {
        "id": v.id,
        "number": v.number,
        "configuration_id": v.configuration_id,
        "method": v.method,
        "created_at": v.created_at,
        "parent_version_id": v.parent_version_id,
        "job_id": v.job_id,
        "aliases": aliases,
        "tags": tags,
        "metrics": json.loads(v.metrics_json),
        "identified": json.loads(v.identified_json),
    }
