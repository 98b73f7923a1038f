"""Workers: job dispatch bookkeeping, schedules and their runs, acceptance rules, drift flags.

Create Date: 2026-12-14 04:55:00
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

from migrations._columns import TS, floats, id_table, ref_column

revision: str = "0002"
down_revision: str | None = "0001"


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
    id_table(
        "schedules",
        ref_column("configuration_id", "configurations.id"),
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
        ref_column("created_by_id", "api_tokens.id", nullable=True),
    )
    op.create_index("ix_schedules_configuration_id", "schedules", ["configuration_id"])
    op.create_index("ix_schedules_next_run_at", "schedules", ["next_run_at"])
    id_table(
        "schedule_runs",
        ref_column("schedule_id", "schedules.id", ondelete="CASCADE"),
        sa.Column("due_at", TS, nullable=False),
        sa.Column("job_id", sa.Integer(), nullable=True),
        sa.Column("policy", sa.String(20), nullable=False),
        sa.Column("detail", sa.Text(), nullable=False),
        sa.Column("created_at", TS, nullable=False),
        unique=(sa.UniqueConstraint("schedule_id", "due_at", name="uq_schedule_run_due"),),
    )
    op.create_table(
        "acceptance_rules",
        ref_column("configuration_id", "configurations.id"),
        sa.Column("alias", sa.String(32), nullable=False),
        sa.Column("metric", sa.String(200), nullable=False),
        *floats(
            "min_improvement",
            "max_value",
            "drift_threshold_mm",
            "drift_threshold_rad",
            nullable=True,
        ),
        sa.Column("working_poses_json", sa.Text(), nullable=True),
        sa.Column("updated_at", TS, nullable=False),
        sa.PrimaryKeyConstraint("configuration_id"),
    )
    id_table(
        "drift_flags",
        ref_column("configuration_id", "configurations.id"),
        ref_column("version_id", "model_versions.id"),
        ref_column("deployed_version_id", "model_versions.id"),
        sa.Column("max_translation_mm", sa.Float(), nullable=False),
        sa.Column("max_rotation_rad", sa.Float(), nullable=False),
        sa.Column("n_poses", sa.Integer(), nullable=False),
        sa.Column("detail", sa.Text(), nullable=False),
        sa.Column("acknowledged", sa.Boolean(), nullable=False),
        sa.Column("created_at", TS, nullable=False),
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
