"""The dyad (local POE) model of a modular parallel robot (chapters 3-4).

A robot has N >= 3 legs. Leg i is an ordered chain of dyads, base to
platform; dyad j holds ``T0 = T_{i(j-1),ij}(0)`` (eq. 4.2), a unit twist
``s_ij = (v, w)`` in frame ij (eq. 4.3), whether the joint is actuated, and
optional joint limits. The joint transform is ``T0 @ exp(hat(s) q)`` (eq. 4.1).
Each leg ends in a spherical joint whose centre is ``leg_end`` = p'_i in the
frame of the last dyad; the same centre is ``platform_points[i]`` = p''_i in
the platform frame A. ``T_world_base`` is T_{B0,B}, ``T_platform_tool`` is
T_{A,E} (Fig. 5.6).

Joint values of a robot are one flat vector per pose, shape (..., n_joints),
ordered leg by leg and dyad by dyad; :meth:`Robot.leg_slice` gives leg i's
part and :meth:`Robot.flatten_q` / :meth:`Robot.nest_q` convert from and to
the nested ``[leg][dyad]`` lists of the exchange formats.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from functools import cached_property
from typing import Any

import numpy as np
from numpy.typing import NDArray

from kinematics import se3
from kinematics.se3 import Array

BoolArray = NDArray[np.bool_]

ROBOT_FORMAT = "parcal.robot/1"


@dataclass(frozen=True, eq=False)
class Dyad:
    """One joint and the link before it (Fig. 4.1).

    Attributes
    ----------
    T0 : array, shape (4, 4)
        Initial pose of this dyad's frame in the previous frame (eq. 4.2), mm.
    twist : array, shape (6,)
        Unit joint twist ``(v, w)`` in this dyad's frame (eq. 4.3).
    actuated : bool
        True if the joint value is commanded, False if it is a passive joint
        whose encoder reading is measured.
    limits : (lo, hi) or None
        Joint limits in rad (revolute) or mm (prismatic).
    """

    T0: Array
    twist: Array
    actuated: bool
    limits: tuple[float, float] | None = None

    @property
    def revolute(self) -> bool:
        """True for a revolute joint (w != 0), False for a prismatic one."""
        return bool(np.linalg.norm(self.twist[3:]) > 0.5)


@dataclass(frozen=True, eq=False)
class Leg:
    """A serial chain of dyads ending in a spherical joint at ``leg_end`` (p'_i, mm)."""

    dyads: tuple[Dyad, ...]
    leg_end: Array
    name: str = ""

    @cached_property
    def T0s(self) -> Array:
        """Stacked initial poses, shape (n_dyads, 4, 4)."""
        return np.stack([d.T0 for d in self.dyads])

    @cached_property
    def twists(self) -> Array:
        """Stacked twists, shape (n_dyads, 6)."""
        return np.stack([d.twist for d in self.dyads])


@dataclass(frozen=True, eq=False)
class Robot:
    """A parallel robot in local POE form.

    Attributes
    ----------
    legs : tuple of Leg, N >= 3
    platform_points : array, shape (N, 3)
        Sphere centres p''_i in the platform frame A, mm.
    T_world_base : array, shape (4, 4)
        T_{B0,B}, the robot base frame B in the world (measurement) frame B0.
    T_platform_tool : array, shape (4, 4)
        T_{A,E}, the tool frame E in the platform frame A.
    leg_end_distances : array, shape (N,) or None
        Distances between consecutive leg ends (1-2, 2-3, ..., N-1), mm;
        identified by linear model (i), otherwise derived from the platform points.
    name : str
    meta : dict
        Free-form extra information (module assembly, provenance); not part
        of the kinematics.
    """

    legs: tuple[Leg, ...]
    platform_points: Array
    T_world_base: Array = field(default_factory=lambda: np.eye(4))
    T_platform_tool: Array = field(default_factory=lambda: np.eye(4))
    leg_end_distances: Array | None = None
    name: str = ""
    meta: dict[str, Any] = field(default_factory=dict)

    # ------------------------------------------------------------------ layout
    @property
    def n_legs(self) -> int:
        return len(self.legs)

    @cached_property
    def leg_sizes(self) -> tuple[int, ...]:
        return tuple(len(leg.dyads) for leg in self.legs)

    @cached_property
    def n_joints(self) -> int:
        return sum(self.leg_sizes)

    @cached_property
    def _offsets(self) -> tuple[int, ...]:
        return tuple(int(x) for x in np.concatenate([[0], np.cumsum(self.leg_sizes)]))

    def leg_slice(self, i: int) -> slice:
        """Slice of leg i's joints in the flat joint vector."""
        return slice(self._offsets[i], self._offsets[i + 1])

    @cached_property
    def actuated_mask(self) -> BoolArray:
        """Boolean mask over the flat joint vector, shape (n_joints,)."""
        return np.array([d.actuated for leg in self.legs for d in leg.dyads], dtype=bool)

    @cached_property
    def passive_mask(self) -> BoolArray:
        return np.logical_not(self.actuated_mask)

    @cached_property
    def revolute_mask(self) -> BoolArray:
        return np.array([d.revolute for leg in self.legs for d in leg.dyads], dtype=bool)

    @cached_property
    def limits(self) -> Array:
        """Joint limits, shape (n_joints, 2); +-inf where none are given."""
        out = np.empty((self.n_joints, 2))
        k = 0
        for leg in self.legs:
            for d in leg.dyads:
                out[k] = d.limits if d.limits is not None else (-np.inf, np.inf)
                k += 1
        return out

    def flatten_q(self, nested: Any) -> Array:
        """``[pose][leg][dyad]`` (or one pose ``[leg][dyad]``) -> (P, n_joints) or (n_joints,)."""
        if len(nested) == 0:
            return np.zeros((0, self.n_joints))
        first = nested[0]
        single = len(first) > 0 and np.ndim(first[0]) == 0
        poses = [nested] if single else list(nested)
        flat = np.array(
            [[float(x) for leg in pose for x in leg] for pose in poses], dtype=float
        ).reshape(len(poses), -1)
        return flat[0] if single else flat

    def nest_q(self, q: Array) -> list[Any]:
        """Inverse of :meth:`flatten_q`: (P, n_joints) -> nested lists of floats."""
        q = np.asarray(q, dtype=float)
        if q.ndim == 1:
            return [q[self.leg_slice(i)].tolist() for i in range(self.n_legs)]
        return [self.nest_q(row) for row in q]

    # ------------------------------------------------------------- kinematics
    def leg_chain(self, i: int, q_leg: Array) -> Array:
        """Frames of leg i's dyads in B (eq. 4.7), batched.

        Parameters
        ----------
        i : int
            Leg index.
        q_leg : array, shape (..., n_i)
            Joint values of leg i.

        Returns
        -------
        T : array, shape (..., n_i, 4, 4)
            ``T[..., j]`` = T_{B,ij}(q), the pose of dyad j's frame in B.
        """
        leg = self.legs[i]
        q_leg = np.asarray(q_leg, dtype=float)
        local = leg.T0s @ se3.exp(leg.twists * q_leg[..., None])  # (..., n_i, 4, 4)
        out = np.empty_like(local)
        acc = local[..., 0, :, :]
        out[..., 0, :, :] = acc
        for j in range(1, local.shape[-3]):
            acc = acc @ local[..., j, :, :]
            out[..., j, :, :] = acc
        return out

    def leg_end_position(self, i: int, q_leg: Array) -> Array:
        """Leg end p_i in B (eq. 4.8): (..., n_i) -> (..., 3)."""
        T = self.leg_chain(i, q_leg)[..., -1, :, :]
        return se3.transform_points(T, self.legs[i].leg_end)

    def leg_end_positions(self, q: Array) -> Array:
        """All leg ends in B: q (..., n_joints) -> (..., N, 3)."""
        q = np.asarray(q, dtype=float)
        return np.stack(
            [self.leg_end_position(i, q[..., self.leg_slice(i)]) for i in range(self.n_legs)],
            axis=-2,
        )

    @cached_property
    def platform_distances(self) -> Array:
        """Consecutive distances |p''_{i+1} - p''_i| (1-2, ..., N-1), shape (N,)."""
        P = self.platform_points
        return np.linalg.norm(np.roll(P, -1, axis=0) - P, axis=1)

    @property
    def distances(self) -> Array:
        """Leg-end distances a_i: the identified ones when present, else from the platform."""
        if self.leg_end_distances is not None:
            return np.asarray(self.leg_end_distances, dtype=float)
        return self.platform_distances

    # ------------------------------------------------------------ conversion
    def replace(self, **changes: Any) -> Robot:
        """A copy with some fields replaced (cached properties recomputed)."""
        return replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """The robot as a ``parcal.robot/1`` document (floats at full precision)."""
        legs = []
        for k, leg in enumerate(self.legs):
            dyads = []
            for d in leg.dyads:
                dd: dict[str, Any] = {
                    "T0": _mat(d.T0),
                    "twist": [float(x) for x in d.twist],
                    "actuated": bool(d.actuated),
                }
                if d.limits is not None:
                    dd["limits"] = [float(d.limits[0]), float(d.limits[1])]
                dyads.append(dd)
            legs.append(
                {
                    "name": leg.name or f"leg{k + 1}",
                    "dyads": dyads,
                    "leg_end": [float(x) for x in leg.leg_end],
                }
            )
        doc: dict[str, Any] = {
            "format": ROBOT_FORMAT,
            "name": self.name,
            "units": {"length": "mm", "angle": "rad"},
            "legs": legs,
            "platform_points": [[float(x) for x in p] for p in self.platform_points],
        }
        if self.leg_end_distances is not None:
            doc["leg_end_distances"] = [float(x) for x in self.leg_end_distances]
        doc["T_world_base"] = _mat(self.T_world_base)
        doc["T_platform_tool"] = _mat(self.T_platform_tool)
        return doc

    @classmethod
    def from_dict(cls, doc: dict[str, Any]) -> Robot:
        """Build a robot from a ``parcal.robot/1`` document.

        Assumes a structurally valid document: use
        :func:`kinematics.validation.validate_robot_document` (or
        :func:`kinematics.io.load_robot`) on untrusted input first.
        """
        legs = []
        for k, ld in enumerate(doc["legs"]):
            dyads = tuple(
                Dyad(
                    T0=np.array(dd["T0"], dtype=float),
                    twist=np.array(dd["twist"], dtype=float),
                    actuated=bool(dd["actuated"]),
                    limits=(
                        (float(dd["limits"][0]), float(dd["limits"][1]))
                        if dd.get("limits") is not None
                        else None
                    ),
                )
                for dd in ld["dyads"]
            )
            legs.append(
                Leg(
                    dyads=dyads,
                    leg_end=np.array(ld["leg_end"], dtype=float),
                    name=str(ld.get("name", f"leg{k + 1}")),
                )
            )
        led = doc.get("leg_end_distances")
        return cls(
            legs=tuple(legs),
            platform_points=np.array(doc["platform_points"], dtype=float),
            T_world_base=np.array(doc.get("T_world_base", np.eye(4)), dtype=float),
            T_platform_tool=np.array(doc.get("T_platform_tool", np.eye(4)), dtype=float),
            leg_end_distances=None if led is None else np.array(led, dtype=float),
            name=str(doc.get("name", "")),
        )


def _mat(T: Array) -> list[list[float]]:
    return [[float(x) for x in row] for row in np.asarray(T)]


def stack_T0(robot: Robot) -> list[Array]:
    """Per leg, the stacked T0 frames, shape (n_i, 4, 4) each."""
    return [leg.T0s for leg in robot.legs]


def with_T0(robot: Robot, T0s: Sequence[Array]) -> Robot:
    """A copy of ``robot`` whose dyad frames are replaced by ``T0s[i][j]`` (4, 4)."""
    legs = tuple(
        replace(
            leg, dyads=tuple(replace(d, T0=np.array(T0s[i][j])) for j, d in enumerate(leg.dyads))
        )
        for i, leg in enumerate(robot.legs)
    )
    return robot.replace(legs=legs)
