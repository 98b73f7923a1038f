"""The CAN bit-rate model: exact frame lengths and wall-clock timing of the simulated wire."""

from __future__ import annotations

import itertools
import time
import uuid

import can
import numpy as np
import pytest

from devices.powercube.bitrate import (
    BusMedium,
    check_bitrate,
    crc15,
    frame_bits,
    frame_bits_worst,
    stuff_bit_count,
)
from devices.powercube.transport import open_virtual_bus


def _stuff(bits: list[int]) -> list[int]:
    """Reference stuffing by construction: insert the complement after 5 equal bits."""
    out: list[int] = []
    for b in bits:
        out.append(b)
        if len(out) >= 5 and len(set(out[-5:])) == 1:
            out.append(1 - out[-1])
    return out


def test_all_zero_frame_has_the_known_length() -> None:
    # 34 zero bits (SOF..CRC of id 0, dlc 0, CRC 0): a stuff bit after every 5 -> 6.
    assert crc15([0] * 19) == 0
    assert frame_bits(0x000, b"") == 34 + 6 + 13


def test_unstuffed_length_and_worst_case_bounds() -> None:
    rng = np.random.default_rng(0)
    for _ in range(300):
        n = int(rng.integers(0, 9))
        data = bytes(rng.integers(0, 256, n, dtype=np.uint8))
        bits = frame_bits(int(rng.integers(0, 0x800)), data)
        assert 47 + 8 * n <= bits <= frame_bits_worst(n)
    assert frame_bits_worst(8) == 47 + 64 + 24  # the textbook 135 bits


def test_stuff_count_matches_reference_stuffing() -> None:
    rng = np.random.default_rng(1)
    for _ in range(300):
        bits = [int(b) for b in rng.integers(0, 2, int(rng.integers(1, 120)))]
        if rng.random() < 0.5:  # long runs
            bits = [b for b in bits for _ in range(int(rng.integers(1, 7)))]
        stuffed = _stuff(bits)
        assert stuff_bit_count(bits) == len(stuffed) - len(bits)
        assert max(len(list(g)) for _, g in itertools.groupby(stuffed)) <= 5


def test_crc15_is_linear() -> None:
    rng = np.random.default_rng(2)
    for _ in range(50):
        a = [int(x) for x in rng.integers(0, 2, 60)]
        b = [int(x) for x in rng.integers(0, 2, 60)]
        assert crc15([x ^ y for x, y in zip(a, b, strict=True)]) == crc15(a) ^ crc15(b)


def test_medium_serialises_frames() -> None:
    m = BusMedium(125_000)
    msg = can.Message(arbitration_id=0x123, data=b"\x55" * 8, is_extended_id=False)
    t = 1000.0
    a1 = m.schedule(msg, now=t)
    a2 = m.schedule(msg, now=t)
    dt = frame_bits(0x123, b"\x55" * 8) / 125_000
    assert a1 == pytest.approx(t + dt) and a2 == pytest.approx(t + 2 * dt)
    assert m.frames == 2


def test_timed_virtual_bus_takes_the_bus_time() -> None:
    ch = f"timing-{uuid.uuid4().hex}"
    tx, rx = open_virtual_bus(ch, 125_000), open_virtual_bus(ch, 125_000)
    msgs = [
        can.Message(arbitration_id=0x200 + k, data=bytes([k] * 8), is_extended_id=False)
        for k in range(60)
    ]
    limit = sum(frame_bits(m.arbitration_id, bytes(m.data)) for m in msgs) / 125_000
    t0 = time.time()
    for m in msgs:
        tx.send(m)
    got = [rx.recv(1.0) for _ in msgs]
    elapsed = time.time() - t0
    assert [g.arbitration_id for g in got if g is not None] == [m.arbitration_id for m in msgs]
    assert limit * 0.98 <= elapsed <= 2 * limit + 0.05, (elapsed, limit)
    tx.shutdown()
    rx.shutdown()


def test_bitrate_range_is_checked() -> None:
    assert check_bitrate(250_000) == 250_000
    with pytest.raises(ValueError, match="bitrate: 2000000"):
        check_bitrate(2_000_000)
    with pytest.raises(ValueError, match="data: classic CAN"):
        frame_bits(1, b"\0" * 9)
