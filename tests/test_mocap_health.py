"""The mocap fault detectors (flightd.vehicle.mocap_health), pure: frozen poses, the jump latch
and re-establishment, latency against the best recent arrival, the cross-check against the
autopilot; and the simulator's scheduled mocap faults (sim.mocap), frame by frame."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from flightd.geometry import quaternion as quat
from flightd.io import plausibility as pl
from flightd.io.cdr import decode_pose_values
from flightd.vehicle import mocap_health as mh
from sim.config import MocapConfig, MocapFault, parse_config
from sim.mocap import MocapSystem

Q1 = (1.0, 0.0, 0.0, 0.0)
LIMITS = {"max_speed_m_s": 10.0, "arena_min_m": (-20, -20, -1), "arena_max_m": (20, 20, 10)}
RATE_HZ = 100.0


def body(frozen_s: float | None = 0.3, reset_stable_s: float = 2.0) -> mh.BodyMonitor:
    return mh.BodyMonitor(LIMITS, frozen_s=frozen_s, reset_stable_s=reset_stable_s)


def hover(t: float) -> tuple[float, float, float]:
    """A hovering body with a little motion (a real pose always differs in its low bits)."""
    return (0.01 * math.sin(7 * t), 0.01 * math.cos(5 * t), 1.5 + 0.005 * math.sin(3 * t))


def feed(m: mh.BodyMonitor, t0: float, t1: float, pose=hover, offset=(0, 0, 0), airborne=True, delay_s=0.0):
    """Samples at RATE_HZ with stamps t (mocap clock = ours + 1000 s); returns the codes."""
    out = []
    n0, n1 = round(t0 * RATE_HZ), round(t1 * RATE_HZ)
    for n in range(n0, n1):
        t = n / RATE_HZ
        p = tuple(a + b for a, b in zip(pose(t), offset, strict=True))
        out.append(m.admit(1000.0 + t, p, Q1, t + delay_s, airborne=airborne))
    return out


# --- frozen -------------------------------------------------------------------------------------


def test_a_frozen_pose_with_fresh_stamps_is_refused_after_frozen_s_in_the_air():
    m = body(frozen_s=0.3)
    assert set(feed(m, 0.0, 1.0)) == {""}
    frozen = hover(1.0)
    codes = feed(m, 1.0, 2.0, pose=lambda t: frozen)
    first = codes.index(mh.REJECT_FROZEN)
    # detected at 0.3 s after the first repeat (the first frozen frame is still a new pose)
    assert first == pytest.approx(31, abs=1), first
    assert set(codes[first:]) == {mh.REJECT_FROZEN}
    assert "bit-identical" in m.detail and m.frozen_for_s >= 0.3
    # motion again: accepted at once
    assert feed(m, 2.0, 2.1)[0] == ""


def test_a_still_pose_on_the_ground_is_not_frozen_and_the_target_is_never_judged():
    m = body(frozen_s=0.3)
    still = (1.0, 2.0, 0.0)
    assert set(feed(m, 0.0, 2.0, pose=lambda t: still, airborne=False)) == {""}
    assert m.frozen_for_s == pytest.approx(1.99)
    target = body(frozen_s=None)
    assert set(feed(target, 0.0, 2.0, pose=lambda t: still, airborne=True)) == {""}


def test_the_same_stamp_again_is_a_repeat_not_frozen():
    m = body()
    assert m.admit(10.0, hover(0), Q1, 0.0) == ""
    assert m.admit(10.0, hover(0), Q1, 0.01) == pl.REJECT_REPEAT


# --- jump latch and re-establishment ------------------------------------------------------------


def test_a_one_frame_spike_is_dropped_and_the_stream_stays_whole():
    m = body()
    feed(m, 0.0, 1.0)
    codes = feed(m, 1.0, 1.01, offset=(2.0, 0, 0)) + feed(m, 1.01, 1.5)
    assert codes[0] == pl.REJECT_TOO_FAST and set(codes[1:]) == {""}
    assert not m.broken and m.counts() == {pl.REJECT_TOO_FAST: 1}


def test_a_persistent_jump_latches_and_is_never_resynced_by_itself():
    m = body(reset_stable_s=2.0)
    feed(m, 0.0, 1.0)
    codes = feed(m, 1.0, 5.0, offset=(2.0, 0, 0))
    assert codes[0] == pl.REJECT_TOO_FAST
    # the bridge (0.1 s) passes, then every sample is a jump, for as long as it lasts
    jump_from = codes.index(pl.REJECT_JUMP)
    assert 9 <= jump_from <= 11 and set(codes[jump_from:]) == {pl.REJECT_JUMP}
    assert m.broken and m.jump_latched and "jumped" in m.break_detail
    # the new track has been consistent for ~4 s: stable enough, but only the caller switches
    assert m.candidate_stable_s(5.0) == pytest.approx(3.9, abs=0.05)
    assert "jumped" in m.reestablish()
    assert not m.broken
    assert feed(m, 5.0, 5.5, offset=(2.0, 0, 0)) == [""] * 50


def test_the_candidate_restarts_when_the_refused_samples_are_not_one_track():
    m = body(reset_stable_s=1.0)
    feed(m, 0.0, 1.0)
    feed(m, 1.0, 2.0, offset=(2.0, 0, 0))
    assert m.candidate_stable_s(2.0) > 0.8
    feed(m, 2.0, 2.01, offset=(-3.0, 0, 0))  # yet another body: the candidate starts again
    assert m.candidate_stable_s(2.01) == 0.0
    feed(m, 2.01, 2.5, offset=(-3.0, 0, 0))
    assert m.candidate_stable_s(2.5) == pytest.approx(0.48, abs=0.02)
    # a candidate that stopped coming for longer than reset_stable_s counts for nothing
    assert m.candidate_stable_s(4.0) == 0.0


def test_a_restarted_mocap_clock_is_a_break_too():
    m = body()
    feed(m, 0.0, 1.0)
    codes = [m.admit(500.0 + k / RATE_HZ, hover(1 + k / RATE_HZ), Q1, 1 + k / RATE_HZ) for k in range(50)]
    assert set(codes) == {pl.REJECT_BACKWARDS}
    assert m.broken and not m.jump_latched and "older" in m.break_detail


def test_one_late_reordered_sample_is_not_a_break():
    m = body()
    feed(m, 0.0, 1.0)
    assert m.admit(1000.505, hover(0.505), Q1, 1.0) == pl.REJECT_BACKWARDS
    assert feed(m, 1.0, 1.5) == [""] * 50 and not m.broken


# --- latency ------------------------------------------------------------------------------------


def test_latency_is_measured_above_the_best_arrival_and_jitter_does_not_count():
    lm = mh.LatencyMonitor()
    rng = np.random.default_rng(1)
    for n in range(1000):  # 10 s with up to 20 ms of jitter, clocks 1000 s apart
        t = n / RATE_HZ
        lm.update(1000.0 + t, t + 0.003 + 0.02 * rng.random() ** 4)
    assert lm.extra_s < 0.005
    for n in range(1000, 1100):  # 200 ms more from here on
        t = n / RATE_HZ
        lm.update(1000.0 + t, t + 0.203)
    assert lm.extra_s == pytest.approx(0.2, abs=0.003)
    for n in range(1100, 1200):
        t = n / RATE_HZ
        lm.update(1000.0 + t, t + 0.003)
    assert lm.extra_s < 0.003


def test_latency_baseline_follows_a_slow_clock_drift():
    lm = mh.LatencyMonitor()
    for n in range(60000):  # 10 min at 100 Hz, the clocks drifting apart by 50 ppm
        t = n / RATE_HZ
        lm.update(1000.0 + t, t * (1 + 50e-6) + 0.003)
    assert lm.extra_s < 0.003


def test_the_body_monitor_reports_latency_of_accepted_samples():
    m = body()
    feed(m, 0.0, 2.0)
    feed(m, 2.0, 3.0, delay_s=0.2)
    assert m.latency.extra_s == pytest.approx(0.2, abs=1e-3)


# --- cross-check against the autopilot ----------------------------------------------------------


def test_tilt_between_ignores_heading():
    yawed = tuple(quat.from_euler_zyx_wxyz(0.0, 0.0, 1.2))
    assert mh.tilt_between_deg(Q1, yawed) == pytest.approx(0.0, abs=1e-9)
    rolled = tuple(quat.from_euler_zyx_wxyz(math.radians(25), 0.0, 0.7))
    assert mh.tilt_between_deg(Q1, rolled) == pytest.approx(25.0, abs=1e-6)


def test_crosscheck_needs_a_sustained_disagreement():
    cc = mh.CrossCheck(tilt_deg=20.0, velocity_m_s=1.5, sustain_s=0.5)
    tilted = tuple(quat.from_euler_zyx_wxyz(math.radians(30), 0.0, 0.0))
    v0 = (0.0, 0.0, 0.0)
    assert cc.update(0.0, Q1, v0, Q1, v0) == ""
    # a short disagreement (0.3 s) then agreement: nothing
    assert all(cc.update(t, Q1, v0, tilted, v0) == "" for t in np.arange(0.1, 0.4, 0.01))
    assert cc.update(0.4, Q1, v0, Q1, v0) == ""
    # a sustained one: a fault after 0.5 s, naming what disagrees
    out = [cc.update(t, Q1, v0, tilted, (2.0, 0.0, 0.0)) for t in np.arange(1.0, 1.7, 0.01)]
    first = next(k for k, x in enumerate(out) if x)
    assert first == pytest.approx(50, abs=1)
    assert "tilt 30.0 deg" in out[-1] and "velocity 2.00 m/s" in out[-1]
    # missing telemetry is not judged and clears the timer
    assert cc.update(2.0, Q1, v0, None, None) == ""
    assert cc.update(2.1, Q1, v0, tilted, None) == ""


# --- the simulator's scheduled faults -----------------------------------------------------------


def run_mocap(faults, t_end_s=1.0, rate_hz=RATE_HZ, **kw):
    """Run a MocapSystem on a body moving at 1 m/s in x; returns [(sim time published, stamp,
    position)] of uav1's samples."""
    cfg = MocapConfig(rate_hz=rate_hz, faults=list(faults), **kw)
    out = []
    clock = [0.0]

    def publish(key, payload):
        stamp, _, p, _ = decode_pose_values(payload)
        if key == "mocap/uav1/pose":
            out.append((clock[0], stamp, p))

    ms = MocapSystem(cfg, publish, seed=3)
    for n in range(int(t_end_s * 1000)):
        t = n / 1000.0
        clock[0] = t
        ms.tick(
            t,
            lambda t=t: {
                "uav1": (np.array([t, 0.0, 1.0]), np.array(Q1)),
                "target": (np.zeros(3), np.array(Q1)),
            },
        )
    return out, ms.counters


def test_sim_freeze_repeats_the_pose_bit_identical_with_fresh_stamps():
    out, counters = run_mocap(
        [MocapFault("freeze", at_s=0.3, duration_s=0.2, body="uav1")], position_noise_std_m=0.001
    )
    during = [(s, p) for t, s, p in out if 0.3 <= t < 0.5]
    assert len(during) == 20 and len({p for _, p in during}) == 1
    assert len({s for s, _ in during}) == 20
    after = [p for t, _, p in out if t >= 0.5]
    assert after[0] != during[0][1]
    assert counters["fault_freeze"] == 20


def test_sim_freeze_stamp_repeats_the_whole_sample():
    out, _ = run_mocap([MocapFault("freeze_stamp", at_s=0.3, duration_s=0.2)])
    during = [(s, p) for t, s, p in out if 0.3 <= t < 0.5]
    assert len(during) == 20 and len(set(during)) == 1


def test_sim_jump_spike_latency_drop_and_loss():
    out, c = run_mocap([MocapFault("jump", at_s=0.5, offset_m=np.array([2.0, 0, 0]), body="uav1")])
    assert all(abs(p[0] - (s - 0.0) - (2.0 if t >= 0.5 else 0.0)) < 1e-6 for t, s, p in out)
    out, c = run_mocap([MocapFault("spike", at_s=0.5, offset_m=np.array([2.0, 0, 0]))])
    assert sum(1 for _, s, p in out if abs(p[0] - s) > 1.0) == 1 and c["fault_spike"] == 2  # uav1 and target
    out, c = run_mocap([MocapFault("latency", at_s=0.5, duration_s=0.3, latency_s=0.2)])
    lags = {round(t - s, 3) for t, s, _ in out}
    assert lags == {0.0, 0.2}
    out, c = run_mocap([MocapFault("drop", at_s=0.0, fraction=0.3, body="uav1")], t_end_s=10.0)
    assert 0.25 < 1 - len(out) / 1000 < 0.35
    out, c = run_mocap([MocapFault("loss", at_s=0.5, duration_s=0.2)])
    assert not [t for t, _, _ in out if 0.5 <= t < 0.7] and len(out) == 80


def test_sim_fault_schedule_is_validated_naming_the_key():
    cfg = parse_config(
        {"mocap": {"faults": [{"body": "uav1", "at_s": 30, "kind": "jump", "offset_m": [2, 0, 0]}]}}
    )
    assert cfg.mocap.faults[0].offset_m.tolist() == [2.0, 0.0, 0.0]
    bad = [
        ({"at_s": 1, "kind": "melt"}, "mocap.faults[0].kind"),
        ({"at_s": 1, "kind": "drop"}, "mocap.faults[0].fraction"),
        ({"at_s": 1, "kind": "spike", "offset_m": [1, 2]}, "mocap.faults[0].offset_m"),
        ({"at_s": 1, "kind": "loss", "latency_s": 0.2}, "mocap.faults[0].latency_s"),
        ({"at_s": -1, "kind": "loss"}, "mocap.faults[0].at_s"),
        ({"at_s": 1, "kind": "loss", "duration_s": 0}, "mocap.faults[0].duration_s"),
        ({"at_s": 1, "kind": "loss", "body": "uav9"}, "mocap.faults[0].body"),
        ({"kind": "loss"}, "mocap.faults[0]"),
        ({"at_s": 1, "kind": "loss", "when": 3}, "mocap.faults[0].when"),
    ]
    for fault, key in bad:
        with pytest.raises(Exception, match=key.replace("[", r"\[").replace("]", r"\]")):
            parse_config({"mocap": {"faults": [fault]}})


# --- the control loop's reactions (the rules of docs/mocap-faults.md, one tick at a time) -------


class _Input:
    """A mocap input the test fills: ``take()`` hands over one decoded sample."""

    def __init__(self, key: str):
        self.key = key
        self.items: list = []

    def take(self):
        return self.items.pop(0) if self.items else None


class _Recorder:
    def log(self, *a, **k):
        pass


class _Link:
    def __init__(self, in_air: bool):
        from flightd.io.autopilot import Telemetry

        self.telemetry = Telemetry(in_air=in_air, in_air_s=0.0)  # as reported, link never lost


class Loop:
    """A ControlLoop with a real Gate, driven sample by sample (no thread, no setpoints)."""

    def __init__(self, tmp_path, in_air=True, commanding=True):
        import threading

        import yaml

        from flightd.config import load_vehicle_config
        from flightd.vehicle.control_loop import ControlLoop
        from flightd.vehicle.gate import Gate
        from flightd.vehicle.inputs import DropCounter

        path = tmp_path / "v.yaml"
        path.write_text(
            yaml.safe_dump(
                {
                    "vehicle": {"id": 1, "mavlink_url": "udpin://127.0.0.1:14541", "hover_thrust_norm": 0.49},
                    "zenoh": {"listen": ["tcp/127.0.0.1:7451"]},
                    "log": {"flight_log": False},
                }
            )
        )
        cfg = load_vehicle_config(str(path))
        self.trips: list[str] = []
        self.reports: list[str] = []
        self.gate = Gate(
            cfg,
            link=None,
            link_up=threading.Event(),
            stop_event=threading.Event(),
            on_trip=self.trips.append,
            log_event=lambda rec: None,
        )
        if commanding:
            self.gate.start()
        self.own, self.target = _Input("mocap/uav1/pose"), _Input("mocap/target/pose")
        self.drops = DropCounter(1)
        self.cl = ControlLoop(
            cfg,
            gate=self.gate,
            own_mocap=self.own,
            target_mocap=self.target,
            drops=self.drops,
            recorder=_Recorder(),
            link_up=threading.Event(),
            stop_event=threading.Event(),
            on_death=lambda why: None,
            report=self.reports.append,
        )
        self.cl.link = _Link(in_air)

    def run(self, t0, t1, pose=hover, offset=(0, 0, 0), delay_s=0.0, attitude=None):
        for n in range(round(t0 * RATE_HZ), round(t1 * RATE_HZ)):
            t = n / RATE_HZ
            p = tuple(a + b for a, b in zip(pose(t), offset, strict=True))
            self.own.items.append((1000.0 + t, p, Q1, t + delay_s))
            self.target.items.append((1000.0 + t, (0.0, 0.0, 0.0), Q1, t))
            if attitude is not None:
                self.cl.link.telemetry.attitude = (attitude(t), t + delay_s)
            self.poll_and_judge(t + delay_s)

    def poll_and_judge(self, now_s):
        """One tick's polls and mocap rules, each judging airborne and frozen for itself."""
        recv = self.cl._poll_self_mocap()
        self.cl._poll_target_mocap()
        self.cl._judge_mocap(now_s, recv)


def test_loop_frozen_is_not_judged_without_a_link_or_on_a_stale_in_air(tmp_path):
    """Before the autopilot is connected, and after a link loss until ``in_air`` is heard
    again, a still pose is not judged frozen (the vehicle may have been landed meanwhile)."""
    frozen = hover(1.0)
    lp = Loop(tmp_path)
    lp.cl.link = None  # mocap may come before the autopilot does
    lp.run(0.0, 1.0, pose=lambda t: frozen)
    assert lp.trips == []
    lp = Loop(tmp_path)
    tel = lp.cl.link.telemetry
    tel.seen(0.0)
    tel.seen(5.0)  # a silence of 5 s: the link came back, in_air not reported since
    lp.run(0.0, 1.0, pose=lambda t: frozen)
    assert lp.trips == [] and not tel.in_air_current()
    tel.in_air_s = tel.link_back_s + 0.01  # in_air heard again: in the air
    tel.link_s = time.monotonic()  # and the link alive now (the loop asks the monotonic clock)
    lp.run(1.0, 1.5, pose=lambda t: frozen)
    assert len(lp.trips) == 1 and "frozen" in lp.trips[0]


def test_loop_a_jump_in_flight_trips_the_failsafe(tmp_path):
    lp = Loop(tmp_path)
    lp.run(0.0, 1.0)
    assert lp.trips == []
    lp.run(1.0, 1.3, offset=(2.0, 0, 0))
    assert len(lp.trips) == 1 and lp.trips[0].startswith("mocap of self jumped"), lp.trips
    assert lp.drops.snapshot()["mocap/uav1/pose:jump"] > 0


def test_loop_a_spike_in_flight_is_dropped_and_counted(tmp_path):
    lp = Loop(tmp_path)
    lp.run(0.0, 1.0)
    lp.run(1.0, 1.01, offset=(2.0, 0, 0))
    lp.run(1.01, 2.0)
    assert lp.trips == [] and lp.drops.snapshot() == {"mocap/uav1/pose": 1, "mocap/uav1/pose:too_fast": 1}


def test_loop_frozen_in_flight_trips_whatever_the_autopilot_reports(tmp_path):
    moving = lambda t: tuple(quat.from_euler_zyx_wxyz(0.01 * math.sin(9 * t), 0.0, 0.0))  # noqa: E731
    frozen = hover(1.0)
    lp = Loop(tmp_path)
    lp.run(0.0, 1.0, attitude=moving)
    lp.run(1.0, 1.5, pose=lambda t: frozen, attitude=moving)
    assert len(lp.trips) == 1 and "frozen" in lp.trips[0] and "bit-identical" in lp.trips[0]
    # an autopilot attitude bit-identical too makes no exception: a real IMU is never still
    lp = Loop(tmp_path)
    lp.run(0.0, 1.0, attitude=moving)
    lp.run(1.0, 2.0, pose=lambda t: frozen, attitude=lambda t: Q1)
    assert len(lp.trips) == 1 and "frozen" in lp.trips[0] and "bit-identical" in lp.trips[0]
    # on the ground a still pose is nothing
    lp = Loop(tmp_path, in_air=False)
    lp.run(0.0, 2.0, pose=lambda t: frozen)
    assert lp.trips == [] and lp.cl.mocap_fault == ""


def test_loop_latency_is_reported_then_fails_safe_beyond_the_limit(tmp_path):
    lp = Loop(tmp_path)
    lp.run(0.0, 2.0)
    lp.run(2.0, 3.0, delay_s=0.2)
    assert lp.trips == []
    assert any(r.startswith("warning: mocap of self late by 0.2") for r in lp.reports), lp.reports
    lp.run(3.0, 3.5)
    assert any("on time again" in r for r in lp.reports)
    lp.run(3.5, 4.5, delay_s=0.3)
    assert len(lp.trips) == 1 and "late by" in lp.trips[0]


def test_loop_crosscheck_against_the_autopilots_attitude_trips_when_sustained(tmp_path):
    tilted = tuple(quat.from_euler_zyx_wxyz(math.radians(30), 0.0, 0.0))
    lp = Loop(tmp_path)
    lp.run(0.0, 1.0, attitude=lambda t: Q1)
    lp.run(1.0, 1.3, attitude=lambda t: tilted)
    assert lp.trips == []
    lp.run(1.3, 1.7, attitude=lambda t: tilted)
    assert len(lp.trips) == 1 and "disagrees with the autopilot" in lp.trips[0] and "tilt 30.0" in lp.trips[0]


def test_loop_a_jump_on_the_ground_needs_a_stable_track_and_an_accepting_start(tmp_path):
    lp = Loop(tmp_path, in_air=False, commanding=False)
    lp.run(0.0, 1.0)
    lp.run(1.0, 2.0, offset=(2.0, 0, 0))
    assert lp.trips == [] and "jumped" in lp.cl.mocap_fault and not lp.cl.mocap_accept_needed
    assert lp.cl.self_track.age_s(2.0) > 0.9  # the jumped samples do not refresh the track
    lp.run(2.0, 3.5, offset=(2.0, 0, 0))  # consistent for 2 s: re-established, not yet accepted
    assert lp.cl.mocap_accept_needed and "send start to accept it" in lp.cl.mocap_fault
    assert lp.cl.self_track.position_m[0] == pytest.approx(2.0, abs=0.02)
    lp.cl.accept_own_mocap()
    lp.run(3.5, 3.6, offset=(2.0, 0, 0))
    assert lp.cl.mocap_fault == "" and not lp.cl.mocap_accept_needed
    assert any("accepted by start" in r for r in lp.reports)


def test_loop_a_target_jump_holds_then_takes_the_new_track(tmp_path):
    lp = Loop(tmp_path)
    lp.run(0.0, 1.0)
    for n in range(100, 400):  # the target jumps 3 m for good at 1 s
        t = n / RATE_HZ
        lp.target.items.append((1000.0 + t, (3.0, 0.0, 0.0), Q1, t))
        lp.cl._poll_target_mocap()
        lp.cl._judge_mocap(t, None)
        if n == 150:
            assert lp.cl.target_track.age_s(t) > 0.4  # refused: the target goes stale (hold)
    assert lp.trips == []
    assert any("mocap of target refused" in r for r in lp.reports)
    assert any("mocap of target: new track taken" in r for r in lp.reports)
    assert lp.cl.target_track.position_m[0] == pytest.approx(3.0)


# --- configuration --------------------------------------------------------------------------------


def _problems(tmp_path, extra: dict) -> list[str]:
    import yaml

    from flightd.config import validate

    data = {
        "vehicle": {"id": 1, "mavlink_url": "udpin://127.0.0.1:14541", "hover_thrust_norm": 0.49},
        "zenoh": {"listen": ["tcp/127.0.0.1:7451"]},
    }
    for k, v in extra.items():
        data.setdefault(k, {}).update(v)
    path = tmp_path / "v.yaml"
    path.write_text(yaml.safe_dump(data))
    _, problems = validate(str(path))
    return [str(p) for p in problems]


def test_config_the_arena_must_contain_the_geofence_and_latency_limits_must_be_ordered(tmp_path):
    assert _problems(tmp_path, {}) == []
    probs = _problems(tmp_path, {"mocap": {"arena_max_m": [20, 5, 10]}})
    assert len(probs) == 1 and "mocap.arena_min_m" in probs[0] and "y: geofence" in probs[0], probs
    probs = _problems(tmp_path, {"mocap": {"arena_min_m": [0, 0, 0], "arena_max_m": [0, 1, 1]}})
    assert any("mocap.arena_max_m" in p and "x: max must be above min" in p for p in probs), probs
    probs = _problems(tmp_path, {"safety": {"mocap_latency_warn_s": 0.3, "mocap_latency_max_s": 0.25}})
    assert len(probs) == 1 and "safety.mocap_latency_max_s" in probs[0], probs
    probs = _problems(tmp_path, {"mocap": {"max_speed_m_s": 0}})
    assert len(probs) == 1 and "mocap.max_speed_m_s" in probs[0], probs


def test_loop_a_short_burst_of_older_stamps_in_flight_is_dropped_not_a_failsafe(tmp_path):
    """When an extra latency ends, fresh samples overtake the delayed ones; for a moment the
    daemon may see only the older: refused, and no failsafe unless it outlasts the timeout."""
    lp = Loop(tmp_path)
    lp.run(0.0, 1.0)
    for n in range(20):  # 0.2 s of samples stamped 0.2 s ago (never seen), arriving now
        t = 1.0 + n / RATE_HZ
        x, y, z = hover(t - 0.2)
        lp.own.items.append((1000.0 + t - 0.2 - 0.005, (x + 1e-4, y, z), Q1, t))
        lp.cl._judge_mocap(t, lp.cl._poll_self_mocap())
    assert lp.trips == [] and lp.drops.snapshot()["mocap/uav1/pose:backwards"] == 20
    lp.run(1.2, 1.5)
    assert lp.trips == [] and not lp.cl.own_health.broken


# --- peer states -------------------------------------------------------------------------------


def test_peer_states_id_mismatch_impostor_echo_and_a_start_up_placeholder(tmp_path):
    import yaml

    from flightd.config import load_vehicle_config
    from flightd.io import wire
    from flightd.vehicle.inputs import Inputs

    path = tmp_path / "v.yaml"
    path.write_text(
        yaml.safe_dump(
            {
                "vehicle": {"id": 1, "mavlink_url": "udpin://127.0.0.1:14541", "hover_thrust_norm": 0.49},
                "zenoh": {"listen": ["tcp/127.0.0.1:7451"]},
                "peers": [2],
                "formation": {"slots": 2, "slot": 0},
                "log": {"flight_log": False},
            }
        )
    )
    inp = Inputs(
        load_vehicle_config(str(path)),
        on_command=lambda c: None,
        on_stall=lambda s: None,
        log_record=lambda t, r: None,
        log_every=lambda *a, **k: None,
    )

    def state(vid, stamp, p, healthy=True):
        return wire.encode_state(
            wire.VehicleState(
                vehicle_id=vid,
                stamp_s=stamp,
                mission_state="track",
                position_m=list(p),
                velocity_m_s=[0.0, 0.0, 0.0],
                q=list(Q1),
                in_air=True,
                healthy=healthy,
            )
        )

    k1, k2 = wire.state_key(1), wire.state_key(2)
    # before its mocap a peer says the origin, unhealthy; then its true place: both taken
    inp.on_peer_state(k2, state(2, 100.0, (0, 0, 0), healthy=False), 5.0)
    inp.on_peer_state(k2, state(2, 100.04, (2.5, 0, 1), healthy=True), 5.04)
    assert inp.peers.peers[2].position_m.tolist() == [2.5, 0.0, 1.0]
    # a healthy peer that jumps 3 m is refused
    inp.on_peer_state(k2, state(2, 100.08, (5.5, 0, 1)), 5.08)
    assert inp.peers.peers[2].position_m.tolist() == [2.5, 0.0, 1.0]
    # vehicle 3's state on vehicle 2's key; a state claiming our id that we did not publish
    inp.on_peer_state(k2, state(3, 100.12, (2.5, 0, 1)), 5.12)
    inp.on_peer_state(k1, state(1, 100.16, (0, 0, 1)), 5.16)
    # our own state, echoed back: ignored, not counted
    mine = state(1, 100.2, (0, 0, 1))
    inp.note_published(100.2)
    inp.on_peer_state(k1, mine, 5.2)
    drops = inp.drops.snapshot()
    assert drops[f"{k2}:too_fast"] == 1 and drops[f"{k2}:id_mismatch"] == 1, drops
    assert drops[f"{k1}:impostor"] == 1 and drops[k1] == 1, drops


class _TickLoop(Loop):
    """The same, with the polls and the rules given the tick's once-per-tick judgements as
    ``ControlLoop._tick`` gives them."""

    def poll_and_judge(self, now_s):
        cl = self.cl
        airborne = cl._airborne()
        judge_frozen = cl._judge_frozen(airborne)
        recv = cl._poll_self_mocap(judge_frozen)
        cl._poll_target_mocap()
        cl._judge_mocap(now_s, recv, airborne, judge_frozen)


def _faults_and_recoveries(lp: Loop, tilted) -> list:
    """Latency warned and cleared, a crosscheck disagreement that clears, a frozen pose that
    trips: what the loop reported, tripped and kept as its pre-flight fault after each part."""
    frozen = hover(1.0)
    seen = []
    for args in (
        ((0.0, 2.0), {}),
        ((2.0, 3.0), {"delay_s": 0.2}),
        ((3.0, 3.5), {}),
        ((3.5, 3.7), {"attitude": lambda t: tilted}),
        ((3.7, 4.5), {"attitude": lambda t: Q1}),
        ((4.5, 5.5), {"pose": lambda t: frozen}),
        ((5.5, 6.0), {}),
    ):
        lp.run(*args[0], **args[1])
        seen.append((list(lp.reports), list(lp.trips), lp.cl.mocap_fault, dict(lp.cl._reported)))
    return seen


def test_loop_the_ticks_once_per_tick_judgements_change_no_report(tmp_path):
    """Reports are made and cleared, and trips happen, exactly as with every rule judging for
    itself (the polls and the rules called without the tick's values)."""
    tilted = tuple(quat.from_euler_zyx_wxyz(math.radians(30), 0.0, 0.0))
    old = _faults_and_recoveries(Loop(tmp_path), tilted)
    new = _faults_and_recoveries(_TickLoop(tmp_path), tilted)
    assert new == old
    reports, trips = old[-1][0], old[-1][1]
    assert any("on time again" in r for r in reports), reports
    assert any("frozen" in t for t in trips), trips
    assert any(r.startswith("warning: mocap of self late") for r in reports), reports
