"""CAN transport on python-can buses: the in-process ``virtual`` bus with a bit-rate model.

Everything above this module talks to a :class:`can.BusABC`; what is below it
is one of

- :func:`open_virtual_bus`: python-can's in-process ``virtual`` bus, wrapped in a
  :class:`TimedBus` when a bit rate is given (all endpoints of one channel
  share one :class:`~devices.powercube.bitrate.BusMedium`);
- :class:`devices.powercube.hub.HubBus`: a cross-process link through a small
  Unix-domain-socket (or 127.0.0.1 TCP) hub, because there is no kernel CAN
  (no vcan, no AF_CAN) here;
- either of them wrapped in :class:`devices.powercube.faults.FaultyBus`.

:class:`devices.powercube.wrapped.WrappedBus` is the base of the wrappers: a real
``BusABC`` subclass that delegates to an inner bus.
"""

from __future__ import annotations

import copy
import threading
from typing import Any

import can

from devices.powercube.bitrate import BusMedium, hold_until
from devices.powercube.wrapped import WrappedBus


class TimedBus(WrappedBus):
    """Give an inner bus the timing of a real wire (see :class:`BusMedium`).

    The inner bus must keep the sender's timestamp (the virtual bus with
    ``preserve_timestamps=True``): ``send`` stamps each frame with its arrival
    time on the shared medium, ``recv`` holds it until then.
    """

    def __init__(self, inner: can.BusABC, medium: BusMedium, **kwargs: Any) -> None:
        self.medium = medium
        super().__init__(inner, **kwargs)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        msg = self.inner.recv(timeout)
        if msg is not None:
            hold_until(msg.timestamp)
        return msg, False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        arrival = self.medium.schedule(msg)
        out = copy.copy(msg)
        out.timestamp = arrival
        self.medium.throttle(arrival)
        self.inner.send(out, timeout)


class CountingBus(WrappedBus):
    """Count the frames and data bytes sent through ``inner`` (thread-safe)."""

    def __init__(self, inner: can.BusABC, **kwargs: Any) -> None:
        self._lock = threading.Lock()
        self.sent_frames = 0
        self.sent_messages: list[can.Message] | None = None
        super().__init__(inner, **kwargs)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        with self._lock:
            self.sent_frames += 1
            if self.sent_messages is not None:
                self.sent_messages.append(msg)
        self.inner.send(msg, timeout)


_media: dict[str, BusMedium] = {}
_media_lock = threading.Lock()


def medium_for(channel: str, bitrate: int) -> BusMedium:
    """The shared medium of an in-process channel (created on first use)."""
    with _media_lock:
        m = _media.get(channel)
        if m is None or m.bitrate != bitrate:
            m = BusMedium(bitrate)
            _media[channel] = m
        return m


def open_virtual_bus(channel: str, bitrate: int | None = None) -> can.BusABC:
    """One endpoint of python-can's in-process ``virtual`` bus ``channel``.

    With ``bitrate`` (bit/s), the endpoint is a :class:`TimedBus` on the
    channel's shared medium; without, frames are delivered instantly.
    """
    inner = can.Bus(interface="virtual", channel=channel, preserve_timestamps=bitrate is not None)
    if bitrate is None:
        return inner
    return TimedBus(inner, medium_for(channel, bitrate))


def open_bus(spec: str) -> can.BusABC:
    """A bus from a one-string configuration (for services and worker tasks).

    - ``hub:///path/to.sock``: a :class:`~devices.powercube.hub.HubBus` on a Unix socket;
    - ``hub://127.0.0.1:PORT``: the same over TCP on the loopback interface;
    - ``virtual://CHANNEL`` or ``virtual://CHANNEL?bitrate=N``: the in-process virtual bus;
    - ``can://INTERFACE/CHANNEL?bitrate=N&KEY=VALUE...``: any python-can interface
      (``socketcan``, ``pcan``, ``kvaser``, ``ixxat``, ``vector``, ``slcan``, ``virtual``,
      ...) through ``can.Bus(interface=INTERFACE, channel=CHANNEL, bitrate=N, KEY=VALUE)``,
      e.g. ``can://socketcan/can0?bitrate=1000000``, ``can://pcan/PCAN_USBBUS1?bitrate=1000000``,
      ``can://slcan//dev/ttyACM0?bitrate=1000000`` (integer and decimal values are passed
      as numbers, ``true`` / ``false`` as booleans).
    """
    from urllib.parse import urlsplit

    from devices.powercube.hub import HubBus

    u = urlsplit(spec)
    if u.scheme == "can":
        from devices.powercube.address import parse_can_url

        interface, channel, kwargs = parse_can_url(spec)
        return can.Bus(interface=interface, channel=channel, **kwargs)
    if u.scheme == "hub":
        if u.netloc and u.port is not None:
            if u.hostname not in ("127.0.0.1", "localhost"):
                raise ValueError(f"bus: {spec!r}: the hub listens on 127.0.0.1 only")
            return HubBus(("127.0.0.1", u.port))
        if u.path:
            return HubBus(u.path)
    if u.scheme == "virtual" and u.netloc:
        from urllib.parse import parse_qs

        q = parse_qs(u.query)
        rate = int(q["bitrate"][0]) if "bitrate" in q else None
        return open_virtual_bus(u.netloc, rate)
    raise ValueError(
        f"bus: {spec!r} is not hub:///PATH, hub://127.0.0.1:PORT, "
        "virtual://CHANNEL[?bitrate=N] or can://INTERFACE/CHANNEL[?bitrate=N]"
    )
