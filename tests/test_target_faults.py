"""Target mocap faults, full stack: the simulator's mocap system injects each fault on the
target's body (``mocap.faults`` with ``body: target``, sim time), a real ``flightd run`` tracks
the target through it over real Zenoh and MAVSDK, and each ends in the behaviour
docs/mocap-faults.md states for the target:

- a one-frame 2 m spike, 30 % of the frames lost, 200 ms extra latency, frozen with fresh
  stamps: keeps tracking; the spike is dropped and counted, the latency reported, the frozen
  (still) target tracked as it is (when the freeze ends, the target has moved on: a jump);
- frozen with the same stamp, lost entirely: the target goes stale, the vehicle holds where it
  is facing the target's last position, and tracks again when the target is back;
- a persistent 2 m jump: the jumped samples are refused (reported), the vehicle holds as for a
  lost target; once the new track has been consistent for ``safety.mocap_reset_stable_s`` it is
  taken (reported) and tracking resumes. Never a failsafe: the target is not the vehicle.

Each reason is read back from the flight log afterwards. Each test has its own simulator and
daemon, so none depends on another.
"""

from __future__ import annotations

import glob
import itertools
import math
import os

import pytest

from flightd.io.flightlog import read_messages
from sim.scenario.stack import Stack
from sim.target import target_from_config

pytestmark = pytest.mark.fullstack

#: sim time (s) of the first fault: after start-up, arming and take-off
T_FAULT_S = 24.0
KEY = "mocap/target/pose"
TARGET_TIMEOUT_S = 0.5
RESET_STABLE_S = 2.0
#: a ground vehicle driving a 1 m square at 0.2 m/s, from the start
TARGET = {
    "kind": "waypoints",
    "waypoints_m": [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, 1.0, 0.0]],
    "speed_m_s": 0.2,
    "loop": True,
}
#: the yaw towards the target's last position, from where the vehicle holds (rad)
YAW_TOL_RAD = math.radians(4.0)


def _stack(tmp_path, faults: list[dict]) -> Stack:
    return Stack(
        str(tmp_path),
        [{"flavour": "px4", "start_enu_m": [2.0, 0.5, 0.0]}],
        sim_cfg={"mocap": {"faults": [dict(f, body="target") for f in faults]}},
        vehicle_cfg={
            "safety": {
                "target_timeout_s": TARGET_TIMEOUT_S,
                "mocap_reset_stable_s": RESET_STABLE_S,
                "failsafe": "land",
            },
        },
        target=TARGET,
    )


def _sim_t(s: Stack) -> float:
    return s.sim_status()["t_s"]


def _fly_until(s: Stack, t_fault_s: float = T_FAULT_S) -> None:
    """Start, reach ``track`` well before the fault, then wait for the fault's sim time."""
    s.wait_mission(1, "ready", 60)
    s.command("start", 1)
    s.wait_mission(1, "track", 60)
    t = _sim_t(s)
    assert t < t_fault_s - 1.0, f"tracking only at sim t = {t:.1f} s: too late for the fault at {t_fault_s} s"
    s.wait(lambda: _sim_t(s) >= t_fault_s, t_fault_s + 30.0, f"sim time {t_fault_s}", step_s=0.01)


def _watch(s: Stack, t_end_s: float, check) -> list:
    """Call ``check(sim_t, state)`` on every fresh state until sim time ``t_end_s``; returns the
    ``(sim_t, state)`` pairs seen."""
    seen = []

    def step():
        t, st = _sim_t(s), s.state(1)
        if not seen or st.stamp_s != seen[-1][1].stamp_s:
            check(t, st)
            seen.append((t, st))
        return t >= t_end_s

    s.wait(step, t_end_s - _sim_t(s) + 30.0, f"sim time {t_end_s}", step_s=0.02)
    return seen


def _flight_log(s: Stack) -> list[tuple[str, int, dict]]:
    logs = sorted(glob.glob(os.path.join(s.out_dir, "uav1", "flight-uav1-*.mcap")))
    assert logs, os.listdir(os.path.join(s.out_dir, "uav1"))
    return [m for p in logs for m in read_messages(p)]


def _land_and_stop(s: Stack) -> list[tuple[str, int, dict]]:
    s.command("land", 1)
    s.wait_mission(1, ("landed", "preflight", "ready"), 60)
    assert s.stop_daemon(1, timeout_s=20) == 0
    return _flight_log(s)


def _target_at(t_s: float):
    return target_from_config(TARGET).pose_at(t_s)[0]


def test_spike_loss_latency_and_frozen_target_keep_tracking(tmp_path):
    t_drop, t_lat, t_frozen = T_FAULT_S + 2.0, T_FAULT_S + 8.0, T_FAULT_S + 15.0
    faults = [
        {"kind": "spike", "at_s": T_FAULT_S, "offset_m": [2.0, 0.0, 0.0]},
        {"kind": "drop", "at_s": t_drop, "duration_s": 5.0, "fraction": 0.3},
        {"kind": "latency", "at_s": t_lat, "duration_s": 5.0, "latency_s": 0.2},
        {"kind": "freeze", "at_s": t_frozen, "duration_s": 5.0},
    ]
    with _stack(tmp_path, faults) as s:
        s.start()
        _fly_until(s)

        def still_tracking(t, st):
            assert st.mission_state == "track" and st.in_air, (t, st.mission_state, st.last_error)
            assert not st.target_lost, f"target lost at sim t = {t:.2f} s"

        seen = _watch(s, t_frozen + 4.5, still_tracking)
        st = s.state(1)
        # the spike: dropped and counted, no jump latched
        assert st.drops.get(f"{KEY}:too_fast", 0) >= 1, st.drops
        assert st.drops.get(f"{KEY}:jump", 0) == 0, st.drops
        # the frozen target is not judged: nothing refused as frozen
        assert st.drops.get(f"{KEY}:frozen", 0) == 0, st.drops
        counters = s.sim_status()["mocap"]
        assert counters["fault_drop"] > 0 and counters["fault_freeze"] > 0, counters
        # the latency: reported while it lasted
        late = [x for t, x in seen if t_lat < t < t_lat + 5.0 and "mocap of target late by" in x.last_error]
        assert late, [x.last_error for tt, x in seen if t_lat < tt < t_lat + 5.0][-5:]
        # when the freeze ends the target has moved on, further than its speed limit allows in
        # one frame: a jump (held as lost until the new track is stable), never a failsafe
        t_thawed = t_frozen + 5.0

        def never_fails_safe(t, st):
            assert st.mission_state == "track" and st.in_air, (t, st.mission_state, st.last_error)

        after = _watch(s, t_thawed + RESET_STABLE_S + 2.5, never_fails_safe)
        tracking_again = [t for t, x in after if t > t_thawed + 0.5 and not x.target_lost]
        assert tracking_again, "the target was never taken again after the freeze"
        assert not s.state(1).target_lost
        log = _land_and_stop(s)
    events = [m.get("text", "") for topic, _, m in log if topic == "/events"]
    assert any(e.startswith("warning: mocap of target late by") for e in events), events
    assert not any(m.get("event") == "failsafe" for topic, _, m in log if topic == "/events")
    # the frozen target was tracked as it was: a long run of bit-identical target records
    positions = [tuple(m["position_m"]) for topic, _, m in log if topic == "/mocap/target"]
    run = best = 1
    for a, b in itertools.pairwise(positions):
        run = run + 1 if a == b else 1
        best = max(best, run)
    # 5 s of frozen target, a quarter of its samples recorded (docs/daemon.md, flight log)
    assert best >= 50, best


def _check_hold(window: list, t_last_target_s: float) -> None:
    """While the target is lost: one fixed reference, the yaw towards where the target was last
    seen (sim time ``t_last_target_s``)."""
    # the first state of a hold may pair the new flag with the tick before's setpoint (the
    # publisher reads both between two lines of one tick): judged from the second on
    lost = [st for _, st in window if st.target_lost][1:]
    assert len(lost) >= 2, "never saw the target lost"
    refs = {tuple(st.reference_m) for st in lost}
    assert len(refs) == 1, f"the hold moved: {sorted(refs)[:4]}"
    tx, ty, _ = _target_at(t_last_target_s)
    for st in lost:
        want = math.atan2(ty - st.position_m[1], tx - st.position_m[0])
        err = abs((st.yaw_ref_rad - want + math.pi) % (2 * math.pi) - math.pi)
        assert err <= YAW_TOL_RAD, (math.degrees(st.yaw_ref_rad), math.degrees(want))
        hold_dist = math.dist(st.position_m[:2], st.reference_m[:2])
        assert hold_dist < 0.5, f"vehicle {hold_dist:.2f} m from its hold point"


def test_same_stamp_loss_and_persistent_jump_hold_facing_the_target_then_resume(tmp_path):
    t_loss, t_jump = T_FAULT_S + 6.0, T_FAULT_S + 12.0
    faults = [
        {"kind": "freeze_stamp", "at_s": T_FAULT_S, "duration_s": 3.0},
        {"kind": "loss", "at_s": t_loss, "duration_s": 3.0},
        {"kind": "jump", "at_s": t_jump, "offset_m": [2.0, 0.0, 0.0]},
    ]
    with _stack(tmp_path, faults) as s:
        s.start()
        _fly_until(s)

        def never_fails_safe(t, st):
            assert st.mission_state == "track" and st.in_air, (t, st.mission_state, st.last_error)

        seen = _watch(s, t_jump + RESET_STABLE_S + 4.0, never_fails_safe)

        def lost_at(t0, t1):
            return [t for t, st in seen if t0 <= t <= t1 and st.target_lost]

        for name, t0 in (("same stamp", T_FAULT_S), ("loss", t_loss)):
            lost = lost_at(t0, t0 + 3.0)
            assert lost, f"{name}: target never lost"
            # stale after target_timeout_s (sim status at 10 Hz, states at their own rate)
            assert lost[0] - t0 <= TARGET_TIMEOUT_S + 0.4, (name, lost[0] - t0)
            _check_hold([(t, st) for t, st in seen if t0 <= t <= t0 + 3.0], t0)
            # back: tracking again within a second of the fault's end
            back = [t for t, st in seen if t0 + 3.0 <= t <= t0 + 6.0 and not st.target_lost]
            assert back and back[0] - (t0 + 3.0) <= 1.0, (name, back[:1])
        # the jump: refused and reported, held like a lost target, then the new track is taken
        window = [(t, st) for t, st in seen if t_jump <= t <= t_jump + RESET_STABLE_S]
        assert any("mocap of target refused" in st.last_error for _, st in window), [
            st.last_error for _, st in window
        ][-3:]
        _check_hold(window, t_jump)
        resumed = [t for t, st in seen if t >= t_jump + RESET_STABLE_S and not st.target_lost]
        assert resumed, "tracking never resumed after the target's jump"
        assert resumed[0] - t_jump <= RESET_STABLE_S + TARGET_TIMEOUT_S + 1.5, resumed[0] - t_jump
        st = s.state(1)
        assert st.drops.get(f"{KEY}:jump", 0) > 0, st.drops
        assert st.mission_state == "track" and not st.target_lost, (st.mission_state, st.last_error)
        log = _land_and_stop(s)
    events = [m.get("text", "") for topic, _, m in log if topic == "/events"]
    assert any(e.startswith("mocap of target refused") for e in events), events
    assert any(e.startswith("mocap of target: new track taken") for e in events), events
    assert not any(m.get("event") == "failsafe" for topic, _, m in log if topic == "/events")
    notes = {m.get("note") for topic, _, m in log if topic == "/setpoint"}
    assert "target lost: holding" in notes, notes
    assert any(m.get("target_lost") for topic, _, m in log if topic == "/state")
    assert any((m.get("mocap") or {}).get("target_broken") for topic, _, m in log if topic == "/state"), (
        "the /state records never showed the target's broken track"
    )
