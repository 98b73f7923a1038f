"""What the console's browser tests do as a person would: sign in with the keyboard, Tab
to a control, read what is shown, and save a screenshot of the whole page.

Shared by the browser test modules (imported, not fixtures: each module keeps its own
server and browser). Screenshots go under the test's folder and, with
``PARCAL_SCREENSHOTS=1`` (``tools/console_screenshots.py``), to ``docs/img/console/``.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import pytest
from selenium.common.exceptions import StaleElementReferenceException
from selenium.webdriver.common.action_chains import ActionChains
from selenium.webdriver.common.by import By
from selenium.webdriver.common.keys import Keys
from selenium.webdriver.support.ui import WebDriverWait

ROOT = Path(__file__).resolve().parents[2]
DOC_SHOTS = ROOT / "docs" / "img" / "console"

#: ReDoc's sidebar always asks for its vendor's logo from a CDN (no option turns it off);
#: the docs' CSP blocks it before any request is made, and ReDoc then hides the image.
REDOC_LOGO = "https://cdn.redoc.ly/redoc/logo-mini.svg"

#: Form controls a screen reader could not name (no <label> and no aria-label).
UNLABELLED = """
return [...document.querySelectorAll('input:not([type=hidden]), select, textarea')]
  .filter(e => !(e.labels && e.labels.length) && !e.getAttribute('aria-label'))
  .map(e => e.outerHTML);
"""


def save_shot(browser: Any, folder: Path, name: str, docs: bool = True) -> Path:
    """A screenshot of the whole page (the window stretched to its height) as
    ``folder/name.png``; copied to docs/img/console/ when ``docs`` and
    ``PARCAL_SCREENSHOTS=1``."""
    height = browser.execute_script(
        "window.scrollTo(0, 0); return document.documentElement.scrollHeight"
    )
    browser.set_window_size(1280, min(max(900, int(height) + 120), 5000))
    out = folder / f"{name}.png"
    try:
        browser.save_screenshot(str(out))
    finally:
        browser.set_window_size(1280, 900)
    if docs and os.environ.get("PARCAL_SCREENSHOTS") == "1":
        DOC_SHOTS.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(out, DOC_SHOTS / f"{name}.png")
    return out


def errors(browser: Any) -> list[str]:
    """The JavaScript console's errors since the last call."""
    return [e["message"] for e in browser.get_log("browser") if e["level"] == "SEVERE"]


def page_wait(browser: Any, timeout: float, poll: float = 0.2) -> WebDriverWait[Any]:
    """A wait of at most ``timeout`` s that looks again (every ``poll`` s) when an element
    went stale: a page being replaced (a submit, a reload) leaves stale elements."""
    return WebDriverWait(
        browser, timeout, poll_frequency=poll, ignored_exceptions=(StaleElementReferenceException,)
    )


@contextmanager
def watched_walk(
    browser: Any, timeout: float, poll: float = 0.2, allowed: tuple[str, ...] = ()
) -> Iterator[WebDriverWait[Any]]:
    """A module's :func:`page_wait`; at the end, asserts that nothing of the whole walk
    logged an error on the JavaScript console (but errors containing one of ``allowed``)."""
    browser.get_log("browser")
    yield page_wait(browser, timeout, poll)
    logged = [e for e in errors(browser) if not any(a in e for a in allowed)]
    assert logged == [], logged


def path(browser: Any) -> str:
    return urlsplit(browser.current_url).path


def see(browser: Any, css: str) -> str:
    """The text of the visible element ``css`` (fails if it is hidden)."""
    el = browser.find_element(By.CSS_SELECTOR, css)
    assert el.is_displayed(), css
    return str(el.text)


def sign_in_as(browser: Any, wait: Any, url: str, token: str, role: str, target: str) -> None:
    """Sign in with the keyboard alone (the token field has the focus, Enter submits) and
    land on ``target``; signs out first if a session is open."""
    if browser.find_elements(By.ID, "sign-out"):
        browser.find_element(By.ID, "sign-out").click()
        wait.until(lambda b: path(b) == "/console/sign-in")
    browser.get(url + target)
    assert path(browser) == "/console/sign-in"
    focused = browser.switch_to.active_element
    assert focused.get_attribute("id") == "token"
    focused.send_keys(token + Keys.ENTER)
    wait.until(lambda b: path(b) == urlsplit(target).path)
    assert see(browser, "#who-role") == role


def tab_to(browser: Any, element_id: str, tabs: int = 80, press: str | None = Keys.ENTER) -> Any:
    """Move the focus with Tab until ``element_id`` has it, then press ``press`` there
    (None: nothing); returns the focused element."""
    for _ in range(tabs):
        ActionChains(browser).send_keys(Keys.TAB).perform()
        el = browser.switch_to.active_element
        if el.get_attribute("id") == element_id:
            if press is not None:
                el.send_keys(press)
            return el
    pytest.fail(f"Tab never reaches #{element_id}")
