"""Tracker files: the conventions pinned by known values, and bad files named by line/column."""

from __future__ import annotations

import math

import numpy as np
import pytest

from calibration.session import Session
from calibration.tracker import (
    TrackerError,
    TrackerFormat,
    estimate_registration,
    import_tool_poses,
    match_poses,
    parse_pose_times,
    parse_pose_times_text,
    parse_tracker,
)
from kinematics import se3

S = math.sqrt(0.5)


def _Rz90() -> np.ndarray:
    return np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


def _Rx(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _Ry(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _one(text: str, **fmt: object) -> np.ndarray:
    d = parse_tracker(text, TrackerFormat(**fmt))  # type: ignore[arg-type]
    assert d.T_tracker_tool.shape == (1, 4, 4)
    T: np.ndarray = d.T_tracker_tool[0]
    return T


# ---------------------------------------------------------------- known values
def test_quaternion_orders() -> None:
    wxyz = _one(f"pose,x,y,z,qw,qx,qy,qz\n0,1,2,3,{S},0,0,{S}\n")
    xyzw = _one(f"pose,x,y,z,qx,qy,qz,qw\n0,1,2,3,0,0,{S},{S}\n", orientation="quat-xyzw")
    for T in (wxyz, xyzw):
        np.testing.assert_allclose(T[:3, :3], _Rz90(), atol=1e-15)
        np.testing.assert_array_equal(T[:3, 3], [1.0, 2.0, 3.0])
    # the same four numbers read in the other order are another rotation
    other = _one(f"pose,x,y,z,qx,qy,qz,qw\n0,1,2,3,{S},0,0,{S}\n", orientation="quat-xyzw")
    np.testing.assert_allclose(other[:3, :3], _Rx(math.pi / 2), atol=1e-15)


def test_euler_intrinsic_and_extrinsic() -> None:
    a, b = math.radians(30.0), math.radians(45.0)
    # intrinsic XYZ: about x, then about the new y: R = Rx(a) Ry(b)
    T = _one("pose,x,y,z,a1,a2,a3\n0,0,0,0,30,45,0\n", orientation="euler", euler="XYZ")
    np.testing.assert_allclose(T[:3, :3], _Rx(a) @ _Ry(b), atol=1e-15)
    # extrinsic xyz: about the fixed x, then the fixed y: R = Ry(b) Rx(a)
    T = _one("pose,x,y,z,a1,a2,a3\n0,0,0,0,30,45,0\n", orientation="euler", euler="xyz")
    np.testing.assert_allclose(T[:3, :3], _Ry(b) @ _Rx(a), atol=1e-15)
    # ZYX in radians: the first angle is about z
    T = _one(
        f"pose,x,y,z,a1,a2,a3\n0,0,0,0,{math.pi / 2},0,0\n",
        orientation="euler",
        euler="ZYX",
        angles="rad",
    )
    np.testing.assert_allclose(T[:3, :3], _Rz90(), atol=1e-15)


def test_matrix_row_major_and_projection() -> None:
    R = _Rz90().ravel()
    cells = ",".join(f"{v:.6f}" for v in R)
    names = ",".join(f"r{r}{c}" for r in (1, 2, 3) for c in (1, 2, 3))
    T = _one(f"pose,x,y,z,{names}\n0,0,0,0,{cells}\n", orientation="matrix")
    np.testing.assert_allclose(T[:3, :3], _Rz90(), atol=1e-15)
    # six decimals of a rotation about z by 0.3 rad: accepted and made orthonormal
    c, s = math.cos(0.3), math.sin(0.3)
    cells = ",".join(f"{v:.6f}" for v in (c, -s, 0, s, c, 0, 0, 0, 1))
    T = _one(f"pose,x,y,z,{names}\n0,0,0,0,{cells}\n", orientation="matrix")
    assert np.abs(T[:3, :3].T @ T[:3, :3] - np.eye(3)).max() < 1e-15
    assert abs(math.atan2(T[1, 0], T[0, 0]) - 0.3) < 1e-6


def test_point_triples() -> None:
    names = ",".join(f"p{k}{a}" for k in (1, 2, 3) for a in "xyz")
    # p1 the origin, p2 on +x, p3 in the xy-plane on the +y side (eq. 4.25)
    T = _one(f"pose,{names}\n0,1,1,1,1,3,1,0,1,1\n", orientation="points")
    np.testing.assert_allclose(T[:3, :3], _Rz90(), atol=1e-15)
    np.testing.assert_array_equal(T[:3, 3], [1.0, 1.0, 1.0])
    # with markers: the rigid fit of their tool-frame coordinates
    markers = np.array([[10.0, 0.0, 0.0], [0.0, 10.0, 0.0], [0.0, 0.0, 10.0]])
    T = _one(
        f"pose,{names}\n0,5,10,0,-5,0,0,5,0,10\n",
        orientation="points",
        markers=markers,
    )
    np.testing.assert_allclose(T[:3, :3], _Rz90(), atol=1e-12)
    np.testing.assert_allclose(T[:3, 3], [5.0, 0.0, 0.0], atol=1e-12)


@pytest.mark.parametrize(("units", "factor"), [("mm", 1.0), ("m", 1000.0), ("in", 25.4)])
def test_length_units(units: str, factor: float) -> None:
    T = _one("pose,x,y,z,qw,qx,qy,qz\n0,1.5,-2,0.25,1,0,0,0\n", units=units)
    np.testing.assert_allclose(T[:3, 3], np.array([1.5, -2.0, 0.25]) * factor, rtol=1e-15)


def test_layout_tsv_semicolons_comments_extra_columns_and_case() -> None:
    text = (
        "# Leica export\n\nPOSE\tX\tY\tZ\tQW\tQX\tQY\tQZ\tRMS\n"
        "# a comment\n0\t1.5\t2\t3\t1\t0\t0\t0\t0.01\n"
    )
    T = _one(text)
    np.testing.assert_array_equal(T[:3, 3], [1.5, 2.0, 3.0])
    T = _one("pose;x;y;z;qw;qx;qy;qz\n0;1,5;2;3;1;0;0;0\n", decimal=",")
    np.testing.assert_array_equal(T[:3, 3], [1.5, 2.0, 3.0])
    T = _one('\ufeff"pose","x","y","z","qw","qx","qy","qz"\r\n"0","4","5","6","1","0","0","0"\r\n')
    np.testing.assert_array_equal(T[:3, 3], [4.0, 5.0, 6.0])


def test_dropouts_and_index_matching() -> None:
    text = "pose,x,y,z,qw,qx,qy,qz\n1,1,0,0,1,0,0,0\n3,,,,,,,\n0,2,0,0,1,0,0,0\nNaN\n"
    d = parse_tracker(text.replace("NaN\n", "4,nan,nan,nan,nan,nan,nan,nan\n"))
    assert d.key.tolist() == [1.0, 0.0] and d.dropout_keys.tolist() == [3.0, 4.0]
    assert d.dropout_lines.tolist() == [3, 5]
    m = match_poses(d, 6, "index")
    assert m.pose.tolist() == [0, 1] and m.missing.tolist() == [2, 3, 4, 5]
    assert m.lines.tolist() == [4, 2]  # sorted by pose
    np.testing.assert_array_equal(m.T_tracker_tool[:, 0, 3], [2.0, 1.0])


def test_time_matching() -> None:
    text = (
        "time,x,y,z,qw,qx,qy,qz\n"
        "9.5,0,0,0,1,0,0,0\n"  # between poses: unused
        "10.03,1,0,0,1,0,0,0\n"
        "9.98,7,0,0,1,0,0,0\n"  # nearer to pose 0 than 10.03: chosen
        "12.03,2,0,0,1,0,0,0\n"
    )
    d = parse_tracker(text, TrackerFormat(match="time"))
    m = match_poses(d, 3, "time", pose_times=np.array([10.0, 12.0, 14.0]), time_tolerance=0.05)
    assert m.pose.tolist() == [0, 1] and m.missing.tolist() == [2]
    np.testing.assert_array_equal(m.T_tracker_tool[:, 0, 3], [7.0, 2.0])
    assert m.unused_lines.tolist() == [2, 3]
    # ISO 8601 on both sides
    iso = "time,x,y,z,qw,qx,qy,qz\n2026-12-01T09:30:00.010Z,1,0,0,1,0,0,0\n"
    d = parse_tracker(iso, TrackerFormat(match="time"))
    times, kind = parse_pose_times(["2026-12-01T09:30:00Z", "2026-12-01T09:30:05+00:00"])
    m = match_poses(d, 2, "time", pose_times=times, pose_time_kind=kind)
    assert kind == "iso" and m.pose.tolist() == [0]
    times2, kind2 = parse_pose_times_text(
        "# pose times\n2026-12-01T09:30:00Z\n\n2026-12-01T09:30:05Z\n"
    )
    np.testing.assert_array_equal(times2, times)
    assert kind2 == "iso"


# ---------------------------------------------------------------- bad files
HEAD = "pose,x,y,z,qw,qx,qy,qz\n"
OK = "0,1,2,3,1,0,0,0\n"
MAT = "pose,x,y,z," + ",".join(f"r{r}{c}" for r in (1, 2, 3) for c in (1, 2, 3)) + "\n"
PTS = "pose," + ",".join(f"p{k}{a}" for k in (1, 2, 3) for a in "xyz") + "\n"

BAD_FILES = [
    # (text, format options, line, column, field, words in the reason)
    (HEAD + OK + "1,1,abc,3,1,0,0,0\n", {}, 3, 3, "y", "not a number"),
    (HEAD + "0,1,2,3,1,0,0\n", {}, 2, 8, "qz", "7 cells, the header has 8"),
    (HEAD + "0,1,2,3,1,0,0,0,9\n", {}, 2, 9, "", "9 cells"),
    ("pose,x,y,qw,qx,qy,qz\n" + OK, {}, 1, None, "header", "missing column(s) z"),
    ("pose,x,y,z,X,qw,qx,qy,qz\n", {}, 1, 5, "X", "duplicate column name"),
    (HEAD + "0,1,2,3,0.5,0,0,0\n", {}, 2, 5, "qw,qx,qy,qz", "quaternion norm 0.5"),
    (HEAD + "0,1,2,,1,0,0,0\n", {}, 2, 4, "z", "empty cell in a measured row"),
    (HEAD + "0,1,2,inf,1,0,0,0\n", {}, 2, 4, "z", "must be finite"),
    (HEAD + "1.5,1,2,3,1,0,0,0\n", {}, 2, 1, "pose", "must be an integer >= 0"),
    (HEAD + "0,1,2,3,1,0,0,0\n", {"index_base": 1}, 2, 1, "pose", "integer >= 1"),
    (MAT + "0,0,0,0,1,0,0,0,1,0,0,0,-1\n", {"orientation": "matrix"}, 2, 5, "r11..r33", "det -1"),
    (
        MAT + "0,0,0,0,1,0.1,0,0,1,0,0,0,1\n",
        {"orientation": "matrix"},
        2,
        5,
        "r11..r33",
        "orthonormal",
    ),
    (PTS + "0,0,0,0,1,0,0,2,0,0\n", {"orientation": "points"}, 2, 2, "p1x..p3z", "one line"),
    (PTS + "0,0,0,0,0,0,0,2,0,0\n", {"orientation": "points"}, 2, 2, "p1x..p3z", "coincide"),
    (
        PTS + "0,0,0,0,30,0,0,0,30,0\n",
        {"orientation": "points", "markers": np.eye(3) * 10.0},
        2,
        2,
        "p1x..p3z",
        "do not fit the markers",
    ),
    (
        "time,x,y,z,qw,qx,qy,qz\n1.0,0,0,0,1,0,0,0\n2026-01-01T00:00:00Z,0,0,0,1,0,0,0\n",
        {"match": "time"},
        3,
        1,
        "time",
        "earlier rows have seconds times",
    ),
    ("time,x,y,z,qw,qx,qy,qz\nnoon,0,0,0,1,0,0,0\n", {"match": "time"}, 2, 1, "time", "ISO 8601"),
    ("", {}, 1, None, "", "header row"),
    (HEAD, {}, 2, None, "", "no data rows"),
    (
        "pose,x,y,z,qw,qx,qy,qz\n0,1,2,3,1,0,0,0\n",
        {"decimal": ","},
        1,
        None,
        "decimal",
        "delimiter",
    ),
]


@pytest.mark.parametrize(
    ("text", "opts", "line", "column", "fld", "words"),
    BAD_FILES,
    ids=[f"{k}-{b[5][:24]}" for k, b in enumerate(BAD_FILES)],
)
def test_bad_files_name_line_and_column(
    text: str, opts: dict[str, object], line: int, column: int | None, fld: str, words: str
) -> None:
    with pytest.raises(TrackerError) as info:
        parse_tracker(text, TrackerFormat(**opts))  # type: ignore[arg-type]
    e = info.value
    assert (e.line, e.column, e.field) == (line, column, fld), str(e)
    assert words in e.reason, str(e)
    assert str(e).startswith(f"line {line}")


def test_bad_pose_keys_against_the_session() -> None:
    d = parse_tracker(HEAD + OK + "5,1,2,3,1,0,0,0\n")
    with pytest.raises(TrackerError, match=r"^line 3, column 1 \(pose\): pose 5 does not exist"):
        match_poses(d, 4, "index")
    d = parse_tracker(HEAD + OK + "2,,,,,,,\n" + "0,1,2,3,1,0,0,0\n")
    with pytest.raises(TrackerError, match=r"^line 4, column 1 \(pose\): pose 0 is measured twice"):
        match_poses(d, 4, "index")
    d = parse_tracker(HEAD.replace("pose,", "") + "1,2,3,1,0,0,0\n", TrackerFormat(match="order"))
    with pytest.raises(TrackerError, match="1 pose rows, the session has 2 poses"):
        match_poses(d, 2, "order")
    d = parse_tracker("time,x,y,z,qw,qx,qy,qz\n1.02,0,0,0,1,0,0,0\n", TrackerFormat(match="time"))
    with pytest.raises(TrackerError, match=r"^line 2, column 1 \(time\): .* poses 0 and 1"):
        match_poses(d, 2, "time", pose_times=np.array([1.0, 1.05]), time_tolerance=0.05)
    with pytest.raises(TrackerError, match="pose_times"):
        match_poses(d, 2, "time")
    with pytest.raises(TrackerError, match=r"^line 3, column 1 \(time\)"):
        parse_pose_times_text("1.0\n2.0\nsoon\n")
    with pytest.raises(TrackerError, match=r"pose_times\[1\]"):
        parse_pose_times([1.0, "later"])


@pytest.mark.parametrize(
    ("opts", "fld"),
    [
        ({"orientation": "euler"}, "euler"),
        ({"orientation": "euler", "euler": "ZZY"}, "euler"),
        ({"orientation": "euler", "euler": "XyZ"}, "euler"),
        ({"euler": "ZYX"}, "euler"),
        ({"units": "cm"}, "units"),
        ({"angles": "grad"}, "angles"),
        ({"orientation": "quaternion"}, "orientation"),
        ({"match": "nearest"}, "match"),
        ({"columns": {"position": ("a", "b")}}, "columns"),
        ({"columns": {"colour": ("a",)}}, "columns"),
        ({"decimal": ",", "delimiter": ","}, "decimal"),
        ({"markers": np.zeros((3, 3))}, "markers"),
    ],
)
def test_bad_formats_name_the_option(opts: dict[str, object], fld: str) -> None:
    with pytest.raises(TrackerError) as info:
        TrackerFormat(**opts)  # type: ignore[arg-type]
    assert info.value.field == fld and info.value.line is None


# ---------------------------------------------------------------- registration
def _session(n: int) -> tuple[Session, np.ndarray]:
    rng = np.random.default_rng(5)
    T = se3.exp(np.concatenate([rng.uniform(-80, 80, (n, 3)), rng.uniform(-0.3, 0.3, (n, 3))], 1))
    T[:, 2, 3] += 650.0
    return Session("self-calibration", np.zeros((n, 9)), T_base_platform=T), T


def test_estimated_registration_recovers_the_tracker_frame_and_flags_mistakes() -> None:
    from kinematics.examples import thesis_robot

    robot = thesis_robot()
    _sess, T_ba = _session(12)
    T_wt = robot.T_world_base @ T_ba @ robot.T_platform_tool
    G = se3.exp(np.array([1800.0, 400.0, -100.0, 0.1, 0.2, -1.9]))
    T_k = se3.inv(G) @ T_wt
    for method in ("poses", "positions"):
        reg = estimate_registration(T_k, T_wt, method)
        np.testing.assert_allclose(reg.T_world_tracker, G, atol=1e-9)
        assert reg.rms_mm < 1e-9 and reg.rotation_rms_rad < 1e-9 and not reg.warnings
        assert reg.scale == pytest.approx(1.0, abs=1e-12)
    # a file in metres read as mm: the scale says so
    T_m = T_k.copy()
    T_m[:, :3, 3] /= 1000.0
    reg = estimate_registration(T_m, T_wt, "positions")
    assert any("units" in w for w in reg.warnings) and reg.scale > 100
    # orientations in the wrong convention: the rotation residual says so
    T_bad = T_k.copy()
    T_bad[:, :3, :3] = np.swapaxes(T_k[:, :3, :3], 1, 2)
    reg = estimate_registration(T_bad, T_wt, "positions")
    assert any("Euler convention" in w for w in reg.warnings)
    with pytest.raises(ValueError, match="at least 3"):
        estimate_registration(T_k[:2], T_wt[:2])
    line = T_k.copy()
    line[:, :3, 3] = np.outer(np.arange(12.0), [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="one line"):
        estimate_registration(line, T_wt, "positions")


def test_import_needs_enough_measured_poses_and_a_rigid_registration() -> None:
    from kinematics.examples import thesis_robot

    robot = thesis_robot()
    sess, _ = _session(4)
    text = HEAD + OK + "1,,,,,,,\n2,,,,,,,\n"
    with pytest.raises(TrackerError, match="1 of the session's 4 poses measured"):
        import_tool_poses(text, TrackerFormat(), sess, robot)
    text = HEAD + OK + "1,1,2,3,1,0,0,0\n2,1,2,3,1,0,0,0\n"
    with pytest.raises(ValueError, match="registration"):
        import_tool_poses(text, TrackerFormat(), sess, robot, registration=np.ones((4, 4)))
    res = import_tool_poses(text, TrackerFormat(), sess, robot)
    assert res.session.n_poses == 3 and res.match.missing.tolist() == [3]
    assert res.session.meta["tracker"] == {"poses": [0, 1, 2], "missing": [3]}
