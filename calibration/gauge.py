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

from collections.abc import Iterator
from contextlib import AbstractContextManager, contextmanager, nullcontext
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.linalg
from numpy.typing import NDArray
from threadpoolctl import ThreadpoolController

from calibration.api import CalibrationError
from kinematics.robot import Robot
from kinematics.se3 import Array

#: Default relative rank threshold: singular values of the column-equilibrated,
#: gauge-restricted Jacobian below ``RANK_RTOL * s_max`` count as zero. On
#: the section 6.1 robot (model (i), 50-120 poses) the structural null
#: directions sit at ~2e-16 and the smallest genuine one at ~7e-4, so the
#: threshold has five orders of magnitude of room on either side. Without the
#: column equilibration the genuine spectrum reaches down to ~1e-8 (mm and
#: rad columns differ by the lever arms), which is why it is done.
RANK_RTOL = 1e-9

_CONTROLLER: list[ThreadpoolController] = []
_BLAS: list[Any] = []  # the controller's BLAS libraries (threadpoolctl LibController)


@contextmanager
def single_threaded_blas() -> Iterator[None]:
    """Limit BLAS/LAPACK to one thread inside the block (threadpoolctl).

    The identification problems are small (tens of columns, hundreds to a few
    thousand rows): on a shared 2-core machine OpenBLAS threads only spin and
    contend (a 360 x 67 QR took 30 ms with 2 threads, 0.3 ms with one). The
    limit is process-wide while the block runs.
    """
    ctx: AbstractContextManager[Any]
    try:
        if not _CONTROLLER:
            _CONTROLLER.append(ThreadpoolController())
            _BLAS.extend(_CONTROLLER[0].select(user_api="blas").lib_controllers)
        if _BLAS and all(lib.num_threads == 1 for lib in _BLAS):
            ctx = nullcontext()  # already one thread (a caller's limit, OMP_NUM_THREADS=1)
        else:
            ctx = _CONTROLLER[0].limit(limits=1, user_api="blas")
    except Exception:  # no controllable BLAS found: run as is
        ctx = nullcontext()
    with ctx:
        yield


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
        Numerical rank of the gauge-restricted Jacobian.
    singular_values : array, shape (n - k,)
        Singular values of the column-equilibrated, gauge-restricted Jacobian
        (each column scaled to unit norm), descending, normalised by the largest.
    condition : float
        ``s_max / s_min`` over the kept singular values (equilibrated).
    null_dim : int
        Number of directions treated as unobservable (left out of the step).
    observable : array, shape (n - k, rank) or None
        Basis (gauge coordinates z) of the observable subspace, the metric
        complement of the numerical null space: column i is the i-th
        right singular vector of the equilibrated matrix mapped to z and
        freed of null components, so ``J diag(scale) Z B`` has the same
        (good) conditioning as the equilibrated matrix.
    method : str
        "qr-svd" (accurate rank decision) or "gram" (cached subspace).
    """

    dx: Array
    rank: int
    singular_values: Array
    condition: float
    null_dim: int
    observable: Array | None = None
    method: str = "qr-svd"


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

    @property
    def n_free(self) -> int:
        """Dimension of the gauge-constrained parameter space."""
        return int(self.Z.shape[1])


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


def _col_norms(A: Array) -> Array:
    c = np.sqrt(np.einsum("ij,ij->j", A, A))
    c[c == 0] = 1.0
    return c


def solve_step(
    J: Array, r: Array, gauge: Gauge, rtol: float = RANK_RTOL, damping: float = 0.0
) -> StepResult:
    """Gauge-fixed minimum-norm least-squares step (eqs. 5.32 / 5.47 with SVD).

    Solves ``min ||J dx - r||_2`` over ``dx = diag(scale) Z z``. The rank is
    decided on the column-equilibrated matrix ``A_e = J diag(scale) Z
    diag(1/c)`` (unit columns) from the SVD of the R factor of a QR
    decomposition of ``[A_e | r]``: singular values below ``rtol * s_max``
    are zero. Of all least-squares solutions the one with no component
    along the numerical null space in the metric (``||dx / scale||``
    minimal) is returned: the step does not move along unobservable
    directions.

    Parameters
    ----------
    J : array, shape (m, n)
        Identification Jacobian (rows: residuals, columns: parameters).
    r : array, shape (m,)
        Residual to explain (measured - predicted).
    gauge : Gauge
    rtol : float
        Relative rank threshold (see :data:`RANK_RTOL`).
    damping : float
        Levenberg-Marquardt parameter lambda, relative to the unit column
        norms of the equilibrated matrix: singular value s_i contributes with
        the filter factor ``s_i^2 / (s_i^2 + lambda s_max^2)`` (0: Gauss-Newton).

    Returns
    -------
    StepResult
    """
    J = np.asarray(J, dtype=float)
    r = np.asarray(r, dtype=float)
    A = (J * gauge.scale[None, :]) @ gauge.Z
    f = A.shape[1]
    c = _col_norms(A)
    Ae = A / c[None, :]
    R: Array = np.asarray(np.linalg.qr(np.column_stack([Ae, r]), mode="r"))
    k = min(R.shape[0], f)
    U, s, Vt = np.linalg.svd(R[:k, :f], full_matrices=True)
    qtr = R[:k, f]
    if s.shape[0] < f:  # fewer rows than unknowns: the rest is null
        s = np.concatenate([s, np.zeros(f - s.shape[0])])
    smax = float(s[0])
    rank = int(np.count_nonzero(s > rtol * smax)) if smax > 0 else 0
    sk = s[:rank]
    ze = Vt[:rank].T @ ((U[:, :rank].T @ qtr) * (sk / (sk**2 + damping * smax**2)))
    z = ze / c
    # null space in the metric coordinates z (z_e = c * z), orthonormalised;
    # the observable basis: the equilibrated right singular vectors mapped to z
    # and freed of null components (well conditioned for the cached route)
    B = Vt[:rank].T / c[:, None]
    if rank < f:
        Nz = np.linalg.qr(Vt[rank:].T / c[:, None])[0]
        z = z - Nz @ (Nz.T @ z)
        B = B - Nz @ (Nz.T @ B)
    dx = gauge.scale * (gauge.Z @ z)
    cond = float(smax / s[rank - 1]) if rank > 0 else float("inf")
    return StepResult(
        dx=dx,
        rank=rank,
        singular_values=s / smax if smax > 0 else s,
        condition=cond,
        null_dim=f - rank,
        observable=B,
        method="qr-svd",
    )


class SubspaceSolver:
    """Gauge-fixed steps for an iteration: one accurate rank decision, cheap steps after.

    The null space of self-calibration Jacobians is structural (it moves by
    O(step) between iterations), so the first call does the full
    :func:`solve_step` (QR + SVD) and keeps the observable basis ``B``;
    later calls solve the full-rank least-squares problem restricted to ``B``
    through the column-equilibrated Gram (normal-equation) matrix (a
    matrix product and a rank x rank factorisation: ~10x cheaper for tall
    systems). If that Gram matrix is no longer well conditioned (its
    ``sqrt(lambda_min / lambda_max) < gram_rtol``) the solver falls back to a
    new accurate decision. Steps stay inside the metric complement of the
    first null space, so they never move along the unobservable directions.

    Parameters
    ----------
    gauge : Gauge
    rtol : float
        Rank threshold of the accurate decision (:data:`RANK_RTOL`).
    gram_rtol : float
        Conditioning limit of the cached route (default 1e-6: well above the
        1e-8 relative accuracy of a Gram matrix).
    max_rows : int
        Taller Jacobians get their rank decision from ``max_rows`` evenly
        spaced rows (the null space is structural; 200 poses of 3 equations
        see it as well as 1000), the step itself from all rows.
    """

    def __init__(
        self,
        gauge: Gauge,
        rtol: float = RANK_RTOL,
        gram_rtol: float = 1e-6,
        max_rows: int = 600,
    ) -> None:
        self.gauge = gauge
        self.max_rows = max_rows
        self.decision_rows = 0
        self.rtol = rtol
        self.gram_rtol = gram_rtol
        self.M: Array | None = None
        self.first: StepResult | None = None
        self.rank = 0
        self.decisions = 0

    def reset(self) -> None:
        """Forget the cached subspace (next step decides the rank again)."""
        self.M = None

    def step(self, J: Array, r: Array, damping: float = 0.0) -> StepResult:
        """One step ``min ||J dx - r||`` (see the class docstring).

        ``damping`` is the Levenberg-Marquardt lambda (relative to the unit
        diagonal of the equilibrated Gram matrix, scaled by its largest eigenvalue).
        """
        fresh = self.M is None
        if self.M is None:
            m = J.shape[0]
            sub = m > self.max_rows
            # tall systems: decide the (structural) rank on evenly spaced rows
            rows = np.linspace(0, m - 1, self.max_rows).astype(int) if sub else slice(None)
            res = solve_step(J[rows], r[rows], self.gauge, self.rtol, damping)
            assert res.observable is not None
            self.M = self.gauge.scale[:, None] * (self.gauge.Z @ res.observable)
            self.rank = res.rank
            self.decisions += 1
            if self.first is None:
                self.first = res
                self.decision_rows = m if not sub else self.max_rows
            if not sub:
                return res
        A = np.asarray(J, dtype=float) @ self.M
        c = _col_norms(A)
        Ae = A  # equilibrated in place: A is a fresh product, not used after
        Ae /= c[None, :]
        G = Ae.T @ Ae
        lam = np.linalg.eigvalsh(G)
        if lam[0] <= (self.gram_rtol**2) * lam[-1]:
            if fresh:  # the row subset misjudged the rank: decide on all rows
                res = solve_step(J, r, self.gauge, self.rtol, damping)
                assert res.observable is not None
                self.M = self.gauge.scale[:, None] * (self.gauge.Z @ res.observable)
                self.rank = res.rank
                self.first = res
                self.decision_rows = J.shape[0]
                return res
            self.reset()
            return self.step(J, r, damping)
        if damping > 0:
            G = G + (damping * lam[-1]) * np.eye(G.shape[0])
        w = np.linalg.solve(G, Ae.T @ r) / c  # G is SPD and well conditioned here
        s = np.sqrt(np.clip(lam[::-1], 0.0, None))
        return StepResult(
            dx=self.M @ w,
            rank=self.rank,
            singular_values=s / s[0],
            condition=float(s[0] / s[-1]),
            null_dim=self.gauge.n_free - self.rank,
            observable=None,
            method="gram",
        )


# --------------------------------------------------------------------- outliers
def robust_sigma(e: Array) -> float:
    """Robust standard deviation of ``e`` (1.4826 * median absolute deviation)."""
    e = np.asarray(e, dtype=float)
    return float(MAD_TO_SIGMA * np.median(np.abs(e - np.median(e))))


def flag_outliers(residuals: Array, k: float = 5.0, floor: float = 0.0) -> NDArray[np.bool_]:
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
    out: NDArray[np.bool_] = bad.copy()
    out[~bad] = good > thr
    return out


# ------------------------------------------------------- invariants and guards
def invariant_lengths(robot: Robot, q: Array | None = None) -> tuple[list[str], Array]:
    """Gauge-invariant lengths of a robot, mm.

    Unchanged by a rigid motion of the base and by moving dyad frames along /
    about their joint axes (the unobservable directions), multiplied by s
    under a uniform scale s:

    * per leg i and revolute joint j, the distance of the leg end p_i(q) from
      joint axis j (in the same configuration), averaged over the poses ``q``;
      e.g. ~305 mm (elbow to sphere) and the shoulder-to-sphere reach on the
      thesis robot;
    * the leg-end distances ``robot.distances``.

    Point-to-axis distances are used because they are well conditioned; the
    distance between two nearly parallel axes is not.

    Parameters
    ----------
    robot : Robot
    q : array, shape (P, n_joints), optional
        Configurations to evaluate in (default: all joints 0).

    Returns
    -------
    names : list of str
    values : array, shape (K,)
    """
    qa = np.zeros((1, robot.n_joints)) if q is None else np.atleast_2d(np.asarray(q, float))
    names: list[str] = []
    vals: list[float] = []
    for i, leg in enumerate(robot.legs):
        frames = robot.leg_chain(i, qa[:, robot.leg_slice(i)])  # (P, n_i, 4, 4)
        end = np.einsum("pab,b->pa", frames[:, -1, :3, :3], leg.leg_end) + frames[:, -1, :3, 3]
        rev = [j for j, d in enumerate(leg.dyads) if d.revolute]
        if not rev:
            continue
        S = leg.twists[rev]  # all revolute axes of the leg at once: (k, 6)
        w, v = S[:, 3:], S[:, :3]
        wn = w / np.linalg.norm(w, axis=1)[:, None]
        q_local = np.cross(w, v) / np.sum(w * w, axis=1)[:, None]  # a point on each axis
        F = frames[:, rev]
        R, o = F[..., :3, :3], F[..., :3, 3]  # (P, k, 3, 3), (P, k, 3)
        point = (R @ q_local[..., None])[..., 0] + o
        direc = (R @ wn[..., None])[..., 0]
        rel = end[:, None, :] - point
        perp = rel - np.sum(rel * direc, axis=-1)[..., None] * direc
        names += [f"legs[{i}].leg_end-axis{j + 1}" for j in rev]
        vals += np.mean(np.linalg.norm(perp, axis=-1), axis=0).tolist()
    for k, a in enumerate(robot.distances):
        names.append(f"leg_end_distances[{k}]")
        vals.append(float(a))
    return names, np.asarray(vals)


def scale_drift(
    reference: Robot, robot: Robot, q: Array | None = None, min_length: float = 1.0
) -> float:
    """Global scale of ``robot`` relative to ``reference`` minus 1.

    The median ratio of the :func:`invariant_lengths` longer than
    ``min_length`` mm in the reference; 0 for an unscaled robot.
    """
    _, ref = invariant_lengths(reference, q)
    _, cur = invariant_lengths(robot, q)
    use = ref > min_length
    return float(np.median(cur[use] / ref[use]) - 1.0)


def check_geometry(
    reference: Robot,
    robot: Robot,
    q: Array | None = None,
    max_scale_drift: float = 0.05,
    min_length_ratio: float = 0.5,
    min_length: float = 1.0,
) -> dict[str, float]:
    """Refuse degenerate calibrated robots.

    Parameters
    ----------
    reference, robot : Robot
        The starting (nominal) model and the calibrated one.
    q : array, shape (P, n_joints), optional
        Configurations for :func:`invariant_lengths` (e.g. calibration poses).
    max_scale_drift : float
        Largest accepted |median length ratio - 1|.
    min_length_ratio : float
        A length may shrink to this fraction (or grow to its inverse) at most.
    min_length : float
        Lengths shorter than this (mm) in the reference are not checked.

    Raises
    ------
    CalibrationError
        ``field="robot"`` if an invariant length collapsed (or exploded), or
        the global scale drifted by more than ``max_scale_drift``.

    Returns
    -------
    dict with ``scale_drift`` and ``min_length_ratio`` (the smallest ratio seen).
    """
    names, ref = invariant_lengths(reference, q)
    _, cur = invariant_lengths(robot, q)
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
