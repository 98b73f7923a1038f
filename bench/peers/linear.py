"""Peer of the linear self-calibration models (sections 5.4, 5.5): plain Gauss-Newton.

Model (i), ``linear_distance``: residual ``y_k = a_k - |p_{k+1} - p_k|`` over the ring
of leg-end distances, parameters ``(dt, dp')`` per leg and the distances ``a``.
Model (ii), ``linear_residue``: the passive joints predicted from the actuated ones
(batched Newton on the ring constraints ``|p_{k+1} - p_k| = a_k``), residue
``q_measured - q_predicted``, Jacobian ``-G_q^-1 G_x`` (implicit function theorem).

Every step is the minimum-norm ``numpy.linalg.lstsq`` solution in the metric
(mm, rad x L; columns equilibrated for the rank decision), restricted to
``sum(da) = 0`` (the scale gauge of the linear models),
and the iteration stops as :mod:`calibration.linear` does: when the tracked metric
changes by less than ``ftol`` relatively, or the step is below ``xtol``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from bench.peers.chains import Geometry, Index, leg_ends, metric, pair_rows
from kinematics.robot import Robot
from kinematics.se3 import Array


@dataclass
class LinearResult:
    """The identified robot, the steps taken and the final metric."""

    robot: Robot
    iterations: int
    value: float


class _Ring:
    """Model (i) terms: ring distances, their rows and the gauge-restricted metric."""

    def __init__(self, robot: Robot) -> None:
        self.geom = Geometry.of(robot)
        self.a = np.array(robot.distances, dtype=float)
        N = robot.n_legs
        self.ii: Index = np.arange(N, dtype=np.intp)
        self.jj: Index = (self.ii + 1) % N
        self.nl = self.geom.n_leg_params
        self.n = self.nl + N
        # gauge coordinates z = dx / scale: a rotation counts as rad x L (scale 1/L),
        # as in calibration.linear.step_metric
        self.scale = 1.0 / metric(self.geom, self.n)
        C = np.zeros((1, self.n))
        C[0, self.nl :] = 1.0  # sum(da) = 0
        self.Z = scipy.linalg.null_space(C * self.scale)

    def residual(self, q: Array, rows: bool) -> tuple[Array, Array | None]:
        """``y = a - dist`` (P, N) and ``d dist / dx - d a / dx`` (P, N, n) if ``rows``."""
        p, Jx, _ = leg_ends(self.geom, q, params=rows)
        if not rows:
            d = p[:, self.jj] - p[:, self.ii]
            return self.a - np.linalg.norm(d, axis=-1), None
        dist, G = pair_rows(self.geom, p, Jx, self.ii, self.jj, self.n)
        G[:, :, self.nl :] -= np.eye(len(self.a))
        return self.a - dist, G

    def step(self, G: Array, y: Array, rcond: float) -> Array:
        """Minimum-norm solution of ``G dx = y`` in the metric with ``sum(da) = 0``."""
        A = (G.reshape(-1, self.n) * self.scale) @ self.Z
        c = np.linalg.norm(A, axis=0)  # unit columns for the rank decision
        c[c == 0] = 1.0
        z = np.linalg.lstsq(A / c, y.ravel(), rcond=rcond)[0] / c
        return np.asarray(self.scale * (self.Z @ z))

    def take(self, dx: Array) -> None:
        self.geom.update(dx)
        self.a = self.a + dx[self.nl :]

    def robot(self, template: Robot) -> Robot:
        return self.geom.robot(template, distances=self.a)


def _stop(value: float, prev: float | None, dx: Array, scale: Array, o: dict[str, float]) -> bool:
    if value <= o["atol"]:
        return True
    if prev is None:
        return False
    small = float(np.max(np.abs(dx) / scale)) <= o["xtol"]
    return small or abs(prev - value) <= o["ftol"] * max(prev, value)


_OPTS = {"max_iterations": 30, "xtol": 1e-9, "ftol": 1e-3, "atol": 1e-13, "rcond": 1e-9}


def linear_distance(robot: Robot, q: Array, **options: float) -> LinearResult:
    """Model (i) identified from the joint readings ``q`` (P, n_joints) (Fig. 5.4)."""
    o = {**_OPTS, **options}
    ring = _Ring(robot)
    prev: float | None = None
    dx = np.zeros(ring.n)
    it = 0
    while True:
        y, G = ring.residual(q, rows=True)
        value = float(np.mean(np.abs(y)))  # eq. 5.34
        if _stop(value, prev, dx, ring.scale, o) or it >= o["max_iterations"]:
            break
        assert G is not None
        dx = ring.step(G, y, o["rcond"])
        ring.take(dx)
        prev, it = value, it + 1
    return LinearResult(ring.robot(robot), it, value)


def predict_passive(
    ring: _Ring, q: Array, passive: Index, tol: float = 1e-11, max_iter: int = 15
) -> tuple[Array, Array, Array]:
    """Passive joints closing the ring at the actuated values of ``q`` (batched Newton).

    Starts from the passive entries of ``q``. Returns the predicted ``q`` (P,
    n_joints), ``G_q`` (P, N, n_passive) and ``G_x`` (P, N, n) at the prediction.
    """
    q = np.array(q, dtype=float)
    for _ in range(max_iter):
        p, _, Jq = leg_ends(ring.geom, q, joints=True)
        d = p[:, ring.jj] - p[:, ring.ii]
        dist = np.linalg.norm(d, axis=-1)
        g = dist - ring.a
        if float(np.abs(g).max()) <= tol:
            break
        Gq = _joint_rows(d / dist[..., None], Jq, ring)[:, :, passive]
        q[:, passive] -= np.linalg.solve(Gq, g[..., None])[..., 0]
    p, Jx, Jq = leg_ends(ring.geom, q, params=True, joints=True)
    dist, Gx = pair_rows(ring.geom, p, Jx, ring.ii, ring.jj, ring.n)
    Gx[:, :, ring.nl :] -= np.eye(len(ring.a))
    d = p[:, ring.jj] - p[:, ring.ii]
    Gq = _joint_rows(d / dist[..., None], Jq, ring)[:, :, passive]
    return q, Gq, Gx


def _joint_rows(u: Array, Jq: list[Array], ring: _Ring) -> Array:
    """``d |p_j - p_i| / d q`` (P, K, n_joints) from the legs' joint Jacobians."""
    P, K = u.shape[:2]
    sizes = ring.geom.sizes
    starts = np.concatenate([[0], np.cumsum(sizes)])
    out = np.zeros((P, K, int(starts[-1])))
    for k in range(K):
        i, j = int(ring.ii[k]), int(ring.jj[k])
        out[:, k, starts[j] : starts[j + 1]] += np.einsum("pc,pcm->pm", u[:, k], Jq[j])
        out[:, k, starts[i] : starts[i + 1]] -= np.einsum("pc,pcm->pm", u[:, k], Jq[i])
    return out


def linear_residue(robot: Robot, q: Array, **options: float) -> LinearResult:
    """Model (ii) identified from the joint readings ``q`` (P, n_joints) (Fig. 5.5).

    Needs as many passive joints as legs (the thesis robot: 3), so that ``G_q`` is square.
    """
    o = {**_OPTS, **options}
    ring = _Ring(robot)
    passive = np.flatnonzero(robot.passive_mask)
    q_pred = np.array(q, dtype=float)
    prev: float | None = None
    dx = np.zeros(ring.n)
    it = 0
    while True:
        q_pred, Gq, Gx = predict_passive(ring, q_pred, passive)
        r = q[:, passive] - q_pred[:, passive]
        value = float(np.sqrt(np.mean(r**2)))  # eq. 5.49
        if _stop(value, prev, dx, ring.scale, o) or it >= o["max_iterations"]:
            break
        K = np.asarray(-np.linalg.solve(Gq, Gx), dtype=float)  # d q_pred / dx, (P, n_p, n)
        dx = ring.step(K, r, o["rcond"])
        ring.take(dx)
        prev, it = value, it + 1
    return LinearResult(ring.robot(robot), it, value)
