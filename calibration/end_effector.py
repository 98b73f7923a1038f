"""End-effector calibration: T_{B0,B} and T_{A,E} (section 5.6, eqs. 5.50-5.62).

With the platform poses ``T_{B,A}`` of a self-calibrated robot known, the tool
pose is ``T_{B0,E} = T_{B0,B} T_{B,A} T_{A,E}`` (eq. 5.50). The errors are
left-multiplied twists ``dt_{B0,B}`` (in B0) and ``dt_{A,E}`` (in A),
``T <- exp(hat(dt)) T`` (eq. 5.58). Linearising (eqs. 5.52-5.54) gives per pose

    Y = log(T^a_{B0,E} T_{B0,E}^-1)^vee = [I, Ad(T_{B0,A})] (dt_{B0,B}, dt_{A,E})

(eq. 5.55), stacked over the poses (eq. 5.56) and solved by linear least
squares (eq. 5.57); the estimate is applied (eq. 5.58) and the step repeated
until ``|X|`` vanishes (Fig. 5.7). The identified errors are
``log(T_c T_n^-1)`` (eq. 5.59); the quality measures are the mean orientation
deviation ``|log(R_a R_c^T)^|_F`` (eq. 5.61, the Frobenius norm of the
skew-symmetric log, i.e. sqrt(2) x the rotation angle) and the mean position
deviation ``|P_a - P_c|`` (eq. 5.62).

Platform poses come from ``session.T_base_platform`` when given (the setting
of section 6.1.4), else from the session's joint readings through the
robot's sensor forward kinematics (``kinematics.fk.forward_sensor``, the
rigid fit of the platform points onto the leg ends, eqs. 4.22-4.25).

The 12 x 12 linear least-squares solve is numpy's (LAPACK); the loop itself is
a few lines and written out because it is the thesis's algorithm.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from calibration import api, checks
from calibration.api import CalibrationError, CalibrationResult, ProgressCallback, ProgressEvent
from calibration.gauge import flag_outliers
from calibration.session import Session
from kinematics import se3
from kinematics.fk import forward_sensor
from kinematics.robot import Robot
from kinematics.se3 import Array

METHOD = "end-effector"
POS_METRIC = "position_deviation_mm"
ROT_METRIC = "orientation_deviation"

_DEFAULTS: dict[str, Any] = {
    "max_iterations": 30,
    "tol": 1e-12,  # stop when |X| (mm / rad mixed, as eq. 5.57) is below this
    "rank_tol": 1e-10,  # relative singular value of the stacked J below which data are degenerate
    "outlier_k": 5.0,  # MAD rule on the per-pose deviations; 0 disables
    "outlier_min_mm": 1e-6,
    "outlier_min_rad": 1e-9,
    "remove_outliers": True,
    "min_poses": 3,  # the thesis's lower bound (section 6.1.4)
    "max_fit_residual_mm": 0.5,  # warn when forward_sensor's platform fit is worse
    "validation": None,  # optional list of Session for held-out metrics
    # noise of the measured tool poses per twist component of eq. 6.1 (mm, rad): when both
    # are given every row of eq. 5.56 is divided by its sigma (weighted least squares, the
    # maximum-likelihood estimate for that noise); None: eq. 5.57 as the thesis, unweighted
    "sigma_position_mm": None,
    "sigma_orientation_rad": None,
}


# ---------------------------------------------------------------------- log
def _log_fast(T: Array) -> Array:
    """SE(3) log (..., 4, 4) -> (..., 6), as :func:`kinematics.se3.log`, faster for the loop.

    The rotation angle is ``atan2(|vee(R - R^T)| / 2, (tr R - 1) / 2)`` (accurate at
    small angles, unlike ``arccos``); beyond 3 rad it falls back to ``se3.log``
    (scipy's quaternion route), which is robust at a half turn. This avoids
    building scipy ``Rotation`` objects in every iteration (a third of the time).
    """
    R = T[..., :3, :3]
    sv = se3.vee3(R)  # = sin(theta) * axis
    sn = np.linalg.norm(sv, axis=-1)
    c = 0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0)
    theta = np.arctan2(sn, c)
    if theta.size and float(theta.max()) > 3.0:
        return se3.log(T)
    k = np.where(sn > 0, theta / np.where(sn > 0, sn, 1.0), 1.0)
    w = k[..., None] * sv
    small = theta < 1e-4
    t = np.where(small, 1.0, theta)
    # V^-1 = I - W/2 + D W^2, D = (1 - (t/2) cot(t/2)) / t^2 (-> 1/12 at 0)
    D = np.where(small, 1.0 / 12.0 + theta**2 / 720.0, (1.0 - 0.5 * t / np.tan(0.5 * t)) / (t * t))
    W = se3.hat3(w)
    p = T[..., :3, 3]
    v = p - 0.5 * np.einsum("...ij,...j->...i", W, p)
    v = v + D[..., None] * np.einsum("...ij,...j->...i", W @ W, p)
    return np.concatenate([v, w], axis=-1)


# -------------------------------------------------------------------- metrics
def deviations(T_measured: Array, T_model: Array) -> tuple[Array, Array]:
    """Per-pose orientation and position deviations (eqs. 5.61, 5.62 before the mean).

    Parameters
    ----------
    T_measured, T_model : array, shape (P, 4, 4)

    Returns
    -------
    rot : array, shape (P,)
        ``|log(R_a R_c^T)^|_F`` = sqrt(2) x rotation angle, rad.
    pos : array, shape (P,)
        ``|P_a - P_c|``, mm.
    """
    Ra = T_measured[..., :3, :3]
    Rc = T_model[..., :3, :3]
    rot = np.sqrt(2.0) * _angle(Ra @ np.swapaxes(Rc, -1, -2))
    pos = np.linalg.norm(T_measured[..., :3, 3] - T_model[..., :3, 3], axis=-1)
    return rot, pos


def _angle(R: Array) -> Array:
    """Rotation angle in [0, pi] of rotation matrices (..., 3, 3): |log(R)^vee|.

    ``atan2(|vee(R - R^T)| / 2, (tr R - 1) / 2)``: accurate at every angle (no
    ``arccos``), without building scipy ``Rotation`` objects.
    """
    sn = np.linalg.norm(se3.vee3(R), axis=-1)  # vee3 = vee((R - R^T) / 2) = sin(theta) axis
    c = 0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0)
    return np.asarray(np.arctan2(sn, c))


def mean_deviations(T_measured: Array, T_model: Array) -> dict[str, float]:
    """``{"orientation_deviation": eq. 5.61 (rad), "position_deviation_mm": eq. 5.62}``."""
    rot, pos = deviations(T_measured, T_model)
    return {ROT_METRIC: float(np.mean(rot)), POS_METRIC: float(np.mean(pos))}


# ------------------------------------------------------------ platform poses
def platform_poses(robot: Robot, q: Array) -> tuple[Array, Array]:
    """T_{B,A} from all joint readings (P, n_joints) -> (P, 4, 4), and the fit residual (P,).

    :func:`kinematics.fk.forward_sensor`: leg ends by eq. 4.8, then the
    least-squares rigid fit of the platform points p''_i (eqs. 4.22-4.25). The
    RMS fit residual (mm) is ~0 for a self-calibrated robot: a large one means the
    legs are not calibrated and the end-effector fit will absorb leg errors.
    """
    fk = forward_sensor(robot, q)
    return np.asarray(fk.T_base_platform, dtype=float), np.asarray(fk.fit_residual, dtype=float)


# ------------------------------------------------------------------ checking
def _options(options: dict[str, Any]) -> dict[str, Any]:
    opt = checks.merge_options(options, _DEFAULTS)
    for key in ("tol", "rank_tol", "max_fit_residual_mm"):
        checks.positive_number(opt, key)
    for key in ("outlier_k", "outlier_min_mm", "outlier_min_rad"):
        checks.non_negative_number(opt, key)
    for key in ("max_iterations", "min_poses"):
        checks.positive_int(opt, key)
    given = [opt[k] is not None for k in ("sigma_position_mm", "sigma_orientation_rad")]
    if any(given):
        for key in ("sigma_position_mm", "sigma_orientation_rad"):
            if opt[key] is None:
                raise CalibrationError(
                    "give both sigma_position_mm and sigma_orientation_rad, or neither",
                    field=f"options.{key}",
                )
            checks.positive_number(opt, key)
    return opt


def _weights(opt: dict[str, Any]) -> Array | None:
    """Row weights (6,) ``1 / sigma`` of the twist components (v: mm, w: rad), or None."""
    if opt["sigma_position_mm"] is None:
        return None
    sp, sr = float(opt["sigma_position_mm"]), float(opt["sigma_orientation_rad"])
    return np.array([1 / sp] * 3 + [1 / sr] * 3)


def _check_transforms(T: Any, P: int, fld: str) -> Array:
    A = np.asarray(T, dtype=float)
    if A.shape != (P, 4, 4):
        raise CalibrationError(f"shape {tuple(A.shape)}, must be ({P}, 4, 4)", field=fld)
    finite = np.all(np.isfinite(A), axis=(1, 2))
    if not np.all(finite):
        k = int(np.flatnonzero(~finite)[0])
        raise CalibrationError("contains NaN or inf", field=f"{fld}[{k}]")
    ortho, det = se3.rotation_error(A[:, :3, :3])
    last = np.abs(A[:, 3] - np.array([0.0, 0.0, 0.0, 1.0])).max(axis=1)
    bad = (ortho > 1e-6) | (det < 0) | (last > 1e-9)
    if np.any(bad):
        k = int(np.flatnonzero(bad)[0])
        reason = se3.check_transform(A[k], tol=1e-6) or "not a rigid transform"
        raise CalibrationError(reason, field=f"{fld}[{k}]")
    return A


def collect(
    robot: Robot, sessions: Sequence[Session], name: str = "sessions"
) -> tuple[Array, Array, Array]:
    """Platform poses T_{B,A} and measured tool poses T_{B0,E} of all sessions.

    Returns ``(T_base_platform (P, 4, 4), T_world_tool (P, 4, 4), fit_residual (M,))``
    where ``fit_residual`` (mm) covers the poses computed by
    :func:`platform_poses` (M = 0 when every session gives its platform poses); raises
    :class:`CalibrationError` naming the field on bad input.
    """
    checks.require_sessions(sessions, name)
    tbp, twt, fits = [], [], []
    for s, sess in enumerate(sessions):
        base = f"{name}[{s}]"
        q = np.asarray(sess.q, dtype=float)
        P = int(q.shape[0]) if q.ndim >= 1 else 0
        if sess.T_world_tool is None:
            raise CalibrationError(
                "missing: end-effector calibration needs the measured tool poses T_{B0,E}",
                field=f"{base}.T_world_tool",
            )
        if sess.T_base_platform is not None:
            P = int(np.asarray(sess.T_base_platform).shape[0])
            T_ba = _check_transforms(sess.T_base_platform, P, f"{base}.T_base_platform")
        else:
            q = checks.joint_matrix(robot, q, f"{base}.joint_values")
            T_ba, fit = platform_poses(robot, q)
            fits.append(fit)
            nonfinite = ~np.all(np.isfinite(T_ba), axis=(1, 2))
            if np.any(nonfinite):
                raise CalibrationError(
                    f"forward kinematics failed at pose {int(np.flatnonzero(nonfinite)[0])}",
                    field=f"{base}.joint_values",
                )
        tbp.append(T_ba)
        twt.append(_check_transforms(sess.T_world_tool, P, f"{base}.T_world_tool"))
    fit_all = np.concatenate(fits) if fits else np.zeros(0)
    return np.concatenate(tbp), np.concatenate(twt), fit_all


# -------------------------------------------------------------------- solver
def identify(
    T_world_base: Array,
    T_platform_tool: Array,
    T_base_platform: Array,
    T_world_tool: Array,
    *,
    max_iterations: int = 30,
    tol: float = 1e-12,
    rank_tol: float = 1e-10,
    weights: Array | None = None,
    progress: ProgressCallback | None = None,
    history: list[ProgressEvent] | None = None,
    start_iteration: int = 0,
) -> tuple[Array, Array, dict[str, Any]]:
    """Iterative linearised least squares of Fig. 5.7 (eqs. 5.54-5.58).

    Parameters
    ----------
    T_world_base, T_platform_tool : array, shape (4, 4)
        Initial T_{B0,B} and T_{A,E}.
    T_base_platform : array, shape (P, 4, 4)
        Platform poses T_{B,A}.
    T_world_tool : array, shape (P, 4, 4)
        Measured tool poses T^a_{B0,E}.
    max_iterations, tol, rank_tol : keyword-only
        Options of the method (``_DEFAULTS``).
    weights : array, shape (6,), keyword-only, optional
        ``1 / sigma`` of the twist components ``(v, w)`` of eq. 5.54: weighted least
        squares (rows of eq. 5.56 and ``Y`` scaled); None: eq. 5.57 unweighted.
    progress, history, start_iteration : keyword-only
        Progress reporting (:func:`calibration.api.report`).

    Returns
    -------
    T_world_base, T_platform_tool : array, shape (4, 4)
        Calibrated transforms.
    diagnostics : dict
        ``iterations``, ``status`` (converged / max_iterations), ``solver_message`` (why
        it stopped), ``rank``, ``singular_values``, ``condition_number``, ``step_norm``.
    """
    hist: list[ProgressEvent] = [] if history is None else history
    P = T_base_platform.shape[0]
    Twb = np.array(T_world_base, dtype=float)
    Tae = np.array(T_platform_tool, dtype=float)
    J = np.zeros((P, 6, 12))
    J[:, :, :6] = np.eye(6)
    status = "max_iterations"
    step = float("inf")
    sv: Array = np.zeros(12)
    it = 0
    for it in range(max_iterations):
        T_wa = Twb @ T_base_platform  # T_{B0,A}(q)
        T_pred = T_wa @ Tae
        Y = _log_fast(T_world_tool @ se3.inv(T_pred))  # eq. 5.54, (P, 6)
        _report(progress, hist, start_iteration + it, Y, T_world_tool, T_pred)
        J[:, :, 6:] = se3.adjoint(T_wa)
        X, sv = _solve(J, Y, weights, rank_tol)
        E = se3.exp(X.reshape(2, 6))  # eq. 5.58, both updates in one call
        Twb = E[0] @ Twb
        Tae = E[1] @ Tae
        step = float(np.linalg.norm(X))
        if not np.isfinite(step):
            raise CalibrationError("the identification diverged (non-finite step)", "result")
        if step < tol:
            status = "converged"
            break
    diag = _diagnostics(sv, it + 1, status, step, tol, max_iterations)
    return Twb, Tae, diag


def _diagnostics(
    sv: Array, iterations: int, status: str, step: float, tol: float, max_iterations: int
) -> dict[str, Any]:
    """``identify``'s diagnostics: the 12 singular values, the outcome and why it stopped."""
    return {
        "n_parameters": 12,
        "rank": 12,
        "singular_values": [float(s) for s in sv],
        "condition_number": float(sv[0] / sv[-1]) if sv[-1] > 0 else float("inf"),
        "iterations": iterations,
        "status": status,
        "solver_message": (
            f"step norm {step:.2g} below options.tol = {tol:g}"
            if status == "converged"
            else f"options.max_iterations = {max_iterations} reached, last step norm {step:.2g}"
        ),
        "step_norm": step,
    }


def _report(
    progress: ProgressCallback | None,
    hist: list[ProgressEvent],
    k: int,
    Y: Array,
    T_world_tool: Array,
    T_pred: Array,
) -> None:
    """Iteration ``k``'s mean position and rotation deviations (eqs. 5.61-5.62; the rotation
    from the same log ``Y`` (P, 6): its rotation part is log(R_a R_c^T))."""
    rot = np.sqrt(2.0) * np.linalg.norm(Y[:, 3:], axis=-1)
    pos = np.linalg.norm(T_world_tool[:, :3, 3] - T_pred[:, :3, 3], axis=-1)
    api.report(progress, hist, ProgressEvent(METHOD, k, POS_METRIC, float(np.mean(pos))))
    api.report(progress, hist, ProgressEvent(METHOD, k, ROT_METRIC, float(np.mean(rot))))


def _solve(J: Array, Y: Array, weights: Array | None, rank_tol: float) -> tuple[Array, Array]:
    """The least-squares step of eq. 5.57 (rows scaled by ``weights``, the ``1 / sigma`` of
    the twist components, where given) and the singular values; refuses a rank-deficient
    system. ``J`` (P, 6, 12), ``Y`` (P, 6); returns ``X`` (12,) and ``sv`` (12,)."""
    P = J.shape[0]
    if weights is None:
        Jt, Yt = J.reshape(6 * P, 12), Y.reshape(6 * P)
    else:
        Jt = (J * weights[None, :, None]).reshape(6 * P, 12)
        Yt = (Y * weights[None, :]).reshape(6 * P)
    X, _, rank, s_ = np.linalg.lstsq(Jt, Yt, rcond=None)  # eq. 5.57
    sv = np.asarray(s_, dtype=float)
    if rank < 12 or sv[-1] < rank_tol * sv[0]:
        raise CalibrationError(
            f"the poses determine only {int(np.sum(sv > rank_tol * sv[0]))} of the 12 "
            "parameters; use poses with different platform orientations",
            field="sessions",
        )
    return X, sv


def _flag(rot: Array, pos: Array, opt: dict[str, Any]) -> NDArray[np.intp]:
    """Poses flagged on either deviation by :func:`calibration.gauge.flag_outliers` (MAD)."""
    k = float(opt["outlier_k"])
    if k <= 0 or rot.size < 4:
        return np.zeros(0, dtype=np.intp)
    bad = flag_outliers(rot, k, float(opt["outlier_min_rad"])) | flag_outliers(
        pos, k, float(opt["outlier_min_mm"])
    )
    return np.flatnonzero(bad)


def _identified(robot: Robot, Twb: Array, Tae: Array) -> dict[str, Any]:
    """The identified errors as twists of the nominal transforms (eq. 5.59)."""
    dt = _log_fast(
        np.stack([Twb, Tae]) @ se3.inv(np.stack([robot.T_world_base, robot.T_platform_tool]))
    )
    return {"dt_world_base": dt[0].tolist(), "dt_platform_tool": dt[1].tolist()}  # eq. 5.59


def _add_platform_fit(diag: dict[str, Any], fit: Array, max_mm: float) -> None:
    """Record the platform-fit residuals (mm) in ``diag``; warn above ``max_mm``."""
    if not fit.size:
        return
    diag["platform_fit_residual_mm"] = {"mean": float(fit.mean()), "max": float(fit.max())}
    if float(fit.max()) > max_mm:
        # the robot's leg ends are not congruent with its platform points
        diag["warnings"].append(
            f"platform fit residual up to {float(fit.max()):.3g} mm: the robot does not "
            "look self-calibrated; T_{B0,B} and T_{A,E} will absorb leg errors"
        )


@api.register(METHOD)
@checks.single_threaded
def calibrate_end_effector(
    robot: Robot,
    sessions: Sequence[Session],
    options: dict[str, Any],
    progress: ProgressCallback | None,
) -> CalibrationResult:
    """The ``end-effector`` method (section 5.6): identify T_{B0,B} and T_{A,E}."""
    opt = _options(dict(options))
    T_ba, T_meas, fit = collect(robot, sessions)
    val = checks.validation_sessions(opt.pop("validation"))
    val_data = None if val is None else collect(robot, val, "options.validation")
    P = T_ba.shape[0]
    if opt["min_poses"] > P:
        raise CalibrationError(
            f"{P} poses; end-effector calibration needs at least {opt['min_poses']} "
            "(more than 10 with measurement noise, section 6.1.4)",
            field="sessions",
        )
    run = checks.Run(METHOD, robot)

    def solve(T_ba_: Array, T_meas_: Array, start: int) -> tuple[Array, Array, dict[str, Any]]:
        return identify(
            robot.T_world_base,
            robot.T_platform_tool,
            T_ba_,
            T_meas_,
            max_iterations=int(opt["max_iterations"]),
            tol=float(opt["tol"]),
            rank_tol=float(opt["rank_tol"]),
            weights=_weights(opt),
            progress=progress,
            history=run.history,
            start_iteration=start,
        )

    Twb, Tae, diag = solve(T_ba, T_meas, 0)
    rot, pos = deviations(T_meas, Twb @ T_ba @ Tae)
    outliers = _flag(rot, pos, opt)
    if outliers.size and opt["remove_outliers"]:
        keep = np.setdiff1d(np.arange(P), outliers)
        if keep.size < opt["min_poses"]:
            raise CalibrationError(
                f"{outliers.size} of {P} poses are outliers; too few are left", field="sessions"
            )
        n_it = diag["iterations"]
        Twb, Tae, diag = solve(T_ba[keep], T_meas[keep], n_it)
        diag["iterations"] += n_it
        rot, pos = deviations(T_meas, Twb @ T_ba @ Tae)
    run.identified()
    cal = robot.replace(T_world_base=Twb, T_platform_tool=Tae)

    def deviation_pair(T_ba_: Array, T_meas_: Array) -> tuple[dict[str, Any], dict[str, Any]]:
        nominal = robot.T_world_base @ T_ba_ @ robot.T_platform_tool
        return mean_deviations(T_meas_, nominal), mean_deviations(T_meas_, Twb @ T_ba_ @ Tae)

    # same layout as the self-calibration methods; the calibration poses' "after" are
    # the deviations just computed at the solution (all poses)
    before = mean_deviations(T_meas, robot.T_world_base @ T_ba @ robot.T_platform_tool)
    after = {ROT_METRIC: float(np.mean(rot)), POS_METRIC: float(np.mean(pos))}
    metrics = checks.before_after(
        (before, after),
        None if val_data is None else deviation_pair(val_data[0], val_data[1]),
    )
    diag["platform_poses"] = (
        "given" if all(s.T_base_platform is not None for s in sessions) else "forward_sensor"
    )
    w = _weights(opt)
    diag["weighting"] = (
        "none (eq. 5.57: mm and rad rows alike)"
        if w is None
        else f"1/sigma: {opt['sigma_position_mm']:g} mm, {opt['sigma_orientation_rad']:g} rad"
    )
    diag["warnings"] = []
    _add_platform_fit(diag, fit, float(opt["max_fit_residual_mm"]))
    return run.result(cal, metrics, diag, pos, outliers, _identified(robot, Twb, Tae))
