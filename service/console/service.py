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

from sqlalchemy import delete, func, select
from sqlalchemy.orm import Session

from service.auth.models import ApiToken
from service.auth.service import Principal, principal_of
from service.console.models import ConsoleSession
from service.db import utcnow
from service.jobs import service as jobs
from service.robots import service as robots
from service.robots.models import Configuration, RobotRecord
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
    """One robot on the fleet overview."""

    robot_id: int
    name: str
    configuration_id: int | None
    configuration: str
    deployed: ModelVersion | None
    last_version: ModelVersion | None


def fleet(db: Session, after: int, search: str) -> tuple[list[FleetRow], int | None]:
    """One page of robots (id > ``after``, name containing ``search``) and the next cursor.

    The current configuration is the robots service's rule
    (:func:`service.robots.service.current_configuration_id`, two indexed queries per
    robot); the deployed versions and the newest versions of the page's configurations
    take one query each, whatever the page's length.
    """
    q = select(RobotRecord).where(RobotRecord.id > after)
    if search:
        pattern = "%" + search.replace("\\", "\\\\").replace("%", r"\%").replace("_", r"\_") + "%"
        q = q.where(RobotRecord.name.ilike(pattern, escape="\\"))
    rows = list(db.scalars(q.order_by(RobotRecord.id).limit(FLEET_PAGE + 1)))
    more = len(rows) > FLEET_PAGE
    rows = rows[:FLEET_PAGE]
    configs: dict[int, Configuration] = {}
    for r in rows:  # the current configuration is the robots service's rule
        cid = robots.current_configuration_id(db, r.id)
        if cid is not None:
            configs[r.id] = robots.get_configuration(db, cid)
    cids = [c.id for c in configs.values()]
    deployed: dict[int, ModelVersion] = {}
    newest: dict[int, ModelVersion] = {}
    if cids:
        for alias, version in db.execute(
            select(Alias, ModelVersion)
            .join(ModelVersion, ModelVersion.id == Alias.version_id)
            .where(Alias.configuration_id.in_(cids), Alias.name == "deployed")
        ):
            deployed[alias.configuration_id] = version
        latest = (
            select(func.max(ModelVersion.id))
            .where(ModelVersion.configuration_id.in_(cids))
            .group_by(ModelVersion.configuration_id)
        )
        for v in db.scalars(select(ModelVersion).where(ModelVersion.id.in_(latest))):
            newest[v.configuration_id] = v
    out = []
    for r in rows:
        c = configs.get(r.id)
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
                deployed=deployed.get(c.id) if c else None,
                last_version=newest.get(c.id) if c else None,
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
