"""The phase-locked control schedule, driven with made-up arrival times (no threads)."""

from __future__ import annotations

import numpy as np
import pytest

from flightd.vehicle.schedule import ADAPT_MIN, MocapLockedSchedule

P = 0.01  # 100 Hz control


def fly(sched, arrivals, ticks, wake_s=5e-5):
    """Play the control thread's part: tick at the first arrival inside the window (not before
    the schedule's earliest instant), else at its close. ``arrivals`` sorted (s). Returns tick
    times and each tick's latency (tick minus the arrival of the newest sample taken, None if
    none was new)."""
    arrivals = np.asarray(arrivals)
    taken = -1
    t_ticks, lat = [], []
    for _ in range(ticks):
        open_s, close_s = sched.window()
        i = np.searchsorted(arrivals, open_s)  # first sample at/after open
        if i < len(arrivals) and arrivals[i] <= close_s:
            t = max(arrivals[i] + wake_s, sched.earliest_s())
        else:
            t = close_s
        newest = np.searchsorted(arrivals, t, side="right") - 1
        arrival = arrivals[newest] if newest > taken else None
        taken = max(taken, newest)
        t_ticks.append(t)
        lat.append(None if arrival is None else t - arrival)
        sched.after_tick(t, arrival)
    return np.array(t_ticks), lat


def jitter(t_ticks):
    return np.abs(np.diff(t_ticks) - P)


def test_locks_on_a_stream_at_the_control_rate_from_any_start_phase():
    rng = np.random.default_rng(4)
    for phase in np.linspace(0.0, P, 7, endpoint=False):
        arrivals = phase + P * np.arange(1200) + rng.normal(0, 2e-4, 1200)
        s = MocapLockedSchedule(P, 0.0015)
        s.start(0.0)
        t, lat = fly(s, np.sort(arrivals), 1000)
        assert s.locked
        settled = [x for x in lat[100:] if x is not None]
        # after acquisition every tick takes the sample that just arrived
        assert len(settled) == 900 and max(settled) < 1e-3
        assert np.percentile(jitter(t[100:]), 99) < 1.5e-3


def test_a_late_sample_moves_the_period_by_at_most_the_window():
    arrivals = list(0.003 + P * np.arange(600))
    arrivals[300] += 0.004  # 4 ms late: outside the window
    del arrivals[400]  # and one lost
    s = MocapLockedSchedule(P, 0.0015)
    s.start(0.0, arrivals[0])
    t, _ = fly(s, arrivals, 580)
    j = jitter(t[50:])
    assert j.max() <= 0.0015 + s.max_correction_s + 1e-9  # window plus one bounded correction
    assert s.misses >= 2 and s.locked


def test_stream_at_twice_the_control_rate_locks_too():
    arrivals = 0.0042 + 0.5 * P * np.arange(2400)
    s = MocapLockedSchedule(P, 0.0015)
    s.start(0.0)
    _, lat = fly(s, arrivals, 1000)
    assert s.locked
    assert max(x for x in lat[100:] if x is not None) < 1e-3


def test_unrelated_rate_degrades_to_a_timer_within_the_window():
    arrivals = 0.001 + np.arange(1500) / 120.0  # 120 Hz mocap, 100 Hz loop
    s = MocapLockedSchedule(P, 0.0015)
    s.start(0.0)
    t, _ = fly(s, arrivals, 1000)
    assert not s.locked
    assert jitter(t).max() <= 2 * 0.0015 + s.max_correction_s + 1e-9
    assert abs(np.mean(np.diff(t)) - P) < 1e-5  # no drift: still a 100 Hz loop


def test_stall_skips_whole_periods_keeping_phase():
    s = MocapLockedSchedule(P, 0.0015)
    s.start(0.0, 0.0)
    due = s.due_s
    s.after_tick(due + 0.0555, due)  # a 55 ms stall inside the tick
    assert s.skipped_periods == 5
    assert (s.due_s - due) % P == pytest.approx(0.0, abs=1e-9) or (s.due_s - due) % P == pytest.approx(P)
    assert s.window()[1] > due + 0.0555


def test_hold_narrows_the_ticks_to_between_hold_and_the_window_close():
    """Arrivals skewed late, as a loaded machine delivers them: most near the fastest, a tail up
    to 2 ms behind. Without a hold, ticks follow every arrival in the window; with one, an early
    sample waits for the hold, so the period deviates by at most the window minus the hold (plus
    the phase's bounded corrections), and a taken sample waits at most the window plus the hold."""
    rng = np.random.default_rng(7)
    n = 3000
    arrivals = np.sort(0.004 + P * np.arange(n) + rng.exponential(4e-4, n).clip(0, 0.002))
    spans = {}
    for hold in (-0.0015, 0.0, 0.00075, 0.0015):
        s = MocapLockedSchedule(P, 0.0015, hold_s=hold)
        s.start(0.0, arrivals[0])
        t, lat = fly(s, arrivals, n - 100)
        j = jitter(t[200:])
        assert s.locked
        slack = 5e-5 + 2 * s.max_correction_s + 1e-9  # the wake-up, the phase's own moves
        assert j.max() <= 0.0015 - hold + slack
        taken = [x for x in lat[200:] if x is not None]
        # a sample arrives no earlier than the window's open and waits at most for the hold
        assert max(taken) <= hold + 0.0015 + slack
        spans[hold] = (np.percentile(j, 99), np.percentile(taken, 99))
    # the hold trades latency for regularity, monotonically
    holds = sorted(spans)
    jit = [spans[h][0] for h in holds]
    lat99 = [spans[h][1] for h in holds]
    assert jit == sorted(jit, reverse=True) and jit[-1] < 0.5 * jit[0]
    assert lat99 == sorted(lat99) and lat99[0] < lat99[-1]


def test_hold_outside_the_window_is_refused():
    for hold in (-0.002, 0.002, float("nan")):
        with pytest.raises(ValueError, match="hold_s"):
            MocapLockedSchedule(P, 0.0015, hold_s=hold)
    with pytest.raises(RuntimeError):
        MocapLockedSchedule(P).earliest_s()


@pytest.mark.parametrize(
    "kw, words",
    [
        ({"period_s": 0.0}, "period_s"),
        ({"period_s": float("nan")}, "period_s"),
        ({"window_s": 0.004}, "window_s"),
        ({"window_s": 0.0}, "window_s"),
        ({"gain": 0.0}, "gain"),
        ({"max_correction_s": 0.002}, "max_correction_s"),
    ],
)
def test_bad_parameters_are_named(kw, words):
    args = {"period_s": P, "window_s": 0.0015, **kw}
    period, window = args.pop("period_s"), args.pop("window_s")
    with pytest.raises(ValueError, match=words):
        MocapLockedSchedule(period, window, **args)


def test_window_before_start_is_an_error():
    with pytest.raises(RuntimeError):
        MocapLockedSchedule(P).window()


def test_smallest_configurable_window_is_accepted():
    """control.mocap_window_ms allows 0.2 ms: the correction bound then shrinks with it."""
    s = MocapLockedSchedule(P, 0.0002)
    assert s.max_correction_s == pytest.approx(0.0002)
    assert MocapLockedSchedule(P).max_correction_s == pytest.approx(0.00025)


def test_after_tick_slot_is_just_past_a_tick_and_never_in_the_arrival_window():
    s = MocapLockedSchedule(P, 0.0015, hold_s=0.001)
    arrivals = 0.0032 + P * np.arange(200)
    s.start(0.0)
    fly(s, arrivals, 150)
    assert s.locked
    margin, slack = 0.0015, 0.25 * P
    for t in np.linspace(1.0, 1.05, 37):
        slot = s.after_tick_slot_s(t, margin, slack)
        assert t - slack <= slot < t - slack + P + 1e-12
        # a slot sits margin past a tick's earliest firing: after the tick, away from the next
        # sample's window (which opens window_s before the next expected arrival)
        phase = (slot - (s.due_s + s.hold_s + margin)) % P
        assert min(phase, P - phase) < 1e-9
        next_open = slot - (s.hold_s + margin) + P - s.window_s
        assert next_open - slot > 0.005
    # work due every 4 periods lands on the same phase: its own period stays 4 periods
    t, slots = 2.0, []
    for _ in range(10):
        t = s.after_tick_slot_s(t, margin, slack)
        slots.append(t)
        t += 4 * P
    assert np.allclose(np.diff(slots), 4 * P)


def test_after_tick_slot_before_start_is_an_error():
    with pytest.raises(RuntimeError):
        MocapLockedSchedule(P, 0.0015).after_tick_slot_s(0.0, 0.001)


def wakeups(sched, arrival, sleep_first):
    """The control thread's wake-ups for one tick whose sample arrives at ``arrival`` (None:
    none in the window), sleeping to the hold first or waiting for the sample first; and when
    the tick fires. A sample before the window does not count (the wait waits on)."""
    open_s, close_s = sched.window()
    earliest = sched.earliest_s()
    inside = arrival is not None and open_s <= arrival <= close_s
    fire = max(earliest, arrival) if inside else close_s
    if sleep_first:
        n = 1 if inside and arrival <= earliest else 2
    else:
        n = 2 if inside and arrival < earliest else 1
    return n, fire


def test_sleep_first_before_any_history_as_the_loop_always_did():
    s = MocapLockedSchedule(P, 0.0015, hold_s=0.001)
    s.start(0.0)
    assert s.sleep_first


def test_sleep_first_follows_where_samples_fall_against_the_hold():
    rng = np.random.default_rng(11)
    for hold, spread, want in ((0.001, 2e-4, True), (-0.0015, 2e-4, False), (-0.0005, 2e-4, False)):
        s = MocapLockedSchedule(P, 0.0015, hold_s=hold)
        s.start(0.0, 0.0)
        for _ in range(300):
            arrival = s.due_s + rng.normal(0.0, spread)
            s.after_tick(max(arrival, s.earliest_s()), arrival)
        assert s.sleep_first is want, hold
        assert s._before_hold_n == sum(s._before_hold)  # the running count stays the count


def test_the_order_chosen_never_costs_more_wake_ups_and_fires_at_the_same_instant():
    """Arrivals skewed late (as a loaded machine delivers them), some lost: for each hold the
    order the schedule picks wakes at most as often as either fixed order over the run (up to
    the ticks it takes to learn), and the ticks fire exactly where the fixed orders fire."""
    rng = np.random.default_rng(3)
    n = 2000
    base = 0.004 + P * np.arange(n)
    for hold in (-0.0015, -0.0005, 0.0, 0.001, 0.0015):
        arrivals = base + rng.exponential(5e-4, n).clip(0, 0.002) - 3e-4
        lost = rng.random(n) < 0.02
        s = MocapLockedSchedule(P, 0.0015, hold_s=hold)
        s.start(0.0, arrivals[0])
        total = {"chosen": 0, True: 0, False: 0}
        for i in range(1, n):
            arrival = None if lost[i] else float(arrivals[i])
            n_sleep, fire = wakeups(s, arrival, True)
            n_wait, fire_wait = wakeups(s, arrival, False)
            assert fire == fire_wait
            total[True] += n_sleep
            total[False] += n_wait
            total["chosen"] += n_sleep if s.sleep_first else n_wait
            s.after_tick(fire, arrival if arrival is not None and arrival <= fire else None)
        assert total["chosen"] <= min(total[True], total[False]) + 50, (hold, total)


# ---- the adaptive hold (jitter_budget_s > 0) -----------------------------------------------

W, H = 0.0015, 0.001  # the default window and hold


def stream(rng, n, kind):
    """Made-up own-mocap arrivals at 100 Hz (s, sorted): ``tight`` a healthy wired link (most
    within 0.1 ms of the fastest, a short tail), ``spread`` a loaded machine or a busy Wi-Fi
    link (a tail over most of the window), ``uniform`` spread evenly over 2 ms."""
    base = 0.004 + P * np.arange(n)
    if kind == "tight":
        noise = rng.exponential(1e-4, n) + rng.normal(0.0, 3e-5, n)
    elif kind == "spread":
        noise = rng.exponential(6e-4, n) + rng.normal(0.0, 1e-4, n)
    else:
        noise = rng.uniform(0.0, 0.002, n)
    return np.sort(base + noise)


def adaptive(budget_s=0.0003, hold_s=H, **kw):
    return MocapLockedSchedule(P, W, hold_s=hold_s, jitter_budget_s=budget_s, **kw)


def fly_recording_holds(sched, arrivals, ticks):
    """:func:`fly`, recording the hold each tick used (before it moved for the next)."""
    holds = []
    orig = sched.after_tick

    def after_tick(t, arrival):
        holds.append(sched.hold_s)
        orig(t, arrival)

    sched.after_tick = after_tick
    t, lat = fly(sched, arrivals, ticks)
    return t, lat, np.array([*holds, sched.hold_s])


def in_window_quantile(sched, q=0.995):
    """The quantile of the in-window errors the schedule judges, the way it judges them."""
    errs = sched._adapt_errors.values()
    k = max(1, int(np.ceil((1 - q) * errs.size)))
    return np.sort(errs)[-k]


@pytest.mark.parametrize(
    "kind, budget_s",
    [("tight", 0.0003), ("tight", 0.0001), ("tight", 0.001), ("spread", 0.0003), ("uniform", 0.0003)],
)
def test_the_hold_settles_at_the_quantile_less_the_budget_within_its_bounds(kind, budget_s):
    rng = np.random.default_rng(11)
    n = 3000
    s = adaptive(budget_s)
    arrivals = stream(rng, n, kind)
    s.start(0.0, arrivals[0])
    fly(s, arrivals, n - 10)
    assert s.adaptive and s.locked
    want = min(H, max(-W, in_window_quantile(s) - budget_s))
    # within one recomputation's drift of the rule, never outside [-window, configured hold]
    assert -W <= s.hold_s <= H
    assert s.hold_s == pytest.approx(want, abs=1e-4), (kind, s.hold_s, want)


def test_tight_arrivals_shorten_the_hold_and_spread_ones_keep_the_configured_hold():
    rng = np.random.default_rng(12)
    n = 3000
    tight, spread = adaptive(), adaptive()
    for s, kind in ((tight, "tight"), (spread, "spread")):
        arrivals = stream(rng, n, kind)
        s.start(0.0, arrivals[0])
        fly(s, arrivals, n - 10)
    assert tight.hold_s < 0.5 * H
    assert spread.hold_s == pytest.approx(H)
    # the largest budget on a perfectly regular stream: the hold goes to the window's open
    s = adaptive(W)
    arrivals = 0.004 + P * np.arange(n)
    s.start(0.0, arrivals[0])
    fly(s, arrivals, n - 10)
    assert s.hold_s == pytest.approx(-W, abs=1e-9)


def test_the_hold_never_moves_more_than_the_slew_per_tick_and_never_leaves_its_bounds():
    """A stream that turns from tight to spread and back, with a stall and a burst of late
    samples in between: however the target jumps, one tick moves the hold by at most the slew."""
    rng = np.random.default_rng(13)
    n = 6000
    tight, spread = stream(rng, n, "tight"), stream(rng, n, "spread")
    arrivals = np.concatenate((tight[:2000], spread[2000:4000], tight[4000:]))
    arrivals[3000:3020] += 0.003  # 20 late, past the window
    arrivals = np.sort(np.delete(arrivals, np.arange(4500, 4600)))  # a 1 s stall
    for slew in (1e-5, 2e-6):
        s = adaptive(hold_slew_s=slew)
        s.start(0.0, arrivals[0])
        _, _, holds = fly_recording_holds(s, arrivals, n - 200)
        steps = np.abs(np.diff(holds))
        assert steps.max() <= slew + 1e-12
        assert holds.min() >= -W and holds.max() <= H
        assert holds.min() < 0.5 * H and holds[2500:3500].max() == pytest.approx(H)  # it did move


def test_before_enough_history_the_hold_is_the_configured_one():
    rng = np.random.default_rng(14)
    s = adaptive()
    arrivals = stream(rng, 400, "tight")
    s.start(0.0, arrivals[0])
    fly(s, arrivals, ADAPT_MIN - 1)
    assert s.hold_s == H and s.hold_target_s == H


def test_a_burst_of_late_samples_does_not_yank_the_hold():
    """Four late samples (still in the window) are few against the history: the hold stays
    near where the stream put it."""
    rng = np.random.default_rng(15)
    n = 3000
    arrivals = stream(rng, n, "tight")
    arrivals[2500:2504] += 0.0012
    s = adaptive()
    s.start(0.0, arrivals[0])
    _, _, holds = fly_recording_holds(s, arrivals, n - 10)
    settled = holds[2000:2500]
    assert np.ptp(settled) < 1e-4
    assert np.abs(holds[2500:] - settled.mean()).max() < 2e-4


@pytest.mark.parametrize("lost_every", [50, 100])
def test_ticks_without_a_sample_count_at_the_close(lost_every):
    """Lost samples: one in 100 or 50 is more than the half per cent the 99.5 % quantile
    allows, and each such tick fires at the window's close; so the hold rises to the configured
    one. One in 1000 is below it, and the hold stays short."""
    rng = np.random.default_rng(19)
    n = 4000
    arrivals = stream(rng, n, "tight")
    sparse = np.delete(arrivals, np.arange(500, n, 1000))
    lossy = np.delete(arrivals, np.arange(500, n, lost_every))
    few, many = adaptive(), adaptive()
    for s, arr in ((few, sparse), (many, lossy)):
        s.start(0.0, arr[0])
        fly(s, arr, n - 100)
    assert few.hold_s < 0.5 * H
    assert many.hold_s == pytest.approx(H) and many.misses >= (n - 600) // lost_every


def test_a_stall_raises_the_hold_by_the_slew_and_it_falls_back_once_the_history_turns_over():
    """A 3 s stall: every tick in it fires at the close, so the hold goes up to the configured
    one (by at most the slew per tick) and comes back once the stall has left the history."""
    rng = np.random.default_rng(15)
    n = 6000
    arrivals = stream(rng, n, "tight")
    arrivals = np.sort(np.delete(arrivals, np.arange(3000, 3300)))
    s = adaptive()
    s.start(0.0, arrivals[0])
    _, _, holds = fly_recording_holds(s, arrivals, n - 400)
    assert s.misses >= 290  # the stream did stall
    assert holds[2900] < 0.5 * H
    assert holds[3000:4000].max() == pytest.approx(H)
    assert np.abs(np.diff(holds)).max() <= s.hold_slew_s + 1e-12
    assert holds[-1] < 0.5 * H  # 1000 ticks later the stall is out of the history


def test_budget_zero_is_the_fixed_hold():
    """Budget 0: the schedule is today's, tick for tick, on any stream."""
    rng = np.random.default_rng(16)
    for kind in ("tight", "spread", "uniform"):
        arrivals = stream(rng, 2000, kind)
        fixed, zero = MocapLockedSchedule(P, W, hold_s=H), adaptive(0.0)
        assert not zero.adaptive
        runs = []
        for s in (fixed, zero):
            s.start(0.0, arrivals[0])
            runs.append(fly(s, arrivals, 1900))
        assert np.array_equal(runs[0][0], runs[1][0]) and runs[0][1] == runs[1][1]
        assert zero.hold_s == H


@pytest.mark.parametrize("kind", ["tight", "spread", "uniform"])
def test_the_arrivals_add_about_the_budget_to_the_period_deviation(kind):
    """Period deviation p99 over a synthetic stream: at most the budget plus the bounded phase
    corrections and the simulated wake-up, or what the fixed hold gives where it is larger;
    and on a tight stream the latency falls by about the hold given up."""
    rng = np.random.default_rng(17)
    n = 4000
    arrivals = stream(rng, n, kind)
    res = {}
    for budget in (0.0, 0.0003):
        s = adaptive(budget)
        s.start(0.0, arrivals[0])
        t, lat = fly(s, arrivals, n - 10)
        taken = np.array([x for x in lat[1000:] if x is not None])
        res[budget] = (np.percentile(jitter(t[1000:]), 99), np.percentile(taken, 99), np.median(taken))
    jit_fixed, jit = res[0.0][0], res[0.0003][0]
    slack = 5e-5 + 2 * 0.2 * res[0.0003][1] + 1e-5  # wake-up, corrections, slew
    assert jit <= max(0.0003 + slack, jit_fixed + 1e-5), (kind, res)
    assert res[0.0003][1] <= res[0.0][1] + 1e-9  # never waits longer than the fixed hold
    if kind == "tight":
        assert res[0.0003][2] < res[0.0][2] - 0.5 * H  # the median wait given back
        assert res[0.0003][1] < res[0.0][1] - 0.5 * H


def test_every_instant_uses_the_hold_in_force():
    rng = np.random.default_rng(18)
    s = adaptive()
    arrivals = stream(rng, 2000, "tight")
    s.start(0.0, arrivals[0])
    fly(s, arrivals, 1900)
    assert s.hold_s < 0.5 * H
    assert s.earliest_s() == s.due_s + s.hold_s
    # the quiet slot is a whole number of periods past this hold's firing, not the configured one's
    k = (s.after_tick_slot_s(s.due_s + 0.003, 0.002) - (s.due_s + s.hold_s + 0.002)) / P
    assert k == pytest.approx(round(k), abs=1e-6)
    # but never inside the window, however short the hold: a late sample still arrives there
    s.hold_s = -W
    for t in np.linspace(s.due_s, s.due_s + P, 23):
        phase = (s.after_tick_slot_s(t, 0.0015) - s.due_s) % P
        assert phase == pytest.approx(W, abs=1e-9)


@pytest.mark.parametrize(
    "kw, words",
    [
        ({"jitter_budget_s": -1e-4}, "jitter_budget_s"),
        ({"jitter_budget_s": 0.002}, "jitter_budget_s"),
        ({"jitter_budget_s": float("nan")}, "jitter_budget_s"),
        ({"jitter_budget_s": 1e-4, "hold_slew_s": 0.0}, "hold_slew_s"),
        ({"jitter_budget_s": 1e-4, "hold_slew_s": float("inf")}, "hold_slew_s"),
    ],
)
def test_bad_adaptive_parameters_are_named(kw, words):
    with pytest.raises(ValueError, match=words):
        MocapLockedSchedule(P, W, hold_s=H, **kw)
