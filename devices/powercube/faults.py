"""Seeded fault injection on a python-can bus: drop, duplicate, delay, reorder, corrupt.

:class:`FaultyBus` wraps the receiving side of an endpoint, so each receiver
sees its own faults (as when a node misses a frame). Corruption flips one data
bit and models errors that escape the CAN CRC (a faulty gateway or
controller firmware): ISO-TP detects neither lost nor corrupted frames, which
is why the application protocol carries its own CRC and hash.
All randomness comes from one ``random.Random(seed)``, so a run is reproducible
for a given order of frames.

:class:`LinkFaults` applies the same faults on the cross-process link instead:
the hub (:class:`devices.powercube.hub.HubServer`) draws them for every frame
and every receiver it forwards to (``parcal controller-sim --loss 0.1
--corrupt 0.02``), so both directions of a gateway <-> controller link are
lossy without any change in either process. A delay there is added to the
frame's arrival time, and a receiver delivers in order, so it holds back the
frames behind it too (link latency, not reordering).
"""

from __future__ import annotations

import copy
import heapq
import random
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import can

from devices.powercube.wrapped import WrappedBus


@dataclass(frozen=True)
class FaultConfig:
    """Per-frame fault probabilities (each in [0, 1]) and the delay range (s)."""

    drop: float = 0.0
    duplicate: float = 0.0
    delay: float = 0.0
    reorder: float = 0.0
    corrupt: float = 0.0
    delay_range: tuple[float, float] = (0.001, 0.005)
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("drop", "duplicate", "delay", "reorder", "corrupt"):
            p = getattr(self, name)
            if not (0.0 <= p <= 1.0):
                raise ValueError(f"faults.{name}: probability {p} is outside [0, 1]")
        lo, hi = self.delay_range
        if not (0.0 <= lo <= hi):
            raise ValueError(f"faults.delay_range: need 0 <= lo <= hi, got {self.delay_range}")


@dataclass
class FaultStats:
    received: int = 0
    dropped: int = 0
    duplicated: int = 0
    delayed: int = 0
    reordered: int = 0
    corrupted: int = 0
    lock: threading.Lock = field(default_factory=threading.Lock, repr=False)


class FaultyBus(WrappedBus):
    """Apply :class:`FaultConfig` to every frame received from ``inner``."""

    def __init__(self, inner: can.BusABC, config: FaultConfig, **kwargs: Any) -> None:
        self.config = config
        self.stats = FaultStats()
        self._rng = random.Random(config.seed)
        self._ready: deque[can.Message] = deque()
        self._delayed: list[tuple[float, int, can.Message]] = []
        self._held: can.Message | None = None
        self._seq = 0
        super().__init__(inner, **kwargs)

    def _release_due(self) -> None:
        now = time.time()
        while self._delayed and self._delayed[0][0] <= now:
            self._ready.append(heapq.heappop(self._delayed)[2])

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        deadline = None if timeout is None else time.time() + timeout
        while True:
            self._release_due()
            if self._ready:
                return self._ready.popleft(), False
            now = time.time()
            wait = None if deadline is None else max(0.0, deadline - now)
            if self._delayed:
                to_next = max(0.0, self._delayed[0][0] - now)
                wait = to_next if wait is None else min(wait, to_next)
            msg = self.inner.recv(wait)
            if msg is None:
                if self._held is not None:  # nothing came to swap with: let it through
                    held, self._held = self._held, None
                    return held, False
                if deadline is not None and time.time() >= deadline and not self._ready:
                    self._release_due()
                    if not self._ready:
                        return None, False
                continue
            self._inject(msg)

    def _inject(self, msg: can.Message) -> None:
        c, rng, s = self.config, self._rng, self.stats
        s.received += 1
        if rng.random() < c.drop:
            s.dropped += 1
            return
        if c.corrupt and len(msg.data) > 0 and rng.random() < c.corrupt:
            msg = copy.copy(msg)
            data = bytearray(msg.data)
            bit = rng.randrange(8 * len(data))
            data[bit // 8] ^= 1 << (bit % 8)
            msg.data = data
            s.corrupted += 1
        if c.delay and rng.random() < c.delay:
            s.delayed += 1
            self._seq += 1
            release = time.time() + rng.uniform(*c.delay_range)
            heapq.heappush(self._delayed, (release, self._seq, msg))
            return
        out = [msg]
        if c.duplicate and rng.random() < c.duplicate:
            s.duplicated += 1
            out.append(copy.copy(msg))
        if self._held is not None:  # deliver the newer frame first, then the held one
            out.append(self._held)
            self._held = None
        elif c.reorder and rng.random() < c.reorder:
            s.reordered += 1
            self._held = out.pop(0)
        self._ready.extend(out)


class LinkFaults:
    """:class:`FaultConfig` for a forwarding link (the hub): drop, duplicate, corrupt, delay.

    :meth:`apply` returns what to deliver for one frame to one receiver: zero, one or
    two ``(frame, extra delay s)`` pairs. Reordering is not modelled here. Thread-safe.
    """

    def __init__(self, config: FaultConfig) -> None:
        if config.reorder:
            raise ValueError("faults.reorder: not supported on the hub link")
        self.config = config
        self.stats = FaultStats()
        self._rng = random.Random(config.seed)

    def apply(self, msg: can.Message) -> list[tuple[can.Message, float]]:
        c, rng, s = self.config, self._rng, self.stats
        with s.lock:
            s.received += 1
            if c.drop and rng.random() < c.drop:
                s.dropped += 1
                return []
            if c.corrupt and len(msg.data) > 0 and rng.random() < c.corrupt:
                msg = copy.copy(msg)
                data = bytearray(msg.data)
                bit = rng.randrange(8 * len(data))
                data[bit // 8] ^= 1 << (bit % 8)
                msg.data = data
                s.corrupted += 1
            extra = 0.0
            if c.delay and rng.random() < c.delay:
                s.delayed += 1
                extra = rng.uniform(*c.delay_range)
            out = [(msg, extra)]
            if c.duplicate and rng.random() < c.duplicate:
                s.duplicated += 1
                out.append((copy.copy(msg), extra))
            return out
