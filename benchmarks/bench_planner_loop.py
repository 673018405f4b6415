"""Benchmark: the planner thread's slot and the flight-log writer's batch, replayed in-process.

Run: ``python benchmarks/bench_planner_loop.py [--seconds S] [--profile planner|peers|writer]
[--writer-only] [--batch-period-s S]``.

Three measurements, each over the daemon's own objects and payloads (vehicle 1 of 4 circling a
static target with its three peers, the rates of ``configs/fleet-sim.yaml`` while tracking):

- **peer state in**: :meth:`Inputs.on_peer_state` per state (decode, plausibility gate, peer
  table, the ``/peers`` record every third), over encoded states of three peers at 25 Hz and
  our own echo (recognised by its bytes);
- **planner slot**: what one slot of :meth:`PlannerLoop._run` does at 20 Hz: drain the queued
  peer states (about 3.75 peers' and 1.25 of our own echo per slot), the lost-peer rules,
  :meth:`PlannerLoop.plan_once` and its ``/planner`` record (encoded and queued on a real
  :class:`FlightLog`);
- **flight-log writer**: CPU of the writer thread (``time.pthread_getcpuclockid``) per second of
  a tracking daemon's records (per second: 100 ``/setpoint`` queued as values, 20 ``/planner``,
  25 ``/mocap/target``, 25 ``/peers``, 12.5 ``/tf``, 12.5 ``/reference``, 5 ``/state``, 2
  ``/scene``, 1 ``/timing``), in 50 ms batches and a sync every 0.5 s.

Each is timed "warm" (back to back) and "cold" (a sleep between calls, as the daemon's threads
sleep between their wake-ups; with other processes running, caches are then cold): CPU time per
call (``time.thread_time``), median of the repeats. ``--profile`` runs cProfile over one part
instead and prints its top functions; "alone, warm" times the peer states and ``plan_once``
each on its own; ``--bytecodes`` counts the Python bytecodes each executes
(``sys.settrace`` opcode events: the same on every run, whatever the machine's load).
"""

from __future__ import annotations

import argparse
import cProfile
import math
import os
import pstats
import statistics
import sys
import tempfile
import threading
import time

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if not os.environ.get("PYTHONPATH"):  # else the build PYTHONPATH names (an A/B pair's "before")
    sys.path.insert(0, REPO)

import _host  # noqa: E402
import numpy as np  # noqa: E402
import yaml  # noqa: E402

from flightd.config import load_vehicle_config  # noqa: E402
from flightd.io import flightlog, wire  # noqa: E402
from flightd.io.bus import SampleQueue  # noqa: E402
from flightd.vehicle import mission as ms  # noqa: E402
from flightd.vehicle.control_step import Setpoint  # noqa: E402
from flightd.vehicle.inputs import Inputs  # noqa: E402
from flightd.vehicle.outputs import FlightRecorder, encode_setpoint  # noqa: E402
from flightd.vehicle.planner_loop import PlannerLoop, make_planner  # noqa: E402
from flightd.vehicle.state import MocapTrack  # noqa: E402

RADIUS_M = 1.5
OMEGA_RAD_S = 0.3
PEERS = (2, 3, 4)
STATE_HZ = 25.0
PLANNER_HZ = 20.0


def _pose(vid: int, t: float) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """Position and velocity of vehicle ``vid`` on the circle at time ``t`` (s)."""
    a = OMEGA_RAD_S * t + (vid - 1) * math.pi / 2
    p = (RADIUS_M * math.cos(a) + 0.01 * math.sin(7 * t), RADIUS_M * math.sin(a), 1.5)
    v = (-RADIUS_M * OMEGA_RAD_S * math.sin(a), RADIUS_M * OMEGA_RAD_S * math.cos(a), 0.0)
    return p, v


def state_payload(vid: int, t: float, stamp0: float) -> bytes:
    """The encoded state vehicle ``vid`` publishes at ``t`` s into the flight."""
    p, v = _pose(vid, t)
    yaw = math.atan2(-p[1], -p[0])
    q = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
    ids = [x for x in (1, *PEERS) if x != vid]
    return wire.encode_state(
        wire.VehicleState(
            vehicle_id=vid,
            stamp_s=stamp0 + t,
            mission_state=ms.TRACK,
            position_m=p,
            velocity_m_s=v,
            q=q,
            reference_m=(p[0] + 0.01, p[1] - 0.01, 1.5),
            yaw_ref_rad=yaw,
            flight_mode="OFFBOARD",
            armed=True,
            in_air=True,
            healthy=True,
            drops={},
            formation_slot=vid - 1,
            peers_active=tuple(ids),
            step_m=(0.012, -0.02),
        )
    )


class _Control:
    """The control loop's side the planner reads: two real tracks, a quiet slot, the plans."""

    def __init__(self, cfg):
        self.self_track = MocapTrack(cfg.control.velocity_filter_tau_s)
        self.target_track = MocapTrack(cfg.control.velocity_filter_tau_s)
        self.plan = None

    def set_plan(self, plan):
        self.plan = plan

    def quiet_slot_s(self, t_s):
        return t_s


class Replay:
    """Vehicle 1's inputs, planner loop and flight log, fed with the fleet's states over time."""

    def __init__(self, tmp: str):
        path = os.path.join(tmp, "v.yaml")
        with open(path, "w", encoding="utf-8") as f:
            yaml.safe_dump(
                {
                    "vehicle": {"id": 1, "mavlink_url": "udpin://127.0.0.1:14541", "hover_thrust_norm": 0.49},
                    "zenoh": {"listen": ["tcp/127.0.0.1:7451"]},
                    "peers": list(PEERS),
                    "formation": {"slots": 1 + len(PEERS), "slot": 0, "target_distance_m": RADIUS_M},
                    "log": {"dir": os.path.join(tmp, "logs")},
                },
                f,
            )
        self.cfg = load_vehicle_config(path)
        self.recorder = FlightRecorder(self.cfg)
        self.recorder.open()
        self.inputs = Inputs(
            self.cfg,
            on_command=lambda c: None,
            on_stall=lambda s: None,
            log_record=self.recorder.log,
            log_every=self.recorder.log_every,
        )
        self.queue = SampleQueue(self.inputs.on_peer_state)
        self.inputs.peer_queue = self.queue
        self.control = _Control(self.cfg)
        planner, leash = make_planner(self.cfg)
        self.loop = PlannerLoop(
            self.cfg,
            planner,
            leash,
            control=self.control,
            peers=self.inputs.peers,
            mission_state=lambda: ms.TRACK,
            error=lambda text: print("planner error:", text, file=sys.stderr),
            log_record=self.recorder.log,
            take_peer_states=self.inputs.take_peer_states,
            **({"log_values": self.recorder.log_values} if hasattr(self.recorder, "log_values") else {}),
        )
        self.stamp0 = time.time()
        self.t = 0.0  # flight time of the replay (s)
        self._next_state = {vid: 0.0 for vid in (1, *PEERS)}
        self.own_key = wire.state_key(1)

    def advance(self, dt: float, now: float) -> None:
        """``dt`` s more of the flight, arriving at monotonic ``now``: tracks and queued states."""
        t1 = self.t + dt
        for vid, nt in self._next_state.items():
            while nt <= t1:
                payload = state_payload(vid, nt, self.stamp0)
                if vid == 1:  # our own publication, echoed back by the bus
                    self.inputs.note_published(self.stamp0 + nt, payload)
                self.queue._items.append((wire.state_key(vid), payload, now))
                nt += 1.0 / STATE_HZ
            self._next_state[vid] = nt
        self.t = t1
        p, _ = _pose(1, t1)
        yaw = math.atan2(-p[1], -p[0])
        q = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
        self.control.self_track.update(self.stamp0 + t1, p, q, now)
        self.control.target_track.update(self.stamp0 + t1, (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), now)

    def slot(self, now: float) -> None:
        """One slot of the planner's thread (PlannerLoop._run's body without its wait)."""
        self.loop._take_peer_states()
        for ev in self.loop._peers.refresh(now):
            print("event:", ev, file=sys.stderr)
        self.loop.plan_once(now)


def _med_us(xs: list[float]) -> str:
    return f"{statistics.median(xs) * 1e6:7.1f} µs (p90 {sorted(xs)[int(0.9 * len(xs))] * 1e6:7.1f})"


def bench_planner(r: Replay, n: int, sleep_s: float, prof: cProfile.Profile | None = None) -> list[float]:
    """CPU time per planner slot (s), ``n`` slots, ``sleep_s`` between them (``prof``: profiled)."""
    out = []
    for _ in range(n):
        now = time.monotonic()
        r.advance(1.0 / PLANNER_HZ, now)
        c0 = time.thread_time()
        if prof is None:
            r.slot(now)
        else:
            prof.runcall(r.slot, now)
        out.append(time.thread_time() - c0)
        if sleep_s:
            time.sleep(sleep_s)
    return out


def bench_peers(r: Replay, n: int, sleep_s: float, prof: cProfile.Profile | None = None) -> list[float]:
    """CPU time per peer state in (s): ``n`` drains of one state each (peers and echo mixed)."""
    out = []
    for _ in range(n):
        now = time.monotonic()
        r.advance(1.0 / (STATE_HZ * 4), now)
        k = len(r.queue._items)
        if not k:
            continue
        c0 = time.thread_time()
        if prof is None:
            r.queue.drain()
        else:
            prof.runcall(r.queue.drain)
        out.append((time.thread_time() - c0) / k)
        if sleep_s:
            time.sleep(sleep_s)
    return out


def _setpoint(t: float) -> Setpoint:
    p, v = _pose(1, t)
    return Setpoint(
        roll_deg=1.234 * math.sin(t),
        pitch_deg=-0.456 * math.cos(t),
        yaw_deg=-100.14224718969663 + t,
        thrust_norm=0.4903 + 0.001 * math.sin(3 * t),
        reference_m=p,
        velocity_ref_m_s=v,
        yaw_ref_rad=-2.964577046578445,
        force_n=(0.1 * math.sin(t), -0.2, 14.71),
        hover_thrust_norm=0.4903,
        hover_test_ratio=1.0,
        note="",
    )


def bench_isolated(r: Replay, reps: int = 7) -> tuple[float, float]:
    """Warm, each alone: CPU time per peer state drained in batches of about 48 (fewer than the
    own echoes remembered), and the median of 100 ``plan_once`` calls with the states applied
    before each (not timed); the best of ``reps`` repeats, in seconds."""
    best_peer = best_plan = math.inf
    for _ in range(reps):
        for _ in range(12):
            r.advance(1.0 / STATE_HZ, time.monotonic())
        n = len(r.queue._items)
        c0 = time.thread_time()
        r.queue.drain()
        best_peer = min(best_peer, (time.thread_time() - c0) / n)
        ts = []
        for _ in range(100):
            now = time.monotonic()
            r.advance(1.0 / PLANNER_HZ, now)
            r.queue.drain()
            r.loop._peers.refresh(now)
            c0 = time.thread_time()
            r.loop.plan_once(now)
            ts.append(time.thread_time() - c0)
        best_plan = min(best_plan, statistics.median(ts))
    return best_peer, best_plan


def _tf(t: float, p) -> dict:
    return {
        "timestamp": {"sec": int(t), "nsec": 5},
        "parent_frame_id": "world",
        "child_frame_id": "uav1",
        "translation": {"x": p[0], "y": p[1], "z": p[2]},
        "rotation": {"x": 0.0, "y": 0.0, "z": 0.4358898943540674, "w": 0.9},
    }


try:  # the state publisher's direct pose encoders (an older build has none)
    from flightd.vehicle.outputs import encode_frame_transform as _ENCODE_TF
    from flightd.vehicle.outputs import encode_pose_in_frame as _ENCODE_REF
except ImportError:
    _ENCODE_TF = _ENCODE_REF = None
_Q_REF = (0.9, 0.0, 0.0, 0.4358898943540674)  # [w, x, y, z] of the records above


def _reference(t: float, p) -> dict:
    return {
        "timestamp": {"sec": int(t), "nsec": 5},
        "frame_id": "world",
        "pose": {
            "position": {"x": p[0], "y": p[1], "z": 1.5},
            "orientation": {"x": 0.0, "y": 0.0, "z": 0.4358898943540674, "w": 0.9},
        },
    }


_STATE_RECORD = {
    "mission_state": "track",
    "position_m": [1.0, 2.0, 1.5],
    "velocity_m_s": [0.1, 0.2, 0.0],
    "flight_mode": "OFFBOARD",
    "armed": True,
    "in_air": True,
    "drops": {},
    "target_lost": False,
    "peers": "active=[2, 3, 4] avoided=[]",
    "last_error": "",
    "mocap": {"received": 1000, "overwritten": 0},
}
_SCENE_RECORD = {
    "deletions": [],
    "entities": [
        {"id": f"peer{i}", "frame_id": "world", "spheres": [{"pose": {"position": {"x": 1.0 * i}}}] * 3}
        for i in range(4)
    ],
}
_TIMING_RECORD = {f"k{i}": 0.001 * i for i in range(30)}


def writer_records(r: Replay, fl: flightlog.FlightLog, seconds: float, t0: float) -> None:
    """Queue ``seconds`` of a tracking daemon's records other than ``/planner`` and ``/peers``
    (which the planner and the peer states queue themselves) on ``fl``."""
    rec = r.recorder
    k0 = round(t0 * 100)  # the tick count of the flight: the decimations run across calls
    for k in range(k0, k0 + round(seconds * 100)):
        t = k / 100.0
        t_ns = int((r.stamp0 + t) * 1e9)
        fl.log_values("/setpoint", t_ns, encode_setpoint, (_setpoint(t), "track"))
        if k % 4 == 0:
            rec.log("/mocap/target", {"stamp_s": r.stamp0 + t, "position_m": [0.0001, -0.0002, 0.0003]})
        if k % 8 == 0:
            p, _ = _pose(1, t)
            if _ENCODE_TF is None:  # an older build: the event loop encodes them
                rec.log("/tf", _tf(t, p))
                rec.log("/reference", _reference(t, p))
            else:  # queued as values, encoded by the writer, as the state publisher does
                tf = (t_ns, "world", "uav1", p, _Q_REF)
                rec.log_values("/tf", _ENCODE_TF, tf, None, t_ns)
                rec.log_values(
                    "/reference", _ENCODE_REF, (t_ns, "world", (p[0], p[1], 1.5), _Q_REF), None, t_ns
                )
        # the publisher's dicts: encoded by the writer where the build has log_record; a copy of
        # each, as the publisher builds a new one every time
        log_dict = getattr(rec, "log_record", rec.log)
        if k % 20 == 0:
            log_dict("/state", dict(_STATE_RECORD))
        if k % 50 == 0:
            log_dict("/scene", dict(_SCENE_RECORD))
        if k % 100 == 0:
            log_dict("/timing", dict(_TIMING_RECORD))


def _settle(fl: flightlog.FlightLog) -> None:
    """Wait until the writer has written everything queued."""
    fl._wake.set()
    last = -1
    while fl._queue or fl.written != last:
        last = fl.written
        time.sleep(2 * fl.batch_period_s)


def bench_writer(r: Replay, seconds: float, warm: bool) -> tuple[float, int]:
    """CPU seconds of the flight log's writer thread per second of records, and the records per
    second it wrote. Warm: every batch queued at once, the writer woken for it; cold: a 50 ms
    batch queued every 50 ms, as the daemon does."""
    fl = r.recorder._log
    clock = time.pthread_getcpuclockid(fl._thread.ident)
    _settle(fl)
    w0 = fl.written
    batches = round(seconds * PLANNER_HZ)
    c0 = time.clock_gettime(clock)
    for _ in range(batches):
        now = time.monotonic()
        r.advance(1.0 / PLANNER_HZ, now)
        r.slot(now)  # queues the /planner record and the /peers records
        writer_records(r, fl, 1.0 / PLANNER_HZ, r.t)
        if warm:
            fl._wake.set()
            deadline = time.monotonic() + 1.0
            while fl._queue and time.monotonic() < deadline:
                time.sleep(0.0002)
        else:
            time.sleep(1.0 / PLANNER_HZ)
    _settle(fl)
    cpu = time.clock_gettime(clock) - c0
    # the planner's share is the caller's, not the writer's
    return cpu / seconds, int((fl.written - w0) / seconds)


class _Opcodes:
    """Counts the Python bytecodes a call executes (``sys.settrace`` opcode events; with
    ``threads``, also in threads started from now on, only below a frame named ``under``)."""

    def __init__(self, under: str = ""):
        self.n = 0
        self._under = under

    def _local(self, frame, event, arg):
        if event == "opcode":
            self.n += 1
        return self._local

    def _call(self, frame, event, arg):
        frame.f_trace_opcodes = True
        frame.f_trace_lines = False
        return self._local(frame, event, arg)

    def _thread_call(self, frame, event, arg):
        f = frame
        while f is not None and f.f_code.co_name != self._under:
            f = f.f_back
        return None if f is None else self._call(frame, event, arg)

    def run(self, fn, *args):
        sys.settrace(self._call)
        try:
            return fn(*args)
        finally:
            sys.settrace(None)

    def watch_threads(self) -> None:
        threading.settrace(self._thread_call)


def bytecodes(tmp: str, n: int) -> None:
    """Python bytecodes per peer state, per ``plan_once``, per planner slot and per flight-log
    record on the writer thread (the same on every run: a count, not a time)."""
    # everything the writer thread runs for its batches (the records, the chunks, the syncs)
    writer = _Opcodes(under="_write_until_stop")
    writer.watch_threads()  # the flight log's writer thread starts with the replay
    r = Replay(tmp)
    threading.settrace(None)
    bench_planner(r, 40, 0.0)
    for name in ("peer state in", "plan_once", "planner slot"):
        ops, units = _Opcodes(), 0
        for _ in range(n):
            now = time.monotonic()
            if name == "peer state in":
                r.advance(1.0 / STATE_HZ, now)
                units += len(r.queue._items)
                ops.run(r.queue.drain)
                continue
            r.advance(1.0 / PLANNER_HZ, now)
            if name == "plan_once":
                r.queue.drain()
                r.loop._peers.refresh(now)
                ops.run(r.loop.plan_once, now)
            else:
                ops.run(r.slot, now)
            units += 1
        print(f"{name:18s} {ops.n / units:7.0f} bytecodes")
    fl = r.recorder._log
    _settle(fl)
    w0, c0 = fl.written, writer.n
    for _ in range(n // 2):
        now = time.monotonic()
        r.advance(1.0 / PLANNER_HZ, now)
        r.slot(now)
        writer_records(r, fl, 1.0 / PLANNER_HZ, r.t)
        time.sleep(1.0 / PLANNER_HZ)
    _settle(fl)
    print(f"{'flight-log record':18s} {(writer.n - c0) / (fl.written - w0):7.0f} bytecodes (writer thread)")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="simulated seconds per measurement")
    ap.add_argument("--profile", choices=["planner", "peers", "writer"], help="cProfile one part instead")
    ap.add_argument("--bytecodes", action="store_true", help="count Python bytecodes per call instead")
    ap.add_argument("--writer-only", action="store_true", help="time the flight-log writer only")
    ap.add_argument(
        "--batch-period-s", type=float, help="the flight log's batch period (default: the build's own)"
    )
    args = ap.parse_args()
    print(_host.machine(f"numpy {np.__version__}"))
    tmp = tempfile.TemporaryDirectory(prefix="bench_planner_loop-")
    if args.bytecodes:
        bytecodes(tmp.name, 100)
        return 0
    r = Replay(tmp.name)
    if args.batch_period_s is not None:  # read by the writer at each wake-up
        r.recorder._log.batch_period_s = min(args.batch_period_s, r.recorder._log.flush_period_s)
    n = int(args.seconds * PLANNER_HZ)
    bench_planner(r, 40, 0.0)  # warm up: the peers become active, the planner warm-starts
    if args.profile:
        prof = cProfile.Profile()
        if args.profile == "writer":
            fl = r.recorder._log
            # the writer thread looks it up per batch (per record in older builds): profiled there
            name = "_write_batch" if hasattr(fl, "_write_batch") else "_add"
            orig = getattr(fl, name)

            def profiled(arg, _p=prof):
                _p.enable()
                try:
                    return orig(arg)
                finally:
                    _p.disable()

            setattr(fl, name, profiled)
            bench_writer(r, args.seconds, warm=True)
        else:
            (bench_planner if args.profile == "planner" else bench_peers)(r, n, 0.0, prof)
        pstats.Stats(prof).sort_stats("tottime").print_stats(25)
        return 0
    cold_s = 1.0 / PLANNER_HZ
    for name, fn in (("peer state in", bench_peers), ("planner slot", bench_planner)):
        if args.writer_only:
            break
        warm = fn(r, n, 0.0)
        cold = fn(r, max(20, n // 4), cold_s)
        print(f"{name:16s} warm {_med_us(warm)}   cold {_med_us(cold)}")
    if not args.writer_only:
        peer_s, plan_s = bench_isolated(r)
        print(f"{'alone, warm':16s} peer state {peer_s * 1e6:.1f} µs, plan_once {plan_s * 1e6:.1f} µs")
    w_cpu, w_rate = bench_writer(r, args.seconds / 2, warm=True)
    c_cpu, c_rate = bench_writer(r, args.seconds / 2, warm=False)
    print(
        f"{'flight-log writer':16s} warm {w_cpu * 100:5.2f} % of a core   cold {c_cpu * 100:5.2f} % "
        f"({c_rate} records/s; {c_cpu / c_rate * 1e6:.1f} µs per record cold, "
        f"{w_cpu / w_rate * 1e6:.1f} warm)"
    )
    r.recorder.close({})
    return 0


if __name__ == "__main__":
    sys.exit(main())
