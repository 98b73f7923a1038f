"""Database plumbing: declarative base, engine, sessions and the Alembic runner.

The schema is created and changed only by the Alembic migrations in
``migrations/`` (:func:`upgrade`); the app never calls ``create_all``.

SQLite runs in WAL mode with a busy timeout. pysqlite's own transaction
handling is switched off so that the service can open write transactions
with ``BEGIN IMMEDIATE`` (the write lock is taken at the start, so two
writers wait for each other instead of failing on a lock upgrade); readers
use a plain deferred ``BEGIN`` and never block writers in WAL mode.
"""

from __future__ import annotations

import datetime as dt
import json
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Any

from sqlalchemy import DateTime, Engine, ForeignKey, Integer, create_engine, event, text
from sqlalchemy.engine import ExceptionContext
from sqlalchemy.orm import DeclarativeBase, Session, mapped_column, sessionmaker
from sqlalchemy.types import TypeDecorator

from service.settings import Settings

MIGRATIONS_DIR = Path(__file__).resolve().parent.parent / "migrations"


class UTCDateTime(TypeDecorator[dt.datetime]):
    """Timezone-aware UTC datetimes on both SQLite (naive storage) and PostgreSQL."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: dt.datetime | None, dialect: Any) -> dt.datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            value = value.replace(tzinfo=dt.UTC)
        return value.astimezone(dt.UTC)

    def process_result_value(self, value: dt.datetime | None, dialect: Any) -> dt.datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            return value.replace(tzinfo=dt.UTC)
        return value.astimezone(dt.UTC)


class Base(DeclarativeBase):
    """Declarative base of every table (the migrations are written to match)."""


def utcnow() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


# Column declarations that most tables share (SQLAlchemy 2's Annotated type map):
# ``id: Mapped[IntPk]`` is ``id: Mapped[int] = mapped_column(Integer, primary_key=True)``.
IntPk = Annotated[int, mapped_column(Integer, primary_key=True)]
#: when the row was created (UTC)
Created = Annotated[dt.datetime, mapped_column(UTCDateTime, default=utcnow)]
#: the API token that created the row, if any
CreatedBy = Annotated[int | None, mapped_column(ForeignKey("api_tokens.id"), nullable=True)]
#: a moment that may not have happened yet (started_at, finished_at, revoked_at, ...)
MaybeTime = Annotated[dt.datetime | None, mapped_column(UTCDateTime, nullable=True)]


def dumps(doc: Any) -> str:
    """JSON text for storage: compact, repr float precision, NaN/inf refused."""
    return json.dumps(doc, allow_nan=False, separators=(",", ":"))


def make_engine(settings: Settings) -> Engine:
    """Create the engine for ``settings`` (SQLite file with WAL, or PostgreSQL)."""
    url = settings.resolved_database_url()
    if url.startswith("sqlite"):
        settings.data_dir.mkdir(parents=True, exist_ok=True)
        engine = create_engine(
            url,
            echo=settings.sql_echo,
            connect_args={"check_same_thread": False, "timeout": 30.0},
            pool_size=settings.db_pool_size,
            max_overflow=settings.db_max_overflow,
        )
        _configure_sqlite(engine)
        return engine
    engine = create_engine(
        url,
        echo=settings.sql_echo,
        pool_size=settings.db_pool_size,
        max_overflow=settings.db_max_overflow,
        pool_pre_ping=True,
    )
    event.listen(engine, "handle_error", _mark_disconnect)
    return engine


def _mark_disconnect(ctx: ExceptionContext) -> None:
    """Treat a cut connection as a disconnect, so the pool drops it and reconnects.

    psycopg 3 reports ``pg_terminate_backend`` as ``AdminShutdown`` (SQLSTATE
    57P01) on a connection it does not yet mark broken; SQLAlchemy's dialect
    then keeps the connection. Marking it a disconnect invalidates it and every
    older pooled connection (pre-ping would find each one dead, one by one).
    """
    from service.problems import db_connection_lost

    if ctx.is_disconnect or ctx.original_exception is None:
        return
    orig = ctx.original_exception
    state = getattr(orig, "sqlstate", None)
    lost = isinstance(state, str) and state.startswith(("08", "57P01", "57P02", "57P03"))
    if lost or (state is None and db_connection_lost(orig)):
        ctx.is_disconnect = True


def _configure_sqlite(engine: Engine) -> None:
    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_conn: Any, _record: Any) -> None:
        dbapi_conn.isolation_level = None  # we emit BEGIN ourselves
        cur = dbapi_conn.cursor()
        cur.execute("PRAGMA journal_mode=WAL")
        cur.execute("PRAGMA foreign_keys=ON")
        cur.execute("PRAGMA busy_timeout=30000")
        cur.execute("PRAGMA synchronous=NORMAL")
        cur.close()

    @event.listens_for(engine, "begin")
    def _on_begin(conn: Any) -> None:
        immediate = conn.get_execution_options().get("parcal_write", False)
        conn.exec_driver_sql("BEGIN IMMEDIATE" if immediate else "BEGIN")


class Database:
    """The engine plus two session factories: ``read`` and ``write`` transactions."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self.engine = make_engine(settings)
        self.is_sqlite = self.engine.dialect.name == "sqlite"
        self.read = sessionmaker(self.engine, expire_on_commit=False)
        self.write = sessionmaker(
            self.engine.execution_options(parcal_write=True), expire_on_commit=False
        )

    @contextmanager
    def transaction(self) -> Iterator[Session]:
        """A write transaction: commit on success, roll back on error."""
        with self.write() as session, session.begin():
            yield session

    def ping(self) -> None:
        with self.engine.connect() as conn:
            conn.execute(text("SELECT 1"))

    def dispose(self) -> None:
        self.engine.dispose()


def alembic_config(database_url: str) -> Any:
    """An Alembic Config pointing at ``migrations/`` and ``database_url``."""
    from alembic.config import Config

    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS_DIR))
    cfg.set_main_option("sqlalchemy.url", database_url.replace("%", "%%"))
    return cfg


def upgrade(settings: Settings, revision: str = "head") -> None:
    """Apply the Alembic migrations up to ``revision`` (the only way to create the schema)."""
    from alembic import command

    if settings.resolved_database_url().startswith("sqlite"):
        settings.data_dir.mkdir(parents=True, exist_ok=True)
    command.upgrade(alembic_config(settings.resolved_database_url()), revision)


def current_revision(settings: Settings) -> str | None:
    """The revision the database is at (None for an empty database)."""
    from alembic.runtime.migration import MigrationContext

    engine = make_engine(settings)
    try:
        with engine.connect() as conn:
            return MigrationContext.configure(conn).get_current_revision()
    finally:
        engine.dispose()


def head_revision() -> str | None:
    """The newest revision in ``migrations/``."""
    from alembic.script import ScriptDirectory

    return ScriptDirectory.from_config(alembic_config("sqlite://")).get_current_head()


@contextmanager
def scratch_database(admin_url: str, prefix: str) -> Iterator[str]:
    """A new, empty PostgreSQL database ``<prefix>_<random>`` beside ``admin_url``'s: its
    URL while the block runs, dropped (connections and all) at the end.

    For tests, benches and migration checks that need a database of their own; the
    ``OperationalError`` of an unreachable server reaches the caller before anything runs.
    """
    import uuid

    name = f"{prefix}_{uuid.uuid4().hex[:10]}"
    admin = create_engine(admin_url, isolation_level="AUTOCOMMIT")
    try:
        with admin.connect() as c:
            c.execute(text(f'CREATE DATABASE "{name}"'))
        try:
            yield admin_url.rsplit("/", 1)[0] + f"/{name}"
        finally:
            with admin.connect() as c:
                c.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
    finally:
        admin.dispose()
