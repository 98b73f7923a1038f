"""Inverse kinematics of modular parallel robots (section 4.3), batched.

Given the platform pose ``T_B_A``, the leg ends are ``p_i = T_B_A p''_i``
(eq. 4.22) and every leg is solved as an independent serial chain
(section 4.3.2):

- **closed form** (:func:`leg_method` returns ``"closed-form"``) when the leg
  is R-R-R ending in the sphere, its first two joint axes intersect at a
  point ``r`` and are not parallel, and neither the leg end nor ``r`` lies on
  the third axis. Joint 3 comes from Paden-Kahan subproblem 3
  (``|exp(xi3 q3) P0 - r| = |p - r|``, eqs. 4.30-4.36), joints 1-2 from
  subproblem 2 (eqs. 4.37-4.55). Up to 4 branches per leg, in fixed slots
  ``b = 2 e + s``: ``e = 0/1`` is the ``+/-`` sign of the acos of eq. 4.36
  (elbow), ``s = 0/1`` the ``+/-`` sign of gamma of eq. 4.46 (shoulder/yaw
  flip). The thesis counts "up to eight solutions" per pose for its robot,
  i.e. the two elbow branches per leg; without joint limits each elbow branch
  also has the yaw-flipped twin (q1 + pi, mirrored shoulder), so all
  ``4^3 = 64`` combinations are returned and joint limits decide.
- **numerical** otherwise (prismatic joints, legs with other than 3 joints,
  calibrated legs whose axes no longer intersect within ``tol_axes``):
  Levenberg-Marquardt (damped least squares) on the leg's joints from several
  starts at once, deduplicated; ``max_branches`` slots per leg (default 4,
  the maximum number of solutions of a 3R positioning problem). The branches
  found are those the starts converge to: complete in practice for mildly
  perturbed legs, not guaranteed in general.

Joint values: revolute angles wrapped to (-pi, pi] and, when the joint has
limits, shifted by 2 pi into them if possible; a branch outside its limits is
invalid. Invalid slots hold NaN in every joint of the branch.

Written by hand: no maintained library offers batched closed-form and
numerical IK for the local POE model of a parallel robot; the numerical part
is a few lines of batched LM, with scipy's solvers being per-problem.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass
from functools import cached_property
from typing import Literal, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from kinematics import se3
from kinematics.paden_kahan import wrap
from kinematics.robot import Robot
from kinematics.se3 import Array

Method = Literal["auto", "closed-form", "numerical"]

#: Slots per leg of the closed form (2 elbow x 2 shoulder branches).
CLOSED_FORM_BRANCHES = 4

_TOL_AXES = 1e-9  # mm: axes 1-2 must intersect within this distance for the closed form
_TOL_ROOT = 64.0 * np.finfo(float).eps
_NUM_CHUNK = 4096  # targets per call of the numerical solver (memory: x n_starts x n_i frames)


class LegIKResult(NamedTuple):
    """Branches of one leg: ``q`` (P, S, n_i) rad/mm (NaN where invalid), ``valid`` (P, S)."""

    q: Array
    valid: NDArray[np.bool_]


@dataclass(frozen=True, eq=False)
class IKResult:
    """Every branch of the inverse kinematics of a batch of platform poses.

    Attributes
    ----------
    q : array, shape (P, S, n_joints)
        Joint values (rad, mm), flat leg by leg; branch ``s`` combines leg
        branches in mixed radix, leg 0 most significant
        (``s = (b_0 S_1 + b_1) S_2 + b_2`` for three legs). NaN in every
        joint of an invalid branch. Assembled from the per-leg branches on
        first access (a (P, S, n_joints) view of a (P, n_joints, S) array:
        46 MB for 10,000 poses of the thesis robot), then cached.
    valid : bool array, shape (P, S)
        True where every leg reaches its target within its joint limits.
    leg_q : tuple of arrays, shape (P, S_i, n_i)
        Each leg's branches (NaN where invalid), as from :func:`leg_ik`.
    leg_valid : tuple of bool arrays, shape (P, S_i)
    leg_branches : tuple of int
        Branch slots per leg, S_i (S = prod S_i).
    methods : tuple of str
        ``"closed-form"`` or ``"numerical"`` per leg.
    """

    valid: NDArray[np.bool_]
    leg_q: tuple[Array, ...]
    leg_valid: tuple[NDArray[np.bool_], ...]
    leg_branches: tuple[int, ...]
    methods: tuple[str, ...]

    @cached_property
    def q(self) -> Array:
        P = self.valid.shape[0]
        sizes = self.leg_branches
        N = len(sizes)
        n = [lq.shape[2] for lq in self.leg_q]
        n_joints = sum(n)
        # (P, n_joints, S_0, ..., S_{N-1}): each leg's joints broadcast over the
        # other legs' branch axes; contiguous runs make this about as fast as
        # allocating the array
        out = np.empty((P, n_joints, *sizes))
        a = 0
        for k, lq in enumerate(self.leg_q):
            shape = [P, n[k]] + [1] * N
            shape[2 + k] = sizes[k]
            out[:, a : a + n[k]] = np.swapaxes(lq, 1, 2).reshape(shape)
            a += n[k]
        q = np.swapaxes(out.reshape(P, n_joints, int(np.prod(sizes))), 1, 2)
        if not self.valid.all():
            q[~self.valid] = np.nan  # every joint of an invalid branch
        return q

    @property
    def n_solutions(self) -> Array:
        """Number of valid branches per pose, shape (P,)."""
        return np.asarray(self.valid.sum(axis=1))


# ------------------------------------------------------------ leg geometry


@dataclass(frozen=True)
class _ClosedLeg:
    """Constants of the closed-form solution of one R-R-R-S leg (base frame, q = 0)."""

    w1: Array
    w2: Array
    w3: Array
    r: Array  # intersection of axes 1 and 2
    # subproblem 3 constants (eqs. 4.31-4.34)
    theta0: float
    cos0: float
    sin0: float
    nu2: float
    nv2: float
    h2: float
    # u1(q3) = a + cos(q3) b + sin(q3) c  (Rodrigues about axis 3, minus r)
    a: Array
    b: Array
    c: Array
    # subproblem 2 constants
    w12: float
    cr: Array
    c2: float
    scale: float
    # derived constants of the scalar form of subproblems 2 and 1
    basis: Array  # (3, 3): columns w1, w2, cr
    Ka: Array  # (3,): w1.a, w2.a, cr.a
    Kb: Array
    Kc: Array
    n_a: float  # |a|^2
    n_ab: float  # 2 a.b
    n_ac: float  # 2 a.c
    n_b: float  # |b|^2 = |c|^2
    inv_den3: float  # 1 / (2 |u'| |v'|)
    inv_den2: float  # 1 / ((w1.w2)^2 - 1)
    inv_c2: float  # 1 / |w1 x w2|^2


def _spatial_axes(robot: Robot, i: int) -> tuple[Array, Array, Array]:
    """Spatial twists at q = 0 (``Ad(T_B_ij(0)) s_ij``, eq. 4.27) and P0 (homogeneous point)."""
    leg = robot.legs[i]
    T = robot.leg_chain(i, np.zeros(len(leg.dyads)))  # (n, 4, 4)
    xi = np.einsum("nij,nj->ni", se3.adjoint(T), leg.twists)
    P0 = se3.transform_points(T[-1], leg.leg_end)
    return xi, T, P0


def _analyse(robot: Robot, i: int, tol_axes: float) -> tuple[_ClosedLeg | None, str]:
    leg = robot.legs[i]
    if len(leg.dyads) != 3:
        return None, f"leg has {len(leg.dyads)} joints, the closed form needs R-R-R"
    if not all(d.revolute for d in leg.dyads):
        return None, "leg has a prismatic joint"
    xi, _, P0 = _spatial_axes(robot, i)
    v, w = xi[:, :3], xi[:, 3:]
    nw = np.linalg.norm(w, axis=1)
    if np.any(np.abs(nw - 1.0) > 1e-9):
        return None, "joint axes are not unit twists"
    if np.any(np.abs(np.sum(v * w, axis=1)) > tol_axes):
        return None, "a joint twist has non-zero pitch"
    pts = np.cross(w, v)  # point on each axis closest to the origin of B
    w1, w2, w3 = w
    cr = np.cross(w1, w2)
    c2 = float(cr @ cr)
    if c2 < 1e-12:
        return None, "axes 1 and 2 are parallel"
    d12 = abs(float((pts[1] - pts[0]) @ cr)) / np.sqrt(c2)
    if d12 > tol_axes:
        return None, f"axes 1 and 2 do not intersect (distance {d12:.3g} mm)"
    # closest points of the two lines
    A = np.array([[w1 @ w1, -(w1 @ w2)], [w1 @ w2, -(w2 @ w2)]])
    rhs = np.array([(pts[1] - pts[0]) @ w1, (pts[1] - pts[0]) @ w2])
    t = np.linalg.solve(A, rhs)
    r = 0.5 * ((pts[0] + t[0] * w1) + (pts[1] + t[1] * w2))
    r3 = pts[2]
    u = P0 - r3
    vv = r - r3
    up = u - w3 * (w3 @ u)
    vp = vv - w3 * (w3 @ vv)
    scale = 1.0 + float(np.linalg.norm(u) + np.linalg.norm(vv))
    if np.linalg.norm(up) <= 1e-9 * scale or np.linalg.norm(vp) <= 1e-9 * scale:
        return None, "leg end or axes 1-2 intersection on axis 3 (q3 undetermined)"
    a = -vv + w3 * (w3 @ u)
    b = up
    c = np.cross(w3, up)
    basis = np.stack([w1, w2, cr], axis=1)
    w12 = float(w1 @ w2)
    theta0 = float(np.arctan2(w3 @ np.cross(up, vp), up @ vp))
    cl = _ClosedLeg(
        w1=w1.copy(),
        w2=w2.copy(),
        w3=w3.copy(),
        r=r,
        theta0=theta0,
        cos0=float(np.cos(theta0)),
        sin0=float(np.sin(theta0)),
        nu2=float(up @ up),
        nv2=float(vp @ vp),
        h2=float((w3 @ (P0 - r)) ** 2),
        a=a,
        b=b,
        c=c,
        w12=w12,
        cr=cr,
        c2=c2,
        scale=scale,
        basis=basis,
        Ka=a @ basis,
        Kb=b @ basis,
        Kc=c @ basis,
        n_a=float(a @ a),
        n_ab=float(2.0 * a @ b),
        n_ac=float(2.0 * a @ c),
        n_b=float(b @ b),
        inv_den3=float(1.0 / (2.0 * np.sqrt((up @ up) * (vp @ vp)))),
        inv_den2=float(1.0 / (w12 * w12 - 1.0)),
        inv_c2=1.0 / c2,
    )
    return cl, "R-R-R-S leg with intersecting axes 1-2"


_CACHE: weakref.WeakKeyDictionary[Robot, dict[tuple[int, float], tuple[_ClosedLeg | None, str]]]
_CACHE = weakref.WeakKeyDictionary()


def _closed(robot: Robot, i: int, tol_axes: float) -> tuple[_ClosedLeg | None, str]:
    per = _CACHE.setdefault(robot, {})
    key = (i, tol_axes)
    if key not in per:
        per[key] = _analyse(robot, i, tol_axes)
    return per[key]


def leg_method(robot: Robot, i: int, tol_axes: float = _TOL_AXES) -> tuple[str, str]:
    """Which leg IK ``method="auto"`` uses for leg i, and why.

    Returns
    -------
    (method, reason) : ("closed-form" | "numerical", str)
    """
    _check_leg(robot, i)
    cl, reason = _closed(robot, i, tol_axes)
    return ("closed-form" if cl is not None else "numerical"), reason


# ------------------------------------------------------------ closed form


def _perp2(v: Array, w: Array) -> Array:
    """|v x w|^2 for unit w, (M, 3) -> (M,): the squared distance of v from the axis w,
    computed without the cancellation of |v|^2 - (w . v)^2."""
    cx = v[:, 1] * w[2] - v[:, 2] * w[1]
    cy = v[:, 2] * w[0] - v[:, 0] * w[2]
    cz = v[:, 0] * w[1] - v[:, 1] * w[0]
    return np.asarray(cx * cx + cy * cy + cz * cz)


def _closed_form(cl: _ClosedLeg, P: Array) -> tuple[Array, NDArray[np.bool_]]:
    """All 4 branches of an R-R-R-S leg for targets P (M, 3): q (M, 4, 3), valid (M, 4).

    Subproblem 3 (eq. 4.36) gives q3 from ``delta = |p - r|`` alone. For
    subproblem 2 the vectors are never formed: with ``v1 = p - r``,
    ``u1 = exp(xi3 q3) P0 - r = a + cos(q3) b + sin(q3) c`` and
    ``z = alpha w1 + beta w2 +- gamma (w1 x w2)`` (eq. 4.42), every dot and
    triple product of the two subproblem-1 steps (eqs. 4.47-4.55) reduces to
    the scalars ``w1.u1, w2.u1, (w1 x w2).u1`` and ``w1.v1, w2.v1,
    (w1 x w2).v1`` (using ``w . (u' x z') = w . (u x z)``), which keeps the
    batch arithmetic on (M, 2) arrays.
    """
    M = P.shape[0]
    v1 = P - cl.r  # (M, 3)
    d2 = v1[:, 0] ** 2 + v1[:, 1] ** 2 + v1[:, 2] ** 2
    V = v1 @ cl.basis  # (M, 3): w1.v1, w2.v1, cr.v1
    a1v, w2v, crv = V[:, 0:1], V[:, 1:2], V[:, 2:3]
    # subproblem 3 (eq. 4.36): only delta = |p - r| varies
    num = cl.nu2 + cl.nv2 - (d2 - cl.h2)
    disc = 4.0 * cl.nu2 * cl.nv2 - num * num
    # rounding level of disc and of gamma^2 |w1 x w2|^2: double roots within it
    lim = _TOL_ROOT * (4.0 * cl.nu2 * cl.nv2 + num * num)
    ch = np.clip(num * cl.inv_den3, -1.0, 1.0)  # cos(half)
    half = np.arccos(ch)
    q3 = np.empty((M, 2))
    q3[:, 0] = cl.theta0 + half
    q3[:, 1] = cl.theta0 - half
    # cos/sin(theta0 +- half) by the addition theorem (no trigonometry on (M, 2))
    sh = np.sqrt(1.0 - ch * ch)
    c0, s0 = cl.cos0, cl.sin0
    cs = np.empty((M, 2))
    sn = np.empty((M, 2))
    cs[:, 0] = c0 * ch - s0 * sh
    cs[:, 1] = c0 * ch + s0 * sh
    sn[:, 0] = s0 * ch + c0 * sh
    sn[:, 1] = s0 * ch - c0 * sh
    # dot products of u1 with w1, w2, cr and |u1|^2: const + cos * . + sin * .
    Ka, Kb, Kc = cl.Ka, cl.Kb, cl.Kc
    w1u = Ka[0] + cs * Kb[0] + sn * Kc[0]
    a2u = Ka[1] + cs * Kb[1] + sn * Kc[1]
    cru = Ka[2] + cs * Kb[2] + sn * Kc[2]
    # subproblem 2 (eqs. 4.43-4.46)
    w12 = cl.w12
    alpha = (w12 * a2u - a1v) * cl.inv_den2
    beta = (w12 * a1v - a2u) * cl.inv_den2
    # gamma^2 |w1 x w2|^2 of eq. 4.46, in a cancellation-free form: the part of
    # z = alpha w1 + beta w2 + gamma (w1 x w2) normal to w1 is
    # beta (w2 - (w1.w2) w1) + gamma (w1 x w2), of squared norm
    # (beta^2 + gamma^2) |w1 x w2|^2, and equals that of v1 (a rotation about w1
    # maps z onto v1), so gamma^2 |w1 x w2|^2 = |v1 x w1|^2 - beta^2 |w1 x w2|^2.
    # Same value as eq. 4.46 (|u1| = |v1| by subproblem 3), but accurate near axis 1.
    hv2 = _perp2(v1, cl.w1)[:, None]
    bc = beta * beta * cl.c2
    g2c = hv2 - bc
    lim2 = _TOL_ROOT * (hv2 + bc)
    gamma = np.sqrt(np.maximum(g2c, 0.0) * cl.inv_c2)
    # q2 = atan2(w2.(u1 x z), u1.z - (w2.u1)(w2.z)), z = alpha w1 + beta w2 + s gamma cr:
    #    = atan2(alpha cr.u1 - s gamma k2, alpha k2 + s gamma cr.u1), k2 = w1.u1 - w12 w2.u1
    # q1 = atan2(w1.(z x v1), z.v1 - (w1.z)(w1.v1)):
    #    = atan2(beta cr.v1 - s gamma k1, beta k1 + s gamma cr.v1), k1 = w2.v1 - w12 w1.v1
    k2 = w1u - w12 * a2u
    k1 = w2v - w12 * a1v
    y2a, y2g, x2a, x2g = alpha * cru, gamma * k2, alpha * k2, gamma * cru
    y1a, y1g, x1a, x1g = beta * crv, gamma * k1, beta * k1, gamma * crv
    q = np.empty((M, 2, 2, 3))
    # "+ 0.0" turns a -0.0 sine into +0.0 so that atan2 gives pi, not -pi
    q[:, :, 0, 0] = np.arctan2(y1a - y1g + 0.0, x1a + x1g)
    q[:, :, 1, 0] = np.arctan2(y1a + y1g + 0.0, x1a - x1g)
    q[:, :, 0, 1] = np.arctan2(y2a - y2g + 0.0, x2a + x2g)
    q[:, :, 1, 1] = np.arctan2(y2a + y2g + 0.0, x2a - x2g)
    # q3 = theta0 +- half is in [-2 pi, 2 pi]
    q3 = np.where(q3 > np.pi, q3 - 2.0 * np.pi, np.where(q3 <= -np.pi, q3 + 2.0 * np.pi, q3))
    q[:, :, :, 2] = q3[:, :, None]
    valid = np.empty((M, 2, 2), dtype=bool)
    ok3a = disc >= -lim
    ok3b = disc > lim
    valid[:, 0, 0] = ok3a & (g2c[:, 0] >= -lim2[:, 0])
    valid[:, 0, 1] = ok3a & (g2c[:, 0] > lim2[:, 0])
    valid[:, 1, 0] = ok3b & (g2c[:, 1] >= -lim2[:, 1])
    valid[:, 1, 1] = ok3b & (g2c[:, 1] > lim2[:, 1])
    return q.reshape(M, 4, 3), valid.reshape(M, 4)


# ------------------------------------------------------------ numerical


def _leg_jacobian(robot: Robot, i: int, q: Array) -> tuple[Array, Array]:
    """Leg-end position (B, 3) and its joint Jacobian (B, 3, n) (spatial twists Ad(T_B_ij) s_ij)."""
    leg = robot.legs[i]
    T = robot.leg_chain(i, q)  # (B, n, 4, 4)
    p = se3.transform_points(T[:, -1], leg.leg_end)
    R = T[..., :3, :3]
    w = np.einsum("bnij,nj->bni", R, leg.twists[:, 3:])
    v = np.einsum("bnij,nj->bni", R, leg.twists[:, :3]) + np.cross(T[..., :3, 3], w)
    J = v + np.cross(w, p[:, None, :])  # dp/dq_j = v_j + w_j x p
    return p, np.swapaxes(J, 1, 2)


def _default_starts(robot: Robot, i: int, n_starts: int, seed: int) -> Array:
    leg = robot.legs[i]
    n = len(leg.dyads)
    reach = float(
        np.linalg.norm(leg.leg_end) + sum(np.linalg.norm(d.T0[:3, 3]) for d in leg.dyads[1:])
    )
    lo = np.empty(n)
    hi = np.empty(n)
    for j, d in enumerate(leg.dyads):
        lim = d.limits
        if d.revolute:
            lo[j], hi[j] = (
                (-np.pi, np.pi)
                if lim is None
                else (max(lim[0], -np.pi * 4), min(lim[1], np.pi * 4))
            )
        else:
            lo[j], hi[j] = (-reach, reach) if lim is None else lim
    rng = np.random.default_rng(seed)
    mid = 0.5 * (lo + hi)
    mid = np.where(np.isfinite(mid), mid, 0.0)
    rnd = lo + (hi - lo) * rng.random((max(n_starts - 1, 0), n))
    return np.vstack([mid[None, :], rnd])


def _wrap_limits(
    robot: Robot, i: int, q: Array, wrapped: bool = False
) -> tuple[Array, NDArray[np.bool_]]:
    """Wrap revolute joints to (-pi, pi], shift into limits by 2 pi; (q, within_limits).

    ``wrapped=True``: q is already wrapped (closed form), only limits are applied.
    """
    leg = robot.legs[i]
    ok = np.ones(q.shape[:-1], dtype=bool)
    if wrapped and all(d.limits is None for d in leg.dyads):
        return q, ok
    q = q.copy()
    for j, d in enumerate(leg.dyads):
        x = q[..., j]
        if d.revolute and not wrapped:
            x = wrap(x)
        if d.limits is not None:
            lo, hi = d.limits
            if d.revolute:
                for shift in (2.0 * np.pi, -2.0 * np.pi):
                    y = x + shift
                    move = ((x < lo) | (x > hi)) & (y >= lo) & (y <= hi)
                    x = np.where(move, y, x)
            ok &= (x >= lo) & (x <= hi)
        q[..., j] = x
    return q, ok


def _numerical(
    robot: Robot,
    i: int,
    P: Array,
    starts: Array,
    max_branches: int,
    tol: float,
    max_iter: int,
) -> tuple[Array, NDArray[np.bool_]]:
    """Batched Levenberg-Marquardt from every start; (M, max_branches, n) and valid."""
    leg = robot.legs[i]
    n = len(leg.dyads)
    M = P.shape[0]
    K = starts.shape[-2]
    st = np.broadcast_to(starts, (M, K, n)).reshape(M * K, n).copy()
    tgt = np.repeat(P, K, axis=0)
    q = st
    lo = robot.limits[robot.leg_slice(i), 0]
    hi = robot.limits[robot.leg_slice(i), 1]
    p, J = _leg_jacobian(robot, i, q)
    e = tgt - p
    err = np.einsum("bi,bi->b", e, e)
    lam = np.full(M * K, 1e-3)
    active = np.arange(M * K)
    conv_tol = (0.1 * tol) ** 2
    eye = np.eye(n)
    for _ in range(max_iter):
        act = active[err[active] > conv_tol]
        if act.size == 0:
            break
        Ja, ea = J[act], e[act]
        JtJ = np.swapaxes(Ja, 1, 2) @ Ja
        diag = np.trace(JtJ, axis1=1, axis2=2) / n + 1e-12
        A = JtJ + (lam[act] * diag)[:, None, None] * eye
        g = np.einsum("bij,bi->bj", Ja, ea)
        dq = np.linalg.solve(A, g[..., None])[..., 0]
        qn = np.clip(q[act] + dq, lo, hi)
        pn, Jn = _leg_jacobian(robot, i, qn)
        en = tgt[act] - pn
        errn = np.einsum("bi,bi->b", en, en)
        better = errn < err[act]
        idx = act[better]
        q[idx], J[idx], e[idx], err[idx] = qn[better], Jn[better], en[better], errn[better]
        lam[idx] = np.maximum(lam[idx] / 10.0, 1e-12)
        worse = act[~better]
        lam[worse] = lam[worse] * 10.0
        # drop samples that cannot improve any more (lambda exploded)
        active = act[lam[act] < 1e12]
    qw, in_lim = _wrap_limits(robot, i, q)
    ok = ((err <= tol * tol) & in_lim).reshape(M, K)
    qk = qw.reshape(M, K, n)
    # deduplicate: a start is a duplicate if an earlier valid start gave the same joints
    diff = qk[:, :, None, :] - qk[:, None, :, :]
    rev = np.array([d.revolute for d in leg.dyads])
    diff = np.where(rev, wrap(diff), diff)
    same = (np.abs(diff).max(axis=-1) < 1e-6) & ok[:, None, :] & ok[:, :, None]
    dup = np.tril(same, k=-1).any(axis=2)
    keep = ok & ~dup
    order = np.argsort(~keep, axis=1, kind="stable")[:, :max_branches]
    qs = np.take_along_axis(qk, order[..., None], axis=1)
    vs = np.take_along_axis(keep, order, axis=1)
    if qs.shape[1] < max_branches:
        pad = max_branches - qs.shape[1]
        qs = np.concatenate([qs, np.full((M, pad, n), np.nan)], axis=1)
        vs = np.concatenate([vs, np.zeros((M, pad), dtype=bool)], axis=1)
    qs = np.where(vs[..., None], qs, np.nan)
    return qs, vs


# ------------------------------------------------------------ public API


def _check_leg(robot: Robot, i: int) -> None:
    if not isinstance(robot, Robot):
        raise ValueError(f"robot: expected a Robot, got {type(robot).__name__}")
    if not isinstance(i, (int, np.integer)) or not 0 <= int(i) < robot.n_legs:
        raise ValueError(f"i: leg index must be an int in [0, {robot.n_legs}), got {i!r}")


def _targets(p_target: ArrayLike) -> tuple[Array, bool]:
    try:
        P = np.asarray(p_target, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"p_target: not a numeric array ({exc})") from None
    single = P.ndim == 1
    if single:
        P = P[None]
    if P.ndim != 2 or P.shape[1] != 3:
        raise ValueError(f"p_target: shape must be (P, 3) or (3,), got {np.shape(p_target)}")
    if not np.all(np.isfinite(P)):
        raise ValueError("p_target: contains NaN or inf")
    return P, single


def leg_ik(
    robot: Robot,
    i: int,
    p_target: ArrayLike,
    *,
    method: Method = "auto",
    max_branches: int = CLOSED_FORM_BRANCHES,
    n_starts: int = 16,
    q_start: ArrayLike | None = None,
    seed: int = 0,
    tol: float = 1e-9,
    tol_axes: float = _TOL_AXES,
    max_iter: int = 100,
) -> LegIKResult:
    """Every branch of leg i placing its sphere centre at ``p_target`` (section 4.3.2).

    Parameters
    ----------
    robot : Robot
    i : int
        Leg index.
    p_target : array-like, shape (P, 3) or (3,)
        Targets of the leg end p_i in frame B, mm.
    method : {"auto", "closed-form", "numerical"}
        ``"auto"``: closed form when :func:`leg_method` allows it, else
        numerical. ``"closed-form"`` on a leg without one raises ValueError.
    max_branches : int
        Slots of the numerical solver (the closed form always has 4).
    n_starts : int
        Numerical solver: deterministic starts (the joint-range midpoint and
        seeded uniform draws in the limits, revolute joints in [-pi, pi]).
    q_start : array-like, shape (K, n_i) or (P, K, n_i), optional
        Extra starts for the numerical solver (e.g. the previous solution).
    tol : float
        Numerical solver: a branch is valid when the leg end is within
        ``tol`` mm of the target.
    tol_axes : float
        Axes 1-2 must intersect within this distance (mm) for the closed form.
    max_iter : int
        Numerical solver iterations.

    Returns
    -------
    LegIKResult
        ``q`` (P, S, n_i) and ``valid`` (P, S); leading axis dropped for a
        single (3,) target.
    """
    _check_leg(robot, i)
    P, single = _targets(p_target)
    if method not in ("auto", "closed-form", "numerical"):
        raise ValueError(f"method: must be 'auto', 'closed-form' or 'numerical', got {method!r}")
    if int(max_branches) < 1:
        raise ValueError(f"max_branches: must be >= 1, got {max_branches}")
    cl, reason = _closed(robot, int(i), tol_axes)
    if method == "closed-form" and cl is None:
        raise ValueError(f"method: leg {i} has no closed form ({reason})")
    if cl is not None and method != "numerical":
        q, valid = _closed_form(cl, P)
        q, in_lim = _wrap_limits(robot, int(i), q, wrapped=True)
        valid = np.logical_and(valid, in_lim)
        q = np.where(valid[..., None], q, np.nan)
    else:
        q, valid = _numerical_all(
            robot, int(i), P, n_starts, seed, q_start, int(max_branches), tol, max_iter
        )
    if single:
        return LegIKResult(q[0], valid[0])
    return LegIKResult(q, valid)


def _numerical_all(
    robot: Robot,
    i: int,
    P: Array,
    n_starts: int,
    seed: int,
    q_start: ArrayLike | None,
    max_branches: int,
    tol: float,
    max_iter: int,
) -> tuple[Array, NDArray[np.bool_]]:
    """``leg_ik``'s numerical path: every start (defaults and ``q_start``), in chunks.

    Returns ``q`` (P, max_branches, n_i) and ``valid`` (P, max_branches).
    """
    n = len(robot.legs[i].dyads)
    starts = _default_starts(robot, i, n_starts, seed)
    starts = np.broadcast_to(starts, (P.shape[0], *starts.shape))
    if q_start is not None:
        qs = np.asarray(q_start, dtype=float)
        if qs.ndim == 2:
            qs = np.broadcast_to(qs, (P.shape[0], *qs.shape))
        if qs.ndim != 3 or qs.shape[0] != P.shape[0] or qs.shape[2] != n:
            raise ValueError(
                f"q_start: shape must be (K, {n}) or ({P.shape[0]}, K, {n}), "
                f"got {np.shape(q_start)}"
            )
        if not np.all(np.isfinite(qs)):
            raise ValueError("q_start: contains NaN or inf")
        starts = np.concatenate([qs, starts], axis=1)
    # in chunks: the solver works on P x n_starts chains at once
    parts = [
        _numerical(
            robot,
            i,
            P[a : a + _NUM_CHUNK],
            starts[a : a + _NUM_CHUNK],
            max_branches,
            tol,
            max_iter,
        )
        for a in range(0, P.shape[0], _NUM_CHUNK)
    ]
    if parts:
        q = np.concatenate([p[0] for p in parts], axis=0)
        valid = np.concatenate([p[1] for p in parts], axis=0)
    else:
        q = np.zeros((0, max_branches, n))
        valid = np.zeros((0, max_branches), dtype=bool)
    return q, valid


def _closed_exists(cl: _ClosedLeg, P: Array) -> NDArray[np.bool_]:
    """Existence of a closed-form branch (no joint limits) for targets P (M, 3): (M,) bool.

    The same tests as :func:`_closed_form` (eq. 4.36 solvable, gamma^2 >= 0
    of eq. 4.46 for one elbow branch) without computing the angles, and
    subproblem 2 only where subproblem 3 is solvable.
    """
    v1 = P - cl.r
    d2 = v1[:, 0] ** 2 + v1[:, 1] ** 2 + v1[:, 2] ** 2
    num = cl.nu2 + cl.nv2 - (d2 - cl.h2)
    disc = 4.0 * cl.nu2 * cl.nv2 - num * num
    ok = disc >= -_TOL_ROOT * (4.0 * cl.nu2 * cl.nv2 + num * num)
    idx = np.flatnonzero(ok)
    if idx.size == 0:
        return ok
    a1v = v1[idx] @ cl.w1
    ch = np.clip(num[idx] * cl.inv_den3, -1.0, 1.0)
    sh = np.sqrt(1.0 - ch * ch)
    found = np.zeros(idx.size, dtype=bool)
    hv2 = _perp2(v1[idx], cl.w1)

    for sign in (1.0, -1.0):
        # cos/sin(theta0 + sign * half), half = acos(ch)
        cs = cl.cos0 * ch - sign * cl.sin0 * sh
        sn = cl.sin0 * ch + sign * cl.cos0 * sh
        a2u = cl.Ka[1] + cs * cl.Kb[1] + sn * cl.Kc[1]
        beta = (cl.w12 * a1v - a2u) * cl.inv_den2
        bc = beta * beta * cl.c2
        found |= hv2 - bc >= -_TOL_ROOT * (hv2 + bc)
    ok[idx] = found
    return ok


def leg_reachable(
    robot: Robot,
    i: int,
    p_target: ArrayLike,
    *,
    chunk: int = 1 << 16,
    tol_axes: float = _TOL_AXES,
    n_starts: int = 16,
    tol: float = 1e-9,
    max_iter: int = 100,
) -> NDArray[np.bool_]:
    """Can leg i put its sphere centre at each target within its joint limits? (section 4.4).

    Closed-form legs without joint limits use the existence tests of the
    subproblems only (no angles); closed-form legs with limits compute all
    4 branches and check the limits; other legs run the numerical
    :func:`leg_ik` with ``n_starts``, ``tol``, ``max_iter`` (slow for large
    batches). Processed in chunks of ``chunk`` targets.

    Parameters
    ----------
    p_target : array-like, shape (M, 3)
        Targets in frame B, mm.

    Returns
    -------
    bool array, shape (M,)
    """
    _check_leg(robot, i)
    P, single = _targets(p_target)
    cl, _ = _closed(robot, int(i), tol_axes)
    out = np.empty(P.shape[0], dtype=bool)
    limited = any(d.limits is not None for d in robot.legs[i].dyads)
    if cl is None:
        chunk = max(1, min(chunk, _NUM_CHUNK))  # the numerical solver holds n_starts copies
    for a in range(0, P.shape[0], chunk):
        part = P[a : a + chunk]
        if cl is not None and not limited:
            out[a : a + chunk] = _closed_exists(cl, part)
        elif cl is not None:
            q, valid = _closed_form(cl, part)
            _, in_lim = _wrap_limits(robot, int(i), q, wrapped=True)
            out[a : a + chunk] = (valid & in_lim).any(axis=1)
        else:
            res = leg_ik(
                robot, i, part, method="numerical", n_starts=n_starts, tol=tol, max_iter=max_iter
            )
            out[a : a + chunk] = res.valid.any(axis=1)
    return out[:1] if single else out


def check_poses(name: str, T: ArrayLike, tol: float = 1e-6) -> Array:
    """Validate a batch of rigid transforms (P, 4, 4) or one (4, 4); returns (P, 4, 4).

    Raises ValueError naming ``name`` and the first offending pose.
    """
    try:
        A = np.asarray(T, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: not a numeric array ({exc})") from None
    if A.ndim == 2:
        A = A[None]
    if A.ndim != 3 or A.shape[1:] != (4, 4):
        raise ValueError(f"{name}: shape must be (P, 4, 4) or (4, 4), got {np.shape(T)}")
    # fast path: one global reduction each; per-pose reductions only to name the culprit
    if not np.isfinite(A).all():
        bad = ~np.isfinite(A).all(axis=(1, 2))
        raise ValueError(f"{name}[{int(np.argmax(bad))}]: contains NaN or inf")
    last = np.abs(A[:, 3] - np.array([0.0, 0.0, 0.0, 1.0]))
    if last.max(initial=0.0) > tol:
        row = last.max(axis=1) > tol
        raise ValueError(f"{name}[{int(np.argmax(row))}]: last row must be [0, 0, 0, 1]")
    R = A[:, :3, :3]
    E = np.abs(np.swapaxes(R, 1, 2) @ R - np.eye(3))
    det = np.einsum("pi,pi->p", np.cross(R[:, :, 0], R[:, :, 1]), R[:, :, 2])
    if E.max(initial=0.0) > tol or det.min(initial=1.0) < 0:
        ortho = E.max(axis=(1, 2))
        nr = (ortho > tol) | (det < 0)
        k = int(np.argmax(nr))
        raise ValueError(
            f"{name}[{k}]: rotation is not in SO(3) (|R^T R - I| = {float(ortho[k]):.3g}, "
            f"det = {float(det[k]):.6g})"
        )
    return A


def inverse(
    robot: Robot,
    T_base_platform: ArrayLike,
    *,
    method: Method = "auto",
    max_branches: int = CLOSED_FORM_BRANCHES,
    n_starts: int = 16,
    seed: int = 0,
    tol: float = 1e-9,
    tol_axes: float = _TOL_AXES,
    max_iter: int = 100,
) -> IKResult:
    """Inverse kinematics of a batch of platform poses: every branch (section 4.3).

    Parameters
    ----------
    robot : Robot
    T_base_platform : array-like, shape (P, 4, 4) or (4, 4)
        T_B_A, mm.
    method : {"auto", "closed-form", "numerical"}
        Passed to :func:`leg_ik` for every leg.
    max_branches, n_starts, seed, tol, tol_axes, max_iter
        As in :func:`leg_ik`, for every leg.

    Returns
    -------
    IKResult
        ``q`` (P, S, n_joints) with S = prod of the legs' branch slots
        (64 for three closed-form R-R-R-S legs), ``valid`` (P, S).
    """
    if not isinstance(robot, Robot):
        raise ValueError(f"robot: expected a Robot, got {type(robot).__name__}")
    T = check_poses("T_base_platform", T_base_platform)
    Pn = T.shape[0]
    # leg-end targets p_i = R p''_i + t (eq. 4.22), contiguous (P, 3) per leg
    targets = np.ascontiguousarray(np.transpose(T[:, :3, :3] @ robot.platform_points.T, (2, 0, 1)))
    targets += T[:, :3, 3]  # (N, P, 3)
    legs = [
        leg_ik(
            robot,
            k,
            targets[k],
            method=method,
            max_branches=max_branches,
            n_starts=n_starts,
            seed=seed,
            tol=tol,
            tol_axes=tol_axes,
            max_iter=max_iter,
        )
        for k in range(robot.n_legs)
    ]
    sizes = tuple(r.valid.shape[1] for r in legs)
    S = int(np.prod(sizes))
    N = robot.n_legs
    valid = np.ones((Pn, *sizes), dtype=bool)
    for k, r in enumerate(legs):
        shape = [Pn] + [1] * N
        shape[1 + k] = sizes[k]
        valid &= r.valid.reshape(shape)
    methods = tuple(
        "closed-form"
        if method != "numerical" and _closed(robot, k, tol_axes)[0] is not None
        else "numerical"
        for k in range(N)
    )
    return IKResult(
        valid.reshape(Pn, S),
        tuple(r.q for r in legs),
        tuple(r.valid for r in legs),
        sizes,
        methods,
    )
