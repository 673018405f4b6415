"""The flight log's compiled message packing (flightd/io/_flightlog_c.c) against its Python
reference, byte for byte: each compiled record encoder gives the bytes of its Python encoder in
flightd.vehicle.outputs or leaves the values to it (None), and a batch packed by the compiled
loop makes the very file the Python loop makes, with the same counts and the same refusals."""

from __future__ import annotations

import io
import math
import random
import struct

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader

from flightd.io import flightlog
from flightd.io.flightlog import FlightLog, _McapFile, read_messages
from flightd.vehicle import outputs
from flightd.vehicle.control_step import Setpoint

pytestmark = pytest.mark.skipif(
    not flightlog.COMPILED_PACK,
    reason="the compiled flight-log packing (flightd/io/_flightlog_c.c) is not built",
)

if flightlog.COMPILED_PACK:
    from flightd.io import _flightlog_c as C
else:  # the module is skipped
    C = None

#: floats whose repr takes each of repr's forms: signed zero, subnormals, the largest and the
#: smallest normal, both sides of the switch to exponent notation (1e16, 1e-4 / 1e-5), 17 digits
EDGE_FLOATS = [
    0.0,
    -0.0,
    5e-324,
    -5e-324,
    2.2250738585072014e-308,
    2.225073858507201e-308,
    1.7976931348623157e308,
    1e16,
    9999999999999998.0,
    1e15,
    1e-7,
    1e-5,
    0.0001,
    0.00011,
    1e22,
    1e23,
    0.1,
    0.30000000000000004,
    1 / 3,
    -2.5,
    123456789.0,
    2.0**-1074 * 3,
    float(2**53),
    float(2**53 + 2),
]
STRINGS = ["", "track", 'quote " and \\ slash', "tab\tnew\nline\r\b\f", "\x00\x1f\x7f", "é ☃ 𝄞", "\ud800"]
plain_floats = st.floats(allow_nan=False, allow_infinity=False) | st.sampled_from(EDGE_FLOATS)
any_floats = st.floats() | st.sampled_from([*EDGE_FLOATS, math.nan, math.inf, -math.inf])
any_text = st.text(max_size=12) | st.sampled_from(STRINGS)


def _bits(x):
    return struct.pack("<d", x)


def _same(c_fn, py_fn, values, *, usual: bool):
    """The compiled encoder gives the Python encoder's bytes, or None (then ``usual`` is False)."""
    got = c_fn(values)
    try:
        want = py_fn(values)
    except Exception as e:  # the reference refuses: the compiled one must have left it
        assert got is None, (values, e)
        return
    if got is None:
        assert not usual, f"the compiled encoder left usual values to Python: {values!r}"
    else:
        assert got == want, (values, got, want)


def _sp(f, note="", vecs=(tuple, tuple, tuple)):
    return Setpoint(
        f[0],
        f[1],
        f[2],
        f[3],
        vecs[0](f[4:7]),
        vecs[1](f[7:10]),
        f[10],
        vecs[2](f[11:14]),
        note,
        f[14],
        f[15],
    )


# ---- the record encoders -------------------------------------------------------------------


@settings(max_examples=400, deadline=None)
@given(st.lists(plain_floats, min_size=16, max_size=16), any_text, any_text)
@example([-0.0] * 16, "", "")
@example(EDGE_FLOATS[:16], 'a"b', "\\")
@example(EDGE_FLOATS[8:24], "\u2603", "\n")
def test_setpoint_plain_floats(f, note, phase):
    _same(C.encode_setpoint, outputs.encode_setpoint, (_sp(f, note), phase), usual=True)


@settings(max_examples=300, deadline=None)
@given(st.lists(any_floats, min_size=16, max_size=16), any_text, any_text)
def test_setpoint_any_floats(f, note, phase):
    usual = all(math.isfinite(x) for x in f)
    _same(C.encode_setpoint, outputs.encode_setpoint, (_sp(f, note), phase), usual=usual)


def test_setpoint_unusual_kinds_are_left_to_python():
    base = [0.1 * i for i in range(16)]
    for bad in (math.nan, math.inf, np.float64(0.25), 3, True, None, "x"):
        for where in (0, 5, 10, 13, 15):
            f = list(base)
            f[where] = bad
            _same(C.encode_setpoint, outputs.encode_setpoint, (_sp(f), "track"), usual=False)
    # lists instead of tuples are taken; other sequences, other lengths and non-str are left
    _same(C.encode_setpoint, outputs.encode_setpoint, (_sp(base, vecs=(list, list, list)), "t"), usual=True)
    _same(
        C.encode_setpoint,
        outputs.encode_setpoint,
        (_sp(base, vecs=(np.array, tuple, tuple)), "t"),
        usual=False,
    )
    short = _sp(base)
    object.__setattr__(short, "reference_m", (0.1, 0.2))
    object.__setattr__(short, "velocity_ref_m_s", (0.1, 0.2, 0.3, 0.4))
    _same(C.encode_setpoint, outputs.encode_setpoint, (short, "t"), usual=False)

    class S(str):
        pass

    _same(C.encode_setpoint, outputs.encode_setpoint, (_sp(base, S("n")), "t"), usual=False)
    _same(C.encode_setpoint, outputs.encode_setpoint, (_sp(base), S("t")), usual=False)
    _same(C.encode_setpoint, outputs.encode_setpoint, (_sp(base), 3), usual=False)
    assert C.encode_setpoint([_sp(base), "t"]) is None  # not the tuple the recorder queues
    assert C.encode_setpoint((_sp(base),)) is None
    assert C.encode_setpoint((object(), "t")) is None  # no such attributes: Python's error


def _planner(f, ints, own_from, own_v=True, n=None):
    peers, avoided = ints
    return (
        f[0:3],
        f[3:6],
        f[6],
        f[7],
        len(peers) + 1 if n is None else n,
        peers,
        avoided,
        f[8],
        f[9:12],
        own_from,
        f[12:15] if own_v else None,
    )


ints = st.lists(st.integers(min_value=-(2**70), max_value=2**70), max_size=5)


@settings(max_examples=400, deadline=None)
@given(st.lists(plain_floats, min_size=15, max_size=15), ints, ints, any_text, st.booleans())
def test_planner_plain_values(f, peers, avoided, own_from, own_v):
    usual = all(abs(i) < 2**63 for i in peers + avoided)
    vals = _planner(f, (peers, avoided), own_from, own_v)
    _same(C.encode_planner, outputs.encode_planner, vals, usual=usual)


@settings(max_examples=300, deadline=None)
@given(
    st.lists(any_floats, min_size=15, max_size=15),
    st.integers(min_value=-(2**65), max_value=2**65),
    any_text,
    st.booleans(),
)
def test_planner_any_values(f, n, own_from, own_v):
    vals = _planner(f, ([1, 2], [3]), own_from, own_v, n)
    usual = all(math.isfinite(x) for x in f[: 15 if own_v else 12]) and abs(n) < 2**63
    _same(C.encode_planner, outputs.encode_planner, vals, usual=usual)


def test_planner_unusual_kinds_are_left_to_python():
    f = [0.5 * i for i in range(15)]
    base = list(_planner(f, ([1, 2], []), "measured"))
    changes = {
        0: [(0.0, 0.0, 0.0), np.zeros(3), [0.0, 0.0], [0.0, 0.0, np.float64(1.0)]],
        2: [1, np.float64(0.5), math.nan],
        4: [True, 2.0, np.int64(3)],
        5: [(1, 2), [1, True], [np.int64(1)]],
        9: [None, 3],
        10: [(0.0, 0.0, 0.0), [0.0, 0.0, math.inf]],
    }
    for where, bads in changes.items():
        for bad in bads:
            vals = list(base)
            vals[where] = bad
            _same(C.encode_planner, outputs.encode_planner, tuple(vals), usual=False)
    assert C.encode_planner(base) is None  # a list, not the tuple queued
    assert C.encode_planner(tuple(base[:10])) is None


def _pose_values(draw_t, f, frames):
    return (draw_t, *frames, tuple(f[0:3]), tuple(f[3:7]))


@settings(max_examples=400, deadline=None)
@given(
    st.integers(min_value=0, max_value=2**64 - 1) | st.sampled_from([0, 10**9 - 1, 10**9, 2**63]),
    st.lists(plain_floats, min_size=7, max_size=7),
    any_text,
    any_text,
)
def test_poses_plain_values(t_ns, f, a, b):
    tf = (t_ns, a, b, tuple(f[0:3]), tuple(f[3:7]))
    _same(C.encode_frame_transform, outputs.encode_frame_transform, tf, usual=True)
    ref = (t_ns, a, list(f[0:3]), list(f[3:7]))
    _same(C.encode_pose_in_frame, outputs.encode_pose_in_frame, ref, usual=True)


@settings(max_examples=300, deadline=None)
@given(
    st.integers(min_value=-(2**66), max_value=2**66),
    st.lists(any_floats, min_size=7, max_size=7),
    any_text,
)
def test_poses_any_values(t_ns, f, a):
    usual = 0 <= t_ns < 2**64 and all(math.isfinite(x) for x in f)
    tf = (t_ns, "world", a, tuple(f[0:3]), tuple(f[3:7]))
    _same(C.encode_frame_transform, outputs.encode_frame_transform, tf, usual=usual)
    ref = (t_ns, a, tuple(f[0:3]), tuple(f[3:7]))
    _same(C.encode_pose_in_frame, outputs.encode_pose_in_frame, ref, usual=usual)


def test_poses_unusual_kinds_are_left_to_python():
    p, q = (0.1, 0.2, 0.3), (1.0, 0.0, 0.0, 0.0)
    for t, fr, pp, qq in [
        (1.5, "w", p, q),
        (True, "w", p, q),
        (np.int64(5), "w", p, q),
        (5, None, p, q),
        (5, "w", np.array(p), q),
        (5, "w", p[:2], q),
        (5, "w", p, q[:3]),
        (5, "w", (0.1, 0.2, 3), q),
        (5, "w", p, (1.0, 0.0, 0.0, np.float64(0.0))),
    ]:
        _same(C.encode_frame_transform, outputs.encode_frame_transform, (t, fr, "c", pp, qq), usual=False)
        _same(C.encode_pose_in_frame, outputs.encode_pose_in_frame, (t, fr, pp, qq), usual=False)
    assert C.encode_frame_transform([5, "w", "c", p, q]) is None
    assert C.encode_pose_in_frame((5, "w", p)) is None


def test_the_python_encoders_are_mapped_to_their_twins():
    assert flightlog.COMPILED_ENCODERS[outputs.encode_setpoint] is C.encode_setpoint
    assert flightlog.COMPILED_ENCODERS[outputs.encode_planner] is C.encode_planner
    assert flightlog.COMPILED_ENCODERS[outputs.encode_frame_transform] is C.encode_frame_transform
    assert flightlog.COMPILED_ENCODERS[outputs.encode_pose_in_frame] is C.encode_pose_in_frame


# ---- the packing ---------------------------------------------------------------------------


def _refuse(values):
    raise ValueError("refused")


def _not_bytes(values):
    return "text"


def _random_batch(rng: random.Random, n: int) -> list:
    """A batch of every kind of item a writer may take, most of them usual."""
    batch = []
    t = 1_700_000_000_000_000_000
    for _ in range(n):
        t += rng.randint(-1000, 10_000_000)  # times need not grow
        f = [rng.choice(EDGE_FLOATS) if rng.random() < 0.1 else rng.uniform(-1e3, 1e3) for _ in range(16)]
        k = rng.random()
        if k < 0.3:
            batch.append(("/setpoint", t, outputs.encode_setpoint, (_sp(f, rng.choice(STRINGS)), "track")))
        elif k < 0.4:
            vals = _planner(f, ([1, 2], [3]), rng.choice(STRINGS), rng.random() < 0.5)
            batch.append(("/planner", t, outputs.encode_planner, vals))
        elif k < 0.5:
            batch.append(
                ("/tf", t, outputs.encode_frame_transform, (t, "world", "uav1", tuple(f[:3]), tuple(f[3:7])))
            )
        elif k < 0.55:
            batch.append(
                ("/reference", t, outputs.encode_pose_in_frame, (t, "world", tuple(f[:3]), tuple(f[3:7])))
            )
        elif k < 0.7:
            batch.append(
                (rng.choice(["/mocap/target", "/peers", "/events"]), t, b'{"x":%d}' % rng.randint(0, 9))
            )
        elif k < 0.75:
            batch.append(("/state", t, outputs._encode_json, {"a": f[0], "b": [1, 2]}))
        elif k < 0.8:  # values the compiled encoders leave: non-finite, numpy, wrong shape
            bad = rng.choice([math.nan, math.inf, np.float64(0.5), 7])
            g = list(f)
            g[rng.randrange(16)] = bad
            batch.append(("/setpoint", t, outputs.encode_setpoint, (_sp(g), "track")))
        elif k < 0.83:
            batch.append((f"/new/topic{rng.randint(0, 2)}", t, b"{}"))  # no channel yet
        elif k < 0.86:
            batch.append(("/new/values", t, outputs.encode_setpoint, (_sp(f), "track")))
        elif k < 0.89:
            batch.append(
                (
                    "/setpoint",
                    rng.choice([-1, 2**64, 1.5, "x", np.int64(3)]),
                    outputs.encode_setpoint,
                    (_sp(f), "track"),
                )
            )
        elif k < 0.92:
            batch.append(("/setpoint", t, rng.choice([_refuse, _not_bytes]), None))
        elif k < 0.94:
            batch.append((rng.choice([3, "no-slash"]), t, outputs.encode_setpoint, (_sp(f), "track")))
        elif k < 0.96:
            batch.append(flightlog._STOP)
        else:
            batch.append(("/setpoint", t, [], (_sp(f), "track")))  # an unhashable encoder: refused
    return batch


def _write(batches, compiled: bool, chunk_size: int):
    f = io.BytesIO()
    errors = []
    m = _McapFile(
        f, chunk_size, flightlog.CompressionType.ZSTD, lambda t, e: errors.append((t, repr(e))), compiled
    )
    m.start(profile="", library="flightd")
    for topic in flightlog.TOPICS:
        m.channel(topic)
    results = [m.write_batch(list(b)) for b in batches]
    m.finish()
    return f.getvalue(), results, errors


@pytest.mark.parametrize("seed", range(12))
def test_pack_makes_the_python_file(seed):
    rng = random.Random(seed)
    batches = [_random_batch(rng, rng.randint(0, 120)) for _ in range(rng.randint(1, 8))]
    chunk = rng.choice([1, 200, 2000, 64 * 1024])
    c_file, c_res, c_err = _write(batches, True, chunk)
    p_file, p_res, p_err = _write(batches, False, chunk)
    assert c_res == p_res
    assert c_err == p_err
    assert c_file == p_file
    # and it reads as an MCAP file, by both readers
    msgs = list(make_reader(io.BytesIO(c_file)).iter_messages())
    assert len(msgs) == sum(n for n, _ in c_res)


def test_pack_refuses_what_the_python_refuses():
    """A sequence past uint32 fails in struct on both paths; the compiled one leaves it."""
    f = io.BytesIO()
    m = _McapFile(f, 64 * 1024, flightlog.CompressionType.ZSTD, lambda t, e: None, True)
    m.start(profile="", library="flightd")
    m.channel("/peers")[1] = 2**32
    with pytest.raises(struct.error):
        m.write_batch([("/peers", 5, b"{}")])


def test_pack_keeps_the_objects_it_shares():
    parts: list = []
    ch = [3, 7, []]
    batch = [("/a", 10, b"{}"), ("/a", 5, b"[]"), flightlog._STOP, ("/a", 6, b"{}")]
    out = C.pack(batch, 0, {"/a": ch}, parts, 0, 2**64, -1, 1000, {})
    assert out == (2, 66, 5, 10, 2)
    assert ch == [3, 9, [10, 0, 5, 33]]
    assert parts == [
        flightlog._MESSAGE_HEAD.pack(5, 24, 3, 7, 10, 10) + b"{}",
        flightlog._MESSAGE_HEAD.pack(5, 24, 3, 8, 5, 5) + b"[]",
    ]
    lo, hi = object(), object()
    assert C.pack(batch, 2, {"/a": ch}, parts, 0, lo, hi, 1000, {})[2:4] == (lo, hi)  # nothing added
    assert C.pack(batch, 3, {"/a": ch}, parts, 0, lo, hi, 10, {}) == (4, 33, 6, 6, 1)  # past the limit


# ---- the switch ----------------------------------------------------------------------------


def test_choice(tmp_path, monkeypatch):
    monkeypatch.delenv(flightlog.PURE_ENV, raising=False)
    with FlightLog(tmp_path / "a.mcap") as fl:
        assert fl.packing == "c"
        fl.log_values("/setpoint", 10, outputs.encode_setpoint, (_sp([0.5] * 16), "track"))
        fl.log("/events", 11, {"event": "x"})
    monkeypatch.setenv(flightlog.PURE_ENV, "1")
    with FlightLog(tmp_path / "b.mcap") as fl:
        assert fl.packing == "python"
        fl.log_values("/setpoint", 10, outputs.encode_setpoint, (_sp([0.5] * 16), "track"))
        fl.log("/events", 11, {"event": "x"})
    for name, choice in (("c", "c"), ("d", "python")):
        with FlightLog(tmp_path / f"{name}.mcap", compiled=choice) as fl:
            assert fl.packing == choice
    with pytest.raises(ValueError):
        FlightLog(tmp_path / "e.mcap", compiled="fast")
    a, b = list(read_messages(tmp_path / "a.mcap")), list(read_messages(tmp_path / "b.mcap"))
    assert a == b and len(a) == 2


def test_the_encoders_module_loads_the_packing_of_the_flight_logs_interface():
    from flightd.io import flightlog
    from flightd.vehicle import outputs

    assert (outputs._flightlog_c is None) == (flightlog._flightlog_c is None)
    if flightlog._flightlog_c is not None:
        assert outputs._flightlog_c is flightlog._flightlog_c
        assert flightlog._flightlog_c.API == flightlog.FLIGHTLOG_C_API
        assert outputs.encode_setpoint in flightlog.COMPILED_ENCODERS
