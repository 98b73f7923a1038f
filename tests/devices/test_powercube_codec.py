"""The PCRM model encoding and the application-protocol framing."""

from __future__ import annotations

import hashlib
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from devices.powercube import app_protocol as ap
from devices.powercube import codec
from devices.powercube.sim import thesis_true_robot
from kinematics.examples import thesis_robot
from kinematics.robot import Dyad, Robot


def _assert_same(a: Robot, b: Robot) -> None:
    """Bit-exact equality of everything the format carries."""
    assert a.leg_sizes == b.leg_sizes and a.name == b.name
    for la, lb in zip(a.legs, b.legs, strict=True):
        assert la.leg_end.tobytes() == lb.leg_end.tobytes()
        for da, db in zip(la.dyads, lb.dyads, strict=True):
            assert da.T0.tobytes() == db.T0.tobytes()
            assert da.twist.tobytes() == db.twist.tobytes()
            assert da.actuated == db.actuated and da.limits == db.limits
    for f in ("platform_points", "T_world_base", "T_platform_tool"):
        assert np.asarray(getattr(a, f)).tobytes() == np.asarray(getattr(b, f)).tobytes()
    if a.leg_end_distances is None:
        assert b.leg_end_distances is None
    else:
        assert b.leg_end_distances is not None
        assert a.leg_end_distances.tobytes() == b.leg_end_distances.tobytes()


def test_round_trip_is_bit_exact_and_hash_is_sha256_of_body() -> None:
    r = thesis_true_robot()
    blob = codec.encode(r, "cal-2026-12-14")
    d = codec.decode(blob)
    _assert_same(r, d.robot)
    assert d.version == "cal-2026-12-14"
    assert d.hash == hashlib.sha256(blob[:-32]).digest() == codec.model_hash(blob)
    assert codec.encode(d.robot, d.version) == blob  # canonical
    # documented layout: magic, format version, flags, legs, then the version id
    assert blob[:4] == b"PCRM" and blob[4] == 1 and blob[5] == 0 and blob[6] == 3
    assert blob[7] == len("cal-2026-12-14") and blob[8:22] == b"cal-2026-12-14"
    n_dyads = 9
    expected = 4 + 3 + 1 + 14 + 1 + len(r.name) + 3 + n_dyads * (1 + 96 + 48) + 2 * 72 + 192 + 32
    assert len(blob) == expected


def test_optional_fields_round_trip() -> None:
    r = thesis_robot()
    legs = list(r.legs)
    d0 = legs[0].dyads[0]
    legs[0] = legs[0].__class__(
        dyads=(Dyad(d0.T0, d0.twist, d0.actuated, (-1.5, 2.25)), *legs[0].dyads[1:]),
        leg_end=legs[0].leg_end,
    )
    r2 = r.replace(legs=tuple(legs), leg_end_distances=r.platform_distances + 0.125, name="ü-bot")
    blob = codec.encode(r2, "v")
    assert blob[5] == 1
    _assert_same(r2, codec.decode(blob).robot)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**32 - 1), st.text(max_size=40))
def test_round_trip_random_models(seed: int, version: str) -> None:
    rng = np.random.default_rng(seed)
    r = thesis_robot()
    r = r.replace(
        platform_points=r.platform_points + rng.normal(0, 10, r.platform_points.shape),
        T_platform_tool=r.T_platform_tool.copy(),
    )
    r.T_platform_tool[:3, 3] = rng.normal(0, 100, 3)
    d = codec.decode(codec.encode(r, version))
    _assert_same(r, d.robot)
    assert d.version == version


def test_every_truncation_is_detected() -> None:
    blob = codec.encode(thesis_robot(), "v1")
    for n in range(len(blob)):
        with pytest.raises(codec.CodecError):
            codec.decode(blob[:n])


def test_corruption_is_detected_and_named() -> None:
    blob = codec.encode(thesis_robot(), "v1")
    rng = np.random.default_rng(0)
    for pos in rng.choice(len(blob), 200, replace=False):
        bad = bytearray(blob)
        bad[pos] ^= 1 << int(rng.integers(8))
        with pytest.raises(codec.CodecError) as e:
            codec.decode(bytes(bad))
        assert e.value.field in ("hash", "magic")
    # a consistent blob (hash recomputed) with bad structure names the field
    body = bytearray(blob[:-32])
    body[4] = 2
    with pytest.raises(codec.CodecError, match="format version: 2 is not supported"):
        codec.decode(bytes(body) + hashlib.sha256(body).digest())
    body = bytearray(blob[:-32]) + b"\0"
    with pytest.raises(codec.CodecError, match="unexpected bytes"):
        codec.decode(bytes(body) + hashlib.sha256(body).digest())
    body = bytearray(blob[:-40])
    with pytest.raises(codec.CodecError, match=r"T_platform_tool: truncated"):
        codec.decode(bytes(body) + hashlib.sha256(body).digest())


def test_unencodable_models_name_the_field() -> None:
    r = thesis_robot()
    T = r.T_world_base.copy()
    T[3, 3] = 2.0
    with pytest.raises(codec.CodecError, match="T_world_base: fourth row"):
        codec.encode(r.replace(T_world_base=T), "v")
    with pytest.raises(codec.CodecError, match="version: 300 bytes"):
        codec.encode(r, "x" * 300)
    with pytest.raises(codec.CodecError, match="platform_points"):
        codec.encode(r.replace(platform_points=r.platform_points[:2]), "v")


def test_app_message_crc_and_missing_bitmap() -> None:
    msg = ap.pack(ap.MsgType.COMMIT, 7, ap.TRANSFER.pack(99))
    assert ap.unpack(msg) == (ap.MsgType.COMMIT, 7, struct.pack("<I", 99))
    for bit in range(8 * len(msg)):
        bad = bytearray(msg)
        bad[bit // 8] ^= 1 << (bit % 8)
        with pytest.raises(ap.ProtocolError):
            ap.unpack(bytes(bad))
    with pytest.raises(ap.ProtocolError, match="shorter"):
        ap.unpack(b"\x01\x00")
    blocks = [0, 1, 2, 7, 40, 41]
    tid, got = ap.unpack_missing(ap.pack_missing(5, blocks))
    assert (tid, got) == (5, blocks)
    assert ap.blocks_to_ranges(blocks, 660) == [(0, 48), (112, 16), (640, 20)]
    many = list(range(0, 600, 2))
    assert ap.unpack_missing(ap.pack_missing(1, many))[1] == [b for b in many if b < 256]
