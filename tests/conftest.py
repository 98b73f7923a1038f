"""Shared fixtures: real servers, skipped when unreachable unless PARCAL_REQUIRE_SERVICES=1."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from subprocess import PIPE
from typing import Any

import pytest

REQUIRE = os.environ.get("PARCAL_REQUIRE_SERVICES") == "1"
POSTGRES_URL = os.environ.get(
    "PARCAL_TEST_POSTGRES_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test"
)
REDIS_URL = os.environ.get("PARCAL_TEST_REDIS_URL", "redis://127.0.0.1:6379/0")
# The tests run controller simulators on fresh virtual channels and temporary sockets; the
# allow-list (PARCAL_CONTROLLERS, default: the data dir's can.sock) is off for them and
# tested on its own in tests/service/test_security.py (which passes its own settings).
os.environ.setdefault("PARCAL_CONTROLLERS", "*")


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


#: The ``parcal`` command of this interpreter's environment.
PARCAL = str(Path(sys.executable).with_name("parcal"))


@contextmanager
def controller_sim_process(sock: str, *options: str) -> Iterator[tuple[subprocess.Popen[str], str]]:
    """``parcal controller-sim --socket SOCK OPTIONS`` in its own session, once it is ready:
    the process and its ready line. SIGTERM to its group at the end."""
    cmd = [PARCAL, "controller-sim", "--socket", sock, *options]
    proc = subprocess.Popen(cmd, stdout=PIPE, stderr=PIPE, text=True, start_new_session=True)
    try:
        line = proc.stdout.readline() if proc.stdout is not None else ""
        assert line.startswith("parcal controller-sim: ready on"), line
        yield proc, line
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(10)


def wait_ready(proc: subprocess.Popen[str], base: str, timeout: float) -> None:
    """Poll ``base``/health/ready until it answers 200; fail with the output of ``proc`` if
    it exits first."""
    import httpx

    deadline = time.monotonic() + timeout
    while True:
        try:
            if httpx.get(f"{base}/health/ready", timeout=5).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        if proc.poll() is not None:
            out, err = proc.communicate()
            pytest.fail(f"{proc.args!r} exited with {proc.returncode} before ready:\n{out}\n{err}")
        assert time.monotonic() < deadline, f"{base} not ready in {timeout:g} s"
        time.sleep(0.2)


@contextmanager
def scratch_postgres(prefix: str) -> Iterator[str]:
    """A new, empty PostgreSQL database named ``<prefix>_<random>``: its URL. Dropped at the end."""
    from service.db import scratch_database

    require_server("PostgreSQL", "127.0.0.1", 5432)
    with scratch_database(POSTGRES_URL, prefix) as url:
        yield url


def schema_drift(data_dir: Path) -> list[Any]:
    """What Alembic's autogenerate finds between the models and a SQLite database in
    ``data_dir`` migrated to head (nothing, when the migrations match the models)."""
    from alembic.autogenerate import compare_metadata
    from alembic.runtime.migration import MigrationContext
    from sqlalchemy import create_engine

    import service.models  # noqa: F401  (fills Base.metadata)
    from service.db import Base, upgrade
    from service.settings import Settings

    settings = Settings(data_dir=data_dir)
    upgrade(settings)
    engine = create_engine(settings.resolved_database_url())
    try:
        with engine.connect() as conn:
            return list(compare_metadata(MigrationContext.configure(conn), Base.metadata))
    finally:
        engine.dispose()


def controller_sim_in_tmp(prefix: str) -> Iterator[Any]:
    """The thesis controller simulator on a socket in a new temporary directory (named
    ``prefix...``, short: a socket path is limited): its handle, stopped afterwards."""
    import tempfile

    from clients.api.demo import controller_sim

    with tempfile.TemporaryDirectory(prefix=prefix) as d, controller_sim(Path(d) / "c.sock") as h:
        yield h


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


# Modules whose tests share an expensive cached set-up (a module-level ``lru_cache``: the
# planning candidates, a calibrated robot, ...) run on one xdist worker, so the set-up is
# computed once instead of once per worker (test_planning: 115 s serial, 290 s spread).
_SHARED_SETUP = {
    "test_planning",
    "test_uncertainty",
    "test_integrated",
    "test_identifiability",
    "test_nonlinear",
    "test_end_effector",
    "test_ik",
    "test_fk",
    "test_workspace",
}


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        if _REDIS_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.xdist_group(name="redis"))
        elif item.path.stem in _SHARED_SETUP and item.path.parent.name in (
            "calibration",
            "kinematics",
        ):
            item.add_marker(pytest.mark.xdist_group(name=item.path.stem))


def _shared_dir() -> Path:
    """The project's shared/ folder: beside the checkout (CI), else the workplace copy."""
    here = Path(__file__).resolve().parents[1]
    for candidate in (here.parent / "shared", Path("/work/shared")):
        if (candidate / "formats").is_dir():
            return candidate
    return here.parent / "shared"


SHARED = _shared_dir()


# Hypothesis profiles (docs/testing.md). CI runs hypothesis derandomized (the same examples
# on every run, so a submission's CI result is reproducible); local runs keep exploring new
# examples; `make fuzz` (HYPOTHESIS_PROFILE=fuzz) explores at random with FUZZ_SCALE times
# the examples. HYPOTHESIS_PROFILE, when set, names the profile to load (an unknown name
# fails); otherwise CI=true loads "ci".
from hypothesis import settings as _hyp_settings  # noqa: E402

FUZZ_SCALE = 20
_hyp_settings.register_profile("ci", derandomize=True, print_blob=True)
_hyp_settings.register_profile(
    "fuzz",
    derandomize=False,
    max_examples=FUZZ_SCALE * _hyp_settings().max_examples,  # 20 x 100
    deadline=None,
    print_blob=True,
)
_HYP_PROFILE = os.environ.get("HYPOTHESIS_PROFILE") or (
    "ci" if os.environ.get("CI") == "true" else None
)
if _HYP_PROFILE:
    _hyp_settings.load_profile(_HYP_PROFILE)


def pytest_itemcollected(item: pytest.Item) -> None:
    """Under the fuzz profile, scale a test's own ``@settings(max_examples=n)`` too.

    A test's explicit settings win over the loaded profile, and the explicit budgets differ
    on purpose (an example costs ~5 ms in a Paden-Kahan property, ~50 ms in a fuzzed robot
    document), so the fuzz profile multiplies each budget by FUZZ_SCALE rather than setting
    one number, and turns derandomisation off where a test asked for it.
    """
    if _HYP_PROFILE != "fuzz":
        return
    fn = getattr(item, "obj", None)
    if fn is None or not getattr(fn, "is_hypothesis_test", False):
        return
    # @given and @settings keep the test's settings in this attribute (hypothesis 6)
    own = getattr(fn, "_hypothesis_internal_use_settings", None)
    if own is None:
        raise RuntimeError(
            f"{item.nodeid}: hypothesis keeps no settings on the test any more; "
            "update the fuzz scaling in tests/conftest.py"
        )
    profile_n = _hyp_settings().max_examples  # the fuzz profile's
    if own.max_examples == profile_n and not own.derandomize:
        return  # no budget of its own: already the profile's
    n = own.max_examples * (1 if own.max_examples == profile_n else FUZZ_SCALE)
    fn._hypothesis_internal_use_settings = _hyp_settings(own, max_examples=n, derandomize=False)
