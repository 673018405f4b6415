"""The plausibility gates (flightd.io.plausibility): physically impossible poses and peer states
that claim another vehicle's id are refused with a reason, plausible ones always pass. Pure
tests of the gates, and one over the network: a real ``flightd run`` on a real Zenoh session
counts each impossible sample it receives by key and reason."""

from __future__ import annotations

import itertools
import math
import queue
import struct
import sys
import threading
import time

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flightd.io import plausibility as pl
from flightd.io import wire
from flightd.io.cdr import encode_raw, split_stamp
from sim.scenario.stack import spawn_logged, stop_proc
from tests.helpers import free_tcp_port, free_udp_port, wait_until, zenoh_endpoint, zenoh_peer_config

ARENA = ((-10.0, -10.0, -1.0), (10.0, 10.0, 6.0))
Q1 = (1.0, 0.0, 0.0, 0.0)


def gate(**kw) -> pl.PoseGate:
    args = {"max_speed_m_s": 5.0, "arena_min_m": ARENA[0], "arena_max_m": ARENA[1]}
    args.update(kw)
    return pl.PoseGate(**args)


def feed(g: pl.PoseGate, samples) -> list[str]:
    return [g.check(t, p, q, r) for t, p, q, r in samples]


def stream(n: int, rate_hz: float = 100.0, v=(1.0, 0.0, 0.0), p0=(0.0, 0.0, 1.0), t0: float = 100.0):
    """A body flying at constant velocity ``v`` (m/s), sampled at ``rate_hz``; recv = stamp - 50."""
    out = []
    for i in range(n):
        t = t0 + i / rate_hz
        out.append((t, tuple(p0[k] + v[k] * (t - t0) for k in range(3)), Q1, t - 50.0))
    return out


def test_a_plausible_stream_passes_and_is_counted():
    g = gate()
    assert feed(g, stream(200)) == [""] * 200
    assert g.accepted == 200 and sum(g.rejected.values()) == 0 and g.detail == ""


@pytest.mark.parametrize(
    ("sample", "code"),
    [
        ((math.nan, (0, 0, 1), Q1, 0.0), pl.REJECT_NON_FINITE),
        ((1.0, (0, math.inf, 1), Q1, 0.0), pl.REJECT_NON_FINITE),
        ((1.0, (0, 0, 1), (math.nan, 0, 0, 0), 0.0), pl.REJECT_NON_FINITE),
        ((1.0, (0, 0, 1), Q1, math.nan), pl.REJECT_NON_FINITE),
        ((1.0, (0, 0), Q1, 0.0), pl.REJECT_NON_FINITE),
        ((1.0, ("x", 0, 1), Q1, 0.0), pl.REJECT_NON_FINITE),
        ((1.0, (0, 0, 1), (2.0, 0, 0, 0), 0.0), pl.REJECT_QUATERNION),
        ((1.0, (0, 0, 1), (0.0, 0, 0, 0), 0.0), pl.REJECT_QUATERNION),
        ((1.0, (10.5, 0, 1), Q1, 0.0), pl.REJECT_OUTSIDE_ARENA),
        ((1.0, (0, 0, -1.2), Q1, 0.0), pl.REJECT_OUTSIDE_ARENA),
        ((1.0, (0, 0, 1e300), Q1, 0.0), pl.REJECT_OUTSIDE_ARENA),
    ],
)
def test_impossible_values_are_refused_even_as_first_sample(sample, code):
    g = gate()
    assert g.check(*sample) == code
    assert g.rejected[code] == 1 and g.accepted == 0 and g.detail
    assert g.last_stamp_s is None


def test_the_arena_corners_are_inside():
    g = gate()
    assert g.check(1.0, ARENA[0], Q1, 0.0) == ""
    assert g.check(11.0, ARENA[1], Q1, 10.0) == ""


def test_too_fast_is_refused_and_a_one_frame_spike_is_bridged():
    g = gate()
    s = stream(10)
    feed(g, s[:5])
    t, p, q, r = s[5]
    assert g.check(t, (p[0] + 2.0, p[1], p[2]), q, r) == pl.REJECT_TOO_FAST
    assert "m/s" in g.detail and g.jumped
    # the true track goes on: accepted, the latch clears
    assert feed(g, s[6:]) == [""] * 4
    assert not g.jumped


def test_a_persistent_jump_is_never_resynced_silently():
    g = gate(bridge_s=0.1)
    s = stream(100)
    feed(g, s[:10])
    jumped = [(t, (p[0] + 2.0, p[1], p[2]), q, r) for t, p, q, r in s[10:]]
    codes = feed(g, jumped)
    # too fast while a spike could still be bridged, a jump after: never accepted, however long
    assert set(codes[:10]) == {pl.REJECT_TOO_FAST}
    assert set(codes[11:]) == {pl.REJECT_JUMP}
    assert g.accepted == 10 and g.jumped
    # the caller decides: reset starts the track from the new position
    g.reset()
    t, p, q, r = jumped[-1]
    assert g.check(t + 0.01, (p[0] + 0.01, p[1], p[2]), q, r + 0.01) == ""


def test_a_dropout_without_a_spike_resumes():
    """A gap is not a jump: the sample after it may be as far as the speed limit allows."""
    g = gate()
    s = stream(300)
    feed(g, s[:10])
    assert feed(g, s[200:]) == [""] * 100


def test_stamps_backwards_conflicting_and_ahead():
    g = gate(max_stamp_lead_s=0.5)
    s = stream(20)
    feed(g, s[:10])
    t, p, q, r = s[5]
    assert g.check(t, (p[0] + 0.001, p[1], p[2]), q, r + 1.0) == pl.REJECT_BACKWARDS
    t, p, q, r = s[9]
    assert g.check(t, (p[0] + 0.001, p[1], p[2]), q, r) == pl.REJECT_CONFLICT
    # a stamp 1000 s ahead of the receive clock would make every true sample after it "older"
    t, p, q, r = s[10]
    assert g.check(t + 1000.0, p, q, r) == pl.REJECT_AHEAD
    assert feed(g, s[10:]) == [""] * 10


def test_repeat_and_replay():
    g = gate()
    s = stream(50)
    feed(g, s[:20])
    assert g.check(*s[19]) == pl.REJECT_REPEAT
    for old in s[:19]:
        assert g.check(*old) == pl.REJECT_REPLAY
    # a reset does not forget what was seen: a replay cannot force its way back in
    g.reset()
    assert g.check(*s[3]) == pl.REJECT_REPLAY
    assert g.rejected[pl.REJECT_REPLAY] == 20 and g.rejected[pl.REJECT_REPEAT] == 1


def test_replay_memory_is_bounded():
    g = gate(replay_window=8)
    s = stream(30)
    feed(g, s)
    assert len(g._seen) == 8
    assert g.check(*s[25]) == pl.REJECT_REPLAY
    assert g.check(*s[5]) == pl.REJECT_BACKWARDS  # older than the window: still refused


@pytest.mark.parametrize(
    "kw",
    [
        {"max_speed_m_s": 0.0},
        {"max_speed_m_s": math.nan},
        {"arena_min_m": (0, 0, 0), "arena_max_m": (0, 1, 1)},
        {"arena_min_m": (0, 0)},
        {"arena_max_m": (1, 1, math.inf)},
        {"position_noise_m": -0.1},
        {"bridge_s": 0.0},
        {"max_stamp_lead_s": math.inf},
        {"replay_window": 0},
        {"replay_window": True},
        {"quat_norm_tol": -1.0},
    ],
)
def test_nonsense_limits_are_refused(kw):
    with pytest.raises(ValueError):
        gate(**kw)


finite = st.floats(-1e6, 1e6, allow_nan=False)
number = st.one_of(finite, st.sampled_from([math.nan, math.inf, -math.inf, 0.0, -0.0, 1e308]))
vec3 = st.tuples(number, number, number)
quat = st.one_of(
    st.just(Q1), st.tuples(number, number, number, number), st.sampled_from([(0.0, 0.0, 0.0, 1.0)])
)
sample = st.tuples(st.one_of(st.floats(0, 200), number), vec3, quat, st.floats(0, 200))


@settings(derandomize=True, max_examples=150, deadline=None)
@given(st.lists(st.one_of(sample, st.sampled_from(stream(20))), max_size=40))
def test_whatever_comes_only_plausible_samples_are_accepted(samples):
    g = gate()
    accepted = []
    for t, p, q, r in samples:
        code = g.check(t, p, q, r)
        assert code in ("", *pl.POSE_REASONS)
        assert bool(code) == bool(g.detail)
        if not code:
            accepted.append((t, p, r))
    assert g.accepted == len(accepted)
    assert sum(g.rejected.values()) == len(samples) - len(accepted)
    for t, p, _ in accepted:
        assert all(math.isfinite(x) for x in (t, *p))
        assert all(lo <= x <= hi for lo, x, hi in zip(ARENA[0], p, ARENA[1], strict=True))
    for (t0, p0, r0), (t1, p1, r1) in itertools.pairwise(accepted):
        assert t1 > t0
        assert math.dist(p0, p1) <= 5.0 * (t1 - t0) + 0.01 + 1e-9
        assert (t1 - t0) - (r1 - r0) <= 0.5 + 1e-9


@settings(derandomize=True, max_examples=100, deadline=None)
@given(
    st.lists(
        st.tuples(st.floats(0.002, 0.5), st.tuples(*[st.floats(-1.0, 1.0)] * 3)), min_size=2, max_size=80
    )
)
def test_any_trajectory_within_the_limits_passes(steps):
    """Random walks at up to 0.9 of the speed limit, any sample spacing: every sample accepted."""
    g = gate()
    t, p = 10.0, [0.0, 0.0, 2.0]
    assert g.check(t, p, Q1, t) == ""
    for dt, d in steps:
        n = math.sqrt(sum(x * x for x in d)) or 1.0
        step = [0.9 * 5.0 * dt * x / max(n, 1.0) for x in d]
        p = [min(max(p[k] + step[k], ARENA[0][k]), ARENA[1][k]) for k in range(3)]
        t += dt
        assert g.check(t, p, Q1, t) == "", g.detail


# --- peers --------------------------------------------------------------------------------------


def peers(own: int = 1) -> pl.PeerStateGate:
    return pl.PeerStateGate(own, max_speed_m_s=5.0, arena_min_m=ARENA[0], arena_max_m=ARENA[1])


def test_a_state_claiming_another_vehicles_id_is_refused():
    g = peers()
    assert g.check(2, 3, 100.0, (0, 0, 1), Q1, 50.0) == pl.REJECT_ID_MISMATCH
    assert "vehicle 3" in g.detail and "vehicle 2" in g.detail
    assert g.check(2, 2, 100.0, (0, 0, 1), Q1, 50.0) == ""
    assert g.rejected[pl.REJECT_ID_MISMATCH] == 1


def test_own_echo_is_recognised_and_an_impostor_is_not():
    g = peers(own=1)
    g.published(1000.25)
    assert g.check(1, 1, 1000.25, (0, 0, 1), Q1, 5.0) == pl.OWN_ECHO
    assert g.check(1, 1, 1000.30, (0, 0, 1), Q1, 5.0) == pl.REJECT_IMPOSTOR
    assert g.rejected[pl.REJECT_IMPOSTOR] == 1


def test_a_second_publisher_on_a_peers_key_is_caught():
    """Two streams on flightd/2/state (the true peer and an impostor elsewhere): their stamps
    interleave and their positions disagree, so the impostor's samples are refused."""
    g = peers()
    true = stream(40, rate_hz=20.0, p0=(0.0, 0.0, 1.0))
    fake = [(t + 0.001, (p[0] + 5.0, p[1], p[2]), q, r + 0.001) for t, p, q, r in true]
    codes = []
    for a, b in zip(true, fake, strict=True):
        codes.append(g.check(2, 2, *a))
        codes.append(g.check(2, 2, *b))
    assert all(c == "" for c in codes[::2])
    assert all(c in (pl.REJECT_TOO_FAST, pl.REJECT_JUMP) for c in codes[1::2])
    assert g.gates[2].accepted >= 1


def test_peer_gate_checks_its_limits_at_construction():
    with pytest.raises(ValueError):
        pl.PeerStateGate(1, max_speed_m_s=-1.0, arena_min_m=ARENA[0], arena_max_m=ARENA[1])


# --- per source ---------------------------------------------------------------------------------


def test_stamps_are_judged_per_source():
    """Each source has its own gate: a peer whose clock runs behind another's is not 'backwards',
    and a stamp going backwards on one peer's stream does not touch the other's."""
    g = peers(own=1)
    assert g.check(2, 2, 500.0, (0, 0, 1), Q1, 10.0) == ""
    assert g.check(3, 3, 100.0, (2, 0, 1), Q1, 10.0) == ""  # 400 s behind peer 2: its own clock
    assert g.check(2, 2, 499.9, (0, 0, 1.001), Q1, 10.05) == pl.REJECT_BACKWARDS
    assert g.check(3, 3, 100.05, (2, 0, 1.001), Q1, 10.05) == ""
    assert g.gates[2].rejected[pl.REJECT_BACKWARDS] == 1
    assert g.gates[3].rejected[pl.REJECT_BACKWARDS] == 0


# --- over the network: a real daemon, real Zenoh sessions ---------------------------------------

OWN_KEY = "mocap/uav1/pose"
TARGET_KEY = "mocap/target/pose"
SELF_KEY = wire.state_key(1)
PEER_KEY = wire.state_key(2)


class _Streams(threading.Thread):
    """Publishes plausible own and target mocap at 50 Hz (stamps from this machine's clock, a
    few millimetres of motion) until stopped. :meth:`inject` queues a payload built from the
    last good sample of a key; it goes out instead of that key's next frame, and the key then
    pauses for two frames, so the daemon judges it before a good sample replaces it in its
    latest-value slot."""

    PERIOD_S = 0.02

    def __init__(self, bus):
        super().__init__(name="streams", daemon=True)
        self.pubs = {OWN_KEY: bus.publisher(OWN_KEY), TARGET_KEY: bus.publisher(TARGET_KEY)}
        self.base = {OWN_KEY: (1.5, 0.0, 0.0), TARGET_KEY: (0.0, 0.0, 0.0)}
        self.sent: dict[str, list[tuple[float, tuple, bytes]]] = {OWN_KEY: [], TARGET_KEY: []}
        self.queue: queue.Queue = queue.Queue()
        self.stop = threading.Event()
        self.error: BaseException | None = None

    def inject(self, key: str, build) -> None:
        """``build(history)`` → payload; ``history``: ``[(stamp_s, position_m, payload), ...]``
        of the good samples sent on ``key`` so far."""
        self.queue.put((key, build))

    def run(self) -> None:
        pause = dict.fromkeys(self.pubs, 0)
        n = 0
        try:
            while not self.stop.is_set():
                pending = {}
                while not self.queue.empty():
                    key, build = self.queue.get_nowait()
                    pending[key] = build
                now = time.time()
                for key, pub in self.pubs.items():
                    if key in pending:
                        pub.put(pending[key](self.sent[key]))
                        pause[key] = 2
                    elif pause[key]:
                        pause[key] -= 1
                    else:
                        x, y, z = self.base[key]
                        p = (
                            x + 0.002 * math.sin(n / 7),
                            y + 0.002 * math.cos(n / 5),
                            z + 0.001 * math.sin(n / 3),
                        )
                        payload = _raw(now, p)
                        pub.put(payload)
                        self.sent[key].append((now, p, payload))
                n += 1
                self.stop.wait(self.PERIOD_S)
        except BaseException as e:  # reported by the test, not lost in a thread
            self.error = e


def _raw(stamp_s: float, p, q_xyzw=(0.0, 0.0, 0.0, 1.0)) -> bytes:
    return encode_raw(*split_stamp(stamp_s), "world", p, q_xyzw)


def _nan_pose(stamp_s: float, p) -> bytes:
    """A PoseStamped with a NaN in its position (encode_raw refuses to write one)."""
    good = bytearray(_raw(stamp_s, (0.125, 0.0, 0.0)))
    at = bytes(good).index(struct.pack("<d", 0.125))
    good[at : at + 8] = struct.pack("<d", math.nan)
    return bytes(good)


def _peer_state(vehicle_id: int, stamp_s: float, p) -> bytes:
    return wire.encode_state(
        wire.VehicleState(
            vehicle_id=vehicle_id,
            stamp_s=stamp_s,
            mission_state="track",
            position_m=list(p),
            velocity_m_s=[0.0, 0.0, 0.0],
            q=list(Q1),
            in_air=True,
            healthy=True,  # an unhealthy peer's motion is not judged (its placeholder position)
        )
    )


@pytest.mark.fullstack
def test_a_daemon_refuses_and_counts_impossible_data_arriving_over_zenoh(tmp_path):
    """A real ``flightd run`` (no autopilot needed: the inputs are judged from the start) on a
    real Zenoh session; this test is the mocap system and a peer on another session. Each
    impossible sample is counted in the daemon's published ``drops`` under its key and reason,
    and the plausible streams around them are still accepted."""
    import yaml

    from flightd.io.bus import Bus

    test_port, daemon_port = free_tcp_port(), free_tcp_port()
    cfg = {
        "vehicle": {
            "id": 1,
            "mavlink_url": f"udpin://127.0.0.1:{free_udp_port()}",
            "hover_thrust_norm": 0.49,
            "connect_timeout_s": 120.0,
        },
        "zenoh": {
            "mode": "peer",
            "listen": [zenoh_endpoint(daemon_port)],
            "connect": [zenoh_endpoint(test_port)],
            "multicast": False,
        },
        "peers": [2],
        "formation": {"slots": 2, "slot": 0},
        # a stream thread of this test held up by a loaded machine must not look like a jump
        "mocap": {"jump_bridge_s": 0.5},
        "log": {"dir": str(tmp_path / "log")},
    }
    path = tmp_path / "uav1.yaml"
    path.write_text(yaml.safe_dump(cfg))
    bus = Bus.open(zenoh_peer_config(test_port))
    proc = None
    streams = _Streams(bus)
    try:
        states = bus.subscribe_latest(wire.state_key_expr())
        proc = spawn_logged(
            "daemon1", [sys.executable, "-m", "flightd.cli", "run", "--config", str(path)], str(tmp_path)
        )

        def state():
            assert proc.alive(), f"daemon exited {proc.popen.returncode}: {proc.text()[-3000:]}"
            got = states.latest(wire.state_key(1))
            return None if got is None else wire.decode_state(got[1])

        def drops():
            st = state()
            return {} if st is None else st.drops

        def wait_count(key_reason: str) -> dict:
            wait_until(lambda: drops().get(key_reason, 0) >= 1, 20.0, 0.05, f"{key_reason} counted")
            return drops()

        def send_until(send, key_reason: str) -> dict:
            """``send()`` every 0.1 s until ``key_reason`` is counted: a latest-value input keeps
            only the newest payload, so a newer one may replace ours before it is judged."""

            def counted_else_send() -> bool:
                if drops().get(key_reason, 0) >= 1:
                    return True
                send()
                return False

            wait_until(counted_else_send, 20.0, 0.1, f"{key_reason} counted")
            return drops()

        wait_until(lambda: state() is not None, 60.0, 0.05, "the daemon's first state")
        streams.start()
        # the good streams are taken: own mocap fresh in the daemon's eyes, nothing dropped
        wait_until(lambda: len(streams.sent[OWN_KEY]) >= 50, 10.0, 0.02, "1 s of good mocap sent")
        assert not any(k.startswith(("mocap/", "flightd/")) for k in drops()), drops()

        # stamps backwards on the target's stream: counted for the target only
        streams.inject(TARGET_KEY, lambda h: _raw(h[-1][0] - 0.05, (0.001, 0.0, 0.0)))
        d = wait_count(f"{TARGET_KEY}:backwards")
        assert d.get(f"{OWN_KEY}:backwards", 0) == 0, d

        # own mocap: faster than the speed limit (a 2 m step in one frame) ...
        streams.inject(OWN_KEY, lambda h: _raw(time.time(), (h[-1][1][0] + 2.0, 0.0, 0.0)))
        wait_count(f"{OWN_KEY}:too_fast")
        # ... a stamp older than the last one, with a new pose ...
        streams.inject(OWN_KEY, lambda h: _raw(h[-1][0] - 0.05, (1.5005, 0.0005, 0.0)))
        wait_count(f"{OWN_KEY}:backwards")
        # ... a replay: a bit-identical copy of a sample accepted a moment ago ...
        send_until(lambda: streams.inject(OWN_KEY, lambda h: h[-5][2]), f"{OWN_KEY}:replay")
        # ... outside the arena ...
        streams.inject(OWN_KEY, lambda h: _raw(time.time(), (500.0, 0.0, 1.0)))
        wait_count(f"{OWN_KEY}:outside_arena")
        # ... and NaN, which the decoder already refuses (a PoseStamped never carries one)
        streams.inject(OWN_KEY, lambda h: _nan_pose(time.time(), h[-1][1]))
        wait_count(f"{OWN_KEY}:decode")
        assert "not finite" in proc.text(), proc.text()[-3000:]

        # peers: the state of vehicle 3 on vehicle 2's key, and one claiming our own id (the
        # daemon's own states share that key: repeated until one is judged)
        peer2 = bus.publisher(wire.state_key(2))
        own_key_pub = bus.publisher(wire.state_key(1))
        send_until(
            lambda: peer2.put(_peer_state(3, time.time(), (-1.5, 0.0, 1.5))), f"{PEER_KEY}:id_mismatch"
        )
        send_until(
            lambda: own_key_pub.put(_peer_state(1, time.time(), (1.5, 0.0, 1.5))), f"{SELF_KEY}:impostor"
        )
        # and a peer's stamps going backwards on its own stream: a good state, then one stamped
        # a second before it, in turn
        turn = itertools.count()

        def peer_good_then_backwards():
            t = time.time()
            if next(turn) % 2 == 0:
                peer2.put(_peer_state(2, t, (-1.5, 0.0, 1.5)))
            else:
                peer2.put(_peer_state(2, t - 1.0, (-1.5, 0.001, 1.5)))

        d = send_until(peer_good_then_backwards, f"{PEER_KEY}:backwards")
        assert d.get(f"{PEER_KEY}:id_mismatch", 0) >= 1 and d.get(f"{OWN_KEY}:replay", 0) >= 1, d

        # through all of it the plausible streams kept being accepted
        n_own = len(streams.sent[OWN_KEY])
        wait_until(lambda: len(streams.sent[OWN_KEY]) >= n_own + 25, 5.0, 0.02, "more good mocap")
        st = state()
        assert st.position_m[0] == pytest.approx(1.5, abs=0.01), st.position_m
        assert streams.error is None, streams.error
        print("drops", d)
    finally:
        streams.stop.set()
        if streams.is_alive():
            streams.join(5.0)
        if proc is not None:
            stop_proc(proc, 20.0)
        bus.close()


def test_finite_check_is_exact_on_overflow_and_at_every_position():
    """The gate checks finiteness with one sum first: values whose sum overflows are still
    finite (judged on), and a NaN or an infinity anywhere is refused as non-finite."""
    g = pl.PoseGate(5.0, (-1e308, -1e308, -1e308), (1e308, 1e308, 1e308))
    assert g.check(1e308, (1e308, 1e308, 0.0), Q1, 1e308) == ""  # the sum is inf, every value finite
    good = [1.0, 0.0, 0.0, 1.0, *Q1, 0.0]
    for i in range(len(good)):
        for bad in (math.nan, math.inf, -math.inf):
            v = list(good)
            v[i] = bad
            g = gate()
            assert g.check(v[0], v[1:4], v[4:8], v[8]) == pl.REJECT_NON_FINITE, (i, bad)
