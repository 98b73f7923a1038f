"""The ``parcal`` command.

Each command group lives in its own module with a ``register(app)`` function;
this module only assembles them, so that groups can be developed separately.
Bad input ends the command with a one-line reason on stderr and exit code 2
(see :func:`clients.api.cli_util.fail`), never a traceback.

Importing this module imports typer and the command modules only: numpy, scipy,
httpx, pydantic and the API client are imported inside the commands that use
them, so that ``parcal --help`` starts fast (docs/cli.md, "Start-up time";
tests/clients/test_cli_startup.py checks the import set).
"""

from __future__ import annotations

import importlib

import typer

from clients.api.cli_util import command_group

app = command_group("parcal", "Calibration of modular reconfigurable parallel robots.")

# Modules that contribute commands; each defines register(app: typer.Typer).
_GROUPS = (
    "clients.api.offline",  # robot validate, fk, ik, workspace, calibrate, simulate
    "clients.api.offline_calib",  # simulate, calibrate
    "clients.api.offline_beyond",  # identifiability, plan, uncertainty, singularity
    "clients.api.server_cmds",  # serve, db upgrade, worker, beat
    "clients.api.worker_cmds",  # worker, beat (and the serve hooks)
    "clients.api.remote",  # commands that talk to the REST API
    "clients.api.device_cmds",  # controller-sim
    "clients.api.tracker_cmds",  # tracker import (measured tool poses)
)


@app.command()
def version() -> None:
    """Print the parcal version."""
    from importlib.metadata import version as _v

    print(_v("parcal"))


def _assemble() -> None:
    for name in _GROUPS:
        try:
            mod = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name == name:  # group not written yet
                continue
            raise
        mod.register(app)


_assemble()


def _where(ctx: object) -> str:
    """``identifiability: `` for a usage error of ``parcal identifiability`` (the command
    path without the leading ``parcal``, which the line already starts with)."""
    path = str(getattr(ctx, "command_path", "") or "").split()
    return f"{' '.join(path[1:])}: " if len(path) > 1 else ""


def main() -> None:
    """Console entry point: usage errors become one line on stderr, exit code 2."""
    import sys

    try:  # typer >= 0.25 vendors click as typer._click
        from typer._click import exceptions as click_exc
    except ImportError:  # pragma: no cover - older typer uses click itself
        from click import exceptions as click_exc  # type: ignore[no-redef]

    try:
        rv = app(standalone_mode=False)
    except typer.Abort:
        print("parcal: aborted", file=sys.stderr)
        sys.exit(130)
    except click_exc.UsageError as exc:
        ctx = getattr(exc, "ctx", None)
        if type(exc).__name__ == "NoArgsIsHelpError" and ctx is not None:
            print(ctx.get_help())
            sys.exit(2)
        print(f"parcal: {_where(ctx)}{' '.join(exc.format_message().split())}", file=sys.stderr)
        sys.exit(exc.exit_code)
    except click_exc.ClickException as exc:
        print(f"parcal: {' '.join(exc.format_message().split())}", file=sys.stderr)
        sys.exit(exc.exit_code)
    sys.exit(rv if isinstance(rv, int) else 0)
