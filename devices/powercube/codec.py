"""Compact, versioned binary encoding of a calibrated robot model (``PCRM`` format 1).

The controller receives this over ISO-TP. Layout (little-endian; f64 = IEEE
754 binary64, so a round trip is bit-exact)::

    offset  size      field
    0       4         magic b"PCRM"
    4       1         format version (1)
    5       1         flags: bit0 leg_end_distances present
    6       1         N, number of legs (1..32)
    7       1         V, length of the version id
    8       V         version id, UTF-8 (the model version the service deploys)
    .       1 + M     M, robot name length, then the name (UTF-8)
    .       N         n_i, dyads per leg (1..32 each)
    per dyad, leg by leg, base to platform:
    .       1         flags: bit0 actuated, bit1 limits present
    .       96        T0 = T_{i(j-1),ij}(0): rows 0..2 of the 4x4, 12 f64 row-major (eq. 4.2)
    .       48        twist (v, w), 6 f64 (eq. 4.3)
    .       16        limits (lo, hi), 2 f64, only with flag bit1
    .       24 N      leg ends p'_i (frame of the last dyad), 3 f64 each, mm
    .       24 N      platform points p''_i (frame A), 3 f64 each, mm
    .       8 N       leg_end_distances, only with flags bit0
    .       96        T_world_base  T_{B0,B}, rows 0..2
    .       96        T_platform_tool T_{A,E}, rows 0..2
    end-32  32        SHA-256 of all bytes before it: the model hash

The fourth row of every transform is implicit (exactly [0, 0, 0, 1]); a
matrix whose fourth row differs cannot be encoded. The thesis robot takes
1 702 bytes (version "v1"). :func:`decode` checks magic, format version, every length and the
hash, and names the field at which a truncated or corrupted blob fails.
The encoding does not judge the kinematics (SE(3), unit twists): that is the
controller's validation, so that a wrong model can be pushed and refused.
"""

from __future__ import annotations

import hashlib
import struct
from dataclasses import dataclass

import numpy as np

from kinematics.robot import Dyad, Leg, Robot

MAGIC = b"PCRM"
FORMAT_VERSION = 1
HASH_SIZE = 32
MAX_LEGS = 32
MAX_DYADS = 32
_LAST_ROW = np.array([0.0, 0.0, 0.0, 1.0])


class CodecError(ValueError):
    """A model that cannot be encoded, or a blob that does not decode: ``field: reason``."""

    def __init__(self, field: str, reason: str) -> None:
        self.field = field
        self.reason = reason
        super().__init__(f"{field}: {reason}")


@dataclass(frozen=True, eq=False)
class DecodedModel:
    robot: Robot
    version: str
    hash: bytes


def _rows(T: np.ndarray, where: str) -> bytes:
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4):
        raise CodecError(where, f"expected a 4x4 matrix, got shape {T.shape}")
    if not np.array_equal(T[3], _LAST_ROW):
        raise CodecError(where, "fourth row is not exactly [0, 0, 0, 1]")
    return np.ascontiguousarray(T[:3], dtype="<f8").tobytes()


def _text(s: str, where: str) -> bytes:
    raw = s.encode("utf-8")
    if len(raw) > 255:
        raise CodecError(where, f"{len(raw)} bytes of UTF-8, at most 255")
    return bytes([len(raw)]) + raw


def encode(robot: Robot, version: str) -> bytes:
    """Encode ``robot`` as model version ``version``; the last 32 bytes are its hash."""
    n = robot.n_legs
    if not (1 <= n <= MAX_LEGS):
        raise CodecError("legs", f"{n} legs, the format holds 1..{MAX_LEGS}")
    out = bytearray(MAGIC)
    has_d = robot.leg_end_distances is not None
    out += bytes([FORMAT_VERSION, 1 if has_d else 0, n])
    out += _text(version, "version")
    out += _text(robot.name, "name")
    for i, leg in enumerate(robot.legs):
        if not (1 <= len(leg.dyads) <= MAX_DYADS):
            raise CodecError(f"legs[{i}].dyads", f"{len(leg.dyads)} dyads, 1..{MAX_DYADS}")
    out += bytes(len(leg.dyads) for leg in robot.legs)
    for i, leg in enumerate(robot.legs):
        for j, d in enumerate(leg.dyads):
            where = f"legs[{i}].dyads[{j}]"
            out.append((1 if d.actuated else 0) | (2 if d.limits is not None else 0))
            out += _rows(d.T0, f"{where}.T0")
            tw = np.asarray(d.twist, dtype=float)
            if tw.shape != (6,):
                raise CodecError(f"{where}.twist", f"expected 6 values, got shape {tw.shape}")
            out += tw.astype("<f8").tobytes()
            if d.limits is not None:
                out += struct.pack("<2d", float(d.limits[0]), float(d.limits[1]))
    ends = np.array([leg.leg_end for leg in robot.legs], dtype=float)
    pts = np.asarray(robot.platform_points, dtype=float)
    if ends.shape != (n, 3):
        raise CodecError("legs[].leg_end", f"expected {n} x 3 values, got shape {ends.shape}")
    if pts.shape != (n, 3):
        raise CodecError("platform_points", f"expected shape ({n}, 3), got {pts.shape}")
    out += ends.astype("<f8").tobytes() + pts.astype("<f8").tobytes()
    if has_d:
        dist = np.asarray(robot.leg_end_distances, dtype=float)
        if dist.shape != (n,):
            raise CodecError("leg_end_distances", f"expected {n} values, got shape {dist.shape}")
        out += dist.astype("<f8").tobytes()
    out += _rows(robot.T_world_base, "T_world_base")
    out += _rows(robot.T_platform_tool, "T_platform_tool")
    out += hashlib.sha256(out).digest()
    return bytes(out)


def model_hash(blob: bytes) -> bytes:
    """The model hash stored in an encoded blob (its last 32 bytes)."""
    if len(blob) < HASH_SIZE:
        raise CodecError("hash", f"blob of {len(blob)} bytes has no hash")
    return bytes(blob[-HASH_SIZE:])


class _Reader:
    def __init__(self, data: bytes) -> None:
        self.data = data
        self.pos = 0

    def take(self, n: int, where: str) -> bytes:
        if self.pos + n > len(self.data):
            raise CodecError(
                where,
                f"truncated: needs {n} bytes at offset {self.pos}, blob body has {len(self.data)}",
            )
        out = self.data[self.pos : self.pos + n]
        self.pos += n
        return out

    def u8(self, where: str) -> int:
        return self.take(1, where)[0]

    def f64(self, count: int, where: str) -> np.ndarray:
        return np.frombuffer(self.take(8 * count, where), dtype="<f8").astype(float)

    def transform(self, where: str) -> np.ndarray:
        T = np.empty((4, 4))
        T[:3] = self.f64(12, where).reshape(3, 4)
        T[3] = _LAST_ROW
        return T

    def text(self, where: str) -> str:
        n = self.u8(f"{where} length")
        raw = self.take(n, where)
        try:
            return raw.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise CodecError(where, f"not valid UTF-8 ({exc.reason})") from exc


def decode(blob: bytes) -> DecodedModel:
    """Decode and verify a ``PCRM`` blob; raise :class:`CodecError` naming the bad field."""
    blob = bytes(blob)
    if len(blob) < len(MAGIC) + HASH_SIZE:
        raise CodecError("blob", f"truncated: {len(blob)} bytes is shorter than header + hash")
    if blob[:4] != MAGIC:
        raise CodecError("magic", f"expected {MAGIC!r}, got {blob[:4]!r}")
    body, digest = blob[:-HASH_SIZE], blob[-HASH_SIZE:]
    if hashlib.sha256(body).digest() != digest:
        raise CodecError("hash", "SHA-256 of the body does not match (truncated or corrupted)")
    r = _Reader(body)
    r.take(4, "magic")
    fmt = r.u8("format version")
    if fmt != FORMAT_VERSION:
        raise CodecError("format version", f"{fmt} is not supported (this decoder reads 1)")
    flags = r.u8("flags")
    if flags & ~1:
        raise CodecError("flags", f"unknown flag bits 0x{flags:02X}")
    n = r.u8("legs")
    if not (1 <= n <= MAX_LEGS):
        raise CodecError("legs", f"{n} legs, the format holds 1..{MAX_LEGS}")
    version = r.text("version")
    name = r.text("name")
    sizes = list(r.take(n, "leg sizes"))
    for i, s in enumerate(sizes):
        if not (1 <= s <= MAX_DYADS):
            raise CodecError(f"legs[{i}].dyads", f"{s} dyads, 1..{MAX_DYADS}")
    legs_dyads: list[list[Dyad]] = []
    for i, s in enumerate(sizes):
        dyads = []
        for j in range(s):
            where = f"legs[{i}].dyads[{j}]"
            f = r.u8(f"{where}.flags")
            if f & ~3:
                raise CodecError(f"{where}.flags", f"unknown flag bits 0x{f:02X}")
            T0 = r.transform(f"{where}.T0")
            tw = r.f64(6, f"{where}.twist")
            lim = None
            if f & 2:
                lo, hi = r.f64(2, f"{where}.limits")
                lim = (float(lo), float(hi))
            dyads.append(Dyad(T0=T0, twist=tw, actuated=bool(f & 1), limits=lim))
        legs_dyads.append(dyads)
    ends = r.f64(3 * n, "legs[].leg_end").reshape(n, 3)
    pts = r.f64(3 * n, "platform_points").reshape(n, 3)
    dist = r.f64(n, "leg_end_distances") if flags & 1 else None
    T_wb = r.transform("T_world_base")
    T_pt = r.transform("T_platform_tool")
    if r.pos != len(body):
        raise CodecError("blob", f"{len(body) - r.pos} unexpected bytes after T_platform_tool")
    legs = tuple(
        Leg(dyads=tuple(ds), leg_end=ends[i].copy(), name=f"leg{i + 1}")
        for i, ds in enumerate(legs_dyads)
    )
    robot = Robot(
        legs=legs,
        platform_points=pts,
        T_world_base=T_wb,
        T_platform_tool=T_pt,
        leg_end_distances=dist,
        name=name,
    )
    return DecodedModel(robot=robot, version=version, hash=digest)
