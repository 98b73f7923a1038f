"""API tokens: O(1) lookup key, per-token salt and KDF, kind; no prefix of a chosen secret.

Create Date: 2026-12-21 14:30:00

Tokens issued before this revision keep working: their old unsalted SHA-256
(of 256 random bits) becomes their ``lookup_key`` and verifier (``kdf`` =
``sha256``). Bootstrap rows (name ``bootstrap``, no creator) lose their stored
8-character prefix; their unsalted hash is replaced by a salted scrypt hash on
the next start with the same ``PARCAL_BOOTSTRAP_TOKEN`` (see
``service.auth.authn.install_bootstrap``). Downgrading keeps the rows, but
tokens issued after this revision stop working under the old code.
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision: str = "0006_token_hashing"
down_revision: str | None = "0005_schedule_collections"


def upgrade() -> None:
    with op.batch_alter_table("api_tokens", schema=None) as batch_op:
        batch_op.add_column(
            sa.Column("kind", sa.String(20), nullable=False, server_default="generated")
        )
        batch_op.add_column(sa.Column("lookup_key", sa.String(64), nullable=True))
        batch_op.add_column(
            sa.Column("kdf", sa.String(20), nullable=False, server_default="sha256")
        )
        batch_op.add_column(sa.Column("salt", sa.String(64), nullable=True))
        batch_op.alter_column(
            "prefix", existing_type=sa.String(16), type_=sa.String(32), nullable=True
        )
    op.execute("UPDATE api_tokens SET lookup_key = token_hash, kdf = 'sha256'")
    op.execute(
        "UPDATE api_tokens SET kind = 'bootstrap', prefix = NULL "
        "WHERE name = 'bootstrap' AND created_by_id IS NULL"
    )
    with op.batch_alter_table("api_tokens", schema=None) as batch_op:
        batch_op.alter_column("lookup_key", existing_type=sa.String(64), nullable=False)
        batch_op.create_unique_constraint("uq_api_tokens_lookup_key", ["lookup_key"])


def downgrade() -> None:
    op.execute("UPDATE api_tokens SET prefix = '' WHERE prefix IS NULL")
    with op.batch_alter_table("api_tokens", schema=None) as batch_op:
        batch_op.drop_constraint("uq_api_tokens_lookup_key", type_="unique")
        batch_op.alter_column(
            "prefix", existing_type=sa.String(32), type_=sa.String(16), nullable=False
        )
        batch_op.drop_column("salt")
        batch_op.drop_column("kdf")
        batch_op.drop_column("lookup_key")
        batch_op.drop_column("kind")
