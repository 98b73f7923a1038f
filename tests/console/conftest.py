"""Fixtures of the console tests: a real uvicorn server and a headless Chromium.

The server is the whole app (``create_app``) on a SQLite data dir in tmp, served by
uvicorn in a thread on a free port: the browser talks HTTP to it exactly as an
operator's would. Chromium is Debian's (``chromium`` + ``chromium-driver``; .ci/run
installs them); without it the browser tests skip, or fail when
``PARCAL_REQUIRE_SERVICES=1`` (CI), like the other real-server fixtures. One browser
per test module (module-scoped): starting Chromium costs seconds on a loaded host.
"""

from __future__ import annotations

import copy
import os
import shutil
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import pytest

from service.db import Database
from service.settings import Settings
from tests.conftest import REQUIRE

ADMIN = "pcl_console-bootstrap-admin-token-0123456789"
CHROMIUM = "/usr/bin/chromium"
CHROMEDRIVER = "/usr/bin/chromedriver"

os.environ.setdefault("PARCAL_COMPUTE_PREWARM", "0")
os.environ.setdefault("SE_OFFLINE", "true")  # Selenium Manager must never fetch a driver


@dataclass
class ConsoleServer:
    """The live app: its base URL, database and one API token per role."""

    url: str
    db: Database
    tokens: dict[str, str]
    robots: dict[str, int] = field(default_factory=dict)

    def api(self, role: str = "admin") -> httpx.Client:
        return httpx.Client(
            base_url=self.url,
            headers={"Authorization": f"Bearer {self.tokens[role]}"},
            timeout=60.0,
        )

    def insert(self, row: Any) -> int:
        """Store the ORM object ``row`` (as a worker would write it) in a transaction of
        its own; its id."""
        with self.db.transaction() as s:
            s.add(row)
            s.flush()
            return int(row.id)


def robot_doc() -> dict[str, Any]:
    from kinematics.examples import thesis_robot_document

    return copy.deepcopy(thesis_robot_document())


@pytest.fixture(scope="session")
def console_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ConsoleServer]:
    from tests.service.conftest import uvicorn_app

    data = tmp_path_factory.mktemp("console")
    settings = Settings(data_dir=data, bootstrap_token=ADMIN, log_level="WARNING")
    with uvicorn_app(settings) as (url, app):
        srv = ConsoleServer(url, app.state.db, {"admin": ADMIN})
        with srv.api() as admin:
            for role in ("viewer", "operator"):
                r = admin.post("/tokens", json={"name": f"console-{role}", "role": role})
                assert r.status_code == 201, r.text
                srv.tokens[role] = r.json()["token"]
        yield srv


def unique(prefix: str) -> str:
    return f"{prefix}-{uuid.uuid4().hex[:8]}"


def make_robot(srv: ConsoleServer, name: str) -> tuple[int, int]:
    """(robot id, configuration id) of a new robot with the thesis model."""
    with srv.api() as admin:
        r = admin.post("/robots", json={"name": name, "robot": robot_doc()})
        assert r.status_code == 201, r.text
        return r.json()["id"], r.json()["configuration"]["id"]


def require_chromium() -> None:
    """Skip when Debian's chromium or its driver is missing; fail instead in CI."""
    missing = [p for p in (CHROMIUM, CHROMEDRIVER) if shutil.which(p) is None]
    if not missing:
        return
    msg = f"{', '.join(missing)} not installed (apt-get install chromium chromium-driver)"
    if REQUIRE:
        pytest.fail(msg + " and PARCAL_REQUIRE_SERVICES=1")
    pytest.skip(msg)


@pytest.fixture(scope="module")
def browser(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Any]:
    """Headless Chromium through Selenium, with every host but 127.0.0.1 unresolvable.

    The host-resolver rule is the "air-gapped factory network": a page that reaches
    for a CDN fails to load it (and logs the failure on the console, which the tests
    read).
    """
    require_chromium()
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for arg in (
        "--headless=new",
        "--no-sandbox",  # root in CI
        "--disable-dev-shm-usage",
        "--disable-gpu",
        "--window-size=1280,900",
        "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        f"--user-data-dir={tmp_path_factory.mktemp('chromium-profile')}",
    ):
        opts.add_argument(arg)
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(options=opts, service=Service(executable_path=CHROMEDRIVER))
    driver.set_page_load_timeout(60)
    try:
        yield driver
    finally:
        driver.quit()


@pytest.fixture(scope="module")
def screenshots(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Where the browser tests save a screenshot of each page they look at."""
    return tmp_path_factory.mktemp("screenshots")
