"""The daemon's parts on their own (pure: no processes, no Zenoh session, no autopilot).

- the vehicle modules import each other in no circle (read with ast from the files);
- the setpoint gate bounds the *total* tilt, and every setpoint the control step produces for
  any state and reference passes it with its total tilt within ``safety.max_tilt_deg``;
- the gate's on/off and failsafe rules;
- the inputs deliver each command once to the callback they are given, and drop garbage;
- the state message takes position, velocity and attitude from one sample of the track.
"""

from __future__ import annotations

import ast
import dataclasses
import math
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from flightd.config import load_vehicle_config
from flightd.control.position import STANDARD_GRAVITY_M_S2, PositionGains
from flightd.geometry import frames
from flightd.geometry import quaternion as quat
from flightd.io import wire
from flightd.vehicle.control_step import HOLD, IDLE, LAND, TAKEOFF, TRACK, ControlStep, Plan, Setpoint
from flightd.vehicle.gate import Gate
from flightd.vehicle.inputs import Inputs
from flightd.vehicle.safety import setpoint_problem, tilt_deg
from flightd.vehicle.state import MocapTrack, PeerTable

VEHICLE_DIR = Path(__file__).resolve().parent.parent / "flightd" / "vehicle"
G = STANDARD_GRAVITY_M_S2


def _write_cfg(path: Path, extra: dict | None = None):
    data = {
        "vehicle": {"id": 1, "mavlink_url": "udpin://127.0.0.1:14541", "hover_thrust_norm": 0.49},
        "zenoh": {"listen": ["tcp/127.0.0.1:7451"]},
        "safety": {"geofence_min_m": [-5, -5, -0.5], "geofence_max_m": [5, 5, 4]},
        "log": {"flight_log": False},
    }
    for k, v in (extra or {}).items():
        data.setdefault(k, {}).update(v)
    path.write_text(yaml.safe_dump(data))
    return load_vehicle_config(str(path))


@pytest.fixture(scope="module")
def base_cfg(tmp_path_factory):
    return _write_cfg(tmp_path_factory.mktemp("cfg") / "v.yaml")


# ---------------------------------------------------------------------------------------------
# import graph


def _vehicle_imports() -> dict[str, set[str]]:
    """Module name (``daemon``, ``gate``, ...) -> the vehicle modules it imports, from the
    source files (every ``import``, also ones inside functions)."""
    names = {p.stem for p in VEHICLE_DIR.glob("*.py") if p.stem != "__init__"}
    graph: dict[str, set[str]] = {}
    for name in names:
        tree = ast.parse((VEHICLE_DIR / f"{name}.py").read_text())
        deps: set[str] = set()
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                mods = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:  # relative: from . import x / from .x import y
                    base = node.module or ""
                    mods = [f"flightd.vehicle.{base}".rstrip(".")] + [
                        f"flightd.vehicle.{a.name}" for a in node.names if not base
                    ]
                else:
                    mods = [node.module or ""]
                    if node.module == "flightd.vehicle":
                        mods += [f"flightd.vehicle.{a.name}" for a in node.names]
            else:
                continue
            for m in mods:
                parts = m.split(".")
                if parts[:2] == ["flightd", "vehicle"] and len(parts) > 2 and parts[2] in names:
                    deps.add(parts[2])
        deps.discard(name)
        graph[name] = deps
    return graph


def _find_cycle(graph: dict[str, set[str]]) -> list[str]:
    """One import circle as a list of modules (empty when there is none)."""
    state: dict[str, int] = {}  # 1 on the path, 2 done
    path: list[str] = []

    def visit(n: str) -> list[str]:
        state[n] = 1
        path.append(n)
        for d in sorted(graph[n]):
            if state.get(d) == 1:
                return [*path[path.index(d) :], d]
            if d not in state and (cyc := visit(d)):
                return cyc
        path.pop()
        state[n] = 2
        return []

    for n in sorted(graph):
        if n not in state and (cyc := visit(n)):
            return cyc
    return []


def test_cycle_finder_finds_a_circle():
    assert _find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _find_cycle({"a": {"b"}, "b": set()}) == []


def test_vehicle_modules_import_each_other_in_no_circle():
    graph = _vehicle_imports()
    # the parts exist and the wiring reaches them
    assert {"control_loop", "gate", "inputs", "outputs", "planner_loop"} <= graph["daemon"]
    assert _find_cycle(graph) == [], graph
    # the parts do not reach back into the wiring
    assert not any("daemon" in deps for deps in graph.values()), graph


def test_every_vehicle_module_says_which_thread_runs_it():
    for p in VEHICLE_DIR.glob("*.py"):
        if p.stem == "__init__":
            continue
        doc = ast.get_docstring(ast.parse(p.read_text())) or ""
        head = " ".join(doc.split("\n\n")[:3]).lower()
        assert "thread" in head or "pure" in head or "event loop" in head, p.name


# ---------------------------------------------------------------------------------------------
# the setpoint gate: total tilt


def test_total_tilt_composes_roll_and_pitch():
    # cos(tilt) = cos(roll) cos(pitch) for Z-Y-X Euler angles; yaw does not tilt
    want = math.degrees(math.acos(math.cos(math.radians(35)) ** 2))
    assert want == pytest.approx(47.9, abs=0.05)
    for yaw in (0.0, 90.0, -170.0):
        assert tilt_deg(35.0, 35.0, yaw) == pytest.approx(want, abs=1e-9)
    assert tilt_deg(0.0, 0.0, 123.0) == pytest.approx(0.0, abs=1e-12)
    assert tilt_deg(-20.0, 0.0, 0.0) == pytest.approx(20.0)


def test_gate_refuses_roll_and_pitch_that_together_tilt_too_far():
    """Each of roll and pitch is within 35 deg, their sum of tilt (47.9 deg) is not."""
    why = setpoint_problem(35.0, 35.0, 0.0, 0.5, 35.0)
    assert "tilt 47.9 deg" in why and "beyond 35 deg" in why
    assert setpoint_problem(24.0, 24.0, 10.0, 0.5, 35.0) == ""  # 33.6 deg in all
    assert setpoint_problem(35.0, 0.0, 0.0, 0.5, 35.0) == ""  # on the bound


def _tilt_from_quaternion_deg(sp) -> float:
    """Total tilt of a sent setpoint, from its attitude quaternion (ENU/FLU; array forms)."""
    q = frames.euler_ned_deg_to_attitude(sp.roll_deg, sp.pitch_deg, sp.yaw_deg)
    z_body = quat.rotate(q, np.array([0.0, 0.0, 1.0]))
    return math.degrees(math.acos(max(-1.0, min(1.0, float(z_body[2])))))


unit = st.floats(0.0, 1.0)
pos = st.floats(-50.0, 50.0, allow_nan=False)
vel = st.floats(-30.0, 30.0, allow_nan=False)


@st.composite
def gains_and_tilt(draw):
    """Gains that pass eq. (5)'s conditions for a random max tilt, anywhere in that region up to
    its edge: k_tz a_z < g, a > 2 k_b b, max(k_tx, k_ty) a_xy / (g - k_tz a_z) < tan(max tilt)."""
    max_tilt = draw(st.floats(5.0, 70.0))
    k_t = [draw(st.floats(0.2, 4.0)) for _ in range(3)]
    k_a = [draw(st.floats(0.2, 6.0)) for _ in range(3)]
    down = G * draw(st.floats(0.02, 0.95))  # k_tz a_z
    a_z = down / k_t[2]
    horiz = math.tan(math.radians(max_tilt)) * (G - down) * draw(st.floats(0.02, 0.9999))
    a_xy = horiz / max(k_t[0], k_t[1])
    b_xy, b_z = draw(st.floats(0.05, 3.0)), draw(st.floats(0.05, 3.0))
    k_b = [
        draw(st.floats(0.02, 0.98)) * a_xy / (2 * b_xy),
        draw(st.floats(0.02, 0.98)) * a_xy / (2 * b_xy),
        draw(st.floats(0.02, 0.98)) * a_z / (2 * b_z),
    ]
    return PositionGains(k_t=k_t, k_a=k_a, k_b=k_b, a_xy=a_xy, a_z=a_z, b_xy=b_xy, b_z=b_z), max_tilt


@st.composite
def vehicle_state(draw):
    p = (draw(pos), draw(pos), draw(pos))
    v = (draw(vel), draw(vel), draw(vel))
    q = [draw(st.floats(-1.0, 1.0)) for _ in range(4)]
    n = math.sqrt(sum(x * x for x in q))
    q = (1.0, 0.0, 0.0, 0.0) if n < 1e-3 else tuple(x / n for x in q)
    return p, v, q


@settings(max_examples=300, deadline=None)
@given(
    gt=gains_and_tilt(),
    phase=st.sampled_from([IDLE, TAKEOFF, TRACK, HOLD, LAND]),
    climb_rate=st.booleans(),
    start=vehicle_state(),
    states=st.lists(st.tuples(vehicle_state(), st.floats(0.0, 30.0)), min_size=1, max_size=6),
    plan_p=st.tuples(pos, pos, pos),
    plan_v=st.tuples(vel, vel, vel),
    yaw=st.floats(-10.0, 10.0),
    target=st.one_of(st.none(), st.tuples(pos, pos, pos)),
    target_fresh=st.booleans(),
)
def test_every_setpoint_passes_the_gate_within_the_total_tilt(
    base_cfg, gt, phase, climb_rate, start, states, plan_p, plan_v, yaw, target, target_fresh
):
    """Property: for any gains the config accepts, any phase, state and reference, the control
    step's setpoint passes the gate (nothing to refuse in flight), and its total tilt computed
    from its quaternion is within ``max_tilt_deg``. The control step bounds the tilt by
    construction (eq. 5's force lies in a cylinder that the gain check keeps inside the tilt
    cone), so the daemon never has to refuse, or limit, a setpoint for its tilt."""
    gains, max_tilt = gt
    cfg = dataclasses.replace(
        base_cfg,
        autopilot="ardupilot" if climb_rate else "px4",
        max_thrust_n=1e6,
        control=dataclasses.replace(base_cfg.control, gains=gains),
        safety=dataclasses.replace(base_cfg.safety, max_tilt_deg=max_tilt),
    )
    c = ControlStep(cfg)
    p0, _, q0 = start
    c.begin(phase, 0.0, p0, quat.to_euler_zyx(q0)[2], ground_z_m=0.0)
    plan = Plan(np.array(plan_p), np.array(plan_v), yaw, 0.0)
    t = 0.0
    for (p, v, q), dt in states:
        t += dt / 10.0
        sp = c.step(t, p, v, q, None if target is None else np.array(target), target_fresh, plan)
        assert setpoint_problem(sp.roll_deg, sp.pitch_deg, sp.yaw_deg, sp.thrust_norm, max_tilt) == ""
        assert _tilt_from_quaternion_deg(sp) <= max_tilt + 1e-6


# ---------------------------------------------------------------------------------------------
# the gate


def _sp(roll_deg=0.0, pitch_deg=0.0, yaw_deg=0.0, thrust_norm=0.5) -> Setpoint:
    zero = (0.0, 0.0, 0.0)
    return Setpoint(roll_deg, pitch_deg, yaw_deg, thrust_norm, zero, zero, 0.0, zero)


def _gate(cfg, trips: list):
    return Gate(
        cfg,
        link=None,
        link_up=threading.Event(),
        stop_event=threading.Event(),
        on_trip=trips.append,
        log_event=lambda rec: None,
    )


def test_gate_closed_sends_nothing_and_a_trip_keeps_it_closed(base_cfg):
    trips: list = []
    g = _gate(base_cfg, trips)
    assert not g.commanding and not g.send(_sp())  # closed: the link is never touched
    assert g.start() and g.commanding
    g.stop()
    assert not g.commanding and not g.send(_sp())
    assert g.start()
    # an insane setpoint trips the failsafe at once: closed, reported once, queued once
    assert not g.send(_sp(roll_deg=35.0, pitch_deg=35.0))
    assert g.tripped and not g.commanding
    assert len(trips) == 1 and "refused to send setpoint: tilt 47.9 deg" in trips[0]
    g.trip("a second reason")
    assert len(trips) == 1 and g.failsafe_queue.qsize() == 1
    reason, action, _ = g.failsafe_queue.get_nowait()
    assert action == base_cfg.safety.failsafe and reason == trips[0]
    assert not g.start() and not g.commanding  # refused while tripped
    g.rearm()
    assert g.start() and g.commanding


def test_safety_thread_sees_a_stall_past_the_budget_and_carries_out_the_failsafe(base_cfg):
    """The safety thread sleeps until the watchdog's deadline instead of polling: a loop that
    beats is left alone, one that stops beating is tripped once the budget is exceeded (never
    before), the failsafe is carried out on that thread, and a stop ends it at once."""
    import time

    from tests.helpers import wait_until

    trips: list = []
    events: list = []
    stop = threading.Event()
    g = Gate(
        base_cfg,
        link=None,
        link_up=threading.Event(),
        stop_event=stop,
        on_trip=trips.append,
        log_event=events.append,
    )
    budget_s = base_cfg.safety.loop_budget_s
    safety = threading.Thread(target=g.run_safety, daemon=True)
    safety.start()
    try:
        assert g.start()
        t_end = time.monotonic() + 4 * budget_s
        while time.monotonic() < t_end:  # a healthy loop: beats well inside the budget
            g.watchdog.beat(time.monotonic())
            time.sleep(budget_s / 10)
        assert trips == [] and g.commanding
        last_s = g.watchdog.last_beat_s
        wait_until(lambda: trips, 10.0, message="stall tripped")
        assert len(trips) == 1 and trips[0].startswith("control loop stalled: no tick for")
        gap_s = float(trips[0].split("no tick for ")[1].split(" s")[0])
        assert gap_s >= budget_s  # not before the budget is exceeded (the text rounds to ms)
        assert g.tripped and not g.commanding and g.watchdog.last_beat_s == last_s
        wait_until(lambda: events, 10.0, message="failsafe carried out")
        assert events[0]["event"] == "failsafe_done" and events[0]["done"] == "not connected"
    finally:
        stop.set()
        g.wake()
        safety.join(10.0)
    assert not safety.is_alive()


# ---------------------------------------------------------------------------------------------
# inputs


def _quiet_inputs(cfg) -> Inputs:
    """The daemon's inputs with every callback a no-op."""
    return Inputs(
        cfg,
        on_command=lambda c: None,
        on_stall=lambda s: None,
        log_record=lambda topic, rec: None,
        log_every=lambda *a, **k: None,
    )


def _state_bytes(vid: int, stamp_s: float, x_m: float, **extra) -> bytes:
    """An encoded tracking state of vehicle ``vid`` at ``(x_m, 0, 1)``, level, at rest."""
    return wire.encode_state(
        wire.VehicleState(
            vehicle_id=vid,
            stamp_s=stamp_s,
            mission_state="track",
            position_m=[x_m, 0.0, 1.0],
            velocity_m_s=[0.0, 0.0, 0.0],
            q=[1.0, 0.0, 0.0, 0.0],
            **extra,
        )
    )


def test_own_echo_is_known_by_its_bytes_and_an_impostor_still_counted(base_cfg):
    """A state on our own key that is byte for byte one we published is our echo (ignored,
    not counted as a drop); one we did not publish, even with one of our stamps, is an impostor."""
    inp = _quiet_inputs(base_cfg)
    vid = base_cfg.vehicle_id
    key = wire.state_key(vid)

    def state(stamp_s, x_m):
        return _state_bytes(vid, stamp_s, x_m)

    mine = state(100.0, 0.0)
    inp.note_published(100.0, mine)
    inp.on_peer_state(key, mine, 5.0)
    assert inp.drops.snapshot() == {} and inp.peer_gate.rejected["own_echo"] == 1
    # the same stamp with other contents: not our bytes, so decoded, and the stamp says echo
    inp.on_peer_state(key, state(100.0, 0.5), 5.01)
    assert inp.drops.snapshot() == {} and inp.peer_gate.rejected["own_echo"] == 2
    inp.on_peer_state(key, state(101.0, 0.0), 5.02)  # never published: an impostor
    assert inp.drops.snapshot() == {key: 1, f"{key}:impostor": 1}


def test_peer_keys_are_parsed_once_and_bad_keys_every_time(base_cfg):
    """A peer's state updates the table from its key's id; a bad key is dropped and counted at
    each state and never remembered."""
    from flightd.vehicle import inputs as inputs_mod

    inp = _quiet_inputs(base_cfg)
    peer = base_cfg.peers[0] if base_cfg.peers else 2
    inp.peers = PeerTable([peer], 1.0, 5.0)

    def state(vid, stamp_s, x_m):
        return _state_bytes(vid, stamp_s, x_m, in_air=True)

    key = wire.state_key(peer)
    for k in range(3):
        inp.on_peer_state(key, state(peer, 100.0 + 0.04 * k, 0.01 * k), 5.0 + 0.04 * k)
    assert inp.peers.peers[peer].position_m.tolist() == [0.02, 0.0, 1.0]
    for _ in range(2):
        inp.on_peer_state("flightd/x/state", state(peer, 200.0, 0.0), 6.0)
    assert inp.drops.snapshot()["flightd/x/state"] == 2
    assert "flightd/x/state" not in inp._key_vids
    for k in range(300):  # states on every vehicle's key: one entry per key, and bounded
        inp.on_peer_state(f"flightd/{1 + k % 255}/state", b"{}", 7.0)
    assert len(inp._key_vids) == 255 <= inputs_mod.KEY_VIDS


def test_inputs_deliver_each_command_once_and_drop_garbage(base_cfg):
    got: list[str] = []
    stalls: list[float] = []
    records: list = []
    inp = Inputs(
        base_cfg,
        on_command=got.append,
        on_stall=stalls.append,
        log_record=lambda topic, rec: records.append((topic, rec)),
        log_every=lambda *a, **k: None,
    )
    key = wire.command_key(1)
    land = wire.encode_command(wire.Command("land", 7, 0.0, "ctl"))
    for _ in range(3):  # ctl repeats a command a few times
        inp.on_command(key, land, 0.0)
    inp.on_command(key, wire.encode_command(wire.Command("land", 8, 0.0, "ctl")), 0.0)
    inp.on_command(key, b"{not json", 0.0)
    inp.on_command(key, b'{"v": 1, "command": "selfdestruct", "seq": 1, "stamp_s": 0, "sender": "x"}', 0.0)
    assert got == ["land", "land"]
    assert inp.drops.snapshot() == {key: 2}
    assert [r["seq"] for t, r in records if t == "/events"] == [7, 8]
    # a stall request is refused unless the config allows it, and counted as a drop
    inp.on_debug("flightd/1/debug", b'{"command": "debug_stall", "seconds": 1}', 0.0)
    assert stalls == [] and inp.drops.snapshot()["flightd/1/debug"] == 1


# ---------------------------------------------------------------------------------------------
# the state message


class _RacingTrack(MocapTrack):
    """Every read of :attr:`snapshot` sees a newer sample, as a reader racing the control thread
    may: sample k is at x = k with velocity k and yaw 0.1 k."""

    def __init__(self):
        self.k = 0
        super().__init__()

    @property
    def snapshot(self):
        self.k += 1
        k = float(self.k)
        return ((k, 0.0, 1.0), quat.from_yaw_wxyz(0.1 * k), (k, 0.0, 0.0))

    @snapshot.setter
    def snapshot(self, value):
        pass


def test_state_message_reads_one_sample_of_the_track(tmp_path):
    from flightd.vehicle.daemon import Daemon

    d = Daemon(_write_cfg(tmp_path / "v.yaml"))
    d.control_loop.self_track = _RacingTrack()
    msg = d.publisher.state_message(0.0)
    x = float(msg.position_m[0])
    assert float(msg.velocity_m_s[0]) == x
    np.testing.assert_allclose(msg.q, quat.from_yaw(0.1 * x), atol=1e-12)


def test_stop_event_runs_its_hooks_on_every_set_and_a_failing_hook_stops_no_other():
    from flightd.vehicle.daemon import StopEvent

    ev = StopEvent()
    calls: list[str] = []

    def broken():
        calls.append("broken")
        raise RuntimeError("hook failed")

    ev.on_set(broken)
    ev.on_set(lambda: calls.append("second"))
    assert not ev.is_set() and calls == []
    ev.set()
    assert ev.is_set() and calls == ["broken", "second"]
    ev.set()  # a second stop (the second signal) wakes the waiters again
    assert calls == ["broken", "second", "broken", "second"]
    assert ev.wait(0.0)  # still a threading.Event for the threads that wait on it


def test_track_refuses_a_non_finite_value_anywhere_and_takes_an_overflowing_sum():
    """The track's finiteness check sums first and checks element by element only when the
    sum is not finite: a NaN or an infinity anywhere is refused, huge finite values are not."""
    q1 = (1.0, 0.0, 0.0, 0.0)
    for i in range(7):
        for bad in (math.nan, math.inf, -math.inf):
            v = [0.0, 0.0, 1.0, *q1]
            v[i] = bad
            tr = MocapTrack()
            assert not tr.update(1.0, v[:3], v[3:], 1.0) and tr.last_reject == "non-finite or malformed pose"
    tr = MocapTrack()
    assert tr.update(1.0, (1e308, 1e308, 0.0), q1, 1.0) and tr.snapshot[0] == (1e308, 1e308, 0.0)


class _Capture:
    """A publisher that keeps what is put on it."""

    def __init__(self):
        self.payloads: list[bytes] = []

    def put(self, payload: bytes) -> None:
        self.payloads.append(payload)


def test_published_state_is_the_state_message_encoded(tmp_path):
    """What a publishing slot sends is byte for byte :func:`wire.encode_state` of the state
    message with the same values: tracking, commanding, with a plan and before any sample."""
    from flightd.io import wire
    from flightd.vehicle import control_step as cs
    from flightd.vehicle import mission as ms
    from flightd.vehicle.daemon import Daemon

    d = Daemon(_write_cfg(tmp_path / "v.yaml"))
    pub = d.publisher
    out = _Capture()
    pub.slot(out)  # no sample yet: the placeholder pose
    first = wire.decode_state(out.payloads[-1])
    assert first.position_m.tolist() == [0.0, 0.0, 0.0] and first.q.tolist() == [1.0, 0.0, 0.0, 0.0]
    now = time.monotonic()
    d.control_loop.self_track.update(now, (0.5, -0.25, 1.5), (0.5, 0.5, 0.5, 0.5), now)
    d.control_loop.last_setpoint = cs.Setpoint(
        1.0, -2.0, 90.0, 0.5, (0.1, 0.2, 1.5), (0.0,) * 3, 0.25, (0.0,) * 3
    )
    d.control_loop.set_plan(cs.Plan(np.zeros(3), np.zeros(3), 0.0, now, np.array([0.03, -0.01])))
    d.gate.start()
    d.mission.state = ms.TRACK
    pub.slot(out)
    sent = out.payloads[-1]
    got = wire.decode_state(sent)
    assert got.step_m.tolist() == [0.03, -0.01] and got.reference_m.tolist() == [0.1, 0.2, 1.5]
    again = wire.VehicleState(**{**got.__dict__})
    assert wire.encode_state(again) == sent
    values = pub.state_values(time.monotonic())
    assert wire.encode_state_values(*values) == wire.encode_state(wire.VehicleState(*values))
