"""Idempotency-Key for the POSTs that start work: the stored first response and its replay.

A client that retries a POST with the same ``Idempotency-Key`` (per token) gets
the first response again (``Idempotent-Replayed: true``) instead of a second
job, session, version or deployment. The record is written in the same
transaction as the work it describes, so either both exist or neither does.
The same key with a different request (method, path, body) is a 409.

A view uses one :class:`IdempotentPost`::

    idem = IdempotentPost(db, request, who.token_id, idempotency_key, body)
    if (replay := idem.replay()) is not None:
        return replay
    ...  # the work
    idem.store(202, dumps(out), location)
    db.commit()
"""

from __future__ import annotations

import datetime as dt
import hashlib
from typing import Any

from fastapi import Request
from sqlalchemy import ForeignKey, Integer, String, Text, UniqueConstraint, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Mapped, Session, mapped_column
from starlette.responses import Response

from service.common.jsonutil import RawJSON, canonical_hash
from service.db import Base, UTCDateTime, utcnow
from service.problems import Problem

__all__ = ["MAX_KEY_LENGTH", "IdempotencyRecord", "IdempotentPost", "request_fingerprint"]

MAX_KEY_LENGTH = 200


class IdempotencyRecord(Base):
    """The first response to a POST with an Idempotency-Key, replayed on retries."""

    __tablename__ = "idempotency_keys"
    __table_args__ = (UniqueConstraint("token_id", "key", name="uq_idempotency_token_key"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    token_id: Mapped[int] = mapped_column(ForeignKey("api_tokens.id"))
    key: Mapped[str] = mapped_column(String(200))
    method: Mapped[str] = mapped_column(String(10))
    path: Mapped[str] = mapped_column(String(500))
    request_hash: Mapped[str] = mapped_column(String(64))
    status_code: Mapped[int] = mapped_column(Integer)
    response_body: Mapped[str] = mapped_column(Text)
    location: Mapped[str | None] = mapped_column(String(500), nullable=True)
    created_at: Mapped[dt.datetime] = mapped_column(UTCDateTime, default=utcnow)


def request_fingerprint(request: Request, body: bytes) -> str:
    """SHA-256 (hex) of method, path and ``body``: what makes two requests "the same"."""
    h = hashlib.sha256()
    h.update(request.method.encode())
    h.update(b"\0")
    h.update(request.url.path.encode())
    h.update(b"\0")
    h.update(body)
    return h.hexdigest()


class IdempotentPost:
    """The Idempotency-Key handling of one POST: :meth:`replay` first, :meth:`store` last.

    Parameters
    ----------
    db : Session
        The request's session; :meth:`store` adds the record to its transaction.
    request : Request
    token_id : int
        The caller's token (keys are per token).
    key : str or None
        The ``Idempotency-Key`` header; None or empty turns both steps into no-ops.
    body : Any
        What identifies the request besides method and path: raw ``bytes`` as
        received, or a parsed JSON value (fingerprinted by its canonical hash, so
        key order and spacing do not matter).
    """

    def __init__(
        self, db: Session, request: Request, token_id: int, key: str | None, body: Any
    ) -> None:
        self.db, self.request, self.token_id, self.key = db, request, token_id, key
        raw = body if isinstance(body, bytes) else canonical_hash(body).encode()
        self.fingerprint = request_fingerprint(request, raw)

    @classmethod
    def with_fingerprint(
        cls, db: Session, request: Request, token_id: int, key: str | None, fingerprint: str
    ) -> IdempotentPost:
        """The same, for a caller that computed :func:`request_fingerprint` itself."""
        post = cls(db, request, token_id, key, b"")
        post.fingerprint = fingerprint
        return post

    def replay(self) -> Response | None:
        """The stored response if this request was seen before under the key, else None.

        Raises a 400 problem for a key longer than :data:`MAX_KEY_LENGTH` and a 409
        when the key was used for a different request.
        """
        if not self.key:
            return None
        if len(self.key) > MAX_KEY_LENGTH:
            raise Problem(
                400,
                "Bad request",
                f"Idempotency-Key: at most {MAX_KEY_LENGTH} characters",
                slug="bad-request",
                errors=[
                    {
                        "field": "header.Idempotency-Key",
                        "reason": f"at most {MAX_KEY_LENGTH} characters",
                    }
                ],
            )
        rec = self.db.scalar(
            select(IdempotencyRecord).where(
                IdempotencyRecord.token_id == self.token_id, IdempotencyRecord.key == self.key
            )
        )
        if rec is None:
            return None
        if rec.request_hash != self.fingerprint or rec.path != self.request.url.path:
            raise Problem(
                409,
                "Conflict",
                "Idempotency-Key was already used for a different request",
                slug="idempotency-key-reused",
                errors=[
                    {"field": "header.Idempotency-Key", "reason": "reused with another request"}
                ],
            )
        headers = {"Idempotent-Replayed": "true"}
        if rec.location:
            headers["Location"] = rec.location
        return RawJSON(rec.response_body, status_code=rec.status_code, headers=headers)

    def store(self, status_code: int, body: str, location: str | None = None) -> None:
        """Remember the response ``body`` (JSON text) in the caller's transaction.

        A concurrent request with the same key that stored first makes this a 409
        (the unique (token, key) constraint), and the caller's work rolls back with it.
        """
        if not self.key:
            return
        self.db.add(
            IdempotencyRecord(
                token_id=self.token_id,
                key=self.key,
                method=self.request.method,
                path=self.request.url.path,
                request_hash=self.fingerprint,
                status_code=status_code,
                response_body=body,
                location=location,
            )
        )
        try:
            self.db.flush()
        except IntegrityError:  # a concurrent request with the same key won the race
            raise Problem(
                409,
                "Conflict",
                "a request with this Idempotency-Key is already being processed",
                slug="idempotency-key-in-use",
            ) from None
