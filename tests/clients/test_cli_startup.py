"""``parcal`` starts fast: what ``--help``, ``health`` and an offline command import.

A wall-time bound would be flaky on a loaded 2-core host, so these tests check the
import set instead, with ``python -X importtime`` in a fresh interpreter: ``--help``
imports neither numpy, scipy, httpx, pydantic, rich nor the API client (nor the
kinematics, calibration and service packages); ``health`` adds pydantic (typer's own
parameter coercion) but not httpx or the client; a remote command imports the client
but not numpy or scipy; an offline command imports numpy but not httpx. The times
themselves are in docs/cli.md, "Start-up time".
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
ROBOT = ROOT / "kinematics" / "data" / "thesis_robot.json"
CLOSED = "http://127.0.0.1:9"  # nothing listens on the discard port

HEAVY = ("numpy", "scipy", "httpx", "clients.api.client", "clients.api.models")


#: Runs ``parcal ARGS`` and, however it ends, writes the names in ``sys.modules`` to the file
#: named by argv[1] (modules that importlib loads are not all in ``-X importtime``'s list).
CODE = """
import json, sys
out, sys.argv = sys.argv[1], ['parcal', *sys.argv[2:]]
try:
    from clients.api.cli import main
    main()
finally:
    open(out, 'w').write(json.dumps(sorted(sys.modules)))
"""


def imported(tmp_path: Path, *args: str, env: dict[str, str] | None = None) -> tuple[set[str], str]:
    """The modules that ``parcal ARGS`` imports (``-X importtime`` and ``sys.modules`` at
    its end), and its stdout."""
    listing = tmp_path / "modules.json"
    clean = {k: v for k, v in os.environ.items() if not k.startswith("PARCAL_")}
    proc = subprocess.run(
        [sys.executable, "-X", "importtime", "-c", CODE, str(listing), *args],
        capture_output=True,
        text=True,
        timeout=120,
        env={**clean, **(env or {})},
        cwd=ROOT,
    )
    names = set(json.loads(listing.read_text()))
    for line in proc.stderr.splitlines():
        if line.startswith("import time:") and "|" in line:
            names.add(line.rsplit("|", 1)[1].strip())
    return names, proc.stdout


def test_help_imports_no_numpy_httpx_scipy_pydantic_rich_or_client(tmp_path: Path) -> None:
    mods, out = imported(tmp_path, "--help")
    assert "calibrate" in out and "health" in out  # the help was printed
    assert "typer" in mods and "clients.api.remote" in mods
    for heavy in (*HEAVY, "pydantic", "rich", "kinematics", "calibration", "service"):
        assert heavy not in mods, f"parcal --help imports {heavy}"


def test_group_help_is_as_light(tmp_path: Path) -> None:
    mods, out = imported(tmp_path, "jobs", "--help")
    assert "submit" in out
    for heavy in (*HEAVY, "rich"):
        assert heavy not in mods, f"parcal jobs --help imports {heavy}"


def test_health_needs_no_httpx_and_no_client(tmp_path: Path) -> None:
    mods, _ = imported(tmp_path, "health", "--url", CLOSED)
    assert "urllib.request" in mods
    for heavy in HEAVY:
        assert heavy not in mods, f"parcal health imports {heavy}"


def test_a_remote_command_imports_the_client_but_no_numpy(tmp_path: Path) -> None:
    mods, _ = imported(tmp_path, "robots", "list", "--url", CLOSED, env={"PARCAL_TOKEN": "x"})
    assert "clients.api.client" in mods and "httpx" in mods
    for heavy in ("numpy", "scipy"):
        assert heavy not in mods, f"parcal robots list imports {heavy}"


def test_an_offline_command_imports_numpy_but_no_httpx(tmp_path: Path) -> None:
    mods, out = imported(tmp_path, "robot", "validate", str(ROBOT))
    assert "valid parcal.robot/1" in out
    assert "numpy" in mods
    for heavy in ("httpx", "clients.api.client"):
        assert heavy not in mods, f"parcal robot validate imports {heavy}"


@pytest.mark.parametrize("module", ["clients.api.cli"])
def test_importing_the_cli_module_is_light(module: str) -> None:
    proc = subprocess.run(
        [sys.executable, "-X", "importtime", "-c", f"import {module}"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
    )
    names = {ln.rsplit("|", 1)[1].strip() for ln in proc.stderr.splitlines() if "|" in ln}
    assert module in names
    for heavy in (*HEAVY, "pydantic", "rich"):
        assert heavy not in names, f"import {module} imports {heavy}"


def test_default_url_is_the_clients() -> None:
    from clients.api.client import DEFAULT_URL
    from clients.api.remote import DEFAULT_URL as CLI_DEFAULT

    assert CLI_DEFAULT == DEFAULT_URL


def test_the_installed_packages_are_byte_compiled() -> None:
    """``make setup`` compiles what it installs (UV_COMPILE_BYTECODE) and the project's own
    packages (``make bytecode``): with PYTHONDONTWRITEBYTECODE set, as on the CI host, each
    ``parcal`` call otherwise compiled typer, click and pydantic from source (~0.25 s)."""
    import importlib.util

    import typer

    for name in ("typer", "clients.api.cli"):
        spec = importlib.util.find_spec(name)
        assert spec is not None and spec.origin is not None
        cached = importlib.util.cache_from_source(spec.origin)
        assert Path(cached).is_file(), f"{name} has no compiled bytecode at {cached}"
    assert typer.__file__ is not None
