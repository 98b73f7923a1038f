"""Factory reconfiguration workflows: the workflow and its recorded steps.

Create Date: 2026-12-14 05:25:00
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

from migrations._columns import TS, id_table, ref_column, run_times

revision: str = "0004_workflows"
down_revision: str | None = "0003_deployments"


def upgrade() -> None:
    id_table(
        "workflows",
        sa.Column("kind", sa.String(32), nullable=False),
        ref_column("robot_id", "robots.id"),
        sa.Column("status", sa.String(20), nullable=False),
        sa.Column("current_step", sa.String(40), nullable=True),
        sa.Column("params_json", sa.Text(), nullable=False),
        sa.Column("result_json", sa.Text(), nullable=False),
        sa.Column("error", sa.Text(), nullable=True),
        sa.Column("lease_owner", sa.String(200), nullable=True),
        sa.Column("lease_expires_at", TS, nullable=True),
        ref_column("created_by_id", "api_tokens.id", nullable=True),
        sa.Column("created_at", TS, nullable=False),
        sa.Column("updated_at", TS, nullable=False),
    )
    op.create_index("ix_workflows_robot_id", "workflows", ["robot_id"])
    op.create_index("ix_workflows_status", "workflows", ["status"])
    id_table(
        "workflow_steps",
        ref_column("workflow_id", "workflows.id", ondelete="CASCADE"),
        sa.Column("index", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(40), nullable=False),
        sa.Column("status", sa.String(20), nullable=False),
        sa.Column("attempt", sa.Integer(), nullable=False),
        *run_times(),
        sa.Column("output_json", sa.Text(), nullable=False),
        sa.Column("error", sa.Text(), nullable=True),
        unique=(sa.UniqueConstraint("workflow_id", "index", name="uq_workflow_step"),),
    )
    op.create_index("ix_workflow_steps_workflow_id", "workflow_steps", ["workflow_id"])


def downgrade() -> None:
    op.drop_index("ix_workflow_steps_workflow_id", table_name="workflow_steps")
    op.drop_table("workflow_steps")
    op.drop_index("ix_workflows_status", table_name="workflows")
    op.drop_index("ix_workflows_robot_id", table_name="workflows")
    op.drop_table("workflows")
