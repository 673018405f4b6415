"""Fuzzing harness shared by tests/test_fuzz_decoders.py (the fast slice) and
benchmarks/fuzz_decoders.py (the long run): seed messages, a byte-level mutator, reference
decoders written from the wire specifications (not from the decoders under test), the
classification of rejections by reason, and MAVLink frame builders.

Everything is deterministic for a given ``random.Random``.
"""

from __future__ import annotations

import json
import math
import random
import re
import struct

from flightd.errors import DecodeError
from flightd.io import cdr, wire

# ---------------------------------------------------------------------------------------------
# seeds


def pose_seeds() -> list[bytes]:
    """Valid CDR PoseStamped payloads: both byte orders, every frame_id padding, odd names."""
    out = []
    names = ["", "w", "world", "map_1", "odom", "é", "摄像机", "x" * 7, "x" * 8, "x" * 256]
    for i, name in enumerate(names):
        pose = cdr.Pose(
            1.7e9 + i * 0.01, name, [0.5 * i, -1.0, 1.5], [0.7071067811865476, 0, 0, 0.7071067811865476]
        )
        out.append(cdr.encode_pose_stamped(pose))
        out.append(cdr.encode_pose_stamped(pose, big_endian=True))
    out.append(cdr.encode_raw(-5, 999_999_999, "world", (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0)) + bytes(7))
    return out


def state_seeds() -> list[bytes]:
    """Valid VehicleState payloads, with and without the optional fields."""
    full = wire.VehicleState(
        vehicle_id=3,
        stamp_s=1.7e9,
        mission_state="track",
        position_m=[1.0, 2.0, 1.5],
        velocity_m_s=[0.1, -0.2, 0.0],
        q=[1.0, 0.0, 0.0, 0.0],
        reference_m=[1.1, 2.1, 1.5],
        yaw_ref_rad=0.25,
        flight_mode="OFFBOARD",
        armed=True,
        in_air=True,
        healthy=True,
        last_error="",
        drops={"mocap/uav3/pose": 2, "flightd/9/state": 1},
        formation_slot=1,
        target_lost=False,
        peers_active=(1, 2),
        peers_avoided=(4,),
        step_m=[0.05, -0.02],
    )
    bare = wire.VehicleState(1, 0.0, "ready", [0, 0, 0], [0, 0, 0], [1, 0, 0, 0])
    seeds = [wire.encode_state(full), wire.encode_state(bare)]
    d = json.loads(seeds[1])
    for k in ("target_lost", "peers_active", "peers_avoided", "step_m"):
        d.pop(k)
    seeds.append(json.dumps(d).encode())  # an older sender without the optional fields
    return seeds


def command_seeds() -> list[bytes]:
    return [
        wire.encode_command(wire.Command(c, seq, 1.7e9 + seq, sender))
        for seq, (c, sender) in enumerate(
            [("start", "flightd-ctl"), ("land", "gcs"), ("hold", "ops@laptop"), ("abort", "é")]
        )
    ]


# ---------------------------------------------------------------------------------------------
# mutation

_INTERESTING_32 = [0, 1, 7, 8, 255, 256, 257, 258, 999_999_999, 1_000_000_000, 2**31 - 1, 2**31, 2**32 - 1]
_INTERESTING_64 = [math.nan, math.inf, -math.inf, -0.0, 1e308, 5e-324, 2.0, 0.0]
JSON_TOKENS = [
    b"NaN",
    b"Infinity",
    b"-Infinity",
    b"1e400",
    b"-1e400",
    b"-0",
    b"0.0",
    b"1.0",
    b"true",
    b"false",
    b"null",
    b"[]",
    b"{}",
    b"[[[[[[",
    b"]]]]",
    b'"\\ud800"',
    b'"\\udfff"',
    b'"\\u0000"',
    b'"\\n"',
    b'"\xff"',
    b'"\xed\xa0\x80"',
    b"9" * 30,
    b"1" * 5000,
    b"2e-400",
    b'"v":1,',
    b'"v":2,',
    b'"seq":-1,',
    b',"x":1',
    b'"command":"fly",',
    b",",
    b":",
    b'"',
    b"\\",
]


class Mutator:
    """Byte-level mutations of a seed: bit flips, byte and word overwrites with boundary
    values, float64 overwrites with NaN/inf, insertions, deletions, truncation, duplication,
    splices with another seed, and (for JSON) token insertion."""

    def __init__(self, rng: random.Random, seeds: list[bytes], tokens: list[bytes] | None = None):
        self.rng = rng
        self.seeds = seeds
        self.tokens = tokens or []

    def mutate(self, data: bytes | None = None) -> bytes:
        rng = self.rng
        b = bytearray(data if data is not None else rng.choice(self.seeds))
        for _ in range(rng.choice((1, 1, 1, 2, 2, 3, 4, 8))):
            op = rng.randrange(11 if self.tokens else 10)
            n = len(b)
            if op == 0 and n:
                i = rng.randrange(n)
                b[i] ^= 1 << rng.randrange(8)
            elif op == 1 and n:
                b[rng.randrange(n)] = rng.choice((0, 1, 0x7F, 0x80, 0xFF, rng.randrange(256)))
            elif op == 2 and n >= 4:
                i = rng.randrange(n - 3)
                b[i : i + 4] = struct.pack(rng.choice("<>") + "I", rng.choice(_INTERESTING_32))
            elif op == 3 and n >= 8:
                i = rng.randrange(0, n - 7)
                b[i : i + 8] = struct.pack(rng.choice("<>") + "d", rng.choice(_INTERESTING_64))
            elif op == 4:
                i = rng.randrange(n + 1)
                b[i:i] = rng.randbytes(rng.randint(1, 16))
            elif op == 5 and n:
                i = rng.randrange(n)
                del b[i : i + rng.randint(1, 16)]
            elif op == 6:
                b = b[: rng.randrange(n + 1)]
            elif op == 7 and n:
                i = rng.randrange(n)
                j = rng.randrange(i, min(n, i + 32) + 1)
                b[j:j] = b[i:j]
            elif op == 8:
                other = rng.choice(self.seeds)
                cut = rng.randrange(len(b) + 1)
                b = b[:cut] + other[rng.randrange(len(other) + 1) :]
            elif op == 9:
                b += rng.choice((bytes(rng.randint(1, 9)), rng.randbytes(rng.randint(1, 9))))
            elif op == 10:
                i = rng.randrange(n + 1)
                b[i:i] = rng.choice(self.tokens)
        return bytes(b)


# ---------------------------------------------------------------------------------------------
# reference decoders (written from the specifications in the module docstrings)


def ref_pose(payload: bytes):
    """The PoseStamped layout of flightd/io/cdr.py's docstring, decoded field by field:
    ``(stamp_s, frame_id, (x, y, z), (w, x, y, z))`` or None when the payload is not valid."""
    b = bytes(payload)
    if len(b) < 4 or b[0] != 0 or b[1] not in (0, 1):
        return None
    order = "little" if b[1] == 1 else "big"
    body = b[4:]

    def u32(off: int) -> int | None:
        return int.from_bytes(body[off : off + 4], order) if off + 4 <= len(body) else None

    sec, nsec, strlen = u32(0), u32(4), u32(8)
    if strlen is None or nsec >= 10**9 or not 1 <= strlen <= 257:
        return None
    if sec >= 2**31:
        sec -= 2**32
    if len(body) < 12 + strlen:
        return None
    raw = body[12 : 12 + strlen]
    if raw[-1] != 0 or 0 in raw[:-1]:
        return None
    try:
        name = raw[:-1].decode("utf-8")
    except UnicodeDecodeError:
        return None
    start = 12 + strlen
    start += -start % 8
    if len(body) < start + 56:
        return None
    tail = body[start + 56 :]
    if len(tail) > 7 or any(tail):
        return None
    vals = struct.unpack(("<" if order == "little" else ">") + "7d", body[start : start + 56])
    if not all(math.isfinite(v) for v in vals):
        return None
    px, py, pz, qx, qy, qz, qw = vals
    norm = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    if abs(norm - 1.0) > 1e-2:
        return None
    return sec + nsec * 1e-9, name, (px, py, pz), (qw / norm, qx / norm, qy / norm, qz / norm)


class _Bad(Exception):
    pass


def _ref_json(payload: bytes):
    if len(payload) > 64 * 1024:
        raise _Bad
    try:
        text = payload.decode("utf-8")
    except UnicodeDecodeError:
        raise _Bad from None

    def const(_):
        raise _Bad

    def pairs(kv):
        keys = [k for k, _ in kv]
        if len(set(keys)) != len(keys):
            raise _Bad
        return dict(kv)

    try:
        return json.loads(text, parse_constant=const, object_pairs_hook=pairs)
    except (ValueError, RecursionError):
        raise _Bad from None


def _is_int(v, lo=-(2**63), hi=2**63 - 1) -> bool:
    return type(v) is int and lo <= v <= hi


def _is_num(v) -> bool:
    if type(v) is int:
        return abs(v) < 2**1024 - 2**970  # what rounds to a finite float64
    return type(v) is float and math.isfinite(v)


def _is_text(v) -> bool:
    if type(v) is not str:
        return False
    try:
        v.encode("utf-8")
    except UnicodeEncodeError:
        return False
    return True


def _is_name(v) -> bool:
    return _is_text(v) and len(v) <= 64 and v.isprintable()


def _is_vec(v, n: int) -> bool:
    return type(v) is list and len(v) == n and all(_is_num(x) for x in v)


_STATE_SPEC = {
    "vehicle_id": lambda v: _is_int(v, 1, 255),
    "stamp_s": _is_num,
    "mission_state": _is_name,
    "position_m": lambda v: _is_vec(v, 3),
    "velocity_m_s": lambda v: _is_vec(v, 3),
    "q": lambda v: _is_vec(v, 4) and abs(math.sqrt(sum(float(x) ** 2 for x in v)) - 1.0) <= 1e-2,
    "reference_m": lambda v: v is None or _is_vec(v, 3),
    "yaw_ref_rad": lambda v: v is None or _is_num(v),
    "flight_mode": _is_name,
    "armed": lambda v: type(v) is bool,
    "in_air": lambda v: type(v) is bool,
    "healthy": lambda v: type(v) is bool,
    "last_error": _is_text,
    "drops": lambda v: type(v) is dict and all(_is_text(k) and _is_int(x, 0) for k, x in v.items()),
    "formation_slot": lambda v: v is None or _is_int(v, 0, 254),
}
_STATE_OPTIONAL_SPEC = {
    "target_lost": lambda v: type(v) is bool,
    "peers_active": lambda v: type(v) is list and all(_is_int(x, 1, 255) for x in v),
    "peers_avoided": lambda v: type(v) is list and all(_is_int(x, 1, 255) for x in v),
    "step_m": lambda v: v is None or _is_vec(v, 2),
}
_COMMAND_SPEC = {
    "command": lambda v: v in ("start", "land", "hold", "abort"),
    "seq": lambda v: _is_int(v, 0),
    "stamp_s": _is_num,
    "sender": _is_name,
}


def _ref_object(payload: bytes, spec: dict, optional: dict) -> dict | None:
    try:
        obj = _ref_json(bytes(payload))
    except _Bad:
        return None
    if type(obj) is not dict or type(obj.get("v")) is not int or obj["v"] != 1:
        return None
    keys = set(obj) - {"v"}
    if not set(spec) <= keys or not keys <= set(spec) | set(optional):
        return None
    for k in keys:
        if not (spec.get(k) or optional[k])(obj[k]):
            return None
    return obj


def ref_state(payload: bytes) -> dict | None:
    """The VehicleState schema of flightd/io/wire.py: the parsed object, or None if invalid."""
    return _ref_object(payload, _STATE_SPEC, _STATE_OPTIONAL_SPEC)


def ref_command(payload: bytes) -> dict | None:
    """The Command schema of flightd/io/wire.py: the parsed object, or None if invalid."""
    return _ref_object(payload, _COMMAND_SPEC, {})


def same_state(s: wire.VehicleState, o: dict) -> bool:
    """A decoded state carries exactly the reference object's values (q renormalised)."""
    n = math.sqrt(sum(float(x) ** 2 for x in o["q"]))
    return (
        s.vehicle_id == o["vehicle_id"]
        and s.stamp_s == float(o["stamp_s"])
        and s.mission_state == o["mission_state"]
        and s.position_m.tolist() == [float(x) for x in o["position_m"]]
        and s.velocity_m_s.tolist() == [float(x) for x in o["velocity_m_s"]]
        and all(abs(a - float(b) / n) < 1e-12 for a, b in zip(s.q.tolist(), o["q"], strict=True))
        and (s.reference_m is None) == (o["reference_m"] is None)
        and (s.reference_m is None or s.reference_m.tolist() == [float(x) for x in o["reference_m"]])
        and s.yaw_ref_rad == (None if o["yaw_ref_rad"] is None else float(o["yaw_ref_rad"]))
        and (s.flight_mode, s.armed, s.in_air, s.healthy, s.last_error)
        == (o["flight_mode"], o["armed"], o["in_air"], o["healthy"], o["last_error"])
        and dict(s.drops) == o["drops"]
        and s.formation_slot == o["formation_slot"]
        and s.target_lost == o.get("target_lost", False)
        and s.peers_active == tuple(sorted(o.get("peers_active", [])))
        and s.peers_avoided == tuple(sorted(o.get("peers_avoided", [])))
        and (s.step_m is None) == (o.get("step_m") is None)
        and (s.step_m is None or s.step_m.tolist() == [float(x) for x in o["step_m"]])
    )


# ---------------------------------------------------------------------------------------------
# rejection reasons

_REASONS = [
    ("too short", "too_short"),
    ("encapsulation", "encapsulation"),
    ("nanosec", "nanosec_range"),
    ("frame_id length", "frame_id_length"),
    ("NUL-terminated", "frame_id_unterminated"),
    ("embedded NUL", "frame_id_embedded_nul"),
    ("frame_id is not valid UTF-8", "frame_id_not_utf8"),
    ("trailing bytes", "trailing_bytes"),
    ("position is not finite", "non_finite"),
    ("orientation is not finite", "non_finite"),
    ("orientation norm", "quaternion_norm"),
    ("payload is not UTF-8", "not_utf8"),
    ("not valid JSON", "not_json"),
    ("duplicate field", "duplicate_field"),
    ("non-finite number", "non_finite"),
    ("must be a JSON object", "not_an_object"),
    ("schema version", "schema_version"),
    ("missing field", "missing_field"),
    ("unknown field", "unknown_field"),
    ("unknown command", "unknown_command"),
    ("more than 65536", "oversize"),
    ("not valid Unicode", "not_unicode"),
    ("non-printable", "control_characters"),
    ("characters, more than", "name_too_long"),
    ("out of range", "out_of_range"),
    ("is not finite", "non_finite"),
    ("norm", "quaternion_norm"),
    ("must be", "wrong_type"),
]


def reason(err: DecodeError) -> str:
    """A short, stable name for the rule a DecodeError's message reports (for counters)."""
    msg = str(err)
    for needle, name in _REASONS:
        if needle in msg:
            return name
    return "other: " + re.sub(r"\d+", "N", msg)[:60]


# ---------------------------------------------------------------------------------------------
# MAVLink


def mavlink_frame(msgid: int, payload: bytes, *, seq: int = 0, sysid: int = 250, compid: int = 1) -> bytes:
    """A MAVLink 2 frame of ``msgid`` around ``payload`` (trailing zeros trimmed as MAVLink 2
    does), with the correct CRC for a known message id (an arbitrary one for an unknown)."""
    from pymavlink.dialects.v20 import common as mav
    from pymavlink.generator.mavcrc import x25crc

    payload = payload.rstrip(b"\x00") or b"\x00"
    hdr = struct.pack(
        "<BBBBBBBHB", 0xFD, len(payload), 0, 0, seq & 0xFF, sysid, compid, msgid & 0xFFFF, msgid >> 16
    )
    cls = mav.mavlink_map.get(msgid)
    crc = x25crc(hdr[1:] + payload)
    crc.accumulate(struct.pack("B", cls.crc_extra if cls is not None else 0))
    return hdr + payload + struct.pack("<H", crc.crc)


def garbage_fields(rng: random.Random, msgid: int, target: tuple[int, int] | None = (1, 1)) -> bytes:
    """A payload for ``msgid`` whose fields are random bit patterns (floats often NaN/inf or
    extreme), with the target system/component set to ``target`` where the message has them."""
    from pymavlink.dialects.v20 import common as mav

    cls = mav.mavlink_map[msgid]
    fmt = cls.unpacker.format
    vals = list(struct.unpack(fmt, rng.randbytes(struct.calcsize(fmt))))
    tokens = re.findall(r"(\d*)([a-zA-Z?])", fmt.lstrip("<>=!@"))
    flat = 0
    for name, (count, code) in zip(cls.ordered_fieldnames, tokens, strict=True):
        n = 1 if code == "s" else int(count or 1)
        for i in range(flat, flat + n):
            if code == "f" and rng.random() < 0.5:
                vals[i] = rng.choice([math.nan, math.inf, -math.inf, 0.0, 1.0, -1.0, 0.5, 3.0e38, 1e-3])
            if target is not None and name == "target_system":
                vals[i] = target[0]
            if target is not None and name == "target_component":
                vals[i] = target[1]
        flat += n
    return struct.pack(fmt, *vals)


class MavlinkCampaign:
    """Hostile MAVLink for one simulated vehicle (system ``target``, component 1), as UDP datagrams.

    :meth:`exact` makes ``n`` datagrams per category whose effect on the simulator's counters is
    known exactly; :meth:`garbage` makes frames with a correct CRC and random fields for the
    messages the autopilot handles (and some it does not), whose effect is only bounded.
    ``expected`` holds, per (``"link"`` or ``"counters"``, counter), what :meth:`exact` added.
    """

    #: command ids no autopilot implements (vendor range) and a few unsupported standard ones
    UNKNOWN_COMMANDS = (31010, 31011, 42000, 65535, 0)

    def __init__(self, rng: random.Random, sysid: int = 250, target: int = 1):
        from pymavlink.dialects.v20 import common as mav

        self.mav = mav
        self.rng = rng
        self.target = target
        self.enc = mav.MAVLink(None, srcSystem=sysid, srcComponent=1)
        self.expected: dict[tuple[str, str], int] = {}
        self.sent_by_category: dict[str, int] = {}

    def _add(self, where: str, counter: str, k: int = 1) -> None:
        self.expected[(where, counter)] = self.expected.get((where, counter), 0) + k

    def _pack(self, msg) -> bytes:
        return msg.pack(self.enc)

    def exact(self, n: int) -> list[bytes]:
        mav, rng = self.mav, self.rng
        out: list[tuple[str, bytes]] = []
        q_level = [1.0, 0.0, 0.0, 0.0]
        for k in range(n):
            hb = self._pack(
                mav.MAVLink_heartbeat_message(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3)
            )
            out.append(("heartbeat (valid, unhandled)", hb))
            self._add("link", "messages_in")
            self._add("counters", "unhandled")

            good = self._pack(
                mav.MAVLink_command_long_message(
                    self.target, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0
                )
            )
            bad = bytearray(good)
            bad[-1 - k % 2] ^= 1 << rng.randrange(8)
            out.append(("bad CRC (an arm command)", bytes(bad)))
            self._add("link", "bad_crc")
            self._add("link", "bad_frames")

            out.append(("truncated", good[: rng.randrange(1, len(good))]))
            self._add("link", "truncated")
            self._add("link", "bad_frames")

            out.append(
                ("unknown message id", mavlink_frame(200_000 + k, rng.randbytes(rng.randint(1, 40)), seq=k))
            )
            self._add("link", "unknown_messages")

            nan_q = [math.nan, 0.0, 0.0, 0.0] if k % 2 else q_level
            thrust = 0.5 if k % 2 else rng.choice([math.nan, math.inf, -math.inf])
            out.append(
                (
                    "NaN SET_ATTITUDE_TARGET",
                    self._pack(
                        mav.MAVLink_set_attitude_target_message(0, self.target, 1, 7, nan_q, 0, 0, 0, thrust)
                    ),
                )
            )
            self._add("link", "messages_in")
            self._add("counters", "nan_setpoints")

            rate = rng.choice([100.0, -1e3, 3.0e38])
            out.append(
                (
                    "body rate beyond a gyro's range",
                    self._pack(
                        mav.MAVLink_set_attitude_target_message(
                            0, self.target, 1, 128, q_level, rate, 0, 0, 0.5
                        )
                    ),
                )
            )
            self._add("link", "messages_in")
            self._add("counters", "invalid_setpoints")

            cmd = self.UNKNOWN_COMMANDS[k % len(self.UNKNOWN_COMMANDS)]
            out.append(
                (
                    "unknown COMMAND_LONG",
                    self._pack(
                        mav.MAVLink_command_long_message(
                            self.target, 1, cmd, 0, *[rng.uniform(-1e6, 1e6) for _ in range(7)]
                        )
                    ),
                )
            )
            self._add("link", "messages_in")
            self._add("counters", "commands")
            self._add("counters", "commands_unsupported")

            name = rng.choice(
                [b"NOT_A_PARAM", b"\xff\xfe\xfd", b"COM_OF_LOSS_TT", b"x" * 16, b"MPC_" + rng.randbytes(8)]
            )
            out.append(
                (
                    "PARAM_SET of an unknown name",
                    self._pack(
                        mav.MAVLink_param_set_message(self.target, 1, name, 1.0, mav.MAV_PARAM_TYPE_REAL32)
                    ),
                )
            )
            self._add("link", "messages_in")
            self._add("counters", "bad_fields")

            out.append(
                (
                    "not for this vehicle",
                    self._pack(
                        mav.MAVLink_command_long_message(
                            99, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0
                        )
                    ),
                )
            )
            self._add("link", "messages_in")
            self._add("counters", "not_for_us")

            out.append(("oversize datagram", (good * 200)[: 4097 + rng.randrange(4000)]))
            self._add("link", "oversize")
            self._add("link", "bad_frames")

            out.append(("empty datagram", b""))
            self._add("link", "empty")
            self._add("link", "bad_frames")

            out.append(
                (
                    "random bytes without a start marker",
                    bytes(b for b in rng.randbytes(rng.randint(1, 200)) if b not in (0xFD, 0xFE)) or b"x",
                )
            )
            self._add("link", "bad_prefix")
            self._add("link", "bad_frames")
        for cat, _ in out:
            self.sent_by_category[cat] = self.sent_by_category.get(cat, 0) + 1
        rng.shuffle(out)
        return [d for _, d in out]

    def garbage(self, n: int) -> list[bytes]:
        """``n`` frames with a correct CRC and random fields (and ~1 in 8 of them also mutated)."""
        mav, rng = self.mav, self.rng
        from sim.autopilot.base import HANDLERS

        ids = {cls.msgname: mid for mid, cls in mav.mavlink_map.items()}
        handled = [ids[name] for name in HANDLERS]
        every = sorted(ids.values())
        mut = Mutator(rng, [self._pack(mav.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3))])
        out = []
        for k in range(n):
            if rng.random() < 0.3:
                out.append(self._command_garbage())
                continue
            mid = rng.choice(handled) if rng.random() < 0.8 else rng.choice(every)
            t = self.target
            target = rng.choice([(t, 1), (0, 0), (t, 0), (t % 255 + 1, 1), (t, 190)])
            frame = mavlink_frame(mid, garbage_fields(rng, mid, target), seq=k)
            if rng.random() < 0.125:
                frame = mut.mutate(frame)
            out.append(frame)
        self.sent_by_category["garbage fields, valid CRC"] = (
            self.sent_by_category.get("garbage fields, valid CRC", 0) + n
        )
        return out

    #: the commands the simulated autopilots implement
    SUPPORTED_COMMANDS = (400, 176, 22, 21, 20, 185, 510, 511, 512, 520, 410)

    def _command_garbage(self) -> bytes:
        """A supported command (or a mode or parameter request) with hostile parameters. Never a
        valid arm (param1 exactly 0 or 1), so that a vehicle under this fuzz stays on the ground."""
        mav, rng = self.mav, self.rng
        edge = [math.nan, math.inf, -math.inf, -0.0, 0.5, 1.5, 2.0, -1.0, 1e30, -1e30, 3.0e38, 1e-40, 21196.0]

        def p():
            return rng.choice(edge) if rng.random() < 0.7 else rng.uniform(-1e4, 1e4)

        kind = rng.randrange(4)
        if kind <= 1:
            cmd = rng.choice(self.SUPPORTED_COMMANDS)
            params = [p() for _ in range(7)]
            if cmd == 400 and params[0] in (0.0, 1.0):
                params[0] = 0.5
            if kind == 0:
                return self._pack(
                    mav.MAVLink_command_long_message(self.target, 1, cmd, rng.randrange(256), *params)
                )
            x, y = rng.randrange(-(2**31), 2**31), rng.randrange(-(2**31), 2**31)
            return self._pack(
                mav.MAVLink_command_int_message(
                    1, 1, rng.randrange(256), cmd, 0, 0, *params[:4], x, y, params[6]
                )
            )
        if kind == 2:
            return self._pack(
                mav.MAVLink_set_mode_message(self.target, rng.randrange(256), rng.randrange(2**32))
            )
        from sim.autopilot.params import params_for

        names = [*params_for("px4"), *params_for("ardupilot")]
        return self._pack(
            mav.MAVLink_param_set_message(self.target, 1, rng.choice(names).encode(), p(), rng.randrange(12))
        )
