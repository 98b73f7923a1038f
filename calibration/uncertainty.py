"""Uncertainty of an integrated calibration: parameter covariance and predicted accuracy.

With whitened residuals ``r ~ J dx + e``, ``e ~ N(0, I)`` (the noise model of
:mod:`calibration.integrated`), the least-squares estimate has the covariance

    Cov(x) = sigma0^2 S (S J^T J S)^+ S,

the pseudo-inverse truncated to the numerical rank: the minimum-norm
(gauge-fixed) solution in the metric ``S`` (mm; rad x a characteristic
length) has no component along the null space, so its covariance lives in
the identifiable subspace. ``sigma0 = 1`` trusts the given noise levels
(a-priori); ``sigma0^2 = r^T r / (m - rank)`` takes the variance factor from
the residuals (a-posteriori).

Predicted quantities are gauge-invariant functions of the parameters, so their
covariance ``G Cov G^T`` does not depend on the gauge:

- tool positions at any pose from its actuated joints: ``G`` from the
  implicit-function derivative of the closure (the same linearisation as the
  calibration), ``dp_E = v + w x p_E`` of the left-multiplied tool twist;
- leg-end distances ``|p_i - p_j|`` at given (all) joint readings: ``G`` from
  :func:`calibration.error_model.leg_end_jacobian`.

Bounds: per coordinate ``z * sigma`` (normal quantile), and the position
ellipsoid ``e^T C^-1 e <= chi2_3(level)`` (scipy's chi-square quantile).
:func:`monte_carlo` re-simulates the measurement noise on fixed poses,
re-calibrates every trial and counts how often the true value is inside the
bounds; ``bench/beyond_thesis.py`` runs it at scale.

Per-parameter standard deviations of a finished calibration (any self-calibration
method and ``integrated``) are :func:`parameter_uncertainty`'s: the covariance of the
linearised least-squares estimate (Gauss-Markov, ``Cov = sigma0^2 (J^T J)^+``) at the
calibrated model, restricted to the method's scale convention, with every parameter
that has a component along the remaining null space (the gauge) reported as not
identifiable instead of with the meaningless (minimum-norm) sigma.

The linear algebra is NumPy's; nothing here is specific enough for a library.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy import special  # not scipy.stats: its import costs seconds (parcal plan)

from calibration.api import CalibrationError
from calibration.error_model import ParameterLayout, leg_end_jacobian
from calibration.gauge import RANK_RTOL, single_threaded_blas
from calibration.integrated import (
    Data,
    _closure_matrices,
    _metric_scale,
    _options,
    _sigmas,
    _solve_z,
    closure,
    collect,
    identify,
    layout_for,
    linearise,
)
from calibration.session import Session
from calibration.simulation import NoiseModel, cmm_noise
from kinematics import se3
from kinematics.robot import Robot
from kinematics.se3 import Array

__all__ = [
    "Covariance",
    "MonteCarlo",
    "ParameterUncertainty",
    "Prediction",
    "covariance",
    "distance_prediction",
    "monte_carlo",
    "parameter_uncertainty",
    "tool_jacobian",
    "tool_prediction",
]


@dataclass(eq=False)
class Covariance:
    """Parameter covariance of a calibrated robot.

    Attributes
    ----------
    robot : Robot
        The calibrated robot (the linearisation point).
    layout : ParameterLayout
        :func:`calibration.integrated.layout_for` order.
    cov : array, shape (n_params, n_params)
        mm^2, mm rad, rad^2; rank ``rank``.
    sigma0 : float
        Variance factor used (1 a-priori).
    sigma0_posterior : float
        ``sqrt(r^T r / (m - rank))`` at the solution.
    rank : int
    dof : int
        Residuals minus rank.
    """

    robot: Robot
    layout: ParameterLayout
    cov: Array
    sigma0: float
    sigma0_posterior: float
    rank: int
    dof: int

    def std(self) -> Array:
        """Standard deviations of the parameters (n_params,); gauge-dependent, see docstring."""
        return np.asarray(np.sqrt(np.clip(np.diag(self.cov), 0.0, None)))

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: names, covariance, sigma0, rank, dof."""
        return {
            "parameter_names": list(self.layout.names),
            "covariance": self.cov.tolist(),
            "sigma0": self.sigma0,
            "sigma0_posterior": self.sigma0_posterior,
            "rank": self.rank,
            "dof": self.dof,
        }


def _cov_from(J: Array, scale: Array, rank: int | None, rtol: float) -> tuple[Array, int]:
    A = J * scale[None, :]
    _, s, Vt = np.linalg.svd(A, full_matrices=False)
    r = int(np.count_nonzero(s > rtol * s[0])) if rank is None else rank
    V = Vt[:r].T * (1.0 / s[:r])[None, :]
    C = V @ V.T
    return scale[:, None] * C * scale[None, :], r


def covariance(
    robot: Robot,
    sessions: Sequence[Session],
    options: dict[str, Any] | None = None,
    *,
    posterior: bool = False,
) -> Covariance:
    """Covariance of the integrated estimate at ``robot`` from the sessions it was fitted on.

    Parameters
    ----------
    robot : Robot
        The calibrated robot (``result.robot`` of the ``integrated`` method).
    sessions : list of Session
        The calibration sessions.
    options : dict
        The method's options (noise levels ``sigma_*``, ``fixed``).
    posterior : bool
        Scale by the a-posteriori variance factor instead of 1.
    """
    opt = _options(dict(options or {}), robot)
    opt.pop("validation", None)
    data = collect(robot, sessions)
    layout = layout_for(robot, opt["fixed"])
    with single_threaded_blas():
        lin = linearise(
            robot,
            data,
            layout,
            (opt["sigma_passive"], opt["sigma_position_mm"], opt["sigma_orientation_rad"]),
        )
        cov, rank = _cov_from(lin.J, _metric_scale(robot, layout), None, float(opt["rank_rtol"]))
    dof = max(lin.r.size - rank, 1)
    s0p = float(np.sqrt(lin.r @ lin.r / dof))
    s0 = s0p if posterior else 1.0
    return Covariance(robot, layout, cov * s0**2, s0, s0p, rank, dof)


@dataclass(eq=False)
class Prediction:
    """Predicted values with standard deviations and bounds.

    Attributes
    ----------
    value : array, shape (P, k)
        Predicted tool positions (mm, k = 3) or leg-end distances (mm, k = pairs).
    cov : array, shape (P, k, k)
    std : array, shape (P, k)
    bound : array, shape (P, k)
        Half-width of the per-coordinate interval at ``level`` (``z sigma``).
    level : float
    ok : array, shape (P,) bool
        The model closes at the pose (False: NaN values).
    """

    value: Array
    cov: Array
    std: Array
    bound: Array
    level: float
    ok: NDArray[np.bool_]

    def mahalanobis2(self, truth: Array) -> Array:
        """``(t - v)^T C^-1 (t - v)`` per pose (P,)."""
        e = np.asarray(truth, dtype=float) - self.value
        return np.asarray(np.einsum("pi,pi->p", e, np.linalg.solve(self.cov, e[..., None])[..., 0]))

    def inside_ellipsoid(self, truth: Array) -> NDArray[np.bool_]:
        """Truth inside the ``level`` confidence ellipsoid (chi-square, k dof), (P,)."""
        k = self.value.shape[-1]
        out: NDArray[np.bool_] = self.mahalanobis2(truth) <= special.chdtri(k, 1.0 - self.level)
        return out


def _check_level(level: float) -> float:
    if not isinstance(level, int | float) or not 0.0 < float(level) < 1.0:
        raise ValueError(f"level: {level!r} must be a number in (0, 1)")
    return float(level)


def _check_q(robot: Robot, q: Any) -> Array:
    qa = np.asarray(q, dtype=float)
    if qa.ndim != 2 or qa.shape[1] != robot.n_joints:
        raise ValueError(f"q: shape {qa.shape}, must be (P, {robot.n_joints})")
    if not np.all(np.isfinite(qa)):
        raise ValueError("q: contains NaN or inf")
    return qa


def tool_prediction(cov: Covariance, q: Array, level: float = 0.95) -> Prediction:
    """Tool positions at poses ``q`` (actuated joints used; passive ones as start) with bounds.

    Parameters
    ----------
    cov : Covariance
    q : array, shape (P, n_joints)
    level : float
        Confidence level of the bounds (e.g. 0.95).
    """
    level = _check_level(level)
    q = _check_q(cov.robot, q)
    pE, G, ok = tool_jacobian(cov.robot, cov.layout, q)
    C = G @ cov.cov @ np.swapaxes(G, -1, -2)
    value = np.where(ok[:, None], pE, np.nan)
    C[~ok] = np.nan
    std = np.sqrt(np.clip(np.diagonal(C, axis1=-2, axis2=-1), 0.0, None))
    z = float(special.ndtri(0.5 + level / 2))
    return Prediction(value, C, std, z * std, level, ok)


def tool_jacobian(
    robot: Robot, layout: ParameterLayout, q: Array
) -> tuple[Array, Array, NDArray[np.bool_]]:
    """Tool positions from the actuated joints of ``q`` and their parameter derivative.

    Returns ``(p_E (P, 3) mm, G (P, 3, n_params), ok (P,))``; ``G`` is the
    implicit-function derivative through the closure, ``dp_E = v + w x p_E`` of
    the left-multiplied tool twist.
    """
    cl = closure(robot, q)
    n_p = int(np.count_nonzero(robot.passive_mask))
    T_ba = np.where(cl.ok[:, None, None], cl.T_base_platform, np.eye(4))
    qq = np.where(cl.ok[:, None], cl.q, q)
    _, Fz, Fx = _closure_matrices(robot, qq, T_ba, layout)
    assert Fx is not None
    with np.errstate(all="ignore"):
        dz = -_solve_z(Fz, Fx)
    Jt = np.einsum("ij,pjn->pin", se3.adjoint(robot.T_world_base), dz[:, n_p:])
    if layout.world_base:
        Jt[:, :, layout.world_base_slice()] += np.eye(6)
    T_wa = robot.T_world_base @ T_ba
    if layout.platform_tool:
        Jt[:, :, layout.platform_tool_slice()] += se3.adjoint(T_wa)
    T = T_wa @ robot.T_platform_tool
    pE = T[:, :3, 3]
    G = Jt[:, :3] - se3.hat3(pE) @ Jt[:, 3:]  # dp = v + w x p
    return pE, G, cl.ok


def distance_prediction(cov: Covariance, q: Array, level: float = 0.95) -> Prediction:
    """Leg-end distances ``|p_i - p_j|`` (consecutive pairs 1-2, ..., N-1) at readings ``q``.

    Parameters
    ----------
    cov : Covariance
    q : array, shape (P, n_joints)
        All joint readings (the distances of eq. 5.34 at those readings).
    """
    level = _check_level(level)
    robot, layout = cov.robot, cov.layout
    q = _check_q(robot, q)
    p, J = leg_end_jacobian(robot, q, layout)  # (P, N, 3), (P, N, 3, n)
    N = robot.n_legs
    i = np.arange(N)
    j = (i + 1) % N
    d = p[:, i] - p[:, j]
    dist = np.linalg.norm(d, axis=-1)
    u = d / dist[..., None]
    G = np.einsum("pkc,pkcn->pkn", u, J[:, i] - J[:, j])
    C = G @ cov.cov @ np.swapaxes(G, -1, -2)
    std = np.sqrt(np.clip(np.diagonal(C, axis1=-2, axis2=-1), 0.0, None))
    z = float(special.ndtri(0.5 + level / 2))
    return Prediction(dist, C, std, z * std, level, np.ones(q.shape[0], dtype=bool))


# ------------------------------------------------------------------ Monte Carlo
@dataclass(eq=False)
class MonteCarlo:
    """Coverage of the predicted bounds over re-simulated noise.

    Attributes
    ----------
    trials : int
    coverage_coordinate : float
        Fraction of (trial, held-out pose, coordinate) where the true tool position
        coordinate lies within ``z sigma`` of the prediction.
    coverage_ellipsoid : float
        Fraction of (trial, held-out pose) with the true position inside the ellipsoid.
    coverage_distance : float
        Fraction of (trial, held-out pose, pair) for the leg-end distances.
    predicted_rms_mm, actual_rms_mm : float
        RMS tool position error predicted by the covariance and found in the trials.
    mean_error_mm : float
        Mean held-out tool position error over trials.
    mahalanobis2 : array, shape (trials, H)
        ``e^T C^-1 e`` of every trial and held-out pose (chi-square with 3 dof if the
        covariance is right).
    """

    trials: int
    coverage_coordinate: float
    coverage_ellipsoid: float
    coverage_distance: float
    predicted_rms_mm: float
    actual_rms_mm: float
    mean_error_mm: float
    level: float
    mahalanobis2: Array = field(default_factory=lambda: np.zeros((0, 0)))

    def to_dict(self) -> dict[str, Any]:
        """The scalar statistics (without the per-trial ``mahalanobis2``)."""
        return {k: v for k, v in self.__dict__.items() if k != "mahalanobis2"}


def _resimulate(
    true_robot: Robot,
    sessions: Sequence[Session],
    rng: np.random.Generator,
    opt: dict[str, Any],
    noise: NoiseModel | None,
) -> Data:
    """New noise on the sessions' true readings / poses: ``noise`` (e.g. the thesis's
    uniform noise), or Gaussian with the method's sigmas when None."""
    qs, ts, hs = [], [], []
    pas = np.asarray(true_robot.passive_mask, dtype=bool)
    for s in sessions:
        if "q_true" not in s.meta or (
            s.T_world_tool is not None and "T_base_platform_true" not in s.meta
        ):
            raise ValueError("sessions: Monte-Carlo needs simulated sessions (meta q_true)")
        q = np.array(s.meta["q_true"], dtype=float)
        shape = (q.shape[0], int(pas.sum()))
        if noise is None:
            q[:, pas] += rng.normal(0.0, opt["sigma_passive"], shape)
        else:
            q[:, pas] += noise.passive.sample(rng, shape)
        qs.append(q)
        if s.T_world_tool is not None:
            T = (
                true_robot.T_world_base
                @ np.asarray(s.meta["T_base_platform_true"])
                @ true_robot.T_platform_tool
            )
            if noise is None:
                t = np.concatenate(
                    [
                        rng.normal(0.0, opt["sigma_position_mm"], (q.shape[0], 3)),
                        rng.normal(0.0, opt["sigma_orientation_rad"], (q.shape[0], 3)),
                    ],
                    axis=1,
                )
                ts.append(se3.exp(t) @ T)
            else:
                ts.append(cmm_noise(T, rng, noise.cmm_position, noise.cmm_orientation))
            hs.append(np.ones(q.shape[0], dtype=bool))
        else:
            ts.append(np.full((q.shape[0], 4, 4), np.nan))
            hs.append(np.zeros(q.shape[0], dtype=bool))
    P = sum(len(x) for x in qs)
    return Data(np.concatenate(qs), np.concatenate(ts), np.concatenate(hs), np.zeros(P, np.intp))


def monte_carlo(
    nominal: Robot,
    true_robot: Robot,
    sessions: Sequence[Session],
    q_heldout: Array,
    T_world_tool_true: Array,
    trials: int,
    seed: int,
    options: dict[str, Any] | None = None,
    level: float = 0.95,
    start: Robot | None = None,
    noise: NoiseModel | None = None,
) -> MonteCarlo:
    """Check the bounds: re-simulate the noise ``trials`` times, re-calibrate, count coverage.

    Every trial draws new noise (``noise``, default Gaussian with the method's
    sigmas) on the sessions' noise-free readings (``session.meta["q_true"]``) and true tool
    poses, runs the full nonlinear integrated identification (from ``start``,
    default ``nominal``), computes the covariance and the predicted tool positions
    and leg-end distances at the held-out poses, and tests them against the truth.

    Parameters
    ----------
    nominal, true_robot : Robot
    sessions : list of Session
        Simulated sessions (with ``meta["q_true"]``, ``meta["T_base_platform_true"]``).
    q_heldout : array, shape (H, n_joints)
        True joints of the held-out poses (the actuated ones are used).
    T_world_tool_true : array, shape (H, 4, 4)
        True tool poses of the held-out poses.
    """
    if int(trials) != trials or trials < 1:
        raise ValueError(f"trials: {trials!r} must be a positive integer")
    opt = _options(dict(options or {}), nominal)
    opt.pop("validation", None)
    opt["outlier_k"] = 0.0
    level = _check_level(level)
    rng = np.random.default_rng(seed)
    layout = layout_for(nominal, opt["fixed"])
    scale = _metric_scale(nominal, layout)
    truth_pos = np.asarray(T_world_tool_true, dtype=float)[:, :3, 3]
    truth_dist = true_robot.platform_distances
    inside_c, inside_e, inside_d, pred_var, err2, errs, d2s = [], [], [], [], [], [], []
    with single_threaded_blas():
        for _ in range(int(trials)):
            data = _resimulate(true_robot, sessions, rng, opt, noise)
            try:
                fit = identify(start or nominal, data, opt)
            except CalibrationError:
                continue
            C, rank = _cov_from(fit.lin.J, scale, None, float(opt.get("rank_rtol", RANK_RTOL)))
            cv = Covariance(fit.robot, layout, C, 1.0, 1.0, rank, 1)
            tp = tool_prediction(cv, q_heldout, level)
            e = truth_pos - tp.value
            inside_c.append(np.abs(e) <= tp.bound)
            inside_e.append(tp.inside_ellipsoid(truth_pos))
            d2s.append(tp.mahalanobis2(truth_pos))
            pred_var.append(np.trace(tp.cov, axis1=-2, axis2=-1))
            err2.append(np.sum(e**2, axis=1))
            errs.append(np.linalg.norm(e, axis=1))
            # leg-end distances of the model at the true joints vs the true distances
            dp = distance_prediction(cv, q_heldout, level)
            inside_d.append(np.abs(truth_dist[None] - dp.value) <= dp.bound)
    if not errs:
        raise CalibrationError("every Monte-Carlo trial was refused", field="trials")
    return MonteCarlo(
        trials=len(errs),
        coverage_coordinate=float(np.mean(inside_c)),
        coverage_ellipsoid=float(np.mean(inside_e)),
        coverage_distance=float(np.mean(inside_d)),
        predicted_rms_mm=float(np.sqrt(np.mean(pred_var))),
        actual_rms_mm=float(np.sqrt(np.mean(err2))),
        mean_error_mm=float(np.mean(errs)),
        level=level,
        mahalanobis2=np.asarray(d2s),
    )


# ------------------------------------------------------- per-parameter sigmas
#: A parameter is identifiable when its unit vector (metric coordinates) has a component
#: at most this along the orthonormal null-space basis of the (constrained) Jacobian.
#: Exactly identifiable parameters sit at ~1e-11 (round-off), those the calibrated axes
#: tilt slightly into the gauge at 1e-8-1e-6, structurally free ones at 1e-3-1. Measured
#: on the thesis robot (linear model (i), 30 poses): at g <= 1e-6 the sigma is the same
#: (within 2 %) in another metric, i.e. another gauge; at g ~ 1.6e-5 it differs up to
#: 14-fold, so such a sigma would describe the gauge convention, not the data.
GAUGE_TOL = 1e-6

_SELF_CALIBRATION = ("linear-distance", "linear-residue", "nonlinear")
_SIGMA_OPTIONS = ("sigma_passive", "sigma_position_mm", "sigma_orientation_rad")


@dataclass(eq=False)
class ParameterUncertainty:
    """Standard deviation of every identified parameter, honest about the gauge.

    Attributes
    ----------
    names : tuple of str
        Parameter names (:class:`calibration.error_model.ParameterLayout` order).
    value : array, shape (n,)
        Identified error of each parameter against the starting model (mm, rad).
    std : array, shape (n,)
        1-sigma standard deviation (mm for translations and points, rad for the
        rotation part ``dt[3:6]`` of twists); NaN where not identifiable or fixed.
    gauge_fraction : array, shape (n,)
        Norm of the parameter's unit vector (metric coordinates) along the null space:
        0 identifiable, 1 entirely a gauge direction.
    status : list of str
        ``"identified"``, ``"not identifiable"`` (gauge_fraction > :data:`GAUGE_TOL`)
        or ``"fixed"`` (held by the method's options).
    combination_std : array, shape (rank,)
        ``sigma0 / s_k``: standard deviations of the identifiable combinations ``v_k^T y``
        (right singular vectors of ``J S Q``, in the metric coordinates ``y = dx / S``:
        mm for translations, rad / ``length_scale_mm`` for rotations).
    sigma0 : float
        Variance factor used; ``sigma0_source`` says a-priori or a-posteriori.
    rank, dof : int
        Numerical rank (after the scale convention) and residuals minus rank.
    model, scale_convention : str
        The residual model linearised and how its scale gauge is fixed.
    """

    names: tuple[str, ...]
    value: Array
    std: Array
    gauge_fraction: Array
    status: list[str]
    combination_std: Array
    sigma0: float
    sigma0_source: str
    rank: int
    dof: int
    length_scale_mm: float
    model: str
    scale_convention: str

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready (NaN sigmas as None), the form stored with a model version."""

        def num(x: float) -> float | None:
            return float(x) if np.isfinite(x) else None

        params = [
            {
                "name": n,
                "value": float(v),
                "std": num(sd),
                "status": st,
                "gauge_fraction": float(g),
            }
            for n, v, sd, st, g in zip(
                self.names, self.value, self.std, self.status, self.gauge_fraction, strict=True
            )
        ]
        return {
            "available": True,
            "model": self.model,
            "sigma0": self.sigma0,
            "sigma0_source": self.sigma0_source,
            "rank": self.rank,
            "n_parameters": len(self.names),
            "n_identified": sum(s == "identified" for s in self.status),
            "n_not_identifiable": sum(s == "not identifiable" for s in self.status),
            "dof": self.dof,
            "length_scale_mm": self.length_scale_mm,
            "scale_convention": self.scale_convention,
            "gauge_tolerance": GAUGE_TOL,
            "combination_std": [float(x) for x in self.combination_std],
            "parameters": params,
        }


@dataclass(eq=False)
class _Linear:
    """One linearised residual model at the calibrated robot (see :func:`parameter_uncertainty`)."""

    J: Array  # (m, n), residual units per parameter unit
    r: Array  # (m,)
    layout: ParameterLayout
    scale: Array  # (n,) metric: 1 for mm, L for rad
    constraint: Array | None  # (n,) exact constraint c^T dx = 0 (scale convention)
    model: str
    scale_convention: str
    sigma0: float | None  # a-priori, or None: a-posteriori
    source: str | None = None  # sigma0_source when it is neither of the above


def _distance_model(robot: Robot, q: Array, method: str, options: dict[str, Any]) -> _Linear:
    """Leg-end distance residuals ``|p_i - p_j| - a_ij`` (eqs. 5.11-5.13, 5.22), mm."""
    from calibration import linear, nonlinear

    free = method == "nonlinear" and options.get("distances", "identify") == "identify"
    revolute = bool(np.all(robot.revolute_mask))
    if free:  # the nonlinear model's 72: distances through the platform points
        layout = nonlinear.layout_for(robot, True)
        r, J = nonlinear.distance_residuals(robot, layout.zeros(), q, jacobian=True)
        assert J is not None
        r = r.reshape(-1)
        c: Array | None = None
        conv = "observed by the joints"
        opt = nonlinear._options(dict(options))
        held = nonlinear.gauge_length(robot, opt)
        if held is not None:
            # the length the solve holds (the perimeter, or options.known_length), and its
            # gradient as the solve takes it: d length / dx = -(the gauge pairs' rows of J
            # at any pose), platform-point columns only (nonlinear._Evaluator)
            ks = held[0]
            c = -J[ks].sum(axis=0)
            c[: layout.groups["platform_points"].start] = 0.0
            known = nonlinear._known_length(robot, opt)
            conv = (
                "perimeter of the leg-end polygon held"
                if known is None
                else f"known length of legs {known[0] + 1}-{known[1] + 1} held"
            )
    elif method == "nonlinear":  # nominal distances: exact, no distance parameters
        layout = nonlinear.layout_for(robot, False)
        r, J = nonlinear.distance_residuals(robot, layout.zeros(), q, jacobian=True)
        assert J is not None
        r, c, conv = r.reshape(-1), None, "nominal leg-end distances held"
    else:  # linear models (i)/(ii): 63 dyad / leg-end errors and the N ring distances
        layout = ParameterLayout.for_robot(robot, distances=True)
        p, Jp = leg_end_jacobian(robot, q, layout)  # (P, N, 3), (P, N, 3, n)
        N = robot.n_legs
        k = np.arange(N)
        d = p[:, (k + 1) % N] - p[:, k]
        dist = np.linalg.norm(d, axis=-1)
        u = d / dist[..., None]
        Jd = np.einsum("pkc,pkcn->pkn", u, Jp[:, (k + 1) % N] - Jp[:, k])
        Jd[:, k, layout.distances_slice().start + k] -= 1.0
        r = (dist - np.asarray(robot.distances, dtype=float)[None]).reshape(-1)
        J = Jd.reshape(-1, layout.n_params)
        gauge = dict(options).get("gauge", "scale")
        c = None
        if gauge == "scale" and revolute:
            c = np.zeros(layout.n_params)
            c[layout.distances_slice()] = 1.0
        conv = "sum of the leg-end distances held" if c is not None else "none (gauge='none')"
    scale = linear.metric_scale(layout, linear.length_scale(robot))
    return _Linear(J, r, layout, scale, c, "leg-end distance residuals (mm)", conv, None)


def _integrated_model(
    robot: Robot, sessions: Sequence[Session], options: dict[str, Any]
) -> _Linear:
    """The integrated model's whitened residuals (its noise model, eq. 6.1)."""
    opt = _options(dict(options), robot)
    opt.pop("validation", None)
    layout = layout_for(robot, opt["fixed"])
    lin = linearise(robot, collect(robot, sessions), layout, _sigmas(opt))
    given = any(k in options for k in _SIGMA_OPTIONS)
    return _Linear(
        lin.J,
        lin.r,
        layout,
        _metric_scale(robot, layout),
        None,
        "whitened joint and tool-pose residuals (integrated noise model)",
        "fixed by the measured tool poses",
        1.0 if given else None,
    )


def _end_effector_model(
    robot: Robot, sessions: Sequence[Session], options: dict[str, Any]
) -> _Linear:
    """The end-effector method's stacked tool-pose twists (eqs. 5.54-5.56), its weighting.

    Per pose ``Y = log(T^a_{B0,E} T_{B0,E}^-1)^vee`` (mm, rad) with the Jacobian
    ``[I, Ad(T_{B0,A})]`` of ``(dt_{B0,B}, dt_{A,E})`` (eq. 5.55), rows divided by
    ``sigma_position_mm`` / ``sigma_orientation_rad`` when the options give them (then
    ``sigma0 = 1``), as :func:`calibration.end_effector.identify` weights them. A
    rank-deficient system is refused as the method refuses it (``_solve``).
    """
    from calibration import end_effector as ee

    opt = ee._options(dict(options))
    T_ba, T_meas, _ = ee.collect(robot, sessions)
    T_wa = robot.T_world_base @ T_ba  # T_{B0,A}, (P, 4, 4)
    Y = ee._log_fast(T_meas @ se3.inv(T_wa @ robot.T_platform_tool))  # eq. 5.54, (P, 6)
    J = np.zeros((Y.shape[0], 6, 12))
    J[:, :, :6] = np.eye(6)
    J[:, :, 6:] = se3.adjoint(T_wa)  # eq. 5.55
    w = ee._weights(opt)
    ee._solve(J, Y, w, float(opt["rank_tol"]))  # the method's refusal of too few orientations
    layout = ParameterLayout.for_robot(
        robot, dyads=False, leg_ends=False, world_base=True, platform_tool=True
    )
    lin = _Linear(
        (J if w is None else J * w[None, :, None]).reshape(-1, 12),
        (Y if w is None else Y * w[None, :]).reshape(-1),
        layout,
        _metric_scale(robot, layout),
        None,
        "tool-pose twist residuals of eq. 5.54 (mm, rad; rows / sigma)",
        "fixed by the measured tool poses",
        1.0,
    )
    if w is None:
        _unweighted_sandwich(lin, np.tile(np.arange(6) < 3, Y.shape[0]))
    return lin


def _unweighted_sandwich(lin: _Linear, position_rows: NDArray[np.bool_]) -> None:
    """Make ``lin`` describe the unweighted estimate of eq. 5.57 under unequal row noise.

    ``X = (J^T J)^-1 J^T Y`` mixes mm and rad rows, so its covariance is the sandwich
    ``(J^T J)^-1 J^T Sigma J (J^T J)^-1`` with ``Sigma = diag(sigma_v^2, sigma_w^2)`` per
    twist component, not ``sigma0^2 (J^T J)^-1`` with one sigma0 (that one is wrong by the
    ratio of the mm and rad noise: 50- to 80-fold on the rotations of T_{B0,B} at 0.05 mm
    / 1e-4 rad). ``sigma_v^2, sigma_w^2`` are the unbiased a-posteriori estimates from the
    residuals of the two row groups: with the residual projector ``M = I - Q Q^T``,
    ``E[r_g^T r_g] = sum_h sigma_h^2 tr(D_g M D_h M)``, ``tr(D_g M D_h M) = delta_gh (m_g
    - 2 tr G_g) + tr(G_g G_h)``, ``G_g = Q^T D_g Q`` (12 x 12). ``lin.J`` becomes the
    equivalent ``B = (J^T Sigma' J)^(-1/2) J^T J`` (``(B^T B)^-1`` is the sandwich over
    ``sigma0^2``, ``Sigma' = Sigma / sigma0^2``, ``sigma0`` the larger sigma).
    ``position_rows`` (m,) marks the v rows (mm).
    """
    J, r = lin.J, lin.r
    Q = np.linalg.qr(J)[0]  # (m, 12)
    groups = [position_rows, ~position_rows]
    G = [Q[g].T @ Q[g] for g in groups]
    A = np.array([[np.trace(Gg @ Gh) for Gh in G] for Gg in G])
    A += np.diag([g.sum() - 2.0 * np.trace(Gg) for g, Gg in zip(groups, G, strict=True)])
    var = np.clip(np.linalg.solve(A, [r[g] @ r[g] for g in groups]), 0.0, None)
    s0 = float(np.sqrt(var.max()))
    rel = var / s0**2 if s0 > 0 else np.ones(2)
    rel = np.maximum(rel, 1e-12)  # a noise-free group: floor, keeps J^T Sigma' J invertible
    d = np.where(position_rows, rel[0], rel[1])
    JtJ = J.T @ J
    ev, U = np.linalg.eigh(J.T @ (J * d[:, None]))
    lin.J = (U / np.sqrt(ev)[None, :]) @ U.T @ JtJ
    lin.sigma0 = s0
    lin.model = "tool-pose twist residuals of eq. 5.54 (mm, rad; unweighted, eq. 5.57)"
    lin.source = (
        f"a-posteriori per row group: {np.sqrt(var[0]):.3g} mm, {np.sqrt(var[1]):.3g} rad "
        "(sandwich covariance of the unweighted estimate)"
    )


def _sigmas_of(lin: _Linear, values: Array, rtol: float) -> ParameterUncertainty:
    """SVD of the metric-scaled Jacobian on the constraint's complement; see the caller."""
    active = np.asarray(lin.layout.active, dtype=bool)
    n = lin.layout.n_params
    A = lin.J * lin.scale[None, :]
    A[:, ~active] = 0.0
    # orthonormal basis Q of the allowed steps: active, and c^T S y = 0 (the scale convention)
    rows = [np.eye(n)[~active]]
    if lin.constraint is not None:
        rows.append((lin.constraint * lin.scale)[None])
    B = np.concatenate(rows) if any(x.size for x in rows) else np.zeros((0, n))
    if B.shape[0]:
        _, sb, Vb = np.linalg.svd(B, full_matrices=True)
        nb = int(np.count_nonzero(sb > 1e-12 * max(sb[0], 1.0)))
        Q = Vb[nb:].T
    else:
        Q = np.eye(n)
    AQ = A @ Q
    if AQ.shape[0] < AQ.shape[1]:  # fewer residuals than parameters: pad, for the whole V
        AQ = np.concatenate([AQ, np.zeros((AQ.shape[1] - AQ.shape[0], AQ.shape[1]))])
    _, s, Vt = np.linalg.svd(AQ, full_matrices=False)  # never the (m, m) U
    if s.size == 0 or s[0] <= 0:
        raise CalibrationError("the Jacobian is zero: nothing is identifiable", field="sessions")
    # the rank is decided on unit columns (as calibration.gauge.solve_step does): mm and
    # rad columns differ by the lever arms, which would eat the relative threshold
    norms = np.linalg.norm(AQ, axis=0)
    s_e = np.linalg.svd(AQ / np.where(norms > 0, norms, 1.0)[None], compute_uv=False)
    rank = int(np.count_nonzero(s_e > rtol * s_e[0]))
    V = Q @ Vt[:rank].T  # identifiable directions (metric coordinates)
    Nul = Q @ Vt[rank:].T  # gauge directions allowed by the constraints
    dof = max(lin.r.size - rank, 1)
    s0 = float(np.sqrt(lin.r @ lin.r / dof)) if lin.sigma0 is None else float(lin.sigma0)
    var_y = np.einsum("ik,k->i", V**2, 1.0 / s[:rank] ** 2)
    g = np.linalg.norm(Nul, axis=1) if Nul.size else np.zeros(n)
    ident = active & (g <= GAUGE_TOL)
    std = np.where(ident, s0 * lin.scale * np.sqrt(var_y), np.nan)
    status = [
        "fixed" if not a else ("identified" if i else "not identifiable")
        for a, i in zip(active, ident, strict=True)
    ]
    return ParameterUncertainty(
        names=tuple(lin.layout.names),
        value=np.asarray(values, dtype=float),
        std=std,
        gauge_fraction=np.where(active, g, 0.0),
        status=status,
        combination_std=s0 / s[:rank],
        sigma0=s0,
        sigma0_source=lin.source
        or (
            "a-priori (the given noise levels)"
            if lin.sigma0 is not None
            else "a-posteriori: sqrt(r^T r / (m - rank))"
        ),
        rank=rank,
        dof=dof,
        length_scale_mm=float(np.max(lin.scale)),
        model=lin.model,
        scale_convention=lin.scale_convention,
    )


def parameter_uncertainty(
    start: Robot,
    calibrated: Robot,
    sessions: Sequence[Session],
    method: str,
    options: dict[str, Any] | None = None,
    outliers: Sequence[int] = (),
) -> ParameterUncertainty:
    """Standard deviations of the parameters a calibration identified.

    The method's residuals are linearised at the calibrated model, ``r(dx) ~ r + J dx``
    on the poses it kept (``outliers`` left out), and the least-squares estimate has the
    Gauss-Markov covariance ``Cov = sigma0^2 S (S J^T J S)^+ S`` (``S`` the metric:
    1 for mm, the length scale for rad), the pseudo-inverse truncated to the numerical
    rank (relative threshold :data:`calibration.gauge.RANK_RTOL`) and taken on the
    steps that keep the method's scale convention (the perimeter of the leg-end
    polygon, an exact constraint ``c^T dx = 0``) and its fixed parameters.

    - self-calibration (``linear-distance``, ``linear-residue``, ``nonlinear``): the
      leg-end distance residuals of eqs. 5.11-5.13 (linear model (i), eq. 5.22: 66
      parameters on the thesis robot with the ring distances; the nonlinear model's 72
      with the platform points). No measurement sigma enters these methods, so
      ``sigma0^2 = r^T r / (m - rank)`` (a-posteriori: the residual-based estimate of
      the distance noise, mm). For ``linear-residue`` this is the distance model's
      covariance on the same data, not that of its residue objective (rad).
    - ``integrated``: its whitened residuals (noise model of eq. 6.1, :func:`covariance`);
      ``sigma0 = 1`` when the options give a noise level ``sigma_*``, else a-posteriori.

    Gauge: a parameter whose unit vector has a component above :data:`GAUGE_TOL` along
    the remaining null space (rigid motions of the base / platform, per dyad the
    motions commuting with its joint) is ``"not identifiable"``: its value is a
    convention of the solver and any sigma would be meaningless (the minimum-norm one
    is near 0). ``combination_std`` gives the sigmas of the identifiable combinations.

    Parameters
    ----------
    start : Robot
        The model the calibration started from (values are errors against it).
    calibrated : Robot
        The result (the linearisation point).
    sessions : list of Session
        The calibration sessions, in the order the method concatenated them.
    method : str
    options : dict
        The method's options (``gauge``, ``distances``, ``sigma_*``, ``fixed``).
    outliers : list of int
        Indices of the concatenated poses the method left out.

    Raises
    ------
    CalibrationError
        For a method without a residual model here (``end-effector``), or degenerate data.
    """
    from calibration import checks
    from calibration.error_model import identified_errors

    opt = dict(options or {})
    opt.pop("validation", None)
    with single_threaded_blas():
        if method in _SELF_CALIBRATION:
            q = checks.joint_values(calibrated, sessions, "sessions")
            keep = np.setdiff1d(np.arange(q.shape[0]), np.asarray(list(outliers), dtype=int))
            lin = _distance_model(calibrated, q[keep], method, opt)
        elif method == "integrated":
            kept = _without_outliers(sessions, outliers)
            lin = _integrated_model(calibrated, kept, opt)
        elif method == "end-effector":
            kept = _without_outliers(sessions, outliers)
            lin = _end_effector_model(calibrated, kept, opt)
        else:
            raise CalibrationError(
                f"no per-parameter uncertainty for method {method!r} (only "
                f"{', '.join((*_SELF_CALIBRATION, 'integrated', 'end-effector'))})",
                field="method",
            )
        values = lin.layout.pack(identified_errors(calibrated, start))
        return _sigmas_of(lin, values, float(opt.get("rank_rtol", RANK_RTOL)))


def _without_outliers(sessions: Sequence[Session], outliers: Sequence[int]) -> list[Session]:
    """The sessions without the poses ``outliers`` (indices into their concatenation)."""
    drop = set(int(i) for i in outliers)
    out, k0 = [], 0
    for s in sessions:
        n = s.q.shape[0]
        keep = np.array([k0 + k not in drop for k in range(n)], dtype=bool)
        k0 += n
        if keep.all():
            out.append(s)
        elif keep.any():
            out.append(s.subset(np.flatnonzero(keep)))
    return out
