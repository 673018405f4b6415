"""The compiled mocap poll (flightd/io/_mocap_c.c) against the pure Python one, bit for bit.

Two control loops of one config, one with ``mocap="c"`` and one with ``mocap="python"``, take
the same random streams of own and target samples (real ``MocapInput`` slots, CDR payloads in
Zenoh's sample shape) through the tick's polls and mocap rules; after every tick every state the
polls touch (the gates, the fault detectors, the tracks, the drops, the reports, the trips) is
compared, floats by their bits. A third loop runs the pure polls with the rules' shortcut for
the usual tick turned off, so the shortcut is held to the whole rules too. Skipped where the
extension is not built.
"""

from __future__ import annotations

import io
import math
import os
import pickle
import random
import struct
import threading
import zlib

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from flightd.io.cdr import encode_raw
from flightd.vehicle import control_loop as cl_mod

pytestmark = pytest.mark.skipif(
    "c" not in cl_mod.MOCAP_POLLS, reason="the compiled mocap poll (flightd/io/_mocap_c.c) is not built"
)

#: random streams per case (``FLIGHTD_MOCAP_STREAMS=3000`` for a longer run)
STREAMS = int(os.environ.get("FLIGHTD_MOCAP_STREAMS", "200"))
RATE_HZ = 100.0


class _Payload:
    def __init__(self, data):
        self._data = data

    def to_bytes(self):
        return self._data


class _Sample:
    def __init__(self, data):
        self.payload = _Payload(data)


class _Raises:
    """A sample whose payload cannot be read."""

    @property
    def payload(self):
        raise RuntimeError("no payload")


class _NoPayload:
    pass


class _Recorder:
    def __init__(self):
        self.records = []

    def log(self, topic, record):
        self.records.append((topic, record))

    def record_setpoint(self, *a):
        pass


class _Telemetry:
    def __init__(self):
        self.in_air = True
        self.attitude = None
        self.velocity = None

    def lost(self, now_s):
        return False

    def in_air_current(self):
        return True


class _Link:
    def __init__(self):
        self.telemetry = _Telemetry()


@pytest.fixture(scope="module")
def cfgs(tmp_path_factory):
    from tests.helpers import offline_vehicle_config

    d = tmp_path_factory.mktemp("mocap_c")
    return {
        "default": offline_vehicle_config(d / "a.yaml", {"log": {"flight_log": False}}),
        # a short replay window, so that samples leave it
        "small_window": offline_vehicle_config(
            d / "b.yaml", {"log": {"flight_log": False}, "mocap": {"replay_window": 3}}
        ),
        # a break re-established within a short stream
        "quick_reset": offline_vehicle_config(
            d / "c.yaml", {"log": {"flight_log": False}, "safety": {"mocap_reset_stable_s": 0.2}}
        ),
    }


def make_loop(cfg, mocap, *, commanding, shortcut=True):
    from flightd.vehicle.gate import Gate
    from flightd.vehicle.inputs import DropCounter, MocapInput

    trips = []
    gate = Gate(
        cfg,
        link=None,
        link_up=threading.Event(),
        stop_event=threading.Event(),
        on_trip=trips.append,
        log_event=lambda rec: None,
    )
    if commanding:
        gate.start()

    class Drops(DropCounter):
        """Keeps every drop's sentence too."""

        def __init__(self):
            super().__init__(1)
            self.said = []

        def count(self, source, why, reason=""):
            self.said.append((source, why, reason))
            super().count(source, why, reason)

    drops = Drops()
    own = MocapInput(cfg.mocap_self_key, drops)
    target = MocapInput(cfg.mocap_target_key, drops, intervals=False)
    reports = []
    loop = cl_mod.ControlLoop(
        cfg,
        gate=gate,
        own_mocap=own,
        target_mocap=target,
        drops=drops,
        recorder=_Recorder(),
        link_up=threading.Event(),
        stop_event=threading.Event(),
        on_death=lambda why: None,
        report=reports.append,
        mocap=mocap,
    )
    loop._judge_shortcut = shortcut
    loop._trips, loop._reports_seen = trips, reports
    return loop


def state(loop):
    """Everything the polls and the mocap rules change, as bytes: pickle keeps a float's bits,
    and the containers' items in their order (both loops make the same changes in the same
    order, so their sets and dicts iterate alike)."""
    return flat(
        (
            vars(loop.own_health),
            vars(loop.target_health),
            vars(loop.self_track),
            vars(loop.target_track),
            loop._drops.snapshot(),
            loop._drops.said,
            loop.timing.mocap_offsets_s.values().tobytes(),
            loop._tick_arrival_s,
            loop._own_code,
            loop._recorder.records,
            loop._target_records,
            judged(loop),
        )
    )


def flat(obj) -> bytes:
    """``obj`` pickled without the memo, so a value shared by two places and two equal values
    give the same bytes."""
    buf = io.BytesIO()
    p = pickle.Pickler(buf, protocol=5)
    p.fast = True
    p.dump(obj)
    return buf.getvalue()


def judged(loop):
    """What the mocap rules change (the shortcut may change nothing else)."""
    return (
        loop.mocap_fault,
        loop.mocap_accept_needed,
        loop._reported,
        loop._reports_seen,
        loop._trips,
        vars(loop.crosscheck),
        loop._crosscheck_fault,
        loop._pending_accept,
    )


# -- the streams ----------------------------------------------------------------------------


def unit_q(rng, tilt=0.05):
    w, x, y, z = 1.0, rng.gauss(0, tilt), rng.gauss(0, tilt), rng.gauss(0, tilt)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    return (w / n, x / n, y / n, z / n)


def payload(stamp_s, p, q_wxyz, *, big_endian=False, frame_id="world"):
    sec = math.floor(stamp_s)
    nsec = min(round((stamp_s - sec) * 1e9), 999_999_999)
    w, x, y, z = q_wxyz
    return encode_raw(sec, nsec, frame_id, tuple(p), (x, y, z, w), big_endian=big_endian)


def malformed(rng, good: bytes):
    """A hostile payload of some kind (bytes, or another object the slot may hold)."""
    kind = rng.randrange(16)
    if kind >= 14:  # a few bytes changed anywhere: may still decode, to another pose or frame_id
        b = bytearray(good)
        for _ in range(rng.randrange(1, 4)):
            b[rng.randrange(len(b))] = rng.randrange(256)
        return _Sample(bytes(b))
    if kind == 0:
        return _Sample(good[: rng.randrange(len(good))])  # truncated
    if kind == 1:
        return _Sample(b"\x00\x02" + good[2:])  # XCDR2
    if kind == 2:
        return _Sample(good + b"\x00" * rng.randrange(1, 8))  # tolerated padding
    if kind == 3:
        return _Sample(good + b"\x00" * 8)  # too much padding
    if kind == 4:
        return _Sample(good + b"\x01")  # a non-zero trailer
    if kind == 5:
        b = bytearray(good)
        at = len(b) - 8 * rng.randrange(1, 8)  # one of the seven float64
        b[at : at + 8] = struct.pack("<d", rng.choice([math.nan, math.inf, -math.inf]))
        return _Sample(bytes(b))
    if kind == 6:
        return _Sample(encode_raw(1, 0, "world", (0.0, 0.0, 1.0), (0.0, 0.0, 0.0, 1.3)))  # norm 1.3
    if kind == 7:
        return _Sample(encode_raw(1, 0, b"\xff\xfe", (0.0, 0.0, 1.0), (0.0, 0.0, 0.0, 1.0)))  # not UTF-8
    if kind == 8:
        return _Sample(good[:12] + b"\xff\xff\xff\x7f" + good[16:])  # a huge frame_id length
    if kind == 9:
        return _Sample(good + bytes(rng.randrange(8, 100_000)))  # huge
    if kind == 10:
        return _Sample(bytearray(good))  # not bytes: the pure path decodes it
    if kind == 11:
        return _Raises()
    if kind == 12:
        return _NoPayload()
    b = bytearray(good)
    b[8:12] = struct.pack("<I", 1_000_000_000 + rng.randrange(1000))  # nanosec out of range
    return _Sample(bytes(b))


CASES = {
    # name: probabilities of the events per tick
    "in_order": {},
    "repeats": {"repeat": 0.2},
    "replays": {"replay": 0.15},
    "backwards": {"backwards": 0.1},
    "too_fast": {"spike": 0.1},
    "jumps_and_bridges": {"spike": 0.05, "jump": 0.02},
    "outside_arena": {"outside": 0.1},
    "bad_quaternion": {"slight_q": 0.3, "malformed": 0.05},
    "frozen": {"freeze": 0.05},
    "latency_steps": {"late": 0.05},
    "breaks_and_reestablish": {"restart_clock": 0.01, "jump": 0.01},
    "stamp_ahead": {"ahead": 0.05, "gap": 0.05},
    "malformed": {"malformed": 0.3},
    "everything": {
        "repeat": 0.03,
        "replay": 0.03,
        "backwards": 0.02,
        "spike": 0.02,
        "jump": 0.005,
        "outside": 0.02,
        "slight_q": 0.05,
        "freeze": 0.01,
        "late": 0.01,
        "restart_clock": 0.003,
        "ahead": 0.01,
        "gap": 0.02,
        "malformed": 0.03,
        "big_endian": 0.1,
    },
}


#: what each case must have made happen at least once over its streams
EXPECT = {
    "in_order": set(),
    "repeats": {"repeat"},
    "replays": {"replay"},
    "backwards": {"backwards"},
    "too_fast": {"too_fast"},
    "jumps_and_bridges": {"too_fast", "jump"},
    "outside_arena": {"outside_arena"},
    "bad_quaternion": {"decode"},
    "frozen": {"frozen"},
    "latency_steps": {"late"},
    "breaks_and_reestablish": {"backwards", "jump"},
    "stamp_ahead": {"stamp_ahead"},
    "malformed": {"decode"},
    "everything": {"repeat", "replay", "backwards", "too_fast", "outside_arena", "decode", "stamp_ahead"},
}


class Body:
    """One body's random stream: a smooth path with noise, and the case's events."""

    def __init__(self, rng, probs, *, speed_m_s, base_z_m):
        self.rng = rng
        self.probs = probs
        self.speed_m_s = speed_m_s
        self.clock_s = 1000.0 + rng.random() * 100  # the mocap host's clock
        self.p = [rng.uniform(-3, 3), rng.uniform(-3, 3), base_z_m]
        self.v = [rng.uniform(-1, 1) * speed_m_s, rng.uniform(-1, 1) * speed_m_s, 0.0]
        self.offset = [0.0, 0.0, 0.0]
        self.delay_s = 0.002
        self.late_for = 0
        self.frozen_for = 0
        self.frozen_pose = None
        self.sent = []  # payloads already sent (for replays)

    def happens(self, event):
        return self.rng.random() < self.probs.get(event, 0.0)

    def next(self, now_s):
        """The item to put in the slot this tick (``(sample, arrival_s)``), or None."""
        rng = self.rng
        self.clock_s += 1.0 / RATE_HZ
        for i in range(3):
            self.p[i] += self.v[i] / RATE_HZ
        if self.happens("gap"):
            return None
        if self.happens("late"):
            self.late_for = rng.randrange(10, 80)
            self.late_extra_s = rng.choice([0.02, 0.07, 0.3])
        delay = self.delay_s + rng.random() * 0.001
        if self.late_for:
            self.late_for -= 1
            delay += self.late_extra_s
        recv = now_s + delay
        if self.happens("repeat") and self.sent:
            return (_Sample(self.sent[-1]), recv)
        if self.happens("replay") and len(self.sent) > 2:
            return (_Sample(rng.choice(self.sent[:-1])), recv)
        if self.happens("jump"):
            self.offset = [rng.uniform(-2, 2), rng.uniform(-2, 2), 0.0]
        if self.happens("restart_clock"):
            self.clock_s -= rng.uniform(1.0, 50.0)
        stamp = self.clock_s
        if self.happens("backwards"):
            stamp -= rng.uniform(0.001, 0.2)
        if self.happens("ahead"):
            stamp += rng.uniform(0.4, 3.0)
        p = [a + b + rng.gauss(0, 0.001) for a, b in zip(self.p, self.offset, strict=True)]
        q = unit_q(rng)
        if self.happens("spike"):
            p = [x + rng.uniform(0.2, 1.5) for x in p]
        if self.happens("outside"):
            p[rng.randrange(3)] = rng.choice([-1, 1]) * rng.uniform(25, 1e6)
        if self.happens("slight_q"):
            s = 1.0 + rng.uniform(-0.02, 0.02)
            q = tuple(x * s for x in q)
        if self.happens("freeze"):
            self.frozen_for = rng.randrange(20, 60)
            self.frozen_pose = (p, q)
        if self.frozen_for:
            self.frozen_for -= 1
            p, q = self.frozen_pose
        data = payload(stamp, p, q, big_endian=self.happens("big_endian"))
        self.sent.append(data)
        if self.happens("malformed"):
            return (malformed(rng, data), recv)
        return (_Sample(data), recv)


def run_stream(cfg, seed, probs):
    rng = random.Random(seed)
    commanding = rng.random() < 0.5
    loops = [make_loop(cfg, "c", commanding=commanding), make_loop(cfg, "python", commanding=commanding)]
    loops.append(make_loop(cfg, "python", commanding=commanding, shortcut=False))
    if rng.random() < 0.7:
        for lp in loops:
            lp.link = _Link()
    own = Body(rng, probs, speed_m_s=1.0, base_z_m=1.0)
    target = Body(rng, probs, speed_m_s=0.5, base_z_m=0.0)
    airborne_flip = rng.random() * 0.05
    airborne = rng.random() < 0.5
    att_every = rng.randrange(1, 4)
    now = 50.0
    for tick in range(rng.randrange(40, 160)):
        now += 1.0 / RATE_HZ
        if rng.random() < airborne_flip:
            airborne = not airborne
        items = (own.next(now), target.next(now))
        if tick % att_every == 0:
            att = (unit_q(rng, 0.05 if rng.random() < 0.9 else 0.5), now)
            vel = ((rng.gauss(0, 0.5), rng.gauss(0, 0.5), 0.0), now)
        for lp in loops:
            for inp, item in zip((lp._own, lp._target), items, strict=True):
                if item is not None:
                    inp.slot.box.append(item)
            if lp.link is not None:
                lp.link.telemetry.attitude, lp.link.telemetry.velocity = att, vel
            recv = lp._poll_self_mocap(airborne)
            lp._poll_target_mocap()
            lp._judge_mocap(now, recv, airborne, airborne)
            lp._recv = recv
        assert loops[0]._recv == loops[1]._recv, (seed, tick)
        assert state(loops[0]) == state(loops[1]), (seed, tick)
        assert flat(judged(loops[2])) == flat(judged(loops[1])), (seed, tick)
    return loops


@pytest.mark.parametrize("case", sorted(CASES))
def test_compiled_poll_equals_the_pure_one(cfgs, case):
    probs = CASES[case]
    took = renewed = 0
    seen: set[str] = set()
    for n in range(STREAMS):
        cfg = cfgs[("default", "small_window", "quick_reset")[n % 3]]
        loops = run_stream(cfg, zlib.crc32(f"{case}:{n}".encode()), probs)
        took += loops[0].self_track.samples
        renewed += any("new track" in r for r in loops[0]._reports_seen)
        renewed += bool(loops[0]._pending_accept)
        seen.update(k.partition(":")[2] for k in loops[0]._drops.snapshot())
        seen.update("late" for r in loops[0]._reports_seen if "late by" in r)
    assert took > 0  # the streams were taken, not all refused
    assert EXPECT[case] <= seen, seen  # and the case made what it is named after
    if case == "breaks_and_reestablish":
        assert renewed > 0  # and some tracks were re-established


def test_the_usual_stream_is_taken_by_the_compiled_poll(cfgs, monkeypatch):
    """In-order samples never go to the pure path (its decode is not called)."""
    from flightd.vehicle import inputs

    loop = make_loop(cfgs["default"], "c", commanding=False)
    calls = []
    monkeypatch.setattr(inputs, "decode_pose_values", lambda b: calls.append(b))
    body = Body(random.Random(3), {}, speed_m_s=1.0, base_z_m=1.0)
    now = 10.0
    for _ in range(100):
        now += 0.01
        loop._own.slot.box.append(body.next(now))
        assert loop._poll_self_mocap(False) is not None
    assert calls == [] and loop.self_track.samples == 100 and loop.own_health.gate.accepted == 100


def test_mocap_choice(cfgs, monkeypatch):
    assert make_loop(cfgs["default"], "c", commanding=False).mocap_poll == "c"
    assert make_loop(cfgs["default"], "python", commanding=False).mocap_poll == "python"
    monkeypatch.setenv(cl_mod.PURE_MOCAP_ENV, "1")
    assert make_loop(cfgs["default"], "auto", commanding=False).mocap_poll == "python"
    monkeypatch.delenv(cl_mod.PURE_MOCAP_ENV)
    assert make_loop(cfgs["default"], "auto", commanding=False).mocap_poll == "c"
    with pytest.raises(ValueError, match="mocap must be"):
        make_loop(cfgs["default"], "fast", commanding=False)


def test_compiled_tilt_equals_the_pure_one():
    """The cross-check's tilt in C against mocap_health.tilt_between_deg, bit for bit."""
    from flightd.io import _mocap_c
    from flightd.vehicle.mocap_health import tilt_between_deg

    rng = random.Random(11)
    for _ in range(20000):
        a = unit_q(rng, rng.choice([1e-9, 1e-4, 0.05, 0.5, 3.0]))
        b = rng.choice([a, tuple(-x for x in a), unit_q(rng, rng.choice([1e-9, 0.05, 0.5, 3.0]))])
        c, p = _mocap_c.tilt_deg(a, b), tilt_between_deg(a, b)
        assert struct.pack("<d", c) == struct.pack("<d", p), (a, b, c, p)
    assert _mocap_c.tilt_deg((1.0, 0.0, 0.0), a) is None  # not a quaternion: the pure code's to judge


_GOOD = payload(1000.25, (1.0, 2.0, 1.5), (1.0, 0.0, 0.0, 0.0))


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    data=st.one_of(
        st.binary(max_size=200),
        st.builds(
            lambda at, new: _GOOD[:at] + new + _GOOD[at + len(new) :],
            st.integers(0, len(_GOOD)),
            st.binary(min_size=1, max_size=12),
        ),
        st.builds(lambda n: _GOOD[:n], st.integers(0, len(_GOOD))),
        st.builds(lambda tail: _GOOD + tail, st.binary(max_size=16)),
    ),
    first=st.booleans(),
)
def test_any_payload_gives_what_the_pure_poll_gives(cfgs, data, first):
    """Arbitrary bytes, and a good payload cut, extended or overwritten: the same drop reason and
    sentence, the same state (after a good sample first, or as the first of the stream)."""
    loops = [make_loop(cfgs["default"], m, commanding=False) for m in ("c", "python")]
    out = []
    for lp in loops:
        if first:
            lp._own.slot.box.append((_Sample(payload(1000.24, (1.0, 2.0, 1.5), (1.0, 0.0, 0.0, 0.0))), 5.0))
            lp._poll_self_mocap(False)
        lp._own.slot.box.append((_Sample(data), 5.01))
        out.append(lp._poll_self_mocap(False))
    assert out[0] == out[1]
    assert state(loops[0]) == state(loops[1])
