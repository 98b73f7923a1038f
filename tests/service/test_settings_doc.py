"""docs/operations.md lists every PARCAL_* setting of the service and the workers, with
the default the code has (so a new setting cannot go undocumented)."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

from service.settings import Settings
from workers.settings import WorkerSettings

DOC = Path(__file__).resolve().parents[2] / "docs" / "operations.md"


def _doc_rows() -> dict[str, str]:
    text = DOC.read_text()
    section = text[text.index("## Settings (environment") : text.index("## Databases")]
    rows: dict[str, str] = {}
    for line in section.splitlines():
        m = re.match(r"^\| `(PARCAL_[A-Z0-9_]+)` \| ([^|]*) \|", line)
        if m:
            assert m[1] not in rows, f"{m[1]} is listed twice"
            rows[m[1]] = m[2].strip()
    return rows


def _fields() -> dict[str, Any]:
    out: dict[str, Any] = {}
    for model in (Settings, WorkerSettings):
        for name, field in model.model_fields.items():
            out.setdefault(f"PARCAL_{name.upper()}", field.default)
    return out


def test_every_setting_is_in_the_table_and_nothing_else() -> None:
    doc, code = set(_doc_rows()), set(_fields())
    assert not code - doc, f"settings missing from docs/operations.md: {sorted(code - doc)}"
    assert not doc - code, f"docs/operations.md lists unknown settings: {sorted(doc - code)}"


def test_the_documented_defaults_are_the_code_defaults() -> None:
    rows = _doc_rows()
    for name, default in _fields().items():
        cell = rows[name].strip("`")
        if isinstance(default, bool):
            assert cell == str(default).lower(), (name, cell, default)
        elif isinstance(default, int | float):
            assert float(cell) == float(default), (name, cell, default)
        elif default is None:
            # unset, or the derived default the code computes (named in the cell)
            assert cell == "unset" or "<data dir>" in cell, (name, cell)
        else:
            assert cell.strip("./") == str(default).strip("./"), (name, cell, default)
