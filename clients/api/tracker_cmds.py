"""``parcal tracker import``: measured tool poses from a tracker export into a session.

``parcal tracker import TRACKER.csv --robot ROBOT.json --session SESSION.json
--format quat-wxyz --units mm -o SESSION_EE.json`` reads the tracker's CSV/TSV
export (the layouts of docs/tracker-import.md, parsed by
:mod:`calibration.tracker`), matches its rows to the session's poses (pose
index, time stamps with ``--pose-times``, or row order), registers the tracker
frame (``--registration identity|estimate|REG.json``) and writes an
``end-effector`` ``parcal.session/1`` with the measured ``T_world_tool`` on the
measured poses, ready for ``parcal calibrate --method end-effector`` (or
``integrated``). Poses without a measurement (dropouts) are left out and listed.

Bad input ends the command with one line, ``parcal: TRACKER.csv: line 5, column 3
(qx): not a number: 'abc'`` (exit code 2).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any

import typer

from clients.api.cli_util import (
    command_group,
    fail,
    load_robot_file,
    load_session_file,
    read_json,
    write_json,
)

_OPTION_OF = {
    "orientation": "--format",
    "units": "--units",
    "angles": "--angles",
    "euler": "--euler",
    "match": "--match",
    "index_base": "--index-base",
    "columns": "--column",
    "delimiter": "--delimiter",
    "decimal": "--decimal",
    "markers": "--markers",
    "max_marker_residual_mm": "--max-marker-residual",
    "pose_times": "--pose-times",
    "time_tolerance": "--time-tolerance",
}
_DELIMITERS = {"auto": None, "tab": "\t", "\\t": "\t", ";": ";", "semicolon": ";", ",": ","}
_DELIMITERS["comma"] = ","


def _read_text(path: Path) -> str:
    """A text file (UTF-8, a byte-order mark allowed); errors end the command."""
    try:
        return Path(path).read_bytes().decode("utf-8-sig")
    except OSError as exc:
        fail(f"{path}: cannot read: {exc.strerror or exc}")
    except UnicodeDecodeError as exc:
        fail(f"{path}: not UTF-8 text (byte {exc.start})")


def _columns(items: list[str]) -> dict[str, tuple[str, ...]]:
    out: dict[str, tuple[str, ...]] = {}
    for item in items:
        role, sep, names = item.partition("=")
        if not sep or not role.strip() or not names.strip():
            fail(f"--column: {item!r}: expected ROLE=NAME[,NAME...]")
        out[role.strip()] = tuple(n.strip() for n in names.split(","))
    return out


def _markers(text: str | None) -> Any:
    if text is None:
        return None
    try:
        m = json.loads(text)
    except json.JSONDecodeError:
        fail(f"--markers: {text!r}: expected JSON [[x,y,z],[x,y,z],[x,y,z]] (mm)")
    return m


def _format(opts: dict[str, Any]) -> Any:
    """The :class:`calibration.tracker.TrackerFormat` of the options; errors name the option."""
    import numpy as np

    from calibration.tracker import TrackerError, TrackerFormat

    delim = opts.pop("delimiter")
    if delim not in _DELIMITERS:
        fail(f"--delimiter: {delim!r}, must be auto, tab, ';' or ','")
    markers = _markers(opts.pop("markers"))
    try:
        return TrackerFormat(
            delimiter=_DELIMITERS[delim],
            markers=None if markers is None else np.asarray(markers, dtype=float),
            **opts,
        )
    except TrackerError as exc:
        fail(f"{_OPTION_OF.get(exc.field, exc.field)}: {exc.reason}")
    except (ValueError, TypeError) as exc:
        fail(f"--markers: {exc}")


def _registration(spec: str) -> Any:
    """``identity``, ``estimate`` or a file: parcal.registration/1, {"T_world_tracker": 4x4}
    or a bare 4x4 list."""
    import numpy as np

    if spec in ("identity", "none"):
        return None
    if spec == "estimate":
        return "estimate"
    doc = read_json(Path(spec))
    T = doc.get("T_world_tracker") if isinstance(doc, dict) else doc
    try:
        A = np.asarray(T, dtype=float)
    except (ValueError, TypeError):
        A = np.zeros(0)
    if A.shape != (4, 4):
        fail(f"{spec}: T_world_tracker: must be a 4x4 matrix")
    return A


_Tracker = Annotated[
    Path, typer.Argument(metavar="TRACKER.csv", help="The tracker's CSV/TSV export.")
]
_Robot = Annotated[Path, typer.Option("--robot", help="Nominal robot (ROBOT.json).")]
_Session = Annotated[Path, typer.Option("--session", help="The session whose poses were measured.")]
_Out = Annotated[Path, typer.Option("--out", "-o", help="End-effector session to write.")]
_Orient = Annotated[
    str, typer.Option("--format", help="quat-wxyz, quat-xyzw, euler, matrix or points.")
]
_Euler = Annotated[
    str | None, typer.Option("--euler", help="Euler sequence: XYZ intrinsic, xyz extrinsic.")
]
_Units = Annotated[str, typer.Option("--units", help="mm, m or in.")]
_Angles = Annotated[str, typer.Option("--angles", help="deg or rad (Euler).")]
_Match = Annotated[str, typer.Option("--match", help="index, time or order.")]
_Base = Annotated[int, typer.Option("--index-base", help="0 or 1.")]
_Column = Annotated[
    list[str] | None, typer.Option("--column", help="ROLE=NAME[,NAME...]: other column names.")
]
_Delim = Annotated[str, typer.Option("--delimiter", help="auto, tab, ';' or ','.")]
_Decimal = Annotated[str, typer.Option("--decimal", help="'.' or ','.")]
_Markers = Annotated[str | None, typer.Option("--markers", help="points: JSON 3x3, tool mm.")]
_Times = Annotated[
    Path | None, typer.Option("--pose-times", help="--match time: one time per pose.")
]
_Tol = Annotated[float, typer.Option("--time-tolerance", help="Seconds (--match time).")]
_Reg = Annotated[str, typer.Option("--registration", help="identity, estimate or REG.json.")]
_RegMethod = Annotated[str, typer.Option("--registration-method", help="poses or positions.")]
_RegOut = Annotated[
    Path | None, typer.Option("--registration-out", help="Write T_world_tracker here.")
]


def import_cmd(
    tracker_path: _Tracker,
    robot_path: _Robot,
    session_path: _Session,
    out: _Out,
    orientation: _Orient = "quat-wxyz",
    euler: _Euler = None,
    units: _Units = "mm",
    angles: _Angles = "deg",
    match: _Match = "index",
    index_base: _Base = 0,
    column: _Column = None,
    delimiter: _Delim = "auto",
    decimal: _Decimal = ".",
    markers: _Markers = None,
    pose_times: _Times = None,
    time_tolerance: _Tol = 0.05,
    registration: _Reg = "identity",
    registration_method: _RegMethod = "poses",
    registration_out: _RegOut = None,
) -> None:
    """Merge measured tool poses from a tracker export into a session (end-effector)."""
    from calibration.tracker import TrackerError, import_tool_poses

    fmt = _format(
        {
            "orientation": orientation,
            "euler": euler,
            "units": units,
            "angles": angles,
            "match": match,
            "index_base": index_base,
            "columns": _columns(list(column or [])),
            "delimiter": delimiter,
            "decimal": decimal,
            "markers": markers,
        }
    )
    if registration_method not in ("poses", "positions"):
        fail(f"--registration-method: {registration_method!r}, must be poses or positions")
    if match == "time" and pose_times is None:
        fail("--pose-times: required with --match time (one time stamp per session pose)")
    robot = load_robot_file(robot_path)
    session = load_session_file(session_path, robot)
    reg = _registration(registration)
    times, kind = _pose_times(pose_times)
    text = _read_text(tracker_path)
    try:
        res = import_tool_poses(
            text,
            fmt,
            session,
            robot,
            registration=reg,
            registration_method=registration_method,  # type: ignore[arg-type]
            pose_times=times,
            pose_time_kind=kind,
            time_tolerance=time_tolerance,
        )
    except TrackerError as exc:
        where = _OPTION_OF.get(exc.field) if exc.line is None else None
        fail(f"{where}: {exc.reason}" if where else f"{tracker_path}: {exc}")
    except ValueError as exc:
        fail(str(exc))
    _report(res, tracker_path, out, robot, registration_out)


def _pose_times(path: Path | None) -> tuple[Any, str]:
    """The pose times of ``--pose-times`` (None: none); errors name the file and line."""
    from calibration.tracker import TrackerError, parse_pose_times_text

    if path is None:
        return None, ""
    try:
        return parse_pose_times_text(_read_text(path))
    except TrackerError as exc:
        fail(f"{path}: {exc}")


def _report(res: Any, tracker_path: Path, out: Path, robot: Any, reg_out: Path | None) -> None:
    """Write the session (and the registration) and print what was done."""
    import sys

    write_json(out, res.session.to_dict(robot))
    if reg_out is not None:
        write_json(reg_out, res.registration.to_dict())
    for w in res.warnings:
        print(f"parcal: warning: {tracker_path}: {w}", file=sys.stderr)
    s = res.summary()
    reg = res.registration
    how = (
        f"estimated from {reg.n_poses} poses, RMS {reg.rms_mm:.3g} mm"
        if reg.source == "estimated"
        else "given"
    )
    missing = s["missing_poses"]
    gone = f", {len(missing)} without a measurement: {missing[:10]}" if missing else ""
    print(
        f"tracker: {s['n_measured']} of {res.match.pose.size + len(missing)} poses measured"
        f"{gone}; registration {how}; wrote {out}"
    )


def register(app: typer.Typer) -> None:
    """Add ``parcal tracker import`` to the ``parcal`` command."""
    group = command_group("tracker", "Measured tool poses from tracker, CMM or camera exports.")
    group.command("import")(import_cmd)
    app.add_typer(group, name="tracker")
