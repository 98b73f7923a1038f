"""Nonlinear self-calibration model based on leg-end distances (section 5.3).

The kinematic errors are a left-multiplied se(3) error ``dt_ij`` on every
dyad's initial pose, ``T0_c = exp(hat(dt_ij)) @ T0`` (expressed in the
previous frame, frame B for a leg's first dyad, eq. 5.10), and a position
error ``dp'_i`` of each leg end, ``p'_c = p' + dp'_i``: 6 per dyad plus 3 per
leg, 63 parameters for the three-legged R-R-R-S robot of section 6.1; and, by
default (``options.distances = "identify"``), a position error ``dp''_i`` of
every platform point, which sets the leg-end distances ``a_ij = |p''_i - p''_j|``
(72 parameters on that robot).

With all joints read (actuated: commanded values, passive: encoders), each
leg end ``p_i`` in B is an explicit function of the parameters (eq. 5.10). The
objective (eqs. 5.11-5.15) compares the leg-end distances ``|p_i - p_j|`` at
every pose with the platform's distances ``a_ij``: the residual per pose and
leg pair is ``r = |p_i - p_j| - a_ij`` (mm). It has the same zero set as eq.
5.11's ``| |p_i - p_j|^2 - a_ij^2 |`` and is smooth there.

Distances. A real platform is not exact: its points, hence the true leg-end
distances, differ from nominal and from each other. With ``distances =
"identify"`` (default) they are parameters (through the platform points, so that
with more than three legs the leg ends stay a rigid set); ``"nominal"`` takes the
nominal distances as exact (the model of the thesis's eq. 5.11, which can then not
fit a robot whose platform has errors).

Gauge. The distances are unchanged by

- a rigid motion of all leg ends (6 directions: the base is unobservable),
- for every dyad, a motion that commutes with its joint transform
  (revolute: rotation about and translation along the axis, 2 directions;
  prismatic: the three translations and a rotation about the axis, 4),
  moved from one dyad's ``T0`` into the next one's (or into ``p'``).

- with identified distances, a rigid motion of the platform points (6
  directions), and when no joint is prismatic the uniform scale of every length
  (1: joint angles do not see it). The scale is fixed by a length: the leg-end
  perimeter ``sum a_{i,i+1}`` keeps its nominal value (as the linear models fix
  it), or one distance has the value the user knows (``options.known_length``).
  The Gauss-Newton solve minimises the cost among the models of that length: its
  residuals are those of the model scaled to it, ``lam(x) r(x)`` with ``lam =
  length_n / length(x)``, exactly invariant under the scale (``r`` scales with the
  lengths), and the solution is scaled to the length (exactly) at the end. This is
  the constrained least-squares solution, the one a plain Gauss-Newton solve with
  the length held fixed reaches (``bench/peers/nonlinear.py``); minimising ``r``
  off the scale direction and scaling afterwards is not (the cost shrinks with the
  robot) and was 10 % worse on held-out poses with encoder noise
  (docs/nonlinear-gauge.md).

These directions are the null space of the (scaled) residual Jacobian at the
nominal model (39 of the 63 parameters are observable on the thesis robot with
the nominal distances, 41 of the 72 with identified ones). The solver works in
the complement: ``x = B z`` where the columns of ``B`` span the directions
orthogonal to the null space in the metric ``|M x|`` (1 for mm, the median link
length ``L`` for rad: 1 rad counts as ``L`` mm; :func:`metric`). The identified
error is therefore, to first order, the gauge-equivalent one closest to the
nominal model in that metric. The expected rank follows from the joint types;
data that reach a lower numerical rank (decided on unit columns) are refused.

The problem is solved by Gauss-Newton (plain loss; :func:`_gauss_newton`) or
:func:`scipy.optimize.least_squares` (``trf``, robust losses) with an analytic
Jacobian: the derivative of a leg end
with respect to a left-multiplied twist error, times the left Jacobian of
SE(3) because the parameters enter through ``exp(hat(dt))``. The left
Jacobian is summed as the series ``sum ad^k / (k+1)!`` (30 terms, exact to
machine precision for angles up to pi) rather than the closed form whose
coefficients cancel badly at the small angles calibration produces; none of
numpy/scipy/pytransform3d offers it batched.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import scipy.linalg
from scipy.linalg import null_space

from calibration import api, checks
from calibration.api import CalibrationError, CalibrationResult, ProgressCallback, ProgressEvent
from calibration.error_model import ParameterLayout, apply, identified_errors
from calibration.gauge import check_geometry, flag_outliers
from calibration.linear import length_scale, metric_scale
from calibration.session import Session
from kinematics import se3
from kinematics.fk import rigid_fit
from kinematics.robot import Robot
from kinematics.se3 import Array

IntArray = np.ndarray[Any, np.dtype[np.intp]]

METHOD = "nonlinear"
METRIC = "mean_leg_end_distance_error_mm"

_DEFAULTS: dict[str, Any] = {
    "loss": "linear",  # scipy's loss: linear, soft_l1, huber, cauchy, arctan
    "f_scale": 1.0,  # mm, residual scale of the robust loss
    "max_iterations": 50,
    "ftol": 1e-12,
    "xtol": 1e-12,
    "gtol": 1e-12,
    "rank_tol": 1e-9,  # relative singular value below which a direction is unobservable
    "outlier_k": 5.0,  # flag poses with residual > median + k * 1.4826 * MAD; 0 disables
    "outlier_min_mm": 1e-6,  # ... and above this absolute floor
    "remove_outliers": True,  # re-solve without the flagged poses
    "max_rotation_rad": 0.5,  # identified |w| of any dyad above this: refused as diverged
    "max_translation_mm": 100.0,  # identified |v| or |dp'| above this: refused as diverged
    "min_link_ratio": 0.05,  # a link shorter than this fraction of its nominal length: refused
    "validation": None,  # optional list of Session for held-out metrics
    "distances": "identify",  # identify the leg-end distances, or take the nominal ones
    "known_length": None,  # {"legs": [i, j] (1-based), "mm": a}: fixes the scale instead
}

_DISTANCES = ("identify", "nominal")

_LOSSES = ("linear", "soft_l1", "huber", "cauchy", "arctan")


# --------------------------------------------------------------------------- SE(3)
def ad(xi: Array) -> Array:
    """Small adjoint of twists ``(v, w)``: (..., 6) -> (..., 6, 6), ``[[w^, v^], [0, w^]]``."""
    xi = np.asarray(xi, dtype=float)
    A = np.zeros((*xi.shape[:-1], 6, 6))
    W = se3.hat3(xi[..., 3:])
    A[..., :3, :3] = W
    A[..., 3:, 3:] = W
    A[..., :3, 3:] = se3.hat3(xi[..., :3])
    return A


def left_jacobian(xi: Array, terms: int | None = None) -> Array:
    """Left Jacobian of SE(3): ``exp(hat(xi + d)) ~ exp(hat(J d)) exp(hat(xi))``.

    Parameters
    ----------
    xi : array, shape (..., 6)
        Twists ``(v, w)``; mm and rad. Exact to machine precision for |w| <= pi.
    terms : int, optional
        Number of series terms (``J = sum_k ad(xi)^k / (k+1)!``); default 14 when
        every |w| <= 0.25 rad (remainder below 1e-21 relative), else 30.

    Returns
    -------
    J : array, shape (..., 6, 6)
    """
    A = ad(xi)
    if terms is None:
        theta = np.linalg.norm(np.asarray(xi, dtype=float)[..., 3:], axis=-1)
        terms = 14 if theta.size == 0 or float(theta.max()) <= 0.25 else 30
    eye = np.eye(6)
    M = np.broadcast_to(eye, A.shape).copy()
    for k in range(terms, 0, -1):  # Horner: I + A/2 (I + A/3 (I + ...))
        M = eye + (A @ M) / (k + 1)
    return M


# ------------------------------------------------------------------- parameters
_LAYOUTS: dict[tuple[tuple[int, ...], bool], ParameterLayout] = {}


def layout_for(robot: Robot, free_distances: bool = True) -> ParameterLayout:
    """The layout of eq. 5.10 (dyad errors, leg-end errors: 63 on the thesis robot),
    with ``free_distances`` also the platform-point errors (3 per leg: 72).

    Layouts are immutable and depend on the leg sizes only: built once per shape.
    """
    key = (tuple(robot.leg_sizes), bool(free_distances))
    lay = _LAYOUTS.get(key)
    if lay is None:
        lay = _LAYOUTS[key] = ParameterLayout.for_robot(robot, platform_points=free_distances)
    return lay


def leg_pairs(robot: Robot, free_distances: bool = False) -> tuple[IntArray, IntArray, Array]:
    """Leg pairs ``(i, j)`` of the objective and their starting distances ``a_ij`` (mm).

    Consecutive pairs (1-2, 2-3, ..., N-1) come first; with more than three legs
    the remaining pairs follow, so that the leg ends of every pose are held to a
    rigid platform. The consecutive pairs take :attr:`Robot.distances` (the
    identified distances of a linear model (i) result, if any) unless
    ``free_distances``; the other pairs, and all with ``free_distances``, the
    platform-point distances.
    """
    N = robot.n_legs
    ii, jj, aa = [], [], []
    P = robot.platform_points
    dist = robot.platform_distances if free_distances else robot.distances
    for k in range(N):
        ii.append(k)
        jj.append((k + 1) % N)
        aa.append(float(dist[k]))
    for i in range(N):
        for j in range(i + 2, N):
            if i == 0 and j == N - 1:
                continue  # already the consecutive pair N-1
            ii.append(i)
            jj.append(j)
            aa.append(float(np.linalg.norm(P[i] - P[j])))
    return np.array(ii, dtype=np.intp), np.array(jj, dtype=np.intp), np.array(aa, dtype=float)


# ------------------------------------------------------------------ the model
def leg_ends(
    robot: Robot, x: Array, q: Array, jacobian: bool = False
) -> tuple[Array, list[Array] | None]:
    """Leg ends of the robot with errors ``x`` (eq. 5.10) and their Jacobians.

    Parameters
    ----------
    robot : Robot
        Nominal robot (the errors are applied on top).
    x : array, shape (n_params,)
        Errors in :func:`layout_for` order (``calibration.error_model``), mm and rad.
    q : array, shape (P, n_joints)
        All joint readings, rad / mm.
    jacobian : bool
        Also return, per leg, ``d p_i / d (dt_i1, ..., dt_in, dp'_i)``, shape
        (P, 3, 6 n_i + 3).

    Returns
    -------
    p : array, shape (P, N, 3)
        Leg ends in B, mm.
    J : list of arrays or None
    """
    return _Evaluator(robot, q, _layout_of(robot, x)).leg_ends(x, jacobian)


_EXP_CACHE: dict[tuple[bytes, ...], list[Array]] = {}


def _joint_exponentials(robot: Robot, q: Array) -> list[Array]:
    """``exp(hat(s_ij) q_ij)`` per leg, (P, n_i, 4, 4) each (read-only arrays).

    A method evaluates the same readings with the nominal and the calibrated robot
    (same twists): the last few results are kept, keyed by the readings' and the
    twists' bytes, for sessions of up to 1,000 poses (about 1 MB per entry at most).
    """
    if q.shape[0] > 1000:
        return [
            se3.exp(leg.twists * q[:, robot.leg_slice(i)][..., None])
            for i, leg in enumerate(robot.legs)
        ]
    key = (q.tobytes(), str(q.shape).encode(), *(leg.twists.tobytes() for leg in robot.legs))
    E = _EXP_CACHE.get(key)
    if E is None:
        E = [
            se3.exp(leg.twists * q[:, robot.leg_slice(i)][..., None])
            for i, leg in enumerate(robot.legs)
        ]
        for e in E:
            e.flags.writeable = False
        if len(_EXP_CACHE) >= 4:
            del _EXP_CACHE[next(iter(_EXP_CACHE))]
        _EXP_CACHE[key] = E
    return E


class _Evaluator:
    """The distance model at fixed joint readings ``q``: what does not change with ``x``.

    The joint exponentials ``exp(hat(s_ij) q_ij)`` depend on the readings and the
    (fixed) twists only, so a solve computes them once; every evaluation then
    costs the chain products, the leg ends and (with the Jacobian) the rows.
    """

    def __init__(
        self,
        robot: Robot,
        q: Array,
        lay: ParameterLayout,
        gauge: tuple[IntArray, float] | None = None,
    ) -> None:
        self.robot = robot
        self.q = np.asarray(q, dtype=float)
        self.lay = lay
        self.free = lay.platform_points
        self.pairs = leg_pairs(robot, self.free)
        # (pairs whose distances sum to the gauge length, its value in mm): the residuals
        # are then those of the model scaled to that length (see scale_invariant)
        self.gauge = gauge if self.free else None
        self.E = _joint_exponentials(robot, self.q)  # (P, n_i, 4, 4) per leg
        self.dyads = [lay.dyad_slice(i, 0).start for i in range(robot.n_legs)]
        self.ends = [lay.leg_end_slice(i) for i in range(robot.n_legs)]
        # every leg with n dyads: all legs in one batched evaluation (same numbers)
        self.uniform = len(set(robot.leg_sizes)) == 1
        if self.uniform:
            self.T0n = np.stack([leg.T0s for leg in robot.legs])  # (N, n, 4, 4)
            self.Eu = np.stack(self.E, axis=1)  # (P, N, n, 4, 4)
            self.pend = np.stack([leg.leg_end for leg in robot.legs])  # (N, 3)

    def _uniform_leg_ends(self, x: Array, jacobian: bool) -> tuple[Array, list[Array] | None]:
        """:meth:`leg_ends` with every leg evaluated in the same batched products."""
        N, n = self.T0n.shape[:2]
        P = self.q.shape[0]
        dts = x[: 6 * N * n].reshape(N, n, 6)  # the dyad group, leg by leg
        local = (se3.exp(dts) @ self.T0n)[None] @ self.Eu  # (P, N, n, 4, 4)
        F = np.empty((P, N, n + 1, 4, 4))  # F_0 = I, F_j = F_{j-1} local_j
        F[:, :, 0] = np.eye(4)
        F[:, :, 1] = local[:, :, 0]
        for j in range(1, n):
            F[:, :, j + 1] = F[:, :, j] @ local[:, :, j]
        pend = self.pend + x[self.ends[0].start : self.ends[0].start + 3 * N].reshape(N, 3)
        ends = np.einsum("...ij,...j->...i", F[:, :, n, :3, :3], pend) + F[:, :, n, :3, 3]
        if not jacobian:
            return ends, None
        terms = {14 if float(np.linalg.norm(d[:, 3:], axis=-1).max()) <= 0.25 else 30 for d in dts}
        if len(terms) == 1:
            Jl = left_jacobian(dts, terms.pop())  # (N, n, 6, 6)
        else:
            Jl = np.stack([left_jacobian(d) for d in dts])
        R = F[:, :, :n, :3, :3]  # frame before each dyad
        y = ends[:, :, None, :] - F[:, :, :n, :3, 3]
        G = np.concatenate([R, -se3.hat3(y) @ R], axis=-1) @ Jl  # (P, N, n, 3, 6)
        J = np.empty((P, N, 3, 6 * n + 3))
        J[..., : 6 * n] = G.transpose(0, 1, 3, 2, 4).reshape(P, N, 3, 6 * n)
        J[..., 6 * n :] = F[:, :, n, :3, :3]
        return ends, [J[:, i] for i in range(N)]

    def leg_ends(self, x: Array, jacobian: bool = False) -> tuple[Array, list[Array] | None]:
        """:func:`leg_ends` at errors ``x``."""
        if self.uniform:
            return self._uniform_leg_ends(x, jacobian)
        robot = self.robot
        P = self.q.shape[0]
        ends = np.empty((P, robot.n_legs, 3))
        jacs: list[Array] = []
        for i, leg in enumerate(robot.legs):
            n = len(leg.dyads)
            s0 = self.dyads[i]
            dts = x[s0 : s0 + 6 * n].reshape(n, 6)  # (n, 6)
            T0c = se3.exp(dts) @ leg.T0s  # (n, 4, 4)
            local = T0c @ self.E[i]  # (P, n, 4, 4)
            frames = [np.broadcast_to(np.eye(4), (P, 4, 4))]  # F_0 = I, F_j = F_{j-1} local_j
            for j in range(n):
                frames.append(frames[-1] @ local[:, j])
            pend = leg.leg_end + x[self.ends[i]]
            p = se3.transform_points(frames[-1], pend)
            ends[:, i] = p
            if jacobian:
                Jl = left_jacobian(dts)  # (n, 6, 6)
                Ji = np.empty((P, 3, 6 * n + 3))
                for j in range(n):
                    # d p / d(left twist on T0_j) = [R_{j-1}, -hat(p - t_{j-1}) R_{j-1}]
                    R = frames[j][:, :3, :3]
                    y = p - frames[j][:, :3, 3]
                    G = np.concatenate([R, -se3.hat3(y) @ R], axis=-1)  # (P, 3, 6)
                    Ji[:, :, 6 * j : 6 * j + 6] = G @ Jl[j]
                Ji[:, :, 6 * n :] = frames[-1][:, :3, :3]
                jacs.append(Ji)
        return ends, (jacs if jacobian else None)

    def __call__(self, x: Array, jacobian: bool = False) -> tuple[Array, Array | None]:
        """:func:`distance_residuals` at errors ``x``."""
        robot, lay, free = self.robot, self.lay, self.free
        ii, jj, aa = self.pairs
        p, jl = self.leg_ends(x, jacobian)
        d = p[:, ii] - p[:, jj]  # (P, K, 3)
        dist = np.linalg.norm(d, axis=-1)
        if free:
            Pp = robot.platform_points + x[lay.groups["platform_points"]].reshape(-1, 3)
            dP = Pp[ii] - Pp[jj]  # (K, 3)
            aa = np.linalg.norm(dP, axis=-1)
        r = dist - aa
        if not jacobian:
            if self.gauge is not None:
                r = r * (self.gauge[1] / float(np.sum(aa[self.gauge[0]])))
            return r, None
        assert jl is not None
        P, K = r.shape
        u = d / np.where(dist > 0, dist, 1.0)[..., None]
        J = np.zeros((P, K, lay.n_params))
        for k in range(K):
            for leg, sign in ((int(ii[k]), 1.0), (int(jj[k]), -1.0)):
                n = robot.leg_sizes[leg]
                g = sign * np.einsum("pc,pcm->pm", u[:, k], jl[leg])  # (P, 6 n + 3)
                s0 = self.dyads[leg]
                J[:, k, s0 : s0 + 6 * n] += g[:, : 6 * n]
                J[:, k, self.ends[leg]] += g[:, 6 * n :]
        if free:  # d a_ij / d dp''_i = u_ij (unit vector p''_i - p''_j), - u_ij for j
            uP = dP / np.where(aa > 0, aa, 1.0)[:, None]
            s0 = lay.groups["platform_points"].start
            for k in range(K):
                i, j = int(ii[k]), int(jj[k])
                J[:, k, s0 + 3 * i : s0 + 3 * i + 3] -= uP[k]
                J[:, k, s0 + 3 * j : s0 + 3 * j + 3] += uP[k]
        Jf = J.reshape(P * K, lay.n_params)
        if self.gauge is None:
            return r, Jf
        # F = lam r, lam = length_n / length(x): dF = lam (J - r g^T / length) dx,
        # g = d length / dx = sum over the gauge pairs of -(d a_ij / dx) (rows of J)
        ks, target = self.gauge
        length = float(np.sum(aa[ks]))
        g = -J[0, ks].sum(axis=0)
        g[: lay.groups["platform_points"].start] = 0.0
        lam = target / length
        return lam * r, lam * (Jf - np.outer(r.ravel(), g / length))


def distance_residuals(
    robot: Robot, x: Array, q: Array, jacobian: bool = False
) -> tuple[Array, Array | None]:
    """Leg-end distance residuals ``|p_i - p_j| - a_ij`` (eqs. 5.11-5.13) and Jacobian.

    Parameters
    ----------
    robot : Robot
        Nominal robot.
    x : array, shape (n_params,)
        Errors in the order of :func:`layout_for`; its length says whether the
        platform points are parameters (``a_ij = |p''_i + dp''_i - p''_j - dp''_j|``)
        or the distances are those of :func:`leg_pairs`.
    q : array, shape (P, n_joints)

    Returns
    -------
    r : array, shape (P, n_pairs), mm
    J : array, shape (P * n_pairs, n_params) or None (rows pose-major)
    """
    x = np.asarray(x, dtype=float)
    lay = layout_for(robot, True)
    if x.shape != (lay.n_params,):
        lay = layout_for(robot, False)
        if x.shape != (lay.n_params,):
            raise ValueError(
                f"x: shape {x.shape}, expected ({lay.n_params},) or "
                f"({layout_for(robot, True).n_params},) (with the platform points)"
            )
    return _Evaluator(robot, q, lay)(x, jacobian)


def mean_distance_error(robot: Robot, q: Array) -> float:
    """Mean absolute leg-end distance error over poses and pairs (eq. 5.34), mm."""
    x = np.zeros(layout_for(robot, False).n_params)
    r, _ = distance_residuals(robot, x, q)
    return float(np.mean(np.abs(r)))


def has_scale_gauge(robot: Robot) -> bool:
    """True when every joint is revolute about an axis through its frame's origin (twist
    ``(0, w)``): a uniform scale of every length then keeps every joint angle."""
    return all(
        d.revolute and float(np.abs(d.twist[:3]).max()) == 0.0
        for leg in robot.legs
        for d in leg.dyads
    )


def expected_gauge_dim(robot: Robot, free_distances: bool = True) -> int:
    """Number of unobservable directions: 6 (base) + 2 per revolute / 4 per prismatic
    dyad; with ``free_distances`` also 6 (platform rigid motion) + 1 (scale, when
    :func:`has_scale_gauge`)."""
    n = 6 + sum(2 if d.revolute else 4 for leg in robot.legs for d in leg.dyads)
    if free_distances:
        n += 6 + int(has_scale_gauge(robot))
    return n


def observable_count(robot: Robot, free_distances: bool = True) -> tuple[int, int]:
    """(observable parameters, distance equations per pose) of the model on ``robot``."""
    lay = layout_for(robot, free_distances)
    return lay.n_params - expected_gauge_dim(robot, free_distances), len(leg_pairs(robot)[0])


# ------------------------------------------------------------------ validation
def joint_values(robot: Robot, sessions: Sequence[Session], name: str = "sessions") -> Array:
    """All joint readings of ``sessions`` (P, n_joints), checked (errors name ``name``)."""
    return checks.joint_values(robot, sessions, name, detail=True)


def _options(options: dict[str, Any]) -> dict[str, Any]:
    opt = checks.merge_options(options, _DEFAULTS)
    if opt["loss"] not in _LOSSES:
        raise CalibrationError(
            f"{opt['loss']!r} is not one of {', '.join(_LOSSES)}", field="options.loss"
        )
    for key in (
        "f_scale",
        "ftol",
        "xtol",
        "gtol",
        "rank_tol",
        "max_rotation_rad",
        "max_translation_mm",
    ):
        checks.positive_number(opt, key)
    checks.positive_int(opt, "max_iterations")
    for key in ("outlier_k", "outlier_min_mm", "min_link_ratio"):
        checks.non_negative_number(opt, key)
    if opt["distances"] not in _DISTANCES:
        raise CalibrationError(
            f"{opt['distances']!r} is not one of {', '.join(_DISTANCES)}",
            field="options.distances",
        )
    return opt


def _known_length(robot: Robot, opt: dict[str, Any]) -> tuple[int, int, float] | None:
    """``options.known_length`` checked: (leg i, leg j, mm), 0-based; None if not given."""
    known = opt["known_length"]
    if known is None:
        return None
    field = "options.known_length"
    if not isinstance(known, dict) or set(known) != {"legs", "mm"}:
        raise CalibrationError('must be {"legs": [i, j], "mm": length}', field=field)
    legs, mm = known["legs"], known["mm"]
    N = robot.n_legs
    if (
        not isinstance(legs, list | tuple)
        or len(legs) != 2
        or not all(isinstance(k, int) and not isinstance(k, bool) and 1 <= k <= N for k in legs)
        or legs[0] == legs[1]
    ):
        raise CalibrationError(f"two different legs 1..{N}, got {legs!r}", field=f"{field}.legs")
    if isinstance(mm, bool) or not isinstance(mm, int | float) or not (0 < mm < float("inf")):
        raise CalibrationError(f"a length > 0 in mm, got {mm!r}", field=f"{field}.mm")
    if opt["distances"] != "identify" or not has_scale_gauge(robot):
        raise CalibrationError(
            "the scale is fixed by the nominal distances"
            if opt["distances"] != "identify"
            else "the prismatic joints (or joint axes off their frame origin) observe the scale",
            field=field,
        )
    return legs[0] - 1, legs[1] - 1, float(mm)


def _free(opt: dict[str, Any]) -> bool:
    return bool(opt["distances"] == "identify")


def _layout_of(robot: Robot, x: Array) -> ParameterLayout:
    """The layout of ``x``: with the platform points when its length says so."""
    lay = layout_for(robot, True)
    return lay if np.shape(x) == (lay.n_params,) else layout_for(robot, False)


def calibrated_robot(robot: Robot, x: Array) -> Robot:
    """``robot`` with the errors ``x`` applied; with identified distances the platform
    points carry them (``leg_end_distances`` cleared, so ``distances`` follows them)."""
    lay = _layout_of(robot, x)
    cal = apply(robot, x, lay)
    return cal.replace(leg_end_distances=None) if lay.platform_points else cal


def scaled_robot(robot: Robot, lam: float) -> Robot:
    """``robot`` with every length times ``lam``: dyad offsets, leg ends, platform points."""
    legs = []
    for leg in robot.legs:
        dyads = []
        for d in leg.dyads:
            T0 = d.T0.copy()
            T0[:3, 3] *= lam
            dyads.append(replace(d, T0=T0))
        legs.append(replace(leg, dyads=tuple(dyads), leg_end=leg.leg_end * lam))
    return robot.replace(legs=tuple(legs), platform_points=robot.platform_points * lam)


def scale_direction(robot: Robot, x: Array | None = None) -> Array:
    """The uniform-scale direction at errors ``x`` (default 0), unit vector (n_params,).

    The derivative of the errors of :func:`scaled_robot` at ``lambda = 1`` (central
    differences of the exact map; at ``x = 0`` it is per dyad ``dt = (t0, 0)``,
    ``dp' = p'``, ``dp'' = p''``), in :func:`layout_for` with the platform points.
    The distance residuals ``r`` change along it by ``r`` itself: it is a direction
    of the objective only where the data fit exactly (and there the fit shrinks
    the robot, since ``|lambda r|`` falls with ``lambda``): the solver fixes it by
    a length (:func:`gauge_length`, :func:`fix_scale`).
    """
    lay = layout_for(robot, True)
    cal = _calibrated_arrays(robot, lay.zeros() if x is None else x)
    h = 1e-6
    d = _scaled_errors(robot, cal, 1 + h) - _scaled_errors(robot, cal, 1 - h)
    return d / np.linalg.norm(d)


def _calibrated_arrays(robot: Robot, x: Array) -> tuple[Array, Array, Array]:
    """Dyad frames (all legs stacked), leg ends and platform points of
    :func:`calibrated_robot` (``x`` with the platform points): the arrays only."""
    lay = layout_for(robot, True)
    n = 6 * sum(robot.leg_sizes)
    T0 = se3.exp(x[:n].reshape(-1, 6)) @ np.concatenate([leg.T0s for leg in robot.legs])
    ends = np.stack([leg.leg_end for leg in robot.legs])
    ends = ends + x[lay.groups["leg_ends"]].reshape(-1, 3)
    plat = robot.platform_points + x[lay.groups["platform_points"]].reshape(-1, 3)
    return T0, ends, plat


def _scaled_errors(robot: Robot, cal: tuple[Array, Array, Array], lam: float) -> Array:
    """The errors (:func:`layout_for` with the platform points) of the calibrated
    geometry ``cal`` (:func:`_calibrated_arrays`) with every length times ``lam``, as
    ``identified_errors(scaled_robot(calibrated_robot(robot, x), lam), robot)`` packed."""
    T0, ends, plat = cal
    T = T0.copy()
    T[:, :3, 3] *= lam
    T0n = np.concatenate([leg.T0s for leg in robot.legs])
    ends_n = np.stack([leg.leg_end for leg in robot.legs])
    dt = se3.log(T @ se3.inv(T0n))  # eq. 5.59, all dyads at once
    return np.concatenate(
        [dt.ravel(), (ends * lam - ends_n).ravel(), (plat * lam - robot.platform_points).ravel()]
    )


def fix_scale(robot: Robot, x: Array, known: tuple[int, int, float] | None) -> Array:
    """Move ``x`` along the scale gauge: every length times ``lambda`` (exact).

    ``lambda`` makes the leg-end perimeter ``sum a_{i,i+1}`` equal to the nominal
    ``sum(robot.distances)``, or the distance of legs ``known[:2]`` equal to
    ``known[2]`` mm. Only for :func:`has_scale_gauge` robots, where the distance
    residuals scale by ``lambda`` and the joint angles do not change.
    """
    cal = _calibrated_arrays(robot, x)
    P = cal[2]
    if known is None:
        ring = np.linalg.norm(np.roll(P, -1, axis=0) - P, axis=1)
        lam = float(np.sum(robot.distances) / np.sum(ring))
    else:
        lam = known[2] / float(np.linalg.norm(P[known[0]] - P[known[1]]))
    return _scaled_errors(robot, cal, lam)


# -------------------------------------------------------------------- solver
@dataclass
class _Solution:
    x: Array
    residuals: Array  # (P, K)
    nfev: int
    njev: int
    status: int
    message: str
    cost: float
    singular_values: Array
    rank: int
    condition: float


def observable_basis(J: Array, expected_rank: int, rank_tol: float) -> tuple[Array, Array, int]:
    """Orthonormal basis of the observable parameter space (row space of J).

    Returns ``(B (n, r), singular values, numerical rank)``. ``r`` is the
    numerical rank when it reaches ``expected_rank`` (the count from the joint
    types, a lower bound on the gauge: the caller refuses data below it).
    """
    # The right singular vectors of J are those of its triangular factor R (n x n): a
    # reduced QR keeps the memory linear in the poses, where a full SVD of J would
    # build a (rows x rows) U that is never used.
    R = np.linalg.qr(J, mode="r") if J.shape[0] > J.shape[1] else J
    _, s, Vt = np.linalg.svd(R, full_matrices=True)
    rank = int(np.sum(s > rank_tol * s[0])) if s.size else 0
    return Vt[: max(rank, expected_rank)].T, s, rank


def _without_scale(robot: Robot, B: Array, rank: int, x: Array | None = None) -> tuple[Array, int]:
    """``B``'s first ``rank`` columns without the part of the scale direction they hold.

    No step along the scale (:func:`fix_scale` sets it): the data see the scale only
    through the nominal model's misfit (not at all where they fit it exactly).
    """
    c = B[:, :rank].T @ scale_direction(robot, x)
    if np.linalg.norm(c) <= 1e-12:
        return B, rank
    return B[:, :rank] @ null_space(c[None, :]), rank - 1


def gauge_fixed_jacobian(robot: Robot, q: Array, rank_tol: float = 1e-9) -> Array:
    """The distance Jacobian at the nominal model (P * pairs, n_params) with the scale
    fixed as the solver fixes it: what an identifiability analysis should look at."""
    lay = layout_for(robot, True)
    _, J = distance_residuals(robot, lay.zeros(), q, jacobian=True)
    assert J is not None
    if not has_scale_gauge(robot):
        return J
    B, _, rank = observable_basis(J, 0, rank_tol)
    B, _ = _without_scale(robot, B, rank)
    out: Array = (J @ B) @ B.T  # J restricted to the solver's subspace
    return out


def metric(robot: Robot, lay: ParameterLayout) -> Array:
    """The parameter metric ``M`` of the solve (n_params,): the norm of an error ``dx``
    is ``|M dx|``, 1 for the mm entries, ``L`` for the rad ones (the rotation part of
    every ``dt``: 1 rad counts as ``L`` mm), ``L`` the median link length (mm,
    :func:`calibration.linear.length_scale`).

    Among the gauge-equivalent solutions the solver returns the one with no
    component along the nominal null space in this metric (``|M dx|`` minimal to
    first order): counting 1 rad as 1 mm instead let the gauge trade a few mm of
    translation for a turn of a dyad by more than a radian (issue 14, random robot
    27: 1.24 rad, refused by ``max_rotation_rad``).
    """
    return metric_scale(lay, length_scale(robot))


def gauge_length(robot: Robot, opt: dict[str, Any]) -> tuple[IntArray, float] | None:
    """The length that fixes the scale gauge in the solve: (pairs of :func:`leg_pairs`
    whose distances sum to it, its value in mm), or None where there is no scale gauge.

    The leg-end perimeter ``sum a_{i,i+1}`` (the first ``N`` pairs) at its nominal
    value ``sum(robot.distances)``, or the distance of ``options.known_length``.
    """
    if not (_free(opt) and has_scale_gauge(robot)):
        return None
    known = _known_length(robot, opt)
    if known is None:
        return np.arange(robot.n_legs, dtype=np.intp), float(np.sum(robot.distances))
    ii, jj, _ = leg_pairs(robot, True)
    i, j, mm = known
    k = np.flatnonzero(((ii == i) & (jj == j)) | ((ii == j) & (jj == i)))
    return k[:1], mm


def _observable_start(
    ev: _Evaluator, x0: Array, opt: dict[str, Any], M: Array
) -> tuple[Array, Array, int, Array, Array]:
    """Basis of the observable directions at ``x0`` in the metric ``M``
    (:func:`_basis_at`), the singular values of ``J`` with unit columns and its
    numerical rank (plus the residuals and Jacobian at ``x0``).

    Raises :class:`CalibrationError` when the poses give fewer distance
    equations than observable parameters, the start is not finite, or the
    poses excite fewer directions than the model has.
    """
    robot, q = ev.robot, ev.q
    expected, per_pose = observable_count(robot, _free(opt))
    rows = q.shape[0] * per_pose
    if rows < expected:
        need = int(np.ceil(expected / per_pose))
        raise CalibrationError(
            f"{q.shape[0]} poses give {rows} distance equations for {expected} observable "
            f"parameters; at least {need} poses are needed (30 or more recommended)",
            field="sessions",
        )
    r0, J0 = ev(x0, jacobian=True)
    assert J0 is not None
    if not np.all(np.isfinite(r0)) or not np.all(np.isfinite(J0)):
        raise CalibrationError("the nominal model gives non-finite leg ends", field="robot")
    # the rank on unit columns (the metric spreads the spectrum over ~9 decades); the
    # singular values only (of the triangular factor: memory linear in the poses)
    Je = J0 / _col_norms(J0)
    Re = np.linalg.qr(Je, mode="r") if Je.shape[0] > Je.shape[1] else Je
    s: Array = np.asarray(np.linalg.svd(Re, compute_uv=False), dtype=float)
    rank = int(np.sum(s > opt["rank_tol"] * s[0])) if s.size else 0
    if rank < expected:
        raise CalibrationError(
            f"the poses excite only {rank} of the {expected} observable parameter "
            f"directions (smallest needed singular value {s[expected - 1]:.3g}, largest "
            f"{s[0]:.3g}); use more, and more varied, poses",
            field="sessions",
        )
    return _basis_at(J0, M, expected), s, rank, r0, J0


def _col_norms(A: Array) -> Array:
    """Euclidean norms of the columns of ``A`` (n,), 1 where a column is zero."""
    c = np.sqrt(np.einsum("ij,ij->j", A, A))
    c[c == 0] = 1.0
    return c


def _step(A: Array, r: Array, rcond: float) -> Array:
    """Least-squares ``A dz = -r`` on unit columns (``A = J B``: the metric's rad x L
    columns would otherwise put genuine directions below ``rcond``).

    ``A`` has full column rank (``B`` holds the observable directions only): solved by
    the triangular factor of ``[A_e | r]`` (a quarter of the time of an SVD-based
    ``lstsq``); if a pivot of that factor falls below ``rcond`` times the largest, by
    the minimum-norm ``lstsq`` with ``rcond``. Returns ``dz``.
    """
    c = _col_norms(A)
    Ae = A / c
    k = Ae.shape[1]
    R: Array = np.asarray(np.linalg.qr(np.column_stack([Ae, r]), mode="r"))
    d = np.abs(np.diag(R[:k, :k]))
    if Ae.shape[0] > k and d.size == k and float(d.min()) > rcond * float(d.max()):
        dz = scipy.linalg.solve_triangular(R[:k, :k], -R[:k, k])
        return np.asarray(dz / c)
    dz = np.linalg.lstsq(Ae, -r, rcond=rcond)[0]
    return np.asarray(dz / c)


@dataclass
class _Progress:
    """Reports the iterations of one solve (numbered on from ``start``)."""

    history: list[ProgressEvent]
    callback: ProgressCallback | None
    start: int = 0

    def __call__(self, it: int, r: Array) -> None:
        event = ProgressEvent(METHOD, self.start + it, METRIC, _mean(r))
        api.report(self.callback, self.history, event)


def _solve(
    robot: Robot,
    q: Array,
    x0: Array,
    opt: dict[str, Any],
    history: list[ProgressEvent],
    progress: ProgressCallback | None,
    start_iteration: int = 0,
) -> _Solution:
    """Identify from ``x0``: Gauss-Newton (plain loss) or scipy's ``trf`` (robust loss).

    Where the uniform scale is a gauge (identified distances, every joint revolute
    about an axis through its frame origin) both minimise the residuals of the model
    scaled to the gauge length (:func:`gauge_length`): ``F(x) = lam(x) r(x)``, ``lam =
    length_n / length(x)``. ``F`` is exactly invariant under the scale (``r`` scales
    with the lengths), so the scale is a null direction like the others, and its
    minima, scaled to the gauge length by :func:`fix_scale`, are the minima of the
    cost among the models of that length -- the constrained least-squares solution.
    Minimising ``r`` itself off the scale direction and scaling afterwards is not
    (the cost shrinks with the robot): on noisy data it was 10 % worse held out.
    """
    solver = _gauss_newton if opt["loss"] == "linear" else _trf
    lay = layout_for(robot, _free(opt))
    ev = _Evaluator(robot, q, lay, gauge_length(robot, opt))
    return solver(ev, x0, opt, _Progress(history, progress, start_iteration))


def _on_gauge(ev: _Evaluator, x: Array, opt: dict[str, Any]) -> Array:
    """``x`` scaled to the gauge length (:func:`fix_scale`; unchanged without a gauge)."""
    if ev.gauge is None:
        return x
    return fix_scale(ev.robot, x, _known_length(ev.robot, opt))


def _gauss_newton(ev: _Evaluator, x0: Array, opt: dict[str, Any], tell: _Progress) -> _Solution:
    """Gauss-Newton with minimum-norm steps on the observable directions at each iterate.

    Every step is ``dx = B dz`` with ``dz`` the least-squares solution of
    ``(J B) dz = -r``, ``B`` the observable directions at the current iterate in the
    metric of :func:`metric` (:func:`_basis_at`; the count of the start), halved until
    the cost falls. The gauge acts
    nonlinearly on the parameters (rotations of frames), so a basis fixed at the
    start bends away from the solutions when the errors are large: scipy's
    trust-region solver on it crawled (measured: 150 iterations to 4e-5 mm on a
    robot with prismatic legs and Table 6.1 errors), where these steps converge
    quadratically on ideal data (12-16 iterations to 1e-13 mm on the same robots).
    The residuals are those of :func:`_solve` (scale invariant where the scale is a
    gauge); the result is scaled to the gauge length at the end.

    Stops when the cost changes by less than ``ftol`` relatively, the step by
    less than ``xtol`` (relative to ``|x|``), no halving lowers the cost (the
    floor of the data), the residuals are at the round-off floor of the model
    (rms below 1e-14 times the leg-end perimeter: ideal data fitted exactly) and
    one more step was taken (the step that reaches that level leaves an error of
    about the square root of the cost's in the parameters, and a robot with a
    weakly observed direction, random robot 8 of issue 14, then predicted the tool
    to 3e-8 mm; the steps beyond only trade round-off), or after
    ``max_iterations`` (status 0).
    """
    robot = ev.robot
    exact = 0.5 * ev.pairs[0].size * ev.q.shape[0] * (1e-14 * float(np.sum(robot.distances))) ** 2
    M = metric(robot, ev.lay)
    B, s, rank, r, J = _observable_start(ev, x0, opt, M)
    k = B.shape[1]
    x = x0.copy()
    cost = 0.5 * float(np.sum(r**2))
    nfev, status, message = 1, 0, f"max_iterations ({opt['max_iterations']}) reached"
    moving = floor = False
    it = 0
    for it in range(int(opt["max_iterations"])):
        tell(it, r)
        Bx = _basis_at(J, M, k) if moving else B
        dz = _step(J @ Bx, r.ravel(), opt["rank_tol"])
        # at the floor only the full step is tried (halvings would only trade round-off)
        xn, cn, tries, rJ = _line_search(ev, x, Bx @ dz, cost, 1.0 if floor else 1.0 / 1024)
        nfev += tries
        done = xn is None or (
            float(np.linalg.norm(xn - x)) <= opt["xtol"] * (1.0 + float(np.linalg.norm(x)))
            or cost - cn <= opt["ftol"] * cost
        )
        if xn is not None:
            x, cost = xn, cn
            r, Jn = rJ
            assert Jn is not None
            J = Jn
        if cost <= exact:
            if floor or xn is None:
                status, message = 1, "the residuals are at the round-off floor (exact fit)"
                break
            floor = True  # one more step: the error in x is the square root of the cost's
            continue
        if done and not moving and cost > 0.0:
            moving = True  # phase 1 stalled: go on with the basis at the iterate
            continue
        if done:
            status, message = (
                (2, "no step lowers the cost (the floor of the data)")
                if xn is None
                else (1, "the step or the cost change is below xtol / ftol")
            )
            break
    else:
        it = int(opt["max_iterations"]) - 1
    if ev.gauge is not None:  # the steps did not move along the scale: set it now (exact)
        x = _on_gauge(ev, x, opt)
        r, _ = ev(x)
        cost = 0.5 * float(np.sum(r**2))
    tell(it + 1, r)
    # The condition of the observable part of the spectrum that is reported (``s``, on
    # unit columns): the steps' own J B has orthogonal columns (B holds right singular
    # vectors), so its equilibrated factor always has condition 1 and says nothing.
    cond = float(s[0] / s[rank - 1]) if rank > 0 and s[rank - 1] > 0 else float("inf")
    return _Solution(x, r, nfev, it + 1, status, message, cost, s, rank, cond)


def _basis_at(J: Array, M: Array, k: int) -> Array:
    """The observable directions at the iterate of ``J`` in the metric ``|M dx|``:
    ``diag(1/M)`` times the first ``k`` right singular vectors of ``J diag(1/M)``
    (orthogonal, in the metric, to the null space of ``J``)."""
    Jm = J / M
    R = np.linalg.qr(Jm, mode="r") if Jm.shape[0] > Jm.shape[1] else Jm
    return np.asarray(np.linalg.svd(R, full_matrices=True)[2][:k].T / M[:, None])


def _line_search(
    ev: _Evaluator, x: Array, dx: Array, cost: float, t_min: float = 1.0 / 1024
) -> tuple[Array | None, float, int, tuple[Array, Array | None]]:
    """``x + t dx`` for the first ``t = 1, 1/2, ... >= t_min`` that lowers ``cost``.

    Returns (x or None, its cost, residual evaluations, its residuals and Jacobian).
    The full step is evaluated with the Jacobian (it is taken almost always: the
    next iteration needs it); a shorter accepted one gets it in one more evaluation.
    """
    t = 1.0
    tries = 0
    while t >= t_min:
        xn = x + t * dx
        rn, Jn = ev(xn, jacobian=tries == 0)
        tries += 1
        cn = 0.5 * float(np.sum(rn**2))
        if np.isfinite(cn) and cn < cost:
            if Jn is None:
                rn, Jn = ev(xn, jacobian=True)
                tries += 1
            return xn, cn, tries, (rn, Jn)
        t /= 2
    return None, cost, tries, (np.zeros(0), None)


def _mean(r: Array) -> float:
    return float(np.mean(np.abs(r)))


def _trf(ev: _Evaluator, x0: Array, opt: dict[str, Any], tell: _Progress) -> _Solution:
    """scipy's ``trf`` on the observable directions at ``x0`` (robust losses).

    Where the scale is a gauge, on the residuals ``r`` themselves (not those of
    :func:`_solve`) and the directions without the scale one, the scale set
    afterwards: not the minimum among the models of the gauge length, but the robust
    fit stays in the basin of the data. On the scale-invariant residuals, from the
    nominal model or from this solution, three gross encoder glitches in 60 poses
    drew it to a degenerate robot that fits every pose exactly (a leg end collapsed
    onto a joint axis), so no outlier could be found.
    """
    M = metric(ev.robot, ev.lay)
    B, s, rank, _, _ = _observable_start(ev, x0, opt, M)
    if ev.gauge is not None:
        ev = _Evaluator(ev.robot, ev.q, ev.lay)
        _, Jr = ev(x0, jacobian=True)
        assert Jr is not None
        k = B.shape[1] + 1
        B, _ = _without_scale(ev.robot, _basis_at(Jr, M, k), k, x0)
        res = _least_squares(ev, x0, B, opt, tell)
        x = fix_scale(ev.robot, x0 + B @ res.x, _known_length(ev.robot, opt))
    else:
        res = _least_squares(ev, x0, B, opt, tell)
        x = x0 + B @ res.x
    r, _ = ev(x)
    sv = np.linalg.svd(res.jac, compute_uv=False) if np.all(np.isfinite(res.jac)) else s
    return _Solution(
        x=x,
        residuals=r,
        nfev=int(res.nfev),
        njev=int(res.njev or 0),
        status=int(res.status),
        message=str(res.message),
        cost=float(res.cost),
        singular_values=s,
        rank=rank,
        condition=float(sv[0] / sv[-1]) if sv[-1] > 0 else float("inf"),
    )


def _least_squares(
    ev: _Evaluator, x0: Array, B: Array, opt: dict[str, Any], tell: _Progress
) -> Any:
    """:func:`scipy.optimize.least_squares` (``trf``, the options' loss) of the residuals
    of ``ev`` at ``x0 + B z`` over ``z``; its result (``x`` is ``z``)."""
    cache: dict[str, Any] = {}

    def fun(z: Array) -> Array:
        r, J = ev(x0 + B @ z, jacobian=True)
        cache["z"] = z.copy()
        cache["r"] = r
        cache["J"] = J
        return r.ravel()

    def jac(z: Array) -> Array:
        if "z" not in cache or not np.array_equal(cache["z"], z):
            fun(z)
        # least_squares evaluates the Jacobian once per iteration: report there.
        tell(len(tell.history) - tell.start, cache["r"])
        return np.asarray(cache["J"] @ B)

    from scipy.optimize import least_squares  # lazy: scipy.optimize is slow to import

    return least_squares(  # stops on ftol / xtol / gtol or max_nfev: res.status says which
        fun,
        np.zeros(B.shape[1]),
        jac=jac,
        method="trf",
        loss=opt["loss"],
        f_scale=float(opt["f_scale"]),
        ftol=float(opt["ftol"]),
        xtol=float(opt["xtol"]),
        gtol=float(opt["gtol"]),
        max_nfev=int(opt["max_iterations"]) * 2,
        x_scale=1.0,
    )


def _check_solution(
    robot: Robot, sol: _Solution, opt: dict[str, Any], q: Array | None = None
) -> dict[str, float]:
    """Refuse solutions that diverged or collapse a link (raise CalibrationError).

    Checks the size of every identified error, the length of every dyad offset and
    leg end (``min_link_ratio``), then the gauge-invariant lengths and the global
    scale with :func:`calibration.gauge.check_geometry` (evaluated at poses ``q``).
    Returns the latter's ``scale_drift`` and ``min_length_ratio``.
    """
    x = sol.x
    lay = _layout_of(robot, x)
    if not np.all(np.isfinite(x)) or not np.all(np.isfinite(sol.residuals)):
        raise CalibrationError("the identification diverged (non-finite parameters)", "result")
    for i, leg in enumerate(robot.legs):
        for j in range(len(leg.dyads)):
            dt = x[lay.dyad_slice(i, j)]
            if np.linalg.norm(dt[3:]) > opt["max_rotation_rad"]:
                raise CalibrationError(
                    f"the identification diverged: dyad {j + 1} of leg {i + 1} would be "
                    f"rotated by {np.linalg.norm(dt[3:]):.3g} rad "
                    f"(limit options.max_rotation_rad = {opt['max_rotation_rad']})",
                    "result",
                )
            if np.linalg.norm(dt[:3]) > opt["max_translation_mm"]:
                raise CalibrationError(
                    f"the identification diverged: dyad {j + 1} of leg {i + 1} would be "
                    f"moved by {np.linalg.norm(dt[:3]):.3g} mm "
                    f"(limit options.max_translation_mm = {opt['max_translation_mm']})",
                    "result",
                )
        if np.linalg.norm(x[lay.leg_end_slice(i)]) > opt["max_translation_mm"]:
            raise CalibrationError(
                f"the identification diverged: the leg end of leg {i + 1} would move by "
                f"{np.linalg.norm(x[lay.leg_end_slice(i)]):.3g} mm "
                f"(limit options.max_translation_mm = {opt['max_translation_mm']})",
                "result",
            )
        if (
            lay.platform_points
            and np.linalg.norm(x[lay.platform_point_slice(i)]) > opt["max_translation_mm"]
        ):
            raise CalibrationError(
                f"the identification diverged: platform point {i + 1} would move by "
                f"{np.linalg.norm(x[lay.platform_point_slice(i)]):.3g} mm "
                f"(limit options.max_translation_mm = {opt['max_translation_mm']})",
                "result",
            )
    cal = calibrated_robot(robot, x)
    ratio = opt["min_link_ratio"]
    for k, (an, ac) in enumerate(zip(robot.distances, cal.distances, strict=True)):
        if an > 1.0 and ac < ratio * an:
            raise CalibrationError(
                f"the solution shrinks the leg-end distance {k + 1}-{(k + 1) % robot.n_legs + 1} "
                f"from {an:.4g} mm to {ac:.4g} mm; the data do not fit this robot",
                "result",
            )
    for i, (leg_n, leg_c) in enumerate(zip(robot.legs, cal.legs, strict=True)):
        # Link lengths: dyad-frame offsets (the first one includes the base offset) and p'.
        lengths_n = [np.linalg.norm(d.T0[:3, 3]) for d in leg_n.dyads]
        lengths_c = [np.linalg.norm(d.T0[:3, 3]) for d in leg_c.dyads]
        lengths_n.append(np.linalg.norm(leg_n.leg_end))
        lengths_c.append(np.linalg.norm(leg_c.leg_end))
        for j, (ln, lc) in enumerate(zip(lengths_n, lengths_c, strict=True)):
            if ln > 1.0 and lc < ratio * ln:
                what = "leg end p'" if j == len(leg_n.dyads) else f"link of dyad {j + 1}"
                raise CalibrationError(
                    f"the solution shrinks the {what} of leg {i + 1} from {ln:.4g} mm to "
                    f"{lc:.4g} mm; the data do not fit this robot",
                    "result",
                )
    return check_geometry(robot, cal, q=None if q is None else q[:20])


def _diagnostics(
    robot: Robot,
    sol: _Solution,
    opt: dict[str, Any],
    iterations: int,
    geometry: dict[str, float],
) -> dict[str, Any]:
    """``identify``'s diagnostics: rank and gauge, solver outcome, geometry checks."""
    free = _free(opt)
    lay = layout_for(robot, free)
    n_gauge = expected_gauge_dim(robot, free)
    if not free:
        scale = "scale fixed by the nominal leg-end distances"
    elif not has_scale_gauge(robot):
        scale = "leg-end distances identified; scale observed by the prismatic joints"
    elif opt["known_length"] is not None:
        legs = opt["known_length"]["legs"]
        scale = f"leg-end distances identified; scale fixed by the known length {legs[0]}-{legs[1]}"
    else:
        scale = "leg-end distances identified; scale fixed by the nominal perimeter sum(a)"
    if gauge_length(robot, opt) is not None:
        scale += (
            " (plain loss: the cost minimised among the models of that length)"
            if opt["loss"] == "linear"
            else " (robust loss: minimised off the scale direction, then scaled to it)"
        )
    return {
        "n_parameters": lay.n_params,
        "rank": sol.rank,
        "expected_rank": lay.n_params - n_gauge,
        "gauge_dimension": n_gauge,
        "gauge": (
            "update orthogonal to the null space of the nominal distance Jacobian "
            "in the metric mm, rad x L (base rigid motion; per dyad the motions "
            "commuting with its joint"
            + ("; platform rigid motion and scale); " if free else "); ")
            + scale
        ),
        "distances": opt["distances"],
        "singular_values": sol.singular_values.tolist(),
        "condition_number": sol.condition,
        "iterations": iterations,
        "function_evaluations": sol.nfev,
        "status": "converged" if sol.status > 0 else "max_iterations",
        "solver_message": sol.message,
        "loss": opt["loss"],
        "cost": sol.cost,
        "geometry": geometry,
    }


def identify(
    robot: Robot,
    q: Array,
    options: dict[str, Any] | None = None,
    progress: ProgressCallback | None = None,
    history: list[ProgressEvent] | None = None,
) -> tuple[Array, dict[str, Any], Array, list[int]]:
    """Identify the 63 (in general ``6 sum n_i + 3 N``) errors from joint readings.

    Parameters
    ----------
    robot : Robot
        Nominal robot; its leg-end distances fix the scale.
    q : array, shape (P, n_joints)
        Joint readings of all poses (actuated commanded, passive measured).
    options : dict
        See ``_DEFAULTS`` in this module.

    Returns
    -------
    x : array, shape (n_params,)
        Identified errors (:func:`layout_for`), gauge: orthogonal to the nominal null
        space in the metric of :func:`metric`, the scale fixed by :func:`gauge_length`.
    diagnostics : dict
    residuals : array, shape (P,)
        Per-pose RMS distance residual (mm) at the solution, all poses.
    outliers : list of int
    """
    opt = _options(dict(options or {}))
    hist: list[ProgressEvent] = [] if history is None else history
    _known_length(robot, opt)  # refused before any work
    x0 = np.zeros(layout_for(robot, _free(opt)).n_params)
    k_out, floor = float(opt["outlier_k"]), float(opt["outlier_min_mm"])

    def pose_rms(x: Array) -> Array:
        r, _ = distance_residuals(robot, x, q)
        return np.asarray(np.sqrt(np.mean(r**2, axis=1)))

    sol = _solve(robot, q, x0, opt, hist, progress)
    iterations = sol.njev
    per_pose = np.sqrt(np.mean(sol.residuals**2, axis=1))
    outliers = (
        np.flatnonzero(flag_outliers(per_pose, k_out, floor)) if k_out > 0 else np.zeros(0, int)
    )
    geometry: dict[str, float] | None = None
    try:
        geometry = _check_solution(robot, sol, opt, q)
        refused = False
    except CalibrationError:
        refused = True
    if opt["remove_outliers"] and k_out > 0 and (refused or outliers.size):
        if opt["loss"] == "linear":
            # A few gross errors can drag a plain least-squares fit far away (or refuse
            # it): find them with a robust fit first, then refit without them.
            rob = _solve(robot, q, x0, {**opt, "loss": "soft_l1"}, hist, progress, len(hist))
            iterations += rob.njev
            outliers = np.flatnonzero(flag_outliers(pose_rms(rob.x), k_out, floor))
        if outliers.size:
            keep = np.setdiff1d(np.arange(q.shape[0]), outliers)
            sol = _solve(robot, q[keep], x0, opt, hist, progress, start_iteration=len(hist))
            iterations += sol.njev
            per_pose = pose_rms(sol.x)
            geometry = None
    if geometry is None:
        geometry = _check_solution(robot, sol, opt, q)
    diag = _diagnostics(robot, sol, opt, iterations, geometry)
    return sol.x, diag, per_pose, [int(i) for i in outliers]


# ------------------------------------------------------------------- method
def proper_platform(cal: Robot, q: Array) -> Robot:
    """``cal`` with its platform points reflected if their mirror image is the shape of the
    leg ends (section 4.2.1: the platform pose is the rigid fit of the points onto them).

    Leg-end distances (eq. 5.11) fix a point set only up to a reflection, so the distance
    fit can end at the mirror image of a non-planar platform: every distance right, yet no
    proper rigid motion puts the points on the leg ends (random robots 8 and 14: 3.8 and
    4.5 mm off at every pose). The reflection through the points' best-fit plane keeps
    every distance, so the cost and the passive predictions are unchanged; only the
    platform pose and the tool frame, which rest on the points, become right.

    Parameters
    ----------
    cal : Robot
        The calibrated robot (platform points p''_i (N, 3), mm, frame A).
    q : array, shape (P, n_joints)
        Joint values of the poses used (all joints read).
    """
    pts = np.asarray(cal.platform_points, dtype=float)
    if pts.shape[0] < 4:  # a planar set is congruent to its mirror image
        return cal
    ends = np.asarray(cal.leg_end_positions(q), dtype=float)  # (P, N, 3), B
    c = pts.mean(axis=0)
    n = np.linalg.svd(pts - c)[2][-1]  # normal of the best-fit plane
    mirror = pts - 2.0 * ((pts - c) @ n)[:, None] * n
    if float(np.mean(rigid_fit(mirror, ends)[1])) < float(np.mean(rigid_fit(pts, ends)[1])):
        return cal.replace(platform_points=mirror)
    return cal


@api.register(METHOD)
@checks.single_threaded
def calibrate_nonlinear(
    robot: Robot,
    sessions: Sequence[Session],
    options: dict[str, Any],
    progress: ProgressCallback | None,
) -> CalibrationResult:
    """The ``nonlinear`` method (section 5.3): see the module docstring."""
    opt = _options(dict(options))
    q = joint_values(robot, sessions)
    val = checks.validation_sessions(opt.pop("validation"))
    q_val = None if val is None else joint_values(robot, val, name="options.validation")
    run = checks.Run(METHOD, robot)
    x, diag, per_pose, outliers = identify(robot, q, opt, progress, run.history)
    run.identified()
    cal = calibrated_robot(robot, x)
    if _free(opt):  # the platform points were identified: keep the leg ends' chirality
        cal = proper_platform(cal, np.delete(q, np.asarray(outliers, dtype=int), axis=0))

    def metric_pair(q_: Array) -> tuple[dict[str, Any], dict[str, Any]]:
        return {METRIC: mean_distance_error(robot, q_)}, {METRIC: mean_distance_error(cal, q_)}

    # same layout as the linear models: {"calibration": {"before": {...}, "after": {...}}, ...}
    metrics = checks.before_after(metric_pair(q), None if q_val is None else metric_pair(q_val))
    return run.result(
        cal, metrics, diag, per_pose, outliers, identified_errors(cal, robot).to_dict()
    )
