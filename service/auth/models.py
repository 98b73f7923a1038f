"""API tokens (salted hashes, never the secret) and their roles.

Columns (migration 0006_token_hashing):

* ``lookup_key``: how a presented token finds its row in O(1) without revealing
  anything about its secret. For generated tokens ``pcl_<public id>_<secret>`` it
  is the random public id; for a bootstrap token (chosen by a person) it is a
  random key that is never derived from the token (the bootstrap row is found by
  its id, remembered when the service starts); for tokens issued before 0006 it
  is their old unsalted SHA-256 (their secrets are 256 random bits, so that hash
  cannot be inverted).
* ``kdf`` / ``salt`` / ``token_hash``: the verifier. ``hmac-sha256`` (generated
  tokens: HMAC-SHA256 of the secret part keyed by a per-token random salt),
  ``scrypt`` (bootstrap tokens: scrypt with a per-token salt, because a person may
  choose a guessable secret), ``sha256`` (tokens from before 0006, random secrets).
* ``kind``: ``generated`` (POST /tokens) or ``bootstrap`` (PARCAL_BOOTSTRAP_TOKEN,
  or the admin token ``parcal serve`` makes on its first start).
* ``prefix``: what lists show to tell tokens apart: ``pcl_<public id>`` for
  generated tokens (the public id is not part of the secret), NULL for bootstrap
  tokens (a prefix of a chosen secret would give part of it away).
"""

from __future__ import annotations

import enum

from sqlalchemy import String, UniqueConstraint
from sqlalchemy.orm import Mapped, mapped_column

from service.db import Base, Created, CreatedBy, IntPk, MaybeTime


class Role(enum.IntEnum):
    """Roles, each including the rights of the ones below it."""

    viewer = 1
    operator = 2
    deployer = 3
    admin = 4


class ApiToken(Base):
    __tablename__ = "api_tokens"
    __table_args__ = (UniqueConstraint("lookup_key", name="uq_api_tokens_lookup_key"),)

    id: Mapped[IntPk]
    name: Mapped[str] = mapped_column(String(200))
    role: Mapped[str] = mapped_column(String(20))
    kind: Mapped[str] = mapped_column(String(20), default="generated")
    lookup_key: Mapped[str] = mapped_column(String(64))
    kdf: Mapped[str] = mapped_column(String(20))
    salt: Mapped[str | None] = mapped_column(String(64), nullable=True)
    token_hash: Mapped[str] = mapped_column(String(64), unique=True)
    prefix: Mapped[str | None] = mapped_column(String(32), nullable=True)
    created_at: Mapped[Created]
    created_by_id: Mapped[CreatedBy]
    revoked_at: Mapped[MaybeTime]
