"""The plausibility gates (flightd.io.plausibility): physically impossible poses and peer states
that claim another vehicle's id are refused with a reason, plausible ones always pass."""

from __future__ import annotations

import itertools
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flightd.io import plausibility as pl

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
