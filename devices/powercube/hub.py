"""A cross-process CAN link without kernel support: a socket hub and its ``can.BusABC`` client.

There is no vcan and no AF_CAN here, so processes share a bus through
:class:`HubServer`, a small broadcast hub on a Unix-domain socket (or TCP bound
to 127.0.0.1), and connect to it with :class:`HubBus`, a ``can.BusABC``
subclass. Every frame a client sends is forwarded to all other clients.

Wire format (little-endian), one 24-byte record per frame::

    f64 timestamp   arrival time on the simulated wire (time.time() clock)
    u32 arbitration_id
    u8  flags       bit0 extended id, bit1 remote frame, bit2 error frame
    u8  dlc
    u8  reserved[2]
    u8  data[8]

On connect the hub sends a hello: ``b"PCHB"`` + u32 bit rate (0 = unlimited).
With ``faults`` (:class:`~devices.powercube.faults.FaultConfig`) the hub loses,
corrupts, duplicates or delays each frame it forwards, independently per
receiver (:class:`~devices.powercube.faults.LinkFaults`).
With a bit rate the hub owns the one :class:`~devices.powercube.bitrate.BusMedium`
and stamps each frame with its arrival time; clients hold frames until then
and throttle their own sending to the same rate. python-can-remote was not
used because it is not installed and would add a websocket server for what
is 150 lines here.
"""

from __future__ import annotations

import contextlib
import os
import queue
import socket
import struct
import threading
import time
from typing import Any

import can

from devices.powercube.bitrate import BusMedium, hold_until
from devices.powercube.faults import FaultConfig, LinkFaults

Address = str | tuple[str, int]

_REC = struct.Struct("<dIBB2x8s")
_HELLO = b"PCHB"
_F_EXT, _F_RTR, _F_ERR = 1, 2, 4


def pack_frame(msg: can.Message, timestamp: float) -> bytes:
    flags = (
        (_F_EXT if msg.is_extended_id else 0)
        | (_F_RTR if msg.is_remote_frame else 0)
        | (_F_ERR if msg.is_error_frame else 0)
    )
    data = bytes(msg.data)
    return _REC.pack(timestamp, msg.arbitration_id, flags, len(data), data.ljust(8, b"\0"))


def unpack_frame(rec: bytes) -> can.Message:
    ts, arb, flags, dlc, data = _REC.unpack(rec)
    if dlc > 8:
        raise ValueError(f"hub record: dlc {dlc} > 8")
    return can.Message(
        timestamp=ts,
        arbitration_id=arb,
        is_extended_id=bool(flags & _F_EXT),
        is_remote_frame=bool(flags & _F_RTR),
        is_error_frame=bool(flags & _F_ERR),
        dlc=dlc,
        data=data[:dlc],
        is_rx=True,
    )


def _recv_exact(sock: socket.socket, n: int) -> bytes | None:
    buf = bytearray()
    while len(buf) < n:
        try:
            chunk = sock.recv(n - len(buf))
        except OSError:
            return None
        if not chunk:
            return None
        buf += chunk
    return bytes(buf)


def _make_socket(address: Address) -> socket.socket:
    if isinstance(address, str):
        return socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return s


class HubServer:
    """Broadcast hub; ``address`` is a socket path or ``("127.0.0.1", port)`` (port 0 = any).

    ``bitrate`` (bit/s) enables the shared wire model; None delivers at once.
    ``faults`` makes the link lossy: drawn per forwarded frame and receiver.
    """

    def __init__(
        self, address: Address, bitrate: int | None = None, faults: FaultConfig | None = None
    ) -> None:
        if not isinstance(address, str) and address[0] not in ("127.0.0.1", "localhost"):
            raise ValueError(f"address: the hub binds to 127.0.0.1 only, got {address[0]!r}")
        self.medium = None if bitrate is None else BusMedium(bitrate)
        self.faults = None if faults is None else LinkFaults(faults)
        self._requested = address
        self._sock = _make_socket(address)
        self._clients: dict[socket.socket, threading.Lock] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self.address: Address = address

    def start(self) -> HubServer:
        if isinstance(self._requested, str):
            if os.path.exists(self._requested):
                os.unlink(self._requested)
            self._sock.bind(self._requested)
        else:
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self._sock.bind(self._requested)
            self.address = ("127.0.0.1", self._sock.getsockname()[1])
        self._sock.listen(16)
        t = threading.Thread(target=self._accept_loop, name="can-hub-accept", daemon=True)
        t.start()
        self._threads.append(t)
        return self

    def _accept_loop(self) -> None:
        self._sock.settimeout(0.2)
        while not self._stop.is_set():
            try:
                conn, _ = self._sock.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            if isinstance(self.address, tuple):
                conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            rate = 0 if self.medium is None else self.medium.bitrate
            # Register before the hello: a client that has its hello must not miss frames
            # that other clients send right after.
            lock = threading.Lock()
            with self._lock:
                self._clients[conn] = lock
            with lock:
                conn.sendall(_HELLO + struct.pack("<I", rate))
            t = threading.Thread(target=self._client_loop, args=(conn,), daemon=True)
            t.start()
            self._threads.append(t)

    def _client_loop(self, conn: socket.socket) -> None:
        while not self._stop.is_set():
            rec = _recv_exact(conn, _REC.size)
            if rec is None:
                break
            msg = unpack_frame(rec)
            ts = time.time() if self.medium is None else self.medium.schedule(msg)
            out = _REC.pack(ts, *_REC.unpack(rec)[1:])
            with self._lock:
                targets = [(c, lk) for c, lk in self._clients.items() if c is not conn]
            for c, lk in targets:
                if self.faults is None:
                    records = [out]
                else:
                    records = [pack_frame(m, ts + extra) for m, extra in self.faults.apply(msg)]
                try:
                    with lk:
                        for r in records:
                            c.sendall(r)
                except OSError:
                    self._drop(c)
        self._drop(conn)

    def _drop(self, conn: socket.socket) -> None:
        with self._lock:
            self._clients.pop(conn, None)
        with contextlib.suppress(OSError):
            conn.close()

    @property
    def n_clients(self) -> int:
        with self._lock:
            return len(self._clients)

    def stop(self) -> None:
        self._stop.set()
        with contextlib.suppress(OSError):
            self._sock.close()
        with self._lock:
            conns = list(self._clients)
        for c in conns:
            self._drop(c)
        if isinstance(self._requested, str) and os.path.exists(self._requested):
            os.unlink(self._requested)


def parse_address(socket_path: str | None, port: int | None) -> Address:
    """CLI helper: exactly one of a socket path or a TCP port on 127.0.0.1."""
    if (socket_path is None) == (port is None):
        raise ValueError("address: give exactly one of --socket PATH or --port N")
    if socket_path is not None:
        return socket_path
    assert port is not None
    if not (0 <= port <= 65535):
        raise ValueError(f"port: {port} is outside 0..65535")
    return ("127.0.0.1", port)


class HubBus(can.BusABC):
    """A ``can.BusABC`` endpoint on a :class:`HubServer`.

    Parameters
    ----------
    address : str or (host, port)
        The hub's socket path or 127.0.0.1 TCP address.
    connect_timeout : float
        Seconds to keep retrying the connection (the hub may still be starting).
    """

    def __init__(self, address: Address, connect_timeout: float = 5.0, **kwargs: Any) -> None:
        deadline = time.time() + connect_timeout
        last: Exception | None = None
        while True:
            self._sock = _make_socket(address)
            try:
                self._sock.connect(address)
                break
            except OSError as exc:
                self._sock.close()
                last = exc
                if time.time() > deadline:
                    raise can.CanInitializationError(
                        f"hub {address}: cannot connect: {last}"
                    ) from exc
                time.sleep(0.05)
        # a listener that is not a hub may never send a hello: do not wait forever
        self._sock.settimeout(max(1.0, deadline - time.time()))
        hello = _recv_exact(self._sock, 8)
        self._sock.settimeout(None)
        if hello is None or hello[:4] != _HELLO:
            self._sock.close()
            raise can.CanInitializationError(f"hub {address}: not a parcal CAN hub")
        rate = struct.unpack("<I", hello[4:])[0]
        self.bitrate: int | None = rate or None
        self._medium = None if rate == 0 else BusMedium(rate)
        self._queue: queue.Queue[can.Message | None] = queue.Queue()
        self._send_lock = threading.Lock()
        self._closed = False
        self.channel_info = f"parcal CAN hub {address}"
        self._reader = threading.Thread(target=self._read_loop, name="can-hub-reader", daemon=True)
        self._reader.start()
        super().__init__(channel=str(address), **kwargs)

    def _read_loop(self) -> None:
        while not self._closed:
            rec = _recv_exact(self._sock, _REC.size)
            if rec is None:
                self._queue.put(None)
                return
            self._queue.put(unpack_frame(rec))

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self._closed:
            raise can.CanOperationError("hub bus is closed")
        try:
            msg = self._queue.get(timeout=timeout)
        except queue.Empty:
            return None, False
        if msg is None:
            self._closed = True
            raise can.CanOperationError("hub connection closed")
        hold_until(msg.timestamp)
        return msg, False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self._closed:
            raise can.CanOperationError("hub bus is closed")
        now = time.time()
        if self._medium is not None:
            # Throttle to the wire rate; the hub stamps the authoritative arrival time.
            self._medium.throttle(self._medium.schedule(msg, now))
        try:
            with self._send_lock:
                self._sock.sendall(pack_frame(msg, now))
        except OSError as exc:
            raise can.CanOperationError(f"hub send failed: {exc}") from exc

    def shutdown(self) -> None:
        super().shutdown()
        self._closed = True
        with contextlib.suppress(OSError):
            self._sock.shutdown(socket.SHUT_RDWR)
        self._sock.close()
