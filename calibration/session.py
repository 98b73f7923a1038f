"""Measurement sessions (``parcal.session/1``) as arrays.

A session holds, per pose, the joint readings (actuated: commanded values;
passive: encoder readings) and, for end-effector sessions, the measured tool
pose T_{B0,E}; optionally platform poses T_{B,A} known by other means
(section 6.1.4).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from kinematics.robot import Robot
from kinematics.se3 import Array

SESSION_FORMAT = "parcal.session/1"
SessionKind = Literal["self-calibration", "end-effector"]


@dataclass(frozen=True, eq=False)
class Session:
    """One measurement session.

    Attributes
    ----------
    kind : "self-calibration" or "end-effector"
    q : array, shape (P, n_joints)
        Flat joint readings per pose (see :class:`kinematics.robot.Robot`), rad / mm.
    T_world_tool : array, shape (P, 4, 4) or None
        Measured tool poses T_{B0,E} (end-effector sessions).
    T_base_platform : array, shape (P, 4, 4) or None
        Known platform poses T_{B,A}, optional.
    robot : str
        Name of the robot the session was taken on.
    meta : dict
        Provenance and anything else that is not measurement data.
    """

    kind: SessionKind
    q: Array
    T_world_tool: Array | None = None
    T_base_platform: Array | None = None
    robot: str = ""
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def n_poses(self) -> int:
        return int(self.q.shape[0])

    def subset(self, idx: Any) -> Session:
        """The session restricted to poses ``idx`` (indices or boolean mask)."""
        return Session(
            kind=self.kind,
            q=self.q[idx],
            T_world_tool=None if self.T_world_tool is None else self.T_world_tool[idx],
            T_base_platform=None if self.T_base_platform is None else self.T_base_platform[idx],
            robot=self.robot,
            meta=dict(self.meta),
        )

    def to_dict(self, robot: Robot) -> dict[str, Any]:
        """The session as a ``parcal.session/1`` document (nested ``[pose][leg][dyad]``)."""
        doc: dict[str, Any] = {
            "format": SESSION_FORMAT,
            "kind": self.kind,
            "robot": self.robot or robot.name,
            "units": {"length": "mm", "angle": "rad"},
            "joint_values": robot.nest_q(self.q),
        }
        if self.T_world_tool is not None:
            doc["T_world_tool"] = np.asarray(self.T_world_tool, dtype=float).tolist()
        if self.T_base_platform is not None:
            doc["T_base_platform"] = np.asarray(self.T_base_platform, dtype=float).tolist()
        return doc

    @classmethod
    def from_dict(cls, doc: dict[str, Any], robot: Robot) -> Session:
        """Build from a structurally valid ``parcal.session/1`` document.

        Validate untrusted input first with
        :func:`kinematics.validation.validate_session_document`.
        """
        q = robot.flatten_q(doc["joint_values"])
        q = np.atleast_2d(q)
        twt = doc.get("T_world_tool")
        tbp = doc.get("T_base_platform")
        return cls(
            kind=doc["kind"],
            q=q,
            T_world_tool=None if twt is None else np.array(twt, dtype=float),
            T_base_platform=None if tbp is None else np.array(tbp, dtype=float),
            robot=str(doc.get("robot", "")),
        )
