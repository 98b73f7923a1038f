"""Paden-Kahan subproblems: random cases built with scipy's Rotation as the oracle."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from hypothesis import assume, example, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from kinematics.paden_kahan import subproblem1, subproblem2, subproblem3, wrap

N = 500
EPS = float(np.finfo(float).eps)
# Rounding-level tolerances below are TOL_ROOT (the solvers' own 64 eps) times a first-order
# bound of the error of the quantity checked, in units of eps.
TOL_ROOT = 64.0 * EPS


def _unit(rng: np.random.Generator, n: int) -> np.ndarray:
    w = rng.normal(size=(n, 3))
    return w / np.linalg.norm(w, axis=1, keepdims=True)


def _rot(w: np.ndarray, theta: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Oracle: rotate vectors x about unit axes w by theta (scipy)."""
    return Rotation.from_rotvec(w * theta[:, None]).apply(x)


def _angle_close(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.abs(wrap(a - b)) < 1e-9


# ---------------------------------------------------------------- subproblem 1


def test_sp1_recovers_angle_and_reproduces_target() -> None:
    rng = np.random.default_rng(1)
    w = _unit(rng, N) * rng.uniform(0.5, 3.0, size=(N, 1))  # non-unit axes are normalised
    wu = w / np.linalg.norm(w, axis=1, keepdims=True)
    r = rng.uniform(-300, 300, size=(N, 3))
    p = rng.uniform(-500, 500, size=(N, 3))
    theta = rng.uniform(-np.pi, np.pi, size=N)
    q = r + _rot(wu, theta, p - r)
    res = subproblem1(w, p, q, r)
    assert res.valid.all()
    assert not res.free.any()
    assert _angle_close(res.theta, theta).all()
    back = r + _rot(wu, res.theta, p - r)
    assert np.abs(back - q).max() < 1e-9


def test_sp1_default_axis_point_is_origin_and_broadcasts() -> None:
    rng = np.random.default_rng(2)
    p = rng.normal(size=(N, 3)) * 100
    theta = rng.uniform(-np.pi, np.pi, size=N)
    w = np.array([0.0, 0.0, 1.0])
    q = _rot(np.tile(w, (N, 1)), theta, p)
    res = subproblem1(w, p, q)
    assert res.theta.shape == (N,)
    assert _angle_close(res.theta, theta).all()


def test_sp1_unsolvable_is_nan_and_invalid() -> None:
    w = np.array([0.0, 0.0, 1.0])
    p = np.array([[100.0, 0, 0], [100.0, 0, 0]])
    q = np.array([[0.0, 100.0, 1.0], [0.0, 90.0, 0.0]])  # wrong height / wrong radius
    res = subproblem1(w, p, q)
    assert not res.valid.any()
    assert np.isnan(res.theta).all()


def test_sp1_point_on_axis_is_free() -> None:
    w = np.array([0.0, 1.0, 0.0])
    r = np.array([5.0, 0.0, 5.0])
    p = r + np.array([0.0, 30.0, 0.0])
    res = subproblem1(w, p, p, r)
    assert res.valid and res.free and res.theta == 0.0


# ---------------------------------------------------------------- subproblem 2


def _sp2_cases(rng: np.random.Generator, n: int):
    w1, w2 = _unit(rng, n), _unit(rng, n)
    r = rng.uniform(-200, 200, size=(n, 3))
    p = rng.uniform(-400, 400, size=(n, 3))
    t1 = rng.uniform(-np.pi, np.pi, size=n)
    t2 = rng.uniform(-np.pi, np.pi, size=n)
    q = r + _rot(w1, t1, _rot(w2, t2, p - r))
    return w1, w2, r, p, q, t1, t2


def test_sp2_finds_known_solution_and_all_reproduce_target() -> None:
    rng = np.random.default_rng(3)
    w1, w2, r, p, q, t1, t2 = _sp2_cases(rng, N)
    res = subproblem2(w1, w2, p, q, r)
    assert res.theta1.shape == (N, 2)
    assert (res.valid.sum(axis=1) == 2).all()  # generic case: two solutions
    for k in range(2):
        back = r + _rot(w1, res.theta1[:, k], _rot(w2, res.theta2[:, k], p - r))
        assert np.abs(back - q).max() < 1e-8
    known = (_angle_close(res.theta1, t1[:, None]) & _angle_close(res.theta2, t2[:, None])).any(
        axis=1
    )
    assert known.all()
    # the two solutions are distinct
    assert (np.abs(wrap(res.theta2[:, 0] - res.theta2[:, 1])) > 1e-6).all()


def test_sp2_no_solution_when_radii_differ_or_gamma_imaginary() -> None:
    w1 = np.array([0.0, 0.0, 1.0])
    w2 = np.array([0.0, 1.0, 0.0])
    p = np.array([[100.0, 0.0, 0.0], [0.0, 100.0, 0.0]])
    # radius mismatch; then: p on axis 2 stays at (0, 100, 0), which axis 1 keeps
    # at height 0, so q at height 100 cannot be reached although |q| = |p|
    q = np.array([[0.0, 50.0, 0.0], [0.0, 0.0, 100.0]])
    res = subproblem2(w1, w2, p, q)
    assert not res.valid.any()
    assert np.isnan(res.theta1).all() and np.isnan(res.theta2).all()


def test_sp2_single_solution_when_gamma_zero() -> None:
    # z in the plane of w1, w2: gamma = 0, one solution
    w1 = np.array([0.0, 0.0, 1.0])
    w2 = np.array([1.0, 0.0, 0.0])
    u = np.array([0.0, 0.0, 100.0])  # rotate about x by 30 deg: z = (0, -50, 86.6)
    t2 = np.deg2rad(30.0)
    z = Rotation.from_rotvec(w2 * t2).apply(u)
    # choose z that lies in the span of w1, w2 instead: rotate u about x by 0 -> z = u
    res = subproblem2(w1, w2, u, u)
    assert res.valid.sum() == 1 and res.valid[0]
    assert res.free1  # u on axis 1: the rotation about it is arbitrary
    res2 = subproblem2(w1, w2, u, z)
    assert res2.valid.sum() == 2


def test_sp2_parallel_axes_invalid() -> None:
    w = np.array([0.0, 0.0, 1.0])
    res = subproblem2(w, w, [1.0, 0, 0], [0, 1.0, 0])
    assert not res.valid.any()


# ---------------------------------------------------------------- subproblem 3


def test_sp3_two_solutions_reproduce_distance() -> None:
    rng = np.random.default_rng(4)
    w = _unit(rng, N)
    r = rng.uniform(-200, 200, size=(N, 3))
    p = rng.uniform(-400, 400, size=(N, 3))
    q = rng.uniform(-400, 400, size=(N, 3))
    theta = rng.uniform(-np.pi, np.pi, size=N)
    delta = np.linalg.norm(q - (r + _rot(w, theta, p - r)), axis=1)
    res = subproblem3(w, p, q, delta, r)
    assert res.valid.all()
    for k in range(2):
        d = np.linalg.norm(q - (r + _rot(w, res.theta[:, k], p - r)), axis=1)
        assert np.abs(d - delta).max() < 1e-8
    assert (_angle_close(res.theta, theta[:, None])).any(axis=1).all()


def test_sp3_tangent_and_unreachable_counts() -> None:
    w = np.array([0.0, 0.0, 1.0])
    p = np.array([100.0, 0.0, 0.0])
    q = np.array([300.0, 0.0, 40.0])
    # |u'| = 100, |v'| = 300, height difference 40: reachable delta'
    # in [200, 400]; delta = sqrt(delta'^2 + 40^2)
    d_lo = np.hypot(200.0, 40.0)
    d_hi = np.hypot(400.0, 40.0)
    deltas = np.array([d_lo, d_hi, d_lo - 1e-3, d_hi + 1e-3, 30.0, 0.5 * (d_lo + d_hi)])
    res = subproblem3(w, p, q, deltas)
    assert res.valid.sum(axis=1).tolist() == [1, 1, 0, 0, 0, 2]
    assert np.isnan(res.theta[~res.valid]).all()
    assert np.isfinite(res.theta[res.valid]).all()
    assert abs(wrap(res.theta[0, 0])) < 1e-6  # nearest: p rotated towards q
    assert abs(abs(res.theta[1, 0]) - np.pi) < 1e-6  # farthest: half turn


def test_sp3_point_on_axis_free_or_none() -> None:
    w = np.array([1.0, 0.0, 0.0])
    p = np.array([50.0, 0.0, 0.0])  # on the axis
    q = np.array([0.0, 30.0, 40.0])
    d = float(np.linalg.norm(q - p))
    res = subproblem3(w, p, q, [d, d + 1.0])
    assert res.free.tolist() == [True, False]
    assert res.valid.sum(axis=1).tolist() == [1, 0]


@pytest.mark.parametrize(
    ("call", "name"),
    [
        (lambda: subproblem1([0, 0, 0], [1, 0, 0], [0, 1, 0]), "w"),
        (lambda: subproblem1([0, 0, 1], [1, 0], [0, 1, 0]), "p"),
        (lambda: subproblem1([0, 0, 1], [1, 0, 0], [np.nan, 1, 0]), "q"),
        (lambda: subproblem2([0, 0, 1], [1, 0, 0], [1, 0, 0], [0, 1, 0], r=[1, 2]), "r"),
        (lambda: subproblem3([0, 0, 1], [1, 0, 0], [0, 1, 0], -1.0), "delta"),
    ],
)
def test_bad_input_names_argument(call, name: str) -> None:
    with pytest.raises(ValueError, match=f"^{name}:"):
        call()


# ---------------------------------------------------------------- properties

_unit_vec = st.tuples(*[st.floats(-1, 1) for _ in range(3)]).filter(
    lambda v: float(np.linalg.norm(v)) > 0.2
)
_angle = st.floats(-np.pi, np.pi)
_pt = st.tuples(*[st.floats(-500, 500) for _ in range(3)])
#: Axes and angles of a zero rotation (issue 11's double roots, below).
_ZERO_ROTATION: dict[str, Any] = {
    "w1": (0.0, -0.25, -1.0),
    "w2": (0.0, 0.0, 1.0),
    "t1": 0.0,
    "t2": 0.0,
    "p": (0.0, 0.0, 0.0),
}


@settings(max_examples=150, deadline=None)
@given(_unit_vec, _unit_vec, _angle, _angle, _pt, _pt)
# hypothesis finds (issue 11): a zero rotation with p - r in the plane of the axes is a
# double root (gamma = 0); it was lost (g2c = -326 eps below a limit of 256 eps) ...
@example(**_ZERO_ROTATION, r=(0.0, -18.0, -78.0))
# ... or split into two roots +-6e-7 rad apart (neither the generating pair)
@example(**_ZERO_ROTATION, r=(0.0, -19.0, -77.0))
# fuzz find: p - r 6.8e-5 mm out of the plane of the axes, two roots 2e-6 rad apart; the
# generating one comes back 2.6e-9 rad off, which is the problem's conditioning near a
# double root (the property's fixed 1e-9 rad was wrong, see _sp2_angle_tol)
@example(
    w1=(1.0, 0.0, 0.0),
    w2=(0.03125, 0.0, 1.0),
    t1=0.0,
    t2=0.0,
    p=(0.0, 0.0, 65.0),
    r=(0.0, 6.79e-05, 0.0),
)
def test_sp2_property_known_solution_found(w1, w2, t1, t2, p, r) -> None:
    a1 = np.array(w1) / np.linalg.norm(w1)
    a2 = np.array(w2) / np.linalg.norm(w2)
    assume(np.linalg.norm(np.cross(a1, a2)) > 0.1)
    p, r = np.array(p), np.array(r)
    assume(np.linalg.norm(np.cross(p - r, a2)) > 1.0)  # p not (nearly) on axis 2
    q = r + _rot(a1[None], np.array([t1]), _rot(a2[None], np.array([t2]), (p - r)[None]))[0]
    res = subproblem2(a1, a2, p, q, r)
    assert res.valid[0]
    for k in np.flatnonzero(res.valid):
        back = (
            r
            + _rot(
                a1[None],
                res.theta1[k : k + 1],
                _rot(a2[None], res.theta2[k : k + 1], (p - r)[None]),
            )[0]
        )
        assert np.abs(back - q).max() < 1e-7
    # the generating pair is among the roots (a double root is reported once), to the
    # accuracy the data allow; the angle about axis 1 is arbitrary where q is on it
    tol1, tol2 = _sp2_angle_tol(a1, a2, p, q, r, float(t2))
    found = (np.abs(wrap(res.theta2 - t2)) <= tol2) & (
        (np.abs(wrap(res.theta1 - t1)) <= tol1) | bool(res.free1)
    )
    assert found.any()


def _sp2_angle_tol(
    a1: np.ndarray, a2: np.ndarray, p: np.ndarray, q: np.ndarray, r: np.ndarray, t2: float
) -> tuple[float, float]:
    """Accuracy (rad) of the subproblem-2 root generated by (t1, t2), from error propagation.

    The intermediate point z = alpha w1 + beta w2 + gamma (w1 x w2) (eq. 4.42): alpha and
    beta carry ~eps L / s (L = |p| + |q| + 2 |r| the size of the data, s = |w1 x w2|).
    gamma s = sqrt(g2c) with g2c = m^2 - n^2 carrying d <= 16 eps (m + n) L / s (n <= m =
    |v x w1|, see _sp2_core): away from a double root gamma s carries d / (2 gamma s);
    nearer than sqrt(4 lim) (lim the solver's merge limit TOL_ROOT 2m 2L / s, above d) the
    root may be merged at gamma = 0, which is off by gamma s <= 2 sqrt(lim). An error dz in
    z turns the angles by dz / radius: about axis 2 the radius of u, about axis 1 that of v
    (m). Every term is taken with TOL_ROOT.
    """
    u, v = p - r, q - r
    s = float(np.linalg.norm(np.cross(a1, a2)))
    big = float(np.linalg.norm(p) + np.linalg.norm(q) + 2.0 * np.linalg.norm(r))
    m = float(np.linalg.norm(np.cross(v, a1)))
    rho2 = float(np.linalg.norm(np.cross(u, a2)))
    z = _rot(a2[None], np.array([t2]), u[None])[0]
    gs = abs(float(z @ np.cross(a1, a2))) / s  # the generating root's |gamma| s
    d = 16.0 * EPS * 2.0 * m * big / s
    lim = TOL_ROOT * 2.0 * m * 2.0 * big / s
    dgs = d / gs if gs * gs > 4.0 * lim else 2.0 * np.sqrt(lim)
    dz = TOL_ROOT * big / s + dgs
    return dz / max(m, 1e-300), dz / rho2


@settings(max_examples=150, deadline=None)
@given(_unit_vec, _angle, _pt, _pt, _pt)
# a tangent case (theta = 0 is a double root) once lost to rounding of delta
@example(w=(0.0, 1.0, 1.0), t=0.0, p=(0.0, 0.0, 0.0), q=(0.0, 0.0, 164.0), r=(0.0, 1.0, 0.0))
# hypothesis find (issue 11): p = q, a 3.3e-5 mm distance on a 552 mm circle; the acos of
# eq. 4.36 next to 1 merged the two roots +-5.96e-8 rad into one at 5.77e-8 (1.04e-6 mm off)
@example(
    w=(1.0, 0.0, 1.0), t=5.96e-8, p=(-10.0, 0.0, 0.0), q=(-10.0, 0.0, 0.0), r=(0.0, 500.0, -320.0)
)
# fuzz finds: p = q 1.2e-7 mm off the axis (within tol * scale: "free"); theta = 0 was
# refused (delta = 0 compared with the middle of the reachable band) and theta = 1 came
# back as "any angle, 0" at 1.1e-7 mm from delta instead of the exact solution
@example(
    w=(0.0, 1.0, 0.0), t=0.0, p=(0.0, 0.0, 0.0), q=(0.0, 0.0, 0.0), r=(0.0, 60.0, 1.192092896e-07)
)
@example(
    w=(0.0, 1.0, 0.0), t=1.0, p=(0.0, 0.0, 0.0), q=(0.0, 0.0, 0.0), r=(0.0, 60.0, 1.192092896e-07)
)
# fuzz find: p on the axis, q 1 mm from it nearly along the axis (4e-9 mm off): delta' =
# sqrt(delta^2 - h^2) rounds to 0 < the band [4e-9, 4e-9] - tol: refused
@example(w=(0.25, 0.0, 1e-09), t=0.0, p=(0.0, 0.0, 0.0), q=(1.0, 0.0, 0.0), r=(0.0, 0.0, 0.0))
# stress find (the same property on 4e5 hypothesis-like inputs, numpy-batched): p = q 8e-7
# mm from an axis through r at 320 mm; t ~ pi, the oracle's delta exceeds the band's 2 |u'|
# by 7e-15 mm, its own rounding (eps |r|); the tangent limit scaled with |u| + |v| = 2e-6 mm
@example(
    w=(-1.0, 1.0, 1.0),
    t=3.14159,
    p=(-1e-09, 1e-09, -320.0),
    q=(-1e-09, 1e-09, -320.0),
    r=(1e-09, 1e-06, -320.0),
)
def test_sp3_property_distance_reproduced(w, t, p, q, r) -> None:
    a = np.array(w) / np.linalg.norm(w)
    p, q, r = np.array(p), np.array(q), np.array(r)
    delta = float(np.linalg.norm(q - (r + _rot(a[None], np.array([t]), (p - r)[None])[0])))
    res = subproblem3(a, p, q, delta, r)
    assert res.valid[0] or res.free
    # |d(theta) - delta| <= 16 TOL_ROOT L: the distance's slope in theta is at most
    # min(|u'|, |v'|), so angle errors of eps (|u| / |u'| + |v| / |v'|) cost eps (|u| + |v|);
    # a tangent root placed at its exact angle moves d by lim / delta <= 11 TOL_ROOT L (the
    # solver's tangent limit); the oracle's own rounding is a few eps L.
    L = float(np.linalg.norm(p) + np.linalg.norm(q) + 2.0 * np.linalg.norm(r) + delta)
    for k in np.flatnonzero(res.valid):
        d = np.linalg.norm(q - (r + _rot(a[None], res.theta[k : k + 1], (p - r)[None])[0]))
        assert abs(d - delta) <= 16.0 * TOL_ROOT * L


def test_sp2_near_axis_one_stays_exact() -> None:
    # q a hair off axis 1: two genuine solutions (theta1 differing by ~pi), both exact
    w1 = np.array([0.0, 0.0, 1.0])
    w2 = np.array([1.0, 0.0, 0.0])
    p = np.array([0.0, 300.0, 200.0])
    radius = float(np.linalg.norm(p))
    for e in (1e-3, 1e-5, 2e-6):  # above tol * scale = 7e-7 mm, the on-axis ("free") limit
        q = np.array([e, 0.0, np.sqrt(radius**2 - e**2)])
        res = subproblem2(w1, w2, p, q)
        assert res.valid.sum() == 2
        for k in range(2):
            back = _rot(
                w1[None], res.theta1[k : k + 1], _rot(w2[None], res.theta2[k : k + 1], p[None])
            )
            assert np.abs(back[0] - q).max() < 1e-9


# ---------------------------------------------------------------- double roots (issue 11)


@pytest.mark.parametrize("r", [(0.0, -18.0, -78.0), (0.0, -19.0, -77.0)])
def test_sp2_double_root_once_and_exact(r) -> None:
    # p = q with p - r in the plane of both axes: theta1 = theta2 = 0 is a double root
    w1 = np.array([0.0, -0.25, -1.0])
    w2 = np.array([0.0, 0.0, 1.0])
    p = np.zeros(3)
    res = subproblem2(w1, w2, p, p, r)
    assert res.valid.tolist() == [True, False]
    a1 = w1 / np.linalg.norm(w1)
    u = p - np.array(r)
    s = float(np.linalg.norm(np.cross(a1, w2)))
    m = float(np.linalg.norm(np.cross(u, a1)))  # radius of q about axis 1
    rho2 = float(np.linalg.norm(np.cross(u, w2)))  # radius of p about axis 2
    # angle error <= eps (|u| + |v|) / (|w1 x w2| min(radius)) per first-order propagation
    # (z from alpha, beta has error eps (|u| + |v|) / |w1 x w2|), times TOL_ROOT
    tol = TOL_ROOT * 2.0 * float(np.linalg.norm(u)) / (s * min(m, rho2))
    assert abs(res.theta1[0]) <= tol and abs(res.theta2[0]) <= tol  # was +-6e-7 or NaN


def test_sp2_double_roots_batch_once_at_generating_angles() -> None:
    # z in the span of w1, w2 (gamma = 0): u = exp(-xi2 t2) z, v = exp(xi1 t1) z
    rng = np.random.default_rng(11)
    w1, w2 = _unit(rng, 4 * N), _unit(rng, 4 * N)
    s = np.linalg.norm(np.cross(w1, w2), axis=1)
    keep = s > 0.1
    w1, w2, s = w1[keep][:N], w2[keep][:N], s[keep][:N]
    n = len(s)
    z = rng.uniform(-300, 300, size=(n, 1)) * w1 + rng.uniform(-300, 300, size=(n, 1)) * w2
    t1 = rng.uniform(-np.pi, np.pi, size=n)
    t2 = rng.uniform(-np.pi, np.pi, size=n)
    r = rng.uniform(-200, 200, size=(n, 3))
    u, v = _rot(w2, -t2, z), _rot(w1, t1, z)
    res = subproblem2(w1, w2, r + u, r + v, r)
    assert (res.valid.sum(axis=1) == 1).all() and res.valid[:, 0].all()
    m = np.linalg.norm(np.cross(v, w1), axis=1)
    rho2 = np.linalg.norm(np.cross(u, w2), axis=1)
    lengths = np.linalg.norm(u, axis=1) + np.linalg.norm(v, axis=1)
    # as above: eps (|u| + |v|) / (|w1 x w2| min(radius)), times TOL_ROOT (measured: ~1.5 eps)
    tol = TOL_ROOT * lengths / (s * np.minimum(m, rho2))
    assert (np.abs(wrap(res.theta1[:, 0] - t1)) <= tol).all()
    assert (np.abs(wrap(res.theta2[:, 0] - t2)) <= tol).all()


def test_sp3_small_distance_two_roots_exact() -> None:
    # the find: p = q rotated by +-5.96e-8 rad on a 552 mm circle is at 3.3e-5 mm
    w = np.array([1.0, 0.0, 1.0])
    p = np.array([-10.0, 0.0, 0.0])
    r = np.array([0.0, 500.0, -320.0])
    a = w / np.linalg.norm(w)
    t = 5.96e-8
    delta = float(np.linalg.norm(p - (r + _rot(a[None], np.array([t]), (p - r)[None])[0])))
    res = subproblem3(w, p, p, delta, r)
    assert res.valid.tolist() == [True, True]
    rho = float(np.linalg.norm(np.cross(p - r, a)))
    # d theta = d delta / rho: delta and the lengths carry eps (2 |p - r| + delta)
    tol = TOL_ROOT * (2.0 * float(np.linalg.norm(p - r)) + delta) / rho
    assert abs(res.theta[0] - t) <= tol and abs(res.theta[1] + t) <= tol  # was one root, 5.77e-8


def test_sp3_small_angles_batch_two_roots_exact() -> None:
    rng = np.random.default_rng(12)
    w = _unit(rng, N)
    p = rng.uniform(-500, 500, size=(N, 3))
    r = rng.uniform(-500, 500, size=(N, 3))
    t = 10.0 ** rng.uniform(-10, -1, size=N)
    delta = np.linalg.norm(p - (r + _rot(w, t, p - r)), axis=1)
    res = subproblem3(w, p, p, delta, r)
    assert res.valid.all()
    rho = np.linalg.norm(np.cross(p - r, w), axis=1)
    tol = TOL_ROOT * (2.0 * np.linalg.norm(p - r, axis=1) + delta) / rho  # as above
    assert (np.abs(res.theta - np.stack([t, -t], axis=1)) <= tol[:, None]).all()


def test_sp3_point_within_tol_of_axis_free_with_exact_angle() -> None:
    # p = q at 1.2e-7 mm from the axis (tol * scale = 1.2e-7 mm): free, and the angle
    # reported is the exact one. delta = 0 was "no solution"; theta = 1 was reported as 0.
    w = np.array([0.0, 1.0, 0.0])
    p = np.zeros(3)
    r = np.array([0.0, 60.0, 1.192092896e-07])
    a = 1.192092896e-07  # |u'| = |v'|
    for t in (0.0, 1.0):
        delta = 2.0 * a * np.sin(t / 2.0)
        res = subproblem3(w, p, p, delta, r)
        assert res.valid.tolist() == [True, False] and bool(res.free)
        # d theta = d delta / a, with delta and a carrying eps |u| (u = p - r, 60 mm)
        assert abs(abs(res.theta[0]) - t) <= TOL_ROOT * 2.0 * 60.0 / a
    # out of the band [|a - b|, a + b] = [0, 2a] by more than tol * scale: no solution
    res = subproblem3(w, p, p, 2.0 * a + 2e-7, r)
    assert not res.valid.any() and not res.free


def test_sp3_point_on_axis_target_nearly_along_axis_is_free() -> None:
    # p on the axis; q 1 mm away, 4e-9 mm off the axis: |q - p| = 1 + 8e-18 rounds to 1, so
    # delta' = sqrt(delta^2 - h^2) = 0 although b = 4e-9 > tol * scale = 2e-9. Every angle
    # gives the distance 1 (to rounding): free, reported as 0.
    w = np.array([0.25, 0.0, 1e-9])
    p = np.zeros(3)
    q = np.array([1.0, 0.0, 0.0])
    res = subproblem3(w, p, q, 1.0)
    assert bool(res.free) and res.valid.tolist() == [True, False]
    assert res.theta[0] == 0.0


def test_sp3_tangent_limit_scales_with_the_coordinates() -> None:
    # u = p - r is 1e-6 mm long but the data are 320 mm from the origin, known to eps 320:
    # a distance 7e-15 mm beyond the reachable 2 |u'| is a tangent (half turn), not "none"
    w = np.array([-1.0, 1.0, 1.0])
    p = np.array([-1e-09, 1e-09, -320.0])
    r = np.array([1e-09, 1e-06, -320.0])
    a = w / np.linalg.norm(w)
    delta = float(np.linalg.norm(p - (r + _rot(a[None], np.array([3.14159]), (p - r)[None])[0])))
    res = subproblem3(w, p, p, delta, r)
    assert res.valid.tolist() == [True, False]  # was no solution
    # reported at the tangent (a half turn); the true roots +-3.14159 are merged into it
    # when hi = |u'|^2 (pi - t)^2 is within the solver's limit lim_hi, so the root is within
    # sqrt(lim_hi) / |u'| of them (lim_hi as in _sp3_core, S the size of the data)
    ua = (p - r) - a * float(a @ (p - r))
    rad = float(np.linalg.norm(ua))
    size = 2.0 * float(np.linalg.norm(p)) + 2.0 * float(np.linalg.norm(r))
    lim_hi = TOL_ROOT * (delta * (delta + 4.0 * size) + 4.0 * rad * size) + (TOL_ROOT * size) ** 2
    assert abs(wrap(abs(res.theta[0]) - 3.14159)) <= np.sqrt(lim_hi) / rad


# Hypothesis draws simple values (0, +-1, powers of 2, tiny numbers) and coordinates shared
# between points; the same kind of inputs, numpy-batched, reach many more such corners
# (find 8 of docs/testing.md came from a 4e5-input run of this; these fail on the code
# before issue 11).
_POOL = np.array(
    [0, 0, 0, 1, -1, 0.5, 2, 1e-9, -1e-9, 1.19e-7, 6.79e-5, 1e-3, 10, -10, 60, 500, -320, 0.25]
)


def _structured(rng: np.random.Generator, n: int, lim: float) -> np.ndarray:
    c = rng.choice(_POOL, size=(n, 3))
    mix = rng.random((n, 3))
    c = np.where(mix < 0.3, rng.uniform(-lim, lim, size=(n, 3)), c)
    c = np.where((mix > 0.3) & (mix < 0.4), np.round(rng.uniform(-lim, lim, size=(n, 3))), c)
    return np.clip(c, -lim, lim)


def _structured_angles(rng: np.random.Generator, n: int) -> np.ndarray:
    special = np.array([0.0, 1.0, -1.0, np.pi, -np.pi, 3.14159, 5.96e-8, 1e-12, np.pi / 2])
    return np.where(
        rng.random(n) < 0.5, rng.choice(special, size=n), rng.uniform(-np.pi, np.pi, size=n)
    )


def test_sp3_structured_inputs_batch() -> None:
    rng = np.random.default_rng(13)
    n = 40_000
    w, p, q, r = (_structured(rng, n, lim) for lim in (1.0, 500.0, 500.0, 500.0))
    keep = np.linalg.norm(w, axis=1) > 0.2
    q = np.where(rng.random((n, 1)) < 0.3, p, q)  # p = q: small distances, tangents
    t = _structured_angles(rng, n)
    w, p, q, r, t = w[keep], p[keep], q[keep], r[keep], t[keep]
    a = w / np.linalg.norm(w, axis=1, keepdims=True)
    delta = np.linalg.norm(q - (r + _rot(a, t, p - r)), axis=1)
    res = subproblem3(a, p, q, delta, r)
    assert (res.valid[:, 0] | res.free).all()
    size = np.linalg.norm(p, axis=1) + np.linalg.norm(q, axis=1) + 2.0 * np.linalg.norm(r, axis=1)
    for k in range(2):
        m = res.valid[:, k]
        d = np.linalg.norm(q[m] - (r[m] + _rot(a[m], res.theta[m, k], p[m] - r[m])), axis=1)
        # as in test_sp3_property_distance_reproduced: 16 TOL_ROOT L
        assert (np.abs(d - delta[m]) <= 16.0 * TOL_ROOT * (size[m] + delta[m])).all()


def test_sp2_structured_inputs_batch() -> None:
    rng = np.random.default_rng(14)
    n = 40_000
    w1, w2, p, r = (_structured(rng, n, lim) for lim in (1.0, 1.0, 500.0, 500.0))
    t1, t2 = _structured_angles(rng, n), _structured_angles(rng, n)
    ok = (np.linalg.norm(w1, axis=1) > 0.2) & (np.linalg.norm(w2, axis=1) > 0.2)
    w1, w2, p, r, t1, t2 = w1[ok], w2[ok], p[ok], r[ok], t1[ok], t2[ok]
    a1 = w1 / np.linalg.norm(w1, axis=1, keepdims=True)
    a2 = w2 / np.linalg.norm(w2, axis=1, keepdims=True)
    # as the property: axes not nearly parallel, p not nearly on axis 2
    ok = (np.linalg.norm(np.cross(a1, a2), axis=1) > 0.1) & (
        np.linalg.norm(np.cross(p - r, a2), axis=1) > 1.0
    )
    a1, a2, p, r, t1, t2 = a1[ok], a2[ok], p[ok], r[ok], t1[ok], t2[ok]
    q = r + _rot(a1, t1, _rot(a2, t2, p - r))
    res = subproblem2(a1, a2, p, q, r)
    assert res.valid[:, 0].all()
    for k in range(2):
        m = res.valid[:, k]
        back = r[m] + _rot(a1[m], res.theta1[m, k], _rot(a2[m], res.theta2[m, k], p[m] - r[m]))
        assert np.abs(back - q[m]).max() < 1e-7  # as the property
