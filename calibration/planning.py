"""Measurement-pose planning for the integrated calibration.

Choose k poses out of M candidates inside the workspace so that the
identification is as well determined as possible:

- candidates: platform poses sampled around the home pose and solved on the
  *nominal* robot (:func:`calibration.simulation.sample_poses`), poses near a
  singularity dropped (:func:`kinematics.singularity.flag_poses`: platform
  Jacobian condition and closure condition);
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
  the tool position over the candidates (I-optimality, ``trace(W M^-1)`` with
  ``W`` the mean of ``G^T G`` of the tool-position Jacobians), the quantity the
  held-out accuracy measures;
- search: greedy forward selection (matrix determinant lemma,
  ``det(M + J^T J) = det M det(I + J M^-1 J^T)``, all candidates at once),
  then Fedorov exchange passes until no swap improves.

:func:`session_at` simulates the measurements of a plan on a (virtual) true
robot: the planned actuated commands are executed, the true passive joints
and platform pose follow from the true robot's closure.

Hand-written because the criterion lives on parcal's gauge-reduced model;
the greedy / exchange algorithm is the textbook one (Fedorov 1972).
"""

from __future__ import annotations

from dataclasses import dataclass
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
    cmm_noise,
    make_true_robot,
    random_true_errors,
    sample_poses,
)
from calibration.uncertainty import tool_jacobian
from kinematics.robot import Robot
from kinematics.se3 import Array
from kinematics.singularity import MAX_CONDITION, flag_poses

__all__ = ["Candidates", "Plan", "candidates", "information", "plan", "session_at"]

Criterion = Literal["D", "A", "I"]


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
        Sampled poses dropped as near-singular.
    """

    T_base_platform: Array
    q: Array
    condition: Array
    dropped: int

    @property
    def n(self) -> int:
        return int(self.q.shape[0])


def candidates(
    robot: Robot,
    n: int,
    seed: int,
    *,
    ranges: PoseRanges | None = None,
    max_condition: float = MAX_CONDITION,
    margin_models: int = 4,
    margin_scale: float = 2.0,
) -> Candidates:
    """``n`` reachable, well-conditioned candidate poses (seeded) of the nominal ``robot``.

    ``margin_models`` robots with random errors of ``margin_scale`` times the
    magnitudes of Tables 6.1-6.2 (:func:`calibration.simulation.random_true_errors`)
    must also close
    at the commanded joints: a pose the real robot may not reach (near the
    workspace boundary) is dropped, since its errors are not known yet.

    Raises
    ------
    ValueError
        ``n`` < 1, or not enough poses found (message names the parameter).
    """
    if int(n) != n or n < 1:
        raise ValueError(f"candidates: {n!r} must be a positive integer")
    others = [
        make_true_robot(
            robot, random_true_errors(robot, seed=10_000 * (seed + 1) + m, scale=margin_scale)
        )
        for m in range(int(margin_models))
    ]
    Ts, qs, conds, dropped = [], [], [], 0
    have = 0
    for rnd in range(8):  # draw until enough survive
        m = max(int(1.5 * (n - have)) + 8, 8)
        T, q = sample_poses(robot, m, seed + 7919 * rnd, ranges=ranges)
        flag, pj = flag_poses(robot, q, max_condition=max_condition)
        for other in others:
            flag |= ~closure(other, q).ok
        dropped += int(flag.sum())
        Ts.append(T[~flag])
        qs.append(q[~flag])
        conds.append(pj.condition[~flag])
        have += int((~flag).sum())
        if have >= n:
            break
    T, q, cond = np.concatenate(Ts), np.concatenate(qs), np.concatenate(conds)
    keep = np.arange(T.shape[0])
    if keep.size < n:
        raise ValueError(
            f"candidates: only {keep.size} of {n} poses are away from singularities and "
            "the workspace boundary; widen the ranges or raise max_condition"
        )
    keep = keep[: int(n)]
    return Candidates(T[keep], q[keep], cond[keep], dropped)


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
    if criterion == "D":
        return _logdet(Mx)
    try:
        inv = np.linalg.inv(Mx)
    except np.linalg.LinAlgError:
        return -np.inf
    return -float(np.trace(inv if W is None else W @ inv))


def _gains(Minv: Array, Jr: Array, criterion: Criterion, W: Array | None) -> Array:
    """Criterion gain of adding each candidate to the design with inverse information Minv."""
    S = Jr @ Minv @ np.swapaxes(Jr, 1, 2)  # (M, rows, rows)
    eye = np.eye(S.shape[-1])
    if criterion == "D":
        sign, ld = np.linalg.slogdet(eye + S)
        return np.asarray(np.where(sign > 0, ld, -np.inf))
    # A / I: decrease of tr(W M^-1) by Sherman-Morrison-Woodbury,
    # tr((I + S)^-1 K W K^T) with K = J M^-1 (W = I for A)
    K = Jr @ Minv  # (M, rows, r)
    X = np.linalg.solve(eye + S, K)
    KW = K if W is None else K @ W
    return np.asarray(np.einsum("mrk,mrk->m", X, KW))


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
        Criterion value (log det for D, -trace of the inverse for A).
    indices_observability : dict
        D-optimality, O1, condition, E-optimality of the chosen set.
    swaps : int
        Exchanges made after the greedy pass.
    """

    indices: NDArray[np.intp]
    T_base_platform: Array
    q: Array
    criterion: str
    value: float
    indices_observability: dict[str, float]
    swaps: int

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
                "indices": self.indices_observability,
                "candidate_indices": [int(i) for i in self.indices],
            },
        }


def _spectrum(Jr: Array, idx: NDArray[np.intp]) -> dict[str, float]:
    A = Jr[idx].reshape(-1, Jr.shape[-1])
    s = np.asarray(np.linalg.svd(A, compute_uv=False), dtype=float)
    return observability(s, int(np.count_nonzero(s > 1e-12 * s[0])), A.shape[0])


def plan(
    robot: Robot,
    cands: Candidates,
    k: int,
    *,
    criterion: Criterion = "D",
    options: dict[str, Any] | None = None,
    max_passes: int = 5,
    prior_q: Array | None = None,
) -> Plan:
    """Choose ``k`` of the candidates maximising the criterion (greedy + exchange).

    ``prior_q`` (P0, n_joints): closed configurations of self-calibration poses
    taken in any case (encoder readings only, no CMM); their information is
    added before the choice, so the CMM poses go where the encoders see least.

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
    with single_threaded_blas():
        Jr, B = information(robot, cands.q, options)
        info = np.einsum("mrk,mrl->mkl", Jr, Jr)  # (M, r, r)
        W = None
        if criterion == "I":
            # mean tool-position variance over the candidates (the working region)
            opt = _options(dict(options or {}), robot)
            _, G, _ = tool_jacobian(robot, layout_for(robot, opt["fixed"]), cands.q)
            GB = G @ B  # (M, 3, r)
            W = np.einsum("mck,mcl->kl", GB, GB) / cands.n
        r = Jr.shape[-1]
        # regularisation for the first picks, far below the information of one pose
        eps = 1e-9 * float(np.trace(info.sum(axis=0))) / r
        Mx = eps * np.eye(r)
        if prior_q is not None:
            # self-calibration poses measured anyway (encoders only): plan on top of them
            Mx = Mx + _prior_information(robot, prior_q, B, options)
        chosen: list[int] = []
        for _ in range(int(k)):
            g = _gains(np.linalg.inv(Mx), Jr, criterion, W)
            g[chosen] = -np.inf
            j = int(np.argmax(g))
            chosen.append(j)
            Mx = Mx + info[j]
        swaps = 0
        for _ in range(max_passes):
            improved = False
            for pos in range(len(chosen)):
                base = Mx - info[chosen[pos]]
                cur = _score(Mx, criterion, W)
                g = _gains(np.linalg.inv(base), Jr, criterion, W)
                g[chosen] = -np.inf
                j = int(np.argmax(g))
                cand = base + info[j]
                if _score(cand, criterion, W) > cur + 1e-9 * abs(cur):
                    chosen[pos] = j
                    Mx = cand
                    swaps += 1
                    improved = True
            if not improved:
                break
        idx = np.array(chosen, dtype=np.intp)
        spec = _spectrum(Jr, idx)
    return Plan(
        indices=idx,
        T_base_platform=cands.T_base_platform[idx],
        q=cands.q[idx],
        criterion=criterion,
        value=_score(Mx - eps * np.eye(r), criterion, W),
        indices_observability=spec,
        swaps=swaps,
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
    rng = np.random.default_rng([seed, 1])
    q = q_true.copy()
    act = np.asarray(true_robot.actuated_mask, dtype=bool)
    P = q.shape[0]
    q[:, ~act] += noise.passive.sample(rng, (P, int((~act).sum())))
    q[:, act] += noise.actuated.sample(rng, (P, int(act.sum())))
    T_tool = None
    if kind == "end-effector":
        T_exact = true_robot.T_world_base @ T @ true_robot.T_platform_tool
        T_tool = cmm_noise(T_exact, rng, noise.cmm_position, noise.cmm_orientation)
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
