"""The control thread's setpoint path (ControlLoop._setpoint) against safety.evaluate.

The tick judges the usual case (own mocap fresh, inside the geofence) without calling
:func:`~flightd.vehicle.safety.evaluate`; every case is held here to what the reference says:
the same failsafe with the same reason, the same ``target_lost``, a setpoint sent exactly where
the verdict lets one go. Ages at, just below and just past both timeouts, NaN and missing
arrivals, positions on, inside and outside every face of the geofence and non-finite.
"""

from __future__ import annotations

import itertools
import math
import threading

import pytest

from flightd.vehicle.control_step import TRACK
from flightd.vehicle.gate import Gate
from flightd.vehicle.safety import evaluate
from tests.helpers import offline_control_loop, offline_vehicle_config

Q = (1.0, 0.0, 0.0, 0.0)
ZERO = (0.0, 0.0, 0.0)


class _Link:
    def __init__(self):
        self.sent = 0
        self.setpoint_errors = 0

    def send_attitude(self, roll_deg, pitch_deg, yaw_deg, thrust_norm) -> None:
        self.sent += 1


@pytest.fixture(scope="module")
def cfg(tmp_path_factory):
    d = tmp_path_factory.mktemp("sp")
    return offline_vehicle_config(
        d / "v.yaml",
        {
            "log": {"flight_log": False},
            "safety": {"geofence_min_m": [-5, -4, -0.5], "geofence_max_m": [5, 4, 3]},
        },
    )


def _loop(cfg):
    trips: list[str] = []
    link = _Link()
    gate = Gate(
        cfg,
        link=link,
        link_up=threading.Event(),
        stop_event=threading.Event(),
        on_trip=trips.append,
        log_event=print,
    )
    loop, _own, _target = offline_control_loop(cfg, gate, threading.Event(), on_death=print)
    loop.step.begin(TRACK, 0.0, (0.0, 0.0, 1.0), 0.0, 0.0)
    gate.start()
    return loop, gate, link, trips


def _ages(timeout_s: float):
    below, past = math.nextafter(timeout_s, 0.0), math.nextafter(timeout_s, 9.0)
    return [None, 0.0, 0.01, timeout_s, below, past, 5.0, math.nan]


def _positions(lo, hi):
    import numpy as np

    # floats, non-finite, an array, integers: all the reference's to judge but the float tuples
    out = [(0.0, 0.0, 1.0), (math.nan, 0.0, 1.0), (0.0, 0.0, math.inf), np.array([0.0, 0.0, 1.0]), (0, 0, 1)]
    for i in range(3):
        for edge, step in ((lo[i], -1.0), (hi[i], 1.0)):
            for x in (edge, math.nextafter(edge, step * math.inf)):
                p = [0.0, 0.0, 1.0]
                p[i] = x
                out.append(tuple(p))
    return out


def test_the_usual_verdict_is_the_reference(cfg):
    saf = cfg.safety
    now = 100.0
    fence_lo, fence_hi = tuple(saf.geofence_min_m), tuple(saf.geofence_max_m)
    cases = itertools.product(
        _ages(saf.mocap_timeout_s), _ages(saf.target_timeout_s), _positions(fence_lo, fence_hi)
    )
    n = 0
    for self_age, target_age, p in cases:
        loop, gate, link, trips = _loop(cfg)
        own, tgt = loop.self_track, loop.target_track
        own.snapshot = (p, Q, ZERO)
        own.received_s = None if self_age is None else now - self_age
        tgt.snapshot = None if target_age is None else ((1.0, 1.0, 0.5), Q, ZERO)
        tgt.received_s = None if target_age is None else now - target_age
        ref = evaluate(
            self_age_s=own.age_s(now),
            target_age_s=tgt.age_s(now),
            position_m=p,
            mocap_timeout_s=saf.mocap_timeout_s,
            target_timeout_s=saf.target_timeout_s,
            fence=loop.step.fence,
        )
        loop._setpoint(now, None)
        case = (self_age, target_age, p)
        if ref.failsafe:
            assert trips == [ref.failsafe] and gate.failsafe_reason == ref.failsafe, case
            assert link.sent == 0 and loop.last_setpoint is None, case
        else:
            assert trips == [] and link.sent == 1, case
            assert loop.target_lost is ref.target_lost, case
            note = loop.last_setpoint.note
            assert ("target lost" in note) is ref.target_lost, case
        n += 1
    assert n > 500
