"""Bit-rate model of a classic CAN 2.0 bus: exact frame lengths and a shared medium.

A CAN 2.0A data frame with ``n`` data bytes has ``47 + 8 n`` bits before bit
stuffing (SOF 1, identifier 11, RTR 1, IDE 1, r0 1, DLC 4, data 8n, CRC 15,
CRC delimiter 1, ACK slot + delimiter 2, EOF 7, intermission 3); the
transmitter inserts a complementary stuff bit after five equal bits in the
region SOF..CRC. :func:`frame_bits` builds that bit stream (with the real
CRC-15, polynomial 0x4599) and counts the stuff bits exactly;
:func:`frame_bits_worst` is the textbook worst case ``47 + 8n + floor((34 + 8n - 1) / 4)``.

:class:`BusMedium` serialises frames on one simulated wire: a frame submitted at
time ``t`` starts at ``max(t, busy_until)`` and arrives ``bits / bitrate`` later.
Receivers hold a frame until its arrival time, senders are throttled when they
run more than ``tx_window`` seconds ahead of the wire (a transmit FIFO), so the
wall-clock time of a transfer is never below its bus time. Arbitration by
identifier is not modelled: frames go on the wire in submission order.

Written by hand because python-can has no timing model (its ``virtual`` bus
delivers instantly) and :mod:`can.bit_timing` only configures controllers.
"""

from __future__ import annotations

import threading
import time

import can

#: Bit rates a PowerCube chain supports (bit/s); the model accepts any rate in
#: [MIN_BITRATE, MAX_BITRATE].
STANDARD_BITRATES = (125_000, 250_000, 500_000, 1_000_000)
MIN_BITRATE = 10_000
MAX_BITRATE = 1_000_000

_CRC15_POLY = 0x4599
# CRC delimiter 1, ACK slot 1, ACK delimiter 1, EOF 7, intermission 3.
_TRAILER_BITS = 13


def _bits(value: int, width: int) -> list[int]:
    return [(value >> (width - 1 - k)) & 1 for k in range(width)]


def crc15(bits: list[int]) -> int:
    """CAN CRC-15 (polynomial 0x4599, initial value 0) of a bit sequence."""
    crc = 0
    for b in bits:
        nxt = b ^ ((crc >> 14) & 1)
        crc = (crc << 1) & 0x7FFF
        if nxt:
            crc ^= _CRC15_POLY
    return crc


def stuff_bit_count(bits: list[int]) -> int:
    """Stuff bits a transmitter inserts into ``bits`` (a stuff bit starts the next run)."""
    count = 0
    run = 0
    last = -1
    for b in bits:
        if b == last:
            run += 1
        else:
            last, run = b, 1
        if run == 5:
            count += 1
            last, run = 1 - b, 1  # the inserted complementary bit starts a new run
    return count


def frame_bits(
    arbitration_id: int, data: bytes | bytearray, extended: bool = False, remote: bool = False
) -> int:
    """Exact number of bits of a classic CAN data/remote frame on the wire, stuff bits included.

    Parameters
    ----------
    arbitration_id : int
        11-bit (or 29-bit with ``extended``) identifier.
    data : bytes, length 0..8
    extended, remote : bool

    Returns
    -------
    int
        Bits from SOF to the end of the intermission.
    """
    if len(data) > 8:
        raise ValueError(f"data: classic CAN carries at most 8 bytes, got {len(data)}")
    rtr = 1 if remote else 0
    bits = [0]  # SOF
    if extended:
        bits += [*_bits(arbitration_id >> 18, 11), 1, 1]  # base id, SRR, IDE
        bits += [*_bits(arbitration_id & 0x3FFFF, 18), rtr, 0, 0]  # ext id, RTR, r1, r0
    else:
        bits += [*_bits(arbitration_id, 11), rtr, 0, 0]  # RTR, IDE, r0
    bits += _bits(len(data), 4)
    if not remote:
        for byte in data:
            bits += _bits(byte, 8)
    bits += _bits(crc15(bits), 15)
    return len(bits) + stuff_bit_count(bits) + _TRAILER_BITS


def frame_bits_worst(dlc: int, extended: bool = False) -> int:
    """Worst-case bits of a data frame with ``dlc`` bytes (maximal stuffing)."""
    stuffed_region = (54 if extended else 34) + 8 * dlc
    return stuffed_region + _TRAILER_BITS + (stuffed_region - 1) // 4


def message_bits(msg: can.Message) -> int:
    """:func:`frame_bits` of a python-can message."""
    return frame_bits(msg.arbitration_id, bytes(msg.data), msg.is_extended_id, msg.is_remote_frame)


def check_bitrate(bitrate: float) -> int:
    """Validate a bit rate in bit/s; raise ``ValueError`` naming the field otherwise."""
    if not (MIN_BITRATE <= bitrate <= MAX_BITRATE):
        raise ValueError(
            f"bitrate: {bitrate} bit/s is outside [{MIN_BITRATE}, {MAX_BITRATE}] "
            "(classic CAN; PowerCube chains run at 125k..1M)"
        )
    return int(bitrate)


class BusMedium:
    """One simulated CAN wire shared by all its endpoints (thread-safe).

    Parameters
    ----------
    bitrate : int
        Bit/s, 10 kbit/s .. 1 Mbit/s.
    tx_window : float
        How far (s) a sender may run ahead of the wire before ``send`` blocks;
        models a small transmit FIFO (2 ms is ~16 frames at 1 Mbit/s).
    """

    def __init__(self, bitrate: int, tx_window: float = 0.002) -> None:
        self.bitrate = check_bitrate(bitrate)
        self.tx_window = float(tx_window)
        self._lock = threading.Lock()
        self._busy_until = 0.0
        self.frames = 0
        self.bits = 0

    def frame_time(self, msg: can.Message) -> float:
        """Seconds the frame occupies the wire."""
        return message_bits(msg) / self.bitrate

    def schedule(self, msg: can.Message, now: float | None = None) -> float:
        """Reserve the wire for ``msg``; return its arrival time (``time.time()`` clock)."""
        nbits = message_bits(msg)
        with self._lock:
            t = time.time() if now is None else now
            start = max(t, self._busy_until)
            end = start + nbits / self.bitrate
            self._busy_until = end
            self.frames += 1
            self.bits += nbits
        return end

    def throttle(self, arrival: float) -> None:
        """Block the sender while it is more than ``tx_window`` ahead of the wire."""
        wait = arrival - time.time() - self.tx_window
        if wait > 0:
            time.sleep(wait)

    def reset_counters(self) -> None:
        with self._lock:
            self.frames = 0
            self.bits = 0


def hold_until(arrival: float, cap: float = 1.0) -> None:
    """Sleep until ``arrival`` (a frame is not seen before it is on the wire); at most ``cap`` s."""
    wait = min(arrival - time.time(), cap)
    # Below ~50 us a sleep costs more than it waits; deliver a hair early instead.
    if wait > 5e-5:
        time.sleep(wait)
