"""Module assemblies (chapter 3) compiled into the dyad model, and mobility (eq. 3.1).

A modular parallel robot is built from standard parts (section 3.1): actuator
modules (PowerCube rotary and linear drives), passive joint modules (bend and
roll modules with an encoder, and the passive spherical joint at every leg
end), rigid links of given lengths, right-angle connectors and a mobile
platform with connecting sockets. An *assembly document*
(``parcal.assembly/1``, see ``docs/modules.md``) lists, per leg, the base
socket and the parts from the base to the spherical joint; the platform
sockets; and the fixed transforms T_{B0,B} and T_{A,E}.
:func:`compile_assembly` turns it into the local POE model of chapter 4
(:class:`kinematics.robot.Robot`): every 1-DOF joint module starts a dyad
whose ``T0`` is the product of the link and connector transforms since the
previous joint (eq. 4.2), with the module's unit twist in its own frame
(eq. 4.3); the spherical joint's centre becomes the leg end p'_i.

Connectors turn by multiples of 90 degrees only (the cube-shaped modules
connect at right angles), and their rotation matrices are built from exact
integers, so a compiled robot reproduces hand-written data bit for bit.

:func:`mobility` is the Grübler-Kutzbach count of eq. 3.1,
``M = 6 (n - g - 1) + sum f_i`` with n links (base and platform included),
g joints and f_i the freedom of joint i (1 for a revolute or prismatic joint,
3 for a spherical joint). For a dyad robot with N legs of n_i one-DOF joints
each ending in a spherical joint, n = 2 + sum n_i, g = sum n_i + N and
sum f_i = sum n_i + 3 N, hence ``M = 6 - 3 N + sum n_i`` (6 for the section
6.1 robot: 6 - 9 + 9). :func:`six_dof_problems` adds the conditions of
section 3.2 that counting alone misses: every leg with its spherical joint
must give its end link 6 DOF (n_i + 3 >= 6, and the joint screws must span
se(3) at a generic configuration: e.g. a revolute axis through the sphere
centre adds nothing), and there must be exactly six actuated joints.

Written by hand: no library models PowerCube-style module assemblies; the
mobility formula is one line, the screw-rank check uses numpy's SVD.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from kinematics import se3
from kinematics.robot import Dyad, Leg, Robot
from kinematics.se3 import Array

ASSEMBLY_FORMAT = "parcal.assembly/1"

#: Joint modules that start a dyad: name -> (actuated, revolute).
JOINT_MODULES: dict[str, tuple[bool, bool]] = {
    "revolute-actuator": (True, True),  # PowerCube rotary module
    "prismatic-actuator": (True, False),  # PowerCube linear module
    "bend": (False, True),  # passive revolute, axis across the module (encoder)
    "roll": (False, True),  # passive revolute, axis along the module (encoder)
    "passive-revolute": (False, True),  # any other passive revolute with encoder
}
#: Parts that only move the current frame.
FRAME_PARTS = ("link", "connector")
SPHERICAL = "spherical"

_AXES = {"x": 0, "y": 1, "z": 2}

# Rank tolerance of the leg screw system, relative to its largest singular value.
_RANK_TOL = 1e-9


class AssemblyError(ValueError):
    """A bad assembly document; ``path`` names the offending field."""

    def __init__(self, path: str, reason: str) -> None:
        super().__init__(f"{path}: {reason}")
        self.path = path
        self.reason = reason


# --------------------------------------------------------------- exact parts
def cos_sin_deg(deg: float) -> tuple[float, float]:
    """cos and sin of an angle in degrees, correctly rounded at multiples of 30 and 45 deg.

    ``np.cos(np.deg2rad(120))`` is -0.4999999999999998; the hand-written
    robot data use -0.5. Multiples of 30 and 45 degrees are reduced to the
    first quadrant and looked up, other angles use ``math.cos``.
    """
    d = float(deg) % 360.0
    exact = {
        0.0: (1.0, 0.0),
        30.0: (math.sqrt(3.0) / 2.0, 0.5),
        45.0: (math.sqrt(0.5), math.sqrt(0.5)),
        60.0: (0.5, math.sqrt(3.0) / 2.0),
    }
    quadrant, rest = divmod(d, 90.0)
    if rest in exact:
        c, s = exact[rest]
        for _ in range(int(quadrant)):
            c, s = -s, c  # add 90 degrees
        return c + 0.0, s + 0.0  # + 0.0 turns -0.0 into 0.0
    a = math.radians(d)
    return math.cos(a), math.sin(a)


def rot_deg(axis: str, deg: float) -> Array:
    """Rotation matrix (3, 3) about local ``axis`` ('x', 'y' or 'z') by ``deg`` degrees."""
    c, s = cos_sin_deg(deg)
    k = _AXES[axis]
    i, j = (k + 1) % 3, (k + 2) % 3
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s + 0.0, s, c  # no -0.0
    return R


def axis_vector(spec: str) -> Array:
    """'+x', '-y', 'z' ... -> unit vector (3,)."""
    s = spec.strip().lower()
    sign = -1.0 if s.startswith("-") else 1.0
    name = s.lstrip("+-")
    if name not in _AXES:
        raise ValueError(f"axis {spec!r}, must be one of +x, -x, +y, -y, +z, -z")
    v = np.zeros(3)
    v[_AXES[name]] = sign
    return v


def socket_transform(azimuth_deg: float, radius: float, height: float) -> Array:
    """Pose (4, 4) of a socket on a circle: ``Rz(azimuth)`` at ``(r cos, r sin, h)``, mm."""
    c, s = cos_sin_deg(azimuth_deg)
    return se3.make_transform(rot_deg("z", azimuth_deg), [radius * c, radius * s, height])


# ------------------------------------------------------------------ compiler
def _num(x: Any, path: str) -> float:
    if not isinstance(x, bool) and isinstance(x, int | float):
        try:
            f = float(x)
        except OverflowError:  # a huge JSON integer
            f = math.inf
        if math.isfinite(f):
            return f
    raise AssemblyError(path, f"{x!r}, must be a finite number")


def _transform(x: Any, path: str) -> Array:
    try:
        T = np.array(x, dtype=float)
    except (TypeError, ValueError, OverflowError):
        raise AssemblyError(path, "must be a 4x4 matrix of numbers") from None
    if T.shape == (4, 4) and np.all(np.isfinite(T)) and np.abs(T).max() > 1e9:
        # se3.check_transform can miss NaN from inf - inf in R^T R for such entries
        raise AssemblyError(path, "entries exceed 1e9 (mm): not a pose")
    why = se3.check_transform(T, tol=1e-9)
    if why is not None:
        raise AssemblyError(path, why)
    return T


def _mount(spec: Any, path: str) -> Array:
    if not isinstance(spec, Mapping):
        raise AssemblyError(path, "must be an object with 'T' or 'azimuth_deg', 'radius', 'height'")
    if "T" in spec:
        return _transform(spec["T"], f"{path}.T")
    keys = ("azimuth_deg", "radius", "height")
    missing = [k for k in keys if k not in spec]
    if missing:
        raise AssemblyError(path, f"missing {', '.join(missing)}")
    az, r, h = (_num(spec[k], f"{path}.{k}") for k in keys)
    return socket_transform(az, r, h)


def _part_transform(part: Mapping[str, Any], path: str) -> Array:
    kind = part["type"]
    if kind == "link":
        length = _num(part.get("length"), f"{path}.length")
        if length < 0:
            raise AssemblyError(f"{path}.length", f"{length}, must be >= 0 mm")
        try:
            d = axis_vector(str(part.get("along", "+x")))
        except ValueError as exc:
            raise AssemblyError(f"{path}.along", str(exc)) from None
        return se3.make_transform(None, length * d)
    # connector: right-angle rotations, applied in order about the moving axes
    rotations = part.get("rotations")
    if not isinstance(rotations, list) or not rotations:
        raise AssemblyError(f"{path}.rotations", "must be a non-empty list of [axis, degrees]")
    R = np.eye(3)
    for k, rot in enumerate(rotations):
        rp = f"{path}.rotations[{k}]"
        if not (isinstance(rot, list) and len(rot) == 2 and isinstance(rot[0], str)) or (
            rot[0] not in _AXES
        ):
            raise AssemblyError(rp, f"{rot!r}, must be [axis, degrees] with axis x, y or z")
        deg = _num(rot[1], rp)
        if deg % 90.0 != 0.0:
            raise AssemblyError(rp, f"{deg} deg; connectors turn by multiples of 90 deg")
        R = R @ rot_deg(rot[0], deg)
    return se3.make_transform(R, None)


def compile_leg(leg: Mapping[str, Any], path: str) -> Leg:
    """One leg of an assembly -> :class:`Leg` (dyads per 1-DOF joint module, eq. 4.2)."""
    if not isinstance(leg, Mapping):
        raise AssemblyError(path, "must be an object with 'mount' and 'parts'")
    acc = _mount(leg.get("mount"), f"{path}.mount")
    parts = leg.get("parts")
    if not isinstance(parts, list) or not parts:
        raise AssemblyError(f"{path}.parts", "must be a non-empty list of parts")
    dyads: list[Dyad] = []
    leg_end: Array | None = None
    for k, part in enumerate(parts):
        pp = f"{path}.parts[{k}]"
        if leg_end is not None:
            raise AssemblyError(pp, "nothing can follow the spherical joint (it ends the leg)")
        if not isinstance(part, Mapping) or "type" not in part:
            raise AssemblyError(pp, "must be an object with a 'type'")
        kind = part["type"]
        if not isinstance(kind, str):
            raise AssemblyError(f"{pp}.type", f"{kind!r}, must be a string")
        if kind in FRAME_PARTS:
            acc = acc @ _part_transform(part, pp)
        elif kind in JOINT_MODULES:
            actuated, revolute = JOINT_MODULES[kind]
            try:
                a = axis_vector(str(part.get("axis", "+z")))
            except ValueError as exc:
                raise AssemblyError(f"{pp}.axis", str(exc)) from None
            twist = (
                np.concatenate([np.zeros(3), a]) if revolute else np.concatenate([a, np.zeros(3)])
            )
            limits = part.get("limits")
            lim: tuple[float, float] | None = None
            if limits is not None:
                if not (isinstance(limits, list) and len(limits) == 2):
                    raise AssemblyError(f"{pp}.limits", "must be [lo, hi]")
                lo, hi = (_num(x, f"{pp}.limits") for x in limits)
                if lo > hi:
                    raise AssemblyError(f"{pp}.limits", f"lo = {lo} > hi = {hi}")
                lim = (lo, hi)
            # + 0.0: products of signed zeros give -0.0, which JSON would keep
            dyads.append(Dyad(T0=acc + 0.0, twist=twist + 0.0, actuated=actuated, limits=lim))
            acc = np.eye(4)  # the next dyad starts in this joint's frame
        elif kind == SPHERICAL:
            if not dyads:
                raise AssemblyError(pp, "a leg needs at least one 1-DOF joint before the sphere")
            leg_end = acc[:3, 3] + 0.0
        else:
            known = ", ".join([*FRAME_PARTS, *JOINT_MODULES, SPHERICAL])
            raise AssemblyError(f"{pp}.type", f"{kind!r}, must be one of {known}")
    if leg_end is None:
        raise AssemblyError(f"{path}.parts", "the leg must end in a 'spherical' joint")
    return Leg(dyads=tuple(dyads), leg_end=leg_end, name=str(leg.get("name", "")))


def _platform_points(spec: Any, n_legs: int) -> Array:
    path = "platform"
    if not isinstance(spec, Mapping):
        raise AssemblyError(path, "must be an object with 'points' or 'sockets'")
    if "points" in spec:
        try:
            P = np.array(spec["points"], dtype=float)
        except (TypeError, ValueError, OverflowError):
            raise AssemblyError(f"{path}.points", "must be a list of [x, y, z]") from None
        if P.shape != (n_legs, 3) or not np.all(np.isfinite(P)):
            raise AssemblyError(f"{path}.points", f"must be {n_legs} finite points [x, y, z]")
        return P
    s = spec.get("sockets")
    if not isinstance(s, Mapping):
        raise AssemblyError(path, "needs 'points' or 'sockets' {radius, azimuths_deg, height}")
    r = _num(s.get("radius"), f"{path}.sockets.radius")
    h = _num(s.get("height", 0.0), f"{path}.sockets.height")
    az = s.get("azimuths_deg")
    if not isinstance(az, list) or len(az) != n_legs:
        raise AssemblyError(
            f"{path}.sockets.azimuths_deg", f"must list {n_legs} angles (one per leg)"
        )
    pts = []
    for k, a in enumerate(az):
        c, sn = cos_sin_deg(_num(a, f"{path}.sockets.azimuths_deg[{k}]"))
        pts.append([r * c, r * sn, h])
    return np.array(pts, dtype=float)


def compile_assembly(doc: Mapping[str, Any]) -> Robot:
    """Compile a ``parcal.assembly/1`` document into the dyad model.

    Parameters
    ----------
    doc : mapping
        The assembly (see ``docs/modules.md``); lengths in mm, angles in degrees.

    Returns
    -------
    Robot
        Local POE model; ``meta["assembly"]`` holds a copy of ``doc``.

    Raises
    ------
    AssemblyError
        With the path of the first bad field.
    """
    if not isinstance(doc, Mapping):
        raise AssemblyError("(document)", "must be a JSON object")
    if doc.get("format") != ASSEMBLY_FORMAT:
        raise AssemblyError("format", f"{doc.get('format')!r}, must be {ASSEMBLY_FORMAT!r}")
    legs_doc = doc.get("legs")
    if not isinstance(legs_doc, list) or len(legs_doc) < 3:
        raise AssemblyError("legs", "must be a list of at least 3 legs")
    legs = tuple(compile_leg(ld, f"legs[{i}]") for i, ld in enumerate(legs_doc))
    legs = tuple(
        leg if leg.name else Leg(leg.dyads, leg.leg_end, f"leg{i + 1}")
        for i, leg in enumerate(legs)
    )
    P = _platform_points(doc.get("platform"), len(legs))
    T_wb = _transform(doc["T_world_base"], "T_world_base") if "T_world_base" in doc else np.eye(4)
    plat = doc["platform"]  # a Mapping: checked by _platform_points
    T_pt = (
        _transform(plat["T_platform_tool"], "platform.T_platform_tool")
        if "T_platform_tool" in plat
        else np.eye(4)
    )
    return Robot(
        legs=legs,
        platform_points=P,
        T_world_base=T_wb,
        T_platform_tool=T_pt,
        name=str(doc.get("name", "")),
        meta={"assembly": dict(doc)},
    )


# ------------------------------------------------------------------ mobility
def grubler_kutzbach(n_links: int, joint_freedoms: Sequence[int]) -> int:
    """Eq. 3.1: ``M = 6 (n - g - 1) + sum f_i`` (n links incl. the base, g joints)."""
    return 6 * (n_links - len(joint_freedoms) - 1) + int(sum(joint_freedoms))


def _leg_joint_counts(obj: Robot | Mapping[str, Any]) -> list[int]:
    if isinstance(obj, Robot):
        return [len(leg.dyads) for leg in obj.legs]
    counts = []
    for leg in obj["legs"]:
        counts.append(sum(1 for p in leg["parts"] if p.get("type") in JOINT_MODULES))
    return counts


def mobility(obj: Robot | Mapping[str, Any]) -> int:
    """Mobility of a robot or an assembly document by eq. 3.1.

    Each leg with n_i one-DOF joints adds n_i links (one after every joint)
    and n_i + 1 joints (its joints and the spherical joint, f = 3) between
    the base and the platform.
    """
    counts = _leg_joint_counts(obj)
    n_links = 2 + sum(counts)  # base, platform and one link per 1-DOF joint
    freedoms = [1] * sum(counts) + [3] * len(counts)
    return grubler_kutzbach(n_links, freedoms)


def leg_screws(robot: Robot, i: int, q_leg: Array) -> Array:
    """Joint screws of leg i and its spherical joint in B at ``q_leg``: (6, n_i + 3).

    Columns: ``Ad(T_{B,ij}(q)) s_ij`` for the 1-DOF joints, then unit rotations
    about x, y, z through the sphere centre p_i (eq. 4.8): ``(p x e_k, e_k)``.
    """
    leg = robot.legs[i]
    T = robot.leg_chain(i, q_leg)  # (n_i, 4, 4)
    cols = [se3.adjoint(T[j]) @ leg.twists[j] for j in range(len(leg.dyads))]
    p = se3.transform_points(T[-1], leg.leg_end)
    for e in np.eye(3):
        cols.append(np.concatenate([np.cross(p, e), e]))
    return np.stack(cols, axis=1)


def leg_rank(robot: Robot, i: int, samples: int = 6, seed: int = 0) -> int:
    """Generic rank of leg i's screw system (max over seeded random configurations).

    Revolute joints are sampled in their limits or [-pi, pi], prismatic ones
    in their limits or [-100, 100] mm. A rank below 6 means the leg cannot
    give its end link 6 DOF anywhere (section 3.2).
    """
    rng = np.random.default_rng(seed)
    leg = robot.legs[i]
    lo = np.empty(len(leg.dyads))
    hi = np.empty(len(leg.dyads))
    for j, d in enumerate(leg.dyads):
        span = np.pi if d.revolute else 100.0
        a, b = d.limits if d.limits is not None else (-span, span)
        lo[j], hi[j] = max(a, -span), min(b, span)
        if lo[j] > hi[j]:
            lo[j] = hi[j] = a
    best = 0
    for _ in range(samples):
        S = leg_screws(robot, i, rng.uniform(lo, hi))
        sv = np.linalg.svd(S, compute_uv=False)
        best = max(best, int(np.sum(sv > _RANK_TOL * max(sv[0], 1.0))))
        if best == 6:
            break
    return best


def six_dof_problems(robot: Robot) -> list[tuple[str, str]]:
    """Why ``robot`` cannot move its platform with exactly 6 DOF: (path, reason) pairs.

    Empty when: M = 6 by eq. 3.1; every leg has n_i + 3 >= 6 joint freedoms
    and a generic screw rank of 6 (section 3.2); exactly 6 joints are
    actuated (non-redundant actuation: the passive joints are then fixed by
    the closure, 3N - 6 conditions for sum n_i - 6 unknowns).
    """
    out: list[tuple[str, str]] = []
    for i, leg in enumerate(robot.legs):
        n = len(leg.dyads)
        if n + 3 < 6:
            out.append(
                (
                    f"legs[{i}].dyads",
                    f"leg has {n} joints + spherical = {n + 3} DOF, needs >= 6 to give the "
                    f"platform 6 DOF (section 3.2: one joint missing)"
                    if n == 2
                    else f"leg has {n} joints + spherical = {n + 3} DOF, needs >= 6 (section 3.2)",
                )
            )
            continue
        r = leg_rank(robot, i)
        if r < 6:
            out.append(
                (
                    f"legs[{i}].dyads",
                    f"joint screws span only {r} DOF at the leg end (rank {r} < 6: e.g. an axis "
                    f"through the sphere centre or coaxial joints, section 3.2)",
                )
            )
    M = mobility(robot)
    if M != 6:
        what = "cannot give the platform 6 DOF" if M < 6 else "is redundant (internal motion)"
        out.append(
            (
                "legs",
                f"mobility M = 6 - 3*{robot.n_legs} + {robot.n_joints} = {M} by eq. 3.1, "
                f"must be 6: the robot {what}",
            )
        )
    n_act = int(np.sum(robot.actuated_mask))
    if n_act != 6:
        out.append(
            (
                "legs",
                f"{n_act} actuated joints, a 6-DOF non-redundant robot needs exactly 6 "
                f"(section 3.2)",
            )
        )
    return out


# ------------------------------------------------------------------ examples
def _rrrs_leg(
    name: str, azimuth: float, radius: float, height: float, parts: list[dict[str, Any]]
) -> dict[str, Any]:
    return {
        "name": name,
        "mount": {"azimuth_deg": azimuth, "radius": radius, "height": height},
        "parts": parts,
    }


def _three_leg_assembly(
    name: str, legs: list[dict[str, Any]], radius: float, platform: dict[str, Any] | None = None
) -> dict[str, Any]:
    """A parcal.assembly/1 (mm, degrees) of three legs whose platform sockets lie at
    ``radius`` and azimuths 120, 0, 240 degrees; ``platform``: more platform entries."""
    sockets = {"radius": radius, "azimuths_deg": [120.0, 0.0, 240.0], "height": 0.0}
    return {
        "format": ASSEMBLY_FORMAT,
        "name": name,
        "units": {"length": "mm", "angle": "deg"},
        "legs": legs,
        "platform": {"sockets": sockets, **(platform or {})},
    }


def thesis_assembly() -> dict[str, Any]:
    """The section 6.1 robot (three R-R-R-S legs) as a module assembly.

    Per leg: rotary actuator (yaw, axis -z of the base socket), a 215 mm link
    up, a right-angle connector, the passive bend module (shoulder, with
    encoder), a 260 mm link, the rotary actuator of the elbow, a 305 mm link
    and the spherical joint. Axis signs as in ``shared/reference-robot``.
    Compiles to :func:`kinematics.examples.thesis_robot` exactly.
    """
    axes = {0: ("-z", "+z", "-z"), 1: ("-z", "+z", "+z"), 2: ("-z", "-z", "+z")}
    legs = []
    for i, az in enumerate((120.0, 0.0, 240.0)):
        a1, a2, a3 = axes[i]
        parts: list[dict[str, Any]] = [
            {"type": "revolute-actuator", "axis": a1},
            {"type": "link", "length": 215.0, "along": "+z"},
            {"type": "connector", "rotations": [["x", -90], ["z", -90]]},
            {"type": "bend", "axis": a2},
            {"type": "link", "length": 260.0, "along": "+x"},
            {"type": "revolute-actuator", "axis": a3},
            {"type": "link", "length": 305.0, "along": "+x"},
            {"type": "spherical"},
        ]
        legs.append(_rrrs_leg(f"leg{i + 1}", az, 350.0, 45.0, parts))
    tool = [
        [1.0, 0.0, 0.0, 0.0],
        [0.0, 1.0, 0.0, 0.0],
        [0.0, 0.0, 1.0, 200.0],
        [0.0, 0.0, 0.0, 1.0],
    ]
    base = [[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
    doc = _three_leg_assembly("thesis-6.1-rrrs", legs, 187.5, {"T_platform_tool": tool})
    doc["T_world_base"] = base
    return doc


def section44_assembly() -> dict[str, Any]:
    """The workspace example of section 4.4 as a module assembly (signs restored).

    Revolute-pointer legs (section 3.2): a rotary actuator on the base with a
    horizontal radial axis (socket at radius 410 mm, height 80 mm; module
    output 90 mm out along x of the socket, turned by Ry(-90) so that the
    330 mm link points up), a passive roll module about that link, a
    right-angle connector and the rotary elbow actuator at the same point,
    a 330 mm link to the spherical joint. Platform sockets at radius 410 mm.
    The choices behind the restored signs are in ``docs/modules.md``.
    """
    legs = []
    for i, az in enumerate((120.0, 0.0, 240.0)):
        parts: list[dict[str, Any]] = [
            {"type": "link", "length": 90.0, "along": "+x"},
            {"type": "connector", "rotations": [["y", -90]]},
            {"type": "revolute-actuator", "axis": "+z", "limits": [-math.pi, math.pi]},
            {"type": "link", "length": 330.0, "along": "+x"},
            {"type": "connector", "rotations": [["y", 90], ["z", 180]]},
            {"type": "roll", "axis": "+z", "limits": [-math.pi, math.pi]},
            {"type": "connector", "rotations": [["x", 90], ["z", -90]]},
            {"type": "revolute-actuator", "axis": "+z", "limits": [-math.pi, math.pi]},
            {"type": "link", "length": 330.0, "along": "+x"},
            {"type": "spherical"},
        ]
        legs.append(_rrrs_leg(f"leg{i + 1}", az, 410.0, 80.0, parts))
    return _three_leg_assembly("thesis-4.4-workspace", legs, 410.0)
