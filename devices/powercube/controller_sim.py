"""Controller simulator: a simulated robot behind the CAN bus that accepts model pushes.

The controller owns the *true* robot of a simulation: one PowerCube module
(:mod:`module_sim`, ids 1..n_act in the order of the actuated joints) per
actuated joint, and an encoder per passive joint, whose readings are the
passive values that close the true robot's loops at the modules' positions
(:func:`solve_passive`). It answers the application protocol of
:mod:`app_protocol` on ISO-TP (``isotp.NotifierBasedCanStack``, 11-bit normal
addressing, default ids 0x610 gateway -> controller and 0x611 back, outside
the module ranges 0x0A0..0x0FF and 0x100).

A pushed model is verified (CRC of each message, SHA-256 of the blob),
decoded (:mod:`codec`) and validated (:func:`validate_model`: module count
and leg layout, finite values, SE(3) frames, unit twists) and only then made
active in one assignment; on any failure the previous model stays active.
The controller then uses the active model in its own forward kinematics:
QUERY_TOOL answers ``T_{B0,E} = T_{B0,B} T_{B,A}(q) T_{A,E}``, where ``T_{B,A}``
is the least-squares rigid fit of the model's platform points p''_i onto its
leg ends p_i(q) (eqs. 4.22-4.25, all joints known), q being the controller's
own readings.
"""

from __future__ import annotations

import hashlib
import logging
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import can
import isotp
import numpy as np
from scipy.optimize import least_squares

from devices.powercube import app_protocol as ap
from devices.powercube import codec
from devices.powercube.app_protocol import MsgType, Nack
from devices.powercube.module_sim import ModuleBank, ModuleFault, ModuleSim
from kinematics import se3
from kinematics.robot import Robot, with_T0
from kinematics.se3 import Array

log = logging.getLogger(__name__)

DEFAULT_GATEWAY_TX = 0x610
DEFAULT_CONTROLLER_TX = 0x611
SE3_TOL = 1e-9
# can-isotp logs every lost segment as a warning; under injected faults that is expected
# traffic, so its messages go to our own logger, quiet unless asked for.
ISOTP_LOGGER = "devices.powercube.isotp"
logging.getLogger(ISOTP_LOGGER).setLevel(logging.ERROR)
TWIST_TOL = 1e-9


def isotp_params(**overrides: Any) -> dict[str, Any]:
    """ISO-TP parameters used on both ends: no padding, STmin 0, block size 0 (one FC per
    message), 64 KiB frames (escape sequence above 4095 bytes), 20 ms FC/CF timeouts so a
    lost frame aborts a segment quickly instead of after the default second."""
    p: dict[str, Any] = {
        "stmin": 0,
        "blocksize": 0,
        "tx_data_length": 8,
        "max_frame_size": ap.MAX_MODEL_BYTES + 64,
        "rx_flowcontrol_timeout": 20,
        "rx_consecutive_frame_timeout": 20,
        "blocking_send": False,
        # A corrupted flow control can carry any STmin (up to 127 ms per frame); both ends
        # are ours and want no separation time, so the sender ignores the received one.
        "override_receiver_stmin": 0.0,
        "logger_name": ISOTP_LOGGER,
    }
    p.update(overrides)
    return p


def check_isotp_ids(txid: int, rxid: int) -> None:
    """ISO-TP ids must be 11-bit and outside the PowerCube ranges 0x0A0..0x0FF and 0x100."""
    for name, v in (("txid", txid), ("rxid", rxid)):
        if not (0 <= v <= 0x7FF) or 0x0A0 <= v <= 0x0FF or v == 0x100:
            raise ValueError(
                f"{name}: 0x{v:03X} must be an 11-bit id outside the module ranges "
                "0x0A0..0x0FF and 0x100"
            )
    if txid == rxid:
        raise ValueError(f"txid, rxid: both are 0x{txid:03X}")


def received(stack: isotp.NotifierBasedCanStack, stop: threading.Event) -> Iterator[bytearray]:
    """The messages ``stack`` receives, until ``stop`` is set (looked at every 50 ms)."""
    while not stop.is_set():
        data = stack.recv(block=True, timeout=0.05)
        if data is not None:
            yield data


def make_stack(
    bus: can.BusABC, notifier: can.Notifier, txid: int, rxid: int, params: dict[str, Any]
) -> isotp.NotifierBasedCanStack:
    """A started-later ISO-TP stack (11-bit normal addressing) reading through ``notifier``."""
    check_isotp_ids(txid, rxid)
    addr = isotp.Address(isotp.AddressingMode.Normal_11bits, txid=txid, rxid=rxid)
    # can-isotp checks its FC/CF timeouts only when its blocking read returns, so the read
    # timeout must be well below them or a lost flow control costs the read timeout.
    fc_ms = min(
        params.get("rx_flowcontrol_timeout", 1000), params.get("rx_consecutive_frame_timeout", 1000)
    )
    read_timeout = max(0.001, min(0.02, fc_ms / 2000))
    stack = isotp.NotifierBasedCanStack(
        bus,
        notifier,
        address=addr,
        params=params,
        error_handler=_isotp_error,
        read_timeout=read_timeout,
    )
    return stack


def _isotp_error(exc: Exception) -> None:
    log.debug("isotp: %s", exc)


# ------------------------------------------------------------------ kinematics
def rigid_fit(points_A: Array, points_B: Array) -> tuple[Array, Array]:
    """Least-squares rigid transform T_B_A with ``points_B ~ T_B_A points_A`` (Kabsch).

    Parameters
    ----------
    points_A : (..., N, 3)  p''_i in the platform frame A, mm.
    points_B : (..., N, 3)  leg ends p_i in B, mm.

    Returns
    -------
    T : (..., 4, 4) and rms residual (...,) in mm (eqs. 4.22-4.25).
    """
    ca = points_A.mean(axis=-2, keepdims=True)
    cb = points_B.mean(axis=-2, keepdims=True)
    H = np.swapaxes(points_A - ca, -1, -2) @ (points_B - cb)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(np.swapaxes(Vt, -1, -2) @ np.swapaxes(U, -1, -2)))
    D = np.zeros(H.shape)
    D[..., 0, 0] = 1.0
    D[..., 1, 1] = 1.0
    D[..., 2, 2] = d
    R = np.swapaxes(Vt, -1, -2) @ D @ np.swapaxes(U, -1, -2)
    t = cb[..., 0, :] - np.einsum("...ij,...j->...i", R, ca[..., 0, :])
    T = np.zeros((*R.shape[:-2], 4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    fitted = np.einsum("...ij,...nj->...ni", R, points_A) + t[..., None, :]
    rms = np.sqrt(np.mean(np.sum((fitted - points_B) ** 2, axis=-1), axis=-1))
    return T, rms


def tool_pose(robot: Robot, q: Array) -> Array:
    """T_{B0,E} predicted by ``robot`` for all joint values ``q`` (..., n_joints) -> (..., 4, 4)."""
    ends = robot.leg_end_positions(q)
    T_BA, _ = rigid_fit(np.broadcast_to(robot.platform_points, ends.shape), ends)
    return robot.T_world_base @ T_BA @ robot.T_platform_tool


def solve_passive(robot: Robot, q_act: Array, q_passive0: Array) -> Array:
    """Passive joint values closing ``robot``'s loops at actuated values ``q_act``.

    Solves ``|p_i(q) - p_k(q)| = |p''_i - p''_k|`` for every pair of legs
    (the leg ends form the rigid platform polygon) by Gauss-Newton
    (scipy ``least_squares``), starting at ``q_passive0``.
    """
    act = robot.actuated_mask
    pas = robot.passive_mask
    pairs = [(i, k) for i in range(robot.n_legs) for k in range(i + 1, robot.n_legs)]
    P = robot.platform_points
    target = np.array([np.linalg.norm(P[i] - P[k]) for i, k in pairs])

    def residual(qp: Array) -> Array:
        q = np.empty(robot.n_joints)
        q[act] = q_act
        q[pas] = qp
        L = robot.leg_end_positions(q)
        return np.array([np.linalg.norm(L[i] - L[k]) for i, k in pairs]) - target

    sol = least_squares(residual, np.asarray(q_passive0, dtype=float), xtol=1e-14, ftol=1e-14)
    return np.asarray(sol.x, dtype=float)


def solve_passive_path(
    robot: Robot, q_from: Array, q_to: Array, q_passive0: Array, max_step: float = 0.05
) -> Array:
    """Passive values at ``q_to``, followed continuously from ``(q_from, q_passive0)``.

    A real mechanism cannot jump to another assembly mode on the way, but a single
    solve from the old passive values can after a long move; so the actuated values
    are walked in steps of at most ``max_step`` (rad or mm), each solve warm-started
    from the previous one.
    """
    q_from = np.asarray(q_from, dtype=float)
    q_to = np.asarray(q_to, dtype=float)
    n = max(1, int(np.ceil(float(np.max(np.abs(q_to - q_from), initial=0.0)) / max_step)))
    qp = np.asarray(q_passive0, dtype=float)
    for k in range(1, n + 1):
        qp = solve_passive(robot, q_from + (q_to - q_from) * (k / n), qp)
    return qp


def true_robot_from_errors(robot: Robot, errors: dict[str, Any]) -> Robot:
    """A simulated true robot: ``T0_true = expm(hat(dt)) T0`` for every dyad (thesis Table 6.1).

    Only the frame errors ``dt`` are applied (enough for a demo whose true
    and nominal tool poses differ by millimetres); the full error model lives
    in ``calibration/``.
    """
    dt = errors["dt"]
    T0s: list[Array] = [
        np.stack(
            [se3.exp(np.asarray(dt[i][j], dtype=float)) @ d.T0 for j, d in enumerate(leg.dyads)]
        )
        for i, leg in enumerate(robot.legs)
    ]
    return with_T0(robot, T0s).replace(name=f"{robot.name}-true")


# ------------------------------------------------------------------ validation
def validate_model(model: Robot, layout: Robot, n_modules: int) -> tuple[Nack, str] | None:
    """Check a decoded model against the controller's robot; None if it may be activated.

    Returns (reason, detail) naming the first offending field otherwise.
    """
    n_act = int(np.sum(model.actuated_mask))
    if n_act != n_modules:
        return (
            Nack.MODULE_COUNT,
            f"model has {n_act} actuated joints, the controller drives {n_modules} modules",
        )
    if model.leg_sizes != layout.leg_sizes:
        return (
            Nack.LAYOUT,
            f"legs: model has dyads per leg {model.leg_sizes}, the robot {layout.leg_sizes}",
        )
    bad = np.nonzero(model.actuated_mask != layout.actuated_mask)[0]
    if bad.size:
        return Nack.LAYOUT, f"joint {int(bad[0])}: actuated flag differs from the robot's"
    frames: list[tuple[str, Array]] = []
    for i, leg in enumerate(model.legs):
        for j, d in enumerate(leg.dyads):
            frames.append((f"legs[{i}].dyads[{j}].T0", d.T0))
    frames += [("T_world_base", model.T_world_base), ("T_platform_tool", model.T_platform_tool)]
    arrays: list[tuple[str, Array]] = [*frames, ("platform_points", model.platform_points)]
    for i, leg in enumerate(model.legs):
        arrays.append((f"legs[{i}].leg_end", leg.leg_end))
        for j, d in enumerate(leg.dyads):
            arrays.append((f"legs[{i}].dyads[{j}].twist", d.twist))
    if model.leg_end_distances is not None:
        arrays.append(("leg_end_distances", model.leg_end_distances))
    for name, a in arrays:
        if not np.all(np.isfinite(a)):
            return Nack.NON_FINITE, f"{name}: contains NaN or inf"
    for name, T in frames:
        R = T[:3, :3]
        err = float(np.max(np.abs(R.T @ R - np.eye(3))))
        if err > SE3_TOL or np.linalg.det(R) <= 0:
            return Nack.NOT_SE3, f"{name}: rotation is not orthonormal (|R^T R - I| = {err:.3g})"
    for i, leg in enumerate(model.legs):
        for j, d in enumerate(leg.dyads):
            v, w = d.twist[:3], d.twist[3:]
            nw, nv = float(np.linalg.norm(w)), float(np.linalg.norm(v))
            ok = (abs(nw - 1) < TWIST_TOL and nv < TWIST_TOL) or (
                nw < TWIST_TOL and abs(nv - 1) < TWIST_TOL
            )
            if not ok:
                return (
                    Nack.BAD_TWIST,
                    f"legs[{i}].dyads[{j}].twist: not a unit revolute (0, w) "
                    "or prismatic (v, 0) twist",
                )
    return None


# ------------------------------------------------------------------ controller
@dataclass(frozen=True, eq=False)
class ActiveModel:
    robot: Robot
    hash: bytes
    version: str
    transfer_id: int


@dataclass
class _Transfer:
    transfer_id: int
    total: int
    model_hash: bytes
    version: str
    buf: bytearray
    have: bytearray

    def missing(self) -> list[int]:
        """Indices of the blocks not yet received."""
        return [k for k, h in enumerate(self.have) if not h]

    def put(self, off: int, data: bytes) -> None:
        end = off + len(data)
        # Only whole, aligned blocks (or the final short one) count as received.
        if off % ap.BLOCK or end > self.total or (len(data) % ap.BLOCK and end != self.total):
            return
        self.buf[off:end] = data
        for k in range(off // ap.BLOCK, -(-end // ap.BLOCK)):
            self.have[k] = 1


@dataclass
class ControllerStats:
    corrupt_messages: int = 0
    pushes_begun: int = 0
    activations: int = 0
    rejections: int = 0
    hash_mismatches: int = 0
    log: list[str] = field(default_factory=list)


class ControllerSim:
    """The simulated controller on ``bus``; ``start()`` it, ``stop()`` it.

    Parameters
    ----------
    bus : can.BusABC
        Its endpoint on the CAN link (python-can bus, possibly timed / faulty).
    true_robot : Robot
        The robot as built (its errors included); defines the layout.
    model : Robot, optional
        The initially active model, normally the nominal one (default: ``true_robot``).
    q_act0 : (n_act,) array, optional
        Initial module positions (rad / mm).
    q_passive0 : (n_passive,) array, optional
        Start value for the loop-closure solve (e.g. the home pose).
    module_faults : dict module id -> ModuleFault, optional
    on_activate : callable, optional
        Called as ``on_activate(transfer_id, model_hash, blob, version)`` after each
        activation (e.g. ``parcal controller-sim --activation-log``).
    """

    def __init__(
        self,
        bus: can.BusABC,
        true_robot: Robot,
        model: Robot | None = None,
        *,
        q_act0: Array | None = None,
        q_passive0: Array | None = None,
        module_faults: dict[int, ModuleFault] | None = None,
        txid: int = DEFAULT_CONTROLLER_TX,
        rxid: int = DEFAULT_GATEWAY_TX,
        params: dict[str, Any] | None = None,
        module_speed: float = 4.0,
        on_activate: Callable[[int, bytes, bytes, str], None] | None = None,
    ) -> None:
        self.bus = bus
        self.on_activate = on_activate
        self.true_robot = true_robot
        n_act = int(np.sum(true_robot.actuated_mask))
        if n_act > 31:
            raise ValueError(
                f"true_robot: {n_act} actuated joints, a PowerCube bus holds 31 modules"
            )
        self.module_ids = list(range(1, n_act + 1))
        q_act0 = np.zeros(n_act) if q_act0 is None else np.asarray(q_act0, dtype=float)
        if q_act0.shape != (n_act,):
            raise ValueError(f"q_act0: expected shape ({n_act},), got {q_act0.shape}")
        self._q_passive = (
            np.zeros(true_robot.n_joints - n_act)
            if q_passive0 is None
            else np.asarray(q_passive0, dtype=float)
        )
        faults = module_faults or {}
        limits = true_robot.limits[true_robot.actuated_mask]
        modules = []
        for k, mid in enumerate(self.module_ids):
            lo, hi = limits[k]
            modules.append(
                ModuleSim(
                    mid,
                    position=float(np.float32(q_act0[k])),
                    min_pos=float(lo) if np.isfinite(lo) else -np.pi,
                    max_pos=float(hi) if np.isfinite(hi) else np.pi,
                    max_vel=module_speed,
                    fault=faults.get(mid, ModuleFault()),
                )
            )
        self.bank = ModuleBank(bus, modules)
        check_isotp_ids(txid, rxid)
        self.txid, self.rxid = txid, rxid
        self.params = isotp_params(**(params or {}))
        self.stats = ControllerStats()
        self._lock = threading.Lock()
        self._transfer: _Transfer | None = None
        self._done: dict[int, tuple[MsgType, bytes]] = {}  # transfer id -> final reply body
        self._done_hash: dict[int, bytes] = {}
        self.activation_log: list[tuple[int, bytes, bytes]] = []  # (transfer id, hash, blob)
        initial = model if model is not None else true_robot
        blob = codec.encode(initial, "initial")
        self.active = ActiveModel(initial, codec.model_hash(blob), "initial", 0)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.notifier: can.Notifier | None = None
        self.stack: isotp.NotifierBasedCanStack | None = None
        self._q_cache: tuple[tuple[float, ...], Array] | None = None
        # actuated values of the last passive solve, the start of the next continuation
        self._q_act_solved: Array | None = None

    # -------------------------------------------------------------- lifecycle
    def start(self) -> ControllerSim:
        self.notifier = can.Notifier(self.bus, [self.bank.on_message], timeout=0.01)
        self.stack = make_stack(self.bus, self.notifier, self.txid, self.rxid, self.params)
        self.stack.start()
        self.bank.start()
        self._thread = threading.Thread(target=self._run, name="controller-sim", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
        self.bank.stop()
        if self.stack is not None:
            self.stack.stop()
        if self.notifier is not None:
            self.notifier.stop()

    def __enter__(self) -> ControllerSim:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------- the robot
    def joint_values(self) -> Array:
        """The controller's readings: module positions and encoder values, flat (n_joints,)."""
        q_act = np.array(self.bank.positions(self.module_ids))
        key = tuple(q_act.tolist())
        if self._q_cache is not None and self._q_cache[0] == key:
            return self._q_cache[1].copy()
        if self._q_act_solved is None:
            qp = solve_passive(self.true_robot, q_act, self._q_passive)
        else:
            qp = solve_passive_path(self.true_robot, self._q_act_solved, q_act, self._q_passive)
        self._q_passive = qp
        self._q_act_solved = q_act
        q = np.empty(self.true_robot.n_joints)
        q[self.true_robot.actuated_mask] = q_act
        q[self.true_robot.passive_mask] = qp
        self._q_cache = (key, q)
        return q.copy()

    def tool_pose(self) -> Array:
        """T_{B0,E} by the active model at the current readings, (4, 4) mm."""
        model = self.active.robot
        return tool_pose(model, self.joint_values())

    # -------------------------------------------------------------- protocol
    def _run(self) -> None:
        assert self.stack is not None
        for data in received(self.stack, self._stop):
            try:
                mtype, ident, body = ap.unpack(data)
                out = self._handle(mtype, ident, body)
            except ap.ProtocolError as exc:
                self.stats.corrupt_messages += 1
                log.debug("controller: dropped message: %s", exc)
                continue
            if out is not None:
                try:
                    self.stack.send(out)
                except RuntimeError as exc:  # tx queue full
                    log.warning("controller: cannot reply: %s", exc)

    def _handle(self, mtype: MsgType, ident: int, body: bytes) -> bytes | None:
        if mtype == MsgType.CHUNK:
            self._chunk(ident, body)
            return None
        if mtype == MsgType.BEGIN:
            return self._begin(ident, body)
        if mtype == MsgType.COMMIT:
            if len(body) != 4:
                raise ap.ProtocolError("COMMIT body length")
            return self._commit(ident, ap.TRANSFER.unpack(body)[0])
        if mtype == MsgType.QUERY_ACTIVE:
            a = self.active
            return ap.pack(
                MsgType.ACTIVE, ident, ap.ACTIVE.pack(1, a.transfer_id, a.hash) + ap.text(a.version)
            )
        if mtype == MsgType.READ_ENCODERS:
            qp = self.joint_values()[self.true_robot.passive_mask]
            return ap.pack(MsgType.ENCODERS, ident, bytes([qp.size]) + qp.astype("<f8").tobytes())
        if mtype == MsgType.QUERY_TOOL:
            T = self.tool_pose()
            ok = bool(np.all(np.isfinite(T)))
            return ap.pack(MsgType.TOOL, ident, bytes([ok]) + T[:3].astype("<f8").tobytes())
        return None  # replies are not requests

    def _nack(self, ident: int, tid: int, reason: Nack, detail: str) -> bytes:
        return ap.pack(MsgType.NACK, ident, ap.NACK.pack(tid, int(reason)) + ap.text(detail, 200))

    def _begin(self, ident: int, body: bytes) -> bytes:
        if len(body) < ap.BEGIN.size + 1:
            raise ap.ProtocolError("BEGIN body truncated")
        tid, total, mhash = ap.BEGIN.unpack(body[: ap.BEGIN.size])
        version, _ = ap.read_text(body, ap.BEGIN.size)
        with self._lock:
            if tid in self._done:
                if self._done_hash[tid] != mhash:
                    return self._nack(
                        ident,
                        tid,
                        Nack.TRANSFER_ID_REUSED,
                        f"transfer {tid} already finished with another model hash",
                    )
                mtype, rbody = self._done[tid]
                return ap.pack(mtype, ident, rbody)
            t = self._transfer
            if t is None or t.transfer_id != tid or t.model_hash != mhash or t.total != total:
                if total < codec.HASH_SIZE + 8:
                    return self._nack(
                        ident, tid, Nack.DECODE_ERROR, f"total_len: {total} bytes is too short"
                    )
                n_blocks = -(-total // ap.BLOCK)
                t = _Transfer(tid, total, mhash, version, bytearray(total), bytearray(n_blocks))
                self._transfer = t
                self.stats.pushes_begun += 1
            held = sum(
                n for _, n in ap.blocks_to_ranges([k for k, h in enumerate(t.have) if h], total)
            )
        return ap.pack(MsgType.BEGIN_OK, ident, ap.BEGIN_OK.pack(tid, held))

    def _chunk(self, tid: int, body: bytes) -> None:
        if len(body) < 2:
            raise ap.ProtocolError("CHUNK body truncated")
        (off,) = ap.CHUNK.unpack(body[:2])
        data = body[2:]
        with self._lock:
            t = self._transfer
            if t is not None and t.transfer_id == tid:
                t.put(off, data)

    def _commit(self, ident: int, tid: int) -> bytes:
        with self._lock:
            if tid in self._done:
                mtype, rbody = self._done[tid]
                return ap.pack(mtype, ident, rbody)
            t = self._transfer
            if t is None or t.transfer_id != tid:
                return self._nack(
                    ident, tid, Nack.UNKNOWN_TRANSFER, f"no transfer {tid} in progress"
                )
            missing = t.missing()
            if missing:
                return ap.pack(MsgType.MISSING, ident, ap.pack_missing(tid, missing))
            self._transfer = None
            blob = bytes(t.buf)
            # End-to-end check: the blob must hash to what BEGIN announced and to its own trailer.
            if (
                codec.model_hash(blob) != t.model_hash
                or hashlib.sha256(blob[: -codec.HASH_SIZE]).digest() != t.model_hash
            ):
                self.stats.hash_mismatches += 1
                return self._nack(
                    ident,
                    tid,
                    Nack.HASH_MISMATCH,
                    "SHA-256 of the received model does not match the announced hash",
                )
            final = self._validate_and_activate(tid, t, blob)
            self._done[tid] = final
            self._done_hash[tid] = t.model_hash
            return ap.pack(final[0], ident, final[1])

    def _validate_and_activate(self, tid: int, t: _Transfer, blob: bytes) -> tuple[MsgType, bytes]:
        def nack(reason: Nack, detail: str) -> tuple[MsgType, bytes]:
            self.stats.rejections += 1
            self.stats.log.append(f"transfer {tid}: NACK {reason.name}: {detail}")
            return MsgType.NACK, ap.NACK.pack(tid, int(reason)) + ap.text(detail, 200)

        try:
            decoded = codec.decode(blob)
        except codec.CodecError as exc:
            return nack(Nack.DECODE_ERROR, str(exc))
        problem = validate_model(decoded.robot, self.true_robot, len(self.module_ids))
        if problem is not None:
            return nack(*problem)
        # Atomic activation: one reference assignment, readers see old or new, never a mix.
        self.active = ActiveModel(decoded.robot, decoded.hash, t.version, tid)
        self.activation_log.append((tid, decoded.hash, blob))
        self.stats.activations += 1
        self.stats.log.append(f"transfer {tid}: activated {t.version} {decoded.hash.hex()[:16]}")
        if self.on_activate is not None:
            try:
                self.on_activate(tid, decoded.hash, blob, t.version)
            except Exception:  # a listener must not break the controller
                log.exception("controller: activation listener failed")
        return MsgType.ACK, ap.ACK.pack(tid, decoded.hash)
