"""Integrated calibration: one estimation of every parameter (chapter 7's proposal).

The thesis calibrates in two stages: self-calibration (leg-end distances from
the joint readings, sections 5.3-5.5) fixes the legs, then end-effector
calibration (section 5.6) fixes T_{B0,B} and T_{A,E} with the legs held. The
first stage leaves scale and leg errors that the second one cannot see, so the
tool prediction stays several mm off under noise. Here all parameters are
estimated at once from all sessions, each residual weighted by its noise:

- parameters (:class:`calibration.error_model.ParameterLayout` with platform
  points, T_{B0,B} and T_{A,E}): dyad errors dt_ij (6 each, eq. 5.10), leg-end
  errors dp'_i, platform-point errors dp''_i, and the left-multiplied errors
  of T_{B0,B} and T_{A,E} (eq. 5.58): 84 for the section 6.1 robot;
- model of a pose: the actuated commands q_a are exact; the passive joints
  q_p and the platform pose T_{B,A} follow from the closure equations
  ``p_i(x, q_a, q_p) = T_{B,A} (p''_i + dp''_i)`` (3N equations, eq. 4.8
  against the platform; the numerical forward kinematics of section 4.2.1
  written on the platform points instead of the distances);
- residuals: every pose ``(q_p^meas - q_p(x)) / sigma_passive`` (the
  self-calibration information: 3 redundant readings per pose on the section
  6.1 robot); end-effector poses also ``Y = log(T^a_{B0,E} T_{B0,E}(x)^-1)``
  (eq. 5.54; linearised exactly with the inverse right Jacobian of SE(3),
  where the thesis's eq. 5.55 takes the identity) divided by ``sigma_position`` (v part, mm) and
  ``sigma_orientation`` (w part, rad) -- the noise model of eq. 6.1, whose
  twist components are independent. With Gaussian noise this is the maximum
  likelihood estimate; with the thesis's uniform noise sigma = a / sqrt(3).

The Jacobian of the predicted passive joints and platform pose with respect to
the parameters is the implicit-function derivative of the closure,
``dz/dx = -F_z^-1 F_x`` with ``z = (q_p, xi_{B,A})`` (``F_z`` is the
closed-loop Jacobian, singular exactly at the forward singularities). The
solver is a Gauss-Newton iteration on the manifold (every step is applied with
:func:`calibration.error_model.apply`, i.e. left-multiplied twists, and the
next linearisation is about the updated robot), each step the gauge-fixed
minimum-norm solution of :func:`calibration.gauge.solve_step`, halved while
it raises the cost or some pose stops closing along it. It stops ``converged``
at a first-order optimum (a full step below ``options.tol``, or no step lowers
the cost while ``J^T r ~ 0``), else ``stalled`` or ``max_iterations``, with the
reason in ``diagnostics["solver_message"]`` and a warning.

Start. The nominal robot of a 4- to 6-leg robot does not close at most actuated
readings of the real one (:func:`start_robot`), so by default the iteration
starts from a nonlinear self-calibration followed by end-effector calibration.

Gauge. Unobservable from any data of this kind: a rigid motion of the base
frame B (6, absorbed by T_{B0,B}), of the platform frame A (6, absorbed by
T_{A,E}), and per dyad the motions commuting with its joint (2 per revolute,
4 per prismatic joint): 30 of 84 on the section 6.1 robot, 54 identifiable.
Every step has no component along the numerical null space (metric: mm, and
rad times a characteristic length). The scale is fixed by the CMM: unlike the
self-calibration methods no nominal distance is held.

Poses the starting model cannot close, or that stop closing along a step
(the iterate near the fold of their forward kinematics), are left out, at most
``options.max_dropped_fraction`` (10 %) of them, more refuse the data; those
that close at the result are taken back and the fit repeated
(``diagnostics["readmitted_poses"]``), the others are listed as outliers with a
warning. Poses with a large weighted residual are
flagged by the MAD rule and the fit is repeated without them; calibration
poses near a singularity (:func:`kinematics.singularity.flag_poses` at the
solution) are listed in ``diagnostics["near_singular_poses"]`` with a warning.

Hand-written because no calibration library models closed-chain robots with
mixed joint-reading and external-pose residuals; the linear algebra is LAPACK
through NumPy, the gauge handling :mod:`calibration.gauge`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from calibration import api, checks, nonlinear
from calibration.api import CalibrationError, CalibrationResult, ProgressCallback, ProgressEvent
from calibration.end_effector import _check_transforms, _log_fast, mean_deviations, platform_poses
from calibration.end_effector import identify as end_effector_identify
from calibration.error_model import ParameterLayout, apply, identified_errors, leg_end_jacobian
from calibration.error_model import joint_jacobian as _joint_jacobian
from calibration.gauge import Gauge, flag_outliers, solve_step
from calibration.session import Session
from kinematics import se3
from kinematics.fk import forward_sensor, rigid_fit
from kinematics.robot import Robot
from kinematics.se3 import Array
from kinematics.singularity import PlatformJacobian, flag_thresholds, platform_jacobian

__all__ = [
    "Closure",
    "Data",
    "Linearisation",
    "closure",
    "collect",
    "expected_gauge_dim",
    "layout_for",
    "linearise",
    "tool_positions",
]

METHOD = "integrated"
METRIC = "weighted_rms_residual"

_DEFAULTS: dict[str, Any] = {
    # noise of the passive encoders (rad, mm for prismatic), default: uniform +-0.002 rad
    "sigma_passive": 0.002 / np.sqrt(3.0),
    # CMM noise per twist component of eq. 6.1, default: uniform +-1 mm / +-0.001 rad
    "sigma_position_mm": 1.0 / np.sqrt(3.0),
    "sigma_orientation_rad": 0.001 / np.sqrt(3.0),
    "max_iterations": 30,
    "tol": 1e-10,  # stop when the relative cost decrease and the scaled step are below this
    "rank_rtol": 1e-9,
    "closure_tol_mm": 1e-10,
    "closure_max_iter": 30,
    "outlier_k": 5.0,  # MAD rule on the per-pose weighted RMS residual; 0 disables
    "remove_outliers": True,
    "fixed": [],  # parameter names held at their nominal values
    # poses that may stop closing along the iteration (left out, listed as outliers)
    "max_dropped_fraction": 0.1,
    # start of the iteration: "self-calibration" (nonlinear model on all joint readings,
    # then end-effector calibration of T_{B0,B}, T_{A,E}) or "nominal" (the given robot)
    "start": "self-calibration",
    "validation": None,  # optional list of Session for held-out metrics
}

_STARTS = ("self-calibration", "nominal")


# ------------------------------------------------------------------ layout
def layout_for(robot: Robot, fixed: Sequence[str] = ()) -> ParameterLayout:
    """Dyads, leg ends, platform points, T_{B0,B}, T_{A,E} (84 on the section 6.1 robot)."""
    return ParameterLayout.for_robot(
        robot, platform_points=True, world_base=True, platform_tool=True, fixed=fixed
    )


def expected_gauge_dim(robot: Robot) -> int:
    """Unobservable directions: 6 (base) + 6 (platform) + 2 per revolute / 4 per prismatic dyad."""
    return 12 + sum(2 if d.revolute else 4 for leg in robot.legs for d in leg.dyads)


def _length_scale(robot: Robot) -> float:
    """Characteristic length (mm) turning rad into mm in the step metric: mean leg-end reach."""
    pts = np.asarray(robot.platform_points, dtype=float)
    r = float(np.mean(np.linalg.norm(pts - pts.mean(axis=0), axis=1)))
    return max(r, 1.0)


def _metric_scale(robot: Robot, layout: ParameterLayout) -> Array:
    L = _length_scale(robot)
    scale = np.ones(layout.n_params)
    for k, name in enumerate(layout.names):
        if name.startswith(("legs[", "T_")) and ".dt[" in name and int(name[-2]) >= 3:
            scale[k] = L  # rotation components of twists
    return scale


# ----------------------------------------------------------------- closure
@dataclass(eq=False)
class Closure:
    """Solution of the closure equations at P poses.

    Attributes
    ----------
    q : array, shape (P, n_joints)
        Actuated joints as given, passive joints solved (rad / mm).
    T_base_platform : array, shape (P, 4, 4)
        T_{B,A}.
    ok : array, shape (P,) bool
        Converged to the tolerance.
    residual : array, shape (P,)
        Largest closure error, mm.
    """

    q: Array
    T_base_platform: Array
    ok: NDArray[np.bool_]
    residual: Array


def _closure_matrices(
    robot: Robot, q: Array, T_ba: Array, layout: ParameterLayout | None
) -> tuple[Array, Array, Array | None]:
    """F (P, 3N), F_z (P, 3N, n_p + 6) and, with a layout, F_x (P, 3N, n_params)."""
    P, N = q.shape[0], robot.n_legs
    pas = np.asarray(robot.passive_mask, dtype=bool)
    pp = np.asarray(robot.platform_points, dtype=float)
    y = se3.transform_points(T_ba[:, None], pp)  # (P, N, 3)
    if layout is None:
        p, Jq = _joint_jacobian(robot, q)
        Jx = None
    else:
        p, Jx_le = leg_end_jacobian(robot, q, layout)
        _, Jq = _joint_jacobian(robot, q)
        Jx = Jx_le.reshape(P, 3 * N, layout.n_params).copy()
        if layout.platform_points:
            R = T_ba[:, :3, :3]
            for i in range(N):
                Jx[:, 3 * i : 3 * i + 3, layout.platform_point_slice(i)] -= R
    F = (p - y).reshape(P, 3 * N)
    n_p = int(pas.sum())
    Fz = np.empty((P, 3 * N, n_p + 6))
    Fz[..., :n_p] = Jq.reshape(P, 3 * N, robot.n_joints)[..., pas]
    # d(exp(xi) T y'')/d xi = [I, -hat(y)]; F = p - y
    G = np.zeros((P, N, 3, 6))
    G[..., :3] = np.eye(3)
    G[..., 3:] = -se3.hat3(y)
    Fz[..., n_p:] = -G.reshape(P, 3 * N, 6)
    return F, Fz, Jx


def _solve_z(Fz: Array, rhs: Array) -> Array:
    """Least-squares solve of F_z z = rhs, batched (square: LU, tall: pseudo-inverse)."""
    if Fz.shape[-2] == Fz.shape[-1]:
        return np.asarray(np.linalg.solve(Fz, rhs))
    return np.asarray(np.linalg.pinv(Fz) @ rhs)


def closure(
    robot: Robot,
    q: Array,
    T_base_platform0: Array | None = None,
    tol: float = 1e-10,
    max_iter: int = 30,
) -> Closure:
    """Solve ``p_i(q_a, q_p) = T_{B,A} p''_i`` for q_p and T_{B,A}, batched Newton.

    Parameters
    ----------
    robot : Robot
    q : array, shape (P, n_joints)
        Actuated joints (exact) and a start for the passive ones (e.g. readings).
    T_base_platform0 : array, shape (P, 4, 4), optional
        Start for T_{B,A}; default the rigid fit of the platform points onto the
        leg ends at ``q`` (:func:`kinematics.fk.forward_sensor`, eqs. 4.22-4.25).

    Returns
    -------
    Closure
    """
    q = np.array(q, dtype=float)
    P = q.shape[0]
    pas = np.asarray(robot.passive_mask, dtype=bool)
    n_p = int(pas.sum())
    if T_base_platform0 is None:
        T = np.asarray(forward_sensor(robot, q).T_base_platform, dtype=float).copy()
    else:
        T = np.array(T_base_platform0, dtype=float)
    err = np.full(P, np.inf)
    todo = np.ones(P, dtype=bool)
    for _ in range(max_iter):
        idx = np.flatnonzero(todo)
        if idx.size == 0:
            break
        F, Fz, _ = _closure_matrices(robot, q[idx], T[idx], None)
        err[idx] = np.abs(F).max(axis=1)
        conv = err[idx] <= tol
        todo[idx[conv]] = False
        idx = idx[~conv]
        if idx.size == 0:
            break
        with np.errstate(all="ignore"):
            dz = -_solve_z(Fz[~conv], F[~conv][..., None])[..., 0]
        bad = ~np.all(np.isfinite(dz), axis=1)
        dz[bad] = 0.0
        todo[idx[bad]] = False
        err[idx[bad]] = np.inf
        # cap steps (0.3 rad / 30 mm) so that a far start does not jump assembly modes
        cap = np.maximum(np.abs(dz[:, :n_p]).max(axis=1, initial=0.0) / 0.3, 1.0)
        cap = np.maximum(cap, np.abs(dz[:, n_p + 3 :]).max(axis=1) / 0.3)
        cap = np.maximum(cap, np.abs(dz[:, n_p : n_p + 3]).max(axis=1) / 30.0)
        dz /= np.maximum(cap, 1.0)[:, None]
        qq = q[idx]
        qq[:, pas] += dz[:, :n_p]
        q[idx] = qq
        T[idx] = se3.exp(dz[:, n_p:]) @ T[idx]
    ok: NDArray[np.bool_] = np.isfinite(err) & (err <= tol * 10)
    return Closure(q=q, T_base_platform=T, ok=ok, residual=err)


# -------------------------------------------------------------------- data
@dataclass(eq=False)
class Data:
    """All calibration poses of the sessions, concatenated.

    Attributes
    ----------
    q : array, shape (P, n_joints)
        Joint readings.
    T_world_tool : array, shape (P, 4, 4)
        Measured tool poses; NaN for poses without one.
    has_tool : array, shape (P,) bool
    session : array, shape (P,) int
        Session index of every pose.
    """

    q: Array
    T_world_tool: Array
    has_tool: NDArray[np.bool_]
    session: NDArray[np.intp]

    @property
    def n_poses(self) -> int:
        return int(self.q.shape[0])

    def subset(self, idx: NDArray[np.intp]) -> Data:
        return Data(self.q[idx], self.T_world_tool[idx], self.has_tool[idx], self.session[idx])


def collect(robot: Robot, sessions: Sequence[Session], name: str = "sessions") -> Data:
    """Joint readings and tool poses of all sessions; CalibrationError naming the field."""
    if len(sessions) == 0:
        raise CalibrationError("at least one session is needed", field=name)
    qs, ts, hs, ss = [], [], [], []
    for s, sess in enumerate(sessions):
        if not isinstance(sess, Session):
            raise CalibrationError("must be a Session", field=f"{name}[{s}]")
        fld = f"{name}[{s}].joint_values"
        q = np.asarray(sess.q, dtype=float)
        if q.ndim != 2 or q.shape[1] != robot.n_joints or q.shape[0] == 0:
            raise CalibrationError(
                f"shape {tuple(q.shape)}, must be (poses >= 1, {robot.n_joints})", field=fld
            )
        bad = np.flatnonzero(~np.all(np.isfinite(q), axis=1))
        if bad.size:
            raise CalibrationError(f"pose {int(bad[0])} contains NaN or inf", field=fld)
        P = q.shape[0]
        if sess.T_world_tool is not None:
            T = _check_transforms(sess.T_world_tool, P, f"{name}[{s}].T_world_tool")
            hs.append(np.ones(P, dtype=bool))
        else:
            T = np.full((P, 4, 4), np.nan)
            hs.append(np.zeros(P, dtype=bool))
        qs.append(q)
        ts.append(T)
        ss.append(np.full(P, s, dtype=np.intp))
    return Data(np.concatenate(qs), np.concatenate(ts), np.concatenate(hs), np.concatenate(ss))


# ------------------------------------------------------------ linearisation
@dataclass(eq=False)
class Linearisation:
    """Weighted residuals and Jacobian of all poses about one robot.

    Attributes
    ----------
    r : array, shape (m,)
        Whitened residuals (measured - predicted) / sigma, rows pose-major:
        per pose the passive joints, then (end-effector poses) the 6 twist
        components of eq. 5.54.
    J : array, shape (m, n_params)
        Whitened Jacobian: ``r ~ J dx`` for a parameter step ``dx``.
    pose : array, shape (m,) int
        Pose of every row.
    group : array, shape (m,) int
        0 passive joints, 1 tool position, 2 tool orientation.
    closure : Closure
    """

    r: Array
    J: Array
    pose: NDArray[np.intp]
    group: NDArray[np.intp]
    closure: Closure

    @property
    def cost(self) -> float:
        return float(0.5 * self.r @ self.r)

    def pose_rms(self, n_poses: int) -> Array:
        """Per-pose RMS of the whitened residuals, (n_poses,)."""
        s = np.bincount(self.pose, self.r**2, minlength=n_poses)
        c = np.bincount(self.pose, minlength=n_poses)
        return np.asarray(np.sqrt(s / np.maximum(c, 1)))


def _sigmas(opt: dict[str, Any]) -> tuple[float, float, float]:
    return (
        float(opt["sigma_passive"]),
        float(opt["sigma_position_mm"]),
        float(opt["sigma_orientation_rad"]),
    )


def _closure_everywhere(
    robot: Robot, data: Data, start: Closure | None, tol: float, max_iter: int
) -> Closure:
    """The closure of ``robot`` at every pose of ``data`` (warm-started from ``start``).

    Raises :class:`CalibrationError` naming the first pose where it fails.
    """
    q0 = data.q if start is None else start.q
    cl = closure(
        robot, q0, None if start is None else start.T_base_platform, tol=tol, max_iter=max_iter
    )
    if not np.all(cl.ok):
        k = int(np.flatnonzero(~cl.ok)[0])
        raise CalibrationError(
            f"the model does not close at pose {k} (closure error {cl.residual[k]:.3g} mm; "
            f"{int((~cl.ok).sum())} such poses): singular pose or a model far from the data",
            field="sessions",
        )
    return cl


def linearise(
    robot: Robot,
    data: Data,
    layout: ParameterLayout,
    sigmas: tuple[float, float, float],
    start: Closure | None = None,
    tol: float = 1e-10,
    max_iter: int = 30,
    jacobian: bool = True,
) -> Linearisation:
    """Residuals and Jacobian of the integrated model about ``robot`` (see module docstring).

    Parameters
    ----------
    robot : Robot
        Current model (the parameters are errors on top of it, at 0).
    data : Data
    layout : ParameterLayout
        From :func:`layout_for`; inactive columns are zeroed.
    sigmas : (sigma_passive, sigma_position_mm, sigma_orientation_rad)
    start : Closure, optional
        Warm start of the closure (previous iteration).

    Raises
    ------
    CalibrationError
        If the closure fails at some pose (singular or unreachable).
    """
    sp, st, sr = sigmas
    cl = _closure_everywhere(robot, data, start, tol, max_iter)
    pas = np.asarray(robot.passive_mask, dtype=bool)
    n_p = int(pas.sum())
    P = data.n_poses
    T_ba = cl.T_base_platform
    e_p = (data.q[:, pas] - cl.q[:, pas]) / sp  # (P, n_p)
    tool = np.flatnonzero(data.has_tool)
    T_pred = robot.T_world_base @ T_ba[tool] @ robot.T_platform_tool
    Y_raw = _log_fast(data.T_world_tool[tool] @ se3.inv(T_pred))  # eq. 5.54
    Y = Y_raw.copy()
    Y[:, :3] /= st
    Y[:, 3:] /= sr
    rows_p = n_p
    counts = np.where(data.has_tool, rows_p + 6, rows_p)
    offs = np.concatenate([[0], np.cumsum(counts)])
    m = int(offs[-1])
    r = np.empty(m)
    pose = np.repeat(np.arange(P), counts)
    group = np.zeros(m, dtype=np.intp)
    ip = (offs[:-1, None] + np.arange(rows_p)[None]).reshape(-1)
    r[ip] = e_p.reshape(-1)
    it = offs[tool][:, None] + rows_p + np.arange(6)[None]
    r[it.reshape(-1)] = Y.reshape(-1)
    group[it[:, :3].reshape(-1)] = 1
    group[it[:, 3:].reshape(-1)] = 2
    J = np.zeros((m, layout.n_params)) if jacobian else np.zeros((m, 0))
    if jacobian:
        _, Fz, Fx = _closure_matrices(robot, cl.q, T_ba, layout)
        assert Fx is not None
        dz = -_solve_z(Fz, Fx)  # (P, n_p + 6, n)
        J[ip] = (dz[:, :n_p] / sp).reshape(-1, layout.n_params)
        Jt = np.einsum("ij,pjn->pin", se3.adjoint(robot.T_world_base), dz[tool, n_p:])
        if layout.world_base:
            Jt[:, :, layout.world_base_slice()] += np.eye(6)
        if layout.platform_tool:
            Jt[:, :, layout.platform_tool_slice()] += se3.adjoint(robot.T_world_base @ T_ba[tool])
        # Y(dx) = log(exp(Y0) exp(-Jt dx)) ~ Y0 - Jr^-1(Y0) Jt dx (right Jacobian of SE(3))
        Jr = nonlinear.left_jacobian(-Y_raw)
        Jt = np.linalg.solve(Jr, Jt)
        Jt[:, :3] /= st
        Jt[:, 3:] /= sr
        J[it.reshape(-1)] = Jt.reshape(-1, layout.n_params)
        J[:, np.logical_not(layout.active)] = 0.0
    return Linearisation(r=r, J=J, pose=pose, group=group, closure=cl)


def tool_positions(robot: Robot, q: Array, tol: float = 1e-10) -> tuple[Array, NDArray[np.bool_]]:
    """Tool poses T_{B0,E} predicted from the actuated joints of ``q`` (passive: start values).

    Returns ``(T (P, 4, 4), ok (P,))``; not-closing poses are NaN.
    """
    cl = closure(robot, np.asarray(q, dtype=float), tol=tol)
    T = robot.T_world_base @ cl.T_base_platform @ robot.T_platform_tool
    T[~cl.ok] = np.nan
    return T, cl.ok


# ------------------------------------------------------------------ options
def _options(options: dict[str, Any], robot: Robot) -> dict[str, Any]:
    opt = checks.merge_options(options, _DEFAULTS)
    for key in (
        "sigma_passive",
        "sigma_position_mm",
        "sigma_orientation_rad",
        "tol",
        "rank_rtol",
        "closure_tol_mm",
    ):
        v = opt[key]
        if not isinstance(v, int | float) or isinstance(v, bool) or not np.isfinite(v) or v <= 0:
            raise CalibrationError(f"must be a positive number, got {v!r}", field=f"options.{key}")
    for key in ("max_iterations", "closure_max_iter"):
        v = opt[key]
        if not isinstance(v, int) or isinstance(v, bool) or v < 1:
            raise CalibrationError(f"must be a positive integer, got {v!r}", f"options.{key}")
    v = opt["max_dropped_fraction"]
    if not isinstance(v, int | float) or isinstance(v, bool) or not 0 <= v < 1:
        raise CalibrationError(
            f"must be a number in [0, 1), got {v!r}", field="options.max_dropped_fraction"
        )
    v = opt["outlier_k"]
    if not isinstance(v, int | float) or isinstance(v, bool) or not np.isfinite(v) or v < 0:
        raise CalibrationError(f"must be a non-negative number, got {v!r}", "options.outlier_k")
    if opt["start"] not in _STARTS:
        raise CalibrationError(
            f"{opt['start']!r} is not one of {', '.join(_STARTS)}", field="options.start"
        )
    fixed = opt["fixed"]
    if not isinstance(fixed, list | tuple) or not all(isinstance(n, str) for n in fixed):
        raise CalibrationError("must be a list of parameter names", field="options.fixed")
    try:
        layout_for(robot, fixed)
    except ValueError as exc:
        raise CalibrationError(str(exc).split(": ", 1)[-1], field="options.fixed") from None
    return opt


# ------------------------------------------------------------------- solver
@dataclass(eq=False)
class Fit:
    """Outcome of :func:`identify`."""

    robot: Robot
    lin: Linearisation
    rank: int
    singular_values: Array
    condition: float
    iterations: int
    status: str
    message: str = ""
    kept: NDArray[np.intp] | None = None  # poses of the data in ``lin`` (None: all)
    readmitted: tuple[int, ...] = ()  # poses left out, then taken back (:func:`_fit`)


#: Step halvings along a Gauss-Newton direction before the iteration gives up.
_MAX_HALVINGS = 8

#: Whitened RMS residual below which a fit is exact to round-off (ideal data; the
#: closure is solved to ``closure_tol_mm`` = 1e-10 mm, ~1e-12 rad on a 100 mm link).
_EXACT_RMS = 1e-8


def _stop_status(lin: Linearisation, dx: Array) -> str:
    """Why no step along ``dx`` lowered the cost: ``converged`` or ``stalled``.

    Converged when the iterate is a first-order optimum to working precision:
    the fit is exact to round-off (whitened RMS <= :data:`_EXACT_RMS`), or the
    Gauss-Newton model itself predicts a decrease ``|J dx|^2 / 2`` below 1e-9 of
    the cost (the residual is orthogonal to the range of ``J``, ``J^T r ~ 0``).
    Otherwise the iteration stalled away from an optimum (line search failed:
    poses stopped closing along the step, or the model is far from linear).
    """
    rms = float(np.sqrt(np.mean(lin.r**2))) if lin.r.size else 0.0
    pred = lin.J @ dx
    if rms <= _EXACT_RMS or 0.5 * float(pred @ pred) <= 1e-9 * lin.cost:
        return "converged"
    return "stalled"


def identify(
    robot: Robot,
    data: Data,
    opt: dict[str, Any],
    progress: ProgressCallback | None = None,
    history: list[ProgressEvent] | None = None,
    start_iteration: int = 0,
) -> Fit:
    """Gauss-Newton on the manifold with gauge-fixed minimum-norm steps (module docstring).

    ``robot`` is the start; returns the calibrated robot and the linearisation
    at it (for covariances, :mod:`calibration.uncertainty`).
    """
    hist: list[ProgressEvent] = [] if history is None else history
    layout = layout_for(robot, opt["fixed"])
    sig = _sigmas(opt)
    gauge = Gauge.make(_metric_scale(robot, layout))
    ctol, cit = float(opt["closure_tol_mm"]), int(opt["closure_max_iter"])
    lin = linearise(robot, data, layout, sig, tol=ctol, max_iter=cit)
    expected = layout.n_active - expected_gauge_dim(robot)
    first = solve_step(lin.J, lin.r, gauge, rtol=float(opt["rank_rtol"]))
    _check_rank(first.rank, expected, lin.J.shape[0], data)
    status = "max_iterations"
    message = f"options.max_iterations = {int(opt['max_iterations'])} reached"
    L = _length_scale(robot)
    it = 0
    cur = robot
    rtol = float(opt["rank_rtol"])
    act = np.arange(data.n_poses)  # the poses in the fit (indices into data)
    max_drop = int(float(opt["max_dropped_fraction"]) * data.n_poses)
    for it in range(int(opt["max_iterations"])):
        rms = float(np.sqrt(np.mean(lin.r**2)))
        api.report(progress, hist, ProgressEvent(METHOD, start_iteration + it, METRIC, rms))
        step = first if it == 0 else solve_step(lin.J, lin.r, gauge, rtol=rtol)
        found = _line_search(cur, step.dx, data, act, lin, layout, (sig, ctol, cit), max_drop)
        if found is None:
            status = _stop_status(lin, step.dx)
            message = _NO_DECREASE[status == "converged"]
            break
        t, cand, new, ok = found
        dec = (lin.cost - new.cost) / max(lin.cost, 1e-300)
        small = float(np.linalg.norm(t * step.dx / gauge.scale))
        cur, lin, act = cand, new, act[ok]
        # only a full step says the iteration is done; a halved one only that it is slow
        if t == 1.0 and (dec < float(opt["tol"]) or small < float(opt["tol"]) * L):
            status = "converged"
            message = (
                f"relative cost decrease {dec:.1e} or scaled step {small:.1e} mm below "
                f"options.tol = {float(opt['tol']):g}"
            )
            break
    final = solve_step(lin.J, lin.r, gauge, rtol=float(opt["rank_rtol"]))
    return Fit(
        robot=cur,
        lin=lin,
        rank=final.rank,
        singular_values=final.singular_values,
        condition=final.condition,
        iterations=it + 1,
        status=status,
        message=message,
        kept=act,
    )


#: Why the iteration stopped when no step lowers the cost (key: at a first-order optimum).
_NO_DECREASE = {
    True: "no step along the Gauss-Newton direction lowers the cost, and the iterate "
    "is a first-order optimum (exact fit, or J^T r ~ 0)",
    False: "no step along the Gauss-Newton direction lowers the cost although "
    "the linear model predicts a decrease (poses stop closing along the step, "
    "or the model is far from linear): the result is not an optimum",
}


def _check_rank(rank: int, expected: int, rows: int, data: Data) -> None:
    """Refuse poses that do not determine the identifiable combinations."""
    if rank < min(expected, rows) or rows < expected:
        raise CalibrationError(
            f"the poses determine only {rank} of the {expected} identifiable parameter "
            f"combinations ({data.n_poses} poses, {int(data.has_tool.sum())} with tool "
            "poses); use more and more varied poses, and at least one end-effector session",
            field="sessions",
        )


def _line_search(
    cur: Robot,
    dx: Array,
    data: Data,
    act: NDArray[np.intp],
    lin: Linearisation,
    layout: ParameterLayout,
    closing: tuple[tuple[float, float, float], float, int],
    max_drop: int,
) -> tuple[float, Robot, Linearisation, NDArray[np.intp]] | None:
    """The first fraction ``t`` of the step ``dx`` that does not raise the cost:
    ``(t, robot, its linearisation, positions of the closing poses in act)``, or None.

    Halves the step while it raises the cost or a pose stops closing along it; if the
    first halvings do not help, lets up to options.max_dropped_fraction of the poses stop
    closing (left out, the cost compared on the others) and halves again.
    """
    sig, ctol, cit = closing
    tries = [(0.5**k, 0) for k in range(3)]
    tries += [(0.5**k, max_drop - (data.n_poses - act.size)) for k in range(_MAX_HALVINGS)]
    for t, can_drop in tries:
        cand = apply(cur, t * dx, layout)
        new, ok = _candidate(cand, data, act, lin, layout, sig, ctol, cit, can_drop)
        if new is not None and ok is not None:
            old = 0.5 * float(np.sum(lin.r[np.isin(lin.pose, ok)] ** 2))
            if new.cost <= old * (1 + 1e-12):
                return t, cand, new, ok
    return None


def _candidate(
    cand: Robot,
    data: Data,
    act: NDArray[np.intp],
    lin: Linearisation,
    layout: ParameterLayout,
    sig: tuple[float, float, float],
    ctol: float,
    cit: int,
    can_drop: int,
) -> tuple[Linearisation | None, NDArray[np.intp] | None]:
    """Linearisation of ``cand`` at the poses ``act`` of ``data`` that still close.

    The closure is warm-started from ``lin``'s. Returns ``(lin, ok)`` with ``ok``
    the positions (into ``act``) of the closing poses, or ``(None, None)`` when
    more than ``can_drop`` poses do not close.
    """
    cl = closure(cand, lin.closure.q, lin.closure.T_base_platform, tol=ctol, max_iter=cit)
    ok = np.flatnonzero(cl.ok)
    if act.size - ok.size > max(can_drop, 0):
        return None, None
    start = Closure(cl.q[ok], cl.T_base_platform[ok], cl.ok[ok], cl.residual[ok])
    try:
        return linearise(cand, data.subset(act[ok]), layout, sig, start, ctol, cit), ok
    except CalibrationError:
        return None, None


def _finish(nominal: Robot, cal: Robot) -> Robot:
    """Keep the leg-end distances consistent with the calibrated platform points."""
    led = None if nominal.leg_end_distances is None else cal.platform_distances
    return cal.replace(leg_end_distances=led)


# ------------------------------------------------------------------- method
@api.register(METHOD)
@checks.single_threaded
def calibrate_integrated(
    robot: Robot,
    sessions: Sequence[Session],
    options: dict[str, Any],
    progress: ProgressCallback | None,
) -> CalibrationResult:
    """The ``integrated`` method: all parameters from all sessions (module docstring)."""
    return _run(robot, sessions, options, progress)


def _pose_rms(robot: Robot, data: Data, opt: dict[str, Any]) -> Array:
    """Per-pose weighted RMS residual of all poses (NaN where ``robot`` does not close)."""
    out = np.full(data.n_poses, np.nan)
    cl = closure(robot, data.q, tol=float(opt["closure_tol_mm"]))
    ok = np.flatnonzero(cl.ok)
    if ok.size:
        layout = layout_for(robot, opt["fixed"])
        lin = linearise(robot, data.subset(ok), layout, _sigmas(opt), jacobian=False)
        out[ok] = lin.pose_rms(ok.size)
    return out


def _scores(robot: Robot, data: Data, opt: dict[str, Any]) -> dict[str, float]:
    """Mean absolute passive residue (rad) and tool deviations (eqs. 5.61-5.62) of ``robot``.

    Over the poses ``robot`` closes at (``closing_poses`` of them).
    """
    layout = layout_for(robot)
    ok = np.flatnonzero(closure(robot, data.q).ok)
    if ok.size == 0:
        return {"passive_residue_rad": float("nan"), "closing_poses": 0.0}
    data = data.subset(ok)
    try:
        lin = linearise(robot, data, layout, (1.0, 1.0, 1.0), jacobian=False)
    except CalibrationError:
        return {"passive_residue_rad": float("nan")}
    out = {
        "passive_residue_rad": float(np.mean(np.abs(lin.r[lin.group == 0]))),
        "closing_poses": float(ok.size),
    }
    tool = np.flatnonzero(data.has_tool)
    if tool.size:
        T = robot.T_world_base @ lin.closure.T_base_platform[tool] @ robot.T_platform_tool
        out.update(mean_deviations(data.T_world_tool[tool], T))
    return out


def _singularity_limits(robot: Robot, pj: PlatformJacobian) -> tuple[float, float]:
    """The limits of :func:`kinematics.singularity.flag_poses` for ``robot``'s poses.

    Relative to the conditioning at the robot's home
    (:func:`calibration.simulation.default_home`), which only raises the absolute limits:
    the home (0.3 s to find on a generic robot) is looked up only when a pose exceeds
    them, and where none is found, or it is singular, the absolute limits stay.
    """
    limits = flag_thresholds(robot)
    if not (np.any(pj.condition > limits[0]) or np.any(pj.closure_condition > limits[1])):
        return limits
    from calibration.simulation import default_home

    try:
        return flag_thresholds(robot, q_ref=default_home(robot)[1])
    except ValueError:
        return limits


def platform_from_leg_ends(robot: Robot, q: Array, iterations: int = 3) -> Array:
    """Platform points p''_i (N, 3) that are the rigid shape of the leg ends at ``q``.

    The leg ends ``p_i(q)`` (eq. 4.8, in B) of every pose, brought into frame A
    by the rigid fit (eqs. 4.22-4.25) of the current shape onto them and
    averaged (a generalised Procrustes mean, ``iterations`` rounds); frame A
    starts as the fit of ``robot``'s own platform points onto the first pose.

    Proper rotations only, so the shape keeps the chirality of the leg ends
    (distances alone fix a point set only up to a reflection; the nonlinear fit
    that the start comes from now reflects a mirrored platform itself,
    :func:`calibration.nonlinear.proper_platform`). The start keeps this mean
    of the leg ends rather than the identified points: it is the platform the
    start robot's own legs describe.
    """
    p = np.asarray(robot.leg_end_positions(np.asarray(q, dtype=float)), dtype=float)
    T0, _ = rigid_fit(np.asarray(robot.platform_points, dtype=float), p[0])
    pts = se3.transform_points(se3.inv(T0), p[0])
    for _ in range(iterations):
        T, _ = rigid_fit(pts, p)
        pts = np.mean(se3.transform_points(se3.inv(T)[:, None], p), axis=0)
    return np.asarray(pts)


def _n_closing(robot: Robot, data: Data, opt: dict[str, Any]) -> int:
    return int(closure(robot, data.q, tol=float(opt["closure_tol_mm"])).ok.sum())


def start_robot(robot: Robot, data: Data, opt: dict[str, Any]) -> tuple[Robot, dict[str, Any]]:
    """The robot the iteration starts from, and how it was obtained (``diagnostics["start"]``).

    The integrated model predicts every pose from its actuated joints, so the
    start must close (have a forward-kinematics solution) at the poses. The
    nominal robot often does not: with errors of Tables 6.1-6.2's size the
    actuated readings of a 4- to 6-leg robot lie outside the nominal model's
    reach at most poses (its closure Newton diverges; on random robot 15, 59 of
    60 poses, and 4 of 60 already with 5 % of the errors). With ``options.start``
    ``"self-calibration"`` (default) the start is the nonlinear self-calibration
    of all joint readings (:mod:`calibration.nonlinear`, which needs no closure:
    its residuals use every reading) followed by end-effector calibration of
    T_{B0,B} and T_{A,E} on the tool poses (:func:`calibration.end_effector.identify`,
    platform poses from the readings, eqs. 4.22-4.25). On ideal data that start
    is already exact up to the scale of all-revolute robots, which the measured
    tool poses then fix. The nominal robot is kept when ``options.start`` is
    ``"nominal"``, when parameters are ``fixed`` (the self-calibration would move
    them), when a stage refuses, or when it closes at more poses than the
    self-calibrated one.
    """
    n_nom = None

    def nominal(reason: str) -> tuple[Robot, dict[str, Any]]:
        n = _n_closing(robot, data, opt) if n_nom is None else n_nom
        return robot, {"model": "nominal", "reason": reason, "closing_poses": n}

    if opt["start"] == "nominal":
        return nominal("options.start")
    if opt["fixed"]:
        return nominal("options.fixed holds parameters at their nominal values")
    try:
        # only a start: any rotation the gauge representative takes is accepted here (its
        # minimum-norm representative can turn a dyad about its own axis by more than pi)
        x, d, _, _ = nonlinear.identify(
            robot,
            data.q,
            {
                "max_rotation_rad": 1e3,
                "max_translation_mm": 1e6,
                "outlier_k": float(opt["outlier_k"]),
            },
        )
        sc = nonlinear.calibrated_robot(robot, x)
        sc = sc.replace(platform_points=platform_from_leg_ends(sc, data.q))
        tool = np.flatnonzero(data.has_tool)
        T_ba, _ = platform_poses(sc, data.q[tool])
        _, sp, sr = _sigmas(opt)
        Twb, Tae, _ = end_effector_identify(
            sc.T_world_base,
            sc.T_platform_tool,
            T_ba,
            data.T_world_tool[tool],
            weights=np.array([1 / sp] * 3 + [1 / sr] * 3),
        )
    except CalibrationError as exc:
        return nominal(f"self-calibration refused: {exc}")
    start = sc.replace(T_world_base=Twb, T_platform_tool=Tae)
    n_sc = _n_closing(start, data, opt)
    if n_sc < data.n_poses:
        n_nom = _n_closing(robot, data, opt)
        if n_nom > n_sc:
            return nominal(f"the self-calibrated robot closes at {n_sc} poses only")
    info = {
        "model": "self-calibration",
        "reason": "nonlinear self-calibration, then end-effector calibration",
        "closing_poses": n_sc,
        "self_calibration_status": d.get("status"),
    }
    return start, info


def _fit(
    robot: Robot,
    data: Data,
    opt: dict[str, Any],
    progress: ProgressCallback | None,
    history: list[ProgressEvent],
    start: str = "nominal",
) -> tuple[Fit, NDArray[np.intp]]:
    """Identify on the poses ``robot`` closes at; re-identify without the outliers if asked.

    ``robot`` is the start (:func:`start_robot`), ``start`` names it in errors.

    Returns the fit and the indices of the poses left out or flagged (unclosed
    ones included).
    """
    # poses the starting model cannot close (beyond its workspace, singular) are left out
    cl0 = closure(robot, data.q, tol=float(opt["closure_tol_mm"]))
    keep = np.flatnonzero(cl0.ok)
    unclosed = np.flatnonzero(~cl0.ok)
    if unclosed.size > float(opt["max_dropped_fraction"]) * data.n_poses:
        raise CalibrationError(
            f"the {start} model does not close at {unclosed.size} of {data.n_poses} poses "
            f"(first: {int(unclosed[0])}): its forward kinematics has no solution at those "
            "actuated readings; the robot does not fit the data or the poses are singular",
            field="sessions",
        )
    every = np.arange(data.n_poses)
    fit, keep = _identify_readmitting(robot, data, keep, every, opt, progress, history)
    outliers = np.setdiff1d(every, keep)
    if float(opt["outlier_k"]) > 0 and keep.size >= 8:
        rms = fit.lin.pose_rms(keep.size)
        flagged = keep[flag_outliers(rms, float(opt["outlier_k"]), 1e-9)]
        outliers = np.union1d(outliers, flagged)
        if flagged.size and opt["remove_outliers"]:
            keep = np.setdiff1d(keep, flagged)
            ok = np.setdiff1d(every, flagged)
            first = fit.readmitted
            fit, keep = _identify_readmitting(fit.robot, data, keep, ok, opt, progress, history)
            fit.readmitted = tuple(sorted(set(first) | set(fit.readmitted)))
            outliers = np.setdiff1d(every, keep)
    return fit, outliers


def _identify_readmitting(
    robot: Robot,
    data: Data,
    keep: NDArray[np.intp],
    allowed: NDArray[np.intp],
    opt: dict[str, Any],
    progress: ProgressCallback | None,
    history: list[ProgressEvent],
    rounds: int = 3,
) -> tuple[Fit, NDArray[np.intp]]:
    """:func:`identify` on the poses ``keep``, then again with the poses of ``allowed``
    that were left out (not closing at the start or along the iteration) but close at
    the result, up to ``rounds`` times. Returns the fit and its poses (into ``data``)."""
    fit = identify(robot, data.subset(keep), opt, progress, history, len(history))
    kept = keep if fit.kept is None else keep[fit.kept]
    readmitted: list[int] = []
    for _ in range(rounds):
        out = np.setdiff1d(allowed, kept)
        if out.size == 0:
            break
        back = out[closure(fit.robot, data.q[out], tol=float(opt["closure_tol_mm"])).ok]
        if back.size == 0:
            break
        readmitted += [int(i) for i in back]
        keep = np.union1d(kept, back)
        fit = identify(fit.robot, data.subset(keep), opt, progress, history, len(history))
        kept = keep if fit.kept is None else keep[fit.kept]
    fit.readmitted = tuple(sorted(set(readmitted)))
    return fit, kept


def _diagnostics(
    robot: Robot, cal: Robot, fit: Fit, data: Data, opt: dict[str, Any]
) -> dict[str, Any]:
    """The result's diagnostics: rank and gauge, noise, residuals by group, singular poses."""
    lin = fit.lin
    m = lin.r.size
    dof = max(m - fit.rank, 1)
    groups = {}
    for g, name in enumerate(("passive", "tool_position", "tool_orientation")):
        sel = lin.group == g
        groups[name] = float(np.sqrt(np.mean(lin.r[sel] ** 2))) if sel.any() else None
    n_gauge = expected_gauge_dim(robot)
    layout = layout_for(robot, opt["fixed"])
    diag: dict[str, Any] = {
        "n_parameters": layout.n_params,
        "parameter_names": list(layout.names),
        "rank": fit.rank,
        "expected_rank": layout.n_active - n_gauge,
        "gauge_dimension": n_gauge,
        "gauge": (
            "steps orthogonal (metric: mm, rad x characteristic length) to the numerical "
            "null space: rigid motions of frames B and A, and per dyad the motions "
            "commuting with its joint; scale fixed by the measured tool poses"
        ),
        "singular_values": [float(s) for s in fit.singular_values],
        "condition_number": fit.condition,
        "iterations": fit.iterations,
        "status": fit.status,
        "solver_message": fit.message,
        # poses left out (not closing at the start or along a step), then taken back
        "readmitted_poses": list(fit.readmitted),
        "noise": {
            "sigma_passive": float(opt["sigma_passive"]),
            "sigma_position_mm": float(opt["sigma_position_mm"]),
            "sigma_orientation_rad": float(opt["sigma_orientation_rad"]),
        },
        # a-posteriori variance factor: ~1 when the sigmas describe the data
        "sigma0": float(np.sqrt(lin.r @ lin.r / dof)),
        "weighted_rms_by_group": groups,
        "poses": {"total": data.n_poses, "with_tool": int(data.has_tool.sum())},
        "warnings": [],
    }
    # poses near a singularity (chapter 7): kappa of the platform Jacobian at the solution
    cl_all = closure(cal, data.q)
    pj = platform_jacobian(cal, np.where(cl_all.ok[:, None], cl_all.q, data.q))
    lim_k, lim_a = _singularity_limits(cal, pj)
    flag = (pj.condition > lim_k) | (pj.closure_condition > lim_a) | ~cl_all.ok
    diag["near_singular_poses"] = [int(i) for i in np.flatnonzero(flag)]
    diag["platform_condition"] = {
        "median": float(np.median(pj.condition)),
        "max": float(np.max(pj.condition)),
    }
    if flag.any():
        diag["warnings"].append(
            f"{int(flag.sum())} calibration pose(s) near a singularity "
            f"(platform-Jacobian condition > {lim_k:g}): "
            f"{diag['near_singular_poses'][:10]}"
        )
    if not cl_all.ok.all():
        diag["warnings"].append(
            f"the calibrated model does not close (no forward kinematics) at "
            f"{int((~cl_all.ok).sum())} of {data.n_poses} calibration poses: "
            f"{[int(i) for i in np.flatnonzero(~cl_all.ok)[:10]]}"
        )
    if fit.status != "converged":
        diag["warnings"].append(f"the iteration ended {fit.status}: {fit.message}")
    return diag


def _run(
    robot: Robot,
    sessions: Sequence[Session],
    options: dict[str, Any],
    progress: ProgressCallback | None,
) -> CalibrationResult:
    opt = _options(dict(options), robot)
    data = collect(robot, sessions)
    if not data.has_tool.any():
        raise CalibrationError(
            "integrated calibration needs at least one end-effector session with measured "
            "tool poses T_{B0,E} (they fix the scale, T_{B0,B} and T_{A,E})",
            field="sessions",
        )
    val = opt.pop("validation")
    val_data = None
    if val is not None:
        val_data = collect(
            robot, [val] if isinstance(val, Session) else list(val), "options.validation"
        )
    run = checks.Run(METHOD, robot)
    start, start_info = start_robot(robot, data, opt)
    fit, outliers = _fit(start, data, opt, progress, run.history, start_info["model"])
    if fit.status != "converged" and start is not robot:
        # second chance from the nominal robot; kept only if it ends better
        try:
            alt, alt_out = _fit(robot, data, opt, progress, run.history, "nominal")
        except CalibrationError:
            pass
        else:
            better = (alt.status == "converged", -alt_out.size, -alt.lin.cost)
            if better > (False, -outliers.size, -fit.lin.cost):
                start_info = {
                    **start_info,
                    "model": "nominal",
                    "reason": f"the self-calibrated start ended {fit.status}",
                }
                fit, outliers = alt, alt_out
    per_pose = _pose_rms(fit.robot, data, opt)
    run.identified()
    cal = _finish(robot, fit.robot)
    cal = cal.replace(name=robot.name)
    metrics: dict[str, Any] = {
        "calibration": {"before": _scores(robot, data, opt), "after": _scores(cal, data, opt)},
        "validation": {},
    }
    if val_data is not None:
        metrics["validation"] = {
            "before": _scores(robot, val_data, opt),
            "after": _scores(cal, val_data, opt),
        }
    diag = _diagnostics(robot, cal, fit, data, opt)
    diag["start"] = start_info
    if val_data is not None:
        n_val = int(metrics["validation"]["after"].get("closing_poses", 0))
        if n_val < val_data.n_poses:
            diag["warnings"].append(
                f"the calibrated model does not close (no forward kinematics) at "
                f"{val_data.n_poses - n_val} of {val_data.n_poses} validation poses"
            )
    return run.result(
        cal, metrics, diag, per_pose, outliers, identified_errors(cal, robot).to_dict()
    )
