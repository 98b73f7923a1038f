"""Forward kinematics of a modular parallel robot (thesis section 4.2), batched.

Two problems are solved:

- :func:`forward_sensor` -- every joint is known (the passive joints carry
  encoders): the leg ends follow from eq. 4.8 and the platform pose from a
  least-squares rigid fit of the platform points p''_i onto them (eqs.
  4.22-4.25; for three exactly congruent points the fit is the thesis's
  frame construction of eq. 4.25).
- :func:`forward` -- only the actuated joints are known: the passive joints
  are found by Newton-Raphson on the leg-end distance constraints
  ``|p_i - p_j| = a_ij`` (eqs. 4.16-4.21; Gauss-Newton when there are more
  constraints than passive joints), then the pose by the same rigid fit.

Conventions
-----------
Lengths in mm, angles in rad. Joint vectors are flat ``(..., n_joints)``
ordered as in :class:`kinematics.robot.Robot`; passive joint vectors are the
``robot.passive_mask`` entries in that order, actuated vectors the
``robot.actuated_mask`` entries. The distance constraints are the pairs of
:func:`constraint_pairs`: first the consecutive pairs (1-2, 2-3, ..., N-1)
with the distances ``robot.distances`` (the identified ones when present),
then every other pair (i < j) with the distance of the platform points.

Why hand-written: the problems are small (3..10 unknowns) but come in batches
of 10^4 poses; LAPACK's batched routines (``np.linalg.svd``/``eigh``/``solve``)
loop over the matrices in C at ~2-3 us each, so 10^4 SVDs alone take 30 ms.
The hot path therefore uses closed forms evaluated element-wise over the
batch: the passive joint's Rodrigues formula with precomputed axis matrices,
Cramer's rule for the 3x3 Newton step (the thesis notes that J^-1 "can be
found in symbolic form") and Horn's quaternion method for the rigid fit with
the largest eigenvalue found by Newton on the characteristic polynomial
(Theobald's QCP) and the eigenvector from the adjugate. General robots (several
passive joints in one leg, non-square systems) use the leg chains of
:meth:`Robot.leg_chain` and a batched SVD.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass
from typing import Any, ClassVar, Literal, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from kinematics import se3
from kinematics.robot import Robot
from kinematics.se3 import Array

STATUSES = ("converged", "max_iterations", "singular", "diverged")

# ----------------------------------------------------------------- results


@dataclass(frozen=True)
class SensorFK:
    """Result of :func:`forward_sensor`.

    Attributes
    ----------
    T_base_platform : array, shape (..., 4, 4)
        T_B_A, the platform frame A in the base frame B (mm).
    fit_residual : array, shape (...)
        RMS distance between the fitted platform points T_B_A p''_i and the
        leg ends p_i, mm (0 when the leg ends are congruent to p''_i).
    """

    T_base_platform: Array
    fit_residual: Array


@dataclass(frozen=True)
class FKResult:
    """Result of :func:`forward` (numerical forward kinematics).

    Attributes
    ----------
    T_base_platform : array, shape (..., 4, 4)
        T_B_A; NaN where the pose did not converge.
    q : array, shape (..., n_joints)
        All joint values: the given actuated ones and the solved passive ones
        (revolute ones wrapped to (-pi, pi]); passive entries NaN where the
        pose did not converge.
    converged : array of bool, shape (...)
    iterations : array of int, shape (...)
        Newton steps taken.
    residual : array, shape (...)
        Largest distance-constraint error ``max_k | |p_i - p_j| - a_k |`` at
        the last iterate, mm (kept also for failed poses, as a diagnostic).
    status : array of str, shape (...)
        ``"converged"``, ``"max_iterations"``, ``"singular"`` or ``"diverged"``.
    fit_residual : array, shape (...)
        RMS residual of the rigid fit, mm (non-zero when the identified leg-end
        distances disagree with the platform points); NaN where not converged.
    """

    T_base_platform: Array
    q: Array
    converged: NDArray[np.bool_]
    iterations: NDArray[np.int64]
    residual: Array
    status: NDArray[np.str_]
    fit_residual: Array


# ------------------------------------------------------------- validation


def _as_batch(x: ArrayLike, name: str, n: int) -> Array:
    """Float array with last axis n, finite; a clear ValueError naming ``name`` otherwise."""
    try:
        a = np.asarray(x, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: not a numeric array ({exc})") from None
    if a.ndim == 0 or a.shape[-1] != n:
        raise ValueError(f"{name}: shape {a.shape}, expected (..., {n})")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: contains NaN or inf")
    return a


# -------------------------------------------------------------- rigid fit


# Layout note: the hot path keeps the pose axis LAST ("pose-last", e.g. points
# as (3, N, n)), so that every element-wise operation runs over a contiguous
# row of n poses instead of over tiny trailing axes of size 3 or 4.


def _quat_to_matrix(w: Array, x: Array, y: Array, z: Array) -> Array:
    """Rotation matrices (3, 3, ...) from (not necessarily unit) quaternions, pose-last."""
    s = 2.0 / (w * w + x * x + y * y + z * z)
    return np.array(
        [
            [1.0 - s * (y * y + z * z), s * (x * y - w * z), s * (x * z + w * y)],
            [s * (x * y + w * z), 1.0 - s * (x * x + z * z), s * (y * z - w * x)],
            [s * (x * z - w * y), s * (y * z + w * x), 1.0 - s * (x * x + y * y)],
        ]
    )


_COLUMN_PAIRS = ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3))


def _minors4(a: Any) -> tuple[Array, ...]:
    """The twelve 2x2 minors of rows (0, 1) and rows (2, 3) of pose-last 4x4 matrices.

    ``s0..s5`` of rows (0, 1), then ``c0..c5`` of rows (2, 3), both over the
    column pairs (0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3).
    """
    s = [a[0][i] * a[1][j] - a[1][i] * a[0][j] for i, j in _COLUMN_PAIRS]
    c = [a[2][i] * a[3][j] - a[3][i] * a[2][j] for i, j in _COLUMN_PAIRS]
    return (*s, *c)


def _det4(a: Any) -> Array:
    """Determinant of pose-last 4x4 matrices a (4, 4, ...) by Laplace expansion in 2x2 minors."""
    s0, s1, s2, s3, s4, s5, c0, c1, c2, c3, c4, c5 = _minors4(a)
    return s0 * c5 - s1 * c4 + s2 * c3 + s3 * c2 - s4 * c1 + s5 * c0


def _adjugate4_sym(a: Any) -> list[list[Array]]:
    """Adjugate of symmetric pose-last 4x4 matrices (4, 4, ...), upper triangle computed."""
    s0, s1, s2, s3, s4, s5, _c0, c1, c2, c3, c4, c5 = _minors4(a)
    b00 = a[1][1] * c5 - a[1][2] * c4 + a[1][3] * c3
    b01 = -a[0][1] * c5 + a[0][2] * c4 - a[0][3] * c3
    b02 = a[3][1] * s5 - a[3][2] * s4 + a[3][3] * s3
    b03 = -a[2][1] * s5 + a[2][2] * s4 - a[2][3] * s3
    b11 = a[0][0] * c5 - a[0][2] * c2 + a[0][3] * c1
    b12 = -a[3][0] * s5 + a[3][2] * s2 - a[3][3] * s1
    b13 = a[2][0] * s5 - a[2][2] * s2 + a[2][3] * s1
    b22 = a[3][0] * s4 - a[3][1] * s2 + a[3][3] * s0
    b23 = -a[2][0] * s4 + a[2][1] * s2 - a[2][3] * s0
    b33 = a[2][0] * s3 - a[2][1] * s1 + a[2][2] * s0
    return [[b00, b01, b02, b03], [b01, b11, b12, b13], [b02, b12, b22, b23], [b03, b13, b23, b33]]


def _fit_rotation(S: Array, G: Array) -> Array:
    """Optimal rotation (3, 3, n) from the cross-covariance S (3, 3, n), pose-last.

    Horn's quaternion method: R(q) maximises ``q^T K q`` for the symmetric
    traceless 4x4 matrix K built from ``S_ab = sum_i X_ia Y_ib``. The largest
    eigenvalue is found by Newton on the characteristic polynomial
    ``l^4 + c2 l^2 + c1 l + c0`` from ``G = (|X|^2 + |Y|^2) / 2 >= l_max``
    (monotone: the quartic is convex beyond its last root; exact fits start
    at the root), the eigenvector as the largest column of adj(K - l I).
    """
    Sxx, Sxy, Sxz = S[0, 0], S[0, 1], S[0, 2]
    Syx, Syy, Syz = S[1, 0], S[1, 1], S[1, 2]
    Szx, Szy, Szz = S[2, 0], S[2, 1], S[2, 2]
    k01, k02, k03 = Syz - Szy, Szx - Sxz, Sxy - Syx
    k12, k13, k23 = Sxy + Syx, Szx + Sxz, Syz + Szy
    k00 = Sxx + Syy + Szz
    k11 = Sxx - Syy - Szz
    k22 = -Sxx + Syy - Szz
    k33 = -Sxx - Syy + Szz
    # Nested lists of (n,) rows, not a stacked array: the 4x4 formulas index K[i][j].
    K = [[k00, k01, k02, k03], [k01, k11, k12, k13], [k02, k12, k22, k23], [k03, k13, k23, k33]]
    c2 = -2.0 * np.sum(S * S, axis=(0, 1))
    c1 = -8.0 * (
        Sxx * (Syy * Szz - Syz * Szy)
        - Sxy * (Syx * Szz - Syz * Szx)
        + Sxz * (Syx * Szy - Syy * Szx)
    )
    c0 = _det4(K)
    lam = G.copy()
    Gs = np.maximum(G, 1e-300)
    for _ in range(60):
        lam2 = lam * lam
        f = lam2 * lam2 + c2 * lam2 + c1 * lam + c0
        df = 4.0 * lam2 * lam + 2.0 * c2 * lam + c1
        with np.errstate(divide="ignore", invalid="ignore"):
            step = np.where(df > 0.0, f / df, 0.0)
        step = np.maximum(step, 0.0)  # monotone from above; rounding must not push below
        lam = lam - step
        if not np.any(step > 1e-15 * Gs):
            break
    A = [[K[i][j] - lam if i == j else K[i][j] for j in range(4)] for i in range(4)]
    adj = _adjugate4_sym(A)
    norms = np.array([sum(adj[i][j] * adj[i][j] for i in range(4)) for j in range(4)])
    j = np.argmax(norms, axis=0)  # column norms^2 (4, n): take the largest column
    qv = np.array([np.choose(j, adj[i]) for i in range(4)])
    nmax = np.sqrt(np.max(norms, axis=0))
    bad = ~(nmax > 1e-10 * Gs**3)
    if np.any(bad):
        # Near-degenerate spectrum (e.g. collinear target points): LAPACK on those few.
        Kb = np.moveaxis(np.array(K)[:, :, bad], -1, 0)
        _, vecs = np.linalg.eigh(Kb)
        qv[:, bad] = vecs[:, :, -1].T
    return _quat_to_matrix(qv[0], qv[1], qv[2], qv[3])


def _fit_pose_last(X: Array, Y: Array) -> tuple[Array, Array]:
    """Rigid fit of constant points X (N, 3) onto Y (3, N, n): T (n, 4, 4), RMS (n,)."""
    N = X.shape[0]
    xc = X.mean(axis=0)
    Xc = X - xc
    yc = Y.mean(axis=1)  # (3, n)
    Yc = Y - yc[:, None, :]
    # S_ab = sum_i Xc_ia Yc_bi as one GEMM over (N) x (3 n).
    S = (Xc.T @ np.ascontiguousarray(Yc.transpose(1, 0, 2)).reshape(N, -1)).reshape(3, 3, -1)
    G = 0.5 * (np.sum(Xc * Xc) + np.sum(Yc * Yc, axis=(0, 1)))
    R = _fit_rotation(S, G)
    n = R.shape[-1]
    T = np.zeros((n, 4, 4))
    sse = np.zeros(n)
    for a in range(3):
        # t_a = yc_a - sum_b R_ab xc_b; residual_a,i = sum_b R_ab Xc_ib - Yc_ai
        T[:, a, 3] = yc[a] - (R[a, 0] * xc[0] + R[a, 1] * xc[1] + R[a, 2] * xc[2])
        res = R[a, 0] * Xc[:, 0:1] + R[a, 1] * Xc[:, 1:2] + R[a, 2] * Xc[:, 2:3] - Yc[a]
        sse += np.sum(res * res, axis=0)
        for b in range(3):
            T[:, a, b] = R[a, b]
    T[:, 3, 3] = 1.0
    return T, np.sqrt(sse / N)


def rigid_fit(source: ArrayLike, target: ArrayLike) -> tuple[Array, Array]:
    """Least-squares rigid transform T with ``T source_i ~ target_i`` (eqs. 4.22-4.25).

    Minimises ``sum_i |R source_i + t - target_i|^2`` over proper rotations
    (the Kabsch/Umeyama problem without scale, solved by Horn's quaternion
    method, see :func:`_fit_rotation`). For three exactly congruent points
    this equals the frame construction of eq. 4.25.

    Parameters
    ----------
    source : array, shape (N, 3) or (..., N, 3)
        Points in the moving frame (p''_i in A), N >= 3, not collinear, mm.
    target : array, shape (..., N, 3)
        The same points in the fixed frame (p_i in B), mm.

    Returns
    -------
    T : array, shape (..., 4, 4)
        T_B_A.
    rms : array, shape (...)
        RMS of ``|T source_i - target_i|`` over the points, mm.
    """
    X = np.asarray(source, dtype=float)
    Y = np.asarray(target, dtype=float)
    if X.ndim < 2 or X.shape[-1] != 3 or X.shape[-2] < 3:
        raise ValueError(f"source: shape {X.shape}, expected (..., N, 3) with N >= 3")
    if Y.ndim < 2 or Y.shape[-2:] != X.shape[-2:]:
        raise ValueError(f"target: shape {Y.shape}, expected (..., {X.shape[-2]}, 3)")
    batch = np.broadcast_shapes(X.shape[:-2], Y.shape[:-2])
    N = X.shape[-2]
    if X.ndim == 2:
        Yl = Y.reshape(-1, N, 3).transpose(2, 1, 0)  # (3, N, n)
        T, rms = _fit_pose_last(X, Yl)
        return T.reshape(*batch, 4, 4), rms.reshape(batch)
    Xb = np.broadcast_to(X, (*batch, N, 3)).reshape(-1, N, 3)
    Yb = np.broadcast_to(Y, (*batch, N, 3)).reshape(-1, N, 3)
    xc, yc = Xb.mean(axis=1), Yb.mean(axis=1)
    Xc, Yc = Xb - xc[:, None], Yb - yc[:, None]
    S = np.einsum("nia,nib->abn", Xc, Yc)
    G = 0.5 * (np.sum(Xc * Xc, axis=(1, 2)) + np.sum(Yc * Yc, axis=(1, 2)))
    R = np.moveaxis(_fit_rotation(S, G), -1, 0)  # (n, 3, 3)
    t = yc - np.einsum("nab,nb->na", R, xc)
    fitted = np.einsum("nab,nib->nia", R, Xb) + t[:, None]
    rms = np.sqrt(np.mean(np.sum((fitted - Yb) ** 2, axis=-1), axis=-1))
    T = np.zeros((Xb.shape[0], 4, 4))
    T[:, :3, :3] = R
    T[:, :3, 3] = t
    T[:, 3, 3] = 1.0
    return T.reshape(*batch, 4, 4), rms.reshape(batch)


# ------------------------------------------------------- constraint layout


def constraint_pairs(robot: Robot) -> tuple[NDArray[np.int64], Array]:
    """Leg-end pairs of the distance constraints and their target distances.

    Returns
    -------
    pairs : int array, shape (K, 2)
        First the consecutive pairs (0, 1), (1, 2), ..., (N-1, 0), then the
        other pairs (i, j), i < j; K = N (N - 1) / 2.
    a : array, shape (K,)
        Target distances a_ij, mm: ``robot.distances`` for the consecutive
        pairs (identified values when present), ``|p''_i - p''_j|`` otherwise.
    """
    N = robot.n_legs
    cons = [(i, (i + 1) % N) for i in range(N)] if N > 2 else [(0, 1)]
    seen = {frozenset(p) for p in cons}
    rest = [(i, j) for i in range(N) for j in range(i + 1, N) if frozenset((i, j)) not in seen]
    pairs = np.array(cons + rest, dtype=np.int64).reshape(-1, 2)
    P = np.asarray(robot.platform_points, dtype=float)
    a = np.linalg.norm(P[pairs[:, 0]] - P[pairs[:, 1]], axis=1)
    a[: len(cons)] = robot.distances[: len(cons)]
    return pairs, a


def _check_robot(robot: Robot) -> None:
    N = robot.n_legs
    if N < 3:
        raise ValueError(f"robot.legs: {N} legs, forward kinematics needs at least 3")
    P = np.asarray(robot.platform_points, dtype=float)
    if P.shape != (N, 3):
        raise ValueError(f"robot.platform_points: shape {P.shape}, expected ({N}, 3)")
    Pc = P - P.mean(axis=0)
    sv = np.linalg.svd(Pc, compute_uv=False)
    if sv[0] == 0.0 or sv[1] < 1e-9 * sv[0]:
        raise ValueError("robot.platform_points: collinear, the platform pose is not determined")
    m = int(np.count_nonzero(robot.passive_mask))
    if m > 3 * N - 6:
        raise ValueError(
            f"robot: {m} passive joints but only {3 * N - 6} independent leg-end distances; "
            "the actuated joints do not determine the passive ones"
        )


# ---------------------------------------------------- analytic Jacobians


def leg_end_jacobian(robot: Robot, q: ArrayLike) -> tuple[Array, Array]:
    """Leg ends and their derivatives w.r.t. every joint (eqs. 4.8, 4.12).

    ``d p_i / d q_l = (T_B_l hat(s_l) T_B_l^-1) p_i`` (homogeneous), the
    spatial twist of joint l applied to p_i; zero for joints of other legs.

    Parameters
    ----------
    q : array, shape (..., n_joints)

    Returns
    -------
    p : array, shape (..., N, 3)
        Leg ends in B, mm.
    dp : array, shape (..., N, 3, n_joints)
        mm/rad (revolute) or mm/mm (prismatic).
    """
    q = _as_batch(q, "q", robot.n_joints)
    p = np.empty((*q.shape[:-1], robot.n_legs, 3))
    dp = np.zeros((*q.shape[:-1], robot.n_legs, 3, robot.n_joints))
    for i, leg in enumerate(robot.legs):
        sl = robot.leg_slice(i)
        T = robot.leg_chain(i, q[..., sl])  # (..., n_i, 4, 4) = T_B_ij
        pi = se3.transform_points(T[..., -1, :, :], leg.leg_end)
        p[..., i, :] = pi
        R = T[..., :3, :3]
        w_s = np.einsum("...jab,jb->...ja", R, leg.twists[:, 3:])
        v_s = np.einsum("...jab,jb->...ja", R, leg.twists[:, :3]) + np.cross(T[..., :3, 3], w_s)
        d = np.cross(w_s, pi[..., None, :]) + v_s  # (..., n_i, 3)
        dp[..., i, :, sl] = np.swapaxes(d, -1, -2)
    return p, dp


def _distance_rows(p: Array, dp: Array, pairs: NDArray[np.int64], a: Array) -> tuple[Array, Array]:
    """Residuals |p_i - p_j| - a and their Jacobian rows (eqs. 4.13-4.19)."""
    d = p[..., pairs[:, 0], :] - p[..., pairs[:, 1], :]
    L = np.sqrt(np.sum(d * d, axis=-1))
    e = d / L[..., None]
    J = np.einsum("...ka,...kaj->...kj", e, dp[..., pairs[:, 0], :, :] - dp[..., pairs[:, 1], :, :])
    return L - a, J


def passive_jacobian(robot: Robot, q: ArrayLike) -> tuple[Array, Array]:
    """Distance-constraint residuals and their Jacobian w.r.t. the passive joints.

    Row k of J is ``d|p_i - p_j| / d q_passive`` for pair k of
    :func:`constraint_pairs` -- the matrix J of eq. 4.19 (generalised to N
    legs and any number of passive joints), analytic via
    :func:`leg_end_jacobian`.

    Parameters
    ----------
    q : array, shape (..., n_joints)
        All joint values.

    Returns
    -------
    residual : array, shape (..., K)
        ``|p_i - p_j| - a_ij``, mm.
    J : array, shape (..., K, m)
        m = number of passive joints, mm/rad.
    """
    pairs, a = constraint_pairs(robot)
    p, dp = leg_end_jacobian(robot, q)
    r, J = _distance_rows(p, dp[..., robot.passive_mask], pairs, a)
    return r, J


# ------------------------------------------------------------ sensor FK


def forward_sensor(robot: Robot, q: ArrayLike) -> SensorFK:
    """Platform pose from all joint values, measured passive ones included (eqs. 4.8, 4.22-4.25).

    The leg ends p_i follow from eq. 4.8, then T_B_A from the least-squares
    rigid fit of the platform points p''_i onto them (:func:`rigid_fit`).

    Parameters
    ----------
    q : array, shape (..., n_joints)
        Actuated and passive joint values, rad / mm.

    Returns
    -------
    SensorFK
        ``T_base_platform`` (..., 4, 4) and ``fit_residual`` (...) RMS mm.
    """
    _check_robot(robot)
    qa = _as_batch(q, "q", robot.n_joints)
    lead = qa.shape[:-1]
    prep = _Prepared.of(robot)
    p = prep.leg_ends_last(qa.reshape(-1, robot.n_joints).T)  # (3, N, n)
    T, rms = _fit_pose_last(np.asarray(robot.platform_points, dtype=float), p)
    return SensorFK(T_base_platform=T.reshape(*lead, 4, 4), fit_residual=rms.reshape(lead))


# ------------------------------------------------- precomputed structure


@dataclass(frozen=True)
class _DyadConst:
    T0: Array  # (4, 4)
    S1: Array  # hat(s) / omega
    S2: Array  # S1 @ S1 (zero for prismatic)
    S3: Array  # S1^3 + S1 (zero for prismatic joints and for axes through the origin)
    omega: float  # |w| (revolute) or 1 (prismatic)
    revolute: bool
    has_s3: bool


def _dyad_const(T0: Array, twist: Array) -> _DyadConst:
    w = float(np.linalg.norm(twist[3:]))
    S = se3.hat(twist)
    T0 = np.asarray(T0, dtype=float)
    if w > 0.5:
        S1 = S / w
        S2 = S1 @ S1
        S3 = S2 @ S1 + S1
        return _DyadConst(T0, S1, S2, S3, w, True, bool(np.any(np.abs(S3) > 0.0)))
    z = np.zeros((4, 4))
    return _DyadConst(T0, S, z, z, 1.0, False, False)


def _coef(q: Array, omega: Array | float, revolute: Array | bool) -> tuple[Array, ...]:
    """exp(hat(s) q) = I + f1 S1 + f2 S2 + f3 S3 (eqs. 4.5-4.6) and df/dq.

    Revolute (theta = |w| q): f = (sin, 1 - cos, theta - sin); prismatic: f = (q, 0, 0).
    """
    th = omega * q
    s, c = np.sin(th), np.cos(th)
    f1 = np.where(revolute, s, q)
    f2 = np.where(revolute, 1.0 - c, 0.0)
    f3 = np.where(revolute, th - s, 0.0)
    g1 = np.where(revolute, omega * c, 1.0)
    g2 = np.where(revolute, omega * s, 0.0)
    g3 = np.where(revolute, omega * (1.0 - c), 0.0)
    return f1, f2, f3, g1, g2, g3


def _exp_apply(dc: _DyadConst, q: Array, x: Array) -> Array:
    """exp(hat(s) q) x for homogeneous points x: (4,) constant or (4, ..., n), q (n,)."""
    if dc.revolute:
        th = q if dc.omega == 1.0 else dc.omega * q
        sn = np.sin(th)
        terms = [(sn, dc.S1), (1.0 - np.cos(th), dc.S2)]
        if dc.has_s3:
            terms.append((th - sn, dc.S3))
    else:
        terms = [(q, dc.S1)]
    if x.ndim == 1:
        out = np.broadcast_to(x[:, None], (4, q.size)).copy()
        for f, Sk in terms:
            out += (Sk @ x)[:, None] * f
        return out
    out = x.copy()
    for f, Sk in terms:
        out += _lmul(Sk, x) * f
    return out


def _lmul(M: Array, x: Array) -> Array:
    """M (4, 4) @ x (4, ...) as one GEMM."""
    return (M @ x.reshape(4, -1)).reshape(x.shape)


class _Prepared:
    """Per-robot constants of the fast path (cached per robot object)."""

    _cache: ClassVar[weakref.WeakKeyDictionary[Robot, _Prepared]] = weakref.WeakKeyDictionary()

    def __init__(self, robot: Robot) -> None:
        self.robot = robot
        self.dyads = [[_dyad_const(d.T0, d.twist) for d in leg.dyads] for leg in robot.legs]
        self.pairs, self.a = constraint_pairs(robot)
        passive = robot.passive_mask
        self.m = int(np.count_nonzero(passive))
        self.n_act = robot.n_joints - self.m
        self.act_idx = np.flatnonzero(robot.actuated_mask)
        self.pas_idx = np.flatnonzero(passive)
        per_leg = [int(np.count_nonzero(passive[robot.leg_slice(i)])) for i in range(robot.n_legs)]
        # Fast path: at most one passive joint per leg.
        self.single = all(k <= 1 for k in per_leg)
        self.square3 = self.m == 3 and len(self.pairs) == 3
        self.leg_passive_local = [
            (int(np.flatnonzero(passive[robot.leg_slice(i)])[0]) if per_leg[i] == 1 else -1)
            for i in range(robot.n_legs)
        ]
        legs_with = [i for i in range(robot.n_legs) if per_leg[i] == 1]
        self.legs_with = np.array(legs_with, dtype=np.int64)
        col_of_leg = {leg: c for c, leg in enumerate(legs_with)}
        K = len(self.pairs)
        # Single path: J[k, col(leg)] gets +e_k.dp from pairs[k, 0] and -e_k.dp from pairs[k, 1].
        self.rows_i = np.array([k for k in range(K) if self.pairs[k, 0] in col_of_leg], np.int64)
        self.cols_i = np.array([col_of_leg[int(self.pairs[k, 0])] for k in self.rows_i], np.int64)
        self.rows_j = np.array([k for k in range(K) if self.pairs[k, 1] in col_of_leg], np.int64)
        self.cols_j = np.array([col_of_leg[int(self.pairs[k, 1])] for k in self.rows_j], np.int64)
        pdc = [self.dyads[i][self.leg_passive_local[i]] for i in legs_with]
        self.p_omega = np.array([d.omega for d in pdc])[:, None]
        self.p_revolute = np.array([d.revolute for d in pdc], dtype=bool)[:, None]
        self.p_has_s3 = any(d.has_s3 for d in pdc)
        self.p_all_revolute = bool(np.all(self.p_revolute))
        self.p_unit = bool(np.all(self.p_omega == 1.0))
        self.rows_i_all = bool(np.array_equal(self.rows_i, np.arange(K)))
        self.rows_j_all = bool(np.array_equal(self.rows_j, np.arange(K)))
        self.cols_i_ident = bool(np.array_equal(self.cols_i, np.arange(len(self.cols_i))))
        self.points = np.asarray(robot.platform_points, dtype=float)
        self.cyclic3 = (
            self.single
            and robot.n_legs == 3
            and self.m == 3
            and self.pairs.tolist() == [[0, 1], [1, 2], [2, 0]]
        )
        self.solve = _step_cramer3 if self.square3 else _step_lstsq

    @classmethod
    def of(cls, robot: Robot) -> _Prepared:
        prep = cls._cache.get(robot)
        if prep is None:
            prep = cls(robot)
            cls._cache[robot] = prep
        return prep

    # -- chain pieces, pose-last, q as (n_joints, n)
    def _suffix(self, i: int, qT: Array, start: int) -> Array:
        """E_start T0_(start+1) ... T0_n E_n p'_i (homogeneous) in frame ``start``: (4, n).

        With ``start = -1`` the whole chain including T0_1 (the leg end in B).
        """
        ds = self.dyads[i]
        off = self.robot.leg_slice(i).start
        x = np.append(self.robot.legs[i].leg_end, 1.0)
        for j in range(len(ds) - 1, max(start, 0) - 1, -1):
            x = _exp_apply(ds[j], qT[off + j], x)
            if j > start:
                x = ds[j].T0 @ x
        if x.ndim == 1:
            x = np.broadcast_to(x[:, None], (4, qT.shape[1]))
        return x

    def leg_ends_last(self, qT: Array) -> Array:
        """All leg ends from all joints (eq. 4.8), pose-last: qT (n_joints, n) -> (3, N, n)."""
        return np.stack([self._suffix(i, qT, -1)[:3] for i in range(self.robot.n_legs)], axis=1)

    def _prefix_apply(self, i: int, qT: Array, upto: int, V: Array) -> Array:
        """T0_1 E_1 ... E_(upto-1) T0_upto applied to stacked vectors V (4, k, n)."""
        ds = self.dyads[i]
        off = self.robot.leg_slice(i).start
        V = _lmul(ds[upto].T0, V)
        for j in range(upto - 1, -1, -1):
            V = _exp_apply(ds[j], qT[off + j], V)
            V = _lmul(ds[j].T0, V)
        return V

    def single_terms(self, qT: Array) -> tuple[Array, Array, Array, Array]:
        """Legs with one passive joint: p = p0 + f1 A + f2 B + f3 C, each (3, L, n).

        g = leg end in the passive dyad's frame (after its exp); p0, A, B, C
        are the prefix chain (up to the passive dyad's T0) applied to g,
        S1 g, S2 g, S3 g -- all stacked and pushed through the chain at once.
        """
        n = qT.shape[1]
        L = len(self.legs_with)
        p0 = np.empty((3, L, n))
        A = np.empty_like(p0)
        B = np.empty_like(p0)
        C = np.zeros_like(p0)
        for c, i in enumerate(self.legs_with.tolist()):
            loc = self.leg_passive_local[i]
            ds = self.dyads[i]
            g = self._suffix(i, qT, loc + 1)  # (4, n), without T0_(loc+1)
            g = ds[loc + 1].T0 @ g if loc + 1 < len(ds) else g
            dc = ds[loc]
            parts = [g, dc.S1 @ g, dc.S2 @ g] + ([dc.S3 @ g] if dc.has_s3 else [])
            V = self._prefix_apply(i, qT, loc, np.stack(parts, axis=1))
            p0[:, c] = V[:3, 0]
            A[:, c] = V[:3, 1]
            B[:, c] = V[:3, 2]
            if dc.has_s3:
                C[:, c] = V[:3, 3]
        return p0, A, B, C

    def fixed_ends(self, qT: Array) -> Array:
        """Leg ends of the legs without passive joints, (3, N, n) (others zero)."""
        p = np.zeros((3, self.robot.n_legs, qT.shape[1]))
        for i in range(self.robot.n_legs):
            if self.leg_passive_local[i] < 0:
                p[:, i] = self._suffix(i, qT, -1)[:3]
        return p


# ------------------------------------------------------------ evaluators


class _SingleEval:
    """Residuals/Jacobian when every leg has at most one passive joint (closed form), pose-last.

    With the actuated joints fixed, leg i's end is
    ``p_i(q) = p0 + f1(q) A + f2(q) B + f3(q) C`` (Rodrigues, eq. 4.6, pushed
    through the constant parts of eq. 4.8), and
    ``dp_i/dq = T_B_i hat(s_i) T_B_i^-1 p_i = f1' A + f2' B + f3' C``
    (eq. 4.12); both cost a few element-wise operations per iteration.
    """

    def __init__(self, prep: _Prepared, qT: Array) -> None:
        self.prep = prep
        self.p0, self.A, self.B, self.C = prep.single_terms(qT)
        all_legs = len(prep.legs_with) == prep.robot.n_legs
        self.pfix = None if all_legs else prep.fixed_ends(qT)

    def take(self, keep: NDArray[np.int64]) -> None:
        self.p0, self.A, self.B, self.C = (x[..., keep] for x in (self.p0, self.A, self.B, self.C))
        if self.pfix is not None:
            self.pfix = self.pfix[..., keep]

    def _legs(self, qp: Array) -> tuple[Array, Array, Array]:
        """Leg ends p (3, N, n) and dp/dq of the legs with a passive joint (3, L, n)."""
        pr = self.prep
        if pr.p_all_revolute:
            th = qp if pr.p_unit else pr.p_omega * qp
            sn, cs = np.sin(th), np.cos(th)
            f1, f2 = sn, 1.0 - cs
            g1, g2 = (cs, sn) if pr.p_unit else (pr.p_omega * cs, pr.p_omega * sn)
            f3, g3 = th - sn, (f2 if pr.p_unit else pr.p_omega * f2)
        else:
            f1, f2, f3, g1, g2, g3 = _coef(qp, pr.p_omega, pr.p_revolute)
        pl = self.p0 + f1 * self.A
        pl += f2 * self.B
        dpl = g1 * self.A
        dpl += g2 * self.B
        if pr.p_has_s3:
            pl += f3 * self.C
            dpl += g3 * self.C
        if self.pfix is None:
            return pl, dpl, pl
        p = self.pfix.copy()
        p[:, pr.legs_with] = pl
        return pl, dpl, p

    def __call__(self, qp: Array) -> tuple[Array, Array, Array, Array]:
        """Residuals (K, n), Jacobian (K, m, n), leg ends (3, N, n), |dp/dq|_F (n,)."""
        pr = self.prep
        _, dpl, p = self._legs(qp)
        d = p[:, pr.pairs[:, 0]]
        d -= p[:, pr.pairs[:, 1]]  # (3, K, n)
        L = np.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
        d /= L
        K, n = L.shape
        J = np.zeros((K, pr.m, n))
        ei = d if pr.rows_i_all else d[:, pr.rows_i]
        ej = d if pr.rows_j_all else d[:, pr.rows_j]
        di = dpl if pr.cols_i_ident else dpl[:, pr.cols_i]
        J[pr.rows_i, pr.cols_i] = ei[0] * di[0] + ei[1] * di[1] + ei[2] * di[2]
        dj = dpl[:, pr.cols_j]
        J[pr.rows_j, pr.cols_j] -= ej[0] * dj[0] + ej[1] * dj[1] + ej[2] * dj[2]
        L -= pr.a[:, None]
        dn = np.sqrt(np.sum(dpl * dpl, axis=(0, 1)))
        return L, J, p, dn

    def newton(self, qp: Array) -> tuple[Array, Array, Array, Array]:
        """Residuals (K, n), Newton step (m, n), 1/(|D|_F |J^-1|_F) (n,), leg ends (3, N, n)."""
        pr = self.prep
        if not pr.cyclic3:
            r, J, p, dn = self(qp)
            step, rcond = pr.solve(J, r, dn)
            return r, step, rcond, p
        # Three legs, one passive joint each, pairs (0,1), (1,2), (2,0): row k of J has
        # a_k = e_k.dp_k in column k and b_k = -e_k.dp_(k+1) in column k+1 (eq. 4.19), so
        # det J = a0 a1 a2 + b0 b1 b2 and the adjugate has nine short products.
        _, dp, p = self._legs(qp)
        d = p - p[:, _NEXT3]
        L = np.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
        d /= L
        a = np.sum(d * dp, axis=0)
        b = -np.sum(d * dp[:, _NEXT3], axis=0)
        a0, a1, a2 = a
        b0, b1, b2 = b
        L -= pr.a[:, None]
        r0, r1, r2 = L
        c00, c01, c02 = a1 * a2, -b0 * a2, b0 * b1
        c10, c11, c12 = b1 * b2, a0 * a2, -a0 * b1
        c20, c21, c22 = -a1 * b2, b0 * b2, a0 * a1
        det = a0 * c00 + b0 * c10
        adjn2 = c00 * c00 + c01 * c01 + c02 * c02 + c10 * c10 + c11 * c11
        adjn2 += c12 * c12 + c20 * c20 + c21 * c21 + c22 * c22
        dn2 = np.sum(dp * dp, axis=(0, 1))
        with np.errstate(divide="ignore", invalid="ignore"):
            rcond = np.abs(det) / np.sqrt(dn2 * adjn2)
            m = -1.0 / det
            step = np.array(
                [
                    (c00 * r0 + c01 * r1 + c02 * r2) * m,
                    (c10 * r0 + c11 * r1 + c12 * r2) * m,
                    (c20 * r0 + c21 * r1 + c22 * r2) * m,
                ]
            )
        return L, step, rcond, p


_NEXT3 = np.array([1, 2, 0])


class _GeneralEval:
    """Residuals/Jacobian from the full leg chains (any number of passive joints per leg)."""

    def __init__(self, prep: _Prepared, qT: Array) -> None:
        self.prep = prep
        self.q = np.ascontiguousarray(qT.T)

    def take(self, keep: NDArray[np.int64]) -> None:
        self.q = self.q[keep]

    def __call__(self, qp: Array) -> tuple[Array, Array, Array, Array]:
        pr = self.prep
        self.q[:, pr.pas_idx] = qp.T
        p, dp = leg_end_jacobian(pr.robot, self.q)
        dpp = dp[..., pr.pas_idx]
        r, J = _distance_rows(p, dpp, pr.pairs, pr.a)
        dn = np.sqrt(np.sum(dpp * dpp, axis=(1, 2, 3)))
        return r.T, J.transpose(1, 2, 0), p.transpose(2, 1, 0), dn

    def newton(self, qp: Array) -> tuple[Array, Array, Array, Array]:
        """Residuals (K, n), step (m, n), 1/(|D|_F |J^+|_F) (n,), leg ends (3, N, n)."""
        r, J, p, dn = self(qp)
        step, rcond = self.prep.solve(J, r, dn)
        return r, step, rcond, p


def _step_cramer3(J: Array, r: Array, dn: Array) -> tuple[Array, Array]:
    """Newton step -J^-1 r for pose-last J (3, 3, n) by the adjugate, and 1/(dn |J^-1|_F)."""
    a, b, c = J[0, 0], J[0, 1], J[0, 2]
    d, e, f = J[1, 0], J[1, 1], J[1, 2]
    g, h, k = J[2, 0], J[2, 1], J[2, 2]
    A00, A01, A02 = e * k - f * h, c * h - b * k, b * f - c * e
    A10, A11, A12 = f * g - d * k, a * k - c * g, c * d - a * f
    A20, A21, A22 = d * h - e * g, b * g - a * h, a * e - b * d
    det = a * A00 + b * A10 + c * A20
    r0, r1, r2 = r[0], r[1], r[2]
    adjn = np.sqrt(
        A00 * A00 + A01 * A01 + A02 * A02 + A10 * A10 + A11 * A11
        + A12 * A12 + A20 * A20 + A21 * A21 + A22 * A22
    )  # fmt: skip
    with np.errstate(divide="ignore", invalid="ignore"):
        rcond = np.abs(det) / (dn * adjn)
        inv_det = -1.0 / det
        step = np.array(
            [
                (A00 * r0 + A01 * r1 + A02 * r2) * inv_det,
                (A10 * r0 + A11 * r1 + A12 * r2) * inv_det,
                (A20 * r0 + A21 * r1 + A22 * r2) * inv_det,
            ]
        )
    return step, np.nan_to_num(rcond, nan=0.0)


def _step_lstsq(J: Array, r: Array, dn: Array) -> tuple[Array, Array]:
    """Gauss-Newton step -J^+ r (batched SVD) and 1/(dn |J^+|_F), pose-last."""
    Jn = np.moveaxis(J, -1, 0)  # (n, K, m)
    if not np.all(np.isfinite(Jn)):
        Jn = np.nan_to_num(Jn, nan=0.0, posinf=0.0, neginf=0.0)
    U, S, Vt = np.linalg.svd(Jn, full_matrices=False)
    smax = S[:, :1]
    ok = smax * 1e-300 < S
    Sinv = np.where(ok, 1.0 / np.where(ok, S, 1.0), 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        rcond = np.where(
            np.all(ok, axis=1),
            1.0 / (dn * np.sqrt(np.sum(Sinv * Sinv, axis=1))),
            0.0,
        )
    ur = np.einsum("nka,kn->na", U, r)
    step = -np.einsum("nab,na->bn", Vt, ur * Sinv)
    return step, rcond


# ---------------------------------------------------------- numerical FK

_CONVERGED, _MAXIT, _SINGULAR, _DIVERGED = range(4)


_BLOCK = 4096


class _Newton(NamedTuple):
    """The settings of the Newton iteration (see :func:`forward`)."""

    use_single: bool  # the one-matrix evaluation of single-passive-joint legs
    tol: float
    max_iter: int
    singular_tol: float


def _newton_block(
    prep: _Prepared, qT: Array, newton: _Newton
) -> tuple[NDArray[np.int64], NDArray[np.int64], Array, Array, Array]:
    """Newton/Gauss-Newton on one block of poses (pose-last), see :func:`forward`.

    Returns status codes, iterations, residuals (n,), the passive joints
    (m, n) (NaN unless converged, revolute ones wrapped) and the leg ends
    (3, N, n) of the converged poses.
    """
    use_single, tol, max_iter, singular_tol = newton
    P = qT.shape[1]
    ev: _SingleEval | _GeneralEval = _SingleEval(prep, qT) if use_single else _GeneralEval(prep, qT)
    div_limit = 1e3 * float(np.max(prep.a))
    code = np.full(P, _MAXIT, dtype=np.int64)
    iters = np.zeros(P, dtype=np.int64)
    resid = np.full(P, np.nan)
    q_out = np.full((prep.m, P), np.nan)
    p_out = np.full((3, prep.robot.n_legs, P), np.nan)
    idx = np.arange(P)
    qp = qT[prep.pas_idx].copy()  # (m, n) working set, shrinks as poses finish
    for it in range(max_iter + 1):
        if idx.size == 0:
            break
        r, step, rcond, p = ev.newton(qp)
        err = np.max(np.abs(r), axis=0)
        resid[idx] = err
        iters[idx] = it
        conv = err <= tol  # False for NaN
        div = ~(err <= div_limit)  # also NaN / inf
        sing = ~div & ~(rcond >= singular_tol)  # NaN rcond counts as singular
        if it < max_iter:
            div |= ~sing & ~conv & ~np.isfinite(step).all(axis=0)
        done = conv | div | sing
        if not done.any():
            if it == max_iter:
                break
            qp += step
            continue
        good = conv & ~sing & ~div
        gi = idx[good]
        code[gi] = _CONVERGED
        q_out[:, gi] = qp[:, good]
        p_out[:, :, gi] = p[:, :, good]
        code[idx[sing & ~div]] = _SINGULAR
        code[idx[div]] = _DIVERGED
        if it == max_iter:
            break
        keep = np.flatnonzero(~done)
        idx = idx[keep]
        qp = qp[:, keep] + step[:, keep]
        ev.take(keep)
    # Revolute passive joints wrapped to (-pi, pi].
    rev = prep.robot.revolute_mask[prep.pas_idx]
    q_out[rev] = np.pi - np.mod(np.pi - q_out[rev], 2.0 * np.pi)
    return code, iters, resid, q_out, p_out


def _start_joints(
    prep: _Prepared, n_joints: int, q_actuated: ArrayLike, q_passive0: ArrayLike | None
) -> tuple[Array, tuple[int, ...]]:
    """``forward``'s start: all joints as ``(n_joints, P)`` (passive: the guess), batch shape."""
    qa = _as_batch(q_actuated, "q_actuated", prep.n_act)
    lead = qa.shape[:-1]
    qa2 = qa.reshape(-1, prep.n_act)
    P, m = qa2.shape[0], prep.m
    if q_passive0 is None:
        q0 = np.zeros((P, m))
    else:
        q0a = _as_batch(q_passive0, "q_passive0", m)
        try:
            q0 = np.broadcast_to(q0a, (*lead, m)).reshape(P, m)
        except ValueError:
            raise ValueError(
                f"q_passive0: shape {q0a.shape}, expected ({m},) or {(*lead, m)}"
            ) from None
    qT = np.empty((n_joints, P))
    qT[prep.act_idx] = qa2.T
    qT[prep.pas_idx] = q0.T
    return qT, lead


def _check_forward_options(tol: float, max_iter: int, singular_tol: float, method: str) -> None:
    """Raise ``ValueError`` naming the first bad option of ``forward``."""
    if not (np.isfinite(tol) and tol > 0):
        raise ValueError(f"tol: {tol!r}, must be a positive number (mm)")
    if isinstance(max_iter, bool) or not isinstance(max_iter, int | np.integer) or max_iter < 0:
        raise ValueError(f"max_iter: {max_iter!r}, must be an integer >= 0")
    if not (0.0 <= singular_tol < 1.0):
        raise ValueError(f"singular_tol: {singular_tol!r}, must be in [0, 1)")
    if method not in ("auto", "general"):
        raise ValueError(f"method: {method!r}, must be 'auto' or 'general'")


def _solve_in_blocks(
    prep: _Prepared, qT: Array, newton: _Newton
) -> tuple[NDArray[np.int64], NDArray[np.int64], Array, Array, Array, Array]:
    """Newton on blocks of poses, then the platform fit of the converged ones.

    ``qT`` (n_joints, P) holds the actuated values and the passive start.
    Returns status codes, iterations, residuals (P,), T_base_platform
    (P, 4, 4; NaN unless converged), fit residuals (P,) and the joints
    (n_joints, P).
    """
    P = qT.shape[1]
    code = np.empty(P, dtype=np.int64)
    iters = np.empty(P, dtype=np.int64)
    resid = np.empty(P)
    T = np.full((P, 4, 4), np.nan)
    fit = np.full(P, np.nan)
    q_res = qT.copy()
    # Blocks of poses keep the working arrays in cache (about 2x faster than one 10^4 batch).
    size = -(-P // max(1, -(-P // _BLOCK)))  # equal blocks of at most _BLOCK poses
    for b0 in range(0, P, size):
        sl = slice(b0, min(P, b0 + size))
        c, it, res, qo, po = _newton_block(prep, qT[:, sl], newton)
        code[sl], iters[sl], resid[sl] = c, it, res
        q_res[prep.pas_idx, sl] = qo
        ok_b = c == _CONVERGED
        if np.any(ok_b):
            Tb, fb = _fit_pose_last(prep.points, po[:, :, ok_b])
            T[sl][ok_b], fit[sl][ok_b] = Tb, fb
    return code, iters, resid, T, fit, q_res


def forward(
    robot: Robot,
    q_actuated: ArrayLike,
    q_passive0: ArrayLike | None = None,
    tol: float = 1e-10,
    max_iter: int = 50,
    singular_tol: float = 1e-6,
    method: Literal["auto", "general"] = "auto",
) -> FKResult:
    """Numerical forward kinematics: actuated joints -> passive joints -> platform pose.

    Newton-Raphson ``q_{k+1} = q_k - J^-1 r(q_k)`` on the leg-end distance
    constraints ``r_k = |p_i - p_j| - a_ij`` (eqs. 4.16-4.21), with the
    analytic Jacobian of :func:`passive_jacobian`; Gauss-Newton
    (``-J^+ r``) when there are more constraints than passive joints. Then
    T_B_A by :func:`rigid_fit` of p''_i onto the leg ends (eqs. 4.22-4.25).
    Batched and vectorised; poses stop being updated once they are done.

    Parameters
    ----------
    robot : Robot
        N >= 3 legs, at most 3N - 6 passive joints.
    q_actuated : array, shape (..., n_actuated)
        Actuated joint values in ``robot.actuated_mask`` order, rad / mm.
    q_passive0 : array, shape (m,) or (..., m), optional
        Initial guess of the passive joints (``robot.passive_mask`` order).
        Default: zeros, i.e. the robot's q = 0 configuration. Newton finds
        the assembly mode nearest to the guess: pass a home configuration or,
        along a trajectory, the previous solution.
    tol : float
        Convergence when ``max_k |r_k| <= tol`` (mm).
    max_iter : int
        Newton steps before giving up (status ``"max_iterations"``).
    singular_tol : float
        The pose is reported ``"singular"`` when ``1 / (|D|_F |J^+|_F)`` drops
        below this at an iterate or at the solution; J is the passive
        Jacobian (eq. 4.19) and D the leg-end velocities ``dp_i/dq`` of the
        passive joints (the scale J is measured against, so that J -> 0 counts
        as singular; for a well-conditioned pose the ratio is ~0.1..1).
    method : {"auto", "general"}
        ``"auto"`` uses the closed-form path when every leg has at most one
        passive joint; ``"general"`` forces the leg-chain path (same result).

    Returns
    -------
    FKResult
        Status per pose: ``"converged"``; ``"max_iterations"`` (e.g. an
        unreachable or inconsistent actuated set); ``"singular"`` (Jacobian
        near-singular: the solution is not locally unique or not reliable);
        ``"diverged"`` (non-finite values or a residual above 1000 times the
        largest leg-end distance). Non-converged poses get NaN in
        ``T_base_platform``, ``fit_residual`` and the passive entries of ``q``.

    Raises
    ------
    ValueError
        Bad shapes or values, naming the argument; a robot whose passive
        joints are not determined by its actuated ones.
    """
    _check_robot(robot)
    prep = _Prepared.of(robot)
    qT, lead = _start_joints(prep, robot.n_joints, q_actuated, q_passive0)
    _check_forward_options(tol, max_iter, singular_tol, method)
    use_single = method == "auto" and prep.single
    if prep.m == 0:
        max_iter = 0  # nothing to solve: only the consistency of the actuated set is checked
    code, iters, resid, T, fit, q_res = _solve_in_blocks(
        prep, qT, _Newton(use_single, tol, max_iter, singular_tol)
    )
    return FKResult(
        T_base_platform=T.reshape(*lead, 4, 4),
        q=q_res.T.reshape(*lead, robot.n_joints),
        converged=(code == _CONVERGED).reshape(lead),
        iterations=iters.reshape(lead),
        residual=resid.reshape(lead),
        status=np.array(STATUSES)[code].reshape(lead),
        fit_residual=fit.reshape(lead),
    )
