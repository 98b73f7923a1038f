"""Schedules with source 'gateway': a run waits for its collection, then starts the job.

Create Date: 2026-12-14 05:30:00
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision: str = "0005_schedule_collections"
down_revision: str | None = "0004_workflows"


def upgrade() -> None:
    with op.batch_alter_table("schedule_runs", schema=None) as batch_op:
        batch_op.add_column(sa.Column("collection_id", sa.Integer(), nullable=True))
        batch_op.create_foreign_key(
            "fk_schedule_runs_collection", "collections", ["collection_id"], ["id"]
        )


def downgrade() -> None:
    with op.batch_alter_table("schedule_runs", schema=None) as batch_op:
        batch_op.drop_constraint("fk_schedule_runs_collection", type_="foreignkey")
        batch_op.drop_column("collection_id")
