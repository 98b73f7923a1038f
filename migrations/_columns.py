"""Columns, constraints and indexes that several revisions define alike.

The revisions in ``migrations/versions`` build their tables with these pieces;
each is exactly the column, constraint or index the revision wrote out before
(name, type, nullability, order), so every revision's schema is unchanged. Never
change a piece: that would change the history of every revision using it.
"""

from __future__ import annotations

from typing import Any

import sqlalchemy as sa
from alembic import op

#: Every timestamp is timezone-aware.
TS = sa.DateTime(timezone=True)


def ref(column: str, target: str, **kw: Any) -> sa.ForeignKeyConstraint:
    """``column`` references ``target`` (``table.column``); ``kw``: name, ondelete, ..."""
    return sa.ForeignKeyConstraint([column], [target], **kw)


def ref_column(name: str, target: str, nullable: bool = False, **kw: Any) -> sa.Column[Any]:
    """An integer column ``name`` referencing ``target`` (``kw``: of the foreign key)."""
    return sa.Column(name, sa.Integer(), sa.ForeignKey(target, **kw), nullable=nullable)


def configuration_id() -> sa.Column[Any]:
    """``configuration_id`` of a row that belongs to a configuration (see
    :func:`of_configuration`)."""
    return sa.Column("configuration_id", sa.Integer(), nullable=False)


def of_configuration() -> sa.ForeignKeyConstraint:
    """``configuration_id`` references ``configurations``."""
    return ref("configuration_id", "configurations.id")


def run_times() -> list[sa.Column[Any]]:
    """``started_at`` and ``finished_at`` of work that runs (nullable: not yet)."""
    return [sa.Column("started_at", TS, nullable=True), sa.Column("finished_at", TS, nullable=True)]


def texts(*names: str) -> list[sa.Column[Any]]:
    """Text columns ``names`` (not nullable)."""
    return [sa.Column(name, sa.Text(), nullable=False) for name in names]


def robot_document() -> list[sa.Column[Any]]:
    """A stored parcal.robot/1 document and its content hash (configurations, versions)."""
    return [
        sa.Column("robot_json", sa.Text(), nullable=False),
        sa.Column("content_hash", sa.String(length=64), nullable=False),
    ]


def floats(*names: str, nullable: bool) -> list[sa.Column[Any]]:
    """Float columns ``names``."""
    return [sa.Column(name, sa.Float(), nullable=nullable) for name in names]


def created_by() -> sa.Column[Any]:
    """``created_by_id``, the API token that made the row (its key: :func:`by_token`)."""
    return sa.Column("created_by_id", sa.Integer(), nullable=True)


def by_token() -> sa.ForeignKeyConstraint:
    """``created_by_id`` references ``api_tokens``."""
    return ref("created_by_id", "api_tokens.id")


def create_indexes(table: str, *columns: str) -> None:
    """The indexes ``ix_<table>_<column>`` (named through ``batch_op.f``)."""
    with op.batch_alter_table(table, schema=None) as batch_op:
        for column in columns:
            batch_op.create_index(batch_op.f(f"ix_{table}_{column}"), [column], unique=False)


def drop_indexes(table: str, *columns: str) -> None:
    """Drop indexes that :func:`create_indexes` made (in the order given)."""
    with op.batch_alter_table(table, schema=None) as batch_op:
        for column in columns:
            batch_op.drop_index(batch_op.f(f"ix_{table}_{column}"))


def id_table(
    name: str,
    *columns: sa.Column[Any],
    refs: tuple[sa.ForeignKeyConstraint, ...] = (),
    unique: tuple[sa.UniqueConstraint, ...] = (),
    indexed: tuple[str, ...] = (),
) -> None:
    """Table ``name``: an integer ``id`` (its primary key), ``columns``, the foreign keys
    ``refs``, the primary key, the ``unique`` constraints (in this order); then the indexes
    of :func:`create_indexes` on ``indexed``."""
    key = sa.Column("id", sa.Integer(), nullable=False)
    op.create_table(name, key, *columns, *refs, sa.PrimaryKeyConstraint("id"), *unique)
    if indexed:
        create_indexes(name, *indexed)


def created() -> list[sa.Column[Any]]:
    """``created_at`` and ``created_by_id`` (the token, see :func:`by_token`)."""
    return [sa.Column("created_at", TS, nullable=False), created_by()]


def session_ids() -> list[sa.Column[Any]]:
    """The sessions a calibration used and those it held out (jobs, versions)."""
    return [
        sa.Column("session_ids_json", sa.Text(), nullable=False),
        sa.Column("validation_session_ids_json", sa.Text(), nullable=False),
    ]


def method_and_options() -> list[sa.Column[Any]]:
    """The calibration method and its options (jobs, versions)."""
    return [
        sa.Column("method", sa.String(length=64), nullable=False),
        sa.Column("options_json", sa.Text(), nullable=False),
    ]
