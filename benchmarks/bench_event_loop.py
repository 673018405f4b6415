"""The event loop's periodic work, replayed in-process: what one state-publisher slot costs.

Runs on the main thread of its own process, no Zenoh, no MAVSDK, no simulator. A real
:class:`flightd.vehicle.daemon.Daemon` is built from an offline vehicle config (flight log on,
in a temporary directory), put into the state a tracking daemon is in (own and target mocap
tracks fed, commanding, a setpoint and a plan, three peers heard, the supervisor in ``track``),
and then each job of the state publisher's slot is timed as the daemon calls it:

- ``take_peer_states``: the queued peer states (three per slot, the fleet's 25 Hz each over 3 peers
  less what the planner's thread drains) applied;
- ``supervisor``: one :meth:`MissionRunner.step` through the daemon's own port;
- ``state_message`` and ``encode_state``: the published state built and encoded;
- ``/state``, ``/timing``, ``/tf`` + ``/reference`` and ``/scene``: the flight-log records of the
  slots that write them (every 5th, 25th, 2nd and 10th slot at 25 Hz);
- ``slot``: the whole slot, the publisher's own loop body (``StatePublisher.slot``), amortised
  over 25 slots (one second).

- ``loop``: with ``--loop-s S``, the publisher's own ``run()`` on a real asyncio loop at its
  rate for S seconds (the inputs refreshed and three peer states queued before every slot):
  the main thread's CPU per slot, the loop's own turn and the idle gap's cold caches included,
  which is what the daemon's event loop pays per wake-up.

"warm": the job in a tight loop; "cold": the job once after touching a few MB of memory, which
evicts the caches as the daemon's 40 ms of other work does. Figures: µs of CPU per call,
median and p90 over ``--reps`` calls, the lowest of ``--rounds`` rounds. With ``PYTHONPATH`` set
the build found there is measured (an older build lacks the whole slot: its jobs only).
Results: benchmarks/RESULTS.md.

    python benchmarks/bench_event_loop.py [--reps 2000] [--profile] [--loop-s 8]
"""

from __future__ import annotations

import argparse
import cProfile
import dataclasses
import json
import os
import pstats
import statistics
import sys
import tempfile
import time

import numpy as np

if not os.environ.get("PYTHONPATH"):  # else the build PYTHONPATH names (an A/B pair's "before")
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

_EVICT = np.zeros(1024 * 1024)  # 8 MB


def _evict() -> None:
    """Write 8 MB so that the next call starts with cold caches."""
    _EVICT.__iadd__(1.0)


def build(tmp: str, peer_states: int = 20000):
    """A tracking daemon's parts, offline: returns ``(daemon, runner, peer_payloads)``
    (``peer_states``: how many encoded peer states the run may take)."""
    import yaml

    from flightd.config import load_vehicle_config
    from flightd.io.autopilot import Heartbeat
    from flightd.vehicle import control_step as cs
    from flightd.vehicle import mission as ms
    from flightd.vehicle import mission_exec as mx
    from flightd.vehicle import supervisor as sv
    from flightd.vehicle.daemon import Daemon, _SupervisorPort

    path = os.path.join(tmp, "v.yaml")
    with open(path, "w", encoding="utf-8") as f:
        yaml.safe_dump(
            {
                "vehicle": {"id": 1, "mavlink_url": "udpin://127.0.0.1:14541", "hover_thrust_norm": 0.49},
                "zenoh": {"listen": ["tcp/127.0.0.1:7451"]},
                "peers": [2, 3, 4],
                "formation": {"slots": 4, "slot": 0},
                "log": {"flight_log": True, "dir": os.path.join(tmp, "logs")},
            },
            f,
        )
    cfg = load_vehicle_config(path)
    d = Daemon(cfg)
    d.recorder.open()
    now = time.monotonic()
    cl = d.control_loop
    for k in range(5):
        t = now - 0.05 + 0.01 * k
        cl.self_track.update(t, (0.1 * k, 0.2, 1.5), (0.99, 0.01, 0.02, 0.1), t)
        cl.target_track.update(t, (1.0, 2.0, 0.0), (1.0, 0.0, 0.0, 0.0), t)
    cl.last_setpoint = cs.Setpoint(
        1.25,
        -0.75,
        87.5,
        0.51,
        (0.12, 0.34, 1.5),
        (0.01, -0.02, 0.0),
        0.3,
        (0.1, 0.2, 9.8),
        "",
        0.49,
        0.12,
    )
    cl.set_plan(cs.Plan(np.zeros(3), np.zeros(3), 0.0, now, np.array([0.05, -0.02])))
    d.gate.start()
    d.link_up.set()
    tel = d.link.telemetry
    tel.in_air = tel.armable = True
    tel.heartbeat = Heartbeat(True, 6 << 16, "OFFBOARD", now, now)
    tel.link_s = tel.in_air_s = now
    tel.landed_state = "IN_AIR"
    d.mission.state = ms.TRACK
    peers = list(cfg.peers)
    payloads = _PeerStream(peers, peer_states)
    from flightd.io.bus import SampleQueue

    d.inputs.peer_queue = SampleQueue(d.inputs.on_peer_state)
    runner = mx.MissionRunner(_SupervisorPort(d), mx.supervisor_params(cfg))
    runner.state = sv.State(mission=ms.TRACK, entered_s=now - 10.0, link_loss="")
    return d, runner, payloads


class _PeerStream:
    """Encoded peer states, each peer's stamps increasing: the next three on every call. It
    never wraps round (a state older than the last one taken is refused by the peer gate, and
    the benchmark would then time the refusal): ``n`` states must cover every call."""

    def __init__(self, peers: list[int], n: int = 20000):
        from flightd.io import wire
        from flightd.vehicle import mission as ms

        t0 = time.time()
        self._items = []
        for k in range(n):
            i = k % len(peers)
            p = peers[i]
            st = wire.VehicleState(
                vehicle_id=p,
                stamp_s=t0 + 0.04 * (k // len(peers)),
                mission_state=ms.TRACK,
                position_m=(2.0 + i, 1.0 + 1e-4 * k, 1.5),
                velocity_m_s=(0.1, 0.0, 0.0),
                q=(1.0, 0.0, 0.0, 0.0),
                reference_m=(2.0 + i, 1.0, 1.5),
                yaw_ref_rad=0.1,
                flight_mode="OFFBOARD",
                armed=True,
                in_air=True,
                healthy=True,
                last_error="",
                drops={},
                formation_slot=i + 1,
                target_lost=False,
                peers_active=(1,),
                peers_avoided=(),
                step_m=(0.01, 0.02),
            )
            self._items.append((wire.state_key(p), wire.encode_state(st)))
        self._k = 0
        self._n = len(peers)

    def next(self):
        k = self._k
        if k + self._n > len(self._items):
            raise RuntimeError(f"the {len(self._items)} peer states made for this run are used up")
        self._k = k + self._n
        return self._items[k : k + self._n]


def _feed(d, payloads) -> None:
    q = d.inputs.peer_queue
    t = time.monotonic()
    for key, p in payloads.next():
        q._items.append((key, p, t))


class _Fresh:
    """Keeps the daemon's inputs fresh between calls (outside the timed part): a new own and
    target sample and telemetry just in."""

    def __init__(self, d):
        self.d = d
        self.k = 0

    def __call__(self) -> None:
        self.k += 1
        t = time.monotonic()
        cl = self.d.control_loop
        x = 1e-4 * self.k
        cl.self_track.update(t, (x, 0.2, 1.5), (0.99, 0.01, 0.02, 0.1), t)
        cl.target_track.update(t, (1.0 + x, 2.0, 0.0), (1.0, 0.0, 0.0, 0.0), t)
        tel = self.d.link.telemetry
        tel.heartbeat = dataclasses.replace(tel.heartbeat, received_s=t)
        tel.link_s = tel.in_air_s = t


def jobs(d, runner, payloads):
    """name -> zero-argument callable: each job of the slot, as the daemon calls it."""
    from flightd.io import wire

    pub = d.publisher

    def peers():
        _feed(d, payloads)
        d.take_peer_states()

    if hasattr(pub, "state_values"):  # this build: plain values, encoded directly

        def state_out():
            wire.encode_state_values(*pub.state_values(time.monotonic()))

        msg = pub.state_values(time.monotonic())
    else:

        def state_out():
            wire.encode_state(pub.state_message(time.monotonic()))

        msg = pub.state_message(time.monotonic())

    def state_msg():
        pub.state_message(time.monotonic())

    vs = pub.state_message(time.monotonic())

    def encode():
        wire.encode_state(vs)

    def supervisor():
        runner.step(time.monotonic())

    def state_rec():
        if hasattr(pub, "record_state"):
            pub.record_state(msg, time.monotonic())

    log_dict = getattr(d.recorder, "log_record", d.recorder.log)  # as the build's slot logs it

    def timing_rec():
        log_dict("/timing", {**d.control_loop.timing_summary(), **d.recorder.counters()})

    def pose():
        pub.record_pose(msg)

    def scene():
        pub.record_scene(time.monotonic(), 1.25)

    return {
        "take_peer_states": peers,
        "supervisor": supervisor,
        "state out (built and encoded)": state_out,
        "state_message": state_msg,
        "encode_state": encode,
        "/state record": state_rec,
        "/timing record": timing_rec,
        "/tf + /reference": pose,
        "/scene": scene,
    }


class _NullPublisher:
    def put(self, payload: bytes) -> None:
        pass


def _time(fn, reps: int, cold: bool, fresh) -> list[float]:
    out = []
    clock = time.thread_time_ns
    for _ in range(reps):
        fresh()
        if cold:
            _evict()
        t0 = clock()
        fn()
        out.append((clock() - t0) / 1e3)
    return out


def loop_run(d, runner, payloads, seconds: float) -> dict[str, float]:
    """The publisher's ``run()`` on a fresh asyncio loop for ``seconds`` after a second's warm-up:
    µs of main-thread CPU per slot (the inputs' refresh and the peer states' queueing included:
    the bench's own, the same for every build) and the slots counted."""
    import asyncio
    import threading

    pub = d.publisher
    fresh = _Fresh(d)
    slot = pub.slot
    count = [0]

    def fed_slot(publisher) -> None:
        count[0] += 1
        fresh()
        _feed(d, payloads)
        slot(publisher)

    pub.slot = fed_slot  # run() calls self.slot: this build's loop, fed as the daemon's is
    stop = threading.Event()

    async def go():
        task = asyncio.create_task(pub.run(_NullPublisher(), stop))
        await asyncio.sleep(1.0)
        c0, n0 = time.thread_time(), count[0]
        await asyncio.sleep(seconds)
        c1, n1 = time.thread_time(), count[0]
        stop.set()
        await task
        return (c1 - c0) / max(1, n1 - n0) * 1e6, n1 - n0

    try:
        us, n = asyncio.run(go())
    finally:
        pub.slot = slot
    return {"cpu_us_per_slot": round(us, 1), "slots": n}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--reps", type=int, default=2000)
    ap.add_argument("--rounds", type=int, default=3, help="runs of every job; the lowest figures count")
    ap.add_argument("--profile", action="store_true", help="cProfile 1000 whole slots, top 30 by tottime")
    ap.add_argument(
        "--loop-s",
        type=float,
        default=0.0,
        help="also run the publisher's run() on a loop, s",
    )
    a = ap.parse_args()
    whole_reps = max(20, a.reps // 25)
    feeds = a.rounds * (a.reps + a.reps // 4 + 25 * (whole_reps + whole_reps // 4))
    if a.profile:
        feeds += 40 * 25
    feeds += int((a.loop_s + 2.0) * 30)
    with tempfile.TemporaryDirectory() as tmp:
        d, runner, payloads = build(tmp, 3 * feeds)
        js = jobs(d, runner, payloads)
        pub = d.publisher
        pub.add_job(lambda: (runner.step(time.monotonic()), True)[1])
        slot = getattr(pub, "slot", None)
        null = _NullPublisher()
        fresh = _Fresh(d)

        def one_second():
            for _ in range(25):
                fresh()
                _feed(d, payloads)
                slot(null)

        if slot is not None:
            js["slot (amortised, 25 per second)"] = one_second
        res: dict[str, dict[str, float]] = {}
        for _ in range(a.rounds):  # the lowest of each figure: the machine's other jobs only add
            for name, fn in js.items():
                whole = name.startswith("slot")
                reps = whole_reps if whole else a.reps
                warm = _time(fn, reps, False, fresh)
                cold = _time(fn, reps // 4, True, fresh)
                div = 25 if whole else 1
                got = {
                    "warm_us_median": round(statistics.median(warm) / div, 1),
                    "warm_us_p90": round(sorted(warm)[int(0.9 * len(warm))] / div, 1),
                    "cold_us_median": round(statistics.median(cold) / div, 1),
                }
                old = res.setdefault(name, got)
                for k, v in got.items():
                    old[k] = min(old[k], v)
        if a.loop_s > 0:
            res["loop (run() at its rate, per slot)"] = loop_run(d, runner, payloads, a.loop_s)
        # every peer state fed must have been taken as a peer's: a refused one times the refusal
        drops = d.inputs.drops.snapshot()
        res["peer states refused"] = {k: v for k, v in drops.items() if k.endswith("/state")}
        print(json.dumps(res, indent=1))
        if a.profile and slot is not None:
            pr = cProfile.Profile()
            pr.enable()
            for _ in range(40):
                one_second()
            pr.disable()
            pstats.Stats(pr).sort_stats("tottime").print_stats(30)
        d.recorder.close({})


if __name__ == "__main__":
    main()
