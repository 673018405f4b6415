"""Fuzzing the network decoders (the fast slice; benchmarks/fuzz_decoders.py is the long run).

For CDR PoseStamped, VehicleState and Command, whatever the bytes:
- the decoder returns or raises DecodeError, nothing else, and every DecodeError names a
  known rule (tests/fuzzing.py ``reason``), so the daemon's drop counters can count it;
- it accepts exactly what a reference decoder written from the wire specification accepts,
  with the same values;
- valid messages survive encode -> decode unchanged.
Inputs: structured (valid-shaped messages with mutated fields: wrong lengths, huge lengths,
non-UTF-8 and lone-surrogate strings, NaN/inf, out-of-range enums, truncations), byte-level
mutations of valid seeds, and arbitrary bytes. Every hypothesis test is derandomized.
"""

from __future__ import annotations

import json
import math
import random
import struct
import time

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from flightd.errors import DecodeError
from flightd.io import cdr, wire
from tests import fuzzing as fz

FUZZ = settings(derandomize=True, max_examples=200, deadline=None, suppress_health_check=list(HealthCheck))
FEW = settings(FUZZ, max_examples=60)


def _run(decode, payload):
    """``(value, None)`` or ``(None, reason)``; any other exception fails the test."""
    try:
        return decode(payload), None
    except DecodeError as e:
        why = fz.reason(e)
        assert not why.startswith("other"), f"unclassified rejection: {e}"
        return None, why


# ---------------------------------------------------------------------------------------------
# CDR PoseStamped


def check_pose(payload: bytes) -> None:
    got, why = _run(cdr.decode_pose_values, payload)
    ref = fz.ref_pose(payload)
    if ref is None:
        assert got is None, f"accepted an invalid payload {payload.hex()}: {got}"
        return
    assert why is None, f"rejected a valid payload ({why}): {payload.hex()}"
    stamp_s, frame_id, p, q = got
    assert (stamp_s, frame_id, p) == ref[:3]
    assert all(abs(a - b) < 1e-12 for a, b in zip(q, ref[3], strict=True))
    pose = cdr.decode_pose_stamped(bytearray(payload))
    assert pose.position_m.tolist() == list(p) and pose.frame_id == frame_id


unit_quat = st.tuples(*[st.floats(-1, 1)] * 4).filter(lambda v: sum(x * x for x in v) > 1e-3)
any_float = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([math.nan, math.inf, -math.inf, -0.0, 1e308, 5e-324]),
)


POSE_ASPECTS = ("enc", "options", "nsec", "name", "strlen", "nul", "pad", "pos", "q", "tail", "cut")


@st.composite
def pose_payloads(draw) -> bytes:
    """A valid PoseStamped with up to three of its aspects wrong (or merely unusual)."""
    bad = draw(st.sets(st.sampled_from(POSE_ASPECTS), max_size=3))

    def pick(aspect, good, hostile):
        return draw(hostile if aspect in bad else good)

    big = draw(st.booleans())
    enc = pick("enc", st.just(b"\x00\x00" if big else b"\x00\x01"), st.binary(min_size=2, max_size=2))
    options = pick("options", st.just(b"\x00\x00"), st.binary(min_size=2, max_size=2))
    sec = draw(st.integers(-(2**31), 2**31 - 1))
    nsec = pick("nsec", st.integers(0, 999_999_999), st.integers(999_999_999, 2**32 - 1))
    name = pick(
        "name",
        st.text(max_size=20).filter(lambda t: "\x00" not in t).map(lambda t: t.encode("utf-8")),
        st.one_of(
            st.binary(max_size=40), st.sampled_from([b"x" * 256, b"x" * 257, b"\xed\xa0\x80", b"\xff"])
        ),
    )
    strlen = pick(
        "strlen",
        st.just(len(name) + 1),
        st.one_of(
            st.sampled_from([0, len(name), len(name) + 2, 257, 258, 2**31 - 1, 2**31, 2**32 - 1]),
            st.integers(0, 2**32 - 1),
        ),
    )
    nul = pick("nul", st.just(b"\x00"), st.sampled_from([b"\x01", b"", b"\x00\x00"]))
    head = 12 + len(name) + len(nul)
    pad = pick(
        "pad",
        st.one_of(st.just(bytes(-head % 8)), st.binary(min_size=-head % 8, max_size=-head % 8)),
        st.binary(max_size=9),
    )
    pos = pick("pos", st.tuples(*[st.floats(-1e4, 1e4)] * 3), st.tuples(any_float, any_float, any_float))
    q = draw(unit_quat)
    n = math.sqrt(sum(x * x for x in q))
    q = tuple(x / n for x in q)
    if "q" in bad:
        q = draw(
            st.one_of(
                st.tuples(any_float, any_float, any_float, any_float),
                st.floats(0.0, 2.0).map(lambda k, q=q: tuple(k * x for x in q)),
            )
        )
    tail = pick(
        "tail", st.integers(0, 7).map(bytes), st.one_of(st.binary(min_size=1, max_size=12), st.just(bytes(8)))
    )
    o = ">" if big else "<"
    body = (
        struct.pack(o + "iII", sec, nsec, strlen)
        + name
        + nul
        + pad
        + struct.pack(o + "7d", *pos, *q[1:], q[0])
    )
    out = enc + options + body + tail
    if "cut" in bad:
        out = out[: draw(st.integers(0, len(out)))]
    return out


@FUZZ
@given(pose_payloads())
def test_pose_structured(payload):
    check_pose(payload)


def _pose_bytes(name: bytes, strlen: int, nsec: int = 5, tail: bytes = b"", big: bool = False) -> bytes:
    o = ">" if big else "<"
    head = 12 + len(name) + 1
    return (
        (b"\x00\x00\x00\x00" if big else b"\x00\x01\x00\x00")
        + struct.pack(o + "iII", 7, nsec, strlen)
        + name
        + b"\x00" * (1 + (-head % 8))
        + struct.pack(o + "7d", 1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 1.0)
        + tail
    )


def test_pose_boundaries_exhaustively():
    """Every frame_id length around the limit, with right and off-by-one length fields, every
    tail length around the tolerated padding, both byte orders, the nanosecond edge."""
    for big in (False, True):
        for n in range(260):
            for strlen in (n, n + 1, n + 2):
                for tail in (b"", bytes(7), bytes(8), b"\x01"):
                    check_pose(_pose_bytes(b"x" * n, strlen, tail=tail, big=big))
        for nsec in (0, 999_999_999, 1_000_000_000, 2**32 - 1):
            check_pose(_pose_bytes(b"world", 6, nsec=nsec, big=big))


@FUZZ
@given(st.binary(max_size=400))
def test_pose_arbitrary_bytes(payload):
    check_pose(payload)


def test_pose_byte_mutations():
    m = fz.Mutator(random.Random(1), fz.pose_seeds())
    for _ in range(5000):
        check_pose(m.mutate())


@FEW
@given(
    st.floats(-(2**31) + 1, 2**31 - 2),
    st.text(max_size=30).filter(lambda s: "\x00" not in s and len(s.encode()) <= 256),
    st.tuples(*[st.floats(-1e6, 1e6)] * 3),
    unit_quat,
    st.booleans(),
)
def test_pose_round_trip(stamp_s, frame_id, p, q, big):
    n = math.sqrt(sum(x * x for x in q))
    pose = cdr.Pose(stamp_s, frame_id, p, [x / n for x in q])
    back = cdr.decode_pose_stamped(cdr.encode_pose_stamped(pose, big_endian=big))
    assert back.frame_id == frame_id and back.position_m.tolist() == list(map(float, p))
    assert abs(back.stamp_s - stamp_s) <= 1e-9 * max(1.0, abs(stamp_s)) + 1e-9
    assert all(abs(a - b) < 1e-12 for a, b in zip(back.q, pose.q, strict=True))


@pytest.mark.parametrize("claim", [258, 2**31 - 1, 2**31, 2**32 - 1])
def test_pose_huge_length_claim_is_refused_without_work(claim):
    good = cdr.encode_raw(1, 0, "world", (0, 0, 0), (0, 0, 0, 1))
    bad = good[:12] + struct.pack("<I", claim) + good[16:]
    t0 = time.perf_counter()
    for _ in range(1000):
        with pytest.raises(DecodeError, match="frame_id length"):
            cdr.decode_pose_values(bad)
    assert time.perf_counter() - t0 < 5.0  # a hang guard, not a speed target


def test_pose_huge_payload_is_refused_by_its_length():
    good = cdr.encode_raw(1, 0, "world", (0, 0, 0), (0, 0, 0, 1))
    with pytest.raises(DecodeError, match="trailing bytes"):
        cdr.decode_pose_values(memoryview(good + bytes(16 * 1024 * 1024)))


# ---------------------------------------------------------------------------------------------
# VehicleState and Command


def check_state(payload: bytes) -> None:
    got, why = _run(wire.decode_state, payload)
    ref = fz.ref_state(payload)
    if ref is None:
        assert got is None, f"accepted an invalid state {payload[:300]!r}"
        return
    assert why is None, f"rejected a valid state ({why}): {payload[:300]!r}"
    assert fz.same_state(got, ref), (got, ref)
    again = wire.decode_state(wire.encode_state(got))
    assert fz.same_state(again, json.loads(wire.encode_state(got)))


def check_command(payload: bytes) -> None:
    got, why = _run(wire.decode_command, payload)
    ref = fz.ref_command(payload)
    if ref is None:
        assert got is None, f"accepted an invalid command {payload[:300]!r}"
        return
    assert why is None, f"rejected a valid command ({why}): {payload[:300]!r}"
    assert got == wire.Command(ref["command"], ref["seq"], float(ref["stamp_s"]), ref["sender"])
    assert wire.decode_command(wire.encode_command(got)) == got


surrogate = st.integers(0xD800, 0xDFFF).map(chr)
hostile_text = st.one_of(
    st.text(max_size=12),
    st.lists(st.one_of(st.characters(), surrogate), max_size=6).map("".join),
    st.sampled_from(["", "\x00", "a\nb", "\x7f", "\u202e", "x" * 64, "x" * 65, "start", "track"]),
)
json_scalar = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(),
    st.sampled_from([2**63 - 1, 2**63, -(2**63), 10**400, -(10**400), 2**1024, 0, 1, 255, 256, -1]),
    any_float,
    hostile_text,
)
#: the values that sit on a rule's edge, for any field
edge_values = st.sampled_from(
    [
        1.0,
        0,
        -1,
        1,
        255,
        256,
        254,
        2**63 - 1,
        2**63,
        -(2**63) - 1,
        10**400,
        True,
        False,
        None,
        "",
        "\ud800",
        "a\nb",
        "\x00",
        "x" * 65,
        "x" * 64,
        "start",
        "fly",
        "1",
        math.nan,
        math.inf,
        [],
        [1.0, 0.0],
        [1.0, 0.0, 0.0, 0.0, 0.0],
        [math.nan, 0.0, 0.0],
        [2.0, 0.0, 0.0, 0.0],
        [1.0, 0.0, 0.0, 0.0],
        [0.0, 0.0, 10**400],
        [1, 2, 3],
        [0],
        [1, 256],
        {},
        {"k": -1},
        {"k": 2**63},
        {"\ud800": 1},
        {"k": 1.0},
    ]
)
json_value = st.recursive(
    json_scalar,
    lambda inner: st.one_of(st.lists(inner, max_size=5), st.dictionaries(hostile_text, inner, max_size=4)),
    max_leaves=12,
)


def _valid_state_dict() -> dict:
    return json.loads(fz.state_seeds()[0])


def _valid_command_dict() -> dict:
    return json.loads(fz.command_seeds()[0])


@st.composite
def mutated_object(draw, base: dict, fields: list[str]) -> bytes:
    """``base`` with some fields replaced, removed or added, dumped with NaN allowed."""
    d = dict(base)
    for _ in range(draw(st.integers(0, 3))):
        op = draw(st.integers(0, 5))
        key = draw(st.sampled_from(fields))
        if op <= 2:
            d[key] = draw(st.one_of(edge_values, json_value))
        elif op == 3:
            d.pop(key, None)
        elif op == 4:
            d[draw(hostile_text)] = draw(json_scalar)
        else:
            v = d.get(key)
            if isinstance(v, list) and v:
                v = list(v)
                v[draw(st.integers(0, len(v) - 1))] = draw(json_scalar)
                d[key] = v
    text = json.dumps(d, allow_nan=True, ensure_ascii=draw(st.booleans()))
    data = text.encode("utf-8", "surrogatepass")
    if draw(st.integers(0, 9)) == 0:  # a duplicate key, which json.dumps cannot write
        data = data[:-1] + b',"' + draw(st.sampled_from(fields)).encode() + b'":1}'
    return data


STATE_FIELDS = [*_valid_state_dict()]
COMMAND_FIELDS = [*_valid_command_dict()]


@FUZZ
@given(mutated_object(_valid_state_dict(), STATE_FIELDS))
def test_state_structured(payload):
    check_state(payload)


@FUZZ
@given(mutated_object(_valid_command_dict(), COMMAND_FIELDS))
def test_command_structured(payload):
    check_command(payload)


@FUZZ
@given(st.one_of(st.binary(max_size=300), json_value.map(lambda v: json.dumps(v, allow_nan=True).encode())))
def test_state_and_command_arbitrary_bytes(payload):
    check_state(payload)
    check_command(payload)


def test_state_and_command_byte_mutations():
    rng = random.Random(2)
    ms = fz.Mutator(rng, fz.state_seeds(), fz.JSON_TOKENS)
    mc = fz.Mutator(rng, fz.command_seeds(), fz.JSON_TOKENS)
    for _ in range(3000):
        check_state(ms.mutate())
        check_command(mc.mutate())


names = st.text(st.characters(codec="utf-8").filter(str.isprintable), max_size=64)
finite = st.floats(-1e12, 1e12)
vec3 = st.tuples(finite, finite, finite)
vec2 = st.tuples(finite, finite)
ids = st.lists(st.integers(1, 255), max_size=5, unique=True).map(tuple)


@st.composite
def states(draw) -> wire.VehicleState:
    q = draw(unit_quat)
    n = math.sqrt(sum(x * x for x in q))
    return wire.VehicleState(
        vehicle_id=draw(st.integers(1, 255)),
        stamp_s=draw(finite),
        mission_state=draw(names),
        position_m=draw(vec3),
        velocity_m_s=draw(vec3),
        q=[x / n for x in q],
        reference_m=draw(st.none() | vec3),
        yaw_ref_rad=draw(st.none() | finite),
        flight_mode=draw(names),
        armed=draw(st.booleans()),
        in_air=draw(st.booleans()),
        healthy=draw(st.booleans()),
        last_error=draw(st.text(st.characters(codec="utf-8"), max_size=80)),
        drops=draw(
            st.dictionaries(st.text(st.characters(codec="utf-8"), max_size=20), st.integers(0, 2**63 - 1))
        ),
        formation_slot=draw(st.none() | st.integers(0, 254)),
        target_lost=draw(st.booleans()),
        peers_active=draw(ids),
        peers_avoided=draw(ids),
        step_m=draw(st.none() | vec2),
    )


@FEW
@given(states())
def test_state_round_trip(s):
    back = wire.decode_state(wire.encode_state(s))
    assert fz.same_state(back, json.loads(wire.encode_state(s)))
    assert back.vehicle_id == s.vehicle_id and back.position_m.tolist() == s.position_m.tolist()
    assert back.drops == s.drops and back.peers_active == s.peers_active
    assert all(abs(a - b) < 1e-12 for a, b in zip(back.q, s.q, strict=True))


@FEW
@given(st.sampled_from(sorted(wire.COMMANDS)), st.integers(0, 2**63 - 1), finite, names)
def test_command_round_trip(command, seq, stamp_s, sender):
    c = wire.Command(command, seq, stamp_s, sender)
    assert wire.decode_command(wire.encode_command(c)) == c


@pytest.mark.parametrize(
    ("payload", "needle"),
    [
        (
            b'{"v":1,"command":"start","seq":1,"stamp_s":1' + b"0" * 400 + b',"sender":"x"}',
            "beyond the float",
        ),
        (b'{"v":1,"command":"start","seq":1' + b"0" * 30 + b',"stamp_s":1,"sender":"x"}', "out of range"),
        (b'{"v":1,"command":"start","seq":1,"stamp_s":1,"sender":"\\ud800"}', "not valid Unicode"),
        (b'{"v":1,"command":"start","seq":1,"stamp_s":1,"sender":"a\\nb"}', "non-printable"),
        (b'{"v":1.0,"command":"start","seq":1,"stamp_s":1,"sender":"x"}', "schema version"),
        (b"[" * 100_000, "more than"),
        (b"[" * 30_000 + b"]" * 30_000, "not valid JSON"),
    ],
)
def test_command_hostile_cases(payload, needle):
    with pytest.raises(DecodeError, match=needle):
        wire.decode_command(payload)


def test_encoders_refuse_what_the_decoders_refuse():
    with pytest.raises(ValueError):
        wire.encode_command(wire.Command("start", 2**63, 0.0, "x"))
    with pytest.raises(ValueError):
        wire.encode_command(wire.Command("start", 1, 0.0, "a\nb"))
