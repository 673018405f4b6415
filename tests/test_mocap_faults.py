"""Own mocap faults, full stack: the simulator's mocap system injects each fault on a schedule
(sim time, ``mocap.faults``), a real ``flightd run`` flies through it over real Zenoh and MAVSDK,
and each ends in the behaviour docs/mocap-faults.md states:

- frozen with fresh stamps: failsafe within ``safety.mocap_frozen_s``, the vehicle does not fly
  off;
- a persistent 2 m jump: failsafe, the vehicle does not move 2 m; on the ground the new track is
  re-established and a ``start`` accepts it before the next flight;
- a one-frame 2 m spike, 30 % of the frames lost, 200 ms extra latency: keeps flying; the spike
  is dropped and counted, the latency reported;
- total loss: failsafe.

Each test has its own simulator and daemon (the schedule is the simulator's), so none depends
on another.
"""

from __future__ import annotations

import math

import pytest

from sim.scenario.stack import Stack

pytestmark = pytest.mark.fullstack

#: sim time (s) of the first fault: after start-up, arming and take-off
T_FAULT_S = 24.0
FROZEN_S = 0.3
MOCAP_TIMEOUT_S = 0.3
KEY = "mocap/uav1/pose"


def _stack(tmp_path, faults: list[dict]) -> Stack:
    return Stack(
        str(tmp_path),
        [{"flavour": "px4", "start_enu_m": [1.5, 0.0, 0.0]}],
        sim_cfg={"mocap": {"faults": faults}},
        vehicle_cfg={
            "safety": {
                "mocap_timeout_s": MOCAP_TIMEOUT_S,
                "mocap_frozen_s": FROZEN_S,
                "failsafe": "land",
            },
        },
    )


def _sim_t(s: Stack) -> float:
    return s.sim_status()["t_s"]


def _fly_until_fault(s: Stack, t_fault_s: float = T_FAULT_S) -> list[float]:
    """Start, reach ``track`` before the fault, then wait for the fault's sim time; returns the
    vehicle's true position (ENU) then."""
    s.wait_mission(1, "ready", 60)
    s.command("start", 1)
    s.wait_mission(1, "track", 60)
    t = _sim_t(s)
    assert t < t_fault_s - 1.0, f"tracking only at sim t = {t:.1f} s: too late for the fault at {t_fault_s} s"
    st = s.state(1)
    assert not st.last_error, st.last_error  # no false alarm on the way up
    s.wait(lambda: _sim_t(s) >= t_fault_s, t_fault_s + 30.0, f"sim time {t_fault_s}", step_s=0.01)
    return s.sim_vehicle(1)["p_enu_m"]


def _horizontal_m(a, b) -> float:
    return math.hypot(a[0] - b[0], a[1] - b[1])


def _wait_on_ground(s: Stack, timeout_s: float = 40.0) -> None:
    s.wait(lambda: (v := s.sim_vehicle(1)) and not v["armed"] and v["landed"], timeout_s, "landed, disarmed")


def _max_drift_m(s: Stack, p0, duration_s: float) -> float:
    """Largest horizontal distance (m) of the true position from ``p0`` over ``duration_s`` of
    sim time."""
    worst = 0.0
    t_end = _sim_t(s) + duration_s

    def done():
        nonlocal worst
        worst = max(worst, _horizontal_m(s.sim_vehicle(1)["p_enu_m"], p0))
        return _sim_t(s) >= t_end

    s.wait(done, duration_s + 30.0, "drift window", step_s=0.05)
    return worst


def test_frozen_own_mocap_with_fresh_stamps_fails_safe_and_the_vehicle_stays(tmp_path):
    with _stack(tmp_path, [{"body": "uav1", "kind": "freeze", "at_s": T_FAULT_S, "duration_s": 60}]) as s:
        s.start()
        p0 = _fly_until_fault(s)
        st = s.wait_mission(1, "failsafe", 5.0)
        detected_after_s = _sim_t(s) - T_FAULT_S
        # the state message is sampled at its publish rate and the sim status at 10 Hz
        assert detected_after_s <= FROZEN_S + 0.3, detected_after_s
        assert "frozen" in st.last_error and "bit-identical" in st.last_error, st.last_error
        drift = _max_drift_m(s, p0, 5.0)
        assert drift < 1.0, f"vehicle moved {drift:.2f} m on a frozen pose"
        assert s.state(1).drops.get(f"{KEY}:frozen", 0) > 0, s.state(1).drops
        _wait_on_ground(s)


def test_persistent_2m_jump_fails_safe_and_needs_an_accepting_start_on_the_ground(tmp_path):
    faults = [{"body": "uav1", "kind": "jump", "at_s": T_FAULT_S, "offset_m": [2.0, 0.0, 0.0]}]
    with _stack(tmp_path, faults) as s:
        s.start()
        p0 = _fly_until_fault(s)
        st = s.wait_mission(1, "failsafe", 5.0)
        assert _sim_t(s) - T_FAULT_S <= 0.1 + 0.3
        assert "jumped" in st.last_error, st.last_error
        drift = _max_drift_m(s, p0, 5.0)
        assert drift < 1.0, f"vehicle moved {drift:.2f} m after the jump"
        assert s.state(1).drops.get(f"{KEY}:jump", 0) > 0
        _wait_on_ground(s)
        # on the ground the jumped track is taken once stable, but only a start accepts it
        st = s.wait(
            lambda: (x := s.state(1)) and x.mission_state == "preflight" and "accept" in x.last_error and x,
            30.0,
            "pre-flight asks to accept the new track",
        )
        assert "send start to accept it" in st.last_error
        s.command("start", 1)
        st = s.wait_mission(1, "ready", 10.0)
        assert "accepted" in st.last_error, st.last_error


def test_spike_30pct_loss_and_200ms_latency_keep_flying(tmp_path):
    t_drop, t_lat = T_FAULT_S + 2.0, T_FAULT_S + 8.0
    faults = [
        {"body": "uav1", "kind": "spike", "at_s": T_FAULT_S, "offset_m": [2.0, 0.0, 0.0]},
        {"body": "uav1", "kind": "drop", "at_s": t_drop, "duration_s": 5.0, "fraction": 0.3},
        {"body": "uav1", "kind": "latency", "at_s": t_lat, "duration_s": 5.0, "latency_s": 0.2},
    ]
    with _stack(tmp_path, faults) as s:
        s.start()
        _fly_until_fault(s)
        # the spike: dropped and counted, still tracking
        s.wait(lambda: s.state(1).drops.get(f"{KEY}:too_fast", 0) >= 1, 3.0, "spike counted")
        s.wait(lambda: _sim_t(s) >= t_drop + 4.5, 20.0, "through the 30 % loss", step_s=0.05)
        st = s.state(1)
        assert st.mission_state == "track" and not st.last_error, (st.mission_state, st.last_error)
        assert s.sim_status()["mocap"]["fault_drop"] > 0
        # the latency: reported as a warning, still flying
        st = s.wait(lambda: (x := s.state(1)) and "late by" in x.last_error and x, 8.0, "latency reported")
        assert st.last_error.startswith("warning: mocap of self late by"), st.last_error
        assert st.mission_state == "track"
        s.wait(lambda: _sim_t(s) >= t_lat + 5.5, 20.0, "past the latency", step_s=0.05)
        st = s.state(1)
        assert st.mission_state == "track" and st.in_air, (st.mission_state, st.last_error)
        s.command("land", 1)
        s.wait_mission(1, ("landed", "preflight", "ready"), 60)


def test_total_loss_of_own_mocap_fails_safe(tmp_path):
    with _stack(tmp_path, [{"body": "uav1", "kind": "loss", "at_s": T_FAULT_S, "duration_s": 8.0}]) as s:
        s.start()
        _fly_until_fault(s)
        st = s.wait_mission(1, "failsafe", 5.0)
        assert _sim_t(s) - T_FAULT_S <= MOCAP_TIMEOUT_S + 0.5
        assert "mocap of self stale" in st.last_error, st.last_error
        _wait_on_ground(s)
