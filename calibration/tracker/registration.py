"""The tracker frame K in the robot's world frame B0: registration T_{B0,K}.

A tracker measures in its own frame K; the session's tool poses are T_{B0,E}
(world frame B0 of the end-effector calibration, section 5.6). Either the user
gives ``T_{B0,K}`` (a registration done in the tracker's software on base
reference points), or it is estimated here from the poses themselves: the
least-squares rigid fit of the measured tool positions ``p_K`` onto the tool
positions the nominal model predicts, ``p_B0 = (T_{B0,B} T_{B,A} T_{A,E})`` at
the session's joint readings (:func:`predicted_tool_poses`).

The fit is :func:`kinematics.fk.rigid_fit` (the Kabsch/Umeyama problem
without scale, by Horn's quaternion method), the function the platform fit of
eqs. 4.22-4.25 already uses: scipy's ``Rotation.align_vectors`` solves the same
rotation problem but would need the centring and the translation written
around it. Positions only, because a tracker's positions (micrometres) are
far better than its orientations, and the orientations are then a check: the
rotation residual ``|log(R_pred^T R_{B0,K} R_K)|`` is reported, and a large one
means a wrong quaternion order or Euler convention. The Umeyama scale of the
same fit is reported too: far from 1 means wrong units.

The estimate takes the nominal model's errors into the registration (an
estimated T_{B0,K} absorbs the mean tool-position error), so the end-effector
calibration that follows identifies T_{B0,B} relative to the registered frame;
held-out sessions must use the same T_{B0,K} (pass it as given).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from scipy.spatial.transform import Rotation

from calibration.session import Session
from kinematics import se3
from kinematics.fk import forward_sensor, rigid_fit
from kinematics.robot import Robot
from kinematics.se3 import Array

__all__ = ["Registration", "estimate_registration", "given_registration", "predicted_tool_poses"]

#: An estimated registration warns when the Umeyama scale is outside this range (a unit
#: mix-up is a factor 25.4 or 1000; model errors on a small pose cloud move it by a few %).
SCALE_RANGE = (0.8, 1.25)
#: ... or when the RMS orientation residual exceeds this (rad, ~11 degrees).
ROTATION_TOL = 0.2
#: Relative second singular value of the centred positions below which they lie on a line.
LINE_TOL = 1e-6


@dataclass(frozen=True, eq=False)
class Registration:
    """T_{B0,K} and how well it fits.

    Attributes
    ----------
    T_world_tracker : array (4, 4)
        T_{B0,K}: the tracker frame in the world frame, mm.
    source : "given" or "estimated"
    rms_mm, max_mm : float
        RMS and largest position residual of the fit (estimated; 0 for given).
    rotation_rms_rad : float
        RMS orientation residual (rad) against the nominal prediction.
    scale : float
        Umeyama scale of the position fit (1 when the units are right).
    n_poses : int
        Poses the estimate used.
    warnings : list of str
    """

    T_world_tracker: Array
    source: Literal["given", "estimated"]
    rms_mm: float = 0.0
    max_mm: float = 0.0
    rotation_rms_rad: float = 0.0
    scale: float = 1.0
    n_poses: int = 0
    warnings: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, object]:
        """JSON-ready form (``parcal.registration/1``)."""
        return {
            "format": "parcal.registration/1",
            "T_world_tracker": np.asarray(self.T_world_tracker, dtype=float).tolist(),
            "source": self.source,
            "rms_mm": self.rms_mm,
            "max_mm": self.max_mm,
            "rotation_rms_rad": self.rotation_rms_rad,
            "scale": self.scale,
            "n_poses": self.n_poses,
            "warnings": list(self.warnings),
        }


def predicted_tool_poses(robot: Robot, session: Session) -> Array:
    """Tool poses T_{B0,E} (P, 4, 4) of ``robot`` at the session's poses (eq. 5.50).

    Platform poses from ``session.T_base_platform`` when given, else the sensor
    forward kinematics (:func:`kinematics.fk.forward_sensor`) of the joint readings.
    """
    if session.T_base_platform is not None:
        T_ba = np.asarray(session.T_base_platform, dtype=float)
    else:
        T_ba = np.asarray(forward_sensor(robot, session.q).T_base_platform, dtype=float)
    out: Array = robot.T_world_base @ T_ba @ robot.T_platform_tool
    return out


def given_registration(T_world_tracker: Array) -> Registration:
    """A registration the user gives; ValueError naming the problem if not a rigid transform."""
    T = np.asarray(T_world_tracker, dtype=float)
    if T.shape != (4, 4):
        raise ValueError(f"registration: shape {T.shape}, must be 4 x 4")
    problem = se3.check_transform(T, tol=1e-6)
    if problem is not None:
        raise ValueError(f"registration: {problem}")
    return Registration(T_world_tracker=T, source="given")


def estimate_registration(
    T_tracker_tool: Array,
    T_world_tool_predicted: Array,
    method: Literal["poses", "positions"] = "poses",
) -> Registration:
    """T_{B0,K} from measured (in K) and predicted (in B0) tool poses of the same poses.

    ``poses`` (default): the rotation is the chordal mean of ``R_pred R_K^T`` over the
    poses (the SVD projection of their sum onto SO(3)), the translation the mean of
    ``p_pred - R p_K``. ``positions``: the rigid fit of the positions alone
    (:func:`kinematics.fk.rigid_fit`). On a small pose cloud the positions fix the
    rotation poorly (a few mm of model error over 150 mm is ~0.05 rad), the
    orientations do not depend on the cloud's size; positions alone suit a device
    whose orientations are poor.

    Parameters
    ----------
    T_tracker_tool : array (P, 4, 4)
        Measured tool poses T_{K,E}, mm.
    T_world_tool_predicted : array (P, 4, 4)
        The nominal model's T_{B0,E} at the same poses (:func:`predicted_tool_poses`).
    method : "poses" or "positions"

    Raises
    ------
    ValueError
        Fewer than 3 poses, or (``positions``) tool positions on one line.
    """
    A = np.asarray(T_tracker_tool, dtype=float)
    B = np.asarray(T_world_tool_predicted, dtype=float)
    if A.shape != B.shape or A.ndim != 3 or A.shape[0] < 3:
        raise ValueError(
            f"registration: needs at least 3 measured poses, got {A.shape[0] if A.ndim else 0}"
        )
    if method not in ("poses", "positions"):
        raise ValueError(f"registration method {method!r}: must be poses or positions")
    x, y = A[:, :3, 3], B[:, :3, 3]
    xc, yc = x - x.mean(axis=0), y - y.mean(axis=0)
    if method == "positions":
        sv = np.linalg.svd(xc, compute_uv=False)
        if sv[0] <= 0 or sv[1] < LINE_TOL * sv[0]:
            raise ValueError("registration: the measured tool positions lie on one line")
        T, _rms = rigid_fit(x, y)
    else:
        U, _s, Vt = np.linalg.svd(np.einsum("pij,pkj->ik", B[:, :3, :3], A[:, :3, :3]))
        D = np.diag([1.0, 1.0, float(np.sign(np.linalg.det(U @ Vt)))])
        T = np.eye(4)
        T[:3, :3] = U @ D @ Vt
        T[:3, 3] = (y - x @ T[:3, :3].T).mean(axis=0)
    return _assess(T, A, B, xc, yc)


def _assess(T: Array, A: Array, B: Array, xc: Array, yc: Array) -> Registration:
    """The residuals, the Umeyama scale and the warnings of a registration T."""
    res = np.linalg.norm(se3.transform_points(T, A[:, :3, 3]) - B[:, :3, 3], axis=1)
    denom = float(np.sum(xc * xc))
    scale = float(np.sum(yc * (xc @ T[:3, :3].T)) / denom) if denom > 0 else 1.0
    dR = np.einsum("pji,jk,pkl->pil", B[:, :3, :3], T[:3, :3], A[:, :3, :3])
    rot = np.linalg.norm(Rotation.from_matrix(dR).as_rotvec(), axis=1)
    reg = Registration(
        T_world_tracker=T,
        source="estimated",
        rms_mm=float(np.sqrt(np.mean(res**2))),
        max_mm=float(res.max()),
        rotation_rms_rad=float(np.sqrt(np.mean(rot**2))),
        scale=scale,
        n_poses=int(A.shape[0]),
    )
    if not SCALE_RANGE[0] <= scale <= SCALE_RANGE[1]:
        reg.warnings.append(
            f"the tracker positions fit the model with scale {scale:.4g}: are the units right?"
        )
    if reg.rotation_rms_rad > ROTATION_TOL:
        reg.warnings.append(
            f"orientations differ from the model by {reg.rotation_rms_rad:.3g} rad RMS after "
            "registration: is the quaternion order or the Euler convention right?"
        )
    return reg
