"""Console sign-in sessions: an opaque cookie id (stored hashed) per signed-in API token.

Create Date: 2026-12-21 18:20:00

The browser keeps only a random session id in an HttpOnly cookie; the row holds its
SHA-256, the token it was opened with (revoking the token ends the session), the
synchronizer CSRF token and the expiry. Deleting a token deletes its sessions.
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision: str = "0007_console_sessions"
down_revision: str | None = "0006_token_hashing"


def upgrade() -> None:
    op.create_table(
        "console_sessions",
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column("session_hash", sa.String(64), nullable=False),
        sa.Column(
            "token_id",
            sa.Integer(),
            sa.ForeignKey("api_tokens.id", ondelete="CASCADE"),
            nullable=False,
        ),
        sa.Column("csrf_token", sa.String(64), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("expires_at", sa.DateTime(timezone=True), nullable=False),
        sa.UniqueConstraint("session_hash", name="uq_console_sessions_session_hash"),
    )
    op.create_index("ix_console_sessions_token_id", "console_sessions", ["token_id"])
    op.create_index("ix_console_sessions_expires_at", "console_sessions", ["expires_at"])


def downgrade() -> None:
    op.drop_index("ix_console_sessions_expires_at", table_name="console_sessions")
    op.drop_index("ix_console_sessions_token_id", table_name="console_sessions")
    op.drop_table("console_sessions")
