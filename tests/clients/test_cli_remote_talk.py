"""Remote commands say what they did in one line; ``--json`` prints the record (issue 13,
item 6). Against a live server (uvicorn thread, SQLite) as in test_cli_remote.py: jobs run
in a thread of the server process, deployments go to an in-process controller simulator."""

from __future__ import annotations

import json
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

from clients.api.cli import app
from clients.api.demo import ControllerSimHandle, ServerHandle
from tests.clients.live import threaded_server

ADMIN = "pcl_cli-talk-test-admin-token-0123456789ab"
ROBOT = Path(__file__).resolve().parents[2] / "kinematics" / "data" / "thesis_robot.json"
runner = CliRunner()


@pytest.fixture(scope="module")
def server(
    tmp_path_factory: pytest.TempPathFactory, sim: ControllerSimHandle
) -> Iterator[ServerHandle]:
    with threaded_server(tmp_path_factory.mktemp("talk-api"), ADMIN, "cli-talk") as srv:
        srv.app.state.settings.controller_url = sim.bus_spec
        yield srv


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("talk-files")
    for name, poses in (("sc", "20"), ("two", "2")):
        r = runner.invoke(app, ["simulate", str(ROBOT), "--out", str(d / name), "--poses", poses])
        assert r.exit_code == 0, r.output
    return {"sc": d / "sc" / "session.json", "two": d / "two" / "session.json", "dir": d}


def run(env: dict[str, str], *args: str, code: int = 0) -> Any:
    r = runner.invoke(app, list(args), env=env)
    assert r.exit_code == code, f"{args}: exit {r.exit_code}\n{r.output}\n{r.exception!r}"
    return r


def one_line(env: dict[str, str], *args: str) -> str:
    """The command's stdout, which must be a single line."""
    lines = run(env, *args).stdout.splitlines()
    assert len(lines) == 1, lines
    return str(lines[0])


@pytest.fixture(scope="module")
def robot(env: dict[str, str]) -> dict[str, Any]:
    said = one_line(env, "robots", "create", "talk-cell", "--robot", str(ROBOT))
    made = r"created robot (\d+) 'talk-cell' with configuration (\d+) \(3 legs, 9 joints\)"
    m = re.fullmatch(made, said)
    assert m, said
    shown = json.loads(run(env, "robots", "show", m.group(1)).stdout)
    assert shown["current_configuration_id"] == int(m.group(2))
    return {"id": int(m.group(1)), "cid": int(m.group(2))}


def test_health_is_one_line_and_json_on_request(env: dict[str, str]) -> None:
    said = one_line(env, "health")
    assert re.fullmatch(r"ready: database ok \(sqlite, [\d.]+ ms\), broker not configured", said)
    assert json.loads(run(env, "health", "--json").stdout)["status"] == "ok"


def test_robots_create_json_on_request(env: dict[str, str]) -> None:
    doc = json.loads(run(env, "robots", "create", "talk-json", "--robot", str(ROBOT),
                         "--json").stdout)  # fmt: skip
    assert doc["name"] == "talk-json" and doc["configuration"]["n_legs"] == 3


def test_upload_submit_wait_and_deploy_say_what_happened(
    env: dict[str, str], robot: dict[str, Any], files: dict[str, Path], sim: ControllerSimHandle
) -> None:
    cid = str(robot["cid"])
    said = one_line(env, "sessions", "upload", cid, str(files["sc"]), "--device", "AT960")
    m = re.fullmatch(rf"uploaded session (\d+) to configuration {cid}: self-calibration, "
                     r"20 poses \(device AT960\)", said)  # fmt: skip
    assert m, said
    sid = m.group(1)
    said = one_line(env, "jobs", "submit", cid, "-s", sid, "--method", "nonlinear")
    m = re.fullmatch(
        rf"submitted job (\d+): nonlinear on configuration {cid}, session {sid}: "
        r"(queued|running|succeeded); follow it with: parcal jobs wait (\d+)",
        said,
    )
    assert m and m.group(1) == m.group(3), said
    r = run(env, "jobs", "wait", m.group(1))
    v = re.search(r"job \d+ succeeded: version v1 \(id (\d+)\)", r.stdout)
    assert v, r.output
    said = one_line(env, "deploy", "push", v.group(1), "--wait", "--timeout", "60")
    m = re.fullmatch(r"deployment (\d+): v1 deployed to (\S+); controller's active model "
                     r"([0-9a-f]{12}) \(was ([0-9a-f]{12})\)", said)  # fmt: skip
    assert m, said
    assert m.group(2) == sim.bus_spec and sim.active_hash().startswith(m.group(3))
    d = json.loads(run(env, "deploy", "show", m.group(1)).stdout)
    assert d["status"] == "deployed" and d["active_hash"].startswith(m.group(3))


@pytest.mark.parametrize(
    ("session", "method"),
    [("two", "nonlinear"), ("sc", "integrated")],
    ids=["a two-pose session", "integrated without tool poses"],
)
def test_a_session_the_job_would_fail_on_is_refused_at_submit_with_the_offline_reason(
    env: dict[str, str], robot: dict[str, Any], files: dict[str, Path], session: str, method: str
) -> None:
    cid = str(robot["cid"])
    said = one_line(env, "sessions", "upload", cid, str(files[session]))
    sid = re.search(r"uploaded session (\d+)", said).group(1)  # type: ignore[union-attr]
    before = json.loads(run(env, "jobs", "list", "--json", "--limit", "200").stdout)["items"]
    r = run(env, "jobs", "submit", cid, "-s", sid, "--method", method, code=2)
    assert r.stderr.startswith("parcal: 422 Invalid input: session_ids: ")
    server_reason = r.stderr.strip().split("session_ids: ", 1)[1]
    offline = run(env, "calibrate", str(ROBOT), str(files[session]), "--method", method,
                  "--out", str(files["dir"] / f"{session}.json"), code=2)  # fmt: skip
    assert offline.stderr.strip() == f"parcal: {files[session]}: {server_reason}"
    after = json.loads(run(env, "jobs", "list", "--json", "--limit", "200").stdout)["items"]
    assert len(after) == len(before)  # no job was queued


def test_tokens_create_shows_the_secret_once_and_it_works(env: dict[str, str]) -> None:
    said = one_line(env, "tokens", "create", "talk-viewer", "--role", "viewer")
    m = re.fullmatch(r"created token (\d+) 'talk-viewer' \(role viewer\): (pcl_\S+)  "
                     r"\(the secret is shown only this once: keep it now\)", said)  # fmt: skip
    assert m, said
    me = one_line({**env, "PARCAL_TOKEN": m.group(2)}, "tokens", "me")
    assert me == f"token {m.group(1)} 'talk-viewer' (role viewer)"


def test_schedule_create_and_disable_say_what_happened(
    env: dict[str, str], robot: dict[str, Any]
) -> None:
    cid = str(robot["cid"])
    said = one_line(env, "schedules", "create", cid, "--method", "nonlinear", "--interval",
                    "3600", "--name", "hourly")  # fmt: skip
    m = re.match(rf"created schedule (\d+) 'hourly' on configuration {cid}: nonlinear every "
                 r"3600 s, policy \S+, enabled", said)  # fmt: skip
    assert m, said
    said = one_line(env, "schedules", "disable", m.group(1))
    assert said.startswith(f"schedule {m.group(1)} 'hourly'") and said.endswith("disabled")


def test_submit_wait_json_prints_the_final_record(
    env: dict[str, str], robot: dict[str, Any], files: dict[str, Path]
) -> None:
    cid = str(robot["cid"])
    s = json.loads(run(env, "sessions", "upload", cid, str(files["sc"]), "--json").stdout)
    r = run(env, "jobs", "submit", cid, "-s", str(s["id"]), "--method", "nonlinear", "--wait",
            "--json")  # fmt: skip
    job = json.loads(r.stdout)
    assert job["status"] == "succeeded" and job["session_ids"] == [s["id"]]
    assert json.loads(run(env, "jobs", "wait", str(job["id"]), "--json").stdout) == job
