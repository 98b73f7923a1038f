"""Simulated calibration data (section 6.1): a virtual robot and its measurements.

The *true* robot is the nominal one with kinematic errors (Tables 6.1-6.2 via
:func:`thesis_true_errors`, or random ones of given magnitudes via
:func:`random_true_errors`), and it is itself a :class:`kinematics.robot.Robot`:

- ``T0_true = exp(hat(dt)) @ T0 @ exp(hat(s_true) dq)``: the frame error is
  left-multiplied in the previous frame (eq. 5.2) and the joint offset
  ``q_true = q_read + dq`` is folded into the initial pose, so the true robot
  evaluated at the *readings* (commands and encoder values) gives the true
  geometry;
- ``s_true``: the twist ``s + ds`` with its direction renormalised (a perturbed
  unit twist);
- ``p'_true = p' + dp'``, ``p''_true = p'' + dp''``,
  ``T_true = exp(hat(dt)) @ T`` for T_{B0,B} and T_{A,E}.

Poses are sampled inside the workspace: platform poses T_{B,A} around a home
pose within position / rotation ranges (seeded), then every leg's joints of
the TRUE robot are solved for its sphere centre ``T_{B,A} p''_i`` by a batched
Newton iteration on the analytic joint Jacobian
(:func:`calibration.error_model.joint_jacobian`), started from the home
joints so that every pose stays on the home branch. Poses whose solution did
not converge, leaves the joint limits or is ill-conditioned (column-equilibrated
condition number of the leg Jacobians or of the closed-loop constraint
Jacobian above ``max_cond``) are dropped and more are drawn.

Measurements: the passive encoder readings (and optionally the actuated
commands, to model repeatability) get uniform or Gaussian noise; CMM tool
poses get eq. 6.1's noise ``T_a = exp(hat(t)) T`` with ``t`` drawn per
component (position mm, orientation rad). The true platform poses, the
noise-free readings and the seed are kept in ``session.meta`` for validation.

The Newton solver (:func:`solve_legs`) is written here rather than taken from
:mod:`kinematics.ik` on purpose: it follows the branch of the home pose
continuously (a warm start from the home joints with capped steps), the same
for every leg type, whereas :func:`kinematics.ik.leg_ik` returns every branch
and is closed-form only for legs whose first two axes intersect -- on the
*true* robot the perturbed twists no longer intersect, so it would fall back
to its multi-start numerical solver and the branch would have to be picked
afterwards (a different rule, and different simulated data for a seed). The
platform fit is :func:`kinematics.fk.rigid_fit` (:func:`fit_platform`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calibration.error_model import ArrayRecord, Shapes, joint_jacobian
from calibration.session import Session, SessionKind
from calibration.tracker.noise import TrackerNoise
from kinematics import se3
from kinematics.examples import thesis_errors
from kinematics.fk import rigid_fit
from kinematics.robot import Dyad, Leg, Robot
from kinematics.se3 import Array

__all__ = [
    "Noise",
    "NoiseModel",
    "PoseRanges",
    "TrueErrors",
    "default_home",
    "fit_platform",
    "make_true_robot",
    "random_true_errors",
    "sample_poses",
    "simulate_session",
    "solve_legs",
    "thesis_true_errors",
    "truth_document",
]

TRUTH_FORMAT = "parcal.truth/1"


# --------------------------------------------------------------------- errors
@dataclass(eq=False)
class TrueErrors(ArrayRecord):
    """Kinematic errors of a virtual robot (conventions of ``thesis_errors.json``).

    Attributes
    ----------
    dt : list of arrays (n_i, 6)
        Left-multiplied dyad frame errors ``(v, w)`` in the previous frame, mm / rad.
    ds : list of arrays (n_i, 6)
        Twist errors (the true twist is ``s + ds`` renormalised).
    dq : list of arrays (n_i,)
        Joint offsets: ``q_true = q_read + dq``, rad / mm.
    dp_leg_end : array (N, 3)
        Leg-end errors in the last dyad frame, mm.
    dp_platform : array (N, 3)
        Platform-point errors in frame A, mm.
    dt_world_base, dt_platform_tool : array (6,)
        Left-multiplied errors of T_{B0,B} and T_{A,E}.
    """

    dt: list[Array]
    ds: list[Array]
    dq: list[Array]
    dp_leg_end: Array
    dp_platform: Array
    dt_world_base: Array
    dt_platform_tool: Array

    #: The shapes ``from_dict`` gives the arrays (the keys of ``thesis_errors.json``).
    SHAPES: ClassVar[Shapes] = {
        **{"dt": (-1, 6), "ds": (-1, 6), "dq": (-1,), "dp_leg_end": (-1, 3)},
        **{"dp_platform": (-1, 3), "dt_world_base": (6,), "dt_platform_tool": (6,)},
    }

    @classmethod
    def zeros(cls, robot: Robot) -> TrueErrors:
        """No errors (the true robot equals the nominal one)."""
        return cls(
            dt=[np.zeros((n, 6)) for n in robot.leg_sizes],
            ds=[np.zeros((n, 6)) for n in robot.leg_sizes],
            dq=[np.zeros(n) for n in robot.leg_sizes],
            dp_leg_end=np.zeros((robot.n_legs, 3)),
            dp_platform=np.zeros((robot.n_legs, 3)),
            dt_world_base=np.zeros(6),
            dt_platform_tool=np.zeros(6),
        )

    def check(self, robot: Robot) -> None:
        """Raise ValueError naming the field if the shapes do not fit ``robot``."""
        sizes = tuple(robot.leg_sizes)
        for name, arrs, width in (("dt", self.dt, 6), ("ds", self.ds, 6), ("dq", self.dq, 0)):
            if len(arrs) != len(sizes):
                raise ValueError(f"errors.{name}: {len(arrs)} legs, the robot has {len(sizes)}")
            for i, (a, n) in enumerate(zip(arrs, sizes, strict=True)):
                want = (n, width) if width else (n,)
                if np.shape(a) != want:
                    raise ValueError(f"errors.{name}[{i}]: shape {np.shape(a)}, must be {want}")
        for name, a, want in (
            ("dp_leg_end", self.dp_leg_end, (len(sizes), 3)),
            ("dp_platform", self.dp_platform, (len(sizes), 3)),
            ("dt_world_base", self.dt_world_base, (6,)),
            ("dt_platform_tool", self.dt_platform_tool, (6,)),
        ):
            if np.shape(a) != want:
                raise ValueError(f"errors.{name}: shape {np.shape(a)}, must be {want}")
        everything = [*self.dt, *self.ds, *self.dq, self.dp_leg_end, self.dp_platform]
        everything += [self.dt_world_base, self.dt_platform_tool]
        if not all(np.all(np.isfinite(a)) for a in everything):
            raise ValueError("errors: contains NaN or inf")


def thesis_true_errors() -> TrueErrors:
    """The preset errors of Tables 6.1 and 6.2 (signs restored, ``thesis_errors.json``)."""
    return TrueErrors.from_dict(thesis_errors())


def random_true_errors(
    robot: Robot,
    seed: int,
    scale: float = 1.0,
    *,
    dt: tuple[float, float] = (2.0, 0.02),
    ds: float = 0.02,
    dq: float = 0.02,
    dp_leg_end: float = 2.0,
    dp_platform: float = 2.0,
    dt_world_base: tuple[float, float] = (3.0, 0.02),
    dt_platform_tool: tuple[float, float] = (2.0, 0.03),
    common_platform_shift: bool = True,
) -> TrueErrors:
    """Random errors, uniform in ``[-m, m] * scale`` per component (seeded).

    Default magnitudes are those of Tables 6.1-6.2 (mm, rad). ``ds`` tilts each
    revolute axis by a random angle up to ``ds`` (prismatic: the direction).
    ``dq`` applies to the actuated joints only (passive encoders are assumed
    zeroed, as in Table 6.1). With ``common_platform_shift`` every platform
    point gets the same error, like the thesis, so the true leg-end distances
    stay nominal.
    """
    if not np.isfinite(scale) or scale < 0:
        raise ValueError(f"scale: {scale} must be a finite number >= 0")
    rng = np.random.default_rng(seed)

    def u(m: float, shape: tuple[int, ...]) -> Array:
        return rng.uniform(-m * scale, m * scale, shape)

    dts, dss, dqs = [], [], []
    for leg in robot.legs:
        n = len(leg.dyads)
        dts.append(np.concatenate([u(dt[0], (n, 3)), u(dt[1], (n, 3))], axis=1))
        dsi = np.zeros((n, 6))
        for j, d in enumerate(leg.dyads):
            k = 3 if d.revolute else 0
            axis = d.twist[k : k + 3]
            tilt = rng.normal(size=3)
            tilt -= tilt.dot(axis) * axis
            tilt *= rng.uniform(0, ds * scale) / max(float(np.linalg.norm(tilt)), 1e-300)
            new = se3.exp_so3(tilt) @ axis
            dsi[j, k : k + 3] = new - axis
        dss.append(dsi)
        act = np.array([d.actuated for d in leg.dyads])
        dqs.append(np.where(act, u(dq, (n,)), 0.0))
    N = robot.n_legs
    dpp = (
        np.tile(u(dp_platform, (1, 3)), (N, 1)) if common_platform_shift else u(dp_platform, (N, 3))
    )
    return TrueErrors(
        dt=dts,
        ds=dss,
        dq=dqs,
        dp_leg_end=u(dp_leg_end, (N, 3)),
        dp_platform=dpp,
        dt_world_base=np.concatenate([u(dt_world_base[0], (3,)), u(dt_world_base[1], (3,))]),
        dt_platform_tool=np.concatenate(
            [u(dt_platform_tool[0], (3,)), u(dt_platform_tool[1], (3,))]
        ),
    )


def _perturbed_twist(s: Array, ds: Array, revolute: bool) -> Array:
    """``s + ds`` with the direction part made unit again (w for revolute, v for prismatic)."""
    t = np.asarray(s, dtype=float) + np.asarray(ds, dtype=float)
    if revolute:
        t[3:] /= np.linalg.norm(t[3:])
    else:
        t[3:] = 0.0
        t[:3] /= np.linalg.norm(t[:3])
    return t


def make_true_robot(nominal: Robot, errors: TrueErrors) -> Robot:
    """The virtual true robot: nominal + ``errors`` (see the module docstring).

    ``leg_end_distances`` of the result is None (the true distances follow
    from the true platform points); the joint readings of a session taken on
    it are the commanded / encoder values.
    """
    errors.check(nominal)
    legs = []
    for i, leg in enumerate(nominal.legs):
        E = se3.exp(errors.dt[i])
        dyads = []
        for j, d in enumerate(leg.dyads):
            s = _perturbed_twist(d.twist, errors.ds[i][j], d.revolute)
            T0 = E[j] @ d.T0 @ se3.exp(s * float(errors.dq[i][j]))
            dyads.append(Dyad(T0=T0, twist=s, actuated=d.actuated, limits=d.limits))
        legs.append(
            Leg(dyads=tuple(dyads), leg_end=leg.leg_end + errors.dp_leg_end[i], name=leg.name)
        )
    return nominal.replace(
        legs=tuple(legs),
        platform_points=np.asarray(nominal.platform_points, dtype=float) + errors.dp_platform,
        T_world_base=se3.exp(errors.dt_world_base) @ nominal.T_world_base,
        T_platform_tool=se3.exp(errors.dt_platform_tool) @ nominal.T_platform_tool,
        leg_end_distances=None,
        name=(nominal.name + "-true") if nominal.name else "true",
    )


# ---------------------------------------------------------------------- noise
@dataclass(frozen=True)
class Noise:
    """A zero-mean noise: ``uniform`` on ``[-magnitude, magnitude]`` or ``gauss`` with sigma."""

    kind: Literal["none", "uniform", "gauss"] = "none"
    magnitude: float = 0.0

    def __post_init__(self) -> None:
        if self.kind not in ("none", "uniform", "gauss"):
            raise ValueError(f"noise kind {self.kind!r}: must be none, uniform or gauss")
        if not np.isfinite(self.magnitude) or self.magnitude < 0:
            raise ValueError(f"noise magnitude {self.magnitude}: must be a finite number >= 0")

    @classmethod
    def parse(cls, text: str) -> Noise:
        """``"none"``, ``"uniform:A"`` or ``"gauss:SIGMA"`` (``"gaussian:"`` also accepted)."""
        t = text.strip().lower()
        if t in ("", "none", "0"):
            return cls()
        kind, sep, mag = t.partition(":")
        if kind == "gaussian":
            kind = "gauss"
        if not sep or kind not in ("uniform", "gauss"):
            raise ValueError(f"noise {text!r}: expected none, uniform:A or gauss:SIGMA")
        try:
            m = float(mag)
        except ValueError:
            raise ValueError(f"noise {text!r}: {mag!r} is not a number") from None
        return cls(kind, m)  # type: ignore[arg-type]

    def sample(self, rng: np.random.Generator, shape: tuple[int, ...]) -> Array:
        """Draw noise of ``shape``."""
        if self.kind == "uniform":
            return rng.uniform(-self.magnitude, self.magnitude, shape)
        if self.kind == "gauss":
            return rng.normal(0.0, self.magnitude, shape)
        return np.zeros(shape)

    def __str__(self) -> str:
        return "none" if self.kind == "none" else f"{self.kind}:{self.magnitude:g}"


@dataclass(frozen=True)
class NoiseModel:
    """Measurement noise of a session.

    Attributes
    ----------
    passive : Noise
        On the passive encoder readings, rad / mm (section 6.1: uniform 0.002 rad).
    actuated : Noise
        On the actuated commands (repeatability), rad / mm.
    cmm_position, cmm_orientation : Noise
        Per component of eq. 6.1's ``t = (x, y, z, a, b, g)``, mm and rad
        (section 6.1.4: uniform 1 mm and 0.001 rad).
    tracker : TrackerNoise or None
        A realistic tracker on top (:class:`calibration.tracker.TrackerNoise`:
        distance-dependent noise along and across the line of sight, orientation
        noise, dropouts); None: none (the default, eq. 6.1 only).
    """

    passive: Noise = field(default_factory=Noise)
    actuated: Noise = field(default_factory=Noise)
    cmm_position: Noise = field(default_factory=Noise)
    cmm_orientation: Noise = field(default_factory=Noise)
    tracker: TrackerNoise | None = None

    def to_dict(self) -> dict[str, str]:
        out = {
            "passive": str(self.passive),
            "actuated": str(self.actuated),
            "cmm_position": str(self.cmm_position),
            "cmm_orientation": str(self.cmm_orientation),
        }
        if self.tracker is not None:
            out["tracker"] = str(self.tracker)
        return out


def thesis_case() -> tuple[Robot, Robot]:
    """The section 6.1 robot (nominal) and the same robot with the preset errors of Tables
    6.1-6.2 (the true robot of the simulation study, chapter 6)."""
    from kinematics.examples import thesis_robot

    nominal = thesis_robot()
    return nominal, make_true_robot(nominal, thesis_true_errors())


def cmm_noise(
    T_world_tool: ArrayLike, rng: np.random.Generator, position: Noise, orientation: Noise
) -> Array:
    """Eq. 6.1: ``T_a = exp(hat(t)) T`` with ``t = (x, y, z, a, b, g)`` drawn per pose."""
    T = np.asarray(T_world_tool, dtype=float)
    lead = T.shape[:-2]
    t = np.concatenate(
        [position.sample(rng, (*lead, 3)), orientation.sample(rng, (*lead, 3))], axis=-1
    )
    return se3.exp(t) @ T


# ---------------------------------------------------------------------- poses
@dataclass(frozen=True)
class PoseRanges:
    """Half-widths of the platform-pose box around home: position (mm, per axis),
    rotation (rad, per rotation-vector component)."""

    position: tuple[float, float, float] = (80.0, 80.0, 60.0)
    rotation: tuple[float, float, float] = (0.25, 0.25, 0.4)


def default_home(robot: Robot) -> tuple[Array, Array]:
    """A home pose (T_{B,A} (4, 4), joints (n_joints,)) for ``robot``.

    For the section 6.1 robot (3 legs of 3 dyads), the home of
    ``thesis_errors.json`` (platform parallel to B at z = 650 mm). For other
    robots: from 32 seeded joint configurations, the leg ends are moved
    continuously onto the platform points rigidly fitted to them; the best
    conditioned closed configuration is the home.

    Raises
    ------
    ValueError
        If no consistent home pose is found (pass ``home=`` explicitly).
    """
    home = thesis_errors()["home"]
    q_home = robot.flatten_q(home["joint_values"]) if robot.leg_sizes == (3, 3, 3) else None
    if q_home is not None:
        T = np.array(home["T_base_platform"], dtype=float)
        q, ok = solve_legs(robot, T[None], q_home[None])
        if ok[0]:
            return T, q[0]
    # Generic robot: from seeded joint configurations, move the leg ends
    # continuously onto the platform points fitted to them, and keep the best
    # conditioned result.
    rng = np.random.default_rng(0)
    lo = np.where(np.isfinite(robot.limits[:, 0]), robot.limits[:, 0], -1.0)
    hi = np.where(np.isfinite(robot.limits[:, 1]), robot.limits[:, 1], 1.0)
    q = rng.uniform(np.maximum(lo, -1.0), np.minimum(hi, 1.0), (32, robot.n_joints))
    p0 = robot.leg_end_positions(q)
    T = fit_platform(robot, p0)
    p1 = se3.transform_points(T[:, None], np.asarray(robot.platform_points, dtype=float))
    ok = np.ones(len(q), dtype=bool)
    for t in np.linspace(0.1, 1.0, 10):
        q, ok_t = _solve_points(robot, (1 - t) * p0 + t * p1, q, 1e-11, 30)
        ok &= ok_t
        q[~ok] = 0.0  # keep dead candidates finite; they are dropped below
    ok &= np.all((q >= robot.limits[:, 0]) & (q <= robot.limits[:, 1]), axis=1)
    if not ok.any():
        raise ValueError("home: no consistent home pose found for this robot; give one")
    cond = np.full(len(q), np.inf)
    cond[ok] = conditioning(robot, q[ok])
    k = int(np.argmin(cond))
    if not np.isfinite(cond[k]):
        raise ValueError("home: every home pose found is singular; give one")
    return T[k], q[k]


def fit_platform(robot: Robot, p: Array) -> Array:
    """Least-squares rigid fit of the platform points onto leg ends p (P, N, 3) -> (P, 4, 4).

    T_{B,A} of eqs. 4.22-4.25: :func:`kinematics.fk.rigid_fit` of ``p''_i`` onto ``p``
    (kept under this name for :mod:`calibration.metrics` and the service).
    """
    T, _ = rigid_fit(np.asarray(robot.platform_points, dtype=float), np.asarray(p, dtype=float))
    return T


def solve_legs(
    robot: Robot,
    T_base_platform: ArrayLike,
    q0: ArrayLike,
    tol: float = 1e-11,
    max_iter: int = 50,
) -> tuple[Array, NDArray[np.bool_]]:
    """Joints that put every leg end on its platform point ``T_{B,A} p''_i``.

    Batched Newton iteration (least-squares step for legs with more than 3
    joints) from ``q0``, on :func:`calibration.error_model.joint_jacobian`.

    Parameters
    ----------
    T_base_platform : array, shape (P, 4, 4)
    q0 : array, shape (P, n_joints) or (n_joints,)
        Start (e.g. the home joints); picks the branch.

    Returns
    -------
    q : array, shape (P, n_joints)
        Solved joints; NaN where not converged.
    ok : array, shape (P,) bool
        Converged to ``tol`` mm on every leg.
    """
    # Not kinematics.ik: a warm start from q0 keeps its branch (module docstring).
    T = np.asarray(T_base_platform, dtype=float)
    P = T.shape[0]
    q = np.array(np.broadcast_to(np.asarray(q0, dtype=float), (P, robot.n_joints)))
    target = se3.transform_points(T[:, None], np.asarray(robot.platform_points, dtype=float))
    return _solve_points(robot, target, q, tol, max_iter)


def _solve_points(
    robot: Robot, target: Array, q: Array, tol: float, max_iter: int
) -> tuple[Array, NDArray[np.bool_]]:
    """Newton iteration of every leg towards its target point (P, N, 3), in place on q."""
    P = q.shape[0]
    # step caps: 0.5 rad for revolute joints, 50 mm for prismatic ones, so that a
    # far start does not jump branches
    cap = np.where(np.asarray(robot.revolute_mask, dtype=bool), 0.5, 50.0)
    err = np.full(P, np.inf)
    for _ in range(max_iter):
        p, Jq = joint_jacobian(robot, q)
        r = target - p  # (P, N, 3)
        err = np.abs(r).max(axis=(1, 2))
        todo = err > tol
        if not todo.any():
            break
        for i in range(robot.n_legs):
            s = robot.leg_slice(i)
            J = Jq[todo, i][..., s]  # (P', 3, n_i)
            step = np.einsum("pij,pj->pi", np.linalg.pinv(J), r[todo, i])
            ratio = (np.abs(step) / cap[s]).max(axis=-1, keepdims=True)
            step /= np.maximum(ratio, 1.0)
            q[todo, s] += step
    ok: NDArray[np.bool_] = np.isfinite(err) & (err <= tol * 10) & np.all(np.isfinite(q), axis=1)
    q[~ok] = np.nan
    return q, ok


def conditioning(robot: Robot, q: Array) -> Array:
    """Worst column-equilibrated condition number of the leg and closed-loop Jacobians, (P,).

    Closed loop: for every leg ``Jq_passive dq_p - [I, -hat(p_i)] xi = -Jq_act dq_a``,
    unknowns the passive joints and the platform twist ``xi``; singular where
    the numerical forward kinematics (section 4.2.1) is.
    """
    p, Jq = joint_jacobian(robot, q)
    P, N = p.shape[:2]
    passive = robot.passive_mask
    n_pas = int(passive.sum())
    A = np.zeros((P, 3 * N, 6 + n_pas))
    worst = np.zeros(P)
    for i in range(N):
        s = robot.leg_slice(i)
        Ji = Jq[:, i][..., s]
        worst = np.maximum(worst, _cond(Ji))
        A[:, 3 * i : 3 * i + 3, :3] = -np.eye(3)
        A[:, 3 * i : 3 * i + 3, 3:6] = se3.hat3(p[:, i])
    A[..., 6:] = Jq.reshape(P, 3 * N, robot.n_joints)[..., passive]
    if A.shape[-2] >= A.shape[-1]:
        worst = np.maximum(worst, _cond(A))
    return worst


def _cond(M: Array) -> Array:
    norms = np.linalg.norm(M, axis=-2, keepdims=True)
    Ms = M / np.maximum(norms, 1e-300)
    sv = np.linalg.svd(Ms, compute_uv=False)
    with np.errstate(divide="ignore"):
        c: Array = sv[..., 0] / sv[..., -1]
    return np.where(np.isfinite(c), c, np.inf)


def box_poses(
    robot: Robot,
    home: tuple[Array, Array],
    ranges: PoseRanges,
    rng: np.random.Generator,
    m: int,
) -> tuple[Array, Array, NDArray[np.bool_]]:
    """``m`` platform poses uniform in the box ``ranges`` around ``home``, solved on ``robot``.

    Returns the poses T_{B,A} (m, 4, 4), the joints (m, n_joints) and ``ok``
    (m,): every leg solved within its joint limits.
    """
    T_home, q_home = home
    lo, hi = robot.limits[:, 0], robot.limits[:, 1]
    dp = rng.uniform(-1, 1, (m, 3)) * np.asarray(ranges.position)
    dr = rng.uniform(-1, 1, (m, 3)) * np.asarray(ranges.rotation)
    T = np.broadcast_to(T_home, (m, 4, 4)).copy()
    T[:, :3, :3] = se3.exp_so3(dr) @ T_home[:3, :3]
    T[:, :3, 3] += dp
    q, ok = solve_legs(robot, T, q_home)
    ok &= np.all((q >= lo) & (q <= hi), axis=1, where=np.isfinite(q))
    return T, q, ok


def sample_poses(
    robot: Robot,
    n_poses: int,
    seed: int,
    *,
    home: tuple[ArrayLike, ArrayLike] | None = None,
    ranges: PoseRanges | None = None,
    max_cond: float = 30.0,
    max_rounds: int = 20,
) -> tuple[Array, Array]:
    """Reproducible platform poses inside the workspace of ``robot`` and their joints.

    Draws T_{B,A} = (home position + u_p, exp(u_r) R_home), ``u`` uniform in
    ``ranges`` (seeded), solves the joints with :func:`solve_legs` from the
    home joints, keeps poses that converged, lie within the joint limits and
    have a conditioning below ``max_cond``.

    Returns
    -------
    T_base_platform : array, shape (n_poses, 4, 4)
    q : array, shape (n_poses, n_joints)
        Exact joint values of ``robot`` at those poses.

    Raises
    ------
    ValueError
        If ``n_poses`` < 1 or not enough valid poses are found.
    """
    if int(n_poses) != n_poses or n_poses < 1:
        raise ValueError(f"poses: {n_poses} must be a positive integer")
    ranges = ranges or PoseRanges()
    T_home, q_home = home if home is not None else default_home(robot)
    T_home = np.asarray(T_home, dtype=float)
    q_home = np.asarray(q_home, dtype=float)
    rng = np.random.default_rng(seed)
    Ts, qs = [], []
    have = 0
    for _ in range(max_rounds):
        m = max(2 * (n_poses - have), 8)
        T, q, ok = box_poses(robot, (T_home, q_home), ranges, rng, m)
        ok[ok] &= conditioning(robot, q[ok]) < max_cond
        Ts.append(T[ok])
        qs.append(q[ok])
        have += int(ok.sum())
        if have >= n_poses:
            break
    if have < n_poses:
        raise ValueError(
            f"poses: only {have} of {n_poses} sampled poses are reachable and well "
            "conditioned; narrow the ranges or raise max_cond"
        )
    return np.concatenate(Ts)[:n_poses], np.concatenate(qs)[:n_poses]


# -------------------------------------------------------------------- session
def noisy_readings(
    true_robot: Robot,
    q_true: Array,
    T_base_platform: Array,
    kind: SessionKind,
    noise: NoiseModel,
    seed: int,
) -> tuple[Array, Array | None]:
    """What the sensors read at exact poses: ``(q, T_world_tool)``.

    ``q`` is ``q_true`` (P, n_joints) with the passive-encoder and actuated
    noise of ``noise``; end-effector sessions also get the CMM tool poses
    T_{B0,E} with eq. 6.1's noise (None otherwise), then ``noise.tracker``'s if
    set (NaN rows: poses the tracker lost). The noise comes from its own stream
    (``default_rng([seed, 1])``), so the poses do not depend on it.
    """
    rng = np.random.default_rng([seed, 1])
    q = q_true.copy()
    act: NDArray[np.bool_] = np.asarray(true_robot.actuated_mask, dtype=bool)
    P = q.shape[0]
    q[:, ~act] += noise.passive.sample(rng, (P, int((~act).sum())))
    q[:, act] += noise.actuated.sample(rng, (P, int(act.sum())))
    T_tool = None
    if kind == "end-effector":
        T_exact = true_robot.T_world_base @ T_base_platform @ true_robot.T_platform_tool
        T_tool = cmm_noise(T_exact, rng, noise.cmm_position, noise.cmm_orientation)
        if noise.tracker is not None:
            T_tool = noise.tracker.measure(T_tool, rng)
    return q, T_tool


def simulate_session(
    true_robot: Robot,
    n_poses: int,
    seed: int,
    *,
    kind: SessionKind = "self-calibration",
    noise: NoiseModel | None = None,
    home: tuple[ArrayLike, ArrayLike] | None = None,
    ranges: PoseRanges | None = None,
    known_platform_poses: bool = False,
    robot_name: str = "",
    max_cond: float = 30.0,
) -> Session:
    """One simulated measurement session on ``true_robot``.

    Parameters
    ----------
    true_robot : Robot
        From :func:`make_true_robot`.
    n_poses, seed : int
        Number of poses; seed of the pose sampling and of the noise.
    kind : "self-calibration" or "end-effector"
        End-effector sessions also carry the CMM tool poses T_{B0,E} (eq. 6.1 noise).
    noise : NoiseModel, default noise-free
    known_platform_poses : bool
        Put the true T_{B,A} into ``session.T_base_platform`` (the setting of
        section 6.1.4).
    robot_name : str
        Name recorded in the session (the nominal robot's name).

    Returns
    -------
    Session
        ``q`` holds the readings (commands + encoder values, with noise);
        ``meta`` holds ``simulated`` (seed, noise), ``T_base_platform_true``
        (P, 4, 4) and ``q_true`` (P, n_joints), the noise-free readings. Poses a
        ``noise.tracker`` lost are left out (fewer than ``n_poses``), their indices
        among the sampled poses in ``meta["tracker_dropouts"]``.
    """
    if kind not in ("self-calibration", "end-effector"):
        raise ValueError(f"kind: {kind!r} must be self-calibration or end-effector")
    noise = noise or NoiseModel()
    T, q_true = sample_poses(true_robot, n_poses, seed, home=home, ranges=ranges, max_cond=max_cond)
    # separate stream for the noise: the poses do not depend on the noise model
    q, T_tool = noisy_readings(true_robot, q_true, T, kind, noise, seed)
    extra: dict[str, Any] = {}
    if T_tool is not None and noise.tracker is not None:
        seen = np.all(np.isfinite(T_tool), axis=(1, 2))
        extra["tracker_dropouts"] = [int(k) for k in np.flatnonzero(~seen)]
        q, q_true, T, T_tool = q[seen], q_true[seen], T[seen], T_tool[seen]
    return Session(
        kind=kind,
        q=q,
        T_world_tool=T_tool,
        T_base_platform=T.copy() if known_platform_poses else None,
        robot=robot_name,
        meta={
            "simulated": {"seed": int(seed), "noise": noise.to_dict(), "n_poses": int(n_poses)},
            "T_base_platform_true": T,
            "q_true": q_true,
            **extra,
        },
    )


def truth_document(nominal: Robot, true_robot: Robot, errors: TrueErrors) -> dict[str, Any]:
    """``parcal.truth/1``: the simulated true robot and its errors (for validation)."""
    return {
        "format": TRUTH_FORMAT,
        "nominal_robot": nominal.name,
        "true_robot": true_robot.to_dict(),
        "errors": errors.to_dict(),
        "units": {"length": "mm", "angle": "rad"},
    }
