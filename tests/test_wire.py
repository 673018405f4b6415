"""flightd JSON wire formats: round trips, exact field set, strict rejection, key helpers."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flightd.errors import DecodeError
from flightd.io import wire
from flightd.io.wire import (
    MAX_PAYLOAD_BYTES,
    Command,
    VehicleState,
    decode_command,
    decode_state,
    encode_command,
    encode_state,
)


def make_state(**kw) -> VehicleState:
    base = dict(
        vehicle_id=2,
        stamp_s=1765670400.125,
        mission_state="FOLLOW",
        position_m=[1.0, -2.0, 3.5],
        velocity_m_s=[0.1, 0.0, -0.2],
        q=[math.cos(0.2), 0.0, 0.0, math.sin(0.2)],
        reference_m=[1.5, -2.0, 3.0],
        yaw_ref_rad=0.4,
        flight_mode="OFFBOARD",
        armed=True,
        in_air=True,
        healthy=True,
        last_error="",
        drops={"mocap/uav2/pose": 3},
        formation_slot=1,
    )
    base.update(kw)
    return VehicleState(**base)


def state_dict(**kw) -> dict:
    d = json.loads(encode_state(make_state()))
    d.update(kw)
    return d


def test_state_round_trip():
    s = make_state()
    b = encode_state(s)
    assert b"\n" not in b and b", " not in b  # compact
    d = decode_state(b)
    assert d.vehicle_id == 2 and d.mission_state == "FOLLOW" and d.flight_mode == "OFFBOARD"
    np.testing.assert_array_equal(d.position_m, s.position_m)
    np.testing.assert_array_equal(d.velocity_m_s, s.velocity_m_s)
    np.testing.assert_allclose(d.q, s.q, atol=1e-15)
    np.testing.assert_array_equal(d.reference_m, s.reference_m)
    assert d.yaw_ref_rad == 0.4 and d.stamp_s == s.stamp_s
    assert (d.armed, d.in_air, d.healthy) == (True, True, True)
    assert d.drops == {"mocap/uav2/pose": 3} and d.formation_slot == 1


def test_state_nullable_fields():
    s = make_state(reference_m=None, yaw_ref_rad=None, formation_slot=None, drops={})
    d = decode_state(encode_state(s))
    assert d.reference_m is None and d.yaw_ref_rad is None and d.formation_slot is None and d.drops == {}


def test_state_wire_fields_are_exactly_the_schema():
    d = json.loads(encode_state(make_state()))
    assert d["v"] == 1
    assert set(d) == {
        "v",
        "vehicle_id",
        "stamp_s",
        "mission_state",
        "position_m",
        "velocity_m_s",
        "q",
        "reference_m",
        "yaw_ref_rad",
        "flight_mode",
        "armed",
        "in_air",
        "healthy",
        "last_error",
        "drops",
        "formation_slot",
        "target_lost",
        "peers_active",
        "peers_avoided",
        "step_m",
    }


def test_state_health_fields_round_trip_and_are_optional_on_the_wire():
    s = make_state(target_lost=True, peers_active=[3, 1], peers_avoided=(4,))
    assert s.peers_active == (1, 3)  # sorted, whatever the caller passed
    d = decode_state(encode_state(s))
    assert d.target_lost is True and d.peers_active == (1, 3) and d.peers_avoided == (4,)
    # a payload from a sender that predates these fields still decodes, with the defaults
    old = state_dict()
    for k in ("target_lost", "peers_active", "peers_avoided"):
        del old[k]
    d = decode_state(json.dumps(old).encode())
    assert d.target_lost is False and d.peers_active == () and d.peers_avoided == ()


def test_state_step_round_trips_and_is_optional_on_the_wire():
    s = make_state(step_m=[0.04, -0.0125])
    assert s.step_m.shape == (2,) and not s.step_m.flags.writeable
    b = encode_state(s)
    assert b'"step_m":[0.04,-0.0125]' in b
    assert decode_state(b).step_m.tolist() == [0.04, -0.0125]
    # no plan: null on the wire, None decoded
    assert json.loads(encode_state(make_state()))["step_m"] is None
    assert decode_state(encode_state(make_state())).step_m is None
    # a sender that predates the field still decodes
    old = state_dict()
    del old["step_m"]
    assert decode_state(json.dumps(old).encode()).step_m is None
    with pytest.raises(ValueError):
        make_state(step_m=[1.0, 2.0, 3.0])  # h* is horizontal: (2,)


@pytest.mark.parametrize("token", ["NaN", "Infinity", "-Infinity", "1e999"])
def test_state_rejects_non_finite_step(token):
    text = json.dumps(state_dict(step_m=[0.1, 0.2])).replace(
        '"step_m": [0.1, 0.2]', f'"step_m": [0.1, {token}]'
    )
    assert token in text
    why = _state_err(text.encode())
    assert "non-finite" in why or "'step_m[1]' is not finite" in why


def test_encode_state_rejects_non_finite_step():
    with pytest.raises(ValueError, match="non-finite"):
        encode_state(make_state(step_m=[math.inf, 0.0]))


def test_state_accepts_integer_for_float():
    d = decode_state(json.dumps(state_dict(position_m=[1, 2, 3], stamp_s=5)).encode())
    np.testing.assert_array_equal(d.position_m, [1.0, 2.0, 3.0])


def _state_err(d: dict | bytes) -> str:
    payload = d if isinstance(d, bytes) else json.dumps(d).encode()
    with pytest.raises(DecodeError) as ei:
        decode_state(payload)
    with pytest.raises(DecodeError) as ep:
        wire.decode_peer_state(payload)
    assert str(ep.value) == str(ei.value)  # the peer path checks every field the same way
    return str(ei.value)


def test_peer_state_fields_are_the_decoded_states():
    s = make_state()
    payload = encode_state(s)
    full, peer = decode_state(payload), wire.decode_peer_state(payload)
    assert peer.vehicle_id == full.vehicle_id and peer.stamp_s == full.stamp_s
    assert peer.mission_state == full.mission_state
    assert peer.in_air == full.in_air and peer.healthy == full.healthy
    assert peer.position_m == full.position_m.tolist() and peer.q == full.q.tolist()
    assert all(type(x) is float for x in (*peer.position_m, *peer.q))


@pytest.mark.parametrize(
    "field, value, needle",
    [
        ("vehicle_id", "2", "'vehicle_id' must be an integer"),
        ("vehicle_id", True, "'vehicle_id' must be an integer"),
        ("vehicle_id", 0, "'vehicle_id' = 0 out of range"),
        ("vehicle_id", 2.0, "'vehicle_id' must be an integer"),
        ("stamp_s", "now", "'stamp_s' must be a number"),
        ("stamp_s", None, "'stamp_s' must be a number, got null"),
        ("position_m", [1, 2], "'position_m' must be a list of 3"),
        ("position_m", [1, 2, "x"], "'position_m[2]' must be a number"),
        ("velocity_m_s", [1, True, 3], "'velocity_m_s[1]' must be a number"),
        ("q", [1, 0, 0], "'q' must be a list of 4"),
        ("q", [2, 0, 0, 0], "'q' norm"),
        ("reference_m", [0, 0], "'reference_m' must be a list of 3"),
        ("yaw_ref_rad", "0", "'yaw_ref_rad' must be a number"),
        ("armed", 1, "'armed' must be true/false"),
        ("in_air", "yes", "'in_air' must be true/false"),
        ("healthy", None, "'healthy' must be true/false"),
        ("mission_state", 3, "'mission_state' must be a string"),
        ("flight_mode", None, "'flight_mode' must be a string"),
        ("last_error", [], "'last_error' must be a string"),
        ("drops", [], "'drops' must be an object"),
        ("drops", {"k": -1}, "drops['k']"),
        ("drops", {"k": 1.5}, "drops['k']"),
        ("formation_slot", -1, "'formation_slot' = -1 out of range"),
        ("formation_slot", "1", "'formation_slot' must be an integer"),
        ("target_lost", "no", "'target_lost' must be true/false"),
        ("peers_active", 3, "'peers_active' must be a list of vehicle ids"),
        ("peers_active", [1, "2"], "'peers_active[1]' must be an integer"),
        ("peers_avoided", [0], "'peers_avoided[0]' = 0 out of range"),
        ("step_m", [0.1, 0.2, 0.0], "'step_m' must be a list of 2 numbers, got list of 3"),
        ("step_m", [0.1], "'step_m' must be a list of 2"),
        ("step_m", 0.1, "'step_m' must be a list of 2 numbers, got float"),
        ("step_m", {"x": 0.1}, "'step_m' must be a list of 2"),
        ("step_m", [0.1, "0.2"], "'step_m[1]' must be a number"),
        ("step_m", [True, 0.2], "'step_m[0]' must be a number"),
        ("step_m", [None, 0.2], "'step_m[0]' must be a number, got null"),
        ("v", 2, "unsupported schema version 2"),
        ("v", True, "unsupported schema version"),
    ],
)
def test_state_rejects_bad_field(field, value, needle):
    assert needle in _state_err(state_dict(**{field: value}))


def test_state_rejects_missing_and_unknown_fields():
    d = state_dict()
    del d["armed"]
    assert "missing field(s) ['armed']" in _state_err(d)
    d = state_dict()
    del d["v"]
    assert "missing field 'v'" in _state_err(d)
    assert "unknown field(s) ['extra']" in _state_err(state_dict(extra=1))


@pytest.mark.parametrize("token", ["NaN", "Infinity", "-Infinity"])
def test_state_rejects_non_finite(token):
    text = json.dumps(state_dict()).replace('"yaw_ref_rad": 0.4', f'"yaw_ref_rad": {token}')
    assert token in text
    assert "non-finite" in _state_err(text.encode())


def test_state_rejects_overflowing_number():
    text = json.dumps(state_dict()).replace('"yaw_ref_rad": 0.4', '"yaw_ref_rad": 1e999')
    assert "'yaw_ref_rad' is not finite" in _state_err(text.encode())


def test_rejects_oversized_garbage_and_structure():
    assert "more than" in _state_err(b" " * (MAX_PAYLOAD_BYTES + 1))
    assert "not UTF-8" in _state_err(b"\xff\xfe{}")
    assert "not valid JSON" in _state_err(b'{"v": 1,')
    assert "must be a JSON object, got list" in _state_err(b"[1, 2]")
    assert "duplicate field 'v'" in _state_err(b'{"v": 1, "v": 1}')
    assert "not valid JSON" in _state_err(b"[" * 60000)  # deep nesting: RecursionError handled
    assert "not valid JSON" in _state_err(b'{"v": ' + b"9" * 5000 + b"}")


def test_encode_state_rejects_non_finite():
    with pytest.raises(ValueError, match="non-finite"):
        encode_state(make_state(position_m=[0, math.nan, 0]))


def test_command_round_trip_and_schema():
    for name in sorted(wire.COMMANDS):
        c = Command(name, 7, 12.5, "gcs")
        b = encode_command(c)
        assert json.loads(b) == {"v": 1, "command": name, "seq": 7, "stamp_s": 12.5, "sender": "gcs"}
        assert decode_command(b) == c


def _cmd_err(d: dict | bytes) -> str:
    payload = d if isinstance(d, bytes) else json.dumps(d).encode()
    with pytest.raises(DecodeError) as ei:
        decode_command(payload)
    return str(ei.value)


def test_command_rejections():
    ok = {"v": 1, "command": "land", "seq": 1, "stamp_s": 1.0, "sender": "gcs"}
    assert "unknown command 'takeoff'" in _cmd_err({**ok, "command": "takeoff"})
    assert "'command' must be a string" in _cmd_err({**ok, "command": 1})
    assert "'seq' must be an integer" in _cmd_err({**ok, "seq": 1.0})
    assert "'seq' = -1 out of range" in _cmd_err({**ok, "seq": -1})
    assert "'sender' must be a string" in _cmd_err({**ok, "sender": None})
    assert "missing field(s) ['stamp_s']" in _cmd_err({k: v for k, v in ok.items() if k != "stamp_s"})
    assert "unknown field(s) ['vehicle']" in _cmd_err({**ok, "vehicle": 1})
    with pytest.raises(ValueError, match="unknown command"):
        encode_command(Command("fly", 0, 0.0, "x"))


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=300))
def test_random_bytes_never_crash(data):
    for dec in (decode_state, decode_command):
        try:
            dec(data)
        except DecodeError:
            pass


json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False, allow_infinity=False) | st.text(),
    lambda kids: st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=5), kids, max_size=4),
    max_leaves=10,
)


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(sorted(json.loads(encode_state(make_state())))), json_values)
def test_any_field_replaced_by_any_json_is_decoded_validly_or_rejected(field, value):
    payload = json.dumps(state_dict(**{field: value})).encode()
    try:
        s = decode_state(payload)
    except DecodeError as e:
        assert field in str(e) or "v" == field
        with pytest.raises(DecodeError):
            wire.decode_peer_state(payload)
        return
    assert wire.decode_peer_state(payload).position_m == s.position_m.tolist()
    assert np.all(np.isfinite(s.position_m)) and abs(np.linalg.norm(s.q) - 1) < 1e-9


def test_keys():
    assert wire.mocap_key("uav3") == "mocap/uav3/pose"
    assert wire.mocap_key("target", prefix="lab/vicon") == "lab/vicon/target/pose"
    assert wire.vehicle_body(3) == "uav3"
    assert wire.state_key(3) == "flightd/3/state"
    assert wire.command_key(3) == "flightd/3/cmd"
    assert wire.command_key("all") == "flightd/all/cmd"
    assert wire.alive_key(4) == "flightd/4/alive"
    assert wire.state_key_expr() == "flightd/*/state"
    assert wire.alive_key_expr() == "flightd/*/alive"
    assert wire.vehicle_id_from_key("flightd/12/alive") == 12
    for bad in ("flightd/x/alive", "flightd/0/state", "other/1/state", "flightd/1/a/b", "flightd/٣/state"):
        with pytest.raises(DecodeError):
            wire.vehicle_id_from_key(bad)
    for bad_body in ("", "a/b", "uav*", "$x"):
        with pytest.raises(ValueError):
            wire.mocap_key(bad_body)
    for bad_vid in (0, 256, True, "1", 1.0):
        with pytest.raises(ValueError):
            wire.state_key(bad_vid)
    with pytest.raises(ValueError):
        wire.command_key("everyone")


# -- the usual state's short path gives what the field-by-field checks give -------------------

_ODD_VALUES = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(min_value=-(2**70), max_value=2**70),
    st.floats(allow_nan=False, allow_infinity=False),
    st.floats(min_value=1e300, max_value=1e308),
    st.text(max_size=70),
    st.lists(st.floats(allow_nan=False, allow_infinity=False, width=32), max_size=5),
    st.lists(st.integers(min_value=-3, max_value=300), max_size=4),
    st.dictionaries(st.text(max_size=5), st.integers(min_value=-2, max_value=2**64), max_size=3),
)
_FIELDS = sorted(wire._STATE_FIELDS | wire._STATE_OPTIONAL)


def _outcome(fn, *args):
    try:
        return "ok", fn(*args)
    except DecodeError as e:
        return "error", str(e)


@settings(max_examples=600, deadline=None)
@given(
    st.lists(st.tuples(st.sampled_from(_FIELDS), _ODD_VALUES), max_size=3),
    st.lists(st.sampled_from(sorted(wire._STATE_OPTIONAL)), max_size=4),
)
def test_usual_state_path_agrees_with_the_checks(changes, absent):
    o = state_dict(target_lost=False, peers_active=[1, 3], peers_avoided=[], step_m=[0.01, -0.02])
    for k, v in changes:
        o[k] = v
    for k in absent:
        o.pop(k, None)
    usual = wire._usual_state_values(o)
    kind, full = _outcome(wire._checked_state_values, "VehicleState", o)
    if usual is not None:
        assert kind == "ok" and usual == full
    # and through the payload: the decoders give the same value or the same error either way
    payload = json.dumps(o).encode()
    assert _outcome(wire._state_values, payload) == _outcome(
        lambda p: wire._checked_state_values("VehicleState", json.loads(p)), payload
    )


def test_usual_state_path_takes_the_usual_states():
    o = state_dict(target_lost=True, peers_active=[1, 3], peers_avoided=[4], step_m=[0.01, -0.02])
    assert wire._usual_state_values(o) is not None
    assert wire._usual_state_values(state_dict()) is not None  # an older sender's
    for k, v in (("mission_state", "fölgen"), ("stamp_s", 5), ("drops", {"a": 2**63})):
        assert wire._usual_state_values(state_dict(**{k: v})) is None


def _generic_state_json(s: VehicleState) -> bytes:
    """What the JSON encoder itself makes of ``s`` (the wire format's definition): compact
    separators, texts not made ASCII, no NaN."""
    obj = {
        "v": wire.SCHEMA_VERSION,
        "vehicle_id": int(s.vehicle_id),
        "stamp_s": float(s.stamp_s),
        "mission_state": s.mission_state,
        "position_m": [float(x) for x in s.position_m],
        "velocity_m_s": [float(x) for x in s.velocity_m_s],
        "q": [float(x) for x in s.q],
        "reference_m": None if s.reference_m is None else [float(x) for x in s.reference_m],
        "yaw_ref_rad": None if s.yaw_ref_rad is None else float(s.yaw_ref_rad),
        "flight_mode": s.flight_mode,
        "armed": bool(s.armed),
        "in_air": bool(s.in_air),
        "healthy": bool(s.healthy),
        "last_error": s.last_error,
        "drops": {str(k): int(v) for k, v in s.drops.items()},
        "formation_slot": None if s.formation_slot is None else int(s.formation_slot),
        "target_lost": bool(s.target_lost),
        "peers_active": list(s.peers_active),
        "peers_avoided": list(s.peers_avoided),
        "step_m": None if s.step_m is None else [float(x) for x in s.step_m],
    }
    return json.dumps(obj, separators=(",", ":"), ensure_ascii=False, allow_nan=False).encode("utf-8")


_finite = st.floats(allow_nan=False, allow_infinity=False)
_texts = st.text(max_size=12)


@settings(max_examples=300, deadline=None)
@given(
    pos=st.lists(_finite, min_size=3, max_size=3),
    q=st.lists(_finite, min_size=4, max_size=4),
    ref=st.none() | st.lists(_finite, min_size=3, max_size=3),
    yaw=st.none() | _finite,
    step=st.none() | st.lists(_finite, min_size=2, max_size=2),
    texts=st.tuples(_texts, _texts, _texts),
    flags=st.tuples(st.booleans(), st.booleans(), st.booleans(), st.booleans()),
    drops=st.dictionaries(_texts, st.integers(0, 2**40), max_size=3),
    slot=st.none() | st.integers(0, 254),
    peers=st.tuples(st.sets(st.integers(1, 254), max_size=4), st.sets(st.integers(1, 254), max_size=3)),
    vid=st.integers(1, 254) | st.sampled_from([np.int64(3)]),
    stamp=_finite | st.sampled_from([np.float64(17.25), 5]),
)
def test_encode_state_is_byte_for_byte_the_json_encoders(
    pos, q, ref, yaw, step, texts, flags, drops, slot, peers, vid, stamp
):
    """The state's own formatting (the usual case) and the encoder's (anything else) give the
    same bytes as the JSON encoder on the same values, including huge finite floats, non-ASCII
    and escaped texts, numpy scalars and ints where floats go."""
    s = VehicleState(
        vehicle_id=vid,
        stamp_s=stamp,
        mission_state=texts[0],
        position_m=pos,
        velocity_m_s=pos[::-1],
        q=q,
        reference_m=ref,
        yaw_ref_rad=yaw,
        flight_mode=texts[1],
        armed=flags[0],
        in_air=flags[1],
        healthy=flags[2],
        last_error=texts[2],
        drops=drops,
        formation_slot=slot,
        target_lost=flags[3],
        peers_active=tuple(peers[0]),
        peers_avoided=tuple(peers[1]),
        step_m=step,
    )
    assert encode_state(s) == _generic_state_json(s)
    plain = wire.encode_state_values(
        s.vehicle_id,
        s.stamp_s,
        s.mission_state,
        tuple(s.position_m.tolist()),
        s.velocity_m_s.tolist(),
        tuple(s.q.tolist()),
        None if ref is None else tuple(s.reference_m.tolist()),
        s.yaw_ref_rad,
        s.flight_mode,
        s.armed,
        s.in_air,
        s.healthy,
        s.last_error,
        s.drops,
        s.formation_slot,
        s.target_lost,
        s.peers_active,
        s.peers_avoided,
        None if step is None else tuple(s.step_m.tolist()),
    )
    assert plain == _generic_state_json(s)


def test_encode_state_values_refuses_what_encode_state_refuses():
    """Plain values take the same checks: a non-finite number, a wrong shape, an unsorted or
    non-integer peer list still give the encoder's result or its error."""
    args = dict(
        vehicle_id=1,
        stamp_s=1.0,
        mission_state="track",
        position_m=(0.0, 0.0, 1.0),
        velocity_m_s=(0.0, 0.0, 0.0),
        q=(1.0, 0.0, 0.0, 0.0),
        reference_m=None,
        yaw_ref_rad=None,
        flight_mode="OFFBOARD",
        armed=True,
        in_air=True,
        healthy=True,
        last_error="",
        drops={},
        formation_slot=None,
        target_lost=False,
        peers_active=(3, 2),
        peers_avoided=(),
        step_m=None,
    )
    assert json.loads(wire.encode_state_values(**args))["peers_active"] == [2, 3]
    for bad in (
        {"position_m": (0.0, math.nan, 1.0)},
        {"yaw_ref_rad": math.inf},
        {"step_m": (math.inf, 0.0)},
        {"reference_m": (0.0, 1e308 * 10, 0.0)},
    ):
        with pytest.raises(ValueError, match="non-finite"):
            wire.encode_state_values(**{**args, **bad})
    with pytest.raises(ValueError):
        wire.encode_state_values(**{**args, "position_m": (0.0, 1.0)})
    assert json.loads(wire.encode_state_values(**{**args, "position_m": (1e308, 1e308, 0.0)}))[
        "position_m"
    ] == [1e308, 1e308, 0.0]


def _peer_fields_checked(payload: bytes) -> wire.PeerStateFields:
    """decode_peer_state's value the long way: every field checked one by one."""
    v = wire._checked_state_values("VehicleState", wire._load("VehicleState", payload, wire._STATE_FIELDS,
                                                             wire._STATE_OPTIONAL))  # fmt: skip
    return wire.PeerStateFields(
        v["vehicle_id"], v["stamp_s"], v["mission_state"], v["position_m"], v["q"], v["in_air"], v["healthy"]
    )


@settings(max_examples=400, deadline=None)
@given(
    st.lists(st.tuples(st.sampled_from(_FIELDS), _ODD_VALUES), max_size=3),
    st.lists(st.sampled_from(sorted(wire._STATE_OPTIONAL)), max_size=4),
    st.floats(min_value=-10, max_value=10),
)
def test_peer_state_short_path_agrees_with_the_checks(changes, absent, x):
    o = state_dict(
        position_m=[x, -x / 3, 1.5], q=[0.7, 0.0, 0.1, 0.7], peers_active=[1, 3], step_m=[0.01, -0.02]
    )
    for k, v in changes:
        o[k] = v
    for k in absent:
        o.pop(k, None)
    payload = json.dumps(o).encode()
    got, want = _outcome(wire.decode_peer_state, payload), _outcome(_peer_fields_checked, payload)
    assert got == want
    if got[0] == "ok":  # bit for bit, and plain floats
        assert [x.hex() for x in got[1].q] == [x.hex() for x in want[1].q]
        assert all(type(v) is float for v in (*got[1].position_m, *got[1].q))


_JSON_TEXTS = st.one_of(
    st.text(max_size=40),
    st.builds(
        lambda lead, body, tail: lead + body + tail,
        st.sampled_from(["", " ", "\n\t", "x"]),
        st.sampled_from(
            [
                '{"a":1}',
                '{"a":1,"a":2}',
                '{"a":{"b":1,"b":2}}',
                '{"drops":{"b":1,"b":2}}',
                '{"drops":{"b":1},"drops":{"c":1}}',
                '{"drops":{"b":{"c":1,"c":2}}}',
                '{"a":[{"b":1,"b":2}]}',
                '{"a":"\\":","a":1}',
                '{"a":"{","a":1}',
                '{"a\\":":1,"a\\":":2}',
                '{"a" :1,"a":2}',
                "[1,2]",
                '{"a":NaN}',
                "{",
                '""',
            ]
        ),
        st.sampled_from(["", " ", "\n", "x", "{}", ","]),
    ),
)


@settings(max_examples=400, deadline=None)
@given(_JSON_TEXTS)
def test_the_one_call_parse_is_the_decoders(text):
    assert _any_outcome(wire._parse, text) == _any_outcome(wire._DECODER.decode, text)


def _any_outcome(fn, text):
    try:
        return "ok", fn(text)
    except Exception as e:  # the same exception, or the same value, either way
        return type(e).__name__, str(e)


def test_duplicate_fields_name_the_first_repeated_key():
    with pytest.raises(DecodeError, match="duplicate field 'b'"):
        wire._parse('{"a":1,"b":2,"c":3,"b":4,"a":5}')
    assert wire._parse('{"a":1,"b":{"a":2}}') == {"a": 1, "b": {"a": 2}}
