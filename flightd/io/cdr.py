"""ROS 2 ``geometry_msgs/msg/PoseStamped`` in CDR (XCDR1), as a mocap driver bridged to Zenoh sends it.

Pure encode/decode on the caller's thread: the daemon's control thread decodes its own and the
target's samples, the simulator's loop thread encodes them.

This is the payload that ``zenoh-bridge-ros2dds`` and ``rmw_zenoh`` put on the wire for a ROS 2
topic: a 4-byte encapsulation header followed by the plain-CDR body. Byte layout of the body, with
offsets counted from the first byte *after* the encapsulation header (CDR aligns each primitive to
its own size relative to that origin)::

    off  size  field
    0    4     header.stamp.sec          int32
    4    4     header.stamp.nanosec      uint32 (0 .. 999_999_999)
    8    4     header.frame_id length L  uint32, counts the terminating NUL (L >= 1)
    12   L     header.frame_id bytes     UTF-8, last byte NUL
    ..   0-7   padding to a multiple of 8
    A    8*3   pose.position x, y, z     float64, metres, ENU (mocap world frame)
    A+24 8*4   pose.orientation x, y, z, w  float64 -- ROS order, scalar LAST

Encapsulation header: ``00 01 00 00`` is CDR little-endian (what every x86/ARM publisher sends);
``00 00 00 00`` (CDR big-endian) is decoded too. Bytes 2-3 are the XCDR "options" field and are
ignored. Anything else (XCDR2, parameter lists) is rejected.

Trailing bytes: the body of a PoseStamped always ends on an 8-byte boundary, so a correct
serializer appends nothing. Up to 7 zero bytes after the body are tolerated (some serializers
pad the payload to an alignment); anything more, or non-zero bytes, is rejected with
:class:`~flightd.errors.DecodeError`, because it means the publisher sends another message type
(for example a ``PoseWithCovarianceStamped``, whose first bytes look the same).

Inside flightd quaternions are ``[w, x, y, z]`` (see :mod:`flightd.geometry.quaternion`); this
module is the one place where the ROS order ``x, y, z, w`` is converted.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

import numpy as np

from flightd.errors import DecodeError
from flightd.numeric import all_finite

#: Encapsulation identifiers (first two bytes of the payload, big-endian on the wire).
CDR_BE = b"\x00\x00"
CDR_LE = b"\x00\x01"
ENCAPSULATION_LE = b"\x00\x01\x00\x00"

#: A quaternion whose norm differs from 1 by more than this is rejected (a mocap driver always
#: sends unit quaternions; a big error means garbage or a wrong layout).
QUAT_NORM_TOL = 1e-2

#: frame_id longer than this (bytes, excluding NUL) is rejected: real frame ids are short names,
#: and the limit keeps a corrupt length field from being believed.
MAX_FRAME_ID_BYTES = 256

_HEAD_LEN = 4  # encapsulation header
_MIN_BODY = 12 + 1 + 3 + 56  # stamp + len + "\0" + pad to 16 + 7 float64 = 72
_NSEC_PER_S = 1_000_000_000

_STAMP_LE = struct.Struct("<iII")
_STAMP_BE = struct.Struct(">iII")
_POSE_LE = struct.Struct("<7d")
_POSE_BE = struct.Struct(">7d")


@dataclass(frozen=True, eq=False)
class Pose:
    """One mocap sample of a rigid body.

    ``stamp_s``: header stamp in seconds (``sec + nanosec * 1e-9``; float64 keeps ~0.25 µs at
    present-day epoch times). ``frame_id``: the ROS frame name (e.g. ``"world"``).
    ``position_m``: shape (3,), metres, ENU world. ``q``: shape (4,), ``[w, x, y, z]``, unit,
    body (FLU) → world (ENU). Arrays are read-only copies.
    """

    stamp_s: float
    frame_id: str
    position_m: np.ndarray
    q: np.ndarray

    def __post_init__(self) -> None:
        p = np.array(self.position_m, dtype=float).reshape(3)
        q = np.array(self.q, dtype=float).reshape(4)
        p.setflags(write=False)
        q.setflags(write=False)
        object.__setattr__(self, "position_m", p)
        object.__setattr__(self, "q", q)
        object.__setattr__(self, "stamp_s", float(self.stamp_s))

    def __repr__(self) -> str:
        return (
            f"Pose(stamp_s={self.stamp_s!r}, frame_id={self.frame_id!r}, "
            f"position_m={self.position_m.tolist()!r}, q={self.q.tolist()!r})"
        )


def split_stamp(stamp_s: float) -> tuple[int, int]:
    """``stamp_s`` (seconds) → ROS ``(sec, nanosec)`` with ``0 <= nanosec < 1e9``; raises ValueError.

    Raises for stamps outside int32 seconds, including floats that round to ``2**31`` (2038).
    """
    if not math.isfinite(stamp_s):
        raise ValueError(f"stamp_s must be finite, got {stamp_s!r}")
    sec = math.floor(stamp_s)
    nanosec = round((stamp_s - sec) * _NSEC_PER_S)
    if nanosec >= _NSEC_PER_S:  # rounding up to the next second
        sec += 1
        nanosec -= _NSEC_PER_S
    if not -(2**31) <= sec < 2**31:
        raise ValueError(f"stamp_s {stamp_s!r} does not fit a ROS int32 seconds field")
    return int(sec), int(nanosec)


def encode_pose_stamped(pose: Pose, *, big_endian: bool = False) -> bytes:
    """Serialize ``pose`` as a CDR PoseStamped payload (encapsulation header included).

    Raises ValueError for a pose that must not go on the wire: non-finite numbers, a frame_id
    with a NUL byte or longer than :data:`MAX_FRAME_ID_BYTES`. The quaternion is written as given
    (not renormalised) so that tests can build slightly-off payloads through :func:`encode_raw`.
    """
    if not (np.all(np.isfinite(pose.position_m)) and np.all(np.isfinite(pose.q))):
        raise ValueError(f"pose has non-finite numbers: {pose!r}")
    sec, nanosec = split_stamp(pose.stamp_s)
    w, x, y, z = (float(v) for v in pose.q)
    return encode_raw(
        sec,
        nanosec,
        pose.frame_id,
        tuple(float(v) for v in pose.position_m),
        (x, y, z, w),
        big_endian=big_endian,
    )


def encode_raw(
    sec: int,
    nanosec: int,
    frame_id: str | bytes,
    position_xyz: tuple[float, float, float],
    orientation_xyzw: tuple[float, float, float, float],
    *,
    big_endian: bool = False,
) -> bytes:
    """Low-level encoder with the ROS field order (quaternion ``x, y, z, w``), no validation of values.

    ``frame_id`` bytes are written verbatim followed by a NUL. Used by tests and the mocap
    simulator to produce exact payloads, including deliberately odd ones.
    """
    fid = frame_id.encode("utf-8") if isinstance(frame_id, str) else bytes(frame_id)
    if b"\x00" in fid:
        raise ValueError("frame_id must not contain a NUL byte")
    if len(fid) > MAX_FRAME_ID_BYTES:
        raise ValueError(f"frame_id is {len(fid)} bytes, more than {MAX_FRAME_ID_BYTES}")
    stamp = _STAMP_BE if big_endian else _STAMP_LE
    pose_s = _POSE_BE if big_endian else _POSE_LE
    strlen = len(fid) + 1
    body_head = 12 + strlen
    pad = (-body_head) % 8
    return b"".join(
        (
            CDR_BE + b"\x00\x00" if big_endian else ENCAPSULATION_LE,
            stamp.pack(sec, nanosec, strlen),
            fid,
            b"\x00" * (1 + pad),
            pose_s.pack(*position_xyz, *orientation_xyzw),
        )
    )


def decode_pose_stamped(payload: bytes | bytearray | memoryview) -> Pose:
    """Parse a CDR PoseStamped payload into a :class:`Pose`; raise DecodeError naming the problem.

    Checks, in order: length, encapsulation id, nanosec range, frame_id length / NUL / UTF-8,
    total length and trailing bytes, finite numbers, quaternion norm within
    :data:`QUAT_NORM_TOL` of 1. The returned quaternion is renormalised and given as
    ``[w, x, y, z]``. Cheap: two ``struct.unpack_from`` and two small arrays.
    """
    stamp_s, frame_id, p, q = decode_pose_values(payload)
    return _fast_pose(stamp_s, frame_id, np.array(p), np.array(q))


def decode_pose_values(
    payload: bytes | bytearray | memoryview,
) -> tuple[float, str, tuple[float, float, float], tuple[float, float, float, float]]:
    """:func:`decode_pose_stamped` without the arrays: ``(stamp_s, frame_id, (x, y, z),
    (w, x, y, z))`` as plain floats, the same checks and errors. The control tick's form."""
    n = len(payload)
    if n < _HEAD_LEN + _MIN_BODY:
        raise DecodeError(f"PoseStamped: payload too short: {n} bytes, need at least {_HEAD_LEN + _MIN_BODY}")
    enc = bytes(payload[0:2])
    if enc == CDR_LE:
        stamp_s, pose_s = _STAMP_LE, _POSE_LE
    elif enc == CDR_BE:
        stamp_s, pose_s = _STAMP_BE, _POSE_BE
    else:
        raise DecodeError(
            f"PoseStamped: bad encapsulation id {enc.hex()} (expected 0001 CDR_LE or 0000 CDR_BE; "
            "XCDR2 and parameter-list encodings are not supported)"
        )
    sec, nanosec, strlen = stamp_s.unpack_from(payload, _HEAD_LEN)
    if nanosec >= _NSEC_PER_S:
        raise DecodeError(f"PoseStamped: header.stamp.nanosec {nanosec} out of range (must be < 1e9)")
    if strlen < 1 or strlen > MAX_FRAME_ID_BYTES + 1:
        raise DecodeError(
            f"PoseStamped: header.frame_id length {strlen} out of range (1 .. {MAX_FRAME_ID_BYTES + 1}, "
            "counting the NUL)"
        )
    str_start = _HEAD_LEN + 12
    str_end = str_start + strlen  # one past the NUL
    body_head = 12 + strlen
    pose_off = _HEAD_LEN + body_head + ((-body_head) % 8)
    end = pose_off + pose_s.size
    if n < end:
        raise DecodeError(f"PoseStamped: payload too short: {n} bytes, frame_id length {strlen} needs {end}")
    if payload[str_end - 1] != 0:
        raise DecodeError("PoseStamped: header.frame_id is not NUL-terminated")
    raw_fid = bytes(payload[str_start : str_end - 1])
    if b"\x00" in raw_fid:
        raise DecodeError("PoseStamped: header.frame_id contains an embedded NUL")
    try:
        frame_id = raw_fid.decode("utf-8")
    except UnicodeDecodeError as e:
        raise DecodeError(
            f"PoseStamped: header.frame_id is not valid UTF-8: {e.reason} at byte {e.start}"
        ) from None
    if n > end:
        # the length first: a huge payload is rejected without copying it
        if n - end > 7 or any(bytes(payload[end:])):
            raise DecodeError(
                f"PoseStamped: {n - end} trailing bytes after the message (wrong message type?)"
            )
    px, py, pz, qx, qy, qz, qw = pose_s.unpack_from(payload, pose_off)
    if not all_finite((px, py, pz, qx, qy, qz, qw)):  # which one, said below
        if not all(map(math.isfinite, (px, py, pz))):
            raise DecodeError(f"PoseStamped: pose.position is not finite: {(px, py, pz)!r}")
        if not all(map(math.isfinite, (qx, qy, qz, qw))):
            raise DecodeError(f"PoseStamped: pose.orientation is not finite: {(qx, qy, qz, qw)!r} (x,y,z,w)")
    norm = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    if abs(norm - 1.0) > QUAT_NORM_TOL:
        raise DecodeError(
            f"PoseStamped: pose.orientation norm {norm:.6g} is not 1 (tolerance {QUAT_NORM_TOL}); "
            f"x,y,z,w = {(qx, qy, qz, qw)!r}"
        )
    return sec + nanosec * 1e-9, frame_id, (px, py, pz), (qw / norm, qx / norm, qy / norm, qz / norm)


def _fast_pose(stamp_s: float, frame_id: str, position_m: np.ndarray, q: np.ndarray) -> Pose:
    # Skips __post_init__'s copies: the arrays are fresh float64 of the right shape already.
    position_m.setflags(write=False)
    q.setflags(write=False)
    pose = object.__new__(Pose)
    object.__setattr__(pose, "stamp_s", stamp_s)
    object.__setattr__(pose, "frame_id", frame_id)
    object.__setattr__(pose, "position_m", position_m)
    object.__setattr__(pose, "q", q)
    return pose
