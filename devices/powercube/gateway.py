"""Gateway client: discover modules, read joints, drive pose plans, push models with ACK.

A :class:`Gateway` sits on any python-can bus (virtual, hub, faulty, timed).
It talks the PowerCube protocol (:mod:`protocol`) to the modules for the
actuated joints and the application protocol (:mod:`app_protocol`, over
ISO-TP) to the controller for the passive encoders, the active model and the
tool pose. Everything blocks with explicit timeouts and raises
:class:`GatewayError` subclasses with one-line reasons; a worker task can call

>>> outcome = Gateway(bus, robot).push_model(model, "v3", transfer_id=42)  # doctest: +SKIP
>>> outcome.status, outcome.attempts, outcome.nack_reason, outcome.active_hash  # doctest: +SKIP

``push_model`` never raises for a failed push: the outcome says ``verified``
(ACK received and the controller's active hash equals the pushed model's),
``rejected`` (NACK with a final reason) or ``failed`` (no verified answer
within the deadline). Retries reuse the transfer id, so they are idempotent on
the controller.

**One deadline, retries with backoff.** Every request (module reads and
commands, QUERY_ACTIVE, READ_ENCODERS, QUERY_TOOL, BEGIN, COMMIT, the model
transfer) is sent again until it is answered or a deadline passes: the
deadline of the enclosing :meth:`Gateway.deadline` block (one for a whole
deployment or collection), else ``deadline`` seconds for that one operation.
Each try waits longer than the one before (x ``backoff``, +-``jitter``, at most
``max_try_timeout``); a resent controller request keeps its request id, so a
late reply to an earlier copy still counts (a slow host is waited for, not
given up on). Everything sent again is idempotent: module reads and
``SET_MOTION`` to the same target, queries, and BEGIN/CHUNK/COMMIT under one
transfer id and model hash (the controller remembers the final answer per
transfer id and activates only a whole model with the announced SHA-256).
"""

from __future__ import annotations

import itertools
import logging
import math
import random
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, Literal

import can
import numpy as np

from calibration.session import Session
from devices.powercube import app_protocol as ap
from devices.powercube import codec
from devices.powercube import protocol as pc
from devices.powercube.app_protocol import MsgType, Nack
from devices.powercube.controller_sim import (
    DEFAULT_CONTROLLER_TX,
    DEFAULT_GATEWAY_TX,
    check_isotp_ids,
    isotp_params,
    make_stack,
    received,
)
from kinematics.robot import Robot
from kinematics.se3 import Array

log = logging.getLogger(__name__)


class GatewayError(RuntimeError):
    """A gateway operation failed; ``str`` is a one-line reason."""


class ModuleTimeout(GatewayError):
    """A module did not answer in time (silent or too slow)."""

    def __init__(self, module_id: int, what: str, waited: float, tries: int) -> None:
        self.module_id = module_id
        self.tries = tries
        if tries == 0:
            super().__init__(f"module {module_id}: the deadline passed before {what} was sent")
            return
        super().__init__(
            f"module {module_id}: no reply to {what} within {_fmt_s(waited)} ({_tries(tries)})"
        )


def _tries(n: int) -> str:
    return "1 try" if n == 1 else f"{n} tries"


def _fmt_s(seconds: float) -> str:
    return f"{seconds * 1000:.0f} ms" if seconds < 1.0 else f"{seconds:.2f} s"


class ModuleError(GatewayError):
    """A module reports an error state (e.g. TOW_ERROR)."""

    def __init__(self, module_id: int, state: int, context: str) -> None:
        self.module_id = module_id
        self.state = state
        names = "|".join(pc.state_names(state)) or "none"
        super().__init__(f"module {module_id}: {context}: state 0x{state:08X} ({names})")


class ControllerTimeout(GatewayError):
    """The controller did not answer an application request in time."""


PushStatus = Literal["verified", "rejected", "failed"]


@dataclass
class PushOutcome:
    """Result of :meth:`Gateway.push_model` (what a deployment record stores)."""

    status: PushStatus
    attempts: int
    nack_reason: str | None
    active_hash: str | None
    model_hash: str
    transfer_id: int
    detail: str = ""
    elapsed_s: float = 0.0
    rounds: int = 0
    bytes_sent: int = 0

    @property
    def ok(self) -> bool:
        return self.status == "verified"

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able fields, e.g. for a deployment record."""
        return {
            "status": self.status,
            "attempts": self.attempts,
            "nack_reason": self.nack_reason,
            "active_hash": self.active_hash,
            "model_hash": self.model_hash,
            "transfer_id": self.transfer_id,
            "detail": self.detail,
            "elapsed_s": self.elapsed_s,
            "rounds": self.rounds,
            "bytes_sent": self.bytes_sent,
        }


@dataclass(frozen=True)
class ActiveInfo:
    """The controller's active model: transfer id, SHA-256 (hex) and version id."""

    transfer_id: int
    hash: str
    version: str


@dataclass
class _Pending:
    event: threading.Event = field(default_factory=threading.Event)
    reply: tuple[MsgType, bytes] | None = None


class Gateway:
    """Client of the PowerCube bus and the controller.

    Parameters
    ----------
    bus : can.BusABC
    robot : Robot, optional
        The layout (which joints are actuated) for reading joints and sessions.
    deadline : float
        Seconds one operation (a module or controller request, a push) keeps retrying
        when no :meth:`deadline` block is open. Default 10 s.
    module_timeout : float
        Seconds to wait for the first try of a module request; later tries wait longer.
    module_tries : int, optional
        At most this many tries of one module request (and rounds of discovery); by
        default the deadline alone ends the retries (every module command parcal sends
        is idempotent, so a lost frame is simply resent).
    reply_timeout, min_reply_timeout : float
        Longest and shortest first-try wait (s) for a controller reply after the request
        left the bus; in between, the wait adapts to the measured round-trip time.
    max_try_timeout, backoff, jitter : float
        Per-try waits grow by ``backoff`` (randomised by +-``jitter``) up to
        ``max_try_timeout`` seconds.
    chunk_size, min_chunk : int
        Initial and smallest CHUNK payload (bytes, multiples of 16); the size adapts to
        the observed loss.
    request_tries : int, optional
        At most this many tries of one controller request (default: until the deadline).
    seed : int, optional
        Seed of the jitter.
    before_request : callable, optional
        Called with the message type before every controller request
        (:attr:`before_request`); an exception it raises stops the request
        before anything is sent. A deployment worker checks its lease there.
    """

    def __init__(
        self,
        bus: can.BusABC,
        robot: Robot | None = None,
        *,
        deadline: float = 10.0,
        module_timeout: float = 0.05,
        module_tries: int | None = None,
        reply_timeout: float = 0.1,
        max_try_timeout: float = 0.25,
        backoff: float = 2.0,
        jitter: float = 0.2,
        chunk_size: int = 1024,
        min_chunk: int = 16,
        request_tries: int | None = None,
        min_reply_timeout: float = 0.005,
        seed: int | None = None,
        txid: int = DEFAULT_GATEWAY_TX,
        rxid: int = DEFAULT_CONTROLLER_TX,
        params: dict[str, Any] | None = None,
        before_request: Callable[[MsgType], None] | None = None,
    ) -> None:
        if min_chunk < ap.BLOCK or chunk_size < min_chunk or (chunk_size | min_chunk) % ap.BLOCK:
            raise ValueError(
                f"chunk_size: need multiples of {ap.BLOCK} with chunk_size >= min_chunk >= "
                f"{ap.BLOCK}, got {chunk_size}, {min_chunk}"
            )
        self.bus = bus
        self.robot = robot
        #: ``(message type) -> None``, run before each controller request (may raise to stop it)
        self.before_request = before_request
        for name, n in (("module_tries", module_tries), ("request_tries", request_tries)):
            if n is not None and n < 1:
                raise ValueError(f"{name}: must be >= 1, got {n}")
        for name, t in (
            ("deadline", deadline),
            ("module_timeout", module_timeout),
            ("reply_timeout", reply_timeout),
            ("max_try_timeout", max_try_timeout),
        ):
            if not (t > 0 and math.isfinite(t)):
                raise ValueError(f"{name}: {t} is not a positive time")
        if not (backoff >= 1.0 and 0.0 <= jitter < 1.0):
            raise ValueError(
                f"backoff, jitter: need backoff >= 1, 0 <= jitter < 1, got {backoff}, {jitter}"
            )
        self.default_deadline = deadline
        self.module_timeout = module_timeout
        self.module_tries = module_tries
        self.max_try_timeout = max(max_try_timeout, module_timeout, reply_timeout)
        self.backoff = backoff
        self.jitter = jitter
        self._rng = random.Random(seed)
        self._until_stack: list[float] = []
        self.reply_timeout = reply_timeout
        self.chunk_size = chunk_size
        self.max_chunk = chunk_size
        self.min_chunk = min_chunk
        self.request_tries = request_tries
        self.min_reply_timeout = min(min_reply_timeout, reply_timeout)
        self._rto = reply_timeout
        self._srtt: float | None = None
        self._rttvar = 0.0
        self._p_frame = 1.0
        self._try_loss = 0.0  # running share of controller tries that got no reply
        self.module_ids: list[int] = []
        self._cond = threading.Condition()
        self._mod_replies: list[pc.Reply] = []
        self._pending: dict[int, _Pending] = {}
        self._ids = itertools.count(1)
        self._stop = threading.Event()
        self.corrupt_replies = 0
        self._wd: threading.Thread | None = None
        self._wd_stop = threading.Event()
        check_isotp_ids(txid, rxid)
        self.notifier = can.Notifier(bus, [self._on_frame], timeout=0.01)
        self.stack = make_stack(bus, self.notifier, txid, rxid, isotp_params(**(params or {})))
        self.stack.start()
        self._rx = threading.Thread(target=self._rx_loop, name="gateway-rx", daemon=True)
        self._rx.start()

    # -------------------------------------------------------------- deadlines
    @contextmanager
    def deadline(self, seconds: float) -> Iterator[float]:
        """One deadline for everything inside the block: every request retries until it.

        Nested blocks never extend an outer deadline. Yields the deadline
        (``time.monotonic()`` clock).
        """
        if not (seconds > 0 and math.isfinite(seconds)):
            raise ValueError(f"deadline: {seconds} is not a positive time")
        with self._deadline_at(time.monotonic() + seconds) as until:
            yield until

    @contextmanager
    def _deadline_at(self, until: float) -> Iterator[float]:
        if self._until_stack:
            until = min(until, self._until_stack[-1])
        self._until_stack.append(until)
        try:
            yield until
        finally:
            self._until_stack.pop()

    def _until(self) -> float:
        """The deadline of the current operation (monotonic clock)."""
        if self._until_stack:
            return self._until_stack[-1]
        return time.monotonic() + self.default_deadline

    def time_left(self) -> float | None:
        """Seconds left in the open :meth:`deadline` block (None outside any)."""
        if not self._until_stack:
            return None
        return max(0.0, self._until_stack[-1] - time.monotonic())

    def _waits(self, first: float, until: float, cap: int | None) -> Iterator[float]:
        """Per-try waits: ``first``, then x ``backoff`` each try (+-``jitter``), at most
        ``max_try_timeout`` and never past ``until``; stops at ``until`` or after ``cap``
        tries."""
        k = 0
        nominal = first
        while cap is None or k < cap:
            left = until - time.monotonic()
            if left <= 0:
                return
            j = self._rng.uniform(1.0 - self.jitter, 1.0 + self.jitter) if k else 1.0
            yield min(left, nominal * j, self.max_try_timeout)
            k += 1
            nominal = min(self.max_try_timeout, nominal * self.backoff)

    # -------------------------------------------------------------- lifecycle
    def start_watchdog(self, period: float = 0.1) -> None:
        """Broadcast WATCHDOG every ``period`` s. The first one arms the modules' watchdogs;
        if the feeding stops (this process dies), the modules halt with COMM_ERROR."""
        if period <= 0 or not math.isfinite(period):
            raise ValueError(f"period: {period} is not a positive time")
        self.stop_watchdog()
        stop = threading.Event()

        def feed() -> None:
            while not stop.is_set():
                try:
                    self.bus.send(pc.command(None, pc.CMD_WATCHDOG))
                except can.CanError as exc:
                    log.warning("watchdog: %s", exc)
                stop.wait(period)

        self._wd_stop = stop
        self._wd = threading.Thread(target=feed, name="gateway-watchdog", daemon=True)
        self._wd.start()

    def stop_watchdog(self) -> None:
        """Stop feeding the watchdog (the modules will halt after their timeout)."""
        if self._wd is not None:
            self._wd_stop.set()
            self._wd.join(1.0)
            self._wd = None

    def close(self) -> None:
        self.stop_watchdog()
        self._stop.set()
        self._rx.join(1.0)
        self.stack.stop()
        self.notifier.stop()

    def __enter__(self) -> Gateway:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------- receiving
    def _on_frame(self, msg: can.Message) -> None:
        r = pc.parse_reply(msg)
        if r is not None:
            with self._cond:
                self._mod_replies.append(r)
                self._cond.notify_all()

    def _rx_loop(self) -> None:
        for data in received(self.stack, self._stop):
            try:
                mtype, ident, body = ap.unpack(data)
            except ap.ProtocolError:
                self.corrupt_replies += 1
                continue
            with self._cond:
                p = self._pending.get(ident)
                if p is not None and p.reply is None:
                    p.reply = (mtype, body)
                    p.event.set()

    # ---------------------------------------------------------------- modules
    def _module_call(
        self, module_id: int, msg: can.Message, cmd: int, par: int | None, what: str
    ) -> pc.Reply:
        """Send ``msg`` until the module answers (``cmd``, ``par``) or the deadline passes.

        A late reply to an earlier try counts: every try asks the same (idempotent) thing.
        """

        def match(r: pc.Reply) -> bool:
            return r.module_id == module_id and r.cmd == cmd and (par is None or r.par == par)

        with self._cond:
            self._mod_replies = [r for r in self._mod_replies if not match(r)]
        t0 = time.monotonic()
        tries = 0
        for wait in self._waits(self.module_timeout, self._until(), self.module_tries):
            tries += 1
            self.bus.send(msg)
            end = time.monotonic() + wait
            with self._cond:
                while True:
                    for k, r in enumerate(self._mod_replies):
                        if match(r):
                            return self._mod_replies.pop(k)
                    left = end - time.monotonic()
                    if left <= 0:
                        break
                    self._cond.wait(left)
        raise ModuleTimeout(module_id, what, time.monotonic() - t0, tries)

    def discover(
        self,
        ids: Iterable[int] = pc.MODULE_IDS,
        timeout: float | None = None,
        rounds: int | None = None,
    ) -> list[int]:
        """Ask every id for its state; return the ids that answered, sorted.

        Ids that stay silent are asked again, ``rounds`` rounds in all (default
        ``module_tries``, else 3), each waiting longer than the one before (from
        ``timeout``, default ``module_timeout``), so a lost frame does not hide a module.
        """
        ids = list(ids)
        found: set[int] = set()
        n_rounds = rounds or self.module_tries or 3
        first = self.module_timeout if timeout is None else timeout
        for wait in self._waits(first, self._until(), n_rounds):
            missing = [mid for mid in ids if mid not in found]
            if not missing:
                break
            with self._cond:
                self._mod_replies.clear()
            for mid in missing:
                self.bus.send(pc.get_param(mid, pc.PAR_ACT_STATE))
            time.sleep(wait)
            with self._cond:
                found |= {
                    r.module_id
                    for r in self._mod_replies
                    if r.cmd == pc.CMD_GET_EXTENDED and r.par == pc.PAR_ACT_STATE
                } & set(missing)
                self._mod_replies.clear()
        return sorted(found)

    def connect(self, expected: int | None = None) -> list[int]:
        """Discover the modules and check them: count (if known) and no error state.

        Modules map to the actuated joints in flat order, by ascending id.
        """
        if expected is None and self.robot is not None:
            expected = int(np.sum(self.robot.actuated_mask))
        found = self.discover()
        # Fewer than expected: ask the silent ids again until the deadline (a lossy link
        # can hide a module for a few rounds).
        until = self._until()
        rounds = 0
        while (
            expected is not None
            and len(found) < expected
            and time.monotonic() < until
            and (self.module_tries is None or rounds < self.module_tries)
        ):
            rounds += 1
            silent = [mid for mid in pc.MODULE_IDS if mid not in found]
            wait = min(self.max_try_timeout, self.module_timeout * self.backoff**rounds)
            found = sorted(set(found) | set(self.discover(silent, timeout=wait, rounds=1)))
        if expected is not None and len(found) != expected:
            raise GatewayError(
                f"modules: found {len(found)} ({found}), the robot has {expected} actuated joints"
            )
        for mid in found:
            st = self.module_state(mid)
            if st & pc.STATE_ERROR:
                raise ModuleError(mid, st, "in error state at connect (send RESET)")
        self.module_ids = found
        return found

    def _get_extended(self, module_id: int, par: int, name: str) -> pc.Reply:
        """The module's parameter ``par`` (GET_EXTENDED ``name``)."""
        msg = pc.get_param(module_id, par)
        return self._module_call(module_id, msg, pc.CMD_GET_EXTENDED, par, f"GET_EXTENDED {name}")

    def module_state(self, module_id: int) -> int:
        return self._get_extended(module_id, pc.PAR_ACT_STATE, "STATE").int_value() & 0xFFFFFFFF

    def module_command(self, module_id: int, cmd: int) -> None:
        """RESET / HOME / HALT / WATCHDOG to one module, waiting for its acknowledgement."""
        self._module_call(module_id, pc.command(module_id, cmd), cmd, None, f"command 0x{cmd:02X}")

    def _pos_state(self, module_id: int) -> tuple[float, int]:
        r = self._get_extended(module_id, pc.PAR_ACT_FPOSSTATEDIO, "FPOSSTATEDIO")
        if len(r.payload) < 6:
            raise GatewayError(f"module {module_id}: FPOSSTATEDIO reply of {len(r.payload)} bytes")
        pos, short, _ = r.fpos_state_dio()
        if short & pc.SHORT_ERROR:
            raise ModuleError(module_id, self.module_state(module_id), "reports an error")
        return pos, short

    def _require_layout(self) -> Robot:
        if self.robot is None:
            raise GatewayError("robot: the gateway needs the robot layout for joint values")
        if not self.module_ids:
            self.connect()
        return self.robot

    def read_actuated(self) -> Array:
        """Module positions (n_act,), rad / mm, as float32 values from the modules."""
        self._require_layout()
        return np.array([self._pos_state(m)[0] for m in self.module_ids])

    def read_encoders(self) -> Array:
        robot = self._require_layout()
        rep = self._request(MsgType.READ_ENCODERS, b"", {MsgType.ENCODERS})
        body = rep[1]
        n = body[0] if body else -1
        if n != int(np.sum(robot.passive_mask)) or len(body) != 1 + 8 * n:
            raise GatewayError(
                f"controller: ENCODERS reply has {n} values, "
                f"robot has {int(np.sum(robot.passive_mask))} passive joints"
            )
        return np.frombuffer(body[1:], dtype="<f8").astype(float)

    def read_joints(self) -> Array:
        """All joint values (n_joints,): actuated from the modules, passive from the encoders."""
        robot = self._require_layout()
        q = np.empty(robot.n_joints)
        q[robot.actuated_mask] = self.read_actuated()
        q[robot.passive_mask] = self.read_encoders()
        return q

    def move_to(self, q_act: Array, timeout: float | None = None, poll: float = 0.01) -> Array:
        """SET_MOTION (FRAMP) every module to ``q_act`` (n_act,) and wait until all stopped.

        ``timeout`` (s) bounds the wait for the motion to end; by default it is the
        time left in the open :meth:`deadline` block (one deadline for a whole
        collection, so a host that starves the controller for a while delays the
        motion without failing it), else the gateway's default deadline.
        """
        if timeout is None:
            left = self.time_left()
            timeout = self.default_deadline if left is None else left
        self._require_layout()
        q_act = np.asarray(q_act, dtype=float)
        if q_act.shape != (len(self.module_ids),):
            raise ValueError(f"q_act: expected shape ({len(self.module_ids)},), got {q_act.shape}")
        if not np.all(np.isfinite(q_act)):
            raise ValueError("q_act: contains NaN or inf")
        for mid, x in zip(self.module_ids, q_act, strict=True):
            r = self._module_call(
                mid, pc.set_motion(mid, float(x)), pc.CMD_SET_MOTION, pc.MOT_FRAMP, "SET_MOTION"
            )
            if r.payload and r.payload[0] & (pc.SHORT_ERROR | pc.SHORT_HALT):
                raise ModuleError(mid, self.module_state(mid), f"refused SET_MOTION to {x:.6g}")
        deadline = time.monotonic() + timeout
        while True:
            moving = []
            pos = []
            for mid in self.module_ids:
                p, short = self._pos_state(mid)
                pos.append(p)
                if short & pc.SHORT_MOTION:
                    moving.append(mid)
            if not moving:
                return np.array(pos)
            if time.monotonic() > deadline:
                raise GatewayError(f"modules {moving}: still in motion after {timeout:.1f} s")
            time.sleep(poll)

    def collect_session(
        self, pose_plan: Array, robot: Robot | None = None, timeout_per_pose: float = 10.0
    ) -> Session:
        """Drive through ``pose_plan`` (P, n_act) and read all joints at each pose.

        Returns a self-calibration :class:`Session` with ``q`` (P, n_joints).
        """
        if robot is not None:
            self.robot = robot
        r = self._require_layout()
        plan = np.atleast_2d(np.asarray(pose_plan, dtype=float))
        n_act = int(np.sum(r.actuated_mask))
        if plan.ndim != 2 or plan.shape[1] != n_act:
            raise ValueError(f"pose_plan: expected shape (P, {n_act}), got {plan.shape}")
        q = np.empty((plan.shape[0], r.n_joints))
        for k, target in enumerate(plan):
            self.move_to(target, timeout=timeout_per_pose)
            q[k] = self.read_joints()
        return Session(
            kind="self-calibration",
            q=q,
            robot=r.name,
            meta={"source": "powercube-gateway", "module_ids": list(self.module_ids)},
        )

    # ------------------------------------------------------------- controller
    def _request(self, mtype: MsgType, body: bytes, expect: set[MsgType]) -> tuple[MsgType, bytes]:
        """Send one request until its reply (matched by request id) or the deadline."""
        t0 = time.monotonic()
        rep, tries = self._exchange(mtype, body, expect, self._until())
        if rep is None and tries == 0:
            raise ControllerTimeout(f"controller: the deadline passed before {mtype.name}")
        if rep is None:
            raise ControllerTimeout(
                f"controller: no reply to {mtype.name} within "
                f"{_fmt_s(time.monotonic() - t0)} ({_tries(tries)})"
            )
        return rep

    def _exchange(
        self,
        mtype: MsgType,
        body: bytes,
        expect: set[MsgType],
        until: float,
        copies: int | None = None,
    ) -> tuple[tuple[MsgType, bytes] | None, int]:
        """Send ``mtype`` until a reply of a type in ``expect`` (or NACK) or ``until``.

        Every try resends the same message under the same request id, so a reply to
        any earlier copy counts. The first try waits the adaptive RTO, each further
        one longer (:meth:`_waits`). On a link seen to lose exchanges every try
        sends ``copies`` copies (default :meth:`_copies`). Returns (reply or None, tries).
        :attr:`before_request` runs first (its exception propagates; nothing is sent).
        """
        if self.before_request is not None:
            self.before_request(mtype)
        rid = next(self._ids) & 0xFFFFFFFF
        p = _Pending()
        with self._cond:
            self._pending[rid] = p
        want = expect | {MsgType.NACK}
        tries = 0
        try:
            msg = ap.pack(mtype, rid, body)
            for wait in self._waits(self._rto, until, self.request_tries):
                tries += 1
                for _ in range(
                    self._copies() if copies is None else copies
                ):  # same request id: the first reply wins
                    self.stack.send(msg)
                self._wait_tx(min(until, time.monotonic() + 5.0))
                t_sent = time.monotonic()
                p.event.wait(max(0.0, min(wait, until - t_sent)))
                with self._cond:
                    rep = p.reply
                    if rep is not None and rep[0] not in want:
                        p.reply = None  # not an answer to this request: keep waiting
                        p.event.clear()
                        rep = None
                if rep is not None:
                    if tries == 1:  # Karn: only an unambiguous round trip is a sample
                        self._update_rto(time.monotonic() - t_sent)
                    self._try_loss *= 0.9
                    return rep, tries
                self._try_loss = 0.9 * self._try_loss + 0.1
            return None, tries
        finally:
            with self._cond:
                self._pending.pop(rid, None)

    def _ask(
        self, mtype: MsgType, body: bytes, expect: set[MsgType], until: float
    ) -> tuple[tuple[MsgType, bytes] | None, str]:
        """:meth:`_exchange` with the copies the link needs now: (reply, ``""``), or (None,
        why there is none) for a push to note and try again."""
        rep, n = self._exchange(mtype, body, expect, until, copies=self._copies())
        return rep, "" if rep is not None else f"no reply to {mtype.name} ({_tries(n)})"

    def _copies(self) -> int:
        """On a link seen to lose frames or exchanges, requests and the last few chunks go
        twice (three times when most tries are lost): a duplicate costs a few frames, a
        lost exchange a retransmission timeout. Every copy is the same idempotent message."""
        if self._try_loss > 0.5:
            return 3
        return 2 if self._p_frame < 0.99 or self._try_loss > 0.1 else 1

    def _update_rto(self, sample: float) -> None:
        """First-try timeout as in TCP (RFC 6298): srtt + 4 rttvar, within
        [min_reply_timeout, reply_timeout]. Unlike TCP a timeout does not raise it for
        the next request (there is no congestion to back off from on a CAN link): the
        tries of one request grow instead (:meth:`_waits`), and a late reply to an earlier
        copy counts, so a lost reply costs a few round trips, a slow host nothing extra."""
        if self._srtt is None:
            self._srtt, self._rttvar = sample, sample / 2
        else:
            self._rttvar = 0.75 * self._rttvar + 0.25 * abs(sample - self._srtt)
            self._srtt = 0.875 * self._srtt + 0.125 * sample
        rto = self._srtt + 4 * self._rttvar
        self._rto = min(self.reply_timeout, max(self.min_reply_timeout, rto))

    def _wait_tx(self, deadline: float) -> None:
        while self.stack.transmitting() and time.monotonic() < deadline:
            time.sleep(0.0003)

    def query_active(self) -> ActiveInfo:
        """The controller's active model (transfer id, hash hex, version id)."""
        t, body = self._request(MsgType.QUERY_ACTIVE, b"", {MsgType.ACTIVE})
        if t != MsgType.ACTIVE or len(body) < ap.ACTIVE.size + 1:
            raise GatewayError("controller: malformed ACTIVE reply")
        _, tid, h = ap.ACTIVE.unpack(body[: ap.ACTIVE.size])
        version, _ = ap.read_text(body, ap.ACTIVE.size)
        return ActiveInfo(tid, h.hex(), version)

    def query_tool(self) -> Array:
        """Where the controller believes the tool is: T_{B0,E} (4, 4), mm, by its active model."""
        t, body = self._request(MsgType.QUERY_TOOL, b"", {MsgType.TOOL})
        if t != MsgType.TOOL or len(body) != 1 + 96:
            raise GatewayError("controller: malformed TOOL reply")
        if not body[0]:
            raise GatewayError("controller: forward kinematics failed at the current pose")
        T = np.eye(4)
        T[:3] = np.frombuffer(body[1:], dtype="<f8").reshape(3, 4)
        return T

    def push_model(
        self,
        robot: Robot,
        version: str,
        transfer_id: int,
        timeout: float | None = None,
        retries: int | None = None,
    ) -> PushOutcome:
        """Push ``robot`` as ``version`` and wait for the verified ACK.

        Parameters
        ----------
        robot : Robot
            The calibrated model (encoded with :func:`codec.encode`).
        version : str
            Model version id (stored in the blob, reported by QUERY_ACTIVE).
        transfer_id : int
            u32; the same id makes a retry idempotent on the controller.
        timeout : float, optional
            Overall deadline (s) over all attempts; default: the open :meth:`deadline`
            block, else ``deadline``. Never beyond an open block's deadline.
        retries : int, optional
            At most this many further attempts (BEGIN .. COMMIT) after the first;
            default: as many as the deadline allows.

        The last part of the time (10 %, at least 0.3 s) is kept for QUERY_ACTIVE when
        no ACK came: an ACK lost after the activation still ends ``verified``.
        """
        t0 = time.monotonic()
        if not (0 <= transfer_id <= 0xFFFFFFFF):
            raise ValueError(f"transfer_id: {transfer_id} is not a u32")
        if timeout is not None and not (timeout > 0 and math.isfinite(timeout)):
            raise ValueError(f"timeout: {timeout} is not a positive time")
        blob = codec.encode(robot, version)
        if len(blob) > ap.MAX_MODEL_BYTES:
            raise ValueError(f"model: encoded size {len(blob)} exceeds {ap.MAX_MODEL_BYTES} bytes")
        mhash = codec.model_hash(blob)
        until = self._until() if timeout is None else t0 + timeout
        with self._deadline_at(until) as until:
            budget = max(0.0, until - t0)
            push_until = until - min(0.5 * budget, max(0.3, 0.10 * budget))
            return self._push(blob, mhash, version, transfer_id, retries, t0, push_until)

    def _push(
        self,
        blob: bytes,
        mhash: bytes,
        version: str,
        transfer_id: int,
        retries: int | None,
        t0: float,
        push_until: float,
    ) -> PushOutcome:
        res = PushOutcome("failed", 0, None, None, mhash.hex(), transfer_id)
        self._first_chunk_size()
        begin = ap.BEGIN.pack(transfer_id, len(blob), mhash) + ap.text(version)
        last_problem = "no reply"

        def finish(
            status: PushStatus, detail: str, active: bytes | None = None, reason: str | None = None
        ) -> PushOutcome:
            res.status, res.detail = status, detail
            res.nack_reason = reason
            res.active_hash = None if active is None else active.hex()
            res.elapsed_s = time.monotonic() - t0
            return res

        while time.monotonic() < push_until and (retries is None or res.attempts <= retries):
            res.attempts += 1
            rep, why = self._ask(MsgType.BEGIN, begin, {MsgType.BEGIN_OK, MsgType.ACK}, push_until)
            if rep is None:
                last_problem = why
                continue
            kind, body = rep
            if kind == MsgType.ACK:  # this transfer is already active (an earlier try)
                return self._verify_ack(body, mhash, transfer_id, finish)
            if kind == MsgType.NACK:
                code, detail = self._nack(body)
                if code in ap.RETRYABLE:
                    last_problem = f"NACK {code.name}: {detail}"
                    continue
                return finish("rejected", detail, None, code.name)
            held = ap.BEGIN_OK.unpack(body[: ap.BEGIN_OK.size])[1] if len(body) >= 6 else 0
            # A resumed transfer: ask what is missing instead of sending everything again.
            ranges = [] if held else [(0, len(blob))]
            while True:
                res.rounds += 1
                sent_chunks = self._send_ranges(blob, ranges, transfer_id, res)
                commit = ap.TRANSFER.pack(transfer_id)
                rep, why = self._ask(
                    MsgType.COMMIT, commit, {MsgType.MISSING, MsgType.ACK}, push_until
                )
                if rep is None:
                    last_problem = why
                    break
                kind, body = rep
                if kind == MsgType.MISSING:
                    try:
                        _tid, blocks = ap.unpack_missing(body)
                    except ap.ProtocolError:
                        ranges = []
                        continue
                    missing = ap.blocks_to_ranges(blocks, len(blob))
                    self._adapt(missing, ranges, sent_chunks)
                    ranges = missing
                    if time.monotonic() >= push_until:
                        last_problem = f"{len(blocks)} blocks still missing"
                        break
                    continue
                if kind == MsgType.ACK:
                    return self._verify_ack(body, mhash, transfer_id, finish)
                code, detail = self._nack(body)
                if code in ap.RETRYABLE:
                    last_problem = f"NACK {code.name}: {detail}"
                    break
                return finish("rejected", detail, None, code.name)
        head = (
            f"not verified after {res.attempts} attempts in {time.monotonic() - t0:.2f} s "
            f"(last: {last_problem})"
        )
        return self._unverified(head, mhash, finish)

    def _first_chunk_size(self) -> None:
        """Before the first chunk round of a link whose requests were lost: start small
        (a 1 KiB chunk is 150 frames and would not get through); _adapt finds the size."""
        if self._p_frame >= 0.99 and self._try_loss > 0.1:
            first = 32 if self._try_loss > 0.4 else 64
            self.chunk_size = min(self.chunk_size, max(self.min_chunk, first))

    def _unverified(self, head: str, mhash: bytes, finish: Any) -> PushOutcome:
        """No verified answer in time: the ACK may have been lost after the activation
        (the time after ``push_until`` is kept for this QUERY_ACTIVE)."""
        try:
            active = self.query_active()
        except GatewayError as exc:
            return finish("failed", f"{head}; the active model is unknown: {exc}")
        if active.hash == mhash.hex():
            return finish("verified", "ACK lost; QUERY_ACTIVE shows the model active", mhash)
        return finish(
            "failed",
            f"{head}; the active model is still {active.hash[:16]}",
            bytes.fromhex(active.hash),
        )

    def _verify_ack(self, body: bytes, mhash: bytes, tid: int, finish: Any) -> PushOutcome:
        if len(body) != ap.ACK.size:
            return finish("failed", "malformed ACK")
        atid, active = ap.ACK.unpack(body)
        if atid != tid or active != mhash:
            return finish(
                "failed",
                f"ACK for transfer {atid} reports active hash {active.hex()[:16]}, "
                f"pushed {mhash.hex()[:16]}",
                active,
            )
        return finish("verified", "ACK", active)

    @staticmethod
    def _nack(body: bytes) -> tuple[Nack, str]:
        if len(body) < ap.NACK.size + 1:
            return Nack.DECODE_ERROR, "malformed NACK"
        _, code = ap.NACK.unpack(body[: ap.NACK.size])
        detail, _ = ap.read_text(body, ap.NACK.size)
        try:
            reason = Nack(code)
        except ValueError:
            return Nack.DECODE_ERROR, f"unknown NACK reason {code}: {detail}"
        return reason, detail

    def _send_ranges(
        self, blob: bytes, ranges: list[tuple[int, int]], tid: int, res: PushOutcome
    ) -> int:
        n = 0
        size = self.chunk_size
        copies = self._copies() if sum(-(-ln // size) for _, ln in ranges) <= 4 else 1
        for off, length in ranges:
            end = off + length
            while off < end:
                piece = blob[off : min(end, off + size)]
                msg = ap.pack(MsgType.CHUNK, tid, ap.CHUNK.pack(off) + piece)
                for _ in range(copies):
                    self.stack.send(msg)
                res.bytes_sent += len(piece)
                off += len(piece)
                n += 1
        return n

    def _adapt(
        self, missing: list[tuple[int, int]], sent: list[tuple[int, int]], chunks: int
    ) -> None:
        """Re-estimate the frame success rate from a round and pick the best chunk size.

        A chunk of c bytes is an ISO-TP message of F(c) frames including its flow
        control (:func:`chunk_frames`); it arrives with probability p**F. Each chunk also
        costs a flow-control round trip (taken as ~4 frame times), so the expected
        goodput is ``c p**F / (F + 4)``, maximised over c = 16, 32, ... max_chunk.
        The estimate of p is an average over rounds weighted by their chunk count.
        """
        sent_bytes = sum(n for _, n in sent)
        if chunks < 2 or sent_bytes == 0:  # one chunk says too little about the loss rate
            return
        # Only what was sent in this round can have been lost in it.
        lost_bytes = sum(
            max(0, min(o + n, so + sn) - max(o, so)) for o, n in missing for so, sn in sent
        )
        lost = min(1.0, lost_bytes / sent_bytes)
        p_round = max(1e-3, 1.0 - lost) ** (1.0 / chunk_frames(self.chunk_size))
        w = min(1.0, chunks / 20)
        self._p_frame = (1 - w) * self._p_frame + w * p_round
        best, best_rate = self.min_chunk, -1.0
        c = self.min_chunk
        while c <= self.max_chunk:
            f = chunk_frames(c)
            rate = c * self._p_frame**f / (f + 4)
            if rate > best_rate:
                best, best_rate = c, rate
            c *= 2
        self.chunk_size = best
        log.debug(
            "round lost %.0f%% of %d chunks; p_frame %.3f; chunk size now %d",
            100 * lost,
            chunks,
            self._p_frame,
            self.chunk_size,
        )


def chunk_frames(chunk: int) -> int:
    """CAN frames of one CHUNK of ``chunk`` data bytes: FF + CFs + the receiver's FC."""
    n = chunk + 11  # type, transfer id, offset, CRC-32
    if n <= 7:
        return 1
    return 1 + math.ceil((n - 6) / 7) + 1


def bus_time_limit(frames: int, bits_per_frame: float, bitrate: float) -> float:
    """The bus-time lower bound of a transfer: frames x bits per frame / bit rate (s)."""
    if bitrate <= 0 or not math.isfinite(bitrate):
        raise ValueError(f"bitrate: {bitrate} is not a positive bit rate")
    return frames * bits_per_frame / bitrate
