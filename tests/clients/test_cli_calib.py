"""``parcal simulate`` and ``parcal calibrate`` (CLI contract of shared/formats/README.md)."""

from __future__ import annotations

import json
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from typer.testing import CliRunner

from calibration.api import methods
from calibration.session import Session
from clients.api.cli import app
from kinematics import se3
from kinematics.examples import thesis_robot_document
from kinematics.robot import Robot
from tests.conftest import SHARED

FORMATS = SHARED / "formats"
runner = CliRunner()


@pytest.fixture(scope="module")
def robot_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    p = tmp_path_factory.mktemp("robot") / "robot.json"
    p.write_text(json.dumps(thesis_robot_document()))
    return p


@pytest.fixture(scope="module")
def simulated(robot_file: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sim")
    _simulate(robot_file, out)
    return out


def _simulate(robot_file: Path, out: Path) -> None:
    """``parcal simulate``: 30 noisy poses and 20 held-out ones, seed 7, into ``out``."""
    _parcal(
        "simulate",
        robot_file,
        "--poses 30 --noise uniform:0.002 --seed 7 --validation-poses 20 --out",
        out,
    )


def _parcal(*parts: str | Path) -> None:
    """``parcal`` with ``parts`` (a string: words; a path: one argument); it must succeed."""
    args = [w for p in parts for w in (p.split() if isinstance(p, str) else [str(p)])]
    r = runner.invoke(app, args)
    assert r.exit_code == 0, r.output


def _schema(name: str) -> dict[str, object] | None:
    p = FORMATS / name
    return json.loads(p.read_text()) if p.exists() else None


def test_simulate_writes_sessions_and_truth(simulated: Path, robot_file: Path) -> None:
    names = sorted(p.name for p in simulated.iterdir())
    assert names == ["session.json", "truth.json", "validation.json"]
    doc = json.loads((simulated / "session.json").read_text())
    schema = _schema("session.schema.json")
    if schema is not None:
        jsonschema.Draft202012Validator(schema).validate(doc)
    assert doc["format"] == "parcal.session/1" and len(doc["joint_values"]) == 30
    truth = json.loads((simulated / "truth.json").read_text())
    assert truth["format"] == "parcal.truth/1"
    true = Robot.from_dict(truth["true_robot"])
    nominal = Robot.from_dict(json.loads(robot_file.read_text()))
    # the noise-free joint values close the loops of the true robot at the true poses
    t = truth["sessions"]["session.json"]
    q = nominal.flatten_q(t["joint_values"])
    T = np.array(t["T_base_platform"])
    np.testing.assert_allclose(
        true.leg_end_positions(q),
        se3.transform_points(T[:, None], true.platform_points),
        atol=1e-9,
    )
    # the written readings differ from the truth by the passive noise only
    s = Session.from_dict(doc, nominal)
    d = s.q - q
    assert np.all(d[:, nominal.actuated_mask] == 0)
    assert 0 < np.abs(d[:, nominal.passive_mask]).max() <= 0.002


def test_simulate_is_reproducible(robot_file: Path, simulated: Path, tmp_path: Path) -> None:
    _simulate(robot_file, tmp_path)
    assert (tmp_path / "session.json").read_text() == (simulated / "session.json").read_text()


def test_simulate_end_effector(robot_file: Path, tmp_path: Path) -> None:
    _parcal(
        "simulate",
        robot_file,
        "--poses 5 --kind end-effector --errors random:0.5",
        "--cmm-noise uniform:1,0.001 --sessions 2 --out",
        tmp_path,
    )
    for name in ("session_1.json", "session_2.json"):
        doc = json.loads((tmp_path / name).read_text())
        assert doc["kind"] == "end-effector" and len(doc["T_world_tool"]) == 5
    a = json.loads((tmp_path / "session_1.json").read_text())["joint_values"]
    b = json.loads((tmp_path / "session_2.json").read_text())["joint_values"]
    assert a != b


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--noise", "laplace:1"], "--noise"),
        (["--cmm-noise", "uniform:1"], "--cmm-noise"),
        (["--errors", "wild"], "--errors"),
        (["--kind", "other"], "--kind"),
        (["--poses", "0"], "--poses"),
    ],
)
def test_simulate_bad_options(
    robot_file: Path, tmp_path: Path, args: list[str], message: str
) -> None:
    r = runner.invoke(app, ["simulate", str(robot_file), "--out", str(tmp_path), *args])
    assert r.exit_code == 2
    assert r.output.startswith(f"parcal: {message}") and len(r.output.strip().splitlines()) == 1
    assert "Traceback" not in r.output


def _method() -> str:
    for m in ("linear-distance", "nonlinear", "linear-residue"):
        if m in methods():
            return m
    pytest.skip("no self-calibration method registered yet")


def test_calibrate_writes_valid_result(robot_file: Path, simulated: Path, tmp_path: Path) -> None:
    method = _method()
    out = tmp_path / "result.json"
    _parcal(
        "calibrate",
        robot_file,
        simulated / "session.json",
        "--method",
        method,
        "--validate",
        simulated / "validation.json",
        "--out",
        out,
    )
    doc = json.loads(out.read_text())
    schema = _schema("result.schema.json")
    if schema is not None:
        jsonschema.Draft202012Validator(schema).validate(doc)
    assert doc["method"] == method and doc["timings"]["identification_s"] >= 0
    ev = doc["metrics"]["validation"]["evaluation"]
    before = ev["before"]["leg_end_distance_error_mm"]["mean"]
    after = ev["after"]["leg_end_distance_error_mm"]["mean"]
    assert before > 10.0 and after < 0.1 * before  # held-out poses improve
    cal = Robot.from_dict(doc["calibrated_robot"])
    assert cal.n_legs == 3


def test_calibrate_end_effector_method(robot_file: Path, tmp_path: Path) -> None:
    if "end-effector" not in methods():
        pytest.skip("end-effector method not registered yet")
    _parcal(
        "simulate",
        robot_file,
        "--poses 20 --kind end-effector --known-platform-poses --out",
        tmp_path,
    )
    out = tmp_path / "r.json"
    _parcal(
        "calibrate",
        robot_file,
        tmp_path / "session.json",
        "--method end-effector --out",
        out,
        "--full",
    )
    ev = json.loads(out.read_text())["metrics"]["calibration"]["evaluation"]
    assert ev["before"]["tool_position_deviation_mm"]["mean"] > 10.0
    assert ev["after"]["tool_position_deviation_mm"]["mean"] < 1e-6


def test_calibrate_bad_input(robot_file: Path, simulated: Path, tmp_path: Path) -> None:
    sess = str(simulated / "session.json")
    out = str(tmp_path / "r.json")
    cases: list[tuple[list[str], str]] = [
        ([str(robot_file), sess, "--method", "bogus", "--out", out], "parcal: --method: unknown"),
        (
            [str(robot_file), str(tmp_path / "none.json"), "--method", _method(), "--out", out],
            f"parcal: {tmp_path / 'none.json'}: cannot read",
        ),
    ]
    bad = tmp_path / "bad.json"
    bad.write_text(
        json.dumps(
            {
                "format": "parcal.session/1",
                "kind": "self-calibration",
                "joint_values": [[[1, 2], [1, 2, 3], [1, 2, 3]]],
            }
        )
    )
    cases.append(
        (
            [str(robot_file), str(bad), "--method", _method(), "--out", out],
            f"parcal: {bad}: joint_values[0][0]",
        )
    )
    broken = tmp_path / "robot_bad.json"
    rd = thesis_robot_document()
    del rd["legs"][1]["leg_end"]
    broken.write_text(json.dumps(rd))
    cases.append(
        (
            [str(broken), sess, "--method", _method(), "--out", out],
            f"parcal: {broken}: legs[1].leg_end",
        )
    )
    cases.append(
        (
            [str(robot_file), sess, "--method", _method(), "--option", "nokey", "--out", out],
            "parcal: --option",
        )
    )
    for args, message in cases:
        r = runner.invoke(app, ["calibrate", *args])
        assert r.exit_code == 2, (args, r.output)
        assert r.output.startswith(message), r.output
        assert len(r.output.strip().splitlines()) == 1 and "Traceback" not in r.output
    assert not Path(out).exists()
