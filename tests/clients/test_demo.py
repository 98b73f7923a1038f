"""``parcal demo``: the whole workflow against the simulators."""

from __future__ import annotations

import json
import re
import time
from pathlib import Path

import pytest
from sqlalchemy import select
from typer.testing import CliRunner

from clients.api.cli import app
from clients.api.demo import run_demo
from devices.powercube import codec
from kinematics.robot import Robot
from service.db import Database
from service.deployments.models import Deployment
from service.settings import Settings
from service.versions.models import Alias, ModelVersion

#: Generous deadlines: the demo must succeed on a loaded host, only slower (every gateway
#: request retries until its deadline; see docs/powercube.md, "Testing under load").
GENEROUS = {"PARCAL_DEPLOY_DEADLINE_S": "120", "PARCAL_COLLECT_DEADLINE_S": "600"}


def test_parcal_demo_command_runs_the_whole_workflow() -> None:
    t0 = time.perf_counter()
    r = CliRunner().invoke(app, ["demo"], env={"PARCAL_URL": "http://127.0.0.1:9", **GENEROUS})
    seconds = time.perf_counter() - t0
    assert r.exit_code == 0, r.output
    # the demo prints its time ("done in ... s"); this bound only catches a hang, it does
    # not ask a loaded host to be fast
    assert seconds < 900.0
    out = r.stdout
    before = re.search(r"before \(nominal model\):\s+mean \S+\s+rms (\S+)", out)
    after = re.search(r"after  \(calibrated model\):\s+mean \S+\s+rms (\S+)", out)
    assert before and after, out
    assert float(before.group(1)) > 1.0  # the thesis errors move the tool by mm
    # the demo's laser tracker (about 10 um and 1e-4 rad of noise) sets the floor: tens
    # of um on the held-out poses where the nominal model is off by mm
    assert float(after.group(1)) < min(0.2, 0.01 * float(before.group(1)))
    assert "deployed v2 to the simulated controller" in out
    assert "matches the workflow's record: True" in out
    for step in ("configure", "collect", "self_calibration", "end_effector", "deploy"):
        assert re.search(rf"\[succeeded\] {step}\b", out)


def test_demo_deployment_confirmed_by_the_controller(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    for name, value in GENEROUS.items():
        monkeypatch.setenv(name, value)
    lines: list[str] = []
    res = run_demo(
        tmp_path,
        plan={"calibration_poses": 20, "end_effector_poses": 8, "validation_poses": 6},
        tracker="simulated:thesis",  # exact tool poses: the calibration reaches round-off
        echo=lines.append,
    )
    assert res["active_hash"] != res["initial_hash"]
    assert res["active_hash"] == res["reported_hash"]
    # independently: the controller runs exactly the deployed version's model
    db = Database(Settings(data_dir=tmp_path))
    try:
        with db.read() as s, s.begin():
            dep = s.scalars(select(Deployment)).one()
            v = s.get(ModelVersion, dep.version_id)
            assert v is not None
            deployed_alias = s.scalars(
                select(Alias).where(
                    Alias.configuration_id == v.configuration_id, Alias.name == "deployed"
                )
            ).one()
            robot = Robot.from_dict(json.loads(v.robot_json))
            label = f"v{v.number}"
            assert dep.status == "deployed" and deployed_alias.version_id == v.id
    finally:
        db.dispose()
    assert codec.model_hash(codec.encode(robot, label)).hex() == res["active_hash"]
    acc = res["accuracy"]
    assert acc["before"]["tool_position_deviation_mm"]["rms"] > 1.0
    assert acc["after"]["tool_position_deviation_mm"]["rms"] < 1e-6
    assert any("accuracy on the held-out poses" in x for x in lines)


def test_spawned_controller_sim_answers_and_stops(tmp_path: Path) -> None:
    from clients.api.demo import spawn_controller_sim
    from devices.powercube.gateway import Gateway
    from devices.powercube.transport import open_bus
    from kinematics.examples import thesis_robot

    sim = spawn_controller_sim(tmp_path / "c.sock")
    try:
        assert sim.bus_spec == f"hub://{tmp_path / 'c.sock'}"
        gw = Gateway(open_bus(sim.bus_spec), thesis_robot(), module_timeout=0.5)
        try:
            active = gw.query_active()
            assert active.version == "initial" and len(active.hash) == 64
            assert gw.read_joints().shape == (9,)
        finally:
            gw.close()
    finally:
        sim.stop()
    assert sim.process.poll() is not None


def test_spawned_controller_sim_failure_is_reported(tmp_path: Path) -> None:
    import pytest

    from clients.api.demo import spawn_controller_sim

    with pytest.raises(RuntimeError, match="controller-sim exited"):
        spawn_controller_sim(tmp_path / "no-such-dir" / "c.sock")


def test_demo_that_outlasts_its_timeout_fails_with_one_line() -> None:
    """``--timeout`` bounds the wait for the workflow; giving up is one line, no traceback."""
    r = CliRunner().invoke(
        app, ["demo", "--timeout", "1"], env={"PARCAL_URL": "http://127.0.0.1:9"}
    )
    assert r.exit_code == 1, r.output
    assert r.exception is None or isinstance(r.exception, SystemExit), r.exception
    last = r.output.strip().splitlines()[-1]
    assert re.fullmatch(r"parcal: demo: workflow 1: still \w+ after 1\.0 s \(after .* s\)", last), (
        last
    )
    assert "Traceback" not in r.output
