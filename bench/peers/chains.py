"""Batched leg-end kinematics with analytic Jacobians, for the peers.

A robot's legs are products of exponentials (eq. 4.7): the frame of dyad ``j`` of a
leg is ``F_j = F_{j-1} T0_j exp(hat(s_j) q_j)`` and the leg end is ``p = F_n p'``
(eq. 4.8). The errors are left-multiplied twists on every ``T0_j`` (in the frame
before the dyad, ``T0_j <- exp(hat(dt_j)) T0_j``) and additive leg-end errors
``dp'``; the peers re-linearise at ``dt = 0`` after every step, so no left
Jacobian of SE(3) is needed.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from kinematics import se3
from kinematics.robot import Robot, with_T0
from kinematics.se3 import Array

Index = NDArray[np.intp]


@dataclass
class Geometry:
    """The identified geometry of a robot as plain arrays.

    Attributes
    ----------
    T0 : list of arrays (n_i, 4, 4)
        Dyad frames ``T0_ij`` per leg (translations in mm).
    twists : list of arrays (n_i, 6)
        Joint twists ``(v, w)`` per leg (fixed).
    leg_end : array, shape (N, 3)
        Leg ends ``p'_i`` in the last dyad frame, mm.
    platform : array, shape (N, 3)
        Platform points ``p''_i``, mm.
    """

    T0: list[Array]
    twists: list[Array]
    leg_end: Array
    platform: Array

    @classmethod
    def of(cls, robot: Robot) -> Geometry:
        """The nominal geometry of ``robot`` (copies)."""
        return cls(
            T0=[np.array(leg.T0s, dtype=float) for leg in robot.legs],
            twists=[np.array(leg.twists, dtype=float) for leg in robot.legs],
            leg_end=np.array([leg.leg_end for leg in robot.legs], dtype=float),
            platform=np.array(robot.platform_points, dtype=float),
        )

    @property
    def sizes(self) -> list[int]:
        """Dyads per leg."""
        return [t.shape[0] for t in self.T0]

    @property
    def n_leg_params(self) -> int:
        """Parameters of the legs: 6 per dyad and 3 per leg end."""
        return sum(6 * n + 3 for n in self.sizes)

    def leg_columns(self) -> list[slice]:
        """Columns of leg i's ``(dt_i1, ..., dt_in, dp'_i)`` in the parameter vector."""
        out, start = [], 0
        for n in self.sizes:
            out.append(slice(start, start + 6 * n + 3))
            start += 6 * n + 3
        return out

    def update(self, dx: Array) -> None:
        """``T0 <- exp(hat(dt)) T0``, ``p' <- p' + dp'`` for the leg part of ``dx`` (in place)."""
        for i, cols in enumerate(self.leg_columns()):
            n = self.sizes[i]
            d = dx[cols]
            self.T0[i] = se3.exp(d[: 6 * n].reshape(n, 6)) @ self.T0[i]
            self.leg_end[i] = self.leg_end[i] + d[6 * n :]

    def scale_direction(self) -> Array:
        """The leg part of a uniform scale of every length: per dyad ``(t0, 0)``, ``p'``."""
        parts = []
        for i, T0 in enumerate(self.T0):
            dt = np.zeros((T0.shape[0], 6))
            dt[:, :3] = T0[:, :3, 3]
            parts += [dt.ravel(), self.leg_end[i]]
        return np.concatenate(parts)

    def scaled(self, lam: float) -> None:
        """Every length times ``lam`` (in place): dyad offsets, leg ends, platform points."""
        for T0 in self.T0:
            T0[:, :3, 3] *= lam
        self.leg_end *= lam
        self.platform *= lam

    def robot(self, template: Robot, distances: Array | None = None) -> Robot:
        """``template`` with this geometry; ``distances`` sets ``leg_end_distances``."""
        rob = with_T0(template, self.T0)
        legs = tuple(
            replace(leg, leg_end=np.array(self.leg_end[i])) for i, leg in enumerate(rob.legs)
        )
        return rob.replace(
            legs=legs,
            platform_points=np.array(self.platform),
            leg_end_distances=None if distances is None else np.array(distances),
        )


def leg_frames(T0: Array, twists: Array, q: Array) -> Array:
    """Frames ``F_j`` of one leg: (n, 4, 4), (n, 6), (P, n) -> (P, n, 4, 4) (eq. 4.7)."""
    F = T0 @ se3.exp(twists * q[..., None])
    for j in range(1, F.shape[1]):
        F[:, j] = F[:, j - 1] @ F[:, j]
    return F


def leg_ends(
    geom: Geometry, q: Array, params: bool = False, joints: bool = False
) -> tuple[Array, list[Array], list[Array]]:
    """Leg ends and their Jacobians, batched over the poses.

    Parameters
    ----------
    geom : Geometry
    q : array, shape (P, n_joints)
        Joint values, rad / mm (legs in order).
    params : bool
        Also return per leg ``d p_i / d (dt_i1, ..., dt_in, dp'_i)``, (P, 3, 6 n_i + 3):
        a left twist on ``T0_j`` moves the leg end by ``R v + (R w) x (p - o)`` with
        ``(R, o)`` the frame before the dyad.
    joints : bool
        Also return per leg ``d p_i / d q_i``, (P, 3, n_i): ``R v + (R w) x (p - o)``
        with ``(R, o)`` the dyad's own frame and ``(v, w)`` its joint twist.

    Returns
    -------
    p : array, shape (P, N, 3), mm
    Jx, Jq : lists of arrays (empty when not asked for)
    """
    P = q.shape[0]
    p = np.empty((P, len(geom.T0), 3))
    Jx: list[Array] = []
    Jq: list[Array] = []
    start = 0
    for i, (T0, S) in enumerate(zip(geom.T0, geom.twists, strict=True)):
        n = T0.shape[0]
        F = leg_frames(T0, S, q[:, start : start + n])
        start += n
        pi = F[:, -1, :3, :3] @ geom.leg_end[i] + F[:, -1, :3, 3]
        p[:, i] = pi
        R, o = F[..., :3, :3], F[..., :3, 3]  # (P, n, 3, 3), (P, n, 3)
        if params:
            Rb = np.concatenate([np.broadcast_to(np.eye(3), (P, 1, 3, 3)), R[:, :-1]], axis=1)
            ob = np.concatenate([np.zeros((P, 1, 3)), o[:, :-1]], axis=1)
            J = np.empty((P, 3, 6 * n + 3))
            lever = se3.hat3(pi[:, None, :] - ob)  # (P, n, 3, 3)
            blocks = np.concatenate([Rb, -lever @ Rb], axis=-1)  # (P, n, 3, 6)
            J[:, :, : 6 * n] = blocks.transpose(0, 2, 1, 3).reshape(P, 3, 6 * n)
            J[:, :, 6 * n :] = R[:, -1]
            Jx.append(J)
        if joints:
            v = (R @ S[:, :3, None])[..., 0]
            w = (R @ S[:, 3:, None])[..., 0]
            Jq.append(np.swapaxes(v + np.cross(w, pi[:, None, :] - o), 1, 2))
    return p, Jx, Jq


def pair_rows(
    geom: Geometry, p: Array, Jx: list[Array], ii: Index, jj: Index, n_params: int
) -> tuple[Array, Array]:
    """Distances ``|p_j - p_i|`` of the leg pairs and their rows in the leg parameters.

    Returns ``dist`` (P, K) mm and ``rows`` (P, K, n_params) (leg columns filled,
    the rest zero): ``u^T (J_j - J_i)`` with ``u`` the unit vector from ``p_i`` to ``p_j``.
    """
    d = p[:, jj] - p[:, ii]
    dist = np.linalg.norm(d, axis=-1)
    u = d / dist[..., None]
    P, K = dist.shape
    rows = np.zeros((P, K, n_params))
    cols = geom.leg_columns()
    for k in range(K):
        i, j = int(ii[k]), int(jj[k])
        rows[:, k, cols[j]] += np.einsum("pc,pcm->pm", u[:, k], Jx[j])
        rows[:, k, cols[i]] -= np.einsum("pc,pcm->pm", u[:, k], Jx[i])
    return dist, rows


def metric(geom: Geometry, n_params: int) -> Array:
    """Parameter metric: 1 for mm entries, L (median link length, mm) for rad entries."""
    lengths = [np.linalg.norm(T0[:, :3, 3], axis=1) for T0 in geom.T0]
    lengths.append(np.linalg.norm(geom.leg_end, axis=1))
    flat = np.concatenate(lengths)
    L = float(np.median(flat[flat > 1e-6])) if np.any(flat > 1e-6) else 1.0
    scale = np.ones(n_params)
    for i, cols in enumerate(geom.leg_columns()):
        for j in range(geom.sizes[i]):
            scale[cols.start + 6 * j + 3 : cols.start + 6 * j + 6] = L
    return scale


def left_jacobian(xi: Array, terms: int = 20) -> Array:
    """Left Jacobian of SE(3), ``exp(hat(xi + d)) ~ exp(hat(J d)) exp(hat(xi))``:
    (..., 6) -> (..., 6, 6), the series ``sum_k ad(xi)^k / (k + 1)!`` (Horner)."""
    A = np.zeros((*xi.shape[:-1], 6, 6))
    A[..., :3, :3] = A[..., 3:, 3:] = se3.hat3(xi[..., 3:])
    A[..., :3, 3:] = se3.hat3(xi[..., :3])
    M = np.broadcast_to(np.eye(6), A.shape).copy()
    for k in range(terms, 0, -1):
        M = np.eye(6) + (A @ M) / (k + 1)
    return M
