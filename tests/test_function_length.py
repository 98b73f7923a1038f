"""No function in the product packages is longer than 80 lines unless it says why.

Runs ``tools/long_functions.py`` on the repository (the gate) and on a small
made-up tree (the tool finds a long function, names methods by their class,
and an allow-list entry lets it pass).
"""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path
from types import ModuleType

import pytest

ROOT = Path(__file__).resolve().parents[1]
TOOL = ROOT / "tools" / "long_functions.py"


def _tool() -> ModuleType:
    spec = importlib.util.spec_from_file_location("long_functions", TOOL)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_no_unexplained_long_function_in_the_repository() -> None:
    out = subprocess.run(
        [sys.executable, str(TOOL)], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stdout + out.stderr


def test_every_allowed_entry_names_a_reason() -> None:
    for key, reason in _tool().ALLOWED.items():
        assert "::" in key and key.split("::")[0].split("/")[0] in _tool().PACKAGES, key
        assert len(reason) > 20, key


def _write_tree(root: Path, body_lines: int) -> None:
    """``calibration/m.py``: a short function and a method ``K.long`` (line 6)."""
    pkg = root / "calibration"
    pkg.mkdir()
    body = "".join(f"        x{i} = {i}\n" for i in range(body_lines))
    head = "def short():\n    return 1\n\n\nclass K:\n    def long(self):\n"
    (pkg / "m.py").write_text(head + body + "        return 0\n")


@pytest.mark.parametrize(("body_lines", "found"), [(78, False), (79, True)])
def test_finds_functions_longer_than_the_limit(
    tmp_path: Path, body_lines: int, found: bool
) -> None:
    # def line + body + return: 81 lines with a 79-line body (too long), 80 with 78 (fine)
    _write_tree(tmp_path, body_lines)
    rows = list(_tool().long_functions(tmp_path))
    assert rows == ([("calibration/m.py", 6, "K.long", body_lines + 2)] if found else [])


def test_exit_code_and_allow_list(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _write_tree(tmp_path, 100)
    tool = _tool()
    assert tool.main(["--root", str(tmp_path)]) == 1
    assert "calibration/m.py:6 K.long 102" in capsys.readouterr().out
    tool.ALLOWED = {"calibration/m.py::K.long": "numerical kernel: a test's reason"}
    assert tool.main(["--root", str(tmp_path)]) == 0
    assert "(allowed: numerical kernel" in capsys.readouterr().out
