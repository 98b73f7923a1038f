"""The base of every bus wrapper (bit-rate timing, counting, fault injection).

A real ``BusABC`` subclass (``_recv_internal`` / ``send``) that delegates to an
inner bus, so that ``can.Notifier`` and ``isotp.NotifierBasedCanStack`` accept
the wrapped bus. It is a module of its own so that the wrappers
(:mod:`devices.powercube.transport`, :mod:`devices.powercube.faults`) and the
hub that uses the fault model do not import each other in a circle.
"""

from __future__ import annotations

from typing import Any

import can

__all__ = ["WrappedBus"]


class WrappedBus(can.BusABC):
    """A bus that delegates to ``inner``; subclasses change what passes through."""

    def __init__(self, inner: can.BusABC, **kwargs: Any) -> None:
        self.inner = inner
        self.channel_info = f"{type(self).__name__}({inner.channel_info})"
        super().__init__(channel=str(getattr(inner, "channel_info", "")), **kwargs)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self.inner.recv(timeout), False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.inner.send(msg, timeout)

    def shutdown(self) -> None:
        super().shutdown()
        self.inner.shutdown()
