"""Validation of the kinematic exchange documents (parcal.robot/1, parcal.poses/1).

Sessions (parcal.session/1) are validated by :mod:`calibration.validation`, with the
same :class:`Errors` collector, because a session builds a :class:`calibration.session.Session`.

The rules are those of ``shared/formats/README.md`` and its JSON Schemas,
plus the physical conditions the schemas cannot state (docs/formats.md lists
them all with their tolerances):

- every matrix is a rigid transform: finite, last row ``[0, 0, 0, 1]``
  (to 1e-12), ``|R^T R - I|_max <= 1e-9`` and ``|det R - 1| <= 1e-9``
  (robot models; ``1e-6`` for measured or target poses in sessions and pose
  lists, which come from instruments and spreadsheets);
- twists are unit joint twists (eq. 4.3): revolute ``|w| = 1`` with zero
  pitch (``|w . v| <= 1e-9``; the format writes ``v = 0``, an axis off the
  frame origin with ``v`` perpendicular to ``w`` is accepted), prismatic
  ``w = 0``, ``|v| = 1``; norms to 1e-9;
- joint limits ``lo <= hi``; N >= 3 legs, as many platform points; the
  platform points neither coincide (closer than 1e-6 mm) nor lie on one
  line (second singular value of the centred points below 1e-9 of the
  first), else eq. 4.25 has no solution; ``leg_end_distances`` agree with
  the platform points to 1e-9 mm;
- the robot can move its platform with 6 DOF (eq. 3.1 and section 3.2, see
  :func:`kinematics.modules.six_dof_problems`).

Every problem is collected (not only the first) as a :class:`ValidationError`
whose path names the field the way a user reads it
(``legs[1].dyads[2].twist``); a document with problems raises
:class:`ModelValidationError`. Written by hand because the JSON Schemas
cannot express orthonormality, unit twists or mobility, and jsonschema's
messages do not name paths this way (the tests use jsonschema as an oracle
for the structural part).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from kinematics.robot import ROBOT_FORMAT, Robot
from kinematics.se3 import Array

POSES_FORMAT = "parcal.poses/1"

#: Tolerances (see the module docstring and docs/formats.md).
MODEL_TOL = 1e-9
MEASURED_TOL = 1e-6
LAST_ROW_TOL = 1e-12
TWIST_TOL = 1e-9
DISTANCE_TOL = 1e-9  # mm
COINCIDENT_TOL = 1e-6  # mm
COLLINEAR_TOL = 1e-9  # relative
LENGTH_LIMIT = 1e9  # mm: larger coordinates are typos and overflow the geometry checks


@dataclass(frozen=True)
class ValidationError:
    """One problem of a document: ``path`` of the field and the ``reason`` in words."""

    path: str
    reason: str

    def __str__(self) -> str:
        return f"{self.path}: {self.reason}"


class ModelValidationError(ValueError):
    """A document with one or more problems; ``errors`` lists them all."""

    def __init__(self, errors: list[ValidationError]) -> None:
        self.errors = list(errors)
        first = str(self.errors[0]) if self.errors else "invalid document"
        more = len(self.errors) - 1
        super().__init__(first + (f" (and {more} more)" if more > 0 else ""))


class Errors:
    """Collects errors; the helpers return None for a bad field so checking continues."""

    def __init__(self) -> None:
        self.items: list[ValidationError] = []

    def add(self, path: str, reason: str) -> None:
        self.items.append(ValidationError(path, reason))

    def raise_if_any(self) -> None:
        if self.items:
            raise ModelValidationError(self.items)

    # ---------------------------------------------------------- primitives
    def number(self, x: Any, path: str) -> float | None:
        if isinstance(x, bool) or not isinstance(x, int | float):
            self.add(path, f"{short_repr(x)}, must be a number")
            return None
        f = _as_float(x)
        if f is None:
            self.add(path, f"{short_repr(x)}, must be finite (no NaN or inf)")
            return None
        return f

    def vector(self, x: Any, n: int, path: str) -> Array | None:
        if not isinstance(x, list):
            self.add(path, f"{short_repr(x)}, must be a list of {n} numbers")
            return None
        if len(x) != n:
            self.add(path, f"has {len(x)} entries, must have {n}")
            return None
        vals = [self.number(v, f"{path}[{k}]") for k, v in enumerate(x)]
        if any(v is None for v in vals):
            return None
        return np.array(vals, dtype=float)

    def transform(self, x: Any, path: str, tol: float) -> Array | None:
        """A 4x4 rigid transform, checked for shape, finiteness and SE(3)."""
        if not isinstance(x, list) or len(x) != 4:
            n = len(x) if isinstance(x, list) else None
            self.add(path, f"must be a 4x4 matrix (list of 4 rows), got {_shape_of(x, n)}")
            return None
        rows = []
        for r, row in enumerate(x):
            if not isinstance(row, list) or len(row) != 4:
                self.add(f"{path}[{r}]", f"{short_repr(row)}, must be a row of 4 numbers")
                return None
            rows.append(row)
        bad = False
        A = np.empty((4, 4))
        for r in range(4):
            for c in range(4):
                v = rows[r][c]
                f = self.number(v, f"{path}[{r}][{c}]")
                if f is None:
                    bad = True
                else:
                    A[r, c] = f
        if bad:
            return None
        if np.abs(A[3] - np.array([0.0, 0.0, 0.0, 1.0])).max() > LAST_ROW_TOL:
            self.add(f"{path}[3]", f"last row {A[3].tolist()}, must be [0, 0, 0, 1]")
            return None
        if np.abs(A[:3, 3]).max() > LENGTH_LIMIT:
            self.add(path, f"translation {A[:3, 3].tolist()} exceeds {LENGTH_LIMIT:g} mm")
            return None
        R = A[:3, :3]
        with np.errstate(over="ignore", invalid="ignore"):  # huge entries: inf, refused below
            ortho = float(np.abs(R.T @ R - np.eye(3)).max())
            det = float(np.linalg.det(R))
        if not ortho <= tol:  # also catches inf and NaN
            self.add(path, f"rotation is not orthonormal: |R^T R - I| = {ortho:.3g} > {tol:g}")
            return None
        if abs(det - 1.0) > tol:
            self.add(path, f"rotation has det {det:.6g}, must be +1 (a reflection is not a pose)")
            return None
        return A

    def transforms(self, x: Any, path: str, n: int | None, tol: float) -> Array | None:
        """A list of transforms, optionally of length ``n``."""
        if not isinstance(x, list):
            self.add(path, f"{short_repr(x)}, must be a list of 4x4 matrices")
            return None
        if n is not None and len(x) != n:
            self.add(path, f"has {len(x)} poses, joint_values has {n}")
            return None
        if len(x) == 0:
            self.add(path, "must hold at least one pose")
            return None
        out = [self.transform(T, f"{path}[{p}]", tol) for p, T in enumerate(x)]
        if any(T is None for T in out):
            return None
        return np.stack([T for T in out if T is not None])

    def header(self, doc: Any, fmt: str) -> bool:
        if not isinstance(doc, Mapping):
            self.add("(document)", f"must be a JSON object, got {type(doc).__name__}")
            return False
        if "format" not in doc:
            self.add("format", f"missing, must be {fmt!r}")
        elif doc["format"] != fmt:
            self.add("format", f"{short_repr(doc['format'])}, must be {fmt!r}")
        return True

    def units(self, doc: Mapping[str, Any], required: bool) -> None:
        if "units" not in doc:
            if required:
                self.add("units", 'missing, must be {"length": "mm", "angle": "rad"}')
            return
        u = doc["units"]
        if not isinstance(u, Mapping):
            self.add("units", 'must be {"length": "mm", "angle": "rad"}')
            return
        for key, want in (("length", "mm"), ("angle", "rad")):
            if key not in u:
                if required:
                    self.add(f"units.{key}", f"missing, must be {want!r}")
            elif u[key] != want:
                self.add(f"units.{key}", f"{short_repr(u[key])}, must be {want!r}")


def _as_float(x: int | float) -> float | None:
    """``float(x)`` if finite (a huge JSON integer overflows), else None."""
    try:
        f = float(x)
    except OverflowError:
        return None
    return f if math.isfinite(f) else None


def _point(e: Errors, x: Any, path: str) -> Array | None:
    """A finite 3-vector within LENGTH_LIMIT mm."""
    p = e.vector(x, 3, path)
    if p is not None and np.abs(p).max() > LENGTH_LIMIT:
        e.add(path, f"{p.tolist()} exceeds {LENGTH_LIMIT:g} mm")
        return None
    return p


def short_repr(x: Any) -> str:
    s = repr(x)
    return s if len(s) <= 40 else s[:37] + "..."


def _shape_of(x: Any, n: int | None) -> str:
    return f"a list of {n}" if n is not None else type(x).__name__


# -------------------------------------------------------------------- robot
def _twist(e: Errors, x: Any, path: str) -> Array | None:
    s = e.vector(x, 6, path)
    if s is None:
        return None
    v, w = s[:3], s[3:]
    if np.abs(s).max() > LENGTH_LIMIT:
        e.add(path, f"entries exceed {LENGTH_LIMIT:g}: not a unit joint twist")
        return None
    nw, nv = float(np.linalg.norm(w)), float(np.linalg.norm(v))
    if nw > TWIST_TOL:  # revolute
        if abs(nw - 1.0) > TWIST_TOL:
            e.add(path, f"|w| = {nw:.6g}, must be 1 (revolute) or 0 (prismatic)")
            return None
        pitch = float(np.dot(w, v))
        if abs(pitch) > TWIST_TOL:
            e.add(path, f"v . w = {pitch:.3g}: v must be perpendicular to w (revolute, eq. 4.3)")
            return None
    else:  # prismatic
        if abs(nv - 1.0) > TWIST_TOL:
            e.add(path, f"w = 0 and |v| = {nv:.6g}: a prismatic twist (v, 0) needs |v| = 1")
            return None
    return s


def _dyad(e: Errors, d: Any, path: str) -> dict[str, Any] | None:
    if not isinstance(d, Mapping):
        e.add(path, "must be an object with T0, twist, actuated")
        return None
    ok = True
    for key in ("T0", "twist", "actuated"):
        if key not in d:
            e.add(f"{path}.{key}", "missing")
            ok = False
    T0 = e.transform(d["T0"], f"{path}.T0", MODEL_TOL) if "T0" in d else None
    tw = _twist(e, d["twist"], f"{path}.twist") if "twist" in d else None
    if "actuated" in d and not isinstance(d["actuated"], bool):
        e.add(f"{path}.actuated", f"{short_repr(d['actuated'])}, must be true or false")
        ok = False
    lim = None
    if d.get("limits") is not None:
        lim = e.vector(d["limits"], 2, f"{path}.limits")
        if lim is None:
            ok = False
        elif lim[0] > lim[1]:
            e.add(f"{path}.limits", f"lo = {lim[0]:g} > hi = {lim[1]:g}, must be lo <= hi")
            ok = False
    if not ok or T0 is None or tw is None:
        return None
    return dict(d)


def _legs(e: Errors, legs: Any) -> bool:
    if not isinstance(legs, list):
        e.add("legs", f"{short_repr(legs)}, must be a list of legs")
        return False
    if len(legs) < 3:
        e.add(
            "legs", f"has {len(legs)} legs, must have at least 3 (spherical end joints, sec. 3.2)"
        )
    ok = len(legs) >= 3
    for i, leg in enumerate(legs):
        lp = f"legs[{i}]"
        if not isinstance(leg, Mapping):
            e.add(lp, "must be an object with dyads and leg_end")
            ok = False
            continue
        if "name" in leg and not isinstance(leg["name"], str):
            e.add(f"{lp}.name", "must be a string")
        dyads = leg.get("dyads")
        if not isinstance(dyads, list) or not dyads:
            e.add(f"{lp}.dyads", "missing or empty, must be a list of at least one dyad")
            ok = False
        else:
            for j, d in enumerate(dyads):
                ok = _dyad(e, d, f"{lp}.dyads[{j}]") is not None and ok
        if "leg_end" not in leg:
            e.add(f"{lp}.leg_end", "missing")
            ok = False
        elif _point(e, leg["leg_end"], f"{lp}.leg_end") is None:
            ok = False
    return ok


def _platform(e: Errors, doc: Mapping[str, Any], n_legs: int | None) -> Array | None:
    if "platform_points" not in doc:
        e.add("platform_points", "missing")
        return None
    pts = doc["platform_points"]
    if not isinstance(pts, list):
        e.add("platform_points", f"{short_repr(pts)}, must be a list of [x, y, z]")
        return None
    if n_legs is not None and len(pts) != n_legs:
        e.add("platform_points", f"has {len(pts)} points, there are {n_legs} legs")
        return None
    if len(pts) < 3:
        e.add("platform_points", f"has {len(pts)} points, must have at least 3")
        return None
    vals = [_point(e, p, f"platform_points[{k}]") for k, p in enumerate(pts)]
    if any(v is None for v in vals):
        return None
    P = np.stack([v for v in vals if v is not None])
    ok = True
    for a in range(len(P)):
        for b in range(a + 1, len(P)):
            dist = float(np.linalg.norm(P[a] - P[b]))
            if dist < COINCIDENT_TOL:
                e.add(
                    f"platform_points[{b}]", f"coincides with platform_points[{a}] ({dist:.3g} mm)"
                )
                ok = False
    if ok:
        sv = np.linalg.svd(P - P.mean(axis=0), compute_uv=False)
        if sv[1] <= COLLINEAR_TOL * sv[0]:
            e.add(
                "platform_points",
                "all points lie on one line: the platform pose (eq. 4.25) is undefined",
            )
            ok = False
    return P if ok else None


def _distances(e: Errors, doc: Mapping[str, Any], P: Array | None) -> None:
    if doc.get("leg_end_distances") is None:
        return
    led = doc["leg_end_distances"]
    n = len(P) if P is not None else (len(led) if isinstance(led, list) else 0)
    a = e.vector(led, n, "leg_end_distances")
    if a is None:
        return
    positive = True
    for k, x in enumerate(a):
        if x <= 0:
            e.add(f"leg_end_distances[{k}]", f"{x:g}, must be > 0 mm")
            positive = False
    if P is not None and positive:
        d = np.linalg.norm(np.roll(P, -1, axis=0) - P, axis=1)
        for k in range(n):
            if abs(a[k] - d[k]) > DISTANCE_TOL:
                nxt = (k + 1) % n
                e.add(
                    f"leg_end_distances[{k}]",
                    f"{float(a[k])!r} mm, but |platform_points[{nxt}] - platform_points[{k}]| = "
                    f"{float(d[k])!r} mm (must agree to {DISTANCE_TOL:g} mm)",
                )


def robot_errors(doc: Any) -> list[ValidationError]:
    """All problems of a ``parcal.robot/1`` document (empty list: valid)."""
    e = Errors()
    if not e.header(doc, ROBOT_FORMAT):
        return e.items
    if "name" in doc and not isinstance(doc["name"], str):
        e.add("name", f"{short_repr(doc['name'])}, must be a string")
    e.units(doc, required=True)
    legs_ok = "legs" in doc and _legs(e, doc["legs"])
    if "legs" not in doc:
        e.add("legs", "missing")
    n_legs = len(doc["legs"]) if isinstance(doc.get("legs"), list) else None
    P = _platform(e, doc, n_legs)
    _distances(e, doc, P)
    for key in ("T_world_base", "T_platform_tool"):
        if key not in doc:
            e.add(key, "missing")
        else:
            e.transform(doc[key], key, MODEL_TOL)
    if legs_ok and not e.items:
        from kinematics.modules import six_dof_problems  # modules imports robot only

        for path, reason in six_dof_problems(Robot.from_dict(dict(doc))):
            e.add(path, reason)
    return e.items


def validate_robot_document(doc: Any) -> Robot:
    """Check a ``parcal.robot/1`` document and build the robot.

    Raises
    ------
    ModelValidationError
        Listing every problem (path and reason).
    """
    errors = robot_errors(doc)
    if errors:
        raise ModelValidationError(errors)
    return Robot.from_dict(dict(doc))


# ------------------------------------------------------------------ session
# -------------------------------------------------------------------- poses
def validate_poses_document(doc: Any) -> Array:
    """Check a ``parcal.poses/1`` document; return ``T_base_platform`` (P, 4, 4), mm."""
    e = Errors()
    T = None
    if e.header(doc, POSES_FORMAT):
        e.units(doc, required=False)
        if "T_base_platform" not in doc:
            e.add("T_base_platform", "missing, must be a list of 4x4 platform poses T_{B,A}")
        else:
            T = e.transforms(doc["T_base_platform"], "T_base_platform", None, MEASURED_TOL)
    e.raise_if_any()
    assert T is not None
    return T
