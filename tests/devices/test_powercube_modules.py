"""PowerCube protocol encoding, module simulator, and module faults seen by the gateway."""

from __future__ import annotations

import struct
import time

import can
import numpy as np
import pytest

from devices.powercube import protocol as pc
from devices.powercube.gateway import GatewayError, ModuleError, ModuleTimeout
from devices.powercube.module_sim import ModuleFault, ModuleSim
from devices.powercube.sim import simulated_link, thesis_true_robot
from kinematics.examples import thesis_robot


def test_identifiers_and_payload_layout() -> None:
    m = pc.get_param(5, pc.PAR_ACT_FPOS)
    assert (m.arbitration_id, bytes(m.data), m.is_extended_id) == (0x0C5, b"\x0a\x3c", False)
    m = pc.set_motion(31, 1.25)
    assert m.arbitration_id == 0x0FF
    assert bytes(m.data) == b"\x0b\x04" + struct.pack("<f", 1.25)
    assert bytes(m.data)[2:] == bytes.fromhex("0000a03f")  # 1.25 as little-endian float32
    m = pc.set_param(2, pc.PAR_ACT_STATE, -2)
    assert bytes(m.data) == b"\x08\x27" + bytes.fromhex("feffffff")  # int32 little-endian
    assert pc.command(None, pc.CMD_HALT).arbitration_id == 0x100
    assert bytes(pc.command(3, pc.CMD_WATCHDOG).data) == b"\x07"
    with pytest.raises(ValueError, match="module_id"):
        pc.get_param(32, pc.PAR_ACT_FPOS)
    with pytest.raises(ValueError, match="value"):
        pc.set_motion(1, float("nan"))
    with pytest.raises(ValueError, match="cmd"):
        pc.command(1, pc.CMD_SET_MOTION)


def test_parse_reply_and_state_names() -> None:
    r = pc.parse_reply(
        can.Message(
            arbitration_id=0x0A4,
            data=b"\x0a\x62" + struct.pack("<f", -0.5) + b"\x09\x00",
            is_extended_id=False,
        )
    )
    assert r is not None and r.module_id == 4 and r.par == pc.PAR_ACT_FPOSSTATEDIO
    assert r.fpos_state_dio() == (-0.5, 0x09, 0)
    assert pc.parse_reply(can.Message(arbitration_id=0x0C4, data=b"\x0a\x3c")) is None
    assert pc.parse_reply(can.Message(arbitration_id=0x0A0, data=b"\x00")) is None  # id 0
    assert pc.state_names(pc.STATE_ERROR | pc.STATE_TOW_ERROR) == ["ERROR", "TOW_ERROR"]
    assert pc.short_state(pc.STATE_HOME_OK | pc.STATE_MOTION) == pc.SHORT_HOME | pc.SHORT_MOTION


def test_module_moves_at_its_speed_and_reports_state() -> None:
    m = ModuleSim(1, position=0.0, max_vel=2.0)
    ack = m.handle(pc.set_motion(1, 1.0), now=100.0)
    assert ack is not None and ack[2] & pc.SHORT_MOTION
    m.update(100.25)
    assert m.position == pytest.approx(0.5)
    assert m.state(100.25) & pc.STATE_MOTION
    assert not m.state(100.6) & pc.STATE_MOTION
    assert m.position == 1.0 and m.state_bits & pc.STATE_RAMP_END
    rep = m.handle(pc.get_param(1, pc.PAR_ACT_FPOS), now=101.0)
    assert rep == b"\x0a\x3c" + struct.pack("<f", 1.0)
    # beyond the soft limit: refused with ERROR | BEYOND_SOFT, no motion
    m.handle(pc.set_motion(1, 4.0), now=102.0)
    assert m.state_bits & pc.STATE_BEYOND_SOFT and m.position == 1.0
    m.handle(pc.command(1, pc.CMD_RESET), now=102.1)
    assert not m.state_bits & pc.STATE_ERROR
    # HALT freezes a motion part way
    m.handle(pc.set_motion(1, 0.0), now=103.0)
    m.handle(pc.command(1, pc.CMD_HALT), now=103.1)
    assert m.position == pytest.approx(0.8) and m.state_bits & pc.STATE_HALTED
    assert m.handle(pc.set_motion(1, 0.0), now=103.2)[2] & pc.SHORT_HALT  # type: ignore[index]


def test_module_watchdog_expiry_halts_with_comm_error() -> None:
    m = ModuleSim(2, watchdog_timeout=0.1)
    m.handle(pc.command(2, pc.CMD_WATCHDOG), now=10.0)
    assert not m.state(10.05) & pc.STATE_ERROR
    m.handle(pc.command(None, pc.CMD_WATCHDOG), now=10.08)  # broadcast feeds it too
    assert not m.state(10.15) & pc.STATE_ERROR
    assert m.state(10.3) & (pc.STATE_COMM_ERROR | pc.STATE_HALTED) == (
        pc.STATE_COMM_ERROR | pc.STATE_HALTED
    )


def test_collect_session_reads_actuated_and_passive_joints() -> None:
    true = thesis_true_robot()
    with simulated_link(controller_kwargs={"module_speed": 8.0}) as link:
        gw = link.gateway
        gw.connect()
        q0 = gw.read_actuated()
        plan = q0 + np.array([[0.0] * 6, [0.04, -0.03, 0.02, 0.03, -0.02, 0.01], [-0.03] * 6])
        s = gw.collect_session(plan)
        assert s.kind == "self-calibration" and s.q.shape == (3, 9)
        np.testing.assert_allclose(s.q[:, true.actuated_mask], plan, atol=1e-6)  # float32 wire
        # The passive readings close the TRUE robot's loops: its leg ends form the platform.
        fk = pytest.importorskip("kinematics.fk")
        assert np.all(fk.forward_sensor(true, s.q).fit_residual < 1e-6)
        nominal = thesis_robot()
        assert np.all(fk.forward_sensor(nominal, s.q).fit_residual > 1e-3)
        with pytest.raises(ValueError, match="pose_plan"):
            gw.collect_session(np.zeros((2, 5)))


def test_silent_module_is_a_clear_error() -> None:
    # an injected short deadline: a silent module is waited for until it, not longer
    with simulated_link(
        module_faults={4: ModuleFault(silent=True)}, gateway_kwargs={"deadline": 0.5}
    ) as link:
        t0 = time.monotonic()
        with pytest.raises(GatewayError, match=r"found 5 \(\[1, 2, 3, 5, 6\]\).*6 actuated"):
            link.gateway.connect()
        with pytest.raises(
            ModuleTimeout, match=r"module 4: no reply to GET_EXTENDED STATE within .* tries\)"
        ) as err:
            link.gateway.module_state(4)
        assert err.value.tries >= 2  # resent with backoff, then given up at the deadline
        assert time.monotonic() - t0 < 30.0  # bounded by the deadline (generous for a busy host)


def test_tow_error_during_motion_is_a_clear_error() -> None:
    with simulated_link(module_faults={2: ModuleFault(tow_error=True)}) as link:
        gw = link.gateway
        gw.connect()
        with pytest.raises(ModuleError, match=r"module 2: .*TOW_ERROR") as err:
            gw.move_to(gw.read_actuated() + 0.1)
        assert err.value.state & pc.STATE_TOW_ERROR
        # RESET clears it and the module moves again
        gw.module_command(2, pc.CMD_RESET)
        target = gw.read_actuated() + 0.02
        np.testing.assert_allclose(gw.move_to(target), target, atol=1e-6)


def test_a_slow_motion_is_waited_for_until_the_open_deadline() -> None:
    """move_to's default wait is the open deadline block (one for a whole collection), not
    the gateway's per-request default: a host that delays the motion does not fail it."""
    with simulated_link(
        controller_kwargs={"module_speed": 0.1}, gateway_kwargs={"deadline": 0.3}
    ) as link:
        gw = link.gateway
        gw.connect()
        target = gw.read_actuated() + 0.06  # 0.6 s at 0.1 rad/s: longer than 0.3 s
        with pytest.raises(GatewayError, match=r"still in motion after 0\.3 s"):
            gw.move_to(target)
        target = target + 0.06
        with gw.deadline(120.0):  # a hang guard, not a speed bound
            np.testing.assert_allclose(gw.move_to(target), target, atol=1e-6)


def test_slow_replies_are_waited_for_within_the_deadline() -> None:
    """A reply slower than the first try's timeout still counts: the request is resent with a
    growing timeout, and a late reply to an earlier copy is taken."""
    with simulated_link(
        module_faults={3: ModuleFault(reply_delay=0.2)}, gateway_kwargs={"module_timeout": 0.02}
    ) as link:
        assert link.gateway.connect() == [1, 2, 3, 4, 5, 6]
        assert np.isfinite(link.gateway.read_actuated()).all()
    with (
        simulated_link(
            module_faults={3: ModuleFault(reply_delay=0.2)},
            gateway_kwargs={"module_timeout": 0.02, "module_tries": 1},
        ) as link,
        pytest.raises(ModuleTimeout, match=r"module 3: no reply .* within \d+ ms \(1 try\)"),
    ):
        link.gateway.module_state(3)
    # beyond an injected deadline: a clear timeout naming the time waited
    with (
        simulated_link(module_faults={3: ModuleFault(reply_delay=5.0)}) as link,
        pytest.raises(ModuleTimeout, match=r"module 3: no reply .* tries\)"),
        link.gateway.deadline(0.3),
    ):
        link.gateway.module_state(3)


def test_module_in_error_at_connect_is_reported() -> None:
    with simulated_link() as link:
        link.controller.bank.modules[6].state_bits |= pc.STATE_ERROR | pc.STATE_POWERFAULT
        with pytest.raises(ModuleError, match=r"module 6: in error state.*POWERFAULT"):
            link.gateway.connect()


def test_gateway_watchdog_keeps_modules_alive_and_its_loss_halts_them() -> None:
    with simulated_link() as link:
        gw = link.gateway
        gw.connect()
        # generous times: a feeder thread on a loaded host may run late by a few 100 ms
        for m in link.controller.bank.modules.values():
            m.watchdog_timeout = 1.5
        gw.start_watchdog(period=0.05)
        time.sleep(2.0)
        assert np.isfinite(gw.read_actuated()).all()  # fed: no error
        gw.stop_watchdog()
        time.sleep(2.5)
        with pytest.raises(ModuleError, match=r"module 1: .*COMM_ERROR"):
            gw.read_actuated()
        with pytest.raises(ValueError, match="period"):
            gw.start_watchdog(0.0)


def test_lost_module_frames_are_resent() -> None:
    """A lost request or reply is resent (module commands are idempotent); one try is not enough."""
    from devices.powercube.faults import FaultConfig

    lossy = FaultConfig(drop=0.2, seed=3)
    with simulated_link(gateway_faults=lossy, gateway_kwargs={"module_timeout": 0.02}) as link:
        link.gateway.connect()
        for _ in range(20):
            assert np.isfinite(link.gateway.read_actuated()).all()
    with (
        simulated_link(
            gateway_faults=lossy, gateway_kwargs={"module_timeout": 0.02, "module_tries": 1}
        ) as link,
        pytest.raises((ModuleTimeout, GatewayError)),
    ):
        link.gateway.connect()
        for _ in range(20):
            link.gateway.read_actuated()
    with (
        pytest.raises(ValueError, match="module_tries"),
        simulated_link(gateway_kwargs={"module_tries": 0}),
    ):
        pass


def test_encoder_readings_follow_the_mechanism_continuously() -> None:
    """After a long move the simulated encoders stay on the assembly mode the robot started
    in: the coarse continuation agrees with a fine one, and the loops close."""
    from devices.powercube.controller_sim import solve_passive, solve_passive_path
    from kinematics.examples import thesis_errors

    robot = thesis_robot()
    home = robot.flatten_q(thesis_errors()["home"]["joint_values"])
    act, pas = robot.actuated_mask, robot.passive_mask
    rng = np.random.default_rng(5)
    for _ in range(3):
        target = home[act] + rng.uniform(-0.35, 0.35, act.sum())
        coarse = solve_passive_path(robot, home[act], target, home[pas])
        fine = solve_passive_path(robot, home[act], target, home[pas], max_step=0.005)
        np.testing.assert_allclose(coarse, fine, atol=1e-9)
        q = home.copy()
        q[act], q[pas] = target, coarse
        ends = robot.leg_end_positions(q)
        d = np.linalg.norm(np.roll(ends, -1, axis=0) - ends, axis=1)
        np.testing.assert_allclose(d, robot.platform_distances, atol=1e-8)
    # a long move on which one solve from the old readings jumps to another assembly mode
    target = home[act] + np.array([0.379, 0.001, -0.846, -0.023, -0.574, -0.735])
    fine = solve_passive_path(robot, home[act], target, home[pas], max_step=0.005)
    coarse = solve_passive_path(robot, home[act], target, home[pas])
    np.testing.assert_allclose(coarse, fine, atol=1e-9)
    jumped = solve_passive(robot, target, home[pas])
    assert np.max(np.abs(jumped - fine)) > 0.5
    # zero-length move: the plain solve
    np.testing.assert_allclose(
        solve_passive_path(robot, home[act], home[act], home[pas]),
        solve_passive(robot, home[act], home[pas]),
        atol=1e-12,
    )


def test_nothing_is_sent_after_the_deadline() -> None:
    from devices.powercube.gateway import ControllerTimeout

    with simulated_link() as link:
        gw = link.gateway
        gw.connect()
        with gw.deadline(0.05):
            time.sleep(0.1)
            with pytest.raises(ModuleTimeout, match="module 1: the deadline passed before"):
                gw.read_actuated()
            with pytest.raises(ControllerTimeout, match="the deadline passed before READ_ENC"):
                gw.read_encoders()
            assert gw.time_left() == 0.0
        assert gw.time_left() is None
        with pytest.raises(ValueError, match="deadline"):
            gw.deadline(0.0).__enter__()
