"""A tracker file in each documented convention round-trips to the same calibration.

The same simulated measurements (thesis true robot, laser-tracker noise with
dropouts) are written in the tracker's own frame K in every convention of
docs/tracker-import.md -- quaternions wxyz / xyzw, Euler angles intrinsic,
extrinsic and proper, deg and rad, rotation matrices, point triples with and
without markers; mm, m, in; CSV, TSV, ``;`` with decimal commas; matched by pose
index (0- and 1-based), by row order and by time stamp (seconds and ISO 8601) --
imported, and calibrated with the end-effector method: every result equals the
result on the original session to 1e-9 (given registration), and with an
estimated registration every convention gives the same result to 1e-9.

The writer here is this test's own (scipy's Rotation for the conventions), not
the importer's code; the conventions themselves are pinned by known values in
test_tracker_formats.py.
"""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calibration.api import calibrate
from calibration.session import Session
from calibration.simulation import (
    NoiseModel,
    make_true_robot,
    simulate_session,
    thesis_true_errors,
)
from calibration.tracker import PRESETS, TrackerFormat, import_tool_poses
from kinematics import se3
from kinematics.examples import thesis_robot
from kinematics.robot import Robot

#: T_{B0,K}: where the tracker stands (2.5 m away, turned), mm / rad
T_WORLD_TRACKER = se3.exp(np.array([2300.0, -600.0, 150.0, 0.2, -0.1, 2.6]))
#: Start of the pose clock (s) and the time between two poses.
T0_S, DT_S = 1_800_000_000.0, 3.0
MARKERS = np.array([[40.0, 0.0, 10.0], [-20.0, 35.0, 10.0], [-20.0, -35.0, 12.0]])
SCALE = {"mm": 1.0, "m": 1000.0, "in": 25.4}


@dataclass(frozen=True)
class Convention:
    """One way to write the file: the format, the delimiter, how rows are keyed and how
    a dropout appears."""

    name: str
    fmt: TrackerFormat
    key: str = "index"  # index, order, seconds, iso
    dropout: str = "omit"  # omit the row, or an empty row
    extra: dict[str, str] = field(default_factory=dict)  # extra columns (ignored)
    stream: bool = False  # rows between the poses (time matching)


CONVENTIONS = [
    Convention("quat-wxyz mm csv", TrackerFormat(orientation="quat-wxyz")),
    Convention(
        "quat-xyzw m tsv 1-based, own names",
        TrackerFormat(
            orientation="quat-xyzw",
            units="m",
            index_base=1,
            columns={
                "index": ("Point",),
                "position": ("X [m]", "Y [m]", "Z [m]"),
                "quaternion": ("Q1", "Q2", "Q3", "Q0"),
            },
            delimiter="\t",
        ),
        extra={"RMS": "0.004"},
        dropout="empty",
    ),
    Convention(
        "euler ZYX intrinsic deg", TrackerFormat(orientation="euler", euler="ZYX", angles="deg")
    ),
    Convention(
        "euler xyz extrinsic rad in",
        TrackerFormat(orientation="euler", euler="xyz", angles="rad", units="in"),
    ),
    Convention(
        "euler XYZ intrinsic deg semicolon decimal comma",
        TrackerFormat(orientation="euler", euler="XYZ", delimiter=";", decimal=","),
        dropout="empty",
    ),
    Convention(
        "euler ZXZ proper deg, row order",
        TrackerFormat(orientation="euler", euler="ZXZ", match="order"),
        key="order",
        dropout="empty",
    ),
    Convention(
        "matrix mm, time in seconds, streaming",
        TrackerFormat(orientation="matrix", match="time"),
        key="seconds",
        stream=True,
    ),
    Convention(
        "points mm, ISO 8601 times",
        TrackerFormat(orientation="points", match="time"),
        key="iso",
    ),
    Convention(
        "points with markers m",
        TrackerFormat(orientation="points", units="m", markers=MARKERS),
        extra={"status": "OK"},
    ),
]


# ------------------------------------------------------------------ writing
def _orientation_cells(T: Any, fmt: TrackerFormat) -> list[float]:
    """The measurement cells of one pose T_{K,E} (4, 4) in mm, in ``fmt``'s units."""
    R, t = Rotation.from_matrix(T[:3, :3]), T[:3, 3]
    s = SCALE[fmt.units]
    if fmt.orientation == "points":
        if fmt.markers is not None:
            pts = T[:3, :3] @ np.asarray(fmt.markers).T + t[:, None]
            return [float(v) for v in (pts.T / s).ravel()]
        p2, p3 = t + 50.0 * T[:3, 0], t + 30.0 * T[:3, 0] + 70.0 * T[:3, 1]
        return [float(v) for v in np.concatenate([t, p2, p3]) / s]
    if fmt.orientation == "quat-wxyz":
        rot = list(R.as_quat(scalar_first=True))
    elif fmt.orientation == "quat-xyzw":
        rot = list(R.as_quat())
    elif fmt.orientation == "euler":
        assert fmt.euler is not None
        rot = list(R.as_euler(fmt.euler, degrees=fmt.angles == "deg"))
    else:
        rot = list(T[:3, :3].ravel())
    return [float(v) for v in [*(t / s), *rot]]


def _time_text(t: float, key: str) -> str:
    if key == "iso":
        return dt.datetime.fromtimestamp(t, dt.UTC).isoformat().replace("+00:00", "Z")
    return repr(t)


def write_tracker(T_tracker_tool: Any, measured: Any, conv: Convention) -> str:
    """The tracker file of poses ``T_tracker_tool`` (P, 4, 4) where ``measured`` (P,) bool."""
    fmt = conv.fmt
    cols = fmt.column_names()
    names = [*cols.get("key", ()), *cols.get("position", ()), *cols["orientation"]]
    names += list(conv.extra)
    delim = fmt.delimiter or ","
    lines = ["# exported by a test", delim.join(names)]
    n_meas = len(names) - len(cols.get("key", ())) - len(conv.extra)

    def num(v: float) -> str:
        return repr(v).replace(".", ",") if fmt.decimal == "," else repr(v)

    def key_cell(k: int, dt_s: float = 0.0) -> list[str]:
        if conv.key == "index":
            return [str(k + fmt.index_base)]
        if conv.key == "order":
            return []
        return [_time_text(T0_S + DT_S * k + dt_s, conv.key)]

    for k, T in enumerate(T_tracker_tool):
        if conv.stream:  # a sample half-way to the pose: near no pose
            lines.append(
                delim.join(
                    key_cell(k, -DT_S / 2)
                    + [num(v) for v in _orientation_cells(T, fmt)]
                    + list(conv.extra.values())
                )
            )
        if measured[k]:
            cells = [num(v) for v in _orientation_cells(T, fmt)]
        elif conv.dropout == "empty":
            cells = [""] * n_meas
        else:
            continue
        jitter = 0.004 * ((k % 3) - 1)  # the tracker's clock is a few ms off the robot's
        lines.append(delim.join(key_cell(k, jitter) + cells + list(conv.extra.values())))
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------ the data
@dataclass(frozen=True, eq=False)
class Measured:
    robot: Robot
    session: Session  # joint readings (and known platform poses) of every pose
    T_tracker_tool: Any  # (P, 4, 4), NaN where the tracker lost the pose
    measured: Any  # (P,) bool
    reference: Session  # the end-effector session on the measured poses, in B0


@pytest.fixture(scope="module")
def data() -> Measured:
    return measured_data()


def measured_data() -> Measured:
    """24 simulated poses with laser-tracker noise, three of them lost, in frame K."""
    robot = thesis_robot()
    true = make_true_robot(robot, thesis_true_errors())
    tracker = PRESETS["laser-tracker"]
    noise = NoiseModel(tracker=replace(tracker, dropout=0.0))
    sess = simulate_session(
        true, 24, 11, kind="end-effector", noise=noise, known_platform_poses=True
    )
    # dropouts chosen here so that every convention sees the same ones
    measured = np.ones(sess.n_poses, dtype=bool)
    measured[[3, 10, 17]] = False
    assert sess.T_world_tool is not None
    T_k = se3.inv(T_WORLD_TRACKER) @ sess.T_world_tool
    bare = Session("self-calibration", sess.q, T_base_platform=sess.T_base_platform)
    return Measured(robot, bare, T_k, measured, sess.subset(measured))


def _calibrated(robot: Robot, session: Session) -> Any:
    res = calibrate(robot, [session], method="end-effector")
    return np.concatenate([res.robot.T_world_base.ravel(), res.robot.T_platform_tool.ravel()])


def _pose_times(n: int) -> Any:
    return T0_S + DT_S * np.arange(n)


def _import(data: Measured, conv: Convention, registration: Any) -> Any:
    text = write_tracker(data.T_tracker_tool, data.measured, conv)
    iso = conv.key == "iso"
    return import_tool_poses(
        text,
        conv.fmt,
        data.session,
        data.robot,
        registration=registration,
        pose_times=_pose_times(data.session.n_poses) if conv.fmt.match == "time" else None,
        pose_time_kind="iso" if iso else ("seconds" if conv.fmt.match == "time" else ""),
        time_tolerance=0.05,
    )


@pytest.mark.parametrize("conv", CONVENTIONS, ids=[c.name for c in CONVENTIONS])
def test_each_convention_gives_the_same_calibration(data: Measured, conv: Convention) -> None:
    res = _import(data, conv, T_WORLD_TRACKER)
    np.testing.assert_array_equal(res.match.missing, np.flatnonzero(~data.measured))
    assert res.session.kind == "end-effector"
    assert res.session.n_poses == int(data.measured.sum())
    assert data.reference.T_world_tool is not None
    np.testing.assert_allclose(
        res.session.T_world_tool, data.reference.T_world_tool, rtol=0, atol=1e-9
    )
    want = _calibrated(data.robot, data.reference)
    got = _calibrated(data.robot, res.session)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)
    if conv.stream:
        assert res.match.unused_lines.size == data.session.n_poses


def test_an_estimated_registration_is_the_same_in_every_convention(data: Measured) -> None:
    results = [_import(data, c, "estimate") for c in CONVENTIONS]
    regs = np.array([r.registration.T_world_tracker for r in results])
    assert np.abs(regs - regs[0]).max() <= 1e-9
    cals = np.array([_calibrated(data.robot, r.session) for r in results])
    assert np.abs(cals - cals[0]).max() <= 1e-9
    # the estimate lands near the true tracker placement (the nominal model's errors
    # of Tables 6.1-6.2 are a few mm and ~0.03 rad) and warns about nothing
    reg = results[0].registration
    err = se3.log(T_WORLD_TRACKER @ se3.inv(reg.T_world_tracker))
    assert np.linalg.norm(err[3:]) < 0.1 and reg.rms_mm < 30.0
    assert reg.warnings == [] and 0.8 < reg.scale < 1.25
    # the calibrated model predicts the measured tool poses as well as the reference
    ref = calibrate(data.robot, [data.reference], method="end-effector")
    est = calibrate(data.robot, [results[0].session], method="end-effector")
    m_ref = ref.metrics["calibration"]["after"]["position_deviation_mm"]
    m_est = est.metrics["calibration"]["after"]["position_deviation_mm"]
    assert m_est == pytest.approx(m_ref, rel=0.05)
