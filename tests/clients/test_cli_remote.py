"""Every remote ``parcal`` command against a live server (uvicorn thread, SQLite), via CliRunner.

``PARCAL_URL`` / ``PARCAL_TOKEN`` point at the test server. Jobs run in a thread
of the server process (standing in for the worker), deployments are pushed to
an in-process controller simulator through the workers' deployment task.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

from clients.api.cli import app
from clients.api.demo import ControllerSimHandle, ServerHandle, controller_sim
from kinematics.examples import thesis_robot_document
from kinematics.modules import thesis_assembly
from service.workflows.engine import STEPS
from tests.clients.live import threaded_server

ADMIN = "pcl_cli-remote-test-admin-token-0123456789"
runner = CliRunner()


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerHandle]:
    with threaded_server(tmp_path_factory.mktemp("cli-api"), ADMIN, "cli-test") as srv:
        yield srv


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    from calibration.simulation import make_true_robot, simulate_session, thesis_true_errors
    from kinematics.examples import thesis_robot

    d = tmp_path_factory.mktemp("cli-files")
    nominal = thesis_robot()
    true = make_true_robot(nominal, thesis_true_errors())
    out = {"robot": d / "robot.json", "assembly": d / "assembly.json"}
    out["robot"].write_text(json.dumps(thesis_robot_document()))
    out["assembly"].write_text(json.dumps(thesis_assembly()))
    for k, (n, seed) in {"s1": (20, 1), "s2": (8, 2)}.items():
        out[k] = d / f"{k}.json"
        out[k].write_text(
            json.dumps(simulate_session(true, n, seed, robot_name=nominal.name).to_dict(nominal))
        )
    q = simulate_session(true, 5, 3).q
    out["csv"] = d / "s.csv"
    header = ",".join(f"q{i}_{j}" for i in (1, 2, 3) for j in (1, 2, 3))
    out["csv"].write_text(
        header + "\n" + "\n".join(",".join(repr(float(x)) for x in row) for row in q) + "\n"
    )
    return out


_n = iter(range(100_000))


def run(env: dict[str, str], *args: str, code: int = 0) -> Any:
    r = runner.invoke(app, list(args), env=env)
    assert r.exit_code == code, f"{args}: exit {r.exit_code}\n{r.output}\n{r.exception!r}"
    return r


def run_json(env: dict[str, str], *args: str) -> Any:
    return json.loads(run(env, *args).stdout)


@pytest.fixture(scope="module")
def robot(env: dict[str, str], files: dict[str, Path]) -> dict[str, Any]:
    out: dict[str, Any] = run_json(
        env, "robots", "create", f"cli-{next(_n)}", "--robot", str(files["robot"]), "--json"
    )
    return out


@pytest.fixture(scope="module")
def calibrated(
    env: dict[str, str], robot: dict[str, Any], files: dict[str, Path]
) -> dict[str, Any]:
    cid = robot["configuration"]["id"]
    s1 = run_json(
        env, "sessions", "upload", str(cid), str(files["s1"]), "--device", "sim", "--json"
    )
    s2 = run_json(env, "sessions", "upload", str(cid), str(files["s2"]), "--json")
    r = run(env, "jobs", "submit", str(cid), "-s", str(s1["id"]), "--method", "nonlinear", "--wait")
    m = re.search(r"job (\d+) succeeded: version v1 \(id (\d+)\)", r.stdout)
    assert m, r.output
    j2 = run_json(
        env,
        "jobs",
        "submit",
        str(cid),
        "-s",
        str(s1["id"]),
        "--validate",
        str(s2["id"]),
        "--method",
        "nonlinear",
        "--option",
        "max_iterations=50",
        "--json",
    )
    run(env, "jobs", "wait", str(j2["id"]))
    return {
        "cid": cid,
        "s1": s1,
        "s2": s2,
        "job1": int(m.group(1)),
        "v1": int(m.group(2)),
        "job2": j2["id"],
    }


# -------------------------------------------------------------------- basics
def test_health(env: dict[str, str]) -> None:
    out = run_json(env, "health", "--json")
    assert out["status"] == "ok" and out["checks"]["database"]["status"] == "ok"


def test_url_and_token_options_override_env(server: ServerHandle) -> None:
    r = runner.invoke(
        app, ["tokens", "me", "--json", "--url", server.url, "--token", ADMIN], env={}
    )
    assert r.exit_code == 0 and json.loads(r.stdout)["role"] == "admin"


def test_no_server_is_one_line_exit_1() -> None:
    r = runner.invoke(
        app, ["robots", "list"], env={"PARCAL_URL": "http://127.0.0.1:9", "PARCAL_TOKEN": "x"}
    )
    assert r.exit_code == 1
    assert r.stderr.startswith("parcal: http://127.0.0.1:9: cannot connect")
    assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.output


def test_problem_is_one_line_exit_2(env: dict[str, str]) -> None:
    r = run(env, "robots", "show", "987654", code=2)
    assert r.stderr.strip() == "parcal: 404 Not found: robot 987654 does not exist"
    r2 = runner.invoke(app, ["tokens", "me"], env={**env, "PARCAL_TOKEN": "nope"})
    assert r2.exit_code == 2 and r2.stderr.startswith("parcal: 401 Unauthorized")


def test_offline_commands_need_no_server(tmp_path: Path) -> None:
    doc = tmp_path / "r.json"
    doc.write_text(json.dumps(thesis_robot_document()))
    r = runner.invoke(
        app, ["robot", "validate", str(doc)], env={"PARCAL_URL": "http://127.0.0.1:9"}
    )
    assert r.exit_code == 0, r.output


# -------------------------------------------------------------------- robots
def test_robots_commands(env: dict[str, str], files: dict[str, Path]) -> None:
    name = f"cli-r-{next(_n)}"
    made = run_json(
        env,
        "robots",
        "create",
        name,
        "--assembly",
        str(files["assembly"]),
        "--description",
        "d",
        "--json",
    )
    assert made["name"] == name and made["configuration"]["source_kind"] == "module-assembly"
    assert run_json(env, "robots", "show", str(made["id"]))["description"] == "d"
    table = run(env, "robots", "list", "--limit", "200").stdout
    assert name in table and "robots" in table
    page = run_json(env, "robots", "list", "--json", "--limit", "200")
    assert made["id"] in [x["id"] for x in page["items"]]
    renamed = run_json(
        env, "robots", "rename", str(made["id"]), name + "-b", "--if-match", made["etag"], "--json"
    )
    assert renamed["name"] == name + "-b"
    stale = run(
        env, "robots", "rename", str(made["id"]), name + "-c", "--if-match", made["etag"], code=2
    )
    assert stale.stderr.startswith("parcal: 412 Precondition failed")
    both = run(
        env,
        "robots",
        "create",
        "x",
        "--robot",
        str(files["robot"]),
        "--assembly",
        str(files["assembly"]),
        code=2,
    )
    assert "give one of them" in both.stderr


# ------------------------------------------------------------ configurations
def test_configs_commands(
    env: dict[str, str], robot: dict[str, Any], files: dict[str, Path], tmp_path: Path
) -> None:
    rid = robot["id"]
    c = run_json(
        env,
        "configs",
        "create",
        str(rid),
        "--assembly",
        str(files["assembly"]),
        "--label",
        "rebuilt",
        "--json",
    )
    assert c["label"] == "rebuilt" and c["robot_id"] == rid
    assert "rebuilt" in run(env, "configs", "list", str(rid)).stdout
    shown = run_json(env, "configs", "show", str(c["id"]))
    assert shown["assembly"]["format"] == "parcal.assembly/1"
    out = tmp_path / "cfg.robot.json"
    run(env, "configs", "export", str(c["id"]), "--out", str(out))
    exported = json.loads(out.read_text())
    assert exported["format"] == "parcal.robot/1" and exported == shown["robot"]
    assert "one is required" in run(env, "configs", "create", str(rid), code=2).stderr


# ------------------------------------------------------------------ sessions
def test_sessions_commands(
    env: dict[str, str], calibrated: dict[str, Any], files: dict[str, Path], tmp_path: Path
) -> None:
    cid = calibrated["cid"]
    assert calibrated["s1"]["provenance"]["device"] == "sim"
    csv = run_json(
        env,
        "sessions",
        "upload",
        str(cid),
        str(files["csv"]),
        "--kind",
        "self-calibration",
        "--operator",
        "jdoe",
        "--json",
    )
    assert csv["n_poses"] == 5 and csv["provenance"]["operator"] == "jdoe"
    listing = run(env, "sessions", "list", str(cid)).stdout
    assert "jdoe" in listing and "self-calibration" in listing
    assert run_json(env, "sessions", "show", str(csv["id"]))["n_poses"] == 5
    out = tmp_path / "down.json"
    run(env, "sessions", "download", str(calibrated["s1"]["id"]), "--out", str(out))
    assert json.loads(out.read_text()) == json.loads(files["s1"].read_text())
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    assert "not valid JSON" in run(env, "sessions", "upload", str(cid), str(bad), code=2).stderr
    no_kind = run(env, "sessions", "upload", str(cid), str(files["csv"]), code=2)
    assert no_kind.stderr.startswith("parcal: --kind: required for a CSV file")  # not sent


# ---------------------------------------------------------------------- jobs
def test_jobs_commands(env: dict[str, str], calibrated: dict[str, Any]) -> None:
    j1 = calibrated["job1"]
    shown = run_json(env, "jobs", "show", str(j1))
    assert shown["status"] == "succeeded" and shown["result_version"] == "v1"
    prog = run(env, "jobs", "progress", str(j1)).stdout
    assert "mean_leg_end_distance_error_mm" in prog
    rows = run_json(env, "jobs", "progress", str(j1), "--json")["items"]
    assert rows[-1]["value"] < rows[0]["value"]
    listed = run(
        env, "jobs", "list", "--config", str(calibrated["cid"]), "--status", "succeeded"
    ).stdout
    assert str(j1) in listed and "nonlinear" in listed
    cancel = run(env, "jobs", "cancel", str(j1), code=2)
    assert cancel.stderr.startswith("parcal: 409")
    waited = run(env, "jobs", "wait", str(calibrated["job2"]))
    assert "succeeded: version v2" in waited.stdout
    bad = run(env, "jobs", "submit", str(calibrated["cid"]), "-s", "1", "--method", "nope", code=2)
    assert "unknown method" in bad.stderr
    assert (
        "KEY=VALUE"
        in run(
            env, "jobs", "submit", "1", "-s", "1", "--method", "m", "--option", "x", code=2
        ).stderr
    )


def test_jobs_submit_wait_shows_live_progress(
    env: dict[str, str], calibrated: dict[str, Any]
) -> None:
    r = run(
        env,
        "jobs",
        "submit",
        str(calibrated["cid"]),
        "-s",
        str(calibrated["s1"]["id"]),
        "--method",
        "nonlinear",
        "--wait",
    )
    assert re.search(r"job \d+ succeeded: version v\d+", r.stdout)
    # the bar: iterations out of the total (full once it succeeded), time, metric, value
    assert re.search(r" (\d+)/\1 +\d+:\d\d:\d\d mean_leg_end_dist\S* \S+\n", r.stderr), r.stderr


# ------------------------------------------------------------------ versions
def test_versions_commands(env: dict[str, str], calibrated: dict[str, Any], tmp_path: Path) -> None:
    cid = str(calibrated["cid"])
    page = run_json(env, "versions", "list", cid, "--json")
    ids = [v["id"] for v in page["items"]]
    assert [v["label"] for v in page["items"]][:2] == ["v1", "v2"]
    assert "v1" in run(env, "versions", "list", cid).stdout
    v1, v2 = ids[0], ids[1]
    assert run_json(env, "versions", "show", str(v1))["lineage"]["job_id"] == calibrated["job1"]
    assert run_json(env, "versions", "resolve", cid, "v2")["id"] == v2
    d = run_json(env, "versions", "diff", str(v1), str(v2))
    assert isinstance(d, dict) and d
    a = run_json(env, "versions", "alias", cid, "candidate", "v1", "--reason", "first", "--json")
    assert a["version"] == "v1"
    run_json(env, "versions", "alias", cid, "candidate", "v2", "--if-match", a["etag"], "--json")
    assert "candidate" in run(env, "versions", "aliases", cid).stdout
    back = run_json(env, "versions", "rollback", cid, "candidate", "--json")
    assert back["version"] == "v1"
    out = tmp_path / "v1.robot.json"
    run(env, "versions", "export", str(v1), "--out", str(out))
    assert json.loads(out.read_text())["format"] == "parcal.robot/1"
    assert "tagged" in run(env, "versions", "tag", str(v1), "golden").stdout
    assert "golden" in run_json(env, "versions", "show", str(v1))["tags"]
    run(env, "versions", "tag", str(v1), "golden", "--remove")
    assert "golden" not in run_json(env, "versions", "show", str(v1))["tags"]
    # the exported model works with the offline commands
    assert runner.invoke(app, ["robot", "validate", str(out)]).exit_code == 0


# -------------------------------------------------------------------- deploy
def test_deploy_commands(
    env: dict[str, str], calibrated: dict[str, Any], sim: ControllerSimHandle, tmp_path: Path
) -> None:
    from devices.powercube import codec
    from kinematics.robot import Robot

    v1 = calibrated["v1"]
    d = run_json(
        env,
        "deploy",
        "push",
        str(v1),
        "--controller",
        sim.bus_spec,
        "--wait",
        "--timeout",
        "30",
        "--json",
    )
    assert d["status"] == "deployed", d
    assert run_json(env, "deploy", "show", str(d["id"]))["status"] == "deployed"
    label = run_json(env, "versions", "show", str(v1))["label"]
    run(env, "versions", "export", str(v1), "--out", str(tmp_path / "v.json"))
    robot_doc = json.loads((tmp_path / "v.json").read_text())
    expected = codec.model_hash(codec.encode(Robot.from_dict(robot_doc), label)).hex()
    assert sim.active_hash() == expected
    nowait = run_json(env, "deploy", "push", str(v1), "--controller", sim.bus_spec, "--json")
    assert nowait["status"] in ("pending", "pushing", "deployed")
    listed = run_json(env, "deploy", "list", "--version", str(v1), "--json")["items"]
    assert {d["id"], nowait["id"]} <= {x["id"] for x in listed}
    assert str(d["id"]) in run(env, "deploy", "list", "--config", str(calibrated["cid"])).stdout


def test_deploy_push_to_the_servers_controller(
    env: dict[str, str], calibrated: dict[str, Any], sim: ControllerSimHandle, server: ServerHandle
) -> None:
    settings = server.app.state.settings
    v2 = run_json(env, "versions", "resolve", str(calibrated["cid"]), "v2")
    assert settings.controller_url is None
    refused = run(env, "deploy", "push", str(v2["id"]), code=2)
    assert refused.stderr.startswith("parcal: 422") and "controller" in refused.stderr
    settings.controller_url = sim.bus_spec  # what parcal serve --with-controller-sim sets
    try:
        d = run_json(env, "deploy", "push", str(v2["id"]), "--wait", "--timeout", "30", "--json")
    finally:
        settings.controller_url = None
    assert d["status"] == "deployed" and d["controller"] == sim.bus_spec
    assert (
        run_json(env, "versions", "resolve", str(calibrated["cid"]), "deployed")["id"] == v2["id"]
    )


# ----------------------------------------------------------------- schedules
def test_schedules_commands(env: dict[str, str], calibrated: dict[str, Any]) -> None:
    cid = str(calibrated["cid"])
    s = run_json(
        env,
        "schedules",
        "create",
        cid,
        "--method",
        "nonlinear",
        "--interval",
        "3600",
        "--name",
        "hourly",
        "--json",
    )
    assert s["interval_seconds"] == 3600 and s["enabled"] is True
    assert "hourly" in run(env, "schedules", "list", cid).stdout
    assert s["id"] in [x["id"] for x in run_json(env, "schedules", "list", cid, "--json")["items"]]
    assert run_json(env, "schedules", "show", str(s["id"]))["name"] == "hourly"
    assert run_json(env, "schedules", "disable", str(s["id"]), "--json")["enabled"] is False
    assert run_json(env, "schedules", "enable", str(s["id"]), "--json")["enabled"] is True
    assert "deleted" in run(env, "schedules", "delete", str(s["id"])).stdout
    assert run(env, "schedules", "show", str(s["id"]), code=2).stderr.startswith("parcal: 404")
    both = run(env, "schedules", "create", cid, "--method", "nonlinear", code=2)
    assert "interval_seconds" in both.stderr


# -------------------------------------------------------------------- tokens
def test_tokens_commands(env: dict[str, str]) -> None:
    assert run_json(env, "tokens", "me", "--json")["name"] == "bootstrap"
    t = run_json(env, "tokens", "create", f"lab-{next(_n)}", "--role", "viewer", "--json")
    assert t["token"].startswith("pcl_")
    assert t["name"] in run(env, "tokens", "list", "--limit", "200").stdout
    viewer = {**env, "PARCAL_TOKEN": t["token"]}
    assert run_json(viewer, "tokens", "me", "--json")["role"] == "viewer"
    assert run(viewer, "tokens", "list", code=2).stderr.startswith("parcal: 403")
    assert "revoked" in run(env, "tokens", "revoke", str(t["id"])).stdout
    assert run(viewer, "tokens", "me", code=2).stderr.startswith("parcal: 401")


# ------------------------------------------------------------------ workflow
# small plans keep the simulated collect short (the nonlinear minimum for this robot is 13)
PLAN_ARGS = ("--calibration-poses", "14", "--end-effector-poses", "5", "--validation-poses", "4")


def reconfigure(
    env: dict[str, str],
    robot: dict[str, Any],
    assembly: Path,
    controller: str,
    *more: str,
    code: int = 0,
) -> Any:
    """``parcal workflow reconfigure`` of ``robot``: ``--assembly``, ``--controller``, ``more``."""
    where = ("--assembly", str(assembly), "--controller", controller)
    return run(env, "workflow", "reconfigure", str(robot["id"]), *where, *more, code=code)


@pytest.mark.extended  # the Quickstart test runs reconfigure, show and versions list too
def test_workflow_reconfigure_show_list(
    env: dict[str, str], robot: dict[str, Any], files: dict[str, Path], sim: ControllerSimHandle
) -> None:
    r = reconfigure(env, robot, files["assembly"], sim.bus_spec, *PLAN_ARGS)
    out = r.stdout
    for step in STEPS:  # each step of the engine's reconfiguration
        assert re.search(rf"\[succeeded\] {step}\b", out), out
    m = re.search(r"tool position rms ([0-9.e+-]+) mm before, ([0-9.e+-]+) mm after", out)
    assert m and float(m.group(1)) > 1.0 and float(m.group(2)) < 1e-3
    wid = int(re.search(r"workflow (\d+) started", out).group(1))  # type: ignore[union-attr]
    shown = run_json(env, "workflow", "show", str(wid))
    assert shown["status"] == "succeeded" and shown["result"]["active_hash"] == sim.active_hash()
    assert str(wid) in run(env, "workflow", "list", "--limit", "200").stdout


def test_workflow_manual_approval(
    env: dict[str, str], robot: dict[str, Any], files: dict[str, Path], sim: ControllerSimHandle
) -> None:
    r = reconfigure(env, robot, files["assembly"], sim.bus_spec, "--approval", "manual", *PLAN_ARGS)
    wid = int(re.search(r"workflow (\d+) awaits approval", r.stdout).group(1))  # type: ignore[union-attr]
    assert "[  waiting] approval          v2 is the candidate, waiting for approval" in r.stdout
    before = sim.active_hash()
    approved = run(env, "workflow", "approve", str(wid), "--reason", "report checked")
    assert f"workflow {wid} succeeded" in approved.stdout
    assert sim.active_hash() != before
    again = run(env, "workflow", "approve", str(wid), code=2)
    assert again.stderr.startswith("parcal: 409")


def test_workflow_of_an_operator_waits_for_a_deployer_to_approve(
    env: dict[str, str], robot: dict[str, Any], files: dict[str, Path], sim: ControllerSimHandle
) -> None:
    """Started with an operator's token (approval "auto"), the workflow does not deploy: it
    waits; ``parcal workflow approve`` with the operator's token is refused (403), with a
    deployer's it deploys."""
    op = run_json(env, "tokens", "create", f"wf-op-{next(_n)}", "--role", "operator", "--json")
    dep = run_json(env, "tokens", "create", f"wf-dep-{next(_n)}", "--role", "deployer", "--json")
    as_op = {**env, "PARCAL_TOKEN": op["token"]}
    before = sim.active_hash()
    r = reconfigure(as_op, robot, files["assembly"], sim.bus_spec, *PLAN_ARGS)
    wid = int(re.search(r"workflow (\d+) awaits approval by a deployer", r.stdout).group(1))  # type: ignore[union-attr]
    assert sim.active_hash() == before
    refused = run(as_op, "workflow", "approve", str(wid), code=2)
    assert refused.stderr.startswith("parcal: 403")
    approved = run({**env, "PARCAL_TOKEN": dep["token"]}, "workflow", "approve", str(wid))
    assert f"workflow {wid} succeeded" in approved.stdout
    shown = run_json(env, "workflow", "show", str(wid))
    assert shown["steps"][7]["output"]["approved_by"] == dep["name"]
    assert sim.active_hash() == shown["result"]["active_hash"] != before


def test_workflow_resume_after_failure(
    env: dict[str, str], robot: dict[str, Any], files: dict[str, Path], tmp_path: Path
) -> None:
    sock = tmp_path / "late.sock"
    r = reconfigure(env, robot, files["assembly"], f"hub://{sock}", *PLAN_ARGS, code=1)
    assert "[   failed] collect" in r.stdout
    wid = int(re.search(r"workflow (\d+) started", r.stdout).group(1))  # type: ignore[union-attr]
    with controller_sim(sock) as late:
        resumed = run(env, "workflow", "resume", str(wid))
        assert f"workflow {wid} succeeded" in resumed.stdout
        assert (
            run_json(env, "workflow", "show", str(wid))["result"]["active_hash"]
            == late.active_hash()
        )
    assert run(env, "workflow", "resume", str(wid), code=2).stderr.startswith("parcal: 409")


def test_workflow_no_wait_and_bad_assembly(
    env: dict[str, str], robot: dict[str, Any], tmp_path: Path
) -> None:
    bad = tmp_path / "a.json"
    bad.write_text("[1, 2]")
    r = reconfigure(env, robot, bad, "hub:///x", code=2)
    assert "must be a JSON object" in r.stderr
    missing = reconfigure(env, robot, tmp_path / "no.json", "x", code=2)
    assert "cannot read" in missing.stderr


def test_workflow_example_assembly_and_default_controller(
    env: dict[str, str], robot: dict[str, Any], tmp_path: Path
) -> None:
    out = tmp_path / "thesis.assembly.json"
    r = runner.invoke(app, ["workflow", "example-assembly", "--out", str(out)])  # offline
    assert r.exit_code == 0, r.output
    assert json.loads(out.read_text()) == json.loads(json.dumps(thesis_assembly()))
    # the test server has no PARCAL_CONTROLLER_URL: --controller is then required
    r2 = run(env, "workflow", "reconfigure", str(robot["id"]), "--assembly", str(out), code=2)
    assert "PARCAL_CONTROLLER_URL" in r2.stderr and r2.stderr.startswith("parcal: 422")


def test_every_remote_command_is_tested_here() -> None:
    """Each command of clients/api/remote.py is invoked by a test of this file (or test_demo)."""
    from clients.api import remote

    here = re.sub(r"\s+", " ", Path(__file__).read_text())  # calls split over lines
    groups = {
        "robots": remote.robots_app,
        "configs": remote.configs_app,
        "sessions": remote.sessions_app,
        "jobs": remote.jobs_app,
        "versions": remote.versions_app,
        "deploy": remote.deploy_app,
        "schedules": remote.schedules_app,
        "tokens": remote.tokens_app,
        "workflow": remote.workflow_app,
    }
    missing = []
    for group, typer_app in groups.items():
        for cmd in typer_app.registered_commands:
            name = cmd.name or ""
            if f'"{group}", "{name}"' not in here and f'["{group}", "{name}"' not in here:
                missing.append(f"{group} {name}")
    assert not missing, missing
    assert '"health"' in here
    assert '["demo"]' in (Path(__file__).parent / "test_demo.py").read_text()


def test_serve_with_controller_sim_runs_the_quickstart(tmp_path: Path) -> None:
    """``parcal serve --with-controller-sim`` as a real process, then the Quickstart commands."""
    import os
    import subprocess
    import sys
    import time

    import kinematics
    from clients.api.client import Client, ConnectionFailed
    from clients.api.demo import free_port

    token = "pcl_quickstart-admin-token-0123456789"
    port = free_port()
    data = tmp_path / "parcal-data"
    proc_env = {
        **os.environ,
        "PARCAL_DATA_DIR": str(data),
        "PARCAL_BOOTSTRAP_TOKEN": token,
        "PARCAL_LOG_LEVEL": "WARNING",
    }
    proc_env.pop("PARCAL_CONTROLLER_URL", None)
    cmd = [sys.executable, "-c", "from clients.api.cli import main; main()", "serve"]
    proc = subprocess.Popen(
        [*cmd, "--port", str(port), "--with-controller-sim"],
        env=proc_env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    url = f"http://127.0.0.1:{port}"
    try:
        with Client(url, token) as c:
            t_end = time.monotonic() + 60
            while True:
                try:
                    c.health_live()
                    break
                except ConnectionFailed:
                    assert proc.poll() is None, proc.stdout.read() if proc.stdout else ""
                    assert time.monotonic() < t_end, "serve did not start"
                    time.sleep(0.2)
        env = {"PARCAL_URL": url, "PARCAL_TOKEN": token}
        robot_json = Path(kinematics.__file__).parent / "data" / "thesis_robot.json"
        assert (
            run_json(env, "robots", "create", "cell-3", "--robot", str(robot_json), "--json")["id"]
            == 1
        )
        asm = tmp_path / "cell-3.assembly.json"
        run(env, "workflow", "example-assembly", "--out", str(asm))
        r = run(env, "workflow", "reconfigure", "1", "--assembly", str(asm), *PLAN_ARGS)
        assert "workflow 1 succeeded: v2 deployed" in r.stdout
        shown = run_json(env, "workflow", "show", "1")
        assert shown["params"]["controller"].startswith("hub://")
        versions = run(env, "versions", "list", "2").stdout
        assert "deployed" in versions and "end-effector" in versions
    finally:
        proc.terminate()
        out = proc.communicate(timeout=30)[0]
    assert "controller simulator on hub://" in out
    sock = Path(shown["params"]["controller"].removeprefix("hub://"))
    assert not sock.exists()  # the simulator child stopped with the server
