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
within the timeout and retries). Retries reuse the transfer id, so they are
idempotent on the controller.
"""

from __future__ import annotations

import itertools
import logging
import math
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any, Literal

import can
import numpy as np

from calibration.session import Session
from clients.powercube import app_protocol as ap
from clients.powercube import codec
from clients.powercube import protocol as pc
from clients.powercube.app_protocol import MsgType, Nack
from clients.powercube.controller_sim import (
    DEFAULT_CONTROLLER_TX,
    DEFAULT_GATEWAY_TX,
    check_isotp_ids,
    isotp_params,
    make_stack,
)
from kinematics.robot import Robot
from kinematics.se3 import Array

log = logging.getLogger(__name__)


class GatewayError(RuntimeError):
    """A gateway operation failed; ``str`` is a one-line reason."""


class ModuleTimeout(GatewayError):
    """A module did not answer in time (silent or too slow)."""

    def __init__(self, module_id: int, what: str, timeout: float) -> None:
        self.module_id = module_id
        super().__init__(f"module {module_id}: no reply to {what} within {timeout * 1000:.0f} ms")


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
    module_timeout : float
        Seconds to wait for one module reply.
    module_tries : int
        How often one module request is sent before :class:`ModuleTimeout` (every
        module command parcal sends is idempotent, so a lost frame is simply resent).
    reply_timeout, min_reply_timeout : float
        Longest and shortest wait (s) for a controller reply after the request left
        the bus; in between, the wait adapts to the measured round-trip time.
    chunk_size, min_chunk : int
        Initial and smallest CHUNK payload (bytes, multiples of 16); the size adapts to
        the observed loss.
    request_tries : int
        How often one BEGIN or COMMIT is sent before the attempt counts as failed.
    """

    def __init__(
        self,
        bus: can.BusABC,
        robot: Robot | None = None,
        *,
        module_timeout: float = 0.05,
        module_tries: int = 3,
        reply_timeout: float = 0.1,
        chunk_size: int = 1024,
        min_chunk: int = 16,
        request_tries: int = 8,
        min_reply_timeout: float = 0.005,
        txid: int = DEFAULT_GATEWAY_TX,
        rxid: int = DEFAULT_CONTROLLER_TX,
        params: dict[str, Any] | None = None,
    ) -> None:
        if min_chunk < ap.BLOCK or chunk_size < min_chunk or (chunk_size | min_chunk) % ap.BLOCK:
            raise ValueError(
                f"chunk_size: need multiples of {ap.BLOCK} with chunk_size >= min_chunk >= "
                f"{ap.BLOCK}, got {chunk_size}, {min_chunk}"
            )
        self.bus = bus
        self.robot = robot
        if module_tries < 1:
            raise ValueError(f"module_tries: must be >= 1, got {module_tries}")
        self.module_timeout = module_timeout
        self.module_tries = module_tries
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
        while not self._stop.is_set():
            data = self.stack.recv(block=True, timeout=0.05)
            if data is None:
                continue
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
        def match(r: pc.Reply) -> bool:
            return r.module_id == module_id and r.cmd == cmd and (par is None or r.par == par)

        with self._cond:
            self._mod_replies = [r for r in self._mod_replies if not match(r)]
        for _ in range(self.module_tries):
            self.bus.send(msg)
            deadline = time.time() + self.module_timeout
            with self._cond:
                while True:
                    for k, r in enumerate(self._mod_replies):
                        if match(r):
                            return self._mod_replies.pop(k)
                    left = deadline - time.time()
                    if left <= 0:
                        break
                    self._cond.wait(left)
        raise ModuleTimeout(module_id, f"{what} ({self.module_tries} tries)", self.module_timeout)

    def discover(
        self, ids: Iterable[int] = pc.MODULE_IDS, timeout: float | None = None
    ) -> list[int]:
        """Ask every id for its state; return the ids that answered, sorted.

        Ids that stay silent are asked again, up to ``module_tries`` rounds in all, so a
        lost frame does not hide a module.
        """
        ids = list(ids)
        found: set[int] = set()
        for _ in range(self.module_tries):
            missing = [mid for mid in ids if mid not in found]
            if not missing:
                break
            with self._cond:
                self._mod_replies.clear()
            for mid in missing:
                self.bus.send(pc.get_param(mid, pc.PAR_ACT_STATE))
            time.sleep(self.module_timeout if timeout is None else timeout)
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

    def module_state(self, module_id: int) -> int:
        r = self._module_call(
            module_id,
            pc.get_param(module_id, pc.PAR_ACT_STATE),
            pc.CMD_GET_EXTENDED,
            pc.PAR_ACT_STATE,
            "GET_EXTENDED STATE",
        )
        return r.int_value() & 0xFFFFFFFF

    def module_command(self, module_id: int, cmd: int) -> None:
        """RESET / HOME / HALT / WATCHDOG to one module, waiting for its acknowledgement."""
        self._module_call(module_id, pc.command(module_id, cmd), cmd, None, f"command 0x{cmd:02X}")

    def _pos_state(self, module_id: int) -> tuple[float, int]:
        r = self._module_call(
            module_id,
            pc.get_param(module_id, pc.PAR_ACT_FPOSSTATEDIO),
            pc.CMD_GET_EXTENDED,
            pc.PAR_ACT_FPOSSTATEDIO,
            "GET_EXTENDED FPOSSTATEDIO",
        )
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
        rep = self._request(MsgType.READ_ENCODERS, b"", {MsgType.ENCODERS}, retries=3)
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

    def move_to(self, q_act: Array, timeout: float = 10.0, poll: float = 0.01) -> Array:
        """SET_MOTION (FRAMP) every module to ``q_act`` (n_act,) and wait until all stopped."""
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
        deadline = time.time() + timeout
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
            if time.time() > deadline:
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
    def _request(
        self,
        mtype: MsgType,
        body: bytes,
        expect: set[MsgType],
        retries: int = 0,
        timeout: float | None = None,
    ) -> tuple[MsgType, bytes]:
        """Send one request, wait for its reply (matched by request id); raise on timeout."""
        for _ in range(retries + 1):
            rep = self._request_once(mtype, body, timeout)
            if rep is not None and rep[0] in expect | {MsgType.NACK}:
                return rep
        raise ControllerTimeout(
            f"controller: no reply to {mtype.name} within "
            f"{(timeout or self.reply_timeout) * 1000:.0f} ms"
            f" ({retries + 1} attempts)"
        )

    def _request_once(
        self, mtype: MsgType, body: bytes, timeout: float | None = None, copies: int = 1
    ) -> tuple[MsgType, bytes] | None:
        rid = next(self._ids) & 0xFFFFFFFF
        p = _Pending()
        with self._cond:
            self._pending[rid] = p
        try:
            msg = ap.pack(mtype, rid, body)
            for _ in range(copies):  # same request id: the first reply wins, others are ignored
                self.stack.send(msg)
            self._wait_tx(time.time() + 5.0)
            t_sent = time.time()
            wait = self._rto if timeout is None else timeout
            p.event.wait(wait)
            if timeout is None:
                self._update_rto(None if p.reply is None else time.time() - t_sent)
            return p.reply
        finally:
            with self._cond:
                self._pending.pop(rid, None)

    def _copies(self) -> int:
        """On a link seen to lose frames, small requests and the last few chunks go twice:
        a duplicate costs a few frames, a lost exchange a retransmission timeout."""
        return 2 if self._p_frame < 0.99 else 1

    def _update_rto(self, sample: float | None) -> None:
        """Retransmission timeout as in TCP (RFC 6298): srtt + 4 rttvar, doubled after a
        timeout, within [min_reply_timeout, reply_timeout]. A lost reply then costs a few
        round trips, not the worst-case timeout."""
        if sample is None:
            self._rto = min(self.reply_timeout, 2 * self._rto)
            return
        if self._srtt is None:
            self._srtt, self._rttvar = sample, sample / 2
        else:
            self._rttvar = 0.75 * self._rttvar + 0.25 * abs(sample - self._srtt)
            self._srtt = 0.875 * self._srtt + 0.125 * sample
        rto = self._srtt + 4 * self._rttvar
        self._rto = min(self.reply_timeout, max(self.min_reply_timeout, rto))

    def _wait_tx(self, deadline: float) -> None:
        while self.stack.transmitting() and time.time() < deadline:
            time.sleep(0.0003)

    def query_active(self) -> ActiveInfo:
        """The controller's active model (transfer id, hash hex, version id)."""
        t, body = self._request(MsgType.QUERY_ACTIVE, b"", {MsgType.ACTIVE}, retries=3)
        if t != MsgType.ACTIVE or len(body) < ap.ACTIVE.size + 1:
            raise GatewayError("controller: malformed ACTIVE reply")
        _, tid, h = ap.ACTIVE.unpack(body[: ap.ACTIVE.size])
        version, _ = ap.read_text(body, ap.ACTIVE.size)
        return ActiveInfo(tid, h.hex(), version)

    def query_tool(self) -> Array:
        """Where the controller believes the tool is: T_{B0,E} (4, 4), mm, by its active model."""
        t, body = self._request(MsgType.QUERY_TOOL, b"", {MsgType.TOOL}, retries=3)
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
        timeout: float = 10.0,
        retries: int = 3,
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
        timeout : float
            Overall deadline (s) over all attempts.
        retries : int
            Further attempts (BEGIN .. COMMIT) after the first.
        """
        t0 = time.time()
        if not (0 <= transfer_id <= 0xFFFFFFFF):
            raise ValueError(f"transfer_id: {transfer_id} is not a u32")
        blob = codec.encode(robot, version)
        if len(blob) > ap.MAX_MODEL_BYTES:
            raise ValueError(f"model: encoded size {len(blob)} exceeds {ap.MAX_MODEL_BYTES} bytes")
        mhash = codec.model_hash(blob)
        deadline = t0 + timeout
        res = PushOutcome("failed", 0, None, None, mhash.hex(), transfer_id)
        begin = ap.BEGIN.pack(transfer_id, len(blob), mhash) + ap.text(version)
        last_problem = "no reply"

        def finish(
            status: PushStatus, detail: str, active: bytes | None = None, reason: str | None = None
        ) -> PushOutcome:
            res.status, res.detail = status, detail
            res.nack_reason = reason
            res.active_hash = None if active is None else active.hex()
            res.elapsed_s = time.time() - t0
            return res

        while res.attempts <= retries and time.time() < deadline:
            res.attempts += 1
            rep = None
            for _ in range(self.request_tries):
                rep = self._request_once(MsgType.BEGIN, begin)
                if rep is not None or time.time() >= deadline:
                    break
            if rep is None:
                last_problem = f"no reply to BEGIN ({self.request_tries} tries)"
                continue
            kind, body = rep
            if kind == MsgType.ACK:
                return self._verify_ack(body, mhash, transfer_id, finish)
            if kind == MsgType.NACK:
                code, detail = self._nack(body)
                if code in ap.RETRYABLE:
                    last_problem = f"NACK {code.name}: {detail}"
                    continue
                return finish("rejected", detail, None, code.name)
            if kind != MsgType.BEGIN_OK:
                last_problem = f"unexpected {kind.name} to BEGIN"
                continue
            ranges = [(0, len(blob))]
            silent = 0
            while time.time() < deadline:
                res.rounds += 1
                sent_chunks = self._send_ranges(blob, ranges, transfer_id, res)
                rep = self._request_once(
                    MsgType.COMMIT, ap.TRANSFER.pack(transfer_id), copies=self._copies()
                )
                if rep is None:
                    silent += 1
                    last_problem = f"no reply to COMMIT ({silent} tries)"
                    if silent >= self.request_tries:
                        break
                    ranges = []
                    continue
                silent = 0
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
                    continue
                if kind == MsgType.ACK:
                    return self._verify_ack(body, mhash, transfer_id, finish)
                if kind == MsgType.NACK:
                    code, detail = self._nack(body)
                    if code in ap.RETRYABLE:
                        last_problem = f"NACK {code.name}: {detail}"
                        break
                    return finish("rejected", detail, None, code.name)
                last_problem = f"unexpected {kind.name} to COMMIT"
        # No verified answer: the ACK may have been lost after activation.
        try:
            active = self.query_active()
            if active.hash == mhash.hex():
                return finish("verified", "ACK lost; QUERY_ACTIVE shows the model active", mhash)
            return finish(
                "failed",
                f"not verified after {res.attempts} attempts in {time.time() - t0:.2f} s "
                f"(last: {last_problem}); the active model is still {active.hash[:16]}",
                bytes.fromhex(active.hash),
            )
        except GatewayError as exc:
            return finish(
                "failed",
                f"not verified after {res.attempts} attempts (last: {last_problem}); {exc}",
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
