"""The two linear self-calibration models (sections 5.4 and 5.5).

``linear-distance`` -- linear model (i), leg-end distance error (eqs.
5.16-5.34, Fig. 5.4). All joint values are measured (actuated: commanded,
passive: encoders). With the current model the leg ends p_i are computed
from the readings; the residual is ``y_k = a_k - |p_{k+1} - p_k|`` for the
ring of N leg-end distances (1-2, 2-3, ..., N-1); linearised in the 63
dyad / leg-end errors and the N distances (66 parameters on the thesis
robot):

    y_k = u_k^T (J_{k+1} t_{k+1} - J_k t_k) - da_k,   u_k = (p_{k+1}-p_k)/|.|

(eqs. 5.22, 5.24-5.30; ``J_i`` as in :func:`calibration.error_model.leg_end_jacobian`).

``linear-residue`` -- linear model (ii), passive joint residue (eqs.
5.35-5.49, Fig. 5.5). The passive angles are *predicted* from the actuated
values through the closed-loop constraints ``|p_{k+1}-p_k| = a_k`` (batched
Newton, :func:`predict_passive`), and the residue ``dq = q_measured -
q_predicted`` (rad) is linearised in the 66 parameters by the implicit
function theorem: with ``G_q = d g / d q_passive`` (eq. 5.41's ``J_q`` terms)
and ``G_x = d g / d x`` (the model (i) rows),

    dq ~= K dx,   K = -G_q^+ G_x.

The thesis writes the same equations multiplied by ``G_q`` (``J_q dq = J t``,
eq. 5.44), i.e. weighted in mm; here the least-squares problem is posed in
the measured quantity (rad), which is what the encoder noise is specified
in.

Both iterate per Figs. 5.4 / 5.5: solve (gauge-fixed SVD step, see
:mod:`calibration.gauge`, Levenberg-Marquardt damped with backtracking),
update ``T0 <- exp(hat(dt)) T0``, ``p' <- p' + dp``, ``a <- a + da`` (eqs.
5.33 / 5.48), recompute, until the stopping rule:

* the step is below ``xtol`` in the parameter metric (``max |dx_k / scale_k|
  <= xtol``, mm and rad x L), or the tracked metric changed by less than
  ``ftol`` relatively between two iterations (the noise floor, Fig. 6.5b),
  confirmed by the Gauss-Newton step's predicted decrease (below ``gtol``);
  or the metric is below ``atol``: ``status = "converged"``;
* ``status = "max_iterations"`` after ``max_iterations`` steps, ``"stalled"``
  when no step decreases the cost (see "Stopping and status" below).

Gauge (see :mod:`calibration.gauge`): steps are minimum-norm in the metric
(mm, rad x L with L the median link length, :func:`step_metric`) so they have no component along
the unobservable directions (rigid base motion, slides / turns along joint
axes); when every joint is revolute, the global scale is fixed by keeping
``sum(a_i)`` -- the perimeter of the leg-end polygon -- at its starting value
(constraint ``sum(da_i) = 0`` on every step). ``gauge="none"`` drops that
constraint (for demonstrations: model (i) then shrinks the robot and the
geometry guard refuses the result).

Where the models cannot represent the robot (refused, ``field="robot"``):

* ``linear-distance`` with N > 3 legs. Model (i) constrains the N ring
  distances ``|p_{k+1} - p_k| = a_k``; N points in space are held rigid by
  3N - 6 independent distances, so for N > 3 the ring leaves the leg-end
  polygon 2N - 6 degrees of freedom (N = 4: the quadrilateral folds about a
  diagonal). The identified ring is satisfied by platforms that are not the
  robot's, and the forward kinematics of the result is not defined.
* ``linear-residue`` with more passive joints than ring constraints,
  ``n_p > N`` (every random robot of 4-6 legs of :mod:`calibration.families`:
  ``n_p = 3N - 6 > N``). The prediction solves ``g(q_p) = 0``, N equations
  for ``n_p`` unknowns per pose; ``G_q`` is N x ``n_p``, of rank at most N,
  so ``n_p - N`` passive angles are not determined by the actuated ones.
* ``linear-residue`` without passive joints (no residue to measure).

Stopping and status (``diagnostics["status"]``, ``stop_reason``, ``message``):
``converged`` only when the metric is below ``atol``, or the step is below
``xtol`` / the metric changed by less than ``ftol`` *and* the undamped
Gauss-Newton step at the last point promises less than ``gtol`` relative
decrease of the cost (or a change of the residuals at round-off level);
``max_iterations``; ``stalled`` when no damped step decreases the cost (the
model is then the last accepted one). ``linear-residue`` that does not
converge from the starting robot is restarted from the ``linear-distance``
estimate (``options.start = "auto"``, :func:`_restart_from_distance`;
``diagnostics["start"]`` says so).

Outliers: per-pose residual (rms over the pose's equations, mm or rad);
poses above ``median + k * 1.4826 * MAD`` (and above a floor) are left out of
each step of the first convergence, then flagged on all poses after
convergence, left out, and the model re-converged from where it is, until
the flagged set is stable (``robust=True`` by default).

The inner loop (leg chains, loop-closure Jacobians, passive prediction) is
written here on arrays (:class:`_Model`, :func:`_loop_terms`) rather than
through :mod:`calibration.error_model`, whose general (P, N, 3, n) Jacobians
it reproduces (tested) at a fraction of the cost; parameter layout, update
and identified errors are those of :mod:`calibration.error_model`.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from calibration import api, checks
from calibration import gauge as gg
from calibration.api import CalibrationError, CalibrationResult, ProgressCallback, ProgressEvent
from calibration.error_model import ParameterLayout, identified_errors
from calibration.session import Session
from kinematics import se3
from kinematics.robot import Robot, with_T0
from kinematics.se3 import Array

Index = NDArray[np.intp]
Mask = NDArray[np.bool_]

METRIC_DISTANCE = "mean_leg_end_distance_error_mm"
METRIC_RESIDUE = "rms_passive_residue_rad"

#: Largest accepted gradient component outside the cached observable subspace after
#: a step, relative to the gradient before it (see :meth:`_Engine._solve`).
_SUBSPACE_GRAD_RTOL = 1e-3

#: Residuals and residual changes below these (mm, rad) are round-off (residuals of
#: ideal data at the solution: ~5e-13 mm, ~3e-15 rad on the section 6.1 robot): a
#: Gauss-Newton step promising no more is no evidence of an unfinished iteration, and
#: no step lowering a metric this small is no stall.
_ROUNDOFF = {"linear-distance": 1e-11, "linear-residue": 1e-13}

#: Rejected steps (each with 10x the damping) before an iteration counts as stalled.
_MAX_REJECTIONS = 8

_DEFAULTS: dict[str, Any] = {
    "max_iterations": 30,
    "xtol": 1e-9,
    "ftol": 1e-3,
    "gtol": 1e-4,
    "atol": 1e-13,
    "rank_rtol": gg.RANK_RTOL,
    "length_scale": None,
    "gauge": "scale",
    "robust": True,
    "outlier_k": 5.0,
    "outlier_floor": None,
    "max_outlier_fraction": 0.25,
    "max_outlier_rounds": 5,
    "max_scale_drift": 0.05,
    "min_length_ratio": 0.5,
    "fk_tol": 1e-11,
    "fk_max_iter": 15,
    "damping": 1e-2,
    "passive_update": "one-step",
    "start": "auto",  # linear-residue: "auto" restarts from linear-distance if not converged
    "validation": None,  # optional list of Session for held-out metrics
}


# ----------------------------------------------------------------- helpers
def checked_options(options: dict[str, Any]) -> dict[str, Any]:
    """The linear methods' options merged onto their defaults and checked.

    Raises
    ------
    CalibrationError
        Naming ``options.<key>`` for an unknown key or a bad value.
    """
    out = checks.merge_options(options, _DEFAULTS)
    for key in ("max_iterations", "max_outlier_rounds", "fk_max_iter"):
        checks.positive_int(out, key)
    for key in (
        "xtol",
        "ftol",
        "gtol",
        "atol",
        "rank_rtol",
        "outlier_k",
        "max_outlier_fraction",
        "max_scale_drift",
        "min_length_ratio",
        "fk_tol",
        "damping",
    ):
        v = out[key]
        if isinstance(v, bool) or not isinstance(v, int | float) or not np.isfinite(v) or v < 0:
            raise CalibrationError(
                f"must be a finite number >= 0, got {v!r}", field=f"options.{key}"
            )
    for key in ("length_scale", "outlier_floor"):
        v = out[key]
        if v is not None and (
            isinstance(v, bool) or not isinstance(v, int | float) or not np.isfinite(v) or v <= 0
        ):
            raise CalibrationError(f"must be a number > 0, got {v!r}", field=f"options.{key}")
    if out["gauge"] not in ("scale", "none"):
        raise CalibrationError(
            f"must be 'scale' or 'none', got {out['gauge']!r}", field="options.gauge"
        )
    if out["start"] not in ("auto", "nominal"):
        raise CalibrationError(
            f"must be 'auto' or 'nominal', got {out['start']!r}", field="options.start"
        )
    if out["passive_update"] not in ("one-step", "newton"):
        raise CalibrationError(
            f"must be 'one-step' or 'newton', got {out['passive_update']!r}",
            field="options.passive_update",
        )
    if not isinstance(out["robust"], bool):
        raise CalibrationError(f"must be true or false, got {out['robust']!r}", "options.robust")
    return out


def gather_joint_values(robot: Robot, sessions: Sequence[Session]) -> Array:
    """Concatenate and validate the sessions' joint readings -> (P, n_joints).

    Raises
    ------
    CalibrationError
        Naming ``sessions[s].joint_values`` (wrong joint count) or
        ``sessions[s].joint_values[k]`` (pose k has NaN/inf).
    """
    return checks.joint_values(robot, sessions, style="pose-in-field")


def length_scale(robot: Robot) -> float:
    """Median link length (|T0 translation|, |p'|), mm: the rad -> mm metric factor L."""
    lengths = [float(np.linalg.norm(d.T0[:3, 3])) for leg in robot.legs for d in leg.dyads]
    lengths += [float(np.linalg.norm(leg.leg_end)) for leg in robot.legs]
    pos = [x for x in lengths if x > 1e-6]
    return float(np.median(pos)) if pos else 1.0


def _rotation_entries(layout: ParameterLayout) -> Mask:
    """True for the rad entries of ``layout`` (the w part of each dyad's dt)."""
    rot = np.zeros(layout.n_params, dtype=bool)
    for i, n in enumerate(layout.leg_sizes):
        for j in range(n):
            s = layout.dyad_slice(i, j)
            rot[s.start + 3 : s.stop] = True
    return rot


def metric_scale(layout: ParameterLayout, L: float) -> Array:
    """Per-parameter metric: 1 for mm entries, L for rad entries (the w part of each dt).

    Kept for :mod:`calibration.nonlinear` and :mod:`calibration.uncertainty`; as a
    :class:`calibration.gauge.Gauge` scale it weighs rotations as rad / L, not
    rad x L (see :func:`step_metric`, which the linear models use).
    """
    return np.where(_rotation_entries(layout), L, 1.0)


def step_metric(layout: ParameterLayout, L: float) -> Array:
    """The gauge metric of the linear models' steps: 1 for mm entries, 1/L for rad entries.

    :class:`calibration.gauge.Gauge` measures parameter k in units of
    ``scale[k]`` (gauge coordinates ``z = dx / scale``) and takes the step of
    least ``||z||`` among the least-squares solutions. For a rotation to weigh
    like the displacement it causes at the lever arm L (rad x L comparable
    to mm), its unit must be 1/L rad: ``z = w L``.

    :func:`metric_scale` (``scale = L`` for rad) weighs a rotation L^2 times
    less than that instead (~7e4 on a 270 mm robot), so the least-norm step
    bought its null-space part (the slides and turns of the frames along the
    joint axes, exact only to first order) with rotations of up to 1.7 rad:
    on random robots with prismatic legs (three translation null directions
    per slide) the first Gauss-Newton step multiplied the residual by 30,
    Levenberg-Marquardt then crawled, and ``linear-distance`` stopped at 10 mm
    on ideal data (seed 29 of the random-robot study); with this metric the
    same iteration reaches 1e-12 mm in 5 steps.
    """
    return np.where(_rotation_entries(layout), 1.0 / L, 1.0)


def _ring(n: int) -> Index:
    return (np.arange(n) + 1) % n


class _Model:
    """The parameters being identified, as arrays, with the fixed twist constants.

    The inner loop of both models evaluates leg chains hundreds of times; this
    avoids rebuilding :class:`Robot` objects and uses the closed-form
    exponential of a unit twist (``R = I + sin q W + (1 - cos q) W^2``,
    ``p = (I - R)(w x v) + w w^T v q``; prismatic ``p = v q``), eq. 4.5, for
    all joints of all legs in one batched evaluation.
    """

    def __init__(self, robot: Robot) -> None:
        self.template = robot
        self.n_legs = robot.n_legs
        self.sizes = tuple(robot.leg_sizes)
        self.uniform = len(set(self.sizes)) == 1
        self.passive_mask = robot.passive_mask
        self.offsets = np.concatenate([[0], np.cumsum(self.sizes)]).astype(int)
        self.T0 = np.concatenate([np.array(leg.T0s) for leg in robot.legs])  # (n_j, 4, 4)
        self.leg_end = np.stack([np.asarray(leg.leg_end, dtype=float) for leg in robot.legs])
        self.a = np.asarray(robot.distances, dtype=float).copy()
        S = np.concatenate([np.array(leg.twists) for leg in robot.legs])  # (n_j, 6)
        self.twists = S
        v, w = S[:, :3], S[:, 3:]
        nw = np.linalg.norm(w, axis=1)
        self.rev = nw > 0.5
        self.unit = bool(np.all(np.abs(nw[self.rev] - 1.0) < 1e-12))
        self.W = se3.hat3(w)
        self.W2 = self.W @ self.W
        self.wxv = np.cross(w, v)
        self.wwv = np.sum(w * v, axis=1)[:, None] * w
        self.v = v
        # revolute axes off the frame origin (v != 0) need the translation term
        self.offset_axes = bool(np.any(np.abs(self.wxv[self.rev]) > 0))
        # passive joints: (leg, flat joint index), in flat order
        self.passive = [
            (i, int(k))
            for i in range(self.n_legs)
            for k in range(*self._bounds(i))
            if self.passive_mask[k]
        ]
        # the same, as index arrays for _state_gq: leg, joint within the leg, twist
        self.passive_leg = np.array([i for i, _ in self.passive], dtype=np.intp)
        self.passive_loc = np.array([k - self.offsets[i] for i, k in self.passive], dtype=np.intp)
        self.passive_twists = self.twists[[k for _, k in self.passive]]  # (n_p, 6)

    def _bounds(self, i: int) -> tuple[int, int]:
        return int(self.offsets[i]), int(self.offsets[i + 1])

    def local(self, q: Array, cols: Index | None = None) -> Array:
        """exp(hat(s_ij) q_ij) for every joint: (P, n_joints) -> (P, n_joints, 4, 4) (eq. 4.5).

        ``cols``: only these joints (flat indices; ``q`` then has their columns only).
        """
        sel: Index | slice = slice(None) if cols is None else cols
        rev, v = self.rev[sel], self.v[sel]
        if not self.unit:
            return se3.exp(self.twists[sel] * q[..., None])
        P, n = q.shape
        E = np.zeros((P, n, 4, 4))
        E[..., 3, 3] = 1.0
        qr = np.where(rev, q, 0.0)
        R = (
            np.eye(3)
            + np.sin(qr)[..., None, None] * self.W[sel]
            + (1.0 - np.cos(qr))[..., None, None] * self.W2[sel]
        )
        E[..., :3, :3] = R
        # revolute: (I - R)(w x v) + w (w . v) q; prismatic: v q
        if self.offset_axes:
            wxv = self.wxv[sel]
            t = wxv - (R @ wxv[:, :, None])[..., 0] + self.wwv[sel] * qr[..., None]
            E[..., :3, 3] = np.where(rev[:, None], t, v * q[..., None])
        elif not np.all(self.rev):
            E[..., :3, 3] = np.where(rev[:, None], 0.0, v * q[..., None])
        return E

    def chains(self, q: Array) -> list[Array]:
        """Frames T_{B,ij}(q) per leg, (P, n_i, 4, 4) each (eq. 4.7)."""
        if self.uniform:
            acc = self.uniform_chains(q)
            return [acc[:, i] for i in range(self.n_legs)]
        local = self.T0 @ self.local(q)  # (P, n_joints, 4, 4)
        out = []
        for i in range(self.n_legs):
            lo, hi = self._bounds(i)
            Li = local[:, lo:hi]
            acc = np.empty_like(Li)
            acc[:, 0] = Li[:, 0]
            for j in range(1, hi - lo):
                acc[:, j] = acc[:, j - 1] @ Li[:, j]
            out.append(acc)
        return out

    def uniform_chains(self, q: Array, E: Array | None = None) -> Array:
        """All frames T_{B,ij}(q) as one (P, N, n, 4, 4) array (every leg has n dyads).

        ``E`` = :meth:`local` (q) when already known: it depends on the joint
        values and the (fixed) twists only, not on the identified T0.
        """
        local = self.T0 @ (self.local(q) if E is None else E)  # (P, n_joints, 4, 4)
        n = self.sizes[0]
        acc = local.reshape(q.shape[0], self.n_legs, n, 4, 4)
        # in place: frame j needs the product up to j-1 and the local frame j only
        for j in range(1, n):
            acc[:, :, j] = acc[:, :, j - 1] @ acc[:, :, j]
        return acc

    def apply(self, dx: Array, layout: ParameterLayout) -> None:
        """Eqs. 5.33 / 5.48: T0 <- exp(hat(dt)) T0, p' <- p' + dp', a <- a + da (in place)."""
        s0 = layout.dyad_slice(0, 0).start
        n_dy = self.T0.shape[0]
        self.T0 = se3.exp(dx[s0 : s0 + 6 * n_dy].reshape(n_dy, 6)) @ self.T0
        ls = layout.leg_end_slice(0).start
        self.leg_end = self.leg_end + dx[ls : ls + 3 * self.n_legs].reshape(self.n_legs, 3)
        self.a = self.a + dx[layout.distances_slice()]

    def to_robot(self) -> Robot:
        """The model as a :class:`Robot` (leg_end_distances = the identified a)."""
        rob = with_T0(self.template, [self.T0[slice(*self._bounds(i))] for i in range(self.n_legs)])
        legs = tuple(
            replace(leg, leg_end=np.array(self.leg_end[i])) for i, leg in enumerate(rob.legs)
        )
        return rob.replace(legs=legs, leg_end_distances=np.array(self.a))


def _as_model(robot: Robot | _Model) -> _Model:
    return robot if isinstance(robot, _Model) else _Model(robot)


_NEXT, _PREV = np.array([1, 2, 0]), np.array([2, 0, 1])


def _cross(a: Array, b: Array) -> Array:
    """Broadcasting cross product over the last axis (np.cross without its axis juggling).

    Component c is ``a[c+1] b[c+2] - a[c+2] b[c+1]`` (indices mod 3), in four
    gathers and three array operations (the arrays are small: call count is the cost).
    """
    return np.asarray(a[..., _NEXT] * b[..., _PREV] - a[..., _PREV] * b[..., _NEXT])


@dataclass
class _LoopState:
    """Leg chains and ring geometry of :func:`_loop_terms` at one set of joint values.

    Kept so that the Jacobian rows can be built later from the same evaluation
    (only when a step is actually taken) and for a subset of the poses (the
    re-solve after outliers are flagged starts at the model just evaluated).
    """

    chains: list[Array]  # (P, n_i, 4, 4) per leg
    C: Array | None  # (P, N, n, 4, 4) when every leg has n dyads
    R_end: Array  # (P, N, 3, 3)
    p: Array  # (P, N, 3) leg ends
    U: Array  # (P, N, 2, 3): -u_i, +u_{i-1}
    y: Array  # (P, N) a_k - |p_{k+1} - p_k|

    def take(self, sel: Index | slice) -> _LoopState:
        """The state of the poses ``sel`` (positions in this state's batch)."""
        return _LoopState(
            chains=[c[sel] for c in self.chains],
            C=None if self.C is None else self.C[sel],
            R_end=self.R_end[sel],
            p=self.p[sel],
            U=self.U[sel],
            y=self.y[sel],
        )


def _loop_state(model: _Model, q: Array, E: Array | None = None) -> _LoopState:
    """Chains, leg ends, unit vectors and residuals y of the leg-end ring at ``q``.

    ``E``: the joint exponentials ``model.local(q)`` if known (uniform legs only).
    """
    N = model.n_legs
    if model.uniform:
        C: Array | None = model.uniform_chains(q, E)  # (P, N, n, 4, 4)
        assert C is not None
        chains = [C[:, i] for i in range(N)]
        ends = C[:, :, -1]  # (P, N, 4, 4)
    else:
        C = None
        chains = model.chains(q)
        ends = np.stack([c[:, -1] for c in chains], axis=1)
    R_end = ends[..., :3, :3]
    p = (R_end @ model.leg_end[:, :, None])[..., 0] + ends[..., :3, 3]
    nxt = _ring(N)
    prv = (np.arange(N) - 1) % N
    d = p[:, nxt] - p
    dist = np.sqrt((d * d).sum(axis=-1))
    u = d / dist[..., None]
    y = model.a[None, :] - dist
    # leg i enters distance i with -u_i and distance i-1 with +u_{i-1}
    U = np.stack([-u, u[:, prv]], axis=2)  # (P, N, 2, 3)
    return _LoopState(chains, C, R_end, p, U, y)


def _state_rows(
    model: _Model, st: _LoopState, layout: ParameterLayout, out: Array | None = None
) -> Array:
    """``G_x`` (P, N, n) of :func:`_loop_terms` from an evaluated state (eqs. 5.22-5.30).

    ``out``: a (P, N, n) buffer to fill (overwritten) instead of a new array.
    """
    N = model.n_legs
    chains, C, R_end, p, U = st.chains, st.C, st.R_end, st.p, st.U
    P = p.shape[0]
    prv = (np.arange(N) - 1) % N
    if out is not None and out.shape == (P, N, layout.n_params):
        rows = out
        rows.fill(0.0)
    else:
        rows = np.zeros((P, N, layout.n_params))
    ls = layout.leg_end_slice(0).start
    dp = U @ R_end  # (P, N, 2, 3)
    for i in range(N):  # leg end i: +dp in distance i, and in distance i-1
        cols = slice(ls + 3 * i, ls + 3 * i + 3)
        rows[:, i, cols] = dp[:, i, 0]
        rows[:, prv[i], cols] += dp[:, i, 1]
    eye = np.eye(3)
    if C is not None:
        n = C.shape[2]
        # row of dyad j (error in the frame before it, R, o): u^T R v + u^T hat(o - p) R w
        # = (R^T u) . v + (R^T (u x (o - p))) . w -- one 3x3 @ 3x4 product per dyad
        lever = np.empty((P, N, n, 3))
        lever[:, :, 0] = -p
        np.subtract(C[:, :, :-1, :3, 3], p[:, :, None, :], out=lever[:, :, 1:])
        V = np.empty((P, N, n, 3, 4))
        Ub = np.swapaxes(U, -1, -2)[:, :, None]  # (P, N, 1, comp, s)
        V[..., :2] = Ub
        # V[..., c, 2 + s] = (u_s x lever)_c, written per component (no np.cross copies)
        lv = lever[..., None]  # (P, N, n, comp, 1)
        for comp, (ia, ib) in enumerate(((1, 2), (2, 0), (0, 1))):
            np.subtract(
                Ub[..., ia, :] * lv[..., ib, :],
                Ub[..., ib, :] * lv[..., ia, :],
                out=V[..., comp, 2:],
            )
        X = V  # frame B before the first dyad: R = I
        X[:, :, 1:] = np.swapaxes(C[:, :, :-1, :3, :3], -1, -2) @ V[:, :, 1:]
        # (P, N, n, comp, kind, s) -> per s a (P, N, n, kind, comp) view: the dyad-major
        # (v, w) columns of leg i, written into rows without an intermediate copy
        blk = X.reshape(P, N, n, 3, 2, 2).transpose(0, 1, 5, 2, 4, 3)
        s0 = layout.dyad_slice(0, 0).start
        for i in range(N):
            cols = slice(s0 + 6 * n * i, s0 + 6 * n * (i + 1))
            own, prev = rows[:, i, cols], rows[:, prv[i], cols]
            own.shape = prev.shape = (P, n, 2, 3)  # views (raises rather than copy)
            own[...] = blk[:, i, 0]
            prev += blk[:, i, 1]
    else:
        for i, c in enumerate(chains):
            n = c.shape[1]
            Rp = np.concatenate([np.broadcast_to(eye, (P, 1, 3, 3)), c[:, :-1, :3, :3]], 1)
            op = np.concatenate([np.zeros((P, 1, 3)), c[:, :-1, :3, 3]], axis=1)
            lev = op - p[:, i, None, :]
            b = np.empty((P, 2, n, 6))
            b[..., :3] = np.einsum("psc,pjcd->psjd", U[:, i], Rp)
            b[..., 3:] = np.einsum("psjc,pjcd->psjd", _cross(U[:, i, :, None, :], lev[:, None]), Rp)
            s0 = layout.dyad_slice(i, 0).start
            b2 = b.reshape(P, 2, 6 * n)
            rows[:, i, s0 : s0 + 6 * n] += b2[:, 0]
            rows[:, prv[i], s0 : s0 + 6 * n] += b2[:, 1]
    rows[:, :, layout.distances_slice()] -= np.eye(N)[None]
    return rows


def _state_gq(model: _Model, st: _LoopState) -> Array:
    """``G_q`` (P, N, n_passive) of :func:`_loop_terms` from an evaluated state (eq. 5.41)."""
    N = model.n_legs
    chains, p, U = st.chains, st.p, st.U
    P = p.shape[0]
    prv = (np.arange(N) - 1) % N
    n_p = len(model.passive)
    Gq = np.zeros((P, N, n_p))
    if n_p:
        leg_of, loc, tw = model.passive_leg, model.passive_loc, model.passive_twists
        if st.C is not None:
            F = st.C[:, leg_of, loc]  # (P, n_p, 4, 4)
        else:
            F = np.stack([chains[i][:, j] for i, j in zip(leg_of, loc, strict=True)], axis=1)
        R, o = F[..., :3, :3], F[..., :3, 3]
        dpdq = (R @ tw[:, :3, None])[..., 0] + _cross(
            (R @ tw[:, 3:, None])[..., 0], p[:, leg_of] - o
        )  # (P, n_p, 3)
        g = (U[:, leg_of] @ dpdq[..., None])[..., 0]  # (P, n_p, 2)
        pcols = np.arange(n_p)
        Gq[:, leg_of, pcols] += g[:, :, 0]
        Gq[:, prv[leg_of], pcols] += g[:, :, 1]
    return Gq


def _loop_terms(
    model: _Model, q: Array, layout: ParameterLayout | None, passive: bool, E: Array | None = None
) -> tuple[Array, Array | None, Array | None]:
    """Loop-closure terms of the ring of leg-end distances at joint values ``q``.

    Returns ``y = a_k - |p_{k+1} - p_k|`` (P, N) mm; if ``layout`` is given,
    ``G_x = d|p_{k+1} - p_k| / dx - d a_k / dx`` (P, N, n) (eqs. 5.22-5.30:
    ``u_k^T (J_{k+1} t_{k+1} - J_k t_k) - da_k``); if ``passive``,
    ``G_q = d|p_{k+1} - p_k| / d q_passive`` (P, N, n_passive) (eq. 5.41).

    Same mathematics as :func:`calibration.error_model.leg_end_jacobian` /
    :func:`~calibration.error_model.joint_jacobian` contracted with the unit
    vectors u_k (a left-multiplied error in frame i(j-1) moves the leg end by
    ``R v + (R w) x (p - o)``; ``u^T hat(a) R = (u x a)^T R``), without the
    (P, N, 3, n) intermediate: it is the inner loop of both models. ``E``: the
    joint exponentials ``model.local(q)`` if known (uniform legs only).
    """
    st = _loop_state(model, q, E)
    rows = None if layout is None else _state_rows(model, st, layout)
    Gq = _state_gq(model, st) if passive else None
    return st.y, rows, Gq


def distance_residuals(robot: Robot | _Model, q: Array) -> Array:
    """``a_k - |p_{k+1} - p_k|`` per pose (eq. 5.30's y): (P, n_joints) -> (P, N), mm."""
    return _loop_terms(_as_model(robot), np.atleast_2d(np.asarray(q, dtype=float)), None, False)[0]


def _distance_rows(robot: Robot | _Model, q: Array, layout: ParameterLayout) -> tuple[Array, Array]:
    """Residual y (P, N) and Jacobian rows (P, N, n) of model (i) (eqs. 5.24-5.30)."""
    y, rows, _ = _loop_terms(_as_model(robot), q, layout, False)
    assert rows is not None
    return y, rows


@dataclass
class PassivePrediction:
    """Predicted passive joint values from the actuated ones (closed-loop constraints).

    Attributes
    ----------
    q : array, shape (P, n_joints)
        Actuated values as given, passive ones predicted (NaN where not converged).
    converged : bool array, shape (P,)
    residual : array, shape (P,)
        max |g_k| = max |(|p_{k+1} - p_k| - a_k)| at the end, mm.
    iterations : int
    Gx, Gq : arrays (P, N, n) and (P, N, n_passive), or None
        With a ``layout``: the loop-closure Jacobians of :func:`_loop_terms` at
        the converged prediction (NaN for poses that did not converge).
    y0 : array, shape (P, N), or None
        ``a_k - |p_{k+1} - p_k|`` at the starting values (the first evaluation),
        mm: :func:`distance_residuals` of the readings when started from them.
    """

    q: Array
    converged: Mask
    residual: Array
    iterations: int
    Gx: Array | None = None
    Gq: Array | None = None
    y0: Array | None = None


def predict_passive(
    robot: Robot | _Model,
    q: Array,
    q_passive0: Array | None = None,
    tol: float = 1e-11,
    max_iter: int = 30,
    layout: ParameterLayout | None = None,
) -> PassivePrediction:
    """Passive joint values such that every leg-end distance equals ``robot.distances``.

    Batched Gauss-Newton on ``g_k(q_p) = |p_{k+1} - p_k| - a_k = 0`` (the closed
    loops of Fig. 5.3 / eq. 5.40) over the passive joints, actuated joints fixed.
    For the thesis robot (3 legs, 3 passive joints) this is the numerical
    forward kinematics of section 4.2.1 with the leg-end triangle as platform.

    Parameters
    ----------
    robot : Robot (``robot.distances`` are the a_k)
    q : array, shape (P, n_joints)
        Joint values; the actuated entries are used.
    q_passive0 : array, shape (P, n_passive), optional
        Starting passive values (default: the passive entries of ``q``).
    tol : float
        Convergence: max |g_k| <= tol (mm) at the returned values.
    layout : ParameterLayout, optional
        Also return the parameter Jacobian ``Gx`` and ``Gq`` at the solution
        (computed in the last Newton evaluation, not in an extra one).

    Returns
    -------
    PassivePrediction

    Notes
    -----
    Not :func:`kinematics.fk.forward` (tested to agree where both converge):
    this one is warm-started from the last prediction inside the iteration,
    returns the parameter Jacobian from its last evaluation, clips steps at
    0.3 rad so that a start from the readings keeps their branch, and gives up
    on poses whose residual stalls (outliers: no nearby closure) instead of
    iterating them to ``max_iter``.
    """
    model = _as_model(robot)
    q = np.array(q, dtype=float)
    pm = model.passive_mask
    if q_passive0 is not None:
        q[:, pm] = q_passive0
    P = q.shape[0]
    active: Mask = np.ones(P, dtype=bool)
    conv: Mask = np.zeros(P, dtype=bool)
    res = np.full(P, np.inf)
    Gx_all = None if layout is None else np.full((P, model.n_legs, layout.n_params), np.nan)
    Gq_all = np.full((P, model.n_legs, int(pm.sum())), np.nan)
    have = np.zeros(P, dtype=bool)  # Jacobians stored at the final point
    # the actuated joints do not move: their exponentials once, the passive ones per step
    E_all = model.local(q) if model.uniform else None
    p_cols = np.flatnonzero(pm)
    y0: Array | None = None
    it = 0
    for it in range(1, max_iter + 1):
        idx = np.flatnonzero(active)
        if idx.size == 0:
            break
        # near the solution (quadratic convergence) the next evaluation is the last:
        # compute the parameter Jacobian with it
        want = layout is not None and bool(np.all(res[idx] < 1e-4))
        qi = q[idx]
        E = None
        if E_all is not None:
            E = E_all[idx]
            E[:, p_cols] = model.local(qi[:, p_cols], p_cols)
        y, Gx, Gp = _loop_terms(model, qi, layout if want else None, True, E)
        assert Gp is not None
        if it == 1:
            y0 = y.copy()
        prev = res[idx]
        res[idx] = np.abs(y).max(axis=1)
        done = res[idx] <= tol
        if done.any():
            conv[idx[done]] = True
            Gq_all[idx[done]] = Gp[done]
            if Gx is not None and Gx_all is not None:
                Gx_all[idx[done]] = Gx[done]
                have[idx[done]] = True
        # a pose whose residual stops shrinking has no nearby closure: give up on it
        stall = (it >= 5) & (res[idx] > 0.5 * prev) & (res[idx] > 1e3 * tol)
        step = _batched_lstsq(Gp[~done], y[~done])  # g = -y
        bad_sub = ~np.all(np.isfinite(step), axis=1)
        step[bad_sub] = 0.0
        np.clip(step, -0.3, 0.3, out=step)  # trust region: no jumps across branches
        moving = idx[~done]
        q_sub = q[moving]
        q_sub[:, pm] += step
        q[moving] = q_sub
        bad = np.zeros(idx.size, dtype=bool)
        bad[~done] = bad_sub
        active[idx[done | bad | stall]] = False
    if active.any():  # last evaluation for those still running
        idx = np.flatnonzero(active)
        y = _loop_terms(model, q[idx], None, False)[0]
        res[idx] = np.abs(y).max(axis=1)
        ok = res[idx] <= tol
        conv[idx[ok]] = True
    missing = np.flatnonzero(conv & ~have) if layout is not None else np.zeros(0, int)
    if missing.size and Gx_all is not None:
        _, Gx, Gp = _loop_terms(model, q[missing], layout, True)
        assert Gx is not None and Gp is not None
        Gx_all[missing], Gq_all[missing] = Gx, Gp
    qn = q.copy()
    qn[np.ix_(~conv, np.flatnonzero(pm))] = np.nan
    return PassivePrediction(
        q=qn, converged=conv, residual=res, iterations=it, Gx=Gx_all, Gq=Gq_all, y0=y0
    )


def _batched_lstsq(A: Array, b: Array) -> Array:
    """Solve A x = b per pose (least squares if not square): (P, m, n), (P, m) -> (P, n)."""
    m, n = A.shape[-2:]
    if m == n:
        try:  # the common case, one batched LU; a singular pose sends it the long way
            return np.asarray(np.linalg.solve(A, b[..., None])[..., 0])
        except np.linalg.LinAlgError:
            pass
        out = np.full((A.shape[0], n), np.nan)
        det_ok = np.abs(np.linalg.det(A)) > 1e-300
        if det_ok.any():
            out[det_ok] = np.linalg.solve(A[det_ok], b[det_ok][..., None])[..., 0]
        return out
    return np.einsum("pnm,pm->pn", np.linalg.pinv(A), b)


def _implicit_jacobian(Gq: Array, Gx: Array) -> Array:
    """``d q_pred / dx = -G_q^+ G_x`` (implicit function theorem on g(q_p, x) = 0):
    (P, N, n_p), (P, N, n) -> (P, n_p, n)."""
    m, n = Gq.shape[-2:]
    return np.asarray(-(np.linalg.solve(Gq, Gx) if m == n else np.linalg.pinv(Gq) @ Gx), float)


def _residue_rows(
    model: _Model, q_meas: Array, q_pred: Array, layout: ParameterLayout
) -> tuple[Array, Array]:
    """Residue dq = q_meas - q_pred (P, n_p) and its Jacobian K (P, n_p, n) (eqs. 5.41-5.45).

    The constraint ``g(q_p, x) = 0`` at the prediction gives ``G_q dq_p + G_x dx = 0``,
    so ``d q_pred / dx = -G_q^+ G_x`` (implicit function theorem).
    """
    pm = model.passive_mask
    _, Gx, Gq = _loop_terms(model, q_pred, layout, True)
    assert Gx is not None and Gq is not None
    return q_meas[:, pm] - q_pred[:, pm], _implicit_jacobian(Gq, Gx)


def _platform_from_distances(robot: Robot, a: Array) -> Array:
    """For N = 3: platform points forming the triangle with sides ``a``, best fitted
    (Kabsch) onto the current platform points; otherwise the current points."""
    P0 = np.asarray(robot.platform_points, dtype=float)
    if robot.n_legs != 3:
        return P0
    a01, a12, a20 = (float(x) for x in a)
    x = (a01**2 + a20**2 - a12**2) / (2 * a01)
    y2 = a20**2 - x**2
    if y2 <= 0:
        raise CalibrationError(
            f"identified leg-end distances {a.tolist()} violate the triangle inequality",
            field="robot.leg_end_distances",
        )
    T = np.array([[0.0, 0, 0], [a01, 0, 0], [x, np.sqrt(y2), 0]])
    # Kabsch: rotate/translate T onto P0
    ct, cp = T.mean(0), P0.mean(0)
    H = (T - ct).T @ (P0 - cp)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return np.asarray((T - ct) @ R.T + cp)


# ------------------------------------------------------------------ engine
@dataclass
class _Problem:
    name: str
    metric: str
    robot: Robot  # starting model, with leg_end_distances set
    nominal: Robot
    q: Array  # (P, n_joints)
    layout: ParameterLayout
    gauge: gg.Gauge
    opts: dict[str, Any]
    rows_per_pose: int
    length_scale: float  # L, mm: rad x L weighs like mm in the step metric
    q_val: Array | None = None  # held-out joint readings (options.validation)


def _setup(
    name: str, robot: Robot, sessions: Sequence[Session], options: dict[str, Any]
) -> _Problem:
    opts = checked_options(options)
    q = gather_joint_values(robot, sessions)
    val = checks.validation_sessions(opts["validation"])
    q_val = (
        None
        if val is None
        else checks.joint_values(robot, val, name="options.validation", style="pose-in-field")
    )
    start = robot.replace(leg_end_distances=np.asarray(robot.distances, dtype=float).copy())
    layout = ParameterLayout.for_robot(start, distances=True)
    L = float(opts["length_scale"] or length_scale(start))
    scale = step_metric(layout, L)
    C = None
    all_revolute = bool(np.all(start.revolute_mask))
    if opts["gauge"] == "scale" and all_revolute:
        ds = layout.distances_slice()
        C = gg.scale_constraint(layout.n_params, np.arange(ds.start, ds.stop))
    gauge = gg.Gauge.make(scale, C)
    n_p = int(start.passive_mask.sum())
    N = start.n_legs
    if name == "linear-distance" and N > 3:
        # see the module docstring, "Where the models cannot represent the robot"
        raise CalibrationError(
            f"linear-distance identifies the {N} ring distances a_i (one per neighbouring "
            f"leg pair); a rigid platform holding {N} leg ends needs 3N - 6 = {3 * N - 6} "
            f"distances, so the model leaves the leg-end polygon {2 * N - 6} degrees of "
            "freedom to flex and cannot represent the robot; use nonlinear",
            field="robot",
        )
    if name == "linear-residue":
        if n_p == 0:
            raise CalibrationError("linear-residue needs passive joints with encoders", "robot")
        if n_p > N:
            raise CalibrationError(
                f"{n_p} passive joints but only {N} leg-end distance constraints (the ring): "
                f"G_q is {N} x {n_p}, of rank <= {N}, so {n_p - N} passive angles per pose "
                "are left free and cannot be predicted from the actuated ones; use nonlinear",
                field="robot",
            )
    rows = start.n_legs if name == "linear-distance" else n_p
    n_free = gauge.Z.shape[1]
    need = int(np.ceil(n_free / rows))
    if q.shape[0] < need:
        raise CalibrationError(
            f"{q.shape[0]} poses give {q.shape[0] * rows} equations for {n_free} free "
            f"parameters; at least {need} poses are needed",
            field="sessions",
        )
    metric = METRIC_DISTANCE if name == "linear-distance" else METRIC_RESIDUE
    return _Problem(name, metric, start, robot, q, layout, gauge, opts, rows, L, q_val)


@dataclass
class _Iteration:
    """The Gauss-Newton iteration's state between steps (:meth:`_Engine.converge`)."""

    dx: Array  # the last step taken
    lam: float  # Levenberg-Marquardt damping
    J: Array  # the weighted system of the last accepted point
    rw: Array
    w: Array  # pose weights (0/1 when trimming)
    prev: float | None = None  # metric at the last accepted point
    steps: int = 0
    halvings: int = 0  # rejected steps in a row
    saved: tuple[Array, Array, Array, Array | None] | None = None
    warm: tuple[Index, Array, Array] | None = None
    prev_cost: float = np.inf
    prev_ok: int = 0


class _Engine:
    """Iterate linearise -> gauge-fixed step -> update (Figs. 5.4 / 5.5)."""

    def __init__(
        self, prob: _Problem, progress: ProgressCallback | None, iteration: int = 0
    ) -> None:
        self.prob = prob
        self.progress = progress
        self.history: list[ProgressEvent] = []
        self.iteration = iteration  # numbering continues across restarts (see _run)
        self.model = _Model(prob.robot)
        self.q_pred: Array | None = None  # model (ii): last passive prediction (all poses)
        self.last_step: gg.StepResult | None = None
        self.status = "converged"
        self.stop_reason = ""
        self.message = ""
        self.predicted_decrease: float | None = None
        self.fk_failed = np.zeros(prob.q.shape[0], dtype=bool)
        self._warm: tuple[Index, Array, Array] | None = None
        self._primed = False
        # model (ii): the passive prediction at the starting model from the readings
        # (poses, prediction): the "before" metric of the calibration poses
        self.start_prediction: tuple[Index, PassivePrediction] | None = None
        # model (i): the last evaluation (model version, poses, state), so that a
        # re-solve on a subset of those poses at the same model does not repeat it
        self._version = 0
        self._state: tuple[int, Index, _LoopState] | None = None
        self._local: Array | None = None  # model (i): model.local(prob.q), see _distance_state
        self._rows_buf: Array | None = None  # model (i): Jacobian rows, see linearise_lazy
        self.floor = 0.0
        self.solver = gg.SubspaceSolver(prob.gauge, rtol=prob.opts["rank_rtol"])
        self._basis: tuple[Array, Array] | None = None  # (solver.M, its orthonormal z basis)
        self.subspace_resets = 0

    def _distance_state(self, idx: Index) -> _LoopState:
        """Model (i) state at poses ``idx`` (sorted), from the cache when it covers them."""
        if self._state is not None and self._state[0] == self._version:
            cidx, st = self._state[1], self._state[2]
            if np.array_equal(cidx, idx):
                return st
            pos = np.searchsorted(cidx, idx)
            if np.all(pos < cidx.size) and np.array_equal(cidx[pos], idx):
                return st.take(pos)
        q = self.prob.q[idx]
        E = None
        if self.model.uniform:
            # the joint exponentials of the readings do not change between iterations
            # (only T0, p', a are identified): computed once for all poses
            if self._local is None:
                self._local = self.model.local(self.prob.q)
            E = self._local if idx.size == self.prob.q.shape[0] else self._local[idx]
        st = _loop_state(self.model, q, E)
        self._state = (self._version, idx.copy(), st)
        return st

    def linearise_lazy(self, idx: Index) -> tuple[Array, Callable[[], Array]]:
        """Residuals at poses ``idx`` and a function giving their Jacobian rows.

        For model (i) the rows (most of the cost of an evaluation) are built only
        when asked for: not after the last iteration, whose residuals only decide
        to stop, nor for a rejected step; they come from the same evaluation
        (same numbers as :meth:`linearise`).
        """
        if self.prob.name == "linear-distance":
            st = self._distance_state(idx)
            model, layout = self.model, self.prob.layout

            def rows_of() -> Array:
                # one buffer for all iterations (no fresh pages per call): the rows of
                # the previous step are dead once new ones are asked for (converge)
                self._rows_buf = _state_rows(model, st, layout, self._rows_buf)
                return self._rows_buf

            return st.y, rows_of
        r, rows = self.linearise(idx)
        assert rows is not None
        return r, lambda: rows

    # per-pose residual vectors + Jacobian rows for poses `idx`
    def linearise(self, idx: Index, need_rows: bool = True) -> tuple[Array, Array | None]:
        prob = self.prob
        q = prob.q[idx]
        if prob.name == "linear-distance":
            if not need_rows:
                return distance_residuals(self.model, q), None
            y, rows = _distance_rows(self.model, q, prob.layout)
            return y, rows
        # model (ii): predict passive values, warm-started from the last prediction
        if self.q_pred is None:
            self.q_pred = prob.q.copy()
        pm = self.model.passive_mask
        if need_rows and prob.opts["passive_update"] == "one-step":
            if not self._primed:
                # converge the forward kinematics once, so that the reported starting
                # value is the exact eq. 5.49 (and the Newton corrections start at 0)
                self._primed = True
                self.linearise(idx, need_rows=False)
            return self._one_step_rows(idx)
        start = self.q_pred[idx][:, pm]
        start = np.where(np.isfinite(start), start, q[:, pm])
        pred = predict_passive(
            self.model,
            q,
            start,
            tol=prob.opts["fk_tol"],
            max_iter=prob.opts["fk_max_iter"],
            layout=prob.layout if need_rows else None,
        )
        if self._version == 0 and self.start_prediction is None:
            self.start_prediction = (idx.copy(), pred)
        self.q_pred[idx] = pred.q
        self.fk_failed[idx] = ~pred.converged
        r = np.full((len(idx), int(pm.sum())), np.nan)
        ok = pred.converged
        r[ok] = q[ok][:, pm] - pred.q[ok][:, pm]
        if not need_rows:
            return r, None
        rows = np.full((len(idx), r.shape[1], prob.layout.n_params), np.nan)
        if ok.any():
            assert pred.Gx is not None and pred.Gq is not None
            K = _implicit_jacobian(pred.Gq[ok], pred.Gx[ok])
            rows[ok] = K
            self._warm = (idx[ok], K, np.zeros((int(ok.sum()), int(pm.sum()))))
        return r, rows

    def exact(self, inliers: Mask, r: Array) -> Array:
        """Residuals of the inlier poses with the passive values solved exactly.

        ``r`` from :meth:`converge` is exact for model (i) and for the "newton"
        passive update; with "one-step" it is the first-order estimate, so the
        forward kinematics is converged here (warm-started: ~2 evaluations).
        """
        if self.prob.name == "linear-distance" or self.prob.opts["passive_update"] == "newton":
            return r
        return self.linearise(np.flatnonzero(inliers), need_rows=False)[0]

    def _one_step_rows(self, idx: Index) -> tuple[Array, Array]:
        """Model (ii) linearised at the current passive estimates, one Newton step for them.

        At (q_p, x) with constraint value g = |d| - a (not yet 0), the linearised
        constraint ``g + G_q dq_p + G_x dx = 0`` gives ``dq_p = c + K dx`` with the
        Newton correction ``c = -G_q^+ g`` and ``K = -G_q^+ G_x``, so the residue
        after the step is ``(q_meas - q_p - c) - K dx``: one evaluation per
        iteration instead of a converged forward kinematics (Gauss-Newton on
        passive values and parameters together; same fixed point, where g = 0).
        The passive values move by ``c + K dx`` with the step.
        """
        prob = self.prob
        assert self.q_pred is not None
        pm = self.model.passive_mask
        q = prob.q[idx]
        qp = self.q_pred[idx].copy()
        qp[:, pm] = np.where(np.isfinite(qp[:, pm]), qp[:, pm], q[:, pm])
        y, Gx, Gq = _loop_terms(self.model, qp, prob.layout, True)
        assert Gx is not None and Gq is not None
        corr = _batched_lstsq(Gq, y)  # -G_q^+ g, with g = -y
        fin = np.all(np.isfinite(corr), axis=1)
        corr[~fin] = 0.0
        # far from closing (a bad start or no closure nearby): Newton only, not in the step
        ok = fin & (np.abs(corr).max(axis=1) <= 0.3)
        n_p = int(pm.sum())
        K = np.zeros((len(idx), n_p, prob.layout.n_params))
        if ok.any():
            K[ok] = _implicit_jacobian(Gq[ok], Gx[ok])
        r = np.full((len(idx), n_p), np.nan)
        r[ok] = q[ok][:, pm] - qp[ok][:, pm] - corr[ok]
        rows = np.full_like(K, np.nan)
        rows[ok] = K[ok]
        self.q_pred[idx] = qp
        self.fk_failed[idx] = ~ok
        self._warm = (idx, K, np.clip(corr, -0.3, 0.3))
        return r, rows

    def metric(self, r: Array) -> float:
        r = r[np.all(np.isfinite(r), axis=1)]
        if r.size == 0:
            return float("nan")
        if self.prob.name == "linear-distance":
            return float(np.mean(np.abs(r)))  # eq. 5.34
        return float(np.sqrt(np.mean(r**2)))  # eq. 5.49

    def report(self, value: float) -> None:
        api.report(
            self.progress,
            self.history,
            ProgressEvent(self.prob.name, self.iteration, self.prob.metric, value),
        )

    def _save(self) -> tuple[Array, Array, Array, Array | None]:
        m = self.model
        qp = None if self.q_pred is None else self.q_pred.copy()
        return m.T0.copy(), m.leg_end.copy(), m.a.copy(), qp

    def _restore(self, saved: tuple[Array, Array, Array, Array | None]) -> None:
        T0, le, a, qp = saved
        self.model.T0, self.model.leg_end, self.model.a = T0.copy(), le.copy(), a.copy()
        self._version += 1
        self.q_pred = None if qp is None else qp.copy()

    def _take(self, dx: Array, warm: tuple[Index, Array, Array] | None) -> None:
        """Apply ``dx`` (eqs. 5.33 / 5.48) and move the passive estimates with it."""
        self.model.apply(dx, self.prob.layout)
        self._version += 1
        if warm is not None and self.q_pred is not None:
            # first-order prediction of the new passive values (plus the pending
            # Newton correction): the next forward kinematics starts close
            w_idx, K, corr = warm
            sub = self.q_pred[w_idx]
            sub[:, self.model.passive_mask] += K @ dx + corr
            self.q_pred[w_idx] = sub

    def _solve(self, J: Array, r: Array, lam: float) -> gg.StepResult:
        """A gauge-fixed step; a cached-subspace step that misses descent directions is redone.

        :class:`calibration.gauge.SubspaceSolver` keeps the observable subspace of
        its last rank decision and solves inside it. The unobservable directions
        (slides / turns of the dyad frames along their axes, eq. 5.31's gauge)
        depend on the current ``T0``, so the kept subspace tilts away from the
        current observable one as the model moves; when it misses part of it the
        restricted step cannot reduce the residual along that part, and the
        iteration crawls or stalls (measured: random 3-leg robots with prismatic
        legs, seed 29 of the random-robot study, stalled at 10 mm). Test: the
        gradient of the linearised cost after the step, ``g = Z^T diag(scale)
        J^T (r - J dx)`` (gauge coordinates), has no component outside the kept
        subspace for a step of the current subspace (the numerical null space has
        ``J n ~ 0``); a component above ``_SUBSPACE_GRAD_RTOL`` of the gradient
        before the step, ``Z^T diag(scale) J^T r``, means the subspace is stale:
        decide the rank again (QR + SVD) and redo the step.
        """
        step = self.solver.step(J, r, damping=lam)
        if step.method != "gram" or self.solver.M is None:
            return step
        gauge = self.prob.gauge
        M = self.solver.M
        if self._basis is None or self._basis[0] is not M:
            Bz = gauge.Z.T @ (M / gauge.scale[:, None])  # the kept subspace in z coordinates
            self._basis = (M, np.linalg.qr(Bz)[0])
        Q = self._basis[1]
        g0 = gauge.Z.T @ (gauge.scale * (J.T @ r))
        g = gauge.Z.T @ (gauge.scale * (J.T @ (r - J @ step.dx)))
        out = g - Q @ (Q.T @ g)
        ratio = float(np.linalg.norm(out) / max(float(np.linalg.norm(g0)), 1e-300))
        if ratio <= _SUBSPACE_GRAD_RTOL:
            return step
        self.solver.reset()
        self.subspace_resets += 1
        return self.solver.step(J, r, damping=lam)

    def _criterion(self, value: float, prev: float | None, dx: Array, steps: int) -> str | None:
        """Which stopping test the iteration meets at ``value`` (None: none yet)."""
        prob, o = self.prob, self.prob.opts
        if value <= o["atol"]:
            return "metric_below_atol"
        if steps > 0 and np.max(np.abs(dx) / prob.gauge.scale) <= o["xtol"]:
            return "step_below_xtol"
        if prev is not None and abs(prev - value) <= o["ftol"] * max(prev, value):
            return "metric_change_below_ftol"
        return None

    def _stop(self, status: str, reason: str, message: str) -> None:
        self.status, self.stop_reason, self.message = status, reason, message

    def _reject(self, st: _Iteration) -> bool:
        """The last step raised the cost: back to the saved model and retry with 10x the
        damping; True when the iteration ends there (round-off reached, or stalled)."""
        prob = self.prob
        assert st.saved is not None
        self._restore(st.saved)
        if st.halvings >= _MAX_REJECTIONS:
            floor = _ROUNDOFF[prob.name]
            if st.prev is not None and st.prev <= floor:
                # ideal data at the solution: the cost is round-off, no step lowers it
                self._stop(
                    "converged",
                    "metric_at_roundoff",
                    f"metric {st.prev:.3g} at round-off level (<= {floor:.0e}); "
                    "no step lowers it further",
                )
            else:
                self._stop(
                    "stalled",
                    "no_decrease",
                    f"no step decreased the cost after {st.halvings} increases of the "
                    f"damping (to {st.lam:.3g}) at iteration {self.iteration}; the model "
                    "is the last accepted one",
                )
            return True
        st.halvings += 1
        st.lam = max(10.0 * st.lam, 1e-6)
        st.dx = self._solve(st.J, st.rw, st.lam).dx
        self._take(st.dx, st.warm)
        return False

    def _stops_before_step(self, reason: str | None, value: float, steps: int) -> bool:
        """The stops that need no step: metric below ``atol``, or the iteration budget spent
        with no stopping test met."""
        o = self.prob.opts
        if reason == "metric_below_atol":
            self._stop("converged", reason, f"metric {value:.3g} <= atol {o['atol']:.3g}")
            return True
        if reason is None and steps >= o["max_iterations"]:
            self._stop(
                "max_iterations",
                "max_iterations",
                f"{steps} steps taken (options.max_iterations), metric {value:.3g} still changing",
            )
            return True
        return False

    def _stops_at_optimum(self, reason: str, step: gg.StepResult, st: _Iteration) -> bool:
        """``xtol`` / ``ftol`` met: converged only if the undamped Gauss-Newton step promises
        less than ``gtol`` relative decrease (first-order optimality); else go on, unless the
        iteration budget is spent."""
        o = self.prob.opts
        gn = step if st.lam == 0.0 else self._solve(st.J, st.rw, 0.0)
        rho, change = _predicted_decrease(st.J, st.rw, gn.dx)
        self.predicted_decrease = rho
        if rho <= o["gtol"] or change <= _ROUNDOFF[self.prob.name]:
            self._stop(
                "converged",
                reason,
                f"{reason.replace('_', ' ')}; a Gauss-Newton step would lower the "
                f"cost by {rho:.2g} (relative, gtol {o['gtol']:.2g})",
            )
            return True
        if st.steps >= o["max_iterations"]:
            self._stop(
                "max_iterations",
                "max_iterations",
                f"{st.steps} steps taken (options.max_iterations); {reason.replace('_', ' ')}"
                f" but a Gauss-Newton step would still lower the cost by {rho:.2g}",
            )
            return True
        return False

    def _trim(self, st: _Iteration, r: Array, ok: Mask) -> float:
        """0/1 weights from the MAD rule at the current model; the weighted cost."""
        e = np.sqrt(np.mean(r[ok] ** 2, axis=1))
        st.w = np.zeros(st.w.size)
        st.w[ok] = ~gg.flag_outliers(e, k=2.0 * self.prob.opts["outlier_k"], floor=self.floor)
        return float(np.sum(st.w[ok, None] * r[ok] ** 2))

    def _accept(
        self, st: _Iteration, step: gg.StepResult, cost: float, n_ok: int, value: float
    ) -> None:
        """Save the current model, take ``step`` and relax the damping."""
        st.saved, st.warm, st.dx = self._save(), self._warm, step.dx
        self._warm = None
        st.halvings = 0
        st.lam = st.lam / 100.0 if st.lam > 1e-9 else 0.0
        st.prev_cost, st.prev_ok = cost, n_ok
        self._take(st.dx, st.warm)
        self.last_step = step
        self.iteration += 1
        st.steps += 1
        st.prev = value

    def converge(self, inliers: Mask, trim: bool = False) -> Array:
        """Gauss-Newton on the inlier poses until the stopping rule; returns last residuals.

        Steps that increase the (weighted) sum of squared residuals, or lose
        poses to a failing forward kinematics, are rejected and retried with
        10x the Levenberg-Marquardt damping, up to ``_MAX_REJECTIONS`` times;
        when none of them decreases the cost the model goes back to the last
        accepted point and the iteration ends ``stalled`` (it used to accept
        the last, worse step and carry on).

        Stopping rule (status, ``stop_reason``):

        * ``converged``: the metric is below ``atol``; or the step was below
          ``xtol`` or the metric changed by less than ``ftol`` *and* the
          undamped Gauss-Newton step at the current point predicts less than
          ``gtol`` relative further decrease of the cost (first-order
          optimality: a point where the damped steps only got small, or the
          metric crept, does not pass);
        * ``max_iterations``: ``max_iterations`` steps taken;
        * ``stalled``: no damped step decreases the cost.

        With ``trim``, every step leaves out the poses that the MAD rule
        (:func:`calibration.gauge.flag_outliers`) flags at the current model
        (0/1 weights, re-decided at every iteration): at the nominal model the
        systematic errors hide all but the worst gross errors, so trimming only
        after convergence would let the others bend the model first.
        """
        prob = self.prob
        idx = np.flatnonzero(inliers)
        st = _Iteration(
            dx=np.zeros(prob.layout.n_params),
            lam=float(prob.opts["damping"]),
            J=np.zeros((0, prob.layout.n_params)),
            rw=np.zeros(0),
            w=np.ones(idx.size),
        )
        self._stop("converged", "", "")
        while True:
            r, rows_of = self.linearise_lazy(idx)
            ok = np.all(np.isfinite(r), axis=1)
            cost, n_ok = float(np.sum(st.w[ok, None] * r[ok] ** 2)), int(ok.sum())
            if st.saved is not None and (n_ok < st.prev_ok or cost > st.prev_cost * (1.0 + 1e-10)):
                if self._reject(st):  # stopped: the model is the last accepted one
                    r, _ = self.linearise_lazy(idx)
                    break
                continue
            if n_ok * prob.rows_per_pose < prob.gauge.n_free:
                raise CalibrationError(
                    f"only {n_ok} usable poses left (forward kinematics failed or "
                    "outliers); too few for the parameters",
                    field="sessions",
                )
            value = self.metric(r)
            self.report(value)
            reason = self._criterion(value, st.prev, st.dx, st.steps)
            if self._stops_before_step(reason, value, st.steps):
                break
            if trim:
                cost = self._trim(st, r, ok)
            st.J, st.rw = _weighted_system(rows_of(), r, ok, st.w, prob.layout.n_params)
            step = self._solve(st.J, st.rw, st.lam)
            if not np.all(np.isfinite(step.dx)):
                raise CalibrationError("the identification step is not finite", "sessions")
            if reason is not None and self._stops_at_optimum(reason, step, st):
                break
            self._accept(st, step, cost, n_ok, value)
        return r


def _predicted_decrease(J: Array, r: Array, dx: Array) -> tuple[float, float]:
    """What the linearised step ``dx`` promises: the relative decrease of the cost
    ``1 - ||r - J dx||^2 / ||r||^2`` and the rms change of the residuals ``||J dx|| / sqrt(m)``
    (mm or rad)."""
    Jdx = J @ dx
    change = float(np.sqrt(np.mean(Jdx**2))) if Jdx.size else 0.0
    c0 = float(r @ r)
    if c0 == 0.0:
        return 0.0, change
    e = r - Jdx
    return max(0.0, (c0 - float(e @ e)) / c0), change


def _weighted_system(rows: Array, r: Array, ok: Mask, w: Array, n: int) -> tuple[Array, Array]:
    """The least-squares system ``(J, rw)`` of the usable poses ``ok`` with 0/1 weights ``w``.

    ``rows`` (P, rows per pose, ``n`` parameters) may be scaled in place: the
    caller does not use it afterwards.
    """
    if ok.all() and np.all(w == 1.0):  # the common case: no copies
        return rows.reshape(-1, n), r.reshape(-1)
    if ok.all():  # trimmed poses only: weight in place
        sw = np.sqrt(w)[:, None]
        rows *= sw[:, :, None]
        return rows.reshape(-1, n), (r * sw).reshape(-1)
    sw = np.sqrt(w[ok])[:, None]
    return (rows[ok] * sw[:, :, None]).reshape(-1, n), (r[ok] * sw).reshape(-1)


def _pose_residual(r: Array) -> Array:
    """Per-pose rms of the residual vector (NaN if the pose could not be evaluated)."""
    out = np.sqrt(np.mean(r**2, axis=1))
    out[~np.all(np.isfinite(r), axis=1)] = np.nan
    return out


def _fit_with_outliers(eng: _Engine, o: dict[str, Any], floor: float) -> tuple[Mask, int]:
    """Converge, and with ``o["robust"]`` drop outlier poses and re-converge until stable.

    Returns the outlier mask and the number of outlier rounds. Without
    ``robust`` the outliers are the poses whose passive prediction failed.
    """
    P = eng.prob.q.shape[0]
    outliers: Mask = np.zeros(P, dtype=bool)
    rounds = 0
    r_in = eng.converge(~outliers, trim=bool(o["robust"]))
    per_pose = np.full(P, np.nan)
    per_pose[~outliers] = _pose_residual(eng.exact(~outliers, r_in))
    if o["robust"]:
        while rounds < o["max_outlier_rounds"]:
            rounds += 1
            if outliers.any():  # residuals of the left-out poses under the current model
                r_out, _ = eng.linearise(np.flatnonzero(outliers), need_rows=False)
                per_pose[outliers] = _pose_residual(r_out)
            new = gg.flag_outliers(per_pose, k=o["outlier_k"], floor=floor)
            if np.array_equal(new, outliers):
                break
            if new.sum() > o["max_outlier_fraction"] * P:
                raise CalibrationError(
                    f"{int(new.sum())} of {P} poses look like outliers (limit "
                    f"{o['max_outlier_fraction']:.0%}); the data or the nominal model is wrong",
                    field="sessions",
                )
            outliers = new
            r_in = eng.converge(~outliers)
            per_pose[~outliers] = _pose_residual(eng.exact(~outliers, r_in))
    else:
        # poses whose passive prediction failed are unusable anyway
        outliers = ~np.isfinite(per_pose)
    return outliers, rounds


def _fit(
    prob: _Problem, progress: ProgressCallback | None, iteration: int = 0
) -> tuple[_Engine, Mask, int, float]:
    """Run one engine on ``prob``: (engine, outlier mask, outlier rounds, outlier floor)."""
    eng = _Engine(prob, progress, iteration)
    return (eng, *_fit_engine(eng))


def _fit_engine(eng: _Engine) -> tuple[Mask, int, float]:
    """:func:`_fit_with_outliers` with the method's outlier floor: (outliers, rounds, floor)."""
    floor = eng.prob.opts["outlier_floor"]
    if floor is None:
        floor = 1e-3 if eng.prob.name == "linear-distance" else 1e-5  # mm / rad: > round-off
    eng.floor = floor
    outliers, rounds = _fit_with_outliers(eng, eng.prob.opts, floor)
    return outliers, rounds, floor


def _restart_from_distance(
    robot: Robot,
    sessions: Sequence[Session],
    options: dict[str, Any],
    progress: ProgressCallback | None,
    why: str,
    iteration: int,
) -> tuple[dict[str, Any], tuple[_Engine, Mask, int, float, list[ProgressEvent]] | None]:
    """Model (ii) again, started from model (i)'s estimate on the same readings.

    Why: model (ii)'s residual is the passive angles *predicted* through the
    loop closure (eq. 5.40). Far from the solution -- errors of Tables
    6.1-6.2's size on a robot whose leg-end distances are then 10 mm off --
    the residues are 0.1-0.5 rad, the closure of some poses has no solution
    or sits on a badly conditioned branch (``G_q`` condition numbers of 1e3),
    and the linearisation ``K = -G_q^+ G_x`` at the nominal prediction does
    not describe the step: measured on random robots (seeds 11 and 28 of the
    random-robot study), Levenberg-Marquardt either found no decreasing step
    or crept at 1 % per iteration, and returned a model 2-12 mm off on
    held-out poses. Model (i) is linear in the leg-end geometry (eq. 5.30) and
    converges from the same start; on ideal data both models vanish at the
    same parameters (the true robot; gauge apart), and on noisy data the
    second run converges to model (ii)'s own least-squares solution, only
    from a closer start. Used only when the first run did not converge, or
    gave up on the data (a ``sessions`` error: too many poses looking like
    outliers or without a closure -- on ideal data a symptom of the far start,
    random robot 75), with ``options.start = "auto"``; converging runs are
    unchanged. ``why``: what the first run ended with; ``iteration``: its count.

    Returns the ``start`` diagnostics and, when model (i) converged, the
    second model (ii) run (engine, outliers, rounds, floor, history of both runs).
    """
    try:
        dprob = _setup("linear-distance", robot, sessions, options)
    except CalibrationError as e:
        return {"model": "starting robot", "restart_refused": f"{why}; linear-distance: {e}"}, None
    deng, *_ = _fit(dprob, progress, iteration)
    if deng.status != "converged":
        return {
            "model": "starting robot",
            "restart_refused": f"{why}; linear-distance {deng.status} ({deng.message})",
        }, None
    start_robot = deng.model.to_robot()
    rprob = _setup("linear-residue", start_robot, sessions, options)
    eng, outliers, rounds, floor = _fit(rprob, progress, deng.iteration)
    note = {
        "model": "linear-distance estimate",
        "reason": why,
        "linear_distance_iterations": deng.iteration - iteration,
    }
    return note, (eng, outliers, rounds, floor, deng.history + eng.history)


def _identify(
    eng: _Engine, robot: Robot, sessions: Sequence[Session], options: dict[str, Any]
) -> tuple[_Engine, Mask, int, float, list[ProgressEvent], dict[str, Any]]:
    """Run ``eng`` (outlier rounds included); linear-residue that does not converge from
    the starting robot restarts from the linear-distance estimate (``options.start``
    "auto"). Returns the engine that ended, outliers, rounds, noise floor, the whole
    history and where the iteration started."""
    name, o, progress = eng.prob.name, eng.prob.opts, eng.progress
    restartable = name == "linear-residue" and o["start"] == "auto"
    gave_up: CalibrationError | None = None
    outliers: Mask = np.zeros(eng.prob.q.shape[0], dtype=bool)
    rounds, floor = 0, 0.0
    try:
        outliers, rounds, floor = _fit_engine(eng)
    except CalibrationError as e:
        if not (restartable and e.field == "sessions"):
            raise
        gave_up = e
    history = list(eng.history)
    start: dict[str, Any] = {"model": "starting robot"}
    if restartable and (gave_up is not None or eng.status != "converged"):
        why = (
            f"from the starting robot: {gave_up}"
            if gave_up is not None
            else f"from the starting robot: {eng.status} ({eng.message})"
        )
        restart = _restart_from_distance(robot, sessions, options, progress, why, eng.iteration)
        if restart[1] is None and gave_up is not None:
            raise gave_up
        start = restart[0]
        if restart[1] is not None:
            eng, outliers, rounds, floor, extra = restart[1]
            history += extra
    return eng, outliers, rounds, floor, history, start


def _run(
    name: str,
    robot: Robot,
    sessions: Sequence[Session],
    options: dict[str, Any],
    progress: ProgressCallback | None,
) -> CalibrationResult:
    t_start = time.perf_counter()
    c_start = time.process_time()
    prob = _setup(name, robot, sessions, options)
    o = prob.opts
    P = prob.q.shape[0]
    first_eng = _Engine(prob, progress)
    eng, outliers, rounds, floor, history, start = _identify(first_eng, robot, sessions, options)
    t_ident = time.perf_counter() - t_start
    c_ident = time.process_time() - c_start

    cal = eng.model.to_robot()
    # the guard first: a collapsed leg-end polygon is "degenerate", not a bad triangle
    geom = gg.check_geometry(
        prob.robot,
        cal,
        q=prob.q[~outliers][:50],
        max_scale_drift=o["max_scale_drift"],
        min_length_ratio=o["min_length_ratio"],
    )
    cal = cal.replace(platform_points=_platform_from_distances(cal, np.asarray(cal.distances)))
    # final per-pose residuals on every pose (model (i): from the evaluation that stopped
    # the iteration when it covered them)
    if name == "linear-distance":
        r_all = eng._distance_state(np.arange(P)).y
    else:
        r_all, _ = eng.linearise(np.arange(P), need_rows=False)
    per_pose = _pose_residual(r_all)
    inl = ~outliers
    sp = first_eng.start_prediction  # the same prediction the metric would repeat, if all poses
    first = sp[1] if sp is not None and np.array_equal(sp[0], np.flatnonzero(inl)) else None
    metrics = _metrics(prob.robot, cal, prob.q[inl], o, prob.q_val, first)
    ident = identified_errors(
        cal, prob.nominal.replace(leg_end_distances=np.asarray(prob.nominal.distances, dtype=float))
    )
    diagnostics = _diagnostics(name, eng, o, floor, rounds)
    diagnostics.update(geom)
    diagnostics["start"] = start
    return CalibrationResult(
        method=name,
        robot=cal,
        nominal=robot,
        history=history,
        metrics=metrics,
        diagnostics=diagnostics,
        residuals=per_pose,
        outliers=np.flatnonzero(outliers).tolist(),
        identified=ident.to_dict(),
        timings={
            "identification_s": t_ident,
            "identification_cpu_s": c_ident,
            "total_s": time.perf_counter() - t_start,
        },
    )


def _diagnostics(
    name: str, eng: _Engine, o: dict[str, Any], floor: float, rounds: int
) -> dict[str, Any]:
    """The result's diagnostics: parameters, rank decisions, gauge, convergence, outlier rule."""
    prob = eng.prob
    P = prob.q.shape[0]
    step = eng.last_step
    first = eng.solver.first
    return {
        "n_params": prob.layout.n_params,
        "parameter_names": list(prob.layout.names),
        "n_free": int(prob.gauge.Z.shape[1]),
        # the accurate rank decision (QR + SVD of the equilibrated Jacobian)
        "rank": None if first is None else first.rank,
        "null_dim": None if first is None else first.null_dim,
        "condition_number": None if first is None else first.condition,
        "singular_values": None if first is None else first.singular_values.tolist(),
        "singular_values_note": "column-equilibrated, gauge-restricted Jacobian, / s_max",
        "condition_number_final": None if step is None else step.condition,
        "rank_decisions": eng.solver.decisions,
        "rank_decision_rows": eng.solver.decision_rows,
        "rank_rtol": o["rank_rtol"],
        "gauge": (
            "min-norm steps in the metric (mm, rad x L); scale fixed by sum(leg_end_distances)"
            if prob.gauge.constraints.shape[0]
            else "min-norm steps in the metric (mm, rad x L); scale not fixed"
        ),
        "length_scale_mm": prob.length_scale,
        "fixed_sum_leg_end_distances_mm": float(np.sum(prob.robot.distances)),
        "iterations": eng.iteration,
        "status": eng.status,
        "stop_reason": eng.stop_reason,
        "message": eng.message,
        "predicted_decrease": eng.predicted_decrease,
        "outlier_rounds": rounds,
        "outlier_rule": f"per-pose rms > median + {o['outlier_k']} * 1.4826 * MAD and > {floor}",
        "residual_units": "mm" if name == "linear-distance" else "rad",
        "fk_failed": np.flatnonzero(eng.fk_failed).tolist(),
        "n_poses": P,
    }


def _metrics(
    start: Robot,
    cal: Robot,
    q: Array,
    o: dict[str, Any],
    q_val: Array | None = None,
    first: PassivePrediction | None = None,
) -> dict[str, Any]:
    """Eqs. 5.34 and 5.49 before / after on the (inlier) calibration poses and, when
    validation sessions are given, on those held-out poses. ``first``: the passive
    prediction of ``start`` at ``q`` from the readings, if already made."""

    models = {"before": _Model(start), "after": _Model(cal)}  # built once for both pairs

    Pair = tuple[dict[str, float], dict[str, float]]

    def pair(qq: Array, known: PassivePrediction | None) -> Pair:
        out: dict[str, dict[str, float]] = {}
        for key, rob in (("before", start), ("after", cal)):
            m: dict[str, float] = {}
            dist = None
            if rob.passive_mask.any() and rob.passive_mask.sum() <= rob.n_legs:
                pred = (
                    known
                    if key == "before" and known is not None
                    else predict_passive(
                        models[key], qq, tol=o["fk_tol"], max_iter=o["fk_max_iter"]
                    )
                )
                dist = pred.y0  # its first evaluation is at the readings
                ok = pred.converged
                res = qq[ok][:, rob.passive_mask] - pred.q[ok][:, rob.passive_mask]
                m[METRIC_RESIDUE] = float(np.sqrt(np.mean(res**2))) if ok.any() else float("nan")
            if dist is None:
                dist = distance_residuals(models[key], qq)
            out[key] = {METRIC_DISTANCE: float(np.mean(np.abs(dist))), **m}
        return out["before"], out["after"]

    return checks.before_after(pair(q, first), None if q_val is None else pair(q_val, None))


@api.register("linear-distance")
@checks.single_threaded
def linear_distance(
    robot: Robot,
    sessions: Sequence[Session],
    options: dict[str, Any],
    progress: ProgressCallback | None,
) -> CalibrationResult:
    """Linear model (i): leg-end distance error (section 5.4, Fig. 5.4).

    Parameters
    ----------
    robot : Robot
        Starting (nominal) model; its ``distances`` start the a_i.
    sessions : list of Session
        Joint readings ``q`` (P, n_joints), actuated and passive, rad / mm.
    options : dict
        See the module docstring and docs/calibration-linear.md.
    progress : callable, optional
        Gets one :class:`ProgressEvent` per iteration (``mean_leg_end_distance_error_mm``).

    Returns
    -------
    CalibrationResult
    """
    return _run("linear-distance", robot, sessions, options, progress)


@api.register("linear-residue")
@checks.single_threaded
def linear_residue(
    robot: Robot,
    sessions: Sequence[Session],
    options: dict[str, Any],
    progress: ProgressCallback | None,
) -> CalibrationResult:
    """Linear model (ii): passive joint residue (section 5.5, Fig. 5.5).

    Same parameters as :func:`linear_distance`; progress metric
    ``rms_passive_residue_rad`` (eq. 5.49).
    """
    return _run("linear-residue", robot, sessions, options, progress)


__all__ = [
    "METRIC_DISTANCE",
    "METRIC_RESIDUE",
    "PassivePrediction",
    "checked_options",
    "distance_residuals",
    "gather_joint_values",
    "length_scale",
    "linear_distance",
    "linear_residue",
    "metric_scale",
    "predict_passive",
]
