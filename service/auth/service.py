"""Token issue, hashing, revocation and the token view.

Generated tokens look like ``pcl_<public id>_<secret>``: 16 hex characters of a
random public id (the O(1) lookup key, and what lists show as ``prefix``) and 43
URL-safe characters of secret (32 random bytes). Only an HMAC-SHA256 of the
secret, keyed by a per-token random salt, is stored; the secret is shown once.

A bootstrap token (``PARCAL_BOOTSTRAP_TOKEN``) is chosen by a person and may be
guessable, so it is stored as a salted scrypt hash, and no part of it is stored
in clear (see :mod:`service.auth.authn` for how it is found and installed).
Verification always ends in a constant-time comparison
(:func:`hmac.compare_digest`).
"""

from __future__ import annotations

import hashlib
import hmac
import re
import secrets
from dataclasses import dataclass
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from service.auth.models import ApiToken, Role
from service.auth.schemas import TokenOut
from service.common.schemas import answer
from service.db import utcnow
from service.problems import Problem, conflict, not_found

TOKEN_PREFIX = "pcl_"
#: ``pcl_<16 hex: public id>_<43 URL-safe: secret>`` (tokens issued since migration 0006)
TOKEN_RE = re.compile(r"pcl_([0-9a-f]{16})_([A-Za-z0-9_-]{43})")
#: ``pcl_<43 URL-safe>``: tokens issued before migration 0006 (unsalted SHA-256 rows)
LEGACY_TOKEN_RE = re.compile(r"pcl_[A-Za-z0-9_-]{43}")
#: Longer Authorization values are refused without any work.
MAX_TOKEN_CHARS = 512
#: scrypt cost for person-chosen secrets: N = 2**14, r = 8 (16 MiB, ~50 ms), computed
#: only when the service starts (the bootstrap row is then found by its id).
SCRYPT_N, SCRYPT_R, SCRYPT_P = 2**14, 8, 1


@dataclass(frozen=True)
class Principal:
    """Who is calling: the token's id, name and role."""

    token_id: int
    name: str
    role: Role

    def allows(self, needed: Role) -> bool:
        return self.role >= needed


def hash_token(token: str) -> str:
    """SHA-256 of a whole token: an in-memory cache key only, never stored."""
    return hashlib.sha256(token.encode()).hexdigest()


def new_token() -> str:
    """A fresh token ``pcl_<public id>_<secret>``."""
    return f"{TOKEN_PREFIX}{secrets.token_hex(8)}_{secrets.token_urlsafe(32)}"


def split_token(token: str) -> tuple[str, str] | None:
    """(public id, secret) of a generated token, or None if it is not one."""
    m = TOKEN_RE.fullmatch(token)
    return (m.group(1), m.group(2)) if m else None


def is_legacy_token(token: str) -> bool:
    return LEGACY_TOKEN_RE.fullmatch(token) is not None


def hmac_secret(secret: str, salt_hex: str) -> str:
    return hmac.new(bytes.fromhex(salt_hex), secret.encode(), hashlib.sha256).hexdigest()


def scrypt_secret(secret: str, salt_hex: str) -> str:
    return hashlib.scrypt(
        secret.encode(),
        salt=bytes.fromhex(salt_hex),
        n=SCRYPT_N,
        r=SCRYPT_R,
        p=SCRYPT_P,
        dklen=32,
    ).hex()


def new_salt() -> str:
    return secrets.token_hex(16)


def verify_row(row: ApiToken, secret: str) -> bool:
    """Does ``secret`` (the secret part, or the whole token for bootstrap/legacy) match?"""
    if row.kdf == "hmac-sha256" and row.salt:
        computed = hmac_secret(secret, row.salt)
    elif row.kdf == "scrypt" and row.salt:
        computed = scrypt_secret(secret, row.salt)
    elif row.kdf == "sha256":
        computed = hash_token(secret)
    else:
        return False
    return hmac.compare_digest(computed, row.token_hash)


def principal_of(row: ApiToken | None) -> Principal | None:
    if row is None or row.revoked_at is not None:
        return None
    return Principal(row.id, row.name, Role[row.role])


_DUMMY_SALT = "00" * 16


def lookup(db: Session, token: str) -> Principal | None:
    """The principal of an active generated (or pre-0006) token, or None.

    One indexed query by the lookup key; the verifier is compared in constant
    time. A bootstrap token is not found here (see :mod:`service.auth.authn`).
    """
    parts = split_token(token)
    if parts is not None:
        public_id, secret = parts
        row = db.scalar(select(ApiToken).where(ApiToken.lookup_key == public_id))
        if row is None or row.kind != "generated":
            hmac_secret(secret, _DUMMY_SALT)  # the same work as a wrong secret
            return None
        return principal_of(row) if verify_row(row, secret) else None
    if is_legacy_token(token):
        h = hash_token(token)
        row = db.scalar(select(ApiToken).where(ApiToken.lookup_key == h))
        if row is None or row.kdf != "sha256" or not hmac.compare_digest(row.token_hash, h):
            return None
        return principal_of(row)
    return None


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
    token = new_token()
    parts = split_token(token)
    assert parts is not None
    public_id, secret = parts
    salt = new_salt()
    row = ApiToken(
        name=name,
        role=role.name,
        kind="generated",
        lookup_key=public_id,
        kdf="hmac-sha256",
        salt=salt,
        token_hash=hmac_secret(secret, salt),
        prefix=f"{TOKEN_PREFIX}{public_id}",
        created_by_id=created_by.token_id,
    )
    db.add(row)
    db.flush()
    return row, token


def active_admins(db: Session, *, for_update: bool = False) -> list[int]:
    """Ids of the active admin tokens (locked with ``for_update`` on PostgreSQL)."""
    q = select(ApiToken.id).where(ApiToken.role == Role.admin.name, ApiToken.revoked_at.is_(None))
    if for_update:
        q = q.with_for_update()
    return list(db.scalars(q.order_by(ApiToken.id)))


def count_active_admins(db: Session) -> int:
    return int(
        db.scalar(
            select(func.count())
            .select_from(ApiToken)
            .where(ApiToken.role == Role.admin.name, ApiToken.revoked_at.is_(None))
        )
        or 0
    )


def revoke_token(db: Session, token_id: int) -> ApiToken:
    """Revoke a token; the last active admin token cannot be revoked (409 ``last-admin``)."""
    row = db.get(ApiToken, token_id)
    if row is None:
        raise not_found("token", token_id)
    if row.revoked_at is not None:
        raise conflict(f"token {token_id} is already revoked")
    if row.role == Role.admin.name:
        admins = active_admins(db, for_update=True)  # serialises concurrent admin revokes
        if admins == [row.id]:
            raise Problem(
                409,
                "Conflict",
                f"token {token_id} is the last active admin token; create another admin "
                "token before revoking this one",
                slug="last-admin",
                errors=[{"field": "token_id", "reason": "last active admin token"}],
                reason="last-admin",
            )
    row.revoked_at = utcnow()
    db.flush()
    return row


def token_view(row: ApiToken) -> dict[str, Any]:
    """The API's JSON of a token (:class:`TokenOut`; never its secret)."""
    return answer(TokenOut, row, created_by=row.created_by_id)
