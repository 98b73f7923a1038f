"""``can://INTERFACE/CHANNEL`` bus addresses: any python-can interface (issue 14, item 5).

The generic path (``can.Bus(interface=..., channel=..., bitrate=...)``) is tested with
python-can's ``virtual`` interface, the only one this machine has: a gateway and a
controller simulator opened from ``can://virtual/...`` addresses push and verify a model.
"""

from __future__ import annotations

import uuid

import can
import pytest

from devices.powercube.address import parse_can_url
from devices.powercube.gateway import Gateway
from devices.powercube.sim import start_controller_at_home, thesis_true_robot
from devices.powercube.transport import open_bus
from kinematics.examples import thesis_robot
from service.deployments.service import check_controller, normalize_controller
from service.problems import Problem


@pytest.mark.parametrize(
    ("url", "want"),
    [
        ("can://socketcan/can0?bitrate=1000000", ("socketcan", "can0", {"bitrate": 1000000})),
        ("can://pcan/PCAN_USBBUS1?bitrate=1000000", ("pcan", "PCAN_USBBUS1", {"bitrate": 1000000})),
        ("can://slcan//dev/ttyACM0?bitrate=500000", ("slcan", "/dev/ttyACM0", {"bitrate": 500000})),
        (
            "can://kvaser/0?bitrate=1000000&fd=false&data_bitrate=2e6",
            ("kvaser", "0", {"bitrate": 1000000, "fd": False, "data_bitrate": 2e6}),
        ),
        ("can://vector/1?app_name=parcal", ("vector", "1", {"app_name": "parcal"})),
    ],
)
def test_can_urls_become_can_bus_arguments(url: str, want: tuple[object, ...]) -> None:
    assert parse_can_url(url) == want
    assert normalize_controller(url) == url  # an API request may name it


@pytest.mark.parametrize(
    ("url", "words"),
    [
        ("can://nosuch/can0", "not one of python-can's"),
        ("can://socketcan/", "names no channel"),
        ("can://socketcan/can0?bitrate=1&bitrate=2", "given twice"),
        ("can://socketcan/can0?channel=x", "given twice"),
        ("can://socketcan/can0#x", "is not can://"),
    ],
)
def test_bad_can_urls_say_what_is_wrong(url: str, words: str) -> None:
    with pytest.raises(ValueError, match=words):
        parse_can_url(url)
    with pytest.raises(Problem) as ei:
        check_controller(url)
    assert ei.value.status == 422 and "can://INTERFACE/CHANNEL" in ei.value.detail


def test_open_bus_goes_through_can_bus_with_the_virtual_interface() -> None:
    ch = f"url-{uuid.uuid4().hex[:8]}"
    a, b = (
        open_bus(f"can://virtual/{ch}?receive_own_messages=false"),
        open_bus(f"can://virtual/{ch}"),
    )
    try:
        assert isinstance(a, can.BusABC) and a.channel_info.endswith(ch)
        a.send(can.Message(arbitration_id=0x123, data=b"\x01\x02", is_extended_id=False))
        got = b.recv(timeout=5.0)
        assert got is not None and bytes(got.data) == b"\x01\x02"
    finally:
        a.shutdown()
        b.shutdown()


def test_a_deployment_over_can_virtual_is_verified() -> None:
    nominal = thesis_robot()
    ch = f"url-{uuid.uuid4().hex[:8]}"
    cbus, gbus = open_bus(f"can://virtual/{ch}"), open_bus(f"can://virtual/{ch}")
    ctl = start_controller_at_home(cbus, thesis_true_robot(nominal), nominal)
    gw = Gateway(gbus, nominal)
    try:
        with gw.deadline(60.0):  # a hang guard
            out = gw.push_model(nominal, "v7", transfer_id=7)
            active = gw.query_active()
        assert out.status == "verified", out.detail
        assert out.active_hash == out.model_hash == active.hash and active.version == "v7"
    finally:
        gw.close()
        ctl.stop()
        gbus.shutdown()
        cbus.shutdown()
