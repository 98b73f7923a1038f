"""Pushes over a lossy, corrupting link; the fault-injecting bus itself."""

from __future__ import annotations

import time
import uuid

import can
import numpy as np
import pytest

from devices.powercube import codec
from devices.powercube.faults import FaultConfig, FaultyBus
from devices.powercube.sim import simulated_link, thesis_true_robot
from devices.powercube.transport import open_virtual_bus
from kinematics import se3
from kinematics.robot import with_T0

# Short ISO-TP timeouts: without a bit-rate model a frame takes microseconds.
FAST = {"rx_flowcontrol_timeout": 5, "rx_consecutive_frame_timeout": 5}


@pytest.mark.extended  # bench_deploy_lossy measures the same between processes
def test_100_pushes_under_loss_and_corruption_end_verified_or_clearly_failed() -> None:
    base = thesis_true_robot()
    rng = np.random.default_rng(2026)
    pushed: dict[int, bytes] = {}
    statuses: dict[str, int] = {}
    with simulated_link(
        controller_faults=FaultConfig(drop=0.05, corrupt=0.01, seed=11),
        gateway_faults=FaultConfig(drop=0.05, corrupt=0.01, seed=12),
        gateway_kwargs={"reply_timeout": 0.05, "params": FAST},
        controller_kwargs={"params": FAST},
    ) as link:
        gw, ctl = link.gateway, link.controller
        for k in range(100):
            # a different calibrated model each time (small seeded frame errors)
            T0s = [
                leg.T0s @ se3.exp(rng.normal(0, [0.05] * 3 + [5e-4] * 3, (len(leg.dyads), 6)))
                for leg in base.legs
            ]
            m = with_T0(base, T0s)
            tid = 1000 + k
            pushed[tid] = codec.model_hash(codec.encode(m, f"v{k}"))
            # a generous deadline: a loaded host must not turn a slow push into a failure
            out = gw.push_model(m, f"v{k}", tid, timeout=30.0)
            statuses[out.status] = statuses.get(out.status, 0) + 1
            assert out.status in ("verified", "failed"), out
            if out.status == "verified":
                assert out.active_hash == pushed[tid].hex()
            else:
                assert out.detail.startswith("not verified after")
        g_bus = link.gateway_bus.inner
        assert isinstance(g_bus, FaultyBus)
        faults_c, faults_g = link.controller_bus.stats, g_bus.stats
        # The faults really happened, at about the configured rates.
        assert 0.03 < faults_c.dropped / faults_c.received < 0.07
        assert faults_c.corrupted > 0 and faults_g.corrupted > 0 and faults_g.dropped > 0
        assert ctl.stats.corrupt_messages > 0  # corrupted messages reached the CRC check
        # Never an activation of a model whose hash does not match what was pushed.
        for tid, h, blob in ctl.activation_log:
            assert h == pushed[tid] == codec.model_hash(blob)
            assert codec.decode(blob).hash == h
        # The active model is the last verified one.
        verified = [t for t, _, _ in ctl.activation_log]
        assert ctl.active.transfer_id == verified[-1]
    assert statuses.get("verified", 0) >= 90, statuses


def _pair(config: FaultConfig) -> tuple[can.BusABC, FaultyBus]:
    ch = f"faults-{uuid.uuid4().hex}"
    tx = open_virtual_bus(ch)
    rx = FaultyBus(open_virtual_bus(ch), config)
    return tx, rx


def _drain(rx: can.BusABC, timeout: float = 0.05) -> list[can.Message]:
    out = []
    while (m := rx.recv(timeout)) is not None:
        out.append(m)
    return out


def _send(tx: can.BusABC, n: int) -> None:
    for k in range(n):
        tx.send(
            can.Message(
                arbitration_id=0x123,
                data=k.to_bytes(2, "little") + b"\xaa" * 6,
                is_extended_id=False,
            )
        )


def test_faulty_bus_is_seeded_and_drops_at_the_rate() -> None:
    runs = []
    for _ in range(2):
        tx, rx = _pair(FaultConfig(drop=0.2, seed=5))
        _send(tx, 500)
        runs.append([int.from_bytes(m.data[:2], "little") for m in _drain(rx)])
        tx.shutdown()
        rx.shutdown()
    assert runs[0] == runs[1]  # same seed, same frames lost
    assert 340 < len(runs[0]) < 460
    assert runs[0] == sorted(runs[0])


def test_faulty_bus_corrupts_one_bit() -> None:
    tx, rx = _pair(FaultConfig(corrupt=1.0, seed=1))
    _send(tx, 50)
    got = _drain(rx)
    assert len(got) == 50
    for k, m in enumerate(got):
        ref = k.to_bytes(2, "little") + b"\xaa" * 6
        diff = int.from_bytes(bytes(a ^ b for a, b in zip(m.data, ref, strict=True)), "little")
        assert bin(diff).count("1") == 1
    assert rx.stats.corrupted == 50
    tx.shutdown()
    rx.shutdown()


def test_faulty_bus_duplicates_reorders_and_delays() -> None:
    tx, rx = _pair(FaultConfig(duplicate=1.0, seed=2))
    _send(tx, 10)
    ids = [int.from_bytes(m.data[:2], "little") for m in _drain(rx)]
    assert ids == [k for k in range(10) for _ in range(2)]
    tx.shutdown()
    rx.shutdown()

    tx, rx = _pair(FaultConfig(reorder=0.5, seed=3))
    _send(tx, 200)
    ids = [int.from_bytes(m.data[:2], "little") for m in _drain(rx)]
    assert sorted(ids) == list(range(200)) and ids != list(range(200))
    assert rx.stats.reordered > 0
    tx.shutdown()
    rx.shutdown()

    tx, rx = _pair(FaultConfig(delay=1.0, delay_range=(0.03, 0.03), seed=4))
    t0 = time.time()
    _send(tx, 1)
    m = rx.recv(1.0)
    assert m is not None and time.time() - t0 >= 0.029
    tx.shutdown()
    rx.shutdown()


def test_fault_config_rejects_bad_probabilities() -> None:
    with pytest.raises(ValueError, match=r"faults\.drop"):
        FaultConfig(drop=1.5)
    with pytest.raises(ValueError, match=r"faults\.delay_range"):
        FaultConfig(delay_range=(0.2, 0.1))
