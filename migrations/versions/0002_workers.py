"""Workers: job dispatch bookkeeping, schedules and their runs, acceptance rules, drift flags.

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-14 04:55:00
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0002"
down_revision: str | None = "0001"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

TS = sa.DateTime(timezone=True)


def upgrade() -> None:
    op.create_table(
        "job_dispatches",
        sa.Column("job_id", sa.Integer(), sa.ForeignKey("jobs.id", ondelete="CASCADE")),
        sa.Column("enqueued_at", TS, nullable=True),
        sa.Column("dispatch_count", sa.Integer(), nullable=False),
        sa.Column("not_before", TS, nullable=True),
        sa.Column("last_error", sa.Text(), nullable=True),
        sa.PrimaryKeyConstraint("job_id"),
    )
    op.create_table(
        "schedules",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column(
            "configuration_id", sa.Integer(), sa.ForeignKey("configurations.id"), nullable=False
        ),
        sa.Column("name", sa.String(200), nullable=False),
        sa.Column("interval_seconds", sa.Float(), nullable=True),
        sa.Column("cron", sa.String(100), nullable=True),
        sa.Column("method", sa.String(64), nullable=False),
        sa.Column("options_json", sa.Text(), nullable=False),
        sa.Column("source", sa.String(20), nullable=False),
        sa.Column("policy", sa.String(20), nullable=False),
        sa.Column("enabled", sa.Boolean(), nullable=False),
        sa.Column("next_run_at", TS, nullable=False),
        sa.Column("last_run_at", TS, nullable=True),
        sa.Column("last_job_id", sa.Integer(), nullable=True),
        sa.Column("last_error", sa.Text(), nullable=True),
        sa.Column("created_at", TS, nullable=False),
        sa.Column("created_by_id", sa.Integer(), sa.ForeignKey("api_tokens.id"), nullable=True),
        sa.PrimaryKeyConstraint("id"),
    )
    op.create_index("ix_schedules_configuration_id", "schedules", ["configuration_id"])
    op.create_index("ix_schedules_next_run_at", "schedules", ["next_run_at"])
    op.create_table(
        "schedule_runs",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column(
            "schedule_id",
            sa.Integer(),
            sa.ForeignKey("schedules.id", ondelete="CASCADE"),
            nullable=False,
        ),
        sa.Column("due_at", TS, nullable=False),
        sa.Column("job_id", sa.Integer(), nullable=True),
        sa.Column("policy", sa.String(20), nullable=False),
        sa.Column("detail", sa.Text(), nullable=False),
        sa.Column("created_at", TS, nullable=False),
        sa.PrimaryKeyConstraint("id"),
        sa.UniqueConstraint("schedule_id", "due_at", name="uq_schedule_run_due"),
    )
    op.create_table(
        "acceptance_rules",
        sa.Column(
            "configuration_id", sa.Integer(), sa.ForeignKey("configurations.id"), nullable=False
        ),
        sa.Column("alias", sa.String(32), nullable=False),
        sa.Column("metric", sa.String(200), nullable=False),
        sa.Column("min_improvement", sa.Float(), nullable=True),
        sa.Column("max_value", sa.Float(), nullable=True),
        sa.Column("drift_threshold_mm", sa.Float(), nullable=True),
        sa.Column("drift_threshold_rad", sa.Float(), nullable=True),
        sa.Column("working_poses_json", sa.Text(), nullable=True),
        sa.Column("updated_at", TS, nullable=False),
        sa.PrimaryKeyConstraint("configuration_id"),
    )
    op.create_table(
        "drift_flags",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column(
            "configuration_id", sa.Integer(), sa.ForeignKey("configurations.id"), nullable=False
        ),
        sa.Column("version_id", sa.Integer(), sa.ForeignKey("model_versions.id"), nullable=False),
        sa.Column(
            "deployed_version_id",
            sa.Integer(),
            sa.ForeignKey("model_versions.id"),
            nullable=False,
        ),
        sa.Column("max_translation_mm", sa.Float(), nullable=False),
        sa.Column("max_rotation_rad", sa.Float(), nullable=False),
        sa.Column("n_poses", sa.Integer(), nullable=False),
        sa.Column("detail", sa.Text(), nullable=False),
        sa.Column("acknowledged", sa.Boolean(), nullable=False),
        sa.Column("created_at", TS, nullable=False),
        sa.PrimaryKeyConstraint("id"),
    )
    op.create_index("ix_drift_flags_configuration_id", "drift_flags", ["configuration_id"])


def downgrade() -> None:
    op.drop_index("ix_drift_flags_configuration_id", table_name="drift_flags")
    op.drop_table("drift_flags")
    op.drop_table("acceptance_rules")
    op.drop_table("schedule_runs")
    op.drop_index("ix_schedules_next_run_at", table_name="schedules")
    op.drop_index("ix_schedules_configuration_id", table_name="schedules")
    op.drop_table("schedules")
    op.drop_table("job_dispatches")
