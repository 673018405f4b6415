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
    out = [(0.0, 0.0, 1.0), (math.nan, 0.0, 1.0), (0.0, 0.0, math.inf)]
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


# ---------------------------------------------------------------------------------------------
# the compiled setpoint path (_step_c.fly) against the Python one, bit for bit


class _Clock:
    """time.monotonic and time.time_ns for both loops: the same instants in the same order."""

    def __init__(self):
        self.t = 1000.0

    def monotonic(self) -> float:
        self.t += 0.000123
        return self.t

    def time_ns(self) -> int:
        return int(self.t * 1e9) + 7


class _Recorder:
    def __init__(self):
        self.records: list = []
        self.fail = False

    def log(self, *a, **k) -> None:
        pass

    def record_setpoint(self, t_ns, sp, phase) -> None:
        if self.fail:
            raise OSError("disk full")
        self.records.append((t_ns, _fields(sp), phase))


class _FlakyLink(_Link):
    def __init__(self):
        super().__init__()
        self.calls: list = []
        self.fail = False

    def send_attitude(self, roll_deg, pitch_deg, yaw_deg, thrust_norm) -> None:
        if self.fail:
            raise RuntimeError("mavsdk refused")
        self.calls.append(_bits((roll_deg, pitch_deg, yaw_deg, thrust_norm)))
        super().send_attitude(roll_deg, pitch_deg, yaw_deg, thrust_norm)


def _bits(v):
    import struct

    if isinstance(v, float):
        return struct.pack("<d", v)
    if isinstance(v, (tuple, list)):
        return tuple(_bits(x) for x in v)
    return v


def _fields(sp):
    from flightd.vehicle.control_step import Setpoint

    return None if sp is None else tuple(_bits(getattr(sp, f)) for f in Setpoint.__dataclass_fields__)


def _compiled_loops(cfg):
    from flightd.vehicle import control_loop as cl_mod

    if cl_mod._step_c is None:
        pytest.skip("flightd/vehicle/_step_c.c is not built")
    out = []
    for compiled in (True, False):
        loop, gate, _link, trips = _loop(cfg)
        link = _FlakyLink()
        gate.link = link
        rec = _Recorder()
        loop._recorder = rec
        assert (loop._fly_c is not None) is True
        if not compiled:
            loop._fly_c = None
        out.append((loop, gate, link, trips, rec))
    return out


def _state(loop, gate, link, trips, rec):
    st = loop.step
    return (
        _fields(loop.last_setpoint),
        loop.target_lost,
        list(trips),
        gate.commanding,
        gate.tripped,
        list(link.calls),
        link.setpoint_errors,
        list(rec.records),
        _bits(loop.timing.latencies_s.values().tolist()),
        _bits(loop.timing.data_age_s.values().tolist()),
        st.phase,
        _bits(st.anchor_m.tolist()),
        st.touchdown,
        st._holding_in_track,
    )


def test_the_compiled_setpoint_path_is_the_python_one(cfg, monkeypatch):
    import random
    import time

    import numpy as np

    from flightd.vehicle.control_step import HOLD, LAND, Plan

    clock = _Clock()
    monkeypatch.setattr(time, "monotonic", clock.monotonic)
    monkeypatch.setattr(time, "time_ns", clock.time_ns)
    saf = cfg.safety
    rng = random.Random(7)
    for run in range(12):
        loops = _compiled_loops(cfg)
        now = 50.0
        for i in range(250):
            now += 0.01
            r = rng.random()
            # the own track: fresh, stale, about its timeout, at the fence's faces, out, none
            mto = saf.mocap_timeout_s
            ages = [0.002, mto, math.nextafter(mto, 1.0), mto + 5e-5, mto - 5e-5, 2 * mto]
            age = rng.choice(ages) if r < 0.15 else 0.003
            x = rng.uniform(-1.0, 1.0)
            if rng.random() < 0.1:
                x = rng.choice([-5.0, 5.0, math.nextafter(5.0, 6.0), math.nextafter(-5.0, -6.0), 6.0])
            p = (x, rng.uniform(-1.0, 1.0), rng.uniform(0.5, 1.5))
            q = (1.0, 0.0, 0.0, 0.0) if rng.random() < 0.5 else (0.99875, 0.04998, 0.0, 0.0)
            v = (rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), 0.0)
            own_none = rng.random() < 0.01
            t_age = rng.choice([None, 0.01, saf.target_timeout_s, 3 * saf.target_timeout_s, 0.02, 0.02])
            made = now - rng.choice([0.0, 0.01, 5.0])
            plan = Plan(np.array([0.2, 0.3, 1.0]), np.array([0.1, 0.0, 0.0]), 0.0, made)
            recv = None if rng.random() < 0.2 else now - 0.001
            events = {
                "stop": rng.random() < 0.01,
                "start": rng.random() < 0.05,
                "rearm": rng.random() < 0.02,
                "link_fail": rng.random() < 0.03,
                "rec_fail": rng.random() < 0.01,
                "phase": rng.choice([HOLD, LAND, TRACK]) if rng.random() < 0.02 else None,
                "ints": rng.random() < 0.01,
            }
            states = []
            t0 = clock.t
            for loop, gate, link, trips, rec in loops:
                clock.t = t0
                tr, tg = loop.self_track, loop.target_track
                tr.snapshot = None if own_none else (p, q, v)
                tr.received_s = None if own_none else now - age
                if events["ints"] and not own_none:
                    tr.snapshot = ((0, 0, 1), q, v)  # not floats: the Python's to judge
                tg.snapshot = None if t_age is None else ((1.0, 1.0, 0.5), q, (0.0, 0.0, 0.0))
                tg.received_s = None if t_age is None else now - t_age
                loop._plan = plan
                if events["rearm"]:
                    gate.rearm()
                if events["stop"]:
                    gate.stop()
                if events["start"]:
                    gate.start()
                if events["phase"]:
                    loop.set_phase(events["phase"], 0.0)
                link.fail = events["link_fail"]
                rec.fail = events["rec_fail"]
                err = None
                try:
                    loop._setpoint(now, recv)
                except Exception as exc:  # the same error from both, at the same point
                    err = (type(exc).__name__, str(exc))
                states.append((err, _state(loop, gate, link, trips, rec)))
            assert states[0] == states[1], (run, i, events)
        # the run exercised the compiled path
        assert loops[0][2].calls, run
