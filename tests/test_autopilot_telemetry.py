"""``Telemetry``'s link bookkeeping: when an ``in_air`` report still describes the vehicle."""

from __future__ import annotations

from flightd.io.autopilot import LINK_TIMEOUT_S, Telemetry


def test_in_air_counts_until_a_silence_and_again_once_reported_after_it():
    tel = Telemetry()
    assert not tel.in_air_current()  # never reported
    tel.seen(10.0)
    tel.in_air, tel.in_air_s = True, 10.0
    for t in (10.02, 10.04, 10.3):  # attitude at 50 Hz and slower: no silence
        tel.seen(t)
    assert tel.in_air_current() and tel.link_back_s is None
    # a 10 s cut: the first message after it is attitude, not in_air
    tel.seen(10.3 + 10.0)
    assert tel.link_back_s == 20.3
    assert not tel.in_air_current()  # the old report may predate a landing
    tel.seen(20.5)
    tel.in_air_s = 20.5
    assert tel.in_air_current()


def test_a_gap_just_inside_the_timeout_is_no_silence():
    tel = Telemetry()
    tel.seen(1.0)
    tel.in_air_s = 1.0
    tel.seen(1.0 + 0.99 * LINK_TIMEOUT_S)
    assert tel.link_back_s is None and tel.in_air_current()
