"""Console sign-in sessions (migration 0007_console_sessions)."""

from __future__ import annotations

import datetime as dt

from sqlalchemy import ForeignKey, String, UniqueConstraint
from sqlalchemy.orm import Mapped, mapped_column

from service.db import Base, Created, IntPk, UTCDateTime


class ConsoleSession(Base):
    """One signed-in browser: the SHA-256 of its cookie's random id, never the id itself.

    ``token_id`` is the API token the person signed in with: its role (read on every
    request, so a revoked token or a changed role applies at once) decides what the
    console offers. ``csrf_token`` is the synchronizer token every state-changing
    form or request of this session must carry.
    """

    __tablename__ = "console_sessions"
    __table_args__ = (UniqueConstraint("session_hash", name="uq_console_sessions_session_hash"),)

    id: Mapped[IntPk]
    session_hash: Mapped[str] = mapped_column(String(64))
    token_id: Mapped[int] = mapped_column(
        ForeignKey("api_tokens.id", ondelete="CASCADE"), index=True
    )
    csrf_token: Mapped[str] = mapped_column(String(64))
    created_at: Mapped[Created]
    expires_at: Mapped[dt.datetime] = mapped_column(UTCDateTime, index=True)
