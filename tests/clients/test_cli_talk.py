"""The CLI talks like a person (issue 13, item 6), the offline and local parts: usage errors,
identifiability's model, calibrate's table, error messages, progress bars, ``serve`` on a
busy port, the admin token file. The remote summaries are in test_cli_remote_talk.py."""

from __future__ import annotations

import io
import json
import os
import re
import socket
import stat
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import typer
from typer.testing import CliRunner

from clients.api import cli_util, remote
from clients.api.cli import app

ROOT = Path(__file__).resolve().parents[2]
ROBOT = ROOT / "kinematics" / "data" / "thesis_robot.json"
PARCAL = Path(sys.executable).with_name("parcal")
runner = CliRunner()


def invoke(*args: str | Path, code: int = 0) -> Any:
    r = runner.invoke(app, [str(a) for a in args])
    assert r.exit_code == code, (args, r.exit_code, r.output)
    return r


@pytest.fixture(scope="module")
def sim(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Self-calibration (30 + 10 held-out poses), end-effector (20 + 8) and 2-pose sessions."""
    d = tmp_path_factory.mktemp("talk")
    invoke("simulate", ROBOT, "--out", d / "sc", "--poses", "30", "--validation-poses", "10")
    invoke("simulate", ROBOT, "--out", d / "ee", "--kind", "end-effector", "--poses", "20",
           "--validation-poses", "8")  # fmt: skip
    invoke("simulate", ROBOT, "--out", d / "two", "--poses", "2")
    return {
        "dir": d,
        "sc": d / "sc" / "session.json",
        "sc_val": d / "sc" / "validation.json",
        "ee": d / "ee" / "session.json",
        "ee_val": d / "ee" / "validation.json",
        "two": d / "two" / "session.json",
    }


# ------------------------------------------------------------- usage errors
def test_usage_error_names_the_command_once() -> None:
    proc = subprocess.run(
        [str(PARCAL), "identifiability", "a.json", "b.json", "--no-such"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    lines = proc.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith(
        "parcal: identifiability: No such option: --no-such"
    ), proc.stderr


# ----------------------------------------------------------- identifiability
def test_identifiability_default_follows_the_session(sim: dict[str, Path]) -> None:
    r = invoke("identifiability", ROBOT, sim["sc"])
    assert r.stdout.startswith("nonlinear: 41 of 72 parameters identifiable")
    assert "consistent with the gauge" in r.stdout and "POSES TOO POOR" not in r.stdout
    r = invoke("identifiability", ROBOT, sim["ee"])
    assert r.stdout.startswith("integrated: ")


def test_identifiability_takes_method(sim: dict[str, Path]) -> None:
    r = invoke("identifiability", ROBOT, sim["sc"], "--method", "nonlinear")
    assert r.stdout.startswith("nonlinear: 41 of 72")
    r = invoke("identifiability", ROBOT, sim["sc"], "--method", "integrated")
    assert "POSES TOO POOR" in r.stdout and "the integrated model needs measured tool" in r.stdout
    r = invoke("identifiability", ROBOT, sim["sc"], "--method", "linear-distance", code=2)
    assert "--method" in r.output and "nonlinear or integrated" in r.output


# ----------------------------------------------------------------- calibrate
def _cells(out: str, label: str, stat_: str) -> list[float]:
    """The numbers of the table row ``label`` / ``stat_`` (``mean`` or ``max``)."""
    lines = out.splitlines()
    i = next(k for k, ln in enumerate(lines) if ln.startswith(label))
    row = lines[i] if stat_ == "mean" else lines[i + 1]
    words = row[len(label) :].split() if stat_ == "mean" else row.split()
    assert words[0] == stat_, row
    return [float(w) for w in words[1:]]


def test_calibrate_prints_the_before_after_table_and_the_time(sim: dict[str, Path]) -> None:
    out = sim["dir"] / "result.json"
    r = invoke("calibrate", ROBOT, sim["ee"], "--method", "end-effector", "--validate",
               sim["ee_val"], "--out", out)  # fmt: skip
    assert "calibration (20 poses)" in r.stdout and "held-out (8 poses)" in r.stdout
    doc = json.loads(out.read_text())
    cal = doc["metrics"]["calibration"]["evaluation"]
    val = doc["metrics"]["validation"]["evaluation"]
    for key, label in (
        ("tool_position_deviation_mm", "tool position deviation (mm)"),
        ("leg_end_distance_error_mm", "leg-end distance error (mm)"),
    ):
        for st in ("mean", "max"):
            want = [ev[w][key][st] for ev in (cal, val) for w in ("before", "after")]
            got = _cells(r.stdout, label, st)
            assert got == pytest.approx(want, rel=1e-3), (label, st)
    # the calibration improved the held-out tool position: before > after in the table
    before, after = _cells(r.stdout, "tool position deviation (mm)", "mean")[2:]
    assert after < before
    m = re.search(r"end-effector: identification (\S+) s, (\S+) s in all .*; wrote ", r.stdout)
    assert m, r.stdout
    assert float(m.group(1)) == pytest.approx(doc["timings"]["identification_s"], rel=1e-2)
    assert float(m.group(2)) >= float(m.group(1))


def test_calibrate_without_validation_has_no_held_out_columns(sim: dict[str, Path]) -> None:
    r = invoke("calibrate", ROBOT, sim["sc"], "--method", "nonlinear", "--out",
               sim["dir"] / "r2.json")  # fmt: skip
    assert "calibration (30 poses)" in r.stdout and "held-out" not in r.stdout
    assert len(_cells(r.stdout, "leg-end distance error (mm)", "max")) == 2


# ------------------------------------------------------------------- errors
def test_a_sessions_fault_names_the_session_not_the_robot(sim: dict[str, Path]) -> None:
    r = invoke("calibrate", ROBOT, sim["two"], "--method", "nonlinear", "--out",
               sim["dir"] / "x.json", code=2)  # fmt: skip
    assert r.stderr.startswith(f"parcal: {sim['two']}: 2 poses give 6 distance equations")
    assert str(ROBOT) not in r.stderr


def test_json_error_has_one_at(tmp_path: Path) -> None:
    bad = tmp_path / "bad.json"
    bad.write_text('{"format": "parcal.robot/1",\n "name": "cell-3')
    r = invoke("robot", "validate", bad, code=2)
    assert r.stderr.strip() == (
        f"parcal: {bad}: not valid JSON: Unterminated string starting at line 2 column 10"
    )
    bad.write_text('{"format": "parcal.robot/1" "name": 1}')
    r = invoke("robot", "validate", bad, code=2)
    assert "Expecting ',' delimiter at line 1 column 29" in r.stderr and " at at " not in r.stderr


def test_every_problem_of_a_document_is_printed(tmp_path: Path) -> None:
    from kinematics.validation import ModelValidationError, validate_robot_document

    doc = json.loads(ROBOT.read_text())
    doc["units"] = {}
    doc["legs"][0]["dyads"][0]["twist"] = [0, 0, 0, 0, 0, 2]
    del doc["platform_points"]
    with pytest.raises(ModelValidationError) as caught:
        validate_robot_document(doc)
    reasons = [str(e) for e in caught.value.errors]
    assert len(reasons) >= 4
    path = tmp_path / "r.json"
    path.write_text(json.dumps(doc))
    r = invoke("robot", "validate", path, code=2)
    assert r.stderr.splitlines() == [f"parcal: {path}: {x}" for x in reasons]
    assert "more)" not in r.stderr


def test_problems_beyond_a_screenful_are_counted(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setattr("shutil.get_terminal_size", lambda fallback: os.terminal_size((80, 24)))
    with pytest.raises(typer.Exit) as ended:
        cli_util.fail_all("r.json", [f"legs[{i}]: bad" for i in range(100)])
    assert ended.value.exit_code == 2
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 20  # 24 rows - 4, the last one the count of the rest
    assert (
        lines[0] == "parcal: r.json: legs[0]: bad" and lines[18] == "parcal: r.json: legs[18]: bad"
    )
    assert lines[-1] == "parcal: r.json: ... and 81 more"


def test_csv_upload_without_kind_names_the_flag_before_sending(tmp_path: Path) -> None:
    csv = tmp_path / "s.csv"
    csv.write_text("q1_1,q1_2\n1,2\n")
    closed = ["--url", "http://127.0.0.1:9", "--token", "x"]  # nothing listens: never sent
    r = invoke("sessions", "upload", "1", csv, *closed, code=2)
    assert r.stderr.startswith("parcal: --kind: required for a CSV file")
    assert "query.kind" not in r.stderr and "cannot connect" not in r.stderr
    r = invoke("sessions", "upload", "1", csv, "--kind", "selfcal", *closed, code=2)
    assert r.stderr.startswith("parcal: --kind: 'selfcal' must be one of self-calibration")


def test_a_servers_query_field_is_named_as_the_flag() -> None:
    said = remote._flags("422 Invalid input: query.measured_at: not an ISO 8601 time")
    assert said == "422 Invalid input: --measured-at: not an ISO 8601 time"


# ------------------------------------------------------------ progress bars
def _job(status: str, iteration: int | None, metric: str = "", **kw: Any) -> Any:
    from clients.api.models import Job

    progress = {"iteration": iteration, "metric": metric or None, "value": 0.0123}
    return Job.model_validate(
        {"id": 7, "configuration_id": 1, "method": "nonlinear", "status": status,
         "progress": progress, **kw}
    )  # fmt: skip


class _FakeClient:
    def __init__(self, updates: list[Any]) -> None:
        self.updates = updates

    def wait_job(
        self, job_id: int, poll: float, timeout: Any, on_update: Callable[..., Any]
    ) -> Any:
        for j in self.updates:
            on_update(j)
        return self.updates[-1]


def _console(width: int = 80) -> Any:
    from rich.console import Console

    return Console(file=io.StringIO(), width=width, force_terminal=False, color_system=None)


def test_job_bar_has_a_total_and_keeps_the_time_on_the_line() -> None:
    long = "mean_leg_end_distance_error_mm_over_every_pair_of_legs_and_every_pose"
    console = _console(80)
    bar = remote.job_progress_bar(console)
    metric = remote.fit_metric(long, 0.0123, 7, console.width)
    task = bar.add_task("job", total=50, job=7, status="running", metric=metric)
    bar.update(task, completed=12)
    console.print(bar.get_renderable())
    lines = [ln for ln in console.file.getvalue().splitlines() if ln.strip()]
    assert len(lines) == 1, lines
    assert len(lines[0]) <= 80
    assert re.search(r"12/50 +0:00:0\d ", lines[0]), lines[0]
    assert lines[0].rstrip().endswith("… 0.0123")  # the metric's name is cut, not its value


def test_follow_job_counts_to_the_methods_limit() -> None:
    console = _console(100)
    updates = [_job("running", 3, "m"), _job("failed", 12, "m")]
    final = remote.follow_job(_FakeClient(updates), updates[0], console=console)  # type: ignore[arg-type]
    assert final.status == "failed"
    assert "12/50" in console.file.getvalue()  # nonlinear: max_iterations 50 by default
    console = _console(100)
    opts = {"options": {"max_iterations": 20}}
    updates = [_job("running", 3, "m", **opts), _job("succeeded", 9, "m", **opts)]
    remote.follow_job(_FakeClient(updates), updates[0], console=console)  # type: ignore[arg-type]
    assert "9/9" in console.file.getvalue()  # converged before its limit: the bar is full


def test_iteration_limits_are_the_methods_defaults() -> None:
    from calibration import end_effector, integrated, linear, nonlinear

    assert {
        "nonlinear": nonlinear._DEFAULTS["max_iterations"],
        "linear-distance": linear._DEFAULTS["max_iterations"],
        "linear-residue": linear._DEFAULTS["max_iterations"],
        "end-effector": end_effector._DEFAULTS["max_iterations"],
        "integrated": integrated._DEFAULTS["max_iterations"],
    } == remote.ITERATION_LIMITS


def test_plan_shows_every_stage_with_its_total(tmp_path: Path) -> None:
    r = invoke("plan", ROBOT, "--poses", "8", "--candidates", "30", "--out", tmp_path / "p.json")
    assert r.stdout.startswith("plan: 8 of ")
    rows = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert rows[0].startswith("candidates")
    counts = [re.search(r"(\d+)/(\d+)", ln) for ln in rows]
    assert all(counts) and len(rows) >= 3, rows
    assert all(m.group(1) == m.group(2) for m in counts if m), rows  # every stage finished


# --------------------------------------------------------------- parcal serve
def test_serve_on_a_busy_port_says_so_first_in_one_line(tmp_path: Path) -> None:
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen(1)
        port = busy.getsockname()[1]
        env = {k: v for k, v in os.environ.items() if not k.startswith("PARCAL_")}
        proc = subprocess.run(
            [str(PARCAL), "serve", "--port", str(port), "--data-dir", str(tmp_path / "d")],
            capture_output=True,
            text=True,
            timeout=120,
            env=env,
        )
    assert proc.returncode == 3
    assert proc.stdout == ""  # no "API on http://..." before the failure
    assert proc.stderr.splitlines() == [
        f"parcal: --port {port}: cannot listen on 127.0.0.1:{port}: already in use "
        "(another parcal serve? choose another with --port)"
    ]
    assert not (tmp_path / "d").exists()  # refused before a database or a token was made


# --------------------------------------------------------------- admin token
def test_parcal_data_is_ignored_by_git() -> None:
    for path in ("parcal-data/admin-token", "parcal-data/parcal.db"):
        r = subprocess.run(["git", "check-ignore", "-q", path], cwd=ROOT, timeout=30)
        assert r.returncode == 0, f"{path} is not ignored by .gitignore"


def test_admin_token_file_is_mode_0600_whatever_the_umask(tmp_path: Path) -> None:
    from clients.api.server_cmds import _first_start_token
    from service.settings import Settings

    old = os.umask(0)
    try:
        settings = _first_start_token(Settings(data_dir=tmp_path / "data", bootstrap_token=None))
    finally:
        os.umask(old)
    path = tmp_path / "data" / "admin-token"
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert stat.S_IMODE(path.parent.stat().st_mode) == 0o700
    assert path.read_text().strip() == settings.bootstrap_token
    path.chmod(0o644)  # loosened by hand: the next start makes it private again
    again = _first_start_token(Settings(data_dir=tmp_path / "data", bootstrap_token=None))
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert again.bootstrap_token == settings.bootstrap_token


# ----------------------------------------------------------------- summaries
def test_summaries_say_what_happened() -> None:
    from clients.api import models as m
    from clients.api import remote_say as say

    cfg = {"id": 4, "robot_id": 3, "label": "first", "n_legs": 3, "n_joints": 9,
           "content_hash": "ab" * 32}  # fmt: skip
    robot = m.Robot.model_validate({"id": 3, "name": "cell-3", "configuration": cfg})
    assert say.robot_created(robot) == (
        "created robot 3 'cell-3' with configuration 4 'first' (3 legs, 9 joints)"
    )
    d = m.Deployment.model_validate(
        {"id": 5, "version_id": 2, "controller": "hub:///pc.sock", "status": "deployed",
         "version_label": "v2", "active_hash": "1" * 64, "previous_hash": "0" * 64}
    )  # fmt: skip
    assert say.deployment(d) == (
        "deployment 5: v2 deployed to hub:///pc.sock; controller's active model "
        "111111111111 (was 000000000000)"
    )
    d = d.model_copy(update={"status": "rejected", "nack_reason": "hash mismatch"})
    assert say.deployment(d) == "deployment 5: v2 to hub:///pc.sock: rejected: hash mismatch"
    d = d.model_copy(update={"status": "pending", "nack_reason": None})
    assert say.deployment(d) == (
        "deployment 5: v2 to hub:///pc.sock: pending; follow it with: parcal deploy show 5"
    )
    t = m.TokenCreated.model_validate({"id": 2, "name": "ci", "role": "viewer", "token": "pcl_s"})
    assert "pcl_s" in say.token_created(t) and "only this once" in say.token_created(t)
    health = {"status": "ok", "checks": {"database": {"status": "ok", "dialect": "sqlite",
              "latency_ms": 1.5}, "broker": {"status": "not configured"}}}  # fmt: skip
    assert say.health(health) == "ready: database ok (sqlite, 1.5 ms), broker not configured"
    assert say.health({"status": "degraded", "checks": {"database": {"status": "error",
           "error": "locked"}}}) == "not ready (degraded): database error (locked)"  # fmt: skip
