"""/docs and /redoc render in a real browser with no network beyond the service itself."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from selenium.webdriver.common.by import By
from selenium.webdriver.support.ui import WebDriverWait

from tests.console.browsing import REDOC_LOGO
from tests.console.browsing import errors as _errors
from tests.console.conftest import ConsoleServer

# one worker runs every console module: one server, and one browser per module
pytestmark = pytest.mark.xdist_group(name="console")


def _external_requests(browser: Any, base: str) -> list[str]:
    """Every resource the page loaded (or tried to) that is not on the service."""
    names: list[str] = browser.execute_script(
        "return performance.getEntriesByType('resource').map(e => e.name)"
    )
    return [n for n in names if not n.startswith(base) and not n.startswith(("data:", "blob:"))]


def _absent(browser: Any, css: str) -> bool:
    return not [e for e in browser.find_elements(By.CSS_SELECTOR, css) if e.is_displayed()]


def test_swagger_ui_lists_the_operations_offline(
    browser: Any, console_server: ConsoleServer, screenshots: Path
) -> None:
    browser.get_log("browser")  # start from an empty console
    browser.get(console_server.url + "/docs")
    wait = WebDriverWait(browser, 60)
    wait.until(lambda b: len(b.find_elements(By.CSS_SELECTOR, ".opblock")) > 20)
    ops = browser.find_elements(By.CSS_SELECTOR, ".opblock")
    assert all(op.is_displayed() for op in ops[:5])
    paths = {e.text for e in browser.find_elements(By.CSS_SELECTOR, ".opblock-summary-path")}
    assert {"/robots", "/jobs/{job_id}/events", "/health/live"} <= paths
    title = browser.find_element(By.CSS_SELECTOR, ".info h1.title").text
    assert title.startswith("parcal")
    browser.save_screenshot(str(screenshots / "docs.png"))
    assert _external_requests(browser, console_server.url) == []
    assert _errors(browser) == []


def test_redoc_renders_the_reference_offline(
    browser: Any, console_server: ConsoleServer, screenshots: Path
) -> None:
    browser.get_log("browser")
    browser.get(console_server.url + "/redoc")
    wait = WebDriverWait(browser, 60)
    wait.until(lambda b: len(b.find_elements(By.CSS_SELECTOR, "li[data-item-id]")) > 20)
    heading = browser.find_element(By.CSS_SELECTOR, ".api-info h1")
    assert heading.is_displayed() and heading.text.startswith("parcal")
    menu = {e.text.strip().lower() for e in browser.find_elements(By.CSS_SELECTOR, "li label")}
    assert {"robots", "jobs", "versions"} <= menu
    browser.save_screenshot(str(screenshots / "redoc.png"))
    assert _external_requests(browser, console_server.url) == [REDOC_LOGO]
    [blocked] = _errors(browser)  # the logo's one attempt, refused by the CSP: no request
    assert REDOC_LOGO in blocked and "Content Security Policy" in blocked
    assert "has been blocked" in blocked
    assert _absent(browser, "img[alt='redocly logo']")
