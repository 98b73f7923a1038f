"""The amtec/SCHUNK PowerCube module protocol over CAN (the M5 protocol of libm5api).

Identifiers (11 bit), as in libm5api's ``ProtocolCommands.h``:

- ``0x0C0 + id`` (MSGID_GET): parameter reads sent to module ``id`` (1..31);
- ``0x0E0 + id`` (MSGID_SET): commands, parameter writes and motion to ``id``;
- ``0x0A0 + id`` (MSGID_ACK): every reply of module ``id``;
- ``0x100`` (MSGID_ALL): broadcast commands (RESET, HOME, HALT, WATCHDOG).

Byte 0 of a request is the command (CMDID_*), byte 1 the parameter or motion
mode, then the value: float32 or int32, little-endian. Replies echo bytes 0
and 1. Layouts used here:

=====================  ====================================  ==================================
request                data                                  reply (on 0x0A0+id)
=====================  ====================================  ==================================
GET_EXTENDED p         ``0A p``                              ``0A p v0 v1 v2 v3``
GET FPOSSTATEDIO       ``0A 62``                             ``0A 62 f32(pos) short_state dio``
SET_EXTENDED p v       ``08 p v0 v1 v2 v3``                  ``08 p short_state``
SET_MOTION FRAMP x     ``0B 04 f32(x)``                      ``0B 04 short_state``
RESET/HOME/HALT/WDG    ``00``/``01``/``02``/``07``           same byte (per-module requests only)
=====================  ====================================  ==================================

``short_state`` is one byte: bit0 ERROR, bit1 HOME, bit2 HALT, bit3 MOTION
(libm5api packs the same flags into the acknowledgement of motion commands).
The full 32-bit state (PARID_ACT_STATE) uses the STATEID_MOD_* bits below.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

import can

MSGID_ACK = 0x0A0
MSGID_GET = 0x0C0
MSGID_SET = 0x0E0
MSGID_ALL = 0x100
MODULE_IDS = range(1, 32)

# Commands (byte 0)
CMD_RESET = 0x00
CMD_HOME = 0x01
CMD_HALT = 0x02
CMD_WATCHDOG = 0x07
CMD_SET_EXTENDED = 0x08
CMD_GET_EXTENDED = 0x0A
CMD_SET_MOTION = 0x0B

# Motion modes (byte 1 of SET_MOTION)
MOT_FRAMP = 0x04
MOT_FSTEP = 0x06
MOT_FVEL = 0x07

# Parameters (byte 1 of GET/SET_EXTENDED)
PAR_DEF_SERIALNO = 0x1A
PAR_ACT_STATE = 0x27
PAR_ACT_FPOS = 0x3C
PAR_ACT_FVEL = 0x41
PAR_ACT_FMINPOS = 0x45
PAR_ACT_FMAXPOS = 0x46
PAR_ACT_FMAXVEL = 0x48
PAR_ACT_FMAXACC = 0x4A
PAR_ACT_FPOSSTATEDIO = 0x62

FLOAT_PARAMS = frozenset(
    {PAR_ACT_FPOS, PAR_ACT_FVEL, PAR_ACT_FMINPOS, PAR_ACT_FMAXPOS, PAR_ACT_FMAXVEL, PAR_ACT_FMAXACC}
)
INT_PARAMS = frozenset({PAR_ACT_STATE, PAR_DEF_SERIALNO})

# Module state bits (STATEID_MOD_*)
STATE_ERROR = 0x00000001
STATE_HOME_OK = 0x00000002
STATE_HALTED = 0x00000004
STATE_POWERFAULT = 0x00000008
STATE_TOW_ERROR = 0x00000010
STATE_COMM_ERROR = 0x00000020
STATE_SWR = 0x00000040
STATE_SW1 = 0x00000080
STATE_SW2 = 0x00000100
STATE_BRAKEACTIVE = 0x00000200
STATE_CURLIMIT = 0x00000400
STATE_MOTION = 0x00000800
STATE_RAMP_ACC = 0x00001000
STATE_RAMP_STEADY = 0x00002000
STATE_RAMP_DEC = 0x00004000
STATE_RAMP_END = 0x00008000
STATE_INPROGRESS = 0x00010000
STATE_FULLBUFFER = 0x00020000
STATE_BEYOND_HARD = 0x02000000
STATE_BEYOND_SOFT = 0x04000000

STATE_NAMES = {
    STATE_ERROR: "ERROR",
    STATE_HOME_OK: "HOME_OK",
    STATE_HALTED: "HALTED",
    STATE_POWERFAULT: "POWERFAULT",
    STATE_TOW_ERROR: "TOW_ERROR",
    STATE_COMM_ERROR: "COMM_ERROR",
    STATE_SWR: "SWR",
    STATE_SW1: "SW1",
    STATE_SW2: "SW2",
    STATE_BRAKEACTIVE: "BRAKEACTIVE",
    STATE_CURLIMIT: "CURLIMIT",
    STATE_MOTION: "MOTION",
    STATE_RAMP_ACC: "RAMP_ACC",
    STATE_RAMP_STEADY: "RAMP_STEADY",
    STATE_RAMP_DEC: "RAMP_DEC",
    STATE_RAMP_END: "RAMP_END",
    STATE_INPROGRESS: "INPROGRESS",
    STATE_FULLBUFFER: "FULLBUFFER",
    STATE_BEYOND_HARD: "BEYOND_HARD",
    STATE_BEYOND_SOFT: "BEYOND_SOFT",
}

SHORT_ERROR, SHORT_HOME, SHORT_HALT, SHORT_MOTION = 0x01, 0x02, 0x04, 0x08


def state_names(state: int) -> list[str]:
    """Names of the set state bits, e.g. ``["ERROR", "TOW_ERROR"]``."""
    return [name for bit, name in STATE_NAMES.items() if state & bit]


def short_state(state: int) -> int:
    """The one-byte state of acknowledgements (bit0 ERROR, bit1 HOME, bit2 HALT, bit3 MOTION)."""
    return (
        (SHORT_ERROR if state & STATE_ERROR else 0)
        | (SHORT_HOME if state & STATE_HOME_OK else 0)
        | (SHORT_HALT if state & STATE_HALTED else 0)
        | (SHORT_MOTION if state & STATE_MOTION else 0)
    )


def check_module_id(module_id: int) -> int:
    if module_id not in MODULE_IDS:
        raise ValueError(f"module_id: {module_id} is outside 1..31")
    return module_id


def f32(value: float) -> bytes:
    if not math.isfinite(value):
        raise ValueError(f"value: {value} is not finite")
    return struct.pack("<f", value)


def get_param(module_id: int, par: int) -> can.Message:
    """GET_EXTENDED request for parameter ``par``."""
    return can.Message(
        arbitration_id=MSGID_GET + check_module_id(module_id),
        data=bytes([CMD_GET_EXTENDED, par]),
        is_extended_id=False,
    )


def set_param(module_id: int, par: int, value: float | int) -> can.Message:
    """SET_EXTENDED request; float32 for FLOAT_PARAMS, int32 otherwise."""
    raw = f32(float(value)) if par in FLOAT_PARAMS else struct.pack("<i", int(value))
    return can.Message(
        arbitration_id=MSGID_SET + check_module_id(module_id),
        data=bytes([CMD_SET_EXTENDED, par]) + raw,
        is_extended_id=False,
    )


def set_motion(module_id: int, target: float, mode: int = MOT_FRAMP) -> can.Message:
    """SET_MOTION request: ramp (FRAMP) to ``target`` rad (or mm)."""
    return can.Message(
        arbitration_id=MSGID_SET + check_module_id(module_id),
        data=bytes([CMD_SET_MOTION, mode]) + f32(target),
        is_extended_id=False,
    )


def command(module_id: int | None, cmd: int) -> can.Message:
    """RESET, HOME, HALT or WATCHDOG to one module, or broadcast (``module_id=None``)."""
    if cmd not in (CMD_RESET, CMD_HOME, CMD_HALT, CMD_WATCHDOG):
        raise ValueError(f"cmd: 0x{cmd:02X} is not RESET/HOME/HALT/WATCHDOG")
    arb = MSGID_ALL if module_id is None else MSGID_SET + check_module_id(module_id)
    return can.Message(arbitration_id=arb, data=bytes([cmd]), is_extended_id=False)


@dataclass(frozen=True)
class Reply:
    """A decoded module reply."""

    module_id: int
    cmd: int
    par: int | None
    payload: bytes

    def float_value(self) -> float:
        return float(struct.unpack("<f", self.payload[:4])[0])

    def int_value(self) -> int:
        return int(struct.unpack("<i", self.payload[:4])[0])

    def fpos_state_dio(self) -> tuple[float, int, int]:
        pos = float(struct.unpack("<f", self.payload[:4])[0])
        return pos, self.payload[4], self.payload[5]


def parse_reply(msg: can.Message) -> Reply | None:
    """A reply on 0x0A1..0x0BF, or None for any other frame (or a malformed one)."""
    arb = msg.arbitration_id
    if msg.is_extended_id or not (MSGID_ACK + 1 <= arb <= MSGID_ACK + 31) or len(msg.data) == 0:
        return None
    data = bytes(msg.data)
    cmd = data[0]
    if cmd in (CMD_GET_EXTENDED, CMD_SET_EXTENDED, CMD_SET_MOTION):
        if len(data) < 2:
            return None
        return Reply(arb - MSGID_ACK, cmd, data[1], data[2:])
    return Reply(arb - MSGID_ACK, cmd, None, data[1:])


def reply(module_id: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=MSGID_ACK + module_id, data=data, is_extended_id=False)
