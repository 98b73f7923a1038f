"""``parcal serve``, ``parcal db upgrade`` and ``parcal db current``.

``serve`` applies the migrations, then runs the API with uvicorn (one worker
process). The workers issue adds the embedded worker: see :data:`EMBEDDED_WORKER`.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any

import typer

from clients.api.cli_util import command_group, fail

#: Hook for the workers issue: a callable ``(app, settings) -> None`` that starts an
#: in-process worker (and sets ``app.state.dispatch_job``) when ``serve`` runs without
#: ``--no-worker``. None means no embedded worker: jobs stay queued for external workers.
EMBEDDED_WORKER: Callable[[Any, Any], None] | None = None
#: Hook for ``serve --no-worker``: ``(app, settings) -> None`` that sets only
#: ``app.state.dispatch_job`` (e.g. Celery send to PARCAL_BROKER_URL for external workers).
DISPATCHER: Callable[[Any, Any], None] | None = None

db_app = command_group("db", "Database schema (Alembic migrations).")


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


def _private_dir(path: Path) -> None:
    """Create ``path`` (and its parents) with mode 0700 if it does not exist yet."""
    if not path.exists():
        path.mkdir(mode=0o700, parents=True, exist_ok=True)


def _first_start_token(settings: Any) -> Any:
    """Without PARCAL_BOOTSTRAP_TOKEN, make (once) and reuse an admin token in the data dir.

    The token is written to ``<data_dir>/admin-token`` (mode 0600, in a 0700 directory
    when serve creates it) and printed once, when it is generated, so that a fresh
    ``parcal serve`` can be used at once. A later start reuses the file and prints only
    where the token is kept, never the token (docs/operations.md, "Security"). Set
    PARCAL_BOOTSTRAP_TOKEN to choose the token yourself.
    """
    import os
    import stat

    from service.auth.service import new_token

    if settings.bootstrap_token:
        return settings
    path = Path(settings.data_dir) / "admin-token"
    if path.is_file():
        token = path.read_text().strip()
        mode = stat.S_IMODE(path.stat().st_mode)
        if mode & 0o077:
            os.chmod(path, 0o600)
            print(f"parcal serve: {path} was readable by others; now mode 0600", flush=True)
        print(f"parcal serve: using the admin token kept in {path}", flush=True)
    else:
        token = new_token()
        _private_dir(path.parent)
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "w") as fh:
            fh.write(token + "\n")
        os.chmod(path, 0o600)  # whatever the umask
        print(
            f"parcal serve: generated an admin token (shown only this once; kept in {path}, "
            f"mode 0600): {token}",
            flush=True,
        )
    os.environ["PARCAL_BOOTSTRAP_TOKEN"] = token  # the embedded worker child inherits it
    return settings.model_copy(update={"bootstrap_token": token})


def _start_controller_sim(settings: Any) -> tuple[Any, Any]:
    """Run ``parcal controller-sim`` as a child on a socket in the data dir; wait until ready."""
    import os
    import subprocess
    import sys
    import time

    sock = (Path(settings.data_dir) / "can.sock").resolve()
    sock.parent.mkdir(parents=True, exist_ok=True)
    if sock.exists():
        sock.unlink()  # a stale socket of an earlier run
    exe = Path(sys.executable).with_name("parcal")
    cmd = [str(exe) if exe.exists() else "parcal", "controller-sim", "--socket", str(sock)]
    cmd += ["--bitrate", "1000000", "--errors", "thesis"]
    proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL)
    deadline = time.monotonic() + 30.0
    while not sock.exists():
        if proc.poll() is not None:
            fail(f"controller-sim: exited with code {proc.returncode} before it was ready")
        if time.monotonic() > deadline:
            proc.kill()
            fail(f"controller-sim: not ready on {sock} after 30 s")
        time.sleep(0.05)
    url = f"hub://{sock}"
    os.environ["PARCAL_CONTROLLER_URL"] = url  # for the embedded worker child
    print(f"parcal serve: controller simulator on {url}", flush=True)
    return proc, settings.model_copy(update={"controller_url": url})


#: Exit code of ``parcal serve`` when it cannot listen on its address (uvicorn's own code
#: for a failed start-up, docs/cli.md "Exit codes").
EXIT_CANNOT_LISTEN = 3


def _bind(host: str, port: int) -> Any:
    """A listening socket on ``host``:``port`` (as uvicorn makes it: SO_REUSEADDR, backlog
    2048), so that ``serve`` announces its address only once it holds it; an address in use
    ends the command with one line and exit code 3."""
    import socket

    try:
        family, kind, proto, _, addr = socket.getaddrinfo(
            host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE
        )[0]
    except (socket.gaierror, UnicodeError, OverflowError) as exc:
        fail(f"--host {host} --port {port}: not an address to listen on ({exc})")
    sock = socket.socket(family, kind, proto)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(addr)
        sock.listen(2048)
    except OSError as exc:
        sock.close()
        import errno

        why = "already in use" if exc.errno == errno.EADDRINUSE else exc.strerror or str(exc)
        hint = " (another parcal serve? choose another with --port)" if "use" in why else ""
        fail(f"--port {port}: cannot listen on {host}:{port}: {why}{hint}", EXIT_CANNOT_LISTEN)
    return sock


def serve(
    host: Annotated[str, typer.Option(help="Bind address")] = "127.0.0.1",
    port: Annotated[int, typer.Option(help="Port")] = 8000,
    data_dir: Annotated[
        Path | None, typer.Option(help="Data directory (SQLite, artefacts)")
    ] = None,
    no_worker: Annotated[
        bool, typer.Option("--no-worker", help="Do not start the embedded worker")
    ] = False,
    with_controller_sim: Annotated[
        bool,
        typer.Option(
            "--with-controller-sim",
            help="Also run the PowerCube controller simulator (thesis robot with its errors) "
            "and deploy to it by default",
        ),
    ] = False,
    log_level: Annotated[str, typer.Option(help="uvicorn log level")] = "warning",
) -> None:
    """Upgrade the database, then serve the API (PARCAL_* environment variables configure it)."""
    import os

    sock = _bind(host, port)  # first: a busy port is refused before anything is done

    import uvicorn

    from service.app import create_app
    from service.db import upgrade

    settings = _settings(data_dir)
    if data_dir is not None:
        os.environ["PARCAL_DATA_DIR"] = str(data_dir)  # children (worker, simulator) agree
    _private_dir(Path(settings.data_dir))  # 0700 when serve creates it (the admin token)
    try:
        upgrade(settings)
    except Exception as exc:
        fail(f"database: upgrade failed: {exc}")
    settings = _first_start_token(settings)
    sim = None
    if with_controller_sim:
        sim, settings = _start_controller_sim(settings)
    try:
        app = create_app(settings)
        if not no_worker and EMBEDDED_WORKER is not None:
            EMBEDDED_WORKER(app, settings)
        elif DISPATCHER is not None:
            DISPATCHER(app, settings)
        print(f"parcal serve: API on http://{host}:{port} (OpenAPI at /docs)", flush=True)
        if sim is not None:  # uvicorn re-raises SIGTERM after its shutdown: exit through
            import signal  # `finally` so that the simulator child is stopped too
            import sys

            signal.signal(signal.SIGTERM, lambda *_: sys.exit(128 + signal.SIGTERM))
        config = uvicorn.Config(app, log_level=log_level, access_log=False)
        uvicorn.Server(config).run(sockets=[sock])
    finally:
        sock.close()
        if sim is not None:
            from clients.api.demo import stop_process

            stop_process(sim)


def register(app: typer.Typer) -> None:
    """Add ``serve`` and the ``db`` group to the ``parcal`` command."""
    app.command("serve")(serve)
    app.add_typer(db_app, name="db")
