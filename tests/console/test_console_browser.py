"""The console in headless Chromium: sign-in, fleet, version, live job, cancel, roles, sign-out.

Everything is checked as a person sees it: element text and visibility, the progress
bar's value, pixels on the residual curve's canvas, and a JavaScript console free of
errors. The job's worker is played by the test (it writes the progress rows and the
status the runner would), so the page is seen half-way through, deterministically.
Tests run in file order and share one browser: the sign-in of one is the next one's
starting point.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import pytest
from selenium.webdriver.common.action_chains import ActionChains
from selenium.webdriver.common.by import By
from selenium.webdriver.common.keys import Keys
from selenium.webdriver.remote.webelement import WebElement
from selenium.webdriver.support.ui import WebDriverWait
from sqlalchemy import update

from service.db import utcnow
from service.jobs.models import Job, JobProgress
from tests.console.browsing import UNLABELLED, watched_walk
from tests.console.conftest import ConsoleServer, make_robot, robot_doc, unique

pytestmark = pytest.mark.xdist_group(name="console")
METRIC = "mean_leg_end_distance_error_mm"
WAIT = 90  # s: pages take tens of seconds on a loaded 2-core host

#: Bluish pixels (the curve is #1d4e89) on the first residual canvas.
CURVE_PIXELS = """
const c = document.querySelector('canvas.residual-curve');
if (!c) return 0;
const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
let n = 0;
for (let i = 0; i < d.length; i += 4) if (d[i] < 120 && d[i + 2] > 100) n++;
return n;
"""


#: Form controls a screen reader could not name (no <label> and no aria-label).


@dataclass
class World:
    deployed_robot: str
    plain_robot: str
    deployed_version_id: int
    live_job: int
    cancel_job: int
    server: ConsoleServer


def _queued_job(srv: ConsoleServer, config_id: int) -> int:
    return srv.insert(
        Job(configuration_id=config_id, method="nonlinear", session_ids_json="[1, 2]")
    )


@pytest.fixture(scope="module")
def world(console_server: ConsoleServer) -> World:
    name = unique("cell-a")
    _, config_id = make_robot(console_server, name)
    plain = unique("cell-b")
    make_robot(console_server, plain)
    metrics = {
        "calibration": {
            "before": {"leg_end_distance_error_mm": {"mean": 1.25, "max": 3.5, "rms": 1.5}},
            "after": {"leg_end_distance_error_mm": {"mean": 0.0125, "max": 0.04, "rms": 0.02}},
        }
    }
    with console_server.api() as admin:
        r = admin.post(
            f"/configurations/{config_id}/versions",
            json={"robot": robot_doc(), "method": "nonlinear", "metrics": metrics},
        )
        assert r.status_code == 201, r.text
        version_id = r.json()["id"]
        r = admin.put(
            f"/configurations/{config_id}/aliases/deployed",
            json={"version_id": version_id},
            headers={"If-None-Match": "*"},
        )
        assert r.status_code in (200, 201), r.text
    return World(
        name,
        plain,
        version_id,
        _queued_job(console_server, config_id),
        _queued_job(console_server, config_id),
        console_server,
    )


def _path(browser: Any) -> str:
    return urlsplit(browser.current_url).path


def _text(browser: Any, css: str) -> str:
    el: WebElement = browser.find_element(By.CSS_SELECTOR, css)
    assert el.is_displayed(), css
    return str(el.text)


def _absent(browser: Any, css: str) -> bool:
    return not [e for e in browser.find_elements(By.CSS_SELECTOR, css) if e.is_displayed()]


def _sign_in(browser: Any, token: str) -> None:
    field = browser.find_element(By.ID, "token")
    label = browser.find_element(By.CSS_SELECTOR, "label[for=token]")
    assert label.text == "API token" and field.is_displayed()
    field.clear()
    field.send_keys(token)
    browser.find_element(By.CSS_SELECTOR, "#sign-in-form button[type=submit]").click()


@pytest.fixture(scope="module")
def wait(browser: Any) -> Iterator[WebDriverWait]:
    with watched_walk(browser, WAIT) as w:
        yield w


def test_sign_in_with_a_token(
    browser: Any, wait: WebDriverWait, console_server: ConsoleServer, screenshots: Path
) -> None:
    browser.get(console_server.url + "/")
    assert _path(browser) == "/console/sign-in"  # redirected, with the way back kept
    assert browser.execute_script(UNLABELLED) == []
    browser.save_screenshot(str(screenshots / "sign-in.png"))
    _sign_in(browser, "pcl_not-a-token")
    wait.until(lambda b: b.find_elements(By.ID, "sign-in-error"))
    assert "unknown or revoked" in _text(browser, "#sign-in-error")
    browser.get_log("browser")  # the 401 of the refused sign-in is logged; it is expected
    _sign_in(browser, console_server.tokens["viewer"])
    wait.until(lambda b: _path(b) == "/")
    assert _text(browser, "h1") == "Fleet"
    assert _text(browser, "#who-role") == "viewer"
    cookie = browser.get_cookie("parcal_session")
    assert cookie["httpOnly"] is True and cookie["sameSite"] == "Strict"
    assert "parcal_session" not in browser.execute_script("return document.cookie")


def test_fleet_shows_configuration_deployed_version_and_last_calibration(
    browser: Any, wait: WebDriverWait, world: World, screenshots: Path
) -> None:
    browser.get(world.server.url + "/?q=" + world.deployed_robot)
    row = browser.find_element(By.CSS_SELECTOR, "#fleet tbody tr")
    assert row.find_element(By.CSS_SELECTOR, "th").text == world.deployed_robot
    cells = [c.text for c in row.find_elements(By.CSS_SELECTOR, "td")]
    assert "legs" in cells[0] and "joints" in cells[0]
    assert cells[1] == "v1"
    # the deployed version's accuracy (calibration.after: the world has no held-out data)
    assert cells[2] == "0.0125 calibration"
    assert cells[3] == "ok"  # no drift alarm
    assert cells[4].startswith("v1 nonlinear") and "UTC" in cells[4]
    assert cells[5] == "none scheduled"
    assert browser.execute_script(UNLABELLED) == []
    browser.save_screenshot(str(screenshots / "fleet.png"))
    # search with the form, as a person would
    box = browser.find_element(By.ID, "q")
    box.clear()
    box.send_keys(world.plain_robot)
    browser.find_element(By.CSS_SELECTOR, "form.search button").click()
    wait.until(lambda b: world.plain_robot in b.current_url)
    rows = browser.find_elements(By.CSS_SELECTOR, "#fleet tbody tr")
    assert [r.find_element(By.CSS_SELECTOR, "th").text for r in rows] == [world.plain_robot]
    assert rows[0].find_elements(By.CSS_SELECTOR, "td")[1].text == "not deployed"
    # and to the deployed version's page through its link
    browser.get(world.server.url + "/?q=" + world.deployed_robot)
    browser.find_element(By.CSS_SELECTOR, "#fleet td.deployed a").click()
    wait.until(lambda b: _path(b) == f"/console/versions/{world.deployed_version_id}")
    assert _text(browser, "h1").startswith("Model version v1")
    assert _text(browser, "#version-aliases") == "deployed"
    metrics = {
        r.find_element(By.CSS_SELECTOR, "th").text: [
            c.text for c in r.find_elements(By.CSS_SELECTOR, "td")
        ]
        for r in browser.find_elements(By.CSS_SELECTOR, "#metrics tbody tr")
    }
    assert metrics["calibration.after.leg_end_distance_error_mm"] == ["0.0125", "0.04", "0.02"]
    assert metrics["calibration.before.leg_end_distance_error_mm"] == ["1.25", "3.5", "1.5"]
    browser.save_screenshot(str(screenshots / "version.png"))


def test_a_viewer_gets_no_cancel_button_and_a_forged_post_is_refused(
    browser: Any, console_server: ConsoleServer, world: World, screenshots: Path
) -> None:
    browser.get(console_server.url + f"/console/jobs/{world.cancel_job}")
    assert _text(browser, "#job-status") == "queued"
    assert _absent(browser, "#cancel-form")
    status = browser.execute_async_script(
        """
        const done = arguments[arguments.length - 1];
        const csrf = document.querySelector('input[name=csrf_token]').value;
        fetch(arguments[0], {method: 'POST', headers: {'X-CSRF-Token': csrf}})
          .then(r => done(r.status), e => done(String(e)));
        """,
        f"/console/jobs/{world.cancel_job}/cancel",
    )
    assert status == 403
    browser.get_log("browser")  # the refused fetch is logged as a failed request: expected
    with console_server.api("viewer") as api:
        assert api.get(f"/jobs/{world.cancel_job}").json()["status"] == "queued"


def test_sign_out(browser: Any, wait: WebDriverWait, console_server: ConsoleServer) -> None:
    browser.find_element(By.ID, "sign-out").click()
    wait.until(lambda b: _path(b) == "/console/sign-in")
    assert browser.get_cookie("parcal_session") is None
    browser.get(console_server.url + "/")
    assert _path(browser) == "/console/sign-in"
    # with the keyboard alone: the token field has the focus, Enter submits
    focused = browser.switch_to.active_element
    assert focused.get_attribute("id") == "token"
    focused.send_keys(console_server.tokens["operator"] + Keys.ENTER)
    wait.until(lambda b: _path(b) == "/")
    assert _text(browser, "#who-role") == "operator"


def _play_worker(srv: ConsoleServer, job_id: int, half: threading.Event) -> None:
    """What the runner writes: running, six iterations, (wait), nine more, succeeded."""
    with srv.db.transaction() as s:
        s.execute(
            update(Job)
            .where(Job.id == job_id)
            .values(status="running", started_at=utcnow(), attempt=1)
        )
    for it in range(1, 16):
        if it == 7:
            half.wait(WAIT)
        with srv.db.transaction() as s:
            s.add(
                JobProgress(
                    job_id=job_id, attempt=1, iteration=it, metric=METRIC, value=2.0 * 0.7**it
                )
            )
    with srv.db.transaction() as s:
        s.execute(
            update(Job).where(Job.id == job_id).values(status="succeeded", finished_at=utcnow())
        )


def test_a_job_page_follows_the_job_live(
    browser: Any, wait: WebDriverWait, world: World, screenshots: Path
) -> None:
    browser.get(world.server.url + f"/console/jobs/{world.live_job}")
    assert _text(browser, "#job-status") == "queued"
    assert browser.find_element(By.ID, "cancel-job").is_displayed()
    bar = browser.find_element(By.ID, "job-progress")
    assert bar.get_property("max") == 50 and bar.get_property("value") == 0
    half = threading.Event()
    worker = threading.Thread(target=_play_worker, args=(world.server, world.live_job, half))
    worker.start()
    try:
        # half-way: the bar, the status and the curve moved without a reload
        wait.until(lambda b: b.find_element(By.ID, "job-progress").get_property("value") == 6)
        assert _text(browser, "#job-status") == "running"
        assert _text(browser, "#job-iteration") == "iteration 6 of at most 50"
        assert browser.execute_script(CURVE_PIXELS) > 200
        caption = _text(browser, "#curves figcaption")
        assert caption.startswith("mean leg end distance error (mm) per iteration")
        assert caption.endswith("at iteration 6")
        browser.save_screenshot(str(screenshots / "job-running.png"))
    finally:
        half.set()
        worker.join(WAIT)
    # finished: the page reloads once, replays the stream to its end and shows the result
    wait.until(lambda b: b.find_elements(By.CSS_SELECTOR, "#job[data-stream=ended]"))
    assert _text(browser, "#job-status") == "succeeded"
    assert browser.find_element(By.ID, "job-progress").get_property("value") == 50
    assert _text(browser, "#curves figcaption").endswith("at iteration 15")
    assert _absent(browser, "#cancel-form")
    assert browser.execute_script(CURVE_PIXELS) > 200
    browser.save_screenshot(str(screenshots / "job-succeeded.png"))


def test_an_operator_cancels_a_job(
    browser: Any, wait: WebDriverWait, console_server: ConsoleServer, world: World
) -> None:
    browser.get(console_server.url + f"/console/jobs/{world.cancel_job}")
    # with the keyboard alone: Tab to the button, Enter presses it
    for _ in range(20):
        ActionChains(browser).send_keys(Keys.TAB).perform()
        if browser.switch_to.active_element.get_attribute("id") == "cancel-job":
            break
    else:
        pytest.fail("Tab never reaches the cancel button")
    browser.switch_to.active_element.send_keys(Keys.ENTER)
    wait.until(lambda b: b.find_element(By.ID, "job-status").text == "cancelled")
    assert _path(browser) == f"/console/jobs/{world.cancel_job}"
    assert _absent(browser, "#cancel-form")
    with console_server.api("viewer") as api:
        assert api.get(f"/jobs/{world.cancel_job}").json()["status"] == "cancelled"
