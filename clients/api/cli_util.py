"""Helpers shared by the CLI command modules."""

from __future__ import annotations

import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, NoReturn, TypeVar

import typer

T = TypeVar("T")


def command_group(name: str, help: str) -> typer.Typer:
    """A ``parcal`` command group (or the ``parcal`` command itself): bare, it shows its help;
    no shell-completion commands, no rich tracebacks (bad input ends in one line), and
    plain help text: rich-formatted help would import rich, markdown-it and pygments
    (0.2-0.3 s) before ``--help`` prints anything (docs/cli.md, "Start-up time")."""
    return typer.Typer(
        name=name,
        help=help,
        no_args_is_help=True,
        add_completion=False,
        pretty_exceptions_enable=False,
        rich_markup_mode=None,
    )


def fail(message: str, code: int = 2) -> NoReturn:
    """Print ``parcal: <message>`` as one line on stderr and exit with ``code``."""
    one_line = " ".join(str(message).split())
    print(f"parcal: {one_line}", file=sys.stderr)
    raise typer.Exit(code)


def fail_all(where: str, reasons: list[str], code: int = 2) -> NoReturn:
    """Print every reason as its own line ``parcal: <where>: <reason>`` on stderr (up to a
    screenful, then how many more), and exit with ``code``. Each line stands alone (file,
    field, reason), so the first one is the one-line reason of the exchange-format contract.
    """
    import shutil

    room = max(10, shutil.get_terminal_size((80, 24)).lines - 4)
    shown = reasons if len(reasons) <= room else reasons[: room - 1]
    for reason in shown:
        print(f"parcal: {where}: {' '.join(str(reason).split())}", file=sys.stderr)
    if len(shown) < len(reasons):
        print(f"parcal: {where}: ... and {len(reasons) - len(shown)} more", file=sys.stderr)
    raise typer.Exit(code)


def json_error(exc: json.JSONDecodeError) -> str:
    """``Expecting ',' delimiter at line 3 column 9``; json's own ``Unterminated string
    starting at`` is followed by the place without a second ``at``."""
    place = f"line {exc.lineno} column {exc.colno}"
    return f"{exc.msg} {place}" if exc.msg.endswith(" at") else f"{exc.msg} at {place}"


def read_json(path: Path) -> Any:
    """Read a JSON file; a missing file or a parse error ends the command with one line."""
    try:
        text = Path(path).read_text()
    except OSError as exc:
        fail(f"{path}: cannot read: {exc.strerror or exc}")
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        fail(f"{path}: not valid JSON: {json_error(exc)}")


def write_json(path: Path, doc: Any) -> None:
    """Write ``doc`` as JSON; floats keep repr precision (json does that)."""
    try:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(json.dumps(doc, indent=1, allow_nan=False) + "\n")
    except OSError as exc:
        fail(f"{path}: cannot write: {exc.strerror or exc}")
    except ValueError as exc:
        fail(f"{path}: result contains NaN or inf ({exc})")


def write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` (e.g. a PNG) to ``path``, creating its folder; an error ends the command."""
    try:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_bytes(data)
    except OSError as exc:
        fail(f"{path}: cannot write: {exc.strerror or exc}")


def load_document(path: Path, validate: Callable[[Any], T], what: str) -> T:
    """``validate`` the JSON document at ``path``; bad input ends the command with one line.

    A validation error (model validation, a module assembly) is printed as it
    is, ``<path>: <field>: <reason>``; a document of another shape (a
    ``ValueError``, ``TypeError`` or ``KeyError`` in ``validate``) as not a
    valid ``what`` document.
    """
    from kinematics.modules import AssemblyError
    from kinematics.validation import ModelValidationError

    doc = read_json(path)
    try:
        return validate(doc)
    except ModelValidationError as exc:
        fail_all(str(path), [str(e) for e in exc.errors] or [str(exc)])
    except AssemblyError as exc:
        fail(f"{path}: {exc}")
    except (ValueError, TypeError, KeyError) as exc:
        fail(f"{path}: not a valid {what} document ({exc})")


def load_robot_file(path: Path) -> Any:
    """The robot of a ``parcal.robot/1`` or ``parcal.assembly/1`` file (validated)."""
    from kinematics.modules import ASSEMBLY_FORMAT, compile_assembly
    from kinematics.validation import validate_robot_document

    def validate(doc: Any) -> Any:
        if isinstance(doc, dict) and doc.get("format") == ASSEMBLY_FORMAT:
            doc = compile_assembly(doc).to_dict()
        return validate_robot_document(doc)

    return load_document(path, validate, "parcal.robot/1")


def load_session_file(path: Path, robot: Any) -> Any:
    """The session of a ``parcal.session/1`` file, validated against ``robot``."""
    from calibration.validation import validate_session_document

    return load_document(
        path, lambda doc: validate_session_document(doc, robot), "parcal.session/1"
    )


def parse_options(items: list[str]) -> dict[str, Any]:
    """``--option KEY=VALUE`` items as a dict (VALUE parsed as JSON, else kept as text)."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            fail(f"--option: {item!r}: expected KEY=VALUE")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out
