"""Measurement-pose planning for the integrated calibration.

Choose k poses out of M candidates inside the workspace so that the
identification is as well determined as possible:

- candidates: platform poses sampled in a box around the home pose (by
  default :data:`WIDE_RANGES`, twice the scenario box of
  :class:`calibration.simulation.PoseRanges`: an optimal design wants the
  extremes of position and orientation, which decorrelate the base offset
  T_{B0,B} from the tool offset T_{A,E}) and solved on the *nominal* robot
  (:func:`calibration.simulation.solve_legs`, joint limits); poses near a
  singularity are dropped (:func:`kinematics.singularity.flag_poses`: platform
  Jacobian condition and closure condition), and so are poses that one of
  ``margin_models`` robots with random errors of three times the table
  magnitudes cannot reach (the errors are not known yet);
- reference poses: where the accuracy matters (the working region, by
  default the scenario box), for the I criterion;
- information: per candidate the whitened Jacobian rows ``J_k`` of an
  end-effector pose of :func:`calibration.integrated.linearise` (passive
  encoders + the CMM tool pose), about the nominal robot, projected onto the
  identifiable subspace (orthonormal basis of the row space of all candidates
  in the step metric; the gauge directions carry no information and would
  make every determinant zero);
- criterion ``D``: maximise ``log det(sum_k J_k^T J_k)`` (D-optimality; for
  a fixed number of rows this is also the O1 index of Borm and Menq, the
  geometric mean of the singular values, which is reported); ``A``: minimise
  ``trace((sum J_k^T J_k)^-1)``; ``I``: minimise the mean predicted variance of
  the tool position over the reference poses (I- or V-optimality,
  ``trace(W M^-1)`` with ``W`` the mean of ``G^T G`` of the tool-position
  Jacobians of :func:`calibration.uncertainty.tool_jacobian`), the quantity
  the held-out accuracy measures: ``sqrt(trace(W M^-1))`` is the predicted RMS
  held-out tool-position error in mm;
- search: the continuous relaxation (weights on the candidates, multiplicative
  algorithm of Titterington / Yu 2010, ``w_i <- w_i d_i^rho``, convex, so its
  optimum is a *bound* no k-pose design can beat), then two starts -- the k
  largest weights and greedy forward selection (matrix determinant lemma /
  Sherman-Morrison-Woodbury for all candidates at once) -- each improved by
  Fedorov exchange passes until no swap improves; the better one is returned
  with the bound.

:func:`session_at` simulates the measurements of a plan on a (virtual) true
robot: the planned actuated commands are executed, the true passive joints
and platform pose follow from the true robot's closure.

Hand-written because the criterion lives on parcal's gauge-reduced model;
the relaxation, greedy and exchange algorithms are the textbook ones
(Fedorov 1972, Atkinson-Donev-Tobias 2007 ch. 12).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from calibration.api import CalibrationError
from calibration.gauge import single_threaded_blas
from calibration.identifiability import observability
from calibration.integrated import (
    Data,
    _metric_scale,
    _options,
    _sigmas,
    closure,
    layout_for,
    linearise,
)
from calibration.session import Session
from calibration.simulation import (
    NoiseModel,
    PoseRanges,
    default_home,
    make_true_robot,
    noisy_readings,
    random_true_errors,
    sample_poses,
    solve_legs,
)
from calibration.uncertainty import tool_jacobian
from kinematics.robot import Robot
from kinematics.se3 import Array, exp_so3
from kinematics.singularity import MAX_CONDITION, flag_poses

__all__ = [
    "WIDE_RANGES",
    "Candidates",
    "Plan",
    "candidates",
    "design_matrices",
    "information",
    "plan",
    "predicted_rms",
    "relaxation",
    "session_at",
]

Criterion = Literal["D", "A", "I"]

#: ``(stage, done, total)``: how far :func:`candidates` / :func:`plan` are (for a progress bar).
PlanProgress = Callable[[str, int, int], None]


#: Candidate box around home: twice the scenario box (position mm, rotation vector rad).
WIDE_RANGES = PoseRanges(position=(160.0, 160.0, 120.0), rotation=(0.5, 0.5, 0.8))

#: Poses drawn in the first batch of :func:`candidates` (large batches: numpy's per-call cost
#: is paid once; the later batches are sized by the acceptance of the first).
BATCH = 1024
#: Newton steps of a margin robot's closure check (a pose it does not close in as many is dropped).
MARGIN_ITERATIONS = 16
#: Equivalence-theorem gap at which :func:`plan` stops the relaxation: the bound is then
#: within about this fraction of the continuous optimum (half of it in RMS).
RELAXATION_TOL = 5e-3
#: Poses :func:`plan` draws around each chosen one to refine the choice.
REFINE_PROPOSALS = 12
#: Standard deviation of those draws, in box half-widths.
REFINE_STEP = 0.08
#: Newton steps of the leg solve of a proposal (14 and 20 give the same candidates on the
#: three robots of bench/planning.py; the poses that need more are out of reach).
LEG_ITERATIONS = 14
#: Poses :func:`candidates` draws after the first batch: this times what the acceptance so
#: far says is missing. The candidates are the first ``n`` valid poses of the seeded stream
#: whatever the batches, so this only trades poses solved beyond the n-th valid one (1.2:
#: ~17 % of the search's work on the thesis robot) against a third round (1.05: 8 % less
#: CPU over seeds 0-5, no third round; 0.95: as fast, third rounds in 2 of 6).
OVERSHOOT = 1.05


@dataclass(eq=False)
class _Search:
    """How :func:`candidates` found its poses, for :func:`plan`'s refinement."""

    seed: int
    home: tuple[Array, Array]
    ranges: PoseRanges
    max_condition: float
    others: list[Robot]
    u: Array  # (M, 6) normalised box coordinates of the candidates


@dataclass(eq=False)
class Candidates:
    """Candidate poses on the nominal robot.

    Attributes
    ----------
    T_base_platform : array, shape (M, 4, 4)
    q : array, shape (M, n_joints)
        Nominal joints (the actuated ones are the commands).
    condition : array, shape (M,)
        Platform-Jacobian condition number.
    dropped : int
        Sampled poses dropped (unreachable, outside the joint limits, near-singular,
        or not reached by one of the margin robots).
    reference_q : array, shape (R, n_joints), optional
        Reference poses of the working region (the I criterion averages the
        predicted tool-position variance over them); ``None``: the candidates.
    work : dict
        Work spent finding them: ``rounds``, ``leg_solves`` (poses proposed and
        solved on the nominal robot), ``margin_tested`` (poses that reached the
        margin robots), ``closure_checks`` (pose x margin-robot closures; a pose
        leaves at its first failure).
    """

    T_base_platform: Array
    q: Array
    condition: Array
    dropped: int
    reference_q: Array | None = None
    work: dict[str, int] = field(default_factory=dict)
    search: _Search | None = field(default=None, repr=False)

    @property
    def n(self) -> int:
        return int(self.q.shape[0])


@dataclass(eq=False)
class _Pool:
    """Candidates found so far, in the order found (normalised box coordinates and poses)."""

    u: list[Array]
    T: list[Array]
    q: list[Array]
    cond: list[Array]

    def n(self) -> int:
        return sum(len(x) for x in self.u)


def _poses_at(u: Array, home: tuple[Array, Array], ranges: PoseRanges) -> Array:
    """T_{B,A} (m, 4, 4) at normalised box coordinates ``u`` (m, 6) in [-1, 1] around home.

    Same map as :func:`calibration.simulation.box_poses`: position home + ``u_p``
    times the half-widths, rotation ``exp(u_r * half-widths) R_home``.
    """
    T_home = np.asarray(home[0], dtype=float)
    T = np.broadcast_to(T_home, (u.shape[0], 4, 4)).copy()
    T[:, :3, :3] = exp_so3(u[:, 3:] * np.asarray(ranges.rotation)) @ T_home[:3, :3]
    T[:, :3, 3] += u[:, :3] * np.asarray(ranges.position)
    return T


def _margin_ok(
    others: list[Robot], q: Array, rejected: NDArray[np.intp], work: dict[str, int]
) -> NDArray[np.bool_]:
    """Poses every margin robot closes at (within :data:`MARGIN_ITERATIONS` Newton steps).

    The robots are tried in the order of the poses they rejected so far (most
    first), and a pose is dropped at its first failure: the checks are spent on
    poses that may survive. ``rejected`` (per robot) and ``work["closure_checks"]``
    (pose x robot closure solves) are updated in place.
    """
    ok = np.ones(q.shape[0], dtype=bool)
    work["margin_tested"] += int(q.shape[0])
    for m in np.argsort(-rejected, kind="stable"):
        idx = np.flatnonzero(ok)
        if idx.size == 0:
            break
        work["closure_checks"] += int(idx.size)
        good = closure(others[m], q[idx], max_iter=MARGIN_ITERATIONS).ok
        ok[idx[~good]] = False
        rejected[m] += int(np.count_nonzero(~good))
    return ok


def _round(
    robot: Robot,
    pool: _Pool,
    rng: np.random.Generator,
    ctx: tuple[tuple[Array, Array], PoseRanges, float, list[Robot]],
    rejected: NDArray[np.intp],
    work: dict[str, int],
    m: int,
    near: tuple[Array, Array] | None = None,
) -> None:
    """One batch of ``m`` proposals; the valid ones are appended to ``pool``.

    Uniform in the box, or with ``near = (u (m, 6), q0 (m, n_joints))`` at the
    given box coordinates, the legs solved from ``q0``.
    """
    home, ranges, max_condition, others = ctx
    u = rng.uniform(-1.0, 1.0, (m, 6)) if near is None else near[0]
    T = _poses_at(u, home, ranges)
    work["leg_solves"] += m
    q0 = home[1] if near is None else near[1]
    q, ok = solve_legs(robot, T, q0, max_iter=LEG_ITERATIONS)
    lo, hi = robot.limits[:, 0], robot.limits[:, 1]
    ok &= np.all((q >= lo) & (q <= hi), axis=1, where=np.isfinite(q))
    idx = np.flatnonzero(ok)
    # thresholds relative to the home's own conditioning (a robot whose home is at 76 is
    # not near a singularity at 100)
    flag, pj = flag_poses(robot, q[idx], max_condition=max_condition, q_ref=home[1])
    cond = pj.condition[~flag]
    idx = idx[~flag]
    keep = _margin_ok(others, q[idx], rejected, work)
    idx, cond = idx[keep], cond[keep]
    pool.u.append(u[idx])
    pool.T.append(T[idx])
    pool.q.append(q[idx])
    pool.cond.append(cond)


def _draw(
    robot: Robot,
    n: int,
    rng: np.random.Generator,
    ctx: tuple[tuple[Array, Array], PoseRanges, float, list[Robot]],
    max_rounds: int,
    progress: PlanProgress | None,
) -> tuple[_Pool, dict[str, int]]:
    """Batches of :func:`_round` until ``n`` candidates are found (or ``max_rounds``)."""
    pool = _Pool([], [], [], [])
    work = {"rounds": 0, "leg_solves": 0, "margin_tested": 0, "closure_checks": 0}
    rejected = np.zeros(len(ctx[3]), dtype=np.intp)
    with single_threaded_blas():  # small matrices: threads only contend
        for _ in range(int(max_rounds)):
            work["rounds"] += 1
            # first batch BATCH; then what the acceptance so far says is missing, x OVERSHOOT
            have, tried = pool.n(), work["leg_solves"]
            rate = max(have / tried, 1.0 / 64.0) if tried else 0.0
            m = BATCH if not tried else int(np.clip(OVERSHOOT * (n - have) / rate, 64, 4 * BATCH))
            _round(robot, pool, rng, ctx, rejected, work, m)
            if progress is not None:
                progress("candidates", min(pool.n(), n), n)
            if pool.n() >= n:
                break
    return pool, work


def candidates(
    robot: Robot,
    n: int,
    seed: int,
    *,
    ranges: PoseRanges | None = None,
    max_condition: float = MAX_CONDITION,
    margin_models: int = 16,
    margin_scale: float = 1.5,
    n_reference: int = 200,
    reference_ranges: PoseRanges | None = None,
    reference_max_cond: float = 30.0,
    max_rounds: int = 64,
    home: tuple[Array, Array] | None = None,
    progress: PlanProgress | None = None,
) -> Candidates:
    """``n`` reachable, well-conditioned candidate poses (seeded) of the nominal ``robot``.

    Poses are drawn uniformly in the box ``ranges`` (default :data:`WIDE_RANGES`)
    around ``home`` (default :func:`calibration.simulation.default_home`), in
    batches (:data:`BATCH`, then sized by the acceptance so far).
    A pose is kept if the legs reach it
    (:func:`calibration.simulation.solve_legs`) within the joint limits, away
    from singularities (:func:`kinematics.singularity.flag_poses`), and if
    ``margin_models`` robots with random errors of ``margin_scale`` times
    the magnitudes of Tables 6.1-6.2 (:func:`calibration.simulation.random_true_errors`)
    also close at its commanded joints: the real robot's errors are not known
    yet. ``n_reference`` reference poses are sampled in ``reference_ranges``
    (default the scenario box) by :func:`calibration.simulation.sample_poses`
    (its conditioning below ``reference_max_cond``).
    The default margin, 1.5 x the table errors, lets the true robots of the
    bench (table errors, random signs) reach the plans about as often as
    3 x does (bench/planning.py), with five times the candidates per pose drawn.
    ``progress`` is called with ``("candidates", found, n)`` after every batch.
    ``Candidates.work`` counts the leg solves and closure checks spent.

    Raises
    ------
    ValueError
        ``n`` or ``n_reference`` < 1, or not enough poses found (message names the parameter).
    """
    if int(n) != n or n < 1:
        raise ValueError(f"candidates: {n!r} must be a positive integer")
    if int(n_reference) != n_reference or n_reference < 1:
        raise ValueError(f"n_reference: {n_reference!r} must be a positive integer")
    ranges = ranges or WIDE_RANGES
    others = [
        make_true_robot(
            robot, random_true_errors(robot, seed=10_000 * (seed + 1) + m, scale=margin_scale)
        )
        for m in range(int(margin_models))
    ]
    home = default_home(robot) if home is None else home
    ctx = (home, ranges, float(max_condition), others)
    pool, work = _draw(
        robot, int(n), np.random.default_rng([seed, 7919]), ctx, max_rounds, progress
    )
    found = pool.n()
    if found < n:
        raise ValueError(
            f"candidates: only {found} of {n} poses are reachable, away from "
            "singularities and the workspace boundary; narrow the ranges or raise max_condition"
        )
    T, q, cond = np.concatenate(pool.T), np.concatenate(pool.q), np.concatenate(pool.cond)
    _, q_ref = sample_poses(
        robot,
        int(n_reference),
        seed + 104_729,
        home=home,
        ranges=reference_ranges,
        max_cond=reference_max_cond,
    )
    k = int(n)
    dropped = work["leg_solves"] - found
    search = _Search(
        int(seed), home, ranges, float(max_condition), others, np.concatenate(pool.u)[:k]
    )
    return Candidates(T[:k], q[:k], cond[:k], dropped, q_ref, work, search)


def _prior_information(
    robot: Robot, q_prior: Array, B: Array, options: dict[str, Any] | None
) -> Array:
    """Information ``(J B)^T (J B)`` of self-calibration poses (encoders only), (r, r)."""
    opt = _options(dict(options or {}), robot)
    layout = layout_for(robot, opt["fixed"])
    q = np.asarray(q_prior, dtype=float)
    M = q.shape[0]
    data = Data(q, np.full((M, 4, 4), np.nan), np.zeros(M, dtype=bool), np.zeros(M, np.intp))
    lin = linearise(robot, data, layout, _sigmas(opt))
    JB = lin.J @ B
    return np.asarray(JB.T @ JB)


def information(
    robot: Robot, q: Array, options: dict[str, Any] | None = None
) -> tuple[Array, Array]:
    """Per-pose whitened Jacobians of end-effector poses, reduced to the identifiable subspace.

    Parameters
    ----------
    robot : Robot
        Nominal robot.
    q : array, shape (M, n_joints)
        Closed configurations of ``robot``.
    options : dict
        Integrated-method options (noise sigmas, ``fixed``).

    Returns
    -------
    Jr : array, shape (M, rows, r)
        ``J_k B``; rows per pose = passive joints + 6.
    B : array, shape (n_params, r)
        Basis of the identifiable subspace (in parameter units).
    """
    opt = _options(dict(options or {}), robot)
    layout = layout_for(robot, opt["fixed"])
    q = np.asarray(q, dtype=float)
    M = q.shape[0]
    # exact tool poses: the residuals are irrelevant, only the Jacobian is used
    cl = closure(robot, q)
    if not np.all(cl.ok):
        raise ValueError(f"q: pose {int(np.flatnonzero(~cl.ok)[0])} does not close")
    T = robot.T_world_base @ cl.T_base_platform @ robot.T_platform_tool
    data = Data(q, T, np.ones(M, dtype=bool), np.zeros(M, dtype=np.intp))
    lin = linearise(robot, data, layout, _sigmas(opt))
    scale = _metric_scale(robot, layout)
    A = lin.J * scale[None, :]
    _, s, Vt = np.linalg.svd(A, full_matrices=False)
    rank = int(np.count_nonzero(s > float(opt["rank_rtol"]) * s[0]))
    B = scale[:, None] * Vt[:rank].T  # parameter units; J @ B = A @ Vt^T
    rows = lin.r.size // M
    Jr = (lin.J @ B).reshape(M, rows, rank)
    return Jr, B


def _logdet(M: Array) -> float:
    sign, ld = np.linalg.slogdet(M)
    return float(ld) if sign > 0 else -np.inf


def _score(Mx: Array, criterion: Criterion, W: Array | None) -> float:
    """Criterion to maximise: log det M (D), -trace(W M^-1) (I; W = identity for A)."""
    if criterion == "D":
        return _logdet(Mx)
    try:
        inv = np.linalg.inv(Mx)
    except np.linalg.LinAlgError:
        return -np.inf
    return -float(np.trace(inv if W is None else W @ inv))


def _gains(Minv: Array, Jr: Array, criterion: Criterion, W: Array | None) -> Array:
    """Criterion gain of adding each candidate to the design with inverse information Minv.

    ``Jr`` (M, rows, r), ``Minv`` (r, r); returns (M,). D: ``log det(I + S)`` with
    ``S = J M^-1 J^T`` (matrix determinant lemma); A / I: the decrease of
    ``tr(W M^-1)`` by Sherman-Morrison-Woodbury, ``tr((I + S)^-1 J M^-1 W M^-1 J^T)``
    (W = I for A). One BLAS product ``J [M^-1, M^-1 W M^-1]`` for all candidates.
    """
    m, rows, r = Jr.shape
    if criterion == "D":
        X = Minv
    else:  # J M^-1 and J M^-1 W M^-1 (A: W = I) in one product
        X = np.concatenate([Minv, Minv @ Minv if W is None else Minv @ W @ Minv], axis=1)
    KX = (Jr.reshape(m * rows, r) @ X).reshape(m, rows, X.shape[1])  # one BLAS product
    Jt = np.swapaxes(Jr, 1, 2)
    IS = KX[..., :r] @ Jt + np.eye(rows)  # (M, rows, rows), I + J M^-1 J^T
    if criterion == "D":
        sign, ld = np.linalg.slogdet(IS)
        return np.asarray(np.where(sign > 0, ld, -np.inf))
    KWK = KX[..., r:] @ Jt  # (M, rows, rows), J M^-1 W M^-1 J^T, symmetric
    return np.asarray(np.einsum("mij,mij->m", np.linalg.inv(IS), KWK))  # tr((I+S)^-1 KWK)


def relaxation(
    info: Array,
    k: int,
    criterion: Criterion,
    W: Array | None = None,
    prior: Array | None = None,
    *,
    max_iter: int = 2000,
    tol: float = 1e-3,
) -> tuple[Array, float, float]:
    """Continuous design: weights ``w >= 0``, ``sum w = 1``, on the candidates, information
    ``P + k sum_i w_i I_i``; optimum of the criterion (a bound for every k-pose design).

    Multiplicative algorithm ``w_i <- w_i d_i^rho / sum_j w_j d_j^rho`` with
    ``d_i`` the derivative of the criterion along candidate i (D:
    ``tr(I_i M^-1)``, rho = 1; A / I: ``tr(I_i M^-1 W M^-1)``, rho = 1/2,
    Yu 2010). Both criteria are concave in ``w``, so the optimum is global;
    stopped when the equivalence-theorem gap
    ``max_i d_i / sum_j w_j d_j`` is below ``1 + tol``.

    Parameters
    ----------
    info : array, shape (M, r, r)
        Per-candidate information ``J_i^T J_i``.
    k : int
        Number of poses (scales the information).
    W : array, shape (r, r), optional
        Weight of the I criterion (``None``: A).
    prior : array, shape (r, r), optional
        Information measured anyway (e.g. self-calibration poses).

    Returns
    -------
    w : array, shape (M,)
    bound : float
        Upper bound of the criterion (log det, or -trace) over all continuous
        designs, hence over every design of ``k`` of the candidates: the
        value at ``w`` plus the Frank-Wolfe gap ``k (max_i d_i - w . d)``
        (the criterion is concave in ``w``).
    gap : float
        Equivalence-theorem ratio reached (1 at the optimum).
    """
    m, r = info.shape[0], info.shape[-1]
    P = np.zeros((r, r)) if prior is None else np.asarray(prior, dtype=float)
    rho = 1.0 if criterion == "D" else 0.5
    flat = info.reshape(m, r * r)  # BLAS products instead of per-candidate einsums
    Wm = np.eye(r) if W is None else np.asarray(W, dtype=float)

    def derivative(w: Array) -> tuple[Array, Array]:
        Mx = P + k * (w @ flat).reshape(r, r)
        Minv = np.linalg.inv(Mx)
        A = Minv if criterion == "D" else Minv @ Wm @ Minv
        return Mx, np.maximum(flat @ A.reshape(r * r), 0.0)  # tr(I_i A), A symmetric

    w = np.full(m, 1.0 / m)
    for _ in range(int(max_iter)):
        _, d = derivative(w)
        if float(d.max() / (w @ d)) < 1.0 + tol:
            break
        w = w * d**rho
        w /= w.sum()
    Mx, d = derivative(w)
    # concavity: f(w*) <= f(w) + max_i df/dw_i - w . grad f (the Frank-Wolfe gap)
    bound = _score(Mx, criterion, W) + k * float(d.max() - w @ d)
    return w, bound, float(d.max() / (w @ d))


def _exchange(
    chosen: list[int],
    Mx: Array,
    info: Array,
    Jr: Array,
    criterion: Criterion,
    W: Array | None,
    max_passes: int,
) -> tuple[list[int], Array, int]:
    """Fedorov exchange: swap a chosen pose for the best other candidate while it improves.

    Passes over the positions of ``chosen`` (at most ``max_passes``); stops once
    ``k`` positions in a row gave no swap: the design has not changed since each
    of them was tried, so the rest of a full pass would find no swap either (the
    same result as ending at a pass without swaps, fewer gain evaluations).
    """
    chosen = list(chosen)
    k = len(chosen)
    swaps = 0
    since_swap = 0
    for step in range(max_passes * k):
        if since_swap >= k:
            break
        pos = step % k
        base = Mx - info[chosen[pos]]
        cur = _score(Mx, criterion, W)
        g = _gains(np.linalg.inv(base), Jr, criterion, W)
        g[chosen] = -np.inf
        j = int(np.argmax(g))
        cand = base + info[j]
        since_swap += 1
        if _score(cand, criterion, W) > cur + 1e-9 * abs(cur):
            chosen[pos] = j
            Mx = cand
            swaps += 1
            since_swap = 0
    return chosen, Mx, swaps


@dataclass(eq=False)
class Plan:
    """A planned pose set.

    Attributes
    ----------
    indices : array, shape (k,)
        Chosen candidates.
    T_base_platform, q : arrays (k, 4, 4), (k, n_joints)
        Nominal poses and joints (the actuated ones are the commands).
    criterion : str
    value : float
        Criterion value (log det for D, -trace(W M^-1) for I, -trace of the inverse for A).
    indices_observability : dict
        D-optimality, O1, condition, E-optimality of the chosen set.
    swaps : int
        Exchanges made after the starts.
    bound : float
        Criterion value of the continuous relaxation: no k-pose design of these
        candidates scores higher (up to the relaxation's gap).
    predicted_rms_mm : float
        ``sqrt(trace(W M^-1))``: predicted RMS tool-position error (mm) over the
        reference poses, the noise sigmas of the options.
    bound_rms_mm : float
        Lowest predicted RMS tool-position error (mm) any ``k`` of the candidates
        can reach (``sqrt(-bound)`` of the I relaxation, whatever the criterion):
        printed beside ``predicted_rms_mm``, it says how close the plan is to
        the best possible.
    candidates : Candidates, optional
        The candidates ``indices`` refer to (with :func:`plan`'s refinement, more
        than it was given).
    """

    indices: NDArray[np.intp]
    T_base_platform: Array
    q: Array
    criterion: str
    value: float
    indices_observability: dict[str, float]
    swaps: int
    bound: float = float("nan")
    predicted_rms_mm: float = float("nan")
    bound_rms_mm: float = float("nan")
    candidates: Candidates | None = field(default=None, repr=False)

    @property
    def efficiency(self) -> float:
        """``bound_rms_mm / predicted_rms_mm`` (<= 1; 1: no design of the candidates is better)."""
        return float(self.bound_rms_mm / self.predicted_rms_mm)

    def to_document(self, robot: Robot) -> dict[str, Any]:
        """A ``parcal.poses/1``-style document: platform poses and nominal joints."""
        return {
            "format": "parcal.poses/1",
            "robot": robot.name,
            "units": {"length": "mm", "angle": "rad"},
            "T_base_platform": self.T_base_platform.tolist(),
            "joint_values": robot.nest_q(self.q),
            "plan": {
                "criterion": self.criterion,
                "value": self.value,
                "bound": self.bound,
                "predicted_rms_mm": self.predicted_rms_mm,
                "bound_rms_mm": self.bound_rms_mm,
                "efficiency": self.efficiency,
                "indices": self.indices_observability,
                "candidate_indices": [int(i) for i in self.indices],
                "refined_candidates": None if self.candidates is None else self.candidates.n,
            },
        }


def _spectrum(Jr: Array, idx: NDArray[np.intp]) -> dict[str, float]:
    A = Jr[idx].reshape(-1, Jr.shape[-1])
    s = np.asarray(np.linalg.svd(A, compute_uv=False), dtype=float)
    return observability(s, int(np.count_nonzero(s > 1e-12 * s[0])), A.shape[0])


def design_matrices(
    robot: Robot,
    cands: Candidates,
    options: dict[str, Any] | None = None,
    prior_q: Array | None = None,
) -> tuple[Array, Array, Array, Array, Array]:
    """Per-candidate reduced Jacobians and information, the I weight and the prior.

    Returns
    -------
    Jr : array (M, rows, r)
    info : array (M, r, r)
        ``Jr^T Jr``.
    W : array (r, r)
        Mean of ``(G B)^T (G B)`` over the reference poses (tool-position
        Jacobians ``G``, (R, 3, n_params)).
    prior : array (r, r)
        Information of the ``prior_q`` self-calibration poses (zero if none).
    B : array (n_params, r)
        Basis of the identifiable subspace.
    """
    Jr, B = information(robot, cands.q, options)
    info = np.einsum("mrk,mrl->mkl", Jr, Jr)
    opt = _options(dict(options or {}), robot)
    q_ref = cands.q if cands.reference_q is None else cands.reference_q
    _, G, ok = tool_jacobian(robot, layout_for(robot, opt["fixed"]), q_ref)
    if not np.all(ok):
        raise ValueError(f"reference_q: pose {int(np.flatnonzero(~ok)[0])} does not close")
    GB = G @ B  # (R, 3, r)
    W = np.einsum("mck,mcl->kl", GB, GB) / q_ref.shape[0]
    r = B.shape[1]
    prior = np.zeros((r, r)) if prior_q is None else _prior_information(robot, prior_q, B, options)
    return Jr, info, W, prior, B


def predicted_rms(
    info: Array, W: Array, idx: NDArray[np.intp], prior: Array | None = None
) -> float:
    """Predicted RMS tool-position error (mm) of the design ``idx``, ``sqrt(tr(W M^-1))``."""
    Mx = info[idx].sum(axis=0) + (0.0 if prior is None else prior)
    return float(np.sqrt(np.trace(W @ np.linalg.inv(Mx))))


def _greedy(
    M0: Array,
    info: Array,
    Jr: Array,
    k: int,
    criterion: Criterion,
    W: Array | None,
    tell: PlanProgress,
) -> list[int]:
    """Greedy forward selection of ``k`` candidates from the information ``M0``."""
    chosen: list[int] = []
    Mx = M0.copy()
    for _ in range(k):
        g = _gains(np.asarray(np.linalg.inv(Mx), dtype=float), Jr, criterion, W)
        g[chosen] = -np.inf
        j = int(np.argmax(g))
        chosen.append(j)
        Mx = Mx + info[j]
        tell("greedy", len(chosen), k)
    return chosen


def _refine(robot: Robot, cands: Candidates, chosen: NDArray[np.intp]) -> Candidates:
    """``cands`` plus valid poses drawn around the ``chosen`` ones (see :func:`plan`)."""
    sr = cands.search
    assert sr is not None
    rng = np.random.default_rng([sr.seed, 7927])
    parent = np.repeat(np.asarray(chosen, dtype=np.intp), REFINE_PROPOSALS)
    u = sr.u[parent] + REFINE_STEP * rng.standard_normal((parent.size, 6))
    u = np.clip(np.where(u > 1.0, 2.0 - u, np.where(u < -1.0, -2.0 - u, u)), -1.0, 1.0)
    pool = _Pool([], [], [], [])
    work = dict.fromkeys(("rounds", "leg_solves", "margin_tested", "closure_checks"), 0)
    ctx = (sr.home, sr.ranges, sr.max_condition, sr.others)
    rejected = np.zeros(len(sr.others), dtype=np.intp)
    with single_threaded_blas():
        _round(robot, pool, rng, ctx, rejected, work, parent.size, (u, cands.q[parent]))
    work = {key: cands.work.get(key, 0) + v for key, v in work.items()}
    return Candidates(
        np.concatenate([cands.T_base_platform, *pool.T]),
        np.concatenate([cands.q, *pool.q]),
        np.concatenate([cands.condition, *pool.cond]),
        cands.dropped + parent.size - pool.n(),
        cands.reference_q,
        work,
        _Search(
            sr.seed,
            sr.home,
            sr.ranges,
            sr.max_condition,
            sr.others,
            np.concatenate([sr.u, *pool.u]),
        ),
    )


def plan(
    robot: Robot,
    cands: Candidates,
    k: int,
    *,
    criterion: Criterion = "I",
    options: dict[str, Any] | None = None,
    max_passes: int = 10,
    prior_q: Array | None = None,
    refine: bool = False,
    progress: PlanProgress | None = None,
) -> Plan:
    """Choose ``k`` of the candidates optimising the criterion (relaxation + greedy + exchange).

    ``prior_q`` (P0, n_joints): closed configurations of self-calibration poses
    taken in any case (encoder readings only, no CMM); their information is
    added before the choice, so the CMM poses go where the encoders see least.
    ``refine`` (candidates of :func:`candidates` only): then
    :data:`REFINE_PROPOSALS` poses are drawn around each chosen one (Gaussian
    steps of :data:`REFINE_STEP` box half-widths, the same checks as the
    candidates) and the choice is made again among all: the optimum lies on the
    edge of the valid region, which uniform draws reach only sparsely. The plan's
    ``candidates`` are then the enlarged set, and its bound is theirs. Off by
    default: on the section 6.1 robot it lowers the predicted RMS by 1-1.6 % for
    about three times the planning time (bench/planning.py).
    ``progress`` is called with ``(stage, done, total)``: ``("information", 0, 1)``,
    ``("greedy", i, k)`` per pick, ``("relaxation", 1, 1)``, ``("exchange", s, 2)`` per start,
    ``("refine", 0 or 1, 1)``.

    Raises
    ------
    ValueError
        ``k`` not in [1, M], unknown criterion.
    CalibrationError
        Bad options.
    """
    if criterion not in ("D", "A", "I"):
        raise ValueError(f"criterion: {criterion!r} must be D, A or I")
    M = cands.n
    if int(k) != k or not 1 <= k <= M:
        raise ValueError(f"poses: {k!r} must be an integer in [1, {M}] (the candidates)")
    k = int(k)
    tell: PlanProgress = progress or (lambda stage, done, total: None)
    args = (criterion, options, max_passes, prior_q)
    p = _choose(robot, cands, k, args, tell, [])
    if not refine or cands.search is None:
        return p
    tell("refine", 0, 1)
    more = _refine(robot, cands, p.indices)
    p = _choose(robot, more, k, args, lambda stage, done, total: None, [list(p.indices)])
    tell("refine", 1, 1)
    return p


def _choose(
    robot: Robot,
    cands: Candidates,
    k: int,
    args: tuple[Criterion, dict[str, Any] | None, int, Array | None],
    tell: PlanProgress,
    extra: list[list[int]],
) -> Plan:
    """The choice of :func:`plan` among ``cands``: greedy, relaxation and ``extra`` starts,
    each improved by exchange; the best, with the bounds."""
    criterion, options, max_passes, prior_q = args
    with single_threaded_blas():
        tell("information", 0, 1)
        Jr, info, Wref, prior, _ = design_matrices(robot, cands, options, prior_q)
        W = Wref if criterion == "I" else None
        r = Jr.shape[-1]
        # regularisation for the first picks, far below the information of one pose
        eps = 1e-9 * float(np.trace(info.sum(axis=0))) / r
        M0 = eps * np.eye(r) + prior
        starts = [_greedy(M0, info, Jr, k, criterion, W, tell)]  # start 1
        # start 2: the k largest weights of the continuous optimum
        w, bound, _ = relaxation(info, k, criterion, W, prior, tol=RELAXATION_TOL)
        tell("relaxation", 1, 1)
        starts.append([int(i) for i in np.argsort(-w, kind="stable")[:k]])
        starts += [[int(i) for i in st] for st in extra]
        # exchange on the unregularised information once a design minus one pose has
        # full rank: eps can dominate the weakest direction of k poses and mislead D
        M1 = prior if (k - 1) * Jr.shape[1] >= r else M0
        best: tuple[float, list[int], Array, int] | None = None
        for n_start, st in enumerate(starts, 1):
            Ms = M1 + info[st].sum(axis=0)
            ch, Ms, sw = _exchange(st, Ms, info, Jr, criterion, W, max_passes)
            tell("exchange", min(n_start, 2), 2)
            sc = _score(Ms, criterion, W)
            if best is None or sc > best[0]:
                best = (sc, ch, Ms, sw)
        assert best is not None
        _, chosen, _, swaps = best
        idx = np.array(chosen, dtype=np.intp)
        spec = _spectrum(Jr, idx)
        rms = predicted_rms(info, Wref, idx, prior)
        # the same certificate in mm: the I relaxation bounds the predicted RMS of every design
        bound_i = (
            bound
            if criterion == "I"
            else relaxation(info, k, "I", Wref, prior, tol=RELAXATION_TOL)[1]
        )
        rms_bound = float(np.sqrt(max(-bound_i, 0.0)))
    return Plan(
        indices=idx,
        T_base_platform=cands.T_base_platform[idx],
        q=cands.q[idx],
        criterion=criterion,
        value=_score(info[idx].sum(axis=0) + prior, criterion, W),
        indices_observability=spec,
        swaps=swaps,
        bound=bound,
        predicted_rms_mm=rms,
        bound_rms_mm=rms_bound,
        candidates=cands,
    )


def session_at(
    true_robot: Robot,
    q_commands: Array,
    seed: int,
    *,
    noise: NoiseModel | None = None,
    kind: Literal["self-calibration", "end-effector"] = "end-effector",
    robot_name: str = "",
) -> Session:
    """Simulated measurements at planned poses: commands executed on the true robot.

    The actuated joints of ``q_commands`` are set; the true passive joints and
    T_{B,A} follow from the true robot's closure (started from the nominal
    values); readings and CMM poses get ``noise`` (eq. 6.1). Commanded poses the
    true robot cannot reach (no closure) are skipped and listed in
    ``meta["unreachable"]``. ``meta`` also holds ``q_true`` and
    ``T_base_platform_true`` as :func:`calibration.simulation.simulate_session`.

    Raises
    ------
    CalibrationError
        If the true robot reaches none of the commanded poses.
    """
    noise = noise or NoiseModel()
    q0 = np.asarray(q_commands, dtype=float)
    cl = closure(true_robot, q0)
    if not np.any(cl.ok):
        raise CalibrationError("the true robot reaches none of the planned poses", "poses")
    # a commanded pose the true robot cannot reach is skipped, as a controller would
    q_true = cl.q[cl.ok]
    T = cl.T_base_platform[cl.ok]
    q, T_tool = noisy_readings(true_robot, q_true, T, kind, noise, seed)
    P = q.shape[0]
    return Session(
        kind=kind,
        q=q,
        T_world_tool=T_tool,
        robot=robot_name,
        meta={
            "simulated": {"seed": int(seed), "noise": noise.to_dict(), "n_poses": int(P)},
            "T_base_platform_true": T,
            "q_true": q_true,
            "unreachable": [int(i) for i in np.flatnonzero(~cl.ok)],
        },
    )
