"""An in-process simulated link: controller simulator + gateway on one ``virtual`` channel.

Used by the tests, the benchmark and (item 6) worker tasks that deploy to a
simulated robot::

    with simulated_link(bitrate=1_000_000) as link:
        outcome = link.gateway.push_model(calibrated, "v3", transfer_id=42)

The true robot defaults to the thesis robot with the preset errors of Tables
6.1-6.2 (:func:`calibration.simulation.make_true_robot`), the initially active
model to the nominal thesis robot, the modules start at the home pose.
"""

from __future__ import annotations

import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import numpy as np

from devices.powercube.controller_sim import ControllerSim
from devices.powercube.faults import FaultConfig, FaultyBus
from devices.powercube.gateway import Gateway
from devices.powercube.module_sim import ModuleFault
from devices.powercube.transport import CountingBus, medium_for, open_virtual_bus
from kinematics.robot import Robot
from kinematics.se3 import Array


def thesis_true_robot(nominal: Robot | None = None) -> Robot:
    """The thesis robot with the Table 6.1-6.2 errors (the full error model of calibration/)."""
    from kinematics.examples import thesis_robot

    nominal = thesis_robot() if nominal is None else nominal
    try:
        from calibration.simulation import make_true_robot, thesis_true_errors

        return make_true_robot(nominal, thesis_true_errors())
    except ImportError:  # pragma: no cover - calibration.simulation ships with parcal
        from devices.powercube.controller_sim import true_robot_from_errors
        from kinematics.examples import thesis_errors

        return true_robot_from_errors(nominal, thesis_errors())


def home_joints(robot: Robot) -> Array:
    """Home joint values (n_joints,) of ``robot`` (thesis home for the thesis layout)."""
    try:
        from calibration.simulation import default_home

        return np.asarray(default_home(robot)[1], dtype=float)
    except ImportError:  # pragma: no cover
        return np.zeros(robot.n_joints)


def start_controller_at_home(bus: Any, true: Robot, nominal: Robot, **kwargs: Any) -> ControllerSim:
    """A started :class:`~devices.powercube.controller_sim.ControllerSim` of ``true`` on ``bus``.

    Its joints start at ``nominal``'s home pose; ``kwargs`` go to the simulator
    (e.g. ``on_activate``, ``module_faults``). Raises ``ValueError`` for a robot it
    cannot drive.
    """
    home = home_joints(nominal)
    actuated, passive = home[nominal.actuated_mask], home[nominal.passive_mask]
    return ControllerSim(bus, true, nominal, q_act0=actuated, q_passive0=passive, **kwargs).start()


@contextmanager
def virtual_controller(
    true_robot: Robot | None = None, model: Robot | None = None, prefix: str = "parcal-ctl"
) -> Iterator[tuple[ControllerSim, str]]:
    """A controller simulator on a fresh in-process channel: (simulator, ``virtual://`` URL).

    The true robot and the layout default as for :func:`simulated_link`; the
    simulator is stopped and its bus closed afterwards.
    """
    from kinematics.examples import thesis_robot

    nominal = model if model is not None else thesis_robot()
    true = true_robot if true_robot is not None else thesis_true_robot(nominal)
    channel = f"{prefix}-{uuid.uuid4().hex[:10]}"
    bus = open_virtual_bus(channel)
    sim = start_controller_at_home(bus, true, nominal)
    try:
        yield sim, f"virtual://{channel}"
    finally:
        sim.stop()
        bus.shutdown()


@dataclass
class SimLink:
    controller: ControllerSim
    gateway: Gateway
    gateway_bus: CountingBus
    controller_bus: Any
    channel: str
    bitrate: int | None


@contextmanager
def simulated_link(
    true_robot: Robot | None = None,
    model: Robot | None = None,
    *,
    bitrate: int | None = None,
    controller_faults: FaultConfig | None = None,
    gateway_faults: FaultConfig | None = None,
    module_faults: dict[int, ModuleFault] | None = None,
    gateway_kwargs: dict[str, Any] | None = None,
    controller_kwargs: dict[str, Any] | None = None,
) -> Iterator[SimLink]:
    """Start a controller simulator and a gateway on a fresh in-process channel."""
    from kinematics.examples import thesis_robot

    nominal = model if model is not None else thesis_robot()
    true = true_robot if true_robot is not None else thesis_true_robot(nominal)
    channel = f"parcal-sim-{uuid.uuid4().hex}"
    cbus: Any = open_virtual_bus(channel, bitrate)
    if controller_faults is not None:
        cbus = FaultyBus(cbus, controller_faults)
    gbus: Any = open_virtual_bus(channel, bitrate)
    if gateway_faults is not None:
        gbus = FaultyBus(gbus, gateway_faults)
    gbus = CountingBus(gbus)
    ctl = start_controller_at_home(
        cbus, true, nominal, module_faults=module_faults, **(controller_kwargs or {})
    )
    gw: Gateway | None = None
    try:
        gw = Gateway(gbus, nominal, **(gateway_kwargs or {}))
        if bitrate is not None:
            medium_for(channel, bitrate).reset_counters()
        yield SimLink(ctl, gw, gbus, cbus, channel, bitrate)
    finally:
        if gw is not None:
            gw.close()
        ctl.stop()
        gbus.shutdown()
        cbus.shutdown()
