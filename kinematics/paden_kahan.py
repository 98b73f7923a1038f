"""Paden-Kahan subproblems 1-3 (section 4.3.1, Figs. 4.3-4.5), batched.

Each function solves one geometric subproblem for a zero-pitch unit screw
(a revolute joint axis with direction ``w`` through a point ``r``), for any
number of leading batch axes (all arguments broadcast against each other):

- :func:`subproblem1`: ``exp(xi theta) p = q`` (eqs. 4.49-4.55);
- :func:`subproblem2`: ``exp(xi1 theta1) exp(xi2 theta2) p = q`` for two
  axes intersecting at ``r`` (eqs. 4.38-4.48);
- :func:`subproblem3`: ``|q - exp(xi theta) p| = delta`` (eqs. 4.30-4.36).

Every function returns the solutions *and* validity masks: a slot that holds
no solution is NaN and masked invalid, so no NaN can be taken for an answer
and no number is returned where no solution exists. Angles are wrapped to
(-pi, pi]. Axis directions need not be unit vectors (they are normalised);
a zero axis raises ``ValueError``.

Written by hand: no maintained Python library offers the Paden-Kahan
subproblems vectorised over a batch axis (robotics toolboxes solve them per
pose in Python loops); these are a few lines of vector algebra each, checked
in the tests against ``scipy.spatial.transform.Rotation``.

Tolerances: ``tol`` is relative to the size of the problem
(``scale = 1 + |p - r| + |q - r|``, so an absolute length tolerance in mm is
``tol * scale``). Conditions that must hold exactly for a solution (equal
heights along the axis, equal radii) are accepted within ``tol * scale``.
Double roots (tangent circles, gamma = 0) are detected on the squared
discriminant within ``tol_root`` (default 64 machine epsilons) times the
size of its terms, i.e. at rounding level, so two numerically
indistinguishable solutions are reported once. gamma^2 of eq. 4.46 is
evaluated as ``|v x w1|^2 - beta^2 |w1 x w2|^2`` (the same quantity without
the cancellation of two squared lengths), which keeps the solutions exact
for points near axis 1.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from kinematics.se3 import Array

_TOL = 1e-9
_TOL_ROOT = 64.0 * np.finfo(float).eps


class SP1Result(NamedTuple):
    """Solution of subproblem 1.

    Attributes
    ----------
    theta : array, shape (...)
        Rotation angle in rad, (-pi, pi]; NaN where invalid.
    valid : bool array, shape (...)
    free : bool array, shape (...)
        True where p (and q) lie on the axis: every angle solves the
        problem; ``theta`` is then 0.
    """

    theta: Array
    valid: NDArray[np.bool_]
    free: NDArray[np.bool_]


class SP2Result(NamedTuple):
    """Solutions of subproblem 2 (up to two).

    Attributes
    ----------
    theta1, theta2 : array, shape (..., 2)
        Angles about the first and second axis, rad; slot k belongs to the
        sign ``+gamma`` (k = 0) or ``-gamma`` (k = 1) of eq. 4.46. NaN where
        invalid.
    valid : bool array, shape (..., 2)
        A double root (gamma = 0) is reported once, in slot 0.
    free1, free2 : bool array, shape (...)
        True where the angle about axis 1 (resp. 2) is arbitrary (the point
        lies on that axis); it is then reported as 0.
    """

    theta1: Array
    theta2: Array
    valid: NDArray[np.bool_]
    free1: NDArray[np.bool_]
    free2: NDArray[np.bool_]


class SP3Result(NamedTuple):
    """Solutions of subproblem 3 (up to two).

    Attributes
    ----------
    theta : array, shape (..., 2)
        Slot 0 is ``theta0 + acos(...)``, slot 1 ``theta0 - acos(...)``
        (eq. 4.36), rad; NaN where invalid.
    valid : bool array, shape (..., 2)
        A tangent (double) solution is reported once, in slot 0.
    free : bool array, shape (...)
        True where the distance does not depend on theta (p or q on the
        axis) and equals delta: every angle solves it, reported as 0.
    """

    theta: Array
    valid: NDArray[np.bool_]
    free: NDArray[np.bool_]


def wrap(theta: ArrayLike) -> Array:
    """Wrap angles (rad) to (-pi, pi]."""
    t = np.asarray(theta, dtype=float)
    out = np.pi - np.mod(np.pi - t, 2.0 * np.pi)
    return np.asarray(out, dtype=float)


def _vec(name: str, x: ArrayLike) -> Array:
    arr = np.asarray(x, dtype=float)
    if arr.ndim == 0 or arr.shape[-1] != 3:
        raise ValueError(f"{name}: last axis must have length 3, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: contains NaN or inf")
    return arr


def _axis(name: str, w: ArrayLike) -> Array:
    arr = _vec(name, w)
    n = np.linalg.norm(arr, axis=-1, keepdims=True)
    if np.any(n < 1e-12):
        raise ValueError(f"{name}: axis direction has zero length")
    return np.asarray(arr / n, dtype=float)


def _point(name: str, r: ArrayLike | None) -> Array:
    if r is None:
        return np.zeros(3)
    return _vec(name, r)


def _dot(a: Array, b: Array) -> Array:
    return np.asarray(np.sum(a * b, axis=-1), dtype=float)


def _sp1_core(
    w: Array, u: Array, v: Array, tol: float, scale: Array
) -> tuple[Array, NDArray[np.bool_], NDArray[np.bool_]]:
    """Subproblem 1 on vectors from a point of the axis: exp(w^ theta) u = v."""
    wu = _dot(w, u)
    wv = _dot(w, v)
    up = u - w * wu[..., None]
    vp = v - w * wv[..., None]
    nu = np.linalg.norm(up, axis=-1)
    nv = np.linalg.norm(vp, axis=-1)
    lim = tol * scale
    valid = (np.abs(wu - wv) <= lim) & (np.abs(nu - nv) <= lim)
    free = valid & (nu <= lim) & (nv <= lim)
    theta = np.arctan2(_dot(w, np.cross(up, vp)), _dot(up, vp))
    theta = np.where(free, 0.0, theta)
    theta = np.where(valid, theta, np.nan)
    return theta, valid, free


def subproblem1(
    w: ArrayLike,
    p: ArrayLike,
    q: ArrayLike,
    r: ArrayLike | None = None,
    tol: float = _TOL,
) -> SP1Result:
    """Rotate p onto q about the axis ``w`` through ``r`` (Fig. 4.3, eqs. 4.49-4.55).

    Parameters
    ----------
    w : array-like, shape (..., 3)
        Axis direction (normalised here).
    p, q : array-like, shape (..., 3)
        Points, mm.
    r : array-like, shape (..., 3), optional
        A point on the axis, mm (default the origin).
    tol : float
        Relative tolerance of the solvability conditions (eqs. 4.51-4.52).

    Returns
    -------
    SP1Result
        ``theta`` with ``exp(w^ theta) (p - r) + r = q`` where valid.
    """
    wn = _axis("w", w)
    pv, qv, rv = _vec("p", p), _vec("q", q), _point("r", r)
    u, v = pv - rv, qv - rv
    scale = 1.0 + np.linalg.norm(u, axis=-1) + np.linalg.norm(v, axis=-1)
    theta, valid, free = _sp1_core(wn, u, v, tol, scale)
    return SP1Result(wrap(theta), valid, free)


def subproblem2(
    w1: ArrayLike,
    w2: ArrayLike,
    p: ArrayLike,
    q: ArrayLike,
    r: ArrayLike | None = None,
    tol: float = _TOL,
    tol_root: float = _TOL_ROOT,
) -> SP2Result:
    """Two successive rotations about intersecting axes (Fig. 4.4, eqs. 4.38-4.48).

    Solves ``exp(xi1 theta1) exp(xi2 theta2) p = q`` where both axes pass
    through ``r``. With ``u = p - r``, ``v = q - r`` the intermediate point
    ``z = exp(xi2 theta2) u = exp(-xi1 theta1) v`` is
    ``z = alpha w1 + beta w2 + gamma (w1 x w2)`` (eq. 4.42) with alpha, beta
    from eq. 4.45 and gamma from eq. 4.46; each z gives theta2 and theta1 by
    subproblem 1 (eqs. 4.47-4.48).

    Parameters
    ----------
    w1, w2 : array-like, shape (..., 3)
        Directions of the first (outer) and second axis; must not be parallel
        (parallel axes give no solution here: ``valid`` False).
    p, q : array-like, shape (..., 3)
        Points, mm.
    r : array-like, shape (..., 3), optional
        Intersection point of the axes, mm (default the origin).

    Returns
    -------
    SP2Result
        Zero, one or two solutions per problem.
    """
    a1, a2 = _axis("w1", w1), _axis("w2", w2)
    pv, qv, rv = _vec("p", p), _vec("q", q), _point("r", r)
    u, v = pv - rv, qv - rv
    scale = 1.0 + np.linalg.norm(u, axis=-1) + np.linalg.norm(v, axis=-1)
    return _sp2_core(a1, a2, u, v, scale, tol, tol_root)


def _sp2_core(
    a1: Array, a2: Array, u: Array, v: Array, scale: Array, tol: float, tol_root: float
) -> SP2Result:
    w12 = _dot(a1, a2)
    cr = np.cross(a1, a2)
    c2 = _dot(cr, cr)
    nonpar = c2 > 1e-12
    den = np.where(nonpar, w12 * w12 - 1.0, -1.0)
    a2u = _dot(a2, u)
    a1v = _dot(a1, v)
    alpha = (w12 * a2u - a1v) / den
    beta = (w12 * a1v - a2u) / den
    nu2 = _dot(u, u)
    nv2 = _dot(v, v)
    # gamma^2 |w1 x w2|^2 (eq. 4.46) without its cancellation: the part of z
    # normal to w1 has squared norm (beta^2 + gamma^2) |w1 x w2|^2 and equals that
    # of v (a rotation about w1 maps z onto v)
    vx = np.cross(v, a1)
    hv2 = _dot(vx, vx)
    bc = beta**2 * np.where(nonpar, c2, 1.0)
    g2c = hv2 - bc
    lim_root = tol_root * (hv2 + bc)
    radii_ok = np.abs(np.sqrt(nu2) - np.sqrt(nv2)) <= tol * scale
    exists = nonpar & radii_ok & (g2c >= -lim_root)
    two = exists & (g2c > lim_root)
    gamma = np.sqrt(np.maximum(g2c, 0.0) / np.where(nonpar, c2, 1.0))
    shape = np.broadcast_shapes(alpha.shape, gamma.shape)
    t1 = np.full((*shape, 2), np.nan)
    t2 = np.full((*shape, 2), np.nan)
    valid = np.zeros((*shape, 2), dtype=bool)
    free1 = np.zeros(shape, dtype=bool)
    free2 = np.zeros(shape, dtype=bool)
    for k, sign in enumerate((1.0, -1.0)):
        z = alpha[..., None] * a1 + beta[..., None] * a2 + (sign * gamma)[..., None] * cr
        th2, ok2, f2 = _sp1_core(a2, u, z, tol, scale)
        th1, ok1, f1 = _sp1_core(a1, z, v, tol, scale)
        ok = (exists if k == 0 else two) & ok1 & ok2
        t1[..., k] = np.where(ok, wrap(th1), np.nan)
        t2[..., k] = np.where(ok, wrap(th2), np.nan)
        valid[..., k] = ok
        if k == 0:
            free1 = ok & f1
            free2 = ok & f2
    return SP2Result(t1, t2, valid, free1, free2)


def subproblem3(
    w: ArrayLike,
    p: ArrayLike,
    q: ArrayLike,
    delta: ArrayLike,
    r: ArrayLike | None = None,
    tol: float = _TOL,
    tol_root: float = _TOL_ROOT,
) -> SP3Result:
    """Rotate p about ``w`` through ``r`` to distance delta of q (Fig. 4.5, eqs. 4.30-4.36).

    Solves ``|q - (r + exp(w^ theta)(p - r))| = delta``. With
    ``u = p - r``, ``v = q - r`` projected on the plane normal to the axis
    (``u'``, ``v'``, eq. 4.33) and ``delta'^2 = delta^2 - (w . (p - q))^2``
    (eq. 4.34), ``theta = theta0 +- acos((|u'|^2 + |v'|^2 - delta'^2) /
    (2 |u'| |v'|))`` (eq. 4.36).

    Parameters
    ----------
    w : array-like, shape (..., 3)
    p, q : array-like, shape (..., 3)
        Points, mm.
    delta : array-like, shape (...)
        Distance, mm, >= 0.
    r : array-like, shape (..., 3), optional
        A point on the axis (default the origin).

    Returns
    -------
    SP3Result
        Zero, one (tangent circles) or two solutions.
    """
    wn = _axis("w", w)
    pv, qv, rv = _vec("p", p), _vec("q", q), _point("r", r)
    d = np.asarray(delta, dtype=float)
    if not np.all(np.isfinite(d)):
        raise ValueError("delta: contains NaN or inf")
    if np.any(d < 0):
        raise ValueError("delta: must be >= 0")
    u, v = pv - rv, qv - rv
    scale = 1.0 + np.linalg.norm(u, axis=-1) + np.linalg.norm(v, axis=-1)
    return _sp3_core(wn, u, v, d, scale, tol, tol_root)


def _sp3_core(
    w: Array, u: Array, v: Array, delta: Array, scale: Array, tol: float, tol_root: float
) -> SP3Result:
    wu = _dot(w, u)
    wv = _dot(w, v)
    up = u - w * wu[..., None]
    vp = v - w * wv[..., None]
    nu2 = _dot(up, up)
    nv2 = _dot(vp, vp)
    dp2 = delta**2 - (wu - wv) ** 2  # eq. 4.34
    theta0 = np.arctan2(_dot(w, np.cross(up, vp)), _dot(up, vp))
    num = nu2 + nv2 - dp2
    den2 = 4.0 * nu2 * nv2
    disc = den2 - num * num  # (2|u'||v'| sin)^2, >= 0 when solvable
    # disc = den2 - num^2 inherits the rounding of num (~eps (|u'|^2 + |v'|^2 + delta^2))
    # amplified by 2 |num|: a tangent case must not be lost to it
    lim_root = tol_root * (den2 + num * num + 2.0 * np.abs(num) * (nu2 + nv2 + delta**2))
    lim = tol * scale
    dp_ok = dp2 >= -lim * scale
    # Axis through p or q: the distance does not depend on theta.
    degen = (np.sqrt(nu2) <= lim) | (np.sqrt(nv2) <= lim)
    free = dp_ok & degen & (np.abs(np.sqrt(np.maximum(dp2, 0.0)) - np.sqrt(nu2 + nv2)) <= lim)
    exists = dp_ok & ~degen & (disc >= -lim_root)
    two = exists & (disc > lim_root)
    c = np.clip(num / np.where(degen, 1.0, np.sqrt(np.maximum(den2, 1e-300))), -1.0, 1.0)
    half = np.arccos(c)
    shape = np.broadcast_shapes(theta0.shape, c.shape)
    theta = np.full((*shape, 2), np.nan)
    valid = np.zeros((*shape, 2), dtype=bool)
    ok0 = exists | free
    theta[..., 0] = np.where(ok0, wrap(np.where(free, 0.0, theta0 + half)), np.nan)
    theta[..., 1] = np.where(two, wrap(theta0 - half), np.nan)
    valid[..., 0] = ok0
    valid[..., 1] = two
    return SP3Result(theta, valid, np.broadcast_to(free, shape).copy())
