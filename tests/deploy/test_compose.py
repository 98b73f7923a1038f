"""docker-compose.yml: valid against the compose specification, and wired as documented.

There is no Docker engine here, so the file is checked against the compose JSON Schema
shipped with check-jsonschema, and its wiring (services, healthchecks, environment) is
checked against what the parcal commands expect.
"""

from __future__ import annotations

import shlex
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[2]
COMPOSE = ROOT / "docker-compose.yml"
CHECK = Path(sys.executable).with_name("check-jsonschema")


def load() -> dict[str, Any]:
    doc: dict[str, Any] = yaml.safe_load(COMPOSE.read_text())
    return doc


def test_valid_against_compose_spec() -> None:
    proc = subprocess.run(
        [str(CHECK), "--builtin-schema", "vendor.compose-spec", str(COMPOSE)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_an_invalid_file_is_rejected(tmp_path: Path) -> None:
    # The validator must be able to fail: a service with a misspelt key is refused.
    bad = tmp_path / "compose.yml"
    bad.write_text("services:\n  api:\n    imagee: parcal\n")
    proc = subprocess.run(
        [str(CHECK), "--builtin-schema", "vendor.compose-spec", str(bad)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode != 0


def test_services_and_healthchecks() -> None:
    services = load()["services"]
    assert set(services) >= {"api", "worker", "beat", "redis", "postgres", "controller-sim"}
    for name in ("api", "worker", "redis", "postgres", "controller-sim"):
        assert "healthcheck" in services[name], name
    env = services["api"]["environment"]
    assert env["PARCAL_DATABASE_URL"].startswith("postgresql+psycopg://")
    assert env["PARCAL_BROKER_URL"].startswith("redis://redis:6379")
    assert services["worker"]["environment"]["PARCAL_BROKER_URL"] == env["PARCAL_BROKER_URL"]


@pytest.mark.parametrize("service", ["api", "worker", "beat", "controller-sim"])
def test_commands_are_real_parcal_commands(service: str) -> None:
    """Each container's command parses with the real CLI (``--help`` appended)."""
    command = load()["services"][service]["command"]
    assert command[0] == "parcal"
    parcal = Path(sys.executable).with_name("parcal")
    proc = subprocess.run(
        [str(parcal), *command[1:], "--help"], capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 0, f"{shlex.join(command)}: {proc.stderr}"
