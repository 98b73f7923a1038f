"""Rank handling, gauge fixing, degeneracy guards and outlier rejection.

Shared by every identification method (linear models (i)/(ii) of sections
5.4-5.5, the nonlinear model of section 5.3).

Why this module exists
----------------------
The identification Jacobians of self-calibration are rank deficient by
construction (about 25 of 66 directions on the section 6.1 robot):

* a rigid motion of the whole base (6 directions) moves every leg end
  alike and changes no leg-end distance and no joint reading;
* per revolute joint, a rotation about and a slide along its own axis can be
  moved from one dyad's ``T0`` into the next one (2 per joint);
* when every joint is revolute, a uniform scale of all lengths (``T0``
  translations, ``p'_i``, the leg-end distances ``a_i``) changes no joint
  angle. Worse, an objective measured in mm (model (i), eq. 5.30) *shrinks*
  with the robot: at a non-zero residual the scale direction looks
  observable and a plain Gauss-Newton step happily scales the robot down.

The tools here:

* :func:`solve_step` -- the linearised least-squares step
  ``min ||J dx - r||`` subject to linear gauge constraints ``C dx = 0``,
  minimum norm in a fixed parameter metric, via SVD (of the R factor of a QR
  decomposition, or of the Gram matrix for tall systems), with a documented
  rank threshold; returns rank, singular values and condition number.
* :func:`scale_constraint` -- the scale gauge: one row fixing a linear
  combination of lengths (e.g. the sum of the leg-end distances).
* :func:`invariant_lengths` / :func:`check_geometry` -- gauge-invariant
  lengths of a robot (axis-to-axis distances, leg end to last axis, distances
  between the legs' first axes, leg-end distances) and a guard that raises
  :class:`~calibration.api.CalibrationError` when a link collapses or the
  robot drifts in global scale.
* :func:`flag_outliers` -- the MAD rule on per-pose residuals.

Hand-written because no library offers a gauge-constrained, metric-weighted
minimum-norm least-squares step with rank diagnostics; the linear algebra
itself is LAPACK through NumPy/SciPy.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.linalg

from calibration.api import CalibrationError
from kinematics.robot import Robot
from kinematics.se3 import Array

#: Default relative rank threshold: singular values of the metric-scaled
#: Jacobian below ``RANK_RTOL * s_max`` count as zero. The structural null
#: directions of the section 6.1 robot sit at ~1e-15 relative, the smallest
#: genuine ones above ~1e-4, so any value in between separates them; 1e-9
#: leaves room on both sides (and is above the ~1e-8 relative floor of the
#: Gram-matrix route).
RANK_RTOL = 1e-7

#: MAD -> standard deviation factor for a normal distribution.
MAD_TO_SIGMA = 1.4826


@dataclass
class StepResult:
    """Outcome of one gauge-fixed least-squares step.

    Attributes
    ----------
    dx : array, shape (n,)
        The step in parameter units (mm, rad).
    rank : int
        Numerical rank of the metric-scaled, gauge-restricted Jacobian.
    singular_values : array, shape (n - k,)
        Its singular values, descending (in residual units per metric unit).
    condition : float
        ``s_max / s_min`` over the kept singular values.
    null_dim : int
        Number of directions treated as unobservable (left out of the step).
    """

    dx: Array
    rank: int
    singular_values: Array
    condition: float
    null_dim: int


@dataclass
class Gauge:
    """Fixed data of a gauge: the parameter metric and the constraint basis.

    Attributes
    ----------
    scale : array, shape (n,)
        Metric: parameter k is measured in units of ``scale[k]`` (1 for mm,
        a characteristic length L in mm for rad, so rad * L is comparable to
        mm). The minimum-norm step minimises ``sum((dx / scale)**2)``.
    Z : array, shape (n, n - k)
        Orthonormal basis (in the scaled coordinates) of ``{y : C diag(scale) y = 0}``.
    constraints : array, shape (k, n)
        The gauge rows ``C`` (``C dx = 0`` for every step).
    """

    scale: Array
    Z: Array
    constraints: Array = field(default_factory=lambda: np.zeros((0, 0)))

    @classmethod
    def make(cls, scale: Array, constraints: Array | None = None) -> Gauge:
        """Build from the metric ``scale`` (n,) and optional constraint rows (k, n)."""
        scale = np.asarray(scale, dtype=float)
        n = scale.shape[0]
        if constraints is None or len(constraints) == 0:
            return cls(scale=scale, Z=np.eye(n), constraints=np.zeros((0, n)))
        C = np.atleast_2d(np.asarray(constraints, dtype=float))
        Z = scipy.linalg.null_space(C * scale[None, :])
        return cls(scale=scale, Z=Z, constraints=C)


def scale_constraint(n: int, indices: Array, weights: Array | None = None) -> Array:
    """The scale gauge as one constraint row: ``sum_k w_k dx[indices[k]] = 0``.

    With leg-end distances ``a_i`` among the parameters, the linear models fix
    ``sum_i a_i`` (the perimeter of the leg-end polygon) at its starting
    value: joint angles cannot observe it, the user's platform drawing can.

    Returns
    -------
    C : array, shape (1, n)
    """
    C = np.zeros((1, n))
    idx = np.asarray(indices, dtype=int)
    C[0, idx] = 1.0 if weights is None else np.asarray(weights, dtype=float)
    return C


def solve_step(
    J: Array,
    r: Array,
    gauge: Gauge,
    rtol: float = RANK_RTOL,
    method: str = "auto",
) -> StepResult:
    """Gauge-fixed minimum-norm least-squares step (eqs. 5.32 / 5.47 with SVD).

    Solves ``min ||J dx - r||_2`` over ``dx = diag(scale) Z z``, taking the
    minimum-norm ``z`` and dropping singular values below ``rtol * s_max``.
    Because ``Z`` is orthonormal, ``dx`` is the minimum-norm solution in the
    metric ``||dx / scale||`` among all steps that satisfy the gauge
    constraints: it has no component along the unobservable directions.

    Parameters
    ----------
    J : array, shape (m, n)
        Identification Jacobian (rows: residuals, columns: parameters).
    r : array, shape (m,)
        Residual to explain (measured - predicted).
    gauge : Gauge
    rtol : float
        Relative rank threshold (see :data:`RANK_RTOL`).
    method : "auto", "qr" or "gram"
        "qr": SVD of the R factor of ``[J Z | r]`` (accurate, null singular
        values ~1e-15 relative); "gram": eigen-decomposition of the Gram
        matrix (2x faster for tall systems, null values ~1e-8 relative);
        "auto" uses "gram" when ``m > 16 n``.

    Returns
    -------
    StepResult
    """
    J = np.asarray(J, dtype=float)
    r = np.asarray(r, dtype=float)
    A = (J * gauge.scale[None, :]) @ gauge.Z
    m, n = A.shape
    if method == "auto":
        method = "gram" if m > 16 * n else "qr"
    if method == "gram":
        G = A.T @ A
        b = A.T @ r
        lam, V = np.linalg.eigh(G)
        lam = lam[::-1]
        V = V[:, ::-1]
        s = np.sqrt(np.clip(lam, 0.0, None))
        keep = s > rtol * s[0] if s[0] > 0 else np.zeros_like(s, dtype=bool)
        coef = np.zeros_like(s)
        coef[keep] = (V[:, keep].T @ b) / lam[keep]
        z = V @ coef
    elif method == "qr":
        R = scipy.linalg.qr(np.column_stack([A, r]), mode="r", check_finite=False)[0]
        k = min(R.shape[0], n)
        Rn = R[:k, :n]
        qtr = R[:k, n]
        U, s, Vt = np.linalg.svd(Rn, full_matrices=False)
        keep = s > rtol * s[0] if s[0] > 0 else np.zeros_like(s, dtype=bool)
        z = Vt[keep].T @ ((U[:, keep].T @ qtr) / s[keep])
        if s.shape[0] < n:  # fewer rows than unknowns: the rest are null
            s = np.concatenate([s, np.zeros(n - s.shape[0])])
    else:
        raise ValueError(f"method must be 'auto', 'qr' or 'gram', got {method!r}")
    rank = int(np.count_nonzero(s > rtol * s[0])) if s[0] > 0 else 0
    dx = gauge.scale * (gauge.Z @ z)
    cond = float(s[0] / s[rank - 1]) if rank > 0 else float("inf")
    return StepResult(dx=dx, rank=rank, singular_values=s, condition=cond, null_dim=n - rank)


# --------------------------------------------------------------------- outliers
def robust_sigma(e: Array) -> float:
    """Robust standard deviation of ``e`` (1.4826 * median absolute deviation)."""
    e = np.asarray(e, dtype=float)
    return float(MAD_TO_SIGMA * np.median(np.abs(e - np.median(e))))


def flag_outliers(residuals: Array, k: float = 5.0, floor: float = 0.0) -> Array:
    """Per-pose outlier test on nonnegative per-pose residuals (MAD rule).

    A pose is an outlier when ``e > median(e) + k * 1.4826 * MAD(e)`` *and*
    ``e > floor``. The floor keeps round-off (ideal data, residuals ~1e-12)
    from being "detected".

    Parameters
    ----------
    residuals : array, shape (P,)
        Per-pose residual norms (NaN = pose could not be evaluated: outlier).
    k : float
        Threshold in robust standard deviations.
    floor : float
        Absolute residual below which no pose is flagged (residual units).

    Returns
    -------
    mask : bool array, shape (P,), True for outliers
    """
    e = np.asarray(residuals, dtype=float)
    bad = ~np.isfinite(e)
    good = e[~bad]
    if good.size == 0:
        return bad
    med = float(np.median(good))
    thr = max(med + k * robust_sigma(good), floor)
    out = bad.copy()
    out[~bad] = good > thr
    return out


# ------------------------------------------------------- invariants and guards
def _line_distance(p1: Array, d1: Array, p2: Array, d2: Array) -> float:
    """Distance between the lines p1 + t d1 and p2 + t d2 (unit d)."""
    c = np.cross(d1, d2)
    nc = float(np.linalg.norm(c))
    w = p2 - p1
    if nc < 1e-9:  # parallel
        return float(np.linalg.norm(w - np.dot(w, d1) * d1))
    return float(abs(np.dot(w, c)) / nc)


def _point_line_distance(x: Array, p: Array, d: Array) -> float:
    w = x - p
    return float(np.linalg.norm(w - np.dot(w, d) * d))


def invariant_lengths(robot: Robot) -> tuple[list[str], Array]:
    """Gauge-invariant lengths of a robot, mm.

    Unchanged by a rigid motion of the base and by moving frames along /
    about joint axes, multiplied by s under a uniform scale s:

    * per leg, the distance between consecutive revolute joint axes;
    * per leg, the distance of the leg end from the last revolute axis;
    * for each pair of legs, the distance between their first joint axes
      (when revolute);
    * the leg-end distances ``robot.distances``.

    Returns
    -------
    names : list of str
    values : array, shape (K,)
    """
    names: list[str] = []
    vals: list[float] = []
    first_axes: list[tuple[int, Array, Array] | None] = []
    for i, leg in enumerate(robot.legs):
        frames = robot.leg_chain(i, np.zeros(len(leg.dyads)))
        axes: list[tuple[Array, Array] | None] = []
        for j, d in enumerate(leg.dyads):
            if not d.revolute:
                axes.append(None)
                continue
            w, v = d.twist[3:], d.twist[:3]
            wn = w / np.linalg.norm(w)
            q_local = np.cross(w, v) / float(np.dot(w, w))  # point on the axis
            R, o = frames[j, :3, :3], frames[j, :3, 3]
            axes.append((R @ q_local + o, R @ wn))
        for j in range(len(axes) - 1):
            a0, a1 = axes[j], axes[j + 1]
            if a0 is not None and a1 is not None:
                names.append(f"legs[{i}].axis{j + 1}-axis{j + 2}")
                vals.append(_line_distance(a0[0], a0[1], a1[0], a1[1]))
        last = axes[-1]
        if last is not None:
            end = frames[-1, :3, :3] @ leg.leg_end + frames[-1, :3, 3]
            names.append(f"legs[{i}].leg_end-axis{len(axes)}")
            vals.append(_point_line_distance(end, last[0], last[1]))
        first_axes.append(None if axes[0] is None else (i, axes[0][0], axes[0][1]))
    for a in range(len(first_axes)):
        for b in range(a + 1, len(first_axes)):
            fa, fb = first_axes[a], first_axes[b]
            if fa is not None and fb is not None:
                names.append(f"legs[{a}].axis1-legs[{b}].axis1")
                vals.append(_line_distance(fa[1], fa[2], fb[1], fb[2]))
    for k, a in enumerate(robot.distances):
        names.append(f"leg_end_distances[{k}]")
        vals.append(float(a))
    return names, np.asarray(vals)


def scale_drift(reference: Robot, robot: Robot, min_length: float = 1.0) -> float:
    """Global scale of ``robot`` relative to ``reference`` minus 1.

    The median ratio of the :func:`invariant_lengths` longer than
    ``min_length`` mm in the reference; 0 for an unscaled robot.
    """
    _, ref = invariant_lengths(reference)
    _, cur = invariant_lengths(robot)
    use = ref > min_length
    return float(np.median(cur[use] / ref[use]) - 1.0)


def check_geometry(
    reference: Robot,
    robot: Robot,
    max_scale_drift: float = 0.05,
    min_length_ratio: float = 0.5,
    min_length: float = 1.0,
) -> dict[str, float]:
    """Refuse degenerate calibrated robots.

    Raises
    ------
    CalibrationError
        ``field="robot"`` if an invariant length longer than ``min_length`` mm
        in ``reference`` fell below ``min_length_ratio`` of its reference value
        (a collapsing link) or grew beyond ``1 / min_length_ratio`` of it, or
        if the global scale (:func:`scale_drift`) moved by more than
        ``max_scale_drift``.

    Returns
    -------
    dict with ``scale_drift`` and ``min_length_ratio`` (the smallest ratio seen).
    """
    names, ref = invariant_lengths(reference)
    _, cur = invariant_lengths(robot)
    if not np.all(np.isfinite(cur)):
        raise CalibrationError("calibrated robot has non-finite geometry", field="robot")
    use = ref > min_length
    ratio = cur[use] / ref[use]
    used = [n for n, u in zip(names, use, strict=True) if u]
    k = int(np.argmin(ratio))
    if ratio[k] < min_length_ratio:
        raise CalibrationError(
            f"degenerate solution: {used[k]} collapsed from {ref[use][k]:.4g} mm "
            f"to {cur[use][k]:.4g} mm",
            field="robot",
        )
    kmax = int(np.argmax(ratio))
    if ratio[kmax] > 1.0 / min_length_ratio:
        raise CalibrationError(
            f"degenerate solution: {used[kmax]} grew from {ref[use][kmax]:.4g} mm "
            f"to {cur[use][kmax]:.4g} mm",
            field="robot",
        )
    drift = float(np.median(ratio) - 1.0)
    if abs(drift) > max_scale_drift:
        raise CalibrationError(
            f"degenerate solution: global scale drifted by {100 * drift:+.3g} % "
            f"(limit {100 * max_scale_drift:.3g} %); joint angles cannot observe scale",
            field="robot",
        )
    return {"scale_drift": drift, "min_length_ratio": float(ratio[k])}
