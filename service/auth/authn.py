"""Request authentication: the token cache, the bootstrap token and the failed-auth limiter.

* A presented token is first looked up in the in-process cache (a dict keyed by
  the token's SHA-256, in memory only): a hit costs no database work.
* Otherwise, a client address whose failure bucket is empty gets 429 with
  ``Retry-After`` (:class:`FailureLimiter`), before any other work.
* A token that is neither the bootstrap token (compared in constant time with
  its digest, kept in memory since the start) nor well formed
  (``pcl_<public id>_<secret>``, or a pre-0006 ``pcl_<43 chars>``) is refused
  without a database lookup. A well-formed one costs one indexed query by its
  lookup key (:func:`service.auth.service.lookup`).
* Every refused token takes one unit from its client address's bucket.

The bootstrap token (``PARCAL_BOOTSTRAP_TOKEN``) is installed by
:func:`install_bootstrap` when the app is created; see its docstring for the
semantics.
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import math
import secrets
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from sqlalchemy import select, text
from sqlalchemy.orm import Session

from service.auth.models import ApiToken, Role
from service.auth.service import (
    MAX_TOKEN_CHARS,
    Principal,
    count_active_admins,
    is_legacy_token,
    lookup,
    new_salt,
    principal_of,
    scrypt_secret,
    split_token,
    verify_row,
)
from service.db import utcnow
from service.problems import Problem

log = logging.getLogger("parcal.auth")

_BOOTSTRAP_LOCK = 7_272_748  # pg advisory lock id: one bootstrap install at a time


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


class FailureLimiter:
    """A token bucket of failed authentications per client address.

    Each address starts with ``burst`` units; a refused token takes one, and
    units come back at ``rate`` per second. With an empty bucket, requests that
    need a token check get 429 until a unit is back (``retry_after``).
    ``burst = 0`` turns the limiter off.
    """

    MAX_ADDRESSES = 10_000

    def __init__(
        self, burst: int, rate: float, clock: Callable[[], float] = time.monotonic
    ) -> None:
        self.burst = burst
        self.rate = rate
        self.clock = clock
        self._buckets: dict[str, tuple[float, float]] = {}  # address -> (units, at)
        self._lock = threading.Lock()

    def _units(self, address: str, now: float) -> float:
        units, at = self._buckets.get(address, (float(self.burst), now))
        return min(float(self.burst), units + (now - at) * self.rate)

    def retry_after(self, address: str) -> float | None:
        """None if ``address`` may try a token now, else seconds until it may."""
        if self.burst <= 0:
            return None
        now = self.clock()
        with self._lock:
            units = self._units(address, now)
        if units >= 1.0:
            return None
        return (1.0 - units) / self.rate if self.rate > 0 else 3600.0

    def failed(self, address: str) -> None:
        if self.burst <= 0:
            return
        now = self.clock()
        with self._lock:
            if len(self._buckets) >= self.MAX_ADDRESSES:
                full = [a for a in self._buckets if self._units(a, now) >= self.burst]
                for a in full:
                    del self._buckets[a]
                if len(self._buckets) >= self.MAX_ADDRESSES:
                    self._buckets.clear()
            self._buckets[address] = (max(0.0, self._units(address, now) - 1.0), now)


def too_many(retry_after: float) -> Problem:
    seconds = max(1, math.ceil(retry_after))
    return Problem(
        429,
        "Too many requests",
        f"too many failed authentications from this address; retry in {seconds} s",
        slug="too-many-requests",
        errors=[{"field": "Authorization", "reason": "too many failed authentications"}],
        headers={"Retry-After": str(seconds)},
    )


@dataclass(frozen=True)
class Bootstrap:
    """The bootstrap token as this process knows it: a digest in memory and its row id."""

    digest: bytes
    token_id: int


class Authenticator:
    """Token checks of one app: cache, bootstrap, limiter (``app.state.auth``)."""

    def __init__(self, cache: TokenCache, limiter: FailureLimiter) -> None:
        self.cache = cache
        self.limiter = limiter
        self.bootstrap: Bootstrap | None = None
        # compared when no bootstrap is installed, so that the work does not depend on it
        self._no_bootstrap = secrets.token_bytes(32)

    def set_bootstrap(self, token: str, token_id: int | None) -> None:
        if token_id is None:
            self.bootstrap = None
        else:
            self.bootstrap = Bootstrap(hashlib.sha256(token.encode()).digest(), token_id)

    def is_bootstrap(self, token: str) -> bool:
        digest = hashlib.sha256(token.encode()).digest()
        boot = self.bootstrap
        return hmac.compare_digest(digest, boot.digest if boot else self._no_bootstrap)

    def well_formed(self, token: str) -> bool:
        """Worth a database lookup: the bootstrap token or a ``pcl_`` token's shape."""
        if len(token) > MAX_TOKEN_CHARS:
            return False
        return self.is_bootstrap(token) or split_token(token) is not None or is_legacy_token(token)

    def verify(self, db: Session, token: str) -> Principal | None:
        """The principal of ``token`` (one indexed query), or None."""
        boot = self.bootstrap
        if boot is not None and self.is_bootstrap(token):
            return principal_of(db.get(ApiToken, boot.token_id))
        return lookup(db, token)


def install_bootstrap(db: Session, token: str) -> int | None:
    """Install ``PARCAL_BOOTSTRAP_TOKEN``; the id of its active admin row, or None.

    Semantics (on every start with the variable set):

    * a bootstrap row whose salted hash matches and that is active is used as is;
    * a row from before migration 0006 (unsalted SHA-256) that matches is re-hashed
      with scrypt and a new salt, and gets a random lookup key;
    * a matching row that was revoked stays revoked, unless no active admin token
      exists at all: then the token is installed again as a new admin row (the way
      back in after every admin token was lost);
    * a token that matches no bootstrap row is installed as a new admin row.

    Concurrent starts are serialised (PostgreSQL advisory lock; SQLite's write
    transactions are ``BEGIN IMMEDIATE``).
    """
    if db.get_bind().dialect.name == "postgresql":
        db.execute(text(f"SELECT pg_advisory_xact_lock({_BOOTSTRAP_LOCK})"))
    rows = list(
        db.scalars(select(ApiToken).where(ApiToken.kind == "bootstrap").order_by(ApiToken.id))
    )
    matches = [r for r in rows if verify_row(r, token)]
    active = [r for r in matches if r.revoked_at is None]
    for r in matches:
        if r.kdf == "sha256":  # pre-0006: salt and stretch it now that we know the secret
            r.salt = new_salt()
            r.token_hash = scrypt_secret(token, r.salt)
            r.kdf = "scrypt"
            r.lookup_key = "boot_" + secrets.token_hex(16)
            r.prefix = None
    db.flush()
    if active:
        return active[0].id
    if matches and count_active_admins(db) > 0:
        log.warning(
            "PARCAL_BOOTSTRAP_TOKEN matches a revoked token; it stays revoked "
            "(other admin tokens exist)"
        )
        return None
    if matches:
        log.warning(
            "no active admin token: PARCAL_BOOTSTRAP_TOKEN is installed again as an admin token"
        )
    salt = new_salt()
    row = ApiToken(
        name="bootstrap",
        role=Role.admin.name,
        kind="bootstrap",
        lookup_key="boot_" + secrets.token_hex(16),
        kdf="scrypt",
        salt=salt,
        token_hash=scrypt_secret(token, salt),
        prefix=None,
        created_at=utcnow(),
    )
    db.add(row)
    db.flush()
    return row.id
