"""The house rules, checked by tools: layers and cycles (import-linter), private names.

``lint-imports`` runs the contracts in pyproject.toml (``[tool.importlinter]``:
kinematics < calibration < devices < service < workers < clients, no cycles
between sibling packages); ``tools/check_imports.py`` finds uses of another
package's private names (see its docstring for what a package is).
"""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tools"))

import check_imports  # noqa: E402  (tools/ is not a package)


def test_no_private_imports_across_packages() -> None:
    found = check_imports.find_violations(ROOT)
    assert [str(v) for v in found] == []


def _tree(tmp_path: Path, files: dict[str, str]) -> Path:
    for rel, text in files.items():
        p = tmp_path / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(textwrap.dedent(text))
    return tmp_path


def test_the_checker_finds_each_form_and_allows_a_unit_its_own_names(tmp_path: Path) -> None:
    root = _tree(
        tmp_path,
        {
            "service/__init__.py": "",
            "service/jobs/__init__.py": "",
            "service/jobs/service.py": "def _jsonable(x): return x\n",
            "service/jobs/views.py": "from service.jobs.service import _jsonable\n",
            "service/jobs/other.py": "from .service import _jsonable\n",
            "service/versions/__init__.py": "",
            "service/versions/a.py": "from service.jobs.service import _jsonable, public\n",
            "service/versions/b.py": """\
                from service.jobs import service as jsvc
                import service.jobs.service as js2
                import service.jobs.service

                jsvc._jsonable(1)
                js2._jsonable(2)
                service.jobs.service._jsonable(3)
                jsvc.__name__
                """,
            "service/versions/c.py": "from ..jobs.service import _jsonable\n",
            "workers/__init__.py": "",
            "workers/w.py": "from service.jobs._internal import thing\n",
            "devices/__init__.py": "",
            "devices/powercube/__init__.py": "",
            "devices/powercube/x.py": "from devices.powercube.y import _z\n",
        },
    )
    got = {(v.path, v.line, v.module, v.name) for v in check_imports.find_violations(root)}
    assert got == {
        ("service/versions/a.py", 1, "service.jobs.service", "_jsonable"),
        ("service/versions/b.py", 5, "service.jobs.service", "_jsonable"),
        ("service/versions/b.py", 6, "service.jobs.service", "_jsonable"),
        ("service/versions/b.py", 7, "service.jobs.service", "_jsonable"),
        ("service/versions/c.py", 1, "service.jobs.service", "_jsonable"),
        ("workers/w.py", 1, "service.jobs._internal", "_internal"),
    }
    # the command line: exit 1 and one line per use
    r = subprocess.run(
        [sys.executable, str(ROOT / "tools" / "check_imports.py"), str(root)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 1
    assert "service/versions/a.py:1: service.versions.a uses the private name" in r.stdout
    assert len(r.stdout.splitlines()) == 6


@pytest.mark.parametrize(
    ("module", "unit"),
    [
        ("service.jobs.service", "service.jobs"),
        ("service.deps", "service.deps"),
        ("service", "service"),
        ("devices.powercube.gateway", "devices"),
        ("workers.app", "workers"),
    ],
)
def test_units(module: str, unit: str) -> None:
    assert check_imports.unit_of(module) == unit


def test_import_linter_contracts_pass() -> None:
    """The layers and the acyclic-siblings contracts of pyproject.toml, by the installed tool."""
    tool = Path(sys.executable).with_name("lint-imports")
    assert tool.exists(), f"{tool}: import-linter is a dev dependency"
    r = subprocess.run(
        [str(tool), "--no-cache"], cwd=ROOT, capture_output=True, text=True, timeout=600
    )
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-2000:]
    assert "BROKEN" not in r.stdout and "0 broken" in r.stdout
