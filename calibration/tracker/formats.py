"""Tracker export files (CSV/TSV text) -> measured tool poses T_{K,E} in the tracker frame K.

Pure parsing and conversion: the text comes in as a string, the poses go out
as arrays (mm, leading pose axis); no file is opened here. The layout is
described by a :class:`TrackerFormat` and documented with examples in
docs/tracker-import.md:

- a header row names the columns (matched case-insensitively; columns nobody
  asked for are ignored, as exports carry RMS, status or temperature columns);
  ``#`` lines and blank lines are skipped; the delimiter is a tab, ``;`` or
  ``,`` (detected from the header unless given), the decimal mark ``.`` or ``,``;
- the position ``x, y, z`` in ``mm``, ``m`` or ``in``;
- the orientation as a unit quaternion (``quat-wxyz`` or ``quat-xyzw``, the
  order of the four columns), Euler angles (``euler`` with a scipy sequence:
  upper case ``"ZYX"`` intrinsic -- rotations about the moving axes --, lower
  case ``"xyz"`` extrinsic -- about the fixed ones --; ``deg`` or ``rad``), a
  row-major rotation matrix (``matrix``, ``r11 .. r33``) or three marked points on
  the tool (``points``: ``p1``, ``p2``, ``p3``, each ``x, y, z``);
- a key column: the session's pose index (``index``, 0- or 1-based), a
  time stamp (``time``: seconds or ISO 8601) or none (``order``: row k is pose k).

A row whose measurement cells are all empty (or ``nan``) is a *dropout*: the
tracker lost the target; the pose stays unmeasured. Every error is a
:class:`TrackerError` naming the line and column (1-based) and the field.

Rotations are scipy's :class:`scipy.spatial.transform.Rotation` (its Euler
sequences are the conventions a user names); the frame of three points is the
construction of eq. 4.25 (origin p1, x towards p2, p3 in the xy-plane on the +y
side), or, when the points' coordinates in the tool frame are known
(``markers``), the least-squares rigid fit :func:`kinematics.fk.rigid_fit`.
"""

from __future__ import annotations

import csv
import datetime as dt
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from scipy.spatial.transform import Rotation

from kinematics.fk import rigid_fit
from kinematics.se3 import Array

__all__ = [
    "ANGLE_UNITS",
    "LENGTH_UNITS",
    "MATCHES",
    "ORIENTATIONS",
    "TrackerData",
    "TrackerError",
    "TrackerFormat",
    "parse_time",
    "parse_tracker",
]

#: Length units of a tracker file and their size in mm.
LENGTH_UNITS: dict[str, float] = {"mm": 1.0, "m": 1000.0, "in": 25.4}
#: Angle units of Euler angles.
ANGLE_UNITS = ("deg", "rad")
#: How the orientation of the tool is written.
ORIENTATIONS = ("quat-wxyz", "quat-xyzw", "euler", "matrix", "points")
#: How a row is matched to a pose of the session.
MATCHES = ("index", "time", "order")

Orientation = Literal["quat-wxyz", "quat-xyzw", "euler", "matrix", "points"]
Match = Literal["index", "time", "order"]

#: A quaternion's norm may differ from 1 by this much (exports round); it is normalised.
QUAT_TOL = 1e-3
#: A rotation matrix may be off orthonormal by this much (max |R^T R - I|, six decimals
#: in an export give ~1e-6); it is projected onto the nearest rotation.
MATRIX_TOL = 1e-4
#: Three points closer than this (mm) or this close to one line (sine) define no frame.
POINT_TOL = 1e-6

_DEFAULT_COLUMNS: dict[str, tuple[str, ...]] = {
    "index": ("pose",),
    "time": ("time",),
    "position": ("x", "y", "z"),
    "quat-wxyz": ("qw", "qx", "qy", "qz"),
    "quat-xyzw": ("qx", "qy", "qz", "qw"),
    "euler": ("a1", "a2", "a3"),
    "matrix": tuple(f"r{r}{c}" for r in range(1, 4) for c in range(1, 4)),
    "points": tuple(f"p{k}{a}" for k in range(1, 4) for a in "xyz"),
}
#: The roles a ``columns`` override may name, and how many columns each takes.
ROLES: dict[str, int] = {
    "index": 1,
    "time": 1,
    "position": 3,
    "quaternion": 4,
    "euler": 3,
    "matrix": 9,
    "points": 9,
}
_EULER_RE = re.compile(r"[xyz]{3}|[XYZ]{3}")


class TrackerError(ValueError):
    """A bad tracker file or format: ``line`` and ``column`` (1-based, None if not one
    cell), ``field`` (the column's name or the option) and ``reason``."""

    def __init__(
        self, reason: str, *, line: int | None = None, column: int | None = None, field: str = ""
    ) -> None:
        self.line = line
        self.column = column
        self.field = field
        self.reason = reason
        super().__init__(f"{self.where}: {reason}" if self.where else reason)

    @property
    def where(self) -> str:
        """``line 5, column 3 (qx)``: where the error is, as a user finds it in the file."""
        parts = []
        if self.line is not None:
            parts.append(f"line {self.line}")
        if self.column is not None:
            parts.append(f"column {self.column}")
        text = ", ".join(parts)
        if self.field:
            text = f"{text} ({self.field})" if text else self.field
        return text


@dataclass(frozen=True)
class TrackerFormat:
    """How a tracker file is written (see the module docstring and docs/tracker-import.md).

    Attributes
    ----------
    orientation : "quat-wxyz", "quat-xyzw", "euler", "matrix" or "points"
    units : "mm", "m" or "in"
        Length unit of the positions and points.
    angles : "deg" or "rad"
        Unit of Euler angles.
    euler : str or None
        scipy sequence of the Euler angles (required with ``euler``): three of ``XYZ``
        upper case (intrinsic) or ``xyz`` lower case (extrinsic), e.g. ``"ZYX"``,
        ``"xyz"``, ``"ZXZ"``; the angle columns are in the sequence's order.
    match : "index", "time" or "order"
        Which session pose a row measures.
    index_base : 0 or 1
        The pose index of the session's first pose (``match="index"``).
    columns : mapping role -> column names
        Overrides of the default column names (roles: index, time, position,
        quaternion -- in the order ``orientation`` says --, euler, matrix -- row
        major --, points -- p1 x y z, p2 ..., p3 ...).
    delimiter : str or None
        ``"\\t"``, ``";"`` or ``","``; None detects it from the header.
    decimal : "." or ","
    markers : array (3, 3) or None
        With ``points``: the three points' coordinates in the tool frame E (mm); the
        pose is then their least-squares rigid fit. None: the frame of eq. 4.25.
    max_marker_residual_mm : float
        Largest RMS (mm) of that fit before the row is refused (wrong point order,
        wrong units).
    """

    orientation: Orientation = "quat-wxyz"
    units: str = "mm"
    angles: str = "deg"
    euler: str | None = None
    match: Match = "index"
    index_base: int = 0
    columns: Mapping[str, tuple[str, ...]] = field(default_factory=dict)
    delimiter: str | None = None
    decimal: str = "."
    markers: Array | None = None
    max_marker_residual_mm: float = 0.5

    def __post_init__(self) -> None:
        self._check_choices()
        for role, names in self.columns.items():
            if role not in ROLES:
                raise TrackerError(
                    f"unknown role {role!r}; known: {', '.join(ROLES)}", field="columns"
                )
            if len(names) != ROLES[role] or not all(
                isinstance(n, str) and n.strip() for n in names
            ):
                raise TrackerError(
                    f"{role} takes {ROLES[role]} column names, got {list(names)!r}",
                    field="columns",
                )
        if self.markers is not None:
            m = np.asarray(self.markers, dtype=float)
            if m.shape != (3, 3) or not np.all(np.isfinite(m)):
                raise TrackerError("must be three finite points (3 x 3, mm)", field="markers")
            if _frame_problem(m[0], m[1], m[2]) is not None:
                raise TrackerError("the three points coincide or lie on one line", field="markers")
        if not (self.max_marker_residual_mm > 0 and math.isfinite(self.max_marker_residual_mm)):
            raise TrackerError("must be a positive number (mm)", field="max_marker_residual_mm")

    def _check_choices(self) -> None:
        def choice(name: str, value: Any, allowed: Any) -> None:
            if value not in allowed:
                allowed_s = ", ".join(repr(a) for a in allowed)
                raise TrackerError(f"{value!r}, must be one of {allowed_s}", field=name)

        choice("orientation", self.orientation, ORIENTATIONS)
        choice("units", self.units, tuple(LENGTH_UNITS))
        choice("angles", self.angles, ANGLE_UNITS)
        choice("match", self.match, MATCHES)
        choice("index_base", self.index_base, (0, 1))
        choice("delimiter", self.delimiter, (None, "\t", ";", ","))
        choice("decimal", self.decimal, (".", ","))
        if self.orientation == "euler":
            if self.euler is None or not _EULER_RE.fullmatch(self.euler):
                raise TrackerError(
                    f"{self.euler!r}: name the sequence, three of XYZ (intrinsic) or xyz "
                    "(extrinsic), e.g. 'ZYX' or 'xyz'",
                    field="euler",
                )
            if any(a == b for a, b in zip(self.euler, self.euler[1:], strict=False)):
                raise TrackerError(f"{self.euler!r}: two equal axes in a row", field="euler")
        elif self.euler is not None:
            raise TrackerError("only with orientation 'euler'", field="euler")
        if self.decimal == "," and self.delimiter == ",":
            raise TrackerError("the decimal mark ',' needs another delimiter", field="decimal")

    def column_names(self) -> dict[str, tuple[str, ...]]:
        """The columns read, role -> names (defaults with the overrides applied)."""
        out: dict[str, tuple[str, ...]] = {}
        if self.match != "order":
            out["key"] = self.columns.get(self.match, _DEFAULT_COLUMNS[self.match])
        if self.orientation != "points":
            out["position"] = self.columns.get("position", _DEFAULT_COLUMNS["position"])
        role = "quaternion" if self.orientation.startswith("quat") else self.orientation
        out["orientation"] = self.columns.get(role, _DEFAULT_COLUMNS[self.orientation])
        return out


@dataclass(frozen=True, eq=False)
class TrackerData:
    """The poses of a tracker file.

    Attributes
    ----------
    T_tracker_tool : array (M, 4, 4)
        Measured tool poses T_{K,E} in the tracker frame K, mm (dropouts left out).
    key : array (M,)
        Pose index (0-based), time stamp (s) or row number (0-based), per ``match``.
    lines : array (M,) int
        The file line of each pose (1-based).
    dropout_keys, dropout_lines : arrays (D,)
        Keys and lines of the rows without a measurement.
    key_column : int or None
        The key's column (1-based), for errors about keys.
    key_field : str
        The key column's name (or ``row`` for ``order``).
    time_kind : "seconds", "iso" or ""
        How the time stamps were written (``match="time"``).
    n_rows : int
        Data rows read (measured and dropouts).
    """

    T_tracker_tool: Array
    key: Array
    lines: Array
    dropout_keys: Array
    dropout_lines: Array
    key_column: int | None
    key_field: str
    time_kind: str
    n_rows: int


# ------------------------------------------------------------------ cells
def parse_time(raw: str) -> tuple[float, str]:
    """A time stamp: seconds (a number) or ISO 8601 -> (seconds, ``"seconds"`` | ``"iso"``).

    ISO 8601 times without a zone are taken as UTC; the result is then seconds
    since 1970-01-01 UTC. Raises ValueError with the reason.
    """
    text = raw.strip()
    try:
        x = float(text)
    except ValueError:
        pass
    else:
        if not math.isfinite(x):
            raise ValueError("must be finite")
        return x, "seconds"
    try:
        t = dt.datetime.fromisoformat(text.replace("Z", "+00:00"))
    except ValueError:
        raise ValueError(f"{raw!r} is neither seconds nor an ISO 8601 time") from None
    if t.tzinfo is None:
        t = t.replace(tzinfo=dt.UTC)
    return t.timestamp(), "iso"


def _number(raw: str, decimal: str) -> float | None:
    """A cell as a float; None for an empty or ``nan`` cell; ValueError otherwise."""
    text = raw.strip()
    if not text or text.lower() in ("nan", "-nan", "+nan"):
        return None
    if decimal == ",":
        text = text.replace(",", ".")
    x = float(text)  # ValueError: not a number
    if not math.isfinite(x):
        raise ValueError("must be finite")
    return x


def _sniff(header: str) -> str:
    if "\t" in header:
        return "\t"
    if ";" in header:
        return ";"
    return ","


def _split(line: str, delimiter: str) -> list[str]:
    return next(csv.reader([line], delimiter=delimiter, skipinitialspace=False))


# ------------------------------------------------------------------ header
def _header(
    rows: list[tuple[int, str]], fmt: TrackerFormat
) -> tuple[str, int, list[str], dict[str, list[int]]]:
    """(delimiter, header line, names, role -> 0-based column positions)."""
    if not rows:
        raise TrackerError("empty: a header row naming the columns is needed", line=1)
    line, text = rows[0]
    delim = fmt.delimiter or _sniff(text)
    if fmt.decimal == "," and delim == ",":
        raise TrackerError(
            "the decimal mark ',' needs a tab or ';' delimiter", line=line, field="decimal"
        )
    names = [c.strip() for c in _split(text, delim)]
    where: dict[str, int] = {}
    for k, name in enumerate(names):
        low = name.lower()
        if low and low in where:
            raise TrackerError(
                f"duplicate column name (also column {where[low] + 1})",
                line=line,
                column=k + 1,
                field=name,
            )
        where[low] = k
    cols: dict[str, list[int]] = {}
    for role, wanted in fmt.column_names().items():
        missing = [w for w in wanted if w.lower() not in where]
        if missing:
            have = ", ".join(n for n in names if n) or "(none)"
            raise TrackerError(
                f"missing column(s) {', '.join(missing)} ({role}); the header has {have}",
                line=line,
                field="header",
            )
        cols[role] = [where[w.lower()] for w in wanted]
    return delim, line, names, cols


# ------------------------------------------------------------------ rows
@dataclass
class _Rows:
    values: list[list[float]] = field(default_factory=list)  # measurement cells, per row
    keys: list[float] = field(default_factory=list)
    lines: list[int] = field(default_factory=list)
    drop_keys: list[float] = field(default_factory=list)
    drop_lines: list[int] = field(default_factory=list)
    time_kind: str = ""


def _key(raw: str, line: int, column: int, name: str, fmt: TrackerFormat, rows: _Rows) -> float:
    """The key cell of a row: a pose index (returned 0-based) or a time (s)."""
    if fmt.match == "time":
        try:
            t, kind = parse_time(raw)
        except ValueError as exc:
            raise TrackerError(str(exc), line=line, column=column, field=name) from None
        if rows.time_kind and kind != rows.time_kind:
            raise TrackerError(
                f"{raw.strip()!r}: {kind} time, earlier rows have {rows.time_kind} times",
                line=line,
                column=column,
                field=name,
            )
        rows.time_kind = kind
        return t
    try:
        x = _number(raw, fmt.decimal)
    except ValueError:
        x = math.nan
    if x is None or not (x == int(x) if math.isfinite(x) else False) or x < fmt.index_base:
        raise TrackerError(
            f"{raw.strip()!r}: the pose index must be an integer >= {fmt.index_base}",
            line=line,
            column=column,
            field=name,
        )
    return float(x - fmt.index_base)


def _row(
    cells: list[str],
    line: int,
    names: list[str],
    cols: dict[str, list[int]],
    fmt: TrackerFormat,
    rows: _Rows,
) -> tuple[list[float] | None, float | None]:
    """(measurement values or None for a dropout, key or None) of one data row."""
    if len(cells) != len(names):
        col = min(len(cells), len(names)) + 1
        raise TrackerError(
            f"{len(cells)} cells, the header has {len(names)}",
            line=line,
            column=col,
            field=names[col - 1] if col <= len(names) else "",
        )
    key = None
    if "key" in cols:
        k = cols["key"][0]
        key = _key(cells[k], line, k + 1, names[k], fmt, rows)
    meas = cols.get("position", []) + cols["orientation"]
    vals: list[float | None] = []
    for k in meas:
        try:
            vals.append(_number(cells[k], fmt.decimal))
        except ValueError as exc:
            reason = str(exc) if "finite" in str(exc) else f"not a number: {cells[k].strip()!r}"
            raise TrackerError(reason, line=line, column=k + 1, field=names[k]) from None
    if all(v is None for v in vals):
        return None, key
    for k, v in zip(meas, vals, strict=True):
        if v is None:
            raise TrackerError(
                "empty cell in a measured row (a dropout leaves every measurement cell empty)",
                line=line,
                column=k + 1,
                field=names[k],
            )
    return [float(v) for v in vals if v is not None], key


def _read_rows(text: str, fmt: TrackerFormat) -> tuple[_Rows, dict[str, list[int]], list[str]]:
    lines = [
        (n, raw)
        for n, raw in enumerate(text.splitlines(), start=1)
        if raw.strip() and not raw.lstrip().startswith("#")
    ]
    delim, _hline, names, cols = _header(lines, fmt)
    rows = _Rows()
    for n, raw in lines[1:]:
        vals, key = _row(_split(raw, delim), n, names, cols, fmt, rows)
        key = float(len(rows.keys) + len(rows.drop_keys)) if key is None else key
        if vals is None:
            rows.drop_keys.append(key)
            rows.drop_lines.append(n)
        else:
            rows.values.append(vals)
            rows.keys.append(key)
            rows.lines.append(n)
    if not rows.keys and not rows.drop_keys:
        raise TrackerError("no data rows below the header", line=lines[-1][0] + 1)
    return rows, cols, names


# ------------------------------------------------------------- orientations
def _frame_problem(p1: Array, p2: Array, p3: Array) -> str | None:
    a, b = p2 - p1, p3 - p1
    na, nb = float(np.linalg.norm(a)), float(np.linalg.norm(b))
    if na < POINT_TOL or nb < POINT_TOL:
        return "two of the three points coincide"
    if float(np.linalg.norm(np.cross(a, b))) < POINT_TOL * na * nb:
        return "the three points lie on one line"
    return None


def _span(cols: list[int], names: list[str]) -> str:
    """The field of a group of columns: ``qw,qx,qy,qz``; ``r11..r33`` for more than four."""
    if len(cols) <= 4:
        return ",".join(names[c] for c in cols)
    return f"{names[cols[0]]}..{names[cols[-1]]}"


def _rotations(
    V: Array, fmt: TrackerFormat, lines: list[int], cols: list[int], names: list[str]
) -> Array:
    """Rotation matrices (M, 3, 3) of the orientation values V (M, k)."""

    def fail(m: int, reason: str) -> TrackerError:
        return TrackerError(reason, line=lines[m], column=cols[0] + 1, field=_span(cols, names))

    if fmt.orientation.startswith("quat"):
        q = V if fmt.orientation == "quat-xyzw" else V[:, [1, 2, 3, 0]]
        n = np.linalg.norm(q, axis=1)
        bad = np.flatnonzero(np.abs(n - 1.0) > QUAT_TOL)
        if bad.size:
            m = int(bad[0])
            raise fail(m, f"quaternion norm {n[m]:.6g}, must be 1 (within {QUAT_TOL:g})")
        R: Array = Rotation.from_quat(q / n[:, None]).as_matrix()
        return R
    if fmt.orientation == "euler":
        assert fmt.euler is not None
        R = Rotation.from_euler(fmt.euler, V, degrees=fmt.angles == "deg").as_matrix()
        return R
    # matrix
    M = V.reshape(-1, 3, 3)
    ortho = np.abs(np.einsum("mji,mjk->mik", M, M) - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(M)
    bad = np.flatnonzero((ortho > MATRIX_TOL) | (det <= 0))
    if bad.size:
        m = int(bad[0])
        if det[m] <= 0:
            raise fail(m, f"rotation matrix has det {det[m]:.6g}, must be +1")
        raise fail(
            m, f"rotation matrix not orthonormal: |R^T R - I| = {ortho[m]:.3g} > {MATRIX_TOL:g}"
        )
    U, _s, Vt = np.linalg.svd(M)  # nearest rotation (polar decomposition)
    R = U @ Vt
    return R


def _point_frames(
    P: Array, fmt: TrackerFormat, lines: list[int], cols: list[int], names: list[str]
) -> Array:
    """Tool poses (M, 4, 4) from three points per row, P (M, 3, 3) in mm."""
    for m in range(P.shape[0]):
        problem = _frame_problem(P[m, 0], P[m, 1], P[m, 2])
        if problem is not None:
            raise TrackerError(problem, line=lines[m], column=cols[0] + 1, field=_span(cols, names))
    if fmt.markers is not None:
        T, rms = rigid_fit(np.asarray(fmt.markers, dtype=float), P)
        bad = np.flatnonzero(rms > fmt.max_marker_residual_mm)
        if bad.size:
            m = int(bad[0])
            raise TrackerError(
                f"the points do not fit the markers: RMS {rms[m]:.3g} mm > "
                f"{fmt.max_marker_residual_mm:g} mm (point order or units?)",
                line=lines[m],
                column=cols[0] + 1,
                field=_span(cols, names),
            )
        out: Array = T
        return out
    x = P[:, 1] - P[:, 0]
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    z = np.cross(x, P[:, 2] - P[:, 0])
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    y = np.cross(z, x)
    T = np.broadcast_to(np.eye(4), (P.shape[0], 4, 4)).copy()
    T[:, :3, :3] = np.stack([x, y, z], axis=-1)
    T[:, :3, 3] = P[:, 0]
    return T


def parse_tracker(text: str, fmt: TrackerFormat | None = None) -> TrackerData:
    """Read the tool poses of a tracker export (see the module docstring).

    Parameters
    ----------
    text : str
        The file's text.
    fmt : TrackerFormat, default quaternions ``wxyz``, mm, matched by pose index

    Returns
    -------
    TrackerData
        ``T_tracker_tool`` (M, 4, 4) in mm, with keys and lines.

    Raises
    ------
    TrackerError
        Naming the line, column and field of the first problem.
    """
    fmt = fmt or TrackerFormat()
    rows, cols, names = _read_rows(text.removeprefix("\ufeff"), fmt)
    V = np.array(rows.values, dtype=float).reshape(len(rows.values), -1)
    scale = LENGTH_UNITS[fmt.units]
    T = np.broadcast_to(np.eye(4), (V.shape[0], 4, 4)).copy()
    if fmt.orientation == "points":
        T = _point_frames(V.reshape(-1, 3, 3) * scale, fmt, rows.lines, cols["orientation"], names)
    elif V.shape[0]:
        T[:, :3, 3] = V[:, :3] * scale
        T[:, :3, :3] = _rotations(V[:, 3:], fmt, rows.lines, cols["orientation"], names)
    key_col = cols["key"][0] if "key" in cols else None
    return TrackerData(
        T_tracker_tool=T,
        key=np.array(rows.keys, dtype=float),
        lines=np.array(rows.lines, dtype=int),
        dropout_keys=np.array(rows.drop_keys, dtype=float),
        dropout_lines=np.array(rows.drop_lines, dtype=int),
        key_column=None if key_col is None else key_col + 1,
        key_field=names[key_col] if key_col is not None else "row",
        time_kind=rows.time_kind,
        n_rows=len(rows.keys) + len(rows.drop_keys),
    )
