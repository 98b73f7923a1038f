"""Controller addresses of the ``can://INTERFACE/CHANNEL?KEY=VALUE`` form, parsed.

Kept apart from :mod:`devices.powercube.transport` so that the API process can check
an address without loading the CAN transport (it never opens a bus).
"""

from __future__ import annotations

from typing import Any

import can


def _url_value(text: str) -> Any:
    """A query value of a ``can://`` URL: int, float, bool or the string."""
    if text in ("true", "false"):
        return text == "true"
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def parse_can_url(spec: str) -> tuple[str, str, dict[str, Any]]:
    """``can://INTERFACE/CHANNEL?KEY=VALUE...`` -> (interface, channel, keyword arguments).

    Raises ``ValueError`` naming what is wrong: an interface python-can does not know
    (``can.VALID_INTERFACES``), no channel, a key given twice.
    """
    from urllib.parse import parse_qsl, urlsplit

    u = urlsplit(spec)
    if u.scheme != "can" or u.fragment:
        raise ValueError(f"bus: {spec!r} is not can://INTERFACE/CHANNEL[?bitrate=N]")
    interface = u.netloc
    if interface not in can.VALID_INTERFACES:
        known = ", ".join(sorted(can.VALID_INTERFACES))
        raise ValueError(f"bus: interface {interface!r} is not one of python-can's ({known})")
    channel = u.path[1:]
    if not channel:
        raise ValueError(f"bus: {spec!r} names no channel (can://{interface}/CHANNEL)")
    kwargs: dict[str, Any] = {}
    for key, value in parse_qsl(u.query, keep_blank_values=True, strict_parsing=bool(u.query)):
        if key in kwargs or key in ("interface", "channel"):
            raise ValueError(f"bus: {spec!r}: {key!r} given twice")
        kwargs[key] = _url_value(value)
    return interface, channel, kwargs
