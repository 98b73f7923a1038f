"""Simulated PowerCube modules (ids 1..31) that answer the M5 protocol of :mod:`protocol`.

Each :class:`ModuleSim` moves at constant speed ``max_vel`` toward the target
of a SET_MOTION (FRAMP), reports position and state, honours HOME, HALT,
RESET, the watchdog and its soft position limits. Injectable faults
(:class:`ModuleFault`): ``silent`` (never replies), ``reply_delay`` (slow
replies, s), ``tow_error`` (the next motion stops part way with
ERROR | TOW_ERROR, as a drive that cannot follow its ramp).

:class:`ModuleBank` puts a set of modules on one bus: ``on_message`` is a
``can.Notifier`` listener, a worker thread answers and sends delayed replies
when they are due. Positions are float32 on the wire, as on real modules.
"""

from __future__ import annotations

import contextlib
import heapq
import math
import queue
import struct
import threading
import time
from dataclasses import dataclass, field

import can

from devices.powercube import protocol as pc


@dataclass
class ModuleFault:
    """Faults of one module: ``silent``, ``reply_delay`` (s), ``tow_error`` (next motion)."""

    silent: bool = False
    reply_delay: float = 0.0
    tow_error: bool = False


@dataclass
class ModuleSim:
    """One module: position (rad or mm), soft limits, speed (unit/s), 32-bit state."""

    module_id: int
    position: float = 0.0
    min_pos: float = -math.pi
    max_pos: float = math.pi
    max_vel: float = 4.0
    watchdog_timeout: float = 0.5
    fault: ModuleFault = field(default_factory=ModuleFault)
    state_bits: int = pc.STATE_HOME_OK | pc.STATE_RAMP_END
    _start: float = 0.0
    _t0: float = 0.0
    _target: float = 0.0
    _stop_at: float | None = None  # tow error: fraction of the travel where the drive gives up
    _watchdog_last: float | None = None

    def __post_init__(self) -> None:
        pc.check_module_id(self.module_id)
        self._start = self._target = self.position

    # ----------------------------------------------------------- simulation
    def update(self, now: float) -> None:
        """Advance the motion to time ``now`` (s, time.time() clock)."""
        if self._watchdog_last is not None and now - self._watchdog_last > self.watchdog_timeout:
            self._freeze(now, pc.STATE_ERROR | pc.STATE_COMM_ERROR | pc.STATE_HALTED)
            self._watchdog_last = None
        if not self.state_bits & pc.STATE_MOTION:
            return
        travel = self._target - self._start
        dist = abs(travel)
        done = self.max_vel * (now - self._t0)
        limit = dist if self._stop_at is None else self._stop_at * dist
        if done >= limit:
            self.position = self._start + math.copysign(limit, travel)
            self.state_bits &= ~pc.STATE_MOTION
            if self._stop_at is not None:
                self.state_bits |= pc.STATE_ERROR | pc.STATE_TOW_ERROR
                self._stop_at = None
            else:
                self.state_bits |= pc.STATE_RAMP_END
        else:
            self.position = self._start + math.copysign(done, travel)

    def _freeze(self, now: float, bits: int) -> None:
        self.update_position_only(now)
        self.state_bits = (self.state_bits & ~pc.STATE_MOTION) | bits

    def update_position_only(self, now: float) -> None:
        if self.state_bits & pc.STATE_MOTION:
            travel = self._target - self._start
            done = min(abs(travel), self.max_vel * (now - self._t0))
            self.position = self._start + math.copysign(done, travel)

    def state(self, now: float) -> int:
        self.update(now)
        return self.state_bits

    # --------------------------------------------------------------- protocol
    def handle(self, msg: can.Message, now: float) -> bytes | None:
        """Process one request addressed to this module; return the reply data (or None)."""
        self.update(now)
        data = bytes(msg.data)
        if not data:
            return None
        broadcast = msg.arbitration_id == pc.MSGID_ALL
        cmd = data[0]
        if msg.arbitration_id == pc.MSGID_GET + self.module_id:
            if cmd != pc.CMD_GET_EXTENDED or len(data) < 2:
                return None
            return self._get(data[1])
        if cmd in (pc.CMD_RESET, pc.CMD_HOME, pc.CMD_HALT, pc.CMD_WATCHDOG):
            self._command(cmd, now)
            return None if broadcast else bytes([cmd])
        if broadcast:
            return None
        if cmd == pc.CMD_SET_EXTENDED and len(data) >= 6:
            return self._set(data[1], data[2:6])
        if cmd == pc.CMD_SET_MOTION and len(data) >= 6:
            return self._motion(data[1], struct.unpack("<f", data[2:6])[0], now)
        return None

    def _get(self, par: int) -> bytes | None:
        head = bytes([pc.CMD_GET_EXTENDED, par])
        values = {
            pc.PAR_ACT_FPOS: self.position,
            pc.PAR_ACT_FMINPOS: self.min_pos,
            pc.PAR_ACT_FMAXPOS: self.max_pos,
            pc.PAR_ACT_FMAXVEL: self.max_vel,
            pc.PAR_ACT_FVEL: self.max_vel if self.state_bits & pc.STATE_MOTION else 0.0,
        }
        if par in values:
            return head + struct.pack("<f", values[par])
        if par == pc.PAR_ACT_STATE:
            return head + struct.pack("<I", self.state_bits & 0xFFFFFFFF)
        if par == pc.PAR_DEF_SERIALNO:
            return head + struct.pack("<i", 10_000 + self.module_id)
        if par == pc.PAR_ACT_FPOSSTATEDIO:
            return (
                head
                + struct.pack("<f", self.position)
                + bytes([pc.short_state(self.state_bits), 0])
            )
        return None

    def _set(self, par: int, raw: bytes) -> bytes:
        value = struct.unpack("<f", raw)[0]
        if math.isfinite(value):
            if par == pc.PAR_ACT_FMINPOS:
                self.min_pos = value
            elif par == pc.PAR_ACT_FMAXPOS:
                self.max_pos = value
            elif par == pc.PAR_ACT_FMAXVEL and value > 0:
                self.max_vel = value
        return bytes([pc.CMD_SET_EXTENDED, par, pc.short_state(self.state_bits)])

    def _command(self, cmd: int, now: float) -> None:
        if cmd == pc.CMD_RESET:
            self.state_bits &= ~(
                pc.STATE_ERROR
                | pc.STATE_TOW_ERROR
                | pc.STATE_COMM_ERROR
                | pc.STATE_HALTED
                | pc.STATE_BEYOND_SOFT
            )
        elif cmd == pc.CMD_HOME:
            self.state_bits |= pc.STATE_HOME_OK
        elif cmd == pc.CMD_HALT:
            self._freeze(now, pc.STATE_HALTED)
        elif cmd == pc.CMD_WATCHDOG:
            self._watchdog_last = now

    def _motion(self, mode: int, target: float, now: float) -> bytes:
        head = bytes([pc.CMD_SET_MOTION, mode])
        blocked = pc.STATE_ERROR | pc.STATE_HALTED
        if (
            mode != pc.MOT_FRAMP
            or self.state_bits & blocked
            or not self.state_bits & pc.STATE_HOME_OK
        ):
            return head + bytes([pc.short_state(self.state_bits)])
        if not (self.min_pos <= target <= self.max_pos):
            self.state_bits |= pc.STATE_ERROR | pc.STATE_BEYOND_SOFT
            return head + bytes([pc.short_state(self.state_bits)])
        self._start, self._t0, self._target = self.position, now, float(target)
        self.state_bits = (self.state_bits | pc.STATE_MOTION) & ~pc.STATE_RAMP_END
        if self.fault.tow_error:
            self._stop_at = 0.3
            self.fault.tow_error = False
        self.update(now)
        return head + bytes([pc.short_state(self.state_bits)])


class ModuleBank:
    """Modules sharing one bus; answers requests from a worker thread.

    ``on_message`` must be registered as a listener of a ``can.Notifier`` on
    ``bus`` (the controller simulator does it).
    """

    def __init__(self, bus: can.BusABC, modules: list[ModuleSim]) -> None:
        self.bus = bus
        self.modules = {m.module_id: m for m in modules}
        if len(self.modules) != len(modules):
            raise ValueError("modules: duplicate module ids")
        self._lock = threading.Lock()
        self._inbox: queue.Queue[can.Message | None] = queue.Queue()
        self._due: list[tuple[float, int, can.Message]] = []
        self._seq = 0
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    def on_message(self, msg: can.Message) -> None:
        arb = msg.arbitration_id
        if msg.is_extended_id:
            return
        if arb == pc.MSGID_ALL or pc.MSGID_GET < arb <= pc.MSGID_SET + 31:
            self._inbox.put(msg)

    def _targets(self, msg: can.Message) -> list[ModuleSim]:
        arb = msg.arbitration_id
        if arb == pc.MSGID_ALL:
            return list(self.modules.values())
        mid = arb - (pc.MSGID_GET if arb < pc.MSGID_SET else pc.MSGID_SET)
        m = self.modules.get(mid)
        return [] if m is None else [m]

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="module-bank", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._inbox.put(None)
        if self._thread is not None:
            self._thread.join(2.0)

    def _run(self) -> None:
        while not self._stop.is_set():
            timeout = 0.05
            if self._due:
                timeout = max(0.0, min(timeout, self._due[0][0] - time.time()))
            try:
                msg = self._inbox.get(timeout=timeout)
            except queue.Empty:
                msg = None
            now = time.time()
            if msg is not None:
                with self._lock:
                    for m in self._targets(msg):
                        out = m.handle(msg, now)
                        if out is None or m.fault.silent:
                            continue
                        self._seq += 1
                        heapq.heappush(
                            self._due,
                            (now + m.fault.reply_delay, self._seq, pc.reply(m.module_id, out)),
                        )
            while self._due and self._due[0][0] <= time.time():
                _, _, rep = heapq.heappop(self._due)
                with contextlib.suppress(can.CanError):
                    self.bus.send(rep)

    def positions(self, ids: list[int]) -> list[float]:
        """Current positions of modules ``ids`` (float32-rounded, as reported)."""
        now = time.time()
        with self._lock:
            out = []
            for i in ids:
                m = self.modules[i]
                m.update(now)
                out.append(float(struct.unpack("<f", struct.pack("<f", m.position))[0]))
            return out
