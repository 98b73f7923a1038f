"""``parcal tracker import``: a tracker export into an end-effector session file, then
``parcal calibrate --method end-effector`` gives the same result as on the original session;
bad input ends in one line naming the file, line and column."""

from __future__ import annotations

import datetime as dt
import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from calibration.tracker import TrackerFormat
from clients.api.cli import app
from kinematics import se3
from kinematics.examples import thesis_robot_document
from tests.calibration.test_tracker_roundtrip import DT_S, T0_S, Convention, write_tracker

runner = CliRunner()
G = se3.exp(np.array([-1500.0, 2200.0, 300.0, -0.1, 0.15, -2.4]))  # T_{B0,K}


def _run(*args: str | Path) -> tuple[int, str, str]:
    r = runner.invoke(app, [str(a) for a in args])
    return r.exit_code, r.stdout, r.stderr


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("tracker-cli")
    robot = d / "robot.json"
    robot.write_text(json.dumps(thesis_robot_document()))
    code, _out, err = _run(
        "simulate",
        robot,
        "--poses",
        "16",
        "--kind",
        "end-effector",
        "--cmm-noise",
        "gauss:0.01,0.0001",
        "--known-platform-poses",
        "--seed",
        "3",
        "--out",
        d / "sim",
    )
    assert code == 0, err
    sess = json.loads((d / "sim" / "session.json").read_text())
    bare = {k: v for k, v in sess.items() if k != "T_world_tool"}
    bare["kind"] = "self-calibration"
    (d / "joints.json").write_text(json.dumps(bare))
    (d / "reg.json").write_text(json.dumps({"T_world_tracker": G.tolist()}))
    T_k = se3.inv(G) @ np.array(sess["T_world_tool"])
    measured = np.ones(len(T_k), dtype=bool)
    measured[[1, 9]] = False
    (d / "measured.json").write_text(json.dumps(measured.tolist()))
    fmt = TrackerFormat(orientation="quat-xyzw", units="in", delimiter="\t", match="time")
    (d / "tracker.tsv").write_text(write_tracker(T_k, measured, Convention("cli", fmt, "iso")))
    times = "\n".join(
        dt.datetime.fromtimestamp(T0_S + DT_S * k, dt.UTC).isoformat() for k in range(len(T_k))
    )
    (d / "times.txt").write_text("# when each pose's joints were read\n" + times + "\n")
    fmt = TrackerFormat(orientation="euler", euler="zyx", angles="rad")
    (d / "euler.csv").write_text(write_tracker(T_k, measured, Convention("cli", fmt)))
    return {
        "dir": d,
        "robot": robot,
        "session": d / "sim" / "session.json",
        "joints": d / "joints.json",
        "reg": d / "reg.json",
        "tsv": d / "tracker.tsv",
        "times": d / "times.txt",
        "euler": d / "euler.csv",
        "measured": d / "measured.json",
    }


def _calibration(robot: Path, session: Path, out: Path) -> np.ndarray:
    code, _o, err = _run("calibrate", robot, session, "--method", "end-effector", "--out", out)
    assert code == 0, err
    cal = json.loads(out.read_text())["calibrated_robot"]
    return np.concatenate([np.ravel(cal["T_world_base"]), np.ravel(cal["T_platform_tool"])])


def test_import_and_calibrate_equals_the_original(files: dict[str, Path]) -> None:
    d = files["dir"]
    measured = np.array(json.loads(files["measured"].read_text()))
    sess = json.loads(files["session"].read_text())
    ref = {**sess, "T_world_tool": np.array(sess["T_world_tool"])[measured].tolist()}
    ref["joint_values"] = [jv for jv, m in zip(sess["joint_values"], measured, strict=True) if m]
    ref["T_base_platform"] = np.array(sess["T_base_platform"])[measured].tolist()
    (d / "ref.json").write_text(json.dumps(ref))
    want = _calibration(files["robot"], d / "ref.json", d / "ref_result.json")
    runs: list[tuple[Path, list[str], list[str | Path]]] = [
        (
            files["tsv"],
            ["--format", "quat-xyzw", "--units", "in", "--match", "time"],
            ["--pose-times", files["times"]],
        ),
        (files["euler"], ["--format", "euler", "--euler", "zyx", "--angles", "rad"], []),
    ]
    for k, (path, opts, extra) in enumerate(runs):
        out = d / f"ee_{k}.json"
        code, stdout, err = _run(
            "tracker",
            "import",
            path,
            "--robot",
            files["robot"],
            "--session",
            files["joints"],
            *opts,
            *extra,
            "--registration",
            files["reg"],
            "-o",
            out,
        )
        assert code == 0, err
        assert "14 of 16 poses measured, 2 without a measurement: [1, 9]" in stdout
        assert "left out" in err  # the dropouts are a warning
        doc = json.loads(out.read_text())
        assert doc["kind"] == "end-effector" and len(doc["T_world_tool"]) == 14
        np.testing.assert_allclose(doc["T_world_tool"], ref["T_world_tool"], rtol=0, atol=1e-9)
        got = _calibration(files["robot"], out, d / f"result_{k}.json")
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)


def test_estimated_registration_is_written(files: dict[str, Path]) -> None:
    d = files["dir"]
    code, stdout, err = _run(
        "tracker",
        "import",
        files["euler"],
        "--robot",
        files["robot"],
        "--session",
        files["joints"],
        "--format",
        "euler",
        "--euler",
        "zyx",
        "--angles",
        "rad",
        "--registration",
        "estimate",
        "--registration-out",
        d / "reg_out.json",
        "-o",
        d / "ee_est.json",
    )
    assert code == 0, err
    assert "registration estimated from 14 poses" in stdout
    reg = json.loads((d / "reg_out.json").read_text())
    assert reg["format"] == "parcal.registration/1" and reg["source"] == "estimated"
    T = np.array(reg["T_world_tracker"])
    assert np.linalg.norm(se3.log(G @ se3.inv(T))[3:]) < 0.1


@pytest.mark.parametrize(
    ("content", "opts", "message"),
    [
        (
            "pose,x,y,z,qw,qx,qy,qz\n0,1,2,3,1,0,0,0\n1,1,two,3,1,0,0,0\n",
            [],
            "line 3, column 3 (y): not a number: 'two'",
        ),
        (
            "pose,x,y,z,qw,qx,qy,qz\n0,1,2,3,1,0,0,0\n0,1,2,3,1,0,0,0\n",
            [],
            "line 3, column 1 (pose): pose 0 is measured twice (also on line 2)",
        ),
        (
            "pose,x,y,z,a1,a2,a3\n0,1,2,3,0,0,0\n",
            ["--format", "euler"],
            "--euler: None: name the sequence",
        ),
        ("pose,x,y,z\n0,1,2,3\n", ["--units", "cm"], "--units: 'cm', must be one of"),
        ("pose,x,y,z,qw,qx,qy,qz\n", [], "line 2: no data rows below the header"),
        ("pose,x,y,z\n", ["--match", "time"], "--pose-times: required with --match time"),
        ("pose,x,y,z\n", ["--column", "position"], "--column: 'position': expected ROLE=NAME"),
    ],
)
def test_bad_input_is_one_line(
    files: dict[str, Path], tmp_path: Path, content: str, opts: list[str], message: str
) -> None:
    bad = tmp_path / "bad.csv"
    bad.write_text(content)
    code, _o, err = _run(
        "tracker",
        "import",
        bad,
        "--robot",
        files["robot"],
        "--session",
        files["joints"],
        *opts,
        "-o",
        tmp_path / "out.json",
    )
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("parcal: "), err
    assert message in lines[0], lines[0]
    if "line" in message:
        assert lines[0].startswith(f"parcal: {bad}: line ")
    assert not (tmp_path / "out.json").exists()


def test_missing_files_and_bad_pose_times(files: dict[str, Path], tmp_path: Path) -> None:
    base: list[str | Path] = ["tracker", "import", "--robot", files["robot"]]
    base += ["--session", files["joints"]]
    code, _o, err = _run(*base, tmp_path / "none.csv", "-o", tmp_path / "o.json")
    assert code == 2 and "none.csv: cannot read" in err
    times = tmp_path / "times.txt"
    times.write_text("1.0\nlater\n")
    code, _o, err = _run(
        *base, files["tsv"], "--match", "time", "--pose-times", times, "-o", tmp_path / "o.json"
    )
    assert code == 2 and f"{times}: line 2, column 1 (time):" in err
