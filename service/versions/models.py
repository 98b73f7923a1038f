"""Model versions (immutable), aliases (movable, ETag-guarded) and tags.

A deployment of a version is :class:`service.deployments.models.Deployment`.
"""

from __future__ import annotations

from sqlalchemy import ForeignKey, Integer, String, Text, UniqueConstraint
from sqlalchemy.orm import Mapped, mapped_column

from service.db import Base, Created, CreatedBy, IntPk

ALIASES = ("candidate", "approved", "deployed")


class ModelVersion(Base):
    __tablename__ = "model_versions"
    __table_args__ = (UniqueConstraint("configuration_id", "number", name="uq_version_number"),)

    id: Mapped[IntPk]
    configuration_id: Mapped[int] = mapped_column(ForeignKey("configurations.id"), index=True)
    number: Mapped[int] = mapped_column(Integer)
    robot_json: Mapped[str] = mapped_column(Text)
    content_hash: Mapped[str] = mapped_column(String(64))
    parent_version_id: Mapped[int | None] = mapped_column(
        ForeignKey("model_versions.id"), nullable=True
    )
    job_id: Mapped[int | None] = mapped_column(
        ForeignKey("jobs.id", use_alter=True, name="fk_versions_job"), nullable=True
    )
    session_ids_json: Mapped[str] = mapped_column(Text, default="[]")
    validation_session_ids_json: Mapped[str] = mapped_column(Text, default="[]")
    method: Mapped[str] = mapped_column(String(64))
    options_json: Mapped[str] = mapped_column(Text, default="{}")
    parcal_version: Mapped[str] = mapped_column(String(40))
    metrics_json: Mapped[str] = mapped_column(Text, default="{}")
    diagnostics_json: Mapped[str] = mapped_column(Text, default="{}")
    identified_json: Mapped[str] = mapped_column(Text, default="{}")
    note: Mapped[str] = mapped_column(Text, default="")
    created_at: Mapped[Created]
    created_by_id: Mapped[CreatedBy]


class Alias(Base):
    __tablename__ = "aliases"
    __table_args__ = (UniqueConstraint("configuration_id", "name", name="uq_alias_name"),)

    id: Mapped[IntPk]
    configuration_id: Mapped[int] = mapped_column(ForeignKey("configurations.id"), index=True)
    name: Mapped[str] = mapped_column(String(32))
    version_id: Mapped[int] = mapped_column(ForeignKey("model_versions.id"))
    revision: Mapped[int] = mapped_column(Integer, default=1)
    updated_at: Mapped[Created]
    updated_by_id: Mapped[CreatedBy]


class VersionTag(Base):
    __tablename__ = "version_tags"

    version_id: Mapped[int] = mapped_column(
        ForeignKey("model_versions.id", ondelete="CASCADE"), primary_key=True
    )
    name: Mapped[str] = mapped_column(String(100), primary_key=True)
    created_at: Mapped[Created]
