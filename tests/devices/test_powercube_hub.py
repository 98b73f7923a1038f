"""The cross-process CAN hub and ``parcal controller-sim`` as its own process."""

from __future__ import annotations

import json
import os
import subprocess
import tempfile
import time
from pathlib import Path

import can
import numpy as np
import pytest

from devices.powercube.controller_sim import tool_pose
from devices.powercube.gateway import Gateway
from devices.powercube.hub import HubBus, HubServer, pack_frame, parse_address, unpack_frame
from devices.powercube.sim import thesis_true_robot
from kinematics.examples import thesis_robot
from tests.conftest import PARCAL, controller_sim_process


def _parcal(*args: str) -> subprocess.CompletedProcess[str]:
    """``parcal ARGS``, its output captured."""
    return subprocess.run([PARCAL, *args], capture_output=True, text=True, timeout=60)


def _as(version: str, transfer_id: int) -> tuple[str, ...]:
    """The options of ``parcal powercube push`` naming the version and the transfer."""
    return ("--version", version, "--transfer-id", str(transfer_id))


def test_frame_record_round_trip() -> None:
    m = can.Message(arbitration_id=0x1ABCDE, data=b"\x01\x02\x03", is_extended_id=True)
    u = unpack_frame(pack_frame(m, 12.5))
    assert (u.arbitration_id, bytes(u.data), u.is_extended_id, u.timestamp) == (
        0x1ABCDE,
        b"\x01\x02\x03",
        True,
        12.5,
    )


def test_hub_broadcasts_to_the_other_clients_in_order() -> None:
    hub = HubServer(("127.0.0.1", 0)).start()
    a, b, c = HubBus(hub.address), HubBus(hub.address), HubBus(hub.address)
    try:
        for k in range(20):
            a.send(can.Message(arbitration_id=0x300, data=[k], is_extended_id=False))
        for bus in (b, c):
            got = [bus.recv(1.0) for _ in range(20)]
            assert [g.data[0] for g in got if g is not None] == list(range(20))
        assert a.recv(0.05) is None  # no echo to the sender
    finally:
        for bus in (a, b, c):
            bus.shutdown()
        hub.stop()


def test_hub_applies_the_bit_rate() -> None:
    with tempfile.TemporaryDirectory() as d:
        hub = HubServer(os.path.join(d, "hub.sock"), bitrate=125_000).start()
        a, b = HubBus(hub.address), HubBus(hub.address)
        assert a.bitrate == 125_000
        try:
            t0 = time.time()
            for k in range(40):
                a.send(can.Message(arbitration_id=0x300, data=[k] * 8, is_extended_id=False))
            got = [b.recv(1.0) for _ in range(40)]
            elapsed = time.time() - t0
            assert all(g is not None for g in got)
            assert elapsed >= 40 * 111 / 125_000  # at least the unstuffed frame bits
        finally:
            a.shutdown()
            b.shutdown()
            hub.stop()


def test_address_parsing_is_strict() -> None:
    assert parse_address("/tmp/x.sock", None) == "/tmp/x.sock"
    assert parse_address(None, 5000) == ("127.0.0.1", 5000)
    with pytest.raises(ValueError, match="exactly one"):
        parse_address("/tmp/x", 5000)
    with pytest.raises(ValueError, match=r"127\.0\.0\.1 only"):
        HubServer(("0.0.0.0", 0))


def test_controller_sim_process_accepts_a_push_over_the_hub() -> None:
    with tempfile.TemporaryDirectory() as d:
        sock = os.path.join(d, "pc.sock")
        sim_options = ("--bitrate", "1000000", "--errors", "thesis")
        with controller_sim_process(sock, *sim_options) as (proc, line):
            assert "6 modules, 3 encoders" in line
            bus = HubBus(sock)
            gw = Gateway(bus, thesis_robot())
            try:
                assert gw.connect() == [1, 2, 3, 4, 5, 6]
                true = thesis_true_robot()
                out = gw.push_model(true, "cal-x", transfer_id=5, timeout=30.0)
                assert out.status == "verified", out.detail
                assert gw.query_active().hash == out.model_hash
                q = gw.read_joints()
                np.testing.assert_allclose(gw.query_tool(), tool_pose(true, q), atol=1e-6)
            finally:
                gw.close()
                bus.shutdown()
            # the CLI client: bad models are refused, the pushed one stays active
            bad = true.to_dict()
            bad["legs"][0]["dyads"][1]["T0"][0][0] *= 1.01
            path = os.path.join(d, "bad.json")
            Path(path).write_text(json.dumps(bad))
            r = _parcal("powercube", "push", path, "--bus", f"hub://{sock}", *_as("bad", 6))
            # refused locally (the file is not a valid robot): one line, exit 2
            assert r.returncode == 2 and "legs[0].dyads[1].T0" in r.stderr, r.stderr
            wrong = true.to_dict()
            # still 6 actuated joints, but not the ones the controller's modules drive
            wrong["legs"][0]["dyads"][1]["actuated"] = True
            wrong["legs"][0]["dyads"][2]["actuated"] = False
            Path(path).write_text(json.dumps(wrong))
            r = _parcal("powercube", "push", path, "--bus", f"hub://{sock}", *_as("w", 7))
            assert r.returncode == 1, r.stderr
            doc = json.loads(r.stdout)
            assert doc["status"] == "rejected" and doc["nack_reason"] == "LAYOUT"
            assert "joint 1: actuated flag" in doc["detail"]
            r = _parcal("powercube", "active", "--bus", f"hub://{sock}")
            assert r.returncode == 0, r.stderr
            active = json.loads(r.stdout)
            assert (active["hash"], active["version"]) == (out.model_hash, "cal-x")
        assert proc.returncode == 0


def test_controller_sim_bad_options_fail_with_one_line() -> None:
    r = _parcal("controller-sim", "--port", "0", "--bitrate", "5000000")
    assert r.returncode == 2
    assert r.stderr.strip().startswith("parcal: bitrate: 5000000") and "\n" not in r.stderr.strip()
    r = _parcal("controller-sim")
    assert r.returncode == 2 and "exactly one of --socket" in r.stderr
    r = _parcal("controller-sim", "--port", "0", "--errors", "table9")
    assert r.returncode == 2 and "--errors: unknown error set" in r.stderr


def test_open_bus_specs() -> None:
    from devices.powercube.transport import TimedBus, open_bus

    hub = HubServer(("127.0.0.1", 0)).start()
    try:
        assert isinstance(hub.address, tuple)
        a = open_bus(f"hub://127.0.0.1:{hub.address[1]}")
        assert isinstance(a, HubBus)
        a.shutdown()
    finally:
        hub.stop()
    v = open_bus("virtual://spec-test?bitrate=500000")
    assert isinstance(v, TimedBus) and v.medium.bitrate == 500_000
    v.shutdown()
    with pytest.raises(ValueError, match="bus: 'serial:///dev/ttyS0'"):
        open_bus("serial:///dev/ttyS0")
    with pytest.raises(ValueError, match=r"127\.0\.0\.1 only"):
        open_bus("hub://10.0.0.1:5000")


def test_hub_link_faults_drop_corrupt_and_delay_per_receiver() -> None:
    from devices.powercube.faults import FaultConfig

    faults = FaultConfig(drop=0.2, corrupt=0.1, seed=5)
    hub = HubServer(("127.0.0.1", 0), faults=faults).start()
    a, b, c = HubBus(hub.address), HubBus(hub.address), HubBus(hub.address)
    try:
        sent = [bytes([k % 256, 0, 0, 0, 0, 0, 0, 0]) for k in range(500)]
        for data in sent:
            a.send(can.Message(arbitration_id=0x300, data=data, is_extended_id=False))
        got_b = [bytes(m.data) for m in iter(lambda: b.recv(1.0), None)]
        got_c = [bytes(m.data) for m in iter(lambda: c.recv(0.2), None)]
        for got in (got_b, got_c):
            assert 0.7 < len(got) / 500 < 0.9  # about 20 % lost
            bad = sum(1 for g in got if g not in sent)
            assert 0.05 < bad / len(got) < 0.15  # about 10 % with one bit flipped
        assert got_b != got_c  # each receiver has its own faults
        st = hub.faults.stats if hub.faults is not None else None
        assert st is not None and st.received == 1000 and st.dropped > 100
    finally:
        for bus in (a, b, c):
            bus.shutdown()
        hub.stop()
    # a delay is added to the arrival time of every frame
    hub = HubServer(
        ("127.0.0.1", 0), faults=FaultConfig(delay=1.0, delay_range=(0.05, 0.05))
    ).start()
    a, b = HubBus(hub.address), HubBus(hub.address)
    try:
        t0 = time.time()
        a.send(can.Message(arbitration_id=0x300, data=b"x", is_extended_id=False))
        m = b.recv(5.0)
        assert m is not None and time.time() - t0 >= 0.049
    finally:
        a.shutdown()
        b.shutdown()
        hub.stop()
    with pytest.raises(ValueError, match="reorder"):
        HubServer(("127.0.0.1", 0), faults=FaultConfig(reorder=0.1))


def test_controller_sim_link_fault_options() -> None:
    r = _parcal("controller-sim", "--port", "0", "--loss", "1.5")
    assert r.returncode == 2 and "--loss: probability 1.5 is outside [0, 1]" in r.stderr, r.stderr
    r = _parcal("controller-sim", "--port", "0", "--delay-ms", "-1")
    assert r.returncode == 2 and "--delay-ms" in r.stderr
