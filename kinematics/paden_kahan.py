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
Double roots (gamma = 0 in subproblem 2, tangent circles in subproblem 3)
are detected within ``tol_root`` (default 64 machine epsilons) times a
first-order bound of the rounding of the quantity tested, i.e. at rounding
level, so two numerically indistinguishable solutions are reported once, at
the exact double-root angle. The bound is first order in the rounding of the
lengths (``eps |u|``), not the size of the squared terms: a squared
discriminant ``m^2 - n^2`` has rounding ``~eps (m + n) L``, not
``eps (m^2 + n^2)``, which is what splits a double root or merges two roots
a few micrometres apart on a 500 mm circle. gamma^2 of eq. 4.46 is evaluated
as ``|v x w1|^2 - beta^2 |w1 x w2|^2`` (the same quantity without the
cancellation of two squared lengths), which keeps the solutions exact for
points near axis 1; the half angle of eq. 4.36 as
``2 atan2(sqrt(lo), sqrt(hi))`` with ``lo = delta'^2 - (|u'| - |v'|)^2`` and
``hi = (|u'| + |v'|)^2 - delta'^2`` (no acos next to +-1, which lost half of
the digits of a small angle).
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
        axis, within ``tol * scale``) and equals delta: every angle solves
        it; ``theta`` is then the exact solution where one exists and p, q
        are off the axis by more than rounding, else 0.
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
    return _sp2_core(a1, a2, u, v, scale, _size(pv, qv, rv), tol, tol_root)


def _size(p: Array, q: Array, r: Array) -> Array:
    """``|p| + |q| + 2 |r|`` (mm): the rounding-level length of a subproblem's data.

    The coordinates are known to ``eps`` times their size, so ``u = p - r`` and
    ``v = q - r`` to ``eps`` times this (>= ``|u| + |v|``): a double root that holds for
    data perturbed that little is one (backward error), whatever the frame's origin.
    """
    n = np.linalg.norm
    return np.asarray(n(p, axis=-1) + n(q, axis=-1) + 2.0 * n(r, axis=-1), dtype=float)


def _sp2_core(
    a1: Array,
    a2: Array,
    u: Array,
    v: Array,
    scale: Array,
    size: Array,
    tol: float,
    tol_root: float,
) -> SP2Result:
    w12 = _dot(a1, a2)
    cr = np.cross(a1, a2)
    c2 = _dot(cr, cr)
    nonpar = c2 > 1e-12
    c2s = np.where(nonpar, c2, 1.0)
    s = np.sqrt(c2s)  # |w1 x w2| = sin of the angle between the axes
    # eq. 4.45 with its denominator (w1.w2)^2 - 1 = -|w1 x w2|^2 taken from the cross
    # product: relative rounding eps / |w1 x w2| instead of eps / |w1 x w2|^2
    a2u = _dot(a2, u)
    a1v = _dot(a1, v)
    alpha = (w12 * a2u - a1v) / -c2s
    nb = w12 * a1v - a2u  # beta = -nb / |w1 x w2|^2
    beta = nb / -c2s
    nu2 = _dot(u, u)
    nv2 = _dot(v, v)
    # gamma^2 |w1 x w2|^2 (eq. 4.46) without its cancellation: the part of z
    # normal to w1 has squared norm (beta^2 + gamma^2) |w1 x w2|^2 and equals that
    # of v (a rotation about w1 maps z onto v): g2c = m^2 - n^2 with m = |v x w1|,
    # n = |beta| |w1 x w2| = |nb| / |w1 x w2|.
    vx = np.cross(v, a1)
    hv2 = _dot(vx, vx)
    bc = nb * nb / c2s
    g2c = hv2 - bc
    # Double root (gamma = 0) within rounding, by first-order error propagation, with
    # S = |p| + |q| + 2 |r| >= |u| + |v| the size of the data (u and v are known to eps S):
    # err(m) <~ 3 eps S (cross product of v with a rounded unit axis) and
    # err(n) <~ 7 eps S / |w1 x w2| (nb cancels; |w1 x w2| has absolute error ~2 eps),
    # so err(m^2 - n^2) = 2 m err(m) + 2 n err(n) <= 14 eps (m + n) S / |w1 x w2|. The
    # limit is tol_root (64 eps by default, ~9x that bound) times (m + n) 2 S / |w1 x w2|.
    # It scales with the first power of the lengths' rounding, not with the size of m^2
    # and n^2: near-parallel axes or a point near axis 1 make n large, and its rounding is
    # what splits a double root.
    nu = np.sqrt(nu2)
    nv = np.sqrt(nv2)
    lim_root = tol_root * (np.sqrt(hv2) + np.sqrt(bc)) * 2.0 * size / s
    radii_ok = np.abs(nu - nv) <= tol * scale
    exists = nonpar & radii_ok & (g2c >= -lim_root)
    two = exists & (g2c > lim_root)
    # a double root is reported at gamma = 0 exactly (not at +-sqrt of its rounding)
    gamma = np.where(two, np.sqrt(np.maximum(g2c, 0.0) / c2s), 0.0)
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
    return _sp3_core(wn, u, v, pv - qv, d, scale, _size(pv, qv, rv), tol, tol_root)


def _sp3_core(
    w: Array,
    u: Array,
    v: Array,
    pq: Array,
    delta: Array,
    scale: Array,
    size: Array,
    tol: float,
    tol_root: float,
) -> SP3Result:
    wu = _dot(w, u)
    wv = _dot(w, v)
    up = u - w * wu[..., None]
    vp = v - w * wv[..., None]
    nu2 = _dot(up, up)
    nv2 = _dot(vp, vp)
    a = np.sqrt(nu2)  # |u'|
    b = np.sqrt(nv2)  # |v'|
    # height difference along the axis from p - q itself (relative rounding only,
    # where wu - wv would carry the rounding of |u| + |v|)
    h = np.abs(_dot(w, pq))
    dp2 = (delta - h) * (delta + h)  # delta'^2, eq. 4.34, factored
    theta0 = np.arctan2(_dot(w, np.cross(up, vp)), _dot(up, vp))
    # eq. 4.36 as cos(half) = (a^2 + b^2 - delta'^2) / (2 a b), in the factored form
    #   lo = 2ab (1 - cos half) = delta'^2 - (a - b)^2,
    #   hi = 2ab (1 + cos half) = (a + b)^2 - delta'^2,
    # half = 2 atan2(sqrt(lo), sqrt(hi)): no acos of a number next to +-1, so a small
    # half angle (a small delta' - |a - b|) keeps its relative accuracy.
    dp2c = np.maximum(dp2, 0.0)
    lo = dp2c - (a - b) ** 2
    hi = (a + b) ** 2 - dp2c
    # Tangent circles (lo = 0 or hi = 0) within rounding, by first-order error
    # propagation, with S = |p| + |q| + 2 |r| the size of the data (p, q, r and so u, v
    # are known to eps S): err(h) <~ 4 eps S, so err(delta'^2) <~ eps (delta + h)
    # (delta + h + 4 S); a and b are projections of u and v, err(a), err(b) <~ 3 eps S,
    # so err((a -+ b)^2) <~ 6 eps |a -+ b| S. tol_root (64 eps by default) times
    # E_dp + 2 |a -+ b| S is ~10x that bound; (tol_root S)^2 covers a - b = 0 computed for
    # a nonzero one. Like the errors, the limits are first order in the lengths' rounding,
    # not in lo and hi's squared terms (a distance delta' of 3e-5 mm on circles of radius
    # 550 mm is 3e-5 mm, not rounding).
    big = size
    e_dp = (delta + h) * (delta + h + 4.0 * big)
    lim_lo = tol_root * (e_dp + 2.0 * np.abs(a - b) * big) + (tol_root * big) ** 2
    lim_hi = tol_root * (e_dp + 2.0 * (a + b) * big) + (tol_root * big) ** 2
    lim = tol * scale
    dp_ok = dp2 >= -lim * scale
    # Axis through p or q: the distance does not depend on theta.
    degen = (a <= lim) | (b <= lim)
    # p or q within tol * scale of the axis: over a turn the distance sweeps the band
    # [|a - b|, a + b], of width 2 min(a, b) <= 2 lim, so every angle solves it if delta'
    # is in the band (within lim). (Comparing delta' with the band's inner point
    # sqrt(a^2 + b^2) instead missed reachable distances: delta = 0 for p = q.)
    # delta' = sqrt(delta^2 - h^2) is ill-conditioned where delta ~ h (q nearly straight
    # along the axis from p): its rounding eps (delta + h)^2 can exceed a small b^2, so
    # the band is also accepted to rounding on the squared form (lo, hi; "exists").
    dpr = np.sqrt(dp2c)
    exists = dp_ok & (lo >= -lim_lo) & (hi >= -lim_hi)
    band = (dpr >= np.abs(a - b) - lim) & (dpr <= a + b + lim)
    free = dp_ok & degen & (band | exists)
    tan_lo = np.abs(lo) <= lim_lo
    tan_hi = np.abs(hi) <= lim_hi
    two = exists & ~degen & ~tan_lo & ~tan_hi
    # the angle reported for a free case: the exact solution where one exists and theta0
    # is defined (p and q off the axis by more than the rounding of u', v'), else 0
    exact = exists & (np.minimum(a, b) > tol_root * big)
    half = 2.0 * np.arctan2(np.sqrt(np.maximum(lo, 0.0)), np.sqrt(np.maximum(hi, 0.0)))
    # a tangent (double) solution at its exact angle, not at +-sqrt of the rounding
    half = np.where(tan_lo, 0.0, np.where(tan_hi, np.pi, half))
    shape = np.broadcast_shapes(theta0.shape, half.shape)
    theta = np.full((*shape, 2), np.nan)
    valid = np.zeros((*shape, 2), dtype=bool)
    ok0 = (exists & ~degen) | free
    theta[..., 0] = np.where(ok0, wrap(np.where(free & ~exact, 0.0, theta0 + half)), np.nan)
    theta[..., 1] = np.where(two, wrap(theta0 - half), np.nan)
    valid[..., 0] = ok0
    valid[..., 1] = two
    return SP3Result(theta, valid, np.broadcast_to(free, shape).copy())
