"""Helpers shared by the CLI command modules."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any, NoReturn

import typer


def fail(message: str, code: int = 2) -> NoReturn:
    """Print ``parcal: <message>`` as one line on stderr and exit with ``code``."""
    one_line = " ".join(str(message).split())
    print(f"parcal: {one_line}", file=sys.stderr)
    raise typer.Exit(code)


def read_json(path: Path) -> Any:
    """Read a JSON file; a missing file or a parse error ends the command with one line."""
    try:
        text = Path(path).read_text()
    except OSError as exc:
        fail(f"{path}: cannot read: {exc.strerror or exc}")
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        fail(f"{path}: not valid JSON: {exc.msg} at line {exc.lineno} column {exc.colno}")


def write_json(path: Path, doc: Any) -> None:
    """Write ``doc`` as JSON; floats keep repr precision (json does that)."""
    try:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(json.dumps(doc, indent=1, allow_nan=False) + "\n")
    except OSError as exc:
        fail(f"{path}: cannot write: {exc.strerror or exc}")
    except ValueError as exc:
        fail(f"{path}: result contains NaN or inf ({exc})")
