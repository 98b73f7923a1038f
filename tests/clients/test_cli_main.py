"""The ``parcal`` entry point: usage errors are one line on stderr, never a traceback."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

PARCAL = Path(sys.executable).with_name("parcal")


def run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(PARCAL), *args], capture_output=True, text=True, timeout=60)


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (("fk",), "Missing argument"),
        (("no-such-command",), "No such command"),
        (("robot", "validate", "--no-such-option", "x.json"), "No such option"),
    ],
)
def test_usage_errors_are_one_line(args: tuple[str, ...], needle: str) -> None:
    proc = run(*args)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("parcal: ")
    assert needle in lines[0]
    assert "Traceback" not in proc.stderr


def test_version_and_help() -> None:
    proc = run("version")
    assert proc.returncode == 0
    assert proc.stdout.strip().count(".") == 2
    proc = run("--help")
    assert proc.returncode == 0
    for command in ("fk", "ik", "workspace", "calibrate", "simulate", "robot"):
        assert command in proc.stdout
