"""The acknowledged model-transfer protocol carried over ISO-TP (gateway <-> controller).

ISO-TP (ISO 15765-2, package ``can-isotp``) segments messages into CAN frames
but detects neither lost nor corrupted frames, so every application message
ends in a CRC-32 (zlib) and a model transfer is verified end to end by the
model's SHA-256 (the hash in the ``PCRM`` blob, :mod:`codec`).

Message = ``type u8 | id u32 | body | crc32 u32`` (little-endian). ``id`` is
the request id (echoed by the reply) or, for CHUNK, the transfer id.

======  ==============  ====================================================================
type    name            body
======  ==============  ====================================================================
0x01    BEGIN           transfer_id u32, total_len u16, model_hash 32B, version (u8 len + UTF-8)
0x02    CHUNK           offset u16 (multiple of BLOCK), data (no reply)
0x03    COMMIT          transfer_id u32
0x04    QUERY_ACTIVE    -
0x05    READ_ENCODERS   -
0x06    QUERY_TOOL      -
0x81    BEGIN_OK        transfer_id u32, bytes already held u16
0x82    ACK             transfer_id u32, active model hash 32B
0x83    MISSING         transfer_id u32, first block u16, count u16, bitmap (bit k: block first+k)
0x84    ACTIVE          has u8, transfer_id u32, hash 32B, version (u8 len + UTF-8)
0x85    ENCODERS        n u8, n x f64 (passive joint values, rad/mm)
0x86    TOOL            ok u8, 12 x f64 (rows 0..2 of T_{B0,E}, mm)
0x8F    NACK            transfer_id u32, reason u8, detail (u8 len + UTF-8)
======  ==============  ====================================================================

A push is BEGIN, the CHUNKs, then COMMIT; the controller answers COMMIT with
MISSING (a bitmap of the 16-byte blocks it lacks, up to 256 blocks per reply,
so one small reply describes a whole lossy round) until it holds every byte, then verifies the
hash, decodes, validates and activates atomically, and answers ACK or NACK.
Outcomes are kept per transfer id, so a repeated BEGIN/COMMIT of a finished
transfer returns the same answer (idempotent retries).
"""

from __future__ import annotations

import struct
import zlib
from enum import IntEnum

MAX_MODEL_BYTES = 0xFFFF
BLOCK = 16
MAX_BITMAP_BLOCKS = 256
HEADER = struct.Struct("<BI")


class MsgType(IntEnum):
    BEGIN = 0x01
    CHUNK = 0x02
    COMMIT = 0x03
    QUERY_ACTIVE = 0x04
    READ_ENCODERS = 0x05
    QUERY_TOOL = 0x06
    BEGIN_OK = 0x81
    ACK = 0x82
    MISSING = 0x83
    ACTIVE = 0x84
    ENCODERS = 0x85
    TOOL = 0x86
    NACK = 0x8F


class Nack(IntEnum):
    """NACK reason codes."""

    HASH_MISMATCH = 1
    DECODE_ERROR = 2
    MODULE_COUNT = 3
    LAYOUT = 4
    NON_FINITE = 5
    NOT_SE3 = 6
    BAD_TWIST = 7
    TOO_LARGE = 8
    TRANSFER_ID_REUSED = 9
    UNKNOWN_TRANSFER = 10


#: Reasons after which the gateway starts the transfer again; all others are final.
RETRYABLE = frozenset({Nack.HASH_MISMATCH, Nack.UNKNOWN_TRANSFER})


class ProtocolError(ValueError):
    """A message that fails its CRC or does not parse."""


def pack(mtype: MsgType, ident: int, body: bytes = b"") -> bytes:
    head = HEADER.pack(int(mtype), ident & 0xFFFFFFFF) + body
    return head + struct.pack("<I", zlib.crc32(head))


def unpack(data: bytes | bytearray) -> tuple[MsgType, int, bytes]:
    data = bytes(data)
    if len(data) < HEADER.size + 4:
        raise ProtocolError(f"message of {len(data)} bytes is shorter than header + CRC")
    if zlib.crc32(data[:-4]) != struct.unpack("<I", data[-4:])[0]:
        raise ProtocolError("CRC-32 mismatch")
    t, ident = HEADER.unpack(data[: HEADER.size])
    try:
        mtype = MsgType(t)
    except ValueError as exc:
        raise ProtocolError(f"unknown message type 0x{t:02X}") from exc
    return mtype, ident, data[HEADER.size : -4]


def text(s: str, limit: int = 255) -> bytes:
    raw = s.encode("utf-8")[:limit]
    return bytes([len(raw)]) + raw


def read_text(body: bytes, pos: int) -> tuple[str, int]:
    if pos >= len(body):
        raise ProtocolError("text length missing")
    n = body[pos]
    raw = body[pos + 1 : pos + 1 + n]
    if len(raw) != n:
        raise ProtocolError("text truncated")
    return raw.decode("utf-8", errors="replace"), pos + 1 + n


# ------------------------------------------------------------------ bodies
BEGIN = struct.Struct("<IH32s")
BEGIN_OK = struct.Struct("<IH")
TRANSFER = struct.Struct("<I")
ACK = struct.Struct("<I32s")
ACTIVE = struct.Struct("<BI32s")
NACK = struct.Struct("<IB")
CHUNK = struct.Struct("<H")
RANGE = struct.Struct("<HH")


def pack_missing(transfer_id: int, blocks: list[int]) -> bytes:
    """MISSING body for the sorted missing block indices (the first 256 of them in span)."""
    if not blocks:
        raise ValueError("blocks: nothing is missing")
    first = blocks[0]
    count = min(blocks[-1] - first + 1, MAX_BITMAP_BLOCKS)
    bitmap = bytearray((count + 7) // 8)
    for b in blocks:
        k = b - first
        if k >= count:
            break
        bitmap[k // 8] |= 1 << (k % 8)
    return TRANSFER.pack(transfer_id) + RANGE.pack(first, count) + bytes(bitmap)


def unpack_missing(body: bytes) -> tuple[int, list[int]]:
    """(transfer id, missing block indices) of a MISSING body."""
    if len(body) < 8:
        raise ProtocolError("MISSING body truncated")
    (tid,) = TRANSFER.unpack(body[:4])
    first, count = RANGE.unpack(body[4:8])
    if count == 0 or count > MAX_BITMAP_BLOCKS or len(body) != 8 + (count + 7) // 8:
        raise ProtocolError("MISSING bitmap length does not match its block count")
    bm = body[8:]
    return tid, [first + k for k in range(count) if bm[k // 8] >> (k % 8) & 1]


def blocks_to_ranges(blocks: list[int], total: int) -> list[tuple[int, int]]:
    """Merge block indices into byte ranges (offset, length), clipped to ``total`` bytes."""
    out: list[tuple[int, int]] = []
    for b in sorted(set(blocks)):
        off = b * BLOCK
        if off >= total:
            break
        n = min(BLOCK, total - off)
        if out and out[-1][0] + out[-1][1] == off:
            out[-1] = (out[-1][0], out[-1][1] + n)
        else:
            out.append((off, n))
    return out
