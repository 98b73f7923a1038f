"""The console's robots list, robot, configuration and measurement-session pages.

Over HTTP (a cookie-holding client on the live server of tests/console/conftest.py):
sign-in needed, pagination and search, the 3-D geometry against the kinematics, the
configuration history, outliers, and the upload with its CSRF/role rule and errors at
the line and column. In headless Chromium: what a person sees -- the 3-D canvas drawn
(pixels read back), the calibrated model toggled and exaggerated, the keyboard
controls, the plots drawn, an upload error at its line and column, then a stored
upload -- with a screenshot of every page (and, with ``PARCAL_SCREENSHOTS=1``, the
robots, configuration and session pages under docs/img/console/).
"""

from __future__ import annotations

import copy
import csv
import hashlib
import html
import io
import json
import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import httpx
import numpy as np
import pytest

from calibration import metrics
from calibration.simulation import simulate_session
from kinematics import fk
from kinematics.examples import thesis_robot
from kinematics.modules import thesis_assembly
from kinematics.robot import Robot
from service.console import robot_service as rs
from service.console.views import SESSION_COOKIE, SIGNIN_COOKIE
from tests.console.browsing import UNLABELLED, errors, page_wait, save_shot
from tests.console.conftest import ConsoleServer, robot_doc, unique

pytestmark = pytest.mark.xdist_group(name="console")  # one live server for the console tests

OUTLIER_POSE = 7  # 1-based: the pose whose passive encoder reads 0.05 rad off
N_POSES = 40


# ---------------------------------------------------------------- data


def _perturbed(doc: dict[str, Any], mm: float) -> dict[str, Any]:
    """``doc`` with every dyad's T0 translation moved by about ``mm`` (a "calibration")."""
    out = copy.deepcopy(doc)
    rng = np.random.default_rng(5)
    for leg in out["legs"]:
        for d in leg["dyads"]:
            for r in range(3):
                d["T0"][r][3] += float(rng.uniform(-mm, mm))
    return out


def _session_doc() -> dict[str, Any]:
    """A simulated self-calibration session on the nominal model, one pose spoiled."""
    robot = thesis_robot()
    doc = simulate_session(robot, N_POSES, 3).to_dict(robot)
    doc["joint_values"][OUTLIER_POSE - 1][0][1] += 0.05
    return doc


def _csv_of(doc: dict[str, Any]) -> str:
    out = io.StringIO()
    w = csv.writer(out, lineterminator="\n")
    jv = doc["joint_values"]
    w.writerow([f"q{i + 1}_{j + 1}" for i, leg in enumerate(jv[0]) for j in range(len(leg))])
    for pose in jv:
        w.writerow([repr(x) for leg in pose for x in leg])
    return out.getvalue()


@dataclass
class Fleet:
    """Robots the tests look at: one with a calibrated version and a session."""

    server: ConsoleServer
    prefix: str
    robot_id: int
    config_id: int
    old_config_id: int
    version_id: int
    session_id: int
    assembly_robot_id: int
    calibrated: dict[str, Any]


@pytest.fixture(scope="module")
def fleet(console_server: ConsoleServer) -> Fleet:
    prefix = unique("rp")
    with console_server.api() as admin:
        r = admin.post("/robots", json={"name": f"{prefix}-cell", "robot": robot_doc()})
        assert r.status_code == 201, r.text
        robot_id, old_cid = r.json()["id"], r.json()["configuration"]["id"]
        r = admin.post(
            f"/robots/{robot_id}/configurations", json={"label": "rebuilt", "robot": robot_doc()}
        )
        assert r.status_code == 201, r.text
        cid = r.json()["id"]
        calibrated = _perturbed(robot_doc(), 0.3)
        r = admin.post(
            f"/configurations/{cid}/versions", json={"robot": calibrated, "method": "nonlinear"}
        )
        assert r.status_code == 201, r.text
        vid = r.json()["id"]
        r = admin.post(f"/configurations/{cid}/sessions", json=_session_doc())
        assert r.status_code == 201, r.text
        sid = r.json()["id"]
        r = admin.post("/robots", json={"name": f"{prefix}-modular", "assembly": thesis_assembly()})
        assert r.status_code == 201, r.text
        return Fleet(
            console_server, prefix, robot_id, cid, old_cid, vid, sid, r.json()["id"], calibrated
        )


def _signed_in(srv: ConsoleServer, role: str) -> httpx.Client:
    c = httpx.Client(base_url=srv.url, timeout=60.0)
    c.get("/console/sign-in")
    r = c.post(
        "/console/sign-in",
        data={"token": srv.tokens[role], "csrf_token": c.cookies[SIGNIN_COOKIE], "next": "/"},
        follow_redirects=False,
    )
    assert r.status_code == 303, r.text
    return c


def _csrf(page: str) -> str:
    m = re.search(r'name="csrf_token" value="([^"]+)"', page)
    assert m, "no CSRF token on the page"
    return m[1]


def _embedded(page: str, element_id: str) -> Any:
    m = re.search(rf'<script type="application/json" id="{element_id}">(.*?)</script>', page, re.S)
    assert m, element_id
    return json.loads(html.unescape(m[1]))


def _text(page: str) -> str:
    """The page's text as a person reads it (tags dropped, spaces collapsed)."""
    return re.sub(r"\s+", " ", html.unescape(re.sub(r"<[^>]+>", " ", page)))


@pytest.fixture(scope="module")
def operator(console_server: ConsoleServer) -> Iterator[httpx.Client]:
    c = _signed_in(console_server, "operator")
    yield c
    c.close()


@pytest.fixture(scope="module")
def viewer(console_server: ConsoleServer) -> Iterator[httpx.Client]:
    c = _signed_in(console_server, "viewer")
    yield c
    c.close()


# ---------------------------------------------------------------- HTTP


@pytest.mark.parametrize(
    "path",
    ["/console/robots", "/console/robots/1", "/console/configurations/1", "/console/sessions/1"],
)
def test_pages_need_a_sign_in(console_server: ConsoleServer, path: str) -> None:
    r = httpx.get(console_server.url + path, follow_redirects=False, timeout=60.0)
    assert r.status_code == 303
    assert r.headers["location"].startswith("/console/sign-in?next=" + path)


def test_robots_list_searches_and_pages(
    fleet: Fleet, viewer: httpx.Client, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(rs, "ROBOTS_PAGE", 1)  # the server runs in this process
    r = viewer.get("/console/robots", params={"q": fleet.prefix})
    assert r.status_code == 200
    names = re.findall(r'<a href="/console/robots/\d+">([^<]+)</a>', r.text)
    assert names == [f"{fleet.prefix}-cell"]
    assert f"/console/configurations/{fleet.config_id}" in r.text  # the current one, not the old
    m = re.search(r'id="next-page" href="([^"]+)"', r.text)
    assert m
    r = viewer.get(html.unescape(m[1]))
    assert re.findall(r'<a href="/console/robots/\d+">([^<]+)</a>', r.text) == [
        f"{fleet.prefix}-modular"
    ]
    assert 'id="next-page"' not in r.text
    r = viewer.get("/console/robots", params={"q": fleet.prefix + "-nothing%_"})
    assert "No robot name contains" in _text(r.text)


def test_a_robot_without_a_configuration_says_so(
    console_server: ConsoleServer, viewer: httpx.Client
) -> None:
    name = unique("rp-bare")
    with console_server.api() as admin:
        r = admin.post("/robots", json={"name": name})
        assert r.status_code == 201, r.text
    page = viewer.get(f"/console/robots/{r.json()['id']}")
    assert page.status_code == 200
    assert "This robot has no configuration yet" in _text(page.text)
    assert 'id="robot3d"' not in page.text
    listed = viewer.get("/console/robots", params={"q": name}).text
    assert "none yet" in _text(listed)


def test_robot_page_shows_the_current_configuration_and_the_history(
    fleet: Fleet, viewer: httpx.Client, monkeypatch: pytest.MonkeyPatch
) -> None:
    r = viewer.get(f"/console/robots/{fleet.robot_id}")
    assert r.status_code == 200
    rows = re.findall(r'<tr data-configuration-id="(\d+)"( class="current")?', r.text)
    assert rows == [(str(fleet.config_id), ' class="current"'), (str(fleet.old_config_id), "")]
    text = _text(r.text)
    assert "leg1" in text and "passive (encoder) revolute" in text  # the modules
    assert "Largest difference between the models" in text
    monkeypatch.setattr(rs, "HISTORY_PAGE", 1)
    r = viewer.get(f"/console/robots/{fleet.robot_id}")
    assert re.findall(r'<tr data-configuration-id="(\d+)"', r.text) == [str(fleet.config_id)]
    m = re.search(r'id="older-configurations" href="([^"]+)"', r.text)
    assert m
    r = viewer.get(html.unescape(m[1]))
    assert re.findall(r'<tr data-configuration-id="(\d+)"', r.text) == [str(fleet.old_config_id)]


def _home(robot: Robot, q_passive0: Any = None) -> np.ndarray:
    res = fk.forward(robot, np.zeros((1, int(robot.actuated_mask.sum()))), q_passive0)
    assert str(np.ravel(res.status)[0]) == "converged"
    return np.asarray(res.q, dtype=float).reshape(-1, robot.n_joints)[0]


def test_the_3d_geometry_is_the_models_assembly_at_home(fleet: Fleet, viewer: httpx.Client) -> None:
    r = viewer.get(f"/console/configurations/{fleet.config_id}")
    assert r.status_code == 200
    geo = _embedded(r.text, "robot-geometry")
    nominal = Robot.from_dict(robot_doc())
    q = _home(nominal)
    ends = nominal.leg_end_positions(q)
    assert geo["closed"] is True
    np.testing.assert_allclose([leg["end"] for leg in geo["nominal"]["legs"]], ends, atol=1e-6)
    # the legs close: every platform point sits on its leg's spherical joint
    np.testing.assert_allclose(geo["nominal"]["platform"], ends, atol=1e-6)
    # the calibrated model at the same actuated values (its own passive joints)
    cal = Robot.from_dict(fleet.calibrated)
    qc = _home(cal, q[nominal.passive_mask])
    got = [leg["end"] for leg in geo["calibrated"]["legs"]]
    np.testing.assert_allclose(got, cal.leg_end_positions(qc), atol=1e-6)
    diff = np.linalg.norm(np.subtract(got, ends), axis=1).max()
    assert 0 < diff <= geo["difference"]["mm"] < 5.0  # a sub-millimetre T0 change, a few mm
    assert geo["factor"] >= 10  # made visible by default
    assert f'href="/console/versions/{fleet.version_id}"' in r.text
    assert "(newest, nonlinear)" in _text(r.text)


def test_a_chosen_version_must_belong_to_the_configuration(
    fleet: Fleet, viewer: httpx.Client
) -> None:
    ok = viewer.get(f"/console/configurations/{fleet.config_id}?version={fleet.version_id}")
    assert ok.status_code == 200 and "(chosen, nonlinear)" in _text(ok.text)
    r = viewer.get(f"/console/configurations/{fleet.old_config_id}?version={fleet.version_id}")
    assert r.status_code == 404
    assert "not found" in _text(r.text).lower()
    assert viewer.get("/console/configurations/1?version=0").status_code == 422


def test_a_module_assembly_lists_its_modules(fleet: Fleet, viewer: httpx.Client) -> None:
    r = viewer.get(f"/console/robots/{fleet.assembly_robot_id}")
    assert r.status_code == 200
    text = _text(r.text)
    assert "socket at 120.0°, radius 350.0 mm" in text
    assert "link, along +z, 215.0 mm" in text and "bend, axis +z" in text
    assert "No calibrated version yet" in text


def test_the_session_page_flags_the_spoiled_pose(fleet: Fleet, viewer: httpx.Client) -> None:
    r = viewer.get(f"/console/sessions/{fleet.session_id}")
    assert r.status_code == 200
    table = r.text.split('id="outliers"')[1].split("</table>")[0]
    assert re.findall(r'<tr><th scope="row">(\d+)</th>', table) == [str(OUTLIER_POSE)]
    plot = _embedded(r.text, "session-plot")
    assert plot["outliers"] == [OUTLIER_POSE - 1]
    assert len(plot["joints"]["values"]) == 9
    assert all(len(v) == N_POSES for v in plot["joints"]["values"])
    assert len(plot["platform"]["values"]) == 3
    assert "model version v1 (newest, nonlinear)" in _text(r.text)
    # the residual is eq. 5.34's terms under that version, as calibration.metrics has them
    doc = _session_doc()
    q = thesis_robot().flatten_q(doc["joint_values"])
    e = metrics.leg_end_distance_errors(Robot.from_dict(fleet.calibrated), q)
    np.testing.assert_allclose(
        plot["residuals"]["values"][0], np.sqrt(np.mean(e * e, axis=1)), atol=1e-8
    )


def _upload(
    client: httpx.Client,
    config_id: int,
    name: str,
    body: str,
    kind: str = "",
    csrf: str | None = None,
) -> httpx.Response:
    if csrf is None:
        csrf = _csrf(client.get(f"/console/configurations/{config_id}").text)
    return client.post(
        f"/console/configurations/{config_id}/sessions",
        data={"csrf_token": csrf, "kind": kind, "device": "AT960"},
        files={"file": (name, body.encode(), "application/octet-stream")},
        follow_redirects=False,
    )


def _errors(page: str) -> list[dict[str, str]]:
    """The upload errors shown: where (line, column), field, reason and the file's line."""
    out = []
    for li in re.findall(r'<li class="upload-error">(.*?)</li>', page, re.S):
        item = {}
        for part in ("where", "field", "reason", "excerpt"):
            m = re.search(rf'class="{part}"[^>]*>(.*?)</', li, re.S)
            if m:
                item[part] = html.unescape(m[1]).strip()
        out.append(item)
    return out


def _session_count(srv: ConsoleServer, config_id: int) -> int:
    with srv.api() as admin:
        r = admin.get(f"/configurations/{config_id}/sessions", params={"limit": 100})
        return len(r.json()["items"])


def test_a_viewers_forged_upload_is_refused(fleet: Fleet, viewer: httpx.Client) -> None:
    page = viewer.get(f"/console/configurations/{fleet.config_id}").text
    assert 'id="upload-form"' not in page and "Uploading needs the operator role" in _text(page)
    before = _session_count(fleet.server, fleet.config_id)
    body = json.dumps(_session_doc())
    r = _upload(viewer, fleet.config_id, "s.json", body, csrf=_csrf(page))  # the sign-out's token
    assert r.status_code == 403
    assert "this needs the operator role; the token has viewer" in _text(r.text)
    assert _session_count(fleet.server, fleet.config_id) == before


def test_an_upload_without_the_csrf_token_is_refused(fleet: Fleet, operator: httpx.Client) -> None:
    before = _session_count(fleet.server, fleet.config_id)
    r = _upload(operator, fleet.config_id, "s.json", json.dumps(_session_doc()), csrf="forged")
    assert r.status_code == 403 and "CSRF token" in _text(r.text)
    assert _session_count(fleet.server, fleet.config_id) == before


def test_a_csv_error_is_shown_at_its_line_and_column(fleet: Fleet, operator: httpx.Client) -> None:
    lines = _csv_of(_session_doc()).splitlines()
    cells = lines[3].split(",")
    cells[1] = "abc"  # line 4, column 2 (q1_2)
    lines[3] = ",".join(cells)
    r = _upload(operator, fleet.config_id, "s.csv", "\n".join(lines) + "\n", "self-calibration")
    assert r.status_code == 422
    assert _errors(r.text) == [
        {"where": "line 4, column 2 (q1_2)", "reason": "not a number: 'abc'", "excerpt": lines[3]}
    ]
    assert 'value="AT960"' in r.text  # the form keeps what was typed
    # a CSV needs its kind, asked before anything is parsed
    r = _upload(operator, fleet.config_id, "s.csv", "\n".join(lines), "")
    assert r.status_code == 422
    assert _errors(r.text) == [
        {
            "field": "kind",
            "reason": "a CSV file needs its kind: one of self-calibration, end-effector",
        }
    ]


def test_a_csv_joint_out_of_the_robots_reach_is_located(
    fleet: Fleet, operator: httpx.Client
) -> None:
    text = _csv_of(_session_doc())
    lines = text.splitlines()
    lines.insert(2, "")  # a blank line: skipped by the parser, counted by the locator
    cells = lines[5].split(",")
    cells[4] = "nan"
    lines[5] = ",".join(cells)
    r = _upload(operator, fleet.config_id, "s.csv", "\n".join(lines), "self-calibration")
    assert r.status_code == 422
    (err,) = _errors(r.text)
    assert err == {
        "where": "line 6, column 5 (q2_2)",
        "reason": "must be finite",
        "excerpt": lines[5],
    }


def test_a_json_syntax_error_is_shown_at_its_line_and_column(
    fleet: Fleet, operator: httpx.Client
) -> None:
    body = '{\n  "format": "parcal.session/1",\n  "kind": "self-calibration"\n  "robot": "x"\n}'
    r = _upload(operator, fleet.config_id, "s.json", body)
    assert r.status_code == 400
    (err,) = _errors(r.text)
    assert err == {
        "where": "line 4, column 3",
        "field": "file",
        "reason": "not valid JSON: Expecting ',' delimiter",
        "excerpt": '"robot": "x"\n  ^',  # the line and a caret under its column
    }


def test_a_json_value_error_is_shown_at_the_values_line_and_column(
    fleet: Fleet, operator: httpx.Client
) -> None:
    doc = _session_doc()
    doc["joint_values"][2][1][0] = float("nan")
    body = json.dumps(doc, indent=1)
    r = _upload(operator, fleet.config_id, "s.json", body)
    assert r.status_code == 422
    (err,) = _errors(r.text)
    lines = body.splitlines()
    line = next(i for i, s in enumerate(lines, start=1) if s.strip().startswith("NaN"))
    column = lines[line - 1].index("NaN") + 1
    assert err["where"] == f"line {line}, column {column}"
    assert err["field"] == "joint_values[2][1][0]"
    assert err["reason"].startswith("must be a finite number")
    # the same document on one line: the column is far to the right, the excerpt a window
    flat = json.dumps({"session": doc})
    r = _upload(operator, fleet.config_id, "s.json", flat)
    (err,) = _errors(r.text)
    at = flat.index("NaN")
    assert err["where"] == f"line 1, column {at + 1}"
    assert err["field"] == "session.joint_values[2][1][0]"
    shown, caret = err["excerpt"].split("\n")
    assert shown == flat[at - rs.EXCERPT : at + rs.EXCERPT] and caret == " " * rs.EXCERPT + "^"


def test_a_bad_form_field_is_named_without_a_place_in_the_file(
    fleet: Fleet, operator: httpx.Client
) -> None:
    csrf = _csrf(operator.get(f"/console/configurations/{fleet.config_id}").text)
    r = operator.post(
        f"/console/configurations/{fleet.config_id}/sessions",
        data={"csrf_token": csrf, "measured_at": "yesterday"},
        files={"file": ("s.json", json.dumps(_session_doc()).encode(), "application/json")},
    )
    assert r.status_code == 422
    assert _errors(r.text) == [
        {"field": "provenance.measured_at", "reason": "not an ISO 8601 time"}
    ]


def test_a_stored_upload_opens_its_session_page(fleet: Fleet, operator: httpx.Client) -> None:
    before = _session_count(fleet.server, fleet.config_id)
    r = _upload(operator, fleet.config_id, "s.csv", _csv_of(_session_doc()), "self-calibration")
    assert r.status_code == 303, _errors(r.text)
    assert re.fullmatch(r"/console/sessions/\d+", r.headers["location"])
    assert _session_count(fleet.server, fleet.config_id) == before + 1
    page = operator.get(r.headers["location"]).text
    assert "AT960" in page and f"{N_POSES} poses" in _text(page)


def _end_effector_doc(spoil_mm: float = 0.0) -> dict[str, Any]:
    """A simulated end-effector session on the nominal model (tool poses measured), the
    tool of pose :data:`OUTLIER_POSE` moved by ``spoil_mm`` along x."""
    robot = thesis_robot()
    doc = simulate_session(robot, N_POSES, 4, kind="end-effector").to_dict(robot)
    doc["T_world_tool"][OUTLIER_POSE - 1][0][3] += spoil_mm
    return doc


def _assembly_config(fleet: Fleet) -> int:
    with fleet.server.api() as admin:
        cid: int = admin.get(f"/robots/{fleet.assembly_robot_id}").json()[
            "current_configuration_id"
        ]
        return cid


def test_an_end_effector_session_is_checked_on_the_tool_pose(
    fleet: Fleet, viewer: httpx.Client
) -> None:
    cid = _assembly_config(fleet)
    with fleet.server.api() as admin:
        r = admin.post(f"/configurations/{cid}/sessions", json=_end_effector_doc(5.0))
        assert r.status_code == 201, r.text
    page = viewer.get(f"/console/sessions/{r.json()['id']}").text
    plot = _embedded(page, "session-plot")
    assert plot["residuals"]["labels"] == ["tool position (mm)", "tool orientation (rad)"]
    assert plot["outliers"] == [OUTLIER_POSE - 1]
    assert plot["model"] == "the nominal model"  # no version yet on this configuration
    spoiled = plot["residuals"]["values"][0][OUTLIER_POSE - 1]
    assert spoiled == pytest.approx(5.0, abs=0.5)  # the 5 mm shift, over the CMM noise


def test_a_csv_tool_pose_error_is_located_at_its_row_and_matrix_column(
    fleet: Fleet, operator: httpx.Client
) -> None:
    doc = _end_effector_doc()
    names = [f"T_world_tool_{r}{c}" for r in range(3) for c in range(4)]
    out = io.StringIO()
    w = csv.writer(out, lineterminator="\n")
    q_names = [f"q{i + 1}_{j + 1}" for i in range(3) for j in range(3)]
    w.writerow(q_names + names)
    for pose, T in zip(doc["joint_values"], doc["T_world_tool"], strict=True):
        w.writerow(
            [repr(x) for leg in pose for x in leg]
            + [repr(T[r][c]) for r in range(3) for c in range(4)]
        )
    lines = out.getvalue().splitlines()
    cells = lines[3].split(",")  # pose 3
    cells[9] = "2.0"  # T_world_tool_00: no longer a rotation
    lines[3] = ",".join(cells)
    cid = _assembly_config(fleet)
    r = _upload(operator, cid, "tool.csv", "\n".join(lines), "end-effector")
    assert r.status_code == 422
    (err,) = _errors(r.text)
    assert err["where"] == "line 4, column 10 (T_world_tool_00)"
    assert err["field"] == "csv.T_world_tool[2]"
    assert err["reason"].startswith("rotation is not orthonormal")


def test_unknown_records_get_a_404_page(viewer: httpx.Client) -> None:
    for path in (
        "/console/robots/999999",
        "/console/configurations/999999",
        "/console/sessions/999999",
    ):
        r = viewer.get(path)
        assert r.status_code == 404 and "Not found" in r.text


@pytest.mark.parametrize(
    ("text", "keys", "expected"),
    [
        ('{"a": [1, 2, {"b": 3}]}', ["a", 2, "b"], "3}]}"),
        ('{"a": 1, "b": {"c": [10, 20]}}', ["b", "c", 1], "20]}}"),
        ('{"x": "{\\"a\\": 1}", "a": 2}', ["a"], "2}"),  # a key inside a string is no key
        ('{"a": [1]}', ["a", 5], "[1]}"),  # missing: the deepest value found
        ('{"a": 1}', ["b"], '{"a": 1}'),
    ],
)
def test_json_offset_points_at_the_value(text: str, keys: list[Any], expected: str) -> None:
    assert text[rs.json_offset(text, keys) :] == expected


def test_three_js_is_shipped_unmodified_with_its_licence() -> None:
    folder = Path(rs.__file__).parent / "static" / "vendor" / "three"
    readme = (folder / "README.md").read_text()
    listed = re.findall(r"^([0-9a-f]{64})  (\S+)$", readme, re.M)
    assert {name for _, name in listed} == {"LICENSE", "three.core.min.js", "three.module.min.js"}
    for digest, name in listed:
        assert hashlib.sha256((folder / name).read_bytes()).hexdigest() == digest, name
    assert "The MIT License" in (folder / "LICENSE").read_text()
    # the module imports nothing but its sibling: no CDN, no bare specifier
    imports = set(re.findall(r'from"([^"]+)"', (folder / "three.module.min.js").read_text()))
    assert imports == {"./three.core.min.js"}


def test_line_column_are_one_based() -> None:
    text = "ab\ncd\nef"
    assert rs.line_column(text, 0) == (1, 1)
    assert rs.line_column(text, text.index("d")) == (2, 2)


# ---------------------------------------------------------------- browser

#: Non-background, orange (the calibrated model) and total pixels of the 3-D canvas.
CANVAS_PIXELS = """
const c = document.querySelector('#robot3d canvas');
if (!c) return null;
const t = document.createElement('canvas');
t.width = c.width; t.height = c.height;
const g = t.getContext('2d');
g.drawImage(c, 0, 0);
const d = g.getImageData(0, 0, t.width, t.height).data;
let drawn = 0, orange = 0, sum = 0;
for (let i = 0; i < d.length; i += 4) {
  const r = d[i], gr = d[i + 1], b = d[i + 2];
  sum = (sum * 31 + r + 7 * gr + 13 * b) % 1000000007;
  if (Math.abs(r - 247) + Math.abs(gr - 249) + Math.abs(b - 251) > 12) drawn++;
  if (r > 90 && r > 1.8 * gr && r > 3 * b) orange++;
}
return {total: d.length / 4, drawn: drawn, orange: orange, hash: sum};
"""
#: Coloured pixels on every uPlot canvas of the page.
PLOT_PIXELS = """
return [...document.querySelectorAll('.uplot canvas')].map(c => {
  const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
  let n = 0;
  for (let i = 0; i < d.length; i += 4) {
    const r = d[i], g = d[i + 1], b = d[i + 2];
    if (d[i + 3] > 0 && Math.max(r, g, b) - Math.min(r, g, b) > 60) n++;
  }
  return n;
});
"""
WAIT = 90


def _shot(browser: Any, folder: Path, name: str, docs: bool = False) -> None:
    """A screenshot of the whole page under ``folder`` (and docs/img/console/ if asked and
    ``PARCAL_SCREENSHOTS=1``)."""
    save_shot(browser, folder, name, docs)


@pytest.fixture(scope="module")
def signed_in_browser(browser: Any, console_server: ConsoleServer) -> Any:
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    browser.get(console_server.url + "/console/sign-in")
    browser.delete_all_cookies()
    browser.get(console_server.url + "/console/sign-in")
    browser.find_element(By.ID, "token").send_keys(console_server.tokens["operator"])
    browser.find_element(By.CSS_SELECTOR, "#sign-in-form button[type=submit]").click()
    WebDriverWait(browser, WAIT).until(lambda b: urlsplit(b.current_url).path == "/")
    assert browser.get_cookie(SESSION_COOKIE)
    browser.get_log("browser")
    return browser


def _wait(browser: Any) -> Any:
    return page_wait(browser, WAIT)


def test_browser_robots_list(signed_in_browser: Any, fleet: Fleet, screenshots: Path) -> None:
    from selenium.webdriver.common.by import By

    b = signed_in_browser
    b.get(fleet.server.url + "/")
    b.find_element(By.LINK_TEXT, "Robots").click()  # the nav link
    _wait(b).until(lambda d: urlsplit(d.current_url).path == "/console/robots")
    box = b.find_element(By.ID, "q")
    box.send_keys(fleet.prefix)
    b.find_element(By.CSS_SELECTOR, "form.search button").click()
    _wait(b).until(lambda d: fleet.prefix in d.current_url)
    names = [e.text for e in b.find_elements(By.CSS_SELECTOR, "#robots tbody th")]
    assert names == [f"{fleet.prefix}-cell", f"{fleet.prefix}-modular"]
    current = b.find_element(By.CSS_SELECTOR, "#robots tbody tr td.current").text
    assert current.startswith(f"#{fleet.config_id} rebuilt") and "3 legs, 9 joints" in current
    assert b.execute_script(UNLABELLED) == []
    _shot(b, screenshots, "robots", docs=True)
    assert errors(b) == []


def _pixels(b: Any) -> dict[str, int]:
    px: dict[str, int] = b.execute_script(CANVAS_PIXELS)
    return px


def test_browser_robot_page_draws_the_assembly_in_3d(
    signed_in_browser: Any, fleet: Fleet, screenshots: Path
) -> None:
    from selenium.webdriver.common.by import By
    from selenium.webdriver.common.keys import Keys

    b = signed_in_browser
    b.get(f"{fleet.server.url}/console/robots/{fleet.robot_id}")
    assert b.find_element(By.TAG_NAME, "h1").text == f"Robot {fleet.prefix}-cell"
    _wait(b).until(lambda d: d.find_element(By.ID, "robot3d").get_attribute("data-drawn") == "1")
    status = b.find_element(By.ID, "view3d-status").text
    assert status.startswith("Showing nominal and calibrated (difference ×")
    px = _pixels(b)
    assert px["drawn"] > 0.03 * px["total"], px  # the assembly, grid and axes
    assert px["orange"] > 500, px  # the calibrated model
    # hide the calibrated model with the keyboard: the orange goes
    box = b.find_element(By.ID, "show-calibrated")
    box.send_keys(Keys.SPACE)
    off = _pixels(b)
    assert off["orange"] < px["orange"] / 5, (px, off)
    assert "Showing nominal;" in b.find_element(By.ID, "view3d-status").text
    box.send_keys(Keys.SPACE)
    # the exaggeration moves the calibrated model
    factor = b.find_element(By.ID, "factor")
    assert float(factor.get_attribute("value")) >= 10
    factor.clear()
    factor.send_keys("1")
    one = _pixels(b)
    assert one["hash"] != px["hash"]
    assert "difference × 1)" in b.find_element(By.ID, "view3d-status").text
    # keyboard on the view: arrows turn it, the picture changes
    view = b.find_element(By.ID, "robot3d")
    view.send_keys(Keys.ARROW_LEFT)
    assert "azimuth -75°" in b.find_element(By.ID, "view3d-status").text
    turned = _pixels(b)
    assert turned["hash"] != one["hash"] and turned["drawn"] > 0.03 * turned["total"]
    b.find_element(By.CSS_SELECTOR, "button[data-turn=top]").send_keys(Keys.ENTER)
    assert "elevation 89°" in b.find_element(By.ID, "view3d-status").text
    b.find_element(By.CSS_SELECTOR, "button[data-turn=reset]").send_keys(Keys.ENTER)
    assert "azimuth -60°" in b.find_element(By.ID, "view3d-status").text
    # Tab goes from the view to its controls, in reading order
    view.send_keys(Keys.TAB)
    assert b.switch_to.active_element.get_attribute("id") == "show-nominal"
    history = [e.text for e in b.find_elements(By.CSS_SELECTOR, "#history tbody th")]
    assert history == [f"#{fleet.config_id} rebuilt current", f"#{fleet.old_config_id} unlabelled"]
    assert b.execute_script(UNLABELLED) == []
    _shot(b, screenshots, "robot")
    assert errors(b) == []


def test_browser_configuration_page_upload_errors_then_a_stored_session(
    signed_in_browser: Any, fleet: Fleet, screenshots: Path, tmp_path: Path
) -> None:
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import Select

    b = signed_in_browser
    b.get(f"{fleet.server.url}/console/configurations/{fleet.config_id}")
    _wait(b).until(lambda d: d.find_element(By.ID, "robot3d").get_attribute("data-drawn") == "1")
    assert _pixels(b)["orange"] > 500
    sessions = b.find_elements(By.CSS_SELECTOR, "#sessions tbody th")
    assert f"session {fleet.session_id}" in [e.text for e in sessions]
    assert b.execute_script(UNLABELLED) == []
    _shot(b, screenshots, "configuration", docs=True)
    assert errors(b) == []
    # a CSV with a bad cell, uploaded through the form
    lines = _csv_of(_session_doc()).splitlines()
    cells = lines[2].split(",")
    cells[2] = "1,5"  # a decimal comma: one cell too many on line 3
    bad = tmp_path / "poses.csv"
    bad.write_text("\n".join([*lines[:2], ",".join(cells), *lines[3:]]) + "\n")
    b.find_element(By.ID, "upload-file").send_keys(str(bad))
    Select(b.find_element(By.ID, "upload-kind")).select_by_value("self-calibration")
    b.find_element(By.ID, "upload-operator").send_keys("jdoe")
    b.find_element(By.ID, "upload-submit").click()
    _wait(b).until(lambda d: d.find_elements(By.ID, "upload-errors"))
    err = b.find_element(By.CSS_SELECTOR, ".upload-error").text
    assert err.startswith("line 3, column 10: 10 cells, the header has 9\n0.0"), err
    assert b.find_element(By.ID, "upload-operator").get_attribute("value") == "jdoe"
    _shot(b, screenshots, "configuration-upload-error", docs=True)
    b.get_log("browser")  # the 422 of the refused upload is logged; it is expected
    # then a good JSON file: stored, and its page opens
    good = tmp_path / "poses.json"
    good.write_text(json.dumps({"session": _session_doc()}, indent=2))
    b.find_element(By.ID, "upload-file").send_keys(str(good))
    Select(b.find_element(By.ID, "upload-kind")).select_by_value("")
    b.find_element(By.ID, "upload-submit").click()
    _wait(b).until(lambda d: re.fullmatch(r"/console/sessions/\d+", urlsplit(d.current_url).path))
    assert b.find_element(By.ID, "session-poses").text == str(N_POSES)
    assert errors(b) == []


def test_browser_session_page_plots_and_outliers(
    signed_in_browser: Any, fleet: Fleet, screenshots: Path
) -> None:
    from selenium.webdriver.common.by import By

    b = signed_in_browser
    b.get(f"{fleet.server.url}/console/sessions/{fleet.session_id}")
    _wait(b).until(
        lambda d: d.find_element(By.ID, "plots-status").text.startswith("3 plots of 40 poses")
    )
    assert "1 flagged as outliers" in b.find_element(By.ID, "plots-status").text
    counts = b.execute_script(PLOT_PIXELS)
    assert len(counts) == 3 and all(n > 200 for n in counts), counts
    titles = [e.text for e in b.find_elements(By.CSS_SELECTOR, ".uplot .u-title")]
    assert titles[0] == "Joint readings, revolute joints"
    assert titles[1] == "Platform position in B"
    rows = b.find_elements(By.CSS_SELECTOR, "#outliers tbody th")
    assert [r.text for r in rows] == [str(OUTLIER_POSE)]
    coverage = b.find_elements(By.CSS_SELECTOR, "#coverage tbody tr")
    assert len(coverage) == 9 and "rad" in coverage[0].text
    assert b.execute_script(UNLABELLED) == []
    _shot(b, screenshots, "session", docs=True)
    assert errors(b) == []
