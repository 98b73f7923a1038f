"""Device I/O of the workflow's steps: the PowerCube gateway, driving the robot, the tracker.

Only a worker runs these (the collect and deploy steps); the CAN transport is
imported when a gateway is opened, so the API process, which never runs a
step, never loads it.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from kinematics.robot import Robot
from service.workflows.engine import StepFailed

#: A measuring device: joint readings (P, n_joints) -> measured tool poses T_{B0,E} (P, 4, 4).
Tracker = Callable[[np.ndarray], np.ndarray]

#: Largest actuated joint change between two readings while driving (rad, mm): the
#: controller solves the closure from its previous solution, so short moves keep the
#: robot on one assembly mode (a long jump can land the solver on the flipped one).
MAX_STEP = {"revolute": 0.1, "prismatic": 5.0}


def default_gateway(controller: str, robot: Robot) -> Any:
    """A gateway on ``controller`` (``hub://...``); module replies may take 0.5 s under load.

    The gateway owns the bus it opens here: its ``close()`` also shuts the bus down (a
    Gateway never closes the bus it is given), so no socket or reader thread outlives a
    step, and no ``HubBus was not properly shut down`` warning appears at exit.
    """
    from devices.powercube.gateway import Gateway
    from devices.powercube.transport import open_bus

    bus = open_bus(controller)
    try:
        gw = Gateway(bus, robot, module_timeout=0.5)
    except BaseException:
        bus.shutdown()
        raise
    close_gateway = gw.close

    def close() -> None:
        try:
            close_gateway()
        finally:
            bus.shutdown()

    gw.close = close  # type: ignore[method-assign]
    return gw


def simulated_tracker(spec: str, nominal: Robot) -> Tracker:
    """A tracker on the thesis true robot (Tables 6.1-6.2), the robot that
    ``parcal controller-sim --errors thesis`` simulates.

    ``simulated:thesis``: noise-free. ``simulated:thesis:NOISE``: with the noise and
    dropouts of :meth:`calibration.tracker.TrackerNoise.parse` (a preset such as
    ``laser-tracker`` and/or ``key=value`` items, ``seed=N`` for the noise stream,
    default 0), e.g. ``simulated:thesis:laser-tracker,dropout=0.05,seed=3``. A pose the
    tracker lost is NaN in the result.
    """
    from calibration.simulation import fit_platform, make_true_robot, thesis_true_errors
    from calibration.tracker import TrackerNoise

    name, _, noise_spec = spec.partition(":")[2].partition(":")
    if spec.partition(":")[0] != "simulated" or name != "thesis":
        raise StepFailed(
            f"tracker: unknown simulated tracker {spec!r} "
            "(known: simulated:thesis, simulated:thesis:NOISE)"
        )
    items = [t for t in noise_spec.split(",") if not t.strip().startswith("seed=")]
    seeds = [t.strip()[5:] for t in noise_spec.split(",") if t.strip().startswith("seed=")]
    try:
        noise = TrackerNoise.parse(",".join(items))
        seed = int(seeds[-1]) if seeds else 0
    except ValueError as exc:
        raise StepFailed(f"tracker: {spec!r}: {exc}") from None
    true = make_true_robot(nominal, thesis_true_errors())
    rng = np.random.default_rng([seed, 2])

    def measure(q: np.ndarray) -> np.ndarray:
        T_bp = fit_platform(true, true.leg_end_positions(q))
        exact: np.ndarray = true.T_world_base @ T_bp @ true.T_platform_tool
        return noise.measure(exact, rng)

    return measure


def motion_steps(robot: Robot, start: np.ndarray, targets: Any) -> list[int]:
    """Moves :func:`drive_and_read` makes to reach each of ``targets`` (P, n_act) in turn
    from ``start`` (n_act,): steps of at most :data:`MAX_STEP` per joint (at least one)."""
    act = np.asarray(robot.actuated_mask, dtype=bool)
    twists = np.array([d.twist for leg in robot.legs for d in leg.dyads])[act]
    revolute = np.linalg.norm(twists[:, 3:], axis=1) > 0.5
    limit = np.where(revolute, MAX_STEP["revolute"], MAX_STEP["prismatic"])
    tg = np.atleast_2d(np.asarray(targets, dtype=float))
    prev = np.vstack([np.asarray(start, dtype=float)[None, :], tg[:-1]])
    n = np.ceil(np.max(np.abs(tg - prev) / limit, axis=1)).astype(int)
    return [max(1, int(k)) for k in n]


def drive_and_read(gw: Any, robot: Robot, start: np.ndarray, targets: Any) -> np.ndarray:
    """Drive the robot from ``start`` through ``targets`` (P, n_act) and read every joint.

    Between two poses the motion is cut into steps of at most :data:`MAX_STEP` per
    joint, with an encoder reading after each (what a controller that follows the
    motion continuously does). Returns the joint readings (P, n_joints).
    """
    cur = np.asarray(start, dtype=float)
    tg = np.asarray(targets, dtype=float)
    out = []
    for target, n in zip(tg, motion_steps(robot, cur, tg), strict=True):
        for k in range(1, n):
            gw.move_to(cur + (target - cur) * (k / n))
            gw.read_encoders()
        gw.move_to(target)
        out.append(gw.read_joints())
        cur = target
    return np.array(out)
