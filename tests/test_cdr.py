"""CDR PoseStamped codec: hand-built byte vectors, round trips, and every rejection path."""

from __future__ import annotations

import math
import struct
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flightd.errors import DecodeError
from flightd.io.cdr import (
    MAX_FRAME_ID_BYTES,
    Pose,
    decode_pose_stamped,
    decode_pose_values,
    encode_pose_stamped,
    encode_raw,
    split_stamp,
)

# Built by hand from the XCDR1 rules (see flightd/io/cdr.py docstring), not from the encoder:
# stamp {sec=1, nanosec=500000000}, frame_id "world" (len 6 incl. NUL), 6 pad bytes so the
# float64s start at body offset 24, position (1, 2, -0.5), orientation x,y,z,w = (0, 0, 0, 1).
WORLD_VECTOR = bytes.fromhex(
    "00010000"  # encapsulation CDR_LE, options 0
    "01000000"  # sec = 1
    "0065cd1d"  # nanosec = 500_000_000 = 0x1DCD6500
    "06000000"  # frame_id length 6
    "776f726c6400"  # "world\0"
    "000000000000"  # pad body offset 18 -> 24
    "000000000000f03f"  # x = 1.0
    "0000000000000040"  # y = 2.0
    "000000000000e0bf"  # z = -0.5
    "0000000000000000"  # qx
    "0000000000000000"  # qy
    "0000000000000000"  # qz
    "000000000000f03f"  # qw = 1.0
)

# frame_id "map": len 4, body offset 16 is already 8-aligned -> no padding.
MAP_VECTOR = bytes.fromhex(
    "00010000"
    "ffffffff"
    "00000000"
    "04000000"
    "6d617000"
    "0000000000000000"
    "0000000000000000"
    "0000000000000000"
    "000000000000f03f"
    "0000000000000000"
    "0000000000000000"
    "0000000000000000"
)


def test_decode_hand_built_vector_world():
    pose = decode_pose_stamped(WORLD_VECTOR)
    assert pose.frame_id == "world"
    assert pose.stamp_s == pytest.approx(1.5)
    np.testing.assert_array_equal(pose.position_m, [1.0, 2.0, -0.5])
    np.testing.assert_array_equal(pose.q, [1.0, 0.0, 0.0, 0.0])  # [w,x,y,z]


def test_decode_hand_built_vector_no_padding_and_negative_sec():
    pose = decode_pose_stamped(MAP_VECTOR)
    assert pose.frame_id == "map"
    assert pose.stamp_s == -1.0
    # ROS x,y,z,w = (1,0,0,0) is a 180 deg roll: w=0, x=1 in flightd order
    np.testing.assert_array_equal(pose.q, [0.0, 1.0, 0.0, 0.0])


def test_encode_matches_hand_built_vectors():
    assert encode_pose_stamped(Pose(1.5, "world", [1.0, 2.0, -0.5], [1, 0, 0, 0])) == WORLD_VECTOR
    assert encode_pose_stamped(Pose(-1.0, "map", [0, 0, 0], [0, 1, 0, 0])) == MAP_VECTOR


def test_quaternion_order_conversion_is_explicit():
    # ROS x,y,z,w = (0.1, 0.2, 0.3, w): flightd must get [w, 0.1, 0.2, 0.3]
    w = math.sqrt(1 - 0.01 - 0.04 - 0.09)
    payload = encode_raw(0, 0, "world", (0, 0, 0), (0.1, 0.2, 0.3, w))
    np.testing.assert_allclose(decode_pose_stamped(payload).q, [w, 0.1, 0.2, 0.3], atol=1e-15)
    # and the raw float64 in the last slot is w
    assert struct.unpack_from("<d", payload, len(payload) - 8)[0] == w


@pytest.mark.parametrize("frame_id, pad", [("", 3), ("a", 2), ("map", 0), ("world", 6), ("abcdefg", 4)])
def test_padding_follows_alignment_rule(frame_id, pad):
    payload = encode_raw(0, 0, frame_id, (0, 0, 0), (0, 0, 0, 1))
    strlen = len(frame_id) + 1
    assert len(payload) == 4 + 12 + strlen + pad + 56
    assert (12 + strlen + pad) % 8 == 0
    assert decode_pose_stamped(payload).frame_id == frame_id


def test_big_endian_decodes_the_same():
    p = Pose(12.25, "world", [1, -2, 3], [math.cos(0.3), 0, 0, math.sin(0.3)])
    be = encode_pose_stamped(p, big_endian=True)
    assert be[:4] == b"\x00\x00\x00\x00"
    assert be != encode_pose_stamped(p)
    d = decode_pose_stamped(be)
    np.testing.assert_allclose(d.position_m, p.position_m)
    np.testing.assert_allclose(d.q, p.q)


def test_options_bytes_ignored():
    v = bytearray(WORLD_VECTOR)
    v[2:4] = b"\x00\x03"
    assert decode_pose_stamped(bytes(v)).frame_id == "world"


finite = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False)
unit_q = (
    st.tuples(*[st.floats(-1, 1, allow_nan=False)] * 4)
    .filter(lambda t: sum(x * x for x in t) > 1e-3)
    .map(lambda t: np.array(t) / math.sqrt(sum(x * x for x in t)))
)


@settings(max_examples=200, deadline=None)
@given(
    sec=st.integers(0, 2**31 - 1),
    nsec=st.integers(0, 999_999_999),
    fid=st.text(min_size=0, max_size=40).filter(lambda s: "\x00" not in s),
    pos=st.tuples(finite, finite, finite),
    q=unit_q,
)
def test_round_trip_property(sec, nsec, fid, pos, q):
    payload = encode_raw(sec, nsec, fid, pos, (q[1], q[2], q[3], q[0]))
    assert (len(payload) - 4) % 8 == 0
    d = decode_pose_stamped(payload)
    assert d.frame_id == fid
    assert d.stamp_s == sec + nsec * 1e-9
    np.testing.assert_array_equal(d.position_m, pos)
    np.testing.assert_allclose(d.q, q, atol=1e-12)
    if sec < 2**31 - 1:  # in the last second before 2038 the float stamp rounds up to 2**31
        again = encode_pose_stamped(d)
        assert decode_pose_stamped(again).frame_id == fid


@pytest.mark.parametrize(
    "stamp_s, expected",
    [(1.5, (1, 500_000_000)), (-0.25, (-1, 750_000_000)), (2.9999999999, (3, 0)), (0.0, (0, 0))],
)
def test_split_stamp(stamp_s, expected):
    assert split_stamp(stamp_s) == expected


def _err(payload) -> str:
    with pytest.raises(DecodeError) as ei:
        decode_pose_stamped(payload)
    return str(ei.value)


def test_rejects_too_short():
    assert "too short" in _err(b"")
    assert "too short" in _err(WORLD_VECTOR[:40])
    assert "too short" in _err(WORLD_VECTOR[:-1])


def test_rejects_bad_encapsulation():
    msg = _err(b"\x00\x07\x00\x00" + WORLD_VECTOR[4:])
    assert "encapsulation" in msg and "0007" in msg
    assert "encapsulation" in _err(b"\x00\x03\x00\x00" + WORLD_VECTOR[4:])  # PL_CDR_LE


def test_rejects_string_length_out_of_range():
    v = bytearray(WORLD_VECTOR)
    struct.pack_into("<I", v, 12, 0)
    assert "frame_id length 0" in _err(bytes(v))
    struct.pack_into("<I", v, 12, 0xFFFFFFFF)
    assert "out of range" in _err(bytes(v))
    struct.pack_into("<I", v, 12, 40)  # plausible, but the payload is too short for it
    assert "too short" in _err(bytes(v))


def test_rejects_missing_nul_and_embedded_nul():
    v = bytearray(WORLD_VECTOR)
    v[16 + 5] = ord("x")  # overwrite the NUL
    assert "NUL-terminated" in _err(bytes(v))
    v = bytearray(WORLD_VECTOR)
    v[16 + 2] = 0
    assert "embedded NUL" in _err(bytes(v))


def test_rejects_invalid_utf8():
    payload = encode_raw(0, 0, b"\xff\xfe", (0, 0, 0), (0, 0, 0, 1))
    assert "UTF-8" in _err(payload)


def test_rejects_nanosec_out_of_range():
    v = bytearray(WORLD_VECTOR)
    struct.pack_into("<I", v, 8, 1_000_000_000)
    assert "nanosec" in _err(bytes(v))


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_rejects_non_finite(bad):
    assert "position is not finite" in _err(encode_raw(0, 0, "w", (0, bad, 0), (0, 0, 0, 1)))
    assert "orientation is not finite" in _err(encode_raw(0, 0, "w", (0, 0, 0), (0, 0, bad, 1)))


def test_huge_finite_numbers_are_finite():
    # their sum overflows to infinity: the one-sum shortcut must fall back to the element checks
    p = decode_pose_values(encode_raw(0, 0, "w", (1.7e308, 1.7e308, -1.7e308), (0, 0, 0, 1)))[2]
    assert p == (1.7e308, 1.7e308, -1.7e308)
    assert "orientation is not finite" in _err(
        encode_raw(0, 0, "w", (1.7e308, 1.7e308, 0), (0, 0, math.nan, 1))
    )
    assert "position is not finite" in _err(encode_raw(0, 0, "w", (math.inf, 0, 0), (0, 0, math.nan, 1)))


def test_quaternion_norm_tolerance():
    ok = decode_pose_stamped(encode_raw(0, 0, "w", (0, 0, 0), (0, 0, 0, 1.009)))
    assert np.linalg.norm(ok.q) == pytest.approx(1.0, abs=1e-15)
    assert "norm" in _err(encode_raw(0, 0, "w", (0, 0, 0), (0, 0, 0, 1.02)))
    assert "norm" in _err(encode_raw(0, 0, "w", (0, 0, 0), (0, 0, 0, 0)))


def test_trailing_bytes():
    assert decode_pose_stamped(WORLD_VECTOR + b"\x00" * 7).frame_id == "world"  # tolerated padding
    assert "trailing" in _err(WORLD_VECTOR + b"\x00" * 8)
    assert "trailing" in _err(WORLD_VECTOR + b"\x01")
    # a PoseWithCovarianceStamped (36 more float64) must not be taken for a PoseStamped
    assert "trailing" in _err(WORLD_VECTOR + struct.pack("<36d", *([0.0] * 36)))


def test_encoder_rejects_bad_values():
    with pytest.raises(ValueError, match="non-finite"):
        encode_pose_stamped(Pose(0.0, "w", [0, math.nan, 0], [1, 0, 0, 0]))
    with pytest.raises(ValueError, match="NUL"):
        encode_pose_stamped(Pose(0.0, "a\x00b", [0, 0, 0], [1, 0, 0, 0]))
    with pytest.raises(ValueError, match="bytes"):
        encode_pose_stamped(Pose(0.0, "x" * (MAX_FRAME_ID_BYTES + 1), [0, 0, 0], [1, 0, 0, 0]))
    with pytest.raises(ValueError, match="stamp"):
        encode_pose_stamped(Pose(math.inf, "w", [0, 0, 0], [1, 0, 0, 0]))


@settings(max_examples=300, deadline=None)
@given(st.binary(min_size=0, max_size=200))
def test_random_bytes_never_crash(data):
    try:
        p = decode_pose_stamped(data)
    except DecodeError:
        return
    assert np.all(np.isfinite(p.position_m)) and abs(np.linalg.norm(p.q) - 1) < 1e-9


@settings(max_examples=200, deadline=None)
@given(st.integers(0, len(WORLD_VECTOR) - 1), st.integers(0, 255))
def test_single_byte_corruption_is_decoded_or_rejected(i, b):
    v = bytearray(WORLD_VECTOR)
    v[i] = b
    try:
        p = decode_pose_stamped(bytes(v))
    except DecodeError:
        return
    assert np.all(np.isfinite(p.position_m))


def test_pose_is_immutable():
    p = decode_pose_stamped(WORLD_VECTOR)
    with pytest.raises(ValueError):
        p.position_m[0] = 5.0
    with pytest.raises(AttributeError):
        p.frame_id = "x"  # type: ignore[misc]


def test_decode_is_fast_enough_for_120hz_per_body():
    n = 2000
    t0 = time.perf_counter()
    for _ in range(n):
        decode_pose_stamped(WORLD_VECTOR)
    per_call_s = (time.perf_counter() - t0) / n
    # generous for a loaded 2-core machine; 120 Hz x 10 bodies needs < 800 us per call
    assert per_call_s < 200e-6, per_call_s


# Reference payloads produced by an independent ROS 2 CDR implementation (rosbags 0.11.9,
# typestore ROS2_HUMBLE, serialize_cdr of geometry_msgs/msg/PoseStamped), pasted as hex.
ROSBAGS_VECTORS = [
    (
        (1765671000, 250_000_000, "", (0.1, 0.2, 0.3), (0.1, 0.2, 0.3, math.sqrt(0.86))),
        "0001000058003e6980b2e60e01000000000000009a9999999999b93f9a9999999999c93f333333333333d33f"
        "9a9999999999b93f9a9999999999c93f333333333333d33f86f3ebc1f2aced3f",
    ),
    (
        (7, 9, "xxxxxxx", (1.5, -2.5, 3.5), (0.0, 0.0, math.sin(0.3), math.cos(0.3))),
        "00010000070000000900000008000000787878787878780000000000000000000000f83f00000000000004c0"
        "0000000000000c400000000000000000000000000000000033baba95cde9d23fba092fd41d92ee3f",
    ),
]


@pytest.mark.parametrize("fields, hexdump", ROSBAGS_VECTORS)
def test_matches_independent_ros2_serializer(fields, hexdump):
    ref = bytes.fromhex(hexdump)
    assert encode_raw(*fields) == ref
    sec, nsec, fid, pos, (qx, qy, qz, qw) = fields
    d = decode_pose_stamped(ref)
    assert d.frame_id == fid and d.stamp_s == sec + nsec * 1e-9
    np.testing.assert_array_equal(d.position_m, pos)
    np.testing.assert_allclose(d.q, [qw, qx, qy, qz], atol=1e-15)
