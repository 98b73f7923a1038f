"""CLI: identifiability, plan, uncertainty, singularity and calibrate --method integrated."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from clients.api.cli import app
from kinematics.examples import thesis_robot_document
from kinematics.validation import validate_poses_document

runner = CliRunner()


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("beyond")
    robot = d / "robot.json"
    robot.write_text(json.dumps(thesis_robot_document()))
    r = runner.invoke(
        app,
        [
            "simulate", str(robot), "--out", str(d / "sim"), "--poses", "30",
            "--kind", "end-effector", "--noise", "uniform:0.002",
            "--cmm-noise", "uniform:1,0.001", "--seed", "4",
        ],
    )  # fmt: skip
    assert r.exit_code == 0, r.output
    res = d / "result.json"
    r = runner.invoke(
        app,
        [
            "calibrate", str(robot), str(d / "sim" / "session.json"),
            "--method", "integrated", "--out", str(res), "--full",
        ],
    )  # fmt: skip
    assert r.exit_code == 0, r.output
    return {"dir": d, "robot": robot, "session": d / "sim" / "session.json", "result": res}


def test_calibrate_integrated_writes_a_result(files: dict[str, Path]) -> None:
    doc = json.loads(files["result"].read_text())
    assert doc["method"] == "integrated"
    assert doc["diagnostics"]["rank"] == 54
    after = doc["metrics"]["calibration"]["after"]["position_deviation_mm"]
    before = doc["metrics"]["calibration"]["before"]["position_deviation_mm"]
    assert after < 1.5 < 10 < before


def test_identifiability(files: dict[str, Path]) -> None:
    out = files["dir"] / "id.json"
    r = runner.invoke(
        app, ["identifiability", str(files["robot"]), str(files["session"]), "--out", str(out)]
    )
    assert r.exit_code == 0, r.output
    assert "54 of 84" in r.output
    doc = json.loads(out.read_text())
    assert doc["rank"] == 54 and doc["gauge_dimension"] == 30 and len(doc["base_parameters"]) == 54
    r = runner.invoke(
        app, ["identifiability", str(files["robot"]), str(files["session"]), "--model", "nonlinear"]
    )
    assert r.exit_code == 0 and "41 of 72" in r.output


@pytest.mark.parametrize("criterion", [None, pytest.param("D", marks=pytest.mark.extended)])
def test_plan(files: dict[str, Path], criterion: str | None) -> None:
    out = files["dir"] / f"poses-{criterion}.json"
    extra = [] if criterion is None else ["--criterion", criterion]
    r = runner.invoke(
        app,
        [
            "plan", str(files["robot"]), "--poses", "12", "--candidates", "80",
            "--seed", "3", "--out", str(out), *extra,
        ],
    )  # fmt: skip
    assert r.exit_code == 0, r.output
    doc = json.loads(out.read_text())
    T = validate_poses_document(doc)
    assert T.shape == (12, 4, 4)
    want = "I" if criterion is None else criterion.upper()  # default: I-optimal
    assert len(doc["joint_values"]) == 12 and doc["plan"]["criterion"] == want
    assert 0 < doc["plan"]["predicted_rms_mm"] < 5.0
    m = re.search(
        r"predicted RMS tool error (\S+) mm \(the best 12 of the candidates: (\S+) mm at "
        r"least, efficiency (\S+)\)",
        r.output,
    )
    assert m, r.output
    # the bound printed beside the result: no 12 of the candidates predict better
    assert float(m.group(2)) <= float(m.group(1)) + 1e-3
    assert float(m.group(3)) == pytest.approx(float(m.group(2)) / float(m.group(1)), abs=0.02)
    assert doc["plan"]["bound_rms_mm"] == pytest.approx(float(m.group(2)), rel=1e-2)
    for stage in ("candidates", "greedy", "exchange"):  # the progress bar (stderr)
        assert stage in r.output, r.output


def test_plan_bad_criterion(files: dict[str, Path]) -> None:
    r = runner.invoke(
        app,
        [
            "plan", str(files["robot"]), "--poses", "5", "--candidates", "20",
            "--criterion", "e", "--out", str(files["dir"] / "x.json"),
        ],
    )  # fmt: skip
    assert r.exit_code == 2 and "--criterion" in r.output and "Traceback" not in r.output


def test_uncertainty(files: dict[str, Path]) -> None:
    out = files["dir"] / "unc.json"
    r = runner.invoke(
        app,
        [
            "uncertainty", str(files["robot"]), str(files["result"]), str(files["session"]),
            "--out", str(out),
        ],
    )  # fmt: skip
    assert r.exit_code == 0, r.output
    doc = json.loads(out.read_text())
    std = np.array(doc["tool_position"]["std"])
    assert std.shape == (30, 3) and np.all((std > 0.01) & (std < 2.0))
    np.testing.assert_allclose(doc["tool_position"]["bound"], 1.959964 * std, rtol=1e-5)


def test_singularity(files: dict[str, Path]) -> None:
    png = files["dir"] / "s.png"
    out = files["dir"] / "s.json"
    r = runner.invoke(
        app,
        [
            "singularity", str(files["robot"]), "--png", str(png), "--grid", "9",
            "--z", "650", "--session", str(files["session"]), "--out", str(out),
        ],
    )  # fmt: skip
    assert r.exit_code == 0, r.output
    assert png.read_bytes().startswith(b"\x89PNG")
    doc = json.loads(out.read_text())
    assert len(doc["session"]["condition"]) == 30 and doc["session"]["flagged"] == []


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["plan", "{robot}", "--poses", "0", "--out", "{dir}/x.json"], "--poses"),
        (["plan", "{robot}", "--poses", "3", "--criterion", "Q", "--out", "{dir}/x.json"],
         "--criterion"),
        (["identifiability", "{robot}", "{session}", "--model", "x"], "--model"),
        (["uncertainty", "{robot}", "{robot}", "{session}", "--out", "{dir}/u.json"], "format"),
        (["singularity", "{robot}", "--png", "{dir}/x.png", "--grid", "1"], "--grid"),
        (["identifiability", "{dir}/missing.json", "{session}"], "cannot read"),
    ],
)  # fmt: skip
def test_bad_input(files: dict[str, Path], args: list[str], message: str) -> None:
    subst = {k: str(v) for k, v in files.items()}
    r = runner.invoke(app, [a.format(**subst) for a in args])
    assert r.exit_code == 2
    assert message in r.output and "Traceback" not in r.output
