"""parcal robot validate/compile, fk, ik, workspace: CliRunner and a real subprocess."""

from __future__ import annotations

import copy
import importlib.util
import json
import subprocess
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner

from clients.api.cli import app
from kinematics import se3
from kinematics.examples import section44_robot, thesis_robot
from kinematics.ik import inverse
from kinematics.modules import section44_assembly

PARCAL = Path(__file__).resolve().parents[2] / ".venv" / "bin" / "parcal"
runner = CliRunner()
HAS_WORKSPACE = importlib.util.find_spec("kinematics.workspace") is not None


def _write(path: Path, doc: Any) -> Path:
    path.write_text(json.dumps(doc))
    return path


def _poses(P: int = 6, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.stack(
        [
            se3.make_transform(
                se3.exp_so3(rng.normal(size=3) * 0.1),
                [rng.normal() * 20, rng.normal() * 20, 650 + rng.normal() * 20],
            )
            for _ in range(P)
        ]
    )


@pytest.fixture
def files(tmp_path: Path) -> dict[str, Path]:
    robot = thesis_robot()
    T = _poses()
    res = inverse(robot, T)
    assert res.valid.any(axis=1).all()
    q = np.stack([res.q[p, np.flatnonzero(res.valid[p])[0]] for p in range(len(T))])
    session = {
        "format": "parcal.session/1",
        "kind": "self-calibration",
        "robot": robot.name,
        "units": {"length": "mm", "angle": "rad"},
        "joint_values": robot.nest_q(q),
    }
    return {
        "robot": _write(tmp_path / "robot.json", robot.to_dict()),
        "session": _write(tmp_path / "session.json", session),
        "poses": _write(
            tmp_path / "poses.json", {"format": "parcal.poses/1", "T_base_platform": T.tolist()}
        ),
        "dir": tmp_path,
    }


def _run(*args: str | Path) -> Any:
    return runner.invoke(app, [str(a) for a in args])


def _one_line_error(result: Any, *words: str) -> str:
    assert result.exit_code == 2, (result.exit_code, result.output)
    out = result.stderr if hasattr(result, "stderr") else result.output
    lines = [ln for ln in out.splitlines() if ln.strip()]
    # one line per problem of the document (several when it has several), each naming the
    # same file; the first is the whole reason of the first problem
    assert lines and lines[0].startswith("parcal: "), out
    where = lines[0].split(": ")[1]
    assert all(ln.startswith(f"parcal: {where}: ") for ln in lines), out
    assert "Traceback" not in out
    for w in words:
        assert w in lines[0], (w, lines[0])
    return str(lines[0])


# ---------------------------------------------------------------- validate
def test_robot_validate_ok(files: dict[str, Path]) -> None:
    r = _run("robot", "validate", files["robot"])
    assert r.exit_code == 0, r.output
    assert "valid parcal.robot/1 'thesis-6.1-rrrs'" in r.stdout
    assert "mobility 6 (eq. 3.1)" in r.stdout


def test_robot_validate_bad_twist(files: dict[str, Path]) -> None:
    doc = json.loads(files["robot"].read_text())
    doc["legs"][1]["dyads"][2]["twist"][5] = 1.03
    path = _write(files["dir"] / "bad.json", doc)
    _one_line_error(
        _run("robot", "validate", path), str(path), "legs[1].dyads[2].twist: |w| = 1.03"
    )


def test_robot_compile_assembly(files: dict[str, Path]) -> None:
    asm = _write(files["dir"] / "asm.json", section44_assembly())
    out = files["dir"] / "s44.json"
    r = _run("robot", "compile", asm, "--out", out)
    assert r.exit_code == 0, r.output
    assert json.loads(out.read_text()) == json.loads(json.dumps(section44_robot().to_dict()))
    assert _run("robot", "validate", asm).exit_code == 0  # validate also reads assemblies
    bad = copy.deepcopy(section44_assembly())
    bad["legs"][0]["parts"][1]["rotations"] = [["y", 30]]
    _one_line_error(
        _run("robot", "validate", _write(files["dir"] / "b.json", bad)),
        "legs[0].parts[1].rotations[0]",
        "multiples of 90",
    )
    _one_line_error(_run("robot", "compile", files["robot"], "--out", out), "format")


# ---------------------------------------------------------------------- fk
def test_fk_recovers_the_ik_poses(files: dict[str, Path]) -> None:
    out = files["dir"] / "fk.json"
    r = _run("fk", files["robot"], files["session"], "--out", out, "--start", "zero")
    assert r.exit_code == 0, r.output
    doc = json.loads(out.read_text())
    assert doc["format"] == "parcal.fk/1"
    assert doc["converged"] == [True] * 6
    robot = thesis_robot()
    sess = json.loads(files["session"].read_text())
    # From the q = 0 guess Newton may land in another assembly mode; every
    # solution must close the loops: its leg ends match the platform points.
    for p in range(6):
        T = np.array(doc["T_base_platform"][p])
        q = robot.flatten_q(doc["joint_values"][p])
        assert np.allclose(
            q[robot.actuated_mask], robot.flatten_q(sess["joint_values"][p])[robot.actuated_mask]
        )
        ends = robot.leg_end_positions(q)
        assert np.allclose(ends, se3.transform_points(T, robot.platform_points), atol=1e-7)


def test_fk_from_session_guess_returns_the_measured_pose(files: dict[str, Path]) -> None:
    out = files["dir"] / "fk.json"
    assert _run("fk", files["robot"], files["session"], "--out", out).exit_code == 0
    doc = json.loads(out.read_text())
    T_true = np.array(json.loads(files["poses"].read_text())["T_base_platform"])
    assert np.allclose(np.array(doc["T_base_platform"]), T_true, atol=1e-7)


def test_fk_bad_inputs(files: dict[str, Path]) -> None:
    d = files["dir"]
    out = d / "fk.json"
    _one_line_error(
        _run("fk", files["robot"], d / "missing.json", "--out", out), "missing.json", "cannot read"
    )
    (d / "broken.json").write_text('{"format": "parcal.session/1", ')
    _one_line_error(
        _run("fk", files["robot"], d / "broken.json", "--out", out), "broken.json", "not valid JSON"
    )
    sess = json.loads(files["session"].read_text())
    s = copy.deepcopy(sess)
    s["joint_values"][2][1] = s["joint_values"][2][1][:2]
    _one_line_error(
        _run("fk", files["robot"], _write(d / "s1.json", s), "--out", out),
        "s1.json",
        "joint_values[2][1]: has 2 joint values, leg 1 has 3",
    )
    s = copy.deepcopy(sess)
    s["joint_values"][0][0][0] = float("nan")
    _one_line_error(
        _run("fk", files["robot"], _write(d / "s2.json", s), "--out", out),
        "s2.json",
        "joint_values[0][0][0]: nan",
    )
    robot = json.loads(files["robot"].read_text())
    robot["legs"][0]["dyads"][1]["T0"][0][0] = 2.0  # not SE(3)
    _one_line_error(
        _run("fk", _write(d / "r.json", robot), files["session"], "--out", out),
        "r.json",
        "legs[0].dyads[1].T0: rotation is not orthonormal",
    )
    _one_line_error(
        _run("fk", files["robot"], files["session"], "--out", out, "--start", "x"), "--start"
    )
    assert not out.exists()


# ---------------------------------------------------------------------- ik
def test_ik_all_branches_close_the_loops(files: dict[str, Path]) -> None:
    out = files["dir"] / "ik.json"
    r = _run("ik", files["robot"], files["poses"], "--out", out)
    assert r.exit_code == 0, r.output
    doc = json.loads(out.read_text())
    assert doc["format"] == "parcal.ik/1"
    robot = thesis_robot()
    T = np.array(json.loads(files["poses"].read_text())["T_base_platform"])
    assert len(doc["solutions"]) == len(T)
    for p, sols in enumerate(doc["solutions"]):
        assert len(sols) >= 1
        target = se3.transform_points(T[p], robot.platform_points)
        for nested in sols:
            q = robot.flatten_q(nested)
            assert np.allclose(robot.leg_end_positions(q), target, atol=1e-7)


def test_ik_unreachable_pose_gives_empty_list(files: dict[str, Path]) -> None:
    T = _poses(2)
    T[1, 2, 3] = 5000.0  # far above the reach of every leg
    path = _write(
        files["dir"] / "p.json", {"format": "parcal.poses/1", "T_base_platform": T.tolist()}
    )
    out = files["dir"] / "ik.json"
    assert _run("ik", files["robot"], path, "--out", out).exit_code == 0
    sols = json.loads(out.read_text())["solutions"]
    assert len(sols[0]) >= 1 and sols[1] == []


def test_ik_bad_poses(files: dict[str, Path]) -> None:
    T = _poses(3)
    T[1, :3, :3] *= -1.0  # det -1
    path = _write(
        files["dir"] / "p.json", {"format": "parcal.poses/1", "T_base_platform": T.tolist()}
    )
    _one_line_error(
        _run("ik", files["robot"], path, "--out", files["dir"] / "ik.json"),
        "p.json",
        "T_base_platform[1]: rotation has det -1",
    )
    path = _write(files["dir"] / "q.json", {"format": "parcal.session/1"})
    _one_line_error(
        _run("ik", files["robot"], path, "--out", files["dir"] / "ik.json"), "q.json", "format"
    )


# --------------------------------------------------------------- workspace
def test_workspace_bad_options(files: dict[str, Path]) -> None:
    png = files["dir"] / "w.png"
    _one_line_error(
        _run("workspace", files["robot"], "--png", png, "--orientation", "1,2"), "--orientation"
    )
    _one_line_error(
        _run("workspace", files["robot"], "--png", png, "--orientation", "a,b,c"), "--orientation"
    )
    _one_line_error(_run("workspace", files["robot"], "--png", png, "--samples", "0"), "--samples")
    _one_line_error(_run("workspace", files["dir"] / "none.json", "--png", png), "none.json")


@pytest.mark.skipif(not HAS_WORKSPACE, reason="kinematics.workspace not written yet")
def test_workspace_png(files: dict[str, Path]) -> None:
    png = files["dir"] / "w.png"
    r = _run(
        "workspace", files["robot"], "--png", png, "--samples", "12", "--orientation", "0,0,0.1"
    )
    assert r.exit_code == 0, r.output
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "samples inside, volume" in r.stdout
    # the thesis's section 4.4 example robot has a non-empty workspace too
    s44 = _write(files["dir"] / "s44.json", section44_robot().to_dict())
    r = _run("workspace", s44, "--png", png, "--samples", "3000")
    assert r.exit_code == 0, r.output
    assert not r.stdout.split(":")[2].strip().startswith("0 of")


# -------------------------------------------------------------- subprocess
@pytest.mark.skipif(not PARCAL.exists(), reason="console script not installed")
def test_real_subprocess(files: dict[str, Path]) -> None:
    ok = subprocess.run(
        [str(PARCAL), "robot", "validate", str(files["robot"])],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert ok.returncode == 0, ok.stderr
    assert "mobility 6" in ok.stdout
    out = files["dir"] / "fk.json"
    fk = subprocess.run(
        [str(PARCAL), "fk", str(files["robot"]), str(files["session"]), "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert fk.returncode == 0, fk.stderr
    assert json.loads(out.read_text())["converged"] == [True] * 6
    doc = json.loads(files["robot"].read_text())
    doc["T_world_base"][3] = [0, 0, 0, 2]
    bad = _write(files["dir"] / "bad.json", doc)
    err = subprocess.run(
        [str(PARCAL), "robot", "validate", str(bad)], capture_output=True, text=True, timeout=60
    )
    assert err.returncode == 2
    assert err.stdout == ""
    lines = err.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err.stderr
    assert lines[0].startswith(f"parcal: {bad}: T_world_base[3]: last row")
