"""Token issue, verification (SHA-256 hashes, short in-process cache) and bootstrap.

Tokens are 32 random bytes (``secrets.token_urlsafe``), so a plain SHA-256
is a sufficient one-way hash (no password stretching needed: there is nothing
to brute-force); only the hash and an 8-character prefix for display are stored.
"""

from __future__ import annotations

import hashlib
import secrets
import threading
import time
from dataclasses import dataclass

from sqlalchemy import select
from sqlalchemy.orm import Session

from service.auth.models import ApiToken, Role
from service.db import utcnow
from service.problems import Problem, conflict, not_found

TOKEN_PREFIX = "pcl_"


@dataclass(frozen=True)
class Principal:
    """Who is calling: the token's id, name and role."""

    token_id: int
    name: str
    role: Role

    def allows(self, needed: Role) -> bool:
        return self.role >= needed


def hash_token(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


def new_token() -> str:
    return TOKEN_PREFIX + secrets.token_urlsafe(32)


def parse_role(value: str) -> Role:
    try:
        return Role[value]
    except KeyError:
        raise Problem(
            422,
            "Invalid input",
            f"role: must be one of {', '.join(r.name for r in Role)}",
            slug="invalid-input",
            errors=[{"field": "role", "reason": f"unknown role {value!r}"}],
        ) from None


class TokenCache:
    """Verified tokens for ``ttl`` seconds, so that hot GETs skip the lookup."""

    def __init__(self, ttl: float) -> None:
        self.ttl = ttl
        self._data: dict[str, tuple[Principal, float]] = {}
        self._lock = threading.Lock()

    def get(self, token_hash: str) -> Principal | None:
        hit = self._data.get(token_hash)
        if hit is None or hit[1] < time.monotonic():
            return None
        return hit[0]

    def put(self, token_hash: str, principal: Principal) -> None:
        if self.ttl <= 0:
            return
        with self._lock:
            if len(self._data) > 10_000:
                self._data.clear()
            self._data[token_hash] = (principal, time.monotonic() + self.ttl)

    def clear(self) -> None:
        with self._lock:
            self._data.clear()


def lookup(db: Session, token: str) -> Principal | None:
    """The principal of an active token, or None."""
    row = db.scalar(select(ApiToken).where(ApiToken.token_hash == hash_token(token)))
    if row is None or row.revoked_at is not None:
        return None
    return Principal(row.id, row.name, Role[row.role])


def ensure_bootstrap(db: Session, token: str) -> bool:
    """Store the bootstrap admin token unless its hash is already known (even if revoked).

    Returns True if it was inserted. A revoked bootstrap token stays revoked.
    """
    h = hash_token(token)
    if db.scalar(select(ApiToken.id).where(ApiToken.token_hash == h)) is not None:
        return False
    db.add(ApiToken(name="bootstrap", role=Role.admin.name, token_hash=h, prefix=token[:8]))
    db.flush()
    return True


def create_token(db: Session, name: str, role: Role, created_by: Principal) -> tuple[ApiToken, str]:
    """A new token; the secret is returned once and never stored."""
    if not name.strip():
        raise Problem(
            422,
            "Invalid input",
            "name: must not be empty",
            slug="invalid-input",
            errors=[{"field": "name", "reason": "must not be empty"}],
        )
    secret = new_token()
    row = ApiToken(
        name=name,
        role=role.name,
        token_hash=hash_token(secret),
        prefix=secret[:8],
        created_by_id=created_by.token_id,
    )
    db.add(row)
    db.flush()
    return row, secret


def revoke_token(db: Session, token_id: int) -> ApiToken:
    row = db.get(ApiToken, token_id)
    if row is None:
        raise not_found("token", token_id)
    if row.revoked_at is not None:
        raise conflict(f"token {token_id} is already revoked")
    row.revoked_at = utcnow()
    db.flush()
    return row


def token_view(row: ApiToken) -> dict[str, object]:
    return {
        "id": row.id,
        "name": row.name,
        "role": row.role,
        "prefix": row.prefix,
        "created_at": row.created_at.isoformat(),
        "created_by": row.created_by_id,
        "revoked_at": row.revoked_at.isoformat() if row.revoked_at else None,
    }
