"""Shared fixtures: real servers, skipped when unreachable unless PARCAL_REQUIRE_SERVICES=1."""

from __future__ import annotations

import os
import socket
from pathlib import Path

import pytest

REQUIRE = os.environ.get("PARCAL_REQUIRE_SERVICES") == "1"
POSTGRES_URL = os.environ.get(
    "PARCAL_TEST_POSTGRES_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test"
)
REDIS_URL = os.environ.get("PARCAL_TEST_REDIS_URL", "redis://127.0.0.1:6379/0")


def _reachable(host: str, port: int) -> bool:
    try:
        with socket.create_connection((host, port), timeout=1.0):
            return True
    except OSError:
        return False


def require_server(name: str, host: str, port: int) -> None:
    """Skip the test if the server is down, or fail when services are required (CI)."""
    if _reachable(host, port):
        return
    msg = f"{name} at {host}:{port} is unreachable"
    if REQUIRE:
        pytest.fail(msg + " and PARCAL_REQUIRE_SERVICES=1")
    pytest.skip(msg)


@pytest.fixture
def postgres_url() -> str:
    require_server("PostgreSQL", "127.0.0.1", 5432)
    return POSTGRES_URL


@pytest.fixture
def redis_url() -> str:
    require_server("Redis", "127.0.0.1", 6379)
    return REDIS_URL


# Tests that use the real Redis broker share one server (and one of them restarts it), so
# they run one after another on a single xdist worker (`--dist loadgroup`).
_REDIS_FIXTURES = {"redis_url", "redis_world", "pg_redis_world"}


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        if _REDIS_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.xdist_group(name="redis"))


def _shared_dir() -> Path:
    """The project's shared/ folder: beside the checkout (CI), else the workplace copy."""
    here = Path(__file__).resolve().parents[1]
    for candidate in (here.parent / "shared", Path("/work/shared")):
        if (candidate / "formats").is_dir():
            return candidate
    return here.parent / "shared"


SHARED = _shared_dir()


# CI runs hypothesis derandomized (the same examples on every run, so a submission's CI
# result is reproducible); local runs keep exploring new examples.
from hypothesis import settings as _hyp_settings  # noqa: E402

_hyp_settings.register_profile("ci", derandomize=True, print_blob=True)
if os.environ.get("CI") == "true":
    _hyp_settings.load_profile("ci")
