"""Singularity analysis (chapter 7): the platform Jacobian and its condition over the workspace.

Velocity closure of every leg i (differentiating eq. 4.8 against the platform):

    Jp_a,i dq_a + Jp_p,i dq_p = v + w x p_i = [I, -hat(p_i)] xi,

with ``xi = (v, w)`` the platform twist in B (v: velocity of the point at B's
origin). Stacked over the legs, ``A (dq_p, xi) = -B dq_a`` where

    A = [Jp_p, -[I, -hat(p_i)]]   (3N x (n_p + 6)),   B = Jp_a   (3N x n_a).

``A`` singular is a *forward* (direct-kinematic) singularity: the platform
moves with the actuators locked; a leg whose own Jacobian ``dp_i / dq_i``
loses rank gives an *inverse* one (an actuator motion is taken up by the
passive joint and does not reach the platform; the leg is at the boundary of
its workspace). Where ``A`` is invertible the platform
Jacobian is ``J = -(A^-1 B)[n_p:]`` (6 x n_a, actuator rates to platform
twist). parcal takes the twist about the platform centre ``c`` (``v_c = v + w
x c``) and makes it dimensionless with a characteristic length L (mm, the mean
distance of the platform points from their centroid): a revolute actuator rate
(rad/s) and a prismatic one expressed per L (mm/s / L) are one unit, and so are
``v_c / L`` and ``w`` (rad/s). The scaled Jacobian is

    J_s = diag(I_3, L I_3) J diag(s_1 .. s_na),   s_k = 1 (revolute), L (prismatic),

(units: mm per rad, or per L mm, throughout; this is ``L`` times the
dimensionless ``diag(I/L, I) J diag(s)``, the same condition number) and
``kappa = cond(J_s) = sigma_max / sigma_min``, infinite at both kinds of
singularity (1 / kappa, the local conditioning index, goes to 0). The closure
matrix gets the same column units (``A``'s platform-translation and prismatic
columns times L, ``B``'s prismatic columns times L).

A pose is flagged *near a singularity* when ``kappa`` exceeds
``max(max_condition, max_ratio * kappa_ref)`` or ``cond(A)`` exceeds
``max(max_closure_condition, max_ratio * cond(A_ref))``, where ``_ref`` is a
reference configuration of the robot (its home, ``q_ref``) when one is given:
the condition number of a well-built robot away from singularities depends on
its design (how anisotropic its velocity map is, how L compares to its lever
arms), so a fixed threshold alone flags every pose of a robot whose home is
already at kappa ~ 100, while near a singularity kappa grows without bound
whatever the robot (see docs/beyond-thesis.md, section 5, for the measured
shares).

:func:`condition_map` evaluates ``kappa`` on a grid of platform positions at a
fixed orientation (joints from :func:`kinematics.ik.inverse`, every leg on the
branch nearest a reference configuration), :func:`render_png` draws it.

Derivatives from :func:`kinematics.fk.leg_end_jacobian` (analytic); the small
batched linear algebra is NumPy's.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from kinematics import se3
from kinematics.fk import leg_end_jacobian
from kinematics.ik import inverse
from kinematics.robot import Robot
from kinematics.se3 import Array

__all__ = [
    "ConditionMap",
    "PlatformJacobian",
    "characteristic_length",
    "condition_map",
    "flag_poses",
    "flag_thresholds",
    "platform_jacobian",
    "render_png",
]

#: Default flag thresholds: platform-Jacobian condition number, and the
#: column-equilibrated condition number of the closure matrix A.
MAX_CONDITION = 100.0
MAX_CLOSURE_CONDITION = 1e4
#: With a reference configuration (home), also the factor by which a pose's condition
#: numbers must exceed the reference's to be flagged.
MAX_CONDITION_RATIO = 10.0


def characteristic_length(robot: Robot) -> float:
    """Mean distance of the platform points from their centre, mm (the angular-row scale)."""
    pts = np.asarray(robot.platform_points, dtype=float)
    return max(float(np.mean(np.linalg.norm(pts - pts.mean(axis=0), axis=1))), 1.0)


@dataclass(eq=False)
class PlatformJacobian:
    """Platform Jacobian and conditioning at P poses.

    Attributes
    ----------
    J : array, shape (P, 6, n_a)
        Actuator rates -> platform twist (v_c, w) about the platform centre (unscaled:
        mm/rad and rad/rad for revolute actuators, mm/mm and rad/mm for prismatic ones);
        NaN at forward singularities.
    condition : array, shape (P,)
        ``kappa = cond(diag(I, L I) J diag(s))``, ``s_k = 1`` for a revolute actuator,
        ``L`` for a prismatic one (module docstring); inf where singular.
    closure_condition : array, shape (P,)
        Condition number of A (forward singularity measure), columns in mm per rad
        (platform translation columns times L, prismatic joints times L).
    inverse_condition : array, shape (P,)
        Condition number of B (same column units).
    leg_condition : array, shape (P,)
        Worst condition number of the legs' own Jacobians
        ``dp_i / dq_i`` (3 x n_i): large where a leg is singular, i.e. an actuator
        motion is absorbed by the leg's passive joints and does not reach the platform
        (an inverse singularity that neither A nor B shows on its own).
    length : float
        L, mm.
    """

    J: Array
    condition: Array
    closure_condition: Array
    inverse_condition: Array
    leg_condition: Array
    length: float

    @property
    def index(self) -> Array:
        """Local conditioning index 1 / kappa in [0, 1], (P,)."""
        return np.asarray(1.0 / self.condition)


def _cond(M: Array, equilibrate: bool = True) -> Array:
    if equilibrate:
        n = np.linalg.norm(M, axis=-2, keepdims=True)
        M = M / np.where(n > 0, n, 1.0)
    s = np.linalg.svd(M, compute_uv=False)
    with np.errstate(divide="ignore", invalid="ignore"):
        c = s[..., 0] / s[..., -1]
    return np.asarray(np.where(np.isfinite(c), c, np.inf))


def _check_q(robot: Robot, q: ArrayLike) -> Array:
    qa = np.asarray(q, dtype=float)
    if qa.ndim == 1:
        qa = qa[None]
    if qa.ndim != 2 or qa.shape[1] != robot.n_joints:
        raise ValueError(f"q: shape {np.shape(q)}, must be (P, {robot.n_joints})")
    if not np.all(np.isfinite(qa)):
        raise ValueError("q: contains NaN or inf")
    return qa


def platform_jacobian(robot: Robot, q: ArrayLike) -> PlatformJacobian:
    """Platform Jacobian and condition numbers at closed configurations ``q`` (all joints).

    Parameters
    ----------
    robot : Robot
        At most 3N - 6 passive joints (the closure determines the platform).
    q : array, shape (P, n_joints) or (n_joints,)
        Closed configurations (all joints, e.g. from IK or forward kinematics).

    Raises
    ------
    ValueError
        Bad shapes; a robot whose closure does not determine the platform.
    """
    qa = _check_q(robot, q)
    P, N = qa.shape[0], robot.n_legs
    act = np.asarray(robot.actuated_mask, dtype=bool)
    pas = ~act
    n_p = int(pas.sum())
    if n_p + 6 > 3 * N:
        raise ValueError(
            f"robot: {n_p} passive joints and 6 platform coordinates exceed the {3 * N} "
            "closure equations; the platform is not determined"
        )
    p, dp = leg_end_jacobian(robot, qa)  # (P, N, 3), (P, N, 3, n)
    D = dp.reshape(P, 3 * N, robot.n_joints)
    A = np.empty((P, 3 * N, n_p + 6))
    A[..., :n_p] = D[..., pas]
    G = np.zeros((P, N, 3, 6))
    G[..., :3] = np.eye(3)
    G[..., 3:] = -se3.hat3(p)
    A[..., n_p:] = -G.reshape(P, 3 * N, 6)
    B = D[..., act]
    # unit-consistent columns (mm per rad, or per mm / L) instead of equilibration,
    # which would blow a vanishing column (the singularity itself) up to unit norm
    L = characteristic_length(robot)
    jscale = np.where(np.asarray(robot.revolute_mask, dtype=bool), 1.0, L)
    As = A.copy()
    As[..., :n_p] *= jscale[pas]
    As[..., n_p : n_p + 3] *= L
    cA = _cond(As, equilibrate=False)
    cB = _cond(B * jscale[act], equilibrate=False)
    cL = np.zeros(P)
    for i in range(N):
        sl = robot.leg_slice(i)
        cL = np.maximum(cL, _cond(dp[:, i][..., sl] * jscale[sl], equilibrate=False))
    with np.errstate(all="ignore"):
        X = -(np.linalg.pinv(A) @ B)  # (P, n_p + 6, n_a)
    Jx = X[:, n_p:]
    c = p.mean(axis=1)  # platform centre (leg-end centroid), B
    Jc = Jx.copy()
    Jc[:, :3] = Jx[:, :3] - se3.hat3(c) @ Jx[:, 3:]  # v_c = v + w x c = v - c x w
    Js = Jc.copy()
    Js[:, 3:] *= L
    Js = Js * jscale[act][None, None, :]  # prismatic actuator rates per L: column times L
    kappa = _cond(Js, equilibrate=False)
    sing = ~np.isfinite(cA) | (cA > 1e12) | ~np.isfinite(cB) | (cB > 1e12)
    kappa = np.where(sing, np.inf, kappa)
    Jc[sing] = np.nan
    return PlatformJacobian(Jc, kappa, cA, cB, cL, L)


def flag_poses(
    robot: Robot,
    q: ArrayLike,
    max_condition: float = MAX_CONDITION,
    max_closure_condition: float = MAX_CLOSURE_CONDITION,
    q_ref: ArrayLike | None = None,
    max_ratio: float = MAX_CONDITION_RATIO,
) -> tuple[NDArray[np.bool_], PlatformJacobian]:
    """Poses near a singularity (chapter 7).

    Flagged: ``kappa > max(max_condition, max_ratio * kappa_ref)`` or
    ``cond(A) > max(max_closure_condition, max_ratio * cond(A_ref))`` (both
    dimensionless, column units of the module docstring); without ``q_ref``
    the reference terms are absent (absolute thresholds only).

    Parameters
    ----------
    robot : Robot
    q : array, shape (P, n_joints) or (n_joints,)
        Closed configurations, rad / mm.
    max_condition, max_closure_condition : float
        Absolute thresholds (>= 1).
    q_ref : array, shape (n_joints,), optional
        A well-conditioned closed configuration of the same robot (its home).
    max_ratio : float
        Factor over the reference's condition numbers (>= 1).

    Returns
    -------
    flag : array, shape (P,) bool
    PlatformJacobian
        At ``q``.

    Raises
    ------
    ValueError
        A threshold not finite or below 1; bad ``q`` or ``q_ref``; ``q_ref`` singular.
    """
    lim_k, lim_a = flag_thresholds(robot, max_condition, max_closure_condition, q_ref, max_ratio)
    pj = platform_jacobian(robot, q)
    flag: NDArray[np.bool_] = (pj.condition > lim_k) | (pj.closure_condition > lim_a)
    return flag, pj


def flag_thresholds(
    robot: Robot,
    max_condition: float = MAX_CONDITION,
    max_closure_condition: float = MAX_CLOSURE_CONDITION,
    q_ref: ArrayLike | None = None,
    max_ratio: float = MAX_CONDITION_RATIO,
) -> tuple[float, float]:
    """The limits :func:`flag_poses` applies: ``(kappa limit, cond(A) limit)``.

    ``max(max_condition, max_ratio * kappa_ref)`` and the same for the closure
    condition; the absolute thresholds alone without ``q_ref``. Parameters and
    errors as :func:`flag_poses`.
    """
    for name, v in (
        ("max_condition", max_condition),
        ("max_closure_condition", max_closure_condition),
        ("max_ratio", max_ratio),
    ):
        if not isinstance(v, int | float) or not np.isfinite(v) or v < 1:
            raise ValueError(f"{name}: {v!r} must be a finite number >= 1")
    lim_k, lim_a = float(max_condition), float(max_closure_condition)
    if q_ref is None:
        return lim_k, lim_a
    qr = np.asarray(q_ref, dtype=float)
    if qr.shape != (robot.n_joints,):
        raise ValueError(f"q_ref: shape {qr.shape}, must be ({robot.n_joints},)")
    ref = platform_jacobian(robot, qr)
    k_ref, a_ref = float(ref.condition[0]), float(ref.closure_condition[0])
    if not (np.isfinite(k_ref) and np.isfinite(a_ref)):
        raise ValueError("q_ref: singular (infinite condition); give a well-conditioned home")
    return max(lim_k, max_ratio * k_ref), max(lim_a, max_ratio * a_ref)


# ------------------------------------------------------------------- maps
@dataclass(eq=False)
class ConditionMap:
    """Platform-Jacobian condition on a grid of positions at one orientation and height.

    Attributes
    ----------
    x, y : array, shape (nx,), (ny,)
        Grid coordinates of the platform origin in B, mm.
    z : float
    R_base_platform : array, shape (3, 3)
    condition : array, shape (ny, nx)
        kappa; NaN outside the workspace (no IK branch), inf at singularities.
    """

    x: Array
    y: Array
    z: float
    R_base_platform: Array
    condition: Array

    def summary(self, max_condition: float = MAX_CONDITION) -> dict[str, Any]:
        """Reachable share, condition quantiles and share flagged."""
        c = self.condition[np.isfinite(self.condition) | np.isinf(self.condition)]
        c = c[~np.isnan(c)]
        if c.size == 0:
            return {"reachable": 0.0, "flagged": 0.0}
        fin = c[np.isfinite(c)]
        return {
            "reachable": float(c.size / self.condition.size),
            "flagged": float(np.mean(c > max_condition)),
            "condition_min": float(fin.min()) if fin.size else float("inf"),
            "condition_median": float(np.median(c)),
            "condition_p90": float(np.quantile(c, 0.9)),
        }


def _nearest_branch(robot: Robot, T: Array, q_ref: Array) -> tuple[Array, NDArray[np.bool_]]:
    """Per leg, the IK branch nearest to ``q_ref`` (wrapped angles); (P, n_joints), ok (P,)."""
    ik = inverse(robot, T)
    P = T.shape[0]
    q = np.full((P, robot.n_joints), np.nan)
    ok = np.ones(P, dtype=bool)
    rev = np.asarray(robot.revolute_mask, dtype=bool)
    for i, (lq, lv) in enumerate(zip(ik.leg_q, ik.leg_valid, strict=True)):
        sl = robot.leg_slice(i)
        d = lq - q_ref[sl][None, None, :]
        d = np.where(rev[sl], (d + np.pi) % (2 * np.pi) - np.pi, d)
        dist = np.where(lv, np.nansum(d**2, axis=-1), np.inf)
        k = np.argmin(dist, axis=1)
        good = np.isfinite(dist[np.arange(P), k])
        q[:, sl] = lq[np.arange(P), k]
        ok &= good
    return q, ok


def condition_map(
    robot: Robot,
    z: float,
    x: ArrayLike,
    y: ArrayLike,
    R_base_platform: ArrayLike | None = None,
    q_ref: ArrayLike | None = None,
) -> ConditionMap:
    """kappa on the grid ``x`` x ``y`` (mm) at height ``z`` and platform orientation ``R``.

    Parameters
    ----------
    robot : Robot
    z : float
        Height of the platform origin in B, mm.
    x, y : array, shape (nx,), (ny,)
    R_base_platform : array, shape (3, 3), default identity
    q_ref : array, shape (n_joints,), optional
        Reference configuration choosing every leg's IK branch (e.g. a home);
        default zeros.
    """
    xs = np.asarray(x, dtype=float).reshape(-1)
    ys = np.asarray(y, dtype=float).reshape(-1)
    if xs.size == 0 or ys.size == 0 or not (np.all(np.isfinite(xs)) and np.all(np.isfinite(ys))):
        raise ValueError("x, y: need finite grid coordinates")
    if not np.isfinite(z):
        raise ValueError(f"z: {z!r} must be finite")
    R = np.eye(3) if R_base_platform is None else np.asarray(R_base_platform, dtype=float)
    if R.shape != (3, 3) or se3.check_transform(se3.make_transform(R, np.zeros(3))) is not None:
        raise ValueError("R_base_platform: must be a rotation matrix (3, 3)")
    qr = np.zeros(robot.n_joints) if q_ref is None else np.asarray(q_ref, dtype=float)
    if qr.shape != (robot.n_joints,):
        raise ValueError(f"q_ref: shape {qr.shape}, must be ({robot.n_joints},)")
    X, Y = np.meshgrid(xs, ys)
    pos = np.stack([X.ravel(), Y.ravel(), np.full(X.size, float(z))], axis=1)
    T = se3.make_transform(np.broadcast_to(R, (pos.shape[0], 3, 3)), pos)
    q, ok = _nearest_branch(robot, T, qr)
    cond = np.full(pos.shape[0], np.nan)
    if ok.any():
        cond[ok] = platform_jacobian(robot, q[ok]).condition
    return ConditionMap(xs, ys, float(z), R, cond.reshape(ys.size, xs.size))


def render_png(
    maps: list[ConditionMap],
    max_condition: float = MAX_CONDITION,
    title: str | None = None,
    dpi: int = 90,
) -> bytes:
    """One panel per map: log10 of kappa, the flag level as a contour; PNG bytes."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    if not maps:
        raise ValueError("maps: need at least one condition map")
    fig = Figure(figsize=(4.2 * len(maps), 3.8))
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, len(maps), squeeze=False)[0]
    img = None
    for ax, m in zip(axes, maps, strict=True):
        c = np.where(np.isinf(m.condition), 1e6, m.condition)
        lc = np.log10(c)
        img = ax.pcolormesh(m.x, m.y, lc, shading="auto", cmap="viridis", vmin=0.0, vmax=3.0)
        if np.isfinite(lc).any() and np.nanmax(lc) > np.log10(max_condition) > np.nanmin(lc):
            ax.contour(m.x, m.y, lc, levels=[np.log10(max_condition)], colors="r", linewidths=1)
        ax.set_title(f"z = {m.z:g} mm")
        ax.set_xlabel("x (mm)")
        ax.set_ylabel("y (mm)")
        ax.set_aspect("equal")
    if img is not None:
        fig.colorbar(img, ax=list(axes), label="log10 cond(J_platform)")
    if title:
        fig.suptitle(title)
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    return buf.getvalue()
