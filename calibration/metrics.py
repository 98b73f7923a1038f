"""Quality metrics of a robot model on measured data (eqs. 5.34, 5.49, 5.61, 5.62).

- Leg-end distance error (eq. 5.34): per pose and loop,
  ``| |p_{i+1} - p_i| - a_i |`` with p_i the leg ends computed by the model
  from ALL readings (commands and passive encoders) and ``a_i`` the model's
  leg-end distances (the identified ones when present); eq. 5.34 is the mean.
- Passive-joint residue (eq. 5.49): the passive angles the model predicts from
  the actuated values alone (numerical forward kinematics on the leg-end
  distance constraints, section 4.2.1, started from the readings) minus the
  encoder readings; eq. 5.49 is the RMS.
- Tool deviation (eqs. 5.61, 5.62): predicted ``T_{B0,E} = T_{B0,B} T_{B,A}
  T_{A,E}`` against the measured one. T_{B,A} is the session's known platform
  pose when given, otherwise the model's own: the least-squares rigid fit of
  the platform points onto the leg ends from all readings (eqs. 4.22-4.25).
  Position (eq. 5.62): ``|P_a - P_c|``. Orientation: the rotation angle
  ``|log(R_a R_c^T)^v|`` (rad) and, as eq. 5.61 is printed, the Frobenius
  norm of the skew-symmetric log, ``|log(R_a R_c^T)|_F = sqrt(2) x angle``
  (see ``shared/reference-robot/README.md``); both are reported.

Every metric is given as ``{"mean", "max", "rms"}`` over the poses (and legs
or joints). The platform fit is :func:`kinematics.fk.rigid_fit` (through
:func:`calibration.simulation.fit_platform`). The passive prediction of eq.
5.49 (:func:`predict_passive`) is a small batched Gauss-Newton iteration on
the analytic joint Jacobian of :mod:`calibration.error_model` rather than
:func:`kinematics.fk.forward`, because the two solve different problems
whenever it matters:

- it keeps to the branch of the readings: steps are capped at 0.5 rad,
  while ``fk.forward`` takes full Newton steps -- started 0.3 rad away from
  the closure it lands on another assembly mode for a few poses in 300
  (passive angles 2.8 rad apart, measured on the section 6.1 robot); on
  data near the closure both agree to 1e-15 rad;
- it closes the model's ring of leg-end distances ``a_i`` only (the ones the
  linear models identify, eq. 5.49), while ``fk.forward`` also closes the
  non-consecutive pairs with the platform-point distances (N > 3);
- a pose counts as solved when the ring closes to ``10 tol`` (no
  singularity rule: the residue is reported wherever the loops close).

:func:`calibration.linear.predict_passive` is not used either: it gives up on
poses whose residual stalls and clips each joint at 0.3 rad per step (made
for the inner loop of the identification), so far from the closure it fails
on other poses than this one.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calibration.error_model import joint_jacobian
from calibration.session import Session
from calibration.simulation import fit_platform
from kinematics import se3
from kinematics.robot import Robot
from kinematics.se3 import Array

__all__ = [
    "evaluate",
    "evaluate_before_after",
    "leg_end_distance_errors",
    "passive_residue",
    "platform_poses",
    "predict_passive",
    "summary",
    "tool_deviations",
]


def summary(x: ArrayLike) -> dict[str, float]:
    """``{"mean", "max", "rms"}`` of ``|x|`` over all finite entries (NaN if none)."""
    a = np.abs(np.asarray(x, dtype=float)).ravel()
    a = a[np.isfinite(a)]
    if a.size == 0:
        return {"mean": float("nan"), "max": float("nan"), "rms": float("nan")}
    return {
        "mean": float(a.mean()),
        "max": float(a.max()),
        "rms": float(np.sqrt(np.mean(a * a))),
    }


def _check_q(robot: Robot, q: ArrayLike, name: str = "q") -> Array:
    qa = np.asarray(q, dtype=float)
    if qa.ndim != 2 or qa.shape[1] != robot.n_joints:
        raise ValueError(f"{name}: shape {qa.shape}, must be (P, {robot.n_joints})")
    if not np.all(np.isfinite(qa)):
        raise ValueError(f"{name}: contains NaN or inf")
    return qa


def _pairs(n: int) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    i = np.arange(n)
    return i, (i + 1) % n


def leg_end_distance_errors(robot: Robot, q: ArrayLike) -> Array:
    """Signed leg-end distance errors ``|p_{i+1} - p_i| - a_i`` (eq. 5.34's terms).

    Parameters
    ----------
    q : array, shape (P, n_joints)
        All readings (actuated and passive), rad / mm.

    Returns
    -------
    e : array, shape (P, N), mm; loop i joins legs i and i+1 (mod N).
    """
    qa = _check_q(robot, q)
    p = robot.leg_end_positions(qa)
    i, j = _pairs(robot.n_legs)
    d = np.linalg.norm(p[:, j] - p[:, i], axis=-1)
    return d - np.asarray(robot.distances, dtype=float)


def predict_passive(
    robot: Robot, q: ArrayLike, tol: float = 1e-10, max_iter: int = 50
) -> tuple[Array, NDArray[np.bool_]]:
    """Passive joints that close the loops for the actuated values of ``q`` (section 4.2.1).

    Solves ``|p_{i+1}(q) - p_i(q)| = a_i`` (i = 1..N) for the passive joints
    by Gauss-Newton (least-squares steps), starting from the passive values
    in ``q`` (the readings), the actuated ones held fixed.

    Returns
    -------
    q_pred : array, shape (P, n_joints)
        ``q`` with the passive entries replaced; NaN where not converged.
    converged : array of bool, shape (P,)
    """
    # Not kinematics.fk.forward: capped steps keep the readings' branch, ring pairs
    # only, no singularity rule (see the module docstring for the measured difference).
    qa = _check_q(robot, q).copy()
    pas = np.asarray(robot.passive_mask, dtype=bool)
    a = np.asarray(robot.distances, dtype=float)
    i, j = _pairs(robot.n_legs)
    P = qa.shape[0]
    err = np.full(P, np.inf)
    for _ in range(max_iter):
        p, Jq = joint_jacobian(robot, qa)
        diff = p[:, j] - p[:, i]  # (P, N, 3)
        d = np.linalg.norm(diff, axis=-1)
        r = d - a
        err = np.abs(r).max(axis=1)
        todo = np.isfinite(err) & (err > tol)
        if not todo.any():
            break
        u = diff[todo] / d[todo][..., None]
        Jd = np.einsum("pnk,pnkj->pnj", u, Jq[todo][:, j] - Jq[todo][:, i])[..., pas]
        step = -np.einsum("pij,pj->pi", np.linalg.pinv(Jd), r[todo])
        big = np.abs(step).max(axis=-1, keepdims=True)
        step *= np.minimum(1.0, 0.5 / np.maximum(big, 1e-300))
        sub = qa[todo]
        sub[:, pas] += step
        qa[todo] = sub
    ok: NDArray[np.bool_] = np.isfinite(err) & (err <= 10 * tol)
    qa[np.ix_(~ok, pas)] = np.nan
    return qa, ok


def passive_residue(robot: Robot, q: ArrayLike) -> tuple[Array, NDArray[np.bool_]]:
    """Measured minus predicted passive joint values (eq. 5.49's terms).

    Returns
    -------
    dq : array, shape (P, n_passive)
        rad (revolute, wrapped to (-pi, pi]) or mm; NaN where the FK failed.
    converged : array of bool, shape (P,)
    """
    qa = _check_q(robot, q)
    q_pred, ok = predict_passive(robot, qa)
    pas = np.asarray(robot.passive_mask, dtype=bool)
    d = qa[:, pas] - q_pred[:, pas]
    rev = np.asarray(robot.revolute_mask, dtype=bool)[pas]
    d[:, rev] = (d[:, rev] + np.pi) % (2 * np.pi) - np.pi
    return d, ok


def platform_poses(robot: Robot, session: Session) -> Array:
    """T_{B,A} per pose: the session's known poses, else the rigid fit of the
    platform points onto the model's leg ends (eqs. 4.22-4.25): (P, 4, 4)."""
    if session.T_base_platform is not None:
        return np.asarray(session.T_base_platform, dtype=float)
    q = _check_q(robot, session.q, "session.q")
    return fit_platform(robot, robot.leg_end_positions(q))


def tool_deviations(robot: Robot, session: Session) -> dict[str, Array]:
    """Per-pose deviation of the predicted tool pose from the measured one (eqs. 5.61, 5.62).

    Returns
    -------
    dict of arrays, shape (P,)
        ``position_mm`` = |P_a - P_c| (eq. 5.62), ``orientation_rad`` = rotation
        angle of R_a R_c^T, ``orientation_frobenius`` = |log(R_a R_c^T)|_F
        (eq. 5.61 as printed, sqrt(2) x the angle).
    """
    if session.T_world_tool is None:
        raise ValueError("session.T_world_tool: missing (not an end-effector session)")
    Ta = np.asarray(session.T_world_tool, dtype=float)
    if Ta.shape != (session.n_poses, 4, 4):
        raise ValueError(
            f"session.T_world_tool: shape {Ta.shape}, must be ({session.n_poses}, 4, 4)"
        )
    Tc = robot.T_world_base @ platform_poses(robot, session) @ robot.T_platform_tool
    pos = np.linalg.norm(Ta[:, :3, 3] - Tc[:, :3, 3], axis=-1)
    w = se3.log_so3(Ta[:, :3, :3] @ np.swapaxes(Tc[:, :3, :3], -1, -2))
    ang = np.linalg.norm(w, axis=-1)
    frob = np.linalg.norm(se3.hat3(w), axis=(-2, -1))
    return {"position_mm": pos, "orientation_rad": ang, "orientation_frobenius": frob}


def evaluate(
    robot: Robot, sessions: Sequence[Session], *, per_pose: bool = False
) -> dict[str, Any]:
    """All metrics of ``robot`` on ``sessions`` (concatenated), as ``{"mean", "max", "rms"}``.

    Keys: ``n_poses``; ``leg_end_distance_error_mm`` (eq. 5.34 = its mean);
    ``passive_residue`` (eq. 5.49 = its rms; rad for revolute joints) with
    ``passive_fk_failures`` (poses where the FK did not converge, left out);
    and, when there are end-effector sessions, ``tool_position_deviation_mm``
    (eq. 5.62 = its mean), ``tool_orientation_deviation_rad`` (angle) and
    ``tool_orientation_deviation_frobenius`` (eq. 5.61 as printed).
    With ``per_pose=True`` a ``per_pose`` entry holds the per-pose values as lists.

    Raises
    ------
    ValueError
        With the path of the offending session field (``sessions[k].q``).
    """
    if len(sessions) == 0:
        raise ValueError("sessions: at least one session is needed")
    qs = []
    for k, s in enumerate(sessions):
        qs.append(_check_q(robot, s.q, f"sessions[{k}].q"))
    q = np.concatenate(qs)
    out: dict[str, Any] = {"n_poses": int(q.shape[0])}
    e = leg_end_distance_errors(robot, q)
    out["leg_end_distance_error_mm"] = summary(e)
    pp: dict[str, Any] = {"leg_end_distance_error_mm": np.abs(e).mean(axis=1).tolist()}
    if robot.passive_mask.any():
        dq, ok = passive_residue(robot, q)
        out["passive_residue"] = summary(dq[ok])
        out["passive_fk_failures"] = int((~ok).sum())
        pp["passive_residue"] = np.sqrt(np.mean(dq * dq, axis=1)).tolist()
    ee = [(k, s) for k, s in enumerate(sessions) if s.T_world_tool is not None]
    if ee:
        parts: dict[str, list[Array]] = {}
        for k, s in ee:
            try:
                dev = tool_deviations(robot, s)
            except ValueError as exc:
                raise ValueError(f"sessions[{k}].{str(exc).removeprefix('session.')}") from None
            for name, v in dev.items():
                parts.setdefault(name, []).append(v)
        dev_all = {name: np.concatenate(v) for name, v in parts.items()}
        out["tool_position_deviation_mm"] = summary(dev_all["position_mm"])
        out["tool_orientation_deviation_rad"] = summary(dev_all["orientation_rad"])
        out["tool_orientation_deviation_frobenius"] = summary(dev_all["orientation_frobenius"])
        pp["tool_position_deviation_mm"] = dev_all["position_mm"].tolist()
        pp["tool_orientation_deviation_rad"] = dev_all["orientation_rad"].tolist()
    if per_pose:
        out["per_pose"] = pp
    return out


def evaluate_before_after(
    nominal: Robot, calibrated: Robot, sessions: Sequence[Session]
) -> dict[str, Any]:
    """``{"before": evaluate(nominal, ...), "after": evaluate(calibrated, ...)}``."""
    return {"before": evaluate(nominal, sessions), "after": evaluate(calibrated, sessions)}
