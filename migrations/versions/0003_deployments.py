"""Deployments through the PowerCube gateway: push outcome columns; collection jobs.

Create Date: 2026-12-14 05:10:00
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

from migrations._columns import run_times

revision: str = "0003_deployments"
down_revision: str | None = "0002"

TS = sa.DateTime(timezone=True)

#: Columns added to ``deployments`` (all nullable or with a server default, so
#: rows written before this revision stay valid).
_DEPLOYMENT_COLUMNS = (
    ("attempts", sa.Integer(), {"nullable": False, "server_default": "0"}),
    ("tries", sa.Integer(), {"nullable": False, "server_default": "0"}),
    ("nack_reason", sa.String(length=32), {"nullable": True}),
    ("model_hash", sa.String(length=64), {"nullable": True}),
    ("active_hash", sa.String(length=64), {"nullable": True}),
    ("previous_hash", sa.String(length=64), {"nullable": True}),
    ("transfer_id", sa.BigInteger(), {"nullable": True}),
    ("version_label", sa.String(length=100), {"nullable": True}),
    ("move_alias", sa.Boolean(), {"nullable": False, "server_default": sa.true()}),
    ("lease_owner", sa.String(length=200), {"nullable": True}),
    ("lease_expires_at", TS, {"nullable": True}),
    ("started_at", TS, {"nullable": True}),
    ("finished_at", TS, {"nullable": True}),
    ("outcome_json", sa.Text(), {"nullable": False, "server_default": "{}"}),
)


def upgrade() -> None:
    with op.batch_alter_table("deployments", schema=None) as batch_op:
        for name, type_, kw in _DEPLOYMENT_COLUMNS:
            batch_op.add_column(sa.Column(name, type_, **kw))
        batch_op.create_index("ix_deployments_status", ["status"], unique=False)

    op.create_table(
        "collections",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("configuration_id", sa.Integer(), nullable=False),
        sa.Column("controller", sa.String(length=200), nullable=False),
        sa.Column("status", sa.String(length=20), nullable=False),
        sa.Column("plan_json", sa.Text(), nullable=False),
        sa.Column("plan_source", sa.String(length=20), nullable=False),
        sa.Column("n_poses", sa.Integer(), nullable=False),
        sa.Column("session_id", sa.Integer(), nullable=True),
        sa.Column("detail", sa.Text(), nullable=False),
        sa.Column("tries", sa.Integer(), nullable=False, server_default="0"),
        sa.Column("lease_owner", sa.String(length=200), nullable=True),
        sa.Column("lease_expires_at", TS, nullable=True),
        sa.Column("created_at", TS, nullable=False),
        sa.Column("created_by_id", sa.Integer(), nullable=True),
        *run_times(),
        sa.ForeignKeyConstraint(["configuration_id"], ["configurations.id"]),
        sa.ForeignKeyConstraint(["session_id"], ["measurement_sessions.id"]),
        sa.ForeignKeyConstraint(["created_by_id"], ["api_tokens.id"]),
        sa.PrimaryKeyConstraint("id"),
    )
    with op.batch_alter_table("collections", schema=None) as batch_op:
        batch_op.create_index("ix_collections_configuration_id", ["configuration_id"], unique=False)
        batch_op.create_index("ix_collections_status", ["status"], unique=False)


def downgrade() -> None:
    with op.batch_alter_table("collections", schema=None) as batch_op:
        batch_op.drop_index("ix_collections_status")
        batch_op.drop_index("ix_collections_configuration_id")
    op.drop_table("collections")
    with op.batch_alter_table("deployments", schema=None) as batch_op:
        batch_op.drop_index("ix_deployments_status")
        for name, _, _ in reversed(_DEPLOYMENT_COLUMNS):
            batch_op.drop_column(name)
