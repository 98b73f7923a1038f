"""``parcal serve``, ``parcal db upgrade`` and ``parcal db current``.

``serve`` applies the migrations, then runs the API with uvicorn (one worker
process). The workers issue adds the embedded worker: see :data:`EMBEDDED_WORKER`.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any

import typer

from clients.api.cli_util import fail

#: Hook for the workers issue: a callable ``(app, settings) -> None`` that starts an
#: in-process worker (and sets ``app.state.dispatch_job``) when ``serve`` runs without
#: ``--no-worker``. None means no embedded worker: jobs stay queued for external workers.
EMBEDDED_WORKER: Callable[[Any, Any], None] | None = None
#: Hook for ``serve --no-worker``: ``(app, settings) -> None`` that sets only
#: ``app.state.dispatch_job`` (e.g. Celery send to PARCAL_BROKER_URL for external workers).
DISPATCHER: Callable[[Any, Any], None] | None = None

db_app = typer.Typer(help="Database schema (Alembic migrations).", no_args_is_help=True)


def _settings(data_dir: Path | None) -> Any:
    from service.settings import Settings

    return Settings(data_dir=data_dir) if data_dir is not None else Settings()


@db_app.command("upgrade")
def db_upgrade(
    revision: Annotated[str, typer.Argument(help="Target revision")] = "head",
    data_dir: Annotated[Path | None, typer.Option(help="Data directory (SQLite)")] = None,
) -> None:
    """Apply the migrations up to REVISION (default: the newest)."""
    from service.db import current_revision, upgrade

    settings = _settings(data_dir)
    try:
        upgrade(settings, revision)
        print(f"database at revision {current_revision(settings)}")
    except Exception as exc:
        fail(f"database: upgrade failed: {exc}")


@db_app.command("current")
def db_current(
    data_dir: Annotated[Path | None, typer.Option(help="Data directory (SQLite)")] = None,
) -> None:
    """Print the database's revision and the newest one available."""
    from service.db import current_revision, head_revision

    settings = _settings(data_dir)
    try:
        cur = current_revision(settings)
    except Exception as exc:
        fail(f"database: cannot read the revision: {exc}")
    head = head_revision()
    state = "up to date" if cur == head else "needs `parcal db upgrade`"
    print(f"current: {cur or '(empty database)'}  head: {head}  ({state})")


def serve(
    host: Annotated[str, typer.Option(help="Bind address")] = "127.0.0.1",
    port: Annotated[int, typer.Option(help="Port")] = 8000,
    data_dir: Annotated[
        Path | None, typer.Option(help="Data directory (SQLite, artefacts)")
    ] = None,
    no_worker: Annotated[
        bool, typer.Option("--no-worker", help="Do not start the embedded worker")
    ] = False,
    log_level: Annotated[str, typer.Option(help="uvicorn log level")] = "warning",
) -> None:
    """Upgrade the database, then serve the API (PARCAL_* environment variables configure it)."""
    import uvicorn

    from service.app import create_app
    from service.db import upgrade

    settings = _settings(data_dir)
    try:
        upgrade(settings)
    except Exception as exc:
        fail(f"database: upgrade failed: {exc}")
    app = create_app(settings)
    if not no_worker and EMBEDDED_WORKER is not None:
        EMBEDDED_WORKER(app, settings)
    elif DISPATCHER is not None:
        DISPATCHER(app, settings)
    uvicorn.run(app, host=host, port=port, log_level=log_level, access_log=False)


def register(app: typer.Typer) -> None:
    """Add ``serve`` and the ``db`` group to the ``parcal`` command."""
    app.command("serve")(serve)
    app.add_typer(db_app, name="db")
