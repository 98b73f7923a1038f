"""Peer of the nonlinear self-calibration model (section 5.3): plain Gauss-Newton.

Residual per pose and leg pair ``|p_i - p_j| - |p''_i - p''_j|`` (mm), parameters
``(dt, dp')`` per leg and the platform points ``dp''`` (the leg-end distances
identified). Every step re-linearises at the current model and takes (halved until the cost
falls) the
minimum-norm ``numpy.linalg.lstsq`` solution of the column-equilibrated system among
the steps that keep the leg-end perimeter (the scale gauge; the other gauge
directions are exact null directions and fall below ``rcond``);
every iterate is scaled so that the perimeter keeps its nominal value exactly (the
scale :mod:`calibration.nonlinear` sets).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg
from scipy.optimize import least_squares

from bench.peers.chains import Geometry, Index, left_jacobian, leg_ends, pair_rows
from kinematics.robot import Robot
from kinematics.se3 import Array


@dataclass
class NonlinearResult:
    """The identified robot, the steps taken and the final mean distance error (mm)."""

    robot: Robot
    iterations: int
    value: float


def _pairs(N: int) -> tuple[Index, Index]:
    """Every leg pair: the ring first, then the others (a rigid platform for N > 3)."""
    ring = [(k, (k + 1) % N) for k in range(N)]
    rest = [(i, j) for i in range(N) for j in range(i + 2, N) if not (i == 0 and j == N - 1)]
    ii, jj = zip(*(ring + rest), strict=True)
    return np.array(ii, dtype=np.intp), np.array(jj, dtype=np.intp)


def _terms(geom: Geometry, q: Array, ii: Index, jj: Index, n: int) -> tuple[Array, Array]:
    """Residuals (P, K) and Jacobian (P, K, n) of the distance model at ``geom``."""
    p, Jx, _ = leg_ends(geom, q, params=True)
    dist, J = pair_rows(geom, p, Jx, ii, jj, n)
    dP = geom.platform[jj] - geom.platform[ii]
    a = np.linalg.norm(dP, axis=-1)
    uP = dP / a[:, None]
    nl = geom.n_leg_params
    for k in range(len(ii)):  # d a_k / d p''_j = uP_k, d a_k / d p''_i = -uP_k
        J[:, k, nl + 3 * int(jj[k]) : nl + 3 * int(jj[k]) + 3] -= uP[k]
        J[:, k, nl + 3 * int(ii[k]) : nl + 3 * int(ii[k]) + 3] += uP[k]
    return dist - a, J


def _moved(geom: Geometry, dx: Array, perimeter: float) -> Geometry:
    """A copy of ``geom`` with the step ``dx`` applied (legs and platform points), then
    scaled so that the leg-end perimeter is ``perimeter`` (the scale gauge)."""
    out = Geometry([T.copy() for T in geom.T0], geom.twists, geom.leg_end.copy(), geom.platform)
    out.update(dx)
    out.platform = geom.platform + dx[geom.n_leg_params :].reshape(-1, 3)
    ring = np.linalg.norm(np.roll(out.platform, -1, axis=0) - out.platform, axis=1)
    out.scaled(perimeter / float(np.sum(ring)))
    return out


def _step(A: Array, r: Array, geom: Geometry, c: Array, rcond: float) -> Array:
    """Minimum-norm least-squares ``A dz = -r`` (``dz = c dx``, singular values below
    ``rcond`` times the largest dropped) among the steps that keep the leg-end perimeter."""
    u = np.roll(geom.platform, -1, axis=0) - geom.platform
    u /= np.linalg.norm(u, axis=1)[:, None]
    g = np.zeros(A.shape[1])  # d perimeter / d x: only the platform points
    g[geom.n_leg_params :] = (np.roll(u, 1, axis=0) - u).ravel()
    Q = scipy.linalg.null_space((g / c)[None, :])
    return np.asarray(Q @ np.linalg.lstsq(A @ Q, -r, rcond=rcond)[0])


def nonlinear(
    robot: Robot,
    q: Array,
    max_iterations: int = 50,
    ftol: float = 1e-12,
    rcond: float = 1e-9,
) -> NonlinearResult:
    """The nonlinear model identified from the joint readings ``q`` (P, n_joints).

    For robots whose joints are all revolute about axes through their frame origins
    (the uniform scale is then a gauge direction), e.g. the thesis robot.
    """
    geom = Geometry.of(robot)
    ii, jj = _pairs(robot.n_legs)
    n = geom.n_leg_params + 3 * robot.n_legs
    perimeter = float(np.sum(robot.distances))
    r, J = _terms(geom, q, ii, jj, n)
    cost = 0.5 * float(np.sum(r**2))
    it = 0
    for k in range(1, max_iterations + 1):
        it = k
        A = J.reshape(-1, n)
        c = np.linalg.norm(A, axis=0)  # unit columns: the rank decision sees the geometry
        c[c == 0] = 1.0
        dx = _step(A / c, r.ravel(), geom, c, rcond) / c
        for _ in range(20):  # halve the step until the cost falls
            trial = _moved(geom, dx, perimeter)
            r_t, J_t = _terms(trial, q, ii, jj, n)
            cost_t = 0.5 * float(np.sum(r_t**2))
            if cost_t < cost:
                break
            dx = dx / 2
        else:
            break  # no step lowers the cost: the floor of the data
        geom, r, J, cost_prev, cost = trial, r_t, J_t, cost, cost_t
        if cost_prev - cost <= ftol * cost_prev:
            break
    return NonlinearResult(geom.robot(robot), it, float(np.mean(np.abs(r))))


class _Scaled:
    """The distance model in absolute errors ``x`` on the nominal geometry, scaled to
    the nominal perimeter: ``F(x) = lambda(x) r(x)``, ``lambda = perimeter_n /
    perimeter(x)`` (the residuals of the geometry scaled to the nominal perimeter:
    they scale with the lengths), so that the uniform scale is a null direction."""

    def __init__(self, robot: Robot, q: Array) -> None:
        self.nominal, self.q = Geometry.of(robot), q
        self.ii, self.jj = _pairs(robot.n_legs)
        self.nl = self.nominal.n_leg_params
        self.n = self.nl + 3 * robot.n_legs
        self.perimeter = float(np.sum(robot.distances))

    def geometry(self, x: Array) -> Geometry:
        """Nominal ``T0 <- exp(hat(dt)) T0``, ``p' + dp'``, ``p'' + dp''`` (absolute)."""
        g = self.nominal
        out = Geometry([T.copy() for T in g.T0], g.twists, g.leg_end.copy(), g.platform.copy())
        out.update(x)
        out.platform = g.platform + x[self.nl :].reshape(-1, 3)
        return out

    def __call__(self, x: Array) -> tuple[Array, Array]:
        """``F`` (P K,) and its Jacobian (P K, n) at ``x``."""
        geom = self.geometry(x)
        r, J = _terms(geom, self.q, self.ii, self.jj, self.n)
        J = J.reshape(-1, self.n)
        for cols, n in zip(geom.leg_columns(), geom.sizes, strict=True):  # d(left twist)/d dt
            dts = x[cols][: 6 * n].reshape(n, 6)
            for j, Jl in enumerate(left_jacobian(dts)):
                c = slice(cols.start + 6 * j, cols.start + 6 * j + 6)
                J[:, c] = J[:, c] @ Jl
        u = np.roll(geom.platform, -1, axis=0) - geom.platform
        per = float(np.sum(np.linalg.norm(u, axis=1)))
        u /= np.linalg.norm(u, axis=1)[:, None]
        g = np.zeros(self.n)  # d perimeter / d x
        g[self.nl :] = (np.roll(u, 1, axis=0) - u).ravel()
        lam = self.perimeter / per
        rf = r.ravel()
        return lam * rf, lam * (J - np.outer(rf, g) / per)


def nonlinear_least_squares(
    robot: Robot, q: Array, method: str = "trf", tol: float = 1e-12, rcond: float = 1e-9
) -> NonlinearResult:
    """The same model solved by :func:`scipy.optimize.least_squares` (analytic Jacobian).

    The unknowns are ``z`` with ``x = B z``, ``B`` the observable directions of the
    scaled model at the nominal robot (right singular vectors of its
    column-equilibrated Jacobian above ``rcond``): gauge-free reduced coordinates.
    """
    model = _Scaled(robot, q)
    _, J0 = model(np.zeros(model.n))
    c = np.linalg.norm(J0, axis=0)
    c[c == 0] = 1.0
    _, S, Vt = np.linalg.svd(J0 / c, full_matrices=False)
    B = np.linalg.qr((Vt[: int(np.sum(rcond * S[0] < S))] / c).T)[0]
    cache: dict[str, Array] = {}

    def evaluate(z: Array) -> tuple[Array, Array]:
        if "z" not in cache or not np.array_equal(cache["z"], z):
            cache["z"], (cache["F"], cache["J"]) = z.copy(), model(B @ z)
        return cache["F"], cache["J"]

    res = least_squares(
        lambda z: evaluate(z)[0],
        np.zeros(B.shape[1]),
        jac=lambda z: evaluate(z)[1] @ B,
        method=method,
        ftol=tol,
        xtol=tol,
        gtol=tol,
    )
    geom = model.geometry(B @ res.x)
    ring = np.linalg.norm(np.roll(geom.platform, -1, axis=0) - geom.platform, axis=1)
    geom.scaled(model.perimeter / float(np.sum(ring)))
    F, _ = evaluate(res.x)
    return NonlinearResult(geom.robot(robot), int(res.nfev), float(np.mean(np.abs(F))))
