"""Measured tool poses into a session: match rows to poses, register, merge.

:func:`import_tool_poses` is the one call the CLI (``parcal tracker import``)
and the API (``POST /sessions/{id}/tracker``) make: it parses the tracker text
(:func:`calibration.tracker.formats.parse_tracker`), matches each row to a pose
of the session (:func:`match_poses`: by pose index, by time stamp or by row
order), registers the tracker frame (given T_{B0,K} or estimated,
:mod:`calibration.tracker.registration`) and returns an ``end-effector``
session with ``T_world_tool = T_{B0,K} T_{K,E}`` on the measured poses. Poses the
tracker did not measure (dropouts, rows left out) are left out of the new
session and listed.

Time matching: each session pose has a time stamp (``pose_times``, the time its
joints were read); a tracker row measures the pose whose time is nearest, if
within ``time_tolerance`` seconds; of several rows for one pose the nearest
counts. Rows near no pose are ignored (a tracker streaming between poses).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from calibration.session import Session
from calibration.tracker.formats import TrackerData, TrackerError, TrackerFormat, parse_time
from calibration.tracker.formats import parse_tracker as _parse
from calibration.tracker.registration import (
    Registration,
    estimate_registration,
    given_registration,
    predicted_tool_poses,
)
from kinematics.robot import Robot
from kinematics.se3 import Array

__all__ = [
    "PoseMatch",
    "TrackerImport",
    "import_tool_poses",
    "match_poses",
    "parse_pose_times",
    "parse_pose_times_text",
]

#: Default largest time difference (s) between a tracker row and the pose it measures.
TIME_TOLERANCE_S = 0.05


@dataclass(frozen=True, eq=False)
class PoseMatch:
    """Which session pose each measured tracker row belongs to.

    Attributes
    ----------
    pose : array (M,) int
        Session pose index (0-based) of each measured pose, ascending.
    T_tracker_tool : array (M, 4, 4)
        Its measured tool pose T_{K,E}, mm.
    lines : array (M,) int
        The file line it came from.
    missing : array (K,) int
        Session poses without a measurement (dropouts, no row).
    unused_lines : array (U,) int
        Measured rows that match no pose (time matching only).
    """

    pose: NDArray[np.intp]
    T_tracker_tool: Array
    lines: Array
    missing: Array
    unused_lines: Array


def parse_pose_times(values: Sequence[str | float], field: str = "pose_times") -> tuple[Array, str]:
    """Time stamps of the session's poses -> (seconds (P,), ``"seconds"`` | ``"iso"``).

    Each is seconds (a number) or an ISO 8601 time; all of one kind. Raises
    :class:`TrackerError` naming ``field[k]``.
    """
    out, kinds = [], set()
    for k, v in enumerate(values):
        try:
            if isinstance(v, bool):
                raise ValueError(f"{v!r} is neither seconds nor an ISO 8601 time")
            t, kind = (float(v), "seconds") if isinstance(v, int | float) else parse_time(str(v))
            if not np.isfinite(t):
                raise ValueError("must be finite")
        except ValueError as exc:
            raise TrackerError(str(exc), field=f"{field}[{k}]") from None
        out.append(t)
        kinds.add(kind)
    if len(kinds) > 1:
        raise TrackerError("mixes seconds and ISO 8601 times", field=field)
    return np.array(out, dtype=float), (kinds.pop() if kinds else "")


def parse_pose_times_text(text: str) -> tuple[Array, str]:
    """Time stamps of the session's poses from text: one per line (seconds or ISO 8601),
    ``#`` lines and blank lines skipped -> (seconds (P,), kind). Errors name the line."""
    out, kinds = [], set()
    for n, raw in enumerate(text.splitlines(), start=1):
        cell = raw.strip()
        if not cell or cell.startswith("#"):
            continue
        try:
            t, kind = parse_time(cell)
        except ValueError as exc:
            raise TrackerError(str(exc), line=n, column=1, field="time") from None
        kinds.add(kind)
        if len(kinds) > 1:
            raise TrackerError("mixes seconds and ISO 8601 times", line=n, column=1, field="time")
        out.append(t)
    if not out:
        raise TrackerError("no time stamps", field="pose times")
    return np.array(out, dtype=float), kinds.pop()


def _match_index(data: TrackerData, n_poses: int) -> NDArray[np.intp]:
    pose: NDArray[np.intp] = data.key.astype(np.intp)
    for m, p in enumerate(pose):
        if p >= n_poses:
            raise TrackerError(
                f"pose {int(data.key[m])} does not exist: the session has {n_poses} poses "
                "(check the index base)",
                line=int(data.lines[m]),
                column=data.key_column,
                field=data.key_field,
            )
    every = np.concatenate([data.key, data.dropout_keys]).astype(int)
    lines = np.concatenate([data.lines, data.dropout_lines])
    seen: dict[int, int] = {}
    for p, line in sorted(zip(every.tolist(), lines.tolist(), strict=True), key=lambda t: t[1]):
        if p in seen:
            raise TrackerError(
                f"pose {p} is measured twice (also on line {seen[p]})",
                line=line,
                column=data.key_column,
                field=data.key_field,
            )
        seen[p] = line
    return pose


def _match_time(
    data: TrackerData, pose_times: Array, kind: str, tol: float
) -> tuple[NDArray[np.intp], NDArray[np.bool_]]:
    """(pose of each measured row or -1, chosen rows mask)."""
    if data.time_kind and kind and kind != data.time_kind:
        raise TrackerError(
            f"the file has {data.time_kind} times, the session's pose times are {kind}",
            column=data.key_column,
            field=data.key_field,
        )
    t = data.key
    pose: NDArray[np.intp] = np.full(t.shape[0], -1, dtype=np.intp)
    if pose_times.size == 0:
        return pose, np.zeros(t.shape[0], dtype=bool)
    d = np.abs(t[:, None] - pose_times[None, :])  # (M, P)
    near = d <= tol
    for m in np.flatnonzero(near.sum(axis=1) > 1):
        a, b = np.flatnonzero(near[m])[:2]
        raise TrackerError(
            f"time {t[m]:.6g} s is within {tol:g} s of poses {a} and {b}; lower the tolerance",
            line=int(data.lines[m]),
            column=data.key_column,
            field=data.key_field,
        )
    pose[near.any(axis=1)] = np.argmax(near, axis=1)[near.any(axis=1)]
    chosen: NDArray[np.bool_] = np.zeros(t.shape[0], dtype=bool)
    for p in np.unique(pose[pose >= 0]):
        rows = np.flatnonzero(pose == p)
        chosen[rows[np.argmin(d[rows, p])]] = True
    return pose, chosen


def match_poses(
    data: TrackerData,
    n_poses: int,
    match: Literal["index", "time", "order"],
    *,
    pose_times: Array | None = None,
    pose_time_kind: str = "",
    time_tolerance: float = TIME_TOLERANCE_S,
) -> PoseMatch:
    """Match the rows of ``data`` to the ``n_poses`` poses of a session (module docstring).

    Raises
    ------
    TrackerError
        A pose index out of range or twice (naming the line and column), a row count
        unlike the session's (``order``), missing ``pose_times`` (``time``), a row near
        two poses.
    """
    if match == "order" and data.n_rows != n_poses:
        raise TrackerError(
            f"the file has {data.n_rows} pose rows, the session has {n_poses} poses "
            "(row order matching needs one row per pose, dropouts as empty rows)"
        )
    unused: Array = np.zeros(0, dtype=int)
    pose_of: NDArray[np.intp]
    keep: NDArray[np.bool_]
    if match == "time":
        if pose_times is None:
            raise TrackerError(
                "time matching needs the time stamp of every pose", field="pose_times"
            )
        pt = np.asarray(pose_times, dtype=float)
        if pt.shape != (n_poses,):
            raise TrackerError(
                f"{pt.size} time stamps, the session has {n_poses} poses", field="pose_times"
            )
        if not (np.isfinite(time_tolerance) and time_tolerance > 0):
            raise TrackerError("must be a positive number of seconds", field="time_tolerance")
        pose_of, keep = _match_time(data, pt, pose_time_kind, time_tolerance)
        unused = data.lines[~keep]
    else:
        pose_of = _match_index(data, n_poses) if match == "index" else data.key.astype(np.intp)
        keep = np.ones(pose_of.shape[0], dtype=np.bool_)
    order = np.argsort(pose_of[keep], kind="stable")
    pose = pose_of[keep][order]
    return PoseMatch(
        pose=pose,
        T_tracker_tool=data.T_tracker_tool[keep][order],
        lines=data.lines[keep][order],
        missing=np.setdiff1d(np.arange(n_poses), pose),
        unused_lines=np.sort(unused),
    )


@dataclass(frozen=True, eq=False)
class TrackerImport:
    """The result of :func:`import_tool_poses`.

    Attributes
    ----------
    session : Session
        ``end-effector`` session on the measured poses, ``T_world_tool`` T_{B0,E} (mm).
    registration : Registration
    match : PoseMatch
    n_rows : int
        Data rows of the file.
    warnings : list of str
    """

    session: Session
    registration: Registration
    match: PoseMatch
    n_rows: int
    warnings: list[str] = field(default_factory=list)

    def summary(self) -> dict[str, object]:
        """JSON-ready counts and lists of the import (for the CLI and the API)."""
        return {
            "n_rows": self.n_rows,
            "n_measured": int(self.match.pose.size),
            "missing_poses": [int(p) for p in self.match.missing],
            "unused_lines": [int(n) for n in self.match.unused_lines],
            "registration": self.registration.to_dict(),
            "warnings": list(self.warnings),
        }


def _register(
    registration: Array | str | None,
    method: Literal["poses", "positions"],
    T_tracker_tool: Array,
    robot: Robot,
    measured: Session,
) -> Registration:
    """The registration of :func:`import_tool_poses`: given (None: identity) or estimated."""
    if isinstance(registration, str):
        if registration != "estimate":
            raise ValueError(f"registration: {registration!r}, must be 'estimate' or a 4x4 matrix")
        pred = predicted_tool_poses(robot, measured)
        return estimate_registration(T_tracker_tool, pred, method)
    return given_registration(np.eye(4) if registration is None else registration)


def import_tool_poses(
    text: str,
    fmt: TrackerFormat,
    session: Session,
    robot: Robot,
    *,
    registration: Array | Literal["estimate"] | None = None,
    registration_method: Literal["poses", "positions"] = "poses",
    pose_times: Array | None = None,
    pose_time_kind: str = "",
    time_tolerance: float = TIME_TOLERANCE_S,
    min_poses: int = 3,
) -> TrackerImport:
    """Tool poses of a tracker file merged into ``session`` (module docstring).

    Parameters
    ----------
    text : str
        The tracker file's text.
    fmt : TrackerFormat
    session : Session
        The session whose joint readings the rows measure (any kind).
    robot : Robot
        The nominal model (for an estimated registration).
    registration : array (4, 4), "estimate" or None
        T_{B0,K}; None: the tracker measures in B0 already (identity).
    registration_method : "poses" or "positions"
        How an estimated registration is fitted (:func:`estimate_registration`).
    pose_times : array (P,), optional
        Time stamps of the session's poses (s), for ``fmt.match == "time"``.
    min_poses : int
        Fewest measured poses accepted.

    Raises
    ------
    TrackerError
        Bad file or options (line, column, field), too few measured poses.
    ValueError
        A bad given registration, or degenerate poses for an estimated one.
    """
    data = _parse(text, fmt)
    m = match_poses(
        data,
        session.n_poses,
        fmt.match,
        pose_times=pose_times,
        pose_time_kind=pose_time_kind,
        time_tolerance=time_tolerance,
    )
    if m.pose.size < min_poses:
        raise TrackerError(
            f"{m.pose.size} of the session's {session.n_poses} poses measured; "
            f"at least {min_poses} are needed"
        )
    sub = session.subset(m.pose)
    reg = _register(registration, registration_method, m.T_tracker_tool, robot, sub)
    T_wt = reg.T_world_tracker @ m.T_tracker_tool
    meta = dict(session.meta)
    meta["tracker"] = {"poses": m.pose.tolist(), "missing": m.missing.tolist()}
    out = Session(
        kind="end-effector",
        q=sub.q,
        T_world_tool=T_wt,
        T_base_platform=sub.T_base_platform,
        robot=session.robot,
        meta=meta,
    )
    warnings = list(reg.warnings)
    if m.missing.size:
        warnings.append(
            f"{m.missing.size} of {session.n_poses} poses have no tracker measurement "
            "and are left out"
        )
    return TrackerImport(
        session=out, registration=reg, match=m, n_rows=data.n_rows, warnings=warnings
    )
