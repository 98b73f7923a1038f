"""Random robots of the thesis's leg families, for property tests and studies.

A 6-DOF dyad robot of N legs (3 <= N <= 6), each leg three 1-DOF joints and a
spherical joint (the mobility count of eq. 3.1, ``M = 6 - 3N + sum n_i``, needs
``sum n_i = 3N``), six of the joints actuated (section 3.2). Leg structures are
drawn from the families of chapter 3 (``R`` revolute, ``P`` prismatic; upper
case actuated, lower case passive with an encoder; passive joints are revolute):

- two actuated joints: ``RrR`` (the section 6.1 leg), ``RRr``, ``PRr``, ``PrR``;
- one actuated joint: ``rrP`` (a U-P-S leg with an encoder on each U axis),
  ``rPr``, ``Rrr``.

The geometry is drawn around a home pose that closes by construction: the
platform parallel to the base at height ``H``; base sockets and platform points
on circles (radii, azimuths and heights jittered); each leg's joints on a random
path from its socket to its platform point, with random revolute axes (kept
away from the links, so that no axis passes through the sphere centre) and
prismatic axes along the leg. At the home, every joint value is 0. Robots whose
legs do not have full rank (:func:`kinematics.modules.six_dof_problems`) or whose
home is badly conditioned are drawn again.

Written by hand: no library generates parallel-robot structures.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calibration.session import Session
from kinematics import se3
from kinematics.modules import six_dof_problems
from kinematics.robot import Dyad, Leg, Robot
from kinematics.se3 import Array

#: Leg structures by number of actuated joints (upper case: actuated).
FAMILIES: dict[int, tuple[str, ...]] = {2: ("RrR", "RRr", "PRr", "PrR"), 1: ("rrP", "rPr", "Rrr")}

#: Platform-pose box around the home the drawn robots are checked to reach (mm, rad).
RANGES = {"position": (40.0, 40.0, 30.0), "rotation": (0.12, 0.12, 0.15)}

#: Actuated joints per leg, by number of legs (six in all).
ACTUATED: dict[int, tuple[int, ...]] = {
    3: (2, 2, 2),
    4: (2, 2, 1, 1),
    5: (2, 1, 1, 1, 1),
    6: (1, 1, 1, 1, 1, 1),
}


@dataclass(frozen=True)
class RandomRobot:
    """A drawn robot, its home (T_{B,A} (4, 4), joints (n_joints,)) and leg structures."""

    robot: Robot
    home: tuple[Array, Array]
    structures: tuple[str, ...]


def _frame_with_z(z: Array, rng: np.random.Generator) -> Array:
    """A rotation matrix (3, 3) whose third column is the unit vector ``z``."""
    a = rng.normal(size=3)
    x = a - a.dot(z) * z
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


def _axis_off(d: Array, rng: np.random.Generator, min_angle: float = 0.6) -> Array:
    """A random unit axis at least ``min_angle`` rad away from the line of ``d``."""
    u = d / np.linalg.norm(d)
    while True:
        a = rng.normal(size=3)
        a /= np.linalg.norm(a)
        if abs(a.dot(u)) < np.cos(min_angle):
            return a


def _leg(structure: str, socket: Array, target: Array, rng: np.random.Generator, name: str) -> Leg:
    """One leg from ``socket`` to ``target`` (both in B, mm) closing at q = 0."""
    reach = target - socket
    L = float(np.linalg.norm(reach))
    # joint positions: the socket, then two points on a bent path towards the target
    side = _axis_off(reach, rng, 1.0)
    side -= side.dot(reach) / L**2 * reach
    side /= np.linalg.norm(side)
    pts = [socket]
    for f in (rng.uniform(0.15, 0.3), rng.uniform(0.5, 0.7)):
        pts.append(socket + f * reach + rng.uniform(0.15, 0.35) * L * side)
    pts.append(target)
    F_prev = np.eye(4)
    dyads = []
    for j, kind in enumerate(structure):
        link = pts[j + 1] - pts[j]
        z = link / np.linalg.norm(link) if kind in "Pp" else _axis_off(link, rng)
        F = se3.make_transform(_frame_with_z(z, rng), pts[j])
        twist = np.array([0, 0, 1.0, 0, 0, 0]) if kind in "Pp" else np.array([0, 0, 0, 0, 0, 1.0])
        lim = (-0.4 * L, 0.4 * L) if kind in "Pp" else (-np.pi, np.pi)
        dyads.append(Dyad(T0=se3.inv(F_prev) @ F, twist=twist, actuated=kind.isupper(), limits=lim))
        F_prev = F
    leg_end = se3.transform_points(se3.inv(F_prev), target)
    return Leg(dyads=tuple(dyads), leg_end=leg_end, name=name)


@dataclass(frozen=True)
class IdealCase:
    """A drawn robot with errors and its ideal sessions (the random-robot study's case)."""

    nominal: Robot
    true: Robot
    calibration: Session  # 60 self-calibration poses
    validation: Session  # 20 held-out self-calibration poses
    end_effector: Session  # 30 tool poses
    tool_validation: Session  # 20 held-out tool poses


def ideal_case(seed: int) -> IdealCase:
    """:func:`random_robot` ``seed`` with random errors of Tables 6.1-6.2's magnitudes on
    every parameter (platform points independent), and its noise-free sessions in the
    :data:`RANGES` box around its home (seeds ``seed``, +1000, +500, +1500)."""
    from calibration.simulation import (
        PoseRanges,
        make_true_robot,
        random_true_errors,
        simulate_session,
    )

    rr = random_robot(seed)
    nom = rr.robot
    true = make_true_robot(nom, random_true_errors(nom, seed, common_platform_shift=False))
    box = PoseRanges(**RANGES)

    def session(n: int, s: int, kind: str = "self-calibration") -> Session:
        return simulate_session(
            true,
            n,
            s,
            home=rr.home,
            ranges=box,
            max_cond=1000.0,
            kind=kind,  # type: ignore[arg-type]
        )

    return IdealCase(
        nom,
        true,
        session(60, seed),
        session(20, seed + 1000),
        session(30, seed + 500, "end-effector"),
        session(20, seed + 1500, "end-effector"),
    )


def held_out_errors(robot: Robot, q_true: Array) -> tuple[float, float]:
    """How well ``robot`` predicts exact joint readings ``q_true`` (P, n_joints).

    Returns (largest loop-closure error over every leg pair, mm; largest error of
    the passive joints its numerical FK (section 4.2.1) finds for the actuated
    values, rad or mm). The FK starts 1e-4 off the true passive values (on their
    assembly mode, and far enough that Newton's steps, not the start, make the
    answer); a pose whose FK fails counts as ``inf``.
    """
    from calibration import nonlinear as nl
    from kinematics.fk import forward

    act = robot.actuated_mask
    r, _ = nl.distance_residuals(robot, nl.layout_for(robot, False).zeros(), q_true)
    fk = forward(robot, q_true[:, act], q_true[:, ~act] + 1e-4, tol=1e-12)
    err = np.abs(fk.q[:, ~act] - q_true[:, ~act]).max(axis=1)
    err[~fk.converged] = np.inf
    return float(np.abs(r).max()), float(err.max())


def tool_errors(robot: Robot, true: Robot, q_true: Array, T_base_platform_true: Array) -> float:
    """Largest error (mm) of the tool position ``robot`` predicts for exact readings
    ``q_true`` (P, n_joints) against ``true``'s (platform poses ``T_base_platform_true``):
    numerical FK of the actuated values, then ``T_world_base T_base_platform T_platform_tool``;
    ``inf`` where the FK fails."""
    from kinematics.fk import forward

    act = robot.actuated_mask
    fk = forward(robot, q_true[:, act], q_true[:, ~act] + 1e-4, tol=1e-12)
    T = robot.T_world_base @ fk.T_base_platform @ robot.T_platform_tool
    Tt = true.T_world_base @ T_base_platform_true @ true.T_platform_tool
    err = np.linalg.norm(T[:, :3, 3] - Tt[:, :3, 3], axis=1)
    err[~fk.converged | ~np.isfinite(err)] = np.inf
    return float(err.max())


def random_robot(seed: int, n_legs: int | None = None, max_cond: float = 200.0) -> RandomRobot:
    """A random 6-DOF robot of the families above (seeded), with a closed home.

    Parameters
    ----------
    seed : int
    n_legs : int, optional
        3 to 6; drawn when not given.
    max_cond : float
        Largest accepted conditioning of the home (see
        ``calibration.simulation``'s closed-loop Jacobian).

    Returns
    -------
    RandomRobot
    """
    from calibration.simulation import PoseRanges, box_poses, conditioning

    rng = np.random.default_rng([seed, 14])
    N = int(rng.integers(3, 7)) if n_legs is None else int(n_legs)
    if N not in ACTUATED:
        raise ValueError(f"n_legs: {N}, must be 3 to 6")
    for _ in range(200):
        structures = tuple(str(rng.choice(FAMILIES[k])) for k in ACTUATED[N])
        R_base, R_plat = rng.uniform(250, 450), rng.uniform(120, 300)
        H = rng.uniform(400, 800)
        az0 = 2 * np.pi * np.arange(N) / N
        az_b = az0 + rng.uniform(-0.25, 0.25, N) * (2 * np.pi / N)
        az_p = az0 + rng.uniform(-0.25, 0.25, N) * (2 * np.pi / N)
        sockets = np.column_stack(
            [R_base * np.cos(az_b), R_base * np.sin(az_b), rng.uniform(0, 60, N)]
        )
        P = np.column_stack([R_plat * np.cos(az_p), R_plat * np.sin(az_p), rng.uniform(-20, 20, N)])
        targets = P + np.array([0.0, 0.0, H])
        legs = tuple(
            _leg(s, sockets[i], targets[i], rng, f"leg{i + 1}") for i, s in enumerate(structures)
        )
        T_tool = se3.make_transform(None, np.array([0.0, 0.0, rng.uniform(50, 250)]))
        T_wb = se3.make_transform(se3.exp_so3(rng.uniform(-0.3, 0.3, 3)), rng.uniform(-50, 50, 3))
        robot = Robot(
            legs=legs,
            platform_points=P,
            T_world_base=T_wb,
            T_platform_tool=T_tool,
            name=f"random-{seed}-{N}legs-{'-'.join(structures)}",
        )
        if six_dof_problems(robot):
            continue
        q_home = np.zeros(robot.n_joints)
        if float(conditioning(robot, q_home[None])[0]) > max_cond:
            continue
        T_home = se3.make_transform(None, np.array([0.0, 0.0, H]))
        # most of the pose box must be reachable and well conditioned (sessions sample it)
        _, q, ok = box_poses(robot, (T_home, q_home), PoseRanges(**RANGES), rng, 40)
        ok[ok] &= conditioning(robot, q[ok]) < 5 * max_cond
        if ok.mean() < 0.8:
            continue
        return RandomRobot(robot, (T_home, q_home), structures)
    raise ValueError(f"seed {seed}: no well-conditioned robot in 200 draws")
