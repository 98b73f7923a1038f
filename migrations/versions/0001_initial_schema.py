"""Initial schema: tokens, audit, robots, configurations, sessions, jobs, versions.

The job <-> version foreign keys form a cycle; they are added after both tables
exist (PostgreSQL). SQLite cannot add constraints to existing tables and keeps
them implicit.

Create Date: 2026-12-14 04:29:44.792658
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

from migrations._columns import (
    by_token,
    configuration_id,
    created,
    created_by,
    drop_indexes,
    id_table,
    method_and_options,
    of_configuration,
    ref,
    robot_document,
    run_times,
    session_ids,
    texts,
)

revision: str = "0001"
down_revision: str | None = None


def upgrade() -> None:
    id_table(
        "api_tokens",
        sa.Column("name", sa.String(length=200), nullable=False),
        sa.Column("role", sa.String(length=20), nullable=False),
        sa.Column("token_hash", sa.String(length=64), nullable=False),
        sa.Column("prefix", sa.String(length=16), nullable=False),
        *created(),
        sa.Column("revoked_at", sa.DateTime(timezone=True), nullable=True),
        refs=(by_token(),),
        unique=(sa.UniqueConstraint("token_hash"),),
    )
    id_table(
        "robots",
        sa.Column("name", sa.String(length=200), nullable=False),
        sa.Column("description", sa.Text(), nullable=False),
        sa.Column("revision", sa.Integer(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("updated_at", sa.DateTime(timezone=True), nullable=False),
        unique=(sa.UniqueConstraint("name"),),
    )
    id_table(
        "audit_events",
        sa.Column("at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("actor_token_id", sa.Integer(), nullable=True),
        sa.Column("actor", sa.String(length=200), nullable=False),
        sa.Column("action", sa.String(length=64), nullable=False),
        sa.Column("resource", sa.String(length=200), nullable=False),
        sa.Column("details_json", sa.Text(), nullable=False),
        sa.Column("request_id", sa.String(length=64), nullable=True),
        refs=(ref("actor_token_id", "api_tokens.id"),),
        indexed=("action", "resource"),
    )
    id_table(
        "configurations",
        sa.Column("robot_id", sa.Integer(), nullable=False),
        sa.Column("label", sa.String(length=200), nullable=False),
        sa.Column("source_kind", sa.String(length=20), nullable=False),
        sa.Column("source_json", sa.Text(), nullable=False),
        *robot_document(),
        sa.Column("n_legs", sa.Integer(), nullable=False),
        sa.Column("n_joints", sa.Integer(), nullable=False),
        sa.Column("valid_from", sa.DateTime(timezone=True), nullable=False),
        sa.Column("revision", sa.Integer(), nullable=False),
        sa.Column("next_version", sa.Integer(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("updated_at", sa.DateTime(timezone=True), nullable=False),
        refs=(ref("robot_id", "robots.id"),),
        indexed=("robot_id",),
    )
    id_table(
        "idempotency_keys",
        sa.Column("token_id", sa.Integer(), nullable=False),
        sa.Column("key", sa.String(length=200), nullable=False),
        sa.Column("method", sa.String(length=10), nullable=False),
        sa.Column("path", sa.String(length=500), nullable=False),
        sa.Column("request_hash", sa.String(length=64), nullable=False),
        sa.Column("status_code", sa.Integer(), nullable=False),
        sa.Column("response_body", sa.Text(), nullable=False),
        sa.Column("location", sa.String(length=500), nullable=True),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        refs=(ref("token_id", "api_tokens.id"),),
        unique=(sa.UniqueConstraint("token_id", "key", name="uq_idempotency_token_key"),),
    )
    id_table(
        "jobs",
        configuration_id(),
        sa.Column("base_version_id", sa.Integer(), nullable=True),
        *method_and_options(),
        *session_ids(),
        sa.Column("status", sa.String(length=16), nullable=False),
        sa.Column("cancel_requested", sa.Boolean(), nullable=False),
        sa.Column("error_json", sa.Text(), nullable=True),
        sa.Column("timings_json", sa.Text(), nullable=False),
        sa.Column("result_version_id", sa.Integer(), nullable=True),
        sa.Column("attempt", sa.Integer(), nullable=False),
        sa.Column("max_attempts", sa.Integer(), nullable=False),
        sa.Column("lease_owner", sa.String(length=200), nullable=True),
        sa.Column("lease_expires_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("heartbeat_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        *run_times(),
        created_by(),
        refs=(
            ref(
                "base_version_id",
                "model_versions.id",
                name="fk_jobs_base_version",
                use_alter=True,
            ),
            of_configuration(),
            by_token(),
            ref(
                "result_version_id",
                "model_versions.id",
                name="fk_jobs_result_version",
                use_alter=True,
            ),
        ),
        indexed=("configuration_id", "status"),
    )
    id_table(
        "measurement_sessions",
        configuration_id(),
        sa.Column("kind", sa.String(length=32), nullable=False),
        sa.Column("device", sa.String(length=200), nullable=False),
        sa.Column("operator", sa.String(length=200), nullable=False),
        sa.Column("measured_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("notes", sa.Text(), nullable=False),
        sa.Column("n_poses", sa.Integer(), nullable=False),
        sa.Column("document_json", sa.Text(), nullable=False),
        sa.Column("content_hash", sa.String(length=64), nullable=False),
        *created(),
        refs=(of_configuration(), by_token()),
        indexed=("configuration_id",),
    )
    id_table(
        "model_versions",
        configuration_id(),
        sa.Column("number", sa.Integer(), nullable=False),
        *robot_document(),
        sa.Column("parent_version_id", sa.Integer(), nullable=True),
        sa.Column("job_id", sa.Integer(), nullable=True),
        *session_ids(),
        *method_and_options(),
        sa.Column("parcal_version", sa.String(length=40), nullable=False),
        *texts("metrics_json", "diagnostics_json", "identified_json", "note"),
        *created(),
        refs=(
            of_configuration(),
            by_token(),
            ref("job_id", "jobs.id", name="fk_versions_job", use_alter=True),
            ref("parent_version_id", "model_versions.id"),
        ),
        unique=(sa.UniqueConstraint("configuration_id", "number", name="uq_version_number"),),
        indexed=("configuration_id",),
    )
    id_table(
        "aliases",
        configuration_id(),
        sa.Column("name", sa.String(length=32), nullable=False),
        sa.Column("version_id", sa.Integer(), nullable=False),
        sa.Column("revision", sa.Integer(), nullable=False),
        sa.Column("updated_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("updated_by_id", sa.Integer(), nullable=True),
        refs=(
            of_configuration(),
            ref("updated_by_id", "api_tokens.id"),
            ref("version_id", "model_versions.id"),
        ),
        unique=(sa.UniqueConstraint("configuration_id", "name", name="uq_alias_name"),),
        indexed=("configuration_id",),
    )
    id_table(
        "deployments",
        sa.Column("version_id", sa.Integer(), nullable=False),
        sa.Column("controller", sa.String(length=200), nullable=False),
        sa.Column("status", sa.String(length=20), nullable=False),
        sa.Column("detail", sa.Text(), nullable=False),
        *created(),
        refs=(by_token(), ref("version_id", "model_versions.id")),
        indexed=("version_id",),
    )
    id_table(
        "job_progress",
        sa.Column("job_id", sa.Integer(), nullable=False),
        sa.Column("attempt", sa.Integer(), nullable=False),
        sa.Column("iteration", sa.Integer(), nullable=False),
        sa.Column("metric", sa.String(length=100), nullable=False),
        sa.Column("value", sa.Float(), nullable=True),
        sa.Column("at", sa.DateTime(timezone=True), nullable=False),
        refs=(ref("job_id", "jobs.id", ondelete="CASCADE"),),
        indexed=("job_id",),
    )
    op.create_table(
        "version_tags",
        sa.Column("version_id", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(length=100), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        ref("version_id", "model_versions.id", ondelete="CASCADE"),
        sa.PrimaryKeyConstraint("version_id", "name"),
    )
    if op.get_bind().dialect.name != "sqlite":
        op.create_foreign_key(
            "fk_jobs_base_version",
            "jobs",
            "model_versions",
            ["base_version_id"],
            ["id"],
        )
        op.create_foreign_key(
            "fk_jobs_result_version",
            "jobs",
            "model_versions",
            ["result_version_id"],
            ["id"],
        )
        op.create_foreign_key("fk_versions_job", "model_versions", "jobs", ["job_id"], ["id"])


def downgrade() -> None:
    if op.get_bind().dialect.name != "sqlite":
        op.drop_constraint("fk_versions_job", "model_versions", type_="foreignkey")
        op.drop_constraint("fk_jobs_result_version", "jobs", type_="foreignkey")
        op.drop_constraint("fk_jobs_base_version", "jobs", type_="foreignkey")
    op.drop_table("version_tags")
    drop_indexes("job_progress", "job_id")
    op.drop_table("job_progress")
    drop_indexes("deployments", "version_id")
    op.drop_table("deployments")
    drop_indexes("aliases", "configuration_id")
    op.drop_table("aliases")
    drop_indexes("model_versions", "configuration_id")
    op.drop_table("model_versions")
    drop_indexes("measurement_sessions", "configuration_id")
    op.drop_table("measurement_sessions")
    drop_indexes("jobs", "status", "configuration_id")
    op.drop_table("jobs")
    op.drop_table("idempotency_keys")
    drop_indexes("configurations", "robot_id")
    op.drop_table("configurations")
    drop_indexes("audit_events", "resource", "action")
    op.drop_table("audit_events")
    op.drop_table("robots")
    op.drop_table("api_tokens")
