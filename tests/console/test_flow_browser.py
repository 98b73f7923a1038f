"""The whole operator flow in headless Chromium, through the console only (issue 13, item 4).

A person signs in, creates a robot from its model file, uploads two measurement
sessions, starts a calibration job and watches it finish, approves the version,
deploys it to the controller simulator and sees it verified, and resumes a workflow
that failed because its controller was off. Nothing is written behind the browser's
back: the server runs the real embedded worker (jobs, deployments, workflow steps in a
child process) and the thesis controller simulator on a Unix socket, as ``parcal demo``
does. The one API call is the start of the workflow (the console has no form for a
module assembly yet); the outage is real (no simulator listens on its socket until the
test starts one, before the person presses Resume).

Every page is saved as a screenshot under the test's folder (and docs/img/console/
with ``PARCAL_SCREENSHOTS=1``: ``tools/console_screenshots.py``). The main forms are
used with the keyboard alone, and every page's form controls have labels.

The HTTP tests at the end check the new forms' rules without a browser: CSRF and role
as the API enforces them, and errors that name the field or the line and column.
"""

from __future__ import annotations

import json
import re
import tempfile
import time
from collections.abc import Iterator
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import pytest
from selenium.common.exceptions import StaleElementReferenceException
from selenium.webdriver.common.by import By
from selenium.webdriver.common.keys import Keys
from selenium.webdriver.support.ui import Select, WebDriverWait

from tests.console.browsing import (
    REDOC_LOGO,
    UNLABELLED,
    path,
    save_shot,
    see,
    sign_in_as,
    tab_to,
    watched_walk,
)
from tests.console.conftest import ADMIN, robot_doc, unique

pytestmark = pytest.mark.xdist_group(name="console")
WAIT = 120  # s: pages and the worker take long on a loaded 2-core host
RUN = 600  # s: a whole workflow (collect, two calibrations, deploy) on a loaded host
PLAN = {"calibration_poses": 24, "end_effector_poses": 10, "validation_poses": 6}


@dataclass
class Flow:
    """The live stack: API + embedded worker + controller simulator, and the tokens."""

    url: str
    controller: str
    spare_socket: Path
    tokens: dict[str, str]
    files: Path
    stack: ExitStack
    ids: dict[str, int] = field(default_factory=dict)

    def api(self, role: str = "admin") -> httpx.Client:
        auth = {"Authorization": f"Bearer {self.tokens[role]}"}
        return httpx.Client(base_url=self.url, headers=auth, timeout=60.0)


@pytest.fixture(scope="module")
def flow(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Flow]:
    from clients.api.demo import controller_sim, start_server

    data = tmp_path_factory.mktemp("flow")
    with ExitStack() as stack:
        sock = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="pcf-")))
        sim = stack.enter_context(controller_sim(sock / "ctl.sock"))
        spare = sock / "spare.sock"  # allowed, but nothing listens until the test says so
        srv = start_server(
            data, token=ADMIN, controllers=f"{sim.bus_spec},hub://{spare}", worker=True
        )
        stack.callback(srv.stop)
        f = Flow(srv.url, sim.bus_spec, spare, {"admin": ADMIN}, data, stack)
        with f.api() as admin:
            for role, name in (("viewer", "floor-viewer"), ("operator", "floor-operator")):
                r = admin.post("/tokens", json={"name": name, "role": role})
                assert r.status_code == 201, r.text
                f.tokens[role] = r.json()["token"]
            r = admin.post("/tokens", json={"name": "line-lead", "role": "deployer"})
            assert r.status_code == 201, r.text
            f.tokens["deployer"] = r.json()["token"]
        yield f


def _session_files(folder: Path) -> tuple[Path, Path]:
    """Two session files measured on the simulated thesis robot (with the Table 6.1-6.2
    errors): 30 poses to calibrate from, 10 held out."""
    from calibration import simulation as sim
    from kinematics.examples import thesis_robot

    nominal = thesis_robot()
    true = sim.make_true_robot(nominal, sim.thesis_true_errors())
    noise = sim.NoiseModel(passive=sim.Noise("gauss", 1e-3), actuated=sim.Noise("gauss", 1e-3))
    out = []
    for name, n, seed in (("calibration", 30, 21), ("held-out", 10, 22)):
        p = folder / f"{name}.session.json"
        p.write_text(json.dumps(sim.simulate_session(true, n, seed, noise=noise).to_dict(nominal)))
        out.append(p)
    return out[0], out[1]


@pytest.fixture(scope="module")
def wait(browser: Any) -> Iterator[WebDriverWait[Any]]:
    # allowed: ReDoc's one attempt at its vendor's logo, which the CSP refuses before any
    # request (test_docs_browser.py checks it)
    with watched_walk(browser, WAIT, poll=0.25, allowed=(REDOC_LOGO,)) as w:
        yield w


class Walk:
    """The person at the browser: look at a page (labels checked, screenshot saved)."""

    def __init__(self, browser: Any, wait: Any, flow: Flow, shots: Path) -> None:
        self.b, self.wait, self.flow, self.shots = browser, wait, flow, shots
        self.seen: list[str] = []

    def look(self, name: str, docs: bool = True) -> None:
        assert self.b.execute_script(UNLABELLED) == [], f"{name}: a form control has no label"
        save_shot(self.b, self.shots, name, docs)
        self.seen.append(name)

    def until_text(self, css: str, pattern: str, reload: bool = False, timeout: float = RUN) -> str:
        """Wait for the element ``css`` to read ``pattern`` (a regex), reloading the page
        between looks if ``reload`` (pages that do not update themselves)."""
        t_end = time.monotonic() + timeout
        while True:
            try:
                found = self.b.find_elements(By.CSS_SELECTOR, css)
                text = found[0].text if found else ""
            except StaleElementReferenceException:  # the page reloaded itself meanwhile
                text = ""
            if re.search(pattern, text):
                return str(text)
            assert time.monotonic() < t_end, f"{css} still reads {text!r}, not /{pattern}/"
            time.sleep(1.0)
            if reload:
                self.b.refresh()


def _create_robot(w: Walk, model: Path, name: str) -> int:
    """The robots page's form, keyboard only: open it, choose the file, type the name."""
    b = w.b
    b.get(w.flow.url + "/console/robots")
    tab_to(b, "create-summary")  # Enter opens the <details>
    w.wait.until(lambda d: d.find_element(By.ID, "create-form").is_displayed())
    b.find_element(By.ID, "create-file").send_keys(str(model))  # the file chooser
    name_field = tab_to(b, "create-name", press=None)
    name_field.send_keys(name)
    tab_to(b, "create-label", press=None).send_keys("as delivered")
    w.look("robots-create")
    b.switch_to.active_element.send_keys(Keys.ENTER)  # Enter in a field submits
    w.wait.until(lambda d: re.fullmatch(r"/console/robots/\d+", path(d)))
    return int(path(b).rsplit("/", 1)[1])


def _upload(w: Walk, config_id: int, session: Path, device: str) -> int:
    b = w.b
    b.get(f"{w.flow.url}/console/configurations/{config_id}#upload")
    b.find_element(By.ID, "upload-file").send_keys(str(session))
    b.find_element(By.ID, "upload-device").send_keys(device)
    b.find_element(By.ID, "upload-operator").send_keys("A. Operator")
    b.find_element(By.ID, "upload-submit").send_keys(Keys.ENTER)
    w.wait.until(lambda d: re.fullmatch(r"/console/sessions/\d+", path(d)))
    return int(path(b).rsplit("/", 1)[1])


def _start_job(w: Walk, config_id: int, calibrate: int, held_out: int) -> int:
    """The configuration page's job form, keyboard only."""
    b = w.b
    b.get(f"{w.flow.url}/console/configurations/{config_id}#start-job")
    method = tab_to(b, "job-method", press=None)
    Select(method).select_by_value("nonlinear")
    assert Select(method).first_selected_option.text == "nonlinear"
    tab_to(b, f"job-session-{calibrate}", press=Keys.SPACE)
    tab_to(b, f"job-validation-{held_out}", press=Keys.SPACE)
    assert b.find_element(By.ID, f"job-session-{calibrate}").is_selected()
    assert b.find_element(By.ID, f"job-validation-{held_out}").is_selected()
    w.look("configuration-job")
    tab_to(b, "job-submit")
    w.wait.until(lambda d: re.fullmatch(r"/console/jobs/\d+", path(d)))
    return int(path(b).rsplit("/", 1)[1])


def _failed_workflow(flow: Flow, robot_id: int) -> int:
    """A reconfiguration whose controller is off: it fails at the collect step."""
    from kinematics.modules import thesis_assembly

    body = {
        "robot_id": robot_id,
        "assembly": thesis_assembly(),
        "label": "after reconfiguration",
        "controller": f"hub://{flow.spare_socket}",
        "plan": PLAN,
        "approval": "auto",
    }
    with flow.api("admin") as api:
        r = api.post("/workflows/reconfigure", json=body)
        assert r.status_code == 202, r.text
        return int(r.json()["id"])


def test_the_whole_flow_through_the_console(
    browser: Any, wait: Any, flow: Flow, screenshots: Path
) -> None:
    from clients.api.demo import controller_sim

    w = Walk(browser, wait, flow, screenshots)
    b = browser
    model = screenshots / "cell-7.robot.json"
    model.write_text(json.dumps(robot_doc(), indent=2))
    calibration, held_out = _session_files(screenshots)
    name = unique("cell-7")

    # sign in (keyboard only)
    b.get(flow.url + "/")
    assert path(b) == "/console/sign-in"
    w.look("sign-in")
    sign_in_as(b, wait, flow.url, flow.tokens["deployer"], "deployer", "/")
    w.look("fleet-start", docs=False)

    # create the robot from its model file
    robot_id = _create_robot(w, model, name)
    assert see(b, "h1") == f"Robot {name}"
    w.look("robot")
    b.find_element(By.CSS_SELECTOR, "#robot-current a[href^='/console/configurations/']").click()
    wait.until(lambda d: re.fullmatch(r"/console/configurations/\d+", path(d)))
    config_id = int(path(b).rsplit("/", 1)[1])
    assert "3 legs, 9 joints" in see(b, "#config-model")
    assert b.find_element(By.ID, "job-no-sessions").is_displayed()  # nothing to calibrate yet

    # upload the sessions
    s1 = _upload(w, config_id, calibration, "PowerCube encoders")
    assert see(b, "#session-poses").startswith("30")
    wait.until(
        lambda d: (
            "drawn" in d.find_element(By.ID, "plots-status").text.lower()
            or d.find_elements(By.CSS_SELECTOR, "#plot-joints canvas")
        )
    )
    w.look("session-uploaded")
    s2 = _upload(w, config_id, held_out, "PowerCube encoders")

    # run a calibration job and watch it finish on its live page
    job_id = _start_job(w, config_id, s1, s2)
    assert see(b, "h1").startswith(f"Job {job_id}")
    w.until_text("#job-status", r"^(queued|running|succeeded)$", timeout=WAIT)
    wait.until(
        lambda d: d.find_elements(By.ID, "job-result") or d.find_elements(By.ID, "job-error")
    )
    assert see(b, "#job-status") == "succeeded", see(b, "#job-error")
    assert int(b.find_element(By.ID, "job-progress").get_attribute("value")) > 0
    w.look("job")
    b.find_element(By.ID, "job-result").click()
    wait.until(lambda d: re.fullmatch(r"/console/versions/\d+", path(d)))
    version_id = int(path(b).rsplit("/", 1)[1])
    wait.until(lambda d: d.find_elements(By.CSS_SELECTOR, "#residual-plots canvas"))

    # approve it: move 'approved' here (If-Match from the page), keyboard only
    tab_to(b, "reason-approved", press=None).send_keys("held-out accuracy checked")
    tab_to(b, "move-approved-button")
    wait.until(lambda d: d.find_elements(By.ID, "alias-moved"))
    assert "approved" in see(b, "#version-aliases")
    w.look("version-approved")

    # deploy it to the controller simulator and see it verified
    ctl = b.find_element(By.ID, "deploy-controller")
    assert ctl.get_attribute("value") == flow.controller
    tab_to(b, "deploy-button")
    wait.until(lambda d: path(d) == "/console/deployments")
    row = b.find_element(By.CSS_SELECTOR, "tr[id^='deployment-']")
    w.until_text(f"#{row.get_attribute('id')} .outcome", r"^verified$", reload=True)
    assert "v1" in see(b, ".active")  # what runs on the controller now
    w.look("deployments-verified")
    b.get(flow.url + f"/?q={name}")
    assert see(b, f"tr[data-robot-id='{robot_id}'] .deployed") == "v1"
    w.look("fleet")
    b.get(f"{flow.url}/console/versions/{version_id}")
    assert "deployed" in see(b, "#version-aliases")
    w.look("version-deployed")
    b.get(f"{flow.url}/console/configurations/{config_id}")
    wait.until(lambda d: d.find_elements(By.CSS_SELECTOR, "#robot3d canvas"))
    w.look("configuration-calibrated")

    # resume a workflow that failed because its controller was off
    wf = _failed_workflow(flow, robot_id)
    b.get(f"{flow.url}/console/workflows/{wf}")
    w.until_text("#workflow-status", r"^failed$", reload=True)
    assert "collect" in see(b, "#step-collect") and see(b, "#workflow-error")
    w.look("workflow-controller-off")
    flow.stack.enter_context(controller_sim(flow.spare_socket))  # the controller is back on
    tab_to(b, "resume-workflow")
    w.until_text("#workflow-status", r"^(queued|running|succeeded)$", timeout=WAIT)
    w.until_text("#workflow-status", r"^succeeded$", reload=True)
    assert "succeeded" in see(b, "#step-deploy")
    w.look("workflow-resumed")
    b.get(flow.url + "/console/workflows")
    w.look("workflows")
    b.get(flow.url + "/console/schedules")
    w.look("schedules-flow", docs=False)
    b.get(flow.url + "/docs")
    wait.until(lambda d: d.find_elements(By.CSS_SELECTOR, ".swagger-ui .opblock"))
    w.look("api-docs")
    b.get(flow.url + "/redoc")
    wait.until(lambda d: d.find_elements(By.CSS_SELECTOR, "[role=navigation], .menu-content"))
    w.look("api-reference")
    assert all((screenshots / f"{n}.png").stat().st_size > 10_000 for n in w.seen)


# ---------------------------------------------------------------- the forms' rules (HTTP)


def _signed_in(flow: Flow, role: str) -> tuple[httpx.Client, str]:
    """An HTTP client signed in through the form (cookies), and the page's CSRF token."""
    c = httpx.Client(base_url=flow.url, timeout=60.0)
    c.get("/console/sign-in")
    r = c.post(
        "/console/sign-in",
        data={"token": flow.tokens[role], "csrf_token": c.cookies["parcal_signin"], "next": "/"},
    )
    assert r.status_code == 303, r.text
    page = c.get("/console/robots").text
    m = re.search(r'name="csrf_token" value="([^"]+)"', page)
    assert m is not None
    return c, m[1]


def _robot_post(c: httpx.Client, csrf: str | None, doc: Any, name: str = "") -> httpx.Response:
    data = {"name": name, "label": "as built"}
    if csrf is not None:
        data["csrf_token"] = csrf
    text = doc if isinstance(doc, str) else json.dumps(doc, indent=2)
    return c.post("/console/robots", data=data, files={"file": ("m.json", text.encode())})


def test_robot_form_creates_through_the_robots_service(flow: Flow) -> None:
    c, csrf = _signed_in(flow, "operator")
    name = unique("form-robot")
    r = _robot_post(c, csrf, robot_doc(), name)
    assert r.status_code == 303, r.text
    robot_id = int(r.headers["location"].rsplit("/", 1)[1])
    with flow.api("viewer") as api:
        got = api.get(f"/robots/{robot_id}").json()
        assert got["name"] == name
        configs = api.get(f"/robots/{robot_id}/configurations").json()["items"]
        assert [x["label"] for x in configs] == ["as built"]
    again = _robot_post(c, csrf, robot_doc(), name)  # the name is taken: 409 on the field
    assert again.status_code == 409
    assert "already exists" in again.text and 'id="create-errors"' in again.text


def test_robot_form_refuses_as_the_api_does(flow: Flow) -> None:
    viewer, vcsrf = _signed_in(flow, "viewer")
    assert 'id="create-form"' not in viewer.get("/console/robots").text
    forged = _robot_post(viewer, vcsrf, robot_doc(), unique("forged"))
    assert forged.status_code == 403 and "operator role" in forged.text
    op, _ = _signed_in(flow, "operator")
    assert _robot_post(op, None, robot_doc(), unique("no-csrf")).status_code == 403
    assert _robot_post(op, "wrong", robot_doc(), unique("bad-csrf")).status_code == 403


def test_robot_form_errors_name_the_line_and_column(flow: Flow) -> None:
    op, csrf = _signed_in(flow, "operator")
    broken = json.dumps(robot_doc(), indent=2).replace('"legs": [', '"legs": [,', 1)
    r = _robot_post(op, csrf, broken, unique("broken"))
    assert r.status_code == 400
    line = next(i for i, t in enumerate(broken.splitlines(), 1) if '"legs": [,' in t)
    assert re.search(rf"line {line}, column \d+", r.text), r.text
    doc = robot_doc()
    doc["legs"][0]["dyads"][1]["T0"] = "not a matrix"
    bad = _robot_post(op, csrf, doc, unique("bad-model"))
    assert bad.status_code == 422
    text = json.dumps(doc, indent=2)
    line = next(i for i, t in enumerate(text.splitlines(), 1) if "not a matrix" in t)
    assert re.search(rf"line {line}, column \d+", bad.text), bad.text
    assert "legs[0].dyads[1].T0" in bad.text
    other = _robot_post(op, csrf, {"format": "parcal.session/1"}, unique("wrong-kind"))
    assert other.status_code == 422 and "parcal.robot/1" in other.text


def test_job_and_deploy_forms_refuse_as_the_api_does(flow: Flow) -> None:
    op, csrf = _signed_in(flow, "operator")
    r = _robot_post(op, csrf, robot_doc(), unique("job-form"))
    robot_id = int(r.headers["location"].rsplit("/", 1)[1])
    with flow.api("viewer") as api:
        cid = api.get(f"/robots/{robot_id}/configurations").json()["items"][0]["id"]
    none = op.post(f"/console/configurations/{cid}/jobs", data={"csrf_token": csrf})
    assert none.status_code == 422 and "choose at least one session" in none.text
    viewer, vcsrf = _signed_in(flow, "viewer")
    forged = viewer.post(
        f"/console/configurations/{cid}/jobs",
        data={"csrf_token": vcsrf, "method": "nonlinear", "session_ids": "1"},
    )
    assert forged.status_code == 403
    missing = op.post(
        f"/console/configurations/{cid}/jobs",
        data={"csrf_token": csrf, "method": "nonlinear", "session_ids": "999999"},
    )
    assert missing.status_code == 422 and "session 999999 does not exist" in missing.text
    with flow.api("admin") as api:
        v = api.post(f"/configurations/{cid}/versions", json={"robot": robot_doc()})
        assert v.status_code == 201, v.text
        vid = v.json()["id"]
    refused = op.post(f"/console/versions/{vid}/deployments", data={"csrf_token": csrf})
    assert refused.status_code == 403 and "deployer role" in refused.text
    lead, lcsrf = _signed_in(flow, "deployer")
    elsewhere = lead.post(
        f"/console/versions/{vid}/deployments",
        data={"csrf_token": lcsrf, "controller": "hub:///tmp/not-allowed.sock"},
    )
    assert elsewhere.status_code == 422 and 'id="deploy-errors"' in elsewhere.text
    with flow.api("viewer") as api:
        assert api.get("/deployments", params={"version_id": vid}).json()["items"] == []
